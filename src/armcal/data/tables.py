"""Measurement, joint and target files: reading, validation and writing.

The native armcal format (see ``docs/data-format.md``) is a table with one pose a row:
``q1 … q6`` joint angles (degrees unless ``joint_units="rad"``), ``x, y, z`` in **mm**, an
optional orientation as a quaternion ``qw, qx, qy, qz`` (**w first**) or a row-major rotation
matrix ``r11 … r33``, and optional ``session`` / ``target`` columns. Other layouts are read
through a *layout* TOML that maps their columns, units and orientation form onto these
quantities; built-in layouts live in ``layouts/*.toml``.

Files are CSV (``.csv``, ``.txt``) or Parquet (``.parquet``, ``.pq``), chosen by extension.
Everything read comes out in internal units (rad, mm) as a
:class:`armcal.measurements.Measurements`. A file that cannot be used raises
:class:`armcal.errors.DataError` with a one-line reason; data that look wrong but can be used
give a :class:`DataWarning`. Outputs are written atomically.
"""

from __future__ import annotations

import csv
import math
import re
import tomllib
import warnings
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.spatial.transform import Rotation

from armcal._io import atomic_path
from armcal.errors import DataError
from armcal.data.measurements import DEFAULT_SESSION, DEFAULT_TARGET, Measurements
from armcal.geometry.rotations import matrix_to_quat, quat_to_matrix

__all__ = [
    "DataWarning",
    "Layout",
    "Targets",
    "builtin_layouts",
    "load_layout",
    "read_measurements",
    "read_joint_file",
    "read_target_file",
    "write_measurements",
    "write_poses",
    "write_table",
    "check_joint_limits",
    "check_enough_poses",
    "QUAT_TOL",
    "ORTHO_TOL",
    "EQUATION_MARGIN",
]

JOINT_COLUMNS = tuple(f"q{i}" for i in range(1, 7))
POSITION_COLUMNS = ("x", "y", "z")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
MATRIX_COLUMNS = tuple(f"r{i}{j}" for i in range(1, 4) for j in range(1, 4))

QUAT_TOL = 1e-3
"""Largest accepted ``| ‖q‖ − 1 |`` of a quaternion; smaller deviations are normalised."""
ORTHO_TOL = 1e-3
"""Largest accepted Frobenius norm ``‖RᵀR − I‖`` of a rotation matrix (with ``det R > 0``);
accepted matrices are projected onto the nearest rotation."""
EQUATION_MARGIN = 2
""":func:`check_enough_poses` asks for this many equations per unknown."""

_CSV_SUFFIXES = (".csv", ".txt")
_PARQUET_SUFFIXES = (".parquet", ".pq")
_JOINT_UNITS = ("deg", "rad")
_LAYOUT_HINT = "pass --layout (layout=) with a built-in layout ({}) or a layout TOML, see docs/data-format.md"


class DataWarning(UserWarning):
    """Data that can be used but look wrong (units, joint limits)."""


# --------------------------------------------------------------------------- layouts


@dataclass(frozen=True)
class Layout:
    """How the columns of a file map onto armcal's quantities (see ``docs/data-format.md``).

    Attributes:
        name: for messages.
        separator, decimal: CSV field separator and decimal mark (ignored for Parquet).
        joints: the six joint columns, base to flange.
        joint_units: ``"deg"``, ``"rad"`` or None (then the caller's ``joint_units`` applies).
        position: the three position columns x, y, z.
        position_units: ``"mm"`` or ``"m"``.
        orientation: ``"none"``, ``"quaternion"``, ``"matrix"`` or ``"euler"``.
        orientation_columns: 4 (quaternion, in ``quat_order``), 9 (matrix, row-major) or
            3 (Euler angles, in the order of ``euler_sequence``) column names.
        quat_order: order of the quaternion columns, a permutation of ``"wxyz"``.
        euler_sequence: scipy sequence, upper case intrinsic (``"XYZ"``), lower case extrinsic.
        euler_units: ``"deg"`` or ``"rad"``.
        session, target: optional column names.
        text_columns: columns kept as text in ``extra`` (never parsed as numbers).
        native: True for the armcal format (column detection by name, separator sniffing).
    """

    name: str = "armcal"
    separator: str | None = None
    decimal: str = "."
    joints: tuple[str, ...] = JOINT_COLUMNS
    joint_units: str | None = None
    position: tuple[str, ...] = POSITION_COLUMNS
    position_units: str = "mm"
    orientation: str = "none"
    orientation_columns: tuple[str, ...] = ()
    quat_order: str = "wxyz"
    euler_sequence: str = ""
    euler_units: str = "deg"
    session: str | None = None
    target: str | None = None
    text_columns: tuple[str, ...] = ()
    native: bool = False


