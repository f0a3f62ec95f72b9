"""The identification problem of one campaign: parameter layout, residuals and their Jacobian.

The residual is the paper's (eq. 3–6): for each pose ``δp = P_meas − P_cal`` (mm) and
``δψ = Log(R_meas · R_calᵀ)`` (rad, the left / base-frame orientation error,
:func:`~armcal.geometry.rotations.rotation_error`), stacked as ``[δp, √ω·δψ]`` with ``ω`` in
mm²/rad².

The identification Jacobian ``∂r/∂Φ`` (eq. 5) is analytic, in the base-frame joint-twist form:
every parameter moves the chain by an elementary motion about or along an axis of an
intermediate frame, so in the measurement frame a rotation about the unit axis ``w`` through the
point ``o`` moves the target by ``w × (p − o)`` and turns it by ``w``, and a translation along
``u`` moves it by ``u``. One small function per parameter group gives that motion (base frames,
tool frames, DH parameters, joint errors); the orientation rows carry the exact inverse right
Jacobian of ``Log`` at the current error. :meth:`Problem.jacobian_autograd` is its reference
twin (forward-mode autograd through the whole chain), and the tests hold the two together.

Parameters (all increments about the current state, so the state is the zero vector):
    * base frame per session: ``T_meas_base ← T_meas_base · [so3_exp(r), t]`` (t in mm along the
      base axes, r in rad);
    * tool frame per target: position ``p`` (mm, flange frame) and orientation ``R ← R·so3_exp(ρ)``;
    * per joint ``a, alpha, d, theta`` and, on links joining (nearly) parallel axes, Hayati's
      ``beta`` (rad, rotation about y);
    * optionally the coefficients of a :class:`~armcal.model.joint_errors.JointErrorModel`
      (rad, or rad/m for gravity features; mm for the stroke terms of a prismatic joint).

A prismatic joint's variable slides ``d`` (mm), so its ``d`` is a pure offset of the joint
variable and its ``theta`` a fixed turn: both move the chain along / about that joint's axis, as
the same columns of a revolute joint do, and the identifiability rule below (in
:mod:`.identify`) holds whichever of them the frames already explain (a first, prismatic joint's
``d`` and ``theta`` and its ``a``: the base frame's translation and turn). Its joint-error terms
slide along its axis instead of turning about it.

A robot in the URDF parameterisation (``convention = "urdf"``) has, per joint, its origin's
``x, y, z`` (mm, along the parent link's axes), ``roll, pitch, yaw`` (rad, the fixed-axis angles
of ``Rz(yaw)·Ry(pitch)·Rx(roll)``) and its ``offset`` (rad, about the joint axis) in place of the
DH rows (:data:`~armcal.geometry.urdf_kinematics.URDF_COLUMNS` 0–6): seven candidates a joint,
which the identifiability rule reduces (an origin's turn about its own joint axis is the offset,
a shift along it the next origin's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from armcal.data.measurements import Measurements
from armcal.data.uncertainty import point_sigma_mm, relative_weights
from armcal.geometry.kinematics import DH_COLUMNS, dh_transform, forward_kinematics, joint_axis_frames, link_constants
from armcal.geometry.rotations import make_pose, rotation_error, skew, so3_exp
from armcal.geometry.urdf_kinematics import URDF_COLUMNS, URDF_PARAMETERS
from armcal.model.geometric import GeometricModel
from armcal.model.joint_errors import JointErrorModel
from armcal.model.robot import Robot

__all__ = ["Param", "Problem", "layout"]

_KIN_UNITS = ("mm", "deg", "mm", "deg", "deg")  # reported units of DH_COLUMNS (a, alpha, d, theta, beta)
_URDF_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg", "deg")  # reported units of URDF_COLUMNS 0..6 (x, y, z, roll, pitch, yaw, offset)
_FRAME_NAMES = ("tx", "ty", "tz", "rx", "ry", "rz")
_FRAME_UNITS = ("mm", "mm", "mm", "deg", "deg", "deg")


# ----------------------------------------------------------------------------------------------
# Parameter layout


@dataclass
class Param:
    """One entry of the parameter vector."""

    name: str
    group: str  # "base", "tool", "kinematics" or "joint"
    key: str | int  # session / target name (frames), joint index (kinematics), coefficient index (joint)
    col: int  # component 0..5 of a frame increment, column of the DH table, or the joint of a coefficient
    unit: str  # the unit it is reported in


def layout(robot: Robot, sessions, targets, parallel: set[int], joints: JointErrorModel | None = None) -> list[Param]:
    """The parameter vector in priority order: base frames, tool frames, DH rows base to flange
    (``beta`` only on the ``parallel`` links), then the joint-error coefficients."""
    params = []
    for s in sessions:
        for k in range(6):
            params.append(Param(f"base[{s}].{_FRAME_NAMES[k]}", "base", s, k, _FRAME_UNITS[k]))
    for t in targets:
        for k in range(6):
            params.append(Param(f"tool[{t}].{_FRAME_NAMES[k]}", "tool", t, k, _FRAME_UNITS[k]))
    for i in range(robot.n_joints if robot.convention == "urdf" else 0):
        for c in (URDF_PARAMETERS - 1, *range(URDF_PARAMETERS - 1)):  # the joint's zero offset first (the encoder's), then its origin
            params.append(Param(f"{URDF_COLUMNS[c]}{i + 1}", "kinematics", i, c, _URDF_UNITS[c]))
    for i in range(robot.n_joints if robot.convention != "urdf" else 0):
        for c, name in enumerate(DH_COLUMNS):
            if name == "beta" and i not in parallel:
                continue
            params.append(Param(f"{name}{i + 1}", "kinematics", i, c, _KIN_UNITS[c]))
    if joints is not None:
        for k, name in enumerate(joints.feature_names()):
            j = int(joints.joint_index[k])
            unit = "mm" if robot.joints[j].prismatic else "rad/m" if "gravity" in name else "rad"  # a linear axis' δq is a length
            params.append(Param(f"δ{name}", "joint", k, j, unit))
    return params


# ----------------------------------------------------------------------------------------------
# Elementary motions of the chain, one function per parameter group


@dataclass
class _Chain:
    """The chain at the current state for the rows in use, every frame in the measurement frame (mm)."""

    s: torch.Tensor  # (n,) session index of each row
    t: torch.Tensor  # (n,) target index of each row
    base: torch.Tensor  # (n, 4, 4) T_meas_base
    flange: torch.Tensor  # (n, 4, 4) T_meas_flange
    target: torch.Tensor  # (n, 4, 4) T_meas_target
    axes: torch.Tensor  # (n, J, 4, 4) joint axis frames: z is joint i's axis, the origin a point on it
    x_segments: torch.Tensor  # (n, J, 4, 4) where link i's constant part Tx(a)·Rx(α)·Ry(β) begins; URDF: the parent link frames
    origins: torch.Tensor | None = None  # URDF: (n, J, 4, 4) each joint's origin frame (parent · O_i), before its motion

    @property
    def p(self) -> torch.Tensor:
        return self.target[:, :3, 3]


def _x_segment_frames(prev: torch.Tensor, axes: torch.Tensor, theta: torch.Tensor, d: torch.Tensor, convention: str) -> torch.Tensor:
    """The frame each link's ``Tx(a)·Rx(α)·Ry(β)`` starts from (``Tx`` and ``Rx`` commute, so the
    two conventions share it): after ``Rz(θ)·Tz(d)`` on the joint axis in standard DH, the
    previous link frame itself in modified DH, where the x-part comes first."""
    if convention == "standard":
        return axes @ dh_transform(theta, d, 0.0, 0.0, convention="standard")
    return prev


def _about(w: torch.Tensor, o: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(dp, dw) of a unit rotation about axis ``w`` through point ``o``, at target point ``p``."""
    return torch.linalg.cross(w, p - o), w


