"""What makes a model safe on a real cell: provenance, honest small campaigns, position-only
models, outliers, and the parameter report."""

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from armcal import Calibrator, load
from armcal.calibrator import MIN_VALIDATION_POSES, robust_outliers
from armcal.cli import main
from armcal.data.modelstore import data_overlap_note
from armcal.data.tables import write_measurements
from armcal.errors import DataError
from armcal.simulate import simulate

FAST = {"max_epochs": 4, "patience": 2, "batch_size": 128}


@pytest.fixture(scope="module")
def campaign():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meas, _ = simulate("staubli_tx2_90l", "realistic", 240, seed=3)
    return meas.split((0.7, 0.3), seed=0)


def run(capsys, *argv):
    rc = main([str(a) for a in argv])
    out = capsys.readouterr().out
    assert rc == 0, out
    return out


def test_provenance_is_recorded_and_old_models_still_load(tmp_path, campaign):
    train, test = campaign
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(train, source={"data_sha256": "ab" * 32, "command": "armcal calibrate x"})
    cal.save(tmp_path / "m", provenance={"note": "bench"})
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    prov = meta["provenance"]
    assert prov["n_poses"] == train.n and prov["data_sha256"] == "ab" * 32 and prov["command"] == "armcal calibrate x" and prov["note"] == "bench"
    assert prov["date_utc"].endswith("Z") and prov["armcal_version"] and len(prov["robot_sha256"]) == 64
    assert len(prov["training_poses"]) == train.n
    again = load(tmp_path / "m")
    assert again.training_overlap(train) == train.n and again.training_overlap(test) == 0
    assert again.training_overlap(train.subset(np.arange(10))) == 10
    assert data_overlap_note(again.provenance_, None, 30, 10) == "note: 10 of 30 poses are training poses (in-sample): the figures flatter the model"
    assert "are the training data" in data_overlap_note(again.provenance_, "ab" * 32, 5, 0)
    assert data_overlap_note(again.provenance_, "cd" * 32, 30, 0) is None
    del meta["provenance"]
    (tmp_path / "m" / "model.json").write_text(json.dumps(meta))
    old = load(tmp_path / "m")
    assert old.provenance_ is None and old.training_overlap(train) is None


def test_evaluate_says_in_sample_and_writes_residuals(tmp_path, capsys, campaign):
    train, test = campaign
    write_measurements(train, tmp_path / "train.csv")
    write_measurements(test, tmp_path / "test.csv")
    run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--out", tmp_path / "m")
    assert "in-sample" in run(capsys, "evaluate", tmp_path / "m", tmp_path / "train.csv")
    out = run(capsys, "evaluate", tmp_path / "m", tmp_path / "test.csv", "--residuals", tmp_path / "r.csv")
    assert "in-sample" not in out and "training poses" not in out
    r = pd.read_csv(tmp_path / "r.csv")
    assert list(r.columns) == ["row", "session", "target", "position_mm", "orientation_deg", "outlier", "rejected_in_fit"] and len(r) == test.n
    assert not r["rejected_in_fit"].any()  # no test pose is a training pose
    lost = pd.read_csv(tmp_path / "test.csv")
    lost.loc[[1, 4], "y"] = np.nan  # two readings the tracker lost: left out with --skip-missing, the rest keep their file rows
    lost.to_csv(tmp_path / "lost.csv", index=False)
    assert main(["evaluate", str(tmp_path / "m"), str(tmp_path / "lost.csv")]) != 0
    capsys.readouterr()
    run(capsys, "evaluate", tmp_path / "m", tmp_path / "lost.csv", "--skip-missing", "--residuals", tmp_path / "r2.csv")
    r2 = pd.read_csv(tmp_path / "r2.csv")
    assert r2["row"].tolist() == [i + 1 for i in range(test.n) if i not in (1, 4)]
    np.testing.assert_allclose(r2["position_mm"].to_numpy(), r["position_mm"].drop(index=[1, 4]).to_numpy())
    prov = json.loads((tmp_path / "m" / "model.json").read_text())["provenance"]
    assert prov["data_file"].endswith("train.csv") and prov["command"].startswith("armcal") and len(prov["data_sha256"]) == 64


