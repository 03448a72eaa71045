"""A certificate's report: summary numbers, PNG maps and worst trajectories, summary.md.

Maps show one fidelity × controller each: the region grid's first two axes in field
units (ft/h, min, deg, deg/100ft), every leaf — a grid cell, or with refinement a cell of
any level, so of different sizes — coloured by its verdict (certified green, violated
red, inconclusive grey) and labelled k/N where it is large enough, with the boundary of
the leaves that an LMI notion certifies drawn on top. Further region axes are collapsed
onto the first two by the worst verdict (violated > inconclusive > certified); a spot
counts as LMI-certified only when every leaf above it is. Split cells (regions rows with
``leaf`` false) are not drawn: their leaves tile them. A job that runs both fidelities
also gets, per controller, the leaves whose HFM and LFM verdicts differ
(:func:`fidelity_disagreements`): a table, and a marker on those leaves in both maps. The
worst counterexample is re-simulated from its stored parameters (trajectories are never
stored) and plotted.

matplotlib is imported lazily with the Agg backend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.lmicells import NOT_CERTIFICATES
from bpicert.shared.units import parse_quantity

__all__ = [
    "Report",
    "summarize",
    "field_factor",
    "fidelity_disagreements",
    "describe_bounds",
    "plot_map",
    "plot_worst",
    "make_report",
]

COLOURS = {"certified": "#2ca02c", "violated": "#d62728", "inconclusive": "#9e9e9e"}
_RANK = {"certified": 0, "inconclusive": 1, "violated": 2}
_STYLES = ["-", "--", ":", "-."]
_LMI_COLOUR = "#1f3fbf"
_DIFF_COLOUR = "#111111"


def field_factor(name: str) -> tuple[float, str]:
    """(internal units per field unit, field unit) of a parameter; (1, "") if plain."""
    p = PARAMETERS[name]
    if p.dimension is None:
        return 1.0, ""
    return parse_quantity(f"1 {p.field_unit}", p.dimension, field=name), p.field_unit


def _label(name: str) -> str:
    _, unit = field_factor(name)
    return f"{name} [{unit}]" if unit else name


@dataclass
class Report:
    """What :func:`make_report` produced: the summary and the files written."""

    summary: dict[str, Any]
    figures: list[Path] = field(default_factory=list)
    markdown: Path | None = None
    notes: list[str] = field(default_factory=list)


def _pairs(data: Certificate) -> list[tuple[str, str]]:
    return [(f, c) for f in data.spec.fidelity for c in data.spec.controller]


def _bound_columns(reg: Any) -> list[str]:
    """The regions table's ``<axis column>_lo/_hi`` columns."""
    cols = {p.column for p in PARAMETERS.values()}
    return [c for c in reg.columns if c.endswith(("_lo", "_hi")) and c[:-3] in cols]


def _cell_key(r: Any, bounds: list[str]) -> tuple[float, ...]:
    """What identifies a cell across fidelities: its number and its bounds."""
    return (int(r["cell"]), *(float(r[c]) for c in bounds))


def fidelity_disagreements(data: Certificate) -> dict[str, Any]:
    """Per controller, the cells whose HFM and LFM verdicts differ.

    A cell is identified by its ``cell`` number and its ``<axis>_lo``/``_hi`` bounds; when the
    regions table has a ``leaf`` column (a refined certificate) only leaves are compared, and
    only those with identical bounds in both fidelities. Returns ``{"controllers": [{
    "controller", "compared", "differ"}], "cells": [{"controller", "cell", "key", "bounds":
    {axis: (lo, hi)} in internal units, "lfm", "hfm": verdicts, "lfm_k", "hfm_k", "n_lfm",
    "n_hfm"}]}``; both lists are empty unless the job runs both fidelities.
    """
    out: dict[str, Any] = {"controllers": [], "cells": []}
    spec = data.spec
    if not {"lfm", "hfm"} <= set(spec.fidelity):
        return out
    reg = data.regions_df
    if "leaf" in reg.columns:
        reg = reg[reg["leaf"].fillna(False).astype(bool)]
    bounds = _bound_columns(reg)
    key = ["cell", *bounds]
    axes = [(a, PARAMETERS[a].column) for a, _ in spec.regions]
    cols = [*key, "verdict", "failures", "n"]
    for ctrl in spec.controller:
        pair = [reg[(reg.fidelity == f) & (reg.controller == ctrl)][cols] for f in ("lfm", "hfm")]
        m = pair[0].merge(pair[1], on=key, suffixes=("_lfm", "_hfm"))
        diff = m[m.verdict_lfm != m.verdict_hfm].sort_values(key)
        out["controllers"].append({"controller": ctrl, "compared": len(m), "differ": len(diff)})
        for r in diff.to_dict("records"):
            out["cells"].append(
                {
                    "controller": ctrl,
                    "cell": int(r["cell"]),
                    "key": _cell_key(r, bounds),
                    "bounds": {
                        a: (float(r[f"{c}_lo"]), float(r[f"{c}_hi"]))
                        for a, c in axes
                        if f"{c}_lo" in r
                    },
                    "lfm": r["verdict_lfm"],
                    "hfm": r["verdict_hfm"],
                    "lfm_k": int(r["failures_lfm"]),
                    "hfm_k": int(r["failures_hfm"]),
                    "n_lfm": int(r["n_lfm"]),
                    "n_hfm": int(r["n_hfm"]),
                }
            )
    return out


