"""The per-pose 95 % uncertainty of every model: the ``gp`` method, the uncertainty GP of the other
methods, their storage, and the r95 columns of predict / evaluate / compensate (small data)."""

import json
import warnings

import numpy as np
import pandas as pd
import pytest

from armcal import Calibrator, load
from armcal.calibrator import NoUncertaintyError
from armcal.cli import main as armcal
from armcal.compensate import compensate_poses
from armcal.data import Targets, write_measurements
from armcal.simulate import simulate

ROBOT = "staubli_tx2_90l"
FAST_GP = {"cv_folds": 3, "max_iter": 30, "max_exact": 150}  # seconds, not tens of seconds


@pytest.fixture(scope="module")
def campaign():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meas, _ = simulate(ROBOT, "realistic", 420, seed=3)
    return meas.split((0.6, 0.4), seed=1)


@pytest.fixture(scope="module")
def lm_unc(campaign):
    train, _ = campaign
    return Calibrator(ROBOT, method="lm", identification={"joint_errors": "none"}, uncertainty=True, gp=FAST_GP).fit(train)


@pytest.fixture(scope="module")
def files(tmp_path_factory, campaign):
    train, test = campaign
    d = tmp_path_factory.mktemp("unc")
    write_measurements(train, d / "train.csv")
    write_measurements(test, d / "test.csv")
    assert armcal(["calibrate", str(d / "train.csv"), "--robot", ROBOT, "--method", "lm", "--joint-errors", "none", "--out", str(d / "m"), "--json"]) == 0
    return d


def _old_model_dir(src, dst):
    """A copy of model directory ``src`` as armcal wrote it before the uncertainty model."""
    import shutil

    shutil.copytree(src, dst)
    meta = json.loads((dst / "model.json").read_text())
    meta.pop("uncertainty")
    meta["files"].pop("uncertainty.npz")
    (dst / "uncertainty.npz").unlink()
    (dst / "model.json").write_text(json.dumps(meta))
    return dst


def test_gp_method_round_trip_and_beats_its_skeleton(tmp_path, campaign, lm_unc):
    train, test = campaign
    cal = Calibrator(ROBOT, method="gp", identification={"joint_errors": "none"}, gp=FAST_GP).fit(train)
    assert cal.kept_ == {"position": "gp", "orientation": "gp"} and cal.has_uncertainty
    gp_rmse = cal.score(test)["position_mm"]["rmse"]
    assert gp_rmse < 0.8 * lm_unc.score(test)["position_mm"]["rmse"]  # the GP's mean is applied
    cal.save(tmp_path / "gp")
    again = load(tmp_path / "gp")
    assert again.method == "gp"
    for a, b in zip(cal.predict(test.q, test.session, test.target), again.predict(test.q, test.session, test.target)):
        np.testing.assert_allclose(a, b, atol=1e-9)
    u, v = cal.pose_uncertainty(test.q), again.pose_uncertainty(test.q)
    np.testing.assert_allclose(u["pos_r95_mm"], v["pos_r95_mm"], rtol=1e-9)
    np.testing.assert_allclose(u["rot_r95_deg"], v["rot_r95_deg"], rtol=1e-9)
    assert u["pos_r95_mm"].shape == (test.n,) and np.all(u["pos_r95_mm"] > 0)


def test_forward_base_of_gp_matches_predict(campaign):
    import torch

    train, test = campaign
    cal = Calibrator(ROBOT, method="gp", identification={"joint_errors": "none"}, gp=FAST_GP).fit(train)
    T = cal.forward_base(torch.as_tensor(test.q[:5]))
    P, R = cal.predict_base(test.q[:5])
    np.testing.assert_allclose(T[:, :3, 3].detach().numpy(), P, atol=1e-9)
    np.testing.assert_allclose(T[:, :3, :3].detach().numpy(), R, atol=1e-12)


def test_network_methods_fit_the_uncertainty_on_the_validation_split(campaign):
    train, test = campaign
    params = {"max_epochs": 3, "hidden_pos": [16], "hidden_rot": [16], "batch_size": 64}
    cal = Calibrator(ROBOT, method="hybrid", params=params, identification={"joint_errors": "none"}, keep_better=False, uncertainty=True, gp=FAST_GP).fit(train)
    assert cal.uncertainty_info_["fitted_on"].startswith("validation") and cal.uncertainty_info_["n_poses"] == cal.validation_["n"]
    assert np.all(cal.pose_uncertainty(test.q)["pos_r95_mm"] > 0)


