"""The folders are layers (pyproject.toml, ``[tool.importlinter]``): a module imports only its own
folder and the folders below it, and no module imports itself back through others."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import grimp

ROOT = Path(__file__).parents[1]
PACKAGES = ("combat", "proto", "bicnet", "control", "replay", "actors", "learner", "experiments")


def lint_imports(tree: Path) -> subprocess.CompletedProcess:
    """``lint-imports`` on the contract of ``tree``'s pyproject.toml, importing ``tree``'s packages."""
    executable = Path(sys.executable).parent / "lint-imports"
    return subprocess.run([str(executable), "--no-cache"], cwd=tree, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"})


def test_the_tree_keeps_its_layers():
    result = lint_imports(ROOT)
    assert result.returncode == 0 and "1 kept, 0 broken" in result.stdout, result.stdout + result.stderr


def test_an_upward_import_is_refused(tmp_path):
    """The contract's own failing output on a copy of the tree in which the agent imports a service."""
    for name in (*PACKAGES, "pyproject.toml"):
        source = ROOT / name
        (shutil.copytree if source.is_dir() else shutil.copy)(source, tmp_path / name)
    policy = tmp_path / "bicnet" / "policy.py"
    policy.write_text(policy.read_text() + "\nfrom learner import tracking  # noqa: E402, F401 (upward)\n")
    result = lint_imports(tmp_path)
    assert result.returncode != 0 and "0 kept, 1 broken" in result.stdout, result.stdout + result.stderr
    assert "bicnet is not allowed to import learner" in result.stdout
    assert "bicnet.policy -> learner.tracking" in result.stdout


def test_no_module_imports_itself_back():
    """No import cycles, also through imports inside functions."""
    graph = grimp.build_graph(*PACKAGES)
    cycles = sorted({tuple(sorted((m, n))) for m in graph.modules for n in graph.find_modules_directly_imported_by(m)
                     if graph.find_shortest_chain(importer=n, imported=m)})
    assert cycles == []
