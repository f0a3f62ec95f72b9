"""One-target (or batch) compensation time of several armcal source trees, measured alternately.

    .venv/bin/python benchmarks/ab_compensate.py MODEL_DIR NAME=SRC [NAME=SRC ...] [--rounds 12] [--batch 0] [--core 0]

Each ``NAME=SRC`` is a label and the ``src`` directory of an armcal checkout (``git worktree add
/tmp/r2 ce4116b`` gives ``r2=/tmp/r2/src``; an empty SRC is this checkout). One worker process per
tree loads MODEL_DIR (``armcal calibrate`` writes one; ``--fit`` writes ``benchmarks/realtime.py``'s
default model there, ``--joint-errors all`` the one ``armcal calibrate`` keeps on an arm with gear
errors) and, on each request, compensates the 30 single targets of ``benchmarks/realtime.py``'s
sampling (no start joints, tracker frame, one torch thread) or, with ``--batch N``, its N targets
at once, and reports the best and median call. The workers take turns block by block, pinned to
one core, so every tree meets the same machine: on the shared 2-core machine one-target times
moved by 2× within minutes, and runs minutes apart could not tell that from a 20 % change. The
first tree is the yardstick: the ratios are to it. Measured: ``benchmarks/realtime.py``'s fifth round.

Printed per tree: the best call over all blocks, the 2nd decile of the blocks' bests, the median of
the blocks' medians, and (for every tree after the first) the ratio of the bests, the median of the
per-round ratios of the blocks' bests, and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()


def worker(model: str, batch: int) -> None:
    import warnings

    import torch

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    from armcal.calibrator import load
    from armcal.compensate import compensate_poses
    from armcal.data.targets import Targets
    from armcal.simulate import sample_joints

    cal = load(model)
    cal.num_threads = 1
    robot = cal.geometric_.robot
    rng = np.random.default_rng(0)  # benchmarks/realtime.py's draws: one pose, the batch, then the targets
    sample_joints(robot, 1, rng)
    sample_joints(robot, 100_000, rng)
    q = sample_joints(robot, batch or 30, rng)
    P, R = cal.predict(q)
    jobs = [Targets(P, R)] if batch else [Targets(P[i : i + 1], R[i : i + 1]) for i in range(len(P))]
    for t in jobs:  # warm-up
        compensate_poses(cal, t)
    print("ready", flush=True)
    for _ in sys.stdin:
        ts = []
        for t in jobs:
            t0 = time.perf_counter()
            compensate_poses(cal, t)
            ts.append(time.perf_counter() - t0)
        print(min(ts), float(np.median(ts)), flush=True)


def fit(path: str, joint_errors: str) -> None:
    sys.path.insert(0, str(HERE.parent))
    from realtime import _model

    _model(None, joint_errors=joint_errors).save(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", help="model directory")
    ap.add_argument("trees", nargs="*", help="NAME=SRC: a label and an armcal src directory (empty: this checkout)")
    ap.add_argument("--rounds", type=int, default=12, help="blocks per tree (default 12)")
    ap.add_argument("--batch", type=int, default=0, help="targets per call (default 0: the 30 single targets)")
    ap.add_argument("--core", default="0", help="the CPU the workers share (default 0)")
    ap.add_argument("--fit", action="store_true", help="fit benchmarks/realtime.py's default model into MODEL and stop")
    ap.add_argument("--joint-errors", default="none", choices=("none", "harmonics", "gravity", "all"), help="with --fit: the model's joint-error model (default none)")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        worker(args.model, args.batch)
        return 0
    if args.fit:
        fit(args.model, args.joint_errors)
        return 0
    if not args.trees:
        ap.error("name at least one tree: NAME=SRC")
    procs = {}
    for spec in args.trees:
        name, _, src = spec.partition("=")
        env = dict(os.environ)
        if src:
            env["PYTHONPATH"] = src
        cmd = ["taskset", "-c", args.core, sys.executable, str(HERE), args.model, "--worker", "--batch", str(args.batch)]
        p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        if p.stdout.readline().strip() != "ready":
            raise SystemExit(f"{name}: the worker did not start (is {src or 'this checkout'} an armcal src directory?)")
        procs[name] = (p, [], [])
    for r in range(args.rounds):
        names = list(procs) if r % 2 == 0 else list(procs)[::-1]  # alternate who goes first
        for name in names:
            p, bests, medians = procs[name]
            p.stdin.write("go\n")
            p.stdin.flush()
            b, m = map(float, p.stdout.readline().split())
            bests.append(b)
            medians.append(m)
    base = None
    for name, (p, bests, medians) in procs.items():
        p.stdin.close()
        p.wait()
        b, m = np.array(bests) * 1e3, np.array(medians) * 1e3
        line = f"{name:8s} best {b.min():.2f} ms, 2nd decile of block bests {np.percentile(b, 20):.2f} ms, median of block medians {np.median(m):.2f} ms"
        if base is None:
            base = (b, m, name)
        else:
            line += (f"  | to {base[2]}: best {b.min() / base[0].min():.3f}, per-round {np.median(b / base[0]):.3f}, "
                     f"medians {np.median(m) / np.median(base[1]):.3f}")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
