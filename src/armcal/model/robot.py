"""Robot descriptions: the DH table of an arm, its joint limits and nominal tool and base frames.

A robot file is TOML with lengths in **mm** and angles in **degrees**::

    name = "ur5e"
    convention = "standard"        # or "modified" (Craig)
    [[joint]]                      # one per joint, base to flange
    a = 0.0
    alpha = 90.0
    d = 162.5
    theta = 0.0                    # joint zero offset: θ_i = q_i + theta
    min = -360.0
    max = 360.0
    # beta = 0.0                   # optional Hayati rotation about y
    # type = "prismatic"           # optional (default "revolute"): a linear joint, see below
    [tool]                         # optional nominal flange → target
    xyz = [0.0, 0.0, 109.0]
    rpy = [0.0, 0.0, 0.0]          # fixed-axis roll, pitch, yaw (deg)
    [base]                         # optional nominal measurement frame → robot base

A robot read from a URDF (``load_robot("arm.urdf")``, :mod:`armcal.model.urdf`) has
``convention = "urdf"``: its ``[[joint]]`` tables hold each joint's origin (``xyz`` mm, ``rpy``
deg), ``axis``, ``offset`` and the URDF's names, and the file keeps ``base_link``, ``tip_link``
and the URDF text (``urdf_source``) it came from, so a model directory's robot.toml round-trips
and the calibrated URDF can be written back.

A file holds one ``[[joint]]`` table per joint, base to flange: any number from
:data:`MIN_JOINTS` to :data:`MAX_JOINTS` (six for the usual industrial arm, seven for a Panda,
an iiwa, or an arm on a linear track). A joint is revolute unless it says
``type = "prismatic"``: then its joint variable is a length in **mm** added to ``d``
(``d_i = q_i + d``, so ``d`` is the joint's zero offset and ``theta`` a fixed angle), and its
``min`` / ``max`` are in **mm** too; a revolute joint's variable and limits are angles
(deg in files, rad inside). Either DH convention takes both kinds.

:class:`Robot` converts to the internal units (mm, rad) on request: :meth:`Robot.dh_table`.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import numpy as np
import torch

from armcal.errors import ArmcalError, RobotFileError
from armcal.geometry.kinematics import CONVENTIONS, forward_kinematics
from armcal.geometry.rotations import matrix_to_rpy, pose_from_xyz_rpy
from armcal.model.urdf import OriginJoint, UrdfSource, origin_joint_rows, origin_joints_from_rows, read_urdf_chain, source_lines, urdf_table, with_urdf_table

__all__ = ["Joint", "Frame", "Robot", "load_robot", "builtin_robots", "robot_to_toml", "save_robot"]

_JOINT_KEYS = {"a", "alpha", "d", "theta", "beta", "min", "max", "type"}
JOINT_TYPES = ("revolute", "prismatic")
MIN_JOINTS = 2
MAX_JOINTS = 12
"""How many ``[[joint]]`` tables a robot file may hold (a chain of 2 to 12 joints)."""


@dataclass(frozen=True)
class Joint:
    """One DH row in file units: lengths mm, angles deg; limits deg (revolute) or mm (prismatic).

    ``type`` is ``"revolute"`` (the joint variable turns ``theta``) or ``"prismatic"`` (the
    joint variable, in mm, slides ``d``)."""

    a: float
    alpha: float
    d: float
    theta: float = 0.0
    beta: float = 0.0
    min: float = -360.0
    max: float = 360.0
    type: str = "revolute"

    @property
    def prismatic(self) -> bool:
        return self.type == "prismatic"


@dataclass(frozen=True)
class Frame:
    """A rigid frame in file units: translation ``xyz`` (mm), fixed-axis ``rpy`` (deg)."""

    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """(4, 4) float64 pose, mm."""
        return pose_from_xyz_rpy(torch.tensor(self.xyz, dtype=torch.float64), torch.tensor(np.radians(self.rpy), dtype=torch.float64)).numpy()

    @classmethod
    def from_matrix(cls, T) -> "Frame":
        T = torch.as_tensor(np.asarray(T, dtype=np.float64))
        rpy = np.degrees(matrix_to_rpy(T[:3, :3]).numpy())
        return cls(tuple(float(v) for v in T[:3, 3].numpy()), tuple(float(v) for v in rpy))

    def is_identity(self) -> bool:
        return all(v == 0.0 for v in self.xyz + self.rpy)


@dataclass(frozen=True)
class Robot:
    """A serial arm: DH table (file units), convention, nominal tool and base frames.

    ``convention = "urdf"``: ``joints`` are :class:`~armcal.model.urdf.OriginJoint` (origins and
    axes) and ``urdf`` says where they came from; :meth:`dh_table` is then the (n, 13) table of
    :mod:`armcal.geometry.urdf_kinematics`."""

    name: str
    joints: tuple[Joint | OriginJoint, ...]
    convention: str = "standard"
    tool: Frame = field(default_factory=Frame)
    base: Frame = field(default_factory=Frame)
    configuration: str | None = None  # configuration-flag family (armcal.model.configuration): "staubli", "ur"
    home: tuple[float, ...] | None = None  # home pose (deg); None: zeros
    urdf: UrdfSource | None = None  # convention "urdf": the chain's end links and the URDF text

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def prismatic(self) -> tuple[bool, ...] | None:
        """Per joint, whether it is prismatic; None when every joint is revolute (the form the
        kinematics take: None keeps the all-revolute arithmetic as it always was)."""
        flags = tuple(j.prismatic for j in self.joints)
        return flags if any(flags) else None

    def require_revolute(self, what: str) -> None:
        """Raise one line where ``what`` does not take this robot's prismatic joint (the URDF
        parameterisation's identification; every DH path takes one)."""
        if self.prismatic is not None:
            k = ", ".join(str(i + 1) for i, f in enumerate(self.prismatic) if f)
            raise ArmcalError(f"robot {self.name}: {what} does not take a prismatic joint yet (joint {k})")

    def require_dh(self, what: str) -> None:
        """Raise one line where ``what`` takes a DH table only and this robot is in the URDF
        parameterisation (calibrate, evaluate, predict, report and export take both)."""
        if self.convention == "urdf":
            raise ArmcalError(f"robot {self.name}: {what} takes a DH robot, not one read from a URDF yet; calibrate, evaluate, predict and export take "
                              "the URDF (for a simulation, simulate the matching built-in or DH robot file and calibrate its data with the URDF)")

    def joint_unit(self, i: int) -> str:
        """The internal unit of joint ``i`` (0-based): ``"rad"`` or ``"mm"``."""
        return "mm" if self.joints[i].prismatic else "rad"

    def dh_table(self, dtype=torch.float64) -> torch.Tensor:
        """(n, 5) kinematic table in internal units, columns :data:`DH_COLUMNS` (mm / rad); for
        ``convention = "urdf"`` the (n, 13) table of :data:`~armcal.geometry.urdf_kinematics.URDF_COLUMNS`."""
        if self.convention == "urdf":
            return urdf_table(self.joints, dtype)
        rows = [[j.a, math.radians(j.alpha), j.d, math.radians(j.theta), math.radians(j.beta)] for j in self.joints]
        return torch.tensor(rows, dtype=dtype)

    def with_dh_table(self, dh) -> "Robot":
        """Copy with the kinematic table replaced by ``dh`` (n, 5) in internal units (mm / rad)."""
        if self.convention == "urdf":
            return replace(self, joints=with_urdf_table(self.joints, dh))
        dh = np.asarray(dh.detach().cpu().numpy() if isinstance(dh, torch.Tensor) else dh, dtype=np.float64)
        joints = tuple(
            replace(j, a=float(r[0]), alpha=math.degrees(r[1]), d=float(r[2]), theta=math.degrees(r[3]), beta=math.degrees(r[4]))
            for j, r in zip(self.joints, dh)
        )
        return replace(self, joints=joints)

    def limits(self) -> np.ndarray:
        """(n, 2) joint limits in internal units: **rad** (revolute), **mm** (prismatic)."""
        return np.array([[j.min, j.max] if j.prismatic else np.radians([j.min, j.max]) for j in self.joints], dtype=np.float64)

    def home_joints(self) -> np.ndarray:
        """(n,) home pose in internal units, rad (revolute) or mm (prismatic); zeros where the
        file gives none."""
        if self.home is None:
            return np.zeros(self.n_joints)
        return np.array([h if j.prismatic else math.radians(h) for h, j in zip(self.home, self.joints)], dtype=np.float64)

    def tool_matrix(self) -> np.ndarray:
        return self.tool.matrix()

    def base_matrix(self) -> np.ndarray:
        return self.base.matrix()

    def fk(self, q, base=True, tool=True) -> torch.Tensor:
        """Nominal ``T_meas_target`` (mm) for joints ``q`` (..., n): rad (revolute), mm (prismatic)."""
        q = torch.as_tensor(np.asarray(q, dtype=np.float64)) if not isinstance(q, torch.Tensor) else q
        return forward_kinematics(
            q,
            self.dh_table(),
            self.convention,
            base=torch.as_tensor(self.base_matrix()) if base else None,
            tool=torch.as_tensor(self.tool_matrix()) if tool else None,
            prismatic=self.prismatic,
        )

    def parallel_links(self, tol_deg: float = 5.0) -> list[int]:
        """Indices i (0-based) of links whose twist α is within ``tol_deg`` of 0° or 180°:
        the axes they join are (nearly) parallel and plain DH is ill-conditioned there."""
        out = []
        if self.convention == "urdf":  # each origin's six parameters: no Hayati beta to add
            return out
        for i, j in enumerate(self.joints[:-1]):
            r = abs(((j.alpha + 90.0) % 180.0) - 90.0)
            if r < tol_deg:
                out.append(i)
        return out


