"""Position sensing: Gaussian noise, a sensor slower than the integration step, zero-order hold.

A :class:`Sensor` samples the pose every ``period`` integration steps (sensor rate =
1 / (period dt)) and adds zero-mean Gaussian noise; the controller sees the held sample until the
next one (zero-order hold). The noise is drawn from a PRNG key carried per Monte-Carlo member in
the closed-loop state (``State.held.key``), folded with the step index, so a member's noise does
not depend on the batch it runs in, and the same key gives the same noise to every control law
(the sensing comparison runs the laws on identical noise).

For the measured-velocity comparison law a velocity measurement is also produced, either from a
velocity sensor with its own Gaussian noise (``velocity="sensor"``), or from finite differences of
consecutive noisy pose samples (``velocity="difference"``), ``nu = J(eta)^-1 (eta_k - eta_{k-1}) /
T_s`` with the angle differences wrapped to (-pi, pi].

Sampling is discrete: it happens in the rollout step (:func:`sample`), never in the continuous
right-hand side, which sees the held measurement as a constant within the step.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import kinematics
from auvjax.layout import columns, per_member

VelocitySource = Literal["sensor", "difference"]
VELOCITY_SOURCES = get_args(VelocitySource)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Sensor:
    """Noisy, slow pose (and velocity) measurement.

    eta_std: (6,) standard deviation of the pose noise [x, y, z (m), phi, theta, psi (rad)].
    nu_std: (6,) standard deviation of the velocity-sensor noise (m/s, rad/s).
    period: static, integration steps between samples (1 = every step).
    velocity: static, "sensor" or "difference" (source of the measured velocity).
    """

    eta_std: jax.Array
    nu_std: jax.Array
    period: int = dataclasses.field(default=1, metadata=dict(static=True))
    velocity: str = dataclasses.field(default="sensor", metadata=dict(static=True))


def _std(name: str, value: Any, n: int) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    a = np.full(n, float(a)) if a.ndim == 0 else a
    if a.shape != (n,) or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"sensing.{name}: expected a scalar or {n} finite values >= 0, got {a}")
    return a


def period_steps(rate: float, dt: float) -> int:
    """Steps between samples for a sensor rate (Hz) and step dt (s); 0 or inf rate = every step.

    The sensor period 1/rate must be an integer multiple of dt (ValueError otherwise).
    """
    if rate is None or rate == 0 or math.isinf(rate):
        return 1
    if not rate > 0:
        raise ValueError(f"sensing.rate: must be positive (Hz), got {rate!r}")
    ratio = 1.0 / (rate * dt)
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-6 * max(1.0, ratio):
        raise ValueError(
            f"sensing.rate: the sensor period 1/{rate} s must be a whole number (>= 1) of "
            f"integration steps dt = {dt} s"
        )
    return int(n)


def make_sensor(
    position_std: Any = 0.0,
    attitude_std: Any = 0.0,
    velocity_std: Any = 0.0,
    angular_rate_std: Any = 0.0,
    period: int = 1,
    velocity: VelocitySource = "sensor",
    dtype: Any = None,
) -> Sensor:
    """Validated :class:`Sensor`; stds are scalars or 3-vectors, ``period`` in steps."""
    if velocity not in VELOCITY_SOURCES:
        raise ValueError(
            f"sensing.velocity: unknown source {velocity!r} (expected one of {VELOCITY_SOURCES})"
        )
    if not isinstance(period, int | np.integer) or period < 1:
        raise ValueError(f"sensing.period: expected a whole number of steps >= 1, got {period!r}")
    eta_std = np.concatenate(
        [_std("position_std", position_std, 3), _std("attitude_std", attitude_std, 3)]
    )
    nu_std = np.concatenate(
        [_std("velocity_std", velocity_std, 3), _std("angular_rate_std", angular_rate_std, 3)]
    )
    dt = jnp.result_type(float) if dtype is None else dtype
    return Sensor(jnp.asarray(eta_std, dt), jnp.asarray(nu_std, dt), int(period), velocity)


def member_keys(seed: int, n: int) -> jax.Array:
    """n independent raw PRNG keys (n, 2) uint32, one per Monte-Carlo member."""
    return jax.random.split(jax.random.PRNGKey(seed), n)


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle(s) wrapped to [-pi, pi)."""
    return jnp.mod(a + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def inverse_jacobian_apply(eta: jax.Array, eta_dot: jax.Array) -> jax.Array:
    """nu = J(eta)^-1 eta' (6,): R^T for the position rates, T^-1 for the Euler-angle rates.

    T^-1 = [[1, 0, -s(th)], [0, c(phi), c(th) s(phi)], [0, -s(phi), c(th) c(phi)]]
    (Fossen (2021) eq. 2.31, inverted).
    """
    v = kinematics.rotation_transpose_apply(eta, eta_dot[:3])
    phi, th = eta[3], eta[4]
    sf, cf, st, ct = jnp.sin(phi), jnp.cos(phi), jnp.sin(th), jnp.cos(th)
    d = eta_dot[3:]
    w = jnp.stack([d[0] - st * d[2], cf * d[1] + ct * sf * d[2], -sf * d[1] + ct * cf * d[2]])
    return jnp.concatenate([v, w])


def sample(
    sensor: Sensor,
    key: jax.Array,
    k: jax.Array,
    dt: jax.Array,
    eta: jax.Array,
    nu: jax.Array,
    held_eta: jax.Array,
    held_nu: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """The held (pose, velocity) measurement after step index ``k`` is reached.

    A new sample is taken when ``k`` is a multiple of ``period``; otherwise the held values are
    returned unchanged (zero-order hold). eta, nu: (6, *batch) true state at step k (component
    axis first, see ``layout``). key: this member's raw key (2, *batch). k: () step index, the
    same for every member. Returns (eta_meas (6, *batch), nu_meas (6, *batch)). The first finite
    difference (k = 0) has no previous sample and returns the held velocity (the initial
    velocity).

    The noise is drawn only on the steps that sample (a conditional on ``k``; the draws are
    the dearest part of a noisy step): the held values are the same as drawing every step
    (docs/realistic-performance.md). Each member draws from its own key
    (``layout.per_member``), in a batch as alone.
    """

    def draw(key):
        k_pose, k_vel = jax.random.split(jax.random.fold_in(key, k))
        n_pose = jax.random.normal(k_pose, (6,), eta.dtype)
        if sensor.velocity != "sensor":
            return n_pose, None
        return n_pose, jax.random.normal(k_vel, (6,), nu.dtype)

    def new_sample():
        n_pose, n_vel = per_member(draw, key)
        eta_new = eta + columns(sensor.eta_std, eta) * n_pose
        if sensor.velocity == "sensor":
            return eta_new, nu + columns(sensor.nu_std, nu) * n_vel
        t_s = sensor.period * dt
        d = jnp.concatenate([eta_new[:3] - held_eta[:3], wrap_angle(eta_new[3:] - held_eta[3:])])
        return eta_new, jnp.where(k == 0, held_nu, inverse_jacobian_apply(eta_new, d / t_s))

    if sensor.period == 1:
        return new_sample()
    return jax.lax.cond((k % sensor.period) == 0, new_sample, lambda: (held_eta, held_nu))
