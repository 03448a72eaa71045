"""What a checksum cannot prove: that a certificate's values can be right.

The manifest shows that the bytes are the ones written; these checks show that what was
written is possible for its spec, so that a certificate damaged before it was hashed (or a
schema-1 one, which has no manifest) is refused too. Each failed check raises an
:class:`~bpicert.shared.errors.IntegrityError` naming the file, the row and the rule
(docs/certificate.md, "What a reader checks"):

regions.parquet
    one row per cell × fidelity × controller of the spec, no other; ``n`` the spec's
    samples per cell; 0 ≤ ``failures`` ≤ ``n``; ``epsilon`` the spec's ε; 0 < ``delta_cell``
    < 1 and ``ci_level`` = 1 − ``delta_cell``; 0 ≤ ``fail_rate_lo`` ≤ ``fail_rate_hi`` ≤ 1;
    the cell bounds finite, ordered and inside the envelope; a ``certified`` row has no
    failure, at least the zero-failure sample count at (ε, ``delta_cell``) and
    ``fail_rate_hi`` ≤ ε; a ``violated`` row has a failure; ``worst_sample`` is set exactly
    when there is a failure.
samples.parquet
    per regions row exactly ``n`` samples with distinct indices in [0, n), of which
    ``failures`` did not pass; every parameter finite, inside its envelope range and
    (region axes) inside its cell; ``failed_criterion`` set exactly on the failed samples,
    one of the criteria; ``limit_ratio`` ≥ 0 and ≤ 1 exactly on the passed samples; a
    passed sample finished (``sim_status`` ok); a finished sample's errors, overshoots, IAE
    and saturation time finite and ≥ 0, its settling times ≥ 0 (+inf: never settled).
lmi.parquet
    ``problem`` = 0 … P−1 for the spec's P problems; ``notion`` one of the spec's,
    ``status`` an LMI status; a certified problem's β̄ finite in [0, π/2] and a delay
    margin, where given, ≥ 0. From schema 5, each leaf's ``lmi_<notion>_certified``, β̄,
    delay margin and ``_problem`` are the worst over the problems at its cell's corners
    (docs/lmi.md §5), and ``lmi_certified`` is what its counting notions give.

Adaptive refinement (``[refine] levels`` > 0) changes which rows exist and how many
samples a cell holds: rows are keyed by their path id ``cell_id``, the sample-count rules
apply to the leaves (rows with ``leaf`` true), the per-spec counts are not checked, and
the δ ledger is: every row's ``delta_cell`` is the spec's for its ``level`` and they sum
to at most the job's δ (docs/statistics.md §4).

Cost: a few vectorised passes over each column (no per-sample Python).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from bpicert.shared.errors import IntegrityError
from bpicert.shared.mc.criteria import CRITERIA
from bpicert.shared.mc.envelope import PARAMETERS
from bpicert.shared.mc.schema import (
    LMI_CORNERS,
    SCHEMA_VERSION,
    SIM_STATUS,
    WHOLE_CERTIFICATE_LEDGER,
)
from bpicert.shared.mc.verdict import Verdict, required_samples

if TYPE_CHECKING:
    from bpicert.shared.mc.certificate import Certificate
    from bpicert.shared.mc.lmicells import LmiProblem

__all__ = ["check_certificate", "EPS_TOLERANCE"]

#: relative slack on fail_rate_hi ≤ ε: required_samples accepts an N whose ratio is an
#: integer up to 1e-9 relative, which can put the bound a few ulps above ε
EPS_TOLERANCE = 1e-9
#: relative slack on "inside the envelope / the cell" (draws are inverse-CDF images)
_BOX = 1e-12

_REGIONS = (
    "cell",
    "fidelity",
    "controller",
    "n",
    "failures",
    "fail_rate_lo",
    "fail_rate_hi",
    "ci_level",
    "epsilon",
    "delta_cell",
    "verdict",
)
_SAMPLES = ("cell", "sample", "fidelity", "controller", "passed", "failed_criterion", "limit_ratio")
_LMI = ("problem", "notion", "controller", "status")
#: metrics that a finished (sim_status ok) sample has finite and ≥ 0
_FINITE = (
    "max_abs_err_rad",
    "final_err_rad",
    "overshoot",
    "overshoot_inc",
    "overshoot_azi",
    "iae_rad_min",
    "iae_inc_rad_min",
    "iae_azi_rad_min",
    "saturated_min",
)
_SETTLE = ("settle_min", "settle_inc_min", "settle_azi_min")


class _Checker:
    def __init__(self, cert: Certificate) -> None:
        self.cert = cert
        self.spec = cert.spec
        self.root = str(cert.path) if cert.path is not None else "<certificate in memory>"

    def fail(self, name: str, why: str) -> IntegrityError:
        return IntegrityError(f"{self.root}/{name}.parquet: {why}")

    def columns(self, name: str, table: pa.Table, need: tuple[str, ...]) -> None:
        missing = [c for c in need if c not in table.column_names]
        if missing:
            raise self.fail(name, f"lacks the columns {', '.join(missing)}")
        nulls = [c for c in need if table.column(c).null_count and c != "failed_criterion"]
        if nulls:
            raise self.fail(name, f"null values in {', '.join(nulls)}")

    def first(self, name: str, bad: np.ndarray, why: str, where: Callable[[int], str]) -> None:
        """Raise naming the first row where ``bad`` holds (``where(i)`` describes row i)."""
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise self.fail(name, f"row {i} ({where(i)}): {why} ({int(bad.sum())} row(s))")


def _num(table: pa.Table, col: str) -> np.ndarray:
    return table.column(col).to_numpy(zero_copy_only=False).astype(float)


def _strings(table: pa.Table, col: str) -> pa.ChunkedArray:
    c = table.column(col)
    return c.cast(pa.string()) if pa.types.is_dictionary(c.type) else c


def _codes(table: pa.Table, col: str, values: list[str]) -> np.ndarray:
    """Index of each value of a string column in ``values`` (−1: not there); vectorised."""
    import pyarrow.compute as pc

    idx = pc.index_in(_strings(table, col), value_set=pa.array(values, pa.string()))
    return idx.fill_null(-1).to_numpy(zero_copy_only=False).astype(np.int64)


def check_certificate(cert: Certificate) -> None:
    """Raise :class:`IntegrityError` on the first value of ``cert`` that cannot be right.

    Samples still streaming (``merge_units(..., stream=True)``: a writer that must not
    hold the whole job) are not checked here; the reader checks them like any other.
    """
    c = _Checker(cert)
    leaves = _check_regions(c)
    if isinstance(cert.samples, pa.Table):
        _check_samples(c, leaves)
    _check_lmi(c)


def _check_regions(c: _Checker) -> np.ndarray:
    """Check regions.parquet; return the row numbers that hold samples (the leaves)."""
    spec, reg = c.spec, c.cert.regions
    c.columns("regions", reg, _REGIONS)
    cell = _num(reg, "cell").astype(np.int64)
    fid = reg.column("fidelity").to_pylist()
    ctrl = reg.column("controller").to_pylist()
    verdict = np.asarray(reg.column("verdict").to_pylist(), dtype=object)
    refined = bool(spec.refine.levels)
    ids = (
        _strings(reg, "cell_id").to_pylist()
        if "cell_id" in reg.column_names
        else [f"c{i:03d}" for i in cell.tolist()]
    )

    def where(i: int) -> str:
        return f"cell {ids[i]} {fid[i]}/{ctrl[i]}"

    first = c.first
    keys = list(zip(ids if refined else cell.tolist(), fid, ctrl, strict=True))
    seen: set[tuple] = set()
    dup = np.zeros(len(keys), bool)
    for i, key in enumerate(keys):
        dup[i] = key in seen
        seen.add(key)
    first("regions", dup, "a cell × fidelity × controller given twice", where)
    n, k = _num(reg, "n"), _num(reg, "failures")
    if not refined:
        grid = {
            (i, f, g) for i in range(spec.n_cells) for f in spec.fidelity for g in spec.controller
        }
        first(
            "regions",
            np.array([key not in grid for key in keys], bool),
            "not a cell × fidelity × controller of the spec",
            where,
        )
        if len(keys) != len(grid):
            lost = sorted(grid - set(keys))[0]
            raise c.fail(
                "regions",
                f"{len(grid) - len(keys)} cell row(s) missing, e.g. cell "
                f"c{lost[0]:03d} {lost[1]}/{lost[2]}",
            )
        expect = spec.samples_per_cell
        version = int(c.cert.metadata.get("schema_version", WHOLE_CERTIFICATE_LEDGER))
        if version < WHOLE_CERTIFICATE_LEDGER and spec.certify.samples_per_cell is None:
            # written when δ was spread over one map's cells only (schema.py, 2 → 3)
            expect = required_samples(spec.certify.epsilon, spec.certify.delta / spec.n_cells)
        first(
            "regions",
            n != expect,
            f"n differs from the spec's {expect} samples per cell",
            where,
        )
    first("regions", ~((n >= 0) & (n == np.floor(n))), "n is not a count", where)
    first("regions", ~((k >= 0) & (k <= n) & (k == np.floor(k))), "failures outside [0, n]", where)
    eps, dc, lvl = _num(reg, "epsilon"), _num(reg, "delta_cell"), _num(reg, "ci_level")
    first(
        "regions",
        eps != spec.certify.epsilon,
        f"epsilon is not the spec's {spec.certify.epsilon:g}",
        where,
    )
    first("regions", ~((dc > 0) & (dc < 1)), "delta_cell outside (0, 1)", where)
    if refined:
        c.columns("regions", reg, ("cell_id", "level", "leaf"))
        level = _num(reg, "level").astype(np.int64)
        want = np.array([spec.delta_at(int(lv)) for lv in level])
        first(
            "regions",
            ~(np.abs(dc - want) <= 1e-12 * want),
            "delta_cell is not the spec's for the cell's level",
            where,
        )
        if dc.sum() > spec.certify.delta * (1 + 1e-12):
            raise c.fail(
                "regions",
                f"the rows' delta_cell sum to {dc.sum():.6g}, more than δ {spec.certify.delta:g}",
            )
    first("regions", ~(np.abs(lvl - (1 - dc)) <= 1e-12), "ci_level is not 1 − delta_cell", where)
    lo, hi = _num(reg, "fail_rate_lo"), _num(reg, "fail_rate_hi")
    first(
        "regions",
        ~((lo >= 0) & (lo <= hi) & (hi <= 1)),
        "fail_rate_lo/hi not ordered inside [0, 1]",
        where,
    )
    known = sorted(v.value for v in Verdict)
    first("regions", ~np.isin(verdict, known), f"verdict not one of {', '.join(known)}", where)
    certified = verdict == Verdict.CERTIFIED.value
    first("regions", certified & (k > 0), "certified with failures", where)
    need = np.zeros(len(keys))
    for i in np.flatnonzero(certified):
        need[i] = required_samples(float(eps[i]), float(dc[i]))
    first(
        "regions",
        certified & (n < need),
        "certified with fewer samples than ε and delta_cell need",
        where,
    )
    bad_hi = certified & ~(hi <= eps * (1 + EPS_TOLERANCE))
    if bad_hi.any():
        i = int(np.flatnonzero(bad_hi)[0])
        first("regions", bad_hi, f"certified with fail_rate_hi {hi[i]:.6g} > ε {eps[i]:g}", where)
    first(
        "regions",
        (verdict == Verdict.VIOLATED.value) & (k == 0),
        "violated without a failure",
        where,
    )
    if "worst_sample" in reg.column_names:
        unset = reg.column("worst_sample").is_null().to_numpy(zero_copy_only=False)
        first("regions", unset != (k == 0), "worst_sample set without a failure, or missing", where)
    for axis, _ in spec.regions:
        col = PARAMETERS[axis].column
        c.columns("regions", reg, (f"{col}_lo", f"{col}_hi"))
        a, b = _num(reg, f"{col}_lo"), _num(reg, f"{col}_hi")
        d = spec.distribution(axis)
        slack = _BOX * max(abs(d.lo), abs(d.hi), 1e-300)
        inside = np.isfinite(a) & np.isfinite(b) & (a < b) & (a >= d.lo - slack)
        first(
            "regions",
            ~(inside & (b <= d.hi + slack)),
            f"{col} bounds not an interval inside the envelope",
            where,
        )
    if refined:
        return np.flatnonzero(reg.column("leaf").to_numpy(zero_copy_only=False).astype(bool))
    return np.arange(len(keys))


def _check_samples(c: _Checker, leaves: np.ndarray) -> None:
    spec, reg, smp = c.spec, c.cert.regions, c.cert.samples
    param_cols = tuple(p.column for p in PARAMETERS.values())
    c.columns("samples", smp, _SAMPLES + param_cols)
    fids = sorted(set(reg.column("fidelity").to_pylist()))
    ctrls = sorted(set(reg.column("controller").to_pylist()))
    nf, nc = len(fids), len(ctrls)

    # a refined certificate's samples belong to leaves named by path id
    by_id = bool(spec.refine.levels)
    cell_ids = sorted(set(_strings(reg, "cell_id").to_pylist())) if by_id else []

    def key(t: pa.Table) -> np.ndarray:
        f, g = _codes(t, "fidelity", fids), _codes(t, "controller", ctrls)
        cells = _codes(t, "cell_id", cell_ids) if by_id else _num(t, "cell").astype(np.int64)
        code = (cells * nf + f) * nc + g
        return np.where((f < 0) | (g < 0) | (cells < 0), -1, code)

    code, sample = key(smp), _num(smp, "sample")
    passed = smp.column("passed").to_numpy(zero_copy_only=False).astype(bool)

    def where(i: int) -> str:
        r = smp.slice(i, 1).to_pylist()[0]
        cid = r.get("cell_id") or f"c{r['cell']:03d}"
        return f"cell {cid} {r['fidelity']}/{r['controller']} sample {r['sample']}"

    first = c.first
    # the regions row of every sample (−1: none)
    reg_code = key(reg)[leaves]
    order = np.argsort(reg_code)
    sorted_code = reg_code[order]
    if len(sorted_code):
        pos = np.clip(np.searchsorted(sorted_code, code), 0, len(sorted_code) - 1)
        row = np.where(sorted_code[pos] == code, leaves[order][pos], -1)
    else:
        row = np.full(len(code), -1)
    first("samples", row < 0, "a sample of no cell in regions.parquet", where)
    n, k = _num(reg, "n"), _num(reg, "failures")
    counts = np.bincount(row, minlength=len(n))
    fails = np.bincount(row, weights=(~passed).astype(float), minlength=len(n))

    def rwhere(i: int) -> str:
        r = reg.slice(i, 1).to_pylist()[0]
        cid = r.get("cell_id") or f"c{r['cell']:03d}"
        return f"cell {cid} {r['fidelity']}/{r['controller']}"

    bad = np.zeros(len(n), bool)
    bad[leaves] = counts[leaves] != n[leaves]
    first("regions", bad, "n is not the number of its samples in samples.parquet", rwhere)
    bad[leaves] = fails[leaves] != k[leaves]
    first("regions", bad, "failures is not the number of its failed samples", rwhere)
    first(
        "samples",
        ~((sample >= 0) & (sample < n[row]) & (sample == np.floor(sample))),
        "sample index outside [0, n) of its cell",
        where,
    )
    dup = np.zeros(len(code), bool)
    if len(code):
        o = np.lexsort((sample, code))
        same = (code[o][1:] == code[o][:-1]) & (sample[o][1:] == sample[o][:-1])
        dup[o[1:][same]] = True
    first("samples", dup, "a sample given twice", where)
    for name, p in PARAMETERS.items():
        v = _num(smp, p.column)
        first("samples", ~np.isfinite(v), f"{p.column} not finite", where)
        if name == "delay" and not spec.delay_sampled:
            derived = _num(smp, "sensor_offset_m") / _num(smp, "rop_m_per_min")
            off = ~(np.abs(v - derived) <= _BOX * np.abs(derived) + 1e-300)
            first("samples", off, "delay_min is not sensor_offset_m / rop_m_per_min", where)
            continue
        d = spec.distribution(name)
        slack = _BOX * max(abs(d.lo), abs(d.hi), 1e-300)
        first(
            "samples",
            ~((v >= d.lo - slack) & (v <= d.hi + slack)),
            f"{p.column} outside its envelope range",
            where,
        )
    for axis, _ in spec.regions:
        col = PARAMETERS[axis].column
        v, a, b = _num(smp, col), _num(reg, f"{col}_lo")[row], _num(reg, f"{col}_hi")[row]
        slack = _BOX * np.maximum(np.abs(a), np.abs(b))
        first("samples", ~((v >= a - slack) & (v <= b + slack)), f"{col} outside its cell", where)
    has = ~smp.column("failed_criterion").is_null().to_numpy(zero_copy_only=False)
    first("samples", has == passed, "failed_criterion not set exactly on the failed samples", where)
    crit = _codes(smp, "failed_criterion", list(CRITERIA))
    first("samples", has & (crit < 0), "failed_criterion not a criterion", where)
    ratio = _num(smp, "limit_ratio")
    first("samples", ~(ratio >= 0), "limit_ratio negative or NaN", where)
    first("samples", passed != (ratio <= 1), "limit_ratio ≤ 1 is not the same as passed", where)
    ok = np.ones(len(code), bool)
    if "sim_status" in smp.column_names:
        status = _codes(smp, "sim_status", list(SIM_STATUS))
        first("samples", status < 0, "sim_status unknown", where)
        ok = status == 0
        first("samples", passed & ~ok, "passed although the simulation did not finish", where)
    for col in _FINITE:
        if col in smp.column_names:
            v = _num(smp, col)
            first(
                "samples",
                ok & ~(np.isfinite(v) & (v >= 0)),
                f"{col} of a finished sample not finite and ≥ 0",
                where,
            )
    for col in _SETTLE:
        if col in smp.column_names:
            first("samples", ok & ~(_num(smp, col) >= 0), f"{col} negative or NaN", where)


def _refined_problems(c: _Checker) -> int:
    """A refined job's LMI problems: one per distinct corner of its leaves."""
    from bpicert.shared.mc.lmicells import cell_problems
    from bpicert.shared.mc.sampling import tree_of

    spec, reg = c.spec, c.cert.regions
    tree = tree_of(spec)
    leaf = reg.column("leaf").to_numpy(zero_copy_only=False).astype(bool)
    ids = _strings(reg, "cell_id").to_pylist()
    ctrls = reg.column("controller").to_pylist()
    probs = set()
    for i in np.flatnonzero(leaf):
        try:
            cell = tree.cell(ids[i])
        except ValueError:
            raise c.fail(
                "regions", f"row {i}: cell_id {ids[i]!r} is not a cell of the spec"
            ) from None
        probs |= {p for x in spec.lmi.notions for p in cell_problems(spec, cell, ctrls[i], x)}
    return len(probs)


