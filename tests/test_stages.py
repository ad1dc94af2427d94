"""Each stage of the JAX model against the independent plain-NumPy reference (float64).

Acceptance: J, M, C, D, g, nu' agree on >= 100 random states to 1e-12 relative; and the JAX code
reproduces the shared test vectors to 1e-9 relative.
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

from auvjax import controller, dynamics, kinematics, lyapunov, regions, vehicle

N_STATES = 128
# the float64 bound of _close below (~1e-14), with a factor of 100 for the longer stages
STAGE_RTOL = 1e-12
# An independent float64 implementation, stored to 17 digits: eps times each stage's condition
# (M^-1, cond(M) ~ 1e2; gains up to 400): ~1e-12, to 1e-9 for terms grouped differently.
VECTOR_RTOL = 1e-9
VECTOR_ATOL = 1e-9
VECTORS = Path(__file__).resolve().parent / "data" / "odin_paper_vectors.json"


#: Gains that are not 1 and differ per axis (alpha is one scalar in the package and in the paper),
#: so that dropping any one of them from the controller, the filter or V changes the result. At
#: the ``states`` below every |Lambda eb| and |Delta eps| has per-axis median 0.5-1.2: away from
#: both the saturation and the linear part of tanh (checked by ``test_per_axis_gains_bite``).
PER_AXIS_GAINS = dict(
    k_d=[250.0, 320.0, 180.0, 60.0, 45.0, 75.0],
    k_v=[380.0, 290.0, 440.0, 35.0, 55.0, 40.0],
    lam=[0.11, 0.16, 0.13, 1.3, 0.8, 1.7],
    delta=[0.35, 0.25, 0.4, 0.6, 0.45, 0.7],
    k_filt=[0.3, 0.45, 0.2, 0.7, 1.4, 1.15],
    alpha=0.83,
    k_nu=[90.0, 120.0, 70.0, 15.0, 25.0, 10.0],
)
#: The paper's gains (Lambda = Delta = K_filt = 1, as ``paper_controller`` on both sides), and
#: the table above, built on both sides from the same numbers.
GAIN_SETS = {"paper": None, "per_axis": PER_AXIS_GAINS}


def _controllers(gains, law, inner):
    """(the package's controller, the reference's dict): the paper's, with ``gains`` (a table
    like PER_AXIS_GAINS, or None: the paper's own) put in on both sides."""
    ctrl = controller.paper_controller(law=law, inner=inner)
    c = reference.paper_controller()
    if gains is None:
        return ctrl, c
    ctrl = dataclasses.replace(ctrl, gains=controller.make_gains(**gains))
    return ctrl, {**c, **{k: np.asarray(v, dtype=float) for k, v in gains.items()}}


# Float64 rounding bound: each entry is a few dozen float64 operations (each within a few ulp,
# 2.2e-16 relative) on terms no larger than about the vector's largest entry, hence ~1e-14 of it.
def _close(actual, desired, rtol=STAGE_RTOL):
    desired = np.asarray(desired)
    scale = max(float(np.max(np.abs(desired))), 1.0)
    np.testing.assert_allclose(np.asarray(actual), desired, rtol=rtol, atol=rtol * scale)


@pytest.fixture(scope="module")
def states():
    rng = np.random.default_rng(20261214)
    eta = np.concatenate(
        [rng.uniform(-10, 10, (N_STATES, 3)), rng.uniform(-1.4, 1.4, (N_STATES, 3))], axis=1
    )
    nu = rng.uniform(-2, 2, (N_STATES, 6))
    zf = rng.uniform(-3, 3, (N_STATES, 6))
    tau = rng.uniform(-500, 500, (N_STATES, 6))
    return eta, nu, zf, tau


@pytest.fixture(scope="module", params=["odin", "remus100"])
def pair(request, remus_params):
    """(the package's vehicle, the reference's parameters) of each preset: ODIN from the paper's
    numbers, REMUS 100 from its preset file (any parameter set goes through both)."""
    if request.param == "odin":
        return vehicle.odin(), reference.odin_params()
    return vehicle.preset("remus100"), remus_params


