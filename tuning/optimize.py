"""Gradient-based tuning: per-member gradients (reverse or forward mode), optax, early stopping,
checkpoints and exact resume.

Gradients are taken per batch member and averaged, rather than as the gradient of the batch mean:
a member whose state blew up (a NaN inside its scan) would otherwise turn the whole batch's
gradient into NaN, because a zero cotangent times a non-finite partial derivative is NaN. Its
gradient is set to zero instead (its cost is the constant ``divergence_cost``); the cost is the
same, and reverse mode costs the same, since the gradient of a sum is the sum of the gradients.

The optimiser is ``optax.apply_if_finite(chain(clip_by_global_norm, adam))``: an update whose
gradient is still non-finite is skipped. Training poses are drawn afresh every iteration from a
seeded stream folded with the iteration number; the held-out poses are a separate, fixed draw.
The returned gains are those with the best held-out cost; the run stops when the held-out cost has
not improved by a relative ``min_delta`` for ``patience`` evaluations.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from auvjax import sharding
from auvjax.closed_loop import System
from auvjax.io.results import write_json, write_npz
from tuning import cost as cost_mod, params, sampling
from tuning.cost import CostSettings

CHECKPOINT_NPZ = "checkpoint.npz"
CHECKPOINT_JSON = "checkpoint.json"
HISTORY_JSON = "history.json"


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
        cost_mod.cost_monitor(eta_d, system.model, cs),
        cost_mod.settle_monitor(eta_d, cs),
    )


def initial_theta(problem: Problem) -> dict[str, jax.Array]:
    """theta of the system's present gains (the paper's, for the paper scenario)."""
    vals = params.current_values(problem.space, problem.system)
    return params.encode(problem.space, vals, problem.dtype)


def _member_fn(problem: Problem, checkpoint: bool):
    def f(theta, eta0, plant):
        sys = params.apply(problem.space, theta, problem.system)
        if plant is not None:
            sys = dataclasses.replace(sys, plant=plant)
        res = cost_mod.member(
            sys, eta0, problem.cs, problem.cost_mon, problem.settle_mon, checkpoint
        )
        return res.cost, res

    return f


def batch_evaluator(problem: Problem) -> Callable:
    """jitted ``(theta, eta0 (B,6), plants or None) -> MemberResult`` with a leading B axis.

    ``plants``: None (every member uses the nominal plant) or a Vehicle with a leading B axis.
    Built once per problem (jit caches by function, so a rebuilt one would recompile)."""
    if "eval" not in problem.cache:
        f = _member_fn(problem, checkpoint=False)
        per_member = jax.vmap(lambda th, e, p: f(th, e, p)[1], in_axes=(None, 0, 0))
        problem.cache["eval"] = jax.jit(
            lambda th, e, p: sharding.map_members(lambda t, m: per_member(t, *m), th, (e, p))
        )
    return problem.cache["eval"]


def _finite_tree(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]))


def batch_gradient(problem: Problem, mode: str = "reverse") -> Callable:
    """jitted ``(theta, eta0 (B,6), plants or None) -> (mean cost, gradient dict, MemberResult)``.

    mode "reverse": ``jax.value_and_grad`` through the checkpointed scan. mode "forward":
    ``jax.jacfwd`` (one tangent per scalar unknown; cheap for a handful of gains). Members that
    diverged, or whose gradient is not finite, contribute a zero gradient. Built once per problem
    and mode.
    """
    key = f"grad_{mode}"
    if key not in problem.cache:
        problem.cache[key] = _batch_gradient(problem, mode)
    return problem.cache[key]


def _batch_gradient(problem: Problem, mode: str) -> Callable:
    f = _member_fn(problem, checkpoint=mode == "reverse")
    if mode == "reverse":
        one = jax.value_and_grad(f, has_aux=True)

        def per_member(th, e, p):
            (_, res), g = one(th, e, p)
            return res, g

    elif mode == "forward":
        one = jax.jacfwd(f, has_aux=True)

        def per_member(th, e, p):
            g, res = one(th, e, p)
            return res, g

    else:
        raise ValueError(f"tuning.grad_mode: expected 'reverse' or 'forward', got {mode!r}")

    members = jax.vmap(per_member, in_axes=(None, 0, 0))

    def run(theta, eta0, plants):
        # members split over the devices (each computes its own members' gradients)
        res, grads = sharding.map_members(lambda th, m: members(th, *m), theta, (eta0, plants))
        ok = jax.vmap(_finite_tree)(grads) & ~res.diverged
        grads = jax.tree.map(
            lambda g: jnp.where(ok.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0), grads
        )
        mean = lambda x: jnp.mean(x, axis=0)  # noqa: E731
        return jnp.mean(res.cost), jax.tree.map(mean, grads), res

    return jax.jit(run)


#: Global L2 norm of a pytree (``optax.tree.norm`` in recent optax, ``global_norm`` before).
_norm = getattr(getattr(optax, "tree", None), "norm", None) or optax.global_norm


def make_optimizer(learning_rate: float, clip_norm: float) -> optax.GradientTransformation:
    """Adam after global-norm clipping; a step with a non-finite gradient is skipped."""
    return optax.apply_if_finite(
        optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate)),
        max_consecutive_errors=5,
    )


@dataclasses.dataclass(frozen=True)
class RunSettings:
    """Optimiser settings (from the ``[tuning]`` section)."""

    seed: int = 0
    iterations: int = 100
    batch: int = 32
    heldout: int = 64
    learning_rate: float = 0.2
    clip_norm: float = 1.0
    grad_mode: str = "forward"
    eval_every: int = 2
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
        learning_rate=float(section["learning_rate"]),
        clip_norm=float(section["clip_norm"]),
        grad_mode=section["grad_mode"],
        eval_every=int(section["eval_every"]),
        patience=int(section["patience"]),
        min_delta=float(section["min_delta"]),
        pose_distance=tuple(float(v) for v in section["pose_distance"]),
        pose_angle=float(section["pose_angle"]),
        robust=bool(section["robust"]),
        perturbation=sampling.perturbation_from_config(section),
    )


def train_draw(problem: Problem, rs: RunSettings, iteration: int, n: int | None = None):
    """Training poses (n, 6) and plants (or None) of one iteration, from the seeded stream."""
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
    fixed held-out perturbed plants; a separate draw from the training stream."""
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


