"""The worst-case searches (``gradient``, ``random``, ``cmaes``, ``pycma``) as values of the
driver's shape: each step evaluates ``batch`` cases of the set of a
:class:`tuning.worst.Problem` and keeps the worst case so far, which is the method's point.

Methods, all spending the same number of rollouts: projected gradient ascent (optax Adam in unit
coordinates of the set, cosine-decayed, ``starts`` cases ascending together, the gradient by
reverse mode through the checkpointed scan, each case's gradient counted as one rollout), random
search (uniform draws from the set, ``batch`` per call, call ``c`` from the key folded with
``c``), CMA-ES (evosax, jitted; ``pycma``: the ``cma`` package with a random stream of its own;
population ``batch``) in the same unit coordinates, evaluating the projection of each candidate
and ranking it by its objective less :data:`CMA_PENALTY` times its squared distance from the
projection. Measured comparisons: docs/worst-case.md.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from tuning import worst
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of, nothing_to_prepare
from tuning.methods.search import cma_available, evosax_available, evosax_cma_es, pycma

METHODS = ("gradient", "random", "cmaes", "pycma")
#: Weight of the squared distance of a CMA-ES candidate from its projection (unit coordinates):
#: the candidates are ranked by the objective at their projection, minus this penalty.
CMA_PENALTY = 1.0


class Case(NamedTuple):
    """The worst case so far: z (d,), its objective ``value`` () and every objective at it
    (``values``, a :class:`tuning.worst.Values` of scalars); value -inf before the first."""

    z: np.ndarray
    value: np.ndarray
    values: worst.Values


def _first_case(d: int, dtype) -> Case:
    nan = np.full((), np.nan, dtype)
    values = worst.Values(*(nan for _ in worst.Values._fields))
    values = values._replace(diverged=np.zeros((), bool))
    return Case(np.full(d, np.nan, dtype), np.full((), -np.inf, np.float64), values)


def _kept(case: Case, z, v: worst.Values, obj) -> tuple[Case, float]:
    """The case kept after a call that evaluated the cases z (M, d) to the objectives obj (M,);
    and that call's worst objective."""
    z, v, obj = jax.device_get((z, v, obj))
    obj = np.asarray(obj, np.float64)
    i = int(np.argmax(obj))
    if obj[i] > case.value:
        row = jax.tree.map(lambda a: np.asarray(a)[i], v)
        case = Case(np.asarray(z)[i], np.asarray(obj[i]), row)
    return case, float(obj[i])


class Options(NamedTuple):
    """A search's options, with their defaults (``auvjax worst``'s too): cases per call of
    random search and CMA-ES (``batch``), the seed of the starts and draws, Adam's step and
    CMA-ES's initial spread in unit coordinates, the cases the gradient ascent moves together."""

    batch: int = 8
    seed: int = 0
    learning_rate: float = 0.2
    sigma: float = 0.5
    starts: int = 16


#: The default options.
DEFAULT_OPTIONS = Options()


class _Run(NamedTuple):
    """One search's settings: the key of its draws (the seed's, folded with the method), the
    integer seed, cases per call, calls, Adam's step and CMA-ES's initial spread."""

    key: Any
    seed: int
    batch: int
    n_calls: int
    lr: float
    sigma: float


class Programs(NamedTuple):
    """The jitted programs of one search (:func:`programs`), built once and shared by searches
    that differ in their seed alone: the seed's key is an argument of each, never a constant of
    its program, so a campaign over seeds compiles them once. ``settings``: (method, batch,
    calls, Adam's step, CMA-ES's spread) they were built for; ``fns``: the method's programs."""

    settings: tuple
    fns: tuple


