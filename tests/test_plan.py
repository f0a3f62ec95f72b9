"""armcal plan: D-optimal pose planning (greedy + exchange) on the identification's own parameters."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from armcal.cli.main import main
from armcal.data.tables import read_joint_file
from armcal.errors import ArmcalError
from armcal.geometry.kinematics import forward_kinematics
from armcal.identification import design as d
from armcal.model.robot import load_robot

ROBOT = "staubli_tx2_90l"
SMALL = {"pool": 300, "seed": 3, "max_passes": 3}


@pytest.fixture(scope="module")
def robot():
    return load_robot(ROBOT)


@pytest.fixture(scope="module")
def blocks(robot):
    """Scaled blocks of a small pool, as plan_poses builds them."""
    s = d.PlanSettings(**SMALL)
    q = d.candidate_pool(robot, s, np.random.default_rng(0))
    B, names = d.design_blocks(robot, q, s)
    free, _ = d._identifiable(B, names)
    A = B[:, :, free]
    return A / np.sqrt((A**2).sum(axis=(0, 1)) / len(A))


def _target(robot, q, tool=None):
    T = robot.tool_matrix() if tool is None else tool
    return forward_kinematics(torch.as_tensor(q), robot.dh_table(), robot.convention, tool=torch.as_tensor(T)).numpy()


def test_parameters_are_those_identify_fits(robot):
    plan = d.plan_poses(robot, 12, SMALL)
    # the TX2-90L: 6 base + 6 tool + 24 DH + beta2; identify holds d1 (base z), theta1 (base rz),
    # d3 (d2, parallel axes) and the last link's four (tool) fixed
    assert len(plan.parameters) + len(plan.held) == 37
    assert set(plan.held) == {"d1", "theta1", "d3", "a6", "alpha6", "d6", "theta6"}
    assert "beta2" in plan.parameters
    pos = d.plan_poses(robot, 20, {**SMALL, "position_only": True})
    assert {"tool[default].rx", "tool[default].ry", "tool[default].rz"} <= set(pos.held)


def test_planned_beats_random_in_log_det_and_smallest_singular_value(robot):
    plan = d.plan_poses(robot, 15, SMALL)
    assert plan.planned.log_det > plan.random.log_det + 1.0
    assert plan.planned.sigma_min > plan.random.sigma_min
    assert plan.planned.condition_number < plan.random.condition_number
    assert plan.q.shape == (15, 6)


def test_gain_is_the_rank_k_update_of_log_det(blocks):
    """The fast gain against its naive twin: log det(M + AᵀA) − log det M for each candidate."""
    rng = np.random.default_rng(1)
    M = d._information(blocks, rng.choice(len(blocks), 20, replace=False)) + d.RIDGE * np.eye(blocks.shape[-1])
    g = d._gains(blocks[:10], M)
    naive = [d.log_det(M + b.T @ b) - d.log_det(M) for b in blocks[:10]]
    np.testing.assert_allclose(g, naive, rtol=1e-9, atol=1e-9)


def test_exchange_never_lowers_log_det(blocks):
    rng = np.random.default_rng(2)
    start = [int(i) for i in rng.choice(len(blocks), 12, replace=False)]
    chosen, history = d.exchange(blocks, start, None, max_passes=4)
    assert all(b >= a - 1e-9 for a, b in zip(history, history[1:]))
    assert history[-1] > history[0]  # a random start is improvable
    assert len(set(chosen)) == 12
    M = d.RIDGE * np.eye(blocks.shape[-1]) + d._information(blocks, chosen)
    assert d.log_det(M) == pytest.approx(history[-1], abs=1e-9)
    greedy = d.greedy_d_optimal(blocks, 12)
    _, h2 = d.exchange(blocks, greedy, None, max_passes=4)
    assert h2[-1] >= h2[0] - 1e-12 and h2[0] > history[0]


def test_box_tracker_distance_and_facing_are_respected(robot):
    tracker = np.array([2000.0, 0.0, 500.0])
    box = (-200.0, 1100.0, -900.0, 900.0, -200.0, 1400.0)
    s = {**SMALL, "pool": 1500, "tool_mm": (0.0, 0.0, 120.0), "tracker_mm": tuple(tracker), "max_distance_mm": 2600.0, "facing_deg": 60.0, "box_mm": box}
    plan = d.plan_poses(robot, 12, s)
    tool = np.eye(4)
    tool[2, 3] = 120.0
    T = _target(robot, np.concatenate([plan.q, plan.random_q]), tool)
    p, z = T[:, :3, 3], T[:, :3, 2]
    b = np.reshape(box, (3, 2))
    assert np.all((p >= b[:, 0]) & (p <= b[:, 1]))
    to = tracker - p
    assert np.all(np.linalg.norm(to, axis=1) <= 2600.0)
    angle = np.degrees(np.arccos(np.einsum("ni,ni->n", z, to) / np.linalg.norm(to, axis=1)))
    assert np.all(angle <= 60.0 + 1e-9)
    assert plan.n_admissible < plan.n_candidates  # the constraints did cut the pool
    lim = robot.limits()
    assert np.all((plan.q >= lim[:, 0] + math.radians(5)) & (plan.q <= lim[:, 1] - math.radians(5)))


def test_candidates_are_chosen_from(robot):
    cand = d.candidate_pool(robot, d.PlanSettings(pool=200), np.random.default_rng(7))
    plan = d.plan_poses(robot, 12, SMALL, candidates=cand)
    assert all(np.any(np.all(np.isclose(cand, q), axis=1)) for q in plan.q)


def test_existing_poses_stay_fixed_in_the_design(robot):
    first = d.plan_poses(robot, 12, SMALL)
    more = d.plan_poses(robot, 6, {**SMALL, "seed": 4}, existing=first.q)
    np.testing.assert_array_equal(more.existing, first.q)
    assert more.q.shape == (6, 6) and more.planned.n_poses == 18
    assert more.planned.log_det > first.planned.log_det - 1.0  # per pose, adding good poses keeps it


def test_too_few_poses_candidates_and_bad_settings_are_refused(robot):
    with pytest.raises(ArmcalError, match="measure at least"):
        d.plan_poses(robot, 4, SMALL)
    with pytest.raises(ArmcalError, match="pass the joint margin and the constraints"):
        d.plan_poses(robot, 12, {**SMALL, "box_mm": (0, 1, 0, 1, 0, 1)})
    with pytest.raises(ArmcalError, match="xmin must be below xmax"):
        d.PlanSettings(box_mm=(5, 1, 0, 1, 0, 1))
    with pytest.raises(ArmcalError, match="need tracker_mm"):
        d.PlanSettings(facing_deg=30.0)
    with pytest.raises(ArmcalError, match="unknown plan setting"):
        d.PlanSettings.from_dict({"pools": 3})


def test_cli_writes_a_joint_file_that_simulate_and_read_joint_file_read(capsys, tmp_path):
    out = tmp_path / "poses.csv"
    assert main(["plan", "--robot", ROBOT, "--n", "12", "--pool", "300", "--passes", "2", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["n_new"] == 12 and doc["planned"]["log_det"] > doc["random"]["log_det"]
    assert doc["joint_errors"] == "none"  # auto: 12 poses are too few for the joint errors' 60 unknowns
    q, _ = read_joint_file(out)
    assert q.shape == (12, 6)
    truth = tmp_path / "s.csv"
    assert main(["simulate", "--robot", ROBOT, "--n", "3", "--out", str(truth)]) == 0
    assert main(["simulate", "--truth", str(tmp_path / "s.truth.json"), "--joints", str(out), "--out", str(tmp_path / "m.csv")]) == 0
    assert len(pd.read_csv(tmp_path / "m.csv")) == 12
    capsys.readouterr()
    assert main(["plan", "--robot", ROBOT, "--n", "12", "--pool", "300", "--out", str(out)]) == 2  # own output: needs --force
    assert "--force" in capsys.readouterr().err


def test_cli_add_to_an_existing_campaign(capsys, tmp_path):
    first = tmp_path / "first.csv"
    assert main(["plan", "--robot", ROBOT, "--n", "12", "--pool", "300", "--passes", "1", "--out", str(first)]) == 0
    more = tmp_path / "more.csv"
    assert main(["plan", "--robot", ROBOT, "--add", "4", "--existing", str(first), "--pool", "300", "--passes", "1", "--seed", "5", "--out", str(more)]) == 0
    assert "12 existing poses fixed" in capsys.readouterr().out
    assert read_joint_file(more)[0].shape == (4, 6)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--n", "3"], "measure at least"),
        (["--n", "12", "--box", "5,1,0,1,0,1"], "xmin must be below xmax"),
        (["--n", "12", "--box", "0,1,0,1,0,1"], "pass the joint margin"),
        (["--n", "12", "--add", "3"], "not both"),
        (["--n", "12", "--facing-deg", "30"], "need tracker_mm"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2_and_nothing_written(capsys, tmp_path, extra, message):
    out = tmp_path / "poses.csv"
    assert main(["plan", "--robot", ROBOT, "--pool", "200", *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_woodbury_rank_k_update_agrees_with_a_naive_inverse(blocks):
    rng = np.random.default_rng(4)
    M = d._information(blocks, rng.choice(len(blocks), 20, replace=False)) + d.RIDGE * np.eye(blocks.shape[-1])
    Minv = np.linalg.inv(M)
    b = blocks[7]
    np.testing.assert_allclose(d.woodbury(Minv, b), np.linalg.inv(M + b.T @ b), rtol=1e-8, atol=1e-10)
    M2 = M + b.T @ b
    np.testing.assert_allclose(d.woodbury(np.linalg.inv(M2), b, -1.0), Minv, rtol=1e-7, atol=1e-9)  # removing it again


def test_i_gain_is_the_rank_k_update_of_the_i_criterion(blocks):
    """The fast I-gain against its naive twin: trace(M⁻¹W) − trace((M + AᵀA)⁻¹W) by explicit inverses."""
    rng = np.random.default_rng(5)
    W = d.use_information(blocks)
    M = d._information(blocks, rng.choice(len(blocks), 20, replace=False)) + d.RIDGE * np.eye(blocks.shape[-1])
    g = d._i_gains(blocks[:10], M, W)
    naive = [np.trace(np.linalg.inv(M) @ W) - np.trace(np.linalg.inv(M + b.T @ b) @ W) for b in blocks[:10]]
    np.testing.assert_allclose(g, naive, rtol=1e-8)
    assert np.all(g > 0)  # a pose never makes prediction worse
    assert d.i_value(M, W) == pytest.approx(np.trace(np.linalg.inv(M) @ W), rel=1e-10)


@pytest.mark.parametrize("criterion", ["i", "d"])
def test_removal_gains_are_the_gains_of_the_design_less_one_pose(blocks, criterion):
    rng = np.random.default_rng(7)
    W = d.use_information(blocks)
    chosen = rng.choice(len(blocks), 20, replace=False)
    M = d._information(blocks, chosen) + d.RIDGE * np.eye(blocks.shape[-1])
    removals = d._Removals(blocks, M, W if criterion == "i" else None)
    for i in chosen[:3]:
        M_out = M - blocks[i].T @ blocks[i]
        direct = d._i_gains(blocks, M_out, W) if criterion == "i" else d._gains(blocks, M_out)
        np.testing.assert_allclose(removals.gains(blocks[i]), direct, rtol=1e-8, atol=1e-12 * np.abs(direct).max())


def test_use_information_is_the_mean_position_information(blocks):
    W = d.use_information(blocks)
    naive = sum(b[:3].T @ b[:3] for b in blocks) / len(blocks)
    np.testing.assert_allclose(W, naive, rtol=1e-12, atol=1e-12)


def test_exchange_never_raises_the_i_criterion(blocks):
    rng = np.random.default_rng(6)
    W = d.use_information(blocks)
    start = [int(i) for i in rng.choice(len(blocks), 12, replace=False)]
    chosen, history = d.exchange(blocks, start, None, max_passes=4, criterion="i", W=W)
    assert all(b <= a * (1 + 1e-9) for a, b in zip(history, history[1:]))
    assert history[-1] < history[0]  # a random start is improvable
    assert len(set(chosen)) == 12
    M = d.RIDGE * np.eye(blocks.shape[-1]) + d._information(blocks, chosen)
    assert d.i_value(M, W) == pytest.approx(history[-1], rel=1e-9)
    greedy = d.greedy(blocks, 12, criterion="i", W=W)
    _, h2 = d.exchange(blocks, greedy, None, max_passes=4, criterion="i", W=W)
    assert h2[-1] <= h2[0] * (1 + 1e-12) and h2[0] < history[0]


def test_each_criterion_wins_its_own_measure(robot):
    pi = d.plan_poses(robot, 15, {**SMALL, "criterion": "i"})
    pd_ = d.plan_poses(robot, 15, {**SMALL, "criterion": "d"})
    assert pi.criterion == "i" and pd_.criterion == "d"
    assert pi.planned.i_optimality < pd_.planned.i_optimality < pi.random.i_optimality
    assert pd_.planned.log_det > pi.planned.log_det
    assert pi.history == sorted(pi.history, reverse=True)  # trace(M⁻¹W), non-increasing


def test_cli_criterion_d_and_bad_criterion(capsys, tmp_path):
    out = tmp_path / "poses.csv"
    assert main(["plan", "--robot", ROBOT, "--n", "12", "--pool", "300", "--passes", "2", "--criterion", "d", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["criterion"] == "d" and doc["log_det_history"] == sorted(doc["log_det_history"])
    with pytest.raises(ArmcalError, match="criterion must be one of"):
        d.PlanSettings(criterion="a")


def test_cli_plans_for_the_joint_errors_calibrate_may_fit(capsys, tmp_path):
    """The default (auto) plans for harmonics + gravity when the poses are enough to identify
    them, as calibrate's cross-validated default may fit them; an explicit kind is kept."""
    out = tmp_path / "p.csv"
    assert main(["plan", "--robot", ROBOT, "--n", "25", "--pool", "300", "--passes", "1", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["joint_errors"] == "all" and any(p.startswith("δq") for p in doc["parameters"]) and "joint errors all" in doc["mode"]
    assert main(["plan", "--robot", ROBOT, "--n", "25", "--pool", "300", "--passes", "1", "--joint-errors", "none", "--out", str(out), "--force", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["joint_errors"] == "none" and not any(p.startswith("δq") for p in doc["parameters"])
