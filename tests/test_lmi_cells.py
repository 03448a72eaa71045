"""Where a cell's LMI verdicts are asked (docs/lmi.md §5): the scaling facts behind each
notion's worst corners, and the verdicts of cells spanning a range of build rates and gains.

Independent sources: the Shorten–Narendra criterion (two Hurwitz 2×2 matrices have a common
quadratic Lyapunov function iff A₁A₂ and A₁A₂⁻¹ have no negative real eigenvalue), evaluated
here with numpy eigenvalues, which gives the quadratic bound in closed form
f(β̄) = 1/(1 − r)², r = k_pa·√a/√k_ia; f written out here (sec β and its truncated Taylor
series); python-control's ``margin`` (a test-only oracle) for the frozen loop's delay margin
at points inside a cell.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.optimize import brentq

from bpicert.services.cli import main
from bpicert.shared.errors import IntegrityError
from bpicert.shared.lmi.delay_margin import delay_margin
from bpicert.shared.lmi.pdl import pdl_affine
from bpicert.shared.lmi.quadratic import quadratic_affine, quadratic_grid, quadratic_polytope
from bpicert.shared.lmi.rate import rate_polytope, rate_polytope_paper
from bpicert.shared.lmi.result import AzimuthLoop, LmiStatus
from bpicert.shared.lmi.wirtinger import delay_jensen, delay_wirtinger
from bpicert.shared.mc import work
from bpicert.shared.mc.certificate import read_certificate
from bpicert.shared.mc.consistency import check_certificate
from bpicert.shared.mc.lmicells import (
    DELAY_CORNERS,
    FAST,
    SLOW,
    UPPER,
    cell_corners,
    cell_geometry,
    cell_lmi_verdict,
    cell_problems,
)
from bpicert.shared.mc.pipeline import run_local
from bpicert.shared.mc.spec import parse_spec

TOL = 1e-4  # the β̄ lattice
KPA, KIA = 0.13, 0.01  # the printed gains


def f_of_beta(beta: float, controller: str) -> float:
    """p = f(β) written out: sec β (PI), sec β / (1 + β²/2 + 5β⁴/24) (BPI, N_c = 3)."""
    sec = 1.0 / math.cos(beta)
    if controller == "pi":
        return sec
    return sec / (1.0 + beta**2 / 2.0 + 5.0 * beta**4 / 24.0)


def r_of(loop: AzimuthLoop) -> float:
    return loop.kpa * math.sqrt(loop.build_rate) / math.sqrt(loop.kia)


def closed_form_beta(r: float, controller: str) -> float:
    """Largest β̄ with a common quadratic Lyapunov function: f(β̄) < 1/(1 − r)² (π/2 for
    r ≥ 1)."""
    if r >= 1.0:
        return 0.5 * math.pi
    p_star = 1.0 / (1.0 - r) ** 2
    return brentq(lambda b: f_of_beta(b, controller) - p_star, 0.0, 0.5 * math.pi - 1e-12)


def loop_with(r: float, rho: float, controller: str = "bpi") -> AzimuthLoop:
    """A loop with r = k_pa√a/√k_ia and ρ = √a/√k_ia: a = ρ², k_pa = r/ρ, k_ia = 1."""
    return AzimuthLoop(build_rate=rho**2, kpa=r / rho, kia=1.0, controller=controller)


def beta_bar(fn: Callable[..., object], loop: AzimuthLoop) -> float:
    res = fn(loop, tol=TOL)
    assert res.status is LmiStatus.CERTIFIED, (fn, loop, res.status)
    return float(res.beta_max_rad)


# -- the quadratic notions: a function of r alone, in closed form -----------------------------


@pytest.mark.parametrize("controller", ["bpi", "pi"])
def test_shorten_narendra_gives_the_closed_form(controller: str) -> None:
    """In scaled coordinates A(p) = [[0, −1], [p, −rp]]: A(1)A(p)⁻¹ = diag(1, 1/p) is never a
    problem, and A(1)A(p) has a negative real eigenvalue exactly when 1 − 1/√p ≥ r."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        r = float(rng.uniform(0.01, 1.5))
        p = float(np.exp(rng.uniform(0.0, 8.0)))
        if abs((1 - 1 / math.sqrt(p)) - r) < 1e-6:
            continue
        a1 = np.array([[0.0, -1.0], [1.0, -r]])
        ap = np.array([[0.0, -1.0], [p, -r * p]])
        bad = [
            np.any((np.abs(ev.imag) < 1e-12) & (ev.real < 0))
            for ev in (np.linalg.eigvals(a1 @ ap), np.linalg.eigvals(a1 @ np.linalg.inv(ap)))
        ]
        assert (not any(bad)) == (1 - 1 / math.sqrt(p) < r), (r, p)
    # the paper's point: f(β̄) = 1/(1 − r)² is Table 2's 1.1464
    paper = AzimuthLoop(build_rate=4.6533e-3, kpa=KPA, kia=KIA)
    if controller == "bpi":
        assert closed_form_beta(r_of(paper), "bpi") == pytest.approx(1.14642, abs=1e-5)


