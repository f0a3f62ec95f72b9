"""The ``armcal`` command line: parses arguments and calls the library, nothing more.

Bad input (an :class:`armcal.errors.ArmcalError`) is printed as one line on stderr with exit
status 2; data warnings are printed as ``armcal: warning: …`` lines.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from ._version import __version__
from .errors import ArmcalError

__all__ = ["main", "build_parser"]


# ----------------------------------------------------------------------------------------------
# Shared helpers


def _read(args, path=None):
    from .data import read_measurements

    return read_measurements(path or args.data, joint_units=args.joint_units, layout=args.layout)


def _data_opts(p: argparse.ArgumentParser) -> None:
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help="unit of the q1…q6 columns (default deg)")
    p.add_argument("--layout", default=None, help="column mapping of a foreign file: a built-in layout name (e.g. ipa-series-c) or a layout TOML")


def _progress(args):
    if not getattr(args, "progress", False) and not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bars = {}

    def cb(stage, epoch, total):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, file=sys.stderr, leave=False, unit="epoch")
        bar.n = epoch
        bar.refresh()
        if epoch >= total:
            bar.close()

    cb.close = lambda: [b.close() for b in bars.values()]
    return cb


def _fmt_report(rep: dict, label: str = "") -> str:
    p = rep["position_mm"]
    line = f"{label:<10} n={rep['n']:<6} position mm: mean {p['mean']:.4f} rmse {p['rmse']:.4f} max {p['max']:.4f} std {p['std']:.4f} p95 {p['p95']:.4f}"
    o = rep.get("orientation_deg")
    if o:
        line += f" | orientation deg: mean {o['mean']:.4f} rmse {o['rmse']:.4f} max {o['max']:.4f} std {o['std']:.4f} p95 {o['p95']:.4f}"
    return line


def _load_params(path):
    if path is None:
        return None
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ArmcalError(f"--params {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArmcalError(f"--params {path}: not a JSON file of hyper-parameters ({exc})") from None
    if isinstance(doc, dict) and "params" in doc and isinstance(doc["params"], dict):
        doc = doc["params"]
    if not isinstance(doc, dict):
        raise ArmcalError(f"--params {path}: expected a JSON object of hyper-parameters, found {type(doc).__name__}")
    return doc


# ----------------------------------------------------------------------------------------------
# Commands


def cmd_robots(args) -> int:
    from .robot import builtin_robots, load_robot, robot_table

    if args.action == "show":
        if not args.name:
            raise ArmcalError("robots show needs a robot: a built-in name, a robot file or a model directory")
        print(robot_table(load_robot(args.name)))
        return 0
    for name in builtin_robots():
        r = load_robot(name)
        print(f"{name:<18} {r.convention:<9} parallel links: {', '.join(str(i + 1) for i in r.parallel_links()) or '-'}")
    return 0


def cmd_simulate(args) -> int:
    from .data import read_joint_file, write_measurements
    from .simulate import load_truth, play, save_truth, simulate, truth_path_for

    if args.truth:
        if not args.joints:
            raise ArmcalError("simulate --truth needs --joints FILE (the joint commands to play)")
        truth = load_truth(args.truth)
        q, extra = read_joint_file(args.joints, joint_units=args.joint_units)
        session = extra["session"].astype(str).to_numpy() if "session" in extra else None
        target = extra["target"].astype(str).to_numpy() if "target" in extra else None
        meas = play(truth, q, session=session, target=target, seed=args.seed, noise=not args.no_noise)
        write_measurements(meas, args.out)
        print(f"wrote {meas.n} measured poses to {args.out}")
        return 0
    if args.robot is None or args.n is None:
        raise ArmcalError("simulate needs --robot and --n (or --truth and --joints to play joint commands)")
    from .robot import load_robot

    meas, truth = simulate(load_robot(args.robot), args.protocol, args.n, seed=args.seed, n_sessions=args.sessions, n_targets=args.targets, orientation=not args.position_only)
    tp = truth_path_for(args.out)
    write_measurements(meas, args.out)
    save_truth(truth, tp)
    print(f"wrote {meas.n} poses ({args.protocol} protocol, seed {args.seed}) to {args.out}; truth in {tp}")
    return 0


def cmd_calibrate(args) -> int:
    from .calibrator import Calibrator
    from .data import check_joint_limits
    from .robot import load_robot

    robot = load_robot(args.robot)
    meas = _read(args)
    check_joint_limits(meas, robot)
    ident = {}
    if args.orientation_weight is not None:
        ident["orientation_weight"] = args.orientation_weight
    if args.outliers is not None:
        ident["outliers"] = args.outliers
    if args.joint_errors is not None:
        ident["joint_errors"] = args.joint_errors
    progress = _progress(args)
    cal = Calibrator(robot, method=args.method, prior=args.prior, preset=args.preset, params=_load_params(args.params), identification=ident or None, seed=args.seed, progress=progress)
    cal.fit(meas)
    cal.save(args.out)
    if progress is not None:
        progress.close()
    if args.json:
        print(json.dumps(_calibrate_summary(cal, meas)))
        return 0
    if cal.identification_ is not None:
        print(cal.identification_.summary())
    if cal.validation_:
        v = cal.validation_
        print(_fmt_report(v["skeleton"], "skeleton"))
        print(_fmt_report(v["networks"], "networks"))
        print(f"kept on validation: position {cal.kept_.get('position')}, orientation {cal.kept_.get('orientation')}")
    print(_fmt_report(cal.score(meas), "fit data"))
    print(f"{args.method} calibration of {meas.n} poses in {cal.fit_seconds_:.2f} s; model written to {args.out}")
    return 0


def _calibrate_summary(cal, meas) -> dict:
    return {
        "method": cal.method,
        "fit_seconds": cal.fit_seconds_,
        "fit": cal.score(meas),
        "validation": cal.validation_,
        "kept": cal.kept_,
        "identification": None if cal.identification_ is None else {k: v for k, v in cal.identification_.to_dict().items() if k != "parameters"},
    }


def cmd_evaluate(args) -> int:
    from .calibrator import load

    cal = load(args.model)
    meas = _read(args)
    if args.refit_base:
        cal = cal.refit_base(meas)
    rep = cal.score(meas)
    if args.json:
        print(json.dumps(rep))
    else:
        print(_fmt_report(rep, cal.method))
    return 0


def cmd_predict(args) -> int:
    from .calibrator import load
    from .data import write_poses

    cal = load(args.model)
    meas = _read_joints_or_measurements(args)
    P, R = cal.predict(meas.q, meas.session, meas.target)
    write_poses(args.out, P, R)
    print(f"wrote {len(P)} predicted poses (x, y, z mm; qw, qx, qy, qz) to {args.out}")
    return 0


def _read_joints_or_measurements(args):
    """Prediction needs only joints: read a measurement file, or a joint file (q1…q6)."""
    from .data import read_joint_file
    from .measurements import Measurements
    import numpy as np

    q, extra = read_joint_file(args.data, joint_units=args.joint_units, layout=args.layout)
    session = extra["session"].astype(str).to_numpy() if "session" in extra else None
    target = extra["target"].astype(str).to_numpy() if "target" in extra else None
    return Measurements(q=q, position=np.zeros((len(q), 3)), session=session, target=target)


# ----------------------------------------------------------------------------------------------
# Parser


def build_parser() -> argparse.ArgumentParser:
    from .methods import METHODS, PRIORS

    ap = argparse.ArgumentParser(prog="armcal", description="Absolute-accuracy calibration of six-axis robot arms (lengths mm, angles deg at every interface).")
    ap.add_argument("--version", action="version", version=f"armcal {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("robots", help="list the built-in robots, or show one's DH table")
    p.add_argument("action", nargs="?", choices=("list", "show"), default="list")
    p.add_argument("name", nargs="?", help="built-in name, robot file or model directory")
    p.set_defaults(func=cmd_robots)

    p = sub.add_parser("simulate", help="write a simulated measurement campaign (and its truth), or play joints on a simulated arm")
    p.add_argument("--robot", help="nominal robot: built-in name or robot file")
    p.add_argument("--protocol", choices=("paper", "realistic"), default="realistic")
    p.add_argument("--n", type=int, help="number of poses")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sessions", type=int, default=1, help="tracker placements (each its own base frame)")
    p.add_argument("--targets", type=int, default=1, help="measured targets (each its own tool frame)")
    p.add_argument("--position-only", action="store_true", help="write no orientation columns")
    p.add_argument("--truth", help="a truth file written by an earlier simulate: play --joints on that arm")
    p.add_argument("--joints", help="joint commands to play (q1…q6, see --joint-units)")
    p.add_argument("--no-noise", action="store_true", help="with --truth: noise-free measurements")
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg")
    p.add_argument("--out", required=True, help="measurement file to write (.csv or .parquet)")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("calibrate", help="identify a model from measurements and write MODEL_DIR")
    p.add_argument("data", help="measurement file (.csv or .parquet)")
    p.add_argument("--robot", required=True, help="nominal robot: built-in name, robot file or model directory")
    p.add_argument("--method", choices=METHODS, default="hybrid")
    p.add_argument("--prior", choices=PRIORS, default="lm", help="skeleton of the network methods (default: the LM-identified model)")
    p.add_argument("--preset", choices=("default", "paper"), default=None, help="training preset (paper = Table 7)")
    p.add_argument("--params", help="JSON file of training hyper-parameters (e.g. armcal tune's best.json)")
    p.add_argument("--orientation-weight", type=float, default=None, help="ω in mm²/rad² (default: estimated from the residuals)")
    p.add_argument("--outliers", choices=("reject", "keep"), default=None, help="poses beyond 8 robust sigmas of the LM residual (default reject, reported)")
    p.add_argument(
        "--joint-errors",
        choices=("auto", "none", "harmonics", "gravity", "all"),
        default=None,
        help="non-geometric joint errors identified with the DH parameters (gear harmonics, gravity compliance); "
        "default: none for --method lm, auto (chosen on the validation split) for the skeleton of hybrid/coupled",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of the tables")
    p.add_argument("--progress", action="store_true", help="show progress bars even when stderr is not a terminal")
    p.add_argument("--out", required=True, help="model directory to write")
    _data_opts(p)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("evaluate", help="the paper's error metrics of a model on measurements")
    p.add_argument("model", help="model directory")
    p.add_argument("data", help="measurement file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--refit-base", action="store_true", help="register only the base frame on these data (a new tracker placement)")
    _data_opts(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="predicted pose (x, y, z, qw, qx, qy, qz) for each row's joints")
    p.add_argument("model", help="model directory")
    p.add_argument("data", help="file with q1…q6 columns")
    p.add_argument("--out", required=True, help="output file (.csv or .parquet)")
    _data_opts(p)
    p.set_defaults(func=cmd_predict)

    for register in _extensions():
        register(sub)
    return ap


def _extensions():
    """Sub-commands that live beside their library modules (experiments, compensation)."""
    from .commands import REGISTER

    return REGISTER


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"armcal: warning: {message}", file=sys.stderr)

    warnings.showwarning = show
    try:
        return int(args.func(args) or 0)
    except ArmcalError as exc:
        msg = str(exc).strip().splitlines()
        print(f"armcal: error: {' '.join(m.strip() for m in msg)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("armcal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
