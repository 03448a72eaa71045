"""Quantity strings at the boundary, converted once to internal units.

Internal units (docs/model.md §1): metres, radians, minutes. Users write field units::

    >>> parse_quantity("200 ft/h", "speed", field="rop")   # m/min
    1.016
    >>> round(parse_quantity("8 deg/100ft", "curvature", field="kdls"), 10)  # rad/m
    0.0045809167
    >>> parse_quantity("4.5 min", "time", field="delay")
    4.5

A small purpose-built parser instead of pint: pint treats angles as dimensionless (so
"30 ft/h" would pass as a curvature check for "30 deg/h") and reads "deg/100ft" as
deg·ft, both wrong for drilling units.
"""

from __future__ import annotations

import math
import re
from typing import Final

from bpicert.shared.errors import SpecError

__all__ = ["DIMENSIONS", "parse_quantity", "format_quantity", "UNITS", "FT", "DEG", "DEG_PER_100FT"]

FT: Final = 0.3048  # m
DEG: Final = math.pi / 180.0  # rad
DEG_PER_100FT: Final = DEG / (100.0 * FT)  # rad/m

# dimension vector: (length, angle, time)
_Dim = tuple[int, int, int]

# unit name -> (factor to internal unit, dimension)
UNITS: Final[dict[str, tuple[float, _Dim]]] = {
    "m": (1.0, (1, 0, 0)),
    "meter": (1.0, (1, 0, 0)),
    "metre": (1.0, (1, 0, 0)),
    "km": (1000.0, (1, 0, 0)),
    "cm": (0.01, (1, 0, 0)),
    "ft": (0.3048, (1, 0, 0)),
    "foot": (0.3048, (1, 0, 0)),
    "feet": (0.3048, (1, 0, 0)),
    "in": (0.0254, (1, 0, 0)),
    "rad": (1.0, (0, 1, 0)),
    "radian": (1.0, (0, 1, 0)),
    "deg": (math.pi / 180.0, (0, 1, 0)),
    "degree": (math.pi / 180.0, (0, 1, 0)),
    "°": (math.pi / 180.0, (0, 1, 0)),
    "rev": (2.0 * math.pi, (0, 1, 0)),
    "min": (1.0, (0, 0, 1)),
    "minute": (1.0, (0, 0, 1)),
    "s": (1.0 / 60.0, (0, 0, 1)),
    "sec": (1.0 / 60.0, (0, 0, 1)),
    "ms": (1.0 / 60000.0, (0, 0, 1)),
    "h": (60.0, (0, 0, 1)),
    "hr": (60.0, (0, 0, 1)),
    "hour": (60.0, (0, 0, 1)),
    "d": (1440.0, (0, 0, 1)),
    "day": (1440.0, (0, 0, 1)),
}

#: named dimensions -> (dimension vector, internal unit shown in messages, example)
DIMENSIONS: Final[dict[str, tuple[_Dim, str, str]]] = {
    "length": ((1, 0, 0), "m", '"14.997 ft"'),
    "angle": ((0, 1, 0), "rad", '"30 deg"'),
    "time": ((0, 0, 1), "min", '"4.5 min"'),
    "speed": ((1, 0, -1), "m/min", '"200 ft/h"'),
    "curvature": ((-1, 1, 0), "rad/m", '"8 deg/100ft"'),
    "angular_rate": ((0, 1, -1), "rad/min", '"2 deg/h"'),
    "frequency": ((0, 0, -1), "1/min", '"1 s^-1"'),
}

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_HEAD = re.compile(rf"^\s*({_NUMBER})\s*(.*?)\s*$")
# one factor of a unit expression: optional number (as in deg/100ft), a name, an exponent
_FACTOR = re.compile(rf"^({_NUMBER})?\s*([A-Za-z°]+)?(?:\^?([-+]?\d+))?$")


def _parse_units(expr: str) -> tuple[float, _Dim]:
    """Factor and dimension of a unit expression like ``deg/100ft`` or ``s^-1``."""
    factor = 1.0
    dim = [0, 0, 0]
    # split on '/' and '*' / whitespace, keeping the operator that precedes each factor
    # "deg/100 ft" means deg/(100 ft): glue a number to the unit name that follows it
    expr = re.sub(r"(\d)\s+(?=[A-Za-z°])", r"\1", expr)
    tokens = re.findall(r"([/*]?)\s*([^/*\s]+)", expr)
    if not tokens:
        raise ValueError("no unit")
    for op, tok in tokens:
        m = _FACTOR.match(tok)
        if not m or (m.group(2) is None and m.group(1) is None):
            raise ValueError(f"cannot read {tok!r}")
        num, name, exp = m.group(1), m.group(2), m.group(3)
        sign = -1 if op == "/" else 1
        if name is None:  # a bare number inside the unit expression, e.g. "1/s" -> "1"
            if exp is not None:
                raise ValueError(f"cannot read {tok!r}")
            factor *= float(num) ** sign
            continue
        if name not in UNITS:
            raise ValueError(f"unknown unit {name!r}")
        e = int(exp) if exp is not None else 1
        f, d = UNITS[name]
        scale = float(num) if num is not None else 1.0
        factor *= (scale * f**e) ** sign
        for i in range(3):
            dim[i] += sign * e * d[i]
    return factor, (dim[0], dim[1], dim[2])


def parse_quantity(text: object, dimension: str, *, field: str) -> float:
    """Convert a quantity string to the internal unit of ``dimension``.

    Parameters
    ----------
    text : str
        A number followed by a unit, e.g. ``"200 ft/h"``. A bare number is refused.
    dimension : str
        One of :data:`DIMENSIONS` (``"length"``, ``"angle"``, ``"time"``, ``"speed"``,
        ``"curvature"``, ``"angular_rate"``, ``"frequency"``).
    field : str
        The field's name, used in the error message.

    Returns
    -------
    float
        The value in m, rad, min (or their products).

    Raises
    ------
    SpecError
        Missing unit, unknown unit, wrong dimension, or a non-finite number.
    """
    want, unit, example = DIMENSIONS[dimension]
    allowed = f"a {dimension.replace('_', ' ')} with its unit, e.g. {example}"
    if isinstance(text, bool) or not isinstance(text, str):
        raise SpecError(field, text, f"expected {allowed} (a quoted string)")
    m = _HEAD.match(text)
    if not m:
        raise SpecError(field, text, f"expected {allowed}")
    number, expr = m.group(1), m.group(2)
    if not expr:
        raise SpecError(field, text, f"a unit is required: expected {allowed}")
    try:
        factor, dim = _parse_units(expr)
    except ValueError as exc:
        raise SpecError(field, text, f"{exc}; expected {allowed}") from None
    if dim != want:
        raise SpecError(field, text, f"wrong dimension; expected {allowed}")
    value = float(number) * factor
    if not math.isfinite(value):
        raise SpecError(field, text, f"expected a finite {dimension}")
    return value


def format_quantity(value: float, unit: str, digits: int = 4) -> str:
    """Format an internal value in a field unit, e.g. ``format_quantity(1.016, "ft/h")``."""
    factor, _ = _parse_units(unit)
    return f"{value / factor:.{digits}g} {unit}"
