"""Worst-case search: the start, current and plant in a bounded set that maximise an objective of
one rollout of fixed gains.

The searched case is a flat vector ``z`` (d,): the initial pose ``eta0`` (6,) (at rest, eps(0) =
0), then, when searched, the NED current (3,) m/s, then the plant factors (4,) of mass and
inertia, added mass, damping and volume (``tuning.sampling.FACTORS``, ``[tuning.perturb]``'s
spreads: each factor in ``[1 - x, 1 + x]``, the controller's model stays nominal), then the
knots (K, 9) of a disturbance over time, row by row (``auvjax.disturbances``: each knot's NED
current and body wrench, ``[tuning.worst.disturbance]``). The set (:class:`SearchSpace`) is the
tuning's pose set (position offset from the target at a distance in ``[lo, hi]`` m, each Euler
angle within ``+- angle`` rad of the target's), a box of currents, the box of factors and the
box of knots;
:func:`project` maps any ``z`` back into it (radially for the position, clipping for the rest).

Objectives of one rollout (:data:`OBJECTIVES`; all of them are computed by monitors in one scan):

* ``cost``: the tuning cost of ``tuning.cost``;
* ``settle``: a smooth surrogate of the settling time, the time-weighted excess beyond the
  settling tolerance ``(2/T^2) int t h(e(t) - 1) dt`` with ``e = |(dp / pos_tol, da / ang_tol)|``
  and ``h(x) = softplus(SETTLE_SHARPNESS x) / SETTLE_SHARPNESS``: it grows with the time spent
  outside the tolerance and with how far outside, and it is differentiable everywhere (the
  settling time itself is piecewise constant in the start);
* ``peak_thrust``: the largest ``|f_i| / f_max,i`` of ``f = B^+ tau``, the least-norm thrusts of
  the force that acted (a thruster layout is needed);
* ``peak_tau``: the largest ``|tau_i| / torque_scale_i`` over time and axes;
* ``final_error``: ``|eb(T) / error_scale|``;
* ``robustness``: the robustness of the requirement "within ``t_reach``, enter the tolerance ball
  and stay in it to the horizon's end" (:func:`robustness_monitor`), m; it is *minimised*: the
  search maximises ``-robustness`` (:func:`objective_of`) and reports the robustness itself
  (:func:`reported`); a negative robustness is a counterexample.

A diverged rollout scores ``divergence_cost`` (zero gradient), and is flagged. Sensor noise and a
Gauss-Markov current draw from one fixed key (``noise_seed``), the same for every case, so the
objective is a deterministic function of ``z``.

The searches of this set (gradient ascent, random search, CMA-ES) are methods of the driver's
shape (``tuning.methods.worst``); measured comparisons: docs/worst-case.md.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax import batch, rollouts
from auvjax.closed_loop import System, initial_state
from auvjax.currents import Current
from auvjax.disturbances import WIDTH, Disturbance, n_knots
from auvjax.dynamics import restoring
from auvjax.layout import sum_rows
from auvjax.rollouts import Monitor, Sample
from auvjax.sampling import poses_jax
from tuning import cost as cost_mod, sampling
from tuning.config import Perturb, Worst, WorstDisturbance

OBJECTIVES = ("cost", "settle", "peak_thrust", "peak_tau", "final_error", "robustness")
#: Objectives that are minimised: the search maximises their negation.
MINIMISED = ("robustness",)
#: Sharpness of the robustness's soft-min, per ``pos_tol`` of margin: the smooth form is at most
#: ``pos_tol log(N) / ROBUSTNESS_SHARPNESS`` below the exact minimum over its N terms (7 per
#: sample; 8e-3 m at the defaults' 0.1 m and 1400 terms).
ROBUSTNESS_SHARPNESS = 100.0
#: Slope of the smooth hinge of the settling surrogate (per unit of scaled excess).
SETTLE_SHARPNESS = 10.0
#: Added under square roots (scaled, dimensionless) so that their gradients stay finite at zero.
SQRT_FLOOR = 1e-12
#: Time constant of a current created for the search where the config has none, s (unused:
#: the searched current is constant).
DEFAULT_T_C = 60.0


@dataclasses.dataclass(frozen=True)
class DisturbanceSet:
    """The box of a disturbance over time (static, hashable): ``n_knots`` knots ``knot_dt`` s
    apart, each within ``+- bound`` (9,) (the NED current, m/s, then the body force and moment,
    N and N m; ``auvjax.disturbances``)."""

    knot_dt: float
    n_knots: int
    bound: tuple

    @property
    def dim(self) -> int:
        """Unknowns of the disturbance, ``n_knots * 9``."""
        return self.n_knots * WIDTH


def disturbance_set(table: WorstDisturbance, t_final: float, dt: float) -> DisturbanceSet:
    """The :class:`DisturbanceSet` of ``[tuning.worst.disturbance]`` over a horizon of
    ``t_final`` s of steps ``dt``; ValueError naming the key that is wrong."""
    where = "tuning.worst.disturbance"
    kd = float(table.knot_dt)
    if not (math.isfinite(kd) and kd >= dt):
        raise ValueError(f"{where}.knot_dt: must be >= tuning.cost.dt ({dt:g} s), got {kd!r}")
    parts = []
    for name, n in (("current", 3), ("wrench", 6)):
        b = np.asarray(getattr(table, name), np.float64)
        if b.shape != (n,) or not np.all(np.isfinite(b)) or np.any(b < 0):
            raise ValueError(f"{where}.{name}: expected {n} finite bounds >= 0, got {b.tolist()}")
        parts.append(b)
    return DisturbanceSet(kd, n_knots(t_final, kd), tuple(np.concatenate(parts).tolist()))


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """The searched set (static, hashable).

    eta_d: (6,) target pose.  distance: (lo, hi) of the start's distance from the target, m.
    angle: half-width of each Euler-angle offset, rad.  current_lo, current_hi: (3,) NED box of
    the current, m/s, or None (not searched).  plant: relative spreads of the plant factors, or
    None (not searched).  disturbance: the :class:`DisturbanceSet` of the knots of a
    disturbance over time, or None (not searched).
    """

    eta_d: tuple
    distance: tuple
    angle: float
    current_lo: tuple | None = None
    current_hi: tuple | None = None
    plant: Perturb | None = None
    disturbance: DisturbanceSet | None = None

    @property
    def search_current(self) -> bool:
        """True when the current is part of the searched case."""
        return self.current_lo is not None

    @property
    def dim(self) -> int:
        """Length d of the searched vector z."""
        dist = 0 if self.disturbance is None else self.disturbance.dim
        return 6 + 3 * self.search_current + 4 * (self.plant is not None) + dist

    def box(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (d,) bounds of the box part of z (the position entries are the target's
        plus or minus ``distance[1]``; the ball is enforced by :func:`project`)."""
        ed = np.asarray(self.eta_d, np.float64)
        r = self.distance[1]
        lo = [ed[:3] - r, ed[3:] - self.angle]
        hi = [ed[:3] + r, ed[3:] + self.angle]
        if self.search_current:
            lo.append(np.asarray(self.current_lo, np.float64))
            hi.append(np.asarray(self.current_hi, np.float64))
        if self.plant is not None:
            s = np.asarray(_spreads(self.plant))
            lo.append(1.0 - s)
            hi.append(1.0 + s)
        if self.disturbance is not None:
            b = np.tile(np.asarray(self.disturbance.bound, np.float64), self.disturbance.n_knots)
            lo.append(-b)
            hi.append(b)
        return np.concatenate(lo), np.concatenate(hi)


