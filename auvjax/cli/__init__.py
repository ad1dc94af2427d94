"""The ``auvjax`` command line: argparse with one subcommand per module of this package.

Every module named in :data:`COMMAND_MODULES`, and every entry point of the group
``auvjax.commands`` (that is how ``auvjax tune`` appears without ``auvjax`` importing ``tuning``),
exposes ``register(subparsers)``: it adds its parser and ``set_defaults(func=run)``, where
``run(args) -> int`` is the exit status. A ``ValueError`` from a command is reported as one
line ``auvjax: error: <message>`` with exit status 2, as argparse does for usage errors; Ctrl-C
exits with status 130. ``--x64`` switches JAX to float64 before any array is built. The console
command keeps compiled programs between runs (:mod:`auvjax.cli.cache`), unless the command's
parser sets ``compile_cache=False`` (``auvjax bench``, which times compilation).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings
from collections.abc import Sequence
from importlib import metadata

import jax

from auvjax.cli import cache
from auvjax.cli.common import add_common_arguments as add_common_arguments
from auvjax.config import RenamedKey
from auvjax.io.traced import NotStored
from auvjax.sharding import configure_host_devices

#: Modules of this package that add a subcommand (each has ``register(subparsers)``).
COMMAND_MODULES: tuple[str, ...] = (
    "auvjax.cli.config",
    "auvjax.cli.paper",
    "auvjax.cli.montecarlo",
    "auvjax.cli.basin",
    "auvjax.cli.studies",
    "auvjax.cli.vehicles",
    "auvjax.cli.bench",
    "auvjax.cli.cache",
)

#: Warnings shown as one ``auvjax: note:`` line each.
NOTES = (RenamedKey, NotStored)

#: The commands of a module of :data:`COMMAND_MODULES` whose names are not the module's.
COMMANDS_OF = {"auvjax.cli.studies": ("sensing", "mismatch")}

#: Entry-point group through which other packages add subcommands.
ENTRY_POINT_GROUP = "auvjax.commands"

PROG = "auvjax"


def _entry_points() -> list:
    try:
        return list(metadata.entry_points(group=ENTRY_POINT_GROUP))
    except Exception:  # noqa: BLE001 - a broken foreign distribution must not break the CLI
        return []


def _register_entry_points(subparsers, eps) -> None:
    for ep in eps:
        try:
            obj = ep.load()
        except ImportError:
            # a package listed in the metadata but not importable (e.g. an uninstalled extra)
            continue
        register = obj if callable(obj) else getattr(obj, "register", None)
        if register is not None:
            register(subparsers)


def _commands(module: str) -> tuple[str, ...]:
    return COMMANDS_OF.get(module, (module.rsplit(".", 1)[1],))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The top-level parser with every registered subcommand; ``command`` given and known (a
    command of :data:`COMMAND_MODULES` or an entry point's name), with that one alone: a run
    then imports its own command's modules, not every command's (half a second of a warm
    start, most of it matplotlib through the paper's figures)."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Differentiable JAX simulator of autonomous underwater vehicles "
        "(velocity-free region-reaching control).",
    )
    try:
        version = metadata.version("auvjax")
    except metadata.PackageNotFoundError:
        version = "unknown"
    parser.add_argument("--version", action="version", version=f"{PROG} {version}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = [m for m in COMMAND_MODULES if command in _commands(m)]
    eps = _entry_points()
    chosen = [ep for ep in eps if getattr(ep, "name", None) == command]
    if not (modules or chosen):  # no command, or one not known by name: every one
        modules, chosen = list(COMMAND_MODULES), eps
    for name in modules:
        importlib.import_module(name).register(subparsers)
    _register_entry_points(subparsers, chosen)
    return parser


def enable_x64(on: bool = True) -> None:
    """Switch JAX to 64-bit floats; must happen before any array is built."""
    if on:
        jax.config.update("jax_enable_x64", True)


def use_file_backend(console: bool = False) -> None:
    """Select Matplotlib's non-interactive Agg backend: the commands only write figure files.

    Only the command line does this (never an import of the package), so notebooks and other
    programs keep their own backend. A no-op once pyplot has picked a backend. ``console`` (the
    ``auvjax`` process itself) and matplotlib not imported yet: through ``MPLBACKEND``, so that a
    command that draws no figure before its work (a tuning run) does not wait for the import."""
    if console and "matplotlib" not in sys.modules:
        os.environ["MPLBACKEND"] = "Agg"
        return
    import matplotlib

    if "matplotlib.pyplot" not in sys.modules:
        matplotlib.use("Agg")


@contextlib.contextmanager
def _notes():
    """A key renamed since an earlier version (:class:`auvjax.config.RenamedKey`) and a program
    not kept between runs (:class:`auvjax.io.traced.NotStored`) are reported as one line
    ``auvjax: note: ...`` on stderr, once; other warnings as Python shows them."""
    seen: set[str] = set()
    show = warnings.showwarning

    def note(message, category, *args, **kwargs):
        if not issubclass(category, NOTES):
            return show(message, category, *args, **kwargs)
        if str(message) not in seen:
            seen.add(str(message))
            print(f"{PROG}: note: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        for category in NOTES:
            warnings.simplefilter("always", category)
        warnings.showwarning = note
        yield


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``auvjax`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    if argv is None:  # the console command (not a caller that set JAX up itself)
        configure_host_devices()  # one host device per core; must precede JAX's backend start
    words = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(words[0] if words and not words[0].startswith("-") else None)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse: usage errors exit 2, --help/--version exit 0
        return int(e.code or 0)
    # the words after ``auvjax``, so a command can print how to rerun or resume itself
    args.argv = words
    if getattr(args, "func", None) is None:
        parser.print_help(sys.stderr)
        return 2
    if argv is None and getattr(args, "compile_cache", True):
        cache.configure()  # compiled programs kept between runs; before the first compile
    try:
        enable_x64(bool(getattr(args, "x64", False)))
        use_file_backend(console=argv is None)
        with _notes():
            status = args.func(args)
    except ValueError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)
