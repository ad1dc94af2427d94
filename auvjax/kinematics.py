"""Kinematics: eta' = J(eta) nu with ZYX Euler angles (paper eq. (1)-(2), Fossen (2021) eq. 2.40).

Functions take one vehicle's pose (6,) or a batch (6, N) (component axis first, see ``layout``).
The products ``J nu`` and ``J^T u`` are written out component by component: tiny matrix products
vectorise badly on CPU, while the written-out form is elementwise over the batch. The sines and
cosines of the attitude are computed once per evaluation (:func:`trig`) and shared by every
consumer (J, J^T, g(eta)).
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple, get_args

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.layout import block, fence, fences, rows

#: |theta| at or beyond this is treated as the Euler-angle singularity (T(eta) blows up as
#: 1/cos(theta)); a rollout flags a member as diverged there, and inputs are rejected.
PITCH_LIMIT = math.pi / 2 - 1e-2

#: How the plant carries its attitude: ZYX Euler angles (the paper's model, singular at
#: theta = +-pi/2) or a unit quaternion (singularity-free; the Euler angles are derived from it).
#: How the paper's law behaves near vertical pitch: docs/attitude.md#the-papers-law-near-theta-pi2.
Attitude = Literal["euler", "quaternion"]
ATTITUDES = get_args(Attitude)


class Trig(NamedTuple):
    """Sines and cosines of the Euler angles (phi, theta, psi) of one pose or a batch.

    sc: (2, 3, *batch), sines in row 0 and cosines in row 1. One array, read by
    :meth:`entries` where it is used: a fence that closes over it then takes one operand, where
    six separate rows would each be copied into a buffer of their own.
    rot: (3, 3, *batch) the rotation matrix R taken from a unit quaternion, or None (R is then
    built from ``sc``). With it, R and g(eta) are exact through theta = +-pi/2, while ``sc``
    still serves the Euler-angle rates T of the controller's J^T.
    """

    sc: jax.Array
    rot: jax.Array | None = None

    def entries(self) -> tuple:
        """(sin phi, cos phi, sin theta, cos theta, sin psi, cos psi), each of shape batch."""
        (sf, st, sp), (cf, ct, cp) = (rows(a) for a in rows(self.sc))
        return sf, cf, st, ct, sp, cp


# sincos: Cody-Waite reduction by pi/2 (pi/2 split into parts whose products with the quadrant
# number are exact) and minimax polynomials on [-pi/4, pi/4]. float64: the constants and
# polynomials of fdlibm's __rem_pio2 (medium range) and __kernel_sin/__kernel_cos; float32: those
# of Cephes' sinf/cosf.
_PIO2_F64 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21)
_SIN_F64 = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_COS_F64 = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)
_PIO2_F32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_SIN_F32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_COS_F32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _horner(z, coeffs):
    out = coeffs[-1]
    for c in coeffs[-2::-1]:
        out = c + z * out
    return out


@jax.custom_jvp
def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(sin x, cos x) elementwise, from multiply-adds only (x float32 or float64).

    XLA:CPU's own sine and cosine cost several times as much per element and were a large share
    of the rollout's time (docs/performance.md#polynomial-sines-and-cosines). Accuracy: within a
    few ulp of the true values for |x| up to ~2^15 rad (float32) / ~2^20 rad (float64), beyond
    which the reduction loses bits gracefully (an error of the order of |x| eps, the uncertainty
    of x itself); NaN and inf give NaN.
    Derivatives use the identities (d sin = cos dx), not the polynomial.
    """
    f64 = x.dtype == jnp.float64
    (c1, c2, c3), ps, pc = (
        (_PIO2_F64, _SIN_F64, _COS_F64) if f64 else (_PIO2_F32, _SIN_F32, _COS_F32)
    )
    k = jnp.round(x * (2.0 / math.pi))
    r = ((x - k * c1) - k * c2) - k * c3
    z = r * r
    s = r + r * z * _horner(z, ps)
    c = 1.0 - 0.5 * z + z * z * _horner(z, pc)
    q = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3, exact in floating point
    odd = (q == 1.0) | (q == 3.0)
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    return jnp.where(q >= 2.0, -sin, sin), jnp.where((q == 1.0) | (q == 2.0), -cos, cos)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    # d sin = cos dx, d cos = -sin dx from the values already computed: differentiating the
    # polynomial instead would add its Horner chain to every tangent and cotangent
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def trig(eta: jax.Array, token=None) -> Trig:
    """:class:`Trig` of the pose eta (6, *batch); ``token``: see :func:`auvjax.layout.fence`."""
    # The polynomial where the trig is fenced (computed once). Unfenced, XLA copies the trig
    # into each consumer fusion, where the polynomial's ~25 operations only lengthen compiles,
    # so XLA's own functions are used there (docs/performance.md#polynomial-sines-and-cosines).
    fn = sincos if fences(token) else (lambda a: (jnp.sin(a), jnp.cos(a)))
    return Trig(fence(lambda: jnp.stack(fn(block(eta, 3, 6))), token))