def describe_bounds(bounds: dict[str, tuple[float, float]]) -> str:
    """A cell's box in field units, e.g. ``rop 100–200 ft/h, delay 0–3 min``."""
    return ", ".join(_span(a, [iv]) for a, iv in bounds.items()) or "the whole envelope"


def leaves(regions: Any) -> Any:
    """The regions rows that tile the envelope (all rows of a certificate without
    refinement, or one from before ``leaf`` existed)."""
    if "leaf" not in regions:
        return regions
    return regions[regions.leaf.astype(bool)]


def ledger_text(spec: Any) -> str:
    """How the certificate spent δ, in one sentence (docs/statistics.md §4)."""
    maps = spec.n_maps
    head = f"ε = {spec.certify.epsilon:g}, δ = {spec.certify.delta:g} over {maps} map(s)"
    if not spec.refine.levels:
        return (
            f"{head} × {spec.n_cells} cells (δ_cell = {spec.delta_cell:.3g}, "
            f"{spec.samples_per_cell} samples per cell, {spec.n_required} needed to certify)"
        )
    r = spec.refine
    per = ", ".join(
        f"level {lv}: δ_cell = {spec.delta_at(lv):.3g}, N = {spec.n_cert_at(lv)}"
        for lv in range(r.levels + 1)
    )
    return (
        f"{head}, {spec.n_cells} grid cells refined up to {r.levels} level(s) along "
        f"{', '.join(r.axes)} (probe {r.probe}; {per})"
    )


def summarize(data: Certificate) -> dict[str, Any]:
    """Verdict counts per fidelity × controller, the certified cells' extent, LMI bounds, and
    the cells where the fidelities disagree (:func:`fidelity_disagreements`)."""
    reg = data.regions_df
    spec = data.spec
    counts = []
    extents = []
    for fid, ctrl in _pairs(data):
        r = leaves(reg[(reg.fidelity == fid) & (reg.controller == ctrl)])
        row = {"fidelity": fid, "controller": ctrl, "cells": len(r)}
        for v in ("certified", "violated", "inconclusive"):
            row[v] = int((r.verdict == v).sum())
        row["lmi_certified"] = (
            int(r.lmi_certified.fillna(False).astype(bool).sum()) if len(r) else 0
        )
        counts.append(row)
        cert = r[r.verdict == "certified"]
        axes = [a for a, _ in spec.regions]
        ext = {
            "fidelity": fid,
            "controller": ctrl,
            "certified_cells": len(cert),
            "text": describe_safe(cert, axes),
        }
        extents.append(ext)
    lmi_rows = []
    lmi = data.lmi_df
    if len(lmi) and "notion" in lmi:
        for (notion, ctrl), g in lmi.groupby(["notion", "controller"], sort=True):
            beta = g["beta_max_rad"].astype(float)
            if notion.startswith("delay-"):
                beta = beta * np.nan  # asked about the cell's own β range: not a bound
            row = {
                "notion": notion,
                "controller": ctrl,
                "problems": len(g),
                "certified": int((g.status == "certified").sum()),
                "beta_max_rad_min": float(beta.min()) if beta.notna().any() else math.nan,
                "inclination_min_deg_max": float(np.degrees(0.5 * np.pi - beta).max())
                if beta.notna().any()
                else math.nan,
            }
            if "delay_max_min" in g:
                d = g["delay_max_min"].astype(float)
                row["delay_max_min_min"] = float(d.min()) if d.notna().any() else math.nan
            lmi_rows.append(row)
    return {
        "job": spec.name,
        "counts": counts,
        "extents": extents,
        "lmi": lmi_rows,
        "fidelity": fidelity_disagreements(data),
    }


