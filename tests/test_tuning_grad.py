"""Gradients of the tuning cost (float64): reverse mode through the checkpointed scan equals
forward mode to 1e-10 of the gradient's norm, and both equal central finite differences
component by component, at a generic pose, on the region boundary (f = 0 at t = 0) and at
eb = 0; every gradient is finite, also for a diverged member. The same holds for the problems
the realistic tuning runs: 25 per-axis unknowns over perturbed plants (one per member) with
noisy sampled sensing and a Gauss-Markov current, and thrusters in saturation (forward mode,
the tuning's default, against the differences).

The horizon is short (2 s) and all eight tunable parameters are scalars: compiling the reverse
pass dominates the run time, and it grows with the size of the step, not with the horizon. The
pose-by-pose checks integrate with Euler steps; the default integrator, RK4, is checked in forward
mode (the default gradient mode) against finite differences at the generic pose."""

import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from auvjax import make_system, odin, paper_controller
from tuning import cost, params

#: reverse vs forward mode, relative to the gradient's norm: both are exact derivatives of the
#: same float64 program and differ by rounding only: eps (2.2e-16) times the terms summed over
#: the rollout's steps and the loop's gains (~1e2 to 1e3), ~1e-12 of the norm: 1e-10
MODE_RTOL = 1e-10
#: either mode vs central finite differences, per component: the truncation error of the
#: differences (FD_STEP^2 times the third derivative) is relative to the component; rounding of
#: the cost (~1e-16 of it) over the step gives an absolute floor, FD_ATOL of the gradient's norm
#: At FD_STEP = 1e-5: truncation h^2 ~ 1e-10 times the third derivative (1e-6 leaves four
#: orders for its size), rounding eps |cost| / h ~ 2e-11 (1e-8 of the norm above it).
FD_RTOL = 1e-6
FD_ATOL = 1e-8
#: absolute floor for gradients that vanish (the pose at rest on the target): 0 up to the
#: round-off of a zero error times the gains, ~1e-16 x 1e3
GRAD_ATOL = 1e-12
#: central-difference step in the unconstrained parameters
FD_STEP = 1e-5

TARGET = np.array([8.0, 0.0, 5.0, 0.2, 0.15, 0.2])
POSES = {
    "generic": TARGET + np.array([3.0, -1.5, 2.0, 0.2, -0.15, 0.25]),
    # |p - p_d| = r1 = r2 = 1: both paper regions have f = 0 at t = 0
    "region_boundary": TARGET + np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0]),
    # position error zero (inside both spheres), only an attitude error
    "eb_position_zero": TARGET + np.array([0.0, 0.0, 0.0, 0.1, 0.0, -0.1]),
    # eb = 0 altogether: at rest on the target, the gradient must be exactly finite (zero)
    "eb_zero": TARGET.copy(),
}


def _problem(method, dt):
    # k1 and k2 tuned too, so the region gains' derivative through max(0, f) is checked
    settings = tuning.settings(
        {
            "cost.t_final": 2.0,
            "cost.dt": dt,
            "cost.segment": 2,
            "cost.method": method,
            "params": "k_d k_v lam delta alpha k_filt k1 k2",
        }
    )
    system = make_system(odin(jnp.float64), paper_controller("passive", "printed", jnp.float64))
    return tuning.make_problem(system, params.space_of(settings), cost.settings_of(settings.cost))


@pytest.fixture(scope="module")
def problem():
    """Euler steps: the same right-hand side and the same scan as RK4, a quarter of the program,
    so the reverse pass compiles in a quarter of the time (about 12 s of CPU against 47 s).
    A smaller step than RK4's keeps explicit Euler stable on the stiff rotational axes."""
    return _problem("euler", 0.01)


@pytest.fixture(scope="module")
def problem_rk4():
    return _problem("rk4", 0.05)


def _flat(tree, names):
    return np.concatenate([np.ravel(np.asarray(tree[n])) for n in names])


def _central_differences(problem, theta, eta0):
    ev = problem.programs.evaluate
    names = problem.space.names
    out = []
    for n in names:
        base = np.asarray(theta[n])
        for idx in np.ndindex(base.shape or ()):
            plus, minus = dict(theta), dict(theta)
            e = np.zeros_like(base)
            e[idx] = FD_STEP
            plus[n] = jnp.asarray(base + e)
            minus[n] = jnp.asarray(base - e)
            cp = float(ev(plus, eta0, None).cost.mean())
            cm = float(ev(minus, eta0, None).cost.mean())
            out.append((cp - cm) / (2 * FD_STEP))
    return np.asarray(out)


