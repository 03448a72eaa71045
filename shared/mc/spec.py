"""The job spec: TOML in field units → a frozen, validated :class:`JobSpec` in m, rad, min.

Layout (docs/jobs.md describes each section)::

    name, seed, fidelity, controller          top level
    [tool]      rop, kdls, drop, turn, sensor_offset, delay      (quantity strings)
    [gains]     kpi, kii, kpa, kia, gain_scale (numbers), compensator_terms, saturate, init
    [scenario]  inc0, azi0, step_inc, step_azi, horizon, dt_out, min_inclination
    [envelope]  param = { uniform = [lo, hi] } | { normal = { mean, sd, lo, hi } }
                      | { log_uniform = [lo, hi] } | { fixed = v }
    [regions]   axis = number of cells     (an axis must have a range in [envelope])
    [criteria]  settle_band, settle_within, max_overshoot, max_abs_err, max_saturated
    [certify]   epsilon, delta, samples_per_cell, chunk
    [lmi]       notions, tol, batch
    [hfm]       neutral, t_cycle, k_p, k_vp, k_vi, t_a, w_tf   (the HFM's drilling cycle)
    [refine]    levels, axes, probe   (adaptive refinement, docs/statistics.md §5)

Nominal values not given default to the paper's Table 3 (LFM scenario). The delay is
``sensor_offset / rop`` per sample unless ``delay`` is given in [tool] or [envelope].

Every problem is collected and raised at once as :class:`SpecErrors`, each one a
:class:`SpecError` naming the dotted field, the value and what is allowed.
"""

from __future__ import annotations

import hashlib
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from bpicert.shared import paper
from bpicert.shared.errors import SpecError, SpecErrors
from bpicert.shared.mc.envelope import PARAMETERS, Distribution
from bpicert.shared.mc.verdict import required_samples
from bpicert.shared.sim.contract import MIN_INCLINATION_RAD, NEUTRAL_SCHEMES, Actuator
from bpicert.shared.units import parse_quantity

__all__ = ["JobSpec", "Criteria", "Certify", "LmiConfig", "Refine", "parse_spec", "load_spec"]

FIDELITIES = ("lfm", "hfm")
CONTROLLERS = ("bpi", "pi")
#: relative cost of one output step: the LFM, and the HFM by drilling-cycle scheme (it
#: resolves every cycle; ``rotate`` integrates the free toolface rotation as well).
#: Measured: 64 smoke-job samples at the default 10 s cycle, HFM time over LFM time
#: (81× and 281× on 2 cores); used for the work limit and the units' relative cost.
STEP_COST = {"lfm": 1.0, "release": 80.0, "rotate": 280.0}

#: nominal values (the paper's Table 3, :mod:`bpicert.shared.paper`), internal units
NOMINAL: Mapping[str, float] = MappingProxyType(
    {
        "rop": paper.ROP,
        "kdls": paper.KDLS,
        "drop": paper.DROP,
        "turn": paper.TURN,
        "sensor_offset": paper.SENSOR_OFFSET,
        "inc0": paper.INC0,
        "azi0": paper.AZI0,
        "step_inc": paper.STEP_INC,
        "step_azi": paper.STEP_AZI,
        **paper.GAINS,
        "gain_scale": 1.0,
        "t_cycle": paper.T_CYCLE,
        "k_p": paper.K_P,
    }
)

