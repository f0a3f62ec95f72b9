"""Option helpers shared by the ``armcal`` sub-command modules: data options, reading, progress,
hyper-parameter files and the one-line error summary."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from armcal.errors import ArmcalError

__all__ = ["label_column", "read_data", "data_opts", "force_opt", "check_out", "OutputError", "progress_callback", "show_progress", "fmt_report", "load_params", "positive_int", "positive_float", "urdf_opts"]


def force_opt(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true", help="replace an earlier output of this command (never anything else)")


class OutputError(ArmcalError):
    """An output path whose writing would replace something armcal did not write (or an
    earlier output, without ``--force``)."""


def check_out(args, kind: str, *inputs, path=None, option: str = "--out") -> None:
    """Refuse ``--out`` (or ``path``) before any work if writing it could lose something of the
    user's (the rule: :func:`armcal._io.output_problem`); ``inputs``: the command's input paths."""
    from armcal._io import output_problem

    problem = output_problem(args.out if path is None else path, kind, inputs, force=getattr(args, "force", False), option=option)
    if problem is not None:
        raise OutputError(problem)


def read_data(args, path=None, robot=None):
    """The measurements of ``path`` (default ``args.data``); ``robot``: the arm they were
    measured on, where the command knows it (joint count checked, prismatic joints in mm)."""
    from armcal.data.tables import read_measurements

    return read_measurements(path or args.data, joint_units=args.joint_units, layout=args.layout, missing="skip" if getattr(args, "skip_missing", False) else "error", robot=robot)


def data_opts(p: argparse.ArgumentParser, *, measurements: bool = True) -> None:
    """The options of reading a data file; ``measurements``: the command reads measurements
    (``--skip-missing`` applies), not joints alone."""
    p.add_argument("--joint-units", choices=("deg", "rad"), default="deg", help="unit of the joint angle columns q1…qN (default deg; a prismatic joint's column is always mm)")
    p.add_argument("--layout", default=None, help="column mapping of a foreign file: a built-in layout name (e.g. ipa-series-c) or a layout TOML")
    if measurements:
        p.add_argument("--skip-missing", action="store_true", help="leave out rows with an empty joint, position or orientation cell (readings the tracker lost), with a warning naming them; default: such a cell is an error")


def progress_callback(args):
    if not getattr(args, "progress", False) and not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    bars = {}

    def cb(stage, epoch, total):
        bar = bars.get(stage)
        if bar is None:
            bar = bars[stage] = tqdm(total=total, desc=stage, file=sys.stderr, leave=False, unit="epoch")
        bar.n = epoch
        bar.refresh()
        if epoch >= total:
            bar.close()

    cb.close = lambda: [b.close() for b in bars.values()]
    return cb


def fmt_report(rep: dict, label: str = "") -> str:
    p = rep["position_mm"]
    line = f"{label:<10} n={rep['n']:<6} position mm: mean {p['mean']:.4f} rmse {p['rmse']:.4f} max {p['max']:.4f} std {p['std']:.4f} p95 {p['p95']:.4f}"
    o = rep.get("orientation_deg")
    if o:
        line += f" | orientation deg: mean {o['mean']:.4f} rmse {o['rmse']:.4f} max {o['max']:.4f} std {o['std']:.4f} p95 {o['p95']:.4f}"
    return line


def load_params(path):
    if path is None:
        return None
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ArmcalError(f"--params {path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArmcalError(f"--params {path}: not a JSON file of hyper-parameters ({exc})") from None
    if isinstance(doc, dict) and "params" in doc and isinstance(doc["params"], dict):
        doc = doc["params"]
    if not isinstance(doc, dict):
        raise ArmcalError(f"--params {path}: expected a JSON object of hyper-parameters, found {type(doc).__name__}")
    return doc


def show_progress(args) -> bool:
    return bool(getattr(args, "progress", False)) or sys.stderr.isatty()


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {v}")
    return v


def positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, found {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, found {text}")
    return v


def label_column(extra, column: str):
    """The text labels of ``column`` in a table's extra columns (session, target), or None."""
    if extra is None or column not in extra:
        return None
    return extra[column].astype(str).to_numpy()


def urdf_opts(p) -> None:
    """``--base-link`` / ``--tip-link``: the chain of a URDF ``--robot`` with more than one."""
    p.add_argument("--base-link", default=None, help="with a URDF --robot: the link the chain starts from (default the URDF's root link)")
    p.add_argument("--tip-link", default=None, help="with a URDF --robot: the link the chain ends at, its flange (needed where the URDF is a tree of several tips)")
