"""Test-session setup.

- Accuracy tests run in float64: x64 is enabled before any JAX array exists. Tests of float32
  behaviour pass ``dtype=jnp.float32`` explicitly.
- The docs site (``site``) is built once per session, by the one worker that runs the tests of
  the ``site`` group (``--dist loadgroup``): the build runs every notebook, which the notebook
  tests then read back from it. Tests that share another expensive module fixture (a
  Monte-Carlo or paper run they all read) form a group of their own likewise, so that one worker
  builds it instead of each.
- One persistent XLA compilation cache per test session, in a fresh temporary directory removed
  at the end (none left from an earlier session; a ``JAX_COMPILATION_CACHE_DIR`` already set by
  the user is used as it is). The same programs are compiled by many tests, by the parallel test
  workers and by the command-line subprocesses, which inherit the directory through
  ``JAX_COMPILATION_CACHE_DIR`` (the docs build's notebook kernels use the build's own cache).
  Compilation dominates the suite's time; a cache hit loads the same executable, so results are
  unchanged.
"""

import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
#: The REMUS 100 preset file, relative to the repository root.
PRESET = "auvjax/presets/remus100.toml"
#: Every program is cached, the smallest too: the suite's many processes (two workers, the
#: commands' subprocesses) each compiled the same small programs again; caching them all took
#: 11-17 % off the CPU time of subprocess-heavy test files
#: (docs/development.md#the-compilation-cache).
_MIN_COMPILE_S = "0"


def pytest_configure(config):
    # The controlling process creates the directory; parallel workers and subprocesses inherit it.
    if not hasattr(config, "workerinput") and _CACHE_ENV not in os.environ:
        config._auvjax_cache_dir = tempfile.mkdtemp(prefix="auvjax-tests-xla-cache-")
        os.environ[_CACHE_ENV] = config._auvjax_cache_dir
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = _MIN_COMPILE_S
    if _CACHE_ENV in os.environ:
        jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", _MIN_COMPILE_S)),
        )


def pytest_unconfigure(config):
    cache_dir = getattr(config, "_auvjax_cache_dir", None)
    if cache_dir is not None:
        shutil.rmtree(cache_dir, ignore_errors=True)


@pytest.fixture(scope="session")
def remus_params():
    """The REMUS 100 preset as a parameter dict of the independent NumPy reference, read from the
    preset file with tomllib (not through the package's vehicle constructor): W and B are the
    reference's own m g and rho g V."""
    table = tomllib.loads((Path(__file__).resolve().parents[1] / PRESET).read_text())["vehicle"]
    g = float(table.get("gravity", 9.81))
    p = {
        "mass": float(table["mass"]),
        "r_g": np.asarray(table["r_g"], float),
        "r_b": np.asarray(table["r_b"], float),
        "i_g": np.asarray(table["inertia"], float),
        "m_a": np.asarray(table["added_mass"], float),
        "d_lin": np.asarray(table["d_lin"], float),
        "d_quad": np.asarray(table["d_quad"], float),
        "volume": float(table["volume"]),
        "rho": float(table["rho"]),
        "gravity": g,
    }
    p["W"] = p["mass"] * g
    p["B"] = p["rho"] * g * p["volume"]
    return p


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def entry_points(monkeypatch):
    """``auvjax`` commands from the entry points this tree's pyproject.toml declares (the
    installed metadata may predate them): the tests of ``auvjax worst`` and its relatives run
    the commands the tree registers."""
    from importlib import metadata

    from auvjax import cli

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]
    eps = declared[cli.ENTRY_POINT_GROUP]
    assert eps["worst"] == "tuning.cli.worst:register"

    def entry_points(group):
        return metadata.EntryPoints(metadata.EntryPoint(n, v, group) for n, v in eps.items())

    monkeypatch.setattr(cli.metadata, "entry_points", entry_points)


@pytest.fixture(scope="session")
def site(tmp_path_factory) -> Path:
    """The docs site, built with ``mkdocs build --strict`` (which runs every notebook)."""
    out = tmp_path_factory.mktemp("site")
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    # The notebooks' kernels compile into the build's own cache, not the session's (their
    # programs are theirs alone). The stalls once put down to the session's cache were
    # nbclient's Output-widget wait, see docs/development.md#the-explorers-stall-and-its-cause.
    env = {k: v for k, v in os.environ.items() if k != _CACHE_ENV}
    env.update(NO_MKDOCS_2_WARNING="1", PYTHONPATH=path)
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out
