"""Gain tuning: parametrisation, cost against the stored trajectory, determinism, exact resume,
config errors naming the key, and the ``auvjax tune`` command end to end (tiny sizes)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tuning_cases

import tuning
from auvjax import config as scenario, make_system, odin, paper_controller
from auvjax.cli import main
from auvjax.closed_loop import initial_state
from auvjax.dynamics import restoring
from auvjax.rollouts import rollout
from tuning import config as tconfig, cost, params, report, run, sampling

#: float64 agreement of the monitor's integrals with trapezoid sums over the stored trajectory
#: (the same 61 samples summed in two orders, positive terms: ~61 eps (2.2e-16) ~ 1e-14)
COST_RTOL = 1e-10
#: float64 round trip of the parametrisation (a few ulp through log, logit and sigmoid, times
#: log(hi / lo) <= 9.2 of the log scale: ~1e-14)
ROUNDTRIP_RTOL = 1e-12


def _system(dtype=jnp.float64):
    return make_system(odin(dtype), paper_controller("passive", "printed", dtype=dtype))


def _settings(**over):
    return tuning.settings(over)


@pytest.mark.parametrize("name", tconfig.TUNABLE)
def test_parametrisation_stays_inside_bounds_and_inverts(name):
    lo, hi = getattr(tuning.Tuning().bounds, name)
    theta = jnp.asarray([-60.0, -5.0, 0.0, 5.0, 60.0], jnp.float64)
    v = np.asarray(params.to_value(theta, lo, hi))
    # at |theta| = 60 the sigmoid is 0 or 1: lo and lo exp(log(hi / lo)) to a few ulp
    assert np.all(v >= lo * (1 - 1e-12)) and np.all(v <= hi * (1 + 1e-12)) and np.all(v > 0)
    assert np.all(np.diff(v) > 0)  # monotone, so the inverse exists
    mid = np.geomspace(lo, hi, 7)[1:-1]
    back = np.asarray(params.to_value(jnp.asarray(params.from_value(mid, lo, hi)), lo, hi))
    np.testing.assert_allclose(back, mid, rtol=ROUNDTRIP_RTOL)


def test_apply_sets_gains_and_region_k_per_axis():
    system = _system()
    space = params.make_space(
        ["k_d", "alpha", "k1", "k2", "lam"],
        per_axis=["k_d"],
        bounds={
            "k_d": (1, 1e4),
            "alpha": (0.01, 5),
            "k1": (0.1, 100),
            "k2": (0.1, 100),
            "lam": (0.01, 10),
        },
    )
    vals = {"k_d": np.arange(1.0, 7.0) * 100, "alpha": 0.7, "k1": 20.0, "k2": 3.0, "lam": 2.0}
    theta = params.encode(space, vals, jnp.float64)
    assert theta["k_d"].shape == (6,) and theta["alpha"].shape == ()
    s2 = params.apply(space, theta, system)
    np.testing.assert_allclose(s2.ctrl.gains.k_d, vals["k_d"], rtol=ROUNDTRIP_RTOL)
    np.testing.assert_allclose(s2.ctrl.gains.lam, np.full(6, 2.0), rtol=ROUNDTRIP_RTOL)
    np.testing.assert_allclose(s2.ctrl.gains.alpha, 0.7, rtol=ROUNDTRIP_RTOL)
    np.testing.assert_allclose(s2.ctrl.regions[0].k, 20.0, rtol=ROUNDTRIP_RTOL)
    np.testing.assert_allclose(s2.ctrl.regions[1].k, 3.0, rtol=ROUNDTRIP_RTOL)
    np.testing.assert_array_equal(s2.ctrl.gains.k_v, system.ctrl.gains.k_v)  # untouched
    # the written keys load back through the scenario config and rebuild the same gains
    cfg = scenario.load_config(params.as_config(space, theta, system))
    rebuilt = scenario.build_system(cfg, jnp.float64)
    # the config passes decode's float64 values on unchanged: the round trip above (~1e-14)
    np.testing.assert_allclose(rebuilt.ctrl.gains.k_d, vals["k_d"], rtol=1e-9)
    np.testing.assert_allclose(rebuilt.ctrl.regions[0].k, 20.0, rtol=1e-9)


@pytest.mark.slow
def test_cost_monitor_equals_trapezoid_sums_of_the_stored_trajectory():
    sec = _settings(**{"cost.t_final": 3.0, "cost.dt": 0.05, "cost.segment": 5})
    cs = cost.settings_of(sec.cost)
    system = _system()
    mon = cost.cost_monitor(system.ctrl.eta_d, system.model, cs)
    eta0 = jnp.asarray([3.0, -1.0, 2.0, 0.1, -0.2, 0.3])
    traj, summ = rollout(system, initial_state(system, eta0), cs.dt, cs.n_steps, monitors=(mon,))
    t = np.asarray(traj.t)
    e = (np.asarray(traj.eta) - np.asarray(system.ctrl.eta_d)) / np.asarray(cs.error_scale)
    g = np.asarray(jax.vmap(lambda x: restoring(system.model, x))(traj.eta))
    u = (np.asarray(traj.tau) - g) / np.asarray(cs.torque_scale)
    want_err = np.trapezoid(t * np.sum(e * e, axis=1), t)
    want_tq = np.trapezoid(np.sum(u * u, axis=1), t)
    np.testing.assert_allclose(summ.monitors[0].error, want_err, rtol=COST_RTOL)
    np.testing.assert_allclose(summ.monitors[0].torque, want_tq, rtol=COST_RTOL)
    # the normalised member cost combines them as documented
    pr = tuning.make_problem(system, params.space_of(sec), cs)
    res = cost.member(system, eta0, cs, pr.cost_mon, pr.settle_mon, checkpoint=False)
    T = cs.n_steps * cs.dt
    # cost.member rolls out the reverse-mode form of the same RK4 steps: float64 rounding
    # ~1e-16 per step, times 60 steps and the loop's amplification, doubled in the squares
    np.testing.assert_allclose(res.cost, 2 / T**2 * want_err + want_tq / T, rtol=1e-9)
    assert not bool(res.diverged)


def test_cost_vanishes_at_rest_on_target_and_divergence_is_penalised_finitely():
    # at rest on the target nothing moves and tau = g: both terms vanish (to rounding)
    sec = _settings(**{"cost.t_final": 1.0, "cost.dt": 0.05, "cost.segment": 5})
    cs = cost.settings_of(sec.cost)
    system = _system()
    pr = tuning.make_problem(system, params.space_of(sec), cs)
    ev = pr.programs.evaluate
    theta = tuning.initial_theta(pr)
    eta_d = system.ctrl.eta_d
    eta0 = jnp.stack([eta_d, eta_d.at[4].set(1.565)])  # second: pitch past the singularity limit
    r = ev(theta, eta0, None)
    # at rest tau - g is 0 or eps |g| (~1e-14 N) over torque_scale (1e3 N), squared: ~1e-34
    assert abs(float(r.cost[0])) < 1e-20 and bool(r.settled[0])
    assert bool(r.diverged[1]) and float(r.cost[1]) == cs.divergence_cost
    assert np.all(np.isfinite(np.asarray(r.cost)))


def test_pose_and_model_draws_are_seeded_and_separate():
    system = _system()
    eta_d = system.ctrl.eta_d
    table = tuning.Tuning().poses
    assert (table.distance, table.angle, table.kind) == ((1.0, 8.0), 0.3, "shell")
    a = sampling.poses(sampling.iteration_key(0, "train_poses", 3), 50, eta_d, table)
    b = sampling.poses(sampling.iteration_key(0, "train_poses", 3), 50, eta_d, table)
    c = sampling.poses(sampling.stream(0, "heldout_poses"), 50, eta_d, table)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    d = np.linalg.norm(np.asarray(a[:, :3] - eta_d[:3]), axis=1)
    # the float64 norm of an offset scaled to its radius: a few ulp of 8 m
    assert d.min() >= 1.0 - 1e-12 and d.max() <= 8.0 + 1e-12
    assert np.abs(np.asarray(a[:, 3:] - eta_d[3:])).max() <= 0.3


#: Spreads of the perturbation test: distinct, so that a swapped spread fails.
SPREADS = dict(mass=0.02, added_mass=0.2, damping=0.3, volume=0.05)


def test_perturbed_vehicles_draw_every_spread_uniformly_and_independently():
    """Each of the four factors is uniform in [1 - x, 1 + x] for its own spread x: bounds held,
    mean 1 and standard deviation x / sqrt(3) within four standard errors on both sides, every
    field it scales scaled by the same factor (the mass factor the mass and the inertia
    together, as auvjax.mismatch.perturb, the one perturbation, defines it), and the four factors
    uncorrelated (|r| < 4 / sqrt(n)); the fields no factor touches stay nominal."""
    system = _system()
    nom = system.plant
    n = 4000
    p = tuning.settings({f"perturb.{k}": v for k, v in SPREADS.items()}).perturb
    v = sampling.perturbed_vehicles(sampling.stream(1, "train_models"), n, nom, p)
    factors = {
        "mass": np.asarray(v.mass) / float(nom.mass),
        "added_mass": np.asarray(v.m_a)[:, 0, 0] / float(nom.m_a[0, 0]),
        "damping": np.asarray(v.d_quad)[:, 0] / float(nom.d_quad[0]),
        "volume": np.asarray(v.volume) / float(nom.volume),
    }
    scaled = {
        "mass": [(v.i_g, nom.i_g)],
        "added_mass": [(v.m_a, nom.m_a)],
        "damping": [(v.d_lin, nom.d_lin), (v.d_quad, nom.d_quad)],
        "volume": [],
    }
    for name, f in factors.items():
        x = SPREADS[name]
        # the factor read back as a quotient of float64 fields: a few ulp of 1
        assert 1 - x - 1e-12 <= f.min() and f.max() <= 1 + x + 1e-12, name
        sd = x / np.sqrt(3.0)
        assert abs(f.mean() - 1.0) < 4 * sd / np.sqrt(n), name
        # the sample variance of a uniform has relative standard error sqrt(0.8 / n)
        assert abs(f.std() / sd - 1.0) < 4 * np.sqrt(0.8 / n) / 2, name
        for field, base in scaled[name]:
            b = np.asarray(base)
            want = f.reshape((n,) + (1,) * b.ndim) * b
            # one product on each side and the quotient f: a few ulp (eps 2.2e-16)
            np.testing.assert_allclose(np.asarray(field), want, rtol=1e-12, atol=0, err_msg=name)
    z = np.stack([(f - f.mean()) / f.std() for f in factors.values()])
    corr = z @ z.T / n
    off = corr[~np.eye(4, dtype=bool)]
    assert np.all(np.abs(off) < 4 / np.sqrt(n)), corr
    for field in ("r_g", "r_b", "rho"):
        # bit-identical: copies of the nominal
        np.testing.assert_array_equal(
            np.asarray(getattr(v, field)),
            np.broadcast_to(np.asarray(getattr(nom, field)), np.shape(getattr(v, field))),
        )


def test_the_one_perturbation_of_robust_tuning_and_the_mismatch_study_agree():
    """A plant of the tuning's draw equals ``mismatch.perturb`` of its factors, and
    ``[mismatch] mass_scale`` scales the inertia with the mass as the tuning's mass factor does."""
    from auvjax import config as scenario, mismatch

    nom = _system().plant
    f = np.array([[1.02, 0.9, 1.25, 0.98]])
    stacked = jax.tree.map(lambda a: np.asarray(a)[None], nom)
    mine = sampling.perturbed_plant(stacked, f)
    theirs = mismatch.perturb(nom, mass=1.02, volume=0.98, added_mass=0.9, damping=1.25)
    for a, b in zip(jax.tree.leaves(mine), jax.tree.leaves(theirs), strict=True):
        # bit-identical: perturbed_plant calls mismatch.perturb with the same factors
        np.testing.assert_array_equal(np.asarray(a)[0], np.asarray(b))
    cfg = scenario.load_config(overrides=["mismatch.mass_scale=1.1"])
    plant = scenario.build_system(cfg, jnp.float64).plant
    # one float64 product on each side: half an ulp each (1.1e-16), inside 1e-15
    np.testing.assert_allclose(np.asarray(plant.i_g), 1.1 * np.asarray(nom.i_g), rtol=1e-15)
    np.testing.assert_allclose(float(plant.mass), 1.1 * float(nom.mass), rtol=1e-15)


