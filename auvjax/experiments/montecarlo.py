"""Monte Carlo over initial poses: the pose draw, chunked batch rollouts that resume after an
interruption, and the study behind ``auvjax montecarlo`` (statistics, files, figures).

Statistics that need every integration step (settling times, V checks) are computed by monitors in
the rollout's scan carry (:mod:`auvjax.analysis.monitors`), so only a decimated grid is stored;
their definitions are in :mod:`auvjax.analysis.statistics`.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import shutil
import time
import zipfile
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from auvjax import batch, config, processes, rollouts, sampling
from auvjax.analysis import verification
from auvjax.analysis.monitors import (
    SettleState as SettleState,
    attitude_monitor,
    chatter_monitor_traced,
    settle_monitor as settle_monitor,
    settling_monitors_of,
    v_check_monitor as v_check_monitor,
    v_tolerance,
)
from auvjax.analysis.statistics import PERCENTILES as PERCENTILES, statistics
from auvjax.closed_loop import initial_state, is_ideal, with_attitude, with_keys
from auvjax.config import (
    monitor_spec,
    settling_monitors as settling_monitors,
    v_rule,
    v_tolerances_of,
)
from auvjax.io import plots, results
from auvjax.vehicle import AXES as AXES


def draw_poses(
    n: int,
    seed: int,
    eta_d,
    distance=(0.0, 10.0),
    angle: float = 0.5,
    kind: sampling.Kind = "ball",
) -> np.ndarray:
    """N initial poses (N, 6), float64, of the seeded draw ``seed`` (:func:`auvjax.sampling.poses`:
    by default positions uniform in the ball of 10 m about the target position, each Euler angle
    uniform in [-angle, angle] rad)."""
    if n < 1:
        raise ValueError(f"montecarlo.n: must be >= 1, got {n}")
    return sampling.poses(np.random.default_rng(seed), n, eta_d, distance, angle, kind)


def poses_of(cfg: config.Config, n: int, seed: int) -> np.ndarray:
    """:func:`draw_poses` of the config's target and ``[poses]``."""
    p = cfg.poses
    return draw_poses(n, seed, cfg.target.eta_d, p.distance, p.angle, p.kind)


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
    "pitch_max",
    "rate_max",
)
#: Arrays that may hold ``inf`` (never settled).
NONFINITE_OK = ("settle_time", "settle_time_axis", "target_set_time")


def _run_chunk(system, eta0_chunk, cfg: config.Config, dtype, steps: int, save_every: int) -> dict:
    """Roll out one (padded) chunk of poses ``eta0_chunk`` (C, 6); NumPy arrays of
    :data:`RESULT_KEYS` (leading axis C) plus ``t`` (T',), and ``quat`` (C, T', 4) in
    quaternion attitude."""
    x0 = batch.initial_states(system, jnp.asarray(eta0_chunk, dtype))
    traj, summ = batch.rollout_batch(
        system,
        x0,
        cfg.sim.dt,
        steps,
        sim=config.sim_of(cfg, save_every=save_every),
        monitors=monitor_spec(cfg, dtype, extra=(attitude_monitor(),)),
    )
    return result_arrays(traj, summ)


#: The adaptive integrator of the verification re-runs.
VERIFY_METHOD = "tsit5"


@functools.partial(
    jax.jit, static_argnames=("n_steps", "save_every", "spec", "batched_system", "chatter")
)
def _verify_jit(
    system, x0, dt, rtol, atol, n_steps, save_every, spec, batched_system=False, chatter=None
):
    # the tolerances are traced: every level of the re-runs shares one compilation
    def one(sys, x):
        # monitors from the member's own (traced) gains, as in the batch they verify
        monitors = (*settling_monitors_of(spec, sys), attitude_monitor())
        if chatter is not None:
            monitors = (*monitors, chatter_monitor_traced(dt, chatter))
        sim = rollouts.Sim(method=VERIFY_METHOD, rtol=rtol, atol=atol, save_every=save_every)
        return rollouts.rollout(sys, x, dt, n_steps, sim=sim, monitors=monitors)

    return jax.vmap(one, in_axes=(0 if batched_system else None, 0))(system, x0)


