"""Robots read from a URDF: the chain from a base link to a tip link, in the URDF parameterisation.

:func:`read_urdf_chain` reads the file through `yourdfpy <https://github.com/clemense/yourdfpy>`_
(the ``urdf`` extra: ``pip install 'armcal[urdf]'``), walks the joints from ``base_link`` to
``tip_link`` and folds every fixed joint into its neighbour: the fixed joints before a moving joint
into that joint's origin (``O = F_1·…·F_k·O_joint``), those after the last moving joint (a flange,
``tool0``) into the last row (:func:`~armcal.geometry.urdf_kinematics.fold_tail`), so the chain's
last frame is the tip link. Each moving joint becomes an :class:`OriginJoint`: its origin (xyz mm,
rpy deg), axis, zero offset and limits, with the URDF's joint and link names.

Joint kinds: ``revolute`` and ``prismatic`` as they are; ``continuous`` is revolute with the range
±360° (a robot file's default); ``floating``, ``planar`` and mimic joints are refused (armcal
calibrates a serial chain whose joints the controller reports one by one).

A robot file holds this form with ``convention = "urdf"`` (:func:`origin_joints_from_rows`,
:func:`origin_joint_rows`), and keeps the URDF text it came from (``urdf_source``), so that
:func:`calibrated_urdf` writes the same document back with the calibrated joint origins: the same
links, joints, meshes and everything else, so a ROS user swaps one file.
"""

from __future__ import annotations

import io
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from armcal.errors import RobotFileError
from armcal.geometry.rotations import matrix_to_rpy, rpy_to_matrix
from armcal.geometry.urdf_kinematics import URDF_COLUMNS, fold_tail

__all__ = ["OriginJoint", "UrdfChain", "UrdfSource", "read_urdf_chain", "urdf_table", "with_urdf_table", "origin_joints_from_rows",
           "origin_joint_rows", "calibrated_urdf", "minimal_urdf", "URDF_EXTRA"]

URDF_EXTRA = "reading a URDF needs the yourdfpy package: pip install 'armcal[urdf]'"
_ROW_KEYS = {"name", "parent", "child", "xyz", "rpy", "axis", "point", "offset", "min", "max", "type"}
_CONTINUOUS_DEG = 360.0  # the range a continuous joint takes (a robot file's default limits)


@dataclass(frozen=True)
class OriginJoint:
    """One joint of a URDF chain in file units: origin ``xyz`` (mm) and fixed-axis ``rpy`` (deg) in
    the parent link's frame (fixed joints before it folded in), unit ``axis`` in its child frame,
    ``point`` on that axis (mm; non-zero only where a fixed tip frame was folded in), zero
    ``offset`` (deg; mm for a prismatic joint), limits (deg / mm), and the URDF's names."""

    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset: float = 0.0
    min: float = -360.0
    max: float = 360.0
    type: str = "revolute"

    @property
    def prismatic(self) -> bool:
        return self.type == "prismatic"


@dataclass(frozen=True)
class UrdfSource:
    """Where a URDF robot came from: the chain's end links and the URDF text (None where the robot
    file holds the chain alone)."""

    base_link: str
    tip_link: str
    text: str | None = None


@dataclass(frozen=True)
class UrdfChain:
    """What :func:`read_urdf_chain` returns: the robot name, the joints, and the source."""

    name: str
    joints: tuple[OriginJoint, ...]
    source: UrdfSource


# ----------------------------------------------------------------------------------------------
# Reading