def test_position_only_models_report_and_write_no_orientation(tmp_path, capsys, campaign):
    train, test = campaign
    write_measurements(train.position_only(), tmp_path / "train.csv")
    write_measurements(test, tmp_path / "test.csv")
    run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--out", tmp_path / "m")
    rep = json.loads(run(capsys, "evaluate", tmp_path / "m", tmp_path / "test.csv", "--json"))
    assert rep["orientation_deg"] is None and rep["position_mm"]["rmse"] < 1.0
    run(capsys, "predict", tmp_path / "m", tmp_path / "test.csv", "--out", tmp_path / "p.csv")
    assert list(pd.read_csv(tmp_path / "p.csv").columns) == ["x", "y", "z", "pos_r95_mm"]  # no orientation, no rot_r95_deg
    assert load(tmp_path / "m").position_only_


@pytest.mark.parametrize("method", ["lm", "hybrid"])
def test_too_few_poses_give_one_minimum_naming_the_method(campaign, method):
    train, _ = campaign
    messages = set()
    for n in (3, 4, 5):
        with pytest.raises(DataError, match=f"the '{method}' calibration") as exc:
            Calibrator("staubli_tx2_90l", method=method).fit(train.subset(np.arange(n)))
        messages.add(str(exc.value).split("measure at least ")[1].split(" ")[0])
    assert len(messages) == 1


def test_small_campaigns_fall_back_to_the_lm_skeleton(campaign):
    train, test = campaign
    small = train.subset(np.arange(60))  # 9 validation poses
    hybrid = Calibrator("staubli_tx2_90l", params=FAST).fit(small)
    chosen = hybrid.joint_error_choice_["chosen"]  # by K-fold cross-validation: too few validation poses
    lm = Calibrator("staubli_tx2_90l", method="lm", identification={"joint_errors": chosen}).fit(small)
    assert hybrid.kept_ == {"position": "skeleton", "orientation": "skeleton"}
    t = hybrid.validation_["tests"]["position"]
    assert t["n"] < MIN_VALIDATION_POSES and not t["kept"]
    assert hybrid.score(test)["position_mm"]["rmse"] == pytest.approx(lm.score(test)["position_mm"]["rmse"], rel=1e-9)


def test_branch_tests_carry_p_value_and_n(campaign):
    train, _ = campaign
    cal = Calibrator("staubli_tx2_90l", params=FAST, identification={"joint_errors": "none"}, val_fraction=0.2).fit(train)
    for branch in ("position", "orientation"):
        t = cal.validation_["tests"][branch]
        assert t["n"] == cal.validation_["n"] >= MIN_VALIDATION_POSES and 0.0 <= t["p_value"] <= 1.0
        assert (cal.kept_[branch] == "network") == t["kept"]


def test_gross_outliers_are_dropped_from_the_network_stage(campaign):
    train, _ = campaign
    bad = train.subset(np.arange(train.n))
    bad.position = bad.position.copy()
    rows = [5, 50, 100]
    bad.position[rows] += np.array([3.0, -2.0, 1.0])
    cal = Calibrator("staubli_tx2_90l", params=FAST, identification={"joint_errors": "none"}, val_fraction=0.2).fit(bad)
    assert set(rows) <= set(cal.rejected_rows_)


