"""The gradient methods (``lm``, ``lbfgs``, ``adam``, and each of them multi-fidelity) as values of
the driver's shape.

An iteration is one linearisation of the batch cost through the member program of
``tuning.members`` and the solver's update (``tuning.methods.solvers``): a jitted call dispatched
without waiting for its result (Adam), NumPy on the host (LM, whose next point depends on the
result anyway), or one program with its line search inside (L-BFGS). The method's state is the
solver's state and the point the next iteration linearises at.

The linearisation program is the run's one large program: the held-out evaluation goes through it
too (its poses as members with zero tangents) when that costs no more than a few of its calls
(``heldout_program = "auto"``), so a run compiles it once. ``prepare`` compiles the programs
ahead of time, side by side on the machine's cores (:class:`_Compiler`), and records each one's
time.

Training poses come from a seeded stream: batch ``j`` is drawn with ``j`` folded into the key,
and iteration ``i`` uses batch ``i // refresh_every`` (``refresh_every = 1``: fresh poses every
iteration; larger: common random numbers, a fixed batch for that many iterations, which a
curvature-aware method needs). With ``[tuning.coarse] iterations > 0`` the first iterations run
on a coarse problem (its ``dt``, ``t_final``) and the rest on the full one (multi-fidelity); the
held-out cost is always the full problem's.

Gradients are taken per pose and averaged: a pose whose state blew up (a NaN inside its scan)
would otherwise turn the batch's gradient into NaN. Its gradient is set to zero instead (its cost
is the constant ``divergence_cost``). Measurements: docs/tuning-race.md.
"""

from __future__ import annotations

import dataclasses
import math
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from tuning import members, params
from tuning.config import Tuning
from tuning.methods import solvers
from tuning.methods.base import Evaluator, Method, Plan, fingerprint_of
from tuning.problem import (
    COMPILE_OPTIONS,
    Problem,
    coarse_problem,
    heldout_draw,
    host_parts,
    initial_theta,
    jit_kept,
    jit_placed,
    place,
    placement,
    run_parts,
    strong,
    train_draw,
)

#: ``heldout_program = "auto"`` evaluates the held-out cost through the linearisation program
#: (no second program to compile; one call per ``B * P`` poses) when that rolls out at most this
#: many members per held-out pose, else with a plain evaluation program of its own.
SHARED_HELDOUT_WASTE = 4
#: Training batches drawn on the host and sent to the devices together, as one stack.
DRAW_BLOCK = 16


def lin_parts(settings: Tuning, n_unknowns: int) -> int:
    """``tuning.problem.host_parts`` of a forward-mode linearisation's ``batch * n_unknowns``
    members, each part whole poses; 1 for reverse mode and for L-BFGS (one program with its line
    search)."""
    if settings.grad_mode != "forward" or settings.optimizer == "lbfgs":
        return 1
    parts = host_parts(settings.batch * n_unknowns)
    return parts if settings.batch % parts == 0 else 1


class _Compiler:
    """Ahead-of-time compilation of several programs side by side: each is traced and lowered
    here (Python, one at a time), then compiled by a pool of threads while the next is traced.
    XLA releases the interpreter lock while it compiles, so the large program (the
    linearisation), submitted first, compiles while the small ones are traced and compiled
    beside it (docs/tuning-race.md#compile-time). Seconds per program (tracing and compiling)
    come from :meth:`wait`."""

    def __init__(self, workers: int = 2):
        self._pool = ThreadPoolExecutor(max_workers=workers)
        self._jobs = []

    def submit(self, name: str, fn, *args) -> None:
        t = time.perf_counter()
        low = fn.lower(*args)
        traced = time.perf_counter() - t

        def compile_():
            t1 = time.perf_counter()
            low.compile()
            return traced + time.perf_counter() - t1

        self._jobs.append((name, self._pool.submit(compile_)))

    def wait(self) -> dict[str, float]:
        seconds = {name: job.result() for name, job in self._jobs}
        self._pool.shutdown()
        return seconds


class Layout(NamedTuple):
    """How a run's members are laid out: P unknowns, ``m_lin = batch * P`` members per
    linearisation in ``parts`` calls, arrays kept ``where`` (``tuning.problem.placement``), and
    the held-out set through the linearisation program (``shared``) in chunks of ``sizes``
    poses."""

    p: int
    m_lin: int
    parts: int
    where: Any
    shared: bool
    sizes: tuple