# ---- determinism, resume and early stopping (the small problem of tuning_cases) ----------------


@pytest.fixture(scope="module")
def adam_plan():
    """The small problem with Adam and its plan, built once: every run of it reuses the
    compiled programs. (On these four steps over two training poses LM's trial steps are all
    rejected, so LM would leave the held-out cost where it started.)"""
    pr, settings = tuning_cases.problem(optimizer="adam", iterations=4, eval_every=1)
    return pr, settings, tuning.plan(pr, settings)


def test_same_seed_same_gains_and_other_seed_differs(adam_plan, tmp_path):
    pr, settings, plan = adam_plan
    a = run.tune(pr, settings, tmp_path / "a", progress=False, plan=plan)
    b = run.tune(pr, settings, tmp_path / "b", progress=False, plan=plan)
    # bit-identical: the same compiled programs on the same seeded draws
    for k in a.best_theta:
        np.testing.assert_array_equal(a.best_theta[k], b.best_theta[k])
    assert a.history[-1]["values"] == b.history[-1]["values"]
    other = dataclasses.replace(settings, seed=7)
    c = run.tune(pr, other, progress=False)
    assert any(not np.array_equal(a.last_theta[k], c.last_theta[k]) for k in a.last_theta)
    # the held-out cost was recorded at the start and improved on these tiny runs
    hist = json.loads((tmp_path / "a" / "history.json").read_text())["iterations"]
    assert len(hist) == settings.iterations + 1 and hist[0]["iteration"] == 0
    # strictly: the best can only fall, so "<=" would hold for a run that never improved
    assert a.best_heldout < hist[0]["heldout_cost"]
    assert a.best_score == a.best_heldout == min(h["heldout_cost"] for h in hist)


