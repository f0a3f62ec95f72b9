"""``armcal plan``: the joint configurations to measure for the most accurate identification
(parsing and printing only; the design is :func:`armcal.identification.design.plan_poses`)."""

from __future__ import annotations

import argparse
import json
import math

from armcal._io import record_output
from armcal.cli.options import check_out, force_opt, positive_int, urdf_opts
from armcal.errors import ArmcalError

__all__ = ["register"]


def _numbers(count: int, what: str):
    """argparse type: ``count`` comma-separated numbers."""

    def parse(text: str) -> tuple[float, ...]:
        try:
            v = tuple(float(x) for x in text.split(","))
        except ValueError:
            v = ()
        if len(v) != count or not all(math.isfinite(x) for x in v):
            raise argparse.ArgumentTypeError(f"expected {what}, found {text!r}")
        return v

    return parse


def _settings(args) -> dict:
    return {
        "criterion": args.criterion,
        "position_only": args.position_only,
        "joint_errors": args.joint_errors,
        "margin_deg": args.margin_deg,
        "pool": args.pool,
        "seed": args.seed,
        "max_passes": args.passes,
        "tool_mm": args.tool,
        "tracker_mm": args.tracker,
        "max_distance_mm": args.max_distance,
        "facing_deg": args.facing_deg,
        "box_mm": args.box,
    }


def _table(plan, robot_name: str, mode: str) -> str:
    rows = (
        ("log det (M/n)", "log_det", "{:.3f}"),
        ("det^(1/p) (M/n)", "d_optimality", "{:.4f}"),
        ("smallest singular value", "sigma_min", "{:.4f}"),
        ("condition number", "condition_number", "{:.2f}"),
        ("mean pred. variance /σ²", "i_optimality", "{:.4f}"),
    )
    n_ex = len(plan.existing)
    head = f"{len(plan.q)} poses planned for {robot_name} ({mode}, {plan.criterion.upper()}-optimal; {len(plan.parameters)} parameters identified, {len(plan.held)} held fixed"
    head += f"; {plan.n_admissible} of {plan.n_candidates} candidates admissible" + (f"; {n_ex} existing poses fixed" if n_ex else "") + ")"
    lines = [head, f"{'':<26}{'planned':>12}{'random':>12}"]
    for label, key, fmt in rows:
        lines.append(f"{label:<26}{fmt.format(getattr(plan.planned, key)):>12}{fmt.format(getattr(plan.random, key)):>12}")
    return "\n".join(lines)


def cmd_plan(args) -> int:
    import numpy as np
    import pandas as pd

    from armcal.data.layout import joint_columns
    from armcal.data.tables import read_joint_file, write_table
    from armcal.identification.design import plan_poses
    from armcal.model.robot import load_robot

    if (args.n is None) == (args.add is None):
        raise ArmcalError("plan needs --n N (a new campaign) or --add K with --existing FILE (extend a measured one), not both")
    if (args.add is None) != (args.existing is None):
        raise ArmcalError("--add K and --existing FILE go together: the poses already measured and how many to add")
    check_out(args, "joints", args.robot, *(p for p in (args.candidates, args.existing) if p))
    robot = load_robot(args.robot, args.base_link, args.tip_link)
    candidates = None if args.candidates is None else read_joint_file(args.candidates, joint_units=args.joint_units, robot=robot)[0]
    existing = None if args.existing is None else read_joint_file(args.existing, joint_units=args.joint_units, robot=robot)[0]
    plan = plan_poses(robot, args.n if args.add is None else args.add, _settings(args), candidates=candidates, existing=existing)
    q = np.degrees(plan.q) if args.joint_units == "deg" else plan.q
    if robot.prismatic is not None and args.joint_units == "deg":  # a prismatic joint's column stays in mm
        lin = np.asarray(robot.prismatic)
        q[:, lin] = plan.q[:, lin]
    write_table(pd.DataFrame({c: q[:, i] for i, c in enumerate(joint_columns(robot.n_joints))}), args.out)
    record_output(args.out, "joints")
    mode = ("position only" if args.position_only else "full pose") + f", joint errors {plan.joint_errors}"
    if args.json:
        doc = {
            "robot": robot.name, "mode": mode, "joint_errors": plan.joint_errors, "criterion": plan.criterion, "out": str(args.out), "n_new": len(plan.q), "n_existing": len(plan.existing),
            "parameters": plan.parameters, "held": plan.held, "n_candidates": plan.n_candidates, "n_admissible": plan.n_admissible,
            "planned": plan.planned.to_dict(), "random": plan.random.to_dict(), "criterion_history": plan.history,
            **({"log_det_history": plan.history} if plan.criterion == "d" else {}),
        }
        print(json.dumps(doc))
    else:
        print(_table(plan, robot.name, mode))
        print(f"wrote {len(plan.q)} joint configurations (q1…q{robot.n_joints} {args.joint_units}) to {args.out}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("plan", help="choose the joint configurations to measure (I- or D-optimal design for the identification)")
    p.add_argument("--robot", required=True, help="nominal robot: built-in name, robot file or model directory (its base and tool frames)")
    urdf_opts(p)
    p.add_argument("--n", type=positive_int, help="number of poses of a new campaign")
    p.add_argument("--add", type=positive_int, help="with --existing: number of poses to add to a measured campaign")
    p.add_argument("--existing", help="joint or measurement file of the poses already measured (fixed in the design)")
    p.add_argument("--candidates", help="joint file of configurations to choose from (e.g. known collision-free); default: a random pool")
    p.add_argument(
        "--criterion",
        choices=("i", "d"),
        default="i",
        help="i: lowest mean position prediction variance over the admissible poses (the expected test RMSE; default); d: largest log det of the information",
    )
    p.add_argument("--position-only", action="store_true", help="plan for a position-only campaign (3 equations a pose)")
    p.add_argument("--joint-errors", choices=("auto", "none", "harmonics", "gravity", "all"), default="auto", help="joint-error model identified with the DH parameters (as calibrate --joint-errors); default auto: harmonics + gravity, which calibrate's default fits where the poses support them, unless the poses are too few to identify them (then none)")
    p.add_argument("--tool", type=_numbers(3, "x,y,z in mm"), help="target position in the flange frame, x,y,z mm (default: the robot file's tool)")
    p.add_argument("--tracker", type=_numbers(3, "x,y,z in mm"), help="tracker position in the robot base frame, x,y,z mm")
    p.add_argument("--max-distance", type=float, help="with --tracker: the target at most this far from the tracker (mm)")
    p.add_argument("--facing-deg", type=float, help="with --tracker: the tool z axis within this angle of the direction to the tracker (deg)")
    p.add_argument("--box", type=_numbers(6, "xmin,xmax,ymin,ymax,zmin,zmax in mm"), help="the target stays inside this box of the base frame, xmin,xmax,ymin,ymax,zmin,zmax mm")
    p.add_argument("--margin-deg", type=float, default=5.0, help="stay this far inside every joint limit (deg, default 5; the same number in mm on a prismatic joint)")
    p.add_argument("--pool", type=positive_int, default=3000, help="random candidates to choose from (default 3000)")
    p.add_argument("--passes", type=int, default=10, help="most exchange passes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seeds the candidate pool and the random comparison set")
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help="unit of the joint angles q1…qN in the files read and written (default deg)")
    p.add_argument("--json", action="store_true", help="print the result as a JSON object")
    p.add_argument("--out", required=True, help="joint file to write (q1…qN; .csv or .parquet)")
    force_opt(p)
    p.set_defaults(func=cmd_plan)