def layout_of(settings: Tuning, p: int) -> Layout:
    """The :class:`Layout` of a run of ``settings`` over ``p`` unknowns."""
    m_lin = settings.batch * p
    parts = lin_parts(settings, p)
    one_program = settings.optimizer == "lbfgs" or settings.grad_mode == "reverse"
    h = settings.heldout
    fits = math.ceil(h / m_lin) * m_lin <= SHARED_HELDOUT_WASTE * h
    mode = settings.heldout_program
    shared = not one_program and (mode == "shared" or (mode == "auto" and fits))
    sizes = tuple(min(m_lin, h - i) for i in range(0, h, m_lin))
    return Layout(p, m_lin, parts, placement(m_lin) if parts == 1 else None, shared, sizes)


class Stage(NamedTuple):
    """The programs of one fidelity (a typed value), from iteration ``start`` on.

    draws(block): a stack of member sets (leading axis: entries), drawn on the host and placed,
    ``n_front`` held-out chunks first (poses with zero tangents), then the training batches
    ``block * DRAW_BLOCK + (0 .. DRAW_BLOCK - 1)``.  advance(carry, stack, idx, fresh,
    fresh_next) -> (carry, info): one iteration on entry ``idx``.  lin_all(x, stack, idx): every
    part's Linearisation of an entry (None for a one-program solver).  submit(compiler, carry,
    stack, idx, fresh, tag): its programs handed to the compiler."""

    start: int
    problem: Problem
    solver: solvers.Solver
    n_front: int
    draws: Any
    advance: Any
    lin_all: Any
    submit: Any


def _draws(problem, settings, solver, layout, front_stack):
    def draws(block: int):
        batches = [
            train_draw(problem, settings, j)
            for j in range(block * DRAW_BLOCK, (block + 1) * DRAW_BLOCK)
        ]
        if solver.step is None and settings.grad_mode != "reverse":
            batches = [members.tangent_members(*b, layout.p, problem.dtype) for b in batches]
        stack = jax.tree.map(lambda *a: np.stack(a), *batches)
        if front_stack is not None:
            stack = jax.tree.map(lambda *a: np.concatenate(a), front_stack, stack)
        return place(stack, layout.where)

    return draws


def _pick(stack, idx):
    return jax.tree.map(lambda a: a[idx], stack)


def _one_program_stage(problem, settings, solver, layout, start, n_front, front_stack):
    """A stage of a solver that evaluates inside its own update (L-BFGS): one program."""
    batch = settings.batch

    def run(state, stack, idx, fresh):
        state, info = solver.step(state, _pick(stack, idx), fresh)
        return state, dict(info, rollouts=batch * info["evaluations"])

    step = jit_placed(run, layout.where)

    def advance(carry, stack, idx, fresh, fresh_next):
        state, info = step(carry[0], stack, idx, fresh)
        return (state, carry[1]), info

    def submit(comp, carry, stack, idx, fresh, tag):
        comp.submit(f"{tag}step", step, carry[0], stack, idx, fresh)

    draws = _draws(problem, settings, solver, layout, front_stack)
    return Stage(start, problem, solver, n_front, draws, advance, None, submit)


def _lin_program(problem, settings, solver, unravel, layout):
    """The jitted linearisation ``lin(x, stack, idx, part)``: forward mode on part ``part`` of
    an entry's members, or reverse mode on its poses."""
    p, parts = layout.p, layout.parts
    if settings.grad_mode == "reverse":
        reverse = problem.programs.gradient["reverse"]

        def lin(x, stack, idx, part):
            eta0, plants = _pick(stack, idx)
            c, g, res = reverse(unravel(x), eta0, plants)
            z = jnp.zeros((p, p), x.dtype)
            grad = ravel_pytree(g)[0]
            return members.Linearisation(c, grad, z, res.cost, res.diverged, ~res.diverged)

    else:

        def lin(x, stack, idx, part):
            mem = _pick(stack, idx)
            if parts > 1:
                n = mem[1].shape[0] // parts
                mem = jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, part * n, n), mem)
            return members.linearise(
                problem,
                x,
                unravel,
                *mem,
                residual_form=solver.residual_form,
                shard="auto" if parts == 1 else False,
            )

    # kept between runs: a warm start calls it without tracing it again
    shapes = jax.eval_shape(unravel, jax.ShapeDtypeStruct((p,), problem.dtype))
    identity = (
        settings,
        (solver.name, solver.residual_form, solver.host),
        layout,
        jax.tree.map(lambda s: (s.shape, str(s.dtype)), shapes),
    )
    options = COMPILE_OPTIONS[settings.compile_effort]
    return jit_kept(problem, "linearisation", lin, identity, layout.where, options)


