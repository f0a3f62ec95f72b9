"""The virtual robot: measurement campaigns of a simulated arm and laser tracker, with the truth.

:func:`simulate` draws commanded joints for a nominal :class:`~armcal.robot.Robot`, builds a
"true" arm from it (:class:`Truth`) and returns what a tracker would have measured
(:class:`~armcal.measurements.Measurements`) together with that truth, so tests and benchmarks
know the answer and the noise floor. It only *uses* the kinematics
(:func:`~armcal.kinematics.forward_kinematics`, :meth:`Robot.dh_table`,
:meth:`Robot.with_dh_table`), like any robot would; nothing here is calibration code.

Internal units: **mm**, **rad**, float64; forces in N, torques in **N·mm**, masses in kg,
gravity in m/s². The measured chain is the one of :mod:`armcal.kinematics`::

    T_meas_target = T_meas_base[session] · T_base_flange(q + δq(q)) · T_flange_target[target]

with ``T_base_flange`` from the *true* DH table, the true frames ``Truth.bases`` / ``Truth.tools``
(the ``tool`` / ``base`` written in the robot file are not used by the virtual robot: the true
frames replace them), and ``δq`` the non-geometric joint errors (compliance + gears) evaluated at
the commanded joints ``q``. The campaign's ``q`` is always the *commanded* q.

Joints are drawn uniformly in the robot's limits intersected with the working range
``[-180°, 180°]`` per joint (:data:`WORKING_RANGE_DEG`): the kinematics and every error model
below are 2π-periodic in each joint, so wider ranges only repeat the same poses. A prismatic
joint (q in mm) is drawn over its whole stroke.

Protocols
---------
``"paper"`` (section 3.4 of the paper): the true robot is the nominal with every length
(``a``, ``d``) ×1.005 (+0.5 % relative; zero lengths stay zero) and every angle (``alpha``,
``theta`` offset) +1.0° absolute; ``beta`` unchanged. No noise, no compliance, no gear errors;
base and tool are the nominal robot's own frames (identity for the built-in robots). One
session, one target, orientation included. The user splits the rows 6:1:1 themselves.

``"realistic"``: a laser-tracker campaign on a real arm.

* Geometry: every ``a``, ``d`` + N(0, 0.2 mm), every ``alpha``, ``theta`` + N(0, 0.03°), and a
  Hayati ``beta`` ~ N(0, 0.03°) on each nearly parallel link (:meth:`Robot.parallel_links`).
* Base (one per session): the tracker stands 2–4 m from the robot base origin (uniform), at
  arbitrary azimuth, within ±300 mm of its height; the robot base has an arbitrary yaw and a
  tilt (roll, pitch) uniform in ±3° relative to the tracker frame.
* Tool (one per target): a probe / T-Mac offset uniform in 100–150 mm along the flange z axis,
  a lateral offset of 1–5 mm in a random direction and a uniformly random orientation.
* Joint compliance: point masses ``2 kg + 30 kg/m · L_i`` at the middle of each link segment
  (the segment joining the points of consecutive joint axes that the DH frames define, the
  last one ending at the flange) plus a 2 kg payload at the flange; gravity 9.81 m/s² along
  −z of the robot base (on an arm with a prismatic joint, −z of its robot file's ``[base]``
  target frame, :func:`gravity_direction`); the gravity torque ``τ_j`` (N·mm) on each joint from those masses; the
  deflection ``δq_j = c_j · τ_j``. ``c_j`` (rad / N·mm) is chosen from a reference set of 512
  configurations so that the RMS displacement of a probe tip 125 mm out along the flange z
  axis due to joint j alone is ``[0, 0.10, 0.06, 0.01, 0.01, 0] mm × U(0.75, 1.25)``
  (mostly joints 2 and 3; joint 1 carries no gravity torque, joint 6 is kept stiff). The total
  gravity sag of the tip then measures 0.12–0.16 mm RMS over the workspace (seeds 0–7 of
  staubli_tx2_90l, ur10, ur5e; 1000 poses each).
* Gear errors: ``δq_j = Σ_{k=1,2} A_jk · sin(k · q_j + φ_jk)``, ``A_jk`` ~ U(0.003°, 0.01°),
  ``φ_jk`` ~ U(0, 2π).
* A prismatic joint (a linear track; :class:`LinearAxisErrors`) has no gear harmonics and no
  compliance (gravity is a constant force across a horizontal track). Instead, with the stroke
  position ``u = (q − c) / h`` (−1 … 1 over the stroke) and the modes ``m_k(u) = sin(k·π·(u + 1)/2)``,
  k = 1, 2 (zero at both ends of the stroke: straightness is read against the line through its
  ends, the angles against their mean, the rest is the geometry):

  - scale: ``δq = s · q``, ``s`` = ±U(50, 100) ppm — a rack or scale of steel (11.5 ppm/K) a few
    kelvin off its reference temperature, plus its cumulative pitch error;
  - straightness: the carriage moves off the axis by ``Σ_k S_jk · m_k(u)`` along two directions
    square to it (x, y of the joint-axis frame), ``S_j1`` = ±U(10, 30) µm, ``S_j2`` = ±U(3, 10) µm
    — an installed 2 m rail;
  - pitch, yaw, roll: the carriage turns by ``Σ_k A_jk · m_k(u)`` about the x, y and z (the
    axis) of the joint-axis frame, through the carriage's point on the axis, ``A_j1`` =
    ±U(2, 5)″, ``A_j2`` = ±U(0.5, 2)″ — the angular errors of a rolling guide.

  The arm downstream of the carriage moves with it: ``T_base_flange ← E(q) · T_base_flange``.
  A DH model with a prismatic joint, its ``scale`` / ``bow`` terms
  (:mod:`armcal.model.joint_errors`) and residual networks on the stroke position can represent
  every one of them.
* Tracker noise (the datasheet's MPE read as 2σ): per coordinate Gaussian with
  ``σ = (15 µm + 6 µm/m · ‖P_meas‖) / 2``, ``‖P_meas‖`` the distance from the tracker (the origin
  of the measurement frame); orientation ``R_meas = Exp(ω) · R_true`` with ``ω`` Gaussian,
  σ = 0.005° per axis (the 0.01° class read as 2σ). ``noise_spread = K`` (default 1) multiplies
  each point's position σ by ``K^u``, ``u ~ U(0, 1)`` per point (its own stream): points that the
  tracker measured up to K times worse (a probe tilted far off its axis, a long line of sight
  through moving air). ``u95 = True`` writes each point's ``u95_mm = 2.7955 σ``
  (:mod:`armcal.data.uncertainty`), the σ its noise was drawn with.

Measured sizes (1500 poses each, seeds 0–3, position RMSE; frames and DH fitted by a plain
``scipy.optimize.least_squares`` on positions and orientations, not armcal's identification):

==========================================  ===================  ===================
                                            staubli_tx2_90l      ur10
==========================================  ===================  ===================
nominal model, only base and tool fitted    0.84–1.65 mm         0.82–1.55 mm
full geometric fit (DH, beta, frames)       0.15–0.21 mm         0.13–0.19 mm
  gears alone, noise-free (seeds 0–1)       0.13–0.17 mm         0.12–0.16 mm
  compliance alone, noise-free (seeds 0–1)  0.09 mm              0.08–0.10 mm
tracker noise floor                         0.025–0.033 mm       0.024–0.033 mm
==========================================  ===================  ===================

The orientation left by a full geometric fit is ≈ 0.02°, the orientation noise floor 0.0085°.

Everything is seeded: each ingredient (geometry, non-geometric errors, bases, tools, joints,
noise) draws from its own stream ``np.random.default_rng([seed, stream])``, so the same seed
gives the same campaign and truth bit for bit, and e.g. the first session's base does not
depend on ``n`` or ``n_sessions``. :func:`play` with the campaign's seed reproduces it exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from armcal._io import atomic_path
from armcal.errors import ArmcalError, DataError, RobotFileError
from armcal.geometry.kinematics import forward_kinematics, joint_axis_frames
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET, Measurements
from armcal.data.uncertainty import U95_COLUMN, U95_PER_SIGMA
from armcal.geometry.metrics import error_report
from armcal.model.robot import Robot, load_robot, parse_robot, robot_to_toml
from armcal.geometry.rotations import make_pose, quat_to_matrix, rpy_to_matrix, so3_exp

__all__ = [
    "PROTOCOLS",
    "WORKING_RANGE_DEG",
    "TrackerNoise",
    "Truth",
    "simulate",
    "true_pose",
    "play",
    "noise_floor",
    "joint_range",
    "sample_joints",
    "paper_robot",
    "gravity_torque",
    "gear_error",
    "link_masses",
    "joint_error",
    "gravity_direction",
    "LinearAxisErrors",
    "linear_axis_motion",
    "save_truth",
    "load_truth",
    "truth_path_for",
]

PROTOCOLS = ("paper", "realistic")
WORKING_RANGE_DEG = 180.0
"""Joints are drawn in the robot's limits ∩ ``[-WORKING_RANGE_DEG, WORKING_RANGE_DEG]`` (deg)."""