def test_vehicle_parameters_match_reference(pair):
    veh, p = pair
    for jax_val, key in [
        (veh.mass, "mass"),
        (veh.r_g, "r_g"),
        (veh.r_b, "r_b"),
        (veh.i_g, "i_g"),
        (veh.m_a, "m_a"),
        (veh.d_lin, "d_lin"),
        (veh.d_quad, "d_quad"),
        (veh.volume, "volume"),
        (veh.weight, "W"),
        (veh.buoyancy, "B"),
    ]:
        _close(jax_val, p[key])


@pytest.mark.parametrize(
    "name, jax_fn, ref_fn",
    [
        ("J", lambda v, e, n, t: kinematics.jacobian(e), lambda p, e, n, t: reference.jacobian(e)),
        (
            "M",
            lambda v, e, n, t: dynamics.mass_matrix(v),
            lambda p, e, n, t: reference.mass_matrix(p),
        ),
        (
            "C",
            lambda v, e, n, t: (
                dynamics.coriolis(dynamics.rigid_body_mass(v), n) + dynamics.coriolis(v.m_a, n)
            ),
            lambda p, e, n, t: reference.coriolis(p, n),
        ),
        (
            "C_nu",
            lambda v, e, n, t: jnp.stack(dynamics.coriolis_force(dynamics.mass_matrix(v), n)),
            lambda p, e, n, t: reference.coriolis(p, n) @ n,
        ),
        (
            "D",
            lambda v, e, n, t: dynamics.damping(v, n),
            lambda p, e, n, t: reference.damping(p, n),
        ),
        (
            "D_nu",
            lambda v, e, n, t: dynamics.damping_force(v, n),
            lambda p, e, n, t: reference.damping(p, n) @ n,
        ),
        (
            "g",
            lambda v, e, n, t: dynamics.restoring(v, e),
            lambda p, e, n, t: reference.restoring(p, e),
        ),
        (
            "eta_dot",
            lambda v, e, n, t: kinematics.eta_dot(e, n),
            lambda p, e, n, t: reference.jacobian(e) @ n,
        ),
        (
            "nu_dot",
            lambda v, e, n, t: dynamics.nu_dot(v, e, n, t),
            lambda p, e, n, t: reference.nu_dot(p, e, n, t),
        ),
    ],
)
def test_stage_matches_reference(pair, states, name, jax_fn, ref_fn):
    veh, p = pair
    eta, nu, _, tau = states
    got = jax.jit(jax.vmap(lambda e, n, t: jax_fn(veh, e, n, t)))(eta, nu, tau)
    for i in range(N_STATES):
        _close(got[i], ref_fn(p, eta[i], nu[i], tau[i]))


def test_per_axis_gains_bite(states):
    """The table's gains are none of them 1, differ per axis, and put every tanh argument of the
    reference comparison in its bent part (per-axis median of |Lambda eb|, |Delta eps| in
    0.3-2), so that the comparison sees each gain."""
    g = PER_AXIS_GAINS
    for key, val in g.items():
        val = np.atleast_1d(val)
        assert np.all(val != 1.0) and len(set(val.tolist())) == val.size, key
    eta, _, zf, _ = states
    eb = eta - reference.paper_controller()["eta_d"]
    eps = zf + np.asarray(g["k_filt"]) * eb
    for arg in (np.asarray(g["lam"]) * eb, np.asarray(g["delta"]) * eps):
        median = np.median(np.abs(arg), axis=0)
        assert np.all((median > 0.3) & (median < 2.0)), median


@jax.jit
def _control_and_lyapunov(veh, ctrl, eta, nu, zf):
    """(tau, zf', V) of the package over a batch of states (N, 6). The vehicle and controller are
    arguments, not constants: the gain sets of one law and vehicle share one compilation."""

    def one(e, n, z):
        tau, zf_dot = controller.update(ctrl, veh, e, z, nu=n)
        return tau, zf_dot, lyapunov.lyapunov(veh, ctrl, e, n, z)

    return jax.vmap(one)(eta, nu, zf)


