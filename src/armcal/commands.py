"""The sub-commands that live beside their library modules (experiments, compensation, export).

Each module here has ``register(subparsers)`` adding its commands to ``armcal``; the heavy imports
happen inside the command functions, so ``armcal --help`` stays fast.
"""

from __future__ import annotations

from . import cli_compensate, cli_experiments

REGISTER = [cli_experiments.register, cli_compensate.register]