def _spreads(p) -> tuple:
    return tuple(getattr(p, name) for name in sampling.FACTORS)


def make_space(
    eta_d: Sequence[float],
    distance: Sequence[float],
    angle: float,
    current_lo: Sequence[float] | None = None,
    current_hi: Sequence[float] | None = None,
    plant: Perturb | None = None,
    disturbance: DisturbanceSet | None = None,
) -> SearchSpace:
    """Validated :class:`SearchSpace` (``disturbance``: from :func:`disturbance_set`);
    ValueError naming the bound that is wrong."""
    dlo, dhi = (float(v) for v in distance)
    if not (0 <= dlo <= dhi) or not math.isfinite(dhi):
        raise ValueError(f"tuning.poses.distance: expected 0 <= lo <= hi, got {[dlo, dhi]}")
    if not (0 <= angle < 1.2):
        raise ValueError(f"tuning.poses.angle: expected 0 <= angle < 1.2 rad, got {angle}")
    if (current_lo is None) != (current_hi is None):
        raise ValueError("--current-lo/--current-hi: give both bounds of the current, or neither")
    if current_lo is not None:
        lo = np.asarray(current_lo, np.float64)
        hi = np.asarray(current_hi, np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo + hi)):
            raise ValueError(
                f"--current-lo/--current-hi: expected 3 finite values each, got "
                f"{lo.tolist()} and {hi.tolist()}"
            )
        if np.any(lo > hi):
            raise ValueError(
                f"--current-lo/--current-hi: lo must be <= hi on every axis, got lo "
                f"{lo.tolist()} and hi {hi.tolist()}"
            )
        current_lo, current_hi = tuple(lo.tolist()), tuple(hi.tolist())
    return SearchSpace(
        tuple(float(v) for v in eta_d),
        (dlo, dhi),
        float(angle),
        current_lo,
        current_hi,
        plant,
        disturbance,
    )


