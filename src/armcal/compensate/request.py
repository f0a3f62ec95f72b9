"""What one compensation call holds: the frozen :class:`Request` (what is fixed for the call) and
the mutable :class:`Progress` (what changes while the stages run), with the row records they
are made of (:class:`Verdicts`, :class:`Solved`, :class:`Withheld`).

A stage of :mod:`armcal.compensate.stages` reads the request and changes the progress through
its methods; a retry's sub-problem is ``request.subset(rows, requested=...)``.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, replace

import numpy as np

from armcal.compensate.configured_ik import ConfiguredIK
from armcal.compensate.posture import is_redundant
from armcal.compensate.settings import CompensationSettings, Status
from armcal.errors import ArmcalError, DataError
from armcal.model.configuration import configuration_family, configuration_flags

__all__ = ["Request", "Progress", "Verdicts", "Solved", "Withheld", "home_joints", "home_source", "held_mask", "posture_rule", "desired_poses"]


def home_joints(cal, home) -> np.ndarray:
    """(6,) home pose (rad): ``home`` if given, else the model's robot file's, else the nominal
    robot's, else zeros."""
    if home is not None:
        h = np.asarray(home, dtype=np.float64)
        nj = cal.geometric_.robot.n_joints
        if h.shape != (nj,) or not np.all(np.isfinite(h)):
            raise DataError(f"home: expected {nj} finite joint values (one per joint; rad, mm for a prismatic joint), found {h.tolist() if h.size <= 12 else h.shape}")
        return h
    if cal.geometric_.robot.home is not None:
        return cal.geometric_.robot.home_joints()
    with contextlib.suppress(ArmcalError):
        return cal.nominal_robot().home_joints()
    return np.zeros(cal.geometric_.robot.n_joints)


def home_source(cal, home) -> str:
    """Where :func:`home_joints` takes the home pose from, in words."""
    if home is not None:
        return "the home given (home=, --home)"
    if cal.geometric_.robot.home is not None:
        return "the robot file's home"
    with contextlib.suppress(ArmcalError):
        if cal.nominal_robot().home is not None:
            return "the nominal robot's home"
    return "zeros (the robot file names no home)"


def held_mask(robot, hold_joints: tuple) -> np.ndarray | None:
    """(n,) bool, the joints ``hold_joints`` (1-based numbers) of ``robot``; None where none are held."""
    if not hold_joints:
        return None
    n = robot.n_joints
    bad = [k for k in hold_joints if k > n]
    if bad:
        raise DataError(f"hold_joints: joint {bad[0]} is not a joint of {robot.name} (it has {n} joints, numbered 1 to {n}); pass --hold-joint K with K from 1 to {n}")
    mask = np.zeros(n, dtype=bool)
    mask[np.asarray(hold_joints, dtype=np.int64) - 1] = True
    return mask


def posture_rule(given: np.ndarray, start_name: str, home_text: str) -> str:
    """The posture rule of a redundant arm's rows, in words: nearest to the start joints where
    rows have them, else to home."""
    if given.all():
        return f"nearest to {start_name}"
    if not given.any():
        return f"nearest to home ({home_text})"
    return f"nearest to {start_name} where given, else to home ({home_text})"


def desired_poses(P_des: np.ndarray, R_des: np.ndarray | None) -> np.ndarray:
    """(N, 4, 4) desired ``T_base_target`` (mm); the rotation part NaN for position-only rows."""
    T_des = np.full((len(P_des), 4, 4), np.nan)
    T_des[:, :3, 3] = P_des
    T_des[:, 3] = [0.0, 0.0, 0.0, 1.0]
    if R_des is not None:
        T_des[:, :3, :3] = R_des
    return T_des


