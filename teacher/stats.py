"""Intervals over a handful of seeds: Student-t for a mean, Welch for a difference.

No scipy: the t distribution's CDF comes from the regularised incomplete beta function
(Numerical Recipes' continued fraction), and its quantile from bisection on that CDF, so
fractional degrees of freedom (Welch-Satterthwaite) work too. With 3 seeds a 95 %
interval is mean +- 4.30 standard errors: wide, as it should be.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence


def _beta_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz), converging for x < (a+1)/(a+b+2)."""
    tiny, eps = 1e-300, 1e-15
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 500):
        for num in (
            m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1)),
        ):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < eps:
            break
    return h


def incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularised incomplete beta function I_x(a, b), for a, b > 0 and x in [0, 1]."""
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"incomplete_beta: x must lie in [0, 1], got {x}")
    if x in (0.0, 1.0):
        return x
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_fraction(b, a, 1.0 - x) / b


def t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` > 0 degrees of freedom."""
    if df <= 0:
        raise ValueError(f"t_cdf: df must be > 0, got {df}")
    tail = 0.5 * incomplete_beta(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


def t_quantile(p: float, df: float) -> float:
    """The t such that P(T <= t) = p (bisection to 1e-12)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"t_quantile: p must lie in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, df)
    lo, hi = 0.0, 1.0
    while t_cdf(hi, df) < p:
        lo, hi = hi, 2.0 * hi
    while hi - lo > 1e-12 * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf(mid, df) < p else (lo, mid)
    return 0.5 * (lo + hi)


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
