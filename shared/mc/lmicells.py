"""LMI problems behind each cell and the cell's deterministic LMI verdicts (docs/lmi.md §5).

A cell is LMI-certified by a notion when its whole inclination range lies inside the
β̄ that notion certifies (|π/2 − θ_inc| ≤ β̄ for every θ_inc the cell can visit, i.e.
inc0 and inc0 + step_inc) and, for delay notions, when the cell's largest delay lies
below the certified delay margin.

Each cell is certified at its *upper corner*: the largest build rate a = V_rop·K_dls and
the largest azimuth gains (k_pa, k_ia times gain_scale) the cell allows. That is the worst
case for the delay notions (the margin falls with a, the gains and p). It is not for the
delay-free ones: their β̄ depends on the loop through ζ = k_pa√a/(2√k_ia) and grows with a
and gain_scale, so their per-notion verdicts are optimistic for cells spanning a range of
those (docs/lmi.md §5, an open limitation). Delay notions are asked for their margin over
exactly the cell's β range (``beta_max`` = the cell's need).

The aggregate ``lmi_certified`` of a cell is true when some notion that proves
stability of the cell's loop certifies it: a delay notion, or a delay-free notion when
the cell has no delay at all (a delay-free certificate says nothing about a delayed
loop). ``rate-polytope-paper`` (eq. 59 as printed certifies one rate profile only,
docs/lmi.md) and ``falsify-rate`` (a search for instability) never count. Note that
``delay-margin`` is exact for the *frozen* loop at every p of the range, not for p varying
in time; the per-notion columns keep each notion's own answer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bpicert.shared.mc.envelope import Cell
from bpicert.shared.mc.spec import JobSpec

__all__ = [
    "LmiProblem",
    "NOT_CERTIFICATES",
    "cell_problem",
    "lmi_problems",
    "cell_geometry",
    "cell_lmi_verdict",
    "is_delay_notion",
]

NOT_CERTIFICATES = frozenset({"rate-polytope-paper", "falsify-rate"})


def is_delay_notion(notion: str) -> bool:
    return notion.startswith("delay-")


@dataclass(frozen=True, slots=True, order=True)
class LmiProblem:
    """One LMI problem: notion, controller and the loop at a cell's worst corner.

    build_rate : rad/min; beta_query : rad, the β range a delay notion is asked about
    (NaN for the others, which search their own largest β̄).
    """

    notion: str
    controller: str
    build_rate: float
    kpa: float
    kia: float
    compensator_terms: int
    beta_query: float


@dataclass(frozen=True, slots=True)
class CellGeometry:
    """A cell's worst corner and ranges: inclination (rad), β need (rad), delay (min)."""

    inc_lo: float
    inc_hi: float
    beta_need: float
    delay_hi: float
    build_rate_hi: float
    kpa_hi: float
    kia_hi: float


def _range(spec: JobSpec, cell: Cell, name: str) -> tuple[float, float]:
    box = cell.box(name)
    if box is not None:
        return box
    d = spec.distribution(name)
    return d.lo, d.hi


def cell_geometry(spec: JobSpec, cell: Cell) -> CellGeometry:
    inc0 = _range(spec, cell, "inc0")
    step = _range(spec, cell, "step_inc")
    inc_lo = min(inc0[0], inc0[0] + step[0])
    inc_hi = max(inc0[1], inc0[1] + step[1])
    half = 0.5 * math.pi
    beta_need = max(abs(half - inc_lo), abs(inc_hi - half))  # |β| is largest at an end
    rop = _range(spec, cell, "rop")
    if spec.delay_sampled:
        delay_hi = _range(spec, cell, "delay")[1]
    else:
        delay_hi = _range(spec, cell, "sensor_offset")[1] / rop[0]
    g = _range(spec, cell, "gain_scale")[1]
    return CellGeometry(
        inc_lo=inc_lo,
        inc_hi=inc_hi,
        beta_need=beta_need,
        delay_hi=delay_hi,
        build_rate_hi=rop[1] * _range(spec, cell, "kdls")[1],
        kpa_hi=_range(spec, cell, "kpa")[1] * g,
        kia_hi=_range(spec, cell, "kia")[1] * g,
    )


def cell_problem(spec: JobSpec, cell: Cell, controller: str, notion: str) -> LmiProblem:
    geo = cell_geometry(spec, cell)
    # rounding to 12 significant digits lets cells that share a corner share one problem
    r = float(f"{geo.build_rate_hi:.12g}")
    return LmiProblem(
        notion=notion,
        controller=controller,
        build_rate=r,
        kpa=float(f"{geo.kpa_hi:.12g}"),
        kia=float(f"{geo.kia_hi:.12g}"),
        compensator_terms=spec.compensator_terms,
        beta_query=float(f"{geo.beta_need:.12g}") if is_delay_notion(notion) else math.nan,
    )


def lmi_problems(spec: JobSpec, cells: list[Cell]) -> list[LmiProblem]:
    """Every distinct LMI problem of the job, sorted (deterministic)."""
    probs = {
        cell_problem(spec, cell, ctrl, notion)
        for cell in cells
        for ctrl in spec.controller
        for notion in spec.lmi.notions
    }

    def key(p: LmiProblem) -> tuple:
        return (p.notion, p.controller, p.build_rate, p.kpa, p.kia, p.compensator_terms,
                -1.0 if math.isnan(p.beta_query) else p.beta_query)  # fmt: skip

    return sorted(probs, key=key)


def cell_lmi_verdict(geo: CellGeometry, notion: str, row: dict) -> tuple[bool, float, float]:
    """(certified, β̄ rad, delay margin min) of one notion's answer for one cell."""
    beta = row.get("beta_max_rad")
    beta = math.nan if beta is None else float(beta)
    delay = row.get("delay_max_min")
    delay = math.nan if delay is None else float(delay)
    ok = row.get("status") == "certified"
    if is_delay_notion(notion):
        ok = ok and delay > geo.delay_hi
        if not math.isnan(beta):
            ok = ok and geo.beta_need <= beta * (1 + 1e-9)
    else:
        ok = ok and geo.beta_need <= beta * (1 + 1e-9)  # problems store 12 digits
    return bool(ok), beta, delay
