"""Compensated joints: Jacobians, the DLS step, geometric IK, pose and program compensation,
refusals, the output file and the ``armcal compensate`` command."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch

from armcal.calibrator import Calibrator
from armcal.cli import main as armcal
from armcal.compensate import (
    STATUSES,
    CompensationSettings,
    Status,
    compensate_poses,
    compensate_program,
    configuration_sign,
    nominal_ik,
    reach_bound,
    write_compensation,
)
from armcal.data import Targets, write_poses
from armcal.errors import ArmcalError
from armcal.geometry.kinematics import forward_kinematics, forward_kinematics_naive
from armcal.geometry.ik import dls_step, geometric_jacobian, model_jacobian, skeleton_jacobian
from armcal.model.robot import load_robot
from armcal.geometry.rotations import so3_log
from armcal.simulate import simulate, true_pose

ROBOT = "staubli_tx2_90l"


def _well_conditioned(q, dh, convention, ratio=2e-2):
    """Rows of q whose 6×6 Jacobian (orientation rows × 1000 mm) has σ_min/σ_max ≥ ratio."""
    T, links = forward_kinematics(torch.as_tensor(q), dh, convention, return_links=True)
    J = geometric_jacobian(links, T[:, :3, 3], convention).numpy()
    J[:, 3:] *= 1000.0
    s = np.linalg.svd(J, compute_uv=False)
    return s[:, -1] >= ratio * s[:, 0]


def _joints(robot, n, seed, margin_deg=10.0):
    """Random joints inside the limits (with a margin) and away from singularities."""
    rng = np.random.default_rng(seed)
    lim = robot.limits()
    lo = np.maximum(lim[:, 0], -math.pi) + math.radians(margin_deg)
    hi = np.minimum(lim[:, 1], math.pi) - math.radians(margin_deg)
    q = lo + (hi - lo) * rng.random((4 * n, 6))
    q = q[_well_conditioned(q, robot.dh_table(), robot.convention)]
    return q[:n]


@pytest.fixture(scope="module")
def robot():
    return load_robot(ROBOT)


@pytest.fixture(scope="module")
def campaign(robot):
    return simulate(robot, "realistic", 400, seed=3)


@pytest.fixture(scope="module")
def lm_cal(robot, campaign):
    meas, _ = campaign
    return Calibrator(robot, method="lm", identification={"joint_errors": "none"}).fit(meas)


@pytest.fixture(scope="module")
def hybrid_cal(robot, campaign):
    meas, _ = campaign
    params = {"max_epochs": 3, "hidden_pos": [32, 16], "hidden_rot": [32, 16], "batch_size": 64}
    return Calibrator(robot, method="hybrid", params=params, identification={"joint_errors": "none"}, keep_better=False).fit(meas)


def _angle_deg(R1, R2):
    return np.degrees(np.linalg.norm(so3_log(torch.as_tensor(R1 @ np.swapaxes(R2, -1, -2))).numpy(), axis=-1))


# ----------------------------------------------------------------------------------------------
# Pure pieces


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_geometric_jacobian_matches_finite_differences(robot, convention):
    dh = robot.dh_table().clone()
    dh[1, 4] = math.radians(0.3)  # a Hayati beta
    tool = np.eye(4)
    tool[:3, 3] = [3.0, -4.0, 120.0]
    q = _joints(robot, 4, seed=1)
    _, J = skeleton_jacobian(torch.as_tensor(q), dh, convention, torch.as_tensor(tool))
    h = 1e-6
    for i in range(len(q)):
        T0 = forward_kinematics_naive(q[i], dh.numpy(), convention, tool=tool)
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            Tp = forward_kinematics_naive(q[i] + dq, dh.numpy(), convention, tool=tool)
            Tm = forward_kinematics_naive(q[i] - dq, dh.numpy(), convention, tool=tool)
            v = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            W = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T0[:3, :3].T
            w = np.array([W[2, 1], W[0, 2], W[1, 0]])
            np.testing.assert_allclose(J[i, :3, k].numpy(), v, atol=1e-5)
            np.testing.assert_allclose(J[i, 3:, k].numpy(), w, atol=1e-8)


def test_model_jacobian_matches_geometric(robot):
    q = torch.as_tensor(_joints(robot, 5, seed=2))
    dh = robot.dh_table()
    _, J_geo = skeleton_jacobian(q, dh, robot.convention)
    _, J_ad = model_jacobian(lambda x: forward_kinematics(x, dh, robot.convention), q)
    torch.testing.assert_close(J_ad, J_geo, atol=1e-10, rtol=0)


def test_dls_step_square_and_wide():
    rng = np.random.default_rng(0)
    J = rng.normal(size=(3, 6, 6))
    e = rng.normal(size=(3, 6))
    dq = dls_step(torch.as_tensor(J), torch.as_tensor(e), torch.zeros(3)).numpy()
    np.testing.assert_allclose(dq, np.linalg.solve(J, e[..., None])[..., 0], atol=1e-10)
    Jw = J[:, :3]
    dq = dls_step(torch.as_tensor(Jw), torch.as_tensor(e[:, :3]), torch.zeros(3)).numpy()
    np.testing.assert_allclose(dq, np.einsum("nij,nj->ni", np.linalg.pinv(Jw), e[:, :3]), atol=1e-10)  # minimum norm
    lam = 0.7
    dq = dls_step(torch.as_tensor(J), torch.as_tensor(e), torch.full((3,), lam)).numpy()
    ref = np.linalg.solve(np.swapaxes(J, 1, 2) @ J + lam * np.eye(6), np.einsum("nji,nj->ni", J, e)[..., None])[..., 0]
    np.testing.assert_allclose(dq, ref, atol=1e-10)


def test_reach_bound_and_configuration_sign(robot):
    dh = robot.dh_table()
    assert reach_bound(dh) == pytest.approx(50 + 500 + 50 + 550 + 100)
    q = _joints(robot, 200, seed=3)
    P = robot.fk(q, base=False, tool=False).numpy()[:, :3, 3]
    assert np.all(np.linalg.norm(P, axis=1) <= reach_bound(dh))
    # the TX2 wrist: flipping q5 through 0 (q4 + π, −q5, q6 + π is the same pose) flips det J
    q2 = q.copy()
    q2[:, 3] += math.pi
    q2[:, 4] *= -1
    q2[:, 5] += math.pi
    np.testing.assert_allclose(robot.fk(q2, base=False, tool=False).numpy(), robot.fk(q, base=False, tool=False).numpy(), atol=1e-9)
    assert np.all(configuration_sign(q, dh, robot.convention) == -configuration_sign(q2, dh, robot.convention))


def test_nominal_ik_finds_in_limit_solutions(robot):
    q = _joints(robot, 60, seed=4, margin_deg=2.0)
    T = robot.fk(q).numpy()
    ik = nominal_ik(robot, T)
    assert ik.ok.all()
    lim = robot.limits()
    assert np.all((ik.q >= lim[:, 0]) & (ik.q <= lim[:, 1]))
    T_ik = forward_kinematics_naive(ik.q[0], robot.dh_table().numpy(), robot.convention, tool=robot.tool_matrix())
    np.testing.assert_allclose(T_ik, T[0], atol=1e-6)
    np.testing.assert_allclose(robot.fk(ik.q).numpy()[:, :3, 3], T[:, :3, 3], atol=1e-6)
    # from q0 it stays on q0's branch: back to the joints the poses came from
    ik0 = nominal_ik(robot, T, q0=q + 0.05)
    assert ik0.ok.all()
    np.testing.assert_allclose(ik0.q, q, atol=1e-7)
    # position only: 3 equations, the rest of the arm stays near the start
    ikp = nominal_ik(robot, T, q0=q + 0.02, orientation=False)
    np.testing.assert_allclose(robot.fk(ikp.q).numpy()[:, :3, 3], T[:, :3, 3], atol=1e-6)
    assert np.all(np.isnan(ikp.orientation_deg))


# ----------------------------------------------------------------------------------------------
# Pose compensation


def test_model_targets_are_met(hybrid_cal, robot):
    """Targets the model itself predicts: the joints found reproduce them to < 1e-4 mm."""
    cal = hybrid_cal
    assert cal.networks_ is not None and cal.kept_["position"] == "network" and cal.kept_["orientation"] == "network"
    q = _joints(robot, 40, seed=5)
    P, R = cal.predict(q)
    start = q + np.random.default_rng(0).normal(0.0, 0.01, q.shape)
    res = compensate_poses(cal, Targets(position=P, rotation=R))  # no start joints: geometric IK first
    assert (res.status == "ok").all(), res.reason[res.status != "ok"]
    P2, R2 = cal.predict(res.q)
    assert np.linalg.norm(P2 - P, axis=1).max() < 1e-4
    assert _angle_deg(R, R2).max() < 1e-5
    np.testing.assert_allclose(res.residual_mm, np.linalg.norm(P2 - P, axis=1), atol=1e-9)
    start[20:] = np.nan  # the second half has no start joints: geometric IK for those rows
    with_start = compensate_poses(cal, Targets(position=P, rotation=R, q=start))
    assert (with_start.status == "ok").all()
    np.testing.assert_allclose(with_start.q[:20], q[:20], atol=1e-5)  # back on the branch of the start
    np.testing.assert_allclose(with_start.q_start[:20], start[:20])
    assert np.isfinite(with_start.q_start[20:]).all()
    P3, _ = cal.predict(with_start.q)
    assert np.linalg.norm(P3 - P, axis=1).max() < 1e-4


def test_jacobian_choices_reach_the_same_joints(hybrid_cal, robot):
    q = _joints(robot, 10, seed=6)
    P, R = hybrid_cal.predict(q)
    tg = Targets(position=P, rotation=R, q=q + 0.02)
    sols = {j: compensate_poses(hybrid_cal, tg, jacobian=j) for j in ("auto", "model", "skeleton")}
    for j, r in sols.items():
        assert r.ok.all(), j
    np.testing.assert_allclose(sols["model"].q, sols["skeleton"].q, atol=1e-6)
    np.testing.assert_allclose(sols["auto"].q, sols["model"].q, atol=1e-6)
    assert sols["model"].iterations.max() <= 4  # Gauss–Newton on the model's own Jacobian


def test_position_only_targets(hybrid_cal, robot):
    q = _joints(robot, 10, seed=7)
    P, _ = hybrid_cal.predict(q)
    res = compensate_poses(hybrid_cal, Targets(position=P, q=q + 0.01))
    assert res.ok.all()
    assert np.all(np.isnan(res.residual_deg))
    P2, _ = hybrid_cal.predict(res.q)
    assert np.linalg.norm(P2 - P, axis=1).max() < 1e-4
    assert np.abs(res.q - q).max() < 0.05  # minimum-norm steps: the arm stays near its start


def test_tracker_frame_and_session(lm_cal, robot):
    """Targets are in the tracker frame: the session's base frame maps them into the base frame."""
    q = _joints(robot, 5, seed=8)
    P, R = lm_cal.predict(q, session="default")
    res = compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q + 0.01), session="default")
    assert res.ok.all()
    Pb, _ = lm_cal.predict_base(res.q)
    np.testing.assert_allclose(res.desired_base[:, :3, 3], Pb, atol=1e-4)
    np.testing.assert_allclose(res.q, q, atol=1e-6)


