"""Does 1 % of gross outliers in the training data spoil hybrid? Realistic virtual TX2-90L.

    .venv/bin/python benchmarks/outliers.py               # 3,640 poses, seed 0
    .venv/bin/python benchmarks/outliers.py --n 1000 --seeds 0 1

``simulate(load_robot("staubli_tx2_90l"), "realistic", N, seed)``; 30 % of the poses are held out
clean. In a copy of the other 70 %, 1 % of the rows get a tracker beam-break error: 0.2–5 mm
(uniform) added to the position in a random direction. ``hybrid`` is fitted on the clean and on
the corrupted training rows and scored on the same clean held-out poses. The claim checked:
held-out RMSE (corrupted) ≤ 1.10 × held-out RMSE (clean). The LM rejects the outliers it flags,
and the network stage drops those rows and any beyond 8 robust sigmas of the skeleton residual.

Measured (2026-12-16, shared 2-core CPU, 3,640 poses, seed 0; 2,548 training rows, 25 corrupted):

    seed  clean mm  1 % outliers mm  ratio  rejected  corrupted caught
       0    0.0327           0.0331  1.012        21       21 of 25

(all 21 flagged by the LM, displaced 1.29 mm and more; the 4 kept were displaced 0.56–0.88 mm,
within 8 robust sigmas of the skeleton residual, and cost 1 % of held-out RMSE.)
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np

from armcal import Calibrator
from armcal.model.robot import load_robot
from armcal.simulate import simulate

SHARE = 0.01
RANGE_MM = (0.2, 5.0)


def corrupt(train, seed: int):
    """A copy of ``train`` with SHARE of its rows moved 0.2–5 mm in a random direction; and those rows."""
    rng = np.random.default_rng(10_000 + seed)
    rows = np.sort(rng.choice(train.n, size=max(1, round(SHARE * train.n)), replace=False))
    d = rng.normal(size=(len(rows), 3))
    d *= rng.uniform(*RANGE_MM, size=(len(rows), 1)) / np.linalg.norm(d, axis=1, keepdims=True)
    bad = train.subset(np.arange(train.n))
    bad.position = bad.position.copy()
    bad.position[rows] += d
    return bad, rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3640)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    args = ap.parse_args()
    ok = True
    print(f"{'seed':>4} {'clean mm':>9} {'1 % outliers mm':>16} {'ratio':>6} {'rejected':>9} {'corrupted caught':>17}")
    for seed in args.seeds:
        meas, _ = simulate(load_robot("staubli_tx2_90l"), "realistic", args.n, seed=seed)
        train, test = meas.split((0.7, 0.3), seed=seed)
        bad, rows = corrupt(train, seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            clean = Calibrator("staubli_tx2_90l", seed=seed).fit(train)
            dirty = Calibrator("staubli_tx2_90l", seed=seed).fit(bad)
        a, b = clean.score(test)["position_mm"]["rmse"], dirty.score(test)["position_mm"]["rmse"]
        caught = len(set(rows.tolist()) & set(dirty.rejected_rows_))
        ok &= b <= 1.10 * a
        print(f"{seed:4d} {a:9.4f} {b:16.4f} {b / a:6.3f} {len(dirty.rejected_rows_):9d} {caught:>8d} of {len(rows)}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
