"""The ``[identify]`` section (docs/identify.md): what is fitted, how the logs are cut into
shooting segments, the fit's stopping rule, what counts as determined, and the excitation
design's ``[identify.design]``.

:class:`Identify` is what every identification function takes; ``settings({...})`` sets keys
as ``--set identify.<key>=...`` does, every error naming the key's dotted path.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from auvjax import config as scenario
from auvjax.config import schema
from auvjax.config.schema import (
    at_least,
    distinct,
    integer,
    length,
    names,
    number,
    one_of,
    positive,
    sub,
    table,
    text,
    vector,
)
from tuning.config import COMPILE_EFFORTS

#: The groups of parameters the fit can take (``tuning.identify.model``), in report order.
GROUPS = (
    "added_mass",
    "d_lin",
    "d_quad",
    "restoring",
    "added_mass_offdiag",
    "inertia",
    "thrust_gain",
)
#: Those fitted by default: the added-mass diagonal, the linear and quadratic drag, the four
#: restoring parameters.
DEFAULT_GROUPS = ("added_mass", "d_lin", "d_quad", "restoring")


def _above_one(value) -> None:
    if not value > 1.0:
        raise ValueError(f"must be above 1, got {value!r}")


def _fraction(value) -> None:
    if not 0.0 < value < 1.0:
        raise ValueError(f"must be in (0, 1), got {value!r}")


@table(
    "Excitation design (auvjax identify --design): a force and moment schedule within the "
    "vehicle's limits, chosen by gradient on the Fisher information of the fitted parameters."
)
class Design:
    logs: int = integer(5, "runs in the plan (one CSV each)", at_least(1))
    duration_s: float = number(60.0, "length of each run, s", positive)
    rate_hz: float = number(50.0, "sample rate of the plan, Hz", positive)
    knot_s: float = number(1.0, "spacing of the schedule's knots (piecewise linear), s", positive)
    quiet_s: float = number(
        2.0, "rest at the start of each run (no force), s: the fit's initial pose", positive
    )
    fraction: float = number(
        0.8,
        "share of each axis' force limit (or of the thrusters' limits) the plan may use",
        _fraction,
    )
    tau_max: tuple = vector(
        (60.0, 60.0, 60.0, 6.0, 6.0, 6.0),
        "limits of |tau| per axis without thrusters, N and N m ([actuators] tau_max wins "
        "when finite)",
        length(6),
        positive,
    )
    iterations: int = integer(40, "Adam steps on the design criterion", at_least(0))
    learning_rate: float = number(0.02, "Adam step size on the knots", positive)
    max_speed: float = number(1.0, "penalised above this speed, m/s (a tank is finite)", positive)
    seed: int = integer(0, "seed of the starting schedule", at_least(0))


@table(
    "System identification (auvjax identify, docs/identify.md): fit the vehicle's "
    "hydrodynamics to logged runs by output error over multiple shooting segments."
)
class Identify:
    fit: tuple = names(
        " ".join(DEFAULT_GROUPS),
        "parameter groups fitted: any of " + " ".join(GROUPS),
        one_of(GROUPS),
        distinct,
    )
    segment_s: float = number(4.0, "length of each shooting segment, s", positive)
    substeps: int = integer(1, "RK4 steps per log interval", at_least(1))
    inner: int = integer(
        2,
        "state steps on the segments' initial states at the first iteration and at each repair "
        "(from where they are, and from the first guess); every trial point gets one",
        at_least(1),
    )
    range: float = number(
        4.0,
        "each positive parameter is fitted in [start / range, start * range] (log scale)",
        _above_one,
    )
    span: float = number(
        0.05,
        "the restoring parameters' box half-width: this share of the weight W (N) for W - B, "
        "of W x 1 m for the moments (N m), or (range - 1) x |start| where larger",
        positive,
    )
    smooth_s: float = number(
        1.2,
        "window of the equation-error baseline's smoothed differentiation of the logged poses, s",
        positive,
    )
    position_std: float = number(
        0.02, "noise of the logged positions, m (weights residuals)", positive
    )
    attitude_std: float = number(
        0.005, "noise of the logged angles, rad (weights residuals)", positive
    )
    velocity_std: tuple = vector(
        (0.02, 0.02, 0.02, 0.01, 0.01, 0.01),
        "noise of logged velocities u..r when a log has them, m/s and rad/s",
        length(6),
        positive,
    )
    iterations: int = integer(100, "Levenberg-Marquardt iterations at most", at_least(1))
    patience: int = integer(
        10,
        "stop after this many iterations without relative gain min_delta (a rejected step "
        "counts: the damping grows over a few)",
        at_least(1),
    )
    min_delta: float = number(
        1e-6, "relative gain of the fit cost that counts as progress", positive
    )
    damping: float = number(1e-3, "initial Levenberg-Marquardt damping mu", positive)
    determined: float = number(
        0.01,
        "a parameter is determined when its standard error is at most this share of its scale",
        _fraction,
    )
    max_excess: float = number(
        1.05,
        "the fit has converged when its residuals are at most this many times the logs' noise "
        "as the logs alone show it (a local cubic's residual); otherwise nothing is reported "
        "as determined",
        positive,
    )
    holdout_init_s: float = number(
        1.0, "a held-out log's initial state is fitted on its first seconds", positive
    )
    compile_effort: str = text(
        "fast",
        "fast (the fit's linearisation and state steps compiled at XLA's backend optimisation "
        "level 1: sooner, each call a little slower) | full (XLA's default level, for long fits)",
        one_of(COMPILE_EFFORTS),
    )
    design: Design = sub(Design)


def register() -> bool:
    """Register ``[identify]`` with the scenario config (idempotent). Returns True."""
    if "identify" not in scenario.sections():
        scenario.register("identify", Identify)
    return True


def settings(data: Mapping[str, Any] | None = None, /, **kw: Any) -> Identify:
    """``Identify()`` with the keys of ``data`` and ``kw`` set, checked as a config's
    ``[identify]`` is (ValueError naming ``identify.<key>``)."""
    return schema.replace(Identify(), data, "identify", **kw)