def _gradient_programs(problem: worst.Problem, run: _Run) -> tuple:
    sp, dtype = problem.space, problem.dtype
    opt = optax.adam(optax.cosine_decay_schedule(run.lr, max(run.n_calls, 1), alpha=0.1))

    def total(uu):
        v = worst.values(problem, worst.project(sp, worst.from_unit(sp, uu)), for_gradient=True)
        # ascends the smooth form; the cases are ranked by the exact one
        return jnp.sum(worst.objective_of(problem, v, smooth=True)), (
            worst.objective_of(problem, v),
            v,
        )

    @jax.jit
    def ascend(u, state):
        (_, (obj, vals)), g = jax.value_and_grad(total, has_aux=True)(u)
        # ascent: optax minimises, so it is given the negated gradient
        upd, state = opt.update(-jnp.where(jnp.isfinite(g), g, 0.0), state, u)
        moved = worst.project(sp, worst.from_unit(sp, optax.apply_updates(u, upd)))
        return worst.to_unit(sp, moved), state, obj, vals

    @jax.jit
    def start(key):
        u = worst.to_unit(sp, worst.draw(sp, key, run.batch, dtype))
        return u, opt.init(u)

    return ascend, start


def _gradient(problem: worst.Problem, run: _Run, fns: tuple):
    sp = problem.space
    ascend, start = fns

    def step(carry, c: int):
        u, state = carry
        z = worst.project(sp, worst.from_unit(sp, u))
        u, state, obj, vals = ascend(u, state)
        return (u, state), (z, vals, obj)

    return (lambda: start(run.key)), step


def _random_programs(problem: worst.Problem, run: _Run) -> tuple:
    @jax.jit
    def ev(key, c):
        z = worst.draw(problem.space, jax.random.fold_in(key, c), run.batch, problem.dtype)
        v = worst.values(problem, z)
        return z, v, worst.objective_of(problem, v)

    return (ev,)


def _random(problem: worst.Problem, run: _Run, fns: tuple):
    (ev,) = fns

    def step(carry, c: int):
        return carry, ev(run.key, np.int32(c))

    return (lambda: ()), step


def _cma_eval(problem: worst.Problem, xs):
    sp = problem.space
    z = worst.project(sp, worst.from_unit(sp, xs))
    v = worst.values(problem, z)
    obj = worst.objective_of(problem, v)
    gap = xs - worst.to_unit(sp, z)
    return z, v, obj, -obj + CMA_PENALTY * jnp.sum(gap * gap, axis=1)


def _cmaes_programs(problem: worst.Problem, run: _Run) -> tuple:
    if not evosax_available():
        raise ValueError("--methods: cmaes needs the evosax package (extra cmaes)")
    d, dtype = problem.space.dim, problem.dtype
    es = evosax_cma_es()(population_size=run.batch, solution=jnp.zeros(d, dtype))

    def es_params():
        return es.default_params.replace(std_init=jnp.asarray(run.sigma))

    @jax.jit
    def gen(state, key, g):
        xs, state = es.ask(jax.random.fold_in(key, 2 * g + 1), state, es_params())
        z, v, obj, fit = _cma_eval(problem, xs.astype(dtype))
        state, _ = es.tell(jax.random.fold_in(key, 2 * g + 2), xs, fit, state, es_params())
        return state, z, v, obj

    @jax.jit
    def init(key):
        state = es.init(jax.random.fold_in(key, 0), jnp.zeros(d), es_params())
        # the types a generation returns (not weak, the search's dtype), so that the second
        # generation runs the first one's program instead of compiling its own
        like = jax.eval_shape(lambda st: gen(st, key, jnp.int32(0))[0], state)
        return jax.tree.map(lambda a, t: jax.lax.convert_element_type(a, t.dtype), state, like)

    return gen, init


def _cmaes(problem: worst.Problem, run: _Run, fns: tuple):
    gen, init = fns

    def step(state, c: int):
        state, z, v, obj = gen(state, run.key, np.int32(c))
        return state, (z, v, obj)

    return (lambda: init(run.key)), step


def _pycma_programs(problem: worst.Problem, run: _Run) -> tuple:
    if not cma_available():
        raise ValueError("--methods: pycma needs the cma package (extra cmaes)")
    return (jax.jit(lambda xs: _cma_eval(problem, xs)),)


