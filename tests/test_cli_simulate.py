"""``bpicert simulate`` and ``bpicert models compare`` through the real CLI entry point."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from bpicert.services.cli import main
from bpicert.shared.sim.contract import Batch, SimOptions
from bpicert.shared.sim.lfm import simulate_lfm
from bpicert.shared.units import DEG, FT

COLUMNS = [
    "t_min",
    "inc_rad",
    "azi_rad",
    "ref_inc_rad",
    "ref_azi_rad",
    "u_inc",
    "u_azi",
    "duty",
    "toolface_rad",
]


def test_defaults_write_the_paper_scenario(tmp_path, capsys) -> None:
    out = tmp_path / "traj.parquet"
    assert main(["simulate", "--out", str(out)]) == 0
    table = pq.read_table(out)
    assert table.column_names[: len(COLUMNS)] == COLUMNS
    assert table.num_rows == 401  # 400 min, every minute
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    params = json.loads(meta["bpicert.parameters"])
    assert params["rop_m_per_min"] == pytest.approx(200 * FT / 60)
    # the delay is the sensor offset over the ROP: 14.997 ft at 200 ft/h
    assert params["delay_min"] == pytest.approx(14.997 / 200 * 60, rel=1e-12)
    # the default gain set is Table 3 read in degrees: 0.13 per degree = 0.13·180/π per rad
    assert params["kpa"] == pytest.approx(0.13 * 180 / math.pi, rel=1e-12)
    assert params["kii"] == pytest.approx(0.01 * 180 / math.pi, rel=1e-12)
    assert params["inc0_rad"] == pytest.approx(math.pi / 6)
    assert meta["bpicert.version"] and meta["bpicert.fidelity"] == "lfm"
    assert meta["bpicert.saturate"] == "true" and meta["bpicert.init"] == "equilibrium"
    assert meta["bpicert.gains"] == "paper-deg"
    # the file holds the same trajectory as a direct call at Table 3
    deg = {k: v * 180 / math.pi for k, v in dict(kpi=0.15, kii=0.01, kpa=0.13, kia=0.01).items()}
    batch = Batch.from_scalars(1, delay=14.997 * FT / (200 * FT / 60), **deg)
    direct = simulate_lfm(batch, SimOptions(saturate=True))
    np.testing.assert_array_equal(table.column("azi_rad").to_numpy(), direct.azi[0])
    text = capsys.readouterr().out
    assert "inclination" in text and "azimuth" in text and "final error" in text
    assert "gains: paper-deg" in text and "saturation on" in text


def test_gain_sets_and_overrides(tmp_path, capsys) -> None:
    out = tmp_path / "t.parquet"
    args = ["simulate", "--out", str(out), "--horizon", "20 min", "--gains", "paper-rad"]
    assert main([*args, "--kpa", "0.2"]) == 0
    params = json.loads(pq.read_table(out).schema.metadata[b"bpicert.parameters"])
    assert (params["kpi"], params["kii"], params["kpa"], params["kia"]) == (0.15, 0.01, 0.2, 0.01)
    assert "gains: paper-rad with kpa overridden" in capsys.readouterr().out


def test_delay_and_sensor_offset_together_are_refused(tmp_path, capsys) -> None:
    out = tmp_path / "t.parquet"
    args = ["simulate", "--out", str(out), "--delay", "3 min", "--sensor-offset", "10 ft"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --delay:") and "--sensor-offset" in err and not out.exists()


def test_flags_take_quantities_and_reach_the_simulator(tmp_path) -> None:
    out = tmp_path / "t.parquet"
    args = ["simulate", "--out", str(out), "--controller", "pi", "--rop", "100 ft/h"]
    args += ["--delay", "2 min", "--inc0", "60 deg", "--step-azi", "-1 deg", "--horizon", "50 min"]
    args += ["--kpa", "7.4", "--kia", "0.57", "--saturate", "--init", "zero"]
    assert main(args) == 0
    t = pq.read_table(out).to_pandas()
    assert len(t) == 51
    kpi, kii = 0.15 * 180 / math.pi, 0.01 * 180 / math.pi  # the default (degree) reading
    batch = Batch.from_scalars(
        1, rop=100 * FT / 60, delay=2.0, inc0=60 * DEG, step_azi=-DEG, kpa=7.4, kia=0.57,
        kpi=kpi, kii=kii,
    )  # fmt: skip
    direct = simulate_lfm(
        batch, SimOptions(controller="pi", horizon=50.0, saturate=True, init="zero")
    )
    np.testing.assert_allclose(t["azi_rad"], direct.azi[0], rtol=0, atol=1e-15)
    assert t["ref_azi_rad"].iloc[0] == pytest.approx(29 * DEG)  # azi0 30° (default), step −1°


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--rop", "200"], "--rop"),
        (["--delay", "4.5 ft"], "--delay"),
        (["--horizon", "-3 min"], "--horizon"),
        (["--compensator-terms", "0"], "--compensator-terms"),
    ],
)
def test_bad_flags_are_one_line_errors_naming_the_flag(tmp_path, capsys, args, field) -> None:
    assert main(["simulate", "--out", str(tmp_path / "x.parquet"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {field}:") and "\n" not in err
    assert not (tmp_path / "x.parquet").exists()


def test_inclination_below_the_limit_is_refused(tmp_path, capsys) -> None:
    assert main(["simulate", "--out", str(tmp_path / "x.parquet"), "--inc0", "3 deg"]) == 2
    err = capsys.readouterr().err.strip()
    assert "5 deg" in err and "\n" not in err


def test_plot_is_written(tmp_path) -> None:
    png = tmp_path / "t.png"
    assert main(["simulate", "--out", str(tmp_path / "t.parquet"), "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hfm_fidelity_writes_its_extras(tmp_path) -> None:
    out, png = tmp_path / "h.parquet", tmp_path / "h.png"
    args = ["simulate", "--fidelity", "hfm", "--out", str(out), "--plot", str(png)]
    assert main([*args, "--horizon", "10 min", "--inc0", "90 deg"]) == 0
    t = pq.read_table(out)
    assert "toolface_actual" in t.column_names and t.num_rows == 11
    meta = {k.decode(): v.decode() for k, v in t.schema.metadata.items()}
    assert meta["bpicert.fidelity"] == "hfm"


def test_models_compare_json(capsys) -> None:
    assert main(["models", "compare", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    names = [r["model"] for r in rows]
    assert names[0] == "linear" and names[1:] == [
        f"bilinear-N{n}" for n in (1, 2, 3, 4, 6, 8, 10, 18)
    ]
    errs = [r["l2_error_rad_sqrt_min"] for r in rows[1:]]
    assert all(a > b for a, b in zip(errs, errs[1:], strict=False))


def test_models_compare_plot_and_bad_terms(tmp_path, capsys) -> None:
    png = tmp_path / "e1.png"
    assert main(["models", "compare", "--terms", "1,3", "--plot", str(png)]) == 0
    assert png.exists() and "bilinear-N3" in capsys.readouterr().out
    assert main(["models", "compare", "--terms", "0,x"]) == 2
