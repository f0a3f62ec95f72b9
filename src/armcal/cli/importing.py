"""``armcal import``: a campaign in the native format from the files a cell produces (a
manifest pairing each joint log with its tracker export; :mod:`armcal.data.importer`).

::

    armcal import MANIFEST --out campaign.csv [--detect-sessions] [--detect-targets --robot R] [--force]
"""

from __future__ import annotations

from armcal._io import record_output
from armcal.cli.options import check_out, force_opt
from armcal.errors import ArmcalError

__all__ = ["register"]


def cmd_import(args) -> int:
    from armcal.data.importer import import_campaign, read_manifest
    from armcal.data.tables import write_measurements

    detect = [k for k, on in (("station", args.detect_sessions), ("mount", args.detect_targets)) if on]
    if detect and not args.robot:
        raise ArmcalError("--detect-sessions and --detect-targets fit the robot to the rows: name it with --robot (a built-in name or a robot file)")
    manifest = read_manifest(args.manifest)
    check_out(args, "measurements", args.manifest, args.robot, *(p.joints for p in manifest.parts), *(p.measurements for p in manifest.parts))
    meas = import_campaign(manifest)
    if detect:
        meas = _detect(meas, args.robot, detect)
    write_measurements(meas, args.out, joint_units="deg")
    record_output(args.out, "measurements")
    form = "positions and orientations" if meas.has_orientation else "positions only"
    groups = ", ".join(f"{s}/{t} {int(((meas.session == s) & (meas.target == t)).sum())}" for s, t in dict.fromkeys(zip(meas.session, meas.target)))
    kept = [c for c in meas.extra.columns if c not in ("source_file", "source_row")]
    print(f"imported {meas.n} poses from {len(manifest.parts)} part(s) ({form}; session/target: {groups}) to {args.out} "
          f"(joints in deg, positions in mm{'; kept: ' + ', '.join(kept) if kept else ''}; source_file and source_row name each row's tracker line)")
    return 0


def _detect(meas, robot_spec, kinds: list[str]):
    """``meas`` with the stations and mounts of ``kinds`` found in it labelled apart (the others
    found are named, not labelled); says what it found."""
    from dataclasses import replace

    from armcal.identification.groups import describe_findings, find_groups, group_labels
    from armcal.model.robot import load_robot

    found = find_groups(meas, load_robot(robot_spec))
    use = [f for f in found if f.kind in kinds]
    left = [f for f in found if f.kind not in kinds]
    if use:
        session, target = group_labels(meas, use)
        meas = replace(meas, session=session, target=target, meta=dict(meas.meta))
        print(f"found and labelled: {describe_findings(use)}")
    else:
        print("found no " + " and no ".join("tracker station" if k == "station" else "probe mount" for k in kinds) + " change: every session and target fits one frame")
    if left:
        flag = " and ".join(sorted({"--detect-sessions" if f.kind == "station" else "--detect-targets" for f in left}))
        print(f"also found, not labelled: {describe_findings(left)} (import with {flag} to label them)")
    return meas


def register(sub) -> None:
    """Add ``import`` to the ``armcal`` sub-command parser ``sub``."""
    p = sub.add_parser("import", help="a campaign from a cell's files: joint logs paired with tracker exports by a TOML manifest")
    p.add_argument("manifest", help="import manifest (TOML): layout, joint_units and one [[part]] per joint log + tracker export; see docs/data-format.md")
    p.add_argument("--out", required=True, help="campaign file to write in the native format (.csv or .parquet)")
    p.add_argument("--detect-sessions", action="store_true", help="find tracker stations pooled under one session (contiguous rows that need their own base frame) and label them <session>-1, -2, …")
    p.add_argument("--detect-targets", action="store_true", help="find probe mounts pooled under one target (contiguous rows that need their own tool frame) and label them <target>-1, -2, …")
    p.add_argument("--robot", default=None, help="the arm the detection fits (a built-in name or a robot file); needed by --detect-*")
    force_opt(p)
    p.set_defaults(func=cmd_import)
