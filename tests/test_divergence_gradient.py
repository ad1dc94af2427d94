"""A member that diverges mid-run in a batch of the tuning cost: the batch's cost and gradient in
the gains stay finite, the member is flagged diverged and costs ``divergence_cost``, and the
gradient is that of the batch with the member's constant cost: the mean over the batch of the
other members' gradients, equal to central differences of the same mean cost (float64).

The diverging member: stiff gains (a strong attitude loop) from a start pitched 0.45 rad and
6 m above the target, whose heave force pitches the vehicle through the Euler singularity's
margin a few steps into the run; the other two starts settle.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import tuning
from auvjax import config as scenario, rollouts
from auvjax.closed_loop import initial_state
from auvjax.kinematics import PITCH_LIMIT
from tuning import cost, params

STIFF = dict(k_d=66.64, k_v=317.3, lam=0.9053, delta=0.6243, alpha=2.078)
DIVERGES = 1
ETA0 = np.array(
    [
        [6.0, -2.0, 4.0, 0.0, 0.1, 0.1],
        [11.729, 3.0909, -1.3672, 0.316, 0.45, 0.4664],
        [3.0, 1.0, 2.5, 0.2, -0.1, 0.0],
    ]
)
#: Central-difference step in the unconstrained gains.
FD_STEP = 1e-5
#: Forward mode against central differences, relative to the gradient's norm: truncation
#: ~ FD_STEP^2 times the third derivative, rounding ~ eps |cost| / FD_STEP = 4e-10 of it.
FD_RTOL = 1e-6
#: The batch's gradient against the other members' alone: the same derivatives, averaged in
#: another order (float64 round-off).
SUM_RTOL = 1e-12


def _problem():
    cfg = scenario.merge(scenario.load_config(), {"controller": STIFF})
    settings = tuning.settings({"cost.t_final": 2.0, "cost.dt": 0.05, "cost.segment": 10})
    system = scenario.build_system(cfg, jnp.float64)
    cs = cost.settings_of(settings.cost, cfg.settle)
    return tuning.make_problem(system, params.space_of(settings), cs)


@pytest.mark.slow
def test_a_member_diverging_mid_run_is_flagged_and_its_gradient_is_zero():
    pr = _problem()
    cs = pr.cs
    # the member diverges mid-run: well after the first step, with its pitch clear of the
    # margin on both sides of the crossing (no rounding can move the step)
    sys0 = pr.system
    traj, summ = jax.jit(rollouts.rollout, static_argnames="n_steps")(
        sys0, initial_state(sys0, jnp.asarray(ETA0[DIVERGES])), cs.dt, n_steps=cs.n_steps
    )
    k = int(summ.diverged_step)
    assert bool(summ.diverged) and 3 <= k < cs.n_steps // 2, k
    pitch = np.asarray(traj.eta)[:, 4]
    assert np.max(np.abs(pitch[:k])) < PITCH_LIMIT - 0.05

    theta = tuning.initial_theta(pr)
    x0, unravel = ravel_pytree(theta)
    c, g, res = pr.programs.gradient["forward"](theta, jnp.asarray(ETA0), None)
    grad = np.asarray(ravel_pytree(g)[0])
    # finite cost and gradient; the member flagged, at its penalty, the others not
    assert np.isfinite(float(c)) and np.all(np.isfinite(grad))
    assert np.asarray(res.diverged).tolist() == [i == DIVERGES for i in range(len(ETA0))]
    costs = np.asarray(res.cost)
    assert costs[DIVERGES] == cs.divergence_cost
    assert np.all(costs[np.arange(3) != DIVERGES] < cs.divergence_cost)
    assert float(c) == pytest.approx(np.mean(costs), rel=1e-15)

    # central differences of the same batch cost, every member at the perturbed gains in one
    # call; the member stays diverged at every point, so its cost is the constant penalty
    p = x0.shape[0]
    pts = jnp.concatenate([x0 + FD_STEP * np.eye(p), x0 - FD_STEP * np.eye(p)])
    at = jax.jit(jax.vmap(lambda x: pr.programs.evaluate(unravel(x), jnp.asarray(ETA0), None)))
    r = at(pts)
    div = np.asarray(r.diverged)
    assert np.all(div[:, DIVERGES]) and not np.any(np.delete(div, DIVERGES, 1))
    member_costs = np.asarray(r.cost)
    np.testing.assert_array_equal(member_costs[:, DIVERGES], cs.divergence_cost)
    fd = lambda m: (m[:p] - m[p:]) / (2 * FD_STEP)  # noqa: E731
    batch_fd = fd(member_costs.mean(axis=1))
    scale = np.linalg.norm(batch_fd)
    assert scale > 1e-3  # a real gradient, carried by the other members
    np.testing.assert_allclose(grad, batch_fd, rtol=0, atol=FD_RTOL * scale)
    # = the batch without the member's contribution: the other members' gradient, weighted
    # by their share of the batch
    others = np.delete(member_costs, DIVERGES, 1).mean(axis=1)
    np.testing.assert_allclose(grad, 2 / 3 * fd(others), rtol=0, atol=FD_RTOL * scale)
