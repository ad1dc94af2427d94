"""Verification in the studies of realistic conditions (``auvjax sensing``, ``auvjax mismatch``):
a flagged member's results are those of its own tight-tolerance re-run (its own plant, its own
noise key), and with ``montecarlo.verify = false`` the studies report the plain fixed-step batch.

Each study runs once with verification off and once on (module fixtures), at a short horizon
and a rotation limit that flags exactly one member (member 1); the references are one-vehicle
rollouts at the confirming level's tolerances.
"""

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import batch, cli, closed_loop, config, mismatch, rollouts, sensing
from auvjax.analysis import verification
from auvjax.analysis.monitors import attitude_monitor, chatter_monitor
from auvjax.analysis.statistics import percentiles
from auvjax.experiments import montecarlo, studies
from auvjax.rollouts import Sim

DTYPE = jnp.float64
N = 3
#: Member 1 turns fastest in both studies at this horizon (largest angular speed times dt:
#: 0.107 rad per step in the mismatch study's 10 % level, 0.122 in the sensing study's filter
#: variant, the others below 0.09); a limit between flags it alone.
FLAGGED = 1
MISMATCH_ROTATION = 0.09
SENSING_ROTATION = 0.1
LEVEL = 0.1
#: Re-run (padded vmap) against a one-vehicle rollout, both Tsit5 at the same tolerances: the
#: same steps up to round-off.
RERUN_TOL = 1e-9
#: Batch against one-vehicle fixed-step rollout: round-off only.
PLAIN_TOL = 1e-10

# the module's tests share their fixtures' compiled programs: one worker runs them all
pytestmark = pytest.mark.xdist_group("studies-verify")


def _cfg(rotation, verify=True):
    mc = {"verify": {"levels": 2, "max_rotation": rotation, "enabled": verify}}
    return config.load_config({"sim": {"t_final": 2.0}, "montecarlo": mc})


@functools.partial(jax.jit, static_argnames=("dt", "n_steps", "save_every", "monitors"))
def _tsit5(system, x0, rtol, dt, n_steps, save_every, monitors):
    return rollouts.rollout(
        system,
        x0,
        dt,
        n_steps,
        monitors=monitors,
        sim=Sim(
            method=montecarlo.VERIFY_METHOD, save_every=save_every, rtol=rtol, atol=rtol * 1e-2
        ),
    )


def _tight_rollout(system, x0, cfg, monitors, save_every):
    """One vehicle by Tsit5 at the last verification level (verify.levels = 2: level 1)."""
    rtol = jnp.asarray(cfg.montecarlo.verify.rtol * 0.1, DTYPE)
    return _tsit5(system, x0, rtol, cfg.sim.dt, config.n_steps(cfg), save_every, monitors)


def _percentiles(x):
    """p50, p90, p99 as the reports define them: the smallest sample with at least that share
    of the samples at or below it (NumPy's inverted CDF; a never-settled inf stays inf)."""
    x = np.asarray(x, float)
    if x.size == 0:
        return {f"p{q}": float("nan") for q in (50, 90, 99)}
    return {f"p{q}": float(np.percentile(x, q, method="inverted_cdf")) for q in (50, 90, 99)}


def _expected_stats(res, eta_d):
    """A variant's or level's statistics from its per-member arrays, by the definitions
    (auvjax.analysis.statistics): success is settling in the ball or reaching the target set
    without diverging, and an unresolved member never succeeds; the percentiles are over the
    members that did not diverge; the chatter's RMS is sqrt(sum of squares / its time)."""
    diverged = np.asarray(res["diverged"], bool)
    ok = ~diverged
    ball = np.asarray(res["settle_time"], float)
    region = np.asarray(res["target_set_time"], float)
    status = res.get("verification")
    settled = ok & np.isfinite(ball)
    success = settled | (ok & np.isfinite(region))
    if status is not None:
        success &= np.asarray(status) != verification.UNRESOLVED
    eb = np.asarray(res["eta_final"], float) - np.asarray(eta_d, float)
    out = {
        "n": diverged.size,
        "diverged": int(np.count_nonzero(diverged)),
        "success_rate": np.count_nonzero(success) / diverged.size,
        "settled_rate": np.count_nonzero(settled) / diverged.size,
        "settling_time_s": _percentiles(ball[ok]),
        "final_position_error_m": _percentiles(np.sqrt(np.sum(eb[ok, :3] ** 2, axis=1))),
        "final_angle_error_max_rad": _percentiles(np.abs(eb[ok, 3:]).max(axis=1)),
    }
    if "chatter_sq" in res:
        sq = np.asarray(res["chatter_sq"], float)[ok]
        t = np.asarray(res["chatter_t"], float)[ok]
        rms = np.sqrt(sq / t[:, None])
        out["chatter_force_rms_N_per_s"] = _percentiles(np.sqrt(np.sum(rms[:, :3] ** 2, 1)))
        out["chatter_moment_rms_Nm_per_s"] = _percentiles(np.sqrt(np.sum(rms[:, 3:] ** 2, 1)))
    if status is not None:
        status = np.asarray(status)
        out["verification"] = {
            "flagged": int(np.count_nonzero(status != verification.NOT_FLAGGED)),
            "resolved": int(np.count_nonzero(status == verification.RESOLVED)),
            "unresolved": int(np.count_nonzero(status == verification.UNRESOLVED)),
            "unresolved_indices": [
                int(i) for i in np.nonzero(status == verification.UNRESOLVED)[0]
            ],
        }
    return out


