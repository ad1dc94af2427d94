"""Monte Carlo over initial poses: pose distribution, on-the-fly statistics, the command.

Statistics that need every integration step (settling times, V checks) are computed by monitors in
the rollout's scan carry, so only a decimated grid has to be stored: 10,000 rollouts of 6,000 steps
fit in memory.

Definitions (also in the README):

- Pose error ``eb = eta - eta_d``. A sample is *in the tolerance ball* when
  ``|p - p_d| <= pos_tol`` and every ``|angle error| <= ang_tol``.
- *Settling time*: the first sampled time after which the error stays in the tolerance ball up to
  and including the final time (``inf`` when it is outside at the end). Per-axis settling times use
  ``|eb_i| <= pos_tol`` (x, y, z) or ``ang_tol`` (angles) alone.
- *Target set*: the paper's desired region (inside the outer sphere ``r1``; with the repulsive inner
  form also outside ``r2``). *Success*: settled in the tolerance ball or in the target set, and not
  diverged.
- *V check*: an increase ``V(k+1) - V(k) > v_rtol * max(V(0), 1) + v_atol`` between consecutive
  steps counts as a violation of Theorem 1 beyond integration and rounding error; ``v_atol =
  v_ulps * eps * S`` allows for the rounding of V's log-cosh terms near the target (eps: float
  spacing at 1, S = sum(k_d / lam + k_v / (k_filt delta))).
- *Percentile* ``pXX``: the smallest sample value ``v`` such that at least XX % of the samples are
  ``<= v`` (inverted CDF; no interpolation, so a never-settled ``inf`` stays ``inf``).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.rollout import Monitor, Sample

AXES = ("x", "y", "z", "phi", "theta", "psi")
FORCE_AXES = ("surge", "sway", "heave", "roll", "pitch", "yaw")
PERCENTILES = (50, 90, 99)


# ---- monitors ----------------------------------------------------------------------------------


class SettleState(NamedTuple):
    """Times since which a condition has held without a break (``inf`` while it does not hold).

    ball: () pose error in the tolerance ball.  axes: (6,) each |eb_i| within its tolerance.
    region: () position in the target set.
    """

    ball: jax.Array
    axes: jax.Array
    region: jax.Array


def _since(t_in: jax.Array, inside: jax.Array, t: jax.Array) -> jax.Array:
    # t_in stays at the first time of the current unbroken run inside, and resets on leaving
    return jnp.where(inside, jnp.minimum(t_in, t), jnp.inf)


@functools.lru_cache(maxsize=64)
def settle_monitor(
    eta_d: tuple[float, ...],
    pos_tol: float,
    ang_tol: float,
    r1: float,
    r2: float,
    inner: str = "printed",
) -> Monitor:
    """Monitor of settling times (see the module docstring). Its final state is a
    :class:`SettleState` whose entries are the settling times (``inf`` = not settled).

    eta_d: target pose (6 floats); pos_tol m; ang_tol rad; r1, r2 m the paper's sphere radii and
    ``inner`` its inner-region form (they define the target set). Cached, so equal arguments give
    the same monitor object and a jitted rollout is not recompiled.
    """
    target = np.asarray(eta_d, float)
    tol = np.array([pos_tol] * 3 + [ang_tol] * 3)

    def init(s: Sample) -> SettleState:
        inf = jnp.full_like(s.t, jnp.inf)
        return SettleState(inf, jnp.full((6,), jnp.inf, s.t.dtype), inf)

    def update(state: SettleState, s: Sample, w) -> SettleState:
        eb = s.eta - jnp.asarray(target, s.eta.dtype)
        d2 = eb[0] * eb[0] + eb[1] * eb[1] + eb[2] * eb[2]
        in_axes = jnp.abs(eb) <= jnp.asarray(tol, s.eta.dtype)
        in_ball = (d2 <= pos_tol * pos_tol) & jnp.all(in_axes[3:])
        in_region = d2 <= r1 * r1
        if inner == "repulsive":
            in_region = in_region & (d2 >= r2 * r2)
        return SettleState(
            _since(state.ball, in_ball, s.t),
            _since(state.axes, in_axes, s.t),
            _since(state.region, in_region, s.t),
        )

    return Monitor(init, update)


class VCheckState(NamedTuple):
    """v0 () V at t = 0; prev () last V; count () int steps with V(k+1) - V(k) > tolerance."""

    v0: jax.Array
    prev: jax.Array
    count: jax.Array


@functools.lru_cache(maxsize=16)
def v_check_monitor(v_rtol: float, v_atol: float = 0.0) -> Monitor:
    """Monitor counting steps whose V increase exceeds ``v_rtol * max(V(0), 1) + v_atol``.

    Cached on its (float) arguments. Inside a jitted function whose ``v_atol`` depends on traced
    gains use :func:`v_check_monitor_traced` (see :func:`settling_monitors_of`).
    """
    return v_check_monitor_traced(v_rtol, v_atol)


def v_check_monitor_traced(v_rtol: float, v_atol: Any) -> Monitor:
    """:func:`v_check_monitor` with ``v_atol`` any scalar, a tracer included (not cached)."""

    def init(s: Sample) -> VCheckState:
        return VCheckState(s.v, jnp.full_like(s.v, jnp.inf), jnp.zeros((), jnp.int32))

    def update(state: VCheckState, s: Sample, w) -> VCheckState:
        tol = v_rtol * jnp.maximum(state.v0, 1.0) + v_atol
        bad = (s.v - state.prev) > tol
        return VCheckState(state.v0, s.v, state.count + bad.astype(jnp.int32))

    return Monitor(init, update)


def v_tolerance(v0: Any, v_rtol: float, v_atol: float = 0.0) -> np.ndarray:
    """The absolute V-increase tolerance used by :func:`v_check_monitor`."""
    return v_rtol * np.maximum(np.asarray(v0, float), 1.0) + v_atol


def fold(monitor: Monitor, samples: Sample, dt: float | None = None):
    """Fold a monitor over a stacked Sample (leading time axis) the way a rollout does: ``init``
    on the first sample, then ``update`` on every sample in order with trapezoidal weights.
    For checking monitors on hand-built trajectories."""
    n = samples.t.shape[0]
    first = jax.tree.map(lambda a: a[0], samples)
    if dt is None:
        dt = float(samples.t[1] - samples.t[0]) if n > 1 else 0.0
    w = jnp.full((n,), dt, samples.t.dtype).at[0].set(0.5 * dt).at[-1].set(0.5 * dt)

    def body(state, xs):
        s, wk = xs
        return monitor.update(state, s, wk), None

    state, _ = jax.lax.scan(body, monitor.init(first), (samples, w))
    return state


def settling_monitors(cfg: dict, dtype) -> tuple[Monitor, Monitor]:
    """(settle monitor, V-check monitor) with the tolerances of ``cfg["settle"]``."""
    st, rg = cfg["settle"], cfg["regions"]
    rtol, atol = v_tolerances_of(cfg, dtype)
    return (
        settle_monitor(
            tuple(cfg["target"]["eta_d"]),
            st["pos_tol"],
            st["ang_tol"],
            rg["r1"],
            rg["r2"],
            rg["inner"],
        ),
        v_check_monitor(rtol, atol),
    )


class MonitorSpec(NamedTuple):
    """The gain-independent part of :func:`settling_monitors`: hashable, so it can be a static
    argument of a jitted rollout while the gains stay traced data.

    settle: the arguments of :func:`settle_monitor`.  v_rtol: relative V tolerance.
    v_atol_per_scale: ``v_ulps * eps``; the absolute tolerance is this times S of the gains.
    """

    settle: tuple
    v_rtol: float
    v_atol_per_scale: float


def monitor_spec(cfg: dict, dtype) -> MonitorSpec:
    """The :class:`MonitorSpec` of ``cfg`` for ``dtype``."""
    st, rg = cfg["settle"], cfg["regions"]
    is64 = np.dtype(dtype) == np.float64
    return MonitorSpec(
        settle=(
            tuple(float(x) for x in cfg["target"]["eta_d"]),
            float(st["pos_tol"]),
            float(st["ang_tol"]),
            float(rg["r1"]),
            float(rg["r2"]),
            rg["inner"],
        ),
        v_rtol=float(st["v_rtol64"] if is64 else st["v_rtol32"]),
        v_atol_per_scale=float(st["v_ulps"] * np.finfo(np.dtype(dtype)).eps),
    )


def gain_scale(gains) -> jax.Array:
    """S = sum(k_d / lam + k_v / (k_filt delta)) of a :class:`~auvjax.controller.Gains` (traced
    or concrete): the size of V's log-cosh terms, which sets their rounding error."""
    return jnp.sum(gains.k_d / gains.lam) + jnp.sum(gains.k_v / (gains.k_filt * gains.delta))