def _grid(data: Certificate, fid: str, ctrl: str) -> dict[str, Any]:
    """The map of one fidelity × controller on the finest grid its leaves need.

    edges : x/y edges in field units (every leaf edge); tiles : the leaves projected onto
    the first two axes, merged where projections coincide (collapsed axes), each with
    its index range on the fine grid, worst verdict and summed k/N; fine : when tiles
    overlap (refinement along a collapsed axis) the fine grid's cells are the tiles;
    lmi : notion → per fine cell, every leaf above it certified; differ : per fine cell,
    True at the top right of a tile holding a leaf whose other-fidelity verdict differs.
    """
    spec = data.spec
    reg = data.regions_df
    reg = leaves(reg[(reg.fidelity == fid) & (reg.controller == ctrl)])
    axes = [a for a, _ in spec.regions][:2]
    edges, lo_hi = [], []
    for axis in axes:
        col = PARAMETERS[axis].column
        f, _ = field_factor(axis)
        lo, hi = reg[f"{col}_lo"].to_numpy(float) / f, reg[f"{col}_hi"].to_numpy(float) / f
        e = np.unique(np.concatenate([lo, hi]))
        edges.append(e)
        lo_hi.append((np.searchsorted(e, lo), np.searchsorted(e, hi)))
    while len(edges) < 2:
        edges.append(np.array([0.0, 1.0]))
        lo_hi.append((np.zeros(len(reg), int), np.ones(len(reg), int)))
    nx, ny = len(edges[0]) - 1, len(edges[1]) - 1
    rank = reg.verdict.map(_RANK).to_numpy(int)
    k, n = reg.failures.to_numpy(int), reg.n.to_numpy(int)
    notions = [x for x in spec.lmi.notions if x not in NOT_CERTIFICATES]
    ok_rows = {x: reg[f"lmi_{x.replace('-', '_')}_certified"].fillna(False).astype(bool)
               .to_numpy() for x in notions}  # fmt: skip
    tiles: dict[tuple[int, int, int, int], dict[str, int]] = {}
    verdict = np.zeros((nx, ny), int)
    lmi_ok = {x: np.ones((nx, ny), bool) for x in notions}
    differ = np.zeros((nx, ny), bool)
    other = {c["key"] for c in fidelity_disagreements(data)["cells"] if c["controller"] == ctrl}
    bounds = _bound_columns(reg)
    keys = [_cell_key(r, bounds) for r in reg.to_dict("records")] if other else []
    (i0, i1), (j0, j1) = lo_hi
    for r in range(len(reg)):
        key = (int(i0[r]), int(i1[r]), int(j0[r]), int(j1[r]))
        t = tiles.setdefault(key, {"rank": 0, "k": 0, "n": 0})
        t["rank"] = max(t["rank"], int(rank[r]))
        t["k"] += int(k[r])
        t["n"] += int(n[r])
        box = (slice(key[0], key[1]), slice(key[2], key[3]))
        verdict[box] = np.maximum(verdict[box], rank[r])
        for x in notions:
            lmi_ok[x][box] &= ok_rows[x][r]
        if other and keys[r] in other:
            differ[key[1] - 1, key[3] - 1] = True
    cover = np.zeros((nx, ny), int)
    for a, b, c, d in tiles:
        cover[a:b, c:d] += 1
    fine = bool((cover > 1).any())
    return {"axes": axes, "edges": edges, "verdict": verdict, "tiles": tiles,
            "fine": fine, "lmi": lmi_ok, "differ": differ}  # fmt: skip


def _frac(lo: float, hi: float, lo_all: float, hi_all: float, log: bool) -> float:
    """[lo, hi] as a fraction of the axis (in log on a log axis)."""
    if log:
        return math.log(hi / lo) / math.log(hi_all / lo_all)
    return (hi - lo) / (hi_all - lo_all)


def _mid(lo: float, hi: float, log: bool) -> float:
    return math.sqrt(lo * hi) if log else 0.5 * (lo + hi)


