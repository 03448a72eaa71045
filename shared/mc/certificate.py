"""Certificate files on disk: the :class:`Certificate`, an atomic writer, a checked reader.

A certificate is a directory (docs/certificate.md describes every file and column)::

    samples.parquet   one row per trajectory
    regions.parquet   one row per cell × fidelity × controller
    lmi.parquet       one row per LMI problem
    job.toml          the exact spec text
    manifest.json     each file's SHA-256, size and rows; job id, spec hash, versions

Each Parquet file also carries key-value metadata ``bpicert.schema_version``,
``bpicert.job_id``, ``bpicert.spec_sha256``, ``bpicert.version``, ``bpicert.seed`` and
``bpicert.spec`` (the TOML text), so any one file identifies its job.

Writing is atomic: everything goes into a temporary directory beside the target, the
manifest last (its hashes are of the bytes on disk), each file and the directory are
fsynced, then the directory is renamed into place. An existing *certificate* at the target
is replaced by an atomic exchange (``renameat2(RENAME_EXCHANGE)`` on Linux; elsewhere a
rename-aside with a moment where the path is absent) and then deleted; anything else at
the target is refused, so a writer never deletes a directory it did not write.

Reading checks before it trusts anything, and refuses with one line naming the file
(:class:`~bpicert.shared.errors.IntegrityError`, exit 2 in the CLI):

1. ``manifest.json``: present (a schema-1 certificate has none: see
   :mod:`bpicert.shared.mc.schema`), valid, matching its own SHA-256, not newer than this
   bpicert, listing exactly the files above;
2. each file: present; from the manifest's run (its ``bpicert.job_id`` and
   ``bpicert.spec_sha256``); its size; its SHA-256; its row count; its schema version;
3. ``job.toml``: a valid spec whose SHA-256 is the manifest's ``spec_sha256``;
4. the values (:func:`bpicert.shared.mc.consistency.check_certificate`): what a checksum
   cannot prove.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import pyarrow as pa

from bpicert.shared.errors import IntegrityError, SchemaError, SpecError
from bpicert.shared.files import fsync_path
from bpicert.shared.mc.manifest import MANIFEST, FileEntry, Manifest, sha256_file
from bpicert.shared.mc.schema import SCHEMA_VERSION, upgrade, upgrade_spec
from bpicert.shared.mc.spec import JobSpec, parse_spec

__all__ = [
    "SCHEMA_VERSION",
    "FILES",
    "Certificate",
    "write_certificate",
    "read_certificate",
    "read_metadata",
]

FILES = ("samples", "regions", "lmi")
_PREFIX = "bpicert."


@dataclass(frozen=True, eq=False)
class Certificate:
    """A certificate: its spec and three Arrow tables, in memory or read back from disk.

    :func:`~bpicert.shared.mc.merge.merge_units` makes one (``metadata`` empty, ``path``
    None); :func:`read_certificate` returns one with the files' ``bpicert.*`` metadata (plus
    ``manifest``: "checked", or why not) and the directory it came from. Readers that want
    pandas use the ``*_df`` views, which are converted once, on first use. ``samples`` may
    also be a :class:`~bpicert.shared.mc.merge.SampleStream` (``merge_units(...,
    stream=True)``), which :func:`write_certificate` writes batch by batch.
    """

    spec: JobSpec
    samples: pa.Table
    regions: pa.Table
    lmi: pa.Table
    metadata: Mapping[str, str] = field(default_factory=dict)
    path: Path | None = None

    @property
    def n_samples(self) -> int:
        """Trajectories in the certificate (all cells × fidelities × controllers)."""
        return self.samples.num_rows

    def __repr__(self) -> str:
        return (
            f"Certificate({self.spec.name!r}, {self.samples.num_rows} samples, "
            f"{self.regions.num_rows} regions rows, {self.lmi.num_rows} LMI rows, "
            f"path={str(self.path) if self.path else None!r})"
        )

    @cached_property
    def samples_df(self) -> Any:
        """``samples`` as a pandas DataFrame."""
        return self.samples.to_pandas()

    @cached_property
    def regions_df(self) -> Any:
        """``regions`` as a pandas DataFrame."""
        return self.regions.to_pandas()

    @cached_property
    def lmi_df(self) -> Any:
        """``lmi`` as a pandas DataFrame."""
        return self.lmi.to_pandas()


def _metadata(spec: JobSpec, job_id: str) -> dict[str, str]:
    from bpicert.shared import __version__

    return {
        "schema_version": str(SCHEMA_VERSION),
        "job_id": job_id,
        "spec_sha256": spec.sha256,
        "version": __version__,
        "seed": str(spec.seed),
        "spec": spec.text,
    }


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux renameat2); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def _is_certificate(path: Path) -> bool:
    return path.is_dir() and (path / "job.toml").is_file() and (path / "regions.parquet").is_file()


def write_certificate(cert: Certificate, directory: str | Path, *, job_id: str) -> Path:
    """Write ``cert`` atomically to ``directory``, the manifest last; return the final path.

    The values are checked first, as a reader will check them
    (:func:`~bpicert.shared.mc.consistency.check_certificate`): a certificate that could
    not be read back is never written.

    Raises
    ------
    SpecError
        On field ``out`` when the target exists and is not a certificate.
    IntegrityError
        When a value of ``cert`` cannot be right (nothing is written).
    """
    import pyarrow.parquet as pq

    from bpicert.shared import __version__
    from bpicert.shared.mc.consistency import check_certificate

    final = Path(directory).absolute()
    if final.exists() and not _is_certificate(final):
        raise SpecError("out", str(final), "a new path or an existing certificate to replace")
    check_certificate(cert)
    final.parent.mkdir(parents=True, exist_ok=True)
    meta = {(_PREFIX + k).encode(): v.encode() for k, v in _metadata(cert.spec, job_id).items()}
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        entries: dict[str, FileEntry] = {}
        for name in FILES:
            table = getattr(cert, name)
            schema = table.schema.with_metadata({**(table.schema.metadata or {}), **meta})
            path = tmp / f"{name}.parquet"
            options: dict[str, Any] = {
                "compression": "zstd",
                # dictionary-encode the label columns only: trying it on every float
                # column doubled the write time of samples.parquet and made it 11 %
                # larger (measured on 65,536 rows)
                "use_dictionary": [
                    f.name
                    for f in schema
                    if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)
                ],
            }
            if isinstance(table, pa.Table):
                pq.write_table(table.replace_schema_metadata(schema.metadata), path, **options)
            else:  # streamed samples (merge_units(stream=True)): one row group per batch
                with pq.ParquetWriter(path, schema, **options) as w:
                    for batch in table:
                        w.write_batch(batch)
            fsync_path(path)
            entries[path.name] = FileEntry(*sha256_file(path), rows=table.num_rows)
        (tmp / "job.toml").write_bytes(cert.spec.text.encode("utf-8"))
        fsync_path(tmp / "job.toml")
        entries["job.toml"] = FileEntry(*sha256_file(tmp / "job.toml"))
        manifest = Manifest(
            schema_version=SCHEMA_VERSION,
            job_id=job_id,
            spec_sha256=cert.spec.sha256,
            bpicert_version=__version__,
            files=entries,
        )
        (tmp / MANIFEST).write_bytes(manifest.to_bytes())
        fsync_path(tmp / MANIFEST)
        fsync_path(tmp)
        if final.exists():
            if not _exchange(tmp, final):
                aside = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=final.parent))
                os.rename(final, aside / "old")
                os.rename(tmp, final)
                tmp = aside
        else:
            os.rename(tmp, final)
            tmp = None  # type: ignore[assignment]
        fsync_path(final.parent)
    finally:
        if tmp is not None and tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return final


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``bpicert.*`` metadata of one Parquet file (prefix stripped)."""
    import pyarrow.parquet as pq

    return _bpicert_metadata(pq.read_schema(path).metadata)


