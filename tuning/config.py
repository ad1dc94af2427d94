"""The ``[tuning]`` section (docs/tuning.md): one frozen dataclass with its nested tables, the
presets, and the keys earlier versions wrote.

:class:`Tuning` is what every tuning function takes: ``Tuning()`` is the ``[tuning]`` table of
``auvjax config show``, and ``tuning.settings(...)`` (:func:`settings`) the same table with some
keys set (nested tables or dotted keys: ``settings({"minmax.every": 5})``), checked as the CLI
checks ``--set tuning.minmax.every=5``. Every error names the key's dotted path.

Why the defaults are what they are is written out on the docs' tuning page (docs/tuning.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from auvjax import config as scenario, schedules
from auvjax.config import schema
from auvjax.config.schema import (
    Invalid,
    Rename,
    at_least,
    below,
    distinct,
    flag,
    integer,
    interval,
    names,
    nonneg,
    number,
    one_of,
    positive,
    sub,
    table,
    text,
    vector,
)
from auvjax.config.sections import Poses as ScenarioPoses
from auvjax.integrators import METHODS
from auvjax.rollouts import GRAD_MODES

#: Parameters that can be tuned, in the order they are reported.
TUNABLE = ("k_d", "k_v", "lam", "delta", "alpha", "k_filt", "k1", "k2", "gamma")
#: Parameters that may be tuned per axis (the others are scalars by definition, docs/model.md);
#: per axis, ``gamma`` (the adaptation gains of ``controller.compensation = "adaptive"``) has
#: one value per restoring parameter (4), the others one per axis (6).
PER_AXIS_OK = ("k_d", "k_v", "lam", "delta", "k_filt", "gamma")
#: Parameters that may be tuned as gain schedules (``auvjax.schedules``; docs/schedules.md).
SCHEDULABLE = schedules.SCHEDULED
#: The gradient methods (``tuning.methods.gradient``), min-max (``tuning.methods.minmax``) and
#: the gradient-free searches (``tuning.methods.search``): every one a value of one shape.
GRADIENT_METHODS = ("lm", "lbfgs", "adam")
SEARCH_METHODS = ("cmaes", "pycma", "random")
OPTIMIZERS = (*GRADIENT_METHODS, "minmax", *SEARCH_METHODS)
BASELINES = (*SEARCH_METHODS, "none")
#: What the cost's effort term charges (``tuning.cost``).
EFFORTS = ("torque", "thrust")
#: Ways of evaluating the held-out cost (``tuning.methods.gradient``).
HELDOUT_PROGRAMS = ("auto", "shared", "primal")
COMPILE_EFFORTS = ("fast", "full")
#: The min-max gains' objectives (``tuning.methods.minmax.objective_weights``).
MINMAX_OBJECTIVES = ("mean", "cvar", "softmax")


@table("The cost and the simulation inside it (tuning.cost).")
class Cost:
    t_final: float = number(25.0, "simulated time of each cost rollout, s", positive)
    dt: float = number(0.05, "integration step of the cost rollouts, s", positive)
    method: str = text("rk4", "integrator of the cost rollouts (as sim.method)", one_of(METHODS))
    segment: int = integer(
        25,
        "steps per checkpointed segment of reverse-mode gradients (divides t_final/dt)",
        at_least(1),
    )
    w_error: float = number(
        1.0, "weight of the convergence term (2/T^2) int t |eb/error_scale|^2 dt", nonneg
    )
    w_torque: float = number(
        1.0, "weight of the effort term (1/T) int |(tau - g)/torque_scale|^2 dt", nonneg
    )
    error_scale: tuple = vector(
        (1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
        "pose-error scales [m, m, m, rad, rad, rad]",
        schema.length(6),
        positive,
    )
    torque_scale: tuple = vector(
        (1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0),
        "effort scales [N, N, N, N m, N m, N m]",
        schema.length(6),
        positive,
    )
    divergence_cost: float = number(
        100.0, "cost of a rollout that diverged (its gradient counts as zero)", positive
    )
    w_divergence: float = number(
        0.0,
        "weight of the smooth penalty (1/T) int (theta/theta_lim)^8 dt on the pitch's approach "
        "to the divergence limit, which the gradient sees before a rollout diverges (0: off)",
        nonneg,
    )
    effort: str = text(
        "torque",
        "torque (tau - g over torque_scale) | thrust (the thrusters' B^+ tau over their limits, "
        "plus the saturation term; needs actuators.thrusters)",
        one_of(EFFORTS),
    )
    w_saturation: float = number(
        0.0, "weight of the saturation term (1/T) int sum (f/f_lim)^8 dt (effort thrust)", nonneg
    )

    @property
    def n_steps(self) -> int:
        """Integration steps of a cost rollout, t_final / dt."""
        return schema.whole_steps(self.t_final, self.dt, "t_final", "dt")

    def check(self):
        if self.n_steps % self.segment:
            raise Invalid(
                "segment", f"must divide the number of steps ({self.n_steps} = t_final / dt)"
            )
        if self.w_error == 0 and self.w_torque == 0:
            raise Invalid(
                "w_error", "w_error and w_torque are both zero: the cost would be constant"
            )


#: The tuning's pose set: the scenario's ``[poses]`` keys with the tuning's defaults.
Poses = schema.derived(
    ScenarioPoses,
    "Training and held-out starts of the tuning, drawn as [poses] says (kind shell: the distance "
    "uniform in [lo, hi], each angle the target's +- angle).",
    distance=(1.0, 8.0),
    angle=0.3,
    kind="shell",
)


def _box(value: Any) -> None:
    interval(value)
    if value[0] <= 0:
        raise ValueError(f"bounds must be positive (gains are positive), got {list(value)!r}")
    if not value[1] > value[0]:
        raise ValueError(f"hi must exceed lo, got {list(value)!r}")


def _bound(lo: float, hi: float, name: str) -> Any:
    return vector((lo, hi), f"[lo, hi] of {name}, 0 < lo < hi", _box)


@table(
    "Box of each tunable parameter, [lo, hi] with 0 < lo < hi: the parametrisation never leaves it."
)
class Bounds:
    k_d: tuple = _bound(10.0, 3000.0, "k_d")
    k_v: tuple = _bound(10.0, 3000.0, "k_v")
    lam: tuple = _bound(0.05, 5.0, "lam")
    delta: tuple = _bound(0.05, 5.0, "delta")
    alpha: tuple = _bound(0.02, 5.0, "alpha")
    k_filt: tuple = _bound(0.05, 5.0, "k_filt")
    k1: tuple = _bound(0.5, 200.0, "k1")
    k2: tuple = _bound(0.5, 200.0, "k2")
    gamma: tuple = _bound(10.0, 20000.0, "gamma")


def _spread(default: float, what: str) -> Any:
    return number(
        default,
        f"relative spread of {what} (each plant's factor uniform in [1 - x, 1 + x])",
        nonneg,
        below(0.9, " (a relative spread)"),
    )


@table(
    "Perturbed plants of robust tuning and of the worst case's plant search: the factors of "
    "auvjax.mismatch.perturb (the controller's model stays nominal)."
)
class Perturb:
    mass: float = _spread(0.02, "the mass and inertia together")
    added_mass: float = _spread(0.2, "the added mass")
    damping: float = _spread(0.3, "the linear and quadratic damping together")
    volume: float = _spread(0.02, "the displaced volume (buoyancy)")


@table("Adam (optax, after global-norm clipping): the adam method and min-max's gains steps.")
class Adam:
    learning_rate: float = number(0.2, "Adam's step size", positive)
    clip_norm: float = number(1.0, "Adam's global-norm clip of the gradient", positive)
    decay_to: float = number(
        1.0,
        "Adam's final step size as a fraction of learning_rate, reached by a cosine decay over "
        "tuning.iterations (1: constant)",
        positive,
    )


@table("L-BFGS (optax, zoom line search).")
class Lbfgs:
    memory: int = integer(10, "curvature pairs L-BFGS keeps", at_least(1))


@table("Levenberg-Marquardt on the residuals.")
class Lm:
    damping: float = number(1e-3, "initial damping mu (relative to the curvature)", positive)


@table("Multi-fidelity: the first iterations of a gradient method on a coarse problem.")
class Coarse:
    iterations: int = integer(0, "first steps on the coarse problem (0: off)", at_least(0))
    dt: float = number(0.1, "integration step of the coarse problem, s", positive)
    t_final: float = number(25.0, "simulated time of the coarse problem, s", positive)

    def check(self):
        schema.whole_steps(self.t_final, self.dt, "t_final", "dt")


@table("The gradient-free baseline that auvjax tune runs after the tuning, for comparison.")
class Baseline:
    method: str = text("none", "cmaes (evosax, jitted) | pycma | random | none", one_of(BASELINES))
    rollouts: int = integer(
        3200, "training rollouts of the baseline (0: as many as the tuning run)", at_least(0)
    )
    batch: int = integer(8, "poses per candidate evaluation", at_least(1))
    sigma: float = number(
        0.5, "initial standard deviation of the search in the unconstrained parameters", positive
    )
    eval_every: int = integer(1, "held-out evaluation every n generations", at_least(1))


@table(
    "Min-max tuning (optimizer minmax): Adam steps on the gains against an adversarial pool of "
    "starts that a worst-case ascent refreshes (tuning.methods.minmax)."
)
class Minmax:
    every: int = integer(5, "refresh the adversarial pool every n steps", at_least(1))
    pool: int = integer(16, "starts in the adversarial pool", at_least(1))
    steps: int = integer(8, "projected ascent steps of the pool per refresh", at_least(1))
    lr: float = number(
        0.2, "Adam step of the pool's ascent, in unit coordinates of the pose set", positive
    )
    objective: str = text(
        "cvar",
        "the gains' objective: mean (mean cost over pool and fresh batch) | cvar (mean of the "
        "pool's worst q fraction) | softmax (smooth maximum over the pool at temperature); cvar "
        "and softmax add the fresh batch's mean at weight w_average",
        one_of(MINMAX_OBJECTIVES),
    )
    q: float = number(
        0.25,
        "cvar: the fraction of the pool (kept starts included) whose costliest members are "
        "averaged, in (0, 1]",
        positive,
    )
    temperature: float = number(
        0.05,
        "softmax: temperature relative to the pool's mean cost (a member this fraction of it "
        "above another weighs e times as much)",
        positive,
    )
    w_average: float = number(
        0.35,
        "cvar, softmax: weight of the fresh batch's mean cost, in [0, 1) (the pool's term weighs "
        "1 minus it)",
        nonneg,
        below(1.0),
    )
    keep: int = integer(
        0,
        "starts kept from the pool's past positions (the costliest under the current gains at "
        "each refresh) that join the pool in each gains step, at most pool",
        at_least(0),
    )
    warmup: int = integer(
        0,
        "first steps on the fresh batch alone (nominal tuning), before the pool's first refresh; "
        "below iterations",
        at_least(0),
    )

    def check(self):
        if self.q > 1:
            raise Invalid("q", f"a fraction of the pool must be in (0, 1], got {self.q!r}")
        if self.keep > self.pool:
            raise Invalid("keep", f"at most pool = {self.pool}, got {self.keep!r}")


@table(
    "The worst case's disturbance over time (auvjax worst --disturbance, docs/worst-case.md"
    "#disturbances-over-time): an NED current and a body force and moment, piecewise linear "
    "between knots knot_dt apart over the horizon, each knot in the box +- the bounds."
)
class WorstDisturbance:
    knot_dt: float = number(
        1.25,
        "time between the disturbance's knots, s (at least tuning.cost.dt; the knots cover "
        "tuning.cost.t_final)",
        positive,
    )
    current: tuple = vector(
        (0.2, 0.2, 0.1),
        "bound of each knot's NED current [N, E, D], m/s (each in [-x, x])",
        schema.length(3),
        nonneg,
    )
    wrench: tuple = vector(
        (100.0, 100.0, 100.0, 10.0, 10.0, 10.0),
        "bound of each knot's body force and moment [X, Y, Z, K, M, N], N and N m (each in "
        "[-x, x]; the defaults are a tenth of tuning.cost.torque_scale's)",
        schema.length(6),
        nonneg,
    )


@table(
    "The worst-case search's requirement (auvjax worst --objective robustness, docs/worst-case.md"
    "#falsification): within t_reach, enter the [settle] tolerance ball and stay in it to the "
    "horizon's end (tuning.cost.t_final)."
)
class Worst:
    t_reach: float = number(
        20.0,
        "the time by which the vehicle must be in the [settle] ball and from which it must stay "
        "there to the end of the horizon, s (below tuning.cost.t_final, checked where the "
        "objective is robustness)",
        positive,
    )
    disturbance: WorstDisturbance = sub(WorstDisturbance)


def _was_minmax(every: Any) -> dict:
    # a min-max run was nominal (it refused robust tuning)
    return {"optimizer": "minmax", "robust": False} if isinstance(every, int) and every > 0 else {}


#: Keys of the flat ``[tuning]`` of earlier versions and their places now.
RENAMED = (
    *(Rename(f"bounds_{n}", f"bounds.{n}") for n in TUNABLE),
    Rename("horizon", "cost.t_final"),
    *(
        Rename(k, f"cost.{k}")
        for k in (
            "dt",
            "method",
            "segment",
            "w_error",
            "w_torque",
            "error_scale",
            "torque_scale",
            "divergence_cost",
            "w_divergence",
            "effort",
            "w_saturation",
        )
    ),
    Rename("pose_distance", "poses.distance"),
    Rename("pose_angle", "poses.angle"),
    Rename("learning_rate", "adam.learning_rate"),
    Rename("clip_norm", "adam.clip_norm"),
    Rename("lbfgs_memory", "lbfgs.memory"),
    Rename("lm_damping", "lm.damping"),
    Rename("coarse_iterations", "coarse.iterations"),
    Rename("coarse_dt", "coarse.dt"),
    Rename("coarse_horizon", "coarse.t_final"),
    Rename("baseline", "baseline.method", when=lambda v: isinstance(v, str)),
    *(
        Rename(f"baseline_{k}", f"baseline.{k}")
        for k in ("rollouts", "batch", "sigma", "eval_every")
    ),
    Rename("minmax_every", "minmax.every", also=_was_minmax, when=lambda v: v != 0),
    Rename(
        "minmax_every",
        "",
        when=lambda v: v == 0,
        note='min-max tuning runs when tuning.optimizer = "minmax", with [tuning.minmax]',
    ),
    *(
        Rename(f"minmax_{k}", f"minmax.{k}")
        for k in (
            "pool",
            "steps",
            "lr",
            "objective",
            "q",
            "temperature",
            "w_average",
            "keep",
            "warmup",
        )
    ),
    Rename("perturb_mass", "perturb.mass"),
    Rename("perturb_added_mass", "perturb.added_mass"),
    Rename("perturb_drag", "perturb.damping"),
    Rename("perturb_buoyancy", "perturb.volume"),
)


@table(
    "Gain tuning (docs/tuning.md): what is tuned, the method, the pose sets, early stopping; the "
    "cost, bounds, plant spreads and each method's settings in the tables below.",
    renamed=RENAMED,
)
class Tuning:
    params: tuple = names(
        "k_d k_v lam delta alpha",
        "tuned parameters, separated by spaces: any of " + " ".join(TUNABLE),
        one_of(TUNABLE),
        distinct,
    )
    per_axis: tuple = names(
        "",
        "of those, the ones tuned per axis (6 values); the rest are shared by all axes",
        one_of(PER_AXIS_OK),
        distinct,
    )
    schedule: tuple = names(
        "",
        "of those, the ones tuned as gain schedules: a value per axis and knot of [schedule] "
        "(6 x K; docs/schedules.md), not also per_axis",
        one_of(SCHEDULABLE),
        distinct,
    )
    optimizer: str = text(
        "lm",
        "lm (Levenberg-Marquardt on the residuals) | lbfgs (optax, zoom line search) | adam "
        "(optax, clipped) | minmax (Adam against an adversarial pool, [tuning.minmax]) | cmaes "
        "(evosax) | pycma | random (search from the starting gains)",
        one_of(OPTIMIZERS),
    )
    seed: int = integer(0, "seed of every draw (poses, plants, searches)", at_least(0))
    iterations: int = integer(100, "maximum optimiser steps", at_least(1))
    batch: int = integer(16, "training poses per step", at_least(1))
    refresh_every: int = integer(
        10,
        "a new training batch every n steps (1: fresh poses each step; larger: common random "
        "numbers, a fixed batch for n steps)",
        at_least(1),
    )
    heldout: int = integer(
        64, "held-out poses (one fixed, separate draw); all reports use them", at_least(1)
    )
    robust: bool = flag(
        True,
        "train and judge over perturbed plants ([tuning.perturb]; the controller's model stays "
        "nominal; false: the nominal plant only)",
    )
    grad_mode: str = text(
        "forward",
        "forward (one jvp over B x P tangent members) | reverse (jax.grad through the "
        "checkpointed scan; adam only)",
        one_of(GRAD_MODES),
    )
    eval_every: int = integer(
        5,
        "held-out evaluation, history and checkpoint every n steps (early stopping and best gains)",
        at_least(1),
    )
    heldout_program: str = text(
        "auto",
        "auto | shared (through the gradient's program: one compile) | primal (a plain "
        "evaluation program of its own)",
        one_of(HELDOUT_PROGRAMS),
    )
    compile_effort: str = text(
        "fast",
        "fast (the gradient's linearisation and the searches' member evaluation compiled at "
        "XLA's backend optimisation level 1: sooner, each call a little slower) | full (XLA's "
        "default level, for long runs)",
        one_of(COMPILE_EFFORTS),
    )
    patience: int = integer(
        4, "stop after this many held-out evaluations without relative gain min_delta", at_least(1)
    )
    min_delta: float = number(
        1e-3, "relative gain of the held-out cost that counts as progress", nonneg
    )
    cost: Cost = sub(Cost)
    poses: Any = sub(Poses)
    bounds: Bounds = sub(Bounds)
    perturb: Perturb = sub(Perturb)
    adam: Adam = sub(Adam)
    lbfgs: Lbfgs = sub(Lbfgs)
    lm: Lm = sub(Lm)
    coarse: Coarse = sub(Coarse)
    baseline: Baseline = sub(Baseline)
    minmax: Minmax = sub(Minmax)
    worst: Worst = sub(Worst)

    def check(self):
        if not self.params:
            raise Invalid("params", "nothing to tune (empty list)")
        for n in self.schedule:
            if n not in self.params:
                raise Invalid("schedule", f"{n} is scheduled but not in tuning.params")
            if n in self.per_axis:
                raise Invalid(
                    "schedule", f"{n} is in tuning.per_axis too (a schedule is per axis already)"
                )
        if self.grad_mode == "reverse" and self.optimizer != "adam":
            raise Invalid(
                "grad_mode", "reverse mode is available with tuning.optimizer = adam only"
            )
        if self.optimizer == "minmax":
            if self.robust:
                raise Invalid("robust", "min-max tuning runs on nominal plants")
            if self.minmax.warmup >= self.iterations:
                raise Invalid(
                    "minmax.warmup",
                    f"must be below tuning.iterations = {self.iterations}, got "
                    f"{self.minmax.warmup}",
                )


def register() -> bool:
    """Register ``[tuning]`` with the scenario config, unless a ``[tuning]`` is registered
    already (idempotent). Returns True."""
    if "tuning" not in scenario.sections():
        scenario.register("tuning", Tuning)
    return True


def settings(data: Mapping[str, Any] | None = None, /, **kw: Any) -> Tuning:
    """``Tuning()`` with the keys of ``data`` and ``kw`` set (nested tables or dotted keys),
    checked as a config file's ``[tuning]`` is (ValueError naming ``tuning.<key>``)."""
    return schema.replace(Tuning(), data, "tuning", **kw)


