"""The virtual robot: protocols, error-model sizes, noise statistics, seeding and the truth file."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from armcal.errors import ArmcalError
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_naive
from armcal.model.robot import load_robot
from armcal.geometry.rotations import rigid_registration, se3_exp, so3_log
from armcal.simulate import (
    TrackerNoise,
    Truth,
    gear_error,
    gravity_torque,
    joint_range,
    load_truth,
    noise_floor,
    play,
    save_truth,
    simulate,
    true_pose,
    truth_path_for,
)

ROBOTS = ["staubli_tx2_90l", "ur10"]


def _rms(d) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(d) ** 2, axis=-1))))


def _no_nongeometric(truth: Truth) -> Truth:
    return replace(truth, compliance=np.zeros(6), gear_amplitude=np.zeros((6, 2)))


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """Small-batch kinematics run far faster on one thread on a shared machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def realistic():
    return simulate("staubli_tx2_90l", "realistic", 3000, seed=7)


# --- paper protocol ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", ROBOTS)
def test_paper_truth_is_nominal_plus_stated_perturbation(name):
    nominal = load_robot(name)
    _, truth = simulate(nominal, "paper", 10, seed=3)
    for jn, jt in zip(nominal.joints, truth.robot.joints):
        assert jt.a == jn.a * 1.005 and jt.d == jn.d * 1.005
        assert jt.alpha == jn.alpha + 1.0 and jt.theta == jn.theta + 1.0
        assert jt.beta == jn.beta and (jt.min, jt.max) == (jn.min, jn.max)
    expected = nominal.dh_table().numpy() * [1.005, 1.0, 1.005, 1.0, 1.0] + np.radians([0.0, 1.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(truth.robot.dh_table().numpy(), expected, rtol=0, atol=1e-13)
    assert truth.robot.convention == nominal.convention
    np.testing.assert_array_equal(truth.bases["default"], np.eye(4))
    np.testing.assert_array_equal(truth.tools["default"], np.eye(4))
    assert not truth.compliance.any() and not truth.gear_amplitude.any()
    assert truth.noise == TrackerNoise(0.0, 0.0, 0.0)


def test_paper_staubli_row_by_hand():
    _, truth = simulate("staubli_tx2_90l", "paper", 1)
    # Table 1 joint 2: a = 500, alpha = 0, d = 0, theta = -90  ->  502.5 mm, 1°, 0 mm, -89°
    np.testing.assert_allclose(truth.robot.dh_table()[1].numpy(), [502.5, math.radians(1.0), 0.0, math.radians(-89.0), 0.0], atol=1e-12)


@pytest.mark.parametrize("name", ROBOTS)
def test_paper_measurements_are_forward_kinematics_of_the_true_table(name):
    meas, truth = simulate(name, "paper", 200, seed=1)
    T = forward_kinematics(torch.as_tensor(meas.q), truth.robot.dh_table(), truth.robot.convention).numpy()
    np.testing.assert_array_equal(meas.position, T[:, :3, 3])
    np.testing.assert_array_equal(meas.rotation, T[:, :3, :3])
    Tn = forward_kinematics_naive(meas.q, truth.robot.dh_table().numpy(), truth.robot.convention)
    np.testing.assert_allclose(meas.position, Tn[:, :3, 3], atol=1e-9)
    np.testing.assert_allclose(meas.rotation, Tn[:, :3, :3], atol=1e-12)
    rep = noise_floor(truth, meas)
    assert rep["position_mm"]["max"] == 0.0 and rep["orientation_deg"]["max"] == 0.0
    assert meas.sessions == ["default"] and meas.targets == ["default"]


def test_joints_uniform_in_limits_and_working_range():
    robot = load_robot("staubli_tx2_90l")
    meas, _ = simulate(robot, "paper", 4000, seed=2)
    rng = joint_range(robot)
    np.testing.assert_allclose(np.degrees(rng[:, 1]), [180.0, 147.5, 150.0, 180.0, 140.0, 180.0])
    np.testing.assert_allclose(np.degrees(rng[:, 0]), [-180.0, -147.5, -150.0, -180.0, -115.0, -180.0])
    assert np.all(meas.q >= rng[:, 0]) and np.all(meas.q <= rng[:, 1])
    # uniform: mean at the middle, std = width / sqrt(12) (4000 draws: within a few %)
    width = rng[:, 1] - rng[:, 0]
    np.testing.assert_allclose(meas.q.mean(0), rng.mean(1), atol=0.05 * width.max())
    np.testing.assert_allclose(meas.q.std(0), width / math.sqrt(12.0), rtol=0.05)


# --- realistic protocol: frames and geometry ---------------------------------------------------


def test_realistic_frames_have_the_stated_sizes():
    _, truth = simulate("ur10", "realistic", 5, seed=0, n_sessions=4, n_targets=4)
    for T in truth.bases.values():
        assert 2000.0 <= np.linalg.norm(T[:3, 3]) <= 4000.0
        tilt = math.degrees(math.acos(np.clip(T[2, 2], -1, 1)))  # robot base z vs tracker z
        assert tilt <= 3.0 * math.sqrt(2) + 1e-9
    for T in truth.tools.values():
        assert 100.0 <= T[2, 3] <= 150.0 and 1.0 <= np.hypot(T[0, 3], T[1, 3]) <= 5.0
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    yaws = [math.degrees(math.atan2(T[1, 0], T[0, 0])) for T in truth.bases.values()]
    assert max(yaws) - min(yaws) > 10.0  # arbitrary yaw, not one fixed heading


@pytest.mark.parametrize("name", ROBOTS)
def test_realistic_geometric_errors_are_small_with_beta_on_parallel_links(name):
    nominal = load_robot(name)
    _, truth = simulate(nominal, "realistic", 5, seed=4)
    d = truth.robot.dh_table().numpy() - nominal.dh_table().numpy()
    lengths, angles = d[:, [0, 2]], np.degrees(d[:, [1, 3]])
    assert 0.02 < np.abs(lengths).mean() < 0.5 and np.abs(lengths).max() < 1.2
    assert 0.003 < np.abs(angles).mean() < 0.08 and np.abs(angles).max() < 0.2
    par = nominal.parallel_links()
    assert par  # both robots have parallel joints (2-3; UR also 3-4)
    assert np.all(d[par, 4] != 0.0) and np.all(np.abs(np.degrees(d[par, 4])) < 0.2)
    others = [i for i in range(6) if i not in par]
    assert np.all(d[others, 4] == 0.0)
    assert truth.robot.tool == nominal.tool and truth.robot.base == nominal.base


# --- realistic protocol: non-geometric errors --------------------------------------------------


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_gravity_torque_is_minus_gradient_of_potential_energy(convention):
    robot = load_robot("staubli_tx2_90l")
    dh = robot.dh_table().numpy()
    masses = np.array([3.0, 17.0, 3.5, 18.0, 2.0, 5.0, 2.0])
    g = np.array([0.0, 0.0, -9.81])

    def potential(q):  # N·mm, V = -Σ m g·p
        # the naive FK on the first k rows of the table gives DH frame k
        frames = [np.zeros(3)] + [forward_kinematics_naive(q[:k], dh[:k], convention)[:3, 3] for k in range(1, 7)]
        # joint i turns about z of frame i-1 (standard) or of frame i (modified)
        axes = frames[0:6] if convention == "standard" else frames[1:7]
        pts = np.array(axes + [frames[6]])
        p = np.vstack([0.5 * (pts[:-1] + pts[1:]), pts[-1:]])
        return -float(np.sum(masses * (p @ g)))

    rng = np.random.default_rng(0)
    q = rng.uniform(-2.0, 2.0, size=(5, 6))
    tau = gravity_torque(q, dh, convention, masses, g)
    h = 1e-6
    for qi, ti in zip(q, tau):
        fd = [-(potential(qi + h * e) - potential(qi - h * e)) / (2 * h) for e in np.eye(6)]
        np.testing.assert_allclose(ti, fd, rtol=1e-6, atol=1e-3)
    if convention == "standard":
        assert np.all(np.abs(tau[:, 0]) < 1e-9)  # gravity along the joint-1 axis: no torque on it
    assert gravity_torque(q[0], dh, "standard", masses, g).shape == (6,)
    assert gravity_torque(q.reshape(5, 1, 6), dh, "standard", masses, g).shape == (5, 1, 6)


def test_gear_error_by_hand():
    A = np.zeros((6, 2))
    phi = np.zeros((6, 2))
    A[1] = np.radians([0.01, 0.005])
    phi[1] = [0.0, math.pi / 2]
    q = np.zeros(6)
    q[1] = math.radians(30.0)
    dq = gear_error(q, A, phi)
    expected = math.radians(0.01) * 0.5 + math.radians(0.005) * math.cos(math.radians(60.0))
    assert dq[1] == pytest.approx(expected, rel=1e-14)
    assert np.all(dq[[0, 2, 3, 4, 5]] == 0.0)


def test_gear_errors_have_the_stated_size(realistic):
    meas, truth = realistic
    amp = np.degrees(truth.gear_amplitude)
    assert amp.shape == (6, 2) and np.all((amp >= 0.003) & (amp <= 0.01))
    # the arm really sits at q + gear(q): compare with the FK of the shifted joints
    gear_only = replace(truth, compliance=np.zeros(6))
    P, R = true_pose(gear_only, meas.q[:50], meas.session[:50], meas.target[:50])
    q_real = meas.q[:50] + gear_error(meas.q[:50], truth.gear_amplitude, truth.gear_phase)
    B, T = truth.bases["default"], truth.tools["default"]
    ref = forward_kinematics_naive(q_real, truth.robot.dh_table().numpy(), base=B, tool=T)
    np.testing.assert_allclose(P, ref[:, :3, 3], atol=1e-8)
    dq = np.degrees(gear_error(meas.q, truth.gear_amplitude, truth.gear_phase))
    assert np.abs(dq).max() <= 0.02 and np.abs(dq).max() > 0.006


@pytest.mark.parametrize("name", ROBOTS)
def test_compliance_moves_the_tip_the_stated_amount_mostly_by_joints_2_and_3(name):
    meas, truth = simulate(name, "realistic", 1500, seed=5)
    P0, _ = true_pose(_no_nongeometric(truth), meas.q, meas.session, meas.target)
    Pc, _ = true_pose(replace(truth, gear_amplitude=np.zeros((6, 2))), meas.q, meas.session, meas.target)
    assert 0.1 <= _rms(Pc - P0) <= 0.3
    c = truth.compliance
    assert c[0] == 0.0 and c[5] == 0.0 and np.all(c[1:5] > 0)
    per_joint = []
    for j in range(6):
        cj = np.zeros(6)
        cj[j] = c[j]
        Pj, _ = true_pose(replace(truth, compliance=cj, gear_amplitude=np.zeros((6, 2))), meas.q, meas.session, meas.target)
        per_joint.append(_rms(Pj - P0))
    assert per_joint[1] + per_joint[2] > 3 * (per_joint[3] + per_joint[4])
    # stiffness of joint 2 in the range of real industrial arms: 1e5 .. 1e7 N·m/rad
    assert 1e5 < 1.0 / c[1] / 1000.0 < 1e7


# --- realistic protocol: noise -----------------------------------------------------------------


def test_tracker_noise_sigma_by_hand():
    nm = TrackerNoise.laser_tracker()
    assert nm.position_sigma(3000.0) == pytest.approx((0.015 + 0.006 * 3.0) / 2.0, rel=1e-14)
    assert nm.position_sigma(0.0) == pytest.approx(0.0075)
    assert math.degrees(nm.orientation_rad) == pytest.approx(0.005)


def test_realistic_noise_has_the_stated_sigma(realistic):
    meas, truth = realistic
    P, R = true_pose(truth, meas.q, meas.session, meas.target)
    sigma = (0.015 + 0.006 * np.linalg.norm(P, axis=1) / 1000.0) / 2.0
    z = (meas.position - P) / sigma[:, None]
    np.testing.assert_allclose(z.std(0), 1.0, rtol=0.1)
    assert np.all(np.abs(z.mean(0)) < 0.1)
    w = np.degrees(Rotation.from_matrix(meas.rotation @ np.swapaxes(R, 1, 2)).as_rotvec())
    np.testing.assert_allclose(w.std(0), 0.005, rtol=0.1)
    rep = noise_floor(truth, meas)
    # 3-D error of isotropic Gaussian noise: RMSE = sqrt(3) σ_rms
    assert rep["position_mm"]["rmse"] == pytest.approx(math.sqrt(3 * np.mean(sigma**2)), rel=0.05)
    assert rep["orientation_deg"]["rmse"] == pytest.approx(0.005 * math.sqrt(3), rel=0.05)


def test_nominal_model_errors_after_fitting_frames_and_after_a_full_geometric_fit():
    """Rough sizes: nominal + fitted frames ≈ 0.5–2 mm; full geometric fit leaves ≈ 0.05–0.25 mm."""
    robot = load_robot("staubli_tx2_90l")
    meas, truth = simulate(robot, "realistic", 300, seed=0)
    q = torch.as_tensor(meas.q)
    dh0 = robot.dh_table()
    tool0 = np.eye(4)
    tool0[2, 3] = 125.0
    B0 = rigid_registration((forward_kinematics(q, dh0).numpy() @ tool0)[:, :3, 3], meas.position)
    R0 = (B0[:3, :3] @ forward_kinematics(q[0], dh0).numpy()[:3, :3]).T @ meas.rotation[0]
    u, _, vt = np.linalg.svd(R0)
    tool0[:3, :3] = u @ vt
    B0t, T0t = torch.as_tensor(B0), torch.as_tensor(tool0)
    par = robot.parallel_links()

    def residual(x, geometric):
        x = torch.as_tensor(x)
        dh = dh0.clone()
        if geometric:
            dh[:, :4] += x[12:36].reshape(6, 4)
            dh[par, 4] += x[36:]
        T = forward_kinematics(q, dh, base=B0t @ se3_exp(x[:6]), tool=T0t @ se3_exp(x[6:12])).numpy()
        dr = so3_log(torch.as_tensor(meas.rotation @ np.swapaxes(T[:, :3, :3], 1, 2))).numpy()
        return np.concatenate([(T[:, :3, 3] - meas.position).ravel(), 1000.0 * dr.ravel()])

    def position_rmse(x, geometric):
        r = residual(x, geometric)[: 3 * len(q)].reshape(-1, 3)
        return _rms(r)

    frames = least_squares(residual, np.zeros(12), args=(False,), method="lm")
    full = least_squares(residual, np.zeros(36 + len(par)), args=(True,), method="lm")
    assert 0.5 <= position_rmse(frames.x, False) <= 2.5
    assert 0.05 <= position_rmse(full.x, True) <= 0.25
    assert position_rmse(full.x, True) > 2 * noise_floor(truth, meas)["position_mm"]["rmse"]


# --- play, seeds, sessions ---------------------------------------------------------------------


def test_play_reproduces_simulate():
    meas, truth = simulate("ur10", "realistic", 120, seed=11, n_sessions=2, n_targets=3)
    again = play(truth, meas.q, session=meas.session, target=meas.target, seed=11)
    np.testing.assert_array_equal(again.position, meas.position)
    np.testing.assert_array_equal(again.rotation, meas.rotation)
    np.testing.assert_array_equal(again.q, meas.q)
    assert list(again.session) == list(meas.session) and list(again.target) == list(meas.target)
    other = play(truth, meas.q, session=meas.session, target=meas.target, seed=12)
    assert not np.array_equal(other.position, meas.position)
    clean = play(truth, meas.q, session=meas.session, target=meas.target, noise=False)
    P, R = true_pose(truth, meas.q, meas.session, meas.target)
    np.testing.assert_array_equal(clean.position, P)
    np.testing.assert_array_equal(clean.rotation, R)


def test_position_only_campaign_has_the_same_positions():
    with_r, _ = simulate("ur10", "realistic", 50, seed=2)
    without, truth = simulate("ur10", "realistic", 50, seed=2, orientation=False)
    assert without.rotation is None and not truth.orientation
    np.testing.assert_array_equal(without.position, with_r.position)
    assert noise_floor(truth, without)["orientation_deg"] is None


@pytest.mark.parametrize("protocol", ["paper", "realistic"])
def test_same_seed_same_campaign_bit_for_bit(protocol):
    a, ta = simulate("staubli_tx2_90l", protocol, 60, seed=5)
    b, tb = simulate("staubli_tx2_90l", protocol, 60, seed=5)
    c, tc = simulate("staubli_tx2_90l", protocol, 60, seed=6)
    for x, y in [(a.q, b.q), (a.position, b.position), (a.rotation, b.rotation)]:
        np.testing.assert_array_equal(x, y)
    assert json.dumps(ta.to_dict()) == json.dumps(tb.to_dict())
    assert not np.array_equal(a.q, c.q)
    if protocol == "realistic":
        assert json.dumps(ta.to_dict()) != json.dumps(tc.to_dict())


def test_sessions_and_targets_give_distinct_frames_and_labels():
    meas, truth = simulate("ur10", "realistic", 30, seed=1, n_sessions=3, n_targets=2)
    assert truth.sessions == ["s1", "s2", "s3"] and truth.targets == ["t1", "t2"]
    assert meas.sessions == ["s1", "s2", "s3"] and meas.targets == ["t1", "t2"]
    assert list(meas.session) == ["s1"] * 10 + ["s2"] * 10 + ["s3"] * 10
    assert list(meas.target[:4]) == ["t1", "t2", "t1", "t2"]
    bases = list(truth.bases.values())
    tools = list(truth.tools.values())
    for i in range(3):
        for j in range(i):
            assert np.linalg.norm(bases[i][:3, 3] - bases[j][:3, 3]) > 10.0
    assert np.linalg.norm(tools[0] - tools[1]) > 0.1
    # each row is measured through its own session's base and target's tool
    i = 25
    assert (meas.session[i], meas.target[i]) == ("s3", "t2")
    T = forward_kinematics_naive(meas.q[i], truth.robot.dh_table().numpy(), base=truth.bases["s3"], tool=truth.tools["t2"])
    P_geo, _ = true_pose(_no_nongeometric(truth), meas.q[i : i + 1], "s3", "t2")
    np.testing.assert_allclose(P_geo[0], T[:3, 3], atol=1e-8)
    assert np.linalg.norm(meas.position[i] - T[:3, 3]) < 1.0  # only noise and joint errors apart
    # the first base does not depend on how many sessions there are
    _, one = simulate("ur10", "realistic", 30, seed=1)
    np.testing.assert_array_equal(one.bases["default"], truth.bases["s1"])


# --- the truth file ----------------------------------------------------------------------------


def test_truth_round_trip(tmp_path, realistic):
    meas, truth = realistic
    path = save_truth(truth, tmp_path / "sub" / "data.truth.json")
    back = load_truth(path)
    assert back.to_dict() == truth.to_dict()
    assert back.robot == truth.robot
    P1, R1 = true_pose(truth, meas.q[:20])
    P2, R2 = true_pose(back, meas.q[:20])
    np.testing.assert_array_equal(P1, P2)
    np.testing.assert_array_equal(R1, R2)
    again = play(back, meas.q, session=meas.session, target=meas.target, seed=7)
    np.testing.assert_array_equal(again.position, meas.position)
    assert sorted(p.name for p in path.parent.iterdir()) == ["data.truth.json"]


def test_truth_path_for():
    assert truth_path_for("out/data.csv").as_posix() == "out/data.truth.json"
    assert truth_path_for("data.parquet").as_posix() == "data.truth.json"
    assert truth_path_for("data").as_posix() == "data.truth.json"


def test_bad_truth_files_raise_one_line(tmp_path, realistic):
    _, truth = realistic
    bad = tmp_path / "bad.truth.json"
    cases = {"missing": None, "corrupt": "{not json", "wrong kind": json.dumps({"kind": "armcal-model"}), "list": "[1, 2]"}
    d = truth.to_dict()
    d["compliance_rad_per_Nmm"] = [0.0] * 5
    cases["bad field"] = json.dumps(d)
    d = truth.to_dict()
    d["robot_toml"] = "name = 3"
    cases["bad robot"] = json.dumps(d)
    d = truth.to_dict()
    d["bases_mm"]["default"][0][0] = 5.0
    cases["not rigid"] = json.dumps(d)
    for what, text in cases.items():
        if text is None:
            path = tmp_path / "nope.truth.json"
        else:
            bad.write_text(text)
            path = bad
        with pytest.raises(ArmcalError) as err:
            load_truth(path)
        assert "\n" not in str(err.value), what


def test_bad_input_raises_armcal_error(realistic):
    meas, truth = realistic
    with pytest.raises(ArmcalError, match="protocol"):
        simulate("ur10", "lab", 10)
    with pytest.raises(ArmcalError, match="paper protocol"):
        simulate("ur10", "paper", 10, n_sessions=2)
    with pytest.raises(ArmcalError, match="positive integer"):
        simulate("ur10", "paper", 0)
    with pytest.raises(ArmcalError, match="seed"):
        simulate("ur10", "paper", 5, seed=-1)
    with pytest.raises(ArmcalError, match=r"\(N, 6\)"):
        true_pose(truth, meas.q[:, :5])
    with pytest.raises(ArmcalError, match="not in the truth"):
        play(truth, meas.q[:3], session="s9")
    with pytest.raises(ArmcalError, match="one per row"):
        play(truth, meas.q[:3], target=["default"] * 2)
