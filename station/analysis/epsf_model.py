"""Physical ePSF model fitted to the measured reference grid: pupil phase (Zernike, Noll order,
waves RMS) + square pixel active area (fill factor), by Fraunhofer diffraction (FFT).

Why: the ePSF of a real pixel is not band limited to the M x M grid's Nyquist frequency (the
pixel aperture's spectrum decays slowly), so sinc resampling of the grid aliases. A model with a
few parameters, fitted to the grid's samples, is evaluated on a much finer grid; the measured
grid's residual from the model (smooth, small) is sinc-interpolated and added back, so what the
model misses is still taken from the data.

Fine grid: ``q`` samples per px (a multiple of 16 and of M, above twice the optical cut-off), a
field of view of at least 9 px and 96 lambda F, positions ``(i - P/2) / q`` px about the PSF
origin (chief ray). The pixel aperture and the star's sub-sample shift are applied in the
Fourier domain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.fft
from scipy.optimize import least_squares

from station.analysis.epsf import GridOffsets, ReferenceEpsf, build_reference_epsf
from station.analysis.epsf_resample import kernel_weights, render
from station.analysis.linear_solve import require_small, solve_least_squares
from station.analysis.shift_fit import fit_shift
from station.errors import AnalysisError


@dataclass(frozen=True)
class PupilOptics:
    """Known optics: F-number, pixel pitch (um), wavelengths (nm) with weights, obscuration
    (fraction of the pupil radius), and the Noll terms to fit (tilts excluded: they are a shift).

    Pixel response beyond the square active area, held fixed in a fit (0: none; fitted values
    come from `station.analysis.epsf_order`): charge diffusion variance (px**2, a Gaussian
    ``exp(-2 pi**2 var k**2)`` on the transfer function) and a linear intra-pixel sensitivity
    gradient (relative sensitivity change per px along x and y, ``1 + g_x u + g_y v`` over the
    active area, u, v in px from the pixel centre)."""

    f_number: float
    pitch_um: float
    wavelengths_nm: tuple[float, ...] = (600.0,)
    weights: tuple[float, ...] = (1.0,)
    obscuration: float = 0.0
    noll: tuple[int, ...] = (4, 5, 6, 7, 8, 11)
    diffusion_var_px2: float = 0.0
    gradient_x_per_px: float = 0.0
    gradient_y_per_px: float = 0.0


PIXEL_TERMS = ("diffusion_var_px2", "gradient_x_per_px", "gradient_y_per_px")
PIXEL_BOUNDS = {
    "diffusion_var_px2": (0.0, 0.25),
    "gradient_x_per_px": (-1.0, 1.0),
    "gradient_y_per_px": (-1.0, 1.0),
}


_LINEAR_QUANTITY = "the pupil model's flux and background on the reference grid"
_LINEAR_ACQUIRE = "the model image is flat over the window: check the optics and the reference grid"
PIXEL_CYCLES = 12  # registration cycles with free pixel-response terms


def free_pixel_terms(optics: PupilOptics) -> tuple[str, ...]:
    """The pixel-response terms a fit frees: those the optics set to non-zero (a grown model).

    Parameters
    ----------
    optics : PupilOptics
        The optics with their pixel-response terms.

    Returns
    -------
    tuple of str
        The names among `PIXEL_TERMS` whose value is not 0, in that order.
    """
    return tuple(k for k in PIXEL_TERMS if getattr(optics, k) != 0.0)


def noll_to_nm(j: int) -> tuple[int, int]:
    """Noll index -> (n, m); m > 0 cosine (even j), m < 0 sine (odd j).

    Parameters
    ----------
    j : int
        Noll index (1: piston).

    Returns
    -------
    (int, int)
        Radial order n and azimuthal frequency m.
    """
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    k = j - n * (n + 1) // 2 - 1
    m_abs = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    if m_abs == 0:
        return n, 0
    return n, m_abs if j % 2 == 0 else -m_abs


def zernike(j: int, rho: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Noll-normalised Zernike polynomial (unit RMS over the unit disc).

    Parameters
    ----------
    j : int
        Noll index.
    rho, theta : array, any shape (the same)
        Pupil radius (1 at the edge) and azimuth (rad).

    Returns
    -------
    array, same shape
        The polynomial (unit RMS: a coefficient in waves RMS times it gives waves).
    """
    n, m = noll_to_nm(j)
    ma = abs(m)
    radial = np.zeros_like(rho)
    for s in range((n - ma) // 2 + 1):
        c = (-1) ** s * math.factorial(n - s)
        c /= (
            math.factorial(s)
            * math.factorial((n + ma) // 2 - s)
            * math.factorial((n - ma) // 2 - s)
        )
        radial += c * rho ** (n - 2 * s)
    if m == 0:
        return math.sqrt(n + 1) * radial
    ang = np.cos(ma * theta) if m > 0 else np.sin(ma * theta)
    return math.sqrt(2 * (n + 1)) * radial * ang


class _Engine:
    """FFT machinery for one optics and reference grid: ePSF on the fine grid for parameters.

    The pupil is non-zero only in a disc much smaller than the FFT field, so the phase is
    evaluated on the disc's bounding box only; the PSF and ePSF are real, so their transforms
    are half spectra (``rfft2``): `kx` and `ky` are the frequencies (cycles/px) of that half
    spectrum's columns and rows."""

    def __init__(self, optics: PupilOptics, window_px: int, m_ref: int) -> None:
        self.optics = optics
        lam_f_px = [lam * 1e-3 * optics.f_number / optics.pitch_um for lam in optics.wavelengths_nm]
        step = math.lcm(16, m_ref)
        self.q = step * max(1, math.ceil(2.2 / min(lam_f_px) / step))
        fov_px = max(window_px + 2, math.ceil(96 * max(lam_f_px)))
        self.size = self.q * fov_px + (self.q * fov_px) % 2
        p = self.size
        idx = np.arange(p) - p // 2
        self.pupils = []
        for lf, wt in zip(lam_f_px, optics.weights, strict=True):
            half_diam = p / (self.q * lf) / 2.0  # pupil radius in samples
            box = np.flatnonzero(np.abs(idx / half_diam) <= 1.0)  # the disc's rows and columns
            lo, hi = int(box[0]), int(box[-1]) + 1
            yy, xx = np.meshgrid(idx[lo:hi] / half_diam, idx[lo:hi] / half_diam, indexing="ij")
            rho = np.hypot(xx, yy)
            inside = (rho <= 1.0) & (rho >= optics.obscuration)
            theta = np.arctan2(yy, xx)
            basis = np.stack([zernike(j, rho[inside], theta[inside]) for j in optics.noll])
            self.pupils.append((lo, hi, inside, basis, wt / sum(optics.weights)))
        self.kx = scipy.fft.rfftfreq(p, d=1.0 / self.q)[None, :]
        self.ky = scipy.fft.fftfreq(p, d=1.0 / self.q)[:, None]

    def otf(self, coefs: np.ndarray) -> np.ndarray:
        """Polychromatic optical transfer function, half spectrum (``rfft2`` of the PSF whose
        sum is 1, so DC = 1)."""
        p = self.size
        psf = np.zeros((p, p))
        for lo, hi, inside, basis, wt in self.pupils:
            # the pupil field (zero outside the disc) transformed along x on the disc's rows
            # only, then along y on the whole field; where the disc sits in the field changes
            # only the phase of the amplitude, not the intensity
            rows = np.zeros((hi - lo, p), complex)
            rows[:, lo:hi][inside] = np.exp(2j * np.pi * (coefs @ basis))
            half = np.zeros((p, p), complex)
            half[lo:hi] = scipy.fft.fft(rows, axis=1)
            amp = scipy.fft.fft(half, axis=0)
            inten = amp.real**2 + amp.imag**2
            psf += wt * inten / inten.sum()
        return scipy.fft.rfft2(psf)

    def pixel_factors(self, aperture_px, pixel=None) -> tuple[np.ndarray, ...]:
        """Factors of the pixel response's transfer function (product 1 at k = 0): the square
        active area of side ``aperture_px`` and, where ``pixel = (diffusion_var_px2,
        gradient_x_per_px, gradient_y_per_px)`` (default: the optics' values) is not all 0, the
        diffusion Gaussian and the gradient's first-moment term (the ePSF correlates the PSF with
        the response, hence the sign)."""
        if pixel is None:
            o = self.optics
            pixel = (o.diffusion_var_px2, o.gradient_x_per_px, o.gradient_y_per_px)
        var, gx, gy = pixel
        if var == 0.0 and gx == 0.0 and gy == 0.0:
            return np.sinc(aperture_px * self.kx), np.sinc(aperture_px * self.ky)

        def axis(k, g):
            x = aperture_px * k
            safe = np.where(x == 0.0, 1.0, x)
            dsinc = np.where(x == 0.0, 0.0, (np.cos(np.pi * x) - np.sinc(x)) / safe)
            return np.sinc(x) - g * 1j * aperture_px / (2 * np.pi) * dsinc

        diffusion = np.exp(-2 * np.pi**2 * var * (self.kx**2 + self.ky**2))
        return axis(self.kx, gx), axis(self.ky, gy), diffusion

    def epsf(self, coefs, aperture_px, sx, sy, pixel=None) -> np.ndarray:
        """ePSF (unit sum over the fine grid times q**2) at fine positions, star at (sx, sy);
        ``pixel`` as in `pixel_factors`."""
        spec = self.otf(coefs)
        row_factor = np.exp(-2j * np.pi * self.ky * sy)
        col_factor = np.exp(-2j * np.pi * self.kx * sx)
        for factor in self.pixel_factors(aperture_px, pixel):
            if factor.shape[0] == 1:
                col_factor = col_factor * factor
            elif factor.shape[1] == 1:
                row_factor = row_factor * factor
            else:
                spec = spec * factor
        spec = spec * row_factor * col_factor
        img = scipy.fft.fftshift(scipy.fft.irfft2(spec, s=(self.size, self.size)))
        return img * self.q**2

    def positions_px(self) -> np.ndarray:
        return (np.arange(self.size) - self.size // 2) / self.q


def _sample(
    engine: _Engine, img: np.ndarray, u0: float, v0: float, n_u: int, n_v: int, m: int
) -> np.ndarray:
    """Fine image at positions u0 + k/m (grid-aligned), ``[n_v, n_u]``."""
    stride = engine.q // m
    i0 = round(u0 * engine.q) + engine.size // 2
    j0 = round(v0 * engine.q) + engine.size // 2
    if min(i0, j0) < 0 or max(i0 + (n_u - 1) * stride, j0 + (n_v - 1) * stride) >= engine.size:
        raise AnalysisError("reference window larger than the model's field; report this bug.")
    return img[j0 : j0 + n_v * stride : stride, i0 : i0 + n_u * stride : stride]


@dataclass
class PupilModel:
    """Fitted model: Zernike coefficients (waves RMS), fill factor, and where the reference star
    position sits relative to the PSF origin (``shift_x_px, shift_y_px``)."""

    optics: PupilOptics
    zernike_waves_rms: dict[int, float]
    fill_factor: float
    shift_x_px: float
    shift_y_px: float
    flux: float
    background: float
    rms_residual: float  # of the fit, relative to the reference's peak
    info: dict = field(default_factory=dict)

    def parameter_vector(self) -> np.ndarray:
        """The fit's parameters: Zernike terms (waves RMS, in ``optics.noll`` order), the square
        root of the fill factor (the aperture side, px) and the shift (px).

        Returns
        -------
        array [len(optics.noll) + 3]
            ``(z_j..., sqrt(fill_factor), shift_x_px, shift_y_px)``.
        """
        return np.r_[
            [self.zernike_waves_rms.get(j, 0.0) for j in self.optics.noll],
            math.sqrt(self.fill_factor),
            self.shift_x_px,
            self.shift_y_px,
        ]

    @classmethod
    def from_parameters(
        cls, optics: PupilOptics, params, lin, rms_residual: float, info: dict
    ) -> PupilModel:
        """The model of `parameter_vector` ``params`` (its first ``len(optics.noll) + 3``
        values), with ``lin = (flux, background)`` from the linear solve.

        Parameters
        ----------
        optics : PupilOptics
            The optics the parameters belong to.
        params, lin : array [>= len(optics.noll) + 3], (float, float)
            `parameter_vector` values (waves RMS, px); flux and background (sample units).
        rms_residual, info : float, dict
            RMS residual of the fit relative to the reference's peak; fit diagnostics.

        Returns
        -------
        PupilModel
            The model.
        """
        n_z = len(optics.noll)
        return cls(
            optics=optics,
            zernike_waves_rms={j: float(c) for j, c in zip(optics.noll, params[:n_z], strict=True)},
            fill_factor=float(params[n_z] ** 2),
            shift_x_px=float(params[n_z + 1]),
            shift_y_px=float(params[n_z + 2]),
            flux=float(lin[0]),
            background=float(lin[1]),
            rms_residual=rms_residual,
            info=info,
        )

    def start_parameters(self) -> dict:
        """What another fit can start from (`start_model`), JSON-ready: Zernike terms (waves
        RMS, by Noll index), fill factor and shift (px).

        Returns
        -------
        dict
            ``zernike_waves_rms`` (by Noll index as str), ``fill_factor``, ``shift_x_px``,
            ``shift_y_px``.
        """
        return {
            "zernike_waves_rms": {str(j): c for j, c in self.zernike_waves_rms.items()},
            "fill_factor": self.fill_factor,
            "shift_x_px": self.shift_x_px,
            "shift_y_px": self.shift_y_px,
        }

    def tabulate(
        self, reference: ReferenceEpsf, oversampling: int = 16, residual_correction: bool = True
    ) -> ReferenceEpsf:
        """The model ePSF on a grid ``oversampling`` times finer per px than the pixel, over the
        reference's span and in its coordinates, plus (optionally) the sinc-interpolated
        residual of the reference from the model.

        Parameters
        ----------
        reference : ReferenceEpsf
            The measured reference: its span, origin and coordinates.
        oversampling : int
            Samples per px of the table.
        residual_correction : bool
            Add the reference's residual from the model, sinc-interpolated.

        Returns
        -------
        ReferenceEpsf
            The table [n_v, n_u] (sum ``oversampling**2``), Lanczos half-width 4, the model in its
            provenance.
        """
        rows, cols = reference.samples.shape
        m = reference.oversampling
        h_px = rows // m
        engine = _Engine(self.optics, max(rows, cols) // m, math.lcm(m, oversampling))
        coefs = np.array([self.zernike_waves_rms[j] for j in self.optics.noll])
        aperture = math.sqrt(self.fill_factor)
        u0, v0 = reference.origin_x_px, reference.origin_y_px
        fu = (u0 * oversampling) % 1.0 / oversampling
        fv = (v0 * oversampling) % 1.0 / oversampling
        img = engine.epsf(coefs, aperture, self.shift_x_px - fu, self.shift_y_px - fv)
        n_u = (cols - 1) * oversampling // m + 1
        n_v = (rows - 1) * oversampling // m + 1
        fine = self.flux * _sample(engine, img, u0 - fu, v0 - fv, n_u, n_v, oversampling)
        fine = fine + self.background
        info = {
            "model": "pupil Zernike + square aperture",
            "oversampling": oversampling,
            "residual_correction": residual_correction,
            "window_px": h_px,
        }
        if residual_correction:
            coarse = self.flux * _sample(engine, img, u0 - fu, v0 - fv, cols, rows, m)
            resid = reference.samples - (coarse + self.background)
            tf = np.arange(n_u) / oversampling
            tc = np.arange(cols) / m
            kx, _ = kernel_weights(tf[:, None] - tc[None, :], 1.0 / m, reference.half_width)
            tfy = np.arange(n_v) / oversampling
            tcy = np.arange(rows) / m
            ky, _ = kernel_weights(tfy[:, None] - tcy[None, :], 1.0 / m, reference.half_width)
            fine = fine + ky @ resid @ kx.T
        samples = fine * (oversampling**2 / fine.sum())
        u = u0 + np.arange(n_u) / oversampling
        v = v0 + np.arange(n_v) / oversampling
        cx = float(np.sum(samples * u[None, :]) / samples.sum())
        cy = float(np.sum(samples * v[:, None]) / samples.sum())
        prov = dict(reference.provenance)
        prov.update(
            epsf_model={
                **info,
                "zernike_waves_rms": dict(self.zernike_waves_rms),
                "fill_factor": self.fill_factor,
                "rms_residual": self.rms_residual,
            }
        )
        return ReferenceEpsf(
            samples, oversampling, u0, v0, cx, cy, reference.flux_adu, prov, half_width=4.0
        )


def start_model(parameters: dict, optics: PupilOptics) -> PupilModel:
    """A model to start `fit_pupil_model` from, from `PupilModel.start_parameters` (flux,
    background and residual unknown: NaN).

    Parameters
    ----------
    parameters : dict
        `PupilModel.start_parameters` of an earlier fit.
    optics : PupilOptics
        The optics of the new fit.

    Returns
    -------
    PupilModel
        The start model (flux, background and residual nan).
    """
    zernike = {int(j): float(c) for j, c in parameters["zernike_waves_rms"].items()}
    nan = float("nan")
    return PupilModel(
        optics=optics,
        zernike_waves_rms=zernike,
        fill_factor=float(parameters["fill_factor"]),
        shift_x_px=float(parameters["shift_x_px"]),
        shift_y_px=float(parameters["shift_y_px"]),
        flux=nan,
        background=nan,
        rms_residual=nan,
    )


def fit_pupil_model(
    reference: ReferenceEpsf,
    optics: PupilOptics,
    defocus_guesses_waves: tuple[float, ...] = (0.15, 0.35, 0.6, 0.9, 1.3),
    start: PupilModel | None = None,
) -> PupilModel:
    """Fit the pupil model to `reference`'s samples, flux and background solved linearly.

    Parameters
    ----------
    reference, optics, defocus_guesses_waves, start
        The grid; the optics with the terms to fit; defocus starts (waves RMS); a start model.

    Returns
    -------
    PupilModel
        Zernike terms (waves RMS; of the two twins, the one with defocus >= 0), fill factor,
        shift (px); its optics hold the pixel terms."""
    rows, cols = reference.samples.shape
    m = reference.oversampling
    engine = _Engine(optics, max(rows, cols) // m, m)
    data = reference.samples
    u0, v0 = reference.origin_x_px, reference.origin_y_px
    fu = (u0 * m) % 1.0 / m
    fv = (v0 * m) % 1.0 / m
    n_z = len(optics.noll)
    free = free_pixel_terms(optics)
    pixel0 = [getattr(optics, k) for k in free]

    def pixel_of(params):
        values = dict(zip(free, params[n_z + 3 :], strict=True))
        return tuple(values.get(k, getattr(optics, k)) for k in PIXEL_TERMS)

    def model_and_linear(params):
        coefs, aperture, sx, sy = params[:n_z], params[n_z], params[n_z + 1], params[n_z + 2]
        img = engine.epsf(coefs, aperture, sx - fu, sy - fv, pixel_of(params))
        s = _sample(engine, img, u0 - fu, v0 - fv, cols, rows, m).ravel()
        design = np.stack([s, np.ones_like(s)], axis=1)
        lin = solve_least_squares(
            design, data.ravel(), _LINEAR_QUANTITY, _LINEAR_ACQUIRE, ["flux", "background"]
        ).coef
        return design @ lin, lin

    def resid(params):
        return model_and_linear(params)[0] - data.ravel()

    i4 = optics.noll.index(4) if 4 in optics.noll else None
    starts = []
    if start is not None:
        starts.append((0.0, np.r_[replace(start, optics=optics).parameter_vector(), pixel0]))
        defocus_guesses_waves = ()
    for d in defocus_guesses_waves:
        p = np.r_[np.zeros(n_z + 3), pixel0]
        p[n_z] = 0.9
        p[n_z + 1] = reference.centroid_x_px
        p[n_z + 2] = reference.centroid_y_px
        if i4 is not None:
            p[i4] = d
        starts.append((float(np.sum(resid(p) ** 2)), p))
    starts.sort(key=lambda t: t[0])
    lower = np.r_[np.full(n_z, -3.0), 0.05, -2.0, -2.0, [PIXEL_BOUNDS[k][0] for k in free]]
    upper = np.r_[np.full(n_z, 3.0), 1.0, 2.0, 2.0, [PIXEL_BOUNDS[k][1] for k in free]]
    best = None
    for sign in (1.0,) if start is not None else (1.0, -1.0):
        p0 = starts[0][1].copy()
        if i4 is not None:
            p0[i4] *= sign
        sol = least_squares(
            resid, p0, bounds=(lower, upper), x_scale="jac", xtol=1e-10, ftol=1e-12, diff_step=1e-4
        )
        if best is None or sol.cost < best.cost:
            best = sol
    x = _defocus_positive(best.x, optics.noll)
    _, lin = model_and_linear(x)
    fitted = dict(zip(free, map(float, x[n_z + 3 :]), strict=True))
    return PupilModel.from_parameters(
        replace(optics, **fitted),
        x,
        lin,
        float(np.sqrt(np.mean(best.fun**2)) / data.max()),
        {"nfev": int(best.nfev), "fft_size": engine.size, "samples_per_px": engine.q},
    )


def _defocus_positive(params: np.ndarray, noll: tuple[int, ...]) -> np.ndarray:
    """The fit's twin with defocus >= 0: on this centro-symmetric pupil, flipping the sign of
    every even-order term (n even: defocus, astigmatism, spherical) gives the same PSF, so an
    image cannot tell the two apart and the fit lands on either by rounding; the one reported
    is fixed by convention. ``params``: `PupilModel.parameter_vector` order (terms in ``noll``
    order first)."""
    if 4 not in noll or params[noll.index(4)] >= 0.0:
        return params
    z = params[: len(noll)]
    even = [noll_to_nm(j)[0] % 2 == 0 for j in noll]
    return np.r_[np.where(even, -z, z), params[len(noll) :]]


def register_with_pupil_model(
    images: np.ndarray,
    dx_px: np.ndarray,
    dy_px: np.ndarray,
    optics: PupilOptics,
    star_x: float | None = None,
    star_y: float | None = None,
    half_width: float | None = None,
    n_iter: int = 2,
    relative_flux: np.ndarray | None = None,
) -> tuple[GridOffsets, PupilModel]:
    """Actual offsets and relative fluxes of the M x M grid images ``[M*M, h, w]``, and the
    pupil model of the last cycle (fitted to the table built at the previous cycle's offsets).
    ``relative_flux``: the images' relative source fluxes when measured apart from the images
    (e.g. a lamp monitor; held, scaled to mean 1); None: fitted per image. A fitted flux trades
    with the spot's position and the model's fill factor where a small spot meets a low fill
    factor, and its error spoils the table (a 1.5 % spread on a steady lamp, Cao et al.'s lab).

    The pupil model is fitted to the interleaved table, then every image is fitted (shift, flux
    and background free, whole window) against the model tabulated 16 times per px (no residual
    correction, so the table's own errors do not come back); the table is rebuilt from those
    estimates and the cycle repeated ``n_iter`` times, `PIXEL_CYCLES` times where the optics
    free pixel-response terms (`free_pixel_terms`): an intra-pixel gradient trades with the
    offsets (part of its shape passes for a phase-dependent offset error), and the alternating
    fits close in on the joint solution slowly (from 0.7 of a 0.3 / px gradient to 0.96-0.99 in
    about 12 cycles). The mean offset error is set to zero (a common shift is not observable)
    and the mean relative flux to 1.

    Parameters
    ----------
    images : array [M*M, h, w]
        Averaged, dark-subtracted grid images (ADU).
    dx_px, dy_px : arrays [M*M]
        Commanded spot displacements (px).
    optics : PupilOptics
        The known optics.
    star_x, star_y, half_width
        As `epsf.build_reference_epsf` takes them (px; samples).
    n_iter, relative_flux : int, array [M*M] or None
        Cycles (see above); measured relative source fluxes, or None (fitted per image).

    Returns
    -------
    offsets, model : GridOffsets, PupilModel
        Actual offsets (px) and relative fluxes (mean 1); the pupil model of the last cycle.
    """
    imgs = np.asarray(images, float)
    k_img, h, w = imgs.shape
    dx = np.asarray(dx_px, float)
    dy = np.asarray(dy_px, float)
    sx = (w - 1) / 2.0 if star_x is None else float(star_x)
    sy = (h - 1) / 2.0 if star_y is None else float(star_y)
    held = None if relative_flux is None else np.asarray(relative_flux, float)
    if held is not None:
        held = held / held.mean()
    actual = None
    model = None
    cols = np.full(k_img, -sx)[:, None] + np.arange(w)[None, :]
    rows = np.full(k_img, -sy)[:, None] + np.arange(h)[None, :]
    for _ in range(PIXEL_CYCLES if free_pixel_terms(optics) else n_iter):
        ref = build_reference_epsf(imgs, dx, dy, sx, sy, half_width=half_width, actual=actual)
        model = fit_pupil_model(ref, optics, start=model)
        fine = model.tabulate(ref, residual_correction=False)
        table = fine.sampled()
        fit = fit_shift(table, imgs, cols[:, 0], rows[:, 0], dx.copy(), dy.copy(), n_iter=8)
        shift_x = fit.sx - np.mean(fit.sx - dx)
        shift_y = fit.sy - np.mean(fit.sy - dy)
        rel = fit.flux / fit.flux.mean() if held is None else held
        # move each image to its nominal node with the model: g + F (f(nominal) - f(actual))
        at_nominal = render(table, cols, rows, dx, dy, derivatives=False)[0]
        at_actual = render(table, cols, rows, shift_x, shift_y, derivatives=False)[0]
        moved = imgs / rel[:, None, None] + fit.flux.mean() * (at_nominal - at_actual)
        actual = GridOffsets(shift_x, shift_y, rel, "pupil-model registration", moved)
    require_small(
        "the pupil-model registration's offset error (estimated minus commanded)",
        np.stack([actual.dx_px - dx, actual.dy_px - dy]),
        what="the grid images do not fit the pupil model: check the optics and the reference grid",
    )
    return actual, model
