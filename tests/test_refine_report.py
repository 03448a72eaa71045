"""A refined certificate on disk, in the report and in verify: leaves of different sizes
are drawn and described as they are, and verify compares trees cell by cell."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import bpicert.shared.mc.work as work
from bpicert.shared.mc.pipeline import (
    parse_spec,
    read_certificate,
    run_local,
    tables_equal,
    write_certificate,
)
from bpicert.shared.mc.verify import compare
from bpicert.shared.report.summary import _grid, describe_safe, make_report, summarize

SPEC = """
name = "edge-report"
seed = 5
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "8 min"] }}

[regions]
rop = 2
delay = 2

[certify]
epsilon = 0.1
delta = 0.05
chunk = 16

{lmi}
[refine]
levels = {levels}
"""


LMI = '[lmi]\nnotions = ["delay-margin"]\n'


def _edge(spec, fidelity, controller, params):
    d = params["delay"]
    lim = (4.0 if controller == "bpi" else 3.0) + 3.0 * params["rop"] * spec.nominal["gain_scale"]
    status = (d > lim).astype(np.int8)
    n = d.shape[0]
    return {
        "status": status,
        "max_abs_err_rad": 0.01 + 0.1 * status,
        "settle_min": np.full(n, 20.0),
        "overshoot": np.zeros(n),
        "saturated_min": np.zeros(n),
    }


@pytest.fixture(autouse=True)
def edge_simulator(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setattr(work, "simulate_metrics", _edge)
    yield


@pytest.fixture(scope="module")
def cert_dir(tmp_path_factory) -> Path:
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(work, "simulate_metrics", _edge)
        cert = run_local(parse_spec(SPEC.format(levels=2, lmi=LMI)))
    out = write_certificate(cert, tmp_path_factory.mktemp("c") / "cert", job_id="edge-1")
    assert tables_equal(read_certificate(out), cert)
    return out


def test_lmi_verdicts_per_leaf_at_its_worst_corner(cert_dir: Path) -> None:
    data = read_certificate(cert_dir)
    reg, lmi = data.regions_df, data.lmi_df
    leaves = reg[reg.leaf]
    assert reg[~reg.leaf].lmi_delay_margin_certified.isna().all()
    kdls = data.spec.nominal["kdls"]
    rates = {round(r, 9) for r in lmi.build_rate_rad_per_min}
    for _, r in leaves.iterrows():
        # the leaf's worst corner: its largest ROP times K_dls
        assert r.build_rate_hi_rad_per_min == pytest.approx(r.rop_m_per_min_hi * kdls)
        assert round(float(f"{r.build_rate_hi_rad_per_min:.12g}"), 9) in rates
        assert r.lmi_delay_margin_certified == (r.lmi_delay_margin_delay_max_min > r.delay_hi_min)
    # one problem per distinct corner and controller, numbered 0..n-1
    assert sorted(lmi.problem) == list(range(len(lmi)))
    assert len(lmi) == len(leaves.groupby(["controller", "rop_m_per_min_hi"]))


def test_report_draws_the_leaves_and_counts_only_them(cert_dir: Path, tmp_path: Path) -> None:
    data = read_certificate(cert_dir)
    reg = data.regions_df
    s = summarize(data)
    for c in s["counts"]:
        r = reg[(reg.controller == c["controller"]) & reg.leaf]
        assert c["cells"] == len(r)
        assert c["certified"] + c["violated"] + c["inconclusive"] == len(r)
    g = _grid(data, "lfm", "bpi")
    leaves = reg[(reg.controller == "bpi") & reg.leaf]
    # one tile per leaf, of the leaf's own size, on the finest grid the leaves need
    assert len(g["tiles"]) == len(leaves) and not g["fine"]
    sizes = {(i1 - i0, j1 - j0) for i0, i1, j0, j1 in g["tiles"]}
    assert len(sizes) > 1  # cells of different sizes
    ex, ey = g["edges"]
    # only the edges some leaf has, all of them on the level-2 grid (2 cells halved twice)
    assert set(np.round(ey, 9)) <= set(np.linspace(0, 8, 9)) and len(ey) < 9
    assert len(ex) <= 9 and ex[0] == pytest.approx(50) and ex[-1] == pytest.approx(300)
    rep = make_report(data, tmp_path)
    maps = [p for p in rep.figures if p.name.startswith("map_")]
    assert len(maps) == 2 and all(p.stat().st_size > 10_000 for p in maps)
    md = (tmp_path / "summary.md").read_text()
    assert "refined up to 2 level(s)" in md and "level 2: δ_cell" in md


def test_safe_text_of_leaves_of_different_sizes() -> None:
    fph = 0.3048 / 60
    cells = pd.DataFrame(
        {  # a big certified cell beside two small ones stacked on its right
            "rop_m_per_min_lo": [100 * fph, 200 * fph, 200 * fph, 250 * fph],
            "rop_m_per_min_hi": [200 * fph, 250 * fph, 250 * fph, 300 * fph],
            "delay_min_lo": [0.0, 0.0, 2.0, 0.0],
            "delay_min_hi": [4.0, 2.0, 3.0, 1.0],
            "leaf": [True, True, True, True],
        }
    )
    assert describe_safe(cells, ["rop", "delay"]) == (
        "rop 100–200 ft/h: delay 0–4 min; rop 200–250 ft/h: delay 0–3 min; "
        "rop 250–300 ft/h: delay 0–1 min"
    )


def _gains(scale: float) -> str:
    """The job without LMI, with every gain × ``scale``."""
    return SPEC.format(levels=2, lmi="").replace(
        "[envelope]", f"[gains]\ngain_scale = {scale}\n\n[envelope]"
    )


def test_verify_compares_refined_certificates(tmp_path: Path) -> None:
    cert = run_local(parse_spec(SPEC.format(levels=2, lmi="")))
    base = read_certificate(write_certificate(cert, tmp_path / "base", job_id="edge-1"))
    assert compare(base, base) == []
    # the same job with a weaker controller: some baseline-certified leaves are lost,
    # named by their path id, whether the new tree is finer or coarser there
    weak = _gains(0.5)
    cert = run_local(parse_spec(weak))
    now = read_certificate(write_certificate(cert, tmp_path / "weak", job_id="edge-2"))
    lines = compare(now, base)
    assert lines and all(line.startswith("cell c00") for line in lines), lines
    assert any("certified in the baseline, now covered by" in x for x in lines)  # finer now
    assert any("violated now (failed: " in x for x in lines)  # the same leaf, violated
    # a stronger one regresses nothing, although its tree differs
    strong = _gains(2.0)
    cert = run_local(parse_spec(strong))
    now = read_certificate(write_certificate(cert, tmp_path / "strong", job_id="edge-3"))
    cols = ["cell_id", "verdict"]
    assert not now.regions_df[cols].equals(base.regions_df[cols])
    assert compare(now, base) == []
