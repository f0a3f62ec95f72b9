import json
import math

import numpy as np
import pytest
import torch

from armcal.calibrator import Calibrator, JointRegion, load
from armcal.errors import ArmcalError, ModelFileError
from armcal.simulate import simulate

FAST = {"max_epochs": 4, "patience": 2, "batch_size": 128}


@pytest.fixture(scope="module")
def campaign():
    meas, truth = simulate("staubli_tx2_90l", "realistic", 400, seed=3)
    return meas.split((0.8, 0.2), seed=0)


@pytest.fixture(scope="module")
def hybrid(campaign):
    train, _ = campaign
    return Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, identification={"joint_errors": "none"}, seed=1).fit(train)


def test_lm_round_trip_through_the_model_directory(tmp_path, campaign):
    train, test = campaign
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(train)
    cal.save(tmp_path / "m")
    again = load(tmp_path / "m")
    P1, R1 = cal.predict(test.q)
    P2, R2 = again.predict(test.q)
    assert np.allclose(P1, P2, atol=1e-9) and np.allclose(R1, R2, atol=1e-12)
    assert again.score(test) == cal.score(test)
    assert (tmp_path / "m" / "robot.toml").is_file()
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["method"] == "lm" and meta["identification"]["condition_number"] > 1


def test_hybrid_beats_lm_and_round_trips(tmp_path, hybrid, campaign):
    train, test = campaign
    assert set(hybrid.kept_) == {"position", "orientation"}
    assert hybrid.history_["stages"][0]["name"] == "position"
    hybrid.save(tmp_path / "h")
    again = load(tmp_path / "h")
    P1, R1 = hybrid.predict(test.q)
    P2, R2 = again.predict(test.q)
    assert np.allclose(P1, P2, atol=1e-9) and np.allclose(R1, R2, atol=1e-9)
    T = hybrid.forward_base(torch.as_tensor(test.q))
    Pb, Rb = hybrid.predict_base(test.q)
    assert np.allclose(T[:, :3, 3].detach().numpy(), Pb, atol=1e-8)
    assert np.allclose(T[:, :3, :3].detach().numpy(), Rb, atol=1e-9)


def test_same_seed_same_model(campaign, hybrid):
    train, test = campaign
    again = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, identification={"joint_errors": "none"}, seed=1).fit(train)
    assert np.array_equal(again.predict(test.q)[0], hybrid.predict(test.q)[0])


def test_networks_are_dropped_where_they_cannot_beat_the_skeleton():
    meas, _ = simulate("staubli_tx2_90l", "paper", 300, seed=0)  # noise-free, exactly a DH arm: LM is exact
    cal = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, seed=0).fit(meas)
    assert cal.kept_ == {"position": "skeleton", "orientation": "skeleton"}
    assert cal.score(meas)["position_mm"]["max"] < 1e-6


def test_position_only_hybrid(campaign):
    train, test = campaign
    cal = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, identification={"joint_errors": "none"}).fit(train.position_only())
    assert cal.kept_["orientation"] is None
    rep = cal.score(test.position_only())
    assert rep["orientation_deg"] is None and rep["position_mm"]["rmse"] < 1.0


def test_damaged_or_foreign_model_directories_are_refused(tmp_path, hybrid):
    hybrid.save(tmp_path / "h")
    with pytest.raises(ModelFileError, match="no model directory"):
        load(tmp_path / "missing")
    npz = tmp_path / "h" / "networks.npz"
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="damaged"):
        load(tmp_path / "h")
    hybrid.save(tmp_path / "v")
    mj = tmp_path / "v" / "model.json"
    doc = json.loads(mj.read_text())
    doc["armcal_version"] = "9.0.0"
    mj.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="written by armcal 9.0.0"):
        load(tmp_path / "v")
    mj.write_text("{not json")
    with pytest.raises(ModelFileError, match="damaged model file"):
        load(tmp_path / "v")


def test_failed_save_keeps_the_old_model(tmp_path, campaign, monkeypatch):
    train, _ = campaign
    cal = Calibrator("staubli_tx2_90l", method="frames").fit(train)
    cal.save(tmp_path / "m")
    before = (tmp_path / "m" / "model.json").read_text()
    import armcal.data.modelstore as ms

    monkeypatch.setattr(ms.np, "savez", lambda *a, **k: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError):
        ms.write_model_dir(tmp_path / "m", cal.geometric_.identified_robot(), {"method": "x"}, {"w": np.zeros(2)})
    assert (tmp_path / "m" / "model.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_joint_region_fades_outside_the_trained_arc():
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(-1.0, 1.0, 500), rng.uniform(-np.pi, np.pi, 500)], axis=1)
    region = JointRegion.of(q)
    w = region.weight(torch.tensor([[0.0, 0.0], [1.0 + math.radians(5), 3.0], [1.0 + math.radians(20), 0.0], [-1.0 - math.radians(5), 0.0]], dtype=torch.float64))
    assert w[0] == 1.0 and w[2] == 0.0
    assert 0.4 < float(w[1]) < 0.6 and 0.4 < float(w[3]) < 0.6
    assert region.half_width[1] == pytest.approx(np.pi)  # the second joint covers the whole circle