_TOP = {
    "name",
    "seed",
    "fidelity",
    "controller",
    "tool",
    "gains",
    "scenario",
    "envelope",
    "regions",
    "criteria",
    "certify",
    "lmi",
    "hfm",
    "refine",
}
_PARAMETER_SECTIONS = ("tool", "gains", "scenario")
_TOOL_EXTRA: set[str] = set()
_GAINS_EXTRA = {"compensator_terms", "saturate", "init"}
_SCENARIO_EXTRA = {"horizon", "dt_out", "min_inclination"}
_CRITERIA = {"settle_band", "settle_within", "max_overshoot", "max_abs_err", "max_saturated"}
_CERTIFY = {"epsilon", "delta", "samples_per_cell", "chunk"}
_LMI = {"notions", "tol", "batch"}
#: the [hfm] keys that take a quantity string -> their dimension (k_vp is a plain number)
_HFM_QUANTITIES = {
    "t_cycle": "time",
    "k_p": "frequency",
    "k_vi": "frequency",
    "t_a": "time",
    "w_tf": "angular_rate",
}
_HFM = {"neutral", "k_vp", *_HFM_QUANTITIES}
_REFINE = {"levels", "axes", "probe"}
#: deepest refinement a job may ask for, and the most cells a grid cell may split into
MAX_LEVELS = 8
MAX_SPLIT_BITS = 24
#: samples of a cell's first stage when refining (docs/statistics.md §5)
DEFAULT_PROBE = 16
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True, slots=True)
class Criteria:
    """Pass/fail criteria per trajectory (docs/statistics.md), internal units.

    settle_band : fraction of the step; settle_within : min; max_overshoot : fraction of
    the step (``inf`` = no limit); max_abs_err : rad (also the simulators' divergence
    bound); max_saturated : min with D saturated (``inf`` = no limit).
    """

    settle_band: float
    settle_within: float
    max_overshoot: float
    max_abs_err: float
    max_saturated: float


@dataclass(frozen=True, slots=True)
class Certify:
    """ε, δ, the samples per cell (derived from ε, δ_cell unless overridden), chunk size."""

    epsilon: float
    delta: float
    samples_per_cell: int | None
    chunk: int


@dataclass(frozen=True, slots=True)
class LmiConfig:
    """LMI notions run per cell, their bisection tolerance (rad), problems per unit."""

    notions: tuple[str, ...]
    tol: float
    batch: int


@dataclass(frozen=True, slots=True)
class Refine:
    """Adaptive refinement: ``levels`` below the grid (0 = none), the refined ``axes``
    (region axes, in region order) and the ``probe`` size (first-stage samples)."""

    levels: int
    axes: tuple[str, ...]
    probe: int


NO_REFINE = Refine(0, (), DEFAULT_PROBE)


@dataclass(frozen=True)
class JobSpec:
    """A validated job, internal units. ``text`` is the exact TOML, ``sha256`` its hash.

    nominal : parameter → value for every parameter of
    :data:`~bpicert.shared.mc.envelope.PARAMETERS` except ``delay`` (present only when
    given); envelope : the sampled parameters → :class:`Distribution` (canonical order);
    regions : (axis, number of cells) in the order given.
    """

    name: str
    seed: int
    fidelity: tuple[str, ...]
    controller: tuple[str, ...]
    nominal: Mapping[str, float]
    envelope: Mapping[str, Distribution]
    regions: tuple[tuple[str, int], ...]
    compensator_terms: int
    saturate: bool
    init: str
    horizon: float
    dt_out: float
    min_inclination: float
    criteria: Criteria
    certify: Certify
    lmi: LmiConfig
    refine: Refine
    text: str
    sha256: str
    source: str = "<spec>"
    #: the HFM's drilling cycle and actuator ([hfm]); t_cycle and k_p may be sampled too
    hfm: Actuator = Actuator()

    @property
    def n_cells(self) -> int:
        return math.prod(n for _, n in self.regions)

    @property
    def n_maps(self) -> int:
        """Fidelity × controller maps: each is a separate family of tests."""
        return len(self.fidelity) * len(self.controller)

    def delta_at(self, level: int) -> float:
        """δ_cell of a level-``level`` cell: the job's δ spread by a union bound over every
        cell that could be evaluated (docs/statistics.md §4)::

            δ / (maps · (levels + 1) · n_cells · 2^(d · level))

        d = refined axes. With ``levels = 0`` this is δ / (maps · n_cells).
        """
        r = self.refine
        bits = len(r.axes) * level
        return self.certify.delta / (self.n_maps * (r.levels + 1) * self.n_cells * 2.0**bits)

    def n_required_at(self, level: int) -> int:
        """Samples that certify ε at :meth:`delta_at` (``level``) with zero failures."""
        return required_samples(self.certify.epsilon, self.delta_at(level))

    def n_cert_at(self, level: int) -> int:
        """Samples a level-``level`` cell is taken to when nothing fails: the certification
        count, or ``certify.samples_per_cell`` when given (below it: inconclusive)."""
        if self.certify.samples_per_cell is not None:
            return self.certify.samples_per_cell
        return self.n_required_at(level)

    def probe_at(self, level: int) -> int:
        """First-stage samples of a refined cell (at most its :meth:`n_cert_at`)."""
        return min(self.refine.probe, self.n_cert_at(level))

    @property
    def delta_cell(self) -> float:
        """δ_cell of a grid (level-0) cell."""
        return self.delta_at(0)

    @property
    def n_required(self) -> int:
        """Samples that certify a grid cell: ε at δ_cell with zero failures."""
        return self.n_required_at(0)

    @property
    def samples_per_cell(self) -> int:
        """Samples of a grid cell when nothing fails (all of them without refinement)."""
        return self.n_cert_at(0)

    @property
    def delay_sampled(self) -> bool:
        """True when delay is given (nominal or distribution), False when derived."""
        return "delay" in self.envelope or "delay" in self.nominal

    def distribution(self, name: str) -> Distribution:
        """The parameter's distribution (a fixed one at its nominal value if not sampled)."""
        if name in self.envelope:
            return self.envelope[name]
        return Distribution.fixed(self.nominal[name])

    def work(self) -> float:
        """Total relative work: samples × output steps × fidelity cost, summed. With
        refinement the most it can be: every cell that could exist sampled in full."""
        steps = self.horizon / self.dt_out
        per = sum(self.step_cost(f) for f in self.fidelity) * len(self.controller)
        return self.max_samples_per_map() * steps * per

    def step_cost(self, fidelity: str) -> float:
        """Relative cost of one output step of one trajectory at ``fidelity``."""
        return STEP_COST["lfm" if fidelity == "lfm" else self.hfm.neutral]

    def max_samples_per_map(self) -> float:
        """Samples of one map, at most: every cell that could exist sampled in full."""
        d = len(self.refine.axes)
        return self.n_cells * sum(
            self.n_cert_at(lv) * 2.0 ** (d * lv) for lv in range(self.refine.levels + 1)
        )


