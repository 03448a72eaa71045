"""Draw a cell's samples from the job seed, independent of how the work is split.

Every cell has one *sequence* of samples (docs/statistics.md §6). A grid cell's sequence
is its own stream: per parameter ``SeedSequence(entropy=seed, spawn_key=(cell,
parameter))``, one uniform per sample mapped through the inverse CDF. A refined cell's
sequence is its parent's first ``N(parent)`` samples that fall inside its box, in order,
followed by its own stream, ``spawn_key=(cell, parameter, *path)`` (numpy's spawn tree:
a child key extends its parent's), drawn inside its box. ``N(parent)`` is the most a
cell at the parent's level is ever sampled to (:meth:`JobSpec.n_cert_at`), a number
fixed by the spec, so a sequence never depends on results: the same for every
fidelity × controller map (common random numbers), for any unit split or worker count.

A unit takes a slice ``[start, stop)`` of a sequence. PCG64 jumps ahead in O(log start)
(:meth:`numpy.random.PCG64.advance`; one 64-bit output per double), so a slice costs its
own length, not the cell's. A refined cell also draws its parent's first ``N(parent)``
samples (memoised per process, a few hundred per cell). One stream per parameter keeps
the other parameters' draws unchanged when one parameter's distribution changes.

Each sample records where it was drawn: ``stream_level`` (the level of the cell whose
own stream drew it — an ancestor of, or the cell itself) and ``stream_index`` (its index
in that stream); with the root cell and the path, this names a trajectory uniquely.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.mc.envelope import PARAMETERS, Cell, CellTree
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.sim.contract import Batch

__all__ = [
    "Draws",
    "cell_samples",
    "cell_draws",
    "child_slots",
    "tree_of",
    "memo",
    "to_batch",
    "parameter_columns",
]

F = NDArray[np.float64]
T = TypeVar("T")
_INDEX = {name: i for i, name in enumerate(PARAMETERS)}
#: refined cells whose parent prefix is kept per process (each a few hundred samples)
_LRU = 512


def memo(spec: JobSpec, key: Any, make: Callable[[], T]) -> T:
    """``make()`` once per spec instance (JobSpec is frozen and holds mappings, so it is
    not hashable: the cache lives in its instance dict)."""
    cache = spec.__dict__.setdefault("_memo", {})
    if key not in cache:
        cache[key] = make()
    return cache[key]


def _lru(spec: JobSpec, key: Any, make: Callable[[], T]) -> T:
    cache: OrderedDict = memo(spec, "_lru", OrderedDict)
    if key in cache:
        cache.move_to_end(key)
        return cache[key]
    value = make()
    cache[key] = value
    if len(cache) > _LRU:
        cache.popitem(last=False)
    return value


def tree_of(spec: JobSpec) -> CellTree:
    """The job's grid and refinement tree (memoised)."""
    return memo(
        spec,
        "tree",
        lambda: CellTree(dict(spec.envelope), spec.regions, spec.refine.axes, spec.refine.levels),
    )


@dataclass(frozen=True)
class Draws:
    """Samples ``(n,)``: parameter name → values (internal units, canonical order), and
    where each was drawn (``stream_level``, ``stream_index``)."""

    params: dict[str, F]
    stream_level: NDArray[np.int8]
    stream_index: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.stream_index.shape[0])

    def take(self, idx: Any) -> Draws:
        return Draws(
            {k: v[idx] for k, v in self.params.items()},
            self.stream_level[idx],
            self.stream_index[idx],
        )

    @staticmethod
    def concat(parts: list[Draws]) -> Draws:
        if len(parts) == 1:
            return parts[0]
        return Draws(
            {k: np.concatenate([p.params[k] for p in parts]) for k in parts[0].params},
            np.concatenate([p.stream_level for p in parts]),
            np.concatenate([p.stream_index for p in parts]),
        )


def _fresh(spec: JobSpec, cell: Cell, start: int, stop: int) -> Draws:
    """Draws ``[start, stop)`` of the cell's own stream, inside its box."""
    n = stop - start
    tree = tree_of(spec)
    out: dict[str, F] = {}
    for name in PARAMETERS:
        if name == "delay" and not spec.delay_sampled:
            continue
        dist = spec.distribution(name)
        if dist.kind == "fixed":
            out[name] = np.full(n, dist.lo)
            continue
        ss = np.random.SeedSequence(
            entropy=spec.seed, spawn_key=(cell.index, _INDEX[name], *cell.path)
        )
        bg = np.random.PCG64(ss)
        if start:
            bg.advance(start)
        u = np.random.Generator(bg).random(n)
        box = cell.box(name)
        x = dist.from_uniform(u, box)
        if cell.path and name in tree.refined and box is not None:
            # a refined box is [lo, hi) unless it reaches its grid cell's top: rounding in
            # the inverse CDF must not put a draw into the neighbour's box
            hi = box[1] if tree.is_upper_closed(cell, name) else np.nextafter(box[1], -np.inf)
            x = np.clip(x, box[0], hi)
        out[name] = x
    if "delay" not in out:
        out["delay"] = out["sensor_offset"] / out["rop"]
    return Draws(
        {name: out[name] for name in PARAMETERS},
        np.full(n, cell.level, np.int8),
        np.arange(start, stop, dtype=np.int64),
    )