TRUTH_KIND = "armcal-truth"
TRUTH_VERSION = 1

# --- magnitudes of the realistic protocol (documented in the module docstring) -------------
LENGTH_SIGMA_MM = 0.2
ANGLE_SIGMA_DEG = 0.03
BETA_SIGMA_DEG = 0.03
TRACKER_DISTANCE_MM = (2000.0, 4000.0)
TRACKER_HEIGHT_MM = 300.0
BASE_TILT_DEG = 3.0
TOOL_OFFSET_MM = (100.0, 150.0)
TOOL_LATERAL_MM = (1.0, 5.0)
LINK_MASS_KG = 2.0
LINK_DENSITY_KG_PER_M = 30.0
PAYLOAD_KG = 2.0
GRAVITY_M_S2 = 9.81
COMPLIANCE_TIP_RMS_MM = (0.0, 0.10, 0.06, 0.01, 0.01, 0.0)
"""Tip deflection (mm RMS) of each joint's compliance on a six-axis arm; :func:`compliance_profile` for others."""
COMPLIANCE_SCALE = (0.75, 1.25)
COMPLIANCE_REFERENCE_N = 512
GEAR_AMPLITUDE_DEG = (0.003, 0.01)
GEAR_HARMONICS = 2
LINEAR_SCALE_PPM = (50.0, 100.0)  # ± a steel rack a few K off its reference temperature, plus its cumulative pitch error
LINEAR_STRAIGHTNESS_MM = ((0.010, 0.030), (0.003, 0.010))  # modes k = 1, 2: an installed 2 m rail
LINEAR_ANGLE_ARCSEC = ((2.0, 5.0), (0.5, 2.0))  # modes k = 1, 2: pitch, yaw, roll of a rolling guide

# independent random streams of one seed
_S_GEOMETRY, _S_NONGEOMETRIC, _S_BASES, _S_TOOLS, _S_JOINTS, _S_NOISE, _S_LINEAR, _S_SPREAD = range(1, 9)  # _S_LINEAR: drawn only for prismatic joints


def compliance_profile(n: int) -> tuple[float, ...]:
    """Tip deflection (mm RMS) of each of n joints' compliance: :data:`COMPLIANCE_TIP_RMS_MM` for
    six joints; for another count the same shape — the first joint (about the vertical, no
    gravity torque) and the last stiff, the next two (shoulder, elbow) 0.10 and 0.06 mm, every
    joint between them 0.01 mm (a seven-axis arm: 0, 0.10, 0.06, 0.01, 0.01, 0.01, 0)."""
    if n == 6:
        return COMPLIANCE_TIP_RMS_MM
    inner = [0.10, 0.06] + [0.01] * max(n - 4, 0)
    return tuple([0.0] + inner[: max(n - 2, 0)] + [0.0])[:n]


def gravity_direction(robot: Robot) -> np.ndarray:
    """(3,) unit gravity in the robot base frame: −z of the base frame, or, for an arm with a
    prismatic joint whose robot file gives a ``[base]``, −z of the frame that ``[base]`` maps into
    (the cell's up: a track's DH frame 0 lies along the track, its z horizontal)."""
    if robot.prismatic is None or robot.base.is_identity():
        return np.array([0.0, 0.0, -1.0])
    return robot.base_matrix()[:3, :3].T @ np.array([0.0, 0.0, -1.0])


