"""``armcal iso9283``: the ISO 9283 cube test as a program for a real arm (``armcal iso9283
program``), and pose accuracy and repeatability of a cycles file or of a campaign measured from
that program (parsing only; the library is imported inside the command)."""

from __future__ import annotations

import json

from armcal._io import record_output
from armcal.cli.options import check_out, data_opts, force_opt, positive_int
from armcal.cli.plan import _numbers
from armcal.errors import ArmcalError

__all__ = ["register"]

_PROGRAM_ONLY = ("robot", "target", "session", "edge_mm", "centre_mm", "rpy_deg", "configuration", "margin_deg", "min_z", "clearance", "out")


def cmd_program(args) -> int:
    from armcal.iso9283 import CubeSettings, compensated_joints, cube_program, program_table
    from armcal.data.tables import write_table

    if args.program:
        raise ArmcalError("--program goes with 'armcal iso9283 FILE' (a measured campaign of the program), not with 'armcal iso9283 program'")
    if args.truth:
        raise ArmcalError("iso9283 program takes --robot or --model (a real arm's program), not --truth; simulate --protocol iso9283 plays it on a virtual arm")
    if (args.robot is None) == (args.model is None):
        raise ArmcalError("iso9283 program needs --robot R (nominal commands) or --model DIR (its nominal robot and tool, and compensated commands), one of them")
    if not args.out:
        raise ArmcalError("iso9283 program needs --out FILE (the program to write: .csv or .parquet)")
    check_out(args, "joints", *(p for p in (args.robot, args.model) if p))
    settings = CubeSettings(cycles=args.cycles, edge_mm=args.edge_mm, centre_mm=args.centre_mm, rpy_deg=args.rpy_deg, configuration=args.configuration,
                            margin_deg=5.0 if args.margin_deg is None else args.margin_deg, min_z_mm=args.min_z, clearance_mm=args.clearance)
    cal = None
    if args.model:
        from armcal.calibrator import load

        cal = load(args.model)
        if cal.nominal_robot_ is None:
            raise ArmcalError(f"{args.model}: this model does not keep its nominal robot (written by an older armcal); give --robot instead")
        tool = cal.geometric_.tools[cal.geometric_.resolve_targets(args.target, 1)[0]]
        program = cube_program(cal.nominal_robot_, tool=tool, settings=settings)
        q_c = compensated_joints(cal, program, args.session, args.target)
    else:
        from armcal.model.robot import load_robot

        program = cube_program(load_robot(args.robot), settings=settings)
        q_c = None
    write_table(program_table(program, q_c), args.out)
    record_output(args.out, "joints")
    if args.json:
        print(json.dumps(program.summary() | {"commands": ["nominal"] + (["compensated"] if q_c is not None else []), "out": str(args.out)}))
        return 0
    print(f"ISO 9283 cube test of {program.robot}: edge {program.edge_mm:g} mm, centre {program.centre_mm.tolist()} mm (robot base frame), "
          f"configuration {program.configuration or f'branch {program.branch}'}; smallest σ ratio {program.singular_ratio:.3f}, "
          f"joints at least {program.limit_margin_deg:.1f} deg inside their limits")
    for name, p in zip(program.names, program.P):
        print(f"  {name}: x {p[0]:9.2f}  y {p[1]:9.2f}  z {p[2]:9.2f} mm")
    kinds = "nominal" + (" and compensated" if q_c is not None else "")
    print(f"wrote {program.settings.cycles} cycles of P1-P5 ({kinds} joint commands q1…q6 deg, poses x_cmd…qz_cmd) to {args.out}")
    return 0