def _upper_corner_problems(c: _Checker) -> int:
    """A certificate older than schema 5: its LMI problems, one per distinct upper corner
    of its cells (leaves, when refined)."""
    from bpicert.shared.mc.lmicells import UPPER, cell_problems
    from bpicert.shared.mc.work import cells_of

    spec = c.spec
    if not spec.refine.levels:
        pairs = [(cell, ctrl) for cell in cells_of(spec) for ctrl in spec.controller]
    else:
        from bpicert.shared.mc.sampling import tree_of

        reg = c.cert.regions
        leaf = reg.column("leaf").to_numpy(zero_copy_only=False).astype(bool)
        ids, ctrls = _strings(reg, "cell_id").to_pylist(), reg.column("controller").to_pylist()
        tree = tree_of(spec)
        pairs = [(tree.cell(ids[i]), ctrls[i]) for i in np.flatnonzero(leaf)]
    return len({
        p for cell, ctrl in pairs for x in spec.lmi.notions
        for p in cell_problems(spec, cell, ctrl, x, corners=(UPPER,))
    })  # fmt: skip


def _check_lmi(c: _Checker) -> None:
    from bpicert.shared.lmi.result import LmiStatus
    from bpicert.shared.mc.lmicells import is_delay_notion
    from bpicert.shared.mc.work import problems_of

    spec, lmi = c.spec, c.cert.lmi
    version = int(c.cert.metadata.get("schema_version", SCHEMA_VERSION))
    if version < LMI_CORNERS:  # one problem per cell and notion, at its upper corner
        want = _upper_corner_problems(c)
    elif not spec.refine.levels:
        want = len(problems_of(spec))
    else:
        want = _refined_problems(c)
    if lmi.num_rows != want:
        raise c.fail("lmi", f"{lmi.num_rows} rows, the spec has {want} LMI problems")
    if not want:
        return
    c.columns("lmi", lmi, _LMI)
    problem = _num(lmi, "problem")
    notion = lmi.column("notion").to_pylist()

    def where(i: int) -> str:
        return f"problem {i}, {notion[i]}"

    c.first("lmi", problem != np.arange(want), f"problem is not 0 … {want - 1} in order", where)
    c.first(
        "lmi",
        _codes(lmi, "notion", list(spec.lmi.notions)) < 0,
        "notion not one of the spec's",
        where,
    )
    known = [s.value for s in LmiStatus]
    status = _codes(lmi, "status", known)
    c.first("lmi", status < 0, f"status not one of {', '.join(known)}", where)
    certified = status == known.index(LmiStatus.CERTIFIED.value)
    if "beta_max_rad" in lmi.column_names:
        beta = _num(lmi, "beta_max_rad")
        plain = np.array([not is_delay_notion(x) for x in notion], bool)
        c.first(
            "lmi",
            certified & plain & ~((beta >= 0) & (beta <= 0.5 * math.pi)),
            "certified with β̄ outside [0, π/2]",
            where,
        )
    if "delay_max_min" in lmi.column_names:
        c.first("lmi", _num(lmi, "delay_max_min") < 0, "a negative delay margin", where)
    if version >= LMI_CORNERS:
        _check_lmi_verdicts(c)