_NATIVE = Layout(native=True)

_LAYOUT_KEYS = {"name", "description", "separator", "decimal", "text_columns", "joints", "position", "orientation", "session", "target"}
_SECTION_KEYS = {
    "joints": {"columns", "units"},
    "position": {"columns", "units"},
    "orientation": {"form", "columns", "order", "sequence", "units"},
    "session": {"column"},
    "target": {"column"},
}


def builtin_layouts() -> list[str]:
    """Names of the layouts shipped with armcal (file ``layouts/ipa_series_c.toml`` → ``"ipa-series-c"``)."""
    folder = resources.files("armcal.data").joinpath("layouts")
    return sorted(p.name[:-5].replace("_", "-") for p in folder.iterdir() if p.name.endswith(".toml"))


def _names(value, n: int | None, where: str) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) and v.strip() for v in value):
        raise DataError(f"{where}: expected a list of column names, found {value!r}")
    if n is not None and len(value) != n:
        raise DataError(f"{where}: expected {n} column names, found {len(value)} ({', '.join(value)})")
    return tuple(v.strip() for v in value)


def _choice(value, allowed, where: str) -> str:
    if value not in allowed:
        raise DataError(f"{where}: expected one of {', '.join(map(repr, allowed))}, found {value!r}")
    return value


def _section(doc: dict, key: str, source: str) -> dict | None:
    sec = doc.get(key)
    if sec is None:
        return None
    if not isinstance(sec, dict):
        raise DataError(f"{source}: [{key}] must be a table, found {type(sec).__name__}")
    unknown = set(sec) - _SECTION_KEYS[key]
    if unknown:
        raise DataError(f"{source}: [{key}]: unknown key(s) {', '.join(sorted(unknown))}; expected {', '.join(sorted(_SECTION_KEYS[key]))}")
    return sec


