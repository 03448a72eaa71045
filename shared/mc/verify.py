"""Compare a certificate against a baseline: what differs in the jobs, what regressed.

Both certificates have been read (and so checked, docs/certificate.md) before they are
compared; an older schema was upgraded on reading, so columns compare by their current
names. :func:`spec_differences` says first whether the two jobs are the same and, if not,
what differs, section by section of the parsed specs (a change of units or comments alone
is not a difference). :func:`compare` lists the regressions:

- a schema change: a column of the baseline's tables that the new certificate lacks;
- a cell (cell × fidelity × controller) certified in the baseline and not now, or a
  baseline cell missing or with other bounds (the grid changed). With refinement the
  cells are compared by path id: a baseline-certified leaf must be covered now by
  certified leaves — the same leaf, a certified ancestor (the tree is coarser there),
  or descendants that are all certified;
- an LMI bound that dropped: a problem certified in the baseline and not now, a
  β̄ smaller by more than ``lmi_tol`` rad, a delay margin smaller by more than
  ``delay_rtol`` relative; and a cell LMI-certified in the baseline and not now.

Improvements are not regressions. Results are readable lines; empty means nothing
regressed (or, for :func:`spec_differences`, the same job).
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import asdict
from typing import Any

from bpicert.shared.mc.certificate import Certificate
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.spec import JobSpec

__all__ = ["compare", "spec_differences"]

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


def _int(x: object) -> str:
    """A sample or cell index as an integer (pandas hands nullable ints over as floats)."""
    v = _f(x)
    return "—" if math.isnan(v) else str(int(v))


def _key(values: tuple) -> tuple:
    # NaN never equals NaN: normalise it so that keys match
    return tuple("nan" if isinstance(v, float) and math.isnan(v) else v for v in values)


def _norm(x: Any) -> Any:
    """Comparable form of a parsed value (NaN equal to NaN, dataclasses as dicts)."""
    if isinstance(x, float) and math.isnan(x):
        return "nan"
    if hasattr(x, "__dataclass_fields__"):
        return _norm(asdict(x))
    if isinstance(x, dict):
        return {k: _norm(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_norm(v) for v in x]
    return x


def _parsed(spec: JobSpec) -> dict[str, dict[str, Any]]:
    """The parsed spec as section → key → value (internal units), the TOML's layout."""
    out: dict[str, dict[str, Any]] = {
        "": {
            "name": spec.name,
            "seed": spec.seed,
            "fidelity": spec.fidelity,
            "controller": spec.controller,
        },
        "tool": {},
        "gains": {
            "compensator_terms": spec.compensator_terms,
            "saturate": spec.saturate,
            "init": spec.init,
        },
        "scenario": {
            "horizon": spec.horizon,
            "dt_out": spec.dt_out,
            "min_inclination": spec.min_inclination,
        },
        "envelope": dict(spec.envelope),
        "regions": dict(spec.regions),
        "criteria": asdict(spec.criteria),
        "certify": asdict(spec.certify),
        "lmi": asdict(spec.lmi),
        "hfm": asdict(spec.hfm),
        "refine": asdict(spec.refine),
    }
    for name, value in spec.nominal.items():
        out[PARAMETERS[name].section][name] = value
    return {s: {k: _norm(v) for k, v in keys.items()} for s, keys in out.items()}


def _toml(x: Any) -> str:
    if isinstance(x, dict):
        return "{ " + ", ".join(f"{k} = {_toml(v)}" for k, v in x.items()) + " }"
    if isinstance(x, list):
        return "[" + ", ".join(_toml(v) for v in x) + "]"
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, str):
        return json.dumps(x, ensure_ascii=False)
    return repr(x)


#: field units of the spec keys that are not sampled parameters (for showing defaults)
_UNITS = {"horizon": "min", "dt_out": "min", "min_inclination": "deg", "settle_within": "min",
          "max_saturated": "min", "max_abs_err": "rad", "t_a": "s", "k_vi": "s^-1",
          "w_tf": "rev/s"}  # fmt: skip


def _shown(doc: dict[str, Any], section: str, key: str, parsed: Any) -> str:
    """The value as the spec's TOML wrote it or, when it did not, the default it took."""
    from bpicert.shared.units import format_quantity

    table = doc if not section else doc.get(section, {})
    if isinstance(table, dict) and key in table:
        return _toml(table[key])
    if parsed is None:
        return "(not given)"
    p = PARAMETERS.get(key)
    unit = p.field_unit if p is not None and p.dimension is not None else _UNITS.get(key)
    if unit and isinstance(parsed, float) and math.isfinite(parsed):
        return f"(default {format_quantity(parsed, unit, digits=6)})"
    return f"(default {_toml(parsed)})"


