"""``armcal compensate`` and ``armcal export``: the command-line side of :mod:`armcal.compensate`
and :mod:`armcal.export` (parsing only; heavy imports happen inside the commands).

::

    armcal compensate MODEL_DIR TARGETS --out FILE [--joints] [--joint-units deg|rad] [--session S]
                      [--frame base|tracker|work] [--work-object x,y,z,rx,ry,rz|FILE.toml]
                      [--configuration FLAGS] [--home q1,…,qN] [--hold-joint K ...] [--layout L] [--max-r95-mm X]
    armcal export MODEL_DIR --out DIR [--format urdf|toml|torchscript|ur-kinematics|dh-table|all]

``compensate`` prints one summary line (met / refused by reason / worst residual), and for an arm
with joints to spare a second one naming the posture its solutions keep; its exit status is 0
whether or not rows were refused (the ``status`` column says which), 2 for bad input.
"""

from __future__ import annotations

from armcal._io import output_dir, record_output
from armcal.cli.options import check_out, force_opt, label_column
from armcal.errors import ArmcalError

__all__ = ["register", "cmd_compensate", "cmd_export"]


def _home_rad(text, robot=None):
    """``--home q1,…,qN`` (deg; mm for a prismatic joint) in internal units (rad, mm), or None."""
    if text is None:
        return None
    import math

    from armcal.errors import DataError

    n = 6 if robot is None else robot.n_joints
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n:
        raise DataError(f"--home: expected {n} joint values q1,…,q{n} (deg; mm for a prismatic joint), found {text!r}")
    kinds = [False] * n if robot is None else [j.prismatic for j in robot.joints]
    return [v if p else math.radians(v) for v, p in zip(vals, kinds)]


def _joints_text(numbers) -> str:
    """``"joint 7"`` / ``"joints 1, 7"``."""
    return f"joint{'s' if len(numbers) > 1 else ''} {', '.join(map(str, numbers))}"


def cmd_compensate(args) -> int:
    from armcal.calibrator import load
    from armcal.compensate import compensate_poses, compensate_program, write_compensation

    check_out(args, "compensation", args.model, args.targets, args.robot)
    cal = load(args.model)
    cal.geometric_.robot.require_dh("armcal compensate")
    if args.joints:
        from armcal.data.tables import read_joint_file

        q, extra = read_joint_file(args.targets, joint_units=args.joint_units, layout=args.layout, robot=cal.geometric_.robot)  # a prismatic joint in mm
        target = args.target if args.target is not None else label_column(extra, "target")
        session = args.session if args.session is not None else label_column(extra, "session")
        res = compensate_program(cal, q, nominal_robot=args.robot, target=target, session=session, configuration=args.configuration, max_r95_mm=args.max_r95_mm,
                                 uncertainty=not args.no_r95, hold_joints=tuple(args.hold_joint))
        extra = extra.drop(columns=[c for c in ("session", "target") if c in extra.columns])
    else:
        from armcal.data.targets import read_target_file

        targets = read_target_file(args.targets, joint_units=args.joint_units, layout=args.layout, robot=cal.geometric_.robot)
        if args.target is not None:
            from dataclasses import replace

            targets = replace(targets, target=[args.target] * len(targets))
        res = compensate_poses(cal, targets, session=args.session, frame=args.frame, work_object=args.work_object, configuration=args.configuration,
                               home=_home_rad(args.home, cal.geometric_.robot), max_r95_mm=args.max_r95_mm, uncertainty=not args.no_r95, hold_joints=tuple(args.hold_joint))
        extra = targets.extra
        n = len(res.status)
        if n and res.info.get("rows_beyond_reach") == n:  # a frame mix-up, not a program: write nothing
            hint = "are they in the tracker frame of the calibration data? pass --frame tracker" if args.frame == "base" else f"check the targets' frame (--frame {args.frame})"
            raise ArmcalError(f"{args.targets}: every target lies beyond the arm's reach from its base ({res.reason[0]}); {hint}")
    write_compensation(res, args.out, extra=extra, prismatic=cal.geometric_.robot.prismatic)
    record_output(args.out, "compensation")
    print(f"{res.summary_line()}; wrote {args.out}")
    if "posture" in res.info:
        held = res.info.get("held_joints")
        print(f"posture: {res.info['posture']} (the robot has joints to spare for the targets)" + (f"; {_joints_text(held)} held" if held else ""))
    elif res.info.get("held_joints"):
        held = res.info["held_joints"]
        print(f"{_joints_text(held)} held where the start joints (or home) put {'them' if len(held) > 1 else 'it'}")
    if res.pos_r95_mm is None and not args.no_r95:
        print("note: this model has no uncertainty model (written before armcal stored one, or calibrated with --no-uncertainty): no pos_r95_mm column")
    return 0