# -- parsing helpers: each returns a value or records a SpecError and returns None ---------


class _Collector:
    def __init__(self) -> None:
        self.errors: list[SpecError] = []

    def add(self, field: str, value: Any, allowed: str) -> None:
        self.errors.append(SpecError(field, value, allowed))

    def run(self, fn: Any, *args: Any, **kw: Any) -> Any:
        try:
            return fn(*args, **kw)
        except SpecError as exc:
            self.errors.append(exc)
            return None

    def table(self, doc: Mapping[str, Any], key: str, allowed: set[str]) -> dict[str, Any]:
        value = doc.get(key, {})
        if not isinstance(value, dict):
            self.add(key, value, "expected a table [" + key + "]")
            return {}
        for k in value:
            if k not in allowed:
                self.add(
                    f"{key}.{k}", value[k], f"unknown key; allowed: {', '.join(sorted(allowed))}"
                )
        return value


def _number(
    c: _Collector,
    field: str,
    value: Any,
    *,
    lo: float = -math.inf,
    lo_open: bool = False,
    hi: float = math.inf,
    hi_open: bool = False,
) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        c.add(field, value, "expected a plain number")
        return None
    v = float(value)
    if not math.isfinite(v):
        c.add(field, value, "expected a finite number")
        return None
    if v < lo or (lo_open and v == lo) or v > hi or (hi_open and v == hi):
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        c.add(field, value, f"expected a number in {lb}{lo:g}, {hi:g}{rb}")
        return None
    return v


def _integer(c: _Collector, field: str, value: Any, lo: int, hi: int) -> int | None:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        c.add(field, value, f"expected an integer in {lo}..{hi}")
        return None
    return value


def _scalar(c: _Collector, field: str, name: str, value: Any) -> float | None:
    """A parameter's value: a quantity string with its dimension, or a plain number."""
    dim = PARAMETERS[name].dimension
    if dim is None:
        return _number(c, field, value)
    return c.run(parse_quantity, value, dim, field=field)


