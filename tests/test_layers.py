"""The layers of docs/architecture.md (cli -> converters -> gslog -> slam, imports pointing down only),
and the tests' own: fixtures in conftest.py, shared code in helpers.py."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_packages_import_only_downwards():
    """import-linter's layers contract in pyproject.toml: converters -> gslog -> slam."""
    pytest.importorskip("importlinter")
    done = subprocess.run([sys.executable, "-c", "from importlinter.cli import lint_imports_command as c; c()",
                           "--no-cache"], cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


def test_nothing_imports_the_cli():
    """cli.py is a module, which import-linter cannot layer: no package may import it."""
    offenders = []
    for package in ("converters", "gslog", "slam"):
        for path in sorted((ROOT / package).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
                if any(n == "cli" or n.startswith("cli.") for n in names):
                    offenders.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    assert not offenders


def test_test_modules_share_code_through_helpers_only():
    """Fixtures live in conftest.py (pytest hands them over), shared code in helpers.py: no test module
    imports conftest or another test module."""
    offenders = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            for name in names:
                last = name.split(".")[-1]
                if last == "conftest" or last.startswith("test_"):
                    offenders.append(f"{path.name}:{node.lineno} imports {name}")
    assert not offenders
