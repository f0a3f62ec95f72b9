"""File layouts: how the columns of a measurement file map onto armcal's quantities.

The native armcal format (see ``docs/data-format.md``) names its columns ``q1 … q6`` (joints),
``x, y, z`` (mm), ``qw, qx, qy, qz`` (quaternion, **w first**) or ``r11 … r33`` (row-major
rotation matrix), ``session`` and ``target``. Any other table is read through a *layout* TOML
that names its columns, units and orientation form; the built-in ones live in
``data/layouts/*.toml`` (package data). :func:`load_layout` turns a name or a path into a
:class:`Layout`; a bad layout raises :class:`armcal.errors.DataError` with the reason.
"""

from __future__ import annotations

import codecs
import re
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from armcal.errors import DataError

__all__ = ["Layout", "NATIVE_LAYOUT", "builtin_layouts", "load_layout", "parse_layout"]

JOINT_COLUMNS = tuple(f"q{i}" for i in range(1, 7))
"""The joint columns of a six-axis arm; a native file has ``q1 … qN`` for an N-joint arm (:func:`joint_columns`)."""
MAX_JOINT_COLUMNS = 12


def joint_columns(n: int) -> tuple[str, ...]:
    """The native joint columns of an n-joint arm: ``q1 … qn``."""
    return tuple(f"q{i}" for i in range(1, n + 1))

POSITION_COLUMNS = ("x", "y", "z")
QUAT_COLUMNS = ("qw", "qx", "qy", "qz")
MATRIX_COLUMNS = tuple(f"r{i}{j}" for i in range(1, 4) for j in range(1, 4))
JOINT_UNITS = ("deg", "rad")

_ORIENTATION_FORMS = ("none", "quaternion", "matrix", "euler", "rotvec")
_ORIENTATION_WIDTH = {"quaternion": 4, "matrix": 9, "euler": 3, "rotvec": 3}


@dataclass(frozen=True)
class Layout:
    """How the columns of a file map onto armcal's quantities (see ``docs/data-format.md``).

    Attributes:
        name: for messages.
        separator, decimal: CSV field separator and decimal mark (ignored for Parquet).
        joints: the joint columns, base to flange (a native file's ``q1 … qN``, found in the file).
        joint_units: ``"deg"``, ``"rad"`` or None (then the caller's ``joint_units`` applies).
        position: the three position columns x, y, z.
        position_units: ``"mm"`` or ``"m"``.
        orientation: ``"none"``, ``"quaternion"``, ``"matrix"``, ``"euler"`` or ``"rotvec"``.
        orientation_columns: 4 (quaternion, in ``quat_order``), 9 (matrix, row-major),
            3 (Euler angles, in the order of ``euler_sequence``) or 3 (rotation vector: the
            axis times the angle, as UR controllers write a pose's rx, ry, rz) column names.
        quat_order: order of the quaternion columns, a permutation of ``"wxyz"``.
        euler_sequence: scipy sequence, upper case intrinsic (``"XYZ"``), lower case extrinsic.
        euler_units: ``"deg"`` or ``"rad"``: the angles of form ``"euler"`` or ``"rotvec"``.
        session, target: optional column names.
        text_columns: columns kept as text in ``extra`` (never parsed as numbers).
        native: True for the armcal format (column detection by name, separator sniffing).
        encoding: the text encoding of a CSV file (``"utf-8"``, ``"latin-1"``, ``"cp1252"``…);
            a file that is valid UTF-8 is read as UTF-8 whatever the layout says (the same
            export saved again by an editor).
        uncertainty: column of each point's expanded 95 % uncertainty (mm), kept as ``u95_mm``.
        time, time_format: column of each row's time stamp and its ``strptime`` format (None:
            ISO 8601); kept as ``time`` (ISO 8601). A leading ``'`` (a spreadsheet's text mark)
            is dropped.
        keep: ``(name, column)`` pairs: other columns kept under armcal's name
            (``temperature_c = "Temperature  [°C]"``).
    A layout without joint columns (``joints == ()``) describes a tracker's export: its rows
    pair with a robot's joint log through ``armcal import`` (:mod:`armcal.data.importer`).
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
    encoding: str = "utf-8"
    uncertainty: str | None = None
    time: str | None = None
    time_format: str | None = None
    keep: tuple[tuple[str, str], ...] = ()

    @property
    def tracker_only(self) -> bool:
        """The layout maps a tracker's export (no joint columns)."""
        return not self.native and not self.joints

    def kept_columns(self) -> list[tuple[str, str]]:
        """``(armcal name, file column)`` of every column kept beside the pose: the
        uncertainty (``u95_mm``), the time stamp (``time``) and the ``keep`` table."""
        out = [("u95_mm", self.uncertainty)] if self.uncertainty else []
        out += [("time", self.time)] if self.time else []
        return out + list(self.keep)

    def mapped_columns(self) -> list[str]:
        """The columns mapped to a quantity: joints, position, orientation, session, target,
        and the kept ones."""
        cols = list(self.joints) + list(self.position) + list(self.orientation_columns)
        cols += [c for c in (self.session, self.target) if c]
        return cols + [c for _, c in self.kept_columns()]

    def columns_read_as_text(self) -> set[str]:
        """Columns read as text: the text columns and the session / target labels (so that a
        label like ``01`` stays ``"01"``)."""
        labels = ("session", "target") if self.native else (self.session, self.target)
        return set(self.text_columns) | {c for c in labels if c} | ({self.time} if self.time else set())


