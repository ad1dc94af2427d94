"""The thruster path (saturation, allocation, lag): the allocation's table of least-squares
shares against an independent pseudo-inverse and against the per-member solve it replaces, and
gradients through the path (forward = reverse = central differences, float64), saturated
cases included. A whole rollout's derivatives through this path (thrusters saturating, tanh
limits, lag; the checkpointed form for gradients) are checked in tests/test_gradient_form.py."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import actuators

#: Damping of the least-squares share, relative (float64): sqrt(eps).
REL_DAMPING = float(np.finfo(np.float64).eps) ** actuators.REDISTRIBUTE_DAMPING_POWER
#: The per-member LU solve rounds its damped 6x6 system: where the free thrusters span fewer
#: than six axes its condition number is about 1 / REL_DAMPING, so its share carries errors up
#: to ~eps |tau| / REL_DAMPING (the table, computed once in float64, has no such term).
SOLVE_NOISE = 50 * float(np.finfo(np.float64).eps) / REL_DAMPING
#: Central differences of the thruster path. The allocation is piecewise linear in tau, the
#: table path's output a matrix-vector product (rounding ~eps |f|, 1e-14 N here): a step of
#: 1e-3 N keeps the rounding term at ~1e-11 relative and stays inside one piece (asserted:
#: the same thrusters saturate at both ends). The per-member solve's noise (SOLVE_NOISE
#: |tau|, ~1e-5 N at these forces) would have needed steps of newtons, across pieces.
FD_STEP = 1e-3
GRAD_RTOL, GRAD_ATOL = 1e-7, 1e-9


@pytest.fixture(scope="module")
def odin():
    return actuators.load_thrusters("odin")


def _free_sets(n, rng, count):
    """Subset indices (bit k set: thruster k fixed), the empty and the full set among them."""
    return [0, 2**n - 1, *rng.integers(1, 2**n - 1, count)]


def test_subset_table_is_the_pseudo_inverse_of_the_free_columns(odin):
    """Every table entry is the least-squares, minimum-norm share among the free thrusters:
    numpy's pseudo-inverse of the free columns (fixed ones zeroed), to the damping's bias."""
    b = np.asarray(odin.b)
    table = np.asarray(odin.subset_proj)
    assert table.shape == (8, 6, 256)
    rng = np.random.default_rng(0)
    for s in _free_sets(8, rng, 40):
        free = ((s >> np.arange(8)) & 1) == 0
        want = np.linalg.pinv(b * free, rcond=1e-10)
        # the table's damping biases it by ~REL_DAMPING (1.5e-8) times the entries' size and the
        # free set's conditioning (up to ~1e2): 1e-6
        np.testing.assert_allclose(table[:, :, s], want, atol=1e-6)
        assert np.all(table[~free, :, s] == 0.0)


def test_table_allocation_equals_the_per_member_solve(odin):
    """The allocation with the table equals the one that solves each member's damped system
    (what every pass did before the table), to that solve's rounding, over forces from
    unsaturated to every thruster saturated."""
    solve = dataclasses.replace(odin, subset_proj=None)
    rng = np.random.default_rng(1)
    for scale in (50.0, 300.0, 1500.0, 1e5):
        tau = jnp.asarray(rng.normal(size=(6, 256)) * scale)
        got = np.asarray(jax.jit(actuators.allocate)(odin, tau))
        want = np.asarray(jax.jit(actuators.allocate)(solve, tau))
        atol = SOLVE_NOISE * np.max(np.abs(np.asarray(tau)), axis=0)
        excess = np.abs(got - want) - atol - 1e-12
        assert np.all(excess <= 0), (scale, float(np.max(excess)))
        assert np.all(np.abs(got) <= 150.0)


def test_reachable_forces_are_reproduced(odin):
    """B f = tau for forces the thrusters can produce (tau = B f_true, f_true within the
    limits, many at them), also where the pseudo-inverse alone exceeds a limit: exactly when it
    does not, to the damping's bias when it redistributes."""
    rng = np.random.default_rng(2)
    f_true = np.clip(rng.uniform(-150.0, 150.0, (8, 2000)) * 1.3, -150.0, 150.0)
    tau = np.asarray(odin.b) @ f_true
    f = np.asarray(jax.jit(actuators.allocate)(odin, jnp.asarray(tau)))
    beyond = np.max(np.abs(np.asarray(odin.b_pinv) @ tau), axis=0) > 150.0
    assert 0.3 < beyond.mean() < 0.9  # both cases are exercised
    err = np.max(np.abs(np.asarray(odin.b) @ f - tau), axis=0)
    # B B^+ tau in float64: eps (2.2e-16) times |tau| ~ 1e3 and cond(B) ~ 10: ~1e-12, 1e-10
    assert np.all(err[~beyond] < 1e-10)
    assert np.all(err[beyond] < 1e3 * REL_DAMPING * np.max(np.abs(tau), axis=0)[beyond])
    assert np.all(np.abs(f) <= 150.0)


