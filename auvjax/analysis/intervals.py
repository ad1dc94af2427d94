"""Exact confidence intervals: Clopper-Pearson's for a rate, the one-sided bound of a failure
probability, order statistics for a percentile, and their printed forms.

The definitions are those of :mod:`auvjax.analysis.statistics` (its docstring: *Rate interval*,
*Failure bound*, *Percentile interval*); this module computes them in plain Python and NumPy
(SciPy is not a dependency): the regularized incomplete beta function by its continued fraction
(Lentz's method) in log space, inverted by a safeguarded Newton iteration, to about 1e-12
relative for n up to 1e7.
"""

from __future__ import annotations

import functools
import math
from fractions import Fraction
from typing import Any

import numpy as np

#: Confidence level of every interval the reports give, and the suffix of their keys.
LEVEL = 0.95
CI = "_ci95"
#: Key of the one-sided upper bound of the failure probability.
FAILURE_UPPER = "failure_upper95"

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_TINY = 1e-300  # Lentz's floor for a vanishing denominator
_CF_EPS = 4.0 * np.finfo(float).eps  # continued fraction: stop when a step changes it less
#: Relative step at which the quantile's Newton iteration stops (its error is then ~1e-15,
#: well under the 1e-12 the intervals are good to).
_X_TOL = 1e-14
#: Up to this many terms the upper tail below x = 1/2 is the binomial sum (see _beta_tails).
_HEAD_TERMS = 2000


def _integer(name: str, v: Any) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer, float, np.floating)):
        raise ValueError(f"{name}: must be an integer, got {v!r}")
    if isinstance(v, (float, np.floating)) and not float(v).is_integer():
        raise ValueError(f"{name}: must be an integer, got {v!r}")
    return int(v)


def _level(level: Any) -> float:
    ok = isinstance(level, (int, float, np.integer, np.floating)) and not isinstance(level, bool)
    if not ok or not 0.0 < float(level) < 1.0:
        raise ValueError(f"level: must be a number in (0, 1), got {level!r}")
    return float(level)


def _counts(k: Any, n: Any) -> tuple[int, int]:
    k, n = _integer("k", k), _integer("n", n)
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    if not 0 <= k <= n:
        raise ValueError(f"k: must be in [0, n] = [0, {n}], got {k}")
    return k, n


def _stirling_rest(z: float) -> float:
    """``lgamma(z) - ((z - 1/2) ln z - z + ln(2 pi) / 2)``, Stirling's remainder."""
    if z >= 10.0:  # asymptotic series; the first omitted term is < 2e-14 at z = 10
        w = 1.0 / (z * z)
        return (
            1 / 12
            - w * (1 / 360 - w * (1 / 1260 - w * (1 / 1680 - w * (1 / 1188 - w * 691 / 360360))))
        ) / z
    return math.lgamma(z) - ((z - 0.5) * math.log(z) - z + _HALF_LOG_2PI)


def _log_front(a: float, b: float, x: float) -> float:
    """``ln(x^a (1 - x)^b / B(a, b))``, in log space with the Stirling terms of ``ln B(a, b)``
    cancelled by hand: ``a ln(x s / a) + b ln((1 - x) s / b) + ...`` (s = a + b). Near the mode
    the two logarithms are of ``1 + d / a`` and ``1 - d / b`` with ``d = x s - a`` in exact
    rational arithmetic, so that a, b ~ 1e7 keep their precision."""
    s = a + b
    d = float(Fraction(x) * Fraction(s) - Fraction(a))
    log_a = a * (math.log1p(d / a) if abs(d) < 0.5 * a else math.log(x) + math.log(s / a))
    log_b = b * (math.log1p(-d / b) if abs(d) < 0.5 * b else math.log1p(-x) + math.log(s / b))
    return (
        log_a
        + log_b
        + 0.5 * (math.log(a) + math.log(b) - math.log(s))
        - _HALF_LOG_2PI
        - _stirling_rest(a)
        - _stirling_rest(b)
        + _stirling_rest(s)
    )


def _binom_head(a: int, trials: int, x: float) -> float:
    """``P(Binomial(trials, x) <= a - 1)`` for x at or above ``a / trials``, where the largest
    term is the last (j = a - 1): that term from :func:`_log_front`, the others down from it by
    the terms' ratio, until they no longer count."""
    j = a - 1
    term = math.exp(_log_front(j + 1.0, trials - j + 1.0, x)) / ((trials + 1) * x * (1.0 - x))
    total, ratio = term, (1.0 - x) / x
    while j > 0 and term > 1e-18 * total:
        term *= j / (trials - j + 1) * ratio
        total += term
        j -= 1
    return total