def _inset(
    lo: float, hi: float, lo_all: float, hi_all: float, frac: float, log: bool
) -> tuple[float, float]:
    """[lo, hi] pulled inwards by ``frac`` of the whole axis (geometrically on a log axis)."""
    if log:
        f = (hi_all / lo_all) ** frac
        return lo * f, hi / f
    d = frac * (hi_all - lo_all)
    return lo + d, hi - d


def _towards(a: float, b: float, frac: float, log: bool) -> float:
    """The point ``frac`` of the way from a to b (geometrically on a log axis)."""
    if log:
        return a * (b / a) ** frac
    return a + frac * (b - a)


def plot_map(data: Certificate, fid: str, ctrl: str, path: Path) -> Path:
    """The verdict map of one fidelity × controller as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    g = _grid(data, fid, ctrl)
    ex, ey = g["edges"]
    inv = {v: name for name, v in _RANK.items()}
    fig, ax = plt.subplots(figsize=(7.5, 5.2), dpi=110)
    axes = g["axes"]
    logs = [d < len(axes) and data.spec.envelope[axes[d]].kind == "log_uniform" for d in (0, 1)]
    if g["fine"]:  # projections overlap: the finest grid, worst verdict, no labels
        nx, ny = g["verdict"].shape
        tiles = {(i, i + 1, j, j + 1): {"rank": int(g["verdict"][i, j])}
                 for i in range(nx) for j in range(ny)}  # fmt: skip
    else:
        tiles = g["tiles"]
    many = len(tiles) > 16
    for (i0, i1, j0, j1), t in tiles.items():
        name = inv[t["rank"]]
        ax.add_patch(
            Rectangle(
                (ex[i0], ey[j0]),
                ex[i1] - ex[i0],
                ey[j1] - ey[j0],
                facecolor=COLOURS[name],
                edgecolor="white",
                lw=0.8 if many else 1.5,
                alpha=0.85,
            )
        )
        # label a tile only where the text fits (a quarter of a 4 × 4 map's cell)
        wx = _frac(ex[i0], ex[i1], ex[0], ex[-1], logs[0])
        wy = _frac(ey[j0], ey[j1], ey[0], ey[-1], logs[1])
        if "n" in t and wx >= 1 / 12 and wy >= 1 / 14:
            ax.text(
                _mid(ex[i0], ex[i1], logs[0]),
                _mid(ey[j0], ey[j1], logs[1]),
                f"{t['k']}/{t['n']}",
                ha="center",
                va="center",
                fontsize=8 if wx >= 1 / 6 else 6.5,
            )
    handles: list[Any] = [Patch(facecolor=COLOURS[v], label=v) for v in COLOURS]
    for s, (notion, ok) in enumerate(g["lmi"].items()):
        style = _STYLES[s % len(_STYLES)]
        # each notion's boundary is pulled a little into its cells so coinciding ones stay visible
        frac = 0.006 * (2 * s + 1)
        drew = False
        nx, ny = ok.shape
        for i in range(nx):
            for j in range(ny):
                if not ok[i, j]:
                    continue
                x0, x1 = _inset(ex[i], ex[i + 1], ex[0], ex[-1], frac, logs[0])
                y0, y1 = _inset(ey[j], ey[j + 1], ey[0], ey[-1], frac * 1.4, logs[1])
                sides = [
                    (i == 0 or not ok[i - 1, j], [x0, x0], [ey[j], ey[j + 1]]),
                    (i == nx - 1 or not ok[i + 1, j], [x1, x1], [ey[j], ey[j + 1]]),
                    (j == 0 or not ok[i, j - 1], [ex[i], ex[i + 1]], [y0, y0]),
                    (j == ny - 1 or not ok[i, j + 1], [ex[i], ex[i + 1]], [y1, y1]),
                ]
                for edge, xs, ys in sides:
                    if edge:
                        ax.plot(xs, ys, color=_LMI_COLOUR, lw=2.2, ls=style, zorder=5)
                        drew = True
        label = f"LMI-certified ({notion})" + ("" if drew else ": no cell")
        handles.append(Line2D([], [], color=_LMI_COLOUR, lw=2.2, ls=style, label=label))
    if g["differ"].any():
        other = "LFM" if fid == "hfm" else "HFM"
        for i, j in zip(*np.nonzero(g["differ"]), strict=True):
            x = _towards(ex[i + 1], ex[i], 0.12, logs[0])
            y = _towards(ey[j + 1], ey[j], 0.14, logs[1])
            ax.plot(x, y, marker="X", ms=10, color=_DIFF_COLOUR, mec="white", mew=1.0, zorder=6)
        handles.append(
            Line2D(
                [],
                [],
                marker="X",
                ms=9,
                color=_DIFF_COLOUR,
                mec="white",
                ls="none",
                label=f"{other} verdict differs",
            )  # fmt: skip
        )
    ax.set_xlim(ex[0], ex[-1])
    ax.set_ylim(ey[0], ey[-1])
    for d, setter in enumerate((ax.set_xscale, ax.set_yscale)):
        if logs[d]:
            setter("log")
    ax.set_xlabel(_label(axes[0]) if axes else "(no region axis)")
    ax.set_ylabel(_label(axes[1]) if len(axes) > 1 else "")
    if len(axes) < 2:
        ax.set_yticks([])
    spec = data.spec
    if spec.refine.levels:
        what = f"verdict per leaf, {spec.refine.levels} levels"
        per = f"N = {spec.n_cert_at(0)}–{spec.n_cert_at(spec.refine.levels)}"
    else:
        what, per = "verdict per cell", f"{spec.samples_per_cell} samples per cell"
    ax.set_title(
        f"{spec.name}: {fid.upper()} × {ctrl.upper()} — {what} (failures/samples)\n"
        f"ε = {spec.certify.epsilon:g}, δ = {spec.certify.delta:g} for the certificate, "
        f"{per}, seed {spec.seed}",
        fontsize=9.5,
    )
    ax.legend(
        handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def worst_row(data: Certificate, fid: str, ctrl: str) -> Any | None:
    """The regions row holding the most severe counterexample of fid × ctrl, or None."""
    reg = data.regions_df
    r = reg[(reg.fidelity == fid) & (reg.controller == ctrl) & (reg.verdict == "violated")]
    if not len(r):
        return None
    sev = r.worst_limit_ratio.astype(float).to_numpy()
    return r.iloc[int(np.argmax(np.where(np.isnan(sev), -np.inf, sev)))]


def plot_worst(data: Certificate, fid: str, ctrl: str, path: Path) -> Path | None:
    """Re-simulate and plot the worst counterexample of fid × ctrl; None if there is none.

    A run the simulator stopped (beyond the divergence bound, out of the model's domain,
    non-finite) ends early: the plot marks where and why, and draws the bound.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bpicert.shared.mc.sampling import to_batch
    from bpicert.shared.mc.work import sim_options
    from bpicert.shared.sim.contract import SampleStatus, simulate

    row = worst_row(data, fid, ctrl)
    if row is None:
        return None
    spec = data.spec
    params = {n: np.array([float(row[f"worst_{p.column}"])]) for n, p in PARAMETERS.items()}
    res = simulate(fid, to_batch(params), sim_options(spec, ctrl))
    t = res.t
    status = SampleStatus(int(res.status[0]))
    finite = np.isfinite(res.inc[0]) & np.isfinite(res.azi[0])
    stopped = float(t[finite][-1]) if status != SampleStatus.OK and finite.any() else None
    bound = math.degrees(spec.criteria.max_abs_err)
    why = None
    if stopped is not None:
        why = f"stopped at t = {stopped:.4g} min: " + {
            SampleStatus.DIVERGED: f"|error| passed the divergence bound {bound:.3g} deg",
            SampleStatus.SINGULAR: "the inclination left the model's domain",
            SampleStatus.NONFINITE: "the state became non-finite",
        }.get(status, status.name.lower())
    fig, axs = plt.subplots(2, 1, figsize=(7.5, 5.6), dpi=110, sharex=True)
    band = spec.criteria.settle_band
    for ax, name, y, ref, step in (
        (axs[0], "inclination", res.inc[0], res.ref_inc[0], params["step_inc"][0]),
        (axs[1], "azimuth", res.azi[0], res.ref_azi[0], params["step_azi"][0]),
    ):
        ax.plot(t, np.degrees(y - ref), color="#d62728", lw=1.4, label=f"{name} error")
        b = abs(band * step)
        ax.axhspan(
            -math.degrees(b),
            math.degrees(b),
            color="#2ca02c",
            alpha=0.15,
            label=f"settle band ±{band:g} × step",
        )
        ax.axvline(spec.criteria.settle_within, color="k", ls=":", lw=1, label="settle_within")
        if stopped is not None:
            ax.axvline(stopped, color="#6a3d9a", ls="--", lw=1.2, label="run stopped")
            if status == SampleStatus.DIVERGED:
                for sign in (-1, 1):
                    ax.axhline(sign * bound, color="#6a3d9a", ls="-.", lw=0.8,
                               label="divergence bound" if sign > 0 else None)  # fmt: skip
        ax.set_xlim(t[0], t[-1])
        ax.set_ylabel(f"{name} error [deg]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axs[1].set_xlabel("time [min]")
    if why is not None:
        axs[0].annotate(
            why + "; nothing is simulated after it",
            xy=(0.01, 0.97),
            xycoords="axes fraction",
            va="top",
            fontsize=8,
            color="#6a3d9a",
            bbox={"boxstyle": "round", "fc": "white", "ec": "#6a3d9a", "alpha": 0.9},
        )
    parts = []
    for name in ("rop", "delay", "inc0", "kdls", "gain_scale"):
        f, unit = field_factor(name)
        parts.append(f"{name} {params[name][0] / f:.3g}{(' ' + unit) if unit else ''}")
    cell_id = row.cell_id if "cell_id" in row else f"c{int(row.cell):03d}"
    fig.suptitle(
        f"{spec.name}: worst counterexample, {fid.upper()} × {ctrl.upper()}, cell "
        f"{cell_id} sample {int(row.worst_sample)} "
        f"(failed: {row.worst_failed_criterion})\n" + ", ".join(parts),
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _fmt_extent(ext: dict[str, Any], axes: list[str]) -> str:
    return str(ext["text"])


def _intervals(pairs: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Union of closed intervals, merged where they touch."""
    out: list[list[float]] = []
    for lo, hi in sorted(pairs):
        if out and lo <= out[-1][1] * (1 + 1e-12) + 1e-300:
            out[-1][1] = max(out[-1][1], hi)
        else:
            out.append([lo, hi])
    return [(lo, hi) for lo, hi in out]


def _span(name: str, ivs: list[tuple[float, float]]) -> str:
    f, unit = field_factor(name)
    u = f" {unit}" if unit else ""
    return f"{name} " + ", ".join(f"{lo / f:.4g}–{hi / f:.4g}" for lo, hi in ivs) + u


def describe_safe(cert: Any, axes: list[str]) -> str:
    """The certified cells as text, exactly (no bounding box) for up to two region axes."""
    cert = leaves(cert)
    if not len(cert):
        return "no certified cell"
    if not axes:
        return "the whole envelope"
    cols = [PARAMETERS[a].column for a in axes]
    if len(axes) == 1:
        pairs = list(zip(cert[f"{cols[0]}_lo"], cert[f"{cols[0]}_hi"], strict=True))
        return _span(axes[0], _intervals(pairs))
    if len(axes) > 2:
        return "bounding box: " + "; ".join(
            _span(a, [(float(cert[f"{c}_lo"].min()), float(cert[f"{c}_hi"].max()))])
            for a, c in zip(axes, cols, strict=True)
        )
    # cut the first axis at every edge a certified cell has (cells may differ in size),
    # then per stretch the union of the second axis' ranges of the cells over it
    x_lo, x_hi = cert[f"{cols[0]}_lo"].to_numpy(float), cert[f"{cols[0]}_hi"].to_numpy(float)
    y_lo, y_hi = cert[f"{cols[1]}_lo"].to_numpy(float), cert[f"{cols[1]}_hi"].to_numpy(float)
    cuts = np.unique(np.concatenate([x_lo, x_hi]))
    groups: list[tuple[list[tuple[float, float]], list[tuple[float, float]]]] = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        over = (x_lo <= a) & (x_hi >= b)
        if not over.any():
            continue
        ivs = _intervals(list(zip(y_lo[over].tolist(), y_hi[over].tolist(), strict=True)))
        key = (float(a), float(b))
        if groups and groups[-1][1] == ivs and groups[-1][0][-1][1] == key[0]:
            groups[-1][0].append(key)  # same certified range as the neighbour: merge
        else:
            groups.append(([key], ivs))
    return "; ".join(
        f"{_span(axes[0], _intervals(keys))}: {_span(axes[1], ivs)}" for keys, ivs in groups
    )


def _dash(x: float, fmt: str = ".3g") -> str:
    return "—" if x is None or math.isnan(x) else format(x, fmt)


def _agreement_markdown(agree: dict[str, Any]) -> list[str]:
    """The fidelity-agreement section of summary.md (nothing for a one-fidelity job)."""
    if not agree["controllers"]:
        return []
    lines = ["", "## Fidelity agreement: cells where the HFM and LFM verdicts differ", ""]
    for c in agree["controllers"]:
        lines.append(
            f"- {c['controller']}: {c['differ']} of {c['compared']} cells differ"
            + ("" if c["differ"] else " (the fidelities agree everywhere)")
        )
    if agree["cells"]:
        lines += ["", "| controller | cell | box | LFM | HFM |", "|---|---|---|---|---|"]
        for d in agree["cells"]:
            lines.append(
                f"| {d['controller']} | c{d['cell']:03d} | {describe_bounds(d['bounds'])} | "
                f"{d['lfm']} ({d['lfm_k']}/{d['n_lfm']}) | {d['hfm']} ({d['hfm_k']}/{d['n_hfm']}) |"
            )
    return lines


def write_markdown(
    data: Certificate,
    summary: dict[str, Any],
    figures: list[Path],
    out: Path,
    notes: list[str],
    *,
    path: Path | None = None,
) -> Path:
    """Write summary.md (to ``path``, default ``out / "summary.md"``); figures are linked by
    their names, relative to ``out``."""
    spec = data.spec
    axes = [a for a, _ in spec.regions]
    lines = [
        f"# Certificate report: {spec.name}",
        "",
        f"Job id `{data.metadata.get('job_id', '')}`, seed {spec.seed}, spec sha256 "
        f"`{spec.sha256[:16]}…`, bpicert {data.metadata.get('version', '')}. "
        f"{ledger_text(spec)}.",
        "",
        "| fidelity | controller | certified | violated | inconclusive | LMI-certified | "
        "certified cells |",
        "|---|---|---|---|---|---|---|",
    ]
    for c, e in zip(summary["counts"], summary["extents"], strict=True):
        lines.append(
            f"| {c['fidelity']} | {c['controller']} | {c['certified']} | {c['violated']} | "
            f"{c['inconclusive']} | {c['lmi_certified']} | {_fmt_extent(e, axes)} |"
        )
    if summary["lmi"]:
        lines += [
            "",
            "| LMI notion | controller | certified problems | min β̄ [rad] | "
            "max smallest inclination [deg] | min delay margin [min] |",
            "|---|---|---|---|---|---|",
        ]
        for r in summary["lmi"]:
            name = r["notion"] + (
                " (not a proof, docs/lmi.md)" if r["notion"] in NOT_CERTIFICATES else ""
            )
            lines.append(
                f"| {name} | {r['controller']} | {r['certified']}/{r['problems']} | "
                f"{_dash(r['beta_max_rad_min'], '.4f')} | "
                f"{_dash(r['inclination_min_deg_max'], '.2f')} | "
                f"{_dash(r.get('delay_max_min_min', math.nan))} |"
            )
    lines += _agreement_markdown(summary["fidelity"])
    lines += ["", "## Figures", ""]
    for p in figures:
        lines += [f"![{p.stem}]({p.name})", ""]
    for n in notes:
        lines += [f"- {n}"]
    target = path if path is not None else out / "summary.md"
    target.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return out / "summary.md"


def make_report(data: Certificate, out: Path) -> Report:
    """Write every map, every worst-trajectory figure and summary.md into ``out``.

    All of them are written under temporary names and renamed into place together at the
    end (:func:`bpicert.shared.files.atomic_files`): a failure leaves none of them.
    """
    from bpicert.shared.files import atomic_files

    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(data)
    rep = Report(summary=summary)
    pairs = _pairs(data)
    maps = [out / f"map_{fid}_{ctrl}.png" for fid, ctrl in pairs]
    worst = [out / f"worst_{fid}_{ctrl}.png" for fid, ctrl in pairs]
    md = out / "summary.md"
    with atomic_files([*maps, *worst, md]) as temps:
        tmp = dict(zip([*maps, *worst, md], temps, strict=True))
        for (fid, ctrl), final in zip(pairs, maps, strict=True):
            plot_map(data, fid, ctrl, tmp[final])
            rep.figures.append(final)
        for (fid, ctrl), final in zip(pairs, worst, strict=True):
            if plot_worst(data, fid, ctrl, tmp[final]) is None:
                rep.notes.append(f"{fid} × {ctrl}: no counterexample, so no worst trajectory")
            else:
                rep.figures.append(final)
        rep.markdown = write_markdown(data, summary, rep.figures, out, rep.notes, path=tmp[md])
    return rep
