"""Envelope distributions, the sampled parameters, and the region grid of cells.

An *envelope* gives each uncertain parameter a distribution (docs/statistics.md): ``uniform``,
truncated ``normal``, ``log_uniform`` or ``fixed``, all in internal units (m, rad, min).
The *region grid* cuts some of these parameters (the region axes) into cells; a cell is
a box of the region axes, and inside a cell those axes are drawn from the envelope's
distribution restricted to the box while every other parameter keeps its envelope
distribution.

Draws use inverse-CDF sampling of uniform variates, so one ``(n,)`` vector of uniforms
maps to one ``(n,)`` vector of values for any distribution (cheap, deterministic, and the
same for any later split of the ``n`` samples).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "PARAMETERS",
    "Parameter",
    "Distribution",
    "Cell",
    "region_cells",
]

Kind = Literal["uniform", "normal", "log_uniform", "fixed"]
F = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Parameter:
    """A parameter that a job may sample.

    name : key in the job spec; section : the spec section that holds its nominal value;
    dimension : a :data:`bpicert.shared.units.DIMENSIONS` name or ``None`` (plain number);
    column : the Parquet column (SI unit in the name); field_unit : the unit shown in
    reports; positive : whether the whole range must be > 0 (≥ 0 when ``nonneg``).
    """

    name: str
    section: str
    dimension: str | None
    column: str
    field_unit: str
    positive: bool = False
    nonneg: bool = False


#: every parameter a job may give a distribution, in canonical order (the order of
#: draws and of the samples.parquet columns)
PARAMETERS: Final[dict[str, Parameter]] = {
    p.name: p
    for p in (
        Parameter("rop", "tool", "speed", "rop_m_per_min", "ft/h", positive=True),
        Parameter("kdls", "tool", "curvature", "kdls_rad_per_m", "deg/100ft", positive=True),
        Parameter("drop", "tool", "curvature", "drop_rad_per_m", "deg/100ft"),
        Parameter("turn", "tool", "curvature", "turn_rad_per_m", "deg/100ft"),
        Parameter("sensor_offset", "tool", "length", "sensor_offset_m", "ft", nonneg=True),
        Parameter("delay", "tool", "time", "delay_min", "min", nonneg=True),
        Parameter("inc0", "scenario", "angle", "inc0_rad", "deg"),
        Parameter("azi0", "scenario", "angle", "azi0_rad", "deg"),
        Parameter("step_inc", "scenario", "angle", "step_inc_rad", "deg"),
        Parameter("step_azi", "scenario", "angle", "step_azi_rad", "deg"),
        Parameter("kpi", "gains", None, "kpi", "", nonneg=True),
        Parameter("kii", "gains", None, "kii_per_min", "1/min", nonneg=True),
        Parameter("kpa", "gains", None, "kpa", "", nonneg=True),
        Parameter("kia", "gains", None, "kia_per_min", "1/min", nonneg=True),
        Parameter("gain_scale", "gains", None, "gain_scale", "", positive=True),
        # the HFM's drilling cycle and toolface position-loop gain (nominal values in [hfm];
        # appended last so that adding them left every other parameter's stream unchanged)
        Parameter("t_cycle", "hfm", "time", "t_cycle_min", "s", positive=True),
        Parameter("k_p", "hfm", "frequency", "k_p_per_min", "1/s", positive=True),
    )
}


@dataclass(frozen=True, slots=True)
class Distribution:
    """One parameter's distribution, internal units.

    ``uniform`` on [lo, hi]; ``log_uniform`` on [lo, hi] with 0 < lo; ``normal`` with
    ``mean``, ``sd`` truncated to [lo, hi]; ``fixed`` at lo = hi.
    """

    kind: Kind
    lo: float
    hi: float
    mean: float = math.nan
    sd: float = math.nan

    @classmethod
    def fixed(cls, value: float) -> Distribution:
        return cls("fixed", value, value)

    @property
    def width(self) -> float:
        return self.hi - self.lo

    def edges(self, n_cells: int) -> F:
        """Cell edges along this axis, shape ``(n_cells + 1,)``.

        Log-uniform axes are cut geometrically (equal probability per cell), the others
        linearly; the end points are exactly lo and hi.
        """
        if self.kind == "log_uniform":
            e = np.exp(np.linspace(math.log(self.lo), math.log(self.hi), n_cells + 1))
        else:
            e = np.linspace(self.lo, self.hi, n_cells + 1)
        e[0], e[-1] = self.lo, self.hi
        return e

    def from_uniform(self, u: F, box: tuple[float, float] | None = None) -> F:
        """Map uniforms ``u`` in [0, 1), shape ``(n,)``, to draws restricted to ``box``.

        ``box`` (lo, hi) must lie inside [self.lo, self.hi]; ``None`` means the whole
        range. Returns shape ``(n,)``.
        """
        lo, hi = box if box is not None else (self.lo, self.hi)
        u = np.asarray(u, float)
        if self.kind == "fixed":
            return np.full(u.shape, self.lo)
        if self.kind == "uniform":
            return lo + (hi - lo) * u
        if self.kind == "log_uniform":
            return np.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * u)
        # truncated normal by inverse CDF; scipy's truncnorm keeps precision in the tails
        from scipy.stats import truncnorm

        a, b = (lo - self.mean) / self.sd, (hi - self.mean) / self.sd
        x = truncnorm.ppf(u, a, b, loc=self.mean, scale=self.sd)
        return np.clip(np.asarray(x, float), lo, hi)

    def describe(self) -> str:
        if self.kind == "fixed":
            return f"fixed {self.lo:g}"
        if self.kind == "normal":
            return f"normal(mean={self.mean:g}, sd={self.sd:g}) on [{self.lo:g}, {self.hi:g}]"
        return f"{self.kind} [{self.lo:g}, {self.hi:g}]"


@dataclass(frozen=True, slots=True)
class Cell:
    """One box of the region grid.

    index : flat cell index (C order over the region axes); coords : the cell's index
    along each axis; bounds : axis name → (lo, hi) in internal units.
    """

    index: int
    coords: tuple[int, ...]
    bounds: tuple[tuple[str, float, float], ...]

    @property
    def cell_id(self) -> str:
        return f"c{self.index:03d}"

    def box(self, axis: str) -> tuple[float, float] | None:
        for name, lo, hi in self.bounds:
            if name == axis:
                return lo, hi
        return None


def region_cells(
    envelope: dict[str, Distribution], regions: tuple[tuple[str, int], ...]
) -> list[Cell]:
    """All cells of the grid, in flat-index order (C order; the last axis varies fastest).

    With no region axes the whole envelope is one cell.
    """
    axes = [(name, envelope[name].edges(n)) for name, n in regions]
    cells = []
    ranges = [range(len(e) - 1) for _, e in axes]
    for index, coords in enumerate(itertools.product(*ranges)):
        bounds = tuple(
            (name, float(e[i]), float(e[i + 1])) for (name, e), i in zip(axes, coords, strict=True)
        )
        cells.append(Cell(index, tuple(coords), bounds))
    return cells