def builtin_robots() -> list[str]:
    """Names of the robots shipped with armcal."""
    return sorted(p.name[:-5] for p in resources.files("armcal.model").joinpath("robots").iterdir() if p.name.endswith(".toml"))


def _frame_from(table, where: str) -> Frame:
    if table is None:
        return Frame()
    if not isinstance(table, dict):
        raise RobotFileError(f"{where}: expected a table with xyz and rpy, found {type(table).__name__}")
    unknown = set(table) - {"xyz", "rpy"}
    if unknown:
        raise RobotFileError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; expected xyz (mm) and rpy (deg)")
    vals = []
    for key in ("xyz", "rpy"):
        v = table.get(key, [0.0, 0.0, 0.0])
        if not isinstance(v, list) or len(v) != 3 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
            raise RobotFileError(f"{where}.{key}: expected three finite numbers, found {v!r}")
        vals.append(tuple(float(x) for x in v))
    return Frame(*vals)


def parse_robot(text: str, source: str = "<robot>") -> Robot:
    """Robot from the text of a robot file; raises :class:`RobotFileError` with the reason."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RobotFileError(f"{source}: not valid TOML ({exc})") from None
    convention = doc.get("convention", "standard")
    extra = _URDF_KEYS if convention == "urdf" else set()
    unknown = set(doc) - {"name", "convention", "configuration", "home", "joint", "tool", "base"} - extra
    if unknown:
        raise RobotFileError(f"{source}: unknown key(s) {', '.join(sorted(unknown))}; expected name, convention, configuration, home, [[joint]], [tool], [base]"
                             + (", base_link, tip_link, urdf_source" if extra else ""))
    if convention not in CONVENTIONS + ("urdf",):
        raise RobotFileError(f"{source}: convention must be one of {', '.join(CONVENTIONS)} or urdf, found {convention!r}")
    rows = doc.get("joint")
    if not isinstance(rows, list) or not MIN_JOINTS <= len(rows) <= MAX_JOINTS:
        n = len(rows) if isinstance(rows, list) else 0
        raise RobotFileError(f"{source}: expected {MIN_JOINTS} to {MAX_JOINTS} [[joint]] tables (one per joint, base to flange), found {n}")
    if convention == "urdf":
        return _finish(doc, origin_joints_from_rows(rows, source), source, _urdf_source(doc, source))
    joints = []
    for i, row in enumerate(rows, start=1):
        if not isinstance(row, dict):
            raise RobotFileError(f"{source}: joint {i}: expected a [[joint]] table with a, alpha, d (mm / deg), found {row!r}")
        bad = set(row) - _JOINT_KEYS
        if bad:
            raise RobotFileError(f"{source}: joint {i}: unknown key(s) {', '.join(sorted(bad))}; expected {', '.join(sorted(_JOINT_KEYS))}")
        for key in ("a", "alpha", "d"):
            if key not in row:
                raise RobotFileError(f"{source}: joint {i}: missing '{key}' (a and d in mm, alpha in deg)")
        kind = row.get("type", "revolute")
        if kind not in JOINT_TYPES:
            raise RobotFileError(f"{source}: joint {i}: type must be \"revolute\" or \"prismatic\", found {kind!r}")
        vals = {}
        for key, v in row.items():
            if key == "type":
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise RobotFileError(f"{source}: joint {i}: '{key}' must be a finite number, found {v!r}")
            vals[key] = float(v)
        if kind == "prismatic" and ("min" not in vals or "max" not in vals):
            raise RobotFileError(f"{source}: joint {i}: a prismatic joint needs its stroke: min and max in mm (its joint variable slides d)")
        j = Joint(**vals, type=kind)
        if j.min >= j.max:
            raise RobotFileError(f"{source}: joint {i}: min ({j.min}) must be below max ({j.max}) ({'mm' if j.prismatic else 'degrees'})")
        joints.append(j)
    return _finish(doc, tuple(joints), source)


_URDF_KEYS = {"base_link", "tip_link", "urdf_source"}


def _urdf_source(doc: dict, source: str) -> UrdfSource:
    names = []
    for key in ("base_link", "tip_link"):
        v = doc.get(key)
        if not isinstance(v, str) or not v:
            raise RobotFileError(f"{source}: a convention = \"urdf\" robot file needs {key} (the URDF link name), found {v!r}")
        names.append(v)
    text = doc.get("urdf_source")
    if text is not None and not isinstance(text, str):
        raise RobotFileError(f"{source}: urdf_source must be the URDF text (a string), found {type(text).__name__}")
    return UrdfSource(*names, text)


def _finish(doc: dict, joints: tuple, source: str, urdf: UrdfSource | None = None) -> Robot:
    """The robot of a parsed file: its joints, then the keys every convention shares."""
    convention = doc.get("convention", "standard")
    name = doc.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise RobotFileError(f"{source}: name must be a non-empty string")
    configuration = doc.get("configuration")
    if configuration is not None and (not isinstance(configuration, str) or not configuration):
        raise RobotFileError(f"{source}: configuration must be a non-empty string (e.g. \"staubli\" or \"ur\"), found {configuration!r}")
    if configuration is not None:
        from armcal.model.configuration import FAMILIES

        if configuration not in FAMILIES:
            raise RobotFileError(f"{source}: configuration {configuration!r} is not a family armcal knows ({', '.join(FAMILIES)}); "
                                 "leave the key out for another arm (no named configurations: the solution nearest home)")
    if configuration is not None and (len(joints) != 6 or any(j.prismatic for j in joints)):
        raise RobotFileError(f"{source}: configuration {configuration!r} names the configurations of a six-axis revolute arm, but this robot has "
                             f"{len(joints)} joints{' (one prismatic)' if any(j.prismatic for j in joints) else ''}; leave the key out")
    home = doc.get("home")
    if home is not None:
        if not isinstance(home, list) or len(home) != len(joints) or not all(not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in home):
            raise RobotFileError(f"{source}: home must be a list of {len(joints)} joint values (one per [[joint]]; deg, mm for a prismatic joint), found {home!r}")
        home = tuple(float(v) for v in home)
    return Robot(
        name=name,
        joints=tuple(joints),
        convention=convention,
        tool=_frame_from(doc.get("tool"), f"{source}: [tool]"),
        base=_frame_from(doc.get("base"), f"{source}: [base]"),
        configuration=configuration,
        home=home,
        urdf=urdf,
    )


def load_robot(spec: str | Path | Robot, base_link: str | None = None, tip_link: str | None = None) -> Robot:
    """A robot from a built-in name, a robot file, a URDF (``.urdf``: the chain from ``base_link``
    to ``tip_link``, see :mod:`armcal.model.urdf`), or a model directory (its ``robot.toml``)."""
    if isinstance(spec, Robot):
        return spec
    s = str(spec)
    if s.lower().endswith(".urdf"):
        chain = read_urdf_chain(s, base_link, tip_link)
        return Robot(name=chain.name, joints=chain.joints, convention="urdf", urdf=chain.source)
    if base_link is not None or tip_link is not None:
        raise RobotFileError(f"--base-link and --tip-link pick the chain of a URDF (.urdf), but the robot is {s!r}")
    if s in builtin_robots():
        text = resources.files("armcal.model").joinpath("robots", f"{s}.toml").read_text()
        return parse_robot(text, s)
    path = Path(s)
    if path.is_dir():
        path = path / "robot.toml"
    if not path.is_file():
        raise RobotFileError(f"robot {s!r} is neither a built-in robot ({', '.join(builtin_robots())}) nor a robot file or model directory")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise RobotFileError(f"{path}: cannot read the robot file ({exc})") from None
    return parse_robot(text, str(path))


def _fmt(x: float) -> str:
    r = repr(float(x))
    return "0.0" if r == "-0.0" else r


def robot_to_toml(robot: Robot, header: str | None = None) -> str:
    """The robot file text of ``robot`` (round-trips through :func:`parse_robot` exactly)."""
    lines = []
    if header:
        lines += [f"# {ln}" for ln in header.splitlines()]
    lines += [f"name = {json.dumps(robot.name)}", f'convention = "{robot.convention}"']
    if robot.configuration is not None:
        lines.append(f"configuration = {json.dumps(robot.configuration)}")
    if robot.home is not None:
        lines.append("home = [" + ", ".join(_fmt(v) for v in robot.home) + "]")
    if robot.convention == "urdf":
        lines += source_lines(robot.urdf) if robot.urdf is not None else []
        lines += origin_joint_rows(robot.joints, _fmt)
    for j in robot.joints if robot.convention != "urdf" else ():
        lines += ["", "[[joint]]"] + (['type = "prismatic"'] if j.prismatic else [])
        lines += [f"a = {_fmt(j.a)}", f"alpha = {_fmt(j.alpha)}", f"d = {_fmt(j.d)}", f"theta = {_fmt(j.theta)}"]
        if j.beta != 0.0:
            lines.append(f"beta = {_fmt(j.beta)}")
        lines += [f"min = {_fmt(j.min)}", f"max = {_fmt(j.max)}"]
    for key in ("tool", "base"):
        fr: Frame = getattr(robot, key)
        if not fr.is_identity():
            lines += ["", f"[{key}]", "xyz = [" + ", ".join(_fmt(v) for v in fr.xyz) + "]", "rpy = [" + ", ".join(_fmt(v) for v in fr.rpy) + "]"]
    return "\n".join(lines) + "\n"


def save_robot(robot: Robot, path: str | Path, header: str | None = None) -> None:
    Path(path).write_text(robot_to_toml(robot, header))


def robot_table(robot: Robot) -> str:
    """Human-readable DH table (mm / deg) for ``armcal robots show``."""
    if robot.convention == "urdf":
        return _origin_table(robot)
    linear = robot.prismatic is not None
    out = [f"{robot.name}  ({robot.convention} DH; lengths mm, angles deg" + ("; P: prismatic joint, limits mm" if linear else "") + ")"]
    out.append(f"{'joint':>5} {'a':>11} {'alpha':>10} {'d':>11} {'theta':>10} {'beta':>9} {'min':>8} {'max':>8}")
    for i, j in enumerate(robot.joints, start=1):
        tag = f"{i}{'P' if j.prismatic else ''}" if linear else str(i)
        out.append(f"{tag:>5} {j.a:>11.4f} {j.alpha:>10.4f} {j.d:>11.4f} {j.theta:>10.4f} {j.beta:>9.4f} {j.min:>8.1f} {j.max:>8.1f}")
    for key in ("tool", "base"):
        fr = getattr(robot, key)
        out.append(f"{key:>5}: xyz = [{', '.join(f'{v:.4f}' for v in fr.xyz)}] mm, rpy = [{', '.join(f'{v:.4f}' for v in fr.rpy)}] deg")
    return "\n".join(out)



def _origin_table(robot: Robot) -> str:
    """:func:`robot_table` of a URDF chain: each joint's origin, axis and offset."""
    src = robot.urdf
    out = [f"{robot.name}  (URDF joint origins{f' {src.base_link} → {src.tip_link}' if src else ''}; xyz mm, rpy deg, offset deg (mm: prismatic))"]
    out.append(f"{'joint':<22} {'x':>9} {'y':>9} {'z':>9} {'roll':>8} {'pitch':>8} {'yaw':>8}  {'axis':<18} {'offset':>7} {'min':>8} {'max':>8}")
    for j in robot.joints:
        axis = "[" + ", ".join(f"{v:.3g}" for v in j.axis) + "]"
        out.append(f"{j.name[:22]:<22} {j.xyz[0]:>9.3f} {j.xyz[1]:>9.3f} {j.xyz[2]:>9.3f} {j.rpy[0]:>8.3f} {j.rpy[1]:>8.3f} {j.rpy[2]:>8.3f}  {axis:<18} "
                   f"{j.offset:>7.3f} {j.min:>8.1f} {j.max:>8.1f}")
    for key in ("tool", "base"):
        fr = getattr(robot, key)
        out.append(f"{key:>5}: xyz = [{', '.join(f'{v:.4f}' for v in fr.xyz)}] mm, rpy = [{', '.join(f'{v:.4f}' for v in fr.rpy)}] deg")
    return "\n".join(out)
