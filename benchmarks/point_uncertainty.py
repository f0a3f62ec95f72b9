"""Weighted (per-point u95) against --ignore-uncertainty fits on a campaign whose per-point
tracker noise varies K-fold (simulate noise_spread=K, u95=True): the mean position error of each
model against the virtual arm's noise-free truth on 500 fresh poses, per seed.

    .venv/bin/python benchmarks/point_uncertainty.py [--n 80] [--spread 5] [--seeds 0 1 2 3 4] [--method lm-all|default]
"""

from __future__ import annotations

import argparse

import numpy as np

from armcal.calibrator import Calibrator
from armcal.simulate import play, sample_joints, simulate

METHODS = {
    "lm-all": dict(method="lm", identification={"joint_errors": "all"}),  # a skeleton that reaches the noise floor
    "lm": dict(method="lm"),
    "gp": dict(method="gp", identification={"joint_errors": "all"}),  # the GP's noise shape on top of that skeleton
    "default": dict(method="hybrid", residual_gp=True, uncertainty=True),  # armcal calibrate's default
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=80)
    ap.add_argument("--spread", type=float, default=5.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--method", choices=tuple(METHODS), default="lm-all")
    args = ap.parse_args()
    ratios = []
    for seed in args.seeds:
        meas, truth = simulate("staubli_tx2_90l", "realistic", args.n, seed=seed, noise_spread=args.spread, u95=True)
        fresh = play(truth, sample_joints(truth.robot, 500, np.random.default_rng([seed, 77])), noise=False)
        err = {}
        for used in (True, False):
            cal = Calibrator("staubli_tx2_90l", seed=0, point_uncertainty=used, **METHODS[args.method]).fit(meas)
            P, _ = cal.predict(fresh.q)
            err[used] = float(np.linalg.norm(P - fresh.position, axis=1).mean())
        ratios.append(err[True] / err[False])
        u = meas.extra["u95_mm"]
        print(f"seed {seed}: u95 {u.min():.3f}-{u.max():.3f} mm; error vs truth weighted {err[True]:.4f} mm, ignored {err[False]:.4f} mm, ratio {ratios[-1]:.3f}", flush=True)
    print(f"{args.method}, n={args.n}, spread {args.spread:g}: ratio weighted/ignored mean {np.mean(ratios):.3f}, median {np.median(ratios):.3f}, "
          f"range {min(ratios):.3f}-{max(ratios):.3f} over {len(ratios)} seeds")


if __name__ == "__main__":
    main()
