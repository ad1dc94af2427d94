"""System identification (``tuning.identify``, ``auvjax identify``), in float64 (conftest).

- ``auvjax.open_loop.simulate`` against ``scipy.integrate.solve_ivp`` (DOP853) of the plain-NumPy
  reference right-hand side under a zero-order-hold force at uneven sample times, converging as
  RK4 (order 4); a batch of two different vehicles equals two single runs.
- ``tuning.identify.model``: ``values`` and ``unconstrained`` invert each other and stay in
  their boxes; ``apply`` sets exactly the fitted fields; a positive group refuses a start <= 0.
- ``tuning.identify.problem.linearise``: its gradient is the derivative of the cost minimised
  over the segments' states (central differences), and its cost, gradient, Gauss-Newton matrix
  and state steps are the Schur-complement algebra of the joint ``J^T J`` (NumPy, from forward
  derivatives of ``problem.residuals``).
- ``tuning.identify.equation_error``: the differentiator is exact on cubics and within a cubic
  fit's Taylor remainder on a sine; the regression is exact with exact derivatives and within
  the differentiator's error with its own (a force continuous between the samples; under the
  zero-order hold the logs are documented with).
- The fit recovers a vehicle that differs from the start by known factors from low-noise logs,
  with standard errors consistent with the errors; what planar logs cannot see is reported
  undetermined.
- ``auvjax identify`` writes ``vehicle.toml`` and ``identify.json`` (and a plan with
  ``--design``), refuses each kind of bad log with one line naming the file (exit 2), and an
  interrupted fit resumed equals the uninterrupted one bit for bit.
"""

from __future__ import annotations

import csv
import json
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from scipy import integrate, stats

import tuning.identify as ident
from auvjax import cli, open_loop, vehicle as vmod
from auvjax.io import logs as logio
from tuning import loop
from tuning.identify import config as iconfig, design, equation_error, model as mdl, problem as prob
from tuning.methods import identify as imethod

PRESET = "bluerov2_heavy"
GROUPS = iconfig.DEFAULT_GROUPS

# ---- the synthetic logs --------------------------------------------------------------------------

#: Two runs of LOG_S seconds at RATE_HZ, cut into shooting segments of SEGMENT_S (4 per run).
LOG_S, RATE_HZ, SEGMENT_S = 10.0, 20.0, 2.5
#: RK4 steps per log interval of the fit (the default; h = 50 ms: its error in the poses, some
#: 1e-6 m, is 1 % of the noise) and of the truth that made the logs.
FIT_SUBSTEPS, TRUE_SUBSTEPS = 1, 8
#: Noise of the logged poses (m, rad), also the fit's position_std and attitude_std, so that the
#: weighted residuals have unit variance. Small enough that two 10 s runs determine every
#: parameter to well under identify.determined = 1 % (standard errors 2e-5 to 3e-3 of the value).
POSITION_STD, ATTITUDE_STD = 1e-4, 2.5e-5
#: The excitation: piecewise-linear force and moment through random knots every KNOT_S seconds
#: within TAU_LIM (N, N m; the moments below the preset's restoring couple at 0.6 rad, 0.74 N m).
KNOT_S = 0.7
TAU_LIM = np.array([25.0, 25.0, 25.0, 0.6, 0.6, 0.6])
#: The true vehicle: the preset's positive parameters times these factors (per axis surge..yaw)
#: and its restoring parameters [W - B, x_G W - x_B B, y_G W - y_B B, z_G W - z_B B] moved by
#: THETA_SHIFT (N, N m); all well inside the fit's boxes (range 4, span 0.05 W = 6.6 N, N m).
FACTORS = {
    "added_mass": (1.3, 0.8, 1.2, 0.75, 1.25, 0.9),
    "d_lin": (1.2, 0.8, 1.3, 0.7, 1.25, 1.1),
    "d_quad": (0.8, 1.2, 1.3, 0.9, 1.2, 0.75),
}
THETA_SHIFT = np.array([0.5, 0.05, -0.04, 0.2])
#: Where each run starts, at rest: a pose away from the origin and level enough for the moments.
ETA0 = np.array([1.0, -2.0, 3.0, 0.05, -0.05, 0.3])

# ---- what the fit must achieve -------------------------------------------------------------------

#: |error| / standard error of one parameter: under a correct fit ~N(0, 1); P(|z| > 4) = 6e-5,
#: over 22 parameters 1.4e-3 (the seeds are fixed, so the test is deterministic).
Z_MAX = 4.0
#: The Mahalanobis distance e^T Cov^-1 e of the whole error is chi-square with P degrees of
#: freedom: refused below its 0.1 % and above its 99.9 % quantile.
CHI2_TAIL = 1e-3
#: The weighted residuals' standard deviation sigma is 1 (the noise is what the weights assume);
#: its estimate from dof residuals has a standard deviation 1 / sqrt(2 dof): allowed 4 of them.
SIGMA_SDS = 4.0


def _base(dtype=jnp.float64):
    return vmod.preset(PRESET, dtype)


def _settings(**kw):
    return ident.settings(
        dict(
            segment_s=SEGMENT_S,
            substeps=FIT_SUBSTEPS,
            position_std=POSITION_STD,
            attitude_std=ATTITUDE_STD,
        ),
        **kw,
    )


def _true_values(model: mdl.Model, planar: bool = False) -> np.ndarray:
    """The true parameters (P,) of ``model`` (started at the preset): FACTORS and THETA_SHIFT;
    ``planar`` keeps the x and y moments at the preset's 0 (a moment there tilts the vehicle)."""
    v = mdl.start(model).copy()
    shift = THETA_SHIFT * (np.array([1.0, 0.0, 0.0, 1.0]) if planar else 1.0)
    for k, p in enumerate(model.params):
        if p.group == "restoring":
            v[k] += shift[p.index]
        else:
            v[k] *= FACTORS[p.group][p.index]
    return v


#: open_loop.simulate jitted (substeps and reverse static).
SIM = jax.jit(open_loop.simulate, static_argnums=(5, 6))


def _play(veh, t, tau, eta0=ETA0, substeps=TRUE_SUBSTEPS):
    """The exact motion of ``veh`` from rest at ``eta0`` under ``tau`` (n, 6) held over each
    interval of ``t``: TRUE_SUBSTEPS RK4 steps per interval (the stage loop, a different code
    path from the fit's unrolled stages)."""
    eta, nu = SIM(
        veh,
        jnp.asarray(eta0),
        jnp.zeros(6),
        jnp.asarray(tau[:-1]),
        jnp.asarray(np.diff(t)),
        substeps,
        True,
    )
    return np.asarray(eta), np.asarray(nu)


def _excitation(seed: int, t: np.ndarray, lim=TAU_LIM, knot_s=KNOT_S) -> np.ndarray:
    rng = np.random.default_rng(seed)
    knots = np.arange(0.0, t[-1] + knot_s, knot_s)
    u = np.column_stack([np.interp(t, knots, rng.uniform(-1, 1, knots.size)) for _ in range(6)])
    return u * lim