def _assert_stats_close(got, want):
    """Statistics equal, numbers to the re-runs' agreement with the references (the intervals
    beside them, ``*_ci95`` and ``failure_upper95``, are tests/test_intervals.py's)."""
    assert {k for k in got if not k.endswith("_ci95") and k != "failure_upper95"} == want.keys()
    for k, v in want.items():
        if isinstance(v, dict):
            _assert_stats_close(got[k], v)
        elif isinstance(v, float):
            assert got[k] == pytest.approx(v, rel=1e-9, abs=RERUN_TOL), k
        else:
            assert got[k] == v, k


# ---- mismatch ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mismatch_runs():
    off = studies.mismatch_study(_cfg(MISMATCH_ROTATION, False), DTYPE, N, levels=(LEVEL,))
    on = studies.mismatch_study(_cfg(MISMATCH_ROTATION), DTYPE, N, levels=(LEVEL,))
    return off, on


def _member_plant_system(cfg, j):
    """Member j's closed loop of the study's level LEVEL: the nominal controller and model, the
    j-th sampled plant."""
    nominal = config.build_system(cfg, DTYPE)
    r_g = float(np.linalg.norm(np.asarray(nominal.model.r_g)))
    mm = dataclasses.replace(
        config.mismatch_of(cfg.mismatch),
        mass_std=LEVEL,
        volume_std=LEVEL,
        added_mass_std=LEVEL,
        damping_std=LEVEL,
        r_g_std=LEVEL * r_g,
    )
    plants = mismatch.sample_plants(nominal.model, mm, jax.random.PRNGKey(cfg.mismatch.seed), N)
    return nominal, plants, dataclasses.replace(nominal, plant=jax.tree.map(lambda a: a[j], plants))


def _poses(cfg):
    return montecarlo.poses_of(cfg, N, cfg.montecarlo.seed)


@pytest.mark.slow
def test_mismatch_study_replaces_a_flagged_member_by_its_own_plants_rerun(mismatch_runs):
    off, on = mismatch_runs
    cfg = _cfg(MISMATCH_ROTATION)
    res = on["members"]["none"][0]
    assert res["verification"].tolist() == [0, verification.RESOLVED, 0]
    stats = on["results"][0]
    assert stats["verification"] == {
        "flagged": 1,
        "resolved": 1,
        "unresolved": 0,
        "unresolved_indices": [],
    }
    # the reference: member 1 alone with its own plant, Tsit5 at the confirming tolerances
    _, _, system = _member_plant_system(cfg, FLAGGED)
    x0 = closed_loop.initial_state(system, jnp.asarray(_poses(cfg)[FLAGGED], DTYPE))
    monitors = (*config.settling_monitors(cfg, DTYPE), attitude_monitor())
    _, summ = _tight_rollout(system, x0, cfg, monitors, config.n_steps(cfg))
    ref = montecarlo.result_arrays(None, jax.tree.map(lambda a: a[None], summ))
    np.testing.assert_allclose(res["eta_final"][FLAGGED], ref["eta_final"][0], atol=RERUN_TOL)
    for k in ("diverged", "settle_time", "target_set_time"):
        np.testing.assert_allclose(res[k][FLAGGED], ref[k][0], atol=RERUN_TOL)
    # the fixed step's result of that member differs by more than the re-runs agree to
    plain = off["members"]["none"][0]
    assert np.linalg.norm(plain["eta_final"][FLAGGED] - ref["eta_final"][0]) > 1e3 * RERUN_TOL
    # the level's statistics are those of the batch with member 1 replaced by the reference
    expected = {k: np.array(v) for k, v in plain.items()}
    for k in ("diverged", "eta_final", "settle_time", "target_set_time"):
        expected[k][FLAGGED] = ref[k][0]
    expected["verification"] = res["verification"]
    want = _expected_stats(expected, np.asarray(cfg.target.eta_d))
    _assert_stats_close(studies._stats(expected, np.asarray(cfg.target.eta_d)), want)
    _assert_stats_close({k: stats[k] for k in want}, want)
    # the other members keep their fixed-step results
    for k in ("eta_final", "settle_time", "diverged", "pitch_max"):
        np.testing.assert_array_equal(
            np.delete(res[k], FLAGGED, 0), np.delete(plain[k], FLAGGED, 0)
        )