def test_library_default_has_no_uncertainty(campaign):
    train, test = campaign
    cal = Calibrator(ROBOT, method="frames").fit(train)
    assert not cal.has_uncertainty and "coverage95" not in cal.score(test)
    with pytest.raises(NoUncertaintyError, match="no uncertainty model"):
        cal.pose_uncertainty(test.q)


def _fit_on_half(campaign, method):
    """A model fitted on the training poses with q1 < 0, the held-out poses and their errors."""
    train, test = campaign
    cal = Calibrator(ROBOT, method=method, identification={"joint_errors": "none"}, uncertainty=True, gp=FAST_GP).fit(train.subset(train.q[:, 0] < 0))
    r = cal.pose_uncertainty(test.q, target=test.target)["pos_r95_mm"]
    e = np.linalg.norm(cal.predict(test.q, test.session, test.target)[0] - test.position, axis=-1)
    return r, e, test.q[:, 0] > 0


def test_uncertainty_doubles_outside_the_joint_region_of_a_corrected_model(campaign):
    r, e, out = _fit_on_half(campaign, "gp")
    assert np.median(r[out]) >= 2.0 * np.median(r[~out])
    assert np.mean(e[out] <= r[out]) >= 0.9  # its errors there did grow (~1.8x in median)


def test_uncertainty_of_a_geometric_model_outside_the_region_stays_honest(campaign):
    r, e, out = _fit_on_half(campaign, "lm")  # an LM model extrapolates: its errors grow ~1.2x only
    assert np.median(r[out]) >= np.median(r[~out]) and np.mean(e[out] <= r[out]) >= 0.9


