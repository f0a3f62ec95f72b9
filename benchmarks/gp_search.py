"""The gp method's search (GP_METHOD: subset, then refined on every pose) against the exact one (GP_EXACT).

    .venv/bin/python benchmarks/gp_search.py --series-c --seeds 0 1 2 [--exact]
    .venv/bin/python benchmarks/gp_search.py --compare-split SIM.csv [--exact]

``--series-c``: ``Calibrator("ur10", method="gp")`` on a random 70/30 split of Series C per seed
(1,941 / 832 poses), the protocol of docs/performance-notes.md's table. ``--compare-split``: the
``gp`` baseline of ``armcal compare`` on its own split of the file (seed 0: the LM skeleton on
train + validation, the GP on its pose errors, the test part scored). Each line: held-out
position / orientation mean and the GP fit's seconds. ``--exact`` uses GP_EXACT.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch

SERIES_C = "/work/shared/data/ipa-robot-accuracy/Series_C/measurements_random_poses.csv"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--series-c", action="store_true")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--compare-split", metavar="CSV")
    ap.add_argument("--exact", action="store_true", help="GP_EXACT instead of GP_METHOD")
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    from armcal.calibrator import Calibrator
    from armcal.data.tables import read_measurements
    from armcal.learning.gp import GP_EXACT, GP_METHOD
    from armcal.geometry.metrics import error_report

    gp = dict(GP_EXACT if args.exact else GP_METHOD)
    name = "GP_EXACT" if args.exact else "GP_METHOD"
    if args.series_c:
        meas = read_measurements(SERIES_C, layout="ipa-series-c")
        for seed in args.seeds:
            train, test = meas.split((0.7, 0.3), seed=seed)
            t0 = time.perf_counter()
            cal = Calibrator("ur10", method="gp", seed=0, gp=gp).fit(train)
            P, R = cal.predict(test.q, test.session, test.target)
            rep = error_report(test.position, test.rotation, P, R if test.has_orientation else None)
            print(f"Series C seed {seed} {name}: position mean {rep['position_mm']['mean']:.5f} mm, fit {time.perf_counter() - t0:.1f} s", flush=True)
    if args.compare_split:
        from armcal.data.splits import calibration_split, experiment_split
        from armcal.experiments.baselines import GPBaseline
        from armcal.experiments.compare import _errors, baseline_predict, baseline_targets
        from armcal.model.robot import load_robot

        data = read_measurements(args.compare_split)
        train, val, test = experiment_split(data, None, 0)
        fit_data, _ = calibration_split(train, val, 0)
        lm = Calibrator(load_robot("staubli_tx2_90l"), method="lm", seed=0).fit(fit_data)
        model = GPBaseline(seed=0, **gp).fit(fit_data.q, baseline_targets(lm.geometric_, fit_data))
        rep, _, _ = _errors(test, *baseline_predict(lm.geometric_, model, test))
        ori = rep["orientation_deg"]["mean"] if rep["orientation_deg"] else float("nan")
        print(f"compare split of {args.compare_split} ({fit_data.n} poses) {name}: position mean {rep['position_mm']['mean']:.5f} mm, orientation {ori:.5f} deg, GP fit {model.fit_seconds_:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
