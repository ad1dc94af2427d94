"""``auvjax basin``: the bracket invariant against plain rollouts, settling throughout, the
confirmation and the re-search after it (on a synthetic non-monotone ray and on the real run),
the sampled volume's interval, the Lyapunov level against the NumPy reference, and bad input.
Float64 (conftest), ODIN thrusters, a short horizon and few directions."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import batch, config
from auvjax.analysis import rays
from auvjax.analysis.intervals import binomial_interval
from auvjax.cli import main
from auvjax.config import monitor_spec
from auvjax.experiments import basin
from tests import reference

#: A scenario small enough to run in seconds: 10 s horizon, 2 s settling window.
SETTINGS = [
    'actuators.thrusters="odin"',
    "sim.dt=0.02",
    "sim.t_final=10.0",
    "basin.hold=2.0",
    "basin.distance_max=20.0",
    "basin.angle_per_m=0.1",
    "basin.directions=4",
    "basin.section_rays=2",
    "basin.samples=12",
    "basin.section_grid=3",
    "basin.bisection=8",
    "basin.newton=1",
    "basin.lyapunov_rounds=2",
]
WIDTH = 6  # directions + section rays: every batch has this shape (one program)
#: V(0) of the JAX implementation against the NumPy reference, relative.
V_RTOL = 1e-10


def _args(out, extra=()):
    args = ["basin", "--out", str(out), "--no-progress", "--no-figures"]
    for s in (*SETTINGS, *extra):
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("basin")
    assert main(_args(out)) == 0
    summary = json.loads((out / "basin.json").read_text())
    with np.load(out / "basin.npz") as z:
        arrays = {k: z[k] for k in z.files}
    cfg = config.load_config(None, SETTINGS)
    return summary, arrays, cfg, basin.programs(cfg, jnp.float64)


def _plain_settled(cfg, p, u, s):
    """Settled by the existing batch rollout and its settling monitor, no basin code but the
    start map."""
    eta0, nu0 = basin.starts(p.space, u, s)
    x0 = batch.initial_states(p.system, jnp.asarray(eta0), jnp.asarray(nu0))
    n = config.n_steps(cfg)
    _, summ = batch.rollout_batch(
        p.system,
        x0,
        cfg.sim.dt,
        n,
        sim=config.sim_of(cfg, save_every=n),
        store=False,
        monitors=monitor_spec(cfg, jnp.float64),
    )
    ball = np.asarray(summ.monitors[0].ball)
    return ~np.asarray(summ.diverged) & (ball <= p.t_from + 0.5 * cfg.sim.dt)


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_bracket_invariant_against_plain_rollouts(run):
    summary, arrays, cfg, p = run
    fin = ~arrays["throughout"]
    assert fin.any()
    u = arrays["directions"][fin]
    lo, hi = arrays["lo"][fin], arrays["hi"][fin]
    assert np.all(lo < hi) and np.all(lo <= arrays["s_star"][fin])
    # every bisection round halves the bracket (Newton rounds only shrink it further); one the
    # re-search confirmed (or last tried) is narrow relative to the margin instead
    narrow = np.array([rays.narrow(a, b, 0.02) for a, b in zip(lo, hi, strict=True)])
    assert np.all((hi - lo <= 20.0 / 2**8 * (1 + 1e-12)) | narrow)
    assert np.all(arrays["s_star"][fin] <= hi)
    assert np.all(_plain_settled(cfg, p, u, lo))
    assert not np.any(_plain_settled(cfg, p, u, hi))


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_settles_throughout_reported_with_the_range(run):
    summary, arrays, cfg, p = run
    u = np.zeros((WIDTH, p.space.dim))
    u[:, 0] = 1.0  # 5 cm north of the target, at rest: settles
    s_max = 0.05
    found = basin.search(p, u, s_max, bisection=2, newton=0)
    assert np.all(found["throughout"])
    assert np.all(found["lo"] == s_max) and np.all(found["hi"] == s_max)
    conf = basin.confirm(p, u, found, 0.02, s_max, chunk=WIDTH)
    found, conf = basin.research(None, found, conf, 0.02, rounds=0)
    rows = basin._per_direction(u, found, conf, p.space, s_max, 0.02)
    assert all(r["status"] == "settles_throughout" for r in rows)
    assert all(r["critical_distance"] is None and r["range"] == [0.0, s_max] for r in rows)
    assert all(r["confirmation"] == "confirmed" for r in rows)


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_confirmation_resimulates_both_sides(run):
    summary, arrays, cfg, p = run
    rows = summary["directions"]["rows"]
    fin = ~arrays["throughout"][:WIDTH]
    u = arrays["directions"]
    found = {k: arrays[k] for k in ("s_star", "throughout")}
    conf = basin.confirm(p, u, found, 0.02, 20.0, chunk=WIDTH)
    inside = basin.evaluate(p, u, 0.98 * arrays["s_star"], chunk=WIDTH)["settled"]
    outside = basin.evaluate(p, u, 1.02 * arrays["s_star"], chunk=WIDTH)["settled"]
    np.testing.assert_array_equal(conf["inside_settles"][fin], inside[fin])
    np.testing.assert_array_equal(conf["outside_settles"][fin], outside[fin])
    for i, r in enumerate(rows):
        assert r["confirmation"].startswith("confirmed" if conf["confirmed"][i] else "unconf")
    # what the run reports confirmed (after its re-search) settles at 0.98 s* and not at 1.02 s*
    # by plain re-simulation; the rows say so, and which crossing it is where the ray is not
    # monotone
    ok = fin & arrays["confirmed"][:WIDTH]
    s_ok = arrays["s_star"][:WIDTH][ok]
    assert np.all(_plain_settled(cfg, p, u[:WIDTH][ok], 0.98 * s_ok))
    assert not np.any(_plain_settled(cfg, p, u[:WIDTH][ok], 1.02 * s_ok))
    for i, r in enumerate(rows):
        assert r["confirmation"].startswith("confirmed" if arrays["confirmed"][i] else "unconf")
        assert r["inside_settles"] and not r["outside_settles"] or not arrays["confirmed"][i]
        assert r["non_monotone"] == bool(arrays["non_monotone"][i])
        assert r["research_rounds"] == int(arrays["research_rounds"][i])
        if r["non_monotone"] and arrays["confirmed"][i]:
            assert "the nearest crossing that holds" in r["confirmation"]
    d = summary["directions"]
    assert d["research_rounds_used"] <= cfg.basin.confirm_rounds
    ends = ("settles_beyond", "exhausted", "rounds_out")
    assert d["unconfirmed_finite"] == sum(d[f"unconfirmed_{k}"] for k in ends)
    # a claimed critical distance at half the true one settles outside too: unconfirmed
    half = dict(found, s_star=np.where(fin, 0.5 * arrays["lo"], arrays["s_star"]))
    bad = basin.confirm(p, u, half, 0.02, 20.0, chunk=WIDTH)
    assert not np.any(bad["confirmed"][fin])
    assert (
        summary["directions"]["confirmed_finite"] + summary["directions"]["unconfirmed_finite"]
        == summary["directions"]["finite"]
    )


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_research_with_rollouts_ends_at_a_crossing_plain_rollouts_confirm(run):
    summary, arrays, cfg, p = run
    u = arrays["directions"]
    found = basin.search(p, u, 20.0, bisection=8, newton=0)
    fin = ~found["throughout"]
    # a claimed critical distance at half the bracket's lo fails (the outside start settles):
    # the re-search goes above it to the search's own bracket and confirms a crossing there
    half = dict(found, s_star=np.where(fin, 0.5 * found["lo"], found["s_star"]))
    conf = basin.confirm(p, u, half, 0.02, 20.0, chunk=WIDTH)
    assert not np.any(conf["confirmed"][fin])

    def ev(idx, s):
        return basin.evaluate(p, u[idx], s, chunk=WIDTH)

    f, c = basin.research(ev, half, conf, 0.02, rounds=8)
    assert np.all(c["confirmed"][fin]) and 0 < c["rounds_used"] <= 8
    s = f["s_star"][fin]
    assert np.all(_plain_settled(cfg, p, u[fin], 0.98 * s))
    assert not np.any(_plain_settled(cfg, p, u[fin], 1.02 * s))
    assert np.all(_plain_settled(cfg, p, u[fin], f["lo"][fin]))
    assert not np.any(_plain_settled(cfg, p, u[fin], f["hi"][fin]))
    assert np.all((found["lo"][fin] <= f["lo"][fin]) & (f["hi"][fin] <= found["hi"][fin]))


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_volume_interval_is_binomial_of_the_counts(run):
    summary, arrays, cfg, p = run
    v = summary["volume"]
    k = int(arrays["sample_settled"].sum())
    assert v["settled"] == k and v["samples"] == arrays["sample_s"].size
    assert v["fraction_ci95"] == list(binomial_interval(k, v["samples"]))
    assert v["volume_scaled"] == pytest.approx(v["fraction"] * basin.ball_volume(p.space.dim, 20.0))
    assert np.all(arrays["sample_s"] <= 20.0)


def _reference_v0(p, u, s):
    eta0, nu0 = basin.starts(p.space, u, s)
    c = reference.paper_controller()
    par = reference.odin_params()
    return np.array(
        [
            reference.lyapunov(par, c, e, n, -c["k_filt"] * (e - c["eta_d"]))
            for e, n in zip(eta0, nu0, strict=True)
        ]
    )


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_lyapunov_level_property_with_the_reference_v(run):
    summary, arrays, cfg, p = run
    v_ref = _reference_v0(p, arrays["pool_u"], arrays["pool_s"])
    np.testing.assert_allclose(arrays["pool_v0"], v_ref, rtol=V_RTOL)
    # the pool's outcomes are those of the search, the samples and the section
    n_s = arrays["sample_s"].size
    np.testing.assert_array_equal(
        arrays["pool_good"][-n_s - 9 : -9],
        arrays["sample_settled"] & (arrays["sample_v_increase_count"] == 0),
    )
    good = arrays["pool_good"]
    ly = summary["lyapunov"]
    # the level is one of the starts' V(0): compared with the reference's to its tolerance
    level = -np.inf if ly["level"] is None else ly["level"] * (1 + V_RTOL)
    assert np.all(good[v_ref <= level])
    assert ly["count"] == int(np.sum(v_ref <= level))
    if not ly["limited_by_samples"]:
        # the next start above the level is bad: the level cannot be raised
        assert not good[v_ref > level][np.argmin(v_ref[v_ref > level])]
    # the sublevel set's ray fraction: V(0) reaches the level at each direction's radius
    r_lo, r_hi = ly["sublevel_radius_range"]
    assert 0.0 <= r_lo <= r_hi <= 20.0
    v_samples = _reference_v0(p, arrays["sample_u"], arrays["sample_s"])
    k = int(np.sum(v_samples <= level))
    assert ly["samples_below_level"] == k
    assert ly["fraction_ci95"] == list(binomial_interval(k, n_s))


@pytest.mark.slow
@pytest.mark.xdist_group("basin")  # one worker builds the module's run
def test_pitch_singularity_is_refused_not_nan(run):
    summary, arrays, cfg, p = run
    u = np.zeros((WIDTH, p.space.dim))
    u[:, 4] = 1.0  # pure pitch offset; target pitch 0.15 rad, 0.1 rad per unit distance
    s = np.array([1.0, 14.0, 14.5, 15.0, 16.0, 30.0])
    ev = basin.evaluate(p, u, s, tangent=True)
    assert np.all(np.isfinite(ev["margin"]))
    refused = 0.15 + 0.1 * s >= np.pi / 2 - 1e-2
    np.testing.assert_array_equal(ev["cause"][refused], 1)
    assert not np.any(ev["settled"][refused])


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["basin.directions=0"], "basin.directions"),
        (["basin.distance_max=-1"], "basin.distance_max"),
        (["basin.hold=10.0"], "basin.hold"),
        (["basin.confirm_margin=1.5"], "basin.confirm_margin"),
        (["basin.samples=0"], "basin.samples"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path, capsys, extra, needle):
    status = main(_args(tmp_path / "o", extra))
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and err.startswith("auvjax: error: ") and needle in err
    assert not (tmp_path / "o" / "basin.json").exists()


# ---- the re-search after a failed confirmation, on synthetic rays (no rollout) -----------------


def _stub(settled, calls=None):
    """An ``ev`` for :func:`basin.research` from an indicator ``settled(s)``; records each
    round's (idx, s) in ``calls``."""

    def ev(idx, s):
        if calls is not None:
            calls.append((np.asarray(idx), np.asarray(s)))
        ok = np.array([settled(x) for x in s], bool)
        return {
            "settled": ok,
            "cause": np.where(ok, 0, 3),
            "settle_time": np.where(ok, 1.0, np.inf),
        }

    return ev


