"""Model mismatch: the controller keeps the nominal model; perturbed plants; vmap over parameters;
a weight mismatch's steady offset by hand."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import cli, closed_loop, config, controller, mismatch, rollouts as rollout, vehicle
from auvjax.batch import initial_states, rollout_batch

TARGET = (8.0, 0.0, 5.0, 0.0, 0.0, 0.0)
STEADY_ATOL = 1e-6


def _system(plant=None, target=TARGET):
    nominal = vehicle.odin()
    ctrl = controller.paper_controller("passive", "printed")
    ctrl = controller.make_controller(ctrl.gains, ctrl.regions, target, "passive")
    return closed_loop.make_system(plant if plant is not None else nominal, ctrl, nominal)


def test_zero_spread_gives_the_nominal_plant():
    nominal = vehicle.odin()
    plants = mismatch.sample_plants(nominal, mismatch.Mismatch(), jax.random.PRNGKey(0), 4)
    for field in ("mass", "volume", "r_g", "m_a", "d_lin", "d_quad", "i_g"):
        a = np.asarray(getattr(plants, field))
        np.testing.assert_array_equal(a, np.broadcast_to(getattr(nominal, field), a.shape))


def test_sampled_plants_spread_and_stay_valid():
    nominal = vehicle.odin()
    mm = mismatch.Mismatch(mass_std=0.1, volume_std=0.1, r_g_std=0.01, damping_std=0.3)
    plants = mismatch.sample_plants(nominal, mm, jax.random.PRNGKey(1), 2000)
    log_m = np.log(np.asarray(plants.mass) / float(nominal.mass))
    assert log_m.std() == pytest.approx(0.1, rel=0.1)
    assert np.asarray(plants.r_g)[:, 2].std() == pytest.approx(0.01, rel=0.1)
    assert np.all(np.asarray(plants.d_lin) > 0) and np.all(np.asarray(plants.mass) > 0)
    # mass and volume are drawn independently, so the net buoyancy varies
    assert np.corrcoef(np.asarray(plants.mass), np.asarray(plants.volume))[0, 1] < 0.1


def test_batched_systems_keep_nominal_model():
    system = _system()
    mm = mismatch.Mismatch(mass_std=0.05, volume_std=0.05)
    plants = mismatch.sample_plants(system.model, mm, jax.random.PRNGKey(2), 3)
    batch = mismatch.batched_systems(system, plants)
    np.testing.assert_array_equal(batch.model.mass, np.full(3, float(system.model.mass)))
    np.testing.assert_array_equal(batch.plant.mass, plants.mass)


def test_vmap_over_parameters_equals_loop():
    """rollout_batch(batched_system=True) over 3 perturbed plants equals 3 single rollouts."""
    system = _system()
    mm = mismatch.Mismatch(mass_std=0.1, volume_std=0.1, r_g_std=0.01, added_mass_std=0.2)
    plants = mismatch.sample_plants(system.model, mm, jax.random.PRNGKey(3), 3)
    eta0 = jnp.array(
        [[1.5, 0.0, 1.0, 0, 0, 0], [9.0, 2.0, 4.0, 0.1, 0, 0.3], [7, -1, 6, 0, 0.1, 0]]
    )
    batched = mismatch.batched_systems(system, plants)
    _, summ = rollout_batch(
        batched, initial_states(system, eta0), 0.01, 50, store=False, batched_system=True
    )
    one = jax.jit(rollout.rollout, static_argnames=("n_steps", "store"))  # one compile for 3
    for i in range(3):
        plant_i = jax.tree.map(lambda a, i=i: a[i], plants)
        sys_i = dataclasses.replace(system, plant=plant_i)
        _, s_i = one(sys_i, closed_loop.initial_state(sys_i, eta0[i]), 0.01, 50, store=False)
        np.testing.assert_allclose(summ.final.eta[i], s_i.final.eta, rtol=1e-10, atol=1e-12)


def test_weight_mismatch_steady_offset_by_hand():
    """A plant 10 % heavier than the model: at rest at zero attitude the uncompensated net force
    in heave is dW = 0.1 m g, balanced by K_d tanh(lam eb_z) = dW (inside the spheres)."""
    nominal = vehicle.odin()
    plant = mismatch.fixed_plant(nominal, mismatch.Mismatch(mass_scale=1.1))
    system = _system(plant)
    _, summ = rollout.rollout(
        system, closed_loop.initial_state(system, jnp.asarray(TARGET)), 0.02, 7500, store=False
    )
    d_w = 0.1 * float(nominal.mass) * float(nominal.gravity)
    eb_z = np.arctanh(d_w / 300.0)
    eb = np.asarray(summ.final.eta) - np.asarray(TARGET)
    assert 0.1 < eb_z < 1.0
    np.testing.assert_allclose(eb, [0, 0, eb_z, 0, 0, 0], atol=STEADY_ATOL)


def test_mismatch_config_and_errors():
    cfg = config.load_config({"mismatch": {"mass_scale": 1.05, "r_g_offset": [0.0, 0.0, 0.01]}})
    system = config.build_system(cfg)
    assert float(system.plant.mass) == pytest.approx(1.05 * 125.0)
    assert float(system.model.mass) == 125.0
    np.testing.assert_allclose(system.plant.r_g, [0, 0, 0.06])
    # spreads alone do not change a single run
    only_std = config.load_config({"mismatch": {"mass_std": 0.2}})
    assert float(config.build_system(only_std).plant.mass) == 125.0
    with pytest.raises(ValueError, match="mismatch.mass_scale"):
        config.build_system(config.load_config({"mismatch": {"mass_scale": -1.0}}))


def test_mismatch_command(tmp_path):
    out = tmp_path / "mm"
    status = cli.main(
        [
            "mismatch",
            "--out",
            str(out),
            "--n",
            "2",
            "--levels",
            "0,0.1",
            "--t-final",
            "1",
            "--x64",
            "--no-figures",
        ]
    )
    assert status == 0
    summary = json.loads((out / "mismatch.json").read_text())
    assert [r["level"] for r in summary["results"]] == [0.0, 0.1]
    assert summary["results"][0]["net_buoyancy_N"]["p50"] == pytest.approx(
        float(vehicle.odin().buoyancy - vehicle.odin().weight), rel=1e-6
    )
    assert cli.main(["mismatch", "--out", str(out), "--levels", "a,b"]) == 2
