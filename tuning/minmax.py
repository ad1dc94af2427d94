"""Min-max tuning: the gains are tuned against an adversarial pool of starts that a worst-case
search refreshes while they are tuned.

The two alternate. Every ``minmax_every`` iterations the pool (``minmax_pool`` starts of the
pose set) takes ``minmax_steps`` steps of projected gradient ascent on the cost of the current
gains (``tuning.worst``: optax Adam in the set's unit coordinates, step ``minmax_lr``); a member
whose step would end at a start from which the current gains diverge does not take it (a
diverged member costs ``divergence_cost`` with a zero gradient, so the gains could not learn
from it; each step's check is one more rollout per member, counted). In between, Adam steps on
the gains (``tuning.optimize.make_optimizer``, forward-mode gradients) lower the mean cost over
the pool together with a fresh batch of ``batch`` random starts of the training stream, so that
the gains keep the average case in view while the pool pushes the worst. The cost is the
problem's: the ``minmax`` preset adds the smooth divergence penalty (``tuning.w_divergence``,
``tuning.cost``), which the gradient sees before a member diverges. The gains returned are the
last ones (the held-out cost, an average, is recorded but does not pick them). Measured against
nominal and robust tuning: docs/worst-case.md.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from tuning import optimize, params, worst


def pool_problem(problem: optimize.Problem, rs: optimize.RunSettings) -> worst.Problem:
    """The worst-case problem of the pool: the tuning cost over the training pose set."""
    eta_d = np.asarray(problem.system.ctrl.eta_d, np.float64)
    space = worst.make_space(eta_d, rs.pose_distance, rs.pose_angle)
    return worst.make_problem(problem.system, problem.cs, "cost", space)


def pool_ascent(problem: optimize.Problem, wp: worst.Problem, lr: float):
    """(the optax Adam of the pool's ascent, step ``lr``; the jitted step
    ``(u (M, d), adam state, theta) -> (u', state', cost (M,) at u, held (M,) bool)``).

    One step of projected gradient ascent of the pool's members ``u`` (unit coordinates of
    ``wp``'s set) on the cost of the gains ``theta``. A member the step would take to a start
    from which those gains diverge stays where it is (``held``): there its cost would be a
    constant with a zero gradient, and the gains could learn nothing from it."""
    sp = wp.space
    ascent = optax.adam(lr)

    @jax.jit
    def ascend(u, state, th):
        sys = params.apply(problem.space, th, problem.system)

        def total(uu):
            z = worst.project(sp, worst.from_unit(sp, uu))
            obj = worst.objective_of(wp, worst.values(wp, z, True, system=sys))
            return jnp.sum(obj), obj

        (_, obj), g = jax.value_and_grad(total, has_aux=True)(u)
        upd, state = ascent.update(-jnp.where(jnp.isfinite(g), g, 0.0), state, u)
        u_new = worst.to_unit(sp, worst.project(sp, worst.from_unit(sp, u + upd)))
        z_new = worst.project(sp, worst.from_unit(sp, u_new))
        bad = worst.values(wp, z_new, False, system=sys).diverged
        return jnp.where(bad[:, None], u, u_new), state, obj, bad

    return ascent, ascend


def tune(
    problem: optimize.Problem,
    rs: optimize.RunSettings,
    every: int,
    pool: int,
    steps: int,
    lr: float,
    progress: bool = True,
) -> optimize.TuneResult:
    """Min-max tuning of ``problem`` (nominal plants) for ``rs.iterations`` Adam steps; see the
    module docstring. Returns a :class:`tuning.optimize.TuneResult` (``best_theta`` is the last
    gains)."""
    t0 = time.perf_counter()
    wp = pool_problem(problem, rs)
    sp, dtype = wp.space, problem.dtype
    theta = optimize.initial_theta(problem)
    grad = optimize.batch_gradient(problem, "forward")
    opt = optimize.make_optimizer(rs.learning_rate, rs.clip_norm)
    opt_state = opt.init(theta)
    ascent, ascend = pool_ascent(problem, wp, lr)

    @jax.jit
    def update(th, state, g):
        upd, state = opt.update(g, state, th)
        return optax.apply_updates(th, upd), state

    key = jax.random.fold_in(jax.random.PRNGKey(rs.seed), 7)
    u = worst.to_unit(sp, worst.draw(sp, key, pool, dtype))
    ev = optimize.batch_evaluator(problem)
    ho_eta, _ = optimize.heldout_draw(problem, rs, perturbed=False)
    history, rollouts, held = [], 0, 0
    h0 = float(np.mean(jax.device_get(ev(theta, ho_eta, None).cost)))
    history.append(
        dict(
            iteration=0,
            train_cost=None,
            heldout_cost=h0,
            rollouts=0,
            pool_worst=None,
            wall_s=time.perf_counter() - t0,
        )
    )
    bar = tqdm(total=rs.iterations, desc="tune minmax", unit="it", disable=not progress)
    pool_worst = None
    for i in range(rs.iterations):
        if i % every == 0:
            state = ascent.init(u)
            for _ in range(steps):
                u, state, obj, bad = ascend(u, state, theta)
                rollouts += 2 * pool
                held += int(np.sum(jax.device_get(bad)))
            pool_worst = float(np.max(jax.device_get(obj)))
        z_pool = worst.project(sp, worst.from_unit(sp, u))
        fresh, _ = optimize.train_draw(problem, rs, i)
        c, g, _ = grad(theta, jnp.concatenate([z_pool, fresh]), None)
        theta, opt_state = update(theta, opt_state, g)
        rollouts += pool + rs.batch
        entry = dict(
            iteration=i + 1,
            train_cost=float(c),
            pool_worst=pool_worst,
            pool_held=held,
            rollouts=rollouts,
            heldout_cost=None,
            values=params.values_of_flat(
                problem.space, theta, jax.flatten_util.ravel_pytree(theta)[0]
            ),
        )
        if (i + 1) % rs.eval_every == 0 or i + 1 == rs.iterations:
            entry["heldout_cost"] = float(np.mean(jax.device_get(ev(theta, ho_eta, None).cost)))
        entry["wall_s"] = time.perf_counter() - t0
        history.append(entry)
        bar.set_postfix_str(f"cost={float(c):.4g} pool worst={pool_worst:.4g}")
        bar.update(1)
    bar.close()
    last = next(h["heldout_cost"] for h in reversed(history) if h["heldout_cost"] is not None)
    return optimize.TuneResult(
        theta, theta, history, last, rs.iterations, False, rollouts, time.perf_counter() - t0, {}
    )
