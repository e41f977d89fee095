"""Tests over a handful of seeds: a Student-t interval for a mean, Welch's test for a
difference, TOST for equivalence, Holm's correction across a family of hypotheses.

The distributions and the Welch tests are scipy's (`scipy.stats.t`, `ttest_ind`), which
take the fractional degrees of freedom of Welch-Satterthwaite. With 3 seeds a 95 %
interval is mean +- 4.30 standard errors: wide, as it should be. Values that are all
equal give no interval: a zero spread over three seeds is no evidence of a zero width.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence

import numpy as np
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
    """An estimate and its two-sided interval at `level`; half_width is None with fewer
    than 2 values or when every value is the same (`no_spread`). `t` is the critical value
    t((1 + level) / 2, df) the half width used."""

    estimate: float
    half_width: float | None
    n: int
    df: float | None = None
    t: float | None = None
    level: float = 0.95
    no_spread: bool = False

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
            "t": self.t,
            "level": self.level,
            "no_spread": self.no_spread,
        }


def _floats(values: Sequence[float]) -> list[float]:
    return [float(v) for v in values]


def _spread(values: Sequence[float]) -> bool:
    return len(values) > 1 and max(values) != min(values)


def mean_interval(values: Sequence[float], level: float = 0.95) -> Interval | None:
    """mean +- t((1 + level) / 2, n - 1) s / sqrt(n); None for no values; no width for one
    value or for values that are all equal."""
    values = _floats(values)
    if not values:
        return None
    n, mean = len(values), math.fsum(values) / len(values)
    if n < 2 or not _spread(values):
        return Interval(mean, None, n, level=level, no_spread=n >= 2)
    s = float(np.std(values, ddof=1))
    t = t_quantile(0.5 + level / 2.0, n - 1)
    return Interval(mean, t * s / math.sqrt(n), n, float(n - 1), t, level)


@dataclasses.dataclass(frozen=True)
class Welch:
    """Welch's test of mean(x) - scale_y mean(y) = 0 (unequal variances, Satterthwaite df).

    `interval` is two-sided at its level; `statistic` the t value (estimate / its standard
    error); `p` two-sided. None fields: too few values, or no spread in either sample."""

    estimate: float
    n_x: int
    n_y: int
    scale_y: float
    interval: Interval | None
    statistic: float | None
    df: float | None
    p: float | None
    reason: str = ""

    def to_dict(self) -> dict:
        return {
            "estimate": self.estimate,
            "n_x": self.n_x,
            "n_y": self.n_y,
            "scale_y": self.scale_y,
            "interval": None if self.interval is None else self.interval.to_dict(),
            "statistic": self.statistic,
            "df": self.df,
            "p": self.p,
            "reason": self.reason,
        }


def _ttest(x: list[float], y: list[float], alternative: str):
    with warnings.catch_warnings():
        if not (_spread(x) and _spread(y)):  # scipy warns of "nearly identical" data when a
            warnings.simplefilter("ignore", RuntimeWarning)  # sample's values are all equal
        return scipy.stats.ttest_ind(x, y, equal_var=False, alternative=alternative)


def welch(
    x: Sequence[float], y: Sequence[float], scale_y: float = 1.0, level: float = 0.95
) -> Welch | None:
    """Welch's two-sided test and interval of mean(x) - scale_y mean(y); None unless both
    samples hold at least 2 values.

    `scale_y` tests a relative margin: "x at least 20 % below y" is mean(x) - 0.8 mean(y) < 0,
    Welch's test on x and 0.8 y. When neither sample has any spread there is no test (no
    interval, no p), rather than a zero-width interval and p = 0."""
    x, y = _floats(x), _floats(y)
    if len(x) < 2 or len(y) < 2:
        return None
    ys = [scale_y * v for v in y]
    estimate = math.fsum(x) / len(x) - math.fsum(ys) / len(ys)
    if not (_spread(x) or _spread(ys)):
        reason = f"no spread: each sample's {len(x)} and {len(y)} values are all equal"
        return Welch(estimate, len(x), len(y), scale_y, None, None, None, None, reason)
    r = _ttest(x, ys, "two-sided")
    ci = r.confidence_interval(level)
    df = float(r.df)
    t = t_quantile(0.5 + level / 2.0, df)
    iv = Interval(estimate, float(ci.high - ci.low) / 2.0, len(x) + len(y), df, t, level)
    return Welch(estimate, len(x), len(y), scale_y, iv, float(r.statistic), df, float(r.pvalue))


def welch_interval(
    x: Sequence[float], y: Sequence[float], level: float = 0.95, scale_y: float = 1.0
) -> Interval | None:
    """The interval of `welch`: None with too few values or with no spread in either."""
    w = welch(x, y, scale_y, level)
    return None if w is None else w.interval


@dataclasses.dataclass(frozen=True)
class Equivalence:
    """TOST (two one-sided Welch tests) that (1 - margin) mean(y) < mean(x) < (1 + margin)
    mean(y), at level alpha each: `p` = the larger one-sided p. `lower_bound` is the one-sided
    (1 - alpha) lower bound of mean(x) - (1 - margin) mean(y) (equivalence needs it > 0),
    `upper_bound` the upper bound of mean(x) - (1 + margin) mean(y) (needs it < 0)."""

    margin: float
    alpha: float
    estimate: float  # mean(x) - mean(y)
    n_x: int
    n_y: int
    lower_bound: float | None
    upper_bound: float | None
    statistics: tuple[float, float] | None  # t of the lower and the upper test
    dfs: tuple[float, float] | None
    p: float | None
    reason: str = ""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def tost(x: Sequence[float], y: Sequence[float], margin: float, alpha: float = 0.05):
    """`Equivalence` of mean(x) and mean(y) within +- margin x mean(y) (for a positive
    mean(y), as the table's returns are); None unless both samples hold at least 2 values."""
    if not 0.0 < margin < 1.0:
        raise ValueError(f"tost: margin must lie in (0, 1), got {margin}")
    x, y = _floats(x), _floats(y)
    if len(x) < 2 or len(y) < 2:
        return None
    estimate = math.fsum(x) / len(x) - math.fsum(y) / len(y)
    if not (_spread(x) or _spread(y)):
        reason = f"no spread: each sample's {len(x)} and {len(y)} values are all equal"
        none = dict(lower_bound=None, upper_bound=None, statistics=None, dfs=None, p=None)
        return Equivalence(margin, alpha, estimate, len(x), len(y), **none, reason=reason)
    lo = _ttest(x, [(1.0 - margin) * v for v in y], "greater")
    hi = _ttest(x, [(1.0 + margin) * v for v in y], "less")
    return Equivalence(
        margin,
        alpha,
        estimate,
        len(x),
        len(y),
        float(lo.confidence_interval(1.0 - alpha).low),
        float(hi.confidence_interval(1.0 - alpha).high),
        (float(lo.statistic), float(hi.statistic)),
        (float(lo.df), float(hi.df)),
        float(max(lo.pvalue, hi.pvalue)),
    )


def holm(pvalues: Sequence[float | None]) -> list[float]:
    """Holm's step-down adjusted p-values (family-wise error control, any dependence):
    sorted ascending, p_(i) x (m - i + 1), made monotone, capped at 1. A None (a hypothesis
    not tested yet) counts as p = 1: it stays in the family, so m is the family's size."""
    p = [1.0 if v is None else float(v) for v in pvalues]
    m = len(p)
    out = [1.0] * m
    running = 0.0
    for rank, i in enumerate(sorted(range(m), key=lambda j: p[j])):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out