def _rerun(
    system,
    eta0: np.ndarray,
    members: np.ndarray,
    cfg: config.Config,
    dtype,
    level: int,
    *,
    keys=None,
    batched_system: bool = False,
    save_every: int | None = None,
    chatter: float | None = None,
) -> dict[str, np.ndarray]:
    """The members ``members`` (K,) of the batch with starts ``eta0`` (N, 6) rolled out by
    :data:`VERIFY_METHOD` at verification level ``level`` (rtol = ``verify.rtol`` / 10^level,
    atol = rtol / 100); arrays of :func:`result_arrays` (leading axis K). Padded to a power of
    two (at least 8), so few sizes compile.

    keys: the batch's PRNG keys (N, 2) (``closed_loop.with_keys``), each member re-run with its
    own; None: those of :func:`batch.initial_states`. batched_system: ``system`` holds one closed
    loop per member (every leaf with leading axis N), each member re-run with its own.
    save_every: the stored grid (default ``montecarlo.save_every``). chatter: the window start of
    a :func:`~auvjax.analysis.monitors.chatter_monitor` (step dt) to recompute, or None.
    """
    k = members.size
    size = max(8, 1 << (k - 1).bit_length())
    sel = np.asarray(members)[np.minimum(np.arange(size), k - 1)]
    starts = jnp.asarray(eta0[sel], dtype)
    if batched_system:
        system = jax.tree.map(lambda a: a[sel], system)
        x0 = jax.vmap(initial_state)(system, starts)
    else:
        x0 = batch.initial_states(system, starts)
    if keys is not None:
        x0 = with_keys(x0, np.asarray(keys)[sel])
    mc = cfg.montecarlo
    rtol = mc.verify.rtol * 10.0**-level
    traj, summ = _verify_jit(
        system,
        x0,
        jnp.asarray(cfg.sim.dt, dtype),
        jnp.asarray(rtol, dtype),
        jnp.asarray(rtol * 1e-2, dtype),
        config.n_steps(cfg),
        int(save_every or mc.save_every),
        monitor_spec(cfg, dtype),
        batched_system,
        chatter,
    )
    out = result_arrays(traj, summ)
    return {key: (v if key == "t" else v[:k]) for key, v in out.items()}


#: Per-member arrays that :func:`verify_members` replaces besides :data:`RESULT_KEYS`, where the
#: batch holds them.
EXTRA_KEYS = ("quat", "chatter_sq", "chatter_t")


