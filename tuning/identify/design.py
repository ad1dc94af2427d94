"""What to log: an excitation plan chosen by gradient on the Fisher information, and the player
that turns a plan (or any force schedule) into the log a vehicle would give.

A plan is, per run and per input (the six axes of ``tau``, or each thruster), a piecewise-linear
schedule with a knot every ``knot_s`` seconds, bounded by construction: ``u = fraction u_max
tanh(z)``, zero during the first ``quiet_s`` seconds (the vehicle at rest: the fit's initial
pose) and ramped in over one knot. The criterion is the sum over the fitted parameters of the
log of each one's relative variance, ``sum_j log (F^-1)_jj`` with the Fisher information
``F = S^T S`` of the whole plan simulated open-loop with the starting vehicle (``S`` the
sensitivity of the weighted poses to each parameter relative to its scale,
``tuning.identify.model.scales``): every parameter's standard error counts, so
the plan cannot leave one undetermined to sharpen the others (a log-determinant can). Penalties
keep speeds under ``max_speed`` and the pitch under :data:`MAX_PITCH`. Adam (optax) takes
``iterations`` steps on the knots.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from auvjax import open_loop
from tuning.identify import model as mdl
from tuning.identify.config import Design, Identify

#: The static tilt the roll and pitch moments are limited to, rad (:func:`limits`).
MAX_TILT = 0.6
#: Pitch beyond which the plan is penalised, rad (the Euler angles' singularity is at pi/2).
MAX_PITCH = 1.0
#: Weight of the speed and pitch penalties against the criterion.
PENALTY = 10.0
#: Sample rate of the design's own simulation, Hz (the criterion, not the plan's rate), and
#: its RK4 steps per sample: fine enough for the fast rotations of a small vehicle.
DESIGN_RATE_HZ = 10.0
DESIGN_SUBSTEPS = 2
#: Scale of the random starting knots (in the tanh's argument).
START_SCALE = 0.5
#: Ridge of the information matrix's correlation form.
FIM_RIDGE = 1e-4


def times(design: Design) -> np.ndarray:
    """The plan's sample times (n,), s."""
    n = int(round(design.duration_s * design.rate_hz))
    return np.arange(n + 1) / design.rate_hz


def schedule(z: jax.Array, t: jax.Array, design: Design, u_max: jax.Array) -> jax.Array:
    """The inputs (n, m) at times ``t`` (n,) from the knots ``z`` (K, m)."""
    knots = jnp.arange(z.shape[0]) * design.knot_s
    u = jax.vmap(lambda zk: jnp.interp(t, knots, jnp.tanh(zk)), in_axes=1, out_axes=1)(z)
    ramp = jnp.clip((t - design.quiet_s) / design.knot_s, 0.0, 1.0)
    return design.fraction * u_max * u * ramp[:, None]


def n_knots(design: Design) -> int:
    return int(np.ceil(design.duration_s / design.knot_s)) + 1


def play(vehicle, t, tau, eta0=None, substeps: int = 4, dtype=jnp.float64):
    """The exact motion (eta, nu), (n, 6) each, of ``vehicle`` from rest at ``eta0`` (6,)
    under the force ``tau`` (n, 6) held over each interval of ``t`` (n,)."""
    eta0 = np.zeros(6) if eta0 is None else eta0
    eta, nu = open_loop.simulate_jit(
        vehicle,
        jnp.asarray(eta0, dtype),
        jnp.zeros(6, dtype),
        jnp.asarray(tau[:-1], dtype),
        jnp.asarray(np.diff(t), dtype),
        substeps,
        True,
    )
    return np.asarray(eta, np.float64), np.asarray(nu, np.float64)


def noisy(eta: np.ndarray, position_std: float, attitude_std: float, seed: int) -> np.ndarray:
    """``eta`` (n, 6) with Gaussian noise of the given standard deviations (m, rad)."""
    rng = np.random.default_rng(seed)
    std = np.array([position_std] * 3 + [attitude_std] * 3)
    return eta + rng.standard_normal(eta.shape) * std


def _criterion(model: mdl.Model, z, t, design: Design, u_max, allocation, std, x):
    """-(log det F) + penalties of the plan's knots ``z`` (R, K, m)."""
    dt = jnp.diff(t)
    v = mdl.values(model, x)
    scale = jnp.asarray(mdl.scales(model, mdl.start(model)), x.dtype)

    def run(zr):
        u = schedule(zr, t, design, u_max)
        tau = u if allocation is None else u @ allocation.T

        def poses(delta):
            veh = mdl.apply(model, v + scale * delta)
            zero = jnp.zeros(6, x.dtype)
            return open_loop.simulate(veh, zero, zero, tau[:-1], dt, DESIGN_SUBSTEPS, reverse=True)

        delta = jnp.zeros_like(v)
        eta, nu = poses(delta)
        sens = jax.jacfwd(lambda d: poses(d)[0])(delta)  # (n, 6, P)
        s = (sens / std[None, :, None]).reshape(-1, v.shape[0])
        speed2 = jnp.sum(nu[:, :3] ** 2, axis=1)  # squared: the norm's gradient at rest is NaN
        over = jnp.mean(jax.nn.relu(speed2 - design.max_speed**2))
        tilt = jnp.mean(jax.nn.relu(jnp.abs(eta[:, 4]) - MAX_PITCH) ** 2)
        return s.T @ s, over + tilt

    fims, pens = jax.vmap(run)(z)
    return criterion(jnp.sum(fims, axis=0)) + PENALTY * jnp.sum(pens)


