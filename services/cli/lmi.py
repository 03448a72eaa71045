"""``bpicert lmi``: LMI stability certificates of the azimuth loop (paper Table 2 and beyond)."""

from __future__ import annotations

import json
import math
from typing import Any

import click

from bpicert.shared import paper


def _loop_from_flags(rop: str | None, kdls: str | None, build_rate: str | None, kpa: float,
                     kia: float, controller: str, terms: int) -> Any:
    from bpicert.shared.errors import SpecError
    from bpicert.shared.lmi import AzimuthLoop
    from bpicert.shared.units import parse_quantity

    if build_rate is not None and (rop is not None or kdls is not None):
        raise SpecError("--build-rate", build_rate, "give either --build-rate or --rop with --kdls")
    if build_rate is not None:
        a = parse_quantity(build_rate, "angular_rate", field="--build-rate")
    elif rop is not None or kdls is not None:
        if rop is None or kdls is None:
            missing = "--rop" if rop is None else "--kdls"
            raise SpecError(missing, None, "--rop and --kdls must be given together")
        a = (parse_quantity(rop, "speed", field="--rop")
             * parse_quantity(kdls, "curvature", field="--kdls"))
    else:
        a = paper.TABLE2_BUILD_RATE
    return AzimuthLoop(build_rate=a, kpa=kpa, kia=kia, controller=controller,
                       compensator_terms=terms).validate()


def _run_all(loop: Any, names: list[str], beta_max: float | None) -> list[dict[str, Any]]:
    from bpicert.shared.lmi import certify

    rows: list[dict[str, Any]] = []
    cache: dict[str, Any] = {}

    def run(name: str, **opts: Any) -> Any:
        if name not in cache:
            cache[name] = certify(name, loop, **opts)
        return cache[name]

    delay_beta: float | None = beta_max
    for name in names:
        row: dict[str, Any] = {"notion": name}
        if name.startswith("delay-"):
            if delay_beta is None:
                q = run("quadratic-polytope")
                delay_beta = q.beta_max_rad if math.isfinite(q.beta_max_rad) else 0.0
            res = certify(name, loop, beta_max=delay_beta)
        elif beta_max is not None:
            res = certify(name, loop, beta_max=beta_max)
        else:
            res = run(name)
        row.update(
            status=res.status.value,
            beta_max_rad=_finite(res.beta_max_rad),
            inclination_min_deg=_finite(res.inclination_min_deg),
            p_bar=_finite(res.p_bar),
            solve_time_s=res.stats.solve_time_s,
            n_solves=res.stats.n_solves,
            message=res.message,
        )
        for key in ("xi", "delay_max_min", "beta_unstable_rad"):
            if key in res.extra:
                row[key] = _finite(res.extra[key])
        if name.startswith("delay-"):
            row.setdefault("delay_max_min", None)
            row["delay_beta_bar_rad"] = delay_beta
        if name == "falsify-rate":
            row.setdefault("beta_unstable_rad", None)
        rows.append(row)
    return rows


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _fmt(value: Any, spec: str) -> str:
    return "—" if value is None else format(value, spec)


def _table(loop: Any, rows: list[dict[str, Any]], incl: list[Any]) -> str:
    lines = [
        f"azimuth loop: a = {loop.build_rate:.6g} rad/min, k_pa = {loop.kpa:g}, "
        f"k_ia = {loop.kia:g}, controller = {loop.controller}"
        + (f" (N_c = {loop.compensator_terms})" if loop.controller == "bpi" else ""),
        "",
        f"{'notion':<20} {'status':<14} {'β̄_max rad':>10} {'θ_inc min °':>11} "
        f"{'p̄':>10} {'time s':>8}  notes",
    ]
    lines.append("-" * len(lines[-1]))
    for r in rows:
        notes = []
        if r.get("xi") is not None:
            notes.append(f"ξ = {r['xi']:.4g} /min")
        if "delay_max_min" in r:
            notes.append(f"delay_max = {_fmt(r['delay_max_min'], '.4g')} min over β ≤ "
                         f"{_fmt(r.get('delay_beta_bar_rad'), '.4f')}")
        if "beta_unstable_rad" in r:
            notes.append(f"unstable at β = {_fmt(r['beta_unstable_rad'], '.4f')}")
        if r.get("message"):
            notes.append(r["message"])
        lines.append(
            f"{r['notion']:<20} {r['status']:<14} {_fmt(r.get('beta_max_rad'), '.4f'):>10} "
            f"{_fmt(r.get('inclination_min_deg'), '.2f'):>11} {_fmt(r.get('p_bar'), '.5g'):>10} "
            f"{_fmt(r.get('solve_time_s'), '.3f'):>8}  {'; '.join(notes)}"
        )
    lines.append("")
    for c in incl:
        lines.append(
            f"inclination loop (gains on errors in {c.gain_reading}): "
            f"{'exponentially stable' if c.exponentially_stable else 'NOT stable'}, "
            f"eigenvalues {c.eigenvalues[0]:.4g}, {c.eigenvalues[1]:.4g} 1/min, "
            f"Lyapunov certificate {'checked' if c.certified else 'NOT confirmed'}"
        )
    return "\n".join(lines)