def _synthetic(settled, s_max, bisection, margin):
    """What :func:`basin.search` and :func:`basin.confirm` give for one ray with the indicator
    ``settled``: bisection in [0, s_max], then the pair (1 -+ margin) s*."""
    ev = _stub(settled)
    s = np.array([s_max])
    e = ev(None, s)
    zero = {"v_increase_count": np.zeros(1, int)}
    rounds, lo, hi = [dict(e, s=s, **zero)], np.zeros(1), s.copy()
    for _ in range(bisection):
        mid = 0.5 * (lo + hi)
        e = ev(None, mid)
        rounds.append(dict(e, s=mid, **zero))
        lo, hi = np.where(e["settled"], mid, lo), np.where(e["settled"], hi, mid)
    s_star = 0.5 * (lo + hi)
    found = {
        "lo": lo,
        "hi": hi,
        "s_star": s_star,
        "throughout": rounds[0]["settled"].copy(),
        "cause_hi": np.full(1, 3),
        "settle_time_lo": np.ones(1),
        "newton_steps": np.zeros(1, int),
        "rounds": rounds,
    }
    a, b = ev(None, (1 - margin) * s_star), ev(None, (1 + margin) * s_star)
    conf = {
        "inside_settles": a["settled"],
        "outside_settles": b["settled"],
        "confirmed": a["settled"] & ~b["settled"],
        "s_inside": (1 - margin) * s_star,
        "s_outside": (1 + margin) * s_star,
        "inside_cause": a["cause"],
        "outside_cause": b["cause"],
        "inside_settle_time": a["settle_time"],
        "outside_settle_time": b["settle_time"],
    }
    return found, conf


