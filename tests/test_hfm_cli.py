"""``bpicert simulate --fidelity hfm``: the drilling-cycle flags reach the simulator; bad values
are one-line errors naming the flag."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest

from bpicert.services.cli import main
from bpicert.shared import paper
from bpicert.shared.sim.contract import Actuator, Batch, SimOptions
from bpicert.shared.sim.hfm import simulate_hfm

HFM = ["simulate", "--fidelity", "hfm", "--inc0", "90 deg", "--azi0", "90 deg"]


def _run(tmp_path, *args: str):
    out = tmp_path / "t.parquet"
    assert main([*HFM, "--out", str(out), "--horizon", "30 min", *args]) == 0
    table = pq.read_table(out)
    meta = {k.decode(): v.decode() for k, v in table.schema.metadata.items()}
    return table, meta, json.loads(meta["bpicert.parameters"])


def _direct(actuator: Actuator):
    b = Batch.from_scalars(1, inc0=math.pi / 2, azi0=math.pi / 2, **paper.GAINS_DEG)
    return simulate_hfm(b, SimOptions(horizon=30.0, actuator=actuator))


@pytest.mark.parametrize("neutral", [None, "release", "rotate"])
def test_neutral_scheme_flag(tmp_path, capsys, neutral: str | None) -> None:
    args = () if neutral is None else ("--neutral", neutral)
    table, meta, _ = _run(tmp_path, *args)
    scheme = neutral or "release"  # the default
    assert meta["bpicert.neutral"] == scheme
    direct = _direct(Actuator(neutral=scheme))  # type: ignore[arg-type]
    np.testing.assert_array_equal(table.column("azi_rad").to_numpy(), direct.azi[0])
    assert f"neutral phase {scheme}" in capsys.readouterr().out


def test_cycle_and_actuator_flags_in_field_units(tmp_path) -> None:
    args = ["--neutral", "rotate", "--t-cycle", "20 s", "--kp-tf", "2 s^-1", "--kvp-tf", "0.7"]
    args += ["--kvi-tf", "3 s^-1", "--ta-tf", "0.1 s", "--w-tf", "1 rev/s"]
    table, _, params = _run(tmp_path, *args)
    assert params["t_cycle_min"] == pytest.approx(20 / 60)
    assert params["k_p_per_min"] == pytest.approx(120.0)
    assert params["k_vi_per_min"] == pytest.approx(180.0)
    assert params["t_a_min"] == pytest.approx(0.1 / 60) and params["k_vp"] == 0.7
    assert params["w_tf_rad_per_min"] == pytest.approx(2 * math.pi * 60)
    act = Actuator(t_cycle=20 / 60, k_p=120.0, k_vp=0.7, k_vi=180.0, t_a=0.1 / 60,
                   w_tf=2 * math.pi * 60, neutral="rotate")  # fmt: skip
    np.testing.assert_allclose(table.column("inc_rad").to_numpy(), _direct(act).inc[0], atol=1e-14)


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["--t-cycle", "0 s"], "--t-cycle"),
        (["--t-cycle", "-5 s"], "--t-cycle"),
        (["--t-cycle", "10"], "--t-cycle"),
        (["--kp-tf", "1 deg/s"], "--kp-tf"),
        (["--w-tf", "0 rev/s"], "--w-tf"),
        (["--kvp-tf", "-1"], "--kvp-tf"),
    ],
)
def test_bad_values_are_one_line_errors_naming_the_flag(tmp_path, capsys, args, flag) -> None:
    out = tmp_path / "t.parquet"
    assert main([*HFM, "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {flag}:") and "\n" not in err and not out.exists()


def test_an_unknown_scheme_is_refused(tmp_path, capsys) -> None:
    out = tmp_path / "t.parquet"
    assert main([*HFM, "--out", str(out), "--neutral", "spin"]) == 2
    err = capsys.readouterr().err
    assert "--neutral" in err and "release" in err and "rotate" in err and not out.exists()


def test_release_plot_shows_the_toolface_on_its_reference(tmp_path) -> None:
    """The paper's HFM scenario under ``release``: the delivered toolface of every cycle is
    the commanded one (after the first cycles), and the PNG is written."""
    png = tmp_path / "t.png"
    table, _, _ = _run(tmp_path, "--plot", str(png))
    assert png.stat().st_size > 10_000
    tf = table.column("toolface_rad").to_numpy()[2:]
    actual = table.column("toolface_actual").to_numpy()[2:]
    assert np.max(np.abs(np.angle(np.exp(1j * (actual - tf))))) < math.radians(1.0)
