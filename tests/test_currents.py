"""Ocean current: zero current changes nothing; constant-current steady state by hand; Gauss-Markov
statistics; body-frame conversion."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import (
    closed_loop,
    config,
    controller,
    currents,
    kinematics,
    rollouts as rollout,
    vehicle,
)
from auvjax.rollouts import Sim

#: Steady-state offset after 150 s vs the closed form (the slowest closed-loop mode has decayed).
#: RK4 keeps the equilibrium exactly (f = 0 there); what is left is that mode's remainder.
STEADY_ATOL = 1e-6
TARGET = (8.0, 0.0, 5.0, 0.0, 0.0, 0.3)


def _system(current=None, target=TARGET):
    ctrl = controller.paper_controller("passive", "printed")
    ctrl = controller.make_controller(ctrl.gains, ctrl.regions, target, "passive")
    return closed_loop.make_system(vehicle.odin(), ctrl, current=current)


def test_zero_current_changes_nothing():
    """A zero [current] section builds no current (the still-water path, bit for bit); an
    explicit zero Current object gives the still-water rollout to rounding (the added zero
    terms let the compiler fuse the arithmetic differently, so the last bits may differ)."""
    eta0 = jnp.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])
    still = _system()
    zero = _system(currents.make_current(0.0, 0.0))
    t_s, _ = rollout.rollout(still, closed_loop.initial_state(still, eta0), 0.01, 100)
    t_z, _ = rollout.rollout(zero, closed_loop.initial_state(zero, eta0), 0.01, 100)
    for f in ("eta", "nu", "tau", "eps"):
        # the same float64 arithmetic fused differently: eps per step, times 100 steps and the
        # loop's gains (~1e2; tau's K_d = 300 more): 1e-12 relative, 1e-10 absolute
        np.testing.assert_allclose(getattr(t_z, f), getattr(t_s, f), rtol=1e-12, atol=1e-10)
    assert config.build_system(config.load_config()).current is None
    zero_section = {"current": {"velocity": [0.0, 0.0, 0.0], "drift_std": [0.0, 0.0, 0.0]}}
    assert config.build_system(config.load_config(zero_section)).current is None


def test_constant_current_steady_state_matches_hand_calculation():
    """At rest in a constant NED current v_c the vehicle sees nu_r = -nu_c with
    nu_c = [R^T v_c; 0]; C_RB(0) = 0, C_A(nu_r) nu_r = 0 for the sphere's scalar added mass and
    the filter state settles (eps = 0). With g compensated, the balance of the passive law is
    J^T u = D(nu_c) nu_c, i.e. on the position axes (angles at the target, J = diag(R, I))
    K_d tanh(lam eb_p) = R (d_lin + d_quad |v_b|) v_b, v_b = R^T v_c, inside the 1 m spheres
    (no region force): eb_p = atanh(R F_b / K_d) / lam, and zero angle errors."""
    v_c = np.array([0.3, 0.2, 0.05])
    system = _system(currents.make_current(v_c))
    x0 = closed_loop.initial_state(system, jnp.asarray(TARGET))
    _, summ = rollout.rollout(system, x0, 0.02, 7500, store=False)
    plant, gains = vehicle.odin(), system.ctrl.gains
    r = np.asarray(kinematics.rotation(jnp.asarray(TARGET)))
    v_b = r.T @ v_c
    f_b = (np.asarray(plant.d_lin[:3]) + np.asarray(plant.d_quad[:3]) * np.abs(v_b)) * v_b
    eb_expected = np.arctanh(r @ f_b / np.asarray(gains.k_d[:3])) / np.asarray(gains.lam[:3])
    eb = np.asarray(summ.final.eta) - np.asarray(TARGET)
    assert np.linalg.norm(eb_expected) < 1.0  # inside the spheres, as the formula assumes
    assert np.linalg.norm(eb_expected) > 0.02  # and an offset the test can see
    np.testing.assert_allclose(eb[:3], eb_expected, atol=STEADY_ATOL)
    np.testing.assert_allclose(eb[3:], 0.0, atol=STEADY_ATOL)
    np.testing.assert_allclose(summ.final.nu, 0.0, atol=STEADY_ATOL)
    # the vehicle sits downstream of the target
    assert np.dot(eb[:3], v_c) > 0


def test_gauss_markov_statistics():
    cur = currents.make_current([0.2, -0.1, 0.0], [0.05, 0.1, 0.02], t_c=5.0)
    dt = 0.1
    key = jax.random.PRNGKey(0)

    def body(v, k):
        v = currents.step(cur, key, k, jnp.asarray(dt), v)
        return v, v

    _, vs = jax.lax.scan(body, cur.mean, jnp.arange(60000))
    vs = np.asarray(vs)[1000:]
    # 59000 samples at dt / t_c = 0.02: N (1 - a) / (1 + a) ~ 590 independent ones; the mean
    # to 5 standard errors (sigma / 24 ~ 0.004), the std to 5 (1 / sqrt(2 590) ~ 0.03)
    np.testing.assert_allclose(vs.mean(axis=0), cur.mean, atol=0.02)
    np.testing.assert_allclose(vs.std(axis=0), cur.sigma, rtol=0.15)
    # first-order: autocorrelation exp(-lag / t_c) at one time constant (standard error
    # ~ 1 / sqrt(590) ~ 0.04: 0.1)
    x = vs[:, 1] - vs[:, 1].mean()
    lag = int(5.0 / dt)
    rho = np.dot(x[:-lag], x[lag:]) / np.dot(x, x)
    assert rho == pytest.approx(np.exp(-1.0), abs=0.1)


def test_constant_current_stays_constant():
    cur = currents.make_current([0.3, 0.1, 0.0])
    v = cur.mean
    for k in range(5):
        v = currents.step(cur, jax.random.PRNGKey(1), k, jnp.asarray(0.01), v)
    np.testing.assert_array_equal(v, cur.mean)


@pytest.mark.parametrize("seed", range(3))
def test_body_velocity_is_rotated_ned_current(seed):
    eta = jax.random.uniform(jax.random.PRNGKey(seed), (6,), minval=-1.0, maxval=1.0)
    v = jnp.array([0.3, -0.2, 0.1])
    nu_c = currents.body_velocity(eta, v)
    # R (R^T v) in float64: a few eps of |v| ~ 0.3
    np.testing.assert_allclose(kinematics.rotation(eta) @ nu_c[:3], v, atol=1e-14)
    np.testing.assert_array_equal(nu_c[3:], 0.0)


def test_rotation_force_is_added_mass_times_current_rate():
    """d/dt (R^T v_c) = -omega x v_b for a constant NED current: compare with a finite
    difference of the rotating body-frame current."""
    m_a = jnp.asarray(np.diag([20.0, 30.0, 40.0, 1.0, 2.0, 3.0]))
    eta = jnp.array([0.0, 0.0, 0.0, 0.1, -0.2, 0.3])
    nu = jnp.array([0.0, 0.0, 0.0, 0.2, -0.1, 0.4])
    v = jnp.array([0.3, -0.2, 0.1])
    h = 1e-6
    rate = (
        currents.body_velocity(eta + h * kinematics.eta_dot(eta, nu), v)
        - currents.body_velocity(eta - h * kinematics.eta_dot(eta, nu), v)
    ) / (2 * h)
    force = currents.rotation_force(m_a, nu, currents.body_velocity(eta, v))
    # central differences, h = 1e-6 in float64: truncation h^2 ~ 1e-12 plus round-off eps/h
    # ~ 2e-10, times |M_A| ~ 40: 1e-8
    np.testing.assert_allclose(force, m_a @ rate, atol=1e-8)


def test_current_config():
    section = {"velocity": [0.2, 0.0, 0.0], "drift_std": [0.0, 0.1, 0.0]}
    cfg = config.load_config({"current": section})
    system = config.build_system(cfg)
    # the configured values, copied: exact up to allclose's default rtol 1e-7
    np.testing.assert_allclose(system.current.mean, [0.2, 0.0, 0.0])
    with pytest.raises(ValueError, match="current.velocity"):
        config.build_system(config.load_config({"current": {"velocity": [0.2, 0.0]}}))


def test_gradient_through_current_and_held_measurement():
    """The right-hand side with a current and a held noisy measurement is differentiable in the
    current and the gains: finite, non-zero, equal to a central difference (float64)."""
    from auvjax import sensing

    sensor = sensing.make_sensor(0.02, 0.005, period=2)
    base = _system(currents.make_current([0.3, 0.1, 0.0]))
    system = closed_loop.make_system(base.plant, base.ctrl, sensor=sensor, current=base.current)
    eta = jnp.asarray(TARGET) + jnp.array([0.4, -0.3, 0.2, 0.05, -0.02, 0.1])
    x = closed_loop.initial_state(system, eta, jnp.array([0.2, 0.1, -0.1, 0.05, 0.02, -0.03]))

    def loss(c):
        held = x.held._replace(current=jnp.array([c, 0.1, 0.0]))
        x_dot, tau = closed_loop.rhs(system, x._replace(held=held))
        return jnp.sum(x_dot.nu**2)

    g = jax.grad(loss)(0.3)
    h = 1e-5
    fd = (loss(0.3 + h) - loss(0.3 - h)) / (2 * h)
    assert np.isfinite(g) and g != 0.0
    # central differences, h = 1e-5 in float64: truncation h^2 ~ 1e-10 plus round-off eps/h
    # ~ 2e-11 of the loss: 1e-6
    np.testing.assert_allclose(g, fd, rtol=1e-6)


# ---- the current acting on a moving vehicle ----------------------------------------------------


def _neutral_vehicle():
    """Neutrally buoyant (B = W, r_G = r_B): g(eta) = 0. Added mass and drag of REMUS 100's
    shape, so that neither is a scalar multiple of the identity."""
    remus = vehicle.preset("remus100")
    return vehicle.make_vehicle(
        mass=30.0,
        r_g=[0.0, 0.0, 0.0],
        r_b=[0.0, 0.0, 0.0],
        inertia=[0.2, 3.0, 3.0],
        added_mass=np.asarray(remus.m_a),
        d_lin=np.asarray(remus.d_lin),
        d_quad=np.asarray(remus.d_quad),
        volume=30.0 / 1000.0,
        rho=1000.0,
    )


def _uncontrolled(plant, current, target=TARGET):
    """A controller that exerts no force: no regions, and gains so small (1e-300) that
    K_d tanh(Lambda eb) and K_v tanh(Delta eps) are zero in float64; g(eta) = 0 for a neutral
    plant, so tau = 0."""
    gains = controller.make_gains(k_d=1e-300, k_v=1e-300)
    ctrl = controller.make_controller(gains, (), target, "passive")
    return closed_loop.make_system(plant, ctrl, current=current)


def test_neutral_uncontrolled_vehicle_drifts_with_the_water():
    """Started at the water's velocity (nu = nu_c = [R^T v_c; 0]) a neutral vehicle under no
    force keeps it: the relative velocity is zero, so added-mass Coriolis and damping vanish, and
    with no rotation C_RB(nu) nu = 0. It drifts with the current at constant attitude, and only
    if the hydrodynamic terms act on nu - nu_c (not on nu)."""
    v_c = np.array([0.4, -0.3, 0.1])
    eta0 = np.array([2.0, 1.0, 3.0, 0.3, -0.4, 0.8])
    system = _uncontrolled(_neutral_vehicle(), currents.make_current(v_c))
    nu0 = np.concatenate([np.asarray(kinematics.rotation(jnp.asarray(eta0))).T @ v_c, np.zeros(3)])
    x0 = closed_loop.initial_state(system, eta0, nu0)
    n, dt = 500, 0.02
    traj, summ = rollout.rollout(system, x0, dt, n)
    # B - W rounds to eps W (~3e-13 for ODIN's 1.2 kN); nu and eta then move by that force
    # over M (~1e2 kg) for 10 s, and eta's sums of 500 steps round to eps |eta|: 1e-12, 1e-10
    assert float(np.max(np.abs(np.asarray(traj.tau)))) < 1e-12  # uncontrolled (B - W rounds)
    np.testing.assert_allclose(np.asarray(traj.nu), np.broadcast_to(nu0, traj.nu.shape), atol=1e-12)
    t = np.asarray(traj.t)[:, None]
    expected = np.concatenate([eta0[:3] + t * v_c, np.broadcast_to(eta0[3:], (len(t), 3))], 1)
    np.testing.assert_allclose(np.asarray(traj.eta), expected, atol=1e-10)
    # the same vehicle at rest in the same current is pushed downstream (the check can fail)
    x_rest = closed_loop.initial_state(system, eta0)
    _, s_rest = rollout.rollout(system, x_rest, dt, n, store=False)
    assert np.dot(np.asarray(s_rest.final.eta[:3]) - eta0[:3], v_c) > 0.1


def test_remus_steady_state_in_a_current(remus_params):
    """REMUS 100 held at a pitched, turned target in a constant current: at steady state it is at
    rest in NED, so nu_r = -nu_c, and with g compensated and eps = 0 the passive law balances
    J(eta)^T K_d tanh(Lambda eb) = -C_A(nu_r) nu_r - D(nu_r) nu_r, with a Munk moment from the
    non-spherical added mass. Solved for eb with scipy on the NumPy reference's C and D, and
    compared with a 150 s rollout."""
    import reference
    from scipy.optimize import fsolve

    target = np.array([8.0, 0.0, 5.0, 0.0, 0.1, 0.6])
    v_c = np.array([0.25, 0.15, 0.0])
    ctrl0 = controller.paper_controller("passive", "printed")
    ctrl = controller.make_controller(ctrl0.gains, ctrl0.regions, target, "passive")
    system = closed_loop.make_system(
        vehicle.preset("remus100"), ctrl, current=currents.make_current(v_c)
    )
    _, summ = rollout.rollout(
        system, closed_loop.initial_state(system, target), 0.01, 15000, store=False
    )
    k_d, lam = 300.0, 1.0

    def residual(eb):
        eta = target + eb
        nu_r = -np.concatenate([reference.rotation(eta).T @ v_c, np.zeros(3)])
        hydro = reference.coriolis_from_inertia(remus_params["m_a"], nu_r) @ nu_r
        hydro += reference.damping(remus_params, nu_r) @ nu_r
        return reference.jacobian(eta).T @ (k_d * np.tanh(lam * eb)) + hydro

    eb_expected = fsolve(residual, np.zeros(6), xtol=1e-14)
    # fsolve at xtol 1e-14 on forces of ~1e2 to 1e3 N: the residual eps to 1e-14 times those
    assert np.max(np.abs(residual(eb_expected))) < 1e-10
    assert np.linalg.norm(eb_expected[:3]) < 1.0  # inside the spheres (no region force)
    assert np.max(np.abs(eb_expected[3:])) > 5e-4  # the Munk moment turns it: a visible offset
    eb = np.asarray(summ.final.eta) - target
    np.testing.assert_allclose(eb, eb_expected, atol=STEADY_ATOL)
    np.testing.assert_allclose(np.asarray(summ.final.nu), 0.0, atol=STEADY_ATOL)


def test_gauss_markov_statistics_inside_a_rollout():
    """The current the rollout applies (Sample.current) is the stated first-order Gauss-Markov
    process, per member and independent between members. Tolerances are 4 standard errors at
    the effective sample size of an AR(1) series, N_eff = N (1 - a) / (1 + a), a = exp(-dt/t_c)."""
    from auvjax import batch, sensing

    mean, sigma, t_c, dt = np.array([0.2, -0.1, 0.0]), np.array([0.05, 0.1, 0.02]), 5.0, 0.1
    system = _system(currents.make_current(mean, sigma, t_c))
    eta0 = np.array([TARGET, TARGET])
    x0 = closed_loop.with_keys(batch.initial_states(system, eta0), sensing.member_keys(3, 2))
    n = 30000
    traj, _ = batch.rollout_batch(system, x0, dt, n, sim=Sim(save_every=1))
    v = np.asarray(traj.current)[:, 200:]  # (2, N, 3), after the start at the mean has decayed
    n_s = v.shape[1]
    a = np.exp(-dt / t_c)
    n_eff = n_s * (1 - a) / (1 + a)
    np.testing.assert_allclose(v.mean(axis=1), np.broadcast_to(mean, (2, 3)),
                               atol=4 * sigma.max() / np.sqrt(n_eff))  # fmt: skip
    # the sample std of an AR(1) series: relative standard error sqrt((1 + a^2) / (2 N (1 - a^2)))
    rel = 4 * np.sqrt((1 + a * a) / (2 * n_s * (1 - a * a)))
    np.testing.assert_allclose(v.std(axis=1), np.broadcast_to(sigma, (2, 3)), rtol=rel)
    x = v - v.mean(axis=1, keepdims=True)
    lag1 = np.sum(x[:, 1:] * x[:, :-1], axis=1) / np.sum(x * x, axis=1)
    np.testing.assert_allclose(lag1, a, atol=4 * np.sqrt((1 - a * a) / n_s))
    # two members, two independent draws
    z = x / x.std(axis=1, keepdims=True)
    cross = np.mean(z[0] * z[1], axis=0)
    assert np.all(np.abs(cross) < 4 / np.sqrt(n_eff)), cross


def test_gauss_markov_step_batch_last_and_constant_current():
    """The update of a batch (component axis first, one key per member) equals each member's
    own update (to the last bit or so), and the formula of Fossen (2021) eq. 10.1 sampled exactly; a
    constant current (sigma = 0) makes no draws yet gives the same (the mean)."""
    cur = currents.make_current([0.2, -0.1, 0.05], [0.05, 0.1, 0.02], t_c=5.0)
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    v = jnp.asarray(np.random.default_rng(0).normal(size=(5, 3)) * 0.1)
    dt, k = jnp.asarray(0.1), jnp.asarray(17)
    step = jax.jit(currents.step)
    batch = step(cur, keys.T, k, dt, v.T)
    a = np.exp(-0.1 / 5.0)
    for i in range(5):
        one = step(cur, keys[i], k, dt, v[i])
        # one AR(1) update, a few float64 operations: a few ulp (eps 2.2e-16)
        np.testing.assert_allclose(batch[:, i], one, rtol=1e-15, atol=1e-16)
        n = jax.random.normal(jax.random.fold_in(jax.random.fold_in(keys[i], k), 7), (3,))
        want = cur.mean + a * (v[i] - cur.mean) + cur.sigma * np.sqrt(1 - a * a) * n
        np.testing.assert_allclose(one, want, rtol=1e-14, atol=1e-16)
    still = currents.make_current([0.2, -0.1, 0.05])
    np.testing.assert_array_equal(
        step(still, keys.T, k, dt, jnp.tile(still.mean[:, None], (1, 5))),
        jnp.tile(still.mean[:, None], (1, 5)),
    )