def verify_members(
    system,
    eta0: np.ndarray,
    res: dict[str, np.ndarray],
    cfg: config.Config,
    dtype,
    *,
    keys=None,
    batched_system: bool = False,
    theorem_applies: bool | None = None,
    save_every: int | None = None,
    chatter: float | None = None,
):
    """Re-run the flagged members of the batch ``res`` until confirmed and replace their results
    (criteria and confirmation: :mod:`auvjax.analysis.verification`).

    Members flagged for the Euler singularity are re-run in quaternion attitude, the others in
    the run's own. Level j uses :data:`VERIFY_METHOD` at rtol = ``montecarlo.verify.rtol`` /
    10^j; a member is confirmed when levels j - 1 and j agree, and takes level j's results.
    Returns the batch with the replaced members and ``verification`` (N,) int8: 0 not flagged,
    1 resolved, 2 unresolved (its results then are those of the last level tried).

    The batch may be a study's: ``keys`` (N, 2) the members' PRNG keys, ``batched_system`` one
    closed loop per member (leading axis N on every leaf of ``system``), ``save_every`` its
    stored grid, ``chatter`` the window start of its chatter monitor (``chatter_sq`` and
    ``chatter_t`` are then recomputed); see :func:`_rerun`. Only arrays that ``res`` holds are
    replaced (a batch run with ``store=False`` holds no trajectory). ``theorem_applies``: whether
    a rise of V flags a member; default: the paper's ideal loop whose model is the plant (never
    for a batch of plants).
    """
    mc, sim = cfg.montecarlo, cfg.sim
    dt = sim.dt
    if theorem_applies is None:
        theorem_applies = not batched_system and is_ideal(system) and system.model is system.plant
    flags = verification.flag(
        res,
        dt,
        sim.attitude,
        mc.verify.pitch_margin,
        mc.verify.max_rotation,
        theorem_applies,
    )
    res = dict(res)
    status = np.where(flags.flagged, verification.UNRESOLVED, verification.NOT_FLAGGED)
    status = status.astype(np.int8)
    keys_ = [k for k in (*RESULT_KEYS, *EXTRA_KEYS) if k in res]
    kw = dict(keys=keys, batched_system=batched_system, save_every=save_every, chatter=chatter)
    for singular in (False, True):
        idx = np.flatnonzero(flags.flagged & (flags.singular == singular))
        if not idx.size:
            continue
        sys_v = with_attitude(system, "quaternion") if singular else system
        prev = _rerun(sys_v, eta0, idx, cfg, dtype, 0, **kw)
        final = {k: np.array(prev[k]) for k in keys_}
        open_ = np.arange(idx.size)
        for level in range(1, mc.verify.levels):
            cur = _rerun(sys_v, eta0, idx[open_], cfg, dtype, level, **kw)
            ok = verification.agree(prev, cur, dt, mc.verify.agree)
            for k in keys_:
                final[k][open_] = cur[k]
            status[idx[open_[ok]]] = verification.RESOLVED
            open_ = open_[~ok]
            prev = {k: v if k == "t" else v[~ok] for k, v in cur.items()}
            if not open_.size:
                break
        for k in keys_:
            res[k] = np.array(res[k])
            res[k][idx] = final[k].astype(res[k].dtype)
    res["verification"] = status
    return res


def result_arrays(traj, summ) -> dict[str, np.ndarray]:
    """A batch rollout's trajectory and summary (monitors of :func:`settling_monitors_of`, then
    :func:`~auvjax.analysis.monitors.attitude_monitor`, then optionally a
    :func:`~auvjax.analysis.monitors.chatter_monitor`) as the NumPy arrays of
    :data:`RESULT_KEYS` (leading axis: members; ``pitch_max`` and ``rate_max`` only with the
    attitude monitor) plus ``t`` (T',) and, in quaternion attitude, ``quat`` (N, T', 4); with the
    chatter monitor also ``chatter_sq`` (N, 6) and ``chatter_t`` (N,). ``traj`` None (a rollout
    with ``store=False``): no trajectory arrays (``eta``, ``nu``, ``tau``, ``eps``, ``V``, ``t``,
    ``quat``)."""
    settle, vcheck = summ.monitors[:2]
    out = {
        "diverged": summ.diverged,
        "diverged_step": summ.diverged_step,
        "v_max_increase": summ.v_max_increase,
        "peak_tau": summ.peak_tau,
        "eta_final": summ.final.eta,
        "settle_time": settle.ball,
        "settle_time_axis": settle.axes,
        "target_set_time": settle.region,
        "v_increase_count": vcheck.count,
    }
    if traj is not None:
        out.update(eta=traj.eta, nu=traj.nu, tau=traj.tau, eps=traj.eps, V=traj.v, t=traj.t[0])
        if traj.quat is not None:
            out["quat"] = traj.quat
    if len(summ.monitors) > 2:
        att = summ.monitors[2]
        out.update(pitch_max=att.pitch, rate_max=att.rate)
    if len(summ.monitors) > 3:
        chatter = summ.monitors[3]
        out.update(chatter_sq=chatter.sq, chatter_t=chatter.t)
    return {k: np.asarray(v) for k, v in out.items()}