def project(space: SearchSpace, z: jax.Array) -> jax.Array:
    """z (..., d) mapped into the set: the position offset scaled radially onto the shell
    ``lo <= |p - p_d| <= hi`` (a zero offset goes to ``lo`` along +x), every other entry clipped
    to its box. The identity on the set; differentiable wherever the offset is not zero."""
    dtype = z.dtype
    lo, hi = (jnp.asarray(b, dtype) for b in space.box())
    p_d = jnp.asarray(space.eta_d[:3], dtype)
    off = z[..., :3] - p_d
    r2 = jnp.sum(off * off, axis=-1, keepdims=True)
    pos = r2 > 0
    # double where: the norm's gradient at a zero offset would be NaN
    r = jnp.sqrt(jnp.where(pos, r2, 1.0))
    dlo, dhi = space.distance
    scale = jnp.clip(r, dlo, dhi) / r
    e_x = jnp.asarray([dlo, 0.0, 0.0], dtype)
    off = jnp.where(pos, off * scale, e_x)
    rest = jnp.clip(z[..., 3:], lo[3:], hi[3:])
    return jnp.concatenate([p_d + off, rest], axis=-1)


def unit_scale(space: SearchSpace) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half-width) (d,) of the unit coordinates ``u = (z - centre) / half``: the
    position offset in units of ``distance[1]``, each other entry in units of its half-range (1
    where the range is empty)."""
    lo, hi = space.box()
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return centre, np.where(half > 0, half, 1.0)


def from_unit(space: SearchSpace, u: jax.Array) -> jax.Array:
    """z (..., d) of unit coordinates u (..., d) (not projected)."""
    c, h = unit_scale(space)
    return jnp.asarray(c, u.dtype) + jnp.asarray(h, u.dtype) * u


def to_unit(space: SearchSpace, z: jax.Array) -> jax.Array:
    """Unit coordinates (..., d) of z (..., d)."""
    c, h = unit_scale(space)
    return (z - jnp.asarray(c, z.dtype)) / jnp.asarray(h, z.dtype)


def draw(space: SearchSpace, key: jax.Array, n: int, dtype) -> jax.Array:
    """n cases (n, d) from the set: poses as the tuning draws them (``auvjax.sampling``, kind
    shell: a random direction, a distance uniform in [lo, hi], angles about the target's), the
    rest uniform in its box."""
    k1, k2 = jax.random.split(key)
    eta0 = poses_jax(k1, n, space.eta_d, space.distance, space.angle, "shell", dtype)
    lo, hi = space.box()
    if space.dim == 6:
        return eta0
    u = jax.random.uniform(k2, (n, space.dim - 6), dtype)
    rest = jnp.asarray(lo[6:], dtype) + jnp.asarray(hi[6:] - lo[6:], dtype) * u
    return jnp.concatenate([eta0, rest], axis=1)


def normal_dim(space: SearchSpace) -> int:
    """Standard normals per case of :func:`from_normal`: one more than ``space.dim`` (the
    position's direction takes three, its distance one)."""
    return space.dim + 1


def from_normal(space: SearchSpace, xi: jax.Array) -> jax.Array:
    """Cases z (n, d) of standard normals xi (n, d + 1), distributed as :func:`draw` draws them
    (:func:`auvjax.sampling.poses_jax`, kind shell): the direction of ``xi[:, :3]``, the
    distance ``lo + (hi - lo) Phi(xi[:, 3])``, each angle ``+- angle (2 Phi - 1)`` about the
    target's and every other entry ``lo + (hi - lo) Phi`` in its box. The measure under which
    :func:`tuning.run.failure_probability` estimates a failure probability (its Markov chains
    move in xi). Traceable."""
    dtype = xi.dtype
    u = jax.scipy.special.ndtr(xi)
    d = xi[:, :3] / jnp.sqrt(jnp.sum(xi[:, :3] * xi[:, :3], axis=1, keepdims=True))
    lo_r, hi_r = space.distance
    r = lo_r + (hi_r - lo_r) * u[:, 3:4]
    eta_d = jnp.asarray(space.eta_d, dtype)
    angles = eta_d[3:] + space.angle * (2.0 * u[:, 4:7] - 1.0)
    parts = [eta_d[:3] + r * d, angles]
    if space.dim > 6:
        lo, hi = space.box()
        parts.append(jnp.asarray(lo[6:], dtype) + jnp.asarray(hi[6:] - lo[6:], dtype) * u[:, 7:])
    return jnp.concatenate(parts, axis=1)


class Values(NamedTuple):
    """Every objective (see the module docstring) and report figures of a batch of cases, each
    (M,): cost, settle, peak_thrust (NaN without thrusters), peak_tau, final_error; diverged
    (bool); settle_time (s, the settling time; ``inf``: not settled by the horizon);
    robustness (m, the exact minimum of :func:`robustness_monitor`) and robustness_smooth (m,
    its soft-min, which the gradient search differentiates); a diverged case has
    ``-divergence_cost`` for both."""

    cost: jax.Array
    settle: jax.Array
    peak_thrust: jax.Array
    peak_tau: jax.Array
    final_error: jax.Array
    diverged: jax.Array
    settle_time: jax.Array
    robustness: jax.Array
    robustness_smooth: jax.Array


@dataclasses.dataclass(frozen=True)
class Problem:
    """One worst-case search: the closed loop (its gains are searched against), the cost
    settings (horizon, dt, scales), the objective, the set, the noise key's seed and the
    requirement's ``t_reach`` (s, ``tuning.worst.t_reach``). Build with :func:`make_problem`."""

    system: System
    cs: cost_mod.CostSettings
    objective: str
    space: SearchSpace
    noise_seed: int = 0
    t_reach: float = Worst().t_reach
    monitors: tuple = dataclasses.field(default=(), compare=False, repr=False)

    @property
    def dtype(self):
        """Float dtype of the closed loop."""
        return self.system.ctrl.eta_d.dtype


def _thrusters(system: System):
    act = system.actuator
    return None if act is None else act.thrusters


def _settle_surrogate_monitor(eta_d, cs: cost_mod.CostSettings) -> Monitor:
    def init(s: Sample):
        return jnp.zeros((), s.t.dtype)

    def update(acc, s: Sample, w):
        eb = s.eta - eta_d
        dp, da = eb[:3] / cs.pos_tol, eb[3:] / cs.ang_tol
        e = jnp.sqrt(sum_rows(dp * dp) + sum_rows(da * da) + SQRT_FLOOR)
        h = jax.nn.softplus(SETTLE_SHARPNESS * (e - 1.0)) / SETTLE_SHARPNESS
        return acc + w * s.t * h

    return Monitor(init, update)


def _peak_thrust_monitor(system: System) -> Monitor:
    thr = _thrusters(system)
    inv_f = 1.0 / jnp.maximum(jnp.abs(thr.f_min), jnp.abs(thr.f_max))

    def init(s: Sample):
        return jnp.zeros((), s.t.dtype)

    def update(peak, s: Sample, w):
        f = thr.b_pinv @ s.tau
        return jnp.maximum(peak, jnp.max(jnp.abs(f) * inv_f))

    return Monitor(init, update)


def reach_index(t_reach: float, dt: float) -> int:
    """Index of the first sample at or after ``t_reach`` (s) on the grid ``t_k = k dt``."""
    return math.ceil(round(t_reach / dt, 9))


def margin_terms(eb: jax.Array, pos_tol: float, ang_tol: float) -> list:
    """The seven terms (each (), m) whose minimum is the margin of the pose error ``eb`` (6,)
    to the tolerance ball: ``pos_tol - |dp|`` and ``k (ang_tol -+ da_i)``, with
    ``k = pos_tol / ang_tol`` (m/rad), so that the margin is ``pos_tol (1 - max(|dp| /
    pos_tol, max_i |da_i| / ang_tol))``: positive inside the ball (as
    :func:`auvjax.analysis.monitors.ball_monitor` defines it), negative outside, each error
    counted in units of its own tolerance."""
    d2 = eb[0] * eb[0] + eb[1] * eb[1] + eb[2] * eb[2]
    # floored: the norm's gradient at a zero offset would be NaN
    terms = [pos_tol - jnp.sqrt(d2 + (SQRT_FLOOR * pos_tol) ** 2)]
    k = pos_tol / ang_tol
    for i in range(3, 6):
        terms += [k * (ang_tol - eb[i]), k * (ang_tol + eb[i])]
    return terms


def robustness_monitor(eta_d: jax.Array, cs: cost_mod.CostSettings, t_reach: float) -> Monitor:
    """Monitor of the robustness of ``phi = F_[0, t_reach] G_[t, T] (eb in the ball)``: within
    ``t_reach`` the pose enters the ``[settle]`` ball and stays in it to the horizon's end T.

    With the margin ``m(s)`` of :func:`margin_terms`, the robustness of phi is ``max_{t <=
    t_reach} min_{s in [t, T]} m(s) = min_{s in [t_reach, T]} m(s)``: the inner minimum is over
    a window that shrinks as t grows, so it is non-decreasing in t and its maximum over ``t <=
    t_reach`` is at ``t = t_reach``. Sampled, the minimum is over the samples at or after
    ``t_reach`` (:func:`reach_index`). The state is ``(c, S)``: ``c`` the exact minimum so far
    (``inf`` before ``t_reach``), ``S = sum exp(-beta (m_j - c))`` over every term of every
    sample so far, so that ``c - log(S) / beta`` is the soft-min, ``beta =
    ROBUSTNESS_SHARPNESS / pos_tol``."""
    beta = ROBUSTNESS_SHARPNESS / cs.pos_tol
    t_on = (reach_index(t_reach, cs.dt) - 0.5) * cs.dt

    def init(s: Sample):
        return jnp.full((), jnp.inf, s.t.dtype), jnp.zeros((), s.t.dtype)

    def update(acc, s: Sample, w):
        c, total = acc
        terms = margin_terms(s.eta - eta_d, cs.pos_tol, cs.ang_tol)
        c_new = jnp.minimum(c, functools.reduce(jnp.minimum, terms))
        # double where: before t_reach c is inf, and inf - inf would reach the gradient
        c_old = jnp.where(jnp.isfinite(c), c, c_new)
        s_new = total * jnp.exp(-beta * (c_old - c_new))
        for m in terms:
            s_new = s_new + jnp.exp(-beta * (m - c_new))
        on = s.t >= t_on
        return jnp.where(on, c_new, c), jnp.where(on, s_new, total)

    return Monitor(init, update)


def soft_min(problem: Problem, acc) -> jax.Array:
    """The soft-min (*batch) m of :func:`robustness_monitor`'s final states."""
    c, total = acc
    beta = ROBUSTNESS_SHARPNESS / problem.cs.pos_tol
    return c - jnp.log(total) / beta


def make_problem(
    system: System,
    cs: cost_mod.CostSettings,
    objective: str,
    space: SearchSpace,
    noise_seed: int = 0,
    t_reach: float | None = None,
) -> Problem:
    """:class:`Problem` with its monitors built once (``t_reach`` None: the default of
    ``tuning.worst.t_reach``); ValueError for an unknown objective, ``peak_thrust`` without a
    thruster layout or (objective ``robustness``) a ``t_reach`` not below the horizon."""
    if objective not in OBJECTIVES:
        raise ValueError(
            f"--objective: unknown objective {objective!r} (known: {', '.join(OBJECTIVES)})"
        )
    if objective == "peak_thrust" and _thrusters(system) is None:
        raise ValueError(
            "--objective: peak_thrust needs a thruster layout (set actuators.thrusters)"
        )
    t_reach = Worst().t_reach if t_reach is None else float(t_reach)
    if objective == "robustness" and not 0 < t_reach < cs.n_steps * cs.dt:
        raise ValueError(
            f"tuning.worst.t_reach: must be in (0, tuning.cost.t_final = {cs.t_final}), got "
            f"{t_reach}"
        )
    eta_d = system.ctrl.eta_d
    mons = [
        cost_mod.cost_monitor(eta_d, system.model, cs, _thrusters(system)),
        cost_mod.settle_monitor(eta_d, cs),
        _settle_surrogate_monitor(eta_d, cs),
    ]
    if _thrusters(system) is not None:
        mons.append(_peak_thrust_monitor(system))
    if objective == "robustness":  # static: the other searches compute nothing more
        mons.append(robustness_monitor(eta_d, cs, t_reach))
    return Problem(system, cs, objective, space, int(noise_seed), t_reach, tuple(mons))


def noise_key(problem: Problem) -> jax.Array:
    """The raw PRNG key (2,) every case's sensor noise and current drift draw from."""
    return jax.random.PRNGKey(problem.noise_seed)


def system_of(problem: Problem, z: jax.Array, system: System | None = None) -> System:
    """The closed loop of one case z (d,): its current, plant factors and disturbance applied."""
    sys = problem.system if system is None else system
    sp = problem.space
    i = 6
    if sp.search_current:
        c = z[i : i + 3]
        cur = sys.current
        if cur is None:
            zero = jnp.zeros(3, z.dtype)
            cur = Current(c, zero, jnp.asarray(DEFAULT_T_C, z.dtype))
        else:
            cur = dataclasses.replace(cur, mean=c)
        sys = dataclasses.replace(sys, current=cur)
        i += 3
    if sp.plant is not None:
        sys = dataclasses.replace(sys, plant=sampling.perturbed_plant(sys.plant, z[i : i + 4]))
        i += 4
    if sp.disturbance is not None:
        knots = z[i : i + sp.disturbance.dim].reshape(sp.disturbance.n_knots, WIDTH)
        sys = dataclasses.replace(sys, disturbance=Disturbance(knots, sp.disturbance.knot_dt))
    return sys


def values(
    problem: Problem, z: jax.Array, for_gradient: bool = False, system: System | None = None
) -> Values:
    """:class:`Values` of M cases z (M, d) (traceable). ``for_gradient``: the rollout's form
    for reverse mode (checkpointed segments of ``cs.segment`` steps). ``system``: the closed
    loop to use instead of ``problem.system`` (the same structure; min-max tuning passes the
    gains being tuned). One shared closed loop runs as one batch-last rollout; a searched
    current, plant or disturbance as a ``vmap`` of one-vehicle rollouts."""
    cs = problem.cs
    key = noise_key(problem)
    base = problem.system if system is None else system
    kw = dict(
        sim=cs.sim(for_gradient, checkpoint=for_gradient), store=False, monitors=problem.monitors
    )
    if problem.space.dim == 6:
        x0 = jax.vmap(lambda e: initial_state(base, e, key=key))(z)
        x0 = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), x0)
        _, summ = rollouts.rollout(base, x0, cs.dt, cs.n_steps, **kw)
        summ = jax.tree.map(lambda a: jnp.moveaxis(a, -1, 0), summ)
    else:

        def one(zz):
            sys = system_of(problem, zz, base)
            x0 = initial_state(sys, zz[:6], key=key)
            return rollouts.rollout(sys, x0, cs.dt, cs.n_steps, **kw)[1]

        summ = jax.vmap(one)(z)
    return _values_of(problem, summ)


