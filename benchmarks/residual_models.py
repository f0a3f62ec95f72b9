"""Which residual model should armcal's default use? GP residual candidates on real UR10 data.

    .venv/bin/python benchmarks/residual_models.py --seeds 0 1 2          # the default candidates
    .venv/bin/python benchmarks/residual_models.py --only lm gp_lm gpi_lm
    .venv/bin/python benchmarks/residual_models.py --campaigns            # 50 / 100 / 200 training poses
    .venv/bin/python benchmarks/residual_models.py --sim                  # realistic simulation check
    .venv/bin/python benchmarks/residual_models.py --out-of-region        # train q1 < 0, test q1 > 0

Series C (IPA, UR10, random poses), a random 70/30 split per seed (1,941 / 832 poses). Every
candidate is fitted on the 70 % and scored on the 30 %: position error (mm) mean / RMSE / max,
orientation (deg) likewise, the share of held-out poses inside the model's 95 % radius
(``cov``), and the fit time (s) on this machine. Candidates (``--only``):

* ``frames`` — base and tool frames only (the uncalibrated figure).
* ``lm`` — ``Calibrator("ur10", method="lm")``: the skeleton alone.
* ``svr``, ``bp``, ``elman`` — the paper's baselines, ``gp`` — the GP baseline, each on the LM
  skeleton with ``armcal compare``'s settings (:func:`armcal.experiments.compare.baseline_settings`).
* ``hybrid`` — ``Calibrator("ur10")``: the paper's method (LM + residual networks).
* ``default`` — ``armcal calibrate``'s default, ``Calibrator("ur10", residual_gp=True,
  uncertainty=True)``: hybrid plus the residual stack (:mod:`armcal.learning.stack`).
* ``gp_lm`` — the issue's baseline: GP (GPyTorch marginal likelihood, one kernel shared by the
  three outputs of each part) on the LM residuals.
* ``gpi_lm`` — the same with independent kernels, one per output.
* ``gp_lmje`` / ``gpi_lmje`` — the GPs on the LM + joint-errors (``"all"``) skeleton.
* ``ens`` — the mean of hybrid's and ``gp_lm``'s corrected poses (rotations: the mean of the
  two rotation vectors relative to the LM skeleton); the GP's radius.
* ``gp_lm_enc`` — ``gp_lm`` on the paper's 90-feature encoding.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import torch

from armcal.calibrator import Calibrator
from armcal.data.tables import read_measurements
from armcal.geometry.rotations import rotation_error, so3_exp
from armcal.learning.gp import ResidualGP

SERIES_C = "/work/shared/data/ipa-robot-accuracy/Series_C/measurements_random_poses.csv"
CANDIDATES = ("frames", "lm", "svr", "bp", "elman", "gp", "hybrid", "default", "gp_lm", "gpi_lm", "gp_lmje", "gpi_lmje", "ens", "gp_lm_enc")
DEFAULT = ("frames", "lm", "svr", "bp", "elman", "gp", "hybrid", "default")


class _Radius:
    """A calibrator's 95 % radii in the ResidualGP interface (``radius95(q)``)."""

    def __init__(self, cal):
        self.cal = cal

    def radius95(self, q):
        u = self.cal.pose_uncertainty(q)
        return u["pos_r95_mm"], u["rot_r95_deg"]


def _baseline(name, train, seed, robot):
    """A paper baseline (svr, bp, elman) or the gp baseline, as ``armcal compare`` runs it (its
    settings, :func:`baseline_settings`), on the LM skeleton: (predictor, skeleton, radius model)."""
    from armcal.experiments.baselines import BASELINES, GPBaseline
    from armcal.experiments.compare import baseline_settings, baseline_targets

    lm = Calibrator(robot, method="lm", seed=seed).fit(train)
    y = baseline_targets(lm.geometric_, train)
    model = (BASELINES | {"gp": GPBaseline})[name](seed=seed, **baseline_settings()[name]).fit(train.q, y)
    skeleton = _skeleton_predict(lm)

    def f(q, target):
        Pt, Rt = skeleton(q, target)
        d = model.predict(q)
        return Pt + d[:, :3], so3_exp(torch.as_tensor(d[:, 3:6])).numpy() @ Rt

    return f, lm, getattr(model, "gp_", None)


def base_residuals(predict_base, geo, meas) -> tuple[np.ndarray, np.ndarray | None]:
    """Measured minus predicted pose in the robot base frame: dP (N, 3) mm, dpsi (N, 3) rad."""
    P, R = geo.to_base(meas.position, meas.rotation, meas.session)
    Pt, Rt = predict_base(meas.q, meas.target)
    dpsi = None if R is None else rotation_error(torch.as_tensor(R), torch.as_tensor(Rt)).numpy()
    return P - Pt, dpsi


def _skeleton_predict(cal):
    def f(q, target):
        with torch.inference_mode():
            T = cal.geometric_.base_target(q, target).numpy()
        return T[:, :3, 3], T[:, :3, :3]

    return f


