"""Min-max tuning: the gains are tuned against an adversarial pool of starts that a worst-case
search refreshes while they are tuned.

The two alternate, as one method of the driver's shape (``optimizer = "minmax"``, the keys of
``[tuning.minmax]``). Every ``every`` iterations the pool (``pool`` starts of the pose set) takes
``steps`` steps of projected gradient ascent on the cost of the current gains
(``tuning.worst``: optax Adam in the set's unit coordinates, step ``lr``); a member
whose step would end at a start from which the current gains diverge does not take it (a
diverged member costs ``divergence_cost`` with a zero gradient, so the gains could not learn
from it; each step's check is one more rollout per member, counted). In between, Adam steps on
the gains (``[tuning.adam]``, forward-mode gradients per pose) lower an objective over the pool
and a fresh batch of ``batch`` random starts of the training stream (``objective``,
:func:`objective_weights`): the mean cost over both together (mean), or a weight
``1 - w_average`` on the pool's worst members (cvar: the mean of its costliest ``q`` fraction;
softmax: a smooth maximum at ``temperature``) and ``w_average`` on the fresh batch's mean, which
keeps the average case in view while the pool pushes the worst. ``keep`` starts taken from the
pool's past positions (at each refresh the costliest under the current gains of those kept and of
the pool's positions before its ascent) join the pool in the gains' steps, so that a corner the
pool has left still counts; the first ``warmup`` steps are nominal ones, on the fresh batch
alone. The cost is the problem's: the ``minmax`` preset adds the smooth divergence penalty
(``tuning.cost.w_divergence``), which the gradient sees before a member diverges.

The gains are scored on held-out data by the same objective (:func:`heldout_objective`): a
held-out pool (:func:`heldout_pool`: a draw of its own, ascended ``steps`` steps against the
gains being scored) in the pool's place and the nominal held-out poses in the fresh batch's.
The score picks the best gains and stops the run early as for every method; the history
records the held-out mean cost and the held-out pool's worst beside it. A score blind to the
worst case (the objective over the random held-out poses alone) picked gains whose worst case
a fresh search found far above the last gains': docs/worst-case.md.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from tuning import members, params, worst
from tuning.config import MINMAX_OBJECTIVES as OBJECTIVES, Tuning
from tuning.methods import solvers
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of, nothing_to_prepare
from tuning.problem import Problem, heldout_draw, initial_theta, train_draw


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
            f"tuning.minmax.objective: expected one of {OBJECTIVES}, got {objective!r}"
        )
    w = jnp.where(n_ok > 0, w, 1.0 / n_pool)
    if n_fresh == 0:
        return w
    fresh = jnp.full((n_fresh,), w_average / n_fresh, costs.dtype)
    return jnp.concatenate([(1.0 - w_average) * w, fresh])


def member_gradients(problem: Problem):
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


def pool_problem(problem: Problem, settings: Tuning) -> worst.Problem:
    """The worst-case problem of the pool: the tuning cost over the training pose set."""
    eta_d = np.asarray(problem.system.ctrl.eta_d, np.float64)
    space = worst.make_space(eta_d, settings.poses.distance, settings.poses.angle)
    return worst.make_problem(problem.system, problem.cs, "cost", space)


def pool_ascent(problem: Problem, wp: worst.Problem, lr: float):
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


def heldout_objective(pool_costs: np.ndarray, costs: np.ndarray, mm) -> float:
    """The gains' objective on held-out data (host, float64), as :func:`objective_weights`
    weighs a gains step: ``pool_costs`` the held-out pool's costs after its ascent, ``costs``
    the random held-out starts'. mean: the mean over both together; cvar: ``1 - w_average``
    times the mean of the pool's costliest ``ceil(q n)`` plus ``w_average`` times the random
    starts' mean; softmax: the pool's smooth maximum ``t log sum exp(cost / t)`` (t: the
    temperature times the pool's mean) in place of the CVaR."""
    pool = np.sort(np.asarray(pool_costs, np.float64))[::-1]
    rest = np.asarray(costs, np.float64)
    if mm.objective == "mean":
        return float(np.mean(np.concatenate([pool, rest])))
    if mm.objective == "cvar":
        worst_part = float(np.mean(pool[: max(1, int(np.ceil(mm.q * pool.size - 1e-9)))]))
    else:
        t = mm.temperature * float(np.mean(pool))
        worst_part = float(t * np.log(np.sum(np.exp((pool - pool[0]) / t))) + pool[0])
    return (1.0 - mm.w_average) * worst_part + mm.w_average * float(np.mean(rest))


def heldout_pool(problem: Problem, settings: Tuning, wp: worst.Problem, ascend, ascent):
    """``theta -> costs (pool,)`` of the held-out pool: ``pool`` starts of a draw of their own
    (neither the training pool's nor a training batch's), ascended ``steps`` steps against
    ``theta`` from the same start every time (a fresh Adam state), so that the score is a
    function of the gains alone; the costs at the ascent's end (``steps + 1`` calls of the
    ascent's program, each a gradient and a check of each member)."""
    mm, sp = settings.minmax, wp.space
    key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), 8)
    u0 = worst.to_unit(sp, worst.draw(sp, key, mm.pool, problem.dtype))

    def costs(theta) -> np.ndarray:
        u, state = u0, ascent.init(u0)
        for _ in range(mm.steps):
            u, state, _, _ = ascend(u, state, theta)
        # one more call of the ascent's program gives the costs where it ended (a program of
        # their own would be one more compile)
        return np.asarray(jax.device_get(ascend(u, state, theta)[2]))

    return costs