def _names(c: _Collector, field: str, value: Any, allowed: tuple[str, ...]) -> tuple[str, ...]:
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(v, str) for v in items):
        c.add(field, value, f"expected a name or a non-empty list of names from {list(allowed)}")
        return ()
    bad = [v for v in items if v not in allowed]
    if bad:
        c.add(field, bad[0], f"allowed: {list(allowed)}")
        return ()
    if len(set(items)) != len(items):
        c.add(field, value, "each name at most once")
        return ()
    return tuple(items)


def _distribution(c: _Collector, name: str, value: Any) -> Distribution | None:
    field = f"envelope.{name}"
    kinds = (
        "{ uniform = [lo, hi] }, { normal = { mean, sd, lo, hi } }, "
        "{ log_uniform = [lo, hi] } or { fixed = v }"
    )
    if not isinstance(value, dict) or len(value) != 1:
        c.add(field, value, f"expected exactly one of {kinds}")
        return None
    ((kind, arg),) = value.items()
    sub = f"{field}.{kind}"
    if kind == "fixed":
        v = _scalar(c, sub, name, arg)
        return None if v is None else Distribution.fixed(v)
    if kind in ("uniform", "log_uniform"):
        if not isinstance(arg, list) or len(arg) != 2:
            c.add(sub, arg, "expected a list [lo, hi]")
            return None
        lo, hi = (_scalar(c, f"{sub}[{i}]", name, a) for i, a in enumerate(arg))
        if lo is None or hi is None:
            return None
        if hi < lo:
            c.add(field, arg, "an empty range: expected lo ≤ hi")
            return None
        if kind == "log_uniform" and lo <= 0:
            c.add(sub, arg, "log_uniform needs 0 < lo ≤ hi")
            return None
        return Distribution(kind, lo, hi)
    if kind == "normal":
        keys = {"mean", "sd", "lo", "hi"}
        if not isinstance(arg, dict) or set(arg) != keys:
            c.add(sub, arg, "expected { mean = …, sd = …, lo = …, hi = … } (truncated normal)")
            return None
        vals = {k: _scalar(c, f"{sub}.{k}", name, arg[k]) for k in sorted(keys)}
        if any(v is None for v in vals.values()):
            return None
        mean, sd, lo, hi = (float(vals[k]) for k in ("mean", "sd", "lo", "hi"))  # type: ignore[arg-type]
        if not sd > 0:
            c.add(f"{sub}.sd", arg["sd"], "expected a positive standard deviation")
            return None
        if not lo < hi:
            c.add(field, arg, "an empty range: expected lo < hi")
            return None
        if (lo - mean) / sd > 30 or (mean - hi) / sd > 30:
            c.add(field, arg, "the range [lo, hi] must not lie 30 sd away from the mean")
            return None
        return Distribution("normal", lo, hi, mean, sd)
    c.add(field, value, f"unknown distribution {kind!r}; expected one of {kinds}")
    return None


def _range_checks(c: _Collector, name: str, field: str, dist: Distribution, shown: Any) -> None:
    p = PARAMETERS[name]
    if p.positive and dist.lo <= 0:
        c.add(field, shown, f"{name} must be positive (> 0) everywhere")
    if p.nonneg and dist.lo < 0:
        c.add(field, shown, f"{name} must be ≥ 0 everywhere")


def _time(
    c: _Collector, table: Mapping[str, Any], section: str, key: str, default: float,
    *, positive: bool = True,
) -> float | None:  # fmt: skip
    """``table[key]`` as a time (min), ``default`` when absent; > 0 (or ≥ 0) required."""
    if key not in table:
        return default
    field = f"{section}.{key}"
    v = c.run(parse_quantity, table[key], "time", field=field)
    if v is not None and (v <= 0 if positive else v < 0):
        c.add(field, table[key], "expected a positive time" if positive else "expected a time ≥ 0")
        return None
    return v


# -- one parser per section: each records its SpecErrors on the collector --------------------