def _log(truth, seed: int, planar_w_minus_b: float | None = None, duration=LOG_S, path=None):
    """A noisy log (auvjax.io.logs.Log) of ``truth`` under a random excitation; with
    ``planar_w_minus_b``, only surge, sway and yaw are driven and the heave force holds the
    depth against that W - B, so the vehicle never leaves its level plane."""
    t = np.arange(int(round(duration * RATE_HZ)) + 1) / RATE_HZ
    tau = _excitation(seed, t)
    eta0 = ETA0
    if planar_w_minus_b is not None:
        tau[:, 3:5] = 0.0
        tau[:, 2] = -planar_w_minus_b  # M w' = tau_heave + (W - B) at zero tilt
        eta0 = ETA0 * np.array([1, 1, 1, 0, 0, 1])
    eta, nu = _play(truth, t, tau, eta0)
    noisy = design.noisy(eta, POSITION_STD, ATTITUDE_STD, 100 + seed)
    return logio.Log(path or f"run{seed}.csv", t, noisy, tau, None, None), eta, nu


@pytest.fixture(scope="module")
def synthetic():
    """The start (the preset), the true parameters and vehicle, two logs."""
    base = _base()
    model = mdl.make_model(base, GROUPS)
    v_true = _true_values(model)
    truth = mdl.apply(model, jnp.asarray(v_true))
    logs = [_log(truth, seed)[0] for seed in (1, 2)]
    return dict(base=base, model=model, v_true=v_true, truth=truth, logs=logs)


@pytest.fixture(scope="module")
def fitted(synthetic):
    """The problem of the two logs and its fit."""
    problem = ident.make_problem(
        synthetic["base"], synthetic["logs"], _settings(), None, jnp.float64
    )
    return problem, ident.fit(problem, progress=False)


def _statics(problem) -> tuple:
    """What a fit's compiled programs depend on besides their arguments."""
    base = problem.model.base
    fields = ("mass", "r_g", "r_b", "i_g", "m_a", "d_lin", "d_quad", "volume", "rho", "gravity")
    return (
        problem.model.params,
        problem.model.n_thrusters,
        tuple(np.asarray(getattr(base, f)).tobytes() for f in fields),
        problem.settings,
        problem.allocation is None,
        problem.velocities,
        problem.n_res,
        problem.segs.eta.shape,
        problem.s0.dtype,
    )


@pytest.fixture
def reuse_programs(fitted, monkeypatch):
    """tuning.identify.fit compiles its programs for each problem (half a minute of tracing on
    two cores); a problem whose static parts (model, settings, shapes) equal the fitted one's
    gets the fitted one's compiled programs instead: pure functions of those parts and of their
    arguments (the logs come in as arguments), so the fit is the same. Returns the problems
    that got them."""
    problem, fit = fitted
    real, reused = imethod.compiled, []

    def compiled(progs, other):
        if _statics(other) != _statics(problem):
            return real(progs, other)
        reused.append(other)
        return fit.programs, {}

    monkeypatch.setattr(imethod, "compiled", compiled)
    return reused


def _consistent(values, se, corr, v_true, what=""):
    """The errors against the standard errors: each |z| <= Z_MAX, and the whole error's
    Mahalanobis distance within the chi-square's CHI2_TAIL quantiles."""
    err = np.asarray(values) - v_true
    z = err / se
    assert np.all(np.abs(z) <= Z_MAX), (what, z)
    cov = np.asarray(corr) * np.outer(se, se)
    d2 = float(err @ np.linalg.solve(cov, err))
    lo, hi = stats.chi2.ppf([CHI2_TAIL, 1.0 - CHI2_TAIL], err.size)
    assert lo <= d2 <= hi, (what, d2, lo, hi)


# ---- 1. the open-loop plant against solve_ivp ---------------------------------------------------

#: A vehicle with every coupling the model has: CG off the origin, a full inertia tensor, added
#: mass with off-diagonal terms, per-axis drag, slightly heavy, CB above and beside the CG.
SPEC = dict(
    mass=30.0,
    r_g=[0.01, -0.02, 0.05],
    r_b=[-0.01, 0.015, -0.02],
    inertia=[[1.2, 0.05, -0.03], [0.05, 2.1, 0.02], [-0.03, 0.02, 2.5]],
    added_mass=np.diag([10.0, 15.0, 20.0, 0.5, 0.8, 0.6])
    + np.array(
        [
            [0, 0, 0.5, 0, 0.2, 0],
            [0, 0, 0, -0.3, 0, 0.1],
            [0.5, 0, 0, 0, 0, 0],
            [0, -0.3, 0, 0, 0, 0.02],
            [0.2, 0, 0, 0, 0, 0],
            [0, 0.1, 0, 0.02, 0, 0],
        ]
    ),
    d_lin=[5.0, 7.0, 9.0, 1.1, 1.3, 0.9],
    d_quad=[20.0, 30.0, 40.0, 2.0, 3.0, 1.5],
    volume=29.7 / 1025.0,
    rho=1025.0,
    gravity=9.81,
)
#: solve_ivp's tolerances: its error (~1e-10 of the state) is far below the RK4 errors compared.
IVP_RTOL, IVP_ATOL = 1e-10, 1e-12
#: RK4's global error shrinks 2^4 times when the step halves; allowed this far off in log2.
#: (the next term, O(h^5) against O(h^4), moves log2 of the ratio by ~h omega / (2 ln 2): ~0.2
#: at the mean step h = 0.08 s and the roll mode's omega = sqrt(20 N m / 1.8 kg m^2) = 3.4 /s)
ORDER_TOL = 0.3
#: Substeps per interval of the convergence check (steps 20 to 120 ms).
SUBSTEPS = (1, 2)
#: The two forms of the same RK4 steps, and batched against single runs: the same float64
#: arithmetic in another order or layout (rounding only: eps (2.2e-16) per step, times 50 to
#: 60 steps of a damped plant, ~1e-14).
FORMS_RTOL = 1e-12


def _reference_params(spec) -> dict:
    p = dict(
        mass=spec["mass"],
        r_g=np.asarray(spec["r_g"], float),
        r_b=np.asarray(spec["r_b"], float),
        i_g=np.asarray(spec["inertia"], float),
        m_a=np.asarray(spec["added_mass"], float),
        d_lin=np.asarray(spec["d_lin"], float),
        d_quad=np.asarray(spec["d_quad"], float),
        volume=spec["volume"],
        rho=spec["rho"],
        gravity=spec["gravity"],
    )
    p["W"] = p["mass"] * p["gravity"]
    p["B"] = p["rho"] * p["gravity"] * p["volume"]
    return p


def _uneven(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """t (n + 1,) with uneven steps, tau (n, 6) held per interval, eta0, nu0."""
    rng = np.random.default_rng(seed)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.04, 0.12, n))])
    tau = rng.uniform(-1, 1, (n, 6)) * np.array([40, 40, 40, 4, 4, 4])
    eta0 = np.array([0.5, -1.0, 2.0, 0.2, -0.3, 1.0])
    nu0 = np.array([0.4, -0.2, 0.1, 0.3, -0.2, 0.25])
    return t, tau, eta0, nu0


def _ivp(p, t, tau, eta0, nu0) -> np.ndarray:
    """The exact poses and velocities (n + 1, 12): DOP853 interval by interval (the force jumps
    at each sample) of eta' = J(eta) nu, nu' = reference nu_dot."""

    def rhs(_, y, tau_k):
        return np.concatenate([ref.jacobian(y[:6]) @ y[6:], ref.nu_dot(p, y[:6], y[6:], tau_k)])

    y = [np.concatenate([eta0, nu0])]
    for k in range(tau.shape[0]):
        sol = integrate.solve_ivp(
            rhs,
            (t[k], t[k + 1]),
            y[-1],
            method="DOP853",
            rtol=IVP_RTOL,
            atol=IVP_ATOL,
            args=(tau[k],),
        )
        assert sol.success, sol.message
        y.append(sol.y[:, -1])
    return np.array(y)