def criterion(fim: jax.Array) -> jax.Array:
    """``sum_j log (F^-1)_jj`` of the information ``fim`` (P, P), through its correlation form
    ``C = D^-1/2 F D^-1/2`` (``(F^-1)_jj = (C^-1)_jj / F_jj``), with a ridge on ``C``: in
    float32 the raw matrix is too ill-conditioned to invert."""
    d = jnp.diag(fim)
    c = fim / jnp.sqrt(jnp.outer(d, d)) + FIM_RIDGE * jnp.eye(fim.shape[0], dtype=fim.dtype)
    chol = jnp.linalg.cholesky(c)
    inv_l = jax.scipy.linalg.solve_triangular(chol, jnp.eye(c.shape[0], dtype=c.dtype), lower=True)
    return jnp.sum(jnp.log(jnp.sum(inv_l**2, axis=0))) - jnp.sum(jnp.log(d))


def limits(design: Design, vehicle, allocation=None, f_max=None, tau_max=None) -> np.ndarray:
    """The inputs' limits: the thrusters' ``f_max`` (k,), or ``tau_max`` (6,) where finite
    ([actuators]) else ``design.tau_max``; the roll and pitch moments at most what the
    vehicle's restoring couple balances at :data:`MAX_TILT` (a larger one turns it over)."""
    if allocation is not None:
        return np.asarray(f_max, np.float64)
    lim = np.asarray(design.tau_max, np.float64)
    if tau_max is not None:
        t = np.broadcast_to(np.asarray(tau_max, np.float64), (6,))
        lim = np.where(np.isfinite(t), t, lim)
    couple = abs(float(mdl.restoring_of(vehicle)[3])) * np.sin(MAX_TILT)
    if couple > 0:
        lim[3:5] = np.minimum(lim[3:5], couple)
    return lim


def optimise(
    model: mdl.Model,
    settings: Identify,
    u_max: np.ndarray,
    allocation=None,
    progress=None,
    dtype=jnp.float32,
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """The plan: ``(t, inputs, history)``: ``t`` (n,), ``inputs`` (R, n, m) and the criterion
    after each Adam step. ``progress(i, value)`` is called after each step."""
    design = settings.design
    m = u_max.shape[0]
    rng = np.random.default_rng(design.seed)
    z = jnp.asarray(START_SCALE * rng.standard_normal((design.logs, n_knots(design), m)), dtype)
    t_design = jnp.asarray(
        np.arange(int(design.duration_s * DESIGN_RATE_HZ) + 1) / DESIGN_RATE_HZ, dtype
    )
    std = jnp.asarray([settings.position_std] * 3 + [settings.attitude_std] * 3, dtype)
    alloc = None if allocation is None else jnp.asarray(allocation, dtype)
    x = jnp.asarray(mdl.unconstrained(model, mdl.start(model)), dtype)
    umax = jnp.asarray(u_max, dtype)
    fn = lambda z: _criterion(model, z, t_design, design, umax, alloc, std, x)  # noqa: E731
    t = times(design)
    if design.iterations == 0:  # the starting plan, scored: no gradient to compile
        value = float(jax.jit(fn)(z))
        if progress is not None:
            progress(0, value)
        inputs = jax.vmap(lambda zr: schedule(zr, jnp.asarray(t, dtype), design, umax))(z)
        return t, np.asarray(inputs, np.float64), [value]
    value_and_grad = jax.jit(jax.value_and_grad(fn))
    opt = optax.adam(design.learning_rate)
    state = opt.init(z)
    history, last, shrink = [], None, 1.0
    for i in range(design.iterations + 1):
        value, grad = value_and_grad(z)
        if not (np.isfinite(float(value)) and bool(jnp.all(jnp.isfinite(grad)))):
            if last is None:
                raise ValueError("identify.design: the starting plan's criterion is not finite")
            # the step went where the simulation does not hold: back, with half the step
            z, state, value, grad = last
            shrink *= 0.5
        last = (z, state, value, grad)
        history.append(float(value))
        if progress is not None:
            progress(i, float(value))
        if i == design.iterations:
            break
        updates, state = opt.update(grad, state, z)
        z = optax.apply_updates(z, jax.tree.map(lambda u, f=shrink: f * u, updates))
    inputs = jax.vmap(lambda zr: schedule(zr, jnp.asarray(t, dtype), design, umax))(z)
    return t, np.asarray(inputs, np.float64), history
