"""Gradient-free baselines on the same footing as the gradient: CMA-ES (``evosax``, jitted, on the
same devices; or the ``cma`` package's CMA-ES), and random search.

All three search the same unconstrained ``theta`` as the gradient run (so the same bounds hold),
start from the same gains, and evaluate through the same compiled member program as every other
evaluation (``tuning.members``): a generation's candidates times its poses are one call, split
over the devices, each member with its own gains. Generation ``g`` evaluates all its candidates
on the poses of training draw ``g`` (common random numbers, so candidates are ranked on equal
terms); every candidate evaluation costs ``batch`` rollouts and counts against the budget. The
held-out cost of the current recommendation (CMA-ES: the mean; random search: the incumbent) is
evaluated every ``eval_every`` generations through the same program and, as for the gradient
run, is not counted in the budget (its time is in the wall time).

``method="cmaes"`` is evosax's ``CMA_ES``: its ask and tell are jitted programs on the device, so
nothing but the generation counter crosses to the host between generations, as in the gradient
loop. ``method="pycma"`` is Hansen's ``cma`` package (optional extra ``auvjax[cmaes]``): the
reference implementation, with its boundary and restart machinery, asked and told on the host.
Where evosax is not installed ``cmaes`` falls back to ``pycma``, and where neither is, to random
search; the result's ``method`` says which ran.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from tuning import members, optimize, sampling

try:  # optional extra: the gradient-free baseline on the device
    from evosax.algorithms import CMA_ES
except ImportError:  # pragma: no cover - depends on the environment
    CMA_ES = None


class BaselineResult(NamedTuple):
    """method: "cmaes", "pycma" or "random".  best_theta: the final recommendation.  history:
    one dict per generation {generation, rollouts, train_cost (best of the generation),
    heldout_cost (None between evaluations), wall_s}.  rollouts: rollouts spent.  wall_s:
    seconds.  compile_s: seconds of each program's compilation (name -> s)."""

    method: str
    best_theta: dict
    history: list
    rollouts: int
    wall_s: float
    compile_s: dict = {}


def cma_available() -> bool:
    """True when the optional ``cma`` package (extra ``cmaes``) is importable."""
    try:
        import cma  # noqa: F401
    except ImportError:
        return False
    return True


def evosax_available() -> bool:
    """True when the optional ``evosax`` package (extras ``cmaes`` and ``test``) is importable."""
    return CMA_ES is not None


def popsize(n: int) -> int:
    """CMA-ES default population 4 + floor(3 ln n), used by every method."""
    return 4 + int(3 * math.log(n))


def resolve(method: str) -> str:
    """The method that runs for ``method`` given the installed packages."""
    if method == "cmaes" and not evosax_available():
        method = "pycma"
    if method == "pycma" and not cma_available():
        method = "random"
    if method not in ("cmaes", "pycma", "random"):
        raise ValueError(f"tuning.baseline: expected cmaes, pycma or random, got {method!r}")
    return method


