"""The one driver of every method: held-out evaluation, early stopping, progress, history,
checkpoints and exact resume.

The driver runs any :class:`~tuning.methods.base.Method`: ``init`` (or the state of the
checkpoint), ``prepare`` (the programs compiled ahead of time), then blocks of ``eval_every``
steps. After each block it waits for the point, scores it with the
:class:`~tuning.methods.base.Evaluator` (a point the method left where it was keeps its score: a
rejected step is not evaluated again), records one history entry per step, keeps the best point,
and hands a copy of the checkpoint to a writer thread, so that files are written while the next
block runs. The run stops after ``iterations`` steps, when the score has not improved by a
relative ``min_delta`` for ``patience`` evaluations, or after the step that passes
``time_limit_s``, or after the evaluation whose score passes ``target``. A resumed run continues
from the checkpoint to the results of an uninterrupted run bit for bit: a method's steps depend
on its state and the iteration only, the checkpoints are taken at the same iterations, and they
hold the method's whole state.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
from tqdm.auto import tqdm

from tuning import checkpoint
from tuning.methods.base import Evaluator, Method


class Settings(NamedTuple):
    """How long a run goes and how it is watched: ``iterations`` steps at most, an evaluation
    (history entry's score, best point, checkpoint) every ``eval_every`` steps, a stop after
    ``patience`` evaluations without a relative gain of ``min_delta`` (None: never), after
    the step that passes ``time_limit_s`` seconds (None: no limit), or after the evaluation
    whose best score passes ``target`` (below it for an evaluator of sense min, above it for
    max; None: never; the run then counts as stopped early)."""

    iterations: int
    eval_every: int = 1
    patience: int | None = None
    min_delta: float = 0.0
    time_limit_s: float | None = None
    target: float | None = None


class Result(NamedTuple):
    """best: the point of the best score.  last: the point after the last step.  history: one
    entry for the start and one per step.  best_score: the evaluator's value at ``best``.
    iterations: steps run in all.  stopped_early: the score plateaued.  timed_out: the time
    limit passed.  rollouts: training rollouts spent.  wall_s: seconds of this call.
    compile_s: seconds of each program's compilation (name -> s)."""

    best: Any
    last: Any
    history: list
    best_score: float
    best_iteration: int
    iterations: int
    stopped_early: bool
    timed_out: bool
    rollouts: int
    wall_s: float
    compile_s: dict


def _plain(v: Any) -> Any:
    """A history value as JSON has it: Python scalars, None for a non-finite float."""
    v = np.asarray(v).item() if isinstance(v, np.ndarray | np.generic | jax.Array) else v
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


class _Scorer:
    """The evaluator with the sign of its sense and the last point's score kept (a point that
    did not move is not evaluated again)."""

    def __init__(self, evaluator: Evaluator):
        self.evaluator, self.last = evaluator, (None, None)
        self.sign = 1.0 if evaluator.sense == "min" else -1.0

    def __call__(self, point) -> tuple[float, dict]:
        now = [np.asarray(a) for a in jax.tree.leaves(jax.device_get(point))]
        seen = self.last[0]
        if seen is None or len(seen) != len(now) or not all(map(np.array_equal, seen, now)):
            record = {k: _plain(v) for k, v in self.evaluator.fn(point).items()}
            self.last = (now, record)
        record = self.last[1]
        value = record[self.evaluator.key]
        return (math.inf if value is None else self.sign * value), record


class _Writer:
    """Checkpoint and history files written by one worker thread, in submission order, off the
    loop's critical path; :meth:`close` waits for the last write (also on an interruption)."""

    def __init__(self, out: Path | None):
        self.out = out
        self.pool = ThreadPoolExecutor(max_workers=1) if out is not None else None
        self.pending = []

    def submit(self, record: dict, frozen: tuple, metadata, compile_s: dict) -> None:
        if self.pool is None:
            return

        def write():
            checkpoint.save(self.out, record, *frozen, metadata)
            checkpoint.write_history(self.out, record["history"], metadata, compile_s)

        self.pending = [f for f in self.pending if not f.done()]
        self.pending.append(self.pool.submit(write))

    def close(self) -> None:
        if self.pool is None:
            return
        self.pool.shutdown(wait=True)
        for f in self.pending:
            f.result()  # re-raise a failed write


def _described(describe, point) -> dict:
    return {
        k: _plain(v) if np.ndim(v) == 0 else v for k, v in describe(jax.device_get(point)).items()
    }


def _start(method: Method, out, resume: bool, fingerprint: str, describe) -> tuple:
    """(record, state, best point) of a new run, or of the checkpoint in ``out``."""
    state = method.init()
    if not resume:
        record = dict(
            fingerprint=fingerprint,
            iteration=0,
            rollouts=0,
            best_score=math.inf,
            best_iteration=0,
            bad_evals=0,
            started=False,
            stopped_early=False,
            timed_out=False,
            history=[
                dict(
                    iteration=0,
                    rollouts=0,
                    train_cost=None,
                    **_described(describe, method.point(state)),
                )
            ],
        )
        return record, state, method.point(state)
    if out is None:
        raise ValueError("--resume: needs --out")
    record, state, best = checkpoint.load(Path(out), state, method.point(state))
    if record["fingerprint"] != fingerprint:
        raise ValueError(
            f"--resume: the checkpoint in {out} was written with different settings, starting "
            "point or method"
        )
    record["timed_out"] = False
    return record, state, best


def _steps(method: Method, state, first: int, end: int, deadline: float | None):
    """Steps ``first .. end - 1`` (fewer once ``deadline`` passed); (state, infos, points)."""
    infos, points = [], []
    for k in range(first, end):
        state, info = method.step(state, k)
        infos.append(info)
        points.append(method.point(state))
        if deadline is not None and time.perf_counter() >= deadline:
            break
    return state, infos, points


def _entries(record: dict, infos, points) -> list[dict]:
    """The history entries of one block (cumulative rollouts, every info scalar, a NumPy copy
    of the step's point under ``point``), the record's iteration and budget moved on."""
    infos, copies = jax.device_get((infos, points))
    entries = []
    for info, copy in zip(infos, copies, strict=True):
        record["iteration"] += 1
        record["rollouts"] += int(info["rollouts"])
        entry = dict(iteration=record["iteration"], rollouts=record["rollouts"])
        entry.update({k: _plain(v) for k, v in info.items() if k != "rollouts"})
        entry["point"] = copy
        entries.append(entry)
    return entries


def _judge(record: dict, score: float, settings: Settings) -> bool:
    """Update the best score and the early stopping with a block's ``score``; True when it is
    the best so far."""
    best = record["best_score"]
    if score < best - settings.min_delta * abs(best) if math.isfinite(best) else score < best:
        record.update(best_score=score, best_iteration=record["iteration"], bad_evals=0)
        return True
    record["bad_evals"] += 1
    if settings.patience is not None and record["bad_evals"] >= settings.patience:
        record["stopped_early"] = True
    return False


def run(
    method: Method,
    evaluator: Evaluator,
    settings: Settings,
    *,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[dict], None] | None = None,
    metadata: dict | None = None,
    fingerprint: str = "",
    describe: Callable[[Any], dict] = lambda point: {},
) -> Result:
    """Run ``method`` as the module docstring says; ``out``: the folder of the checkpoint and
    history (None: nothing is written); ``resume``: continue from its checkpoint (refused when
    ``fingerprint``, the identity of the run's settings, differs). ``callback`` gets each
    history entry once its checkpoint is queued (a test raises in it to simulate an
    interruption: the queued files are complete before the exception leaves). ``describe(point)
    -> dict``: what the history records of each point (the gains' values, say)."""
    t_start = time.perf_counter()
    out = Path(out) if out is not None else None
    record, state, best = _start(method, out, resume, fingerprint, describe)
    history = record["history"]
    scorer, compile_s = _Scorer(evaluator), {}
    if record["iteration"] < settings.iterations and not record["stopped_early"]:
        compile_s = method.prepare(state, record["iteration"])
    writer = _Writer(out)
    if resume:
        # a kill can fall between the checkpoint's npz and the readable files: rewrite those
        writer.submit(dict(record), checkpoint.frozen(state, best), metadata, dict(compile_s))
    bar = tqdm(
        total=settings.iterations,
        initial=record["iteration"],
        desc=method.name,
        unit="it",
        disable=not progress,
        dynamic_ncols=True,
    )
    deadline = None if settings.time_limit_s is None else t_start + settings.time_limit_s
    try:
        if not record["started"]:
            score, ev = scorer(method.point(state))
            history[0].update(ev, wall_s=time.perf_counter() - t_start)
            record.update(best_score=score, started=True)
        while _go_on(record, settings):
            state, best, entries = _block(method, state, best, record, settings, scorer, deadline)
            for entry in entries:
                entry.update(
                    _described(describe, entry.pop("point")), wall_s=time.perf_counter() - t_start
                )
            history.extend(entries)
            snapshot = checkpoint.frozen(state, best)
            writer.submit(dict(record, history=list(history)), snapshot, metadata, dict(compile_s))
            _show(bar, record, history, evaluator, scorer)
            for entry in entries if callback is not None else ():
                callback(entry)
    finally:
        bar.close()
        writer.close()
    return Result(
        best,
        method.point(state),
        history,
        scorer.sign * float(record["best_score"]),
        int(record["best_iteration"]),
        int(record["iteration"]),
        bool(record["stopped_early"]),
        bool(record["timed_out"]),
        int(record["rollouts"]),
        time.perf_counter() - t_start,
        dict(compile_s),
    )


