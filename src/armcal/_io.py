"""Writing outputs so that nothing the user has is lost: a failure never leaves a half-written
output behind (:func:`atomic_path`, :func:`atomic_dir`), and a command replaces only what armcal
wrote itself, with ``--force`` (:func:`output_problem`)."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_path", "atomic_dir", "output_dir", "output_problem", "record_output", "dir_kind", "file_kind"]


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


RECORD = ".armcal-outputs.json"
"""Per directory, the record of the outputs armcal wrote there:
``{"format": "armcal-outputs", "outputs": {name: {"kind", "files": {relative path: sha256}}}}``
(a file output has the one relative path ``""``)."""

DIR_KINDS = ("model", "compare", "tune", "experiment", "report", "export")
FILE_KINDS = ("measurements", "truth", "poses", "compensation", "joints")

_MODEL_FILES = {"model.json", "robot.toml", "networks.npz"}
_DIR_NAMES = {"model": "model directory", "compare": "comparison directory", "tune": "tuning directory", "experiment": "experiment directory", "report": "report directory", "export": "export directory"}
_FILE_NAMES = {"measurements": "measurement file", "truth": "simulation truth file", "poses": "pose file", "compensation": "compensation file", "joints": "joint file"}


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _hashes(path: Path) -> dict[str, str]:
    if path.is_file():
        return {"": _sha256(path)}
    return {p.relative_to(path).as_posix(): _sha256(p) for p in sorted(path.rglob("*")) if p.is_file()}


def _entry(path: Path) -> dict | None:
    doc = _read_json(path.parent / RECORD)
    outs = doc.get("outputs") if isinstance(doc, dict) else None
    entry = outs.get(path.name) if isinstance(outs, dict) else None
    return entry if isinstance(entry, dict) and isinstance(entry.get("files"), dict) else None


def file_kind(path: str | Path) -> str | None:
    """The kind of an output file armcal wrote and nobody changed since; None for any other file.

    armcal's own files cannot be told by their content (a simulated campaign has the columns of
    a real one, a pose file those of a target file), so each write is recorded in
    :data:`RECORD` of the file's directory with its SHA-256: a file changed after armcal wrote it
    is the user's again.
    """
    path = Path(path)
    entry = _entry(path)
    if entry is None or entry.get("kind") not in FILE_KINDS or not path.is_file():
        return None
    return entry["kind"] if entry["files"] == {"": _sha256(path)} else None


def dir_kind(path: str | Path) -> tuple[str | None, str | None]:
    """(kind, first entry armcal did not write or that changed since) of an armcal output
    directory; ``(None, None)`` for any other directory.

    A directory is armcal's when :data:`RECORD` beside it says so (the record holds the SHA-256
    of every file, so nothing is put inside the directory itself), or — a model directory, also
    one written before the record or by :meth:`armcal.Calibrator.save` — when it holds a
    ``model.json`` of format ``armcal-model`` and nothing but the files a model directory holds
    (a model directory is also rewritten by the Python API, so its record is not needed).
    A ``tune`` directory is written to in place
    (its study database changes), so only its kind is checked.
    """
    path = Path(path)
    entry = _entry(path)
    if entry is not None and entry.get("kind") in DIR_KINDS and entry["kind"] != "model":
        if entry["kind"] == "tune":
            return "tune", None
        now, then = _hashes(path), entry["files"]
        odd = sorted(k for k, v in now.items() if then.get(k) != v)
        return entry["kind"], (odd[0] if odd else None)
    doc = _read_json(path / "model.json")
    if isinstance(doc, dict) and doc.get("format") == "armcal-model":
        known = _MODEL_FILES | set(map(str, doc.get("files") or {}))
        odd = sorted(p.name for p in path.iterdir() if p.name not in known)
        return "model", (odd[0] if odd else None)
    return None, None


@contextmanager
def _locked(path: Path):
    """``path`` opened for reading and rewriting under an exclusive lock (where the OS has one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+", encoding="utf-8") as f:
        try:
            import fcntl

            fcntl.flock(f, fcntl.LOCK_EX)
        except ImportError:  # pragma: no cover - Windows: no lock, a lost entry means a refusal
            pass
        yield f


def record_output(path: str | Path, kind: str) -> None:
    """Record ``path`` (a file, or a directory of ``kind`` in :data:`DIR_KINDS`), just written,
    as armcal's output (see :func:`file_kind`, :func:`dir_kind`).

    The record is rewritten under a file lock, so processes writing beside each other (several
    ``armcal tune`` workers) keep each other's entries; a damaged record counts as none, which
    makes armcal refuse, never replace.
    """
    path = Path(path)
    files = {} if kind == "tune" else _hashes(path)
    with _locked(path.parent / RECORD) as f:
        f.seek(0)
        try:
            doc = json.loads(f.read() or "{}")
        except ValueError:
            doc = {}
        outs = doc.get("outputs") if isinstance(doc, dict) and isinstance(doc.get("outputs"), dict) else {}
        outs = {k: v for k, v in outs.items() if (path.parent / k).exists()}
        outs[path.name] = {"kind": kind, "files": files}
        f.seek(0)
        f.truncate()
        f.write(json.dumps({"format": "armcal-outputs", "outputs": outs}, indent=1))
        f.flush()
        os.fsync(f.fileno())


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def output_problem(path: str | Path, kind: str, inputs=(), force: bool = False, option: str = "--out") -> str | None:
    """Why writing the output ``path`` could lose something of the user's (one line), or None.

    Called by every command before any work, so that a refusal costs nothing.

    The rule of every armcal command that writes:

    - never ``/``, the current directory or one above it, nor a path that is (or holds) one of
      the command's ``inputs`` (existing paths among them; other entries, e.g. robot names, are
      ignored);
    - an existing directory (for the directory ``kind`` s of :data:`DIR_KINDS`) is replaced only
      if it is empty, or an armcal output directory of the same ``kind`` holding nothing armcal
      did not write there, unchanged since (see :func:`dir_kind`) — and then only with ``force``;
    - an existing file (for the file kinds of :data:`FILE_KINDS`) only if armcal recorded it as
      its output of the same ``kind``, unchanged since (see :func:`file_kind`), and ``force``.

    How armcal knows its own outputs: each command records what it wrote in :data:`RECORD`
    beside the output (:func:`record_output`), with the SHA-256 of every file, because content
    alone cannot tell them from the user's files (a simulated campaign has the columns of a real
    one) and a marker inside an output directory would change what the directory holds.

    A ``tune`` directory is the exception: an existing one is the Optuna study that the command
    resumes, written to in place, so it needs no ``force``.

    The replacement itself is atomic (written beside, then renamed; :func:`atomic_path`,
    :func:`atomic_dir`). The message starts with ``option`` and ``path`` and says what to do
    (this layer-0 module raises nothing of armcal's; the command line raises it as an error).
    """
    if kind not in DIR_KINDS and kind not in FILE_KINDS:
        raise ValueError(f"unknown output kind {kind!r}")
    p = Path(path)
    real = Path(os.path.abspath(p)).resolve()
    where = f"{option} {path}"
    if real == Path(real.anchor) or _inside(Path.cwd().resolve(), real):
        return f"{where}: the current directory or one above it; name a new {'directory' if kind in DIR_KINDS else 'file'} to write"
    for inp in inputs:
        if inp is None or not Path(inp).exists():
            continue
        ri = Path(inp).resolve()
        if _inside(ri, real):
            what = "is" if ri == real else "holds"
            return f"{where} {what} the input {inp}; write the output somewhere else"
    if p.is_symlink():
        return f"{where}: a symbolic link; give the path it points to, or a new name"
    if not p.exists():
        return None
    if kind in DIR_KINDS:
        want = _DIR_NAMES[kind]
        if not p.is_dir():
            return f"{where}: a file, not an armcal {want}; name a new directory"
        entries = list(p.iterdir())
        if not entries:
            return None
        found, odd = dir_kind(p)
        if found is None:
            return f"{where}: a directory armcal did not write (it holds {sorted(e.name for e in entries)[0]}); name a new directory"
        if found != kind:
            return f"{where}: an armcal {_DIR_NAMES[found]}, not a {want}; name another directory"
        if kind == "tune":
            return None
        if odd is not None:
            return f"{where}: an armcal {want}, but {odd} in it was not written by armcal or changed since; move it out or name a new directory"
        if not force:
            return f"{where}: an earlier armcal {want}; add --force to replace it"
        return None
    want = _FILE_NAMES[kind]
    if p.is_dir():
        return f"{where}: a directory; name a {want} to write"
    found = file_kind(p)
    if found is None:
        return f"{where}: a file armcal did not write (or one changed since); name a new file"
    if found != kind:
        return f"{where}: an armcal {_FILE_NAMES[found]}, not a {want}; name another file"
    if not force:
        return f"{where}: an earlier armcal {want}; add --force to replace it"
    return None


@contextmanager
def output_dir(path: str | Path, kind: str):
    """:func:`atomic_dir` for an output directory of ``kind``, recorded (:func:`record_output`)
    once it is complete."""
    with atomic_dir(path) as tmp:
        yield tmp
    record_output(path, kind)
