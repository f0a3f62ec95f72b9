"""Arms of other than six joints, and prismatic joints (issue #25): robot files, the built-in
seven-axis arms against their published tables worked by hand, prismatic kinematics against
finite differences, the encoding's sizes, identification and the command line on seven axes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from armcal.cli import main
from armcal.errors import ArmcalError, RobotFileError
from armcal.geometry.ik import jacobian_from_links_numpy, skeleton_jacobian
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_naive, forward_kinematics_numpy
from armcal.learning.encoding import encode_joints, encode_joints_naive, encoded_size, stroke_scaling
from armcal.model.robot import load_robot, parse_robot, robot_to_toml

from helpers import rx as _rx, rz as _rz, tx as _tx, tz as _tz


# ----------------------------------------------------------------- elementary transforms, by hand


D = math.radians
# the makers' tables as published (mm, deg), not read from armcal's files
PANDA_MDH = [(0, 0, 333), (0, -90, 0), (0, 90, 316), (82.5, 90, 0), (-82.5, -90, 384), (0, 90, 0), (88, 90, 0)]  # a, alpha, d (Franka docs)
IIWA_SDH = [(0, -90, 360), (0, 90, 0), (0, 90, 420), (0, -90, 0), (0, -90, 400), (0, 90, 0), (0, 0, 126)]
WAM_SDH = [(0, -90, 0), (0, 90, 0), (45, -90, 550), (-45, 90, 0), (0, -90, 300), (0, 90, 0), (0, 0, 60)]


def _panda_by_hand(q):
    T = np.eye(4)
    for (a, alpha, d), qi in zip(PANDA_MDH, q):  # Craig: Rx(alpha) Tx(a) Rz(q) Tz(d)
        T = T @ _rx(D(alpha)) @ _tx(a) @ _rz(qi) @ _tz(d)
    return T @ _tz(107.0)  # franka's flange frame


def _standard_by_hand(table, q):
    T = np.eye(4)
    for (a, alpha, d), qi in zip(table, q):  # Rz(q) Tz(d) Tx(a) Rx(alpha)
        T = T @ _rz(qi) @ _tz(d) @ _tx(a) @ _rx(D(alpha))
    return T


READY = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])  # franka's "ready" pose


def test_panda_flange_at_zero_and_at_ready_matches_the_published_table():
    robot = load_robot("franka_panda")
    T0 = robot.fk(np.zeros(7)).numpy()
    # q = 0 by hand: the offsets stack up to x = 88 mm (a7), z = 333 + 316 + 384 − 107 (the flange points down)
    np.testing.assert_allclose(T0[:3, 3], [88.0, 0.0, 926.0], atol=1e-9)
    np.testing.assert_allclose(T0[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    rng = np.random.default_rng(3)
    for q in [READY, *rng.uniform(-2.5, 2.5, (3, 7))]:
        np.testing.assert_allclose(robot.fk(q).numpy(), _panda_by_hand(q), atol=1e-9)
    assert robot.home_joints() == pytest.approx(READY)


@pytest.mark.parametrize("name, table, top", [("kuka_iiwa14_r820", IIWA_SDH, 1306.0), ("barrett_wam", WAM_SDH, 910.0)])
def test_standard_dh_arms_stand_straight_up_at_zero_and_match_the_table(name, table, top):
    robot = load_robot(name)
    np.testing.assert_allclose(robot.fk(np.zeros(7)).numpy(), _tz(top), atol=1e-9)
    q = np.radians([30.0, -45.0, 60.0, 90.0, -20.0, 40.0, 10.0])
    np.testing.assert_allclose(robot.fk(q).numpy(), _standard_by_hand(table, q), atol=1e-9)
    if name == "kuka_iiwa14_r820":  # elbow (A4) at 90°, the rest at 0: the forearm and flange stick out horizontally
        T = robot.fk(np.radians([0, 0, 0, 90, 0, 0, 0])).numpy()
        np.testing.assert_allclose(T[:3, 3], [-(400.0 + 126.0), 0.0, 780.0], atol=1e-9)


def test_track_slides_the_arm_along_x_without_turning_it():
    track, arm = load_robot("staubli_tx2_90l_track"), load_robot("staubli_tx2_90l")
    assert track.prismatic == (True,) + (False,) * 6 and track.limits()[0].tolist() == [0.0, 2000.0]  # mm
    q6 = np.radians([10.0, -20.0, 80.0, 30.0, 60.0, -40.0])
    T_a, T_b = track.fk(np.r_[0.0, q6]).numpy(), track.fk(np.r_[1234.5, q6]).numpy()
    np.testing.assert_allclose(T_b[:3, 3] - T_a[:3, 3], [1234.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(T_b[:3, :3], T_a[:3, :3], atol=1e-12)
    # on the carriage the arm is the TX2-90L, turned so that its x axis runs across the track (world y), z up
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(T_a[:3, :3], R @ arm.fk(q6).numpy()[:3, :3], atol=1e-12)
    np.testing.assert_allclose(T_a[:3, 3], R @ arm.fk(q6).numpy()[:3, 3], atol=1e-9)


# ----------------------------------------------------------------- robot files


def _joint(a=0.0, alpha=90.0, d=0.0, extra=""):
    return f"[[joint]]\n{extra}a = {a}\nalpha = {alpha}\nd = {d}\nmin = -170.0\nmax = 170.0\n"


@pytest.mark.parametrize("n", [4, 5, 7])
@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_robot_files_of_n_joints_with_a_prismatic_one_round_trip(n, convention):
    rows = [_joint(10.0 * i, 90.0 * (-1) ** i, 5.0 * i) for i in range(n - 1)]
    rows.append('[[joint]]\ntype = "prismatic"\na = 0.0\nalpha = 0.0\nd = 50.0\nmin = 0.0\nmax = 400.0\n')
    text = f'name = "arm{n}"\nconvention = "{convention}"\nhome = [{", ".join(["0"] * (n - 1) + ["200"])}]\n' + "\n".join(rows)
    robot = parse_robot(text)
    assert robot.n_joints == n and robot.prismatic == (False,) * (n - 1) + (True,)
    assert robot.limits()[-1].tolist() == [0.0, 400.0] and robot.home_joints()[-1] == 200.0  # mm, not converted
    assert parse_robot(robot_to_toml(robot)) == robot


def test_prismatic_kinematics_agree_with_the_naive_twin_numpy_and_finite_differences():
    robot = parse_robot('name = "p"\nconvention = "modified"\n' + _joint(20.0, 0.0, 100.0) + '[[joint]]\ntype = "prismatic"\na = 30.0\nalpha = -90.0\nd = 40.0\ntheta = 15.0\nmin = 0.0\nmax = 500.0\n'
                        + _joint(0.0, 90.0, 250.0) + _joint(60.0, -90.0, 0.0) + _joint(0.0, 90.0, 80.0))
    for conv in ("standard", "modified"):
        dh = robot.dh_table()
        rng = np.random.default_rng(1)
        q = rng.uniform(-2, 2, (6, 5))
        q[:, 1] = rng.uniform(0, 500, 6)  # mm
        flags = robot.prismatic
        T = forward_kinematics(torch.as_tensor(q), dh, conv, prismatic=flags).numpy()
        np.testing.assert_allclose(T, forward_kinematics_naive(q, dh.numpy(), conv, prismatic=flags), atol=1e-9)
        T_np, links = forward_kinematics_numpy(q, dh, conv, return_links=True, prismatic=flags)
        np.testing.assert_allclose(T_np, T, atol=1e-9)
        _, J = skeleton_jacobian(torch.as_tensor(q), dh, conv, prismatic=flags)
        np.testing.assert_allclose(jacobian_from_links_numpy(links, T_np[:, :3, 3], conv, flags), J.numpy(), atol=1e-9)
        h = 1e-6
        for j in range(5):
            dq = np.zeros(5)
            dq[j] = h
            Tp = forward_kinematics_naive(q + dq, dh.numpy(), conv, prismatic=flags)
            Tm = forward_kinematics_naive(q - dq, dh.numpy(), conv, prismatic=flags)
            np.testing.assert_allclose((Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h), J[:, :3, j].numpy(), atol=1e-5)
            w = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h) @ np.swapaxes(T[:, :3, :3], 1, 2)  # skew(ω)
            np.testing.assert_allclose(np.stack([w[:, 2, 1], w[:, 0, 2], w[:, 1, 0]], 1), J[:, 3:, j].numpy(), atol=1e-6)
        assert np.all(J[:, 3:, 1].numpy() == 0.0) and np.allclose(np.linalg.norm(J[:, :3, 1].numpy(), axis=1), 1.0)  # a slide turns nothing


def test_revolute_arms_take_the_same_arithmetic_with_an_all_false_mask():
    robot = load_robot("staubli_tx2_90l")
    q = torch.as_tensor(np.random.default_rng(0).uniform(-2, 2, (50, 6)))
    a = forward_kinematics(q, robot.dh_table(), "standard")
    b = forward_kinematics(q, robot.dh_table(), "standard", prismatic=(False,) * 6)
    assert torch.equal(a, b)


# ----------------------------------------------------------------- encoding


def test_encoding_sizes_and_the_loop_twin_of_the_prismatic_feature():
    assert (encoded_size(6), encoded_size(7)) == (90, 119)
    iiwa = load_robot("kuka_iiwa14_r820")
    q7 = np.random.default_rng(2).uniform(-2, 2, (4, 7))
    assert encode_joints(q7).shape == (4, 119)
    track = load_robot("staubli_tx2_90l_track")
    stroke = stroke_scaling(track.limits(), track.prismatic)
    assert stroke_scaling(iiwa.limits(), iiwa.prismatic) is None
    q = q7.copy()
    q[:, 0] = [0.0, 500.0, 1000.0, 2000.0]
    f = encode_joints(q, stroke)
    assert f.shape == (4, 119)
    np.testing.assert_allclose(f.numpy(), encode_joints_naive(q, stroke), atol=1e-15)
    # the stroke mapped onto the half turn −90° … 90°, centred on its middle: sin φ = −1, −√½, 0, 1
    np.testing.assert_allclose(f[:, 0].numpy(), [-1.0, -np.sqrt(0.5), 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(f[:, 1].numpy(), [0.0, np.sqrt(0.5), 1.0, 0.0], atol=1e-15)
    scripted = torch.jit.script(encode_joints)
    assert torch.equal(scripted(torch.as_tensor(q), stroke), f)


# ----------------------------------------------------------------- identification and the command line


@pytest.fixture(scope="module")
def iiwa_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("iiwa")
    assert main(["simulate", "--robot", "kuka_iiwa14_r820", "--protocol", "realistic", "--n", "360", "--seed", "4", "--out", str(d / "c.csv")]) == 0
    assert main(["split", str(d / "c.csv"), "--test", "0.25", "--seed", "0", "--out-train", str(d / "train.csv"), "--out-test", str(d / "test.csv")]) == 0
    return d


def test_lm_recovers_a_perturbed_seven_axis_arm(iiwa_run, capsys):
    from armcal.calibrator import Calibrator
    from armcal.data.tables import read_measurements
    from armcal.simulate import load_truth, noise_floor

    robot = load_robot("kuka_iiwa14_r820")
    train, test = (read_measurements(iiwa_run / f, robot=robot) for f in ("train.csv", "test.csv"))
    truth = load_truth(iiwa_run / "c.truth.json")
    cal = Calibrator(robot, method="lm", identification={"joint_errors": "all"}).fit(train)
    frames = Calibrator(robot, method="frames").fit(train)
    e_lm, e_frames = cal.score(test)["position_mm"]["rmse"], frames.score(test)["position_mm"]["rmse"]
    assert e_frames > 0.5 and e_lm < 0.1 * e_frames  # the DH errors (σ 0.2 mm, 0.03°), the gears and the compliance found
    assert cal.score(test)["orientation_deg"]["rmse"] < 0.05
    true_dh, fit_dh = truth.robot.dh_table().numpy(), cal.geometric_.robot.dh_table().numpy()
    assert abs(fit_dh[2, 2] - true_dh[2, 2]) < 0.1 and abs(fit_dh[4, 2] - true_dh[4, 2]) < 0.1  # d3, d5 (mm)
    assert noise_floor(truth, test)["position_mm"]["rmse"] < e_lm


def test_cli_simulate_calibrate_evaluate_on_seven_axes(iiwa_run, capsys, tmp_path):
    (tmp_path / "p.json").write_text(json.dumps({"max_epochs": 3, "hidden_pos": [16], "hidden_rot": [16]}))
    rc = main(["calibrate", str(iiwa_run / "train.csv"), "--robot", "kuka_iiwa14_r820", "--params", str(tmp_path / "p.json"), "--no-residual-gp", "--out", str(tmp_path / "m")])
    assert rc == 0
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "m"), str(iiwa_run / "test.csv"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["n"] == 90 and rep["position_mm"]["rmse"] < 0.1
    assert main(["export", str(tmp_path / "m"), "--out", str(tmp_path / "x"), "--format", "urdf"]) == 0
    assert (tmp_path / "x" / "robot.urdf").read_text().count('type="revolute"') == 7


def test_a_six_joint_file_given_to_a_seven_joint_robot_is_one_line(iiwa_run, capsys, tmp_path):
    six = tmp_path / "six.csv"
    assert main(["simulate", "--robot", "staubli_tx2_90l", "--protocol", "paper", "--n", "20", "--out", str(six)]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(six), "--robot", "kuka_iiwa14_r820", "--method", "lm", "--out", str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has 6 joint columns" in err[0] and "the robot has 7 joints" in err[0]


def test_a_configuration_family_is_refused_on_an_arm_with_a_prismatic_joint():
    with pytest.raises(RobotFileError, match="configuration 'staubli' names the configurations of a six-axis revolute arm"):
        parse_robot(robot_to_toml(load_robot("staubli_tx2_90l_track")).replace('convention = "standard"', 'convention = "standard"\nconfiguration = "staubli"'))