def cmd_iso9283(args) -> int:
    if args.data == "program":
        return cmd_program(args)
    given = [f"--{k.replace('_', '-')}" for k in _PROGRAM_ONLY if getattr(args, k) not in (None, False)]
    if given:
        raise ArmcalError(f"{', '.join(given)} go(es) with 'armcal iso9283 program'; 'armcal iso9283 FILE' evaluates a measured file")
    from armcal.iso9283 import format_report, iso9283_report, read_cycles, report_to_dict

    if args.model and args.truth:
        raise ArmcalError("iso9283 takes --model or --truth (the frames that map the attained poses into the robot base frame), not both")
    frames = None
    if args.model:
        from armcal.calibrator import load

        frames = load(args.model).geometric_
    elif args.truth:
        from armcal.iso9283 import truth_frames
        from armcal.simulate import load_truth

        frames = truth_frames(load_truth(args.truth))
    if args.program:
        from armcal.cli.options import read_data
        from armcal.iso9283 import cycles_from_measurements, read_program

        program = read_program(args.program)
        df = cycles_from_measurements(read_data(args), program, source=str(args.data))
    else:
        df = read_cycles(args.data)
    report = iso9283_report(df, frames, source=str(args.data))
    print(json.dumps(report_to_dict(report), indent=1) if args.json else format_report(report))
    return 0


def register(sub) -> None:
    p = sub.add_parser("iso9283", help="ISO 9283 pose accuracy (AP) and repeatability (RP): 'iso9283 program' writes the cube test for an arm, 'iso9283 FILE' evaluates one")
    p.add_argument("data", help="'program' (write the cube test), or the file to evaluate: a cycles file (pose, cycle, x_cmd, y_cmd, z_cmd, x, y, z mm, optional qw_cmd…qz_cmd, qw…qz, "
                                "session, command), or with --program a measured campaign of that program (ordinary measurements; a file named 'program': ./program)")
    p.add_argument("--program", help="with FILE: the program (from armcal iso9283 program) that FILE's measurements ran; rows pair by pose/cycle columns, else by joints")
    p.add_argument("--model", help="with FILE: model directory whose base frame maps the attained poses from the tracker frame into the robot base frame; "
                                   "with program: its nominal robot and tool, and compensated commands too")
    p.add_argument("--truth", help="with FILE: truth file of a virtual arm: map the attained poses with its true base frame")
    p.add_argument("--json", action="store_true", help='print {"poses": {...}} (or {"commands": {...}} with a command column) as JSON; with program: the cube and its poses')
    p.add_argument("--robot", help="with program: the nominal robot (built-in name or robot file) whose controller runs the program; its tool")
    p.add_argument("--target", help="with program --model: the model's target (tool) the poses are for (default its first)")
    p.add_argument("--session", help="with program --model: the session whose compensation to use (default its first)")
    p.add_argument("--cycles", type=positive_int, default=30, help="with program: cycles of P1-P5 (default 30, as the standard)")
    p.add_argument("--edge-mm", type=float, help="with program and --centre-mm: this cube (checked) instead of the largest one found")
    p.add_argument("--centre-mm", type=_numbers(3, "x,y,z in mm"), help="with program and --edge-mm: the cube's centre, x,y,z mm in the robot base frame")
    p.add_argument("--rpy-deg", type=_numbers(3, "roll,pitch,yaw in deg"), help="with program: the target's fixed-axis roll,pitch,yaw (deg) at every pose (default: the flange pointing down)")
    p.add_argument("--configuration", help="with program: the configuration flags to hold (e.g. righty,epositive or elbow_up,wrist_down; default any)")
    p.add_argument("--margin-deg", type=float, help="with program: every joint this far inside its limits (deg, default 5)")
    p.add_argument("--min-z", type=float, help="with program: no cube corner below this height (mm, robot base frame: the table or floor)")
    p.add_argument("--clearance", type=float, help="with program: the cube keeps this horizontal distance (mm) from axis 1 (default 0.2 × the reach)")
    p.add_argument("--out", help="with program: the program file to write (.csv or .parquet)")
    force_opt(p)
    data_opts(p)
    p.set_defaults(func=cmd_iso9283)
