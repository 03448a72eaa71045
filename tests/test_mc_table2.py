"""jobs/paper-table2.toml through the whole pipeline reproduces the paper's Table 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from bpicert.shared.mc.pipeline import load_spec, read_certificate, run_local, write_certificate

JOB = Path(__file__).parent.parent / "jobs" / "paper-table2.toml"

# paper Table 2 (docs/lmi.md), β̄_max in rad; bisection to 1e-4 rad
PAPER = {
    "quadratic-grid": 1.1400,
    "quadratic-polytope": 1.1464,
    "quadratic-affine": 1.1464,
    "rate-polytope-paper": 1.5707,
}


@pytest.mark.slow
def test_paper_table2_job(tmp_path: Path) -> None:
    spec = load_spec(JOB)
    # a = V_rop K_dls at 200 ft/h and 8 deg/100ft: 4.6542e-3 rad/min, the paper rounds its
    # conversions to 4.6533e-3 (0.02 %); the quadratic β̄ depends on a only through the
    # damping k_pa√a/(2√k_ia), which moves by 0.01 %, far inside the 2e-4 rad tolerance below
    assert spec.nominal["rop"] * spec.nominal["kdls"] == pytest.approx(4.6533e-3, rel=3e-4)
    out = write_certificate(run_local(spec), tmp_path / "t2", job_id="t2")
    lmi = read_certificate(out).lmi_df.set_index("notion")
    for notion, beta in PAPER.items():
        assert lmi.loc[notion, "status"] == "certified"
        assert lmi.loc[notion, "beta_max_rad"] == pytest.approx(beta, abs=2e-4), notion
    # the valid (all-pairs) form of Theorem 3 certifies far less than the printed one
    assert lmi.loc["rate-polytope", "beta_max_rad"] < 1.3
    # pdl-affine is never below the quadratic bound
    assert lmi.loc["pdl-affine", "beta_max_rad"] >= PAPER["quadratic-polytope"] - 2e-4
    assert lmi.loc["quadratic-polytope", "p_bar"] == pytest.approx(1.2041, abs=2e-4)
