"""``manifest.json``: what a certificate's files must be, written last, checked first.

The manifest lists every file of the certificate with its SHA-256, its size in bytes and
(for the Parquet tables) its row count, and names the job id, the spec's SHA-256, the
schema version and the bpicert version that wrote it. It carries its own SHA-256 (over the
canonical JSON of everything else), so damage to the manifest itself is seen too::

    {
      "format": "bpicert-certificate-manifest",
      "schema_version": 2,
      "job_id": "nightly-ba16e4da-54d598",
      "spec_sha256": "ba16…",
      "bpicert_version": "0.1.0",
      "files": {
        "samples.parquet": {"sha256": "…", "bytes": 372138, "rows": 4192},
        "regions.parquet": {"sha256": "…", "bytes": 20935, "rows": 32},
        "lmi.parquet":     {"sha256": "…", "bytes": 21924, "rows": 12},
        "job.toml":        {"sha256": "…", "bytes": 1232}
      },
      "manifest_sha256": "…"
    }

A checksum proves the bytes are the ones written; it cannot prove they were right when
written. :mod:`bpicert.shared.mc.consistency` checks the values.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bpicert.shared.errors import IntegrityError

__all__ = ["MANIFEST", "FORMAT", "FileEntry", "Manifest", "sha256_file"]

MANIFEST = "manifest.json"
FORMAT = "bpicert-certificate-manifest"
#: a manifest lists four files; anything this large is not one
MAX_MANIFEST_BYTES = 64 * 1024
_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_CHUNK = 1 << 20


def sha256_file(path: Path) -> tuple[str, int]:
    """(hex SHA-256, size in bytes) of a file, read in 1 MiB chunks."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
            size += len(chunk)
    return h.hexdigest(), size


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True).encode()


@dataclass(frozen=True, slots=True)
class FileEntry:
    """One file of a certificate: SHA-256 (hex), size in bytes, rows (None: not a table)."""

    sha256: str
    size: int
    rows: int | None = None

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sha256": self.sha256, "bytes": self.size}
        if self.rows is not None:
            out["rows"] = self.rows
        return out


@dataclass(frozen=True)
class Manifest:
    """A certificate's manifest (see the module docstring for the file format)."""

    schema_version: int
    job_id: str
    spec_sha256: str
    bpicert_version: str
    files: Mapping[str, FileEntry]

    def _body(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "schema_version": self.schema_version,
            "job_id": self.job_id,
            "spec_sha256": self.spec_sha256,
            "bpicert_version": self.bpicert_version,
            "files": {name: e.to_json() for name, e in sorted(self.files.items())},
        }

    def to_bytes(self) -> bytes:
        """The manifest as indented JSON, with its own SHA-256 last."""
        body = self._body()
        body["manifest_sha256"] = hashlib.sha256(_canonical(body)).hexdigest()
        return (json.dumps(body, indent=2) + "\n").encode()

    @classmethod
    def from_bytes(cls, data: bytes, where: Path) -> Manifest:
        """Parse and check a manifest; :class:`IntegrityError` naming ``where`` when it is
        not one, is damaged, or does not match its own SHA-256."""

        def bad(why: str) -> IntegrityError:
            return IntegrityError(f"{where}: {why}; the certificate cannot be trusted")

        if len(data) > MAX_MANIFEST_BYTES:
            raise bad(f"{len(data)} bytes, more than a manifest ever is")
        try:
            doc = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise bad(f"not valid JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise bad(f"not a bpicert manifest (format is not {FORMAT!r})")
        claimed = doc.pop("manifest_sha256", None)
        if claimed != hashlib.sha256(_canonical(doc)).hexdigest():
            raise bad("its contents do not match its own manifest_sha256 (edited or damaged)")
        try:
            files = {
                str(name): FileEntry(
                    sha256=_hex(e["sha256"]),
                    size=_count(e["bytes"]),
                    rows=None if "rows" not in e else _count(e["rows"]),
                )
                for name, e in doc["files"].items()
            }
            return cls(
                schema_version=_count(doc["schema_version"]),
                job_id=_text(doc["job_id"]),
                spec_sha256=_hex(doc["spec_sha256"]),
                bpicert_version=_text(doc["bpicert_version"]),
                files=files,
            )
        except (KeyError, TypeError, AttributeError, ValueError) as exc:
            raise bad(f"a field is missing or has the wrong type ({exc!r})") from None


def _hex(x: Any) -> str:
    if not (isinstance(x, str) and _HEX64.match(x)):
        raise ValueError(f"{x!r} is not a hex SHA-256")
    return x


def _count(x: Any) -> int:
    if not (isinstance(x, int) and not isinstance(x, bool) and x >= 0):
        raise ValueError(f"{x!r} is not a count")
    return x


def _text(x: Any) -> str:
    if not (isinstance(x, str) and 0 < len(x) <= 256):
        raise ValueError(f"{x!r} is not a name")
    return x