def _top(
    c: _Collector, doc: Mapping[str, Any]
) -> tuple[Any, Any, tuple[str, ...], tuple[str, ...]]:
    """name, seed, fidelity, controller (and unknown top-level keys)."""
    for k in doc:
        if k not in _TOP:
            c.add(k, doc[k], f"unknown key; allowed: {', '.join(sorted(_TOP))}")
    name = doc.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        c.add("name", name, "expected a name of letters, digits, '_', '.', '-' (≤ 64 chars)")
    seed = _integer(c, "seed", doc.get("seed"), 0, 2**63 - 1)
    fidelity = _names(c, "fidelity", doc.get("fidelity", "lfm"), FIDELITIES)
    controller = _names(c, "controller", doc.get("controller", ["bpi", "pi"]), CONTROLLERS)
    return name, seed, fidelity, controller


def _nominal(c: _Collector, sections: Mapping[str, Mapping[str, Any]]) -> dict[str, float]:
    """Nominal values: Table 3 (:data:`NOMINAL`) overridden by [tool], [gains], [scenario]."""
    nominal: dict[str, float] = dict(NOMINAL)
    for section, table in sections.items():
        for key, value in table.items():
            if key not in PARAMETERS or PARAMETERS[key].section != section:
                continue
            field = f"{section}.{key}"
            v = _scalar(c, field, key, value)
            if v is not None:
                _range_checks(c, key, field, Distribution.fixed(v), value)
                nominal[key] = v
    return nominal


def _loop_options(c: _Collector, gains: Mapping[str, Any]) -> tuple[Any, Any, Any]:
    """compensator_terms, saturate, init of [gains]."""
    nc = _integer(
        c, "gains.compensator_terms", gains.get("compensator_terms", paper.COMPENSATOR_TERMS), 1, 30
    )
    saturate = gains.get("saturate", True)
    if not isinstance(saturate, bool):
        c.add("gains.saturate", saturate, "expected true or false")
    init = gains.get("init", "equilibrium")
    if init not in ("equilibrium", "zero"):
        c.add("gains.init", init, "allowed: 'equilibrium', 'zero'")
    return nc, saturate, init


def _run_options(c: _Collector, scenario: Mapping[str, Any]) -> tuple[Any, Any, float]:
    """horizon, dt_out, min_inclination of [scenario]."""
    horizon = _time(c, scenario, "scenario", "horizon", paper.HORIZON)
    dt_out = _time(c, scenario, "scenario", "dt_out", 1.0)
    if horizon is not None and dt_out is not None and dt_out > horizon:
        c.add("scenario.dt_out", scenario.get("dt_out"), "expected an output step ≤ the horizon")
    min_inc = MIN_INCLINATION_RAD
    if "min_inclination" in scenario:
        field = "scenario.min_inclination"
        v = c.run(parse_quantity, scenario["min_inclination"], "angle", field=field)
        if v is not None and not 0 < v < math.pi / 4:
            c.add(field, scenario["min_inclination"], "expected an angle in (0, 45 deg)")
        elif v is not None:
            min_inc = v
    return horizon, dt_out, min_inc


def _envelope(c: _Collector, env_raw: Mapping[str, Any]) -> dict[str, Distribution]:
    """The sampled parameters, in canonical order whatever the file's order."""
    envelope: dict[str, Distribution] = {}
    for key in PARAMETERS:
        if key in env_raw:
            d = _distribution(c, key, env_raw[key])
            if d is not None:
                _range_checks(c, key, f"envelope.{key}", d, env_raw[key])
                envelope[key] = d
    return envelope


def _delay_source(c: _Collector, tool: Mapping[str, Any], env_raw: Mapping[str, Any]) -> None:
    """The delay is given (``delay``) or derived (``sensor_offset / rop``), never both."""
    given = [f"{s}.{k}" for s, t in (("tool", tool), ("envelope", env_raw)) for k in ("delay",)
             if k in t]  # fmt: skip
    offset = [f"{s}.{k}" for s, t in (("tool", tool), ("envelope", env_raw))
              for k in ("sensor_offset",) if k in t]  # fmt: skip
    if given and offset:
        c.add(
            given[0],
            f"both {given[0]} and {offset[0]}",
            "either a delay or a sensor offset (the delay is then sensor_offset / rop), not both",
        )