def test_unreachable_rows_are_refused_and_the_batch_goes_on(hybrid_cal, robot):
    q = _joints(robot, 6, seed=9)
    P, R = hybrid_cal.predict(q)
    B = hybrid_cal.geometric_.bases[next(iter(hybrid_cal.geometric_.bases))]
    P[2] = B[:3, :3] @ np.array([3000.0, 0.0, 500.0]) + B[:3, 3]  # 3 m from the robot base
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R))
    assert res.status[2] == "unreachable"
    assert "reach" in res.reason[2] and "3041" in res.reason[2]
    assert np.isnan(res.q[2]).all()
    others = np.delete(np.arange(6), 2)
    assert (res.status[others] == "ok").all()
    assert res.counts()["unreachable"] == 1 and res.counts()["ok"] == 5
    s = res.summary_line()
    assert s.startswith("compensated 5 of 6 targets; refused: unreachable 1; worst residual")
    # a point inside the reach bound that no orientation can meet from its start: the solve stalls
    far = q[:1].copy()
    P4, R4 = hybrid_cal.predict(far)
    P4 = P4 + 60.0 * (P4 - B[:3, 3]) / np.linalg.norm(P4 - B[:3, 3])  # beyond the arm, pushed outwards
    r4 = compensate_poses(hybrid_cal, Targets(position=P4, rotation=R4, q=far))
    assert r4.status[0] in ("unreachable", "branch_change")
    assert r4.reason[0]


