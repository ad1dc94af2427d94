"""Independent plain-NumPy reference implementation of the auvjax model and controller.

Written only from the equations of the model as the documentation states it (docs/model.md)
and of the paper
"Region Reaching Controller for Autonomous Underwater Vehicle without Velocity Measurement"; it
imports nothing from ``auvjax`` and nothing from JAX, so that it can serve as an independent
check of the JAX implementation (the tests' oracle, so it lives with them, not in the package)
and as the NumPy throughput baseline of ``benchmarks/numpy_baseline.py``.

Everything is float64 and SI (m, rad, kg, N, N m, s).

Conventions (docs/model.md):

- ``eta = [x, y, z, phi, theta, psi]``: pose in the earth-fixed NED frame (z down), ZYX Euler
  angles; m, rad.
- ``nu = [u, v, w, p, q, r]``: body-frame velocity; m/s, rad/s.
- ``tau``: body-frame generalised force; N, N m.
- ``zf``: filter state, ``eps = zf + K eb`` with ``eb = eta - eta_d``.
- Closed-loop state ``x = concat(eta, nu, zf)``, shape (18,).

The single-state functions build the 6x6 matrices plainly (``np.block``) for clarity; the batched
right-hand side used by :func:`simulate_batch` is written separately with broadcasting over a
leading batch axis, so that comparing the two is itself a check.
"""

import numpy as np

LAWS = ("passive", "printed", "measured")
INNER_FORMS = ("printed", "repulsive")

# |cos(theta)| below this means the Euler-angle transfer matrix T is numerically singular
# (|theta| within about 1e-6 rad of pi/2); the model asks to report this, not return garbage.
COS_THETA_MIN = 1e-6

# The paper's numbers (it gives m, r_G, rho, rho_v, g; the rest: assumptions, docs/model.md).
ODIN_MASS = 125.0  # kg
ODIN_R_G = (0.0, 0.0, 0.05)  # m, centre of gravity in the body frame
ODIN_R_B = (0.0, 0.0, 0.0)  # m, sphere centre = body origin
RHO_WATER = 1000.0  # kg/m^3
RHO_VEHICLE = 965.0  # kg/m^3
GRAVITY = 9.81  # m/s^2
# Assumed (docs/model.md): sphere drag coefficient, linear drag from appendages/thrusters and a
# rotational quadratic drag, chosen so that D(nu) is strictly positive definite (paper Property 3).
DRAG_COEFFICIENT = 0.5
D_LIN_ASSUMED = (5.0, 5.0, 5.0, 1.0, 1.0, 1.0)  # N s/m (rows 0-2), N m s/rad (rows 3-5)
D_QUAD_ROT_ASSUMED = 4.0  # N m s^2/rad^2

# Measured-velocity law (docs/model.md): the paper gives no velocity gain; 100 on all axes is this
# reference's documented default (N s/m on translation, N m s/rad on rotation).
K_NU_DEFAULT = 100.0


def odin_params() -> dict:
    """ODIN modelled as a sphere (docs/model.md); every derived value is computed from the
    paper's numbers.

    Returns a dict:
        mass: float, kg.
        r_g: (3,) centre of gravity in the body frame, m.
        r_b: (3,) centre of buoyancy in the body frame, m.
        i_g: (3,3) inertia about the CG, kg m^2 (solid sphere, (2/5) m a^2 I3).
        m_a: (6,6) added mass, potential flow around a sphere (rho V / 2 on translation only).
        d_lin: (6,) diagonal linear drag (assumed).
        d_quad: (6,) diagonal quadratic drag: rho Cd pi a^2 / 2 on translation, 4 on rotation.
        volume: float, displaced volume m / rho_v, m^3.
        rho: float, water density, kg/m^3.
        gravity: float, m/s^2.
        W: float, weight m g, N.
        B: float, buoyancy rho g V, N.
    """
    mass = ODIN_MASS
    volume = mass / RHO_VEHICLE
    radius = (3.0 * volume / (4.0 * np.pi)) ** (1.0 / 3.0)
    i_g = 0.4 * mass * radius**2 * np.eye(3)
    added = RHO_WATER * volume / 2.0
    m_a = np.diag([added, added, added, 0.0, 0.0, 0.0])
    q_trans = RHO_WATER * DRAG_COEFFICIENT * np.pi * radius**2 / 2.0
    return {
        "mass": mass,
        "r_g": np.array(ODIN_R_G, dtype=float),
        "r_b": np.array(ODIN_R_B, dtype=float),
        "i_g": i_g,
        "m_a": m_a,
        "d_lin": np.array(D_LIN_ASSUMED, dtype=float),
        "d_quad": np.array([q_trans] * 3 + [D_QUAD_ROT_ASSUMED] * 3, dtype=float),
        "volume": volume,
        "rho": RHO_WATER,
        "gravity": GRAVITY,
        "W": mass * GRAVITY,
        "B": RHO_WATER * GRAVITY * volume,
    }


