"""The paper's comparison (Tables 3 and 5, Figs. 3, 10, 11, 13, 14): every method on one split.

:func:`compare` fits ``nominal``, ``frames``, ``lm``, the three error-compensation baselines
(``svr``, ``bp``, ``elman``, and the GP ``gp``, of :mod:`armcal.experiments.baselines`) and the three network methods
(``hybrid``, ``coupled``, ``dnn``) on the same training data and scores them all on the same
test poses with the paper's metrics (eq. 8, 9: position error mm, orientation error deg).

The split (a seeded 70 / 15 / 15 of one file, or 85 / 15 of the training file plus a separate
test file):

* the calibrators get train + validation, arranged by :func:`armcal.data.splits.calibration_split` so that the
  validation rows they hold out for early stopping are exactly the 15 % validation part;
* the baselines learn the pose error of the **LM skeleton** (the ``lm`` model fitted on train +
  validation, robot base frame: ``y = [δp mm, δψ rad]``) on train + validation with their own
  K-fold cross validation; their training time includes that LM fit.

Errors are measured in the measurement (tracker) frame, ``ε_p = ‖P_meas − P_pred‖`` (mm) and
``ε_r = ‖Log(R_meas·R_predᵀ)‖`` (deg); position-only data give ``orientation_deg = None``.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from armcal.errors import ArmcalError
from armcal.learning.gp import GP_METHOD
from armcal.data.measurements import Measurements
from armcal.data.splits import calibration_split, experiment_split

__all__ = [
    "COMPARE_METHODS",
    "BASELINE_METHODS",
    "MethodResult",
    "Comparison",
    "baseline_settings",
    "fast_params",
    "baseline_targets",
    "baseline_predict",
    "compare",
    "results_table",
    "results_frame",
    "write_comparison",
]

COMPARE_METHODS = ("nominal", "frames", "lm", "svr", "bp", "elman", "gp", "hybrid", "coupled", "dnn")
BASELINE_METHODS = ("svr", "bp", "elman", "gp")
_NETWORK_METHODS = ("hybrid", "coupled", "dnn")
_STATS = ("mean", "rmse", "max", "std", "p95")


# --------------------------------------------------------------------------- settings


def baseline_settings(fast: bool = False) -> dict[str, dict]:
    """Constructor keyword arguments of each baseline.

    The default grids are small on purpose (a comparison of 3,640 poses runs in minutes on two
    cores): SVR ``C ∈ {1, 10}`` × ``γ ∈ {0.3, 1}`` × ``ε = 0.05`` per output (standardised
    inputs and outputs; on the LM residuals of 3,640 simulated TX2-90L poses ``C = 100`` cost
    ten times the CPU of ``C = 10`` and fitted no better, ``γ = 1`` beat ``γ ≤ 0.3``), BP / Elman
    ``lr ∈ {1e-3, 3e-3}`` × ``weight decay ∈ {0, 1e-4}``, all 3-fold; GP: the library defaults
    (marginal likelihood, no grid) with the ``gp`` method's search (:data:`armcal.learning.gp.GP_METHOD`:
    the analytic shared-kernel likelihood from three starting length scales on a 1,000-pose
    subset, refined on every pose, the issue's RBF kernel; ``baselines={"gp": GP_EXACT}`` for the
    exact search on every pose). The GP's 95 % radii are not calibrated (``cv_folds = 0``): the
    table scores predictions only, and the radius cross-validation refits every fold.
    ``fast``: one grid point, 2 folds and a few epochs (tests); GP: 15 L-BFGS iterations, no
    radius CV.
    """
    if fast:
        net = {"cv": 2, "grid": {"lr": [3e-3], "weight_decay": [0.0]}, "max_epochs": 8, "patience": 4}
        return {"svr": {"cv": 2, "grid": {"C": [10.0], "gamma": [0.3], "epsilon": [0.05]}}, "bp": dict(net), "elman": dict(net), "gp": {"max_iter": 15, "cv_folds": 0}}
    net = {"cv": 3, "grid": {"lr": [1e-3, 3e-3], "weight_decay": [0.0, 1e-4]}}
    return {
        "svr": {"cv": 3, "grid": {"C": [1.0, 10.0], "gamma": [0.3, 1.0], "epsilon": [0.05]}},
        "bp": dict(net),
        "elman": dict(net),
        "gp": dict(GP_METHOD) | {"cv_folds": 0},  # the table never reads the GP's radii
    }


def fast_params(params: dict | None = None, max_epochs: int = 4) -> dict:
    """Training overrides for quick runs: ``max_epochs`` epochs per stage, stop after 2 bad ones."""
    out = {"max_epochs": int(max_epochs), "patience": 2}
    out.update(params or {})
    return out


# --------------------------------------------------------------------------- baselines on the skeleton


def baseline_targets(geometric, meas: Measurements) -> np.ndarray:
    """Pose error of the skeleton ``geometric`` on ``meas``, robot base frame of each session:
    (N, 6) ``[δp mm, δψ rad]`` (``δp = P_meas − P_t``, ``δψ = Log(R_meas·R_tᵀ)``), or (N, 3)
    ``δp`` for position-only data."""
    from armcal.experiments.baselines import pose_error_targets

    P, R = geometric.to_base(meas.position, meas.rotation, meas.session)
    T = geometric.base_target(meas.q, meas.target).numpy()
    return pose_error_targets(P, R, T[:, :3, 3], T[:, :3, :3] if R is not None else None)


def baseline_predict(geometric, model, meas: Measurements) -> tuple[np.ndarray, np.ndarray | None]:
    """Compensated pose of ``meas``'s joints in the measurement frame: skeleton pose plus the
    baseline's predicted error (base frame), mapped by each row's session base frame.
    Returns (P (N, 3) mm, R (N, 3, 3) or None)."""
    from armcal.experiments.baselines import apply_correction

    T = geometric.base_target(meas.q, meas.target).numpy()
    y = model.predict(meas.q)
    P, R = apply_correction(T[:, :3, 3], T[:, :3, :3] if meas.has_orientation else None, y)
    return geometric.to_tracker(P, R, meas.session)


# --------------------------------------------------------------------------- the comparison


@dataclass
class MethodResult:
    """One row of the comparison: test-set report, per-pose errors and training time."""

    method: str
    report: dict
    train_seconds: float
    position_errors: np.ndarray
    orientation_errors: np.ndarray | None
    history: dict | None = None
    note: str = ""
    details: dict = field(default_factory=dict)

    def row(self) -> dict:
        d = {"method": self.method, "position_mm": self.report["position_mm"], "orientation_deg": self.report["orientation_deg"], "train_seconds": float(self.train_seconds)}
        if self.note:
            d["note"] = self.note
        if self.details:
            d.update(self.details)
        return d


@dataclass
class Comparison:
    """The results of :func:`compare`, in method order."""

    results: list[MethodResult]
    n_train: int
    n_val: int
    n_test: int
    seed: int
    robot: str
    orientation: bool
    seconds: float = 0.0

    def __getitem__(self, method: str) -> MethodResult:
        for r in self.results:
            if r.method == method:
                return r
        raise KeyError(method)

    @property
    def methods(self) -> list[str]:
        return [r.method for r in self.results]

    def to_dict(self) -> dict:
        return {
            "rows": [r.row() for r in self.results],
            "n_train": self.n_train,
            "n_val": self.n_val,
            "n_test": self.n_test,
            "seed": self.seed,
            "robot": self.robot,
            "orientation": self.orientation,
            "seconds": self.seconds,
            "notes": "svr, bp, elman and gp compensate the LM skeleton (fitted on train + validation); their train_seconds include that LM fit",
        }


def _check_methods(methods) -> list[str]:
    methods = list(dict.fromkeys(methods))
    bad = [m for m in methods if m not in COMPARE_METHODS]
    if bad or not methods:
        raise ArmcalError(f"unknown method(s) {', '.join(bad) or '(none given)'}: choose from {', '.join(COMPARE_METHODS)}")
    return methods


def _errors(meas: Measurements, P, R) -> tuple[dict, np.ndarray, np.ndarray | None]:
    from armcal.geometry.metrics import error_report, orientation_errors, position_errors

    rot = R if meas.has_orientation else None
    rep = error_report(meas.position, meas.rotation, P, rot)
    ep = position_errors(meas.position, P)
    er = orientation_errors(meas.rotation, rot) if rot is not None else None
    return rep, ep, er


def compare(
    data: Measurements,
    robot,
    *,
    test: Measurements | None = None,
    methods=COMPARE_METHODS,
    seed: int = 0,
    fast: bool = False,
    preset: str | None = None,
    params: dict | None = None,
    baselines: dict | None = None,
    progress: bool = False,
) -> Comparison:
    """Fit every method on the same split and score it on the same test poses.

    Args:
        data: the campaign (tracker frame); split 70 / 15 / 15 (seeded) unless ``test`` is given,
            then 85 / 15 into train and validation.
        robot: nominal robot (a :class:`~armcal.robot.Robot`, built-in name or robot file).
        test: optional separate test campaign.
        methods: a subset of :data:`COMPARE_METHODS` (the table keeps this order).
        seed: seeds the split, the networks and the baselines.
        fast: tiny training and one-point grids (for tests), see :func:`baseline_settings`.
        preset, params: training preset and overrides of the network methods.
        baselines: per-baseline constructor keyword arguments overriding :func:`baseline_settings`.
        progress: show a tqdm bar over the methods on stderr.
    Returns:
        a :class:`Comparison`.
    """
    from tqdm import tqdm

    from armcal.model.robot import load_robot

    methods = _check_methods(methods)
    t_start = time.perf_counter()
    robot = load_robot(robot)
    train, val, test = experiment_split(data, test, seed)
    fit_data, val_fraction = calibration_split(train, val, seed)
    if fast:
        params = fast_params(params)
    settings = baseline_settings(fast)
    for k, v in (baselines or {}).items():
        settings.setdefault(k, {}).update(v)
    run = _Run(robot, fit_data, test, seed, {"preset": preset, "params": params, "val_fraction": val_fraction}, settings)

    results: list[MethodResult] = []
    bar = tqdm(methods, desc="compare", unit="method", file=sys.stderr, disable=not progress, leave=False)
    for m in bar:
        bar.set_postfix_str(m)
        if m == "dnn" and len(fit_data.sessions) > 1:
            warnings.warn(f"dnn skipped: it has no frames and needs one tracker session, the data have {len(fit_data.sessions)}", stacklevel=2)
            continue
        results.append(run.baseline(m) if m in BASELINE_METHODS else run.calibrator(m))
    bar.close()
    return Comparison(results, train.n, val.n, test.n, int(seed), robot.name, bool(data.has_orientation), time.perf_counter() - t_start)


@dataclass
class _Run:
    """What the methods of one comparison share: robot, data, settings and the LM skeleton."""

    robot: object
    fit_data: Measurements
    test: Measurements
    seed: int
    network_kw: dict
    baseline_kw: dict
    lm_cal: object = None

    def calibrator(self, method: str) -> MethodResult:
        """Fit the calibrator of ``method`` on train + validation and score it on the test part."""
        from armcal.calibrator import Calibrator

        kw = self.network_kw if method in _NETWORK_METHODS else {}
        cal = Calibrator(self.robot, method=method, seed=self.seed, **kw).fit(self.fit_data)
        if method == "lm":
            self.lm_cal = cal
        rep, ep, er = _errors(self.test, *cal.predict(self.test.q, self.test.session, self.test.target))
        details = {"kept": cal.kept_} if method in _NETWORK_METHODS else {}
        return MethodResult(method, rep, cal.fit_seconds_, ep, er, history=cal.history_, details=details)

    def baseline(self, method: str) -> MethodResult:
        """Fit the baseline ``method`` to the LM skeleton's pose errors and score the compensated
        skeleton on the test part; its time includes the LM fit."""
        from armcal.calibrator import Calibrator
        from armcal.experiments.baselines import BASELINES, GPBaseline

        if self.lm_cal is None:
            self.lm_cal = Calibrator(self.robot, method="lm", seed=self.seed).fit(self.fit_data)
        geo = self.lm_cal.geometric_
        y = baseline_targets(geo, self.fit_data)
        model = (BASELINES | {"gp": GPBaseline})[method](seed=self.seed, **self.baseline_kw.get(method, {})).fit(self.fit_data.q, y)
        rep, ep, er = _errors(self.test, *baseline_predict(geo, model, self.test))
        seconds = self.lm_cal.fit_seconds_ + model.fit_seconds_
        return MethodResult(method, rep, seconds, ep, er, note="on the lm skeleton", details={"best_params": model.best_params_})


# --------------------------------------------------------------------------- output


def _fmt(x) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4f}"


def results_table(comparison: Comparison) -> str:
    """The printed table: position (mm) and orientation (deg) mean, max, std, RMSE; train s; a
    footer with the total wall time of the comparison (s)."""
    head = f"{'method':<9}{'pos mean':>10}{'pos max':>10}{'pos std':>10}{'pos rmse':>10}{'ori mean':>10}{'ori max':>10}{'ori std':>10}{'ori rmse':>10}{'train s':>9}"
    lines = [
        f"{comparison.robot}: {comparison.n_train} train / {comparison.n_val} validation / {comparison.n_test} test poses (seed {comparison.seed}) — position mm, orientation deg",
        head,
        "-" * len(head),
    ]
    for r in comparison.results:
        p, o = r.report["position_mm"], r.report["orientation_deg"] or {}
        cells = [p["mean"], p["max"], p["std"], p["rmse"], o.get("mean"), o.get("max"), o.get("std"), o.get("rmse")]
        lines.append(f"{r.method:<9}" + "".join(f"{_fmt(c):>10}" for c in cells) + f"{r.train_seconds:>9.2f}")
    lines.append("-" * len(head))
    lines.append(f"{'total':<9}{'':>80}{comparison.seconds:>9.2f}  (wall time of the whole comparison: fits, searches and scoring)")
    if any(r.method in BASELINE_METHODS for r in comparison.results):
        lines.append("svr, bp, elman, gp compensate the LM skeleton; their train s include the LM fit")
    return "\n".join(lines)


def results_frame(comparison: Comparison) -> pd.DataFrame:
    """One row per method: ``position_<stat>_mm``, ``orientation_<stat>_deg`` (NaN when
    position-only), ``train_seconds``."""
    rows = []
    for r in comparison.results:
        row = {"method": r.method}
        o = r.report["orientation_deg"] or {}
        row.update({f"position_{s}_mm": r.report["position_mm"][s] for s in _STATS})
        row.update({f"orientation_{s}_deg": o.get(s, float("nan")) for s in _STATS})
        row["train_seconds"] = r.train_seconds
        rows.append(row)
    return pd.DataFrame(rows)


def write_comparison(comparison: Comparison, out_dir, *, figures: bool = True) -> list[Path]:
    """Write ``results.json``, ``results.csv`` and the figures (PNG) into ``out_dir``; returns the paths.

    Figures: ``violin_position.png`` / ``violin_orientation.png`` (Fig. 11, every method but
    ``nominal``), ``position_before_after.png`` / ``orientation_before_after.png`` (frames vs
    hybrid; Figs. 7, 8), ``lm_position_before_after.png`` (frames vs lm; Fig. 3),
    ``training_curves_hybrid.png`` (Figs. 13, 14) and ``training_position_ablation.png``
    (hybrid, coupled, dnn position-stage validation curves; Fig. 10).
    """
    import json

    from armcal._io import atomic_path
    from armcal.data.tables import write_table

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    with atomic_path(out / "results.json") as tmp:
        tmp.write_text(json.dumps(comparison.to_dict(), indent=1))
    paths.append(out / "results.json")
    write_table(results_frame(comparison), out / "results.csv")
    paths.append(out / "results.csv")
    if figures:
        paths += _figures(comparison, out)
    return paths


def _figures(c: Comparison, out: Path) -> list[Path]:
    from armcal.experiments import figures as fig

    paths = []
    shown = [r for r in c.results if r.method != "nominal"] or list(c.results)
    paths.append(fig.violin_plot({r.method: r.position_errors for r in shown}, unit="mm", title="Position error on the test set", path=out / "violin_position.png"))
    if c.orientation:
        paths.append(fig.violin_plot({r.method: r.orientation_errors for r in shown}, unit="deg", title="Orientation error on the test set", path=out / "violin_orientation.png"))
    have = set(c.methods)
    pairs = [("frames", "hybrid", ""), ("frames", "lm", "lm_")]
    for before, after, prefix in pairs:
        if before in have and after in have:
            b, a = c[before], c[after]
            paths.append(fig.error_distribution(b.position_errors, a.position_errors, unit="mm", title=f"Position error before ({before}) and after ({after}) calibration", path=out / f"{prefix}position_before_after.png", labels=(before, after)))
            if c.orientation and not prefix:
                paths.append(fig.error_distribution(b.orientation_errors, a.orientation_errors, unit="deg", title=f"Orientation error before ({before}) and after ({after}) calibration", path=out / "orientation_before_after.png", labels=(before, after)))
    if "hybrid" in have and c["hybrid"].history:
        paths.append(fig.training_curves(c["hybrid"].history, out / "training_curves_hybrid.png", title="Hybrid: training and validation loss per stage"))
    hist = {m: c[m].history for m in _NETWORK_METHODS if m in have and c[m].history}
    if hist:
        paths.append(fig.training_curves_comparison(hist, out / "training_position_ablation.png", stage="position"))
    return [Path(p) for p in paths]