@pytest.mark.parametrize(("a", "expected"), [(1e-3, 1.0077), (4.6533e-3, 1.1464), (1e-2, 1.2209)])
def test_quadratic_bound_grows_with_the_build_rate(a: float, expected: float) -> None:
    """The reviewer's numbers: the slow corner is the pessimistic one."""
    loop = AzimuthLoop(build_rate=a, kpa=KPA, kia=KIA)
    beta = beta_bar(quadratic_polytope, loop)
    assert beta == pytest.approx(expected, abs=TOL)
    assert (
        closed_form_beta(r_of(loop), "bpi") - 2 * TOL <= beta <= closed_form_beta(r_of(loop), "bpi")
    )


def test_quadratic_notions_see_the_loop_only_through_r() -> None:
    """Loops with the same r (a·4 with k_pa/2; k_pa·3 with k_ia·9; a gain scale) give the
    same β̄ for all three quadratic notions."""
    base = AzimuthLoop(build_rate=2e-3, kpa=KPA, kia=KIA)
    same_r = [
        AzimuthLoop(build_rate=8e-3, kpa=KPA / 2, kia=KIA),
        AzimuthLoop(build_rate=2e-3, kpa=3 * KPA, kia=9 * KIA),
        AzimuthLoop(build_rate=2e-3 / 4.0, kpa=KPA * 2.0, kia=KIA),
    ]
    for fn in (quadratic_polytope, quadratic_affine, quadratic_grid):
        want = beta_bar(fn, base)
        for loop in same_r:
            assert r_of(loop) == pytest.approx(r_of(base), rel=1e-12)
            assert beta_bar(fn, loop) == pytest.approx(want, abs=TOL), (fn, loop)


@pytest.mark.parametrize("controller", ["bpi", "pi"])
def test_quadratic_bound_is_nondecreasing_in_r_on_a_dense_grid(controller: str) -> None:
    """r from 0.01 to 0.95 covers every shipped job (printed gains at 200 ft/h: r = 0.089;
    the degree reading over 50–350 ft/h: 0.34–0.89) and beyond; each value is the closed
    form to the lattice, and the sequence never falls."""
    rs = np.geomspace(0.01, 0.95, 14)
    betas = []
    for i, r in enumerate(rs):
        # alternate the knob that sets r: the build rate, or the gain scale
        if i % 2:
            loop = AzimuthLoop(build_rate=(r * math.sqrt(KIA) / KPA) ** 2, kpa=KPA, kia=KIA,
                               controller=controller)  # fmt: skip
        else:
            g = (r / (KPA * math.sqrt(4.6533e-3))) ** 2 * KIA
            loop = AzimuthLoop(build_rate=4.6533e-3, kpa=KPA * g, kia=KIA * g,
                               controller=controller)  # fmt: skip
        assert r_of(loop) == pytest.approx(r, rel=1e-9)
        beta = beta_bar(quadratic_polytope, loop)
        exact = closed_form_beta(r, controller)
        assert exact - 2 * TOL <= beta <= exact + 1e-12, (r, beta, exact)
        betas.append(beta)
    assert np.all(np.diff(betas) >= 0), betas


