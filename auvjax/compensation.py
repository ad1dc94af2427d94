"""Compensation of unknown weight, buoyancy and centre of gravity without velocity measurement.

The restoring force is linear in four parameters (``dynamics.restoring``)::

    theta = [W - B, x_G W - x_B B, y_G W - y_B B, z_G W - z_B B]      (N, N m, N m, N m)
    g(eta) = Y(eta) theta = J(eta)^T Z(eta) theta,   Z = d phi / d eta,
    phi(eta) = -[z, R_31, R_32, R_33]      (the potential P = theta^T phi, NED, z down)

so ``nu^T Y(eta) = d/dt phi(eta)^T``. Two modes (``MODES``) add to the velocity-free controller
(docs/compensation.md has the derivation and the conditions):

``integral``
    the model-free baseline: ``u += iota`` with ``iota' = K_i tanh(Lambda eb)`` (6 rows, earth
    and Euler coordinates), held inside ``|iota_i| <= iota_max_i`` by conditional integration
    (:func:`anti_windup`: the outward rate fades to zero over the last ``SOFT_BAND`` fraction of
    the bound).
``adaptive``
    the controller applies ``Y(eta) theta_app`` instead of the nominal ``g(eta)``, with
    ``theta_app = soft_clip(theta_hat)`` (:func:`soft_clip`, inside the box
    ``theta_nom +- theta_bound`` by construction) and::

        theta_hat = chi - Gamma phi(eta)
        chi'      = anti_windup(-beta Gamma Z(eta)^T tanh(Lambda eb)
                                - sigma P (theta_hat - theta_nom))

    The update ``theta_hat' = -Gamma Z^T (eta' + beta tanh(Lambda eb))`` would need the velocity;
    its velocity term is a total derivative and is carried by ``-Gamma phi(eta)``, so only the
    pose is read. ``chi(0) = theta_nom + Gamma phi(eta_d)``: the estimate equals the nominal
    parameters at the target pose.

    The last term is leakage (sigma-modification), ``sigma`` >= 0 in 1/s (``sigma = 0``, the
    default, is the law without it, bit for bit). ``leakage`` picks P: "unexcited" (default)
    ``P = n n^T Gamma^-1 / (n^T Gamma^-1 n)``, the projection onto the one combination
    ``n = (0, R_31, R_32, R_33)(eta_d)`` of theta that the target pose does not excite
    (:func:`unexcited_direction`, ``Z(eta_d) n = 0``), so that at rest at the target the leakage
    leaves no bias; "full" ``P = I``, the classical sigma-modification, which biases every
    direction. Noisy sensing drives theta_hat along n, where nothing pulls it back without
    leakage (docs/compensation.md has the measurement and the bound).

Pure functions; the state (``chi`` (4, *batch) or ``iota`` (6, *batch)) rides in the rollout's
scan carry (``closed_loop.State.comp``), component axis first like every other state.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, get_args

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import kinematics
from auvjax.layout import columns, rows
from auvjax.vehicle import Vehicle

Mode = Literal["none", "integral", "adaptive"]
MODES = get_args(Mode)
Leakage = Literal["unexcited", "full"]
LEAKAGES = get_args(Leakage)
#: Number of restoring parameters theta.
N_THETA = 4
#: Fraction of each bound over which :func:`soft_clip` bends and :func:`anti_windup` fades.
SOFT_BAND = 0.25


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Compensation:
    """Gains of the compensation; ``mode`` (static) is "integral" or "adaptive".

    gamma: (4,) adaptation gains Gamma (N/m for W - B, N m for the moments).  beta: () weight
    of the pose-error term of the update, 1/s.  theta_bound: (4,) half-widths of the
    projection box about the nominal theta, N and N m.  k_i: (6,) integral gains, N/s and
    N m/s.  iota_max: (6,) bound of the integral force, N and N m.  sigma: () leakage rate of
    the estimate towards theta_nom, 1/s (0: no leakage).  leakage (static): "unexcited" (only
    along the direction the target pose does not excite) or "full" (every direction).
    """

    gamma: jax.Array
    beta: jax.Array
    theta_bound: jax.Array
    k_i: jax.Array
    iota_max: jax.Array
    sigma: jax.Array
    mode: str = dataclasses.field(default="adaptive", metadata=dict(static=True))
    leakage: str = dataclasses.field(default="unexcited", metadata=dict(static=True))


def _positive(key: str, val: Any, n: int, strict: bool = True) -> np.ndarray:
    arr = np.asarray(val, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.shape != (n,):
        raise ValueError(f"{key}: expected a number or {n} values, got shape {arr.shape}")
    bad = arr <= 0 if strict else arr < 0
    if not np.all(np.isfinite(arr)) or np.any(bad):
        raise ValueError(
            f"{key}: must be {'positive' if strict else '>= 0'} and finite, got {arr.tolist()}"
        )
    return arr


def make_compensation(
    mode: Mode,
    gamma: Any = (2000.0, 200.0, 200.0, 200.0),
    beta: Any = 0.025,
    theta_bound: Any = (800.0, 50.0, 50.0, 50.0),
    k_i: Any = 20.0,
    iota_max: Any = (800.0, 800.0, 800.0, 50.0, 50.0, 50.0),
    sigma: Any = 0.0,
    leakage: Leakage = "unexcited",
    dtype: Any = None,
) -> Compensation | None:
    """Validated :class:`Compensation`, or None for ``mode = "none"`` (the controller is then
    exactly the uncompensated one)."""
    if mode not in MODES:
        raise ValueError(f"compensation: unknown mode {mode!r} (expected one of {MODES})")
    if mode == "none":
        return None
    dt = jnp.result_type(float) if dtype is None else dtype
    b = np.asarray(beta, dtype=np.float64)
    if b.shape != () or not np.isfinite(b) or b < 0:
        raise ValueError(f"beta: must be a finite scalar >= 0, got {beta!r}")
    sg = np.asarray(sigma, dtype=np.float64)
    if sg.shape != () or not np.isfinite(sg) or sg < 0:
        raise ValueError(f"sigma: must be a finite scalar >= 0, got {sigma!r}")
    if leakage not in LEAKAGES:
        raise ValueError(f"leakage: unknown {leakage!r} (expected one of {LEAKAGES})")
    arrays = dict(
        gamma=_positive("gamma", gamma, N_THETA),
        theta_bound=_positive("theta_bound", theta_bound, N_THETA),
        k_i=_positive("k_i", k_i, 6),
        iota_max=_positive("iota_max", iota_max, 6),
    )
    return Compensation(
        beta=jnp.asarray(b, dt),
        sigma=jnp.asarray(sg, dt),
        mode=mode,
        leakage=leakage,
        **{k: jnp.asarray(v, dt) for k, v in arrays.items()},
    )


def theta_of(vehicle: Vehicle) -> jax.Array:
    """theta = [W - B, x_G W - x_B B, y_G W - y_B B, z_G W - z_B B], (4,), N and N m."""
    w, b = vehicle.weight, vehicle.buoyancy
    return jnp.stack([w - b, *(vehicle.r_g[i] * w - vehicle.r_b[i] * b for i in range(3))])


def _third_row(tr: kinematics.Trig):
    """(R_31, R_32, R_33), each of shape batch (exact from a quaternion when ``tr`` has one)."""
    if tr.rot is not None:
        return rows(rows(tr.rot)[2])
    sf, cf, st, ct, _, _ = tr.entries()
    return -st, ct * sf, ct * cf


def potential_basis(eta: jax.Array, tr: kinematics.Trig | None = None) -> jax.Array:
    """phi(eta) = -[z, R_31, R_32, R_33], (4, *batch): P(eta) = theta^T phi(eta) is the
    potential of g(eta) (nu^T g = dP/dt). eta: (6, *batch) NED pose, m and rad."""
    tr = kinematics.trig(eta) if tr is None else tr
    r31, r32, r33 = _third_row(tr)
    return jnp.stack([-rows(eta)[2], -r31, -r32, -r33])


def unexcited_direction(eta_d: jax.Array) -> jax.Array:
    """n = (0, R_31, R_32, R_33)(eta_d), (4, *batch), unit: the combination of theta that the
    pose ``eta_d`` does not excite, ``Z(eta_d) n = 0`` (a CG offset along the body-frame
    vertical makes no moment at that attitude; ``restoring(n, eta_d) = 0``)."""
    phi = potential_basis(eta_d)
    return jnp.concatenate([jnp.zeros_like(phi[:1]), -phi[1:]])


def leak(comp: Compensation, model: Vehicle, theta_hat: jax.Array, eta_d: jax.Array) -> jax.Array:
    """P (theta_hat - theta_nom), (4, *batch): what the leakage pulls back at rate sigma.
    "full": P = I; "unexcited": P = n n^T Gamma^-1 / (n^T Gamma^-1 n) with n =
    :func:`unexcited_direction` (eta_d), the projection onto n along the directions Gamma Z^T s
    can take at the target (``Gamma^-1 P`` is symmetric, so the leakage's part of W' is
    ``-sigma theta~^T Gamma^-1 P (theta_hat - theta_nom)``)."""
    e = theta_hat - columns(theta_of(model).astype(theta_hat.dtype), theta_hat)
    if comp.leakage == "full":
        return e
    n = columns(unexcited_direction(eta_d.astype(theta_hat.dtype)), theta_hat)
    w = n / columns(comp.gamma, theta_hat)  # Gamma^-1 n
    return n * (jnp.sum(w * e, axis=0) / jnp.sum(w * n, axis=0))


def restoring(theta: jax.Array, eta: jax.Array, tr: kinematics.Trig | None = None) -> jax.Array:
    """Y(eta) theta, (6, *batch) body frame, N and N m: g(eta) of the parameters ``theta``
    ((4,) or (4, *batch)); equals ``dynamics.restoring`` for ``theta_of(vehicle)``."""
    tr = kinematics.trig(eta) if tr is None else tr
    r31, r32, r33 = _third_row(tr)
    t = rows(theta)
    return jnp.stack(
        [
            -t[0] * r31,
            -t[0] * r32,
            -t[0] * r33,
            -t[2] * r33 + t[3] * r32,
            -t[3] * r31 + t[1] * r33,
            -t[1] * r32 + t[2] * r31,
        ]
    )


def regressor_transpose_apply(
    eta: jax.Array, s: jax.Array, tr: kinematics.Trig | None = None
) -> jax.Array:
    """Z(eta)^T s, (4, *batch), with Z = d phi / d eta (6 x 4; only its z, phi, theta rows are
    non-zero). s: (6, *batch) in earth and Euler coordinates. Euler angles of ``tr``."""
    tr = kinematics.trig(eta) if tr is None else tr
    sf, cf, st, ct, _, _ = tr.entries()
    v = rows(s)
    return jnp.stack(
        [
            -v[2],
            ct * v[4],
            -ct * cf * v[3] + st * sf * v[4],
            ct * sf * v[3] + st * cf * v[4],
        ]
    )


def soft_clip(x: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """x inside [a, b] = [lo + m, hi - m] (m = SOFT_BAND (hi - lo) / 2), bent smoothly (C^2)
    beyond: b + m tanh((x - b) / m) above, a + m tanh((x - a) / m) below; inside [lo, hi] and
    increasing (strictly until tanh rounds to 1, about 19 m past b in float64). x, lo, hi
    broadcast. Its antiderivative is ``lyapunov.soft_clip_integral``."""
    m = SOFT_BAND * 0.5 * (hi - lo)
    a, b = lo + m, hi - m
    up = b + m * jnp.tanh((jnp.maximum(x, b) - b) / m)
    down = a + m * jnp.tanh((jnp.minimum(x, a) - a) / m)
    return jnp.where(x > b, up, jnp.where(x < a, down, x))


def anti_windup(rate: jax.Array, x: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Conditional integration: ``rate`` with its outward part faded out near the bounds.

    Where ``rate`` pushes x up and x is past b = hi - m (m = SOFT_BAND (hi - lo) / 2), it is
    scaled by 1 - min((x - b) / m, 1), zero from x = hi on; likewise below a = lo + m. Inward
    rates pass unchanged. Continuous in (rate, x)."""
    m = SOFT_BAND * 0.5 * (hi - lo)
    up = jnp.clip((x - (hi - m)) / m, 0.0, 1.0)
    down = jnp.clip(((lo + m) - x) / m, 0.0, 1.0)
    fade = jnp.where(rate > 0, 1.0 - up, 1.0 - down)
    return rate * fade


