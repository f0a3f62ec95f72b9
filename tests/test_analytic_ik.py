"""Closed-form inverse kinematics (armcal.geometry.analytic_ik): round trips through the DH forward
kinematics on random joints for the Stäubli TX2-90L and the UR10, both DH conventions, the eight
branches and their configuration flags, the structure test, and compensation seeded by it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from armcal.geometry.analytic_ik import analytic_ik, fit_structure, modified_to_standard
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_naive
from armcal.geometry.rotations import rotation_error
from armcal.model.configuration import configuration_flags
from armcal.model.robot import load_robot

ARMS = {"staubli_tx2_90l": "spherical_wrist", "ur10": "ur"}
BUILT_IN = {**ARMS, "ur10e": "ur", "ur3e": "ur", "ur5": "ur", "ur5e": "ur"}


def _fk(q, dh, convention):
    return forward_kinematics(torch.as_tensor(q), torch.as_tensor(dh), convention).numpy()


def _round_trip_errors(q8, ok, T, dh, convention):
    """Position (mm) and orientation (rad) errors of FK(IK(T)) against T, over the valid solutions."""
    T8 = _fk(np.nan_to_num(q8), dh, convention)
    e_p = np.linalg.norm(T8[..., :3, 3] - T[..., None, :3, 3], axis=-1)
    R = torch.as_tensor(np.broadcast_to(T[..., None, :3, :3], T8[..., :3, :3].shape).copy())
    e_r = torch.linalg.vector_norm(rotation_error(R, torch.as_tensor(T8[..., :3, :3])), dim=-1).numpy()
    return e_p[ok], e_r[ok]


def _as_modified(dh_std: np.ndarray, a0: float = 0.0, alpha0: float = 0.0) -> np.ndarray:
    """A modified-DH table of the standard chain (its last link has a = alpha = 0), preceded by
    ``Rx(alpha0)·Tx(a0)`` — written by hand, not by the code under test."""
    mod = np.zeros_like(dh_std)
    mod[:, 2:4] = dh_std[:, 2:4]
    mod[1:, [0, 1, 4]] = dh_std[:-1, [0, 1, 4]]
    mod[0, 0], mod[0, 1] = a0, alpha0
    return mod


@pytest.mark.parametrize("name", list(BUILT_IN))
def test_round_trip_eight_branches_and_flags(name):
    robot = load_robot(name)
    dh = robot.dh_table().numpy()
    arm = fit_structure(dh, robot.convention)
    assert arm is not None and arm.structure == BUILT_IN[name] and arm.exact
    rng = np.random.default_rng(7)
    q = rng.uniform(-math.pi, math.pi, (400, 6))
    T = _fk(q, dh, robot.convention)
    q8, ok = analytic_ik(arm, T)
    assert q8.shape == (400, 8, 6) and ok.shape == (400, 8) and q8.dtype == np.float64
    e_p, e_r = _round_trip_errors(q8, ok, T, dh, robot.convention)
    assert e_p.max() < 1e-9 and e_r.max() < 1e-9
    assert np.all(np.isnan(q8[~ok]))
    # the joints the poses came from are among the solutions (modulo 2π)
    d = np.abs(np.remainder(q8 - q[:, None] + math.pi, 2 * math.pi) - math.pi).max(-1)
    assert np.all(np.nanmin(d, axis=1) < 1e-7)
    # where all eight exist they are distinct, and their flags are the eight combinations
    full = ok.all(axis=1)
    assert full.mean() > 0.7
    flags = configuration_flags(q8[full], robot)
    codes = ((flags + 1) // 2 * np.array([4, 2, 1])).sum(-1)
    assert all(sorted(c) == list(range(8)) for c in codes.tolist())
    gaps = np.abs(np.remainder(q8[full][:, :, None] - q8[full][:, None] + math.pi, 2 * math.pi) - math.pi).max(-1)
    assert np.all(gaps + np.eye(8) * 10 > 1e-6)


def test_pose_by_hand_tx2_home():
    """The TX2 home (0, 0, 90, 0, 90, 0)° by hand: wrist centre at x = 50 + 550 = 600 mm, z = 500 mm
    (upper arm up, forearm level, d3 = 50 mm to the side), flange 100 mm below it."""
    robot = load_robot("staubli_tx2_90l")
    arm = fit_structure(robot.dh_table(), robot.convention)
    T = np.eye(4)
    T[:3, :3] = [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]  # tool z pointing down
    T[:3, 3] = [600.0, 50.0, 400.0]
    np.testing.assert_allclose(forward_kinematics_naive(np.radians([0, 0, 90, 0, 90, 0]), robot.dh_table().numpy()), T, atol=1e-9)
    q8, ok = analytic_ik(arm, T)
    home = np.radians([0, 0, 90, 0, 90, 0])
    assert np.min(np.abs(q8[ok] - home).max(-1)) < 1e-9


@pytest.mark.parametrize("name", list(ARMS))
def test_modified_convention_and_leading_shapes(name):
    robot = load_robot(name)
    dh_std = robot.dh_table().numpy()
    mod = _as_modified(dh_std, a0=20.0, alpha0=0.3)
    std, pre = modified_to_standard(mod)
    q = np.random.default_rng(3).uniform(-math.pi, math.pi, (2, 3, 6))
    T_mod = _fk(q, mod, "modified")
    np.testing.assert_allclose(pre @ _fk(q, std, "standard"), T_mod, atol=1e-9)
    arm = fit_structure(mod, "modified")
    assert arm is not None and arm.structure == ARMS[name]
    q8, ok = analytic_ik(arm, T_mod)
    assert q8.shape == (2, 3, 8, 6) and ok.shape == (2, 3, 8)
    e_p, e_r = _round_trip_errors(q8, ok, T_mod, mod, "modified")
    assert e_p.max() < 1e-9 and e_r.max() < 1e-9
    one, ok1 = analytic_ik(arm, T_mod[0, 0])  # a single pose: shape ()
    assert one.shape == (8, 6) and ok1.shape == (8,)
    np.testing.assert_allclose(one[ok1], q8[0, 0][ok[0, 0]])


def test_joint_offsets_and_tool_are_exact():
    """theta offsets on every joint and a last link with a, alpha, beta are solved exactly."""
    robot = load_robot("ur10")
    dh = robot.dh_table().numpy()
    dh[:, 3] = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6]
    dh[5, [0, 1, 4]] = [12.0, 0.2, 0.05]
    arm = fit_structure(dh, "standard")
    assert arm is not None and arm.exact
    q = np.random.default_rng(5).uniform(-math.pi, math.pi, (200, 6))
    T = _fk(q, dh, "standard")
    q8, ok = analytic_ik(arm, T)
    e_p, e_r = _round_trip_errors(q8, ok, T, dh, "standard")
    assert e_p.max() < 1e-9 and e_r.max() < 1e-9


def test_structure_test_tolerance_and_fallback():
    robot = load_robot("staubli_tx2_90l")
    dh = robot.dh_table().numpy()
    near = dh.copy()
    near[3, 0] += 0.2  # a4: 0.2 mm
    near[1, 4] = 1e-4  # a Hayati beta on the parallel pair
    near[4, 1] += 3e-4
    arm = fit_structure(near, "standard")
    assert arm is not None and not arm.exact
    assert arm.deviation_mm == pytest.approx(0.2) and arm.deviation_rad == pytest.approx(3e-4)
    assert arm.dh[3, 0] == 0.0 and arm.dh[1, 4] == 0.0 and arm.dh[4, 1] == pytest.approx(math.pi / 2)
    # the nearest ideal structure's solutions lie close to the near table's joints
    q = np.random.default_rng(2).uniform(-1.0, 1.0, (50, 6))
    q8, ok = analytic_ik(arm, _fk(q, near, "standard"))
    d = np.abs(np.remainder(q8 - q[:, None] + math.pi, 2 * math.pi) - math.pi).max(-1)
    assert np.median(np.nanmin(d, axis=1)) < 1e-2
    # tables that fit no structure: a twisted parallel pair, an offset wrist, seven joints
    off = dh.copy()
    off[1, 1] = math.radians(30.0)
    assert fit_structure(off, "standard") is None
    wrist = dh.copy()
    wrist[4, 2] = 80.0
    assert fit_structure(wrist, "standard") is None
    assert fit_structure(np.vstack([dh, dh[-1:]]), "standard") is None
    with pytest.raises(ValueError):
        fit_structure(dh, "craig")


def test_unreachable_pose_has_no_solution():
    robot = load_robot("ur10")
    arm = fit_structure(robot.dh_table(), robot.convention)
    T = np.eye(4)
    T[:3, 3] = [3000.0, 0.0, 0.0]
    q8, ok = analytic_ik(arm, T)
    assert not ok.any() and np.isnan(q8).all()


@pytest.mark.parametrize("name, config", [("staubli_tx2_90l", "righty,epositive,wpositive"), ("ur10", "shoulder_left,elbow_up,wrist_down")])
def test_compensation_takes_the_closed_form_and_falls_back(monkeypatch, name, config):
    """compensate_poses on a closed-form arm gives the same served joints as the numerical path (a
    skeleton outside the structures), in the same configurations."""
    from dataclasses import replace

    from armcal.calibrator import Calibrator
    from armcal.compensate import compensate_poses
    from armcal.compensate.configured_ik import analytic_arm
    from armcal.data import Targets
    from armcal.simulate import sample_joints, simulate

    robot = load_robot(name)
    meas, _ = simulate(robot, "realistic", 150, seed=3)
    cal = Calibrator(robot, method="lm", identification={"joint_errors": "none"}).fit(meas)
    assert analytic_arm(cal.geometric_.robot) is not None  # the identified skeleton fits
    q = sample_joints(robot, 30, np.random.default_rng(1))
    P, R = cal.predict(q)
    res = compensate_poses(cal, Targets(position=P, rotation=R), configuration=config)
    assert analytic_arm(replace(cal.geometric_.robot, joints=cal.geometric_.robot.joints[:5])) is None
    # the same solve with the closed form withheld (the numerical seeding path)
    monkeypatch.setattr("armcal.compensate.configured_ik.analytic_arm", lambda robot: None)
    ref = compensate_poses(cal, Targets(position=P, rotation=R), configuration=config)
    assert res.status.tolist() == ref.status.tolist()
    ok = res.ok
    assert ok.sum() >= 10
    np.testing.assert_allclose(res.q[ok], ref.q[ok], atol=1e-4)  # the same solutions (next to a wrist singularity q4, q6 trade µrad)
    assert set(res.configuration[ok]) == {config}
