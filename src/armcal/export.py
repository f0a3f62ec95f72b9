"""Exporting a calibrated model: URDF (the identified kinematics), robot TOML, and a standalone
TorchScript file of the whole hybrid model.

* :func:`to_urdf` — the identified DH chain (standard or modified, Hayati ``beta`` included) as a
  URDF: revolute joints about their z axes, each joint origin holding the fixed part of the chain
  between two joint axes. URDF has no joint zero offset, so the DH ``theta`` of joint i is folded
  into joint i's origin as a rotation about z (standard: ``O_i = C_{i−1}·Rz(θ_i)``, with
  ``C = Tz(d)·Tx(a)·Rx(α)·Ry(β)``; modified: ``O_i = Tz(d_{i−1})·Rx(α_i)·Tx(a_i)·Ry(β_i)·Rz(θ_i)``),
  and the URDF joint value *is* armcal's q. Lengths in metres (URDF's unit), angles rad,
  fixed-axis ``rpy`` (``R = Rz(y)·Ry(p)·Rx(r)``, the same as robot files). Links ``base_link``,
  ``link_1…link_6``, ``flange`` (DH frame 6) and the measured target (``tool0``) on a fixed
  joint; optionally a ``world`` root link (the tracker frame of a session) above ``base_link``.
  A URDF can only hold geometry: the residual networks and any identified joint-error model
  (gear harmonics, compliance) are *not* in it, and a comment in the file says so.
* :func:`export_robot_toml` — the identified robot file (:func:`armcal.robot.save_robot`).
* :func:`export_torchscript` — q (N, 6) rad float64 → (N, 4, 4) ``T_base_target`` (mm), or the
  tracker-frame ``T_meas_target`` when a session is given, for one target, with the skeleton,
  joint-error model, residual networks, trained-region fade and SVD layer all inside one file
  that needs only torch to run. It uses **TorchScript** (``torch.jit.script`` of a module written
  for it here, not a trace): scripting keeps the batch size dynamic and the branches exact, the
  file loads with one call, ``torch.jit.load(path)``, in Python and in C++ (libtorch,
  ``torch::jit::load``) — the form a robot-cell PC without Python can run. ``torch.export``
  (``.pt2``) needs ``torch.export.load(...).module()`` and an AOTInductor build for C++; in torch
  2.13 ``torch.jit`` prints deprecation warnings, which the exporter silences. The SVD layer's
  custom autograd Function is not scriptable; inference needs only its forward
  (``torch.linalg.svd`` + the determinant sign fix), which is what the module runs.
"""

from __future__ import annotations

import math
import re
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from armcal.geometry.kinematics import _np_rot, _np_trans
from armcal._io import atomic_path
from armcal.errors import ArmcalError
from armcal.geometry.rotations import matrix_to_rpy

__all__ = ["to_urdf", "write_urdf", "urdf_joint_origins", "export_torchscript", "export_robot_toml", "export_model", "FORMATS"]

FORMATS = ("urdf", "toml", "torchscript")
FILE_NAMES = {"urdf": "robot.urdf", "toml": "robot.toml", "torchscript": "model.pt"}


# ----------------------------------------------------------------------------------------------
# Inputs


def _geometric(model):
    """A GeometricModel from a GeometricModel, a Calibrator or a Robot (its own base and tool)."""
    from armcal.calibrator import Calibrator
    from armcal.model.geometric import GeometricModel
    from armcal.model.robot import Robot

    if isinstance(model, GeometricModel):
        return model
    if isinstance(model, Calibrator):
        model._fitted()
        return model.geometric_
    if isinstance(model, Robot):
        return GeometricModel.nominal(model)
    raise ArmcalError(f"expected a GeometricModel, a Calibrator or a Robot to export, found {type(model).__name__}")