# -- the rate-bounded notions: r and ρ ----------------------------------------------------


def test_rate_notions_see_the_loop_only_through_r_and_rho() -> None:
    """(a, k_pa, k_ia) and (c²a, k_pa, c²k_ia) share r and ρ = √a/√k_ia (|β̇| ≤ a scales
    like the loop): the same β̄. Halving k_pa with a·4 keeps r, not ρ."""
    base = AzimuthLoop(build_rate=2e-3, kpa=KPA, kia=KIA)
    same = AzimuthLoop(build_rate=8e-3, kpa=KPA, kia=4 * KIA)
    for fn in (rate_polytope, pdl_affine, rate_polytope_paper):
        assert beta_bar(fn, same) == pytest.approx(beta_bar(fn, base), abs=TOL), fn
    # the rate bound matters: same r, a faster ρ, a smaller β̄ (pdl at slow rates)
    slow = loop_with(0.1, 0.02)
    fast = loop_with(0.1, 0.08)
    assert beta_bar(pdl_affine, fast) < beta_bar(pdl_affine, slow) - 0.05


def _grid(fn: Callable[..., object], rs: np.ndarray, rhos: np.ndarray,
          controller: str) -> np.ndarray:  # fmt: skip
    return np.array([[beta_bar(fn, loop_with(r, rho, controller)) for rho in rhos] for r in rs])


# r up to 0.8 (β̄ ≤ 1.55: beyond, every notion sits at the lattice's top within its
# numerical noise); ρ from 0.02 (the degree gains at 50 ft/h: 0.045) to 2 (beyond the
# printed gains' 0.68 at 200 ft/h)
RS = np.geomspace(0.02, 0.8, 5)
RHOS = np.geomspace(0.02, 2.0, 4)


@pytest.mark.parametrize("controller", ["bpi", "pi"])
def test_pdl_bound_rises_with_r_and_falls_with_rho(controller: str) -> None:
    b = _grid(pdl_affine, RS, RHOS, controller)
    assert np.all(np.diff(b, axis=0) >= -TOL), b  # nondecreasing in r
    assert np.all(np.diff(b, axis=1) <= TOL), b  # nonincreasing in ρ
    # at fast rates it is the quadratic bound (docs/lmi.md §2)
    for i, r in enumerate(RS):
        assert b[i, -1] == pytest.approx(closed_form_beta(r, controller), abs=2 * TOL)


@pytest.mark.parametrize("fn", [pdl_affine, rate_polytope], ids=["pdl", "rate"])
def test_rate_bounds_are_monotone_along_the_build_rate(fn: Callable[..., object]) -> None:
    """a (and k_ia) move r and ρ together, along ρ = r/(k_pa·g): the bound is monotone along
    such a ray, so the smaller of its two ends is the smallest over the cell (the printed
    gains, k_pa·g = 0.13, and the degree reading, 7.45)."""
    for kpa_g in (0.13, 7.448451):
        rates = np.geomspace(2e-4, 2e-2, 5 if fn is pdl_affine else 4)
        loops = [AzimuthLoop(build_rate=a, kpa=kpa_g, kia=0.5729578 if kpa_g > 1 else KIA)
                 for a in rates]  # fmt: skip
        b = np.array([beta_bar(fn, loop) for loop in loops])
        d = np.diff(b)
        assert np.all(d >= -TOL) or np.all(d <= TOL), (kpa_g, b)


# -- delay: the frozen margin over a cell ---------------------------------------------------


