"""The adaptive integrators (diffrax Tsit5 / Dopri5): the paper scenario against scipy's DOP853
on the independent NumPy right-hand side, forward-mode gradients against central differences,
one vehicle against a batch inside jit and vmap, and the verified Monte-Carlo members."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference_solutions import dop853

import auvjax as A
from auvjax import config, integrators
from auvjax.analysis import verification
from auvjax.cli import main
from auvjax.experiments import montecarlo

#: max |eta_tsit5 - eta_dop853| over 60 s at the default sim.rtol / sim.atol, every component
#: (each step's error within atol + rtol |y|, 1e-6 of the metre-sized pose, accumulated over
#: the stable loop's 60 s: 1e-5; DOP853 at rtol 1e-10 adds nothing; seen 8.3e-7)
SOLVE_IVP_TOL = 1e-5
#: relative gap of a forward-mode derivative to central differences
#: (h = 1e-2 on K_d = 300: truncation (h / K_d)^2 ~ 1e-9; Tsit5's error at rtol 1e-10, which
#: moves with the accepted steps, over 2 h: 1e-10 |eta| / 1e-2 ~ 1e-8 m per unit K_d against
#: derivatives of ~1e-4 m: 5e-5; seen 8.6e-6)
GRAD_RTOL = 5e-5
#: Tsit5's tolerances in the batch-against-one-vehicle test
BATCH_RTOL, BATCH_ATOL = 1e-8, 1e-10
#: The batch and one-vehicle programs round differently (their fusions differ, and differ again
#: with the CPU's vector width), and the step-size controller turns a rounding difference into
#: different accepted steps: both results are then solutions the controller accepted, each step's
#: error within atol + rtol |y|, so they may differ by that much (one share of it), not by a
#: machine's rounding (a hundredth of it failed on an AVX-512 machine: 1.24e-12 against 1e-12).
#: A member mixed up with another differs by the size of the state itself.
BATCH_SHARE = 1.0
PAPER_ETA0 = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])
#: the two violent starts of ``montecarlo --n 4000 --seed 3`` and their confirmed settling
#: times (an independent DOP853 solution at rtol 1e-11)
VIOLENT = [357, 1534]
VIOLENT_SETTLE_S = [17.55, 17.53]
#: the settling instant is sampled every dt = 0.01 and the times above are rounded to it; the
#: float32 run's error (eps32 of the pose, and the adaptive tolerances) moves the crossing by
#: that error over the error's rate: a few steps, 0.05 s
SETTLE_TOL_S = 0.05
FINAL_TOL_M = 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("method", ["tsit5", "dopri5"])
def test_paper_scenario_matchesdop853(tmp_path, method):
    out = tmp_path / method
    argv = ["paper", "--x64", "--no-figures", "--out", str(out), "--set"]
    assert main([*argv, f'sim.method="{method}"']) == 0
    traj = dict(np.load(out / "trajectory.npz"))
    assert traj["eta"].shape == (6001, 6)
    ref = dop853(PAPER_ETA0, traj["t"], 60.0)
    err = np.abs(traj["eta"] - ref).max(axis=0)
    assert np.all(err < SOLVE_IVP_TOL), err


def test_adaptive_step_beats_rk4_on_a_violent_start():
    """At dt = 0.01 RK4 overshoots the pitch limit from member 357 (Euler attitude) and freezes
    it as diverged; Tsit5 on the same output grid shrinks its substeps and follows it."""
    eta0 = montecarlo.draw_poses(4000, 3, np.asarray(A.controller.PAPER_TARGET), (0.0, 10.0), 0.5)[
        357
    ]
    system = A.make_system(A.odin(), A.paper_controller())
    x0 = A.initial_state(system, eta0)
    outs = {}
    for method in ("rk4", "tsit5"):
        fn = jax.jit(
            lambda s, x, m=method: A.rollout(s, x, 0.01, 100, store=False, sim=A.Sim(method=m))
        )
        outs[method] = fn(system, x0)[1]
    assert bool(outs["rk4"].diverged)
    assert not bool(outs["tsit5"].diverged)


def _final_eta(k_d, method, n_steps=300, rtol=1e-10, atol=1e-12):
    ctrl = A.paper_controller()
    gains = ctrl.gains
    ctrl = A.controller.Controller(
        A.controller.Gains(
            k_d=k_d * jnp.ones(6),
            k_v=gains.k_v,
            lam=gains.lam,
            delta=gains.delta,
            k_filt=gains.k_filt,
            alpha=gains.alpha,
            k_nu=gains.k_nu,
        ),
        ctrl.regions,
        ctrl.eta_d,
        ctrl.law,
    )
    system = A.make_system(A.odin(), ctrl)
    x0 = A.initial_state(system, jnp.asarray(PAPER_ETA0))
    _, summ = A.rollout(
        system, x0, 0.01, n_steps, store=False, sim=A.Sim(method=method, rtol=rtol, atol=atol)
    )
    return summ.final.eta


@pytest.mark.slow
def test_forward_mode_gradient_matches_central_differences():
    k_d = 300.0
    grad = jax.jit(jax.jacfwd(lambda k: _final_eta(k, "tsit5")))(k_d)
    h = 1e-2
    fd = (_final_eta(k_d + h, "tsit5") - _final_eta(k_d - h, "tsit5")) / (2 * h)
    assert np.all(np.isfinite(grad))
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=0, atol=GRAD_RTOL * scale)


@pytest.mark.slow
def test_batch_equals_one_vehicle_rollouts_inside_jit_and_vmap():
    system = A.make_system(A.odin(), A.paper_controller(), attitude="quaternion")
    eta0 = np.array([PAPER_ETA0, [3.0, 1.0, 2.0, 0.3, -0.4, 0.5], [9.0, -2.0, 6.0, -0.1, 0.2, 0]])
    x0 = A.initial_states(system, eta0)
    kw = dict(sim=A.Sim(method="tsit5", save_every=50, rtol=BATCH_RTOL, atol=BATCH_ATOL))
    tol = dict(rtol=BATCH_SHARE * BATCH_RTOL, atol=BATCH_SHARE * BATCH_ATOL)
    traj_b, summ_b = A.rollout_batch(system, x0, 0.01, 200, **kw)
    for i, e in enumerate(eta0):
        traj, summ = jax.jit(lambda s, x: A.rollout(s, x, 0.01, 200, **kw))(
            system, A.initial_state(system, e)
        )
        np.testing.assert_allclose(traj_b.eta[i], traj.eta, **tol)
        np.testing.assert_allclose(traj_b.quat[i], traj.quat, **tol)
    assert not np.any(summ_b.diverged)


def test_integrator_table_and_failed_interval():
    assert integrators.is_adaptive("tsit5") and not integrators.is_adaptive("rk4")

    def stiff(x):
        return -1e9 * x

    # more substeps than MAX_SUBSTEPS: NaN, which a rollout flags as divergence
    out = integrators.adaptive(stiff, jnp.ones(3), 1.0, rtol=1e-12, atol=1e-14)
    assert np.all(np.isnan(out))
    ok = integrators.adaptive(lambda x: -x, jnp.ones(3), 1.0, rtol=1e-10, atol=1e-12)
    # Tsit5 at rtol 1e-10: the global error a small multiple of rtol over one time constant
    np.testing.assert_allclose(ok, np.exp(-1.0), rtol=1e-8)


# ---- verified Monte-Carlo members ---------------------------------------------------------------


@pytest.fixture(scope="module")
def violent_batch():
    """Members 357 and 1534 of ``montecarlo --n 4000 --seed 3`` and two ordinary members, in
    the default float32 run, before and after verification."""
    cfg = config.load_config()
    dtype = jnp.float32
    eta0 = montecarlo.draw_poses(4000, 3, cfg.target.eta_d, (0.0, 10.0), 0.5)[[*VIOLENT, 0, 1]]
    system = config.build_system(cfg, dtype)
    raw = montecarlo.simulate_batch(system, eta0, cfg, dtype, progress=False)
    res = montecarlo.verify_members(system, eta0, raw, cfg, dtype)
    return cfg, dtype, eta0, system, raw, res


@pytest.mark.xdist_group("adaptive-violent")  # one worker builds violent_batch
@pytest.mark.slow
def test_violent_members_are_verified_and_confirmed(violent_batch):
    cfg, dtype, _, _, raw, res = violent_batch
    eta_d = np.asarray(cfg.target.eta_d)
    # the fixed step got both wrong: one frozen as diverged, one with a jump of V
    assert raw["diverged"][0] and raw["v_increase_count"][1] > 0
    err = np.linalg.norm(res["eta_final"][:2, :3] - eta_d[:3], axis=1)
    assert np.all(err < FINAL_TOL_M), err
    assert not np.any(res["diverged"][:2])
    np.testing.assert_allclose(res["settle_time"][:2], VIOLENT_SETTLE_S, atol=SETTLE_TOL_S)
    assert np.all(np.isfinite(res["eta"][:2])) and np.all(res["V"][:2, -1] < res["V"][:2, 0])
    stats = montecarlo.batch_statistics(res, cfg, dtype)
    assert stats["verification"] == {
        "flagged": 2,
        "resolved": 2,
        "unresolved": 0,
        "unresolved_indices": [],
    }
    assert stats["success_rate"] == 1.0 and stats["diverged"]["count"] == 0
    # the ordinary members are untouched
    for k in montecarlo.RESULT_KEYS:
        # bit-identical: unflagged members keep the batch's own results
        np.testing.assert_array_equal(res[k][2:], raw[k][2:])


@pytest.mark.xdist_group("adaptive-violent")  # one worker builds violent_batch
@pytest.mark.slow
def test_unconfirmed_members_are_unresolved_and_not_successes(violent_batch, monkeypatch):
    cfg, dtype, eta0, system, raw, _ = violent_batch
    monkeypatch.setattr(
        verification, "agree", lambda a, b, dt, tol: np.zeros(len(a["diverged"]), bool)
    )
    cfg = config.merge(cfg, {"montecarlo": {"verify": {"levels": 2}}})
    res = montecarlo.verify_members(system, eta0, raw, cfg, dtype)
    stats = montecarlo.batch_statistics(res, cfg, dtype)
    assert stats["verification"]["unresolved_indices"] == [0, 1]
    assert stats["success_rate"] == 0.5


def test_flag_criteria():
    n = 6
    res = {
        "diverged": np.array([0, 1, 0, 0, 0, 0], bool),
        # member 2: a single rise of V beyond its tolerance is enough to flag it
        "v_increase_count": np.array([0, 0, 1, 0, 0, 0]),
        "pitch_max": np.array([0.5, 1.0, 0.5, 1.53, 0.5, 1.50]),
        "rate_max": np.array([5.0, 5.0, 5.0, 5.0, 30.0, 20.0]),
    }
    f = verification.flag(res, 0.01, "euler", pitch_margin=0.05, max_rotation=0.25)
    assert f.flagged.tolist() == [False, True, True, True, True, False]
    assert f.singular.tolist() == [False, True, False, True, False, False]
    q = verification.flag(res, 0.01, "quaternion", pitch_margin=0.05, max_rotation=0.25)
    assert q.flagged.tolist() == [False, True, True, False, True, False]
    assert not q.singular.any()
    assert len(res["diverged"]) == n
    # outside Theorem 1's closed loop (saturated thrusters, noise, mismatch) V may rise in the
    # exact solution: the rise flags nothing there, the other criteria still do
    r = verification.flag(res, 0.01, "euler", 0.05, 0.25, theorem_applies=False)
    assert r.flagged.tolist() == [False, True, False, True, True, False]


@pytest.mark.slow
def test_rising_v_of_a_saturated_loop_is_not_verified(tmp_path):
    """With thrusters at a hard clip the paper's law is not what acts, V rises in members that
    are integrated well, and those members are not re-run (only the ideal loop's V vouches for
    the step)."""
    from auvjax import cli

    out = tmp_path / "mc"
    args = ["montecarlo", "--n", "32", "--seed", "0", "--chunk", "32", "--quiet", "--no-figures"]
    args += ["--set", "sim.t_final=20.0", "--set", 'actuators.thrusters="odin"']
    args += ["--set", 'actuators.saturation="clip"', "--set", "actuators.thrust_max=40.0"]
    assert cli.main([*args, "--out", str(out)]) == 0
    st = json.loads((out / "summary.json").read_text())["statistics"]
    assert st["v_check"]["members_with_increase_beyond_tolerance"] > 0
    with np.load(out / "montecarlo.npz") as z:
        rate_ok = z["rate_max"] * 0.01 <= 0.25
        pitch_ok = z["pitch_max"] < np.pi / 2 - 0.05
        calm = rate_ok & pitch_ok & ~z["diverged"]
        v_rose = z["v_increase_count"] > 0
    assert np.any(calm & v_rose)
    assert st["verification"]["flagged"] == int(np.sum(~calm))


def test_verification_off_is_the_plain_batch(tmp_path):
    out = tmp_path / "mc"
    argv = ["montecarlo", "--n", "4", "--chunk", "4", "--no-figures", "--quiet", "--out"]
    assert main([*argv, str(out), "--set", "sim.t_final=1.0", "--no-verify"]) == 0
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert "verification" not in summary["statistics"]
    assert summary["settings"]["verify"] is False
    out2 = tmp_path / "mc2"
    assert main([*argv, str(out2), "--set", "sim.t_final=1.0"]) == 0
    summary = json.loads((out2 / "summary.json").read_text())
    assert summary["statistics"]["verification"]["flagged"] == 0
    a, b = np.load(out / "montecarlo.npz"), np.load(out2 / "montecarlo.npz")
    for k in montecarlo.RESULT_KEYS:
        # bit-identical: the same program on the same inputs, nothing flagged to redo
        np.testing.assert_array_equal(a[k], b[k])
