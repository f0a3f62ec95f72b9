"""ISO 9283 cube test of the virtual Staubli TX2-90L before and after compensation.

Run (about 1–2 minutes on a 2-core CPU with the default hybrid method, most of it training)::

    .venv/bin/python benchmarks/iso9283.py [--n 3640] [--method hybrid] [--cycles 30] [--seed 0] [--threads 1]

What it does:

1. simulates the realistic protocol of the TX2-90L (``--n`` poses, seed ``--seed``) and
   calibrates on it (``--method``, default the calibrator's default, ``hybrid``);
2. plays the ISO 9283 cube test (:func:`armcal.iso9283.cube_test`: a 400 mm cube centred 600 mm
   in front of the shoulder, P1–P5, ``--cycles`` cycles in the order P1→P5) with the nominal
   robot's IK joints (the calibration's base and tool frames) and with the compensated joints;
3. reports AP and RP per pose for both (attained poses mapped into the model's base frame),
   and the means over the five poses.

Target: after compensation AP falls to the level of RP (mean AP_P ≤ mean RP_l).
Position mm, orientation deg.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from armcal.calibrator import Calibrator  # noqa: E402
from armcal.iso9283 import cube_test, format_report, iso9283_report  # noqa: E402
from armcal.model.robot import load_robot  # noqa: E402
from armcal.simulate import simulate  # noqa: E402


def _means(poses: dict) -> dict:
    keys = ("AP_P", "RP_l", "AP_a", "AP_b", "AP_c", "RP_a", "RP_b", "RP_c")
    return {k: float(np.mean([abs(getattr(r, k)) for r in poses.values()])) for k in keys}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3640, help="simulated calibration poses")
    ap.add_argument("--method", default=None, help="calibration method (default: the calibrator's default, hybrid)")
    ap.add_argument("--cycles", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a busy 2-core CPU)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    robot = load_robot("staubli_tx2_90l")
    meas, truth = simulate(robot, "realistic", args.n, seed=args.seed)
    t0 = time.perf_counter()
    kw = {} if args.method is None else {"method": args.method}
    cal = Calibrator(robot, seed=args.seed, **kw).fit(meas)
    print(f"Staubli TX2-90L, realistic simulation, {meas.n} poses (seed {args.seed}); calibrated ({cal.method}) in {time.perf_counter() - t0:.1f} s")
    t1 = time.perf_counter()
    df = cube_test(truth, cal, cycles=args.cycles, seed=args.seed)
    rep = iso9283_report(df, cal.geometric_)
    print(f"cube test: {args.cycles} cycles of P1-P5 per command group, played in {time.perf_counter() - t1:.1f} s\n")
    print(format_report(rep))
    print()
    m = {cmd: _means(p) for cmd, p in rep.items()}
    for cmd, v in m.items():
        print(f"mean over P1-P5, {cmd:<11}: AP_P {v['AP_P']:.4f} mm, RP_l {v['RP_l']:.4f} mm; |AP_a|,|AP_b|,|AP_c| {v['AP_a']:.4f} {v['AP_b']:.4f} {v['AP_c']:.4f} deg; RP_a,b,c {v['RP_a']:.4f} {v['RP_b']:.4f} {v['RP_c']:.4f} deg")
    c = m["compensated"]
    verdict = "met" if c["AP_P"] <= c["RP_l"] else "NOT met"
    print(f"target AP_P <= RP_l after compensation: {verdict} ({c['AP_P']:.4f} vs {c['RP_l']:.4f} mm)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