def _beta_cf(a: float, b: float, x: float) -> float:
    """The continued fraction of ``I_x(a, b)`` (x below the mean), by Lentz's method; it takes
    O(sqrt(max(a, b))) terms."""
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > _TINY else _TINY)
    h = d
    for m in range(1, 1000 + int(20.0 * math.sqrt(max(a, b)))):
        m2 = 2.0 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > _TINY else _TINY)
            c = 1.0 + aa / c
            c = c if abs(c) > _TINY else _TINY
            step = d * c
            h *= step
        if abs(step - 1.0) < _CF_EPS:
            return h
    raise RuntimeError(f"incomplete beta: no convergence for a={a}, b={b}, x={x}")


def _beta_tails(a: float, b: float, x: float) -> tuple[float, float, float]:
    """``(I_x(a, b), 1 - I_x(a, b), density at x)``, the smaller tail to full relative precision:
    below the mean the continued fraction at x; above it that of ``I_{1-x}(b, a)``, except where
    x < 1/2 with a small integer a (and b), where 1 - x is not exact and would cost up to
    ``a eps / x`` relative: there the finite binomial sum of its a terms."""
    if x <= 0.0:
        return 0.0, 1.0, 0.0
    if x >= 1.0:
        return 1.0, 0.0, 0.0
    y = 1.0 - x
    front = math.exp(_log_front(a, b, x))
    if x * (a + b + 2.0) < a + 1.0:
        lower = front * _beta_cf(a, b, x) / a
        return lower, 1.0 - lower, front / (x * y)
    if x < 0.5 and a <= _HEAD_TERMS and float(a).is_integer() and float(b).is_integer():
        upper = _binom_head(int(a), int(a + b) - 1, x)
    else:
        upper = front * _beta_cf(b, a, y) / b
    return 1.0 - upper, upper, front / (x * y)


def _beta_quantile(a: float, b: float, tail: float, upper: bool = False) -> float:
    """The x in (0, 1) with ``I_x(a, b) = tail`` (``upper``: ``1 - I_x(a, b) = tail``), tail in
    (0, 1): Newton's method kept inside a bracket that every step narrows, bisecting (in log
    scale where the bracket spans decades) when Newton would leave it."""
    lo, hi = 0.0, 1.0
    x = a / (a + b)
    for _ in range(400):
        i, j, dens = _beta_tails(a, b, x)
        r = (tail - j) if upper else (i - tail)  # increasing in x; the small tail is exact
        if r == 0.0:
            return x
        if r > 0.0:
            hi = x
        else:
            lo = x
        new = x - r / dens if dens > 0.0 else math.nan
        if not lo < new < hi:  # Newton would leave the bracket: bisect
            if lo == 0.0:
                new = 0.1 * hi
            elif hi > 4.0 * lo:
                new = math.sqrt(lo * hi)
            else:
                new = 0.5 * (lo + hi)
        elif abs(new - x) <= _X_TOL * new:
            return new
        if hi - lo <= _X_TOL * hi:
            return 0.5 * (lo + hi)
        x = new
    return x


