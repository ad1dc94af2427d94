"""Tests written against mutations of ``tuning/`` that changed results and passed every other test
(survivors of the mutation check, ``tests/mutations.py``): each test below fails under the
mutation named in its docstring.

- The gradient-free baselines minimise: a CMA-ES told the negated fitness (so maximising) drove
  its held-out cost from 28.98 to 145.97 unnoticed. The worst-case gradient search climbs.
- Robust tuning's member programs roll out the members' own plants: programs that ignore them
  give the nominal cost.
- A resumed run returns the best point of the uninterrupted run, not its last.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tuning_cases
from jax.flatten_util import ravel_pytree

import tuning
from auvjax import mismatch
from tuning import loop, members, problem as tproblem, run
from tuning.methods.base import Evaluator, Method, nothing_to_prepare

# ---- 1. the gradient-free baselines go downhill ------------------------------------------------

#: The baselines' runs: 8 generations of 8 candidates times 2 poses (16 rollouts each), the
#: held-out cost after every one. One pose per candidate (the cases' ``baseline.batch``) ranks
#: the candidates on one start pose drawn anew each generation, and CMA-ES's best held-out cost
#: then gains only 5.1 % (cmaes) and 3.2 % (pycma) in 8 generations; two poses make every
#: method's gain clear of the margin below.
BASELINE_RUN = {"iterations": 8, "eval_every": 1, "baseline.batch": 2}
#: The relative gain of the best held-out cost over the start that each baseline must exceed.
#: Measured (float64, seed 0): cmaes 11.7 %, pycma 16.3 %, random 6.4 % (28.98 to 25.60, 24.25,
#: 27.14); a search that maximises (the fitness negated in the tell, or random search keeping
#: the worst candidate) never improves on the start, so its best stays the start (a gain of 0:
#: cmaes's held-out cost climbs to 162, pycma's to 87, random's to 49). 3 % is half the smallest
#: gain measured and far above the rounding of a sum of a few costs of about 30.
BASELINE_GAIN = 0.03


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cmaes", "pycma", "random"])
def test_each_baseline_lowers_its_best_heldout_cost_below_the_start(name):
    """Mutations: ``tuning/methods/search.py``, ``_evosax``'s tell given ``-fs``; ``_pycma``'s
    ``es.tell(list(xs), (-fs).tolist())``; ``_random`` keeping ``xs[int(np.argmax(fs))]``."""
    res = tuning_cases.run_method(name, **BASELINE_RUN)
    start = res.history[0]["heldout_cost"]
    scores = [h["heldout_cost"] for h in res.history if h.get("heldout_cost") is not None]
    assert len(scores) == BASELINE_RUN["iterations"] + 1 and all(map(math.isfinite, scores))
    assert res.best_heldout == min(scores)
    assert res.best_heldout < (1.0 - BASELINE_GAIN) * start, (name, start, scores)
    if name != "random":
        # CMA-ES's recommendation, its mean, ends below the start too (24.25 and 25.60; a
        # maximising CMA-ES's mean ends at 87 and 162). Random search's need not: its incumbent
        # is the best candidate on one generation's two training poses (29.31 at the end).
        assert scores[-1] < (1.0 - BASELINE_GAIN) * start, (name, start, scores)


@pytest.mark.slow
def test_the_gradient_worst_case_search_climbs():
    """Mutation: ``tuning/methods/worst.py``, the ascent given ``+g`` (so descending). Measured
    (float64): the worst cost of the small search's two starts, 77.43, climbs at each of its
    three ascent steps, to 136.98, 138.69 and 139.41; a descending search never gets above its
    starts' (its running worst stays 77.43). Half the measured gain is the margin."""
    found = tuning_cases.run_method("worst-gradient")
    worst = [w for _, w in found.curve]
    assert len(worst) == tuning_cases.WORST_BUDGET // tuning_cases.WORST_BATCH
    assert all(b > a for a, b in zip(worst, worst[1:], strict=False)), worst
    assert worst[-1] > 1.4 * worst[0] and found.worst == worst[-1], worst