@pytest.mark.slow
def test_a_finished_run_continues_with_a_larger_budget_and_other_settings_are_refused(
    adam_plan, tmp_path
):
    pr, settings, plan = adam_plan
    full = run.tune(pr, settings, tmp_path, progress=False, plan=plan)
    again = run.tune(pr, settings, tmp_path, resume=True, progress=False, plan=plan)
    assert again.iterations == full.iterations and again.history == full.history
    more = dataclasses.replace(settings, iterations=6)
    longer = run.tune(pr, more, tmp_path, resume=True, progress=False)
    assert longer.iterations == 6 and len(longer.history) == 7
    assert longer.history[:5] == full.history
    other = tuning.settings({**tuning_cases.SMALL, "optimizer": "adam", "adam.learning_rate": 0.5})
    with pytest.raises(ValueError, match="--resume"):
        run.tune(pr, other, tmp_path, resume=True, progress=False)
    with pytest.raises(ValueError, match="--resume: no checkpoint.npz"):
        run.tune(pr, settings, tmp_path / "empty", resume=True, progress=False, plan=plan)


def test_an_interrupted_run_resumes_in_process_to_the_same_gains(adam_plan, tmp_path):
    """The callback raises after iteration 2 (what Ctrl-C does in the loop): the files of that
    checkpoint are complete, the metadata is recorded, and the resumed run's gains equal an
    uninterrupted run's."""
    pr, settings, plan = adam_plan
    full = run.tune(pr, settings, progress=False, plan=plan)

    def interrupt(entry):
        if entry["iteration"] == 2:
            raise KeyboardInterrupt

    meta = {"seed": settings.seed, "note": "interrupted run"}
    with pytest.raises(KeyboardInterrupt):
        run.tune(
            pr, settings, tmp_path, progress=False, callback=interrupt, metadata=meta, plan=plan
        )
    ck = json.loads((tmp_path / "checkpoint.json").read_text())
    assert ck["iteration"] == 2 and ck["metadata"] == meta
    resumed = run.tune(pr, settings, tmp_path, resume=True, progress=False, plan=plan)
    # bit-identical: the checkpoint stores the state exactly, the draws are keyed by iteration
    for k in full.best_theta:
        np.testing.assert_array_equal(resumed.best_theta[k], full.best_theta[k])
        np.testing.assert_array_equal(resumed.last_theta[k], full.last_theta[k])
    assert [h["train_cost"] for h in resumed.history] == [h["train_cost"] for h in full.history]