@pytest.mark.parametrize(
    ("settled", "s_max", "margin", "crossing", "search_crossing"),
    [
        # the search lands in a settling island (4, 4.05) narrower than the margin: the inside
        # start fails, the re-search goes below it and confirms the crossing at 3
        (lambda s: s < 3 or 4 < s < 4.05, 8.05, 0.02, 3.0, 4.05),
        # the search finds 3, but the ray settles again from 3.05: the outside start settles, the
        # re-search goes above it and confirms the crossing at 5
        (lambda s: s < 3 or 3.05 < s < 5, 6.0, 0.02, 5.0, 3.0),
        # settled = s < 3 or 4 < s < 5: at a margin of 0.3 the crossing at 5 fails inside (3.5),
        # the one at 3 confirms (2.1 settles, 3.9 does not)
        (lambda s: s < 3 or 4 < s < 5, 9.0, 0.3, 3.0, 5.0),
    ],
)
@pytest.mark.parametrize("width", [None, 16])
def test_research_ends_confirmed_at_a_true_crossing(
    settled, s_max, margin, crossing, search_crossing, width
):
    found, conf = _synthetic(settled, s_max, 10, margin)
    assert abs(found["s_star"][0] - search_crossing) < s_max / 2**10
    assert not conf["confirmed"][0]
    calls = []
    f, c = basin.research(_stub(settled, calls), found, conf, margin, rounds=16, width=width)
    lo, hi, s_star = f["lo"][0], f["hi"][0], f["s_star"][0]
    assert c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "confirmed"
    # a true crossing: settled at lo, not at hi, narrow around s*, confirmed by the indicator
    assert settled(lo) and not settled(hi) and lo <= s_star <= hi
    assert rays.narrow(lo, hi, margin) and lo <= crossing <= hi
    assert settled((1 - margin) * s_star) and not settled((1 + margin) * s_star)
    # seen non-monotone, one round per call, the search's estimate kept
    assert c["non_monotone"][0] and c["research_rounds"][0] == c["rounds_used"] == len(calls)
    assert f["search_s_star"][0] == found["s_star"][0]
    assert not c["scanned"][0]
    if width is not None:
        # several starts a call, never more than the width, the pair among the last call's
        assert all(idx.size <= width and np.all(idx == 0) for idx, _ in calls)
        assert max(idx.size for idx, _ in calls) > 2
        assert np.isclose(calls[-1][1], (1 - margin) * s_star).any()
        return
    # every call: one midpoint strictly inside a bracket or one confirmation pair (1 -+ m) s*
    assert all(idx.size in (1, 2) and np.all(idx == 0) for idx, _ in calls)
    pair = calls[-1][1]
    np.testing.assert_allclose(pair, [(1 - margin) * s_star, (1 + margin) * s_star])


