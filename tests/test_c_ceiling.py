"""The hand-written C ceiling of the bench (benchmarks/c_ceiling.py): its kernel, compiled here,
rolls out the bench's closed loop as the JAX rollout does, in float64, to the bound the driver
states (round-off per step times the steps times the growth of a perturbation).

The kernel runs in a child process: a library built with ``-ffast-math`` switches the loading
process's floating point to flush subnormals to zero (GCC links ``crtfastmath.o`` into it), which
would change every later test of the same worker (hypothesis refuses to draw floats then)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


#: Gains that are not 1 and differ per axis, so that a gain dropped from the kernel shows.
GAINS = {
    "k_d": [280.0, 320.0, 300.0, 260.0, 340.0, 310.0],
    "k_v": [380.0, 420.0, 400.0, 360.0, 440.0, 410.0],
    "lam": [0.8, 1.3, 0.9, 1.2, 0.7, 1.1],
    "delta": [1.2, 0.8, 1.1, 0.9, 1.3, 0.7],
    "k_filt": [1.1, 0.9, 1.2, 0.8, 1.0, 1.15],
    "alpha": 0.6,
}

CHILD = """
import importlib.util, json, sys
import jax
jax.config.update("jax_enable_x64", True)  # as the suite runs (tests/conftest.py)
spec = importlib.util.spec_from_file_location("c_ceiling", sys.argv[1])
driver = importlib.util.module_from_spec(spec)
spec.loader.exec_module(driver)
cc = driver.compiler()
if cc is None:
    print(json.dumps(None))
else:
    res, _ = driver.agreement("float64", 64, 100, cc, gains=json.loads(sys.argv[2]))
    print(json.dumps({"res": res, "summaries": list(driver.SUMMARIES)}, default=str))
"""


def test_c_kernel_agrees_with_the_jax_rollout_in_float64():
    proc = subprocess.run(
        [sys.executable, "-c", CHILD, str(ROOT / "benchmarks/c_ceiling.py"), json.dumps(GAINS)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if out is None:
        pytest.skip("no C compiler (cc or gcc) to build the kernel")
    res = out["res"]
    assert res["max_abs_diff_state"] <= res["state_bound"], res
    for key in out["summaries"]:
        assert res[f"max_abs_diff_{key}"] <= res[f"bound_{key}"], (key, res)
    assert res["diverged_same"] and res["diverged_c"] == 0, res
    assert res["ok"], res
