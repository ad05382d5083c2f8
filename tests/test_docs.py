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
