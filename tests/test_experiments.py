"""armcal experiment paper-sim: the section 3.4 protocol, its reductions and its outputs."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from armcal.cli import main
from armcal.errors import ArmcalError
from armcal.experiments.paper_sim import PAPER_REDUCTION, paper_sim
from armcal.geometry.metrics import orientation_errors, position_errors
from armcal.model.robot import load_robot
from armcal.simulate import simulate


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("psim")
    return paper_sim(n=240, seed=2, out_dir=out, params={"max_epochs": 2, "patience": 2}), out


def test_split_is_six_one_one(result):
    res, _ = result
    assert res.split == {"train": 180, "val": 30, "test": 30}
    assert [r["run"] for r in res.rows] == ["nominal", "hybrid-nominal-prior", "lm", "hybrid-lm-prior"]


def test_nominal_row_is_the_robot_file_on_the_test_part(result):
    res, _ = result
    meas, _ = simulate("staubli_tx2_90l", "paper", 240, seed=2)
    test = meas.split((6 / 8, 1 / 8, 1 / 8), seed=2)[2]
    T = load_robot("staubli_tx2_90l").fk(test.q).numpy()
    ep = position_errors(test.position, T[:, :3, 3])
    er = orientation_errors(test.rotation, T[:, :3, :3])
    row = res.rows[0]
    assert row["position_mm"]["mean"] == pytest.approx(ep.mean(), rel=1e-9)
    assert row["orientation_deg"]["mean"] == pytest.approx(er.mean(), rel=1e-9)
    # +0.5 % lengths and +1 deg angles: errors of tens of mm and a few degrees before calibration
    assert 5.0 < row["position_mm"]["mean"] < 200.0 and 1.0 < row["orientation_deg"]["mean"] < 10.0


def test_reductions_are_computed_against_the_nominal_mean(result):
    res, _ = result
    base = res.rows[0]
    for r in res.rows:
        want = 100.0 * (1.0 - r["position_mm"]["mean"] / base["position_mm"]["mean"])
        assert r["reduction_percent"]["position"] == pytest.approx(want, rel=1e-12)
        want = 100.0 * (1.0 - r["orientation_deg"]["mean"] / base["orientation_deg"]["mean"])
        assert r["reduction_percent"]["orientation"] == pytest.approx(want, rel=1e-12)
    assert base["reduction_percent"] == {"position": 0.0, "orientation": 0.0}
    # a purely geometric, noise-free deviation: LM identifies it (almost) exactly
    lm = next(r for r in res.rows if r["run"] == "lm")
    assert lm["reduction_percent"]["position"] > 99.9 and lm["reduction_percent"]["orientation"] > 99.9


def test_outputs(result):
    _, out = result
    doc = json.loads((out / "results.json").read_text())
    assert doc["paper_reduction_percent"] == PAPER_REDUCTION == {"position": 94.48, "orientation": 97.98}
    assert len(doc["rows"]) == 4 and doc["n"] == 240
    for name in ("position_before_after.png", "orientation_before_after.png"):
        assert (out / name).stat().st_size > 1000


def test_command_prints_the_table_next_to_the_paper(tmp_path):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["experiment", "paper-sim", "--n", "160", "--max-epochs", "1", "--seed", "1", "--out", str(tmp_path / "e")])
    assert rc == 0
    text = buf.getvalue()
    assert "94.48" in text and "97.98" in text and "hybrid-nominal-prior" in text
    assert (tmp_path / "e" / "results.json").is_file()


def test_too_few_poses():
    with pytest.raises(ArmcalError, match="16 poses"):
        paper_sim(n=8)
