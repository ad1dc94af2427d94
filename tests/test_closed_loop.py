"""The closed loop against scipy's DOP853 on the independent NumPy right-hand side, and RK4's
measured convergence order (float64)."""

import dataclasses

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import auvjax as A
from auvjax import reference

SOLVE_IVP_TOL = 2e-5  # max |eta_rk4 - eta_dop853| over 60 s, every pose component
ORDER_TOL = 0.3
PAPER_ORDER_MIN = 3.3
PAPER_ETA0 = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])


def _rk4_eta(system, eta0, dt, t_final, save_every):
    x0 = A.initial_state(system, eta0)
    n = round(t_final / dt)
    fn = jax.jit(
        lambda s, x: A.rollout(s, x, dt, n, save_every=save_every)[0].eta,
    )
    return np.asarray(fn(system, x0))


def _dop853(c, eta0, t_eval, t_final, law="passive", inner="printed"):
    p = reference.odin_params()
    x0 = np.concatenate([eta0, np.zeros(6), -c["k_filt"] * (eta0 - c["eta_d"])])
    sol = solve_ivp(
        lambda t, x: reference.closed_loop_rhs(p, c, x, law, inner),
        (0.0, t_final),
        x0,
        method="DOP853",
        rtol=1e-10,
        atol=1e-12,
        t_eval=t_eval,
    )
    assert sol.success
    return sol.y[:6].T


@pytest.mark.slow
def test_paper_scenario_matches_dop853():
    system = A.make_system(A.odin(), A.paper_controller("passive", "printed"))
    eta = _rk4_eta(system, PAPER_ETA0, 0.01, 60.0, save_every=10)
    t = np.linspace(0.0, 60.0, eta.shape[0])
    ref = _dop853(reference.paper_controller(), PAPER_ETA0, t, 60.0)
    err = np.abs(eta - ref).max(axis=0)
    assert np.all(err < SOLVE_IVP_TOL), err


def _order(system, eta0, ref_final, dts, t_final):
    errs = []
    for dt in dts:
        eta = _rk4_eta(system, eta0, dt, t_final, save_every=round(t_final / dt))
        errs.append(np.abs(eta[-1] - ref_final).max())
    errs = np.array(errs)
    return np.log2(errs[:-1] / errs[1:]), errs


@pytest.mark.slow
def test_rk4_order_on_smooth_closed_loop():
    # No regions: the tanh feedback alone is smooth, so RK4 shows its full order.
    ctrl = dataclasses.replace(A.paper_controller(), regions=())
    system = A.make_system(A.odin(), ctrl)
    c = dict(reference.paper_controller(), k1=0.0, k2=0.0)
    t_final = 10.0
    ref = _dop853(c, PAPER_ETA0, [t_final], t_final)[-1]
    orders, errs = _order(system, PAPER_ETA0, ref, [0.08, 0.04, 0.02], t_final)
    assert np.all(np.abs(orders - 4.0) < ORDER_TOL), (errs, orders)


@pytest.mark.slow
def test_rk4_order_on_paper_scenario():
    system = A.make_system(A.odin(), A.paper_controller())
    t_final = 10.0
    ref = _dop853(reference.paper_controller(), PAPER_ETA0, [t_final], t_final)[-1]
    orders, errs = _order(system, PAPER_ETA0, ref, [0.04, 0.02, 0.01], t_final)
    assert np.all(orders >= PAPER_ORDER_MIN), (errs, orders)