def _compliance_targets(robot: Robot) -> np.ndarray:
    """(n,) the tip deflection (mm RMS) each joint's compliance is set to: :func:`compliance_profile`
    of the joint count; with prismatic joints, that of the revolute joints on them in order, and
    none on a prismatic joint (an arm on a track keeps a six-axis arm's profile)."""
    if robot.prismatic is None:
        return np.asarray(compliance_profile(robot.n_joints))
    lin = np.asarray(robot.prismatic)
    out = np.zeros(robot.n_joints)
    out[~lin] = compliance_profile(int((~lin).sum()))
    return out


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), stream])


@dataclass(frozen=True)
class LinearAxisErrors:
    """The errors of one prismatic joint of the virtual robot (module docstring, realistic protocol).

    Attributes:
        joint: the joint (0-based).
        stroke: ``(c, h)`` the middle and half length of its stroke (mm).
        scale: ``s`` of ``δq = s · q`` (mm/mm).
        straightness_mm: (2, 2) ``S[direction, mode]``: off the axis along x, y of the joint-axis frame (mm).
        angle_rad: (3, 2) ``A[axis, mode]``: pitch, yaw, roll about x, y, z of the joint-axis frame (rad).
    """

    joint: int
    stroke: tuple[float, float]
    scale: float
    straightness_mm: np.ndarray
    angle_rad: np.ndarray

    def modes(self, q) -> np.ndarray:
        """(..., 2) ``m_k(u) = sin(k·π·(u + 1)/2)`` at the joint's values q (...,) mm."""
        u = (np.asarray(q, dtype=np.float64) - self.stroke[0]) / self.stroke[1]
        return np.sin(np.multiply.outer(u + 1.0, np.arange(1, 3)) * (math.pi / 2.0))

    def to_dict(self) -> dict:
        return {"joint": int(self.joint), "stroke_mm": [float(v) for v in self.stroke], "scale": float(self.scale),
                "straightness_mm": np.asarray(self.straightness_mm).tolist(), "angle_rad": np.asarray(self.angle_rad).tolist()}

    @classmethod
    def from_dict(cls, d, source: str, n: int) -> "LinearAxisErrors":
        if not isinstance(d, dict) or set(d) != {"joint", "stroke_mm", "scale", "straightness_mm", "angle_rad"}:
            raise ArmcalError(f"{source}: each 'linear_axes' entry must hold joint, stroke_mm, scale, straightness_mm and angle_rad, found {str(d)[:60]}")
        j = d["joint"]
        if isinstance(j, bool) or not isinstance(j, int) or not 0 <= j < n:
            raise ArmcalError(f"{source}: linear_axes joint must be a joint index 0…{n - 1}, found {j!r}")
        stroke = _array(d["stroke_mm"], (2,), "linear_axes.stroke_mm", source)
        return cls(j, (float(stroke[0]), float(stroke[1])), _number(d["scale"], "linear_axes.scale", source),
                   _array(d["straightness_mm"], (2, 2), "linear_axes.straightness_mm", source), _array(d["angle_rad"], (3, 2), "linear_axes.angle_rad", source))


def _linear_axis_errors(robot: Robot, rng: np.random.Generator) -> tuple[LinearAxisErrors, ...]:
    """The errors of each prismatic joint of ``robot`` (none for an all-revolute arm)."""
    out = []
    lim = robot.limits()
    for j in [i for i, f in enumerate(robot.prismatic or ()) if f]:
        sign = lambda shape: rng.choice([-1.0, 1.0], size=shape)  # noqa: E731
        scale = float(sign(()) * rng.uniform(*LINEAR_SCALE_PPM) * 1e-6)
        S = np.stack([rng.uniform(*LINEAR_STRAIGHTNESS_MM[k], size=2) for k in range(2)], axis=1) * sign((2, 2))
        A = np.stack([rng.uniform(*LINEAR_ANGLE_ARCSEC[k], size=3) for k in range(2)], axis=1) * sign((3, 2)) * (math.pi / (180.0 * 3600.0))
        out.append(LinearAxisErrors(j, (float(lim[j].mean()), float(0.5 * (lim[j, 1] - lim[j, 0]))), scale, S, A))
    return tuple(out)


def linear_axis_motion(truth: "Truth", q, links: np.ndarray) -> np.ndarray:
    """(N, 4, 4) the rigid motion ``E(q)`` (base frame, mm) that the straightness and angular
    errors of the truth's linear axes give the arm downstream of them, from the true chain's
    cumulative link frames ``links`` (N, n, 4, 4) at the joints where the arm sits (q (N, n)):
    a turn through the carriage's point on the axis, then the offset square to the axis."""
    q = np.asarray(q, dtype=np.float64)
    E = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
    axes = joint_axis_frames(torch.as_tensor(links), truth.robot.convention).numpy()
    dh = truth.robot.dh_table().numpy()
    for ax in sorted(truth.linear_axes, key=lambda a: -a.joint):  # the joint nearest the flange first: E = E_1 · E_2 · …
        A = axes[:, ax.joint]
        m = ax.modes(q[:, ax.joint])  # (N, 2)
        c = A[:, :3, 3] + ((dh[ax.joint, 2] + q[:, ax.joint])[:, None] * A[:, :3, 2] if truth.robot.convention == "standard" else 0.0)
        w = np.einsum("nia,ak,nk->ni", A[:, :3, :3], ax.angle_rad, m)  # rotation vector, base frame
        off = np.einsum("nia,ak,nk->ni", A[:, :3, :2], ax.straightness_mm, m)
        R = so3_exp(torch.as_tensor(w)).numpy()
        Ej = np.broadcast_to(np.eye(4), (len(q), 4, 4)).copy()
        Ej[:, :3, :3] = R
        Ej[:, :3, 3] = c - np.einsum("nij,nj->ni", R, c) + off
        E = Ej @ E
    return E


@dataclass(frozen=True)
class TrackerNoise:
    """Laser-tracker noise model (1σ values).

    Attributes:
        position_mm: constant part of the per-coordinate position σ (mm).
        position_mm_per_m: distance-proportional part of that σ (mm per metre from the tracker).
        orientation_rad: per-axis σ of the rotation-vector orientation noise (rad).
    """

    position_mm: float = 0.0
    position_mm_per_m: float = 0.0
    orientation_rad: float = 0.0

    @classmethod
    def laser_tracker(cls) -> "TrackerNoise":
        """``σ = (15 µm + 6 µm/m · distance) / 2`` per coordinate, 0.005° per orientation axis."""
        return cls(position_mm=0.015 / 2.0, position_mm_per_m=0.006 / 2.0, orientation_rad=math.radians(0.01 / 2.0))

    def position_sigma(self, distance_mm) -> np.ndarray:
        """Per-coordinate σ (mm) at ``distance_mm`` (...,) from the tracker (mm)."""
        return self.position_mm + self.position_mm_per_m * np.asarray(distance_mm, dtype=np.float64) / 1000.0