def test_refit_base_for_a_new_tracker_placement(campaign):
    meas, truth = simulate("staubli_tx2_90l", "realistic", 400, seed=4, n_sessions=2)
    first, second = meas.subset(meas.session == "s1"), meas.subset(meas.session == "s2")
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(first)
    with pytest.raises(ArmcalError, match="not frames"):  # no LM skeleton to choose joint errors for
        Calibrator("staubli_tx2_90l", method="frames", identification={"joint_errors": "auto"}).fit(first)
    raw = cal.score(second)
    moved = cal.refit_base(second).score(second)
    assert moved["position_mm"]["rmse"] < 0.3 < raw["position_mm"]["rmse"]


def test_unknown_method_and_prior():
    with pytest.raises(ArmcalError, match="unknown method"):
        Calibrator("ur10", method="magic").fit(None)
    with pytest.raises(ArmcalError, match="unknown prior"):
        Calibrator("ur10", prior="magic").fit(None)


@pytest.mark.parametrize("method", ["coupled", "dnn"])
def test_ablation_variants_train(method, campaign):
    train, test = campaign
    cal = Calibrator("staubli_tx2_90l", method=method, params=FAST, identification={"joint_errors": "none"}).fit(train)
    rep = cal.score(test)
    assert np.isfinite(rep["position_mm"]["rmse"]) and rep["orientation_deg"] is not None


def test_auto_joint_errors_then_refit_base():
    """``joint_errors="auto"`` is the Calibrator's choice: refit_base after it must not hand "auto" to the LM."""
    from helpers import tracker_campaign

    _, _, meas, _ = tracker_campaign(n=240, seed=2, noise_mm=0.01, sessions=2)
    first, second = meas.subset(meas.session == "s1"), meas.subset(meas.session == "s2")
    cal = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, identification={"joint_errors": "auto"}, seed=0).fit(first)
    assert cal.joint_error_choice_["chosen"] in ("none", "all", "gravity")
    moved = cal.refit_base(second)
    assert moved.score(second)["position_mm"]["rmse"] < 0.5 * cal.score(second)["position_mm"]["rmse"]


def test_loaded_model_has_the_fitted_attributes(tmp_path, campaign):
    """identification_ and nominal_robot_ read the same after a load as after fit; a model
    directory without nominal_robot.toml (written before it existed) still loads."""
    train, _ = campaign
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(train)
    cal.save(tmp_path / "m")
    assert (tmp_path / "m" / "nominal_robot.toml").is_file()
    again = load(tmp_path / "m")
    assert again.identification_.to_dict() == json.loads(json.dumps(cal.identification_.to_dict()))
    assert again.identification_.summary() == cal.identification_.summary()
    torch.testing.assert_close(again.nominal_robot().dh_table(), cal.nominal_robot().dh_table(), atol=1e-12, rtol=0)
    assert not torch.allclose(again.nominal_robot().dh_table(), again.geometric_.robot.dh_table(), atol=1e-9, rtol=0)
    (tmp_path / "m" / "nominal_robot.toml").unlink()
    mj = tmp_path / "m" / "model.json"
    doc = json.loads(mj.read_text())
    del doc["files"]["nominal_robot.toml"]
    mj.write_text(json.dumps(doc))
    old = load(tmp_path / "m")
    assert old.nominal_robot().name == "staubli_tx2_90l"
    torch.testing.assert_close(old.nominal_robot().dh_table(), cal.nominal_robot().dh_table(), atol=1e-12, rtol=0)


def test_small_campaign_chooses_joint_errors_by_kfold(campaign):
    """Too few poses for a validation split: the joint-error model is chosen by K-fold
    cross-validation on every pose. On the realistic arm (gear errors, compliance) 40 poses take
    ``all`` and beat the plain DH skeleton held out; on a pure DH arm they keep ``none``."""
    from helpers import tracker_campaign

    train, test = campaign
    small = train.subset(np.arange(40))
    cal = Calibrator("staubli_tx2_90l", seed=0).fit(small)
    choice = cal.joint_error_choice_
    assert choice["chosen"] == "all" and choice["folds"] == 5 and "cross-validation" in choice["reason"]
    assert choice["all"]["cv_rmse_mm"] < 0.5 * choice["none"]["cv_rmse_mm"]
    assert cal.kept_["position"] == "skeleton" and cal.geometric_.joints is not None
    plain = Calibrator("staubli_tx2_90l", method="lm").fit(small)
    assert cal.score(test)["position_mm"]["rmse"] < 0.5 * plain.score(test)["position_mm"]["rmse"]

    _, _, dh_only, _ = tracker_campaign(n=40, seed=5, noise_mm=0.02)
    kept = Calibrator("staubli_tx2_90l", seed=0).fit(dh_only).joint_error_choice_
    assert kept["chosen"] == "none" and kept["none"]["cv_rmse_mm"] < 0.05


