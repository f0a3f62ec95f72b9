"""The sub-commands that live beside their library modules (experiments, compensation, export).

Each module named here has ``register(subparsers)`` adding its commands to ``armcal``; the
heavy imports happen inside the command functions, so ``armcal --help`` stays fast.
"""

from __future__ import annotations

import importlib

_MODULES = ("armcal.cli_experiments", "armcal.cli_compensate")


def _load():
    out = []
    for name in _MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a module of a feature not installed in this tree
            if exc.name == name:
                continue
            raise
        out.append(mod.register)
    return out


REGISTER = _load()
