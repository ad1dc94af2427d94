"""``auvjax basin``: the bracket invariant against plain rollouts, settling throughout, the
confirmation, the sampled volume's interval, the Lyapunov level against the NumPy reference, and
bad input. Float64 (conftest), ODIN thrusters, a short horizon and few directions."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import batch, config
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
    # every bisection round halves the bracket (Newton rounds only shrink it further)
    assert np.all(hi - lo <= 20.0 / 2**8 * (1 + 1e-12))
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
    rows = basin._per_direction(u, found, conf, p.space, s_max)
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
