"""The ``[tuning]`` config section: defaults, presets and validation (docs/tuning.md).

Keys are flat so that every value can be set with ``--set tuning.key=value``. Validation raises a
``ValueError`` whose message starts with ``tuning.<key>``, so the CLI reports the offending key.

Why the defaults are what they are is written out on the docs' tuning page (docs/tuning.md); the
short version is next to each key.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

from auvjax import config as scenario
from auvjax.integrators import METHODS
from auvjax.rollouts import GRAD_MODES

#: Parameters that can be tuned, in the order they are reported.
TUNABLE = ("k_d", "k_v", "lam", "delta", "alpha", "k_filt", "k1", "k2", "gamma")
#: Parameters that may be tuned per axis (the others are scalars by definition, docs/model.md);
#: per axis, ``gamma`` (the adaptation gains of ``controller.compensation = "adaptive"``) has
#: one value per restoring parameter (4), the others one per axis (6).
PER_AXIS_OK = ("k_d", "k_v", "lam", "delta", "k_filt", "gamma")


BASELINES = ("cmaes", "pycma", "random", "none")
#: What the cost's effort term charges (``tuning.cost``).
EFFORTS = ("torque", "thrust")
#: Gradient optimisers (``tuning.solvers``).
OPTIMIZERS = ("lm", "lbfgs", "adam")
#: Ways of evaluating the held-out cost (``tuning.optimize``).
HELDOUT_PROGRAMS = ("auto", "shared", "primal")
COMPILE_EFFORTS = ("fast", "full")

DEFAULTS: dict[str, Any] = {
    # what is tuned (K_d, K_v, alpha, lambda, delta by default; K, k1, k2 optional)
    "params": "k_d k_v lam delta alpha",
    "per_axis": "",
    # box of each parameter [lo, hi], 0 < lo < hi; the parametrisation never leaves it
    "bounds_k_d": [10.0, 3000.0],
    "bounds_k_v": [10.0, 3000.0],
    "bounds_lam": [0.05, 5.0],
    "bounds_delta": [0.05, 5.0],
    "bounds_alpha": [0.02, 5.0],
    "bounds_k_filt": [0.05, 5.0],
    "bounds_k1": [0.5, 200.0],
    "bounds_k2": [0.5, 200.0],
    "bounds_gamma": [10.0, 20000.0],
    # simulation used inside the cost
    "horizon": 25.0,
    "dt": 0.05,
    "method": "rk4",
    "segment": 25,
    # cost weights and scales
    "w_error": 1.0,
    "w_torque": 1.0,
    "error_scale": [1.0, 1.0, 1.0, 0.1, 0.1, 0.1],
    "torque_scale": [1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0],
    "divergence_cost": 100.0,
    # smooth penalty on the pitch's approach to the divergence limit (0: off; tuning.cost)
    "w_divergence": 0.0,
    # what the effort term charges: the force beyond gravity compensation, or the thrusters
    "effort": "torque",
    "w_saturation": 0.0,
    # pose distribution: offset from the target, distance uniform in [lo, hi] m along a uniformly
    # random direction, each Euler angle offset uniform in [-angle, angle] rad
    "pose_distance": [1.0, 8.0],
    "pose_angle": 0.3,
    # optimiser (the default is the race's winner: docs/tuning-race.md)
    "seed": 0,
    "optimizer": "lm",
    "iterations": 100,
    "batch": 16,
    "refresh_every": 10,
    "heldout": 64,
    "learning_rate": 0.2,
    "clip_norm": 1.0,
    "lbfgs_memory": 10,
    "lm_damping": 1e-3,
    "coarse_iterations": 0,
    "coarse_dt": 0.1,
    "coarse_horizon": 25.0,
    "grad_mode": "forward",
    "eval_every": 5,
    "heldout_program": "auto",
    "compile_effort": "fast",
    "patience": 4,
    "min_delta": 1e-3,
    # gradient-free baseline
    "baseline": "none",
    "baseline_rollouts": 3200,
    "baseline_batch": 8,
    "baseline_sigma": 0.5,
    "baseline_eval_every": 1,
    # min-max tuning against an adversarial pool of starts (tuning.minmax; 0: off)
    "minmax_every": 0,
    "minmax_pool": 16,
    "minmax_steps": 3,
    "minmax_lr": 0.2,
    "minmax_objective": "mean",
    "minmax_q": 0.25,
    "minmax_temperature": 0.05,
    "minmax_w_average": 0.0,
    "minmax_keep": 0,
    "minmax_warmup": 0,
    # robust tuning over perturbed vehicles (plant perturbed, controller model nominal)
    "robust": False,
    "perturb_mass": 0.02,
    "perturb_added_mass": 0.2,
    "perturb_drag": 0.3,
    "perturb_buoyancy": 0.02,
}

#: The min-max gains' objectives (``tuning.minmax.objective_weights``).
MINMAX_OBJECTIVES = ("mean", "cvar", "softmax")

DOC = (
    "Gradient-based gain tuning (docs/tuning.md): cost, parameters, optimiser, baseline, robust "
    "models."
)

#: Named sets of overrides for ``--preset``.
PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "smoke": {
        "horizon": 4.0,
        "dt": 0.05,
        "segment": 10,
        "iterations": 4,
        "batch": 4,
        "heldout": 4,
        "eval_every": 2,
        "baseline_batch": 2,
        "baseline_rollouts": 0,
    },
    # the race of docs/tuning-race.md: held-out every step on both sides, CMA-ES at 3200 rollouts
    "compare": {"baseline": "cmaes", "eval_every": 1, "patience": 20, "baseline_rollouts": 3200},
    "robust": {"robust": True},
    # min-max: the pool refreshed by 8 ascent steps every 5 Adam steps; the gains descend the
    # CVaR of the pool (the mean of its worst quarter) at weight 0.65 and the fresh batch's mean
    # at 0.35 (measured against 0.2 and 0.5, softmax, a mean over pool and batch, 3 and 5 ascent
    # steps, kept starts, nominal warm-up steps: docs/worst-case.md); the pitch's approach to
    # the divergence limit charged, so that the gains learn from a member before it diverges;
    # Adam's step 0.5 (0.2 measured worse on the held-out worst case)
    "minmax": {
        "minmax_every": 5,
        "minmax_steps": 8,
        "minmax_objective": "cvar",
        "minmax_q": 0.25,
        "minmax_w_average": 0.35,
        "optimizer": "adam",
        "grad_mode": "forward",
        "iterations": 40,
        "batch": 16,
        "learning_rate": 0.5,
        "w_divergence": 1000.0,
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
        "dt": 0.02,
        "segment": 25,
        "effort": "thrust",
        "w_torque": 0.1,
        "w_saturation": 1.0,
        "per_axis": "k_d k_v",
        "optimizer": "adam",
        "learning_rate": 0.2,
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


def _fail(key: str, msg: str):
    raise ValueError(f"tuning.{key}: {msg}")


def _number(key: str, val: Any, positive: bool = True, allow_zero: bool = False) -> float:
    if isinstance(val, bool) or not isinstance(val, (int, float)):
        _fail(key, f"expected a number, got {val!r}")
    x = float(val)
    if not math.isfinite(x):
        _fail(key, f"must be finite, got {val!r}")
    if positive and (x < 0 or (x == 0 and not allow_zero)):
        _fail(key, f"must be {'>= 0' if allow_zero else 'positive'}, got {val!r}")
    return x


def _integer(key: str, val: Any, minimum: int) -> int:
    if isinstance(val, bool) or not isinstance(val, int):
        _fail(key, f"expected an integer, got {val!r}")
    if val < minimum:
        _fail(key, f"must be >= {minimum}, got {val!r}")
    return val


def _vector(key: str, val: Any, n: int) -> list[float]:
    if isinstance(val, (int, float)) and not isinstance(val, bool):
        val = [val] * n
    if not isinstance(val, (list, tuple)) or len(val) != n:
        _fail(key, f"expected a number or {n} numbers, got {val!r}")
    return [_number(key, v) for v in val]


def split_names(val: Any) -> list[str]:
    """Names from a string separated by spaces and/or commas (or from a list of strings)."""
    if isinstance(val, str):
        return [v for v in val.replace(",", " ").split() if v]
    return list(val)


def _names(key: str, val: Any, allowed: tuple[str, ...]) -> list[str]:
    if isinstance(val, str):
        val = split_names(val)
    if not isinstance(val, (list, tuple)) or not all(isinstance(v, str) for v in val):
        _fail(key, f"expected names separated by spaces, got {val!r}")
    for v in val:
        if v not in allowed:
            _fail(key, f"unknown parameter name {v!r} (known: {', '.join(allowed)})")
    if len(set(val)) != len(val):
        _fail(key, f"repeated name in {val!r}")
    return list(val)


def _choice(key: str, val: Any, allowed: tuple[str, ...]) -> str:
    if val not in allowed:
        _fail(key, f"expected one of {', '.join(allowed)}, got {val!r}")
    return val


def validate(section: Mapping[str, Any]) -> dict[str, Any]:
    """Check a full ``[tuning]`` section (defaults already merged). Returns a clean copy.

    Raises ValueError naming ``tuning.<key>`` for unknown keys, wrong types, negative or empty
    bounds, unknown parameter names, an empty pose set, and so on.
    """
    unknown = sorted(set(section) - set(DEFAULTS))
    if unknown:
        _fail(unknown[0], f"unknown key (known: {', '.join(DEFAULTS)})")
    s = {**copy.deepcopy(DEFAULTS), **copy.deepcopy(dict(section))}
    out: dict[str, Any] = {}
    out["params"] = _names("params", s["params"], TUNABLE)
    if not out["params"]:
        _fail("params", "nothing to tune (empty list)")
    out["per_axis"] = _names("per_axis", s["per_axis"], PER_AXIS_OK)
    for name in TUNABLE:
        key = f"bounds_{name}"
        b = s[key]
        if not isinstance(b, (list, tuple)) or len(b) != 2:
            _fail(key, f"expected [lo, hi], got {b!r}")
        lo, hi = (_number(key, v, positive=False) for v in b)
        if lo <= 0 or hi <= 0:
            _fail(key, f"bounds must be positive (gains are positive), got {list(b)!r}")
        if not hi > lo:
            _fail(key, f"hi must exceed lo, got {list(b)!r}")
        out[key] = [lo, hi]
    out["horizon"] = _number("horizon", s["horizon"])
    out["dt"] = _number("dt", s["dt"])
    out["method"] = _choice("method", s["method"], METHODS)
    out["segment"] = _integer("segment", s["segment"], 1)
    if not out["horizon"] / out["dt"] <= 2**31 - 1:  # the scan's step count must fit an int32
        _fail("horizon", f"{out['horizon']} s is more than 2**31 - 1 steps of tuning.dt")
    n_steps = round(out["horizon"] / out["dt"])
    if n_steps < 1 or abs(n_steps * out["dt"] - out["horizon"]) > 1e-9 * out["horizon"]:
        _fail("horizon", f"must be a whole number of steps of dt = {out['dt']}")
    if n_steps % out["segment"]:
        _fail("segment", f"must divide the number of steps ({n_steps} = horizon / dt)")
    out["w_error"] = _number("w_error", s["w_error"], allow_zero=True)
    out["w_torque"] = _number("w_torque", s["w_torque"], allow_zero=True)
    if out["w_error"] == 0 and out["w_torque"] == 0:
        _fail("w_error", "w_error and w_torque are both zero: the cost would be constant")
    out["error_scale"] = _vector("error_scale", s["error_scale"], 6)
    out["torque_scale"] = _vector("torque_scale", s["torque_scale"], 6)
    out["divergence_cost"] = _number("divergence_cost", s["divergence_cost"])
    out["w_divergence"] = _number("w_divergence", s["w_divergence"], allow_zero=True)
    out["effort"] = _choice("effort", s["effort"], EFFORTS)
    out["w_saturation"] = _number("w_saturation", s["w_saturation"], allow_zero=True)
    d = s["pose_distance"]
    if not isinstance(d, (list, tuple)) or len(d) != 2:
        _fail("pose_distance", f"expected [lo, hi] in m, got {d!r}")
    dlo, dhi = (_number("pose_distance", v, allow_zero=True) for v in d)
    if dhi < dlo:
        _fail("pose_distance", f"hi must be >= lo, got {list(d)!r}")
    out["pose_distance"] = [dlo, dhi]
    out["pose_angle"] = _number("pose_angle", s["pose_angle"], allow_zero=True)
    if out["pose_angle"] >= 1.2:
        _fail("pose_angle", f"must stay well below pi/2 (pitch singularity), got {s['pose_angle']}")
    out["seed"] = _integer("seed", s["seed"], 0)
    out["optimizer"] = _choice("optimizer", s["optimizer"], OPTIMIZERS)
    out["iterations"] = _integer("iterations", s["iterations"], 1)
    out["refresh_every"] = _integer("refresh_every", s["refresh_every"], 1)
    out["lbfgs_memory"] = _integer("lbfgs_memory", s["lbfgs_memory"], 1)
    out["lm_damping"] = _number("lm_damping", s["lm_damping"])
    out["coarse_iterations"] = _integer("coarse_iterations", s["coarse_iterations"], 0)
    out["coarse_dt"] = _number("coarse_dt", s["coarse_dt"])
    out["coarse_horizon"] = _number("coarse_horizon", s["coarse_horizon"])
    n_coarse = round(out["coarse_horizon"] / out["coarse_dt"])
    if (
        n_coarse < 1
        or abs(n_coarse * out["coarse_dt"] - out["coarse_horizon"]) > 1e-9 * (out["coarse_horizon"])
    ):
        _fail(
            "coarse_horizon", f"must be a whole number of steps of coarse_dt = {out['coarse_dt']}"
        )
    for key in ("batch", "heldout"):
        if isinstance(s[key], int) and not isinstance(s[key], bool) and s[key] < 1:
            _fail(key, f"empty pose set ({s[key]} poses): need at least 1")
        out[key] = _integer(key, s[key], 1)
    out["learning_rate"] = _number("learning_rate", s["learning_rate"])
    out["clip_norm"] = _number("clip_norm", s["clip_norm"])
    out["grad_mode"] = _choice("grad_mode", s["grad_mode"], GRAD_MODES)
    if out["grad_mode"] == "reverse" and out["optimizer"] != "adam":
        _fail("grad_mode", "reverse mode is available with tuning.optimizer = adam only")
    out["eval_every"] = _integer("eval_every", s["eval_every"], 1)
    out["heldout_program"] = _choice("heldout_program", s["heldout_program"], HELDOUT_PROGRAMS)
    out["compile_effort"] = _choice("compile_effort", s["compile_effort"], COMPILE_EFFORTS)
    out["patience"] = _integer("patience", s["patience"], 1)
    out["min_delta"] = _number("min_delta", s["min_delta"], allow_zero=True)
    out["baseline"] = _choice("baseline", s["baseline"], BASELINES)
    out["baseline_rollouts"] = _integer("baseline_rollouts", s["baseline_rollouts"], 0)
    out["baseline_batch"] = _integer("baseline_batch", s["baseline_batch"], 1)
    out["baseline_eval_every"] = _integer("baseline_eval_every", s["baseline_eval_every"], 1)
    out["baseline_sigma"] = _number("baseline_sigma", s["baseline_sigma"])
    out["minmax_every"] = _integer("minmax_every", s["minmax_every"], 0)
    out["minmax_pool"] = _integer("minmax_pool", s["minmax_pool"], 1)
    out["minmax_steps"] = _integer("minmax_steps", s["minmax_steps"], 1)
    out["minmax_lr"] = _number("minmax_lr", s["minmax_lr"])
    out["minmax_objective"] = _choice("minmax_objective", s["minmax_objective"], MINMAX_OBJECTIVES)
    out["minmax_q"] = _number("minmax_q", s["minmax_q"])
    if out["minmax_q"] > 1:
        _fail("minmax_q", f"a fraction of the pool must be in (0, 1], got {s['minmax_q']!r}")
    out["minmax_temperature"] = _number("minmax_temperature", s["minmax_temperature"])
    out["minmax_w_average"] = _number("minmax_w_average", s["minmax_w_average"], allow_zero=True)
    if out["minmax_w_average"] >= 1:
        _fail("minmax_w_average", f"must be in [0, 1), got {s['minmax_w_average']!r}")
    out["minmax_keep"] = _integer("minmax_keep", s["minmax_keep"], 0)
    out["minmax_warmup"] = _integer("minmax_warmup", s["minmax_warmup"], 0)
    if out["minmax_every"] and out["minmax_warmup"] >= out["iterations"]:
        _fail(
            "minmax_warmup",
            f"must be below tuning.iterations = {out['iterations']}, got {s['minmax_warmup']!r}",
        )
    if out["minmax_keep"] > out["minmax_pool"]:
        _fail(
            "minmax_keep", f"at most minmax_pool = {out['minmax_pool']}, got {s['minmax_keep']!r}"
        )
    if out["minmax_every"] and (s["robust"] is True or out["optimizer"] != "adam"):
        _fail("minmax_every", "min-max tuning runs with optimizer = adam on nominal plants")
    if not isinstance(s["robust"], bool):
        _fail("robust", f"expected true or false, got {s['robust']!r}")
    out["robust"] = s["robust"]
    for key in ("perturb_mass", "perturb_added_mass", "perturb_drag", "perturb_buoyancy"):
        out[key] = _number(key, s[key], allow_zero=True)
        if out[key] >= 0.9:
            _fail(key, f"a relative spread must be below 0.9, got {s[key]!r}")
    return out


def with_preset(section: Mapping[str, Any] | None, preset: str | None) -> dict[str, Any]:
    """Defaults, then the preset's overrides, then ``section``'s explicit values."""
    if preset is not None and preset not in PRESETS:
        raise ValueError(f"--preset: unknown preset {preset!r} (known: {', '.join(PRESETS)})")
    merged = copy.deepcopy(DEFAULTS)
    merged.update(copy.deepcopy(PRESETS.get(preset or "default", {})))
    merged.update(copy.deepcopy(dict(section or {})))
    return merged


KEY_DOCS = {
    "params": "tuned parameters, separated by spaces: any of " + " ".join(TUNABLE),
    "per_axis": "of those, the ones tuned per axis (6 values); the rest are shared by all axes",
    "horizon": "simulated time of each cost rollout, s",
    "dt": "integration step of the cost rollouts, s",
    "segment": "steps per checkpointed segment of reverse-mode gradients (divides horizon/dt)",
    "w_error": "weight of the convergence term (2/T^2) int t |eb/error_scale|^2 dt",
    "w_torque": "weight of the effort term (1/T) int |(tau - g)/torque_scale|^2 dt",
    "error_scale": "pose-error scales [m, m, m, rad, rad, rad]",
    "torque_scale": "effort scales [N, N, N, N m, N m, N m]",
    "divergence_cost": "cost of a rollout that diverged (its gradient counts as zero)",
    "w_divergence": "weight of the smooth penalty (1/T) int (theta/theta_lim)^8 dt on the pitch's "
    "approach to the divergence limit, which the gradient sees before a rollout diverges (0: off)",
    "effort": "torque (tau - g over torque_scale) | thrust (the thrusters' B^+ tau over their "
    "limits, plus the saturation term; needs actuators.thrusters)",
    "w_saturation": "weight of the saturation term (1/T) int sum (f/f_lim)^8 dt (effort thrust)",
    "pose_distance": "[lo, hi] distance of the start from the target, m (random direction)",
    "pose_angle": "each start Euler angle is the target's +- up to this, rad",
    "optimizer": "lm (Levenberg-Marquardt on the residuals) | lbfgs (optax, zoom line search) | "
    "adam (optax, clipped)",
    "iterations": "maximum optimiser steps",
    "batch": "training poses per step",
    "refresh_every": "a new training batch every n steps (1: fresh poses each step; larger: "
    "common random numbers, a fixed batch for n steps)",
    "learning_rate": "Adam's step size",
    "clip_norm": "Adam's global-norm clip of the gradient",
    "lbfgs_memory": "curvature pairs L-BFGS keeps",
    "lm_damping": "initial Levenberg-Marquardt damping mu (relative to the curvature)",
    "coarse_iterations": "first steps on the coarse problem (multi-fidelity; 0: off)",
    "coarse_dt": "integration step of the coarse problem, s",
    "coarse_horizon": "simulated time of the coarse problem, s",
    "heldout": "held-out poses (one fixed, separate draw); all reports use them",
    "grad_mode": "forward (one jvp over B x P tangent members) | reverse (jax.grad through the "
    "checkpointed scan; adam only)",
    "eval_every": "held-out evaluation, history and checkpoint every n steps (early stopping "
    "and best gains)",
    "heldout_program": "auto | shared (through the gradient's program: one compile) | primal "
    "(a plain evaluation program of its own)",
    "compile_effort": "fast (the gradient's linearisation and the baseline's member evaluation "
    "compiled at XLA's backend optimisation level 1: sooner, each call a little slower) | full "
    "(XLA's default level, for long runs)",
    "patience": "stop after this many held-out evaluations without relative gain min_delta",
    "baseline": "gradient-free baseline: cmaes (evosax, jitted) | pycma | random | none",
    "baseline_rollouts": "training rollouts of the baseline (0: as many as the gradient run)",
    "baseline_batch": "poses per baseline candidate evaluation",
    "baseline_eval_every": "held-out evaluation every n baseline generations",
    "baseline_sigma": "initial step of the baseline in the unconstrained parameters",
    "robust": "train over perturbed vehicles (controller model stays nominal)",
    "minmax_every": "min-max tuning: refresh the adversarial pool every n steps (0: off)",
    "minmax_pool": "starts in the adversarial pool",
    "minmax_steps": "projected ascent steps of the pool per refresh",
    "minmax_lr": "Adam step of the pool's ascent, in unit coordinates of the pose set",
    "minmax_objective": "the gains' objective: mean (mean cost over pool and fresh batch) | cvar "
    "(mean of the pool's worst minmax_q fraction) | softmax (smooth maximum over the pool at "
    "minmax_temperature); cvar and softmax add the fresh batch's mean at weight minmax_w_average",
    "minmax_q": "cvar: the fraction of the pool (kept starts included) whose costliest members "
    "are averaged, in (0, 1]",
    "minmax_temperature": "softmax: temperature relative to the pool's mean cost (a member this "
    "fraction of it above another weighs e times as much)",
    "minmax_w_average": "cvar, softmax: weight of the fresh batch's mean cost, in [0, 1) (the "
    "pool's term weighs 1 minus it)",
    "minmax_keep": "starts kept from the pool's past positions (the costliest under the current "
    "gains at each refresh) that join the pool in each gains step, at most minmax_pool",
    "minmax_warmup": "first steps of a min-max run on the fresh batch alone (nominal tuning), "
    "before the pool's first refresh; below iterations",
    "perturb_mass": "relative spread of mass and inertia (uniform +-)",
    "perturb_added_mass": "relative spread of the added mass",
    "perturb_drag": "relative spread of linear and quadratic drag",
    "perturb_buoyancy": "relative spread of the displaced volume (buoyancy)",
}
for _name in TUNABLE:
    KEY_DOCS[f"bounds_{_name}"] = f"[lo, hi] of {_name}, 0 < lo < hi"


def register() -> bool:
    """Register ``[tuning]`` with the scenario config (idempotent). Returns True if done."""
    kinds = {"seed": "int", "iterations": "int", "batch": "int", "heldout": "int"}
    kinds.update({"segment": "int", "eval_every": "int", "patience": "int"})
    kinds.update({"baseline_batch": "int", "baseline_rollouts": "int"})
    kinds.update({"baseline_eval_every": "int", "refresh_every": "int", "lbfgs_memory": "int"})
    kinds["coarse_iterations"] = "int"
    kinds.update({"minmax_every": "int", "minmax_pool": "int", "minmax_steps": "int"})
    kinds.update({"minmax_keep": "int", "minmax_warmup": "int"})
    scenario.register_section("tuning", DEFAULTS, DOC, kinds=kinds, key_docs=KEY_DOCS)
    return True
