"""``armcal calibrate``, ``evaluate`` and ``predict``: fit a model, score it, use it (parsing only;
the library is imported inside the commands)."""

from __future__ import annotations

import json

from armcal._io import record_output
from armcal.cli.options import check_out, data_opts, urdf_opts, fmt_report, force_opt, label_column, load_params, positive_float, progress_callback, read_data

__all__ = ["register"]


def cmd_calibrate(args) -> int:
    from armcal.calibrator import Calibrator
    from armcal.data.checks import check_joint_limits
    from armcal.model.robot import load_robot

    check_out(args, "model", args.data, args.test, args.robot, args.params)
    robot = load_robot(args.robot, args.base_link, args.tip_link)
    meas = read_data(args, robot=robot)
    check_joint_limits(meas, robot)
    test = None
    if args.test:
        test = read_data(args, args.test, robot=robot)
        check_joint_limits(test, robot)
    ident = {}
    if args.orientation_weight is not None:
        ident["orientation_weight"] = args.orientation_weight
    if args.outliers is not None:
        ident["outliers"] = args.outliers
    if args.joint_errors is not None:
        ident["joint_errors"] = args.joint_errors
    if args.accept_poor_fit:
        ident["accept_poor_fit"] = True
    progress = progress_callback(args)
    cal = Calibrator(robot, method=args.method, prior=args.prior, preset=args.preset, params=load_params(args.params), identification=ident or None, seed=args.seed, progress=progress, uncertainty=not args.no_uncertainty, residual_gp=_residual_gp(args),
                     point_uncertainty=not args.ignore_uncertainty)
    cal.fit(meas, source=_source(args))
    heldout = None if test is None else _heldout(cal, robot, meas, test, args)
    cal.save(args.out, heldout=heldout)
    record_output(args.out, "model")
    if progress is not None:
        progress.close()
    if args.json:
        print(json.dumps(_calibrate_summary(cal, meas, heldout)))
        return 0
    if cal.identification_ is not None:
        print(_identification_text(cal))
    if cal.validation_:
        v = cal.validation_
        for key in ("skeleton", "networks"):  # absent when the campaign was too small to train networks
            if v.get(key):
                print(fmt_report(v[key], key))
        print("kept on validation: " + ", ".join(_kept_text(cal, b) for b in ("position", "orientation") if cal.kept_.get(b)))
    print(fmt_report(cal.score(meas, coverage=False), "fit data (in-sample)"))
    if heldout is not None:
        print(fmt_report(heldout["before"], "held-out before (frames only)"))
        print(fmt_report(heldout["after"], f"held-out after ({args.method})"))
    print(_uncertainty_text(cal))
    pu = (cal.provenance_ or {}).get("point_uncertainty")
    if pu:
        s = pu["sigma_mm"]
        print(f"per-point uncertainty ({pu['column']}: σ {s['min']:.4g}–{s['max']:.4g} mm, median {s['median']:.4g}): "
              + ("weights the identification and is the GPs' noise shape" if pu["used"] else "ignored (--ignore-uncertainty)"))
    print(f"{args.method} calibration of {meas.n} poses in {cal.fit_seconds_:.2f} s; model written to {args.out}")
    return 0


def _source(args) -> dict:
    """Provenance the CLI knows: the data file and its SHA-256, the command line, the robot's SHA-256."""
    import sys

    from armcal.data.modelstore import file_sha256, robot_sha256

    return {"data_file": str(args.data), "data_sha256": file_sha256(args.data), "command": " ".join(["armcal", *sys.argv[1:]]), "robot_sha256": robot_sha256(args.robot)}


def _residual_gp(args) -> bool:
    """The residual stack is calibrate's default; ``--preset paper`` (the paper's exact method),
    ``--no-residual-gp`` and ``--no-uncertainty`` leave it out."""
    return not (args.no_residual_gp or args.no_uncertainty or args.preset == "paper")


def _uncertainty_text(cal) -> str:
    """One line: what the model's 95 % radii come from, or why it has none."""
    info = cal.uncertainty_info_ or {}
    if not cal.has_uncertainty:
        return f"uncertainty: none ({info.get('reason') or 'not asked for'})"
    if info.get("model") == "residual_stack":
        w, applied = info.get("weight") or {}, info.get("applied") or {}
        where = "on the validation split" if "validation" in str(info.get("fitted_on")) else "in K-fold on every pose"
        share = ", ".join(f"{k} {'applied, networks weight ' + format(v, '.2f') if applied.get(k) else f'not applied (no gain {where})'}" for k, v in w.items())
        return f"residual GP stack: {share}; chosen and its 95 % radii calibrated on {info.get('n_scale')} honest poses"
    return f"uncertainty: Gaussian-process 95 % radii fitted on {info.get('n_poses')} poses ({info.get('fitted_on')})"


