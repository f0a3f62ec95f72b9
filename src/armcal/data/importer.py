"""A campaign from the files a cell produces: a manifest pairs each robot joint log with the
tracker export measured alongside it, row by row.

The manifest is TOML; its paths are relative to the manifest's folder::

    layout = "leica"                 # the tracker exports' layout (a built-in name or a layout TOML)
    joint_units = "deg"              # of the joint logs: "deg" (default) or "rad"
    # joint_columns = ["A1", …]      # optional: the joint log's columns, base to flange
    [[part]]
    joints = "POINTS/theta.xlsx"     # the joint log: CSV, .xlsx or .ods, one row per tracker row
    measurements = "POINTS/Leica.csv"
    session = "station1"             # optional; a part without it is session "default"
    target = "tmac_a"                # optional; likewise "default"

Rows pair by order. A joint log's columns are found by name where the manifest does not give
them: ``q1…``, ``j1…``, ``joint_1…`` / ``joint1…``, ``A1…`` (KUKA), ``axis_1…``, each with an
optional unit suffix (``J1 [deg]``), or UR's ``actual_q_0…`` (RTDE, 0-based). The result is a
:class:`Measurements` in internal units whose ``extra`` holds the columns worth keeping —
``time`` (ISO 8601), ``u95_mm``, the layout's ``keep`` columns (``temperature_c``…), a
program's ``command`` / ``pose`` / ``cycle`` where the joint log has them, and
``source_file`` / ``source_row``: the tracker export (as the manifest names it) and its 1-based
data row, so every row of the campaign leads back to the line it was measured on.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from armcal.data import _columns as col
from armcal.data.layout import JOINT_UNITS, Layout, load_layout
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET, Measurements
from armcal.errors import DataError

__all__ = ["Part", "Manifest", "parse_manifest", "read_manifest", "find_joint_columns", "read_joint_log", "read_tracker_export", "import_campaign"]

_MANIFEST_KEYS = {"layout", "joint_units", "joint_columns", "part"}
_PART_KEYS = {"joints", "measurements", "session", "target", "joint_columns"}


@dataclass(frozen=True)
class Part:
    """One measured block: a joint log and the tracker export taken alongside it.

    Attributes:
        joints, measurements: the two files (absolute paths).
        name_joints, name_measurements: the paths as the manifest writes them (for messages and
            the campaign's ``source_file``).
        session, target: the labels of every row of the part.
        joint_columns: the joint log's columns, or None (found by name).
    """

    joints: Path
    measurements: Path
    name_joints: str
    name_measurements: str
    session: str = DEFAULT_SESSION
    target: str = DEFAULT_TARGET
    joint_columns: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Manifest:
    """A parsed import manifest (see the module docstring)."""

    source: Path
    layout: Layout
    joint_units: str
    parts: tuple[Part, ...]


def _text(value, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise DataError(f"{where}: expected a non-empty text, found {value!r}")
    return value.strip()


def _columns_list(value, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or len(value) < 2 or not all(isinstance(v, str) and v.strip() for v in value):
        raise DataError(f"{where}: expected a list of the joint log's column names, base to flange, found {value!r}")
    return tuple(v.strip() for v in value)


def _part(row, i: int, folder: Path, src: str, joint_columns) -> Part:
    where = f"{src}: part {i}"
    if not isinstance(row, dict):
        raise DataError(f"{where}: expected a [[part]] table with joints and measurements, found {row!r}")
    unknown = set(row) - _PART_KEYS
    if unknown:
        raise DataError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; expected {', '.join(sorted(_PART_KEYS))}")
    files = {}
    for key in ("joints", "measurements"):
        if key not in row:
            raise DataError(f"{where}: missing '{key}' (the {'joint log' if key == 'joints' else 'tracker export'}, a path relative to the manifest)")
        name = _text(row[key], f"{where}: {key}")
        path = (folder / name).resolve()
        if not path.is_file():
            raise DataError(f"{where}: {key} file {name!r} not found (looked for {path}; paths are relative to the manifest)")
        files[key] = (name, path)
    cols = _columns_list(row["joint_columns"], f"{where}: joint_columns") if "joint_columns" in row else joint_columns
    return Part(
        joints=files["joints"][1],
        measurements=files["measurements"][1],
        name_joints=files["joints"][0],
        name_measurements=files["measurements"][0],
        session=_text(row["session"], f"{where}: session") if "session" in row else DEFAULT_SESSION,
        target=_text(row["target"], f"{where}: target") if "target" in row else DEFAULT_TARGET,
        joint_columns=cols,
    )


def _manifest_layout(spec, folder: Path, src: str) -> Layout:
    name = _text(spec, f"{src}: layout")
    local = folder / name
    layout = load_layout(local if local.is_file() else name)
    if not layout.tracker_only:
        raise DataError(f"{src}: layout {layout.name} maps joint columns, so it describes a whole campaign, not a tracker export; "
                        "read such a file directly (--layout), or give a tracker layout here (e.g. leica)")
    return layout


def parse_manifest(text: str, source: str | Path) -> Manifest:
    """A :class:`Manifest` from the text of a manifest at ``source`` (paths resolve against its
    folder); raises :class:`DataError` with the reason."""
    source = Path(source)
    src = str(source)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{src}: not valid TOML ({exc})") from None
    unknown = set(doc) - _MANIFEST_KEYS
    if unknown:
        raise DataError(f"{src}: unknown key(s) {', '.join(sorted(unknown))}; expected layout, joint_units, joint_columns and [[part]] tables")
    if "layout" not in doc:
        raise DataError(f"{src}: missing 'layout': the tracker exports' layout, a built-in name (e.g. leica) or a layout TOML")
    folder = source.resolve().parent
    layout = _manifest_layout(doc["layout"], folder, src)
    units = doc.get("joint_units", "deg")
    if units not in JOINT_UNITS:
        raise DataError(f"{src}: joint_units must be 'deg' or 'rad', found {units!r}")
    joint_columns = _columns_list(doc["joint_columns"], f"{src}: joint_columns") if "joint_columns" in doc else None
    rows = doc.get("part")
    if not isinstance(rows, list) or not rows:
        raise DataError(f"{src}: no [[part]] tables; each pairs a joint log (joints = ...) with a tracker export (measurements = ...)")
    parts = tuple(_part(row, i, folder, src, joint_columns) for i, row in enumerate(rows, start=1))
    return Manifest(source=source, layout=layout, joint_units=units, parts=parts)


def read_manifest(path: str | Path) -> Manifest:
    """The manifest at ``path`` (see the module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: manifest not found (expected a TOML file with layout and [[part]] tables)")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read the manifest ({exc})") from None
    return parse_manifest(text, path)


# --------------------------------------------------------------------------- joint logs

_JOINT_NAME = re.compile(r"(q|j|joint[ _]?|a|axis[ _]?|actual_q_)(\d+)(?:\s*[\[(][^\])]*[\])])?")


def find_joint_columns(names: list[str]) -> tuple[str, ...] | None:
    """The joint columns of a joint log's header, base to flange, found by name (see the module
    docstring), or None where no family of names numbers two or more joints from 1 (0 for
    ``actual_q_``) without a gap. Two families raise: the manifest must say which."""
    families: dict[str, dict[int, str]] = {}
    for n in names:
        m = _JOINT_NAME.fullmatch(" ".join(str(n).split()).casefold())
        if m:
            prefix = m.group(1).replace(" ", "_").rstrip("_")
            families.setdefault(prefix, {})[int(m.group(2))] = n
    found = {}
    for prefix, cols in families.items():
        first = 0 if prefix == "actual_q" else 1
        k = first
        while k in cols:
            k += 1
        if k - first >= 2:
            found[prefix] = tuple(cols[i] for i in range(first, k))
    if len(found) > 1:
        shown = "; ".join(", ".join(v) for v in found.values())
        raise DataError(f"two sets of joint-like columns ({shown}); say which with joint_columns = [...] in the manifest")
    return next(iter(found.values()), None)


def _decimal_of(df: pd.DataFrame, cols) -> str:
    """The decimal mark of a joint log: ',' where its joint cells hold a comma (a German-locale
    log split at ';' or a tab: a comma-separated file leaves none in a cell), else '.'."""
    cells = df[list(cols)].astype(str)
    return "," if cells.apply(lambda s: s.str.contains(",", regex=False)).to_numpy().any() else "."


PROGRAM_COLUMNS = ("command", "pose", "cycle")
"""Columns of a joint log that armcal's own programs write (``armcal iso9283 program``), kept
in the campaign so that the measured result pairs with its program row by row."""


def read_joint_log(path: Path, joint_units: str, joint_columns=None, *, name: str | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """(N, n) joint values in **rad** from a robot's joint log (CSV, .xlsx or .ods; its first row
    the header), the columns ``joint_columns`` or those found by name; and its
    :data:`PROGRAM_COLUMNS` (an empty frame where it has none)."""
    name = name or str(path)
    df, _ = col.read_raw(path, Layout(native=True, encoding="latin-1"), set())
    cols = tuple(joint_columns) if joint_columns else find_joint_columns([str(c) for c in df.columns])
    if cols is None:
        raise DataError(f"{name}: no joint columns found by name (q1…, j1…, joint_1…, A1…, actual_q_0…); found: {', '.join(map(str, df.columns[:20]))}; "
                        "name them with joint_columns = [...] in the manifest")
    col.require_columns(df, cols, path, "the joint log's joint columns")
    q = col.numeric_columns(df, cols, path, _decimal_of(df, cols))
    kept = df[[c for c in PROGRAM_COLUMNS if c in df.columns and c not in cols]].reset_index(drop=True)
    for c in kept.columns:  # a spreadsheet's 1.0 is the pose or cycle 1; names (P1) stay text
        num = pd.to_numeric(kept[c], errors="coerce")
        if num.notna().all() and np.all(num == np.round(num)):
            kept[c] = num.astype(np.int64)
    return col.joints_to_rad(q, joint_units, path), kept


# --------------------------------------------------------------------------- tracker exports


@dataclass(frozen=True)
class TrackerRows:
    """The rows of one tracker export in internal units.

    Attributes:
        position: (N, 3) mm, tracker frame.
        rotation: (N, 3, 3) or None (position-only export).
        kept: the layout's kept columns (``u95_mm``, ``time``, …), index 0..N-1.
        rows: (N,) the 1-based data row of each.
    """

    position: np.ndarray
    rotation: np.ndarray | None
    kept: pd.DataFrame
    rows: np.ndarray


def read_tracker_export(path: Path, layout: Layout) -> TrackerRows:
    """The points of a tracker export read through a tracker ``layout`` (no joint columns)."""
    df, decimal = col.read_raw(path, layout, layout.columns_read_as_text())
    col.require_columns(df, layout.position, path, f"positions of layout {layout.name}", layout=layout)
    form, ocols = layout.orientation, layout.orientation_columns
    if form != "none" and (not any(c in df.columns for c in ocols) or col.all_empty(df, [c for c in ocols if c in df.columns])):
        form, ocols = "none", ()  # a reflector campaign: the export without, or with empty, probe columns
    if form != "none":
        col.require_columns(df, ocols, path, f"orientation of layout {layout.name}", layout=layout)
    position = col.position_to_mm(col.numeric_columns(df, layout.position, path, decimal), layout.position_units, path)
    rotation = col.read_rotations(df, layout, form, ocols, path, decimal)
    return TrackerRows(position=position, rotation=rotation, kept=col.kept_columns(df, layout, path, decimal), rows=np.arange(1, len(df) + 1))


# --------------------------------------------------------------------------- the campaign


def _read_part(part: Part, manifest: Manifest) -> Measurements:
    q, program = read_joint_log(part.joints, manifest.joint_units, part.joint_columns, name=part.name_joints)
    pts = read_tracker_export(part.measurements, manifest.layout)
    if len(q) != len(pts.position):
        raise DataError(f"{manifest.source}: {part.name_joints} has {len(q)} joint rows but {part.name_measurements} has {len(pts.position)} measured points; "
                        "rows pair by order, so the two files need one row per pose each (remove the extra rows, or split the part)")
    extra = pd.concat([program, pts.kept], axis=1)
    extra["source_file"] = part.name_measurements
    extra["source_row"] = pts.rows
    return Measurements(q=q, position=pts.position, rotation=pts.rotation, session=np.full(len(q), part.session, dtype=object),
                        target=np.full(len(q), part.target, dtype=object), extra=extra, source=part.name_measurements)


def import_campaign(manifest: Manifest | str | Path) -> Measurements:
    """The campaign of a manifest: each part's joint log paired row by row with its tracker
    export, the parts in the manifest's order (see the module docstring)."""
    man = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    parts = [_read_part(p, man) for p in man.parts]
    widths = {p.q.shape[1] for p in parts}
    if len(widths) > 1:
        shown = ", ".join(f"{m.source} {m.q.shape[1]}" for m in parts)
        raise DataError(f"{man.source}: the joint logs have different joint counts ({shown}); every part must log the same arm")
    with_rot = [p.has_orientation for p in parts]
    if any(with_rot) and not all(with_rot):
        bare = ", ".join(p.source for p in parts if not p.has_orientation)
        raise DataError(f"{man.source}: {bare} hold(s) positions only while the other exports carry the probe's orientation; "
                        "import them as two campaigns (or calibrate position-only with the orientation left out)")
    extra = pd.concat([p.extra for p in parts], ignore_index=True)
    return Measurements(
        q=np.concatenate([p.q for p in parts]),
        position=np.concatenate([p.position for p in parts]),
        rotation=np.concatenate([p.rotation for p in parts]) if all(with_rot) else None,
        session=np.concatenate([p.session for p in parts]),
        target=np.concatenate([p.target for p in parts]),
        extra=extra,
        source=str(man.source),
        meta={"layout": man.layout.name, "native": False, "joint_units": man.joint_units, "orientation": "quaternion" if all(with_rot) else "none"},
    )
