"""Rare failures: subset simulation against probabilities known in closed form (a linear limit
state's Phi(-beta), a series system of two), its interval's coverage over seeds, the map from
standard normals to the worst-case set against that set's own draws, and the closed loop's
failure probability against plain Monte Carlo."""

import json
import math

import jax
import numpy as np
import pytest
from scipy import stats

from auvjax.analysis import rare
from auvjax.cli import main
from tuning import config as tconfig, cost, report, run as runs, worst

DIM = 8
#: Seeds of the repeated estimates: the spread of 40 estimates of a c.o.v. near 0.25 is known
#: to about 0.25 / sqrt(2 * 40) = 11 % of itself; their mean to 0.25 / sqrt(40) = 4 %.
SEEDS = range(40)


def _phi_tail(beta: float) -> float:
    """P(N(0, 1) > beta), from the complementary error function (not from the code tested)."""
    return 0.5 * math.erfc(beta / math.sqrt(2.0))


def _linear(beta):
    a = np.arange(1.0, DIM + 1.0)  # an oblique direction: no axis is special
    a /= np.linalg.norm(a)
    return lambda x: beta - x @ a


@pytest.mark.parametrize("beta", [3.09, 4.265])  # P about 1e-3 and 1e-5
def test_linear_limit_state_estimate_spread_and_coverage(beta):
    """Over 40 seeds: the mean estimate within 15 % of Phi(-beta) (4 standard errors of the
    mean, plus the method's small bias from the random thresholds), the reported c.o.v. within
    a factor 1.5 of the estimates' spread, and at least 80 % of the 95 % intervals covering
    the truth (the Au-Beck c.o.v. ignores the levels' correlation, so it runs a little low)."""
    truth = _phi_tail(beta)
    runs_ = [rare.subset_simulation(_linear(beta), DIM, n=1000, p0=0.1, seed=s) for s in SEEDS]
    est = np.array([r["probability"] for r in runs_])
    assert all(r["converged"] for r in runs_)
    assert abs(est.mean() / truth - 1) < 0.15, (est.mean(), truth)
    spread = est.std(ddof=1) / est.mean()
    cov = np.mean([r["cov"] for r in runs_])
    assert 1 / 1.5 < cov / spread < 1.5, (cov, spread)
    cover = np.mean([r["interval"][0] <= truth <= r["interval"][1] for r in runs_])
    assert cover >= 0.8, cover
    # fewer evaluations than plain Monte Carlo needs for the same c.o.v., (1 - p) / (p cov^2)
    assert max(r["evaluations"] for r in runs_) * 3 < (1 - truth) / (truth * cov**2)
    # the levels: thresholds fall to 0, each intermediate level keeps a fraction p0 (a little
    # more where rejected proposals repeat a state at the threshold)
    lv = runs_[0]["levels"]
    assert [row["threshold"] for row in lv] == sorted(
        (row["threshold"] for row in lv), reverse=True
    )
    assert lv[-1]["threshold"] == 0.0 and all(0.1 <= row["p"] < 0.12 for row in lv[:-1])


def test_two_failure_regions_are_both_found():
    """A series system, fails where x0 > beta or x1 < -beta: P = 1 - (1 - Phi(-beta))^2. A
    sampler whose chains stayed in one region would see half of it."""
    beta = 3.5
    truth = 1 - (1 - _phi_tail(beta)) ** 2

    def g(x):
        return np.minimum(beta - x[:, 0], beta + x[:, 1])

    est = [rare.subset_simulation(g, DIM, n=2000, seed=s)["probability"] for s in range(20)]
    assert abs(np.mean(est) / truth - 1) < 0.2, (np.mean(est), truth)


def test_nan_is_a_failure_and_an_unreached_level_is_flagged():
    beta = 2.5

    def g(x):  # a rollout that breaks down (NaN) where x0 > beta
        return np.where(x[:, 0] > beta, np.nan, 1.0 + np.abs(x[:, 1]))

    r = rare.subset_simulation(g, 3, n=2000, seed=1)
    assert abs(r["probability"] / _phi_tail(beta) - 1) < 0.3 and r["converged"]
    deep = rare.subset_simulation(_linear(6.0), DIM, n=200, seed=0, max_levels=2)
    assert not deep["converged"] and len(deep["levels"]) == 3


@pytest.mark.parametrize("n, p0", [(1000, 0.0), (1000, 1.0), (1000, 0.3), (15, 0.1), (5, 0.1)])
def test_bad_settings_are_refused(n, p0):
    with pytest.raises(ValueError, match="rare:"):
        rare.subset_simulation(_linear(3.0), DIM, n=n, p0=p0)