def test_solution_outside_joint_limits_is_refused(hybrid_cal, robot):
    lim_deg = math.degrees(robot.limits()[4, 1])  # joint 5: −115°…140°, no 2π alias inside the limits
    q = _joints(robot, 3, seed=10)
    q[:, 4] = math.radians(lim_deg - 5.0)
    q[1, 4] = math.radians(lim_deg + 0.6)  # the pose needs joint 5 beyond its limit
    P, R = hybrid_cal.predict(q)
    start = q.copy()
    start[1, 4] = math.radians(lim_deg - 0.2)
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R, q=start))
    assert res.status[1] == "joint_limits"
    assert "joint 5" in res.reason[1] and "140.00" in res.reason[1]
    assert res.status[0] == "ok" and res.status[2] == "ok"
    assert res.residual_mm[1] < 1e-4  # it did converge: refused for the limit alone


def test_branch_changes_are_refused(hybrid_cal, robot):
    q = _joints(robot, 3, seed=11)
    q[:, 4] = np.where(np.abs(q[:, 4]) < 0.3, 0.5, q[:, 4])
    P, R = hybrid_cal.predict(q)
    start = q.copy()
    start[0, 0] += math.radians(25.0)  # far from the solution: the solve moves joint 1 by 25°
    # joint 5 just across the wrist singularity: a small move, but the wrist flips
    q_flip = q[2:3].copy()
    q_flip[0, 4] = math.radians(-2.0)
    P[2], R[2] = (x[0] for x in hybrid_cal.predict(q_flip))
    start[2] = q_flip[0]
    start[2, 4] = math.radians(2.0)
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R, q=start))
    assert res.status[0] == "branch_change" and "joint 1 moved" in res.reason[0]
    assert res.status[1] == "ok"
    assert res.status[2] == "branch_change" and "flips" in res.reason[2]
    # a looser threshold accepts the 25° move
    loose = compensate_poses(hybrid_cal, Targets(position=P[:1], rotation=R[:1], q=start[:1]), max_joint_change_deg=40.0)
    assert loose.status[0] == "ok"


def test_not_converged_when_iterations_run_out(hybrid_cal, robot):
    q = _joints(robot, 2, seed=12)
    P, R = hybrid_cal.predict(q)
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R, q=q + 0.01), max_iterations=1, tol_mm=1e-9, tol_deg=1e-9)
    assert set(res.status) == {"not_converged"}
    assert "after 1 iterations" in res.reason[0]
    assert set(res.status) <= set(STATUSES)


def test_settings_validate_reject_unknown_keys_and_round_trip():
    s = CompensationSettings()
    assert (s.max_iterations, s.tol_mm, s.tol_deg, s.max_joint_change_deg, s.jacobian) == (20, 1e-4, 1e-5, 20.0, "auto")
    with pytest.raises(ArmcalError, match=r"unknown compensation setting\(s\) tol_um; valid settings are max_iterations, tol_mm"):
        CompensationSettings.from_dict({"tol_um": 1.0})
    for bad in ({"max_iterations": 0}, {"tol_mm": -1.0}, {"jacobian": "numeric"}, {"chunk_size": 2.5}, {"ik_seeds": 0}, {"unreachable_deg": float("nan")}):
        with pytest.raises(ArmcalError, match=next(iter(bad))):
            CompensationSettings.from_dict(bad)
    seeds = np.zeros((2, 6))
    seeds[1, 2] = 0.5
    c = CompensationSettings.from_dict({"ik_seeds": seeds, "tol_mm": 1e-3})
    assert c.ik_seeds == ((0.0,) * 6, (0.0, 0.0, 0.5, 0.0, 0.0, 0.0))
    assert CompensationSettings.from_dict(c.to_dict()) == c
    assert tuple(x.value for x in Status) == STATUSES == ("ok", "unreachable", "joint_limits", "branch_change", "not_converged", "configuration_change", "uncertain")


def test_keyword_options_and_settings_object_agree(lm_cal, robot):
    q = _joints(robot, 4, seed=17)
    P, R = lm_cal.predict(q)
    tg = Targets(position=P, rotation=R, q=q + 0.01)
    a = compensate_poses(lm_cal, tg, max_iterations=3, tol_mm=1e-3)
    b = compensate_poses(lm_cal, tg, settings=CompensationSettings(max_iterations=3, tol_mm=1e-3))
    np.testing.assert_array_equal(a.q, b.q)
    assert list(a.status) == list(b.status)
    with pytest.raises(ArmcalError, match="unknown compensation setting.*tolerance"):
        compensate_poses(lm_cal, tg, tolerance=1e-3)
    with pytest.raises(ArmcalError, match="unknown compensation setting.*max_iter"):
        compensate_program(lm_cal, q, max_iter=3)


# ----------------------------------------------------------------------------------------------
# Program compensation


