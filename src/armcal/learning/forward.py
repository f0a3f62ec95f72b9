"""The hybrid model's forward pass, once: the module both :meth:`armcal.Calibrator.predict` and the
exported TorchScript file run.

For commanded joints ``q`` (N, n) rad:

1. skeleton: ``T_base_target = T_base_flange(q + δq(q)) · T_flange_target`` — the identified DH
   chain (:func:`~armcal.geometry.kinematics.chain_frames`; up to FEW_POSES poses
   :func:`chain_end`, the same product in fewer operations) at the joints the joint-error model
   (:class:`~armcal.model.joint_errors.JointErrorTerms`) says the arm really sits at; ``P_t``, ``R_t``;
2. residuals: ``ΔP`` (mm), ``ΔR`` of the kept network branches (:class:`ResidualNetworks`), faded
   to zero outside the joint region the networks were trained on (:class:`JointRegion`): ``w·ΔP``
   and ``Exp(w·Log ΔR)``;
3. composition (paper eq. 14): ``P = P_t + ΔP``, ``R = ΔR · R_t``;
4. optionally the session's base frame: ``T_meas_target = T_meas_base · T_base_target``.

Everything is float64 except the MLPs (their own dtype). The module compiles with
``torch.jit.script``; in Python it is differentiable (the SVD layer keeps its stable backward).

Speed (issue #12): for one pose per-op overhead, not arithmetic, sets the time, so up to
FEW_POSES poses take fewer operations (:func:`chain_end`; the fade weight only where a pose
lies outside the region), and :meth:`HybridForward.forward_numpy` runs the same pass in NumPy
around the same torch MLP calls, with the arrays it reads taken once (``_NumpyPass``), and the
joint-error model's NumPy twin (a model with joint errors, the default on an arm with gear
errors, used to fall back to the torch pass for every pose: ~5× slower for one).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from armcal.geometry.kinematics import chain_frames, joint_offsets, link_constants
from armcal.geometry.urdf_kinematics import urdf_link_parts
from armcal.geometry.rotations import make_pose, so3_exp, so3_log
from armcal.learning.encoding import stroke_angles, stroke_scaling
from armcal.learning.networks import ResidualNetworks

__all__ = ["FADE_DEG", "JointRegion", "fade_weight", "link_parts", "chain_end", "HybridForward"]

FEW_POSES = 16  # up to this many poses per call, per-op overhead (not arithmetic) sets the speed: chain_end, forward_numpy
FADE_DEG = 10.0  # network corrections fade to zero over this distance outside the trained joint region


def _region_excess(q: torch.Tensor, center: torch.Tensor, half_width: torch.Tensor) -> torch.Tensor:
    """(N, n) how far (rad) each joint lies beyond its arc ``center ± half_width`` (rad) of the
    joint region; negative inside."""
    d = torch.remainder(q - center + math.pi, 2 * math.pi) - math.pi  # wrapped to [-π, π)
    return d.abs() - half_width


def fade_weight(q: torch.Tensor, center: torch.Tensor, half_width: torch.Tensor, fade_rad: float) -> torch.Tensor:
    """(N,) 1 inside the joint region (per joint an arc ``center ± half_width``, rad), falling
    linearly to 0 at ``fade_rad`` outside it (the worst joint counts); differentiable, TorchScript-able."""
    return _fade_of(_region_excess(q, center, half_width), fade_rad)


def _fade_of(excess: torch.Tensor, fade_rad: float) -> torch.Tensor:
    """(N,) :func:`fade_weight` from the (N, n) :func:`_region_excess` (rad)."""
    return torch.clamp(1.0 - torch.relu(excess).amax(dim=-1) / fade_rad, 0.0, 1.0)


class JointRegion:
    """The joint-space region a network was trained on: per joint, the arc of the circle the
    training angles cover (the encoding is 2π-periodic), as centre and half-width (rad)."""

    def __init__(self, center, half_width):
        self.center = np.asarray(center, dtype=np.float64)
        self.half_width = np.asarray(half_width, dtype=np.float64)

    @classmethod
    def of(cls, q: np.ndarray) -> "JointRegion":
        centers, halves = [], []
        for col in np.asarray(q, dtype=np.float64).T:
            a = np.sort(np.mod(col, 2 * np.pi))
            gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))
            k = int(np.argmax(gaps))
            start, width = a[(k + 1) % len(a)], 2 * np.pi - gaps[k]
            centers.append(start + width / 2)
            halves.append(np.pi if gaps[k] < 2 * np.radians(FADE_DEG) else width / 2)
        return cls(centers, halves)

    def weight(self, q: torch.Tensor) -> torch.Tensor:
        """(N,) 1 inside the region, fading linearly to 0 at FADE_DEG outside it (differentiable)."""
        c = torch.as_tensor(self.center, dtype=q.dtype)
        h = torch.as_tensor(self.half_width, dtype=q.dtype)
        return fade_weight(q, c, h, math.radians(FADE_DEG))

    def to_dict(self) -> dict:
        return {"center": self.center.tolist(), "half_width": self.half_width.tolist(), "fade_deg": FADE_DEG}

    @classmethod
    def from_dict(cls, d: dict) -> "JointRegion":
        return cls(d["center"], d["half_width"])


_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


def link_parts(dh: torch.Tensor, links: torch.Tensor, convention: str) -> torch.Tensor:
    """(3, n, 4, 4) ``(A, B, D)`` with link i = ``cos θ_i·A_i + sin θ_i·B_i + D_i`` (θ_i = q_i +
    ``dh[i, 3]``), float64 like ``links``: the q-dependent factor ``Rz(θ)`` (modified:
    ``Rz(θ)·Tz(d)``) of each DH link split into its cos, sin and constant parts and multiplied
    into the constant part ``C_i`` = :func:`~armcal.geometry.kinematics.link_constants` once
    (exact: those parts hold only 0, ±1 and d). :func:`chain_end` takes them."""
    if convention == "urdf":  # the origin times its axis' own cos / sin / constant parts
        return urdf_link_parts(dh, links)
    n = links.shape[0]
    cos_part = torch.zeros(n, 4, 4, dtype=links.dtype)
    sin_part, const = torch.zeros_like(cos_part), torch.zeros_like(cos_part)
    cos_part[:, 0, 0], cos_part[:, 1, 1] = 1.0, 1.0
    sin_part[:, 0, 1], sin_part[:, 1, 0] = -1.0, 1.0
    const[:, 2, 2], const[:, 3, 3] = 1.0, 1.0
    if convention == "standard":  # Rz(θ)·C
        return torch.stack([cos_part @ links, sin_part @ links, const @ links])
    const[:, 2, 3] = dh[:, 2]  # C·Rz(θ)·Tz(d)
    return torch.stack([links @ cos_part, links @ sin_part, links @ const])


def chain_end(q: torch.Tensor, theta0: torch.Tensor, parts: torch.Tensor) -> torch.Tensor:
    """(N, 4, 4) ``T_base_flange`` (mm) for q (N, n) rad: the last frame of
    :func:`~armcal.geometry.kinematics.chain_frames` (agrees to ~1e-13 mm, tests/test_forward.py)
    with the links of :func:`link_parts` — all links in three broadcast operations, then one 4×4
    product per joint: a third of the operations, which is what one pose costs (TorchScript)."""
    theta = (q + theta0).unsqueeze(-1).unsqueeze(-1)
    L = torch.cos(theta) * parts[0] + torch.sin(theta) * parts[1] + parts[2]
    T = L.select(1, 0)
    for i in range(1, L.shape[1]):
        T = torch.bmm(T, L.select(1, i))  # bmm, not @: no broadcasting work
    return T


def _chain_numpy(q: np.ndarray, theta0: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """:func:`chain_end` in NumPy float64, the same operations in the same order."""
    theta = q + theta0
    A, B, D = parts
    L = np.cos(theta)[..., None, None] * A + np.sin(theta)[..., None, None] * B + D  # (N, n, 4, 4)
    T = L[:, 0]
    for i in range(1, L.shape[1]):
        T = T @ L[:, i]
    return T


class _NumpyPass:
    """What :meth:`HybridForward.forward_numpy` reads, taken from the module once: NumPy views of
    its float64 buffers (they share memory, so in-place updates — training steps,
    ``set_scalers``, ``load_state_dict`` — are seen), the links split by :func:`link_parts`, and
    each kept MLP as its ``(weight, bias)`` tensors (called as ``nn.Linear`` calls them: the same
    kernel, the same float32 numbers as the module)."""

    def __init__(self, fwd: "HybridForward"):
        self.theta0, self.parts = fwd.theta0.numpy(), fwd.link_parts.numpy()
        self.center, self.half_width = fwd.center.numpy(), fwd.half_width.numpy()
        nets = fwd.networks
        self.use_nets = nets is not None and (fwd.use_position or fwd.use_orientation)
        if not self.use_nets:
            return
        self.pair_i, self.pair_j = nets._pair_i.numpy(), nets._pair_j.numpy()
        self.x_mean, self.x_std = nets.x_mean.numpy(), nets.x_std.numpy()
        self.net_dtype = _NUMPY_DTYPES[fwd.net_dtype]
        self.position = _linear_layers(nets.position.net) if fwd.use_position else None
        self.p_mean, self.p_std = nets.p_mean.numpy(), nets.p_std.numpy()
        self.orientation = _linear_layers(nets.orientation.net) if fwd.use_orientation else None
        if fwd.use_orientation:
            self.R0, self.S = nets.orientation.R0.numpy(), nets.orientation.S.numpy()

    def features(self, q: np.ndarray) -> torch.Tensor:
        """(N, n_features) standardised encoding in the net dtype:
        :meth:`~armcal.learning.networks.ResidualNetworks.standardise`'s operations in its order."""
        n, m = q.shape[0], 2 * q.shape[1]
        enc = np.empty((n, m + len(self.pair_i)))
        sc = enc[:, :m]
        np.sin(q, out=sc[:, 0::2])
        np.cos(q, out=sc[:, 1::2])
        np.multiply(sc[:, self.pair_i], sc[:, self.pair_j], out=enc[:, m:])
        np.subtract(enc, self.x_mean, out=enc)
        np.divide(enc, self.x_std, out=enc)
        return torch.from_numpy(enc.astype(self.net_dtype))


