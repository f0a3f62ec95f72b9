"""The UR5e calibrated from its URDF and from its DH table on the same realistic simulation.

Simulates the built-in ``ur5e`` (realistic protocol), splits it, and runs ``armcal calibrate``
(the default, and ``--method lm``) with ``--robot ur5e`` and with ``--robot ur5e.urdf`` (written
from ur_description, tests/ur5e_urdf.py); prints the held-out position / orientation RMS of each.

    .venv/bin/python benchmarks/urdf_vs_dh.py [--n 1000] [--seed 1] [--out /tmp/urdf_vs_dh]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ur5e_urdf import ur5e_urdf  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="/tmp/urdf_vs_dh")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "ur5e.urdf").write_text(ur5e_urdf())
    armcal = [sys.executable, "-m", "armcal"]
    run = lambda *a: subprocess.run([*armcal, *a, "--force"], cwd=out, check=True, capture_output=True, text=True).stdout  # noqa: E731
    run("simulate", "--robot", "ur5e", "--protocol", "realistic", "--n", str(args.n), "--seed", str(args.seed), "--out", "sim.csv")
    run("split", "sim.csv", "--test", "0.25", "--out-train", "train.csv", "--out-test", "test.csv")
    rows = {}
    for method in ("default", "lm"):
        for robot in ("ur5e", "ur5e.urdf"):
            extra = [] if method == "default" else ["--method", method]
            doc = json.loads(run("calibrate", "train.csv", "--robot", robot, *extra, "--test", "test.csv", "--out", f"m_{method}_{robot}", "--json"))
            after = doc["heldout"]["after"]
            rows[(method, robot)] = after["position_mm"]["rmse"]
            print(f"{method:8} {robot:10} held-out position RMS {after['position_mm']['rmse']:.4f} mm, orientation RMS {after['orientation_deg']['rmse']:.4f} deg "
                  f"({doc['identification']['n_identified']} parameters identified, {doc['fit_seconds']:.1f} s)")
    for method in ("default", "lm"):
        print(f"{method}: URDF / DH held-out position RMS = {rows[(method, 'ur5e.urdf')] / rows[(method, 'ur5e')]:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
