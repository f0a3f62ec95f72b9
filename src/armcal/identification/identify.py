"""Geometric identification: base and tool frames and DH parameters by Levenberg–Marquardt.

The residual is the paper's (eq. 3–6): for each pose ``δp = P_meas − P_cal`` (mm) and
``δψ = Log(R_meas · R_calᵀ)`` (rad, the left / base-frame orientation error), stacked as
``[δp, √ω·δψ]`` with ``ω`` in mm²/rad². The identification Jacobian ``∂e/∂Φ`` (eq. 5) is computed by
forward-mode autograd through the DH chain, so it is exact and expressed in the base (measurement)
frame, as the left-multiplied error requires. Each iteration solves eq. 7,
``(H + λ·diag(H))·ΔΦ = Jᵀ·E`` on column-scaled Jacobians.

Parameters
    * base frame per session: ``T_meas_base ← T_meas_base · [so3_exp(r), t]`` (t in mm along the
      base axes, r in rad), found first by a closed-form registration, so data in the tracker frame
      needs no hand-given guess;
    * tool frame per target: position ``p`` (mm, flange frame) and orientation ``R ← R·so3_exp(ρ)``;
    * per joint ``a, alpha, d, theta`` and, on links joining (nearly) parallel axes, Hayati's
      ``beta`` (rotation about y), which keeps the model continuous where plain DH is not.

Identifiability: the columns of the scaled Jacobian are taken in a fixed priority order (frames,
then joints base to flange); a column that adds less than ``identifiability_tol`` of a new direction
to those already chosen cannot be told apart from them by the data, so that parameter is held at its
current value and reported with the parameters it depends on (``d1`` with the base height, the last
link with the tool, ``d`` of a parallel link with its neighbour, the tool orientation in a
position-only campaign, …). The choice is re-checked at the solution. This is what keeps the
parallel-axis offsets physically sane (never the ±20,000 mm of the paper's Table 2).
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.errors import ArmcalError
from armcal.model.geometric import GeometricModel
from armcal.model.joint_errors import JOINT_ERROR_KINDS, JointErrorModel
from armcal.geometry.kinematics import forward_kinematics
from armcal.data.checks import check_enough_poses
from armcal.data.measurements import Measurements
from armcal.geometry.rotations import make_pose, rigid_registration, so3_exp, so3_log, special_procrustes
from armcal.model.robot import Robot

__all__ = [
    "IdentificationOptions",
    "IdentificationResult",
    "ParameterInfo",
    "Status",
    "identify",
    "initial_frames",
    "pose_residuals",
]

_KIN_NAMES = ("a", "alpha", "d", "theta", "beta")
_KIN_UNITS = ("mm", "deg", "mm", "deg", "deg")
_FRAME_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
_FRAME_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")
DEFAULT_ORIENTATION_WEIGHT = (0.02 / math.radians(0.01)) ** 2  # mm²/rad²: tracker σ_p / σ_r, squared


class Status(str, enum.Enum):
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"
    STALLED = "stalled"  # no step reduced the cost; the estimate is the best found


@dataclass
class IdentificationOptions:
    """Settings of :func:`identify`; unknown keys are rejected by :meth:`from_dict`.

    Attributes:
        orientation_weight: ω in mm²/rad², or ``"auto"`` (variance-component estimate from the
            residuals, bounded to [1e2, 1e8]).
        parallel_tol_deg: links whose twist is within this of 0°/180° get Hayati's beta.
        identifiability_tol: minimum new-direction share of a scaled Jacobian column.
        max_iterations, ftol, xtol: LM stopping rules (relative cost change, scaled step).
        outliers: ``"reject"`` poses whose residual is beyond ``outlier_sigma`` robust sigmas
            (reported, refitted without them), or ``"keep"``.
        outlier_sigma: the threshold in robust (MAD) standard deviations.
        joint_errors: also identify non-geometric joint errors with ``lm`` — ``"none"``,
            ``"harmonics"`` (gear errors), ``"gravity"`` (compliance) or ``"all"``; see
            :mod:`armcal.joint_errors`.
    """

    orientation_weight: float | str = "auto"
    parallel_tol_deg: float = 5.0
    identifiability_tol: float = 1e-3
    max_iterations: int = 100
    ftol: float = 1e-12
    xtol: float = 1e-12
    outliers: str = "reject"
    outlier_sigma: float = 8.0
    joint_errors: str = "none"

    @classmethod
    def from_dict(cls, d: dict | None) -> "IdentificationOptions":
        d = dict(d or {})
        valid = {f.name for f in fields(cls)}
        bad = sorted(set(d) - valid)
        if bad:
            raise ArmcalError(f"unknown identification option(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}")
        opts = cls(**d)
        if opts.joint_errors not in JOINT_ERROR_KINDS:
            raise ArmcalError(f"joint_errors must be one of {', '.join(JOINT_ERROR_KINDS)}, found {opts.joint_errors!r}")
        if opts.outliers not in ("reject", "keep"):
            raise ArmcalError(f"outliers must be 'reject' or 'keep', found {opts.outliers!r}")
        if not (opts.orientation_weight == "auto" or (isinstance(opts.orientation_weight, (int, float)) and opts.orientation_weight > 0)):
            raise ArmcalError(f"orientation_weight must be 'auto' or a positive number (mm²/rad²), found {opts.orientation_weight!r}")
        return opts


@dataclass
class ParameterInfo:
    """One model parameter: value and standard deviation in ``unit``; status ``identified`` or ``fixed``."""

    name: str
    group: str  # "kinematics", "base", "tool"
    unit: str
    nominal: float
    value: float
    std: float | None
    status: str
    reason: str = ""


@dataclass
class IdentificationResult:
    model: GeometricModel
    method: str
    status: Status
    parameters: list[ParameterInfo]
    n_poses: int
    n_residuals: int
    n_identified: int
    rank: int
    n_candidates: int
    condition_number: float
    orientation_weight: float | None
    iterations: int
    cost_history: list[float]
    outliers: list[int] = field(default_factory=list)
    seconds: float = 0.0
    rms_position_mm: float = float("nan")
    rms_orientation_deg: float | None = None

    def to_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "model"}
        d["status"] = self.status.value
        return d

    def summary(self) -> str:
        """Human-readable identifiability and parameter report."""
        lines = [
            f"{self.method}: {self.status.value} after {self.iterations} iterations, {self.seconds:.2f} s; "
            f"{self.n_identified} parameters identified from {self.n_poses} poses "
            f"(rank {self.rank} of {self.n_candidates} candidates, condition number {self.condition_number:.3g})",
        ]
        if self.outliers:
            lines.append(f"outliers rejected: {len(self.outliers)} poses (rows {', '.join(str(i + 1) for i in self.outliers[:20])}{' …' if len(self.outliers) > 20 else ''})")
        fixed = [p for p in self.parameters if p.status == "fixed" and p.reason and not p.reason.startswith("not fitted")]
        if self.method in ("frames", "base"):
            lines.append("kinematics held at the robot file's values" + (" (and the tools)" if self.method == "base" else ""))
        if fixed:
            lines.append("not identifiable from these data (held fixed):")
            lines += [f"  {p.name}: {p.reason}" for p in fixed]
        return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Parameter layout


@dataclass
class _Param:
    name: str
    group: str
    key: str | int  # joint index (kinematics) or frame name
    col: int  # column in the DH table, or component 0..5 of the frame increment
    unit: str


def _layout(robot: Robot, sessions, targets, parallel: set[int], joints: JointErrorModel | None = None) -> list[_Param]:
    params = []
    for s in sessions:
        for k in range(6):
            params.append(_Param(f"base[{s}].{_FRAME_NAMES[k]}", "base", s, k, _FRAME_UNITS[k]))
    for t in targets:
        for k in range(6):
            params.append(_Param(f"tool[{t}].{_FRAME_NAMES[k]}", "tool", t, k, _FRAME_UNITS[k]))
    for i in range(robot.n_joints):
        for c, name in enumerate(_KIN_NAMES):
            if name == "beta" and i not in parallel:
                continue
            params.append(_Param(f"{name}{i + 1}", "kinematics", i, c, _KIN_UNITS[c]))
    if joints is not None:
        for k, name in enumerate(joints.feature_names()):
            params.append(_Param(f"δ{name}", "joint", k, int(joints.joint_index[k]), "rad/m" if "gravity" in name else "rad"))
    return params


def _right_jacobian_inverse(phi: torch.Tensor) -> torch.Tensor:
    """``J_r⁻¹(φ)`` with ``Log(R·Exp(δ)) ≈ φ + J_r⁻¹(φ)·δ`` for ``φ = Log(R)`` (..., 3)."""
    from armcal.geometry.rotations import skew

    theta = torch.linalg.vector_norm(phi, dim=-1)[..., None, None]
    K = skew(phi)
    small = theta < 1e-4
    th = torch.where(small, torch.ones_like(theta), theta)
    coef = torch.where(small, torch.full_like(theta, 1.0 / 12.0), 1.0 / th**2 - (1.0 + torch.cos(th)) / (2.0 * th * torch.sin(th)))
    eye = torch.eye(3, dtype=phi.dtype).expand_as(K)
    return eye + 0.5 * K + coef * (K @ K)


class _Problem:
    """Residuals and Jacobian of one campaign around a current model state."""

    def __init__(self, meas: Measurements, model: GeometricModel, params: list[_Param], omega: float | None):
        self.q = torch.as_tensor(meas.q)
        self.P = torch.as_tensor(meas.position)
        self.R = None if meas.rotation is None else torch.as_tensor(meas.rotation)
        self.params = params
        self.omega = omega
        self.sessions = list(model.bases)
        self.targets = list(model.tools)
        self.s_idx = torch.as_tensor(np.array([self.sessions.index(s) for s in model.resolve_sessions(meas.session, meas.n)], dtype=np.int64))
        self.t_idx = torch.as_tensor(np.array([self.targets.index(t) for t in model.resolve_targets(meas.target, meas.n)], dtype=np.int64))
        self.mask = torch.ones(meas.n, dtype=torch.bool)
        self.joint_params = [j for j, p in enumerate(params) if p.group == "joint"]
        if model.joints is not None:
            self.Phi = model.joints.features(self.q)
            self.jidx = torch.as_tensor(model.joints.joint_index)
        self.set_state(model)

    def set_state(self, model: GeometricModel):
        self.model = model
        self.dh0 = model.robot.dh_table()
        self.B0 = torch.as_tensor(np.stack([model.bases[s] for s in self.sessions]))
        self.T0 = torch.as_tensor(np.stack([model.tools[t] for t in self.targets]))
        self.w0 = None if model.joints is None else torch.as_tensor(model.joints.coefficients)

    def _split(self, delta: torch.Tensor):
        dh = self.dh0
        dB = [torch.zeros(6, dtype=torch.float64) for _ in self.sessions]
        dT = [torch.zeros(6, dtype=torch.float64) for _ in self.targets]
        kin_rows, kin_cols, kin_vals = [], [], []
        w = self.w0
        if self.joint_params:
            w = w + torch.stack([delta[j] for j in self.joint_params])
        for j, p in enumerate(self.params):
            if p.group == "joint":
                continue
            if p.group == "kinematics":
                kin_rows.append(p.key)
                kin_cols.append(p.col)
                kin_vals.append(delta[j])
            elif p.group == "base":
                dB[self.sessions.index(p.key)] = dB[self.sessions.index(p.key)] + delta[j] * torch.eye(6, dtype=torch.float64)[p.col]
            else:
                dT[self.targets.index(p.key)] = dT[self.targets.index(p.key)] + delta[j] * torch.eye(6, dtype=torch.float64)[p.col]
        if kin_vals:
            add = torch.zeros_like(dh).index_put((torch.tensor(kin_rows), torch.tensor(kin_cols)), torch.stack(kin_vals), accumulate=True)
            dh = dh + add
        dB = torch.stack(dB)
        dT = torch.stack(dT)
        B = self.B0 @ make_pose(so3_exp(dB[:, 3:]), dB[:, :3])
        T = make_pose(self.T0[:, :3, :3] @ so3_exp(dT[:, 3:]), self.T0[:, :3, 3] + dT[:, :3])
        return dh, B, T, w

    def _q_eff(self, w, idx) -> torch.Tensor:
        q = self.q[idx]
        if w is None:
            return q
        return q + torch.zeros_like(q).index_add(1, self.jidx, self.Phi[idx] * w)

    def predict(self, delta: torch.Tensor, rows=None) -> torch.Tensor:
        dh, B, T, w = self._split(delta)
        idx = self.mask if rows is None else rows
        s, t = self.s_idx[idx], self.t_idx[idx]
        return B[s] @ forward_kinematics(self._q_eff(w, idx), dh, self.model.robot.convention, tool=T[t])

    def residual(self, delta: torch.Tensor) -> torch.Tensor:
        Tp = self.predict(delta)
        dp = self.P[self.mask] - Tp[:, :3, 3]
        if self.R is None or self.omega is None:
            return dp.reshape(-1)
        dpsi = so3_log(self.R[self.mask] @ Tp[:, :3, :3].transpose(-1, -2))
        return torch.cat([dp, math.sqrt(self.omega) * dpsi], dim=-1).reshape(-1)

    def jacobian_autograd(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference twin of :meth:`jacobian`: forward-mode autograd through the whole chain."""
        zero = torch.zeros(len(self.params), dtype=torch.float64)
        r = self.residual(zero)
        J = torch.func.jacfwd(self.residual)(zero)
        return r, J

    def jacobian(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals and the analytic base-frame identification Jacobian ``∂r/∂Φ`` (eq. 5).

        Every parameter moves the chain by an elementary motion about or along an axis of an
        intermediate frame; in the measurement frame a rotation about unit axis ``w`` through
        point ``o`` moves the target by ``w × (p − o)`` and turns it by ``w``, a translation
        along ``u`` moves it by ``u``. The orientation rows carry the exact inverse right
        Jacobian of ``Log`` at the current error.
        """
        with torch.no_grad():
            dh = self.dh0
            idx = self.mask
            s, t = self.s_idx[idx], self.t_idx[idx]
            q = self._q_eff(self.w0, idx)
            B, Tl = self.B0[s], self.T0[t]
            Tbf, links = forward_kinematics(q, dh, self.model.robot.convention, return_links=True)
            F = B @ Tbf  # meas → flange
            Tp = F @ Tl
            p = Tp[:, :3, 3]
            n = len(q)
            L = B[:, None] @ links  # (n, J, 4, 4) link frames in the meas frame
            prev = torch.cat([B[:, None], L[:, :-1]], dim=1)
            P = len(self.params)
            dP = torch.zeros(n, P, 3, dtype=torch.float64)
            dW = torch.zeros(n, P, 3, dtype=torch.float64)

            def rot(j, w, o):
                dP[:, j] = torch.linalg.cross(w, p - o)
                dW[:, j] = w

            standard = self.model.robot.convention == "standard"
            joint_twist = {}

            def twist(i):
                """(rotation axis, point) of joint i in the meas frame."""
                if i not in joint_twist:
                    if standard:
                        joint_twist[i] = (prev[:, i, :3, 2], prev[:, i, :3, 3])
                    else:
                        z = L[:, i, :3, 2]
                        joint_twist[i] = (z, L[:, i, :3, 3] - dh[i, 2] * z)
                return joint_twist[i]

            for j, par in enumerate(self.params):
                if par.group == "joint":
                    w_, o_ = twist(par.col)
                    phi = self.Phi[idx, par.key][:, None]
                    dP[:, j] = torch.linalg.cross(w_, p - o_) * phi
                    dW[:, j] = w_ * phi
                    continue
                if par.group == "base":
                    k = par.col
                    if k < 3:
                        dP[:, j] = B[:, :3, k]
                    else:
                        rot(j, B[:, :3, k - 3], B[:, :3, 3])
                    if len(self.sessions) > 1:
                        own = (s == self.sessions.index(par.key)).to(torch.float64)[:, None]
                        dP[:, j] *= own
                        dW[:, j] *= own
                    continue
                if par.group == "tool":
                    k = par.col
                    if k < 3:
                        dP[:, j] = F[:, :3, k]
                    else:
                        dW[:, j] = Tp[:, :3, k - 3]
                    if len(self.targets) > 1:
                        own = (t == self.targets.index(par.key)).to(torch.float64)[:, None]
                        dP[:, j] *= own
                        dW[:, j] *= own
                    continue
                i, c = par.key, par.col
                Pv, Cu = prev[:, i], L[:, i]
                a_i, al_i, d_i, th_i = dh[i, 0], dh[i, 1], dh[i, 2], q[:, i] + dh[i, 3]
                if standard:
                    if c == 3:  # theta
                        rot(j, Pv[:, :3, 2], Pv[:, :3, 3])
                    elif c == 2:  # d
                        dP[:, j] = Pv[:, :3, 2]
                    elif c == 0:  # a: x after Rz(θ)
                        dP[:, j] = Pv[:, :3, 0] * torch.cos(th_i)[:, None] + Pv[:, :3, 1] * torch.sin(th_i)[:, None]
                    elif c == 1:  # alpha: about that x, through the link origin
                        x = Pv[:, :3, 0] * torch.cos(th_i)[:, None] + Pv[:, :3, 1] * torch.sin(th_i)[:, None]
                        rot(j, x, Cu[:, :3, 3])
                    else:  # beta: about y of the link frame, through its origin
                        rot(j, Cu[:, :3, 1], Cu[:, :3, 3])
                else:
                    if c == 1:  # alpha
                        rot(j, Pv[:, :3, 0], Pv[:, :3, 3])
                    elif c == 0:  # a
                        dP[:, j] = Pv[:, :3, 0]
                    elif c == 4:  # beta: about y after Rx(α), through o_prev + a·x_prev
                        y = Pv[:, :3, 1] * torch.cos(al_i) + Pv[:, :3, 2] * torch.sin(al_i)
                        rot(j, y, Pv[:, :3, 3] + a_i * Pv[:, :3, 0])
                    elif c == 3:  # theta: about z of the link frame, through its origin minus d·z
                        rot(j, Cu[:, :3, 2], Cu[:, :3, 3] - d_i * Cu[:, :3, 2])
                    else:  # d
                        dP[:, j] = Cu[:, :3, 2]
            r_p = self.P[idx] - p
            Jp = -dP
            if self.R is None or self.omega is None:
                return r_p.reshape(-1), Jp.permute(0, 2, 1).reshape(-1, P)
            phi = so3_log(self.R[idx] @ Tp[:, :3, :3].transpose(-1, -2))
            Jinv = _right_jacobian_inverse(phi)
            Jr = -math.sqrt(self.omega) * torch.einsum("nij,npj->npi", Jinv, dW)
            r = torch.cat([r_p, math.sqrt(self.omega) * phi], dim=-1)
            J = torch.cat([Jp, Jr], dim=-1).permute(0, 2, 1).reshape(-1, P)
            return r.reshape(-1), J

    def apply(self, delta: np.ndarray) -> GeometricModel:
        with torch.no_grad():
            dh, B, T, w = self._split(torch.as_tensor(delta))
        m = self.model.copy()
        m.robot = m.robot.with_dh_table(dh)
        if w is not None:
            m.joints.coefficients = w.numpy().copy()
        m.bases = {s: B[i].numpy().copy() for i, s in enumerate(self.sessions)}
        m.tools = {t: T[i].numpy().copy() for i, t in enumerate(self.targets)}
        return m

    def cost(self, model: GeometricModel | None = None) -> float:
        if model is not None:
            saved = self.model
            self.set_state(model)
        with torch.no_grad():
            r = self.residual(torch.zeros(len(self.params), dtype=torch.float64))
        if model is not None:
            self.set_state(saved)
        return 0.5 * float((r * r).sum())


# ----------------------------------------------------------------------------------------------
# Closed-form start


def initial_frames(model: GeometricModel, meas: Measurements, iterations: int = 12) -> GeometricModel:
    """Base frames by rigid registration and tools by linear least squares, alternated.

    Works from any tracker placement: the registration is global, so no guess is needed.
    """
    m = model.copy()
    q = torch.as_tensor(meas.q)
    F = forward_kinematics(q, m.robot.dh_table(), m.robot.convention).numpy()  # T_base_flange
    sessions = m.resolve_sessions(meas.session, meas.n)
    targets = m.resolve_targets(meas.target, meas.n)
    for _ in range(iterations):
        B = np.stack([m.bases[s] for s in sessions])
        Tl = np.stack([m.tools[t] for t in targets])
        pts = np.einsum("nij,nj->ni", F[:, :3, :3], Tl[:, :3, 3]) + F[:, :3, 3]
        for s in m.bases:
            rows = sessions == s
            if rows.sum() >= 3:
                m.bases[s] = rigid_registration(pts[rows], meas.position[rows])
        B = np.stack([m.bases[s] for s in sessions])
        for t in m.tools:
            rows = targets == t
            Rb, tb = B[rows, :3, :3], B[rows, :3, 3]
            A = np.einsum("nij,njk->nik", Rb, F[rows, :3, :3]).reshape(-1, 3)
            b = (meas.position[rows] - np.einsum("nij,nj->ni", Rb, F[rows, :3, 3]) - tb).reshape(-1)
            p = np.linalg.lstsq(A, b, rcond=None)[0]
            T = m.tools[t].copy()
            T[:3, 3] = p
            if meas.rotation is not None:
                Mt = np.einsum("nji,njk,nkl->il", F[rows, :3, :3], Rb, meas.rotation[rows])
                T[:3, :3] = special_procrustes(torch.as_tensor(Mt)).numpy()
            m.tools[t] = T
    return m


# ----------------------------------------------------------------------------------------------
# Identifiability


def _select(J: np.ndarray, candidates: list[int], names: list[str], tol: float) -> tuple[list[int], dict[int, str]]:
    """Greedy Gram–Schmidt over unit-scaled columns in priority order."""
    chosen: list[int] = []
    reasons: dict[int, str] = {}
    basis = np.zeros((J.shape[0], 0))
    norms = np.linalg.norm(J, axis=0)
    floor = 1e-9 * float(norms.max()) if norms.size else 0.0  # rounding noise is no effect
    for j in candidates:
        if norms[j] <= floor:
            reasons[j] = "no effect on the measured quantities"
            continue
        c = J[:, j] / norms[j]
        r = c - basis @ (basis.T @ c)
        r = r - basis @ (basis.T @ r)
        share = float(np.linalg.norm(r))
        if share < tol:
            if chosen:
                Jc = J[:, chosen] / norms[chosen]
                coef = np.linalg.solve(Jc.T @ Jc + 1e-12 * np.eye(len(chosen)), Jc.T @ c)
                top = np.argsort(-np.abs(coef))[:2]
                reasons[j] = "cannot be told apart from " + " and ".join(names[chosen[k]] for k in top if abs(coef[k]) > 1e-3)
            else:
                reasons[j] = "no effect on the measured quantities"
            continue
        chosen.append(j)
        basis = np.concatenate([basis, (r / share)[:, None]], axis=1)
    return chosen, reasons


# ----------------------------------------------------------------------------------------------
# Levenberg–Marquardt


def _lm(problem: _Problem, free: list[int], opts: IdentificationOptions, history: list[float]) -> tuple[Status, int]:
    lam = 1e-3
    status = Status.MAX_ITERATIONS
    it = 0
    for it in range(1, opts.max_iterations + 1):
        r, J = problem.jacobian()
        r, J = r.numpy(), J.numpy()[:, free]
        cost = 0.5 * float(r @ r)
        if not history:
            history.append(cost)
        norms = np.linalg.norm(J, axis=0)
        norms[norms == 0] = 1.0
        Js = J / norms
        H = Js.T @ Js
        g = Js.T @ r
        dH = np.diag(H).copy()
        accepted = False
        while lam < 1e12:
            A = H + lam * np.diag(dH)
            try:
                step_s = -np.linalg.solve(A, g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            step = np.zeros(len(problem.params))
            step[free] = step_s / norms
            trial = problem.apply(step)
            new_cost = problem.cost(trial)
            if np.isfinite(new_cost) and new_cost < cost:
                problem.set_state(trial)
                history.append(new_cost)
                lam = max(lam / 10.0, 1e-10)
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            status = Status.CONVERGED if cost <= 1e-18 else Status.STALLED
            break
        small_step = float(np.max(np.abs(step_s))) <= opts.xtol * (1.0 + float(np.max(np.abs(norms))))
        if (cost - new_cost) <= opts.ftol * max(cost, 1e-300) or small_step:
            status = Status.CONVERGED
            break
    return status, it


def _frames_and_kin(params: list[_Param], method: str) -> list[int]:
    if method == "frames":
        return [j for j, p in enumerate(params) if p.group in ("base", "tool")]
    if method == "base":
        return [j for j, p in enumerate(params) if p.group == "base"]
    return list(range(len(params)))


def _auto_omega(problem: _Problem) -> float | None:
    if problem.R is None:
        return None
    saved = problem.omega
    problem.omega = 1.0
    with torch.no_grad():
        r = problem.residual(torch.zeros(len(problem.params), dtype=torch.float64)).reshape(-1, 6)
    problem.omega = saved
    sp = float((r[:, :3] ** 2).mean())
    sr = float((r[:, 3:] ** 2).mean())
    if sr <= 0 or sp <= 0:
        return DEFAULT_ORIENTATION_WEIGHT
    return float(np.clip(sp / sr, 1e2, 1e8))


def pose_residuals(model: GeometricModel, meas: Measurements) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) ``δp`` (mm) and (N, 3) ``δψ`` (rad, or None) of a campaign under ``model``."""
    P, R = model.pose(meas.q, meas.session, meas.target)
    dp = meas.position - P
    if meas.rotation is None:
        return dp, None
    return dp, so3_log(torch.as_tensor(meas.rotation) @ torch.as_tensor(R).transpose(-1, -2)).numpy()


def _candidate_count(meas: Measurements, n_params: int, method: str) -> None:
    check_enough_poses(meas, n_params, f"the '{method}' identification")


def identify(
    meas: Measurements,
    start: Robot | GeometricModel,
    method: str = "lm",
    options: IdentificationOptions | dict | None = None,
) -> IdentificationResult:
    """Identify a geometric model from a campaign.

    Args:
        meas: the campaign (tracker frame; sessions and targets as labelled).
        start: the nominal robot, or a model to start from (e.g. for ``method="base"``).
        method: ``"nominal"`` (nothing fitted: the robot file as it stands), ``"frames"`` (base and
            tool only), ``"lm"`` (frames and kinematics) or ``"base"`` (base frames only, the
            rest of ``start`` kept: a new tracker placement).
        options: :class:`IdentificationOptions` or a dict of them.
    Returns:
        :class:`IdentificationResult` with the model, parameter table (value, std), identifiability
        report and convergence history.
    """
    # LM works on many small tensors: one thread is faster than two and immune to a busy CPU.
    with limit_threads(1, blas=True):
        return _identify(meas, start, method, options)


def _identify(meas, start, method, options) -> IdentificationResult:
    opts = options if isinstance(options, IdentificationOptions) else IdentificationOptions.from_dict(options)
    if method not in ("nominal", "frames", "lm", "base"):
        raise ArmcalError(f"unknown identification method {method!r}: expected nominal, frames, lm or base")
    t0 = time.perf_counter()
    if isinstance(start, GeometricModel):
        model = start.copy()
        if method == "base":
            model.bases = {s: next(iter(start.bases.values())).copy() for s in meas.sessions}
    else:
        model = GeometricModel.nominal(start, meas.sessions, meas.targets)
    robot = model.robot
    nominal_dh = robot.dh_table().numpy()
    parallel = set(robot.parallel_links(opts.parallel_tol_deg))
    if method == "lm" and opts.joint_errors != "none" and model.joints is None:
        model.joints = JointErrorModel.for_kind(opts.joint_errors, robot)
    joints = model.joints if method == "lm" else None

    if method == "nominal":
        params = _layout(robot, list(model.bases), list(model.tools), parallel)
        problem = _Problem(meas, model, params, None)
        return _result(problem, model, method, Status.CONVERGED, [], {}, opts, nominal_dh, 0, [problem.cost()], [], time.perf_counter() - t0, None)

    if method != "base":
        model = initial_frames(model, meas)
    else:
        model = _initial_bases(model, meas)
    params = _layout(robot, list(model.bases), list(model.tools), parallel, joints)
    omega = None if meas.rotation is None else (DEFAULT_ORIENTATION_WEIGHT if opts.orientation_weight == "auto" else float(opts.orientation_weight))
    problem = _Problem(meas, model, params, omega)
    names = [p.name for p in params]
    history: list[float] = []

    frames_only = _frames_and_kin(params, "base" if method == "base" else "frames")
    _, J = problem.jacobian()
    free, reasons = _select(J.numpy(), frames_only, names, opts.identifiability_tol)
    _candidate_count(meas, len(free), method)
    status, iters = _lm(problem, free, opts, history)
    if opts.orientation_weight == "auto" and problem.R is not None:
        problem.omega = _auto_omega(problem)
        history.append(problem.cost())
        status, more = _lm(problem, free, opts, history)
        iters += more

    candidates = _frames_and_kin(params, method)
    outliers: list[int] = []
    if method == "lm":
        for _round in range(3):
            _, J = problem.jacobian()
            new_free, reasons = _select(J.numpy(), candidates, names, opts.identifiability_tol)
            if _round > 0 and new_free == free:
                break
            free = new_free
            _candidate_count(meas, len(free), method)
            status, more = _lm(problem, free, opts, history)
            iters += more
            if opts.orientation_weight == "auto" and problem.R is not None:
                w = _auto_omega(problem)
                if not (0.5 < w / problem.omega < 2.0):
                    problem.omega = w
                    history.append(problem.cost())
                    status, more = _lm(problem, free, opts, history)
                    iters += more
    if opts.outliers == "reject":
        for _round in range(2):
            new_out = _find_outliers(problem, opts)
            if not new_out:
                break
            outliers += new_out
            problem.mask[torch.as_tensor(new_out)] = False
            _candidate_count(meas.subset(problem.mask.numpy()), len(free), method)
            status, more = _lm(problem, free, opts, history)
            iters += more
    _, J = problem.jacobian()
    return _result(problem, problem.model, method, status, free, reasons, opts, nominal_dh, iters, history, sorted(outliers), time.perf_counter() - t0, J.numpy())


def _initial_bases(model: GeometricModel, meas: Measurements) -> GeometricModel:
    m = model.copy()
    F = m.base_target(meas.q, meas.target).numpy()
    sessions = m.resolve_sessions(meas.session, meas.n)
    for s in m.bases:
        rows = sessions == s
        if rows.sum() >= 3:
            m.bases[s] = rigid_registration(F[rows, :3, 3], meas.position[rows])
    return m


def _find_outliers(problem: _Problem, opts: IdentificationOptions) -> list[int]:
    with torch.no_grad():
        r = problem.residual(torch.zeros(len(problem.params), dtype=torch.float64))
    k = 6 if (problem.R is not None and problem.omega is not None) else 3
    e = torch.linalg.vector_norm(r.reshape(-1, k), dim=-1).numpy()
    med = np.median(e)
    mad = 1.4826 * np.median(np.abs(e - med))
    if mad <= 0:
        return []
    bad = np.flatnonzero(e > med + opts.outlier_sigma * mad)
    rows = np.flatnonzero(problem.mask.numpy())
    return [int(i) for i in rows[bad]]


def _result(problem, model, method, status, free, reasons, opts, nominal_dh, iters, history, outliers, seconds, J) -> IdentificationResult:
    params = problem.params
    free_set = set(free)
    with torch.no_grad():
        r = problem.residual(torch.zeros(len(params), dtype=torch.float64)).numpy()
    m_rows = len(r)
    stds = {}
    cond = float("nan")
    rank = 0
    if J is not None and free:
        Jf = J[:, free]
        norms = np.linalg.norm(J, axis=0)
        norms[norms == 0] = 1.0
        s_all = np.linalg.svd(J / norms, compute_uv=False)
        rank = int((s_all > 1e-8 * s_all[0]).sum()) if s_all.size else 0
        nf = np.linalg.norm(Jf, axis=0)
        nf[nf == 0] = 1.0
        s_free = np.linalg.svd(Jf / nf, compute_uv=False)
        cond = float(s_free[0] / s_free[-1]) if s_free[-1] > 0 else float("inf")
        dof = max(m_rows - len(free), 1)
        sigma2 = float(r @ r) / dof
        try:
            cov = np.linalg.pinv(Jf.T @ Jf) * sigma2
            for k, j in enumerate(free):
                stds[j] = math.sqrt(max(cov[k, k], 0.0))
        except np.linalg.LinAlgError:
            pass
    infos = []
    dh = model.robot.dh_table().numpy()
    for j, p in enumerate(params):
        deg = p.unit == "deg"
        scale = 180.0 / math.pi if deg else 1.0
        if p.group == "kinematics":
            nominal, value = nominal_dh[p.key, p.col] * scale, dh[p.key, p.col] * scale
        elif p.group == "joint":
            nominal, value = 0.0, float(model.joints.coefficients[p.key])
        else:
            nominal, value = _frame_component(problem, model, p)
        std = stds.get(j)
        infos.append(
            ParameterInfo(
                name=p.name,
                group=p.group,
                unit=p.unit,
                nominal=float(nominal),
                value=float(value),
                std=None if std is None else float(std * scale),
                status="identified" if j in free_set else "fixed",
                reason="" if j in free_set else reasons.get(j, "" if method in ("lm",) else f"not fitted by '{method}'"),
            )
        )
    dp = r.reshape(-1, 6 if (problem.R is not None and problem.omega is not None) else 3)
    rms_p = float(np.sqrt((dp[:, :3] ** 2).sum(-1).mean()))
    rms_r = None
    if dp.shape[1] == 6:
        rms_r = float(np.degrees(np.sqrt((dp[:, 3:] ** 2).sum(-1).mean()) / math.sqrt(problem.omega)))
    return IdentificationResult(
        model=model,
        method=method,
        status=status,
        parameters=infos,
        n_poses=int(problem.mask.sum()),
        n_residuals=int(m_rows),
        n_identified=len(free),
        rank=rank,
        n_candidates=len(params),
        condition_number=cond,
        orientation_weight=problem.omega,
        iterations=iters,
        cost_history=[float(c) for c in history],
        outliers=outliers,
        seconds=seconds,
        rms_position_mm=rms_p,
        rms_orientation_deg=rms_r,
    )


def _frame_component(problem: _Problem, model: GeometricModel, p: _Param) -> tuple[float, float]:
    """Frame parameters are reported as xyz (mm) and fixed-axis rpy (deg) of the identified frame."""
    from armcal.model.robot import Frame

    T = model.bases[p.key] if p.group == "base" else model.tools[p.key]
    fr = Frame.from_matrix(T)
    value = (fr.xyz + fr.rpy)[p.col]
    return float("nan"), float(value)
