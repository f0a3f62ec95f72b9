"""``armcal split``: a seeded train / test split of a measurement file, stratified by ``session``
and ``target`` (parsing and the two writes; the split is :func:`armcal.data.splits.stratified_split`).

::

    armcal split DATA --test 0.2 --seed S --out-train TRAIN --out-test TEST [--layout L] [--joint-units U]
"""

from __future__ import annotations

import argparse

from armcal._io import record_output
from armcal.cli.options import check_out, data_opts, force_opt, read_data
from armcal.errors import ArmcalError

__all__ = ["register"]


def cmd_split(args) -> int:
    from armcal.data.splits import stratified_split
    from armcal.data.tables import write_measurements

    if args.out_train == args.out_test:
        raise ArmcalError("--out-train and --out-test name the same file; give two names")
    check_out(args, "measurements", args.data, path=args.out_train, option="--out-train")
    check_out(args, "measurements", args.data, path=args.out_test, option="--out-test")
    meas = read_data(args)
    train, test = stratified_split(meas, args.test, args.seed)
    if train.n == 0 or test.n == 0:
        raise ArmcalError(f"a {args.test:g} test share of {meas.n} poses leaves {train.n} training and {test.n} test poses; use more data or another --test")
    units = "deg" if args.layout else args.joint_units  # a foreign layout is written in the native format
    write_measurements(train, args.out_train, joint_units=units)
    write_measurements(test, args.out_test, joint_units=units)
    record_output(args.out_train, "measurements")
    record_output(args.out_test, "measurements")
    groups = len({(s, t) for s, t in zip(meas.session, meas.target)})
    print(f"split {meas.n} poses ({groups} session × target group{'s' if groups != 1 else ''}, seed {args.seed}): {train.n} to {args.out_train}, {test.n} to {args.out_test} (joints in {units})")
    return 0


def _share(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a share between 0 and 1, found {text!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a share between 0 and 1, found {v:g}")
    return v


def register(sub) -> None:
    """Add ``split`` to the ``armcal`` sub-command parser ``sub``."""
    p = sub.add_parser("split", help="seeded train/test split of a measurement file, stratified by session and target")
    p.add_argument("data", help="measurement file (.csv or .parquet)")
    p.add_argument("--test", type=_share, required=True, help="share of each session × target group that goes to the test file (e.g. 0.2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-train", required=True, help="training measurement file to write")
    p.add_argument("--out-test", required=True, help="test measurement file to write")
    force_opt(p)
    data_opts(p)
    p.set_defaults(func=cmd_split)