def _linear_layers(net: nn.Sequential) -> list[tuple[torch.Tensor, torch.Tensor, bool]]:
    """``(weight, bias, relu_after)`` of each ``nn.Linear`` of an eval-mode MLP of Linear / ReLU /
    Dropout layers (Dropout is the identity in eval mode), as detached views of the parameters."""
    layers = []
    for layer in net:
        if isinstance(layer, nn.Linear):
            layers.append((layer.weight.detach(), layer.bias.detach(), False))
        elif isinstance(layer, nn.ReLU):
            layers[-1] = (*layers[-1][:2], True)
    return layers


def _mlp_numpy(layers: list[tuple[torch.Tensor, torch.Tensor, bool]], x: torch.Tensor) -> np.ndarray:
    """(N, out) float64 output of the MLP of :func:`_linear_layers`, each layer as its module
    computes it."""
    for weight, bias, relu_after in layers:
        x = torch.nn.functional.linear(x, weight, bias)
        if relu_after:
            x.relu_()
    return x.numpy().astype(np.float64)


class HybridForward(nn.Module):
    """``forward(q, tool, base=None)``: the calibrated model's pose (see the module docstring).

    Args:
        robot: the identified kinematics (:class:`~armcal.model.robot.Robot`), or None for no
            skeleton (the ``dnn`` ablation: ``P_t = 0``, ``R_t = I``).
        joints: the identified :class:`~armcal.model.joint_errors.JointErrorModel`, or None.
        networks: the :class:`ResidualNetworks`, or None (skeleton only). Held, not copied.
        kept: which branches are used, ``{"position": "network" | …, "orientation": …}``.
        region: the trained :class:`JointRegion` (corrections fade outside it), or None.
        stroke: the (n, 2) :func:`~armcal.learning.encoding.stroke_scaling` of a chain with
            prismatic joints (None: the robot's; no skeleton, every joint revolute). The
            networks and the region read such a joint as its stroke angle
            (:func:`~armcal.learning.encoding.stroke_angles`, :meth:`learning_q`).

    ``forward`` takes q (N, n) float64 rad (mm for a prismatic joint), ``tool`` (N, 4, 4) or (4, 4) ``T_flange_target`` and
    optionally ``base`` (N, 4, 4) or (4, 4) ``T_meas_base`` (mm); returns (N, 4, 4) float64.
    """

    __jit_ignored_attributes__ = ["_numpy_pass"]  # forward_numpy's arrays (a plain Python object), built on first use

    def __init__(self, robot, joints=None, networks: ResidualNetworks | None = None, kept: dict | None = None, region: JointRegion | None = None, stroke=None):
        super().__init__()
        if stroke is None and robot is not None:
            stroke = stroke_scaling(robot.limits(), robot.prismatic)
        self.linear = stroke is not None  # prismatic joints: the skeleton's chain and the learners' angles take them
        self.prismatic = [bool(v) for v in (~torch.isnan(torch.as_tensor(stroke)[:, 1])).tolist()] if stroke is not None else [False]
        self.register_buffer("stroke", torch.as_tensor(stroke, dtype=torch.float64) if stroke is not None else torch.zeros(1, 2, dtype=torch.float64), persistent=False)
        kept = kept or {}
        self.skeleton = robot is not None
        dh = robot.dh_table().to(torch.float64) if robot is not None else torch.zeros(0, 5, dtype=torch.float64)
        self.convention = robot.convention if robot is not None else "standard"
        self.register_buffer("dh", dh)
        self.register_buffer("links", link_constants(dh, self.convention))
        self.register_buffer("theta0", joint_offsets(dh, self.convention).clone(), persistent=False)
        self.register_buffer("link_parts", link_parts(dh, self.links, self.convention), persistent=False)
        self.joint_errors = joints.module() if joints is not None and robot is not None else None
        self.networks = networks
        self.use_position = networks is not None and kept.get("position") == "network"
        self.use_orientation = networks is not None and kept.get("orientation") == "network" and networks.orientation is not None
        self.net_dtype = networks._net_dtype() if networks is not None else torch.float32
        self.use_region = region is not None and networks is not None
        center = region.center if self.use_region else np.zeros(max(int(dh.shape[0]), 1))
        half = region.half_width if self.use_region else np.full(len(center), math.pi)
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float64))
        self.register_buffer("half_width", torch.as_tensor(half, dtype=torch.float64))
        self.fade_rad = math.radians(FADE_DEG)
        self.few_poses = FEW_POSES

    def __getstate__(self):  # copies (copy.deepcopy, pickle) rebuild forward_numpy's views of their own tensors
        state = super().__getstate__()
        state.pop("_numpy_pass", None)
        return state

    @torch.jit.unused
    def forward_numpy(self, q: np.ndarray, tool: np.ndarray, base: np.ndarray | None = None) -> np.ndarray | None:
        """:meth:`forward` for a few poses with NumPy float64 around the same torch MLP calls
        (per-op overhead, not arithmetic, dominates one pose: several times faster). The same
        maths; agrees with :meth:`forward` to ~1e-12 mm (tests/test_networks.py).

        Returns None where it does not apply — no skeleton, networks in training mode, or a
        pose outside the trained region (faded corrections) — and the caller runs
        :meth:`forward`. A joint-error model runs as its NumPy twin
        (:meth:`~armcal.model.joint_errors.JointErrorTerms.forward_numpy`). Shapes as
        :meth:`forward`, as arrays (mm, rad).
        """
        pose = self.pose_numpy(q, tool, base)
        if pose is None:
            return None
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3], out[:, :3, 3], out[:, 3, 3] = pose[1], pose[0], 1.0
        return out

    @torch.jit.unused
    def pose_numpy(self, q: np.ndarray, tool: np.ndarray, base: np.ndarray | None = None, *, with_skeleton: bool = False):
        """:meth:`forward_numpy` as ``(P (N, 3) mm, R (N, 3, 3))``, C-contiguous float64 (None
        where it does not apply). ``tool`` and ``base`` are (N, 4, 4) or (4, 4).
        ``with_skeleton``: ``(P_t, R_t, P, R)``, the skeleton's pose first (no ``base``: the
        residual stack's few-pose pass combines the two)."""
        nets = self.networks
        if not self.skeleton or (nets is not None and nets.training) or self.linear:  # prismatic joints: the torch pass
            return None
        fast = self.__dict__.get("_numpy_pass")
        if fast is None:
            fast = self._numpy_pass = _NumpyPass(self)
        if fast.use_nets and self.use_region:
            d = np.remainder(q - fast.center + math.pi, 2 * math.pi) - math.pi
            if (np.abs(d) > fast.half_width).any():  # outside: the corrections fade (torch path)
                return None
        qe = q if self.joint_errors is None else self.joint_errors.forward_numpy(q)  # where the arm really sits
        T = _chain_numpy(qe, fast.theta0, fast.parts) @ tool
        P, R = T[:, :3, 3], T[:, :3, :3]
        P_t, R_t = P, R
        if fast.use_nets:
            x = fast.features(q)  # no autograd context needed: detached weights, an input without grad
            if fast.position is not None:
                P = P + (fast.p_mean + fast.p_std * _mlp_numpy(fast.position, x))
            if fast.orientation is not None:
                M = fast.R0 + fast.S * _mlp_numpy(fast.orientation, x).reshape(-1, 3, 3)
                U, _, Vh = np.linalg.svd(M)  # special_procrustes
                dR = U @ Vh
                flip = np.linalg.det(dR) < 0
                if flip.any():
                    U[flip, :, 2] *= -1.0
                    dR = U @ Vh
                R = dR @ R
        if with_skeleton:
            return P_t, R_t, P, R
        if base is not None:
            Rb = base[..., :3, :3]
            P, R = (Rb @ P[..., None])[..., 0] + base[..., :3, 3], Rb @ R
        return np.ascontiguousarray(P), np.ascontiguousarray(R)

    def skeleton_pose(self, q: torch.Tensor, tool: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(P_t (N, 3) mm, R_t (N, 3, 3))`` of the skeleton, robot base frame."""
        if not self.skeleton:
            n = q.shape[0]
            return torch.zeros(n, 3, dtype=q.dtype, device=q.device), torch.eye(3, dtype=q.dtype, device=q.device).expand(n, 3, 3)
        joints = self.joint_errors
        qe = joints(q) if joints is not None else q
        if self.linear:
            T = chain_frames(qe, self.dh, self.links, self.convention, self.prismatic)[-1] @ tool
            return T[:, :3, 3], T[:, :3, :3]
        if q.shape[0] <= self.few_poses:  # per-op overhead dominates: a third of the operations
            T = chain_end(qe, self.theta0, self.link_parts) @ tool
        else:  # memory traffic dominates: one (N·4, 4)×(4, 4) product per joint, twice as fast
            T = chain_frames(qe, self.dh, self.links, self.convention)[-1] @ tool
        return T[:, :3, 3], T[:, :3, :3]

    def fade(self, q: torch.Tensor) -> torch.Tensor | None:
        """(N,) :func:`fade_weight` of the trained region, or None where every pose lies inside
        it (the weight would be 1 everywhere: the corrections apply as they are, fewer operations)."""
        if not self.use_region:
            return None
        excess = _region_excess(q, self.center, self.half_width)
        if not bool((excess > 0.0).any()):
            return None
        return _fade_of(excess, self.fade_rad)

    def learning_q(self, q: torch.Tensor) -> torch.Tensor:
        """The joints the networks, the region and the residual stack read: q itself, or with
        each prismatic joint as its stroke angle (rad)."""
        return stroke_angles(q, self.stroke) if self.linear else q

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P, R = self.corrected_pose(q, tool, self.skeleton_pose(q, tool))
        T = make_pose(R, P)
        if base is not None:
            T = base @ T
        return T

    def corrected_pose(self, q: torch.Tensor, tool: torch.Tensor, skeleton: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(P (N, 3) mm, R (N, 3, 3))`` of :meth:`forward` without its base frame, from the
        skeleton's pose ``(P_t, R_t)`` (:meth:`skeleton_pose`) at the same q and tool: a caller
        that needs both (the residual stack) computes the chain once."""
        P, R = skeleton
        nets = self.networks
        if nets is not None and (self.use_position or self.use_orientation):
            ql = self.learning_q(q)
            x = nets.standardise(ql).to(self.net_dtype)
            w = self.fade(ql)
            if self.use_position:
                dP = nets.position_from_features(x)
                P = P + (dP if w is None else dP * w[:, None])
            if self.use_orientation:
                dR = nets.orientation_from_features(x)
                if w is not None:
                    dR = so3_exp(so3_log(dR) * w[:, None])
                R = torch.bmm(dR, R)
        return P, R
