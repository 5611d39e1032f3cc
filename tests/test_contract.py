"""The package contract: protocol imports none of the others, device/monitor/sim are independent."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocol", "device", "monitor", "sim")


def _imports(package: str) -> set[str]:
    """Top-level names imported anywhere in a package (absolute imports)."""
    names: set[str] = set()
    for path in (ROOT / package).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(alias.name.split(".")[0] for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_import_linter_contracts_are_kept() -> None:
    run = "import sys; from importlinter.cli import lint_imports_command; sys.exit(lint_imports_command())"
    result = subprocess.run([sys.executable, "-c", run, "--config", str(ROOT / "pyproject.toml")],
                            cwd=ROOT, capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_protocol_depends_only_on_stdlib_and_pydantic() -> None:
    third_party = _imports("protocol") - set(sys.stdlib_module_names) - {"protocol", "__future__"}
    assert third_party == {"pydantic"}


@pytest.mark.parametrize("package", ["device", "monitor", "sim"])
def test_runtime_packages_never_import_each_other(package: str) -> None:
    others = set(PACKAGES) - {package, "protocol"}
    assert _imports(package) & others == set()
    assert {"tests", "bench"} & _imports(package) == set()
