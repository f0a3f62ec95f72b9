"""The package's imports run one way: geometry → model → data → identification / learning →
calibrator → the applications → the command line (docs/architecture.md).

The test reads every module with ``ast`` (imports inside functions included), so an import that
hides in a function to dodge a cycle is caught as well.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Units and their layer; a unit may import its own modules and any unit of a lower layer only.
# Units of the same layer (identification / learning, export / experiments) do not import each other.
LAYERS = {
    "armcal.errors": 0,
    "armcal._version": 0,
    "armcal._io": 0.5,  # utilities that may raise armcal's errors
    "armcal._threads": 0.5,
    "armcal.methods": 0.5,
    "armcal.geometry": 1,
    "armcal.model": 2,
    "armcal.data": 3,
    "armcal.identification": 4,
    "armcal.learning": 4,
    "armcal.fitting": 5,  # the stages of Calibrator.fit, beside simulate
    "armcal.calibrator": 5.5,  # the entry point over its stages: it imports armcal.fitting, never the reverse
    "armcal.simulate": 5,
    "armcal.compensate": 6,
    "armcal.export": 7,
    "armcal.experiments": 7,
    "armcal.iso9283": 7,
    "armcal.cli": 8,
    "armcal.demo": 9,
    "armcal.__main__": 9,
    "armcal": 10,  # the package's lazy public API
}


def _modules() -> dict[str, Path]:
    mods = {}
    for f in (SRC / "armcal").rglob("*.py"):
        parts = f.relative_to(SRC).with_suffix("").parts
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """The armcal modules that module ``name`` imports (``from pkg import sub`` counts as ``pkg.sub``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                head = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*head, base] if base else head)
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
        else:
            continue
        out |= {t for t in targets if t in mods and t != name}
    return out


def _unit(name: str) -> str:
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        if ".".join(parts[:k]) in LAYERS:
            return ".".join(parts[:k])
    raise AssertionError(f"{name} belongs to no layer: add its unit to LAYERS and docs/architecture.md")


def _graph():
    mods = _modules()
    return {m: _imports(m, p, mods) for m, p in mods.items()}


def test_every_module_has_a_layer():
    for m in _graph():
        _unit(m)


def test_imports_run_one_way():
    bad = []
    for m, targets in _graph().items():
        um = _unit(m)
        for t in targets:
            ut = _unit(t)
            if ut != um and LAYERS[ut] >= LAYERS[um]:
                bad.append(f"{m} imports {t} (layer {LAYERS[ut]} from layer {LAYERS[um]})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(u):
        state[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if state.get(v) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(v):] + [v]))
            if not state.get(v):
                visit(v)
        stack.pop()
        state[u] = 2

    for u in sorted(graph):
        if not state.get(u):
            visit(u)


def test_the_checker_sees_a_backward_import(tmp_path):
    """The rule is not vacuous: a geometry module importing the calibrator is flagged."""
    mods = _modules()
    f = tmp_path / "bad.py"
    f.write_text("def f():\n    from armcal.calibrator import Calibrator\n")
    found = _imports("armcal.geometry.bad", f, mods)
    assert found == {"armcal.calibrator"}
    assert LAYERS[_unit("armcal.calibrator")] > LAYERS[_unit("armcal.geometry.bad")]