@pytest.mark.parametrize("gains", GAIN_SETS.values(), ids=GAIN_SETS.keys())
@pytest.mark.parametrize("law", ["passive", "printed", "measured"])
@pytest.mark.parametrize("inner", ["printed", "repulsive"])
def test_controller_and_lyapunov_match_reference(pair, states, law, inner, gains):
    veh, p = pair
    eta, nu, zf, _ = states
    ctrl, c = _controllers(gains, law, inner)
    tau, zf_dot, v = _control_and_lyapunov(veh, ctrl, eta, nu, zf)
    for i in range(N_STATES):
        ref_tau, ref_zf_dot = reference.control(p, c, eta[i], zf[i], law, inner, nu=nu[i])
        _close(tau[i], ref_tau)
        _close(zf_dot[i], ref_zf_dot)
        _close(v[i], reference.lyapunov(p, c, eta[i], nu[i], zf[i], inner))


@pytest.fixture(scope="module")
def vectors():
    return json.loads(VECTORS.read_text())


def _vclose(actual, desired):
    np.testing.assert_allclose(np.asarray(actual), desired, rtol=VECTOR_RTOL, atol=VECTOR_ATOL)


def test_shared_vectors_inertia(vectors):
    veh = vehicle.odin()
    _vclose(dynamics.mass_matrix(veh), vectors["M"])
    _vclose(veh.weight, vectors["W"])
    _vclose(veh.buoyancy, vectors["B"])


@pytest.mark.parametrize("case", range(6))
def test_shared_vectors_cases(vectors, case):
    veh = vehicle.odin()
    cs = vectors["cases"][case]
    eta, nu, zf, tau = (jnp.asarray(cs[k]) for k in ("eta", "nu", "zf", "tau"))
    _vclose(kinematics.jacobian(eta), cs["J"])
    _vclose(jnp.stack(dynamics.coriolis_force(dynamics.mass_matrix(veh), nu)), cs["C_nu"])
    _vclose(dynamics.damping_force(veh, nu), cs["D_nu"])
    _vclose(dynamics.restoring(veh, eta), cs["g"])
    _vclose(dynamics.nu_dot(veh, eta, nu, tau), cs["nu_dot"])
    for law in ("passive", "printed"):
        for inner in ("printed", "repulsive"):
            ctrl = controller.paper_controller(law=law, inner=inner)
            _vclose(controller.filtered_error(ctrl, eta, zf), cs["eps"])
            _vclose(controller.update(ctrl, veh, eta, zf)[0], cs[f"tau_{law}_{inner}"])
            _vclose(lyapunov.lyapunov(veh, ctrl, eta, nu, zf), cs[f"V_{inner}"])


def test_region_force_is_gradient_of_potential():
    target = jnp.array([8.0, 0.0, 5.0])
    rs = (
        regions.paper_regions(jnp.concatenate([target, jnp.zeros(3)]), inner="repulsive")
        + (regions.band(3.0, 6.0, 2.0, axis=2), regions.sphere([5.0, 1.0, 3.0], 1.5, 4.0, "repel"))
        + regions.box([0.0, -2.0, 0.0], [10.0, 2.0, 8.0], 1.0)
    )
    rng = np.random.default_rng(3)
    for p in rng.uniform(-2, 12, (50, 3)):
        _close(regions.force(rs, jnp.asarray(p)), jax.grad(lambda q: regions.potential(rs, q))(p))


