"""Min-max tuning: the gains are tuned against an adversarial pool of starts that a worst-case
search refreshes while they are tuned.

The two alternate. Every ``minmax_every`` iterations the pool (``minmax_pool`` starts of the
pose set) takes ``minmax_steps`` steps of projected gradient ascent on the cost of the current
gains (``tuning.worst``: optax Adam in the set's unit coordinates, step ``minmax_lr``); a member
whose step would end at a start from which the current gains diverge does not take it (a
diverged member costs ``divergence_cost`` with a zero gradient, so the gains could not learn
from it; each step's check is one more rollout per member, counted). In between, Adam steps on
the gains (``tuning.optimize.make_optimizer``, forward-mode gradients per pose) lower an objective
over the pool and a fresh batch of ``batch`` random starts of the training stream
(``minmax_objective``, :func:`objective_weights`): the mean cost over both together (mean), or a
weight ``1 - minmax_w_average`` on the pool's worst members (cvar: the mean of its costliest
``minmax_q`` fraction; softmax: a smooth maximum at ``minmax_temperature``) and
``minmax_w_average`` on the fresh batch's mean, which keeps the average case in view while the
pool pushes the worst. ``minmax_keep`` starts taken from the pool's past positions (at each
refresh the costliest under the current gains of those kept and of the pool's positions before
its ascent) join the pool in the gains' steps, so that a corner the pool has left still counts;
the first ``minmax_warmup`` steps are nominal ones, on the fresh batch alone. The cost is the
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
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from tuning import members, optimize, params, worst
from tuning.config import MINMAX_OBJECTIVES as OBJECTIVES


def objective_weights(
    costs: jax.Array,
    usable: jax.Array,
    n_pool: int,
    objective: str = "mean",
    q: float = 0.25,
    temperature: float = 0.05,
    w_average: float = 0.0,
) -> jax.Array:
    """Weights (B,), summing to 1, of the members of one gains step (the pool's ``n_pool``
    first, then the fresh batch): the step descends ``sum_b w_b grad cost_b``. Traceable.

    mean: 1/B each (the mean over pool and fresh batch). cvar: ``1 - w_average`` shared
    equally by the pool's ``ceil(q n_pool)`` costliest usable members (the gradient of the
    conditional value at risk, the mean of the worst q fraction), ``w_average`` equally by the
    fresh batch. softmax: ``1 - w_average`` over the pool's usable members in proportion to
    ``exp(cost / (temperature s))``, s the mean cost of those members (the gradient of the
    smooth maximum ``temperature s log sum exp(cost / (temperature s))``, s held fixed: a member
    ``temperature`` times s above another weighs e times as much), ``w_average`` as for cvar.
    A member that is not usable (diverged, or a non-finite gradient: a zero gradient) gets no
    pool weight; with none usable the pool's weight is spread over all of it."""
    costs = jax.lax.stop_gradient(jnp.asarray(costs))
    b = costs.shape[0]
    if objective == "mean":
        return jnp.full((b,), 1.0 / b, costs.dtype)
    n_fresh = b - n_pool
    c, ok = costs[:n_pool], jnp.asarray(usable[:n_pool], bool)
    n_ok = jnp.sum(ok)
    if objective == "cvar":
        k = max(1, int(np.ceil(q * n_pool - 1e-9)))
        masked = jnp.where(ok, c, -jnp.inf)
        rank = (
            jnp.zeros((n_pool,), jnp.int32)
            .at[jnp.argsort(-masked)]
            .set(jnp.arange(n_pool, dtype=jnp.int32))
        )
        k_eff = jnp.maximum(jnp.minimum(k, n_ok), 1)
        w = jnp.where(ok & (rank < k_eff), 1.0 / k_eff, 0.0).astype(costs.dtype)
    elif objective == "softmax":
        scale = jnp.sum(jnp.where(ok, c, 0.0)) / jnp.maximum(n_ok, 1)
        z = jnp.where(ok, c / (temperature * scale), -jnp.inf)
        w = jax.nn.softmax(z)
    else:
        raise ValueError(
            f"tuning.minmax_objective: expected one of {OBJECTIVES}, got {objective!r}"
        )
    w = jnp.where(n_ok > 0, w, 1.0 / n_pool)
    if n_fresh == 0:
        return w
    fresh = jnp.full((n_fresh,), w_average / n_fresh, costs.dtype)
    return jnp.concatenate([(1.0 - w_average) * w, fresh])


