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
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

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
    member is a failure, and so is an ``unresolved`` one (N,) bool, if given).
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
        "success_rate": float(success.mean()) if n else math.nan,
        "settled_rate": float(settled.mean()) if n else math.nan,
        "target_set_rate": float(in_set.mean()) if n else math.nan,
        "settling_time_s": percentiles(ball[ok]),
        "target_set_time_s": percentiles(region[ok]),
        "settling_time_axis_s": {
            a: percentiles(np.asarray(settle.axes, float)[ok, i]) for i, a in enumerate(AXES)
        },
        "final_error": {
            "position_m": percentiles(pos_err[ok]),
            "angle_max_abs_rad": percentiles(ang_err[ok]),
            "axis_abs": {a: percentiles(np.abs(eb[ok, i])) for i, a in enumerate(AXES)},
        },
        "peak_abs_tau": {
            a: percentiles(np.asarray(peak_tau, float)[ok, i]) for i, a in enumerate(FORCE_AXES)
        },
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