class TuneResult(NamedTuple):
    """best_theta: gains with the best held-out cost.  last_theta: gains after the last step.
    history: one dict per iteration (and one for the start).  best_heldout: its held-out cost.
    iterations: iterations run in total.  stopped_early: the held-out cost plateaued.
    rollouts: training rollouts spent.  wall_s: seconds of this call."""

    best_theta: dict
    last_theta: dict
    history: list
    best_heldout: float
    iterations: int
    stopped_early: bool
    rollouts: int
    wall_s: float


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


def _values(problem: Problem, theta) -> dict:
    return {k: np.asarray(v).tolist() for k, v in params.decode(problem.space, theta).items()}


def _save_checkpoint(
    out: Path, state: dict, theta, best_theta, opt_state, metadata: dict | None
) -> None:
    arrays = {f"theta__{k}": np.asarray(v) for k, v in theta.items()}
    arrays.update({f"best__{k}": np.asarray(v) for k, v in best_theta.items()})
    for i, leaf in enumerate(jax.tree.leaves(opt_state)):
        arrays[f"opt__{i:03d}"] = np.asarray(leaf)
    meta = json.dumps(state, allow_nan=True)
    write_npz(
        out / CHECKPOINT_NPZ,
        state_json=np.asarray(meta),
        allow_nonfinite=tuple(k for k in arrays if k.startswith("opt__")),
        **arrays,
    )
    # the readable copy names the run it belongs to (the npz holds what a resume needs)
    readable = {k: v for k, v in state.items() if k != "history"}
    write_json(out / CHECKPOINT_JSON, {**readable, "metadata": metadata})