def test_early_stopping_on_heldout_plateau():
    # a learning rate this small cannot improve the held-out cost by 50 % per evaluation
    pr, settings = tuning_cases.problem(
        optimizer="adam",
        iterations=10,
        patience=2,
        min_delta=0.5,
        eval_every=1,
        **{"adam.learning_rate": 1e-4},
    )
    res = run.tune(pr, settings, progress=False)
    assert res.stopped_early and res.iterations == 2


# ---- config errors name the key (the CLI exits 2 with one line) -------------------------------


@pytest.mark.parametrize(
    ("override", "key"),
    [
        ("tuning.bounds.k_d=[-1.0, 10.0]", "tuning.bounds.k_d"),
        ("tuning.bounds.lam=[2.0, 1.0]", "tuning.bounds.lam"),
        ("tuning.bounds.k_d=[500.0, 1000.0]", "tuning.bounds.k_d"),  # start (300) outside
        ("tuning.params=k_d k_q", "tuning.params"),
        ("tuning.per_axis=alpha", "tuning.per_axis"),
        ("tuning.batch=0", "tuning.batch"),
        ("tuning.heldout=0", "tuning.heldout"),
        ("tuning.poses.distance=[5.0, 1.0]", "tuning.poses.distance"),
        ("tuning.grad_mode=sideways", "tuning.grad_mode"),
        ("tuning.cost.segment=7", "tuning.cost.segment"),
        ("tuning.colour=1", "tuning.colour"),
        ("tuning.optimizer=minmax", "tuning.robust"),  # the vehicle preset tunes robustly
    ],
)
def test_bad_tuning_config_names_the_key(tmp_path, capsys, override, key):
    preset = "vehicle" if "minmax" in override else "smoke"
    status = main(["tune", "--preset", preset, "--set", override, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert status == 2
    assert key in err and err.startswith("auvjax: error:") and len(err.strip().splitlines()) == 1


def test_bad_config_file_names_the_key(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("[tuning]\nparams = 'k_d nope'\n")
    assert main(["tune", "--config", str(f), "--out", str(tmp_path / "o")]) == 2
    assert "tuning.params" in capsys.readouterr().err


@pytest.mark.slow
def test_tune_command_writes_loadable_gains_and_figures(tmp_path, capsys):
    out = tmp_path / "run"
    argv = [
        "tune",
        "--preset",
        "smoke",
        "--no-progress",
        "--out",
        str(out),
        "--set",
        "tuning.cost.t_final=1.0",
        "--set",
        "tuning.cost.segment=5",
        "--set",
        "tuning.iterations=2",
        "--set",
        "tuning.baseline.method=random",
        "--set",
        "tuning.baseline.batch=1",
    ]
    assert main(argv) == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "heldout nominal" in text and "tuned" in text
    for name in (
        "gains.json",
        "gains.toml",
        "history.json",
        "tune.json",
        "checkpoint.npz",
        "tuning_curve.png",
        "before_after.png",
    ):
        assert (out / name).is_file(), name
    gains = json.loads((out / "gains.json").read_text())
    assert set(gains["controller"]) == {"k_d", "k_v", "lam", "delta", "alpha"}
    cfg = scenario.load_config(out / "gains.toml")
    for k, v in gains["controller"].items():
        # TOML and JSON both write repr (17 digits): the same float64, exact
        assert getattr(cfg.controller, k) == pytest.approx(v, rel=1e-12)
    summary = json.loads((out / "tune.json").read_text())
    rows = summary["tables"]["heldout_nominal"]
    assert set(rows) == {"paper", "tuned", "random"}
    assert summary["baselines"][0]["rollouts"] <= summary["rollouts"]
    assert summary["metadata"]["seed"] == 0
    assert summary["at_bound"] == report.bound_hits(
        params.space_of(tuning.settings()), _encoded(gains)
    )
    history = json.loads((out / "history.json").read_text())
    assert history["metadata"]["seed"] == 0 and len(history["iterations"]) >= 1
    # the command's resume from its checkpoint: tests/test_resume.py (a real process killed
    # between the checkpoint's files, then resumed)


def _encoded(gains: dict) -> dict:
    space = params.space_of(tuning.settings())
    return params.encode(space, gains["controller"], jnp.float64)


def test_gains_on_a_bound_are_named():
    space = params.space_of(tuning.settings({"per_axis": "k_d"}))
    lo, hi = space.bound("lam")
    vals = {"k_d": [10.0, 300, 300, 300, 300, 2999.9999], "k_v": 400.0, "lam": hi, "delta": 1.0}
    theta = params.encode(space, {**vals, "alpha": 0.5}, jnp.float64)
    assert report.bound_hits(space, theta) == ["k_d[0] (lower)", "k_d[5] (upper)", "lam (upper)"]
    assert (
        report.bound_hits(
            space,
            params.encode(space, {**vals, "k_d": 300.0, "lam": 1.0, "alpha": 0.5}, jnp.float64),
        )
        == []
    )


def test_heldout_figures_of_merit():
    pr, _ = tuning_cases.problem()
    eta_d = np.asarray(pr.system.ctrl.eta_d)
    # at rest on the target (settled from t = 0) and 6 m away (cannot settle within 1 s)
    eta0 = jnp.asarray(np.stack([eta_d, eta_d + [6.0, 0, 0, 0, 0, 0]]))
    m = report.evaluate(pr, tuning.initial_theta(pr), eta0)
    assert m["n"] == 2 and m["success_rate"] == 0.5 and m["diverged"] == 0
    # percentiles of [0, inf] (inverted CDF, as the Monte Carlo's): p50 is the settled member's,
    # p90 the one that did not settle
    assert m["settle_p50_s"] == 0.0 and m["settle_p90_s"] is None
    settled = report.evaluate(pr, tuning.initial_theta(pr), eta0[:1])
    assert settled["settle_p50_s"] == 0.0 and settled["success_rate"] == 1.0
    assert m["peak_force_N"] > 1e3  # the far start's region force
    text = report.format_table({"paper": m})
    assert "n/a" in text and "0.500" in text
    md = report.format_markdown({"paper": m}).splitlines()
    assert len(md) == 3 and all(line.count("|") == len(report.COLUMNS) + 2 for line in md)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cmaes", "pycma", "random"])
def test_baseline_spends_the_budget_on_the_same_stream(monkeypatch, method):
    from tuning.methods import search

    pr, settings = tuning_cases.problem(**{"baseline.batch": 1})
    # what a machine without the optional packages runs: cmaes falls back to pycma, then random
    if method != "cmaes":
        monkeypatch.setattr(search, "evosax_available", lambda: False)
    if method == "random":
        monkeypatch.setattr(search, "cma_available", lambda: False)
    assert search.resolve("cmaes") == method, "the test extra installs evosax and cma"
    lam = search.popsize(pr.space.size)
    res = run.baseline(pr, settings, 2 * lam, "cmaes", progress=False)
    assert res.method == method
    assert res.rollouts == 2 * lam and [h["rollouts"] for h in res.history] == [0, lam, 2 * lam]
    again = run.baseline(pr, settings, 2 * lam, "cmaes", progress=False)
    assert [h["heldout_cost"] for h in again.history] == [h["heldout_cost"] for h in res.history]
    assert all(np.isfinite(h["heldout_cost"]) for h in res.history)
    with pytest.raises(ValueError, match="tuning.baseline.batch"):
        run.baseline(pr, settings, lam - 1, "random", progress=False)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["cmaes", "random"])
def test_baseline_in_parts_equals_one_program(monkeypatch, method):
    """On a CPU host with several devices the search evaluates its members in parts, calls of
    one single-device program from threads (problem.host_parts), as the gradient does: the same
    held-out costs, training costs and best gains as one program over all the members."""
    from tuning.methods import search

    pr, settings = tuning_cases.problem(**{"baseline.batch": 2})
    if method == "random":
        monkeypatch.setattr(search, "evosax_available", lambda: False)
        monkeypatch.setattr(search, "cma_available", lambda: False)
    lam = search.popsize(pr.space.size)
    runs = {}
    for parts in (1, 2):
        monkeypatch.setattr(search, "host_parts", lambda m, p=parts: p)
        runs[parts] = run.baseline(pr, settings, 6 * lam, "cmaes", progress=False)
    one, two = runs[1], runs[2]
    assert len(one.history) == len(two.history) == 4
    # the same float64 member costs from a program over fewer members (rounding ~1e-16 per
    # step, times 20 steps and the gains: ~1e-12), the means summed in another order; the
    # search ranks the same costs, so it draws and keeps the same gains: 1e-9
    for key in ("heldout_cost", "train_cost"):
        got = [h[key] for h in two.history[1:]]
        np.testing.assert_allclose(got, [h[key] for h in one.history[1:]], rtol=1e-9, err_msg=key)
    for a, b in zip(jax.tree.leaves(one.best_theta), jax.tree.leaves(two.best_theta), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-9)


@pytest.mark.slow
def test_an_adaptive_tuning_method_integrates_at_the_scenarios_tolerances():
    """``tuning.cost.method = "tsit5"`` takes ``sim.rtol`` and ``sim.atol``: the member cost and
    its residual form change with them (and agree with each other at both)."""
    from auvjax.config.sections import Sim

    sec = _settings(
        **{"cost.t_final": 2.0, "cost.dt": 0.05, "cost.segment": 5, "cost.method": "tsit5"}
    )
    system = _system()
    eta0 = jnp.asarray([3.0, -1.0, 2.0, 0.1, -0.2, 0.3])

    def costs(rtol, atol):
        cs = cost.settings_of(sec.cost, None, Sim(rtol=rtol, atol=atol))
        pr = tuning.make_problem(system, params.space_of(sec), cs)
        res = cost.member(system, eta0, cs, pr.cost_mon, pr.settle_mon, checkpoint=False)
        r = cost.residuals(system, eta0, cs)
        return float(res.cost), float(jnp.sum(r.r**2))

    loose = costs(1e-2, 1e-2)
    tight = costs(1e-10, 1e-12)
    assert cost.settings_of(sec.cost, None, Sim(rtol=1e-2, atol=1e-3)).atol == 1e-3
    # Tsit5 at rtol 1e-2 errs by far more than 1e-6 of the cost: the tolerances take effect
    assert abs(loose[0] - tight[0]) > 1e-6 * tight[0], (loose, tight)
    # the two forms take the same accepted steps (the controller sees the same error norms to
    # rounding): float64 rounding of the states and of the 41 samples' sums, ~1e-13
    np.testing.assert_allclose(tight[1], tight[0], rtol=1e-10)
    np.testing.assert_allclose(loose[1], loose[0], rtol=1e-10)


def test_a_start_on_a_bound_begins_just_inside_and_one_outside_is_refused():
    """Tuned gains that ended on a bound (rounded to float32, possibly a hair beyond it) are a
    valid start: they begin just inside; a value clearly outside names its key."""
    sec = _settings(params="lam k_d")
    space = params.space_of(sec)
    lo, hi = space.bound("lam")
    for edge in (hi, float(np.float32(hi) * np.float32(1.0000001)), lo):
        theta = params.encode(space, {"lam": edge, "k_d": 300.0}, jnp.float64)
        v = float(params.decode(space, theta)["lam"])
        assert np.isfinite(float(theta["lam"])) and lo < v < hi
        # EDGE (1e-6) of the log-range inside moves v by log(hi / lo) EDGE = 4.6e-6 (lam: hi / lo
        # = 100), the float32 edge one ulp (1.2e-7) more
        np.testing.assert_allclose(v, edge, rtol=1e-4)
    with pytest.raises(ValueError, match="tuning.bounds.lam"):
        params.encode(space, {"lam": hi * 1.01, "k_d": 300.0}, jnp.float64)
