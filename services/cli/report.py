"""``bpicert report DIR`` and ``bpicert verify DIR --baseline BASE``.

Only click at import time; numpy, pandas, matplotlib and rich load inside the commands.
Exit codes of ``verify``: 0 nothing regressed, 1 regressions (listed), 2 unusable input
(any BpicertError, printed in one line by :func:`bpicert.services.cli.main`).
"""

from __future__ import annotations

from pathlib import Path

import click

__all__ = ["report", "verify"]


def _num(x: float | None, digits: int = 4, *, unit: str = "") -> str:
    """A number with its unit; "—" when there is none."""
    import math

    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    # a no-break space: a wrapped cell keeps the number and its unit together
    return f"{x:.{digits}g}" + (f"\u00a0{unit}" if unit else "")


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

    from bpicert.shared.files import check_output_dir
    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.report.summary import _fmt_extent, make_report, summarize

    data = read_certificate(directory)
    _legacy_note(data)
    console = Console()
    if no_figures or html:
        summary, rep = summarize(data), None
    else:
        target = check_output_dir("--out" if out is not None else "DIRECTORY", out or directory)
        rep = make_report(data, target)
        summary = rep.summary
    spec = data.spec
    axes = [a for a, _ in spec.regions]
    t = Table(
        title=f"{spec.name}: verdicts per cell ({spec.n_cells} cells, "
        f"{spec.samples_per_cell} samples each, ε={spec.certify.epsilon:g}, "
        f"δ={spec.certify.delta:g})"
        if not spec.refine.levels
        else f"{spec.name}: verdicts per leaf ({spec.n_cells} grid cells refined up to "
        f"{spec.refine.levels} levels, ε={spec.certify.epsilon:g}, δ={spec.certify.delta:g} "
        "for the whole certificate)"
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
    agree = summary["fidelity"]
    if agree["controllers"]:
        from bpicert.shared.report.summary import describe_bounds

        for c in agree["controllers"]:
            console.print(f"HFM vs LFM, {c['controller']}: {c['differ']} of {c['compared']} "
                          "cells have different verdicts")  # fmt: skip
        if agree["cells"]:
            ft = Table(title="cells where the HFM and LFM verdicts differ")
            for col in ("ctrl", "cell", "box", "LFM (k/N)", "HFM (k/N)"):
                ft.add_column(col)
            for d in agree["cells"]:
                ft.add_row(d["controller"], f"c{d['cell']:03d}", describe_bounds(d["bounds"]),
                           f"{d['lfm']} ({d['lfm_k']}/{d['n_lfm']})",
                           f"{d['hfm']} ({d['hfm_k']}/{d['n_hfm']})")  # fmt: skip
            console.print(ft)
    if summary["lmi"]:
        from bpicert.shared.mc.lmicells import NOT_CERTIFICATES

        lt = Table(title="LMI bounds (per cell: the worst over each notion's corners)")
        lt.add_column("notion", no_wrap=True)
        for col in ("ctrl", "certified", "min β̄", "θ_inc ≥", "delay margin ≥"):
            # the unit sits beside each number (a narrow terminal cuts headers, not cells)
            lt.add_column(col, justify="right")
        for r in summary["lmi"]:
            name = r["notion"] + (" (not a proof)" if r["notion"] in NOT_CERTIFICATES else "")
            lt.add_row(
                name,
                r["controller"],
                f"{r['certified']}/{r['problems']}",
                _num(r["beta_max_rad_min"], unit="rad"),
                _num(r["inclination_min_deg_max"], unit="deg"),
                _num(r.get("delay_max_min_min", float("nan")), unit="min"),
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
    default=None,
    type=click.Path(path_type=Path),
    help="The baseline certificate directory (without it: check DIRECTORY's integrity only).",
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
def verify(directory: Path, baseline: Path | None, lmi_tol: float, delay_rtol: float) -> int:
    """Check a certificate's integrity; with --baseline, also list what regressed.

    Exit 0: intact (and nothing regressed), 1: regressions (listed), 2: a certificate is
    damaged, incomplete or unreadable (one line naming the file), or bad input.
    """
    from bpicert.shared.errors import SpecError
    from bpicert.shared.files import check_input_dir
    from bpicert.shared.mc.certificate import read_certificate
    from bpicert.shared.mc.verify import compare, spec_differences

    if baseline is not None:
        check_input_dir("--baseline", baseline)
    if not lmi_tol >= 0:
        raise SpecError("--lmi-tol", lmi_tol, "a tolerance ≥ 0 in rad")
    if not 0 <= delay_rtol < 1:
        raise SpecError("--delay-rtol", delay_rtol, "a relative tolerance in [0, 1)")
    current = read_certificate(directory)
    _legacy_note(current)
    if baseline is None:
        click.echo(
            f"ok: {directory} is intact ({_integrity(current)}; {current.n_samples} samples, "
            f"{current.regions.num_rows} cells × fidelity × controller, "
            f"{current.lmi.num_rows} LMI problems; job {current.metadata.get('job_id')})"
        )
        return 0
    base = read_certificate(baseline)
    _legacy_note(base)
    differs = spec_differences(current.spec, base.spec)
    if differs:
        click.echo(
            f"spec: {directory} is not the job of {baseline} (spec sha256 "
            f"{current.spec.sha256[:12]}… now, {base.spec.sha256[:12]}… in the baseline):"
        )
        for d in differs:
            click.echo(f"  - {d}")
    problems = compare(current, base, lmi_tol=lmi_tol, delay_rtol=delay_rtol)
    if problems:
        click.echo(f"{len(problems)} regression(s) of {directory} against {baseline}:")
        for p in problems:
            click.echo(f"  - {p}")
        return 1
    n = base.regions.num_rows
    click.echo(
        f"ok: nothing regressed against {baseline} ({n} cells × fidelity × controller, "
        f"{base.lmi.num_rows} LMI problems)"
    )
    return 0


def _integrity(cert: object) -> str:
    meta = getattr(cert, "metadata", {})
    if meta.get("manifest") == "checked":
        return "every file matches its SHA-256, size and row count in manifest.json; values checked"
    return "schema 1, no manifest: values checked, bytes not checkable"


def _legacy_note(cert: object) -> None:
    meta = getattr(cert, "metadata", {})
    if meta.get("manifest") != "checked":
        click.echo(
            f"note: {getattr(cert, 'path', '')} is a schema-1 certificate without a manifest: "
            "its values are consistent, but its bytes cannot be checked (regenerate it)",
            err=True,
        )
