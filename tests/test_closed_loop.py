"""The closed loop against scipy's DOP853 on the independent NumPy right-hand side, and the
measured convergence orders of RK4 and explicit Euler (float64)."""

import dataclasses
import functools

import jax
import numpy as np
import pytest
import reference
from reference_solutions import dop853

import auvjax as A

SOLVE_IVP_TOL = 2e-5  # max |eta_rk4 - eta_dop853| over 60 s, every pose component
# (RK4's global error C dt^p at dt = 0.01 (REMUS 0.002), p >= 3.3 with the regions' kinks:
# 1e-7 to 1e-6 of the metre-sized pose times C; DOP853 at rtol 1e-10 adds nothing; seen 5.6e-6)
# The measured order differs from 4 by the next term of RK4's error expansion, O(dt) relative
# at dt = 0.02 to 0.08: 0.3.
ORDER_TOL = 0.3
# The region forces' kinks (non-smooth at the sphere's surface) cost RK4 some of its order.
PAPER_ORDER_MIN = 3.3
PAPER_ETA0 = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])


def _rk4_eta(system, eta0, dt, t_final, save_every):
    x0 = A.initial_state(system, eta0)
    n = round(t_final / dt)
    fn = jax.jit(
        lambda s, x: A.rollout(s, x, dt, n, sim=A.Sim(save_every=save_every))[0].eta,
    )
    return np.asarray(fn(system, x0))


@pytest.mark.slow
def test_paper_scenario_matches_dop853():
    system = A.make_system(A.odin(), A.paper_controller("passive", "printed"))
    eta = _rk4_eta(system, PAPER_ETA0, 0.01, 60.0, save_every=10)
    t = np.linspace(0.0, 60.0, eta.shape[0])
    ref = dop853(PAPER_ETA0, t, 60.0)
    err = np.abs(eta - ref).max(axis=0)
    assert np.all(err < SOLVE_IVP_TOL), err


@functools.partial(jax.jit, static_argnames="method")
def _final_eta(system, x0, dt, n, method="rk4"):
    """eta after n steps of dt of the fixed-step ``method``: dt and n are traced, so every step
    size of an order sweep runs the same compiled program."""
    step = getattr(A.integrators, method)

    def body(_, x):
        return step(lambda y: A.closed_loop.rhs(system, y)[0], x, dt)

    return jax.lax.fori_loop(0, n, body, x0).eta


def _order(system, eta0, ref_final, dts, t_final, method="rk4"):
    x0 = A.initial_state(system, eta0)
    errs = np.array(
        [
            np.abs(_final_eta(system, x0, dt, round(t_final / dt), method) - ref_final).max()
            for dt in dts
        ]
    )
    return np.log2(errs[:-1] / errs[1:]), errs


def _smooth_order(dts, t_final, method):
    """(orders, errors) of ``method`` on the paper loop without regions (smooth: the tanh
    feedback alone) from PAPER_ETA0, against DOP853 on the NumPy reference at t_final."""
    system = A.make_system(A.odin(), dataclasses.replace(A.paper_controller(), regions=()))
    c = dict(reference.paper_controller(), k1=0.0, k2=0.0)
    ref = dop853(PAPER_ETA0, [t_final], t_final, c)[-1]
    return _order(system, PAPER_ETA0, ref, dts, t_final, method)


@pytest.mark.slow
def test_rk4_order_on_smooth_closed_loop():
    # No regions: the tanh feedback alone is smooth, so RK4 shows its full order.
    orders, errs = _smooth_order([0.08, 0.04, 0.02], 10.0, "rk4")
    assert np.all(np.abs(orders - 4.0) < ORDER_TOL), (errs, orders)


@pytest.mark.slow
def test_euler_order_on_smooth_closed_loop():
    # Explicit Euler, order 1, on the smooth loop (no regions), over 1 s at dt = 4, 2, 1 ms (over
    # longer runs the error's components start to cancel and the measured order wanders: 1.37
    # at 5 s). It differs from 1 by the next term of the error expansion, O(dt) relative: 0.08
    # and 0.04 measured, against the tolerance 0.3 that a step of the wrong size far exceeds.
    orders, errs = _smooth_order([0.004, 0.002, 0.001], 1.0, "euler")
    assert np.all(np.abs(orders - 1.0) < ORDER_TOL), (errs, orders)


@pytest.mark.slow
def test_rk4_order_on_paper_scenario():
    system = A.make_system(A.odin(), A.paper_controller())
    t_final = 10.0
    ref = dop853(PAPER_ETA0, [t_final], t_final)[-1]
    orders, errs = _order(system, PAPER_ETA0, ref, [0.04, 0.02, 0.01], t_final)
    assert np.all(orders >= PAPER_ORDER_MIN), (errs, orders)


@pytest.mark.slow
def test_remus_under_the_paper_controller_matches_dop853(remus_params):
    """REMUS 100 in a closed loop: the paper's controller (its gains, regions and target) on the
    REMUS plant, from a start 0.8 m and 0.35 rad off the target (inside the spheres: the region
    force, far too strong for a 30 kg vehicle, is zero), RK4 against DOP853 on the reference
    over 30 s, and it reaches the target. dt = 0.002: the paper's K_d = 300 on REMUS's roll
    inertia (0.25 kg m^2 with added mass) is a 35 rad/s mode, too fast for dt = 0.01 to meet
    the tolerance (its roll error is 5e-4 rad)."""
    system = A.make_system(A.preset("remus100"), A.paper_controller())
    t_final = 30.0
    eta0 = reference.paper_controller()["eta_d"] + np.array([0.5, -0.3, 0.4, 0.2, -0.15, 0.25])
    eta = _rk4_eta(system, eta0, 0.002, t_final, save_every=50)
    t = np.linspace(0.0, t_final, eta.shape[0])
    ref = dop853(eta0, t, t_final, p=remus_params)
    err = np.abs(eta - ref).max(axis=0)
    assert np.all(err < SOLVE_IVP_TOL), err
    final = np.linalg.norm(eta[-1, :3] - reference.paper_controller()["eta_d"][:3])
    assert final < 0.1, final  # within the settling ball after 30 s