def skew(a) -> np.ndarray:
    """Cross-product matrix S(a), (3,3), such that S(a) b = a x b for a, b (3,)."""
    a = np.asarray(a, dtype=float)
    return np.array(
        [
            [0.0, -a[2], a[1]],
            [a[2], 0.0, -a[0]],
            [-a[1], a[0], 0.0],
        ]
    )


def rotation(eta) -> np.ndarray:
    """Body-to-NED rotation R = Rz(psi) Ry(theta) Rx(phi), (3,3); eta (6,) in m, rad."""
    phi, th, psi = np.asarray(eta, dtype=float)[3:6]
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(th), np.sin(th)
    cp, sp = np.cos(psi), np.sin(psi)
    return np.array(
        [
            [cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st],
            [sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf],
            [-st, ct * sf, ct * cf],
        ]
    )


def transfer(eta) -> np.ndarray:
    """Euler-rate transfer T(phi, theta), (3,3): [phi', theta', psi'] = T [p, q, r] (docs/model.md).

    Raises ValueError at the gimbal-lock singularity |cos(theta)| < COS_THETA_MIN.
    """
    phi, th = np.asarray(eta, dtype=float)[3:5]
    cf, sf = np.cos(phi), np.sin(phi)
    ct = np.cos(th)
    if abs(ct) < COS_THETA_MIN:
        raise ValueError(f"Euler-angle singularity: theta = {float(th)!r} is at +-pi/2")
    tt = np.tan(th)
    return np.array(
        [
            [1.0, sf * tt, cf * tt],
            [0.0, cf, -sf],
            [0.0, sf / ct, cf / ct],
        ]
    )


def jacobian(eta) -> np.ndarray:
    """Kinematic Jacobian J(eta) = blockdiag(R, T), (6,6): eta' = J nu (paper eqs. 1-2)."""
    z = np.zeros((3, 3))
    return np.block([[rotation(eta), z], [z, transfer(eta)]])


def rigid_body_mass(p: dict) -> np.ndarray:
    """Rigid-body inertia M_RB about the body origin, (6,6), kg and kg m (docs/model.md)."""
    m = p["mass"]
    s = skew(p["r_g"])
    return np.block(
        [
            [m * np.eye(3), -m * s],
            [m * s, p["i_g"] - m * s @ s],
        ]
    )


def mass_matrix(p: dict) -> np.ndarray:
    """Total inertia M = M_RB + M_A, (6,6)."""
    return rigid_body_mass(p) + p["m_a"]


def coriolis_from_inertia(A, nu) -> np.ndarray:
    """Coriolis-centripetal matrix of a symmetric 6x6 inertia A (Fossen Theorem 3.2), (6,6).

    With a = A11 nu1 + A12 nu2 and b = A21 nu1 + A22 nu2: C = [[0, -S(a)], [-S(a), -S(b)]].
    This form is skew-symmetric, hence nu^T C nu = 0 exactly.
    """
    A = np.asarray(A, dtype=float)
    nu = np.asarray(nu, dtype=float)
    nu1, nu2 = nu[:3], nu[3:]
    a = A[:3, :3] @ nu1 + A[:3, 3:] @ nu2
    b = A[3:, :3] @ nu1 + A[3:, 3:] @ nu2
    return np.block([[np.zeros((3, 3)), -skew(a)], [-skew(a), -skew(b)]])


