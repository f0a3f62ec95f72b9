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
  2.13 ``torch.jit`` prints deprecation warnings, which the exporter silences. The file holds the
  Calibrator's own forward model (:class:`armcal.learning.forward.HybridForward`), so it computes
  exactly what :meth:`~armcal.calibrator.Calibrator.predict` does; only the SVD layer's custom
  backward is left out (scripted, :func:`~armcal.geometry.rotations.special_procrustes` runs its
  forward alone: inference needs nothing more).
"""

from __future__ import annotations

import copy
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

__all__ = ["to_urdf", "write_urdf", "urdf_joint_origins", "export_torchscript", "ExportedModel", "export_robot_toml", "export_model", "FORMATS"]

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


class ExportedModel(nn.Module):
    """What :func:`export_torchscript` scripts: the Calibrator's own forward model
    (:class:`~armcal.learning.forward.HybridForward`, a frozen copy) with one target's tool frame
    and, optionally, one session's base frame fixed: ``forward(q (N, n) rad) → (N, 4, 4)`` float64 mm."""

    def __init__(self, cal, target=None, session=None):
        super().__init__()
        geo = cal.geometric_
        self.model = copy.deepcopy(cal._forward()).eval()
        for p in self.model.parameters():  # inference only: outputs carry no autograd graph
            p.requires_grad_(False)
        self.register_buffer("tool", torch.as_tensor(_pick(geo.tools, target, "target")[1]))
        self.in_tracker = session is not None
        self.register_buffer("base", torch.as_tensor(_pick(geo.bases, session, "session")[1] if session is not None else np.eye(4)))
        self.eval()

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        q = q.to(torch.float64)
        if self.in_tracker:
            return self.model(q, self.tool, self.base)
        return self.model(q, self.tool, None)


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
    module = ExportedModel(cal, target=target, session=session)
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
