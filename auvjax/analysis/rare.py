"""Rare failures: the probability of ``g(x) <= 0`` for ``x`` standard normal, by subset
simulation, with its coefficient of variation and an interval.

Plain Monte Carlo needs about ``10 / p`` samples to see a probability ``p`` at all. Subset
simulation (Au and Beck, "Estimation of small failure probabilities in high dimensions by subset
simulation", 2001) writes ``p`` as a product of conditional probabilities of nested events
``{g <= b_1} ⊃ {g <= b_2} ⊃ ... ⊃ {g <= 0}``, each about ``p0``, the thresholds ``b_j`` chosen
as the ``p0``-quantiles of the current level's samples:

1. level 0: ``n`` samples of ``N(0, I)``;
2. while the ``p0``-quantile ``b`` of the level's ``g`` is above 0: the ``n p0`` samples with
   ``g <= b`` seed as many Markov chains, each run for ``1 / p0`` states (the seed the first) by
   the preconditioned Crank-Nicolson proposal ``x' = rho x + sqrt(1 - rho^2) xi``, which leaves
   ``N(0, I)`` invariant, so that a proposal is accepted exactly when ``g(x') <= b`` (Papaioannou
   et al., "MCMC algorithms for subset simulation", 2015); the chains' states are the next
   level's ``n`` samples, distributed as ``N(0, I)`` conditioned on ``g <= b``;
3. the last level's fraction with ``g <= 0`` closes the product:
   ``p = p0^m (#{g <= 0} / n)`` after ``m`` intermediate levels.

All chains step together, so each step is one batch call of ``g`` (``n p0`` points). The
proposal's spread ``s = sqrt(1 - rho^2)`` adapts between levels towards an acceptance of 0.44.

The coefficient of variation (c.o.v.) follows Au and Beck: level j's fraction ``p_j`` has
``delta_j^2 = (1 - p_j) / (n p_j) (1 + gamma_j)``, where ``gamma_j`` sums the chains' lag
correlations of the indicator ``g <= b_j`` (0 at level 0, whose samples are independent); the
levels are taken as uncorrelated, ``delta^2 = sum_j delta_j^2`` (a lower bound on the true
c.o.v.: the thresholds are themselves random, and successive levels share their chains). The
interval is ``p exp(+- z delta)`` (a log-normal reading of the estimate, which is skewed right).
The tests check the estimate and the interval's coverage against ``Phi(-beta)`` of a linear
limit state, computed independently. Where the failure region is small and scattered, too few
samples per level seed too few chains to find all of it and the estimate runs low
(docs/worst-case.md#rare-failures measures it for the closed loop).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

#: Target acceptance rate of the chains' proposals (Papaioannou et al. 2015).
TARGET_ACCEPTANCE = 0.44
#: The proposal's spread ``sqrt(1 - rho^2)`` at the first level (each dimension in units of one
#: standard deviation), and its bounds.
SPREAD0, SPREAD_MIN, SPREAD_MAX = 0.6, 0.05, 1.0
#: z of the two-sided 95 % interval.
Z95 = 1.959963984540054


def _gamma(indicators: np.ndarray, p: float) -> float:
    """Au and Beck's correlation factor of one level: ``indicators`` (n_c, n_s), the chains'
    indicators of ``g <= b`` (n_c chains of n_s states), ``p`` their mean."""
    n_c, n_s = indicators.shape
    var = p * (1.0 - p)
    if var <= 0 or n_s < 2:
        return 0.0
    gamma = 0.0
    for k in range(1, n_s):
        r = np.mean(indicators[:, : n_s - k] * indicators[:, k:]) - p * p
        gamma += 2.0 * (1.0 - k / n_s) * r / var
    return max(gamma, 0.0)


def _grow_chains(evaluate, seeds_x, seeds_g, b, spread, n_steps, rng):
    """Markov chains from each seed (its first state), ``n_steps`` states each, by the pCN
    proposal of spread ``spread``, accepted where ``g <= b``: all chains' states (n, dim) chain
    by chain, their ``g`` and the acceptance rate. One batch call of ``g`` per step."""
    n_seeds, dim = seeds_x.shape
    chains_x = np.empty((n_seeds, n_steps, dim))
    chains_g = np.empty((n_seeds, n_steps))
    chains_x[:, 0], chains_g[:, 0] = seeds_x, seeds_g
    rho = math.sqrt(max(0.0, 1.0 - spread * spread))
    accepted = 0
    for k in range(1, n_steps):
        cur_x, cur_g = chains_x[:, k - 1], chains_g[:, k - 1]
        prop = rho * cur_x + spread * rng.standard_normal(cur_x.shape)
        gp = evaluate(prop)
        ok = gp <= b
        accepted += int(np.sum(ok))
        chains_x[:, k] = np.where(ok[:, None], prop, cur_x)
        chains_g[:, k] = np.where(ok, gp, cur_g)
    acc = accepted / (n_seeds * (n_steps - 1))
    return chains_x.reshape(-1, dim), chains_g.reshape(-1), acc


def _checked(g):
    """``g`` returning float64 values, one per point, NaN as ``-inf`` (a failure)."""

    def evaluate(x):
        v = np.asarray(g(x), np.float64).reshape(-1)
        if v.shape != (x.shape[0],):
            raise ValueError(f"rare: g returned shape {v.shape} for {x.shape[0]} points")
        return np.where(np.isnan(v), -np.inf, v)

    return evaluate


def _threshold(gx: np.ndarray, n_seeds: int) -> tuple[np.ndarray, float]:
    """(the order of ``gx``, the level's threshold): midway between the ``n_seeds``-th and the
    next smallest value (the lower where the midpoint is not finite)."""
    order = np.argsort(gx, kind="stable")
    b = 0.5 * (gx[order[n_seeds - 1]] + gx[order[n_seeds]])
    return order, float(b if np.isfinite(b) else gx[order[n_seeds - 1]])


def _estimate(p: float, var: float) -> dict:
    """``probability``, ``cov`` and the 95 % ``interval`` ``p exp(+- z cov)`` of an estimate."""
    cov = math.sqrt(var) if p > 0 else math.inf
    interval = (p * math.exp(-Z95 * cov), p * math.exp(Z95 * cov)) if p > 0 else (0.0, math.nan)
    return dict(probability=p, cov=cov, interval=[float(interval[0]), float(interval[1])])


def _sizes(n: int, p0: float) -> tuple[int, int]:
    """(seeds, states per chain) of a level: ``n p0`` and ``1 / p0``, both whole."""
    if not 0 < p0 < 1:
        raise ValueError(f"rare: p0 must be in (0, 1), got {p0}")
    n_seeds = round(n * p0)
    n_steps = round(1.0 / p0)
    if n_seeds < 1 or abs(n_seeds - n * p0) > 1e-9:
        raise ValueError(f"rare: n * p0 must be a whole number >= 1, got n={n}, p0={p0}")
    if abs(n_steps - 1.0 / p0) > 1e-9 or n_seeds * n_steps != n:
        raise ValueError(f"rare: 1 / p0 must be a whole number, got p0={p0}")
    return n_seeds, n_steps


def subset_simulation(
    g: Callable[[np.ndarray], np.ndarray],
    dim: int,
    n: int = 1000,
    p0: float = 0.1,
    seed: int = 0,
    max_levels: int = 12,
    progress: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """The probability that ``g(x) <= 0`` for ``x ~ N(0, I_dim)``, by subset simulation (module
    docstring).

    g: a batch function, ``(m, dim)`` float64 array -> ``(m,)`` values (NaN counts as a failure:
    a rollout that broke down is a failure of the requirement too).  n: samples per level.
    p0: the levels' conditional probability (``n p0`` and ``1 / p0`` whole numbers).
    max_levels: at most this many intermediate levels (then the estimate is the last level's
    fraction times ``p0^m``, flagged ``converged = False``).  progress: called after each level
    with its row.

    Returns a dict: ``probability``, ``cov`` (Au-Beck c.o.v.), ``interval`` (95 %), ``levels``
    (per level: threshold ``b``, the fraction ``p`` below it, ``gamma``, the chains' acceptance
    and spread), ``evaluations`` (calls of g's points in all), ``converged``, ``failures``
    (the points of the last level with ``g <= 0``, (k, dim)) and their ``g`` values.
    """
    n_seeds, n_steps = _sizes(n, p0)
    rng = np.random.default_rng(seed)

    evaluate = _checked(g)
    x = rng.standard_normal((n, dim))
    gx = evaluate(x)
    evaluations, levels, spread = n, [], SPREAD0
    indicators = None  # level 0's samples are independent
    log_p, var = 0.0, 0.0
    converged = False
    for _ in range(max_levels + 1):
        order, b = _threshold(gx, n_seeds)
        last = b <= 0.0 or len(levels) == max_levels
        converged = bool(b <= 0.0)
        b = 0.0 if converged else b
        fails = gx <= (0.0 if last else b)
        p_j = float(np.mean(fails))
        ind = None if indicators is None else fails[indicators]
        gamma = 0.0 if ind is None else _gamma(ind.astype(np.float64), p_j)
        row = dict(threshold=float(b), p=p_j, gamma=float(gamma), spread=spread)
        if p_j > 0:
            log_p += math.log(p_j)
            var += (1.0 - p_j) / (n * p_j) * (1.0 + gamma)
        else:
            log_p = -math.inf
        if last:
            levels.append(row)
            if progress:
                progress(row)
            break
        # the seeds of the next level: the n p0 lowest (ties at b broken by order)
        x, gx, acc = _grow_chains(
            evaluate, x[order[:n_seeds]], gx[order[:n_seeds]], b, spread, n_steps, rng
        )
        evaluations += n_seeds * (n_steps - 1)
        row["acceptance"] = acc
        levels.append(row)
        if progress:
            progress(row)
        # adapt the spread towards the target acceptance (in log, relative to it, bounded)
        step = (acc - TARGET_ACCEPTANCE) / TARGET_ACCEPTANCE
        spread = float(np.clip(spread * math.exp(step), SPREAD_MIN, SPREAD_MAX))
        indicators = np.arange(n).reshape(n_seeds, n_steps)
    p = math.exp(log_p) if math.isfinite(log_p) else 0.0
    fail = gx <= 0.0
    return dict(
        **_estimate(p, var),
        levels=levels,
        evaluations=int(evaluations),
        converged=converged,
        n=n,
        p0=p0,
        seed=seed,
        failures=x[fail],
        failure_values=gx[fail],
    )
