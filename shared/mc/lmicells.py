"""LMI problems behind each cell and the cell's deterministic LMI verdicts (docs/lmi.md §5).

A cell is LMI-certified by a notion when its whole inclination range lies inside the
β̄ that notion certifies (|π/2 − θ_inc| ≤ β̄ for every θ_inc the cell can visit, i.e.
inc0 and inc0 + step_inc) and, for delay notions, when the cell's largest delay lies
below the certified delay margin — for *every* loop of the cell, i.e. every build rate
a = V_rop·K_dls and azimuth gains k_pa·g, k_ia·g (g = gain_scale) in the cell's box.

The loop matters only through a few numbers (docs/lmi.md §5): the delay-free, rate-free
notions through r = k_pa·√(g·a)/√k_ia alone, and their β̄ grows with r (a closed form,
proven); the rate-bounded ones also through ρ = √a/√(k_ia·g); the delay margin falls with
a·g, p and k_ia and is unimodal in k_pa. So each notion is asked at the few *corners* of
the box where its bound can be smallest (:data:`SLOW`, :data:`FAST`, :data:`DELAY_CORNERS`)
and a cell's verdict is the worst over them (:func:`cell_lmi_verdict`). Delay notions are
asked for their margin over exactly the cell's β range (``beta_max`` = the cell's need).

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
from collections.abc import Sequence
from dataclasses import dataclass, replace

from bpicert.shared.mc.envelope import Cell
from bpicert.shared.mc.spec import JobSpec

__all__ = [
    "LmiProblem",
    "Corner",
    "CellGeometry",
    "CellVerdict",
    "NOT_CERTIFICATES",
    "RATE_NOTIONS",
    "LKF_NOTIONS",
    "SLOW",
    "FAST",
    "DELAY_CORNERS",
    "LKF_CORNERS",
    "UPPER",
    "notion_corners",
    "cell_problems",
    "cell_corners",
    "problem_key",
    "lmi_problems",
    "cell_geometry",
    "cell_lmi_verdict",
    "is_delay_notion",
]

NOT_CERTIFICATES = frozenset({"rate-polytope-paper", "falsify-rate"})
#: notions whose answer depends on the rate bound |β̇| ≤ a as well as on the loop
RATE_NOTIONS = frozenset({"rate-polytope", "rate-polytope-paper", "pdl-affine"})
#: delay notions whose bound is a Lyapunov–Krasovskii certificate over a polytope in p
LKF_NOTIONS = frozenset({"delay-wirtinger", "delay-jensen"})


def is_delay_notion(notion: str) -> bool:
    return notion.startswith("delay-")


@dataclass(frozen=True, slots=True)
class Corner:
    """The end ("lo" or "hi") of the cell's box each loop parameter is taken at.

    build_rate : a = V_rop·K_dls ("lo" = both at their low end); gain_scale, kpa, kia :
    the azimuth gains' factors (the loop's gains are k_pa·g and k_ia·g).
    """

    build_rate: str
    gain_scale: str
    kpa: str
    kia: str
    #: the β query widened so that p·a·g covers the cell's whole range (the LKF notions)
    spans: bool = False


#: the smallest r = k_pa·√(g·a)/√k_ia: the worst case of the quadratic notions, and of the
#: rate-bounded ones the end of the a/k_ia range where r is smallest (docs/lmi.md §5)
SLOW = Corner("lo", "lo", "lo", "hi")
#: the rate-bounded notions' other end of the a/k_ia range (largest ρ = √(a/(k_ia·g))), at
#: the smallest g and k_pa (a and k_ia move r and ρ together, §5)
FAST = Corner("hi", "lo", "lo", "lo")
#: the largest a·g and k_ia, at both ends of k_pa (the margin is unimodal in k_pa, §5)
DELAY_CORNERS = (Corner("hi", "hi", "lo", "hi"), Corner("hi", "hi", "hi", "hi"))
#: the LKF notions (delay-wirtinger, delay-jensen): their bounds are not monotone in a·g
#: (§5), so the frozen loops of the whole a·g range are one polytope, p·a·g from the
#: smallest a·g to the largest a·g times f(β_need), at each corner of the k_pa × k_ia box
LKF_CORNERS = tuple(Corner("lo", "lo", kp, ki, spans=True) for kp in ("lo", "hi")
                    for ki in ("hi", "lo"))  # fmt: skip
#: the one corner of every notion before schema 5 (read only to count old problems)
UPPER = Corner("hi", "hi", "hi", "hi")


def notion_corners(notion: str) -> tuple[Corner, ...]:
    """The corners a notion is asked at, before degenerate ones are merged."""
    if notion in LKF_NOTIONS:
        return LKF_CORNERS
    if is_delay_notion(notion):
        return DELAY_CORNERS
    if notion in RATE_NOTIONS:
        return (SLOW, FAST)
    return (SLOW,)  # quadratic-*, and falsify-rate (a search, never a certificate)


@dataclass(frozen=True, slots=True, order=True)
class LmiProblem:
    """One LMI problem: notion, controller and the loop at one corner of a cell.

    build_rate : rad/min; kpa, kia : the gains with the gain scale applied; beta_query :
    rad, the β range a delay notion is asked about (NaN for the others, which search their
    own largest β̄). A problem is a loop, not a corner: cells (or corners) that meet at one
    loop share it.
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
    """A cell's inclination range and β need (rad), largest delay (min) and the box of its
    loop parameters: build rate (rad/min), gain scale, k_pa, k_ia (1/min), each (lo, hi)."""

    inc_lo: float
    inc_hi: float
    beta_need: float
    delay_hi: float
    build_rate: tuple[float, float]
    gain_scale: tuple[float, float]
    kpa: tuple[float, float]
    kia: tuple[float, float]

    @property
    def build_rate_hi(self) -> float:
        return self.build_rate[1]

    def loop_at(self, corner: Corner) -> tuple[float, float, float]:
        """(a, k_pa·g, k_ia·g) at ``corner``."""

        def end(box: tuple[float, float], which: str) -> float:
            return box[0] if which == "lo" else box[1]

        g = end(self.gain_scale, corner.gain_scale)
        return (end(self.build_rate, corner.build_rate), end(self.kpa, corner.kpa) * g,
                end(self.kia, corner.kia) * g)  # fmt: skip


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
    kdls = _range(spec, cell, "kdls")
    if spec.delay_sampled:
        delay_hi = _range(spec, cell, "delay")[1]
    else:
        # the largest delay at the slowest ROP, the smallest margin at the fastest: both
        # worst cases together, which over-covers a cell spanning a range of ROP
        delay_hi = _range(spec, cell, "sensor_offset")[1] / rop[0]
    return CellGeometry(
        inc_lo=inc_lo,
        inc_hi=inc_hi,
        beta_need=beta_need,
        delay_hi=delay_hi,
        build_rate=(rop[0] * kdls[0], rop[1] * kdls[1]),
        gain_scale=_range(spec, cell, "gain_scale"),
        kpa=_range(spec, cell, "kpa"),
        kia=_range(spec, cell, "kia"),
    )


