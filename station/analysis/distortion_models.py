"""Distortion fields ``delta(ideal)`` of the camera models (He et al. eq. 8-11).

Every field maps ideal image points [n, 2] in mm about the principal point to a displacement
[n, 2] in mm, *distorted = ideal + delta(ideal)*, and gives its Jacobians with respect to its
parameters ([n, 2, k]) and to the image point ([n, 2, 2]).

- `BrownDistortion`: k1, k2, k3 (mm^-2, mm^-4, mm^-6), p1, p2 (mm^-1), p3 (mm^-2) of eq. 8.
- `PolynomialDistortion`: 2-D polynomial of order 3 to 5 (eq. 9) on points normalised by
  `norm_mm` (the half diagonal of the array, so the sensor lies in the unit circle); coefficients
  in mm.
- `ZernikeDistortion`: polar Zernike terms about the principal point (eq. 10-11) on the same
  normalised points, one expansion for dx and one for dy; coefficients in mm.

Terms degenerate with the pinhole and the mount are left out, so that the focal length and the
principal point mean the same in every model: constants (principal point), the isotropic scale
(focal length), the rotation (roll misalignment) and, when the misalignment is fitted, the two
quadratic fields ``(x^2, x y)`` and ``(x y, y^2)`` that a small tilt of the sensor produces under
perspective (a tilt ``d`` moves a point by ``-f d - (d / f)(x^2, x y)``: with free quadratic terms a
principal-point shift, a tilt and a quadratic field would be interchangeable). The quadratic
space kept holds the eq. 8 decentring patterns ``p1 (3x^2 + y^2, 2xy)`` and
``p2 (2xy, x^2 + 3y^2)``, so Brown-family data give the same principal point in every model, and
the two fields of ``dx + i dy = (x - i y)^2``, orthogonal on the unit disk to the decentring and
tilt fields. The principal point and the tilt are then told apart only by perspective against the
decentring terms (as in eq. 8): expect principal-point standard errors of pixels, not tenths.
"""

from __future__ import annotations

from math import comb, factorial

import numpy as np

from station.analysis.linear_solve import solve_least_squares
from station.errors import AnalysisError

_BASIS = "the Zernike field basis in monomials"
_BASIS_ADVICE = "the basis construction is fixed: report this as a bug"