def test_predict_has_r95_columns_and_evaluate_reports_coverage(files, capsys):
    d = files
    capsys.readouterr()
    assert armcal(["predict", str(d / "m"), str(d / "test.csv"), "--out", str(d / "plain.csv"), "--no-r95"]) == 0
    assert list(pd.read_csv(d / "plain.csv").columns) == ["x", "y", "z", "qw", "qx", "qy", "qz"]  # the columns asked for only
    assert armcal(["predict", str(d / "m"), str(d / "test.csv"), "--out", str(d / "pred.csv")]) == 0
    df = pd.read_csv(d / "pred.csv")
    assert list(df.columns)[-2:] == ["pos_r95_mm", "rot_r95_deg"] and (df["pos_r95_mm"] > 0).all() and (df["rot_r95_deg"] > 0).all()
    assert "pos_r95_mm" in capsys.readouterr().out
    assert armcal(["evaluate", str(d / "m"), str(d / "test.csv"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in ("position_mm", "orientation_deg"):
        assert 0.8 <= rep[key]["coverage95"] <= 1.0 and set(rep[key]) == {"mean", "rmse", "max", "std", "p95", "coverage95"}
    assert armcal(["evaluate", str(d / "m"), str(d / "test.csv")]) == 0
    assert "within their 95 % radius: position" in capsys.readouterr().out


def test_position_only_model_has_no_rot_r95(tmp_path, campaign):
    train, test = campaign
    cal = Calibrator(ROBOT, method="lm", identification={"joint_errors": "none"}, uncertainty=True, gp=FAST_GP).fit(train.position_only())
    assert cal.pose_uncertainty(test.q)["rot_r95_deg"] is None
    cal.save(tmp_path / "p")
    write_measurements(test, tmp_path / "test.csv")
    assert armcal(["predict", str(tmp_path / "p"), str(tmp_path / "test.csv"), "--out", str(tmp_path / "pred.csv")]) == 0
    cols = list(pd.read_csv(tmp_path / "pred.csv").columns)
    assert "pos_r95_mm" in cols and "rot_r95_deg" not in cols


def test_compensate_writes_r95_and_refuses_uncertain_targets(tmp_path, files, lm_unc, campaign, capsys):
    _, test = campaign
    q = test.q[:6]
    P, R = lm_unc.predict_base(q)
    res = compensate_poses(lm_unc, Targets(position=P, rotation=R, q=q), frame="base")
    assert res.ok.all() and np.all(res.pos_r95_mm > 0)
    limit = float(np.median(res.pos_r95_mm))
    capped = compensate_poses(lm_unc, Targets(position=P, rotation=R, q=q), frame="base", max_r95_mm=limit)
    above = res.pos_r95_mm > limit
    assert above.any() and list(capped.status[above]) == ["uncertain"] * int(above.sum()) and capped.ok[~above].all()
    assert all("95 % position uncertainty" in t for t in capped.reason[above])
    # the command line, on the model directory armcal calibrate wrote
    cal = load(files / "m")
    P, R = cal.predict_base(q)
    pd.DataFrame({"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}).to_csv(tmp_path / "t.csv", index=False)
    capsys.readouterr()
    assert armcal(["compensate", str(files / "m"), str(tmp_path / "t.csv"), "--out", str(tmp_path / "q.csv")]) == 0
    r95 = pd.read_csv(tmp_path / "q.csv")["pos_r95_mm"].to_numpy()
    assert np.all(r95 > 0)
    cut = float(np.median(r95))
    assert armcal(["compensate", str(files / "m"), str(tmp_path / "t.csv"), "--out", str(tmp_path / "q2.csv"), "--max-r95-mm", str(cut)]) == 0
    df = pd.read_csv(tmp_path / "q2.csv")
    assert set(df.loc[r95 > cut, "status"]) == {"uncertain"} and set(df.loc[r95 <= cut, "status"]) == {"ok"}
    assert "uncertain" in capsys.readouterr().out
    # --no-r95: the same joints without the column (a real-time caller's choice); with --max-r95-mm it is refused
    assert armcal(["compensate", str(files / "m"), str(tmp_path / "t.csv"), "--out", str(tmp_path / "q3.csv"), "--no-r95"]) == 0
    quick, full = pd.read_csv(tmp_path / "q3.csv"), pd.read_csv(tmp_path / "q.csv")
    assert "pos_r95_mm" not in quick.columns and "no uncertainty model" not in capsys.readouterr().out
    np.testing.assert_allclose(quick[[f"q{i}" for i in range(1, 7)]].to_numpy(), full[[f"q{i}" for i in range(1, 7)]].to_numpy())
    assert armcal(["compensate", str(files / "m"), str(tmp_path / "t.csv"), "--out", str(tmp_path / "q4.csv"), "--no-r95", "--max-r95-mm", "1"]) == 2
    err = capsys.readouterr().err
    assert "max_r95_mm" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "q4.csv").exists()


def test_old_model_dir_without_uncertainty_still_loads_and_predicts(tmp_path, files, campaign, capsys):
    _, test = campaign
    old = _old_model_dir(files / "m", tmp_path / "old")
    cal = load(old)
    assert not cal.has_uncertainty
    P_new, _ = load(files / "m").predict(test.q, test.session, test.target)
    np.testing.assert_allclose(cal.predict(test.q, test.session, test.target)[0], P_new)
    with pytest.raises(NoUncertaintyError, match="written before armcal stored an uncertainty model"):
        cal.pose_uncertainty(test.q)
    capsys.readouterr()
    assert armcal(["predict", str(old), str(files / "test.csv"), "--out", str(tmp_path / "pred.csv")]) == 0
    assert "no uncertainty model" in capsys.readouterr().out
    assert "pos_r95_mm" not in pd.read_csv(tmp_path / "pred.csv").columns
    assert armcal(["evaluate", str(old), str(files / "test.csv"), "--json"]) == 0
    assert "coverage95" not in json.loads(capsys.readouterr().out)["position_mm"]
    q = test.q[:2]
    P, R = cal.predict_base(q)
    assert compensate_poses(cal, Targets(position=P, rotation=R, q=q), frame="base").pos_r95_mm is None
    pd.DataFrame({"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}).to_csv(tmp_path / "t.csv", index=False)
    assert armcal(["compensate", str(old), str(tmp_path / "t.csv"), "--out", str(tmp_path / "q.csv"), "--max-r95-mm", "1"]) == 2
    err = capsys.readouterr().err
    assert "no uncertainty model" in err and len(err.strip().splitlines()) == 1
