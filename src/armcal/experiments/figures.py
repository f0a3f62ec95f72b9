"""The paper's figures as PNG files: error violins, before/after distributions, training curves,
learning-rate search.

* :func:`violin_plot` — Fig. 11, the per-pose error of several methods;
* :func:`error_distribution` — Figs. 3, 7, 8, per-pose error before vs after calibration;
* :func:`training_curves` — Figs. 10, 13, 14, train and validation loss of each training stage;
* :func:`training_curves_comparison` — Fig. 10, one stage's validation loss of several methods;
* :func:`lr_objective_plot` — Fig. 12, position vs orientation learning rate of each tuning
  trial coloured by the objective;
* :func:`worst_poses_plot` — the largest per-pose errors and where they sit;
* :func:`error_cdf` — the sorted cumulative distribution of per-pose errors (p95, tolerance);
* :func:`error_versus` — per-pose errors against a physical quantity (distance from the base, a
  joint angle), the worst poses labelled.

Every function draws on its own :class:`matplotlib.figure.Figure` with the Agg canvas — pyplot
is never touched, so nothing needs a display, the global backend is left alone and no figure
outlives the call — writes the PNG through :func:`armcal._io.atomic_path` (a failure leaves no
half-written file) and returns the path. Errors are per-pose non-negative values in the unit
given (mm for positions, deg for orientations).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from armcal._io import atomic_path
from armcal.errors import ArmcalError

__all__ = [
    "violin_plot",
    "error_distribution",
    "training_curves",
    "training_curves_comparison",
    "lr_objective_plot",
    "worst_poses_plot",
    "error_cdf",
    "error_versus",
]

DPI = 120
# Matplotlib's default colour cycle, named once so that a method keeps its colour across panels.
_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"]


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png_path(path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ArmcalError(f"figure path {str(path)!r}: expected a .png file name, found suffix {path.suffix or '(none)'!r}; name it *.png")
    return path


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _errors(values, what: str) -> np.ndarray:
    """A 1-D float array of finite, non-negative per-pose errors."""
    e = np.asarray(values, dtype=np.float64)
    if e.ndim != 1:
        raise ArmcalError(f"{what}: expected a 1-D array of per-pose errors, found shape {e.shape}; pass norms, e.g. np.linalg.norm(dp, axis=1)")
    if e.size == 0:
        raise ArmcalError(f"{what}: no errors to plot (empty array); pass at least one pose")
    if not np.isfinite(e).all():
        raise ArmcalError(f"{what}: errors hold NaN or infinite values; drop those poses first")
    if (e < 0).any():
        raise ArmcalError(f"{what}: errors must be non-negative distances or angles, found {e.min():g}")
    return e


def _label(unit: str) -> str:
    return f"error ({unit})" if unit else "error"


def _stats_text(e: np.ndarray, unit: str) -> str:
    return f"mean {e.mean():.4g}, max {e.max():.4g} {unit}".rstrip()


# --------------------------------------------------------------------------- Fig. 11


def _auto_log(errors: list[np.ndarray], ratio: float = 30.0) -> bool:
    """Log scale when the largest median exceeds the smallest positive one by more than ``ratio``."""
    med = np.array([np.median(e) for e in errors])
    pos = med[med > 0]
    return bool(pos.size >= 2 and pos.max() / pos.min() > ratio)


def violin_plot(errors: dict, *, unit: str, title: str, path, log: bool | None = None) -> Path:
    """One violin per method (in dict order) with its median (line) and mean (marker) — Fig. 11.

    Args:
        errors: ``{method: (N,) per-pose errors}``; methods may have different N.
        unit: unit of the errors, e.g. ``"mm"`` or ``"deg"`` (axis label).
        title: figure title.
        path: output ``.png`` path (parent folders are created).
        log: log-scale error axis; None chooses it when the methods' medians differ by more
            than a factor 30 (e.g. nominal vs calibrated).
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    if not isinstance(errors, dict) or not errors:
        raise ArmcalError("violin_plot: expected a non-empty dict {method: per-pose errors}, found nothing to plot")
    data = {str(k): _errors(v, f"violin_plot[{k!r}]") for k, v in errors.items()}
    if log is None:
        log = _auto_log(list(data.values()))
    floor = min(float(e[e > 0].min()) if (e > 0).any() else math.inf for e in data.values())
    floor = floor if math.isfinite(floor) else 1e-12
    fig = _figure(max(4.0, 1.1 * len(data) + 2.0), 4.2)
    ax = fig.add_subplot()
    # Violins of a log axis are drawn from log10 errors so their shape is not squashed.
    shown = [np.log10(np.maximum(e, floor)) if log else e for e in data.values()]
    pos = np.arange(1, len(data) + 1)
    # A violin needs spread (a kernel density); a method whose errors are all equal is a bar.
    spread = [i for i, v in enumerate(shown) if np.ptp(v) > 0]
    if spread:
        parts = ax.violinplot([shown[i] for i in spread], positions=pos[spread], widths=0.8, showextrema=True, showmedians=True)
        for i, body in zip(spread, parts["bodies"]):
            body.set_facecolor(_COLORS[i % len(_COLORS)])
            body.set_edgecolor("black")
            body.set_alpha(0.6)
        for key in ("cmedians", "cmins", "cmaxes", "cbars"):
            parts[key].set_color("black")
            parts[key].set_linewidth(1.0)
    for i in sorted(set(range(len(shown))) - set(spread)):
        ax.hlines(shown[i][0], pos[i] - 0.3, pos[i] + 0.3, color=_COLORS[i % len(_COLORS)], linewidth=3.0)
    means = [np.log10(max(e.mean(), floor)) if log else e.mean() for e in data.values()]
    ax.scatter(pos, means, marker="D", s=28, color="white", edgecolor="black", zorder=3, label="mean")
    ax.plot([], [], color="black", linewidth=1.0, label="median")
    ax.set_xticks(pos, list(data), rotation=20 if len(data) > 4 else 0)
    ax.set_xlim(0.4, len(data) + 0.6)
    if log:
        lo, hi = ax.get_ylim()
        ticks = np.arange(math.floor(lo), math.ceil(hi) + 1)
        ax.set_yticks(ticks, [f"$10^{{{int(t)}}}$" for t in ticks])
        ax.set_ylim(lo, hi)
        ax.set_ylabel(f"{_label(unit)}, log scale")
    else:
        ax.set_ylim(bottom=0.0)
        ax.set_ylabel(_label(unit))
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 3, 7, 8


