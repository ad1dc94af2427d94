"""A member that diverges mid-run is frozen at its last good state, at the right step, and the
rest of its batch is unaffected: in the batch-last layout (the ideal closed loop, one shared
system) and in the vmapped one (one system per member), against the independent NumPy reference.

The scenario: a target pitched to 1.54 rad, 0.02 rad short of the divergence margin, and a weak
filtered-error gain (K_v = 100), so that some starts swing through the Euler singularity's margin
(|theta| >= PITCH_LIMIT) after a few tenths of a second and others settle.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import auvjax as A
from auvjax import kinematics, regions

DT, N_STEPS = 0.01, 300
ETA_D = [8.0, 0.0, 5.0, 0.0, 1.54, 0.0]
K_V = 100.0
ETA0 = np.array(
    [
        [8.0, 0.0, 5.0, 0.0, 1.54, 0.0],  # at the target: stays
        [7.5, 0.2, 5.0, 0.1, 0.9, 0.0],  # diverges mid-run
        [7.9, 0.0, 5.0, 0.0, 1.54, 0.0],  # 0.1 m off the target: settles
        [8.0, 0.0, 5.2, 0.0, 1.45, 0.0],  # diverges early
    ]
)
#: States before the divergence: JAX and the reference differ by float64 rounding only, which the
#: 1/cos(theta) terms of the kinematics amplify near the singular pitch (cos(theta) ~ 0.01).
#: Both RK4 at the same dt: eps (2.2e-16) per step, times 300 steps and 1/cos(theta) ~ 1e2 per
#: stage, compounded by the flow's growth towards the singularity: 1e-7.
RTOL, ATOL = 1e-7, 1e-8
#: A batch against one-vehicle rollouts of its members: the same arithmetic fused differently.
#: eps per step, times 300 steps and the 1e2 of 1/cos(theta): 1e-9 (less growth: one program).
ONE_RTOL, ONE_ATOL = 1e-9, 1e-10


def _system():
    ctrl = A.make_controller(A.make_gains(k_v=K_V), regions.paper_regions(ETA_D), ETA_D)
    return A.make_system(A.odin(), ctrl)


@pytest.fixture(scope="module")
def expected():
    """Reference trajectories (N, T+1, 18) and each member's first bad step (-1: none)."""
    p, c = reference.odin_params(), reference.paper_controller()
    c["k_v"] = K_V * np.ones(6)
    c["eta_d"] = np.asarray(ETA_D)
    x0 = np.concatenate([ETA0, np.zeros_like(ETA0), -(ETA0 - c["eta_d"])], axis=1)
    traj = reference.simulate_batch(p, c, x0, DT, N_STEPS)
    steps = []
    for member in traj:
        bad = ~np.all(np.isfinite(member), axis=1) | (
            np.abs(member[:, 4]) >= kinematics.PITCH_LIMIT
        )
        first = np.flatnonzero(bad)
        steps.append(int(first[0]) if first.size else -1)
        if first.size:  # a crossing well clear of the margin, so rounding cannot move the step
            k = first[0]
            assert member[k - 1, 4] < kinematics.PITCH_LIMIT - 1e-4
            assert (
                abs(member[k, 4]) > kinematics.PITCH_LIMIT + 1e-4
                or not np.isfinite(member[k]).all()
            )
    assert steps[0] == -1 and steps[2] == -1 and 100 < steps[1] < 250 and 0 < steps[3] < 100
    return traj, np.asarray(steps)


def _rollout(layout):
    system = _system()
    x0 = A.initial_states(system, ETA0)
    if layout == "batch-last":
        return A.rollout_batch(system, x0, DT, N_STEPS)
    systems = A.batch.stack_systems([system] * len(ETA0))
    return A.rollout_batch(systems, x0, DT, N_STEPS, batched_system=True)


