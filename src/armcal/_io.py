"""Writing outputs so that nothing the user has is lost: a failure never leaves a half-written
output behind (:func:`atomic_path`, :func:`atomic_dir`), and a command replaces only what armcal
wrote itself, with ``--force`` (:func:`check_output`)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from armcal.errors import ArmcalError

__all__ = ["atomic_path", "atomic_dir", "output_dir", "check_output", "OutputError", "record_output", "mark_dir", "dir_kind", "file_kind"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path``; move it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs get the usual mode
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_dir(path: str | Path):
    """Yield a temporary directory beside ``path``; it replaces ``path`` only if the block succeeds.

    An existing ``path`` is kept until the new content is complete, then swapped out.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
            os.rmdir(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# What a command may replace


class OutputError(ArmcalError):
    """An output path that would replace something armcal did not write (or an earlier output
    without ``--force``)."""


MARKER = ".armcal-output.json"
"""The file that marks a directory as armcal's output: ``{"kind", "armcal_version", "files"}``."""

RECORD = ".armcal-outputs.json"
"""Per directory, the record of the files armcal wrote there: ``{"files": {name: {kind, sha256}}}``."""

DIR_KINDS = ("model", "compare", "tune", "experiment", "report", "export")
FILE_KINDS = ("measurements", "truth", "poses", "compensation")

_MODEL_FILES = {"model.json", "robot.toml", "networks.npz"}
_DIR_NAMES = {"model": "model directory", "compare": "comparison directory", "tune": "tuning directory", "experiment": "experiment directory", "report": "report directory", "export": "export directory"}
_FILE_NAMES = {"measurements": "measurement file", "truth": "simulation truth file", "poses": "pose file", "compensation": "compensation file"}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def dir_kind(path: str | Path) -> tuple[str | None, set[str]]:
    """(kind, files armcal wrote there) of an armcal output directory; (None, set()) for any other.

    A directory is armcal's when it holds :data:`MARKER`, or — a model directory, also one written
    before the marker existed — a ``model.json`` of format ``armcal-model``.
    """
    path = Path(path)
    doc = _read_json(path / MARKER)
    if isinstance(doc, dict) and doc.get("kind") in DIR_KINDS:
        return doc["kind"], {MARKER, *map(str, doc.get("files") or ())}
    doc = _read_json(path / "model.json")
    if isinstance(doc, dict) and doc.get("format") == "armcal-model":
        return "model", _MODEL_FILES | set(map(str, (doc.get("files") or {}))) | {"heldout.json"}
    return None, set()


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def file_kind(path: str | Path) -> str | None:
    """The kind of an output file armcal wrote and nobody changed since; None for any other file.

    armcal's own files cannot be told by their content (a simulated campaign has the columns of
    a real one, a pose file those of a target file), so each write is recorded in
    :data:`RECORD` beside it with the file's SHA-256: a file edited after armcal wrote it is the
    user's again.
    """
    path = Path(path)
    doc = _read_json(path.parent / RECORD)
    entry = doc.get("files", {}).get(path.name) if isinstance(doc, dict) and isinstance(doc.get("files"), dict) else None
    if not isinstance(entry, dict) or entry.get("kind") not in FILE_KINDS or not path.is_file():
        return None
    return entry["kind"] if entry.get("sha256") == _sha256(path) else None


def record_output(path: str | Path, kind: str) -> None:
    """Record the file ``path`` just written as armcal's output of ``kind`` (see :func:`file_kind`).

    Two processes recording in one directory at the same moment may lose one entry; the file is
    then treated as foreign (refused, never replaced): the safe side.
    """
    path = Path(path)
    rec = path.parent / RECORD
    doc = _read_json(rec)
    files = doc.get("files") if isinstance(doc, dict) and isinstance(doc.get("files"), dict) else {}
    files = {k: v for k, v in files.items() if (path.parent / k).is_file()}
    files[path.name] = {"kind": kind, "sha256": _sha256(path)}
    with atomic_path(rec) as tmp:
        tmp.write_text(json.dumps({"format": "armcal-outputs", "files": files}, indent=1))


def mark_dir(path: str | Path, kind: str) -> None:
    """Write :data:`MARKER` into the output directory ``path`` (listing the files now in it)."""
    path = Path(path)
    files = sorted(p.relative_to(path).as_posix() for p in path.rglob("*") if p.is_file() and p.name != MARKER)
    with atomic_path(path / MARKER) as tmp:
        tmp.write_text(json.dumps({"kind": kind, "armcal_version": _armcal_version(), "files": files}, indent=1))


def _armcal_version() -> str:
    from armcal._version import __version__

    return __version__


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_output(path: str | Path, kind: str, inputs=(), force: bool = False, option: str = "--out") -> Path:
    """Refuse, before any work, an output ``path`` whose writing could lose something of the user's.

    The rule of every armcal command that writes:

    - never ``/``, the current directory or one above it, nor a path that is (or holds) one of
      the command's ``inputs`` (existing paths among them; other entries, e.g. robot names, are
      ignored);
    - an existing directory (for the directory ``kind`` s of :data:`DIR_KINDS`) is replaced only
      if it is empty, or an armcal output directory of the same ``kind`` holding nothing armcal
      did not write there (see :func:`dir_kind`) — and then only with ``force``;
    - an existing file (for the file kinds of :data:`FILE_KINDS`) only if armcal recorded it as
      its output of the same ``kind``, unchanged since (see :func:`file_kind`), and ``force``.

    A ``tune`` directory is the exception: an existing one is the Optuna study that the command
    resumes, written to in place, so it needs no ``force``.

    The replacement itself is atomic (written beside, then renamed; :func:`atomic_path`,
    :func:`atomic_dir`). Returns ``path``; raises :class:`OutputError` (one line) otherwise.
    """
    if kind not in DIR_KINDS and kind not in FILE_KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    p = Path(path)
    full = Path(os.path.abspath(p))
    real = full.resolve()
    where = f"{option} {path}"
    if real == Path(real.anchor) or _inside(Path.cwd().resolve(), real):
        raise OutputError(f"{where}: the current directory or one above it; name a new {'directory' if kind in DIR_KINDS else 'file'} to write")
    for inp in inputs:
        if inp is None or not Path(inp).exists():
            continue
        ri = Path(inp).resolve()
        if _inside(ri, real):
            what = "is" if ri == real else "holds"
            raise OutputError(f"{where} {what} the input {inp}; write the output somewhere else")
    if p.is_symlink():
        raise OutputError(f"{where}: a symbolic link; give the path it points to, or a new name")
    if not p.exists():
        return p
    if kind in DIR_KINDS:
        want = _DIR_NAMES[kind]
        if not p.is_dir():
            raise OutputError(f"{where}: a file, not an armcal {want}; name a new directory")
        entries = list(p.iterdir())
        if not entries:
            return p
        found, written = dir_kind(p)
        if found is None:
            raise OutputError(f"{where}: a directory armcal did not write (it holds {entries[0].name}); name a new directory")
        if found != kind:
            raise OutputError(f"{where}: an armcal {_DIR_NAMES[found]}, not a {want}; name another directory")
        if kind == "tune":
            return p
        foreign = sorted(e.name for e in entries if e.name not in {w.split('/')[0] for w in written})
        if foreign:
            raise OutputError(f"{where}: an armcal {want} that also holds {foreign[0]}, which armcal did not write; move it out or name a new directory")
        if not force:
            raise OutputError(f"{where}: an earlier armcal {want}; add --force to replace it")
        return p
    want = _FILE_NAMES[kind]
    if p.is_dir():
        raise OutputError(f"{where}: a directory; name a {want} to write")
    found = file_kind(p)
    if found is None:
        raise OutputError(f"{where}: a file armcal did not write (or one changed since); name a new file")
    if found != kind:
        raise OutputError(f"{where}: an armcal {_FILE_NAMES[found]}, not a {want}; name another file")
    if not force:
        raise OutputError(f"{where}: an earlier armcal {want}; add --force to replace it")
    return p


@contextmanager
def output_dir(path: str | Path, kind: str):
    """:func:`atomic_dir` for an output directory of ``kind``: the marker is written last, so a
    directory that carries it is complete."""
    with atomic_dir(path) as tmp:
        yield tmp
        mark_dir(tmp, kind)
