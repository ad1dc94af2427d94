"""Gain tuning for auvjax controllers (imports auvjax; auvjax never imports it). docs/tuning.md.

The curated API::

    import tuning
    problem, settings = tuning.from_config(cfg, dtype)      # cfg: a config with [tuning]
    settings = tuning.settings({"iterations": 20, "cost.t_final": 10.0})
    result = tuning.tune(problem, settings)                 # the method settings.optimizer names
    tuning.gains(problem, result.best_theta)                # the config's keys of the tuned gains
    tuning.evaluate(problem, result.best_theta, *tuning.heldout_draw(problem, settings))

The floors, bottom up: the ``[tuning]`` schema (``config``); the problem and its pieces
(``params``, ``cost``, ``sampling``, ``members``, ``problem``, the worst-case problem ``worst``);
the methods, each one value of one shape (``methods``); the one driver and its checkpoints
(``loop``, ``checkpoint``); runs, reports and figures (``run``, ``report``, ``figures``); the
commands (``cli``).
"""

from tuning import config as _config, params as _params
from tuning.config import PRESETS as PRESETS, Tuning as Tuning, settings as settings
from tuning.figures import before_after_figure as before_after_figure, curve_figure as curve_figure
from tuning.identify import config as _identify_config
from tuning.methods import build as plan
from tuning.problem import (
    Problem as Problem,
    from_config as from_config,
    heldout_draw as heldout_draw,
    initial_theta as initial_theta,
    make_problem as make_problem,
)
from tuning.report import evaluate as evaluate, format_table as format_table
from tuning.run import (
    Found as Found,
    Tuned as Tuned,
    baseline as baseline,
    search_worst as search_worst,
    tune as tune,
)

_config.register()
_identify_config.register()


def gains(problem: Problem, theta) -> dict[str, dict]:
    """The tuned values of ``theta`` under the scenario config's keys (``[controller]``,
    ``[regions]``): what ``gains.toml`` holds."""
    return _params.as_config(problem.space, theta, problem.system)


def describe(problem: Problem, theta) -> str:
    """The tuned values of ``theta`` as one short line (``k_d=300 k_v=400 ...``)."""
    return _params.describe(problem.space, theta)


def with_gains(problem: Problem, theta):
    """The problem's closed loop (``auvjax.closed_loop.System``) with the gains of ``theta``."""
    return _params.apply(problem.space, theta, problem.system)


__all__ = [
    "PRESETS",
    "before_after_figure",
    "curve_figure",
    "describe",
    "with_gains",
    "Found",
    "Problem",
    "Tuned",
    "Tuning",
    "baseline",
    "evaluate",
    "format_table",
    "from_config",
    "gains",
    "heldout_draw",
    "initial_theta",
    "make_problem",
    "plan",
    "search_worst",
    "settings",
    "tune",
]