def cmd_export(args) -> int:
    from armcal.export import CONTROLLER_FORMATS, FORMATS, accuracy_note, export_model, stored_heldout, to_ur_kinematics

    from pathlib import Path

    from armcal.calibrator import load

    cal = load(args.model)  # the model's own errors (and a frame it lacks) before the output's
    for kind, name, frames in (("target", args.target, cal.geometric_.tools), ("session", args.session, cal.geometric_.bases)):
        if name is not None and str(name) not in frames:
            raise ArmcalError(f"{kind} {name!r} is not in the model (it has {', '.join(frames)}); pick one of those")
    if args.format == "ur-kinematics":
        to_ur_kinematics(cal)  # a non-UR model is refused before the output is checked
    check_out(args, "export", args.model)
    formats = FORMATS if args.format == "all" else (args.format,)
    heldout = stored_heldout(args.model)
    with output_dir(args.out, "export") as tmp:
        written = {f: Path(args.out) / p.name for f, p in export_model(cal, tmp, formats, target=args.target, session=args.session, heldout=heldout).items()}
    print("wrote " + ", ".join(f"{f} {p}" for f, p in written.items()))
    if any(f in CONTROLLER_FORMATS for f in formats):
        print(accuracy_note(cal, heldout))
    return 0


def register(sub) -> None:
    """Add ``compensate`` and ``export`` to the ``armcal`` sub-command parser ``sub``."""
    p = sub.add_parser("compensate", help="joint commands that make the real arm reach desired poses (or a nominal program's intent)")
    p.add_argument("model", help="model directory (armcal calibrate --out)")
    p.add_argument("targets", help="desired poses x, y, z (mm) [qw, qx, qy, qz] [q1…q6 start joints] [session, target, configuration] in --frame; with --joints a joint program q1…q6")
    p.add_argument("--out", required=True, help="output file (.csv or .parquet): q1…q6 (deg), status, reason, solver_residual_mm, solver_residual_deg, configuration, orientation_source")
    p.add_argument("--frame", choices=("base", "tracker", "work"), default="base", help="frame of the target poses: the robot base frame (default, as in a robot program), the tracker frame of the calibration data, or a work object (--work-object)")
    p.add_argument("--work-object", default=None, help="with --frame work: the work object's pose in the base frame, x,y,z,rx,ry,rz (mm, deg; fixed-axis rpy) or a TOML file with xyz and rpy")
    p.add_argument("--configuration", default=None, help="arm configuration to keep, e.g. righty,epositive,wpositive (Staubli) or shoulder_left,elbow_up,wrist_down (UR); a subset leaves flags free (default: the file's configuration column, else the start joints', else the solution nearest --home)")
    p.add_argument("--home", default=None, help="q1,…,qN (deg; mm for a prismatic joint): without start joints the solution nearest to this pose is taken (default the robot file's home)")
    p.add_argument("--hold-joint", type=int, action="append", default=[], metavar="K",
                   help="keep joint K (1-based; repeatable) where the start joints, the program or --home put it, e.g. a linear track (--hold-joint 1) or a seven-axis arm's redundant axis")
    p.add_argument("--layout", default=None, help="column layout of TARGETS (a built-in layout or a layout TOML, as for measurements; default the native format)")
    p.add_argument("--joints", action="store_true", help="TARGETS is a joint-space program for the nominal controller: compensate it")
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help="unit of the q1…q6 columns read (default deg); the output is in deg")
    p.add_argument("--session", default=None, help="tracker session of every target (default: the file's session column, or the model's only one)")
    p.add_argument("--target", default=None, help="measured target (tool) of every row (default: the file's target column, or the model's first)")
    p.add_argument("--robot", default=None, help="with --joints: the controller's nominal robot (default the built-in robot the model was calibrated from)")
    p.add_argument("--max-r95-mm", type=float, default=None, metavar="X", help="refuse (status uncertain) the targets whose 95 %% position uncertainty radius pos_r95_mm is above X mm")
    p.add_argument("--no-r95", action="store_true", help="leave out the pos_r95_mm column (written by default when the model has an uncertainty model; its GP variance costs O(n²) a target in the n training poses)")
    force_opt(p)
    p.set_defaults(func=cmd_compensate)

    p = sub.add_parser("export", help="write a model as URDF, robot TOML and/or a standalone TorchScript file")
    p.add_argument("model", help="model directory")
    p.add_argument("--out", required=True, help="directory to write robot.urdf, robot.toml, model.pt into")
    p.add_argument("--format", choices=("urdf", "toml", "torchscript", "ur-kinematics", "dh-table", "all"), default="all",
                   help="all: urdf, toml and torchscript; ur-kinematics: ur_kinematics.yaml for the UR ROS drivers (UR arms only); dh-table: dh_table.csv")
    p.add_argument("--target", default=None, help="tool frame to export (default the model's first)")
    p.add_argument("--session", default=None, help="also export this session's base frame (URDF world link; TorchScript in the tracker frame)")
    force_opt(p)
    p.set_defaults(func=cmd_export)