def _pick(frames: dict, name, kind: str) -> tuple[str, np.ndarray]:
    if name is None:
        name = next(iter(frames))
    name = str(name)
    if name not in frames:
        raise ArmcalError(f"{kind} {name!r} is not in the model (it has {', '.join(frames)}); pick one of those")
    return name, np.asarray(frames[name], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# URDF


def urdf_joint_origins(dh, convention: str) -> tuple[list[np.ndarray], np.ndarray]:
    """Fixed transforms of a DH chain written as ``Π_i O_i·Rz(q_i)`` then ``F``.

    Args:
        dh: (n, 5) kinematic table (mm / rad), columns a, alpha, d, theta, beta.
        convention: ``"standard"`` or ``"modified"``.
    Returns:
        ``(origins, flange)``: n (4, 4) joint origins (mm) — the transform from the previous
        link frame to joint i's frame, which then turns about its z axis by q_i — and the fixed
        (4, 4) transform from the last joint frame to DH frame n (the flange).
    """
    dh = np.asarray(dh.numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
    origins = []
    if convention == "standard":
        prev = np.eye(4)
        for a, alpha, d, theta, beta in dh:
            origins.append(prev @ _np_rot(2, theta))
            prev = _np_trans(2, d) @ _np_trans(0, a) @ _np_rot(0, alpha) @ _np_rot(1, beta)
        return origins, prev
    if convention == "modified":
        prev = np.eye(4)
        for a, alpha, d, theta, beta in dh:
            origins.append(prev @ _np_rot(0, alpha) @ _np_trans(0, a) @ _np_rot(1, beta) @ _np_rot(2, theta))
            prev = _np_trans(2, d)
        return origins, prev
    raise ArmcalError(f"unknown DH convention {convention!r}: expected standard or modified")


def _num(x: float) -> str:
    r = repr(float(x))
    return "0" if r in ("0.0", "-0.0") else r


def _origin(T: np.ndarray) -> str:
    xyz = T[:3, 3] / 1000.0  # mm → m
    rpy = matrix_to_rpy(torch.as_tensor(T[:3, :3])).numpy()
    return f'<origin xyz="{" ".join(_num(v) for v in xyz)}" rpy="{" ".join(_num(v) for v in rpy)}"/>'


def _xml_name(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", str(s)) or "robot"


def to_urdf(
    model,
    target=None,
    *,
    session=None,
    world: bool = False,
    name: str | None = None,
    base_link: str = "base_link",
    tool_link: str = "tool0",
    world_link: str = "world",
    velocity: float = math.pi,
    effort: float = 0.0,
) -> str:
    """URDF text of a model's identified kinematics (see the module docstring for the layout).

    Args:
        model: a :class:`~armcal.geometric.GeometricModel`, a fitted
            :class:`~armcal.calibrator.Calibrator` (its skeleton) or a :class:`~armcal.robot.Robot`
            (its nominal table, tool and base).
        target: which tool frame becomes ``tool_link`` (default the model's first target).
        session: add ``world_link`` above ``base_link`` with this session's ``T_meas_base``
            (``world=True`` without a session takes the first).
        name: robot name (default the model's robot name).
        base_link, tool_link, world_link: link names.
        velocity, effort: the ``<limit>`` attributes URDF requires (rad/s, N·m); armcal knows
            no dynamics, so they are placeholders to be replaced by the datasheet's values.
    Returns:
        The URDF document (str). Joint limits are the robot's, in rad.
    """
    geo = _geometric(model)
    robot = geo.robot
    _, tool = _pick(geo.tools, target, "target")
    with_world = world or session is not None
    base = _pick(geo.bases, session, "session")[1] if with_world else None
    origins, flange = urdf_joint_origins(robot.dh_table(), robot.convention)
    lim = robot.limits()
    rname = _xml_name(name or robot.name)
    notes = "geometry only: the residual networks are not in this file"
    if getattr(geo, "joints", None) is not None:
        notes += "; nor is the identified joint-error model (gear harmonics / compliance), which moves the arm to q + dq(q)"
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- written by armcal: identified kinematics of {robot.name} ({robot.convention} DH); lengths m, angles rad. -->",
        f"<!-- {notes}. Joint values are armcal's q (the DH theta offsets are folded into the joint origins). -->",
        f'<robot name="{rname}">',
    ]
    links = ([world_link] if with_world else []) + [base_link] + [f"link_{i + 1}" for i in range(robot.n_joints)] + ["flange", tool_link]
    for ln in links:
        lines.append(f'  <link name="{ln}"/>')
    if with_world:
        lines += [f'  <joint name="{world_link}-{base_link}" type="fixed">', f'    <parent link="{world_link}"/>', f'    <child link="{base_link}"/>', f"    {_origin(base)}", "  </joint>"]
    parent = base_link
    for i, O in enumerate(origins):
        child = f"link_{i + 1}"
        lines += [
            f'  <joint name="joint_{i + 1}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{child}"/>',
            f"    {_origin(O)}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{_num(lim[i, 0])}" upper="{_num(lim[i, 1])}" effort="{_num(effort)}" velocity="{_num(velocity)}"/>',
            "  </joint>",
        ]
        parent = child
    for a, b, T in ((parent, "flange", flange), ("flange", tool_link, tool)):
        lines += [f'  <joint name="{a}-{b}" type="fixed">', f'    <parent link="{a}"/>', f'    <child link="{b}"/>', f"    {_origin(T)}", "  </joint>"]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def write_urdf(model, path, target=None, **kwargs) -> Path:
    """Write :func:`to_urdf` to ``path`` atomically; returns the path."""
    path = Path(path)
    text = to_urdf(model, target, **kwargs)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def export_robot_toml(model, path, *, session=None, target=None) -> Path:
    """Write the identified robot file (kinematics plus the named or first base and tool)."""
    from armcal.model.robot import robot_to_toml

    geo = _geometric(model)
    s, _ = _pick(geo.bases, session, "session")
    t, _ = _pick(geo.tools, target, "target")
    robot = geo.identified_robot(s, t)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(robot_to_toml(robot, header=f"identified kinematics exported by armcal (session {s}, target {t}); lengths mm, angles deg"))
    return path


# ----------------------------------------------------------------------------------------------
# TorchScript


class _Chain(nn.Module):
    """Batched DH forward kinematics with link frames (TorchScript)."""

    def __init__(self, dh: np.ndarray, convention: str):
        super().__init__()
        self.register_buffer("dh", torch.as_tensor(np.asarray(dh, dtype=np.float64)))
        self.modified = convention == "modified"

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dh = self.dh
        theta = q + dh[:, 3]
        # the same elementwise formula as armcal.kinematics.dh_transform, on all joints at once
        ct, st = torch.cos(theta), torch.sin(theta)
        ca, sa = torch.cos(dh[:, 1]), torch.sin(dh[:, 1])
        cb, sb = torch.cos(dh[:, 4]), torch.sin(dh[:, 4])
        zero, one = torch.zeros_like(theta), torch.ones_like(theta)
        a, d = dh[:, 0] * one, dh[:, 2] * one
        ca, sa = ca * one, sa * one
        cbe, sbe = cb * one, sb * one
        ry = torch.stack(
            [torch.stack([cbe, zero, sbe, zero], -1), torch.stack([zero, one, zero, zero], -1), torch.stack([-sbe, zero, cbe, zero], -1), torch.stack([zero, zero, zero, one], -1)],
            -2,
        )
        if not self.modified:
            L = torch.stack(
                [
                    torch.stack([ct, -st * ca, st * sa, a * ct], -1),
                    torch.stack([st, ct * ca, -ct * sa, a * st], -1),
                    torch.stack([zero, sa, ca, d], -1),
                    torch.stack([zero, zero, zero, one], -1),
                ],
                -2,
            )
            L = L @ ry
        else:
            rx_tx = torch.stack(
                [torch.stack([one, zero, zero, a], -1), torch.stack([zero, ca, -sa, zero], -1), torch.stack([zero, sa, ca, zero], -1), torch.stack([zero, zero, zero, one], -1)],
                -2,
            )
            rz_tz = torch.stack(
                [torch.stack([ct, -st, zero, zero], -1), torch.stack([st, ct, zero, zero], -1), torch.stack([zero, zero, one, d], -1), torch.stack([zero, zero, zero, one], -1)],
                -2,
            )
            L = rx_tx @ ry @ rz_tz
        T = L[:, 0]
        frames = [T]
        for i in range(1, dh.shape[0]):
            T = T @ L[:, i]
            frames.append(T)
        return T, torch.stack(frames, dim=1)


class _JointErrors(nn.Module):
    """``δq(q)`` of :class:`armcal.joint_errors.JointErrorModel`: harmonics and gravity levers."""

    def __init__(self, n: int, spec: dict | None):
        super().__init__()
        harm = np.zeros((n, 2, 2))  # joint, harmonic k-1, (sin, cos)
        grav = np.zeros((n, n + 2))  # joint j, point p (frames 0..n, tool lever)
        ref = np.zeros((n, 5))
        convention = "standard"
        g = (0.0, 0.0, -1.0)
        self.enabled = spec is not None
        self.tool_lever_mm = 100.0
        if spec is not None:
            from armcal.model import joint_errors as je

            self.tool_lever_mm = float(getattr(je, "TOOL_LEVER_MM", 100.0))
            ref = np.asarray(spec["reference_dh"], dtype=np.float64)
            convention = spec.get("convention", "standard")
            g = tuple(float(v) for v in spec.get("gravity", (0.0, 0.0, -1.0)))
            for fname, w in zip(spec["features"], spec["coefficients"]):
                m = re.fullmatch(r"q(\d+)\.(sin|cos)(\d+)", fname)
                if m and 1 <= int(m.group(3)) <= 2:
                    harm[int(m.group(1)) - 1, int(m.group(3)) - 1, 0 if m.group(2) == "sin" else 1] = w
                    continue
                m = re.fullmatch(r"q(\d+)\.gravity@(tool|frame(\d+))", fname)
                if m:
                    p = n + 1 if m.group(2) == "tool" else int(m.group(3))
                    grav[int(m.group(1)) - 1, p] = w
                    continue
                raise ArmcalError(f"cannot export the joint-error feature {fname!r}: this exporter knows q<j>.sin<k>, q<j>.cos<k> and q<j>.gravity@frame<p>|tool")
        self.register_buffer("harm", torch.as_tensor(harm))
        self.register_buffer("grav", torch.as_tensor(grav))
        self.register_buffer("g", torch.as_tensor(np.asarray(g, dtype=np.float64)))
        self.use_gravity = bool(np.any(grav != 0.0))
        self.standard = convention == "standard"
        self.ref = _Chain(ref, convention)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return q
        dq = self.harm[:, 0, 0] * torch.sin(q) + self.harm[:, 0, 1] * torch.cos(q) + self.harm[:, 1, 0] * torch.sin(2.0 * q) + self.harm[:, 1, 1] * torch.cos(2.0 * q)
        if self.use_gravity:
            n = q.shape[1]
            _, links = self.ref(q)
            eye = torch.eye(4, dtype=q.dtype).expand(q.shape[0], 1, 4, 4)
            frames = torch.cat([eye, links], dim=1)  # (N, n+1, 4, 4)
            points = torch.cat([frames[:, :, :3, 3], (frames[:, n, :3, 3] + self.tool_lever_mm * frames[:, n, :3, 2])[:, None]], dim=1)  # (N, n+2, 3)
            if self.standard:
                axis, origin = frames[:, :n, :3, 2], frames[:, :n, :3, 3]
            else:
                axis = frames[:, 1:, :3, 2]
                origin = frames[:, 1:, :3, 3] - self.ref.dh[:, 2][None, :, None] * axis
            lever = torch.linalg.cross(axis[:, :, None, :].expand(-1, -1, n + 2, -1), points[:, None, :, :] - origin[:, :, None, :], dim=-1) * 1e-3
            dq = dq + ((lever @ self.g) * self.grav).sum(-1)
        return q + dq


def _so3_log(R: torch.Tensor) -> torch.Tensor:
    """armcal.rotations.so3_log for rotations away from π (the residual ΔR is small)."""
    trace = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cos = ((trace - 1.0) * 0.5).clamp(-1.0, 1.0)
    w = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1)
    sin = torch.linalg.vector_norm(w, dim=-1)
    theta = torch.atan2(sin, cos)
    small = theta < 1e-4
    sin_safe = torch.where(small, torch.ones_like(sin), sin)
    scale = torch.where(small, 1.0 + theta * theta / 6.0, theta / sin_safe)
    return w * scale[..., None]


def _so3_exp(v: torch.Tensor) -> torch.Tensor:
    """armcal.rotations.so3_exp (Rodrigues with the small-angle series)."""
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    zero = torch.zeros_like(v[..., 0])
    k = torch.stack(
        [torch.stack([zero, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], zero, -v[..., 0]], -1), torch.stack([-v[..., 1], v[..., 0], zero], -1)],
        -2,
    )
    eye = torch.eye(3, dtype=v.dtype).expand_as(k)
    return eye + a * k + b * (k @ k)


