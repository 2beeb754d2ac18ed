"""The documentation pages hold together: every relative link resolves (file and heading), and the method table of
docs/real-traffic.md lists every method of conf/crossval.yaml with its row label."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mtpp.crossval import LABELS

ROOT = Path(__file__).resolve().parents[2]
PAGES = ["README.md", *(str(p.relative_to(ROOT)) for p in sorted((ROOT / "docs").glob("*.md")))]
PAGES += ["sweeps/README.md", "benchmarks/README.md"]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def prose(text: str) -> str:
    """The text outside fenced code blocks and inline code."""
    text = re.sub(r"^(```|~~~).*?^\1\s*$", "", text, flags=re.M | re.S)
    return re.sub(r"`[^`\n]*`", "", text)


def anchors(text: str) -> set[str]:
    """GitHub's ids of a page's headings: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for heading in re.findall(r"^#{1,6} (.+)$", prose_keep_code(text), flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower().replace("`", ""))
        out.add(slug.replace(" ", "-"))
    return out


def prose_keep_code(text: str) -> str:
    return re.sub(r"^(```|~~~).*?^\1\s*$", "", text, flags=re.M | re.S)


def links(page: str) -> list[str]:
    return [t for t in LINK.findall(prose((ROOT / page).read_text())) if not re.match(r"[a-z]+:", t)]


def test_the_pages_have_links():
    assert len(links("README.md")) >= 15 and any("docs/results.md" in t for t in links("README.md"))


@pytest.mark.parametrize("page", PAGES)
def test_every_relative_link_resolves(page: str):
    bad = []
    for target in links(page):
        path, _, anchor = target.partition("#")
        file = (ROOT / page).parent / path if path else ROOT / page
        if not file.exists():
            bad.append(f"{target}: no such file")
        elif anchor and file.suffix == ".md" and anchor not in anchors(file.read_text()):
            bad.append(f"{target}: no heading #{anchor} in {file.relative_to(ROOT)}")
    assert not bad, f"{page}: " + "; ".join(bad)


def test_anchors_follow_github():
    assert anchors("## Train, evaluate, compare\n## Comparison with Trajectron++ and the `x` baselines\n") == {
        "train-evaluate-compare",
        "comparison-with-trajectron-and-the-x-baselines",
    }
    assert links_of("see [a](b.md#c) and `[no](x.md)`\n```\n[no](y.md)\n```\n") == ["b.md#c"]


def links_of(text: str) -> list[str]:
    return LINK.findall(prose(text))


def test_the_method_table_lists_every_crossval_method():
    text = (ROOT / "docs" / "real-traffic.md").read_text()
    rows = dict(re.findall(r"^\| `([\w-]+)` \| [\w–-]+ \| (.+) \|$", text, flags=re.M))
    assert rows == LABELS