def box(comp: Compensation, model: Vehicle) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(theta_nom, lo, hi), each (4,): the model's theta and the projection box about it."""
    nom = theta_of(model)
    return nom, nom - comp.theta_bound, nom + comp.theta_bound


def init(
    comp: Compensation | None, model: Vehicle, eta_d: jax.Array, eta0: jax.Array
) -> jax.Array | None:
    """Initial compensation state: ``chi(0) = theta_nom + Gamma phi(eta_d)`` (4, *batch) for
    "adaptive", ``iota(0) = 0`` (6, *batch) for "integral", None without compensation.
    eta_d: (6,) target pose; eta0: (6, *batch) initial pose (gives the batch shape)."""
    if comp is None:
        return None
    if comp.mode == "integral":
        return jnp.zeros_like(eta0)
    nom = columns(theta_of(model).astype(eta0.dtype), eta0)
    phi_d = columns(potential_basis(eta_d.astype(eta0.dtype)), eta0)
    chi = nom + columns(comp.gamma, eta0) * phi_d  # gamma (4,) or (4, *batch) (tuning members)
    return jnp.broadcast_to(chi, (N_THETA, *jnp.shape(eta0)[1:]))


def estimate(
    comp: Compensation, eta: jax.Array, chi: jax.Array, tr: kinematics.Trig | None = None
) -> jax.Array:
    """theta_hat = chi - Gamma phi(eta), (4, *batch) (not yet projected)."""
    return chi - columns(comp.gamma, eta) * potential_basis(eta, tr)