def coriolis(p: dict, nu) -> np.ndarray:
    """C(nu) = C_RB(nu) + C_A(nu), each from its own inertia, (6,6); nu (6,) body frame."""
    return coriolis_from_inertia(rigid_body_mass(p), nu) + coriolis_from_inertia(p["m_a"], nu)


def damping(p: dict, nu) -> np.ndarray:
    """D(nu) = D_lin + diag(d_quad |nu|), (6,6), diagonal and positive definite (docs/model.md)."""
    nu = np.asarray(nu, dtype=float)
    return np.diag(p["d_lin"] + p["d_quad"] * np.abs(nu))


def restoring(p: dict, eta) -> np.ndarray:
    """Gravity and buoyancy g(eta), (6,), body frame, N and N m (paper eq. 5)."""
    phi, th = np.asarray(eta, dtype=float)[3:5]
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(th), np.sin(th)
    W, B = p["W"], p["B"]
    xg, yg, zg = p["r_g"]
    xb, yb, zb = p["r_b"]
    return np.array(
        [
            (W - B) * st,
            -(W - B) * ct * sf,
            -(W - B) * ct * cf,
            -(yg * W - yb * B) * ct * cf + (zg * W - zb * B) * ct * sf,
            (zg * W - zb * B) * st + (xg * W - xb * B) * ct * cf,
            -(xg * W - xb * B) * ct * sf - (yg * W - yb * B) * st,
        ]
    )


def nu_dot(p: dict, eta, nu, tau) -> np.ndarray:
    """Body acceleration nu' = M^-1 (tau - C(nu) nu - D(nu) nu - g(eta)), (6,) (paper eq. 3)."""
    nu = np.asarray(nu, dtype=float)
    rhs = np.asarray(tau, dtype=float) - coriolis(p, nu) @ nu - damping(p, nu) @ nu
    rhs = rhs - restoring(p, eta)
    return np.linalg.solve(mass_matrix(p), rhs)


def paper_controller() -> dict:
    """Gains of the paper's scenario (docs/paper.md) as a dict.

    k1, k2: region gains (paper Ks1 = diag[18], Ks2 = diag[9.4]); r1, r2: radii, m.
    k_d, k_v, lam, delta, k_filt: (6,) diagonals of K_d, K_v, Lambda, Delta and the filter's K.
    alpha: filter pole scale. eta_d: (6,) target pose, m and rad.
    k_nu: (6,) velocity gain of the measured-velocity law; not in the paper, this reference's
    default is K_NU_DEFAULT = 100 on every axis.
    """
    ones = np.ones(6)
    return {
        "k1": 18.0,
        "k2": 9.4,
        "r1": 1.0,
        "r2": 1.0,
        "k_d": 300.0 * ones,
        "k_v": 400.0 * ones,
        "lam": 1.0 * ones,
        "delta": 1.0 * ones,
        "k_filt": 1.0 * ones,
        "alpha": 0.5,
        "eta_d": np.array([8.0, 0.0, 5.0, 0.2, 0.15, 0.2]),
        "k_nu": K_NU_DEFAULT * ones,
    }


def _check_inner(inner: str) -> None:
    if inner not in INNER_FORMS:
        raise ValueError(f"inner must be one of {INNER_FORMS}, got {inner!r}")


def _check_law(law: str) -> None:
    if law not in LAWS:
        raise ValueError(f"law must be one of {LAWS}, got {law!r}")