# ---- 2. the robust members roll out their own plants ------------------------------------------

#: The members' costs under the held-out perturbed plants (default ``[tuning.perturb]``
#: spreads) differ from the nominal plant's by 0.56 to 2.0 % on the four held-out poses of seed
#: 0 at the starting gains (6.207 vs 6.249, 17.81 vs 17.61, 5.557 vs 5.592, 62.76 vs 61.55), and
#: the same plants with their mass and inertia 10 % larger give costs 1.2 to 4.3 % away from
#: theirs. (Another seed's draw is no test member by member: one of its costs is within 0.02 %
#: of the first draw's.) A program that ignores the plants gives the nominal costs to rounding
#: (1e-15 relative), so 1e-3 separates the two by a factor above 5.
PLANT_EFFECT = 1e-3


def _robust_case():
    """The small problem, robust, at its starting gains: (problem, theta, held-out poses (4, 6),
    {name: plants}) with the held-out perturbed plants, the same with their mass and inertia
    10 % larger, and the nominal plant stacked once per member (the perturbed plants' shapes,
    so the same program runs all three)."""
    pr, settings = tuning_cases.problem(robust=True, heldout=4)
    eta0, drawn = tproblem.heldout_draw(pr, settings)
    n = eta0.shape[0]
    heavier = mismatch.perturb(drawn, mass=1.1)
    nominal = jax.tree.map(
        lambda a: np.broadcast_to(np.asarray(a), (n, *np.shape(a))), pr.system.plant
    )
    plants = {"drawn": drawn, "heavier": heavier, "nominal": nominal}
    return pr, tproblem.initial_theta(pr), eta0, plants


def _differ(a, b, what):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    rel = np.abs(a - b) / np.abs(b)
    assert np.all(rel > PLANT_EFFECT), (what, a, b)


def _agree(a, b, what):
    # the nominal plant per member against the batch-last program: the same float64 arithmetic
    # fused differently, round-off ~1e-16 per step times the steps and the loop's gains: 1e-12
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, err_msg=what)


def test_robust_costs_follow_the_members_plants():
    """The held-out cost of robust tuning (``Problem.programs.evaluate`` over the perturbed
    plants, through ``members.results``) and the stored residuals that LM fits
    (``members.residuals``) change with the plants, and equal the nominal plant's only when the
    plants are nominal.

    Mutations: ``tuning/members.py``, in ``results``' and in ``residuals``' ``one``, ``if plant
    is not None:`` made ``if False:``; ``_batch_last`` made ``return is_ideal(problem.system)``
    (the batch-last rollout of the nominal plant for every member); ``results``' last line made
    ``jax.vmap(one)(theta_m, eta0, None)``."""
    pr, theta, eta0, plants = _robust_case()
    evaluate = pr.programs.evaluate
    nominal = evaluate(theta, eta0, None).cost  # the batch-last rollout of the nominal plant
    cost = {k: evaluate(theta, eta0, p).cost for k, p in plants.items()}
    _agree(cost["nominal"], nominal, "nominal plants through the per-member rollouts")
    _differ(cost["drawn"], nominal, "robust held-out costs vs the nominal plant's")
    _differ(cost["heavier"], cost["drawn"], "the drawn plants vs the same 10 % heavier")
    mean = float(np.mean(cost["drawn"]))
    assert abs(mean - float(np.mean(nominal))) > PLANT_EFFECT * mean

    theta_m = members.broadcast(theta, eta0.shape[0])
    sq = jax.jit(lambda p: members.residuals(pr, theta_m, eta0, p).r ** 2)
    res = {k: np.sum(sq(p), axis=(1, 2)) for k, p in plants.items()}
    _agree(res["nominal"], nominal, "the nominal plants' residuals")
    _agree(res["drawn"], cost["drawn"], "the perturbed plants' residuals")
    _differ(res["drawn"], res["nominal"], "residuals of the perturbed vs the nominal plants")
    _differ(res["heavier"], res["drawn"], "residuals of the drawn vs the heavier plants")