def run(
    problem: optimize.Problem,
    rs: optimize.RunSettings,
    budget: int,
    method: str = "cmaes",
    batch: int = 8,
    sigma: float = 0.5,
    progress: bool = True,
    eval_every: int = 1,
    time_limit_s: float | None = None,
) -> BaselineResult:
    """Spend at most ``budget`` training rollouts (whole generations of ``popsize`` candidates
    times ``batch`` poses), and stop after the generation that passes ``time_limit_s`` seconds
    (None: no limit); see the module docstring for the methods and their fall-backs.
    The history's ``heldout_s`` is the time spent on held-out evaluations so far."""
    if budget < 1:
        raise ValueError(f"tuning.baseline: budget must be positive, got {budget}")
    method = resolve(method)
    t0 = time.perf_counter()
    theta0 = optimize.initial_theta(problem)
    x0, unravel = ravel_pytree(theta0)
    dtype = problem.dtype
    lam = popsize(x0.size)
    n_gen = budget // (lam * batch)
    if n_gen < 1:
        raise ValueError(
            f"tuning.baseline_batch: one generation ({lam} candidates x {batch} poses) exceeds "
            f"the budget of {budget} rollouts"
        )
    # on a CPU host with several devices, the members in equal parts, each a call of one
    # single-device program, run side by side, as the gradient's linearisation does
    # (optimize.host_parts); else one program with the members split over the devices inside it
    parts = optimize.host_parts(lam * batch)
    parts = parts if rs.heldout % parts == 0 else 1
    ev = optimize.members_evaluator(problem, parts, rs.compile_effort)
    # every array kept where the evaluation program first saw it (optimize.placement)
    where = optimize.placement(lam * batch) if parts == 1 else None
    jit = lambda fn: optimize.jit_placed(fn, where)  # noqa: E731

    def split(tree, n: int):
        """``parts`` equal slices of the member axis of ``tree`` (n members), in order."""
        k = n // parts
        return tuple(
            jax.tree.map(lambda a, i=i: a[i * k : (i + 1) * k], tree) for i in range(parts)
        )

    def evaluate(mem) -> np.ndarray:
        """Every member's cost (host array) of ``mem``, a tuple of parts (``split``)."""
        return np.concatenate(
            [np.asarray(r.cost) for r in jax.device_get(optimize.run_parts(ev, mem))]
        )

    x0 = optimize.place(x0, where)
    block = optimize.DRAW_BLOCK

    def draws(blk: int):
        """The held-out set and the poses of generations blk * DRAW_BLOCK + (0 ..), drawn on the
        host (as the gradient loop draws them) and placed on the devices."""
        train = [
            optimize.train_draw(problem, rs, g, batch)
            for g in range(blk * block, (blk + 1) * block)
        ]
        train = jax.tree.map(lambda *a: np.stack(a), *train)
        ho_eta, ho_plants = optimize.heldout_draw(problem, rs)
        ho = split((ho_eta, ho_plants), ho_eta.shape[0])
        return optimize.place((ho, train), where)

    def candidates_of(xs, train, idx):
        """The members of one generation: candidate c at pose b is member c * batch + b."""
        eta0, plants = jax.tree.map(lambda a: a[idx], train)
        rep = lambda a: jnp.repeat(a, batch, axis=0)  # noqa: E731
        tile = lambda a: jnp.tile(a, (lam,) + (1,) * (a.ndim - 1))  # noqa: E731
        mem = jax.vmap(unravel)(rep(xs.astype(dtype))), tile(eta0), jax.tree.map(tile, plants)
        return split(mem, lam * batch)

    def fitness_of(costs):
        return jnp.mean(costs.reshape(lam, batch), axis=1)

    candidates = jit(candidates_of)
    stack = {}

    def train_of(g):
        blk = g // block
        if blk not in stack:
            stack.clear()
            stack[blk] = draws(blk)
        ho, train = stack[blk]
        return ho, train, optimize.place(np.int32(g % block), where)

    ho, _, _ = train_of(0)
    n_ho = ho[0][0].shape[0]  # poses of one part
    compile_s = {}

    @jit
    def heldout_members(x):
        return members.broadcast(unravel(x.astype(dtype)), n_ho)

    heldout_time = [0.0]

    def heldout(x) -> float:
        t = time.perf_counter()
        # the mean on the host: an eager mean would compile a program of its own
        th = heldout_members(x)
        h = float(np.mean(evaluate([(th, *part) for part in ho])))
        heldout_time[0] += time.perf_counter() - t
        return h

    t = time.perf_counter()
    ev.lower(heldout_members(x0), *ho[0]).compile()
    compile_s["evaluation"] = time.perf_counter() - t
    history = [dict(generation=0, rollouts=0, train_cost=None, heldout_cost=heldout(x0))]
    history[0].update(wall_s=time.perf_counter() - t0, heldout_s=heldout_time[0])
    spent = 0
    bar = tqdm(total=n_gen, desc=f"baseline {method}", unit="gen", disable=not progress)

    def record(g, fs, rec) -> bool:
        """Record generation g; True when the run must stop (the time limit passed)."""
        nonlocal spent
        spent += lam * batch
        over = time_limit_s is not None and time.perf_counter() - t0 >= time_limit_s
        last = g + 1 == n_gen or over
        h = heldout(rec) if (g + 1) % eval_every == 0 or last else None
        best = float(np.min(np.asarray(fs)))
        history.append(
            dict(
                generation=g + 1,
                rollouts=spent,
                train_cost=best,
                heldout_cost=h,
                wall_s=time.perf_counter() - t0,
                heldout_s=heldout_time[0],
            )
        )
        if h is not None:
            bar.set_postfix_str(f"held={h:.4g}")
        bar.update(1)
        return over

    if method == "cmaes":
        es = CMA_ES(population_size=lam, solution=jnp.zeros_like(x0))
        key = sampling.device_key(rs.seed, "baseline")

        def es_params():
            # built inside the programs: eagerly, each of its operations would compile alone
            return es.default_params.replace(std_init=jnp.asarray(sigma))

        @jit
        def init():
            return optimize.strong(es.init(jax.random.fold_in(key, 0), x0, es_params()))

        @jit
        def ask(state, g, train, idx):
            xs, state = es.ask(jax.random.fold_in(key, 2 * g + 1), state, es_params())
            return xs, state, candidates_of(xs, train, idx)

        @jit
        def tell(state, xs, costs, g):
            fs = fitness_of(jnp.concatenate(costs))
            state, _ = es.tell(jax.random.fold_in(key, 2 * g + 2), xs, fs, state, es_params())
            return state, fs

        state = init()
        rec = x0
        for g in range(n_gen):
            _, train, idx = train_of(g)
            gi = optimize.place(np.int32(g), where)
            xs, state, mem = ask(state, gi, train, idx)
            # the parts' costs stay on the devices: tell joins them
            costs = [r.cost for r in optimize.run_parts(ev, mem)]
            state, fs = tell(state, xs, costs, gi)
            rec = state.mean
            if record(g, jax.device_get(fs), rec):
                break
        best = rec
    elif method == "pycma":
        import cma

        es = cma.CMAEvolutionStrategy(
            np.asarray(x0, np.float64), sigma, {"seed": rs.seed + 1, "popsize": lam, "verbose": -9}
        )
        rec = x0
        for g in range(n_gen):
            _, train, idx = train_of(g)
            xs = np.asarray(es.ask())
            costs = evaluate(candidates(optimize.place(xs, where), train, idx))
            fs = np.mean(np.asarray(costs, np.float64).reshape(lam, batch), axis=1)
            es.tell(list(xs), fs.tolist())
            rec = np.asarray(es.result.xfavorite)
            if record(g, fs, optimize.place(rec, where)):
                break
        best = rec
    else:
        rng = np.random.default_rng(rs.seed + 1)
        best = np.asarray(x0, np.float64)
        x0_host = best.copy()
        for g in range(n_gen):
            _, train, idx = train_of(g)
            xs = np.stack(
                [best] + [x0_host + sigma * rng.standard_normal(x0.size) for _ in range(lam - 1)]
            )
            costs = evaluate(candidates(optimize.place(xs, where), train, idx))
            fs = np.mean(np.asarray(costs, np.float64).reshape(lam, batch), axis=1)
            best = xs[int(np.argmin(fs))]
            if record(g, fs, optimize.place(best, where)):
                break
    bar.close()
    best_theta = jax.device_get(unravel(jnp.asarray(best, dtype)))
    return BaselineResult(method, best_theta, history, spent, time.perf_counter() - t0, compile_s)
