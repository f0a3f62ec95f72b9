"""armcal compare: the split every method shares, the baselines' frames, the command end to end."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pandas as pd
import pytest

from armcal.calibrator import Calibrator
from armcal.cli import main
from armcal.experiments.compare import (
    COMPARE_METHODS,
    baseline_predict,
    baseline_targets,
    compare,
)
from armcal.data.splits import calibration_split, concat_measurements, experiment_split
from armcal.data.tables import write_measurements
from armcal.errors import ArmcalError, DataError
from armcal.geometry.metrics import orientation_errors, position_errors
from armcal.simulate import simulate


@pytest.fixture(scope="module")
def campaign():
    meas, _ = simulate("staubli_tx2_90l", "realistic", 300, seed=3)
    return meas


def _rows(m):
    """Rows of a campaign as a set of rounded tuples (q and position)."""
    return {tuple(np.round(np.concatenate([q, p]), 9)) for q, p in zip(m.q, m.position)}


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


@pytest.mark.parametrize("seed,n", [(0, 300), (7, 123), (11, 40)])
def test_calibration_split_gives_the_calibrator_exactly_the_validation_rows(campaign, seed, n):
    data = campaign.subset(np.arange(n))
    train, val, _test = data.split((0.7, 0.15, 0.15), seed=seed)
    both, f = calibration_split(train, val, seed)
    assert both.n == train.n + val.n
    got_train, got_val = both.split((1.0 - f, f), seed=seed)  # what Calibrator.fit does
    assert _rows(got_val) == _rows(val) and got_val.n == val.n
    assert _rows(got_train) == _rows(train) and got_train.n == train.n


def _repeated(campaign, n=120, seed=5):
    """``n`` rows of ``campaign`` where some poses are measured two to four times (their joints
    a little encoder noise apart, their positions another tracker reading)."""
    rng = np.random.default_rng(seed)
    base = campaign.subset(np.arange(n // 2))
    rows = np.r_[np.arange(base.n), rng.integers(0, base.n, n - base.n)]
    out = base.subset(rows)
    out.q = out.q + rng.uniform(-3e-5, 3e-5, out.q.shape)
    out.position = out.position + rng.normal(0.0, 0.01, out.position.shape)
    return out


def _poses(m):
    return {tuple(np.round(q, 3)) for q in m.q}


@pytest.mark.parametrize("seed", [0, 3, 8])
def test_splits_keep_every_pose_on_one_side(campaign, seed):
    """A pose measured more than once has all its rows in one part of every split: the seeded
    split, the calibration arrangement that gives a calibrator its validation rows, the K-fold
    folds and ``armcal split``'s stratified split; without repeats the splits are the rows armcal
    always drew (a seeded permutation)."""
    from armcal.data.measurements import pose_folds, pose_groups
    from armcal.data.splits import stratified_split

    data = _repeated(campaign)
    groups = pose_groups(data.q)
    assert groups.max() + 1 == 60 and np.array_equal(groups[:60], np.arange(60))
    train, val, test = data.split((0.7, 0.15, 0.15), seed=seed)
    assert not (_poses(train) & _poses(val)) and not (_poses(train) & _poses(test)) and not (_poses(val) & _poses(test))
    assert train.n + val.n + test.n == data.n and abs(val.n - 18) <= 4
    both, f = calibration_split(train, val, seed)
    got_train, got_val = both.split((1.0 - f, f), seed=seed)
    assert _rows(got_val) == _rows(val) and _rows(got_train) == _rows(train)
    folds = pose_folds(data.q, 5, seed)
    assert all(len(set(folds[groups == g])) == 1 for g in range(60)) and set(folds) == set(range(5))
    tr, te = stratified_split(data, 0.2, seed)
    assert not (_poses(tr) & _poses(te)) and tr.n + te.n == data.n and abs(te.n - 24) <= 4
    plain = campaign.subset(np.arange(100))  # no repeats: the old draws, row for row
    perm = np.random.default_rng(seed).permutation(100)
    assert [p.q.tolist() for p in plain.split((0.7, 0.3), seed=seed)] == [plain.q[np.sort(perm[:70])].tolist(), plain.q[np.sort(perm[70:])].tolist()]
    np.testing.assert_array_equal(pose_folds(plain.q, 5, seed), np.random.default_rng(seed).permutation(100) % 5)
    with pytest.raises(DataError, match="share a pose"):
        calibration_split(data.subset(np.arange(0, 100)), data.subset(np.arange(60, 120)), seed)


def test_a_fitted_calibrator_validates_on_the_validation_part(campaign):
    train, val, _ = campaign.split((0.7, 0.15, 0.15), seed=2)
    both, f = calibration_split(train, val, seed=2)
    cal = Calibrator("staubli_tx2_90l", method="hybrid", prior="frames", params={"max_epochs": 1, "patience": 1}, seed=2, val_fraction=f).fit(both)
    assert cal.validation_["n"] == val.n
    # the skeleton's validation report, recomputed by hand on our validation rows
    P, _ = cal.geometric_.pose(val.q, val.session, val.target)
    e = position_errors(val.position, P)
    assert cal.validation_["skeleton"]["position_mm"]["mean"] == pytest.approx(e.mean(), rel=1e-9)
    assert cal.validation_["skeleton"]["position_mm"]["max"] == pytest.approx(e.max(), rel=1e-9)


def test_experiment_split_with_a_separate_test_file(campaign):
    data, test = campaign.subset(np.arange(200)), campaign.subset(np.arange(200, 300))
    tr, va, te = experiment_split(data, test, seed=0)
    assert (tr.n, va.n, te.n) == (165, 35, 100)  # round(200 · 70 / 85) = 165
    assert te is test
    with pytest.raises(ArmcalError, match="too few"):
        experiment_split(campaign.subset(np.arange(5)), None, seed=0)


def test_concat_refuses_mixed_orientation(campaign):
    a = campaign.subset(np.arange(3))
    with pytest.raises(ArmcalError, match="orientation"):
        concat_measurements(a, a.position_only())


class _Oracle:
    """A 'baseline' that predicts the stored pose errors exactly."""

    def __init__(self, y):
        self.y = y

    def predict(self, q):
        return self.y


def test_baseline_targets_and_predict_invert_each_other_in_the_tracker_frame(campaign):
    data = campaign.subset(np.arange(60))
    geo = Calibrator("staubli_tx2_90l", method="frames").fit(data).geometric_  # base frame 2-4 m away
    y = baseline_targets(geo, data)
    assert y.shape == (60, 6)
    # the skeleton alone misses the measured pose by about the size of y's position part
    P0, _ = geo.pose(data.q, data.session, data.target)
    np.testing.assert_allclose(np.linalg.norm(y[:, :3], axis=1), position_errors(data.position, P0), rtol=1e-9)
    P, R = baseline_predict(geo, _Oracle(y), data)
    np.testing.assert_allclose(P, data.position, atol=1e-8)
    assert orientation_errors(data.rotation, R).max() < 1e-6
    # position-only data: three columns, no rotation
    po = data.position_only()
    y3 = baseline_targets(geo, po)
    assert y3.shape == (60, 3)
    P3, R3 = baseline_predict(geo, _Oracle(y3), po)
    assert R3 is None
    np.testing.assert_allclose(P3, data.position, atol=1e-8)


def test_compare_rejects_unknown_methods(campaign):
    with pytest.raises(ArmcalError, match="unknown method"):
        compare(campaign, "staubli_tx2_90l", methods=["lm", "magic"])


def test_compare_command_end_to_end(campaign, tmp_path):
    path = tmp_path / "train.csv"
    write_measurements(campaign, path)
    out = tmp_path / "cmp"
    rc, text = _run(["compare", str(path), "--robot", "staubli_tx2_90l", "--out", str(out), "--seed", "1", "--fast"])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in doc["rows"]] == list(COMPARE_METHODS)
    assert (doc["n_train"], doc["n_val"], doc["n_test"]) == (210, 45, 45)
    for r in doc["rows"]:
        assert set(r["position_mm"]) == {"mean", "rmse", "max", "std", "p95"}
        assert set(r["orientation_deg"]) == {"mean", "rmse", "max", "std", "p95"}
        assert r["train_seconds"] >= 0
        assert r["method"] in text
    # the nominal row, recomputed without the calibrator: the robot file's FK on the test part
    from armcal.model.robot import load_robot

    test = campaign.split((0.7, 0.15, 0.15), seed=1)[2]
    T = load_robot("staubli_tx2_90l").fk(test.q).numpy()
    nominal = doc["rows"][0]
    assert nominal["position_mm"]["mean"] == pytest.approx(position_errors(test.position, T[:, :3, 3]).mean(), rel=1e-9)
    assert nominal["orientation_deg"]["max"] == pytest.approx(orientation_errors(test.rotation, T[:, :3, :3]).max(), rel=1e-9)
    # the frames row, recomputed: a frames fit on train + validation scored on the test part
    tr, va, te = campaign.split((0.7, 0.15, 0.15), seed=1)
    frames = Calibrator("staubli_tx2_90l", method="frames").fit(concat_measurements(tr, va)).score(te)
    row = next(r for r in doc["rows"] if r["method"] == "frames")
    assert row["position_mm"]["rmse"] == pytest.approx(frames["position_mm"]["rmse"], rel=1e-6)
    # calibration beats the uncalibrated model, and every compensated method is in the mm class
    by = {r["method"]: r for r in doc["rows"]}
    for m in ("lm", "svr", "bp", "elman", "hybrid", "coupled"):
        assert by[m]["position_mm"]["mean"] < by["frames"]["position_mm"]["mean"]
    csv = pd.read_csv(out / "results.csv")
    assert list(csv["method"]) == list(COMPARE_METHODS)
    assert csv.loc[csv["method"] == "lm", "position_rmse_mm"].item() == pytest.approx(by["lm"]["position_mm"]["rmse"])
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(
        [
            "violin_position.png",
            "violin_orientation.png",
            "position_before_after.png",
            "orientation_before_after.png",
            "lm_position_before_after.png",
            "training_curves_hybrid.png",
            "training_position_ablation.png",
        ]
    )
    assert all((out / p).stat().st_size > 1000 for p in pngs)
    assert "LM skeleton" in text
    total = next(line for line in text.splitlines() if line.startswith("total"))
    assert float(total.split()[1]) == pytest.approx(doc["seconds"], abs=0.01)  # the footer: the comparison's wall time
    assert doc["seconds"] >= sum(r["train_seconds"] for r in doc["rows"] if r["method"] not in ("svr", "bp", "elman", "gp"))


def test_compare_gp_exact_asks_for_the_exact_gp_search(campaign, tmp_path):
    """The gp baseline's default search is GP_METHOD (a subset, refined on every pose); --gp-exact
    asks for GP_EXACT (every pose, no refinement)."""
    from armcal.experiments.compare import baseline_settings
    from armcal.learning.gp import GP_EXACT, GP_METHOD

    assert baseline_settings()["gp"] == GP_METHOD | {"cv_folds": 0} and GP_METHOD["refine_iter"] > 0 and GP_EXACT["refine_iter"] == 0  # the table never reads the radii
    write_measurements(campaign.subset(np.arange(200)), tmp_path / "train.csv")
    out = tmp_path / "exact"
    rc, _ = _run(["compare", str(tmp_path / "train.csv"), "--robot", "staubli_tx2_90l", "--out", str(out), "--methods", "lm", "gp", "--fast", "--no-figures", "--gp-exact"])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    gp = next(r for r in doc["rows"] if r["method"] == "gp")
    assert gp["best_params"]["refine_iter"] == 0
    assert gp["best_params"]["hyper_poses"] == doc["n_train"] + doc["n_val"]  # fewer than MAX_EXACT: every pose
    assert gp["position_mm"]["mean"] < next(r for r in doc["rows"] if r["method"] == "lm")["position_mm"]["mean"]


def test_compare_position_only_with_a_test_file(campaign, tmp_path):
    po = campaign.position_only()
    write_measurements(po.subset(np.arange(220)), tmp_path / "train.csv")
    write_measurements(po.subset(np.arange(220, 300)), tmp_path / "test.csv")
    out = tmp_path / "po"
    rc, _ = _run(["compare", str(tmp_path / "train.csv"), "--test", str(tmp_path / "test.csv"), "--robot", "staubli_tx2_90l", "--out", str(out), "--methods", "frames", "lm", "bp", "--fast", "--no-figures"])
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert [r["method"] for r in doc["rows"]] == ["frames", "lm", "bp"]
    assert doc["n_test"] == 80 and doc["n_train"] + doc["n_val"] == 220
    assert all(r["orientation_deg"] is None for r in doc["rows"])
    csv = pd.read_csv(out / "results.csv")
    assert csv["orientation_mean_deg"].isna().all()
    assert not list(out.glob("*.png"))


def test_compare_command_reports_bad_input_in_one_line(tmp_path, capsys):
    rc = main(["compare", str(tmp_path / "missing.csv"), "--robot", "staubli_tx2_90l", "--out", str(tmp_path / "x")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("armcal: error:")