def _r12(x: float) -> float:
    # 12 significant digits: cells that share a corner share one problem
    return float(f"{x:.12g}")


def cell_problems(
    spec: JobSpec,
    cell: Cell,
    controller: str,
    notion: str,
    corners: tuple[Corner, ...] | None = None,
) -> tuple[LmiProblem, ...]:
    """The problems of one notion at the cell's corners (:func:`cell_corners` without the
    corners)."""
    return tuple(p for _, p in cell_corners(spec, cell, controller, notion, corners))


def cell_corners(
    spec: JobSpec,
    cell: Cell,
    controller: str,
    notion: str,
    corners: tuple[Corner, ...] | None = None,
) -> tuple[tuple[Corner, LmiProblem], ...]:
    """The (corner, problem) pairs of one notion at the cell's corners, in
    :func:`notion_corners` order (or at ``corners`` when given); corners that give the
    same loop (a parameter that does not vary in the cell) are one, the first kept.

    A k_ia range reaching 0 holds a loop without integral action (A(p) singular), outside
    the scaling the corners rest on; its k_ia = 0 corners are added, and never certify.
    """
    geo = cell_geometry(spec, cell)
    corners = list(notion_corners(notion) if corners is None else corners)
    if geo.kia[0] == 0.0:
        corners += [replace(c, kia="lo") for c in corners]
    out: list[tuple[Corner, LmiProblem]] = []
    seen: set[tuple[float, ...]] = set()
    for corner in corners:
        beta_query = math.nan
        if corner.spans:
            beta_query = _spanning_beta(geo, controller, spec.compensator_terms)
        elif is_delay_notion(notion):
            beta_query = _r12(geo.beta_need)
        a, kpa, kia = (_r12(x) for x in geo.loop_at(corner))
        key = (a, kpa, kia, -1.0 if math.isnan(beta_query) else beta_query)
        if key in seen:
            continue
        seen.add(key)
        problem = LmiProblem(notion, controller, a, kpa, kia, spec.compensator_terms, beta_query)
        out.append((corner, problem))
    return tuple(out)