@pytest.mark.slow
@pytest.mark.parametrize("residual_form", [True, False], ids=["residuals", "costs"])
def test_robust_linearisation_follows_the_members_plants(residual_form):
    """The forward-mode linearisation of the gradient methods (``members.linearise``: in
    residual form as LM runs it, in cost form as Adam and L-BFGS do) over the tangent members
    (``tangent_members``) and over the primal members of a held-out evaluation
    (``primal_members``) sees the members' plants.

    Mutations: ``tuning/members.py``, ``tangent_members`` returning ``rep(eta0), tangents,
    None``; ``primal_members`` returning ``pad(eta0), xp.zeros((n_members, p), dtype), None``;
    ``jvp_members``' ``f`` calling ``residuals(problem, jax.vmap(unravel)(z), e, None)``
    (residual form) or ``results(problem, jax.vmap(unravel)(z), e, None)`` (cost form)."""
    pr, theta, eta0, plants = _robust_case()
    x, unravel = ravel_pytree(theta)
    p, n = x.size, eta0.shape[0]
    lin = jax.jit(
        lambda mem: members.linearise(
            pr, x, unravel, *mem, residual_form=residual_form, shard=False
        )
    )
    tangent = {k: lin(members.tangent_members(eta0, pl, p, x.dtype)) for k, pl in plants.items()}
    cost = {k: t.costs.reshape(n, p)[:, 0] for k, t in tangent.items()}
    _differ(cost["drawn"], cost["nominal"], "tangent members: perturbed vs nominal plants")
    _differ(cost["heavier"], cost["drawn"], "tangent members: drawn vs heavier plants")
    # the gradient moves with the plants as well (not only the cost)
    g = {k: np.asarray(t.grad) for k, t in tangent.items()}
    assert np.max(np.abs(g["drawn"] - g["nominal"])) > PLANT_EFFECT * np.max(np.abs(g["nominal"]))
    evaluate = pr.programs.evaluate
    for k, pl in plants.items():
        primal = lin(members.primal_members(eta0, pl, n * p, p, x.dtype))
        _agree(primal.costs[:n], cost[k], f"primal members of the {k} plants")
        _agree(primal.costs[:n], evaluate(theta, eta0, pl).cost, f"evaluation of the {k} plants")


# ---- 3. a resumed run returns the best point, not the last ------------------------------------

#: The fake method's iterates: x_k = k, its score (x - 3)^2, so the run of 6 steps is best at
#: step 3 (score 0) and ends at step 6 (score 9).
FAKE_STEPS, FAKE_BEST = 6, 3


def _down_then_up() -> tuple[Method, Evaluator]:
    """A method of the driver's shape whose held-out score falls to 0 at step 3 and rises after:
    its state a NumPy point (and a JAX copy, so both kinds of leaf go through the checkpoint)
    that moves by 1 each step."""

    def init():
        return {"x": np.zeros(2), "y": jnp.zeros(2)}

    def step(state, k):
        x = np.full(2, float(k + 1))
        return {"x": x, "y": jnp.asarray(x)}, {"rollouts": 1, "train_cost": float(k)}

    def point(state):
        return state["x"]

    def score(x):
        return {"heldout_cost": float(np.mean((np.asarray(x) - FAKE_BEST) ** 2))}

    return Method("down-then-up", init, step, point, nothing_to_prepare), Evaluator(score)