class BrownDistortion:
    """He et al. eq. 8 radial (k1 k2 k3) and decentring (p1 p2 p3) distortion, mm units."""

    def __init__(self, fit_p3: bool = True) -> None:
        self.fit_p3 = fit_p3
        self.names = ["k1", "k2", "k3", "p1", "p2"] + (["p3"] if fit_p3 else [])

    @property
    def n_params(self) -> int:
        return len(self.names)

    def coefficients(self, d: np.ndarray) -> tuple[float, ...]:
        """(k1, k2, k3, p1, p2, p3) from the parameter vector (p3 = 0 when not fitted).

        Parameters
        ----------
        d : array [n_params]
            ``(k1, k2, k3, p1, p2[, p3])`` in mm units (mm^-2, mm^-4, mm^-6, mm^-1, mm^-1, mm^-2).

        Returns
        -------
        tuple of 6 float
            ``(k1, k2, k3, p1, p2, p3)``.
        """
        d = np.asarray(d, dtype=float)
        return (*d[:5], d[5] if self.fit_p3 else 0.0)

    def delta(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Eq. 8 displacement: radial ``(x, y) (k1 r^2 + k2 r^4 + k3 r^6)`` plus decentring.

        Parameters
        ----------
        xy_mm, d : array [n, 2], array [n_params]
            Ideal points (mm) about the principal point; the parameters (`coefficients`).

        Returns
        -------
        array [n, 2]
            The displacement (mm): *distorted = ideal + delta*.
        """
        k1, k2, k3, p1, p2, p3 = self.coefficients(d)
        x, y = xy_mm[:, 0], xy_mm[:, 1]
        r2 = x * x + y * y
        radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
        dec = 1.0 + p3 * r2
        tx = p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
        ty = 2 * p1 * x * y + p2 * (r2 + 2 * y * y)
        return np.column_stack([x * radial + tx * dec, y * radial + ty * dec])

    def jac_params(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        """d delta / d parameters at ideal points (the decentring part depends on p3).

        Parameters
        ----------
        xy_mm, d : array [n, 2], array [n_params]
            Ideal points in mm and the parameter vector.

        Returns
        -------
        array [n, 2, n_params]
            ``[point, component, parameter]`` (mm per parameter unit).
        """
        _, _, _, p1, p2, p3 = self.coefficients(d)
        x, y = xy_mm[:, 0], xy_mm[:, 1]
        r2 = x * x + y * y
        dec = 1.0 + p3 * r2
        cols = [
            (x * r2, y * r2),
            (x * r2**2, y * r2**2),
            (x * r2**3, y * r2**3),
            ((r2 + 2 * x * x) * dec, 2 * x * y * dec),
            (2 * x * y * dec, (r2 + 2 * y * y) * dec),
        ]
        if self.fit_p3:
            tx = p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
            ty = 2 * p1 * x * y + p2 * (r2 + 2 * y * y)
            cols.append((tx * r2, ty * r2))
        return np.stack([np.stack(c, axis=-1) for c in cols], axis=-1)

    def jac_xy(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        """d delta / d ideal point, for Newton inversions and the fit's Jacobian.

        Parameters
        ----------
        xy_mm : array [n, 2]
            Where: ideal points, mm.
        d : array [n_params]
            Parameter vector of `coefficients`.

        Returns
        -------
        array [n, 2, 2]
            ``[point, component, coordinate]``, dimensionless (mm per mm).
        """
        k1, k2, k3, p1, p2, p3 = self.coefficients(d)
        x, y = xy_mm[:, 0], xy_mm[:, 1]
        r2 = x * x + y * y
        radial = k1 * r2 + k2 * r2**2 + k3 * r2**3
        dradial_dr2 = k1 + 2 * k2 * r2 + 3 * k3 * r2**2
        dec = 1.0 + p3 * r2
        tx = p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
        ty = 2 * p1 * x * y + p2 * (r2 + 2 * y * y)
        j = np.empty((len(x), 2, 2))
        j[:, 0, 0] = radial + 2 * x * x * dradial_dr2 + (6 * p1 * x + 2 * p2 * y) * dec
        j[:, 0, 0] += 2 * p3 * x * tx
        j[:, 0, 1] = 2 * x * y * dradial_dr2 + (2 * p1 * y + 2 * p2 * x) * dec + 2 * p3 * y * tx
        j[:, 1, 0] = 2 * x * y * dradial_dr2 + (2 * p1 * y + 2 * p2 * x) * dec + 2 * p3 * x * ty
        j[:, 1, 1] = radial + 2 * y * y * dradial_dr2 + (2 * p1 * x + 6 * p2 * y) * dec
        j[:, 1, 1] += 2 * p3 * y * ty
        return j


def _monomials(order: int) -> list[tuple[int, int]]:
    """Exponents (a, b) of x^a y^b with a + b <= order, by degree."""
    return [(deg - b, b) for deg in range(order + 1) for b in range(deg + 1)]


class _MonomialFieldDistortion:
    """A field linear in its parameters: ``delta = sum_k d_k F_k(x / norm, y / norm)`` mm.

    Each basis field ``F_k`` is a pair of polynomials (u, v) given by coefficients on the
    monomials of `exponents`: ``basis[k, component, monomial]``.
    """

    def __init__(self, exponents, basis: np.ndarray, names: list[str], norm_mm: float) -> None:
        if norm_mm <= 0:
            raise AnalysisError(
                f"norm_mm must be > 0, got {norm_mm}; pass the half diagonal in mm."
            )
        self.exponents = np.asarray(exponents, dtype=int)
        self.basis = np.asarray(basis, dtype=float)
        self.names = list(names)
        self.norm_mm = float(norm_mm)

    @property
    def n_params(self) -> int:
        return len(self.names)

    def _values(self, xy_mm: np.ndarray, dx: int = 0, dy: int = 0) -> np.ndarray:
        """Monomials (or their d/dx^, d/dy^ derivatives) at normalised points, [n, n_mono]."""
        order = int(self.exponents.max())
        xp = np.cumprod(
            np.column_stack([np.ones(len(xy_mm))] + [xy_mm[:, 0] / self.norm_mm] * order), axis=1
        )
        yp = np.cumprod(
            np.column_stack([np.ones(len(xy_mm))] + [xy_mm[:, 1] / self.norm_mm] * order), axis=1
        )
        a, b = self.exponents[:, 0], self.exponents[:, 1]
        coef = np.ones(len(a))
        if dx:
            coef = a.astype(float)
            a = np.maximum(a - 1, 0)
        if dy:
            coef = b.astype(float)
            b = np.maximum(b - 1, 0)
        return coef * xp[:, a] * yp[:, b]

    def jac_params(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        v = self._values(xy_mm)
        return np.einsum("nm,kcm->nck", v, self.basis)

    def delta(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        return self.jac_params(xy_mm, d) @ np.asarray(d, dtype=float)

    def jac_xy(self, xy_mm: np.ndarray, d: np.ndarray) -> np.ndarray:
        coef = np.einsum("k,kcm->cm", np.asarray(d, dtype=float), self.basis)
        vx = self._values(xy_mm, dx=1) @ coef.T / self.norm_mm  # [n, component]
        vy = self._values(xy_mm, dy=1) @ coef.T / self.norm_mm
        return np.stack([vx, vy], axis=-1)


def _field(exponents, terms_u: dict, terms_v: dict) -> np.ndarray:
    """Coefficient array [2, n_mono] of the field (sum terms_u, sum terms_v), {(a, b): coef}."""
    index = {tuple(e): i for i, e in enumerate(exponents)}
    out = np.zeros((2, len(exponents)))
    for comp, terms in enumerate((terms_u, terms_v)):
        for ab, c in terms.items():
            out[comp, index[ab]] = c
    return out


def _allowed_fields(
    order: int, with_tilt_terms: bool, radial_order: int = 0
) -> tuple[list, list[np.ndarray], list[str]]:
    """Polynomial fields up to `order` kept by the gauge described in the module docstring, plus
    the radial fields ``(x, y) r^(k - 1)`` of odd order k in (`order`, `radial_order`]."""
    exps = _monomials(max(order, radial_order))
    fields = [
        _field(exps, {(1, 0): 1.0}, {(0, 1): -1.0}),  # aspect (x, -y)
        _field(exps, {(0, 1): 1.0}, {(1, 0): 1.0}),  # shear (y, x)
        _field(exps, {(2, 0): 3.0, (0, 2): 1.0}, {(1, 1): 2.0}),  # p1 pattern
        _field(exps, {(1, 1): 2.0}, {(2, 0): 1.0, (0, 2): 3.0}),  # p2 pattern
        _field(exps, {(2, 0): 1.0, (0, 2): -1.0}, {(1, 1): -2.0}),  # Re/Im of (x - iy)^2
        _field(exps, {(1, 1): 2.0}, {(2, 0): 1.0, (0, 2): -1.0}),
    ]
    names = ["lin_aspect", "lin_shear", "q_p1", "q_p2", "q_conj_a", "q_conj_b"]
    if with_tilt_terms:
        fields += [
            _field(exps, {(2, 0): 1.0}, {(1, 1): 1.0}),
            _field(exps, {(1, 1): 1.0}, {(0, 2): 1.0}),
        ]
        names += ["q_tilt_v", "q_tilt_u"]
    for a, b in exps:
        if 3 <= a + b <= order:
            fields.append(_field(exps, {(a, b): 1.0}, {}))
            names.append(f"u_x{a}y{b}")
            fields.append(_field(exps, {}, {(a, b): 1.0}))
            names.append(f"v_x{a}y{b}")
    for k in range(order + 1 + order % 2, radial_order + 1, 2):
        # (x, y) (x^2 + y^2)^j with j = (k - 1) / 2, binomially expanded
        j = (k - 1) // 2
        r_pow = {(2 * i, 2 * (j - i)): float(comb(j, i)) for i in range(j + 1)}
        fields.append(
            _field(
                exps,
                {(a + 1, b): c for (a, b), c in r_pow.items()},
                {(a, b + 1): c for (a, b), c in r_pow.items()},
            )
        )
        names.append(f"radial_r{k}")
    return exps, fields, names


def _excluded_fields(exps, with_tilt_terms: bool) -> list[np.ndarray]:
    """Fields owned by the pinhole and the mount: constants, scale, rotation (+ tilt patterns)."""
    out = [
        _field(exps, {(0, 0): 1.0}, {}),
        _field(exps, {}, {(0, 0): 1.0}),
        _field(exps, {(1, 0): 1.0}, {(0, 1): 1.0}),
        _field(exps, {(0, 1): -1.0}, {(1, 0): 1.0}),
    ]
    if not with_tilt_terms:
        out += [
            _field(exps, {(2, 0): 1.0}, {(1, 1): 1.0}),
            _field(exps, {(1, 1): 1.0}, {(0, 2): 1.0}),
        ]
    return out


class PolynomialDistortion(_MonomialFieldDistortion):
    """Eq. 9 polynomial distortion of order 3 to 5 on normalised points, coefficients in mm.

    `with_tilt_terms` adds the two tilt-like quadratic fields; use it only when the misalignment is
    not fitted or is constrained by a mounting prior (otherwise they are degenerate with the
    principal point and the tilt). `radial_order` (odd, above `order`, at most 9; 0: none) adds
    the rotationally symmetric fields ``(x, y) r^(k - 1)`` up to that order, one parameter each
    (``radial_r5``, ...): the higher radial terms of a lens (eq. 8's k2, k3, an f-theta mapping)
    without the full 2-D polynomial of that order, whose lack otherwise goes into the focal length.
    """

    def __init__(
        self, order: int, norm_mm: float, with_tilt_terms: bool = False, radial_order: int = 0
    ) -> None:
        if not 3 <= order <= 5:
            raise AnalysisError(
                f"polynomial order must be 3, 4 or 5 (He et al. eq. 9); got {order}."
            )
        if radial_order and not (order < radial_order <= 9 and radial_order % 2):
            raise AnalysisError(
                f"radial_order must be odd, above the order ({order}) and at most 9, or 0; got "
                f"{radial_order}."
            )
        exps, fields, names = _allowed_fields(order, with_tilt_terms, radial_order)
        super().__init__(exps, np.array(fields), names, norm_mm)
        self.order, self.radial_order = order, radial_order


def zernike_radial(n: int, m: int, rho: np.ndarray) -> np.ndarray:
    """Zernike radial polynomial ``R_n^|m|(rho)``.

    Parameters
    ----------
    n, m : int
        Radial order and azimuthal frequency (its sign is ignored), ``n - |m|`` even.
    rho : array, any shape
        Normalised radius.

    Returns
    -------
    array, same shape
        The polynomial (1 at rho = 1), not normalised.
    """
    m = abs(m)
    out = np.zeros_like(np.asarray(rho, dtype=float))
    for k in range((n - m) // 2 + 1):
        c = (-1) ** k * factorial(n - k)
        c /= factorial(k) * factorial((n + m) // 2 - k) * factorial((n - m) // 2 - k)
        out = out + c * rho ** (n - 2 * k)
    return out


def zernike(n: int, m: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Zernike term ``U_n^m`` (eq. 10) at normalised points: cos(m theta) for m >= 0, else sin.

    Parameters
    ----------
    n, m : int
        Radial order and signed azimuthal frequency.
    x, y : array, any shape (the same)
        Points normalised by the field radius (the unit circle).

    Returns
    -------
    array, same shape
        ``R_n^|m|(rho) cos(m theta)`` or ``R_n^|m|(rho) sin(|m| theta)``.
    """
    rho = np.hypot(x, y)
    theta = np.arctan2(y, x)
    ang = np.cos(m * theta) if m >= 0 else np.sin(-m * theta)
    return zernike_radial(n, m, rho) * ang


class ZernikeDistortion(_MonomialFieldDistortion):
    """Eq. 10-11 Zernike expansion of dx and dy about the principal point, coefficients in mm.

    Terms ``U_n^m`` with ``n <= n_max`` and ``|m| <= m_max`` (default 7 and 3: the eq. 8 radial
    terms up to r^7 and the decentring terms are inside, plus trefoil-like m = 3 terms). Each term
    is reduced to its part outside the pinhole/mount fields (see the module docstring), and terms
    that become dependent on earlier ones are dropped; `names` lists the kept ones
    (``zx_n_m`` / ``zy_n_m``).
    """

    def __init__(
        self, norm_mm: float, n_max: int = 7, m_max: int = 3, with_tilt_terms: bool = False
    ) -> None:
        if n_max < 2 or m_max < 0:
            raise AnalysisError(
                f"need n_max >= 2 and m_max >= 0, got n_max={n_max}, m_max={m_max}."
            )
        exps, allowed, _ = _allowed_fields(max(n_max, 3), with_tilt_terms)
        excluded = _excluded_fields(exps, with_tilt_terms)
        rng = np.random.default_rng(0)
        pts = rng.uniform(-1.0, 1.0, size=(4 * len(exps) + 64, 2))
        vander = pts[:, 0:1] ** np.array(exps)[:, 0] * pts[:, 1:2] ** np.array(exps)[:, 1]
        full = np.array(allowed + excluded).reshape(len(allowed) + len(excluded), -1).T
        terms, names = [], []
        for n in range(n_max + 1):
            for m in range(-min(n, m_max), min(n, m_max) + 1):
                if (n - m) % 2:
                    continue
                mono = solve_least_squares(
                    vander, zernike(n, m, pts[:, 0], pts[:, 1]), _BASIS, _BASIS_ADVICE
                ).coef
                for comp, label in ((0, "zx"), (1, "zy")):
                    target = np.zeros((2, len(exps)))
                    target[comp] = mono
                    coef = solve_least_squares(full, target.ravel(), _BASIS, _BASIS_ADVICE).coef
                    kept = np.tensordot(coef[: len(allowed)], np.array(allowed), axes=1)
                    terms.append(kept)
                    names.append(f"{label}_{n}_{m}")
        basis, kept_names = _independent(np.array(terms), names)
        super().__init__(exps, basis, kept_names, norm_mm)
        self.n_max, self.m_max = n_max, m_max


def _independent(terms: np.ndarray, names: list[str]) -> tuple[np.ndarray, list[str]]:
    """Keep, in order, the fields that are not (numerically) combinations of earlier kept ones."""
    flat = terms.reshape(len(terms), -1)
    kept: list[int] = []
    for i in range(len(flat)):
        if np.linalg.norm(flat[i]) < 1e-9:
            continue
        trial = flat[kept + [i]]
        s = np.linalg.svd(trial, compute_uv=False)
        if s[-1] > 1e-8 * s[0]:
            kept.append(i)
    return terms[kept], [names[i] for i in kept]
