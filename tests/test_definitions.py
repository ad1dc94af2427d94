"""The tuning report and the Monte Carlo define settling time, percentiles and the settled rate
once (:mod:`auvjax.analysis.statistics`): on the same poses, gains, horizon and step they report
the same numbers."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from auvjax import cli, config as scenario
from tuning import cost, params, report

T_FINAL, DT = 12.0, 0.01


@pytest.mark.slow
def test_tuning_report_and_monte_carlo_agree_on_the_same_members(tmp_path):
    sets = [f"sim.t_final={T_FINAL}", f"sim.dt={DT}", "settle.pos_tol=0.15", "settle.ang_tol=0.06"]
    args = ["montecarlo", "--n", "40", "--seed", "5", "--save-every", "10", "--x64", "--quiet"]
    args += ["--no-figures", "--out", str(tmp_path)]
    for s in sets:
        args += ["--set", s]
    assert cli.main(args) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())["statistics"]
    with np.load(tmp_path / "montecarlo.npz") as z:
        eta0 = z["eta0"]
        settle_mc = z["settle_time"]
    # a horizon short enough that some members are not settled yet: percentiles see inf
    assert 0 < np.isfinite(settle_mc).sum() < len(settle_mc)

    cfg = scenario.load_config(overrides=sets)
    system = scenario.build_system(cfg, jnp.float64)
    settings = tuning.settings({"cost.t_final": T_FINAL, "cost.dt": DT, "cost.segment": 20})
    problem = tuning.make_problem(
        system, params.space_of(settings), cost.settings_of(settings.cost, cfg.settle)
    )
    theta = tuning.initial_theta(problem)
    # member by member: the tuning's evaluation program (batch-last, the tuning's monitors)
    # gives the Monte Carlo's settling times (its batch program and monitors)
    r = problem.programs.evaluate(theta, jnp.asarray(eta0), None)
    # settling times are sample instants k dt on both sides: the float64 round-off of k dt
    # (~1e-15 at 12 s) unless round-off moves a crossing by a step (which 1e-9 would not pass)
    np.testing.assert_allclose(np.asarray(r.settle_time), settle_mc, rtol=0, atol=1e-9)
    assert np.array_equal(np.asarray(r.settled), np.isfinite(settle_mc))
    # the sample tells the percentile definitions apart (numpy's "higher" rank differs)
    done = np.sort(settle_mc)
    assert any(
        np.percentile(done, q, method="higher") != np.percentile(done, q, method="inverted_cdf")
        for q in (50, 90)
    )
    fig = report.evaluate(problem, theta, jnp.asarray(eta0))
    for q in (50, 90):
        mc = summary["settling_time_s"][f"p{q}"]
        tu = fig[f"settle_p{q}_s"]
        # summary.json writes a never-settled inf as null, the report as None
        assert (tu is None) == (mc is None), (q, tu, mc)
        # percentiles pick sample instants k dt: float64 round-off of k dt (~1e-15 at 12 s)
        assert tu is None or abs(tu - mc) < 1e-9, (q, tu, mc)
    assert fig["success_rate"] == summary["settled_rate"]
    assert fig["diverged"] == 0