def _coverage_text(rep: dict) -> str:
    """One line: the share of scored poses within their 95 % radius."""
    cov = rep.get("coverage95") or {}
    parts = [f"{name} {100 * cov[key]:.1f} %" for key, name in (("position_mm", "position"), ("orientation_deg", "orientation")) if cov.get(key) is not None]
    return "within their 95 % radius: " + ", ".join(parts)


def _kept_text(cal, branch: str) -> str:
    t = ((cal.validation_ or {}).get("tests") or {}).get(branch)
    kept = cal.kept_.get(branch)
    if not t:
        return f"{branch} {kept}"
    if t.get("p_value") is None:  # no test was run (too few validation poses to train networks)
        return f"{branch} {kept} ({t['reason']})"
    return f"{branch} {kept} (Wilcoxon one-sided p = {t['p_value']:.3g}, n = {t['n']}: {t['reason']})"


def _identification_text(cal) -> str:
    """The identification headline, the identified parameters with their standard deviations,
    the held-fixed parameters (joint-error terms grouped into one line) and the joint-error model."""
    from armcal.data.modelstore import rows_text

    res = cal.identification_
    lines = res.summary().splitlines()[:1] + [ln for ln in res.summary().splitlines()[1:] if ln.startswith("kinematics held")]
    rows = (cal.provenance_ or {}).get("rejected_file_rows") or []
    if rows:  # the model's rejected rows, as the data file numbers them (the identification's own count its training split)
        lines.insert(1, f"outliers rejected: {len(rows)} poses (data file rows {rows_text(rows)})")
    choice = cal.joint_error_choice_
    if choice:
        how = f"{choice['folds']}-fold cross-validation on every pose" if "folds" in choice else choice.get("reason") or "on the validation split"
        failed = [k for k, v in choice.items() if isinstance(v, dict) and "failed" in v]
        left = f"; {', '.join(failed)} left out: its identification failed" if failed else ""
        lines.append(f"joint-error model: {choice['chosen']} (chosen by 'auto': {how}{left})")
    lines.append(f"{'parameter':<28} {'value':>14} {'std':>11}  unit")
    for p in res.parameters:
        if p.status == "identified":
            std = "—" if p.std is None else f"{p.std:.3g}"
            lines.append(f"{p.name:<28} {p.value:14.6f} {std:>11}  {p.unit}")
    fixed = [p for p in res.parameters if p.status == "fixed" and p.reason and not p.reason.startswith("not fitted")]
    joint = [p for p in fixed if p.group == "joint"]
    if joint:
        lines.append(f"held fixed: {len(joint)} joint-error terms (not identifiable from these data)")
    lines += [f"held fixed: {p.name}: {p.reason}" for p in fixed if p.group != "joint"]
    return "\n".join(lines)


def _heldout(cal, robot, meas, test, args) -> dict:
    """Scores on the held-out file: the model ("after") and the uncalibrated baseline ("before":
    the nominal robot with only its base and tool frames fitted on the same fit data, what
    ``--method frames`` gives)."""
    from armcal.calibrator import Calibrator

    before = Calibrator(robot, method="frames", seed=args.seed, point_uncertainty=not args.ignore_uncertainty).fit(meas) if args.method != "frames" else cal
    from armcal.data.modelstore import file_sha256

    return {"data": str(args.test), "data_sha256": file_sha256(args.test), "before_method": "frames", "before": before.score(test), "after": cal.score(test)}


def _calibrate_summary(cal, meas, heldout=None) -> dict:
    return {
        "method": cal.method,
        "fit_seconds": cal.fit_seconds_,
        "fit": cal.score(meas, coverage=False),
        "validation": cal.validation_,
        "kept": cal.kept_,
        "heldout": heldout,
        "identification": None if cal.identification_ is None else {k: v for k, v in cal.identification_.to_dict().items() if k != "parameters"},
        "parameters": None if cal.identification_ is None else [
            {"name": p.name, "group": p.group, "unit": p.unit, "value": p.value, "std": p.std} for p in cal.identification_.parameters if p.status == "identified"
        ],
        "held_fixed_joint_terms": None if cal.identification_ is None else sum(p.status == "fixed" and p.group == "joint" and not p.reason.startswith("not fitted") for p in cal.identification_.parameters),
        "joint_error_model": (cal.joint_error_choice_ or {}).get("chosen"),
        "rejected_rows": (cal.provenance_ or {}).get("rejected_file_rows"),  # the data file's rows (from 1)
        "uncertainty": cal.uncertainty_info_,
    }