def _bpicert_metadata(raw: Mapping[bytes, bytes] | None) -> dict[str, str]:
    return {
        k.decode()[len(_PREFIX) :]: v.decode()
        for k, v in (raw or {}).items()
        if k.decode().startswith(_PREFIX)
    }


def _version(value: Any, where: Path) -> int:
    """A schema version this bpicert reads; SchemaError otherwise."""
    if value is None:
        raise SchemaError(f"{where}: no bpicert.schema_version metadata; not a bpicert certificate")
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise SchemaError(f"{where}: schema version {value!r} is not a number") from None
    if n > SCHEMA_VERSION:
        raise SchemaError(
            f"{where}: certificate schema version {n} is newer than this bpicert reads "
            f"(schema {SCHEMA_VERSION}); upgrade bpicert to read it"
        )
    if n < 1:
        raise SchemaError(f"{where}: unknown schema version {n}")
    return n


def read_certificate(directory: str | Path) -> Certificate:
    """Read a certificate directory back, checking it first (module docstring).

    Raises
    ------
    SpecError
        On field ``certificate`` when the path is missing or not a directory.
    IntegrityError
        When the manifest is missing or damaged, a file is missing, changed, truncated or
        from another run, or a value cannot be right; the message names the file.
    SchemaError
        When the schema version is newer than this bpicert reads.
    SpecErrors
        When job.toml is intact but is not a valid spec for this bpicert.
    """
    root = Path(directory)
    if not root.exists():
        raise SpecError("certificate", str(root), "an existing certificate directory")
    if not root.is_dir():
        raise SpecError("certificate", str(root), "a certificate directory, not a file")
    if (root / MANIFEST).exists():
        cert = _read_checked(root)
    else:
        cert = _read_legacy(root)
    from bpicert.shared.mc.consistency import check_certificate

    check_certificate(cert)
    return cert


