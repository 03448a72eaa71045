"""``bpicert report`` and ``bpicert verify`` on certificates made with an analytic stand-in
simulator (the real simulators go through the same code in test_mc_lfm.py)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import bpicert.shared.mc.work as units_mod
from bpicert.services.cli import main
from bpicert.shared.mc.pipeline import parse_spec, run_local, write_certificate

SPEC = """
name = "cli"
seed = 5
fidelity = "lfm"
controller = ["bpi", "pi"]

[envelope]
rop = { uniform = ["100 ft/h", "300 ft/h"] }
delay = { uniform = ["0 min", "8 min"] }

[regions]
rop = 2
delay = 3

[criteria]
max_abs_err = "0.1 rad"

[certify]
epsilon = 0.3
delta = 0.3

[lmi]
notions = ["delay-margin"]
"""


def _toy(standin, limit: float):
    """The stand-in simulator with the criterion's limit scaled in: the error relative to a
    0.1 rad limit is what a ``limit`` rad one would see (a worse controller)."""
    return standin(scale=0.1 / limit)


def _certificate(
    tmp: Path, name: str, limit: float, monkeypatch: pytest.MonkeyPatch, standin
) -> Path:
    monkeypatch.setattr(units_mod, "simulate_metrics", _toy(standin, limit))
    cert = run_local(parse_spec(SPEC))
    return write_certificate(cert, tmp / name, job_id=name)


@pytest.fixture
def certs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, standin) -> tuple[Path, Path]:
    good = _certificate(tmp_path, "good", 0.1, monkeypatch, standin)
    worse = _certificate(tmp_path, "worse", 0.05, monkeypatch, standin)
    return good, worse


def test_report_writes_figures_and_summary(
    certs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good, _ = certs
    out = tmp_path / "report"
    assert main(["report", str(good), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "verdicts per cell" in text and "delay-margin" in text
    for ctrl in ("bpi", "pi"):
        png = out / f"map_lfm_{ctrl}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    md = (out / "summary.md").read_text()
    assert "# Certificate report: cli" in md
    assert "](map_lfm_bpi.png)" in md and "](map_lfm_pi.png)" in md
    for line in md.splitlines():
        if line.startswith("!["):
            assert (out / line.split("](")[1].rstrip(")")).is_file()


def test_verify_exit_codes(
    certs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    good, worse = certs
    assert main(["verify", str(good), "--baseline", str(good)]) == 0
    assert "ok: nothing regressed" in capsys.readouterr().out
    # the worse certificate loses certified cells
    assert main(["verify", str(worse), "--baseline", str(good)]) == 1
    out = capsys.readouterr().out
    assert "certified in the baseline, violated now" in out
    # improvements are not regressions
    assert main(["verify", str(good), "--baseline", str(worse)]) == 0
    capsys.readouterr()
    # unusable input: exit 2 with one line, no traceback
    assert main(["verify", str(tmp_path / "nope"), "--baseline", str(good)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "certificate" in err


def _rewritten(src: Path, dest: Path, **tables: object) -> Path:
    """``src`` with some tables replaced, written as a certificate of its own (with its own
    manifest): how a certificate of another run, or of another bpicert, looks."""
    from dataclasses import replace

    from bpicert.shared.mc.pipeline import read_certificate

    cert = read_certificate(src)
    return write_certificate(replace(cert, **tables), dest, job_id="rewritten")


def test_verify_reports_schema_and_lmi_changes(
    certs: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    standin,
) -> None:
    from dataclasses import replace

    from bpicert.shared.mc.pipeline import read_certificate

    good, _ = certs
    # the same job whose LMI solves find half the delay margin: a consistent certificate
    # (its cells' LMI columns follow from its lmi rows), written without p_bar
    real = units_mod._solve

    def halved(problem, tol):
        row = real(problem, tol)
        return row | {"delay_max_min": 0.5 * row["delay_max_min"]}

    monkeypatch.setattr(units_mod, "_solve", halved)
    monkeypatch.setattr(units_mod, "simulate_metrics", _toy(standin, 0.1))
    t = run_local(parse_spec(SPEC))
    assert t.lmi.column("delay_max_min").to_pylist() == [
        0.5 * x for x in read_certificate(good).lmi.column("delay_max_min").to_pylist()
    ]
    changed = write_certificate(
        replace(t, lmi=t.lmi.drop_columns(["p_bar"])), tmp_path / "changed", job_id="changed"
    )
    assert main(["verify", str(changed), "--baseline", str(good)]) == 1
    out = capsys.readouterr().out
    assert "lost columns p_bar" in out and "delay margin" in out
    # the margins are printed with their unit
    (line,) = [ln for ln in out.splitlines() if "delay margin" in ln][:1]
    assert re.search(r"delay margin [\d.]+ min in the baseline, [\d.]+ min now", line), line


def test_verify_without_baseline_checks_integrity_alone(
    certs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    good, _ = certs
    assert main(["verify", str(good)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"ok: {good} is intact") and "manifest.json" in out


def test_verify_says_first_that_the_jobs_differ_and_how(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], standin
) -> None:
    monkeypatch.setattr(units_mod, "simulate_metrics", _toy(standin, 0.1))
    base = write_certificate(run_local(parse_spec(SPEC)), tmp_path / "base", job_id="base")
    other = SPEC.replace("seed = 5", "seed = 6").replace('"8 min"', '"9 min"')
    other = other.replace("epsilon = 0.3", "epsilon = 0.25")
    now = write_certificate(run_local(parse_spec(other)), tmp_path / "now", job_id="now")
    assert main(["verify", str(now), "--baseline", str(base)]) in (0, 1)
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"spec: {now} is not the job of {base}"), lines[:2]
    diffs = [ln.strip() for ln in lines[1:4]]
    assert diffs == [
        "- top level: seed 5 → 6",
        '- [envelope]: delay { uniform = ["0 min", "8 min"] } → { uniform = ["0 min", "9 min"] }',
        "- [certify]: epsilon 0.3 → 0.25",
    ], diffs
    # the same job written with other units and comments is the same job
    same = SPEC.replace('"100 ft/h"', '"30.48 m/h"') + "# a comment\n"
    again = write_certificate(run_local(parse_spec(same)), tmp_path / "again", job_id="again")
    assert main(["verify", str(again), "--baseline", str(base)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "the jobs are the same" in out[1], out[:3]


def test_a_counterexample_sample_prints_as_an_integer(
    certs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    good, worse = certs
    assert main(["verify", str(worse), "--baseline", str(good)]) == 1
    out = capsys.readouterr().out
    samples = re.findall(r"sample (\S+?)\)", out)
    assert samples and all(s.isdigit() for s in samples), samples


def test_report_prints_a_unit_beside_every_lmi_number(
    certs: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    good, _ = certs
    assert main(["report", str(good), "--no-figures"]) == 0
    out = capsys.readouterr().out
    rows = [ln for ln in out.splitlines() if "delay-margin" in ln]
    assert rows
    for row in rows:
        cells = [c.strip() for c in row.strip("│ ").split("│")]
        numbers = [c for c in cells[3:] if c != "—"]
        assert numbers and all(re.fullmatch(r"[\d.]+\s(rad|deg|min)", c) for c in numbers), cells


def test_an_intact_certificate_of_another_spec_dialect_is_one_line_per_problem(
    certs: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """job.toml matches the manifest but this bpicert refuses the spec: every problem, one
    line each (e.g. a certificate written by a bpicert with other spec rules)."""
    import hashlib
    from dataclasses import replace

    from bpicert.shared.mc.pipeline import read_certificate

    good, _ = certs
    cert = read_certificate(good)
    text = SPEC.replace('"100 ft/h"', '"100"').replace("seed = 5", "seed = -5")
    spec = replace(cert.spec, text=text, sha256=hashlib.sha256(text.encode()).hexdigest())
    odd = write_certificate(replace(cert, spec=spec), tmp_path / "odd", job_id="odd")
    assert main(["report", str(odd), "--no-figures"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "Traceback" not in "\n".join(err)
    assert {e.split(":")[1].strip() for e in err} == {"seed", "envelope.rop.uniform[0]"}


BAD_CASES = {
    "unknown key": ("[tool]\n", "[tool]\ncolour = 1\n", "tool.colour"),
    "missing unit": ('"100 ft/h"', '"100"', "envelope.rop.uniform[0]"),
    "wrong dimension": ('"100 ft/h"', '"100 min"', "envelope.rop.uniform[0]"),
    "negative rop": ('"100 ft/h"', '"-100 ft/h"', "envelope.rop"),
    "nan": ("epsilon = 0.3", "epsilon = nan", "certify.epsilon"),
    "inclination below 5 deg": (
        "[tool]\n",
        '[scenario]\ninc0 = "3 deg"\n[tool]\n',
        "scenario.inc0",
    ),
    "empty envelope": ('["0 min", "8 min"]', '["8 min", "0 min"]', "envelope.delay"),
    "region axis not in envelope": ("rop = 2\n", "rop = 2\nturn = 2\n", "regions.turn"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_job_is_refused_in_one_line_without_a_certificate(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`bpicert run` validates the spec before it starts anything."""
    old, new, field = BAD_CASES[case]
    text = SPEC.replace("[envelope]", "[tool]\n[envelope]")
    assert old in text
    job = tmp_path / "bad.toml"
    job.write_text(text.replace(old, new, 1))
    out = tmp_path / "out"
    assert main(["run", str(job), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"error: {field}: got ")
    assert not out.exists()


def test_safe_region_text_is_exact_not_a_bounding_box() -> None:
    import pandas as pd

    from bpicert.shared.report.summary import describe_safe

    fph = 0.3048 / 60  # 1 ft/h in m/min
    cells = pd.DataFrame(
        {
            "rop_m_per_min_lo": [100 * fph, 100 * fph, 200 * fph, 200 * fph, 300 * fph],
            "rop_m_per_min_hi": [200 * fph, 200 * fph, 300 * fph, 300 * fph, 400 * fph],
            "delay_min_lo": [0.0, 3.0, 0.0, 3.0, 6.0],
            "delay_min_hi": [3.0, 6.0, 3.0, 6.0, 9.0],
        }
    )
    assert describe_safe(cells, ["rop", "delay"]) == (
        "rop 100–300 ft/h: delay 0–6 min; rop 300–400 ft/h: delay 6–9 min"
    )
    assert describe_safe(cells.iloc[[0, 4]], ["rop"]) == "rop 100–200, 300–400 ft/h"
    assert describe_safe(cells.iloc[:0], ["rop"]) == "no certified cell"


def test_worst_plot_marks_where_a_run_stopped_at_the_divergence_bound(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The legacy fixture's worst PI counterexample diverged: the plot says where and why.
    The stop time is checked against the same sample re-run without a divergence bound."""
    from dataclasses import replace

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bpicert.shared.mc.envelope import PARAMETERS
    from bpicert.shared.mc.pipeline import read_certificate
    from bpicert.shared.mc.sampling import to_batch
    from bpicert.shared.mc.work import sim_options
    from bpicert.shared.report.summary import plot_worst, worst_row
    from bpicert.shared.sim.contract import simulate

    cert = read_certificate(Path(__file__).parent / "data" / "legacy-schema1")
    row = worst_row(cert, "lfm", "pi")
    assert row.worst_failed_criterion == "diverged"
    figures = []
    real_close = plt.close

    def close(fig=None):
        figures.append(fig)
        real_close(fig)

    monkeypatch.setattr(plt, "close", close)
    assert plot_worst(cert, "lfm", "pi", tmp_path / "w.png") is not None
    (fig,) = figures
    notes = [t.get_text() for ax in fig.axes for t in ax.texts]
    assert any("stopped at t =" in t and "divergence bound" in t for t in notes), notes
    lines = {ln.get_label(): ln for ln in fig.axes[0].get_lines()}
    assert {"run stopped", "divergence bound"} <= set(lines)
    stopped = float(lines["run stopped"].get_xdata()[0])
    # independently: the same sample without a divergence bound is inside the bound up to
    # the stop and leaves it within the next two output steps (the simulator stops between
    # output times, so the last output it writes is the one before the crossing)
    params = {n: np.array([float(row[f"worst_{p.column}"])]) for n, p in PARAMETERS.items()}
    free = replace(sim_options(cert.spec, "pi"), divergence_bound=1e6)
    res = simulate("lfm", to_batch(params), free)
    err = np.maximum(np.abs(res.inc[0] - res.ref_inc[0]), np.abs(res.azi[0] - res.ref_azi[0]))
    bound = cert.spec.criteria.max_abs_err
    first = float(res.t[np.argmax(err > bound)])
    assert (err[res.t <= stopped] <= bound).all()
    assert stopped < first <= stopped + 2 * cert.spec.dt_out + 1e-9, (stopped, first)
