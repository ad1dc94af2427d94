"""Layout: component-first batches, and the fence that keeps XLA:CPU from recomputing shared
intermediates (a structural check on the compiled program, not a timing)."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import auvjax as A
from auvjax import closed_loop, config, kinematics, layout

#: Batched stage values equal one-vehicle values to this (same operations, float64).
#: One right-hand side, fused differently: round-off eps (2.2e-16) times its condition (the
#: mass matrix's solve and the gains' products, ~1e2 to 1e3): 1e-13; the atol 1e-10 is the
#: same for components that cancel to ~0 against forces of ~1e3 N.
BATCH_RTOL = 1e-13


def _states(system, n, seed=0):
    rng = np.random.default_rng(seed)
    eta = np.concatenate([rng.uniform(0, 12, (n, 3)), rng.uniform(-0.6, 0.6, (n, 3))], axis=1)
    x = A.initial_states(system, eta)
    nu = jnp.asarray(rng.normal(0, 0.5, (n, 6)))
    zf = x.zf + jnp.asarray(rng.normal(0, 0.3, (n, 6)))
    return x._replace(nu=nu, zf=zf)


@pytest.mark.parametrize("law", ["passive", "printed", "measured"])
def test_batch_last_rhs_equals_one_vehicle(law):
    """rhs on (6, N) states = rhs on each (6,) state, for every law (fenced inside jit: the
    token is a runtime scalar, as in the rollout)."""
    system = A.make_system(A.odin(), A.paper_controller(law))
    x = _states(system, 16)
    x_last = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), x)
    dx_b, tau_b = jax.jit(lambda s, y, t: closed_loop.rhs(s, y, token=t))(
        system, x_last, jnp.zeros(())
    )
    for i in range(16):
        xi = jax.tree.map(lambda a, i=i: a[i], x)
        dx, tau = closed_loop.rhs(system, xi)
        np.testing.assert_allclose(tau_b[:, i], tau, rtol=BATCH_RTOL, atol=1e-10)
        for a, b in zip(jax.tree.leaves(dx), jax.tree.leaves(dx_b), strict=True):
            np.testing.assert_allclose(b[:, i], a, rtol=BATCH_RTOL, atol=1e-10)


def test_columns_broadcast_and_fence_identity():
    p = jnp.arange(6.0)
    assert layout.columns(p, jnp.zeros(6)).shape == (6,)
    assert layout.columns(p, jnp.zeros((6, 5))).shape == (6, 1)
    x = jnp.linspace(-1.0, 1.0, 12).reshape(6, 2)
    out = jax.jit(lambda a: layout.fence(lambda: {"a": a, "b": 2 * a}, a))(x)
    # bit-identical: the fence passes its values through, and 2 a is exact in binary
    np.testing.assert_array_equal(out["a"], x)
    np.testing.assert_array_equal(out["b"], 2 * x)
    assert layout.fence(lambda: x, None) is x


#: Realistic conditions of the structural checks (float32, as the command line runs them).
REALISTIC = {
    "actuators": {"saturation": "clip", "thrusters": "odin", "lag": True},
    "sensing": {"position_std": 0.05, "period": 2},
    "current": {"velocity": [0.3, 0.1, 0.0], "drift_std": [0.05, 0.05, 0.0]},
}
SECTIONS = {
    "ideal": {},
    "sensing": {"sensing": REALISTIC["sensing"]},
    "realistic": REALISTIC,
}


def _program_text(kind, batched_system=False, system=None):
    """Optimised HLO of a 10-step batch rollout of 8 members, inside the caller's jit with dt
    a compile-time constant (as in the bench and in tuning)."""
    if system is None:
        system = config.build_system(config.load_config(SECTIONS[kind]), jnp.float32)
    x0 = A.initial_states(system, np.tile([1.5, 0.0, 1.0, 0.0, 0.0, 0.0], (8, 1)))
    if batched_system:
        system = A.batch.stack_systems([system] * 8)
    program = jax.jit(
        lambda s, x: A.rollout_batch(s, x, 0.01, 10, store=False, batched_system=batched_system)
    )
    return program.lower(system, x0).compile().as_text()


@pytest.mark.parametrize(
    "kind, batched_system, most",
    [("ideal", False, 4), ("sensing", True, 6), ("realistic", False, 6)],
)
@pytest.mark.slow
def test_batch_rollout_computes_attitude_trig_once_per_stage(kind, batched_system, most):
    """The compiled batch rollout evaluates the attitude sines and cosines once per
    right-hand-side evaluation: the batch-last ideal loop, the batch-last realistic loop
    (thrusters with lag, sensor, Gauss-Markov current) and a vmapped one with a sensor and one
    system per member (fenced alike, the token being the step's time).

    ``kinematics.sincos`` rounds the angles to their quadrant once per call (one
    ``round-nearest-even`` op). Without the fence XLA:CPU copies the trig into every consumer:
    with every fence removed and the polynomial kept, 18 round ops in the ideal program and 30
    in the vmapped sensing one, against 2 and 3 fenced; this guards it against a compiler change
    that would drop the fence. An unfenced trig (XLA's own ``sine``) fails it too.
    """
    if jax.default_backend() != "cpu":
        pytest.skip("the fence is a CPU measure")
    hlo = _program_text(kind, batched_system)
    n_round = len(re.findall(r"\bround-nearest-even\(", hlo))
    assert not re.findall(r"\b(sine|cosine)\(", hlo)
    # one right-hand side in the RK4 stage loop (plus the measured pose's trig with a sensor,
    # constant within a step) + the evaluation at the end
    assert 1 <= n_round <= most, n_round
    # the fenced trig the program runs (a token: the polynomial ``sincos``) is the sine and
    # cosine of the angles, to an ulp of the program's float32, at angles in three quadrants
    eta = jnp.asarray([1.0, -2.0, 0.5, 0.3, -1.2, 2.9], jnp.float32)
    got = jax.jit(lambda e, t: jnp.stack(kinematics.trig(e, t).entries()))(eta, jnp.float32(0))
    a = np.asarray(eta[3:], np.float64)
    ref = np.stack([f(x) for x in a for f in (np.sin, np.cos)])
    np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=np.finfo(np.float32).eps)


def _lapack_calls(hlo):
    return len(re.findall(r'custom_call_target="lapack_', hlo))


@pytest.mark.slow
def test_thruster_allocation_holds_no_solve():
    """The batch-last realistic rollout holds no more library (LAPACK) calls than the ideal one
    (whose only one inverts the constant mass matrix, once per rollout): the allocation reads
    its least-squares shares from the layout's table instead of solving a 6x6 system per
    member, per pass, per stage and per step. The layout without its table (the per-member
    solve of large layouts) adds them back, which this check would catch."""
    ideal = _lapack_calls(_program_text("ideal"))
    assert _lapack_calls(_program_text("realistic")) == ideal
    system = config.build_system(config.load_config(REALISTIC), jnp.float32)
    thr = dataclasses.replace(system.actuator.thrusters, subset_proj=None)
    untabled = dataclasses.replace(
        system, actuator=dataclasses.replace(system.actuator, thrusters=thr)
    )
    assert _lapack_calls(_program_text("realistic", system=untabled)) > ideal
