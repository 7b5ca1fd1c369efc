"""docs/method.md is the in-repo reference the code cites (``docs/method.md#<anchor>``): every cited
anchor, in the code and in the page itself, must be one of its headings."""
from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
METHOD = REPO / "docs" / "method.md"
SEARCHED = ("softennet", "tests", "scripts", "benchmarks", "docs", "sweeps", "README.md")
SUFFIXES = {".py", ".md", ".yaml", ".yml", ".toml", ".txt"}


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors() -> list[str]:
    text = METHOD.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # a "#" line inside a code block is no heading
    return [slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, flags=re.M)]


def cited() -> dict[str, set[str]]:
    """anchor -> files citing it as ``method.md#anchor`` (or ``](#anchor)`` inside method.md)."""
    found: dict[str, set[str]] = {}
    files = [p for top in SEARCHED for p in ([REPO / top] if (REPO / top).is_file() else (REPO / top).rglob("*"))
             if p.is_file() and p.suffix in SUFFIXES and p != Path(__file__).resolve()]
    for path in files:
        text = path.read_text(errors="replace")
        names = re.findall(r"method\.md#([\w-]+)", text)
        if path == METHOD:
            names += re.findall(r"\]\(#([\w-]+)\)", text)
        for name in names:
            found.setdefault(name, set()).add(str(path.relative_to(REPO)))
    return found


def test_slug_follows_github():
    assert slug("PAC-alpha schedule") == "pac-alpha-schedule"
    assert slug("The paper's tables (I-III)") == "the-papers-tables-i-iii"
    assert slug("UCL 2019") == "ucl-2019"


def test_headings_have_distinct_anchors():
    names = anchors()
    assert len(names) > 30
    assert len(names) == len(set(names)), sorted(n for n in names if names.count(n) > 1)


def test_every_cited_anchor_is_a_heading():
    names = set(anchors())
    citations = cited()
    assert "photometric-loss" in citations  # the code does cite the page
    missing = {a: sorted(files) for a, files in citations.items() if a not in names}
    assert not missing, f"anchors cited but not headings of docs/method.md: {missing}"


def test_readme_is_short():
    """The README says what the project is and how to use it; everything longer lives in docs/."""
    lines = (REPO / "README.md").read_text().splitlines()
    begin = next(i for i, line in enumerate(lines) if "softennet:results:begin" in line)
    end = next(i for i, line in enumerate(lines) if "softennet:results:end" in line)
    by_hand = len(lines) - (end - begin + 1)
    assert by_hand <= 130, f"README.md has {by_hand} lines outside its generated block (at most 130)"
    assert len(lines) <= 220, f"README.md has {len(lines)} lines in all (at most about 200)"