def batch_statistics(res: dict[str, np.ndarray], cfg: config.Config, dtype) -> dict[str, Any]:
    """The statistics of ``summary.json`` (:func:`auvjax.analysis.statistics.statistics`) of the
    batch ``res`` (the arrays of :func:`simulate_batch`) under the config's tolerances."""
    v_tol = v_tolerance(res["V"][:, 0], *v_tolerances_of(cfg, dtype))
    status = res.get("verification")
    stats = statistics(
        eta_final=res["eta_final"],
        eta_d=np.asarray(cfg.target.eta_d, float),
        settle=SettleState(res["settle_time"], res["settle_time_axis"], res["target_set_time"]),
        peak_tau=res["peak_tau"],
        v_max_increase=res["v_max_increase"],
        v_count=res["v_increase_count"],
        v_tol=v_tol,
        diverged=res["diverged"],
        unresolved=None if status is None else status == verification.UNRESOLVED,
    )
    stats["v_check"]["tolerance"] = v_rule(cfg, dtype)
    if status is not None:
        stats["verification"] = verification.summary(status)
    return stats


def worst_members(
    res: dict[str, np.ndarray], eta0: np.ndarray, eta_d, k: int = 3
) -> dict[str, Any]:
    """The ``k`` members of a batch that settled last, and what sets them apart.

    res: the arrays of :func:`simulate_batch`; eta0: the starts (N, 6); eta_d: the target (6,).
    A member that diverged counts as the latest, then one that never settled; ties are broken by
    the final position error. Returns ``indices`` (worst first) and per worst member a row:
    ``index``, ``start_distance_m``, ``start_angle_max_rad`` (largest |start angle - target
    angle|), ``settling_time_s`` (inf: never), ``slowest_axis`` and ``axis_settling_s`` (the
    per-axis settling times), ``peak_force_N`` (largest |surge, sway, heave force|),
    ``final_position_error_m``, ``diverged``. ``batch`` holds the same quantities' medians over
    the batch and the correlations of the settling time with the start distance and with the
    start angle over the members that settled (None with fewer than three).
    """
    eta0 = np.asarray(eta0, float)
    eta_d = np.asarray(eta_d, float)
    ts = np.asarray(res["settle_time"], float)
    div = np.asarray(res["diverged"], bool)
    final = np.linalg.norm(np.asarray(res["eta_final"], float)[:, :3] - eta_d[:3], axis=1)
    dist = np.linalg.norm(eta0[:, :3] - eta_d[:3], axis=1)
    ang = np.max(np.abs(eta0[:, 3:] - eta_d[3:]), axis=1)
    peak = np.max(np.asarray(res["peak_tau"], float)[:, :3], axis=1)
    axes_t = np.asarray(res["settle_time_axis"], float)
    # latest first: diverged, then never settled, then by settling time and final error
    order = np.lexsort((-final, -np.where(np.isfinite(ts), ts, np.inf), ~div))
    idx = [int(i) for i in order[: max(0, int(k))]]
    rows = [
        {
            "index": i,
            "start_distance_m": float(dist[i]),
            "start_angle_max_rad": float(ang[i]),
            "settling_time_s": float(ts[i]),
            "slowest_axis": AXES[
                int(np.argmax(np.where(np.isfinite(axes_t[i]), axes_t[i], 1e300)))
            ],
            "axis_settling_s": {a: float(axes_t[i, j]) for j, a in enumerate(AXES)},
            "peak_force_N": float(peak[i]),
            "final_position_error_m": float(final[i]),
            "diverged": bool(div[i]),
        }
        for i in idx
    ]
    settled = np.isfinite(ts) & ~div

    def corr(x):
        if settled.sum() < 3 or np.ptp(ts[settled]) == 0 or np.ptp(x[settled]) == 0:
            return None
        return float(np.corrcoef(ts[settled], x[settled])[0, 1])

    batch = {
        "start_distance_m": float(np.median(dist)),
        "start_angle_max_rad": float(np.median(ang)),
        "peak_force_N": float(np.median(peak)),
        "settling_time_s": float(np.median(ts)),
        "corr_settling_start_distance": corr(dist),
        "corr_settling_start_angle": corr(ang),
    }
    return {"indices": idx, "rows": rows, "batch": batch}


def _load_chunk(path: Path, rows: int) -> dict[str, np.ndarray]:
    """A finished chunk written by :func:`simulate_batch`; ValueError naming the file when it is
    unreadable or does not hold ``rows`` members of every result."""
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