def _read_manifest(root: Path) -> Manifest:
    path = root / MANIFEST
    if not path.is_file():
        raise IntegrityError(f"{path}: not a file")
    manifest = Manifest.from_bytes(path.read_bytes(), path)
    version = _version(manifest.schema_version, path)
    if version < 2:
        raise IntegrityError(f"{path}: schema {version} certificates have no manifest")
    want = {f"{n}.parquet" for n in FILES} | {"job.toml"}
    if set(manifest.files) != want:
        extra = sorted(set(manifest.files) - want)
        missing = sorted(want - set(manifest.files))
        raise IntegrityError(
            f"{path}: lists {', '.join(extra) or 'no unknown file'} and not "
            f"{', '.join(missing) or 'nothing missing'}; expected exactly {', '.join(sorted(want))}"
        )
    return manifest


def _read_file(root: Path, name: str, manifest: Manifest) -> bytes:
    """The bytes of one listed file, after size and SHA-256 checks."""
    path = root / name
    entry = manifest.files[name]
    if not path.is_file():
        what = "a directory" if path.is_dir() else "missing"
        raise IntegrityError(
            f"{path}: {what}, but the manifest lists it; the certificate is incomplete"
        )
    size = path.stat().st_size
    if size != entry.size:
        raise IntegrityError(
            f"{path}: {size} bytes, the manifest says {entry.size}: truncated or changed "
            "after it was written"
        )
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != entry.sha256:
        raise IntegrityError(
            f"{path}: its bytes do not match their SHA-256 in the manifest: changed after "
            "it was written"
        )
    return data


def _same_run(path: Path, meta: Mapping[str, str], manifest: Manifest) -> None:
    job, spec = meta.get("job_id"), meta.get("spec_sha256")
    if job != manifest.job_id or spec != manifest.spec_sha256:
        raise IntegrityError(
            f"{path}: from another run (job {job}, spec sha256 {str(spec)[:12]}…); the "
            f"manifest is of job {manifest.job_id} (spec sha256 {manifest.spec_sha256[:12]}…)"
        )


