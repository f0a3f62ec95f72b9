"""Where ``armcal plan`` spends its time, and the exchange's kept products against recomputing.

    .venv/bin/python benchmarks/plan_speed.py [--robot staubli_tx2_90l] [--n 60] [--rounds 3]

Builds the candidate blocks of :func:`armcal.identification.design.plan_poses` for ``--n`` poses
(the default settings: I-criterion, 3,000 candidates, and the joint errors ``all``, which ``auto`` chooses for 60 poses), then
times in this process, alternating, the greedy start and the Fedorov exchange with the gains of
each try from the products kept for the current design (``exchange(kept=True)``, what ``plan``
runs) and recomputed from the design less the pose (``kept=False``, the reference). Prints the
seconds of each round, their ratio, and whether the two exchanges chose the same poses.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from armcal.identification import design as d
from armcal.model.robot import load_robot


def blocks(robot, settings: d.PlanSettings):
    """The scaled candidate blocks (N, k, P) and W of ``plan_poses`` for a new campaign (same steps)."""
    rng = np.random.default_rng([settings.seed, 1])
    pool, _ = d._pool(robot, settings, None, rng)
    A, names = d.design_blocks(robot, pool, settings)
    free, _ = d._identifiable(A, names)
    A = A[:, :, free]
    A = A / np.sqrt((A**2).sum(axis=(0, 1)) / len(A))
    return A, d.use_information(A)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="staubli_tx2_90l")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    settings = d.PlanSettings(joint_errors="all")
    A, W = blocks(load_robot(args.robot), settings)
    torch.set_num_threads(1)  # as plan_poses runs them
    threadpool_limits(1)
    print(f"{args.robot}: {A.shape[0]} candidates, {A.shape[1]} rows, {A.shape[2]} parameters; {args.n} poses, criterion {settings.criterion}")
    for r in range(args.rounds):
        t = time.perf_counter()
        start = d.greedy(A, args.n, None, settings.criterion, W)
        t_greedy = time.perf_counter() - t
        t = time.perf_counter()
        kept, hist = d.exchange(A, start, None, settings.max_passes, settings.criterion, W, kept=True)
        t_kept = time.perf_counter() - t
        t = time.perf_counter()
        fresh, _ = d.exchange(A, start, None, settings.max_passes, settings.criterion, W, kept=False)
        t_fresh = time.perf_counter() - t
        print(f"round {r + 1}: greedy {t_greedy:.2f} s; exchange {len(hist) - 1} passes: kept {t_kept:.2f} s, recomputed {t_fresh:.2f} s = {t_fresh / t_kept:.2f}x; same poses: {kept == fresh}")


if __name__ == "__main__":
    main()
