"""The hybrid model's forward pass, once: the module both :meth:`armcal.Calibrator.predict` and the
exported TorchScript file run.

For commanded joints ``q`` (N, n) rad:

1. skeleton: ``T_base_target = T_base_flange(q + δq(q)) · T_flange_target`` — the identified DH
   chain (:func:`~armcal.geometry.kinematics.chain_frames`) at the joints the joint-error model
   (:class:`~armcal.model.joint_errors.JointErrorTerms`) says the arm really sits at; ``P_t``, ``R_t``;
2. residuals: ``ΔP`` (mm), ``ΔR`` of the kept network branches (:class:`ResidualNetworks`), faded
   to zero outside the joint region the networks were trained on (:class:`JointRegion`): ``w·ΔP``
   and ``Exp(w·Log ΔR)``;
3. composition (paper eq. 14): ``P = P_t + ΔP``, ``R = ΔR · R_t``;
4. optionally the session's base frame: ``T_meas_target = T_meas_base · T_base_target``.

Everything is float64 except the MLPs (their own dtype). The module compiles with
``torch.jit.script``; in Python it is differentiable (the SVD layer keeps its stable backward).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from armcal.geometry.kinematics import chain_frames, link_constants
from armcal.geometry.rotations import make_pose, so3_exp, so3_log
from armcal.learning.networks import ResidualNetworks

__all__ = ["FADE_DEG", "JointRegion", "fade_weight", "HybridForward"]

FADE_DEG = 10.0  # network corrections fade to zero over this distance outside the trained joint region


def fade_weight(q: torch.Tensor, center: torch.Tensor, half_width: torch.Tensor, fade_rad: float) -> torch.Tensor:
    """(N,) 1 inside the joint region (per joint an arc ``center ± half_width``, rad), falling
    linearly to 0 at ``fade_rad`` outside it (the worst joint counts); differentiable, TorchScript-able."""
    d = torch.remainder(q - center + math.pi, 2 * math.pi) - math.pi  # wrapped to [-π, π)
    outside = torch.relu(d.abs() - half_width).amax(dim=-1)
    return torch.clamp(1.0 - outside / fade_rad, 0.0, 1.0)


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


def _chain_numpy(q: np.ndarray, dh: np.ndarray, links: np.ndarray, convention: str) -> np.ndarray:
    """(N, 4, 4) ``T_base_flange`` (mm): :func:`~armcal.geometry.kinematics.chain_frames`'s last
    frame in NumPy float64, the same operations in the same order."""
    theta = q + dh[:, 3]
    c, s = np.cos(theta), np.sin(theta)
    T = np.broadcast_to(np.eye(4), (len(q), 4, 4))
    for i in range(dh.shape[0]):
        ci, si = c[:, i, None], s[:, i, None]
        if convention == "standard":
            c0, c1 = T[:, :, 0], T[:, :, 1]
            T = np.stack([ci * c0 + si * c1, ci * c1 - si * c0, T[:, :, 2], T[:, :, 3]], axis=-1) @ links[i]
        else:
            A = T @ links[i]
            a0, a1, a2 = A[:, :, 0], A[:, :, 1], A[:, :, 2]
            T = np.stack([ci * a0 + si * a1, ci * a1 - si * a0, a2, dh[i, 2] * a2 + A[:, :, 3]], axis=-1)
    return T


def _mlp_numpy(net: nn.Sequential, x: torch.Tensor) -> np.ndarray:
    """(N, out) float64 output of an eval-mode ReLU MLP (Linear / ReLU / Dropout layers), each
    layer called as its module would be, without the module call overhead."""
    for layer in net:
        if isinstance(layer, nn.Linear):
            x = torch.nn.functional.linear(x, layer.weight, layer.bias)
        elif isinstance(layer, nn.ReLU):
            x = torch.relu(x)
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

    ``forward`` takes q (N, n) float64 rad, ``tool`` (N, 4, 4) or (4, 4) ``T_flange_target`` and
    optionally ``base`` (N, 4, 4) or (4, 4) ``T_meas_base`` (mm); returns (N, 4, 4) float64.
    """

    def __init__(self, robot, joints=None, networks: ResidualNetworks | None = None, kept: dict | None = None, region: JointRegion | None = None):
        super().__init__()
        kept = kept or {}
        self.skeleton = robot is not None
        dh = robot.dh_table().to(torch.float64) if robot is not None else torch.zeros(0, 5, dtype=torch.float64)
        self.convention = robot.convention if robot is not None else "standard"
        self.register_buffer("dh", dh)
        self.register_buffer("links", link_constants(dh, self.convention))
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

    @torch.jit.unused
    def forward_numpy(self, q: np.ndarray, tool: np.ndarray, base: np.ndarray | None = None) -> np.ndarray | None:
        """:meth:`forward` for a few poses with NumPy float64 around the same torch MLP calls
        (per-op overhead, not arithmetic, dominates one pose: ~5× faster). The same maths in the
        same order; agrees with :meth:`forward` to ~1e-12 mm (tests/test_networks.py).

        Returns None where it does not apply — no skeleton, a joint-error model, networks in
        training mode, or a pose outside the trained region (faded corrections) — and the
        caller runs :meth:`forward`. Shapes as :meth:`forward`, as arrays (mm, rad).
        """
        nets = self.networks
        if not self.skeleton or self.joint_errors is not None or (nets is not None and nets.training):
            return None
        use_nets = nets is not None and (self.use_position or self.use_orientation)
        if use_nets and self.use_region:
            d = np.remainder(q - self._np("center") + math.pi, 2 * math.pi) - math.pi
            if np.any(np.abs(d) > self._np("half_width")):  # outside: the corrections fade (torch path)
                return None
        T = _chain_numpy(q, self._np("dh"), self._np("links"), self.convention) @ tool
        P, R = T[:, :3, 3], T[:, :3, :3]
        if use_nets:
            sc = np.stack([np.sin(q), np.cos(q)], axis=-1).reshape(len(q), -1)
            enc = np.concatenate([sc, sc[:, nets._pair_i.numpy()] * sc[:, nets._pair_j.numpy()]], axis=-1)
            x = torch.from_numpy(((enc - nets.x_mean.numpy()) / nets.x_std.numpy()).astype(_NUMPY_DTYPES[self.net_dtype]))
            with torch.inference_mode():
                if self.use_position:
                    P = P + (nets.p_mean.numpy() + nets.p_std.numpy() * _mlp_numpy(nets.position.net, x))
                if self.use_orientation:
                    M = nets.orientation.R0.numpy() + nets.orientation.S.numpy() * _mlp_numpy(nets.orientation.net, x).reshape(-1, 3, 3)
                    U, _, Vh = np.linalg.svd(M)  # special_procrustes
                    U[..., :, 2] *= np.where(np.linalg.det(U @ Vh) < 0, -1.0, 1.0)[:, None]
                    R = (U @ Vh) @ R
        out = np.zeros((len(q), 4, 4))
        out[:, :3, :3], out[:, :3, 3], out[:, 3, 3] = R, P, 1.0
        return out if base is None else base @ out

    @torch.jit.unused
    def _np(self, name: str) -> np.ndarray:
        return getattr(self, name).numpy()

    def skeleton_pose(self, q: torch.Tensor, tool: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(P_t (N, 3) mm, R_t (N, 3, 3))`` of the skeleton, robot base frame."""
        if not self.skeleton:
            n = q.shape[0]
            return torch.zeros(n, 3, dtype=q.dtype, device=q.device), torch.eye(3, dtype=q.dtype, device=q.device).expand(n, 3, 3)
        joints = self.joint_errors
        qe = joints(q) if joints is not None else q
        T = chain_frames(qe, self.dh, self.links, self.convention)[-1] @ tool
        return T[:, :3, 3], T[:, :3, :3]

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P, R = self.skeleton_pose(q, tool)
        nets = self.networks
        if nets is not None and (self.use_position or self.use_orientation):
            x = nets.standardise(q).to(self.net_dtype)
            w = fade_weight(q, self.center, self.half_width, self.fade_rad) if self.use_region else torch.ones_like(q[:, 0])
            if self.use_position:
                P = P + nets.position_from_features(x) * w[:, None]
            if self.use_orientation:
                dR = nets.orientation_from_features(x)
                if bool((w < 1.0).any()):
                    dR = so3_exp(so3_log(dR) * w[:, None])
                R = dR @ R
        T = make_pose(R, P)
        if base is not None:
            T = base @ T
        return T