def _values_of(problem: Problem, summ) -> Values:
    cs = problem.cs
    t_final = cs.n_steps * cs.dt
    terms, settle_time, surrogate = summ.monitors[:3]
    err, tq, pen = cost_mod.combine(cs, terms)
    raw = err + tq + pen if cs.w_divergence else err + tq
    settle = 2.0 / t_final**2 * surrogate
    thrusters = _thrusters(problem.system) is not None
    nan = jnp.full_like(raw, jnp.nan)
    peak_f = summ.monitors[3] if thrusters else nan
    inv_t = 1.0 / jnp.asarray(cs.torque_scale, raw.dtype)
    peak_tau = jnp.max(summ.peak_tau * inv_t, axis=-1)
    inv_e = 1.0 / jnp.asarray(cs.error_scale, raw.dtype)
    eb = (summ.final.eta - problem.system.ctrl.eta_d) * inv_e
    final = jnp.sqrt(jnp.sum(eb * eb, axis=-1) + SQRT_FLOOR)
    div = jnp.asarray(cs.divergence_cost, raw.dtype)
    bad = summ.diverged

    def guard(v):
        # double where: a diverged case's frozen state must carry no gradient
        b = bad | ~jnp.isfinite(v)
        return jnp.where(b, div, jnp.where(b, jnp.zeros_like(v), v))

    def low(v):
        # a diverged case is a counterexample of every requirement: -divergence_cost
        b = bad | ~jnp.isfinite(v)
        return jnp.where(b, -div, jnp.where(b, jnp.zeros_like(v), v))

    if problem.objective == "robustness":
        robust = summ.monitors[-1]
        rho, rho_smooth = low(robust[0]), low(soft_min(problem, robust))
    else:
        rho = rho_smooth = nan
    peak_f = guard(peak_f) if thrusters else peak_f
    return Values(
        guard(raw),
        guard(settle),
        peak_f,
        guard(peak_tau),
        guard(final),
        bad,
        settle_time,
        rho,
        rho_smooth,
    )