@pytest.mark.slow
def test_mismatch_study_without_verification_is_the_plain_batch(mismatch_runs):
    off, _ = mismatch_runs
    cfg = _cfg(MISMATCH_ROTATION, False)
    nominal, plants, _ = _member_plant_system(cfg, 0)
    systems = mismatch.batched_systems(nominal, plants)
    x0 = batch.initial_states(nominal, jnp.asarray(_poses(cfg), DTYPE))
    steps = config.n_steps(cfg)
    # the study's rollout before it was verified: the settle monitor alone
    _, summ = batch.rollout_batch(
        systems,
        x0,
        cfg.sim.dt,
        steps,
        store=False,
        monitors=(config.settling_monitors(cfg, DTYPE)[0],),
        batched_system=True,
        sim=Sim(method=cfg.sim.method, save_every=steps),
    )
    res = off["members"]["none"][0]
    assert "verification" not in res and "verification" not in off["results"][0]
    np.testing.assert_array_equal(res["eta_final"], summ.final.eta)
    np.testing.assert_array_equal(res["diverged"], summ.diverged)
    np.testing.assert_array_equal(res["settle_time"], summ.monitors[0].ball)
    np.testing.assert_array_equal(res["target_set_time"], summ.monitors[0].region)
    stats = off["results"][0]
    ok = ~np.asarray(summ.diverged)
    ball, region = np.asarray(summ.monitors[0].ball), np.asarray(summ.monitors[0].region)
    assert stats["success_rate"] == np.mean((np.isfinite(ball) | np.isfinite(region)) & ok)
    pos = np.asarray(summ.final.eta)[:, :3] - np.asarray(cfg.target.eta_d)[:3]
    assert stats["final_position_error_m"] == percentiles(np.linalg.norm(pos, axis=1)[ok])
    # and member 1 is flagged under these settings: verification on would have replaced it
    flags = verification.flag(res, cfg.sim.dt, "euler", 0.05, MISMATCH_ROTATION, False)
    assert flags.flagged.tolist() == [False, True, False]


@pytest.mark.slow
def test_mismatch_command_verifies_unless_no_verify(tmp_path, mismatch_runs):
    off, on = mismatch_runs
    # the fixture's settings: its compiled programs serve
    argv = ["mismatch", "--n", str(N), "--levels", str(LEVEL), "--t-final", "2", "--x64"]
    argv += ["--no-figures", "--set", "montecarlo.verify.levels=2"]
    argv += ["--set", f"montecarlo.verify.max_rotation={MISMATCH_ROTATION}"]
    summaries = []
    for extra in ([], ["--no-verify"]):
        out = tmp_path / f"mm{len(extra)}"
        assert cli.main([*argv, "--out", str(out), *extra]) == 0
        summaries.append(json.loads((out / "mismatch.json").read_text()))
    json_on, json_off = summaries
    assert json_on["settings"]["verify"] is True and json_off["settings"]["verify"] is False
    assert json_on["results"][0]["verification"] == on["results"][0]["verification"]
    assert "verification" not in json_off["results"][0]
    for got, want in ((json_on, on), (json_off, off)):
        e = got["results"][0]["final_position_error_m"]
        assert e == pytest.approx(want["results"][0]["final_position_error_m"], rel=1e-12)


# ---- sensing -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sensing_runs():
    kw = dict(methods=("filter",))
    off = studies.sensing_study(_cfg(SENSING_ROTATION, False), DTYPE, N, **kw)
    on = studies.sensing_study(_cfg(SENSING_ROTATION), DTYPE, N, **kw)
    return off, on


def _filter_system(cfg):
    """The sensing study's filter variant: the velocity-free law reading the study's noisy
    held pose."""
    sec = studies._study_sensing(cfg)
    base = config.build_system(config.merge(cfg, {"sensing": config.defaults()["sensing"]}), DTYPE)
    sensor = config.sensor_of(dataclasses.replace(sec, velocity="sensor"), DTYPE)
    ctrl = dataclasses.replace(base.ctrl, law="passive")
    return dataclasses.replace(base, ctrl=ctrl, sensor=sensor), sec


