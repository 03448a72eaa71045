"""Pass/fail of each trajectory against the job's criteria (docs/statistics.md).

Criteria are checked in a fixed order and the first one that fails is recorded:

1. ``diverged``       the simulator's status is not OK (diverged beyond ``max_abs_err``,
                      left the inclination domain, or produced NaN);
2. ``max_abs_err``    the largest attitude error exceeds the bound;
3. ``settle_within``  an attitude did not settle into the band by the time limit
                      (a trajectory that never settles has a non-finite settle time);
4. ``max_overshoot``  overshoot (fraction of the step) above the limit;
5. ``max_saturated``  D saturated for longer than allowed.

The *severity* of a trajectory orders counterexamples: ``inf`` for a non-OK status,
else the largest ratio metric / limit over the criteria that have a limit (max_abs_err,
settle_within, max_overshoot, max_saturated; a metric that is infinite or NaN, e.g. a
trajectory that never settles, counts as :data:`NEVER` = 1e6 times its limit, so that a
non-OK status stays the worst). It is > 1 exactly when a criterion failed, so the worst
counterexample is the failed sample that misses its limits by the largest factor; ties
are broken by the larger max_abs_err_rad (see :mod:`bpicert.shared.mc.merge`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray

from bpicert.shared.mc.spec import Criteria

__all__ = ["CRITERIA", "evaluate"]

#: the ratio metric / limit given to a metric that is infinite or NaN (never settled, …)
NEVER = 1e6

CRITERIA = ("diverged", "max_abs_err", "settle_within", "max_overshoot", "max_saturated")
#: CRITERIA and None (passed), indexed by the first failed criterion
_FIRST = np.array([*CRITERIA, None], dtype=object)


def evaluate(
    metrics: Mapping[str, NDArray], criteria: Criteria
) -> tuple[NDArray[np.bool_], list[str | None], NDArray[np.float64]]:
    """(passed (n,), first failed criterion per sample or None, severity (n,)).

    ``metrics`` needs ``status``, ``max_abs_err_rad``, ``settle_min``, ``overshoot`` and
    ``saturated_min``, each of shape ``(n,)``.
    """
    status = np.asarray(metrics["status"])
    err = np.asarray(metrics["max_abs_err_rad"], float)
    settle = np.asarray(metrics["settle_min"], float)
    over = np.asarray(metrics["overshoot"], float)
    sat = np.asarray(metrics["saturated_min"], float)
    with np.errstate(invalid="ignore"):
        fails = [
            status != 0,
            ~(err <= criteria.max_abs_err),
            ~(settle <= criteria.settle_within),
            ~(over <= criteria.max_overshoot),
            ~(sat <= criteria.max_saturated),
        ]
        ratios = [err / criteria.max_abs_err]
        for value, limit in (
            (settle, criteria.settle_within),
            (over, criteria.max_overshoot),
            (sat, criteria.max_saturated),
        ):
            if np.isfinite(limit) and limit > 0:
                ratios.append(value / limit)
            elif limit == 0:
                ratios.append(np.where(value > 0, np.inf, 0.0))
        r = np.stack([np.where(np.isfinite(x), x, NEVER) for x in ratios])
        severity = np.where(status != 0, np.inf, r.max(axis=0))
    # the first failed criterion per sample, without a Python loop over the samples
    failed = np.stack(fails)  # (criteria, n)
    passed = ~failed.any(axis=0)
    first = _FIRST[np.where(passed, len(CRITERIA), failed.argmax(axis=0))].tolist()
    return passed, first, severity.astype(float)
