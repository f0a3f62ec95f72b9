"""The certificate parts of a calibration report: the customer's metadata, the data provenance,
whether the evaluation data are independent of the calibration data, pass/fail verdicts, the
one number format of the page, and the PDF printed by headless Chromium.

Used by :mod:`armcal.experiments.report`; see ``docs/certificate.md`` for the metadata file.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from armcal.errors import ArmcalError

__all__ = [
    "DECIMALS",
    "META_KEYS",
    "format_value",
    "read_meta",
    "check_meta",
    "meta_rows",
    "provenance_items",
    "data_sha256",
    "independence",
    "verdict",
    "find_chromium",
    "print_pdf",
]

DECIMALS = 4
"""Decimals of every mm and deg value on the page: 0.1 µm and 0.0001° — finer than a laser
tracker resolves, so no digit that means something is lost, and one resolution throughout."""

META_KEYS = {
    "customer": "customer",
    "robot_model": "robot model",
    "robot_serial": "robot serial number",
    "controller": "controller",
    "instrument": "measuring instrument",
    "instrument_serial": "instrument serial number",
    "operator": "operator",
    "place": "place of calibration",
    "temperature_c": "ambient temperature (°C)",
    "measurement_date": "date of measurement",
    "calibration_date": "date of calibration",
}
"""The keys of a ``--meta`` TOML file and the label each gets on the certificate (all optional)."""


class MetaError(ArmcalError):
    """A ``--meta`` file that cannot be read or holds a key the certificate does not know."""


def format_value(x) -> str:
    """A length (mm) or an angle (deg) as the page writes it: :data:`DECIMALS` decimals; ``–``
    for a missing or non-finite value."""
    if x is None or isinstance(x, bool):
        return "–"
    try:
        v = float(x)
    except (TypeError, ValueError):
        return str(x)
    if not math.isfinite(v):
        return "–"
    return f"{v:.{DECIMALS}f}"


# --------------------------------------------------------------------------- metadata


def check_meta(doc: dict, source: str = "<meta>") -> dict:
    """``doc``'s entries in :data:`META_KEYS` order (checking it twice gives the same); MetaError
    on an unknown key (naming the valid ones), a value that is a table, a list or a boolean, or a
    temperature that is not a number."""
    unknown = [k for k in doc if k not in META_KEYS]
    if unknown:
        raise MetaError(f"{source}: unknown key(s) {', '.join(map(repr, unknown))}; valid keys: {', '.join(META_KEYS)}")
    out = {}
    for key in META_KEYS:
        if key not in doc:
            continue
        v = doc[key]
        if isinstance(v, (dict, list)):
            raise MetaError(f"{source}: {key} must be a string, number or date, found a {'table' if isinstance(v, dict) else 'list'}")
        if isinstance(v, bool):
            raise MetaError(f"{source}: {key} must be a string, number or date, found {str(v).lower()}")
        if key == "temperature_c" and not isinstance(v, (int, float)):
            raise MetaError(f"{source}: temperature_c must be a number of °C (e.g. 20.5), found {v!r}")
        out[key] = v
    return out


def meta_rows(meta: dict) -> list[tuple[str, str]]:
    """(label, text) rows of checked metadata: dates ISO 8601, the temperature in °C."""
    rows = []
    for key, v in meta.items():
        if isinstance(v, (_dt.date, _dt.datetime, _dt.time)):
            v = v.isoformat()
        elif key == "temperature_c":
            v = f"{float(v):g}"
        rows.append((META_KEYS[key], str(v)))
    return rows


def read_meta(path) -> dict:
    """The checked metadata of a TOML file (:func:`check_meta`); MetaError with one line when the
    file is missing or not TOML."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MetaError(f"{path}: file not found (expected a TOML file with keys {', '.join(META_KEYS)})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MetaError(f"{path}: cannot read the file ({exc.__class__.__name__})") from None
    except tomllib.TOMLDecodeError as exc:
        raise MetaError(f"{path}: not a valid TOML file ({str(exc).splitlines()[0]})") from None
    return check_meta(doc, str(path))


# --------------------------------------------------------------------------- provenance


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, object]]:
    items = []
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            items += _flatten(v, f"{name}.")
        else:
            items.append((name, v))
    return items


_PROVENANCE_LABELS = {
    "data_file": "calibration data file",
    "data_sha256": "calibration data SHA-256",
    "n_poses": "calibration poses",
    "position_only": "position only",
    "date_utc": "calibrated (UTC)",
    "armcal_version": "armcal version",
    "command": "command line",
    "robot_sha256": "robot file SHA-256",
    "training_poses": "training-pose fingerprints",
}


def provenance_items(model_meta: dict) -> list[tuple[str, str]]:
    """(label, value) rows of a model.json's ``provenance`` (known keys named in words, others
    as they are, nested tables flattened to ``a.b``, long lists counted), and the armcal version
    that wrote the model; empty values are skipped."""
    prov = model_meta.get("provenance") if isinstance(model_meta.get("provenance"), dict) else {}
    rows = [] if "armcal_version" in prov else [("armcal version", str(model_meta.get("armcal_version", "–")))]
    for name, v in _flatten(prov):
        if v is None or v == "":
            continue
        if isinstance(v, (list, tuple)):
            v = f"{len(v)} recorded" if len(v) > 8 else " ".join(map(str, v))
        elif isinstance(v, bool):
            v = "yes" if v else "no"
        rows.append((_PROVENANCE_LABELS.get(name, name), str(v)))
    return rows


