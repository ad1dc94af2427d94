"""The tuning's commands, registered through the entry-point group ``auvjax.commands``
(``tune = "tuning.cli.tune:register"``, ``worst = "tuning.cli.worst:register"``), so ``auvjax``
never imports ``tuning``; :func:`load_config` is the config both read."""

from __future__ import annotations

import argparse

from auvjax import config as scenario
from tuning import config as tconfig


def load_config(args: argparse.Namespace) -> scenario.Config:
    """The scenario config of ``--preset``, ``--config`` and ``--set``: the defaults, the preset's
    starting gains (``tuning.config.START_PRESETS``), the config file, the preset's sections
    (``SCENARIO_PRESETS``, and its ``[tuning]`` keys ``PRESETS``), then every --set (a --set
    always wins; a config file's gains win over the preset's starting gains)."""
    tconfig.register()
    preset = getattr(args, "preset", None) or "default"
    if preset not in tconfig.PRESETS:
        raise ValueError(
            f"--preset: unknown preset {preset!r} (known: {', '.join(tconfig.PRESETS)})"
        )
    over = {**tconfig.SCENARIO_PRESETS.get(preset, {}), "tuning": tconfig.PRESETS[preset]}
    return scenario.config_from_args(args, base=tconfig.START_PRESETS.get(preset), over=over)