def test_research_bracket_invariant_every_round():
    """Each round's point is the midpoint of a bracket of evaluated starts, settled at lo and
    not at hi (a pair: (1 -+ m) times that of a narrow one)."""
    island = lambda s: s < 3 or 4 < s < 4.05  # noqa: E731
    found, conf = _synthetic(island, 8.05, 10, 0.02)
    calls = []
    basin.research(_stub(island, calls), found, conf, 0.02, rounds=16)
    seen = [0.0, *(float(r["s"][0]) for r in found["rounds"])]
    seen += [float(conf["s_inside"][0]), float(conf["s_outside"][0])]
    assert len(calls) > 3
    for _, s in calls:
        mid = s[0] if s.size == 1 else s[0] / 0.98
        brackets = [
            (lo, hi)
            for lo in seen
            for hi in seen
            if island(lo) and not island(hi) and lo < hi and np.isclose(0.5 * (lo + hi), mid)
        ]
        assert brackets, s
        assert s.size == 1 or any(rays.narrow(lo, hi, 0.02) for lo, hi in brackets)
        seen += [float(x) for x in s]


def test_candidates_nearest_first_the_scan_grid_and_the_bisection_points():
    s = [0.0, 2.0, 3.5, 4.5, 6.0, 10.0]
    ok = [True, True, False, True, False, False]
    assert rays.candidates(s, ok) == [(2.0, 3.5), (4.5, 6.0)]
    # a bracket tried is skipped, and so are the brackets that starts evaluated in it later give
    assert rays.candidates([*s, 2.5, 2.7], [*ok, True, False], [(2.0, 3.5)]) == [(4.5, 6.0)]
    # once a crossing confirmed, only nearer ones; none starting at or past the scan's end
    assert rays.candidates(s, ok, below=4.5) == [(2.0, 3.5)]
    assert rays.candidates(s, ok, upto=4.5) == [(2.0, 3.5)]
    assert rays.crossings([0.0, 1.0, 1.0, 2.0, 3.0], [True, False, True, False, True]) == [
        (0.0, 1.0),
        (1.0, 2.0),
    ]
    assert rays.narrow(100.0, 101.0, 0.02) and not rays.narrow(100.0, 101.5, 0.02)
    assert not rays.narrow(0.0, 1e-9, 0.02)
    # the scan: ascending, ratio 1 + 0.75 m (below 1 + m), from s_from up to s_to exactly;
    # neighbouring grid starts are narrow after one bisection
    g = rays.scan_grid(50.0, 208.0, 0.02)
    assert g[-1] == 208.0 and 50.0 <= g[0] < 50.0 * 1.015
    np.testing.assert_allclose(g[1:] / g[:-1], 1.015)
    assert all(rays.narrow(a, 0.5 * (a + b), 0.02) for a, b in zip(g[:-1], g[1:], strict=True))
    # the bisection points of a wide bracket: coarsest first, down to narrow sub-brackets
    assert rays.dyadic(0.0, 8.0, 0.02, 3) == [4.0, 2.0, 6.0]
    assert rays.dyadic(100.0, 104.0, 0.02, 100) == [102.0, 101.0, 103.0]