def parse_layout(text: str, source: str = "<layout>") -> Layout:
    """A :class:`Layout` from the text of a layout TOML; raises :class:`DataError` with the reason."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"layout {source}: not valid TOML ({exc})") from None
    src = f"layout {source}"
    unknown = set(doc) - _LAYOUT_KEYS
    if unknown:
        raise DataError(f"{src}: unknown key(s) {', '.join(sorted(unknown))}; expected {', '.join(sorted(_LAYOUT_KEYS))}")
    kw: dict = {"name": str(doc.get("name", Path(source).stem))}
    for key in ("separator", "decimal"):
        if key in doc:
            v = doc[key]
            if not isinstance(v, str) or len(v) != 1:
                raise DataError(f"{src}: {key} must be one character, found {v!r}")
            kw[key] = v
    if kw.get("separator") is not None and kw.get("separator") == kw.get("decimal", "."):
        raise DataError(f"{src}: separator and decimal mark are both {kw['separator']!r}; they must differ")
    if "text_columns" in doc:
        kw["text_columns"] = _names(doc["text_columns"], None, f"{src}: text_columns")

    joints = _section(doc, "joints", src)
    if joints is None or "columns" not in joints:
        raise DataError(f"{src}: [joints] columns is required (six joint column names, base to flange)")
    kw["joints"] = _names(joints["columns"], 6, f"{src}: [joints] columns")
    if "units" in joints:
        kw["joint_units"] = _choice(joints["units"], _JOINT_UNITS, f"{src}: [joints] units")

    pos = _section(doc, "position", src)
    if pos is not None:
        if "columns" in pos:
            kw["position"] = _names(pos["columns"], 3, f"{src}: [position] columns")
        if "units" in pos:
            kw["position_units"] = _choice(pos["units"], ("mm", "m"), f"{src}: [position] units")

    ori = _section(doc, "orientation", src)
    if ori is not None:
        form = _choice(ori.get("form"), ("none", "quaternion", "matrix", "euler"), f"{src}: [orientation] form")
        kw["orientation"] = form
        if form != "none":
            n = {"quaternion": 4, "matrix": 9, "euler": 3}[form]
            if "columns" not in ori:
                raise DataError(f"{src}: [orientation] columns is required for form = {form!r} ({n} names)")
            kw["orientation_columns"] = _names(ori["columns"], n, f"{src}: [orientation] columns")
        if "order" in ori:
            order = ori["order"]
            if form != "quaternion" or not isinstance(order, str) or sorted(order) != list("wxyz"):
                raise DataError(f"{src}: [orientation] order is for quaternions only and must be a permutation of 'wxyz' (e.g. 'xyzw'), found {order!r}")
            kw["quat_order"] = order
        if form == "euler":
            seq = ori.get("sequence")
            try:
                Rotation.from_euler(seq, [0.0, 0.0, 0.0])
            except (ValueError, TypeError):
                raise DataError(f"{src}: [orientation] sequence must be a scipy Euler sequence such as 'XYZ' (intrinsic) or 'xyz' (extrinsic), found {seq!r}") from None
            kw["euler_sequence"] = seq
            kw["euler_units"] = _choice(ori.get("units", "deg"), ("deg", "rad"), f"{src}: [orientation] units")
        else:
            for key in ("sequence", "units"):
                if key in ori:
                    raise DataError(f"{src}: [orientation] {key} is for form = 'euler' only, found it with form = {form!r}")

    for key in ("session", "target"):
        sec = _section(doc, key, src)
        if sec is not None:
            col = sec.get("column")
            if not isinstance(col, str) or not col.strip():
                raise DataError(f"{src}: [{key}] column must be a column name, found {col!r}")
            kw[key] = col.strip()

    layout = Layout(**kw)
    used = _layout_columns(layout)
    dup = sorted({c for c in used if used.count(c) > 1})
    if dup:
        raise DataError(f"{src}: column(s) {', '.join(dup)} mapped to more than one quantity")
    return layout


def load_layout(spec: str | Path | Layout | None) -> Layout:
    """The layout of ``spec``: None (native format), a built-in name, or a layout TOML path."""
    if spec is None:
        return _NATIVE
    if isinstance(spec, Layout):
        return spec
    s = str(spec)
    if s in builtin_layouts():
        text = resources.files("armcal.data").joinpath("layouts", s.replace("-", "_") + ".toml").read_text(encoding="utf-8")
        return parse_layout(text, s)
    path = Path(s)
    if not path.is_file():
        raise DataError(f"layout {s!r} is neither a built-in layout ({', '.join(builtin_layouts())}) nor a layout TOML file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"layout {path}: cannot read it ({exc})") from None
    return parse_layout(text, str(path))


def _text_columns(layout: Layout) -> set[str]:
    """Columns read as text: the layout's text columns and the session / target labels
    (so that a label like ``01`` stays ``"01"``)."""
    labels = ("session", "target") if layout.native else (layout.session, layout.target)
    return set(layout.text_columns) | {c for c in labels if c}


def _layout_columns(layout: Layout) -> list[str]:
    cols = list(layout.joints) + list(layout.position) + list(layout.orientation_columns)
    cols += [c for c in (layout.session, layout.target) if c]
    return cols


# --------------------------------------------------------------------------- raw tables


def _file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in _CSV_SUFFIXES:
        return "csv"
    if suffix in _PARQUET_SUFFIXES:
        return "parquet"
    raise DataError(f"{path}: unsupported file type {path.suffix!r}; expected .csv or .txt (CSV), .parquet or .pq (Parquet)")


def _check_file(path: Path) -> None:
    if not path.exists():
        raise DataError(f"{path}: file not found")
    if not path.is_file():
        raise DataError(f"{path}: not a file (expected a CSV or Parquet table)")


def _check_duplicates(names: list[str], path: Path) -> None:
    seen, dup = set(), []
    for n in names:
        if n in seen and n not in dup:
            dup.append(n)
        seen.add(n)
    if dup:
        raise DataError(f"{path}: duplicate column name(s) {', '.join(map(repr, dup))} in the header; each column needs a unique name")


def _header_line(path: Path) -> str:
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            for line in fh:
                if line.strip():
                    return line.rstrip("\r\n")
    except UnicodeDecodeError:
        raise DataError(f"{path}: cannot read the file as UTF-8 text; expected a CSV table (or use .parquet for Parquet)") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    raise DataError(f"{path}: empty file; expected a header line and at least one data row")


def _read_raw(path: Path, layout: Layout, text_cols: set[str]) -> tuple[pd.DataFrame, str]:
    """The table of ``path`` with stripped column names; ``text_cols`` (if present) as strings.

    Returns the frame and the decimal mark its string columns use.
    """
    _check_file(path)
    kind = _file_kind(path)
    if kind == "parquet":
        try:
            import pyarrow.parquet as pq

            names = [str(n).strip() for n in pq.read_schema(path).names]
            _check_duplicates(names, path)
            df = pd.read_parquet(path)
        except DataError:
            raise
        except Exception as exc:  # pyarrow raises several types for damaged files
            raise DataError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
        df.columns = names
        decimal = "."
    else:
        header = _header_line(path)
        sep = layout.separator
        if sep is None:  # native format: ',' unless the header clearly uses ';' or a tab
            sep = ","
            if "," not in header:
                sep = ";" if ";" in header else ("\t" if "\t" in header else ",")
        names = [n.strip() for n in next(csv.reader([header], delimiter=sep))]
        _check_duplicates(names, path)
        decimal = layout.decimal
        try:
            df = pd.read_csv(
                path,
                sep=sep,
                decimal=decimal,
                header=0,
                names=names,
                dtype={c: str for c in names if c in text_cols},
                encoding="utf-8-sig",
                skipinitialspace=True,
            )
        except pd.errors.EmptyDataError:
            raise DataError(f"{path}: empty file; expected a header line and at least one data row") from None
        except pd.errors.ParserError as exc:
            raise DataError(f"{path}: malformed CSV ({str(exc).strip().splitlines()[-1]}); expected {sep!r}-separated fields with the same count on every line") from None
        except UnicodeDecodeError:
            raise DataError(f"{path}: cannot read the file as UTF-8 text; expected a CSV table") from None
        except OSError as exc:
            raise DataError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if len(df) == 0:
        raise DataError(f"{path}: no data rows below the header; expected one pose a row")
    return df.reset_index(drop=True), decimal


def _numeric(df: pd.DataFrame, cols, path: Path, decimal: str) -> np.ndarray:
    """(N, len(cols)) float64 of ``cols``; the first non-finite or non-numeric cell raises."""
    out = np.empty((len(df), len(cols)), dtype=np.float64)
    for k, c in enumerate(cols):
        s = df[c]
        if pd.api.types.is_bool_dtype(s) or not pd.api.types.is_numeric_dtype(s):
            txt = s.astype(object).where(s.notna(), None)
            txt = pd.Series([None if v is None else str(v).strip() for v in txt], dtype=object)
            if decimal != ".":
                txt = pd.Series([None if v is None else v.replace(decimal, ".") for v in txt], dtype=object)
            vals = pd.to_numeric(txt, errors="coerce").to_numpy(dtype=np.float64)
        else:
            vals = s.to_numpy(dtype=np.float64, na_value=np.nan)
        bad = ~np.isfinite(vals)
        if bad.any():
            rows = np.flatnonzero(bad)
            raw = s.iloc[rows[0]]
            found = "an empty cell or NaN" if raw is None or (not isinstance(raw, str) and pd.isna(raw)) or str(raw).strip() == "" else repr(str(raw).strip())
            more = f" ({len(rows) - 1} more bad row(s) in this column)" if len(rows) > 1 else ""
            raise DataError(f"{path}: column {c!r}, row {rows[0] + 1}: expected a finite number, found {found}{more}")
        out[:, k] = vals
    return out


def _labels(df: pd.DataFrame, col: str, path: Path) -> np.ndarray:
    s = df[col]
    missing = s.isna().to_numpy() | (s.astype(str).str.strip() == "").to_numpy()
    if missing.any():
        raise DataError(f"{path}: column {col!r}, row {int(np.flatnonzero(missing)[0]) + 1}: empty; expected a name for every row")
    vals = []
    for v in s:
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        vals.append(str(v).strip())
    return np.asarray(vals, dtype=object)


def _found(df: pd.DataFrame, limit: int = 40) -> str:
    cols = [str(c) for c in df.columns]
    more = f", … ({len(cols) - limit} more)" if len(cols) > limit else ""
    return ", ".join(cols[:limit]) + more


def _require(df: pd.DataFrame, cols, path: Path, what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise DataError(
            f"{path}: missing required column(s) {', '.join(missing)} ({what}); found: {_found(df)}; "
            + _LAYOUT_HINT.format(", ".join(builtin_layouts()))
        )


def _check_native_joints(df: pd.DataFrame, path: Path) -> None:
    qcols = [c for c in df.columns if re.fullmatch(r"q\d+", str(c))]
    if not qcols:
        return  # reported as missing columns, with the layout hint
    if sorted(qcols) != sorted(JOINT_COLUMNS):
        raise DataError(
            f"{path}: expected exactly six joint columns q1…q6 (armcal calibrates six-axis arms), "
            f"found {len(qcols)}: {', '.join(qcols)}"
        )


def _check_units(joint_units: str) -> str:
    if joint_units not in _JOINT_UNITS:
        raise DataError(f"joint_units must be 'deg' or 'rad', found {joint_units!r}")
    return joint_units


def _joints_rad(values: np.ndarray, units: str, path: Path) -> np.ndarray:
    """Joint values in file units → rad, warning when they do not look like ``units``."""
    n = len(values)
    peak = float(np.abs(values).max()) if n else 0.0
    if units == "deg":
        if n >= 10 and 0.0 < peak <= 2 * math.pi:
            warnings.warn(
                f"{path}: all {n} rows have joint values within ±2π (largest |q| = {peak:.3g}) although the joint units are degrees, "
                "so the arm would hardly have moved; they look like radians: pass --joint-units rad (joint_units='rad') if so",
                DataWarning,
                stacklevel=3,
            )
        return np.radians(values)
    if peak > 2 * math.pi * 1.001:
        warnings.warn(
            f"{path}: joint values up to |q| = {peak:.4g} although the joint units are radians (more than one turn); "
            "they look like degrees: pass --joint-units deg (joint_units='deg') if so",
            DataWarning,
            stacklevel=3,
        )
    return values.copy()


def _position_mm(values: np.ndarray, units: str, path: Path) -> np.ndarray:
    if units == "m":
        return values * 1000.0
    n = len(values)
    peak = float(np.abs(values).max()) if n else 0.0
    if n >= 10 and 0.0 < peak < 5.0:
        warnings.warn(
            f"{path}: all {n} positions are within ±5 (largest |xyz| = {peak:.3g}) although positions are read in mm; "
            "they look like metres: convert them to mm, or use a layout with [position] units = 'm'",
            DataWarning,
            stacklevel=3,
        )
    return values.copy()


# --------------------------------------------------------------------------- orientation


def _project_rotations(M: np.ndarray) -> np.ndarray:
    """Nearest proper rotations (SVD) of (N, 3, 3) matrices with positive determinant."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