def cmd_evaluate(args) -> int:
    from armcal.calibrator import load

    cal = load(args.model)
    meas = read_data(args, robot=cal.geometric_.robot)
    if args.refit_base:
        cal = cal.refit_base(meas)
    rep = cal.score(meas)
    note = _overlap_note(cal, meas, args)
    if args.residuals:
        _write_residuals(cal, meas, args)
    if args.json:
        print(json.dumps(_evaluate_json(rep) | ({"note": note} if note else {})))
    else:
        print(fmt_report(rep, cal.method))
        print(_coverage_text(rep) if cal.has_uncertainty else _NO_UNCERTAINTY_NOTE)
        if cal.position_only_:
            print("orientation: not scored (a position-only model: its tool orientation was never identified)")
        if note:
            print(note)
    return 0


def _evaluate_json(rep: dict) -> dict:
    """``evaluate --json``: the coverage of the 95 % radius sits beside the statistics it
    qualifies, as ``position_mm.coverage95`` and ``orientation_deg.coverage95``."""
    rep = dict(rep)
    cov = rep.pop("coverage95", None) or {}
    for key in ("position_mm", "orientation_deg"):
        if rep.get(key) is not None and cov.get(key) is not None:
            rep[key] = {**rep[key], "coverage95": cov[key]}
    return rep


def _overlap_note(cal, meas, args) -> str | None:
    """The in-sample note: the scored file is the training file, or some scored poses are training poses."""
    from armcal.data.modelstore import data_overlap_note, file_sha256

    return data_overlap_note(cal.provenance_, file_sha256(args.data), meas.n, cal.training_overlap(meas))


def _write_residuals(cal, meas, args) -> None:
    """Per-pose errors (position mm, orientation deg) and an outlier flag (beyond 8 robust sigmas)."""
    import pandas as pd

    from armcal.data.tables import write_table

    e = cal.pose_errors(meas)
    cols = {"row": [meas.file_row(i) for i in range(meas.n)], "session": meas.session, "target": meas.target}  # the file's rows (--skip-missing leaves some out)
    for key in ("source_file", "source_row"):  # an imported campaign's tracker line
        if meas.extra is not None and key in meas.extra.columns:
            cols[key] = meas.extra[key].to_numpy()
    cols["position_mm"] = e["position_mm"]
    if e["orientation_deg"] is not None:
        cols["orientation_deg"] = e["orientation_deg"]
    cols["outlier"] = e["outlier"]
    rejected = cal.rejected_in_fit(meas)
    if rejected is not None:  # the poses the calibration left out (calibrate and report name the same rows)
        cols["rejected_in_fit"] = rejected
    write_table(pd.DataFrame(cols), args.residuals)


def cmd_predict(args) -> int:
    from armcal.calibrator import load
    from armcal.data.tables import write_poses

    check_out(args, "poses", args.model, args.data)
    cal = load(args.model)
    meas = _read_joints_or_measurements(args, cal.geometric_.robot)
    P, R = cal.predict(meas.q, meas.session, meas.target)
    radii = None if args.no_r95 else _radius_columns(cal, meas)
    write_poses(args.out, P, None if cal.position_only_ else R, after=radii)
    record_output(args.out, "poses")
    shown = "" if radii is None else "; " + ", ".join(radii.columns)
    print(f"wrote {len(P)} predicted poses (x, y, z mm{'' if cal.position_only_ else '; qw, qx, qy, qz'}{shown}) to {args.out}")
    if not args.no_r95 and radii is None:
        print(_NO_UNCERTAINTY_NOTE)
    return 0


_NO_UNCERTAINTY_NOTE = "note: this model has no uncertainty model (written before armcal stored one, or calibrated with --no-uncertainty): no 95 % radii; recalibrate to get them"


def _radius_columns(cal, meas):
    """The ``pos_r95_mm`` (and, for a model with orientation, ``rot_r95_deg``) columns, or None
    for a model without an uncertainty model."""
    import pandas as pd

    if not cal.has_uncertainty:
        return None
    u = cal.pose_uncertainty(meas.q, meas.session, meas.target)
    cols = {"pos_r95_mm": u["pos_r95_mm"]}
    if u["rot_r95_deg"] is not None:
        cols["rot_r95_deg"] = u["rot_r95_deg"]
    return pd.DataFrame(cols)