def check_save_every(cfg: config.Config, save_every: int) -> int:
    """The number of integration steps of ``cfg``; ValueError unless ``save_every`` divides it."""
    steps = config.n_steps(cfg)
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
    cfg: config.Config,
    dtype,
    *,
    chunk: int | None = None,
    save_every: int | None = None,
    progress: bool = True,
    partial: str | Path | None = None,
    on_chunk=None,
    share: processes.Group = processes.ALONE,
) -> dict[str, np.ndarray] | None:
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

    ``share``: this process's place in a group of several (:mod:`auvjax.processes`); it runs (or
    finds in ``partial``, which is then required) only the chunks it owns, writes them, and
    returns None: the group's writer reads every chunk afterwards with a call on its own.
    """
    eta0 = np.asarray(eta0, float)
    n = eta0.shape[0]
    chunk = min(int(chunk or cfg.montecarlo.chunk), n)
    save_every = int(save_every or cfg.montecarlo.save_every)
    steps = check_save_every(cfg, save_every)
    starts = list(range(0, n, chunk))
    parts = []
    if share.count > 1 and partial is None:
        raise ValueError("simulate_batch: a process's share of the chunks needs the partial folder")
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
            if not share.owns(i):  # another process's chunk: it writes it into ``partial``
                continue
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
    if share.count > 1:
        return None
    keys = RESULT_KEYS + (("quat",) if "quat" in parts[0] else ())
    res = {k: np.concatenate([p[k] for p in parts], axis=0) for k in keys}
    res["t"] = parts[0]["t"]
    return res


PARTIAL = "partial"
PROGRESS = "progress.json"


def settings_hash(cfg: config.Config, dtype) -> str:
    """SHA-256 of the full config and dtype: the identity of a run's settings for ``--resume``."""
    text = json.dumps(
        {"config": results.to_jsonable(cfg), "dtype": str(np.dtype(dtype))}, sort_keys=True
    )
    return hashlib.sha256(text.encode()).hexdigest()


