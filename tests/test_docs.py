"""The README and docs/ link only to files that exist, and docs/ stays small."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MAX_DOCS_BYTES = 5 * 1024 * 1024

# [text](target) and ![alt](target); the target ends at whitespace or ')'
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.M | re.S)
CODE_SPAN = re.compile(r"`[^`\n]*`")


def markdown_files() -> list[Path]:
    return [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


def relative_links(text: str) -> list[str]:
    """Link targets that name a file in the repository (no URLs, no same-page anchors);
    links inside fenced code blocks and code spans are not links."""
    text = CODE_SPAN.sub("", FENCE.sub("", text))
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def broken_links(md: Path, root: Path = ROOT) -> list[str]:
    broken = []
    for target in relative_links(md.read_text(encoding="utf-8")):
        path = (md.parent / target).resolve()
        if not path.is_relative_to(root.resolve()) or not path.exists():
            broken.append(target)
    return broken


@pytest.mark.parametrize("md", markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_exists(md):
    assert broken_links(md) == [], f"{md.relative_to(ROOT)} links to missing files"


def docs_files() -> list[Path]:
    """The files docs/ ships: git's tracked and not-ignored files when this is a checkout
    (so the report's uncommitted per-query records do not count), else every file."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard", "docs"], cwd=ROOT, capture_output=True,
                             check=True).stdout.decode()
    except (OSError, subprocess.CalledProcessError):
        return [p for p in DOCS.rglob("*") if p.is_file()]
    return [p for p in (ROOT / name for name in out.split("\0") if name) if p.is_file()]


def test_docs_stay_under_5_mb():
    files = docs_files()
    assert files, "no files found under docs/"
    total = sum(p.stat().st_size for p in files)
    largest = sorted(files, key=lambda p: p.stat().st_size, reverse=True)[:5]
    assert total <= MAX_DOCS_BYTES, (
        f"docs/ holds {total / 2**20:.1f} MiB (limit 5 MiB); largest: "
        + ", ".join(f"{p.relative_to(DOCS)} {p.stat().st_size // 1024} KiB" for p in largest))


def test_the_checker_finds_broken_links(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "there.png").write_bytes(b"")
    md = tmp_path / "README.md"
    md.write_text(
        "[ok](docs/there.png) ![fig](docs/there.png#frag) [web](https://example.org/x)\n"
        "[anchor](#results) [gone](docs/missing.json) [outside](../elsewhere.md)\n"
        "`[code](docs/in_code_span.md)`\n```\n[fenced](docs/in_fence.md)\n```\n")
    assert broken_links(md, root=tmp_path) == ["docs/missing.json", "../elsewhere.md"]
