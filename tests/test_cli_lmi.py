"""``bpicert lmi``: table, JSON contract, one-line errors."""

from __future__ import annotations

import json

import pytest

from bpicert.services.cli import main


def _json(capsys: pytest.CaptureFixture[str], *args: str) -> list[dict]:
    assert main(["lmi", "--json", *args]) == 0
    return json.loads(capsys.readouterr().out)


def test_json_contract_for_table2(capsys: pytest.CaptureFixture[str]) -> None:
    rows = _json(capsys, "--notion", "quadratic-polytope", "--notion", "rate-polytope-paper",
                 "--build-rate", "4.6533e-3 rad/min")
    by = {r["notion"]: r for r in rows}
    assert list(by) == ["quadratic-polytope", "rate-polytope-paper"]
    for r in rows:
        assert {"notion", "status", "beta_max_rad", "p_bar", "solve_time_s"} <= set(r)
        assert r["status"] == "certified"
    assert by["quadratic-polytope"]["beta_max_rad"] == pytest.approx(1.1464)
    assert by["quadratic-polytope"]["p_bar"] == pytest.approx(1.2041, abs=5e-5)
    assert by["rate-polytope-paper"]["beta_max_rad"] == pytest.approx(1.5707)
    assert by["rate-polytope-paper"]["xi"] > 0


def test_delay_notion_gets_the_quadratic_bound(capsys: pytest.CaptureFixture[str]) -> None:
    rows = _json(capsys, "--notion", "delay-margin")
    (row,) = rows
    assert row["status"] == "certified"
    assert row["delay_max_min"] > 0
    assert row["delay_beta_bar_rad"] == pytest.approx(1.1464)
    rows = _json(capsys, "--notion", "delay-margin", "--beta-max", "0.5 rad")
    assert rows[0]["delay_beta_bar_rad"] == pytest.approx(0.5)


def test_table_reads_like_table2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["lmi", "--notion", "quadratic-grid", "--notion", "quadratic-polytope",
                 "--rop", "200 ft/h", "--kdls", "8 deg/100ft"]) == 0
    out = capsys.readouterr().out
    assert "quadratic-grid" in out and "1.1400" in out
    assert "quadratic-polytope" in out and "1.1464" in out
    assert "24.32" in out  # θ_inc = 90° − 1.1464 rad
    assert "inclination loop" in out and "exponentially stable" in out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--rop", "200 ft/h"], "--kdls"),
        (["--build-rate", "0.0046"], "--build-rate"),
        (["--build-rate", "1 rad/min", "--rop", "200 ft/h"], "--build-rate"),
        (["--notion", "no-such"], "--notion"),
        (["--kia", "-1", "--notion", "quadratic-polytope"], "--kia"),
        (["--kpa", "0", "--notion", "quadratic-polytope"], "--kpa: got 0.0; a finite gain > 0"),
        (["--kpa", "-0.5"], "--kpa"),
        (["--kii", "0"], "--kii"),
        (["--kpi", "nan"], "--kpi"),
        (["--beta-max", "2 rad"], "--beta-max"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys: pytest.CaptureFixture[str], args: list[str],
                                      needle: str) -> None:
    assert main(["lmi", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and "Traceback" not in err and len(err.splitlines()) == 1
