"""``auvjax cache``, and the persistent compilation cache of every command.

A fresh ``auvjax`` process traces and compiles every program it runs; XLA's persistent cache
stores each compiled executable on disk under a key of its lowered program, the compiler's
version and its flags, so the next process that builds the same program loads it instead of
compiling it again (the executable is the same, so results are unchanged). That key is computed
from the traced program, so the tuning's programs are also kept traced, in the subfolder
:data:`TRACED` (:mod:`auvjax.io.traced`): a later run calls them without tracing them again.

:func:`configure` (the console command calls it once its arguments are parsed, before any
compilation; not for ``auvjax bench``, which times compilation) turns the cache on in the
user's cache folder, ``$XDG_CACHE_HOME/auvjax/xla`` (default ``~/.cache/auvjax/xla``;
``%LOCALAPPDATA%\\auvjax\\xla`` on Windows). The environment moves or disables it:

- ``AUVJAX_CACHE_DIR=/some/folder``: use that folder;
- ``AUVJAX_CACHE_DIR=off`` (or ``0``, ``false``, ``no``, or empty): no persistent cache;
- ``JAX_COMPILATION_CACHE_DIR``, JAX's own variable, set: JAX's choice, left as it is (and no
  traced programs are kept).

Every program is stored (:data:`MIN_COMPILE_S` = 0: a tuning run's start compiles some thirty
small programs, 0.35 s together, that a load beats). The folder is not pruned (JAX's size
limit needs the ``filelock`` package, which is not a dependency): ``auvjax cache`` prints the
folder and its size, ``auvjax cache --clear`` empties it. What the cache saves is measured on
docs/configuration.md#the-compilation-cache.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import jax

from auvjax.io import traced

#: The variable that moves (a folder) or disables (``off``) the cache.
ENV = "AUVJAX_CACHE_DIR"
#: Values of :data:`ENV` that disable the cache.
OFF = frozenset({"", "off", "0", "false", "no", "none"})
#: The subfolder of the traced programs (:mod:`auvjax.io.traced`).
TRACED = "traced"
#: Programs compiling faster than this (seconds) are not stored; 0: every one is.
MIN_COMPILE_S = 0.0


def default_dir(env: dict[str, str] | None = None) -> Path:
    """The user's cache folder for compiled programs (not created here)."""
    env = os.environ if env is None else env
    if sys.platform == "win32" and env.get("LOCALAPPDATA"):
        return Path(env["LOCALAPPDATA"]) / "auvjax" / "xla"
    base = env.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "auvjax" / "xla"


def chosen_dir(env: dict[str, str] | None = None) -> Path | None:
    """The folder :func:`configure` would use, or None where the cache is off or JAX's own
    ``JAX_COMPILATION_CACHE_DIR`` decides."""
    env = os.environ if env is None else env
    if "JAX_COMPILATION_CACHE_DIR" in env:
        return None
    if ENV in env:
        value = env[ENV].strip()
        return None if value.lower() in OFF else Path(value).expanduser()
    return default_dir(env)


def configure(env: dict[str, str] | None = None) -> Path | None:
    """Turn the persistent cache on in :func:`chosen_dir`; returns the folder, or None (off, or
    left to ``JAX_COMPILATION_CACHE_DIR``). A folder that cannot be created is reported as one
    note on stderr and the command runs without the cache. Must run before the first compile."""
    folder = chosen_dir(env)
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(
            f"auvjax: note: compilation cache off: cannot create {folder} ({e.strerror or e}); "
            f"set {ENV} to another folder, or to 'off'",
            file=sys.stderr,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_S)
    traced.configure(folder / TRACED)
    return folder


def _files(folder: Path) -> list[Path]:
    """The cache's files: those directly in ``folder`` (JAX keeps its entries there, flat) and in
    its :data:`TRACED` subfolder; no other subfolder, so a folder set by mistake loses none."""
    found = []
    for d in (folder, folder / TRACED):
        if d.is_dir():
            found += [p for p in d.iterdir() if p.is_file() and not p.is_symlink()]
    return found


def size(folder: Path) -> tuple[int, int]:
    """(files, bytes) of the cache in ``folder`` (0, 0 where it does not exist)."""
    files = _files(folder)
    return len(files), sum(p.stat().st_size for p in files)


def clear(folder: Path) -> tuple[int, int]:
    """Delete the cache's files in ``folder`` (:func:`_files`); (files, bytes) deleted."""
    n = b = 0
    for p in _files(folder):
        b += p.stat().st_size
        p.unlink()
        n += 1
    return n, b


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "cache",
        help="where compiled programs are kept between runs, and how much",
        description="Print the persistent compilation cache's folder and size (every auvjax "
        "command keeps its compiled programs there, and the tuning its traced ones in the "
        f"subfolder {TRACED}/); {ENV}=FOLDER moves it, {ENV}=off "
        "disables it, a JAX_COMPILATION_CACHE_DIR of your own is used as it is.",
    )
    p.add_argument("--clear", action="store_true", help="delete the cached programs (traced too)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    env_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    folder = Path(env_dir) if env_dir else chosen_dir()
    if folder is None:
        print(f"compilation cache: off ({ENV}={os.environ.get(ENV, '')!r})")
        return 0
    how = "JAX_COMPILATION_CACHE_DIR" if env_dir else (ENV if ENV in os.environ else "default")
    if args.clear and env_dir:
        raise ValueError("--clear: the cache is JAX_COMPILATION_CACHE_DIR's; clear it yourself")
    if args.clear:
        n, b = clear(folder)
        print(f"compilation cache: {folder} ({how}): cleared {n} files, {b / 2**20:.1f} MiB")
        return 0
    n, b = size(folder)
    print(f"compilation cache: {folder} ({how}): {n} files, {b / 2**20:.1f} MiB")
    return 0
