"""Gradient-based tuning: the tuning loop, its programs, early stopping, checkpoints and exact
resume.

An iteration is one linearisation of the batch cost through the member program of
``tuning.members`` and the solver's update (``tuning.solvers``): a jitted call dispatched
without waiting for its result (Adam), or NumPy on the host (LM, whose next point depends on the
result anyway). Every ``eval_every`` iterations the host evaluates the held-out cost on the
device, records the history and hands the checkpoint to a writer thread, so that files are
written while the next iterations run.
The linearisation program is the run's one large program: the held-out evaluation goes through it
too (its poses as members with zero tangents) when that costs no more than a few of its calls
(``heldout_program = "auto"``), so a run compiles it once. The programs are compiled ahead of
time, side by side on the machine's cores (:class:`_Compiler`), and their compile times are
recorded in the history, with the split of every iteration's wall time (device compute,
held-out evaluation, host work).

Training poses come from a seeded stream: batch ``j`` is drawn with ``j`` folded into the key,
and iteration ``i`` uses batch ``i // refresh_every`` (``refresh_every = 1``: fresh poses every
iteration; larger: common random numbers, a fixed batch for that many iterations, which a
curvature-aware method needs). With ``coarse_iterations > 0`` the first iterations run on a coarse
problem (``coarse_dt``, ``coarse_horizon``) and the rest on the full one (multi-fidelity); the
held-out cost is always the full problem's.

Gradients are taken per pose and averaged: a pose whose state blew up (a NaN inside its scan)
would otherwise turn the batch's gradient into NaN. Its gradient is set to zero instead (its cost
is the constant ``divergence_cost``). The returned gains are those with the best held-out cost;
the run stops when the held-out cost has not improved by a relative ``min_delta`` for
``patience`` evaluations. A run resumes from its checkpoint to the same gains bit for bit:
batches depend on the iteration only, checkpoints are taken at the same iterations, and the
solver's whole state is saved. Measurements: docs/tuning-race.md.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import time
from collections.abc import Callable, Mapping
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree
from tqdm.auto import tqdm

from auvjax import sharding
from auvjax.closed_loop import System
from auvjax.io.results import write_json, write_npz
from tuning import cost as cost_mod, members, params, sampling, solvers
from tuning.cost import CostSettings

CHECKPOINT_NPZ = "checkpoint.npz"
CHECKPOINT_JSON = "checkpoint.json"
HISTORY_JSON = "history.json"

#: ``heldout_program = "auto"`` evaluates the held-out cost through the linearisation program
#: (no second program to compile; one call per ``B * P`` poses) when that rolls out at most this
#: many members per held-out pose, else with a plain evaluation program of its own.
SHARED_HELDOUT_WASTE = 4


@dataclasses.dataclass(frozen=True)
class Problem:
    """One tuning problem: the nominal closed loop (its gains are the starting point), what is
    tuned, and the cost settings. Build with :func:`make_problem`."""

    system: System
    space: params.Space
    cs: CostSettings
    cost_mon: Any
    settle_mon: Any
    cache: dict = dataclasses.field(default_factory=dict, compare=False, repr=False)

    @property
    def dtype(self):
        """Float dtype of the problem's system (float32 or float64)."""
        return self.system.ctrl.eta_d.dtype


def make_problem(system: System, space: params.Space, cs: CostSettings) -> Problem:
    """Problem with its monitors built once (they are static arguments: rebuilding them would
    recompile)."""
    eta_d = system.ctrl.eta_d
    return Problem(
        system,
        space,
        cs,
        cost_mod.cost_monitor(eta_d, system.model, cs, thrusters_of(system)),
        cost_mod.settle_monitor(eta_d, cs),
    )


def thrusters_of(system: System):
    """The closed loop's thruster layout, or None (the effort "thrust" of the cost charges it)."""
    return None if system.actuator is None else system.actuator.thrusters


def initial_theta(problem: Problem) -> dict[str, jax.Array]:
    """theta of the system's present gains (the paper's, for the paper scenario)."""
    vals = params.current_values(problem.space, problem.system)
    return params.encode(problem.space, vals, problem.dtype)


def batch_evaluator(problem: Problem) -> Callable:
    """jitted ``(theta, eta0 (B,6), plants or None) -> MemberResult`` with a leading B axis.

    ``plants``: None (every member uses the nominal plant) or a Vehicle with a leading B axis.
    One gain set for all members (``members.evaluate`` with the gains broadcast). Built once per
    problem (jit caches by function, so a rebuilt one would recompile)."""
    if "eval" not in problem.cache:
        problem.cache["eval"] = jax.jit(
            lambda th, e, p: members.evaluate(problem, members.broadcast(th, e.shape[0]), e, p)
        )
    return problem.cache["eval"]


