"""``make demo``: the main job on built-in simulated data of the paper's robot (Staubli TX2-90L).

Runs, with the real command line, what a user would type::

    armcal simulate --robot staubli_tx2_90l --protocol realistic --n 3640 --seed 0 --out DIR/campaign.csv
    (the campaign is split 85 / 15 into DIR/train.csv and DIR/test.csv)
    armcal calibrate DIR/train.csv --robot staubli_tx2_90l --method M --out DIR/model-M   (M = nominal, frames, lm, hybrid)
    armcal evaluate DIR/model-M DIR/test.csv --json

then prints the table (the calibrators hold out 15 % of the whole for validation: 70 / 15 / 15),
the noise floor of the test set (what a perfect model would score), and writes the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
import time
from pathlib import Path


from armcal.cli import main as armcal

METHODS = ("nominal", "frames", "lm", "hybrid")


def _run(argv: list[str], quiet: bool = False) -> str:
    print("$ armcal " + " ".join(argv), flush=True)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = armcal(argv)
    if rc != 0:
        raise SystemExit(f"demo: 'armcal {' '.join(argv)}' failed with status {rc}")
    out = buf.getvalue()
    if not quiet:
        print(out, end="")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m armcal.demo", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="demo-out")
    ap.add_argument("--n", type=int, default=3640, help="poses (the paper's data size)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # --force below replaces only the demo's own earlier outputs (armcal records what it wrote), so make demo runs again
    t0 = time.perf_counter()

    from armcal.data.tables import read_measurements, write_measurements
    from armcal.simulate import load_truth, noise_floor, truth_path_for

    campaign = out / "campaign.csv"
    _run(["simulate", "--robot", "staubli_tx2_90l", "--protocol", "realistic", "--n", str(args.n), "--seed", str(args.seed), "--out", str(campaign), "--force"])
    meas = read_measurements(campaign)
    train, test = meas.split((0.85, 0.15), seed=args.seed)
    write_measurements(train, out / "train.csv")
    write_measurements(test, out / "test.csv")
    print(f"split {meas.n} poses into {train.n} for calibration (of which 15 % of the whole held out for validation) and {test.n} for test")

    reports = {}
    for m in METHODS:
        model = out / f"model-{m}"
        extra = ["--seed", str(args.seed)]
        summary = json.loads(_run(["calibrate", str(out / "train.csv"), "--robot", "staubli_tx2_90l", "--method", m, "--out", str(model), "--json", "--force", *extra], quiet=True))
        rep = json.loads(_run(["evaluate", str(model), str(out / "test.csv"), "--json"], quiet=True))
        rep["train_seconds"] = summary["fit_seconds"]
        rep["kept"] = summary.get("kept")
        reports[m] = rep

    floor = noise_floor(load_truth(truth_path_for(campaign)), test)
    print()
    print(f"Staubli TX2-90L, realistic simulation (seed {args.seed}), test set of {test.n} poses — position mm, orientation deg")
    header = f"{'method':<12}{'pos mean':>10}{'pos rmse':>10}{'pos max':>10}{'pos std':>10}{'ori mean':>10}{'ori rmse':>10}{'ori max':>10}{'train s':>9}"
    print(header)
    print("-" * len(header))
    for m, rep in reports.items():
        p, o = rep["position_mm"], rep["orientation_deg"]
        print(f"{m:<12}{p['mean']:>10.4f}{p['rmse']:>10.4f}{p['max']:>10.4f}{p['std']:>10.4f}{o['mean']:>10.4f}{o['rmse']:>10.4f}{o['max']:>10.4f}{rep['train_seconds']:>9.2f}")
    p, o = floor["position_mm"], floor["orientation_deg"]
    print(f"{'noise floor':<12}{p['mean']:>10.4f}{p['rmse']:>10.4f}{p['max']:>10.4f}{p['std']:>10.4f}{o['mean']:>10.4f}{o['rmse']:>10.4f}{o['max']:>10.4f}{'':>9}")
    (out / "results.json").write_text(json.dumps({"methods": reports, "noise_floor": floor}, indent=1))

    figures = _figures(out, test)
    print()
    print(f"figures: {', '.join(str(f) for f in figures)}")
    print(f"demo finished in {time.perf_counter() - t0:.1f} s; everything is in {out}/")
    return 0


def _figures(out: Path, test) -> list[Path]:
    from armcal.calibrator import load
    from armcal.geometry.metrics import orientation_errors, position_errors

    try:
        from armcal.experiments import figures
    except ImportError:  # figures come with the experiments module
        return []
    errs_p, errs_r = {}, {}
    for m in METHODS:
        cal = load(out / f"model-{m}")
        P, R = cal.predict(test.q, test.session, test.target)
        errs_p[m] = position_errors(test.position, P)
        errs_r[m] = orientation_errors(test.rotation, R)
    paths = [
        figures.violin_plot({k: v for k, v in errs_p.items() if k != "nominal"}, unit="mm", title="Position error on the test set", path=out / "violin_position.png"),
        figures.violin_plot({k: v for k, v in errs_r.items() if k != "nominal"}, unit="deg", title="Orientation error on the test set", path=out / "violin_orientation.png"),
        figures.error_distribution(errs_p["frames"], errs_p["hybrid"], unit="mm", title="Position error before (frames) and after (hybrid)", path=out / "position_before_after.png", labels=("frames", "hybrid")),
        figures.error_distribution(errs_r["frames"], errs_r["hybrid"], unit="deg", title="Orientation error before (frames) and after (hybrid)", path=out / "orientation_before_after.png", labels=("frames", "hybrid")),
    ]
    hist = load(out / "model-hybrid").history_
    if hist:
        paths.append(figures.training_curves(hist, out / "training_curves.png", title="Hybrid: train and validation loss per stage"))
    return [Path(p) for p in paths]


if __name__ == "__main__":
    sys.exit(main())