@dataclass(eq=False)
class Truth:
    """What the virtual robot really is: the answer a calibration should find.

    Attributes:
        protocol: ``"paper"`` or ``"realistic"``.
        seed: the seed of :func:`simulate`.
        nominal: name of the nominal robot it was built from.
        robot: the true :class:`Robot` (true DH table, Hayati ``beta`` where used, the nominal's
            convention; its ``tool`` / ``base`` fields are the nominal's and are not used).
        bases: ``T_meas_base`` (4, 4) mm per session label.
        tools: ``T_flange_target`` (4, 4) mm per target label.
        compliance: (n,) joint compliance ``c_j`` in rad / (N·mm), n the robot's joints.
        link_masses: (n + 1,) kg: links 1–n (at their segment middles) and the payload at the flange.
        gravity: (3,) gravity vector in the robot base frame, m/s².
        gear_amplitude: (n, 2) ``A_jk`` of the gear-error harmonics k = 1, 2 (rad).
        gear_phase: (n, 2) ``φ_jk`` (rad).
        noise: the tracker noise model.
        orientation: whether the campaign measures orientation.
        linear_axes: the errors of each prismatic joint (:class:`LinearAxisErrors`; realistic
            protocol), empty for an arm of revolute joints.
        nominal_robot: the nominal :class:`Robot` itself (its robot-file text in the truth file,
            ``nominal_toml``), so that a robot from a robot file, not only a built-in one, is
            known to what plays the truth later (the ISO 9283 cube test commands its nominal
            kinematics); None in truth files written before it was kept (built-in names only).
    """

    protocol: str
    seed: int
    nominal: str
    robot: Robot
    bases: dict[str, np.ndarray]
    tools: dict[str, np.ndarray]
    compliance: np.ndarray = field(default_factory=lambda: np.zeros(6))
    link_masses: np.ndarray = field(default_factory=lambda: np.zeros(7))
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    gear_amplitude: np.ndarray = field(default_factory=lambda: np.zeros((6, GEAR_HARMONICS)))
    gear_phase: np.ndarray = field(default_factory=lambda: np.zeros((6, GEAR_HARMONICS)))
    noise: TrackerNoise = field(default_factory=TrackerNoise)
    orientation: bool = True
    nominal_robot: Robot | None = None
    linear_axes: tuple = ()

    @property
    def sessions(self) -> list[str]:
        return list(self.bases)

    @property
    def targets(self) -> list[str]:
        return list(self.tools)

    def to_dict(self) -> dict:
        """JSON-safe dict (lists of floats; the robot as its robot-file text)."""
        return {
            "kind": TRUTH_KIND,
            "version": TRUTH_VERSION,
            "protocol": self.protocol,
            "seed": int(self.seed),
            "nominal": self.nominal,
            "robot_toml": robot_to_toml(self.robot),
            "bases_mm": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in self.bases.items()},
            "tools_mm": {k: np.asarray(v, dtype=np.float64).tolist() for k, v in self.tools.items()},
            "compliance_rad_per_Nmm": np.asarray(self.compliance, dtype=np.float64).tolist(),
            "link_masses_kg": np.asarray(self.link_masses, dtype=np.float64).tolist(),
            "gravity_m_s2": np.asarray(self.gravity, dtype=np.float64).tolist(),
            "gear_amplitude_rad": np.asarray(self.gear_amplitude, dtype=np.float64).tolist(),
            "gear_phase_rad": np.asarray(self.gear_phase, dtype=np.float64).tolist(),
            "noise": {
                "position_mm": float(self.noise.position_mm),
                "position_mm_per_m": float(self.noise.position_mm_per_m),
                "orientation_rad": float(self.noise.orientation_rad),
            },
            "orientation": bool(self.orientation),
            **({} if self.nominal_robot is None else {"nominal_toml": robot_to_toml(self.nominal_robot)}),
            **({"linear_axes": [a.to_dict() for a in self.linear_axes]} if self.linear_axes else {}),
        }

    @classmethod
    def from_dict(cls, d, source: str = "<truth>") -> "Truth":
        """Inverse of :meth:`to_dict`; raises :class:`ArmcalError` naming what is wrong."""
        if not isinstance(d, dict) or d.get("kind") != TRUTH_KIND:
            found = d.get("kind") if isinstance(d, dict) else type(d).__name__
            raise ArmcalError(f"{source}: not an armcal truth file (kind {found!r}, expected {TRUTH_KIND!r}); pass the .truth.json written by armcal simulate")
        if d.get("version") != TRUTH_VERSION:
            raise ArmcalError(f"{source}: truth file version {d.get('version')!r} is not supported (expected {TRUTH_VERSION}); re-run armcal simulate")
        missing = [k for k in _TRUTH_KEYS if k not in d]
        if missing:
            raise ArmcalError(f"{source}: truth file lacks {', '.join(missing)}; re-run armcal simulate")
        if d["protocol"] not in PROTOCOLS:
            raise ArmcalError(f"{source}: protocol must be one of {', '.join(PROTOCOLS)}, found {d['protocol']!r}")
        try:
            robot = parse_robot(d["robot_toml"], f"{source}: robot_toml")
        except (RobotFileError, AttributeError, TypeError) as exc:
            raise ArmcalError(f"{source}: the true robot cannot be read ({exc})") from None
        nominal_robot = None
        if d.get("nominal_toml") is not None:
            try:
                nominal_robot = parse_robot(d["nominal_toml"], f"{source}: nominal_toml")
            except (RobotFileError, AttributeError, TypeError) as exc:
                raise ArmcalError(f"{source}: the nominal robot cannot be read ({exc})") from None
        n = robot.n_joints
        noise = d["noise"]
        if not isinstance(noise, dict) or set(noise) != {"position_mm", "position_mm_per_m", "orientation_rad"}:
            raise ArmcalError(f"{source}: 'noise' must hold position_mm, position_mm_per_m and orientation_rad, found {noise!r}")
        return cls(
            protocol=d["protocol"],
            seed=int(_number(d["seed"], "seed", source)),
            nominal=str(d["nominal"]),
            robot=robot,
            bases=_frames(d["bases_mm"], "bases_mm", source),
            tools=_frames(d["tools_mm"], "tools_mm", source),
            compliance=_array(d["compliance_rad_per_Nmm"], (n,), "compliance_rad_per_Nmm", source),
            link_masses=_array(d["link_masses_kg"], (n + 1,), "link_masses_kg", source),
            gravity=_array(d["gravity_m_s2"], (3,), "gravity_m_s2", source),
            gear_amplitude=_array(d["gear_amplitude_rad"], (n, GEAR_HARMONICS), "gear_amplitude_rad", source),
            gear_phase=_array(d["gear_phase_rad"], (n, GEAR_HARMONICS), "gear_phase_rad", source),
            noise=TrackerNoise(**{k: _number(v, f"noise.{k}", source) for k, v in noise.items()}),
            orientation=bool(d["orientation"]),
            nominal_robot=nominal_robot,
            linear_axes=_linear_axes(d.get("linear_axes", []), source, robot),
        )


