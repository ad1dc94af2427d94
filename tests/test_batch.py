"""Batches: a vmapped batch equals a loop of single rollouts, and jitted batches do not recompile
for new initial poses or new gains of the same shape."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import auvjax as A
from auvjax import actuators, config, controller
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
        system,
        A.initial_states(system, eta0),
        DT,
        N_STEPS,
        monitors=mons,
        sim=A.Sim(save_every=SAVE),
    )
    single = jax.jit(
        lambda s, x: A.rollout(s, x, DT, N_STEPS, monitors=mons, sim=A.Sim(save_every=SAVE))
    )
    for i in range(eta0.shape[0]):
        traj, summ = single(system, A.initial_state(system, eta0[i]))
        for a, b in zip(
            jax.tree.leaves((traj, summ)), jax.tree.leaves((traj_b, sum_b)), strict=True
        ):
            # the same operations, fused differently: float64 round-off ~1e-16 per step, times
            # 200 steps and the stable loop's amplification (gains ~1e2): 1e-12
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
        stacked,
        A.initial_states(base, eta0),
        DT,
        N_STEPS,
        batched_system=True,
        sim=A.Sim(save_every=SAVE),
    )
    for i, system in enumerate(systems):
        _, summ = A.rollout(
            system, A.initial_state(system, eta0[i]), DT, N_STEPS, sim=A.Sim(save_every=SAVE)
        )
        # as above: float64 round-off ~1e-16 per step, times 200 steps and the loop's gains
        np.testing.assert_allclose(
            np.asarray(sum_b.final.eta[i]), np.asarray(summ.final.eta), rtol=1e-12
        )


def test_no_recompile_for_new_poses_or_gains():
    system = A.make_system(A.odin(), A.paper_controller())

    def run(s, e):
        return A.rollout_batch(s, A.initial_states(s, e), DT, N_STEPS, sim=A.Sim(save_every=SAVE))

    jax.block_until_ready(run(system, _poses(4, seed=2)))
    before = A.rollout_batch._cache_size()
    new_gains = A.make_gains(k_d=250.0, alpha=0.7)
    system2 = dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, gains=new_gains))
    out_a = run(system, _poses(4, seed=3))
    out_b = run(system2, _poses(4, seed=3))
    jax.block_until_ready((out_a, out_b))
    assert A.rollout_batch._cache_size() == before
    assert not np.allclose(np.asarray(out_a[1].final.eta), np.asarray(out_b[1].final.eta))


#: Realistic closed loops of the batch-last check (float64): thrusters with saturation and lag,
#: a slow noisy sensor (both velocity sources), a Gauss-Markov current, and all together.
REALISTIC = {
    "thrusters-clip-lag": {
        "actuators": {"saturation": "clip", "tau_max": 500.0, "thrusters": "odin", "lag": True}
    },
    "sensing-difference-current": {
        "controller": {"law": "measured"},
        "sensing": {"position_std": 0.02, "attitude_std": 0.005, "period": 3},
        "current": {"velocity": [0.3, 0.1, 0.0], "drift_std": [0.05, 0.05, 0.0]},
    },
    "all": {
        "actuators": {"saturation": "tanh", "tau_max": 400.0, "thrusters": "odin", "lag": True},
        "sensing": {"position_std": 0.02, "attitude_std": 0.005, "period": 2},
        "current": {"velocity": [0.3, 0.1, 0.0], "drift_std": [0.05, 0.05, 0.0]},
    },
}
#: Batch-last against one-vehicle rollouts of a realistic loop: the same operations but fused
#: differently (round-off, float64; the thrusters saturate, so differences in the last bits
#: also pass through the allocation's active-set decisions).
#: Round-off ~1e-16 per step, times 100 steps and the loop's amplification, times the
#: saturated allocation's and the thruster lag's conditioning (~1e2 more than the ideal
#: loop's 1e-12): 1e-10.
REALISTIC_RTOL, REALISTIC_ATOL = 1e-10, 1e-10


@pytest.mark.slow
@pytest.mark.parametrize("name", list(REALISTIC))
def test_realistic_batch_last_equals_vmapped_single_rollouts(name):
    """rollout_batch rolls a realistic closed loop out batch-last (every leaf of the state
    component-first, each member drawing from its own key); its results equal a vmap of
    one-vehicle rollouts, leaf by leaf, monitors included."""
    section = dict(REALISTIC[name])
    if "sensing" in section and name.startswith("sensing-difference"):
        section["sensing"] = dict(section["sensing"], velocity="difference")
    system = config.build_system(config.load_config(section), jnp.float64)
    eta0 = _poses(6, seed=4)
    x0 = A.initial_states(system, eta0)
    mons = (montecarlo.settle_monitor(tuple(controller.PAPER_TARGET), 0.1, 0.05, 1.0, 1.0),)
    kw = dict(sim=A.Sim(save_every=SAVE // 2), monitors=mons)
    got = A.rollout_batch(system, x0, DT, N_STEPS // 2, **kw)
    single = jax.jit(jax.vmap(lambda x: A.rollout(system, x, DT, N_STEPS // 2, **kw)))
    want = single(x0)
    assert not np.any(np.asarray(want[1].diverged))
    for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(got), strict=True):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=REALISTIC_RTOL, atol=REALISTIC_ATOL
        )
    if system.actuator is not None:
        # the case under test: at the start the pseudo-inverse of the (saturated) command is
        # beyond the thrusters' limits, so the allocation redistributes
        x = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), x0)
        tau_cmd, _ = controller.update(system.ctrl, system.model, x.eta, x.zf, nu=x.nu)
        act = system.actuator
        f0 = act.thrusters.b_pinv @ actuators.saturate(act, tau_cmd)
        assert np.all(np.max(np.abs(np.asarray(f0)), axis=0) > 150.0)