@pytest.mark.slow
def test_sensing_study_reruns_a_flagged_member_with_its_own_noise(sensing_runs):
    off, on = sensing_runs
    cfg = _cfg(SENSING_ROTATION)
    got = on["methods"]["filter"]
    res = got["members"]
    assert res["verification"].tolist() == [0, verification.RESOLVED, 0]
    assert got["stats"]["verification"]["flagged"] == 1
    # the reference: member 1 alone with its own key of the study's draws, Tsit5
    system, sec = _filter_system(cfg)
    key = sensing.member_keys(sec.seed, N)[FLAGGED]
    eta0 = jnp.asarray(_poses(cfg)[FLAGGED], DTYPE)
    x0 = closed_loop.initial_state(system, eta0, key=key)
    window = 0.5 * cfg.sim.t_final
    monitors = (
        *config.settling_monitors(cfg, DTYPE),
        attitude_monitor(),
        chatter_monitor(cfg.sim.dt, window),
    )
    save_every = 10
    traj, summ = _tight_rollout(system, x0, cfg, monitors, save_every)
    ref = montecarlo.result_arrays(
        jax.tree.map(lambda a: a[None], traj), jax.tree.map(lambda a: a[None], summ)
    )
    for k in ("eta_final", "eta", "tau", "settle_time", "chatter_sq", "chatter_t"):
        np.testing.assert_allclose(res[k][FLAGGED], ref[k][0], rtol=1e-9, atol=RERUN_TOL)
    # the stored position errors follow the re-run too
    err = np.linalg.norm(ref["eta"][0, :, :3] - np.asarray(cfg.target.eta_d)[:3], axis=-1)
    np.testing.assert_allclose(got["pos_error"][FLAGGED], err, atol=RERUN_TOL)
    # the noise is the member's own: another key's draws end elsewhere
    other = closed_loop.initial_state(system, eta0, key=sensing.member_keys(sec.seed, N)[0])
    _, summ_other = _tight_rollout(system, other, cfg, monitors, save_every)
    assert np.linalg.norm(summ_other.final.eta[:3] - ref["eta_final"][0, :3]) > 1e3 * RERUN_TOL
    # the statistics: the plain batch with member 1 replaced
    plain = off["methods"]["filter"]["members"]
    expected = {k: np.array(v) for k, v in plain.items()}
    for k in ("diverged", "eta_final", "settle_time", "target_set_time", "chatter_sq"):
        expected[k][FLAGGED] = ref[k][0]
    expected["chatter_t"][FLAGGED] = ref["chatter_t"][0]
    expected["verification"] = res["verification"]
    want = _expected_stats(expected, np.asarray(cfg.target.eta_d))
    _assert_stats_close(studies._stats(expected, np.asarray(cfg.target.eta_d)), want)
    _assert_stats_close(got["stats"], want)


@pytest.mark.slow
def test_sensing_study_without_verification_is_the_plain_batch(sensing_runs):
    off, on = sensing_runs
    cfg = _cfg(SENSING_ROTATION, False)
    plain = off["methods"]["filter"]
    assert "verification" not in plain["members"] and "verification" not in plain["stats"]
    # the flagged member by the fixed step, alone with its key and the study's former monitors
    system, sec = _filter_system(cfg)
    key = sensing.member_keys(sec.seed, N)[FLAGGED]
    x0 = closed_loop.initial_state(system, jnp.asarray(_poses(cfg)[FLAGGED], DTYPE), key=key)
    window = 0.5 * cfg.sim.t_final
    monitors = (config.settling_monitors(cfg, DTYPE)[0], chatter_monitor(cfg.sim.dt, window))
    _, summ = jax.jit(
        lambda s, x: rollouts.rollout(
            s,
            x,
            cfg.sim.dt,
            config.n_steps(cfg),
            monitors=monitors,
            sim=Sim(method=cfg.sim.method, save_every=10),
        )
    )(system, x0)
    m = plain["members"]
    np.testing.assert_allclose(m["eta_final"][FLAGGED], summ.final.eta, atol=PLAIN_TOL)
    np.testing.assert_allclose(m["chatter_sq"][FLAGGED], summ.monitors[1].sq, rtol=1e-9)
    # verification on changed that member only
    res = on["methods"]["filter"]["members"]
    assert np.linalg.norm(res["eta_final"][FLAGGED] - m["eta_final"][FLAGGED]) > 1e3 * RERUN_TOL
    np.testing.assert_array_equal(
        np.delete(res["eta"], FLAGGED, 0), np.delete(m["eta"], FLAGGED, 0)
    )
