"""Files a command writes: checked before any work starts, written whole or not at all.

Every output of bpicert (a trajectory's Parquet file, a PNG, ``summary.md``) goes to a
temporary name beside its target and is renamed into place only when it is complete, so a
failure never leaves a half-written file under the real name. Several outputs of one
command are committed together (:func:`atomic_files`): if any of them fails, none appears.

The ``check_*`` functions refuse a path before a command spends time on it, with a
:class:`~bpicert.shared.errors.SpecError` naming the flag, the path and what is allowed:
a missing parent directory, a directory where a file is wanted (or the reverse), a
directory nothing may be created in. Writability is tested by creating (and removing) a
file, since permission bits do not tell the truth for root or on read-only mounts.
"""

from __future__ import annotations

import os
import secrets
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

from bpicert.shared.errors import SpecError

__all__ = [
    "fsync_path",
    "atomic_files",
    "check_output_file",
    "check_output_dir",
    "check_input_file",
    "check_input_dir",
]


def fsync_path(path: str | Path) -> None:
    """fsync a file or a directory (so that a rename into it is durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temporary(target: Path) -> Path:
    # the suffix stays last: matplotlib picks the format from it
    return target.with_name(f".{target.stem}.tmp-{secrets.token_hex(4)}{target.suffix}")


@contextmanager
def atomic_files(targets: Sequence[str | Path]) -> Iterator[list[Path]]:
    """Temporary paths beside ``targets``, renamed into place together when the block ends
    without an exception; on an exception every temporary file is removed and no target
    is touched.

    A temporary file the block did not create is skipped (that output was not produced).
    """
    finals = [Path(t) for t in targets]
    temps = [_temporary(f) for f in finals]
    try:
        yield temps
        for tmp in temps:
            if tmp.exists():
                fsync_path(tmp)
        for tmp, final in zip(temps, finals, strict=True):
            if tmp.exists():
                os.replace(tmp, final)
        for parent in {f.parent for f in finals}:
            fsync_path(parent)
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)


def _probe(field: str, directory: Path, shown: Path) -> None:
    """Create and remove a file in ``directory``; SpecError when that is not possible."""
    try:
        fd, name = tempfile.mkstemp(prefix=".bpicert-probe-", dir=directory)
    except OSError as exc:
        raise SpecError(
            field, str(shown), f"a path in a directory bpicert may write ({exc.strerror})"
        ) from None
    os.close(fd)
    os.unlink(name)


def check_output_file(field: str, path: str | Path) -> Path:
    """``path`` can be written as a file: its directory exists and is writable, and it is
    not itself a directory. Returns it as a Path."""
    p = Path(path)
    if p.is_dir():
        raise SpecError(field, str(p), "a file name, not a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise SpecError(field, str(p), f"a path in an existing directory ({parent} does not exist)")
    if not parent.is_dir():
        raise SpecError(field, str(p), f"a path in a directory ({parent} is not a directory)")
    _probe(field, parent, p)
    return p


def check_output_dir(field: str, path: str | Path, *, shown: str | Path | None = None) -> Path:
    """``path`` is a directory files can be written to, or can be created as one (with its
    missing parents; nothing is created here). Returns it as a Path.

    ``shown`` is the value the user gave, when ``path`` was derived from it (e.g. its parent).
    """
    p = Path(path)
    given = Path(shown) if shown is not None else p
    if p.exists() and not p.is_dir():
        why = "" if given == p else f" ({p} is a file)"
        raise SpecError(field, str(given), f"a directory, not a file{why}")
    existing = p
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise SpecError(field, str(given), f"a path under a directory ({existing} is a file)")
    _probe(field, existing, given)
    return p


def check_input_file(field: str, path: str | Path) -> Path:
    """``path`` is an existing, readable regular file. Returns it as a Path."""
    p = Path(path)
    if not p.exists():
        raise SpecError(field, str(p), "an existing file")
    if not p.is_file():
        raise SpecError(field, str(p), "a file, not a directory")
    if not os.access(p, os.R_OK):
        raise SpecError(field, str(p), "a file bpicert may read")
    return p


def check_input_dir(field: str, path: str | Path) -> Path:
    """``path`` is an existing directory. Returns it as a Path."""
    p = Path(path)
    if not p.exists():
        raise SpecError(field, str(p), "an existing directory")
    if not p.is_dir():
        raise SpecError(field, str(p), "a directory, not a file")
    return p
