"""Training settings, presets and the decoupled / coupled training of the residual networks."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from armcal.errors import ArmcalError, DataError
from armcal.learning.training import PRESETS, TrainConfig, fit_residuals, resolve_config

TINY = dict(hidden_pos=(32, 16), hidden_rot=(32, 16), batch_size=32, lr_pos=1e-2, lr_rot=1e-2, weight_decay_pos=0.0, weight_decay_rot=0.0, lr_schedule="none", optimizer="adam", patience=100, max_epochs_rot=None, ema_decay=0.0, warmup_epochs=0)


def _residual_field(q):
    """A smooth gravity-like residual of joints 2, 3: ΔP (mm) and ΔR rotation vectors (rad)."""
    s, c = np.sin(q), np.cos(q)
    q23 = q[:, 1] + q[:, 2]
    dP = 0.2 * np.stack([c[:, 1] + 0.5 * np.cos(q23), np.sin(q23), s[:, 1] - 0.5 * c[:, 2]], -1)
    w = 2e-3 * np.stack([c[:, 1], np.sin(q23), c[:, 2] - s[:, 1]], -1)
    return dP, w


def _dataset(n, seed, rot_scale=1.0, prior=True):
    rng = np.random.default_rng(seed)
    span = np.array([0.3, math.pi, math.pi, 0.3, 0.3, 0.3])  # joints 2, 3 sweep, the others wiggle
    q = rng.uniform(-span, span, size=(n, 6))
    dP, w = _residual_field(q)
    if prior:
        Pt = rng.uniform(-800, 800, size=(n, 3))
        Rt = Rotation.random(n, random_state=seed).as_matrix()
    else:
        Pt, Rt = np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    P = Pt + dP
    R = Rotation.from_rotvec(rot_scale * w).as_matrix() @ Rt
    return q, Pt, Rt, P, R


def _split(n_train=160, n_val=64, **kw):
    tr = _dataset(n_train, 1, **kw)
    va = _dataset(n_val, 2, **kw)
    return tr, va


def _errors(net, data):
    q, Pt, Rt, P, R = data
    dP, dR = net.predict(q)
    ep = np.linalg.norm(Pt + dP - P, axis=-1)
    er = np.linalg.norm(Rotation.from_matrix(R @ np.swapaxes(dR @ Rt, -1, -2)).as_rotvec(), axis=-1)
    return np.sqrt(np.mean(ep**2)), np.sqrt(np.mean(er**2))


def _raw_errors(data):
    q, Pt, Rt, P, R = data
    ep = np.linalg.norm(Pt - P, axis=-1)
    er = np.linalg.norm(Rotation.from_matrix(R @ np.swapaxes(Rt, -1, -2)).as_rotvec(), axis=-1)
    return np.sqrt(np.mean(ep**2)), np.sqrt(np.mean(er**2))


# --- settings ---------------------------------------------------------------------------------


def test_config_rejects_unknown_keys_naming_them_and_the_valid_ones():
    with pytest.raises(ArmcalError) as exc:
        TrainConfig.from_dict({"batch_size": 8, "learning_rate": 1e-3})
    msg = str(exc.value)
    assert "learning_rate" in msg and "lr_pos" in msg and "batch_size" in msg
    assert "\n" not in msg


@pytest.mark.parametrize("bad", [{"batch_size": 0}, {"lr_pos": -1.0}, {"dropout_rot": 1.0}, {"lr_schedule": "step"}, {"optimizer": "sgd"}, {"max_epochs": 2.5}, {"hidden_pos": []}])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ArmcalError, match=next(iter(bad))):
        TrainConfig.from_dict(bad)


def test_config_dict_round_trip_is_json_safe():
    cfg = resolve_config("default", {"batch_size": 8})
    d = json.loads(json.dumps(cfg.to_dict()))
    assert TrainConfig.from_dict(d) == cfg


def test_paper_preset_is_table_7():
    p = PRESETS["paper"]
    assert (p.batch_size, p.lr_pos, p.lr_rot, p.weight_decay_pos, p.weight_decay_rot, p.dropout_pos, p.dropout_rot) == (16, 3.14e-4, 1e-3, 1e-6, 1e-3, 0.0, 0.0)
    assert p.optimizer == "adam" and p.lr_schedule == "none"
    assert p.hidden_pos == (256, 128, 64) and p.hidden_rot == (512, 256, 128, 64)


def test_resolve_config_overrides_and_rejects_unknown_presets():
    assert resolve_config() == PRESETS["default"] == TrainConfig()
    cfg = resolve_config("paper", {"max_epochs": 5})
    assert cfg.max_epochs == 5 and cfg.batch_size == 16
    with pytest.raises(ArmcalError, match="unknown training preset 'fast'.*paper"):
        resolve_config("fast")


# --- training ---------------------------------------------------------------------------------


def test_decoupled_training_reduces_residuals_and_records_history():
    tr, va = _split()
    calls = []
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 40})
    net, hist = fit_residuals(tr, va, config=cfg, progress=lambda *a: calls.append(a))
    pos0, rot0 = _raw_errors(va)
    pos, rot = _errors(net, va)
    assert pos < 0.35 * pos0
    assert rot < 0.35 * rot0
    assert [s["name"] for s in hist["stages"]] == ["position", "orientation"]
    assert [s["loss"] for s in hist["stages"]] == ["L1 (mm)", "Frobenius"]
    for s in hist["stages"]:
        assert len(s["train"]) == len(s["val"]) == 40
        assert 1 <= s["best_epoch"] <= 40 and s["seconds"] > 0
        assert s["val"][s["best_epoch"] - 1] == min(s["val"])
        assert s["train"][-1] < s["train"][0]
    assert calls[0] == ("position", 1, 40) and calls[-1] == ("orientation", 40, 40)
    json.dumps(hist)  # the history is JSON-safe


def test_training_leaves_torch_settings_alone():
    threads = torch.get_num_threads()
    state = torch.random.get_rng_state()
    tr, va = _split(40, 16)
    fit_residuals(tr, va, config=TrainConfig.from_dict({**TINY, "max_epochs": 2, "num_threads": 1}))
    assert torch.get_num_threads() == threads
    assert torch.equal(torch.random.get_rng_state(), state)


@pytest.mark.parametrize("extra", [{}, {"ema_decay": 0.9, "lr_schedule": "cosine", "warmup_epochs": 2}, {"lr_schedule": "plateau", "optimizer": "adamw"}])
def test_early_stopping_restores_the_best_epoch(extra):
    """Validation targets of the opposite sign: the validation loss is best early and then rises."""
    tr, va = _split(96, 48)
    q, Pt, Rt, P, R = va
    va_flip = (q, Pt, Rt, Pt - (P - Pt), R)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 60, "patience": 5, **extra})
    net, hist = fit_residuals((*tr[:4], None), (*va_flip[:4], None), config=cfg)
    (stage,) = hist["stages"]
    best = stage["best_epoch"]
    assert len(stage["train"]) == best + 5 < 60  # stopped `patience` epochs after the best
    dP, _ = net.predict(q)
    val_loss = np.abs(Pt + dP - va_flip[3]).sum(-1).mean()
    assert val_loss == pytest.approx(stage["val"][best - 1], rel=1e-9)
    assert stage["val"][best - 1] < stage["val"][-1]


def test_same_seed_gives_identical_weights_and_other_seeds_differ():
    tr, va = _split(64, 32)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 3, "dropout_pos": 0.1, "dropout_rot": 0.1})
    a, _ = fit_residuals(tr, va, config=cfg)
    b, _ = fit_residuals(tr, va, config=cfg)
    c, _ = fit_residuals(tr, va, config=TrainConfig.from_dict({**cfg.to_dict(), "seed": 1}))
    wa, wb, wc = a.to_arrays(), b.to_arrays(), c.to_arrays()
    assert all(np.array_equal(wa[k], wb[k]) for k in wa)
    assert not np.array_equal(wa["position.net.0.weight"], wc["position.net.0.weight"])


def test_position_only_training():
    tr, va = _split(96, 48)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 25})
    net, hist = fit_residuals((*tr[:4], None), (*va[:4], None), config=cfg)
    assert net.orientation is None
    assert [s["name"] for s in hist["stages"]] == ["position"]
    assert _errors(net, va)[0] < 0.5 * _raw_errors(va)[0]


def test_coupled_mode_trains_both_branches():
    # a large rotation residual so that it matters next to the mm-sized position terms of eq. 17
    tr, va = _split(rot_scale=50.0)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 40})
    net, hist = fit_residuals(tr, va, config=cfg, mode="coupled")
    (stage,) = hist["stages"]
    assert stage["name"] == "coupled" and stage["loss"] == "L1 pose (mm)"
    pos0, rot0 = _raw_errors(va)
    pos, rot = _errors(net, va)
    assert pos < 0.5 * pos0
    assert rot < 0.5 * rot0


def test_no_prior_variant_learns_whole_poses():
    """P_t = 0, R_t = I: the networks predict the pose itself (hundreds of mm, any orientation)."""
    def data(n, seed):
        r = np.random.default_rng(seed)
        q = r.uniform(-1.0, 1.0, size=(n, 6))
        P = 500.0 * np.stack([np.cos(q[:, 0]) * np.cos(q[:, 1]), np.sin(q[:, 0]) * np.cos(q[:, 1]), np.sin(q[:, 1])], -1)
        R = Rotation.from_rotvec(np.stack([q[:, 3], q[:, 4], q[:, 0] + 2.5], -1)).as_matrix()
        return q, np.zeros((n, 3)), np.broadcast_to(np.eye(3), (n, 3, 3)).copy(), P, R

    tr, va = data(192, 1), data(64, 2)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 40})
    net, _ = fit_residuals(tr, va, config=cfg)
    q, _, _, P, R = va
    spread_p = np.sqrt(np.mean(np.sum((P - P.mean(0)) ** 2, -1)))
    pos, rot = _errors(net, va)
    assert pos < 0.2 * spread_p
    assert rot < 0.2  # rad; the orientations span about ±1 rad around a 2.5 rad mean


def test_bad_inputs_raise_data_errors():
    tr, va = _split(16, 8)
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 1})
    q, Pt, Rt, P, R = tr
    with pytest.raises(DataError, match=r"P_train: expected an array of shape \(16, 3\)"):
        fit_residuals((q, Pt, Rt, P[:10], R), va, config=cfg)
    bad = P.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError, match="NaN"):
        fit_residuals((q, Pt, Rt, bad, R), va, config=cfg)
    with pytest.raises(DataError, match="R_val"):
        fit_residuals((q, Pt, Rt, P, R), (*va[:4], None), config=cfg)
    with pytest.raises(ArmcalError, match="training mode"):
        fit_residuals(tr, va, config=cfg, mode="joint")


def test_orientation_stage_can_be_shorter():
    tr, va = _split(40, 16)
    _, hist = fit_residuals(tr, va, config=TrainConfig.from_dict({**TINY, "max_epochs": 3, "max_epochs_rot": 2}))
    assert [len(s["train"]) for s in hist["stages"]] == [3, 2]


def test_without_validation_split_the_training_loss_decides():
    tr, _ = _split(40, 16)
    _, hist = fit_residuals(tr, config=TrainConfig.from_dict({**TINY, "max_epochs": 4}))
    for s in hist["stages"]:
        assert s["val"] == [] and len(s["train"]) == 4
        assert s["train"][s["best_epoch"] - 1] == min(s["train"])


def test_paper_l2_weight_decay_does_not_flatten_the_orientation_branch():
    """Table 7's Adam L2 decay (1e-3) on mrad-sized residuals must still let the branch learn."""
    tr, va = _split()
    cfg = TrainConfig.from_dict({**TINY, "max_epochs": 1, "max_epochs_rot": 40, "lr_rot": 3e-3, "weight_decay_rot": 1e-3})
    net, _ = fit_residuals(tr, va, config=cfg)
    assert _errors(net, va)[1] < 0.4 * _raw_errors(va)[1]