@pytest.mark.parametrize("layout", ["batch-last", "vmapped"])
def test_diverged_member_frozen_at_its_last_good_state(layout, expected):
    ref_traj, steps = expected
    traj, summ = _rollout(layout)
    # exact: the crossings lie 1e-4 clear of the limit, far beyond the RTOL round-off below
    np.testing.assert_array_equal(np.asarray(summ.diverged), steps >= 0)
    np.testing.assert_array_equal(np.asarray(summ.diverged_step), steps)
    eta = np.asarray(traj.eta)
    assert np.all(np.isfinite(eta)) and np.all(np.isfinite(np.asarray(traj.tau)))
    for i, k in enumerate(steps):
        good = slice(None) if k < 0 else slice(0, k)
        np.testing.assert_allclose(eta[i, good], ref_traj[i, good, :6], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(
            np.asarray(traj.nu)[i, good], ref_traj[i, good, 6:12], rtol=RTOL, atol=ATOL
        )
        if k >= 0:
            # from the first bad step on, every sample repeats the last good state
            frozen = eta[i, k - 1]
            # bit-identical: the frozen samples are copies of that state
            assert np.array_equal(eta[i, k:], np.broadcast_to(frozen, eta[i, k:].shape))
            assert np.array_equal(np.asarray(summ.final.eta)[i], frozen)
            assert abs(frozen[4]) < kinematics.PITCH_LIMIT


@pytest.mark.parametrize("layout", ["batch-last", "vmapped"])
def test_the_rest_of_the_batch_is_unaffected(layout):
    """Each member's results equal those of a one-vehicle rollout of it alone."""
    traj, summ = _rollout(layout)
    system = _system()
    one = jax.jit(A.rollout, static_argnames=("n_steps",))
    for i in range(len(ETA0)):
        t_i, s_i = one(system, A.initial_state(system, ETA0[i]), DT, n_steps=N_STEPS)
        np.testing.assert_allclose(np.asarray(traj.eta)[i], t_i.eta, rtol=ONE_RTOL, atol=ONE_ATOL)
        assert bool(summ.diverged[i]) == bool(s_i.diverged)
        assert int(summ.diverged_step[i]) == int(s_i.diverged_step)


@pytest.mark.slow
def test_a_nonfinite_state_is_caught_too():
    """A member whose next state is not finite (float32, an absurd initial surge speed: the
    quadratic drag overflows) is flagged at that step and frozen at its finite start, while the
    other member runs on."""
    system = A.make_system(A.odin(jnp.float32), A.paper_controller(dtype=jnp.float32))
    eta0 = np.array([[1.5, 0.0, 1.0, 0.0, 0.0, 0.0], [2.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    nu0 = np.array([[0.0] * 6, [1e5, 0.0, 0.0, 0.0, 0.0, 0.0]])
    x0 = A.initial_states(system, eta0, nu0)
    # the step the rollout takes from the second member's start is not finite
    x1 = A.integrators.rk4(
        lambda x: A.closed_loop.rhs(system, x)[0], A.initial_state(system, eta0[1], nu0[1]), DT
    )
    assert not all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree.leaves(x1))
    traj, summ = A.rollout_batch(system, x0, DT, 20)
    assert np.asarray(summ.diverged).tolist() == [False, True]
    assert int(summ.diverged_step[1]) == 1
    eta, nu = np.asarray(traj.eta)[1], np.asarray(traj.nu)[1]
    assert np.all(np.isfinite(eta)) and np.all(np.isfinite(nu))
    # bit-identical: the frozen member repeats its (float32) start
    assert np.array_equal(eta, np.broadcast_to(eta0[1].astype(np.float32), eta.shape))
    t_0, _ = A.rollout(system, A.initial_state(system, eta0[0]), DT, n_steps=20)
    # float32 batch against one rollout: eps32 (1.2e-7) per step, times 20 steps and the
    # metre-sized pose's rounding, 1e-6
    np.testing.assert_allclose(np.asarray(traj.eta)[0], t_0.eta, rtol=1e-6, atol=1e-6)
