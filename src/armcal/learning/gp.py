"""Gaussian-process residual model of a kinematic skeleton, with a calibrated 95 % radius per pose.

The model corrects a skeleton's pose in the robot base frame, like the residual networks:
``P = P_t + ΔP`` (mm) and ``R = Exp(δψ)·R_t`` with ``δψ = Log(R_meas·R_tᵀ)`` (rad), so its training
targets are ``dP = P_meas − P_t`` and ``dpsi = rotation_error(R_meas, R_t)``.

Every output (three position, three orientation components) is its own GP on the joint features
(``[sin q, cos q]`` by default), with its own hyper-parameters::

    k_j(x, x') = s_j² · exp(−½ Σ_d ((x_d − x'_d) / ℓ_jd)²)  +  σ_j² · [x = x']

one length scale ℓ_jd per feature (ARD), on targets standardised per output (scikit-learn's
``normalize_y``). The hyper-parameters maximise GPyTorch's exact marginal likelihood
(``ExactGP`` + ``ScaleKernel(RBFKernel(ard_num_dims))`` + ``GaussianLikelihood``, a batch of
independent outputs, float64, Cholesky, L-BFGS) on all training poses up to ``max_exact``;
above that on a seeded random subset of ``max_exact`` poses (O(n³) per step), after which the
exact posterior is conditioned on all poses (one Cholesky, :class:`_OutputGP`). The float64
posterior is tested against both GPyTorch's and scikit-learn's predictions.

**The 95 % radius.** The predictive error of one pose is ``N(0, diag(v_j(x)))``, ``v_j`` the
predictive variance of output j *including* its noise σ_j² (a held-out error contains the
tracker's noise). The raw radius is the exact 95 % quantile of ``‖N(0, diag(v(x)))‖``
(:func:`gaussian_norm_quantile`, not 1.96 σ: a 3-D norm), found for a whole batch by
interpolating the quantile of the normalised variance shape. That raw radius is then scaled by
one factor per part, chosen by K-fold cross-validation on the training poses so that 95 % of the
folds' errors fall inside with 90 % confidence (:func:`tolerance_quantile`): hyper-parameters fixed, the posterior refitted without each fold —
computed exactly from the full inverse kernel matrix (the held-out fold's predictive mean and
covariance given the rest are ``y_I − C⁻¹ [K⁻¹y]_I`` and ``C⁻¹``, ``C = [K⁻¹]_II``; tested
against refitting).

**Per-point noise.** Where the data carry a per-point uncertainty (:mod:`armcal.data.uncertainty`),
the position part's noise is heteroscedastic: ``σ² · ρ_i`` on the diagonal, ``ρ_i = σ_i² /
mean(σ²)`` the row's relative noise variance (mean 1 over the rows the GP is fitted on) and σ²
the fitted level. The tracker's figures give the *shape* and the likelihood the level: a
vendor's U95 is often a conservative bound, and the residuals hold more than tracker noise (the
skeleton's misfit, the arm's repeatability), which a fixed σ_i² added to the kernel would
ignore. A new pose's predictive variance takes the mean noise σ² (its own ρ is not known). The
noise shape needs the analytic likelihood (:func:`shared_nll`, shared kernels; a GPyTorch-solver
fit with it runs there). The orientation part keeps one σ².
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from armcal._threads import limit_threads, worker_pool
from armcal.data.measurements import pose_folds
from armcal.errors import ArmcalError, DataError
from armcal.learning.encoding import encode_joints
from armcal.learning.quantiles import gaussian_norm_cdf, gaussian_norm_quantile, gaussian_norm_quantiles, tolerance_quantile  # noqa: F401  (the GPs' radii; imported from here too)

__all__ = ["ResidualGP", "gaussian_norm_quantile", "gaussian_norm_quantiles", "gaussian_norm_cdf", "joint_features", "fit_hyperparameters", "FEATURES", "KERNELS"]

FEATURES = ("sincos", "encoded")
KERNELS = ("shared", "independent")
KERNEL_FORMS = ("rbf", "matern52")
SOLVERS = ("gpytorch", "analytic")
# Marginal likelihood on all poses up to this many (one L-BFGS step costs a batch of O(n³)
# Cholesky factorisations); above, on a seeded subset of this many, then the exact posterior on all.
MAX_EXACT = 3000
NESTED_CV_MAX = 100
"""Up to this many poses the radius CV refits the hyper-parameters without each fold (nested):
on 50 Series C poses the shortcut's folds, whose hyper-parameters had seen them, gave an
orientation coverage of 0.75 on held-out poses, the nested ones 0.97. Above it the shortcut: on
~125 simulated poses nested folds, each refitted on a fifth fewer poses, over-covered (0.99)."""
MAX_ITER = 100  # L-BFGS iterations on the marginal likelihood (strong-Wolfe line search)
FEW_ROWS = 16  # up to this many rows a prediction runs in NumPy: torch's per-operation cost would dominate
JITTER = 1e-8  # added to the standardised kernel diagonal before a Cholesky factorisation
GP_EXACT = {"solver": "analytic", "starts": (0.3, 1.0, 3.0), "max_exact": MAX_EXACT, "refine_iter": 0}
"""The exact search, asked for (``armcal compare --gp-exact``, ``Calibrator(method="gp",
gp=GP_EXACT)``): the RBF kernel shared by the three outputs of each part (as scikit-learn fits a
multi-output target), the analytic marginal likelihood (:func:`shared_nll`) from three starting
length scales on up to :data:`MAX_EXACT` poses, the best likelihood kept. One start at ℓ = 1
found a smooth mode on some Series C splits; the three give the baseline its best chance. Each
step is O(n³) in the n poses it sees: 444–722 s on the 3,094 poses of ``armcal compare``'s
simulated split."""
GP_METHOD = GP_EXACT | {"max_exact": 1000, "refine_iter": 100}
"""The ``gp`` method's and the ``gp`` baseline's search: :data:`GP_EXACT`'s three starts on a
seeded subset of 1,000 poses, the best by the likelihood on every pose refined there until
L-BFGS stops (:data:`REFINE_FTOL`, at most 100 steps), from its optimum with the length scales
the subset switched off (at the upper bound) reopened (:func:`_reopened`); the posterior on
every pose. Up to 1,000 poses it is the exact search. Within 0.2 % of the exact search's held-out
error where measured, at a quarter to a third of its time on 2,000-3,000 poses
(docs/performance-notes.md)."""
BOUNDS = {"length_scale": (1e-2, 1e3), "signal_var": (1e-3, 1e3), "noise_var": (1e-6, 1.0)}  # standardised units, scikit-learn's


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


# ------------------------------------------------------------------------------------------------
def _kernel(A: torch.Tensor, B: torch.Tensor, log_ls: torch.Tensor, log_sf2: torch.Tensor, kernel: str = "rbf") -> torch.Tensor:
    """ARD kernel matrix (N, M) of one output, ``d = ‖(a − b)/ℓ‖``: ``"rbf"`` ``s²·exp(−½d²)``;
    ``"matern52"`` ``s²·(1 + √5 d + 5d²/3)·exp(−√5 d)`` (GPyTorch's and scikit-learn's forms)."""
    ls = torch.exp(log_ls)
    a, b = A / ls, B / ls
    if torch.is_grad_enabled() and (A.requires_grad or B.requires_grad or log_ls.requires_grad or log_sf2.requires_grad):
        d2 = ((a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T).clamp_min(0.0)
        if kernel == "rbf":
            return torch.exp(log_sf2) * torch.exp(-0.5 * d2)
        r = torch.sqrt(5.0 * d2 + 1e-300)  # √5 d; the offset keeps the gradient finite at d = 0
        return torch.exp(log_sf2) * (1.0 + r + r * r / 3.0) * torch.exp(-r)
    # without autograd the (N, M) matrices are written in place, each operation and its order as
    # above (so the same numbers bit for bit): a Gram matrix of 10,000 poses is 800 MB a temporary
    d2 = ((a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :]).sub_((a @ b.T).mul_(2.0)).clamp_(min=0.0)
    if kernel == "rbf":
        return d2.mul_(-0.5).exp_().mul_(torch.exp(log_sf2))
    r = d2.mul_(5.0).add_(1e-300).sqrt_()
    e = torch.neg(r).exp_()
    k = r.add(1.0).add_(r.mul_(r).div_(3.0))  # 1 + r + r²/3 (r squared in place: e holds what it was needed for)
    return k.mul_(torch.exp(log_sf2)).mul_(e)


def _kernel_numpy(A: np.ndarray, B: np.ndarray, log_ls: np.ndarray, log_sf2: float, kernel: str = "rbf") -> np.ndarray:
    """:func:`_kernel` in NumPy float64 (the few-row predictions)."""
    inv_ls = np.exp(-np.asarray(log_ls, dtype=np.float64))
    b = B * inv_ls
    return math.exp(log_sf2) * scaled_kernel_numpy(A * inv_ls, b.T, np.add.reduce(b * b, axis=-1), kernel)


def scaled_kernel_numpy(a: np.ndarray, bT: np.ndarray, bb: np.ndarray, kernel: str) -> np.ndarray:
    """The unit-variance kernel (N, n) of inputs already divided by the length scales: ``a``
    (N, F), ``bT`` (F, n) the other set transposed and ``bb`` (n,) its squared norms (kept by a
    caller that predicts often)."""
    d2 = np.maximum(np.add.reduce(a * a, axis=-1)[:, None] + bb[None, :] - 2.0 * (a @ bT), 0.0)
    if kernel == "rbf":
        return np.exp(-0.5 * d2)
    r = np.sqrt(5.0 * d2 + 1e-300)
    return (1.0 + r + r * r / 3.0) * np.exp(-r)


KERNEL_BLOCK = 128
"""Query rows per block of :func:`kernel_times_numpy`: the (rows, n) kernel buffer and its
temporary stay in cache through the in-place passes over them (docs/performance-notes.md)."""
_KERNEL_EXPONENT = {"rbf": -0.5, "matern52": 5.0}  # the factor c of the GEMM's c·d²: −½d² for the RBF, r² = 5d² for the Matérn


def kernel_gemm_factors(b: np.ndarray, kernel: str) -> np.ndarray:
    """The right factor (F + 2, n) of :func:`kernel_times_numpy`'s one GEMM, for the training
    inputs ``b`` (n, F) already divided by the length scales: ``[−2c·bᵀ; c·‖b‖²; 1]``, so that
    ``[a, 1, c·‖a‖²] @ W = c·‖a − b‖²`` (c: −½ for the RBF, 5 for the Matérn-5/2). Kept by a
    caller that predicts often."""
    c = _KERNEL_EXPONENT[kernel]
    b = np.asarray(b, dtype=np.float64)
    return np.ascontiguousarray(np.concatenate([(-2.0 * c) * b.T, c * np.add.reduce(b * b, axis=-1)[None, :], np.ones((1, len(b)))], axis=0))


def kernel_times_numpy(a: np.ndarray, W: np.ndarray, alpha: np.ndarray, kernel: str, *, threads: int = 1, block: int = KERNEL_BLOCK) -> np.ndarray:
    """``k(a, b) @ alpha`` (N, p) of the unit-variance kernel, without holding the (N, n) kernel:
    ``a`` (N, F) the query inputs divided by the length scales, ``W`` the training inputs' factor
    (:func:`kernel_gemm_factors`), ``alpha`` (n, p); float64, the same numbers as
    ``scaled_kernel_numpy(a, ...) @ alpha`` up to rounding (its naive twin, tested).

    Per block of ``block`` query rows: the exponent ``c·d²`` by one GEMM, the kernel by a few
    in-place passes over the buffer (Matérn: ``r = √(5d²)``, ``(1 + r + r²/3)·e^{−r}``; RBF:
    ``e^{−½d²}``), then its product with ``alpha``. A batch is bound by these passes over memory;
    ``threads`` > 1 splits the rows among that many threads (NumPy releases the GIL), each on a
    one-thread BLAS."""
    A = _gemm_left(np.asarray(a, dtype=np.float64), kernel)
    n, p = W.shape[1], alpha.shape[1]
    out = np.empty((len(A), p))

    def rows(lo: int, hi: int) -> None:
        buf, tmp = np.empty((block, n)), np.empty((block, n)) if kernel == "matern52" else None
        for i in range(lo, hi, block):
            m = min(block, hi - i)
            np.matmul(_kernel_block(A[i : i + m], W, kernel, buf[:m], None if tmp is None else tmp[:m]), alpha, out=out[i : i + m])

    _in_row_blocks(rows, len(A), threads, block)
    return out


def _kernel_block(A: np.ndarray, W: np.ndarray, kernel: str, k: np.ndarray, tmp: np.ndarray | None) -> np.ndarray:
    """The unit-variance kernel of the rows ``A`` (m, F + 2) of :func:`kernel_times_numpy`,
    written into ``k`` (m, n); ``tmp`` (m, n) a scratch buffer for the Matérn's r."""
    np.matmul(A, W, out=k)
    if kernel == "rbf":
        return np.exp(np.minimum(k, 0.0, out=k), out=k)
    r = np.sqrt(np.maximum(k, 0.0, out=k), out=tmp)
    k *= 1.0 / 3.0
    k += r
    k += 1.0
    k *= np.exp(np.negative(r, out=r), out=r)
    return k


