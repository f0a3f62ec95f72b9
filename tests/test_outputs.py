"""Nothing the user has is ever lost: every writing command refuses, in one line with exit status
2 and before any work, to replace what armcal did not write; its own earlier output only with
--force, atomically. Also ``armcal split``, ``calibrate --test`` and the README quick start."""

import json
import re
import shlex
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from armcal.cli import main
from armcal.data.tables import read_measurements

README = Path(__file__).resolve().parents[1] / "README.md"


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def refused(capsys, *argv) -> str:
    rc, out, err = run(capsys, *argv)
    assert rc == 2, (rc, out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("armcal: error:") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A small simulated campaign (two sessions, two targets) and a frames model of it."""
    d = tmp_path_factory.mktemp("outputs")
    assert main(["simulate", "--robot", "staubli_tx2_90l", "--protocol", "realistic", "--n", "120", "--seed", "3", "--sessions", "2", "--targets", "2", "--out", str(d / "data.csv")]) == 0
    assert main(["calibrate", str(d / "data.csv"), "--robot", "staubli_tx2_90l", "--method", "frames", "--out", str(d / "model")]) == 0
    return d


def calibrate_to(data, out, *extra):
    return ("calibrate", data, "--robot", "staubli_tx2_90l", "--method", "frames", "--out", out, *extra)


def test_the_input_inside_the_target_directory_survives(capsys, campaign, tmp_path):
    (tmp_path / "data").mkdir()
    src = tmp_path / "data" / "campaign.csv"
    src.write_bytes((campaign / "data.csv").read_bytes())
    for force in ((), ("--force",)):
        msg = refused(capsys, *calibrate_to(src, tmp_path / "data", *force))
        assert "input" in msg
    assert src.read_bytes() == (campaign / "data.csv").read_bytes()
    assert sorted(p.name for p in (tmp_path / "data").iterdir()) == ["campaign.csv"]


def test_the_current_directory_and_its_parents_are_refused(capsys, campaign, tmp_path, monkeypatch):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    for out in (".", "..", str(tmp_path), "/"):
        msg = refused(capsys, *calibrate_to(campaign / "data.csv", out, "--force"))
        assert "current directory" in msg
    assert list(work.iterdir()) == []


def test_a_foreign_directory_is_refused(capsys, campaign, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    for force in ((), ("--force",)):
        msg = refused(capsys, *calibrate_to(campaign / "data.csv", mine, *force))
        assert "did not write" in msg and "notes.txt" in msg
    assert (mine / "notes.txt").read_text() == "keep me" and len(list(mine.iterdir())) == 1


def test_a_foreign_file_is_refused(capsys, campaign, tmp_path):
    notes = tmp_path / "notes.csv"
    notes.write_text("x,y,z\n1,2,3\n")
    for force in ((), ("--force",)):
        refused(capsys, "predict", campaign / "model", campaign / "data.csv", "--out", notes, *force)
        refused(capsys, *calibrate_to(campaign / "data.csv", notes, *force))  # a file where a directory goes
    assert notes.read_text() == "x,y,z\n1,2,3\n"


def test_an_input_file_is_never_the_output(capsys, campaign, tmp_path):
    data = tmp_path / "data.csv"
    assert main(["simulate", "--robot", "staubli_tx2_90l", "--n", "30", "--out", str(data)]) == 0
    before = data.read_bytes()
    assert "input" in refused(capsys, "predict", campaign / "model", data, "--out", data, "--force")
    assert data.read_bytes() == before


def test_own_model_directory_needs_force_then_is_replaced(capsys, campaign, tmp_path):
    out = tmp_path / "m"
    assert run(capsys, *calibrate_to(campaign / "data.csv", out))[0] == 0
    assert "--force" in refused(capsys, *calibrate_to(campaign / "data.csv", out))
    assert json.loads((out / "model.json").read_text())["method"] == "frames"
    rc, _, _ = run(capsys, "calibrate", campaign / "data.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--out", out, "--force")
    assert rc == 0 and json.loads((out / "model.json").read_text())["method"] == "lm"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".m.")]  # no temporary left


def test_the_old_output_survives_a_failed_replacement(capsys, campaign, tmp_path):
    out = tmp_path / "m"
    assert run(capsys, *calibrate_to(campaign / "data.csv", out))[0] == 0
    old = (out / "model.json").read_bytes()
    df = pd.read_csv(campaign / "data.csv")
    df.loc[4, "x"] = np.nan
    df.to_csv(tmp_path / "bad.csv", index=False)
    assert "row" in refused(capsys, *calibrate_to(tmp_path / "bad.csv", out, "--force"))
    assert (out / "model.json").read_bytes() == old


def test_a_model_directory_from_the_python_api_is_replaced_with_force(capsys, campaign, tmp_path):
    from armcal.calibrator import load

    load(campaign / "model").save(tmp_path / "old")  # no record beside it: known by its model.json
    assert "--force" in refused(capsys, *calibrate_to(campaign / "data.csv", tmp_path / "old"))
    assert run(capsys, *calibrate_to(campaign / "data.csv", tmp_path / "old", "--force"))[0] == 0
    (tmp_path / "old" / "mine.txt").write_text("keep me")  # a file of the user's inside: refused even with --force
    assert "mine.txt" in refused(capsys, *calibrate_to(campaign / "data.csv", tmp_path / "old", "--force"))
    assert (tmp_path / "old" / "mine.txt").read_text() == "keep me"


def test_a_directory_of_another_armcal_kind_is_refused(capsys, campaign, tmp_path):
    exp = tmp_path / "exported"
    assert run(capsys, "export", campaign / "model", "--out", exp, "--format", "toml")[0] == 0
    assert sorted(p.name for p in exp.iterdir()) == ["robot.toml"]
    msg = refused(capsys, *calibrate_to(campaign / "data.csv", exp, "--force"))
    assert "export directory" in msg and "model directory" in msg
    assert "--force" in refused(capsys, "export", campaign / "model", "--out", exp, "--format", "toml")
    assert run(capsys, "export", campaign / "model", "--out", exp, "--format", "toml", "--force")[0] == 0


def test_own_file_needs_force_and_a_changed_one_is_the_users(capsys, campaign, tmp_path):
    out = tmp_path / "poses.csv"
    args = ("predict", campaign / "model", campaign / "data.csv", "--out", out)
    assert run(capsys, *args)[0] == 0
    assert "--force" in refused(capsys, *args)
    assert run(capsys, *args, "--force")[0] == 0
    assert "measurement file" in refused(capsys, "simulate", "--robot", "ur10", "--n", "20", "--out", out, "--force")  # another kind
    out.write_text(out.read_text() + "\n")  # edited by the user since: no longer armcal's
    assert "did not write" in refused(capsys, *args, "--force")


@pytest.mark.parametrize(
    "argv",
    [
        ("simulate", "--robot", "ur10", "--n", "20"),
        ("calibrate", "{data}", "--robot", "ur10"),
        ("predict", "{model}", "{data}"),
        ("compensate", "{model}", "{data}"),
        ("export", "{model}"),
        ("compare", "{data}", "--robot", "ur10"),
        ("tune", "{data}", "--robot", "ur10", "--trials", "1", "--study", "s"),
        ("report", "{model}", "{data}"),
        ("experiment", "paper-sim"),
        ("split", "{data}", "--test", "0.2", "--out-train", "{tmp}/a.csv"),
    ],
)
def test_every_writing_command_refuses_a_foreign_output_before_any_work(capsys, campaign, tmp_path, argv):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    notes = mine / "notes.txt"
    argv = [a.format(data=campaign / "data.csv", model=campaign / "model", tmp=tmp_path) for a in argv]
    for target in (mine, notes):
        opt = "--out-test" if argv[0] == "split" else "--out"
        msg = refused(capsys, *argv, opt, target, *(() if argv[0] == "tune" else ("--force",)))
        assert str(target) in msg
    assert notes.read_text() == "keep me" and [p.name for p in mine.iterdir()] == ["notes.txt"]


def test_split_is_stratified_seeded_and_keeps_extra_columns(capsys, campaign, tmp_path):
    df = pd.read_csv(campaign / "data.csv")
    df["operator"] = [f"op{i % 3}" for i in range(len(df))]
    df.to_csv(tmp_path / "d.csv", index=False)
    args = ("split", tmp_path / "d.csv", "--test", "0.25", "--seed", "5", "--out-train", tmp_path / "tr.csv", "--out-test", tmp_path / "te.csv")
    rc, out, _ = run(capsys, *args)
    assert rc == 0 and "120 poses" in out
    tr, te = pd.read_csv(tmp_path / "tr.csv"), pd.read_csv(tmp_path / "te.csv")
    assert len(tr) + len(te) == len(df) and "operator" in te.columns
    sizes = df.groupby(["session", "target"]).size()
    assert (te.groupby(["session", "target"]).size() == (sizes * 0.25).round().astype(int)).all()
    assert sorted(map(tuple, pd.concat([tr, te])[["q1", "q2", "x"]].round(9).to_numpy())) == sorted(map(tuple, df[["q1", "q2", "x"]].round(9).to_numpy()))
    first = te.to_numpy()
    assert run(capsys, *args, "--force")[0] == 0
    assert (pd.read_csv(tmp_path / "te.csv").to_numpy() == first).all()  # the same seed, the same split
    assert read_measurements(tmp_path / "te.csv").n == len(te)


def test_calibrate_test_stores_the_held_out_table(capsys, campaign, tmp_path):
    run(capsys, "split", campaign / "data.csv", "--test", "0.2", "--out-train", tmp_path / "tr.csv", "--out-test", tmp_path / "te.csv")
    argv = ("calibrate", tmp_path / "tr.csv", "--test", tmp_path / "te.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--out", tmp_path / "m")
    rc, out, _ = run(capsys, *argv)
    assert rc == 0 and "fit data (in-sample)" in out and "held-out before (frames only)" in out and "held-out after (lm)" in out
    held = json.loads((tmp_path / "m" / "model.json").read_text())["heldout"]
    assert held["after"]["n"] == 24 and held["before_method"] == "frames"
    assert held["after"]["position_mm"]["mean"] < 0.5 * held["before"]["position_mm"]["mean"]
    rc, out, _ = run(capsys, *argv, "--json", "--force")
    assert rc == 0 and json.loads(out)["heldout"]["after"] == held["after"]


def _quick_start() -> list[list[str]]:
    text = README.read_text(encoding="utf-8")
    section = text[text.index("## Quick start") :]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    cmds = []
    for line in block.splitlines():
        words = shlex.split(line, comments=True)
        if words:
            assert words[0] == ".venv/bin/armcal", line
            cmds.append(words[1:])
    return cmds


def test_the_readme_quick_start_runs_as_written(capsys, tmp_path, monkeypatch):
    """Every command of the README's quick start, in order, in an empty directory."""
    monkeypatch.chdir(tmp_path)
    cmds = _quick_start()
    assert [c[0] for c in cmds] == ["robots", "simulate", "split", "calibrate", "evaluate", "predict", "compensate"]
    for argv in cmds:
        rc, out, err = run(capsys, *argv)
        assert rc == 0, (argv, err)
        if argv[0] == "evaluate":
            assert json.loads(out)["position_mm"]["mean"] < 0.1  # held-out, mm
    assert "refused: none" in out
    assert {"campaign.csv", "train.csv", "test.csv", "model", "poses.csv", "joints.csv"} <= {p.name for p in tmp_path.iterdir()}