def test_research_reports_settles_beyond_exhausted_and_rounds_out_honestly():
    # the ray settles again past the range's end (6, which fails) up to the scan's end (6.24):
    # no crossing holds at 2 %, it settles at every start sampled beyond its pocket
    beyond = lambda s: s < 3 or 3.04 < s < 5.99 or s > 6.01  # noqa: E731
    found, conf = _synthetic(beyond, 6.0, 10, 0.02)
    f, c = basin.research(_stub(beyond), found, conf, 0.02, rounds=16, width=16)
    assert not c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "settles_beyond"
    assert c["scanned"][0] and c["non_monotone"][0] and f["lo"][0] <= f["s_star"][0] <= f["hi"][0]
    assert 6.0 <= c["last_failing"][0] <= 6.01 and c["scan_end"] == 6.0 * 1.04
    text = basin.confirmation_text(c, 0, 0.02)
    assert "settles at every sampled start beyond its last failing one" in text
    # one start a round: the scan does not end within the rounds
    f, c = basin.research(_stub(beyond), found, conf, 0.02, rounds=16)
    assert basin.OUTCOMES[c["outcome"][0]] == "rounds_out" and c["rounds_used"] == 16
    # pockets at the margin's scale around both crossings (121.6 and 124.5): each one's pair
    # fails, the other is then tried already, and the scan of [60.8, 208] finds no other
    pockets = lambda s: s < 121.6 or 123.9 < s < 124.5  # noqa: E731
    found, conf = _synthetic(pockets, 200.0, 10, 0.02)
    calls = []
    f, c = basin.research(_stub(pockets, calls), found, conf, 0.02, rounds=16, width=16)
    assert not c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "exhausted"
    assert c["non_monotone"][0] and c["scanned"][0] and c["rounds_used"] == len(calls) <= 10
    text = basin.confirmation_text(c, 0, 0.02)
    assert text.startswith("unconfirmed (non-monotone)")
    assert "the ray alternates between settling and failing" in text
    # the scan's starts: the grid from half the nearest failing start, up to 1.04 s_max
    s = np.concatenate([x for _, x in calls])
    assert np.all(s <= 208.0 * (1 + 1e-12)) and np.isclose(s, 208.0).any() and s.min() > 60.0
    # too few rounds: unconfirmed, with the last pair that failed (the search's here)
    island = lambda s: s < 3 or 4 < s < 4.05  # noqa: E731
    found, conf = _synthetic(island, 8.05, 10, 0.02)
    f, c = basin.research(_stub(island), found, conf, 0.02, rounds=2)
    assert not c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "rounds_out"
    assert c["rounds_used"] == 2 and f["s_star"][0] == found["s_star"][0]
    assert basin.confirmation_text(c, 0, 0.02).startswith("unconfirmed (non-monotone)")
    # 0 rounds: the confirmation alone, no call
    f, c = basin.research(None, found, conf, 0.02, rounds=0)
    assert not c["confirmed"][0] and c["rounds_used"] == 0