def _gp_predict(skeleton, gp):
    """Base-frame pose of the skeleton corrected by the GP: P_t + ΔP, Exp(δψ)·R_t."""

    def f(q, target):
        Pt, Rt = skeleton(q, target)
        mP, mpsi = gp.predict(q)
        return Pt + mP, so3_exp(torch.as_tensor(mpsi)).numpy() @ Rt

    return f


def _mean_predict(skeleton, a, b):
    """The mean of two corrected poses: positions averaged, rotations by the mean of their
    rotation vectors relative to the skeleton."""

    def f(q, target):
        Pt, Rt = skeleton(q, target)
        (Pa, Ra), (Pb, Rb) = a(q, target), b(q, target)
        psi = 0.5 * (rotation_error(torch.as_tensor(Ra), torch.as_tensor(Rt)) + rotation_error(torch.as_tensor(Rb), torch.as_tensor(Rt)))
        return 0.5 * (Pa + Pb), so3_exp(psi).numpy() @ Rt

    return f


def _row(name, eP, eR, rP, rR, seconds) -> dict:
    row = {"model": name, "pos_mean": eP.mean(), "pos_rmse": np.sqrt((eP**2).mean()), "pos_max": eP.max(), "rot_mean": eR.mean(), "rot_rmse": np.sqrt((eR**2).mean()), "rot_max": eR.max(), "fit_s": seconds}
    row["pos_cov"] = np.nan if rP is None else float((eP <= rP).mean())
    row["rot_cov"] = np.nan if rR is None else float((eR <= rR).mean())
    row["pos_r95_med"] = np.nan if rP is None else float(np.median(rP))
    return row


def fit_candidate(name: str, train, seed: int, robot="ur10", cache=None):
    """Fit candidate ``name``: (base-frame predictor (q, target) -> (P mm, R), skeleton, GP or
    None, fit seconds). ``cache`` (a dict) shares the hybrid and gp_lm fits with ``ens``."""
    cache = {} if cache is None else cache
    if name == "ens":
        (ph, _, _, th), (pg, geo, gp, tg) = (fit_candidate(n, train, seed, robot, cache) for n in ("hybrid", "gp_lm"))
        return _mean_predict(_skeleton_predict(geo), ph, pg), geo, gp, th + tg
    if name in cache:
        return cache[name]
    t0 = time.perf_counter()
    if name == "hybrid":  # the paper's method, as Calibrator() fits it
        cal = Calibrator(robot, seed=seed).fit(train)
        out = (cal.predict_base, cal, None)
    elif name == "default":  # armcal calibrate's default: hybrid + the residual stack
        cal = Calibrator(robot, seed=seed, uncertainty=True, residual_gp=True).fit(train)
        out = (cal.predict_base, cal, _Radius(cal))
    elif name in ("svr", "bp", "elman", "gp"):
        out = _baseline(name, train, seed, robot)
    elif name == "frames":
        cal = Calibrator(robot, method="frames", seed=seed).fit(train)
        out = (_skeleton_predict(cal), cal, None)
    else:
        skeleton = {"method": "lm"} | ({"identification": {"joint_errors": "all"}} if "lmje" in name else {})
        cal = Calibrator(robot, seed=seed, **skeleton).fit(train)
        predict, gp = _skeleton_predict(cal), None
        if name.startswith("gp"):
            dP, dpsi = base_residuals(predict, cal.geometric_, train)
            kernels = "independent" if name.startswith("gpi_") else "shared"
            gp = ResidualGP(features="encoded" if name.endswith("_enc") else "sincos", kernels=kernels, seed=seed).fit(train.q, dP, dpsi)
            predict = _gp_predict(predict, gp)
        out = (predict, cal, gp)
    cache[name] = (out[0], out[1].geometric_, out[2], time.perf_counter() - t0)
    return cache[name]


def evaluate(name: str, train, test, seed: int, robot="ur10", extra_tests=(), cache=None) -> dict | list[dict]:
    """Fit candidate ``name`` on ``train`` and score it on ``test`` (base frame, mm / deg); with
    ``extra_tests``, a list of rows: ``test`` first, then each extra test set, one fit."""
    predict, geo, gp, seconds = fit_candidate(name, train, seed, robot, cache)
    rows = []
    for part in (test, *extra_tests):
        dP, dpsi = base_residuals(predict, geo, part)
        rP, rR = (None, None) if gp is None else gp.radius95(part.q)
        eR = np.full(part.n, np.nan) if dpsi is None else np.degrees(np.linalg.norm(dpsi, axis=1))
        rows.append(_row(name, np.linalg.norm(dP, axis=1), eR, rP, rR, seconds))
    return rows if extra_tests else rows[0]