@pytest.mark.slow
@pytest.mark.parametrize("pose", list(POSES))
def test_reverse_equals_forward_equals_finite_differences(problem, pose):
    theta = tuning.initial_theta(problem)
    # move off the paper's gains so that no symmetry makes a component vanish by accident
    theta = {k: v + 0.1 * (i + 1) for i, (k, v) in enumerate(theta.items())}
    eta0 = jnp.asarray(POSES[pose])[None, :]
    names = problem.space.names
    c_rev, g_rev, res = problem.programs.gradient["reverse"](theta, eta0, None)
    c_fwd, g_fwd, _ = problem.programs.gradient["forward"](theta, eta0, None)
    rev, fwd = _flat(g_rev, names), _flat(g_fwd, names)
    assert rev.shape == (problem.space.size,)
    assert np.all(np.isfinite(rev)) and np.all(np.isfinite(fwd))
    assert not bool(res.diverged[0])
    # the same float64 cost from the two modes' programs: round-off over the rollout, ~1e-14
    assert float(c_rev) == pytest.approx(float(c_fwd), rel=1e-12)
    scale = max(np.linalg.norm(fwd), GRAD_ATOL)
    np.testing.assert_allclose(rev, fwd, rtol=0, atol=MODE_RTOL * scale)
    fd = _central_differences(problem, theta, eta0)
    np.testing.assert_allclose(fwd, fd, rtol=FD_RTOL, atol=FD_ATOL * scale + GRAD_ATOL)
    np.testing.assert_allclose(rev, fd, rtol=FD_RTOL, atol=FD_ATOL * scale + GRAD_ATOL)
    if pose == "eb_zero":
        assert np.all(np.abs(fwd) <= GRAD_ATOL)
    else:
        assert np.linalg.norm(fwd) > 1e-6  # a real gradient was compared


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["forward", "reverse"])
def test_diverged_member_contributes_zero_gradient_not_nan(problem, mode):
    theta = tuning.initial_theta(problem)
    bad = TARGET.copy()
    bad[4] = 1.565  # beyond the pitch limit: flagged diverged at the first step
    c, g, res = problem.programs.gradient[mode](theta, jnp.asarray(bad)[None, :], None)
    assert bool(res.diverged[0])
    assert float(c) == problem.cs.divergence_cost
    flat = _flat(g, problem.space.names)
    # exact: a diverged member's gradient is set to zero
    np.testing.assert_array_equal(flat, np.zeros_like(flat))  # finite: zero, not NaN


@pytest.mark.slow
def test_rk4_forward_mode_equals_finite_differences(problem_rk4):
    theta = tuning.initial_theta(problem_rk4)
    theta = {k: v + 0.1 * (i + 1) for i, (k, v) in enumerate(theta.items())}
    eta0 = jnp.asarray(POSES["generic"])[None, :]
    _, g, _ = problem_rk4.programs.gradient["forward"](theta, eta0, None)
    fwd = _flat(g, problem_rk4.space.names)
    assert np.all(np.isfinite(fwd)) and np.linalg.norm(fwd) > 1e-6
    fd = _central_differences(problem_rk4, theta, eta0)
    np.testing.assert_allclose(fwd, fd, rtol=FD_RTOL, atol=FD_ATOL * np.linalg.norm(fwd))


# ---- the realistic problems: per-axis, perturbed plants, sensing, current, thrusters ----------


def _realistic_problem(overrides, params_per_axis=""):
    """A 2 s Euler-step tuning problem on the system that ``overrides`` (dotted config keys)
    build from the paper scenario, in float64."""
    from auvjax import config as scenario

    cfg = scenario.load_config(overrides)
    system = scenario.build_system(cfg, jnp.float64)
    settings = tuning.settings(
        {
            "cost.t_final": 2.0,
            "cost.dt": 0.01,
            "cost.segment": 2,
            "cost.method": "euler",
            "params": "k_d k_v lam delta alpha",
            "per_axis": params_per_axis,
        }
    )
    space = params.space_of(settings)
    return tuning.make_problem(system, space, cost.settings_of(settings.cost)), settings


