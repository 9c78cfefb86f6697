"""Code cites only what is in the repository, and carries no dated measurement narrative.

Docstrings and comments point to the documentation pages (docs/concepts/..., docs/results/...) and to the
keys of `hwysim bench`; a date in code would be a measurement that goes stale while the code changes.
"""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FOLDERS = ("hwysim", "planner", "expert", "viz", "examples", "tests")
THIS_FILE = Path(__file__).resolve()  # it names the patterns it looks for
FORBIDDEN = {"a citation of a file outside the repository": re.compile(r"SPEC section"),
             "a date": re.compile(r"20\d\d-\d\d-\d\d")}


def test_no_spec_citation_and_no_date_in_code_or_tests():
    found = []
    for folder in FOLDERS:
        for path in sorted((REPO / folder).rglob("*.py")):
            if path.resolve() == THIS_FILE:
                continue
            for number, line in enumerate(path.read_text().splitlines(), 1):
                for what, pattern in FORBIDDEN.items():
                    if pattern.search(line):
                        found.append(f"{path.relative_to(REPO)}:{number}: {what}: {line.strip()[:80]}")
    assert not found, "\n".join(found)


def test_the_patterns_catch_what_they_name():
    assert FORBIDDEN["a date"].search("measured 2026-12-15 on")
    assert FORBIDDEN["a citation of a file outside the repository"].search("(SPEC section 4)")
