import json

import numpy as np
import pandas as pd
import pytest

from armcal.cli import main


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    rc = main(["simulate", "--robot", "staubli_tx2_90l", "--protocol", "paper", "--n", "300", "--seed", "2", "--out", str(d / "paper.csv")])
    assert rc == 0
    rc = main(["calibrate", str(d / "paper.csv"), "--robot", "staubli_tx2_90l", "--method", "lm", "--out", str(d / "lm")])
    assert rc == 0
    return d


def test_robots_list_and_show(capsys, workdir):
    rc, out, _ = run(capsys, "robots")
    assert rc == 0 and "staubli_tx2_90l" in out and "ur10" in out
    rc, out, _ = run(capsys, "robots", "show", "staubli_tx2_90l")
    assert rc == 0 and "550.0000" in out
    rc, out, _ = run(capsys, "robots", "show", workdir / "lm")
    assert rc == 0 and "502.5" in out  # the identified a2 = 500 × 1.005


def test_simulate_writes_data_and_truth(workdir):
    df = pd.read_csv(workdir / "paper.csv")
    assert list(df.columns[:13]) == ["q1", "q2", "q3", "q4", "q5", "q6", "x", "y", "z", "qw", "qx", "qy", "qz"]
    assert (workdir / "paper.truth.json").is_file()


def test_evaluate_json_on_the_paper_protocol(capsys, workdir):
    rc, out, _ = run(capsys, "evaluate", workdir / "lm", workdir / "paper.csv", "--json")
    rep = json.loads(out)
    assert rc == 0 and rep["n"] == 300
    assert set(rep["position_mm"]) == {"mean", "rmse", "max", "std", "p95", "coverage95"}  # coverage of the 95 % radius (#9)
    assert rep["position_mm"]["max"] < 1e-6 and rep["orientation_deg"]["max"] < 1e-6


def test_nominal_error_is_large_and_lm_removes_it(capsys, workdir):
    run(capsys, "calibrate", workdir / "paper.csv", "--robot", "staubli_tx2_90l", "--method", "nominal", "--out", workdir / "nom")
    _, out, _ = run(capsys, "evaluate", workdir / "nom", workdir / "paper.csv", "--json")
    nominal = json.loads(out)
    assert nominal["position_mm"]["mean"] > 5


def test_predict_writes_poses(capsys, workdir, tmp_path):
    rc, out, _ = run(capsys, "predict", workdir / "lm", workdir / "paper.csv", "--out", tmp_path / "pred.csv")
    df = pd.read_csv(tmp_path / "pred.csv")
    src = pd.read_csv(workdir / "paper.csv")
    assert rc == 0 and list(df.columns) == ["x", "y", "z", "qw", "qx", "qy", "qz", "pos_r95_mm", "rot_r95_deg"]  # + the 95 % radii (#9)
    assert np.allclose(df[["x", "y", "z"]].to_numpy(), src[["x", "y", "z"]].to_numpy(), atol=1e-6)
    q = df[["qw", "qx", "qy", "qz"]].to_numpy()
    qs = src[["qw", "qx", "qy", "qz"]].to_numpy()
    assert np.allclose(np.abs((q * qs).sum(1)), 1.0, atol=1e-9)


def test_play_joints_on_the_simulated_arm(capsys, workdir, tmp_path):
    src = pd.read_csv(workdir / "paper.csv")
    src[["q1", "q2", "q3", "q4", "q5", "q6"]].head(20).to_csv(tmp_path / "joints.csv", index=False)
    rc, _, _ = run(capsys, "simulate", "--truth", workdir / "paper.truth.json", "--joints", tmp_path / "joints.csv", "--out", tmp_path / "played.csv")
    played = pd.read_csv(tmp_path / "played.csv")
    assert rc == 0 and np.allclose(played[["x", "y", "z"]].to_numpy(), src[["x", "y", "z"]].head(20).to_numpy(), atol=1e-6)


def one_line_error(capsys, *argv):
    rc, out, err = run(capsys, *argv)
    assert rc == 2, (rc, out, err)
    lines = [ln for ln in err.splitlines() if ln.startswith("armcal: error")]
    assert len(lines) == 1 and "Traceback" not in err
    return lines[0]


