"""Non-geometric joint errors that a physical model can still describe: gear harmonics and gravity compliance.

A real arm sits at ``q + δq(q)`` rather than at the commanded ``q``. armcal models

* **gear / encoder harmonics** of each joint: ``δq_j ∋ a·sin(k·q_j) + b·cos(k·q_j)``, k = 1, 2;
* **gravity compliance**: a joint deflects in proportion to the gravity torque on it. The torque
  of any mass distribution along the arm is linear in where the masses sit, so it is spanned by
  unit point masses at the link-frame origins downstream of the joint (and one point 100 mm out
  along the flange axis, for the tool's lever): feature ``(z_j × (p_k − o_j)) · ĝ`` in metres, with
  ``z_j, o_j`` the axis of joint j and ``ĝ`` gravity along −z of the robot base (an arm with a
  prismatic joint: −z of the frame its robot file's ``[base]`` maps into, the cell's up).

A **prismatic** joint (a linear axis, its variable in mm) has no gear turn: its terms are the
errors of its scale along the stroke, Legendre polynomials of the stroke position
``u = (q − c) / h`` (``c`` the middle of the stroke, ``h`` half its length, so ``u`` runs from
−1 to 1): ``q_j.scale`` = ``u`` (a scale error: 100 ppm on a 2 m track is 0.1 mm at its ends)
and ``q_j.bow`` = ``(3u² − 1) / 2`` (a scale that changes along the stroke), coefficients in
mm; the constant is the joint's ``d`` offset. Gravity along a linear axis is a constant force (a
constant offset, in ``d``), so it has no gravity terms; the revolute joints' gravity levers are
taken with the prismatic joint where it is.

So ``δq_j = Σ_m w_m · φ_m(q)``, linear in the coefficients ``w`` (rad, and rad per metre of lever
arm for the gravity terms; mm on a prismatic joint), which the LM identifies beside the DH parameters. The features are
evaluated with a fixed reference kinematic table (the nominal one) at the commanded joints, so
they are differentiable in ``q`` and independent of the parameters being identified.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch
from torch import nn

from armcal.errors import ArmcalError
from armcal.geometry.kinematics import chain_frames, forward_kinematics_numpy, joint_axis_frames, link_constants
from armcal.geometry.urdf_kinematics import urdf_axis_frames

__all__ = ["JointErrorModel", "JointErrorTerms", "JOINT_ERROR_KINDS", "LINEAR_TERMS", "joint_error_features", "mixed_joint_error_features", "joint_error_delta", "joint_error_delta_numpy"]

JOINT_ERROR_KINDS = ("none", "harmonics", "gravity", "all")
HARMONICS = (1, 2)
LINEAR_TERMS = ("scale", "bow")
"""The terms of a prismatic joint: Legendre polynomials 1 and 2 of its stroke position (module docstring)."""
TOOL_LEVER_MM = 100.0


@dataclass
class JointErrorModel:
    """``δq(q)`` as a linear combination of harmonic and gravity-torque features.

    Attributes:
        kinds: subset of ``("harmonics", "gravity")``.
        reference_dh: (n, 5) kinematic table (mm / rad) the gravity features are evaluated with.
        convention: its DH convention.
        coefficients: (K,) coefficients of :meth:`feature_names`, rad (harmonics) or rad/m (gravity).
        gravity: unit gravity direction in the robot base frame.
        prismatic: None (every joint revolute) or n bools, True for a prismatic joint (q in mm).
        stroke: (n, 2) ``(c, h)`` (mm) of each prismatic joint's stroke (NaN on a revolute one,
            :func:`~armcal.learning.encoding.stroke_scaling`'s form); None without prismatic joints.
    """

    kinds: tuple
    reference_dh: np.ndarray
    convention: str = "standard"
    coefficients: np.ndarray | None = None
    gravity: tuple = (0.0, 0.0, -1.0)
    prismatic: tuple | None = None
    stroke: np.ndarray | None = None
    _names: list = field(default_factory=list, repr=False)
    _joint: list = field(default_factory=list, repr=False)

    def __post_init__(self):
        bad = set(self.kinds) - {"harmonics", "gravity"}
        if bad:
            raise ArmcalError(f"unknown joint-error kind(s) {', '.join(sorted(bad))}: expected harmonics, gravity")
        self.kinds = tuple(k for k in ("harmonics", "gravity") if k in self.kinds)
        self.reference_dh = np.asarray(self.reference_dh, dtype=np.float64)
        n = self.reference_dh.shape[0]
        if self.prismatic is not None and not any(self.prismatic):
            self.prismatic = None
        if self.prismatic is not None:
            self.prismatic = tuple(bool(f) for f in self.prismatic)
            stroke = None if self.stroke is None else np.asarray(self.stroke, dtype=np.float64)
            if len(self.prismatic) != n or stroke is None or stroke.shape != (n, 2) or not all(np.isfinite(stroke[i]).all() and stroke[i, 1] > 0 for i in range(n) if self.prismatic[i]):
                raise ArmcalError(f"joint-error model: expected {n} prismatic flags and an ({n}, 2) stroke (middle, half length > 0 mm) for each prismatic joint")
            self.stroke = stroke
        else:
            self.stroke = None
        linear = self.prismatic or (False,) * n
        names, joint = [], []
        if "harmonics" in self.kinds:
            for j in range(n):
                terms = LINEAR_TERMS if linear[j] else [f"{s}{k}" for k in HARMONICS for s in ("sin", "cos")]
                names += [f"q{j + 1}.{t}" for t in terms]
                joint += [j] * len(terms)
        if "gravity" in self.kinds:
            for j in range(n):
                if linear[j]:  # a constant force along a linear axis: an offset, in its d
                    continue
                for p in range(j + 1, n + 2):
                    names.append(f"q{j + 1}.gravity@{'tool' if p == n + 1 else f'frame{p}'}")
                    joint.append(j)
        self._names, self._joint = names, joint
        if self.coefficients is None:
            self.coefficients = np.zeros(len(names))
        self.coefficients = np.asarray(self.coefficients, dtype=np.float64)
        if self.coefficients.shape != (len(names),):
            raise ArmcalError(f"joint-error coefficients: expected {len(names)} values, found {self.coefficients.shape}")

    @classmethod
    def for_kind(cls, kind: str, robot) -> "JointErrorModel | None":
        """The model of ``kind`` (one of :data:`JOINT_ERROR_KINDS`) for a robot, or None for ``"none"``."""
        if kind not in JOINT_ERROR_KINDS:
            raise ArmcalError(f"joint errors must be one of {', '.join(JOINT_ERROR_KINDS)}, found {kind!r}")
        if kind == "none":
            return None
        kinds = ("harmonics", "gravity") if kind == "all" else (kind,)
        if robot.prismatic is None:
            return cls(kinds, robot.dh_table().numpy(), robot.convention)
        lim = robot.limits()
        stroke = np.where(np.asarray(robot.prismatic)[:, None], np.stack([lim.mean(axis=1), 0.5 * (lim[:, 1] - lim[:, 0])], axis=1), np.nan)
        down = (0.0, 0.0, -1.0)  # an arm on a track: −z of the frame its robot file's [base] maps into (the cell's up)
        if not robot.base.is_identity():
            down = tuple(float(v) for v in robot.base_matrix()[:3, :3].T @ np.array([0.0, 0.0, -1.0]))
        return cls(kinds, robot.dh_table().numpy(), robot.convention, gravity=down, prismatic=robot.prismatic, stroke=stroke)

    def feature_names(self) -> list[str]:
        return list(self._names)

    @property
    def joint_index(self) -> np.ndarray:
        """(K,) the joint each feature acts on (0-based)."""
        return np.asarray(self._joint, dtype=np.int64)

    def features(self, q: torch.Tensor) -> torch.Tensor:
        """(N, K) features at commanded joints q (N, n) rad; differentiable in q."""
        q = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
        dh = torch.as_tensor(self.reference_dh, dtype=q.dtype)
        g = torch.as_tensor(self.gravity, dtype=q.dtype)
        if self.prismatic is not None:
            return mixed_joint_error_features(q, dh, link_constants(dh, self.convention), self.convention, harmonics="harmonics" in self.kinds, gravity="gravity" in self.kinds,
                                              gravity_dir=g, orders=list(HARMONICS), tool_lever_mm=TOOL_LEVER_MM, prismatic=list(self.prismatic),
                                              stroke=torch.as_tensor(self.stroke, dtype=q.dtype))
        return joint_error_features(q, dh, link_constants(dh, self.convention), self.convention, harmonics="harmonics" in self.kinds, gravity="gravity" in self.kinds,
                                    gravity_dir=g, orders=list(HARMONICS), tool_lever_mm=TOOL_LEVER_MM)

    def delta_q(self, q: torch.Tensor, coefficients=None) -> torch.Tensor:
        """(N, n) joint errors δq (rad) at commanded joints q (N, n) rad."""
        q = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
        w = torch.as_tensor(self.coefficients if coefficients is None else coefficients, dtype=q.dtype)
        return joint_error_delta(q, self.features(q), w, torch.as_tensor(self.joint_index))

    def delta_q_numpy(self, q: np.ndarray) -> np.ndarray:
        """:meth:`delta_q` in NumPy float64 for a few rows (:func:`joint_error_delta_numpy`):
        (N, n) δq (rad) at commanded joints q (N, n) rad."""
        if self.prismatic is not None:  # the torch features (a linear axis: no NumPy twin)
            return self.delta_q(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()
        return joint_error_delta_numpy(np.asarray(q, dtype=np.float64), self.reference_dh, self.convention, "harmonics" in self.kinds,
                                       "gravity" in self.kinds, np.asarray(self.gravity, dtype=np.float64), self.coefficients, self.joint_index)

    def module(self) -> "JointErrorTerms":
        """This model as a TorchScript-able ``torch.nn.Module``: ``q (N, n) rad → q + δq(q)``."""
        return JointErrorTerms(self)

    def to_dict(self) -> dict:
        d = {
            "kinds": list(self.kinds),
            "reference_dh": self.reference_dh.tolist(),
            "convention": self.convention,
            "gravity": list(self.gravity),
            "features": self.feature_names(),
            "coefficients": self.coefficients.tolist(),
        }
        if self.prismatic is not None:  # only where there is a linear axis: six-axis files as they were
            d["prismatic"] = list(self.prismatic)
            d["stroke_mm"] = [[None if np.isnan(v) else float(v) for v in row] for row in self.stroke]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "JointErrorModel":
        stroke = None if d.get("stroke_mm") is None else np.array([[np.nan if v is None else v for v in row] for row in d["stroke_mm"]], dtype=np.float64)
        m = cls(tuple(d["kinds"]), np.asarray(d["reference_dh"]), d.get("convention", "standard"), np.asarray(d["coefficients"]), tuple(d.get("gravity", (0.0, 0.0, -1.0))),
                prismatic=None if d.get("prismatic") is None else tuple(d["prismatic"]), stroke=stroke)
        if d.get("features") and list(d["features"]) != m.feature_names():
            raise ValueError("joint-error feature names do not match this armcal's")
        return m


def joint_error_features(
    q: torch.Tensor,
    reference_dh: torch.Tensor,
    reference_links: torch.Tensor,
    convention: str,
    *,
    harmonics: bool,
    gravity: bool,
    gravity_dir: torch.Tensor,
    orders: list[int],
    tool_lever_mm: float,
) -> torch.Tensor:
    """(N, K) joint-error features at commanded joints q (N, n) rad, in the order of
    :meth:`JointErrorModel.feature_names`; differentiable in q and compiled as is by TorchScript.
    Every joint revolute: a chain with a prismatic joint takes :func:`mixed_joint_error_features`.

    Args:
        reference_dh: (n, 5) table the gravity levers are evaluated with (q's dtype), and
            ``reference_links`` its :func:`~armcal.geometry.kinematics.link_constants`.
        harmonics, gravity: which feature groups; ``orders`` the harmonic orders (:data:`HARMONICS`).
        gravity_dir: (3,) unit gravity in the robot base frame; ``tool_lever_mm`` :data:`TOOL_LEVER_MM`.
    """
    blocks: list[torch.Tensor] = []
    n = reference_dh.shape[0]
    N = q.shape[0]
    if harmonics:  # sin, cos of k·q_j: joint-major, then order, then sin / cos
        kq = q.unsqueeze(-1) * torch.tensor(orders, dtype=q.dtype, device=q.device)  # (N, n, orders)
        blocks.append(torch.stack([torch.sin(kq), torch.cos(kq)], dim=-1).reshape(N, -1))
    if gravity:
        links = torch.stack(chain_frames(q, reference_dh, reference_links, convention), dim=1)  # (N, n, 4, 4)
        eye = torch.eye(4, dtype=q.dtype, device=q.device).expand(N, 1, 4, 4)
        frames = torch.cat([eye, links], dim=1)  # frame 0 (base) .. frame n (flange)
        tip = frames[:, n, :3, 3] + tool_lever_mm * frames[:, n, :3, 2]
        points = torch.cat([frames[:, :, :3, 3], tip.unsqueeze(1)], dim=1)  # (N, n + 2, 3): origins 0…n, the tool lever point
        axes = joint_axis_frames(links, convention, reference_dh)  # (N, n, 4, 4): z = joint axis, origin on it
        jj: list[int] = []
        pp: list[int] = []
        for j in range(n):  # joint j with every point downstream of it, in feature order
            for p in range(j + 1, n + 2):
                jj.append(j)
                pp.append(p)
        # the torque (z_j × (p − o_j)) · ĝ = p · c_j − o_j · c_j with c_j = ĝ × z_j: one (n + 2, 3)·(3, n)
        # product of points and c's per pose, then the pairs picked out (a cross product per pair
        # is ~40 operations for one pose, and slower in a batch)
        g, zero = gravity_dir, torch.zeros_like(gravity_dir[0])
        skew = torch.stack([torch.stack([zero, -g[2], g[1]]), torch.stack([g[2], zero, -g[0]]), torch.stack([-g[1], g[0], zero])])  # ĝ × v = skew · v
        c = axes[:, :, :3, 2] @ skew.transpose(0, 1)  # (N, n, 3) ĝ × z_j
        pc = torch.bmm(points, c.transpose(1, 2)).reshape(N, -1)  # (N, (n + 2)·n): p · c_j
        oc = (axes[:, :, :3, 3] * c).sum(-1)  # (N, n): o_j · c_j
        flat = torch.tensor([p * n + j for j, p in zip(jj, pp)], dtype=torch.long, device=q.device)
        tau = (pc.index_select(1, flat) - oc.index_select(1, torch.tensor(jj, dtype=torch.long, device=q.device))) * 1e-3  # metres
        # a point on the joint's own axis has no lever: exact zero, not rounding noise
        blocks.append(torch.where(tau.abs() < 1e-12, torch.zeros_like(tau), tau))
    return torch.cat(blocks, dim=-1)


def mixed_joint_error_features(q: torch.Tensor, reference_dh: torch.Tensor, reference_links: torch.Tensor, convention: str, *, harmonics: bool, gravity: bool,
                                gravity_dir: torch.Tensor, orders: List[int], tool_lever_mm: float, prismatic: List[bool], stroke: torch.Tensor) -> torch.Tensor:
    """:func:`joint_error_features` of a chain with prismatic joints (``prismatic``: n bools;
    ``stroke``: (n, 2) middle and half length of each prismatic joint's stroke, mm; q in mm there),
    in the order of :meth:`JointErrorModel.feature_names`: a revolute joint's harmonics
    and gravity levers as there (the levers from the chain with the linear axes where they are), a
    prismatic joint's ``scale`` and ``bow`` terms of its stroke position, no gravity terms."""
    n = reference_dh.shape[0]
    cols: List[torch.Tensor] = []
    if harmonics:
        for j in range(n):
            if prismatic[j]:
                u = (q[:, j] - stroke[j, 0]) / stroke[j, 1]
                cols.append(u)
                cols.append(1.5 * u * u - 0.5)
            else:
                for k in orders:
                    cols.append(torch.sin(k * q[:, j]))
                    cols.append(torch.cos(k * q[:, j]))
    if gravity:
        links = torch.stack(chain_frames(q, reference_dh, reference_links, convention, prismatic), dim=1)  # (N, n, 4, 4)
        tip = links[:, n - 1, :3, 3] + tool_lever_mm * links[:, n - 1, :3, 2]
        points = torch.cat([links[:, :, :3, 3], tip.unsqueeze(1)], dim=1)  # (N, n + 1, 3): origins 1…n, the tool lever point
        axes = joint_axis_frames(links, convention)
        for j in range(n):
            if prismatic[j]:
                continue
            c = torch.linalg.cross(gravity_dir.expand_as(axes[:, j, :3, 2]), axes[:, j, :3, 2])  # ĝ × z_j
            oc = (axes[:, j, :3, 3] * c).sum(-1)
            for p in range(j + 1, n + 2):
                tau = ((points[:, p - 1] * c).sum(-1) - oc) * 1e-3  # (z_j × (p − o_j)) · ĝ, metres
                cols.append(torch.where(tau.abs() < 1e-12, torch.zeros_like(tau), tau))
    if len(cols) == 0:
        return torch.zeros(q.shape[0], 0, dtype=q.dtype, device=q.device)
    return torch.stack(cols, dim=-1)


def joint_error_delta(q: torch.Tensor, features: torch.Tensor, coefficients: torch.Tensor, joint_index: torch.Tensor) -> torch.Tensor:
    """(N, n) δq (rad): each feature (N, K) times its coefficient (K,), summed onto its joint (K,)."""
    return torch.zeros_like(q).index_add(1, joint_index, features * coefficients)


@functools.lru_cache(maxsize=8)
def _gravity_pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(joint, point) index of each gravity feature, in :func:`joint_error_features`' order: joint j
    with every point p = j+1 … n+1 (frame origins 1…n, then the tool lever point)."""
    pairs = [(j, p) for j in range(n) for p in range(j + 1, n + 2)]
    return np.array([j for j, _ in pairs], dtype=np.int64), np.array([p for _, p in pairs], dtype=np.int64)


def joint_error_delta_numpy(q: np.ndarray, reference_dh: np.ndarray, convention: str, harmonics: bool, gravity: bool,
                            gravity_dir: np.ndarray, coefficients: np.ndarray, joint_index: np.ndarray) -> np.ndarray:
    """(N, n) δq (rad) at commanded joints q (N, n) rad: :func:`joint_error_features` and
    :func:`joint_error_delta` in NumPy float64, the same features in the same order (the reference
    chain by :func:`~armcal.geometry.kinematics.forward_kinematics_numpy`), for a few rows where
    torch's per-operation cost is most of the time (one pose on the shared 2-core machine: the
    torch features ~1 ms, this pass ~0.3 ms). Each gravity torque is written as the torch pass
    writes it, ``p · c_j − o_j · c_j`` with ``c_j = ĝ × z_j``, and the features reach their
    joints through one (K, n) product: it agrees with the torch pass to float rounding
    (~1e-19 rad, tests/test_forward.py)."""
    n = q.shape[1]
    K = len(joint_index)
    onto = np.zeros((K, n))
    onto[np.arange(K), joint_index] = coefficients  # feature k's coefficient in its joint's column
    delta, k0 = 0.0, 0
    if harmonics:
        kq = q[:, :, None] * np.asarray(HARMONICS, dtype=np.float64)  # (N, n, orders)
        phi = np.empty(kq.shape + (2,))
        np.sin(kq, out=phi[..., 0])
        np.cos(kq, out=phi[..., 1])
        k0 = n * len(HARMONICS) * 2
        delta = phi.reshape(len(q), k0) @ onto[:k0]  # features j-major, then order, then sin / cos
    if gravity:
        _, links = forward_kinematics_numpy(q, reference_dh, convention, return_links=True)  # (N, n, 4, 4) frames 1…n
        points = np.empty((len(q), n + 2, 3))
        points[:, 0] = 0.0
        points[:, 1 : n + 1] = links[:, :, :3, 3]
        points[:, n + 1] = links[:, -1, :3, 3] + TOOL_LEVER_MM * links[:, -1, :3, 2]
        if convention == "urdf":  # joint i turns about its own axis in frame i
            A = urdf_axis_frames(torch.from_numpy(links), torch.as_tensor(reference_dh)).numpy()
            axis, origin = A[:, :, :3, 2], A[:, :, :3, 3]
        elif convention == "modified":  # joint i turns about z of frame i
            axis, origin = links[:, :, :3, 2], links[:, :, :3, 3]
        else:  # about z of frame i − 1, the base frame for joint 1
            axis, origin = np.empty((len(q), n, 3)), np.empty((len(q), n, 3))
            axis[:, 0], origin[:, 0] = (0.0, 0.0, 1.0), 0.0
            axis[:, 1:], origin[:, 1:] = links[:, :-1, :3, 2], links[:, :-1, :3, 3]
        g = np.asarray(gravity_dir, dtype=np.float64)
        skew = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])  # ĝ × v = skew · v
        jj, pp = _gravity_pairs(n)
        c = axis @ skew.T  # (N, n, 3) ĝ × z_j
        pc = (points @ np.swapaxes(c, 1, 2)).reshape(len(q), -1)  # (N, (n + 2)·n): p · c_j
        oc = np.add.reduce(origin * c, axis=-1)  # (N, n): o_j · c_j
        tau = (pc[:, pp * n + jj] - oc[:, jj]) * 1e-3  # metres
        phi = np.where(np.abs(tau) < 1e-12, 0.0, tau)  # a point on the joint's own axis: exact zero
        delta = delta + phi @ onto[k0:]
    return delta if k0 or gravity else np.zeros_like(q)


class JointErrorTerms(nn.Module):
    """A :class:`JointErrorModel` as buffers (float64): ``forward(q) = q + δq(q)`` (rad), TorchScript-able."""

    def __init__(self, model: JointErrorModel):
        super().__init__()
        dh = torch.as_tensor(model.reference_dh, dtype=torch.float64)
        self.register_buffer("reference_dh", dh)
        self.register_buffer("reference_links", link_constants(dh, model.convention))
        self.register_buffer("gravity_dir", torch.as_tensor(model.gravity, dtype=torch.float64))
        self.register_buffer("coefficients", torch.as_tensor(model.coefficients, dtype=torch.float64))
        self.register_buffer("joint_index", torch.as_tensor(model.joint_index))
        stroke = model.stroke if model.stroke is not None else np.zeros((dh.shape[0], 2))
        self.register_buffer("stroke", torch.as_tensor(stroke, dtype=torch.float64), persistent=False)
        self.linear = model.prismatic is not None
        self.prismatic = list(model.prismatic) if model.prismatic is not None else [False] * int(dh.shape[0])
        self.convention = model.convention
        self.harmonics = "harmonics" in model.kinds
        self.gravity = "gravity" in model.kinds
        self.orders = list(HARMONICS)
        self.tool_lever_mm = TOOL_LEVER_MM

    @torch.jit.unused
    def forward_numpy(self, q: np.ndarray) -> np.ndarray:
        """:meth:`forward` in NumPy float64 for a few rows (:func:`joint_error_delta_numpy`; the
        buffers read as views, so in-place updates are seen): ``q + δq(q)`` (N, n) rad."""
        if self.linear:  # a linear axis: the torch pass
            with torch.no_grad():
                return self.forward(torch.as_tensor(q)).numpy()
        return q + joint_error_delta_numpy(q, self.reference_dh.numpy(), self.convention, self.harmonics, self.gravity,
                                           self.gravity_dir.numpy(), self.coefficients.numpy(), self.joint_index.numpy())

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        if self.linear:
            phi = mixed_joint_error_features(q, self.reference_dh, self.reference_links, self.convention, harmonics=self.harmonics, gravity=self.gravity,
                                             gravity_dir=self.gravity_dir, orders=self.orders, tool_lever_mm=self.tool_lever_mm, prismatic=self.prismatic, stroke=self.stroke)
            return q + joint_error_delta(q, phi, self.coefficients, self.joint_index)
        phi = joint_error_features(q, self.reference_dh, self.reference_links, self.convention, harmonics=self.harmonics, gravity=self.gravity,
                                   gravity_dir=self.gravity_dir, orders=self.orders, tool_lever_mm=self.tool_lever_mm)
        return q + joint_error_delta(q, phi, self.coefficients, self.joint_index)
