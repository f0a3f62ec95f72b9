"""The paper's comparison models (section 4.3, Table 4): SVR, BP and Elman error compensation.

Each baseline learns the six-dimensional pose error that compensates a skeleton (the nominal or
identified kinematic model) from the joint angles alone:

* input ``q`` (N, 6): joint angles in **rad**;
* output ``y`` (N, 6) = ``[δp (mm, 3), δψ (rad, 3)]`` with ``δp = P_meas − P_t`` and
  ``δψ = Log(R_meas · R_tᵀ)`` in the robot base frame (:func:`pose_error_targets`), or
  ``y`` (N, 3) = ``δp`` alone for position-only data.

:func:`apply_correction` turns a prediction back into a pose: ``P = P_t + δp``,
``R = Exp(δψ) · R_t``.

All three standardise inputs and outputs with statistics of the training set (a constant input
column keeps scale 1; a constant output column is predicted as that constant) and fit the mean
squared error of the standardised outputs, so millimetres and radians weigh the same. Their hyper-parameters are chosen by grid search with K-fold cross
validation, as the paper did ("网格搜索结合 K 折交叉验证"); the scaling is fitted once on the
whole training set before the folds are drawn.

* :class:`SVRBaseline` — one RBF-kernel :class:`sklearn.svm.SVR` per output, each tuned by its own
  :class:`sklearn.model_selection.GridSearchCV` over ``C``, ``gamma`` and ``epsilon``.
* :class:`BPBaseline` — the "BP" network: MLP 6 → 20 → 20 → k, tanh hidden units.
* :class:`ElmanBaseline` — 20 Elman units (tanh) read the joints as a sequence of six steps,
  base → flange, with step input ``[sin q_i, cos q_i]``; the last hidden state feeds a 20-unit
  tanh dense layer and a linear output.

The two networks run in float32 and are trained with Adam (``weight_decay`` is Adam's coupled L2
penalty, as in :class:`torch.optim.Adam`) on mini-batches, with early stopping on an inner
validation split of each training set (the held-out fold is never used to stop). Every
(grid point, fold) model of a grid search is trained at once as one batched ensemble — the
weights of all models sit in one (M, P) tensor and a vectorised Adam gives each row its own
learning rate and weight decay — which gives the same numbers as training the models one by one
(up to float32 rounding) and is what keeps ``armcal compare`` within a few minutes on two cores. :meth:`BPBaseline.to_module` / :meth:`ElmanBaseline.to_module` rebuild
the fitted network from ``torch.nn.Linear`` / ``torch.nn.RNN`` layers (the naive twin).

Why tanh and sin/cos: the kinematic error field is a smooth (trigonometric) function of the joint
angles, which tanh units fit with fewer units and epochs than piecewise-linear ReLUs; and a joint
enters the kinematics only through ``cos q_i`` and ``sin q_i`` (the DH rotation), so that pair is
the natural, bounded, wrap-free per-step input of a recurrent model whose input weights are
shared by all six steps.
"""

from __future__ import annotations

import itertools
import math
import time

import numpy as np
import torch

from armcal._threads import limit_threads
from armcal.errors import ArmcalError, DataError
from armcal.geometry.rotations import rotation_error, so3_exp

__all__ = [
    "SVRBaseline",
    "BPBaseline",
    "ElmanBaseline",
    "GPBaseline",
    "BASELINES",
    "apply_correction",
    "pose_error_targets",
]

N_JOINTS = 6


# --------------------------------------------------------------------------- pose error <-> pose


def pose_error_targets(P_meas, R_meas, P_t, R_t) -> np.ndarray:
    """The regression targets of the baselines: the pose error of a skeleton, base frame.

    Args:
        P_meas: (..., 3) measured positions, mm.
        R_meas: (..., 3, 3) measured orientations, or None for position-only data.
        P_t: (..., 3) skeleton positions, mm.
        R_t: (..., 3, 3) skeleton orientations (ignored when ``R_meas`` is None).
    Returns:
        (..., 6) float64 ``[δp (mm), δψ (rad)]`` with ``δp = P_meas − P_t`` and
        ``δψ = Log(R_meas · R_tᵀ)``; (..., 3) ``δp`` when ``R_meas`` is None.
    """
    P_meas = np.asarray(P_meas, dtype=np.float64)
    P_t = np.asarray(P_t, dtype=np.float64)
    if P_meas.shape != P_t.shape or P_meas.shape[-1:] != (3,):
        raise DataError(f"positions must be two (..., 3) arrays of the same shape, got {P_meas.shape} and {P_t.shape}")
    dp = P_meas - P_t
    if R_meas is None:
        return dp
    if R_t is None:
        raise DataError("R_meas is given but R_t is None: pass the skeleton orientations too, or R_meas=None for position-only data")
    Rm = torch.as_tensor(np.asarray(R_meas, dtype=np.float64))
    Rt = torch.as_tensor(np.asarray(R_t, dtype=np.float64))
    if Rm.shape != Rt.shape or tuple(Rm.shape) != P_meas.shape[:-1] + (3, 3):
        raise DataError(f"orientations must be (..., 3, 3) matching positions {P_meas.shape}, got {tuple(Rm.shape)} and {tuple(Rt.shape)}")
    dpsi = rotation_error(Rm, Rt).numpy()
    return np.concatenate([dp, dpsi], axis=-1)


