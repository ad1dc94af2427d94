"""The methods of the tuning, every one a value of one shape (:mod:`tuning.methods.base`) that the
one driver (:mod:`tuning.loop`) runs: the gradient methods (:mod:`~tuning.methods.gradient`), the
gradient-free searches (:mod:`~tuning.methods.search`), min-max tuning
(:mod:`~tuning.methods.minmax`) and the worst-case searches (:mod:`~tuning.methods.worst`);
their update rules in :mod:`~tuning.methods.solvers`."""

from __future__ import annotations

from tuning.config import GRADIENT_METHODS, SEARCH_METHODS, Tuning
from tuning.methods import gradient, minmax, search
from tuning.methods.base import (
    Evaluator as Evaluator,
    Method as Method,
    Plan as Plan,
)
from tuning.problem import Problem

#: The builder of each value of ``tuning.optimizer``.
BUILDERS = {
    **{name: gradient.build for name in GRADIENT_METHODS},
    "minmax": minmax.build,
    **{name: search.build for name in SEARCH_METHODS},
}


def build(problem: Problem, settings: Tuning, theta0: dict | None = None) -> Plan:
    """The :class:`Plan` of ``settings.optimizer`` on ``problem``, from ``theta0`` (default: the
    system's gains)."""
    return BUILDERS[settings.optimizer](problem, settings, theta0=theta0)
