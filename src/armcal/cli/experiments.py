"""The experiment commands of ``armcal``: ``compare``, ``tune``, ``experiment``, ``report``.

Only argument parsing and calls into :mod:`armcal.compare`, :mod:`armcal.tune`,
:mod:`armcal.experiments` and :mod:`armcal.report`; the heavy imports happen inside the command
functions so that ``armcal --help`` stays fast.
"""

from __future__ import annotations

import json
from contextlib import contextmanager

from armcal._io import output_dir, record_output
from armcal.cli.options import check_out, data_opts, force_opt, load_params, positive_int, read_data, show_progress
from armcal.errors import ArmcalError

__all__ = ["register"]


def _params(args) -> dict | None:
    params = load_params(getattr(args, "params", None))
    if getattr(args, "max_epochs", None) is not None:
        params = dict(params or {}, max_epochs=args.max_epochs)
    return params


# ----------------------------------------------------------------------------------------------


def cmd_compare(args) -> int:
    from armcal.experiments.compare import compare, results_table, write_comparison
    from armcal.data.checks import check_joint_limits
    from armcal.model.robot import load_robot

    check_out(args, "compare", args.data, args.test, args.robot, args.params)
    robot = load_robot(args.robot)
    data = read_data(args, args.data)
    check_joint_limits(data, robot)
    test = read_data(args, args.test) if args.test else None
    from armcal.learning.gp import GP_EXACT

    baselines = {"gp": dict(GP_EXACT) | {"cv_folds": 0}} if args.gp_exact else None  # compare's table never reads the GP's radii
    result = compare(data, robot, test=test, methods=args.methods, seed=args.seed, fast=args.fast, preset=args.preset, params=_params(args), baselines=baselines,
                     progress=show_progress(args))
    with output_dir(args.out, "compare") as tmp:
        paths = write_comparison(result, tmp, figures=not args.no_figures)
    if args.json:
        print(json.dumps(result.to_dict()))
        return 0
    print(results_table(result))
    print(f"compared {len(result.results)} methods in {result.seconds:.1f} s; results and {sum(p.suffix == '.png' for p in paths)} figures in {args.out}")
    return 0


def cmd_tune(args) -> int:
    from armcal.model.robot import load_robot
    from armcal.experiments.tune import tune

    check_out(args, "tune", args.data, args.robot)
    _check_tune_study(args)
    robot = load_robot(args.robot)
    data = read_data(args, args.data)
    with _tune_dir(args.out):
        res = tune(
            data,
            robot,
            trials=args.trials,
            storage=args.storage,
            study_name=args.study,
            out_dir=args.out,
            seed=args.seed,
            worker=args.worker,
            preset=args.preset,
            max_epochs=args.max_epochs,
            progress=show_progress(args),
        )
    print(res.summary())
    return 0


def _check_tune_study(args) -> None:
    """A tuning directory is resumed in place (its default database is the study's); one that
    holds another study's ``best.json`` is replaced only with ``--force``."""
    from pathlib import Path

    from armcal.experiments.tune import default_storage

    out = Path(args.out)
    best = _json_or_none(out / "best.json")
    if isinstance(best, dict) and (best.get("study"), best.get("storage")) != (args.study, args.storage or default_storage(out)) and not args.force:
        raise ArmcalError(f"--out {args.out}: holds the results of study {best.get('study')!r} on {best.get('storage')}; add --force to replace them with this study's, or name another directory")


@contextmanager
def _tune_dir(path):
    """The tuning directory, recorded as armcal's when the run ends, also when it fails half-way
    (its study is then resumed by the next run); removed again if the run that made it fails
    before writing anything."""
    from pathlib import Path

    out = Path(path)
    existed = out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        yield out
    except BaseException:
        if not existed and not any(out.iterdir()):
            out.rmdir()
        else:
            record_output(out, "tune")
        raise
    record_output(out, "tune")