def applied(comp: Compensation, model: Vehicle, theta_hat: jax.Array) -> jax.Array:
    """theta_app = soft_clip(theta_hat) inside the box (4, *batch): what the controller uses."""
    _, lo, hi = box(comp, model)
    return soft_clip(theta_hat, columns(lo, theta_hat), columns(hi, theta_hat))


def restoring_estimate(
    comp: Compensation,
    model: Vehicle,
    eta: jax.Array,
    chi: jax.Array,
    tr: kinematics.Trig | None = None,
) -> jax.Array:
    """Y(eta) theta_app, (6, *batch): the restoring force the adaptive controller compensates."""
    tr = kinematics.trig(eta) if tr is None else tr
    return restoring(applied(comp, model, estimate(comp, eta, chi, tr)), eta, tr)


def rate(
    comp: Compensation | None,
    model: Vehicle,
    eta: jax.Array,
    s: jax.Array,
    xc: jax.Array | None,
    tr: kinematics.Trig | None = None,
    eta_d: jax.Array | None = None,
) -> jax.Array | None:
    """The compensation state's derivative from the measured pose only. s: (6, *batch) the
    position-error feedback tanh(Lambda eb). "adaptive": chi' = anti_windup(-beta Gamma Z^T s
    - sigma P (theta_hat - theta_nom)) (4, *batch), faded where theta_hat leaves the box
    outward (P: :func:`leak`; eta_d (6,), the target pose, is needed for "unexcited" leakage);
    "integral": iota' = anti_windup(K_i s) (6, *batch) inside +-iota_max. None without
    compensation."""
    if comp is None:
        return None
    if comp.mode == "integral":
        lim = columns(comp.iota_max, xc)
        return anti_windup(columns(comp.k_i, s) * s, xc, -lim, lim)
    tr = kinematics.trig(eta) if tr is None else tr
    _, lo, hi = box(comp, model)
    g = columns(comp.gamma, xc)
    raw = -comp.beta * g * regressor_transpose_apply(eta, s, tr)
    theta_hat = estimate(comp, eta, xc, tr)
    if comp.leakage == "unexcited" and eta_d is None:
        raise ValueError('compensation.rate: "unexcited" leakage needs the target pose eta_d')
    # sigma = 0: raw - 0 * (finite) is raw, so the law without leakage is unchanged bit for bit
    raw = raw - comp.sigma * leak(comp, model, theta_hat, eta_d)
    return anti_windup(raw, theta_hat, columns(lo, xc), columns(hi, xc))
