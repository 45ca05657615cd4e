"""The results section ``scurve``: the one contract the report, the sign-off, a study and a
comparison read (docs/results.md, "S-curve").

Dataclasses with units in the field names; `to_json` gives the section as results.json holds
it, `from_json` reads a stored one. Reading tolerates what a half-written or hand-edited run
holds: a missing key reads as None, a value of the wrong type is kept as stored (the report
shows a dash for it). Sub-tables that other modules own (``uncertainty``: the budgets of
`procedures.budgets`; ``default_choice``; ``epsf_model_fit``; ``cramer_rao``; the registration
record of the reference grid) stay JSON objects.

`SCHEMA_VERSION` 1 is the section as the station has written it since the phase scan. `to_json`
writes it as ``schema_version``; `from_json` reads a section without one (the runs analysed
before the key was written) as version 1 and refuses a newer one (`procedures.results_schema`).
The field types are what the analysis writes; a hand-edited value of another type is kept as
stored, not checked.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, TypeVar

from procedures.results_schema import SCHEMA_KEY, schema_version

SCHEMA_VERSION = 1
SECTION = "scurve"

# Cao et al. 2019, systematic S-curve RMS in px: simulation at defocus 0.6 lambda (the run
# records it as ``paper``), and the lab experiment with 3.75 um pixels.
CAO_SIMULATION_PX = {"cog": 0.040, "resampling": 0.006}
CAO_LAB_PX = {"cog": 0.148, "cog+sine": 0.024, "resampling": 0.008}


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


def _take(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """The values of `cls`'s plain fields found in `data` (missing ones left to the default)."""
    return {f.name: data[f.name] for f in fields(cls) if f.name in data}


@dataclass
class PhaseFigures:
    """A phase scan's figures of one algorithm (px), stored flat in its row: the node errors'
    RMS with the nodes' own variance removed, the median node standard error, and the split of
    one visit's scatter into stage, noise and the rest (`station.analysis.scurve.scatter_budget`;
    key ``stage_consistent`` inside)."""

    rms_debiased_x_px: float | None = None
    rms_debiased_y_px: float | None = None
    node_sigma_x_px: float | None = None
    node_sigma_y_px: float | None = None
    scatter: dict[str, Any] | None = None

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> PhaseFigures | None:
        """The phase figures of a stored row; None when the row has none (a grid scan)."""
        if not any(f.name in row for f in fields(cls)):
            return None
        return cls(**_take(cls, row))

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class _PhaseRow:
    """A stored row of plain fields with the `PhaseFigures` of a phase scan (field ``phase``)
    stored flat among them: how such a row is read and written."""

    phase: PhaseFigures | None  # declared by each dataclass row, after its plain fields

    @classmethod
    def from_json(cls: type[_RowT], row: Any) -> _RowT:
        row = _dict(row)
        plain = {k: v for k, v in _take(cls, row).items() if k != "phase"}
        return cls(**plain, phase=PhaseFigures.from_row(row))

    def to_json(self) -> dict[str, Any]:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "phase"}
        return {**out, **(self.phase.to_json() if self.phase else {})}


_RowT = TypeVar("_RowT", bound=_PhaseRow)


@dataclass
class ErrorFigures:
    """S-curve statistics per axis (px): the systematic RMS and peak-to-valley over the scan
    positions (or phase nodes), and the random error of one frame."""

    rms_x_px: float | None = None
    rms_y_px: float | None = None
    pv_x_px: float | None = None
    pv_y_px: float | None = None
    random_x_px: float | None = None
    random_y_px: float | None = None


@dataclass
class AlgorithmFigures(_PhaseRow, ErrorFigures):
    """One algorithm's row of ``algorithms``, scored against the commanded spot positions.

    `rotation_deg` / `scale`: the fitted stage-to-detector mapping (0 / 1 where the config
    fixes it); `bad_windows`: frames rejected (saturated or failed); `constrained_fits`: frames
    whose fit fixed a term they could not identify (gauss: a collapsed width, fitted again at the
    batch median; None: the algorithm never does); `stated_random_*_px`: the
    median of the algorithm's own per-frame sigmas; `random_kurtosis_*`: of the frames' scatter
    (normal 3); `random_dark_sd_*_px`: the random error's spread when the scan is centroided with
    fresh draws of the dark's residual, `random_dark_repeats` of them
    (`dark.dark_random_spread`); `crb_ratio_*`: random error over the Cramer-Rao bound
    (None: not computed).
    """

    rotation_deg: float | None = None
    scale: float | None = None
    bad_windows: int | None = None
    constrained_fits: int | None = None
    stated_random_x_px: float | None = None
    stated_random_y_px: float | None = None
    random_kurtosis_x: float | None = None
    random_kurtosis_y: float | None = None
    random_dark_sd_x_px: float | None = None
    random_dark_sd_y_px: float | None = None
    random_dark_repeats: int | None = None
    crb_ratio_x: float | None = None
    crb_ratio_y: float | None = None
    phase: PhaseFigures | None = None

    @property
    def stage_consistent(self) -> bool | None:
        """The phase scan's scatter check (None on a grid scan or without a stated stage)."""
        return _dict(self.phase.scatter if self.phase else None).get("stage_consistent")


