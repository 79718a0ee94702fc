"""The README is a front door: short, its two set-up lines the ones CI runs, its tables the
generated ones, its links alive, and no doc narrates how the work was done."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from benchmark.reporting import readme_markers

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "agents" / "trained" / "README.md"]


def _block(text: str, block: str) -> str:
    start, end = readme_markers(block)
    return text.split(start, 1)[1].split(end, 1)[0].strip()


def test_the_readme_is_short_and_its_test_line_is_what_ci_runs():
    assert len(README.splitlines()) <= 300
    lines = re.findall(r"```bash\n(pip install .*?)\n```", README)
    assert len(lines) == 2 and lines[0].endswith("slidercrank compare")
    ci = (ROOT / ".ci" / "run").read_text()
    assert lines[1] in ci.splitlines()


@pytest.mark.parametrize("block,source", [("headline", "docs/results/headline.md"),
                                          ("speed range", "docs/results/frequency_response_constant_speed/speed_range.md"),
                                          ("free-crank speed range",
                                           "docs/results/frequency_response_slidercrank/speed_range.md")])
def test_the_readme_tables_are_the_generated_ones(block, source):
    generated = (ROOT / source).read_text()
    table = _block(README, block)
    assert table and table in generated


def test_every_relative_link_of_the_docs_resolves():
    for doc in DOCS:
        for target in re.findall(r"\]\(([^)#\s]+)\)", doc.read_text()):
            if "://" not in target:
                assert (doc.parent / target).exists(), f"{doc.relative_to(ROOT)}: {target}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_doc_narrates_the_work(doc):
    text = doc.read_text().lower()
    for phrase in ("this session", "this wave", "work period", "issue #", "last session", "run diary"):
        assert phrase not in text, f"{doc.relative_to(ROOT)} says {phrase!r}"
    assert not re.search(r"\b(sessions? \d+|wave \d+)\b", text)