def _full(spec: JobSpec, cell: Cell) -> Draws:
    """The cell's first ``N(level)`` samples (what its children take theirs from)."""
    return _lru(
        spec,
        ("full", cell.cell_id),
        lambda: _positions(spec, cell, 0, spec.n_cert_at(cell.level)),
    )


def child_slots(spec: JobSpec, cell: Cell) -> NDArray[np.int64]:
    """For each of the cell's first ``N(level)`` samples, the child whose box holds it
    (shape ``(N(level),)``). The same for every map."""

    def make() -> NDArray[np.int64]:
        draws = _full(spec, cell)
        tree = tree_of(spec)
        return tree.child_index(cell, {a: draws.params[a] for a in tree.refined})

    return _lru(spec, ("slots", cell.cell_id), make)


def _reused(spec: JobSpec, cell: Cell) -> Draws:
    """The parent's first ``N(parent)`` samples that lie in ``cell``, in order."""

    def make() -> Draws:
        parent = tree_of(spec).cell(cell.parent_id)  # type: ignore[arg-type]
        mask = child_slots(spec, parent) == cell.path[-1]
        return _full(spec, parent).take(mask)

    return _lru(spec, ("reused", cell.cell_id), make)


def reused_count(spec: JobSpec, cell: Cell) -> int:
    """How many samples the cell's sequence starts with from its parent (0 at level 0)."""
    return 0 if not cell.path else len(_reused(spec, cell))


def _positions(spec: JobSpec, cell: Cell, start: int, stop: int) -> Draws:
    if not cell.path:
        return _fresh(spec, cell, start, stop)
    head = _reused(spec, cell)
    k = len(head)
    parts = []
    if start < k:
        parts.append(head.take(slice(start, min(stop, k))))
    if stop > k:
        parts.append(_fresh(spec, cell, max(start - k, 0), stop - k))
    return Draws.concat(parts)


def cell_draws(spec: JobSpec, cell: Cell, start: int = 0, stop: int | None = None) -> Draws:
    """Positions ``[start, stop)`` of the cell's sequence, with where each was drawn.

    ``stop`` defaults to, and may not exceed, :meth:`JobSpec.n_cert_at` of the cell's level.
    """
    n = spec.n_cert_at(cell.level)
    stop = n if stop is None else stop
    if not 0 <= start <= stop <= n:
        raise ValueError(f"slice [{start}, {stop}) outside the cell's {n} samples")
    return _positions(spec, cell, start, stop)


def cell_samples(
    spec: JobSpec, cell: Cell, start: int = 0, stop: int | None = None
) -> dict[str, F]:
    """Samples ``[start, stop)`` of ``cell``: parameter name → array of shape ``(stop − start,)``.

    Internal units. Region axes are drawn inside the cell's box, every other parameter
    from its envelope distribution (or fixed at its nominal value). ``delay`` is
    ``sensor_offset / rop`` per sample unless the spec gives it.
    """
    return cell_draws(spec, cell, start, stop).params


def to_batch(params: dict[str, F]) -> Batch:
    """The simulator batch: gains multiplied by ``gain_scale``; sensor_offset not used;
    ``t_cycle`` and ``k_p`` per sample when present (the HFM's, ignored by the LFM)."""
    g = params["gain_scale"]
    return Batch(
        rop=params["rop"],
        kdls=params["kdls"],
        drop=params["drop"],
        turn=params["turn"],
        delay=params["delay"],
        inc0=params["inc0"],
        azi0=params["azi0"],
        step_inc=params["step_inc"],
        step_azi=params["step_azi"],
        kpi=params["kpi"] * g,
        kii=params["kii"] * g,
        kpa=params["kpa"] * g,
        kia=params["kia"] * g,
        t_cycle=params.get("t_cycle"),
        k_p=params.get("k_p"),
    )


def parameter_columns(params: dict[str, F]) -> dict[str, F]:
    """Parameter arrays keyed by their Parquet column names (SI unit in the name)."""
    return {PARAMETERS[name].column: params[name] for name in PARAMETERS}