def test_bad_inputs_give_one_line_and_exit_2(capsys, workdir, tmp_path):
    df = pd.read_csv(workdir / "paper.csv")
    df.drop(columns=["z"]).to_csv(tmp_path / "noz.csv", index=False)
    assert "z" in one_line_error(capsys, "calibrate", tmp_path / "noz.csv", "--robot", "ur10", "--method", "lm", "--out", tmp_path / "m1")
    bad = df.copy()
    bad.loc[5, "x"] = np.nan
    bad.to_csv(tmp_path / "nan.csv", index=False)
    assert "row" in one_line_error(capsys, "calibrate", tmp_path / "nan.csv", "--robot", "ur10", "--method", "lm", "--out", tmp_path / "m2")
    q = df.copy()
    q.loc[3, "qw"] = 2.0
    q.to_csv(tmp_path / "quat.csv", index=False)
    assert "quaternion" in one_line_error(capsys, "calibrate", tmp_path / "quat.csv", "--robot", "ur10", "--method", "lm", "--out", tmp_path / "m3")
    df.head(6).to_csv(tmp_path / "few.csv", index=False)
    assert "poses" in one_line_error(capsys, "calibrate", tmp_path / "few.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--out", tmp_path / "m4")
    assert "robot" in one_line_error(capsys, "calibrate", workdir / "paper.csv", "--robot", "no_such_arm", "--out", tmp_path / "m5")
    (tmp_path / "p.json").write_text("{broken")
    assert "params" in one_line_error(capsys, "calibrate", workdir / "paper.csv", "--robot", "staubli_tx2_90l", "--params", tmp_path / "p.json", "--out", tmp_path / "m6")
    assert "model" in one_line_error(capsys, "evaluate", tmp_path / "nothing", workdir / "paper.csv")
    # nothing half-written: none of the failed runs left an output behind
    assert not any((tmp_path / f"m{i}").exists() for i in range(1, 7))
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []


def test_radians_declared_as_degrees_warn(capsys, workdir, tmp_path):
    df = pd.read_csv(workdir / "paper.csv")
    df[["q1", "q2", "q3", "q4", "q5", "q6"]] = np.radians(df[["q1", "q2", "q3", "q4", "q5", "q6"]])
    df.to_csv(tmp_path / "rad.csv", index=False)
    rc, out, err = run(capsys, "calibrate", tmp_path / "rad.csv", "--robot", "staubli_tx2_90l", "--method", "frames", "--out", tmp_path / "m")
    assert "warning" in err and "rad" in err
    rc, out, err = run(capsys, "calibrate", tmp_path / "rad.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--joint-units", "rad", "--out", tmp_path / "m2")
    assert rc == 0 and "warning" not in err


def test_robots_show_toml_prints_a_robot_file(capsys, tmp_path):
    from armcal.model.robot import load_robot, parse_robot

    rc, out, _ = run(capsys, "robots", "show", "ur10", "--toml")
    assert rc == 0
    (tmp_path / "my_ur10.toml").write_text(out)
    mine, ref = load_robot(tmp_path / "my_ur10.toml"), load_robot("ur10")
    assert np.allclose(mine.dh_table().numpy(), ref.dh_table().numpy(), atol=1e-12)
    assert parse_robot(out).convention == ref.convention


def test_argument_errors_show_the_sub_commands_usage(capsys):
    for argv in (["predict", "m", "d", "--out", "o", "--bogus"], ["calibrate", "d", "--robot", "ur10", "--out", "o", "--method", "nope"], ["calibrate", "d", "--robot", "ur10", "--out", "o", "--orientation-weight", "-1"]):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        err = capsys.readouterr().err
        assert exc.value.code == 2 and err.startswith(f"usage: armcal {argv[0]} ") and f"armcal {argv[0]}: error:" in err
        assert "_" not in err.splitlines()[-1].split("error:")[1].replace("--orientation-weight", "")  # no Python names


def test_simulate_paper_protocol_names_the_options(capsys, tmp_path):
    line = one_line_error(capsys, "simulate", "--robot", "staubli_tx2_90l", "--protocol", "paper", "--n", "10", "--sessions", "2", "--out", tmp_path / "x.csv")
    assert "--sessions 2" in line and "n_sessions" not in line


def test_negative_number_lists_are_option_values():
    """``--tracker -4229,-271,282`` (a tracker in the robot's negative half) is the option's value,
    not an unknown option; a plain negative number and other arguments are left alone."""
    from armcal.cli.main import _glue_number_lists, build_parser

    argv = ["plan", "--robot", "ur10", "--n", "20", "--tracker", "-4229,-271,282", "--box", "-900,900,-900,900,-5,900", "--margin-deg", "-1", "--out", "p.csv"]
    args = build_parser().parse_args(_glue_number_lists(argv))
    assert args.tracker == (-4229.0, -271.0, 282.0) or list(args.tracker) == [-4229.0, -271.0, 282.0]
    assert list(args.box) == [-900.0, 900.0, -900.0, 900.0, -5.0, 900.0]
    assert args.margin_deg == -1.0 and args.out == "p.csv"
    assert _glue_number_lists(["--tracker=-1,2,3", "-1,2,3"]) == ["--tracker=-1,2,3", "-1,2,3"]  # already glued; no option before
