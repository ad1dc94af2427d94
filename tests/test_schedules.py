"""Gain schedules (auvjax.schedules, docs/schedules.md) against the plain-NumPy reference.

The reference evaluates each scheduled gain with ``np.interp`` (the package writes the
piecewise-linear function as ramps) and then runs the reference controller and V of
tests/reference.py with those gains frozen at the state: the two sides share only the
equations. Float64 throughout.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

import tuning
from auvjax import batch, config as scenario, controller, lyapunov, rollouts, schedules
from auvjax.analysis import monitors
from tuning import params

N_STATES = 96
# Knots that differ between the position and the attitude axes, and values that are not 1,
# differ per axis and move in both directions along a row (up, then down, or the reverse), so
# that a value, a knot or an axis taken from the wrong place changes the result.
DISTANCE = (0.0, 0.7, 1.9, 4.2, 8.5)
ATTITUDE = (0.0, 0.06, 0.17, 0.38, 0.9)
_BASE = np.array([1.0, 1.35, 0.8, 0.55, 0.7])
SCHEDULE = {
    "k_d": np.outer([250.0, 320.0, 180.0, 60.0, 45.0, 75.0], _BASE),
    "k_v": np.outer([380.0, 290.0, 440.0, 35.0, 55.0, 40.0], _BASE[::-1]),
    "lam": np.outer([0.21, 0.16, 0.13, 1.3, 0.8, 1.7], [1.6, 1.1, 0.9, 0.7, 1.2]),
    "delta": np.outer([0.35, 0.25, 0.4, 0.6, 0.45, 0.7], [0.6, 1.4, 1.0, 1.3, 0.8]),
}
# The rest of the controller at non-unit, per-axis values too.
OTHER = dict(k_filt=[0.3, 0.45, 0.2, 0.7, 1.4, 1.15], alpha=0.83)
#: The knots above as a [schedule] table's keys.
KNOTS = {"distance": list(DISTANCE), "attitude": list(ATTITUDE)}
# float64 rounding of a few dozen operations on terms up to the largest entry (test_stages.py)
RTOL = 1e-12


def _knots():
    return schedules.knot_table(DISTANCE, ATTITUDE)


def _controller(names=schedules.SCHEDULED, dtype=jnp.float64):
    ctrl = controller.paper_controller(dtype=dtype)
    gains = controller.make_gains(**OTHER, dtype=dtype)
    sched = schedules.make_schedule(_knots(), dtype, **{n: SCHEDULE[n] for n in names})
    return dataclasses.replace(ctrl, gains=gains, schedule=sched)


def _reference_gains(eb, names=schedules.SCHEDULED):
    """The reference controller's dict with each scheduled gain np.interp'ed at ``eb`` (6,)."""
    c = {**reference.paper_controller(), **{k: np.asarray(v, float) for k, v in OTHER.items()}}
    s = np.r_[[np.linalg.norm(eb[:3])] * 3, [np.linalg.norm(eb[3:])] * 3]
    kn = _knots()
    for n in names:
        c[n] = np.array([np.interp(s[i], kn[i], SCHEDULE[n][i]) for i in range(6)])
    return c


@pytest.fixture(scope="module")
def states():
    """States whose pose errors spread over every knot interval and beyond the last knot."""
    rng = np.random.default_rng(20261225)
    eta_d = np.asarray(controller.PAPER_TARGET)
    dirs = rng.normal(size=(N_STATES, 3))
    dist = rng.uniform(0.0, 10.0, N_STATES)
    att = rng.normal(size=(N_STATES, 3))
    ang = rng.uniform(0.0, 1.1, N_STATES)
    eb = np.concatenate(
        [
            dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * dist[:, None],
            att / np.linalg.norm(att, axis=1, keepdims=True) * ang[:, None],
        ],
        axis=1,
    )
    eta = eta_d + eb
    nu = rng.uniform(-1.5, 1.5, (N_STATES, 6))
    zf = rng.uniform(-2, 2, (N_STATES, 6))
    return eta, nu, zf


def _close(actual, desired, rtol=RTOL):
    desired = np.asarray(desired)
    scale = max(float(np.max(np.abs(desired))), 1.0)
    np.testing.assert_allclose(np.asarray(actual), desired, rtol=rtol, atol=rtol * scale)


def test_states_cover_every_knot_interval(states):
    eta, _, _ = states
    eb = eta - np.asarray(controller.PAPER_TARGET)
    for part, knots in ((eb[:, :3], DISTANCE), (eb[:, 3:], ATTITUDE)):
        counts = np.bincount(np.searchsorted(knots, np.linalg.norm(part, axis=1)), minlength=6)
        assert np.all(counts[1:] >= 3), counts  # each interval, and beyond the last knot


@pytest.mark.parametrize("law", ["passive", "printed", "measured"])
def test_scheduled_controller_and_v_match_reference(states, law):
    eta, nu, zf = states
    ctrl = dataclasses.replace(_controller(), law=law)
    veh = scenario.build_vehicle(scenario.defaults(), jnp.float64)
    p = reference.odin_params()

    @jax.jit
    def one(e, n, z):
        tau, zf_dot = controller.update(ctrl, veh, e, z, nu=n)
        return tau, zf_dot, lyapunov.lyapunov(veh, ctrl, e, n, z)

    tau, zf_dot, v = jax.vmap(one)(jnp.asarray(eta), jnp.asarray(nu), jnp.asarray(zf))
    for i in range(N_STATES):
        c = _reference_gains(eta[i] - c_target())
        ref_tau, ref_zf = reference.control(p, c, eta[i], zf[i], law, nu=nu[i])
        _close(tau[i], ref_tau)
        _close(zf_dot[i], ref_zf)
        _close(v[i], reference.lyapunov(p, c, eta[i], nu[i], zf[i]))


def c_target():
    return np.asarray(controller.PAPER_TARGET)


def test_schedule_bites(states):
    """The schedule moves every gain well away from a constant over the states (so the test
    above would see a gain taken at the wrong knot)."""
    eta, _, _ = states
    for n in schedules.SCHEDULED:
        g = np.array([_reference_gains(e - c_target())[n] for e in eta])
        spread = g.max(axis=0) / g.min(axis=0)
        assert np.all(spread > 1.4), (n, spread)


def test_schedule_partials_match_finite_differences(states):
    """dV/dg of ``lyapunov.schedule_terms`` against central differences of the reference V with
    the gains frozen. Step h = 1e-5 relative: truncation ~h^2 (1e-10 relative, bounded by rtol
    1e-6); rounding of the two V's, a few eps |V| each, divided by 2 h (the atol)."""
    eta, nu, zf = states
    ctrl = _controller()
    g, d = jax.vmap(lambda e, z: lyapunov.schedule_terms(ctrl, e, z))(
        jnp.asarray(eta), jnp.asarray(zf)
    )
    g, d = np.asarray(g), np.asarray(d)
    p = reference.odin_params()
    for i in range(0, N_STATES, 6):
        c = _reference_gains(eta[i] - c_target())
        for j, n in enumerate(schedules.SCHEDULED):
            _close(g[i, j], c[n])
            for axis in range(6):
                h = 1e-5 * c[n][axis]
                up, dn = dict(c), dict(c)
                up[n] = c[n].copy()
                dn[n] = c[n].copy()
                up[n][axis] += h
                dn[n][axis] -= h
                fd = (
                    reference.lyapunov(p, up, eta[i], nu[i], zf[i])
                    - reference.lyapunov(p, dn, eta[i], nu[i], zf[i])
                ) / (2 * h)
                assert d[i, j, axis] >= 0
                v = abs(reference.lyapunov(p, c, eta[i], nu[i], zf[i]))
                atol = 8 * np.finfo(float).eps * v / h
                np.testing.assert_allclose(d[i, j, axis], fd, rtol=1e-6, atol=atol)