class State(NamedTuple):
    """theta: the gains.  opt: Adam's state.  u: (pool, d) the pool in unit coordinates.
    kept: (keep, d) starts kept from the pool's past positions (zeros before the first refresh
    and with keep = 0: (0, d)), kept_cost: (keep,) their costs (-inf before).  pool_worst: ()
    the pool's worst cost at its last refresh (NaN before).  held: steps the pool's members did
    not take, in all."""

    theta: dict
    opt: object
    u: jax.Array
    kept: jax.Array
    kept_cost: jax.Array
    pool_worst: float
    held: int


def _steps(problem: Problem, settings: Tuning, unravel):
    """The jitted gains steps ``(theta, state, z) -> (theta', state', objective, costs)`` over
    the poses z: against the pool (its first ``pool + keep`` poses) and nominal."""
    mm, grads_of = settings.minmax, member_gradients(problem)
    opt = solvers.make_adam(settings.adam.learning_rate, settings.adam.clip_norm)

    def make(n, obj):
        @jax.jit
        def step(th, state, z):
            costs, g, usable = grads_of(th, z)
            w = objective_weights(costs, usable, n, obj, mm.q, mm.temperature, mm.w_average)
            upd, state = opt.update(unravel(w @ g), state, th)
            return optax.apply_updates(th, upd), state, jnp.sum(w * costs), costs

        return step

    return opt, make(mm.pool + mm.keep, mm.objective), make(0, "mean")


def _refresh(state: State, ascent, ascend, wp: worst.Problem, mm) -> tuple[State, int]:
    """The pool's ascent of ``mm.steps`` steps on the current gains (and the kept starts: the
    costliest of them and of the pool's positions before it); the state and its rollouts."""
    sp, u, kept, kept_cost = wp.space, state.u, state.kept, state.kept_cost
    a_state, held, obj = ascent.init(u), state.held, None
    for j in range(mm.steps):
        u_before = u
        u, a_state, obj, bad = ascend(u, a_state, state.theta)
        held += int(np.sum(jax.device_get(bad)))
        if j == 0 and mm.keep:
            cand = jnp.concatenate([kept, worst.project(sp, worst.from_unit(sp, u_before))])
            cand_cost = jnp.concatenate([kept_cost, obj])
            top = jnp.argsort(-jnp.where(jnp.isfinite(cand_cost), cand_cost, -jnp.inf))
            kept = cand[top[: mm.keep]]
    worst_cost = float(np.max(jax.device_get(obj)))
    state = state._replace(u=u, kept=kept, pool_worst=worst_cost, held=held)
    return state, 2 * mm.pool * mm.steps


