"""Draw a cell's samples from the job seed, independent of how the cell is split.

Every cell's whole parameter matrix is drawn from its own streams,
``SeedSequence(entropy=seed, spawn_key=(cell, parameter))``, and a unit of work takes a
slice ``[start, stop)`` of it. Drawing parameters is cheap next to simulating, so this
costs nothing and makes the samples (and hence the certificate) identical for any chunk
size, any number of workers and any completion order. One stream per parameter also
keeps the other parameters' draws unchanged when one parameter's distribution changes.
Every fidelity × controller of a cell sees the same samples (common random numbers,
so BPI and PI are compared on the same trajectories).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.mc.envelope import PARAMETERS, Cell
from bpicert.shared.mc.spec import JobSpec
from bpicert.shared.sim.contract import Batch

__all__ = ["cell_samples", "to_batch", "parameter_columns"]

F = NDArray[np.float64]
_INDEX = {name: i for i, name in enumerate(PARAMETERS)}


def cell_samples(
    spec: JobSpec, cell: Cell, start: int = 0, stop: int | None = None
) -> dict[str, F]:
    """Samples ``[start, stop)`` of ``cell``: parameter name → array of shape ``(stop − start,)``.

    Internal units. Region axes are drawn inside the cell's box, every other parameter
    from its envelope distribution (or fixed at its nominal value). ``delay`` is
    ``sensor_offset / rop`` per sample unless the spec gives it.
    """
    n = spec.samples_per_cell
    stop = n if stop is None else stop
    if not 0 <= start <= stop <= n:
        raise ValueError(f"slice [{start}, {stop}) outside the cell's {n} samples")
    out: dict[str, F] = {}
    for name in PARAMETERS:
        if name == "delay" and not spec.delay_sampled:
            continue
        dist = spec.distribution(name)
        if dist.kind == "fixed":
            out[name] = np.full(stop - start, dist.lo)
            continue
        ss = np.random.SeedSequence(entropy=spec.seed, spawn_key=(cell.index, _INDEX[name]))
        u = np.random.default_rng(ss).random(n)[start:stop]
        out[name] = dist.from_uniform(u, cell.box(name))
    if "delay" not in out:
        out["delay"] = out["sensor_offset"] / out["rop"]
    return {name: out[name] for name in PARAMETERS}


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