def _read_checked(root: Path) -> Certificate:
    import pyarrow.parquet as pq

    manifest = _read_manifest(root)
    tables: dict[str, pa.Table] = {}
    meta: dict[str, str] = {}
    for name in FILES:
        path = root / f"{name}.parquet"
        if path.is_file():
            # a file swapped in from another run usually differs in size and hash too:
            # say what it is, not only that it changed
            try:
                footer = _bpicert_metadata(pq.read_schema(path).metadata)
            except (OSError, pa.ArrowException):
                footer = None
            if footer is not None:
                _same_run(path, footer, manifest)
        data = _read_file(root, path.name, manifest)
        try:
            table = pq.read_table(pa.BufferReader(data))
        except (OSError, pa.ArrowException) as exc:
            raise IntegrityError(f"{path}: not a readable Parquet file ({exc})") from None
        meta = _bpicert_metadata(table.schema.metadata)
        _same_run(path, meta, manifest)
        rows = manifest.files[path.name].rows
        if table.num_rows != rows:
            raise IntegrityError(f"{path}: {table.num_rows} rows, the manifest says {rows}")
        version = _version(meta.get("schema_version"), path)
        if version != manifest.schema_version:
            raise IntegrityError(
                f"{path}: schema version {version}, the manifest says {manifest.schema_version}"
            )
        tables[name] = upgrade(version, name, table)
    text = _read_file(root, "job.toml", manifest).decode("utf-8", errors="replace")
    spec = parse_spec(text, source=str(root / "job.toml"))
    if spec.sha256 != manifest.spec_sha256:
        raise IntegrityError(f"{root / 'job.toml'}: not the spec the tables were made from")
    spec = upgrade_spec(manifest.schema_version, spec)
    meta["manifest"] = "checked"
    return Certificate(spec=spec, metadata=meta, path=root, **tables)


def _read_legacy(root: Path) -> Certificate:
    """A certificate without a manifest: only schema 1 (written before manifests) may be one."""
    import pyarrow.parquet as pq

    need = [root / f"{n}.parquet" for n in FILES] + [root / "job.toml"]
    absent = [p.name for p in need if not p.is_file()]
    try:
        version = None if absent else read_metadata(root / "regions.parquet").get("schema_version")
    except (OSError, pa.ArrowException):
        version = None
    if version != "1":
        have = ", ".join(sorted(p.name for p in root.iterdir())[:8]) or "nothing"
        raise IntegrityError(
            f"{root / MANIFEST}: missing, so the certificate cannot be checked (every "
            f"certificate since schema 2 has one; the directory holds {have})"
        )
    metas: dict[str, dict[str, str]] = {}
    tables: dict[str, pa.Table] = {}
    for name in FILES:
        path = root / f"{name}.parquet"
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise IntegrityError(f"{path}: not a readable Parquet file ({exc})") from None
        metas[name] = _bpicert_metadata(table.schema.metadata)
        tables[name] = upgrade(_version(metas[name].get("schema_version"), path), name, table)
    first = metas["samples"]
    for name, meta in metas.items():
        for key in ("schema_version", "job_id", "spec_sha256", "seed"):
            if meta.get(key) != first.get(key):
                raise IntegrityError(
                    f"{root / (name + '.parquet')}: another {key} than samples.parquet: the "
                    "files come from different runs"
                )
    text = (root / "job.toml").read_bytes().decode("utf-8", errors="replace")
    spec = parse_spec(text, source=str(root / "job.toml"))
    if spec.sha256 != first.get("spec_sha256"):
        raise IntegrityError(f"{root / 'job.toml'}: not the spec the tables were made from")
    spec = upgrade_spec(1, spec)
    meta = dict(first)
    meta["manifest"] = "absent (schema 1): bytes not checked"
    return Certificate(spec=spec, metadata=meta, path=root, **tables)
