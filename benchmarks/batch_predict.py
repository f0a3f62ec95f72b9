"""Batched prediction of a model directory beside the NumPy reference, interleaved in one process.

    .venv/bin/python benchmarks/batch_predict.py MODEL_DIR [--batch 100000] [--rounds 3] [--threads 2] [--radii] [--profile]

Each round times the NumPy reference of ``benchmarks/realtime.py`` (:class:`NumpyForward`: the
hybrid's FK, MLPs and SVD, and the residual stack's GP means written out plainly in NumPy), then
``Calibrator.predict`` and, with ``--radii``, ``predict`` followed by ``pose_uncertainty`` (what
``armcal predict --out`` computes) on the same poses; each ratio is to the reference of its own
round, so both meet the shared machine in the same minute. ``--profile`` prints cProfile's top
entries of one more call of each. Measurements: docs/performance-notes.md.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from realtime import NumpyForward, loadavg  # noqa: E402


def _wall(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="model directory (armcal calibrate's output)")
    ap.add_argument("--batch", type=int, default=100_000, help="poses (default 100000)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads and Calibrator.num_threads (default 2)")
    ap.add_argument("--radii", action="store_true", help="also predict + pose_uncertainty (armcal predict --out)")
    ap.add_argument("--profile", action="store_true", help="cProfile one more call of each")
    args = ap.parse_args(argv)

    from armcal.calibrator import load
    from armcal.simulate import sample_joints

    warnings.filterwarnings("ignore", category=DeprecationWarning)
    cal = load(args.model)
    q = sample_joints(cal.geometric_.robot, args.batch, np.random.default_rng(0))
    ref = NumpyForward(cal)
    torch.set_num_threads(args.threads)
    cal.num_threads = args.threads
    P, _ = cal.predict_base(q[:2000])
    print(f"model {args.model}: {cal.method}" + (f" + residual stack ({len(cal.stack_.skeleton_gp_.position_.X)} GP poses)" if getattr(cal, "stack_", None) is not None else ""))
    print(f"numpy reference vs predict_base: max |ΔP| = {np.abs(ref(q[:2000])[:, :3, 3] - P).max():.2e} mm; {args.batch} poses, {args.threads} threads")
    calls = {"predict": lambda: cal.predict(q)}
    if args.radii:
        calls["predict + pose_uncertainty"] = lambda: (cal.predict(q), cal.pose_uncertainty(q))
    ref(q[:500])
    cal.predict(q[:500])  # warm-up: caches, thread pools
    if args.radii:
        cal.pose_uncertainty(q[:500])
    for r in range(args.rounds):
        t_ref = _wall(lambda: ref(q))
        line = f"round {r + 1}: reference {t_ref:.2f} s ({args.batch / t_ref:,.0f}/s)"
        for name, fn in calls.items():
            t = _wall(fn)
            line += f"; {name} {t:.2f} s, {t / t_ref:.2f}×"
        print(line + f"; load {loadavg()}", flush=True)
    if args.profile:
        for name, fn in [("reference", lambda: ref(q))] + list(calls.items()):
            pr = cProfile.Profile()
            pr.enable()
            fn()
            pr.disable()
            print(f"\n--- profile: {name}")
            pstats.Stats(pr, stream=sys.stdout).sort_stats("tottime").print_stats(12)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