def binomial_interval(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """The exact (Clopper-Pearson) two-sided interval ``(lo, hi)`` of a proportion from ``k``
    successes in ``n`` trials at confidence ``level``: ``lo = 0`` when k = 0, ``hi = 1`` when
    k = n. Equal to ``scipy.stats.binomtest(k, n).proportion_ci(level, method="exact")`` (to
    about 1e-12 relative). ValueError for k outside [0, n], n < 1, non-integers, or a level
    outside (0, 1)."""
    k, n = _counts(k, n)
    half = 0.5 * (1.0 - _level(level))
    lo = 0.0 if k == 0 else _beta_quantile(k, n - k + 1, half)
    hi = 1.0 if k == n else _beta_quantile(k + 1, n - k, half, upper=True)
    return lo, hi


def binomial_upper(k: int, n: int, level: float = LEVEL) -> float:
    """The exact one-sided upper bound of a proportion from ``k`` in ``n`` at confidence
    ``level`` (the p with P(Binomial(n, p) <= k) = 1 - level; 1 when k = n): with k = 0,
    ``1 - (1 - level)^(1/n)``. Equal to ``scipy.stats.binomtest(k, n, alternative="less")
    .proportion_ci(level).high``. ValueError as :func:`binomial_interval`."""
    k, n = _counts(k, n)
    alpha = 1.0 - _level(level)
    return 1.0 if k == n else _beta_quantile(k + 1, n - k, alpha, upper=True)


def _binom_cdf(j: int, n: int, p: float) -> float:
    """P(B <= j), B ~ Binomial(n, p)."""
    if j < 0:
        return 0.0
    if j >= n:
        return 1.0
    return _beta_tails(j + 1.0, float(n - j), p)[1]


def _binom_sf(j: int, n: int, p: float) -> float:
    """P(B > j), B ~ Binomial(n, p)."""
    if j < 0:
        return 1.0
    if j >= n:
        return 0.0
    return _beta_tails(j + 1.0, float(n - j), p)[0]


@functools.lru_cache(maxsize=4096)
def _ranks(n: int, q: float, level: float) -> tuple[int, int, float]:
    p, half = q / 100.0, 0.5 * (1.0 - level)
    k = max(int(math.ceil(q / 100.0 * n)), 1)  # the rank of percentile()
    lo, hi = 0, n  # l: the largest rank in [0, n] with P(B <= l - 1) <= half
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if _binom_cdf(mid - 1, n, p) <= half else (lo, mid - 1)
    l_rank = min(lo, k)
    lo, hi = 1, n + 1  # u: the smallest rank in [1, n + 1] with P(B >= u) <= half
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if _binom_sf(mid - 1, n, p) <= half else (mid + 1, hi)
    u_rank = max(lo, k)
    coverage = 1.0 - _binom_cdf(l_rank - 1, n, p) - _binom_sf(u_rank - 1, n, p)
    return l_rank, u_rank, coverage


def percentile_ranks(n: int, q: float, level: float = LEVEL) -> tuple[int, int, float]:
    """``(l, u, coverage)``: the ranks (from 1) of the order statistics that bound the interval of
    the q-th percentile of n samples (module docstring: equal tails, holding the rank of
    :func:`percentile`; l = 0 stands for ``-inf``, u = n + 1 for ``inf``) and the coverage
    ``P(l <= B <= u - 1)``, B ~ Binomial(n, q / 100), which is at least ``level``."""
    n = _integer("n", n)
    if n < 1:
        raise ValueError(f"n: must be >= 1, got {n}")
    ok = isinstance(q, (int, float, np.integer, np.floating)) and not isinstance(q, bool)
    if not ok or not 0.0 < float(q) < 100.0:
        raise ValueError(f"q: must be a percentile in (0, 100), got {q!r}")
    return _ranks(n, float(q), _level(level))


def percentile_interval(x: Any, q: float, level: float = LEVEL) -> tuple[float, float]:
    """The distribution-free interval ``(lo, hi)`` of the q-th percentile of the samples ``x``
    (order statistics of the ranks of :func:`percentile_ranks`; an end outside the sample is
    ``-inf`` / ``inf``, a never-settled ``inf`` stays ``inf``); ``(nan, nan)`` for no samples."""
    a = np.sort(np.asarray(x, float).ravel())
    if a.size == 0:
        _level(level)
        return math.nan, math.nan
    lo, hi, _ = percentile_ranks(a.size, q, level)
    return (
        -math.inf if lo == 0 else float(a[lo - 1]),
        math.inf if hi == a.size + 1 else float(a[hi - 1]),
    )


# ---- printed forms ---------------------------------------------------------------------------


def _round_out(x: float, decimals: int, up: bool) -> float:
    f = 10.0**decimals
    return (math.ceil(x * f) if up else math.floor(x * f)) / f


def _trim(x: float, decimals: int) -> str:
    text = f"{x:.{decimals}f}"
    return text.rstrip("0").rstrip(".") if "." in text else text


def format_bound(p: float, digits: int = 2) -> str:
    """An upper bound of a probability in ``digits`` significant digits, rounded up (never
    under the bound): 2.995e-4 -> ``"3.0e-4"``."""
    if not math.isfinite(p):
        return "n/a"
    if p <= 0.0:
        return "0"
    e = math.floor(math.log10(p))
    m = _round_out(p / 10.0**e, digits - 1, up=True)
    if m >= 10.0:
        m, e = m / 10.0, e + 1
    return f"{m:.{digits - 1}f}e{e}"


def format_rate(rate: float, ci: Any, decimals: int = 1, ci_decimals: int = 2) -> str:
    """A rate in per cent (``decimals``) with its interval rounded outwards (``ci_decimals``,
    trailing zeros dropped): ``"100.0 % [99.96, 100] %"``; ``n/a`` for NaN."""
    if not math.isfinite(rate):
        return "n/a"
    lo = _trim(_round_out(100 * ci[0], ci_decimals, up=False), ci_decimals)
    hi = _trim(_round_out(100 * ci[1], ci_decimals, up=True), ci_decimals)
    return f"{100 * rate:.{decimals}f} % [{lo}, {hi}] %"


def format_failure(stats: dict[str, Any], short: bool = False) -> str:
    """``"; failure probability <= 3.0e-4 at 95 %"`` (``short``: ``", failure <= 3.0e-4"``) of
    statistics with ``success_rate`` and :data:`FAILURE_UPPER` where no member failed, else
    ``""`` (the rate's interval says it)."""
    if stats.get("success_rate") != 1.0 or stats.get(FAILURE_UPPER) is None:
        return ""
    bound = format_bound(stats[FAILURE_UPPER])
    if short:
        return f", failure <= {bound}"
    return f"; failure probability <= {bound} at {100 * LEVEL:g} %"


def format_interval(ci: Any, fmt: str = "{:.2f}") -> str:
    """``"[lo, hi]"`` of an interval (``inf``, ``-inf``; ``n/a`` for NaN)."""

    def one(v):
        if v is None or math.isnan(v):
            return "n/a"
        return ("inf" if v > 0 else "-inf") if math.isinf(v) else fmt.format(v)

    return f"[{one(ci[0])}, {one(ci[1])}]"
