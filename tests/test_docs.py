"""The documentation's links to files of the repository point at files that exist (in a fresh
clone, i.e. files that are committed, not ignored)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
# Markdown links and images: [text](target) / ![alt](target); web links and anchors are skipped.
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _local_targets(doc: Path) -> list[str]:
    targets = [m.group(1).split("#")[0] for m in LINK.finditer(doc.read_text())]
    return [t for t in targets if t and not re.match(r"[a-z]+:", t)]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_linked_files_exist(doc: Path) -> None:
    missing = [t for t in _local_targets(doc) if not (doc.parent / t).exists()]
    assert not missing, f"{doc.relative_to(ROOT)} links to missing files: {missing}"


def test_the_link_pattern_finds_images_and_links() -> None:
    text = "see ![a gif](img/x.gif) and [the spec](environment.md#rules), [web](https://x.org)"
    found = [m.group(1) for m in LINK.finditer(text)]
    assert found == ["img/x.gif", "environment.md#rules", "https://x.org"]
