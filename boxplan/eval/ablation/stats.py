"""Means with Student-t intervals over seeds, and paired differences from the baseline."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Interval:
    """The mean of n values and its two-sided t interval (low, high); None when n < 2 (no spread)."""

    n: int
    mean: float
    low: float | None
    high: float | None

    @property
    def half_width(self) -> float | None:
        return None if self.low is None or self.high is None else (self.high - self.low) / 2.0

    @property
    def excludes_zero(self) -> bool:
        """True when there is an interval and zero lies outside it (a difference we mark)."""
        return self.low is not None and self.high is not None and (self.low > 0.0 or self.high < 0.0)


def t_interval(values: Sequence[float], confidence: float = CONFIDENCE) -> Interval | None:
    """mean +- t_{(1+c)/2, n-1} * s / sqrt(n) of the finite `values` ([n]); None when none are finite.

    s is the sample standard deviation (n - 1 in the denominator). With one value the mean is that value
    and there is no interval.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    a = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=np.float64)
    n = len(a)
    if n == 0:
        return None
    mean = float(a.mean())
    if n == 1:
        return Interval(1, mean, None, None)
    half = float(stats.t.ppf(0.5 + confidence / 2.0, n - 1) * a.std(ddof=1) / math.sqrt(n))
    return Interval(n, mean, mean - half, mean + half)


def paired_difference(
    variant: Mapping[int, float | None], baseline: Mapping[int, float | None], confidence: float = CONFIDENCE
) -> Interval | None:
    """The t interval of the per-seed differences variant[s] - baseline[s] over the seeds both have
    (finite); None when they share no seed."""
    seeds = sorted(
        s for s in set(variant) & set(baseline)
        if variant[s] is not None and baseline[s] is not None
        and math.isfinite(variant[s]) and math.isfinite(baseline[s])  # type: ignore[arg-type]
    )  # fmt: skip
    return t_interval([variant[s] - baseline[s] for s in seeds], confidence)  # type: ignore[operator]


__all__ = ["CONFIDENCE", "Interval", "paired_difference", "t_interval"]
