"""Small shared fixtures for the tests: synthetic campaigns with a known truth."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from armcal.data.measurements import Measurements
from armcal.model.robot import load_robot
from armcal.geometry.rotations import pose_from_xyz_rpy


def paper_truth_dh(robot):
    """Section 3.4 of the paper: lengths +0.5 %, angles +1.0°."""
    dh = robot.dh_table().numpy().copy()
    dh[:, [0, 2]] *= 1.005
    dh[:, [1, 3]] += math.radians(1.0)
    return dh


def tracker_campaign(robot_name="staubli_tx2_90l", n=300, seed=0, noise_mm=0.0, noise_deg=0.0, orientation=True, dh=None, sessions=1):
    """A campaign of a perturbed arm seen from a tracker far from the base, with an unknown tool."""
    robot = load_robot(robot_name)
    rng = np.random.default_rng(seed)
    true_dh = paper_truth_dh(robot) if dh is None else dh
    true = robot.with_dh_table(true_dh)
    lim = robot.limits()
    lim = np.clip(lim, -math.radians(170), math.radians(170))
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(n, 6))
    bases = [
        pose_from_xyz_rpy([2500.0 - 700 * k, -800.0 + 1500 * k, -300.0], [math.radians(2), math.radians(-1), math.radians(130 - 70 * k)]).numpy()
        for k in range(sessions)
    ]
    tool = pose_from_xyz_rpy([3.0, -4.0, 120.0], [0.3, -0.2, 1.0]).numpy()
    session = np.array([f"s{k % sessions + 1}" for k in range(n)], dtype=object) if sessions > 1 else None
    F = true.fk(q, base=False, tool=False).numpy()
    B = np.stack([bases[k % sessions] for k in range(n)])
    T = B @ F @ tool
    P = T[:, :3, 3] + rng.normal(0.0, noise_mm, size=(n, 3))
    R = T[:, :3, :3]
    if noise_deg:
        from armcal.geometry.rotations import so3_exp
        import torch

        R = so3_exp(torch.as_tensor(rng.normal(0.0, math.radians(noise_deg), size=(n, 3)))).numpy() @ R
    meas = Measurements(q=q, position=P, rotation=R if orientation else None, session=session)
    return robot, true, meas, {"bases": bases, "tool": tool}


def find_series_c() -> Path | None:
    """The real UR10 data beside the checkout (shared/ is a sibling of the repo in CI and here)."""
    here = Path(__file__).resolve().parent
    for up in [here, *here.parents]:
        cand = up / "shared" / "data" / "ipa-robot-accuracy" / "Series_C" / "measurements_random_poses.csv"
        if cand.is_file():
            return cand
    return None


KR6_LIKE_TOML = """
# a KUKA KR 6 R900-like arm (standard DH): shoulder offset a1, elbow offset a3, spherical wrist;
# no configuration family, so no named flags
name = "kr6_like"
convention = "standard"
home = [0.0, -90.0, 90.0, 0.0, 45.0, 0.0]
[[joint]]
a = 25.0
alpha = -90.0
d = 400.0
theta = 0.0
min = -170.0
max = 170.0
[[joint]]
a = 455.0
alpha = 0.0
d = 0.0
theta = 0.0
min = -190.0
max = 45.0
[[joint]]
a = 35.0
alpha = -90.0
d = 0.0
theta = -90.0
min = -120.0
max = 156.0
[[joint]]
a = 0.0
alpha = 90.0
d = 420.0
theta = 0.0
min = -185.0
max = 185.0
[[joint]]
a = 0.0
alpha = -90.0
d = 0.0
theta = 0.0
min = -120.0
max = 120.0
[[joint]]
a = 0.0
alpha = 0.0
d = 80.0
theta = 0.0
min = -350.0
max = 350.0
"""


# Elementary homogeneous transforms (rad, mm), written out by hand: the independent twins that
# kinematics tests multiply to check armcal's own chains.


def rx(t):
    """(4, 4) rotation about x by t rad: the textbook matrix, for hand-worked products of a chain."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def ry(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def rz(t):
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def tx(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def tz(z):
    T = np.eye(4)
    T[2, 3] = z
    return T
