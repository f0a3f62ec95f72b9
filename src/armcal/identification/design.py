"""Optimal experimental design: the joint configurations to measure for the best-conditioned identification.

The parameter set is the one :func:`~armcal.identification.identify` would fit on the campaign
(:func:`~armcal.identification.problem.layout`: one base and one tool frame, the DH rows, Hayati's
``beta`` on the nearly parallel links, optionally the joint-error coefficients; 3 equations a pose
position-only, 6 with orientation weighted by ``√ω``). Its identification Jacobian is built with
the nominal robot at every candidate configuration; the columns that identification would hold
fixed on the whole candidate pool (its greedy Gram–Schmidt choice on the unit-scaled Jacobian,
:func:`armcal.identification.identify._select`) are dropped; the others are scaled by their RMS
over the pool, so that one pose contributes a block ``A_i`` (3 or 6 rows, ``p`` columns) of
order one to the information matrix ``M = Σ_i A_iᵀ A_i``.

Two criteria (:data:`CRITERIA`), both invariant to any fixed column scaling:

* ``"i"`` (I-optimality, the default): minimise ``trace(M⁻¹ W)``, with ``W`` the mean
  *position* information ``E_u[A_u,posᵀ A_u,pos]`` of the use region (the admissible pool: the
  distribution of poses the robot will work in). Under white measurement noise σ², ``σ² ·
  trace(M⁻¹ W)`` is the mean squared position prediction error of the identified model over the
  use region: the expected *test RMSE²* of the calibration, which is what a campaign is for.
* ``"d"`` (D-optimality): maximise ``log det M`` (the volume of the parameter confidence
  ellipsoid); it weighs every parameter direction alike, whether or not it moves the target.

Both run the same two steps:

1. **greedy** — start from the fixed poses (an existing campaign) plus a tiny ridge ``εI`` and add,
   one at a time, the candidate with the largest gain: ``log det(I_k + A_j M⁻¹ A_jᵀ)`` (D) or the
   drop ``trace(S_j⁻¹ A_j M⁻¹ W M⁻¹ A_jᵀ)``, ``S_j = I_k + A_j M⁻¹ A_jᵀ`` (I), both the rank-k
   (Woodbury) update ``(M + AᵀA)⁻¹ = M⁻¹ − M⁻¹Aᵀ S⁻¹ A M⁻¹`` of the criterion;
2. **exchange** — the modified Fedorov exchange (Cook & Nachtsheim 1980, a DETMAX-style single
   swap): for each chosen pose in turn, replace it by the candidate that most improves the
   criterion with that pose removed, if that beats the current design; passes repeat until a
   pass changes nothing or the pass limit is reached. The criterion never gets worse.

The observability indices reported (:class:`Observability`) are those of the literature
(Sun & Hollerbach 2008): ``log det`` and ``det^(1/p)`` of the per-pose information ``M / n``,
its smallest singular value ``σ_min(S)/√n`` of the scaled Jacobian ``S``, and the condition
number of ``S`` with unit columns, the number ``identify`` reports.

Units: joints rad, lengths mm, angles rad inside; the settings take mm and deg.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.data.checks import check_enough_poses
from armcal.data.measurements import Measurements
from armcal.errors import ArmcalError, DataError
from armcal.geometry.kinematics import forward_kinematics
from armcal.identification.identify import DEFAULT_ORIENTATION_WEIGHT, IdentificationOptions, _select
from armcal.identification.problem import Problem, layout
from armcal.model.geometric import GeometricModel
from armcal.model.joint_errors import JOINT_ERROR_KINDS, JointErrorModel
from armcal.model.robot import Robot

__all__ = [
    "CRITERIA", "PlanSettings", "Observability", "Plan", "plan_poses", "candidate_pool", "admissible", "design_blocks",
    "use_information", "greedy", "greedy_d_optimal", "exchange", "observability", "log_det", "i_value", "woodbury",
]

RIDGE = 1e-6
"""``ε`` of the greedy start ``M = εI`` (per-pose blocks are of order one): lets the first poses be
compared before ``M`` has full rank, far below what any pose adds."""
_GAIN_TOL = 1e-9  # an exchange must improve log det (D) or log trace(M⁻¹W) (I) by more than this (rounding is no gain)
CRITERIA = ("i", "d")
"""Design criteria of :func:`plan_poses`: ``"i"`` mean position prediction variance over the use
region (the default), ``"d"`` log det of the information."""


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _triple(v, name: str) -> tuple[float, ...] | None:
    if v is None:
        return None
    t = tuple(v)
    if len(t) != 3 or not all(_is_number(x) for x in t):
        raise ArmcalError(f"{name} must be three numbers x, y, z (mm), found {v!r}")
    return tuple(float(x) for x in t)


@dataclass(frozen=True)
class PlanSettings:
    """Settings of :func:`plan_poses`; validated on construction, :meth:`from_dict` rejects unknown keys.

    Attributes:
        criterion: ``"i"`` (mean position prediction variance over the admissible pool) or
            ``"d"`` (log det of the information); see :data:`CRITERIA`.
        position_only: plan for a position-only campaign (3 equations a pose, no tool orientation).
        joint_errors: the joint-error model identified with the DH parameters (``calibrate
            --joint-errors``): one of :data:`~armcal.model.joint_errors.JOINT_ERROR_KINDS`, or
            ``"auto"``, what ``calibrate``'s default may fit: harmonics + gravity (``all``; its
            cross-validated choice fits them where the poses support them) when the poses are
            enough to identify them, else none. On the virtual TX2-90L the default method on 25
            I-optimal poses gives 0.0371 mm planned for ``all`` and 0.0408 mm for none (5 arms;
            25 random: 0.0450).
        margin_deg: random candidates stay this far inside every joint limit (deg; the same
            number in mm on a prismatic joint: 5 mm clear of a track's end stops).
        pool: number of random candidates (when no candidate configurations are given).
        seed: seeds the pool and the random comparison set.
        max_passes: most exchange passes.
        tool_mm: the target in the flange frame (mm), None for the robot file's tool.
        tracker_mm: tracker position in the robot base frame (mm), for the two rules below.
        max_distance_mm: the target at most this far from the tracker (mm).
        facing_deg: the tool z axis within this angle of the direction to the tracker (deg).
        box_mm: ``(xmin, xmax, ymin, ymax, zmin, zmax)`` the target must stay inside (mm, base frame).
        orientation_weight: ω (mm²/rad²) of the orientation rows (identify's default start).
    """

    criterion: str = "i"  # the expected test RMSE² of the calibration; "d" the parameter volume
    position_only: bool = False
    joint_errors: str = "none"
    margin_deg: float = 5.0  # clear of the limit switches, and of the limits' soft zone
    pool: int = 3000  # enough for ~40 parameters: the design gains < 1 % in log det beyond it
    seed: int = 0
    max_passes: int = 10  # exchange converges in 2-5 passes on the built-in robots
    tool_mm: tuple | None = None
    tracker_mm: tuple | None = None
    max_distance_mm: float | None = None
    facing_deg: float | None = None
    box_mm: tuple | None = None
    orientation_weight: float = DEFAULT_ORIENTATION_WEIGHT

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ArmcalError(f"criterion must be one of {', '.join(CRITERIA)}, found {self.criterion!r}")
        if self.joint_errors not in (*JOINT_ERROR_KINDS, "auto"):
            raise ArmcalError(f"joint_errors must be one of {', '.join(JOINT_ERROR_KINDS)} or auto, found {self.joint_errors!r}")
        if not _is_number(self.margin_deg) or not 0 <= self.margin_deg < 90:
            raise ArmcalError(f"margin_deg must be an angle in [0, 90) deg, found {self.margin_deg!r}")
        for name in ("pool", "max_passes"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "pool" else 0):
                raise ArmcalError(f"{name} must be a {'positive' if name == 'pool' else 'non-negative'} integer, found {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ArmcalError(f"seed must be a non-negative integer, found {self.seed!r}")
        object.__setattr__(self, "tool_mm", _triple(self.tool_mm, "tool_mm"))
        object.__setattr__(self, "tracker_mm", _triple(self.tracker_mm, "tracker_mm"))
        if self.max_distance_mm is not None and not (_is_number(self.max_distance_mm) and self.max_distance_mm > 0):
            raise ArmcalError(f"max_distance_mm must be a positive distance (mm), found {self.max_distance_mm!r}")
        if self.facing_deg is not None and not (_is_number(self.facing_deg) and 0 < self.facing_deg <= 180):
            raise ArmcalError(f"facing_deg must be an angle in (0, 180] deg, found {self.facing_deg!r}")
        if (self.max_distance_mm is not None or self.facing_deg is not None) and self.tracker_mm is None:
            raise ArmcalError("max_distance_mm and facing_deg need tracker_mm, the tracker position in the robot base frame (mm)")
        if self.box_mm is not None:
            b = tuple(self.box_mm)
            if len(b) != 6 or not all(_is_number(x) for x in b):
                raise ArmcalError(f"box_mm must be six numbers xmin, xmax, ymin, ymax, zmin, zmax (mm), found {self.box_mm!r}")
            for k, axis in enumerate("xyz"):
                if not b[2 * k] < b[2 * k + 1]:
                    raise ArmcalError(f"box: {axis}min must be below {axis}max, found {b[2 * k]:g} and {b[2 * k + 1]:g} mm")
            object.__setattr__(self, "box_mm", tuple(float(x) for x in b))
        if not (_is_number(self.orientation_weight) and self.orientation_weight > 0):
            raise ArmcalError(f"orientation_weight must be a positive number (mm²/rad²), found {self.orientation_weight!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "PlanSettings":
        """Settings from a dict; unknown keys raise an error naming the valid ones."""
        d = dict(d or {})
        valid = {f.name for f in fields(cls)}
        bad = sorted(set(d) - valid)
        if bad:
            raise ArmcalError(f"unknown plan setting(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}")
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------------
# Candidates


def _tool_matrix(robot: Robot, settings: PlanSettings) -> np.ndarray:
    T = robot.tool_matrix().copy()
    if settings.tool_mm is not None:
        T[:3, 3] = settings.tool_mm
    return T


def _margins(robot: Robot, settings: PlanSettings) -> np.ndarray | float:
    """The margin inside each joint limit in internal units: ``margin_deg`` in rad, in mm on a
    prismatic joint (one float where every joint is revolute, as it always was)."""
    m = math.radians(settings.margin_deg)
    if robot.prismatic is None:
        return m
    return np.where(robot.prismatic, float(settings.margin_deg), m)


def candidate_pool(robot: Robot, settings: PlanSettings, rng: np.random.Generator) -> np.ndarray:
    """(pool, n_joints) joint vectors (rad; mm for a prismatic joint) uniform inside the limits less the margin."""
    lim = robot.limits()
    m = _margins(robot, settings)
    lo, hi = lim[:, 0] + m, lim[:, 1] - m
    if np.any(lo >= hi):
        j = int(np.flatnonzero(lo >= hi)[0])
        unit, rng_j = ("mm", lim[j, 1] - lim[j, 0]) if robot.joints[j].prismatic else ("deg", math.degrees(lim[j, 1] - lim[j, 0]))
        raise ArmcalError(f"joint {j + 1} has a range of {rng_j:g} {unit}, no room for a margin of {settings.margin_deg:g} {unit} on both sides")
    return lo + (hi - lo) * rng.random((settings.pool, robot.n_joints))


def admissible(robot: Robot, q: np.ndarray, settings: PlanSettings) -> np.ndarray:
    """(N,) bool: the configurations inside the joint limits less the margin whose target
    (nominal robot, base frame) satisfies the box, tracker-distance and facing rules."""
    q = np.asarray(q, dtype=np.float64)
    lim = robot.limits()
    m = _margins(robot, settings)
    ok = np.all((q >= lim[:, 0] + m - 1e-12) & (q <= lim[:, 1] - m + 1e-12), axis=1)
    T = forward_kinematics(torch.as_tensor(q), robot.dh_table(), robot.convention, tool=torch.as_tensor(_tool_matrix(robot, settings)), prismatic=robot.prismatic).numpy()
    p, z = T[:, :3, 3], T[:, :3, 2]
    if settings.box_mm is not None:
        b = np.asarray(settings.box_mm).reshape(3, 2)
        ok &= np.all((p >= b[:, 0]) & (p <= b[:, 1]), axis=1)
    if settings.tracker_mm is not None:
        to = np.asarray(settings.tracker_mm) - p
        dist = np.linalg.norm(to, axis=1)
        if settings.max_distance_mm is not None:
            ok &= dist <= settings.max_distance_mm
        if settings.facing_deg is not None:
            cos = np.einsum("ni,ni->n", z, to) / np.maximum(dist, 1e-12)
            ok &= cos >= math.cos(math.radians(settings.facing_deg)) - 1e-12
    return ok


# ----------------------------------------------------------------------------------------------
# The scaled identification Jacobian, one block per pose


def design_blocks(robot: Robot, q: np.ndarray, settings: PlanSettings) -> tuple[np.ndarray, list[str]]:
    """(N, k, P) identification Jacobian of each configuration (k = 3 or 6 rows) and the names
    of its P parameters, as :func:`identify` lays them out, at the nominal robot (zero residual)."""
    q = np.asarray(q, dtype=np.float64)
    model = GeometricModel.nominal(robot)
    model.tools = {t: _tool_matrix(robot, settings) for t in model.tools}
    joints = JointErrorModel.for_kind(settings.joint_errors, robot)
    model.joints = joints
    T = torch.as_tensor(model.bases["default"]) @ model.base_target(q)
    meas = Measurements(q=q, position=T[:, :3, 3].numpy(), rotation=None if settings.position_only else T[:, :3, :3].numpy())
    parallel = set(robot.parallel_links(IdentificationOptions().parallel_tol_deg))
    params = layout(robot, list(model.bases), list(model.tools), parallel, joints)
    problem = Problem(meas, model, params, None if settings.position_only else settings.orientation_weight)
    _, J = problem.jacobian()
    k = 3 if settings.position_only else 6
    return J.numpy().reshape(len(q), k, len(params)), [p.name for p in params]


def _identifiable(blocks: np.ndarray, names: list[str]) -> tuple[list[int], dict[int, str]]:
    """The columns identification would fit on all these configurations (its own rule)."""
    J = blocks.reshape(-1, blocks.shape[-1])
    return _select(J, list(range(J.shape[1])), names, IdentificationOptions().identifiability_tol)


# ----------------------------------------------------------------------------------------------
# The criteria and their rank-k updates


def log_det(M: np.ndarray) -> float:
    """``log det M`` of a symmetric matrix (−inf when it is not positive definite)."""
    sign, val = np.linalg.slogdet(M)
    return float(val) if sign > 0 else -math.inf


def i_value(M: np.ndarray, W: np.ndarray) -> float:
    """``trace(M⁻¹ W)``: the mean prediction variance (units of σ²) over the use region whose
    information is ``W`` (inf when ``M`` is not positive definite)."""
    try:
        L = np.linalg.cholesky(M)
    except np.linalg.LinAlgError:
        return math.inf
    X = np.linalg.solve(L, W)  # trace(M⁻¹W) = trace(L⁻¹ W L⁻ᵀ)
    return float(np.trace(np.linalg.solve(L, X.T)))


def woodbury(Minv: np.ndarray, A: np.ndarray, sign: float = 1.0) -> np.ndarray:
    """``(M + sign · AᵀA)⁻¹`` from ``M⁻¹`` (P, P) and one block ``A`` (k, P), by the rank-k update
    ``M⁻¹ − sign · M⁻¹Aᵀ (I_k + sign · A M⁻¹ Aᵀ)⁻¹ A M⁻¹`` (sign −1: remove a pose)."""
    B = A @ Minv
    S = np.eye(len(A)) + sign * B @ A.T
    return Minv - sign * B.T @ np.linalg.solve(S, B)


def use_information(blocks: np.ndarray, position_rows: int = 3) -> np.ndarray:
    """(P, P) ``W = mean_u A_u,posᵀ A_u,pos``: the position information of a sample (N, k, P) of the
    use region (the first 3 rows of each block are the position rows)."""
    Ap = blocks[:, :position_rows].reshape(-1, blocks.shape[-1])
    return Ap.T @ Ap / len(blocks)


def _information(A: np.ndarray, rows) -> np.ndarray:
    sel = A[np.asarray(rows, dtype=np.int64)]
    S = sel.reshape(-1, A.shape[-1])
    return S.T @ S


def _gains(A: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N,) ``log det(I_k + A_j M⁻¹ A_jᵀ)``: what adding each pose adds to ``log det M``."""
    Minv = np.linalg.inv(M)
    N, k, P = A.shape
    B = (A.reshape(N * k, P) @ Minv).reshape(N, k, P)  # one large product: BLAS, not a batch loop
    G = B @ A.transpose(0, 2, 1) + np.eye(k)
    sign, val = np.linalg.slogdet(G)
    return np.where(sign > 0, val, -np.inf)


def _i_gains(A: np.ndarray, M: np.ndarray, W: np.ndarray) -> np.ndarray:
    """(N,) ``trace(M⁻¹W) − trace((M + A_jᵀA_j)⁻¹W) = trace(S_j⁻¹ B_j W B_jᵀ)``, ``B_j = A_j M⁻¹``,
    ``S_j = I_k + B_j A_jᵀ``: how much adding each pose lowers the I-criterion (Woodbury)."""
    Minv = np.linalg.inv(M)
    N, k, P = A.shape
    B = (A.reshape(N * k, P) @ Minv).reshape(N, k, P)
    C = (B.reshape(N * k, P) @ W).reshape(N, k, P) @ B.transpose(0, 2, 1)  # B W Bᵀ (N, k, k)
    S = B @ A.transpose(0, 2, 1) + np.eye(k)
    return _trace_solve(S, C)


def _trace_solve(S: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(N,) ``trace(S_j⁻¹ C_j)`` of (N, k, k) ``S`` (I + PSD) and ``C``; torch's batched solve
    (on one thread a third of NumPy's time on 3,000 6 × 6 systems, the largest part of an
    exchange try)."""
    X, info = torch.linalg.solve_ex(torch.from_numpy(S), torch.from_numpy(C))
    if bool(info.any()):  # S is I + PSD: singular only through rounding
        return np.full(len(S), -np.inf)
    return torch.einsum("nii->n", X).numpy()


class _Removals:
    """The gains of every candidate for a design ``M`` less one of its poses, from products of
    ``M`` kept while it stands (the exchange tries each design pose's removal in turn, and few
    of those tries end in a swap).

    With the removed block ``a`` (k, P), ``H = M⁻¹aᵀ`` and ``R = (I − aH)⁻¹``,
    ``M_out⁻¹ = M⁻¹ + H R Hᵀ`` (Woodbury), so for candidate j, with ``G_j = A_j M⁻¹`` and
    ``D_j = G_j aᵀ``: ``A_j M_out⁻¹ A_jᵀ = A_j M⁻¹ A_jᵀ + D_j R D_jᵀ`` and ``A_j M_out⁻¹ W M_out⁻¹
    A_jᵀ = G_j W G_jᵀ + F_j R D_jᵀ + D_j R F_jᵀ`` with ``F_j = G_j W H + ½ D_j R HᵀWH``. A try costs
    two (N·k, P) × (P, k) products and a few (N, k, k) ones instead of the (N·k, P) × (P, P)
    products of :func:`_i_gains` / :func:`_gains` (same gains up to rounding, tested): on the
    TX2-90L's 3,000 candidates and 60 parameters the exchange of ``plan --n 60`` ran 2.2-2.8x
    faster, the same poses chosen (``benchmarks/plan_speed.py``, docs/performance-notes.md).
    """

    def __init__(self, A: np.ndarray, M: np.ndarray, W: np.ndarray | None):
        N, k, P = A.shape
        self.W = W
        self.Minv = np.linalg.inv(M)
        self.G = A.reshape(N * k, P) @ self.Minv  # (N·k, P): A_j M⁻¹
        self.S0 = self.G.reshape(N, k, P) @ A.transpose(0, 2, 1) + np.eye(k)  # I + A_j M⁻¹ A_jᵀ
        if W is not None:
            self.GW = self.G @ W
            self.C0 = self.GW.reshape(N, k, P) @ self.G.reshape(N, k, P).transpose(0, 2, 1)  # G_j W G_jᵀ

    def gains(self, a: np.ndarray) -> np.ndarray:
        """(N,) the D gains (``log det S_j``) or, with ``W``, the I gains (:func:`_i_gains`) of
        every candidate for ``M − aᵀa``."""
        N, k = self.S0.shape[:2]
        H = self.Minv @ a.T  # (P, k)
        R = np.linalg.inv(np.eye(k) - a @ H)
        R = 0.5 * (R + R.T)
        D = (self.G @ a.T).reshape(N, k, k)
        DR = (D.reshape(N * k, k) @ R).reshape(N, k, k)
        S = self.S0 + DR @ D.transpose(0, 2, 1)
        if self.W is None:
            sign, val = np.linalg.slogdet(S)
            return np.where(sign > 0, val, -np.inf)
        Fj = (self.GW @ H).reshape(N, k, k) + 0.5 * (DR.reshape(N * k, k) @ (H.T @ self.W @ H)).reshape(N, k, k)
        X = Fj @ DR.transpose(0, 2, 1)
        return _trace_solve(S, self.C0 + X + X.transpose(0, 2, 1))


class _Criterion:
    """One criterion as "higher is better": ``value(M)`` and the gain of adding each candidate to ``M``.

    D: ``log det M`` and :func:`_gains`. I: ``−log trace(M⁻¹W)`` (the log keeps the exchange
    tolerance relative) and ``log t − log(t − g)`` with ``g`` from :func:`_i_gains`.
    """

    def __init__(self, kind: str, W: np.ndarray | None = None):
        if kind not in CRITERIA:
            raise ArmcalError(f"criterion must be one of {', '.join(CRITERIA)}, found {kind!r}")
        if kind == "i" and W is None:
            raise ArmcalError("the I-criterion needs W, the information of the use region (use_information)")
        self.kind, self.W = kind, W

    def value(self, M: np.ndarray) -> float:
        if self.kind == "d":
            return log_det(M)
        t = i_value(M, self.W)
        return -math.log(t) if 0 < t < math.inf else -math.inf

    def gains(self, A: np.ndarray, M: np.ndarray) -> np.ndarray:
        if self.kind == "d":
            return _gains(A, M)
        return self._relative(_i_gains(A, M, self.W), M)

    def removal_gains(self, removals: _Removals, a: np.ndarray, M_out: np.ndarray) -> np.ndarray:
        """:meth:`gains` for ``M_out = M − aᵀa`` from ``removals``, kept for ``M``."""
        g = removals.gains(a)
        return g if self.kind == "d" else self._relative(g, M_out)

    def _relative(self, g: np.ndarray, M: np.ndarray) -> np.ndarray:
        """The I-criterion's gains ``g`` (the drop of ``t = trace(M⁻¹W)``) as ``log t − log(t − g)``."""
        t = i_value(M, self.W)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(g < t, np.log(t) - np.log(np.maximum(t - g, 1e-300)), np.inf)

    def reported(self, value: float) -> float:
        """The criterion in its own units: log det M (D) or trace(M⁻¹W) (I)."""
        return value if self.kind == "d" else (math.exp(-value) if value > -math.inf else math.inf)


def _start(P: int, fixed: np.ndarray | None) -> np.ndarray:
    M = RIDGE * np.eye(P)
    if fixed is not None and len(fixed):
        M = M + _information(fixed, range(len(fixed)))
    return M


def greedy(A: np.ndarray, n: int, fixed: np.ndarray | None = None, criterion: str = "d", W: np.ndarray | None = None) -> list[int]:
    """Greedy choice of ``n`` rows of the candidate blocks ``A`` (N, k, P) for a criterion.

    Args:
        A: (N, k, P) candidate blocks.
        n: poses to choose.
        fixed: (F, k, P) blocks already in the design (an existing campaign), or None.
        criterion: ``"d"`` or ``"i"`` (:data:`CRITERIA`).
        W: (P, P) use-region information (:func:`use_information`), for ``"i"``.
    Returns:
        The chosen candidate indices in the order they were added.
    """
    crit = _Criterion(criterion, W)
    M = _start(A.shape[-1], fixed)
    chosen: list[int] = []
    free = np.ones(len(A), dtype=bool)
    for _ in range(n):
        g = crit.gains(A, M)
        g[~free] = -np.inf
        j = int(np.argmax(g))
        chosen.append(j)
        free[j] = False
        M = M + A[j].T @ A[j]
    return chosen


def greedy_d_optimal(A: np.ndarray, n: int, fixed: np.ndarray | None = None) -> list[int]:
    """:func:`greedy` with the D-criterion."""
    return greedy(A, n, fixed, "d")


def exchange(A: np.ndarray, chosen: list[int], fixed: np.ndarray | None = None, max_passes: int = 10, criterion: str = "d", W: np.ndarray | None = None, *, kept: bool = True) -> tuple[list[int], list[float]]:
    """Modified Fedorov exchange of the chosen candidates against the rest of the pool.

    Args:
        A: (N, k, P) candidate blocks.
        chosen: indices of the design to improve (the fixed poses are never exchanged).
        fixed: (F, k, P) blocks of fixed poses, or None.
        max_passes: most passes over the design.
        criterion: ``"d"`` or ``"i"``; W: the use-region information for ``"i"``.
        kept: each try's gains from the products kept for the current design (:class:`_Removals`);
            False: from the design less the pose, afresh (the same choices up to rounding; the
            reference of ``benchmarks/plan_speed.py``).
    Returns:
        ``(chosen, history)``: the improved indices and the criterion before and after each pass:
        ``log det M`` (D, non-decreasing) or ``trace(M⁻¹W)`` (I, non-increasing).
    """
    crit = _Criterion(criterion, W)
    chosen = list(chosen)
    M = _start(A.shape[-1], fixed) + _information(A, chosen)
    current = crit.value(M)
    history = [crit.reported(current)]
    keep = (lambda M: _Removals(A, M, crit.W if crit.kind == "i" else None)) if kept else (lambda M: None)
    removals = keep(M)
    for _ in range(max_passes):
        swapped = False
        for pos in range(len(chosen)):
            i = chosen[pos]
            M_out = M - A[i].T @ A[i]
            v_out = crit.value(M_out)
            if v_out == -math.inf:
                continue
            g = crit.removal_gains(removals, A[i], M_out) if kept else crit.gains(A, M_out)
            g[chosen] = -np.inf
            j = int(np.argmax(g))
            if v_out + g[j] > current + _GAIN_TOL:
                chosen[pos] = j
                M = M_out + A[j].T @ A[j]
                current = crit.value(M)
                removals = keep(M)
                swapped = True
        history.append(crit.reported(current))
        if not swapped:
            break
    return chosen, history


# ----------------------------------------------------------------------------------------------
# Observability


@dataclass(frozen=True)
class Observability:
    """Observability indices of a design (scaled Jacobian ``S``, ``n`` poses, ``p`` parameters).

    Attributes:
        log_det: ``log det(SᵀS / n)`` (D-optimality; −inf when a parameter is unobservable).
        d_optimality: ``det(SᵀS / n)^(1/p)``.
        sigma_min: smallest singular value of ``S / √n``.
        condition_number: of ``S`` with unit columns (as :func:`identify` reports it).
        i_optimality: ``trace(M⁻¹ W)`` of the whole design (``M = SᵀS``): the mean squared
            position prediction error over the use region in units of the noise variance σ², so
            ``σ · √i_optimality`` is the RMSE that white noise alone leaves (NaN without ``W``).
    """

    n_poses: int
    log_det: float
    d_optimality: float
    sigma_min: float
    condition_number: float
    i_optimality: float = math.nan

    def to_dict(self) -> dict:
        return asdict(self)


def observability(blocks: np.ndarray, W: np.ndarray | None = None) -> Observability:
    """:class:`Observability` of the design whose (n, k, P) scaled blocks are ``blocks``; ``W`` the
    use-region information (:func:`use_information`) for ``i_optimality``."""
    n, P = len(blocks), blocks.shape[-1]
    S = blocks.reshape(-1, P)
    ld = log_det(S.T @ S / n)
    s = np.linalg.svd(S / math.sqrt(n), compute_uv=False)
    norms = np.linalg.norm(S, axis=0)
    u = np.linalg.svd(S / np.where(norms > 0, norms, 1.0), compute_uv=False)
    cond = float(u[0] / u[-1]) if u[-1] > 0 else math.inf
    iv = math.nan if W is None else i_value(S.T @ S, W)
    return Observability(n_poses=n, log_det=ld, d_optimality=math.exp(ld / P) if ld > -math.inf else 0.0, sigma_min=float(s[-1]), condition_number=cond, i_optimality=iv)


# ----------------------------------------------------------------------------------------------
# The plan


@dataclass
class Plan:
    """The result of :func:`plan_poses`.

    Attributes:
        q: (n, J) joints (rad) of the new poses to measure.
        existing: (F, J) joints (rad) of the fixed poses (empty without an existing campaign).
        parameters: the names of the identified parameters the design is for.
        held: the parameters identification would hold fixed, with the reason.
        n_candidates: configurations offered; n_admissible: those passing the constraints.
        planned, random: observability of the planned design and of a random one of the same
            size from the same admissible pool (both with the existing poses).
        history: the criterion (``log det M`` for D, ``trace(M⁻¹W)`` for I) after greedy and
            after each exchange pass.
        criterion: the criterion the design optimised (:data:`CRITERIA`).
        joint_errors: the joint-error model the design is for (``"auto"`` resolved).
    """

    q: np.ndarray
    existing: np.ndarray
    parameters: list[str]
    held: dict[str, str]
    n_candidates: int
    n_admissible: int
    planned: Observability
    random: Observability
    history: list[float] = field(default_factory=list)
    random_q: np.ndarray | None = None
    criterion: str = "d"
    joint_errors: str = "none"


def _pool(robot: Robot, settings: PlanSettings, candidates, rng) -> tuple[np.ndarray, int]:
    if candidates is None:
        q = candidate_pool(robot, settings, rng)
    else:
        q = np.asarray(candidates, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != robot.n_joints:
            raise DataError(f"candidates: expected an (N, {robot.n_joints}) array of joint angles (rad), found shape {q.shape}")
    return q[admissible(robot, q, settings)], len(q)


def _check_existing(robot: Robot, existing) -> np.ndarray:
    if existing is None:
        return np.zeros((0, robot.n_joints))
    e = np.asarray(existing, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != robot.n_joints or not np.all(np.isfinite(e)):
        raise DataError(f"existing poses: expected an (N, {robot.n_joints}) array of finite joint angles (rad), found shape {e.shape}")
    return e


def plan_poses(robot: Robot, n: int, settings: PlanSettings | dict | None = None, *, candidates=None, existing=None) -> Plan:
    """Choose ``n`` configurations for the most accurate identification of ``robot`` (``settings.criterion``).

    Args:
        robot: the nominal robot (its base and tool frames, or ``settings.tool_mm``).
        n: number of new poses.
        settings: :class:`PlanSettings` or a dict of them.
        candidates: (N, J) joints (rad) to choose from (e.g. known collision-free), or None for a
            random pool of ``settings.pool`` inside the limits less the margin.
        existing: (F, J) joints (rad) already measured: fixed in the design.
    Raises:
        ArmcalError / DataError: too few candidates pass the constraints, or ``n`` (with the
            existing poses) is fewer than the parameters need (:func:`check_enough_poses`).
    """
    s = settings if isinstance(settings, PlanSettings) else PlanSettings.from_dict(settings)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ArmcalError(f"the number of new poses must be a positive integer, found {n!r}")
    n = int(n)
    rng = np.random.default_rng([s.seed, 1])
    fixed_q = _check_existing(robot, existing)
    pool, offered = _pool(robot, s, candidates, rng)
    if len(pool) < n:
        raise DataError(f"only {len(pool)} of {offered} candidate configurations pass the joint margin and the constraints, fewer than the {n} poses asked for; loosen the constraints or give more candidates")
    k = 3 if s.position_only else 6
    dummy = Measurements(q=np.zeros((n + len(fixed_q), robot.n_joints)), position=np.zeros((n + len(fixed_q), 3)), rotation=None if k == 3 else np.tile(np.eye(3), (n + len(fixed_q), 1, 1)))
    kinds = ("all", "none") if s.joint_errors == "auto" else (s.joint_errors,)
    for kind in kinds:  # auto: all, unless the poses are too few to identify them
        blocks, names = design_blocks(robot, np.concatenate([pool, fixed_q]), replace(s, joint_errors=kind))
        free, reasons = _identifiable(blocks, names)
        try:
            check_enough_poses(dummy, len(free), "the planned identification" + (f" ({len(fixed_q)} existing poses + {n} new)" if len(fixed_q) else ""))
            break
        except DataError:
            if kind == kinds[-1]:
                raise
    blocks = blocks[:, :, free]
    scale = np.sqrt((blocks**2).sum(axis=(0, 1)) / len(blocks))  # RMS of each column per pose
    blocks = blocks / scale
    A, F = blocks[: len(pool)], blocks[len(pool) :]
    W = use_information(A)  # the admissible pool is the sample of the use region
    with limit_threads(1, blas=True):  # many small products and batched 6 × 6 solves: a second thread only contends (docs/performance-notes.md)
        chosen = greedy(A, n, F, s.criterion, W)
        chosen, history = exchange(A, chosen, F, s.max_passes, s.criterion, W)
    rand = rng.choice(len(pool), size=n, replace=False)
    return Plan(
        q=pool[chosen],
        existing=fixed_q,
        parameters=[names[j] for j in free],
        held={names[j]: r for j, r in sorted(reasons.items())},
        n_candidates=offered,
        n_admissible=len(pool),
        planned=observability(np.concatenate([A[chosen], F]), W),
        random=observability(np.concatenate([A[rand], F]), W),
        history=history,
        random_q=pool[rand],
        criterion=s.criterion,
        joint_errors=kind,
    )