def region_force(c: dict, eta, inner: str = "printed") -> np.ndarray:
    """Sum of outer and inner region forces, (3,), earth frame, N (paper eqs. 10-11, docs/model.md).

    Each region contributes k max(0, f) (df/deb)^T with df/dp = 2 (p - p_d):
    outer f1 = |p - p_d|^2 - r1^2; inner "printed" f2 = |p - p_d|^2 - r2^2 (eq. 9 as printed,
    attractive); inner "repulsive" uses f = -f2 (active inside r2), so its gradient is -2 (p - p_d).
    """
    _check_inner(inner)
    dp = np.asarray(eta, dtype=float)[:3] - c["eta_d"][:3]
    d2 = dp @ dp
    f1 = d2 - c["r1"] ** 2
    f2 = d2 - c["r2"] ** 2
    outer = c["k1"] * max(0.0, f1) * 2.0 * dp
    if inner == "printed":
        inner_force = c["k2"] * max(0.0, f2) * 2.0 * dp
    else:
        inner_force = c["k2"] * max(0.0, -f2) * (-2.0 * dp)
    return outer + inner_force


def region_potential(c: dict, eta, inner: str = "printed") -> float:
    """P1 + P2 = k1/2 max(0, f1)^2 + k2/2 max(0, +-f2)^2, J (paper eqs. 8-9, docs/model.md)."""
    _check_inner(inner)
    dp = np.asarray(eta, dtype=float)[:3] - c["eta_d"][:3]
    d2 = dp @ dp
    f1 = d2 - c["r1"] ** 2
    f2 = d2 - c["r2"] ** 2
    f2_active = f2 if inner == "printed" else -f2
    return 0.5 * c["k1"] * max(0.0, f1) ** 2 + 0.5 * c["k2"] * max(0.0, f2_active) ** 2


def control(p: dict, c: dict, eta, zf, law: str = "passive", inner: str = "printed", nu=None):
    """Control force and filter derivative (paper eqs. 12-14, docs/model.md).

    eta: (6,) pose; zf: (6,) filter state; nu: (6,) measured body velocity, used by "measured" only.
    Filter: eps = zf + K eb, zf' = -alpha K eps (so eps' = -alpha K eps + K eb', paper eq. 14).
    u = [u_r; 0] + K_d tanh(Lambda eb) + K_v tanh(Delta eps), earth/Euler coordinates.
    - "passive": tau = g - J^T u.
    - "printed": tau = g - [R^T u_r; 0] - K_d tanh(Lambda eb) - K_v tanh(Delta eps) (eq. 13).
    - "measured": tau = g - J^T ([u_r; 0] + K_d tanh(Lambda eb)) - K_nu nu.
    Returns (tau (6,) body frame N and N m, zf_dot (6,)).
    """
    _check_law(law)
    eta = np.asarray(eta, dtype=float)
    eb = eta - c["eta_d"]
    eps = np.asarray(zf, dtype=float) + c["k_filt"] * eb
    zf_dot = -c["alpha"] * c["k_filt"] * eps

    u_r = np.concatenate([region_force(c, eta, inner), np.zeros(3)])
    u_d = c["k_d"] * np.tanh(c["lam"] * eb)
    u_v = c["k_v"] * np.tanh(c["delta"] * eps)
    g = restoring(p, eta)

    if law == "passive":
        tau = g - jacobian(eta).T @ (u_r + u_d + u_v)
    elif law == "printed":
        u_r_body = np.concatenate([rotation(eta).T @ u_r[:3], np.zeros(3)])
        tau = g - u_r_body - u_d - u_v
    else:
        if nu is None:
            raise ValueError('law "measured" needs the measured velocity nu')
        tau = g - jacobian(eta).T @ (u_r + u_d) - c["k_nu"] * np.asarray(nu, dtype=float)
    return tau, zf_dot


def _ln_cosh(x):
    """ln cosh(x) = |x| + log1p(exp(-2|x|)) - ln 2; exp never sees a positive argument."""
    ax = np.abs(x)
    return ax + np.log1p(np.exp(-2.0 * ax)) - np.log(2.0)


