"""Figures: one trajectory (any fidelity) and experiment E1. matplotlib, Agg backend.

matplotlib is imported inside the functions, so importing this module is cheap and never
needs a display. Each function writes a PNG and returns its path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.sim.contract import SimResult

__all__ = ["plot_trajectory", "plot_e1"]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _wrap(angle: NDArray[np.float64]) -> NDArray[np.float64]:
    """Into (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(angle, float), 2 * np.pi)


def plot_trajectory(
    result: SimResult, path: str | Path, *, sample: int = 0, title: str | None = None
) -> Path:
    """Attitude (both channels with their references), duty cycle and toolface of one sample.

    Parameters
    ----------
    result : SimResult
        From any simulator. ``inc``, ``azi``, ``duty``, ``toolface`` (n, n_t) on ``t`` (min);
        when ``extras["toolface_actual"]`` (n, n_t) exists (the HFM) it is drawn beside the
        commanded toolface, and so is ``extras["cycle_toolface_actual"]`` (n, n_cycles) on
        ``extras["cycle_t"]`` when present. Toolfaces are shown wrapped into (−180°, 180°].
    path : str or Path
        Where the PNG goes.
    sample : int
        Which sample of the batch.
    title : str, optional
        Figure title.
    """
    plt = _pyplot()
    t = result.t
    deg = 180.0 / math.pi
    fig, axes = plt.subplots(4, 1, figsize=(8, 10), sharex=True, constrained_layout=True)
    for ax, name, theta, ref in (
        (axes[0], "inclination", result.inc[sample], result.ref_inc[sample]),
        (axes[1], "azimuth", result.azi[sample], result.ref_azi[sample]),
    ):
        ax.plot(t, theta * deg, label=f"θ_{name[:3]}")
        ax.axhline(ref * deg, color="k", ls="--", lw=0.8, label="reference")
        ax.set_ylabel(f"{name} (deg)")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[2].plot(t, result.duty[sample], color="tab:green")
    axes[2].set_ylabel("duty cycle D")
    axes[2].grid(alpha=0.3)
    axes[3].plot(t, _wrap(result.toolface[sample]) * deg, label="commanded")
    actual = result.extras.get("toolface_actual")
    if actual is not None and np.shape(actual) == result.inc.shape:
        axes[3].plot(t, _wrap(actual[sample]) * deg, ".", ms=2, label="actual (at output times)")
    # the HFM also reports the direction of the curvature each steer phase delivered
    cyc_t, cyc = result.extras.get("cycle_t"), result.extras.get("cycle_toolface_actual")
    if cyc_t is not None and cyc is not None and np.shape(cyc) == (result.n, np.size(cyc_t)):
        axes[3].plot(cyc_t, _wrap(cyc[sample]) * deg, ".", ms=1.5, color="tab:purple",
                     alpha=0.6, label="delivered, per cycle")  # fmt: skip
    axes[3].set_ylim(-185, 185)
    axes[3].set_ylabel("toolface (deg)")
    axes[3].set_xlabel("t (min)")
    axes[3].legend(loc="best", fontsize=8)
    axes[3].grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    out = Path(path)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_e1(
    t: NDArray[np.float64],
    azimuths: Mapping[str, NDArray[np.float64]],
    errors: Sequence[tuple[str, float]],
    path: str | Path,
) -> Path:
    """E1 (paper Figs. 3–4): azimuth of each model, and the L2 error against N.

    Parameters
    ----------
    t : (n_t,) min
    azimuths : {"nonlinear": (n_t,), "linear": (n_t,), "bilinear-N<k>": (n_t,), …} rad
    errors : [(model, l2_error), …] for ``linear`` and the ``bilinear-N<k>`` models
    path : where the PNG goes
    """
    plt = _pyplot()
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 4.5), constrained_layout=True)
    for name, azi in azimuths.items():
        style = {"nonlinear": dict(color="k", lw=2.0), "linear": dict(ls="--")}.get(name, {})
        ax0.plot(t, azi, label=name, **style)
    ax0.set_xlabel("t (min)")
    ax0.set_ylabel("θ_azi (rad)")
    ax0.set_title("open-loop azimuth, U_inc = U_azi = 0.5")
    ax0.legend(fontsize=7, ncol=2)
    ax0.grid(alpha=0.3)
    bil = [(int(m.split("N")[1]), e) for m, e in errors if m.startswith("bilinear-N")]
    ax1.semilogy([n for n, _ in bil], [e for _, e in bil], "o-", label="bilinear(N)")
    lin = [e for m, e in errors if m == "linear"]
    if lin:
        ax1.axhline(lin[0], color="tab:red", ls="--", label="linear (θ̂ = π/2)")
    ax1.set_xlabel("N (series terms)")
    ax1.set_ylabel("‖θ_NL − θ_model‖₂ (rad·√min)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3, which="both")
    out = Path(path)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
