"""The docs hold together: every relative link of the README, docs/ and the model cards resolves (file and heading
anchor), the README stays a short read, and no document names a numbered round of development or an issue number
(history is in the commit log and CHANGELOG.md)."""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "bundles" / "README.md", ROOT / "deploy" / "README.md",
        ROOT / "tools" / "README.md", *sorted((ROOT / "docs").glob("*.md")),
        *sorted(ROOT.glob("models/*/MODEL_CARD.md"))]
HISTORY = re.compile(r"\b([Ss]ession [0-9]+|[Ii]ssue #?[0-9]+|[Rr]ound [0-9]+)\b")


def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    return {re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            for m in re.finditer(r"^#+ (.*)$", path.read_text(), re.M)}


def test_every_relative_link_resolves():
    broken = []
    for doc in DOCS:
        for link in re.findall(r"\]\(([^)\s]+)\)", doc.read_text()):
            if re.match(r"[a-z]+://", link):
                continue
            path, _, anchor = link.partition("#")
            target = (doc.parent / path).resolve() if path else doc
            if not target.exists():
                broken.append(f"{doc.relative_to(ROOT)}: {link}")
            elif anchor and target.suffix == ".md" and anchor not in _anchors(target):
                broken.append(f"{doc.relative_to(ROOT)}: {link} (no such heading)")
    assert broken == []


def test_the_readme_is_a_short_read_and_keeps_the_quick_start():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    assert ('python3 -m venv .venv && . .venv/bin/activate && pip install --upgrade pip && pip install torch==2.13.0 '
            '&& pip install -e ".[all]"') in text
    assert "    proxytta replay\n" in text and "    python -m pytest\n" in text


def test_no_document_names_a_round_of_development_or_an_issue():
    hits = [f"{d.relative_to(ROOT)}: {m.group(0)}" for d in DOCS for m in HISTORY.finditer(d.read_text())]
    assert hits == []


def test_figures_in_docs_are_small_pngs():
    images = sorted((ROOT / "docs" / "img").glob("*"))
    assert images and all(p.suffix == ".png" and p.stat().st_size < 200_000 for p in images)