def _json_or_none(path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def cmd_experiment(args) -> int:
    from armcal.experiments.paper_sim import EXPERIMENTS, paper_sim, paper_sim_table

    if args.name not in EXPERIMENTS:  # argparse already restricts the choice
        raise ArmcalError(f"unknown experiment {args.name!r}: choose one of {', '.join(EXPERIMENTS)}")
    check_out(args, "experiment", args.params)
    with output_dir(args.out, "experiment") as tmp:
        res = paper_sim(n=args.n, seed=args.seed, out_dir=tmp, preset=args.preset, params=_params(args), progress=show_progress(args))
    print(paper_sim_table(res))
    print(f"results and figures in {args.out}")
    return 0


def cmd_report(args) -> int:
    from armcal.experiments.report import build_report

    from pathlib import Path

    from armcal.experiments.certificate import find_chromium, read_meta

    check_out(args, "report", args.model, args.data, args.robot, args.meta, args.iso9283, args.train)
    meta = None if args.meta is None else read_meta(args.meta)  # a bad file fails before any work
    if args.pdf:
        find_chromium()
    data = read_data(args, args.data)
    train = None if args.train is None else read_data(args, args.train)
    iso = None
    if args.iso9283 is not None:
        from armcal.calibrator import load
        from armcal.iso9283 import iso9283_report, read_cycles

        iso = iso9283_report(read_cycles(args.iso9283), load(args.model).geometric_, source=str(args.iso9283))
    with output_dir(args.out, "report") as tmp:
        page = build_report(args.model, data, tmp, robot=args.robot, refit_base=args.refit_base, meta=meta, iso9283=iso,
                            iso9283_source=Path(args.iso9283).name if args.iso9283 else "", tolerance_mm=args.tolerance_mm, data_path=args.data, train=train, pdf=args.pdf)
    print(f"wrote {Path(args.out) / page.name}" + (f" and {Path(args.out) / 'report.pdf'}" if args.pdf else ""))
    return 0


# ----------------------------------------------------------------------------------------------


def register(sub) -> None:
    """Add ``compare``, ``tune``, ``experiment`` and ``report`` to the ``armcal`` sub-parsers."""
    from armcal.experiments.compare import COMPARE_METHODS

    p = sub.add_parser("compare", help="every method (nominal … dnn, SVR/BP/Elman baselines) on one split: table, results.json, figures")
    p.add_argument("data", metavar="TRAIN", help="measurement file; split 70/15/15 (seeded) unless --test is given")
    p.add_argument("--test", help="separate test file (TRAIN is then split 70:15, i.e. about 82/18, into train and validation)")
    p.add_argument("--robot", required=True, help="nominal robot: built-in name or robot file")
    p.add_argument("--methods", nargs="+", choices=COMPARE_METHODS, default=list(COMPARE_METHODS), metavar="METHOD", help=f"methods to run (default all: {' '.join(COMPARE_METHODS)})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=("default", "paper"), default=None, help="training preset of the network methods")
    p.add_argument("--params", help="JSON file of training hyper-parameters (e.g. armcal tune's best.json)")
    p.add_argument("--max-epochs", type=positive_int, default=None, help="most epochs per training stage (overrides the preset)")
    p.add_argument("--fast", action="store_true", help="tiny training and one-point baseline grids (smoke tests)")
    p.add_argument("--gp-exact", action="store_true", help="the gp baseline's hyper-parameters by the exact search on every pose (up to 3,000; O(n³) a step: 7-12 minutes on 3,094 poses here) instead of on a 1,000-pose subset refined on every pose (docs/performance-notes.md)")
    p.add_argument("--no-figures", action="store_true", help="write results.json and results.csv only")
    p.add_argument("--json", action="store_true", help="print results.json instead of the table")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is not a terminal")
    p.add_argument("--out", required=True, help="output directory")
    force_opt(p)
    data_opts(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("tune", help="Bayesian (TPE) search of the training hyper-parameters (Table 6) on a shared Optuna study")
    p.add_argument("data", metavar="TRAIN", help="measurement file; split 70/15/15 (seeded): objective on validation, best re-scored on test")
    p.add_argument("--robot", required=True, help="nominal robot: built-in name or robot file")
    p.add_argument("--trials", type=positive_int, required=True, help="trials this process adds to the study")
    p.add_argument("--storage", default=None, help="Optuna storage URL (default sqlite:///OUT/study.db); processes on one storage share the study")
    p.add_argument("--study", required=True, help="study name (an existing study resumes)")
    p.add_argument("--seed", type=int, default=0, help="seeds the split, the networks and the sampler")
    p.add_argument("--worker", type=int, default=0, help="give each process running on one study its own number (seeds its sampler)")
    p.add_argument("--preset", choices=("default", "paper"), default="paper", help="settings outside the search space (default paper: Adam, no schedule)")
    p.add_argument("--max-epochs", type=positive_int, default=None, help="most epochs per training stage (overrides the preset; small for quick runs)")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is not a terminal")
    p.add_argument("--out", required=True, help="output directory (best.json, trials.csv, lr_objective.png); an earlier one of the same study is resumed in place")
    p.add_argument("--force", action="store_true", help="write into a tuning directory that holds another study's results (replacing them)")
    data_opts(p)
    p.set_defaults(func=cmd_tune)

    p = sub.add_parser("experiment", help="the paper's experiments; paper-sim: the simulation of section 3.4 (Figs. 7, 8)")
    p.add_argument("name", choices=("paper-sim",), help="paper-sim: 8,000 TX2-90L poses with the paper's geometric deviations, split 6:1:1")
    p.add_argument("--n", type=positive_int, default=8000, help="poses (default 8000, as the paper)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", choices=("default", "paper"), default=None, help="training preset")
    p.add_argument("--params", help="JSON file of training hyper-parameters")
    p.add_argument("--max-epochs", type=positive_int, default=None, help="most epochs per training stage (overrides the preset)")
    p.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is not a terminal")
    p.add_argument("--out", required=True, help="output directory")
    force_opt(p)
    p.set_defaults(func=cmd_experiment)

    from armcal.experiments.certificate import META_KEYS

    p = sub.add_parser(
        "report",
        help="one self-contained HTML page on a model and a data set (figures embedded); with --meta a calibration certificate, --pdf on A4",
        epilog=f"--meta TOML keys (all optional, strings unless said): {', '.join(META_KEYS)}; temperature_c a number (°C), the dates TOML dates "
        "or strings. Unknown keys are refused. Example and the certificate's contents: docs/certificate.md.",
    )
    p.add_argument("model", metavar="MODEL_DIR", help="model directory written by armcal calibrate")
    p.add_argument("data", metavar="DATA", help="measurement file to evaluate on (held out from the calibration data, or the page says it is in-sample)")
    p.add_argument("--robot", default=None, help="nominal robot for the 'before' row (default: rebuilt from the model's identification report, else the model's robot)")
    p.add_argument("--refit-base", action="store_true", help="register the model's base frame on DATA first (a new tracker placement)")
    p.add_argument("--meta", metavar="TOML", default=None, help="the certificate's metadata: customer, robot model and serial, controller, instrument and serial, operator, place, temperature, dates (keys below)")
    p.add_argument("--iso9283", metavar="FILE", default=None, help="ISO 9283 cycles file (armcal simulate --protocol iso9283): AP and RP tables, attained poses mapped with the model's base frames")
    p.add_argument("--tolerance-mm", type=float, default=None, metavar="T", help="pass/fail verdicts: held-out p95 position error and every AP_P (with --iso9283) must be at most T mm")
    p.add_argument("--train", metavar="FILE", default=None, help="the calibration data: DATA poses also in it mark the figures in-sample (the model's data SHA-256 is compared in any case)")
    p.add_argument("--pdf", action="store_true", help="also print report.pdf (A4) with headless Chromium (/usr/bin/chromium)")
    p.add_argument("--out", required=True, help="output directory (report.html, the PNGs, report.pdf)")
    force_opt(p)
    data_opts(p)
    p.set_defaults(func=cmd_report)