def test_large_layout_solves_per_member():
    """Above MAX_TABLE_THRUSTERS the layout has no table and the allocation solves each
    member's system; the limits still hold."""
    n = actuators.MAX_TABLE_THRUSTERS + 1
    rng = np.random.default_rng(3)
    pos = rng.uniform(-0.5, 0.5, (n, 3))
    dirs = rng.normal(size=(n, 3))
    thr = actuators.make_thrusters(pos, dirs, 100.0)
    assert thr.subset_proj is None
    tau = jnp.asarray(rng.normal(size=(6, 16)) * 300.0)
    f = np.asarray(jax.jit(actuators.allocate)(thr, tau))
    assert np.all(np.isfinite(f)) and np.all(np.abs(f) <= 100.0)


# ---- gradients through saturation, allocation and lag ------------------------------------------

#: A command at which the pseudo-inverse exceeds the limits of some thrusters (the allocation
#: redistributes) and the per-axis tanh saturation is active; none exactly at a limit.
TAU_CMD = np.array([520.0, -180.0, 350.0, 45.0, -30.0, 90.0])
#: A lag state inside the limits except thruster 2 (above: clipped, it passes no derivative).
THRUST = np.array([-40.0, 60.0, 170.0, -120.0, 10.0, 90.0, -75.0, 140.0])


def _path(odin, saturation="tanh", tau_max=600.0):
    act = actuators.make_actuator(saturation, tau_max, odin, lag=True)

    def g(x):
        tau, thrust_dot = actuators.apply(act, x[:6], x[6:])
        return jnp.concatenate([tau, thrust_dot])

    return act, g


def _central_difference(g, x, h):
    cols = [(g(x.at[j].add(h)) - g(x.at[j].add(-h))) / (2 * h) for j in range(x.shape[0])]
    return jnp.stack(cols, axis=1)


@pytest.mark.slow
def test_gradients_through_the_thruster_path_agree(odin):
    """d(tau, thrust') / d(tau_cmd, thrust) at a generic point with redistribution: forward
    mode = reverse mode = central differences, per component."""
    act, g = _path(odin)
    x = jnp.asarray(np.concatenate([TAU_CMD, THRUST]))
    f_cmd = lambda t: actuators.commanded_thrust(act, t)  # noqa: E731
    # the point under test: the allocation redistributes, and the same thrusters saturate at
    # both ends of the difference step (one piece of the piecewise-linear allocation)
    assert np.max(np.abs(odin.b_pinv @ actuators.saturate(act, x[:6]))) > 150.0
    ends = [np.abs(np.asarray(f_cmd(x[:6] + s * FD_STEP))) >= 150.0 for s in (-1, 1)]
    assert np.array_equal(*ends) and ends[0].any() and not ends[0].all()
    fwd = jax.jit(jax.jacfwd(g))(x)
    rev = jax.jit(jax.jacrev(g))(x)
    fd = _central_difference(jax.jit(g), x, FD_STEP)
    assert np.all(np.isfinite(fwd)) and np.all(np.isfinite(rev))
    # one Jacobian of a few matrix products, in two orders: a few eps times |B| |B^+|: 1e-12
    np.testing.assert_allclose(fwd, rev, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fwd, fd, rtol=GRAD_RTOL, atol=GRAD_ATOL)
    # the clipped lag state of thruster 2 passes nothing to the force; the others do
    d_tau_d_thrust = np.asarray(fwd[:6, 6:])
    assert np.all(d_tau_d_thrust[:, 2] == 0.0)
    # the slope of a linear map is B itself, to a few ulp (allclose's default rtol 1e-7)
    np.testing.assert_allclose(np.delete(d_tau_d_thrust, 2, 1), np.delete(odin.b, 2, 1))


@pytest.mark.slow
@pytest.mark.parametrize("saturation", ["clip", "tanh"])
def test_gradient_with_every_thruster_saturated_is_finite(odin, saturation):
    """Far beyond the thrusters' capability every thruster ends at a limit: the derivative of
    the force with respect to the command is finite (no NaN through the fixed thrusters, the
    skipped passes or the clips) and zero, because the force no longer responds to the command:
    there is nothing left to tune there. The lag state beyond its limits passes nothing
    either."""
    act, g = _path(odin, saturation, 1e5)
    tau_cmd = jnp.asarray([4e4, -3e4, 5e4, 2e4, -2e4, 3e4])
    f = np.asarray(actuators.commanded_thrust(act, tau_cmd))
    # clipped to the limit: exact up to allclose's default rtol 1e-7
    np.testing.assert_allclose(np.abs(f), 150.0)  # the case under test
    x = jnp.concatenate([tau_cmd, jnp.full(8, 400.0)])
    for jac in (jax.jacfwd(g), jax.jacrev(g)):
        j = np.asarray(jax.jit(jac)(x))
        assert np.all(np.isfinite(j))
        # exact zeros through the clips; the lag's -1 / t_lag to a few ulp (rtol 1e-7)
        np.testing.assert_array_equal(j[:6], 0.0)  # the force responds to nothing
        np.testing.assert_array_equal(j[6:, :6], 0.0)  # the thrust commands are pinned
        np.testing.assert_allclose(j[6:, 6:], -np.diag(1.0 / np.asarray(odin.t_lag)))


