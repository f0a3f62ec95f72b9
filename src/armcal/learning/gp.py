"""Gaussian-process residual model of a kinematic skeleton, with a calibrated 95 % radius per pose.

The model corrects a skeleton's pose in the robot base frame, like the residual networks:
``P = P_t + ΔP`` (mm) and ``R = Exp(δψ)·R_t`` with ``δψ = Log(R_meas·R_tᵀ)`` (rad), so its training
targets are ``dP = P_meas − P_t`` and ``dpsi = rotation_error(R_meas, R_t)``.

Each of the two parts (position, orientation) is one GP with three outputs that share one kernel
on the joint features (``[sin q, cos q]`` by default)::

    k(x, x') = s² · exp(−½ Σ_d ((x_d − x'_d) / ℓ_d)²)  +  σ² · [x = x']

one length scale ℓ_d per feature (ARD), the signal s² and the noise σ² by marginal likelihood, on
targets standardised per output (scikit-learn's ``normalize_y``). Up to ``sparse_above`` poses the
hyper-parameters come from scikit-learn's exact ``GaussianProcessRegressor``; above, from the
collapsed variational bound of a sparse GP on ``n_inducing`` inducing points (Titsias 2009,
"SGPR"), started from an exact fit on a subset. Both paths predict with the same float64 code
(:class:`_OutputGP`), which the tests compare with scikit-learn's own ``predict``.

**The 95 % radius.** With a shared kernel the predictive error of one pose is
``N(0, v(x)·diag(y_std²))``, ``v(x)`` the standardised predictive variance *including* the noise σ²
(a held-out error contains the tracker's noise). The radius that holds 95 % of that Gaussian is
``√v(x) · ρ₉₅`` where ρ₉₅ is the exact 95 % quantile of ``‖N(0, diag(y_std²))‖``
(:func:`gaussian_norm_quantile`, not 1.96 σ: a 3-D norm). That raw radius is then scaled by one
factor per part, chosen by K-fold cross-validation on the training poses (hyper-parameters fixed,
posterior refitted without each fold) so that 95 % of the folds' errors fall inside.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from scipy import optimize

from armcal._threads import limit_threads
from armcal.errors import ArmcalError, DataError
from armcal.learning.encoding import encode_joints

__all__ = ["ResidualGP", "gaussian_norm_quantile", "gaussian_norm_cdf", "joint_features", "FEATURES"]

FEATURES = ("sincos", "encoded")
SPARSE_ABOVE = 2500  # exact GP up to this many poses: measured on 2 cores, see benchmarks/residual_models.py
N_INDUCING = 400  # inducing points of the sparse path: within 1 % of the exact GP's error on Series C
EXACT_SUBSET = 500  # poses of the exact fit that starts the sparse path's hyper-parameters (O(n³): kept small)
JITTER = 1e-8  # added to the standardised kernel diagonal before a Cholesky factorisation


def joint_features(q, kind: str = "sincos") -> np.ndarray:
    """(N, F) float64 features of joint angles q (N, n) rad: ``[sin q, cos q]`` (2n) or the
    paper's encoding (:func:`~armcal.learning.encoding.encode_joints`, 90 for six joints)."""
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2:
        raise DataError(f"joint angles: expected shape (N, n_joints) in rad, found shape {q.shape}")
    if kind == "sincos":
        return np.concatenate([np.sin(q), np.cos(q)], axis=1)
    if kind == "encoded":
        return encode_joints(torch.as_tensor(q)).numpy()
    raise ArmcalError(f"unknown GP features {kind!r}: expected one of {', '.join(FEATURES)}")