def _controlled(c: _Collector, nominal: Mapping[str, float], envelope: Mapping[str, Any]) -> None:
    """Zero gains are allowed (a P-only or I-only channel), a channel with none is not."""
    for channel, (kp, ki) in {"inclination": ("kpi", "kii"), "azimuth": ("kpa", "kia")}.items():
        hi = [envelope[k].hi if k in envelope else nominal[k] for k in (kp, ki)]
        if max(hi) <= 0:
            where = f"envelope.{kp}" if kp in envelope else f"gains.{kp}"
            c.add(
                where,
                f"{kp} = {ki} = 0",
                f"a gain > 0 in the {channel} channel ({kp} or {ki}); with both 0 it is not "
                "controlled at all",
            )


def _inclination_domain(
    c: _Collector, nominal: Mapping[str, float], envelope: Mapping[str, Distribution],
    min_inc: float,
) -> None:  # fmt: skip
    """The kinematic model is singular at θ_inc → 0 and π: the envelope must stay clear."""
    inc0 = envelope.get("inc0", Distribution.fixed(nominal["inc0"]))
    step = envelope.get("step_inc", Distribution.fixed(nominal["step_inc"]))
    field = "envelope.inc0" if "inc0" in envelope else "scenario.inc0"
    lo = min(inc0.lo, inc0.lo + step.lo)
    hi = max(inc0.hi, inc0.hi + step.hi)
    if lo < min_inc:
        c.add(
            field,
            f"{math.degrees(lo):.4g} deg (inc0 + step_inc at its lowest)",
            f"the inclination must stay ≥ {math.degrees(min_inc):.4g} deg (model singular at 0)",
        )
    if hi > math.pi - min_inc:
        c.add(
            field,
            f"{math.degrees(hi):.4g} deg (inc0 + step_inc at its highest)",
            f"the inclination must stay ≤ {180 - math.degrees(min_inc):.4g} deg",
        )


def _regions(
    c: _Collector, raw: Mapping[str, Any], envelope: Mapping[str, Distribution],
    env_raw: Mapping[str, Any],
) -> tuple[tuple[str, int], ...]:  # fmt: skip
    """The map's axes in the order given; each must be sampled over a range."""
    regions: list[tuple[str, int]] = []
    for key, value in raw.items():
        field = f"regions.{key}"
        n = _integer(c, field, value, 1, 1000)
        if n is None:
            continue
        d = envelope.get(key)
        if d is None:
            if key not in env_raw:  # else its distribution was refused already
                sampled = sorted(envelope) or "none"
                c.add(
                    field, key, f"a region axis must be sampled in [envelope]; sampled: {sampled}"
                )
            continue
        if d.kind == "fixed" or d.width <= 0:
            c.add(field, key, f"a region axis needs a range in [envelope], not {d.describe()}")
            continue
        regions.append((key, n))
    return tuple(regions)


def _criteria(c: _Collector, crit: Mapping[str, Any], horizon: float | None) -> Criteria:
    settle_band = _number(
        c, "criteria.settle_band", crit.get("settle_band", 0.1), lo=0, lo_open=True, hi=1
    )
    settle_within = _time(c, crit, "criteria", "settle_within", horizon or paper.HORIZON)
    if settle_within is not None and horizon is not None and settle_within > horizon:
        c.add(
            "criteria.settle_within",
            crit.get("settle_within"),
            "expected a time ≤ scenario.horizon",
        )
    max_overshoot = math.inf
    if "max_overshoot" in crit:
        max_overshoot = _number(c, "criteria.max_overshoot", crit["max_overshoot"], lo=0) or 0.0
    max_abs_err = 0.5
    if "max_abs_err" in crit:
        v = c.run(parse_quantity, crit["max_abs_err"], "angle", field="criteria.max_abs_err")
        if v is not None and v <= 0:
            c.add("criteria.max_abs_err", crit["max_abs_err"], "expected a positive angle")
        elif v is not None:
            max_abs_err = v
    max_sat = _time(c, crit, "criteria", "max_saturated", math.inf, positive=False)
    return Criteria(
        float(settle_band or 0.0), float(settle_within or 0.0), float(max_overshoot),
        max_abs_err, float(max_sat if max_sat is not None else 0.0),
    )  # fmt: skip