def _update_program(solver, layout, batch: int):
    """The solver's update on the parts combined: a jitted program, or for a host solver NumPy
    on the Linearisations fetched from the devices, its next point put back there."""

    def update(state, lins, fresh, fresh_next):
        state, info, point = solver.update(state, members.combine(lins), fresh, fresh_next)
        return state, dict(info, rollouts=batch * info["evaluations"]), point

    if not solver.host:
        return jit_placed(update, layout.where)

    def host_update(state, lins, fresh, fresh_next):
        state, info, point = update(state, jax.device_get(lins), fresh, fresh_next)
        return state, info, place(point, layout.where)

    return host_update


def _lin_stage(problem, settings, solver, unravel, layout, start, n_front, front_stack):
    """A stage of a linearisation and an update per iteration (LM, Adam)."""
    lin = _lin_program(problem, settings, solver, unravel, layout)
    update = _update_program(solver, layout, settings.batch)
    ids = [place(np.int32(i), layout.where) for i in range(layout.parts)]

    def lin_all(x, stack, idx):
        return run_parts(lin, [(x, stack, idx, i) for i in ids])

    def advance(carry, stack, idx, fresh, fresh_next):
        state, info, pt = update(carry[0], lin_all(carry[1], stack, idx), fresh, fresh_next)
        return (state, pt), info

    def submit(comp, carry, stack, idx, fresh, tag):
        # the linearisation first: a jitted update (Adam's) is lowered while it compiles, and
        # compiles beside it; a host solver's (LM's) compiles nothing
        comp.submit(f"{tag}linearisation", lin, carry[1], stack, idx, ids[0])
        if settings.grad_mode == "forward" and not solver.host:
            shapes = _linearisation_shapes(carry[1], layout)
            comp.submit(f"{tag}update", update, carry[0], shapes, fresh, fresh)

    draws = _draws(problem, settings, solver, layout, front_stack)
    return Stage(start, problem, solver, n_front, draws, advance, lin_all, submit)


def _linearisation_shapes(x, layout: Layout) -> tuple:
    """The shapes of the parts' forward-mode :class:`members.Linearisation` (what the solver's
    update takes), placed at ``layout.where``, without tracing them."""
    p, m = layout.p, layout.m_lin // layout.parts
    b = m // p

    def sds(shape, dtype):
        return jax.ShapeDtypeStruct(shape, dtype, sharding=layout.where)

    f, yes = x.dtype, jnp.bool_
    one = members.Linearisation(
        sds((), f), sds((p,), f), sds((p, p), f), sds((m,), f), sds((b,), yes), sds((b,), yes)
    )
    return (one,) * layout.parts


def _front(problem, settings, layout):
    """The held-out poses as chunks of primal members (zero tangents) of the linearisation
    program, stacked (NumPy)."""
    eta, plants = heldout_draw(problem, settings)
    m = layout.m_lin
    chunks = []
    for i in range(0, settings.heldout, m):
        sl = lambda a, i=i: a[i : i + m]  # noqa: E731
        plants_i = jax.tree.map(sl, plants)
        chunks.append(members.primal_members(sl(eta), plants_i, m, layout.p, problem.dtype))
    return jax.tree.map(lambda *a: np.stack(a), *chunks)


def stages(problem, settings, unravel, layout) -> list[Stage]:
    """The stages of a run: the coarse one first when multi-fidelity, then the full one (whose
    stacks hold the held-out chunks in front when the held-out set is shared)."""
    make = _one_program_stage if settings.optimizer == "lbfgs" else _lin_stage
    first_full = min(settings.coarse.iterations, settings.iterations)
    fidelities = [(problem, first_full, layout.shared)]
    if settings.coarse.iterations > 0:
        fidelities.insert(0, (coarse_problem(problem, settings), 0, False))
    stages = []
    for pr, start, front in fidelities:
        solver = solvers.make(settings.optimizer, pr, unravel, settings)
        n_front = len(layout.sizes) if front else 0
        front_stack = _front(pr, settings, layout) if front else None
        args = (pr, settings, solver) + (() if make is _one_program_stage else (unravel,))
        stages.append(make(*args, layout, start, n_front, front_stack))
    return stages


class _Draws:
    """The drawn stacks of the stages: the last block of each stage kept (the draws are pure
    functions of the block, so this is a cache, not state)."""

    def __init__(self, stages: list[Stage]):
        self.stages, self.kept = stages, {}

    def stage_of(self, k: int) -> Stage:
        return self.stages[-1] if k >= self.stages[-1].start else self.stages[0]

    def stack(self, st: Stage, block: int):
        if self.kept.get(st.start, (None,))[0] != block:
            self.kept[st.start] = (block, st.draws(block))
        return self.kept[st.start][1]

    def any_stack(self, st: Stage):
        """A stack of ``st`` (the one kept, else block 0's): the held-out chunks in front are
        the same in every block."""
        return self.kept[st.start][1] if st.start in self.kept else self.stack(st, 0)


