"""What every scenario command shares: its config options, and the config it reads from them."""

from __future__ import annotations

import argparse


def add_common_arguments(parser: argparse.ArgumentParser, x64: bool = True) -> None:
    """Add the options every scenario command takes: ``--config FILE``, repeatable
    ``--set section.key=value`` (a nested table's key by its dotted path,
    ``--set tuning.minmax.every=5``) and (unless ``x64=False``) ``--x64``."""
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="scenario TOML file (default: the built-in paper scenario; see 'auvjax config show')",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        metavar="SECTION.KEY=VALUE",
        action="append",
        default=[],
        help="override one config value, VALUE in TOML syntax (repeatable); a nested table's "
        "key by its dotted path, e.g. --set controller.k_d=250 --set target.eta_d=[8,0,5,0,0,0] "
        "--set tuning.minmax.every=5",
    )
    if x64:
        parser.add_argument(
            "--x64", action="store_true", help="simulate in float64 (default: float32)"
        )
