"""The project speaks of the product, not of how it was made: no tracked file (its contents or
its name) names a work period ("session 12", "sessions 6-7") or an issue by number ("issue
13", "issue #12"). Measurements and their history belong in ``benchmarks/results/`` records,
whose fields say which machine and commit a figure comes from."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

from tests.conftest import REPO

WORDS = re.compile(r"(?<![a-z])(sessions?[\s_-]*\d+|issues?\s*#?\s*\d+)", re.IGNORECASE)
THIS = "tests/test_product_language.py"


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z"], capture_output=True,
                         check=True).stdout.decode()  # fmt: skip
    return [f for f in out.split("\0") if f and f != THIS]


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(),
                    reason="needs a git checkout")  # fmt: skip
def test_no_tracked_file_names_a_work_period_or_an_issue_number():
    hits = []
    for name in tracked_files():
        if WORDS.search(name):
            hits.append(f"{name}: in its name")
        path = REPO / name
        if not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # images, checkpoints
        for number, line in enumerate(text.splitlines(), 1):
            match = WORDS.search(line)
            if match:
                hits.append(f"{name}:{number}: {match.group(0)!r}")
    assert not hits, f"{len(hits)} mentions:\n" + "\n".join(hits[:60])


@pytest.mark.parametrize("text", ["session 12", "Sessions 6-7", "sessions 1–3", "Session 13",
                                  "reference_model_session13.jsonl", "session11_check",
                                  "issue 13", "Issue #12", "issue#4", "issues 11 and 14"])  # fmt: skip
def test_the_pattern_catches_the_forms_in_use(text):
    assert WORDS.search(text)


@pytest.mark.parametrize("text", ["issues = _check(genome)", "a session of training",
                                  "possession 3", "the issue's start", "tissue 5"])  # fmt: skip
def test_the_pattern_leaves_ordinary_words(text):
    assert not WORDS.search(text)