def _go_on(record: dict, settings: Settings) -> bool:
    return (
        record["iteration"] < settings.iterations
        and not record["stopped_early"]
        and not record["timed_out"]
    )


def _block(method, state, best, record, settings, scorer, deadline):
    """One block of steps up to the next evaluation: the state after it, the best point, and
    its history entries (each with a NumPy copy of its ``point``, for the caller to describe)."""
    i = record["iteration"]
    end = min((i // settings.eval_every + 1) * settings.eval_every, settings.iterations)
    t0 = time.perf_counter()
    state, infos, points = _steps(method, state, i, end, deadline)
    jax.block_until_ready(points[-1])
    t1 = time.perf_counter()
    score, ev = scorer(points[-1])
    t2 = time.perf_counter()
    entries = _entries(record, infos, points)
    entries[-1].update(ev)
    if _judge(record, score, settings):
        best = points[-1]
    if settings.target is not None and record["best_score"] < scorer.sign * settings.target:
        record["stopped_early"] = True
    if deadline is not None and time.perf_counter() >= deadline:
        record["timed_out"] = True
    n_it, t3 = len(entries), time.perf_counter()
    split = dict(compute_s=(t1 - t0) / n_it, heldout_s=(t2 - t1) / n_it, host_s=(t3 - t2) / n_it)
    for entry in entries:
        entry["split"] = split
    return state, best, entries


def _show(bar, record, history, evaluator: Evaluator, scorer: _Scorer) -> None:
    last = history[-1]
    shown = [
        f"{name}={last[key]:.4g}"
        for name, key in (("cost", "train_cost"), (evaluator.key, evaluator.key))
        if isinstance(last.get(key), float)
    ]
    shown.append(f"best={scorer.sign * record['best_score']:.4g}")
    bar.set_postfix_str(" ".join(shown))
    bar.n = record["iteration"]
    bar.refresh()
