"""``bpicert report DIR`` and ``bpicert verify DIR --baseline BASE``.

Only click at import time; numpy, pandas, matplotlib and rich load inside the commands.
Exit codes of ``verify``: 0 nothing regressed, 1 regressions (listed), 2 unusable input
(any BpicertError, printed in one line by :func:`bpicert.services.cli.main`).
"""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["report", "verify"]


def _num(x: float, digits: int = 4) -> str:
    import math

    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}g}"


@click.command("report")
@click.argument("directory", type=click.Path(path_type=Path))
@click.option(
    "--out",
    type=click.Path(path_type=Path),
    default=None,
    help="Where to write the PNGs and summary.md (default: DIRECTORY).",
)
@click.option("--no-figures", is_flag=True, help="Only print the terminal summary.")
@click.option(
    "--html",
    is_flag=True,
    help="Write one self-contained interactive report.html instead of the PNGs (docs/report.md).",
)
def report(directory: Path, out: Path | None, no_figures: bool, html: bool) -> int:
    """Summarise a certificate: verdict table, LMI bounds, PNG maps, summary.md."""
    from rich.console import Console
    from rich.table import Table

    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.report.summary import _fmt_extent, make_report, summarize

    data = read_certificate(directory)
    console = Console()
    if no_figures or html:
        summary, rep = summarize(data), None
    else:
        rep = make_report(data, out or directory)
        summary = rep.summary
    spec = data.spec
    axes = [a for a, _ in spec.regions]
    t = Table(
        title=f"{spec.name}: verdicts per cell ({spec.n_cells} cells, "
        f"{spec.samples_per_cell} samples each, ε={spec.certify.epsilon:g}, "
        f"δ={spec.certify.delta:g})"
    )
    for col in ("fidelity", "ctrl", "certified", "violated", "inconcl.", "LMI"):
        t.add_column(col, justify="left" if col in ("fidelity", "ctrl") else "right")
    t.add_column("certified cells", ratio=1)
    for c, e in zip(summary["counts"], summary["extents"], strict=True):
        t.add_row(
            c["fidelity"],
            c["controller"],
            f"[green]{c['certified']}",
            f"[red]{c['violated']}",
            str(c["inconclusive"]),
            str(c["lmi_certified"]),
            _fmt_extent(e, axes),
        )
    console.print(t)
    if summary["lmi"]:
        from bpicert.shared.mc.lmicells import NOT_CERTIFICATES

        lt = Table(title="LMI bounds (each cell checked at its worst corner)")
        lt.add_column("notion", no_wrap=True)
        for col in ("ctrl", "certified", "min β̄ [rad]", "θ_inc ≥ [deg]", "delay margin ≥ [min]"):
            lt.add_column(col, justify="right")
        for r in summary["lmi"]:
            name = r["notion"] + (" (not a proof)" if r["notion"] in NOT_CERTIFICATES else "")
            lt.add_row(
                name,
                r["controller"],
                f"{r['certified']}/{r['problems']}",
                _num(r["beta_max_rad_min"]),
                _num(r["inclination_min_deg_max"]),
                _num(r.get("delay_max_min_min", float("nan"))),
            )
        console.print(lt)
    if rep is not None:
        for p in rep.figures:
            console.print(f"wrote {p}")
        console.print(f"wrote {rep.markdown}")
        for n in rep.notes:
            console.print(f"note: {n}")
    if html:
        from bpicert.shared.report.html import write_html_report

        console.print(f"wrote {write_html_report(data, out or directory)}")
    return 0


@click.command("verify")
@click.argument("directory", type=click.Path(path_type=Path))
@click.option(
    "--baseline",
    required=True,
    type=click.Path(path_type=Path),
    help="The baseline certificate directory.",
)
@click.option(
    "--lmi-tol",
    default=1e-3,
    show_default=True,
    type=float,
    help="Allowed drop of an LMI β̄ bound, rad.",
)
@click.option(
    "--delay-rtol",
    default=1e-3,
    show_default=True,
    type=float,
    help="Allowed relative drop of a certified delay margin.",
)
def verify(directory: Path, baseline: Path, lmi_tol: float, delay_rtol: float) -> int:
    """Exit 0 when nothing regressed against BASELINE, 1 with the list of regressions."""
    from bpicert.shared.errors import SpecError
    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.mc.verify import compare

    if not lmi_tol >= 0:
        raise SpecError("--lmi-tol", lmi_tol, "a tolerance ≥ 0 in rad")
    if not 0 <= delay_rtol < 1:
        raise SpecError("--delay-rtol", delay_rtol, "a relative tolerance in [0, 1)")
    current = read_certificate(directory)
    base = read_certificate(baseline)
    problems = compare(current, base, lmi_tol=lmi_tol, delay_rtol=delay_rtol)
    if problems:
        click.echo(f"{len(problems)} regression(s) of {directory} against {baseline}:")
        for p in problems:
            click.echo(f"  - {p}")
        return 1
    n = len(base.regions)
    click.echo(
        f"ok: nothing regressed against {baseline} ({n} cells, {len(base.lmi)} LMI problems)"
    )
    return 0
