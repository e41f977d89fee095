"""Intervals over a handful of seeds: Student-t for a mean, Welch for a difference.

The t distribution is scipy's (a dependency of jax), which takes the fractional degrees
of freedom of Welch-Satterthwaite. With 3 seeds a 95 %
interval is mean +- 4.30 standard errors: wide, as it should be.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import scipy.stats


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` > 0 degrees of freedom."""
    if df <= 0:
        raise ValueError(f"t_cdf: df must be > 0, got {df}")
    return float(scipy.stats.t.cdf(t, df))


def t_quantile(p: float, df: float) -> float:
    """The t such that P(T <= t) = p."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: p must lie in (0, 1), got {p}")
    return float(scipy.stats.t.ppf(p, df))


@dataclasses.dataclass(frozen=True)
class Interval:
    """An estimate and its two-sided interval; half_width is None with too few values."""

    estimate: float
    half_width: float | None
    n: int
    df: float | None = None

    @property
    def low(self) -> float | None:
        return None if self.half_width is None else self.estimate - self.half_width

    @property
    def high(self) -> float | None:
        return None if self.half_width is None else self.estimate + self.half_width

    def to_dict(self) -> dict:
        return {
            "estimate": self.estimate,
            "half_width": self.half_width,
            "low": self.low,
            "high": self.high,
            "n": self.n,
            "df": self.df,
        }


def _moments(values: Sequence[float]) -> tuple[int, float, float]:
    """n, mean and the unbiased variance (0 for n = 1)."""
    n = len(values)
    mean = math.fsum(values) / n
    var = math.fsum((v - mean) ** 2 for v in values) / (n - 1) if n > 1 else 0.0
    return n, mean, var


def mean_interval(values: Sequence[float], level: float = 0.95) -> Interval | None:
    """mean +- t_{(1+level)/2, n-1} s / sqrt(n); None for no values, no width for one."""
    values = [float(v) for v in values]
    if not values:
        return None
    n, mean, var = _moments(values)
    if n < 2:
        return Interval(mean, None, n)
    t = t_quantile(0.5 + level / 2.0, n - 1)
    return Interval(mean, t * math.sqrt(var / n), n, float(n - 1))


def welch_interval(
    x: Sequence[float], y: Sequence[float], level: float = 0.95, scale_y: float = 1.0
) -> Interval | None:
    """Interval of mean(x) - scale_y * mean(y), unequal variances (Welch-Satterthwaite df).

    `scale_y` tests a relative margin: "x at least 20 % below y" is mean(x) - 0.8 mean(y) < 0.
    None unless both samples hold at least 2 values. Identical values give a zero width.
    """
    x, y = [float(v) for v in x], [float(v) for v in y]
    if len(x) < 2 or len(y) < 2:
        return None
    nx, mx, vx = _moments(x)
    ny, my, vy = _moments(y)
    ex, ey = vx / nx, scale_y * scale_y * vy / ny  # squared standard errors
    estimate = mx - scale_y * my
    se2 = ex + ey
    if se2 == 0.0:
        return Interval(estimate, 0.0, nx + ny, math.inf)
    df = se2 * se2 / (ex * ex / (nx - 1) + ey * ey / (ny - 1))
    t = t_quantile(0.5 + level / 2.0, df)
    return Interval(estimate, t * math.sqrt(se2), nx + ny, df)
