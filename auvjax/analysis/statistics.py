"""Batch statistics of rollouts, and the definitions every report uses.

Definitions (the Monte Carlo, the studies and ``summary.json`` use exactly these):

- Pose error ``eb = eta - eta_d``. A sample is *in the tolerance ball* when
  ``|p - p_d| <= pos_tol`` and every ``|angle error| <= ang_tol``.
- *Settling time*: the first sampled time after which the error stays in the tolerance ball up to
  and including the final time (``inf`` when it is outside at the end). Per-axis settling times use
  ``|eb_i| <= pos_tol`` (x, y, z) or ``ang_tol`` (angles) alone.
- *Target set*: the paper's desired region (inside the outer sphere ``r1``; with the repulsive inner
  form also outside ``r2``). *Success*: settled in the tolerance ball or in the target set, and not
  diverged; with Monte-Carlo verification (:mod:`auvjax.analysis.verification`) a re-run member
  counts by its confirmed result and an unresolved one never counts.
- *V check*: an increase ``V(k+1) - V(k) > v_rtol * max(V(0), 1) + v_atol`` between consecutive
  steps counts as a violation of Theorem 1 beyond integration and rounding error; ``v_atol =
  v_ulps * eps * S`` allows for the rounding of V's log-cosh terms near the target (eps: float
  spacing at 1, S = sum(k_d / lam + k_v / (k_filt delta))).
- *Percentile* ``pXX``: the smallest sample value ``v`` such that at least XX % of the samples are
  ``<= v`` (inverted CDF; no interpolation, so a never-settled ``inf`` stays ``inf``).
- *Interval* ``K_ci95`` (beside every rate or percentile key ``K``, the same shape with ``[lo,
  hi]`` in place of each value): an exact 95 % confidence interval (:data:`LEVEL`).
- *Rate interval*: of k successes in n members, Clopper-Pearson's: ``lo`` the p with
  P(Binomial(n, p) >= k) = 2.5 % and ``hi`` the p with P(Binomial(n, p) <= k) = 2.5 % (the Beta
  quantiles ``B^-1(0.025; k, n - k + 1)`` and ``B^-1(0.975; k + 1, n - k)``), ``lo = 0`` when k = 0
  and ``hi = 1`` when k = n. Computed by :mod:`auvjax.analysis.intervals` (no SciPy), to about
  1e-12 relative.
- *Failure bound* ``failure_upper95``: of f = n - successes failures, the exact one-sided 95 %
  upper bound of the failure probability, the p with P(Binomial(n, p) <= f) = 5 % (1 when f = n);
  with no failure ``1 - 0.05^(1/n)``, 3.0e-4 for n = 10,000 ("failure probability <= 3.0e-4 at
  95 %"). Printed rate intervals and bounds are rounded outwards (``lo`` down, ``hi`` up).
- *Percentile interval* of ``pXX``: ``[x(l), x(u)]``, order statistics of the sorted samples
  (ranks from 1), which holds the true XX-th percentile with probability at least the coverage
  ``P(l <= B <= u - 1)``, B ~ Binomial(n, XX / 100), whatever the distribution. Equal tails
  (symmetric in probability rather than in ranks about pXX's rank, which is narrower): l is
  the largest rank with ``P(B <= l - 1) <= 2.5 %``, u the smallest with ``P(B >= u) <= 2.5 %``,
  both moved out if needed to hold the rank ``k = ceil(XX n / 100)`` of ``pXX``; so the coverage
  is at least 95 % (n = 20, median: ``[x(6), x(15)]``, 95.9 %). Where no sample rank leaves a tail
  of at most 2.5 %, that end is ``-inf`` (l = 0) or ``inf`` (u = n + 1), ``null`` in the JSON: the
  sample cannot bound that side at 95 % (the median's of n <= 5, p99's upper end for n < 368). A
  never-settled ``inf`` stays ``inf``; no samples give ``[nan, nan]``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from auvjax.analysis.intervals import (
    CI,
    FAILURE_UPPER,
    LEVEL,
    binomial_interval,
    binomial_upper,
    percentile_interval,
)
from auvjax.analysis.monitors import SettleState
from auvjax.vehicle import AXES, FORCE_AXES

#: Percentiles every report gives.
PERCENTILES = (50, 90, 99)


def percentile(x: Any, q: float) -> float:
    """Smallest sample value v with at least q % of the samples <= v (inverted CDF).

    ``inf`` entries count (a never-settled sample); an empty input gives NaN.
    """
    a = np.sort(np.asarray(x, float).ravel())
    if a.size == 0:
        return math.nan
    k = max(int(math.ceil(q / 100.0 * a.size)), 1)
    return float(a[k - 1])


def percentiles(x: Any, qs=PERCENTILES) -> dict[str, float]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` by :func:`percentile`."""
    return {f"p{q}": percentile(x, q) for q in qs}


def percentile_intervals(x: Any, qs=PERCENTILES, level: float = LEVEL) -> dict[str, list]:
    """``{"p50": [lo, hi], ...}`` by :func:`percentile_interval`."""
    return {f"p{q}": list(percentile_interval(x, q, level)) for q in qs}