def error_distribution(before, after, *, unit: str, title: str, path, labels=("before", "after")) -> Path:
    """Per-pose error before vs after calibration (scatter over the pose index) and the
    histogram of each — Figs. 3, 7, 8.

    Args:
        before, after: (N,) and (M,) per-pose errors (usually the same poses).
        unit: unit of the errors (``"mm"``, ``"deg"``).
        title: figure title.
        path: output ``.png`` path.
        labels: legend names of the two arrays.
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    if len(labels) != 2:
        raise ArmcalError(f"error_distribution: expected two labels (before, after), found {len(labels)}")
    b = _errors(before, f"error_distribution[{labels[0]!r}]")
    a = _errors(after, f"error_distribution[{labels[1]!r}]")
    fig = _figure(12.0, 3.8)
    axes = fig.subplots(1, 3, width_ratios=[2.0, 1.0, 1.0])
    ax = axes[0]
    ms = 6 if max(len(b), len(a)) < 2000 else 2
    ax.scatter(np.arange(len(b)), b, s=ms, color=_COLORS[3], alpha=0.6, label=f"{labels[0]}: {_stats_text(b, unit)}")
    ax.scatter(np.arange(len(a)), a, s=ms, color=_COLORS[0], alpha=0.6, label=f"{labels[1]}: {_stats_text(a, unit)}")
    ax.set_xlabel("pose index")
    ax.set_ylabel(_label(unit))
    ax.set_ylim(bottom=0.0)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", markerscale=2)
    for ax, e, name, color in ((axes[1], b, labels[0], _COLORS[3]), (axes[2], a, labels[1], _COLORS[0])):
        ax.hist(e, bins=min(40, max(5, int(np.sqrt(len(e))))), color=color, alpha=0.8, edgecolor="white")
        ax.axvline(e.mean(), color="black", linestyle="--", linewidth=1.0, label=f"mean {e.mean():.4g}")
        ax.set_xlabel(_label(unit))
        ax.set_ylabel("poses")
        ax.set_title(str(name), fontsize="medium")
        ax.legend(loc="upper right", fontsize="small")
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    return _save(fig, path)


# --------------------------------------------------------------------------- Figs. 10, 13, 14


def _stages(history, where: str) -> list[dict]:
    """The checked stage list of a training history (format in docs/architecture.md)."""
    if not isinstance(history, dict) or not isinstance(history.get("stages"), (list, tuple)):
        raise ArmcalError(f"{where}: expected a training history {{'stages': [{{'name', 'loss', 'train', 'val', 'best_epoch', 'seconds'}}, ...]}}, found {type(history).__name__}")
    stages = list(history["stages"])
    if not stages:
        raise ArmcalError(f"{where}: the training history has no stages; train a model first or skip this figure")
    for i, s in enumerate(stages):
        name = s.get("name", f"stage {i + 1}") if isinstance(s, dict) else f"stage {i + 1}"
        if not isinstance(s, dict) or len(s.get("train") or []) == 0:
            raise ArmcalError(f"{where}: stage {name!r} has no training losses; every stage needs a non-empty 'train' list")
        for key in ("train", "val"):
            v = np.asarray(s.get(key) or [], dtype=np.float64)
            if v.ndim != 1:
                raise ArmcalError(f"{where}: stage {name!r} '{key}' must be a list of per-epoch losses, found shape {v.shape}")
    return stages


def _curve(values) -> tuple[np.ndarray, np.ndarray]:
    """Epochs (1-based) and losses of one curve."""
    v = np.asarray(values or [], dtype=np.float64)
    return np.arange(1, len(v) + 1), v


def _log_ok(*curves) -> bool:
    v = np.concatenate([c[np.isfinite(c)] for c in curves if len(c)] or [np.zeros(0)])
    return bool(v.size and (v > 0).all())


def training_curves(history: dict, path, *, title: str = "Training and validation loss") -> Path:
    """Train and validation loss per epoch, one panel per training stage — Figs. 10, 13, 14.

    Args:
        history: ``{"stages": [{"name", "loss", "train": [...], "val": [...], "best_epoch",
            "seconds"}, ...]}``; ``best_epoch`` is **1-based** (the epoch of ``train[best_epoch - 1]``)
            as :func:`armcal.training.fit_residuals` writes it; ``val`` may be empty.
        path: output ``.png`` path.
        title: figure title.
    Returns:
        the PNG path. The loss axis is logarithmic when every loss is positive.
    """
    path = _png_path(path)
    stages = _stages(history, "training_curves")
    fig = _figure(5.0 * len(stages), 3.8)
    axes = np.atleast_1d(fig.subplots(1, len(stages)))
    for ax, s in zip(axes, stages):
        ep_t, tr = _curve(s.get("train"))
        ep_v, va = _curve(s.get("val"))
        ax.plot(ep_t, tr, color=_COLORS[0], label="train")
        if len(va):
            ax.plot(ep_v, va, color=_COLORS[1], label="validation")
        best = s.get("best_epoch")
        ref = va if len(va) else tr
        if best is not None and 1 <= int(best) <= len(ref):
            b = int(best)
            ax.axvline(b, color="gray", linestyle=":", linewidth=1.0)
            ax.scatter([b], [ref[b - 1]], marker="*", s=90, color="black", zorder=3, label=f"best epoch {b}: {ref[b - 1]:.4g}")
        if _log_ok(tr, va):
            ax.set_yscale("log")
        seconds = s.get("seconds")
        name = str(s.get("name", ""))
        ax.set_title(f"{name} ({seconds:.1f} s)" if isinstance(seconds, (int, float)) else name, fontsize="medium")
        ax.set_xlabel("epoch")
        ax.set_ylabel(str(s.get("loss") or "loss"))
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle(title)
    return _save(fig, path)


def training_curves_comparison(histories: dict, path, stage: str = "position", *, title: str | None = None) -> Path:
    """Validation loss of one training stage for several methods on one axis — Fig. 10.

    Args:
        histories: ``{method: history}`` (format of :func:`training_curves`), e.g. hybrid,
            coupled and dnn. A history without validation losses shows its training loss
            (dashed, labelled so).
        path: output ``.png`` path.
        stage: the stage name to compare; a history without that stage but with exactly one
            stage (e.g. the coupled model's single joint stage) uses that one.
        title: figure title; default names the stage.
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    if not isinstance(histories, dict) or not histories:
        raise ArmcalError("training_curves_comparison: expected a non-empty dict {method: history}, found nothing to plot")
    fig = _figure(6.5, 4.2)
    ax = fig.add_subplot()
    curves, losses = [], set()
    for i, (method, hist) in enumerate(histories.items()):
        stages = _stages(hist, f"training_curves_comparison[{method!r}]")
        match = [s for s in stages if s.get("name") == stage]
        if not match and len(stages) == 1:
            match = stages
        if not match:
            names = ", ".join(repr(s.get("name")) for s in stages)
            raise ArmcalError(f"training_curves_comparison[{method!r}]: no stage named {stage!r}; it has {names}")
        s = match[0]
        ep, va = _curve(s.get("val"))
        kind = "validation"
        if not len(va):
            ep, va = _curve(s.get("train"))
            kind = "train"
        color = _COLORS[i % len(_COLORS)]
        label = f"{method} ({s.get('name')}, {kind})" if s.get("name") != stage or kind == "train" else str(method)
        ax.plot(ep, va, color=color, linestyle="-" if kind == "validation" else "--", label=label)
        best = s.get("best_epoch")
        if best is not None and 1 <= int(best) <= len(va):
            ax.scatter([int(best)], [va[int(best) - 1]], marker="*", s=80, color=color, edgecolor="black", zorder=3)
        curves.append(va)
        losses.add(str(s.get("loss") or "loss"))
    if _log_ok(*curves):
        ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel(" / ".join(sorted(losses)))
    ax.set_title(title or f"{stage} stage: validation loss per epoch (★ best epoch)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


# --------------------------------------------------------------------------- Fig. 12


def lr_objective_plot(trials, path, *, title: str = "Learning rates of the tuning trials", minimize: bool = True) -> Path:
    """Position vs orientation learning rate of each trial, coloured by the objective — Fig. 12.

    Args:
        trials: a :class:`pandas.DataFrame` with columns ``lr_pos``, ``lr_rot`` (positive) and
            ``value`` (the objective, eq. 18); rows with a missing value (failed or pruned
            trials) are skipped. An optional ``number`` column labels the best trial.
        path: output ``.png`` path.
        title: figure title.
        minimize: the best trial has the lowest ``value`` (True) or the highest.
    Returns:
        the PNG path. Both axes are logarithmic; the dotted line is ``lr_rot = lr_pos``.
    """
    import pandas as pd

    path = _png_path(path)
    if not isinstance(trials, pd.DataFrame):
        raise ArmcalError(f"lr_objective_plot: expected a pandas DataFrame of trials, found {type(trials).__name__}")
    missing = [c for c in ("lr_pos", "lr_rot", "value") if c not in trials.columns]
    if missing:
        raise ArmcalError(f"lr_objective_plot: the trials table lacks columns {missing}; it has {list(trials.columns)}")
    df = trials.copy()
    for c in ("lr_pos", "lr_rot", "value"):
        df[c] = pd.to_numeric(df[c], errors="coerce")
    df = df[np.isfinite(df[["lr_pos", "lr_rot", "value"]]).all(axis=1)]
    if df.empty:
        raise ArmcalError("lr_objective_plot: no trial with finite lr_pos, lr_rot and value; run some trials to completion first")
    if (df[["lr_pos", "lr_rot"]] <= 0).any().any():
        raise ArmcalError("lr_objective_plot: learning rates must be positive for log axes; found a value <= 0")
    fig = _figure(5.8, 4.8)
    ax = fig.add_subplot()
    sc = ax.scatter(df["lr_pos"], df["lr_rot"], c=df["value"], cmap="viridis_r" if minimize else "viridis", s=40, edgecolor="black", linewidth=0.4)
    fig.colorbar(sc, ax=ax, label="objective (eq. 18)" + (", lower is better" if minimize else ", higher is better"))
    best = df.loc[df["value"].idxmin() if minimize else df["value"].idxmax()]
    name = f"trial {int(best['number'])}" if "number" in df.columns and np.isfinite(best.get("number", np.nan)) else "best trial"
    ax.scatter([best["lr_pos"]], [best["lr_rot"]], marker="*", s=320, facecolor="none", edgecolor="red", linewidth=1.6, zorder=3,
               label=f"{name}: {best['value']:.4g} (lr_pos {best['lr_pos']:.2g}, lr_rot {best['lr_rot']:.2g})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    lo = min(df["lr_pos"].min(), df["lr_rot"].min()) / 1.5
    hi = max(df["lr_pos"].max(), df["lr_rot"].max()) * 1.5
    ax.plot([lo, hi], [lo, hi], color="gray", linestyle=":", linewidth=1.0, label="lr_rot = lr_pos")
    ax.set_xlim(lo, hi)
    ax.set_ylim(lo, hi)
    ax.set_xlabel("position network learning rate")
    ax.set_ylabel("orientation network learning rate")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="best", framealpha=0.9, fontsize="small")
    return _save(fig, path)


# --------------------------------------------------------------------------- worst poses


def worst_poses_plot(errors, path, *, unit: str, title: str = "Largest per-pose errors", k: int = 20, labels=None) -> Path:
    """The ``k`` largest per-pose errors as bars (largest first), labelled by pose index or label.

    Args:
        errors: (N,) per-pose errors.
        path: output ``.png`` path.
        unit: unit of the errors.
        title: figure title.
        k: number of poses shown (at most N).
        labels: optional (N,) names of the poses (e.g. row ids); default the 0-based index.
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    e = _errors(errors, "worst_poses_plot")
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ArmcalError(f"worst_poses_plot: k must be a positive integer, found {k!r}")
    if labels is not None and len(labels) != len(e):
        raise ArmcalError(f"worst_poses_plot: {len(labels)} labels for {len(e)} errors; give one label per pose")
    order = np.argsort(-e, kind="stable")[: min(int(k), len(e))]
    names = [str(labels[i]) if labels is not None else str(i) for i in order]
    fig = _figure(max(5.0, 0.35 * len(order) + 2.0), 3.8)
    ax = fig.add_subplot()
    ax.bar(np.arange(len(order)), e[order], color=_COLORS[3], alpha=0.8)
    ax.axhline(e.mean(), color="black", linestyle="--", linewidth=1.0, label=f"mean of all {len(e)} poses: {e.mean():.4g} {unit}")
    ax.set_xticks(np.arange(len(order)), names, rotation=90 if len(order) > 8 else 0, fontsize="small")
    ax.set_xlabel("pose")
    ax.set_ylabel(_label(unit))
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    return _save(fig, path)


# --------------------------------------------------------------------------- report figures


def error_cdf(errors: dict, path, *, unit: str, title: str, tolerance: float | None = None) -> Path:
    """The sorted cumulative distribution of each array of per-pose errors (fraction of poses
    with an error up to x), with each one's 95th percentile marked and an optional tolerance.

    Args:
        errors: ``{label: (N,) per-pose errors}``, e.g. before / after.
        path: output ``.png`` path.
        unit: unit of the errors.
        title: figure title.
        tolerance: a vertical line at this error (same unit), or None.
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    if not isinstance(errors, dict) or not errors:
        raise ArmcalError("error_cdf: expected a non-empty dict {label: errors}")
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot()
    for i, (name, values) in enumerate(errors.items()):
        e = np.sort(_errors(values, f"error_cdf[{name!r}]"))
        color = _COLORS[(3, 0, 2, 1)[i % 4]]
        frac = np.arange(1, len(e) + 1) / len(e)
        p95 = float(np.percentile(e, 95))
        ax.step(e, frac, where="post", color=color, label=f"{name}: p95 {p95:.4f} {unit}")
        ax.plot([p95], [0.95], marker="o", color=color, markersize=4)
    ax.axhline(0.95, color="gray", linestyle=":", linewidth=1.0)
    if tolerance is not None:
        ax.axvline(float(tolerance), color="black", linestyle="--", linewidth=1.0, label=f"tolerance {float(tolerance):.4f} {unit}")
    ax.set_xlim(left=0.0)
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel(_label(unit))
    ax.set_ylabel("fraction of poses")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize="small")
    return _save(fig, path)


def error_versus(x, errors: dict, path, *, xlabel: str, unit: str, title: str, k_labels: int = 5, labels=None) -> Path:
    """Per-pose errors against a physical quantity ``x`` (e.g. the distance of the measured
    point from the robot base in mm), one scatter per array; the ``k_labels`` largest errors of
    the last array are labelled with ``labels`` (e.g. 1-based data rows).

    Args:
        x: (N,) the quantity of each pose.
        errors: ``{label: (N,) per-pose errors}``.
        path: output ``.png`` path.
        xlabel: the x axis label, with its unit.
        unit: unit of the errors.
        title: figure title.
        k_labels: how many of the largest errors to label.
        labels: (N,) names of the poses; default the 1-based index.
    Returns:
        the PNG path.
    """
    path = _png_path(path)
    xv = np.asarray(x, dtype=np.float64)
    if xv.ndim != 1 or not np.isfinite(xv).all():
        raise ArmcalError(f"error_versus: x must be a 1-D array of finite values, found shape {xv.shape}")
    if not isinstance(errors, dict) or not errors:
        raise ArmcalError("error_versus: expected a non-empty dict {label: errors}")
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot()
    ms = 8 if len(xv) < 2000 else 2
    e = None
    for i, (name, values) in enumerate(errors.items()):
        e = _errors(values, f"error_versus[{name!r}]")
        if len(e) != len(xv):
            raise ArmcalError(f"error_versus: {len(e)} errors for {len(xv)} values of x; give one error per pose")
        ax.scatter(xv, e, s=ms, color=_COLORS[(3, 0, 2, 1)[i % 4]], alpha=0.6, label=str(name))
    names = [str(i + 1) for i in range(len(xv))] if labels is None else [str(v) for v in labels]
    for i in np.argsort(-e, kind="stable")[: max(0, int(k_labels))]:
        ax.annotate(names[i], (xv[i], e[i]), textcoords="offset points", xytext=(3, 3), fontsize="x-small")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(_label(unit))
    ax.set_ylim(bottom=0.0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize="small", markerscale=2)
    return _save(fig, path)