def build(problem: Problem, settings: Tuning, theta0: dict | None = None) -> Plan:
    """The :class:`~tuning.methods.base.Plan` of min-max tuning of ``problem`` (nominal plants)
    from ``theta0`` (default: the system's gains); see the module docstring."""
    mm, batch = settings.minmax, settings.batch
    wp = pool_problem(problem, settings)
    sp, dtype = wp.space, problem.dtype
    theta = initial_theta(problem) if theta0 is None else theta0
    _, unravel = ravel_pytree(theta)
    opt, step_pool, step_nominal = _steps(problem, settings, unravel)
    ascent, ascend = pool_ascent(problem, wp, mm.lr)
    key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), 7)

    def init() -> State:
        u = worst.to_unit(sp, worst.draw(sp, key, mm.pool, dtype))
        kept = jnp.zeros((mm.keep, sp.dim), dtype)
        kept_cost = jnp.full((mm.keep,), -jnp.inf, dtype)
        return State(theta, opt.init(theta), u, kept, kept_cost, float("nan"), 0)

    def step(state: State, i: int):
        fresh = jnp.asarray(train_draw(problem, settings, i)[0])
        rollouts = 0
        if i < mm.warmup:
            th, opt_state, c, _ = step_nominal(state.theta, state.opt, fresh)
            return state._replace(theta=th, opt=opt_state), _info(state, c, batch)
        if (i - mm.warmup) % mm.every == 0:
            state, rollouts = _refresh(state, ascent, ascend, wp, mm)
        z_pool = jnp.concatenate([worst.project(sp, worst.from_unit(sp, state.u)), state.kept])
        th, opt_state, c, costs = step_pool(
            state.theta, state.opt, jnp.concatenate([z_pool, fresh])
        )
        state = state._replace(
            theta=th, opt=opt_state, kept_cost=costs[mm.pool : mm.pool + mm.keep]
        )
        return state, _info(state, c, rollouts + mm.pool + mm.keep + batch)

    evaluate = problem.programs.evaluate
    ho_eta, _ = heldout_draw(problem, settings, perturbed=False)
    pool_costs = heldout_pool(problem, settings, wp, ascend, ascent)

    def heldout(x) -> dict:
        th = unravel(jnp.asarray(x))
        costs = np.asarray(jax.device_get(evaluate(th, ho_eta, None).cost))
        pool = pool_costs(th)
        return {
            "heldout_cost": float(np.mean(costs)),
            "heldout_pool_worst": float(np.max(pool)),
            "heldout_objective": heldout_objective(pool, costs, mm),
        }

    theta_like = {k: np.asarray(v) for k, v in theta.items()}

    def describe(x) -> dict:
        return {"values": params.values_of_flat(problem.space, theta_like, np.asarray(x))}

    budgetless = dataclasses.replace(settings, iterations=0)
    identity = (problem.space, problem.cs, str(budgetless), str(dtype))
    return Plan(
        Method("minmax", init, step, lambda s: ravel_pytree(s.theta)[0], nothing_to_prepare),
        Evaluator(heldout, key="heldout_objective"),
        describe,
        lambda x: unravel(jnp.asarray(x)),
        fingerprint_of(*identity, {k: v.tolist() for k, v in theta_like.items()}),
    )


def _info(state: State, train_cost, rollouts: int) -> dict:
    return {
        "rollouts": rollouts,
        "train_cost": train_cost,
        "pool_worst": state.pool_worst,
        "pool_held": state.held,
    }