def _heldout(problem, settings, layout, draws: _Draws, unravel):
    """The evaluator: the mean held-out cost, through the linearisation program (``shared``:
    the chunks in front of the full stage's stacks) or the problem's evaluation program."""
    full, where = draws.stages[-1], layout.where
    if layout.shared:

        def heldout(x) -> dict:
            stack = draws.any_stack(full)
            costs = [
                [lin.costs for lin in full.lin_all(x, stack, place(np.int32(c), where))]
                for c in range(len(layout.sizes))
            ]
            # summed on the host: an eager sum would compile a program of its own
            costs = [np.concatenate(c) for c in jax.device_get(costs)]
            total = sum(
                np.sum(c[:n], dtype=np.float64) for c, n in zip(costs, layout.sizes, strict=True)
            )
            return {"heldout_cost": float(total / settings.heldout)}

        return heldout, None
    evaluate = problem.programs.evaluate
    ho = place(heldout_draw(problem, settings), where)

    def heldout(x) -> dict:
        return {"heldout_cost": float(np.mean(jax.device_get(evaluate(unravel(x), *ho).cost)))}

    return heldout, (evaluate, ho)


def build(problem: Problem, settings: Tuning, theta0: dict | None = None) -> Plan:
    """The :class:`~tuning.methods.base.Plan` of ``settings.optimizer`` (lm, lbfgs or adam) on
    ``problem`` from ``theta0`` (default: the system's gains); see the module docstring."""
    theta = initial_theta(problem) if theta0 is None else theta0
    x0, unravel = ravel_pytree(theta)
    layout = layout_of(settings, x0.shape[0])
    draws = _Draws(stages(problem, settings, unravel, layout))
    first = draws.stages[0]

    def entry(st: Stage, k: int):
        # scalars go to the devices from NumPy (a jnp scalar would first compile a conversion)
        j = k // settings.refresh_every
        idx = place(np.int32(st.n_front + j % DRAW_BLOCK), layout.where)
        return draws.stack(st, j // DRAW_BLOCK), idx

    def fresh(k: int):
        # a refreshed batch, or the first iteration of a fidelity: the solver drops what it
        # remembers of the previous batch's costs (a host solver takes it as it is)
        f = np.bool_(k % settings.refresh_every == 0 or k == draws.stage_of(k).start)
        return f if first.solver.host else place(f, layout.where)

    def init():
        # built by one program (its operations run eagerly would each compile one of their
        # own); a host solver's state is NumPy
        if first.solver.host:
            return (first.solver.init(np.asarray(x0)), place(x0, layout.where))
        return jit_placed(lambda x: strong((first.solver.init(x), x)), layout.where)(x0)

    def step(carry, k: int):
        st = draws.stage_of(k)
        return st.advance(carry, *entry(st, k), fresh(k), fresh(k + 1))

    def point(carry):
        return first.solver.x(carry[0])

    heldout, primal = _heldout(problem, settings, layout, draws, unravel)

    def prepare(carry, i0: int) -> dict[str, float]:
        comp = _Compiler()
        full = draws.stages[-1]
        for st in draws.stages:
            if st.start >= settings.iterations or (st is not full and i0 >= full.start):
                continue
            tag = "" if st.problem is problem else "coarse_"
            st.submit(comp, carry, *entry(st, max(i0, st.start)), fresh(i0), tag)
        if primal is not None:
            evaluate, ho = primal
            comp.submit("heldout", evaluate, unravel(point(carry)), *ho)
        if layout.shared and full.start > 0:
            draws.any_stack(full)
        return comp.wait()

    method = Method(settings.optimizer, init, step, point, prepare)
    theta_like = {k: np.asarray(v) for k, v in theta.items()}

    def describe(x) -> dict:
        return {"values": params.values_of_flat(problem.space, theta_like, np.asarray(x))}

    return Plan(
        method,
        Evaluator(heldout),
        describe,
        lambda x: unravel(jnp.asarray(x)),
        fingerprint_of(*_identity(problem, settings, theta)),
    )


def _identity(problem: Problem, settings: Tuning, theta) -> tuple:
    """What a run's checkpoint must match to be resumed: the space, the cost, every setting but
    the budget, the start and the dtype."""
    return (
        dataclasses.asdict(problem.space),
        problem.cs._asdict(),
        str(dataclasses.replace(settings, iterations=0)),
        {k: np.asarray(v).tolist() for k, v in theta.items()},
        str(problem.dtype),
    )
