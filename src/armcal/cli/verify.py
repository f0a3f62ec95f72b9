"""``armcal iso9283``: ISO 9283 pose accuracy and repeatability of a cycles file (parsing only; the
library is imported inside the command)."""

from __future__ import annotations

import json

from armcal.errors import ArmcalError

__all__ = ["register"]


def cmd_iso9283(args) -> int:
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
    report = iso9283_report(read_cycles(args.data), frames, source=str(args.data))
    print(json.dumps(report_to_dict(report), indent=1) if args.json else format_report(report))
    return 0


def register(sub) -> None:
    p = sub.add_parser("iso9283", help="ISO 9283 pose accuracy (AP) and repeatability (RP) of cycles at commanded poses")
    p.add_argument("data", help="cycles file: pose, cycle, x_cmd, y_cmd, z_cmd, x, y, z (mm), optional qw_cmd…qz_cmd, qw…qz, session, command")
    p.add_argument("--model", help="model directory: map the attained poses from the tracker frame into its robot base frame first")
    p.add_argument("--truth", help="truth file of a virtual arm: map the attained poses with its true base frame")
    p.add_argument("--json", action="store_true", help='print {"poses": {...}} (or {"commands": {...}} with a command column) as JSON')
    p.set_defaults(func=cmd_iso9283)