def _load(text: str, where: str):
    try:
        import yourdfpy
    except ImportError:
        raise RobotFileError(f"{where}: {URDF_EXTRA}") from None
    try:
        return yourdfpy.URDF.load(io.BytesIO(text.encode("utf-8")), build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # yourdfpy raises whatever lxml or its parser raises
        raise RobotFileError(f"{where}: not a readable URDF ({type(exc).__name__}: {exc})") from None


def _origin(joint) -> np.ndarray:
    """The joint's origin (4, 4) in mm."""
    T = np.eye(4) if joint.origin is None else np.array(joint.origin, dtype=np.float64)
    T[:3, 3] *= 1000.0
    return T


def _leaves(links: list[str], children: dict[str, list]) -> list[str]:
    return [ln for ln in links if not children.get(ln)]


def _path(by_child: dict, base: str, tip: str) -> list:
    """The joints from ``base`` to ``tip``, base first; None where ``tip`` does not hang below ``base``."""
    out, link = [], tip
    while link != base:
        j = by_child.get(link)
        if j is None:
            return None
        out.append(j)
        link = j.parent
    return out[::-1]


def _subtree(children: dict, base: str) -> list[str]:
    out, todo = [], [base]
    while todo:
        ln = todo.pop()
        out.append(ln)
        todo += [j.child for j in children.get(ln, [])]
    return out


def read_urdf_chain(path, base_link: str | None = None, tip_link: str | None = None, *, text: str | None = None) -> UrdfChain:
    """The chain from ``base_link`` (default the URDF's root link) to ``tip_link`` of a URDF file
    (or of ``text``), its fixed joints folded in. Raises :class:`RobotFileError` with one line
    naming what is wrong: a missing file, an unknown link, a tree whose tip is ambiguous (naming
    the candidate tips), a joint kind armcal does not calibrate."""
    where = str(path)
    if text is None:
        p = Path(path)
        if not p.is_file():
            raise RobotFileError(f"{where}: no such URDF file")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise RobotFileError(f"{where}: cannot read the URDF ({exc})") from None
    urdf = _load(text, where)
    robot = urdf.robot
    links = [ln.name for ln in robot.links]
    by_child = {j.child: j for j in robot.joints}
    children: dict[str, list] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j)
    roots = [ln for ln in links if ln not in by_child]
    for name, what in ((base_link, "--base-link"), (tip_link, "--tip-link")):
        if name is not None and name not in links:
            raise RobotFileError(f"{where}: {what} {name!r} is not a link of this URDF; its links: {', '.join(links)}")
    base = base_link if base_link is not None else (roots[0] if roots else None)
    if base is None:
        raise RobotFileError(f"{where}: the URDF has no root link (every link is some joint's child)")
    if tip_link is None:
        below = _subtree(children, base)
        tips = [ln for ln in _leaves(below, children) if any(j.type != "fixed" for j in _path(by_child, base, ln))]
        if not tips:
            raise RobotFileError(f"{where}: no moving joint below link {base!r}; name the chain's root with --base-link")
        if len(tips) > 1:
            raise RobotFileError(f"{where}: the URDF is a tree with {len(tips)} tips below {base!r} ({', '.join(tips)}); name the chain's end with --tip-link")
        tip_link = tips[0]
    path_joints = _path(by_child, base, tip_link)
    if path_joints is None:
        raise RobotFileError(f"{where}: link {tip_link!r} does not hang below {base!r}; pick --base-link above --tip-link")
    joints, pending, parent = [], np.eye(4), base
    for j in path_joints:
        if j.type == "fixed":
            pending = pending @ _origin(j)
            continue
        if j.type not in ("revolute", "continuous", "prismatic"):
            raise RobotFileError(f"{where}: joint {j.name!r} is {j.type}: armcal calibrates chains of revolute, continuous and prismatic joints; "
                                 "pick --base-link and --tip-link around it")
        if j.mimic is not None:
            raise RobotFileError(f"{where}: joint {j.name!r} mimics {j.mimic.joint!r}: a mimic joint is no joint of its own; pick --tip-link before it")
        axis = np.array([1.0, 0.0, 0.0] if j.axis is None else j.axis, dtype=np.float64)
        if not np.isfinite(axis).all() or np.linalg.norm(axis) < 1e-9:
            raise RobotFileError(f"{where}: joint {j.name!r} has axis {axis.tolist()}: expected a non-zero direction")
        lo, hi = _limits(j, where)
        joints.append(dict(name=j.name, parent=parent, child=j.child, origin=pending @ _origin(j), axis=axis / np.linalg.norm(axis),
                           point=np.zeros(3), min=lo, max=hi, type="prismatic" if j.type == "prismatic" else "revolute"))
        pending, parent = np.eye(4), j.child
    if not joints:
        raise RobotFileError(f"{where}: no moving joint between {base!r} and {tip_link!r}")
    if not np.allclose(pending, np.eye(4), atol=0.0):
        last = joints[-1]
        last["origin"], last["axis"], point = fold_tail(last["origin"], last["axis"], pending)
        last["point"] = np.zeros(3) if last["type"] == "prismatic" else np.where(np.abs(point) < 1e-9, 0.0, point)  # rounding of a pure rotation: none
        axis = np.where(np.abs(last["axis"]) < 1e-12, 0.0, last["axis"])
        last["axis"] = axis / np.linalg.norm(axis)
    out = tuple(_origin_joint(d) for d in joints)
    return UrdfChain(name=robot.name or Path(where).stem, joints=out, source=UrdfSource(base, tip_link, text))


