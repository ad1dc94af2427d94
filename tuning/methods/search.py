"""Gradient-free searches of the gains (``cmaes``, ``pycma``, ``random``) as values of the
driver's shape, on the same footing as the gradient methods.

All three search the same unconstrained ``theta`` as the gradient run (so the same bounds hold),
start from the same gains, and evaluate through the problem's member program
(``Problem.programs.members``): a generation's candidates times its poses are one call, split
over the devices, each member with its own gains. Generation ``g`` evaluates all its candidates
on the poses of training draw ``g`` (common random numbers, so candidates are ranked on equal
terms); every candidate evaluation costs ``batch`` rollouts. The held-out cost of the current
recommendation (CMA-ES: the mean; random search: the incumbent) goes through the same program.

``cmaes`` is evosax's ``CMA_ES``: its ask and tell are jitted programs on the device, so nothing
but the generation counter crosses to the host between generations. ``pycma`` is Hansen's ``cma``
package (optional extra ``auvjax[cmaes]``), asked and told on the host, with a random stream of
its own (so its state, pickled in the checkpoint, resumes exactly). ``random`` draws generation
``g``'s candidates about the start from the seeded stream of ``g`` and keeps the best. Where
evosax is not installed ``cmaes`` falls back to ``pycma``, and where neither is, to random
search (:func:`resolve`; the plan's method names which runs).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tuning import members, params, sampling
from tuning.config import SEARCH_METHODS, Tuning
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of
from tuning.methods.gradient import DRAW_BLOCK
from tuning.problem import (
    Problem,
    heldout_draw,
    host_parts,
    initial_theta,
    jit_placed,
    place,
    placement,
    run_parts,
    strong,
    train_draw,
)

# The optional extras are imported where a search uses them (pycma brings SciPy's statistics:
# importing it cost every cold start of a gradient run 0.6 s); their presence is looked up only.


def cma_available() -> bool:
    """True when the optional ``cma`` package (extra ``cmaes``) is importable."""
    return importlib.util.find_spec("cma") is not None


def evosax_available() -> bool:
    """True when the optional ``evosax`` package (extras ``cmaes`` and ``test``) is importable."""
    return importlib.util.find_spec("evosax") is not None


def pycma():
    """The ``cma`` module (the reference CMA-ES)."""
    import cma

    return cma


def evosax_cma_es():
    """evosax's ``CMA_ES`` class (the search on the device)."""
    from evosax.algorithms import CMA_ES

    return CMA_ES


def popsize(n: int) -> int:
    """CMA-ES default population 4 + floor(3 ln n), used by every search."""
    return 4 + int(3 * math.log(n))


def resolve(name: str) -> str:
    """The search that runs for ``name`` given the installed packages."""
    if name not in SEARCH_METHODS:
        raise ValueError(f"tuning.baseline.method: expected one of {SEARCH_METHODS}, got {name!r}")
    if name == "cmaes" and not evosax_available():
        name = "pycma"
    if name == "pycma" and not cma_available():
        name = "random"
    return name


def generations(problem: Problem, budget: int, batch: int) -> int:
    """Whole generations of ``popsize`` candidates times ``batch`` poses within ``budget``
    rollouts; ValueError naming the key when not one fits."""
    if budget < 1:
        raise ValueError(f"tuning.baseline.rollouts: the budget must be positive, got {budget}")
    lam = popsize(problem.space.size)
    n_gen = budget // (lam * batch)
    if n_gen < 1:
        raise ValueError(
            f"tuning.baseline.batch: one generation ({lam} candidates x {batch} poses) exceeds "
            f"the budget of {budget} rollouts"
        )
    return n_gen