def test_tanh_saturation_keeps_a_useful_gradient(odin):
    """With per-axis tanh limits inside what the thrusters can always produce, the thrusters
    never saturate and the force's derivative along every axis is the tanh slope: positive,
    also several limits deep into saturation (where the clip's is zero)."""
    tau_max = np.array([100.0, 100.0, 150.0, 30.0, 30.0, 60.0])
    # the box of saturated commands maps within the thruster limits
    assert np.max(np.abs(np.asarray(odin.b_pinv)) @ tau_max) < 150.0
    act = actuators.make_actuator("tanh", tau_max, odin)
    for depth in (0.3, 1.0, 5.0):
        tau_cmd = jnp.asarray(depth * tau_max * np.array([1, -1, 1, -1, 1, 1]))
        jac = np.asarray(jax.jacfwd(lambda t: actuators.apply(act, t)[0])(tau_cmd))
        slope = 1.0 / np.cosh(depth) ** 2
        # tanh's slope in float64 through B B^+ (= I to eps cond(B) ~ 1e-15): 1e-12
        np.testing.assert_allclose(jac, np.diag(np.full(6, slope)), atol=1e-12)
        assert np.all(np.diag(jac) > 0)
    clip = actuators.make_actuator("clip", tau_max, odin)
    jac = jax.jacfwd(lambda t: actuators.apply(clip, t)[0])(jnp.asarray(5.0 * tau_max))
    np.testing.assert_array_equal(jac, 0.0)


@pytest.mark.parametrize("scale", [1.0, 3.0])
def test_float32_allocation_under_heavy_saturation(scale):
    """float32 against float64 where 38 % (scale 1) and 84 % (scale 3) of the thrusts end at a
    limit, over 20,000 random forces of size ``scale`` f_max per axis:

    - every limit holds exactly in float32 (the final clip);
    - where float64 reaches tau (B f = tau), float32 does too, to 1e-6 of |tau| (~10 eps32
      times the layout's condition);
    - where both end with the same thrusters at a limit, the thrusts agree to 1 % of f_max: the
      float32 table is damped by sqrt(eps32) = 3.5e-4 (float64: 1.5e-8), and a free set that
      spans its axes weakly amplifies that bias (0.64 % the largest seen);
    - the redistribution is discontinuous where a thruster lands on its limit within rounding,
      so float32 may fix another thruster first and end on another valid allocation: fewer than
      1 % of the forces do."""
    t64 = actuators.load_thrusters("odin", jnp.float64)
    t32 = actuators.load_thrusters("odin", jnp.float32)
    f_max = float(np.max(np.asarray(t64.f_max)))
    tau = np.random.default_rng(0).normal(size=(6, 20000)) * f_max * scale
    alloc = jax.jit(actuators.allocate)
    f64 = np.asarray(alloc(t64, jnp.asarray(tau)))
    f32_raw = np.asarray(alloc(t32, jnp.asarray(tau, jnp.float32)))
    f32 = f32_raw.astype(np.float64)
    lo32, hi32 = np.asarray(t32.f_min)[:, None], np.asarray(t32.f_max)[:, None]
    assert np.all(f32_raw <= hi32) and np.all(f32_raw >= lo32)
    # on a limit to float32's rounding (eps32 1.2e-7, a few ulp): 1e-6; reproduced to the
    # damping's bias REL_DAMPING (1.5e-8) of |tau| in float64: 1e-9
    at64 = np.isclose(np.abs(f64), f_max, rtol=1e-6)
    at32 = np.isclose(np.abs(f32), f_max, rtol=1e-6)
    assert at64.mean() > 0.3
    b = np.asarray(t64.b)
    size = np.abs(tau).max(axis=0)
    reach = np.abs(b @ f64 - tau).max(axis=0) <= 1e-9 * size
    assert reach.sum() >= 10
    np.testing.assert_array_less(np.abs(b @ f32 - tau).max(axis=0)[reach], 1e-6 * size[reach])
    same = np.all(at64 == at32, axis=0)
    assert np.abs(f32 - f64).max(axis=0)[same].max() <= 0.01 * f_max
    assert same.mean() > 0.99
