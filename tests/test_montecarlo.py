"""Monte-Carlo statistics on hand-built trajectories, batch = single rollouts, the command."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference

from auvjax import batch, config
from auvjax.analysis.monitors import SettleState, fold, settle_monitor, v_check_monitor
from auvjax.analysis.statistics import percentile
from auvjax.cli import main
from auvjax.closed_loop import initial_state
from auvjax.experiments import montecarlo
from auvjax.io import results
from auvjax.rollouts import Sample, Sim, rollout

ETA_D = (8.0, 0.0, 5.0, 0.2, 0.15, 0.2)
DT = 0.1
#: float64 batch members against single rollouts: same arithmetic, only fusion may differ.
#: eps (2.2e-16) per step, times 100 steps and the loop's gains (K_d = 300): ~1e-12, 1e-10.
BATCH_RTOL = 1e-10
#: JAX against the independent NumPy reference over a short horizon, float64.
#: Both RK4 at dt = 0.01, so only round-off: eps times 100 steps and the loop's gains on the
#: metre-sized pose, ~1e-12; 1e-9 with room for differently grouped formulas.
REFERENCE_ATOL = 1e-9

# Shapes shared by the batch test and the CLI test, so the vmapped rollout compiles once.
SHORT = ["sim.t_final=1.0"]
CHUNK, SAVE_EVERY = 100, 10


def _samples(t, err):
    """Samples at times t (T,) with pose error err (T, 6) about ETA_D; V falls linearly."""
    t = jnp.asarray(t)
    eta = jnp.asarray(ETA_D) + jnp.asarray(err)
    z = jnp.zeros_like(eta)
    return Sample(t, eta, z, z, z, 100.0 - t)


def _profile():
    """x error 2 (t < 3), 0.05 (3 <= t < 5), 0.5 (5 <= t < 6), 0 after; phi error 0.2 until
    t = 2, 0.01 after. Sampled every 0.1 s on [0, 10]."""
    t = np.round(np.arange(101) * DT, 10)
    err = np.zeros((t.size, 6))
    err[:, 0] = np.select([t < 3, t < 5, t < 6], [2.0, 0.05, 0.5], 0.0)
    err[:, 3] = np.where(t < 2, 0.2, 0.01)
    return t, err


def test_settling_times_of_a_known_trajectory():
    t, err = _profile()
    mon = settle_monitor(ETA_D, 0.1, 0.05, 1.0, 1.0, "printed")
    st = fold(mon, _samples(t, err))
    # sample instants of a float64 time grid: their round-off, ~1e-15, under approx's 1e-6
    assert float(st.ball) == pytest.approx(6.0)
    np.testing.assert_allclose(st.axes, [6.0, 0.0, 0.0, 2.0, 0.0, 0.0], atol=1e-12)
    assert float(st.region) == pytest.approx(3.0)  # |e| <= r1 from t = 3 on


def test_repulsive_target_set_excludes_the_inner_ball():
    t, err = _profile()
    st = fold(settle_monitor(ETA_D, 0.1, 0.05, 1.0, 0.3, "repulsive"), _samples(t, err))
    assert math.isinf(float(st.region))  # ends at the centre, inside the repulsive ball
    t2 = t
    err2 = err.copy()
    err2[t2 >= 6, 0] = 0.5
    st2 = fold(settle_monitor(ETA_D, 0.1, 0.05, 1.0, 0.3, "repulsive"), _samples(t2, err2))
    assert float(st2.region) == pytest.approx(5.0)


@pytest.mark.parametrize(
    ("last_err", "expected"),
    [(0.0, 6.0), (0.2, math.inf)],  # outside at the final sample: never settled
)
def test_settling_needs_the_final_sample_inside(last_err, expected):
    t, err = _profile()
    err[-1, 0] = last_err
    st = fold(settle_monitor(ETA_D, 0.1, 0.05, 1.0, 1.0), _samples(t, err))
    assert float(st.ball) == expected


def test_inside_from_the_start_settles_at_zero():
    t = np.arange(11) * DT
    st = fold(settle_monitor(ETA_D, 0.1, 0.05, 1.0, 1.0), _samples(t, np.zeros((11, 6))))
    assert float(st.ball) == 0.0 and float(st.region) == 0.0


def test_monitor_inside_a_rollout_matches_the_stored_trajectory():
    """The settle monitor inside a real rollout agrees with settling computed afterwards from
    every stored step (same settings as tests/test_cli_paper.py::test_x64: one compilation)."""
    from auvjax.experiments import paper

    cfg = config.load_config(overrides=["sim.t_final=20", "settle.pos_tol=0.5"])
    run = paper.simulate(cfg, jnp.float64)
    traj, settle = run["trajectory"], run["summary"]["settling_time_s"]
    eb = traj["eta"] - np.asarray(ETA_D)
    inside = (np.linalg.norm(eb[:, :3], axis=1) <= 0.5) & np.all(np.abs(eb[:, 3:]) <= 0.05, axis=1)
    last_out = np.flatnonzero(~inside)[-1]
    assert inside[-1] and last_out > 0
    # the same sample instant (float64, approx's default rel 1e-6 to spare)
    assert settle["pose"] == pytest.approx(traj["t"][last_out + 1])
    for i, axis in enumerate(montecarlo.AXES):
        tol = 0.5 if i < 3 else 0.05
        out_i = np.flatnonzero(np.abs(eb[:, i]) > tol)
        expected = 0.0 if out_i.size == 0 else traj["t"][out_i[-1] + 1]
        assert settle[axis] == pytest.approx(expected), axis


@pytest.mark.parametrize(("v_atol", "count"), [(0.0, 2), (0.3, 1), (1.0, 0)])
def test_v_check_counts_increases_beyond_tolerance(v_atol, count):
    v = jnp.asarray([10.0, 9.0, 9.5, 8.0, 8.00001, 7.0, 7.2])  # increases 0.5, 1e-5, 0.2
    s = Sample(jnp.arange(7.0), jnp.zeros((7, 6)), jnp.zeros((7, 6)), jnp.zeros((7, 6)),
               jnp.zeros((7, 6)), v)  # fmt: skip
    st = fold(v_check_monitor(1e-3, v_atol), s)  # tolerance 1e-3 * max(10, 1) + v_atol
    assert int(st.count) == count
    assert float(st.v0) == 10.0


def test_v_tolerances_scale_with_the_gains_and_the_dtype():
    cfg = config.load_config(overrides=["controller.k_d=[1, 1, 1, 1, 1, 1]", "controller.lam=0.5"])
    rtol, atol = montecarlo.v_tolerances_of(cfg, np.float32)
    assert rtol == 1e-6
    # S = 6 * 1 / 0.5 + 6 * 400 / (1 * 1) = 2412
    assert atol == pytest.approx(4 * np.finfo(np.float32).eps * 2412.0)
    rtol64, atol64 = montecarlo.v_tolerances_of(cfg, np.float64)
    assert rtol64 == 1e-9 and atol64 == pytest.approx(4 * np.finfo(np.float64).eps * 2412.0)


@pytest.mark.parametrize(
    ("x", "q", "expected"),
    [
        ([1, 2, 3, 4], 50, 2),
        ([1, 2, 3, 4], 90, 4),
        ([4, 1, 3, 2], 25, 1),
        (list(range(1, 101)), 50, 50),
        (list(range(1, 101)), 90, 90),
        (list(range(1, 101)), 99, 99),
        ([1.0, math.inf], 50, 1.0),
        ([1.0, math.inf], 90, math.inf),
        ([7.0], 99, 7.0),
    ],
)
def test_percentile_is_the_inverted_cdf(x, q, expected):
    assert percentile(x, q) == expected


def test_percentile_of_nothing_is_nan():
    assert math.isnan(percentile([], 50))


def test_statistics_of_a_synthetic_batch():
    eta_d = np.asarray(ETA_D)
    eta_final = np.tile(eta_d, (4, 1))
    eta_final[:, 0] += [0.01, 0.02, 0.3, 5.0]
    settle = SettleState(
        ball=np.array([1.0, 2.0, np.inf, 0.5]),
        axes=np.tile([[1.0, 0, 0, 0, 0, 0]], (4, 1)),
        region=np.array([0.5, np.inf, 3.0, 0.1]),
    )
    stats = montecarlo.statistics(
        eta_final=eta_final,
        eta_d=eta_d,
        settle=settle,
        peak_tau=np.array([[10.0] * 6, [20.0] * 6, [30.0] * 6, [1e9] * 6]),
        v_max_increase=np.array([-1.0, 0.5, 0.0, 1e9]),
        v_count=np.array([0, 3, 0, 7]),
        v_tol=np.ones(4),
        diverged=np.array([False, False, False, True]),
    )
    assert stats["n"] == 4
    assert stats["success_rate"] == 0.75  # members 0, 1 settled; 2 reached the target set
    assert stats["settled_rate"] == 0.5
    assert stats["target_set_rate"] == 0.5
    assert stats["settling_time_s"] == {"p50": 2.0, "p90": math.inf, "p99": math.inf}
    # a float64 norm of the given errors: a few ulp under approx's default rel 1e-6
    assert stats["final_error"]["position_m"]["p50"] == pytest.approx(0.02)
    assert stats["final_error"]["position_m"]["p99"] == pytest.approx(0.3)
    assert stats["peak_abs_tau"]["surge"] == {"p50": 20.0, "p90": 30.0, "p99": 30.0}
    assert stats["v_check"]["members_with_increase_beyond_tolerance"] == 1
    assert stats["v_check"]["indices"] == [1]
    assert stats["v_check"]["largest_increase"] == 0.5
    assert stats["diverged"] == {"count": 1, "indices": [3]}


def test_pose_distribution():
    poses = montecarlo.draw_poses(4000, 3, ETA_D, distance=(0.0, 10.0), angle=0.5)
    r = np.linalg.norm(poses[:, :3] - np.asarray(ETA_D[:3]), axis=1)
    assert poses.shape == (4000, 6)
    assert r.max() <= 10.0
    # uniform in the ball: P(r <= R/2) = 1/8; 4000 draws give a standard error of 0.005
    assert abs(np.mean(r <= 5.0) - 0.125) < 0.025
    assert np.all(np.abs(poses[:, 3:]) <= 0.5)
    assert abs(np.mean(np.abs(poses[:, 3:]) <= 0.25) - 0.5) < 0.03
    np.testing.assert_array_equal(poses, montecarlo.draw_poses(4000, 3, ETA_D))
    assert not np.array_equal(poses, montecarlo.draw_poses(4000, 4, ETA_D))


@pytest.mark.slow
def test_batch_of_256_equals_single_rollouts():
    cfg = config.load_config(overrides=SHORT)
    dtype = jnp.float64
    system = config.build_system(cfg, dtype)
    eta0 = montecarlo.draw_poses(256, 11, ETA_D)
    res = montecarlo.simulate_batch(
        system, eta0, cfg, dtype, chunk=CHUNK, save_every=SAVE_EVERY, progress=False
    )
    assert res["eta"].shape == (256, 11, 6) and res["t"][-1] == pytest.approx(1.0)
    mons = montecarlo.settling_monitors(cfg, dtype)
    single = jax.jit(
        lambda x: rollout(system, x, 0.01, 100, monitors=mons, sim=Sim(save_every=SAVE_EVERY))
    )
    for i in range(256):
        traj, summ = single(initial_state(system, jnp.asarray(eta0[i])))
        # tau and V carry the gains (~1e2 to 1e3) over the pose: atol 1e-9
        for key, arr in (("eta", traj.eta), ("nu", traj.nu), ("tau", traj.tau), ("V", traj.v)):
            np.testing.assert_allclose(res[key][i], arr, rtol=BATCH_RTOL, atol=1e-9, err_msg=key)
        np.testing.assert_allclose(res["peak_tau"][i], summ.peak_tau, rtol=BATCH_RTOL)
        assert res["settle_time"][i] == float(summ.monitors[0].ball)
        assert res["diverged"][i] == bool(summ.diverged)
    # and the batch against the independent NumPy reference
    p, c = reference.odin_params(), reference.paper_controller()
    x0 = np.concatenate([eta0, np.zeros_like(eta0), -(eta0 - np.asarray(ETA_D))], axis=1)
    xf = reference.simulate_batch(p, c, x0, 0.01, 100, store=False)
    np.testing.assert_allclose(res["eta_final"], xf[:, :6], atol=REFERENCE_ATOL)


@pytest.mark.slow
def test_montecarlo_command_writes_its_files(tmp_path, capsys):
    out = tmp_path / "mc"
    argv = ["montecarlo", "--n", "120", "--seed", "5", "--chunk", str(CHUNK), "--save-every",
            str(SAVE_EVERY), "--x64", "--quiet", "--out", str(out)]  # fmt: skip
    for s in SHORT:
        argv += ["--set", s]
    assert main(argv) == 0, capsys.readouterr().err
    data = np.load(out / "montecarlo.npz")
    n, t_len = 120, 11
    assert data["t"].shape == (t_len,) and data["t"][-1] == pytest.approx(1.0)
    for key in ("eta", "nu", "tau", "eps"):
        assert data[key].shape == (n, t_len, 6), key
    assert data["V"].shape == (n, t_len)
    assert data["diverged"].shape == (n,) and data["diverged"].dtype == bool
    np.testing.assert_array_equal(data["eta0"], montecarlo.draw_poses(n, 5, ETA_D))
    # the float64 run starts at the drawn pose: exact up to allclose's default rtol 1e-7
    np.testing.assert_allclose(data["eta"][:, 0], data["eta0"])
    summary = json.loads((out / "summary.json").read_text())
    stats = summary["statistics"]
    assert stats["n"] == n
    assert set(stats["settling_time_s"]) == {"p50", "p90", "p99"}
    assert set(stats["peak_abs_tau"]) == {"surge", "sway", "heave", "roll", "pitch", "yaw"}
    assert stats["diverged"] == {"count": 0, "indices": []}
    assert summary["metadata"]["seed"] == 5 and summary["metadata"]["dtype"] == "float64"
    assert summary["metadata"]["config"]["montecarlo"]["n"] == n
    npz_meta = results.npz_metadata(out / "montecarlo.npz")
    assert {k: npz_meta[k] for k in ("seed", "dtype", "config")} == {
        k: summary["metadata"][k] for k in ("seed", "dtype", "config")
    }
    assert npz_meta["jax_version"] and npz_meta["device"] and npz_meta["version"]
    assert not (out / "partial").exists()
    peak = np.max(data["peak_tau"], axis=0)
    assert np.all(peak >= np.max(np.abs(data["tau"]), axis=(0, 1)))  # every step vs stored grid
    for name in ("mc_paths3d", "mc_error_envelope", "mc_settling_hist", "mc_torque_envelope"):
        png = (out / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(png) < 400_000, name


@pytest.mark.parametrize(
    ("args", "key"),
    [
        (["--n", "0"], "montecarlo.n"),
        (["--set", "poses.angle=1.6"], "poses.angle"),
        (["--save-every", "7"], "montecarlo.save_every"),
    ],
)
def test_montecarlo_bad_input(tmp_path, capsys, args, key):
    status = main(["montecarlo", *args, "--out", str(tmp_path / "o"), *sum(
        (["--set", s] for s in SHORT), [])])  # fmt: skip
    err = capsys.readouterr().err
    assert status == 2 and key in err and err.count("\n") == 1


def test_new_gains_do_not_recompile_the_batch():
    """The V check's tolerance depends on the gains; it is computed from the traced gains, so a
    second gain set of the same shapes reuses the compiled batch (and is really used)."""
    eta0 = montecarlo.draw_poses(4, 3, ETA_D)
    finals, tols = [], []
    for k_d in (300.0, 240.0):
        cfg = config.load_config(
            overrides=["sim.t_final=0.5", "montecarlo.save_every=10", f"controller.k_d={k_d}"]
        )
        system = config.build_system(cfg, jnp.float64)
        res = montecarlo.simulate_batch(system, eta0, cfg, jnp.float64, chunk=4, progress=False)
        if k_d == 300.0:
            size = batch.rollout_batch._cache_size()
        finals.append(res["eta_final"])
        tols.append(montecarlo.v_tolerances_of(cfg, jnp.float64)[1])
    assert batch.rollout_batch._cache_size() == size
    assert not np.allclose(finals[0], finals[1])  # the new gains took effect
    assert tols[1] < tols[0]  # and the tolerance follows them (S = sum k_d / lam + ...)