def _control_delay_margin(a: float, kpa: float, kia: float, p: float) -> float:
    """PM/ω_c of L(s) = a·p·(k_pa s + k_ia)/s², from python-control."""
    _, pm_deg, _, wcp = control.margin(control.tf([a * p * kpa, a * p * kia], [1.0, 0.0, 0.0]))
    return math.radians(pm_deg) / wcp


BOX = """
name = "box"
seed = 1
fidelity = "lfm"
controller = [{controller}]
[tool]
kdls = "8 deg/100ft"
delay = "0 min"
{tool}
[gains]
kpa = {kpa}
kia = {kia}
[scenario]
inc0 = "{inc0}"
step_inc = "0.015 rad"
[envelope]
{envelope}
[regions]
{regions}
[certify]
samples_per_cell = 2
chunk = 2
[lmi]
notions = [{notions}]
"""
WIDE_ROP = 'rop = { uniform = ["43 ft/h", "430 ft/h"] }'


def _box(**kw: object):
    """A job over 43–430 ft/h (a = 1e-3 … 1e-2 rad/min), printed gains, zero delay."""
    values = {"controller": '"bpi", "pi"', "tool": "", "kpa": KPA, "kia": KIA,
              "inc0": "30 deg", "envelope": WIDE_ROP, "regions": "rop = 1",
              "notions": '"quadratic-polytope"'} | kw  # fmt: skip
    return parse_spec(BOX.format(**values))


def test_delay_margin_inside_a_cell_is_never_below_its_corners() -> None:
    """A cell spanning ROP, gain scale, k_pa and k_ia: python-control's margin at random
    points inside it (any β of its range) is ≥ the smallest over the cell's delay corners."""
    spec = _box(
        kpa=0.5,
        kia=0.05,
        inc0="40 deg",
        envelope=(
            f"{WIDE_ROP}\ngain_scale = {{ uniform = [0.5, 2.0] }}\n"
            "kpa = { uniform = [0.05, 2.0] }\nkia = { uniform = [0.01, 0.1] }"
        ),
        notions='"delay-margin"',
    )
    (cell,) = work.cells_of(spec)
    geo = cell_geometry(spec, cell)
    pairs = cell_corners(spec, cell, "bpi", "delay-margin")
    assert [c for c, _ in pairs] == list(DELAY_CORNERS)
    probs = [p for _, p in pairs]
    rows = [work._solve(p, TOL) for p in probs]
    verdict = cell_lmi_verdict(geo, "delay-margin", rows)
    h_cell = verdict.delay_max_min
    assert h_cell == min(r["delay_max_min"] for r in rows) > 0
    rng = np.random.default_rng(11)
    a_hi, (g_lo, g_hi) = geo.build_rate[1], geo.gain_scale
    (kpa_lo, kpa_hi), (kia_lo, kia_hi) = geo.kpa, geo.kia
    found = math.inf
    for _ in range(400):
        rop = rng.uniform(43, 430) * 0.3048 / 60
        a = rop * spec.nominal["kdls"]
        g = rng.uniform(g_lo, g_hi)
        kpa, kia = rng.uniform(kpa_lo, kpa_hi), rng.uniform(kia_lo, kia_hi)
        p = f_of_beta(rng.uniform(0.0, geo.beta_need), "bpi")
        h = _control_delay_margin(a, kpa * g, kia * g, p)
        assert h >= h_cell * (1 - 1e-7), (a, g, kpa, kia, p, h, h_cell)
        found = min(found, h)
    # ... and the cell's value is attained: it is python-control's at its worst corner
    p_need = f_of_beta(geo.beta_need, "bpi")
    at_corners = [
        _control_delay_margin(a_hi, k * g_hi, kia_hi * g_hi, p_need) for k in (kpa_lo, kpa_hi)
    ]
    assert h_cell == pytest.approx(min(at_corners), rel=1e-6) and found > h_cell
    # the margin is unimodal in k_pa (docs/lmi.md §5): one interior maximum, so over an
    # interval the smaller end is the minimum
    ks = np.geomspace(1e-3, 50.0, 400)
    h = np.array([_control_delay_margin(a_hi, k * g_hi, kia_hi * g_hi, f_of_beta(1.0, "bpi"))
                  for k in ks])  # fmt: skip
    d = np.sign(np.diff(h))
    assert d[0] > 0 and d[-1] < 0 and np.count_nonzero(np.diff(d)) == 1