def test_research_scan_finds_the_one_crossing_that_holds_at_the_margin():
    """Along this ray the crossings the search and its confirmation bracket (121.6, 124.5) are
    pockets narrower than 2 % and fail; the one crossing that holds at 2 %, 80, lies in a
    failing band the search never sampled: only the scan brackets it."""
    band = lambda s: s < 80 or 90 < s < 121.6 or 123.9 < s < 124.5  # noqa: E731
    found, conf = _synthetic(band, 200.0, 10, 0.02)
    assert not conf["confirmed"][0] and found["s_star"][0] > 121
    calls = []
    f, c = basin.research(_stub(band, calls), found, conf, 0.02, rounds=16, width=16)
    lo, hi, s_star = f["lo"][0], f["hi"][0], f["s_star"][0]
    assert c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "confirmed"
    assert c["scanned"][0] and c["non_monotone"][0] and c["nearer_untried"][0] == 0
    assert band(lo) and not band(hi) and lo <= 80.0 <= hi and rays.narrow(lo, hi, 0.02)
    assert band(0.98 * s_star) and not band(1.02 * s_star)
    assert all(idx.size <= 16 for idx, _ in calls) and c["rounds_used"] == len(calls) <= 12
    assert "found by the scan" in basin.confirmation_text(dict(c, lo=f["lo"]), 0, 0.02)


