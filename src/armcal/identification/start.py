"""Closed-form starting frames for the identification: no hand-given guess of the tracker placement."""

from __future__ import annotations

import numpy as np
import torch

from armcal.data.measurements import Measurements
from armcal.geometry.kinematics import forward_kinematics
from armcal.geometry.rotations import rigid_registration, special_procrustes
from armcal.model.geometric import GeometricModel

__all__ = ["initial_bases", "initial_frames"]


def initial_frames(model: GeometricModel, meas: Measurements, iterations: int = 12) -> GeometricModel:
    """Base frames by rigid registration and tools by linear least squares, alternated.

    Works from any tracker placement: the registration is global, so no guess is needed.
    """
    m = model.copy()
    q = torch.as_tensor(meas.q)
    F = forward_kinematics(q, m.robot.dh_table(), m.robot.convention, prismatic=m.robot.prismatic).numpy()  # T_base_flange
    sessions = m.resolve_sessions(meas.session, meas.n)
    targets = m.resolve_targets(meas.target, meas.n)
    for _ in range(iterations):
        Tl = np.stack([m.tools[t] for t in targets])
        pts = np.einsum("nij,nj->ni", F[:, :3, :3], Tl[:, :3, 3]) + F[:, :3, 3]
        for s in m.bases:
            rows = sessions == s
            if rows.sum() >= 3:
                m.bases[s] = rigid_registration(pts[rows], meas.position[rows])
        B = np.stack([m.bases[s] for s in sessions])
        for t in m.tools:
            rows = targets == t
            Rb, tb = B[rows, :3, :3], B[rows, :3, 3]
            A = np.einsum("nij,njk->nik", Rb, F[rows, :3, :3]).reshape(-1, 3)
            b = (meas.position[rows] - np.einsum("nij,nj->ni", Rb, F[rows, :3, 3]) - tb).reshape(-1)
            p = np.linalg.lstsq(A, b, rcond=None)[0]
            T = m.tools[t].copy()
            T[:3, 3] = p
            if meas.rotation is not None:
                Mt = np.einsum("nji,njk,nkl->il", F[rows, :3, :3], Rb, meas.rotation[rows])
                T[:3, :3] = special_procrustes(torch.as_tensor(Mt)).numpy()
            m.tools[t] = T
    return m


def initial_bases(model: GeometricModel, meas: Measurements) -> GeometricModel:
    """Base frames only, by rigid registration of the predicted target points (kinematics and
    tools kept): a new tracker placement. Sessions with fewer than 3 poses keep their frame."""
    m = model.copy()
    F = m.base_target(meas.q, meas.target).numpy()
    sessions = m.resolve_sessions(meas.session, meas.n)
    for s in m.bases:
        rows = sessions == s
        if rows.sum() >= 3:
            m.bases[s] = rigid_registration(F[rows, :3, 3], meas.position[rows])
    return m

