"""Falsification of the region-reaching requirement (``auvjax worst --objective robustness``,
docs/worst-case.md#falsification): the robustness monitor equals the minimum over ``[t_reach, T]``
of the margin computed in NumPy from a stored plain rollout, at a start that passes and one that
fails; its soft-min's gradient equals central differences (float64); a campaign's JSON holds its
rates, interval and first-counterexample counts consistently, each seed's counterexample
re-simulates to the same robustness, the programs compile once for every seed; and bad
combinations get one line and exit status 2."""

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from auvjax import batch, cli, config as scenario
from auvjax.analysis.intervals import binomial_interval
from auvjax.closed_loop import initial_state
from tuning import cost, worst
from tuning.methods import worst as worst_methods

ROOT = Path(__file__).resolve().parents[1]
#: A short horizon keeps each compile and rollout to seconds: 4 s at 0.05 s, t_reach 2 s.
SHORT = {"cost.t_final": 4.0, "cost.dt": 0.05, "cost.segment": 10, "worst.t_reach": 2.0}
#: The monitor (stage loop, float64) against the stored trajectory's NumPy margin: round-off.
ROBUST_ATOL = 1e-10
#: Central differences in unit coordinates (1 unit = 8 m, 0.3 rad): the soft-min at sharpness
#: 1000 per metre has a third derivative ~ beta^2 times the margin's: h^2 beta^2 ~ 1e-4 of it at
#: h = 1e-5 of 8 m; rounding eps / h ~ 1e-11.
FD_STEP = 1e-6
GRAD_RTOL = 1e-5
#: The search's float32 robustness against the float64 re-simulation, m (round-off of a
#: position near the target's; eps32 * 10 m * the steps).
RESIM_ATOL = 1e-4
#: A start 1 cm and 0.01 rad off the target (stays in the ball) and one 5 m off (not in it by
#: t_reach): eta0 = eta_d + offset.
PASSING = np.array([0.01, -0.005, 0.003, 0.01, -0.01, 0.005])
FAILING = np.array([3.0, -3.0, 2.0, 0.2, -0.15, 0.25])


def _problem(dtype=jnp.float64):
    cfg = scenario.load_config()
    settings = tuning.settings(SHORT)
    system = scenario.build_system(cfg, dtype)
    space = worst.make_space(cfg.target.eta_d, settings.poses.distance, settings.poses.angle)
    cs = cost.settings_of(settings.cost, cfg.settle)
    return worst.make_problem(system, cs, "robustness", space, t_reach=settings.worst.t_reach)


def _numpy_robustness(pr, eta0):
    """min over the samples at or after t_reach of the margin, from a stored plain rollout."""
    cs = pr.cs
    x0 = initial_state(pr.system, jnp.asarray(eta0), key=worst.noise_key(pr))
    traj, _ = batch.rollout_jit(pr.system, x0, cs.dt, cs.n_steps, sim=cs.sim(False))
    t = np.asarray(traj.t, np.float64)
    eb = np.asarray(traj.eta, np.float64) - np.asarray(pr.system.ctrl.eta_d, np.float64)
    dp = np.linalg.norm(eb[:, :3], axis=1)
    da = np.max(np.abs(eb[:, 3:]), axis=1)
    margin = np.minimum(cs.pos_tol - dp, cs.pos_tol / cs.ang_tol * (cs.ang_tol - da))
    return float(np.min(margin[t >= pr.t_reach - 1e-9])), margin.size


@pytest.mark.slow
def test_robustness_monitor_is_the_min_of_the_margin_after_t_reach():
    pr = _problem()
    eta_d = np.asarray(pr.system.ctrl.eta_d)
    z = jnp.asarray(np.stack([eta_d + PASSING, eta_d + FAILING]))
    v = worst.values(pr, z)
    for i, sign in enumerate((1.0, -1.0)):
        rho, n = _numpy_robustness(pr, z[i])
        assert np.sign(rho) == sign, rho  # one start passes, one fails
        assert abs(float(v.robustness[i]) - rho) <= ROBUST_ATOL, (v.robustness[i], rho)
        assert abs(worst.resimulate(pr, np.asarray(z[i]))["robustness"] - rho) <= ROBUST_ATOL
        # the soft-min lies below the minimum by at most pos_tol log(N) / sharpness
        gap = float(v.robustness[i] - v.robustness_smooth[i])
        n_terms = 7 * (n - worst.reach_index(pr.t_reach, pr.cs.dt))
        assert 0 <= gap <= pr.cs.pos_tol * math.log(n_terms) / worst.ROBUSTNESS_SHARPNESS
    assert np.all(-np.asarray(v.robustness) == worst.objective_of(pr, v))


