"""Raw tables and their columns: reading a CSV or Parquet file, and turning its columns into
arrays in internal units (rad, mm, rotation matrices) with errors that name the column and the
1-based data row.

The plumbing of :mod:`armcal.data.tables` and :mod:`armcal.data.targets`; not public API.
"""

from __future__ import annotations

import codecs
import csv
import difflib
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy.spatial.transform import Rotation

from armcal.data.checks import DataWarning
from armcal.data.layout import JOINT_UNITS, MATRIX_COLUMNS, MAX_JOINT_COLUMNS, POSITION_COLUMNS, QUAT_COLUMNS, Layout, builtin_layouts, joint_columns
from armcal.errors import DataError
from armcal.geometry.rotations import quat_to_matrix

QUAT_TOL = 1e-3
"""Largest accepted ``| ‖q‖ − 1 |`` of a quaternion; smaller deviations are normalised."""
ORTHO_TOL = 1e-3
"""Largest accepted Frobenius norm ``‖RᵀR − I‖`` of a rotation matrix (with ``det R > 0``);
accepted matrices are projected onto the nearest rotation."""

_CSV_SUFFIXES = (".csv", ".txt")
_PARQUET_SUFFIXES = (".parquet", ".pq")
_SHEET_SUFFIXES = {".xlsx": "openpyxl", ".xlsm": "openpyxl", ".ods": "odf"}
_LAYOUT_HINT = "pass --layout (layout=) with a built-in layout ({}) or a layout TOML, see docs/data-format.md"


# --------------------------------------------------------------------------- raw tables


def file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in _CSV_SUFFIXES:
        return "csv"
    if suffix in _PARQUET_SUFFIXES:
        return "parquet"
    if suffix in _SHEET_SUFFIXES:
        return "sheet"
    raise DataError(f"{path}: unsupported file type {path.suffix!r}; expected .csv or .txt (CSV), .parquet or .pq (Parquet), .xlsx or .ods (a spreadsheet's first sheet)")