def _sphere_rule(n_theta: int = 48, n_phi: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (M, 3) and weights (M,) integrating smooth functions over the unit sphere
    (Gauss–Legendre in cos θ × the trapezoid rule in φ); the weights sum to 4π."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * (2 * np.pi / n_phi)
    s = np.sqrt(1.0 - x**2)
    u = np.stack([np.outer(s, np.cos(phi)), np.outer(s, np.sin(phi)), np.outer(x, np.ones(n_phi))], axis=-1)
    return u.reshape(-1, 3), np.repeat(w * (2 * np.pi / n_phi), n_phi)


def gaussian_norm_cdf(r, variances) -> np.ndarray:
    """``P(‖e‖ ≤ r)`` for ``e ~ N(0, diag(variances))`` in 3-D, exact up to quadrature.

    ``e = Λ^½ z`` and ``z = t·v`` with ``t ~ χ₃`` independent of the uniform direction ``v``, so
    ``‖e‖ = t·√b(v)``, ``b(v) = Σ λ_i v_i²``, and ``P = (1/4π) ∮ F_χ₃(r / √b(v)) dΩ``: a bounded,
    smooth integrand for any λ ≥ 0. ``r`` any shape (same unit as √variances), variances (3,).
    """
    from scipy.stats import chi2

    lam = np.asarray(variances, dtype=np.float64)
    u, w = _sphere_rule()
    b = np.maximum((u**2) @ lam, 1e-300)
    r2 = np.asarray(r, dtype=np.float64)[..., None] ** 2
    return (w * chi2.cdf(r2 / b, 3)).sum(-1) / (4 * np.pi)


def gaussian_norm_quantile(variances, p: float = 0.95) -> float:
    """The radius r with ``P(‖e‖ ≤ r) = p`` for ``e ~ N(0, diag(variances))`` in 3-D.

    Args:
        variances: (3,) non-negative variances of the independent components (any unit²).
        p: probability in (0, 1).
    Returns:
        r in the unit of √variances. Isotropic: ``σ·χ₃⁻¹(p)`` (2.796 σ at 95 %, not 1.96 σ).
    """
    lam = np.asarray(variances, dtype=np.float64).ravel()
    if lam.shape != (3,) or np.any(lam < 0) or not np.all(np.isfinite(lam)):
        raise ArmcalError(f"variances: expected 3 finite non-negative values, found {lam}")
    if not 0.0 < p < 1.0:
        raise ArmcalError(f"p must be in (0, 1), found {p}")
    scale = lam.max()
    if scale == 0.0:
        return 0.0
    lam = lam / scale
    hi = math.sqrt(lam.sum()) * 6.0
    x = optimize.brentq(lambda r: float(gaussian_norm_cdf(r, lam)) - p, 0.0, hi, xtol=1e-12)
    return float(x * math.sqrt(scale))


# ------------------------------------------------------------------------------------------------
class _OutputGP:
    """A fitted multi-output GP with a shared ARD-RBF kernel: the float64 posterior both paths use.

    ``Z`` is None for the exact GP (conditioned on all of ``X``), else the inducing inputs of the
    sparse GP (Titsias' optimal variational posterior). Targets ``Y`` are in their own units;
    the kernel works on ``(Y − y_mean) / y_std``.
    """

    def __init__(self, X, Y, log_ls, log_sf2, log_sn2, Z=None):
        self.X = np.asarray(X, dtype=np.float64)
        self.Y = np.asarray(Y, dtype=np.float64)
        self.y_mean = self.Y.mean(axis=0)
        std = self.Y.std(axis=0)
        self.y_std = np.where(std > 0, std, 1.0)
        self.log_ls = np.asarray(log_ls, dtype=np.float64)
        self.log_sf2 = float(log_sf2)
        self.log_sn2 = float(log_sn2)
        self.Z = None if Z is None else np.asarray(Z, dtype=np.float64)
        self._build()

    @staticmethod
    def kernel(A: torch.Tensor, B: torch.Tensor, log_ls: torch.Tensor, log_sf2: torch.Tensor) -> torch.Tensor:
        ls = torch.exp(log_ls)
        a, b = A / ls, B / ls
        d2 = (a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T
        return torch.exp(log_sf2) * torch.exp(-0.5 * d2.clamp_min(0.0))

    def _t(self, x):
        return torch.as_tensor(x, dtype=torch.float64)

    def _build(self):
        X, Yn = self._t(self.X), self._t((self.Y - self.y_mean) / self.y_std)
        ls, sf2, sn2 = self._t(self.log_ls), self._t(self.log_sf2), math.exp(self.log_sn2)
        if self.Z is None:
            K = self.kernel(X, X, ls, sf2) + (sn2 + JITTER) * torch.eye(len(X), dtype=torch.float64)
            self._L = torch.linalg.cholesky(K)
            self._alpha = torch.cholesky_solve(Yn, self._L)
            return
        Z = self._t(self.Z)
        Kuu = self.kernel(Z, Z, ls, sf2) + JITTER * math.exp(self.log_sf2) * torch.eye(len(Z), dtype=torch.float64)
        self._L = torch.linalg.cholesky(Kuu)
        A = torch.linalg.solve_triangular(self._L, self.kernel(Z, X, ls, sf2), upper=False) / math.sqrt(sn2)
        B = torch.eye(len(Z), dtype=torch.float64) + A @ A.T
        self._LB = torch.linalg.cholesky(B)
        c = torch.linalg.solve_triangular(self._LB, A @ Yn, upper=False) / math.sqrt(sn2)
        self._w = torch.linalg.solve_triangular(self._LB.T, c, upper=True)  # L_B⁻ᵀ c

    def predict(self, Xs) -> tuple[np.ndarray, np.ndarray]:
        """Mean (N, p) in target units and the standardised predictive variance v (N,), noise included."""
        Xs = self._t(Xs)
        ls, sf2 = self._t(self.log_ls), self._t(self.log_sf2)
        sn2 = math.exp(self.log_sn2)
        if self.Z is None:
            Ks = self.kernel(Xs, self._t(self.X), ls, sf2)
            mean = Ks @ self._alpha
            V = torch.linalg.solve_triangular(self._L, Ks.T, upper=False)
            var = math.exp(self.log_sf2) - (V * V).sum(0)
        else:
            V = torch.linalg.solve_triangular(self._L, self.kernel(self._t(self.Z), Xs, ls, sf2), upper=False)
            mean = V.T @ self._w
            W = torch.linalg.solve_triangular(self._LB, V, upper=False)
            var = math.exp(self.log_sf2) - (V * V).sum(0) + (W * W).sum(0)
        var = var.clamp_min(0.0) + sn2
        return mean.numpy() * self.y_std + self.y_mean, var.numpy()

    def mean_torch(self, Xs: torch.Tensor) -> torch.Tensor:
        """Differentiable predictive mean (N, p) in target units for features Xs (N, F) float64."""
        ls, sf2 = self._t(self.log_ls), self._t(self.log_sf2)
        if self.Z is None:
            mean = self.kernel(Xs, self._t(self.X), ls, sf2) @ self._alpha
        else:
            V = torch.linalg.solve_triangular(self._L, self.kernel(self._t(self.Z), Xs, ls, sf2), upper=False)
            mean = V.T @ self._w
        return mean * self._t(self.y_std) + self._t(self.y_mean)

    def refit(self, X, Y) -> "_OutputGP":
        """The same hyper-parameters (and inducing inputs) conditioned on other data."""
        return _OutputGP(X, Y, self.log_ls, self.log_sf2, self.log_sn2, self.Z)

    def to_state(self) -> tuple[dict, dict]:
        meta = {"log_length_scales": self.log_ls.tolist(), "log_signal_var": self.log_sf2, "log_noise_var": self.log_sn2, "sparse": self.Z is not None}
        arrays = {"X": self.X, "Y": self.Y} | ({} if self.Z is None else {"Z": self.Z})
        return meta, arrays

    @classmethod
    def from_state(cls, meta: dict, arrays: dict) -> "_OutputGP":
        return cls(arrays["X"], arrays["Y"], meta["log_length_scales"], meta["log_signal_var"], meta["log_noise_var"], arrays.get("Z") if meta["sparse"] else None)


def _fit_exact(X: np.ndarray, Y: np.ndarray, seed: int, n_restarts: int) -> tuple[np.ndarray, float, float]:
    """ARD-RBF + white-noise hyper-parameters (log ℓ, log s², log σ², standardised units) by
    scikit-learn's exact marginal likelihood (``normalize_y=True``, three outputs, one fit)."""
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

    d = X.shape[1]
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(np.ones(d), (1e-2, 1e3)) + WhiteKernel(0.1, (1e-6, 1.0))
    gp = GaussianProcessRegressor(kernel, normalize_y=True, n_restarts_optimizer=n_restarts, random_state=seed)
    with warnings.catch_warnings():  # a length scale at its upper bound is ARD switching a feature off
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(X, Y)
    k = gp.kernel_
    return np.log(np.atleast_1d(k.k1.k2.length_scale)), math.log(k.k1.k1.constant_value), math.log(k.k2.noise_level)


def _sgpr_bound(X, Yn, Z, log_ls, log_sf2, log_sn2) -> torch.Tensor:
    """Titsias' collapsed evidence lower bound (summed over the outputs), differentiable."""
    n, p = Yn.shape
    sn2 = torch.exp(log_sn2)
    Kuu = _OutputGP.kernel(Z, Z, log_ls, log_sf2) + JITTER * torch.exp(log_sf2) * torch.eye(len(Z), dtype=X.dtype)
    L = torch.linalg.cholesky(Kuu)
    A = torch.linalg.solve_triangular(L, _OutputGP.kernel(Z, X, log_ls, log_sf2), upper=False) / torch.sqrt(sn2)
    LB = torch.linalg.cholesky(torch.eye(len(Z), dtype=X.dtype) + A @ A.T)
    c = torch.linalg.solve_triangular(LB, A @ Yn, upper=False) / torch.sqrt(sn2)
    fit = -0.5 * (Yn * Yn).sum() / sn2 + 0.5 * (c * c).sum()
    logdet = -p * torch.log(torch.diagonal(LB)).sum() - 0.5 * n * p * log_sn2
    trace = -0.5 * p * (n * torch.exp(log_sf2) / sn2 - (A * A).sum())
    return fit + logdet + trace - 0.5 * n * p * math.log(2 * math.pi)


def _fit_sparse(X, Y, n_inducing, seed, n_restarts, max_iter=60) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Hyper-parameters of the sparse GP: inducing inputs a seeded random subset of X, started from
    an exact fit on EXACT_SUBSET poses, then L-BFGS on the collapsed bound over all poses."""
    rng = np.random.default_rng(seed)
    Z = X[np.sort(rng.choice(len(X), size=min(n_inducing, len(X)), replace=False))]
    sub = np.sort(rng.choice(len(X), size=min(EXACT_SUBSET, len(X)), replace=False))
    log_ls, log_sf2, log_sn2 = _fit_exact(X[sub], Y[sub], seed, n_restarts)
    std = Y.std(axis=0)
    Yn = torch.as_tensor((Y - Y.mean(axis=0)) / np.where(std > 0, std, 1.0))
    Xt, Zt = torch.as_tensor(X), torch.as_tensor(Z)
    theta = torch.tensor(np.concatenate([log_ls, [log_sf2, log_sn2]]), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=max_iter, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        th = theta.clamp(min=math.log(1e-6), max=math.log(1e3))
        loss = -_sgpr_bound(Xt, Yn, Zt, th[:-2], th[-2], th[-1]) / len(X)
        loss.backward()
        return loss

    opt.step(closure)
    th = theta.detach().clamp(min=math.log(1e-6), max=math.log(1e3)).numpy()
    return th[:-2], float(th[-2]), float(th[-1]), Z


# ------------------------------------------------------------------------------------------------
class ResidualGP:
    """GP residual model of a skeleton in the robot base frame, scikit-learn style.

    Args:
        features: joint features, one of :data:`FEATURES` (``"sincos"``: ``[sin q, cos q]``).
        sparse_above: exact GP up to this many poses, sparse (SGPR) above.
        n_inducing: inducing points of the sparse path.
        cv_folds: folds of the cross-validation that calibrates the 95 % radii (0: no calibration,
            the raw Gaussian radius).
        coverage: the probability the radii are calibrated to (0.95).
        n_restarts: extra optimiser restarts of the exact marginal likelihood (seeded).
        seed: seeds the restarts, the inducing points and the folds; same seed, same model.
        num_threads: torch and BLAS threads while fitting (None: leave them). One is the default:
            on a shared, loaded 2-core machine two BLAS threads made the exact fit many times slower.

    Fitted attributes: ``position_`` / ``orientation_`` (:class:`_OutputGP`, orientation None
    when no ``dpsi`` was given), ``r95_scale_`` (``{"position", "orientation"}`` CV factors),
    ``raw_quantile_`` (ρ₉₅ per part, target units), ``n_train_``, ``sparse_``.
    """

    def __init__(self, *, features="sincos", sparse_above=SPARSE_ABOVE, n_inducing=N_INDUCING, cv_folds=5, coverage=0.95, n_restarts=0, seed=0, num_threads=1):
        self.num_threads = num_threads
        self.features = features
        self.sparse_above = sparse_above
        self.n_inducing = n_inducing
        self.cv_folds = cv_folds
        self.coverage = coverage
        self.n_restarts = n_restarts
        self.seed = seed

    def fit(self, q, dP, dpsi=None) -> "ResidualGP":
        """Fit to joint angles q (N, 6) rad, position residuals dP (N, 3) mm and, optionally,
        orientation residuals dpsi (N, 3) rad (rotation vectors, ``R_meas = Exp(dpsi)·R_t``)."""
        if self.features not in FEATURES:
            raise ArmcalError(f"unknown GP features {self.features!r}: expected one of {', '.join(FEATURES)}")
        if not 0.0 < float(self.coverage) < 1.0:
            raise ArmcalError(f"coverage must be in (0, 1), found {self.coverage}")
        with limit_threads(self.num_threads, blas=True):
            return self._fit(q, dP, dpsi)

    def _fit(self, q, dP, dpsi) -> "ResidualGP":
        X = joint_features(q, self.features)
        targets = {"position": dP, "orientation": dpsi}
        for name, Y in targets.items():
            if Y is not None and np.shape(Y) != (len(X), 3):
                raise DataError(f"{name} residuals: expected shape ({len(X)}, 3), found {np.shape(Y)}")
        if len(X) < 10:
            raise DataError(f"a GP residual model needs at least 10 poses, found {len(X)}")
        self.n_train_ = len(X)
        self.sparse_ = len(X) > int(self.sparse_above)
        self.position_ = self._fit_part(X, np.asarray(dP, dtype=np.float64))
        self.orientation_ = None if dpsi is None else self._fit_part(X, np.asarray(dpsi, dtype=np.float64))
        self.raw_quantile_, self.r95_scale_ = {}, {}
        for name, part in (("position", self.position_), ("orientation", self.orientation_)):
            if part is not None:
                self.raw_quantile_[name] = gaussian_norm_quantile(part.y_std**2, self.coverage)
                self.r95_scale_[name] = self._cv_scale(part, X)
        return self

    def _fit_part(self, X, Y) -> _OutputGP:
        if self.sparse_:
            log_ls, log_sf2, log_sn2, Z = _fit_sparse(X, Y, int(self.n_inducing), int(self.seed), int(self.n_restarts))
            return _OutputGP(X, Y, log_ls, log_sf2, log_sn2, Z)
        return _OutputGP(X, Y, *_fit_exact(X, Y, int(self.seed), int(self.n_restarts)))

    def _cv_scale(self, part: _OutputGP, X) -> float:
        """The factor on the raw radius that makes ``coverage`` of the K-fold held-out errors fall
        inside (hyper-parameters fixed, posterior refitted without each fold); 1 if cv_folds < 2."""
        k = int(self.cv_folds)
        if k < 2:
            return 1.0
        folds = np.random.default_rng(self.seed).permutation(len(X)) % k
        ratios = np.empty(len(X))
        for f in range(k):
            test = folds == f
            sub = part.refit(X[~test], part.Y[~test])
            mean, var = sub.predict(X[test])
            raw = np.sqrt(var) * gaussian_norm_quantile(sub.y_std**2, self.coverage)
            ratios[test] = np.linalg.norm(part.Y[test] - mean, axis=1) / raw
        return float(np.quantile(ratios, self.coverage))

    # --------------------------------------------------------------------------------------------
    def _fitted(self):
        if not hasattr(self, "position_"):
            raise ArmcalError("this ResidualGP is not fitted yet: call fit(q, dP, dpsi)")

    def predict(self, q, return_std: bool = False):
        """Predicted residuals for joint angles q (N, 6) rad.

        Returns:
            ``(dP (N, 3) mm, dpsi (N, 3) rad or None)``; with ``return_std`` also
            ``(std_P (N, 3) mm, std_psi (N, 3) rad or None)``: the per-axis predictive standard
            deviations of the measured residual (tracker noise included, before calibration).
        """
        self._fitted()
        X = joint_features(q, self.features)
        out, std = [], []
        for part in (self.position_, self.orientation_):
            if part is None:
                out.append(None)
                std.append(None)
                continue
            mean, var = part.predict(X)
            out.append(mean)
            std.append(np.sqrt(var)[:, None] * part.y_std[None, :])
        return (out[0], out[1], std[0], std[1]) if return_std else (out[0], out[1])

    def predict_torch(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Differentiable mean residuals ``(dP (N, 3) mm, dpsi (N, 3) rad or None)`` for joint
        angles q (N, 6) rad, a float64 tensor (for ``Calibrator.forward_base``)."""
        self._fitted()
        if self.features == "sincos":
            X = torch.cat([torch.sin(q), torch.cos(q)], dim=-1)
        else:
            X = encode_joints(q)
        return self.position_.mean_torch(X), None if self.orientation_ is None else self.orientation_.mean_torch(X)

    def radius95(self, q) -> tuple[np.ndarray, np.ndarray | None]:
        """Calibrated radii ``(pos_r95_mm (N,), rot_r95_deg (N,) or None)`` within which the
        measured position (orientation) of each pose lies with probability ``coverage``, once the
        predicted residual is applied."""
        self._fitted()
        X = joint_features(q, self.features)
        out = []
        for name, part, unit in (("position", self.position_, 1.0), ("orientation", self.orientation_, 180.0 / math.pi)):
            if part is None:
                out.append(None)
                continue
            _, var = part.predict(X)
            out.append(np.sqrt(var) * self.raw_quantile_[name] * self.r95_scale_[name] * unit)
        return out[0], out[1]

    # --------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-able settings and hyper-parameters; the arrays go in :meth:`to_arrays` (npz)."""
        self._fitted()
        parts = {}
        for name, part in (("position", self.position_), ("orientation", self.orientation_)):
            parts[name] = None if part is None else part.to_state()[0]
        settings = {k: getattr(self, k) for k in ("features", "sparse_above", "n_inducing", "cv_folds", "coverage", "n_restarts", "seed", "num_threads")}
        return {"kind": "armcal-residual-gp", "version": 1, "settings": settings, "parts": parts, "n_train": self.n_train_, "sparse": self.sparse_, "raw_quantile": self.raw_quantile_, "r95_scale": self.r95_scale_}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """float64 arrays (training inputs, targets, inducing inputs), names prefixed ``gp_<part>_``."""
        self._fitted()
        arrays = {}
        for name, part in (("position", self.position_), ("orientation", self.orientation_)):
            if part is not None:
                arrays |= {f"gp_{name}_{k}": v for k, v in part.to_state()[1].items()}
        return arrays

    @classmethod
    def from_dict(cls, d: dict, arrays: dict) -> "ResidualGP":
        """The fitted model :meth:`to_dict` and :meth:`to_arrays` describe (the posterior is rebuilt)."""
        if d.get("kind") != "armcal-residual-gp":
            raise ArmcalError(f"not a residual GP state (kind {d.get('kind')!r})")
        gp = cls(**d["settings"])
        gp.n_train_, gp.sparse_ = int(d["n_train"]), bool(d["sparse"])
        gp.raw_quantile_, gp.r95_scale_ = dict(d["raw_quantile"]), dict(d["r95_scale"])
        for name in ("position", "orientation"):
            meta = d["parts"].get(name)
            part = None
            if meta is not None:
                pre = f"gp_{name}_"
                part = _OutputGP.from_state(meta, {k[len(pre) :]: np.asarray(v, dtype=np.float64) for k, v in arrays.items() if k.startswith(pre)})
            setattr(gp, f"{name}_", part)
        return gp
