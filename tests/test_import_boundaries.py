"""Import boundaries of docs/ARCHITECTURE.md §2: schemas is a leaf; fsd imports neither service nor schemas."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {"schemas": {"fsd", "service"}, "fsd": {"service", "schemas"}}


def imported_top_levels(path: Path) -> set[str]:
    """Top-level package names imported by one source file (absolute imports only)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_respects_import_boundaries(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources found for {package}"
    violations = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in files
        for name in sorted(imported_top_levels(path) & FORBIDDEN[package])
    ]
    assert not violations, "forbidden imports:\n" + "\n".join(violations)


def test_checker_detects_a_forbidden_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom service.worker import Worker\nimport schemas.v1 as s\n")
    assert imported_top_levels(bad) & FORBIDDEN["fsd"] == {"service", "schemas"}
