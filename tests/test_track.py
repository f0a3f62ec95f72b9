"""A TX2-90L on a linear track (a prismatic first joint, issue #25): the joint-error terms of a
linear axis worked by hand, the identification Jacobian with a slide against autograd, a
perturbed track arm recovered from small simulated data, the virtual track's errors, and the
command line end to end; a bad truth file and a bad plan margin in one line."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from armcal.cli import main
from armcal.errors import ArmcalError
from armcal.geometry.kinematics import link_constants
from armcal.model.joint_errors import JointErrorModel, joint_error_features, mixed_joint_error_features
from armcal.model.robot import load_robot

TRACK = "staubli_tx2_90l_track"


@pytest.fixture(scope="module")
def track():
    return load_robot(TRACK)


# ----------------------------------------------------------------- joint errors of a linear axis


def test_a_slide_has_scale_and_bow_terms_of_its_stroke_and_no_gravity_terms(track):
    m = JointErrorModel.for_kind("all", track)
    names = m.feature_names()
    assert names[:2] == ["q1.scale", "q1.bow"] and names[2:6] == ["q2.sin1", "q2.cos1", "q2.sin2", "q2.cos2"]
    assert not [n for n in names if n.startswith("q1.gravity")] and "q2.gravity@frame3" in names
    q = np.zeros((4, 7))
    q[:, 0] = [0.0, 500.0, 1000.0, 2000.0]  # the stroke 0 … 2000 mm: u = −1, −½, 0, 1
    phi = m.features(torch.as_tensor(q)).numpy()
    np.testing.assert_allclose(phi[:, 0], [-1.0, -0.5, 0.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(phi[:, 1], [1.0, -0.125, -0.5, 1.0], atol=1e-15)  # (3u² − 1) / 2
    # the arm's gravity levers do not change as the carriage slides along a horizontal track
    grav = [k for k, n in enumerate(names) if "gravity" in n]
    np.testing.assert_allclose(phi[1:, grav], np.broadcast_to(phi[:1, grav], (3, len(grav))), atol=1e-12)
    np.testing.assert_allclose(m.gravity, [0.0, -1.0, 0.0], atol=1e-15)  # the cell's −z seen from DH frame 0 (z along the track)


def test_the_mixed_features_of_revolute_joints_are_the_revolute_ones_and_the_module_scripts(track):
    arm = load_robot("staubli_tx2_90l")
    dh = arm.dh_table()
    q = torch.as_tensor(np.random.default_rng(0).uniform(-2, 2, (5, 6)))
    g = torch.tensor([0.0, 0.3, -0.9], dtype=torch.float64)
    a = joint_error_features(q, dh, link_constants(dh, "standard"), "standard", harmonics=True, gravity=True, gravity_dir=g, orders=[1, 2], tool_lever_mm=100.0)
    b = mixed_joint_error_features(q, dh, link_constants(dh, "standard"), "standard", harmonics=True, gravity=True, gravity_dir=g, orders=[1, 2], tool_lever_mm=100.0,
                                   prismatic=[False] * 6, stroke=torch.zeros(6, 2, dtype=torch.float64))
    np.testing.assert_allclose(b.numpy(), a.numpy(), atol=1e-12)
    m = JointErrorModel.for_kind("all", track)
    m.coefficients = np.random.default_rng(1).normal(0, 1e-3, len(m.coefficients))
    q7 = torch.as_tensor(np.c_[[150.0, 1900.0], np.random.default_rng(2).uniform(-2, 2, (2, 6))])
    scripted = torch.jit.script(m.module())
    np.testing.assert_allclose(scripted(q7).numpy(), (q7 + m.delta_q(q7)).numpy(), atol=1e-12)
    back = JointErrorModel.from_dict(json.loads(json.dumps(m.to_dict())))
    np.testing.assert_array_equal(back.delta_q_numpy(q7.numpy()), m.delta_q_numpy(q7.numpy()))
    assert "prismatic" not in JointErrorModel.for_kind("all", arm).to_dict()  # six-axis model files as they were


# ----------------------------------------------------------------- identification


def _track_campaign(track, n: int, seed: int):
    """Noise-free poses of a perturbed track arm with a 80 ppm scale error, its truth model."""
    from armcal.data.measurements import Measurements
    from armcal.model.geometric import GeometricModel
    from armcal.simulate import sample_joints

    rng = np.random.default_rng(seed)
    dh = track.dh_table().numpy()
    dh[:, [0, 2]] += rng.normal(0, 0.2, (7, 2))
    dh[:, [1, 3]] += rng.normal(0, 5e-4, (7, 2))
    true = GeometricModel.nominal(track.with_dh_table(dh))
    true.bases["default"] = true.bases["default"] @ np.array([[1, 0, 0, 800.0], [0, 1, 0, -300.0], [0, 0, 1, 50.0], [0, 0, 0, 1]])
    true.tools["default"] = np.array([[1, 0, 0, 2.0], [0, 1, 0, -1.0], [0, 0, 1, 120.0], [0, 0, 0, 1]])
    true.joints = JointErrorModel.for_kind("harmonics", track)
    true.joints.coefficients[0] = 80e-6 * 1000.0  # q1.scale: 80 ppm over the half stroke (mm)
    q = sample_joints(track, n, rng)
    P, R = true.pose(q)
    return Measurements(q=q, position=P, rotation=R), true


def test_the_analytic_jacobian_with_a_slide_is_autograd_s(track):
    from armcal.identification.problem import Problem, layout
    from armcal.model.geometric import GeometricModel

    meas, true = _track_campaign(track, 12, 3)
    model = GeometricModel.nominal(track)
    model.joints = JointErrorModel.for_kind("all", track)
    model.joints.coefficients[:] = np.random.default_rng(4).normal(0, 1e-4, len(model.joints.coefficients))
    params = layout(track, ["default"], ["default"], set(), model.joints)
    prob = Problem(meas, model, params, 1e4)
    r, J = prob.jacobian()
    r_ad, J_ad = prob.jacobian_autograd()
    np.testing.assert_allclose(r.numpy(), r_ad.numpy(), atol=1e-9)
    np.testing.assert_allclose(J.numpy(), J_ad.numpy(), atol=1e-7 * float(J_ad.abs().max()))
    assert {p.unit for p in params if p.name.startswith("δq1.")} == {"mm"}


def test_lm_recovers_a_perturbed_track_arm_and_its_scale(track):
    from armcal.identification.identify import identify

    meas, true = _track_campaign(track, 150, 5)
    res = identify(meas, track, "lm", {"joint_errors": "harmonics", "outliers": "keep"})
    assert res.rms_position_mm < 1e-6
    held = {p.name: p.reason for p in res.parameters if p.status == "fixed"}
    assert {"d1", "theta1", "a1"} <= set(held)  # the slide's offsets: the base frame's translation and turn
    assert "base" in held["d1"]
    scale = next(p for p in res.parameters if p.name == "δq1.scale")
    assert scale.status == "identified" and abs(scale.value - 0.08) < 1e-6  # mm over the half stroke: 80 ppm
    P, _ = res.model.pose(meas.q)
    assert np.abs(P - meas.position).max() < 1e-5


# ----------------------------------------------------------------- the virtual track


def test_the_virtual_track_errors_are_sized_and_vanish_at_the_stroke_ends(track, tmp_path):
    from armcal.simulate import load_truth, save_truth, simulate, true_pose

    meas, truth = simulate(TRACK, "realistic", 200, seed=3)
    (ax,) = truth.linear_axes
    assert ax.joint == 0 and 50e-6 <= abs(ax.scale) <= 100e-6
    assert 0.003 <= np.abs(ax.straightness_mm).min() and np.abs(ax.straightness_mm).max() <= 0.030
    arcsec = np.abs(ax.angle_rad) * 180 / np.pi * 3600
    assert 0.5 <= arcsec.min() and arcsec.max() <= 5.0
    assert np.all(truth.gear_amplitude[0] == 0) and truth.compliance[0] == 0  # no gears, no sag on the slide
    np.testing.assert_allclose(ax.modes(np.array([0.0, 2000.0])), 0.0, atol=1e-15)
    still = dataclasses.replace(truth, linear_axes=(dataclasses.replace(ax, scale=0.0),))
    none = dataclasses.replace(truth, linear_axes=())
    q = meas.q.copy()
    q[:2, 0] = [0.0, 2000.0]  # at the ends the carriage is on the axis and square to it
    P1, R1 = true_pose(still, q)
    P0, R0 = true_pose(none, q)
    np.testing.assert_allclose(P1[:2], P0[:2], atol=1e-9)
    assert 0.005 < np.sqrt(np.mean(np.sum((P1 - P0) ** 2, axis=1))) < 0.1  # straightness and angles: tens of µm
    save_truth(truth, tmp_path / "t.json")
    np.testing.assert_array_equal(true_pose(load_truth(tmp_path / "t.json"), q)[0], true_pose(truth, q)[0])
    assert meas.q[:, 0].min() >= 0.0 and meas.q[:, 0].max() > 1500.0  # the slide over its stroke (mm), not ±180°


# ----------------------------------------------------------------- the command line


@pytest.fixture(scope="module")
def track_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("track")
    assert main(["simulate", "--robot", TRACK, "--protocol", "realistic", "--n", "240", "--seed", "2", "--out", str(d / "c.csv")]) == 0
    assert main(["split", str(d / "c.csv"), "--test", "0.25", "--seed", "0", "--out-train", str(d / "train.csv"), "--out-test", str(d / "test.csv")]) == 0
    return d


def test_cli_calibrate_evaluate_compensate_on_the_track(track_run, capsys, tmp_path):
    from armcal.simulate import load_truth, noise_floor
    from armcal.data.tables import read_measurements

    (tmp_path / "p.json").write_text(json.dumps({"max_epochs": 3, "hidden_pos": [16], "hidden_rot": [16]}))
    rc = main(["calibrate", str(track_run / "train.csv"), "--robot", TRACK, "--params", str(tmp_path / "p.json"), "--no-residual-gp", "--out", str(tmp_path / "m")])
    assert rc == 0
    capsys.readouterr()
    assert main(["evaluate", str(tmp_path / "m"), str(track_run / "test.csv"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    truth = load_truth(track_run / "c.truth.json")
    floor = noise_floor(truth, read_measurements(track_run / "test.csv", robot=load_robot(TRACK)))["position_mm"]["rmse"]
    assert rep["n"] == 60 and rep["position_mm"]["rmse"] < 2.0 * floor  # the slide's scale and the DH found (nominal: ~1 mm)
    import pandas as pd

    program = tmp_path / "prog.csv"
    pd.read_csv(track_run / "test.csv")[[f"q{i}" for i in range(1, 8)]].head(5).to_csv(program, index=False)
    assert main(["compensate", str(tmp_path / "m"), str(program), "--joints", "--out", str(tmp_path / "comp.csv")]) == 0
    out = pd.read_csv(tmp_path / "comp.csv")
    prog = pd.read_csv(program)
    assert (out["status"] == "ok").all() and out["solver_residual_mm"].max() < 0.01
    # seven joints for a pose: the solution nearest the program (a metre of slide weighs as a radian) moves the slide by a correction of mm
    assert np.abs(out["q1"] - prog["q1"]).max() < 5.0
    assert main(["compensate", str(tmp_path / "m"), str(program), "--joints", "--hold-joint", "1", "--out", str(tmp_path / "held.csv")]) == 0
    held = pd.read_csv(tmp_path / "held.csv")
    assert (held["status"] == "ok").all() and np.abs(held["q1"] - prog["q1"]).max() < 1e-9  # --hold-joint 1 keeps the slide where the program put it
    assert main(["export", str(tmp_path / "m"), "--out", str(tmp_path / "x"), "--format", "urdf"]) == 0
    assert (tmp_path / "x" / "robot.urdf").read_text().count('type="prismatic"') == 1


def test_plan_on_the_track_writes_the_slide_in_mm_and_beats_random_poses(capsys, tmp_path):
    assert main(["plan", "--robot", TRACK, "--n", "40", "--pool", "300", "--joint-errors", "none", "--json", "--out", str(tmp_path / "p.csv")]) == 0
    doc = json.loads(capsys.readouterr().out)
    import pandas as pd

    q1 = pd.read_csv(tmp_path / "p.csv")["q1"]
    assert q1.min() >= 5.0 and q1.max() <= 1995.0 and q1.max() - q1.min() > 1000.0  # mm, 5 mm clear of the ends
    assert doc["planned"]["log_det"] > doc["random"]["log_det"]


def test_bad_track_inputs_are_one_line(track, tmp_path, capsys):
    from armcal.model.robot import parse_robot, robot_to_toml
    from armcal.simulate import load_truth, save_truth, simulate

    short = tmp_path / "short.toml"
    short.write_text(robot_to_toml(track).replace("max = 2000.0", "max = 8.0", 1))
    assert parse_robot(short.read_text()).limits()[0, 1] == 8.0
    assert main(["plan", "--robot", str(short), "--n", "5", "--pool", "10", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "joint 1 has a range of 8 mm, no room for a margin of 5 mm on both sides" in err[0]
    assert not (tmp_path / "p.csv").exists()
    _, truth = simulate(TRACK, "realistic", 5, seed=0)
    path = save_truth(truth, tmp_path / "t.json")
    d = json.loads(path.read_text())
    d["linear_axes"][0]["joint"] = 3
    path.write_text(json.dumps(d))
    with pytest.raises(ArmcalError, match="'linear_axes' names a joint that is not prismatic"):
        load_truth(path)