def with_intervals(samples: dict[str, Any]) -> dict[str, Any]:
    """Report entries of percentile samples: for each key ``K`` of ``samples`` (an array, or a
    dict of them, nested) ``K`` with its :func:`percentiles` and ``K + CI`` with its
    :func:`percentile_intervals`, in the same nesting."""

    def tree(fn, v):
        return {k: tree(fn, w) for k, w in v.items()} if isinstance(v, dict) else fn(v)

    out: dict[str, Any] = {}
    for key, v in samples.items():
        out[key] = tree(percentiles, v)
        out[key + CI] = tree(percentile_intervals, v)
    return out


def rate_entries(key: str, k: int, n: int) -> dict[str, Any]:
    """``{key: k / n, key + CI: [lo, hi]}`` (:func:`binomial_interval`); NaN for n = 0."""
    if n == 0:
        return {key: math.nan, key + CI: [math.nan, math.nan]}
    return {key: k / n, key + CI: list(binomial_interval(k, n))}


def success_entries(successes: int, n: int) -> dict[str, Any]:
    """``success_rate`` and its interval (:func:`rate_entries`) and :data:`FAILURE_UPPER`, the
    one-sided upper bound of the failure probability (:func:`binomial_upper` of the n -
    successes failures; NaN for n = 0)."""
    out = rate_entries("success_rate", successes, n)
    out[FAILURE_UPPER] = binomial_upper(n - successes, n) if n else math.nan
    return out


class Outcomes(NamedTuple):
    """Per-member outcome masks (N,) bool: ``ok`` did not diverge, ``settled`` entered the
    settling ball, ``in_set`` reached the target set, ``success`` either of the two and not
    unresolved."""

    ok: np.ndarray
    settled: np.ndarray
    in_set: np.ndarray
    success: np.ndarray


def outcomes(
    diverged: np.ndarray,
    ball: np.ndarray,
    region: np.ndarray,
    unresolved: np.ndarray | None = None,
) -> Outcomes:
    """The definition of success: a member that did not diverge and settled (``ball``, its
    settling time, finite) or reached the target set (``region`` finite), unless verification
    left it ``unresolved``."""
    ok = ~np.asarray(diverged, bool)
    settled = np.isfinite(np.asarray(ball, float)) & ok
    in_set = np.isfinite(np.asarray(region, float)) & ok
    success = settled | in_set
    if unresolved is not None:
        success = success & ~np.asarray(unresolved, bool)
    return Outcomes(ok, settled, in_set, success)


def statistics(
    *,
    eta_final: np.ndarray,
    eta_d: np.ndarray,
    settle: SettleState,
    peak_tau: np.ndarray,
    v_max_increase: np.ndarray,
    v_count: np.ndarray,
    v_tol: np.ndarray,
    diverged: np.ndarray,
    unresolved: np.ndarray | None = None,
) -> dict[str, Any]:
    """Batch statistics for ``summary.json`` from per-member results (leading axis N).

    Percentiles are over the members that did not diverge; rates are over all N (a diverged
    member is a failure, and so is an ``unresolved`` one (N,) bool, if given). Beside each rate
    and percentile key ``K`` the key ``K_ci95`` holds its exact 95 % intervals, and
    ``failure_upper95`` the one-sided bound of the failure probability (module docstring).
    """
    diverged = np.asarray(diverged, bool)
    n = diverged.size
    eb = np.asarray(eta_final, float) - np.asarray(eta_d, float)
    pos_err = np.linalg.norm(eb[:, :3], axis=1)
    ang_err = np.max(np.abs(eb[:, 3:]), axis=1)
    ball = np.asarray(settle.ball, float)
    region = np.asarray(settle.region, float)
    ok, settled, in_set, success = outcomes(diverged, ball, region, unresolved)
    v_bad = (np.asarray(v_count) > 0) & ok
    return {
        "n": n,
        **success_entries(int(success.sum()), n),
        **rate_entries("settled_rate", int(settled.sum()), n),
        **rate_entries("target_set_rate", int(in_set.sum()), n),
        **with_intervals(
            {
                "settling_time_s": ball[ok],
                "target_set_time_s": region[ok],
                "settling_time_axis_s": {
                    a: np.asarray(settle.axes, float)[ok, i] for i, a in enumerate(AXES)
                },
                "final_error": {
                    "position_m": pos_err[ok],
                    "angle_max_abs_rad": ang_err[ok],
                    "axis_abs": {a: np.abs(eb[ok, i]) for i, a in enumerate(AXES)},
                },
                "peak_abs_tau": {
                    a: np.asarray(peak_tau, float)[ok, i] for i, a in enumerate(FORCE_AXES)
                },
            }
        ),
        "v_check": {
            "members_with_increase_beyond_tolerance": int(v_bad.sum()),
            "indices": np.flatnonzero(v_bad).tolist()[:1000],
            "largest_increase": float(np.max(v_max_increase[ok])) if ok.any() else math.nan,
            "largest_increase_over_tolerance": float(np.max((v_max_increase / v_tol)[ok]))
            if ok.any()
            else math.nan,
        },
        "diverged": {"count": int(diverged.sum()), "indices": np.flatnonzero(diverged).tolist()},
    }