def members_evaluator(problem: Problem, parts: int = 1, effort: str = "full") -> Callable:
    """jitted ``(theta_m (leading M axis), eta0 (M, 6), plants) -> MemberResult``: every member
    with its own gains (gradient-free candidates), compiled with ``COMPILE_OPTIONS[effort]``.
    ``parts`` 1: the members split over the devices inside the program; more: the program of
    one part, on one device (:func:`host_parts`). Built once per problem, parts and effort."""
    key = ("eval_members", parts > 1, effort)
    if key not in problem.cache:
        if parts > 1:
            fn = lambda th, e, p: members.results(problem, th, e, p)  # noqa: E731
        else:
            fn = lambda th, e, p: members.evaluate(problem, th, e, p)  # noqa: E731
        problem.cache[key] = jit_placed(fn, None, COMPILE_OPTIONS[effort])
    return problem.cache[key]


def _finite_tree(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def batch_gradient(problem: Problem, mode: str = "reverse") -> Callable:
    """jitted ``(theta, eta0 (B,6), plants or None) -> (mean cost, gradient dict, MemberResult)``.

    mode "reverse": ``jax.value_and_grad`` through the checkpointed scan, per member. mode
    "forward": one ``jax.jvp`` over B * P tangent members (``members.linearise``). Members that
    diverged, or whose gradient is not finite, contribute a zero gradient. Built once per problem
    and mode.
    """
    key = f"grad_{mode}"
    if key not in problem.cache:
        if mode == "forward":
            problem.cache[key] = _forward_gradient(problem)
        elif mode == "reverse":
            problem.cache[key] = _reverse_gradient(problem)
        else:
            raise ValueError(f"tuning.grad_mode: expected 'reverse' or 'forward', got {mode!r}")
    return problem.cache[key]


def _forward_gradient(problem: Problem) -> Callable:
    def run(theta, eta0, plants):
        x, unravel = ravel_pytree(theta)
        mem = members.tangent_members(eta0, plants, x.shape[0], x.dtype)
        lin = members.linearise(problem, x, unravel, *mem)
        res = members.results(problem, members.broadcast(theta, eta0.shape[0]), eta0, plants)
        return lin.cost, unravel(lin.grad), res

    return jax.jit(run)


def _reverse_gradient(problem: Problem) -> Callable:
    def f(theta, eta0, plant):
        sys = params.apply(problem.space, theta, problem.system)
        if plant is not None:
            sys = dataclasses.replace(sys, plant=plant)
        res = cost_mod.member(sys, eta0, problem.cs, problem.cost_mon, problem.settle_mon, True)
        return res.cost, res

    one = jax.value_and_grad(f, has_aux=True)

    def per_member(th, e, p):
        (_, res), g = one(th, e, p)
        return res, g

    vm = jax.vmap(per_member, in_axes=(None, 0, 0))

    def run(theta, eta0, plants):
        # members split over the devices (each computes its own members' gradients)
        res, grads = sharding.map_members(lambda th, m: vm(th, *m), theta, (eta0, plants))
        ok = jax.vmap(_finite_tree)(grads) & ~res.diverged
        grads = jax.tree.map(
            lambda g: jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0), grads
        )
        mean = lambda x: jnp.mean(x, axis=0)  # noqa: E731
        return jnp.mean(res.cost), jax.tree.map(mean, grads), res

    return jax.jit(run)


