"""A certificate proves its own integrity: damage of every kind is refused by
``read_certificate``, ``bpicert report`` and ``bpicert verify`` with one line naming the file.

The certificates are made with an analytic stand-in simulator (cheap, deterministic; the
real simulators go through the same writer in test_mc_lfm.py). The damage is done to the
bytes on disk, the way a disk, a copy or a person would do it; none of the expected
messages is derived from the code under test.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import bpicert.shared.mc.work as units_mod
from bpicert.services.cli import main
from bpicert.shared.errors import IntegrityError, SchemaError
from bpicert.shared.mc.pipeline import parse_spec, read_certificate, run_local, write_certificate
from bpicert.shared.mc.schema import SCHEMA_VERSION

SPEC = """
name = "integrity"
seed = 11
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = { uniform = ["100 ft/h", "300 ft/h"] }
delay = { uniform = ["0 min", "8 min"] }

[regions]
delay = 2

[criteria]
max_abs_err = "0.1 rad"

[certify]
epsilon = 0.3
delta = 0.3

[lmi]
notions = ["delay-margin"]
"""

LEGACY = Path(__file__).parent / "data" / "legacy-schema1"


@pytest.fixture(scope="module")
def made(tmp_path_factory: pytest.TempPathFactory, standin) -> tuple[Path, Path]:
    """Two certificates of the same spec from two runs (two job ids)."""
    root = tmp_path_factory.mktemp("made")
    with pytest.MonkeyPatch.context() as mp:
        # fails beyond ~5 min of delay (more often for PI): some cells certified, some not
        mp.setattr(units_mod, "simulate_metrics", standin(scale=1.2, fail_above=0.11))
        cert = run_local(parse_spec(SPEC))
        other = run_local(parse_spec(SPEC.replace("seed = 11", "seed = 12")))
    a = write_certificate(cert, root / "a", job_id="integrity-aaaaaaaa-000001")
    b = write_certificate(other, root / "b", job_id="integrity-bbbbbbbb-000002")
    return a, b


@pytest.fixture
def cert(made: tuple[Path, Path], tmp_path: Path) -> Path:
    """A fresh copy of certificate a, to damage."""
    return Path(shutil.copytree(made[0], tmp_path / "cert"))


def _flip(path: Path, at: float = 0.5, n: int = 256) -> None:
    """XOR ``n`` bytes in the middle of a file (its Parquet footer stays intact)."""
    data = bytearray(path.read_bytes())
    i = int(len(data) * at)
    data[i : i + n] = bytes(b ^ 0xA5 for b in data[i : i + n])
    path.write_bytes(bytes(data))


def _bytes_inside(c: Path, _: Path) -> None:
    _flip(c / "samples.parquet")


def _truncated(c: Path, _: Path) -> None:
    p = c / "regions.parquet"
    p.write_bytes(p.read_bytes()[:-100])


def _swapped(c: Path, other: Path) -> None:
    shutil.copy(other / "samples.parquet", c / "samples.parquet")


def _deleted(c: Path, _: Path) -> None:
    (c / "lmi.parquet").unlink()


def _edited_spec(c: Path, _: Path) -> None:
    p = c / "job.toml"
    p.write_text(p.read_text().replace("epsilon = 0.3", "epsilon = 0.5"))


def _edited_spec_same_size(c: Path, _: Path) -> None:
    p = c / "job.toml"
    p.write_text(p.read_text().replace("seed = 11", "seed = 13"))


def _manifest_deleted(c: Path, _: Path) -> None:
    (c / "manifest.json").unlink()


def _manifest_edited(c: Path, _: Path) -> None:
    p = c / "manifest.json"
    doc = json.loads(p.read_text())
    doc["files"]["samples.parquet"]["rows"] += 1
    p.write_text(json.dumps(doc))


def _manifest_swapped(c: Path, other: Path) -> None:
    shutil.copy(other / "manifest.json", c / "manifest.json")


def _replaced_by_a_directory(c: Path, _: Path) -> None:
    (c / "regions.parquet").unlink()
    (c / "regions.parquet").mkdir()


#: damage → (the file the message must name, words it must contain)
DAMAGE: dict[str, tuple[Callable[[Path, Path], None], str, str]] = {
    "bytes inside a file, footer intact": (_bytes_inside, "samples.parquet", "SHA-256"),
    "a truncated file": (_truncated, "regions.parquet", "truncated"),
    "a file swapped in from another run": (_swapped, "samples.parquet", "another run"),
    "a deleted file": (_deleted, "lmi.parquet", "missing"),
    "an edited job.toml": (_edited_spec, "job.toml", "changed"),
    "an edited job.toml of the same size": (_edited_spec_same_size, "job.toml", "SHA-256"),
    "a deleted manifest": (_manifest_deleted, "manifest.json", "missing"),
    "an edited manifest": (_manifest_edited, "manifest.json", "manifest_sha256"),
    "a manifest from another run": (_manifest_swapped, "samples.parquet", "another run"),
    "a file replaced by a directory": (_replaced_by_a_directory, "regions.parquet", "directory"),
}


def test_an_intact_certificate_reads_and_verifies(made: tuple[Path, Path], capsys) -> None:
    a, _ = made
    cert = read_certificate(a)
    assert cert.metadata["manifest"] == "checked"
    manifest = json.loads((a / "manifest.json").read_text())
    assert manifest["job_id"] == "integrity-aaaaaaaa-000001"
    assert manifest["spec_sha256"] == hashlib.sha256(SPEC.encode()).hexdigest()
    assert manifest["schema_version"] == SCHEMA_VERSION and manifest["bpicert_version"]
    for name, entry in manifest["files"].items():
        data = (a / name).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest() and entry["bytes"] == len(data)
    rows = pq.read_metadata(a / "samples.parquet").num_rows
    assert manifest["files"]["samples.parquet"]["rows"] == rows
    assert main(["verify", str(a)]) == 0
    assert main(["report", str(a), "--no-figures"]) == 0
    # files a report adds beside the certificate are not part of it
    (a / "summary.md").write_text("# notes\n")
    assert main(["verify", str(a)]) == 0
    capsys.readouterr()


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_damage_is_refused_everywhere_in_one_line(
    damage: str, cert: Path, made: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    hurt, name, words = DAMAGE[damage]
    hurt(cert, made[1])
    with pytest.raises(IntegrityError) as info:
        read_certificate(cert)
    message = str(info.value)
    assert f"{cert}/{name}" in message and words in message, message
    assert "\n" not in message
    for argv in (
        ["report", str(cert), "--no-figures"],
        ["verify", str(cert)],
        ["verify", str(cert), "--baseline", str(made[0])],
        ["verify", str(made[0]), "--baseline", str(cert)],
    ):
        assert main(argv) == 2, argv
        out = capsys.readouterr()
        lines = out.err.splitlines()
        assert len(lines) == 1 and lines[0] == f"error: {message}", (argv, out.err)
        assert "ok" not in out.out and "regress" not in out.out, out.out


def test_a_report_writes_nothing_for_a_damaged_certificate(cert: Path, tmp_path: Path) -> None:
    _bytes_inside(cert, cert)
    out = tmp_path / "report"
    assert main(["report", str(cert), "--out", str(out)]) == 2
    assert not out.exists()


def _rewrite(path: Path, change: Callable[[pa.Table], pa.Table]) -> None:
    """Change a table of a certificate *and* re-sign the manifest: damage done before the
    hashes were taken, which only the value checks can see."""
    from bpicert.shared.mc.manifest import FileEntry, Manifest, sha256_file

    root, name = path.parent, path.name
    table = pq.read_table(path)
    pq.write_table(change(table).replace_schema_metadata(table.schema.metadata), path)
    mpath = root / "manifest.json"
    m = Manifest.from_bytes(mpath.read_bytes(), mpath)
    files = dict(m.files)
    files[name] = FileEntry(*sha256_file(path), rows=pq.read_metadata(path).num_rows)
    mpath.write_bytes(replace(m, files=files).to_bytes())


def _set(table: pa.Table, col: str, values: list | np.ndarray) -> pa.Table:
    i = table.schema.get_field_index(col)
    return table.set_column(i, col, pa.array(values, table.schema.field(col).type))


def _column(table: pa.Table, col: str) -> np.ndarray:
    return table.column(col).to_numpy(zero_copy_only=False).copy()


def _first(table: pa.Table, col: str, value: object) -> pa.Table:
    v = table.column(col).to_pylist()
    v[0] = value
    return _set(table, col, v)


def _certified_row(table: pa.Table) -> int:
    return table.column("verdict").to_pylist().index("certified")


def _hi_above_eps(t: pa.Table) -> pa.Table:
    v = t.column("fail_rate_hi").to_pylist()
    v[_certified_row(t)] = 0.31  # ε = 0.3
    return _set(t, "fail_rate_hi", v)


def _failures_above_n(t: pa.Table) -> pa.Table:
    return _set(t, "failures", _column(t, "failures") + _column(t, "n") + 1)


def _garbage_parameter(t: pa.Table) -> pa.Table:
    v = _column(t, "inc0_rad")
    v[7] = -5.4e75
    return _set(t, "inc0_rad", v)


def _nan_metric(t: pa.Table) -> pa.Table:
    v = _column(t, "max_abs_err_rad")
    v[3] = np.nan
    return _set(t, "max_abs_err_rad", v)


def _sample_dropped(t: pa.Table) -> pa.Table:
    return t.slice(1)


def _passed_flipped(t: pa.Table) -> pa.Table:
    v = _column(t, "passed")
    i = int(np.flatnonzero(v)[0])
    v[i] = False
    return _set(t, "passed", v)


#: (file, change, words of the message)
VALUES: dict[str, tuple[str, Callable[[pa.Table], pa.Table], str]] = {
    "certified with fail_rate_hi > ε": ("regions", _hi_above_eps, "fail_rate_hi 0.31 > ε 0.3"),
    "failures > n": ("regions", _failures_above_n, "failures outside [0, n]"),
    "a garbage parameter value": ("samples", _garbage_parameter, "inc0_rad outside"),
    "a NaN metric": ("samples", _nan_metric, "max_abs_err_rad of a finished sample"),
    "a sample missing": ("samples", _sample_dropped, "n is not the number of its samples"),
    "a pass turned into a failure": (
        "samples",
        _passed_flipped,
        "failures is not the number of its failed samples",
    ),
    "a verdict nobody gives": ("regions", lambda t: _first(t, "verdict", "safe"), "verdict"),
    "n not the spec's": (
        "regions",
        lambda t: _set(t, "n", _column(t, "n") - 1),
        "n differs from the spec's",
    ),
}


@pytest.mark.parametrize("case", sorted(VALUES))
def test_values_a_checksum_cannot_vouch_for_are_checked(case: str, cert: Path, capsys) -> None:
    name, change, words = VALUES[case]
    _rewrite(cert / f"{name}.parquet", change)
    with pytest.raises(IntegrityError, match=f"^{cert}/") as info:
        read_certificate(cert)
    assert words in str(info.value), str(info.value)
    assert main(["verify", str(cert)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and words in err[0], err


def test_certified_cells_are_within_epsilon_by_construction(made: tuple[Path, Path]) -> None:
    """Independently of the code: the one-sided zero-failure bound 1 − δ^(1/n) ≤ ε."""
    reg = read_certificate(made[0]).regions_df
    certified = reg[reg.verdict == "certified"]
    assert len(certified) and (certified.failures == 0).all()
    bound = 1 - certified.delta_cell ** (1 / certified.n)
    np.testing.assert_allclose(certified.fail_rate_hi, bound, rtol=1e-9)
    assert (certified.fail_rate_hi <= certified.epsilon).all()


def test_a_legacy_schema1_certificate_is_read_upgraded(capsys) -> None:
    """tests/data/legacy-schema1 was written by bpicert before schema 2 (no manifest, the
    old column names, a two-sided interval): it reads in the current schema."""
    assert not (LEGACY / "manifest.json").exists()
    raw = pq.read_table(LEGACY / "regions.parquet")
    assert {"worst_severity", "worst_kia"} <= set(raw.column_names)
    cert = read_certificate(LEGACY)
    assert cert.metadata["schema_version"] == "1" and cert.metadata["manifest"] != "checked"
    assert {"worst_limit_ratio", "worst_kia_per_min"} <= set(cert.regions.column_names)
    assert {"limit_ratio", "sim_status", "kii_per_min", "iae_rad_min"} <= set(
        cert.samples.column_names
    )
    assert {"kia_per_min", "loop_build_rate_rad_per_min"} <= set(cert.lmi.column_names)
    smp = cert.samples_df
    old = pq.read_table(LEGACY / "samples.parquet").to_pandas()
    codes = {0: "ok", 1: "diverged", 2: "singular", 3: "nonfinite"}
    assert list(smp.sim_status.astype(str)) == [codes[c] for c in old.status]
    # the schema-1 interval was two-sided: its certified hi exceeds ε; the upgrade holds the
    # one-sided bound, 1 − δ_cell^(1/n) with no failure
    reg, old_reg = cert.regions_df, raw.to_pandas()
    ok = reg.verdict == "certified"
    assert ok.any() and (old_reg.fail_rate_hi[ok] > old_reg.epsilon[ok]).all()
    np.testing.assert_allclose(reg.fail_rate_hi[ok], 1 - reg.delta_cell[ok] ** (1 / reg.n[ok]))
    assert main(["verify", str(LEGACY)]) == 0
    out = capsys.readouterr()
    assert "schema 1, no manifest" in out.out and "cannot be checked" in out.err
    # verify compares a new certificate against it
    assert main(["verify", str(LEGACY), "--baseline", str(LEGACY)]) == 0


def test_a_newer_schema_is_refused_with_a_hint(cert: Path) -> None:
    from bpicert.shared.mc.manifest import Manifest

    path = cert / "manifest.json"
    m = Manifest.from_bytes(path.read_bytes(), path)
    path.write_bytes(replace(m, schema_version=99).to_bytes())
    with pytest.raises(SchemaError, match="newer than this bpicert reads.*upgrade bpicert"):
        read_certificate(cert)