@pytest.mark.parametrize("cut", [4, 6])
def test_a_resumed_run_returns_the_best_point_not_the_last(tmp_path, cut):
    """A run interrupted after its best step (cut 4: two steps to go; cut 6: finished, so the
    resume only reads the checkpoint back and rewrites it) and resumed, twice, returns the
    uninterrupted run's best point and score, which are not its last point's.

    Mutations: ``tuning/loop.py``, ``_start``'s ``return record, state, best`` made ``return
    record, state, method.point(state)``; ``run``'s ``snapshot = checkpoint.frozen(state, best)``
    made ``checkpoint.frozen(state, method.point(state))``; the resume's rewrite
    ``checkpoint.frozen(state, best)`` made ``checkpoint.frozen(state, method.point(state))``."""
    method, evaluator = _down_then_up()
    settings = loop.Settings(FAKE_STEPS, eval_every=1)
    kw = dict(progress=False, fingerprint="down-then-up")
    full = loop.run(method, evaluator, settings, **kw)
    # bit-identical: the fake method's points are integers, and a resume reloads stored values
    np.testing.assert_array_equal(full.best, np.full(2, float(FAKE_BEST)))
    np.testing.assert_array_equal(full.last, np.full(2, float(FAKE_STEPS)))
    assert full.best_score == 0.0 and full.best_iteration == FAKE_BEST

    def interrupt(entry):
        if entry["iteration"] == cut:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        loop.run(method, evaluator, settings, out=tmp_path, callback=interrupt, **kw)
    for _ in range(2):  # the second resume reads the checkpoint the first one left
        resumed = loop.run(method, evaluator, settings, out=tmp_path, resume=True, **kw)
        np.testing.assert_array_equal(resumed.best, full.best)
        np.testing.assert_array_equal(resumed.last, full.last)
        assert not np.array_equal(resumed.best, resumed.last)
        assert resumed.best_score == full.best_score
        assert resumed.best_iteration == full.best_iteration
        assert evaluator.fn(resumed.best)["heldout_cost"] == full.best_score
        assert [h["heldout_cost"] for h in resumed.history] == [
            h["heldout_cost"] for h in full.history
        ]


#: An Adam run that overshoots: at ``adam.learning_rate`` 0.3 the held-out cost of the small
#: problem falls from 28.98 to 26.224 at step 4 (the best: step 5's 26.221 is not the relative
#: gain of ``min_delta`` = 1e-3 that counts), rises to 27.33 at step 7 and ends at 26.52 at step
#: 9 (float64, seed 0). The run is cut after step 7.
OVERSHOOT = {"optimizer": "adam", "iterations": 9, "eval_every": 1, "adam.learning_rate": 0.3}
OVERSHOOT_CUT = 7


@pytest.mark.slow
def test_a_resumed_adam_run_that_overshot_returns_its_best_gains(tmp_path):
    """The same for a real method: an Adam run interrupted after it passed its best step and
    resumed returns the uninterrupted run's best gains and held-out cost, not its last.

    Mutations: as :func:`test_a_resumed_run_returns_the_best_point_not_the_last` (``_start``
    returning ``method.point(state)`` as the best; the block's checkpoint saving
    ``method.point(state)`` as the best)."""
    pr, settings = tuning_cases.problem(**OVERSHOOT)
    plan = tuning.plan(pr, settings)
    full = run.tune(pr, settings, progress=False, plan=plan)
    scores = [h["heldout_cost"] for h in full.history]
    best = scores.index(full.best_heldout)
    assert 0 < best < OVERSHOOT_CUT < settings.iterations, scores  # the run overshot
    assert full.best_heldout < min(scores[OVERSHOOT_CUT], scores[-1]), scores
    assert any(not np.array_equal(full.best_theta[k], full.last_theta[k]) for k in full.best_theta)

    def interrupt(entry):
        if entry["iteration"] == OVERSHOOT_CUT:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run.tune(pr, settings, tmp_path, progress=False, callback=interrupt, plan=plan)
    resumed = run.tune(pr, settings, tmp_path, resume=True, progress=False, plan=plan)
    # best_heldout is read from the history at the record's best iteration, which the
    # checkpoint keeps whatever point it holds: only the gains show a wrong best point
    assert resumed.best_heldout == full.best_heldout and resumed.best_score == full.best_score
    for k in full.best_theta:
        # bit-identical: the same programs continue from the checkpoint's stored state
        np.testing.assert_array_equal(resumed.best_theta[k], full.best_theta[k], err_msg=k)
        np.testing.assert_array_equal(resumed.last_theta[k], full.last_theta[k], err_msg=k)