def _starts(n=12, seed=3):
    rng = np.random.default_rng(seed)
    lo = np.array([-6.0, -6.0, -4.0, -0.6, -0.5, -0.9])
    return np.asarray(controller.PAPER_TARGET) + rng.uniform(lo, -lo, (n, 6))


#: Every rollout of this file: 12 starts, 20 s at dt = 0.05 s, the V check of the defaults; one
#: compiled program for every scheduled system of these tests (the monitors build themselves
#: from the traced gains).
N_RUN, N_STEPS, DT = 12, 400, 0.05
SPEC = scenario.monitor_spec(scenario.defaults(), jnp.float64)


def _run(system):
    """(trajectory, summary) of ``system`` from the file's 12 starts; ``summary.monitors[1]`` is
    the V check's state."""
    x0 = batch.initial_states(system, jnp.asarray(_starts(N_RUN)))
    return batch.rollout_batch(system, x0, DT, N_STEPS, monitors=SPEC, shard=False)


def test_scheduled_rollout_matches_reference_simulation():
    """The batch rollout (RK4, batch last) against the reference's RK4 with the gains
    re-interpolated at every stage: 20 s of the paper's vehicle from 3 starts. Rounding (1e-14
    of a stage) grows with the closed loop's sensitivity over the run; 1e-9 relative bounds it
    at these gains (the same bound as the reference vectors' trajectories)."""
    cfg = scenario.defaults()
    system = dataclasses.replace(scenario.build_system(cfg, jnp.float64), ctrl=_controller())
    eta0 = _starts(N_RUN)
    traj, _ = _run(system)
    p = reference.odin_params()

    def f(x):
        c = _reference_gains(x[:6] - c_target())
        return reference.closed_loop_rhs(p, c, x)

    for i in range(3):
        x = np.concatenate(
            [eta0[i], np.zeros(6), -np.asarray(OTHER["k_filt"]) * (eta0[i] - c_target())]
        )
        for _ in range(N_STEPS):
            x = reference.rk4_step(f, x, DT)
        _close(np.asarray(traj.eta)[i, -1], x[:6], rtol=1e-9)
        _close(np.asarray(traj.nu)[i, -1], x[6:12], rtol=1e-9)


