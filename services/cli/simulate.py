"""``bpicert simulate``: one trajectory (LFM or HFM) with explicit flags, to Parquet."""

from __future__ import annotations

import math
from typing import Any

import click

# flag -> (Batch field, dimension, field unit of the default, meaning); the defaults are the
# paper's Table 3 (bpicert.shared.paper), shown in field units
_QUANTITIES: dict[str, tuple[str, str, str, str]] = {
    "--rop": ("rop", "speed", "ft/h", "V_rop, rate of penetration"),
    "--kdls": ("kdls", "curvature", "deg/100ft", "K_dls, curvature capability"),
    "--drop": ("drop", "curvature", "deg/100ft", "alpha, drop rate (V_dr = alpha sin inc)"),
    "--turn": ("turn", "curvature", "deg/100ft", "V_tr, turn-rate bias"),
    "--inc0": ("inc0", "angle", "deg", "initial inclination"),
    "--azi0": ("azi0", "angle", "deg", "initial azimuth"),
    "--step-inc": ("step_inc", "angle", "rad", "inclination set-point step at t = 0"),
    "--step-azi": ("step_azi", "angle", "rad", "azimuth set-point step at t = 0"),
}
_SI_UNITS = {
    "rop": "m_per_min",
    "kdls": "rad_per_m",
    "drop": "rad_per_m",
    "turn": "rad_per_m",
    "delay": "min",
    "inc0": "rad",
    "azi0": "rad",
    "step_inc": "rad",
    "step_azi": "rad",
}


# HFM flag -> (Actuator field, dimension, field unit of the default, meaning); Table 4 defaults
_HFM_QUANTITIES: dict[str, tuple[str, str, str, str]] = {
    "--t-cycle": ("t_cycle", "time", "s", "HFM drilling-cycle period"),
    "--kp-tf": ("k_p", "frequency", "s^-1", "HFM toolface position-loop gain k_p"),
    "--kvi-tf": ("k_vi", "frequency", "s^-1", "HFM velocity-loop integral gain k_vi"),
    "--ta-tf": ("t_a", "time", "s", "HFM toolface actuator lag T_a"),
    "--w-tf": ("w_tf", "angular_rate", "deg/s", "HFM toolface rate limit"),
}


def _default(name: str, unit: str) -> str:
    from bpicert.shared import paper
    from bpicert.shared.units import format_quantity

    return format_quantity(getattr(paper, name.upper()), unit, digits=6)


def _quantity_options(func: Any) -> Any:
    flags = [*_QUANTITIES.items(), *_HFM_QUANTITIES.items()]
    for flag, (name, dim, unit, meaning) in reversed(flags):
        func = click.option(
            flag,
            default=_default(name, unit),
            show_default=True,
            help=f"{meaning} ({dim.replace('_', ' ')} with its unit)",
        )(func)
    return func


