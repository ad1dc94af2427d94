"""A tuning problem: the closed loop, what is tuned, the cost; its seeded draws, its evaluation
programs (a typed value, built once with the problem) and where its arrays live.

Every method of ``tuning.methods`` and the report evaluate through these programs, so a problem
compiles each of them once however many methods run on it.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from auvjax import config as scenario, sharding
from auvjax.closed_loop import System
from auvjax.io import traced
from tuning import cost as cost_mod, members, params, sampling
from tuning.config import Tuning
from tuning.cost import CostSettings

#: XLA options of the large programs (the linearisation, the searches' member evaluation) per
#: ``tuning.compile_effort``. "fast": backend optimisation level 1, which compiles sooner and
#: runs a little slower; a short run is over before the slower calls add up to the compile
#: time saved (docs/tuning-race.md#compile-time).
COMPILE_OPTIONS = {"full": None, "fast": {"xla_backend_optimization_level": 1}}
#: The packages whose code the tuning programs run: part of the key of a program kept between
#: runs (auvjax.io.traced), so that an edit to either builds it anew.
CODE = ("auvjax", "tuning")


@dataclasses.dataclass(frozen=True)
class Problem:
    """One tuning problem: the nominal closed loop (its gains are the starting point), what is
    tuned, the cost settings and the cost's monitors; ``programs`` its evaluation programs.
    Build with :func:`make_problem`."""

    system: System
    space: params.Space
    cs: CostSettings
    cost_mon: Any
    settle_mon: Any
    programs: Programs = dataclasses.field(compare=False, repr=False, default=None)

    @property
    def dtype(self):
        """Float dtype of the problem's system (float32 or float64)."""
        return self.system.ctrl.eta_d.dtype


def make_problem(system: System, space: params.Space, cs: CostSettings) -> Problem:
    """Problem with its monitors (static arguments of its programs: rebuilding them would
    recompile) and its programs built once."""
    eta_d = system.ctrl.eta_d
    pr = Problem(
        system,
        space,
        cs,
        cost_mod.cost_monitor(eta_d, system.model, cs, thrusters_of(system)),
        cost_mod.settle_monitor(eta_d, cs),
    )
    object.__setattr__(pr, "programs", Programs.of(pr))
    return pr


def from_config(cfg: scenario.Config, dtype) -> tuple[Problem, Tuning]:
    """The tuning problem of a scenario config (its ``[tuning]`` table, ``cfg.tuning``) in
    ``dtype``, and that table; the cost's settling tolerances are ``[settle]``'s, an adaptive
    integrator's tolerances ``[sim]``'s."""
    settings = cfg.tuning
    system = scenario.build_system(cfg, dtype)
    cs = cost_mod.settings_of(settings.cost, cfg.settle, cfg.sim)
    return make_problem(system, params.space_of(settings, cfg["schedule"]), cs), settings


def thrusters_of(system: System):
    """The closed loop's thruster layout, or None (the effort "thrust" of the cost charges it)."""
    return None if system.actuator is None else system.actuator.thrusters


def initial_theta(problem: Problem) -> dict[str, jax.Array]:
    """theta of the system's present gains (the paper's, for the paper scenario)."""
    vals = params.current_values(problem.space, problem.system)
    return params.encode(problem.space, vals, problem.dtype)


def coarse_problem(problem: Problem, settings: Tuning) -> Problem:
    """The problem on the coarse fidelity (``[tuning.coarse]``'s dt and t_final)."""
    c = settings.coarse
    return make_problem(
        problem.system, problem.space, problem.cs._replace(dt=c.dt, t_final=c.t_final, segment=1)
    )


# ---- draws ---------------------------------------------------------------------------------------


def train_draw(problem: Problem, settings: Tuning, iteration: int, n: int | None = None):
    """Training poses (n, 6) and plants (or None) of one draw of the seeded stream, NumPy arrays
    drawn on the host (``tuning.sampling``); n defaults to ``settings.batch``."""
    n = settings.batch if n is None else n
    seed, eta_d = settings.seed, problem.system.ctrl.eta_d
    rng = sampling.iteration_key(seed, "train_poses", iteration)
    eta0 = sampling.poses(rng, n, eta_d, settings.poses, problem.dtype)
    plants = None
    if settings.robust:
        rng = sampling.iteration_key(seed, "train_models", iteration)
        plants = sampling.perturbed_vehicles(rng, n, problem.system.plant, settings.perturb)
    return eta0, plants


def heldout_draw(problem: Problem, settings: Tuning, perturbed: bool | None = None):
    """The fixed held-out poses (heldout, 6) and, for robust runs (or ``perturbed=True``), the
    fixed held-out perturbed plants; a draw apart from the training stream (NumPy arrays)."""
    seed, n = settings.seed, settings.heldout
    rng = sampling.stream(seed, "heldout_poses")
    eta0 = sampling.poses(rng, n, problem.system.ctrl.eta_d, settings.poses, problem.dtype)
    plants = None
    if settings.robust if perturbed is None else perturbed:
        rng = sampling.stream(seed, "heldout_models")
        plants = sampling.perturbed_vehicles(rng, n, problem.system.plant, settings.perturb)
    return eta0, plants