def test_calibrate_report_and_residuals_name_the_files_own_rejected_rows(tmp_path, capsys, campaign):
    """Rows a campaign file numbers 1, 2, …: with two lost readings left out (--skip-missing)
    the fit data's indices are not the file's rows; every output names the file's."""
    from armcal.data.modelstore import rejected_rows_items

    train, _ = campaign
    write_measurements(train, tmp_path / "train.csv")
    df = pd.read_csv(tmp_path / "train.csv")
    df.loc[[0, 2], "x"] = np.nan  # file rows 1 and 3: lost readings
    bad_rows = [8, 41, 120]  # file rows (1-based) with gross errors
    df.loc[[r - 1 for r in bad_rows], "y"] += 4.0
    df.to_csv(tmp_path / "train.csv", index=False)
    out = run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--skip-missing", "--out", tmp_path / "m")
    assert "outliers rejected: 3 poses (data file rows 8, 41, 120)" in out
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["provenance"]["rejected_file_rows"] == bad_rows
    assert rejected_rows_items(meta) == [("rejected outlier rows (data file rows)", "3: 8, 41, 120")]
    run(capsys, "evaluate", tmp_path / "m", tmp_path / "train.csv", "--skip-missing", "--residuals", tmp_path / "r.csv")
    r = pd.read_csv(tmp_path / "r.csv")
    assert r.loc[r["rejected_in_fit"], "row"].tolist() == bad_rows and set(r.loc[r["outlier"], "row"]) >= set(bad_rows)
    assert 1 not in r["row"].tolist() and 3 not in r["row"].tolist()


def test_robust_outliers_flags_far_rows_only():
    e = np.r_[np.random.default_rng(0).normal(1.0, 0.1, 200), 5.0]
    flag = robust_outliers(e)
    assert flag[-1] and flag.sum() == 1


def test_calibrate_prints_parameters_with_stds_and_groups_joint_terms(tmp_path, capsys, campaign):
    train, _ = campaign
    write_measurements(train, tmp_path / "train.csv")
    out = run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--joint-errors", "all", "--out", tmp_path / "m")
    assert "base[default].tx" in out and "std" in out
    assert "joint-error terms (not identifiable from these data)" in out and not any(line.startswith("held fixed: δq") for line in out.splitlines())
    doc = json.loads(run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--json", "--out", tmp_path / "m2"))
    assert doc["parameters"] and all(p["std"] is None or p["std"] >= 0 for p in doc["parameters"])


def test_lm_chooses_its_joint_errors_by_kfold_on_request(tmp_path, capsys, campaign):
    """``--method lm --joint-errors auto``: no validation split, so the choice is made by 5-fold
    cross-validation on every pose, said in the report and stored; a method without an LM
    skeleton refuses ``auto`` in one line."""
    train, _ = campaign
    write_measurements(train.subset(np.arange(50)), tmp_path / "train.csv")
    out = run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--method", "lm", "--joint-errors", "auto", "--out", tmp_path / "m")
    assert "joint-error model: all (chosen by 'auto': 5-fold cross-validation on every pose)" in out
    cal = load(tmp_path / "m")
    assert cal.geometric_.joints is not None and cal.identification_.n_identified > 40
    rc = main(["calibrate", str(tmp_path / "train.csv"), "--robot", "staubli_tx2_90l", "--method", "frames", "--joint-errors", "auto", "--out", str(tmp_path / "f")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "use it with --method lm, gp or hybrid (not frames)" in err[0]
    assert not (tmp_path / "f").exists()


def test_calibrate_reports_a_campaign_too_small_for_networks(tmp_path, capsys, campaign):
    """The default ``calibrate`` on 40 poses (6 validation poses): no networks, the joint errors
    chosen by K-fold cross-validation, and a report that says so (it used to raise KeyError
    after writing the model)."""
    train, test = campaign
    write_measurements(train.subset(np.arange(40)), tmp_path / "train.csv")
    write_measurements(test, tmp_path / "test.csv")
    out = run(capsys, "calibrate", tmp_path / "train.csv", "--robot", "staubli_tx2_90l", "--test", tmp_path / "test.csv", "--out", tmp_path / "m")
    assert "joint-error model: all (chosen by 'auto': 5-fold cross-validation on every pose)" in out
    assert "networks not trained" in out and "held-out after (hybrid)" in out
    assert load(tmp_path / "m").kept_["position"] == "skeleton"
