"""The geometric (skeleton) model: identified kinematics plus a base frame per tracker session and a
tool frame per measured target.

``T_meas_target = bases[session] · T_base_flange(q) · tools[target]`` (mm). This is the physical
prior of the hybrid calibrator and the whole model of the ``nominal`` / ``frames`` / ``lm`` methods.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from armcal.errors import ArmcalError
from armcal.geometry.kinematics import forward_kinematics
from armcal.model.joint_errors import JointErrorModel
from armcal.model.robot import Frame, Robot

__all__ = ["GeometricModel"]


def _resolve(labels, known: dict, kind: str, n: int) -> np.ndarray:
    """Map row labels to known frame names. A model with one frame serves data with one label of
    any name (a campaign relabelled); data with several labels must name known frames only: an
    unknown label beside others is another tracker placement (or target) that the one frame does
    not describe, and mapping it there would give errors of metres."""
    names = list(known)
    if labels is None:
        return np.full(n, names[0], dtype=object)
    if isinstance(labels, str) or np.ndim(labels) == 0:  # one label for every row
        labels = np.full(n, str(labels), dtype=object)
    labels = np.asarray(labels).astype(str).astype(object)
    missing = sorted(set(labels.tolist()) - set(names))
    if missing:
        if len(names) == 1 and len(set(labels.tolist())) == 1:
            return np.full(n, names[0], dtype=object)
        raise ArmcalError(
            f"{kind} {', '.join(missing)} not in the model (it has {', '.join(names)}); "
            + ("use --refit-base to register a new tracker placement" if kind == "session" else "calibrate with that target")
        )
    return labels


@dataclass
class GeometricModel:
    """Kinematics (a :class:`Robot`, possibly with Hayati betas) and frames.

    Attributes:
        robot: the kinematic table and convention; its own ``tool``/``base`` fields are ignored here.
        bases: session name → (4, 4) ``T_meas_base`` (mm).
        tools: target name → (4, 4) ``T_flange_target`` (mm).
        joints: optional :class:`JointErrorModel` (gear harmonics, gravity compliance): the arm
            sits at ``q + δq(q)``.
    """

    robot: Robot
    bases: dict = field(default_factory=dict)
    tools: dict = field(default_factory=dict)
    joints: JointErrorModel | None = None

    @classmethod
    def nominal(cls, robot: Robot, sessions=("default",), targets=("default",)) -> "GeometricModel":
        """The robot file as it stands: its base and tool for every session and target."""
        return cls(robot, {s: robot.base_matrix() for s in sessions}, {t: robot.tool_matrix() for t in targets})

    def copy(self) -> "GeometricModel":
        joints = None if self.joints is None else replace(self.joints, coefficients=self.joints.coefficients.copy())
        return replace(self, bases={k: np.array(v) for k, v in self.bases.items()}, tools={k: np.array(v) for k, v in self.tools.items()}, joints=joints)

    def effective_q(self, q: torch.Tensor) -> torch.Tensor:
        """Where the arm really is for commanded joints q (rad): ``q + δq(q)`` (q itself without a joint model)."""
        return q if self.joints is None else q + self.joints.delta_q(q)

    def effective_q_numpy(self, q: np.ndarray) -> np.ndarray:
        """:meth:`effective_q` in NumPy float64 for a few rows (q (N, n) rad, an array)."""
        return q if self.joints is None else q + self.joints.delta_q_numpy(q)

    def resolve_sessions(self, session, n: int) -> np.ndarray:
        return _resolve(session, self.bases, "session", n)

    def resolve_targets(self, target, n: int) -> np.ndarray:
        return _resolve(target, self.tools, "target", n)

    @staticmethod
    def _stack(frames: dict, labels: np.ndarray) -> np.ndarray:
        """(N, 4, 4) float64 frames of the (resolved) labels, read-only (one frame: a broadcast
        view, no per-row lookup)."""
        if len(frames) == 1:
            return np.broadcast_to(np.asarray(next(iter(frames.values())), dtype=np.float64), (len(labels), 4, 4))
        names = list(frames)
        lookup = {k: i for i, k in enumerate(names)}
        stack = np.stack([np.asarray(frames[k], dtype=np.float64) for k in names])
        out = stack[np.fromiter((lookup[x] for x in labels), dtype=np.int64, count=len(labels))]
        out.flags.writeable = False
        return out

    def tool_matrices(self, target, n: int) -> torch.Tensor:
        """(N, 4, 4) ``T_flange_target`` of each row, a new tensor."""
        return torch.from_numpy(np.array(self.tool_matrices_numpy(target, n)))

    def tool_matrices_numpy(self, target, n: int) -> np.ndarray:
        """:meth:`tool_matrices` as a read-only NumPy array (mm), for NumPy callers."""
        return self._stack(self.tools, self.resolve_targets(target, n))

    def base_target(self, q, target=None) -> torch.Tensor:
        """(N, 4, 4) ``T_base_target`` (mm) for joints q (N, n) rad (mm for a prismatic joint), float64."""
        q = q if isinstance(q, torch.Tensor) else torch.as_tensor(np.asarray(q, dtype=np.float64))
        tools = self.tool_matrices(target, len(q))
        return forward_kinematics(self.effective_q(q), self.robot.dh_table(), self.robot.convention, tool=tools, prismatic=self.robot.prismatic)

    def base_matrices(self, session, n: int) -> torch.Tensor:
        """(N, 4, 4) ``T_meas_base`` of each row, a new tensor."""
        return torch.from_numpy(np.array(self._stack(self.bases, self.resolve_sessions(session, n))))

    def to_base(self, P_meas, R_meas=None, session=None) -> tuple[np.ndarray, np.ndarray | None]:
        """Poses mapped from the tracker (measurement) frame into the robot base frame of their
        session: ``T_base = T_meas_baseᵀ · T_meas``.

        Args:
            P_meas: (N, 3) positions in the tracker frame (mm).
            R_meas: optional (N, 3, 3) rotations in the tracker frame.
            session: one label, (N,) labels, or None for the only session.
        Returns:
            ``(P (N, 3) mm, R (N, 3, 3) or None)`` in the robot base frame.
        """
        P_meas = np.asarray(P_meas, dtype=np.float64)
        B = self._stack(self.bases, self.resolve_sessions(session, len(P_meas)))
        Rb = B[:, :3, :3].transpose(0, 2, 1)
        P = np.einsum("nij,nj->ni", Rb, P_meas - B[:, :3, 3])
        R = None if R_meas is None else Rb @ np.asarray(R_meas, dtype=np.float64)
        return P, R

    def to_tracker(self, P_base, R_base=None, session=None) -> tuple[np.ndarray, np.ndarray | None]:
        """The inverse of :meth:`to_base`: robot-base-frame poses into the session's tracker frame (mm)."""
        P_base = np.asarray(P_base, dtype=np.float64)
        B = self._stack(self.bases, self.resolve_sessions(session, len(P_base)))
        P = np.einsum("nij,nj->ni", B[:, :3, :3], P_base) + B[:, :3, 3]
        R = None if R_base is None else B[:, :3, :3] @ np.asarray(R_base, dtype=np.float64)
        return P, R

    def pose(self, q, session=None, target=None) -> tuple[np.ndarray, np.ndarray]:
        """Predicted target pose in the measurement frame: (P (N, 3) mm, R (N, 3, 3))."""
        T = self.base_matrices(session, len(q)) @ self.base_target(q, target)
        return T[:, :3, 3].numpy(), T[:, :3, :3].numpy()

    def identified_robot(self, session=None, target=None) -> Robot:
        """The robot file of this model: kinematics plus the first (or named) base and tool."""
        s = session or next(iter(self.bases))
        t = target or next(iter(self.tools))
        return replace(self.robot, base=Frame.from_matrix(self.bases[s]), tool=Frame.from_matrix(self.tools[t]))

    def to_dict(self) -> dict:
        return {
            "bases": {k: np.asarray(v).tolist() for k, v in self.bases.items()},
            "tools": {k: np.asarray(v).tolist() for k, v in self.tools.items()},
            "joint_errors": None if self.joints is None else self.joints.to_dict(),
        }

    @classmethod
    def from_dict(cls, robot: Robot, d: dict) -> "GeometricModel":
        def frames(x):
            out = {}
            for k, v in x.items():
                a = np.asarray(v, dtype=np.float64)
                if a.shape != (4, 4) or not np.all(np.isfinite(a)):
                    raise ValueError(f"frame {k!r} is not a finite 4x4 matrix")
                out[str(k)] = a
            if not out:
                raise ValueError("no frames")
            return out

        joints = d.get("joint_errors")
        return cls(robot, frames(d["bases"]), frames(d["tools"]), None if not joints else JointErrorModel.from_dict(joints))