@pytest.mark.parametrize("dtype, ulps", [(np.float64, 8.0), (np.float32, 8.0)])
def test_log_cosh_is_accurate_to_a_few_ulp(dtype, ulps):
    """lyapunov.log_cosh against 200-digit decimal arithmetic (an independent reference), in
    relative terms across magnitudes from 1e-30 to 1e4 (full relative accuracy near 0 matters:
    V multiplies it by K_d / lambda), and its derivative against tanh."""
    import decimal

    # 200 digits: cosh(1e-30) - 1 = 5e-61 must survive the rounding of cosh
    ctx = decimal.Context(prec=200, Emax=10**6, Emin=-(10**6))

    def ref(v):
        d = ctx.create_decimal(abs(float(v)))
        return float(ctx.ln(ctx.divide(ctx.add(ctx.exp(d), ctx.exp(ctx.minus(d))), 2)))

    rng = np.random.default_rng(5)
    x = np.concatenate(
        [rng.uniform(-m, m, 400) for m in (1e-30, 1e-6, 1e-3, 0.1, 1.0, 3.0, 19.0, 21.0, 1e4)]
        + [np.array([0.0, 1.0, -1.0, 19.999, 20.0, 20.001])]
    ).astype(dtype)
    want = np.array([ref(v) for v in x])
    got = np.asarray(jax.jit(lyapunov.log_cosh)(jnp.asarray(x)), np.float64)
    assert np.all(np.isfinite(got))
    tiny = np.finfo(dtype).tiny
    err = np.abs(got - want) / np.maximum(np.abs(want), tiny)
    assert np.max(err) <= ulps * np.finfo(dtype).eps, (x[np.argmax(err)], np.max(err))
    slope = np.asarray(jax.jit(jax.vmap(jax.grad(lyapunov.log_cosh)))(jnp.asarray(x)))
    # the derivative's few operations, a few ulp each, against tanh in float64: 16 ulp
    np.testing.assert_allclose(
        slope,
        np.tanh(x.astype(np.float64)),
        rtol=16 * np.finfo(dtype).eps,
        atol=np.finfo(dtype).tiny,
    )


def test_log_cosh_does_not_overflow_in_float32():
    x = jnp.array([-1e4, -90.0, -0.99, -1e-3, 0.0, 1e-3, 1.01, 90.0, 1e4], jnp.float32)
    got = lyapunov.log_cosh(x)
    assert got.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(got)))
    # float32 against float64: a few ulp of float32 (eps32 1.2e-7): rtol 1e-6, atol 1e-7 at 0
    np.testing.assert_allclose(
        np.asarray(got),
        np.logaddexp(np.float64(x), -np.float64(x)) - np.log(2),
        rtol=1e-6,
        atol=1e-7,
    )


@pytest.mark.parametrize(
    "dtype, limit, ulps",
    [(np.float64, 2.0**20, 2.0), (np.float32, 2.0**15, 2.0)],
)
def test_sincos_is_accurate_to_a_few_ulp(dtype, limit, ulps):
    """kinematics.sincos (polynomial, not XLA's sine) against NumPy's libm, across magnitudes;
    float64 against long double where the platform has it. Non-finite input gives NaN."""
    rng = np.random.default_rng(11)
    x = np.concatenate(
        [
            rng.uniform(-m, m, 20000)
            for m in (0.8, 2.0, 10.0, 1e3, limit)  # attitude range, a few turns, far out
        ]
        + [np.array([0.0, -0.0, np.pi / 4, np.pi / 2, -np.pi, 3 * np.pi / 2])]
    ).astype(dtype)
    s, c = (np.asarray(a) for a in jax.jit(kinematics.sincos)(jnp.asarray(x)))
    assert s.dtype == dtype and c.dtype == dtype
    wide = np.longdouble if dtype == np.float64 else np.float64
    xw = x.astype(wide)
    eps = np.finfo(dtype).eps
    # |sin|, |cos| <= 1: a few ulp of the dtype against the wider libm, absolute
    assert np.max(np.abs(s - np.sin(xw))) <= ulps * eps
    assert np.max(np.abs(c - np.cos(xw))) <= ulps * eps
    # derivative by autodiff: d sin = cos, d cos = -sin
    ds = jax.vmap(jax.grad(lambda a: kinematics.sincos(a)[0]))(jnp.asarray(x[:2000]))
    # the derivative is the polynomial cosine: the same few ulp, with a factor of 2
    np.testing.assert_allclose(np.asarray(ds), np.cos(xw[:2000]), rtol=0, atol=4 * eps)
    bad = np.asarray(kinematics.sincos(jnp.asarray([np.nan, np.inf, -np.inf], dtype)))
    assert np.all(np.isnan(bad))
