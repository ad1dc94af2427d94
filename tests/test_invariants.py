"""Physical invariants: nu^T C(nu) nu = 0, M symmetric positive definite, and kinetic energy
conserved by RK4 (error shrinking as dt^4) with no drag, no control and neutral restoring forces."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import dynamics, integrators, kinematics, vehicle

# The measured order differs from its limit by the next term of RK4's error expansion, O(h)
# relative at h = lam dt = 0.04 to 0.16: 0.3.
ORDER_TOL = 0.3
#: The energy test's steps in units of the vehicle's fastest time constant 1 / lam (lam: the
#: largest |eigenvalue| of d nu' / d nu at the start, the rate of the torque-free motion), over
#: HORIZON / lam seconds: every preset is integrated at the same dimensionless step lam dt, so
#: that one bound holds for the slow ODIN and REMUS and the fast BlueROV2 alike.
STEPS = (0.16, 0.08, 0.04)
HORIZON = 20.0
#: RK4 on the oscillator y' = i lam y keeps |R(i h)|^2 = 1 - h^6 / 72 + O(h^8) per step
#: (h = lam dt), so after HORIZON / h steps the relative energy error is HORIZON h^5 / 72. The
#: rigid body's rates change along its torque-free motion (lam is their value at the start):
#: measured 0.26 (ODIN) to 2.5 (BlueROV2) times that; the bound allows this factor.
ENERGY_FACTOR = 10.0


@pytest.fixture(scope="module", params=vehicle.preset_names())
def veh(request):
    return vehicle.preset(request.param)


def test_coriolis_does_no_work(veh):
    rng = np.random.default_rng(1)
    m = dynamics.mass_matrix(veh)
    for nu in rng.uniform(-3, 3, (100, 6)):
        nu = jnp.asarray(nu)
        for inertia in (m, dynamics.rigid_body_mass(veh), veh.m_a):
            c = dynamics.coriolis(inertia, nu)
            scale = float(jnp.abs(c).max() * jnp.abs(nu).max() ** 2) + 1.0
            # exactly 0 in exact arithmetic: float64 round-off eps (2.2e-16) times the terms'
            # size |C| |nu|^2 and their count (36 products, and C's own products): 1e-13 scale
            assert abs(float(nu @ c @ nu)) <= 1e-13 * scale
            # C + C^T cancels entries of size |C|: eps |C| per entry, with the same margin
            np.testing.assert_allclose(c + c.T, 0.0, atol=1e-12 * scale)


def test_mass_matrix_symmetric_positive_definite(veh):
    m = np.asarray(dynamics.mass_matrix(veh))
    # bit-identical: M is assembled symmetric, entry by entry from the same operands
    np.testing.assert_array_equal(m, m.T)
    assert np.linalg.eigvalsh(m).min() > 0


def _neutral_undamped(veh):
    """The same inertia with no drag, W = B and r_B = r_G: g(eta) = 0 and nothing dissipates."""
    return dataclasses.replace(
        veh,
        d_lin=jnp.zeros(6),
        d_quad=jnp.zeros(6),
        volume=veh.mass / veh.rho,
        r_b=veh.r_g,
    )


#: The energy test's initial velocity, m/s and rad/s.
NU0 = jnp.array([0.6, -0.3, 0.2, 0.5, -0.4, 0.7])


def _energy_error(veh, dt, t_final):
    m = dynamics.mass_matrix(veh)
    terms = dynamics.inertia_terms(veh)

    def f(x):
        eta, nu = x
        return kinematics.eta_dot(eta, nu), dynamics.nu_dot(veh, eta, nu, jnp.zeros(6), terms=terms)

    x0 = (jnp.zeros(6), NU0)
    n = round(t_final / dt)
    xf, _ = jax.lax.scan(lambda x, _: (integrators.rk4(f, x, dt), None), x0, length=n)
    ke = lambda nu: 0.5 * nu @ m @ nu  # noqa: E731
    # W = B and r_B = r_G make g = 0: round-off of W - B with volume = mass / rho, eps W
    # ~ 3e-13 for ODIN's ~1.2 kN (moments: times |r_G| < 1 m): 1e-12
    assert float(jnp.abs(dynamics.restoring(veh, xf[0])).max()) < 1e-12
    return abs(float(ke(xf[1]) - ke(x0[1]))) / float(ke(x0[1]))


def _fastest_rate(veh, nu0) -> float:
    """The largest |eigenvalue| of d nu' / d nu at ``nu0`` (no force, level pose), 1/s."""
    terms = dynamics.inertia_terms(veh)
    zero = jnp.zeros(6)
    jac = jax.jacfwd(lambda nu: dynamics.nu_dot(veh, zero, nu, zero, terms=terms))(nu0)
    return float(np.abs(np.linalg.eigvals(np.asarray(jac))).max())


def test_kinetic_energy_conserved_with_fourth_order_error(veh):
    neutral = _neutral_undamped(veh)
    lam = _fastest_rate(neutral, NU0)
    errs = np.array([_energy_error(neutral, h / lam, HORIZON / lam) for h in STEPS])
    bound = ENERGY_FACTOR * HORIZON * np.array(STEPS) ** 5 / 72.0
    assert np.all(errs <= bound), (lam, errs, bound)
    orders = np.log2(errs[:-1] / errs[1:])
    # At least fourth order. Measured: ~5.0 for every preset (the energy error's dt^4 drift
    # term averages out over the torque-free motion, as on the oscillator), so the bound is
    # one-sided.
    assert np.all(orders > 4.0 - ORDER_TOL), (errs, orders)