def _prepare_partial(out: Path, cfg: config.Config, dtype, resume: bool, n_chunks: int) -> Path:
    """The folder of finished chunks, checked against ``progress.json`` when resuming (and by
    every process but the writer of a group, after the writer made it)."""
    partial = out / PARTIAL
    progress = partial / PROGRESS
    mc = cfg.montecarlo
    record = {
        "settings_sha256": settings_hash(cfg, dtype),
        "n": mc.n,
        "seed": mc.seed,
        "chunk": min(mc.chunk, mc.n),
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


@dataclasses.dataclass(frozen=True)
class Study:
    """A Monte-Carlo study set up by :func:`prepare`: its config and dtype, the output folder, the
    closed loop, the seeded pose draw ``eta0`` (N, 6), the folder of finished chunks, how many
    of the ``n_chunks`` chunks were already there (``resumed``: loaded, not run) and the group of
    processes that runs it (:mod:`auvjax.processes`; one process on its own by default)."""

    cfg: config.Config
    dtype: Any
    out: Path
    system: Any
    eta0: np.ndarray
    partial: Path
    n_chunks: int
    resumed: int
    group: processes.Group = processes.ALONE


def prepare(
    cfg: config.Config,
    dtype,
    out: str | Path,
    resume: bool = False,
    group: processes.Group = processes.ALONE,
) -> Study:
    """Build the system, draw the poses and check the output folder (``resume``: it must hold an
    interrupted run of the same settings; otherwise it must not hold one). Everything that can be
    refused is refused here, before a rollout runs. In a ``group`` of processes the writer
    (process 0) checks and records the folder; the others wait for it, then check that it holds
    their settings (a resumed run may have more or fewer processes than the first)."""
    out = Path(out)
    mc = cfg.montecarlo
    system = config.build_system(cfg, dtype)
    eta0 = poses_of(cfg, mc.n, mc.seed)
    check_save_every(cfg, mc.save_every)  # before anything is written to out
    n_chunks = -(-mc.n // min(mc.chunk, mc.n))
    if group.writer:
        partial = _prepare_partial(out, cfg, dtype, resume, n_chunks)
    processes.barrier(group, "montecarlo-prepared")
    if not group.writer:
        partial = _prepare_partial(out, cfg, dtype, True, n_chunks)
    resumed = sum(chunk_path(partial, i).exists() for i in range(n_chunks))
    return Study(cfg, dtype, out, system, eta0, partial, n_chunks, resumed, group)


def run_chunks(study: Study, progress: bool = True, on_chunk=None) -> dict[str, np.ndarray] | None:
    """:func:`simulate_batch` of the study's poses, each finished chunk kept in its folder,
    then (``montecarlo.verify.enabled``) :func:`verify_members`. In a group of processes each
    runs its own chunks, then all wait for the last; the writer reads every chunk and verifies
    (the results of a one-process run, bit for bit), the others return None."""
    group = study.group

    def chunks(share, progress, on_chunk):
        return simulate_batch(
            *(study.system, study.eta0, study.cfg, study.dtype),
            progress=progress,
            partial=study.partial,
            on_chunk=on_chunk,
            share=share,
        )

    if group.count > 1:
        chunks(group, progress, on_chunk)
        processes.barrier(group, "montecarlo-chunks")
        if not group.writer:
            return None
        missing = [i for i in range(study.n_chunks) if not chunk_path(study.partial, i).exists()]
        if missing:  # each process has written its share by now, or the group is broken
            raise RuntimeError(
                f"montecarlo: chunks {missing} of {study.n_chunks} are not in {study.partial} "
                "after every process finished its share"
            )
        progress, on_chunk = False, None  # every chunk is on disk now: read, not run
    res = chunks(processes.ALONE, progress, on_chunk)
    if study.cfg.montecarlo.verify.enabled:
        res = verify_members(study.system, study.eta0, res, study.cfg, study.dtype)
    return res


def finish(study: Study, res: dict[str, np.ndarray], wall: float, figures: bool = True) -> dict:
    """Statistics of the finished batch ``res``; writes ``montecarlo.npz``, ``summary.json`` and
    (``figures``) the figures into the study's folder, removes the chunk folder, and returns the
    summary. ``wall``: seconds the rollouts took (recorded as ``wall_time_s``)."""
    cfg, dtype, out = study.cfg, study.dtype, study.out
    mc = cfg.montecarlo
    stats = batch_statistics(res, cfg, dtype)
    settings = config.summary_settings(
        cfg,
        dtype,
        regions=config.to_table(cfg.regions),
        seed=mc.seed,
        n=mc.n,
        stored_every_steps=mc.save_every,
        verify=mc.verify.enabled,
    )
    summary = {
        "settings": settings,
        "statistics": stats,
        "wall_time_s": wall,
        "chunks": {
            "total": study.n_chunks,
            "resumed_from_disk": study.resumed,
            "processes": study.group.count,
        },
        "peak_rss_mb": results.peak_rss_mb(),
        "metadata": results.run_metadata(cfg, mc.seed, dtype),
    }
    out.mkdir(parents=True, exist_ok=True)
    arrays = dict(res)
    arrays["eta0"] = study.eta0.astype(np.dtype(dtype))
    results.write_npz(
        out / "montecarlo.npz",
        allow_nonfinite=NONFINITE_OK,
        metadata=summary["metadata"],
        **arrays,
    )
    results.write_json(out / "summary.json", summary)
    if figures:
        figs = plots.montecarlo_figures(res, cfg)
        for name, fig in figs.items():
            results.save_figure(fig, out / f"{name}.png")
        plots.close(figs)
    shutil.rmtree(study.partial, ignore_errors=True)  # the final files hold every chunk now
    return summary


def run(
    cfg: config.Config,
    dtype,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    figures: bool = True,
    group: processes.Group = processes.ALONE,
) -> dict | None:
    """The whole study from Python: :func:`prepare`, :func:`run_chunks`, :func:`finish` (in a
    ``group`` of processes, by its writer, which returns the summary; the others return None once
    it is written)."""
    study = prepare(cfg, dtype, out, resume, group)
    t0 = time.perf_counter()
    res = run_chunks(study, progress)
    summary = None if res is None else finish(study, res, time.perf_counter() - t0, figures)
    processes.barrier(group, "montecarlo-finished")
    return summary