def _quaternions_to_matrix(quat_wxyz: np.ndarray, path: Path, cols) -> np.ndarray:
    norm = np.linalg.norm(quat_wxyz, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: row {r + 1}: quaternion ({', '.join(cols)}) has norm {norm[r]:.6g}; expected a unit quaternion "
            f"(|‖q‖ − 1| ≤ {QUAT_TOL:g}), {int(bad.sum())} row(s) affected"
        )
    q = quat_wxyz / norm[:, None]
    return quat_to_matrix(torch.as_tensor(q)).numpy()


def _matrices_to_rotation(flat: np.ndarray, path: Path) -> np.ndarray:
    M = flat.reshape(-1, 3, 3)
    err = np.linalg.norm(np.swapaxes(M, 1, 2) @ M - np.eye(3), axis=(1, 2))
    det = np.linalg.det(M)
    bad = (err > ORTHO_TOL) | (det <= 0)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: row {r + 1}: r11…r33 is not a rotation matrix (‖RᵀR − I‖ = {err[r]:.3g}, det = {det[r]:.4g}); "
            f"expected orthonormal rows (‖RᵀR − I‖ ≤ {ORTHO_TOL:g}) and det = +1, row-major r11 r12 r13 r21 …; "
            f"{int(bad.sum())} row(s) affected"
        )
    return _project_rotations(M)


