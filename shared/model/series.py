"""The secant series behind the bilinear model and the BPI compensator.

    sec β = Σ_{n≥0} s_n β^{2n},   s_n = |E_{2n}| / (2n)!

with the Euler numbers E (E_0 = 1, E_2 = −1, E_4 = 5, E_6 = −61, …), computed exactly.
"""

from __future__ import annotations

from fractions import Fraction
from functools import cache
from math import comb, factorial

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["euler_number", "sec_coefficients", "sec_truncated", "bpi_gain", "lpv_parameter"]


@cache
def _euler_even(m: int) -> int:
    """E_{2m} from Σ_{k=0}^{m} C(2m, 2k) E_{2k} = 0 (m ≥ 1), E_0 = 1."""
    if m == 0:
        return 1
    return -sum(comb(2 * m, 2 * k) * _euler_even(k) for k in range(m))


def euler_number(n: int) -> int:
    """The Euler number E_n (zero for odd n), exactly."""
    if n < 0:
        raise ValueError("n must be >= 0")
    return 0 if n % 2 else _euler_even(n // 2)


@cache
def sec_coefficients(n_terms: int) -> tuple[Fraction, ...]:
    """Exact s_0 … s_{n_terms−1}: 1, 1/2, 5/24, 61/720, 277/8064, …"""
    if n_terms < 1:
        raise ValueError("n_terms must be >= 1")
    return tuple(Fraction(abs(euler_number(2 * n)), factorial(2 * n)) for n in range(n_terms))


def sec_truncated(beta: ArrayLike, n_terms: int) -> NDArray[np.float64]:
    """Σ_{n<n_terms} s_n β^{2n} (Horner in β²), elementwise."""
    b2 = np.square(np.asarray(beta, dtype=float))
    out = np.zeros_like(b2)
    for s in reversed(sec_coefficients(n_terms)):
        out = out * b2 + float(s)
    return out


def bpi_gain(beta: ArrayLike, n_terms: int) -> NDArray[np.float64]:
    """The BPI compensator K_b(β) = 1 / Σ_{n<N_c} s_n β^{2n} (paper eq. 20–21)."""
    return 1.0 / sec_truncated(beta, n_terms)


def lpv_parameter(beta: ArrayLike, controller: str, n_terms: int = 3) -> NDArray[np.float64]:
    """p = f(β): the loop gain multiplier of the azimuth loop (docs/lmi.md).

    ``bpi``: 1 / (cos β · Σ_{n<N_c} s_n β^{2n});  ``pi``: 1 / cos β.
    """
    b = np.asarray(beta, dtype=float)
    if controller == "pi":
        return 1.0 / np.cos(b)
    if controller == "bpi":
        return 1.0 / (np.cos(b) * sec_truncated(b, n_terms))
    raise ValueError(f"controller must be 'bpi' or 'pi', got {controller!r}")