def _placeholder_mlp(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, n_out))


class HybridModelScript(nn.Module):
    """The whole calibrated model as one TorchScript-able module (see :func:`export_torchscript`)."""

    def __init__(self, cal, target=None, session=None):
        super().__init__()
        import copy

        from armcal.learning.encoding import encoded_size

        geo = cal.geometric_
        robot = geo.robot
        n = robot.n_joints
        self.n_joints = n
        self.skeleton = cal.method != "dnn"
        self.chain = _Chain(robot.dh_table().numpy(), robot.convention)
        joints = getattr(geo, "joints", None)
        self.joint_errors = _JointErrors(n, None if joints is None or not self.skeleton else joints.to_dict())
        _, tool = _pick(geo.tools, target, "target")
        self.register_buffer("tool", torch.as_tensor(tool))
        self.in_tracker = session is not None
        base = _pick(geo.bases, session, "session")[1] if session is not None else np.eye(4)
        self.register_buffer("base", torch.as_tensor(base))
        nets = cal.networks_
        kept = getattr(cal, "kept_", {}) or {}
        self.use_position = nets is not None and kept.get("position") == "network"
        self.use_orientation = nets is not None and kept.get("orientation") == "network" and nets.orientation is not None
        nf = encoded_size(n)
        m = 2 * n
        iu = torch.triu_indices(m, m)
        self.register_buffer("iu0", iu[0].clone())
        self.register_buffer("iu1", iu[1].clone())
        if nets is not None:
            self.register_buffer("x_mean", nets.x_mean.detach().clone())
            self.register_buffer("x_std", nets.x_std.detach().clone())
            self.register_buffer("p_mean", nets.p_mean.detach().clone())
            self.register_buffer("p_std", nets.p_std.detach().clone())
            self.net_dtype = next(nets.position.parameters()).dtype
        else:
            for b, k in (("x_mean", nf), ("x_std", nf), ("p_mean", 3), ("p_std", 3)):
                self.register_buffer(b, torch.zeros(k, dtype=torch.float64) if "mean" in b else torch.ones(k, dtype=torch.float64))
            self.net_dtype = torch.float32
        self.pos_net = copy.deepcopy(nets.position.net).eval() if self.use_position else _placeholder_mlp(nf, 3)
        if self.use_orientation:
            self.rot_net = copy.deepcopy(nets.orientation.net).eval()
            self.register_buffer("R0", nets.orientation.R0.detach().clone())
            self.register_buffer("S", nets.orientation.S.detach().clone())
        else:
            self.rot_net = _placeholder_mlp(nf, 9)
            self.register_buffer("R0", torch.eye(3, dtype=torch.float64))
            self.register_buffer("S", torch.ones(3, 3, dtype=torch.float64))
        region = getattr(cal, "region_", None)
        self.use_region = region is not None and nets is not None
        if self.use_region:
            rd = region.to_dict()
            self.register_buffer("center", torch.as_tensor(np.asarray(rd["center"], dtype=np.float64)))
            self.register_buffer("half_width", torch.as_tensor(np.asarray(rd["half_width"], dtype=np.float64)))
            self.fade_rad = math.radians(float(rd.get("fade_deg", 10.0)))
        else:
            self.register_buffer("center", torch.zeros(n, dtype=torch.float64))
            self.register_buffer("half_width", torch.full((n,), math.pi, dtype=torch.float64))
            self.fade_rad = 1.0
        for p in self.parameters():  # inference only: outputs carry no autograd graph
            p.requires_grad_(False)
        self.eval()

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        q = q.to(torch.float64)
        N = q.shape[0]
        if self.skeleton:
            T, _ = self.chain(self.joint_errors(q))
            T = T @ self.tool
            P, R = T[:, :3, 3], T[:, :3, :3]
        else:
            P = torch.zeros(N, 3, dtype=torch.float64)
            R = torch.eye(3, dtype=torch.float64).expand(N, 3, 3)
        if self.use_position or self.use_orientation:
            sc = torch.stack([torch.sin(q), torch.cos(q)], dim=-1).flatten(-2)
            enc = torch.cat([sc, sc[:, self.iu0] * sc[:, self.iu1]], dim=-1)
            x = ((enc - self.x_mean) / self.x_std).to(self.net_dtype)
            if self.use_region:
                dd = torch.remainder(q - self.center + math.pi, 2 * math.pi) - math.pi
                outside = torch.relu(dd.abs() - self.half_width).amax(dim=-1)
                w = torch.clamp(1.0 - outside / self.fade_rad, 0.0, 1.0)
            else:
                w = torch.ones(N, dtype=torch.float64)
            if self.use_position:
                P = P + (self.p_mean + self.p_std * self.pos_net(x).to(torch.float64)) * w[:, None]
            if self.use_orientation:
                M = self.R0 + self.S * self.rot_net(x).to(torch.float64).reshape(N, 3, 3)
                U, Sv, Vh = torch.linalg.svd(M)
                det = torch.linalg.det(U @ Vh)
                sign = torch.ones_like(Sv)
                sign[:, 2] = torch.where(det < 0, -1.0, 1.0).to(Sv.dtype)
                dR = (U * sign[:, None, :]) @ Vh
                if self.use_region:
                    dR = _so3_exp(_so3_log(dR) * w[:, None])
                R = dR @ R
        top = torch.cat([R, P[:, :, None]], dim=-1)
        bottom = torch.zeros(N, 1, 4, dtype=torch.float64)
        bottom[:, 0, 3] = 1.0
        T = torch.cat([top, bottom], dim=-2)
        if self.in_tracker:
            T = self.base @ T
        return T