def lyapunov(p: dict, c: dict, eta, nu, zf, inner: str = "printed") -> float:
    """Lyapunov function of paper eq. (16) as written out in docs/model.md, J.

    V = 1/2 nu^T M nu + sum kd/lam ln cosh(lam eb) + sum kv/(k delta) ln cosh(delta eps) + P1 + P2.
    """
    eta = np.asarray(eta, dtype=float)
    nu = np.asarray(nu, dtype=float)
    eb = eta - c["eta_d"]
    eps = np.asarray(zf, dtype=float) + c["k_filt"] * eb
    kinetic = 0.5 * nu @ mass_matrix(p) @ nu
    v_d = np.sum(c["k_d"] / c["lam"] * _ln_cosh(c["lam"] * eb))
    v_v = np.sum(c["k_v"] / (c["k_filt"] * c["delta"]) * _ln_cosh(c["delta"] * eps))
    return float(kinetic + v_d + v_v + region_potential(c, eta, inner))


def closed_loop_rhs(p: dict, c: dict, x, law: str = "passive", inner: str = "printed"):
    """Closed-loop x' for x = concat(eta, nu, zf), (18,) (paper eqs. 3, 13-15)."""
    x = np.asarray(x, dtype=float)
    eta, nu, zf = x[:6], x[6:12], x[12:18]
    tau, zf_dot = control(p, c, eta, zf, law, inner, nu=nu)
    return np.concatenate([jacobian(eta) @ nu, nu_dot(p, eta, nu, tau), zf_dot])


def rk4_step(f, x, dt):
    """One classical fourth-order Runge-Kutta step of x' = f(x); x of any shape."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def simulate(p, c, x0, dt, n_steps, law="passive", inner="printed") -> np.ndarray:
    """One RK4 rollout; returns the states at t = 0, dt, ..., n_steps dt, shape (n_steps+1, 18)."""
    _check_law(law)
    _check_inner(inner)

    def f(x):
        return closed_loop_rhs(p, c, x, law, inner)

    traj = np.empty((n_steps + 1, 18))
    traj[0] = np.asarray(x0, dtype=float)
    for k in range(n_steps):
        traj[k + 1] = rk4_step(f, traj[k], dt)
    return traj


def _cross(a, b):
    """Row-wise a x b for (N,3) arrays (written out; np.cross is slow for small last axes)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