def test_lkf_bounds_are_not_worst_at_the_largest_build_rate() -> None:
    """Unlike the exact margin, the Jensen bound is not monotone in a: at small r it is
    lower at the slow end, so the LKF notions cannot be asked at the fast corner alone."""
    slow = AzimuthLoop(build_rate=1e-4, kpa=0.05, kia=0.05)
    fast = AzimuthLoop(build_rate=1e-1, kpa=0.05, kia=0.05)
    h_slow = delay_jensen(slow, beta_max=1.0).extra["delay_max_min"]
    h_fast = delay_jensen(fast, beta_max=1.0).extra["delay_max_min"]
    assert h_slow < h_fast * (1 - 1e-3)
    # the exact margin is monotone: the fast end is the smaller
    assert (delay_margin(fast, beta_max=1.0).extra["delay_max_min"]
            < delay_margin(slow, beta_max=1.0).extra["delay_max_min"])  # fmt: skip


# Lyapunov–Krasovskii bisections over wide polytopes, ~20 s: the one check that the spanning
# polytope covers the loops of a cell (Jensen cannot certify a polytope this wide at all)
@pytest.mark.slow
def test_lkf_cell_bound_covers_the_loops_inside() -> None:
    """An LKF notion is asked over p·a·g spanning the cell's whole range, at the k_pa × k_ia
    corners: loops inside the cell (each over its own β range) certify at least as much,
    and none beyond its exact margin."""
    fn, notion = delay_wirtinger, "delay-wirtinger"
    spec = _box(
        kpa=0.05,
        kia=0.05,
        envelope=(
            'rop = { uniform = ["20 ft/h", "400 ft/h"] }\n'
            "gain_scale = { uniform = [0.5, 2.0] }\nkpa = { uniform = [0.03, 0.08] }\n"
            "kia = { uniform = [0.04, 0.06] }"
        ),
        notions=f'"{notion}"',
    )
    (cell,) = work.cells_of(spec)
    geo = cell_geometry(spec, cell)
    probs = cell_problems(spec, cell, "bpi", notion)
    assert len(probs) == 4 and all(p.beta_query > geo.beta_need for p in probs)
    rows = [work._solve(p, TOL) for p in probs]
    verdict = cell_lmi_verdict(geo, notion, rows)
    h_cell = verdict.delay_max_min
    assert h_cell > 0
    (a_lo, a_hi), (g_lo, g_hi) = geo.build_rate, geo.gain_scale
    inside = [  # the corners of a·g at the middle gains, and the middle of the box
        (a_lo, g_lo, 0.05, 0.05),
        (a_hi, g_hi, 0.05, 0.05),
        (math.sqrt(a_lo * a_hi), 1.0, 0.06, 0.045),
    ]
    for a, g, kpa, kia in inside:
        loop = AzimuthLoop(build_rate=a, kpa=kpa * g, kia=kia * g)
        h = fn(loop, beta_max=geo.beta_need).extra["delay_max_min"]
        assert h >= h_cell * (1 - 1e-3), (a, g, kpa, kia, h, h_cell)
        p = f_of_beta(geo.beta_need, "bpi")
        assert h_cell <= _control_delay_margin(a, kpa * g, kia * g, p)


def test_delay_margin_scales_with_the_loop() -> None:
    """(c²a, k_pa, c²k_ia) is the loop c² times faster: the margin is 1/c² of it."""
    base = AzimuthLoop(build_rate=2e-3, kpa=KPA, kia=KIA)
    fast = AzimuthLoop(build_rate=8e-3, kpa=KPA, kia=4 * KIA)
    h0 = delay_margin(base, beta_max=1.0).extra["delay_max_min"]
    h1 = delay_margin(fast, beta_max=1.0).extra["delay_max_min"]
    assert h1 == pytest.approx(h0 / 4.0, rel=1e-9)


