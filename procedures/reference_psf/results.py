"""The results section ``reference-psf``: the contract the report and the certificate summary
read (docs/results.md, "Reference ePSF").

Dataclasses with units in the field names; `to_json` gives the section as results.json holds
it, `from_json` reads a stored one, tolerating a missing key (None) or a value of the wrong type
(kept as stored; the report shows a dash). ``offset_registration`` (the record of
`procedures.reference_psf.analysis.register_offsets`) stays a JSON object.

`SCHEMA_VERSION` 1 is the section as the station has written it since the offset registration.
`to_json` writes it as ``schema_version``; `from_json` reads a section without one (the runs
analysed before the key was written) as version 1 and refuses a newer one
(`procedures.results_schema`). The field types are what the analysis writes; a hand-edited value
of another type is kept as stored, not checked.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

from procedures.results_schema import SCHEMA_KEY, schema_version

SCHEMA_VERSION = 1
SECTION = "reference-psf"


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


@dataclass
class ReferenceTruth:
    """The grid offsets scored against the simulator's true ones (px): the true offsets
    ``[n, 2]`` and the RMS (over images and both axes) of the commanded, the estimated and
    either registration method's offsets minus the true ones."""

    true_offsets_px: list[list[float]] | None = None
    commanded_offset_error_rms_px: float | None = None
    estimated_offset_error_rms_px: float | None = None
    model_free_offset_error_rms_px: float | None = None
    pupil_model_offset_error_rms_px: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass
class ReferencePsfResults:
    """The section ``reference-psf``.

    `oversampling` M; `window_px` the reference window; `centroid_px` the reference's centroid
    (x, y) in its window; `window_origin_px` the window's sensor pixel (col, row);
    `energy_above_nyquist` the fraction of the spectrum's power above the grid's Nyquist,
    `m_sufficient` / `recommended_m` / `spectrum_slope` what it says of M; the grid images'
    `estimated_offsets_px` and `commanded_offsets_px` ``[M*M, 2]``, their `flux_relative`
    (mean 1) and the reference's total `flux_adu`.
    """

    oversampling: int | None = None
    window_px: int | None = None
    centroid_px: list[float] | None = None
    window_origin_px: list[int] | None = None
    energy_above_nyquist: float | None = None
    m_sufficient: bool | None = None
    recommended_m: int | None = None
    spectrum_slope: float | None = None
    estimated_offsets_px: list[list[float]] | None = None
    commanded_offsets_px: list[list[float]] | None = None
    flux_relative: list[float] | None = None
    flux_adu: float | None = None
    offset_registration: dict[str, Any] = field(default_factory=dict)
    truth: ReferenceTruth | None = None

    @classmethod
    def from_json(cls, data: Any) -> ReferencePsfResults:
        """Read a stored section (tolerant: see the module docstring); `ResultsSchemaTooNew`
        when it was written by a newer station."""
        schema_version(SECTION, data, SCHEMA_VERSION)
        data = _dict(data)
        names = {f.name for f in fields(cls)} - {"offset_registration", "truth"}
        truth = data.get("truth")
        truth_names = {f.name for f in fields(ReferenceTruth)}
        return cls(
            **{k: data[k] for k in names if k in data},
            offset_registration=_dict(data.get("offset_registration")),
            truth=None
            if truth is None
            else ReferenceTruth(**{k: v for k, v in _dict(truth).items() if k in truth_names}),
        )

    def to_json(self) -> dict[str, Any]:
        """The section as results.json holds it (``truth`` only on a simulated bench), with
        its schema version."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "truth"}
        if self.truth is not None:
            out["truth"] = self.truth.to_json()
        return {**out, SCHEMA_KEY: SCHEMA_VERSION}
