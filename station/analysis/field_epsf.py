"""Field-dependent ePSF references: one centroider per field position.

A distortion run may build, besides the centre reference, references at a few field points.
`FieldCentroiders` turns them into a centroider for any field position h (normalised: +-1 at the
array edges, `field_h_of_pixels`): the ``nearest`` reference, or (``epsf_model`` only) the pupil
model's Zernike terms and fill factor fitted as a quadratic in h per term and evaluated at the
point (``interpolate``, quantised to `FIELD_STEP`).

Centroids of the ``epsf_model`` algorithm are chief-ray positions: the fitted shift plus the pupil
model's origin (zero Zernike tilt), not the reference's centre of gravity, so a field-dependent
coma that moves the spot's centroid does not enter the camera model.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from station.analysis import geometry
from station.analysis.centroid_fit import EpsfModelCentroider, ResamplingCentroider
from station.analysis.centroiders import make_centroider
from station.analysis.epsf_model import PupilModel, PupilOptics, fit_pupil_model, start_model
from station.analysis.linear_solve import solve_least_squares

FIELD_STEP = 0.02  # field quantisation (normalised) of interpolated references


class ChiefRayCentroider:
    """A resampling centroider whose positions are moved by a fixed (dx, dy) px: from the
    reference's centre of gravity to the pupil model's origin (chief ray)."""

    def __init__(self, centroider, offset_px) -> None:
        self.centroider = centroider
        self.offset_px = np.asarray(offset_px, dtype=float)

    def __call__(self, windows, col0, row0, **kw):
        result = self.centroider(windows, col0, row0, **kw)
        result.x_px = result.x_px + self.offset_px[0]
        result.y_px = result.y_px + self.offset_px[1]
        return result


def chief_ray_centroider(centroider: ResamplingCentroider, model: PupilModel) -> ChiefRayCentroider:
    """`centroider` moved from its reference's centre of gravity to `model`'s chief ray.

    Parameters
    ----------
    centroider : ResamplingCentroider
        A centroider on a reference ePSF.
    model : PupilModel
        The pupil model fitted to that reference (its shift in px).

    Returns
    -------
    ChiefRayCentroider
        The centroider whose positions (px) are moved by ``model.shift - reference CoG``.
    """
    ref = centroider.reference
    return ChiefRayCentroider(
        centroider, (model.shift_x_px - ref.centroid_x_px, model.shift_y_px - ref.centroid_y_px)
    )


def field_basis(h: np.ndarray, n_refs: int) -> np.ndarray:
    """Quadratic field terms [n, k] of normalised field points h [n, 2]; the cross term only with
    at least 6 references (4 on the axes + the centre determine the other 5 exactly).

    Parameters
    ----------
    h : array [n, 2]
        Normalised field points (+-1 at the array edges).
    n_refs : int
        Number of references (at most that many terms are kept).

    Returns
    -------
    array [n, k]
        Columns ``1, hx, hy, hx^2, hy^2[, hx hy]``, the first ``k = max(1, min(n_refs, 6))``.
    """
    hx, hy = h[:, 0], h[:, 1]
    terms = [np.ones_like(hx), hx, hy, hx**2, hy**2]
    if n_refs >= 6:
        terms.append(hx * hy)
    return np.column_stack(terms)[:, : max(1, min(n_refs, 6))]


def field_h_of_pixels(pixels, width_px: int, height_px: int) -> np.ndarray:
    """Normalised field [n, 2] of pixels [n, 2]: +-1 at the array edges.

    Parameters
    ----------
    pixels : array [n, 2]
        Points ``(x, y)`` in px (pixel centres at integers).
    width_px, height_px : int
        Size of the array (px).

    Returns
    -------
    array [n, 2]
        ``(pixels - centre) / centre``, centre ``((W - 1) / 2, (H - 1) / 2)``.
    """
    centre = geometry.array_centre_px(width_px, height_px)
    return (np.atleast_2d(np.asarray(pixels, dtype=float)) - centre) / centre


def _registration_model(reference, optics: PupilOptics) -> PupilModel | None:
    """The pupil model the reference's offset registration fitted (a start for the fit here),
    if it recorded one with the same Noll terms."""
    params = reference.provenance.get("offset_registration", {}).get("pupil_model")
    if params is None or sorted(int(j) for j in params["zernike_waves_rms"]) != sorted(optics.noll):
        return None
    return start_model(params, optics)


class FieldCentroiders:
    """Centroider for a field position from one or several references (field h, normalised).

    `references`: [(h (2,), ReferenceEpsf)], the centre first. `optics`: the bench's known optics
    (pupil model fits of ``epsf_model``). `mode`: ``nearest`` reference, or ``interpolate``
    (epsf_model only): the pupil model's Zernike terms and fill factor fitted as a quadratic
    across the field, evaluated at the point (quantised to `FIELD_STEP`).
    """

    def __init__(
        self,
        algorithm: str,
        optics: PupilOptics,
        references,
        noise,
        mode: str = "interpolate",
    ):
        self.field_h = np.array([h for h, _ in references], dtype=float)
        self.references = [ref for _, ref in references]
        self.noise = noise
        self.mode = mode if algorithm == "epsf_model" and len(references) > 1 else "nearest"
        self.models: list[PupilModel] = []
        self.centroiders = []
        for ref in self.references:
            if algorithm != "epsf_model":
                self.centroiders.append(make_centroider(algorithm, reference=ref, noise=noise))
                continue
            start = self.models[0] if self.models else _registration_model(ref, optics)
            model = fit_pupil_model(ref, optics, start=start)
            self.models.append(model)
            self.centroiders.append(
                chief_ray_centroider(EpsfModelCentroider(ref, noise, model=model), model)
            )
        self._cache: dict[tuple[int, int], Any] = {}
        if self.mode == "interpolate":
            params = np.array(
                [
                    [*(m.zernike_waves_rms[j] for j in m.optics.noll), m.fill_factor]
                    for m in self.models
                ]
            )
            basis = field_basis(self.field_h, len(self.models))
            self._coef = solve_least_squares(
                basis,
                params,
                "the field interpolation of the pupil-model parameters",
                "measure reference PSFs at more, and more widely spread, field positions",
            ).coef

    def nearest(self, h) -> int:
        """Index of the reference nearest the field point `h`.

        Parameters
        ----------
        h : array [2]
            Normalised field point.

        Returns
        -------
        int
            Index into `references` (Euclidean distance in h).
        """
        return int(np.argmin(np.linalg.norm(self.field_h - np.asarray(h), axis=1)))

    def __call__(self, h):
        k = self.nearest(h)
        if self.mode == "nearest":
            return self.centroiders[k]
        key = (int(round(h[0] / FIELD_STEP)), int(round(h[1] / FIELD_STEP)))
        if key not in self._cache:
            hq = np.array([key]) * FIELD_STEP
            values = (field_basis(hq, len(self.models)) @ self._coef)[0]
            near = self.models[k]
            model = PupilModel(
                optics=near.optics,
                zernike_waves_rms=dict(zip(near.optics.noll, values[:-1].tolist(), strict=True)),
                fill_factor=float(np.clip(values[-1], 0.05, 1.0)),
                shift_x_px=near.shift_x_px,
                shift_y_px=near.shift_y_px,
                flux=near.flux,
                background=near.background,
                rms_residual=near.rms_residual,
            )
            fine = model.tabulate(self.references[k], residual_correction=False)
            self._cache[key] = chief_ray_centroider(
                ResamplingCentroider(fine, noise=self.noise), model
            )
        return self._cache[key]

    def summary(self) -> dict[str, Any]:
        """What the run file records of the field references.

        Returns
        -------
        dict
            ``mode`` (``nearest`` or ``interpolate``), ``field_h`` ([n, 2] normalised) and, for
            ``epsf_model``, ``zernike_waves_rms`` per reference (waves RMS by Noll index).
        """
        out: dict[str, Any] = {"mode": self.mode, "field_h": self.field_h.tolist()}
        if self.models:
            out["zernike_waves_rms"] = [
                {str(j): c for j, c in m.zernike_waves_rms.items()} for m in self.models
            ]
        return out
