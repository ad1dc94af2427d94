"""One tuning run from a scenario config: the problem it describes, then min-max or plain tuning.

``auvjax tune`` (``tuning.cli``) and the worst-case benchmarks (``benchmarks/worst_case.py``)
both go through :func:`tune_config`, so a config tunes the same way whoever runs it.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import NamedTuple

from auvjax import config as scenario
from auvjax.closed_loop import System
from tuning import cost, minmax, optimize, params


class Setup(NamedTuple):
    """What a config describes: the nominal closed loop (its gains are the starting point), the
    tuned parameters, the tuning problem and the optimiser's settings."""

    system: System
    space: params.Space
    problem: optimize.Problem
    rs: optimize.RunSettings


def problem_from_config(cfg: Mapping, tsec: Mapping, dtype) -> Setup:
    """The tuning problem of a scenario config ``cfg`` and its validated ``[tuning]`` section
    ``tsec`` (``tuning.cli.load_settings``), in ``dtype``; the cost's settling tolerances are
    the config's ``[settle]`` section's."""
    system = scenario.build_system(cfg, dtype)
    space = params.space_from_config(tsec)
    problem = optimize.make_problem(
        system, space, cost.settings_from_config(tsec, cfg.get("settle"), cfg.get("sim"))
    )
    return Setup(system, space, problem, optimize.run_settings_from_config(tsec))


def tune_setup(
    setup: Setup,
    tsec: Mapping,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    metadata: dict | None = None,
) -> optimize.TuneResult:
    """Tune ``setup``: min-max tuning (``tuning.minmax.tune``, with the ``minmax_*`` keys
    of ``tsec``) when ``tsec["minmax_every"]`` is set, else ``tuning.optimize.tune`` (``out``,
    ``resume`` and ``metadata`` are its: checkpoints and history; a min-max run writes none and
    cannot be resumed, so ``resume`` is refused there)."""
    if tsec["minmax_every"]:
        if resume:
            raise ValueError("--resume: a min-max run (tuning.minmax_every) cannot be resumed")
        return minmax.tune(
            setup.problem,
            setup.rs,
            tsec["minmax_every"],
            tsec["minmax_pool"],
            tsec["minmax_steps"],
            tsec["minmax_lr"],
            progress,
            objective=tsec["minmax_objective"],
            q=tsec["minmax_q"],
            temperature=tsec["minmax_temperature"],
            w_average=tsec["minmax_w_average"],
            keep=tsec["minmax_keep"],
            warmup=tsec["minmax_warmup"],
        )
    return optimize.tune(
        setup.problem,
        setup.rs,
        out,
        resume=resume,
        progress=progress,
        metadata=metadata,
    )


def tune_config(
    cfg: Mapping,
    tsec: Mapping,
    dtype,
    out: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    metadata: dict | None = None,
) -> tuple[Setup, optimize.TuneResult]:
    """:func:`problem_from_config`, then :func:`tune_setup`; returns both."""
    setup = problem_from_config(cfg, tsec, dtype)
    return setup, tune_setup(setup, tsec, out, resume, progress, metadata)