def _check_forward_against_differences(problem, theta, eta0, plants):
    """Forward mode (the tuning's default) against central differences, component by component.
    Reverse against forward mode is checked on the ideal problem above and through the thruster
    path in test_gradient_form.py: compiling the reverse pass of this large program would cost
    more than the rest of the test."""
    names = problem.space.names
    _, g_fwd, res = problem.programs.gradient["forward"](theta, eta0, plants)
    fwd = _flat(g_fwd, names)
    assert fwd.shape == (problem.space.size,)
    assert np.all(np.isfinite(fwd))
    assert not np.any(np.asarray(res.diverged))
    scale = np.linalg.norm(fwd)
    assert scale > 1e-6  # a real gradient is compared
    ev = problem.programs.evaluate
    fd = []
    for n in names:
        base = np.asarray(theta[n])
        for idx in np.ndindex(base.shape or ()):
            e = np.zeros_like(base)
            e[idx] = FD_STEP
            cp = float(ev({**theta, n: jnp.asarray(base + e)}, eta0, plants).cost.mean())
            cm = float(ev({**theta, n: jnp.asarray(base - e)}, eta0, plants).cost.mean())
            fd.append((cp - cm) / (2 * FD_STEP))
    np.testing.assert_allclose(fwd, np.asarray(fd), rtol=FD_RTOL, atol=FD_ATOL * scale)
    return res


@pytest.mark.slow
def test_realistic_problem_gradient():
    """The problem the vehicle tuning solves, in one program: 25 unknowns (K_d, K_v, lambda,
    delta per axis, alpha shared); two members, each on its own perturbed plant; 50 Hz noisy
    sampled pose; a Gauss-Markov current (noise and current fixed by each member's key, so the
    cost is a smooth function of the gains); ODIN's thrusters with lag and a hard clip far below
    what the region force commands at the start (most thrusters at their limit).

    With the clip the cost is piecewise smooth in the gains: where a thruster enters or leaves
    its limit at a step, a difference would straddle two pieces. FD_STEP (1e-5 in the logits)
    moves the switching instants by far less than a step here, so every difference stays inside
    one piece; the allocation is a table product with rounding of ~eps |f| (no solve noise that
    would need a larger step)."""
    from auvjax import actuators, closed_loop
    from tuning import sampling

    problem, _ = _realistic_problem(
        {
            "sensing.position_std": 0.02,
            "sensing.attitude_std": 0.005,
            "sensing.period": 2,
            "current.velocity": [0.2, -0.1, 0.0],
            "current.drift_std": [0.05, 0.05, 0.01],
            "current.time_constant": 5.0,
            "actuators.thrusters": "odin",
            "actuators.saturation": "clip",
            "actuators.thrust_max": 60.0,
            "actuators.lag": True,
        },
        params_per_axis="k_d k_v lam delta",
    )
    assert problem.space.size == 25
    theta = tuning.initial_theta(problem)
    rng = np.random.default_rng(4)
    theta = {k: v + jnp.asarray(rng.uniform(-0.3, 0.3, np.shape(v))) for k, v in theta.items()}
    eta0 = jnp.asarray([POSES["generic"], TARGET + np.array([-2.0, 2.5, -1.0, -0.2, 0.1, 0.3])])
    plants = sampling.perturbed_vehicles(
        sampling.stream(2, "train_models"), 2, problem.system.plant, tuning.Tuning().perturb
    )
    assert float(plants.mass[0]) != float(plants.mass[1])
    # the thrust commanded at t = 0 (at rest, eps = 0): the ideal loop's force, allocated
    sys = params.apply(problem.space, theta, problem.system)
    ideal = closed_loop.make_system(sys.plant, sys.ctrl, sys.model)
    for e in eta0:
        tau0 = rollout_first_sample(ideal, closed_loop.initial_state(ideal, e))
        f0 = np.asarray(actuators.commanded_thrust(sys.actuator, jnp.asarray(tau0)[:, None]))
        # a thrust on its limit thrust_max = 60 N: the limit itself, to a few ulp of rescaling
        assert np.isclose(np.abs(f0[:, 0]), 60.0, rtol=1e-12).sum() >= 4, f0
    _check_forward_against_differences(problem, theta, eta0, plants)


def rollout_first_sample(system, x0):
    """The first stored sample of a one-step rollout: its body force tau(0) (6,)."""
    import auvjax as A

    traj, _ = A.rollout(system, x0, 0.01, 1)
    return np.asarray(traj.tau)[0]