def _check_lmi_verdicts(c: _Checker) -> None:
    """Each leaf's ``lmi_<notion>_*`` are the worst over its cell's problems of that notion
    (docs/lmi.md §5), recomputed from lmi.parquet: a verdict that claims more than the
    problem it names, or than one of the cell's other corners, is refused; so is an
    ``lmi_certified`` that no counting notion supports. Cost: Python per regions row."""
    from bpicert.shared.mc.lmicells import (
        NOT_CERTIFICATES,
        cell_geometry,
        cell_lmi_verdict,
        cell_problems,
        is_delay_notion,
    )
    from bpicert.shared.mc.sampling import tree_of

    spec, reg = c.spec, c.cert.regions
    rows = c.cert.lmi.to_pylist()
    at = {_row_key(r): r for r in rows}
    tree = tree_of(spec)
    leaf = reg.column("leaf").to_pylist() if "leaf" in reg.column_names else [True] * len(reg)
    ids, ctrls = _strings(reg, "cell_id").to_pylist(), reg.column("controller").to_pylist()
    cols = {name: reg.column(name).to_pylist() for name in reg.column_names
            if name.startswith("lmi_")}  # fmt: skip

    def same(x: float | None, y: float) -> bool:
        x = math.nan if x is None else float(x)
        return (math.isnan(x) and math.isnan(y)) or x == y

    for i in np.flatnonzero(np.asarray(leaf, bool)):
        cell = tree.cell(ids[i])
        geo = cell_geometry(spec, cell)
        counted = False
        for notion in spec.lmi.notions:
            key = f"lmi_{notion.replace('-', '_')}"
            got = [at.get(_problem_key(p)) for p in cell_problems(spec, cell, ctrls[i], notion)]
            if any(r is None for r in got):
                raise c.fail("lmi", f"no problem for {notion} at a corner of cell {ids[i]}")
            v = cell_lmi_verdict(geo, notion, got)
            want = {"certified": v.certified, "beta_max_rad": v.beta_max_rad,
                    "delay_max_min": v.delay_max_min,
                    "problem": got[v.binding]["problem"]}  # fmt: skip
            for name, value in want.items():
                col = cols.get(f"{key}_{name}")
                if col is None or not same(col[i], float(value)):
                    raise c.fail(
                        "regions",
                        f"row {i}: {key}_{name} = {None if col is None else col[i]}, its "
                        f"cell's problems give {value} (the worst over its corners)",
                    )
            counts = is_delay_notion(notion) or geo.delay_hi == 0
            counted = counted or (v.certified and counts and notion not in NOT_CERTIFICATES)
        if bool(cols["lmi_certified"][i]) != counted:
            raise c.fail("regions", f"row {i}: lmi_certified is not what its notions give")


def _problem_key(p: LmiProblem) -> tuple:
    q = -1.0 if math.isnan(p.beta_query) else p.beta_query
    return (p.notion, p.controller, p.build_rate, p.kpa, p.kia, p.compensator_terms, q)


def _row_key(r: dict) -> tuple:
    q = r["beta_query_rad"]
    q = -1.0 if q is None or math.isnan(q) else q
    return (r["notion"], r["controller"], r["build_rate_rad_per_min"], r["kpa"],
            r["kia_per_min"], int(r["compensator_terms"]), q)  # fmt: skip