def _v_check(system):
    return monitors.settling_monitors_of(SPEC, system)[1]


def test_v_check_allows_the_schedules_term_and_nothing_more():
    """V rises along scheduled runs (by far more than the tolerance), yet never by more than the
    gains' change allows: the V check counts no step. Without the allowance (the same samples
    with ``sched`` dropped) it counts steps on most members (docs/schedules.md)."""
    cfg = scenario.defaults()
    system = dataclasses.replace(scenario.build_system(cfg, jnp.float64), ctrl=_controller())
    vc = _v_check(system)
    traj, summ = _run(system)
    count = np.asarray(summ.monitors[1].count)
    assert np.all(count == 0), count
    v = np.asarray(traj.v)
    tol = monitors.v_tolerance(v[:, 0], *scenario.v_tolerances_of(cfg, jnp.float64))
    rise = np.diff(v, axis=1)
    assert np.max(rise - tol[:, None]) > 1e-3  # V does rise, by far more than the tolerance
    # the same samples without the schedule's term: the plain V check fails
    plain = jax.vmap(lambda s: monitors.fold(vc, s._replace(sched=None), DT))(traj)
    assert np.mean(np.asarray(plain.count) > 0) > 0.5, plain.count


def test_v_does_not_rise_while_no_gain_grows():
    """Every gain non-decreasing in its error (the schedule's rows sorted): on every step over
    which no gain grew, V did not rise beyond the tolerance (docs/schedules.md)."""
    cfg = scenario.defaults()
    mono = {n: np.sort(v, axis=1) for n, v in SCHEDULE.items()}
    ctrl = _controller()
    sched = schedules.make_schedule(_knots(), jnp.float64, **mono)
    system = dataclasses.replace(
        scenario.build_system(cfg, jnp.float64), ctrl=dataclasses.replace(ctrl, schedule=sched)
    )
    traj, summ = _run(system)
    assert np.all(np.asarray(summ.monitors[1].count) == 0)
    v = np.asarray(traj.v)
    tol = monitors.v_tolerance(v[:, 0], *scenario.v_tolerances_of(cfg, jnp.float64))
    rise = np.diff(v, axis=1)
    g = np.asarray(traj.sched[0])  # (N, T, 4, 6)
    grew = np.any(np.diff(g, axis=1) > 0, axis=(2, 3))
    assert np.sum(~grew) > 1000 and np.sum(grew) > 10, (np.sum(~grew), np.sum(grew))
    assert np.all(rise[~grew] <= np.broadcast_to(tol[:, None], rise.shape)[~grew])
    assert np.max(rise[grew]) > 1e-3  # where a gain grew, V rose