def _native_orientation(df: pd.DataFrame, path: Path) -> tuple[str, tuple[str, ...]]:
    """Which orientation columns a native file has: ('none'|'quaternion'|'matrix', columns)."""
    have_q = [c for c in QUAT_COLUMNS if c in df.columns]
    have_r = [c for c in MATRIX_COLUMNS if c in df.columns]
    for have, full, what in ((have_q, QUAT_COLUMNS, "quaternion"), (have_r, MATRIX_COLUMNS, "rotation-matrix")):
        if have and len(have) != len(full):
            missing = [c for c in full if c not in have]
            raise DataError(
                f"{path}: partial {what} columns: found {', '.join(have)} but not {', '.join(missing)}; "
                f"give all of {', '.join(full)} or none (position-only campaign)"
            )
    if have_q and have_r:
        raise DataError(f"{path}: both quaternion (qw…qz) and rotation-matrix (r11…r33) columns; keep one orientation form")
    if have_q:
        return "quaternion", QUAT_COLUMNS
    if have_r:
        return "matrix", MATRIX_COLUMNS
    return "none", ()


def _rotation(df: pd.DataFrame, layout: Layout, form: str, cols, path: Path, decimal: str) -> np.ndarray | None:
    if form == "none":
        return None
    vals = _numeric(df, cols, path, decimal)
    if form == "quaternion":
        order = layout.quat_order
        wxyz = vals[:, [order.index(k) for k in "wxyz"]]
        return _quaternions_to_matrix(wxyz, path, cols)
    if form == "matrix":
        return _matrices_to_rotation(vals, path)
    return Rotation.from_euler(layout.euler_sequence, vals, degrees=layout.euler_units == "deg").as_matrix()


