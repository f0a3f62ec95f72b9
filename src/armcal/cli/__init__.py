"""The ``armcal`` command line: :mod:`.main` builds the parser and runs a command; one module per
command group (:mod:`.experiments`, :mod:`.deploy`) and the shared option helpers (:mod:`.options`).
The command modules only parse arguments and call the library."""

from armcal.cli.main import build_parser, main

__all__ = ["main", "build_parser"]
