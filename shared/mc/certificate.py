"""Certificate files on disk: the schema's metadata, an atomic writer and a checked reader.

A certificate is a directory::

    samples.parquet   one row per trajectory
    regions.parquet   one row per cell × fidelity × controller
    lmi.parquet       one row per LMI problem
    job.toml          the exact spec text

Each Parquet file carries key-value metadata ``bpicert.schema_version``,
``bpicert.job_id``, ``bpicert.spec_sha256``, ``bpicert.version``, ``bpicert.seed`` and
``bpicert.spec`` (the TOML text), so any one file identifies its job.

Writing is atomic: everything goes into a temporary directory beside the target, each
file and the directory are fsynced, then the directory is renamed into place. An
existing *certificate* at the target is replaced by an atomic exchange
(``renameat2(RENAME_EXCHANGE)`` on Linux; elsewhere a rename-aside with a moment where
the path is absent) and then deleted; anything else at the target is refused, so a
writer never deletes a directory it did not write.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import pyarrow as pa

from bpicert.shared.errors import SchemaError, SpecError
from bpicert.shared.mc.schema import SCHEMA_VERSION, upgrade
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
    None); :func:`read_certificate` returns one with the files' ``bpicert.*`` metadata and
    the directory it came from. Readers that want pandas use the ``*_df`` views, which are
    converted once, on first use.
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


def fsync_path(path: Path) -> None:
    """fsync a file or a directory (so a rename into it is durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
    """Write ``cert`` atomically to ``directory`` and return the final path.

    Raises
    ------
    SpecError
        On field ``out`` when the target exists and is not a certificate.
    """
    import pyarrow.parquet as pq

    final = Path(directory).absolute()
    if final.exists() and not _is_certificate(final):
        raise SpecError("out", str(final), "a new path or an existing certificate to replace")
    final.parent.mkdir(parents=True, exist_ok=True)
    meta = {(_PREFIX + k).encode(): v.encode() for k, v in _metadata(cert.spec, job_id).items()}
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=final.parent))
    try:
        for name in FILES:
            table: pa.Table = getattr(cert, name)
            table = table.replace_schema_metadata({**(table.schema.metadata or {}), **meta})
            pq.write_table(
                table,
                tmp / f"{name}.parquet",
                compression="zstd",
                # dictionary-encode the label columns only: trying it on every float
                # column doubled the write time of samples.parquet and made it 11 %
                # larger (measured on 65,536 rows)
                use_dictionary=[
                    f.name
                    for f in table.schema
                    if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)
                ],
            )
            fsync_path(tmp / f"{name}.parquet")
        (tmp / "job.toml").write_bytes(cert.spec.text.encode("utf-8"))
        fsync_path(tmp / "job.toml")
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

    raw = pq.read_schema(path).metadata or {}
    return {
        k.decode()[len(_PREFIX) :]: v.decode()
        for k, v in raw.items()
        if k.decode().startswith(_PREFIX)
    }


def _check_version(meta: dict[str, str], where: Path) -> None:
    v = meta.get("schema_version")
    if v is None:
        raise SchemaError(f"{where}: no bpicert.schema_version metadata; not a bpicert certificate")
    try:
        n = int(v)
    except ValueError:
        raise SchemaError(f"{where}: schema version {v!r} is not a number") from None
    if n > SCHEMA_VERSION:
        raise SchemaError(
            f"{where}: certificate schema version {n} is newer than this bpicert reads "
            f"(schema {SCHEMA_VERSION}); upgrade bpicert to read it"
        )
    if n < 1:
        raise SchemaError(f"{where}: unknown schema version {n}")


def read_certificate(directory: str | Path) -> Certificate:
    """Read a certificate directory back.

    Raises
    ------
    SpecError
        On field ``certificate`` when the directory or a file is missing.
    SchemaError
        When the schema version is unknown (e.g. from a newer bpicert) or the files
        disagree about the job.
    """
    import pyarrow.parquet as pq

    root = Path(directory)
    need = [root / f"{n}.parquet" for n in FILES] + [root / "job.toml"]
    absent = [p.name for p in need if not p.is_file()]
    if absent:
        raise SpecError(
            "certificate", str(root), f"a certificate directory (missing: {', '.join(absent)})"
        )
    metas = {}
    tables = {}
    for name in FILES:
        path = root / f"{name}.parquet"
        try:
            meta = read_metadata(path)
        except (OSError, pa.ArrowException) as exc:
            raise SchemaError(f"{path}: not a readable Parquet file ({exc})") from None
        _check_version(meta, path)
        metas[name] = meta
        tables[name] = upgrade(int(meta["schema_version"]), name, pq.read_table(path))
    first = metas["samples"]
    for name, meta in metas.items():
        for key in ("job_id", "spec_sha256", "seed"):
            if meta.get(key) != first.get(key):
                raise SchemaError(f"{root}: {name}.parquet has another {key} than samples.parquet")
    text = (root / "job.toml").read_bytes().decode("utf-8")
    spec = parse_spec(text, source=str(root / "job.toml"))
    if spec.sha256 != first.get("spec_sha256"):
        raise SchemaError(f"{root}: job.toml does not match the spec the tables were made from")
    return Certificate(
        spec=spec,
        samples=tables["samples"],
        regions=tables["regions"],
        lmi=tables["lmi"],
        metadata=dict(first),
        path=root,
    )