def settling_monitors_of(spec: MonitorSpec, system) -> tuple[Monitor, Monitor]:
    """(settle monitor, V-check monitor) for ``system``, built inside a jitted function: the V
    check's absolute tolerance is computed from the system's (traced) gains, so a new gain set
    of the same shapes reuses the compiled rollout."""
    atol = spec.v_atol_per_scale * gain_scale(system.ctrl.gains)
    return settle_monitor(*spec.settle), v_check_monitor_traced(spec.v_rtol, atol)


def v_tolerances_of(cfg: dict, dtype) -> tuple[float, float]:
    """(v_rtol, v_atol) of the V check for ``dtype`` (see the module docstring)."""
    st, c = cfg["settle"], cfg["controller"]
    is64 = np.dtype(dtype) == np.float64
    rtol = st["v_rtol64"] if is64 else st["v_rtol32"]
    g = {k: np.broadcast_to(np.asarray(c[k], float), (6,)) for k in ("k_d", "lam", "k_v", "delta")}
    k_filt = np.broadcast_to(np.asarray(c["k_filt"], float), (6,))
    scale = float(np.sum(g["k_d"] / g["lam"]) + np.sum(g["k_v"] / (k_filt * g["delta"])))
    return rtol, float(st["v_ulps"] * np.finfo(np.dtype(dtype)).eps * scale)


