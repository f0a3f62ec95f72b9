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
  forward alone: inference needs nothing more). The scripted module is frozen and optimised for
  inference (:func:`torch.jit.freeze`), which keeps its numbers and removes per-call overhead.

Controller formats (geometric only; each file states how much of the model's accuracy it keeps,
:func:`accuracy_note`):

* :func:`to_ur_kinematics` — the ``ur_description`` kinematics file the UR ROS drivers read through
  ``kinematics_params`` (``kinematics:`` → ``shoulder … wrist_3`` with ``x, y, z`` m and
  ``roll, pitch, yaw`` rad, plus ``hash``). Each entry is a joint origin of
  :func:`ur_joint_origins`: the DH chain factored as ur_description factors it (each row's
  ``Tz(d_i)`` in front of its own ``Rz(q_i)``; for the nominal UR5e the file *is*
  ur_description's ``default_kinematics.yaml``), so every link frame, and with it the meshes and
  collision shapes, lies where the description puts it, and ``wrist_3_link`` *is* armcal's DH
  flange frame whenever the last row has no ``a``, ``alpha``, ``beta`` (a UR's). Frames:
  the file's chain starts at ``base_link_inertia`` — ur_description's ``base_link`` rotated by
  180° about z, the controller's ``base`` frame — which is armcal's robot base frame (DH frame 0),
  so ``T_base_flange(q) = Π Trans·RPY·Rz(q_i)`` with no further transform (``T_base_link_base =
  Rz(π)``). ur_description's ``wrist_3_link → flange → tool0`` rotations compose to the identity,
  so ``tool0`` is armcal's flange; the measured target is ``T_flange_target`` of the model (not in
  the file).
* :func:`dh_table_rows` / :func:`write_dh_table` — a CSV DH table (nominal, identified, delta,
  std of a, alpha, d, theta, beta per joint, mm / deg) to fill a controller's calibration screen.
"""

from __future__ import annotations

import copy
import csv
import hashlib
import io
import math
import re
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from armcal.geometry.kinematics import axis_rotation, axis_translation
from armcal._io import atomic_path
from armcal.errors import ArmcalError
from armcal.geometry.rotations import matrix_to_rpy

__all__ = [
    "to_urdf", "write_urdf", "urdf_joint_origins", "export_torchscript", "ExportedModel", "export_robot_toml", "export_model",
    "ur_joint_origins", "to_ur_kinematics", "write_ur_kinematics", "dh_table_rows", "write_dh_table", "accuracy_note",
    "stored_heldout", "FORMATS", "CONTROLLER_FORMATS",
]

FORMATS = ("urdf", "toml", "torchscript")  # what "all" writes
CONTROLLER_FORMATS = ("ur-kinematics", "dh-table")  # named explicitly (ur-kinematics is for UR arms only)
FILE_NAMES = {"urdf": "robot.urdf", "toml": "robot.toml", "torchscript": "model.pt"}
CONTROLLER_FILE_NAMES = {"ur-kinematics": "ur_kinematics.yaml", "dh-table": "dh_table.csv"}
UR_JOINTS = ("shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3")
DH_COLUMNS = ("a", "alpha", "d", "theta", "beta")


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
        return model.check_fitted().geometric_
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
            origins.append(prev @ axis_rotation(2, theta))
            prev = axis_translation(2, d) @ axis_translation(0, a) @ axis_rotation(0, alpha) @ axis_rotation(1, beta)
        return origins, prev
    if convention == "modified":
        prev = np.eye(4)
        for a, alpha, d, theta, beta in dh:
            origins.append(prev @ axis_rotation(0, alpha) @ axis_translation(0, a) @ axis_rotation(1, beta) @ axis_rotation(2, theta))
            prev = axis_translation(2, d)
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
        The URDF document (str). Joint limits are the robot's, in rad (m for a prismatic joint,
        whose ``joint_i`` is ``type="prismatic"``, its value armcal's q in m).
    """
    geo = _geometric(model)
    robot = geo.robot
    _, tool = _pick(geo.tools, target, "target")
    with_world = world or session is not None
    base = _pick(geo.bases, session, "session")[1] if with_world else None
    if robot.convention == "urdf":
        return _urdf_of_origins(geo, base, world_link)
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
        linear = robot.joints[i].prismatic  # slides along the same z the DH d lies on: the same origin, a translation instead of a turn
        lo, hi = (lim[i] / 1000.0) if linear else lim[i]  # URDF: m for a prismatic joint, rad for a revolute one
        lines += [
            f'  <joint name="joint_{i + 1}" type="{"prismatic" if linear else "revolute"}">',
            f'    <parent link="{parent}"/>',
            f'    <child link="{child}"/>',
            f"    {_origin(O)}",
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{_num(lo)}" upper="{_num(hi)}" effort="{_num(effort)}" velocity="{_num(velocity)}"/>',
            "  </joint>",
        ]
        parent = child
    for a, b, T in ((parent, "flange", flange), ("flange", tool_link, tool)):
        lines += [f'  <joint name="{a}-{b}" type="fixed">', f'    <parent link="{a}"/>', f'    <child link="{b}"/>', f"    {_origin(T)}", "  </joint>"]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def _urdf_of_origins(geo, base, world_link: str) -> str:
    """:func:`to_urdf` of a robot in the URDF parameterisation: the URDF it was read from with the
    calibrated joint origins (:func:`armcal.model.urdf.calibrated_urdf`: the same links, joints,
    meshes and limits; the joint offsets folded into the origins), plus ``world_link`` above the
    base link when ``base`` (a session's ``T_meas_base``, mm) is given. The measured target is not
    added: the tip link is the URDF's own."""
    from armcal.model.urdf import calibrated_urdf, minimal_urdf

    robot = geo.robot
    notes = f"armcal: calibrated joint origins of {robot.name} ({robot.urdf.base_link} -> {robot.urdf.tip_link}), lengths m, angles rad; geometry only: the residual networks are not in this file"
    if getattr(geo, "joints", None) is not None:
        notes += ", nor the identified joint-error model (gear harmonics / compliance), which moves the arm to q + dq(q)"
    text = calibrated_urdf(robot.joints, robot.urdf, notes) if robot.urdf.text is not None else minimal_urdf(robot.name, robot.joints, robot.urdf, notes)
    if base is None:
        return text
    close = text.rstrip().rfind("</robot>")
    base_link = robot.urdf.base_link
    world = [f'  <link name="{world_link}"/>', f'  <joint name="{world_link}-{base_link}" type="fixed">', f'    <parent link="{world_link}"/>',
             f'    <child link="{base_link}"/>', f"    {_origin(base)}", "  </joint>"]
    return text[:close] + "\n".join(world) + "\n</robot>\n"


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
# Controller formats (geometric only)


def _rms(rep) -> float | None:
    try:
        return float(rep["position_mm"]["rmse"])
    except (KeyError, TypeError, ValueError):
        return None


def accuracy_note(cal, heldout: dict | None = None) -> str:
    """One line: the position RMS error (mm) of the skeleton alone — what a geometric export
    keeps — beside the full model's, from the stored held-out scores (``model.json``'s
    ``heldout``, written by ``calibrate --test``) and/or the validation split (``validation_``);
    for a geometric model, its fit residual on the calibration data."""
    parts = []
    after = _rms((heldout or {}).get("after"))
    if after is not None:
        before = _rms(heldout.get("before"))
        name = Path(str(heldout.get("data", "?"))).name
        parts.append(f"held-out {name}: full model {after:.3f} mm RMS" + ("" if before is None else f" (uncalibrated {before:.3f} mm)"))
    val = getattr(cal, "validation_", None) or {}
    skel, full = _rms(val.get("skeleton")), _rms(val.get("networks"))
    if skel is not None and full is not None:
        if (cal.kept_ or {}).get("position") != "network":
            full = skel  # the networks were not kept for position: the model is its skeleton there
        parts.append(f"validation split (n={val.get('n', '?')}): skeleton alone {skel:.3f} mm RMS, full model {full:.3f} mm RMS")
    elif cal.networks_ is None and cal.identification_ is not None:
        parts.append(f"geometric model: the export keeps its accuracy (fit residual {cal.identification_.rms_position_mm:.3f} mm RMS)")
    if not parts:
        parts.append("no stored accuracy figures in this model")
    note = "geometry only: " + "; ".join(parts)
    if getattr(cal.geometric_, "joints", None) is not None:
        note += "; the identified joint-error model (gear harmonics / compliance) is not in the file"
    return note


def ur_joint_origins(dh, convention: str) -> tuple[list[np.ndarray], np.ndarray]:
    """The chain of :func:`urdf_joint_origins` factored as ur_description factors it: each row's
    ``Tz(d_i)`` (which commutes with ``Rz(q_i)``) sits in front of its own joint's rotation, so
    joint i's frame lies on axis i at the height of its link's ``d_i``. For standard DH,
    ``O_i = Tx(a_{i-1})·Rx(α_{i-1})·Ry(β_{i-1})·Tz(d_i)·Rz(θ_i)`` (``O_1 = Tz(d_1)·Rz(θ_1)``),
    and ``rest = Tx(a_n)·Rx(α_n)·Ry(β_n)`` the fixed transform (mm) from the last joint frame (UR:
    ``wrist_3_link``) to the DH flange, the identity on every UR. For the nominal UR5e this gives
    ur_description's ``default_kinematics.yaml`` (shoulder z = d1, wrist_1 (a3, 0, d4), wrist_2
    y = −d5, wrist_3 y = d6), so every link frame — and its meshes — sits where ur_description puts
    it, moved only by the identified deviations. Returns ``(origins, rest)``."""
    dh = np.asarray(dh.numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
    origins = []
    if convention == "standard":
        prev = np.eye(4)
        for a, alpha, d, theta, beta in dh:
            origins.append(prev @ axis_translation(2, d) @ axis_rotation(2, theta))
            prev = axis_translation(0, a) @ axis_rotation(0, alpha) @ axis_rotation(1, beta)
        return origins, prev
    if convention == "modified":
        for a, alpha, d, theta, beta in dh:
            origins.append(axis_rotation(0, alpha) @ axis_translation(0, a) @ axis_rotation(1, beta) @ axis_rotation(2, theta) @ axis_translation(2, d))
        return origins, np.eye(4)
    raise ArmcalError(f"unknown DH convention {convention!r}: expected standard or modified")


def _is_ur(cal) -> bool:
    """The model's arm is a UR: its configuration family is ``"ur"`` (the robot file's key, or a
    name ``ur<digit>…``, as :func:`armcal.model.configuration.configuration_family` reads it)."""
    from armcal.model.configuration import configuration_family

    robots = [cal.geometric_.robot]
    try:
        robots.append(cal.nominal_robot())
    except ArmcalError:
        pass
    return any(configuration_family(r) == "ur" for r in robots) and cal.geometric_.robot.n_joints == 6


def to_ur_kinematics(cal, heldout: dict | None = None) -> str:
    """The ``ur_description`` kinematics YAML of a fitted Calibrator's skeleton (see the module
    docstring for its frames): chaining ``Trans(x, y, z)·RPY(roll, pitch, yaw)·Rz(q_i)`` over
    ``shoulder … wrist_3`` from ``base_link_inertia`` (= armcal's robot base) gives armcal's
    ``T_base_flange(q)`` in m. Raises ArmcalError for a robot that is not a UR."""
    geo = cal.geometric_
    if not _is_ur(cal):
        raise ArmcalError(f"the ur-kinematics format is for Universal Robots arms; this model's robot {geo.robot.name!r} is not one (use --format urdf or dh-table)")
    robot = geo.robot
    if robot.convention == "urdf":
        raise ArmcalError(f"the ur-kinematics format factors a DH table; this model of {robot.name!r} is in the URDF parameterisation: use --format urdf (the calibrated URDF, the same names)")
    origins, rest = ur_joint_origins(robot.dh_table(), robot.convention)
    rows = []
    for name, O in zip(UR_JOINTS, origins):
        xyz = O[:3, 3] / 1000.0  # mm → m
        rpy = matrix_to_rpy(torch.as_tensor(O[:3, :3])).numpy()
        rows.append((name, dict(zip(("x", "y", "z", "roll", "pitch", "yaw"), (*xyz, *rpy)))))
    digest = hashlib.sha1(repr([sorted(v.items()) for _, v in rows]).encode()).hexdigest()[:20]
    fixed = "identity" if np.allclose(rest, np.eye(4), atol=1e-12) else f"T = {np.array2string(rest, precision=9, separator=',').replace(chr(10), '')} (mm)"
    lines = [
        f"# written by armcal: identified kinematics of {robot.name} ({robot.convention} DH) for ur_description's kinematics_params.",
        "# Chain Trans(x,y,z)·RPY(roll,pitch,yaw)·Rz(q_i) from base_link_inertia (= the controller's base = armcal's robot base,",
        "# base_link rotated 180° about z); lengths m, angles rad; joint values are armcal's q (DH theta folded in).",
        f"# wrist_3_link → armcal's DH flange: {fixed}; the measured target (T_flange_target) is not in this file.",
        f"# {accuracy_note(cal, heldout)}.",
        "kinematics:",
    ]
    for name, v in rows:
        lines.append(f"  {name}:")
        lines += [f"    {k}: {_num(x)}" for k, x in v.items()]
    lines.append(f'  hash: "calib_{digest}"')
    return "\n".join(lines) + "\n"


def write_ur_kinematics(cal, path, heldout: dict | None = None) -> Path:
    """Write :func:`to_ur_kinematics` to ``path`` atomically; returns the path."""
    text = to_ur_kinematics(cal, heldout)
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return path


def dh_table_rows(cal) -> list[dict]:
    """One row per joint and DH parameter: ``joint, parameter, unit, nominal, identified, delta,
    std`` (mm or deg; std from the identification's parameter table, empty where the parameter
    was held fixed or has no statistics). Nominal is :meth:`Calibrator.nominal_robot`'s table."""
    robot = cal.geometric_.robot
    if robot.convention == "urdf":
        raise ArmcalError(f"the dh-table format lists DH parameters; this model of {robot.name!r} is in the URDF parameterisation: use --format urdf or toml")
    ident = robot.dh_table().numpy()
    try:
        nominal = cal.nominal_robot().dh_table().numpy()
    except ArmcalError:
        nominal = np.full_like(ident, np.nan)
    stds = {}
    for p in getattr(cal.identification_, "parameters", None) or []:
        if p.group == "kinematics" and p.status == "identified" and p.std is not None:
            stds[p.name] = p.std
    rows = []
    for i in range(robot.n_joints):
        for c, name in enumerate(DH_COLUMNS):
            scale, unit = (1.0, "mm") if name in ("a", "d") else (180.0 / math.pi, "deg")
            nom, val = nominal[i, c] * scale, ident[i, c] * scale
            rows.append({"joint": i + 1, "parameter": name, "unit": unit, "nominal": nom, "identified": val, "delta": val - nom, "std": stds.get(f"{name}{i + 1}")})
    return rows


def write_dh_table(cal, path, heldout: dict | None = None) -> Path:
    """Write :func:`dh_table_rows` as CSV (``#`` comment header: robot, convention, accuracy kept)."""
    robot = cal.geometric_.robot
    buf = io.StringIO()
    buf.write(f"# armcal identified DH table of {robot.name} ({robot.convention} DH, Hayati beta on parallel links); lengths mm, angles deg\n")
    buf.write(f"# {accuracy_note(cal, heldout)}\n")
    fields_ = ("joint", "parameter", "unit", "nominal", "identified", "delta", "std")
    w = csv.DictWriter(buf, fieldnames=fields_, lineterminator="\n")
    w.writeheader()
    for r in dh_table_rows(cal):
        w.writerow({k: ("" if r[k] is None else (repr(float(r[k])) if isinstance(r[k], float) else r[k])) for k in fields_})
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(buf.getvalue())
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
        self.model = copy.deepcopy(cal.forward_module()).eval()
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
    cal.check_fitted()
    module = ExportedModel(cal, target=target, session=session)
    path = Path(path)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        scripted = torch.jit.freeze(torch.jit.script(module))  # constants folded: same numbers, less per-call work
        with atomic_path(path) as tmp:
            torch.jit.save(scripted, str(tmp))
    return path


def stored_heldout(model_dir) -> dict | None:
    """The ``heldout`` entry of a model directory's ``model.json`` (``calibrate --test``), or None."""
    from armcal.data.modelstore import read_model_dir

    heldout = read_model_dir(model_dir)[1].get("heldout")
    return heldout if isinstance(heldout, dict) else None


def export_model(model, out_dir, formats=FORMATS, *, target=None, session=None, heldout: dict | None = None) -> dict[str, Path]:
    """Write the chosen ``formats`` (of :data:`FORMATS` and :data:`CONTROLLER_FORMATS`) of a
    model into ``out_dir``.

    Files: ``robot.urdf`` (with a ``world`` link when ``session`` is given), ``robot.toml``,
    ``model.pt`` (TorchScript; tracker frame when ``session`` is given), ``ur_kinematics.yaml``
    and ``dh_table.csv``. ``heldout``: the stored held-out scores quoted in the controller files
    (read from ``model.json`` when ``model`` is a directory). Returns format → path.
    """
    from armcal.calibrator import Calibrator, load

    known = FORMATS + CONTROLLER_FORMATS
    bad = [f for f in formats if f not in known]
    if bad:
        raise ArmcalError(f"unknown export format(s) {', '.join(bad)}: expected {', '.join(known)} or all")
    if not isinstance(model, Calibrator):
        heldout = stored_heldout(model) if heldout is None else heldout
    cal = model if isinstance(model, Calibrator) else load(model)
    if "ur-kinematics" in formats:
        to_ur_kinematics(cal)  # refuse a non-UR model before writing anything
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    for f in formats:
        p = out / {**FILE_NAMES, **CONTROLLER_FILE_NAMES}[f]
        if f == "ur-kinematics":
            write_ur_kinematics(cal, p, heldout)
        elif f == "dh-table":
            write_dh_table(cal, p, heldout)
        elif f == "urdf":
            write_urdf(cal, p, target, session=session)
        elif f == "toml":
            export_robot_toml(cal, p, session=session, target=target)
        else:
            export_torchscript(cal, p, target=target, session=session)
        written[f] = p
    return written