def _rotation_entries(tr: Trig):
    if tr.rot is not None:
        return tuple(rows(r) for r in rows(tr.rot))
    sf, cf, st, ct, sp, cp = tr.entries()
    return (
        (cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st),
        (sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf),
        (-st, ct * sf, ct * cf),
    )


def _transfer_entries(tr: Trig):
    sf, cf, st, ct, _, _ = tr.entries()
    tt = st / ct
    zero, one = jnp.zeros_like(sf), jnp.ones_like(sf)
    return (
        (one, sf * tt, cf * tt),
        (zero, cf, -sf),
        (zero, sf / ct, cf / ct),
    )


def _stack3(rows) -> jax.Array:
    return jnp.stack([jnp.stack(r) for r in rows])


def rotation(eta: jax.Array) -> jax.Array:
    """R(phi, theta, psi) = Rz(psi) Ry(theta) Rx(phi): body to NED. eta: (6,). Returns (3, 3)."""
    return _stack3(_rotation_entries(trig(eta)))


def transfer(eta: jax.Array) -> jax.Array:
    """T(phi, theta): body angular rates (rad/s) to Euler-angle rates (rad/s). eta: (6,) NED
    pose, m, rad. Returns (3, 3); singular at theta = +-pi/2 (check with :func:`check_pose` or
    the rollout's divergence flag)."""
    return _stack3(_transfer_entries(trig(eta)))


def jacobian(eta: jax.Array) -> jax.Array:
    """J(eta) = blockdiag(R, T), (6, 6): body velocity nu to eta'. eta: (6,) NED pose, m, rad."""
    z = jnp.zeros((3, 3), eta.dtype)
    return jnp.block([[rotation(eta), z], [z, transfer(eta)]])


def _apply(rows, v):
    return [rows[i][0] * v[0] + rows[i][1] * v[1] + rows[i][2] * v[2] for i in range(3)]


def _apply_transpose(rows, v):
    return [rows[0][j] * v[0] + rows[1][j] * v[1] + rows[2][j] * v[2] for j in range(3)]


def eta_dot(eta: jax.Array, nu: jax.Array, tr: Trig | None = None) -> jax.Array:
    """eta' = J(eta) nu (paper eq. (2)), (6, *batch) m/s and rad/s. eta: (6, *batch) NED pose, m,
    rad; nu: (6, *batch) body velocity, m/s and rad/s; tr: ``trig(eta)`` if already computed."""
    tr = trig(eta) if tr is None else tr
    r, t = _rotation_entries(tr), _transfer_entries(tr)
    v = rows(nu)
    return jnp.stack(_apply(r, v[:3]) + _apply(t, v[3:]))


def rotation_apply(tr: Trig, v: jax.Array) -> jax.Array:
    """R v, (3, *batch): a body-frame 3-vector v (3, *batch) in NED coordinates (same unit),
    with R from ``tr`` (its quaternion rotation when it has one)."""
    return jnp.stack(_apply(_rotation_entries(tr), rows(v)))


def jacobian_transpose_apply(eta: jax.Array, u: jax.Array, tr: Trig | None = None) -> jax.Array:
    """J(eta)^T u, (6, *batch): a force/torque u (6, *batch) in NED/Euler coordinates (N, N m)
    mapped to the body frame. eta: (6, *batch) NED pose, m, rad; tr: ``trig(eta)`` if known."""
    tr = trig(eta) if tr is None else tr
    r, t = _rotation_entries(tr), _transfer_entries(tr)
    v = rows(u)
    return jnp.stack(_apply_transpose(r, v[:3]) + _apply_transpose(t, v[3:]))


def rotation_transpose_apply(eta: jax.Array, f: jax.Array, tr: Trig | None = None) -> jax.Array:
    """R(eta)^T f, (3, *batch): an NED 3-vector f (3, *batch) in body coordinates (same unit).
    eta: (6, *batch); tr: ``trig(eta)`` if already computed."""
    tr = trig(eta) if tr is None else tr
    return jnp.stack(_apply_transpose(_rotation_entries(tr), rows(f)))


def near_singular(eta: jax.Array, pitch_limit: float = PITCH_LIMIT) -> jax.Array:
    """True where |theta| >= pitch_limit, rad (traceable; used as a divergence flag).
    eta: (6, *batch) poses, component axis first; returns a bool array of shape batch."""
    return jnp.abs(eta[4]) >= pitch_limit


