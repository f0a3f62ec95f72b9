"""A fitted model's forward pass and its predictions: the gp method's and the residual stack's
modules beside :class:`~armcal.learning.forward.HybridForward`, and :class:`Predictor`.

:func:`build_forward` makes the one ``torch.nn.Module`` of a fitted state (``module(q (N, n) rad,
tool (N, 4, 4) mm, base (N, 4, 4) or None) → (N, 4, 4)``, float64); :class:`Predictor` runs it on
NumPy joints in chunks (or its NumPy twin on a few poses) and gives the skeleton's pose and the
base-frame residuals the fit stages learn from. The fit stages and
:meth:`~armcal.calibrator.Calibrator.predict` predict through the same :class:`Predictor`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from armcal._threads import limit_threads, worker_pool
from armcal.data.measurements import Measurements
from armcal.errors import ArmcalError
from armcal.geometry.rotations import make_pose, rotation_error, so3_exp
from armcal.learning.encoding import stroke_scaling
from armcal.learning.forward import FEW_POSES, HybridForward
from armcal.learning.gp import ResidualGP
from armcal.learning.stack import ResidualStack
from armcal.model.geometric import GeometricModel

__all__ = ["GPForward", "StackForward", "Predictor", "build_forward", "skeleton_base", "base_residuals"]

_CHUNK = 4096  # poses per forward call: the float64 encoding (3 MB) stays in cache (docs/performance-notes.md)
_GP_CHUNK = 2048  # the gp method's prediction holds a (chunk × training poses) kernel: ~50 MB at 3,000 poses


def _frames_numpy(frames: dict, label, resolve, n: int) -> np.ndarray:
    """The (4, 4) frame when every row names one (None: the model's first, as ``resolve`` reads
    it), else the (N, 4, 4) stack of the rows' frames; ``resolve(label, n)`` maps row labels to names."""
    if label is None:
        return np.asarray(next(iter(frames.values())), dtype=np.float64)
    labels = resolve(label, n)
    if len(labels) and all(x == labels[0] for x in labels):
        return np.asarray(frames[labels[0]], dtype=np.float64)
    return np.asarray([frames[x] for x in labels], dtype=np.float64).reshape(-1, 4, 4)


class GPForward(torch.nn.Module):
    """The ``gp`` method's forward pass: the skeleton's pose (:class:`HybridForward` without
    networks) corrected by the GP's mean residual, ``P = P_t + ΔP`` (mm), ``R = Exp(δψ)·R_t``,
    then optionally the session's base frame; differentiable in q (float64). Not TorchScript-able."""

    def __init__(self, skeleton: HybridForward, gp: ResidualGP):
        super().__init__()
        self.skeleton = skeleton
        self.gp = gp

    def __prepare_scriptable__(self):  # torch.jit.script calls this first: one clear line instead of a TorchScript traceback
        raise ArmcalError("a gp model has no TorchScript form (its GP runs in Python): export urdf, toml or dh-table (the skeleton), or use the model directory")

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P, R = self.skeleton.skeleton_pose(q, tool)
        dP, dpsi = self.gp.predict_torch(self.skeleton.learning_q(q))
        P = P + dP.to(P.dtype)
        if dpsi is not None:
            R = so3_exp(dpsi.to(R.dtype)) @ R
        T = make_pose(R, P)
        return T if base is None else base @ T


