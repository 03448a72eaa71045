"""``bpicert models``: plant-model experiments; ``compare`` is E1 (bilinear vs nonlinear)."""

from __future__ import annotations

from typing import Any

import click


@click.group("models")
def models() -> None:
    """Plant-model experiments (docs/model.md §2)."""


def _terms(_ctx: Any, _param: Any, value: str) -> tuple[int, ...]:
    try:
        terms = tuple(int(x) for x in value.split(",") if x.strip())
    except ValueError:
        raise click.BadParameter(f"{value!r}: a comma-separated list of integers >= 1") from None
    if not terms or min(terms) < 1:
        raise click.BadParameter(f"{value!r}: a comma-separated list of integers >= 1")
    return terms


@models.command("compare")
@click.option("--json", "as_json", is_flag=True, help="print a JSON list instead of a table")
@click.option("--plot", default=None, type=click.Path(dir_okay=False),
              help="write the azimuth and error-vs-N figure (PNG)")  # fmt: skip
@click.option("--terms", default="1,2,3,4,6,8,10,18", show_default=True, callback=_terms,
              help="bilinear series terms N to compare")  # fmt: skip
def compare(as_json: bool, plot: str | None, terms: tuple[int, ...]) -> None:
    """E1 (paper Table 1, Figs. 3–4): open-loop azimuth of the linear and bilinear models
    against the nonlinear model, V_rop = 100 ft/h, K_dls = 10°/100 ft, θ_inc(0) = 2.5 rad,
    U_inc = U_azi = 0.5, 100 min. The error is √∫(θ_NL − θ)² dt (rad·√min)."""
    import json

    from bpicert.shared.experiments import e1_trajectories, l2_error
    from bpicert.shared.files import atomic_files, check_output_file

    target = check_output_file("--plot", plot) if plot else None
    t, traj = e1_trajectories(terms)
    ref = traj["nonlinear"]
    rows = [
        {
            "model": name,
            "l2_error_rad_sqrt_min": l2_error(t, ref, azi),
            "max_error_rad": float(abs(ref - azi).max()),
        }
        for name, azi in traj.items()
        if name != "nonlinear"
    ]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
    else:
        click.echo(f"{'model':16s} {'L2 error (rad·√min)':>20s} {'max error (rad)':>16s}")
        for r in rows:
            l2, peak = r["l2_error_rad_sqrt_min"], r["max_error_rad"]
            click.echo(f"{r['model']:16s} {l2:20.6e} {peak:16.6e}")
    if target is not None:
        from bpicert.shared.report.figures import plot_e1

        with atomic_files([target]) as (tmp,):
            plot_e1(t, traj, [(r["model"], r["l2_error_rad_sqrt_min"]) for r in rows], tmp)
        if not as_json:
            click.echo(f"plot: {plot}")
