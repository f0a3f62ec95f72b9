"""The ISO 9283 cube test as a program for a real arm: one configuration, inside the limits and
the reach, its measured campaign paired back and evaluated."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from armcal.cli import main
from armcal.compensate import reach_bound
from armcal.data.tables import read_measurements, write_measurements
from armcal.geometry.kinematics import forward_kinematics_numpy
from armcal.iso9283 import CubeSettings, cube_program, cube_test, program_table, truth_frames
from armcal.model.configuration import configuration_flags
from armcal.model.robot import load_robot
from armcal.simulate import play, simulate, true_pose


@pytest.fixture(scope="module", params=["staubli_tx2_90l", "ur10"])
def program(request):
    robot = load_robot(request.param)
    return robot, cube_program(robot)


def test_five_poses_in_one_configuration_inside_limits_and_reach(program):
    robot, prog = program
    q, dh = prog.q, robot.dh_table().numpy()
    assert prog.names == ["P1", "P2", "P3", "P4", "P5"] and q.shape == (5, 6)
    # the nominal kinematics (numpy twin, not the closed form that chose them) reach the commanded poses
    T = forward_kinematics_numpy(q, dh, robot.convention) @ prog.tool
    assert np.abs(T[:, :3, 3] - prog.P).max() < 1e-6 and np.abs(T[:, :3, :3] - prog.R).max() < 1e-9
    flags = configuration_flags(q, robot)
    assert (flags == flags[0]).all() and (flags != 0).all()
    # joints continuous: every move of a cycle (P5 back to P1 included) keeps the flags and det J's sign
    t = np.linspace(0.0, 1.0, 41)[:, None, None]
    a, b = q, np.roll(q, -1, axis=0)
    path = (a + t * (b - a)).reshape(-1, 6)
    assert (configuration_flags(path, robot) == flags[0]).all()
    from armcal.compensate import configuration_sign

    assert len(set(configuration_sign(path, dh, robot.convention).tolist())) == 1
    lim = robot.limits()
    assert (path >= lim[:, 0] + math.radians(5.0) - 1e-9).all() and (path <= lim[:, 1] - math.radians(5.0) + 1e-9).all()
    corners = prog.centre_mm + 0.5 * prog.edge_mm * np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
    assert np.linalg.norm(corners, axis=1).max() <= reach_bound(dh)
    assert prog.edge_mm >= 0.3 * reach_bound(dh)  # a real cube, not a token one
    # P1 the centre, P2–P5 at 10 % of the plane diagonal (edge·√3) from its corners
    assert prog.P[0] == pytest.approx(prog.centre_mm)
    assert np.linalg.norm(prog.P[1:] - prog.P[0], axis=1) == pytest.approx(np.full(4, 0.4 * prog.edge_mm * math.sqrt(3)))
    df = program_table(prog)
    assert len(df) == 150 and list(df["pose"][:6]) == ["P1", "P2", "P3", "P4", "P5", "P1"] and df["cycle"].max() == 30
    assert np.allclose(df[["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy()[5:10], np.degrees(q))


def test_a_requested_configuration_is_held():
    robot = load_robot("staubli_tx2_90l")
    prog = cube_program(robot, settings={"configuration": "lefty", "cycles": 2})
    assert "lefty" in prog.configuration and (configuration_flags(prog.q, robot)[:, 0] == -1).all()


def test_the_simulated_protocol_plays_the_same_program():
    meas, truth = simulate("staubli_tx2_90l", "realistic", 30, seed=2)
    df = cube_test(truth, cycles=2, seed=0)
    prog = cube_program(truth.nominal_robot, tool=truth.tools[truth.targets[0]], settings={"cycles": 2})
    q = np.radians(df[["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy()[:5])
    assert np.allclose(q, prog.q)
    assert (configuration_flags(q, truth.nominal_robot) == prog.flags).all()


def test_round_trip_of_a_measured_program(tmp_path, capsys):
    """Measurements of the program on a virtual arm, in the ordinary data format, give AP equal to
    the arm's own mean error at each pose (computed here from the noise-free truth)."""
    meas, truth = simulate("staubli_tx2_90l", "realistic", 30, seed=4)
    robot = truth.nominal_robot
    tool = truth.tools[truth.targets[0]]
    prog = cube_program(robot, tool=tool, settings={"cycles": 10})
    table = program_table(prog)
    table.to_csv(tmp_path / "program.csv", index=False)
    q_run = np.radians(table[["q1", "q2", "q3", "q4", "q5", "q6"]].to_numpy())
    write_measurements(play(truth, q_run, seed=3), tmp_path / "measured.csv")
    from armcal.simulate import save_truth

    save_truth(truth, tmp_path / "arm.truth.json")
    assert main(["iso9283", str(tmp_path / "measured.csv"), "--program", str(tmp_path / "program.csv"), "--truth", str(tmp_path / "arm.truth.json"), "--json"]) == 0
    poses = json.loads(capsys.readouterr().out)["commands"]["nominal"]["poses"]
    P_true, R_true = true_pose(truth, prog.q)
    P_base, _ = truth_frames(truth).to_base(P_true, R_true, None)
    expected = P_base - prog.P  # noise-free: the arm's accuracy error at each commanded pose
    for i, name in enumerate(prog.names):
        got = np.array([poses[name][k] for k in ("AP_x", "AP_y", "AP_z")])
        assert np.abs(got - expected[i]).max() < 0.03  # tracker noise σ ≈ 0.02 mm per reading, over 10 cycles
        assert 0.005 < poses[name]["RP_l"] < 0.2 and poses[name]["n"] == 10
    assert 0.1 < np.linalg.norm(expected, axis=1).min()  # the uncalibrated arm misses by tenths of a mm at least: the test can fail


