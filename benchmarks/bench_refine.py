"""Adaptive refinement against a uniform grid on a job with an edge inside its envelope.

The job: LFM × BPI (the degree reading of the paper's gains, saturated, 400 min), ROP
50–300 ft/h × delay 0–10 min, the other parameters sampled as in jobs/quickstart.toml.
Its edge runs across the coarse grid's cells, not along their edges: below about 80 ft/h
nothing is safe, from there the safe delay rises to about 6 min at 300 ft/h. ε = 0.1,
δ = 0.05 for both sides. The uniform side is an 8 × 8 grid without refinement; the
refined side a 2 × 2 grid with ``levels`` = 1, 2, 3 (finest cells 4 × 4, 8 × 8 and
16 × 16 to the map). Both run in this process (``run_local``), so every simulation is
counted: a refined job simulates nothing past a decision, and reuses its parents'.

Printed per level: simulations (against the uniform grid's), certified area (against
the uniform grid's), and how many certified leaves overlap a uniform cell that is
demonstrably unsafe — its one-sided Clopper–Pearson lower bound at 1 − δ_cell exceeds
ε. That must not happen for a leaf as large as a uniform cell or larger; a leaf finer
than the uniform grid (levels = 3) may be a safe part of an unsafe uniform cell that
the edge cuts through (the failure rate of a box is an average over it), so those are
counted apart. The targets (docs/statistics.md §5) are for levels = 2, the uniform
grid's resolution: ≤ 40 % of its simulations and ≥ 85 % of its certified area.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

JOB = """
name = "bench-refine"
seed = 20261213
fidelity = "lfm"
controller = "bpi"

[tool]
kdls = "8 deg/100ft"

[gains]
kpi = 8.594367
kii = 0.5729578
kpa = 7.448451
kia = 0.5729578
compensator_terms = 3
saturate = true

[scenario]
azi0 = "30 deg"
step_inc = "0.015 rad"
step_azi = "0.015 rad"
horizon = "400 min"

[envelope]
rop = {{ uniform = ["50 ft/h", "300 ft/h"] }}
delay = {{ uniform = ["0 min", "10 min"] }}
inc0 = {{ uniform = ["30 deg", "60 deg"] }}
drop = {{ uniform = ["0 deg/100ft", "1 deg/100ft"] }}
turn = {{ uniform = ["-0.5 deg/100ft", "0.5 deg/100ft"] }}

[regions]
rop = {n}
delay = {n}

[criteria]
settle_band = 0.1
settle_within = "300 min"
max_overshoot = 0.75
max_abs_err = "0.1 rad"

[certify]
epsilon = 0.1
delta = 0.05
chunk = 16

[refine]
levels = {levels}
"""

LEVELS = (1, 2, 3)


def _run(n: int, levels: int):
    from bpicert.shared.mc.pipeline import parse_spec, run_local

    spec = parse_spec(JOB.format(n=n, levels=levels))
    simulated = [0]

    def count(unit, done, total):
        simulated[0] += unit.n_samples

    t0 = time.perf_counter()
    cert = run_local(spec, progress=count)
    wall = time.perf_counter() - t0
    reg = cert.regions.to_pandas()
    assert simulated[0] == cert.n_samples  # each trajectory simulated once, listed once
    return spec, reg, simulated[0], wall


def _area(rows) -> float:
    return float(
        (
            (rows.rop_m_per_min_hi - rows.rop_m_per_min_lo)
            * (rows.delay_min_hi - rows.delay_min_lo)
        ).sum()
    )


def _overlaps(cert_leaves, bad_cells) -> int:
    """Certified leaves whose interior meets a demonstrably unsafe uniform cell."""
    hits = 0
    for _, a in cert_leaves.iterrows():
        for _, b in bad_cells.iterrows():
            ox = min(a.rop_m_per_min_hi, b.rop_m_per_min_hi) - max(
                a.rop_m_per_min_lo, b.rop_m_per_min_lo
            )
            oy = min(a.delay_min_hi, b.delay_min_hi) - max(a.delay_min_lo, b.delay_min_lo)
            if ox > 1e-12 and oy > 1e-12:
                hits += 1
                break
    return hits


def main() -> None:
    spec_u, uni, sims_u, wall_u = _run(8, 0)
    eps = spec_u.certify.epsilon
    cert_u = uni[uni.verdict == "certified"]
    bad = uni[uni.fail_rate_lo > eps]
    area_u = _area(cert_u)
    total = _area(uni)
    print(
        f"uniform 8 × 8: {sims_u} simulations ({spec_u.samples_per_cell} per cell), "
        f"{len(cert_u)}/64 cells certified = {area_u / total:.1%} of the map, "
        f"{len(bad)} cells with a lower bound > ε, {wall_u:.1f} s"
    )
    print(
        "| levels | finest grid | simulations | of uniform | certified area | of uniform "
        "| leaves (certified) | certified leaves on unsafe cells | time |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for levels in LEVELS:
        spec, reg, sims, wall = _run(2, levels)
        leaves = reg[reg.leaf]
        cert = leaves[leaves.verdict == "certified"]
        area = _area(cert)
        assert reg.delta_cell.sum() <= spec.certify.delta
        side = 2 * 2**levels
        coarse = _overlaps(cert[cert.level <= 2], bad)
        fine = _overlaps(cert[cert.level > 2], bad)
        hits = f"{coarse}" + (f" (+{fine} finer than a uniform cell)" if levels > 2 else "")
        print(
            f"| {levels} | {side} × {side} | {sims} | {sims / sims_u:.1%} | "
            f"{area / total:.1%} | {area / area_u:.1%} | {len(leaves)} ({len(cert)}) | "
            f"{hits} | {wall:.1f} s |"
        )
    print("targets at levels = 2: ≤ 40 % of the simulations, ≥ 85 % of the area, 0 overlaps")
