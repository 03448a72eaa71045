"""Fidelity agreement in ``bpicert report``: per controller the cells whose HFM and LFM
verdicts differ — computed from real certificates, shown in the terminal, in summary.md and
as markers on the maps; refined certificates compare leaves with identical bounds only."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pytest

from bpicert.services.cli import main
from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.pipeline import parse_spec, read_certificate, run_local, write_certificate
from bpicert.shared.report.summary import _grid, fidelity_disagreements

SPEC = """
name = "fid-{neutral}"
seed = 2
fidelity = ["lfm", "hfm"]
controller = "bpi"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578

[scenario]
inc0 = "60 deg"
azi0 = "30 deg"
step_azi = "0.015 rad"
horizon = "250 min"

[hfm]
neutral = "{neutral}"

[envelope]
rop = {{ uniform = ["120 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = 2
delay = 2

[criteria]
settle_band = 0.2
settle_within = "250 min"

[certify]
samples_per_cell = 3
chunk = 3
"""


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same small two-fidelity job under each drilling-cycle scheme: under ``rotate`` the
    HFM never settles within the band where the LFM does; under ``release`` it does too."""
    root = tmp_path_factory.mktemp("fid")
    out = {}
    for neutral in ("release", "rotate"):
        spec = parse_spec(SPEC.format(neutral=neutral))
        out[neutral] = write_certificate(run_local(spec), root / neutral, job_id=neutral)
    return out


def _expected(data: Certificate) -> set[int]:
    """The differing cells, straight from the regions table."""
    reg = data.regions_df
    v = {(r.cell, r.fidelity): r.verdict for r in reg.itertuples()}
    return {c for c in set(reg.cell) if v[(c, "lfm")] != v[(c, "hfm")]}


@pytest.mark.slow
def test_disagreements_follow_the_verdicts(certs: dict[str, Path]) -> None:
    rotate, release = (read_certificate(certs[k]) for k in ("rotate", "release"))
    got = fidelity_disagreements(rotate)
    assert got["controllers"] == [{"controller": "bpi", "compared": 4, "differ": 4}]
    assert {c["cell"] for c in got["cells"]} == _expected(rotate) == {0, 1, 2, 3}
    for c in got["cells"]:
        assert (c["lfm"], c["hfm"]) != ("violated", "violated")
        assert c["hfm"] == "violated" and c["hfm_k"] > 0 and c["n_hfm"] == 3
    assert set(got["cells"][0]["bounds"]) == {"rop", "delay"}
    same = fidelity_disagreements(release)
    assert same["controllers"] == [{"controller": "bpi", "compared": 4, "differ": 0}]
    assert same["cells"] == [] and _expected(release) == set()
    # the maps mark exactly those cells, on both fidelities' maps
    for fid in ("lfm", "hfm"):
        assert _grid(rotate, fid, "bpi")["differ"].all()
        assert not _grid(release, fid, "bpi")["differ"].any()


@pytest.mark.slow
def test_refined_certificates_compare_leaves_with_identical_bounds(
    certs: dict[str, Path],
) -> None:
    data = read_certificate(certs["rotate"])
    reg = data.regions_df.copy()
    # cell 0 was split (not a leaf) in both fidelities; cell 1's HFM leaf has other bounds
    reg["leaf"] = reg.cell != 0
    hfm1 = (reg.cell == 1) & (reg.fidelity == "hfm")
    reg.loc[hfm1, "delay_min_hi"] = reg.loc[hfm1, "delay_min_hi"] - 1.0
    table = pa.Table.from_pandas(reg, preserve_index=False)
    refined = Certificate(data.spec, data.samples, table, data.lmi, data.metadata, data.path)
    got = fidelity_disagreements(refined)
    assert got["controllers"] == [{"controller": "bpi", "compared": 2, "differ": 2}]
    assert {c["cell"] for c in got["cells"]} == {2, 3}


@pytest.mark.slow
def test_a_one_fidelity_job_has_no_agreement_section(certs: dict[str, Path]) -> None:
    data = read_certificate(certs["rotate"])
    spec = parse_spec(SPEC.format(neutral="rotate").replace('["lfm", "hfm"]', '"lfm"'))
    lfm_only = Certificate(spec, data.samples, data.regions, data.lmi, {}, data.path)
    assert fidelity_disagreements(lfm_only) == {"controllers": [], "cells": []}


@pytest.mark.slow
def test_report_prints_and_writes_the_table(
    certs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "rep"
    assert main(["report", str(certs["rotate"]), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "HFM vs LFM, bpi: 4 of 4 cells have different verdicts" in text
    assert "cells where the HFM and LFM verdicts differ" in text and "c003" in text
    md = (out / "summary.md").read_text()
    assert "## Fidelity agreement" in md and "- bpi: 4 of 4 cells differ" in md
    rows = [line for line in md.splitlines() if line.startswith("| bpi | c0")]
    assert len(rows) == 4 and all("violated (" in r for r in rows)
    assert "rop 120–210 ft/h, delay 0–4 min" in md
    for fid in ("lfm", "hfm"):
        assert (out / f"map_{fid}_bpi.png").stat().st_size > 10_000
    assert main(["report", str(certs["release"]), "--out", str(tmp_path / "rel")]) == 0
    assert "HFM vs LFM, bpi: 0 of 4 cells" in capsys.readouterr().out