def _along(u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(dp, dw) of a unit translation along ``u``."""
    return u, torch.zeros_like(u)


def _own(rows: torch.Tensor, index: int, many: bool) -> torch.Tensor | float:
    """1 on the rows of one session / target, 0 elsewhere (1 everywhere when there is just one)."""
    return (rows == index).to(torch.float64)[:, None] if many else 1.0


def _base_motion(prob: "Problem", ch: _Chain, par: Param):
    """Base increment ``[so3_exp(r), t]``: along / about the base axes, through the base origin."""
    k = par.col
    dp, dw = _along(ch.base[:, :3, k]) if k < 3 else _about(ch.base[:, :3, k - 3], ch.base[:, :3, 3], ch.p)
    own = _own(ch.s, prob.sessions.index(par.key), len(prob.sessions) > 1)
    return dp * own, dw * own


def _tool_motion(prob: "Problem", ch: _Chain, par: Param):
    """Tool increment: position along the flange axes, orientation about the target's own axes."""
    k = par.col
    dp, dw = _along(ch.flange[:, :3, k]) if k < 3 else _about(ch.target[:, :3, k - 3], ch.p, ch.p)
    own = _own(ch.t, prob.targets.index(par.key), len(prob.targets) > 1)
    return dp * own, dw * own


def _dh_motion(prob: "Problem", ch: _Chain, par: Param):
    """DH parameter ``(a, alpha, d, theta, beta)[col]`` of joint ``key``: ``theta`` and ``d`` act on
    the joint axis, ``a``, ``alpha`` and ``beta`` on the link's x-segment (either convention)."""
    i, name = par.key, DH_COLUMNS[par.col]
    A, S = ch.axes[:, i], ch.x_segments[:, i]
    if name == "theta":
        return _about(A[:, :3, 2], A[:, :3, 3], ch.p)
    if name == "d":
        return _along(A[:, :3, 2])
    if name == "a":
        return _along(S[:, :3, 0])
    if name == "alpha":
        return _about(S[:, :3, 0], S[:, :3, 3], ch.p)
    a, alpha = prob.dh0[i, 0], prob.dh0[i, 1]  # beta: about y after Rx(α), a along x
    y = S[:, :3, 1] * torch.cos(alpha) + S[:, :3, 2] * torch.sin(alpha)
    return _about(y, S[:, :3, 3] + a * S[:, :3, 0], ch.p)


def _origin_motion(prob: "Problem", ch: _Chain, par: Param):
    """URDF origin parameter ``URDF_COLUMNS[col]`` of joint ``key``: ``x, y, z`` along the parent
    link's axes; ``yaw`` about the parent's z, ``pitch`` about the y axis after the yaw, ``roll``
    about the x axis after both (``R = Rz(yaw)·Ry(pitch)·Rx(roll)``), each through the origin's
    point; ``offset`` about the joint axis."""
    i, c = par.key, par.col
    parent, O = ch.x_segments[:, i], ch.origins[:, i]
    if c < 3:
        return _along(parent[:, :3, c])
    if c == 6:
        A = ch.axes[:, i]
        return _about(A[:, :3, 2], A[:, :3, 3], ch.p)
    o = O[:, :3, 3]
    if c == 5:
        return _about(parent[:, :3, 2], o, ch.p)
    if c == 3:
        return _about(O[:, :3, 0], o, ch.p)
    yaw = prob.dh0[i, 5]
    return _about(parent[:, :3, 1] * torch.cos(yaw) - parent[:, :3, 0] * torch.sin(yaw), o, ch.p)


def _joint_error_motion(prob: "Problem", ch: _Chain, par: Param):
    """Joint-error coefficient ``key``: its feature times a turn of joint ``col`` about its axis
    (a slide along it, for a prismatic joint)."""
    A = ch.axes[:, par.col]
    phi = prob.Phi[prob.mask, par.key][:, None]
    linear = prob.prismatic is not None and prob.prismatic[par.col]
    dp, dw = _along(A[:, :3, 2]) if linear else _about(A[:, :3, 2], A[:, :3, 3], ch.p)
    return dp * phi, dw * phi


_MOTIONS = {"base": _base_motion, "tool": _tool_motion, "kinematics": _dh_motion, "joint": _joint_error_motion}


def _right_jacobian_inverse(phi: torch.Tensor) -> torch.Tensor:
    """``J_r⁻¹(φ)`` with ``Log(R·Exp(δ)) ≈ φ + J_r⁻¹(φ)·δ`` for ``φ = Log(R)`` (..., 3)."""
    theta = torch.linalg.vector_norm(phi, dim=-1)[..., None, None]
    K = skew(phi)
    small = theta < 1e-4
    th = torch.where(small, torch.ones_like(theta), theta)
    coef = torch.where(small, torch.full_like(theta, 1.0 / 12.0), 1.0 / th**2 - (1.0 + torch.cos(th)) / (2.0 * th * torch.sin(th)))
    eye = torch.eye(3, dtype=phi.dtype).expand_as(K)
    return eye + 0.5 * K + coef * (K @ K)


# ----------------------------------------------------------------------------------------------
# The problem


class Problem:
    """Residuals and Jacobian of one campaign around a current model state.

    ``mask`` selects the rows in use (outliers are masked out); ``omega`` is the orientation
    weight ω (mm²/rad²), None for a position-only fit. Where the campaign carries a per-point
    uncertainty (:mod:`armcal.data.uncertainty`), each row's position residual is multiplied by
    its weight ``w_i = σ_ref / σ_i`` (mean square 1): weighted least squares, the rows a tracker
    measured worse counting less; the orientation rows keep ``√ω`` alone. ``weights`` is None
    otherwise, and nothing changes.
    """

    def __init__(self, meas: Measurements, model: GeometricModel, params: list[Param], omega: float | None):
        self.q = torch.as_tensor(meas.q)
        sigma = point_sigma_mm(meas)
        self.weights = None if sigma is None else torch.as_tensor(relative_weights(sigma))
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
        self.prismatic = model.robot.prismatic  # None: every joint revolute (the arithmetic as it always was)
        if self.prismatic is not None and model.robot.convention == "urdf":
            model.robot.require_revolute("identification in the URDF parameterisation (give the arm with a prismatic joint as a DH robot file)")
        if model.joints is not None:
            self.Phi = model.joints.features(self.q)
            self.jidx = torch.as_tensor(model.joints.joint_index)
        self.set_state(model)

    @property
    def with_orientation(self) -> bool:
        """Whether the residual has orientation rows (6 per pose, else 3)."""
        return self.R is not None and self.omega is not None

    def set_state(self, model: GeometricModel):
        self.model = model
        self.dh0 = model.robot.dh_table()
        self.B0 = torch.as_tensor(np.stack([model.bases[s] for s in self.sessions]))
        self.T0 = torch.as_tensor(np.stack([model.tools[t] for t in self.targets]))
        self.w0 = None if model.joints is None else torch.as_tensor(model.joints.coefficients)

    def zero(self) -> torch.Tensor:
        """The parameter increment of the current state."""
        return torch.zeros(len(self.params), dtype=torch.float64)

    def _split(self, delta: torch.Tensor):
        """(DH table, base frames, tool frames, joint-error coefficients) at increment ``delta``."""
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
        """(n, 4, 4) ``T_meas_target`` of the rows in use (or ``rows``) at increment ``delta``."""
        dh, B, T, w = self._split(delta)
        idx = self.mask if rows is None else rows
        s, t = self.s_idx[idx], self.t_idx[idx]
        return B[s] @ forward_kinematics(self._q_eff(w, idx), dh, self.model.robot.convention, tool=T[t], prismatic=self.prismatic)

    def residual(self, delta: torch.Tensor) -> torch.Tensor:
        """Stacked ``[δp (mm), √ω·δψ (rad)]`` per pose at increment ``delta`` (differentiable)."""
        Tp = self.predict(delta)
        dp = self.P[self.mask] - Tp[:, :3, 3]
        if self.weights is not None:
            dp = dp * self.weights[self.mask, None]
        if not self.with_orientation:
            return dp.reshape(-1)
        dpsi = rotation_error(self.R[self.mask], Tp[:, :3, :3])
        return torch.cat([dp, math.sqrt(self.omega) * dpsi], dim=-1).reshape(-1)

    def jacobian_autograd(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference twin of :meth:`jacobian`: forward-mode autograd through the whole chain."""
        zero = self.zero()
        return self.residual(zero), torch.func.jacfwd(self.residual)(zero)

    def _chain(self) -> _Chain:
        idx = self.mask
        s, t = self.s_idx[idx], self.t_idx[idx]
        q = self._q_eff(self.w0, idx)
        B, Tl = self.B0[s], self.T0[t]
        convention = self.model.robot.convention
        Tbf, links = forward_kinematics(q, self.dh0, convention, return_links=True, prismatic=self.prismatic)
        F = B @ Tbf
        eye = torch.eye(4, dtype=links.dtype).expand(len(q), 1, 4, 4)
        prev = B[:, None] @ torch.cat([eye, links[:, :-1]], dim=1)  # link frames i−1
        if convention == "urdf":
            axes = B[:, None] @ joint_axis_frames(links, convention, self.dh0)
            origins = prev @ link_constants(self.dh0, convention)
            return _Chain(s=s, t=t, base=B, flange=F, target=F @ Tl, axes=axes, x_segments=prev, origins=origins)
        axes = B[:, None] @ joint_axis_frames(links, convention)
        if self.prismatic is None:
            theta, d = q + self.dh0[:, 3], self.dh0[:, 2]
        else:  # a prismatic joint's variable slides d; its theta is fixed
            lin = torch.as_tensor(self.prismatic)
            theta = torch.where(lin, self.dh0[:, 3], q + self.dh0[:, 3])
            d = torch.where(lin, q + self.dh0[:, 2], self.dh0[:, 2])
        x_segments = _x_segment_frames(prev, axes, theta, d, convention)
        return _Chain(s=s, t=t, base=B, flange=F, target=F @ Tl, axes=axes, x_segments=x_segments)

    def jacobian(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Residuals and the analytic base-frame identification Jacobian ``∂r/∂Φ`` (eq. 5) at the
        current state (module docstring: one elementary motion per parameter)."""
        with torch.no_grad():
            ch = self._chain()
            n, P = len(ch.s), len(self.params)
            dP = torch.zeros(n, P, 3, dtype=torch.float64)
            dW = torch.zeros(n, P, 3, dtype=torch.float64)
            for j, par in enumerate(self.params):
                motion = _origin_motion if par.group == "kinematics" and ch.origins is not None else _MOTIONS[par.group]
                dP[:, j], dW[:, j] = motion(self, ch, par)
            r_p = self.P[self.mask] - ch.p
            Jp = -dP
            if self.weights is not None:
                w = self.weights[self.mask]
                r_p, Jp = r_p * w[:, None], Jp * w[:, None, None]
            if not self.with_orientation:
                return r_p.reshape(-1), Jp.permute(0, 2, 1).reshape(-1, P)
            phi = rotation_error(self.R[self.mask], ch.target[:, :3, :3])
            Jinv = _right_jacobian_inverse(phi)
            Jr = -math.sqrt(self.omega) * torch.einsum("nij,npj->npi", Jinv, dW)
            r = torch.cat([r_p, math.sqrt(self.omega) * phi], dim=-1)
            J = torch.cat([Jp, Jr], dim=-1).permute(0, 2, 1).reshape(-1, P)
            return r.reshape(-1), J

    def apply(self, delta: np.ndarray) -> GeometricModel:
        """The model at increment ``delta`` (the current state is left as it is)."""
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
        """``½‖r‖²`` at the current state, or at ``model`` (the state is kept)."""
        if model is not None:
            saved = self.model
            self.set_state(model)
        with torch.no_grad():
            r = self.residual(self.zero())
        if model is not None:
            self.set_state(saved)
        return 0.5 * float((r * r).sum())