def objective_of(problem: Problem, v: Values, smooth: bool = False) -> jax.Array:
    """The maximised objective (M,) of :class:`Values`: the objective's value, negated where it
    is minimised (:data:`MINIMISED`); ``smooth``: the form the gradient search differentiates
    (the robustness's soft-min; the other objectives are smooth already)."""
    if problem.objective == "robustness":
        return -(v.robustness_smooth if smooth else v.robustness)
    return getattr(v, problem.objective)


def reported(objective: str, score: float) -> float:
    """The objective's own value of a maximised ``score`` (:func:`objective_of`): the
    robustness, not its negation."""
    return -score if objective in MINIMISED else score


def objective_fn(problem: Problem, for_gradient: bool = True):
    """``u (M, d) -> objective (M,)`` of unit coordinates, through the projection: the function
    the gradient search differentiates (its sum; the cases are independent)."""

    def f(u):
        z = project(problem.space, from_unit(problem.space, u))
        return objective_of(problem, values(problem, z, for_gradient), smooth=True)

    return f


def check_budget(budget: int, batch: int, name: str = "--batch") -> None:
    """ValueError naming ``--budget`` or ``name`` (the cases per call) unless both are >= 1."""
    if budget < 1:
        raise ValueError(f"--budget: must be >= 1 rollout, got {budget}")
    if batch < 1:
        raise ValueError(f"{name}: must be >= 1, got {batch}")