def test_a_joint_error_candidate_that_fails_is_not_chosen(campaign, monkeypatch):
    """The automatic joint-error choice tries ``all`` (and ``gravity``) beside ``none``: a
    candidate whose identification fails (here made to stop at the iteration limit) is left out
    and recorded, on the validation split and in the K-fold choice; the calibration goes on."""
    import armcal.fitting.joint_errors as joint_errors_stage
    from armcal.errors import PoorFitError

    real = joint_errors_stage.identify

    def all_fails(meas, robot, method, options):
        if dict(options).get("joint_errors") == "all":
            raise PoorFitError("the 'lm' identification stopped after 104 iterations without converging")
        return real(meas, robot, method, options)

    monkeypatch.setattr(joint_errors_stage, "identify", all_fails)  # the joint-error selection's one identify (its docstring)
    train, test = campaign
    small = Calibrator("staubli_tx2_90l", seed=0).fit(train.subset(np.arange(40)))  # K-fold: `all` wins there when it fits (test above)
    choice = small.joint_error_choice_
    assert choice["chosen"] in ("none", "gravity") and "without converging" in choice["all"]["failed"] and "gravity" in choice
    split = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, seed=1).fit(train)  # the validation split
    choice = split.joint_error_choice_
    assert choice["chosen"] in ("none", "gravity") and "without converging" in choice["all"]["failed"] and "validation_rmse_mm" in choice["none"]
    assert split.score(test)["position_mm"]["rmse"] < 0.5


def test_a_pose_measured_more_than_once_is_held_out_whole(campaign):
    """The validation rows a calibrator scores its networks, joint errors and radii on share no
    pose with the rows it trains on, where poses were measured more than once."""
    from armcal.data.measurements import pose_groups

    train, _ = campaign
    rng = np.random.default_rng(4)
    data = train.subset(np.r_[np.arange(150), rng.integers(0, 150, 150)])  # 150 poses, half of them read twice or more
    data.q = data.q + rng.uniform(-3e-5, 3e-5, data.q.shape)
    cal = Calibrator("staubli_tx2_90l", method="hybrid", params=FAST, identification={"joint_errors": "none"}, seed=1, keep_better=False, uncertainty=True).fit(data)
    groups = pose_groups(data.q)
    honest = np.asarray(cal.honest_rows_, dtype=int)
    trained = np.setdiff1d(np.arange(data.n), honest)
    assert honest.size == cal.validation_["n"] > 0
    assert not set(groups[honest]) & set(groups[trained])


def test_tiny_campaign_does_not_cross_validate():
    from helpers import tracker_campaign

    _, _, meas, _ = tracker_campaign(n=15, seed=6, noise_mm=0.02)
    choice = Calibrator("staubli_tx2_90l", seed=0).fit(meas).joint_error_choice_
    assert choice["chosen"] == "none" and "only 15 poses for a K-fold choice" in choice["reason"]


def test_a_one_session_model_refuses_data_that_mix_its_session_with_another():
    """Data with the model's session beside an unknown one: the unknown placement is refused (it
    used to be scored in the known session's frame, metres off); one unknown label alone is a
    relabelled campaign and is served."""
    from dataclasses import replace

    meas, _ = simulate("staubli_tx2_90l", "realistic", 200, seed=2, n_sessions=2)
    one = meas.subset(np.flatnonzero(meas.session == "s1"))
    cal = Calibrator("staubli_tx2_90l", method="lm").fit(one.subset(np.arange(60)))
    with pytest.raises(ArmcalError, match="session s2 not in the model .it has s1.; use --refit-base"):
        cal.score(meas)
    renamed = replace(one, session=np.full(one.n, "campaign-2", dtype=object))
    assert cal.score(renamed)["position_mm"]["rmse"] == pytest.approx(cal.score(one)["position_mm"]["rmse"], rel=1e-12)


def test_networks_on_a_small_split_still_cross_validate_the_joint_errors(campaign):
    """keep_better=False trains the networks whatever the split: with too few validation poses
    for the joint-error choice, the skeleton's is made by K-fold on the training split alone."""
    train, _ = campaign
    cal = Calibrator("staubli_tx2_90l", keep_better=False, params=FAST, seed=0).fit(train.subset(np.arange(40)))
    choice = cal.joint_error_choice_
    assert choice["chosen"] == "all" and choice["folds"] == 5 and "on all 34 poses" in choice["reason"]
    assert cal.networks_ is not None