@pytest.mark.slow
def test_smooth_robustness_gradient_equals_central_differences():
    pr = _problem()
    eta_d = np.asarray(pr.system.ctrl.eta_d)
    # the failing start, moved inside the shell and off the box's faces: a generic point
    u = worst.to_unit(pr.space, jnp.asarray([eta_d + 0.8 * FAILING]))
    smooth = worst.objective_fn(pr, for_gradient=False)
    d = u.shape[1]
    cases = jnp.concatenate([u, u + np.eye(d) * FD_STEP, u - np.eye(d) * FD_STEP])
    tangents = np.zeros((d, *cases.shape))
    tangents[:, 0] = np.eye(d)

    # one program: the differences' cases and forward mode (through the stage loop, which
    # compiles in a fraction of reverse mode's time; the reverse-mode form equals forward
    # mode, tests/test_worst.py), one tangent per coordinate of the first case
    @jax.jit
    def both(cases):
        return jax.vmap(lambda t: jax.jvp(smooth, (cases,), (t,)))(tangents)

    plain, tangent = both(cases)
    g = np.asarray(tangent[:, 0])
    fd = np.asarray(plain[0, 1 : d + 1] - plain[0, d + 1 :]) / (2 * FD_STEP)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    assert np.linalg.norm(g - fd) <= GRAD_RTOL * np.linalg.norm(g), (g, fd)


@pytest.mark.slow
def test_campaign_json_and_programs_compiled_once(tmp_path, entry_points, monkeypatch):
    built = []
    programs = worst_methods.programs
    monkeypatch.setattr(
        worst_methods, "programs", lambda *a, **k: built.append(programs(*a, **k)) or built[-1]
    )
    out = tmp_path / "c"
    # starts within 0.15 m and no angle offset, t_reach 0.5 s: some seeds find a start from
    # which the vehicle is still outside the 0.1 m ball at 0.5 s, some do not
    argv = ["worst", "--no-progress", "--objective", "robustness", "--campaign", "6"]
    argv += ["--methods", "random,cmaes", "--budget", "4", "--batch", "2", "--out", str(out)]
    sets = dict(SHORT, **{"poses.distance": "[0.0,0.15]", "poses.angle": 0.0})
    sets["worst.t_reach"] = 0.5
    argv += [a for k, v in sets.items() for a in ("--set", f"tuning.{k}={v}")]
    assert cli.main(argv) == 0
    data = json.loads((out / "campaign.json").read_text())
    assert data["seeds"] == list(range(6)) and data["stop_early"] is True
    mixed = False
    for e in data["methods"].values():
        k = sum(r["falsified"] for r in e["runs"])
        assert (e["falsified"], e["seeds"]) == (k, 6)
        assert e["rate"] == k / 6
        assert e["interval"] == pytest.approx(binomial_interval(k, 6), rel=1e-12, abs=0)
        mixed |= 0 < k < 6
        for r in e["runs"]:
            below = [n for n, w in r["curve"] if w < 0]
            assert r["to_first"] == (below[0] if below else None), r
            assert r["falsified"] is bool(below) is r["resimulated_falsified"]
            assert r["abs_diff"] <= RESIM_ATOL, r
            # stopped after the call that found it, or the whole budget spent
            assert r["rollouts"] == (r["to_first"] if below else 4) == r["curve"][-1][0]
        hits = [r["to_first"] for r in e["runs"] if r["falsified"]]
        assert e["median_to_first"] == (float(np.median(hits)) if hits else None)
    assert mixed, data["methods"]
    # one set of programs per method, each compiled once for the six seeds
    assert len(built) == 2
    for progs in built:
        assert [fn._cache_size() for fn in progs.fns] == [1] * len(progs.fns)


@pytest.mark.parametrize(
    "extra, key",
    [
        (["--campaign", "3"], "--campaign"),
        (["--objective", "robustness", "--campaign", "0"], "--campaign"),
        (["--objective", "robustness", "--campaign", "2", "--resume"], "--campaign"),
        (["--objective", "robustness", "--full-budget"], "--full-budget"),
        (["--objective", "robustness", "--set", "tuning.worst.t_reach=30"], "tuning.worst.t_reach"),
    ],
)
def test_bad_combinations_one_line_exit_2(tmp_path, capsys, entry_points, extra, key):
    status = cli.main(["worst", "--no-progress", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"auvjax: error: {key}"), err
    assert not (tmp_path / "o").exists()
