"""Paths in the files the kit ships (model cards, train_summary.json, bundle manifests) name data the way a
checkout reaches it: `../shared/...` for the shared folder beside the repository, repository-relative for
anything inside it, never the absolute path of the machine that wrote them."""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def portable_path(path: str | Path) -> str:
    """`path` relative to the repository (`../shared/...` for the shared folder); any other path as given."""
    p = Path(path)
    if not p.is_absolute():
        return str(path)
    for candidate in dict.fromkeys((p, p.resolve())):
        for base, prefix in ((SHARED, Path("../shared")), (REPO, Path("."))):
            for b in dict.fromkeys((base, base.resolve())):
                if candidate.is_relative_to(b):
                    return str(prefix / candidate.relative_to(b))
    return str(path)


def portable_uri(uri: str) -> str:
    """A source URI (`scheme:PATH?query`) with its path made portable (`portable_path`)."""
    scheme, sep, rest = uri.partition(":")
    if not sep:
        return uri
    path, q, query = rest.partition("?")
    return f"{scheme}:{portable_path(path) if path else path}{q}{query}"
