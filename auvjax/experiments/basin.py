"""The basin behind ``auvjax basin``: the starts from which the closed loop settles, with the
scenario's actuators, sensing and current (docs/basin.md).

A direction ``u`` (d,) is a unit vector in the scaled start space (d = 6: pose offset; d = 12:
pose offset and initial body velocity); the start at distance ``s`` along it is
``eta0 = eta_d + s * scale[:6] * u[:6]``, ``nu0 = s * scale[6:] * u[6:]`` (:func:`starts`), with
``scale`` = 1 m per m on the position, ``basin.angle_per_m`` on the angles and
``basin.speed_per_m`` / ``basin.rate_per_m`` on the velocity. *Settled*: not diverged, the start
not refused (``|theta0| < kinematics.PITCH_LIMIT``) and the pose in the ``[settle]`` tolerance
ball over the last ``basin.hold`` seconds of the horizon. Each search round is one batch rollout
of every direction at once (:func:`evaluate`), keeping the invariant *settles at lo, not at hi*.
Each finite critical distance is confirmed by re-simulation at +-``basin.confirm_margin``
(:func:`confirm`); where settling is not monotone along a ray and that fails, the re-search
(:func:`research`) looks for the nearest crossing that confirms, one batch rollout of the usual
width a round, scanning the ray afresh where every crossing seen failed.
"""

from __future__ import annotations

import functools
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from auvjax import batch, config, controller, kinematics, lyapunov
from auvjax.analysis import rays
from auvjax.analysis.intervals import binomial_interval
from auvjax.analysis.monitors import tail_error_monitor
from auvjax.config import monitor_spec
from auvjax.io import plots, results

#: Why a start does not settle: its pitch is refused, the rollout diverged, or it is outside the
#: tolerance ball during the final ``hold`` seconds (0: it settles).
CAUSES = ("settles", "pitch_refused", "diverged", "not_settled")
#: The margin of a start that is refused or diverged (log of the normalised squared error).
BAD_MARGIN = 30.0


class Space(NamedTuple):
    """The scaled start space: ``eta_d`` (6,) the target; ``scale`` (d,) per component, metres
    per metre on the position, rad per m on the angles, (m/s) / m and (rad/s) / m on the
    velocity (d = 12 only)."""

    eta_d: np.ndarray
    scale: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.scale.size)


def space_of(cfg: config.Config) -> Space:
    """The :class:`Space` of ``cfg.basin`` about ``cfg.target``."""
    b = cfg.basin
    scale = [1.0] * 3 + [b.angle_per_m] * 3
    if b.velocity:
        scale += [b.speed_per_m] * 3 + [b.rate_per_m] * 3
    return Space(np.asarray(cfg.target.eta_d, float), np.asarray(scale, float))