def test_research_confirms_a_crossing_past_s_max():
    """s_max = 6 fails, in a pocket; the crossings at 3 and 5.95 fail their pairs (3.06 and
    6.07 settle); the ray fails again from 6.2, past the range: the scan, up to 6.24, brackets
    that crossing, and its pair (6.08, 6.33) confirms it."""
    past = lambda s: s < 3 or 3.04 < s < 5.95 or 6.0 < s < 6.2  # noqa: E731
    found, conf = _synthetic(past, 6.0, 10, 0.02)
    assert not conf["confirmed"][0]
    f, c = basin.research(_stub(past), found, conf, 0.02, rounds=24, width=16)
    lo, hi, s_star = f["lo"][0], f["hi"][0], f["s_star"][0]
    assert c["confirmed"][0] and basin.OUTCOMES[c["outcome"][0]] == "confirmed"
    assert 6.0 < lo <= 6.2 <= hi and rays.narrow(lo, hi, 0.02) and c["scanned"][0]
    assert past(0.98 * s_star) and not past(1.02 * s_star)
    text = basin.confirmation_text(dict(c, lo=f["lo"], s_star=f["s_star"]), 0, 0.02)
    assert "past s_max = 6" in text


def test_research_prefers_the_nearest_crossing_that_confirms():
    """The search's crossing (10) confirms, but a start simulated elsewhere along the ray (the
    Lyapunov estimate's round at 3.5, passed as ``extra``) fails nearer: the crossing below it
    that confirms (3) is the one reported, the farther one only while none nearer holds."""
    two = lambda s: s < 3 or 4 < s < 10  # noqa: E731
    found, conf = _synthetic(two, 12.0, 10, 0.02)
    assert conf["confirmed"][0] and abs(found["s_star"][0] - 10.0) < 0.02
    e = _stub(two)(None, np.array([3.5]))
    extra = [dict(e, s=np.array([3.5]), v_increase_count=np.zeros(1, int))]
    f, c = basin.research(_stub(two), found, conf, 0.02, rounds=16, width=8, extra=extra)
    lo, hi, s_star = f["lo"][0], f["hi"][0], f["s_star"][0]
    assert c["confirmed"][0] and lo <= 3.0 <= hi and rays.narrow(lo, hi, 0.02)
    assert two(0.98 * s_star) and not two(1.02 * s_star) and c["non_monotone"][0]
    assert c["nearer_untried"][0] == 0 and f["search_s_star"][0] == found["s_star"][0]
    # without it the search's crossing stands, confirmed at once
    f, c = basin.research(_stub(two), found, conf, 0.02, rounds=16, width=8)
    assert c["confirmed"][0] and c["rounds_used"] == 0 and f["s_star"][0] == found["s_star"][0]


def test_fill_round_gives_every_open_direction_its_first_item_then_fills_in_turn():
    pair = (4.0, 5.0, 4.5)
    lists = {
        0: [(None, [1.0]), (None, [2.0]), (None, [3.0])],
        1: [(pair, [4.41, 4.59]), (None, [6.0])],
        2: [(None, [7.0])],
    }
    idx, s, pairs = rays.fill_round(lists, [0, 1, 2], 6)
    # first items (4 points), then one more each in turn while they fit: 2.0 and 6.0
    assert idx == [0, 0, 1, 1, 1, 2] and s == [1.0, 2.0, 4.41, 4.59, 6.0, 7.0]
    assert pairs == [(1, pair, 2)]  # the pair's first point is s[2]
    # the first items go in even past the slots; nothing more
    idx, s, pairs = rays.fill_round(lists, [0, 1, 2], 1)
    assert idx == [0, 1, 1, 2] and s == [1.0, 4.41, 4.59, 7.0] and pairs == [(1, pair, 1)]