def resimulate(problem: Problem, z: np.ndarray) -> dict:
    """Every objective of the case z (d,) from the plain :func:`auvjax.rollout` with the
    trajectory stored, computed from the trajectory in float64 NumPy (trapezoid weights, as
    the monitors integrate): an independent check of the value the search reported."""
    cs = problem.cs
    zz = jnp.asarray(z, problem.dtype)
    sys = system_of(problem, zz)
    x0 = initial_state(sys, zz[:6], key=noise_key(problem))
    traj, summ = batch.rollout_jit(sys, x0, cs.dt, cs.n_steps, sim=cs.sim(for_gradient=False))
    g = np.asarray(jax.vmap(lambda e: restoring(sys.model, e))(traj.eta), np.float64)
    t = np.asarray(traj.t, np.float64)
    eta = np.asarray(traj.eta, np.float64)
    tau = np.asarray(traj.tau, np.float64)
    n, t_final = cs.n_steps, cs.n_steps * cs.dt
    k_reach = reach_index(problem.t_reach, cs.dt)
    w = np.full(n + 1, cs.dt)
    w[0] = w[-1] = 0.5 * cs.dt
    eb = eta - np.asarray(sys.ctrl.eta_d, np.float64)
    e_s = eb / np.asarray(cs.error_scale)
    cost = cs.w_error * 2.0 / t_final**2 * np.sum(w * t * np.sum(e_s**2, axis=1))
    thr = _thrusters(sys)
    if cs.effort == "thrust":
        f_lim = np.maximum(np.abs(np.asarray(thr.f_min)), np.abs(np.asarray(thr.f_max)))
        u = tau @ np.asarray(thr.b_pinv, np.float64).T / f_lim
        cost += cs.w_torque / t_final * np.sum(w * np.sum(u**2, axis=1))
        sat = np.sum(u ** (2 * cost_mod.SATURATION_POWER), axis=1)
        cost += cs.w_saturation / t_final * np.sum(w * sat)
    else:
        u_s = (tau - g) / np.asarray(cs.torque_scale)
        cost += cs.w_torque / t_final * np.sum(w * np.sum(u_s**2, axis=1))
    if cs.w_divergence:
        r = eta[:, 4] / cost_mod.PITCH_LIMIT
        cost += cs.w_divergence / t_final * np.sum(w * r ** (2 * cost_mod.DIVERGENCE_POWER))
    margin = margin_np(eb, cs.pos_tol, cs.ang_tol)
    dp, da = eb[:, :3] / cs.pos_tol, eb[:, 3:] / cs.ang_tol
    e = np.sqrt(np.sum(dp**2, axis=1) + np.sum(da**2, axis=1) + SQRT_FLOOR)
    h = np.logaddexp(0.0, SETTLE_SHARPNESS * (e - 1.0)) / SETTLE_SHARPNESS
    out = dict(
        cost=cost,
        settle=2.0 / t_final**2 * np.sum(w * t * h),
        peak_thrust=math.nan,
        peak_tau=float(np.max(np.abs(tau) / np.asarray(cs.torque_scale))),
        final_error=float(np.sqrt(np.sum(e_s[-1] ** 2) + SQRT_FLOOR)),
        # NaN where t_reach lies beyond the horizon (a problem of another objective)
        robustness=float(np.min(margin[k_reach:])) if k_reach < margin.size else math.nan,
    )
    if thr is not None:
        f = tau @ np.asarray(thr.b_pinv, np.float64).T
        f_lim = np.maximum(np.abs(np.asarray(thr.f_min)), np.abs(np.asarray(thr.f_max)))
        out["peak_thrust"] = float(np.max(np.abs(f) / f_lim))
    diverged = bool(summ.diverged)
    if diverged:
        out = {k: cs.divergence_cost for k in out} | {"robustness": -cs.divergence_cost}
    return {k: float(v) for k, v in out.items()} | {"diverged": diverged}


