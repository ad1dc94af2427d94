"""Actuators: saturation, thruster allocation, lag; and the ideal path left bit-identical."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import actuators, closed_loop, config, controller, rollouts as rollout, vehicle
from auvjax.batch import initial_states, rollout_batch

CORE_RUN = Path(__file__).parent / "data" / "core_paper_2s.npz"
#: Trajectory fields of the stored run.
FIELDS = ("eta", "nu", "tau", "eps", "v")
#: The stored run is a regression guard across JAX/XLA versions, so it is compared to round-off
#: tolerances relative to each field's largest value: float64 RK4 over 200 steps stays within
#: ~1e-14 when only the fusion of the arithmetic changes, float32 within ~1e-6; a real change of
#: the model (a gain, a sign, a term) moves the fields by far more than these bounds.
CORE_RTOL = {"f64": 1e-10, "f32": 2e-5}
#: Rounding of B (B^+ tau) in float64 for forces of a few hundred N: eps (2.2e-16) times
#: |tau| ~ 3e2 and the pseudo-inverse's condition (cond(B) ~ 10): ~1e-12, 1e-9.
ALLOC_ATOL = 1e-9
PAPER_ETA0 = (1.5, 0.0, 1.0, 0.0, 0.0, 0.0)


def _paper_system(law="passive", dtype=jnp.float64, **parts):
    plant = vehicle.odin(dtype)
    ctrl = controller.paper_controller(law, "printed", dtype)
    return closed_loop.make_system(plant, ctrl, **parts)


def _run(system, n_steps=200, dt=0.01, eta0=PAPER_ETA0):
    x0 = closed_loop.initial_state(system, jnp.asarray(eta0, system.ctrl.eta_d.dtype))
    traj, _ = rollout.rollout(system, x0, dt, n_steps)
    return traj


@pytest.fixture(scope="module")
def odin_thrusters():
    return actuators.load_thrusters("odin")


# ---- the ideal path: a regression guard, and features off = ideal, bit for bit ------------------


@pytest.mark.parametrize(
    "law, dtype_name",
    [("passive", "f64"), ("printed", "f64"), ("measured", "f64"), ("passive", "f32")],
)
def test_core_run_matches_stored_run(law, dtype_name):
    """The paper scenario (2 s) equals the stored run to round-off (see :data:`CORE_RTOL`)."""
    dtype = jnp.float64 if dtype_name == "f64" else jnp.float32
    stored = np.load(CORE_RUN)
    traj = _run(_paper_system(law, dtype))
    for f in FIELDS:
        old = stored[f"{law}_{dtype_name}_{f}"]
        new = np.asarray(getattr(traj, f))
        scale = np.max(np.abs(old))
        err = np.max(np.abs(new - old)) / scale
        assert err <= CORE_RTOL[dtype_name], (
            f"{f}: max |new - old| / max |old| = {err:.2e} against the run stored with JAX "
            f"{stored['jax_version']} (now {jax.__version__})"
        )


def test_enabled_then_disabled_config_is_bit_identical():
    """Switching every feature on in the config and back off gives the ideal closed loop's
    trajectory bit for bit (both computed here, in one process)."""
    on = {
        "actuators": {"saturation": "clip", "tau_max": 200.0, "thrusters": "odin", "lag": True},
        "sensing": {"position_std": 0.05, "period": 5},
        "current": {"velocity": [0.3, 0.1, 0.0], "drift_std": [0.05, 0.05, 0.0]},
        "mismatch": {"mass_scale": 1.1},
        "sim": {"dtype": "float64"},
    }
    cfg_on = config.load_config(on)
    sys_on = config.build_system(cfg_on, jnp.float64)
    assert sys_on.actuator is not None and sys_on.sensor is not None
    assert sys_on.current is not None and float(sys_on.plant.mass) != float(sys_on.model.mass)
    off = {
        name: config.defaults()[name] for name in ("actuators", "sensing", "current", "mismatch")
    }
    cfg_off = config.merge(cfg_on, off)
    sys_off = config.build_system(cfg_off, jnp.float64)
    assert (sys_off.actuator, sys_off.sensor, sys_off.current) == (None, None, None)
    traj = _run(sys_off)
    ideal = _run(_paper_system("passive", jnp.float64))
    for f in FIELDS:
        # bit-identical: the features off build the ideal loop's program, same inputs
        assert np.array_equal(np.asarray(getattr(traj, f)), np.asarray(getattr(ideal, f))), f
    # and the features on do change it (the comparison is not of a run with itself)
    on_traj = _run(sys_on)
    assert not np.allclose(np.asarray(on_traj.eta), np.asarray(ideal.eta))


# ---- saturation -------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["clip", "tanh"])
def test_saturation_bounds_and_slope(kind):
    tau_max = np.array([100.0, 100.0, 150.0, 20.0, 20.0, 40.0])
    act = actuators.make_actuator(kind, tau_max)
    taus = jax.random.normal(jax.random.PRNGKey(0), (200, 6)) * 300.0
    out = jax.vmap(lambda t: actuators.saturate(act, t))(taus)
    # a saturated value is tau_max to its rounding (a few ulp of tau_max tanh(...))
    assert np.all(np.abs(np.asarray(out)) <= tau_max * (1 + 1e-12))
    small = jnp.full(6, 1e-3)
    # both saturations are the identity to first order near zero
    # (tanh: relative error (x / tau_max)^2 / 3 <= 1e-9 at x = 1e-3, tau_max >= 20)
    np.testing.assert_allclose(actuators.saturate(act, small), small, rtol=1e-6)
    if kind == "tanh":
        jac = jax.jacfwd(lambda t: actuators.saturate(act, t))(taus[0])
        assert np.all(np.isfinite(jac)) and np.all(np.diag(jac) > 0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(saturation="hard"), "actuators.saturation"),
        (dict(saturation="clip", tau_max=-1.0), "actuators.tau_max"),
        (dict(saturation="tanh", tau_max=np.inf), "actuators.tau_max"),
        (dict(lag=True), "actuators.lag"),
    ],
)
def test_make_actuator_rejects_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        actuators.make_actuator(**kwargs)


# ---- allocation -------------------------------------------------------------------------------


def test_allocation_matrix_columns():
    r = np.array([[0.3, 0.1, -0.2], [0.0, -0.4, 0.1]])
    d = np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    b = actuators.allocation_matrix(r, d)
    for i in range(2):
        di = d[i] / np.linalg.norm(d[i])
        # the same float64 normalisation and cross product: a few ulp, inside rtol 1e-7
        np.testing.assert_allclose(b[:3, i], di)
        np.testing.assert_allclose(b[3:, i], np.cross(r[i], di))


def test_odin_layout_spans_six_axes(odin_thrusters):
    b = np.asarray(odin_thrusters.b)
    assert b.shape == (6, 8) and np.linalg.matrix_rank(b) == 6
    # B B^+ = I to eps (2.2e-16) times cond(B) (~10) and the 8 terms of each product: 1e-12
    np.testing.assert_allclose(b @ np.asarray(odin_thrusters.b_pinv), np.eye(6), atol=1e-12)


def test_rank_deficient_layout_rejected():
    r = [[0.3, 0.0, 0.0], [-0.3, 0.0, 0.0]]
    d = [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    with pytest.raises(ValueError, match="rank 6"):
        actuators.make_thrusters(r, d, 100.0)


@pytest.mark.parametrize("seed", range(5))
def test_allocation_exact_within_limits(odin_thrusters, seed):
    """When B^+ tau is within the limits, allocation reproduces tau exactly (to rounding)."""
    tau = jax.random.uniform(jax.random.PRNGKey(seed), (6,), minval=-1.0, maxval=1.0)
    tau = tau * jnp.array([150.0, 150.0, 250.0, 40.0, 40.0, 80.0])
    f_pinv = odin_thrusters.b_pinv @ tau
    assert np.all(np.abs(np.asarray(f_pinv)) <= 150.0)  # the case under test
    f = actuators.allocate(odin_thrusters, tau)
    # bit-identical: within the limits the allocation is the same B^+ tau
    np.testing.assert_array_equal(f, f_pinv)
    np.testing.assert_allclose(odin_thrusters.b @ f, tau, atol=ALLOC_ATOL)


@pytest.mark.parametrize("seed", range(5))
def test_allocation_limits_and_redistribution(odin_thrusters, seed):
    """Beyond the limits every thrust stays within bounds, and redistributing what saturates
    tracks tau at least as well as clipping the pseudo-inverse."""
    tau = jax.random.normal(jax.random.PRNGKey(100 + seed), (6,)) * 400.0
    f = np.asarray(actuators.allocate(odin_thrusters, tau))
    assert np.all(f <= 150.0) and np.all(f >= -150.0)
    b = np.asarray(odin_thrusters.b)
    clipped = np.clip(np.asarray(odin_thrusters.b_pinv @ tau), -150.0, 150.0)
    # slack for the float64 rounding of either residual, as ALLOC_ATOL
    assert np.linalg.norm(b @ f - tau) <= np.linalg.norm(b @ clipped - tau) + 1e-9


def test_redistribution_recovers_a_feasible_force(odin_thrusters):
    """Heave that saturates the vertical thrusters under B^+ while the horizontal ones are free:
    the redistributed answer still reproduces surge/sway/yaw exactly."""
    tau = jnp.array([50.0, -30.0, 700.0, 0.0, 0.0, 10.0])
    f = actuators.allocate(odin_thrusters, tau)
    # clipped to the limit itself: exact up to allclose's 1e-7; B f as ALLOC_ATOL below
    np.testing.assert_allclose(f[4:], 150.0)
    got = np.asarray(odin_thrusters.b @ f)
    np.testing.assert_allclose(got[[0, 1, 3, 4, 5]], np.asarray(tau)[[0, 1, 3, 4, 5]], atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_allocation_float32_heavy_saturation_is_finite(seed):
    """In float32, with most thrusters saturated (free set rank-deficient), the damped re-solve
    stays finite and every limit holds."""
    thr = actuators.load_thrusters("odin", dtype=jnp.float32)
    tau = jax.random.normal(jax.random.PRNGKey(seed), (6,), jnp.float32) * 5000.0
    f = np.asarray(actuators.allocate(thr, tau))
    assert np.all(np.isfinite(f)) and np.all(np.abs(f) <= 150.0)


# ---- in the closed loop -----------------------------------------------------------------------


def _recompute_thrust(system, traj):
    """Thrust commands at the stored samples (zf recovered from eps = zf + K eb)."""
    ctrl = system.ctrl

    def one(eta, nu, eps):
        zf = eps - ctrl.gains.k_filt * (eta - ctrl.eta_d)
        tau_cmd, _ = controller.update(ctrl, system.model, eta, zf, nu=nu)
        return actuators.commanded_thrust(system.actuator, tau_cmd)

    return jax.vmap(jax.vmap(one))(traj.eta, traj.nu, traj.eps)


@pytest.mark.slow
@pytest.mark.parametrize("saturation", ["clip", "tanh"])
def test_limits_hold_every_step_every_member(odin_thrusters, saturation):
    tau_max = jnp.array([300.0, 300.0, 400.0, 60.0, 60.0, 120.0])
    act = actuators.make_actuator(saturation, tau_max, odin_thrusters)
    system = _paper_system(actuator=act)
    eta0 = jnp.array([[1.5, 0.0, 1.0, 0, 0, 0], [12.0, 3.0, 6.0, 0.2, -0.1, 1.0]])
    traj, summ = rollout_batch(system, initial_states(system, eta0), 0.01, 150)
    assert not np.any(summ.diverged)
    tau = np.asarray(traj.tau)
    f = np.asarray(_recompute_thrust(system, traj))
    assert np.all(np.abs(f) <= 150.0)
    # the applied force is B f with those admissible thrusts (recomputed from the stored
    # samples: zf = eps - K eb rounds to ~1e-16 |eps|, times the gains ~1e3: ~1e-12, 1e-6)
    np.testing.assert_allclose(np.einsum("ij,ntj->nti", odin_thrusters.b, f), tau, atol=1e-6)
    # the thrusters do saturate in this run (the test exercises the limits)
    # the limit itself, to its rounding (approx's default rel 1e-6)
    assert np.max(np.abs(f)) == pytest.approx(150.0)


def test_per_axis_clip_holds_in_rollout():
    act = actuators.make_actuator("clip", 100.0)
    traj = _run(_paper_system(actuator=act), n_steps=100)
    tau = np.asarray(traj.tau)
    # a clipped axis is 100 exactly (approx's default rel 1e-6 to spare)
    assert np.all(np.abs(tau) <= 100.0) and np.max(np.abs(tau)) == pytest.approx(100.0)


def test_thruster_lag_first_order(odin_thrusters):
    """f' = (f_cmd - f) / t_lag: from rest, a constant command is reached as 1 - exp(-t/T)."""
    act = actuators.make_actuator("none", np.inf, odin_thrusters, lag=True)
    tau_cmd = jnp.array([40.0, 0.0, 80.0, 0.0, 0.0, 5.0])
    f_cmd = actuators.commanded_thrust(act, tau_cmd)
    dt, t_lag = 1e-3, 0.1

    @jax.jit
    def euler_01s(f):
        return jax.lax.fori_loop(
            0, 100, lambda _, f: f + dt * actuators.apply(act, tau_cmd, f)[1], f
        )

    f = euler_01s(jnp.zeros(8))
    # Euler's global error: (1 - dt/T)^100 against e^-1 differs by e^-1 100 (dt/T)^2 / 2
    # ~ 2e-3, 3e-3 of 1 - e^-1: rtol 5e-3
    np.testing.assert_allclose(f, f_cmd * (1 - np.exp(-0.1 / t_lag)), rtol=5e-3)
    # the applied force is always within the limits, even for an out-of-range lag state
    tau, _ = actuators.apply(act, tau_cmd, jnp.full(8, 400.0))
    # the same float64 product B f: a few ulp, inside allclose's default rtol 1e-7
    np.testing.assert_allclose(tau, odin_thrusters.b @ jnp.full(8, 150.0))