NATIVE_LAYOUT = Layout(native=True)
"""The armcal format: columns found by name (``q1 … q6``, ``x, y, z``, …)."""

_LAYOUT_KEYS = {"name", "description", "separator", "decimal", "encoding", "text_columns", "joints", "position", "orientation", "session", "target", "uncertainty", "time", "keep"}
_SECTION_KEYS = {
    "joints": {"columns", "units"},
    "position": {"columns", "units"},
    "orientation": {"form", "columns", "order", "sequence", "units"},
    "session": {"column"},
    "target": {"column"},
    "uncertainty": {"column", "units"},
    "time": {"column", "format"},
}
_KEEP_NAME = re.compile(r"[a-z][a-z0-9_]*")
_RESERVED = {"session", "target", "u95_mm", "time", "source_file", "source_row", "x", "y", "z", "qw", "qx", "qy", "qz"}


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


def _csv_keys(doc: dict, src: str) -> dict:
    """``separator``, ``decimal`` (one character each, different) and ``text_columns``."""
    kw: dict = {}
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
    return kw


def _joint_keys(doc: dict, src: str) -> dict:
    joints = _section(doc, "joints", src)
    if joints is None:
        return {"joints": ()}  # a tracker's export: its rows pair with a joint log (armcal import)
    if "columns" not in joints:
        raise DataError(f"{src}: [joints] columns is required (the joint column names, base to flange)")
    names = _names(joints["columns"], None, f"{src}: [joints] columns")
    if not 2 <= len(names) <= MAX_JOINT_COLUMNS:
        raise DataError(f"{src}: [joints] columns: expected 2 to {MAX_JOINT_COLUMNS} joint column names (one per joint, base to flange), found {len(names)}")
    kw = {"joints": names}
    if "units" in joints:
        kw["joint_units"] = _choice(joints["units"], JOINT_UNITS, f"{src}: [joints] units")
    return kw


def _position_keys(doc: dict, src: str) -> dict:
    pos = _section(doc, "position", src)
    kw: dict = {}
    if pos is not None:
        if "columns" in pos:
            kw["position"] = _names(pos["columns"], 3, f"{src}: [position] columns")
        if "units" in pos:
            kw["position_units"] = _choice(pos["units"], ("mm", "m"), f"{src}: [position] units")
    return kw