def check_pose(eta, field: str = "eta0", pitch_limit: float = PITCH_LIMIT) -> np.ndarray:
    """Validate concrete pose(s) (..., 6) at the Python boundary: finite, |theta| < pi/2.

    Returns the poses as a float64 NumPy array; raises ValueError naming ``field``.
    """
    arr = np.asarray(eta, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 6:
        raise ValueError(
            f"{field}: expected 6 values [x, y, z, phi, theta, psi], got shape {arr.shape}"
        )
    bad = ~np.all(np.isfinite(arr), axis=-1)
    if np.any(bad):
        idx = np.flatnonzero(np.atleast_1d(bad))[0]
        raise ValueError(f"{field}: pose must be finite (member {idx})")
    theta = np.abs(arr[..., 4])
    if np.any(theta >= pitch_limit):
        idx = np.flatnonzero(np.atleast_1d(theta >= pitch_limit))[0]
        raise ValueError(
            f"{field}: |theta| must be below pi/2 (Euler singularity; "
            f"limit {pitch_limit:.4f} rad), "
            f"member {idx} has {np.atleast_1d(theta)[idx]:.4f}"
        )
    return arr


# ---- unit quaternions (attitude = "quaternion") -----------------------------------------------
# q = [w, x, y, z] (scalar first), body to NED, component axis first: (4, *batch).


def quat_from_euler(angles: jax.Array) -> jax.Array:
    """The unit quaternion (4, *batch) of ZYX Euler angles (3, *batch) [phi, theta, psi], rad:
    q = q_z(psi) q_y(theta) q_x(phi), so that R(q) = R(phi, theta, psi)."""
    sf, st, sp = rows(jnp.sin(0.5 * angles))
    cf, ct, cp = rows(jnp.cos(0.5 * angles))
    return jnp.stack(
        [
            cf * ct * cp + sf * st * sp,
            sf * ct * cp - cf * st * sp,
            cf * st * cp + sf * ct * sp,
            cf * ct * sp - sf * st * cp,
        ]
    )


def quat_rotation(q: jax.Array) -> jax.Array:
    """R(q), (3, 3, *batch): body to NED, for a unit quaternion q (4, *batch)."""
    w, x, y, z = rows(q)
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def euler_from_rotation(rot: jax.Array) -> jax.Array:
    """ZYX Euler angles (3, *batch) [phi, theta, psi] of a rotation matrix (3, 3, *batch), with
    theta in [-pi/2, pi/2] and phi, psi in (-pi, pi], such that R(phi, theta, psi) = rot.

    theta = atan2(-R31, sqrt(R11^2 + R21^2)) is well conditioned at every attitude (an arcsin
    of R31 is not near theta = +-pi/2). psi = atan2(R21, R11); phi is then taken from the
    entries that stay of order one at vertical pitch, sin(phi) = s(psi) R13 - c(psi) R23 and
    cos(phi) = c(psi) R22 - s(psi) R12, so the three angles rebuild ``rot`` even at
    theta = +-pi/2, where only phi -+ psi is determined and psi is whatever R21, R11 say.
    """
    (r11, r12, r13), (r21, r22, r23), (r31, _, _) = (rows(r) for r in rows(rot))
    psi = jnp.arctan2(r21, r11)
    sp, cp = jnp.sin(psi), jnp.cos(psi)
    return jnp.stack(
        [
            jnp.arctan2(sp * r13 - cp * r23, cp * r22 - sp * r12),
            jnp.arctan2(-r31, jnp.sqrt(r11 * r11 + r21 * r21)),
            psi,
        ]
    )


def quat_rate(q: jax.Array, omega: jax.Array) -> jax.Array:
    """q' = q (x) [0, omega] / 2, (4, *batch): the quaternion's rate for body angular rates
    omega (3, *batch) [p, q, r], rad/s (Fossen (2021) eq. 2.87)."""
    w, x, y, z = rows(q)
    p, qr, r = rows(omega)
    return 0.5 * jnp.stack(
        [
            -x * p - y * qr - z * r,
            w * p + y * r - z * qr,
            w * qr + z * p - x * r,
            w * r + x * qr - y * p,
        ]
    )


def normalize_quat(q: jax.Array) -> jax.Array:
    """q / |q|, (4, *batch): the projection back onto the unit sphere that a rollout applies
    after every step (an integrator keeps |q| = 1 only to its truncation error)."""
    w, x, y, z = rows(q)
    return q / jnp.sqrt(w * w + x * x + y * y + z * z)


def quat_trig(q: jax.Array, token=None) -> tuple[jax.Array, Trig]:
    """(Euler angles (3, *batch), :class:`Trig` with ``rot`` = R(q)) of a unit quaternion q
    (4, *batch): what the closed loop reads in quaternion attitude. ``token``: see
    :func:`auvjax.layout.fence`."""

    def compute():
        rot = quat_rotation(q)
        angles = euler_from_rotation(rot)
        return angles, rot

    angles, rot = fence(compute, token)
    fn = sincos if fences(token) else (lambda a: (jnp.sin(a), jnp.cos(a)))
    return angles, Trig(fence(lambda: jnp.stack(fn(angles)), token), rot)