@pytest.mark.slow
def test_open_loop_matches_solve_ivp_with_fourth_order_error():
    """The stage-loop form (``reverse=True``) against the reference at two steps, then the
    fit's form (fused, unrolled stages) against it: the same RK4, equal up to rounding."""
    p = _reference_params(SPEC)
    veh = vmod.make_vehicle(**SPEC, dtype=jnp.float64)
    t, tau, eta0, nu0 = _uneven(30, seed=3)
    exact = _ivp(p, t, tau, eta0, nu0)
    args = (veh, jnp.asarray(eta0), jnp.asarray(nu0), jnp.asarray(tau), jnp.diff(t))
    errs = []
    for sub in SUBSTEPS:
        eta, nu = SIM(*args, sub, True)
        assert eta.shape == nu.shape == (t.size, 6)
        # bit-identical: the first sample is the initial state itself
        np.testing.assert_array_equal(eta[0], eta0)
        errs.append(np.abs(np.column_stack([eta, nu]) - exact).max())
    order = np.log2(errs[0] / errs[1])
    assert abs(order - 4.0) < ORDER_TOL, (errs, order)
    assert errs[-1] > 1e3 * IVP_RTOL * np.abs(exact).max()  # the reference is exact by comparison
    fused = SIM(*args, SUBSTEPS[-1], False)
    for got, want in zip(fused, (eta, nu), strict=True):
        np.testing.assert_allclose(got, want, rtol=FORMS_RTOL, atol=FORMS_RTOL)


@pytest.mark.slow
@pytest.mark.parametrize("reverse", [False, True])
def test_open_loop_batch_of_two_vehicles_equals_two_single_runs(reverse):
    """Two members that differ in every parameter group (the layout model.apply gives v of
    shape (P, 2)), in their initial states, forces and sample times."""
    base = vmod.make_vehicle(**SPEC, dtype=jnp.float64)
    groups = (*GROUPS, "added_mass_offdiag", "inertia")
    model = mdl.make_model(base, groups)
    start = mdl.start(model)
    rng = np.random.default_rng(5)
    other = np.array([v * 1.4 if p.kind == "log" else v + 0.3 * (p.hi - p.lo) / 2 for p, v in
                      zip(model.params, start, strict=True)])  # fmt: skip
    v = np.stack([start, other], axis=1)
    runs = [_uneven(25, seed) for seed in (7, 8)]
    t = np.stack([r[0] for r in runs], axis=1)
    t[:, 1] *= 0.8
    tau = np.stack([r[1] for r in runs], axis=-1)
    tau[..., 1] = rng.permutation(tau[..., 1])
    eta0 = np.stack([r[2] for r in runs], axis=1) * np.array([1.0, -0.5])
    nu0 = np.stack([r[3] for r in runs], axis=1) * np.array([1.0, 0.7])
    sim = lambda veh, b: SIM(  # noqa: E731
        veh, jnp.asarray(eta0[..., b]), jnp.asarray(nu0[..., b]), jnp.asarray(tau[..., b]),
        jnp.diff(jnp.asarray(t[..., b]), axis=0), 2, reverse,
    )  # fmt: skip
    veh2 = mdl.apply(model, jnp.asarray(v))
    assert veh2.m_a.shape == (6, 6, 2) and veh2.i_g.shape == (3, 3, 2)
    eta, nu = sim(veh2, slice(None))
    assert eta.shape == (t.shape[0], 6, 2)
    for b in range(2):
        eta_b, nu_b = sim(mdl.apply(model, jnp.asarray(v[:, b])), b)
        np.testing.assert_allclose(eta[..., b], eta_b, rtol=FORMS_RTOL, atol=FORMS_RTOL)
        np.testing.assert_allclose(nu[..., b], nu_b, rtol=FORMS_RTOL, atol=FORMS_RTOL)
    assert np.abs(eta[..., 0] - eta[..., 1]).max() > 0.1  # the members differ


# ---- 2. the parametrisation ---------------------------------------------------------------------

#: values(unconstrained(v)) and back: float64 rounding of the sigmoid, its logit and the log
#: scale (the logit loses |x| e^|x| ulps near the edges; |x| <= 6 here: 6 e^6 ~ 2.4e3 ulps,
#: 5e-13).
ROUNDTRIP_RTOL = 1e-9
ALL_GROUPS = (*GROUPS, "added_mass_offdiag", "inertia")


def _spec_model(groups=ALL_GROUPS):
    return mdl.make_model(vmod.make_vehicle(**SPEC, dtype=jnp.float64), groups)


def test_values_and_unconstrained_invert_each_other():
    model = _spec_model()
    rng = np.random.default_rng(0)
    x = rng.uniform(-6.0, 6.0, model.size)
    v = np.asarray(mdl.values(model, jnp.asarray(x)))
    np.testing.assert_allclose(mdl.unconstrained(model, v), x, rtol=ROUNDTRIP_RTOL, atol=1e-9)
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    inside = lo + (hi - lo) * rng.uniform(0.01, 0.99, model.size)
    back = mdl.values(model, jnp.asarray(mdl.unconstrained(model, inside)))
    np.testing.assert_allclose(back, inside, rtol=ROUNDTRIP_RTOL)
    # the start is the middle of every box: x = 0 (z = 1/2 to a few ulp, logit' = 4 there)
    np.testing.assert_allclose(mdl.unconstrained(model, mdl.start(model)), 0.0, atol=1e-9)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
@pytest.mark.parametrize("x", [-1e4, -60.0, -20.0, 20.0, 60.0, 1e4])
def test_values_stay_in_their_boxes_for_extreme_x(dtype, x):
    model = _spec_model()
    v = np.asarray(mdl.values(model, jnp.full(model.size, x, dtype)), np.float64)
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    assert np.all(np.isfinite(v))
    # rounding: a few ulps of the edge (in float32 the edges themselves round)
    slack = 4 * float(jnp.finfo(dtype).eps) * np.maximum(np.abs(lo), np.abs(hi))
    assert np.all(v >= lo - slack) and np.all(v <= hi + slack), (v, lo, hi)
    edge = lo if x < 0 else hi
    # at |x| >= 20 the sigmoid is e^-20 = 2e-9 from its edge (times log(hi / lo) ~ 3 for a log
    # box), plus the edge's own rounding in float32: a few eps32 (1.2e-7) of |edge|
    assert np.all(np.abs(v - edge) <= 1e-6 * (hi - lo)), (v, edge)
    # and back inside, just
    xb = mdl.unconstrained(model, v)
    assert np.all(np.isfinite(xb)) and np.all(np.abs(xb) < 20.0)