def _limits(j, where: str) -> tuple[float, float]:
    """(min, max) in file units (deg, mm) of a URDF joint (rad, m)."""
    if j.type == "continuous":
        return -_CONTINUOUS_DEG, _CONTINUOUS_DEG
    lim = j.limit
    if lim is None or lim.lower is None or lim.upper is None:
        if j.type == "prismatic":
            raise RobotFileError(f"{where}: prismatic joint {j.name!r} has no <limit lower upper>: armcal needs its stroke (m in the URDF)")
        return -_CONTINUOUS_DEG, _CONTINUOUS_DEG
    lo, hi = float(lim.lower), float(lim.upper)
    lo, hi = (lo * 1000.0, hi * 1000.0) if j.type == "prismatic" else (math.degrees(lo), math.degrees(hi))
    if not lo < hi:
        raise RobotFileError(f"{where}: joint {j.name!r}: limit lower ({lim.lower}) must be below upper ({lim.upper})")
    return lo, hi


def _origin_joint(d: dict) -> OriginJoint:
    T = d["origin"]
    rpy = np.degrees(matrix_to_rpy(torch.as_tensor(T[:3, :3])).numpy())
    return OriginJoint(name=d["name"], parent=d["parent"], child=d["child"], xyz=_tuple(T[:3, 3]), rpy=_tuple(rpy), axis=_tuple(d["axis"]),
                       point=_tuple(d["point"]), offset=0.0, min=float(d["min"]), max=float(d["max"]), type=d["type"])


def _tuple(v) -> tuple[float, float, float]:
    return tuple(0.0 if x == 0.0 else float(x) for x in v)


# ----------------------------------------------------------------------------------------------
# The kinematic table


def urdf_table(joints, dtype=torch.float64) -> torch.Tensor:
    """(n, 13) table in internal units (mm, rad), columns :data:`URDF_COLUMNS`."""
    rows = []
    for j in joints:
        off = j.offset if j.prismatic else math.radians(j.offset)
        rows.append([*j.xyz, *(math.radians(v) for v in j.rpy), off, *j.axis, *j.point])
    return torch.tensor(rows, dtype=dtype)


def with_urdf_table(joints, table) -> tuple[OriginJoint, ...]:
    """The joints with origins and offsets replaced by ``table`` (n, 13) in internal units."""
    t = np.asarray(table.detach().cpu().numpy() if isinstance(table, torch.Tensor) else table, dtype=np.float64)
    return tuple(
        replace(j, xyz=_tuple(r[:3]), rpy=_tuple(np.degrees(r[3:6])), offset=float(r[6]) if j.prismatic else math.degrees(r[6]))
        for j, r in zip(joints, t)
    )


# ----------------------------------------------------------------------------------------------
# Robot files (convention = "urdf")


def _vector(row: dict, key: str, where: str, default=None) -> tuple[float, float, float]:
    v = row.get(key, default)
    if v is None:
        raise RobotFileError(f"{where}: missing '{key}' (three numbers)")
    if not isinstance(v, list) or len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise RobotFileError(f"{where}.{key}: expected three finite numbers, found {v!r}")
    return tuple(float(x) for x in v)


