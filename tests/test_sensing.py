"""Sensing: noise statistics, zero-order hold, finite differences, per-member keys, the study."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import cli, closed_loop, controller, kinematics, rollouts as rollout, sensing, vehicle
from auvjax.batch import initial_states, rollout_batch
from auvjax.io import results

PAPER_ETA0 = (1.5, 0.0, 1.0, 0.0, 0.0, 0.0)
#: Relative tolerance of a sample standard deviation from 3000 draws (about 5 sigma).
STD_RTOL = 0.07
#: The same held measurement computed in two ways (float64): a few ulp.
HOLD_RTOL = 1e-15


def _system(law="passive", sensor=None):
    return closed_loop.make_system(
        vehicle.odin(), controller.paper_controller(law, "printed"), sensor=sensor
    )


def _samples(sensor, n, eta, nu, seed=1):
    """Held measurements over steps 0..n-1 for a fixed true state."""
    key = jax.random.PRNGKey(seed)

    def body(held, k):
        out = sensing.sample(sensor, key, k, jnp.asarray(0.01), eta, nu, *held)
        return out, out

    _, (e, v) = jax.lax.scan(body, (eta, nu), jnp.arange(n))
    return np.asarray(e), np.asarray(v)


def test_noise_statistics():
    sensor = sensing.make_sensor(0.05, 0.01, 0.03, 0.02)
    eta = jnp.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    nu = jnp.array([0.5, 0.0, -0.1, 0.0, 0.01, 0.0])
    e, v = _samples(sensor, 3000, eta, nu)
    np.testing.assert_allclose(e.std(axis=0), [0.05] * 3 + [0.01] * 3, rtol=STD_RTOL)
    np.testing.assert_allclose(v.std(axis=0), [0.03] * 3 + [0.02] * 3, rtol=STD_RTOL)
    # four standard errors of the mean, std / sqrt(n)
    np.testing.assert_allclose(e.mean(axis=0), eta, atol=4 * 0.05 / np.sqrt(3000))
    # pose and velocity noise are independent
    assert abs(np.corrcoef(e[:, 0], v[:, 0])[0, 1]) < 0.1


@pytest.mark.parametrize("period", [1, 4, 10])
def test_zero_order_hold(period):
    sensor = sensing.make_sensor(0.05, 0.01, period=period)
    eta = jnp.arange(6.0) * 0.1
    e, _ = _samples(sensor, 40, eta, jnp.zeros(6))
    changes = np.flatnonzero(np.any(np.diff(e, axis=0) != 0, axis=1)) + 1
    # exact: step indices
    np.testing.assert_array_equal(changes, np.arange(period, 40, period))


def test_period_from_rate():
    assert sensing.period_steps(10.0, 0.01) == 10
    assert sensing.period_steps(0.0, 0.01) == 1
    with pytest.raises(ValueError, match="sensing.rate"):
        sensing.period_steps(30.0, 0.01)


@pytest.mark.parametrize("seed", range(4))
def test_inverse_jacobian(seed):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    eta = jax.random.uniform(k1, (6,), minval=-1.0, maxval=1.0)
    nu = jax.random.normal(k2, (6,))
    eta_dot = kinematics.jacobian(eta) @ nu
    # J^-1 (J nu) in float64: eps times cond(J) (1 / cos(theta) <= 2 at |theta| <= 1) and
    # |nu| ~ 3: ~1e-15, 1e-12
    np.testing.assert_allclose(sensing.inverse_jacobian_apply(eta, eta_dot), nu, atol=1e-12)


@pytest.mark.slow
def test_finite_difference_of_exact_motion():
    """Without noise, finite differences of a constant-rate pose give the body velocity."""
    sensor = sensing.make_sensor(period=5, velocity="difference")
    dt = 0.01
    rate = jnp.array([0.4, -0.2, 0.1, 0.0, 0.0, 0.05])  # eta' (NED, Euler rates)
    held = (jnp.zeros(6), jnp.zeros(6))
    for k in range(0, 21):
        eta = k * dt * rate
        held = sensing.sample(sensor, jax.random.PRNGKey(0), k, dt, eta, jnp.zeros(6), *held)
    expected = sensing.inverse_jacobian_apply(held[0], rate)
    # the difference of a linear motion is exact but for round-off: eps |eta| / (5 dt |rate|)
    # ~ 1e-14
    np.testing.assert_allclose(held[1], expected, rtol=1e-9)
    # angle differences wrap across +-pi (one subtraction of 2 pi: eps 2 pi ~ 1e-15)
    np.testing.assert_allclose(sensing.wrap_angle(jnp.array(2 * np.pi - 0.1)), -0.1, atol=1e-12)


@pytest.mark.slow
def test_perfect_sensor_is_a_sampled_controller():
    """A noise-free sensor sampling every step holds the pose over each step, so the loop is the
    continuous one under sample-and-hold: the difference is first order in dt."""
    law = "measured"
    ideal = _system(law)
    perfect = _system(law, sensing.make_sensor())
    x_i = closed_loop.initial_state(ideal, jnp.asarray(PAPER_ETA0))
    x_p = closed_loop.initial_state(perfect, jnp.asarray(PAPER_ETA0))
    assert x_i.held is None and x_p.held is not None
    diffs = []
    for n in (50, 200):  # 0.5 s at dt = 0.01 and 0.0025
        _, s_i = rollout.rollout(ideal, x_i, 0.5 / n, n, store=False)
        _, s_p = rollout.rollout(perfect, x_p, 0.5 / n, n, store=False)
        diffs.append(float(jnp.max(jnp.abs(s_i.final.eta - s_p.final.eta))))
    assert 0 < diffs[1] < diffs[0] < 0.2
    # first order: a quarter of dt gives a quarter of the gap, up to the next term, O(dt)
    # relative at dt = 0.01: 0.25
    assert diffs[0] / diffs[1] == pytest.approx(4.0, rel=0.25)


@pytest.mark.slow
def test_members_keep_their_noise_in_a_batch():
    """Member i's noisy rollout does not depend on the batch it runs in; different keys give
    different noise; and the rollout is jitted and vmapped."""
    sensor = sensing.make_sensor(0.05, 0.01, 0.05, 0.01, period=5, velocity="difference")
    system = _system("measured", sensor)
    eta0 = jnp.array([PAPER_ETA0, [9.0, 1.0, 4.0, 0.0, 0.0, 0.5], [6.0, -1.0, 5.0, 0.1, 0, 0]])
    keys = sensing.member_keys(3, 3)
    x0 = closed_loop.with_keys(initial_states(system, eta0), keys)
    traj, summ = rollout_batch(system, x0, 0.01, 60)
    assert not np.any(summ.diverged)
    x1 = closed_loop.with_keys(initial_states(system, eta0[1:2]), keys[1:2])
    traj1, _ = rollout_batch(system, x1, 0.01, 60)
    # the same float64 arithmetic batched or alone: eps per step, times 60 steps and the
    # loop's gains (~1e2): 1e-12; tau carries K_d ~ 300 more: atol 1e-9
    np.testing.assert_allclose(traj.eta[1], traj1.eta[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(traj.tau[1], traj1.tau[0], rtol=1e-12, atol=1e-9)
    x_same = closed_loop.with_keys(initial_states(system, eta0[:1]), keys[1:2])
    traj_other, _ = rollout_batch(system, x_same, 0.01, 60)
    assert not np.allclose(traj_other.tau[0], traj.tau[0])


def test_make_sensor_errors():
    with pytest.raises(ValueError, match="sensing.velocity"):
        sensing.make_sensor(velocity="gps")
    with pytest.raises(ValueError, match="sensing.position_std"):
        sensing.make_sensor(position_std=-1.0)
    with pytest.raises(ValueError, match="sensing.period"):
        sensing.make_sensor(period=0)


@pytest.mark.slow  # four compilations (one per law and velocity source)
def test_sensing_comparison_runs_from_one_command(tmp_path, capsys):
    """Acceptance 5: the comparison study from one command (tiny size)."""
    out = tmp_path / "sensing"
    status = cli.main(
        ["sensing", "--out", str(out), "--n", "2", "--t-final", "1", "--x64", "--no-figures"]
    )
    assert status == 0
    summary = json.loads((out / "sensing.json").read_text())
    assert set(summary["methods"]) == {"exact", "filter", "velocity-sensor", "finite-difference"}
    for m in summary["methods"].values():
        assert m["n"] == 2 and m["diverged"] == 0
        assert np.isfinite(m["final_position_error_m"]["p50"])
        assert m["chatter_force_rms_N_per_s"]["p50"] > 0
    data = np.load(out / "sensing.npz")
    assert data["filter_pos_error"].shape[0] == 2
    assert results.npz_metadata(out / "sensing.npz")["dtype"] == "float64"
    # the same initial poses for the three runs: equal errors at t = 0 (bit-identical)
    np.testing.assert_array_equal(
        data["filter_pos_error"][:, 0], data["finite_difference_pos_error"][:, 0]
    )
    assert "| (a) velocity-free filter law |" in capsys.readouterr().out


def test_sensing_command_rejects_bad_config(capsys):
    assert cli.main(["sensing", "--out", "unused", "--set", "sensing.velocity=gps"]) == 2
    assert "sensing.velocity" in capsys.readouterr().err


def test_sensing_config_section():
    from auvjax import config

    cfg = config.load_config(
        {"sensing": {"position_std": 0.1, "period": 4, "velocity": "difference"}}
    )
    system = config.build_system(cfg)
    assert system.sensor.period == 4 and system.sensor.velocity == "difference"
    # the configured 0.1, copied: exact up to allclose's default rtol 1e-7
    np.testing.assert_allclose(system.sensor.eta_std[:3], 0.1)
    with pytest.raises(ValueError, match="sensing.velocity"):
        config.build_system(config.load_config({"sensing": {"velocity": "gps"}}))


def test_default_keys_differ_per_pose():
    """Without explicit keys, each member's key comes from its initial pose: a batch of distinct
    poses draws independent noise, and the same pose always gets the same key."""
    system = _system(sensor=sensing.make_sensor(0.1))
    eta0 = jnp.array([PAPER_ETA0, [2.0, 0.0, 1.0, 0.0, 0.0, 0.0], PAPER_ETA0])
    keys = np.asarray(initial_states(system, eta0).held.key)
    assert not np.array_equal(keys[0], keys[1])
    # bit-identical: keys derived from the same seed and pose
    np.testing.assert_array_equal(keys[0], keys[2])
    single = closed_loop.initial_state(system, jnp.asarray(PAPER_ETA0)).held.key
    np.testing.assert_array_equal(keys[0], single)


def _sample_every_step(sensor, key, k, dt, eta, nu, held_eta, held_nu):
    """The sampling as first written: a draw at every step, kept only on the sample steps."""
    k_pose, k_vel = jax.random.split(jax.random.fold_in(key, k))
    eta_new = eta + sensor.eta_std * jax.random.normal(k_pose, (6,), eta.dtype)
    if sensor.velocity == "sensor":
        nu_new = nu + sensor.nu_std * jax.random.normal(k_vel, (6,), nu.dtype)
    else:
        t_s = sensor.period * dt
        d = jnp.concatenate(
            [eta_new[:3] - held_eta[:3], sensing.wrap_angle(eta_new[3:] - held_eta[3:])]
        )
        nu_new = jnp.where(k == 0, held_nu, sensing.inverse_jacobian_apply(eta_new, d / t_s))
    take = (k % sensor.period) == 0
    return jnp.where(take, eta_new, held_eta), jnp.where(take, nu_new, held_nu)


@pytest.mark.parametrize("velocity", ["sensor", "difference"])
def test_draws_only_on_sample_steps_hold_the_same_values(velocity):
    """Drawing only on the sample steps (a conditional on the step index) holds exactly what
    drawing at every step and keeping the sample steps' draws held; and a batch (component
    axis first, one key per member) holds what each member holds alone. Equal to the last bit
    or so (HOLD_RTOL): the draws are the same, the compiler may fuse ``eta + std n``
    differently."""
    sensor = sensing.make_sensor(0.05, 0.01, 0.03, 0.02, period=3, velocity=velocity)
    keys = sensing.member_keys(5, 4)
    rng = np.random.default_rng(0)
    etas = jnp.asarray(rng.normal(size=(12, 4, 6)) * 0.3)
    nus = jnp.asarray(rng.normal(size=(12, 4, 6)))
    dt = jnp.asarray(0.01)

    def run(fn, key, eta_k, nu_k):
        def body(held, k):
            out = fn(sensor, key, k, dt, eta_k[k], nu_k[k], *held)
            return out, out

        return jax.lax.scan(body, (eta_k[0], nu_k[0]), jnp.arange(12))[1]

    one = jax.jit(lambda fn, key, e, n: run(fn, key, e, n), static_argnums=0)
    for i in range(4):
        got = one(sensing.sample, keys[i], etas[:, i], nus[:, i])
        want = one(_sample_every_step, keys[i], etas[:, i], nus[:, i])
        for a, b in zip(got, want, strict=True):
            np.testing.assert_allclose(a, b, rtol=HOLD_RTOL, atol=HOLD_RTOL)
    # batch-last: (2, N) keys, (6, N) states
    got_b = one(sensing.sample, keys.T, jnp.swapaxes(etas, 1, 2), jnp.swapaxes(nus, 1, 2))
    for i in range(4):
        want = one(sensing.sample, keys[i], etas[:, i], nus[:, i])
        for a, b in zip(got_b, want, strict=True):
            np.testing.assert_allclose(a[:, :, i], b, rtol=HOLD_RTOL, atol=HOLD_RTOL)


def test_sensing_help_describes_the_three_variants():
    """``auvjax sensing --help`` carries the module doc's paragraphs on the study (a split of
    the doc at the wrong place left only its title line)."""
    from auvjax import cli

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    text = " ".join(sub.choices["sensing"].format_help().split())
    for variant in ("``filter``", "``velocity-sensor``", "``finite-difference``", "sensing.json"):
        assert variant in text, variant
    assert "``auvjax mismatch``" not in text