@dataclass
class TruthFigures(_PhaseRow, ErrorFigures):
    """One algorithm's row of ``truth``: the same frames scored against the simulator's true
    spot positions, and how often its stated sigmas cover the frames' scatter."""

    random_coverage: dict[str, float] | None = None
    phase: PhaseFigures | None = None


@dataclass
class NoiseFigures:
    """The pixel noise model of the dark-subtracted scan frames (ADU, e-/ADU) and the dark's
    median level (ADU)."""

    read_noise_adu: float | None = None
    gain_e_per_adu: float | None = None
    bias_adu: float | None = None
    dark_level_adu: float | None = None


@dataclass
class PhaseScan:
    """A phase scan's layout: its nodes, the fewest visits of a node, and the stage's stated
    1-sigma accuracy as a spot displacement (px; None when the config does not state it)."""

    nodes: int | None = None
    visits_per_node: int | None = None
    stage_accuracy_stated_px: float | None = None


@dataclass
class ScurveResults:
    """The section ``scurve``."""

    default_algorithm: str | None = None
    default_choice: dict[str, Any] = field(default_factory=dict)
    algorithms: dict[str, AlgorithmFigures] = field(default_factory=dict)
    paper: dict[str, float] = field(default_factory=dict)
    scan: str | None = None  # "phase" or "grid"
    positions: int | None = None
    frames_per_position: int | None = None
    noise_model: NoiseFigures = field(default_factory=NoiseFigures)
    dropped_terms: list[dict[str, str]] | None = None
    cramer_rao: dict[str, Any] = field(default_factory=dict)
    uncertainty: dict[str, Any] = field(default_factory=dict)
    epsf_model_fit: dict[str, Any] | None = None
    truth: dict[str, TruthFigures] | None = None
    phase: PhaseScan | None = None
    reference_registration: dict[str, Any] | None = None

    @classmethod
    def from_json(cls, data: Any) -> ScurveResults:
        """Read a stored section (tolerant: see the module docstring); `ResultsSchemaTooNew`
        when it was written by a newer station."""
        schema_version(SECTION, data, SCHEMA_VERSION)
        data = _dict(data)
        truth = data.get("truth")
        phase = data.get("phase")
        return cls(
            default_algorithm=data.get("default_algorithm"),
            default_choice=_dict(data.get("default_choice")),
            algorithms={
                str(k): AlgorithmFigures.from_json(v)
                for k, v in _dict(data.get("algorithms")).items()
            },
            paper=_dict(data.get("paper")),
            scan=data.get("scan"),
            positions=data.get("positions"),
            frames_per_position=data.get("frames_per_position"),
            noise_model=NoiseFigures(**_take(NoiseFigures, _dict(data.get("noise_model")))),
            dropped_terms=data.get("dropped_terms"),
            cramer_rao=_dict(data.get("cramer_rao")),
            uncertainty=_dict(data.get("uncertainty")),
            epsf_model_fit=data.get("epsf_model_fit") if "epsf_model_fit" in data else None,
            truth=None
            if truth is None
            else {str(k): TruthFigures.from_json(v) for k, v in _dict(truth).items()},
            phase=None if phase is None else PhaseScan(**_take(PhaseScan, _dict(phase))),
            reference_registration=data.get("reference_registration"),
        )

    def to_json(self) -> dict[str, Any]:
        """The section as results.json holds it (optional tables only where present), with
        its schema version."""
        out: dict[str, Any] = {
            "default_algorithm": self.default_algorithm,
            "default_choice": self.default_choice,
            "algorithms": {k: v.to_json() for k, v in self.algorithms.items()},
            "paper": self.paper,
            "scan": self.scan,
            "positions": self.positions,
            "frames_per_position": self.frames_per_position,
            "noise_model": _fields_json(self.noise_model),
            "cramer_rao": self.cramer_rao,
            "uncertainty": self.uncertainty,
        }
        if self.dropped_terms is not None:
            out["dropped_terms"] = self.dropped_terms
        if self.epsf_model_fit is not None:
            out["epsf_model_fit"] = self.epsf_model_fit
        if self.truth is not None:
            out["truth"] = {k: v.to_json() for k, v in self.truth.items()}
        if self.phase is not None:
            out["phase"] = _fields_json(self.phase)
        if self.reference_registration is not None:
            out["reference_registration"] = self.reference_registration
        out[SCHEMA_KEY] = SCHEMA_VERSION
        return out

    def budgets(self, algorithm: str) -> dict[str, Any]:
        """The uncertainty budgets of `algorithm` (``{figure key: budget}``; {} if none)."""
        return _dict(_dict(self.uncertainty.get("algorithms")).get(algorithm))

    @property
    def default(self) -> AlgorithmFigures | None:
        """The default algorithm's row (None when it names no stored row)."""
        name = self.default_algorithm
        return self.algorithms.get(name) if isinstance(name, str) else None


def _fields_json(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}
