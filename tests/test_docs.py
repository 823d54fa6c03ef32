"""The documentation as a newcomer follows it: every relative link in README.md and docs/
points at a file that exists, and every page of docs/ can be reached from README.md."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def links(page: Path) -> list[Path]:
    """The relative link targets of a markdown page (anchors dropped; URLs left out)."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)  # code blocks are not links
    found = []
    for target in LINK.findall(text):
        target = target.split("#", 1)[0]
        if not target or re.match(r"^[a-z]+:", target):
            continue
        found.append((page.parent / target).resolve())
    return found


def pages() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_every_relative_link_points_at_a_file_that_exists():
    broken = [f"{p.relative_to(ROOT)} -> {t}" for p in pages() for t in links(p) if not t.exists()]
    assert broken == []


def test_every_docs_page_is_reachable_from_the_readme():
    seen, todo = set(), [ROOT / "README.md"]
    while todo:
        page = todo.pop()
        if page in seen:
            continue
        seen.add(page)
        for t in links(page):
            if t.is_dir() and (t / "README.md").is_file():
                t = t / "README.md"
            if t.suffix == ".md" and t.is_file():
                todo.append(t)
    unreached = sorted(
        str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md") if p not in seen
    )
    assert unreached == []


def test_the_link_reader_finds_links_and_skips_urls_and_code(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("[a](x.md#top) [b](https://e.org) [c](sub/)\n```\n[d](y.md)\n```\n")
    assert links(page) == [tmp_path / "x.md", tmp_path / "sub"]
