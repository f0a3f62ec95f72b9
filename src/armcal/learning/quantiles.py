"""The 95 % radius of a Gaussian error vector, and a tolerance quantile: the arithmetic behind the
GPs' radii (:mod:`armcal.learning.gp`), kept in one room.

:func:`gaussian_norm_quantiles` is the radius ``r`` with ``P(‖e‖ ≤ r) = p`` for ``e ~ N(0,
diag(variances))`` (mm or rad, the units of the variances' square roots), integrated over the
unit sphere; :func:`tolerance_quantile` a quantile of a sample that holds with a stated confidence.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from armcal.errors import ArmcalError

__all__ = ["gaussian_norm_cdf", "gaussian_norm_quantile", "gaussian_norm_quantiles", "tolerance_quantile"]


@functools.lru_cache(maxsize=4)
def _sphere_rule(n_theta: int = 48, n_phi: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (M, 3) and weights (M,) integrating smooth functions over the unit sphere
    (Gauss–Legendre in cos θ × the trapezoid rule in φ); the weights sum to 4π.

    Only functions of ``(u_x², u_y², u_z²)`` are integrated here, and the rule is symmetric under
    each sign flip (Legendre nodes in ±cos θ, φ at half steps), so its first octant with eight
    times the weights gives the same sum with an eighth of the points (n_theta, n_phi even)."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    x, w, phi = x[x > 0], w[x > 0], phi[phi < 0.5 * np.pi]
    s = np.sqrt(1.0 - x**2)
    u = np.stack([np.outer(s, np.cos(phi)), np.outer(s, np.sin(phi)), np.outer(x, np.ones(len(phi)))], axis=-1)
    u, w = u.reshape(-1, 3), np.repeat(8.0 * w * (2 * np.pi / n_phi), len(phi))
    u.flags.writeable = w.flags.writeable = False  # cached: shared by every call
    return u, w


@functools.lru_cache(maxsize=8)
def _norm_quantile_bounds(p: float) -> tuple[float, float]:
    """``(z_{(1+p)/2}, χ₃⁻¹(p))``: the bounds of :func:`gaussian_norm_quantiles` per unit σ_max."""
    from scipy.special import chdtri, ndtri

    return float(ndtri(0.5 * (1.0 + p))), float(math.sqrt(chdtri(3.0, 1.0 - p)))


def _chi3_cdf_pdf(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CDF and density of χ²₃ at x ≥ 0 (closed form)."""
    from scipy.special import erf

    s = np.sqrt(x)
    pdf = s * np.exp(-0.5 * x) / math.sqrt(2 * math.pi)
    return erf(s / math.sqrt(2.0)) - 2.0 * pdf, pdf


def gaussian_norm_cdf(r, variances) -> np.ndarray:
    """``P(‖e‖ ≤ r)`` for ``e ~ N(0, diag(variances))`` in 3-D, exact up to quadrature.

    ``e = Λ^½ z`` and ``z = t·v`` with ``t ~ χ₃`` independent of the uniform direction ``v``, so
    ``‖e‖ = t·√b(v)``, ``b(v) = Σ λ_i v_i²``, and ``P = (1/4π) ∮ F_χ₃(r / √b(v)) dΩ``: a bounded,
    smooth integrand for any λ ≥ 0. ``r`` any shape (same unit as √variances), variances (3,).
    """
    lam = np.asarray(variances, dtype=np.float64)
    u, w = _sphere_rule()
    b = np.maximum((u**2) @ lam, 1e-300)
    r2 = np.asarray(r, dtype=np.float64)[..., None] ** 2
    return (w * _chi3_cdf_pdf(r2 / b)[0]).sum(-1) / (4 * np.pi)