def _certify(c: _Collector, cert: Mapping[str, Any]) -> Certify:
    eps = _number(
        c, "certify.epsilon", cert.get("epsilon", 0.05), lo=0, lo_open=True, hi=1, hi_open=True
    )
    delta = _number(
        c, "certify.delta", cert.get("delta", 1e-2), lo=0, lo_open=True, hi=1, hi_open=True
    )
    spc = None
    if "samples_per_cell" in cert:
        spc = _integer(c, "certify.samples_per_cell", cert["samples_per_cell"], 0, 10**7)
    chunk = _integer(c, "certify.chunk", cert.get("chunk", 256), 1, 10**7)
    return Certify(float(eps or 0.05), float(delta or 1e-2), spc, int(chunk or 1))


def _lmi(c: _Collector, raw: Mapping[str, Any]) -> LmiConfig:
    from bpicert.shared.lmi.result import NOTIONS

    notions: tuple[str, ...] = ()
    if "notions" in raw:
        names = raw["notions"]
        notions = () if names == [] else _names(c, "lmi.notions", names, tuple(NOTIONS))
    tol = _number(c, "lmi.tol", raw.get("tol", 1e-4), lo=1e-8, hi=0.1)
    batch = _integer(c, "lmi.batch", raw.get("batch", 4), 1, 1000)
    return LmiConfig(notions, float(tol or 1e-4), int(batch or 1))


def _hfm(c: _Collector, raw: Mapping[str, Any]) -> Actuator:
    """[hfm]: neutral-phase scheme and actuator constants (Table 4 defaults). Accepted, and
    without effect, in an LFM-only job; its values are checked either way."""
    values: dict[str, Any] = {}
    neutral = raw.get("neutral", NEUTRAL_SCHEMES[0])
    if neutral not in NEUTRAL_SCHEMES:
        c.add("hfm.neutral", neutral, f"allowed: {', '.join(map(repr, NEUTRAL_SCHEMES))}")
    else:
        values["neutral"] = neutral
    for key, dim in _HFM_QUANTITIES.items():
        if key in raw:
            field = f"hfm.{key}"
            v = c.run(parse_quantity, raw[key], dim, field=field)
            if v is not None and not (math.isfinite(v) and v > 0):
                c.add(field, raw[key], f"expected a positive {dim.replace('_', ' ')}")
            elif v is not None:
                values[key] = v
    if "k_vp" in raw:
        v = _number(c, "hfm.k_vp", raw["k_vp"], lo=0)
        if v is not None:
            values["k_vp"] = v
    return Actuator(**values)
def _refine(c: _Collector, raw: Mapping[str, Any], regions: tuple[tuple[str, int], ...]) -> Refine:
    """[refine]: levels (0 = the grid alone), axes (default: every region axis), probe."""
    levels = _integer(c, "refine.levels", raw.get("levels", 0), 0, MAX_LEVELS)
    probe = _integer(c, "refine.probe", raw.get("probe", DEFAULT_PROBE), 1, 10_000)
    region_axes = tuple(a for a, _ in regions)
    axes = region_axes
    if "axes" in raw:
        named = _names(c, "refine.axes", raw["axes"], region_axes)
        axes = tuple(a for a in region_axes if a in named)  # canonical: region order
    if levels and not region_axes:
        c.add("refine.levels", levels, "refinement splits region axes: give [regions] first")
    elif levels and len(axes) * levels > MAX_SPLIT_BITS:
        c.add(
            "refine.levels",
            levels,
            f"at most {MAX_SPLIT_BITS} halvings per grid cell (levels × refined axes); "
            f"{len(axes)} axes × {levels} levels is {len(axes) * levels}",
        )
    if levels is None or probe is None:
        return NO_REFINE
    return Refine(levels, axes if levels else (), probe)