@pytest.mark.parametrize(
    "groups",
    [GROUPS, ("added_mass", "d_quad", "restoring"), ("added_mass_offdiag", "inertia", "d_lin")],
    ids=["default", "some", "others"],
)
def test_apply_sets_exactly_the_fitted_fields(groups):
    base = vmod.make_vehicle(**SPEC, dtype=jnp.float64)
    model = mdl.make_model(base, groups)
    rng = np.random.default_rng(1)
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    v = lo + (hi - lo) * rng.uniform(0.1, 0.9, model.size)
    veh = mdl.apply(model, jnp.asarray(v))
    want = {f: np.array(getattr(base, f)) for f in ("m_a", "d_lin", "d_quad", "i_g")}
    theta = mdl.restoring_of(base)
    for k, p in enumerate(model.params):
        if p.group == "added_mass":
            want["m_a"][p.index, p.index] = v[k]
        elif p.group == "added_mass_offdiag":
            i, j = mdl.OFFDIAG[p.index]
            want["m_a"][i, j] = want["m_a"][j, i] = v[k]
        elif p.group in ("d_lin", "d_quad"):
            want[p.group][p.index] = v[k]
        elif p.group == "inertia":
            want["i_g"][p.index, p.index] = v[k]
        else:
            theta[p.index] = v[k]
    for f, a in want.items():
        # bit-identical: the values are set, not computed
        np.testing.assert_array_equal(getattr(veh, f), a, err_msg=f)
    # the restoring parameters move the buoyancy and its centre: B = W - theta_0,
    # r_b = (W r_g - theta_1..3) / B; the weight and the CG stay
    w = SPEC["mass"] * SPEC["gravity"]
    b = w - theta[0]
    # the same float64 formulas, ops in another order: a few ulp (r_b's times this draw's
    # |W r_g| / |W r_g - theta|); theta read back from B, r_b loses eps W (~7e-14), atol 1e-12
    np.testing.assert_allclose(veh.volume, b / (SPEC["rho"] * SPEC["gravity"]), rtol=1e-14)
    np.testing.assert_allclose(veh.r_b, (w * np.array(SPEC["r_g"]) - theta[1:]) / b, rtol=1e-12)
    np.testing.assert_allclose(mdl.restoring_of(veh), theta, rtol=1e-12, atol=1e-12)
    restoring = np.array([p.group == "restoring" for p in model.params])
    if restoring.any():  # the theta part of v, read back
        np.testing.assert_allclose(mdl.restoring_of(veh), v[restoring], rtol=1e-12, atol=1e-12)
    for f in ("mass", "r_g", "rho", "gravity"):
        np.testing.assert_array_equal(getattr(veh, f), getattr(base, f), err_msg=f)
    if "restoring" not in groups:
        np.testing.assert_array_equal(veh.volume, base.volume)
        np.testing.assert_array_equal(veh.r_b, base.r_b)
    # one vehicle per column: the fields carry the batch axis last, each column as its own
    v3 = np.stack([v, 0.5 * (lo + hi), lo + 0.2 * (hi - lo)], axis=1)
    veh3 = mdl.apply(model, jnp.asarray(v3))
    for b in range(3):
        one = mdl.apply(model, jnp.asarray(v3[:, b]))
        for f in ("m_a", "d_lin", "d_quad", "i_g", "volume", "r_b"):
            a3, a1 = np.asarray(getattr(veh3, f)), np.asarray(getattr(one, f))
            a3 = a3[..., b] if a3.ndim == a1.ndim + 1 else a3
            # the same elementwise float64 operations per column: at most an ulp or two
            np.testing.assert_allclose(a3, a1, rtol=1e-15, atol=0, err_msg=f)


@pytest.mark.parametrize(
    ("group", "name", "field", "index"),
    [("d_quad", "d_quad.heave", "d_quad", 2), ("added_mass", "added_mass.roll", "added_mass", 3)],
)
def test_positive_group_refuses_a_start_that_is_not_positive(group, name, field, index):
    spec = dict(SPEC)
    if field == "added_mass":
        spec["added_mass"] = np.diag(np.diag(SPEC["added_mass"]))
        spec["added_mass"][index, index] = 0.0
    else:
        spec[field] = list(SPEC[field])
        spec[field][index] = 0.0
    veh = vmod.make_vehicle(**spec, dtype=jnp.float64)
    with pytest.raises(ValueError, match=re.escape(name) + ".*positive"):
        mdl.make_model(veh, (group,))
    mdl.make_model(vmod.make_vehicle(**SPEC, dtype=jnp.float64), (group,))  # the same, positive


def test_apply_keeps_a_float32_vehicle_float32_with_x64_on():
    """make_problem's default dtype is float32; the test session has x64 on (conftest)."""
    base = _base(jnp.float32)
    model = mdl.make_model(base, GROUPS)
    veh = mdl.apply(model, jnp.asarray(mdl.start(model), jnp.float32))
    dtypes = {f: getattr(veh, f).dtype for f in ("m_a", "d_lin", "d_quad", "volume", "r_b")}
    assert all(d == jnp.float32 for d in dtypes.values()), dtypes


# ---- 3. the linearisation -----------------------------------------------------------------------

#: Central differences in x: the truncation error (step^2 times the third derivative) is
#: relative to each component; the cost's rounding (1e-16 of it) over the step and the inner
#: minimum's convergence give an absolute floor, a share of the gradient's norm.
#: (h^2 = 1e-10 times the third derivative over the first: 1e-5; eps |cost| / h ~ 2e-11 |cost|,
#: and an inner minimum off by ds changes the cost by O(ds^2) only, stationary in s: 1e-7)
FD_STEP = 1e-5
FD_RTOL, FD_ATOL = 1e-5, 1e-7
#: State steps for the inner minimum (from a warm start): problem.state_step takes the best
#: of its damped steps, not always the Gauss-Newton one, so it converges linearly at first.
INNER_STEPS = 14
#: linearise (QR of each segment's state columns) against NumPy's least squares (SVD): float64
#: rounding amplified by the segments' blocks' condition (least squares with a residual, as at
#: these first-guess states: eps cond^2, 1e-7 for a column-scaled condition up to ~2e4).
SCHUR_RTOL = 1e-7


def _test_point(problem, fit) -> np.ndarray:
    """An x off the optimum (every parameter 3 % away from the fit), where the gradient is
    large."""
    v = fit.values * np.where([p.kind == "log" for p in problem.model.params], 1.03, 1.0)
    v = v + np.where([p.kind == "linear" for p in problem.model.params], 0.01, 0.0)
    return mdl.unconstrained(problem.model, v)