def draw_directions(n: int, dim: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` directions (n, dim), uniform on the unit sphere (normalised Gaussians)."""
    if n < 1:
        raise ValueError(f"basin.directions: must be >= 1, got {n}")
    g = rng.standard_normal((n, dim))
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def section_directions(k: int, dim: int) -> np.ndarray:
    """``k`` directions (k, dim) evenly spaced in the x-z plane of the position offset."""
    a = 2.0 * np.pi * np.arange(k) / max(k, 1)
    u = np.zeros((k, dim))
    u[:, 0], u[:, 2] = np.cos(a), np.sin(a)
    return u


def draw_ball(n: int, dim: int, s_max: float, rng: np.random.Generator):
    """(u (n, dim), s (n,)): ``n`` points uniform in the ball of radius ``s_max`` of the scaled
    space, as direction and distance."""
    u = draw_directions(n, dim, rng)
    return u, s_max * rng.uniform(size=n) ** (1.0 / dim)


def ball_volume(dim: int, radius: float) -> float:
    """Volume of the ``dim``-ball of ``radius``, pi^(d/2) / Gamma(d/2 + 1) r^d."""
    return math.pi ** (dim / 2) / math.gamma(dim / 2 + 1) * radius**dim


def starts(space: Space, u, s, xp=np):
    """(eta0 (N, 6), nu0 (N, 6)) of the starts at distances ``s`` (N,) along ``u`` (N, d)."""
    z = s[:, None] * u * xp.asarray(space.scale, u.dtype)
    eta0 = xp.asarray(space.eta_d, u.dtype) + z[:, :6]
    nu0 = z[:, 6:] if space.dim > 6 else xp.zeros_like(eta0)
    return eta0, nu0


class Programs(NamedTuple):
    """What one search evaluates with, built by :func:`programs`: the closed loop, its dtype,
    the space, the step, the number of steps, the monitors (static) and the settling window's
    start ``t_from`` (s) and the rollouts' ``sim`` (one stored sample: the summary is used)."""

    system: Any
    dtype: Any
    space: Space
    dt: float
    n_steps: int
    spec: Any
    t_from: float
    sim: Any


def programs(cfg: config.Config, dtype) -> Programs:
    """The :class:`Programs` of ``cfg`` in ``dtype``; ValueError naming the key when the settling
    window ``basin.hold`` does not fit the horizon."""
    n_steps = config.n_steps(cfg)
    dt = cfg.sim.dt
    hold_steps = int(round(cfg.basin.hold / dt))
    if hold_steps >= n_steps:
        raise ValueError(
            f"basin.hold: {cfg.basin.hold} s must be shorter than sim.t_final ({cfg.sim.t_final} s)"
        )
    t_from = (n_steps - hold_steps) * dt
    st = cfg.settle
    # the tail monitor starts half a step early: sample times are k * dt in the run's dtype
    tail = tail_error_monitor(tuple(cfg.target.eta_d), st.pos_tol, st.ang_tol, t_from - 0.5 * dt)
    spec = monitor_spec(cfg, dtype, extra=(tail,))
    sim = config.sim_of(cfg, save_every=n_steps)
    system = config.build_system(cfg, dtype)
    return Programs(system, dtype, space_of(cfg), dt, n_steps, spec, t_from, sim)


@functools.partial(jax.jit, static_argnames=("n_steps", "spec", "t_from", "sim", "tangent"))
def _evaluate(system, eta_d, scale, u, s, dt, n_steps, spec, t_from, sim, tangent):
    dim = u.shape[1]

    def run(s):
        z = s[:, None] * u * scale
        eta0 = eta_d + z[:, :6]
        nu0 = z[:, 6:] if dim > 6 else jnp.zeros_like(eta0)
        refused = kinematics.near_singular(eta0.T)
        # a refused start is rolled out from the target instead (never NaN) and counted out
        eta_safe = jnp.where(refused[:, None], eta_d, eta0)
        nu_safe = jnp.where(refused[:, None], 0.0, nu0)
        x0 = batch.initial_states(system, eta_safe, nu_safe)
        _, summ = batch.rollout_batch(
            system,
            x0,
            dt,
            n_steps,
            sim=sim,
            store=False,
            monitors=spec,
            shard="auto",
        )
        settle, vcheck, tail = summ.monitors[:3]
        bad = refused | summ.diverged
        settled = ~bad & (settle.ball <= t_from + 0.5 * dt)
        margin = jnp.where(bad, BAD_MARGIN, jnp.log(jnp.maximum(tail, 1e-30)))
        cause = jnp.where(refused, 1, jnp.where(summ.diverged, 2, jnp.where(settled, 0, 3))).astype(
            jnp.int32
        )
        aux = dict(
            settle_time=settle.ball,
            settled=settled,
            cause=cause,
            v_increase_count=vcheck.count,
            v_max_increase=summ.v_max_increase,
        )
        return margin, aux

    if not tangent:
        margin, aux = run(s)
        return dict(aux, margin=margin)
    (margin, aux), (dmargin, _) = jax.jvp(run, (s,), (jnp.ones_like(s),))
    return dict(aux, margin=margin, dmargin=dmargin)


def evaluate(p: Programs, u: np.ndarray, s: np.ndarray, tangent: bool = False, chunk=None):
    """Roll out the starts at distances ``s`` (N,) along ``u`` (N, d), in batches of ``chunk``
    members (default N; the last padded, so every batch has one shape and one program). NumPy
    arrays (N,): ``settle_time`` (inf: never), ``settled``, ``cause`` (index into
    :data:`CAUSES`), ``v_increase_count``, ``v_max_increase``, ``margin`` (log of the tail
    monitor's normalised squared error: <= 0 where settled; :data:`BAD_MARGIN` where refused or
    diverged) and, with ``tangent``, ``dmargin`` = d margin / d s by ``jax.jvp``."""
    u, s = np.asarray(u, float), np.asarray(s, float)
    n = s.size
    chunk = int(chunk or n)
    parts = []
    for start in range(0, n, chunk):
        idx = np.minimum(np.arange(start, start + chunk), n - 1)
        out = _evaluate(
            p.system,
            jnp.asarray(p.space.eta_d, p.dtype),
            jnp.asarray(p.space.scale, p.dtype),
            jnp.asarray(u[idx], p.dtype),
            jnp.asarray(s[idx], p.dtype),
            jnp.asarray(p.dt, p.dtype),
            p.n_steps,
            p.spec,
            p.t_from,
            p.sim,
            tangent,
        )
        parts.append({k: np.asarray(v)[: min(chunk, n - start)] for k, v in out.items()})
    return {k: np.concatenate([q[k] for q in parts]) for k in parts[0]}


def _round(s: np.ndarray, ev: dict) -> dict:
    keys = ("settled", "v_increase_count", "cause", "settle_time")
    return {"s": s, **{k: ev[k] for k in keys}}


def search(p: Programs, u: np.ndarray, s_max: float, bisection: int, newton: int, bar=None):
    """The critical distance along every direction of ``u`` (N, d) in [0, ``s_max``].

    Round 0 rolls out every direction at ``s_max``; one that settles there settles throughout
    the range. The others are bisected ``bisection`` rounds from [0, s_max] (s = 0, the target
    at rest, settles), then ``newton`` safeguarded Newton rounds on the smooth margin (its
    derivative by ``jax.jvp``): each round evaluates the current estimate, moves ``lo`` or ``hi``
    to it by whether it settled, and takes the Newton step where it lands strictly inside the
    bracket, the midpoint elsewhere. Every round keeps *settled at lo, not at hi*. Returns NumPy
    arrays (N,): ``lo``, ``hi``, ``s_star`` (the final estimate, inside [lo, hi]; ``s_max``
    where settling throughout), ``throughout``, ``cause_hi`` (why the start at ``hi`` does not
    settle), ``settle_time_lo`` (s; at ``lo``), ``newton_steps`` (rounds whose Newton step was
    taken) and ``rounds`` (per round a dict of ``s``, ``settled``, ``v_increase_count``,
    ``cause`` and ``settle_time``).
    """
    n = u.shape[0]

    def tick():
        if bar is not None:
            bar.update(1)

    ev = evaluate(p, u, np.full(n, s_max))
    tick()
    throughout = ev["settled"].copy()
    lo = np.where(throughout, s_max, 0.0)
    hi = np.full(n, float(s_max))
    cause_hi = np.where(throughout, 0, ev["cause"])
    t_lo = np.where(throughout, ev["settle_time"], 0.0)
    rounds = [_round(np.full(n, float(s_max)), ev)]
    active = ~throughout

    def update(s, ev):
        nonlocal lo, hi, cause_hi, t_lo
        ok, no = active & ev["settled"], active & ~ev["settled"]
        lo, t_lo = np.where(ok, s, lo), np.where(ok, ev["settle_time"], t_lo)
        hi, cause_hi = np.where(no, s, hi), np.where(no, ev["cause"], cause_hi)
        rounds.append(_round(s, ev))

    for _ in range(bisection):
        s = np.where(active, 0.5 * (lo + hi), s_max)
        update(s, evaluate(p, u, s))
        tick()
    s = np.where(active, 0.5 * (lo + hi), s_max)
    taken = np.zeros(n, int)
    for _ in range(newton):
        ev = evaluate(p, u, s, tangent=True)
        update(s, ev)
        tick()
        with np.errstate(all="ignore"):
            step = s - ev["margin"] / ev["dmargin"]
        inside = np.isfinite(step) & (step > lo) & (step < hi) & active
        taken += inside
        s = np.where(inside, step, np.where(active, 0.5 * (lo + hi), s_max))
    return {
        "lo": lo,
        "hi": hi,
        "s_star": s,
        "throughout": throughout,
        "cause_hi": cause_hi,
        "settle_time_lo": t_lo,
        "newton_steps": taken,
        "rounds": rounds,
    }


def confirm(p: Programs, u: np.ndarray, found: dict, margin: float, s_max: float, chunk=None):
    """Re-simulate every direction of ``found`` (:func:`search`) with ``p`` (float64): a finite
    critical distance s* at (1 - margin) s*, which must settle, and (1 + margin) s*, which must
    not; a direction settling throughout at ``s_max``, which must settle. Returns (N,) arrays
    ``inside_settles``, ``outside_settles`` (False where settling throughout) and
    ``confirmed``, and of the pair ``s_inside``, ``s_outside``, ``inside_cause``,
    ``outside_cause``, ``inside_settle_time`` and ``outside_settle_time`` (the outside start's
    only where finite)."""
    fin = ~found["throughout"]
    s_in = np.where(fin, (1.0 - margin) * found["s_star"], s_max)
    s_out = (1.0 + margin) * found["s_star"]
    n = u.shape[0]
    ev = evaluate(p, np.concatenate([u, u[fin]]), np.concatenate([s_in, s_out[fin]]), chunk=chunk)
    inside = ev["settled"][:n]
    outside = np.zeros(n, bool)
    outside[fin] = ev["settled"][n:]
    cause_out, t_out = np.zeros(n, int), np.full(n, np.inf)
    cause_out[fin], t_out[fin] = ev["cause"][n:], ev["settle_time"][n:]
    return {
        "inside_settles": inside,
        "outside_settles": outside,
        "confirmed": inside & ~outside,
        "s_inside": s_in,
        "s_outside": s_out,
        "inside_cause": ev["cause"][:n],
        "outside_cause": cause_out,
        "inside_settle_time": ev["settle_time"][:n],
        "outside_settle_time": t_out,
    }


#: How a direction's confirmation ended (:func:`research`): a crossing confirmed (at once, after
#: the re-search or found by the scan); no crossing sampled holds at the margin's scale and the
#: ray settles at every sampled start beyond its last failing one, up to the scan's end past
#: ``s_max`` (``settles_beyond``: it fails only in pockets below that); every crossing sampled,
#: the scan's included, failed its pair (``exhausted``); the rounds ran out with crossings or
#: scan starts left (``rounds_out``); or none (a direction settling throughout).
OUTCOMES = ("confirmed", "settles_beyond", "exhausted", "rounds_out", "none")


def _histories(found: dict, conf: dict, extra=()) -> list[list[tuple]]:
    """Per direction every (s, settled, cause, settle time) evaluated so far: s = 0 (the target
    at rest, settles), each search round's start, those of ``extra`` (round dicts like the
    search's: in :func:`run`, the Lyapunov estimate's rounds at s_max / 2^k) and the
    confirmation pair."""
    n = found["s_star"].size
    fin = ~np.asarray(found["throughout"], bool)
    hist = [[(0.0, True, 0, 0.0)] for _ in range(n)]
    cols = [
        (r["s"], r["settled"], r["cause"], r["settle_time"]) for r in [*found["rounds"], *extra]
    ]
    cols.append(
        (conf["s_inside"], conf["inside_settles"], conf["inside_cause"], conf["inside_settle_time"])
    )
    pair_out = (
        conf["s_outside"],
        conf["outside_settles"],
        conf["outside_cause"],
        conf["outside_settle_time"],
    )
    for i in range(n):
        for c in cols + ([pair_out] if fin[i] else []):
            hist[i].append((float(c[0][i]), bool(c[1][i]), int(c[2][i]), float(c[3][i])))
    return hist


def _entry(h: list[tuple], s: float, ok: bool) -> tuple:
    return next(e for e in h if e[0] == s and e[1] == ok)


def research(
    ev,
    found: dict,
    conf: dict,
    margin: float,
    rounds: int,
    bar=None,
    *,
    width: int | None = None,
    s_max: float | None = None,
    extra=(),
):
    """After the confirmation ``conf`` (:func:`confirm`) of ``found`` (:func:`search`), find
    along every finite direction the nearest crossing that confirms at +-``margin``, for at
    most ``rounds`` rounds; each round is one call ``ev(idx, s)`` over the directions still
    open: the starts at distances ``s`` (k,) along the directions ``idx`` (k,), returning (k,)
    arrays ``settled``, ``cause`` and ``settle_time`` (in :func:`run`, one batch rollout in
    float64, padded to the batch's ``width``).

    Per direction every (s, settled) evaluated is kept (:func:`_histories`, with the rounds of
    ``extra``). The crossings they bracket that no pair has tested yet (:func:`rays.candidates`),
    nearest first, are bisected until :func:`rays.narrow`, then confirmed by the pair (1 -+
    ``margin``) s* at their midpoint s*; a failed pair leaves its bracket tried, and the starts
    of that pair bracket new crossings (below a failing inside start, above a settling outside
    one). Where a crossing confirms, only crossings below it are worked on further: the one
    reported is the nearest crossing that confirms among those the simulated starts bracket.
    Where none is left untried and none confirmed, the ray is scanned: the starts of
    :func:`rays.scan_grid` from half its nearest failing start up to ``(1 + 2 margin) s_max``,
    nearest first (the scan brackets every crossing that holds at the margin's scale there; its
    end lets a crossing whose inside start (1 - margin) s* lies in the range, or just past it,
    be bracketed: the range bounds the search, not the physics). Each round, every open
    direction gets its first point (a midpoint, a scan start) or pair; the rest of the
    ``width`` points (None: none) go round the open directions, one more each in turn, to
    their further bisection points, pairs and scan starts in that order. The bracket invariant
    holds throughout: settled at lo, not at hi, both evaluated.

    Returns (``found``, ``conf``) updated: ``lo``, ``hi``, ``s_star``, ``cause_hi``,
    ``settle_time_lo``, ``inside_settles``, ``outside_settles`` and ``confirmed`` those of the
    crossing confirmed or, where none, of the nearest one whose pair failed;
    ``search_s_star`` (the search's estimate), ``non_monotone`` (:func:`rays.non_monotone`),
    ``research_rounds`` (rounds the direction was evaluated in), ``outcome`` (index into
    :data:`OUTCOMES`), ``scanned``, ``nearest_failing`` and ``last_failing`` (the nearest and
    farthest failing start evaluated along the ray, inf and -inf where none), ``last_settling``
    (the farthest settling one), ``crossings_seen`` (how many crossings the simulated starts
    bracket),
    ``nearer_untried`` (crossings and scan starts below the confirmed crossing left when the
    rounds ran out), ``rounds_used``, ``s_max`` and ``scan_end``. ``rounds`` = 0: the
    confirmation alone."""
    search_s = np.array(found.get("search_s_star", found["s_star"]), float)
    found = {k: (np.array(v, copy=True) if k != "rounds" else v) for k, v in found.items()}
    conf = {k: np.array(v, copy=True) for k, v in conf.items()}
    n = found["s_star"].size
    fin = ~np.asarray(found["throughout"], bool)
    if s_max is None:
        s_max = float(np.max(found["rounds"][0]["s"]))
    s_end = (1.0 + 2.0 * margin) * s_max
    hist = _histories(found, conf, extra)
    taken = np.zeros(n, int)
    lo0, hi0, s0 = found["lo"], found["hi"], found["s_star"]
    ray = {
        i: rays.Ray(
            hist[i],
            (
                lo0[i],
                hi0[i],
                s0[i],
                bool(conf["inside_settles"][i]),
                bool(conf["outside_settles"][i]),
            ),
            bool(conf["confirmed"][i]),
            margin,
            s_end,
        )
        for i in np.flatnonzero(fin)
    }

    def keep(i, lo, hi, s_star, in_ok, out_ok):
        h = hist[i]
        found["lo"][i], found["hi"][i], found["s_star"][i] = lo, hi, s_star
        found["settle_time_lo"][i] = _entry(h, lo, True)[3]
        found["cause_hi"][i] = _entry(h, hi, False)[2]
        conf["inside_settles"][i], conf["outside_settles"][i] = in_ok, out_ok
        conf["confirmed"][i] = in_ok and not out_ok

    used = 0
    slots = int(width or 0)
    while used < rounds:
        open_ = [i for i, r in ray.items() if r.pending()]
        for i in open_:
            ray[i].start_scan(s_max)
        lists = {i: ray[i].wants(max(slots, 1)) for i in open_}
        open_ = [i for i in open_ if lists[i]]
        if not open_:
            break
        idx, s, pairs = rays.fill_round(lists, open_, slots)
        e = ev(np.asarray(idx), np.asarray(s, float))
        used += 1
        if bar is not None:
            bar.update(1)
        taken[open_] += 1
        for q, i in enumerate(idx):
            row = (s[q], bool(e["settled"][q]), int(e["cause"][q]), float(e["settle_time"][q]))
            hist[i].append(row)
        for i, bracket, q in pairs:
            ray[i].record_pair(bracket, bool(e["settled"][q]), bool(e["settled"][q + 1]))
    outcome = np.where(fin, OUTCOMES.index("confirmed"), OUTCOMES.index("none"))
    untried = np.zeros(n, int)
    for i, r in ray.items():
        if r.best is not None:
            keep(i, *r.best)
            untried[i] = len(r.candidates()) + len(r.scan_left())
            continue
        keep(i, *min(r.failed, key=lambda rec: rec[0]))
        if r.pending():
            outcome[i] = OUTCOMES.index("rounds_out")
        elif max(hist[i], key=lambda e: e[0])[1]:
            outcome[i] = OUTCOMES.index("settles_beyond")
        else:
            outcome[i] = OUTCOMES.index("exhausted")
    found["search_s_star"] = search_s
    conf.update(
        _ray_summary(hist, fin),
        research_rounds=taken,
        outcome=outcome,
        scanned=np.array([i in ray and ray[i].grid is not None for i in range(n)]),
        nearer_untried=untried,
        rounds_used=used,
        s_max=s_max,
        scan_end=s_end,
    )
    return found, conf


def _ray_summary(hist: list[list[tuple]], fin: np.ndarray) -> dict:
    """Per direction, from every start evaluated along its ray (:func:`_histories`):
    ``non_monotone``, the nearest and farthest failing start (inf, -inf where none), the
    farthest settling one and how many crossings the starts bracket."""
    bad = [[e[0] for e in h if not e[1]] for h in hist]
    good = [[e[0] for e in h if e[1]] for h in hist]
    crossings = [rays.crossings([e[0] for e in h], [e[1] for e in h]) for h in hist]
    return dict(
        non_monotone=np.array([rays.non_monotone(h) for h in hist]) & fin,
        nearest_failing=np.array([min(b, default=np.inf) for b in bad]),
        last_failing=np.array([max(b, default=-np.inf) for b in bad]),
        last_settling=np.array([max(g, default=-np.inf) for g in good]),
        crossings_seen=np.array([len(c) for c in crossings]),
    )


def start_lyapunov(p: Programs, eta0: np.ndarray, nu0: np.ndarray) -> np.ndarray:
    """V(0) (N,) of Theorem 1 (:func:`auvjax.lyapunov.lyapunov`, eps(0) = 0) at the starts
    ``eta0``, ``nu0`` (N, 6), refused ones included."""
    eta = jnp.asarray(eta0.T, p.dtype)
    zf = controller.init(p.system.ctrl, eta)
    v = lyapunov.lyapunov(p.system.plant, p.system.ctrl, eta, jnp.asarray(nu0.T, p.dtype), zf)
    return np.asarray(v, float)


def sublevel_radius(p: Programs, u: np.ndarray, level, s_max: float, rounds: int = 60):
    """Per direction of ``u`` (N, d) the distance in [0, ``s_max``] where V(0) reaches ``level``
    (bisection on V(0) alone, no rollout; V(0) grows along a ray); 0 for ``level`` None."""
    n = u.shape[0]
    if level is None:
        return np.zeros(n)
    lo, hi = np.zeros(n), np.full(n, float(s_max))
    below = start_lyapunov(p, *starts(p.space, u, hi)) <= level
    lo = np.where(below, hi, lo)
    for _ in range(rounds):
        mid = 0.5 * (lo + hi)
        ok = start_lyapunov(p, *starts(p.space, u, mid)) <= level
        lo, hi = np.where(ok & ~below, mid, lo), np.where(~ok & ~below, mid, hi)
    return lo


def lyapunov_level(v0: np.ndarray, good: np.ndarray) -> dict[str, Any]:
    """The largest sampled level c of V(0) such that every simulated start with V(0) <= c is
    ``good`` (settled with V never rising beyond the V check's tolerance): ``level`` (None when
    the smallest V(0) is already bad), ``count`` (starts with V(0) <= c), ``limited_by_samples``
    (every sample good: c is the largest V(0) seen), ``first_bad_v0`` (the V(0) of the smallest
    bad sample, None if none)."""
    order = np.argsort(v0, kind="stable")
    bad = np.flatnonzero(~good[order])
    j = int(bad[0]) if bad.size else v0.size
    # ties with the first bad value are not below it
    while j > 0 and bad.size and v0[order[j - 1]] >= v0[order[j]]:
        j -= 1
    return {
        "level": float(v0[order[j - 1]]) if j > 0 else None,
        "count": j,
        "limited_by_samples": not bad.size,
        "first_bad_v0": float(v0[order[bad[0]]]) if bad.size else None,
    }


def confirmation_text(conf: dict, i: int, margin: float) -> str:
    """basin.json's ``confirmation`` of direction ``i`` of ``conf`` (:func:`research`, with
    ``found``'s lo and s* as ``conf["lo"]`` and ``conf["s_star"]`` where given): which crossing
    is reported and how its confirmation at +-``margin`` ended."""
    at = f"\u00b1{100 * margin:g} %"
    mono = not conf["non_monotone"][i]
    shape = "" if mono else " (non-monotone)"
    outcome = OUTCOMES[int(conf["outcome"][i])]
    scanned = bool(conf.get("scanned", np.zeros(i + 1, bool))[i])
    if outcome == "none":
        return "confirmed" if conf["confirmed"][i] else "unconfirmed: does not settle at s_max"
    if outcome == "confirmed":
        if mono:
            text = f"confirmed at {at}: the one crossing the simulated starts bracket"
        else:
            text = (
                f"confirmed at {at}: the nearest crossing that holds at {at} among those the "
                "simulated starts bracket" + (" (found by the scan)" if scanned else "")
            )
            f, lo = float(conf["nearest_failing"][i]), conf.get("lo")
            if lo is not None and f < lo[i]:
                text += (
                    f"; the ray also fails nearer, from s = {f:.4g}, in pockets whose crossings "
                    f"fail at {at}"
                )
        if conf.get("nearer_untried") is not None and conf["nearer_untried"][i]:
            text += "; nearer crossings or scan starts left untried: basin.confirm_rounds ran out"
        s_star, s_max = conf.get("s_star"), conf.get("s_max")
        if s_star is not None and s_max is not None and s_star[i] > s_max:
            text += (
                f"; past s_max = {float(s_max):g} (the range bounds the search, not the physics)"
            )
        return text
    if outcome == "settles_beyond":
        return (
            f"unconfirmed{shape}: no crossing sampled holds at {at}; the ray settles at every "
            f"sampled start beyond its last failing one (s = {float(conf['last_failing'][i]):.4g})"
            f", up to the scan's end {float(conf['scan_end']):.4g}, past s_max"
        )
    if outcome == "exhausted":
        text = (
            f"unconfirmed{shape}: every crossing the simulated starts bracket, the scan's "
            f"included, failed at {at}"
        )
        a, b = float(conf["nearest_failing"][i]), float(conf["last_settling"][i])
        if a < b:
            text += (
                f": from s = {a:.4g} to {b:.4g} the ray alternates between settling and failing "
                f"({int(conf['crossings_seen'][i])} crossings) at scales finer than {at}"
            )
        return text
    return f"unconfirmed{shape}: no crossing confirmed within basin.confirm_rounds"


def _per_direction(u, found, conf, space: Space, s_max: float, margin: float) -> list[dict]:
    rows = []
    eta0, nu0 = starts(space, u, found["s_star"])
    for i in range(u.shape[0]):
        through = bool(found["throughout"][i])
        rows.append(
            {
                "direction": u[i].tolist(),
                "status": "settles_throughout" if through else "finite",
                "critical_distance": None if through else float(found["s_star"][i]),
                "bracket": [float(found["lo"][i]), float(found["hi"][i])],
                "range": [0.0, s_max],
                "bounded_by": None if through else CAUSES[int(found["cause_hi"][i])],
                "start_eta0": eta0[i].tolist(),
                "start_nu0": nu0[i].tolist(),
                "settle_time_at_lo_s": float(found["settle_time_lo"][i]),
                "newton_steps_taken": int(found["newton_steps"][i]),
                "confirmation": confirmation_text(
                    dict(conf, lo=found["lo"], s_star=found["s_star"]), i, margin
                ),
                "inside_settles": bool(conf["inside_settles"][i]),
                "outside_settles": bool(conf["outside_settles"][i]),
                "search_critical_distance": None if through else float(found["search_s_star"][i]),
                "non_monotone": bool(conf["non_monotone"][i]),
                "research_rounds": int(conf["research_rounds"][i]),
                "confirmation_outcome": OUTCOMES[int(conf["outcome"][i])],
                "scanned": bool(conf["scanned"][i]),
                "crossings_seen": int(conf["crossings_seen"][i]),
                "nearest_failing_start": (
                    float(conf["nearest_failing"][i])
                    if np.isfinite(conf["nearest_failing"][i])
                    else None
                ),
            }
        )
    return rows


def section_grid(k: int, s_max: float, dim: int):
    """(x (k,), z (k,), u (k*k, d), s (k*k,)): the grid of the x-z section through the target
    (position offsets in [-s_max, s_max], target attitude, at rest)."""
    x = np.linspace(-s_max, s_max, k)
    xx, zz = np.meshgrid(x, x, indexing="ij")
    r = np.hypot(xx, zz).ravel()
    u = np.zeros((r.size, dim))
    safe = np.where(r > 0, r, 1.0)
    u[:, 0], u[:, 2] = xx.ravel() / safe, zz.ravel() / safe
    u[r == 0, 0] = 1.0
    return x, x, u, r


def run(
    cfg: config.Config, dtype, out: str | Path, *, progress: bool = True, figures: bool = True
) -> dict:
    """The whole study: the search along the directions (and the section's rays), their
    float64 confirmation, the sampled volume, the Lyapunov level, the section; writes
    ``basin.json``, ``basin.npz`` and (``figures``) the PNG figures into ``out``. Returns the
    summary of ``basin.json``."""
    b = cfg.basin
    t0 = time.perf_counter()
    p = programs(cfg, dtype)
    out = Path(out)
    rng = np.random.default_rng(b.seed)
    dim = p.space.dim
    u = np.concatenate(
        [draw_directions(b.directions, dim, rng), section_directions(b.section_rays, dim)]
    )
    width = u.shape[0]
    n_chunks = -(-b.samples // width) + -(-(b.section_grid**2) // width) + b.lyapunov_rounds
    bar = tqdm(
        total=1 + b.bisection + b.newton + n_chunks + 1 + b.confirm_rounds,
        desc="basin",
        unit="round",
        disable=not progress,
    )
    try:
        found = search(p, u, b.distance_max, b.bisection, b.newton, bar)
        u_v, s_v = draw_ball(b.samples, dim, b.distance_max, rng)
        vol = evaluate(p, u_v, s_v, chunk=width)
        bar.update(-(-b.samples // width))
        gx, gz, u_g, s_g = section_grid(b.section_grid, b.distance_max, dim)
        sec = evaluate(p, u_g, s_g, chunk=width)
        bar.update(-(-(b.section_grid**2) // width))
        s_ly = b.distance_max * 2.0 ** -np.arange(1, b.lyapunov_rounds + 1)
        small = [evaluate(p, u, np.full(width, sk)) for sk in s_ly]
        bar.update(b.lyapunov_rounds)
        # confirmation in float64 (a float32 search is re-simulated in float64)
        p64 = p if np.dtype(dtype) == np.float64 else programs(cfg, config.dtype_of(cfg, True))
        conf = confirm(p64, u, found, b.confirm_margin, b.distance_max, chunk=width)
        bar.update(1)

        def ev(idx, s):
            return evaluate(p64, u[idx], s, chunk=width)

        # the Lyapunov estimate's rounds at s_max / 2^k are starts along the same rays: a
        # failing one among them is a crossing nearer than the search's
        extra = [_round(np.full(width, sk), e) for e, sk in zip(small, s_ly, strict=True)]
        found, conf = research(
            ev,
            found,
            conf,
            b.confirm_margin,
            b.confirm_rounds,
            bar,
            width=width,
            s_max=b.distance_max,
            extra=extra,
        )
        # the re-search ends early once every direction is confirmed: the bar ends there, full
        bar.total = bar.n
        bar.refresh()
    finally:
        bar.close()
    # the level from every start simulated (the rounds at s_max / 2^k reach the small starts
    # that uniform samples of a 12-D ball almost never do), its volume from the uniform samples
    pool_u, pool_s, pool_good = _lyapunov_pool(
        found["rounds"], small, s_ly, u, vol, sec, (u_v, s_v), (u_g, s_g)
    )
    pool_v0 = start_lyapunov(p64, *starts(p.space, pool_u, pool_s))
    lyap = lyapunov_level(pool_v0, pool_good)
    v0 = start_lyapunov(p64, *starts(p.space, u_v, s_v))
    wall = time.perf_counter() - t0

    nd = b.directions
    volume = _volume_summary(vol, found["s_star"][:nd], dim, b.distance_max, p.space.scale)
    lyapunov_ = _lyapunov_summary(
        lyap,
        v0,
        vol,
        pool_v0.size,
        volume,
        sublevel_radius(p64, u[:nd], lyap["level"], b.distance_max),
        b.distance_max,
        dim,
    )
    rows = _per_direction(u, found, conf, p.space, b.distance_max, b.confirm_margin)
    summary = {
        "settings": config.summary_settings(
            cfg,
            dtype,
            basin=config.to_table(b),
            actuators=config.to_table(cfg.actuators),
            current=config.to_table(cfg.current),
            sensing=config.to_table(cfg.sensing),
            dimension=dim,
            scale=p.space.scale.tolist(),
            settling_window_from_s=p.t_from,
            confirmation_dtype="float64",
        ),
        "directions": _directions_summary(found, conf, rows, nd),
        "section_rays": rows[nd:],
        "volume": volume,
        "lyapunov": lyapunov_,
        "wall_time_s": wall,
        "peak_rss_mb": results.peak_rss_mb(),
        "metadata": results.run_metadata(cfg, b.seed, dtype),
    }
    arrays = {
        **_direction_arrays(u, found, conf),
        "sample_u": u_v,
        "sample_s": s_v,
        "sample_settled": vol["settled"],
        "sample_settle_time": vol["settle_time"],
        "sample_v0": v0,
        "sample_v_increase_count": vol["v_increase_count"],
        "pool_u": pool_u,
        "pool_s": pool_s,
        "pool_v0": pool_v0,
        "pool_good": pool_good,
        "section_x": gx,
        "section_z": gz,
        "section_settle_time": np.where(sec["settled"], sec["settle_time"], np.inf).reshape(
            gx.size, gz.size
        ),
    }
    _write(out, summary, arrays, nd, figures)
    return summary


def _lyapunov_pool(rounds, small, s_ly, u, vol, sec, samples, grid):
    """Every start simulated, for the Lyapunov level: the search's ``rounds``, the ``small``
    rounds at the distances ``s_ly`` along the directions ``u`` (they reach the small starts
    that uniform samples of a 12-D ball almost never do), the uniform ``samples`` (u, s) and
    the section's ``grid`` (u, s); returns their (u, s) and whether each settled with V never
    rising."""
    rounds = rounds + [
        dict(e, s=np.full(u.shape[0], sk)) for e, sk in zip(small, s_ly, strict=True)
    ]
    pool_u = np.concatenate([u] * len(rounds) + [samples[0], grid[0]])
    pool_s = np.concatenate([r["s"] for r in rounds] + [samples[1], grid[1]])
    good = [r["settled"] & (r["v_increase_count"] == 0) for r in [*rounds, vol, sec]]
    return pool_u, pool_s, np.concatenate(good)


def _direction_arrays(u, found, conf) -> dict:
    """basin.npz's arrays of the directions (the section's rays after the drawn ones)."""
    return {
        "directions": u,
        "lo": found["lo"],
        "hi": found["hi"],
        "s_star": found["s_star"],
        "throughout": found["throughout"],
        "confirmed": conf["confirmed"],
        "search_s_star": found["search_s_star"],
        "non_monotone": conf["non_monotone"],
        "research_rounds": conf["research_rounds"],
        "scanned": conf["scanned"],
    }


def _volume_summary(vol: dict, s_star: np.ndarray, dim: int, s_max: float, scale) -> dict:
    """basin.json's ``volume``: the settled fraction of the uniform samples ``vol`` with its
    exact interval, in scaled units of the search ball, and ``ray_fraction`` (the mean of
    ``(s*/s_max)^dim`` over the directions' ``s_star``)."""
    k, n = int(vol["settled"].sum()), int(vol["settled"].size)
    box = ball_volume(dim, s_max)
    return {
        "samples": n,
        "settled": k,
        "fraction": k / n,
        "fraction_ci95": list(binomial_interval(k, n)),
        "search_ball_volume_scaled": box,
        "volume_scaled": k / n * box,
        "volume_scaled_ci95": [x * box for x in binomial_interval(k, n)],
        "scale_product": float(np.prod(scale)),
        "ray_fraction": float(np.mean((np.minimum(s_star, s_max) / s_max) ** dim)),
    }


def _lyapunov_summary(lyap, v0, vol, simulated, volume, r_c, s_max, dim) -> dict:
    """basin.json's ``lyapunov``: the level ``lyap`` (:func:`lyapunov_level`) over
    ``simulated`` starts, the uniform samples below it (their ``v0``) against the basin's
    ``volume``, and the sublevel set's radius ``r_c`` along each direction."""
    n, k = int(vol["settled"].size), volume["settled"]
    lyap_k = int(np.sum(v0 <= lyap["level"])) if lyap["level"] is not None else 0
    lyap_ray = float(np.mean((r_c / s_max) ** dim))
    ray_frac = volume["ray_fraction"]
    return {
        **lyap,
        "simulated_starts": int(simulated),
        "samples_below_level": lyap_k,
        "fraction": lyap_k / n,
        "fraction_ci95": list(binomial_interval(lyap_k, n)),
        "ratio_to_basin": lyap_k / n / volume["fraction"] if k else None,
        "ray_fraction": lyap_ray,
        "ray_ratio_to_basin": lyap_ray / ray_frac if ray_frac > 0 else None,
        "sublevel_radius_range": [float(r_c.min()), float(r_c.max())],
        "samples_with_v_rise": int((vol["v_increase_count"] > 0).sum()),
        "settled_with_v_rise": int((vol["settled"] & (vol["v_increase_count"] > 0)).sum()),
    }


def _directions_summary(found: dict, conf: dict, rows: list, nd: int) -> dict:
    """basin.json's ``directions``: the counts of the first ``nd`` directions (the section's
    rays follow them), what bounds the finite ones, their range and their rows."""
    main = slice(0, nd)
    fin = ~found["throughout"][main]
    causes = [r["bounded_by"] for r in rows[:nd] if r["bounded_by"]]
    outcome = conf["outcome"][main]
    return {
        "n": nd,
        "finite": int(fin.sum()),
        "settles_throughout": int((~fin).sum()),
        "confirmed_finite": int((conf["confirmed"][main] & fin).sum()),
        "unconfirmed_finite": int((~conf["confirmed"][main] & fin).sum()),
        "confirmed_throughout": int((conf["confirmed"][main] & ~fin).sum()),
        "non_monotone": int(conf["non_monotone"][main].sum()),
        "researched": int((conf["research_rounds"][main] > 0).sum()),
        "unconfirmed_settles_beyond": int(np.sum(outcome == OUTCOMES.index("settles_beyond"))),
        "unconfirmed_exhausted": int(np.sum(outcome == OUTCOMES.index("exhausted"))),
        "unconfirmed_rounds_out": int(np.sum(outcome == OUTCOMES.index("rounds_out"))),
        "research_rounds_used": int(conf["rounds_used"]),
        "scanned": int(conf["scanned"][main].sum()),
        "confirmed_past_range": int(
            (conf["confirmed"][main] & fin & (found["s_star"][main] > conf["s_max"])).sum()
        ),
        "throughout_failing_nearer": int((~fin & np.isfinite(conf["nearest_failing"][main])).sum()),
        "bounded_by": {c: causes.count(c) for c in CAUSES[1:]},
        "critical_distance_range": (
            [float(found["s_star"][main][fin].min()), float(found["s_star"][main][fin].max())]
            if fin.any()
            else None
        ),
        "rows": rows[:nd],
    }


def _write(out: Path, summary: dict, arrays: dict, nd: int, figures: bool) -> None:
    """basin.npz, basin.json and (``figures``) the PNG figures into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    results.write_npz(
        out / "basin.npz",
        allow_nonfinite=("sample_settle_time", "section_settle_time"),
        metadata=summary["metadata"],
        **arrays,
    )
    results.write_json(out / "basin.json", summary)
    if figures:
        figs = plots.basin_figures(arrays, summary, nd)
        for name, fig in figs.items():
            results.save_figure(fig, out / f"{name}.png")
        plots.close(figs)
