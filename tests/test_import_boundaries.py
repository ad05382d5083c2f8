"""Import boundaries of docs/ARCHITECTURE.md §2: schemas is a leaf; fsd imports neither service nor schemas.

Inside fsd: fsd/model imports no top-level fsd module but config and structures (no arrow runs back up from
the model to training, evaluation or the CLI); its losses and targets are the model's and training's alone;
and only the CLI (and fsd.errors' parser) imports argparse.
"""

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


def imported_modules(path: Path) -> set[str]:
    """Full dotted names of the modules one source file imports (absolute imports, at any depth)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


#: Top-level fsd modules (fsd/<name>.py) that fsd/model may import.
MODEL_MAY_IMPORT = {"fsd.config", "fsd.structures"}
#: Files (besides fsd/model itself) that may import the model's losses and targets: the training loop.
LOSS_USERS = {"fsd/train.py"}
#: The model's training-only modules.
MODEL_TRAINING = {"fsd.model.losses", "fsd.model.targets"}
#: The files of fsd that may import argparse: the CLI, and fsd.errors' Parser (the CLI's parser class).
ARGPARSE_USERS = {"fsd/cli.py", "fsd/errors.py"}


def _top_level_fsd_modules() -> set[str]:
    return {f"fsd.{p.stem}" for p in (ROOT / "fsd").glob("*.py") if p.stem != "__init__"}


def test_model_imports_no_top_level_fsd_module_but_config_and_structures() -> None:
    top = _top_level_fsd_modules()
    assert MODEL_MAY_IMPORT <= top
    violations = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in sorted((ROOT / "fsd" / "model").rglob("*.py"))
        for name in sorted(imported_modules(path))
        if any(name == m or name.startswith(m + ".") for m in top - MODEL_MAY_IMPORT)
        or name == "fsd"  # `from fsd import train` would hide the module behind the package
    ]
    assert not violations, "fsd/model imports upward:\n" + "\n".join(violations)


def test_losses_and_targets_are_imported_only_by_the_model_and_training() -> None:
    for module in MODEL_TRAINING:
        assert (ROOT / (module.replace(".", "/") + ".py")).is_file(), module
    violations = [
        f"{rel} imports {name}"
        for package in ("fsd", "service", "schemas")
        for path in sorted((ROOT / package).rglob("*.py"))
        if not (rel := path.relative_to(ROOT).as_posix()).startswith("fsd/model/") and rel not in LOSS_USERS
        for name in sorted(imported_modules(path))
        if any(name == m or name.startswith(m + ".") for m in MODEL_TRAINING)
    ]
    assert not violations, "training-only model modules imported elsewhere:\n" + "\n".join(violations)


def test_only_the_cli_carries_argparse_programs() -> None:
    violations = [
        rel
        for path in sorted((ROOT / "fsd").rglob("*.py"))
        if "argparse" in imported_top_levels(path)
        and (rel := path.relative_to(ROOT).as_posix()) not in ARGPARSE_USERS
    ]
    assert not violations, "argparse outside the CLI: " + ", ".join(violations)


def test_checker_sees_an_upward_model_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from fsd.train import train\n    import fsd.model.losses\n")
    assert {"fsd.train", "fsd.train.train", "fsd.model.losses"} <= imported_modules(bad)


def test_checker_detects_a_forbidden_import(tmp_path: Path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import os\nfrom service.worker import Worker\nimport schemas.v1 as s\n")
    assert imported_top_levels(bad) & FORBIDDEN["fsd"] == {"service", "schemas"}