def origin_joints_from_rows(rows: list, source: str) -> tuple[OriginJoint, ...]:
    """The ``[[joint]]`` tables of a ``convention = "urdf"`` robot file (xyz mm, rpy deg, axis,
    optional point mm, offset deg or mm, min / max, name / parent / child, type)."""
    out = []
    for i, row in enumerate(rows, start=1):
        where = f"{source}: joint {i}"
        if not isinstance(row, dict):
            raise RobotFileError(f"{where}: expected a [[joint]] table with xyz (mm), rpy (deg) and axis, found {row!r}")
        bad = set(row) - _ROW_KEYS
        if bad:
            raise RobotFileError(f"{where}: unknown key(s) {', '.join(sorted(bad))} for convention \"urdf\"; expected {', '.join(sorted(_ROW_KEYS))}")
        kind = row.get("type", "revolute")
        if kind not in ("revolute", "prismatic"):
            raise RobotFileError(f"{where}: type must be \"revolute\" or \"prismatic\", found {kind!r}")
        names = {}
        for key, default in (("name", f"joint_{i}"), ("parent", f"link_{i - 1}"), ("child", f"link_{i}")):
            v = row.get(key, default)
            if not isinstance(v, str) or not v:
                raise RobotFileError(f"{where}: '{key}' must be a non-empty string (a URDF name), found {v!r}")
            names[key] = v
        axis = np.array(_vector(row, "axis", where, [0.0, 0.0, 1.0]))
        if np.linalg.norm(axis) < 1e-9:
            raise RobotFileError(f"{where}: axis must be a non-zero direction, found {axis.tolist()}")
        nums = {}
        for key, default in (("offset", 0.0), ("min", -360.0), ("max", 360.0)):
            v = row.get(key, default)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise RobotFileError(f"{where}: '{key}' must be a finite number, found {v!r}")
            nums[key] = float(v)
        if kind == "prismatic" and ("min" not in row or "max" not in row):
            raise RobotFileError(f"{where}: a prismatic joint needs its stroke: min and max in mm")
        if nums["min"] >= nums["max"]:
            raise RobotFileError(f"{where}: min ({nums['min']}) must be below max ({nums['max']})")
        out.append(OriginJoint(**names, xyz=_vector(row, "xyz", where), rpy=_vector(row, "rpy", where, [0.0, 0.0, 0.0]),
                               axis=_tuple(axis / np.linalg.norm(axis)), point=_vector(row, "point", where, [0.0, 0.0, 0.0]), type=kind, **nums))
    return tuple(out)


def origin_joint_rows(joints, fmt) -> list[str]:
    """The ``[[joint]]`` lines of a ``convention = "urdf"`` robot file (``fmt`` writes a float)."""
    import json

    lines = []
    vec = lambda v: "[" + ", ".join(fmt(x) for x in v) + "]"  # noqa: E731
    for j in joints:
        lines += ["", "[[joint]]", f"name = {json.dumps(j.name)}", f"parent = {json.dumps(j.parent)}", f"child = {json.dumps(j.child)}"]
        lines += (['type = "prismatic"'] if j.prismatic else []) + [f"xyz = {vec(j.xyz)}", f"rpy = {vec(j.rpy)}", f"axis = {vec(j.axis)}"]
        if any(v != 0.0 for v in j.point):
            lines.append(f"point = {vec(j.point)}")
        lines += [f"offset = {fmt(j.offset)}", f"min = {fmt(j.min)}", f"max = {fmt(j.max)}"]
    return lines


def source_lines(source: UrdfSource) -> list[str]:
    """The top-level keys of a URDF robot file: its end links and the URDF text (a TOML
    multi-line literal string, or a JSON-quoted one where the text holds ``'''``)."""
    import json

    lines = [f"base_link = {json.dumps(source.base_link)}", f"tip_link = {json.dumps(source.tip_link)}"]
    if source.text is not None:
        lit = "'''\n" + source.text + "'''" if "'''" not in source.text and "\r" not in source.text else json.dumps(source.text)
        lines.append(f"urdf_source = {lit}")
    return lines


# ----------------------------------------------------------------------------------------------
# Writing the calibrated URDF


def _num(x: float) -> str:
    r = repr(float(x))
    return "0" if r in ("0.0", "-0.0") else r


def _axis_motion(axis: np.ndarray, value: float, prismatic: bool) -> np.ndarray:
    M = np.eye(4)
    if prismatic:
        M[:3, 3] = axis * value
        return M
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    M[:3, :3] = np.eye(3) + math.sin(value) * K + (1.0 - math.cos(value)) * (K @ K)
    return M


def _origin_of(j: OriginJoint) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rpy_to_matrix(torch.tensor(np.radians(j.rpy), dtype=torch.float64)).numpy()
    T[:3, 3] = j.xyz
    return T