def _read_sheet(path: Path, layout: Layout, text_cols: set[str]) -> pd.DataFrame:
    """The first sheet of a spreadsheet (.xlsx, .ods), its first row the header; every cell
    read as text (as a CSV's are), so that the number parsing and its messages are the same."""
    try:
        df = pd.read_excel(path, sheet_name=0, header=0, dtype=object, engine=_SHEET_SUFFIXES[path.suffix.lower()])
    except Exception as exc:  # openpyxl and odfpy raise several types for damaged files
        raise DataError(f"{path}: not a readable spreadsheet ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
    names = _match_case([str(n).strip() for n in df.columns], _wanted(layout, text_cols))
    _check_duplicates(names, path)
    df.columns = names
    df = df.dropna(how="all")  # rows a spreadsheet keeps formatted but empty below the table
    return df.reset_index(drop=True)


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


def text_encoding(path: Path, layout: Layout) -> str:
    """The encoding to read the CSV ``path`` with: UTF-8 (a byte-order mark allowed) where the
    file is valid UTF-8, else the ``layout``'s ``encoding`` where it declares another one (a
    tracker's export in latin-1); a file that is neither raises, naming the fix."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    try:
        raw.decode("utf-8-sig")
        return "utf-8-sig"
    except UnicodeDecodeError as exc:
        where = raw.count(b"\n", 0, exc.start) + 1
        if codecs.lookup(layout.encoding).name != "utf-8":
            try:
                raw.decode(layout.encoding)
                return layout.encoding
            except UnicodeDecodeError:
                raise DataError(f"{path}: cannot read the file as UTF-8 or as {layout.encoding} (layout {layout.name}), line {where}; "
                                "give the layout the file's encoding (encoding = \"cp1252\", for instance)") from None
        raise DataError(f"{path}: cannot read the file as UTF-8 text (line {where}: byte 0x{raw[exc.start]:02x}); a tracker export in latin-1 or "
                        "Windows-1252 reads with a layout that says so (encoding = \"latin-1\", as the built-in leica layout does), "
                        "or save the file as UTF-8") from None


def _header_line(path: Path, encoding: str) -> str:
    with open(path, encoding=encoding, newline="") as fh:
        for line in fh:
            if line.strip():
                return line.rstrip("\r\n")
    raise DataError(f"{path}: empty file; expected a header line and at least one data row")


def read_raw(path: Path, layout: Layout, text_cols: set[str]) -> tuple[pd.DataFrame, str]:
    """The table of ``path`` with stripped column names; ``text_cols`` (if present) as strings.

    Returns the frame and the decimal mark its string columns use.
    """
    _check_file(path)
    kind = file_kind(path)
    if kind == "parquet":
        try:
            import pyarrow.parquet as pq

            names = _match_case([str(n).strip() for n in pq.read_schema(path).names], _wanted(layout, text_cols))
            _check_duplicates(names, path)
            df = pd.read_parquet(path)
        except DataError:
            raise
        except Exception as exc:  # pyarrow raises several types for damaged files
            raise DataError(f"{path}: not a readable Parquet file ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})") from None
        df.columns = names
        decimal = "."
    elif kind == "sheet":
        df, decimal = _read_sheet(path, layout, text_cols), "."
    else:
        encoding = text_encoding(path, layout)
        header = _header_line(path, encoding)
        sep = layout.separator
        if sep is None:  # native format: ',' unless the header clearly uses ';' or a tab
            sep = ","
            if "," not in header:
                sep = ";" if ";" in header else ("\t" if "\t" in header else ",")
        decimal = layout.decimal
        if not layout.native:
            sep, decimal = _layout_separator(header, layout, sep, decimal)
        names = _match_case([n.strip() for n in next(csv.reader([header], delimiter=sep))], _wanted(layout, text_cols))
        _check_duplicates(names, path)
        try:
            df = pd.read_csv(
                path,
                sep=sep,
                decimal=decimal,
                header=0,
                names=names,
                dtype={c: str for c in names if c in text_cols},
                encoding=encoding,
                skipinitialspace=True,
            )
        except pd.errors.EmptyDataError:
            raise DataError(f"{path}: empty file; expected a header line and at least one data row") from None
        except pd.errors.ParserError as exc:
            raise DataError(f"{path}: malformed CSV ({str(exc).strip().splitlines()[-1]}); expected {sep!r}-separated fields with the same count on every line") from None
        except OSError as exc:
            raise DataError(f"{path}: cannot read the file ({exc.strerror or exc})") from None
    if len(df) == 0:
        raise DataError(f"{path}: no data rows below the header; expected one pose a row")
    return df.reset_index(drop=True), decimal


_SEPARATORS = (",", ";", "\t")
_NATIVE_NAMES = joint_columns(MAX_JOINT_COLUMNS) + POSITION_COLUMNS + QUAT_COLUMNS + MATRIX_COLUMNS + ("session", "target")


def _wanted(layout: Layout, text_cols: set[str]) -> list[str]:
    """The column names a reader looks for: the layout's mapped and text columns (the native
    format's names for the native layout)."""
    names = list(_NATIVE_NAMES) if layout.native else layout.mapped_columns() + list(layout.text_columns)
    return names + sorted(text_cols - set(names))


def _fold(name: str) -> str:
    """A column name as the matching compares it: case folded, runs of white space as one space
    (a tracker's ``X  [mm]`` and a layout's ``X [mm]`` are one name)."""
    return " ".join(name.split()).casefold()


def _match_case(names: list[str], wanted: list[str]) -> list[str]:
    """``names`` with each name the reader looks for but the file spells in another case or
    with other runs of spaces (``Measurement_X``, ``Q1``, ``X  [mm]``: the same file saved by
    another tool) given the wanted spelling. A wanted name the file has as written, or in two
    spellings, is left alone (the latter is then reported as missing)."""
    have = set(names)
    by_fold: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        by_fold.setdefault(_fold(n), []).append(i)
    out = list(names)
    for w in wanted:
        hits = by_fold.get(_fold(w), [])
        if w not in have and len(hits) == 1:
            out[hits[0]] = w
    return out


def _layout_separator(header: str, layout: Layout, sep: str, decimal: str) -> tuple[str, str]:
    """The separator and decimal mark to read a layout's file with: the layout's, unless its
    header does not split into the layout's joint and position columns with that separator but
    does with another of ``, ; tab`` (a file of the same kind saved in another locale); then that
    one, with a decimal point where the new separator is the layout's decimal mark."""
    need = set(layout.joints) | set(layout.position)

    def splits(s: str) -> bool:
        return need <= set(_match_case([n.strip() for n in next(csv.reader([header], delimiter=s))], sorted(need)))

    if splits(sep):
        return sep, decimal
    for other in _SEPARATORS:
        if other != sep and splits(other):
            return other, "." if other == decimal else decimal
    return sep, decimal


def numeric_columns(df: pd.DataFrame, cols, path: Path, decimal: str, *, skippable: bool = False) -> np.ndarray:
    """(N, len(cols)) float64 of ``cols``; the first non-finite or non-numeric cell raises
    (``skippable``: the message of an empty cell names ``--skip-missing``, for a reader that has it)."""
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
            hint = ""
            if found.startswith("an empty"):
                hint = "; fill it in or remove the row" + (" (or pass --skip-missing, missing='skip', to leave out rows with an empty measurement cell)" if skippable else "")
            raise DataError(f"{path}: column {c!r}, row {file_row(df, rows[0])}: expected a finite number, found {found}{more}{hint}")
        out[:, k] = vals
    return out


def column_labels(df: pd.DataFrame, col: str | None, path: Path) -> np.ndarray | None:
    """(N,) str: the name in column ``col`` of each row (``1.0`` read as ``"1"``), or None when
    ``col`` is None; an empty cell raises."""
    if col is None:
        return None
    s = df[col]
    missing = _blank(s)
    if missing.any():
        raise DataError(f"{path}: column {col!r}, row {file_row(df, int(np.flatnonzero(missing)[0]))}: empty; expected a name for every row")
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


def require_columns(df: pd.DataFrame, cols, path: Path, what: str, *, layout: Layout | None = None) -> None:
    """Raise naming the missing columns of ``cols``; the hint names the built-in layouts, or,
    where the file was read with a (non-native) ``layout``, says that it does not follow it."""
    missing = [c for c in cols if c not in df.columns]
    if missing:
        hint = (_LAYOUT_HINT.format(", ".join(builtin_layouts())) if layout is None or layout.native else
                f"the file does not follow layout {layout.name}: compare its header with the layout's columns, or write a layout TOML for it (docs/data-format.md)")
        near = nearest_headers(missing, [str(c) for c in df.columns])
        near = f" ({near})" if near else ""
        raise DataError(f"{path}: missing required column(s) {', '.join(missing)} ({what}){near}; found: {_found(df)}; {hint}")


def nearest_headers(missing, found: list[str]) -> str:
    """``nearest in the file: 'X [mm]' → 'X[mm]', …`` for each missing name with a close one
    among ``found`` (compared case-folded, spaces collapsed, and shown quoted, so a space
    too many or too few is visible); empty where none is close."""
    folded = {_fold(f): f for f in found}
    pairs = []
    for m in missing:
        hit = difflib.get_close_matches(_fold(m), list(folded), n=1, cutoff=0.75)
        if hit:
            pairs.append(f"{m!r} → {folded[hit[0]]!r}")
    return ("nearest in the file: " + ", ".join(pairs)) if pairs else ""


def check_native_joints(df: pd.DataFrame, path: Path) -> tuple[str, ...]:
    """The joint columns ``q1 … qN`` of a native file (2 ≤ N ≤ 12, none missing), or the six of
    a six-axis arm where it has none (then reported as missing, with the layout hint)."""
    qcols = [str(c) for c in df.columns if re.fullmatch(r"q\d+", str(c))]
    if not qcols:
        return joint_columns(6)
    want = joint_columns(len(qcols))
    if sorted(qcols) != sorted(want) or not 2 <= len(qcols) <= MAX_JOINT_COLUMNS:
        raise DataError(
            f"{path}: expected joint columns q1…qN (one per joint, N from 2 to {MAX_JOINT_COLUMNS}, none left out), "
            f"found {len(qcols)}: {', '.join(qcols)}"
        )
    return want


def check_joint_units(joint_units: str) -> str:
    if joint_units not in JOINT_UNITS:
        raise DataError(f"joint_units must be 'deg' or 'rad', found {joint_units!r}")
    return joint_units


def joints_to_file(q: np.ndarray, units: str, prismatic=None) -> np.ndarray:
    """Joints in internal units → a file's: :func:`rad_to_degrees` for ``units == "deg"``, the
    columns of prismatic joints (``prismatic``: None or one bool per column) kept in mm."""
    q = np.asarray(q, dtype=np.float64)
    out = rad_to_degrees(q) if units == "deg" else q.copy()
    if prismatic is not None and any(prismatic) and units == "deg":
        lin = np.asarray(prismatic, dtype=bool)
        out[:, lin] = q[:, lin]
    return out


def rad_to_degrees(q: np.ndarray) -> np.ndarray:
    """Joint angles (rad) → degrees as a file writes them: each the decimal with the fewest
    digits (up to 15 decimals) whose ``np.radians`` (what :func:`joints_to_rad` reads) gives back
    the same float, so a ``15.0`` read and written again is ``15.0``, not
    ``14.999999999999998``, and reads back bit for bit; ``np.degrees(q)`` where no such decimal
    exists (NaN stays NaN)."""
    q = np.asarray(q, dtype=np.float64)
    flat = q.ravel()
    deg = np.degrees(flat)
    out = deg.copy()
    todo = np.flatnonzero(np.isfinite(deg))
    for decimals in range(16):
        if not todo.size:
            break
        r = np.round(deg[todo], decimals)
        hit = np.radians(r) == flat[todo]
        out[todo[hit]] = r[hit]
        todo = todo[~hit]
    return out.reshape(q.shape)


def joints_to_rad(values: np.ndarray, units: str, path: Path, layout: Layout | None = None, prismatic=None) -> np.ndarray:
    """Joint values in file units → internal units, warning when they do not look like
    ``units``; the warning's advice names the ``layout``'s ``[joints] units`` where the layout
    declares them (``--joint-units`` does not override a layout's). ``prismatic``: None or one
    bool per column; a prismatic joint's column is a length in **mm** in every file and is kept
    as it is (``units`` applies to the angles)."""
    lin = None if prismatic is None or not any(prismatic) else np.asarray(prismatic, dtype=bool)
    if lin is not None:
        if values.shape[1] != len(lin):
            raise DataError(f"{path}: {values.shape[1]} joint columns, but the robot has {len(lin)} joints; give one column per joint")
        out = values.copy()
        if (~lin).any():
            out[:, ~lin] = joints_to_rad(values[:, ~lin], units, path, layout)
        return out
    n = len(values)

    def fix(other: str) -> str:
        if layout is not None and layout.joint_units is not None:
            return f"set units = '{other}' under [joints] in layout {layout.name} (a copy of it, for a built-in one) if so"
        return f"pass --joint-units {other} (joint_units='{other}') if so"

    peak = float(np.abs(values).max()) if n else 0.0
    if units == "deg":
        if n >= 10 and 0.0 < peak <= 2 * math.pi:
            warnings.warn(
                f"{path}: all {n} rows have joint values within ±2π (largest |q| = {peak:.3g}) although the joint units are degrees, "
                "so the arm would hardly have moved; they look like radians: " + fix("rad"),
                DataWarning,
                stacklevel=3,
            )
        return np.radians(values)
    if peak > 2 * math.pi * 1.001:
        warnings.warn(
            f"{path}: joint values up to |q| = {peak:.4g} although the joint units are radians (more than one turn); "
            "they look like degrees: " + fix("deg"),
            DataWarning,
            stacklevel=3,
        )
    return values.copy()


def position_to_mm(values: np.ndarray, units: str, path: Path) -> np.ndarray:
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


def _quaternions_to_matrix(quat_wxyz: np.ndarray, path: Path, cols, rows: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(quat_wxyz, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_TOL
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: row {rows[r] + 1}: quaternion ({', '.join(cols)}) has norm {norm[r]:.6g}; expected a unit quaternion "
            f"(|‖q‖ − 1| ≤ {QUAT_TOL:g}), {int(bad.sum())} row(s) affected"
        )
    q = quat_wxyz / norm[:, None]
    return quat_to_matrix(torch.as_tensor(q)).numpy()


def _matrices_to_rotation(flat: np.ndarray, path: Path, rows: np.ndarray) -> np.ndarray:
    M = flat.reshape(-1, 3, 3)
    err = np.linalg.norm(np.swapaxes(M, 1, 2) @ M - np.eye(3), axis=(1, 2))
    det = np.linalg.det(M)
    bad = (err > ORTHO_TOL) | (det <= 0)
    if bad.any():
        r = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: row {rows[r] + 1}: r11…r33 is not a rotation matrix (‖RᵀR − I‖ = {err[r]:.3g}, det = {det[r]:.4g}); "
            f"expected orthonormal rows (‖RᵀR − I‖ ≤ {ORTHO_TOL:g}) and det = +1, row-major r11 r12 r13 r21 …; "
            f"{int(bad.sum())} row(s) affected"
        )
    return _project_rotations(M)


def native_orientation(df: pd.DataFrame, path: Path) -> tuple[str, tuple[str, ...]]:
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


def _blank(s: pd.Series) -> np.ndarray:
    """(N,) the empty cells of ``s``: NaN, or blank text."""
    out = s.isna().to_numpy().copy()  # (pandas may hand out a read-only view)
    if not pd.api.types.is_numeric_dtype(s):
        out |= (s.astype(str).str.strip() == "").to_numpy()
    return out


def empty_cells(df: pd.DataFrame, cols) -> np.ndarray:
    """(N,) the rows with an empty cell in any of ``cols``."""
    out = np.zeros(len(df), dtype=bool)
    for c in cols:
        out |= _blank(df[c])
    return out


def file_row(df: pd.DataFrame, i: int) -> int:
    """The 1-based data row of the file that row ``i`` of ``df`` came from (its index: rows left
    out by ``--skip-missing`` keep the numbers of the rest)."""
    return int(df.index[i]) + 1


def all_empty(df: pd.DataFrame, cols) -> bool:
    """Every cell of ``cols`` is empty (NaN or blank text)."""
    return all(_blank(df[c]).all() for c in cols)


def _check_rotvec_units(vals: np.ndarray, layout: Layout, path: Path) -> None:
    """Warn where rotation vectors do not look like their declared units: angles over a turn
    read as radians, or every angle within π read as degrees (a campaign turning the target by
    less than 3.2° in all)."""
    angle = np.sqrt(np.add.reduce(vals * vals, axis=1))
    peak = float(angle.max()) if len(angle) else 0.0
    if layout.euler_units == "rad" and peak > 2 * math.pi * 1.001:
        other = "deg"
    elif layout.euler_units == "deg" and len(angle) >= 10 and 0.0 < peak <= math.pi * 1.001:
        other = "rad"
    else:
        return
    warnings.warn(DataWarning(f"{path}: rotation vectors ({', '.join(layout.orientation_columns)}) up to {peak:.4g} {layout.euler_units} long; "
                              f"they look like {'degrees' if other == 'deg' else 'radians'}: set units = '{other}' under [orientation] in layout {layout.name} if so"), stacklevel=4)


def read_rotations(df: pd.DataFrame, layout: Layout, form: str, cols, path: Path, decimal: str, *, skippable: bool = False) -> np.ndarray | None:
    """(N, 3, 3) rotations from the orientation columns ``cols`` of ``form``, or None for ``"none"``."""
    if form == "none":
        return None
    vals = numeric_columns(df, cols, path, decimal, skippable=skippable)
    if form == "quaternion":
        order = layout.quat_order
        wxyz = vals[:, [order.index(k) for k in "wxyz"]]
        return _quaternions_to_matrix(wxyz, path, cols, df.index.to_numpy())
    if form == "matrix":
        return _matrices_to_rotation(vals, path, df.index.to_numpy())
    if form == "rotvec":
        _check_rotvec_units(vals, layout, path)
        return Rotation.from_rotvec(vals, degrees=layout.euler_units == "deg").as_matrix()
    return Rotation.from_euler(layout.euler_sequence, vals, degrees=layout.euler_units == "deg").as_matrix()


def native_label_columns(df: pd.DataFrame) -> tuple[str | None, str | None]:
    """The ``session`` and ``target`` columns of a native file (None where absent)."""
    return ("session" if "session" in df.columns else None, "target" if "target" in df.columns else None)


def extra_columns(df: pd.DataFrame, used) -> pd.DataFrame:
    """The columns of ``df`` not in ``used``, index 0..N-1."""
    keep = [c for c in df.columns if c not in set(used)]
    return df[keep].reset_index(drop=True).copy()



# --------------------------------------------------------------------------- kept columns


def _time_stamps(s: pd.Series, fmt: str | None, column: str, path: Path) -> np.ndarray:
    """(N,) ISO 8601 text of the time stamps in ``s`` (``fmt``: a strptime format, None: ISO
    8601); a leading ``'`` (a spreadsheet's text mark) is dropped; a cell that does not parse
    raises, naming the row and the format."""
    txt = pd.Series([None if v is None or (not isinstance(v, str) and pd.isna(v)) else str(v).strip().lstrip("'").strip() for v in s], dtype=object)
    stamps = pd.to_datetime(txt, format=fmt if fmt else "ISO8601", errors="coerce")
    bad = np.flatnonzero(stamps.isna().to_numpy() & txt.notna().to_numpy() & (txt.astype(str) != "").to_numpy())
    if bad.size:
        raise DataError(f"{path}: column {column!r}, row {int(s.index[bad[0]]) + 1}: time stamp {txt.iloc[bad[0]]!r} does not match the format "
                        f"{fmt or 'ISO 8601'!r}; fix the cell or the layout's [time] format ({bad.size} row(s) affected)")
    return np.asarray([None if pd.isna(t) else t.isoformat() for t in stamps], dtype=object)


def kept_columns(df: pd.DataFrame, layout: Layout, path: Path, decimal: str) -> pd.DataFrame:
    """The layout's kept columns under armcal's names (``u95_mm`` in mm, ``time`` as ISO 8601
    text, the ``keep`` table's), index 0..N-1; a kept column the file lacks is left out, and an
    uncertainty that is not a positive number raises."""
    out = {}
    for name, column in layout.kept_columns():
        if column not in df.columns:
            continue
        if name == "time":
            out[name] = _time_stamps(df[column], layout.time_format, column, path)
        elif name == "u95_mm":
            u = numeric_columns(df, [column], path, decimal)[:, 0]
            if np.any(u <= 0):
                r = int(np.flatnonzero(u <= 0)[0])
                raise DataError(f"{path}: column {column!r}, row {file_row(df, r)}: uncertainty {u[r]:g} mm; expected a positive number (the point's 95 % uncertainty in mm)")
            out[name] = u
        else:
            vals = df[column]
            num = pd.to_numeric(vals.astype(str).str.replace(decimal, ".", regex=False) if decimal != "." and not pd.api.types.is_numeric_dtype(vals) else vals, errors="coerce")
            out[name] = num.to_numpy() if not num.isna().any() or vals.isna().equals(num.isna()) else vals.to_numpy(dtype=object)
    return pd.DataFrame(out, index=range(len(df)))