def apply_correction(P_t, R_t, y) -> tuple[np.ndarray, np.ndarray | None]:
    """Compensate a skeleton pose with a predicted pose error (base frame).

    Args:
        P_t: (..., 3) skeleton positions, mm.
        R_t: (..., 3, 3) skeleton orientations, or None for position-only data.
        y: (..., 6) ``[δp (mm), δψ (rad)]`` or (..., 3) ``δp``.
    Returns:
        ``(P, R)`` float64 with ``P = P_t + δp`` and ``R = Exp(δψ) · R_t``; ``R`` is ``R_t``
        unchanged (as float64) when ``y`` has 3 columns, and None when ``R_t`` is None.
    """
    P_t = np.asarray(P_t, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if y.shape[-1:] not in ((3,), (6,)) or y.shape[:-1] != P_t.shape[:-1] or P_t.shape[-1:] != (3,):
        raise DataError(f"expected P_t (..., 3) and y (..., 3 or 6) with the same leading shape, got {P_t.shape} and {y.shape}")
    P = P_t + y[..., :3]
    if R_t is None:
        if y.shape[-1] == 6:
            raise DataError("y has rotation columns but R_t is None: pass the skeleton orientations, or y[..., :3] for position only")
        return P, None
    R_t = np.asarray(R_t, dtype=np.float64)
    if R_t.shape != P_t.shape[:-1] + (3, 3):
        raise DataError(f"expected R_t of shape {P_t.shape[:-1] + (3, 3)}, got {R_t.shape}")
    if y.shape[-1] == 3:
        return P, R_t.copy()
    R = so3_exp(torch.as_tensor(y[..., 3:6])).numpy() @ R_t
    return P, R


# --------------------------------------------------------------------------- input checks


def _check_q(q, where: str) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != N_JOINTS:
        raise DataError(f"{where}: expected joint angles q of shape (N, {N_JOINTS}) in rad, got {q.shape}")
    if len(q) == 0:
        raise DataError(f"{where}: q has no rows; pass at least one pose")
    if not np.isfinite(q).all():
        raise DataError(f"{where}: q holds NaN or infinite values; drop or fix those rows")
    return q


def _check_y(y, n: int) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    if y.ndim != 2 or y.shape[1] not in (3, 6):
        raise DataError(f"fit: expected pose errors y of shape (N, 6) [δp mm, δψ rad] or (N, 3) [δp mm], got {y.shape}")
    if len(y) != n:
        raise DataError(f"fit: q has {n} rows but y has {len(y)}; pass one pose error per joint vector")
    if not np.isfinite(y).all():
        raise DataError("fit: y holds NaN or infinite values; drop or fix those rows")
    return y


def _check_cv(cv, n: int) -> int:
    if isinstance(cv, bool) or not isinstance(cv, (int, np.integer)) or cv < 2:
        raise ArmcalError(f"cv must be an integer number of folds >= 2, got {cv!r}")
    if n < 2 * cv:
        raise DataError(f"fit: {n} poses are too few for {cv}-fold cross validation; pass at least {2 * cv} poses or a smaller cv")
    return int(cv)


def _expand_grid(grid: dict, allowed: dict) -> list[dict]:
    """All combinations of a ``{name: [values]}`` grid, in the order of ``allowed``'s keys."""
    if not isinstance(grid, dict) or not grid:
        raise ArmcalError(f"grid must be a non-empty dict {{name: [values]}} over {sorted(allowed)}, got {grid!r}")
    unknown = sorted(set(grid) - set(allowed))
    if unknown:
        raise ArmcalError(f"unknown grid keys {unknown}: expected some of {sorted(allowed)}")
    names = [k for k in allowed if k in grid]
    values = []
    for k in names:
        v = grid[k]
        v = list(v) if isinstance(v, (list, tuple, np.ndarray)) else [v]
        if not v:
            raise ArmcalError(f"grid[{k!r}] is empty: give at least one value")
        for x in v:
            if not allowed[k](x):
                raise ArmcalError(f"grid[{k!r}] holds {x!r}, which is not a valid {k}")
        values.append(v)
    return [dict(zip(names, combo)) for combo in itertools.product(*values)]


def _standardizer(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column mean, scale (the std, 1 where the column is constant) and the constant-column mask."""
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    constant = std <= 1e-12 * np.maximum(1.0, np.abs(mean))
    return mean, np.where(constant, 1.0, std), constant


def _kfold_splits(n: int, cv: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from sklearn.model_selection import KFold

    return list(KFold(n_splits=cv, shuffle=True, random_state=seed).split(np.zeros((n, 1))))


class _Baseline:
    """Shared ``fit`` / ``predict`` plumbing: checks, scaling, timing."""

    name = ""

    def fit(self, q, y):
        """Fit on joint angles ``q`` (N, 6) rad and pose errors ``y`` (N, 6) or (N, 3); returns self."""
        q = _check_q(q, "fit")
        y = _check_y(y, len(q))
        cv = _check_cv(self.cv, len(q))
        t0 = time.perf_counter()
        x = self._features(q)
        self.x_mean_, self.x_scale_, _ = _standardizer(x)
        self.y_mean_, y_scale, constant = _standardizer(y)
        # A constant output column is predicted exactly: its output scale is 0.
        self.y_scale_ = np.where(constant, 0.0, y_scale)
        self.n_outputs_ = y.shape[1]
        self._fit_standardized((x - self.x_mean_) / self.x_scale_, (y - self.y_mean_) / y_scale, cv)
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def predict(self, q) -> np.ndarray:
        """Predicted pose errors (N, k) float64, same columns and units as the ``y`` of ``fit``."""
        if not hasattr(self, "fit_seconds_"):
            raise ArmcalError(f"this {type(self).__name__} is not fitted yet: call fit(q, y) first")
        q = _check_q(q, "predict")
        x = (self._features(q) - self.x_mean_) / self.x_scale_
        return self._predict_standardized(x) * self.y_scale_ + self.y_mean_

    def _features(self, q: np.ndarray) -> np.ndarray:
        return q


# --------------------------------------------------------------------------- SVR


def _positive(x) -> bool:
    return isinstance(x, (int, float, np.number)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def _non_negative(x) -> bool:
    return isinstance(x, (int, float, np.number)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0


def _gamma(x) -> bool:
    return x in ("scale", "auto") or _positive(x)


class SVRBaseline(_Baseline):
    """Six (or three) independent RBF-kernel support vector regressors, one per output.

    Each output's ``C``, ``gamma`` and ``epsilon`` are chosen by its own
    :class:`sklearn.model_selection.GridSearchCV` (``KFold(cv, shuffle=True, random_state=seed)``,
    scoring: MSE of the standardised output), then refitted on all the data.

    Args:
        cv: number of folds (>= 2).
        grid: ``{"C": [...], "gamma": [...], "epsilon": [...]}``; missing keys keep the SVR
            default. Default :attr:`DEFAULT_GRID`: 3 × 2 × 2 = 12 points — ``gamma`` around
            sklearn's ``"scale"`` value 1/6 for six standardised inputs, ``epsilon`` in units of
            the output's standard deviation.
        seed: seed of the fold split (SVR itself is deterministic).
        n_jobs: parallel jobs of each grid search (``None``: one).
        cache_size: libsvm kernel cache, MB.

    Fitted attributes: ``estimators_`` (one refitted SVR per output), ``best_params_`` (a list
    of one dict per output), ``cv_results_`` (plain dict, see :meth:`fit`), ``n_outputs_``,
    ``fit_seconds_``.
    """

    name = "svr"
    DEFAULT_GRID = {"C": [3.0, 30.0], "gamma": [0.3, 1.0], "epsilon": [0.05]}
    _ALLOWED = {"C": _positive, "gamma": _gamma, "epsilon": _non_negative}

    def __init__(
        self,
        *,
        cv: int = 5,
        grid: dict | None = None,
        seed: int = 0,
        tol: float = 1e-2,
        n_jobs: int | None = None,
        cache_size: float = 500.0,
    ):
        self.cv = cv
        self.grid = grid
        self.seed = seed
        self.tol = tol
        self.n_jobs = n_jobs
        self.cache_size = cache_size

    def _fit_standardized(self, x: np.ndarray, y: np.ndarray, cv: int) -> None:
        from sklearn.model_selection import GridSearchCV, KFold
        from sklearn.svm import SVR

        points = _expand_grid(self.DEFAULT_GRID if self.grid is None else self.grid, self._ALLOWED)
        param_grid = {k: sorted({p[k] for p in points}, key=str) for k in points[0]}
        folds = KFold(n_splits=cv, shuffle=True, random_state=self.seed)
        self.estimators_, self.best_params_ = [], []
        per_output, split_scores, params = [], [], None
        for j in range(y.shape[1]):
            search = GridSearchCV(
                SVR(kernel="rbf", tol=self.tol, cache_size=self.cache_size),
                param_grid,
                scoring="neg_mean_squared_error",
                cv=folds,
                n_jobs=self.n_jobs,
                refit=True,
            )
            search.fit(x, y[:, j])
            self.estimators_.append(search.best_estimator_)
            self.best_params_.append({k: _plain(v) for k, v in search.best_params_.items()})
            res = search.cv_results_
            params = [{k: _plain(v) for k, v in p.items()} for p in res["params"]]
            per_output.append(-np.asarray(res["mean_test_score"]))
            split_scores.append(-np.stack([res[f"split{i}_test_score"] for i in range(cv)], axis=1))  # (P, cv)
        fold_mse = np.mean(split_scores, axis=0)  # (P, cv), averaged over outputs
        self.cv_results_ = {
            "params": params,
            "mean_test_mse": fold_mse.mean(axis=1).tolist(),
            "std_test_mse": fold_mse.std(axis=1).tolist(),
            "per_output_mean_test_mse": np.stack(per_output, axis=1).tolist(),
            "n_splits": cv,
            "units": "mean squared error of the standardised outputs",
        }

    def _predict_standardized(self, x: np.ndarray) -> np.ndarray:
        return np.stack([est.predict(x) for est in self.estimators_], axis=1)


def _plain(v):
    """numpy scalars → Python scalars (for JSON-able results)."""
    return v.item() if isinstance(v, np.generic) else v


# --------------------------------------------------------------------------- batched networks
#
# Weights of M models carry a leading model axis; layers compute ``x @ W + b`` with W of shape
# (M, in, out) and b (M, 1, out).  Inputs are (B, ...), shared by all models, or (M, B, ...).


def _uniform(shape, bound: float, gen: torch.Generator) -> torch.Tensor:
    return (torch.rand(shape, generator=gen, dtype=torch.float32) * 2.0 - 1.0) * bound


def _init_mlp(m: int, sizes: list[int], gen: torch.Generator) -> dict[str, torch.Tensor]:
    """PyTorch's default ``nn.Linear`` initialisation, U(±1/√fan_in), for M models."""
    w = {}
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        bound = 1.0 / math.sqrt(a)
        w[f"W{i}"] = _uniform((m, a, b), bound, gen)
        w[f"b{i}"] = _uniform((m, 1, b), bound, gen)
    return w


def _mlp_forward(w: dict[str, torch.Tensor], x: torch.Tensor, activation: str) -> torch.Tensor:
    """(B, n_in) or (M, B, n_in) → (M, B, n_out): hidden layers with ``activation``, linear output."""
    act = torch.tanh if activation == "tanh" else torch.relu
    n_layers = len(w) // 2
    h = x
    for i in range(n_layers):
        h = torch.matmul(h, w[f"W{i}"]) + w[f"b{i}"]
        if i < n_layers - 1:
            h = act(h)
    return h


def _init_elman(m: int, n_in: int, hidden: int, dense: int, n_out: int, gen: torch.Generator) -> dict[str, torch.Tensor]:
    """``nn.RNN`` initialisation U(±1/√hidden) for the recurrent part, ``nn.Linear``'s after."""
    bound = 1.0 / math.sqrt(hidden)
    w = {
        "W_ih": _uniform((m, n_in, hidden), bound, gen),
        "W_hh": _uniform((m, hidden, hidden), bound, gen),
        "b_ih": _uniform((m, 1, hidden), bound, gen),
        "b_hh": _uniform((m, 1, hidden), bound, gen),
    }
    head = _init_mlp(m, [hidden, dense, n_out], gen)
    w.update({f"head_{k}": v for k, v in head.items()})
    return w


def _elman_forward(w: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """(B, T, n_in) or (M, B, T, n_in) → (M, B, n_out): Elman recurrence over the T steps, tanh
    dense layer, linear output.

    ``h_t = tanh(x_t W_ih + b_ih + h_{t-1} W_hh + b_hh)``, ``h_0 = 0`` — ``torch.nn.RNN``'s cell.
    """
    steps = x.movedim(-2, 0)  # (T, [M,] B, n_in)
    if steps.dim() == 3:
        steps = steps.unsqueeze(1)
    drive = torch.matmul(steps, w["W_ih"]) + (w["b_ih"] + w["b_hh"])  # (T, M, B, H)
    h = torch.tanh(drive[0])
    for t in range(1, drive.shape[0]):
        h = torch.tanh(drive[t] + torch.matmul(h, w["W_hh"]))
    z = torch.tanh(torch.matmul(h, w["head_W0"]) + w["head_b0"])
    return torch.matmul(z, w["head_W1"]) + w["head_b1"]


def _masked_mse(pred: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(M,) mean over masked samples of the per-sample MSE; pred (M, B, k), y ([M,] B, k), mask (M, B)."""
    se = ((pred - y) ** 2).mean(-1)
    return (se * mask).sum(-1) / mask.sum(-1).clamp_min(1.0)


def _flatten(weights: dict[str, torch.Tensor]) -> tuple[torch.Tensor, list[tuple[str, tuple[int, ...]]]]:
    """(M, ...) weights → one (M, P) tensor and the layout to undo it."""
    layout = [(k, tuple(v.shape[1:])) for k, v in weights.items()]
    flat = torch.cat([v.reshape(v.shape[0], -1) for v in weights.values()], dim=1)
    return flat, layout


def _unflatten(flat: torch.Tensor, layout: list[tuple[str, tuple[int, ...]]]) -> dict[str, torch.Tensor]:
    """Inverse of :func:`_flatten`: views of ``flat`` (M, P) shaped (M, ...)."""
    out, at = {}, 0
    for k, shape in layout:
        size = math.prod(shape)
        out[k] = flat[:, at : at + size].view(flat.shape[0], *shape)
        at += size
    return out


def _adam_step(p, grad, exp_avg, exp_avg_sq, step: int, *, lr, weight_decay, betas=(0.9, 0.999), eps: float = 1e-8) -> None:
    """One in-place Adam update with per-row learning rate and weight decay.

    The update of :class:`torch.optim.Adam` (``amsgrad=False``, coupled L2 weight decay) applied
    to every row ``m`` of ``p`` (M, P) with its own ``lr[m]`` and ``weight_decay[m]`` (M, 1), so
    that M independent models advance in one call.

    Args:
        p: (M, P) parameters, updated in place.
        grad: (M, P) gradient of the loss.
        exp_avg, exp_avg_sq: (M, P) moment buffers (start at zero), updated in place.
        step: 1-based step count.
        lr, weight_decay: (M, 1) tensors.
    """
    b1, b2 = betas
    grad = grad + weight_decay * p
    exp_avg.lerp_(grad, 1.0 - b1)
    exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
    step_size = lr / (1.0 - b1**step)
    denom = (exp_avg_sq.sqrt() / math.sqrt(1.0 - b2**step)).add_(eps)
    p.sub_(step_size * exp_avg / denom)


def _train_ensemble(
    forward,
    weights: dict[str, torch.Tensor],
    lr: torch.Tensor,
    weight_decay: torch.Tensor,
    x: torch.Tensor,
    y: torch.Tensor,
    train_mask: torch.Tensor,
    val_mask: torch.Tensor,
    *,
    max_epochs: int,
    patience: int,
    batch_size: int,
    gen: torch.Generator,
) -> tuple[dict[str, torch.Tensor], np.ndarray, np.ndarray]:
    """Train M models at once with Adam and per-model early stopping.

    Args:
        forward: ``forward(weights, x_batch) -> (M, B, k)``.
        weights: initial weights, each (M, ...).
        lr, weight_decay: (M,) Adam settings of each model.
        x, y: all samples (N, ...) and standardised targets (N, k), float32.
        train_mask, val_mask: (M, N) 0/1 float32 — the samples each model trains / stops on.
        max_epochs, patience: epochs at most; a model stops after ``patience`` epochs without a
            lower validation MSE and keeps its best weights.
        batch_size: samples of one shared mini-batch (each model uses those it trains on).
        gen: generator of the per-epoch shuffles.
    Returns:
        (best weights (M, ...), best validation MSE (M,), best epoch (M,), 0-based).
    """
    flat, layout = _flatten({k: v.detach() for k, v in weights.items()})
    flat = flat.clone().requires_grad_(True)
    exp_avg = torch.zeros_like(flat)
    exp_avg_sq = torch.zeros_like(flat)
    lr = lr.reshape(-1, 1).to(flat.dtype)
    weight_decay = weight_decay.reshape(-1, 1).to(flat.dtype)
    m, n = train_mask.shape
    # Each model's early-stopping samples, gathered (padded with weight 0): (M, V).
    n_val = int(val_mask.sum(1).max().item())
    val_idx = torch.argsort(val_mask, dim=1, descending=True, stable=True)[:, :n_val]
    val_w = torch.gather(val_mask, 1, val_idx)
    x_val, y_val = x[val_idx], y[val_idx]
    best = flat.detach().clone()
    best_val = torch.full((m,), math.inf)
    best_epoch = torch.zeros(m, dtype=torch.long)
    since = torch.zeros(m, dtype=torch.long)
    active = torch.ones(m, dtype=torch.bool)
    step = 0
    for epoch in range(max_epochs):
        perm = torch.randperm(n, generator=gen)
        for start in range(0, n, batch_size):
            idx = perm[start : start + batch_size]
            loss = _masked_mse(forward(_unflatten(flat, layout), x[idx]), y[idx], train_mask[:, idx]).sum()
            (grad,) = torch.autograd.grad(loss, flat)
            step += 1
            with torch.no_grad():
                _adam_step(flat, grad, exp_avg, exp_avg_sq, step, lr=lr, weight_decay=weight_decay)
        with torch.no_grad():
            val = _masked_mse(forward(_unflatten(flat, layout), x_val), y_val, val_w)
            improved = active & (val < best_val)
            best = torch.where(improved[:, None], flat, best)
            best_val = torch.where(improved, val, best_val)
            best_epoch = torch.where(improved, torch.full_like(best_epoch, epoch), best_epoch)
            since = torch.where(improved, torch.zeros_like(since), since + 1)
            active &= since < patience
        if not bool(active.any()):
            break
    best_w = {k: v.clone() for k, v in _unflatten(best, layout).items()}
    return best_w, best_val.numpy().astype(np.float64), best_epoch.numpy()


def _lr(x) -> bool:
    return _positive(x) and x < 1.0


class _NetBaseline(_Baseline):
    """Grid search × K-fold of a batched torch network, then a refit on all the data."""

    DEFAULT_GRID = {"lr": [1e-2, 3e-2], "weight_decay": [0.0, 1e-4]}
    _ALLOWED = {"lr": _lr, "weight_decay": _non_negative}

    def _check_training_settings(self) -> None:
        for k in ("max_epochs", "patience", "batch_size"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ArmcalError(f"{k} must be a positive integer, got {v!r}")
        if not (isinstance(self.val_fraction, (int, float)) and 0.0 < self.val_fraction < 0.5):
            raise ArmcalError(f"val_fraction must be in (0, 0.5), got {self.val_fraction!r}")

    def _inner_split(self, idx: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Training / early-stopping subsets of the sample indices ``idx``."""
        perm = rng.permutation(idx)
        n_val = max(1, int(round(self.val_fraction * len(idx))))
        return perm[n_val:], perm[:n_val]

    def _fit_standardized(self, x: np.ndarray, y: np.ndarray, cv: int) -> None:
        self._check_training_settings()
        # tiny tensors: extra threads only add synchronisation (10x on a loaded 2-core machine)
        with limit_threads(1):
            self._grid_search_and_refit(x, y, cv)

    def _grid_search_and_refit(self, x: np.ndarray, y: np.ndarray, cv: int) -> None:
        points = _expand_grid(self.DEFAULT_GRID if self.grid is None else self.grid, self._ALLOWED)
        lr0, wd0 = self.DEFAULT_GRID["lr"][0], self.DEFAULT_GRID["weight_decay"][0]
        points = [{"lr": float(p.get("lr", lr0)), "weight_decay": float(p.get("weight_decay", wd0))} for p in points]
        n, k = y.shape
        xt = torch.as_tensor(self._shape_inputs(x), dtype=torch.float32)
        yt = torch.as_tensor(y, dtype=torch.float32)
        gen = torch.Generator().manual_seed(int(self.seed))
        rng = np.random.default_rng(self.seed)

        # One model per (grid point, fold), grid-major.
        folds = _kfold_splits(n, cv, self.seed)
        inner = [self._inner_split(tr, rng) for tr, _ in folds]
        n_models = len(points) * cv
        train_mask = torch.zeros((n_models, n))
        val_mask = torch.zeros((n_models, n))
        test_mask = torch.zeros((n_models, n))
        for g in range(len(points)):
            for f, ((_, te), (tr, va)) in enumerate(zip(folds, inner)):
                train_mask[g * cv + f, tr] = 1.0
                val_mask[g * cv + f, va] = 1.0
                test_mask[g * cv + f, te] = 1.0
        lr = torch.tensor([p["lr"] for p in points]).repeat_interleave(cv)
        wd = torch.tensor([p["weight_decay"] for p in points]).repeat_interleave(cv)
        best, _, epochs = _train_ensemble(
            self._forward, self._init(n_models, k, gen), lr, wd, xt, yt, train_mask, val_mask,
            max_epochs=self.max_epochs, patience=self.patience, batch_size=self.batch_size, gen=gen,
        )
        with torch.no_grad():
            se = ((self._forward(best, xt) - yt) ** 2).numpy().astype(np.float64)  # (M, N, k)
        tm = test_mask.numpy().astype(np.float64)
        per_out = np.einsum("mnk,mn->mk", se, tm) / tm.sum(1, keepdims=True)  # (M, k)
        per_out = per_out.reshape(len(points), cv, k)
        fold_mse = per_out.mean(-1)  # (P, cv)
        best_index = int(np.argmin(fold_mse.mean(1)))
        self.best_params_ = dict(points[best_index])
        self.cv_results_ = {
            "params": [dict(p) for p in points],
            "mean_test_mse": fold_mse.mean(1).tolist(),
            "std_test_mse": fold_mse.std(1).tolist(),
            "per_output_mean_test_mse": per_out.mean(1).tolist(),
            "mean_best_epoch": epochs.reshape(len(points), cv).mean(1).tolist(),
            "n_splits": cv,
            "units": "mean squared error of the standardised outputs",
        }

        # Refit the chosen grid point on all the data (early stopping on an inner split).
        tr, va = self._inner_split(np.arange(n), rng)
        train_mask = torch.zeros((1, n))
        val_mask = torch.zeros((1, n))
        train_mask[0, tr] = 1.0
        val_mask[0, va] = 1.0
        best, best_val, epochs = _train_ensemble(
            self._forward, self._init(1, k, gen), torch.tensor([self.best_params_["lr"]]),
            torch.tensor([self.best_params_["weight_decay"]]), xt, yt, train_mask, val_mask,
            max_epochs=self.max_epochs, patience=self.patience, batch_size=self.batch_size, gen=gen,
        )
        self.weights_ = {name: v[0].clone() for name, v in best.items()}
        self.best_epoch_ = int(epochs[0])
        self.val_mse_ = float(best_val[0])

    def _predict_standardized(self, x: np.ndarray) -> np.ndarray:
        w = {name: v[None] for name, v in self.weights_.items()}
        with torch.no_grad():
            out = self._forward(w, torch.as_tensor(self._shape_inputs(x), dtype=torch.float32))[0]
        return out.numpy().astype(np.float64)

    def _shape_inputs(self, x: np.ndarray) -> np.ndarray:
        return x

    def _scaling_tensors(self):
        f32 = torch.float32
        return (torch.as_tensor(self.x_mean_, dtype=f32), torch.as_tensor(self.x_scale_, dtype=f32),
                torch.as_tensor(self.y_mean_, dtype=f32), torch.as_tensor(self.y_scale_, dtype=f32))


class BPBaseline(_NetBaseline):
    """The "BP" network of Table 4: a 6 → 20 → 20 → k multilayer perceptron.

    Hidden units use ``activation`` (tanh by default: the error field is smooth); output linear.
    Adam on mini-batches, early stopping on ``val_fraction`` of each training set; learning rate
    and weight decay chosen by grid search with ``cv``-fold cross validation.

    Args:
        cv: number of folds (>= 2).
        grid: ``{"lr": [...], "weight_decay": [...]}``; default :attr:`DEFAULT_GRID`,
            ``lr ∈ {1e-2, 3e-2}`` × ``weight_decay ∈ {0, 1e-4}`` (4 points; with mini-batches of
            256 a learning rate of 1e-3 has not converged after 300 epochs).
        seed: seeds the folds, the inner splits, the initial weights and the shuffles.
        hidden: hidden layer widths.
        activation: ``"tanh"`` or ``"relu"``.
        max_epochs, patience, batch_size, val_fraction: training settings.

    Fitted attributes: ``weights_`` (float32 tensors, ``W{i}`` (in, out) / ``b{i}`` (1, out),
    standardised units), ``best_params_`` (dict), ``cv_results_`` (plain dict), ``best_epoch_``
    (0-based), ``val_mse_``, ``n_outputs_``, ``fit_seconds_``, ``x_mean_`` … ``y_scale_``.
    """

    name = "bp"

    def __init__(
        self,
        *,
        cv: int = 5,
        grid: dict | None = None,
        seed: int = 0,
        hidden: tuple[int, ...] = (20, 20),
        activation: str = "tanh",
        max_epochs: int = 300,
        patience: int = 20,
        batch_size: int = 256,
        val_fraction: float = 0.15,
    ):
        self.cv = cv
        self.grid = grid
        self.seed = seed
        self.hidden = hidden
        self.activation = activation
        self.max_epochs = max_epochs
        self.patience = patience
        self.batch_size = batch_size
        self.val_fraction = val_fraction

    def _check_training_settings(self) -> None:
        super()._check_training_settings()
        if self.activation not in ("tanh", "relu"):
            raise ArmcalError(f"activation must be 'tanh' or 'relu', got {self.activation!r}")
        if not self.hidden or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in self.hidden):
            raise ArmcalError(f"hidden must be a non-empty sequence of positive layer widths, got {self.hidden!r}")

    def _init(self, m: int, n_out: int, gen: torch.Generator):
        return _init_mlp(m, [N_JOINTS, *[int(h) for h in self.hidden], n_out], gen)

    def _forward(self, w, x):
        return _mlp_forward(w, x, self.activation)

    def to_module(self) -> torch.nn.Module:
        """The fitted network rebuilt from ``torch.nn`` layers: q (N, 6) rad → y (N, k), float32.

        Includes the input and output scaling, so ``to_module()(q)`` equals :meth:`predict`.
        """
        if not hasattr(self, "weights_"):
            raise ArmcalError("this BPBaseline is not fitted yet: call fit(q, y) first")
        layers = []
        n_layers = len(self.weights_) // 2
        for i in range(n_layers):
            W = self.weights_[f"W{i}"]
            lin = torch.nn.Linear(W.shape[0], W.shape[1])
            with torch.no_grad():
                lin.weight.copy_(W.T)
                lin.bias.copy_(self.weights_[f"b{i}"][0])
            layers.append(lin)
            if i < n_layers - 1:
                layers.append(torch.nn.Tanh() if self.activation == "tanh" else torch.nn.ReLU())
        return _Scaled(torch.nn.Sequential(*layers), *self._scaling_tensors(), sincos=False)


class ElmanBaseline(_NetBaseline):
    """The Elman network of Table 4: 20 recurrent tanh units + a 20-unit dense layer + linear out.

    The six joints enter as a sequence of six steps, base → flange; step ``i`` reads
    ``[sin q_i, cos q_i]`` (standardised per step and component), the last hidden state feeds the
    tanh dense layer. Adam, early stopping and grid search as :class:`BPBaseline`.

    Args:
        cv, grid, seed, max_epochs, patience, batch_size, val_fraction: as :class:`BPBaseline`.
        hidden: recurrent units.
        dense: units of the dense layer.

    Fitted attributes: ``weights_`` (float32 tensors ``W_ih`` (2, H), ``W_hh`` (H, H), ``b_ih``,
    ``b_hh`` (1, H), ``head_W0`` / ``head_b0`` (dense), ``head_W1`` / ``head_b1`` (output)),
    ``best_params_``, ``cv_results_``, ``best_epoch_``, ``val_mse_``, ``n_outputs_``,
    ``fit_seconds_``.
    """

    name = "elman"

    def __init__(
        self,
        *,
        cv: int = 5,
        grid: dict | None = None,
        seed: int = 0,
        hidden: int = 20,
        dense: int = 20,
        max_epochs: int = 300,
        patience: int = 20,
        batch_size: int = 256,
        val_fraction: float = 0.15,
    ):
        self.cv = cv
        self.grid = grid
        self.seed = seed
        self.hidden = hidden
        self.dense = dense
        self.max_epochs = max_epochs
        self.patience = patience
        self.batch_size = batch_size
        self.val_fraction = val_fraction

    def _check_training_settings(self) -> None:
        super()._check_training_settings()
        for k in ("hidden", "dense"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ArmcalError(f"{k} must be a positive integer number of units, got {v!r}")

    def _features(self, q: np.ndarray) -> np.ndarray:
        """(N, 12) ``[sin q_1, cos q_1, …, sin q_6, cos q_6]`` (step-major)."""
        return np.stack([np.sin(q), np.cos(q)], axis=-1).reshape(len(q), 2 * N_JOINTS)

    def _shape_inputs(self, x: np.ndarray) -> np.ndarray:
        return x.reshape(len(x), N_JOINTS, 2)

    def _init(self, m: int, n_out: int, gen: torch.Generator):
        return _init_elman(m, 2, int(self.hidden), int(self.dense), n_out, gen)

    def _forward(self, w, x):
        return _elman_forward(w, x)

    def to_module(self) -> torch.nn.Module:
        """The fitted network rebuilt from ``torch.nn.RNN`` + ``torch.nn.Linear``: q (N, 6) rad → y (N, k).

        Includes the sin/cos step inputs and the scaling, so ``to_module()(q)`` equals :meth:`predict`.
        """
        if not hasattr(self, "weights_"):
            raise ArmcalError("this ElmanBaseline is not fitted yet: call fit(q, y) first")
        w = self.weights_
        net = _ElmanModule(w["W_ih"].shape[0], w["W_hh"].shape[0], w["head_W0"].shape[1], w["head_W1"].shape[1])
        with torch.no_grad():
            net.rnn.weight_ih_l0.copy_(w["W_ih"].T)
            net.rnn.weight_hh_l0.copy_(w["W_hh"].T)
            net.rnn.bias_ih_l0.copy_(w["b_ih"][0])
            net.rnn.bias_hh_l0.copy_(w["b_hh"][0])
            net.dense.weight.copy_(w["head_W0"].T)
            net.dense.bias.copy_(w["head_b0"][0])
            net.out.weight.copy_(w["head_W1"].T)
            net.out.bias.copy_(w["head_b1"][0])
        return _Scaled(net, *self._scaling_tensors(), sincos=True)


class _ElmanModule(torch.nn.Module):
    """``nn.RNN`` (tanh) over (B, 6, 2) steps → last hidden → tanh dense → linear."""

    def __init__(self, n_in: int, hidden: int, dense: int, n_out: int):
        super().__init__()
        self.rnn = torch.nn.RNN(n_in, hidden, nonlinearity="tanh", batch_first=True)
        self.dense = torch.nn.Linear(hidden, dense)
        self.out = torch.nn.Linear(dense, n_out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        _, h = self.rnn(x)
        return self.out(torch.tanh(self.dense(h[-1])))


class _Scaled(torch.nn.Module):
    """q (N, 6) rad → features → standardise → ``net`` → unstandardise."""

    def __init__(self, net, x_mean, x_scale, y_mean, y_scale, *, sincos: bool):
        super().__init__()
        self.net = net
        self.sincos = sincos
        for name, v in (("x_mean", x_mean), ("x_scale", x_scale), ("y_mean", y_mean), ("y_scale", y_scale)):
            self.register_buffer(name, v)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        q = q.to(torch.float32)
        if self.sincos:
            x = torch.stack([torch.sin(q), torch.cos(q)], dim=-1).reshape(q.shape[0], -1)
            x = ((x - self.x_mean) / self.x_scale).reshape(q.shape[0], N_JOINTS, 2)
        else:
            x = (q - self.x_mean) / self.x_scale
        return self.net(x) * self.y_scale + self.y_mean


BASELINES = {"svr": SVRBaseline, "bp": BPBaseline, "elman": ElmanBaseline}


# --------------------------------------------------------------------------- GP


class GPBaseline:
    """Gaussian-process error compensation (:class:`armcal.learning.gp.ResidualGP`): one exact GP
    per part (position, orientation) on ``[sin q, cos q]``, its hyper-parameters by GPyTorch's
    marginal likelihood (no grid search: the likelihood chooses them), targets standardised per
    output.

    Same interface as the other baselines: ``fit(q, y)`` with ``y`` (N, 6) ``[δp mm, δψ rad]`` or
    (N, 3) ``δp``, ``predict(q)`` (N, k), ``fit_seconds_``, ``best_params_`` (the fitted
    hyper-parameters, standardised units). Not in :data:`BASELINES` (the paper's three); the
    comparison runs it as method ``gp``.

    Args:
        seed: seeds the GP (hyper-parameter subset above ``max_exact`` poses, CV folds).
        **gp_kw: further :class:`~armcal.learning.gp.ResidualGP` settings (``kernels``,
            ``max_exact``, ``max_iter``, ``cv_folds``, ...).
    """

    name = "gp"

    def __init__(self, *, seed: int = 0, **gp_kw):
        self.seed = seed
        self.gp_kw = dict(gp_kw)

    def fit(self, q, y) -> "GPBaseline":
        """Fit on joint angles ``q`` (N, 6) rad and pose errors ``y`` (N, 6) or (N, 3); returns self."""
        from armcal.learning.gp import ResidualGP

        q = _check_q(q, "fit")
        y = _check_y(y, len(q))
        t0 = time.perf_counter()
        self.gp_ = ResidualGP(seed=self.seed, **self.gp_kw).fit(q, y[:, :3], y[:, 3:6] if y.shape[1] == 6 else None)
        self.n_outputs_ = y.shape[1]
        self.fit_seconds_ = time.perf_counter() - t0
        parts = self.gp_.to_dict()["parts"]
        self.best_params_ = {name: {k: v if isinstance(v, str) else np.round(v, 4).tolist() for k, v in meta.items()} for name, meta in parts.items() if meta is not None}
        self.best_params_["hyper_poses"] = int(self.gp_.n_hyper_)  # poses the marginal likelihood was maximised on (the refinement aside)
        self.best_params_["refine_iter"] = int(self.gp_.refine_iter)
        return self

    def predict(self, q) -> np.ndarray:
        """Predicted pose errors (N, k) float64, same columns and units as the ``y`` of ``fit``."""
        if not hasattr(self, "fit_seconds_"):
            raise ArmcalError(f"this {type(self).__name__} is not fitted yet: call fit(q, y) first")
        dP, dpsi = self.gp_.predict(_check_q(q, "predict"))
        return dP if dpsi is None else np.concatenate([dP, dpsi], axis=1)
