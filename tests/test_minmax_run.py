"""A whole min-max tuning run (``tuning.tune`` with ``optimizer = "minmax"``) at a small size:
the worst-case costs it reports equal plain re-simulations of those worst starts, the gains it
returns have a lower worst case than the starting gains, the history has one finite entry per
configured step with the configured refreshes and rollouts, and the files it writes hold the
returned result.

Float64, 100 Euler steps of 0.01 s, two training poses, a pool of two starts ascended one step per
refresh, two refreshes after one nominal step; the cost charges the divergence penalty, as the
``minmax`` preset does.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tuning_cases
from jax.flatten_util import ravel_pytree

import tuning
from auvjax import rollouts
from auvjax.closed_loop import initial_state
from auvjax.dynamics import restoring
from auvjax.kinematics import PITCH_LIMIT
from tuning import worst
from tuning.methods import minmax

#: The min-max case of the tuning tests (tests/tuning_cases.py: Adam at 0.5, the divergence
#: penalty's weight 1000, explicit Euler at 0.01 s, a pool of two starts ascended one step per
#: refresh, a refresh every two steps after one nominal step), run for five steps with a
#: held-out score at each: refreshes at steps 1 and 3 (0-based).
RUN = {**tuning_cases.METHODS["minmax"], "iterations": 5, "eval_every": 1, "patience": 10}
#: The run's monitor integrals (the ascent's rollout form) against trapezoid sums over a stored
#: plain rollout, both float64: the same steps, summed in another order. Round-off of the 100
#: samples' sums (~100 eps = 2e-14 of the cost) times the growth of rounding differences
#: along a stable 1 s rollout, with room for a factor 1e3 of it.
RESIM_RTOL = 1e-10


def _plain_cost(problem, theta, eta0) -> float:
    """The tuning cost of one start by the definitions (tuning.cost's docstring), from the
    stored trajectory of the plain rollout: trapezoid weights, NumPy float64."""
    cs = problem.cs
    sys = tuning.with_gains(problem, theta)
    x0 = initial_state(sys, jnp.asarray(eta0))
    traj, summ = _rollout(sys, x0, cs.dt, cs.n_steps, sim=cs.sim(for_gradient=False))
    if bool(summ.diverged):
        return float(cs.divergence_cost)
    n, t_final = cs.n_steps, cs.n_steps * cs.dt
    w = np.full(n + 1, cs.dt)
    w[0] = w[-1] = 0.5 * cs.dt
    t = np.asarray(traj.t, np.float64)
    eta = np.asarray(traj.eta, np.float64)
    g = np.asarray(restoring(sys.model, traj.eta.T), np.float64).T
    e = (eta - np.asarray(sys.ctrl.eta_d)) / np.asarray(cs.error_scale)
    u = (np.asarray(traj.tau, np.float64) - g) / np.asarray(cs.torque_scale)
    err = cs.w_error * 2.0 / t_final**2 * np.sum(w * t * np.sum(e**2, axis=1))
    effort = cs.w_torque / t_final * np.sum(w * np.sum(u**2, axis=1))
    pen = cs.w_divergence / t_final * np.sum(w * (eta[:, 4] / PITCH_LIMIT) ** 8)
    return float(err + effort + pen)


_rollout = jax.jit(rollouts.rollout, static_argnames=("n_steps", "sim"))


def _heldout_pool_starts(problem, settings, theta) -> np.ndarray:
    """The held-out pool's starts (pool, 6) after its ascent against ``theta``: its own draw
    (key ``seed`` folded with 8), ``minmax.steps`` projected Adam steps from a fresh state."""
    mm = settings.minmax
    wp = minmax.pool_problem(problem, settings)
    ascent, ascend = minmax.pool_ascent(problem, wp, mm.lr)
    key = jax.random.fold_in(jax.random.PRNGKey(settings.seed), 8)
    u = worst.to_unit(wp.space, worst.draw(wp.space, key, mm.pool, problem.dtype))
    state = ascent.init(u)
    for _ in range(mm.steps):
        u, state, _, _ = ascend(u, state, theta)
    return np.asarray(worst.project(wp.space, worst.from_unit(wp.space, u)))


@pytest.mark.slow
def test_minmax_run_reports_resimulated_worst_cases_and_lowers_the_worst_case(tmp_path):
    out = tmp_path / "run"
    problem, settings = tuning_cases.problem(**RUN)
    mm = settings.minmax
    theta0 = tuning.initial_theta(problem)
    res = tuning.tune(problem, settings, out, progress=False)
    hist = res.history

    # the configured steps ran: one entry for the start and one per step, none stopped early
    assert res.method == "minmax" and res.iterations == settings.iterations
    assert not res.stopped_early
    assert [h["iteration"] for h in hist] == list(range(settings.iterations + 1))
    # each step's rollouts as configured: the nominal step its batch; a pool step the pool, the
    # kept starts and the batch, and a refresh two rollouts per member and ascent step
    refresh = [i >= mm.warmup and (i - mm.warmup) % mm.every == 0 for i in range(5)]
    assert refresh == [False, True, False, True, False]
    per_step = [
        settings.batch
        if i < mm.warmup
        else mm.pool + mm.keep + settings.batch + refresh[i] * 2 * mm.pool * mm.steps
        for i in range(settings.iterations)
    ]
    assert [h["rollouts"] for h in hist] == [0, *np.cumsum(per_step).tolist()]
    assert res.rollouts == sum(per_step)
    # the history is finite; the pool's worst is reported from the first refresh on and
    # changes at refreshes only
    keys = ("heldout_cost", "heldout_pool_worst", "heldout_objective")
    for h in hist:
        assert all(np.isfinite(h[k]) for k in keys), h
    for h in hist[1:]:
        assert np.isfinite(h["train_cost"]) and h["pool_held"] >= 0, h
    worst_at = [h["pool_worst"] for h in hist[1:]]
    assert worst_at[0] is None and all(np.isfinite(w) for w in worst_at[1:])
    assert worst_at[2] == worst_at[1] and worst_at[4] == worst_at[3]
    assert worst_at[3] != worst_at[1]

    # the best gains are those of the lowest held-out objective, and a step found them
    best = min(hist, key=lambda h: h["heldout_objective"])
    assert res.best_score == best["heldout_objective"] < hist[0]["heldout_objective"]
    assert res.best_heldout == best["heldout_cost"]
    x_best = ravel_pytree(res.best_theta)[0]
    assert not np.array_equal(x_best, ravel_pytree(theta0)[0])

    # the reported worst case of the held-out pool, at the start and at the best gains, is
    # the plain re-simulation of the costliest of the pool's ascended starts
    starts, worst_cost = {}, {}
    for name, theta, h in (("start", theta0, hist[0]), ("best", res.best_theta, best)):
        starts[name] = _heldout_pool_starts(problem, settings, theta)
        costs = [_plain_cost(problem, theta, z) for z in starts[name]]
        worst_cost[name] = max(costs)
        assert h["heldout_pool_worst"] == pytest.approx(worst_cost[name], rel=RESIM_RTOL)
    # and the held-out mean cost re-simulated likewise
    ho_eta, _ = tuning.heldout_draw(problem, settings)
    plain = np.mean([_plain_cost(problem, res.best_theta, z) for z in ho_eta])
    assert best["heldout_cost"] == pytest.approx(plain, rel=RESIM_RTOL)

    # the min-max gains' worst case, over the starts found against either gain set and
    # re-simulated for both, is below that of the starting gains
    every = np.concatenate([starts["start"], starts["best"]])
    w_start = max(_plain_cost(problem, theta0, z) for z in every)
    w_best = max(_plain_cost(problem, res.best_theta, z) for z in every)
    assert w_best < w_start, (w_best, w_start)

    # the files hold the returned result
    saved = json.loads((out / "history.json").read_text())["iterations"]
    assert len(saved) == len(hist)
    for s, h in zip(saved, hist, strict=True):
        for k in ("iteration", "rollouts", "train_cost", "pool_worst", "pool_held", *keys):
            assert s.get(k) == h.get(k), (k, s.get(k), h.get(k))
        assert s["values"] == pytest.approx(h["values"], rel=1e-15)
    record = json.loads((out / "checkpoint.json").read_text())
    assert record["iteration"] == res.iterations and record["rollouts"] == res.rollouts
    assert record["best_score"] == res.best_score
    assert record["best_iteration"] == best["iteration"]
    with np.load(out / "checkpoint.npz") as z:
        np.testing.assert_array_equal(z["best__000"], np.asarray(x_best))
        # the state's first leaves are the gains after the last step
        last = [z[f"state__{i:03d}"] for i in range(len(res.last_theta))]
    np.testing.assert_array_equal(np.stack(last), np.asarray(ravel_pytree(res.last_theta)[0]))