def _pycma(problem: worst.Problem, run: _Run, fns: tuple):
    d, dtype = problem.space.dim, problem.dtype
    (ev,) = fns

    def init():
        randn = np.random.RandomState(run.seed + 1).randn
        return pycma().CMAEvolutionStrategy(
            np.zeros(d), run.sigma, {"popsize": run.batch, "verbose": -9, "randn": randn}
        )

    def step(es, c: int):
        xs = np.asarray(es.ask())
        z, v, obj, fit = ev(jnp.asarray(xs, dtype))
        es.tell(list(xs), np.asarray(fit, np.float64).tolist())
        return es, (z, v, obj)

    return init, step


_SEARCHES = {
    "gradient": (_gradient_programs, _gradient),
    "random": (_random_programs, _random),
    "cmaes": (_cmaes_programs, _cmaes),
    "pycma": (_pycma_programs, _pycma),
}


def calls(method: str, budget: int, batch: int, starts: int) -> tuple[int, int]:
    """(cases per call, calls) of ``method`` within ``budget`` rollouts: ``batch`` per call
    (the gradient: its ``starts``), at most the budget; ValueError naming the option."""
    if method not in METHODS:
        raise ValueError(f"--methods: unknown method {method!r} (known: {', '.join(METHODS)})")
    worst.check_budget(budget, batch)
    if method == "gradient":
        worst.check_budget(budget, starts, "--starts")
        batch = starts
    batch = min(batch, budget)
    return batch, budget // batch


def _run_of(method: str, budget: int, options: Options) -> _Run:
    batch, n_calls = calls(method, budget, options.batch, options.starts)
    key = jax.random.fold_in(jax.random.PRNGKey(options.seed), METHODS.index(method))
    return _Run(key, options.seed, batch, n_calls, options.learning_rate, options.sigma)


def programs(
    problem: worst.Problem, method: str, budget: int, options: Options = DEFAULT_OPTIONS
) -> Programs:
    """The jitted programs of the search ``method`` of ``budget`` rollouts (compiled on their
    first call), for :func:`build` to share across seeds; ValueError naming the option."""
    run = _run_of(method, budget, options)
    fns = _SEARCHES[method][0](problem, run)
    return Programs((method, *run[2:]), fns)


def build(
    problem: worst.Problem,
    method: str,
    budget: int,
    options: Options = DEFAULT_OPTIONS,
    progs: Programs | None = None,
) -> tuple[Plan, int]:
    """(the :class:`~tuning.methods.base.Plan` of the search ``method``, its number of calls)
    spending ``budget`` rollouts (see the module docstring; ``options.seed`` picks the starts
    and draws). The evaluator's score is ``worst``, the worst objective so far (higher is
    worse). ``progs``: the :func:`programs` of an earlier build that differs at most in the
    seed (None: built here); ValueError if they were built for other settings."""
    seed = options.seed
    run = _run_of(method, budget, options)
    batch, n_calls = run.batch, run.n_calls
    if progs is None:
        progs = programs(problem, method, budget, options)
    if progs.settings != (method, *run[2:]):
        raise ValueError(
            f"programs built for {progs.settings}, not for {(method, *run[2:])} (method, batch, "
            "calls, learning rate, sigma)"
        )
    init_search, search_step = _SEARCHES[method][1](problem, run, progs.fns)
    first = _first_case(problem.space.dim, problem.dtype)

    def init():
        return (init_search(), first)

    def step(state, c: int):
        carry, case = state
        carry, (z, v, obj) = search_step(carry, c)
        case, call_worst = _kept(case, z, v, obj)
        return (carry, case), {"rollouts": batch, "call_worst": call_worst}

    def evaluate(case: Case) -> dict:
        return {"worst": float(case.value)}

    system = [np.asarray(a).tolist() for a in jax.tree.leaves(problem.system)]
    identity = (problem.space, problem.cs, problem.objective, problem.noise_seed, system)
    if problem.objective == "robustness":
        identity += (problem.t_reach,)
    plan = Plan(
        Method(method, init, step, lambda state: state[1], nothing_to_prepare),
        Evaluator(evaluate, key="worst", sense="max"),
        lambda case: {},
        lambda case: case,
        fingerprint_of(*identity, str(problem.dtype), method, batch, n_calls, seed, run[4:]),
    )
    return plan, n_calls
