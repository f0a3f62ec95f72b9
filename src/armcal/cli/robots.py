"""``armcal robots`` and ``armcal simulate``: the built-in robots and the virtual robot (parsing
only; the library is imported inside the commands)."""

from __future__ import annotations

from armcal.cli.options import label_column
from armcal.errors import ArmcalError

__all__ = ["register"]


def cmd_robots(args) -> int:
    from armcal.model.robot import builtin_robots, load_robot, robot_table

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
    from armcal.data.tables import read_joint_file, write_measurements
    from armcal.simulate import load_truth, play, save_truth, simulate, truth_path_for

    if args.truth:
        if not args.joints:
            raise ArmcalError("simulate --truth needs --joints FILE (the joint commands to play)")
        truth = load_truth(args.truth)
        q, extra = read_joint_file(args.joints, joint_units=args.joint_units)
        session = label_column(extra, "session")
        target = label_column(extra, "target")
        meas = play(truth, q, session=session, target=target, seed=args.seed, noise=not args.no_noise)
        write_measurements(meas, args.out)
        print(f"wrote {meas.n} measured poses to {args.out}")
        return 0
    if args.robot is None or args.n is None:
        raise ArmcalError("simulate needs --robot and --n (or --truth and --joints to play joint commands)")
    from armcal.model.robot import load_robot

    meas, truth = simulate(load_robot(args.robot), args.protocol, args.n, seed=args.seed, n_sessions=args.sessions, n_targets=args.targets, orientation=not args.position_only)
    tp = truth_path_for(args.out)
    write_measurements(meas, args.out)
    save_truth(truth, tp)
    print(f"wrote {meas.n} poses ({args.protocol} protocol, seed {args.seed}) to {args.out}; truth in {tp}")
    return 0


def register(sub) -> None:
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
