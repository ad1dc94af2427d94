"""``auvjax bench``: the quick run writes every documented key with sane values (on a reduced
workload so the test stays short; the documented numbers use the full one)."""

import argparse
import json
import math

import pytest

from auvjax import cli
from auvjax.cli import bench as bench_cli
from auvjax.experiments import bench

REQUIRED = (
    "forward_vsps_f32_n1024",
    "forward_vsps_f64_n1024",
    "grad_ratio_f32_n1024",
    "grad_peak_mem_gb_f32_n4096",
    "compile_s_forward",
    "compile_s_grad",
    "devices",
)

# The quick workload's shape (float32, N = 1024, gradient at 1024, memory at 4096) with a short
# horizon: the keys are the same, and compile time does not depend on the horizon.
SMALL = dict(n_steps=40, segment=10, repeats=1)


@pytest.mark.slow
def test_quick_json_has_the_required_keys(tmp_path):
    path = tmp_path / "bench.json"
    args = argparse.Namespace(quick=True, json=str(path), workload=SMALL)
    assert bench_cli.run(args) == 0
    res = json.loads(path.read_text())
    for key in REQUIRED:
        assert key in res, key
    assert res["quick"] is True and res["n_steps"] == SMALL["n_steps"]
    for key in REQUIRED[:-1]:
        assert isinstance(res[key], float) and math.isfinite(res[key]) and res[key] > 0, key
    assert res["devices"] == f"{res['device_count']} x {res['device_kind']}"
    # vehicle-steps/s is consistent with the measured wall time: the same float64 quotient
    # recomputed from the JSON's 17 digits, round-off ~1e-16 under approx's default rel 1e-6
    assert res["forward_vsps_f32_n1024"] == pytest.approx(
        1024 * SMALL["n_steps"] / res["forward_s_f32_n1024"]
    )
    # four times the members needs more memory (the state, tangents and outputs scale with N)
    assert res["grad_peak_mem_gb_f32_n4096"] > res["grad_forward_peak_mem_gb_f32_n1024"]
    # the gradient is a real one: finite, and the cost depends on the gains
    grads = [res[f"grad_dcost_dlog_{g}"] for g in bench.GAIN_NAMES]
    assert all(math.isfinite(g) for g in grads) and any(abs(g) > 0 for g in grads)
    assert "metadata" in res


@pytest.mark.slow
def test_cost_gradient_matches_a_finite_difference():
    """The forward-mode derivative of the bench cost matches a central difference (float64, tiny
    workload), along each gain axis and along a generic direction. One program: ``jax.jvp``
    returns the cost with its derivative, so the differences reuse it (points p0 +- h v with any
    tangent). Reverse mode is compared with forward mode in every full bench run
    (``grad_modes_max_rel_diff_*``); compiling it here would take minutes."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    system = bench.paper_system(jnp.float64)
    x0 = bench.initial_batch(system, 3)
    p0 = bench.paper_log_gains(system)
    cost = bench.make_cost(20, checkpoint=False, segment=5)
    jvp = jax.jit(lambda p, v: jax.jvp(lambda q: cost(q, system, x0), (p,), (v,)))
    h = 1e-6
    rng = np.random.default_rng(1)
    directions = [np.eye(5)[i] for i in range(5)] + [rng.normal(size=5)]
    for v in directions:
        v = jnp.asarray(v)
        _, d = jvp(p0, v)
        fd = (jvp(p0 + h * v, v)[0] - jvp(p0 - h * v, v)[0]) / (2 * h)
        # central differences, h = 1e-6 on the log-gains in float64: truncation h^2 ~ 1e-12 plus
        # round-off eps |cost| / h ~ 2e-10 of the cost; atol for a gain the cost barely feels
        np.testing.assert_allclose(float(d), float(fd), rtol=1e-5, atol=1e-9)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(dtypes=("float16",)), "dtype"),
        (dict(n_steps=45, segment=10), "segment"),
        (dict(grad_modes=("sideways",)), "grad_modes"),
    ],
)
def test_bad_workload_is_a_value_error(kwargs, field):
    with pytest.raises(ValueError, match=field):
        bench.run_bench(quick=True, **kwargs)


def test_bench_is_a_cli_command():
    assert "auvjax.cli.bench" in cli.COMMAND_MODULES
    parser = cli.build_parser()
    args = parser.parse_args(["bench", "--quick", "--json", "out.json"])
    assert args.quick and args.json == "out.json" and args.func is bench_cli.run
