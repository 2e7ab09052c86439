"""Imports flow downward only (docs/architecture.md "Layers"): every module's imports, parsed with ast.

contracts → cores → simulation → nodes → app. A core imports contracts and its own package only; nothing
imports a layer above its own. Lazy imports inside functions count too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PACKAGE_DIRS = {
    "contracts": "magrehab.contracts",
    "drivers": "magrehab.drivers",
    "estimation": "magrehab.estimation",
    "supervisor": "magrehab.supervisor",
    "scheduler": "magrehab.scheduler",
    "viz": "magrehab.viz",
    "nodes": "magrehab.nodes",
    "app": "magrehab.app",
}
"""Repository folder → installed package (pyproject.toml's package-dir)."""

LAYER_OF_PREFIX = [  # the longest matching prefix wins
    ("magrehab.contracts", 0),
    ("magrehab.platform", 0),
    ("magrehab.protocols", 0),
    ("magrehab.scenarios", 0),
    ("magrehab.drivers", 1),
    ("magrehab.estimation", 1),
    ("magrehab.supervisor", 1),
    ("magrehab.scheduler", 1),
    ("magrehab.viz", 1),
    ("magrehab.drivers.sim", 2),
    ("magrehab.nodes", 3),
    ("magrehab.app", 4),
]
LAYER_NAMES = ["contracts", "cores", "simulation", "nodes", "app"]
CORES = 1


def layer_of(module: str) -> tuple[int, str]:
    """(layer rank, the package that defines it) of a ``magrehab.*`` module."""
    best = max((p for p in LAYER_OF_PREFIX if module == p[0] or module.startswith(p[0] + ".")),
               key=lambda p: len(p[0]))
    return best[1], best[0]


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT)
    parts = list(rel.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join([PACKAGE_DIRS[parts[0]], *parts[1:]])


def imported_modules(path: Path, module: str) -> list[tuple[int, str]]:
    """(line, absolute module) of every magrehab import in a file, relative imports resolved."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found += [(node.lineno, f"{base}.{a.name}") for a in node.names] if not node.module else \
                [(node.lineno, base)]
    return [(line, m) for line, m in found if m == "magrehab" or m.startswith("magrehab.")]


def upward_imports(path: Path) -> list[str]:
    """One line per import in ``path`` that goes up a layer, or sideways from one core into another."""
    module = module_name(path)
    rank, own = layer_of(module)
    bad = []
    for line, target in imported_modules(path, module):
        if target in ("magrehab",):
            continue
        t_rank, t_pkg = layer_of(target)
        sideways = rank == CORES and t_rank == CORES and t_pkg != own
        if t_rank > rank or sideways:
            bad.append(f"{path.relative_to(ROOT)}:{line}: {LAYER_NAMES[rank]} module {module} imports "
                       f"{LAYER_NAMES[t_rank]} module {target}")
    return bad


def source_files() -> list[Path]:
    return sorted(p for d in PACKAGE_DIRS for p in (ROOT / d).rglob("*.py"))


def test_every_package_folder_is_covered() -> None:
    assert len(source_files()) > 60
    for p in source_files():
        layer_of(module_name(p))  # raises ValueError (max of nothing) for a module outside every layer


@pytest.mark.parametrize("path", source_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_import_goes_up_a_layer(path: Path) -> None:
    assert upward_imports(path) == []


def test_an_upward_import_is_caught(tmp_path: Path) -> None:
    """The check itself can fail: a contracts module importing the app, and a core importing another core."""
    probe = ROOT / "contracts" / "_layer_probe.py"
    probe.write_text("from magrehab.app import cli\n")
    try:
        assert upward_imports(probe) == [
            "contracts/_layer_probe.py:1: contracts module magrehab.contracts._layer_probe imports app module "
            "magrehab.app"]
    finally:
        probe.unlink()
    probe = ROOT / "supervisor" / "_layer_probe.py"
    probe.write_text("def f():\n    from magrehab.drivers.protocol import FLAG_TIMEOUT_STOP\n")
    try:
        assert len(upward_imports(probe)) == 1
    finally:
        probe.unlink()