class _Members:
    """The programs and draws of a search: the member program (in parts on a CPU host with
    several devices, as the gradient's linearisation), the held-out set and the training draws
    of each generation, placed where the program first sees them."""

    def __init__(self, problem: Problem, settings: Tuning, lam: int, batch: int, unravel):
        self.problem, self.settings, self.lam, self.batch = problem, settings, lam, batch
        parts = host_parts(lam * batch)
        self.parts = parts if settings.heldout % parts == 0 else 1
        self.ev = problem.programs.members[(self.parts > 1, settings.compile_effort)]
        self.where = placement(lam * batch) if self.parts == 1 else None
        self.unravel, self.kept = unravel, (None, None)
        ho = heldout_draw(problem, settings)
        self.ho = place(self.split(ho, ho[0].shape[0]), self.where)
        n_ho = self.ho[0][0].shape[0]  # poses of one part
        dtype = problem.dtype
        self.heldout_members = self.jit(lambda x: members.broadcast(unravel(x.astype(dtype)), n_ho))
        self.candidates = self.jit(self.candidates_of)

    def jit(self, fn):
        return jit_placed(fn, self.where)

    def split(self, tree, n: int) -> tuple:
        """``parts`` equal slices of the member axis of ``tree`` (n members), in order."""
        k = n // self.parts
        return tuple(
            jax.tree.map(lambda a, i=i: a[i * k : (i + 1) * k], tree) for i in range(self.parts)
        )

    def train(self, g: int):
        """(stack of the training draws of g's block, g's index in it), drawn on the host."""
        block = g // DRAW_BLOCK
        if self.kept[0] != block:
            draws = [
                train_draw(self.problem, self.settings, j, self.batch)
                for j in range(block * DRAW_BLOCK, (block + 1) * DRAW_BLOCK)
            ]
            stack = jax.tree.map(lambda *a: np.stack(a), *draws)
            self.kept = (block, place(stack, self.where))
        return self.kept[1], place(np.int32(g % DRAW_BLOCK), self.where)

    def candidates_of(self, xs, train, idx):
        """The members of one generation: candidate c at pose b is member c * batch + b."""
        eta0, plants = jax.tree.map(lambda a: a[idx], train)
        rep = lambda a: jnp.repeat(a, self.batch, axis=0)  # noqa: E731
        tile = lambda a: jnp.tile(a, (self.lam,) + (1,) * (a.ndim - 1))  # noqa: E731
        theta_m = jax.vmap(self.unravel)(rep(xs.astype(self.problem.dtype)))
        return self.split((theta_m, tile(eta0), jax.tree.map(tile, plants)), self.lam * self.batch)

    def costs(self, mem) -> np.ndarray:
        """Every member's cost (host array) of ``mem``, a tuple of parts."""
        return np.concatenate([np.asarray(r.cost) for r in jax.device_get(run_parts(self.ev, mem))])

    def fitness(self, costs) -> np.ndarray:
        """Each candidate's mean cost over its poses (float64, host)."""
        return np.mean(np.asarray(costs, np.float64).reshape(self.lam, self.batch), axis=1)

    def heldout(self, x) -> dict:
        # the mean on the host: an eager mean would compile a program of its own
        th = self.heldout_members(place(jnp.asarray(x), self.where))
        return {"heldout_cost": float(np.mean(self.costs([(th, *part) for part in self.ho])))}

    def prepare(self, x0) -> dict[str, float]:
        t = time.perf_counter()
        self.ev.lower(self.heldout_members(x0), *self.ho[0]).compile()
        return {"evaluation": time.perf_counter() - t}


def _evosax(m: _Members, x0, sigma: float, seed: int):
    """(init, step, point) of evosax's CMA-ES: ask, evaluate and tell, each generation's keys
    folded from the seed (its state is a pytree on the devices)."""
    es = evosax_cma_es()(population_size=m.lam, solution=jnp.zeros_like(x0))
    key = sampling.device_key(seed, "baseline")

    def es_params():
        # built inside the programs: eagerly, each of its operations would compile alone
        return es.default_params.replace(std_init=jnp.asarray(sigma))

    @m.jit
    def init():
        return strong(es.init(jax.random.fold_in(key, 0), x0, es_params()))

    @m.jit
    def ask(state, g, train, idx):
        xs, state = es.ask(jax.random.fold_in(key, 2 * g + 1), state, es_params())
        return xs, state, m.candidates_of(xs, train, idx)

    @m.jit
    def tell(state, xs, costs, g):
        fs = jnp.mean(jnp.concatenate(costs).reshape(m.lam, m.batch), axis=1)
        state, _ = es.tell(jax.random.fold_in(key, 2 * g + 2), xs, fs, state, es_params())
        return state, jnp.min(fs)

    def step(state, g: int):
        gi = place(np.int32(g), m.where)
        xs, state, mem = ask(state, gi, *m.train(g))
        # the parts' costs stay on the devices: tell joins them
        state, best = tell(state, xs, [r.cost for r in run_parts(m.ev, mem)], gi)
        return state, {"rollouts": m.lam * m.batch, "train_cost": best}

    return init, step, lambda state: state.mean


