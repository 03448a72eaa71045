"""A certificate as one self-contained, interactive HTML file (``report.html``).

Everything is inline — the data as one JSON block, the plotting code and the styles —
so the file works opened from disk, offline, with no server (docs/report.md §1). The
plots are plain SVG drawn by a few hundred lines of JavaScript
(:mod:`bpicert.shared.report.assets`); docs/report.md §3 gives the measurements behind
choosing that over Plotly, Bokeh and Vega-Lite.

Per fidelity × controller the page shows the region map: every cell drawn from its own
``<axis>_lo/_hi`` bounds (so cells of different sizes from adaptive refinement need
nothing special; only rows with ``leaf == True`` are drawn when that column exists),
coloured by verdict, with the outline of the cells each LMI notion certifies. Hovering a
cell shows its bounds in field units, n, failures, the Clopper–Pearson bounds on the
failure rate, the verdict and every LMI verdict; clicking it shows that cell's worst
counterexample, re-simulated here from its stored parameters (trajectories are never
stored), as inclination and azimuth error against the settle band. Below: the LMI
bounds table, the cells where HFM and LFM disagree (when both ran) and the job spec.

Data shapes (all JSON numbers in field units unless named ``*_rad``/``*_min``):
``panels[i].cells[j].b`` is a list with one ``[lo, hi]`` per region axis;
``panels[i].trajectories[key]`` holds ``inc``/``azi`` errors in degrees, shape (T,),
against ``panels[i].t`` in minutes, shape (T,).
"""

from __future__ import annotations

import dataclasses
import html
import json
import math
import os
import secrets
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.lmicells import NOT_CERTIFICATES
from bpicert.shared.report.assets import asset
from bpicert.shared.report.summary import field_factor, ledger_text, summarize

__all__ = [
    "leaf_rows",
    "report_data",
    "render_html",
    "write_html_report",
    "disagreements",
    "MAX_POINTS",
    "MAX_TRAJECTORIES",
]

#: worst counterexamples re-simulated and embedded per map, the most severe first: each
#: costs a simulation at report time and ~7 KB of file (401 points), so a job with
#: thousands of violated cells would otherwise make a report of tens of MB
MAX_TRAJECTORIES = 100

#: points per trajectory series in the file: a 400-min horizon at dt_out = 1 min is
#: 401 points and stays whole; finer outputs are thinned keeping each bucket's extremes
MAX_POINTS = 1200


def leaf_rows(regions: Any) -> Any:
    """The rows to draw: the leaves when the table has a ``leaf`` column, else all."""
    if "leaf" in regions.columns:
        return regions[regions["leaf"].fillna(False).astype(bool)]
    return regions


def _num(x: Any) -> float | None:
    """A JSON-safe float (NaN/inf/None -> null)."""
    if x is None:
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _round(a: np.ndarray, digits: int = 5) -> list[float | None]:
    """Significant-digit rounding for plotted series (the file stays small)."""
    out: list[float | None] = []
    for v in a.tolist():
        out.append(float(f"{v:.{digits}g}") if math.isfinite(v) else None)
    return out


