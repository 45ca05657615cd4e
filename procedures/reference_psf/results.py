"""The results section ``reference-psf``: the contract the report and the certificate summary
read (docs/results.md, "Reference ePSF").

Dataclasses with units in the field names; `to_json` gives the section as results.json holds
it, `from_json` reads a stored one, tolerating a missing key (None) or a value of the wrong type
(kept as stored; the report shows a dash). ``offset_registration`` (the record of
`procedures.reference_psf.analysis.register_offsets`) stays a JSON object.

`SCHEMA_VERSION` 1 is the section as the station has written it since the offset registration;
the stored section holds no version key (the runs written before this module are version 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

SCHEMA_VERSION = 1
SECTION = "reference-psf"


def _dict(value: Any) -> dict[str, Any]:
    return value if isinstance(value, dict) else {}


@dataclass
class ReferenceTruth:
    """The grid offsets scored against the simulator's true ones (px): the true offsets
    ``[n, 2]`` and the RMS (over images and both axes) of the commanded, the estimated and
    either registration method's offsets minus the true ones."""

    true_offsets_px: Any = None
    commanded_offset_error_rms_px: Any = None
    estimated_offset_error_rms_px: Any = None
    model_free_offset_error_rms_px: Any = None
    pupil_model_offset_error_rms_px: Any = None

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

    oversampling: Any = None
    window_px: Any = None
    centroid_px: Any = None
    window_origin_px: Any = None
    energy_above_nyquist: Any = None
    m_sufficient: Any = None
    recommended_m: Any = None
    spectrum_slope: Any = None
    estimated_offsets_px: Any = None
    commanded_offsets_px: Any = None
    flux_relative: Any = None
    flux_adu: Any = None
    offset_registration: dict[str, Any] = field(default_factory=dict)
    truth: ReferenceTruth | None = None

    @classmethod
    def from_json(cls, data: Any) -> ReferencePsfResults:
        """Read a stored section (tolerant: see the module docstring)."""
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
        """The section as results.json holds it (``truth`` only on a simulated bench)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "truth"}
        if self.truth is not None:
            out["truth"] = self.truth.to_json()
        return out
