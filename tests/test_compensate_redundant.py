"""Compensation of arms with joints to spare: the posture rule, held joints and the refusals on seven axes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armcal.cli.main import main
from armcal.compensate import compensate_poses, compensate_program
from armcal.compensate.posture import _pull, is_redundant, nearest_solutions
from armcal.compensate.skeleton_ik import skeleton_callbacks
from armcal.data import Targets
from armcal.errors import ArmcalError, DataError
from armcal.geometry.ik import central_difference_jacobian
from armcal.geometry.rotations import rotation_error_numpy
from armcal.model.robot import load_robot, parse_robot, robot_to_toml

TOL_RAD = math.radians(1e-5)


@pytest.fixture(scope="module")
def iiwa_cal():
    from armcal.calibrator import Calibrator
    from armcal.simulate import simulate

    meas, _ = simulate("kuka_iiwa14_r820", "realistic", 150, seed=2)
    return Calibrator("kuka_iiwa14_r820", method="lm", identification={"joint_errors": "none"}).fit(meas)


def _joints(robot, n, seed, margin=0.7):
    """(n, 7) joints in the middle ``margin`` of every range, joints 2, 4 and 6 at least 20° from
    zero (where the iiwa's axes 1 and 3, 3 and 5, 5 and 7 line up)."""
    lim = robot.limits()
    mid, half = lim.mean(axis=1), 0.5 * margin * (lim[:, 1] - lim[:, 0])
    q = mid - half + 2 * half * np.random.default_rng(seed).random((n, robot.n_joints))
    q[:, 1::2] = np.where(q[:, 1::2] < 0, -1.0, 1.0) * np.maximum(np.abs(q[:, 1::2]), math.radians(20.0))
    return q


def _plain(monkeypatch):
    """Compensation without the posture rule (the solve as it was before it)."""
    monkeypatch.setattr("armcal.compensate.request.is_redundant", lambda *a: False)


def test_the_posture_rule_takes_arms_with_joints_to_spare_and_leaves_six_axes_alone():
    assert is_redundant(7, 0, True) and is_redundant(7, 0, False) and is_redundant(5, 0, False) and is_redundant(4, 0, False)
    assert not is_redundant(6, 0, True) and not is_redundant(6, 0, False)  # six axes: the old path, bit for bit
    assert not is_redundant(7, 1, True) and is_redundant(7, 1, False) and is_redundant(6, 1, False)
    assert not is_redundant(5, 0, True) and not is_redundant(3, 0, False)


def test_nearest_solutions_agree_with_scipy_slsqp_on_the_iiwa_skeleton():
    from scipy.optimize import minimize

    robot = load_robot("kuka_iiwa14_r820")
    q_true = _joints(robot, 4, 3)  # the middle 70 % of every joint range
    q_ref = q_true + np.random.default_rng(4).normal(0.0, 0.15, q_true.shape)
    tools = np.broadcast_to(np.eye(4), (4, 4, 4)).copy()
    fw, jac = skeleton_callbacks(robot, tools)
    T = fw(q_true, np.arange(4))
    near = nearest_solutions(fw, jac, q_true, q_ref, T[:, :3, 3], T[:, :3, :3], weight=1000.0, tol_mm=1e-7, tol_rad=1e-9, limits=robot.limits())
    assert near.met.all()
    for i in range(4):  # min ‖q − q_ref‖² subject to the pose (position mm, rotation log rad), the skeleton's Jacobian as the constraints'
        def pose_gap(x, i=i):
            Tx = fw(x[None], np.array([i]))[0]
            return np.concatenate([Tx[:3, 3] - T[i, :3, 3], rotation_error_numpy(T[i, :3, :3], Tx[:3, :3])])

        def gap_jacobian(x, i=i):
            J = jac(x[None], np.array([i]))[0]
            return np.concatenate([J[:3], -J[3:]])

        ref = minimize(lambda x, i=i: np.sum((x - q_ref[i]) ** 2), q_true[i], jac=lambda x, i=i: 2 * (x - q_ref[i]), method="SLSQP",
                       constraints=[{"type": "eq", "fun": pose_gap, "jac": gap_jacobian}], options={"ftol": 1e-15, "maxiter": 500})
        assert ref.success
        np.testing.assert_allclose(near.q[i], ref.x, atol=1e-8)
        assert np.linalg.norm(near.q[i] - q_ref[i]) <= np.linalg.norm(q_true[i] - q_ref[i])


def test_start_joints_keep_their_posture_nearer_than_a_plain_solve(iiwa_cal, monkeypatch):
    robot = iiwa_cal.geometric_.robot
    q = _joints(robot, 30, 5)
    P, R = iiwa_cal.predict_base(q)
    q0 = q + np.random.default_rng(6).normal(0.0, 0.1, q.shape)
    res = compensate_poses(iiwa_cal, Targets(P, R, q=q0), frame="base")
    assert res.ok.all() and res.residual_mm.max() <= 1e-4 and res.residual_deg.max() <= 1e-5
    assert res.info["posture"] == "nearest to the start joints"
    _plain(monkeypatch)
    plain = compensate_poses(iiwa_cal, Targets(P, R, q=q0), frame="base")
    assert plain.ok.all() and "posture" not in plain.info
    ours, theirs = np.linalg.norm(res.q - q0, axis=1), np.linalg.norm(plain.q - q0, axis=1)
    assert (ours < theirs).all()
    # first-order optimality on the model itself: the pull toward the start, projected on the null
    # space of the model's own Jacobian (central differences), vanishes at the nearest solution
    pull = [np.abs(_pull(central_difference_jacobian(lambda x: iiwa_cal.predict_base(x), r.q), r.q, q0, np.ones(q0.shape, dtype=bool), np.ones(7))).max()
            for r in (res, plain)]
    assert pull[0] < 1e-5 and pull[1] > 1e-3  # rad; the plain solve stops anywhere on the manifold near the start


def test_a_program_keeps_its_posture_and_position_only_rows_too(iiwa_cal, monkeypatch):
    robot = iiwa_cal.geometric_.robot
    q = _joints(robot, 20, 7)
    res = compensate_program(iiwa_cal, q)
    assert res.ok.all() and res.info["posture"] == "nearest to the program's joints"
    P, _ = iiwa_cal.predict_base(q)
    q0 = q + np.random.default_rng(8).normal(0.0, 0.1, q.shape)
    pos = compensate_poses(iiwa_cal, Targets(P, q=q0), frame="base")
    assert pos.ok.all() and pos.residual_mm.max() <= 1e-4
    _plain(monkeypatch)
    plain_prog, plain_pos = compensate_program(iiwa_cal, q), compensate_poses(iiwa_cal, Targets(P, q=q0), frame="base")
    for ours, plain, start in ((res, plain_prog, q), (pos, plain_pos, q0)):
        d, d_plain = np.linalg.norm(ours.q - start, axis=1), np.linalg.norm(plain.q - start, axis=1)
        assert (d <= d_plain + 1e-9).all()
    assert (np.linalg.norm(pos.q - q0, axis=1) < np.linalg.norm(plain_pos.q - q0, axis=1)).all()  # three equations, four joints to spare


def test_without_start_joints_the_rule_is_named_and_the_solution_is_nearer_home(iiwa_cal, monkeypatch):
    robot = iiwa_cal.geometric_.robot
    q = _joints(robot, 20, 9)
    P, R = iiwa_cal.predict_base(q)
    home = np.radians([10.0, 30.0, 0.0, -60.0, 0.0, 45.0, 0.0])
    res = compensate_poses(iiwa_cal, Targets(P, R), frame="base", home=home)
    assert res.ok.all() and res.info["posture"] == "nearest to home (the home given (home=, --home))"
    free = compensate_poses(iiwa_cal, Targets(P, R), frame="base")
    assert free.info["posture"] == "nearest to home (zeros (the robot file names no home))"
    mixed = compensate_poses(iiwa_cal, Targets(P, R, q=np.where(np.arange(20)[:, None] < 10, q, np.nan)), frame="base")
    assert mixed.info["posture"].startswith("nearest to the start joints where given, else to home")
    _plain(monkeypatch)
    plain = compensate_poses(iiwa_cal, Targets(P, R), frame="base", home=home)
    assert plain.ok.all()
    assert np.linalg.norm(res.q - home, axis=1).mean() < np.linalg.norm(plain.q - home, axis=1).mean()


@pytest.mark.parametrize("joint", [1, 7])
def test_a_held_joint_stays_bit_for_bit(iiwa_cal, joint):
    robot = iiwa_cal.geometric_.robot
    q = _joints(robot, 12, 10 + joint)
    P, R = iiwa_cal.predict_base(q)
    q0 = q + np.random.default_rng(joint).normal(0.0, 0.02, q.shape)
    q0[:, joint - 1] = q[:, joint - 1]  # where the pose has a solution with it (a program's)
    res = compensate_poses(iiwa_cal, Targets(P, R, q=q0), frame="base", hold_joints=(joint,))
    assert res.ok.all() and res.info["held_joints"] == [joint] and "posture" not in res.info  # six joints left for six equations
    assert np.array_equal(res.q[:, joint - 1], q0[:, joint - 1])
    pos = compensate_poses(iiwa_cal, Targets(P, q=q0), frame="base", hold_joints=[joint])
    assert pos.ok.all() and np.array_equal(pos.q[:, joint - 1], q0[:, joint - 1]) and pos.info["posture"] == "nearest to the start joints"
    home = np.zeros(7)
    home[joint - 1] = q[0, joint - 1]
    free = compensate_poses(iiwa_cal, Targets(P[:1], R[:1]), frame="base", hold_joints=(joint,), home=home)  # no start: home's value
    assert free.ok.all() and np.array_equal(free.q[:, joint - 1], home[joint - 1:joint])


def test_hold_joints_are_checked():
    with pytest.raises(ArmcalError, match="hold_joints: expected distinct joint numbers from 1"):
        from armcal.compensate import CompensationSettings

        CompensationSettings(hold_joints=(0,))
    with pytest.raises(ArmcalError, match="hold_joints"):
        CompensationSettings(hold_joints=(7, 7))
    assert CompensationSettings.from_dict(CompensationSettings(hold_joints=(7, 1)).to_dict()).hold_joints == (1, 7)


def test_hold_joint_beyond_the_arm_is_one_line(iiwa_cal):
    with pytest.raises(DataError, match="joint 8 is not a joint of kuka_iiwa14_r820 .it has 7 joints"):
        compensate_poses(iiwa_cal, Targets(np.array([[500.0, 0.0, 600.0]])), frame="base", hold_joints=(8,))


@pytest.fixture(scope="module")
def narrow_cal():
    """The iiwa with its elbow (joint 4) limited to ±60°: the pose fixes the elbow angle of an
    S-R-S arm, so a target made at q4 = 90° has every solution outside the limits."""
    from armcal.calibrator import Calibrator
    from armcal.simulate import simulate

    text = robot_to_toml(load_robot("kuka_iiwa14_r820")).replace('name = "kuka_iiwa14_r820"', 'name = "iiwa_narrow"')
    parts = text.split("[[joint]]")
    parts[4] = parts[4].replace("min = -120.0", "min = -60.0").replace("max = 120.0", "max = 60.0")
    robot = parse_robot("[[joint]]".join(parts), "iiwa_narrow.toml")
    assert np.allclose(np.degrees(robot.limits()[3]), [-60.0, 60.0])
    meas, _ = simulate(robot, "realistic", 150, seed=3)
    return Calibrator(robot, method="lm", identification={"joint_errors": "none"}).fit(meas)


def test_seven_axis_refusals_out_of_reach_and_out_of_the_limits(narrow_cal):
    q = np.radians([[10.0, 40.0, -20.0, 90.0, 15.0, -30.0, 20.0], [-30.0, 30.0, 10.0, -90.0, 40.0, 20.0, -10.0]])
    P, R = narrow_cal.predict_base(q)
    far = compensate_poses(narrow_cal, Targets(P * 3.0, R), frame="base")
    assert (far.status == "unreachable").all() and all("beyond the arm's reach" in r for r in far.reason)
    lim = compensate_poses(narrow_cal, Targets(P, R), frame="base")
    assert (lim.status == "joint_limits").all() and np.isnan(lim.to_frame()["q1"]).all()
    started = compensate_poses(narrow_cal, Targets(P, R, q=q), frame="base")
    assert (started.status == "joint_limits").all() and all("joint 4" in r for r in started.reason)


def test_cli_names_the_posture_rule_takes_seven_home_values_and_holds_a_joint(iiwa_cal, tmp_path, capsys):
    import pandas as pd

    model = iiwa_cal.save(tmp_path / "m")
    q = _joints(iiwa_cal.geometric_.robot, 5, 12)
    P, _ = iiwa_cal.predict_base(q)
    pd.DataFrame({"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}).to_csv(tmp_path / "t.csv", index=False)
    assert main(["compensate", str(model), str(tmp_path / "t.csv"), "--out", str(tmp_path / "c.csv"), "--no-r95", "--home", "0,20,0,-60,0,40,0"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("compensated 5 of 5 targets") and out[1].startswith("posture: nearest to home (the home given")
    assert main(["compensate", str(model), str(tmp_path / "t.csv"), "--out", str(tmp_path / "h.csv"), "--no-r95", "--force",
                 "--home", "0,20,0,-60,0,40,12.5", "--hold-joint", "7"]) == 0
    out = capsys.readouterr().out
    assert "posture: nearest to home" in out and out.rstrip().endswith("; joint 7 held")
    df = pd.read_csv(tmp_path / "h.csv")
    assert (df["status"] == "ok").all() and np.allclose(df["q7"], 12.5, atol=1e-9)
    assert main(["compensate", str(model), str(tmp_path / "t.csv"), "--out", str(tmp_path / "x.csv"), "--home", "0,20,0"]) == 2
    assert "--home: expected 7 joint values" in capsys.readouterr().err
