"""Envelope distributions, the sampled parameters, the region grid and its refinement tree.

An *envelope* gives each uncertain parameter a distribution (docs/statistics.md): ``uniform``,
truncated ``normal``, ``log_uniform`` or ``fixed``, all in internal units (m, rad, min).
The *region grid* cuts some of these parameters (the region axes) into cells; a cell is
a box of the region axes, and inside a cell those axes are drawn from the envelope's
distribution restricted to the box while every other parameter keeps its envelope
distribution.

With refinement (docs/statistics.md §5) a cell may be split in two along every *refined*
axis, 2^d children, and so on down to a job's ``levels``. A cell is named by its path:
``c003`` is grid cell 3 (level 0), ``c003.2`` its child 2, ``c003.2.1`` that one's child 1;
a child index is in C order over the refined axes (the first refined axis is the most
significant bit, 1 = the upper half). A box is computable from the id alone
(:meth:`CellTree.cell`): along a refined axis a level-l cell is the k-th of 2^l equal
parts of its grid cell (equal in log on a log-uniform axis), computed from the fraction
k / 2^l so that a child's outer edges are bit-for-bit its parent's.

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
    "CellTree",
    "region_cells",
    "parse_cell_id",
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
    """One box of the region grid or of its refinement.

    index : flat index of the grid cell it lies in (C order over the region axes);
    coords : that grid cell's index along each axis; bounds : axis name → (lo, hi) in
    internal units, for every region axis; path : child indices below the grid cell
    (empty at level 0).
    """

    index: int
    coords: tuple[int, ...]
    bounds: tuple[tuple[str, float, float], ...]
    path: tuple[int, ...] = ()

    @property
    def level(self) -> int:
        return len(self.path)

    @property
    def cell_id(self) -> str:
        return f"c{self.index:03d}" + "".join(f".{i}" for i in self.path)

    @property
    def parent_id(self) -> str | None:
        """The parent's id (None at level 0)."""
        if not self.path:
            return None
        return f"c{self.index:03d}" + "".join(f".{i}" for i in self.path[:-1])

    def box(self, axis: str) -> tuple[float, float] | None:
        for name, lo, hi in self.bounds:
            if name == axis:
                return lo, hi
        return None


def parse_cell_id(cell_id: str) -> tuple[int, tuple[int, ...]]:
    """``"c003.2.1"`` → ``(3, (2, 1))``; ``ValueError`` unless in the canonical spelling."""
    head, *rest = cell_id.split(".")
    if len(head) < 4 or head[0] != "c" or not head[1:].isdigit():
        raise ValueError(cell_id)
    index = int(head[1:])
    path = tuple(int(p) for p in rest if p.isdigit())
    if len(path) != len(rest) or f"c{index:03d}" + "".join(f".{i}" for i in path) != cell_id:
        raise ValueError(cell_id)
    return index, path


def _edge(dist: Distribution, lo: float, hi: float, frac: float) -> float:
    """The point at ``frac`` ∈ [0, 1] of [lo, hi]: linear, or geometric on a log axis."""
    if frac <= 0.0:
        return lo
    if frac >= 1.0:
        return hi
    if dist.kind == "log_uniform":
        return math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * frac)
    return lo + (hi - lo) * frac


class CellTree:
    """The grid cells and every cell their refinement can produce, addressed by path.

    Parameters
    ----------
    envelope : parameter → Distribution
    regions : (axis, number of grid cells) in the job's order
    refined : the refined axes (a subset of the region axes, in region order); d of them
        give each split cell 2^d children
    levels : how deep cells may go below the grid
    """

    def __init__(
        self,
        envelope: dict[str, Distribution],
        regions: tuple[tuple[str, int], ...],
        refined: tuple[str, ...] = (),
        levels: int = 0,
    ) -> None:
        self.envelope = envelope
        self.axes = tuple(a for a, _ in regions)
        self.refined = tuple(refined)
        self.levels = levels if refined else 0
        self.grid = region_cells(envelope, regions)
        self._slot = {a: i for i, a in enumerate(self.axes)}

    @property
    def fanout(self) -> int:
        """Children of a split cell (2^d)."""
        return 1 << len(self.refined)

    def root(self, index: int) -> Cell:
        return self.grid[index]

    def cell(self, cell_id: str) -> Cell:
        """The cell named ``cell_id`` (``ValueError`` if it cannot exist in this tree)."""
        index, path = parse_cell_id(cell_id)
        if not 0 <= index < len(self.grid) or any(not 0 <= i < self.fanout for i in path):
            raise ValueError(cell_id)
        if len(path) > self.levels:
            raise ValueError(cell_id)
        return self._descend(self.grid[index], path)

    def _descend(self, root: Cell, path: tuple[int, ...]) -> Cell:
        if not path:
            return root
        d, level = len(self.refined), len(path)
        bounds = list(root.bounds)
        for j, axis in enumerate(self.refined):
            # this axis' index among the 2^level parts of the grid cell
            k = 0
            for i in path:
                k = 2 * k + ((i >> (d - 1 - j)) & 1)
            dist = self.envelope[axis]
            _, lo, hi = root.bounds[self._slot[axis]]
            scale = float(1 << level)
            bounds[self._slot[axis]] = (
                axis,
                _edge(dist, lo, hi, k / scale),
                _edge(dist, lo, hi, (k + 1) / scale),
            )
        return Cell(root.index, root.coords, tuple(bounds), path)

    def children(self, cell: Cell) -> list[Cell]:
        """The 2^d children of ``cell``, in child-index order."""
        root = self.grid[cell.index]
        return [self._descend(root, (*cell.path, i)) for i in range(self.fanout)]

    def midpoints(self, cell: Cell) -> list[float]:
        """Where ``cell`` splits along each refined axis (its children's shared edges)."""
        kids = self.children(cell)
        last = kids[-1]
        # the last child is the upper half on every axis: its lower edges are the midpoints
        return [last.bounds[self._slot[a]][1] for a in self.refined]

    def child_index(self, cell: Cell, values: dict[str, np.ndarray]) -> np.ndarray:
        """Which child of ``cell`` holds each point, shape ``(n,)`` (int).

        ``values`` maps each refined axis to ``(n,)`` values inside the cell; the lower
        half of an axis is [lo, mid), the upper [mid, hi].
        """
        mids = self.midpoints(cell)
        d = len(self.refined)
        n = len(next(iter(values.values()))) if values else 0
        out = np.zeros(n, np.int64)
        for j, (axis, mid) in enumerate(zip(self.refined, mids, strict=True)):
            out |= (np.asarray(values[axis]) >= mid).astype(np.int64) << (d - 1 - j)
        return out

    def is_upper_closed(self, cell: Cell, axis: str) -> bool:
        """True when ``cell`` reaches the top of its grid cell along ``axis`` (closed there)."""
        root = self.grid[cell.index]
        return cell.box(axis)[1] == root.box(axis)[1]  # type: ignore[index]

    def possible_cells(self, level: int) -> int:
        """Cells that can exist at ``level`` over the whole grid: n_cells · 2^(d·level)."""
        return len(self.grid) * (1 << (len(self.refined) * level))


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