def v_rule(cfg: dict, dtype) -> str:
    """The V-check rule in words, with the numbers used."""
    rtol, atol = v_tolerances_of(cfg, dtype)
    return f"V(k+1) - V(k) <= {rtol:g} * max(V(0), 1) + {atol:.3g} between consecutive steps"


# ---- statistics --------------------------------------------------------------------------------


def percentile(x: Any, q: float) -> float:
    """Smallest sample value v with at least q % of the samples <= v (inverted CDF).

    ``inf`` entries count (a never-settled sample); an empty input gives NaN.
    """
    a = np.sort(np.asarray(x, float).ravel())
    if a.size == 0:
        return math.nan
    k = max(int(math.ceil(q / 100.0 * a.size)), 1)
    return float(a[k - 1])


def percentiles(x: Any, qs=PERCENTILES) -> dict[str, float]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` by :func:`percentile`."""
    return {f"p{q}": percentile(x, q) for q in qs}


def statistics(
    *,
    eta_final: np.ndarray,
    eta_d: np.ndarray,
    settle: SettleState,
    peak_tau: np.ndarray,
    v_max_increase: np.ndarray,
    v_count: np.ndarray,
    v_tol: np.ndarray,
    diverged: np.ndarray,
) -> dict[str, Any]:
    """Batch statistics for ``summary.json`` from per-member results (leading axis N).

    Percentiles are over the members that did not diverge; rates are over all N (a diverged
    member is a failure).
    """
    diverged = np.asarray(diverged, bool)
    n = diverged.size
    ok = ~diverged
    eb = np.asarray(eta_final, float) - np.asarray(eta_d, float)
    pos_err = np.linalg.norm(eb[:, :3], axis=1)
    ang_err = np.max(np.abs(eb[:, 3:]), axis=1)
    ball = np.asarray(settle.ball, float)
    region = np.asarray(settle.region, float)
    settled = np.isfinite(ball) & ok
    in_set = np.isfinite(region) & ok
    success = settled | in_set
    v_bad = (np.asarray(v_count) > 0) & ok
    return {
        "n": n,
        "success_rate": float(success.mean()) if n else math.nan,
        "settled_rate": float(settled.mean()) if n else math.nan,
        "target_set_rate": float(in_set.mean()) if n else math.nan,
        "settling_time_s": percentiles(ball[ok]),
        "target_set_time_s": percentiles(region[ok]),
        "settling_time_axis_s": {
            a: percentiles(np.asarray(settle.axes, float)[ok, i]) for i, a in enumerate(AXES)
        },
        "final_error": {
            "position_m": percentiles(pos_err[ok]),
            "angle_max_abs_rad": percentiles(ang_err[ok]),
            "axis_abs": {a: percentiles(np.abs(eb[ok, i])) for i, a in enumerate(AXES)},
        },
        "peak_abs_tau": {
            a: percentiles(np.asarray(peak_tau, float)[ok, i]) for i, a in enumerate(FORCE_AXES)
        },
        "v_check": {
            "members_with_increase_beyond_tolerance": int(v_bad.sum()),
            "indices": np.flatnonzero(v_bad).tolist()[:1000],
            "largest_increase": float(np.max(v_max_increase[ok])) if ok.any() else math.nan,
            "largest_increase_over_tolerance": float(np.max((v_max_increase / v_tol)[ok]))
            if ok.any()
            else math.nan,
        },
        "diverged": {"count": int(diverged.sum()), "indices": np.flatnonzero(diverged).tolist()},
    }


# ---- pose distribution -------------------------------------------------------------------------


def draw_poses(n: int, seed: int, eta_d, radius: float = 10.0, angle: float = 0.5) -> np.ndarray:
    """N initial poses (N, 6), float64: positions uniform in the ball of ``radius`` (m) about the
    target position, each Euler angle uniform in [-angle, angle] (rad)."""
    if n < 1:
        raise ValueError(f"montecarlo.n: must be >= 1, got {n}")
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-300)
    r = radius * rng.uniform(size=(n, 1)) ** (1.0 / 3.0)
    p = np.asarray(eta_d, float)[:3] + r * direction
    ang = rng.uniform(-angle, angle, size=(n, 3))
    return np.concatenate([p, ang], axis=1)


# ---- the batch ---------------------------------------------------------------------------------

#: Per-member result arrays of a chunk (leading axis: members), in the order they are written.
RESULT_KEYS = (
    "eta",
    "nu",
    "tau",
    "eps",
    "V",
    "diverged",
    "diverged_step",
    "v_max_increase",
    "peak_tau",
    "eta_final",
    "settle_time",
    "settle_time_axis",
    "target_set_time",
    "v_increase_count",
)
#: Arrays that may hold ``inf`` (never settled).
NONFINITE_OK = ("settle_time", "settle_time_axis", "target_set_time")


@functools.partial(jax.jit, static_argnames=("n_steps", "method", "save_every", "spec"))
def _batch_jit(system, x0, dt, n_steps, method, save_every, spec):
    # monitors built from the traced gains: a new gain set (same shapes) does not recompile
    from auvjax import batch

    monitors = settling_monitors_of(spec, system)
    return batch.rollout_batch(
        system, x0, dt, n_steps, method=method, save_every=save_every, monitors=monitors
    )


def _run_chunk(system, eta0_chunk, cfg: dict, dtype, steps: int, save_every: int) -> dict:
    """Roll out one (padded) chunk of poses ``eta0_chunk`` (C, 6); NumPy arrays of
    :data:`RESULT_KEYS` (leading axis C) plus ``t`` (T',)."""
    from auvjax import batch

    x0 = batch.initial_states(system, jnp.asarray(eta0_chunk, dtype))
    traj, summ = _batch_jit(
        system,
        x0,
        cfg["sim"]["dt"],
        steps,
        cfg["sim"]["method"],
        save_every,
        monitor_spec(cfg, dtype),
    )
    settle, vcheck = summ.monitors
    out = {
        "eta": traj.eta,
        "nu": traj.nu,
        "tau": traj.tau,
        "eps": traj.eps,
        "V": traj.v,
        "diverged": summ.diverged,
        "diverged_step": summ.diverged_step,
        "v_max_increase": summ.v_max_increase,
        "peak_tau": summ.peak_tau,
        "eta_final": summ.final.eta,
        "settle_time": settle.ball,
        "settle_time_axis": settle.axes,
        "target_set_time": settle.region,
        "v_increase_count": vcheck.count,
        "t": traj.t[0],
    }
    return {k: np.asarray(v) for k, v in out.items()}


def _load_chunk(path: Path, rows: int) -> dict[str, np.ndarray]:
    """A finished chunk written by :func:`simulate_batch`; ValueError naming the file when it is
    unreadable or does not hold ``rows`` members of every result."""
    import zipfile

    try:
        with np.load(path) as z:
            part = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        raise ValueError(
            f"--resume: unreadable {path}: {e}; remove it to run that chunk again"
        ) from None
    missing = [k for k in (*RESULT_KEYS, "t") if k not in part]
    if missing or any(part[k].shape[0] != rows for k in RESULT_KEYS):
        raise ValueError(
            f"--resume: {path} does not hold this run's chunk ({rows} members); remove it to run "
            "that chunk again"
        )
    return part


def check_save_every(cfg: dict, save_every: int) -> int:
    """The number of integration steps of ``cfg``; ValueError unless ``save_every`` divides it."""
    from auvjax.config import n_steps as config_n_steps

    steps = config_n_steps(cfg)
    if save_every < 1 or steps % save_every:
        raise ValueError(
            f"montecarlo.save_every: {save_every} must divide the number of steps {steps}"
        )
    return steps


def chunk_path(partial: Path, i: int) -> Path:
    """Where finished chunk ``i`` is kept during a run: ``partial/chunk_00003.npz``."""
    return Path(partial) / f"chunk_{i:05d}.npz"


def simulate_batch(
    system,
    eta0: np.ndarray,
    cfg: dict,
    dtype,
    *,
    chunk: int | None = None,
    save_every: int | None = None,
    progress: bool = True,
    partial: str | Path | None = None,
    on_chunk=None,
) -> dict[str, np.ndarray]:
    """Roll out every pose of ``eta0`` (N, 6) at rest with eps(0) = 0, in padded chunks of a
    jitted ``vmap`` (one compilation for all chunks, and for every gain set of the same shapes).
    Returns NumPy arrays: ``t (T',)``, ``eta, nu, tau, eps (N, T', 6)``, ``V (N, T')`` on the
    stored grid, and per member ``diverged``, ``diverged_step``, ``v_max_increase``, ``peak_tau
    (N, 6)``, ``eta_final (N, 6)``, settling times ``settle_time``, ``settle_time_axis (N, 6)``,
    ``target_set_time``, ``v_increase_count``.

    With ``partial`` (a folder), each finished chunk is written there atomically
    (:func:`chunk_path`) and a chunk whose file is already there is loaded instead of run, so an
    interrupted batch resumes where it stopped. The pose draw is the caller's (seeded), so the
    caller must make sure the folder belongs to the same settings (``auvjax montecarlo`` does,
    with ``progress.json``). ``on_chunk(i, n_chunks)`` is called after chunk ``i`` is done.
    """
    from tqdm.auto import tqdm

    from auvjax import results

    eta0 = np.asarray(eta0, float)
    n = eta0.shape[0]
    chunk = min(int(chunk or cfg["montecarlo"]["chunk"]), n)
    save_every = int(save_every or cfg["montecarlo"]["save_every"])
    steps = check_save_every(cfg, save_every)
    starts = list(range(0, n, chunk))
    parts = []
    if partial is not None:
        partial = Path(partial)
        partial.mkdir(parents=True, exist_ok=True)
    bar = tqdm(
        total=n,
        desc="montecarlo",
        unit="vehicle",
        disable=not progress or len(starts) < 2,
    )
    try:
        for i, start in enumerate(starts):
            stop = min(n, start + chunk)
            path = chunk_path(partial, i) if partial is not None else None
            if path is not None and path.exists():
                part = _load_chunk(path, stop - start)
            else:
                # pad the last chunk with copies: every chunk has one shape, no recompile
                idx = np.minimum(np.arange(start, start + chunk), n - 1)
                part = _run_chunk(system, eta0[idx], cfg, dtype, steps, save_every)
                part = {k: (v if k == "t" else v[: stop - start]) for k, v in part.items()}
                if path is not None:
                    results.write_npz(path, allow_nonfinite=NONFINITE_OK, **part)
            parts.append(part)
            bar.update(stop - start)
            if on_chunk is not None:
                on_chunk(i, len(starts))
    finally:
        bar.close()
    res = {k: np.concatenate([p[k] for p in parts], axis=0) for k in RESULT_KEYS}
    res["t"] = parts[0]["t"]
    return res


# ---- the command -------------------------------------------------------------------------------

HELP = """\
Monte Carlo over initial poses. Default pose distribution: positions uniform in the ball of radius
10 m about the target position, each Euler angle uniform in [-0.5, 0.5] rad, at rest, eps(0) = 0
(config section [poses]); the rest is the paper scenario (passive law, printed inner region, paper
gains, dt 0.01 s, 60 s). Writes montecarlo.npz (t, eta0, eta/nu/tau/eps/V on a stored grid every
montecarlo.save_every steps including the final time, diverged, settling times, ...),
summary.json (success rate, settling-time / final-error / peak-torque percentiles, V checks,
diverged members) and figures."""


PARTIAL = "partial"
PROGRESS = "progress.json"


def settings_hash(cfg: dict, dtype) -> str:
    """SHA-256 of the full config and dtype: the identity of a run's settings for ``--resume``."""
    import hashlib
    import json

    from auvjax.results import to_jsonable

    text = json.dumps({"config": to_jsonable(cfg), "dtype": str(np.dtype(dtype))}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _prepare_partial(out: Path, cfg: dict, dtype, resume: bool, n_chunks: int) -> Path:
    """The folder of finished chunks, checked against ``progress.json`` when resuming."""
    import json

    from auvjax import results

    partial = out / PARTIAL
    progress = partial / PROGRESS
    mc = cfg["montecarlo"]
    record = {
        "settings_sha256": settings_hash(cfg, dtype),
        "n": mc["n"],
        "seed": mc["seed"],
        "chunk": min(mc["chunk"], mc["n"]),
        "n_chunks": n_chunks,
        "dtype": str(np.dtype(dtype)),
    }
    if resume:
        if not progress.exists():
            raise ValueError(f"--resume: no interrupted run in {out} (no {PARTIAL}/{PROGRESS})")
        try:
            old = json.loads(progress.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"--resume: unreadable {progress}: {e}") from None
        if old.get("settings_sha256") != record["settings_sha256"]:
            diff = [
                f"{k} {old.get(k)} -> {record[k]}"
                for k in ("n", "seed", "chunk", "dtype")
                if old.get(k) != record[k]
            ]
            raise ValueError(
                f"--resume: the interrupted run in {out} used different settings"
                f" ({', '.join(diff) or 'config differs'}); rerun with the same --config/--set/"
                f"flags, or without --resume after removing {partial}"
            )
        return partial
    if progress.exists() and any(partial.glob("chunk_*.npz")):
        raise ValueError(
            f"--out: {out} holds an interrupted run; add --resume to continue it, or remove "
            f"{partial} to start over"
        )
    results.write_json(progress, record)
    return partial


def resume_command(args: argparse.Namespace) -> str:
    """The command line that resumes an interrupted ``auvjax montecarlo`` run."""
    import shlex

    argv = list(getattr(args, "argv", None) or ["montecarlo", "--out", str(args.out)])
    if "--resume" not in argv:
        argv.append("--resume")
    return "auvjax " + shlex.join(argv)


@contextlib.contextmanager
def _remember_sigint(flag: list):
    """Within the block, Ctrl-C (SIGINT) raises KeyboardInterrupt as usual and also appends to
    ``flag``. Python drops an exception raised while it runs a garbage-collection callback
    (JAX registers one), so a Ctrl-C landing there was lost and the run went on to the end;
    the flag lets the chunk loop raise it again once the chunk in hand is saved. Only in the
    main thread (elsewhere signal handlers cannot be set): a no-op there."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        flag.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run(args: argparse.Namespace) -> int:
    """``auvjax montecarlo``."""
    import shutil

    from auvjax import config, plots, results

    cfg = config.config_from_args(args)
    for key, val in (("n", args.n), ("seed", args.seed), ("chunk", args.chunk)):
        if val is not None:
            cfg = config.merge(cfg, {"montecarlo": {key: val}}, f"--{key}")
    if args.save_every is not None:
        cfg = config.merge(cfg, {"montecarlo": {"save_every": args.save_every}}, "--save-every")
    config.validate(cfg)
    dtype = config.dtype_of(cfg, args.x64)
    out = Path(args.out)
    mc = cfg["montecarlo"]
    system = config.build_system(cfg, dtype)
    eta_d = np.asarray(cfg["target"]["eta_d"], float)
    eta0 = draw_poses(mc["n"], mc["seed"], eta_d, cfg["poses"]["radius"], cfg["poses"]["angle"])
    check_save_every(cfg, mc["save_every"])  # before anything is written to --out
    n_chunks = -(-mc["n"] // min(mc["chunk"], mc["n"]))
    partial = _prepare_partial(out, cfg, dtype, bool(getattr(args, "resume", False)), n_chunks)
    done = [sum(chunk_path(partial, i).exists() for i in range(n_chunks))]
    resumed = done[0]  # chunks loaded, not run: wall_time_s covers only the others
    t0 = time.perf_counter()
    interrupted: list = []

    def on_chunk(i, k):
        done[0] = i + 1
        if interrupted:  # a Ctrl-C whose KeyboardInterrupt Python swallowed (see below)
            raise KeyboardInterrupt

    try:
        with _remember_sigint(interrupted):
            res = simulate_batch(
                system,
                eta0,
                cfg,
                dtype,
                progress=not args.quiet,
                partial=partial,
                on_chunk=on_chunk,
            )
    except KeyboardInterrupt:
        print(
            f"auvjax montecarlo: interrupted; {done[0]} of {n_chunks} chunks are done and kept "
            f"in {partial}; resume with: {resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    wall = time.perf_counter() - t0
    v_tol = v_tolerance(res["V"][:, 0], *v_tolerances_of(cfg, dtype))
    stats = statistics(
        eta_final=res["eta_final"],
        eta_d=eta_d,
        settle=SettleState(res["settle_time"], res["settle_time_axis"], res["target_set_time"]),
        peak_tau=res["peak_tau"],
        v_max_increase=res["v_max_increase"],
        v_count=res["v_increase_count"],
        v_tol=v_tol,
        diverged=res["diverged"],
    )
    stats["v_check"]["tolerance"] = v_rule(cfg, dtype)
    settings = config.summary_settings(
        cfg,
        dtype,
        regions=cfg["regions"],
        seed=mc["seed"],
        n=mc["n"],
        stored_every_steps=mc["save_every"],
    )
    summary = {
        "settings": settings,
        "statistics": stats,
        "wall_time_s": wall,
        "chunks": {"total": n_chunks, "resumed_from_disk": resumed},
        "peak_rss_mb": _peak_rss_mb(),
        "metadata": results.run_metadata(cfg, mc["seed"], dtype),
    }
    out.mkdir(parents=True, exist_ok=True)
    arrays = {k: v for k, v in res.items()}
    arrays["eta0"] = eta0.astype(np.dtype(dtype))
    results.write_npz(
        out / "montecarlo.npz",
        allow_nonfinite=NONFINITE_OK,
        metadata=summary["metadata"],
        **arrays,
    )
    results.write_json(out / "summary.json", summary)
    if not args.no_figures:
        figs = plots.montecarlo_figures(res, cfg)
        for name, fig in figs.items():
            results.save_figure(fig, out / f"{name}.png")
        plots.close(figs)
    shutil.rmtree(partial, ignore_errors=True)  # the final files hold every chunk now
    s = stats
    print(
        f"{s['n']} rollouts in {wall:.1f} s: success {100 * s['success_rate']:.1f} %, "
        f"settling time p50/p90/p99 = "
        + "/".join(_fmt(s["settling_time_s"][f"p{q}"]) for q in PERCENTILES)
        + f" s, diverged {s['diverged']['count']}, V increases beyond tolerance "
        f"{s['v_check']['members_with_increase_beyond_tolerance']}; wrote {out}"
    )
    return 0


def _peak_rss_mb() -> float | None:
    """Peak resident memory of this process so far, MB (None where unavailable)."""
    try:
        import resource
    except ImportError:  # not on every platform
        return None
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kB


def _fmt(x: float) -> str:
    if math.isnan(x):
        return "n/a"  # no member left to take a percentile over
    return "inf" if math.isinf(x) else f"{x:.2f}"


def register(subparsers) -> None:
    """Add ``auvjax montecarlo``."""
    from auvjax.cli import add_common_arguments

    p = subparsers.add_parser(
        "montecarlo",
        help="batch of rollouts from random initial poses: statistics and figures",
        description=HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--n", type=int, default=None, help="number of poses (montecarlo.n, 1000)")
    p.add_argument("--seed", type=int, default=None, help="pose-draw seed (montecarlo.seed, 0)")
    p.add_argument(
        "--chunk", type=int, default=None, help="poses per jitted call (montecarlo.chunk, 2000)"
    )
    p.add_argument(
        "--save-every",
        type=int,
        default=None,
        help="store every n-th step (montecarlo.save_every, 25)",
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run in --out (same settings): finished chunks are kept in "
        "DIR/partial and skipped",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_common_arguments(p)
    p.set_defaults(func=run)