def _gemm_left(a: np.ndarray, kernel: str) -> np.ndarray:
    """The left factor ``[a, 1, c·‖a‖²]`` (N, F + 2) of :func:`kernel_times_numpy`'s GEMM."""
    return np.concatenate([a, np.ones((len(a), 1)), _KERNEL_EXPONENT[kernel] * np.add.reduce(a * a, axis=-1)[:, None]], axis=1)


def _in_row_blocks(rows, n_rows: int, threads: int, block: int) -> None:
    """``rows(lo, hi)`` over ``[0, n_rows)``: at once for a few rows, else on one-thread BLAS
    (the products are small: BLAS threads would only contend), the rows split into ``threads``
    contiguous runs of whole blocks, one worker thread each (NumPy and LAPACK release the GIL)."""
    threads = max(1, min(int(threads), -(-n_rows // block)))
    if threads == 1 and n_rows <= FEW_ROWS:
        rows(0, n_rows)
        return
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):
        if threads == 1:
            rows(0, n_rows)
        else:
            step = -(-n_rows // (threads * block)) * block
            list(worker_pool(threads, "kernel").map(lambda lo: rows(lo, min(lo + step, n_rows)), range(0, n_rows, step)))


_GRAM_BLOCK = 256  # rows per in-place pass of the Matérn's (N, N) kernel: its e^{−r} in a (256, N) scratch, not a second (N, N) array


def _unit_gram(Xs: np.ndarray, kernel: str, out: np.ndarray, dkf: np.ndarray | None = None) -> np.ndarray:
    """The unit-variance kernel matrix (N, N) of the inputs ``Xs`` (N, F) already divided by the
    length scales, written into ``out``: the exponent ``c·‖xᵢ − xⱼ‖²`` by one GEMM
    (:func:`kernel_gemm_factors`), then in-place passes in torch (its vectorised ``exp`` is
    several times NumPy's here), the Matérn's in blocks of :data:`_GRAM_BLOCK` rows. The Matérn
    writes its derivative factor ``(1 + r)·e^{−r}`` into ``dkf`` where given (``∂K_f/∂log ℓ_d =
    (5/3)·dkf ⊙ D_d``; for the RBF ``K_f ⊙ D_d``). Float64, the same numbers as :func:`_kernel`
    up to rounding."""
    np.matmul(_gemm_left(Xs, kernel), kernel_gemm_factors(Xs, kernel), out=out)
    if kernel == "rbf":
        torch.from_numpy(out).clamp_(max=0.0).exp_()
        return out
    e = torch.empty((min(_GRAM_BLOCK, len(out)), out.shape[1]), dtype=torch.float64)
    for lo in range(0, len(out), _GRAM_BLOCK):
        r = torch.from_numpy(out[lo : lo + _GRAM_BLOCK]).clamp_(min=0.0).sqrt_()  # √5 d
        eb = torch.neg(r, out=e[: len(r)]).exp_()
        if dkf is not None:
            torch.add(r, 1.0, out=torch.from_numpy(dkf[lo : lo + _GRAM_BLOCK])).mul_(eb)
        r.addcmul_(r, r, value=1.0 / 3.0).mul_(eb).add_(eb)  # (1 + r + r²/3)·e^{−r}
    return out


class MarginalLikelihood:
    """The negative log marginal likelihood per target value, and its gradient, of p outputs that
    share one kernel (the sum of their likelihoods, one Cholesky factorisation for all of them),
    as a function of ``theta = [log ℓ (F), log s², log σ²]`` for fixed data: X (N, F) and Yn
    (N, p) float64 arrays or CPU tensors (standardised targets); ``noise_scale`` (N,): the rows'
    relative noise variances ρ (the noise is ``σ²·ρ_i``; None: σ² on every row). A failed
    factorisation gives +inf.

    The gradient is analytic, ``∂/∂θ = ½ tr(W ∂K/∂θ)`` with ``W = p K⁻¹ − ααᵀ``, ``α = K⁻¹Y``
    (Rasmussen & Williams 2006, eq. 5.9): for the length scales ``Σᵢⱼ Gᵢⱼ (xᵢd − xⱼd)²``,
    ``G = W ⊙ ∂K/∂log ℓ``'s factor, reduced to one symmetric product ``G·[X, 1]``; for the signal
    variance ``tr(W·s²K_f) = tr(W K) − tr(W·noise) = pN − Σ α⊙Y − tr(W·noise)`` (``K_f`` the
    unit kernel, ``Kα = Y``), no pass at all. Tested against GPyTorch's
    ``ExactMarginalLogLikelihood`` and finite differences.

    The (N, N) work of one evaluation: the kernel's exponent by one GEMM, the kernel by a few
    in-place passes (the exponential in torch, whose vectorised ``exp`` is several times NumPy's
    here), LAPACK's Cholesky factorisation, solve and inverse in one buffer (its lower triangle:
    the Fortran-ordered transpose of a C-ordered buffer is the same symmetric matrix), ``W`` by
    one rank-p update of that triangle, and the one product. The two or three (N, N) buffers are
    kept between evaluations (a fresh 77 MB array costs more in page faults than a pass over
    it), and every evaluation is remembered (a few hundred values and gradients): a refinement
    that starts where the choice among starts evaluated (:meth:`ResidualGP._best_part`) does
    not factorise again. On 3,094
    poses and one thread half the time of the torch path it replaced (docs/performance-notes.md).
    """

    def __init__(self, X, Yn, kernel: str = "matern52", noise_scale=None):
        self.X = np.asarray(X, dtype=np.float64)
        self.Yn = np.asarray(Yn, dtype=np.float64)
        self.kernel = kernel
        self.rho = None if noise_scale is None else np.asarray(noise_scale, dtype=np.float64)
        n = len(self.X)
        self._buffers = [np.empty((n, n)) for _ in range(2 if kernel == "rbf" else 3)]  # K_f, K and the Matérn's derivative factor
        self._seen: dict[bytes, tuple[float, np.ndarray]] = {}

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        theta = np.asarray(theta, dtype=np.float64)
        key = theta.tobytes()
        if key not in self._seen:
            value, grad = self._evaluate(theta)
            self._seen[key] = (value, grad)
        value, grad = self._seen[key]
        return value, grad.copy()

    def _unit_kernel(self, Xs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(K_f, ∂K_f's factor, a free buffer, the factor's constant)`` for the inputs divided
        by the length scales: ``∂K_f/∂log ℓ_d = c·dK_f ⊙ D_d``, D_d the squared distances."""
        buf = self._buffers
        if self.kernel == "rbf":
            _unit_gram(Xs, "rbf", buf[0])
            return buf[0], buf[0], buf[1], 1.0
        _unit_gram(Xs, self.kernel, buf[0], buf[2])
        return buf[0], buf[2], buf[1], 5.0 / 3.0

    def _evaluate(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        from scipy.linalg import blas, lapack

        X, Yn, rho = self.X, self.Yn, self.rho
        F = X.shape[1]
        N, p = Yn.shape
        ls, sf2, sn2 = np.exp(theta[:F]), math.exp(theta[F]), math.exp(theta[F + 1])
        Xs = X / ls
        Kf, dKf, K, c = self._unit_kernel(Xs)
        np.multiply(Kf, sf2, out=K)
        noise = sn2 + JITTER if rho is None else sn2 * rho + JITTER
        K.flat[:: N + 1] += noise
        C, info = lapack.dpotrf(K.T, lower=1, overwrite_a=1, clean=0)
        if info != 0:
            return math.inf, np.zeros_like(theta)
        alpha, _ = lapack.dpotrs(C, Yn, lower=1)
        ya = float(np.vdot(Yn, alpha))
        value = 0.5 * ya + p * float(np.log(np.diagonal(C)).sum()) + 0.5 * N * p * math.log(2 * math.pi)
        C, info = lapack.dpotri(C, lower=1, overwrite_c=1)
        if info != 0:
            return math.inf, np.zeros_like(theta)
        W = blas.dsyrk(-1.0, alpha, beta=float(p), c=C, lower=1, overwrite_c=1)  # p·K⁻¹ − ααᵀ (lower triangle)
        diag_w = np.diagonal(W)
        grad = np.empty(F + 2)
        grad[F + 1] = 0.5 * sn2 * float(diag_w.sum() if rho is None else diag_w @ rho)
        grad[F] = 0.5 * (N * p - ya - float(diag_w @ np.broadcast_to(noise, (N,))))
        G = np.multiply(W, dKf.T, out=W)  # the lower triangle of W ⊙ dKf
        GZ = blas.dsymm(c * sf2, G, np.asfortranarray(np.concatenate([Xs, np.ones((N, 1))], axis=1)), lower=1)  # [G·Xs, G·1]
        grad[:F] = np.add.reduce((Xs * Xs) * GZ[:, F:], axis=0) - np.add.reduce(Xs * GZ[:, :F], axis=0)
        return value / (N * p), grad / (N * p)


def shared_nll(theta: np.ndarray, X, Yn, kernel: str = "matern52", noise_scale=None) -> tuple[float, np.ndarray]:
    """:class:`MarginalLikelihood` of ``(X, Yn, kernel, noise_scale)`` at ``theta``, once: its
    value per target value and its gradient."""
    return MarginalLikelihood(X, Yn, kernel, noise_scale)(theta)


def fit_shared(nll: MarginalLikelihood, *, start: float = 1.0, max_iter: int = MAX_ITER, theta0: np.ndarray | None = None, ftol: float | None = None) -> np.ndarray:
    """``theta = [log ℓ (F), log s², log σ²]`` of one kernel shared by the outputs of ``nll``'s
    data (:class:`MarginalLikelihood`), maximising the likelihood by L-BFGS-B within
    :data:`BOUNDS`, started at ℓ = ``start`` for every feature, s² = 1, σ² = 0.1 (scikit-learn's
    defaults, ℓ aside), or at ``theta0`` where given; ``ftol``: L-BFGS-B's relative decrease to
    stop at (None: SciPy's default, 2.2e-9)."""
    from scipy.optimize import minimize

    F = nll.X.shape[1]
    bounds = [tuple(math.log(b) for b in BOUNDS["length_scale"])] * F + [tuple(math.log(b) for b in BOUNDS[k]) for k in ("signal_var", "noise_var")]
    theta0 = np.r_[np.full(F, math.log(start)), 0.0, math.log(0.1)] if theta0 is None else np.asarray(theta0, dtype=np.float64)
    options = {"maxiter": int(max_iter)} | ({} if ftol is None else {"ftol": float(ftol)})
    res = minimize(nll, theta0, jac=True, method="L-BFGS-B", bounds=bounds, options=options)
    return np.clip(res.x, [b[0] for b in bounds], [b[1] for b in bounds])


REFINE_FTOL = 1e-6
"""The refinement's stop (:func:`fit_shared`'s ``ftol``, on the likelihood per target value):
a step that gains less than 1e-6 per value gains ~0.01 nats on all of ``armcal compare``'s
3,094 simulated poses × 3 outputs, nothing a posterior can show, at O(n³) a step. There it
saves 5 of 64 steps on every pose, the held-out position mean the same to 5 digits (0.04687 mm
at 1e-7 and at 1e-6; docs/performance-notes.md)."""


def _reopened(theta: np.ndarray, F: int, scale: float) -> np.ndarray:
    """``theta`` with the length scales at their upper bound set to ``scale``: there a feature is
    switched off and the likelihood's gradient in it vanishes, so no step of a refinement on more
    poses could switch it back on where those poses want it (on ``armcal compare``'s simulated
    split the 1,000-pose subset set ℓ = 1000 for sin q4 and sin q6, every pose wants 3.7 and 27:
    refined from the bound, the held-out error was 22 % worse than the exact search's)."""
    th = np.array(theta, dtype=np.float64)
    at_bound = th[:F] >= math.log(BOUNDS["length_scale"][1]) - 1e-6
    th[:F][at_bound] = math.log(scale)
    return th


def _spd_inverse(C: np.ndarray) -> np.ndarray:
    """The inverse (full, symmetric) of the symmetric positive definite matrix whose lower
    triangle ``C`` holds (the rest is ignored): LAPACK's Cholesky factorisation and inverse."""
    from scipy.linalg import lapack

    F, info = lapack.dpotrf(np.asfortranarray(C), lower=1, overwrite_a=1, clean=0)
    if info == 0:
        F, info = lapack.dpotri(F, lower=1, overwrite_c=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"a fold's block of the inverse kernel matrix is not positive definite (LAPACK info {info})")
    lower = np.tril(F)
    return lower + np.tril(F, -1).T


_PREDICT_BLOCK = 512  # query rows per cross-kernel and triangular solve of a batched prediction (docs/performance-notes.md)


class _OutputGP:
    """The exact float64 posterior of p independent GPs on the same inputs (one per target column).

    Targets ``Y`` (N, p) are in their own units; output j's kernel works on
    ``(Y_j − y_mean_j) / y_std_j`` with hyper-parameters ``log_ls[j]`` (F,), ``log_sf2[j]``,
    ``log_sn2[j]`` (standardised units); ``noise_scale`` (N,) the rows' relative noise variances
    ρ (noise ``σ_j²·ρ_i``), or None (``σ_j²`` on every row).
    """

    def __init__(self, X, Y, log_ls, log_sf2, log_sn2, kernel: str = "rbf", noise_scale=None):
        self.kernel = kernel
        self.noise_scale = None if noise_scale is None else np.asarray(noise_scale, dtype=np.float64)
        self.X = np.asarray(X, dtype=np.float64)
        self.Y = np.asarray(Y, dtype=np.float64)
        p = self.Y.shape[1]
        self.y_mean = self.Y.mean(axis=0)
        std = self.Y.std(axis=0)
        self.y_std = np.where(std > 0, std, 1.0)
        self.log_ls = np.broadcast_to(np.asarray(log_ls, dtype=np.float64), (p, self.X.shape[1])).copy()
        self.log_sf2 = np.broadcast_to(np.asarray(log_sf2, dtype=np.float64), (p,)).copy()
        self.log_sn2 = np.broadcast_to(np.asarray(log_sn2, dtype=np.float64), (p,)).copy()
        self._build()

    @staticmethod
    def _t(x):
        return torch.as_tensor(x, dtype=torch.float64)

    def _factor(self, j: int) -> np.ndarray:
        """The lower Cholesky factor (N, N), Fortran-ordered, of output j's noisy kernel matrix:
        the kernel by :func:`_unit_gram`, LAPACK's factorisation in its buffer."""
        from scipy.linalg import lapack

        n = len(self.X)
        K = _unit_gram(self.X * np.exp(-self.log_ls[j]), self.kernel, np.empty((n, n)))
        K *= math.exp(self.log_sf2[j])
        K.flat[:: n + 1] += math.exp(self.log_sn2[j]) * (1.0 if self.noise_scale is None else self.noise_scale) + JITTER
        L, info = lapack.dpotrf(K.T, lower=1, overwrite_a=1, clean=1)  # the transpose of a symmetric C-ordered buffer: the same matrix
        if info != 0:
            raise np.linalg.LinAlgError(f"the GP's kernel matrix of output {j} is not positive definite (LAPACK dpotrf info {info})")
        return L

    def _build(self):
        from scipy.linalg import lapack

        Yn = (self.Y - self.y_mean) / self.y_std
        self.__dict__.pop("_numpy_factors", None)  # the few-row and batched predictions' views of the old factors
        self.__dict__.pop("_block_factors", None)
        self._L, self._alpha = [], []
        self.nll_ = 0.0  # negative log marginal likelihood of the standardised targets, all outputs
        for j in range(self.Y.shape[1]):
            same = j > 0 and self._same(j, j - 1)  # a shared kernel: one factorisation for its outputs
            L = self._L[-1] if same else torch.from_numpy(self._factor(j))
            self._L.append(L)
            alpha = lapack.dpotrs(L.numpy(), Yn[:, j : j + 1], lower=1)[0][:, 0]
            self._alpha.append(torch.from_numpy(alpha))
            self.nll_ += 0.5 * float(Yn[:, j] @ alpha) + float(np.log(np.diagonal(L.numpy())).sum()) + 0.5 * len(Yn) * math.log(2 * math.pi)

    def _same(self, i: int, j: int) -> bool:
        """Outputs i and j have the same hyper-parameters (the same kernel matrix)."""
        return bool(np.array_equal(self.log_ls[i], self.log_ls[j]) and self.log_sf2[i] == self.log_sf2[j] and self.log_sn2[i] == self.log_sn2[j])

    def predict(self, Xs, variance: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Mean (N, p) and predictive variance (N, p; None without ``variance``: the triangular
        solve, O(N·n²), is most of the cost) of the measured target, noise included, both in
        target units (unit and unit²). Up to :data:`FEW_ROWS` rows in NumPy
        (:meth:`_predict_numpy`: the same formulas, without torch's per-operation cost)."""
        Xs = np.asarray(Xs, dtype=np.float64)
        if len(Xs) <= FEW_ROWS:
            return self._predict_numpy(Xs, variance)
        return self._predict_blocks(Xs, variance, torch.get_num_threads())

    def _predict_blocks(self, Xs: np.ndarray, variance: bool, threads: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`predict` of many rows in NumPy and LAPACK float64, :data:`_PREDICT_BLOCK` rows
        at a time on ``threads`` threads (:func:`_in_row_blocks`): per distinct kernel one
        in-place cross-kernel (:func:`_kernel_block`), its product with the weights and, for the
        variance, one triangular solve. The same numbers as :meth:`_predict_torch` up to rounding."""
        from scipy.linalg import solve_triangular

        groups = self.__dict__.get("_block_factors")
        if groups is None:
            groups = []
            for j in range(len(self._L)):
                if j > 0 and self._same(j, j - 1):
                    groups[-1][0].append(j)
                    continue
                inv_ls = np.exp(-self.log_ls[j])
                groups.append(([j], inv_ls, kernel_gemm_factors(self.X * inv_ls, self.kernel), math.exp(self.log_sf2[j]), math.exp(self.log_sn2[j]), self._L[j].numpy()))
            groups = self._block_factors = [(cols, inv_ls, W, sf2, sn2, L, np.ascontiguousarray(np.stack([self._alpha[c].numpy() for c in cols], 1))) for cols, inv_ls, W, sf2, sn2, L in groups]
        n, block = len(self.X), _PREDICT_BLOCK
        mean = np.empty((len(Xs), len(self._L)))
        var = np.empty_like(mean) if variance else None
        left = [_gemm_left(Xs * g[1], self.kernel) for g in groups]

        def rows(lo: int, hi: int) -> None:
            buf, tmp = np.empty((block, n)), np.empty((block, n)) if self.kernel == "matern52" else None
            for i in range(lo, hi, block):
                m = min(block, hi - i)
                for (cols, _, W, sf2, sn2, L, alpha), A in zip(groups, left):
                    k = _kernel_block(A[i : i + m], W, self.kernel, buf[:m], None if tmp is None else tmp[:m])
                    mean[i : i + m, cols] = (k @ alpha) * sf2
                    if variance:
                        V = solve_triangular(L, k.T, lower=True, check_finite=False, overwrite_b=True)  # L⁻¹k, in k's buffer
                        var[i : i + m, cols] = (np.maximum(sf2 - sf2 * sf2 * np.einsum("ij,ij->j", V, V), 0.0) + sn2)[:, None]

        _in_row_blocks(rows, len(Xs), threads, block)
        return mean * self.y_std + self.y_mean, var * self.y_std**2 if variance else None

    def _predict_torch(self, Xs, variance: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`predict` of rows in torch, with the whole cross-kernel: the naive twin of
        :meth:`_predict_blocks` (tests)."""
        Xs, X = self._t(Xs), self._t(self.X)
        mean, var = [], []
        for j, (L, alpha) in enumerate(zip(self._L, self._alpha)):
            if j > 0 and self._same(j, j - 1):  # shared kernel: the same cross-kernel and variance
                mean.append(Ks @ alpha)
                if variance:
                    var.append(var[-1])
                continue
            Ks = _kernel(Xs, X, self._t(self.log_ls[j]), self._t(self.log_sf2[j]), self.kernel)
            mean.append(Ks @ alpha)
            if variance:
                V = torch.linalg.solve_triangular(L, Ks.T, upper=False)
                var.append((math.exp(self.log_sf2[j]) - (V * V).sum(0)).clamp_min(0.0) + math.exp(self.log_sn2[j]))
        mean = torch.stack(mean, 1).numpy() * self.y_std + self.y_mean
        return mean, torch.stack(var, 1).numpy() * self.y_std**2 if variance else None

    def _predict_numpy(self, Xs: np.ndarray, variance: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`predict` for a few rows in NumPy float64: one cross-kernel and one triangular
        solve per distinct kernel (the factors read once, as views)."""
        from scipy.linalg import solve_triangular

        c = self.__dict__.get("_numpy_factors")
        if c is None:
            c = self._numpy_factors = ([L.numpy() for L in self._L], np.stack([a.numpy() for a in self._alpha], 1))
        Ls, alpha = c
        mean = np.empty((len(Xs), len(Ls)))
        var = np.empty((len(Xs), len(Ls))) if variance else None
        for j in range(len(Ls)):
            if j > 0 and self._same(j, j - 1):  # shared kernel: the same cross-kernel and variance
                mean[:, j] = Ks @ alpha[:, j]
                if variance:
                    var[:, j] = var[:, j - 1]
                continue
            Ks = _kernel_numpy(Xs, self.X, self.log_ls[j], self.log_sf2[j], self.kernel)
            mean[:, j] = Ks @ alpha[:, j]
            if variance:
                V = solve_triangular(Ls[j], Ks.T, lower=True, check_finite=False)
                var[:, j] = np.maximum(math.exp(self.log_sf2[j]) - np.add.reduce(V * V, axis=0), 0.0) + math.exp(self.log_sn2[j])
        return mean * self.y_std + self.y_mean, var * self.y_std**2 if variance else None

    def mean_torch(self, Xs: torch.Tensor) -> torch.Tensor:
        """Differentiable predictive mean (N, p) in target units for features Xs (N, F) float64."""
        X = self._t(self.X)
        if all(self._same(j, 0) for j in range(len(self._alpha))):  # shared kernel: one cross-kernel
            cols = [_kernel(Xs, X, self._t(self.log_ls[0]), self._t(self.log_sf2[0]), self.kernel) @ torch.stack(self._alpha, 1)]
            return cols[0] * self._t(self.y_std) + self._t(self.y_mean)
        cols = [_kernel(Xs, X, self._t(self.log_ls[j]), self._t(self.log_sf2[j]), self.kernel) @ a for j, a in enumerate(self._alpha)]
        return torch.stack(cols, 1) * self._t(self.y_std) + self._t(self.y_mean)

    def cv_predict(self, folds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K-fold held-out mean and variance (N, p), target units: each fold predicted from the
        posterior conditioned on the other folds, hyper-parameters and target scaling fixed.

        Exact and without refitting: with ``K⁻¹`` the inverse (noisy) Gram matrix and
        ``C = [K⁻¹]_II`` its block on fold I, the held-out residual is ``C⁻¹ [K⁻¹ y]_I`` and the
        predictive covariance ``C⁻¹`` (Rasmussen & Williams 2006, §5.4.2, for blocks).
        """
        from scipy.linalg import lapack

        mean, var = np.empty_like(self.Y), np.empty_like(self.Y)
        Yn = (self.Y - self.y_mean) / self.y_std
        idx = [np.flatnonzero(folds == f) for f in np.unique(folds)]
        blocks = None
        for j, (L, alpha) in enumerate(zip(self._L, self._alpha)):
            if blocks is None or not self._same(j, j - 1):  # a shared kernel: the same inverse blocks
                Kinv, info = lapack.dpotri(np.array(L.numpy(), order="F"), lower=1, overwrite_c=1)  # the lower triangle of K⁻¹
                if info != 0:
                    raise np.linalg.LinAlgError(f"the GP's kernel matrix of output {j} could not be inverted (LAPACK dpotri info {info})")
                blocks = [(i, _spd_inverse(Kinv[np.ix_(i, i)])) for i in idx]  # a sorted block of the lower triangle: the block's lower triangle
                del Kinv
            a = alpha.numpy()
            for i, Ci in blocks:
                mean[i, j] = Yn[i, j] - Ci @ a[i]
                var[i, j] = np.diagonal(Ci)
        return mean * self.y_std + self.y_mean, var * self.y_std**2

    def refit(self, X, Y, noise_scale=None) -> "_OutputGP":
        """The same hyper-parameters conditioned on other data (the target scaling re-estimated)."""
        return _OutputGP(X, Y, self.log_ls, self.log_sf2, self.log_sn2, self.kernel, noise_scale)

    def to_state(self) -> tuple[dict, dict]:
        meta = {"log_length_scales": self.log_ls.tolist(), "log_signal_var": self.log_sf2.tolist(), "log_noise_var": self.log_sn2.tolist(), "kernel": self.kernel}
        arrays = {"X": self.X, "Y": self.Y}
        if self.noise_scale is not None:
            arrays["noise_scale"] = self.noise_scale
        return meta, arrays

    @classmethod
    def from_state(cls, meta: dict, arrays: dict) -> "_OutputGP":
        return cls(arrays["X"], arrays["Y"], meta["log_length_scales"], meta["log_signal_var"], meta["log_noise_var"], meta.get("kernel", "rbf"), arrays.get("noise_scale"))


# ------------------------------------------------------------------------------------------------
def _batch_gp_class():
    """GPyTorch's exact GP with a zero mean and a batch of independent ARD-RBF kernels (built
    lazily: gpytorch is imported only when a GP is fitted)."""
    import gpytorch

    class BatchGP(gpytorch.models.ExactGP):
        def __init__(self, X, Y, likelihood, batch, kernel="rbf"):
            super().__init__(X, Y, likelihood)
            d = X.shape[-1]
            lo, hi = BOUNDS["length_scale"]
            cls = {"rbf": gpytorch.kernels.RBFKernel, "matern52": lambda **kw: gpytorch.kernels.MaternKernel(nu=2.5, **kw)}[kernel]
            rbf = cls(ard_num_dims=d, batch_shape=batch, lengthscale_constraint=gpytorch.constraints.Interval(lo, hi))
            lo, hi = BOUNDS["signal_var"]
            self.covar_module = gpytorch.kernels.ScaleKernel(rbf, batch_shape=batch, outputscale_constraint=gpytorch.constraints.Interval(lo, hi))
            self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch)

        def forward(self, x):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))

    return BatchGP


def _gpytorch_model(X: np.ndarray, Yn: np.ndarray, shared: bool = False, kernel: str = "rbf", start: float = 1.0):
    """A float64 :class:`BatchGP` on features X (N, F) and standardised targets Yn (N, p), one
    batch member per column (``shared``: all with the same hyper-parameters), started at
    scikit-learn's defaults (ℓ = 1, s² = 1, σ² = 0.1)."""
    import gpytorch

    p = Yn.shape[1]
    batch = torch.Size([]) if shared else torch.Size([p])
    Xb = torch.as_tensor(X, dtype=torch.float64).expand(p, *X.shape)
    Yb = torch.as_tensor(Yn.T.copy(), dtype=torch.float64)
    lo, hi = BOUNDS["noise_var"]
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch, noise_constraint=gpytorch.constraints.Interval(lo, hi))
    model = _batch_gp_class()(Xb, Yb, likelihood, batch, kernel).double()
    model.covar_module.base_kernel.lengthscale = torch.full((*batch, 1, X.shape[1]), float(start), dtype=torch.float64)
    model.covar_module.outputscale = torch.ones(batch, dtype=torch.float64)
    likelihood.noise = torch.full((*batch, 1), 0.1, dtype=torch.float64)
    return model, Xb, Yb


def _exact_settings():
    """GPyTorch settings of an exact, Cholesky-based marginal likelihood (no CG / Lanczos)."""
    import contextlib

    import gpytorch

    stack = contextlib.ExitStack()
    stack.enter_context(gpytorch.settings.max_cholesky_size(10**7))
    stack.enter_context(gpytorch.settings.fast_computations(covar_root_decomposition=False, log_prob=False, solves=False))
    stack.enter_context(gpytorch.settings.cholesky_jitter(double_value=JITTER))
    return stack


def fit_hyperparameters(X, Yn, *, shared: bool = False, max_iter: int = MAX_ITER, kernel: str = "rbf", start: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ARD-RBF + noise hyper-parameters of independent GPs, one per column of Yn, by GPyTorch's
    exact marginal likelihood (L-BFGS, strong-Wolfe line search, Cholesky, float64).

    Args:
        X: (N, F) features; Yn: (N, p) standardised targets (zero mean, unit std per column).
        shared: one set of hyper-parameters for all columns (their likelihoods summed), as
            scikit-learn fits a multi-output target; else one set per column.
        max_iter: L-BFGS iterations.
        kernel: one of :data:`KERNEL_FORMS`; start: the initial length scale of every feature.
    Returns:
        ``(log ℓ (p, F), log s² (p,), log σ² (p,))`` in standardised units, within :data:`BOUNDS`.
    """
    import gpytorch

    model, Xb, Yb = _gpytorch_model(np.asarray(X, dtype=np.float64), np.asarray(Yn, dtype=np.float64), shared, kernel, start)
    model.train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(model.likelihood, model)
    opt = torch.optim.LBFGS(model.parameters(), lr=1.0, max_iter=int(max_iter), line_search_fn="strong_wolfe", tolerance_grad=1e-6, tolerance_change=1e-10)

    def closure():
        opt.zero_grad()
        loss = -mll(model(Xb), Yb).sum()  # the batch members are independent: one sum, p optima
        loss.backward()
        return loss

    with _exact_settings(), warnings.catch_warnings():
        warnings.simplefilter("ignore", gpytorch.utils.warnings.NumericalWarning)
        opt.step(closure)
    k, p = model.covar_module, Yb.shape[0]
    ls = k.base_kernel.lengthscale.detach().reshape(-1, Xb.shape[-1]).expand(p, -1)
    sf2, sn2 = k.outputscale.detach().reshape(-1).expand(p), model.likelihood.noise.detach().reshape(-1).expand(p)
    return torch.log(ls).numpy().copy(), torch.log(sf2).numpy().copy(), torch.log(sn2).numpy().copy()


# ------------------------------------------------------------------------------------------------
def _noise_shape(sigma: np.ndarray) -> np.ndarray:
    """(N,) relative noise variances ``σ_i² / mean(σ²)`` (mean 1) of per-row σ (N,)."""
    v = np.asarray(sigma, dtype=np.float64) ** 2
    return v / v.mean()


class ResidualGP:
    """GP residual model of a skeleton in the robot base frame, scikit-learn style.

    Args:
        features: joint features, one of :data:`FEATURES` (``"sincos"``: ``[sin q, cos q]``).
        kernels: ``"independent"``: hyper-parameters per output; ``"shared"``: one set per part
            (position, orientation) for its three outputs.
        max_exact: hyper-parameters by the marginal likelihood on all poses up to this many;
            above, on a seeded random subset of this many (the posterior always uses all poses).
        max_iter: L-BFGS iterations on the marginal likelihood.
        cv_folds: folds of the cross-validation that calibrates the 95 % radii (0: no calibration,
            the raw Gaussian radius).
        coverage: the probability the radii are calibrated to (0.95).
        seed: seeds the hyper-parameter subset and the folds; same seed, same model.
        num_threads: torch and BLAS threads while fitting (None: leave them). One is the default:
            on a shared, loaded 2-core machine two BLAS threads made the exact fit many times slower.
        kernel: the kernel's form, one of :data:`KERNEL_FORMS` (``"rbf"``, the issue's baseline;
            ``"matern52"``, whose rougher sample paths suit measured residuals better).
        solver: ``"gpytorch"`` (GPyTorch's marginal likelihood, the reference) or ``"analytic"``
            (:func:`shared_nll`, the same likelihood with one factorisation per part; shared
            kernels only).
        refine_iter: with more than ``max_exact`` poses, the starts' subset optima are ranked by
            their marginal likelihood on every pose and the best is refined by up to this many
            L-BFGS iterations on every pose (stopping at :data:`REFINE_FTOL`), its length scales
            at the upper bound reopened first (:func:`_reopened`) (0: none, the subset's
            likelihood ranks them; the analytic solver only): the subset finds the modes, every
            pose chooses one and its optimum, at a few O(n³) steps instead of a whole search.
        starts: initial length scales of the marginal-likelihood search, one run each; the run
            whose hyper-parameters give the best marginal likelihood (on the poses they were
            fitted on) is kept. The likelihood of these residuals is multi-modal:
            on real UR10 data a single start at ℓ = 1 on a subset found a smooth mode that
            doubled the error of the one the search over starts finds.

    Fitted attributes: ``position_`` / ``orientation_`` (:class:`_OutputGP`, orientation None
    when no ``dpsi`` was given), ``r95_scale_`` (``{"position", "orientation"}`` CV factors),
    ``n_train_``, ``n_hyper_`` (poses the marginal likelihood saw), ``fit_seconds_``.
    """

    def __init__(self, *, features="sincos", kernels="shared", max_exact=MAX_EXACT, max_iter=MAX_ITER, cv_folds=5, coverage=0.95, seed=0, num_threads=1, kernel="rbf", solver="gpytorch", starts=(1.0,), refine_iter=0):
        self.refine_iter = refine_iter
        self.kernel = kernel
        self.solver = solver
        self.starts = tuple(float(v) for v in starts)
        self.features = features
        self.kernels = kernels
        self.max_exact = max_exact
        self.max_iter = max_iter
        self.cv_folds = cv_folds
        self.coverage = coverage
        self.seed = seed
        self.num_threads = num_threads

    def fit(self, q, dP_mm, dpsi_rad=None, *, scale_rows=None, point_sigma_mm=None) -> "ResidualGP":
        """Fit to joint angles q (N, 6) rad, position residuals dP_mm (N, 3) mm and, optionally,
        orientation residuals dpsi_rad (N, 3) rad (rotation vectors, ``R_meas = Exp(dpsi)·R_t``).

        ``scale_rows``: the rows whose K-fold errors calibrate the 95 % radius (default all): the
        rows whose residuals are honest, when the others come from a model fitted on them. The
        K-fold predictions of every row stay in ``cv_`` (``{part: (mean, var)}``, target units).
        ``point_sigma_mm`` (N,): each row's per-axis measurement σ (mm), the shape of the position
        part's noise (see the module docstring); None: one noise level for every row."""
        import time

        if self.features not in FEATURES:
            raise ArmcalError(f"unknown GP features {self.features!r}: expected one of {', '.join(FEATURES)}")
        if self.kernels not in KERNELS:
            raise ArmcalError(f"unknown GP kernels {self.kernels!r}: expected one of {', '.join(KERNELS)}")
        if self.kernel not in KERNEL_FORMS or self.solver not in SOLVERS:
            raise ArmcalError(f"GP kernel must be one of {', '.join(KERNEL_FORMS)} and solver one of {', '.join(SOLVERS)}, found {self.kernel!r} and {self.solver!r}")
        if self.solver == "analytic" and self.kernels != "shared":
            raise ArmcalError("the analytic GP solver fits shared kernels only: use kernels='shared' or solver='gpytorch'")
        if not self.starts or min(self.starts) <= 0:
            raise ArmcalError(f"GP starts must be positive initial length scales, found {self.starts}")
        self._scale_rows = None if scale_rows is None else np.asarray(scale_rows, dtype=int)
        if not 0.0 < float(self.coverage) < 1.0:
            raise ArmcalError(f"coverage must be in (0, 1), found {self.coverage}")
        if int(self.max_exact) < 10 or int(self.max_iter) < 1:
            raise ArmcalError(f"max_exact must be >= 10 and max_iter >= 1, found {self.max_exact} and {self.max_iter}")
        if isinstance(self.refine_iter, bool) or int(self.refine_iter) != self.refine_iter or self.refine_iter < 0:
            raise ArmcalError(f"refine_iter must be a whole number >= 0, found {self.refine_iter!r}")
        if self.refine_iter and self.solver != "analytic":
            raise ArmcalError("refine_iter refines the analytic solver's hyper-parameters: use solver='analytic' or refine_iter=0")
        sigma = None if point_sigma_mm is None else np.asarray(point_sigma_mm, dtype=np.float64)
        if sigma is not None and (sigma.shape != (len(np.asarray(q)),) or not np.all(np.isfinite(sigma) & (sigma > 0))):
            raise DataError(f"point_sigma_mm: expected one positive σ (mm) per pose ({len(np.asarray(q))}), found shape {sigma.shape}")
        if sigma is not None and self.kernels != "shared":
            raise ArmcalError("per-point noise (point_sigma_mm) needs shared kernels: use kernels='shared'")
        t0 = time.perf_counter()
        with limit_threads(self.num_threads, blas=True):
            self._fit(q, dP_mm, dpsi_rad, sigma)
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _fit(self, q, dP, dpsi, sigma=None) -> None:
        X = joint_features(q, self.features)
        parts = {"position": dP, "orientation": dpsi}
        for name, Y in parts.items():
            if Y is not None and np.shape(Y) != (len(X), 3):
                raise DataError(f"{name} residuals: expected shape ({len(X)}, 3), found {np.shape(Y)}")
            if Y is not None and not np.all(np.isfinite(Y)):
                raise DataError(f"{name} residuals hold NaN or infinite values; drop or fix those rows")
        if len(X) < 10:
            raise DataError(f"a GP residual model needs at least 10 poses, found {len(X)}")
        Y = np.concatenate([np.asarray(v, dtype=np.float64) for v in parts.values() if v is not None], axis=1)
        self.n_train_ = len(X)
        sub = np.arange(len(X))
        if len(X) > int(self.max_exact):
            sub = np.sort(np.random.default_rng(self.seed).choice(len(X), size=int(self.max_exact), replace=False))
        self.n_hyper_ = len(sub)
        std = Y[sub].std(axis=0)
        Yn = (Y[sub] - Y[sub].mean(axis=0)) / np.where(std > 0, std, 1.0)
        rho, rho_h = (None, None) if sigma is None else (_noise_shape(sigma), _noise_shape(sigma[sub]))
        self.position_ = self._best_part(X, Y[:, :3], X[sub], Yn[:, :3], rho, rho_h)
        self.orientation_ = None if dpsi is None else self._best_part(X, Y[:, 3:], X[sub], Yn[:, 3:])
        self.cv_ = {}
        self.r95_scale_ = {name: self._cv_scale(name, part) for name, part in self._parts() if part is not None}

    def _hyperparameters(self, Xh, Yn, start: float, rho_h=None):
        """``(log ℓ (3, F), log s² (3,), log σ² (3,))`` of one part from one start (``rho_h``: the
        rows' relative noise variances, which only the analytic likelihood takes)."""
        if self.solver == "analytic" or rho_h is not None:
            th = fit_shared(MarginalLikelihood(Xh, Yn, self.kernel, rho_h), start=start, max_iter=int(self.max_iter))
            F = Xh.shape[1]
            return np.tile(th[:F], (3, 1)), np.full(3, th[F]), np.full(3, th[F + 1])
        return fit_hyperparameters(Xh, Yn, shared=self.kernels == "shared", max_iter=int(self.max_iter), kernel=self.kernel, start=start)

    def _best_part(self, X, Y, Xh, Yn, rho=None, rho_h=None) -> "_OutputGP":
        """The posterior on all poses of the start (:attr:`starts`) whose hyper-parameters give
        the best marginal likelihood on the poses they were fitted on (Xh, Yn; standardised);
        ``rho`` / ``rho_h``: the relative noise variances of X's / Xh's rows, or None."""
        refine = bool(self.refine_iter) and len(Xh) < len(X)
        if refine:  # every pose's likelihood chooses among the subset's modes, then refines the best
            std = Y.std(axis=0)
            every_pose = MarginalLikelihood(X, (Y - Y.mean(axis=0)) / np.where(std > 0, std, 1.0), self.kernel, rho)
        best, hyper = None, None
        for start in self.starts:
            h = self._hyperparameters(Xh, Yn, start, rho_h)
            if refine:
                nll = every_pose(np.r_[h[0][0], h[1][0], h[2][0]])[0]
            else:
                nll = _OutputGP(Xh, Yn, *h, self.kernel, rho_h).nll_ if len(self.starts) > 1 else 0.0
            if best is None or nll < best:
                best, hyper = nll, h
        if refine:
            th = fit_shared(every_pose, max_iter=int(self.refine_iter), theta0=_reopened(np.r_[hyper[0][0], hyper[1][0], hyper[2][0]], X.shape[1], max(self.starts)), ftol=REFINE_FTOL)
            del every_pose
            F = X.shape[1]
            hyper = (np.tile(th[:F], (3, 1)), np.full(3, th[F]), np.full(3, th[F + 1]))
        return _OutputGP(X, Y, *hyper, self.kernel, rho)

    def _parts(self):
        return (("position", self.position_), ("orientation", self.orientation_))

    def _cv_scale(self, name: str, part: _OutputGP) -> float:
        """The factor on the raw radius that makes ``coverage`` of the K-fold held-out errors fall
        inside (hyper-parameters fixed, posterior refitted without each fold), on the scale rows;
        1 if cv_folds < 2."""
        k = int(self.cv_folds)
        if k < 2:
            return 1.0
        folds = pose_folds(np.asarray(part.X), k, self.seed)  # a pose measured more than once: all its rows in one fold
        nested = part.X.shape[0] <= NESTED_CV_MAX
        mean, var = self._nested_cv(part, folds) if nested else part.cv_predict(folds)
        self.cv_[name] = (mean, var)
        rows = slice(None) if self._scale_rows is None else self._scale_rows
        raw = gaussian_norm_quantiles(var[rows], self.coverage)
        return tolerance_quantile(np.linalg.norm(part.Y[rows] - mean[rows], axis=1) / raw, self.coverage)

    def _nested_cv(self, part: _OutputGP, folds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K-fold held-out mean and variance with the hyper-parameters refitted without each fold
        (same starts): on a few dozen poses the hyper-parameters chosen on all of them make the
        shortcut's held-out errors optimistic (orientation coverage 0.75 at 50 Series C poses)."""
        mean, var = np.empty_like(part.Y), np.empty_like(part.Y)
        for f in np.unique(folds):
            i, o = folds != f, folds == f
            Y = part.Y[i]
            std = Y.std(axis=0)
            rho = None if part.noise_scale is None else _noise_shape(np.sqrt(part.noise_scale[i]))
            fit = self._best_part(part.X[i], Y, part.X[i], (Y - Y.mean(axis=0)) / np.where(std > 0, std, 1.0), rho, rho)
            mean[o], var[o] = fit.predict(part.X[o])
        return mean, var

    # --------------------------------------------------------------------------------------------
    def _fitted(self):
        if not hasattr(self, "position_"):
            raise ArmcalError("this ResidualGP is not fitted yet: call fit(q, dP_mm, dpsi_rad)")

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
        for _, part in self._parts():
            mean, var = (None, None) if part is None else part.predict(X, variance=return_std)
            out.append(mean)
            std.append(None if var is None else np.sqrt(var))
        return (out[0], out[1], std[0], std[1]) if return_std else (out[0], out[1])

    def predict_torch(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Differentiable mean residuals ``(dP (N, 3) mm, dpsi (N, 3) rad or None)`` for joint
        angles q (N, 6) rad, a float64 tensor (for ``Calibrator.forward_base``)."""
        self._fitted()
        X = torch.cat([torch.sin(q), torch.cos(q)], dim=-1) if self.features == "sincos" else encode_joints(q)
        return self.position_.mean_torch(X), None if self.orientation_ is None else self.orientation_.mean_torch(X)

    def radius95(self, q, orientation: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Calibrated radii ``(pos_r95_mm (N,), rot_r95_deg (N,) or None)`` within which the
        measured position (orientation) of each pose lies with probability ``coverage``, once the
        predicted residual is applied; ``orientation=False`` leaves the orientation out (None)."""
        self._fitted()
        X = joint_features(q, self.features)
        out = []
        for (name, part), unit in zip(self._parts(), (1.0, 180.0 / math.pi)):
            if part is None or (name == "orientation" and not orientation):
                out.append(None)
                continue
            _, var = part.predict(X)
            out.append(gaussian_norm_quantiles(var, self.coverage) * self.r95_scale_[name] * unit)
        return out[0], out[1]

    # --------------------------------------------------------------------------------------------
    _SETTINGS = ("features", "kernels", "max_exact", "max_iter", "cv_folds", "coverage", "seed", "num_threads", "kernel", "solver", "starts", "refine_iter")

    def to_dict(self) -> dict:
        """JSON-able settings and hyper-parameters; the arrays go in :meth:`to_arrays` (npz)."""
        self._fitted()
        parts = {name: None if part is None else part.to_state()[0] for name, part in self._parts()}
        settings = {k: getattr(self, k) for k in self._SETTINGS}
        return {"kind": "armcal-residual-gp", "version": 2, "settings": settings, "parts": parts, "n_train": self.n_train_, "n_hyper": self.n_hyper_, "r95_scale": self.r95_scale_}

    def to_arrays(self) -> dict[str, np.ndarray]:
        """float64 arrays (training inputs and targets), names prefixed ``gp_<part>_``."""
        self._fitted()
        arrays = {}
        for name, part in self._parts():
            if part is not None:
                arrays |= {f"gp_{name}_{k}": v for k, v in part.to_state()[1].items()}
        return arrays

    @classmethod
    def from_dict(cls, d: dict, arrays: dict) -> "ResidualGP":
        """The fitted model :meth:`to_dict` and :meth:`to_arrays` describe (the posterior is rebuilt).
        Version-1 states of the exact path (one kernel shared by the three outputs) load as three
        equal kernels, the same posterior; those of the retired sparse path are refused."""
        if d.get("kind") != "armcal-residual-gp" or d.get("version") not in (1, 2):
            raise ArmcalError(f"not a residual GP state (kind {d.get('kind')!r}, version {d.get('version')!r})")
        if d["version"] == 1 and d.get("sparse"):
            raise ArmcalError("this residual GP state uses the retired sparse (SGPR) path: refit the model")
        gp = cls(**({"kernels": "shared"} | {k: v for k, v in d["settings"].items() if k in cls._SETTINGS}))
        gp.n_train_ = int(d["n_train"])
        gp.n_hyper_ = int(d.get("n_hyper", d["n_train"]))
        gp.r95_scale_ = dict(d["r95_scale"])
        for name in ("position", "orientation"):
            meta, part = d["parts"].get(name), None
            if meta is not None:
                pre = f"gp_{name}_"
                part = _OutputGP.from_state(meta, {k[len(pre) :]: np.asarray(v, dtype=np.float64) for k, v in arrays.items() if k.startswith(pre)})
            setattr(gp, f"{name}_", part)
        return gp