# -- the cells -------------------------------------------------------------------------------


def _corners(spec, cell, notion: str) -> list:
    return [c for c, _ in cell_corners(spec, cell, "bpi", notion)]


def test_corners_per_cell_and_notion() -> None:
    """Fixed gains, a ROP range: one quadratic and one delay corner, two rate corners; a
    k_pa range doubles the delay corners; fixed ROP merges the rate corners; a k_ia range
    reaching 0 adds its k_ia = 0 corner."""
    notions = '"quadratic-polytope", "rate-polytope", "pdl-affine", "delay-margin"'
    spec = _box(notions=notions)
    (cell,) = work.cells_of(spec)
    assert _corners(spec, cell, "quadratic-polytope") == [SLOW]
    assert _corners(spec, cell, "rate-polytope") == [SLOW, FAST]
    assert _corners(spec, cell, "pdl-affine") == [SLOW, FAST]
    assert _corners(spec, cell, "delay-margin") == [DELAY_CORNERS[0]]
    geo = cell_geometry(spec, cell)
    (q,) = cell_problems(spec, cell, "bpi", "quadratic-polytope")
    (d,) = cell_problems(spec, cell, "bpi", "delay-margin")
    assert q.build_rate == pytest.approx(geo.build_rate[0], rel=1e-11)
    assert d.build_rate == pytest.approx(geo.build_rate[1], rel=1e-11)
    assert d.beta_query == pytest.approx(geo.beta_need, rel=1e-11)

    spec = _box(notions=notions, envelope=f"{WIDE_ROP}\nkpa = {{ uniform = [0.05, 0.2] }}")
    (cell,) = work.cells_of(spec)
    assert len(cell_problems(spec, cell, "bpi", "delay-margin")) == 2
    assert cell_problems(spec, cell, "bpi", "quadratic-polytope")[0].kpa == 0.05

    # a fixed ROP (inclination cells): the two rate corners are one loop
    spec = _box(
        notions=notions,
        tool='rop = "200 ft/h"',
        envelope='inc0 = { uniform = ["20 deg", "60 deg"] }',
        regions="inc0 = 2",
    )
    for cell in work.cells_of(spec):
        assert _corners(spec, cell, "rate-polytope") == [SLOW]

    spec = _box(notions=notions, envelope=f"{WIDE_ROP}\nkia = {{ uniform = [0.0, 0.02] }}")
    (cell,) = work.cells_of(spec)
    q = cell_problems(spec, cell, "bpi", "quadratic-polytope")
    assert [p.kia for p in q] == [0.02, 0.0]
    res = work._solve(q[1], TOL)
    assert res["status"] != "certified"  # no integral action: never certified


def test_neighbouring_cells_share_the_loop_where_they_meet() -> None:
    """Two ROP cells: the slow cell's fast corner is the fast cell's slow corner, one
    problem (a problem is a loop, not a corner)."""
    spec = _box(notions='"rate-polytope"', regions="rop = 2")
    slow, fast = work.cells_of(spec)
    a = cell_problems(spec, slow, "bpi", "rate-polytope")
    b = cell_problems(spec, fast, "bpi", "rate-polytope")
    assert a[1] == b[0] and len({*a, *b}) == 3
    assert len(work.problems_of(spec)) == 6  # × two controllers


# A cell spanning every loop parameter: ROP 43–430 ft/h (a = 1e-3 … 1e-2 rad/min), gain
# scale 0.6–1.5, k_pa 0.1–0.16, k_ia 0.008–0.012, zero delay, 30° inclination (β_need = 60°).
SPAN = (f"{WIDE_ROP}\ngain_scale = {{ uniform = [0.6, 1.5] }}\n"
        "kpa = { uniform = [0.1, 0.16] }\nkia = { uniform = [0.008, 0.012] }")  # fmt: skip