#: Named sets of ``[tuning]`` keys for ``--preset`` (dotted keys; a --set still wins).
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    # a first try of the default problem: a fifth of its iterations over half its poses, the
    # full horizon, so that both gain sets settle and every figure has its bars
    "smoke": {
        "iterations": 20,
        "batch": 8,
        "heldout": 16,
        "baseline.batch": 2,
        "baseline.rollouts": 0,
    },
    "nominal": {"robust": False},
    # the race of docs/tuning-race.md: held-out every step on both sides, CMA-ES at 3200 rollouts
    "compare": {
        "baseline.method": "cmaes",
        "eval_every": 1,
        "patience": 20,
        "baseline.rollouts": 3200,
    },
    "robust": {"robust": True},
    # K_d, K_v, lambda, delta as schedules over [schedule]'s knots (169 unknowns with the default
    # knots) by Adam in reverse mode, one gradient a few rollouts whatever the unknowns, its step
    # falling by a cosine to 1/20; the problem and settings of
    # docs/tuning-race.md#gain-schedules-169-unknowns
    "schedule": {
        "robust": False,
        "schedule": "k_d k_v lam delta",
        "optimizer": "adam",
        "grad_mode": "reverse",
        "refresh_every": 1,
        "iterations": 300,
        "adam.decay_to": 0.05,
        "batch": 32,
        "compile_effort": "full",
    },
    # min-max: the pool refreshed by 8 ascent steps every 5 Adam steps; the gains descend the
    # CVaR of the pool (the mean of its worst quarter) at weight 0.65 and the fresh batch's mean
    # at 0.35 (measured against 0.2 and 0.5, softmax, a mean over pool and batch, 3 and 5 ascent
    # steps, kept starts, nominal warm-up steps: docs/worst-case.md); the pitch's approach to
    # the divergence limit charged, so that the gains learn from a member before it diverges;
    # Adam's step 0.5 (0.2 measured worse on the held-out worst case)
    "minmax": {
        "optimizer": "minmax",
        "robust": False,
        "grad_mode": "forward",
        "iterations": 40,
        "batch": 16,
        "adam.learning_rate": 0.5,
        "cost.w_divergence": 1000.0,
    },
    # the vehicle as it is (with SCENARIO_PRESETS["vehicle"]): thrusters charged, 50 Hz sensing
    # (one sample per step of dt), perturbed plants; a short run (docs/worst-case.md)
    # K_d and K_v per axis: the rotational axes (a few kg m^2 of inertia behind 50 Hz samples
    # and lagged thrusters) need far lower gains than the translational ones (190 kg with the
    # added mass); the run starts from START_PRESETS["vehicle"]'s gains, Adam's step 0.2 over
    # 8 poses (from the paper's gains, neither 0.5 over 4 poses nor 0.2 over 8 found gains that
    # settle: the attitude starts there in a limit cycle; docs/worst-case.md)
    "vehicle": {
        "robust": True,
        "cost.dt": 0.02,
        "cost.segment": 25,
        "cost.effort": "thrust",
        "cost.w_torque": 0.1,
        "cost.w_saturation": 1.0,
        "per_axis": "k_d k_v",
        "optimizer": "adam",
        "adam.learning_rate": 0.2,
        "iterations": 40,
        "batch": 8,
        "heldout": 16,
        "eval_every": 3,
        "patience": 8,
    },
}