def _linear_axes(v, source: str, robot: Robot) -> tuple:
    if not isinstance(v, list):
        raise ArmcalError(f"{source}: 'linear_axes' must be a list of the prismatic joints' errors, found {str(v)[:60]}")
    axes = tuple(LinearAxisErrors.from_dict(d, source, robot.n_joints) for d in v)
    if any(not robot.joints[a.joint].prismatic for a in axes):
        raise ArmcalError(f"{source}: 'linear_axes' names a joint that is not prismatic in the true robot")
    return axes


_TRUTH_KEYS = (
    "protocol", "seed", "nominal", "robot_toml", "bases_mm", "tools_mm", "compliance_rad_per_Nmm", "link_masses_kg",
    "gravity_m_s2", "gear_amplitude_rad", "gear_phase_rad", "noise", "orientation",
)


def _number(v, key: str, source: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ArmcalError(f"{source}: '{key}' must be a finite number, found {v!r}")
    return float(v)


def _array(v, shape: tuple, key: str, source: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise ArmcalError(f"{source}: '{key}' must be finite numbers of shape {shape}, found {str(v)[:60]}")
    return a


def _frames(v, key: str, source: str) -> dict[str, np.ndarray]:
    if not isinstance(v, dict) or not v:
        raise ArmcalError(f"{source}: '{key}' must map labels to 4x4 poses, found {str(v)[:60]}")
    out = {}
    for name, T in v.items():
        T = _array(T, (4, 4), f"{key}.{name}", source)
        R = T[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-9) or np.linalg.det(R) < 0 or not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
            raise ArmcalError(f"{source}: '{key}.{name}' is not a rigid pose (rotation not orthonormal or last row not 0 0 0 1)")
        out[str(name)] = T
    return out


# --- truth file ------------------------------------------------------------------------------


def truth_path_for(out_path) -> Path:
    """The truth side file of a measurement file: ``data.csv`` → ``data.truth.json``."""
    return Path(out_path).with_suffix(".truth.json")


def save_truth(truth: Truth, path) -> Path:
    """Write ``truth`` as JSON to ``path`` (atomically); returns the path."""
    path = Path(path)
    text = json.dumps(truth.to_dict(), indent=1)
    with atomic_path(path) as tmp:
        tmp.write_text(text + "\n")
    return path


def load_truth(path) -> Truth:
    """Read a truth file written by :func:`save_truth`; :class:`ArmcalError` if it is not one."""
    path = Path(path)
    if not path.is_file():
        raise ArmcalError(f"truth file {path} not found; pass the .truth.json that armcal simulate wrote beside the measurements")
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArmcalError(f"{path}: not a readable truth file ({str(exc).splitlines()[0]}); re-run armcal simulate") from None
    return Truth.from_dict(d, str(path))


# --- joints ----------------------------------------------------------------------------------


def joint_range(robot: Robot) -> np.ndarray:
    """(n, 2) rad: the robot's joint limits ∩ ``±WORKING_RANGE_DEG``; a prismatic joint's whole stroke (mm)."""
    lim = robot.limits()
    w = math.radians(WORKING_RANGE_DEG)
    out = np.stack([np.maximum(lim[:, 0], -w), np.minimum(lim[:, 1], w)], axis=1)
    if robot.prismatic is not None:
        lin = np.asarray(robot.prismatic)
        out[lin] = lim[lin]
    return out


def sample_joints(robot: Robot, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, n_joints) joint values (rad; mm for a prismatic joint) uniform in :func:`joint_range`."""
    r = joint_range(robot)
    return r[:, 0] + (r[:, 1] - r[:, 0]) * rng.random((n, robot.n_joints))


# --- the true robot --------------------------------------------------------------------------


def paper_robot(robot: Robot) -> Robot:
    """Section 3.4 of the paper: lengths ×1.005, ``alpha`` and ``theta`` +1.0° (file units, exact)."""
    joints = tuple(replace(j, a=j.a * 1.005, d=j.d * 1.005, alpha=j.alpha + 1.0, theta=j.theta + 1.0) for j in robot.joints)
    return replace(robot, joints=joints)


def _realistic_robot(robot: Robot, rng: np.random.Generator) -> Robot:
    dh = robot.dh_table().numpy().copy()
    n = len(dh)
    dh[:, 0] += rng.normal(0.0, LENGTH_SIGMA_MM, n)
    dh[:, 1] += rng.normal(0.0, math.radians(ANGLE_SIGMA_DEG), n)
    dh[:, 2] += rng.normal(0.0, LENGTH_SIGMA_MM, n)
    dh[:, 3] += rng.normal(0.0, math.radians(ANGLE_SIGMA_DEG), n)
    beta = rng.normal(0.0, math.radians(BETA_SIGMA_DEG), n)
    for i in robot.parallel_links():
        dh[i, 4] += beta[i]
    return robot.with_dh_table(dh)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)  # uniform on SO(3) once normalised (w, x, y, z)
    return quat_to_matrix(torch.as_tensor(q)).numpy()


def _random_base(rng: np.random.Generator) -> np.ndarray:
    """``T_meas_base`` (mm): the robot base seen from a tracker 2–4 m away."""
    r = rng.uniform(*TRACKER_DISTANCE_MM)
    h = rng.uniform(-TRACKER_HEIGHT_MM, TRACKER_HEIGHT_MM)
    az = rng.uniform(-math.pi, math.pi)
    rho = math.sqrt(r * r - h * h)
    t = np.array([rho * math.cos(az), rho * math.sin(az), h])
    tilt = math.radians(BASE_TILT_DEG)
    rpy = np.array([rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), rng.uniform(-math.pi, math.pi)])
    return make_pose(rpy_to_matrix(torch.as_tensor(rpy)), torch.as_tensor(t)).numpy()


def _random_tool(rng: np.random.Generator) -> np.ndarray:
    """``T_flange_target`` (mm): a probe 100–150 mm out along z, 1–5 mm aside, any orientation."""
    z = rng.uniform(*TOOL_OFFSET_MM)
    lat = rng.uniform(*TOOL_LATERAL_MM)
    ang = rng.uniform(-math.pi, math.pi)
    T = np.eye(4)
    T[:3, :3] = _random_rotation(rng)
    T[:3, 3] = [lat * math.cos(ang), lat * math.sin(ang), z]
    return T


# --- non-geometric errors --------------------------------------------------------------------


def _axes_and_points(q, dh, convention: str, prismatic=None):
    """Joint-axis origins ``o`` (..., n, 3), directions ``z`` (..., n, 3) and the skeleton points
    (..., n + 1, 3) — the n axis origins and the flange — in the robot base frame (mm)."""
    q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    dh = torch.as_tensor(np.asarray(dh, dtype=np.float64))
    T, F = forward_kinematics(q, dh, convention, return_links=True, prismatic=prismatic)  # F: (..., n, 4, 4)
    A = joint_axis_frames(F, convention)
    o = A[..., :3, 3]
    z = A[..., :3, 2]
    pts = torch.cat([o, T[..., None, :3, 3]], dim=-2)
    return o.numpy(), z.numpy(), pts.numpy()


def link_masses(robot: Robot) -> np.ndarray:
    """(n + 1,) kg: ``2 kg + 30 kg/m · L_i`` per link segment, then the 2 kg payload."""
    _, _, pts = _axes_and_points(np.zeros(robot.n_joints), robot.dh_table(), robot.convention, robot.prismatic)
    lengths_m = np.linalg.norm(np.diff(pts, axis=0), axis=-1) / 1000.0
    return np.concatenate([LINK_MASS_KG + LINK_DENSITY_KG_PER_M * lengths_m, [PAYLOAD_KG]])


def gravity_torque(q, dh, convention: str, masses, gravity, prismatic=None) -> np.ndarray:
    """Gravity torque on each joint (N·mm) of point masses on the links.

    Mass i (i = 1..n) sits at the middle of link i's segment (from joint i's axis origin to joint
    i+1's, the last to the flange); mass n + 1 (the payload) at the flange. Joint j carries the
    masses j..n+1: ``τ_j = z_j · Σ_{k≥j} (p_k − o_j) × m_k g`` — the generalised force of gravity,
    ``−∂V/∂q_j`` with ``V = −Σ m_k g·p_k``.

    Args:
        q: (..., n) joint angles (rad).
        dh: (n, 5) DH table (mm / rad).
        convention: ``"standard"`` or ``"modified"``.
        masses: (n + 1,) kg.
        gravity: (3,) m/s² in the robot base frame.
        prismatic: None (every joint revolute) or n bools; a prismatic joint (q in mm) carries
            the force ``z_j · Σ_{k≥j} m_k g`` (N) instead of a torque.
    Returns:
        (..., n) torques in N·mm (N on a prismatic joint).
    """
    o, z, pts = _axes_and_points(q, dh, convention, prismatic)
    m = np.asarray(masses, dtype=np.float64)
    p = np.concatenate([0.5 * (pts[..., :-1, :] + pts[..., 1:, :]), pts[..., -1:, :]], axis=-2)  # (..., 7, 3)
    f = m[:, None] * np.asarray(gravity, dtype=np.float64)  # (7, 3) N
    n = o.shape[-2]
    tau = np.empty(o.shape[:-1])
    for j in range(n):
        r = p[..., j:, :] - o[..., j : j + 1, :]
        moment = np.cross(r, f[j:]).sum(axis=-2) if prismatic is None or not prismatic[j] else np.broadcast_to(f[j:].sum(axis=0), r.shape[:-2] + (3,))
        tau[..., j] = (moment * z[..., j, :]).sum(-1)
    return tau


def gear_error(q, amplitude, phase) -> np.ndarray:
    """Low-harmonic gear error ``δq_j = Σ_k A_jk sin(k q_j + φ_jk)`` (rad) for q (..., n) rad."""
    q = np.asarray(q, dtype=np.float64)
    A = np.asarray(amplitude, dtype=np.float64)
    phi = np.asarray(phase, dtype=np.float64)
    k = np.arange(1, A.shape[-1] + 1)
    return (A * np.sin(q[..., :, None] * k + phi)).sum(-1)


def joint_error(truth: Truth, q) -> np.ndarray:
    """(..., n) rad: ``δq(q) = c ⊙ τ(q) + gear(q)`` at the commanded joints; the arm sits at q + δq.
    A prismatic joint's (mm): its scale error ``s · q`` (:class:`LinearAxisErrors`)."""
    q = np.asarray(q, dtype=np.float64)
    dq = gear_error(q, truth.gear_amplitude, truth.gear_phase)
    if np.any(truth.compliance != 0.0):
        tau = gravity_torque(q, truth.robot.dh_table(), truth.robot.convention, truth.link_masses, truth.gravity, truth.robot.prismatic)
        dq = dq + truth.compliance * tau
    for ax in truth.linear_axes:
        dq[..., ax.joint] += ax.scale * q[..., ax.joint]
    return dq


def _tip_lever(q, dh, convention: str, tip_mm: float, prismatic=None) -> np.ndarray:
    """(..., n) mm: how far a point ``tip_mm`` out along the flange z axis moves per radian of
    each joint, ``‖z_j × (p − o_j)‖`` (per mm of a prismatic joint: 1)."""
    q = torch.as_tensor(np.asarray(q, dtype=np.float64))
    tool = torch.eye(4, dtype=torch.float64)
    tool[2, 3] = tip_mm
    tip = forward_kinematics(q, torch.as_tensor(np.asarray(dh, dtype=np.float64)), convention, tool=tool, prismatic=prismatic)[..., :3, 3].numpy()
    o, z, _ = _axes_and_points(q, dh, convention, prismatic)
    lever = np.linalg.norm(np.cross(z, tip[..., None, :] - o), axis=-1)
    if prismatic is not None:
        lever[..., np.asarray(prismatic)] = 1.0
    return lever


def _choose_compliance(robot: Robot, masses, gravity, rng: np.random.Generator) -> np.ndarray:
    q = sample_joints(robot, COMPLIANCE_REFERENCE_N, rng)
    dh = robot.dh_table()
    tau = gravity_torque(q, dh, robot.convention, masses, gravity, robot.prismatic)
    lever = _tip_lever(q, dh, robot.convention, float(np.mean(TOOL_OFFSET_MM)), robot.prismatic)
    per_joint = np.sqrt(np.mean((tau * lever) ** 2, axis=0))  # tip mm per unit c_j (rad / N·mm)
    target = _compliance_targets(robot) * rng.uniform(*COMPLIANCE_SCALE, size=len(per_joint))
    ok = (per_joint > 1e-9) & (target > 0)
    return np.where(ok, target / np.where(ok, per_joint, 1.0), 0.0)


# --- the campaign ----------------------------------------------------------------------------


def _labels(count: int, prefix: str, default: str) -> list[str]:
    return [default] if count == 1 else [f"{prefix}{i}" for i in range(1, count + 1)]


def _make_truth(robot: Robot, protocol: str, seed: int, n_sessions: int, n_targets: int, orientation: bool) -> Truth:
    if protocol == "paper":
        return Truth(
            protocol="paper",
            seed=int(seed),
            nominal=robot.name,
            robot=paper_robot(robot),
            bases={DEFAULT_SESSION: robot.base_matrix()},
            tools={DEFAULT_TARGET: robot.tool_matrix()},
            orientation=orientation,
            nominal_robot=robot,
        )
    true_robot = _realistic_robot(robot, _rng(seed, _S_GEOMETRY))
    rng = _rng(seed, _S_NONGEOMETRIC)
    gravity = GRAVITY_M_S2 * gravity_direction(robot)
    masses = link_masses(true_robot)
    compliance = _choose_compliance(true_robot, masses, gravity, rng)
    lo, hi = np.radians(GEAR_AMPLITUDE_DEG)
    amp = rng.uniform(lo, hi, size=(robot.n_joints, GEAR_HARMONICS))
    phase = rng.uniform(0.0, 2.0 * math.pi, size=(robot.n_joints, GEAR_HARMONICS))
    linear = ()
    if robot.prismatic is not None:  # a linear axis has no gear turn: its own errors instead
        amp[np.asarray(robot.prismatic)] = 0.0
        linear = _linear_axis_errors(robot, _rng(seed, _S_LINEAR))
    rb, rt = _rng(seed, _S_BASES), _rng(seed, _S_TOOLS)
    return Truth(
        protocol="realistic",
        seed=int(seed),
        nominal=robot.name,
        robot=true_robot,
        bases={s: _random_base(rb) for s in _labels(n_sessions, "s", DEFAULT_SESSION)},
        tools={t: _random_tool(rt) for t in _labels(n_targets, "t", DEFAULT_TARGET)},
        compliance=compliance,
        link_masses=masses,
        gravity=gravity,
        gear_amplitude=amp,
        gear_phase=phase,
        noise=TrackerNoise.laser_tracker(),
        orientation=orientation,
        nominal_robot=robot,
        linear_axes=linear,
    )


def _count(v, name: str, least: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
        kind = "a positive" if least == 1 else "a non-negative"
        raise ArmcalError(f"{name} must be {kind} integer, found {v!r}")
    return int(v)


def simulate(robot, protocol: str, n: int, seed: int = 0, *, n_sessions: int = 1, n_targets: int = 1, orientation: bool = True,
             noise_spread: float = 1.0, u95: bool = False) -> tuple[Measurements, Truth]:
    """A simulated measurement campaign of ``n`` poses and the truth behind it.

    Args:
        robot: the nominal :class:`Robot` (or anything :func:`~armcal.robot.load_robot` takes).
        protocol: ``"paper"`` or ``"realistic"`` (see the module docstring).
        n: number of poses.
        seed: seeds everything; the same seed gives the same campaign and truth bit for bit.
        n_sessions: tracker placements (realistic only); rows are split into consecutive blocks
            labelled ``"s1"``, ``"s2"``… (``"default"`` when there is one).
        n_targets: measured targets (realistic only); row i measures target ``i mod n_targets``,
            labelled ``"t1"``, ``"t2"``… (``"default"`` when there is one).
        orientation: measure orientation too (else ``rotation`` is None).
        noise_spread, u95: per-point noise that varies, and its ``u95_mm`` column (:func:`play`).
    Returns:
        ``(measurements, truth)``; ``measurements.q`` holds the commanded joints (rad).
    """
    robot = load_robot(robot)
    robot.require_dh("the virtual robot (armcal simulate)")
    if protocol not in PROTOCOLS:
        raise ArmcalError(f"unknown simulation protocol {protocol!r}: expected one of {', '.join(PROTOCOLS)}")
    n = _count(n, "n (the number of poses)")
    n_sessions = _count(n_sessions, "n_sessions")
    n_targets = _count(n_targets, "n_targets")
    seed = _count(seed, "seed", least=0)
    if protocol == "paper" and (n_sessions > 1 or n_targets > 1):
        raise ArmcalError(f"the paper protocol has one session and one target (the nominal frames), found n_sessions={n_sessions}, n_targets={n_targets}; use protocol 'realistic' for several")
    truth = _make_truth(robot, protocol, seed, n_sessions, n_targets, bool(orientation))
    q = sample_joints(robot, n, _rng(seed, _S_JOINTS))
    sessions = np.array(truth.sessions, dtype=object)[np.repeat(np.arange(n_sessions), [len(b) for b in np.array_split(np.arange(n), n_sessions)])]
    targets = np.array(truth.targets, dtype=object)[np.arange(n) % n_targets]
    meas = play(truth, q, session=sessions, target=targets, seed=seed, noise=True, noise_spread=noise_spread, u95=u95)
    return meas, truth


def _row_labels(labels, known: dict, n: int, what: str) -> np.ndarray:
    names = list(known)
    if labels is None:
        return np.full(n, names[0], dtype=object)
    if isinstance(labels, str):
        arr = np.full(n, labels, dtype=object)
    else:
        arr = np.asarray(labels).astype(str).astype(object)
        if arr.shape != (n,):
            raise DataError(f"{what} labels: expected one per row ({n}), found shape {arr.shape}")
    unknown = sorted(set(arr.tolist()) - set(names))
    if unknown:
        raise DataError(f"{what} label(s) {', '.join(unknown)} not in the truth (it has {', '.join(names)}); use those labels")
    return arr


def _check_q(q, n_joints: int) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != n_joints:
        raise DataError(f"joints: expected an (N, {n_joints}) array of joint angles in rad (one column per joint of the robot), found shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise DataError("joints: found non-finite joint angles; remove or fix those rows")
    return q


def true_pose(truth: Truth, q, session=None, target=None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free pose of the target in the measurement frame for commanded joints.

    Includes the true geometry, the true frames and the non-geometric joint errors.

    Args:
        truth: the virtual robot.
        q: (N, n) commanded joint values (rad; mm for a prismatic joint).
        session, target: (N,) labels, one label for all rows, or None (the first of the truth).
    Returns:
        ``(P, R)``: (N, 3) positions (mm) and (N, 3, 3) rotations, tracker frame.
    """
    q = _check_q(q, truth.robot.n_joints)
    n = len(q)
    sess = _row_labels(session, truth.bases, n, "session")
    tgt = _row_labels(target, truth.tools, n, "target")
    base = np.stack([truth.bases[s] for s in truth.sessions])[[truth.sessions.index(s) for s in sess]]
    tool = np.stack([truth.tools[t] for t in truth.targets])[[truth.targets.index(t) for t in tgt]]
    q_real = q + joint_error(truth, q)
    if truth.linear_axes:  # the carriage's straightness and angular errors move the arm on it
        F, links = forward_kinematics(torch.as_tensor(q_real), truth.robot.dh_table(), truth.robot.convention, return_links=True, prismatic=truth.robot.prismatic)
        T = base @ linear_axis_motion(truth, q_real, links.numpy()) @ F.numpy() @ tool
        return T[:, :3, 3].copy(), T[:, :3, :3].copy()
    T = forward_kinematics(
        torch.as_tensor(q_real), truth.robot.dh_table(), truth.robot.convention, base=torch.as_tensor(base), tool=torch.as_tensor(tool),
        prismatic=truth.robot.prismatic,
    ).numpy()
    return T[:, :3, 3].copy(), T[:, :3, :3].copy()


def point_sigma(truth: Truth, P_true, seed: int = 0, noise_spread: float = 1.0) -> np.ndarray:
    """(N,) per-coordinate position σ (mm) of the tracker's reading of each true position
    ``P_true`` (N, 3) mm (tracker frame): the truth's distance law, times ``noise_spread^u``,
    ``u ~ U(0, 1)`` per point from the seed's own stream (1: the distance law alone)."""
    if isinstance(noise_spread, bool) or not isinstance(noise_spread, (int, float)) or not math.isfinite(noise_spread) or noise_spread < 1.0:
        raise ArmcalError(f"noise_spread must be a number >= 1 (the ratio of the worst to the best point's noise), found {noise_spread!r}")
    sigma = truth.noise.position_sigma(np.linalg.norm(P_true, axis=-1))
    if noise_spread != 1.0:
        sigma = sigma * float(noise_spread) ** _rng(seed, _S_SPREAD).uniform(size=len(sigma))
    return sigma


def play(truth: Truth, q, *, session=None, target=None, seed: int = 0, noise: bool = True, noise_spread: float = 1.0, u95: bool = False) -> Measurements:
    """What the simulated arm and tracker measure for commanded joints ``q`` (N, n) rad.

    The noise is drawn from the seed's noise stream, so ``play`` with the seed, joints and labels
    of a :func:`simulate` campaign reproduces its measurements exactly. ``noise=False`` gives
    :func:`true_pose`. The returned ``q`` is the commanded q. ``noise_spread``: each point's σ
    varies by up to this factor (:func:`point_sigma`); ``u95``: the measurements carry each
    point's ``u95_mm`` (the σ its noise is drawn with × 2.7955) in ``extra``.
    """
    q = _check_q(q, truth.robot.n_joints)
    seed = _count(seed, "seed", least=0)
    n = len(q)
    sess = _row_labels(session, truth.bases, n, "session")
    tgt = _row_labels(target, truth.tools, n, "target")
    P, R = true_pose(truth, q, sess, tgt)
    sigma = point_sigma(truth, P, seed, noise_spread)
    extra = None
    if u95:
        import pandas as pd

        extra = pd.DataFrame({U95_COLUMN: U95_PER_SIGMA * sigma})
    if noise:
        rng = _rng(seed, _S_NOISE)
        e_p = rng.standard_normal((n, 3))
        e_r = rng.standard_normal((n, 3))
        P = P + sigma[:, None] * e_p
        if truth.noise.orientation_rad > 0:
            R = so3_exp(torch.as_tensor(truth.noise.orientation_rad * e_r)).numpy() @ R
    return Measurements(
        q=q,
        position=P,
        rotation=R if truth.orientation else None,
        session=sess,
        target=tgt,
        extra=extra,
        source=f"armcal.simulate {truth.protocol} {truth.nominal} seed={truth.seed}",
        meta={"simulated": truth.protocol, "robot": truth.nominal, "seed": int(truth.seed), "noise_seed": int(seed), "noise": bool(noise)},
    )


def noise_floor(truth: Truth, meas: Measurements) -> dict:
    """:func:`~armcal.metrics.error_report` of ``meas`` against the noise-free truth: the errors
    a perfect model would score on this campaign (mm / deg)."""
    P, R = true_pose(truth, meas.q, meas.session, meas.target)
    return error_report(meas.position, meas.rotation, P, R if meas.rotation is not None else None)