def spec_differences(current: JobSpec, baseline: JobSpec) -> list[str]:
    """What differs between two jobs, one line per spec section, values as each TOML gave
    them; ``[]`` when the specs are identical, one line when only their text differs."""
    if current.sha256 == baseline.sha256:
        return []
    now, base = _parsed(current), _parsed(baseline)
    doc_now, doc_base = tomllib.loads(current.text), tomllib.loads(baseline.text)
    lines = []
    for section in now:
        keys = list(dict.fromkeys([*base[section], *now[section]]))
        changed = [k for k in keys if base[section].get(k) != now[section].get(k)]
        if not changed:
            continue
        parts = []
        for k in changed:
            old = _shown(doc_base, section, k, base[section].get(k))
            new = _shown(doc_now, section, k, now[section].get(k))
            parts.append(f"{k} {old} → {new}")
        where = f"[{section}]" if section else "top level"
        lines.append(f"{where}: " + "; ".join(parts))
    if not lines:
        return ["the spec texts differ (comments, formatting or units) but the jobs are the same"]
    return lines


def _cell_id(row: dict) -> str:
    """A row's path id (certificates from before refinement have only ``cell``)."""
    cid = row.get("cell_id")
    return str(cid) if isinstance(cid, str) else f"c{int(row['cell']):03d}"


class _Tree:
    """A certificate's regions rows by (cell id, fidelity, controller), with children."""

    def __init__(self, rows: list[dict]) -> None:
        self.rows = {(_cell_id(r), r["fidelity"], r["controller"]): r for r in rows}
        self.kids: dict[tuple[str, str, str], list[dict]] = {}
        for r in rows:
            parent = r.get("parent")
            if isinstance(parent, str):
                self.kids.setdefault((parent, r["fidelity"], r["controller"]), []).append(r)

    def cover(self, cid: str, fid: str, ctrl: str) -> list[dict]:
        """The leaves now over cell ``cid``: itself, an ancestor, or all its descendants."""
        path = cid.split(".")
        for k in range(len(path), 0, -1):
            r = self.rows.get((".".join(path[:k]), fid, ctrl))
            if r is not None:
                if k < len(path) and not r.get("leaf", True):
                    return []  # an ancestor was split but this cell is not there
                break
        else:
            return []
        if r.get("leaf", True):
            return [r]
        out, todo = [], [r]
        while todo:
            x = todo.pop()
            if x.get("leaf", True):
                out.append(x)
            else:
                todo += self.kids.get((_cell_id(x), fid, ctrl), [])
        return out


def compare(
    current: Certificate,
    baseline: Certificate,
    *,
    lmi_tol: float = 1e-3,
    delay_rtol: float = 1e-3,
) -> list[str]:
    """Every regression of ``current`` against ``baseline`` (empty: none)."""
    out: list[str] = []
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
    now = _Tree(now_regions.to_dict("records"))
    lmi_cols = [
        c for c in base_regions.columns if c.startswith("lmi_") and c.endswith("_certified")
    ]
    for b in base_regions.to_dict("records"):
        cid = _cell_id(b)
        where = f"cell {cid} {b['fidelity']}/{b['controller']}"
        r = now.rows.get((cid, b["fidelity"], b["controller"]))
        if r is not None:
            moved = [c for c in bounds if not math.isclose(_f(b[c]), _f(r.get(c)), rel_tol=1e-12)]
            if moved:
                out.append(f"{where}: bounds changed ({', '.join(moved)}); the region grid changed")
                continue
        if not b.get("leaf", True):
            continue  # a split cell: its leaves carry the verdicts
        cover = now.cover(cid, b["fidelity"], b["controller"])
        if not cover:
            out.append(f"{where}: missing now (the region grid changed)")
            continue
        if b["verdict"] == "certified":
            lost = [x for x in cover if x["verdict"] != "certified"]
            if lost and len(cover) == 1 and _cell_id(cover[0]) == cid:
                x = cover[0]
                extra = ""
                if x["verdict"] == "violated":
                    extra = (
                        f" (failed: {x.get('worst_failed_criterion')}, "
                        f"sample {_int(x.get('worst_sample'))})"
                    )
                out.append(f"{where}: certified in the baseline, {x['verdict']} now{extra}")
            elif lost:
                out.append(
                    f"{where}: certified in the baseline, now covered by {len(cover)} "
                    f"cell(s) of which {len(lost)} not certified ({_cell_id(lost[0])}: "
                    f"{lost[0]['verdict']})"
                )
        for c in lmi_cols:
            if b.get(c) is True and not all(x.get(c) is True for x in cover):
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
                    f"{what}: β̄ {bb:.6f} rad in the baseline, {rb:.6f} rad now "
                    f"(tolerance {lmi_tol:g} rad)"
                )
            bd, rd = _f(b.get("delay_max_min")), _f(r.get("delay_max_min"))
            if not math.isnan(bd) and (math.isnan(rd) or rd < bd * (1 - delay_rtol)):
                out.append(
                    f"{what}: delay margin {bd:.6g} min in the baseline, {rd:.6g} min now"
                )
    return out