def member_gradients(problem: optimize.Problem):
    """jitted ``(theta, eta0 (B, 6)) -> (costs (B,), gradients (B, P) in the flat unknowns,
    usable (B,) bool)`` on nominal plants: one ``jax.jvp`` over B * P tangent members, as
    ``tuning.members.linearise`` (``members.jvp_members``, forward mode), but each pose's
    gradient kept; a member that
    diverged or whose gradient is not finite has a zero gradient and is not usable."""

    def run(theta, eta0):
        x, unravel = ravel_pytree(theta)
        p = x.shape[0]
        mem = members.tangent_members(eta0, None, p, x.dtype)
        c, bad, dc = members.jvp_members(problem, x, unravel, *mem)
        b = eta0.shape[0]
        grads = dc.reshape(b, p)
        usable = ~bad.reshape(b, p)[:, 0] & jnp.all(jnp.isfinite(grads), axis=1)
        return c.reshape(b, p)[:, 0], jnp.where(usable[:, None], grads, 0.0), usable

    return jax.jit(run)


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
    objective: str = "mean",
    q: float = 0.25,
    temperature: float = 0.05,
    w_average: float = 0.0,
    keep: int = 0,
    warmup: int = 0,
) -> optimize.TuneResult:
    """Min-max tuning of ``problem`` (nominal plants) for ``rs.iterations`` Adam steps; see the
    module docstring. ``objective``, ``q``, ``temperature``, ``w_average``: the gains' objective
    (:func:`objective_weights`); ``keep``: starts kept from the pool's past positions (the
    costliest under the current gains at each refresh), which join the pool in each gains step;
    ``warmup``: first steps on the fresh batch alone (nominal tuning), before the pool's first
    refresh.
    Returns a :class:`tuning.optimize.TuneResult` (``best_theta`` is the last gains)."""
    if objective not in OBJECTIVES:
        raise ValueError(
            f"tuning.minmax_objective: expected one of {OBJECTIVES}, got {objective!r}"
        )
    if keep > pool:
        raise ValueError(f"tuning.minmax_keep: at most minmax_pool = {pool}, got {keep}")
    t0 = time.perf_counter()
    wp = pool_problem(problem, rs)
    sp, dtype = wp.space, problem.dtype
    theta = optimize.initial_theta(problem)
    grads_of = member_gradients(problem)
    opt = optimize.make_optimizer(rs.learning_rate, rs.clip_norm)
    opt_state = opt.init(theta)
    ascent, ascend = pool_ascent(problem, wp, lr)

    n_adv = pool + keep

    _, unravel = ravel_pytree(theta)

    def make_step(n, obj):
        """The jitted gains step ``(theta, state, z) -> (theta', state', objective, costs)``
        over the poses z, the first n of them the pool's."""

        @jax.jit
        def step(th, state, z):
            costs, g, usable = grads_of(th, z)
            w = objective_weights(costs, usable, n, obj, q, temperature, w_average)
            upd, state = opt.update(unravel(w @ g), state, th)
            return optax.apply_updates(th, upd), state, jnp.sum(w * costs), costs

        return step

    step, step_nominal = make_step(n_adv, objective), make_step(0, "mean")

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
    kept = kept_cost = None
    for i in range(rs.iterations):
        fresh, _ = optimize.train_draw(problem, rs, i)
        if i < warmup:
            theta, opt_state, c, _ = step_nominal(theta, opt_state, jnp.asarray(fresh))
            rollouts += rs.batch
        if i >= warmup and (i - warmup) % every == 0:
            state = ascent.init(u)
            u_before = u
            for j in range(steps):
                u, state, obj, bad = ascend(u, state, theta)
                rollouts += 2 * pool
                held += int(np.sum(jax.device_get(bad)))
                if j == 0 and keep:
                    # the pool's positions before this refresh, at their current costs: the
                    # costliest of them and of the kept starts stay
                    cand = worst.project(sp, worst.from_unit(sp, u_before))
                    cand_cost = obj
                    if kept is not None:
                        cand = jnp.concatenate([kept, cand])
                        cand_cost = jnp.concatenate([kept_cost, cand_cost])
                    top = jnp.argsort(-jnp.where(jnp.isfinite(cand_cost), cand_cost, -jnp.inf))
                    kept = cand[top[:keep]]
            pool_worst = float(np.max(jax.device_get(obj)))
        if i >= warmup:
            z_pool = worst.project(sp, worst.from_unit(sp, u))
            if keep:
                z_pool = jnp.concatenate([z_pool, kept])
            theta, opt_state, c, costs = step(theta, opt_state, jnp.concatenate([z_pool, fresh]))
            if keep:
                kept_cost = costs[pool:n_adv]
            rollouts += n_adv + rs.batch
        entry = dict(
            iteration=i + 1,
            train_cost=float(c),
            pool_worst=pool_worst,
            pool_held=held,
            rollouts=rollouts,
            heldout_cost=None,
            values=params.values_of_flat(problem.space, theta, ravel_pytree(theta)[0]),
        )
        if (i + 1) % rs.eval_every == 0 or i + 1 == rs.iterations:
            entry["heldout_cost"] = float(np.mean(jax.device_get(ev(theta, ho_eta, None).cost)))
        entry["wall_s"] = time.perf_counter() - t0
        history.append(entry)
        worst_text = "-" if pool_worst is None else f"{pool_worst:.4g}"
        bar.set_postfix_str(f"cost={float(c):.4g} pool worst={worst_text}")
        bar.update(1)
    bar.close()
    last = next(h["heldout_cost"] for h in reversed(history) if h["heldout_cost"] is not None)
    return optimize.TuneResult(
        theta, theta, history, last, rs.iterations, False, rollouts, time.perf_counter() - t0, {}
    )
