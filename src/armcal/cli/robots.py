"""``armcal robots`` and ``armcal simulate``: the built-in robots and the virtual robot (parsing
only; the library is imported inside the commands)."""

from __future__ import annotations

from armcal._io import record_output
from armcal.cli.options import check_out, force_opt, label_column, positive_float
from armcal.errors import ArmcalError

__all__ = ["register"]


def cmd_robots(args) -> int:
    from armcal.model.robot import builtin_robots, load_robot, robot_table, robot_to_toml

    if args.action == "show":
        if not args.name:
            raise ArmcalError("robots show needs a robot: a built-in name, a robot file or a model directory")
        robot = load_robot(args.name)
        if args.toml:
            print(robot_to_toml(robot, header=f"robot file from 'armcal robots show {args.name} --toml'; lengths mm, angles deg"), end="")
        else:
            print(robot_table(robot))
        return 0
    if args.toml:
        raise ArmcalError("--toml goes with 'armcal robots show NAME'")
    for name in builtin_robots():
        r = load_robot(name)
        kinds = "".join("P" if j.prismatic else "R" for j in r.joints)
        print(f"{name:<18} {r.convention:<9} {kinds:<8} parallel links: {', '.join(str(i + 1) for i in r.parallel_links()) or '-'}")
    return 0


def cmd_simulate(args) -> int:
    from armcal.data.tables import read_joint_file, write_measurements
    from armcal.simulate import load_truth, play, save_truth, simulate, truth_path_for

    if args.protocol == "iso9283":
        from armcal.data.tables import write_table
        from armcal.iso9283 import cube_test

        if not args.truth:
            raise ArmcalError("simulate --protocol iso9283 needs --truth TRUTH (the virtual arm of an earlier armcal simulate)")
        check_out(args, "measurements", args.truth, *([args.model] if args.model else []))
        df = cube_test(load_truth(args.truth), args.model, cycles=args.cycles, seed=args.seed, noise=not args.no_noise)
        write_table(df, args.out)
        record_output(args.out, "measurements")
        print(f"wrote the ISO 9283 cube test ({args.cycles} cycles of P1-P5, {', '.join(dict.fromkeys(df['command']))} commands) to {args.out}")
        return 0
    if args.truth:
        if not args.joints:
            raise ArmcalError("simulate --truth needs --joints FILE (the joint commands to play)")
        check_out(args, "measurements", args.truth, args.joints)
        truth = load_truth(args.truth)
        q, extra = read_joint_file(args.joints, joint_units=args.joint_units, robot=truth.robot)
        session = label_column(extra, "session")
        target = label_column(extra, "target")
        meas = play(truth, q, session=session, target=target, seed=args.seed, noise=not args.no_noise, noise_spread=args.noise_spread, u95=args.u95)
        write_measurements(meas, args.out, prismatic=truth.robot.prismatic)
        record_output(args.out, "measurements")
        print(f"wrote {meas.n} measured poses to {args.out}")
        return 0
    if args.robot is None or args.n is None:
        raise ArmcalError("simulate needs --robot and --n (or --truth and --joints to play joint commands)")
    if args.protocol == "paper" and (args.sessions > 1 or args.targets > 1):
        raise ArmcalError(f"--protocol paper has one session and one target (the nominal frames), found --sessions {args.sessions} --targets {args.targets}; use --protocol realistic for several")
    from armcal.model.robot import load_robot

    tp = truth_path_for(args.out)
    check_out(args, "measurements", args.robot)
    check_out(args, "truth", args.robot, path=tp, option="truth file")
    meas, truth = simulate(load_robot(args.robot), args.protocol, args.n, seed=args.seed, n_sessions=args.sessions, n_targets=args.targets, orientation=not args.position_only,
                           noise_spread=args.noise_spread, u95=args.u95)
    write_measurements(meas, args.out, prismatic=truth.robot.prismatic)
    save_truth(truth, tp)
    record_output(args.out, "measurements")
    record_output(tp, "truth")
    print(f"wrote {meas.n} poses ({args.protocol} protocol, seed {args.seed}) to {args.out}; truth in {tp}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("robots", help="list the built-in robots, or show one's DH table")
    p.add_argument("action", nargs="?", choices=("list", "show"), default="list")
    p.add_argument("name", nargs="?", help="built-in name, robot file or model directory")
    p.add_argument("--toml", action="store_true", help="with show: print the robot file (TOML) to start your own from")
    p.set_defaults(func=cmd_robots)

    p = sub.add_parser("simulate", help="write a simulated measurement campaign (and its truth), or play joints on a simulated arm")
    p.add_argument("--robot", help="nominal robot: built-in name or robot file")
    p.add_argument("--protocol", choices=("paper", "realistic", "iso9283"), default="realistic", help="iso9283: the ISO 9283 cube test on the arm of --truth")
    p.add_argument("--n", type=int, help="number of poses")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sessions", type=int, default=1, help="tracker placements (each its own base frame)")
    p.add_argument("--targets", type=int, default=1, help="measured targets (each its own tool frame)")
    p.add_argument("--position-only", action="store_true", help="write no orientation columns")
    p.add_argument("--truth", help="a truth file written by an earlier simulate: play --joints on that arm")
    p.add_argument("--joints", help="joint commands to play (q1…q6, see --joint-units)")
    p.add_argument("--no-noise", action="store_true", help="with --truth: noise-free measurements")
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg")
    p.add_argument("--noise-spread", type=positive_float, default=1.0, metavar="K", help="each point's tracker noise σ times K^u, u ~ U(0, 1) per point (default 1: the distance law alone)")
    p.add_argument("--u95", action="store_true", help="write each point's u95_mm (95 %% expanded uncertainty, 2.7955 σ of the noise it was drawn with)")
    p.add_argument("--model", help="with --protocol iso9283: a calibration of the arm; adds compensated commands")
    p.add_argument("--cycles", type=int, default=30, help="with --protocol iso9283: cycles of P1-P5")
    p.add_argument("--out", required=True, help="measurement file to write (.csv or .parquet)")
    force_opt(p)
    p.set_defaults(func=cmd_simulate)