def print_table(rows: list[dict], title: str):
    print(f"\n{title}")
    cols = ("pos_mean", "pos_rmse", "pos_max", "pos_cov", "pos_r95_med", "rot_mean", "rot_rmse", "rot_max", "rot_cov", "fit_s")
    print(f"{'model':<12}" + "".join(f"{c:>18}" for c in cols))
    for name in dict.fromkeys(r["model"] for r in rows):
        rs = [r for r in rows if r["model"] == name]
        cells = []
        for c in cols:
            v = np.array([r[c] for r in rs], dtype=float)
            cells.append(f"{v.mean():>10.4f} ± {v.std():<5.3f}" if len(v) > 1 else f"{v.mean():>18.4f}")
        print(f"{name:<12}" + "".join(cells))
    sys.stdout.flush()


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=CANDIDATES, default=list(DEFAULT))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--data", default=SERIES_C)
    ap.add_argument("--campaigns", action="store_true", help="50 / 100 / 200 training poses, the same 832 test poses")
    ap.add_argument("--sim", action="store_true", help="realistic simulation (staubli_tx2_90l, 3640 poses, 70/30) against its noise floor")
    ap.add_argument("--out-of-region", action="store_true", help="train q1 < 0, test q1 > 0: r95 out of region against in region")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    meas = read_measurements(args.data, layout="ipa-series-c")
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if args.sim:
        return simulation(args.only, args.seeds[0])
    if args.out_of_region:
        return out_of_region(meas, args.only)
    rows, caches = [], {}
    for seed in args.seeds:
        train, test = meas.split((0.7, 0.3), seed=seed)
        sizes = (50, 100, 200) if args.campaigns else (None,)
        for size, name in [(k, c) for k in sizes for c in args.only]:
            part = train if size is None else train.subset(np.sort(np.random.default_rng(seed).permutation(train.n)[:size]))
            cache = caches.setdefault((seed, size), {})
            rows.append(evaluate(name, part, test, seed, cache=cache) | ({} if size is None else {"model": f"{name}@{size}"}))
            print(f"seed {seed} {name}: " + ", ".join(f"{k} {v:.4f}" for k, v in rows[-1].items() if k != "model"), flush=True)
    print_table(rows, f"Series C random 70/30, seeds {args.seeds} (mm / deg; cov = share inside the 95 % radius)")
    print(f"load average at end: {os.getloadavg()[0]:.1f}")


def simulation(names, seed: int):
    """The candidates on the realistic simulation: position RMSE against the noise floor."""
    from armcal.model.robot import load_robot
    from armcal.simulate import noise_floor, simulate

    meas, truth = simulate(load_robot("staubli_tx2_90l"), "realistic", 3640, seed=seed)
    train, test = meas.split((0.7, 0.3), seed=seed)
    floor = noise_floor(truth, test)
    cache = {}
    rows = [evaluate(name, train, test, seed, robot="staubli_tx2_90l", cache=cache) for name in names]
    print_table(rows, f"realistic simulation, staubli_tx2_90l, 70/30 of 3640, seed {seed}")
    rmse = floor["position_mm"]["rmse"]
    for r in rows:
        print(f"{r['model']:<12} position RMSE / noise floor = {r['pos_rmse']:.4f} / {rmse:.4f} = {r['pos_rmse'] / rmse:.3f}")


def out_of_region(meas, names):
    """Train on q1 < 0, test on q1 > 0 (out of region) and on held-out q1 < 0 poses (in region);
    where q1 keeps one sign (Series C: all q1 < 0) the split is at q1's median instead."""
    cut = 0.0 if np.any(meas.q[:, 0] > 0) and np.any(meas.q[:, 0] < 0) else float(np.median(meas.q[:, 0]))  # Series C: q1 < 0 everywhere
    inside = np.flatnonzero(meas.q[:, 0] < cut)
    rng = np.random.default_rng(0).permutation(inside)
    train, test_in = meas.subset(np.sort(rng[: int(0.7 * len(rng))])), meas.subset(np.sort(rng[int(0.7 * len(rng)) :]))
    test_out = meas.subset(np.flatnonzero(meas.q[:, 0] > cut))
    print(f"q1 from {np.degrees(meas.q[:, 0].min()):.1f} to {np.degrees(meas.q[:, 0].max()):.1f} deg, split at {np.degrees(cut):.1f} deg: train {train.n} (q1 below), in-region test {test_in.n}, out-of-region test {test_out.n}")
    for name in [n for n in names if "gp" in n or n == "default"]:
        a, b = evaluate(name, train, test_in, 0, extra_tests=(test_out,))
        print(f"{name:<12} in: mean {a['pos_mean']:.4f} cov {a['pos_cov']:.3f} r95 median {a['pos_r95_med']:.4f} | out: mean {b['pos_mean']:.4f} cov {b['pos_cov']:.3f} r95 median {b['pos_r95_med']:.4f} | ratio {b['pos_r95_med'] / a['pos_r95_med']:.2f}", flush=True)


if __name__ == "__main__":
    main()
