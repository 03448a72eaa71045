from __future__ import annotations

import math
from fractions import Fraction

import numpy as np

from bpicert.shared.model.series import euler_number, lpv_parameter, sec_coefficients, sec_truncated


def test_euler_numbers_match_published_values() -> None:
    # OEIS A000364 (|E_2n|) and the odd ones vanish
    assert [euler_number(2 * n) for n in range(8)] == [
        1,
        -1,
        5,
        -61,
        1385,
        -50521,
        2702765,
        -199360981,
    ]
    assert all(euler_number(2 * n + 1) == 0 for n in range(6))


def test_sec_coefficients_match_the_paper() -> None:
    s = sec_coefficients(5)
    assert s == (
        Fraction(1),
        Fraction(1, 2),
        Fraction(5, 24),
        Fraction(61, 720),
        Fraction(277, 8064),
    )


def test_truncated_series_converges_to_sec() -> None:
    beta = np.linspace(-1.2, 1.2, 25)
    err = [np.max(np.abs(sec_truncated(beta, n) - 1 / np.cos(beta))) for n in (2, 4, 8, 16, 30)]
    assert all(a > b for a, b in zip(err[:-1], err[1:], strict=True))
    assert err[-1] < 1e-6


def test_lpv_parameter_is_one_at_horizontal() -> None:
    assert lpv_parameter(0.0, "bpi") == 1.0 and lpv_parameter(0.0, "pi") == 1.0
    assert math.isclose(float(lpv_parameter(1.0, "pi")), 1 / math.cos(1.0))