def _orientation_keys(doc: dict, src: str) -> dict:
    ori = _section(doc, "orientation", src)
    if ori is None:
        return {}
    form = _choice(ori.get("form"), _ORIENTATION_FORMS, f"{src}: [orientation] form")
    kw: dict = {"orientation": form}
    if form != "none":
        n = _ORIENTATION_WIDTH[form]
        if "columns" not in ori:
            raise DataError(f"{src}: [orientation] columns is required for form = {form!r} ({n} names)")
        kw["orientation_columns"] = _names(ori["columns"], n, f"{src}: [orientation] columns")
    if "order" in ori:
        order = ori["order"]
        if form != "quaternion" or not isinstance(order, str) or sorted(order) != list("wxyz"):
            raise DataError(f"{src}: [orientation] order is for quaternions only and must be a permutation of 'wxyz' (e.g. 'xyzw'), found {order!r}")
        kw["quat_order"] = order
    if form == "euler":
        from scipy.spatial.transform import Rotation

        seq = ori.get("sequence")
        try:
            Rotation.from_euler(seq, [0.0, 0.0, 0.0])
        except (ValueError, TypeError):
            raise DataError(f"{src}: [orientation] sequence must be a scipy Euler sequence such as 'XYZ' (intrinsic) or 'xyz' (extrinsic), found {seq!r}") from None
        kw["euler_sequence"] = seq
        kw["euler_units"] = _choice(ori.get("units", "deg"), ("deg", "rad"), f"{src}: [orientation] units")
    elif form == "rotvec":  # no default: UR controllers write radians, most other tools degrees
        if "units" not in ori:
            raise DataError(f"{src}: [orientation] units is required for form = 'rotvec': 'rad' (as UR controllers write rx, ry, rz) or 'deg'")
        if "sequence" in ori:
            raise DataError(f"{src}: [orientation] sequence is for form = 'euler' only, found it with form = 'rotvec'")
        kw["euler_units"] = _choice(ori["units"], ("deg", "rad"), f"{src}: [orientation] units")
    else:
        for key in ("sequence", "units"):
            if key in ori:
                raise DataError(f"{src}: [orientation] {key} is for form = 'euler' or 'rotvec' only, found it with form = {form!r}")
    return kw


def _label_keys(doc: dict, src: str) -> dict:
    kw = {}
    for key in ("session", "target"):
        sec = _section(doc, key, src)
        if sec is not None:
            col = sec.get("column")
            if not isinstance(col, str) or not col.strip():
                raise DataError(f"{src}: [{key}] column must be a column name, found {col!r}")
            kw[key] = col.strip()
    return kw


def _encoding_key(doc: dict, src: str) -> dict:
    if "encoding" not in doc:
        return {}
    enc = doc["encoding"]
    try:
        codecs.lookup(enc)
    except (LookupError, TypeError):
        raise DataError(f"{src}: encoding must be a text encoding Python knows (e.g. 'utf-8', 'latin-1', 'cp1252'), found {enc!r}") from None
    return {"encoding": enc}


def _kept_keys(doc: dict, src: str) -> dict:
    """``[uncertainty]``, ``[time]`` and ``[keep]``: the columns kept beside the pose."""
    kw: dict = {}
    unc = _section(doc, "uncertainty", src)
    if unc is not None:
        if unc.get("units", "mm") != "mm":
            raise DataError(f"{src}: [uncertainty] units must be 'mm' (the expanded 95 % uncertainty of a point), found {unc.get('units')!r}")
        kw["uncertainty"] = _names([unc.get("column")], 1, f"{src}: [uncertainty] column")[0]
    tim = _section(doc, "time", src)
    if tim is not None:
        kw["time"] = _names([tim.get("column")], 1, f"{src}: [time] column")[0]
        fmt = tim.get("format")
        if fmt is not None and (not isinstance(fmt, str) or "%" not in fmt):
            raise DataError(f"{src}: [time] format must be a strptime format such as '%d.%m.%Y %H:%M:%S.%f', found {fmt!r}")
        kw["time_format"] = fmt
    keep = doc.get("keep")
    if keep is not None:
        if not isinstance(keep, dict):
            raise DataError(f"{src}: [keep] must be a table of name = \"file column\", found {type(keep).__name__}")
        pairs = []
        for name, column in keep.items():
            if not _KEEP_NAME.fullmatch(name) or name in _RESERVED:
                raise DataError(f"{src}: [keep] name {name!r}: expected a lower-case name such as temperature_c that is not one of armcal's own columns")
            pairs.append((name, _names([column], 1, f"{src}: [keep] {name}")[0]))
        kw["keep"] = tuple(pairs)
    return kw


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
    for keys in (_csv_keys, _encoding_key, _joint_keys, _position_keys, _orientation_keys, _label_keys, _kept_keys):
        kw.update(keys(doc, src))
    layout = Layout(**kw)
    used = layout.mapped_columns()
    dup = sorted({c for c in used if used.count(c) > 1})
    if dup:
        raise DataError(f"{src}: column(s) {', '.join(dup)} mapped to more than one quantity")
    return layout


def load_layout(spec: str | Path | Layout | None) -> Layout:
    """The layout of ``spec``: None (native format), a built-in name, or a layout TOML path."""
    if spec is None:
        return NATIVE_LAYOUT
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