def _write_parquet(result: Any, path: Any, metadata: dict[str, str]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {
        "t_min": result.t,
        "inc_rad": result.inc[0],
        "azi_rad": result.azi[0],
        "ref_inc_rad": [float(result.ref_inc[0])] * result.t.size,
        "ref_azi_rad": [float(result.ref_azi[0])] * result.t.size,
        "u_inc": result.u_inc[0],
        "u_azi": result.u_azi[0],
        "duty": result.duty[0],
        "toolface_rad": result.toolface[0],
    }
    for name, value in sorted(result.extras.items()):
        if getattr(value, "shape", None) == result.inc.shape and name not in cols:
            cols[name] = value[0]
    table = pa.table(cols).replace_schema_metadata({k: v for k, v in metadata.items()})
    pq.write_table(table, path)


def _summary(result: Any, settle_band: float) -> list[str]:
    from bpicert.shared.sim.contract import SampleStatus
    from bpicert.shared.sim.metrics import compute_metrics

    m = compute_metrics(result, settle_band=settle_band)
    status = SampleStatus(int(result.status[0]))
    lines = [f"status: {status.name}"]
    if status != SampleStatus.OK:
        import numpy as np

        finite = result.t[np.isfinite(result.inc[0])]
        lines.append(f"  stopped after t = {finite[-1]:.4g} min; later outputs are NaN")
    for ch, settle, over, theta, ref in (
        ("inclination", m.settle_inc_min, m.overshoot_inc, result.inc, result.ref_inc),
        ("azimuth", m.settle_azi_min, m.overshoot_azi, result.azi, result.ref_azi),
    ):
        final = abs(float(ref[0] - theta[0, -1]))
        s = "not settled" if not math.isfinite(settle[0]) else f"{settle[0]:.4g} min"
        lines.append(
            f"{ch:12s} settle ({settle_band:.0%} band): {s:>12s}   overshoot: {over[0]:7.2%}"
            f"   final error: {final:.3e} rad"
        )
    if result.duty[0].size and float(m.saturated_min[0]) > 0:
        lines.append(f"saturated for {float(m.saturated_min[0]):.4g} min")
    return lines


@click.command("simulate")
@click.option("--fidelity", type=click.Choice(["lfm", "hfm"]), default="lfm", show_default=True)
@click.option("--controller", type=click.Choice(["bpi", "pi"]), default="bpi", show_default=True)
@_quantity_options
@click.option(
    "--delay",
    default=None,
    help="tau_d, measurement delay (time with its unit) [default: --sensor-offset / --rop]",
)
@click.option(
    "--sensor-offset",
    default=None,
    help='d_t, sensor-to-bit distance; the delay is d_t / V_rop [default: "14.997 ft"]',
)
@click.option("--horizon", default="400 min", show_default=True, help="time with its unit")
@click.option("--dt-out", default="1 min", show_default=True, help="output step, time with unit")
@click.option(
    "--gains",
    "gain_set",
    type=click.Choice(["paper-deg", "paper-rad"]),
    default="paper-deg",
    show_default=True,
    help="the paper's Table 3 gains read as acting on errors in degrees (x 180/pi per radian: "
    "responses on the paper's time scale) or in radians as printed (almost nothing moves in "
    "400 min); see docs/model.md §4. --kpi etc. override single gains",
)
@click.option(
    "--kpi",
    type=float,
    default=None,
    help="inclination proportional gain (on errors in rad), >= 0; 0 turns the proportional "
    "action off (an I-only channel), as long as --kii is > 0",
)
@click.option(
    "--kii", type=float, default=None, help="inclination integral gain, 1/min, >= 0 (0: P-only)"
)
@click.option("--kpa", type=float, default=None, help="azimuth proportional gain, >= 0 (0: I-only)")
@click.option(
    "--kia", type=float, default=None, help="azimuth integral gain, 1/min, >= 0 (0: P-only)"
)
@click.option("--compensator-terms", type=int, default=3, show_default=True, help="BPI N_c")
@click.option(
    "--saturate/--no-saturate",
    default=True,
    show_default=True,
    help="clip the duty cycle at 1 with anti-windup (the paper's LFM figures: off)",
)
@click.option(
    "--init", type=click.Choice(["equilibrium", "zero"]), default="equilibrium", show_default=True
)
@click.option(
    "--neutral",
    type=click.Choice(["release", "rotate"]),
    default="release",
    show_default=True,
    help="HFM neutral phase: release the steering force while the toolface keeps tracking "
    "its reference, or rotate the tool (docs/simulation.md §2)",
)
@click.option("--kvp-tf", type=float, default=0.5, show_default=True,
              help="HFM velocity-loop proportional gain k_vp")  # fmt: skip
@click.option("--settle-band", type=float, default=0.1, show_default=True,
              help="settling band for the summary, fraction of the step")  # fmt: skip
@click.option("--out", "out", default="trajectory.parquet", show_default=True,
              type=click.Path(dir_okay=False), help="Parquet file to write")  # fmt: skip
@click.option("--plot", "plot", default=None, type=click.Path(dir_okay=False),
              help="also write a PNG: attitude, duty cycle, toolface")  # fmt: skip
def simulate(**kw: Any) -> None:
    """Simulate one trajectory: a set-point step from (inc0, azi0) by (step-inc, step-azi).

    Every flag with a unit takes a quantity string, e.g. --rop "150 ft/h", --delay "3 min".
    Defaults are the paper's Table 3 (LFM scenario) with its gains read in degrees (the
    reading under which the responses have the paper's time scale: a first run shows the
    controller working, not a loop that barely moves), saturation on, equilibrium start.
    """
    import json

    from bpicert.shared import __version__, paper
    from bpicert.shared.errors import SpecError
    from bpicert.shared.files import atomic_files, check_output_file
    from bpicert.shared.sim.contract import Actuator, Batch, SimOptions
    from bpicert.shared.sim.contract import simulate as run
    from bpicert.shared.units import parse_quantity

    # both outputs are checked before anything runs, and written together at the end
    out = check_output_file("--out", kw["out"])
    plot = check_output_file("--plot", kw["plot"]) if kw["plot"] else None
    if plot is not None and plot.absolute() == out.absolute():
        raise SpecError("--plot", kw["plot"], "another path than --out")
    values: dict[str, float] = {}
    for flag, (name, dim, _, _) in _QUANTITIES.items():
        values[name] = parse_quantity(kw[flag[2:].replace("-", "_")], dim, field=flag)
    horizon = parse_quantity(kw["horizon"], "time", field="--horizon")
    dt_out = parse_quantity(kw["dt_out"], "time", field="--dt-out")
    if values["rop"] <= 0:
        raise SpecError("--rop", kw["rop"], "a positive rate of penetration")
    if values["kdls"] <= 0:
        raise SpecError("--kdls", kw["kdls"], "a positive curvature capability")
    if kw["delay"] is not None and kw["sensor_offset"] is not None:
        raise SpecError(
            "--delay", kw["delay"], "either --delay or --sensor-offset (the delay is d_t / V_rop)"
        )
    if kw["delay"] is not None:
        values["delay"] = parse_quantity(kw["delay"], "time", field="--delay")
        if values["delay"] < 0:
            raise SpecError("--delay", kw["delay"], "a delay >= 0")
    else:
        offset = paper.SENSOR_OFFSET
        if kw["sensor_offset"] is not None:
            offset = parse_quantity(kw["sensor_offset"], "length", field="--sensor-offset")
            if offset < 0:
                raise SpecError("--sensor-offset", kw["sensor_offset"], "a distance >= 0")
        values["delay"] = offset / values["rop"]
    gains = dict(paper.GAIN_SETS[kw["gain_set"]])
    for k in gains:
        if kw[k] is not None:
            if not (math.isfinite(kw[k]) and kw[k] >= 0):
                raise SpecError(f"--{k}", kw[k], "a finite gain >= 0 (a negative gain pushes "
                                "the attitude away from its set-point)")  # fmt: skip
            gains[k] = float(kw[k])
    for channel, (kp, ki) in {"inclination": ("kpi", "kii"), "azimuth": ("kpa", "kia")}.items():
        if gains[kp] == 0 and gains[ki] == 0:
            flag = f"--{kp}" if kw[kp] is not None else f"--{ki}"
            raise SpecError(flag, 0.0, f"a gain > 0 in the {channel} channel (--{kp} or "
                            f"--{ki}); with both 0 it is not controlled at all")  # fmt: skip
    act: dict[str, Any] = {"neutral": kw["neutral"], "k_vp": kw["kvp_tf"]}
    for flag, (name, dim, _, _) in _HFM_QUANTITIES.items():
        text = kw[flag[2:].replace("-", "_")]
        act[name] = parse_quantity(text, dim, field=flag)
        if not act[name] > 0:
            raise SpecError(flag, text, f"a positive {dim.replace('_', ' ')}")
    if not (math.isfinite(act["k_vp"]) and act["k_vp"] >= 0):
        raise SpecError("--kvp-tf", kw["kvp_tf"], "a finite gain >= 0")
    actuator = Actuator(**act)
    try:
        options = SimOptions(
            controller=kw["controller"],
            compensator_terms=kw["compensator_terms"],
            saturate=kw["saturate"],
            init=kw["init"],
            horizon=horizon,
            dt_out=dt_out,
            actuator=actuator,
        )
    except SpecError as exc:  # name the flag, not the dataclass field
        raise SpecError(f"--{exc.field.replace('_', '-')}", exc.value, exc.allowed) from None
    batch = Batch.from_scalars(1, **values, **gains)
    result = run(kw["fidelity"], batch, options)

    params = {f"{k}_{_SI_UNITS[k]}": v for k, v in values.items()}
    params.update(gains)
    params.update(horizon_min=horizon, dt_out_min=dt_out)
    if kw["fidelity"] == "hfm":
        params.update(t_cycle_min=actuator.t_cycle, k_p_per_min=actuator.k_p, k_vp=actuator.k_vp,
                      k_vi_per_min=actuator.k_vi, t_a_min=actuator.t_a,
                      w_tf_rad_per_min=actuator.w_tf)  # fmt: skip
    metadata = {
        "bpicert.version": __version__,
        "bpicert.fidelity": kw["fidelity"],
        "bpicert.controller": kw["controller"],
        "bpicert.compensator_terms": str(kw["compensator_terms"]),
        "bpicert.saturate": str(bool(kw["saturate"])).lower(),
        "bpicert.init": kw["init"],
        "bpicert.gains": kw["gain_set"],
        "bpicert.status": str(int(result.status[0])),
        "bpicert.parameters": json.dumps(params, sort_keys=True),
    }
    if kw["fidelity"] == "hfm":
        metadata["bpicert.neutral"] = actuator.neutral
    label = f"{kw['fidelity'].upper()} {kw['controller'].upper()}"
    with atomic_files([out] + ([plot] if plot is not None else [])) as temps:
        _write_parquet(result, temps[0], metadata)
        if plot is not None:
            from bpicert.shared.report.figures import plot_trajectory

            title = (
                f"{label}, ROP {kw['rop']}, delay {values['delay']:.4g} min, gains "
                f"{kw['gain_set']}, inc0 {kw['inc0']}, step ({kw['step_inc']}, {kw['step_azi']})"
            )
            if kw["fidelity"] == "hfm":
                title += (
                    f"\nneutral phase: {actuator.neutral}, t_cycle {kw['t_cycle']}, "
                    f"k_p {kw['kp_tf']}"
                )
            plot_trajectory(result, temps[1], title=title)
    overridden = [k for k in gains if kw[k] is not None]
    gain_text = kw["gain_set"] + (f" with {', '.join(overridden)} overridden" if overridden else "")
    click.echo(f"{label}: wrote {result.t.size} rows to {kw['out']}")
    click.echo(
        f"gains: {gain_text} (kpi {gains['kpi']:.6g}, kii {gains['kii']:.6g}, "
        f"kpa {gains['kpa']:.6g}, kia {gains['kia']:.6g}); saturation "
        f"{'on' if kw['saturate'] else 'off'}; delay {values['delay']:.4g} min"
    )
    if kw["fidelity"] == "hfm":
        click.echo(
            f"drilling cycle: neutral phase {actuator.neutral}, t_cycle {kw['t_cycle']}, "
            f"k_p {kw['kp_tf']}, k_vp {actuator.k_vp:g}, k_vi {kw['kvi_tf']}, T_a {kw['ta_tf']}, "
            f"rate limit {kw['w_tf']}"
        )
    for line in _summary(result, kw["settle_band"]):
        click.echo(line)
    if plot is not None:
        click.echo(f"plot: {kw['plot']}")
