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
# RK4 keeps the equilibrium exactly (f = 0 there): what is left is the transient after 150 s,
# decaying with the loop's slowest time constant, and the arctanh's round-off (~1e-15).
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
        # bit-identical: a zero spread multiplies by exp(0) = 1 and adds 0
        np.testing.assert_array_equal(a, np.broadcast_to(getattr(nominal, field), a.shape))


def test_sampled_plants_spread_and_stay_valid():
    """Every one of the five spreads is drawn with its own std and independently of the others
    (two-sided bounds from the sample size)."""
    nominal = vehicle.odin()
    n = 4000
    stds = dict(mass_std=0.1, volume_std=0.05, r_g_std=0.01, added_mass_std=0.2, damping_std=0.3)
    plants = mismatch.sample_plants(nominal, mismatch.Mismatch(**stds), jax.random.PRNGKey(1), n)
    draws = {
        "mass_std": np.log(np.asarray(plants.mass) / float(nominal.mass)),
        "volume_std": np.log(np.asarray(plants.volume) / float(nominal.volume)),
        "added_mass_std": np.log(np.asarray(plants.m_a)[:, 0, 0] / float(nominal.m_a[0, 0])),
        "damping_std": np.log(np.asarray(plants.d_lin)[:, 0] / float(nominal.d_lin[0])),
    }
    for axis in range(3):
        draws[f"r_g_std[{axis}]"] = np.asarray(plants.r_g)[:, axis] - float(nominal.r_g[axis])
    # the standard error of a sample std is std / sqrt(2 n); 5 of them
    for name, d in draws.items():
        assert d.std() == pytest.approx(stds[name.split("[")[0]], rel=5 / np.sqrt(2 * n)), name
        assert abs(d.mean()) < 5 * d.std() / np.sqrt(n), name
    # one factor for all of M_A and one for both drag terms: the ratio against exp(log(the
    # ratio)), a few float64 ulp (eps 2.2e-16): 1e-12
    np.testing.assert_allclose(
        np.asarray(plants.m_a) / np.asarray(nominal.m_a + (nominal.m_a == 0)),
        np.exp(draws["added_mass_std"])[:, None, None] * (np.asarray(nominal.m_a) != 0),
        rtol=1e-12,
    )
    np.testing.assert_allclose(
        np.asarray(plants.d_quad) / np.asarray(nominal.d_quad),
        np.exp(draws["damping_std"])[:, None] * np.ones(6),
        rtol=1e-12,
    )
    # independent draws: every pairwise correlation within 4 / sqrt(n) of zero
    names = list(draws)
    corr = np.corrcoef(np.stack([draws[k] for k in names]))
    off = corr[~np.eye(len(names), dtype=bool)]
    assert np.all(np.abs(off) < 4 / np.sqrt(n)), corr.round(3)
    assert np.all(np.asarray(plants.d_lin) > 0) and np.all(np.asarray(plants.mass) > 0)


def test_batched_systems_keep_nominal_model():
    system = _system()
    mm = mismatch.Mismatch(mass_std=0.05, volume_std=0.05)
    plants = mismatch.sample_plants(system.model, mm, jax.random.PRNGKey(2), 3)
    batch = mismatch.batched_systems(system, plants)
    # bit-identical: copies of the same values
    np.testing.assert_array_equal(batch.model.mass, np.full(3, float(system.model.mass)))
    np.testing.assert_array_equal(batch.plant.mass, plants.mass)


@pytest.mark.slow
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
        # the same float64 arithmetic fused differently: eps per step, times 50 steps and the
        # loop's gains (K_d = 300): ~1e-12, 1e-10 with the perturbed plants' conditioning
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
    # one float64 product or sum each: a few ulp, inside approx's 1e-6 and allclose's 1e-7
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
    nominal = float(vehicle.odin().buoyancy - vehicle.odin().weight)
    zero, tenth = (r["net_buoyancy_N"] for r in summary["results"])
    # zero spread: the nominal B - W (~45 N out of ~1.2 kN), round-off eps W / (B - W) ~ 1e-14
    assert zero["p50"] == pytest.approx(nominal, rel=1e-6) and zero["p90"] == zero["p50"]
    # the 0.1 level really perturbs its plants: at a 10 % log-normal spread of mass and volume
    # the net buoyancy of two plants moves by tens of newtons from the nominal 44.5 N and the
    # two differ from each other
    assert abs(tenth["p50"] - nominal) > 1.0 and tenth["p90"] > tenth["p50"]
    assert cli.main(["mismatch", "--out", str(out), "--levels", "a,b"]) == 2