@dataclass(frozen=True)
class Request:
    """What is fixed for one compensation call, built once by :meth:`of`.

    Attributes:
        cal: the fitted calibrator; robot: its skeleton (``cal.geometric_.robot``); family: the
            skeleton's configuration family (None: no named flags).
        P_des: (N, 3) desired positions in the base frame (mm); R_des: (N, 3, 3) rotations or
            None (position only); T_des: (N, 4, 4) both as poses (rotation NaN without).
        tools: (N, 4, 4) ``T_flange_target`` of each row's target (mm); target, session: (N,)
            the rows' labels.
        requested: (N, 3) int8 configuration flags each row must keep (0 = free; rows with start
            joints and none requested keep the start's).
        given: (N,) rows with start joints (given or from the program).
        home: (6,) joints (rad) the IK solution is chosen nearest to.
        settings: the solver settings; ik: the skeleton's configured IK for these settings.
        posture: (N, n) for an arm with joints to spare for the task
            (:func:`~armcal.compensate.posture.is_redundant`), the posture each row's solution is
            chosen nearest to: its start joints where given, else home; None otherwise.
        held: (n,) bool, the joints kept where the start (or home) puts them; None: none.
        rule: the posture rule in words ("" without one).
    """

    cal: object
    robot: object
    family: str | None
    P_des: np.ndarray
    R_des: np.ndarray | None
    T_des: np.ndarray
    tools: np.ndarray
    target: np.ndarray
    session: np.ndarray
    requested: np.ndarray
    given: np.ndarray
    home: np.ndarray
    settings: CompensationSettings
    ik: ConfiguredIK
    posture: np.ndarray | None = None
    held: np.ndarray | None = None
    rule: str = ""

    @classmethod
    def of(cls, cal, P_des, R_des, q_start, labels: tuple, settings: CompensationSettings, *, requested=None, home=None,
           start_name: str = "the start joints") -> tuple["Request", np.ndarray]:
        """The request of desired poses in the base frame (P_des (N, 3) mm, R_des (N, 3, 3) or
        None) with start joints (N, 6) rad or None (NaN rows: none), ``labels`` ``(session,
        target)`` (N,) each and requested flags (N, 3) (0 = free); returns it and the (N, 6)
        start joints (NaN where there are none). ``start_name`` names the start joints in the
        posture rule (e.g. "the program's joints")."""
        sess, tgt = labels
        geo = cal.geometric_
        robot = geo.robot
        family = configuration_family(robot)
        n = len(P_des)
        tools = geo.tool_matrices_numpy(tgt, n)
        q_start = np.full((n, robot.n_joints), np.nan) if q_start is None else np.array(q_start, dtype=np.float64)
        given = np.isfinite(q_start).all(axis=1)
        req = np.zeros((n, 3), dtype=np.int8) if requested is None else np.array(requested, dtype=np.int8)
        if family is not None and given.any():
            start_flags = configuration_flags(q_start[given], robot, family)
            req[given] = np.where(req[given] == 0, start_flags, req[given])
        held = held_mask(robot, settings.hold_joints)
        n_held = 0 if held is None else int(held.sum())
        redundant = is_redundant(robot.n_joints, n_held, R_des is not None)
        h = home_joints(cal, home)
        posture = np.where(given[:, None], q_start, h) if redundant else None
        rule = posture_rule(given, start_name, home_source(cal, home)) if redundant else ""
        ik = ConfiguredIK(robot, family, R_des is not None, settings, held=held, posture=redundant)
        request = cls(cal, robot, family, P_des, R_des, desired_poses(P_des, R_des), tools, tgt, sess, req, given,
                      h, settings, ik, posture, held, rule)
        return request, q_start

    @property
    def n(self) -> int:
        return len(self.P_des)

    @property
    def orientation(self) -> bool:
        """The poses' orientations count (not a position-only request)."""
        return self.R_des is not None

    def subset(self, rows: np.ndarray, *, requested: np.ndarray | None = None) -> "Request":
        """The request of the rows ``rows`` (an index array, repeats allowed), with other
        requested flags where ``requested`` (len(rows), 3) is given."""
        pick = lambda a: None if a is None else a[rows]  # noqa: E731
        return replace(self, P_des=self.P_des[rows], R_des=pick(self.R_des), T_des=self.T_des[rows], tools=self.tools[rows],
                       target=self.target[rows], session=self.session[rows], given=self.given[rows],
                       requested=self.requested[rows] if requested is None else requested, posture=pick(self.posture))


class Verdicts:
    """Status and reason of every row; rows start ``ok`` and are refused once."""

    def __init__(self, n: int):
        self.status = np.full(n, Status.OK.value, dtype=object)
        self.reason = np.full(n, "", dtype=object)

    def refuse(self, i: int, status: Status, reason: str) -> None:
        self.status[i], self.reason[i] = status.value, reason

    def pending(self) -> np.ndarray:
        """Indices of the rows not refused (yet)."""
        return np.flatnonzero(self.status == Status.OK.value)