def calibrated_joint_origins(joints, source: UrdfSource) -> dict[str, np.ndarray]:
    """Joint name → the URDF origin (4, 4, mm) that reproduces the calibrated chain ``joints``
    with the source's fixed joints and axes as they are: ``O_urdf = P⁻¹·O·F⁻¹·M(a, offset)``,
    ``P`` the fixed joints folded in front of the joint, ``F`` those folded behind the last one,
    ``M`` the joint's own motion by its offset (URDF has no zero offset: it goes into the origin)."""
    urdf = _load(source.text, "the model's URDF source")
    by_child = {j.child: j for j in urdf.robot.joints}
    path = _path(by_child, source.base_link, source.tip_link)
    moving = [j for j in path or [] if j.type != "fixed"]
    if path is None or [j.name for j in moving] != [j.name for j in joints]:
        raise RobotFileError(f"the model's URDF source no longer holds the chain {source.base_link} → {source.tip_link} of joints {', '.join(j.name for j in joints)}")
    pre, out, pres = np.eye(4), {}, []
    for j in path:
        if j.type == "fixed":
            pre = pre @ _origin(j)
        else:
            pres.append(pre)
            pre = np.eye(4)
    tail = pre
    for k, (uj, j) in enumerate(zip(moving, joints)):
        O = _origin_of(j)
        if k == len(joints) - 1:
            O = O @ np.linalg.inv(tail)
        axis = np.array([1.0, 0.0, 0.0] if uj.axis is None else uj.axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        off = j.offset if j.prismatic else math.radians(j.offset)
        out[j.name] = np.linalg.inv(pres[k]) @ O @ _axis_motion(axis, off, j.prismatic)
    return out


def calibrated_urdf(joints, source: UrdfSource, note: str) -> str:
    """The source URDF with the chain's joint origins replaced by the calibrated ones (lengths m,
    rpy rad); every other element kept as it is. ``note`` goes into a comment at the top."""
    origins = calibrated_joint_origins(joints, source)
    parser = ET.XMLParser(target=ET.TreeBuilder(insert_comments=True))
    root = ET.fromstring(source.text, parser=parser)
    for el in root.iter("joint"):
        T = origins.get(el.get("name"))
        if T is None or el.find("parent") is None:  # a <joint> inside a <transmission> has no parent
            continue
        o = el.find("origin")
        if o is None:
            o = ET.SubElement(el, "origin")
        rpy = matrix_to_rpy(torch.as_tensor(T[:3, :3])).numpy()
        o.set("xyz", " ".join(_num(v / 1000.0) for v in T[:3, 3]))
        o.set("rpy", " ".join(_num(v) for v in rpy))
    comment = ET.Comment(f" {note} ")
    comment.tail = "\n  "
    root.insert(0, comment)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _origin_xml(T: np.ndarray) -> str:
    rpy = matrix_to_rpy(torch.as_tensor(T[:3, :3])).numpy()
    return f'<origin xyz="{" ".join(_num(v / 1000.0) for v in T[:3, 3])}" rpy="{" ".join(_num(v) for v in rpy)}"/>'


def minimal_urdf(name: str, joints, source: UrdfSource, note: str) -> str:
    """A URDF of the chain alone (a robot file without its URDF text): the joints with their
    names, links and calibrated origins (offsets folded in), and a fixed joint to the tip link
    where the last joint's axis does not pass through the tip frame's origin."""
    lines = ['<?xml version="1.0"?>', f"<!-- {note} -->", f'<robot name="{name}">', f'  <link name="{source.base_link}"/>']
    for j in joints:
        lines.append(f'  <link name="{j.child}"/>')
    last = joints[-1]
    tip_apart = source.tip_link != last.child
    if tip_apart:
        lines.append(f'  <link name="{source.tip_link}"/>')
    for j in joints:
        axis = np.array(j.axis)
        T = _origin_of(j)
        T[:3, 3] += T[:3, :3] @ np.array(j.point)  # the axis through the child frame's origin
        T = T @ _axis_motion(axis, j.offset if j.prismatic else math.radians(j.offset), j.prismatic)
        lo, hi = (j.min / 1000.0, j.max / 1000.0) if j.prismatic else (math.radians(j.min), math.radians(j.max))
        lines += [f'  <joint name="{j.name}" type="{j.type}">', f'    <parent link="{j.parent}"/>', f'    <child link="{j.child}"/>', f"    {_origin_xml(T)}",
                  f'    <axis xyz="{" ".join(_num(v) for v in axis)}"/>', f'    <limit lower="{_num(lo)}" upper="{_num(hi)}" effort="0" velocity="{_num(math.pi)}"/>', "  </joint>"]
    if tip_apart:
        F = np.eye(4)
        F[:3, 3] = -np.array(last.point)
        lines += [f'  <joint name="{last.child}-{source.tip_link}" type="fixed">', f'    <parent link="{last.child}"/>', f'    <child link="{source.tip_link}"/>',
                  f"    {_origin_xml(F)}", "  </joint>"]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"
