"""Per-cell verdicts from N samples with k failures (docs/statistics.md).

Sample complexity (Tempo, Bai & Dabbene 1997): with zero failures in
N ≥ ln(1/δ) / ln(1/(1−ε)) independent samples, P(failure rate > ε) ≤ δ. The job's δ is
spread by a union bound over every cell of every map that could be evaluated
(:meth:`~bpicert.shared.mc.spec.JobSpec.delta_at`). A cell's bounds on its failure
rate are one-sided Clopper–Pearson bounds at confidence 1 − δ_cell
(:func:`bpicert.shared.mc.schema.fail_rate_bounds`): for a certified cell the upper one
is 1 − δ_cell^(1/N) ≤ ε by construction.

>>> required_samples(0.05, 1e-2), required_samples(0.01, 1e-6)
(90, 1375)
"""

from __future__ import annotations

import functools
import math
from enum import StrEnum

__all__ = [
    "Verdict",
    "required_samples",
    "clopper_pearson",
    "cell_verdict",
]


class Verdict(StrEnum):
    """A leaf's verdict; ``split`` marks a cell that was divided (its leaves carry theirs)."""

    CERTIFIED = "certified"
    VIOLATED = "violated"
    INCONCLUSIVE = "inconclusive"
    SPLIT = "split"

    def __str__(self) -> str:
        return self.value


@functools.lru_cache(maxsize=4096)  # asked for per cell and level, over and over
def required_samples(epsilon: float, delta: float) -> int:
    """Smallest N with N ≥ ln(1/δ)/ln(1/(1−ε)).

    Computed with log1p so that small ε keeps its precision; a ratio that is an integer
    up to rounding (1e-9 relative) is not pushed to the next integer.
    """
    if not (0 < epsilon < 1 and 0 < delta < 1):
        raise ValueError("epsilon and delta must lie in (0, 1)")
    ratio = math.log(1.0 / delta) / -math.log1p(-epsilon)
    n = math.ceil(ratio)
    if n - ratio > 1 - 1e-9:
        n -= 1
    return max(n, 1)


def clopper_pearson(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Two-sided exact (Clopper–Pearson) interval for a binomial proportion k/n.

    lo = Beta⁻¹(α/2; k, n−k+1) (0 when k = 0), hi = Beta⁻¹(1−α/2; k+1, n−k) (1 when
    k = n), α = 1 − confidence.
    """
    # Beta⁻¹ is scipy.special's betaincinv (what scipy.stats' beta.ppf calls, without the
    # second or so scipy.stats takes to import in every process that merges)
    from scipy.special import betaincinv

    if not 0 <= k <= n:
        raise ValueError("need 0 ≤ k ≤ n")
    if n == 0:
        return 0.0, 1.0  # no information
    alpha = 1.0 - confidence
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, alpha / 2))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1 - alpha / 2))
    return lo, hi


def cell_verdict(n: int, failures: int, epsilon: float, delta_cell: float) -> Verdict:
    """``certified`` iff no failure in at least the required samples, ``violated`` iff
    any failure (a counterexample exists), else ``inconclusive`` (too few samples)."""
    if failures > 0:
        return Verdict.VIOLATED
    if n >= required_samples(epsilon, delta_cell):
        return Verdict.CERTIFIED
    return Verdict.INCONCLUSIVE