def test_program_moves_the_real_arm_towards_the_nominal_intent(lm_cal, campaign, robot):
    """A nominal program compensated with an lm model of a simulated arm: the real arm lands
    closer to what the nominal model intended than the raw program does."""
    _, truth = campaign
    geo = lm_cal.geometric_
    q = _joints(robot, 30, seed=13)
    res = compensate_program(lm_cal, q)
    assert res.ok.mean() >= 0.9
    ok = res.ok
    # the intent, computed independently: nominal chain in the model's frames (tracker frame)
    B = geo.bases[next(iter(geo.bases))]
    tool = geo.tools[next(iter(geo.tools))]
    intent = np.stack([B @ forward_kinematics_naive(qi, robot.dh_table().numpy(), robot.convention, tool=tool) for qi in q[ok]])
    P_raw, R_raw = true_pose(truth, q[ok])
    P_cmp, R_cmp = true_pose(truth, res.q[ok])
    e_raw = np.linalg.norm(P_raw - intent[:, :3, 3], axis=1)
    e_cmp = np.linalg.norm(P_cmp - intent[:, :3, 3], axis=1)
    assert e_raw.mean() > 0.5  # the nominal program misses by about a millimetre
    assert e_cmp.mean() < 0.3 * e_raw.mean()
    assert _angle_deg(R_cmp, intent[:, :3, :3]).mean() < _angle_deg(R_raw, intent[:, :3, :3]).mean()
    # what the model predicts at the compensated joints is the intent
    P_pred, _ = lm_cal.predict(res.q[ok])
    assert np.linalg.norm(P_pred - intent[:, :3, 3], axis=1).max() < 1e-4
    np.testing.assert_allclose(res.q_start, q)


# ----------------------------------------------------------------------------------------------
# Output file and command line


