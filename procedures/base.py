"""The Procedure base class and its typed parameters.

A procedure has two halves that never mix: `plan(bench)` yields steps (what to acquire) and
`analyze(run)` turns a stored run into a results section. Parameters are class attributes::

    class ReferencePsf(Procedure):
        name = "reference-psf"
        steps_per_pixel = Param(4, minimum=2, maximum=16, help="grid steps per pixel")
        frames = Param(20, minimum=1, unit="frames", help="frames averaged per position")
        window_px = Param(7, minimum=3, unit="px", stage="analysis", help="window size")

On an instance, ``self.steps_per_pixel`` is the validated value; on the class it is the `Param`.
A `Param` is read by the plan (``stage="plan"``, the default: changing it needs a new run) or
by the analysis only (``stage="analysis"``: ``station analyze RUN -p NAME=VALUE`` may change
it). A list default makes a list parameter (a TOML array, or a comma list on the CLI).
Parameters that several procedures share are one `ParamGroup`, taken under a prefix
(``reference = Group(ReferenceGrid)``: ``reference.frames_per_position``,
``self.reference.frames_per_position``). Names that changed are refused with their new one and
read from old runs through the one mapping in `procedures.renamed_params`.

A procedure declares itself once, on its class: besides its parameters, the step `roles` its
analysis selects steps by (what `station import` checks), the `report_arrays` and
`report_section` of its report, and its `acceptance_limits`. The importer, the report and its
sign-off read them from the class; the registry only lists the classes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Generator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from station.analysis.coverage import Quantity
from station.analysis.windows import quick_centroid
from station.errors import ConfigError

from .renamed_params import RENAMED_PARAMS
from .steps import Step, StepRecord

if TYPE_CHECKING:
    from procedures.bench_protocol import Bench
    from station.report.rundata import CheckReader, SectionBuilder, SummaryFigures
    from station.report.signoff import LimitSpec
    from station.runfile import Run

_TYPES: tuple[type, ...] = (bool, int, float, str)
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")
STAGES = ("plan", "analysis")


def split_list_text(text: str) -> list[str]:
    """The items of a comma list (``"a, b,c"`` -> ``["a", "b", "c"]``; empty items dropped).

    The one parser of list parameters given as text: a CLI value, and the comma strings that
    runs written before list parameters stored (docs/run-format.md, "Parameter names")."""
    return [item.strip() for item in text.split(",") if item.strip()]


class _Fixed:
    """A procedure's class attribute whose value is fixed when the procedure is made: read from
    the instance's table `_TABLE` under the attribute's `name`, never set."""

    _TABLE = ""  # the instance attribute holding the values by name
    _KIND = ""  # what the attribute is, in the error of a set

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        return getattr(obj, self._TABLE)[self.name]

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"{self._KIND} {self.name!r} is fixed when the procedure is made")


class Param(_Fixed):
    """A typed procedure parameter with unit, limits, choices, stage and help text.

    The type is the type of `default` (bool, int, float or str); a list or tuple default makes
    a list parameter whose items have the type of its items (or `item`, for an empty default),
    given as a list (TOML array) or a comma list (CLI). `minimum`/`maximum` (inclusive) and
    `choices` apply to each item of a list. Values given as strings (CLI) are parsed; ints are
    accepted for float params.

    `stage`: ``plan`` (the default) when the plan reads it, so changing it needs a new run;
    ``analysis`` when only the analysis reads it, so ``station analyze RUN -p NAME=VALUE`` may
    override it. `check(value)` lists what else is wrong with a coerced value (pure: no files);
    `preflight(value)` what is wrong with the files it names, checked before a bench opens or an
    analysis starts (`Procedure.preflight`). `run_of` names the procedure whose run directory
    the parameter takes: a relative path is resolved against the working directory, and
    ``station run full`` fills it with that procedure's sub-run.
    """

    _TABLE = "_param_values"
    _KIND = "parameter"

    def __init__(
        self,
        default: bool | int | float | str | Sequence[bool | int | float | str],
        *,
        unit: str = "",
        minimum: float | None = None,
        maximum: float | None = None,
        choices: Sequence[Any] | None = None,
        help: str = "",
        stage: str = "plan",
        item: type | None = None,
        min_items: int = 0,
        check: Callable[[Any], list[str]] | None = None,
        preflight: Callable[[Any], list[str]] | None = None,
        run_of: str = "",
    ) -> None:
        self.is_list = isinstance(default, (list, tuple))
        items = list(default) if self.is_list else [default]
        kinds = {type(value) for value in items} | ({item} if item is not None else set())
        if len(kinds) != 1 or not kinds <= set(_TYPES):
            raise TypeError(
                f"Param default must be bool, int, float or str, or a list of one of them "
                f"(an empty list names its `item` type), got {default!r}"
            )
        if stage not in STAGES:
            raise TypeError(f"Param stage must be one of {STAGES}, got {stage!r}")
        self.type: type = kinds.pop()
        self.default = tuple(items) if self.is_list else default
        self.unit = unit
        self.minimum = minimum
        self.maximum = maximum
        self.choices = tuple(choices) if choices is not None else None
        self.help = help
        self.stage = stage
        self.min_items = min_items
        self.check = check
        self.preflight = preflight
        self.run_of = run_of
        self.name = ""
        problems = self.problems(self.default)
        if problems:
            raise TypeError(f"Param default {default!r} is invalid: {'; '.join(problems)}")

    def coerce(self, raw: Any) -> Any:
        """`raw` converted to this parameter's type (a tuple for a list); ValueError says why
        not."""
        if not self.is_list:
            value = self._coerce_one(raw)
            if self.run_of and value:
                value = str(Path(value).expanduser().resolve())
            return value
        if isinstance(raw, str):
            raw = split_list_text(raw)
        if not isinstance(raw, (list, tuple)):
            raise ValueError(f"expected a list (TOML array or comma list), got {raw!r}")
        values = []
        for k, entry in enumerate(raw):
            try:
                values.append(self._coerce_one(entry))
            except ValueError as exc:
                raise ValueError(f"item {k + 1}: {exc}") from None
        return tuple(values)

    def _coerce_one(self, raw: Any) -> Any:
        if self.type is bool:
            if isinstance(raw, bool):
                return raw
            if isinstance(raw, str) and raw.strip().lower() in _TRUE + _FALSE:
                return raw.strip().lower() in _TRUE
            raise ValueError(f"expected true/false, got {raw!r}")
        if self.type is str:
            if isinstance(raw, str):
                return raw
            raise ValueError(f"expected text, got {raw!r}")
        if isinstance(raw, bool):
            raise ValueError(f"expected a number, got {raw!r}")
        if isinstance(raw, str):
            try:
                raw = int(raw) if self.type is int else float(raw)
            except ValueError:
                raise ValueError(f"expected {self.type.__name__}, got {raw!r}") from None
        if self.type is int:
            if isinstance(raw, int) or (isinstance(raw, float) and raw.is_integer()):
                return int(raw)
            raise ValueError(f"expected an integer, got {raw!r}")
        if isinstance(raw, (int, float)):
            return float(raw)
        raise ValueError(f"expected a number, got {raw!r}")

    def problems(self, value: Any) -> list[str]:
        """What is wrong with an already coerced `value` (empty: fine)."""
        found = []
        items = list(value) if self.is_list else [value]
        if self.is_list and len(items) < self.min_items:
            found.append(f"give at least {self.min_items} item(s), got {len(items)}")
        for entry in items:
            found += self._item_problems(entry)
        if self.check is not None and not found:
            found += self.check(value)
        return found

    def _item_problems(self, value: Any) -> list[str]:
        found = []
        if self.choices is not None and value not in self.choices:
            found.append(f"{value!r} is not one of {list(self.choices)}")
        unit = f" {self.unit}" if self.unit else ""
        if self.type in (int, float):
            if value != value:  # NaN
                found.append("must be a number, got NaN")
            if self.minimum is not None and value < self.minimum:
                found.append(f"{value}{unit} is below the minimum {self.minimum}{unit}")
            if self.maximum is not None and value > self.maximum:
                found.append(f"{value}{unit} is above the maximum {self.maximum}{unit}")
        return found

    def stored(self, value: Any) -> Any:
        """`value` as the run header stores it (a list parameter as a JSON array)."""
        return list(value) if self.is_list else value

    def describe(self) -> dict[str, Any]:
        """Everything a CLI option or a help page needs."""
        return {
            "type": f"list of {self.type.__name__}" if self.is_list else self.type.__name__,
            "default": self.stored(self.default),
            "unit": self.unit,
            "minimum": self.minimum,
            "maximum": self.maximum,
            "choices": list(self.choices) if self.choices is not None else None,
            "stage": self.stage,
            "help": self.help,
        }


def _declared_params(cls: type) -> dict[str, Param]:
    """The `Param` attributes of `cls` and its bases (base classes first), by attribute name."""
    found: dict[str, Param] = {}
    for klass in reversed(cls.__mro__):
        for key, value in vars(klass).items():
            if isinstance(value, Param):
                found[key] = value
    return found


class ParamGroup:
    """Parameters that several procedures share, declared once and used under a prefix.

    Declare the parameters as class attributes, like a procedure's; a procedure takes the group
    with ``reference = Group(ReferenceGrid)``: its parameters are then named
    ``reference.<name>`` (``-p reference.frames_per_position=3``, a TOML table ``[reference]``,
    the run header's keys) and read as ``self.reference.frames_per_position``. An instance holds
    the validated values of one procedure.
    """

    def __init__(self, values: Mapping[str, Any]) -> None:
        self._param_values = dict(values)

    @classmethod
    def params(cls) -> dict[str, Param]:
        """The group's parameters by their name inside the group."""
        return _declared_params(cls)

    def values(self) -> dict[str, Any]:
        """Plain ``{name: value}`` (names inside the group)."""
        return dict(self._param_values)


class Group(_Fixed):
    """A `ParamGroup` taken by a procedure under the attribute's name (`name`) as its prefix."""

    _TABLE = "_groups"
    _KIND = "parameter group"

    def __init__(self, group: type[ParamGroup], help: str = "") -> None:
        self.group = group
        self.help = help
        self.name = ""


def _flat_values(values: Mapping[str, Any], groups: Mapping[str, Group]) -> dict[str, Any]:
    """`values` with a group's table (``{"reference": {"window_px": 7}}``, as TOML gives it)
    spread into dotted keys (``reference.window_px``)."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if key in groups and isinstance(value, Mapping):
            flat.update({f"{key}.{sub}": entry for sub, entry in value.items()})
        else:
            flat[key] = value
    return flat


def _unknown_problem(cls: type[Procedure], key: str, known: Mapping[str, Param]) -> str:
    """Why `key` is refused: renamed (the new key named), or unknown (the known ones listed)."""
    renamed = RENAMED_PARAMS.get(cls.name, {})
    if key in renamed:
        return (
            f'{key}: renamed to {renamed[key]} (docs/run-format.md, "Parameter names"); '
            f"write {renamed[key]}=VALUE"
        )
    return f"{key}: unknown parameter of {cls.name}; known: {', '.join(known) or 'none'}"


class Procedure(ABC):
    """Base of every procedure: a deterministic plan plus an analysis of the stored run."""

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    # Step roles (``step.meta["role"]``) the analysis selects steps by, each with the step
    # metadata keys a step of that role needs; None: any role is kept (checked on import).
    roles: ClassVar[Mapping[str, tuple[str, ...]] | None] = None
    # Result arrays (``results/<name>.npz``, written by `analyze`) that `report_section` plots.
    report_arrays: ClassVar[tuple[str, ...]] = ()
    # ``report_section(run_data, prefix, content)`` adds this procedure's report section (a
    # `station.report` builder, wrapped in staticmethod); None: listed as "other results".
    report_section: ClassVar[SectionBuilder | None] = None
    # ``summary_figures(section, notes)``: this procedure's rows of the certificate summary
    # (value ± U, wrapped in staticmethod); None: it calibrates nothing the summary lists.
    summary_figures: ClassVar[SummaryFigures | None] = None
    # ``study_scored(section)``: the truth-scored quantities a study (`station study`) checks
    # the stated uncertainties with (`station.analysis.coverage.Quantity`); None: no study.
    study_scored: ClassVar[Callable[[dict[str, Any]], list[Quantity]] | None] = None
    # ``study_checks(section)``: the run's own checks a study records with each trial.
    study_checks: ClassVar[Callable[[dict[str, Any]], dict[str, Any]] | None] = None
    # ``[acceptance]`` keys this procedure's results are checked against, with how.
    acceptance_limits: ClassVar[Mapping[str, LimitSpec]] = {}
    # ``calibration_check(section)``: a run of this procedure read as a check of another run's
    # calibration (`station.report.rundata.CalibrationCheck`, the sky check); None: checks none.
    calibration_check: ClassVar[CheckReader | None] = None
    # True: a successful run of this procedure is a calibration that such a check may score
    # (the certificate looks for sky checks beside it, and says when it finds none).
    calibrates: ClassVar[bool] = False

    def __init__(self, **values: Any) -> None:
        """Validate `values` (dotted names for a group's parameters, or its table); every
        problem is listed in one `ConfigError`, an old parameter name with its new one."""
        cls = type(self)
        if not cls.name:
            raise TypeError(f"{cls.__qualname__} must set the class attribute `name`")
        params = cls.params()
        values = _flat_values(values, cls.groups())
        problems = [_unknown_problem(cls, key, params) for key in values if key not in params]
        resolved: dict[str, Any] = {}
        for key, param in params.items():
            try:
                value = param.coerce(values.get(key, param.default))
            except ValueError as exc:
                problems.append(f"{key}: {exc}")
                continue
            problems.extend(f"{key}: {problem}" for problem in param.problems(value))
            resolved[key] = value
        if problems:
            raise ConfigError(problems, source=f"procedure {cls.name}")
        self._param_values = resolved
        self._groups = {
            prefix: group.group(
                {k.partition(".")[2]: v for k, v in resolved.items() if k.startswith(prefix + ".")}
            )
            for prefix, group in cls.groups().items()
        }

    @classmethod
    def params(cls) -> dict[str, Param]:
        """Declared parameters by name (base classes first, subclasses override); a group's
        under its prefix (``reference.window_px``)."""
        found: dict[str, Param] = {}
        for klass in reversed(cls.__mro__):
            for key, value in vars(klass).items():
                if isinstance(value, Param):
                    found[key] = value
                elif isinstance(value, Group):
                    found.update({f"{key}.{k}": p for k, p in value.group.params().items()})
        return found

    @classmethod
    def groups(cls) -> dict[str, Group]:
        """The parameter groups this procedure takes, by prefix."""
        found: dict[str, Group] = {}
        for klass in reversed(cls.__mro__):
            found.update({k: v for k, v in vars(klass).items() if isinstance(v, Group)})
        return found

    def values(self) -> dict[str, Any]:
        """Plain ``{name: value}`` (dotted names for a group's parameters)."""
        return dict(self._param_values)

    def param_values(self) -> dict[str, dict[str, Any]]:
        """``{name: {"value": v, "unit": u}}`` for the run header (lists as JSON arrays)."""
        params = self.params()
        return {
            k: {"value": params[k].stored(v), "unit": params[k].unit}
            for k, v in self._param_values.items()
        }

    @classmethod
    def stored_values(cls, stored: Mapping[str, Any]) -> dict[str, Any]:
        """``{name: value}`` of a run header's ``params``, old names read through the one
        mapping of renamed parameters (`procedures.renamed_params`); a list stored as a comma
        string is parsed when the procedure is made."""
        return cls.current_names({key: entry["value"] for key, entry in stored.items()})

    @classmethod
    def current_names(cls, values: Mapping[str, Any]) -> dict[str, Any]:
        """`values` of a run written before the parameter names changed, under today's names
        (`procedures.renamed_params`; other names as given)."""
        renamed = RENAMED_PARAMS.get(cls.name, {})
        return {renamed.get(key, key): value for key, value in values.items()}

    @classmethod
    def from_param_values(cls, stored: Mapping[str, Any]) -> Procedure:
        """Rebuild from a run header's ``params`` (the form `param_values` writes, or that of a
        run written before the parameter names changed: `stored_values`)."""
        return cls(**cls.stored_values(stored))

    def preflight(self) -> list[str]:
        """What is wrong with the files the parameters name (each `Param.preflight`), checked
        before a bench opens or an analysis starts."""
        params = self.params()
        return [
            f"{key}: {problem}"
            for key, value in self._param_values.items()
            if params[key].preflight is not None
            for problem in params[key].preflight(value)
        ]

    @abstractmethod
    def plan(self, bench: Bench) -> Generator[Step, StepRecord | None, None]:
        """Yield steps; receive each finished step's `StepRecord` back.

        Must be deterministic given the records it receives. In a dry run the engine sends
        None instead of a record: a plan that adapts to data needs a ``record is None`` branch
        that yields representative steps. A plan may read bench geometry, never command devices.
        """

    @abstractmethod
    def analyze(self, run: Run) -> dict[str, Any]:
        """The results section (JSON data) computed from the stored run alone."""

    def live_summary(self, record: StepRecord) -> str:
        """One line for the progress display; default: the spot's peak (ADU) and, with the shutter
        open, a rough star position in sensor pixels from the mean frame."""
        mean = record.mean_frame()
        text = f"{record.label}: peak {mean.max():.0f} ADU"
        if record.request.get("shutter_open", True):
            position = quick_centroid(mean)
            if position is not None:
                text += (
                    f", star at ({record.roi.col0 + position[0]:.2f}, "
                    f"{record.roi.row0 + position[1]:.2f}) px"
                )
        return text