@dataclass
class Solved:
    """The model's solve of every row (N rows; rows not solved keep their start and NaN residuals)."""

    q: np.ndarray
    e_mm: np.ndarray
    e_deg: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    exact: np.ndarray  # (N,) the row's solve used the model's Jacobian
    landed: np.ndarray | None = None  # (N, 3) configuration flags of q where the refusal rules found them
    has_landed: np.ndarray | None = None  # (N,) rows whose ``landed`` holds the flags of their q

    @classmethod
    def unsolved(cls, q_start: np.ndarray) -> "Solved":
        """Every row at its start (N, 6) rad, with NaN residuals and no iterations."""
        n = len(q_start)
        return cls(q_start.copy(), np.full(n, np.nan), np.full(n, np.nan), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))

    def keep_flags(self, rows: np.ndarray, flags: np.ndarray) -> None:
        """Remember the configuration flags (len(rows), 3) of ``q[rows]``."""
        if self.landed is None:
            self.landed, self.has_landed = np.zeros((len(self.q), 3), dtype=np.int8), np.zeros(len(self.q), dtype=bool)
        self.landed[rows], self.has_landed[rows] = flags, True

    def flags(self, rows: np.ndarray, robot, family) -> np.ndarray:
        """(len(rows), 3) configuration flags of ``q[rows]``: those the refusal rules found, the
        rest computed (one FK pass fewer per solve)."""
        known = np.zeros(len(rows), dtype=bool) if self.has_landed is None else self.has_landed[rows]
        out = np.zeros((len(rows), 3), dtype=np.int8)
        if known.any():
            out[known] = self.landed[rows[known]]
        if not known.all():
            out[~known] = configuration_flags(self.q[rows[~known]], robot, family)
        return out

    def take(self, rows: np.ndarray, other: "Solved", idx: np.ndarray) -> None:
        """Take the solves ``other[idx]`` of a retry for the rows ``rows``."""
        for name in ("q", "e_mm", "e_deg", "iterations", "converged", "exact"):
            getattr(self, name)[rows] = getattr(other, name)[idx]
        if self.has_landed is not None:
            self.has_landed[rows] = False  # their q changed
        if other.has_landed is not None:
            fresh = other.has_landed[idx]
            self.keep_flags(rows[fresh], other.landed[idx[fresh]])

    def forget(self, rows: np.ndarray) -> None:
        """No joints and no solve for the rows ``rows``."""
        self.q[rows] = np.nan
        self.e_mm[rows] = self.e_deg[rows] = np.nan
        self.iterations[rows], self.converged[rows] = 0, False
        if self.has_landed is not None:
            self.has_landed[rows] = False


@dataclass
class Withheld:
    """Refusals of the skeleton's IK withheld while the model's solve tries the rows from the
    skeleton's nearest approach: (rows, status values, reason texts)."""

    rows: np.ndarray
    status: np.ndarray
    text: np.ndarray

    @classmethod
    def none(cls) -> "Withheld":
        return cls(np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object), np.zeros(0, dtype=object))

    def mask(self, n: int) -> np.ndarray | None:
        """(n,) the rows started from an approach (None: none)."""
        if not self.rows.size:
            return None
        out = np.zeros(n, dtype=bool)
        out[self.rows] = True
        return out


class Progress:
    """What changes during one compensation call, changed only through its methods.

    Attributes:
        q_start: (N, 6) each row's start joints (rad; NaN where none).
        verdicts: status and reason of every row.
        solved: the model's solve of every row (set by the first solve).
        filled: (N,) rows whose start came from the skeleton's IK.
        withheld: the skeleton's refusals of rows started from its nearest approach.
        lost: rows given back their withheld refusal (:meth:`give_back`).
    """

    def __init__(self, q_start: np.ndarray):
        n = len(q_start)
        self.q_start = q_start
        self.verdicts = Verdicts(n)
        self.solved: Solved | None = None
        self.filled = np.zeros(n, dtype=bool)
        self.withheld = Withheld.none()
        self.lost = np.zeros(0, dtype=np.int64)

    def approach(self) -> np.ndarray | None:
        """(N,) rows started from the skeleton's nearest approach (None: none)."""
        return self.withheld.mask(len(self.q_start))

    def adopt(self, rows: np.ndarray, other: Solved, idx: np.ndarray, *, start: np.ndarray | None = None, verdicts: Verdicts | None = None) -> None:
        """A retry's solves ``other[idx]`` become the rows ``rows``' solution, with their new start
        joints ``start`` (len(rows), 6) where given, served (``ok``) or, with ``verdicts``, with
        the retry's verdicts of ``idx``."""
        self.solved.take(rows, other, idx)
        if start is not None:
            self.q_start[rows] = start
        if verdicts is None:
            self.verdicts.status[rows], self.verdicts.reason[rows] = Status.OK.value, ""
        else:
            self.verdicts.status[rows], self.verdicts.reason[rows] = verdicts.status[idx], verdicts.reason[idx]

    def give_back(self) -> None:
        """Rows started from an approach that the model did not serve either keep the skeleton's
        refusal, and no joints, as before the approach (recorded in ``lost``)."""
        w = self.withheld
        if not w.rows.size:
            return
        refused = self.verdicts.status[w.rows] != Status.OK.value
        lost = w.rows[refused]
        for i, st, text in zip(lost, w.status[refused], w.text[refused]):
            self.verdicts.refuse(i, Status(st), str(text))
        self.q_start[lost] = np.nan
        self.solved.forget(lost)
        self.lost = lost