def _read_joints_or_measurements(args, robot):
    """Prediction needs only joints: read a measurement file, or a joint file (q1…qN)."""
    from armcal.data.tables import read_joint_file
    from armcal.data.measurements import Measurements
    import numpy as np

    q, extra = read_joint_file(args.data, joint_units=args.joint_units, layout=args.layout, robot=robot)
    session = label_column(extra, "session")
    target = label_column(extra, "target")
    return Measurements(q=q, position=np.zeros((len(q), 3)), session=session, target=target)


def register(sub) -> None:
    from armcal.methods import METHODS, PRIORS

    p = sub.add_parser("calibrate", help="identify a model from measurements and write MODEL_DIR")
    p.add_argument("data", help="measurement file (.csv or .parquet)")
    p.add_argument("--robot", required=True, help="nominal robot: built-in name, robot file, URDF (.urdf) or model directory")
    urdf_opts(p)
    p.add_argument("--method", choices=METHODS, default="hybrid")
    p.add_argument("--prior", choices=PRIORS, default="lm", help="skeleton of the network methods (default: the LM-identified model)")
    p.add_argument("--preset", choices=("default", "paper"), default=None, help="training preset (paper = Table 7)")
    p.add_argument("--params", help="JSON file of training hyper-parameters (e.g. armcal tune's best.json)")
    p.add_argument("--orientation-weight", type=positive_float, default=None, help="ω in mm²/rad² (default: estimated from the residuals)")
    p.add_argument("--outliers", choices=("reject", "keep"), default=None, help="poses beyond 8 robust sigmas of the LM residual (default reject, reported)")
    p.add_argument(
        "--joint-errors",
        choices=("auto", "none", "harmonics", "gravity", "all"),
        default=None,
        help="non-geometric joint errors identified with the DH parameters (gear harmonics, gravity compliance); "
        "default: none for --method lm, auto (chosen on the validation split; below 20 validation poses by 5-fold cross-validation on every pose) for the skeleton of hybrid/coupled; auto with --method lm or gp chooses by 5-fold cross-validation on every pose",
    )
    p.add_argument(
        "--accept-poor-fit",
        action="store_true",
        help="write the model even when the identification did not converge or left residuals beyond what an arm and tracker give",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print a JSON summary instead of the tables")
    p.add_argument("--progress", action="store_true", help="show progress bars even when stderr is not a terminal")
    p.add_argument("--no-residual-gp", action="store_true", help="leave out the residual GP stack (the default on top of hybrid: networks + GP and skeleton + GP, weighted on the validation split); --preset paper leaves it out too")
    p.add_argument("--no-uncertainty", action="store_true", help="fit no uncertainty model (no 95 %% radii in predict, evaluate, compensate; a faster fit)")
    p.add_argument("--ignore-uncertainty", action="store_true", help="ignore the data's per-point uncertainty column (u95_mm or sigma_mm): an unweighted identification and one GP noise level; recorded in the model")
    p.add_argument("--test", metavar="FILE", help="held-out measurement file (e.g. from armcal split): scored before (frames only) and after calibration, stored in the model")
    p.add_argument("--out", required=True, help="model directory to write")
    force_opt(p)
    data_opts(p)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("evaluate", help="the paper's error metrics of a model on measurements")
    p.add_argument("model", help="model directory")
    p.add_argument("data", help="measurement file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--refit-base", action="store_true", help="register only the base frame on these data (a new tracker placement)")
    p.add_argument("--residuals", metavar="FILE", help="write the per-pose errors (position mm, orientation deg) and an outlier flag (beyond 8 robust sigmas) to FILE (.csv or .parquet)")
    data_opts(p)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("predict", help="predicted pose (x, y, z, qw, qx, qy, qz) for each row's joints")
    p.add_argument("model", help="model directory")
    p.add_argument("data", help="file with q1…qN joint columns")
    p.add_argument("--out", required=True, help="output file (.csv or .parquet)")
    p.add_argument("--no-r95", action="store_true", help="leave out each pose's 95 %% uncertainty radii (written by default when the model has them: pos_r95_mm, and rot_r95_deg for a model with orientation)")
    force_opt(p)
    data_opts(p, measurements=False)  # joints alone: a row per input row, none left out
    p.set_defaults(func=cmd_predict)
