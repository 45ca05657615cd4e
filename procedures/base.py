"""The Procedure base class and its typed parameters.

A procedure has two halves that never mix: `plan(bench)` yields steps (what to acquire) and
`analyze(run)` turns a stored run into a results section. Parameters are class attributes::

    class ReferencePsf(Procedure):
        name = "reference-psf"
        steps_per_pixel = Param(4, minimum=2, maximum=16, help="grid steps per pixel")
        frames = Param(20, minimum=1, unit="frames", help="frames averaged per position")

On an instance, ``self.steps_per_pixel`` is the validated value; on the class it is the `Param`.

A procedure declares itself once, on its class: besides its parameters, the step `roles` its
analysis selects steps by (what `station import` checks), the `report_arrays` and
`report_section` of its report, and its `acceptance_limits`. The importer, the report and its
sign-off read them from the class; the registry only lists the classes.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Generator, Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

from station.analysis.coverage import Quantity
from station.analysis.windows import quick_centroid
from station.errors import ConfigError

from .steps import Step, StepRecord

if TYPE_CHECKING:
    from procedures.bench_protocol import Bench
    from station.report.rundata import CheckReader, SectionBuilder, SummaryFigures
    from station.report.signoff import LimitSpec
    from station.runfile import Run

_TYPES: tuple[type, ...] = (bool, int, float, str)
_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


class Param:
    """A typed procedure parameter with unit, limits, choices and help text.

    The type is the type of `default` (bool, int, float or str). `minimum`/`maximum` are
    inclusive. Values given as strings (CLI) are parsed; ints are accepted for float params.
    """

    def __init__(
        self,
        default: bool | int | float | str,
        *,
        unit: str = "",
        minimum: float | None = None,
        maximum: float | None = None,
        choices: Sequence[Any] | None = None,
        help: str = "",
    ) -> None:
        if type(default) not in _TYPES:
            raise TypeError(f"Param default must be bool, int, float or str, got {default!r}")
        self.type: type = type(default)
        self.default = default
        self.unit = unit
        self.minimum = minimum
        self.maximum = maximum
        self.choices = tuple(choices) if choices is not None else None
        self.help = help
        self.name = ""
        problems = self.problems(default)
        if problems:
            raise TypeError(f"Param default {default!r} is invalid: {'; '.join(problems)}")

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: Any, objtype: type | None = None) -> Any:
        if obj is None:
            return self
        return obj._param_values[self.name]

    def __set__(self, obj: Any, value: Any) -> None:
        raise AttributeError(f"parameter {self.name!r} is fixed when the procedure is made")

    def coerce(self, raw: Any) -> Any:
        """`raw` converted to this parameter's type; ValueError says why not."""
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

    def describe(self) -> dict[str, Any]:
        """Everything a CLI option or a help page needs."""
        return {
            "type": self.type.__name__,
            "default": self.default,
            "unit": self.unit,
            "minimum": self.minimum,
            "maximum": self.maximum,
            "choices": list(self.choices) if self.choices is not None else None,
            "help": self.help,
        }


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

    def __init__(self, **values: Any) -> None:
        cls = type(self)
        if not cls.name:
            raise TypeError(f"{cls.__qualname__} must set the class attribute `name`")
        params = cls.params()
        problems = [
            f"{key}: unknown parameter of {cls.name}; known: {', '.join(params) or 'none'}"
            for key in values
            if key not in params
        ]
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

    @classmethod
    def params(cls) -> dict[str, Param]:
        """Declared parameters by name (base classes first, subclasses override)."""
        found: dict[str, Param] = {}
        for klass in reversed(cls.__mro__):
            for key, value in vars(klass).items():
                if isinstance(value, Param):
                    found[key] = value
        return found

    def values(self) -> dict[str, Any]:
        """Plain ``{name: value}``."""
        return dict(self._param_values)

    def param_values(self) -> dict[str, dict[str, Any]]:
        """``{name: {"value": v, "unit": u}}`` for the run header."""
        params = self.params()
        return {k: {"value": v, "unit": params[k].unit} for k, v in self._param_values.items()}

    @classmethod
    def from_param_values(cls, stored: dict[str, Any]) -> Procedure:
        """Rebuild from a run header's ``params`` (the form `param_values` writes)."""
        return cls(**{key: entry["value"] for key, entry in stored.items()})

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
