"""Disturbances over time (``auvjax.disturbances``, ``auvjax worst --disturbance``): the
piecewise-linear profile equals ``numpy.interp``; the disturbed closed loop's derivative equals a
plain-NumPy evaluation of the equations; the rollout's gradient with respect to the knots equals
central differences; a closed loop without a disturbance gives the outputs of the code before
the field existed, bit for bit; the worst disturbance found re-simulates to its reported value;
bad bounds get one line naming the key."""

import dataclasses
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref

import tuning
from auvjax import (
    cli,
    closed_loop,
    config as scenario,
    controller,
    currents,
    disturbances,
    rollouts,
    sharding,
    vehicle,
)
from tuning import cost, report, run, worst

#: Both sides float64, the same formulas grouped differently: eps times |M^-1| |force| ~ 1e-13.
RHS_RTOL, RHS_ATOL = 1e-10, 1e-10
#: Central-difference step along a direction of unit norm in unit coordinates (a knot's unit is
#: its bound); truncation ~ h^2 |f'''| ~ 1e-8, rounding ~ eps |f| / h ~ 2e-12: 1e-6 relative.
FD_STEP = 1e-4
GRAD_RTOL = 1e-6
#: The reported worst value against the plain rollout's recomputation (float32 search).
RESIM_RTOL = 1e-5
#: A short horizon: 40 steps, knots 0.5 s apart (5 knots, 45 unknowns of the disturbance).
SHORT = {"cost.t_final": 2.0, "cost.dt": 0.05, "cost.segment": 10}
KNOT_DT = 0.5
ROOT = Path(__file__).resolve().parents[1]
#: Rollouts (float64, 40 steps of 0.05 s from GOLDEN_ETA0) of the scenarios below, written by the
#: code of commit 090495c, before ``System.disturbance`` existed, with the JAX version and the
#: vector width that wrote them.
GOLDEN = ROOT / "tests" / "data" / "disturbance_free_rollouts.npz"
GOLDEN_SCENARIOS = {
    "ideal": {},
    "realistic": {
        "current": {"velocity": [0.2, -0.1, 0.05], "drift_std": [0.02, 0.02, 0.0]},
        "actuators": {"thrusters": "odin", "lag": True, "t_lag": 0.1},
    },
}
GOLDEN_ETA0 = [1.5, -0.7, 1.0, 0.1, -0.05, 0.2]


def _knots(rng, k):
    scale = np.array([0.3, 0.2, 0.1, 80.0, 60.0, 40.0, 9.0, 7.0, 5.0])
    return rng.uniform(-1.0, 1.0, (k, disturbances.WIDTH)) * scale


