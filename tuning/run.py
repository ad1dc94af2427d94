"""Runs: a method's plan handed to the driver, with the settings of the ``[tuning]`` table, and its
result in the caller's terms (gains, a worst case).

``auvjax tune`` and ``auvjax worst`` (``tuning.cli``), the notebooks and the benchmarks all go
through these functions, so a config tunes the same way whoever runs it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from auvjax.analysis import rare
from tuning import loop, methods, worst
from tuning.config import Tuning
from tuning.methods import search, worst as worst_methods
from tuning.methods.base import Plan
from tuning.problem import Problem


class Tuned(NamedTuple):
    """A tuning run's result: ``method`` that ran; ``best_theta``: the gains of the best score
    (``best_score``; the held-out cost, or min-max's held-out objective); ``last_theta``: the
    gains after the last step; ``history``: one entry for the start and one per step;
    ``best_heldout``: the held-out mean cost at the best gains; ``iterations``,
    ``stopped_early``, ``rollouts`` (training rollouts), ``wall_s``, ``compile_s`` (name -> s)."""

    method: str
    best_theta: dict
    last_theta: dict
    history: list
    best_score: float
    best_heldout: float
    iterations: int
    stopped_early: bool
    rollouts: int
    wall_s: float
    compile_s: dict


def loop_settings(settings: Tuning) -> loop.Settings:
    """The driver's settings of a ``[tuning]`` table: its budget, cadence and early stopping."""
    return loop.Settings(
        settings.iterations, settings.eval_every, settings.patience, settings.min_delta
    )


def _tuned(plan: Plan, res: loop.Result) -> Tuned:
    best = next(h for h in res.history if h["iteration"] == res.best_iteration)
    return Tuned(
        plan.method.name,
        plan.value(res.best),
        plan.value(res.last),
        res.history,
        res.best_score,
        best.get("heldout_cost", math.nan),
        res.iterations,
        res.stopped_early,
        res.rollouts,
        res.wall_s,
        res.compile_s,
    )


def tune(
    problem: Problem,
    settings: Tuning,
    out: str | Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    callback=None,
    metadata: dict | None = None,
    theta0: dict | None = None,
    plan: Plan | None = None,
) -> Tuned:
    """Tune ``problem`` with ``settings.optimizer`` from ``theta0`` (default: the system's
    gains). ``out``: folder of ``checkpoint.npz``/``.json`` and ``history.json`` (None: nothing
    written); ``resume``: continue from its checkpoint (the result equals an uninterrupted
    run's); ``callback``, ``metadata``: the driver's (``tuning.loop.run``). ``plan``: a plan
    built before (``tuning.methods.build``; its programs are then not compiled again)."""
    plan = methods.build(problem, settings, theta0) if plan is None else plan
    res = loop.run(
        plan.method,
        plan.evaluator,
        loop_settings(settings),
        out=out,
        resume=resume,
        progress=progress,
        callback=callback,
        metadata=metadata,
        fingerprint=plan.fingerprint,
        describe=plan.describe,
    )
    return _tuned(plan, res)


def baseline(
    problem: Problem,
    settings: Tuning,
    budget: int,
    name: str | None = None,
    *,
    progress: bool = True,
    time_limit_s: float | None = None,
    plan: Plan | None = None,
) -> Tuned:
    """A gradient-free search (``name``, default ``[tuning.baseline]``'s method) spending at
    most ``budget`` training rollouts (whole generations) from the starting gains, its held-out
    cost every ``[tuning.baseline] eval_every`` generations, stopped after the generation that
    passes ``time_limit_s`` seconds (None: no limit); nothing written."""
    name = settings.baseline.method if name is None else name
    plan = search.build(problem, settings, name) if plan is None else plan
    n_gen = search.generations(problem, budget, settings.baseline.batch)
    run = loop.Settings(n_gen, settings.baseline.eval_every, time_limit_s=time_limit_s)
    res = loop.run(plan.method, plan.evaluator, run, progress=progress, describe=plan.describe)
    return _tuned(plan, res)


class Found(NamedTuple):
    """A worst-case search's result: ``method``; ``worst``: the objective of the worst case
    found; ``z``: (d,) that case; ``values``: every objective at it (dict); ``rollouts``;
    ``wall_s`` (compilation included); ``curve``: [[rollouts, worst so far], ...] after each
    call; ``history``: the driver's."""

    method: str
    worst: float
    z: np.ndarray
    values: dict
    rollouts: int
    wall_s: float
    curve: list
    history: list


def search_worst(
    problem: worst.Problem,
    method: str,
    budget: int,
    *,
    progress: bool = True,
    out: str | Path | None = None,
    resume: bool = False,
    callback=None,
    patience: int | None = None,
    target: float | None = None,
    programs: worst_methods.Programs | None = None,
    **options,
) -> Found:
    """The worst case of ``problem`` that ``method`` finds spending ``budget`` rollouts
    (``tuning.methods.worst``); ``options``: the fields of ``tuning.methods.worst.Options``
    (batch, seed, learning_rate, sigma, starts; their defaults there); ``out``, ``resume``,
    ``callback``: the driver's checkpoints and exact resume; ``patience``: stop after that many
    calls that found nothing worse (None: never); ``target``: stop after the call whose worst
    case's maximised objective (``tuning.worst.objective_of``) exceeds it (None: never);
    ``programs``: ``tuning.methods.worst.programs`` built before (not compiled again)."""
    opts = worst_methods.Options(**options)
    plan, n_calls = worst_methods.build(problem, method, budget, opts, programs)
    res = loop.run(
        plan.method,
        plan.evaluator,
        loop.Settings(n_calls, 1, patience, target=target),
        out=out,
        resume=resume,
        progress=progress,
        callback=callback,
        fingerprint=plan.fingerprint,
    )
    case = res.best
    values = {k: np.asarray(v).item() for k, v in case.values._asdict().items()}
    curve = [[h["rollouts"], h["worst"]] for h in res.history[1:]]
    return Found(
        method,
        float(case.value),
        np.asarray(case.z),
        values,
        res.rollouts,
        res.wall_s,
        curve,
        res.history,
    )


class Campaign(NamedTuple):
    """A falsification campaign (:func:`campaign`): ``seeds``; per seed its search's
    :class:`Found` (``found``), whether it found a counterexample (``falsified``: robustness
    below zero) and the rollouts spent up to the end of the call that found the first one
    (``to_first``, None where none was found)."""

    seeds: list
    found: list
    falsified: list
    to_first: list


def first_counterexample(curve: list) -> int | None:
    """Rollouts up to the end of the first call of ``curve`` ([[rollouts, worst so far], ...]
    of a robustness search, whose worst is ``-robustness``) whose worst case is a
    counterexample (robustness < 0); None if none is."""
    return next((int(n) for n, w in curve if w is not None and w > 0), None)


def campaign(
    problem: worst.Problem,
    method: str,
    budget: int,
    seeds,
    *,
    progress: bool = True,
    stop_early: bool = True,
    **options,
) -> Campaign:
    """Falsification campaign of ``problem`` (objective ``robustness``): the search ``method``
    of ``budget`` rollouts once per seed of ``seeds``, each stopped after the call that found a
    counterexample (``stop_early``), all through the same compiled programs
    (``tuning.methods.worst.programs``); ``options`` as :func:`search_worst`'s."""
    if problem.objective != "robustness":
        raise ValueError(
            f"--campaign: needs --objective robustness, got --objective {problem.objective}"
        )
    seeds = [int(s) for s in seeds]
    opts = worst_methods.Options(**options)
    progs = worst_methods.programs(problem, method, budget, opts)
    found = [
        search_worst(
            problem,
            method,
            budget,
            progress=progress,
            target=0.0 if stop_early else None,
            programs=progs,
            **(options | {"seed": s}),
        )
        for s in seeds
    ]
    to_first = [first_counterexample(f.curve) for f in found]
    return Campaign(seeds, found, [n is not None for n in to_first], to_first)


class Rare(NamedTuple):
    """A failure probability (:func:`failure_probability`): ``estimate``, the dict of
    :func:`auvjax.analysis.rare.subset_simulation` (xi of its failures mapped to cases ``z``);
    ``brute``, plain Monte Carlo beside it (None where not asked): ``n`` rollouts, ``failures``
    and the robustness of every rollout (``values``, for the figure); wall times in s."""

    estimate: dict
    brute: dict | None
    wall_s: float
    brute_wall_s: float | None


def robustness_program(problem: worst.Problem):
    """``xi (m, d + 1) -> robustness (m,)`` of the cases :func:`tuning.worst.from_normal` maps
    xi to: the exact minimum of the requirement's margin (a diverged case ``-divergence_cost``),
    jitted; one compilation per batch size."""
    if problem.objective != "robustness":
        raise ValueError(
            f"--rare: needs --objective robustness, got --objective {problem.objective}"
        )

    @jax.jit
    def g(xi):
        return worst.values(problem, worst.from_normal(problem.space, xi)).robustness

    def call(xi: np.ndarray) -> np.ndarray:
        return np.asarray(g(jnp.asarray(xi, problem.dtype)), np.float64)

    return call


def failure_probability(
    problem: worst.Problem,
    n: int,
    *,
    p0: float = 0.1,
    seed: int = 0,
    brute: int = 0,
    progress=None,
) -> Rare:
    """The probability that a case drawn as :func:`tuning.worst.draw` draws them (uniform over
    the pose set, and the current and plant boxes when searched) falsifies the requirement of
    ``problem`` (robustness below zero), by subset simulation of ``n`` rollouts per level
    (:func:`auvjax.analysis.rare.subset_simulation`); with ``brute`` > 0, also plain Monte
    Carlo of ``brute`` rollouts (in batches of ``n``, through the same program, seeded apart).
    ``progress(kind, row)``: called per level (``"level"``) and per brute-force batch
    (``"brute"``, the rollouts so far)."""
    g = robustness_program(problem)
    dim = worst.normal_dim(problem.space)
    t0 = time.perf_counter()
    est = rare.subset_simulation(
        g,
        dim,
        n=n,
        p0=p0,
        seed=seed,
        progress=None if progress is None else (lambda row: progress("level", row)),
    )
    wall = time.perf_counter() - t0
    xi = est.pop("failures")
    est["cases"] = np.asarray(worst.from_normal(problem.space, jnp.asarray(xi, problem.dtype)))
    if brute <= 0:
        return Rare(est, None, wall, None)
    t1 = time.perf_counter()
    rng = np.random.default_rng([seed, 1])  # apart from the subset simulation's stream
    vals = []
    done = 0
    while done < brute:
        m = min(n, brute - done)
        x = rng.standard_normal((n, dim))  # one batch size: one program
        vals.append(g(x)[:m])
        done += m
        if progress is not None:
            progress("brute", dict(rollouts=done))
    v = np.where(np.isnan(np.concatenate(vals)), -np.inf, np.concatenate(vals))
    out = dict(n=int(brute), failures=int(np.sum(v <= 0.0)), values=v)
    return Rare(est, out, wall, time.perf_counter() - t1)