def margin_np(eb: np.ndarray, pos_tol: float, ang_tol: float) -> np.ndarray:
    """The margin (n,) m of pose errors ``eb`` (n, 6) to the tolerance ball, in NumPy:
    ``min(pos_tol - |dp|, (pos_tol / ang_tol) (ang_tol - max_i |da_i|))``
    (:func:`margin_terms`)."""
    dp = np.sqrt(np.sum(eb[:, :3] ** 2, axis=1))
    da = np.max(np.abs(eb[:, 3:]), axis=1)
    return np.minimum(pos_tol - dp, pos_tol / ang_tol * (ang_tol - da))


def case_dict(problem: Problem, z: np.ndarray) -> dict:
    """The case z (d,) as named entries: eta0 (6,), and current (3,), plant factors and the
    disturbance (``knot_dt`` and ``knots`` (K, 9): NED current, body force and moment) when
    searched."""
    z = np.asarray(z, np.float64)
    out = {"eta0": z[:6].tolist()}
    i = 6
    if problem.space.search_current:
        out["current"] = z[i : i + 3].tolist()
        i += 3
    if problem.space.plant is not None:
        out["plant"] = dict(zip(sampling.FACTORS, z[i : i + 4].tolist(), strict=True))
        i += 4
    dist = problem.space.disturbance
    if dist is not None:
        knots = z[i : i + dist.dim].reshape(dist.n_knots, WIDTH)
        out["disturbance"] = {"knot_dt": dist.knot_dt, "knots": knots.tolist()}
    return out