def test_constant_schedule_is_the_constant_gains():
    """A schedule whose every knot holds the gain is the controller without one (to rounding:
    the ramps add zeros)."""
    cfg = scenario.defaults()
    base = scenario.build_system(cfg, jnp.float64)
    g = base.ctrl.gains
    flat = schedules.make_schedule(
        _knots(),
        jnp.float64,
        **{n: np.repeat(np.asarray(getattr(g, n))[:, None], 5, 1) for n in schedules.SCHEDULED},
    )
    sched = dataclasses.replace(base, ctrl=dataclasses.replace(base.ctrl, schedule=flat))
    a, _ = _run(base)
    b, _ = _run(sched)
    _close(b.eta, np.asarray(a.eta), rtol=1e-12)
    _close(b.v, np.asarray(a.v), rtol=1e-12)


# ---- config ---------------------------------------------------------------------------------


def _flat(a):
    return [float(v) for v in np.asarray(a).ravel()]


def test_config_schedule_builds_the_controllers_schedule():
    cfg = scenario.merge(
        scenario.defaults(),
        {
            "schedule": {
                "distance": list(DISTANCE),
                "attitude": list(ATTITUDE),
                "k_d": _flat(SCHEDULE["k_d"]),
                "lam": _flat(SCHEDULE["lam"]),
            }
        },
    )
    s = scenario.build_system(cfg, jnp.float64).ctrl.schedule
    assert s.names == ("k_d", "lam")
    np.testing.assert_array_equal(np.asarray(s.k_d), SCHEDULE["k_d"])
    np.testing.assert_array_equal(np.asarray(s.knots), _knots())
    assert scenario.build_system(scenario.defaults(), jnp.float64).ctrl.schedule is None


@pytest.mark.parametrize(
    "table, message",
    [
        ({**KNOTS, "k_d": [300.0] * 29}, "schedule.k_d: expected 30 values"),
        (
            {**KNOTS, "distance": [0.0, 2.0, 1.0, 3.0, 4.0]},
            "schedule.distance: knots must increase",
        ),
        ({**KNOTS, "attitude": [0.0, 0.1]}, "schedule: distance and attitude need as many knots"),
        ({**KNOTS, "k_v": [-1.0] + [1.0] * 29}, "schedule.k_v"),
    ],
)
def test_config_schedule_errors_name_the_key(table, message):
    with pytest.raises(ValueError, match=message):
        scenario.build_system(scenario.merge(scenario.defaults(), {"schedule": table}))


def test_schedule_with_compensation_is_refused():
    table = {"schedule": {**KNOTS, "k_d": [300.0] * 30}, "controller": {"compensation": "integral"}}
    with pytest.raises(ValueError, match="gain schedules do not combine with compensation"):
        scenario.build_system(scenario.merge(scenario.defaults(), table))


# ---- tuning ---------------------------------------------------------------------------------


def _problem():
    keys = {"schedule": "k_d lam", "robust": False, "batch": 4, "heldout": 4}
    cfg = scenario.load_config({"tuning": keys})
    return tuning.from_config(cfg, jnp.float64)


