"""The hand-written C ceiling of the bench (benchmarks/c_ceiling.py): its kernel, compiled here,
rolls out the bench's closed loop as the JAX rollout does, in float64, to the bound the driver
states (round-off per step times the steps times the growth of a perturbation)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _driver():
    spec = importlib.util.spec_from_file_location("c_ceiling", ROOT / "benchmarks/c_ceiling.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_c_kernel_agrees_with_the_jax_rollout_in_float64():
    driver = _driver()
    cc = driver.compiler()
    if cc is None:
        pytest.skip("no C compiler (cc or gcc) to build the kernel")
    res, _ = driver.agreement("float64", 64, 100, cc)
    assert res["max_abs_diff_state"] <= res["state_bound"], res
    for key in driver.SUMMARIES:
        assert res[f"max_abs_diff_{key}"] <= res[f"bound_{key}"], (key, res)
    assert res["diverged_same"] and res["diverged_c"] == 0, res
    assert res["ok"], res