def export_torchscript(cal, path, *, target=None, session=None) -> Path:
    """Write the full calibrated model as a standalone TorchScript file (see the module docstring).

    The file maps q (N, 6) rad (float64; other float dtypes are converted) to (N, 4, 4) float64
    ``T_base_target`` in mm for ``target`` (default the model's first), or, with ``session``,
    ``T_meas_target`` in that session's tracker frame. Running it needs only torch::

        T = torch.jit.load("model.pt")(q)

    Args:
        cal: a fitted :class:`~armcal.calibrator.Calibrator` or a model directory.
        path: file to write (atomically).
        target, session: labels of the model's tool and (optional) base frame.
    Returns:
        The path.
    """
    from armcal.calibrator import Calibrator, load

    if not isinstance(cal, Calibrator):
        cal = load(cal)
    cal._fitted()
    module = HybridModelScript(cal, target=target, session=session)
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        scripted = torch.jit.script(module)
        with atomic_path(path) as tmp:
            torch.jit.save(scripted, str(tmp))
    return path


def export_model(model, out_dir, formats=FORMATS, *, target=None, session=None) -> dict[str, Path]:
    """Write the chosen ``formats`` (of :data:`FORMATS`) of a model into ``out_dir``.

    Files: ``robot.urdf`` (with a ``world`` link when ``session`` is given), ``robot.toml`` and
    ``model.pt`` (TorchScript; tracker frame when ``session`` is given). Returns format → path.
    """
    from armcal.calibrator import Calibrator, load

    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise ArmcalError(f"unknown export format(s) {', '.join(bad)}: expected {', '.join(FORMATS)} or all")
    cal = model if isinstance(model, Calibrator) else load(model)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for f in formats:
        p = out / FILE_NAMES[f]
        if f == "urdf":
            write_urdf(cal, p, target, session=session)
        elif f == "toml":
            export_robot_toml(cal, p, session=session, target=target)
        else:
            export_torchscript(cal, p, target=target, session=session)
        written[f] = p
    return written