def _spanning_beta(geo: CellGeometry, controller: str, compensator_terms: int) -> float:
    """β' with f(β') = f(β_need)·(a·g)_hi/(a·g)_lo, rounded up to 12 digits (rad).

    The frozen delayed loop depends on a, g and p only through q = a·g·p (docs/lmi.md §5):
    at the smallest a·g, p ∈ [1, f(β')] is q over the whole cell."""
    from scipy.optimize import brentq

    from bpicert.shared.model.series import lpv_parameter

    ratio = (geo.build_rate[1] * geo.gain_scale[1]) / (geo.build_rate[0] * geo.gain_scale[0])
    if ratio <= 1.0:
        return _r12(geo.beta_need)
    target = float(lpv_parameter(geo.beta_need, controller, compensator_terms)) * ratio

    def f(b: float) -> float:
        return float(lpv_parameter(b, controller, compensator_terms)) - target

    top = math.nextafter(0.5 * math.pi, 0.0)
    beta = brentq(f, geo.beta_need, top, xtol=1e-15, rtol=4 * 2.0**-52)
    up = float(f"{beta:.12g}")
    if up < beta:  # never a smaller range than the cell's: one unit of the 12th digit up
        up = float(f"{up + 10.0 ** (math.floor(math.log10(up)) - 11):.12g}")
    return min(up, top)


def problem_key(p: LmiProblem) -> tuple:
    """The sort key of problems (NaN β queries first)."""
    return (p.notion, p.controller, p.build_rate, p.kpa, p.kia, p.compensator_terms,
            -1.0 if math.isnan(p.beta_query) else p.beta_query)  # fmt: skip


def lmi_problems(spec: JobSpec, cells: list[Cell]) -> list[LmiProblem]:
    """Every distinct LMI problem of the job, sorted (deterministic)."""
    probs = {
        p
        for cell in cells
        for ctrl in spec.controller
        for notion in spec.lmi.notions
        for p in cell_problems(spec, cell, ctrl, notion)
    }
    return sorted(probs, key=problem_key)


@dataclass(frozen=True, slots=True)
class CellVerdict:
    """One notion's verdict for one cell, the worst over the cell's corners.

    certified : every corner certified and covers the cell's need; beta_max_rad : the
    smallest certified β̄ over the corners (NaN when one has none); delay_max_min : the
    smallest certified delay margin (NaN when one has none, or not a delay notion);
    binding : index of the corner that decides: the first that fails, else the one with
    the smallest bound.
    """

    certified: bool
    beta_max_rad: float
    delay_max_min: float
    binding: int


def _value(row: dict, key: str) -> float:
    v = row.get(key)
    return math.nan if v is None else float(v)


def _worst(values: list[float]) -> float:
    return math.nan if any(math.isnan(v) for v in values) else min(values)


def cell_lmi_verdict(geo: CellGeometry, notion: str, rows: Sequence[dict]) -> CellVerdict:
    """The verdict of one notion for one cell from the answers at its corners.

    ``rows`` : the lmi rows of :func:`cell_problems` (same order), as dicts.
    """
    if not rows:
        raise ValueError(f"{notion}: a cell has at least one corner")
    betas = [_value(r, "beta_max_rad") for r in rows]
    delays = [_value(r, "delay_max_min") for r in rows]
    oks = []
    for r, beta, delay in zip(rows, betas, delays, strict=True):
        ok = r.get("status") == "certified"
        if is_delay_notion(notion):
            ok = ok and delay > geo.delay_hi
            if not math.isnan(beta):
                ok = ok and geo.beta_need <= beta * (1 + 1e-9)
        else:
            ok = ok and geo.beta_need <= beta * (1 + 1e-9)  # problems store 12 digits
        oks.append(bool(ok))
    if not all(oks):
        binding = oks.index(False)
    else:
        bound = delays if is_delay_notion(notion) else betas
        binding = min(range(len(rows)), key=lambda i: (bound[i], i))
    delay = _worst(delays) if is_delay_notion(notion) else math.nan
    return CellVerdict(all(oks), _worst(betas), delay, binding)
