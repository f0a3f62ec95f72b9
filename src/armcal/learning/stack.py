"""The residual stack: two Gaussian-process corrections of one skeleton, weighted by honest errors.

armcal's default model on real robots. Two members correct the same kinematic skeleton (pose
``P_t``, ``R_t`` in the robot base frame, mm):

* **networks + GP** — the residual networks' pose ``(P_n, R_n)`` corrected by a GP on the
  networks' own residuals, ``P_a = P_n + g_a(q)``, ``R_a = Exp(γ_a(q))·R_n``;
* **skeleton + GP** — the skeleton corrected by a GP on its residuals (the ``gp`` method),
  ``P_b = P_t + g_b(q)``, ``R_b = Exp(γ_b(q))·R_t``.

The stacked pose averages the two corrections over the skeleton, per part (position,
orientation) with one weight ``w`` each: ``P = P_t + w·(P_a − P_t) + (1 − w)·(P_b − P_t)`` and
``R = Exp(w·ψ_a + (1 − w)·ψ_b)·R_t`` with ``ψ = Log(R·R_tᵀ)`` (the rotation vectors of the
two corrections; they are fractions of a degree, where the mean of rotation vectors is the mean
rotation to second order).

**The weight is chosen on honest errors**, never on the data the members were fitted on: on
the validation rows (which the networks did not train on), each member's error is its GP's
K-fold held-out error there (:attr:`ResidualGP.cv_`), and ``w`` on a grid of WEIGHT_STEP
minimises the mean norm of the combined error ``w·e_a + (1 − w)·e_b``. Where the networks are
already at the noise floor (the simulation) this gives ``w = 1``; where a kernel model captures
what the networks miss (the UR10 of Series C), an interior weight. Two models whose errors are
only partly correlated average to a smaller error than either (on Series C the members' errors
correlate at 0.68).

**Applied only where it helps.** With networks, a part's stacked correction is applied only if
its mean honest error on the validation rows is below the networks' own there; otherwise the
part keeps the networks' pose and the GPs give only its radius. (A significance test, as for the
network branches, was tried: on 30 validation poses it refused real gains; and without networks
the reference is the skeleton's honest residual: K-fold, each pose from a skeleton identified
without it, where the skeleton has many parameters for its poses (the calibrator's rule), else
its own residual. The corrected pose is then judged by the whole chain held out: each fold's
skeleton, a GP fitted on that skeleton's residuals of the other folds, the fold's poses predicted
by both. A new pose meets a skeleton and a GP that never saw it; the in-sample residuals, which
the many parameters shrink, do not show that: judged on them (the GP's K-fold errors against its
in-sample targets), a GP that lost 1-6 % held out was applied on 25-60 simulated poses, and its
radii covered 66-70 % of the held-out errors on one arm.)

**The 95 % radius** of the stacked pose: per axis the members' predictive standard deviations
combine as ``σ = w·σ_a + (1 − w)·σ_b`` (the bound for any correlation of the two errors), the
raw radius is the exact 95 % quantile of the norm of ``N(0, diag(σ²))``, and one factor per part
scales it so that 95 % of the honest combined errors of the validation rows fall inside, with
90 % confidence (:func:`~armcal.learning.gp.tolerance_quantile`; their σ being the K-fold ones). Without validation rows (too few poses to train networks) the stack
is the skeleton member alone (``w = 0``), calibrated on all its K-fold errors.

Units: positions mm, rotation vectors rad, joint angles rad; radii mm and deg.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from armcal.errors import ArmcalError
from armcal.geometry.rotations import rotation_error_numpy, so3_exp, so3_exp_numpy, so3_log
from armcal.learning.gp import ResidualGP, gaussian_norm_quantiles, joint_features, kernel_gemm_factors, kernel_times_numpy, tolerance_quantile

__all__ = ["ResidualStack", "STACK_GP", "WEIGHT_STEP"]

WEIGHT_STEP = 0.05

STACK_GP = {"kernel": "matern52", "solver": "analytic", "starts": (0.3, 1.0, 3.0), "max_exact": 500, "max_iter": 100}
"""The members' GP settings: a Matérn-5/2 ARD kernel shared by the three outputs of each part,
hyper-parameters by the marginal likelihood on a seeded subset of 500 poses from three starts
(the one with the best likelihood there is kept), the posterior on all poses."""

_PARTS = ("position", "orientation")


class ResidualStack:
    """Two GP-corrected members of one skeleton and their honest weights (see the module).

    Fitted attributes: ``model_gp_`` (GP on the networks' residuals, None for a stack of the
    skeleton member alone), ``skeleton_gp_``, ``weight_`` (``{part: w}``, the networks member's
    share), ``applied_`` (``{part: bool}``, the rule above),
    ``r95_scale_`` (``{part: factor}``), ``honest_`` (``{part: mean honest error}`` of the
    chosen weight, mm or rad, on the scale rows), ``n_scale_`` (rows the scale was set on).
    """

    def __init__(self, *, seed: int = 0, gp: dict | None = None, coverage: float = 0.95):
        self.seed = int(seed)
        self.gp = dict(gp or {})
        self.coverage = float(coverage)

    def _member(self) -> ResidualGP:
        return ResidualGP(**(STACK_GP | {"seed": self.seed, "coverage": self.coverage} | self.gp))

    def fit(self, q, model_res, skeleton_res, honest_rows=None, *, skeleton_folds=None, point_sigma_mm=None) -> "ResidualStack":
        """Fit on joint angles q (N, 6) rad.

        Args:
            model_res: ``(dP (N, 3) mm, dpsi (N, 3) rad or None)``, the networks model's
                base-frame residuals (measured minus predicted), or None: no networks (the stack
                is the skeleton member alone).
            skeleton_res: the same for the skeleton.
            honest_rows: rows of q whose networks residuals are honest (not trained on); the
                weights and the radius scale are set on them. Required with ``model_res``.
            skeleton_folds: for a stack without networks, ``(fold (N,), dP (K, N, 3), dpsi (K,
                N, 3) or None)``: the base-frame residuals at every row of the K skeletons of a
                K-fold identification, skeleton k identified without the rows of fold k. The
                honest residuals are then those of each row's own fold, and the correction is
                judged by the whole chain held out: fold k's GP fitted on fold k's skeleton
                residuals of the other rows, predicting fold k's rows (:meth:`_chain_cv`).
                Default None: the skeleton's own residuals are the reference (fair where it has
                few parameters for its poses).
            point_sigma_mm: (N,) each row's measurement σ (mm): the members' position noise
                shape (:class:`ResidualGP`), or None.
        """
        q = np.asarray(q, dtype=np.float64)
        if int((STACK_GP | self.gp).get("cv_folds", 5)) < 2:
            raise ArmcalError("the residual stack weighs and calibrates its members on K-fold predictions: cv_folds must be at least 2")
        self._sigma = None if point_sigma_mm is None else np.asarray(point_sigma_mm, dtype=np.float64)
        self.skeleton_gp_ = self._member().fit(q, *skeleton_res, scale_rows=honest_rows if model_res is not None else None, point_sigma_mm=self._sigma)
        self.model_gp_ = None
        self.orientation_ = skeleton_res[1] is not None
        if model_res is None:
            self.weight_ = {p: 0.0 for p in self._parts()}
            self._decide(None, skeleton_res, np.arange(len(q)), None if skeleton_folds is None else self._chain_cv(q, *skeleton_folds))
            return self
        if honest_rows is None or len(honest_rows) == 0:
            raise ArmcalError("a residual stack with networks needs honest (validation) rows to weigh its members")
        rows = np.asarray(honest_rows, dtype=int)
        self.model_gp_ = self._member().fit(q, *model_res, scale_rows=rows, point_sigma_mm=self._sigma)
        self.weight_ = {}
        for part, Ya, Yb in zip(self._parts(), model_res, skeleton_res):
            ea = (Ya - self.model_gp_.cv_[part][0])[rows]
            eb = (Yb - self.skeleton_gp_.cv_[part][0])[rows]
            grid = np.round(np.arange(0.0, 1.0 + 1e-9, WEIGHT_STEP), 10)
            score = [np.linalg.norm(w * ea + (1 - w) * eb, axis=1).mean() for w in grid]
            self.weight_[part] = float(grid[int(np.argmin(score))])
        self._decide(model_res, skeleton_res, rows)
        return self

    def _chain_cv(self, q, fold, dP, dpsi) -> tuple[tuple, dict]:
        """The skeleton + GP chain held out, per fold k of a K-fold identification: the honest
        residuals ``(dP (N, 3), dpsi or None)`` (each row's from the skeleton identified without
        its fold) and ``{part: mean (N, 3)}``, each row's prediction by a GP (the member's
        settings, hyper-parameters refitted) on the other rows' residuals of that same skeleton.
        A row's corrected error is then what a new pose would meet: neither the skeleton nor the
        GP saw it. (The radii still scale the deployed GP's own K-fold σ, which is what they
        multiply on a new pose: the factor absorbs how much it understates these errors.)"""
        fold = np.asarray(fold)
        n = len(q)
        honest = [np.asarray(dP)[fold, np.arange(n)], None if dpsi is None else np.asarray(dpsi)[fold, np.arange(n)]]
        chain = {p: np.empty((n, 3)) for p in self._parts()}
        for f in np.unique(fold):
            i, o = fold != f, fold == f
            gp = ResidualGP(**(STACK_GP | {"seed": self.seed, "coverage": self.coverage} | self.gp | {"cv_folds": 0}))
            gp.fit(q[i], np.asarray(dP)[f][i], None if dpsi is None or not self.orientation_ else np.asarray(dpsi)[f][i], point_sigma_mm=None if self._sigma is None else self._sigma[i])
            for part, m in zip(self._parts(), gp.predict(q[o])):
                chain[part][o] = m
        return tuple(honest), chain

    def _honest_errors(self, part: str, k: int, model_res, skeleton_res, rows, chain=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At ``rows``: the stacked correction's honest errors (N, 3), the uncorrected model's
        (N, 3), and the stack's per-axis predictive σ (N, 3), from the members' K-fold predictions
        (``chain``, for a skeleton-only stack with folds: :meth:`_chain_cv`'s honest residuals and
        GP means replace the skeleton's own residuals and its GP's K-fold means)."""
        w = self.weight_[part]
        mb, vb = self.skeleton_gp_.cv_[part]  # vb: the deployed GP's σ at poses it did not see, what its radii scale
        base = skeleton_res[k]
        if chain is not None:
            base, mb = chain[0][k], chain[1][part]
        e, s = (1 - w) * (base - mb), (1 - w) * np.sqrt(vb)
        if self.model_gp_ is not None:
            ma, va = self.model_gp_.cv_[part]
            e, s = e + w * (model_res[k] - ma), s + w * np.sqrt(va)
            base = model_res[k]
        return e[rows], base[rows], s[rows]

    def _decide(self, model_res, skeleton_res, rows: np.ndarray, chain=None) -> None:
        """``applied_`` (the rule of the module: applied where it lowers the mean honest error), then ``r95_scale_`` and ``honest_``
        on the errors of the pose each part gives (corrected or not), at ``rows``."""
        self.applied_, self.r95_scale_, self.honest_ = {}, {}, {}
        self.n_scale_ = int(len(rows))
        for k, part in enumerate(self._parts()):
            e, base, s = self._honest_errors(part, k, model_res, skeleton_res, rows, chain)
            ne, nb = np.linalg.norm(e, axis=1), np.linalg.norm(base, axis=1)
            self.applied_[part] = bool(ne.mean() < nb.mean())
            err = ne if self.applied_[part] else nb
            raw = gaussian_norm_quantiles(s**2, self.coverage)
            ratio = err / np.maximum(raw, 1e-300)
            self.r95_scale_[part] = tolerance_quantile(ratio, self.coverage)
            self.honest_[part] = float(err.mean())

    def _parts(self) -> tuple[str, ...]:
        return _PARTS if self.orientation_ else _PARTS[:1]

    # --------------------------------------------------------------------------------------------
    def _fitted(self):
        if not hasattr(self, "skeleton_gp_"):
            raise ArmcalError("this ResidualStack is not fitted yet")

    def radius95(self, q, orientation: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Calibrated radii ``(pos_r95_mm (N,), rot_r95_deg (N,) or None)`` of the stacked pose;
        ``orientation=False`` leaves the orientation out (None: half the cost). A member whose
        weight in a part is 0 adds nothing to its σ, and its variance there is not computed."""
        self._fitted()
        q = np.asarray(q, dtype=np.float64)
        out = []
        members = [(self.skeleton_gp_, lambda w: 1.0 - w)] + ([] if self.model_gp_ is None else [(self.model_gp_, lambda w: w)])
        features: dict = {}
        for part, unit in zip(_PARTS, (1.0, 180.0 / math.pi)):
            if part not in self._parts() or (part == "orientation" and not orientation):
                out.append(None)
                continue
            w, s = self.weight_[part], 0.0
            for gp, coef in members:
                c = coef(w)
                if c != 0.0:
                    if gp.features not in features:
                        features[gp.features] = joint_features(q, gp.features)
                    s = s + c * np.sqrt(getattr(gp, part + "_").predict(features[gp.features])[1])
            out.append(gaussian_norm_quantiles(s**2, self.coverage) * self.r95_scale_[part] * unit)
        return out[0], out[1]

    def module(self) -> "StackMeans":
        """The stacked pose as a TorchScript-able module (:class:`StackMeans`)."""
        self._fitted()
        return StackMeans(self)

    # --------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-able state; the members' arrays go in :meth:`to_arrays`."""
        self._fitted()
        return {
            "kind": "armcal-residual-stack",
            "version": 1,
            "seed": self.seed,
            "coverage": self.coverage,
            "orientation": bool(self.orientation_),
            "weight": self.weight_,
            "applied": self.applied_,
            "r95_scale": self.r95_scale_,
            "honest": self.honest_,
            "n_scale": self.n_scale_,
            "skeleton_gp": self.skeleton_gp_.to_dict(),
            "model_gp": None if self.model_gp_ is None else self.model_gp_.to_dict(),
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        self._fitted()
        arrays = {f"skeleton_{k}": v for k, v in self.skeleton_gp_.to_arrays().items()}
        if self.model_gp_ is not None:
            arrays |= {f"model_{k}": v for k, v in self.model_gp_.to_arrays().items()}
        return arrays

    @classmethod
    def from_dict(cls, d: dict, arrays: dict) -> "ResidualStack":
        if d.get("kind") != "armcal-residual-stack" or d.get("version") != 1:
            raise ArmcalError(f"not a residual stack state (kind {d.get('kind')!r}, version {d.get('version')!r})")
        st = cls(seed=d["seed"], coverage=d["coverage"])
        st.orientation_ = bool(d["orientation"])
        st.weight_, st.r95_scale_, st.honest_, st.n_scale_ = dict(d["weight"]), dict(d["r95_scale"]), dict(d["honest"]), int(d["n_scale"])
        st.applied_ = dict(d["applied"])

        def member(name):
            pre = f"{name}_"
            return ResidualGP.from_dict(d[f"{name}_gp"], {k[len(pre) :]: v for k, v in arrays.items() if k.startswith(pre)})

        st.skeleton_gp_ = member("skeleton")
        st.model_gp_ = None if d.get("model_gp") is None else member("model")
        return st


_MEAN_BLOCK = 128  # query rows per kernel block of a GP mean: its (rows, n) buffer stays in cache through the passes over it (docs/performance-notes.md)


class _MeanGP(torch.nn.Module):
    """The posterior mean of one part of a member (three outputs sharing one kernel) as buffers:
    ``m(x) = k(x, X)·α·std + mean`` on ``x = [sin q, cos q]``, float64."""

    __jit_ignored_attributes__ = ["_arrays"]  # mean_numpy's arrays, built on first use

    def __init__(self, part):
        super().__init__()
        if part is None:
            raise ArmcalError("internal: no GP part to script")
        if not all(part._same(j, 0) for j in range(len(part._alpha))):
            raise ArmcalError("a residual stack with independent kernels has no TorchScript form: use shared kernels (the default) or the model directory")
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.float64))
        self.register_buffer("X", t(part.X))
        self.register_buffer("alpha", torch.stack(part._alpha, 1).to(torch.float64))
        self.register_buffer("inv_ls", torch.exp(-t(part.log_ls[0])))
        self.register_buffer("y_std", t(part.y_std))
        self.register_buffer("y_mean", t(part.y_mean))
        self.sf2 = float(math.exp(part.log_sf2[0]))
        self.matern = part.kernel == "matern52"
        self.block = _MEAN_BLOCK

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (torch.is_grad_enabled() and x.requires_grad) and not torch.jit.is_scripting():  # no autograd, in Python: NumPy's fused blocks
            return self._mean_numpy_torch(x)
        a = x * self.inv_ls
        if not (torch.is_grad_enabled() and x.requires_grad):  # no autograd (a scripted module): the kernel in place, _MEAN_BLOCK rows at a time
            block = self.block
            if a.shape[0] <= block:
                return (self._kernel_in_place(a) @ self.alpha) * (self.sf2 * self.y_std) + self.y_mean
            out = torch.empty((a.shape[0], self.alpha.shape[1]), dtype=a.dtype)
            for i in range(0, a.shape[0], block):
                out[i : i + block] = self._kernel_in_place(a[i : i + block]) @ self.alpha
            return out * (self.sf2 * self.y_std) + self.y_mean
        b = self.X * self.inv_ls
        d2 = ((a * a).sum(-1)[:, None] + (b * b).sum(-1)[None, :] - 2.0 * a @ b.T).clamp_min(0.0)
        if self.matern:
            r = torch.sqrt(5.0 * d2 + 1e-300)
            k = self.sf2 * (1.0 + r + r * r / 3.0) * torch.exp(-r)
        else:
            k = self.sf2 * torch.exp(-0.5 * d2)
        return (k @ self.alpha) * self.y_std + self.y_mean

    def _kernel_in_place(self, a: torch.Tensor) -> torch.Tensor:
        """The kernel over ``sf2`` for scaled inputs ``a`` (N, F), each (N, n) pass written into
        one buffer: a batch is bound by these passes over memory, not by arithmetic."""
        b = self.X * self.inv_ls
        d2 = torch.addmm((b * b).sum(-1)[None, :], a, b.T, beta=1.0, alpha=-2.0)
        d2.add_((a * a).sum(-1)[:, None]).clamp_(min=0.0)
        if not self.matern:
            return d2.mul_(-0.5).exp_()
        r = d2.mul_(5.0).add_(1e-300).sqrt_()
        e = torch.neg(r).exp_()
        return r.mul(r).div_(3.0).add_(r).add_(1.0).mul_(e)

    @torch.jit.unused
    def _mean_numpy_torch(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`mean_numpy` of a tensor, on as many threads as torch's pool has (the block's)."""
        return torch.from_numpy(self.mean_numpy(x.detach().numpy(), threads=torch.get_num_threads()))

    def mean_numpy(self, x: np.ndarray, threads: int = 1) -> np.ndarray:
        """:meth:`forward` in NumPy float64 without autograd (:func:`~armcal.learning.gp.kernel_times_numpy`:
        blocks of :data:`~armcal.learning.gp.KERNEL_BLOCK` rows on ``threads`` threads; the buffers read once)."""
        c = self.__dict__.get("_arrays")
        kernel = "matern52" if self.matern else "rbf"
        if c is None:
            inv_ls = self.inv_ls.numpy()
            c = self._arrays = (inv_ls, kernel_gemm_factors(self.X.numpy() * inv_ls, kernel), np.ascontiguousarray(self.alpha.numpy()), self.sf2 * self.y_std.numpy(), self.y_mean.numpy())
        inv_ls, W, alpha, scale, y_mean = c
        return kernel_times_numpy(x * inv_ls, W, alpha, kernel, threads=threads) * scale + y_mean


class StackMeans(torch.nn.Module):
    """The stacked pose of the module docstring, TorchScript-able (the GP means as buffers): the
    forward pass of a model with a stack, in ``predict`` and in the exported file; the radii stay
    in the model directory (:meth:`ResidualStack.radius95`). Features ``[sin q, cos q]``.
    ``forward(q, P_t, R_t, P_n, R_n)``: the skeleton's and the networks' poses (float64, mm)
    to the stacked ``(P, R)``, differentiable in q."""

    def __init__(self, stack: ResidualStack):
        super().__init__()
        if stack.skeleton_gp_.features != "sincos" or (stack.model_gp_ is not None and stack.model_gp_.features != "sincos"):
            raise ArmcalError("a residual stack on the 'encoded' features has no TorchScript form: use the model directory")
        self.w_pos = float(stack.weight_["position"])
        self.w_rot = float(stack.weight_.get("orientation", 0.0))
        self.apply_pos = bool(stack.applied_["position"])
        self.apply_rot = bool(stack.applied_.get("orientation", False))
        self.has_model = stack.model_gp_ is not None
        self.orientation = bool(stack.orientation_)
        self.b_pos = _MeanGP(stack.skeleton_gp_.position_)
        self.b_rot = _MeanGP(stack.skeleton_gp_.orientation_) if self.orientation else self.b_pos
        src = stack.model_gp_ if self.has_model else stack.skeleton_gp_
        self.a_pos = _MeanGP(src.position_)
        self.a_rot = _MeanGP(src.orientation_) if self.orientation else self.a_pos

    def forward(self, q: torch.Tensor, P_t: torch.Tensor, R_t: torch.Tensor, P_n: torch.Tensor, R_n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([torch.sin(q), torch.cos(q)], dim=-1)
        P = P_n
        if self.apply_pos:  # a member of weight 0 adds nothing: its GP is not evaluated
            P = P_t
            if self.w_pos != 1.0:
                P = P + (1.0 - self.w_pos) * self.b_pos(x)
            if self.has_model and self.w_pos != 0.0:
                P = P + self.w_pos * (P_n + self.a_pos(x) - P_t)
        if not (self.orientation and self.apply_rot):
            return P, R_n
        psi = torch.zeros_like(P_t)
        if self.w_rot != 1.0:
            psi = psi + (1.0 - self.w_rot) * self.b_rot(x)
        if self.has_model and self.w_rot != 0.0:
            psi = psi + self.w_rot * so3_log((so3_exp(self.a_rot(x)) @ R_n) @ R_t.transpose(-1, -2))
        return P, so3_exp(psi) @ R_t

    def forward_numpy(self, q: np.ndarray, P_t: np.ndarray, R_t: np.ndarray, P_n: np.ndarray, R_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`forward` in NumPy float64 for a few poses (no autograd): the same formulas."""
        x = np.concatenate([np.sin(q), np.cos(q)], axis=-1)
        P = P_n
        if self.apply_pos:
            P = P_t
            if self.w_pos != 1.0:
                P = P + (1.0 - self.w_pos) * self.b_pos.mean_numpy(x)
            if self.has_model and self.w_pos != 0.0:
                P = P + self.w_pos * (P_n + self.a_pos.mean_numpy(x) - P_t)
        if not (self.orientation and self.apply_rot):
            return P, R_n
        psi = np.zeros_like(P_t)
        if self.w_rot != 1.0:
            psi = psi + (1.0 - self.w_rot) * self.b_rot.mean_numpy(x)
        if self.has_model and self.w_rot != 0.0:
            psi = psi + self.w_rot * rotation_error_numpy(so3_exp_numpy(self.a_rot.mean_numpy(x)) @ R_n, R_t)
        return P, so3_exp_numpy(psi) @ R_t
