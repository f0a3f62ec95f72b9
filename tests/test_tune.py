"""armcal tune: eq. 18, the search space of Table 6, a study shared by two processes, resuming."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from armcal.cli import main
from armcal.data.tables import read_measurements, write_measurements
from armcal.errors import ArmcalError
from armcal.simulate import simulate
from armcal.learning.training import TrainConfig
from armcal.experiments.tune import SEARCH_SPACE, suggest_params, tune, tuning_objective

optuna = pytest.importorskip("optuna")


def _rz(deg):
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_objective_eq18_by_hand():
    P = np.zeros((2, 3))
    P_pred = np.array([[1.0, -2.0, 3.0], [0.5, 0.0, 0.0]])  # L1 errors 6 and 0.5 mm
    R = np.stack([np.eye(3), _rz(30.0)])
    R_pred = np.stack([_rz(90.0), _rz(30.0)])  # angles pi/2 and 0 rad
    want = ((6.0 + 0.1 * math.pi / 2) + (0.5 + 0.0)) / 2
    assert tuning_objective(P_pred, R_pred, P, R) == pytest.approx(want, rel=1e-12)
    assert tuning_objective(P_pred, None, P, None) == pytest.approx(3.25, rel=1e-12)


def test_objective_clamps_the_cosine():
    R = np.stack([np.eye(3) * (1 + 1e-15)])  # trace a hair above 3
    v = tuning_objective(np.zeros((1, 3)), R, np.zeros((1, 3)), np.stack([np.eye(3)]))
    assert v == 0.0
    R180 = np.diag([-1.0, -1.0, 1.0 - 1e-15])  # trace a hair below -1
    assert tuning_objective(np.zeros((1, 3)), R180[None], np.zeros((1, 3)), np.eye(3)[None]) == pytest.approx(0.1 * math.pi)


def test_search_space_is_table_6_in_trainconfig_keys():
    assert set(SEARCH_SPACE) <= set(TrainConfig.keys())
    assert SEARCH_SPACE["batch_size"] == ("int", 16, 64)
    assert SEARCH_SPACE["lr_pos"] == SEARCH_SPACE["lr_rot"] == ("log", 1e-5, 1e-3)
    assert SEARCH_SPACE["weight_decay_pos"] == SEARCH_SPACE["weight_decay_rot"] == ("log", 1e-6, 1e-3)
    assert SEARCH_SPACE["dropout_pos"] == SEARCH_SPACE["dropout_rot"] == ("float", 0.0, 0.5)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = []
    study.optimize(lambda t: seen.append(suggest_params(t)) or 0.0, n_trials=60)
    for p in seen:
        TrainConfig.from_dict(p)  # every point is a valid setting
        for k, (kind, lo, hi) in SEARCH_SPACE.items():
            assert lo <= p[k] <= hi
        assert isinstance(p["batch_size"], int)
    lr = np.log10([p["lr_pos"] for p in seen])
    assert lr.min() < -4.3 and lr.max() > -3.7  # log-uniform: both decades are visited


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    meas, _ = simulate("staubli_tx2_90l", "realistic", 100, seed=5)
    path = tmp_path_factory.mktemp("tune") / "data.csv"
    write_measurements(meas, path)
    return path


def test_two_processes_share_one_study_then_it_resumes(data_file, tmp_path):
    db = tmp_path / "shared.db"
    url = f"sqlite:///{db}"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    procs = []
    for worker in (0, 1):
        cmd = [sys.executable, "-m", "armcal", "tune", str(data_file), "--robot", "staubli_tx2_90l", "--trials", "2", "--storage", url, "--study", "shared", "--out", str(tmp_path / f"out{worker}"), "--worker", str(worker), "--max-epochs", "2", "--seed", "4"]
        procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, text=True))
    outs = [p.communicate(timeout=300) for p in procs]
    for p, (so, se) in zip(procs, outs):
        assert p.returncode == 0, se
    study = optuna.load_study(study_name="shared", storage=url)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 4
    assert sorted(t.user_attrs["worker"] for t in done) == [0, 0, 1, 1]
    assert len({tuple(sorted(t.params.items())) for t in done}) == 4  # the two samplers drew different points
    bests = [json.loads((tmp_path / f"out{w}" / "best.json").read_text()) for w in (0, 1)]
    assert min(b["value"] for b in bests) == pytest.approx(min(t.value for t in done))
    for b in bests:
        cfg = TrainConfig.from_dict(b["params"])  # best.json's params are TrainConfig keys
        assert cfg.max_epochs == 2
        assert b["test"]["position_mm"]["rmse"] > 0 and b["test"]["objective"] > 0
        assert b["split"] == {"train": 70, "val": 15, "test": 15, "seed": 4}
    csv = pd.read_csv(tmp_path / "out1" / "trials.csv")
    assert {"number", "value", *SEARCH_SPACE}.issubset(csv.columns)
    assert (tmp_path / "out1" / "lr_objective.png").stat().st_size > 1000

    # resume in this process: one more trial on the same study
    data = read_measurements(data_file)
    res = tune(data, "staubli_tx2_90l", trials=1, storage=url, study_name="shared", out_dir=tmp_path / "out2", seed=4, worker=2, max_epochs=2)
    assert res.n_trials == 5
    assert len(pd.read_csv(tmp_path / "out2" / "trials.csv")) == 5
    # the study remembers its data and split seed
    with pytest.raises(ArmcalError, match="other seed"):
        tune(data, "staubli_tx2_90l", trials=1, storage=url, study_name="shared", out_dir=tmp_path / "out3", seed=5, max_epochs=2)

    # calibrate accepts best.json as --params and trains with exactly those settings
    model = tmp_path / "model"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["calibrate", str(data_file), "--robot", "staubli_tx2_90l", "--params", str(tmp_path / "out2" / "best.json"), "--out", str(model), "--json"])
    assert rc == 0
    cfg = json.loads((model / "model.json").read_text())["training"]["config"]
    best = json.loads((tmp_path / "out2" / "best.json").read_text())["params"]
    assert {k: cfg[k] for k in SEARCH_SPACE} == {k: best[k] for k in SEARCH_SPACE}


def test_default_storage_is_sqlite_in_out(data_file, tmp_path):
    data = read_measurements(data_file)
    res = tune(data, "staubli_tx2_90l", trials=1, study_name="local", out_dir=tmp_path, max_epochs=1)
    assert (tmp_path / "study.db").is_file()
    assert res.storage.startswith("sqlite:///") and res.storage.endswith("study.db")
    assert res.n_trials == 1 and res.best_trial == 0


def test_tune_rejects_a_bad_storage_url(data_file, tmp_path):
    data = read_measurements(data_file)
    with pytest.raises(ArmcalError, match="storage"):
        tune(data, "staubli_tx2_90l", trials=1, study_name="x", storage="nosuchdb://here", out_dir=tmp_path, max_epochs=1)