def test_normals_map_to_the_sets_own_distribution():
    """tuning.worst.from_normal of N(0, I) against tuning.worst.draw of the same set (shell
    poses, a current box, plant factors): every coordinate and the distance agree in
    distribution (two-sample Kolmogorov-Smirnov, p > 1e-4 each), every case lies in the set."""
    space = worst.make_space(
        [8.0, 0.0, 5.0, 0.2, 0.15, 0.2],
        [1.0, 8.0],
        0.3,
        [-0.2, 0.0, -0.1],
        [0.3, 0.4, 0.1],
        tconfig.Perturb(),
    )
    n = 20000
    xi = np.random.default_rng(0).standard_normal((n, worst.normal_dim(space)))
    a = np.asarray(worst.from_normal(space, jax.numpy.asarray(xi)))
    b = np.asarray(worst.draw(space, jax.random.PRNGKey(3), n, jax.numpy.float64))
    assert a.shape == b.shape == (n, space.dim)
    np.testing.assert_allclose(
        np.asarray(worst.project(space, jax.numpy.asarray(a))), a, atol=1e-12
    )
    cols = [a[:, i] for i in range(space.dim)], [b[:, i] for i in range(space.dim)]
    dist = [np.linalg.norm(m[:, :3] - np.asarray(space.eta_d[:3]), axis=1) for m in (a, b)]
    for i, (u, v) in enumerate(zip(cols[0] + [dist[0]], cols[1] + [dist[1]], strict=True)):
        assert stats.ks_2samp(u, v).pvalue > 1e-4, i


def _falsification_problem(t_reach=20.0):
    from auvjax import config as scenario

    cfg = scenario.load_config(
        None,
        [
            "actuators.thrusters=odin",
            "current.velocity=[0.3,0.1,0.0]",
            f"tuning.worst.t_reach={t_reach}",
        ],
    )
    system = scenario.build_system(cfg, jax.numpy.float64)
    space = worst.make_space(cfg.target.eta_d, cfg.tuning.poses.distance, cfg.tuning.poses.angle)
    cs = cost.settings_of(cfg.tuning.cost, cfg.settle, cfg.sim)
    return worst.make_problem(system, cs, "robustness", space, 0, t_reach)


@pytest.mark.slow
def test_closed_loop_failure_probability_agrees_with_plain_monte_carlo(tmp_path):
    """The falsification scenario (ODIN thrusters, a 0.3 m/s current, 'within 20 s enter the
    ball and stay'), where failures occur at about 2e-2: subset simulation of 500 rollouts per
    level against plain Monte Carlo of 10,000 through the same program, within three combined
    standard errors on the log scale; the least robust failures re-simulate below zero; and
    the command writes the same into rare.json."""
    problem = _falsification_problem()
    res = runs.failure_probability(problem, 500, seed=1, brute=10000)
    est, brute = res.estimate, res.brute
    k = brute["failures"]
    assert 50 < k < 1000, k  # the scenario is where the docstring says
    p_mc = k / brute["n"]
    se = math.sqrt(est["cov"] ** 2 + (1 - p_mc) / k)
    assert abs(math.log(est["probability"] / p_mc)) < 3 * se, (est["probability"], p_mc, se)
    assert est["evaluations"] * 5 < brute["n"]
    entry = report.rare_entry(problem, res)
    checked = entry["subset"]["resimulated"]
    assert len(checked) == report.RARE_RESIMULATED and all(c["confirmed"] for c in checked)
    for c in checked:  # float64 search against the stored trajectory's float64 NumPy margin
        assert abs(c["resimulated"] - c["robustness"]) < 1e-9
    out = tmp_path / "rare"
    status = main(
        [
            "worst", "--objective", "robustness", "--rare", "500", "--brute", "2000",
            "--seed", "1", "--x64", "--no-progress", "--out", str(out),
            "--set", "actuators.thrusters=odin", "--set", "current.velocity=[0.3,0.1,0.0]",
        ]
    )  # fmt: skip
    assert status == 0
    doc = json.loads((out / "rare.json").read_text())
    assert doc["subset"]["probability"] == pytest.approx(est["probability"], rel=1e-12)
    assert doc["brute"]["n"] == 2000 and doc["t_reach"] == 20.0
    assert (out / "rare.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--rare", "100"], "--rare: needs --objective robustness"),
        (["--objective", "robustness", "--brute", "10"], "--brute: only with --rare"),
        (["--objective", "robustness", "--rare", "100", "--p0", "0.3"], "--p0"),
        (["--objective", "robustness", "--rare", "100", "--campaign", "2"], "--rare: not with"),
        (["--objective", "robustness", "--rare", "1"], "--rare: must be >= 2"),
    ],
)
def test_bad_rare_options_end_in_one_line(extra, message, tmp_path, capsys):
    assert main(["worst", "--out", str(tmp_path), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
