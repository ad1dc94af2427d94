"""Gradient-free baseline at the same rollout budget: CMA-ES (the ``cma`` package, optional extra
``auvjax[cmaes]``) or, when that is not installed, random search.

Both search the same unconstrained ``theta`` as the gradient run (so the same bounds hold), start
from the same gains, and draw their poses from the same seeded training stream: generation ``g``
evaluates all its candidates on the poses of stream iteration ``g`` (common random numbers, so
candidates are ranked on equal terms). Every candidate evaluation costs ``batch`` rollouts and
counts against the budget; the held-out cost of the current recommendation (CMA-ES: the mean;
random search: the incumbent) is recorded after every generation and, as for the gradient run, is
not counted.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from tuning import optimize


class BaselineResult(NamedTuple):
    """method: "cmaes" or "random".  best_theta: the final recommendation.  history: one dict per
    generation {generation, rollouts, train_cost (best of the generation), heldout_cost}.
    rollouts: rollouts spent.  wall_s: seconds."""

    method: str
    best_theta: dict
    history: list
    rollouts: int
    wall_s: float


def cma_available() -> bool:
    """True when the optional ``cma`` package (extra ``cmaes``) is importable."""
    try:
        import cma  # noqa: F401
    except ImportError:
        return False
    return True


def popsize(n: int) -> int:
    """CMA-ES default population 4 + floor(3 ln n), used by both methods."""
    return 4 + int(3 * math.log(n))


def run(
    problem: optimize.Problem,
    rs: optimize.RunSettings,
    budget: int,
    method: str = "cmaes",
    batch: int = 8,
    sigma: float = 0.5,
    progress: bool = True,
) -> BaselineResult:
    """Spend at most ``budget`` training rollouts; ``method`` "cmaes" falls back to "random" when
    the ``cma`` package is missing (the result's ``method`` says which ran)."""
    if budget < 1:
        raise ValueError(f"tuning.baseline: budget must be positive, got {budget}")
    if method == "cmaes" and not cma_available():
        method = "random"
    t0 = time.perf_counter()
    theta0 = optimize.initial_theta(problem)
    x0, unravel = ravel_pytree(theta0)
    x0 = np.asarray(x0, np.float64)
    dtype = problem.dtype
    eval_fn = optimize.batch_evaluator(problem)
    ho_eta, ho_plants = optimize.heldout_draw(problem, rs)
    lam = popsize(x0.size)

    def to_theta(x):
        return unravel(jnp.asarray(x, dtype))

    def train_costs(xs, generation):
        eta0, plants = optimize.train_draw(problem, rs, generation, batch)
        return [float(jnp.mean(eval_fn(to_theta(x), eta0, plants).cost)) for x in xs]

    def heldout(x):
        return float(jnp.mean(eval_fn(to_theta(x), ho_eta, ho_plants).cost))

    history = [dict(generation=0, rollouts=0, train_cost=None, heldout_cost=heldout(x0))]
    spent = 0
    n_gen = budget // (lam * batch)
    if n_gen < 1:
        raise ValueError(
            f"tuning.baseline_batch: one generation ({lam} candidates x {batch} poses) exceeds "
            f"the budget of {budget} rollouts"
        )
    bar = tqdm(total=n_gen, desc=f"baseline {method}", unit="gen", disable=not progress)
    if method == "cmaes":
        import cma

        es = cma.CMAEvolutionStrategy(
            x0, sigma, {"seed": rs.seed + 1, "popsize": lam, "verbose": -9}
        )
        rec = x0
        for g in range(n_gen):
            xs = es.ask()
            fs = train_costs(xs, g)
            es.tell(xs, fs)
            spent += lam * batch
            rec = np.asarray(es.result.xfavorite)
            history.append(
                dict(
                    generation=g + 1, rollouts=spent, train_cost=min(fs), heldout_cost=heldout(rec)
                )
            )
            bar.set_postfix_str(f"held={history[-1]['heldout_cost']:.4g}")
            bar.update(1)
        best = rec
    else:
        rng = np.random.default_rng(rs.seed + 1)
        best = x0
        for g in range(n_gen):
            xs = [best] + [x0 + sigma * rng.standard_normal(x0.size) for _ in range(lam - 1)]
            fs = train_costs(xs, g)
            best = xs[int(np.argmin(fs))]
            spent += lam * batch
            history.append(
                dict(
                    generation=g + 1, rollouts=spent, train_cost=min(fs), heldout_cost=heldout(best)
                )
            )
            bar.set_postfix_str(f"held={history[-1]['heldout_cost']:.4g}")
            bar.update(1)
    bar.close()
    jax.block_until_ready(best)
    return BaselineResult(method, to_theta(best), history, spent, time.perf_counter() - t0)
