"""``armcal import``: a campaign in the native format from the files a cell produces (a
manifest pairing each joint log with its tracker export; :mod:`armcal.data.importer`).

::

    armcal import MANIFEST --out campaign.csv [--force]
"""

from __future__ import annotations

from armcal._io import record_output
from armcal.cli.options import check_out, force_opt

__all__ = ["register"]


def cmd_import(args) -> int:
    from armcal.data.importer import import_campaign, read_manifest
    from armcal.data.tables import write_measurements

    manifest = read_manifest(args.manifest)
    check_out(args, "measurements", args.manifest, *(p.joints for p in manifest.parts), *(p.measurements for p in manifest.parts))
    meas = import_campaign(manifest)
    write_measurements(meas, args.out, joint_units="deg")
    record_output(args.out, "measurements")
    form = "positions and orientations" if meas.has_orientation else "positions only"
    groups = ", ".join(f"{s}/{t} {int(((meas.session == s) & (meas.target == t)).sum())}" for s, t in dict.fromkeys(zip(meas.session, meas.target)))
    kept = [c for c in meas.extra.columns if c not in ("source_file", "source_row")]
    print(f"imported {meas.n} poses from {len(manifest.parts)} part(s) ({form}; session/target: {groups}) to {args.out} "
          f"(joints in deg, positions in mm{'; kept: ' + ', '.join(kept) if kept else ''}; source_file and source_row name each row's tracker line)")
    return 0


def register(sub) -> None:
    """Add ``import`` to the ``armcal`` sub-command parser ``sub``."""
    p = sub.add_parser("import", help="a campaign from a cell's files: joint logs paired with tracker exports by a TOML manifest")
    p.add_argument("manifest", help="import manifest (TOML): layout, joint_units and one [[part]] per joint log + tracker export; see docs/data-format.md")
    p.add_argument("--out", required=True, help="campaign file to write in the native format (.csv or .parquet)")
    force_opt(p)
    p.set_defaults(func=cmd_import)
