"""LMI stability certificates of the attitude loops (docs/lmi.md).

Public API::

    from bpicert.shared.lmi import AzimuthLoop, certify
    res = certify("quadratic-polytope", AzimuthLoop(build_rate=4.6533e-3))
    res.status, res.beta_max_rad, res.p_bar, res.margins, res.stats

Every notion in :data:`NOTIONS` is imported on first use, so importing this package does
not import cvxpy. ``inclination_loop_check`` certifies the (LTI) inclination loop.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from bpicert.shared import paper
from bpicert.shared.errors import SpecError
from bpicert.shared.lmi.result import (
    NOTIONS,
    AzimuthLoop,
    LmiResult,
    LmiStatus,
    SolverStats,
    notion_names,
)

if TYPE_CHECKING:
    from bpicert.shared.lmi.inclination import InclinationCheck

__all__ = [
    "AzimuthLoop",
    "LmiResult",
    "LmiStatus",
    "SolverStats",
    "NOTIONS",
    "notion_names",
    "certify",
    "notion_function",
    "inclination_loop_check",
    "PAPER_TABLE2_LOOP",
]

#: the loop of the paper's Table 2: a = 4.6533e-3 rad/min, k_pa = 0.13, k_ia = 0.01, BPI N_c = 3
PAPER_TABLE2_LOOP = AzimuthLoop(build_rate=paper.TABLE2_BUILD_RATE)


def notion_function(name: str) -> Any:
    """The function registered for ``name``.

    Raises SpecError for an unknown name.
    """
    if name not in NOTIONS:
        raise SpecError("notion", name, "one of " + ", ".join(NOTIONS))
    module, attr = NOTIONS[name].split(":")
    return getattr(importlib.import_module(module), attr)


def certify(name: str, loop: AzimuthLoop, **options: Any) -> LmiResult:
    """Run notion ``name`` on ``loop``; options: ``beta_max``, ``tol``, ``eps``, … ."""
    return notion_function(name)(loop, **options)


def inclination_loop_check(build_rate: float, kpi: float = paper.GAINS["kpi"],
                           kii: float = paper.GAINS["kii"],
                           gain_reading: str = "rad") -> InclinationCheck:
    """See :func:`bpicert.shared.lmi.inclination.inclination_loop_check`."""
    from bpicert.shared.lmi.inclination import inclination_loop_check as check

    return check(build_rate, kpi, kii, gain_reading)