def _inside(geo, n: int, seed: int, corners: bool = False) -> list[AzimuthLoop]:
    """n loops at random points strictly inside the cell's box (and its 16 corners)."""
    rng = np.random.default_rng(seed)
    boxes = (geo.build_rate, geo.gain_scale, geo.kpa, geo.kia)
    pts = [tuple(b[k >> j & 1] for j, b in enumerate(boxes)) for k in range(16 if corners else 0)]
    pts += [tuple(rng.uniform(*b) for b in boxes) for _ in range(n)]
    return [AzimuthLoop(build_rate=a, kpa=kpa * g, kia=kia * g) for a, g, kpa, kia in pts]


@pytest.mark.parametrize(
    ("notion", "fn", "n"),
    [("quadratic-polytope", quadratic_polytope, 8), ("rate-polytope", rate_polytope, 3),
     ("pdl-affine", pdl_affine, 6)],
    ids=["quadratic", "rate", "pdl"],
)  # fmt: skip
def test_cell_verdict_is_no_better_than_any_loop_inside(notion: str, fn, n: int) -> None:
    """The cell's β̄ (the worst over its corners) is ≤ the solver's own β̄ at loops inside
    the cell; the old upper corner claimed more. The quadratic notion also at the 16
    corners of the box (the cell's value is attained at one) and against the closed form
    at 400 points."""
    spec = _box(notions=f'"{notion}"', envelope=SPAN)
    (cell,) = work.cells_of(spec)
    geo = cell_geometry(spec, cell)
    probs = cell_problems(spec, cell, "bpi", notion)
    v = cell_lmi_verdict(geo, notion, [work._solve(p, TOL) | {"problem": 0} for p in probs])
    quad = fn is quadratic_polytope
    inside = [beta_bar(fn, loop) for loop in _inside(geo, n, seed=5, corners=quad)]
    assert v.beta_max_rad <= min(inside) + 1e-12
    upper = cell_problems(spec, cell, "bpi", notion, corners=(UPPER,))[0]
    assert work._solve(upper, TOL)["beta_max_rad"] > v.beta_max_rad + 0.1  # the bug
    assert not v.certified and geo.beta_need > v.beta_max_rad  # 1.047 rad is not reached
    if quad:
        assert v.beta_max_rad == pytest.approx(min(inside), abs=1e-12)  # at a corner
        r_lo = min(r_of(loop) for loop in _inside(geo, 400, seed=6))
        assert v.beta_max_rad <= closed_form_beta(r_lo, "bpi") + 1e-12