def _check_work(spec: JobSpec, max_work: float) -> None:
    """Refuse a job whose :meth:`JobSpec.work` exceeds ``max_work``, naming what drives it."""
    if spec.work() <= max_work:
        return
    driver = (
        "certify.samples_per_cell"
        if spec.certify.samples_per_cell is not None
        else "certify.epsilon"
    )
    cells = f"{spec.n_cells} cells × {spec.samples_per_cell} samples"
    if spec.refine.levels:
        driver = "refine.levels"
        samples = spec.max_samples_per_map()
        cells = (
            f"{spec.n_cells} grid cells refined {spec.refine.levels} levels: at most "
            f"{samples:.3g} samples per map"
        )
    raise SpecErrors(
        [
            SpecError(
                driver,
                f"{spec.work():.3g} units of work ({cells} × "
                f"{spec.horizon / spec.dt_out:g} steps × "
                f"{len(spec.fidelity)} fidelities × {len(spec.controller)} controllers)",
                f"at most {max_work:.3g}: fewer samples or cells, fewer levels, a shorter "
                "horizon or a larger dt_out",
            )
        ]
    )


def parse_spec(text: str, *, source: str = "<spec>", max_work: float | None = None) -> JobSpec:
    """Parse and validate a job spec (docs/jobs.md describes every section).

    Parameters
    ----------
    text : str
        The TOML text.
    source : str
        Where it came from (shown in messages about the file as a whole).
    max_work : float, optional
        Refuse jobs whose :meth:`JobSpec.work` (samples × output steps × fidelity cost)
        exceeds this.

    Raises
    ------
    SpecErrors
        Every problem found, each naming its dotted field.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SpecErrors([SpecError("spec", source, f"not valid TOML: {exc}")]) from None
    c = _Collector()
    name, seed, fidelity, controller = _top(c, doc)
    keys = {s: {n for n, p in PARAMETERS.items() if p.section == s} for s in _PARAMETER_SECTIONS}
    tool = c.table(doc, "tool", keys["tool"] | _TOOL_EXTRA)
    gains = c.table(doc, "gains", keys["gains"] | _GAINS_EXTRA)
    scenario = c.table(doc, "scenario", keys["scenario"] | _SCENARIO_EXTRA)
    nominal = _nominal(c, {"tool": tool, "gains": gains, "scenario": scenario})
    nc, saturate, init = _loop_options(c, gains)
    horizon, dt_out, min_inc = _run_options(c, scenario)
    env_raw = c.table(doc, "envelope", set(PARAMETERS))
    envelope = _envelope(c, env_raw)
    _delay_source(c, tool, env_raw)
    _controlled(c, nominal, envelope)
    _inclination_domain(c, nominal, envelope, min_inc)
    regions = _regions(c, c.table(doc, "regions", set(PARAMETERS)), envelope, env_raw)
    criteria = _criteria(c, c.table(doc, "criteria", _CRITERIA), horizon)
    certify = _certify(c, c.table(doc, "certify", _CERTIFY))
    lmi = _lmi(c, c.table(doc, "lmi", _LMI))
    hfm = _hfm(c, c.table(doc, "hfm", _HFM))
    # the cycle length and position-loop gain are parameters too ([envelope] may sample them)
    nominal.update(t_cycle=hfm.t_cycle, k_p=hfm.k_p)
    refine = _refine(c, c.table(doc, "refine", _REFINE), regions)
    if c.errors:
        raise SpecErrors(c.errors)
    spec = JobSpec(
        name=str(name),
        seed=int(seed),  # type: ignore[arg-type]
        fidelity=fidelity,
        controller=controller,
        nominal=MappingProxyType(nominal),
        envelope=MappingProxyType(envelope),
        regions=regions,
        compensator_terms=int(nc),  # type: ignore[arg-type]
        saturate=bool(saturate),
        init=str(init),
        horizon=float(horizon),  # type: ignore[arg-type]
        dt_out=float(dt_out),  # type: ignore[arg-type]
        min_inclination=min_inc,
        criteria=criteria,
        certify=certify,
        lmi=lmi,
        refine=refine,
        text=text,
        sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        source=source,
        hfm=hfm,
    )
    if max_work is not None:
        _check_work(spec, max_work)
    return spec


def load_spec(path: str | Path, *, max_work: float | None = None) -> JobSpec:
    """Read and parse a job spec file; an unreadable file is a SpecError on ``spec``."""
    p = Path(path)
    try:
        text = p.read_bytes().decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SpecErrors(
            [
                SpecError(
                    "spec", str(p), f"a readable UTF-8 TOML file ({exc.__class__.__name__}: {exc})"
                )
            ]
        ) from None
    return parse_spec(text, source=str(p), max_work=max_work)