def make_optimizer(learning_rate: float, clip_norm: float) -> optax.GradientTransformation:
    """Adam after global-norm clipping; a step with a non-finite gradient is skipped."""
    return solvers.make_adam(learning_rate, clip_norm)


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Optimiser settings (from the ``[tuning]`` section)."""

    seed: int = 0
    iterations: int = 100
    batch: int = 16
    heldout: int = 64
    optimizer: str = "adam"
    refresh_every: int = 1
    learning_rate: float = 0.2
    clip_norm: float = 1.0
    lbfgs_memory: int = 10
    lm_damping: float = 1e-3
    coarse_iterations: int = 0
    coarse_dt: float = 0.1
    coarse_horizon: float = 25.0
    grad_mode: str = "forward"
    eval_every: int = 2
    heldout_program: str = "auto"
    compile_effort: str = "full"
    patience: int = 10
    min_delta: float = 1e-3
    pose_distance: tuple = (1.0, 8.0)
    pose_angle: float = 0.3
    robust: bool = False
    perturbation: sampling.Perturbation = sampling.Perturbation()


def run_settings_from_config(section: Mapping) -> RunSettings:
    """RunSettings (seed, iterations, batch sizes, optimiser settings) of a ``[tuning]`` section."""
    return RunSettings(
        seed=int(section["seed"]),
        iterations=int(section["iterations"]),
        batch=int(section["batch"]),
        heldout=int(section["heldout"]),
        optimizer=section["optimizer"],
        refresh_every=int(section["refresh_every"]),
        learning_rate=float(section["learning_rate"]),
        clip_norm=float(section["clip_norm"]),
        lbfgs_memory=int(section["lbfgs_memory"]),
        lm_damping=float(section["lm_damping"]),
        coarse_iterations=int(section["coarse_iterations"]),
        coarse_dt=float(section["coarse_dt"]),
        coarse_horizon=float(section["coarse_horizon"]),
        grad_mode=section["grad_mode"],
        eval_every=int(section["eval_every"]),
        heldout_program=section["heldout_program"],
        compile_effort=section["compile_effort"],
        patience=int(section["patience"]),
        min_delta=float(section["min_delta"]),
        pose_distance=tuple(float(v) for v in section["pose_distance"]),
        pose_angle=float(section["pose_angle"]),
        robust=bool(section["robust"]),
        perturbation=sampling.perturbation_from_config(section),
    )


def train_draw(problem: Problem, rs: RunSettings, iteration: int, n: int | None = None):
    """Training poses (n, 6) and plants (or None) of one draw of the seeded stream, NumPy arrays
    drawn on the host (``tuning.sampling``)."""
    n = rs.batch if n is None else n
    eta0 = sampling.poses(
        sampling.iteration_key(rs.seed, "train_poses", iteration),
        n,
        problem.system.ctrl.eta_d,
        rs.pose_distance,
        rs.pose_angle,
        problem.dtype,
    )
    plants = None
    if rs.robust:
        plants = sampling.perturbed_vehicles(
            sampling.iteration_key(rs.seed, "train_models", iteration),
            n,
            problem.system.plant,
            rs.perturbation,
        )
    return eta0, plants


def heldout_draw(problem: Problem, rs: RunSettings, perturbed: bool | None = None):
    """The fixed held-out poses (heldout, 6) and, for robust runs (or ``perturbed=True``), the
    fixed held-out perturbed plants; a separate draw from the training stream (NumPy arrays)."""
    eta0 = sampling.poses(
        sampling.stream(rs.seed, "heldout_poses"),
        rs.heldout,
        problem.system.ctrl.eta_d,
        rs.pose_distance,
        rs.pose_angle,
        problem.dtype,
    )
    perturbed = rs.robust if perturbed is None else perturbed
    plants = None
    if perturbed:
        plants = sampling.perturbed_vehicles(
            sampling.stream(rs.seed, "heldout_models"),
            rs.heldout,
            problem.system.plant,
            rs.perturbation,
        )
    return eta0, plants


def coarse_problem(problem: Problem, rs: RunSettings) -> Problem:
    """The problem on the coarse fidelity (``coarse_dt``, ``coarse_horizon``)."""
    cs = problem.cs._replace(dt=rs.coarse_dt, horizon=rs.coarse_horizon, segment=1)
    return make_problem(problem.system, problem.space, cs)


class TuneResult(NamedTuple):
    """best_theta: gains with the best held-out cost.  last_theta: gains after the last step.
    history: one dict per iteration (and one for the start).  best_heldout: its held-out cost.
    iterations: iterations run in total.  stopped_early: the held-out cost plateaued.
    rollouts: training rollouts spent.  wall_s: seconds of this call.  compile_s: seconds of
    each program's compilation (name -> s)."""

    best_theta: dict
    last_theta: dict
    history: list
    best_heldout: float
    iterations: int
    stopped_early: bool
    rollouts: int
    wall_s: float
    compile_s: dict = {}