def _load_checkpoint(out: Path, theta0, opt_state0):
    path = out / CHECKPOINT_NPZ
    if not path.is_file():
        raise ValueError(f"--resume: no {CHECKPOINT_NPZ} in {out}")
    with np.load(path) as z:
        state = json.loads(str(z["state_json"]))
        theta = {k: jnp.asarray(z[f"theta__{k}"], v.dtype) for k, v in theta0.items()}
        best = {k: jnp.asarray(z[f"best__{k}"], v.dtype) for k, v in theta0.items()}
        leaves0, treedef = jax.tree.flatten(opt_state0)
        leaves = [jnp.asarray(z[f"opt__{i:03d}"], l0.dtype) for i, l0 in enumerate(leaves0)]
    return state, theta, best, jax.tree.unflatten(treedef, leaves)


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

    out: folder for ``checkpoint.npz``/``.json`` (after every iteration, atomically) and
    ``history.json``; None writes nothing. resume: continue from ``out``'s checkpoint (the result
    equals an uninterrupted run's: poses depend on the iteration only, and the optimiser state is
    restored bit for bit). callback: called with each history entry after the checkpoint is
    written (a test raises in it to simulate an interruption). metadata: the run's metadata
    (:func:`auvjax.io.results.run_metadata`), recorded in ``history.json`` as
    ``{"metadata": ..., "iterations": [...]}``.
    """
    t_start = time.perf_counter()
    out = Path(out) if out is not None else None
    theta = initial_theta(problem) if theta0 is None else theta0
    opt = make_optimizer(rs.learning_rate, rs.clip_norm)
    opt_state = opt.init(theta)
    grad_fn = batch_gradient(problem, rs.grad_mode)
    eval_fn = batch_evaluator(problem)
    ho_eta, ho_plants = heldout_draw(problem, rs)
    fp = _fingerprint(problem, rs, theta)

    def heldout_cost(th) -> float:
        return float(jnp.mean(eval_fn(th, ho_eta, ho_plants).cost))

    if resume:
        if out is None:
            raise ValueError("--resume: needs --out")
        state, theta, best_theta, opt_state = _load_checkpoint(out, theta, opt_state)
        if state["fingerprint"] != fp:
            raise ValueError(
                "--resume: the checkpoint in "
                f"{out} was written with different tuning settings or starting gains"
            )
        history = state["history"]
    else:
        h0 = heldout_cost(theta)
        best_theta = theta
        state = dict(
            fingerprint=fp,
            iteration=0,
            rollouts=0,
            best_heldout=h0,
            best_iteration=0,
            bad_evals=0,
            stopped_early=False,
        )
        history = [
            dict(
                iteration=0,
                train_cost=None,
                heldout_cost=h0,
                rollouts=0,
                grad_norm=None,
                skipped=False,
                values=_values(problem, theta),
                wall_s=time.perf_counter() - t_start,
            )
        ]
    bar = tqdm(
        total=rs.iterations,
        initial=state["iteration"],
        desc="tune",
        unit="it",
        disable=not progress,
        dynamic_ncols=True,
    )
    while state["iteration"] < rs.iterations and not state["stopped_early"]:
        i = state["iteration"]
        eta0, plants = train_draw(problem, rs, i)
        mean_cost, grads, res = grad_fn(theta, eta0, plants)
        updates, new_opt_state = opt.update(grads, opt_state, theta)
        theta = optax.apply_updates(theta, updates)
        finite = bool(_finite_tree(grads))
        opt_state = new_opt_state
        state["iteration"] = i + 1
        state["rollouts"] += rs.batch
        entry = dict(
            iteration=i + 1,
            train_cost=float(mean_cost),
            train_diverged=int(jnp.sum(res.diverged)),
            heldout_cost=None,
            rollouts=state["rollouts"],
            grad_norm=float(_norm(grads)) if finite else None,
            skipped=not finite,
            values=_values(problem, theta),
        )
        if (i + 1) % rs.eval_every == 0 or i + 1 == rs.iterations:
            h = heldout_cost(theta)
            entry["heldout_cost"] = h
            if h < state["best_heldout"] * (1.0 - rs.min_delta):
                state.update(best_heldout=h, best_iteration=i + 1, bad_evals=0)
                best_theta = theta
            else:
                state["bad_evals"] += 1
                if state["bad_evals"] >= rs.patience:
                    state["stopped_early"] = True
        entry["wall_s"] = time.perf_counter() - t_start
        history.append(entry)
        state["history"] = history
        if out is not None:
            _save_checkpoint(out, state, theta, best_theta, opt_state, metadata)
            write_json(out / HISTORY_JSON, {"metadata": metadata, "iterations": history})
        held = state["best_heldout"]
        bar.set_postfix_str(
            f"cost={entry['train_cost']:.4g} best_held={held:.4g} "
            f"{params.describe(problem.space, theta)}"
        )
        bar.update(1)
        if callback is not None:
            callback(entry)
    bar.close()
    state["history"] = history
    if out is not None:
        write_json(out / HISTORY_JSON, {"metadata": metadata, "iterations": history})
    return TuneResult(
        best_theta,
        theta,
        history,
        float(state["best_heldout"]),
        int(state["iteration"]),
        bool(state["stopped_early"]),
        int(state["rollouts"]),
        time.perf_counter() - t_start,
    )