class StackForward(torch.nn.Module):
    """The forward pass of a model with a residual stack: the skeleton's and the networks' poses
    (:class:`HybridForward`) combined by the stack's GP means (:class:`StackMeans`), then
    optionally the session's base frame;
    differentiable in q (float64) and TorchScript-able (the export scripts it)."""

    def __init__(self, hybrid: HybridForward, stack: ResidualStack):
        super().__init__()
        self.hybrid = hybrid
        self.means = stack.module()

    def skeleton_pose(self, q: torch.Tensor, tool: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.hybrid.skeleton_pose(q, tool)

    def pose_numpy(self, q: np.ndarray, tool: np.ndarray, base: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """The few-pose NumPy twin of :meth:`forward` as ``(P (N, 3) mm, R (N, 3, 3))``: the
        hybrid's NumPy pass (:meth:`HybridForward.pose_numpy`, None where it does not apply)
        combined by :meth:`StackMeans.forward_numpy`."""
        parts = self.hybrid.pose_numpy(q, tool, with_skeleton=True)
        if parts is None:
            return None
        P, R = self.means.forward_numpy(q, *parts)
        if base is not None:
            Rb = base[..., :3, :3]
            P, R = (Rb @ P[..., None])[..., 0] + base[..., :3, 3], Rb @ R
        return np.ascontiguousarray(P), np.ascontiguousarray(R)

    def forward(self, q: torch.Tensor, tool: torch.Tensor, base: torch.Tensor | None = None) -> torch.Tensor:
        P_t, R_t = self.hybrid.skeleton_pose(q, tool)
        P_n, R_n = self.hybrid.corrected_pose(q, tool, (P_t, R_t))  # the chain once for both
        P, R = self.means(self.hybrid.learning_q(q), P_t, R_t, P_n.to(P_t.dtype), R_n.to(R_t.dtype))
        T = make_pose(R, P)
        if base is None:
            return T
        return base @ T


def build_forward(method: str, geometric: GeometricModel, *, networks=None, kept: dict | None = None, region=None, gp: ResidualGP | None = None, stack: ResidualStack | None = None) -> torch.nn.Module:
    """The forward module of a fitted state: :class:`HybridForward` (no skeleton for ``dnn``),
    wrapped in :class:`GPForward` for the ``gp`` method or :class:`StackForward` with a stack."""
    skeleton = method != "dnn"
    stroke = None if skeleton else stroke_scaling(geometric.robot.limits(), geometric.robot.prismatic)  # dnn: no skeleton, the learners' angles still
    module = HybridForward(geometric.robot if skeleton else None, geometric.joints, networks, kept, region, stroke)
    if method == "gp":
        module = GPForward(module, gp)
    elif stack is not None:
        module = StackForward(module, stack)
    return module


def skeleton_base(geometric: GeometricModel, method: str, q: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
    """The skeleton's ``T_base_target`` at joints q (N, n) rad as (P (N, 3) mm, R (N, 3, 3));
    zero and identity for ``dnn`` (no skeleton)."""
    n = len(q)
    if method == "dnn":
        return np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    with torch.inference_mode():
        T = geometric.base_target(q, target).numpy()
    return T[:, :3, 3], T[:, :3, :3]


def base_residuals(geometric: GeometricModel, method: str, data: Measurements, P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """Base-frame residuals of predictions (P (N, 3) mm, R (N, 3, 3)) against ``data``:
    ``dP = P_meas_base − P`` (mm) and ``dpsi = rotation_error(R_meas_base, R)`` (rad, None
    on position-only data); ``dnn`` has no base frame (the tracker's is used)."""
    if method == "dnn":
        P_mb, R_mb = data.position, data.rotation
    else:
        P_mb, R_mb = geometric.to_base(data.position, data.rotation, data.session)
    dpsi = None
    if data.has_orientation and R_mb is not None:
        dpsi = rotation_error(torch.as_tensor(R_mb, dtype=torch.float64), torch.as_tensor(R, dtype=torch.float64)).numpy()
    return P_mb - P, dpsi


@dataclass(frozen=True)
class Predictor:
    """A fitted state's poses on NumPy joints.

    Attributes:
        module: the forward module (:func:`build_forward`).
        geometric: the skeleton (its tools, bases and frames).
        method: the calibration method (``dnn`` has no skeleton).
        num_threads: torch threads of each call (None: torch's setting).
    """

    module: torch.nn.Module
    geometric: GeometricModel
    method: str
    num_threads: int | None = 1

    @classmethod
    def of(cls, method: str, geometric: GeometricModel, *, num_threads: int | None = 1, **parts) -> "Predictor":
        """The predictor of a state given by its parts (:func:`build_forward`'s keywords)."""
        return cls(build_forward(method, geometric, **parts), geometric, method, num_threads)

    def pose(self, q: np.ndarray, target=None, session=None, *, tracker: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(P (N, 3) mm, R (N, 3, 3)) of the forward model at q (N, n) rad, in the base frame or
        (``tracker``) the session's; cache-sized chunks are several times faster than one huge batch."""
        n = len(q)
        model = self.module
        geo = self.geometric
        if n <= FEW_POSES and isinstance(model, (HybridForward, StackForward)):  # a few poses: the NumPy twin of the same pass
            tool = _frames_numpy(geo.tools, target, geo.resolve_targets, n)
            base = _frames_numpy(geo.bases, session, geo.resolve_sessions, n) if tracker else None
            with limit_threads(self.num_threads):
                pose = model.pose_numpy(q, tool, base)
            if pose is not None:  # None: not applicable
                return pose
        tools = geo.tool_matrices(target, n)
        bases = geo.base_matrices(session, n) if tracker else None
        qt = torch.as_tensor(q)
        c = _GP_CHUNK if isinstance(model, (GPForward, StackForward)) else _CHUNK
        P, R = np.empty((n, 3)), np.empty((n, 3, 3))

        def chunk(i: int) -> None:
            with torch.inference_mode():  # thread-local: entered in each worker
                T = model(qt[i : i + c], tools[i : i + c], None if bases is None else bases[i : i + c]).numpy()
            P[i : i + c], R[i : i + c] = T[:, :3, 3], T[:, :3, :3]

        threads = 1 if self.num_threads is None else min(int(self.num_threads), -(-n // c))
        if threads > 1:  # the chunks split among worker threads, each on one torch and BLAS thread: the same numbers as one thread
            with limit_threads(1, blas=True):
                list(worker_pool(threads, "chunks").map(chunk, range(0, n, c)))
            return P, R
        with limit_threads(self.num_threads):
            for i in range(0, n, c):
                chunk(i)
        return P, R

    def skeleton_base(self, q: np.ndarray, target) -> tuple[np.ndarray, np.ndarray]:
        """The skeleton's base-frame pose (:func:`skeleton_base`)."""
        return skeleton_base(self.geometric, self.method, q, target)

    def base_residuals(self, data: Measurements, P: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Base-frame residuals of (P, R) against ``data`` (:func:`base_residuals`)."""
        return base_residuals(self.geometric, self.method, data, P, R)
