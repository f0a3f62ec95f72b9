"""The ``armcal`` command line: parses arguments and calls the library, nothing more.

Bad input (an :class:`armcal.errors.ArmcalError`) is printed as one line on stderr with exit
status 2; data warnings are printed as ``armcal: warning: …`` lines.
"""

from __future__ import annotations

import argparse
import re
import sys
import warnings

from armcal._version import __version__
from armcal.cli import calibrate, deploy, experiments, importing, plan, robots, split, verify
from armcal.errors import ArmcalError

__all__ = ["main", "build_parser"]


# ----------------------------------------------------------------------------------------------
# Parser


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="armcal", description="Absolute-accuracy calibration of serial robot arms: six-axis, seven-axis, on a linear track, from a DH robot file or a URDF (lengths mm, angles deg at every interface).")
    ap.add_argument("--version", action="version", version=f"armcal {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    for group in (robots, plan, importing, calibrate, split, experiments, deploy, verify):
        group.register(sub)
    for p in sub.choices.values():  # errors found after the sub-command's own parse (extra arguments)
        p.set_defaults(_subparser=p)  # are reported with its usage, not the top-level one
    return ap


_NUMBER_LIST = re.compile(r"^-\d[\d.eE+-]*(,\s*[-+]?[\d.][\d.eE+-]*)+$")  # "-4229,-271,282": a value, never an option


def _glue_number_lists(argv: list[str]) -> list[str]:
    """``--opt -4229,-271,282`` as ``--opt=-4229,-271,282``: argparse takes a value that starts
    with '-' and is not one plain number for an option, and would stop with "expected one
    argument" (a tracker position or a work object in the robot's negative half)."""
    out: list[str] = []
    for a in argv:
        if _NUMBER_LIST.match(a) and out and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def main(argv=None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(_glue_number_lists(list(sys.argv[1:] if argv is None else argv)))
    if extra:
        getattr(args, "_subparser", parser).error(f"unrecognized arguments: {' '.join(extra)}")

    def show(message, category, filename, lineno, file=None, line=None):
        print(f"armcal: warning: {message}", file=sys.stderr)

    warnings.showwarning = show
    try:
        return int(args.func(args) or 0)
    except ArmcalError as exc:
        msg = str(exc).strip().splitlines()
        print(f"armcal: error: {' '.join(m.strip() for m in msg)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("armcal: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