#: Scenario sections a preset sets besides ``[tuning]`` (a --set still wins). ``vehicle``: the
#: ODIN-like thrusters with their limits and lag behind a smooth per-axis limit at what the
#: layout can deliver on each axis alone, and a noisy pose sensor sampled every step; the
#: settling tolerance is widened to what that noise allows.
SCENARIO_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "vehicle": {
        "actuators": {
            "thrusters": "odin",
            "lag": True,
            "saturation": "tanh",
            "tau_max": [424.0, 424.0, 600.0, 120.0, 120.0, 240.0],
        },
        "sensing": {"position_std": 0.02, "attitude_std": 0.005, "period": 1},
        "settle": {"pos_tol": 0.2, "ang_tol": 0.1},
    },
}

#: Scenario sections a preset starts from: applied over the defaults and under the config file
#: (so ``--config DIR/gains.toml`` and ``--set`` keep their gains). ``vehicle``: the tuning
#: starts from the paper's K_d and K_v on the translational axes and a tenth of them on the
#: rotational ones (whose inertia, about 5 kg m^2, is some 1/36 of the translational 190 kg with
#: the added mass): with the paper's gains on every axis the attitude starts in a limit cycle
#: under these conditions, where the cost's gradient leads nowhere useful (docs/worst-case.md).
START_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "vehicle": {
        "controller": {
            "k_d": [300.0, 300.0, 300.0, 30.0, 30.0, 30.0],
            "k_v": [400.0, 400.0, 400.0, 40.0, 40.0, 40.0],
        },
    },
}