def _decimate(n: int, keep: list[np.ndarray], max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices to keep of a length-n series: all if short, else bucket extremes of each."""
    if n <= max_points:
        return np.arange(n)
    buckets = np.array_split(np.arange(n), max_points // (2 * max(1, len(keep))))
    idx = {0, n - 1}
    for b in buckets:
        for y in keep:
            seg = y[b]
            if np.isfinite(seg).any():
                idx.add(int(b[np.nanargmin(seg)]))
                idx.add(int(b[np.nanargmax(seg)]))
    return np.array(sorted(idx))


def _axes(data: Certificate) -> list[dict[str, Any]]:
    spec = data.spec
    out = []
    for name, _ in spec.regions:
        f, unit = field_factor(name)
        dist = spec.envelope[name]
        out.append(
            {
                "name": name,
                "unit": unit,
                "column": PARAMETERS[name].column,
                "log": dist.kind == "log_uniform",
                "lo": dist.lo / f,
                "hi": dist.hi / f,
            }
        )
    return out


def _params(row: Any) -> list[dict[str, Any]]:
    """The worst sample's parameters in field units (every parameter, canonical order)."""
    out = []
    for name, p in PARAMETERS.items():
        v = _num(row.get(f"worst_{p.column}"))
        f, unit = field_factor(name)
        out.append({"name": name, "value": None if v is None else v / f, "unit": unit})
    return out


def _trajectories(data: Certificate, fid: str, ctrl: str, rows: Any) -> dict[str, Any]:
    """Re-simulate every worst counterexample of one panel in one batch."""
    from bpicert.shared.mc.sampling import to_batch
    from bpicert.shared.mc.work import sim_options
    from bpicert.shared.sim.contract import simulate

    bad = rows[rows["worst_sample"].notna()]
    # the most severe first (a diverged sample's limit ratio is inf), then by cell
    bad = bad.assign(_sev=bad["worst_limit_ratio"].astype(float).fillna(-np.inf))
    bad = bad.sort_values(["_sev", "cell"], ascending=[False, True], kind="stable")
    bad = bad.head(MAX_TRAJECTORIES)
    if not len(bad):
        return {"t": [], "series": {}}
    params = {n: bad[f"worst_{p.column}"].astype(float).to_numpy() for n, p in PARAMETERS.items()}
    res = simulate(fid, to_batch(params), sim_options(data.spec, ctrl))
    inc = np.degrees(res.inc - np.asarray(res.ref_inc).reshape(-1, 1))
    azi = np.degrees(res.azi - np.asarray(res.ref_azi).reshape(-1, 1))
    n = len(res.t)
    out: dict[str, Any] = {}
    for i, key in enumerate(bad["_key"]):
        keep = _decimate(n, [inc[i], azi[i]])
        s: dict[str, Any] = {"inc": _round(inc[i][keep]), "azi": _round(azi[i][keep])}
        if len(keep) < n:  # thinned: this series has its own time points
            s["t"] = _round(res.t[keep], 6)
        out[key] = s
    return {"t": _round(np.asarray(res.t), 6), "series": out}


def _lmi_cells(row: Any, notions: tuple[str, ...]) -> list[dict[str, Any]]:
    out = []
    for notion in notions:
        key = f"lmi_{notion.replace('-', '_')}"
        ok = row.get(f"{key}_certified")
        out.append(
            {
                "notion": notion,
                "ok": None
                if ok is None or (isinstance(ok, float) and math.isnan(ok))
                else bool(ok),
                "proof": notion not in NOT_CERTIFICATES,
                "beta_rad": _num(row.get(f"{key}_beta_max_rad")),
                "delay_min": _num(row.get(f"{key}_delay_max_min")),
            }
        )
    return out


def _cells(data: Certificate, rows: Any, axes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    notions = data.spec.lmi.notions
    out = []
    for r in rows.to_dict("records"):
        bounds = []
        for a in axes:
            f, _ = field_factor(a["name"])
            bounds.append([r[f"{a['column']}_lo"] / f, r[f"{a['column']}_hi"] / f])
        cell: dict[str, Any] = {
            "key": r["_key"],
            "cell": int(r["cell"]),
            "b": bounds,
            "n": int(r["n"]),
            "k": int(r["failures"]),
            "lo": _num(r["fail_rate_lo"]),
            "hi": _num(r["fail_rate_hi"]),
            "ci": _num(r["ci_level"]),
            "verdict": r["verdict"],
            "lmi": _lmi_cells(r, notions),
            "lmi_certified": None if r.get("lmi_certified") is None else bool(r["lmi_certified"]),
        }
        if "level" in r and r["level"] is not None and not _isnan(r["level"]):
            cell["level"] = int(r["level"])
        for col in ("cell_id", "parent"):  # path ids (docs/statistics.md §5)
            if isinstance(r.get(col), str):
                cell[col] = r[col]
        if _num(r.get("worst_sample")) is not None:
            cell["worst"] = {
                "sample": int(r["worst_sample"]),
                "criterion": r["worst_failed_criterion"],
                "limit_ratio": _num(r["worst_limit_ratio"]),
                "params": _params(r),
            }
        out.append(cell)
    return out


def _isnan(x: Any) -> bool:
    return isinstance(x, float) and math.isnan(x)


def _overlap(a: list[list[float]], b: list[list[float]]) -> list[list[float]] | None:
    """The intersection of two boxes (one [lo, hi] per axis), None unless it has volume."""
    out = []
    for (alo, ahi), (blo, bhi) in zip(a, b, strict=True):
        lo, hi = max(alo, blo), min(ahi, bhi)
        if not hi > lo:
            return None
        out.append([lo, hi])
    return out


def disagreements(panels: list[dict[str, Any]], controller: str) -> list[dict[str, Any]]:
    """Where HFM and LFM verdicts differ for one controller: the overlapping part of each
    pair of cells (cells of different sizes compare where they overlap)."""
    by = {p["fidelity"]: p for p in panels if p["controller"] == controller}
    if "hfm" not in by or "lfm" not in by:
        return []
    lfm = sorted(by["lfm"]["cells"], key=lambda c: c["b"][0][0] if c["b"] else 0.0)
    out = []
    for h in by["hfm"]["cells"]:
        for c in lfm:
            if c["b"] and h["b"] and c["b"][0][0] >= h["b"][0][1]:
                break  # sorted by the first axis' lower bound: nothing further overlaps
            box = _overlap(h["b"], c["b"]) if h["b"] else []
            if box is None or h["verdict"] == c["verdict"]:
                continue
            out.append(
                {
                    "b": box,
                    "hfm": {"cell": h["cell"], "verdict": h["verdict"], "n": h["n"], "k": h["k"]},
                    "lfm": {"cell": c["cell"], "verdict": c["verdict"], "n": c["n"], "k": c["k"]},
                }
            )
    return out


def report_data(data: Certificate, *, trajectories: bool = True) -> dict[str, Any]:
    """Everything the page shows, as plain JSON-ready data."""
    spec = data.spec
    axes = _axes(data)
    reg = leaf_rows(data.regions_df).copy()
    reg["_key"] = [f"r{i}" for i in range(len(reg))]
    panels = []
    for fid in spec.fidelity:
        for ctrl in spec.controller:
            rows = reg[(reg.fidelity == fid) & (reg.controller == ctrl)]
            panel: dict[str, Any] = {
                "fidelity": fid,
                "controller": ctrl,
                "cells": _cells(data, rows, axes),
            }
            tr = _trajectories(data, fid, ctrl, rows) if trajectories else {"t": [], "series": {}}
            panel["t"] = tr["t"]
            panel["trajectories"] = tr["series"]
            panels.append(panel)
    # counts and extents over the drawn cells (leaves), like the maps
    leaves = pa.Table.from_pandas(reg.drop(columns=["_key"]), preserve_index=False)
    summary = summarize(dataclasses.replace(data, regions=leaves))
    lmi_table = [
        {k: _num(v) if isinstance(v, float) else v for k, v in r.items()} for r in summary["lmi"]
    ]
    for r in lmi_table:
        r["proof"] = r["notion"] not in NOT_CERTIFICATES
    return {
        "version": 1,
        "job": {
            "name": spec.name,
            "job_id": data.metadata.get("job_id", ""),
            "seed": spec.seed,
            "sha256": spec.sha256,
            "bpicert": data.metadata.get("version", ""),
            "epsilon": spec.certify.epsilon,
            "delta": spec.certify.delta,
            "delta_cell": spec.delta_cell,
            "samples_per_cell": spec.samples_per_cell,
            "n_required": spec.n_required,
            "n_cells": spec.n_cells,
            "ledger": ledger_text(spec),  # how δ was spent, refinement levels included
            "settle_band": spec.criteria.settle_band,
            "settle_within_min": spec.criteria.settle_within,
            "step_inc_deg": math.degrees(spec.nominal["step_inc"])
            if "step_inc" in spec.nominal
            else None,
            "step_azi_deg": math.degrees(spec.nominal["step_azi"])
            if "step_azi" in spec.nominal
            else None,
            "fidelity": list(spec.fidelity),
            "controller": list(spec.controller),
            "notions": list(spec.lmi.notions),
            "not_proof": sorted(NOT_CERTIFICATES),
            "max_trajectories": MAX_TRAJECTORIES,
            "spec": spec.text,
        },
        "axes": axes,
        "counts": summary["counts"],
        "extents": summary["extents"],
        "lmi": lmi_table,
        "panels": panels,
        "disagreements": {c: disagreements(panels, c) for c in spec.controller},
    }


def _json_for_script(obj: Any) -> str:
    """JSON safe inside <script>: no "</" (a spec text could hold "</script>")."""
    text = json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    return text.replace("</", "<\\/").replace("<!--", "<\\!--")


def render_html(payload: dict[str, Any]) -> str:
    """The page: styles, the data block and the scripts, all inline."""
    title = html.escape(f"bpicert report: {payload['job']['name']}")
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        "<link rel='icon' href='data:,'>"
        f"<title>{title}</title><style>{asset('bpicert.css')}</style></head>"
        "<body><div id='app'></div>"
        f"<script type='application/json' id='bpicert-data'>{_json_for_script(payload)}</script>"
        f"<script>{asset('plot.js')}</script><script>{asset('report.js')}</script>"
        "</body></html>\n"
    )


def write_html_report(data: Certificate, out: Path) -> Path:
    """Write ``out/report.html`` atomically (a temp file renamed into place)."""
    out.mkdir(parents=True, exist_ok=True)
    text = render_html(report_data(data))
    final = out / "report.html"
    tmp = out / f".report.html.tmp-{secrets.token_hex(4)}"
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    return final