def test_cli_program_and_bad_input(tmp_path, capsys):
    out = tmp_path / "p.csv"
    assert main(["iso9283", "program", "--robot", "ur10", "--cycles", "3", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["cycles"] == 3 and set(doc["poses"]) == {"P1", "P2", "P3", "P4", "P5"} and doc["configuration"].count(",") == 2
    df = pd.read_csv(out)
    assert len(df) == 15 and list(df.columns[:3]) == ["command", "pose", "cycle"]
    bad = df.astype({"q3": object})
    bad.loc[6, "q3"] = "x"
    bad.to_csv(tmp_path / "bad.csv", index=False)
    meas_file = tmp_path / "m.csv"
    pd.DataFrame({**{c: df[c] for c in ("q1", "q2", "q3", "q4", "q5", "q6")}, "x": 0.0, "y": 0.0, "z": 0.0}).to_csv(meas_file, index=False)
    cases = [
        (["iso9283", str(meas_file), "--program", str(tmp_path / "bad.csv")], "row 7: q3 is 'x'"),
        (["iso9283", str(meas_file), "--program", str(tmp_path / "none.csv")], "file not found"),
        (["iso9283", "program", "--out", str(tmp_path / "q.csv")], "needs --robot R"),
        (["iso9283", "program", "--robot", "ur10", "--edge-mm", "300", "--out", str(tmp_path / "q.csv")], "edge and centre together"),
        (["iso9283", str(meas_file), "--robot", "ur10"], "go(es) with 'armcal iso9283 program'"),
        (["iso9283", "program", "--robot", "ur10", "--edge-mm", "2000", "--centre-mm", "600,0,0", "--out", str(tmp_path / "q.csv")], "not reached in one configuration"),
    ]
    df.drop(columns=["qw_cmd"]).to_csv(tmp_path / "short.csv", index=False)
    cases.append((["iso9283", str(meas_file), "--program", str(tmp_path / "short.csv")], "missing column(s) qw_cmd"))
    off = pd.read_csv(meas_file)
    off.loc[4, "q1"] += 1.0
    off.to_csv(tmp_path / "off.csv", index=False)
    cases.append((["iso9283", str(tmp_path / "off.csv"), "--program", str(out)], "row 5: its joints match no pose of the program"))
    for argv, words in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, (argv, err)
    assert not (tmp_path / "q.csv").exists()
    assert main(["iso9283", str(meas_file), "--program", str(out)]) == 0  # paired by joints, commanded and attained in one frame
    assert "P5" in capsys.readouterr().out


def test_settings_reject_unknown_keys():
    from armcal.errors import ArmcalError

    with pytest.raises(ArmcalError, match=r"unknown cube-test setting\(s\) edge; valid: centre_mm, clearance_mm"):
        CubeSettings.from_dict({"edge": 3})
    with pytest.raises(ArmcalError, match="cycles must be an integer of at least 2"):
        CubeSettings(cycles=1)
