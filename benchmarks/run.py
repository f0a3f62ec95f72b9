"""armcal benchmarks: the figures the core and hybrid issues ask for, printed as tables.

    make bench                       # everything (about 10 minutes on 2 cores)
    .venv/bin/python benchmarks/run.py --only core     # geometric identification only
    .venv/bin/python benchmarks/run.py --only hybrid   # hybrid targets only

Figures are also written to ``benchmarks/out/results.json``. Every number depends on the seeds
given here (``--seed``); timings on the machine it runs on — run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from armcal.calibrator import Calibrator
from armcal.data.tables import read_measurements
from armcal.identification.identify import identify
from armcal.geometry.metrics import error_report, reduction_percent
from armcal.model.robot import load_robot
from armcal.simulate import noise_floor, simulate

HERE = Path(__file__).resolve().parent


def series_c() -> Path | None:
    for up in [HERE, *HERE.parents]:
        p = up / "shared" / "data" / "ipa-robot-accuracy" / "Series_C" / "measurements_random_poses.csv"
        if p.is_file():
            return p
    return None


def fmt(rep: dict) -> str:
    p, o = rep["position_mm"], rep.get("orientation_deg")
    s = f"pos mm mean {p['mean']:.4f} rmse {p['rmse']:.4f} max {p['max']:.4f}"
    if o:
        s += f" | ori deg mean {o['mean']:.4f} rmse {o['rmse']:.4f} max {o['max']:.4f}"
    return s


def geometric_rows(name, train, test, robot, results):
    print(f"\n== {name}: {train.n} calibration / {test.n} test poses ==")
    for method, opts in (("frames", None), ("lm", None), ("lm+je", {"joint_errors": "all"})):
        t0 = time.perf_counter()
        res = identify(train, robot, method.split("+")[0], opts)
        dt = time.perf_counter() - t0
        P, R = res.model.pose(test.q, test.session, test.target)
        rep = error_report(test.position, test.rotation, P, R if test.has_orientation else None)
        print(f"{method:<7} {fmt(rep)} | {dt:.2f} s, {res.iterations} it, cond {res.condition_number:.3g}, {res.n_identified} params, {len(res.outliers)} outliers")
        results.setdefault(name, {})[method] = {"test": rep, "seconds": dt, "condition_number": res.condition_number, "iterations": res.iterations}


def core(args, results):
    # the paper's protocol: 8,000 poses, noise-free, lengths +0.5 %, angles +1°
    robot = load_robot("staubli_tx2_90l")
    meas, _ = simulate(robot, "paper", 8000, seed=args.seed)
    train, val, test = meas.split((6 / 8, 1 / 8, 1 / 8), seed=args.seed)
    t0 = time.perf_counter()
    res = identify(train, robot, "lm")
    dt = time.perf_counter() - t0
    P0, R0 = robot.fk(test.q)[:, :3, 3].numpy(), robot.fk(test.q)[:, :3, :3].numpy()
    before = error_report(test.position, test.rotation, P0, R0)
    P, R = res.model.pose(test.q)
    after = error_report(test.position, test.rotation, P, R)
    rp = reduction_percent(before["position_mm"]["mean"], after["position_mm"]["mean"])
    ro = reduction_percent(before["orientation_deg"]["mean"], after["orientation_deg"]["mean"])
    print("== paper protocol (section 3.4), TX2-90L, 8,000 poses 6:1:1 ==")
    print(f"nominal {fmt(before)}")
    print(f"lm      {fmt(after)} | {dt:.2f} s")
    print(f"LM removes {rp:.4f} % of the mean position error and {ro:.4f} % of the orientation error (paper's method: 94.48 % / 97.98 %)")
    results["paper_protocol"] = {"nominal": before, "lm": after, "reduction_position_pct": rp, "reduction_orientation_pct": ro, "seconds": dt}

    meas, truth = simulate(robot, "realistic", 3640, seed=args.seed)
    train, test = meas.split((0.7, 0.3), seed=args.seed)
    geometric_rows("realistic TX2-90L", train, test, robot, results)
    print(f"noise floor {fmt(noise_floor(truth, test))}")
    path = series_c()
    if path is not None:
        sc = read_measurements(path, layout="ipa-series-c")
        train, test = sc.split((0.7, 0.3), seed=args.seed)
        geometric_rows("Series C UR10 (real)", train, test, load_robot("ur10"), results)


def _timed(f, *a) -> float:
    t0 = time.perf_counter()
    f(*a)
    return time.perf_counter() - t0


def _fit(robot, train, **kw):
    t0 = time.perf_counter()
    cal = Calibrator(robot, **kw).fit(train)
    return cal, time.perf_counter() - t0


def hybrid(args, results):
    robot = load_robot("staubli_tx2_90l")
    meas, truth = simulate(robot, "realistic", 3640, seed=args.seed)
    trv, test = meas.split((0.85, 0.15), seed=args.seed)  # the calibrator holds out 15 % of the whole: 70/15/15
    vf = 0.15 / 0.85
    floor = noise_floor(truth, test)
    print("\n== hybrid, realistic TX2-90L, 3,640 poses 70/15/15 ==")
    out = {}
    for label, kw in [
        ("lm", dict(method="lm")),
        ("lm+joint errors", dict(method="lm", identification={"joint_errors": "all"})),
        ("hybrid (default)", dict(method="hybrid")),
        ("hybrid on plain-DH LM", dict(method="hybrid", identification={"joint_errors": "none"})),
        ("hybrid --preset paper", dict(method="hybrid", preset="paper")),
    ]:
        cal, dt = _fit(robot, trv, val_fraction=vf, seed=args.seed, **kw)
        rep = cal.score(test)
        out[label] = {"test": rep, "seconds": dt, "kept": getattr(cal, "kept_", None)}
        print(f"{label:<24} {fmt(rep)} | {dt:.1f} s {cal.kept_ or ''}")
        if label == "hybrid (default)":
            default_cal = cal
    print(f"{'noise floor':<24} {fmt(floor)}")
    r = out["hybrid (default)"]["test"]["position_mm"]["rmse"] / floor["position_mm"]["rmse"]
    print(f"hybrid position RMSE / noise floor = {r:.3f} (target ≤ 1.2)")
    out["noise_floor"] = floor
    results["hybrid_realistic"] = out

    # inference speed (the MLPs cost 566 kFLOP a pose: the floor on a 2-core AVX2 CPU)
    q = np.random.default_rng(0).uniform(-2, 2, size=(100_000, 6))
    inf = {}
    for threads in (1, 2):
        default_cal.num_threads = threads
        default_cal.predict(q[:20000])
        batched = min(_timed(default_cal.predict, q) for _ in range(3))
        one = q[:1]
        for _ in range(20):
            default_cal.predict(one)
        latency = min(_timed(default_cal.predict, one) for _ in range(200))
        print(f"inference, {threads} thread(s): {len(q) / batched:,.0f} poses/s batched (100,000 poses in {batched:.3f} s), one pose {latency * 1e3:.2f} ms")
        inf[threads] = {"poses_per_s": len(q) / batched, "latency_ms": latency * 1e3}
    default_cal.num_threads = 1
    results["inference"] = inf

    # a small campaign and an out-of-region test
    small, _ = simulate(robot, "realistic", 150, seed=args.seed + 1)
    big, truth2 = simulate(robot, "realistic", 1150, seed=args.seed + 1)
    test2 = big.subset(np.arange(150, 1150))
    print("\n== 150-pose campaign (test on 1,000 other poses of the same arm) ==")
    small = big.subset(np.arange(150))
    row = {}
    for label, kw in [("lm", dict(method="lm")), ("hybrid", dict(method="hybrid"))]:
        cal, dt = _fit(robot, small, seed=args.seed, **kw)
        rep = cal.score(test2)
        row[label] = {"test": rep, "seconds": dt, "kept": cal.kept_}
        print(f"{label:<8} {fmt(rep)} | {dt:.1f} s {cal.kept_ or ''}")
    results["small_campaign"] = row

    print("\n== out of region: train where q1 < 0, test where q1 > 0 ==")
    inside, outside = meas.subset(meas.q[:, 0] < 0), meas.subset(meas.q[:, 0] > 0)
    row = {}
    for label, kw in [("lm", dict(method="lm")), ("hybrid", dict(method="hybrid"))]:
        cal, dt = _fit(robot, inside, seed=args.seed, **kw)
        rep = cal.score(outside)
        row[label] = {"test": rep, "seconds": dt, "kept": cal.kept_}
        print(f"{label:<8} {fmt(rep)} | {dt:.1f} s {cal.kept_ or ''}")
    results["out_of_region"] = row

    path = series_c()
    if path is not None:
        sc = read_measurements(path, layout="ipa-series-c")
        train, test = sc.split((0.7, 0.3), seed=args.seed)
        print(f"\n== Series C UR10 (real), random 70/30: {train.n} / {test.n} ==")
        row = {}
        for label, kw in [("frames", dict(method="frames")), ("lm", dict(method="lm")), ("hybrid", dict(method="hybrid"))]:
            cal, dt = _fit("ur10", train, seed=args.seed, **kw)
            rep = cal.score(test)
            row[label] = {"test": rep, "seconds": dt, "kept": cal.kept_, "joint_errors": getattr(cal, "joint_error_choice_", None)}
            print(f"{label:<8} {fmt(rep)} | {dt:.1f} s {cal.kept_ or ''}")
        results["series_c"] = row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("core", "hybrid"), default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(HERE / "out" / "results.json"))
    args = ap.parse_args(argv)
    print(f"armcal benchmarks on {os.cpu_count()} CPUs, torch {torch.__version__}, {torch.get_num_threads()} threads")
    results: dict = {}
    if args.only in (None, "core"):
        core(args, results)
    if args.only in (None, "hybrid"):
        hybrid(args, results)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"\nwritten {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
