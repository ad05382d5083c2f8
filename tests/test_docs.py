"""The README stays a first page, and the docs it points to exist (issue 28).

Cheap text checks: the README's length, every `docs/*.md` named in the README or a doc exists, every image a doc
shows exists, and no product doc cites the design notes or reference files outside this repository.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", *DOCS]


def test_readme_is_a_first_page() -> None:
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move details into docs/"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_named_docs_and_images_exist(page: Path) -> None:
    text = page.read_text()
    named = set(re.findall(r"\bdocs/([A-Z][A-Z0-9_]*\.md)\b", text))
    missing = sorted(n for n in named if not (ROOT / "docs" / n).exists())
    assert not missing, f"{page.name} names missing docs: {missing}"
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    missing = [i for i in images if not (page.parent / i).exists()]
    assert not missing, f"{page.name} shows missing images: {missing}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_no_citation_of_outside_design_notes(page: Path) -> None:
    text = page.read_text()
    for pattern in (r"DESIGN\.md", r"shared/reference", r"\breference/[a-z_]+\.md"):
        assert not re.search(pattern, text), (
            f"{page.name} cites {pattern}: state the fact or its repository source"
        )


BENCH = ROOT / "benchmarks"


def _bench_scripts() -> list[Path]:
    return sorted(p for p in BENCH.iterdir() if p.is_file() and p.suffix in {".py", ".sh"})


def test_every_benchmark_script_is_documented_and_run() -> None:
    """benchmarks/ holds product (issue 28): each script is named in docs/BENCHMARKS.md, docs/TRAINING.md or
    docs/ARCHITECTURE.md, and is run by reproduce.sh, a make target or a test, or by a script they run."""
    docs = "".join(
        (ROOT / "docs" / n).read_text() for n in ("BENCHMARKS.md", "TRAINING.md", "ARCHITECTURE.md")
    )
    undocumented = [p.name for p in _bench_scripts() if p.name != "reproduce.sh" and p.name not in docs]
    assert not undocumented, f"benchmarks/ scripts no doc names: {undocumented}"

    def names(text: str, p: Path) -> bool:
        return (
            f"benchmarks/{p.name}" in text
            or re.search(rf"\b(from|import) {re.escape(p.stem)}\b", text) is not None
        )

    runners = [(ROOT / "Makefile").read_text(), *(t.read_text() for t in (ROOT / "tests").rglob("*.py"))]
    run = {"reproduce.sh"}
    while True:  # scripts run by a runner, and those their code runs or imports
        texts = runners + [(BENCH / n).read_text() for n in run]
        more = {p.name for p in _bench_scripts() if p.name not in run and any(names(t, p) for t in texts)}
        if not more:
            break
        run |= more
    orphans = sorted({p.name for p in _bench_scripts()} - run)
    assert not orphans, (
        f"benchmarks/ scripts run by neither reproduce.sh, a make target nor a test: {orphans}"
    )


def test_makefile_phony_targets_exist() -> None:
    text = (ROOT / "Makefile").read_text()
    phony = re.search(r"^\.PHONY:(.*)$", text, re.M)
    assert phony
    missing = [t for t in phony.group(1).split() if not re.search(rf"^{re.escape(t)}:", text, re.M)]
    assert not missing, f".PHONY names targets the Makefile lacks: {missing}"