def _inner_minimum(problem, progs, segs, x, s):
    v = mdl.values(problem.model, jnp.asarray(x))
    for _ in range(INNER_STEPS):
        s = progs.state_step(v, s, segs, s)
    return s


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")  # one worker builds the fit
def test_gradient_is_the_derivative_of_the_cost_minimised_over_the_states(fitted):
    """At the segments' Gauss-Newton optimum s*(x), grad = d/dx min_s cost(x, s) (the Schur
    term vanishes there with Js^T r = 0): central differences of the inner minimum."""
    problem, fit = fitted
    progs, segs = fit.programs, prob.device_segments(problem.segs, jnp.float64)
    x = _test_point(problem, fit)
    s_star = _inner_minimum(problem, progs, segs, x, jnp.asarray(fit.s))
    lin = progs.linearise(jnp.asarray(x), s_star, segs, s_star, s_star)
    grad = np.asarray(lin.grad)
    assert np.all(np.isfinite(grad)) and np.linalg.norm(grad) > 1e-3

    def cost(xk):
        s = _inner_minimum(problem, progs, segs, xk, s_star)
        return float(progs.linearise(jnp.asarray(xk), s, segs, s, s).cost)

    fd = np.zeros_like(grad)
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = FD_STEP
        fd[j] = (cost(x + e) - cost(x - e)) / (2 * FD_STEP)
    np.testing.assert_allclose(grad, fd, rtol=FD_RTOL, atol=FD_ATOL * np.linalg.norm(grad))


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")
def test_linearise_is_the_schur_complement_of_the_joint_jtj(fitted):
    """At the first-guess states (not optimal: the Schur term matters), from J = d r / d(s, x)
    (forward mode of problem.residuals, one column at a time), per segment i with A = Js_i,
    B = Jx_i, r_i and A^+ its least-squares pseudo-inverse (NumPy's lstsq): cost = sum |r|^2 / n,
    grad = 2/n sum (B^T r - B^T A A^+ r), gn = 2/n sum (B^T B - B^T A A^+ B),
    ds0 = -A^+ r, ds_dx = -A^+ B."""
    problem, fit = fitted
    model, segs = problem.model, prob.device_segments(problem.segs, jnp.float64)
    x = jnp.asarray(_test_point(problem, fit))
    s = jnp.asarray(problem.s0)
    lin = fit.programs.linearise(x, s, segs, s, s)

    def res(s, x):
        return prob.residuals(problem, mdl.values(model, x), s, segs)

    jvp = jax.jit(lambda ds, dx: jax.jvp(res, (s, x), (ds, dx)))
    n_seg, n = s.shape[0], problem.n_res
    r = np.asarray(jvp(jnp.zeros_like(s), jnp.zeros_like(x))[0])
    eye_s, eye_x = np.eye(s.size).reshape(-1, *s.shape), np.eye(x.size)
    js = np.stack([jvp(d, jnp.zeros_like(x))[1] for d in eye_s], -1).reshape(r.shape + s.shape)
    jx = np.stack([jvp(jnp.zeros_like(s), d)[1] for d in eye_x], -1)
    assert r.shape[1] == n_seg and js.shape == r.shape + (n_seg, prob.N_STATE)
    h, g = np.zeros((model.size, model.size)), np.zeros(model.size)
    for i in range(n_seg):
        others = np.delete(js[:, i], i, axis=1)
        np.testing.assert_array_equal(others, 0.0)  # a segment's residuals: its own state only
        a, b, ri = js[:, i, i], jx[:, i], r[:, i]
        corr = np.linalg.lstsq(a, np.column_stack([b, ri]), rcond=None)[0]
        h += b.T @ b - (a.T @ b).T @ corr[:, :-1]
        g += b.T @ ri - (a.T @ b).T @ corr[:, -1]
        np.testing.assert_allclose(lin.ds0[i], -corr[:, -1], rtol=SCHUR_RTOL, atol=1e-12)
        np.testing.assert_allclose(
            lin.ds_dx[i], -corr[:, :-1], rtol=SCHUR_RTOL, atol=SCHUR_RTOL * np.abs(corr).max()
        )
    # the same float64 residuals (same operations, another batch layout) squared and summed
    # in another order, positive terms: at most n eps (n = 8 x 306 rows: 5e-13)
    np.testing.assert_allclose(lin.costs, np.sum(r**2, axis=0), rtol=1e-12)
    np.testing.assert_allclose(lin.cost, np.sum(r**2) / n, rtol=1e-12)
    g_ref, gn_ref = 2 * g / n, 2 * h / n
    np.testing.assert_allclose(
        lin.grad, g_ref, rtol=SCHUR_RTOL, atol=SCHUR_RTOL * np.linalg.norm(g_ref)
    )
    scale = np.sqrt(np.outer(np.diag(gn_ref), np.diag(gn_ref)))
    np.testing.assert_array_less(np.abs(np.asarray(lin.gn) - gn_ref), SCHUR_RTOL * scale + 1e-300)
    # the Schur term is not negligible at this point: without it the matrix is another one
    assert np.abs(np.einsum("rsp,rsq->pq", jx, jx) * 2 / n - gn_ref).max() > 1e-3 * scale.max()
    assert not np.any(lin.diverged) and np.all(lin.usable)


# ---- 4. the equation-error baseline -------------------------------------------------------------

#: The differentiator fits a cubic: exact on cubics up to float64 rounding of its least
#: squares (weights of size 1 / h^2 on values of size 1: eps sum |w| max |y|, ~6e-14 of the
#: largest second derivative here, and the weights' own solve).
POLY_RTOL = 1e-9
#: The regression with exact derivatives: one linear least squares on exact data, float64
#: rounding amplified by its (column-scaled) condition (no residual: eps cond, 1e-8 for a
#: condition up to ~4e7).
EXACT_RTOL = 1e-8
#: The regression with the differentiator's own derivatives: each parameter's error (relative
#: to its scale) at most this many times the differentiator's relative error on the
#: accelerations: the regression averages the errors of 1200 samples per log, so the factor is
#: of order 1 (measured 0.3 to 0.7 with windows 0.1 to 0.4 s).
AMPLIFICATION = 2.0
#: The baseline's logs: noise-free, RATE_EQ Hz, LOG_EQ s, knots every KNOT_EQ s; the
#: differentiator's window WINDOW_EQ s (given: the default is the choice for noisy logs).
RATE_EQ, KNOT_EQ, LOG_EQ, WINDOW_EQ = 50.0, 2.0, 12.0, 0.2
#: The truth runs FINE steps of zero-order hold per logged interval (one RK4 step each) with
#: the force interpolated, so the plant feels a (nearly) continuous force, as from thrusters,
#: and a log's tau_k is the force at t_k (what the baseline pairs with the acceleration there).
FINE = 100


@pytest.mark.parametrize(("h", "window_s"), [(0.02, 0.4), (0.13, 1.5)])
def test_differentiate_is_exact_on_cubics(h, window_s):
    t = 3.0 + h * np.arange(60)
    c = np.array([[1.0, -2.0, 0.5, 0.3], [0.2, 0.0, -1.0, 0.05], [-0.5, 4.0, 0.0, 0.0]])
    tt = t - 4.0
    y = np.column_stack([ci[0] + ci[1] * tt + ci[2] * tt**2 + ci[3] * tt**3 for ci in c])
    dy = np.column_stack([ci[1] + 2 * ci[2] * tt + 3 * ci[3] * tt**2 for ci in c])
    d2y = np.column_stack([2 * ci[2] + 6 * ci[3] * tt for ci in c])
    out = equation_error.differentiate(t, y, window_s)
    for got, want in zip(out, (y, dy, d2y), strict=True):
        np.testing.assert_allclose(got, want, rtol=POLY_RTOL, atol=POLY_RTOL * np.abs(want).max())


@pytest.mark.parametrize(("omega", "window_s"), [(1.0, 0.4), (3.0, 1.2)])
def test_differentiate_a_sine_within_the_cubics_remainder(omega, window_s):
    """A cubic least-squares fit reproduces the Taylor cubic, so the error of derivative d at
    sample k is sum_j w_dj R_j with |R_j| <= max|y''''| tau_j^4 / 24 over the offsets tau_j of
    the documented window (window_s about the sample; the first or last one at the ends) and
    the weights w_dj of that fit (computed here, independently)."""
    h = 0.02
    t = np.arange(201) * h
    out = equation_error.differentiate(t, np.sin(omega * t)[:, None], window_s)
    exact = (np.sin(omega * t), omega * np.cos(omega * t), -(omega**2) * np.sin(omega * t))
    half = max(2, round(window_s / h / 2))
    for k in range(t.size):
        a = min(max(k - half, 0), t.size - 2 * half - 1)
        tau = t[a : a + 2 * half + 1] - t[k]
        w = np.linalg.pinv(np.vander(tau, 4, increasing=True))[:3] * np.array([[1], [1], [2]])
        bound = omega**4 / 24 * np.abs(w) @ tau**4
        err = np.array([out[d][k, 0] - exact[d][k] for d in range(3)])
        # slack for float64 rounding of the bound and of w @ y: eps |w| (~1e-12 at most)
        assert np.all(np.abs(err) <= bound * (1 + 1e-9) + 1e-12), (k, err, bound)
    assert np.abs(out[1][:, 0] - exact[1]).max() > 1e-3 * omega * (omega * window_s) ** 3