def _fingerprint(problem: Problem, rs: RunSettings, theta0) -> str:
    blob = json.dumps(
        {
            "space": dataclasses.asdict(problem.space),
            "cs": problem.cs._asdict(),
            # iterations left out: a finished run can be resumed with a larger budget
            "rs": {k: str(v) for k, v in dataclasses.asdict(rs).items() if k != "iterations"},
            "theta0": {k: np.asarray(v).tolist() for k, v in theta0.items()},
            "dtype": str(problem.dtype),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _save_checkpoint(out: Path, state: dict, x, best_x, carry, metadata) -> None:
    arrays = {"x": np.asarray(x), "best_x": np.asarray(best_x)}
    for i, leaf in enumerate(jax.tree.leaves(carry)):
        arrays[f"opt__{i:03d}"] = np.asarray(leaf)
    write_npz(
        out / CHECKPOINT_NPZ,
        state_json=np.asarray(json.dumps(state, allow_nan=True)),
        allow_nonfinite=tuple(k for k in arrays if k.startswith("opt__")),
        **arrays,
    )
    # the readable copy names the run it belongs to (the npz holds what a resume needs)
    readable = {k: v for k, v in state.items() if k != "history"}
    write_json(out / CHECKPOINT_JSON, {**readable, "metadata": metadata})


def _load_checkpoint(out: Path, x0, carry0):
    path = out / CHECKPOINT_NPZ
    if not path.is_file():
        raise ValueError(f"--resume: no {CHECKPOINT_NPZ} in {out}")
    with np.load(path) as z:
        if "x" not in z.files:
            raise ValueError(f"--resume: {path} was written by an older version; start afresh")
        state = json.loads(str(z["state_json"]))
        x = jnp.asarray(z["x"], x0.dtype)
        best = jnp.asarray(z["best_x"], x0.dtype)
        leaves0, treedef = jax.tree.flatten(carry0)
        # a host solver's NumPy leaves stay NumPy (float64 would not survive jnp unchanged)
        leaves = [
            members._xp(l0).asarray(z[f"opt__{i:03d}"], l0.dtype) for i, l0 in enumerate(leaves0)
        ]
    return state, x, best, jax.tree.unflatten(treedef, leaves)


class _Writer:
    """Checkpoint and history files written by one worker thread, in submission order, off the
    loop's critical path; :meth:`close` waits for the last write (also on an interruption)."""

    def __init__(self, out: Path | None):
        self.out = out
        self.pool = ThreadPoolExecutor(max_workers=1) if out is not None else None
        self.pending = []
        self.seconds = 0.0

    def submit(self, fn, *args) -> None:
        if self.pool is None:
            return

        def timed():
            t = time.perf_counter()
            fn(*args)
            self.seconds += time.perf_counter() - t

        self.pending = [f for f in self.pending if not f.done()]
        self.pending.append(self.pool.submit(timed))

    def close(self) -> None:
        if self.pool is None:
            return
        self.pool.shutdown(wait=True)
        for f in self.pending:
            f.result()  # re-raise a failed write


def placement(n_members: int):
    """Where a loop over programs of ``n_members`` members keeps its arrays: replicated over the
    mesh when the members are split over the devices (``sharding.use_mesh``), else None (the
    default device). Keeping every input where it was at a program's first call (see
    :func:`jit_placed`) keeps a program from compiling a second time for moved inputs."""
    if not sharding.use_mesh("auto", n_members):
        return None
    return jax.sharding.NamedSharding(sharding.batch_mesh(), jax.sharding.PartitionSpec())


def place(tree, where):
    """``tree`` put at ``where`` (a :func:`placement`; None leaves it as it is)."""
    return tree if where is None else jax.device_put(tree, where)


def strong(tree):
    """``tree`` with no weakly typed leaf: a solver's initial state as its updates return it
    (optax and evosax start some counters as Python numbers), so that the update's program
    does not compile a second time at its second call."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


def jit_placed(fn, where, compiler_options=None):
    """``jax.jit`` whose outputs are put at ``where`` (a :func:`placement`), compiled with
    XLA's ``compiler_options`` (None: its defaults)."""
    kw = {} if compiler_options is None else dict(compiler_options=compiler_options)
    return jax.jit(fn, **kw) if where is None else jax.jit(fn, out_shardings=where, **kw)


#: XLA options of the large programs (the linearisation, the baseline's member evaluation) per
#: ``compile_effort``. "fast": backend optimisation
#: level 1, which compiles it sooner and runs it a little slower; a short run, the paper's five
#: gains, is over before the slower calls add up to the compile time saved
#: (docs/tuning-race.md#compile-time).
COMPILE_OPTIONS = {"full": None, "fast": {"xla_backend_optimization_level": 1}}


#: Training batches drawn on the host and sent to the devices together, as one stack.
DRAW_BLOCK = 16


def host_parts(m: int) -> int:
    """Into how many calls ``m`` members split on a CPU host: one per device where the members
    would be split over the devices (``sharding.use_mesh``) and they divide evenly, else 1 (one
    call, its members split over the devices inside it, as on an accelerator). The parts are
    calls of one single-device program made side by side from threads (:func:`run_parts`):
    XLA:CPU runs concurrent calls of one executable in parallel, and the single-device program
    compiles faster than its ``shard_map`` form, which the SPMD partitioner has to process
    (docs/tuning-race.md#compile-time)."""
    devs = jax.local_devices()
    if devs[0].platform != "cpu" or len(devs) < 2 or m % len(devs):
        return 1
    return len(devs) if sharding.use_mesh("auto", m) else 1


def lin_parts(rs: RunSettings, n_unknowns: int) -> int:
    """:func:`host_parts` of a forward-mode linearisation's ``batch * n_unknowns`` members, each
    part whole poses; 1 for reverse mode and for L-BFGS (one program with its line search)."""
    if rs.grad_mode != "forward" or rs.optimizer == "lbfgs":
        return 1
    parts = host_parts(rs.batch * n_unknowns)
    return parts if rs.batch % parts == 0 else 1


@functools.cache
def _pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=len(jax.local_devices()))


def run_parts(fn, args) -> tuple:
    """``(fn(*args[0]), fn(*args[1]), ...)``, the calls made side by side from threads and
    waited for (:func:`host_parts`); a single call is dispatched without waiting."""
    if len(args) == 1:
        return (fn(*args[0]),)
    later = [_pool().submit(lambda a=a: jax.block_until_ready(fn(*a))) for a in args[1:]]
    return (jax.block_until_ready(fn(*args[0])), *(f.result() for f in later))


class _Stage(NamedTuple):
    """The programs of one fidelity: first iteration, problem, solver, jitted calls, and the
    number of held-out entries at the front of each drawn stack."""

    start: int
    problem: Problem
    solver: solvers.Solver
    calls: dict
    n_front: int


def _stage_calls(problem, rs, solver, unravel, where, front, parts: int = 1) -> dict:
    """The jitted calls of one fidelity.

    ``draws(block)``: a stack of member sets (leading axis: entries), drawn on the host and
    placed on the devices, the ``front`` held-out chunks first (poses with zero tangents;
    ``front`` is a function returning them as NumPy arrays, or None), then the training batches
    ``block * DRAW_BLOCK + (0 .. DRAW_BLOCK - 1)``, as the members the linearisation takes.
    ``lin(x, stack, idx, part)``: the large program, on part ``part`` of the members of entry
    ``idx`` (``parts`` equal parts, :func:`lin_parts`; one part: all of them).
    ``lin_all(x, stack, idx)``: the tuple of every part's Linearisation, the parts run side by
    side from threads (waited for; one part is dispatched without waiting).
    ``update(state, lins, fresh, fresh_next)``: the solver's, on the parts combined
    (``members.combine``): a jitted program, or for a host solver (``Solver.host``) NumPy on
    the Linearisations fetched from the devices, its next point put back there. Or, for a solver
    that is one program, ``step(state, stack, idx, fresh)``.
    """
    p = problem.space.size
    pick = lambda stack, idx: jax.tree.map(lambda a: a[idx], stack)  # noqa: E731
    front_stack = None if front is None else front()

    def draws(block: int):
        batches = [
            train_draw(problem, rs, j) for j in range(block * DRAW_BLOCK, (block + 1) * DRAW_BLOCK)
        ]
        if solver.step is None and rs.grad_mode != "reverse":
            batches = [members.tangent_members(*b, p, problem.dtype) for b in batches]
        stack = jax.tree.map(lambda *a: np.stack(a), *batches)
        if front_stack is not None:
            stack = jax.tree.map(lambda *a: np.concatenate(a), front_stack, stack)
        return place(stack, where)

    calls = {"draws": draws}
    if solver.step is not None:
        calls["step"] = jit_placed(
            lambda state, stack, idx, fresh: solver.step(state, pick(stack, idx), fresh), where
        )
        return calls
    if rs.grad_mode == "reverse":
        reverse = _reverse_gradient(problem)

        def lin(x, stack, idx, part):
            eta0, plants = pick(stack, idx)
            c, g, res = reverse(unravel(x), eta0, plants)
            z = jnp.zeros((p, p), x.dtype)
            return members.Linearisation(
                c, ravel_pytree(g)[0], z, res.cost, res.diverged, ~res.diverged
            )

    else:

        def lin(x, stack, idx, part):
            mem = pick(stack, idx)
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

    calls["lin"] = jit_placed(lin, where, COMPILE_OPTIONS[rs.compile_effort])
    ids = [place(np.int32(i), where) for i in range(parts)]

    def lin_all(x, stack, idx):
        return run_parts(calls["lin"], [(x, stack, idx, i) for i in ids])

    calls["lin_all"] = lin_all

    def update(state, lins, fresh, fresh_next):
        return solver.update(state, members.combine(lins), fresh, fresh_next)

    if solver.host:

        def host_update(state, lins, fresh, fresh_next):
            state, info, point = update(state, jax.device_get(lins), fresh, fresh_next)
            return state, info, place(point, where)

        calls["update"] = host_update
    else:
        calls["update"] = jit_placed(update, where)
    return calls


def _timed_compile(fn, *args) -> float:
    """Compile ``fn`` for ``args`` ahead of time (the jit cache keeps it); seconds taken,
    tracing included."""
    t = time.perf_counter()
    fn.lower(*args).compile()
    return time.perf_counter() - t


def _linearisation_shapes(x, m: int, p: int, where, parts: int = 1) -> tuple:
    """The shapes of the ``parts`` forward-mode :class:`members.Linearisation` of ``m`` members
    and ``p`` unknowns in all (what the solver's update takes), placed at ``where``, without
    tracing them."""
    m = m // parts
    b = m // p

    def sds(shape, dtype):
        return jax.ShapeDtypeStruct(shape, dtype, sharding=where)

    f, yes = x.dtype, jnp.bool_
    one = members.Linearisation(
        sds((), f), sds((p,), f), sds((p, p), f), sds((m,), f), sds((b,), yes), sds((b,), yes)
    )
    return (one,) * parts


class _Compiler:
    """Ahead-of-time compilation of several programs side by side: each is traced and lowered
    here (Python, one at a time), then compiled by a pool of threads while the next is traced.
    XLA releases the interpreter lock while it compiles, so the large program (the
    linearisation), submitted first, compiles while the small ones (Adam's update) are
    traced and compiled beside it, instead of at the first step
    (docs/tuning-race.md#compile-time). Seconds per program (tracing and compiling) are in
    ``seconds`` once :meth:`wait` returns."""

    def __init__(self, workers: int = 2):
        self._pool = ThreadPoolExecutor(max_workers=workers)
        self._jobs = []
        self.seconds = {}

    def submit(self, name: str, fn, *args):
        """Lower ``fn`` at ``args`` now and compile it in the pool; returns the lowering (its
        ``out_info`` gives the output shapes a later program takes)."""
        t = time.perf_counter()
        low = fn.lower(*args)
        traced = time.perf_counter() - t

        def compile_():
            t1 = time.perf_counter()
            low.compile()
            return traced + time.perf_counter() - t1

        self._jobs.append((name, self._pool.submit(compile_)))
        return low

    def wait(self) -> dict:
        for name, job in self._jobs:
            self.seconds[name] = job.result()
        self._pool.shutdown()
        return self.seconds


def tune(
    problem: Problem,
    rs: RunSettings,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[dict], None] | None = None,
    theta0: dict | None = None,
    metadata: dict | None = None,
) -> TuneResult:
    """Tune ``problem`` from ``theta0`` (default: the system's gains) with the settings ``rs``.

    out: folder for ``checkpoint.npz``/``.json`` and ``history.json``, written every
    ``eval_every`` iterations by a writer thread (atomically); None writes nothing. resume:
    continue from ``out``'s checkpoint (the result equals an uninterrupted run's). callback:
    called with each history entry once its checkpoint is queued (a test raises in it to
    simulate an interruption; the queued files are complete before the exception leaves).
    metadata: the run's metadata (:func:`auvjax.io.results.run_metadata`), recorded in
    ``history.json`` as ``{"metadata": ..., "compile_s": ..., "iterations": [...]}``.
    """
    t_start = time.perf_counter()
    out = Path(out) if out is not None else None
    theta = initial_theta(problem) if theta0 is None else theta0
    x, unravel = ravel_pytree(theta)
    n_unknowns = x.shape[0]
    fp = _fingerprint(problem, rs, theta)
    m_lin = rs.batch * n_unknowns
    parts = lin_parts(rs, n_unknowns)
    # split into parts, every program is a single-device one: its arrays stay on the default one
    where = placement(m_lin) if parts == 1 else None

    def place_(tree):
        return place(tree, where)

    one_program = rs.optimizer in ("lbfgs",) or rs.grad_mode == "reverse"
    shared = not one_program and (
        rs.heldout_program == "shared"
        or (
            rs.heldout_program == "auto"
            and math.ceil(rs.heldout / m_lin) * m_lin <= SHARED_HELDOUT_WASTE * rs.heldout
        )
    )
    sizes = [min(m_lin, rs.heldout - i) for i in range(0, rs.heldout, m_lin)]

    def front():
        """The held-out poses as chunks of primal members (zero tangents) of the linearisation
        program, stacked."""
        eta, plants = heldout_draw(problem, rs)
        chunks = []
        for i in range(0, rs.heldout, m_lin):
            sl = lambda a, i=i: a[i : i + m_lin]  # noqa: E731
            chunks.append(
                members.primal_members(
                    sl(eta), jax.tree.map(sl, plants), m_lin, n_unknowns, problem.dtype
                )
            )
        return jax.tree.map(lambda *a: np.stack(a), *chunks)

    # the programs are kept with the problem: a second run with the same settings (a resumed
    # one) compiles nothing
    key = (
        "programs",
        dataclasses.replace(rs, iterations=0, eval_every=1, patience=1, min_delta=0.0),
        jax.tree.structure(theta),
        tuple((np.shape(v), str(jnp.asarray(v).dtype)) for v in jax.tree.leaves(theta)),
        where,
        parts,
    )
    if key not in problem.cache:
        progs = []
        if rs.coarse_iterations > 0:
            pc = coarse_problem(problem, rs)
            sc = solvers.make(rs.optimizer, pc, unravel, rs)
            progs.append((pc, sc, _stage_calls(pc, rs, sc, unravel, where, None, parts), 0))
        sf = solvers.make(rs.optimizer, problem, unravel, rs)
        f = front if shared else None
        progs.append(
            (
                problem,
                sf,
                _stage_calls(problem, rs, sf, unravel, where, f, parts),
                len(sizes) * shared,
            )
        )
        problem.cache[key] = progs
    progs = problem.cache[key]
    first_full = min(rs.coarse_iterations, rs.iterations)
    stages = [_Stage(first_full, *progs[-1])]
    if first_full > 0:
        stages.insert(0, _Stage(0, *progs[0]))
    full = stages[-1]

    # the carry: the solver's state and the point the next iteration linearises at, built by
    # one program (its operations run eagerly would each compile a program of their own); a
    # host solver's state is NumPy
    host = stages[0].solver.host
    if host:
        carry = (stages[0].solver.init(np.asarray(x)), place_(x))
    else:
        carry = jit_placed(lambda x0: strong((stages[0].solver.init(x0), x0)), where)(x)
    x = place_(x)
    if resume:
        if out is None:
            raise ValueError("--resume: needs --out")
        state, x, best_x, (solver_state, pt) = _load_checkpoint(out, x, carry)
        x, best_x, pt = place_((x, best_x, pt))
        # a host solver's state stays NumPy, as _load_checkpoint gives it
        carry = (solver_state if host else place_(solver_state), pt)
        if state["fingerprint"] != fp:
            raise ValueError(
                "--resume: the checkpoint in "
                f"{out} was written with different tuning settings or starting gains"
            )
        history = state["history"]
    else:
        best_x = x
        state = dict(
            fingerprint=fp,
            iteration=0,
            rollouts=0,
            best_heldout=math.inf,
            best_iteration=0,
            bad_evals=0,
            stopped_early=False,
        )
        history = [
            dict(
                iteration=0,
                train_cost=None,
                heldout_cost=None,
                rollouts=0,
                grad_norm=None,
                skipped=False,
                values=params.values_of_flat(problem.space, theta, np.asarray(x)),
            )
        ]
    compile_s = {}

    def stage_of(i):
        return stages[-1] if i >= first_full else stages[0]

    stacks = {}

    def stack_of(st, block):
        """The drawn stack of a stage and block (the last one of each stage kept)."""
        key = (st.start, block)
        if key not in stacks:
            for k in [k for k in stacks if k[0] == st.start]:
                del stacks[k]
            stacks[key] = st.calls["draws"](block)
        return stacks[key]

    # scalars go to the devices from NumPy (a jnp scalar would first compile a conversion)
    def entry_of(st, k):
        j = k // rs.refresh_every
        return stack_of(st, j // DRAW_BLOCK), place_(np.int32(st.n_front + j % DRAW_BLOCK))

    def fresh_at(k):
        # a refreshed batch, or the first iteration of a fidelity: the solver drops what it
        # remembers of the previous batch's costs (a host solver takes it as it is)
        fresh = np.bool_(k % rs.refresh_every == 0 or k == stage_of(k).start)
        return fresh if host else place_(fresh)

    if shared:

        def heldout_cost(xx) -> float:
            stack = next((v for k, v in stacks.items() if k[0] == full.start), None)
            stack = stack_of(full, 0) if stack is None else stack
            costs = [
                [lin.costs for lin in full.calls["lin_all"](xx, stack, place_(np.int32(c)))]
                for c in range(len(sizes))
            ]
            # summed on the host: an eager sum would compile a program of its own
            costs = [np.concatenate(c) for c in jax.device_get(costs)]
            return float(
                sum(np.sum(c[:n], dtype=np.float64) for c, n in zip(costs, sizes, strict=True))
                / rs.heldout
            )

    else:
        ev = batch_evaluator(problem)
        ho_eta, ho_plants = place_(heldout_draw(problem, rs))

        def heldout_cost(xx) -> float:
            return float(np.mean(jax.device_get(ev(unravel(xx), ho_eta, ho_plants).cost)))

    # the programs compiled ahead of time, side by side (_Compiler), each compile measured
    i0 = state["iteration"]
    if i0 < rs.iterations and not state["stopped_early"]:
        comp = _Compiler()
        for st in stages:
            if st.start >= rs.iterations or (st is not full and i0 >= first_full):
                continue
            tag = "" if st.problem is problem else "coarse_"
            stack, idx = entry_of(st, max(i0, st.start))
            if "step" in st.calls:
                comp.submit(f"{tag}step", st.calls["step"], carry[0], stack, idx, fresh_at(i0))
            else:
                f0 = fresh_at(i0)
                # the linearisation first: a jitted update (Adam's) is lowered while it
                # compiles, and compiles beside it, instead of being lowered before it on the
                # way to the first step; a host solver's (LM's) compiles nothing
                part0 = place_(np.int32(0))
                comp.submit(f"{tag}linearisation", st.calls["lin"], x, stack, idx, part0)
                if rs.grad_mode == "forward" and not st.solver.host:
                    lin_shapes = _linearisation_shapes(x, m_lin, n_unknowns, where, parts)
                    comp.submit(f"{tag}update", st.calls["update"], carry[0], lin_shapes, f0, f0)
        if not shared:
            comp.submit("heldout", batch_evaluator(problem), unravel(x), ho_eta, ho_plants)
        if shared and full.start > 0:
            stack_of(full, 0)
        compile_s.update(comp.wait())

    writer = _Writer(out)
    if resume:
        # a kill can fall between the checkpoint's npz and the readable files: rewrite those from
        # the npz, so that they match it even where no iteration is left to run
        writer.submit(_write_all, out, (state, x, best_x, carry), metadata, dict(compile_s))
    bar = tqdm(
        total=rs.iterations,
        initial=state["iteration"],
        desc=f"tune {rs.optimizer}",
        unit="it",
        disable=not progress,
        dynamic_ncols=True,
    )
    # the point of the last held-out evaluation and its cost: a step that left x where it was
    # (a rejected LM step, a fresh batch's relinearisation) has the same held-out cost
    last_eval = (None, None)

    def heldout_at(xx) -> float:
        nonlocal last_eval
        x_host = np.asarray(jax.device_get(xx))
        if last_eval[0] is None or not np.array_equal(last_eval[0], x_host):
            last_eval = (x_host, float(heldout_cost(xx)))
        return last_eval[1]

    try:
        if history[0]["heldout_cost"] is None:
            h0 = heldout_at(x)
            history[0]["heldout_cost"] = h0
            history[0]["wall_s"] = time.perf_counter() - t_start
            state["best_heldout"] = h0
        while state["iteration"] < rs.iterations and not state["stopped_early"]:
            i = state["iteration"]
            end = min((i // rs.eval_every + 1) * rs.eval_every, rs.iterations)
            t0 = time.perf_counter()
            infos, xs = [], []
            for k in range(i, end):
                st = stage_of(k)
                solver_state, pt = carry
                stack, idx = entry_of(st, k)
                if "step" in st.calls:
                    solver_state, info = st.calls["step"](solver_state, stack, idx, fresh_at(k))
                else:
                    lins = st.calls["lin_all"](pt, stack, idx)
                    solver_state, info, pt = st.calls["update"](
                        solver_state, lins, fresh_at(k), fresh_at(k + 1)
                    )
                carry = (solver_state, pt)
                infos.append(info)
                xs.append(st.solver.x(solver_state))
            x = xs[-1]
            jax.block_until_ready(x)
            t1 = time.perf_counter()
            h = heldout_at(x)
            t2 = time.perf_counter()
            infos, xs_host = jax.device_get((infos, xs))
            entries = []
            for k, (info, xk) in enumerate(zip(infos, xs_host, strict=True)):
                state["rollouts"] += rs.batch * int(info["evaluations"])
                finite = not bool(info["skipped"])
                entry = dict(
                    iteration=i + k + 1,
                    train_cost=float(info["train_cost"]),
                    train_diverged=int(info["train_diverged"]),
                    heldout_cost=None,
                    rollouts=state["rollouts"],
                    grad_norm=float(info["grad_norm"]) if finite else None,
                    skipped=not finite,
                    values=params.values_of_flat(problem.space, theta, xk),
                )
                for key in ("mu", "accepted", "scale", "trial_cost", "gain"):
                    if key in info:
                        entry[key] = np.asarray(info[key]).item()
                entries.append(entry)
            last = entries[-1]
            last["heldout_cost"] = h
            if h < state["best_heldout"] * (1.0 - rs.min_delta):
                state.update(best_heldout=h, best_iteration=last["iteration"], bad_evals=0)
                best_x = x
            else:
                state["bad_evals"] += 1
                if state["bad_evals"] >= rs.patience:
                    state["stopped_early"] = True
            state["iteration"] = end
            t3 = time.perf_counter()
            n_it = end - i
            split = dict(
                compute_s=(t1 - t0) / n_it, heldout_s=(t2 - t1) / n_it, host_s=(t3 - t2) / n_it
            )
            for entry in entries:
                entry["split"] = split
                entry["wall_s"] = t3 - t_start
            history.extend(entries)
            snapshot = (dict(state, history=list(history)), x, best_x, carry)
            writer.submit(_write_all, out, snapshot, metadata, dict(compile_s))
            bar.set_postfix_str(
                f"cost={last['train_cost']:.4g} held={h:.4g} best={state['best_heldout']:.4g}"
            )
            bar.update(n_it)
            if callback is not None:
                for entry in entries:
                    callback(entry)
    finally:
        bar.close()
        writer.close()
    return TuneResult(
        unravel(best_x),
        unravel(x),
        history,
        float(state["best_heldout"]),
        int(state["iteration"]),
        bool(state["stopped_early"]),
        int(state["rollouts"]),
        time.perf_counter() - t_start,
        dict(compile_s),
    )


def _write_all(out, snapshot, metadata, compile_s) -> None:
    state, x, best_x, carry = snapshot
    _save_checkpoint(out, state, x, best_x, carry, metadata)
    write_json(
        out / HISTORY_JSON,
        {"metadata": metadata, "compile_s": compile_s, "iterations": state["history"]},
    )
