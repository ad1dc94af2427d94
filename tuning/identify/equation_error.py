"""The baseline a user tries first: equation-error least squares on the regressor form.

Velocities and accelerations come from the logged poses by differentiation: a local polynomial
of degree ``DEGREE`` fitted over a window of ``window_s`` seconds about each sample
(Savitzky-Golay; at the ends the first and last windows' polynomials), ``eta' -> nu =
J(eta)^-1 eta'`` and ``nu'`` differentiated again the same way. The model's force is linear in
every parameter group of ``tuning.identify.model`` (added mass in ``M nu'`` and ``C_A(nu) nu``,
drag, the restoring ``Y(eta) theta``, inertia, thrust gains), so with

    e_k(v) = M(v) nu'_k + C(v, nu_k) nu_k + D(v, nu_k) nu_k + g(v, eta_k) - tau_k(v)

(``tau_k`` the mean of the forces held before and after the sample, :func:`held_mean`)

the fit is one linear least squares, ``min_v sum_k |W e_k(v)|^2`` with each axis divided by
the spread of its logged force (``W``); its columns are ``de/dv`` (exact: ``e`` is affine in v).
The values are then placed inside the model's boxes, so that the result is a vehicle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import dynamics, kinematics
from tuning.identify import model as mdl

#: Degree of the local polynomial of the differentiator.
DEGREE = 3
#: Window of the differentiator, s (``identify.smooth_s`` by default; docs/identify.md has the
#: baseline's error against it: shorter passes the pose noise into the accelerations, longer
#: smooths the motion away).
WINDOW_S = 1.2
#: Window of the segments' first velocity guesses, s: short, so that a transient (a closed
#: loop's first seconds) keeps its speed; Gauss-Newton refines the guess.
GUESS_WINDOW_S = 0.4


def _weights(offsets: np.ndarray, h: float, degree: int) -> np.ndarray:
    """Rows: the value, first and second derivative at 0 of the least-squares polynomial
    through samples at ``offsets`` (in samples), per unit spacing ``h`` s."""
    v = np.vander(offsets.astype(np.float64), degree + 1, increasing=True)
    pinv = np.linalg.pinv(v)
    return np.stack([pinv[0], pinv[1] / h, 2.0 * pinv[2] / h**2])


def differentiate(t: np.ndarray, y: np.ndarray, window_s: float = WINDOW_S) -> tuple:
    """(smoothed y, y', y'') of samples ``y`` (n, c) at times ``t`` (n,), float64; the median
    spacing sets the window (a non-uniform log is differentiated as if uniform at it)."""
    n = t.shape[0]
    h = float(np.median(np.diff(t)))
    half = max(DEGREE // 2 + 1, int(round(window_s / h / 2)))
    half = min(half, (n - 1) // 2)
    if 2 * half + 1 <= DEGREE:
        raise ValueError(f"too few samples ({n}) to differentiate")
    out = np.zeros((3,) + y.shape)
    centre = _weights(np.arange(-half, half + 1), h, DEGREE)
    for k in range(n):
        a = min(max(k - half, 0), n - 2 * half - 1)
        w = centre if a == k - half else _weights(np.arange(a, a + 2 * half + 1) - k, h, DEGREE)
        out[:, k] = w @ y[a : a + 2 * half + 1]
    return out[0], out[1], out[2]


#: Window of :func:`noise_std`'s local cubic, s: short, so that the motion is a cubic across it.
NOISE_WINDOW_S = 0.2


def noise_std(logs, window_s: float = NOISE_WINDOW_S) -> np.ndarray:
    """The logged poses' noise (6,), m and rad, estimated from the logs alone: the residual
    of each sample from the local cubic through its neighbours (interior samples), whose
    variance is ``sigma^2 (1 - w0)`` for a least-squares smoother with centre weight ``w0``."""
    sq, n = np.zeros(6), 0
    for log in logs:
        h = float(np.median(np.diff(log.t)))
        half = max(DEGREE // 2 + 1, int(round(window_s / h / 2)))
        w = _weights(np.arange(-half, half + 1), h, DEGREE)[0]
        k = log.eta.shape[0] - 2 * half
        if k <= 0:
            continue
        smooth = sum(w[j] * log.eta[j : j + k] for j in range(2 * half + 1))
        res = log.eta[half : half + k] - smooth
        sq += np.sum(res**2, axis=0) / (1.0 - w[half])
        n += k
    return np.sqrt(sq / max(n, 1))


#: J(eta) of every sample in one program (op by op, the vmap dispatched and compiled each of
#: its many small operations on its own).
_jacobians = jax.jit(jax.vmap(kinematics.jacobian))


def body_velocity(eta: np.ndarray, eta_dot: np.ndarray) -> np.ndarray:
    """nu = J(eta)^-1 eta' (n, 6), float64 (J in the float JAX has: x64 or not)."""
    jac = np.asarray(_jacobians(jnp.asarray(eta)), np.float64)
    return np.linalg.solve(jac, eta_dot[..., None])[..., 0]


def velocities(log, window_s: float = WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """(nu, nu') (n, 6) each of a log (``auvjax.io.logs.Log``) from its poses."""
    _, eta_dot, _ = differentiate(log.t, log.eta, window_s)
    nu = body_velocity(log.eta, eta_dot)
    nu_s, nu_dot, _ = differentiate(log.t, nu, window_s)
    return nu_s, nu_dot


def held_mean(force) -> np.ndarray:
    """The force a two-sided derivative at each sample sees: a log's force is held over the
    interval after its sample (``auvjax.open_loop``), so the acceleration at ``t_k`` is the
    mean of those under ``f_k-1`` and ``f_k``; the model is affine in the force, hence the
    mean force ``(f_k-1 + f_k) / 2`` (``f_0`` at the first sample)."""
    f = np.asarray(force, np.float64)
    return np.concatenate([f[:1], 0.5 * (f[:-1] + f[1:])])


def _residual(model: mdl.Model, allocation, v, eta, nu, nu_dot, force):
    """e(v) of one sample (6,): the model's force minus the logged one."""
    veh = mdl.apply(model, v)
    m = dynamics.mass_matrix(veh)
    c = jnp.stack(dynamics.coriolis_force(dynamics.rigid_body_mass(veh), nu)) + jnp.stack(
        dynamics.coriolis_force(veh.m_a, nu)
    )
    tau = force
    if allocation is not None:
        tau = (force * mdl.thrust_gains(model, v)) @ jnp.asarray(allocation, v.dtype).T
    return m @ nu_dot + c + dynamics.damping_force(veh, nu) + dynamics.restoring(veh, eta) - tau


def fit(model: mdl.Model, logs, forces, allocation=None, window_s: float = WINDOW_S) -> dict:
    """The equation-error estimate over ``logs`` and their ``forces`` ((n, F) each).

    Returns ``values`` (P,) placed inside the boxes, ``raw`` (P,) the least-squares solution
    itself (it may be negative or out of its box: printed, never simulated), and
    ``outside`` the names of the parameters that were moved into their box."""
    rows = [[], [], [], []]
    for log, f in zip(logs, forces, strict=True):
        nu, nu_dot = velocities(log, window_s)
        for part, a in zip(rows, (log.eta, nu, nu_dot, held_mean(f)), strict=True):
            part.append(np.asarray(a, np.float64))
    eta, nu, nu_dot, force = (jnp.asarray(np.concatenate(p)) for p in rows)
    v0 = jnp.asarray(mdl.start(model), eta.dtype)
    e = lambda v, *s: _residual(model, allocation, v, *s)  # noqa: E731

    @jax.jit  # one program for the residuals and their Jacobian (op by op: some 10 s)
    def linear(v, *samples):
        return jax.vmap(lambda *s: e(v, *s))(*samples), jax.vmap(lambda *s: jax.jacfwd(e)(v, *s))(
            *samples
        )

    e0, jac = linear(v0, eta, nu, nu_dot, force)
    tau = force if allocation is None else force @ np.asarray(allocation).T  # (jnp array)
    scale = np.maximum(np.std(np.asarray(tau), axis=0), 1e-9)
    a = (np.asarray(jac) / scale[None, :, None]).reshape(-1, model.size)
    b = (np.asarray(e0) / scale[None, :]).reshape(-1)
    col = np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    dv = np.linalg.lstsq(a / col, -b, rcond=None)[0] / col
    raw = np.asarray(v0, np.float64) + dv
    lo = np.array([p.lo for p in model.params])
    hi = np.array([p.hi for p in model.params])
    inside = np.clip(raw, lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
    outside = [p.name for p, r, c in zip(model.params, raw, inside, strict=True) if r != c]
    return dict(values=inside, raw=raw, outside=outside)
