"""The tuning tests' small problems and one run of each method on them, shared by the tests
(``test_resume.py`` stops each run at a checkpoint write and resumes it)."""

from __future__ import annotations

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402

import tuning  # noqa: E402
from auvjax import make_system, odin, paper_controller  # noqa: E402
from tuning import cost, params, run, worst  # noqa: E402

#: The small problem of the tuning tests: 20 steps, two training and two held-out poses, on the
#: nominal plant (the default tunes over perturbed plants: the case "lm-robust").
SMALL = {
    "robust": False,
    "cost.t_final": 1.0,
    "cost.dt": 0.05,
    "cost.segment": 5,
    "batch": 2,
    "heldout": 2,
    "iterations": 6,
    "eval_every": 2,
    "refresh_every": 3,
    "patience": 10,
}
#: Every method of ``tuning.optimizer`` (and variants of the gradient methods' stages): the
#: ``[tuning]`` keys that select it.
METHODS = {
    "lm": {"optimizer": "lm"},
    "lm-robust": {"optimizer": "lm", "robust": True},
    "lbfgs": {"optimizer": "lbfgs"},
    "adam": {"optimizer": "adam"},
    "adam-fresh-poses": {"optimizer": "adam", "refresh_every": 1},
    "lm-multi-fidelity": {
        "optimizer": "lm",
        "coarse.iterations": 3,
        "coarse.dt": 0.1,
        "coarse.t_final": 1.0,
    },
    # tests/test_minmax_run.py runs this case for more steps: the same programs, compiled once
    # in a test session (the session's compilation cache)
    "minmax": {
        "optimizer": "minmax",
        "adam.learning_rate": 0.5,
        "cost.w_divergence": 1000.0,
        "minmax.every": 2,
        "minmax.pool": 2,
        "minmax.steps": 1,
        "minmax.keep": 1,
        "minmax.warmup": 1,
        # explicit Euler: the pool ascent's reverse pass, the min-max run's longest compile, is
        # a quarter of RK4's; dt = 0.01 keeps Euler stable on the stiff rotational axes
        "cost.method": "euler",
        "cost.dt": 0.01,
        "cost.segment": 10,
    },
    "cmaes": {"optimizer": "cmaes", "baseline.batch": 1},
    "pycma": {"optimizer": "pycma", "baseline.batch": 1},
    "random": {"optimizer": "random", "baseline.batch": 1},
}
#: The worst-case searches (``auvjax worst --methods``'s names), as the cases call them.
WORST = {"worst-gradient": "gradient", "worst-random": "random", "worst-cmaes": "cmaes"}
WORST["worst-pycma"] = "pycma"
#: A worst-case search's budget and cases per call (four calls of two cases).
WORST_BUDGET, WORST_BATCH = 8, 2


def system(dtype=jnp.float64):
    return make_system(odin(dtype), paper_controller("passive", "printed", dtype=dtype))


def problem(dtype=jnp.float64, **over):
    settings = tuning.settings({**SMALL, **over})
    cs = cost.settings_of(settings.cost)
    return tuning.make_problem(system(dtype), params.space_of(settings), cs), settings


def worst_problem(dtype=jnp.float64):
    pr, settings = problem(dtype)
    space = worst.make_space(pr.system.ctrl.eta_d.tolist(), (1.0, 8.0), 0.3)
    return worst.make_problem(pr.system, pr.cs, "cost", space)


def run_method(name: str, out=None, resume: bool = False, callback=None, **over):
    """The run of ``name`` (a key of METHODS or WORST) into ``out``: a ``tuning.run.Tuned`` or,
    for a worst-case search, a ``tuning.run.Found``."""
    if name in METHODS:
        pr, settings = problem(**{**METHODS[name], **over})
        return run.tune(pr, settings, out, resume=resume, progress=False, callback=callback)
    return run.search_worst(
        worst_problem(),
        WORST[name],
        WORST_BUDGET,
        batch=WORST_BATCH,
        starts=WORST_BATCH,
        progress=False,
        out=out,
        resume=resume,
        callback=callback,
    )
