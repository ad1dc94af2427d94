"""Exact confidence intervals of :mod:`auvjax.analysis.statistics` against SciPy (an independent
reference, in the ``test`` extra only), float64: Clopper-Pearson two-sided intervals and one-sided
bounds of a proportion, the distribution-free order-statistic interval of a percentile, their
printed forms, bad input, and the keys ``summary.json`` carries."""

import json
import math
from fractions import Fraction

import numpy as np
import pytest
from scipy import special, stats

from auvjax.analysis import intervals as I, statistics as S, verification
from auvjax.cli import main
from auvjax.io import results
from auvjax.vehicle import AXES, FORCE_AXES

#: SciPy's binomtest finds each end of its "exact" interval by ``brentq`` with the default
#: ``xtol = 2e-12`` (absolute) and ``rtol = 4 eps``: the reference is good to about 2e-12
#: absolute, which near p ~ 1e-6 is ~1e-6 relative. Ours inverts the incomplete beta to 1e-14
#: relative (and claims 1e-12): so the comparison is at rel 1e-12 plus brentq's 2e-12 absolute.
SCIPY_ATOL = 2e-12
OUR_RTOL = 1e-12


def _pairs(count=100, seed=0, n_max=1e6):
    """Seeded (k, n): n log-uniform in [1, n_max]; every fifth pair k = 0, the next k = n."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        n = int(np.round(10 ** rng.uniform(0.0, math.log10(n_max))))
        k = 0 if i % 5 == 0 else n if i % 5 == 1 else int(rng.integers(0, n + 1))
        out.append((k, n))
    return out


def test_two_sided_interval_equals_scipy_exact():
    for k, n in _pairs():
        lo, hi = I.binomial_interval(k, n)
        ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        assert lo == pytest.approx(ref.low, rel=OUR_RTOL, abs=SCIPY_ATOL), (k, n)
        assert hi == pytest.approx(ref.high, rel=OUR_RTOL, abs=SCIPY_ATOL), (k, n)
        assert (lo == 0.0) == (k == 0) and (hi == 1.0) == (k == n), (k, n, lo, hi)
    # another level, both ends
    lo, hi = I.binomial_interval(7, 40, level=0.99)
    ref = stats.binomtest(7, 40).proportion_ci(confidence_level=0.99, method="exact")
    assert (lo, hi) == pytest.approx((ref.low, ref.high), rel=OUR_RTOL, abs=SCIPY_ATOL)


def test_one_sided_upper_equals_scipy():
    for k, n in _pairs(seed=1):
        got = I.binomial_upper(k, n)
        ref = stats.binomtest(k, n, alternative="less").proportion_ci(confidence_level=0.95)
        assert got == pytest.approx(ref.high, rel=OUR_RTOL, abs=SCIPY_ATOL), (k, n)
    got = I.binomial_upper(0, 10_000)
    # 1 - 0.05^(1/n), without the cancellation of 1 - 0.9997
    assert got == pytest.approx(-math.expm1(math.log(0.05) / 10_000), rel=1e-13)
    assert f"{got:.4e}" == "2.9953e-04"
    assert I.format_bound(got) == "3.0e-4"
    assert I.binomial_upper(10, 10) == 1.0


@pytest.mark.parametrize("n_max", [1e6, 1e7])
def test_interval_ends_solve_their_equations_to_1e_12(n_max):
    """Each end x solves its Beta equation I_x(a, b) = t; SciPy's incomplete beta (Boost's, good
    to a few eps) at our x, divided by the density, is x's own error: at most 1e-12 relative,
    n up to 1e7."""

    def rel_error(a, b, x, t, upper):
        value = special.betaincc(a, b, x) if upper else special.betainc(a, b, x)
        return abs(value - t) / (stats.beta.pdf(x, a, b) * x)

    for k, n in _pairs(40, seed=2, n_max=n_max) + [(1, 10**7), (0, 10**7), (10**7, 10**7)]:
        lo, hi = I.binomial_interval(k, n)
        if k > 0:
            assert rel_error(k, n - k + 1, lo, 0.025, False) < OUR_RTOL, (k, n)
        if k < n:
            assert rel_error(k + 1, n - k, hi, 0.025, True) < OUR_RTOL, (k, n)
            up = I.binomial_upper(k, n)
            assert rel_error(k + 1, n - k, up, 0.05, True) < OUR_RTOL, (k, n)


def _documented_ranks(n, q, level):
    """The ranks of the module docstring, by brute force over every rank with SciPy's binom:
    l the largest in [0, n] with P(B <= l - 1) <= (1 - level) / 2, u the smallest in [1, n + 1]
    with P(B >= u) <= (1 - level) / 2, then l <= k <= u for the rank k of pXX."""
    b = stats.binom(n, q / 100)
    half = (1 - level) / 2
    ranks = np.arange(n + 2)
    lower = b.cdf(ranks - 1)  # P(B <= r - 1)
    upper = b.sf(ranks - 1)  # P(B >= r)
    k = max(math.ceil(q / 100 * n), 1)
    l_rank = int(ranks[: n + 1][lower[: n + 1] <= half].max())
    u_rank = int(ranks[1:][upper[1:] <= half].min())
    return min(l_rank, k), max(u_rank, k)


@pytest.mark.parametrize("level", [0.9, 0.95, 0.99])
def test_percentile_interval_covers_the_level_with_the_documented_ranks(level):
    for n in [*range(1, 41), 120, 367, 368, 1000, 10_000]:
        for q in (50, 90, 99):
            l_rank, u_rank, coverage = I.percentile_ranks(n, q, level)
            assert (l_rank, u_rank) == _documented_ranks(n, q, level), (n, q)
            b = stats.binom(n, q / 100)
            # P(l <= B <= u - 1); l = 0 and u = n + 1 are the unbounded ends
            cover = b.cdf(u_rank - 1) - b.cdf(l_rank - 1)
            assert cover >= level - 1e-12, (n, q, cover)
            # one complementary tail sum each side: rounding only, ~1e-15
            assert coverage == pytest.approx(cover, abs=1e-12), (n, q)
            k = max(math.ceil(q / 100 * n), 1)
            assert 0 <= l_rank <= k <= u_rank <= n + 1


def test_median_of_20_by_hand():
    # B ~ Binomial(20, 1/2): P(B <= 5) = (1 + 20 + 190 + 1140 + 4845 + 15504) / 2^20
    # = 21700 / 2^20 = 0.0207 <= 0.025 and P(B <= 6) = 60460 / 2^20 = 0.0577 > 0.025, so l = 6;
    # by symmetry P(B >= 15) = 0.0207 and P(B >= 14) = 0.0577, so u = 15.
    tail = Fraction(21700, 2**20)
    assert tail <= Fraction(1, 40) < Fraction(60460, 2**20)
    l_rank, u_rank, coverage = I.percentile_ranks(20, 50)
    assert (l_rank, u_rank) == (6, 15)
    assert coverage == pytest.approx(float(1 - 2 * tail), abs=1e-15)  # 0.95861
    x = np.random.default_rng(0).permutation(np.arange(1.0, 21.0))
    assert S.percentile(x, 50) == 10.0
    assert I.percentile_interval(x, 50) == (6.0, 15.0)


def test_percentile_interval_ends_outside_the_sample_and_inf():
    x = [*range(1, 20), math.inf]  # one member never settled
    assert I.percentile_interval(x, 50) == (6.0, 15.0)
    assert I.percentile_interval(x, 90) == (15.0, math.inf)  # u = 21 = n + 1
    assert I.percentile_interval([math.inf] * 20, 50) == (math.inf, math.inf)
    # the docstring's claims: the median of n <= 5 is unbounded both ways, p99's upper end
    # is unbounded for n < 368
    assert I.percentile_interval([1.0, 2.0, 3.0, 4.0, 5.0], 50) == (-math.inf, math.inf)
    assert I.percentile_ranks(6, 50)[:2] == (1, 6)
    assert I.percentile_ranks(367, 99)[1] == 368 and I.percentile_ranks(368, 99)[1] == 368
    lo, hi = I.percentile_interval([], 50)
    assert math.isnan(lo) and math.isnan(hi)
    assert S.percentile_intervals(np.arange(1.0, 21.0), (50,)) == {"p50": [6.0, 15.0]}


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: I.binomial_interval(-1, 10), "k: must be in [0, n] = [0, 10], got -1"),
        (lambda: I.binomial_interval(11, 10), "k: must be in [0, n] = [0, 10], got 11"),
        (lambda: I.binomial_interval(0, 0), "n: must be >= 1, got 0"),
        (lambda: I.binomial_interval(1.5, 10), "k: must be an integer, got 1.5"),
        (lambda: I.binomial_interval(1, 10.5), "n: must be an integer, got 10.5"),
        (lambda: I.binomial_interval(1, "10"), "n: must be an integer, got '10'"),
        (lambda: I.binomial_interval(1, 10, 0.0), "level: must be a number in (0, 1), got 0.0"),
        (lambda: I.binomial_interval(1, 10, 1), "level: must be a number in (0, 1), got 1"),
        (lambda: I.binomial_interval(1, 10, 95), "level: must be a number in (0, 1), got 95"),
        (lambda: I.binomial_interval(1, 10, math.nan), "level: must be a number in (0, 1)"),
        (lambda: I.binomial_upper(5, 4), "k: must be in [0, n] = [0, 4], got 5"),
        (lambda: I.binomial_upper(0, -3), "n: must be >= 1, got -3"),
        (lambda: I.binomial_upper(0, 10, 1.5), "level: must be a number in (0, 1), got 1.5"),
        (lambda: I.percentile_interval([1.0, 2.0], 0), "q: must be a percentile in (0, 100)"),
        (lambda: I.percentile_interval([1.0, 2.0], 100), "q: must be a percentile in (0, 100)"),
        (lambda: I.percentile_interval([1.0], 50, 0.0), "level: must be a number in (0, 1)"),
        (lambda: I.percentile_interval([], 50, 2.0), "level: must be a number in (0, 1)"),
        (lambda: I.percentile_ranks(0, 50), "n: must be >= 1, got 0"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(call, message):
    with pytest.raises(ValueError) as err:
        call()
    assert message in str(err.value)


def test_printed_forms():
    ci = I.binomial_interval(10_000, 10_000)
    assert I.format_rate(1.0, ci) == "100.0 % [99.96, 100] %"
    stats_ = S.success_entries(10_000, 10_000)
    assert I.format_failure(stats_) == "; failure probability <= 3.0e-4 at 95 %"
    assert I.format_failure(stats_, short=True) == ", failure <= 3.0e-4"
    # with a failure the interval says it, no bound is printed
    assert I.format_failure(S.success_entries(9_999, 10_000)) == ""
    # rounded outwards: lo down, hi up
    lo, hi = I.binomial_interval(1, 2)  # 0.0126, 0.9874
    assert I.format_rate(0.5, (lo, hi)) == "50.0 % [1.25, 98.75] %"
    assert I.format_rate(0.5, (lo, hi), 0, 0) == "50 % [1, 99] %"
    assert I.format_interval([-math.inf, math.inf]) == "[-inf, inf]"
    assert I.format_bound(0.0999) == "1.0e-1"


def test_studies_and_tuning_tables_carry_the_intervals():
    """The studies' stats and tables and the tuning's held-out table, on synthetic members."""
    from auvjax.experiments import studies
    from tuning import report

    eta_d = np.zeros(6)
    n = 20
    res = {
        "diverged": np.zeros(n, bool),
        "eta_final": np.tile(eta_d, (n, 1))
        + np.linspace(0.0, 0.2, n)[:, None] * [1, 0, 0, 0, 0, 0],
        "settle_time": np.arange(1.0, n + 1.0),
        "target_set_time": np.ones(n),
        "chatter_sq": np.ones((n, 6)),
        "chatter_t": np.full(n, 4.0),
    }
    s = studies._stats(res, eta_d)
    assert s["success_rate_ci95"] == list(I.binomial_interval(n, n))
    assert s["failure_upper95"] == I.binomial_upper(0, n)
    assert s["settled_rate_ci95"] == list(I.binomial_interval(n, n))
    assert s["settling_time_s_ci95"]["p50"] == [6.0, 15.0]
    assert s["settling_time_s"]["p50"] == 10.0  # the existing key unchanged
    level = {**s, "level": 0.1, "diverged": 0}
    table = studies.mismatch_table({"results": [level], "levels": [0.1]})
    assert "| 10 % | 100 % [83.1, 100] %, failure <= 1.4e-1 |" in table  # 1 - 0.05^(1/20) = 0.139
    e, e_ci = s["final_position_error_m"]["p50"], s["final_position_error_m_ci95"]["p50"]
    assert f"{e:.3f} {I.format_interval(e_ci, '{:.3f}')}" in table
    sensing = {"methods": {m: {"stats": s} for m in studies.METHODS}}
    assert "| 10.00 [6.00, 15.00] / 18.00 [15.00, inf] |" in studies.sensing_table(sensing)
    row = {
        "success_rate": 1.0,
        **S.success_entries(n, n),
        "settle_p50_s": 10.0,
        "settle_p50_s_ci95": [6.0, 15.0],
    }
    text = report.format_table({"tuned": row})
    assert "1.000 [0.831, 1.000], failure <= 1.4e-1" in text
    assert "10.00 [6.00, 15.00]" in text


def _expected_statistics(z, eta_d):
    """The new keys of summary.json from the run's own per-member arrays (montecarlo.npz), by
    the functions themselves."""
    ok = ~z["diverged"]
    unresolved = z["verification"] == verification.UNRESOLVED
    out = S.outcomes(z["diverged"], z["settle_time"], z["target_set_time"], unresolved)
    n = ok.size
    eb = z["eta_final"] - np.asarray(eta_d)
    return {
        "success_rate": int(out.success.sum()) / n,  # an existing key, unchanged
        "success_rate_ci95": list(I.binomial_interval(int(out.success.sum()), n)),
        "failure_upper95": I.binomial_upper(n - int(out.success.sum()), n),
        "settled_rate_ci95": list(I.binomial_interval(int(out.settled.sum()), n)),
        "target_set_rate_ci95": list(I.binomial_interval(int(out.in_set.sum()), n)),
        "settling_time_s_ci95": S.percentile_intervals(z["settle_time"][ok]),
        "target_set_time_s_ci95": S.percentile_intervals(z["target_set_time"][ok]),
        "final_error_ci95": {
            "position_m": S.percentile_intervals(np.linalg.norm(eb[ok, :3], axis=1)),
            "angle_max_abs_rad": S.percentile_intervals(np.abs(eb[ok, 3:]).max(axis=1)),
            "axis_abs": {a: S.percentile_intervals(np.abs(eb[ok, i])) for i, a in enumerate(AXES)},
        },
        "peak_abs_tau_ci95": {
            a: S.percentile_intervals(z["peak_tau"][ok, i]) for i, a in enumerate(FORCE_AXES)
        },
        "settling_time_axis_s_ci95": {
            a: S.percentile_intervals(z["settle_time_axis"][ok, i]) for i, a in enumerate(AXES)
        },
    }


def test_summary_json_carries_the_intervals_of_its_own_members(tmp_path, capsys):
    # the smallest Monte Carlo of the suite (tests/test_adaptive.py), float64, over a horizon
    # long enough that some members settle
    out = tmp_path / "mc"
    argv = ["montecarlo", "--n", "4", "--chunk", "4", "--no-figures", "--quiet", "--x64"]
    assert main([*argv, "--out", str(out), "--set", "sim.t_final=20.0"]) == 0
    line = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    stats_ = summary["statistics"]
    eta_d = summary["metadata"]["config"]["target"]["eta_d"]
    with np.load(out / "montecarlo.npz") as z:
        want = _expected_statistics({k: z[k] for k in z.files if k != "metadata"}, eta_d)
    assert stats_["settling_time_s"]["p50"] is not None  # some members settled
    for key, value in want.items():
        # the same floats through JSON (inf and -inf written as null)
        assert stats_[key] == results.to_jsonable(value), key
    # the existing keys are as they were
    assert set(stats_["settling_time_s"]) == {"p50", "p90", "p99"}
    rate = I.format_rate(stats_["success_rate"], stats_["success_rate_ci95"])
    assert f"success {rate}" in line
    # all four succeed (20 s is enough here): the line gives the failure bound, 1 - 0.05^(1/4)
    assert stats_["success_rate"] == 1.0
    assert "failure probability <= 5.3e-1 at 95 %" in line