def gaussian_norm_quantiles(variances, p: float = 0.95, chunk: int = 2048) -> np.ndarray:
    """Per row, the radius r with ``P(‖e‖ ≤ r) = p`` for ``e ~ N(0, diag(variances[i]))`` in 3-D.

    Args:
        variances: (N, 3) non-negative variances of the independent components (any unit²).
        p: probability in (0, 1).
    Returns:
        (N,) radii in the unit of √variances (isotropic: ``σ·χ₃⁻¹(p)``, 2.796 σ at 95 %).

    Newton's method on the quadrature CDF of :func:`gaussian_norm_cdf`, started at Satterthwaite's
    two-moment approximation and clipped to the lower bound ``z_{(1+p)/2}·σ_max`` (the norm
    exceeds its largest component) and the upper bound ``χ₃⁻¹(p)·σ_max`` (the isotropic Gaussian
    of the largest variance); the CDF is concave there, so a start above the root steps below it
    once and the iterates then rise monotonically to the root.
    """
    lam = np.asarray(variances, dtype=np.float64)
    if lam.ndim != 2 or lam.shape[1] != 3 or np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise ArmcalError(f"variances: expected (N, 3) finite non-negative values, found shape {lam.shape}")
    if not 0.0 < p < 1.0:
        raise ArmcalError(f"p must be in (0, 1), found {p}")
    scale = lam.max(axis=1)
    out = np.zeros(len(lam))
    ok = scale > 0
    shape = lam[ok] / scale[ok, None]
    if len(shape) > _FEW_SHAPES:  # rows of one shared kernel share their normalised shape up to rounding: solve each shape once
        shape, back = np.unique(np.round(shape, 12), axis=0, return_inverse=True)
        back = back.reshape(-1)
    else:  # a few rows: solving each costs less than finding the duplicates
        back = np.arange(len(shape))
    lo, hi = _norm_quantile_bounds(float(p))
    u, w = _sphere_rule()
    u2T = u.T**2
    radii = np.empty(len(shape))
    for s in range(0, len(shape), chunk):
        part = shape[s : s + chunk]
        b = np.maximum(part @ u2T, 1e-300)  # (n, M)
        r = np.clip(_satterthwaite_start(part, p), lo, hi)
        for _ in range(60):
            F, f = _chi3_cdf_pdf(r[:, None] ** 2 / b)
            cdf = (w * F).sum(-1) / (4 * np.pi)
            dens = (w * f * 2.0 * r[:, None] / b).sum(-1) / (4 * np.pi)
            step = (p - cdf) / np.maximum(dens, 1e-300)
            r = np.clip(r + step, lo, hi)
            if np.all(np.abs(step) <= 1e-13 * r):
                break
        radii[s : s + chunk] = r
    out[ok] = radii[back] * np.sqrt(scale[ok])
    return out


_FEW_SHAPES = 32


def _satterthwaite_start(shape: np.ndarray, p: float) -> np.ndarray:
    """(n,) Newton's start for :func:`gaussian_norm_quantiles`: the quantile of Satterthwaite's
    ``‖e‖² ≈ c·χ²_ν`` (the first two moments matched, ``c = Σλ²/Σλ``, ``ν = (Σλ)²/Σλ²``); a few
    per cent from the root, so two or three steps reach it instead of seven from the lower bound."""
    from scipy.special import chdtri

    s1, s2 = shape.sum(axis=1), (shape * shape).sum(axis=1)
    return np.sqrt(s2 / s1 * chdtri(s1 * s1 / s2, 1.0 - p))


def gaussian_norm_quantile(variances, p: float = 0.95) -> float:
    """The radius r with ``P(‖e‖ ≤ r) = p`` for ``e ~ N(0, diag(variances))`` in 3-D (one row of
    :func:`gaussian_norm_quantiles`). variances (3,), any unit²; r in the unit of √variances."""
    lam = np.asarray(variances, dtype=np.float64).ravel()
    if lam.shape != (3,):
        raise ArmcalError(f"variances: expected 3 finite non-negative values, found {lam}")
    return float(gaussian_norm_quantiles(lam[None, :], p)[0])


def tolerance_quantile(x, p: float = 0.95, confidence: float = 0.9) -> float:
    """A distribution-free upper confidence bound on the ``p`` quantile of the samples ``x``: the
    smallest order statistic ``x_(k)`` with ``P(x_(k) ≥ q_p) ≥ confidence`` (Wilks 1941; the count
    of samples below ``q_p`` is Binomial(n, p)), the largest sample when n is too small for that.
    A radius scaled by it covers ``p`` of new errors with that confidence, where the plain sample
    quantile covers them only about half the time, and far less on a few dozen poses."""
    from scipy.stats import binom

    x = np.sort(np.asarray(x, dtype=np.float64).ravel())
    n = len(x)
    if n == 0:
        raise ArmcalError("tolerance_quantile: no samples")
    k = np.arange(1, n + 1)
    ok = binom.cdf(k - 1, n, p) >= confidence  # P(at most k − 1 samples below q_p)
    return float(x[int(np.argmax(ok))] if ok.any() else x[-1])