@pytest.mark.slow
def test_lag_rollout_and_gradient(odin_thrusters):
    """A lagged thruster loop rolls out under vmap and jit, and a closed-loop step is
    differentiable in the gains (finite, non-zero, equal to a central difference)."""
    act = actuators.make_actuator("tanh", 400.0, odin_thrusters, lag=True)
    system = _paper_system(actuator=act)
    eta0 = jnp.array([PAPER_ETA0, [3.0, 1.0, 2.0, 0.1, 0.0, 0.5]])
    x0 = initial_states(system, eta0)
    assert x0.thrust.shape == (2, 8) and np.all(np.asarray(x0.thrust) == 0)
    traj, summ = rollout_batch(system, x0, 0.01, 30)
    assert not np.any(summ.diverged) and np.all(np.isfinite(np.asarray(traj.tau)))

    def cost(k_d):
        gains = dataclasses.replace(system.ctrl.gains, k_d=k_d * jnp.ones(6))
        sys_ = dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, gains=gains))
        # near the target, where no thruster saturates (the loss is smooth there)
        eta = sys_.ctrl.eta_d + jnp.array([0.3, -0.2, 0.1, 0.05, 0.0, 0.1])
        x = closed_loop.initial_state(sys_, eta)._replace(thrust=jnp.linspace(-50.0, 50.0, 8))
        x_dot, tau = closed_loop.rhs(sys_, x)
        return jnp.sum(x_dot.thrust**2) + jnp.sum(tau**2)

    g = jax.grad(cost)(300.0)
    h = 1e-3
    fd = (cost(300.0 + h) - cost(300.0 - h)) / (2 * h)
    assert np.isfinite(g) and g != 0.0
    # central differences at h = 1e-3 on K_d = 300 in float64: truncation (h / K_d)^2 ~ 1e-11,
    # round-off eps K_d / h ~ 7e-11 relative: rtol 1e-5
    np.testing.assert_allclose(g, fd, rtol=1e-5)


@pytest.mark.parametrize(
    "overrides, field",
    [
        ({"saturation": "none", "tau_max": 100.0}, "actuators.tau_max"),
        ({"thrusters": "nosuch"}, "actuators.thrusters"),
        ({"lag": True}, "actuators.lag"),
    ],
)
def test_config_errors_name_the_key(overrides, field):
    cfg = config.load_config({"actuators": overrides})
    with pytest.raises(ValueError, match=field):
        config.build_system(cfg)