def _extra(df: pd.DataFrame, used) -> pd.DataFrame:
    keep = [c for c in df.columns if c not in set(used)]
    return df[keep].reset_index(drop=True).copy()


# --------------------------------------------------------------------------- readers


def read_measurements(path: str | Path, *, joint_units: str = "deg", layout: str | Path | Layout | None = None) -> Measurements:
    """Read a measurement campaign (CSV or Parquet) into internal units.

    Args:
        path: ``.csv`` / ``.txt`` (CSV) or ``.parquet`` / ``.pq`` file, one pose a row.
        joint_units: ``"deg"`` (default) or ``"rad"``: the unit of the joint columns, unless the
            layout declares its own.
        layout: None for the native armcal format, a built-in layout name (see
            :func:`builtin_layouts`) or the path of a layout TOML.
    Returns:
        :class:`Measurements` with q in rad, position in mm, rotation (N, 3, 3) or None.
    Raises:
        DataError: the file cannot be used (the message names the column and 1-based data row).
    Warns:
        DataWarning: joints that look like radians while degrees are declared (or the reverse),
        positions that look like metres.
    """
    path = Path(path)
    lay = load_layout(layout)
    units = _check_units(joint_units) if lay.joint_units is None else lay.joint_units
    df, decimal = _read_raw(path, lay, _text_columns(lay))
    if lay.native:
        _check_native_joints(df, path)
        _require(df, JOINT_COLUMNS + POSITION_COLUMNS, path, "joints q1…q6 and position x, y, z in mm")
        form, ocols = _native_orientation(df, path)
        session = "session" if "session" in df.columns else None
        target = "target" if "target" in df.columns else None
    else:
        form, ocols = lay.orientation, lay.orientation_columns
        session, target = lay.session, lay.target
        _require(df, list(lay.joints) + list(lay.position) + list(ocols) + [c for c in (session, target) if c], path, f"layout {lay.name}")
    q = _joints_rad(_numeric(df, lay.joints, path, decimal), units, path)
    position = _position_mm(_numeric(df, lay.position, path, decimal), lay.position_units, path)
    rotation = _rotation(df, lay, form, ocols, path, decimal)
    used = list(lay.joints) + list(lay.position) + list(ocols) + [c for c in (session, target) if c]
    return Measurements(
        q=q,
        position=position,
        rotation=rotation,
        session=_labels(df, session, path) if session else None,
        target=_labels(df, target, path) if target else None,
        extra=_extra(df, used),
        source=str(path),
        meta={"layout": lay.name, "joint_units": units, "orientation": form},
    )


def read_joint_file(path: str | Path, *, joint_units: str = "deg", layout: str | Path | Layout | None = None) -> tuple[np.ndarray, pd.DataFrame]:
    """Read a joint-space program: the joint columns (``q1…q6`` natively) are required.

    Returns:
        ``(q, other)``: (N, 6) float64 joint angles in **rad** and a DataFrame of the other columns.
    """
    path = Path(path)
    lay = load_layout(layout)
    units = _check_units(joint_units) if lay.joint_units is None else lay.joint_units
    df, decimal = _read_raw(path, lay, _text_columns(lay))
    if lay.native:
        _check_native_joints(df, path)
    _require(df, lay.joints, path, "joint angles" + (" q1…q6" if lay.native else f" of layout {lay.name}"))
    q = _joints_rad(_numeric(df, lay.joints, path, decimal), units, path)
    return q, _extra(df, lay.joints)