def test_a_wide_rop_cell_is_certified_only_if_its_slow_corner_is() -> None:
    """One zero-delay cell over 43–430 ft/h (a = 1e-3 … 1e-2 rad/min, printed gains) from
    30° inclination needs β̄ ≥ 60° = 1.047 rad: its fast corner would certify it (β̄ = 1.22),
    its slow one does not (1.0077). Split in two, the fast half is certified, the slow one
    is not. The certificate passes its consistency checks, and fails them when a verdict
    is set to its fast corner's."""
    notions = '"quadratic-polytope", "rate-polytope"'
    spec = _box(notions=notions, controller='"bpi"')
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(work, "simulate_metrics", _passing)
        wide = run_local(spec)
        halves = run_local(_box(notions=notions, regions="rop = 2", controller='"bpi"'))
    reg, lmi = wide.regions.to_pandas(), wide.lmi.to_pandas()
    geo = cell_geometry(spec, work.cells_of(spec)[0])
    slow = AzimuthLoop(build_rate=geo.build_rate[0], kpa=KPA, kia=KIA)
    fast = AzimuthLoop(build_rate=geo.build_rate[1], kpa=KPA, kia=KIA)
    assert beta_bar(quadratic_polytope, fast) > geo.beta_need > beta_bar(quadratic_polytope, slow)
    (row,) = reg.itertuples()
    assert row.delay_hi_min == 0.0 and not row.lmi_certified
    for x in ("quadratic_polytope", "rate_polytope"):
        assert not getattr(row, f"lmi_{x}_certified"), x
        # the cell's β̄ is its slow corner's, and the row says which problem that is
        decided = lmi[lmi.problem == getattr(row, f"lmi_{x}_problem")].iloc[0]
        assert decided.build_rate_rad_per_min == pytest.approx(geo.build_rate[0], rel=1e-11)
        assert getattr(row, f"lmi_{x}_beta_max_rad") == decided.beta_max_rad
    assert row.lmi_quadratic_polytope_beta_max_rad == pytest.approx(
        beta_bar(quadratic_polytope, slow), abs=1e-12
    )
    # the rate notion was asked at both ends of the ROP range, the quadratic at one
    assert sorted(lmi.notion) == ["quadratic-polytope", "rate-polytope", "rate-polytope"]
    h = halves.regions.to_pandas().sort_values("rop_m_per_min_lo")
    assert list(h.lmi_quadratic_polytope_certified) == [False, True]
    assert list(h.lmi_certified) == [False, True]

    check_certificate(wide)
    at_fast = lmi[(lmi.notion == "quadratic-polytope")].iloc[0]
    assert at_fast.beta_max_rad < geo.beta_need  # the slow one: now claim the fast one's
    bad = _set_first(wide.regions, "lmi_quadratic_polytope_beta_max_rad",
                     beta_bar(quadratic_polytope, fast))  # fmt: skip
    with pytest.raises(IntegrityError, match="lmi_quadratic_polytope_beta_max_rad"):
        check_certificate(replace(wide, regions=bad))
    bad = _set_first(_set_first(wide.regions, "lmi_quadratic_polytope_certified", True),
                     "lmi_certified", True)  # fmt: skip
    with pytest.raises(IntegrityError, match="lmi_quadratic_polytope_certified"):
        check_certificate(replace(wide, regions=bad))


def _set_first(table: pa.Table, col: str, value: object) -> pa.Table:
    i = table.schema.get_field_index(col)
    values = table.column(col).to_pylist()
    values[0] = value
    return table.set_column(i, col, pa.array(values, table.schema.field(col).type))


LEGACY4 = Path(__file__).parent / "data" / "legacy-schema4"


def test_a_schema4_certificate_reads_with_its_old_verdicts(capsys) -> None:
    """tests/data/legacy-schema4 was written by bpicert before schema 5: one LMI problem per
    cell and notion at the upper corner (12 problems), no ``lmi_<notion>_problem``. It reads
    and verifies, keeps the verdicts it was written with (its slow cell is LMI-certified by
    quadratic-polytope at the upper corner, which this bpicert would not say) and is a
    baseline a new certificate can be compared with."""
    raw = pq.read_table(LEGACY4 / "regions.parquet")
    assert "lmi_quadratic_polytope_problem" not in raw.column_names
    cert = read_certificate(LEGACY4)
    assert cert.metadata["schema_version"] == "4" and cert.metadata["manifest"] == "checked"
    reg = cert.regions_df
    for notion in ("quadratic_polytope", "rate_polytope", "delay_margin"):
        assert reg[f"lmi_{notion}_problem"].isna().all()
    assert len(cert.lmi) == 12
    slow = reg[(reg.controller == "bpi")].sort_values("rop_m_per_min_lo").iloc[0]
    assert slow.lmi_quadratic_polytope_certified  # as written, at the upper corner
    assert len(work.problems_of(cert.spec)) == 14  # this bpicert asks 14
    assert main(["verify", str(LEGACY4), "--baseline", str(LEGACY4)]) == 0


def _passing(spec, fidelity, controller, params):

    n = params["rop"].shape[0]
    return {
        "status": np.zeros(n, np.int8),
        "max_abs_err_rad": np.full(n, 0.01),
        "settle_min": np.full(n, 20.0),
        "overshoot": np.zeros(n),
        "saturated_min": np.zeros(n),
    }