def test_tuned_schedule_round_trips_through_the_config():
    """A tuning of schedules starts from the constant gains at every knot; the tuned values
    written as config keys build the same schedule."""
    pr, _ = _problem()
    k = len(scenario.defaults()["schedule"].distance)
    assert pr.space.shape("k_d") == (6, k) and pr.space.size == 6 * k * 2 + 3
    vals = params.current_values(pr.space, pr.system)
    np.testing.assert_allclose(vals["k_d"], 300.0)
    rng = np.random.default_rng(1)
    theta = {
        k: jnp.asarray(rng.normal(size=np.shape(v)))
        for k, v in params.encode(pr.space, vals).items()
    }
    tuned = params.apply(pr.space, theta, pr.system).ctrl.schedule
    cfg = scenario.merge(scenario.defaults(), params.as_config(pr.space, theta, pr.system))
    built = scenario.build_system(cfg, jnp.float64).ctrl.schedule
    for n in ("k_d", "lam"):
        np.testing.assert_allclose(
            np.asarray(built_n := getattr(built, n)), np.asarray(getattr(tuned, n)), rtol=1e-15
        )
        assert np.ptp(np.asarray(built_n)) > 0
    assert built.k_v is None


def test_members_schedules_equal_one_member_at_a_time():
    """``apply_members`` (a schedule per member, (6, K, M)) gives each member the force its own
    ``apply`` gives."""
    pr, _ = _problem()
    rng = np.random.default_rng(2)
    th0 = params.encode(pr.space, params.current_values(pr.space, pr.system))
    m = 5
    theta_m = {k: v + jnp.asarray(rng.normal(size=(m, *np.shape(v)))) for k, v in th0.items()}
    eta = jnp.asarray(_starts(m).T)
    zf = jnp.asarray(rng.normal(size=(6, m)))
    sys_m = params.apply_members(pr.space, theta_m, pr.system)
    _, tanh_m = controller.feedback(sys_m.ctrl, eta, zf)
    for i in range(m):
        sys_i = params.apply(pr.space, {k: v[i] for k, v in theta_m.items()}, pr.system)
        _, tanh_i = controller.feedback(sys_i.ctrl, eta[:, i], zf[:, i])
        _close(np.asarray(tanh_m)[:, i], np.asarray(tanh_i))


@pytest.mark.slow
def test_rollout_gradient_in_the_knot_values_matches_finite_differences():
    """d(final squared error)/d(theta of one knot value) by forward mode (what LM's
    linearisation uses) against central differences (float64; h = 1e-5 in theta: truncation
    ~1e-10, rounding ~1e-11 relative)."""
    pr, _ = _problem()
    th0 = params.encode(pr.space, params.current_values(pr.space, pr.system))
    eta0 = jnp.asarray(_starts(2))

    def value(theta):
        system = params.apply(pr.space, theta, pr.system)
        x0 = batch.initial_states(system, eta0)
        x0 = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), x0)
        _, summ = rollouts.rollout(system, x0, 0.05, 160, store=False)
        eb = controller.pose_error(system.ctrl, summ.final.eta)
        return jnp.sum(eb * eb)

    jvp = jax.jit(lambda t: jax.jvp(value, (th0,), (t,))[1])
    for name, idx in (("k_d", (0, 2)), ("lam", (4, 1)), ("k_d", (2, 3))):
        h = 1e-5
        tangent = {k: jnp.zeros_like(v) for k, v in th0.items()}
        tangent[name] = tangent[name].at[idx].set(1.0)

        def at(delta, name=name, idx=idx):
            return float(value({**th0, name: th0[name].at[idx].add(delta)}))

        fd = (at(h) - at(-h)) / (2 * h)
        assert abs(fd) > 1e-4
        np.testing.assert_allclose(float(jvp(tangent)), fd, rtol=1e-5)


def test_summary_settings_record_the_schedule():
    """A batch command's summary.json says which schedule ran (and says nothing of one where
    none did)."""
    table = {"k_d": _flat(SCHEDULE["k_d"]), "distance": list(DISTANCE), "attitude": list(ATTITUDE)}
    cfg = scenario.merge(scenario.defaults(), {"schedule": table})
    got = scenario.summary_settings(cfg, jnp.float32)["schedule"]
    assert list(got["k_d"]) == table["k_d"] and list(got["distance"]) == list(DISTANCE)
    assert "schedule" not in scenario.summary_settings(scenario.defaults(), jnp.float32)