@dataclass
class Targets:
    """Desired poses, e.g. for ``armcal compensate``.

    Attributes:
        position: (N, 3) float64 desired target position in **mm**.
        rotation: (N, 3, 3) float64 desired orientation, or None (position only).
        q: (N, 6) float64 start joint angles in **rad** (e.g. the nominal IK seed), or None.
        session, target: (N,) str, which base frame and tool frame each row refers to.
        extra: the other columns of the file.
        source: where the rows came from.
    """

    position: np.ndarray
    rotation: np.ndarray | None = None
    q: np.ndarray | None = None
    session: np.ndarray | None = None
    target: np.ndarray | None = None
    extra: pd.DataFrame | None = None
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.position = np.ascontiguousarray(self.position, dtype=np.float64)
        n = len(self.position)
        if self.rotation is not None:
            self.rotation = np.ascontiguousarray(self.rotation, dtype=np.float64)
        if self.q is not None:
            self.q = np.ascontiguousarray(self.q, dtype=np.float64)
        self.session = np.full(n, DEFAULT_SESSION, dtype=object) if self.session is None else np.asarray(self.session).astype(str).astype(object)
        self.target = np.full(n, DEFAULT_TARGET, dtype=object) if self.target is None else np.asarray(self.target).astype(str).astype(object)

    def __len__(self) -> int:
        return len(self.position)


def read_target_file(path: str | Path, *, joint_units: str = "deg") -> Targets:
    """Read desired poses in the native format: ``x, y, z`` (mm) required; optional orientation
    (``qw, qx, qy, qz`` w first, or ``r11 … r33``), optional start joints ``q1…q6`` (degrees
    unless ``joint_units="rad"``), optional ``session`` and ``target`` columns."""
    path = Path(path)
    units = _check_units(joint_units)
    df, decimal = _read_raw(path, _NATIVE, _text_columns(_NATIVE))
    _require(df, POSITION_COLUMNS, path, "target position x, y, z in mm")
    position = _position_mm(_numeric(df, POSITION_COLUMNS, path, decimal), "mm", path)
    form, ocols = _native_orientation(df, path)
    rotation = _rotation(df, _NATIVE, form, ocols, path, decimal)
    qcols = [c for c in df.columns if re.fullmatch(r"q\d+", str(c))]
    q = None
    if qcols:
        _check_native_joints(df, path)
        q = _joints_rad(_numeric(df, JOINT_COLUMNS, path, decimal), units, path)
    session = "session" if "session" in df.columns else None
    target = "target" if "target" in df.columns else None
    used = list(POSITION_COLUMNS) + list(ocols) + (list(JOINT_COLUMNS) if q is not None else []) + [c for c in (session, target) if c]
    return Targets(
        position=position,
        rotation=rotation,
        q=q,
        session=_labels(df, session, path) if session else None,
        target=_labels(df, target, path) if target else None,
        extra=_extra(df, used),
        source=str(path),
        meta={"joint_units": units, "orientation": form},
    )


# --------------------------------------------------------------------------- checks


def check_joint_limits(meas: Measurements, robot) -> int:
    """Warn (:class:`DataWarning`) about rows with joints outside ``robot.limits()`` (rad).

    Returns:
        The number of rows with at least one joint outside its limits.
    """
    lim = np.asarray(robot.limits(), dtype=np.float64)
    q = np.asarray(meas.q, dtype=np.float64)
    tol = 1e-9
    out = (q < lim[:, 0] - tol) | (q > lim[:, 1] + tol)
    rows = out.any(axis=1)
    count = int(rows.sum())
    if count:
        per = ", ".join(f"joint {j + 1} ({int(out[:, j].sum())} rows)" for j in range(out.shape[1]) if out[:, j].any())
        first = int(np.flatnonzero(rows)[0]) + 1
        warnings.warn(
            f"{meas.source}: {count} of {len(q)} rows have joints outside the limits of robot {getattr(robot, 'name', '?')!r}: {per}; "
            f"first at row {first}; check the joint units or the robot file",
            DataWarning,
            stacklevel=2,
        )
    return count


