from __future__ import annotations

import math

import pytest

from bpicert.shared.errors import SpecError
from bpicert.shared.units import parse_quantity

DEG = math.pi / 180


@pytest.mark.parametrize(
    ("text", "dim", "expected"),
    [
        ("200 ft/h", "speed", 200 * 0.3048 / 60),
        ("200 ft/hr", "speed", 200 * 0.3048 / 60),
        ("1.0158 m/min", "speed", 1.0158),
        ("8 deg/100ft", "curvature", 8 * DEG / 30.48),
        ("8 deg/100 ft", "curvature", 8 * DEG / 30.48),
        ("1 deg/100ft", "curvature", 5.7261e-4),
        ("-0.5 deg/100ft", "curvature", -0.5 * DEG / 30.48),
        ("4.5809e-3 rad/m", "curvature", 4.5809e-3),
        ("3 deg/30m", "curvature", 3 * DEG / 30),
        ("4.5 min", "time", 4.5),
        ("10 s", "time", 10 / 60),
        ("0.05 s", "time", 8.333e-4),
        ("2 h", "time", 120.0),
        ("30 deg", "angle", math.pi / 6),
        ("0.015 rad", "angle", 0.015),
        ("14.997 ft", "length", 4.5711),
        ("6 s^-1", "frequency", 360.0),
        ("1 1/s", "frequency", 60.0),
        ("2 deg/h", "angular_rate", 2 * DEG / 60),
    ],
)
def test_field_units_convert_to_internal(text: str, dim: str, expected: float) -> None:
    assert parse_quantity(text, dim, field="x") == pytest.approx(expected, rel=2e-4)


@pytest.mark.parametrize(
    ("value", "dim", "fragment"),
    [
        ("200", "speed", "unit is required"),
        (200, "speed", "quoted string"),
        ("200 ft", "speed", "wrong dimension"),
        ("8 ft/h", "curvature", "wrong dimension"),
        ("30 furlongs", "angle", "unknown unit"),
        ("nan deg", "angle", "expected"),
        ("", "time", "expected"),
    ],
)
def test_bad_quantities_name_the_field(value: object, dim: str, fragment: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_quantity(value, dim, field="envelope.rop")
    msg = str(info.value)
    assert msg.startswith("envelope.rop: got ")
    assert fragment in msg