def _training_sha256(model_meta: dict) -> str | None:
    """The SHA-256 of the calibration data file in a model.json's provenance, if it has one: a
    key path that names the data and a SHA-256 (``data_sha256``, ``data.sha256`` …)."""
    prov = model_meta.get("provenance")
    if not isinstance(prov, dict):
        return None
    for name, v in _flatten(prov):
        low = name.lower()
        if "sha256" in low.replace("-", "").replace("_", "") and "data" in low and "robot" not in low and isinstance(v, str):
            return v.lower()
    return None


def data_sha256(path) -> str | None:
    """SHA-256 (hex) of a data file; None for a directory or a path that is not a file."""
    p = Path(path)
    if not p.is_file():
        return None
    h = hashlib.sha256()
    with p.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _pose_keys(data) -> set:
    """Poses as hashable keys: joints (rad, 9 decimals) and measured position (mm, 6 decimals)."""
    q = np.round(np.asarray(data.q, dtype=np.float64), 9)
    p = np.round(np.asarray(data.position, dtype=np.float64), 6)
    return {tuple(r) for r in np.hstack([q, p])}


def independence(model_meta: dict, data, data_path=None, train=None, seen: int | None = None) -> dict:
    """Whether the evaluation ``data`` are independent of the model's calibration data.

    Compares the SHA-256 of ``data_path`` with the calibration data's in the model's provenance,
    and the poses themselves: with the calibration data ``train`` (Measurements), and ``seen``,
    the number of ``data`` poses found among the training-pose fingerprints the model carries
    (None when it carries none).

    Returns:
        ``{"status": "held-out" | "in-sample" | "unverified", "shared": poses also in ``train``
        (or None), "text": one sentence for the page}``.
    """
    want = _training_sha256(model_meta)
    have = None if data_path is None else data_sha256(data_path)
    counts = [] if seen is None else [int(seen)]
    if train is not None:
        counts.append(len(_pose_keys(data) & _pose_keys(train)))
    shared = max(counts) if counts else None
    if want is not None and have is not None and want == have:
        return {"status": "in-sample", "shared": shared, "text": "The evaluation data are the calibration data (same SHA-256): every figure below is in-sample and is not a measure of accuracy."}
    if shared:
        return {"status": "in-sample", "shared": shared, "text": f"{shared} of the {data.n} evaluation poses are also in the calibration data: the figures below are in-sample (or partly so) and are not a measure of accuracy."}
    if (want is not None and have is not None) or shared == 0:
        how = "SHA-256 of the file differs from the calibration data's" if want is not None and have is not None else ""
        if shared == 0:
            how = f"{how}{'; ' if how else ''}no pose in common with the calibration data"
        return {"status": "held-out", "shared": shared, "text": f"The evaluation data are held out from the calibration ({how})."}
    return {"status": "unverified", "shared": shared, "text": "The model carries no SHA-256 or pose fingerprints of its calibration data and no calibration file was given (--train): that these data are held out cannot be checked."}


def verdict(value, tolerance) -> str:
    """``"PASS"`` when ``value ≤ tolerance`` (same unit), ``"FAIL"`` when above, ``"–"`` when
    either is missing."""
    if value is None or tolerance is None or not math.isfinite(float(value)):
        return "–"
    return "PASS" if float(value) <= float(tolerance) else "FAIL"


# --------------------------------------------------------------------------- PDF


def find_chromium() -> str:
    """The headless browser that prints the PDF: ``chromium`` on the PATH or /usr/bin/chromium."""
    exe = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    if exe is None:
        raise ArmcalError("--pdf needs Chromium (/usr/bin/chromium): install it with scripts/install-chromium.sh (apt-get install chromium)")
    return exe


def print_pdf(html_path, pdf_path, *, timeout_s: float = 120.0) -> Path:
    """Print ``html_path`` to ``pdf_path`` (A4, the page's print stylesheet) with headless Chromium."""
    exe = find_chromium()
    html_path, pdf_path = Path(html_path).resolve(), Path(pdf_path)
    part = pdf_path.with_name(f".{pdf_path.stem}.part.pdf")  # renamed only once Chromium succeeded
    with tempfile.TemporaryDirectory(prefix="armcal-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
               "--disable-component-update", "--disable-sync", f"--user-data-dir={profile}", "--no-pdf-header-footer",
               "--virtual-time-budget=5000", f"--print-to-pdf={part.resolve()}", html_path.as_uri()]
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise ArmcalError(f"Chromium did not print {html_path.name} within {timeout_s:.0f} s") from None
    if run.returncode != 0 or not part.is_file() or part.stat().st_size == 0:
        part.unlink(missing_ok=True)
        tail = (run.stderr or "").strip().splitlines()[-1:] or ["no message"]
        raise ArmcalError(f"Chromium could not print {html_path.name} to PDF (exit {run.returncode}: {tail[0]})")
    os.replace(part, pdf_path)
    return pdf_path