# ---- where the arrays live -----------------------------------------------------------------------


def placement(n_members: int):
    """Where a loop over programs of ``n_members`` members keeps its arrays: replicated over the
    mesh when the members are split over the devices (``sharding.use_mesh``), else None (the
    default device). Keeping every input where it was at a program's first call keeps a program
    from compiling a second time for moved inputs."""
    if not sharding.use_mesh("auto", n_members):
        return None
    return jax.sharding.NamedSharding(sharding.batch_mesh(), jax.sharding.PartitionSpec())


def place(tree, where):
    """``tree`` put at ``where`` (a :func:`placement`; None leaves it as it is)."""
    return tree if where is None else jax.device_put(tree, where)


def strong(tree):
    """``tree`` with no weakly typed leaf: a method's initial state as its updates return it
    (optax and evosax start some counters as Python numbers), so that the update's program does
    not compile a second time at its second call."""
    return jax.tree.map(lambda a: jnp.asarray(a, dtype=jnp.asarray(a).dtype), tree)


def _jit_options(where, compiler_options) -> dict:
    kw = {} if compiler_options is None else dict(compiler_options=compiler_options)
    return kw if where is None else dict(kw, out_shardings=where)


def jit_placed(fn, where, compiler_options=None):
    """``jax.jit`` whose outputs are put at ``where`` (a :func:`placement`), compiled with XLA's
    ``compiler_options`` (None: its defaults)."""
    return jax.jit(fn, **_jit_options(where, compiler_options))


def jit_kept(problem: Problem, name: str, fn, identity=(), where=None, compiler_options=None):
    """:func:`jit_placed` of a program of ``problem``, its traced form kept between runs
    (``auvjax.io.traced``) under a key of the problem's system, space and cost settings,
    ``identity`` (whatever else ``fn`` is built from) and the code of :data:`CODE`."""
    key = (problem.system, problem.space, problem.cs, identity)
    kw = _jit_options(where, compiler_options)
    return traced.jit(fn, name=name, identity=key, packages=CODE, **kw)


def host_parts(m: int) -> int:
    """Into how many calls ``m`` members split on a CPU host: one per device where the members
    would be split over the devices (``sharding.use_mesh``) and they divide evenly, else 1 (one
    call, its members split over the devices inside it, as on an accelerator). The parts are
    calls of one single-device program made side by side from threads (:func:`run_parts`):
    XLA:CPU runs concurrent calls of one executable in parallel, and the single-device program
    compiles faster than its ``shard_map`` form (docs/tuning-race.md#compile-time)."""
    devs = jax.local_devices()
    if devs[0].platform != "cpu" or len(devs) < 2 or m % len(devs):
        return 1
    return len(devs) if sharding.use_mesh("auto", m) else 1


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


# ---- the problem's programs ----------------------------------------------------------------------


def _finite_tree(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


class Programs(NamedTuple):
    """The problem's jitted evaluation programs (each compiles at its first call, once):

    evaluate: ``(theta, eta0 (B, 6), plants or None) -> MemberResult`` with one gain set for all
    members (held-out sets, reports).  members: ``{(in_parts, effort): program}``, every member
    with its own gains ``(theta_m (leading M axis), eta0 (M, 6), plants) -> MemberResult``
    (candidates of a search), compiled with ``COMPILE_OPTIONS[effort]``: one program with the
    members split over the devices inside it (``in_parts`` False) or the program of one part on
    one device (True, :func:`host_parts`).  gradient: ``{mode: program}``, ``(theta, eta0,
    plants) -> (mean cost, gradient dict, MemberResult)``, forward (one ``jax.jvp`` over B * P
    tangent members) or reverse (``jax.value_and_grad`` through the checkpointed scan, per
    member); a member that diverged, or whose gradient is not finite, contributes zero."""

    evaluate: Callable
    members: dict
    gradient: dict

    @classmethod
    def of(cls, problem: Problem) -> Programs:
        def evaluate(th, e, p):
            return members.evaluate(problem, members.broadcast(th, e.shape[0]), e, p)

        def split(th, e, p):
            return members.evaluate(problem, th, e, p)

        def part(th, e, p):
            return members.results(problem, th, e, p)

        member_programs = {
            (in_parts, effort): jit_kept(
                problem, "members", part if in_parts else split, in_parts, None, opts
            )
            for in_parts in (False, True)
            for effort, opts in COMPILE_OPTIONS.items()
        }
        gradient = {
            mode: jit_kept(problem, f"gradient_{mode}", make(problem))
            for mode, make in (("forward", _forward_gradient), ("reverse", _reverse_gradient))
        }
        return cls(jit_kept(problem, "evaluate", evaluate), member_programs, gradient)


def _forward_gradient(problem: Problem) -> Callable:
    def run(theta, eta0, plants):
        x, unravel = ravel_pytree(theta)
        mem = members.tangent_members(eta0, plants, x.shape[0], x.dtype)
        lin = members.linearise(problem, x, unravel, *mem)
        res = members.results(problem, members.broadcast(theta, eta0.shape[0]), eta0, plants)
        return lin.cost, unravel(lin.grad), res

    return run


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

    return run