def check_enough_poses(meas: Measurements, n_unknowns: int, what: str = "the identification") -> None:
    """Raise :class:`DataError` when the campaign has too few equations for ``n_unknowns``.

    Each pose gives 3 equations (position only) or 6 (with orientation). armcal asks for
    :data:`EQUATION_MARGIN` (= 2) equations per unknown, so that the fit is overdetermined
    enough for the noise to average out and for the residual to mean something:
    ``poses ≥ ceil(2 · n_unknowns / equations_per_pose)``.
    """
    per = 6 if meas.has_orientation else 3
    n = len(meas)
    need = max(1, math.ceil(EQUATION_MARGIN * int(n_unknowns) / per))
    if n < need:
        raise DataError(
            f"{n} poses give {n * per} equations but {what} has {int(n_unknowns)} unknowns; measure at least {need} poses "
            f"({per} equations a pose, armcal asks for {EQUATION_MARGIN} equations per unknown)"
        )


# --------------------------------------------------------------------------- writers


def write_table(df: pd.DataFrame, path: str | Path) -> None:
    """Write ``df`` atomically as CSV (``.csv``, ``.txt``; comma, decimal point) or Parquet
    (``.parquet``, ``.pq``), without the index; a failure leaves no file behind."""
    path = Path(path)
    kind = _file_kind(path)
    with atomic_path(path) as tmp:
        if kind == "csv":
            df.to_csv(tmp, index=False)
        else:
            df.to_parquet(tmp, index=False)


def _numpy(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _pose_columns(P, R) -> dict:
    P = _numpy(P)
    if P.ndim != 2 or P.shape[1] != 3:
        raise DataError(f"positions must have shape (N, 3) in mm, found {P.shape}")
    cols = {"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}
    if R is not None:
        R = _numpy(R)
        if R.shape != (len(P), 3, 3):
            raise DataError(f"rotations must have shape ({len(P)}, 3, 3) to match the positions, found {R.shape}")
        quat = matrix_to_quat(torch.as_tensor(R)).numpy()
        cols.update({k: quat[:, i] for i, k in enumerate(QUAT_COLUMNS)})
    return cols


def _join(front: pd.DataFrame | None, cols: dict, back: pd.DataFrame | None) -> pd.DataFrame:
    n = len(next(iter(cols.values())))
    parts = []
    for extra, where in ((front, "before"), (back, "after")):
        if extra is None:
            continue
        if len(extra) != n:
            raise DataError(f"extra columns have {len(extra)} rows but there are {n} poses")
        clash = [c for c in extra.columns if c in cols]
        if clash:
            raise DataError(f"extra column(s) {', '.join(map(str, clash))} clash with armcal's own columns; rename them")
    if front is not None:
        parts.append(front.reset_index(drop=True))
    parts.append(pd.DataFrame(cols))
    if back is not None:
        parts.append(back.reset_index(drop=True))
    return pd.concat(parts, axis=1)


def write_measurements(meas: Measurements, path: str | Path, joint_units: str = "deg") -> None:
    """Write a campaign in the native format (CSV or Parquet by extension), atomically.

    Columns: ``q1…q6`` (``joint_units``, degrees by default), ``x, y, z`` (mm), ``qw, qx, qy,
    qz`` (w first, ``w ≥ 0``) when the campaign has orientation, ``session``, ``target``, then
    the extra columns. Reading the file back with the same ``joint_units`` gives the same
    campaign to 1e-9.
    """
    units = _check_units(joint_units)
    q = np.degrees(meas.q) if units == "deg" else np.asarray(meas.q, dtype=np.float64)
    cols = {c: q[:, i] for i, c in enumerate(JOINT_COLUMNS)}
    cols.update(_pose_columns(meas.position, meas.rotation))
    cols["session"] = np.asarray(meas.session, dtype=object)
    cols["target"] = np.asarray(meas.target, dtype=object)
    write_table(_join(None, cols, meas.extra), path)


def write_poses(path: str | Path, P, R=None, extra: pd.DataFrame | None = None) -> None:
    """Write poses atomically (CSV or Parquet by extension): the ``extra`` columns first, then
    ``x, y, z`` (mm) and, when ``R`` is given, ``qw, qx, qy, qz`` (w first, ``w ≥ 0``).

    Args:
        P: (N, 3) positions in mm.
        R: (N, 3, 3) rotation matrices, or None.
        extra: optional DataFrame of N rows written in front (e.g. the input's joints).
    """
    write_table(_join(extra, _pose_columns(P, R), None), path)