def test_write_compensation(tmp_path, hybrid_cal, robot):
    q = _joints(robot, 4, seed=14)
    P, R = hybrid_cal.predict(q)
    P[1] = [1e5, 0.0, 0.0]
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R, q=q + 0.01))
    out = tmp_path / "comp.csv"
    write_compensation(res, out, extra=pd.DataFrame({"id": [10, 11, 12, 13]}))
    df = pd.read_csv(out)
    assert list(df.columns) == ["id", "q1", "q2", "q3", "q4", "q5", "q6", "status", "reason", "solver_residual_mm", "solver_residual_deg", "configuration", "orientation_source", "session", "target"]
    assert list(df["id"]) == [10, 11, 12, 13]
    np.testing.assert_allclose(df.loc[[0, 2, 3], ["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy(), np.degrees(res.q[[0, 2, 3]]), atol=1e-9)
    assert df.loc[1, ["q1", "q6"]].isna().all() and df.loc[1, "status"] == "unreachable"
    assert (df["solver_residual_mm"].fillna(0) < 1e-4).all()


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory, hybrid_cal):
    d = tmp_path_factory.mktemp("model") / "hybrid"
    hybrid_cal.save(d)
    return d


def test_cli_compensate_poses_and_program(tmp_path, model_dir, hybrid_cal, robot, capsys):
    q = _joints(robot, 5, seed=15)
    P, R = hybrid_cal.predict(q)
    P[4] = [0.0, 0.0, 1e5]
    targets = tmp_path / "targets.csv"
    write_poses(targets, P, R, extra=pd.DataFrame({"name": list("abcde")}))
    out = tmp_path / "q.csv"
    assert armcal(["compensate", str(model_dir), str(targets), "--out", str(out), "--frame", "tracker"]) == 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("compensated 4 of 5 targets; refused: unreachable 1; worst residual") and str(out) in line
    df = pd.read_csv(out)
    assert list(df["name"]) == list("abcde") and list(df["status"]) == ["ok"] * 4 + ["unreachable"]
    P2, _ = hybrid_cal.predict(np.radians(df.loc[:3, ["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy()))
    assert np.linalg.norm(P2 - P[:4], axis=1).max() < 1e-4

    prog = tmp_path / "prog.csv"
    pd.DataFrame(q, columns=[f"q{i}" for i in range(1, 7)]).to_csv(prog, index=False)
    out2 = tmp_path / "q2.parquet"
    assert armcal(["compensate", str(model_dir), str(prog), "--joints", "--joint-units", "rad", "--out", str(out2)]) == 0
    assert capsys.readouterr().out.startswith("compensated 5 of 5 targets; refused: none")
    df2 = pd.read_parquet(out2)
    assert (df2["status"] == "ok").all() and np.abs(np.radians(df2[["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy()) - q).max() < math.radians(2)


def test_cli_bad_inputs_are_one_line_errors(tmp_path, model_dir, capsys):
    targets = tmp_path / "t.csv"
    pd.DataFrame({"x": [1.0], "y": [2.0]}).to_csv(targets, index=False)
    assert armcal(["compensate", str(tmp_path / "no-model"), str(targets), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("armcal: error:") and "no model directory" in err and len(err.splitlines()) == 1
    assert armcal(["compensate", str(model_dir), str(targets), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("armcal: error:") and "z" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.csv").exists()
    prog = tmp_path / "p.csv"
    pd.DataFrame({"q1": [0.0], "q2": [0.0]}).to_csv(prog, index=False)
    assert armcal(["compensate", str(model_dir), str(prog), "--joints", "--out", str(tmp_path / "o.csv")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    far = tmp_path / "far.csv"  # tracker-frame coordinates read as base-frame ones: a frame mix-up, nothing written
    pd.DataFrame({"x": [2500.0, 2600.0], "y": [-3000.0, -3100.0], "z": [200.0, 250.0]}).to_csv(far, index=False)
    assert armcal(["compensate", str(model_dir), str(far), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "every target lies beyond the arm's reach" in err and "--frame tracker" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o.csv").exists()


def test_several_sessions_need_a_session_label():
    from helpers import tracker_campaign

    robot, _, meas, frames = tracker_campaign(n=120, seed=2, sessions=2)
    cal = Calibrator(robot, method="frames").fit(meas)
    q = _joints(robot, 4, seed=16)
    P, R = cal.predict(q, session=np.array(["s2"] * 4))
    with pytest.raises(ArmcalError, match="several tracker sessions"):
        compensate_poses(cal, Targets(position=P, rotation=R, q=q + 0.01))
    res = compensate_poses(cal, Targets(position=P, rotation=R, q=q + 0.01), session="s2")
    assert res.ok.all()
    np.testing.assert_allclose(res.q, q, atol=1e-6)
    wrong = compensate_poses(cal, Targets(position=P, rotation=R, q=q + 0.01, session=["s1"] * 4))
    assert not np.allclose(np.nan_to_num(wrong.q), q, atol=1e-3)  # the other tracker frame: other joints or refused


# ----------------------------------------------------------------------------------------------
# Configurations, home, frames, position-only orientation, target layouts


def _wrapped(x):
    return (np.asarray(x) + math.pi) % (2 * math.pi) - math.pi


def test_staubli_configuration_flags_by_hand(robot):
    from armcal.model.configuration import configuration_flags, configuration_names

    # q2 = 0: upper arm vertical, the wrist centre lies at x₁ = a1 + d4·sin(q3) = 50 + 550·sin q3 along frame 1's x
    q = np.radians([[0, 0, 90, 0, 90, 0], [0, 0, -90, 0, -30, 0], [180, 0, 90, 0, -10, 0], [30, 0, -3, 0, 20, 0]])
    flags = configuration_flags(q, robot)
    # x₁ = 600, 50 − 550 = −500, 600 (q1 turns frame 1 with the arm), 50 − 28.8 = 21.2 > 0
    assert flags.tolist() == [[1, 1, 1], [-1, -1, -1], [1, 1, -1], [1, -1, 1]]
    assert configuration_names(flags, "staubli").tolist() == [
        "righty,epositive,wpositive", "lefty,enegative,wnegative", "righty,epositive,wnegative", "righty,enegative,wpositive"]
    assert configuration_flags(q[0], robot).shape == (3,)  # any leading shape
    assert configuration_flags(q.reshape(2, 2, 6), robot).shape == (2, 2, 3)


def test_ur_configuration_flags_by_hand():
    from armcal.model.configuration import configuration_family, configuration_flags, configuration_names, parse_configuration

    ur = load_robot("ur10")
    assert configuration_family(ur) == "ur"
    # home: upper arm up, forearm along −x (a3 < 0): wrist point p05 = (−688, −164, 739) mm, x₁ = +x: p05·x₁ < 0 → left;
    # elbow −sin(90°)·(−1) > 0 → up; sin(−90°) < 0 → wrist down.
    # second: q2 = −135°, q3 = −90°: upper arm up and along +x, forearm down along +x: p05·x₁ ≈ 838 ± 116 > 0 → right;
    # −sin(−90°)·(+1) > 0 → up (elbow 560 mm high, above the shoulder–wrist line); sin 30° > 0 → wrist up
    # third: q2 = 135°, q3 = 90°: upper arm down along +x to the elbow (433, −306), forearm up along +x to (838, 99):
    # right; the elbow lies below the shoulder–wrist line, −sin 90°·(+1) < 0 → down
    q = np.radians([[0, -90, 90, -90, -90, 0], [0, -135, -90, 0, 30, 0], [0, 135, 90, 0, 30, 0]])
    names = configuration_names(configuration_flags(q, ur), "ur").tolist()
    assert names == ["shoulder_left,elbow_up,wrist_down", "shoulder_right,elbow_up,wrist_up", "shoulder_right,elbow_down,wrist_up"]
    assert parse_configuration("elbow_down shoulder_left", "ur").tolist() == [-1, -1, 0]
    with pytest.raises(ArmcalError, match="righty"):
        parse_configuration("righty,elbowup", "staubli")
    with pytest.raises(ArmcalError, match="both"):
        parse_configuration("righty,lefty", "staubli")


def _config(q, robot):
    from armcal.model.configuration import configuration_flags, configuration_names

    return configuration_names(configuration_flags(q, robot), "staubli")


def test_requested_configuration_is_kept(lm_cal, robot):
    q = _joints(robot, 6, seed=20)
    P, R = lm_cal.predict(q)
    want = _config(q, robot)
    res = compensate_poses(lm_cal, Targets(position=P, rotation=R), configuration=want)
    assert res.ok.all(), res.reason
    assert res.configuration.tolist() == want.tolist()
    np.testing.assert_allclose(_wrapped(res.q - q), 0.0, atol=1e-6)  # the joints the poses came from, up to turns of 2π
    # the same poses asked in the other wrist: either served in it, or refused; never another configuration with ok
    other = np.array([w.replace("wpositive", "x").replace("wnegative", "wpositive").replace("x", "wnegative") for w in want], dtype=object)
    res2 = compensate_poses(lm_cal, Targets(position=P, rotation=R), configuration=other)
    assert res2.ok.any()
    assert (res2.configuration[res2.ok] == other[res2.ok]).all()
    # a configuration column in the targets does the same
    res3 = compensate_poses(lm_cal, Targets(position=P, rotation=R, configuration=want))
    np.testing.assert_allclose(res3.q, res.q, atol=1e-9)


def _stretched(robot, n, seed):
    """Joints inside the limits (margin 0.8) with the elbow almost stretched (q3 ≈ 0, σ 0.3°): the
    edge of the workspace, where the skeleton's reach ends within micrometres of the model's."""
    rng = np.random.default_rng(seed)
    lim = robot.limits()
    q = 0.8 * lim[:, 0] + 0.8 * (lim[:, 1] - lim[:, 0]) * rng.random((n, 6))
    q[:, 2] = math.radians(0.3) * rng.standard_normal(n)
    return q


def _served_where_the_model_reaches(cal, P, R, res):
    """Every target served, the model landing on it, in the configuration the column names."""
    assert res.ok.all(), [r for r in res.reason if r]
    P2, R2 = cal.predict(res.q)
    assert np.linalg.norm(P2 - P, axis=1).max() <= 1.01e-4
    assert _angle_deg(R2, R).max() <= 1.01e-5
    assert res.configuration.tolist() == _config(res.q, cal.geometric_.robot).tolist()


def test_poses_just_past_the_skeletons_reach_are_served(hybrid_cal, robot):
    """Poses the model reaches with the arm stretched: its corrections carry some of them just
    past the skeleton's workspace, so the skeleton's IK has no solution (armcal refused three of
    these forty as unreachable); its nearest approach starts the model's solve instead."""
    q = _stretched(robot, 40, seed=0)
    P, R = hybrid_cal.predict(q)
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R))
    _served_where_the_model_reaches(hybrid_cal, P, R, res)
    geo = hybrid_cal.geometric_
    dh, conv = geo.robot.dh_table(), geo.robot.convention
    tool = torch.as_tensor(np.array(geo.tool_matrices_numpy(res.target, len(q))))
    T = forward_kinematics(torch.as_tensor(res.q_start), dh, conv, tool=tool).numpy()
    P_base, _ = hybrid_cal.predict_base(q)
    miss = np.linalg.norm(T[:, :3, 3] - P_base, axis=1)
    past = miss > 1e-3
    assert past.sum() >= 2  # those starts are no skeleton solution: the skeleton does not reach the pose
    # the same poses 0.5 mm farther past the skeleton's edge: within unreachable_mm of its approach, so
    # the model's solve tries, but beyond the model's reach too: the skeleton's refusal, and no joints
    out = (P_base - T[:, :3, 3])[past] / miss[past, None]
    B = geo.bases[next(iter(geo.bases))]
    P_far = P[past] + 0.5 * out @ B[:3, :3].T
    far = compensate_poses(hybrid_cal, Targets(position=P_far, rotation=R[past]))
    assert set(far.status) == {"unreachable"}, far.reason
    assert all("geometric IK found no joints" in r for r in far.reason)
    assert np.isnan(far.q).all() and np.isnan(far.q_start).all() and np.isnan(far.residual_mm).all()


def test_a_free_configuration_falls_back_to_the_next_one(hybrid_cal, robot, monkeypatch):
    """With the configuration left free, a pose the model cannot reach in the skeleton's
    configuration nearest to home (next to the stretched elbow) is served in another one; a
    requested configuration is never traded."""
    q = _stretched(robot, 40, seed=2)
    P, R = hybrid_cal.predict(q)
    res = compensate_poses(hybrid_cal, Targets(position=P, rotation=R))
    _served_where_the_model_reaches(hybrid_cal, P, R, res)
    from armcal.compensate import stages

    fallback = stages.retry_other_configurations
    monkeypatch.setattr(stages, "retry_other_configurations", lambda *a, **k: None)
    monkeypatch.setattr(stages, "continue_solves", lambda *a, **k: None)  # the nearest configuration's first solve alone
    first = compensate_poses(hybrid_cal, Targets(position=P, rotation=R))
    lost = ~first.ok
    assert lost.sum() >= 2  # refused in the nearest configuration alone
    assert (first.configuration[first.ok] == res.configuration[first.ok]).all()
    monkeypatch.setattr(stages, "retry_other_configurations", fallback)
    want = first.configuration.copy()
    want[lost] = _config(first.q_start[lost], robot)  # the configuration that failed, now requested
    asked = compensate_poses(hybrid_cal, Targets(position=P, rotation=R), configuration=want)
    assert (asked.configuration[asked.ok] == want[asked.ok]).all()
    assert not asked.ok[lost].any()  # (without the continuation of stalled solves, which may serve one there: see below)
    monkeypatch.undo()
    asked = compensate_poses(hybrid_cal, Targets(position=P, rotation=R), configuration=want)
    assert (asked.configuration[asked.ok] == want[asked.ok]).all()  # whatever is served keeps the requested configuration


def test_nearest_to_home_with_turns_of_360(lm_cal, robot):
    q = _joints(robot, 3, seed=21)
    q[:, 5] = math.radians(120.0)  # joint 6 (±270°): 120° and −240° are the same joint position
    P, R = lm_cal.predict(q)
    want = _config(q, robot)
    home = robot.home_joints()
    near_0 = compensate_poses(lm_cal, Targets(position=P, rotation=R), configuration=want, home=home)
    home2 = home.copy()
    home2[5] = math.radians(-200.0)
    near_m200 = compensate_poses(lm_cal, Targets(position=P, rotation=R), configuration=want, home=home2)
    assert near_0.ok.all() and near_m200.ok.all()
    np.testing.assert_allclose(np.degrees(near_0.q[:, 5]), 120.0, atol=1e-3)
    np.testing.assert_allclose(np.degrees(near_m200.q[:, 5]), -240.0, atol=1e-3)
    np.testing.assert_allclose(near_0.q[:, :5], near_m200.q[:, :5], atol=1e-6)


def test_configuration_change_is_refused(lm_cal, robot):
    q = _joints(robot, 2, seed=22)
    q[:, 4] = np.where(np.abs(q[:, 4]) < 0.3, 0.6, q[:, 4])
    P, R = lm_cal.predict(q)
    want = _config(q, robot)
    flipped = np.array([w.replace("wpositive", "x").replace("wnegative", "wpositive").replace("x", "wnegative") for w in want], dtype=object)
    res = compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q), configuration=flipped)  # the start is in the other wrist
    assert set(res.status) == {"configuration_change"}
    assert want[0] in res.reason[0] and flipped[0] in res.reason[0]
    assert np.isnan(res.to_frame()["q1"]).all()


def test_base_tracker_and_work_frames_agree(lm_cal, robot):
    from armcal.compensate import work_object_matrix

    q = _joints(robot, 4, seed=23)
    want = _config(q, robot)
    P_t, R_t = lm_cal.predict(q)
    P_b, R_b = lm_cal.predict_base(q)
    W = work_object_matrix("400,-100,250,10,-20,30")
    np.testing.assert_allclose(W, work_object_matrix([400, -100, 250, 10, -20, 30]))
    Wi = np.linalg.inv(W)
    P_w, R_w = P_b @ Wi[:3, :3].T + Wi[:3, 3], Wi[:3, :3] @ R_b
    res = {
        "tracker": compensate_poses(lm_cal, Targets(position=P_t, rotation=R_t), frame="tracker", configuration=want),
        "base": compensate_poses(lm_cal, Targets(position=P_b, rotation=R_b), frame="base", configuration=want),
        "work": compensate_poses(lm_cal, Targets(position=P_w, rotation=R_w), frame="work", work_object=W, configuration=want),
    }
    for r in res.values():
        assert r.ok.all()
        np.testing.assert_allclose(r.q, res["tracker"].q, atol=1e-6)
    np.testing.assert_allclose(_wrapped(res["base"].q - q), 0.0, atol=1e-6)
    with pytest.raises(ArmcalError, match="work"):
        compensate_poses(lm_cal, Targets(position=P_b, rotation=R_b), frame="work")
    with pytest.raises(ArmcalError, match="frame"):
        compensate_poses(lm_cal, Targets(position=P_b, rotation=R_b), frame="world")


def test_position_only_orientation_source(lm_cal, robot):
    q = _joints(robot, 4, seed=24)
    P, _ = lm_cal.predict(q)
    start = q.copy()
    start[2:] = np.nan
    want = _config(q, robot)
    res = compensate_poses(lm_cal, Targets(position=P, q=start), configuration=want)
    assert res.ok.all()
    assert res.orientation_source.tolist() == ["start", "start", "nominal_ik", "nominal_ik"]
    assert res.configuration.tolist() == want.tolist()
    lim = robot.limits()
    assert np.all((res.q >= lim[:, 0]) & (res.q <= lim[:, 1]))
    P2, _ = lm_cal.predict(res.q)
    assert np.linalg.norm(P2 - P, axis=1).max() < 1e-4
    full = compensate_poses(lm_cal, Targets(position=P, rotation=lm_cal.predict(q)[1]))
    assert set(full.orientation_source) == {"target"}


def test_pose_targets_on_a_position_only_model_warn(robot, campaign):
    """A position-only model never identified its tool orientation: pose targets are served, with
    a warning that their orientations go through the robot file's tool rotation; position-only
    targets are not warned about."""
    import warnings

    from armcal.data import DataWarning

    meas, _ = campaign
    cal = Calibrator(robot, method="lm", identification={"joint_errors": "none"}).fit(meas.subset(np.arange(120)).position_only())
    q = _joints(robot, 3, seed=31)
    P, R = cal.predict(q)
    with pytest.warns(DataWarning, match="the 3 targets carry orientations, but the model is position-only"):
        assert compensate_poses(cal, Targets(position=P, rotation=R)).ok.all()
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        assert compensate_poses(cal, Targets(position=P)).ok.all()


def test_target_file_layout_and_cli_frames(tmp_path, lm_cal, robot, capsys):
    from armcal.data.targets import read_target_file

    q = _joints(robot, 3, seed=25)
    P_b, R_b = lm_cal.predict_base(q)
    from armcal.geometry.rotations import matrix_to_quat

    quat = matrix_to_quat(torch.as_tensor(R_b)).numpy()
    df = pd.DataFrame({"X_mm": P_b[:, 0], "Y_mm": P_b[:, 1], "Z_mm": P_b[:, 2], "w": quat[:, 0], "i": quat[:, 1], "j": quat[:, 2], "k": quat[:, 3],
                       "configuration": _config(q, robot), "name": list("abc")})
    f = tmp_path / "t.csv"
    df.to_csv(f, sep=";", index=False)
    layout = tmp_path / "layout.toml"
    layout.write_text('name = "mine"\nseparator = ";"\n[joints]\ncolumns = ["j1", "j2", "j3", "j4", "j5", "j6"]\n[position]\ncolumns = ["X_mm", "Y_mm", "Z_mm"]\nunits = "mm"\n'
                      '[orientation]\nform = "quaternion"\ncolumns = ["w", "i", "j", "k"]\n')
    t = read_target_file(f, layout=layout)
    np.testing.assert_allclose(t.position, P_b)
    np.testing.assert_allclose(t.rotation, R_b, atol=1e-12)
    assert t.q is None and t.configuration.tolist() == _config(q, robot).tolist() and list(t.extra.columns) == ["name"]
    d = tmp_path / "model"
    lm_cal.save(d)
    out = tmp_path / "q.csv"
    assert armcal(["compensate", str(d), str(f), "--layout", str(layout), "--out", str(out)]) == 0  # base frame by default
    res = pd.read_csv(out)
    assert (res["status"] == "ok").all() and res["configuration"].tolist() == _config(q, robot).tolist()
    np.testing.assert_allclose(_wrapped(np.radians(res[[f"q{i}" for i in range(1, 7)]].to_numpy()) - q), 0.0, atol=1e-6)
    capsys.readouterr()
    # the native reader names --layout in its missing-column message, and --layout exists
    bad = tmp_path / "bad.csv"
    df.to_csv(bad, index=False)
    assert armcal(["compensate", str(d), str(bad), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "--layout" in err and len(err.strip().splitlines()) == 1


def test_pos_r95_column_only_where_the_model_gives_one(lm_cal, robot, monkeypatch):
    q = _joints(robot, 2, seed=26)
    P, R = lm_cal.predict(q)
    plain = compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q)).to_frame()
    assert "pos_r95_mm" not in plain.columns and "solver_residual_mm" in plain.columns
    asked = []
    monkeypatch.setattr(lm_cal, "pose_uncertainty", lambda qq, target=None, orientation=True: asked.append(orientation) or {"pos_r95_mm": np.full(len(qq), 0.25)}, raising=False)
    df = compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q)).to_frame()
    assert df["pos_r95_mm"].tolist() == [0.25, 0.25]
    assert list(df.columns).index("pos_r95_mm") == list(df.columns).index("solver_residual_deg") + 1
    assert asked == [False]  # the position radius only: the orientation's GP variances are not computed
    quick = compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q), uncertainty=False).to_frame()
    assert "pos_r95_mm" not in quick.columns and asked == [False]  # a real-time caller can leave the column out
    np.testing.assert_allclose(quick[[f"q{i}" for i in range(1, 7)]].to_numpy(), df[[f"q{i}" for i in range(1, 7)]].to_numpy())
    with pytest.raises(ArmcalError, match="max_r95_mm"):
        compensate_poses(lm_cal, Targets(position=P, rotation=R, q=q), uncertainty=False, max_r95_mm=1.0)


def test_central_difference_jacobian_matches_autograd(hybrid_cal, robot):
    """The model's Jacobian by central differences of its prediction (what compensation uses)
    agrees with autograd through the skeleton and the networks, and with the analytic skeleton
    Jacobian for a plain DH chain."""
    from armcal.geometry.ik import central_difference_jacobian

    q = _joints(robot, 4, seed=30)
    _, J_ad = model_jacobian(lambda x: hybrid_cal.forward_base(x), torch.as_tensor(q))
    J_cd = central_difference_jacobian(lambda x: hybrid_cal.predict_base(x), q)
    assert J_cd.shape == (4, 6, 6)
    np.testing.assert_allclose(J_cd, J_ad.numpy(), atol=1e-6 * np.abs(J_ad.numpy()).max())
    dh = robot.dh_table()

    def chain(x):
        T = forward_kinematics(torch.as_tensor(x), dh, robot.convention).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    _, J_geo = skeleton_jacobian(torch.as_tensor(q), dh, robot.convention)
    np.testing.assert_allclose(central_difference_jacobian(chain, q), J_geo.numpy(), atol=1e-5, rtol=0)


def test_position_only_targets_next_to_a_joint_limit(lm_cal, robot):
    """Position-only targets whose joints lie within 1° of the limit of joint 2 or 3: the damped
    least-squares search knows no limits and its solutions can land just past one (armcal refused
    two of these sixty as joint_limits); clamped and solved again with that joint held, each is
    served inside the limits."""
    lim = robot.limits()
    qs = []
    for j in (1, 2):
        rng = np.random.default_rng(2)
        q = 0.8 * lim[:, 0] + 0.8 * (lim[:, 1] - lim[:, 0]) * rng.random((30, 6))
        upper = rng.random(30) >= 0.5
        q[:, j] = np.where(upper, lim[j, 1], lim[j, 0]) - np.where(upper, 1.0, -1.0) * np.radians(rng.random(30))
        qs.append(q)
    q = np.concatenate(qs)
    P, _ = lm_cal.predict(q)
    res = compensate_poses(lm_cal, Targets(position=P))
    assert res.ok.all(), [r for r in res.reason if r]
    assert ((res.q >= lim[:, 0] - 1e-9) & (res.q <= lim[:, 1] + 1e-9)).all()
    P2, _ = lm_cal.predict(res.q)
    assert np.linalg.norm(P2 - P, axis=1).max() <= 1.01e-4
    assert set(res.orientation_source) == {"nominal_ik"}


@pytest.fixture(scope="module")
def kr6_cal():
    """An lm model of a KUKA-like arm (no configuration family), fitted on 150 simulated poses."""
    from helpers import KR6_LIKE_TOML

    from armcal.model.robot import parse_robot

    arm = parse_robot(KR6_LIKE_TOML, "kr6_like.toml")
    meas, _ = simulate(arm, "realistic", 150, seed=4)
    return Calibrator(arm, method="lm", identification={"joint_errors": "none"}).fit(meas)


def test_arm_without_configuration_flags_is_served(kr6_cal):
    """An arm with no configuration family (here KUKA-like) is compensated from poses and from
    positions alone without start joints: the solution nearest home, no configuration text; a
    requested configuration is one clear error. (The seed table asked such an arm for flags it
    has none of, so every target without start joints failed.)"""
    cal = kr6_cal
    arm = cal.robot
    q = _joints(arm, 12, seed=9)
    P, R = cal.predict(q)
    for tg in (Targets(position=P, rotation=R), Targets(position=P)):
        res = compensate_poses(cal, tg)
        assert (res.status == "ok").all(), res.reason[res.status != "ok"]
        P2, R2 = cal.predict(res.q)
        assert np.linalg.norm(P2 - P, axis=1).max() < 1e-4
        if tg.rotation is not None:
            assert _angle_deg(R, R2).max() < 1e-5
        assert (res.configuration == "").all()
        lim = arm.limits()
        assert ((res.q >= lim[:, 0] - 1e-9) & (res.q <= lim[:, 1] + 1e-9)).all()
    with pytest.raises(ArmcalError, match="no configuration family"):
        compensate_poses(cal, Targets(position=P, rotation=R), configuration="righty")


def _wrist_centre_near_axis_1(robot, n, seed, offset_mm=1.0):
    """(n, 6) random joints (rad) with the wrist centre ``offset_mm`` in front of axis 1 (q3 solved
    for it): programs next to the shoulder singularity of an arm without a shoulder offset."""
    from scipy.optimize import brentq

    dh, rng, out = robot.dh_table(), np.random.default_rng(seed), []

    def ahead(q):
        _, links = forward_kinematics(torch.as_tensor(q[None]), dh, robot.convention, return_links=True)
        return float(links[0, 4, :3, 3] @ links[0, 0, :3, 0]) - offset_mm

    while len(out) < n:
        q = np.radians(rng.uniform([-150, -150, -100, -170, 20, -300], [150, 30, 140, 170, 100, 300]))
        grid = np.radians(np.linspace(-110, 150, 40))
        vals = [ahead(np.r_[q[:2], g, q[3:]]) for g in grid]
        for a, b, va, vb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]):
            if va * vb < 0:
                q[2] = brentq(lambda g: ahead(np.r_[q[:2], g, q[3:]]), a, b)
                out.append(q)
                break
    return np.array(out)


def test_stalled_solves_next_to_a_singularity_go_on(kr6_cal, monkeypatch):
    """Joint programs with the wrist centre 1 mm from axis 1: the damped steps crawl there, and
    the first solve's 20 iterations run out while it still gains. The solve goes on from where it
    stopped; a row it then solves is served if every rule passes, and refused for the rule that
    fails if one does (a joint moved more than 20°), not as a stall."""
    from armcal.compensate import stages

    cal = kr6_cal
    q = _wrist_centre_near_axis_1(cal.robot, 16, seed=0)
    res = compensate_program(cal, q)
    monkeypatch.setattr(stages, "continue_solves", lambda *a, **k: None)
    first = compensate_program(cal, q)
    assert res.ok.sum() >= first.ok.sum() + 3, (res.ok.sum(), first.ok.sum())  # 13 against 9 here
    assert (res.ok | ~first.ok).all()  # nothing served before is refused now
    P, R = cal.predict_base(res.q[res.ok])
    assert np.linalg.norm(P - res.desired_base[res.ok, :3, 3], axis=1).max() < 1e-4  # the nominal program's intent, met
    assert _angle_deg(R, res.desired_base[res.ok, :3, :3]).max() < 1e-4
    moved = np.degrees(np.abs(np.remainder(res.q[res.ok] - q[res.ok] + math.pi, 2 * math.pi) - math.pi))
    assert moved.max() <= 20.0
    for st, why in zip(res.status[~res.ok], res.reason[~res.ok]):
        assert st in ("branch_change", "unreachable") and (st != "branch_change" or "moved" in why)