@click.command("lmi")
@click.option("--rop", help='Rate of penetration, e.g. "200 ft/h" (with --kdls).')
@click.option("--kdls", help='Curvature capability, e.g. "8 deg/100ft" (with --rop).')
@click.option("--build-rate", help='Build rate a directly, e.g. "4.6533e-3 rad/min" '
              "(default: the paper's Table 2 value).")
@click.option("--kpa", type=float, default=paper.GAINS["kpa"], show_default=True,
              help="Azimuth proportional gain, > 0.")
@click.option("--kia", type=float, default=paper.GAINS["kia"], show_default=True,
              help="Azimuth integral gain, 1/min, > 0.")
@click.option("--kpi", type=float, default=paper.GAINS["kpi"], show_default=True,
              help="Inclination proportional gain (inclination-loop check), > 0.")
@click.option("--kii", type=float, default=paper.GAINS["kii"], show_default=True,
              help="Inclination integral gain, 1/min (inclination-loop check), > 0.")
@click.option("--controller", type=click.Choice(["bpi", "pi"]), default="bpi", show_default=True)
@click.option("--compensator-terms", type=int, default=3, show_default=True,
              help="BPI compensator order N_c.")
@click.option("--notion", "notions", multiple=True,
              help="Notion name (repeatable) or 'all' (default).")
@click.option("--beta-max", help='Upper bound for β̄, e.g. "1.2 rad"; for the delay notions the '
              "β̄ to certify over (default: the quadratic-polytope bound).")
@click.option("--json", "as_json", is_flag=True, help="Print a JSON list instead of a table.")
def lmi(rop: str | None, kdls: str | None, build_rate: str | None, kpa: float, kia: float,
        kpi: float, kii: float, controller: str, compensator_terms: int,
        notions: tuple[str, ...], beta_max: str | None, as_json: bool) -> None:
    """LMI stability certificates (paper Table 2, the valid rate-bounded test, delay notions)."""
    from bpicert.shared.errors import SpecError
    from bpicert.shared.lmi import inclination_loop_check, notion_names
    from bpicert.shared.units import parse_quantity

    for flag, gain in (("--kpa", kpa), ("--kia", kia), ("--kpi", kpi), ("--kii", kii)):
        if not (math.isfinite(gain) and gain > 0):
            raise SpecError(
                flag,
                gain,
                "a finite gain > 0: with a zero proportional or integral gain the loop's "
                "closed-loop matrix has an eigenvalue on the imaginary axis, which no "
                "stability certificate can prove stable (negative gains destabilise it)",
            )
    loop = _loop_from_flags(rop, kdls, build_rate, kpa, kia, controller, compensator_terms)
    names = notion_names() if not notions or "all" in notions else list(notions)
    for name in names:
        if name not in notion_names():
            raise SpecError("--notion", name, "one of " + ", ".join(notion_names()) + ", all")
    beta = parse_quantity(beta_max, "angle", field="--beta-max") if beta_max else None
    if beta is not None and not (0 <= beta < 0.5 * math.pi):
        raise SpecError("--beta-max", beta_max, "an angle in [0, 90) deg")
    rows = _run_all(loop, names, beta)
    incl = [inclination_loop_check(loop.build_rate, kpi, kii, reading)
            for reading in ("rad", "deg")]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
    else:
        click.echo(_table(loop, rows, incl))
