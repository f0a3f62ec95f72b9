"""Training the residual networks: settings, presets, decoupled / coupled training, early stopping.

The networks learn the residual between the skeleton pose ``{P_t, R_t}`` and the measured pose
``{P, R}`` (both in the robot base frame, mm):

* ``mode="decoupled"`` — the paper's progressive decoupled training (section 3.3). Stage 1
  trains the position branch with the L1 loss of eq. 15, ``mean_i ‖P_pred − P‖₁`` (mm), the
  orientation branch frozen; stage 2 trains the orientation branch with the Frobenius loss of
  eq. 16, ``mean_i ‖R_pred − R‖_F``, the position branch frozen. Since
  ``‖ΔR·R_t − R‖_F = ‖ΔR − R·R_tᵀ‖_F`` stage 2 fits ``ΔR`` to the precomputed targets
  ``R·R_tᵀ`` directly.
* ``mode="coupled"`` — the ablation of Table 3: both branches at once with the element-wise
  L1 loss on the 4×4 pose (eq. 17), ``mean_i Σ|T_pred − T|`` (positions in mm).

Each stage stops early on its validation loss and restores its best weights. With
``P_t = 0, R_t = I`` the same code is the no-prior "dnn" variant of the ablation.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from typing import Callable

import numpy as np
import torch

from armcal.learning.encoding import encode_joints
from armcal._threads import limit_threads
from armcal.errors import ArmcalError, DataError
from armcal.learning.networks import ORIENTATION_HIDDEN, POSITION_HIDDEN, ResidualNetworks, chordal_mean

__all__ = ["TrainConfig", "PRESETS", "resolve_config", "ResidualSet", "train_residual_networks", "fit_residuals", "MODES", "LR_SCHEDULES", "OPTIMIZERS"]

MODES = ("decoupled", "coupled")
LR_SCHEDULES = ("none", "cosine", "plateau")
OPTIMIZERS = ("adam", "adamw")
_EVAL_CHUNK = 8192


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`fit_residuals`; :meth:`from_dict` rejects unknown keys.

    The field defaults are the ``"default"`` preset; ``PRESETS["paper"]`` is Table 7.

    Attributes:
        batch_size: poses per optimiser step.
        lr_pos, lr_rot: learning rates of the position / orientation branch.
        weight_decay_pos, weight_decay_rot: weight decay of each branch (L2 added to the
            gradient for ``optimizer="adam"``, decoupled for ``"adamw"``). The branch
            gradients are taken in the units of an unscaled output (mm, matrix entries), as
            for the paper's networks, so the Table 7 values mean what they meant there.
        dropout_pos, dropout_rot: dropout rate after each hidden ReLU of each branch.
        max_epochs: most passes over the training set per stage.
        max_epochs_rot: most epochs of the orientation stage of decoupled training (None: as
            ``max_epochs``); the orientation branch usually needs far fewer.
        patience: stop a stage after this many epochs without a validation improvement.
        min_delta: relative improvement of the validation loss that counts (0.01 = 1 %).
        lr_schedule: ``"none"``; ``"cosine"`` (per step from ``lr`` to ``lr · lr_final``
            over ``max_epochs`` after ``warmup_epochs`` of linear warm-up); ``"plateau"``
            (halve ``lr`` after ``patience // 3`` epochs without improvement).
        lr_final: final learning rate of the cosine schedule as a fraction of the initial one.
        warmup_epochs: linear warm-up length of the cosine schedule (epochs, may be 0).
        optimizer: ``"adam"`` or ``"adamw"``.
        hidden_pos, hidden_rot: hidden widths of the branches (paper: 256-128-64, 512-256-128-64).
        ema_decay: if > 0, validate and keep an exponential moving average of the weights
            (updated every step with this decay, warmed up as ``min(d, (1 + k) / (10 + k))``
            at step k) instead of the raw weights — it averages out the noise in the last
            steps; 0 turns it off.
        seed: seeds the initial weights, the batch order and dropout (same seed → same model).
        num_threads: torch intra-op threads while training (restored afterwards); None keeps
            torch's setting. One thread is fastest for these small layers and never
            oversubscribes a shared CPU; the thread count can change the last bits of the
            result, so keep it fixed for repeatable models.
    """

    batch_size: int = 128
    lr_pos: float = 3e-3
    lr_rot: float = 3e-3
    weight_decay_pos: float = 0.5
    weight_decay_rot: float = 0.5
    dropout_pos: float = 0.0
    dropout_rot: float = 0.0
    max_epochs: int = 150
    max_epochs_rot: int | None = 30
    patience: int = 20
    min_delta: float = 0.0
    lr_schedule: str = "cosine"
    lr_final: float = 0.2
    warmup_epochs: int = 3
    optimizer: str = "adamw"
    ema_decay: float = 0.999
    hidden_pos: tuple = POSITION_HIDDEN
    hidden_rot: tuple = ORIENTATION_HIDDEN
    seed: int = 0
    num_threads: int | None = 1

    def __post_init__(self):
        object.__setattr__(self, "hidden_pos", tuple(self.hidden_pos))
        object.__setattr__(self, "hidden_rot", tuple(self.hidden_rot))
        for name in ("batch_size", "max_epochs", "patience"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ArmcalError(f"training setting {name}: expected a positive integer, found {v!r}")
        if self.max_epochs_rot is not None and (isinstance(self.max_epochs_rot, bool) or not isinstance(self.max_epochs_rot, int) or self.max_epochs_rot < 1):
            raise ArmcalError(f"training setting max_epochs_rot: expected a positive integer or None, found {self.max_epochs_rot!r}")
        for name in ("warmup_epochs", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ArmcalError(f"training setting {name}: expected a non-negative integer, found {v!r}")
        for name in ("lr_pos", "lr_rot"):
            v = getattr(self, name)
            if not _is_number(v) or not v > 0:
                raise ArmcalError(f"training setting {name}: expected a positive learning rate, found {v!r}")
        for name in ("weight_decay_pos", "weight_decay_rot", "min_delta"):
            v = getattr(self, name)
            if not _is_number(v) or v < 0:
                raise ArmcalError(f"training setting {name}: expected a number >= 0, found {v!r}")
        if not _is_number(self.ema_decay) or not 0 <= self.ema_decay < 1:
            raise ArmcalError(f"training setting ema_decay: expected a decay in [0, 1), found {self.ema_decay!r}")
        for name in ("dropout_pos", "dropout_rot"):
            v = getattr(self, name)
            if not _is_number(v) or not 0 <= v < 1:
                raise ArmcalError(f"training setting {name}: expected a rate in [0, 1), found {v!r}")
        if self.num_threads is not None and (isinstance(self.num_threads, bool) or not isinstance(self.num_threads, int) or self.num_threads < 1):
            raise ArmcalError(f"training setting num_threads: expected a positive integer or None, found {self.num_threads!r}")
        if not _is_number(self.lr_final) or not 0 < self.lr_final <= 1:
            raise ArmcalError(f"training setting lr_final: expected a fraction in (0, 1], found {self.lr_final!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ArmcalError(f"training setting lr_schedule: expected one of {', '.join(LR_SCHEDULES)}, found {self.lr_schedule!r}")
        if self.optimizer not in OPTIMIZERS:
            raise ArmcalError(f"training setting optimizer: expected one of {', '.join(OPTIMIZERS)}, found {self.optimizer!r}")
        for name in ("hidden_pos", "hidden_rot"):
            v = getattr(self, name)
            if not v or not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in v):
                raise ArmcalError(f"training setting {name}: expected a non-empty list of positive layer widths, found {list(v)!r}")

    @classmethod
    def keys(cls) -> tuple[str, ...]:
        """Names of all settings."""
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_dict(cls, d: dict, base: "TrainConfig | None" = None) -> "TrainConfig":
        """Settings from a dict (e.g. JSON), starting from ``base`` (the defaults when None).

        Raises:
            ArmcalError: for unknown keys (the message names them and the valid keys) or bad values.
        """
        if not isinstance(d, dict):
            raise ArmcalError(f"training settings: expected a mapping of setting → value, found {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.keys()))
        if unknown:
            raise ArmcalError(f"unknown training setting(s) {', '.join(map(str, unknown))}; valid settings are {', '.join(cls.keys())}")
        return replace(base if base is not None else cls(), **d)

    def to_dict(self) -> dict:
        """JSON-safe dict; ``TrainConfig.from_dict(c.to_dict()) == c``."""
        d = asdict(self)
        d["hidden_pos"] = list(self.hidden_pos)
        d["hidden_rot"] = list(self.hidden_rot)
        return d


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


PRESETS: dict[str, TrainConfig] = {
    # Table 7 of the paper (Adam, batch 16, L2 weight decay, no dropout). The paper gives no
    # epoch count or stopping rule: 300 epochs per stage with patience 30 is our choice.
    "paper": TrainConfig(
        batch_size=16,
        lr_pos=3.14e-4,
        lr_rot=1e-3,
        weight_decay_pos=1e-6,
        weight_decay_rot=1e-3,
        dropout_pos=0.0,
        dropout_rot=0.0,
        optimizer="adam",
        lr_schedule="none",
        max_epochs=300,
        max_epochs_rot=None,
        patience=30,
        warmup_epochs=0,
        ema_decay=0.0,
    ),
    # Ours (the field defaults of TrainConfig), chosen by measurement: warm-up + cosine decay,
    # decoupled weight decay and an average of the weights (EMA). First tuned on a simulated
    # TX2-90L residual field (batch 64, lr 1e-2, 60 epochs: test position RMSE 0.027 mm against
    # 0.035 mm for "paper", noise floor 0.021 mm, ~9 s against ~93 s); that recipe stopped short
    # on the real UR10 data of Series C (random 70/30: 0.386 mm mean test error, the position
    # stage still improving at its last epoch), so batch 128, lr 3e-3 and 150 position / 30
    # orientation epochs: 0.213 mm mean and 0.035 deg there (seed 0), the simulated figures
    # unchanged within noise.
    "default": TrainConfig(),
}


def resolve_config(preset: str | None = None, params: dict | None = None) -> TrainConfig:
    """The settings of ``preset`` (``"default"`` when None) with ``params`` overriding single keys."""
    name = "default" if preset is None else preset
    if name not in PRESETS:
        raise ArmcalError(f"unknown training preset {name!r}; choose one of {', '.join(PRESETS)}")
    base = PRESETS[name]
    return TrainConfig.from_dict(params, base=base) if params else base


# --- losses (per-pose mean, eq. 15–17) -----------------------------------------------------


def position_l1_loss(dP_pred: torch.Tensor, dP_true: torch.Tensor) -> torch.Tensor:
    """Eq. 15: ``mean_i ‖P_pred − P‖₁`` in mm (``P_t`` cancels, so residuals suffice)."""
    return (dP_pred - dP_true).abs().sum(-1).mean()


def orientation_frobenius_loss(dR_pred: torch.Tensor, dR_true: torch.Tensor) -> torch.Tensor:
    """Eq. 16: ``mean_i ‖R_pred − R‖_F = mean_i ‖ΔR_pred − R·R_tᵀ‖_F``."""
    return torch.linalg.matrix_norm(dR_pred - dR_true).mean()


def pose_l1_loss(dP_pred, dR_pred, dP_true, R_t, R_true) -> torch.Tensor:
    """Eq. 17: ``mean_i Σ|T_pred − T|`` over the 4×4 pose (positions mm; the last row cancels)."""
    loss = (dP_pred - dP_true).abs().sum(-1)
    if dR_pred is not None:
        loss = loss + (dR_pred @ R_t - R_true).abs().sum((-2, -1))
    return loss.mean()


# --- input checks ----------------------------------------------------------------------------


def _array(x, name: str, shape_tail: tuple, n: int | None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail or (n is not None and a.shape[0] != n):
        want = f"({n if n is not None else 'N'}, {', '.join(map(str, shape_tail))})"
        raise DataError(f"{name}: expected an array of shape {want}, found {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"{name}: contains NaN or inf; drop or fix those poses before training")
    return a


def _check_split(tag, q, Pt, Rt, P, R, orientation: bool):
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[0] < 1:
        raise DataError(f"q_{tag}: expected joint angles of shape (N, n_joints) in rad with N >= 1, found {q.shape}")
    q = _array(q, f"q_{tag}", (q.shape[1],), None)
    n = len(q)
    Pt = _array(Pt, f"Pt_{tag}", (3,), n)
    P = _array(P, f"P_{tag}", (3,), n)
    if orientation:
        if R is None or Rt is None:
            raise DataError(f"R_{tag} / Rt_{tag}: the training set has orientations, so both are needed here too (or pass R_train=None for position-only)")
        Rt = _array(Rt, f"Rt_{tag}", (3, 3), n)
        R = _array(R, f"R_{tag}", (3, 3), n)
    elif R is not None:
        raise DataError(f"R_{tag}: given, but R_train is None (position-only); pass None for both")
    return q, Pt, Rt, P, R


# --- scalers and the stage loop ---------------------------------------------------------------


def _fit_scalers(net: ResidualNetworks, x_raw: torch.Tensor, dP: torch.Tensor, dR: torch.Tensor | None) -> None:
    """Input scaler, ``ΔP`` scaler and the orientation reference ``R0`` / spread ``S`` from training targets."""
    x_mean = x_raw.mean(0)
    x_std = x_raw.std(0, unbiased=False)
    x_std = torch.where(x_std < 1e-8, torch.ones_like(x_std), x_std)
    p_mean = dP.mean(0)
    p_std = dP.std(0, unbiased=False).clamp_min(1e-6)
    net.set_scalers(x_mean, x_std, p_mean, p_std)
    if dR is not None and net.orientation is not None:
        R0 = chordal_mean(dR)
        S = dR.std(0, unbiased=False)
        rms = float(torch.sqrt((S * S).mean()))
        net.orientation.set_reference(R0, S.clamp_min(max(0.1 * rms, 1e-9)))


def _make_optimizer(groups, cfg: TrainConfig):
    cls = torch.optim.AdamW if cfg.optimizer == "adamw" else torch.optim.Adam
    try:
        return cls(groups, fused=True)  # one kernel for all parameters: ~25 % faster steps on CPU
    except (RuntimeError, TypeError):
        return cls(groups)


def _scale_gradients(opt) -> None:
    """Multiply each parameter group's gradients by its ``grad_scale``."""
    for group in opt.param_groups:
        scale = group.get("grad_scale", 1.0)
        if scale != 1.0:
            for p in group["params"]:
                if p.grad is not None:
                    p.grad.mul_(scale)


def _lr_lambda(cfg: TrainConfig, max_epochs: int, steps_per_epoch: int):
    total = max_epochs * steps_per_epoch
    warm = cfg.warmup_epochs * steps_per_epoch

    def f(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, total - warm))
        return cfg.lr_final + (1.0 - cfg.lr_final) * 0.5 * (1.0 + math.cos(math.pi * t))

    return f


def _evaluate(loss_fn, x: torch.Tensor, targets: tuple) -> float:
    n = x.shape[0]
    total = 0.0
    with torch.no_grad():
        for start in range(0, n, _EVAL_CHUNK):
            sl = slice(start, start + _EVAL_CHUNK)
            total += float(loss_fn(x[sl], *(t[sl] for t in targets))) * min(_EVAL_CHUNK, n - start)
    return total / n


class _WeightAverage:
    """Exponential moving average of parameters, swappable into the live parameters."""

    def __init__(self, params, decay: float):
        self.params = list(params)
        self.shadow = [p.detach().clone() for p in self.params]
        self.decay = decay
        self.steps = 0

    def update(self) -> None:
        d = min(self.decay, (1 + self.steps) / (10 + self.steps))
        self.steps += 1
        with torch.no_grad():
            for s, p in zip(self.shadow, self.params):
                s.lerp_(p, 1.0 - d)

    def swap(self) -> None:
        with torch.no_grad():
            for s, p in zip(self.shadow, self.params):
                tmp = p.detach().clone()
                p.copy_(s)
                s.copy_(tmp)


def _improved(score: float, best: float, min_delta: float) -> bool:
    """Whether ``score`` beats ``best`` by more than the relative margin ``min_delta``."""
    if not math.isfinite(score):
        return False
    return not math.isfinite(best) or score < best - min_delta * abs(best)


def _run_stage(name, loss_name, modules, groups, loss_fn, train, val, *, cfg: TrainConfig, max_epochs: int, gen, progress) -> dict:
    """Mini-batch training of ``modules`` on ``loss_fn`` with early stopping; restores the best epoch."""
    t0 = time.perf_counter()
    x_tr, tg_tr = train
    n = x_tr.shape[0]
    bs = min(cfg.batch_size, n)
    steps = math.ceil(n / bs)
    params = [p for m in modules for p in m.parameters()]
    for p in params:
        p.requires_grad_(True)
    opt = _make_optimizer(groups, cfg)
    sched = plateau = None
    if cfg.lr_schedule == "cosine":
        sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg, max_epochs, steps))
    elif cfg.lr_schedule == "plateau":
        plateau = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=max(1, cfg.patience // 3))
    ema = _WeightAverage(params, cfg.ema_decay) if cfg.ema_decay > 0 else None
    train_hist, val_hist = [], []
    best, best_epoch, best_state = math.inf, 0, None
    for epoch in range(1, max_epochs + 1):
        for m in modules:
            m.train()
        perm = torch.randperm(n, generator=gen)
        running = 0.0
        for k in range(steps):
            idx = perm[k * bs : (k + 1) * bs]
            loss = loss_fn(x_tr[idx], *(t[idx] for t in tg_tr))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            _scale_gradients(opt)
            opt.step()
            if sched is not None:
                sched.step()
            if ema is not None:
                ema.update()
            running += float(loss.detach()) * len(idx)
        train_hist.append(running / n)
        for m in modules:
            m.eval()
        if ema is not None:
            ema.swap()  # evaluate (and keep) the averaged weights
        if val is not None:
            score = _evaluate(loss_fn, *val)
            val_hist.append(score)
        else:
            score = train_hist[-1]
        if _improved(score, best, cfg.min_delta):
            best, best_epoch = score, epoch
            best_state = [copy.deepcopy(m.state_dict()) for m in modules]
        if ema is not None:
            ema.swap()
        if plateau is not None:
            plateau.step(score)
        if progress is not None:
            progress(name, epoch, max_epochs)
        if epoch - best_epoch >= cfg.patience:
            break
    if best_state is None:
        raise ArmcalError(f"training stage {name}: the loss was never finite; check the data for outliers or lower the learning rate")
    for m, s in zip(modules, best_state):
        m.load_state_dict(s)
        m.eval()
    return {"name": name, "loss": loss_name, "train": train_hist, "val": val_hist, "best_epoch": best_epoch, "seconds": time.perf_counter() - t0}


def _freeze(module) -> None:
    if module is not None:
        module.eval()
        for p in module.parameters():
            p.requires_grad_(False)


@dataclass(frozen=True)
class ResidualSet:
    """Poses the residual networks learn from, all in the robot base frame.

    Attributes:
        q: (N, n) joint angles, rad.
        P_skel, R_skel: (N, 3) mm and (N, 3, 3) skeleton pose (``R_skel`` None when position-only).
        P_meas, R_meas: (N, 3) mm and (N, 3, 3) measured pose (``R_meas`` None when position-only).
    """

    q: np.ndarray
    P_skel: np.ndarray
    R_skel: np.ndarray | None
    P_meas: np.ndarray
    R_meas: np.ndarray | None = None

    def checked(self, tag: str, orientation: bool) -> "ResidualSet":
        """A float64 copy with every shape and value checked (``tag`` names the split in messages)."""
        return ResidualSet(*_check_split(tag, self.q, self.P_skel, self.R_skel, self.P_meas, self.R_meas, orientation))


def train_residual_networks(
    train: ResidualSet,
    val: ResidualSet | None = None,
    *,
    config: TrainConfig | dict | None = None,
    mode: str = "decoupled",
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[ResidualNetworks, dict]:
    """Train the residual networks on skeleton poses and measured poses (robot base frame).

    Args:
        train: the training poses; ``train.R_meas=None`` trains a position-only model (no
            orientation branch).
        val: the validation poses in the same form (early stopping), or None to stop on the
            training loss instead.
        config: a :class:`TrainConfig`, a dict of overrides of the ``"default"`` preset, or
            None for the ``"default"`` preset.
        mode: ``"decoupled"`` (the paper's two stages) or ``"coupled"`` (eq. 17, Table 3 ablation).
        progress: optional ``callable(stage_name, epoch, max_epochs)`` called after each epoch.
    Returns:
        ``(networks, history)``: the trained :class:`ResidualNetworks` (eval mode, best
        weights of each stage) and ``{"mode", "config", "stages": [{"name", "loss", "train",
        "val", "best_epoch", "seconds"}, ...]}`` where ``best_epoch`` is 1-based
        (``train[best_epoch - 1]``) and the losses are per-pose means (mm for L1).
    """
    if mode not in MODES:
        raise ArmcalError(f"training mode: expected one of {', '.join(MODES)}, found {mode!r}")
    cfg = config if isinstance(config, TrainConfig) else resolve_config(None, config)
    orientation = train.R_meas is not None
    train = train.checked("train", orientation)
    if val is not None:
        val = val.checked("val", orientation)
        if val.q.shape[1] != train.q.shape[1]:
            raise DataError(f"q_val: expected {train.q.shape[1]} joints like q_train, found {val.q.shape[1]}")
    with limit_threads(cfg.num_threads):
        net, stages = _fit(train, val, cfg, mode, progress)
    return net, {"mode": mode, "config": cfg.to_dict(), "stages": stages}


def fit_residuals(
    train: tuple,
    val: tuple | None = None,
    *,
    config: TrainConfig | dict | None = None,
    mode: str = "decoupled",
    progress: Callable[[str, int, int], None] | None = None,
) -> tuple[ResidualNetworks, dict]:
    """:func:`train_residual_networks` with each split given as a tuple of loose arrays
    ``(q, P_skel, R_skel, P_meas, R_meas)`` (the orientations None for position only; ``val``
    None for no validation split)."""
    val_given = [] if val is None else [val[k] is not None for k in (0, 1, 3)]
    if val is not None and not all(val_given):
        raise DataError("validation split: give q_val, Pt_val and P_val together (and Rt_val, R_val with orientations), or none of them")
    return train_residual_networks(ResidualSet(*train), None if val is None else ResidualSet(*val), config=config, mode=mode, progress=progress)


class _Tensors:
    """A checked :class:`ResidualSet` as tensors, with the residual targets ``dP``, ``dR``."""

    def __init__(self, s: ResidualSet):
        t = lambda a: None if a is None else torch.from_numpy(np.ascontiguousarray(a))  # noqa: E731
        self.q, self.Rt, self.R = t(s.q), t(s.R_skel), t(s.R_meas)
        self.dP = t(s.P_meas - s.P_skel)
        self.dR = None if s.R_meas is None else t(s.R_meas @ np.swapaxes(s.R_skel, -1, -2))


def _param_groups(net: ResidualNetworks, cfg: TrainConfig) -> tuple[dict, dict | None]:
    """Optimiser groups of the two branches.

    The branches emit standardised outputs (ΔP / p_std, (M − R0) / S), which shrinks the loss
    gradients by the output spread. Dividing the gradients by that spread restores the scale of
    a network that emits mm / matrix entries directly, as in the paper, so the L2 weight decay
    of Table 7 ("adam") keeps its meaning. Adam's steps themselves do not depend on the
    gradient scale.
    """
    pos = {"params": list(net.position.parameters()), "lr": cfg.lr_pos, "weight_decay": cfg.weight_decay_pos, "grad_scale": 1.0 / float(net.p_std.mean())}
    if net.orientation is None:
        return pos, None
    rot = {
        "params": list(net.orientation.parameters()), "lr": cfg.lr_rot, "weight_decay": cfg.weight_decay_rot,
        "grad_scale": 1.0 / float(torch.sqrt((net.orientation.S**2).mean())),
    }
    return pos, rot


def _decoupled_stages(net, groups, x_tr, tr: _Tensors, x_va, va: _Tensors | None, *, cfg: TrainConfig, gen, progress) -> list[dict]:
    """The paper's two stages: position (L1), then orientation (Frobenius), the other branch frozen."""
    pos_group, rot_group = groups
    _freeze(net.orientation)
    stages = [
        _run_stage(
            "position", "L1 (mm)", [net.position], [pos_group],
            lambda x, dP: position_l1_loss(net.position_from_features(x), dP),
            (x_tr, (tr.dP,)), (x_va, (va.dP,)) if va is not None else None, cfg=cfg, max_epochs=cfg.max_epochs, gen=gen, progress=progress,
        )
    ]
    _freeze(net.position)
    if rot_group is not None:
        stages.append(
            _run_stage(
                "orientation", "Frobenius", [net.orientation], [rot_group],
                lambda x, dR: orientation_frobenius_loss(net.orientation(x), dR),
                (x_tr, (tr.dR,)), (x_va, (va.dR,)) if va is not None else None, cfg=cfg,
                max_epochs=cfg.max_epochs_rot or cfg.max_epochs, gen=gen, progress=progress,
            )
        )
    return stages


def _coupled_stage(net, groups, x_tr, tr: _Tensors, x_va, va: _Tensors | None, *, cfg: TrainConfig, gen, progress) -> dict:
    """The coupled ablation (eq. 17): both branches at once on the element-wise L1 pose loss."""
    pos_group, rot_group = groups
    if rot_group is not None:
        modules, opt_groups = [net.position, net.orientation], [pos_group, rot_group]

        def loss_fn(x, dP, Rt, R):
            return pose_l1_loss(net.position_from_features(x), net.orientation(x), dP, Rt, R)

        train, val = (x_tr, (tr.dP, tr.Rt, tr.R)), ((x_va, (va.dP, va.Rt, va.R)) if va is not None else None)
    else:
        modules, opt_groups = [net.position], [pos_group]

        def loss_fn(x, dP):
            return pose_l1_loss(net.position_from_features(x), None, dP, None, None)

        train, val = (x_tr, (tr.dP,)), ((x_va, (va.dP,)) if va is not None else None)
    return _run_stage("coupled", "L1 pose (mm)", modules, opt_groups, loss_fn, train, val, cfg=cfg, max_epochs=cfg.max_epochs, gen=gen, progress=progress)


def _fit(train: ResidualSet, val: ResidualSet | None, cfg: TrainConfig, mode: str, progress):
    """The body of :func:`train_residual_networks` on checked float64 sets."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        gen = torch.Generator().manual_seed(cfg.seed)
        net = ResidualNetworks(
            n_joints=train.q.shape[1],
            hidden_pos=cfg.hidden_pos,
            hidden_rot=cfg.hidden_rot,
            dropout_pos=cfg.dropout_pos,
            dropout_rot=cfg.dropout_rot,
            orientation=train.R_meas is not None,
        )
        tr = _Tensors(train)
        _fit_scalers(net, encode_joints(tr.q), tr.dP, tr.dR)
        x_tr = net.features(tr.q)
        va = None if val is None else _Tensors(val)
        x_va = None if va is None else net.features(va.q)
        groups = _param_groups(net, cfg)
        if mode == "decoupled":
            stages = _decoupled_stages(net, groups, x_tr, tr, x_va, va, cfg=cfg, gen=gen, progress=progress)
        else:
            stages = [_coupled_stage(net, groups, x_tr, tr, x_va, va, cfg=cfg, gen=gen, progress=progress)]
    for p in net.parameters():
        p.requires_grad_(True)
    return net.eval(), stages
