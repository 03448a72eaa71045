"""Compare a certificate against a baseline: what regressed (the nightly CI gate).

A regression is

- a schema change: another schema version, or a column of the baseline's tables that
  the new certificate no longer has;
- a cell (cell × fidelity × controller) certified in the baseline and not now, or a
  baseline cell missing or with other bounds (the grid changed);
- an LMI bound that dropped: a problem certified in the baseline and not now, a
  β̄ smaller by more than ``lmi_tol`` rad, a delay margin smaller by more than
  ``delay_rtol`` relative; and a cell LMI-certified in the baseline and not now.

Improvements are not regressions. The result is a list of readable lines; empty means
nothing regressed.
"""

from __future__ import annotations

import math

from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.envelope import PARAMETERS

__all__ = ["compare"]

_LMI_KEY = (
    "notion",
    "controller",
    "build_rate_rad_per_min",
    "kpa",
    "kia_per_min",
    "compensator_terms",
    "beta_query_rad",
)


def _f(x: object) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
    return v


def _key(values: tuple) -> tuple:
    # NaN never equals NaN: normalise it so that keys match
    return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in values)


def compare(
    current: Certificate,
    baseline: Certificate,
    *,
    lmi_tol: float = 1e-3,
    delay_rtol: float = 1e-3,
) -> list[str]:
    """Every regression of ``current`` against ``baseline`` (empty: none)."""
    out: list[str] = []
    # an older schema was upgraded on reading (bpicert.shared.mc.schema): compare columns
    for name in ("samples", "regions", "lmi"):
        now_cols = set(getattr(current, name).column_names)
        gone = [c for c in getattr(baseline, name).column_names if c not in now_cols]
        if gone:
            out.append(f"schema: {name}.parquet lost columns {', '.join(gone[:10])}")

    base_regions, now_regions = baseline.regions_df, current.regions_df
    base_lmi, now_lmi_df = baseline.lmi_df, current.lmi_df
    bounds = [
        c
        for c in base_regions.columns
        if c.endswith(("_lo", "_hi")) and c[:-3] in {p.column for p in PARAMETERS.values()}
    ]
    now = {
        (r["cell"], r["fidelity"], r["controller"]): r for r in now_regions.to_dict("records")
    }
    lmi_cols = [
        c for c in base_regions.columns if c.startswith("lmi_") and c.endswith("_certified")
    ]
    for b in base_regions.to_dict("records"):
        key = (b["cell"], b["fidelity"], b["controller"])
        where = f"cell c{int(b['cell']):03d} {b['fidelity']}/{b['controller']}"
        r = now.get(key)
        if r is None:
            out.append(f"{where}: missing now (the region grid changed)")
            continue
        moved = [c for c in bounds if not math.isclose(_f(b[c]), _f(r.get(c)), rel_tol=1e-12)]
        if moved:
            out.append(f"{where}: bounds changed ({', '.join(moved)}); the region grid changed")
            continue
        if b["verdict"] == "certified" and r["verdict"] != "certified":
            extra = ""
            if r["verdict"] == "violated":
                extra = (
                    f" (failed: {r.get('worst_failed_criterion')}, sample {r.get('worst_sample')})"
                )
            out.append(f"{where}: certified in the baseline, {r['verdict']} now{extra}")
        for c in lmi_cols:
            if b.get(c) is True and r.get(c) is not True:
                out.append(f"{where}: {c} was true in the baseline, not now")

    if "notion" in base_lmi.columns and len(base_lmi):
        have = [c for c in _LMI_KEY if c in base_lmi.columns and c in now_lmi_df.columns]
        now_lmi = {_key(tuple(r[c] for c in have)): r for r in now_lmi_df.to_dict("records")}
        for b in base_lmi.to_dict("records"):
            k = _key(tuple(b[c] for c in have))
            what = (
                f"LMI {b['notion']} {b['controller']} at build rate "
                f"{_f(b.get('build_rate_rad_per_min')):.6g} rad/min"
            )
            r = now_lmi.get(k)
            if r is None:
                out.append(f"{what}: missing now")
                continue
            if b.get("status") == "certified" and r.get("status") != "certified":
                out.append(f"{what}: certified in the baseline, {r.get('status')} now")
                continue
            bb, rb = _f(b.get("beta_max_rad")), _f(r.get("beta_max_rad"))
            if not math.isnan(bb) and (math.isnan(rb) or rb < bb - lmi_tol):
                out.append(
                    f"{what}: beta_max {bb:.6f} rad in the baseline, {rb:.6f} now "
                    f"(tolerance {lmi_tol:g})"
                )
            bd, rd = _f(b.get("delay_max_min")), _f(r.get("delay_max_min"))
            if not math.isnan(bd) and (math.isnan(rd) or rd < bd * (1 - delay_rtol)):
                out.append(f"{what}: delay margin {bd:.6g} min in the baseline, {rd:.6g} now")
    return out
