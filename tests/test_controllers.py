"""The PI/BPI control law of bpicert.shared.sim.controllers against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bpicert.shared.model.plant import virtual_rates
from bpicert.shared.sim.contract import Batch, SimOptions
from bpicert.shared.sim.controllers import (
    compensator_gain,
    control_law,
    equilibrium_integrators,
    integrator_rates,
    saturate,
    toolface_duty,
)
from bpicert.shared.units import DEG, DEG_PER_100FT


def test_compensator_gain_is_one_over_the_truncated_secant() -> None:
    beta = np.array([0.0, 0.3, -0.7, 1.2])
    inc = math.pi / 2 - beta
    kb3 = compensator_gain(inc, SimOptions(saturate=False, controller="bpi", compensator_terms=3))
    np.testing.assert_allclose(kb3, 1 / (1 + beta**2 / 2 + 5 * beta**4 / 24), rtol=1e-15)
    kb1 = compensator_gain(inc, SimOptions(saturate=False, controller="bpi", compensator_terms=1))
    np.testing.assert_array_equal(kb1, 1.0)
    np.testing.assert_array_equal(
        compensator_gain(inc, SimOptions(saturate=False, controller="pi")), 1.0
    )
    # K_b(0) = 1: PI and BPI act identically at horizontal
    assert compensator_gain(np.array([math.pi / 2]), SimOptions(saturate=False))[0] == 1.0


def test_control_law_values() -> None:
    b = Batch.from_scalars(1)
    e_i, e_a, i_i, i_a = (np.array([x]) for x in (0.01, -0.02, 0.5, 0.3))
    inc_m = np.array([math.pi / 3])
    u_i, u_a, sat = control_law(e_i, e_a, i_i, i_a, inc_m, b, SimOptions(saturate=False))
    assert u_i[0] == pytest.approx(0.15 * 0.01 + 0.01 * 0.5)
    beta = math.pi / 2 - math.pi / 3
    kb = 1 / (1 + beta**2 / 2 + 5 * beta**4 / 24)
    assert u_a[0] == pytest.approx(kb * (0.13 * -0.02 + 0.01 * 0.3))
    assert not sat.any()


@pytest.mark.parametrize("controller", ["bpi", "pi"])
def test_equilibrium_integrators_hold_the_attitude_under_disturbances(controller: str) -> None:
    n = 5
    b = Batch.from_scalars(
        n,
        inc0=np.linspace(10, 170, n) * DEG,
        drop=np.linspace(0, 2, n) * DEG_PER_100FT,
        turn=np.linspace(-1, 1, n) * DEG_PER_100FT,
    )
    opts = SimOptions(saturate=False, controller=controller)
    i_i, i_a = equilibrium_integrators(b, opts)
    zero = np.zeros(n)
    u_i, u_a, _ = control_law(zero, zero, i_i, i_a, b.inc0, b, opts)
    d_inc, d_azi = virtual_rates(b.inc0, u_i, u_a, b.rop, b.kdls, b.drop, b.turn)
    np.testing.assert_allclose(d_inc, 0.0, atol=1e-18)
    np.testing.assert_allclose(d_azi, 0.0, atol=1e-18)
    zi, za = equilibrium_integrators(
        b, SimOptions(saturate=False, controller=controller, init="zero")
    )
    assert not zi.any() and not za.any()


def test_saturation_scales_both_controls_together() -> None:
    u_i, u_a = np.array([3.0, 0.3, -0.6]), np.array([4.0, 0.4, 0.8])
    s_i, s_a, sat = saturate(u_i, u_a)
    np.testing.assert_allclose(s_i, [0.6, 0.3, -0.6])
    np.testing.assert_allclose(s_a, [0.8, 0.4, 0.8])
    np.testing.assert_array_equal(sat, [True, False, False])
    # the toolface does not change when saturating
    np.testing.assert_allclose(np.arctan2(s_a, s_i), np.arctan2(u_a, u_i))


def test_conditional_integration_freezes_only_the_winding_channel() -> None:
    e_i, e_a = np.array([0.1, 0.1, -0.1]), np.array([0.1, -0.1, 0.1])
    u_i, u_a = np.array([1.0, 1.0, 1.0]), np.array([1.0, 1.0, 1.0])
    sat = np.array([True, True, False])
    d_i, d_a = integrator_rates(e_i, e_a, u_i, u_a, sat)
    np.testing.assert_array_equal(d_i, [0.0, 0.0, -0.1])  # sample 3 not saturated
    np.testing.assert_array_equal(d_a, [0.0, -0.1, 0.1])  # e·u < 0 unwinds


def test_virtual_control_to_toolface_and_duty() -> None:
    tf, d = toolface_duty(np.array([1.0, 0.0, -0.5, 0.3]), np.array([0.0, 1.0, 0.0, -0.4]))
    np.testing.assert_allclose(tf, [0.0, math.pi / 2, math.pi, math.atan2(-0.4, 0.3)])
    np.testing.assert_allclose(d, [1.0, 1.0, 0.5, 0.5])
    # D cos U_tf = U_inc and D sin U_tf = U_azi: the change of variables of eqs. 4–5
    np.testing.assert_allclose(d * np.cos(tf), [1.0, 0.0, -0.5, 0.3], atol=1e-16)
