"""Design references lead somewhere: every ``docs/<file>.md §<n>`` in the tree names an
existing document and an existing numbered section, and nothing refers to a design document
outside the repository.

"The tree" is every file git tracks that is text (code, tests, jobs, README, deploy, docs);
inside ``docs/`` a reference may leave out the ``docs/`` prefix. Recorded artefacts under
``jobs/baselines/`` are exempt: a baseline's ``job.toml`` is the exact spec of a past run,
byte for byte the text whose hash its Parquet files carry, and changes only when the
baseline is refreshed on purpose.
"""

from __future__ import annotations

import re
import subprocess
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"
RECORDED = ("jobs/baselines/",)

#: "docs/lmi.md §3", "docs/lmi.md" (no section), "§§" is not used
REFERENCE = re.compile(r"docs/([A-Za-z0-9_-]+\.md)(?:\s*§\s*(\d+))?")
#: inside docs/: "lmi.md §3" (a section must be given for the short form to count)
SHORT_REFERENCE = re.compile(r"(?<![/\w])([A-Za-z0-9_-]+\.md)\s*§\s*(\d+)")
#: numbered section headings: "## 3. Numerical protocol"
HEADING = re.compile(r"^#{1,6}\s+(\d+)\.\s", re.MULTILINE)
#: the project brief's documents, which are not part of the repository (names built here so
#: this file does not match itself)
OUTSIDE = [name + ".md" for name in ("SPEC", "ARCHITECTURE", "STYLE")]
OUTSIDE_SECTION = re.compile(r"\b" + "SPEC" + r"\s*§")


@cache
def tracked_text_files() -> list[tuple[str, str]]:
    names = subprocess.run(
        ["git", "ls-files", "-z"], cwd=REPO, check=True, capture_output=True
    ).stdout.decode().split("\0")
    out = []
    for name in filter(None, names):
        path = REPO / name
        if name.startswith(RECORDED) or not path.is_file():
            continue
        try:
            out.append((name, path.read_text(encoding="utf-8")))
        except UnicodeDecodeError:
            continue  # binary (Parquet)
    return out


@cache
def sections(doc: str) -> frozenset[int]:
    return frozenset(int(n) for n in HEADING.findall((DOCS / doc).read_text(encoding="utf-8")))


def references() -> list[tuple[str, int, str, int | None]]:
    """(file, line, document, section or None) for every reference in the tree."""
    found = []
    for name, text in tracked_text_files():
        for lineno, line in enumerate(text.splitlines(), 1):
            for m in REFERENCE.finditer(line):
                found.append((name, lineno, m.group(1), int(m.group(2)) if m.group(2) else None))
            if name.startswith("docs/"):
                for m in SHORT_REFERENCE.finditer(line):
                    if line[max(m.start() - 5, 0):m.start()].endswith("docs/"):
                        continue  # counted above
                    found.append((name, lineno, m.group(1), int(m.group(2))))
    return found


def test_the_tree_is_scanned() -> None:
    names = {name for name, _ in tracked_text_files()}
    assert {"README.md", "shared/mc/spec.py", "jobs/quickstart.toml", "docs/README.md"} <= names
    # the references the code is known to make are among those found
    refs = {(doc, sec) for _, _, doc, sec in references()}
    assert {("model.md", 4), ("lmi.md", 3), ("simulation.md", 2)} <= refs


def test_every_design_reference_names_an_existing_document_and_section() -> None:
    broken = []
    for name, lineno, doc, section in references():
        if not (DOCS / doc).is_file():
            broken.append(f"{name}:{lineno}: docs/{doc} does not exist")
        elif section is not None and section not in sections(doc):
            have = ", ".join(f"§{n}" for n in sorted(sections(doc))) or "no numbered sections"
            broken.append(f"{name}:{lineno}: docs/{doc} has no §{section} ({have})")
    assert not broken, "\n".join(broken)


def test_nothing_refers_to_documents_outside_the_repository() -> None:
    bad = []
    for name, text in tracked_text_files():
        for lineno, line in enumerate(text.splitlines(), 1):
            if any(doc in line for doc in OUTSIDE) or OUTSIDE_SECTION.search(line):
                bad.append(f"{name}:{lineno}: {line.strip()}")
    assert not bad, "\n".join(bad)


def test_the_index_lists_every_document() -> None:
    index = (DOCS / "README.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"\]\(([A-Za-z0-9_-]+\.md)\)", index))
    present = {p.name for p in DOCS.glob("*.md")} - {"README.md"}
    assert listed == present


@pytest.mark.parametrize("doc", ["model.md", "lmi.md", "jobs.md", "reproduction.md"])
def test_numbered_sections_are_consecutive(doc: str) -> None:
    found = sorted(sections(doc))
    assert found == list(range(1, len(found) + 1)) and found, found
