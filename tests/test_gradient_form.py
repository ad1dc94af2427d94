"""The rollout's form for gradients (``Sim.for_gradient``: RK4's stages written out,
``integrators.rk4_unrolled``, fences by value) against the plain rollout (the stage loop,
``integrators.rk4``): the same final states, on the ideal paper closed loop and on the thruster
path, at gains away from 1; and its derivatives, forward mode = reverse mode = central
differences of the plain rollout (float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import auvjax as A
from auvjax import config

DT, N_STEPS = 0.01, 150
#: Initial poses of the members [x, y, z, phi, theta, psi] (m, rad).
POSES = np.array(
    [
        [3.0, -2.0, 2.5, 0.2, -0.1, 0.4],
        [-1.5, 1.0, -0.8, -0.3, 0.25, -0.6],
        [0.5, 2.5, 1.2, 0.1, 0.05, 1.1],
    ]
)
#: The gains the rollouts run at (none equal to 1, so no weight hides behind a unit factor):
#: K_d, K_v, alpha, Lambda, Delta, the filter's K.
P0 = np.array([320.0, 410.0, 0.45, 1.3, 0.8, 1.7])
#: The thruster path of tests/test_thruster_path.py (whose whole-rollout derivatives are checked
#: here): odin's thrusters saturating (redistribution), tanh per-axis limits, lag.
THRUSTERS = {"saturation": "tanh", "tau_max": 400.0, "thrusters": "odin", "lag": True}

PLAIN = A.Sim(save_every=10, for_gradient=False)
GRAD_FORMS = {
    "grad-form": A.Sim(save_every=10, for_gradient=True),
    "grad-form-checkpointed": A.Sim(save_every=10, checkpoint=True, for_gradient=True),
}
#: Primal: the two forms do the same arithmetic in another order (a fused sum of the stages
#: against a running one), so they differ by a few ulp per step, ~N_STEPS * few * eps ~ 1e-13
#: relative at most; the atol covers components that pass through zero (|eta| ~ 1 m).
PRIMAL_RTOL, PRIMAL_ATOL = 1e-12, 1e-13
#: Forward against reverse mode: the same derivative, summed in another order: eps times the
#: terms summed (N_STEPS x 4 stages of Jacobian products with gains ~1e2 to 1e3, whose
#: cancellation in a sensitivity of O(1) is what it amplifies): rtol 1e-9.
MODE_RTOL, MODE_ATOL = 1e-9, 1e-13
#: Central differences of the plain rollout, the five-point stencil with a relative step h of
#: each gain: truncation ~ h^4 |f^(5)| p^4 / 30 (the three-point h^2 term was ~1e-5 relative
#: for Delta on the thruster path at h = 1e-5, so the fourth-order stencil); rounding
#: ~ 1.5 eps |y| / (h p) with |y| ~ 3 gives ~5e-11 / p absolute, largest (~1e-10) for
#: alpha = 0.45. The step stays small because saturation switches (kinks of the thruster path)
#: lie within ~1e-4 relative of P0 for some gains: a stencil across one is off by O(1).
#: Tolerances an order or more above the errors measured (<= 3e-10 absolute).
FD_REL_STEP = 2e-5
FD_RTOL, FD_ATOL = 1e-6, 2e-9


def _system(actuators):
    cfg = config.load_config({"actuators": actuators} if actuators else {})
    return config.build_system(cfg, jnp.float64)


def _with_gains(system, p):
    ones = jnp.ones(6, p.dtype)
    gains = dataclasses.replace(
        system.ctrl.gains,
        k_d=p[0] * ones,
        k_v=p[1] * ones,
        alpha=p[2],
        lam=p[3] * ones,
        delta=p[4] * ones,
        k_filt=p[5] * ones,
    )
    return dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, gains=gains))


def _final_state(system, x0, sim):
    """The final (eta, nu) of every member, flattened, as a function of the gains P."""

    def run(p):
        _, summ = A.rollout_batch(_with_gains(system, p), x0, DT, N_STEPS, store=False, sim=sim)
        assert summ.final.eta.shape == (len(POSES), 6)
        return jnp.concatenate([summ.final.eta.ravel(), summ.final.nu.ravel()])

    return run


@pytest.fixture(scope="module", params=["paper", "thrusters"])
def case(request):
    system = _system(THRUSTERS if request.param == "thrusters" else None)
    assert (system.actuator is None) == (request.param == "paper")
    x0 = A.initial_states(system, POSES)
    return system, x0


@pytest.mark.parametrize("form", sorted(GRAD_FORMS))
def test_gradient_form_equals_the_plain_rollout(case, form):
    """The final states of the form for gradients equal the plain rollout's to round-off."""
    system, x0 = case
    p = jnp.asarray(P0)
    plain = np.asarray(jax.jit(_final_state(system, x0, PLAIN))(p))
    got = np.asarray(jax.jit(_final_state(system, x0, GRAD_FORMS[form]))(p))
    assert np.all(np.isfinite(plain))
    assert np.max(np.abs(plain[: 6 * len(POSES)])) > 0.1  # still away from the target
    np.testing.assert_allclose(got, plain, rtol=PRIMAL_RTOL, atol=PRIMAL_ATOL)


def test_thruster_case_saturates():
    """The thruster case exercises the allocation's redistribution (a thruster past its limit at
    the first step), so the comparisons above cover that path."""
    system = _system(THRUSTERS)
    x0 = A.initial_states(system, POSES[:1])
    sys_ = _with_gains(system, jnp.asarray(P0))
    act = sys_.actuator
    tau_cmd0, _ = A.controller.update(sys_.ctrl, sys_.model, x0.eta[0], x0.zf[0])
    assert np.max(np.abs(act.thrusters.b_pinv @ A.actuators.saturate(act, tau_cmd0))) > 150.0


@pytest.mark.slow
def test_gradient_form_derivatives_agree(case):
    """d(final state) / d(gains) through the form for gradients (checkpointed, as tuning uses it):
    forward mode (jvp, one tangent per gain) = reverse mode (vjp, three cotangents) =
    central differences of the plain rollout."""
    system, x0 = case
    p = jnp.asarray(P0)
    run = _final_state(system, x0, GRAD_FORMS["grad-form-checkpointed"])
    basis = jnp.eye(len(P0))
    fwd = np.asarray(jax.jit(lambda p: jax.vmap(lambda t: jax.jvp(run, (p,), (t,))[1])(basis))(p))
    fwd = fwd.T  # (outputs, gains)

    # reverse mode: three cotangents (random, fixed seed) against the same rows of forward mode
    cot = jnp.asarray(np.random.default_rng(0).normal(size=(3, fwd.shape[0])))

    def rev_rows(p):
        _, pull = jax.vjp(run, p)
        return jax.vmap(lambda c: pull(c)[0])(cot)

    rev = np.asarray(jax.jit(rev_rows)(p))
    plain = jax.jit(_final_state(system, x0, PLAIN))

    def central(j):
        at = lambda a: plain(p.at[j].mul(1 + a * FD_REL_STEP))  # noqa: E731
        return (8 * (at(1) - at(-1)) - (at(2) - at(-2))) / (12 * FD_REL_STEP * p[j])

    fd = np.stack([np.asarray(central(j)) for j in range(len(P0))], axis=1)
    assert np.all(np.isfinite(fwd)) and np.all(np.any(fwd != 0, axis=0))  # every gain acts
    np.testing.assert_allclose(rev, np.asarray(cot) @ fwd, rtol=MODE_RTOL, atol=MODE_ATOL)
    np.testing.assert_allclose(fd, fwd, rtol=FD_RTOL, atol=FD_ATOL)