def closed_loop_rhs_batch(p, c, X, law="passive", inner="printed") -> np.ndarray:
    """closed_loop_rhs vectorised over a leading batch axis: X (N,18) -> X' (N,18).

    Same equations, written with broadcasting instead of 6x6 blocks per member. C(nu) nu is
    formed directly as [-a x nu2; -a x nu1 - b x nu2] from the total inertia M, which equals
    C_RB nu + C_A nu because a and b are linear in the inertia. A member at the Euler-angle
    singularity (|cos theta| < COS_THETA_MIN) gets NaN derivatives, so it is flagged rather than
    aborting the whole batch or returning finite garbage.
    """
    _check_law(law)
    _check_inner(inner)
    X = np.asarray(X, dtype=float)
    eta, nu, zf = X[:, :6], X[:, 6:12], X[:, 12:18]
    nu1, nu2 = nu[:, :3], nu[:, 3:]

    phi, th, psi = eta[:, 3], eta[:, 4], eta[:, 5]
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(th), np.sin(th)
    cp, sp = np.cos(psi), np.sin(psi)
    ct_safe = np.where(np.abs(ct) < COS_THETA_MIN, np.nan, ct)
    tt = st / ct_safe

    # R (N,3,3), indexed R[n, i, j].
    R = np.stack(
        [
            np.stack([cp * ct, -sp * cf + cp * st * sf, sp * sf + cp * cf * st], axis=1),
            np.stack([sp * ct, cp * cf + sf * st * sp, -cp * sf + st * sp * cf], axis=1),
            np.stack([-st, ct * sf, ct * cf], axis=1),
        ],
        axis=1,
    )
    zero, one = np.zeros_like(phi), np.ones_like(phi)
    T = np.stack(
        [
            np.stack([one, sf * tt, cf * tt], axis=1),
            np.stack([zero, cf, -sf], axis=1),
            np.stack([zero, sf / ct_safe, cf / ct_safe], axis=1),
        ],
        axis=1,
    )

    W, B = p["W"], p["B"]
    xg, yg, zg = p["r_g"]
    xb, yb, zb = p["r_b"]
    g = np.stack(
        [
            (W - B) * st,
            -(W - B) * ct * sf,
            -(W - B) * ct * cf,
            -(yg * W - yb * B) * ct * cf + (zg * W - zb * B) * ct * sf,
            (zg * W - zb * B) * st + (xg * W - xb * B) * ct * cf,
            -(xg * W - xb * B) * ct * sf - (yg * W - yb * B) * st,
        ],
        axis=1,
    )

    eb = eta - c["eta_d"]
    eps = zf + c["k_filt"] * eb
    zf_dot = -c["alpha"] * c["k_filt"] * eps

    dp = eb[:, :3]
    d2 = np.sum(dp * dp, axis=1)
    f1 = d2 - c["r1"] ** 2
    f2 = d2 - c["r2"] ** 2
    scale = c["k1"] * np.maximum(0.0, f1) * 2.0
    if inner == "printed":
        scale = scale + c["k2"] * np.maximum(0.0, f2) * 2.0
    else:
        scale = scale - c["k2"] * np.maximum(0.0, -f2) * 2.0
    u_r = scale[:, None] * dp

    u_d = c["k_d"] * np.tanh(c["lam"] * eb)
    u_v = c["k_v"] * np.tanh(c["delta"] * eps)

    def jt(u):
        # J^T u = [R^T u1; T^T u2]
        return np.concatenate(
            [np.einsum("nji,nj->ni", R, u[:, :3]), np.einsum("nji,nj->ni", T, u[:, 3:])], axis=1
        )

    u_r6 = np.concatenate([u_r, np.zeros_like(u_r)], axis=1)
    if law == "passive":
        tau = g - jt(u_r6 + u_d + u_v)
    elif law == "printed":
        u_r_body = np.einsum("nji,nj->ni", R, u_r)
        tau = g - np.concatenate([u_r_body, np.zeros_like(u_r_body)], axis=1) - u_d - u_v
    else:
        tau = g - jt(u_r6 + u_d) - c["k_nu"] * nu

    M = mass_matrix(p)
    a = nu1 @ M[:3, :3].T + nu2 @ M[:3, 3:].T
    b = nu1 @ M[3:, :3].T + nu2 @ M[3:, 3:].T
    c_nu = np.concatenate([-_cross(a, nu2), -_cross(a, nu1) - _cross(b, nu2)], axis=1)
    d_nu = (p["d_lin"] + p["d_quad"] * np.abs(nu)) * nu
    # M is the same for every member: one solve with N right-hand sides.
    nu_dot_b = np.linalg.solve(M, (tau - c_nu - d_nu - g).T).T

    eta_dot = np.concatenate(
        [np.einsum("nij,nj->ni", R, nu1), np.einsum("nij,nj->ni", T, nu2)], axis=1
    )
    return np.concatenate([eta_dot, nu_dot_b, zf_dot], axis=1)


def simulate_batch(p, c, x0, dt, n_steps, law="passive", inner="printed", store=True):
    """RK4 rollouts of a batch, vectorised over members (no Python loop over the batch).

    x0: (N,18) initial states. Returns (N, n_steps+1, 18) states at t = 0, dt, ..., n_steps dt
    when store is True, else only the final states (N,18).
    """
    _check_law(law)
    _check_inner(inner)

    def f(X):
        return closed_loop_rhs_batch(p, c, X, law, inner)

    x = np.array(x0, dtype=float)
    if x.ndim != 2 or x.shape[1] != 18:
        raise ValueError(f"x0 must have shape (N, 18), got {x.shape}")
    if not store:
        for _ in range(n_steps):
            x = rk4_step(f, x, dt)
        return x
    traj = np.empty((x.shape[0], n_steps + 1, 18))
    traj[:, 0] = x
    for k in range(n_steps):
        x = rk4_step(f, x, dt)
        traj[:, k + 1] = x
    return traj