def test_profile_is_numpy_interp():
    rng = np.random.default_rng(0)
    knots = _knots(rng, 6)
    dist = disturbances.make_disturbance(knots, 0.7)
    t = np.concatenate([rng.uniform(0.0, 4.5, 40), [0.0, 0.7, 1.4, 3.5, 4.0]])
    cur, wrench = jax.vmap(lambda s: disturbances.evaluate(dist, s))(jnp.asarray(t))
    got = np.concatenate([np.asarray(cur), np.asarray(wrench)], axis=1)
    grid = 0.7 * np.arange(6)
    want = np.stack([np.interp(t, grid, knots[:, i]) for i in range(9)], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert disturbances.n_knots(25.0, 1.25) == 21 and disturbances.n_knots(25.0, 2.0) == 14


def _reference_nu_dot(p, eta, nu, tau, wrench, v_ned):
    """M nu' = tau + w - C_RB(nu) nu - C_A(nu_r) nu_r - D(nu_r) nu_r - g(eta) - M_A [w x v_b; 0]
    with nu_r = nu - [R^T v_ned; 0] (the current constant in NED over the step)."""
    v_b = ref.rotation(eta).T @ v_ned
    nu_r = nu - np.concatenate([v_b, np.zeros(3)])
    force = (
        tau
        + wrench
        - ref.coriolis_from_inertia(ref.rigid_body_mass(p), nu) @ nu
        - ref.coriolis_from_inertia(p["m_a"], nu_r) @ nu_r
        - ref.damping(p, nu_r) @ nu_r
        - ref.restoring(p, eta)
        - p["m_a"][:, :3] @ np.cross(nu[3:], v_b)
    )
    return np.linalg.solve(ref.mass_matrix(p), force)


@pytest.mark.parametrize("with_current", [False, True])
def test_disturbed_derivative_matches_numpy(remus_params, with_current):
    """REMUS 100 (full added mass), a wrench and current per axis different, at a time between
    knots; the controller's force is that of the undisturbed loop (it does not see it)."""
    rng = np.random.default_rng(1)
    knots = _knots(rng, 4)
    mean = np.array([0.15, -0.25, 0.05])
    ctrl = controller.paper_controller("passive", "printed")
    cur = currents.make_current(mean) if with_current else None
    dist = disturbances.make_disturbance(knots, 1.5)
    plain = closed_loop.make_system(vehicle.preset("remus100"), ctrl, current=cur)
    system = closed_loop.make_system(
        vehicle.preset("remus100"), ctrl, current=cur, disturbance=dist
    )
    eta = np.array([1.0, -2.0, 3.0, 0.2, -0.3, 0.4])
    nu = np.array([0.5, -0.3, 0.2, 0.1, -0.2, 0.15])
    x = closed_loop.initial_state(system, jnp.asarray(eta), jnp.asarray(nu))
    x = x._replace(zf=jnp.asarray(rng.uniform(-1, 1, 6)))
    t = 2.2
    dx, tau = closed_loop.rhs(system, x, t=jnp.asarray(t))
    _, tau_plain = closed_loop.rhs(plain, x)
    np.testing.assert_array_equal(np.asarray(tau), np.asarray(tau_plain))
    s = t / 1.5
    value = knots[1] + (s - 1.0) * (knots[2] - knots[1])
    v_ned = value[:3] + (mean if with_current else 0.0)
    want = _reference_nu_dot(remus_params, eta, nu, np.asarray(tau), value[3:], v_ned)
    np.testing.assert_allclose(np.asarray(dx.nu), want, rtol=RHS_RTOL, atol=RHS_ATOL)
    np.testing.assert_allclose(np.asarray(dx.eta), ref.jacobian(eta) @ nu, rtol=RHS_RTOL)
    with pytest.raises(ValueError, match="^t:"):
        closed_loop.rhs(system, x)


def _vector_width() -> int:
    """The vector width XLA was asked for: the user's ``XLA_FLAGS``' where they name one (then
    ``import auvjax`` leaves it), else the CPU's (``sharding.cpu_vector_width``); 0: XLA's own."""
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith("--xla_cpu_prefer_vector_width="):
            return int(flag.split("=", 1)[1])
    return sharding.cpu_vector_width() or 0


def test_no_disturbance_is_bit_for_bit_the_code_before_it():
    """Bit for bit where the stored runs' JAX and vector width (:func:`_vector_width`) are this
    one's; under another, to a stated rounding bound, never skipped."""
    stored = np.load(GOLDEN)
    same = str(stored["jax_version"]) == jax.__version__
    same = same and int(stored["vector_width"]) == _vector_width()
    for name, sections in GOLDEN_SCENARIOS.items():
        system = scenario.build_system(scenario.load_config(sections))
        assert system.disturbance is None
        x0 = closed_loop.initial_state(system, jnp.asarray(GOLDEN_ETA0))
        traj, _ = rollouts.rollout(system, x0, 0.05, 40)
        for f in ("eta", "nu", "tau"):
            got, ref_ = np.asarray(getattr(traj, f)), stored[f"{name}_{f}"]
            if same:
                np.testing.assert_array_equal(got, ref_, err_msg=f)
            else:
                # another compiler or vector width may fuse and order the float64 operations
                # differently: a few thousand ulps over the 40 steps, relative to the scale
                scale = float(np.max(np.abs(ref_)))
                np.testing.assert_allclose(got, ref_, rtol=1e-12, atol=1e-12 * scale, err_msg=f)


def _problem(dtype=jnp.float64, objective="cost"):
    cfg = scenario.load_config()
    settings = tuning.settings({**SHORT, "worst.disturbance.knot_dt": KNOT_DT})
    cs = cost.settings_of(settings.cost, cfg.settle)
    dist = worst.disturbance_set(settings.worst.disturbance, cs.n_steps * cs.dt, cs.dt)
    space = worst.make_space(
        cfg.target.eta_d, settings.poses.distance, settings.poses.angle, disturbance=dist
    )
    return worst.make_problem(scenario.build_system(cfg, dtype), cs, objective, space)


@pytest.mark.slow
def test_gradient_in_the_knots_matches_central_differences():
    """Reverse mode through a rollout (explicit Euler: the integrator is not what is tested,
    and its reverse pass compiles fastest) along a random direction of the knots, against
    central differences of the same rollout, float64; and the rollout holds the disturbance
    at each step's start (Euler steps written out with the time ``k dt``)."""
    ctrl = controller.paper_controller("passive", "printed")
    system = closed_loop.make_system(vehicle.odin(), ctrl)
    rng = np.random.default_rng(3)
    knots0 = jnp.asarray(_knots(rng, 4))
    x0 = closed_loop.initial_state(system, ctrl.eta_d + jnp.asarray([1.5, -0.7, 1.0, 0.1, 0, 0]))
    w = jnp.asarray(rng.normal(size=12))

    def final(knots, sim):
        dist = disturbances.Disturbance(knots, KNOT_DT)
        sys_d = dataclasses.replace(system, disturbance=dist)
        _, summ = rollouts.rollout(sys_d, x0, 0.02, 30, sim=sim, store=False)
        return w @ jnp.concatenate([summ.final.eta, summ.final.nu])

    sim = rollouts.Sim(method="euler")
    # one program for the values and the gradient: the differences reuse it
    value_and_grad = jax.jit(jax.value_and_grad(lambda k: final(k, sim)))
    value, grad = value_and_grad(knots0)
    grad = np.asarray(grad)
    # a knot's unit is its scale: the direction's entries in N, N m and m/s alike
    scale = np.abs(np.asarray(knots0)) + 1e-3
    d = rng.normal(size=knots0.shape) * scale
    d /= np.linalg.norm(d / scale)
    up, down = (value_and_grad(knots0 + h * d)[0] for h in (FD_STEP, -FD_STEP))
    cd = (up - down) / (2 * FD_STEP)
    assert np.all(np.isfinite(grad)) and abs(cd) > 1e-6
    dist = disturbances.Disturbance(knots0, KNOT_DT)
    sys_d, x = dataclasses.replace(system, disturbance=dist), x0
    f = jax.jit(closed_loop.rhs)
    for k in range(30):
        dx, _ = f(sys_d, x, t=jnp.asarray(k * 0.02))
        x = jax.tree.map(lambda a, b: a + 0.02 * b, x, dx)
    # the same float64 arithmetic grouped differently: round-off only
    by_hand = float(w @ jnp.concatenate([x.eta, x.nu]))
    np.testing.assert_allclose(float(value), by_hand, rtol=1e-10)
    assert abs(np.sum(grad * d) - cd) <= GRAD_RTOL * np.linalg.norm(grad * scale), (grad, cd)


def test_worst_disturbance_resimulates_to_its_value():
    """A search of the disturbance (float32, random search): its entry of worst.json holds the
    knots, and the plain rollout of them gives the reported cost."""
    pr = _problem(jnp.float32)
    found = run.search_worst(pr, "random", 8, batch=4, progress=False)
    e = report.worst_entry(pr, found)
    knots = np.asarray(e["disturbance"]["knots"])
    assert knots.shape == (5, 9) and e["disturbance"]["knot_dt"] == KNOT_DT
    assert np.all(np.abs(knots) <= np.asarray(pr.space.disturbance.bound)) and np.any(knots != 0)
    assert e["rel_diff"] < RESIM_RTOL
    z = np.concatenate([e["eta0"], knots.ravel()])
    np.testing.assert_array_equal(worst.system_of(pr, jnp.asarray(z)).disturbance.knots, knots)
    # from the entry's numbers alone, as a reader of worst.json would
    again = worst.resimulate(pr, z)["cost"]
    assert abs(again - e["worst_cost"]) <= RESIM_RTOL * abs(e["worst_cost"])


@pytest.mark.parametrize(
    "setting, key",
    [
        ("worst.disturbance.wrench=[100, 100, -1, 10, 10, 10]", "tuning.worst.disturbance.wrench"),
        ("worst.disturbance.current=[0.1, 0.1]", "tuning.worst.disturbance.current"),
        ("worst.disturbance.knot_dt=0.01", "tuning.worst.disturbance.knot_dt"),
        ("worst.disturbance.knot_dt=0", "tuning.worst.disturbance.knot_dt"),
    ],
)
def test_bad_bounds_one_line_naming_the_key(tmp_path, capsys, entry_points, setting, key):
    argv = ["worst", "--disturbance", "--no-progress", "--out", str(tmp_path / "o")]
    status = cli.main([*argv, "--set", f"tuning.{setting}"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"auvjax: error: {key}"), err
    table = tuning.settings({}).worst.disturbance
    with pytest.raises(ValueError, match="^tuning.worst.disturbance.knot_dt"):
        worst.disturbance_set(table, 25.0, 2.0)
    with pytest.raises(ValueError, match="^disturbance.knots"):
        disturbances.make_disturbance(np.zeros((1, 9)), 1.0)