def _pycma(m: _Members, x0, sigma: float, seed: int):
    """(init, step, point) of the ``cma`` package's CMA-ES on the host; its normal draws come
    from a random stream of its own, held in the state (and so in the checkpoint)."""

    def init():
        opts = {
            "popsize": m.lam,
            "verbose": -9,
            "randn": np.random.RandomState(seed + 1).randn,
        }
        return pycma().CMAEvolutionStrategy(np.asarray(x0, np.float64), sigma, opts)

    def step(es, g: int):
        xs = np.asarray(es.ask())
        fs = m.fitness(m.costs(m.candidates(place(xs, m.where), *m.train(g))))
        es.tell(list(xs), fs.tolist())
        return es, {"rollouts": m.lam * m.batch, "train_cost": float(np.min(fs))}

    return init, step, lambda es: np.asarray(es.result.xfavorite)


def _random(m: _Members, x0, sigma: float, seed: int):
    """(init, step, point) of random search: generation g draws ``popsize - 1`` candidates
    about the start from the seeded stream of g, and keeps the best of them and the incumbent."""
    start = np.asarray(x0, np.float64)

    def step(best, g: int):
        rng = sampling.iteration_key(seed, "baseline", g)
        draws = start + sigma * rng.standard_normal((m.lam - 1, start.size))
        xs = np.concatenate([best[None], draws])
        fs = m.fitness(m.costs(m.candidates(place(xs, m.where), *m.train(g))))
        return xs[int(np.argmin(fs))], {
            "rollouts": m.lam * m.batch,
            "train_cost": float(np.min(fs)),
        }

    return lambda: start.copy(), step, lambda best: best


_SEARCHES = {"cmaes": _evosax, "pycma": _pycma, "random": _random}


def build(
    problem: Problem,
    settings: Tuning,
    name: str | None = None,
    batch: int | None = None,
    sigma: float | None = None,
    theta0: dict | None = None,
) -> Plan:
    """The :class:`~tuning.methods.base.Plan` of the search ``name`` (default
    ``settings.optimizer``; :func:`resolve` picks what is installed) with ``batch`` poses per
    candidate and initial spread ``sigma`` in the unconstrained parameters (defaults
    ``[tuning.baseline]``'s), from ``theta0`` (default: the system's gains)."""
    name = resolve(settings.optimizer if name is None else name)
    batch = settings.baseline.batch if batch is None else batch
    sigma = settings.baseline.sigma if sigma is None else sigma
    theta = initial_theta(problem) if theta0 is None else theta0
    x0, unravel = ravel_pytree(theta)
    m = _Members(problem, settings, popsize(x0.size), batch, unravel)
    x0 = place(x0, m.where)
    init, step, point = _SEARCHES[name](m, x0, sigma, settings.seed)
    theta_like = {k: np.asarray(v) for k, v in theta.items()}

    def describe(x) -> dict:
        return {"values": params.values_of_flat(problem.space, theta_like, np.asarray(x))}

    budgetless = dataclasses.replace(settings, iterations=0)
    identity = (problem.space, problem.cs, str(budgetless), name, batch, sigma, str(problem.dtype))
    return Plan(
        Method(name, init, step, point, lambda state, k: m.prepare(x0)),
        Evaluator(m.heldout),
        describe,
        lambda x: jax.device_get(unravel(jnp.asarray(x, problem.dtype))),
        fingerprint_of(*identity, {k: v.tolist() for k, v in theta_like.items()}),
    )
