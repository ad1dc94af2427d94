"""Batches: a vmapped batch equals a loop of single rollouts, and jitted batches do not recompile
for new initial poses or new gains of the same shape."""

import dataclasses

import jax
import numpy as np

import auvjax as A
from auvjax import controller
from auvjax.experiments import montecarlo

DT, N_STEPS, SAVE = 0.02, 200, 20


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(0, 12, (n, 3)), rng.uniform(-0.5, 0.5, (n, 3))], axis=1)


def test_batch_equals_loop_of_single_rollouts():
    """The batch-last rollout of the ideal loop (monitors mapped over members) = one by one."""
    system = A.make_system(A.odin(), A.paper_controller())
    eta0 = _poses(8)
    mons = (
        montecarlo.settle_monitor(tuple(controller.PAPER_TARGET), 0.1, 0.05, 1.0, 1.0),
        montecarlo.v_check_monitor(1e-9),
    )
    traj_b, sum_b = A.rollout_batch(
        system, A.initial_states(system, eta0), DT, N_STEPS, save_every=SAVE, monitors=mons
    )
    single = jax.jit(lambda s, x: A.rollout(s, x, DT, N_STEPS, save_every=SAVE, monitors=mons))
    for i in range(eta0.shape[0]):
        traj, summ = single(system, A.initial_state(system, eta0[i]))
        for a, b in zip(
            jax.tree.leaves((traj, summ)), jax.tree.leaves((traj_b, sum_b)), strict=True
        ):
            np.testing.assert_allclose(np.asarray(b[i]), np.asarray(a), rtol=1e-12, atol=1e-12)


def test_batch_over_systems_equals_loop():
    base = A.make_system(A.odin(), A.paper_controller())
    systems = [
        dataclasses.replace(
            base,
            plant=dataclasses.replace(base.plant, mass=base.plant.mass * s),
            ctrl=dataclasses.replace(
                base.ctrl, gains=dataclasses.replace(base.ctrl.gains, k_d=base.ctrl.gains.k_d * s)
            ),
        )
        for s in (0.9, 1.0, 1.2)
    ]
    eta0 = _poses(3, seed=1)
    stacked = A.batch.stack_systems(systems)
    _, sum_b = A.rollout_batch(
        stacked, A.initial_states(base, eta0), DT, N_STEPS, save_every=SAVE, batched_system=True
    )
    for i, system in enumerate(systems):
        _, summ = A.rollout(system, A.initial_state(system, eta0[i]), DT, N_STEPS, save_every=SAVE)
        np.testing.assert_allclose(
            np.asarray(sum_b.final.eta[i]), np.asarray(summ.final.eta), rtol=1e-12
        )


def test_no_recompile_for_new_poses_or_gains():
    system = A.make_system(A.odin(), A.paper_controller())
    run = lambda s, e: A.rollout_batch(s, A.initial_states(s, e), DT, N_STEPS, save_every=SAVE)  # noqa: E731
    jax.block_until_ready(run(system, _poses(4, seed=2)))
    before = A.rollout_batch._cache_size()
    new_gains = A.make_gains(k_d=250.0, alpha=0.7)
    system2 = dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, gains=new_gains))
    out_a = run(system, _poses(4, seed=3))
    out_b = run(system2, _poses(4, seed=3))
    jax.block_until_ready((out_a, out_b))
    assert A.rollout_batch._cache_size() == before
    assert not np.allclose(np.asarray(out_a[1].final.eta), np.asarray(out_b[1].final.eta))