def _baseline_truth():
    base = _base()
    model = mdl.make_model(base, GROUPS)
    v_true = _true_values(model)
    truth = mdl.apply(model, jnp.asarray(v_true))
    p = _reference_params(
        dict(
            mass=float(truth.mass),
            r_g=np.asarray(truth.r_g),
            r_b=np.asarray(truth.r_b),
            inertia=np.asarray(truth.i_g),
            added_mass=np.asarray(truth.m_a),
            d_lin=np.asarray(truth.d_lin),
            d_quad=np.asarray(truth.d_quad),
            volume=float(truth.volume),
            rho=float(truth.rho),
            gravity=float(truth.gravity),
        )
    )
    return model, v_true, truth, p


def _baseline_log(truth, p, seed: int, fine: int):
    """A noise-free log at RATE_EQ of ``truth`` under a force held over 1 / fine of each
    logged interval, and the exact velocities and accelerations at the samples: those just
    after each sample (under its force), and the mean of those just before and just after
    (what a two-sided differentiator sees where the force jumps)."""
    tf = np.arange(int(LOG_EQ * RATE_EQ * fine) + 1) / (RATE_EQ * fine)
    tau_f = _excitation(seed, tf, knot_s=KNOT_EQ)
    eta, nu = _play(truth, tf, tau_f, substeps=max(1, TRUE_SUBSTEPS // fine))
    t, eta, nu, tau = tf[::fine], eta[::fine], nu[::fine], tau_f[::fine]
    before = np.vstack([tau_f[:1], tau_f[fine - 1 :: fine]])[: t.size]
    acc = [
        [ref.nu_dot(p, e, n, f) for e, n, f in zip(eta, nu, g, strict=True)] for g in (tau, before)
    ]
    after, mean = np.array(acc[0]), 0.5 * (np.array(acc[0]) + np.array(acc[1]))
    return logio.Log(f"eq{seed}.csv", t, eta, tau, None, None), nu, after, mean


@pytest.mark.slow
def test_equation_error_fit_is_exact_with_exact_derivatives(monkeypatch):
    """Logs whose force is held over each logged interval, with the exact velocities and the
    accelerations a two-sided derivative sees (the mean of those just before and just after
    each sample): the regression is exact."""
    model, v_true, truth, p = _baseline_truth()
    runs = [_baseline_log(truth, p, seed, 1) for seed in (11, 12)]
    logs, exact = [r[0] for r in runs], [(r[1], r[3]) for r in runs]
    by_log = {id(log): e for log, e in zip(logs, exact, strict=True)}
    monkeypatch.setattr(equation_error, "velocities", lambda log, window_s=0: by_log[id(log)])
    out = equation_error.fit(model, logs, [log.tau for log in logs])
    np.testing.assert_allclose(out["raw"], v_true, rtol=EXACT_RTOL, atol=EXACT_RTOL)
    np.testing.assert_allclose(out["values"], v_true, rtol=EXACT_RTOL, atol=EXACT_RTOL)
    assert out["outside"] == []


def _within_the_differentiators_error(model, v_true, logs, accelerations) -> float:
    est = np.concatenate([equation_error.velocities(log, WINDOW_EQ)[1] for log in logs])
    acc = np.concatenate(accelerations)
    # the differentiator's relative error on the accelerations: its worst axis
    eps = float(np.max(np.sqrt(np.mean((est - acc) ** 2, 0) / np.mean(acc**2, 0))))
    out = equation_error.fit(model, logs, [log.tau for log in logs], window_s=WINDOW_EQ)
    rel = np.abs(out["raw"] - v_true) / mdl.scales(model, v_true)
    assert np.all(rel <= AMPLIFICATION * eps), dict(zip(model.names, rel / eps, strict=True))
    return eps


@pytest.mark.slow
def test_equation_error_fit_recovers_within_the_differentiators_error():
    """Logs whose force is held over each logged interval (open_loop's reading of a log):
    within the differentiator's error on the accelerations it can see (the mean of those
    just before and just after each sample)."""
    model, v_true, truth, p = _baseline_truth()
    runs = [_baseline_log(truth, p, seed, 1) for seed in (11, 12)]
    eps = _within_the_differentiators_error(
        model, v_true, [r[0] for r in runs], [r[3] for r in runs]
    )
    assert 0 < eps < 0.02  # small at 50 Hz on a smooth run: the bound is a tight one


# ---- 5. the output-error fit ---------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")
def test_fit_recovers_a_known_vehicle_with_consistent_standard_errors(synthetic, fitted):
    problem, fit = fitted
    v_true = synthetic["v_true"]
    assert problem.model.names == synthetic["model"].names
    # every parameter moved from the start, and is determined
    assert np.all(
        np.abs(mdl.start(problem.model) - v_true) > 0.01 * mdl.scales(problem.model, v_true)
    )
    assert np.all(fit.determined), dict(zip(problem.model.names, fit.se / fit.values, strict=True))
    assert not np.any(fit.at_bound)
    assert ident.undetermined_warning(problem.model, fit) is None
    # the weighted residuals have the noise the weights assume
    dof = problem.n_res - problem.model.size - prob.N_STATE * problem.segs.eta.shape[0]
    assert abs(fit.sigma - 1.0) <= SIGMA_SDS / math.sqrt(2 * dof), fit.sigma
    # the errors are what the standard errors say
    assert np.all(np.isfinite(fit.se)) and np.all(fit.se > 0)
    _consistent(fit.values, fit.se, fit.corr, v_true, "fit")
    # C_ij / (se_i se_j) with se_i = sqrt(C_ii): 1 on the diagonal to a few ulp
    np.testing.assert_allclose(np.diag(fit.corr), 1.0, rtol=1e-9)
    assert np.all(np.abs(fit.corr) <= 1.0 + 1e-9)
    # and the fitted vehicle is the model's vehicle at those values
    veh = ident.fitted_vehicle(problem.model, fit.values)
    # theta read back from B and r_b: eps W (~3e-14) lost to W - B's cancellation
    np.testing.assert_allclose(mdl.restoring_of(veh), fit.values[-4:], rtol=1e-12, atol=1e-12)


#: What planar motion (surge, sway, yaw; level, at constant depth) cannot see: the heave, roll
#: and pitch axes' added mass and drag (their velocities and accelerations stay 0) and
#: z_G W - z_B B (its moment needs a tilt). W - B (the heave force holding the depth) and the
#: x, y moments (a pitch or roll moment even when level) it sees.
UNSEEN = tuple(f"{g}.{a}" for g in FACTORS for a in ("heave", "roll", "pitch")) + (
    "restoring.moment_z",
)


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")
def test_parameters_planar_logs_cannot_see_are_reported_undetermined(reuse_programs):
    base = _base()
    model = mdl.make_model(base, GROUPS)
    v_true = _true_values(model, planar=True)
    truth = mdl.apply(model, jnp.asarray(v_true))
    logs = []
    for seed in (3, 4):
        log, eta, nu = _log(
            truth, seed, planar_w_minus_b=v_true[model.names.index("restoring.w_minus_b")]
        )
        assert np.abs(eta[:, 3:5]).max() < 1e-12 and np.abs(nu[:, 2:5]).max() < 1e-12  # planar
        logs.append(log)
    problem = ident.make_problem(base, logs, _settings(), None, jnp.float64)
    fit = ident.fit(problem, progress=False)
    assert reuse_programs == [problem]
    undetermined = {n for n, ok in zip(model.names, fit.determined, strict=True) if not ok}
    assert undetermined == set(UNSEEN)
    line = ident.undetermined_warning(problem.model, fit)
    assert line is not None and "\n" not in line
    named = re.search(r"do not determine (.*?) \(", line).group(1).split(", ")
    assert named == [n for n in model.names if n in UNSEEN]  # in the model's order
    seen = np.array([n not in UNSEEN for n in model.names])
    rel = np.abs(fit.values - v_true)[seen] / mdl.scales(model, v_true)[seen]
    # a determined parameter has se < identify.determined = 1 % of its scale, and the unseen
    # ones do not move the residuals: Z_MAX = 4 se < 4 %
    assert np.all(rel < 0.05), dict(zip(np.array(model.names)[seen], rel, strict=True))


# ---- 6. the command's files ---------------------------------------------------------------------


def _write(tmp_path, log: logio.Log, name: str) -> str:
    path = tmp_path / name
    logio.write_log(path, log.t, log.eta, tau=log.tau)
    return str(path)


COMMON = [
    "--x64",
    "--no-progress",
    "--set",
    f'vehicle.preset="{PRESET}"',
    "--set",
    f"identify.segment_s={SEGMENT_S}",
    "--set",
    f"identify.substeps={FIT_SUBSTEPS}",
    "--set",
    f"identify.position_std={POSITION_STD}",
    "--set",
    f"identify.attitude_std={ATTITUDE_STD}",
]
#: A held-out run simulated open-loop from a state fitted to its first second: its pose error
#: against the noisy log is the noise plus the drift of that state's error (~ noise / sqrt(20)
#: in velocity, damped within the drag's time constant): allowed twice the noise.
HOLDOUT_FACTOR = 2.0
#: The fit's residual RMS per log: the noise, less the share the unknowns absorb (P + 12 S of
#: some 2400 residuals per log pair), within sampling: 0.85 to 1.1 of it.
RESIDUAL_RANGE = (0.85, 1.1)


@pytest.mark.slow  # the held-out run's open-loop simulation compiles (its state step is the fit's)
@pytest.mark.xdist_group("identify-fit")
def test_identify_command_writes_the_fitted_vehicle_and_its_report(
    synthetic, tmp_path, capsys, reuse_programs
):
    paths = [_write(tmp_path, log, f"run{k}.csv") for k, log in enumerate(synthetic["logs"])]
    held, _, _ = _log(synthetic["truth"], 9)
    held_path = _write(tmp_path, held, "held.csv")
    out = tmp_path / "out"
    argv = ["identify", "--logs", *paths, "--holdout", held_path, "--out", str(out), *COMMON]
    assert cli.main(argv) == 0
    assert len(reuse_programs) == 1  # the command's problem is the fitted one's, read back
    printed = capsys.readouterr().out
    assert f"wrote {out}/vehicle.toml and {out}/identify.json" in printed
    report = json.loads((out / "identify.json").read_text())
    model = synthetic["model"]
    entries = report["parameters"]
    assert [e["name"] for e in entries] == list(model.names)
    values = np.array([e["value"] for e in entries])
    se = np.array([e["se"] for e in entries])
    assert all(e["determined"] for e in entries) and report["undetermined"] == []
    err = np.abs(values - synthetic["v_true"]) / se
    assert np.all(err <= Z_MAX), dict(zip(model.names, err, strict=True))
    # JSON keeps the float64 start to 17 digits: exact
    np.testing.assert_allclose([e["start"] for e in entries], mdl.start(model))
    baseline = report["equation_error"]
    assert isinstance(baseline["outside_box"], list) and len(baseline["holdout_errors"]) == 1
    # the vehicle file is the start with the fitted values in place
    veh = vmod.load_vehicle_toml(out / "vehicle.toml", jnp.float64)
    want = mdl.apply(model, jnp.asarray(values))
    # vehicle.toml and identify.json write repr (17 digits): the same float64 fields, exact up
    # to make_vehicle's own rounding; theta read back loses eps W (~3e-14) as above
    for f in ("m_a", "d_lin", "d_quad", "volume", "r_b", "mass", "r_g", "i_g", "rho", "gravity"):
        np.testing.assert_allclose(
            getattr(veh, f), getattr(want, f), rtol=1e-12, atol=1e-15, err_msg=f
        )
    np.testing.assert_allclose(mdl.restoring_of(veh), values[-4:], rtol=1e-10, atol=1e-12)
    # residuals at the noise; the held-out run within its bound
    rms = report["residual_rms"]
    assert [r["log"] for r in rms] == paths
    lo, hi = RESIDUAL_RANGE
    for r in rms:
        assert lo * POSITION_STD <= r["position_rms"] <= hi * POSITION_STD, r
        assert lo * ATTITUDE_STD <= r["attitude_rms"] <= hi * ATTITUDE_STD, r
    (h,) = report["holdout_errors"]
    # 200 intervals at 20 Hz, 200 / 20 in float64: exact to an ulp of 10 s
    assert h["log"] == held_path and h["duration_s"] == pytest.approx(LOG_S)
    assert POSITION_STD * lo <= h["position_rms"] <= HOLDOUT_FACTOR * POSITION_STD, h
    assert ATTITUDE_STD * lo <= h["attitude_rms"] <= HOLDOUT_FACTOR * ATTITUDE_STD, h
    for name in ("pose_run0.png", "pose_run1.png", "pose_holdout_held.png", "residuals.png"):
        assert (out / name).stat().st_size > 0, name


@pytest.mark.slow  # the held-out window's own state step compiles for some 15 s
@pytest.mark.xdist_group("identify-fit")
def test_holdout_through_the_fits_programs_equals_its_own_program(synthetic, fitted):
    """A held-out log's initial state fitted through the fit's compiled state step (its window
    as one zero-padded segment, copied to the fit's segment count) gives the same open-loop
    run as the window's own program, for the fitted values and the start."""
    problem, fit = fitted
    held, _, _ = _log(synthetic["truth"], 9)
    sets = [fit.values, mdl.start(problem.model)]
    own = ident.holdout_errors(problem, sets, [held])
    shared = ident.holdout_errors(problem, sets, [held], fit.programs)
    for a, b in zip(own, shared, strict=True):
        (ea,), (eb,) = a, b
        # the same least squares per segment, the padding's rows zero: float64 rounding of the
        # two QR factorisations (~1e-16 times the window's condition), carried through 8
        # contracting steps and a 10-s open-loop run; 1e-10 m and rad admits a condition up to
        # ~1e6 (measured: 4.4e-16 apart; a padding weighted one instead of zero: 1.5e-4)
        np.testing.assert_allclose(eb["eta"], ea["eta"], rtol=0, atol=1e-10)
        assert eb["position_rms"] == pytest.approx(ea["position_rms"], rel=1e-8)
    # the start is far from the truth: the comparison covers a state fit that moves
    assert shared[1][0]["position_rms"] > 10 * shared[0][0]["position_rms"]


@pytest.mark.slow
def test_identify_design_writes_a_plan_within_the_limits(tmp_path, capsys):
    """The starting plan, scored (iterations 0: its gradient compiles for half a minute; the
    Adam steps run in benchmarks/identify_acceptance.py)."""
    out = tmp_path / "plan"
    sets = ["iterations=0", "duration_s=6", "logs=1"]
    argv = [
        "identify",
        "--design",
        "--x64",
        "--out",
        str(out),
        "--set",
        f'vehicle.preset="{PRESET}"',
    ]
    argv += [a for s in sets for a in ("--set", f"identify.design.{s}")]
    assert cli.main(argv) == 0
    assert "wrote 1 plans" in capsys.readouterr().out
    assert not (out / "plan_2.csv").exists()
    with open(out / "plan_1.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["t", *logio.TAU]
    data = np.array(rows[1:], float)
    d = iconfig.Design()
    assert data.shape == (round(6 * d.rate_hz) + 1, 7)
    # k / rate_hz written with repr: steps of 0.02 s differenced from times <= 6 s, eps 6 / 0.02
    # ~ 7e-14 relative
    np.testing.assert_allclose(np.diff(data[:, 0]), 1.0 / d.rate_hz, rtol=1e-9)
    # the limits: [identify.design] tau_max, the roll and pitch moments at most the preset's
    # restoring couple at design.MAX_TILT (z_G W - z_B B = 0.01 m x rho g V); the plan uses
    # `fraction` of them
    base = _base()
    couple = 0.01 * float(base.buoyancy) * math.sin(design.MAX_TILT)
    limit = np.array(d.tau_max)
    limit[3:5] = np.minimum(limit[3:5], couple)
    tau = data[:, 1:]
    # |tanh| <= 1 and ramp <= 1: the limit up to a few ulp of the product (and of the couple's
    # two float64 forms)
    assert np.all(np.abs(tau) <= d.fraction * limit * (1 + 1e-6)), np.abs(tau).max(0) / limit
    assert np.all(tau[data[:, 0] <= d.quiet_s] == 0.0)  # at rest first
    assert np.all(np.abs(tau[data[:, 0] > d.quiet_s + d.knot_s]).max(0) > 0.05 * limit)
    plan = json.loads((out / "plan.json").read_text())
    # the couple as restoring_of's z_G W - z_B B against 0.01 B: rounding, a few eps (~1e-15)
    np.testing.assert_allclose(plan["limits"], limit, rtol=1e-9)
    assert len(plan["criterion"]) == 1 and all(np.isfinite(plan["criterion"]))
    with pytest.raises(ValueError, match="plan_1.csv.*'x'.*missing"):
        logio.read_log(out / "plan_1.csv")  # a plan has no poses


# ---- 7. bad logs --------------------------------------------------------------------------------


def _bad(kind: str, header: list[str], rows: list[list[str]]):
    """Spoil a log's CSV cells as ``kind`` says."""
    col = {name: j for j, name in enumerate(header)}
    if kind == "nan":
        rows[7][col["y"]] = "nan"
    elif kind == "t_not_increasing":
        rows[5][col["t"]], rows[6][col["t"]] = rows[6][col["t"]], rows[5][col["t"]]
    elif kind == "missing_column":
        j = col["tau_yaw"]
        header, rows = header[:j] + header[j + 1 :], [r[:j] + r[j + 1 :] for r in rows]
    elif kind == "unknown_column":
        header = ["tau_sweep" if h == "tau_sway" else h for h in header]
    elif kind == "degrees":
        for r in rows:
            r[col["psi"]] = repr(math.degrees(float(r[col["psi"]])) + 30.0)
    elif kind == "shorter_than_a_segment":
        rows = rows[: int(SEGMENT_S * RATE_HZ) - 5]
    return header, rows


@pytest.mark.parametrize(
    "kind",
    [
        "nan",
        "t_not_increasing",
        "missing_column",
        "unknown_column",
        "degrees",
        "shorter_than_a_segment",
    ],
)
def test_bad_log_is_refused_with_one_line_naming_the_file(synthetic, tmp_path, capsys, kind):
    good = _write(tmp_path, synthetic["logs"][0], "good.csv")
    bad = tmp_path / "bad.csv"
    with open(good, newline="") as f:
        header, *rows = list(csv.reader(f))
    header, rows = _bad(kind, header, rows)
    bad.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
    out = tmp_path / "out"
    argv = ["identify", "--logs", good, str(bad), "--out", str(out), *COMMON]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(bad) in err[0] and "good.csv" not in err[0], err[0]
    assert not (out / "vehicle.toml").exists()


# ---- 8. resume ----------------------------------------------------------------------------------

#: History keys that hold timings (they differ between runs).
TIMINGS = ("wall_s", "split")


def _untimed(history):
    return [{k: v for k, v in h.items() if k not in TIMINGS} for h in history]


def _run(problem, progs, out=None, resume=False, callback=None):
    """The fit through the driver as tuning.identify.fit runs it, sharing its compiled programs."""
    plan = imethod.build(problem, None, progs)
    st = problem.settings
    return loop.run(
        plan.method,
        plan.evaluator,
        loop.Settings(st.iterations, 1, st.patience, st.min_delta),
        out=out,
        resume=resume,
        progress=False,
        callback=callback,
        fingerprint=plan.fingerprint,
        describe=plan.describe,
    )


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")
@pytest.mark.parametrize("cut_at", [1, 7])
def test_interrupted_fit_resumes_to_the_uninterrupted_result(fitted, tmp_path, cut_at):
    problem, fit = fitted
    full = fit.result
    assert full.iterations > cut_at + 2

    def interrupt(entry):
        if entry["iteration"] == cut_at:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _run(problem, fit.programs, tmp_path, callback=interrupt)
    assert json.loads((tmp_path / "checkpoint.json").read_text())["iteration"] == cut_at
    resumed = _run(problem, fit.programs, tmp_path, resume=True)
    # bit-identical: the same compiled programs, the state restored exactly from the checkpoint
    for field in full._fields:
        a, b = getattr(full, field), getattr(resumed, field)
        if field in ("wall_s", "compile_s"):
            continue
        if field == "history":
            assert _untimed(a) == _untimed(b)
        elif isinstance(a, dict):
            assert sorted(a) == sorted(b), field
            for k in a:
                np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)
        else:
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=field)


#: The noise estimate from n residuals: its relative standard deviation is 1 / sqrt(2 n);
#: allowed 4 of them.
NOISE_SDS = 4.0


def test_noise_std_recovers_the_logged_noise_from_the_logs_alone():
    """A smooth run (sines well inside a cubic over the estimator's window) plus known noise
    per channel: each channel's estimate within NOISE_SDS standard deviations."""
    rng = np.random.default_rng(5)
    t = np.arange(3001) / 50.0
    clean = np.stack([np.sin(0.3 * (i + 1) * t + i) * (i + 1) for i in range(6)], axis=1)
    std = np.array([0.02, 0.01, 0.03, 0.005, 0.002, 0.008])
    log = logio.Log("n.csv", t, clean + rng.standard_normal(clean.shape) * std, None, None, None)
    est = equation_error.noise_std([log])
    n = t.size - 2 * 5
    np.testing.assert_allclose(est, std, rtol=NOISE_SDS / np.sqrt(2 * n))


@pytest.mark.slow
@pytest.mark.xdist_group("identify-fit")
def test_the_fit_reaches_the_noise_the_logs_show(fitted):
    """At the minimum of a model that explains the logs the residuals are the logs' own noise:
    excess about 1, and the fit reports itself converged."""
    problem, fit = fitted
    assert 0.9 < fit.excess <= problem.settings.max_excess, fit.excess
    assert ident.run.converged(problem, fit)
