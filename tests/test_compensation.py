"""Compensation of unknown weight, buoyancy and CG (``auvjax.compensation``): the regressor and the
potential, "none" bit for bit, the estimates inside their box, W of the adaptive loop never
rising, both batch layouts and quaternion attitude, gradients in Gamma, and the config errors."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import (
    batch,
    cli,
    closed_loop,
    compensation,
    config,
    controller,
    dynamics,
    kinematics,
    lyapunov,
    mismatch,
    rollouts,
    sensing,
    vehicle,
)
from auvjax.experiments.montecarlo import draw_poses
from auvjax.rollouts import Sim

jax.config.update("jax_enable_x64", True)

F64 = jnp.float64
CORE_RUN = Path(__file__).parent / "data" / "core_paper_2s.npz"
#: Relative bound of the comparison with the stored run under a JAX other than the one that
#: wrote it (a different compiler may round differently; a few thousand ulps of each dtype).
RTOL_OTHER_JAX = {"f64": 1e-12, "f32": 1e-3}
ADAPTIVE_RUN = Path(__file__).parent / "data" / "adaptive_2s.npz"
TARGET = np.asarray(controller.PAPER_TARGET)


def _cfg(sets=(), **controller_keys):
    keys = [f"controller.{k}={v}" for k, v in controller_keys.items()]
    return config.load_config(None, ["sim.dtype=float64", *keys, *sets])


def _system(mode="adaptive", plant=None, sets=(), **keys):
    cfg = _cfg(sets, compensation=mode, **keys)
    system = config.build_system(cfg, F64)
    if plant is not None:
        system = dataclasses.replace(system, plant=plant)
    return system


def _poses(n, seed=0, radius=10.0, angle=0.5):
    return jnp.asarray(draw_poses(n, seed, TARGET, (0.0, radius), angle), F64)


# ---- the parametrisation: g = Y theta = J^T Z theta, Z = d phi / d eta --------------------------


def test_regressor_and_potential_match_the_restoring_force():
    v = vehicle.odin(F64)
    plant = mismatch.perturb(v, 1.07, 0.96, jnp.asarray([0.01, -0.02, 0.03]))
    theta = compensation.theta_of(plant)
    rng = np.random.default_rng(1)
    for _ in range(8):
        eta = jnp.asarray(rng.normal(size=6) * [3, 3, 3, 0.6, 0.6, 2])
        g = dynamics.restoring(plant, eta)
        # two float64 forms of g(eta) on forces of ~1e2 to 1e3 N: eps times those, ~1e-13
        np.testing.assert_allclose(compensation.restoring(theta, eta), g, rtol=0, atol=1e-12)
        z = jax.jacfwd(compensation.potential_basis)(eta)  # (4, 6) = Z^T
        s = jnp.asarray(rng.normal(size=6))
        # Z^T s by hand against jacfwd's: a few float64 ops on O(1) terms, a few eps
        np.testing.assert_allclose(
            compensation.regressor_transpose_apply(eta, s), z @ s, rtol=0, atol=1e-13
        )
        # g(eta) = J^T grad P with grad P = Z theta: the potential force the update relies on
        # as above, through J^T (1 / cos(theta) up to ~10 here): 1e-11
        np.testing.assert_allclose(kinematics.jacobian(eta).T @ (z.T @ theta), g, atol=1e-11)


def test_soft_clip_its_integral_and_inverse():
    lo, hi = jnp.asarray(-3.0), jnp.asarray(13.0)  # bend width m = 2, inner band [-1, 11]
    x = jnp.linspace(-40.0, 40.0, 4001)
    y = compensation.soft_clip(x, lo, hi)
    assert bool(jnp.all((y >= lo) & (y <= hi)))
    assert bool(jnp.all(jnp.diff(y) >= -1e-15))
    near = (x > -10) & (x < 12)  # strictly inside and increasing until tanh rounds to 1
    assert bool(jnp.all((y[near] > lo) & (y[near] < hi) & (jnp.diff(y)[near[1:]] > 0)))
    inner = (x >= -1.0) & (x <= 11.0)
    np.testing.assert_array_equal(y[inner], x[inner])
    dh = jax.vmap(jax.grad(lambda t: lyapunov.soft_clip_integral(t, lo, hi)))(x)
    # autodiff of the closed-form integral against the clip itself: a few float64 ulp of |y|
    np.testing.assert_allclose(dh, y, atol=1e-12)
    mid = x[(x > -10) & (x < 22)]  # beyond, tanh is too flat to invert to 1e-6
    back = lyapunov.soft_clip_inverse(compensation.soft_clip(mid, lo, hi), lo, hi)
    # arctanh of tanh: eps over tanh's slope (1 - tanh^2 >= ~1e-10 within mid): 1e-6
    np.testing.assert_allclose(back, mid, rtol=1e-6, atol=1e-6)


def test_anti_windup_stops_outward_integration_only():
    lo, hi = jnp.asarray(-1.0), jnp.asarray(1.0)
    aw = compensation.anti_windup
    assert float(aw(jnp.asarray(2.0), jnp.asarray(1.0), lo, hi)) == 0.0
    assert float(aw(jnp.asarray(-2.0), jnp.asarray(1.0), lo, hi)) == -2.0
    assert float(aw(jnp.asarray(-2.0), jnp.asarray(-1.0), lo, hi)) == 0.0
    assert float(aw(jnp.asarray(2.0), jnp.asarray(0.0), lo, hi)) == 2.0


# ---- "none": the paper's run bit for bit --------------------------------------------------------


def test_none_is_the_paper_run_bit_for_bit():
    """compensation = "none" through the config equals the core path and the stored run of the
    code before compensation existed: bit for bit where this JAX wrote the stored run, to a stated
    rounding bound (:data:`RTOL_OTHER_JAX`) under another JAX, never skipped."""
    stored = np.load(CORE_RUN)
    same_jax = str(stored["jax_version"]) == jax.__version__
    for (dtype, name), law in itertools.product(
        ((jnp.float64, "f64"), (jnp.float32, "f32")), controller.LAWS
    ):
        sets = ["controller.compensation=none", "sim.t_final=2", f"controller.law={law}"]
        system = config.build_system(config.load_config(None, sets), dtype)
        assert system.ctrl.comp is None
        core = closed_loop.make_system(
            vehicle.odin(dtype), controller.paper_controller(law, "printed", dtype)
        )
        runs = []
        for s in (system, core):
            x0 = closed_loop.initial_state(s, jnp.asarray((1.5, 0.0, 1.0, 0.0, 0.0, 0.0), dtype))
            assert x0.comp is None
            runs.append(rollouts.rollout(s, x0, 0.01, 200)[0])
        for f in ("eta", "nu", "tau", "eps", "v"):
            a, b = (np.asarray(getattr(r, f)) for r in runs)
            np.testing.assert_array_equal(a, b, err_msg=f)
            ref = stored[f"{law}_{name}_{f}"]
            if same_jax:
                np.testing.assert_array_equal(a, ref, err_msg=f)
            else:
                # another JAX (XLA) may fuse and order the float ops differently: the same run
                # to a few thousand ulps of its dtype over the 200 steps, relative to its scale
                rtol = RTOL_OTHER_JAX[name]
                scale = float(np.max(np.abs(ref)))
                np.testing.assert_allclose(a, ref, rtol=rtol, atol=rtol * scale, err_msg=f)


# ---- the estimates stay in their box; the integral inside its bound -----------------------------


@pytest.mark.slow
def test_estimates_stay_inside_their_bounds():
    """A plant far outside the box (50 % heavier: W - B off by 600 N against a 200 N box) drives
    the estimate into the box's edge; the applied estimate stays inside [lo, hi] and the
    integral state stops winding up."""
    nominal = vehicle.odin(F64)
    plant = mismatch.perturb(nominal, 1.5, 1.0, jnp.asarray([0.02, -0.02, 0.0]))
    system = _system("adaptive", plant, theta_bound="[200,5,5,5]")
    x0 = batch.initial_states(system, _poses(8, seed=3))
    traj, summ = batch.rollout_batch(system, x0, 0.01, 3000, sim=Sim(save_every=10))
    assert not bool(np.any(summ.diverged))
    comp = system.ctrl.comp
    _, lo, hi = compensation.box(comp, system.model)
    eta = jnp.moveaxis(traj.eta, -1, 0)  # (6, N, T)
    chi = jnp.moveaxis(traj.comp, -1, 0)
    th_hat = compensation.estimate(comp, eta, chi)
    th_app = np.asarray(compensation.applied(comp, system.model, th_hat))
    lo_, hi_ = np.asarray(lo)[:, None, None], np.asarray(hi)[:, None, None]
    assert np.all((th_app >= lo_) & (th_app <= hi_))
    # the force parameter is pushed to the upper edge (the plant is heavier than any in the box)
    assert np.max(th_app[0]) > float(hi[0]) - 0.05 * 400.0
    # chi stops once theta_hat is past the box edge: it does not grow without bound
    drift = np.asarray(chi[0, :, -1] - chi[0, :, len(traj.t[0]) // 2])
    assert np.all(np.abs(drift) < 1.0)

    integ = _system("integral", plant, iota_max="[100,100,100,5,5,5]")
    x0 = batch.initial_states(integ, _poses(8, seed=3))
    traj, _ = batch.rollout_batch(integ, x0, 0.01, 3000, sim=Sim(save_every=10))
    lim = np.asarray(integ.ctrl.comp.iota_max)[None, None, :]
    assert np.all(np.abs(np.asarray(traj.comp)) <= lim * (1 + 1e-12))
    assert np.max(np.abs(np.asarray(traj.comp))[..., 2]) > 0.99 * 100.0


# ---- W of the adaptive loop: never rises beyond integration error ------------------------------


def _w_check(system, n, seed=0):
    cfg = _cfg(compensation="adaptive")
    x0 = batch.initial_states(system, _poses(n, seed))
    mons = config.settling_monitors(cfg, F64)
    traj, summ = batch.rollout_batch(
        system, x0, 0.01, config.n_steps(cfg), store=True, monitors=mons, sim=Sim(save_every=100)
    )
    w0 = np.asarray(traj.v[:, 0])
    return np.asarray(summ.v_max_increase), w0, np.asarray(summ.monitors[1].count), summ


@pytest.mark.slow
def test_w_never_increases_with_true_parameters_256_poses():
    """W = V + Q + beta (J^-1 s)^T M nu along 256 random poses (float64, RK4, dt = 0.01 s,
    60 s) never rises by more than the V check's tolerance (settle.v_rtol64 * max(W(0), 1) +
    v_ulps eps S); in fact every step lowers it."""
    system = _system("adaptive")
    inc, w0, count, summ = _w_check(system, 256)
    assert not bool(np.any(summ.diverged))
    assert int(count.sum()) == 0
    # the V check's own bound: RK4's local error and float64 rounding, ~1e-10 of W(0)
    assert np.all(inc <= 1e-9 * np.maximum(w0, 1.0))
    # the pose error decays: W is not merely bounded
    eb = np.asarray(summ.final.eta) - TARGET
    assert np.median(np.linalg.norm(eb[:, :3], axis=1)) < 0.05


@pytest.mark.slow
def test_w_never_increases_under_mismatch_inside_the_box():
    """W with the plant's true theta also falls when the plant differs from the model (10 %
    spread, vmap over plants), and it rises once beta breaks the stated condition."""
    nominal = vehicle.odin(F64)
    mm = mismatch.Mismatch(mass_std=0.1, volume_std=0.1, r_g_std=0.005, added_mass_std=0.1)
    plants = mismatch.sample_plants(nominal, mm, jax.random.PRNGKey(4), 16)
    for beta, rises in ((0.025, False), (0.1, True)):
        system = _system("adaptive", beta=beta)
        systems = mismatch.batched_systems(system, plants)
        x0 = batch.initial_states(system, _poses(16, seed=5))
        _, summ = batch.rollout_batch(systems, x0, 0.01, 6000, store=False, batched_system=True)
        inc = np.asarray(summ.v_max_increase)
        assert np.all(np.isfinite(inc))
        assert bool(np.any(inc > 1e-6)) == rises, (beta, inc.max())


# ---- layouts and attitude -----------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["adaptive", "integral"])
def test_batch_last_vmapped_and_single_agree(mode):
    plant = mismatch.perturb(vehicle.odin(F64), 1.1, 0.97, jnp.asarray([0.0, 0.01, 0.0]))
    system = _system(mode, plant)
    eta0 = _poses(3, seed=6)
    x0 = batch.initial_states(system, eta0)
    last, s_last = batch.rollout_batch(system, x0, 0.01, 400, sim=Sim(save_every=40))
    vm, s_vm = batch.rollout_batch(
        batch.stack_systems([system] * 3),
        x0,
        0.01,
        400,
        batched_system=True,
        sim=Sim(save_every=40),
    )
    # one compiled program for the three single rollouts (eager calls would each compile)
    single = jax.jit(
        lambda e: rollouts.rollout(
            system, closed_loop.initial_state(system, e), 0.01, 400, sim=Sim(save_every=40)
        )[0]
    )
    for i in range(3):
        one = single(eta0[i])
        for f in ("eta", "nu", "tau", "v", "comp"):
            ref = np.asarray(getattr(one, f))
            # the same float64 arithmetic fused differently: eps per step, times 400 steps and
            # the loop's gains (K_d = 300), ~1e-11: 1e-9
            np.testing.assert_allclose(np.asarray(getattr(last, f))[i], ref, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(np.asarray(getattr(vm, f))[i], ref, rtol=1e-9, atol=1e-9)
    quat = closed_loop.with_attitude(system, "quaternion")
    qt, _ = batch.rollout_batch(
        quat, batch.initial_states(quat, eta0), 0.01, 400, sim=Sim(save_every=40)
    )
    # the two attitudes integrate different coordinates: equal to the step's truncation error
    # (RK4 at dt = 0.01 on each: O(dt^4) of the state, ~1e-6 with the adaptive law's growth)
    np.testing.assert_allclose(np.asarray(qt.eta), np.asarray(last.eta), atol=1e-4)
    np.testing.assert_allclose(np.asarray(qt.comp), np.asarray(last.comp), rtol=1e-5, atol=1e-4)


def test_adaptive_learns_the_restoring_force_at_the_target():
    """A 10 % heavier plant with its CG moved: the pose error goes to zero and the applied
    estimate reproduces g(eta_d) of the plant, though theta itself need not converge (Z(eta_d)
    has rank 3 for 4 unknowns)."""
    nominal = vehicle.odin(F64)
    plant = mismatch.perturb(nominal, 1.1, 1.0, jnp.asarray([0.01, 0.0, 0.01]))
    system = _system("adaptive", plant)
    x0 = closed_loop.initial_state(system, jnp.asarray(TARGET + [1.0, -1.0, 0.5, 0, 0, 0]))
    _, summ = rollouts.rollout(system, x0, 0.02, 15000, store=False)
    f = summ.final
    # convergence is asymptotic (Barbalat), no rate is proven: at the heave integral time
    # 1 / beta = 40 s, 300 s leave e^-7.5 ~ 6e-4 of the 1.5 m start and of the ~0.4 m offset
    # that 123 N of extra weight makes at K_d = 300: ~1e-3 m
    assert np.linalg.norm(np.asarray(f.eta) - TARGET) < 2e-3
    comp = system.ctrl.comp
    th_app = compensation.applied(comp, system.model, compensation.estimate(comp, f.eta, f.comp))
    eta_d = jnp.asarray(TARGET)
    learned = np.abs(compensation.restoring(th_app, eta_d) - dynamics.restoring(plant, eta_d))
    nom_err = np.abs(dynamics.restoring(nominal, eta_d) - dynamics.restoring(plant, eta_d))
    assert nom_err.max() > 100.0  # the nominal model was far off
    assert learned.max() < 0.01 * nom_err.max()  # after 300 s, 1 % of it is left


# ---- gradients with respect to Gamma ------------------------------------------------------------


@pytest.mark.slow
def test_gradient_in_gamma_forward_reverse_differences():
    """d cost / d Gamma of an adaptive rollout on a mismatched plant: reverse mode (through the
    checkpointed scan) = forward mode = central differences (float64). The rollout is the stage
    loop (``for_gradient=False``), the form in which tuning takes its forward-mode gradients
    (``tuning.members``); the written-out form is differentiated in the tuning and worst-case
    gradient tests."""
    plant = mismatch.perturb(vehicle.odin(F64), 1.1, 0.98, jnp.asarray([0.0, 0.01, 0.01]))
    system = _system("adaptive", plant)
    x0 = closed_loop.initial_state(system, jnp.asarray(TARGET + [2.0, -1.0, 1.0, 0.1, 0, 0]))

    def cost(gamma):
        comp = dataclasses.replace(system.ctrl.comp, gamma=gamma)
        s = dataclasses.replace(system, ctrl=dataclasses.replace(system.ctrl, comp=comp))
        x = closed_loop.initial_state(s, x0.eta)
        traj, summ = rollouts.rollout(
            s, x, 0.02, 150, sim=Sim(save_every=10, checkpoint=True, for_gradient=False)
        )
        eb = traj.eta - jnp.asarray(TARGET)
        return jnp.sum(eb * eb) + 1e-6 * jnp.sum(traj.comp**2)

    g0 = system.ctrl.comp.gamma
    rev = np.asarray(jax.jit(jax.grad(cost))(g0))
    fwd = np.asarray(jax.jit(jax.jacfwd(cost))(g0))
    # the eight differences through one compiled program (eager calls would each compile)
    h = 1e-4 * np.asarray(g0)
    steps = np.diag(h)
    vals = np.asarray(jax.jit(jax.vmap(cost))(jnp.concatenate([g0 + steps, g0 - steps])))
    cd = (vals[:4] - vals[4:]) / (2 * h)
    assert np.all(np.abs(cd) > 0)
    # one derivative summed in two orders over 150 steps: eps times the terms, 1e-8
    np.testing.assert_allclose(fwd, rev, rtol=1e-8)
    # central differences, h = 1e-4 of gamma: truncation h^2 ~ 1e-8, round-off eps / h ~ 2e-12
    np.testing.assert_allclose(rev, cd, rtol=1e-5, atol=1e-9 * np.max(np.abs(cd)))


# ---- leakage (controller.leak_rate) ------------------------------------------------------------


@pytest.mark.slow
def test_sigma_zero_is_the_law_without_leakage_bit_for_bit():
    """sigma = 0 (the default) reproduces the stored run of the adaptive law written before
    leakage existed (tests/data/make_adaptive_run.py), bit for bit where the same JAX runs, and
    both leakage forms at sigma = 0 give the same rate bit for bit."""
    stored = np.load(ADAPTIVE_RUN)
    sets = [
        "controller.compensation=adaptive",
        "mismatch.mass_scale=1.1",
        "mismatch.r_g_offset=[0.01,-0.01,0.02]",
        "sim.t_final=2",
    ]
    eta0 = (9.5, -1.0, 6.0, 0.1, 0.0, 0.3)  # make_adaptive_run.ETA0
    for dtype, name in ((jnp.float64, "f64"), (jnp.float32, "f32")):
        system = config.build_system(config.load_config(None, sets), dtype)
        # the stored run's plant: its mass factor left the inertia as it was (mismatch.perturb
        # has scaled the inertia with the mass since)
        plant = dataclasses.replace(system.plant, i_g=system.model.i_g)
        system = dataclasses.replace(system, plant=plant)
        assert system.ctrl.comp.leakage == "unexcited" and float(system.ctrl.comp.sigma) == 0.0
        x0 = closed_loop.initial_state(system, jnp.asarray(eta0, dtype))
        traj = rollouts.rollout(system, x0, 0.01, 200)[0]
        for f in ("eta", "nu", "tau", "v", "comp"):
            a = np.asarray(getattr(traj, f))
            if str(stored["jax_version"]) == jax.__version__:
                np.testing.assert_array_equal(a, stored[f"{name}_{f}"], err_msg=f)
            else:  # another JAX may round differently: the stored run as a loose guard
                # rtol: float32 rounding, eps32 (1.2e-7) per step over 200 steps and the loop's
                # gains, 1e-4; float64's (~1e-16 per step) sits far inside
                np.testing.assert_allclose(a, stored[f"{name}_{f}"], rtol=1e-4, atol=1e-6)
    # the other leakage form at sigma = 0: the same rate bit for bit
    full = dataclasses.replace(system.ctrl.comp, leakage="full")
    eta = _poses(64, seed=9).T
    chi = compensation.init(system.ctrl.comp, system.model, system.ctrl.eta_d, eta) + 3.0
    rates = [
        np.asarray(
            controller.compensation_rate(
                dataclasses.replace(system.ctrl, comp=c), system.model, eta, chi
            )
        )
        for c in (system.ctrl.comp, full)
    ]
    np.testing.assert_array_equal(rates[0], rates[1])


def _numpy_rate(eta, chi, eta_d, gamma, beta, sigma, bound, leakage, w, b, r_g, r_b):
    """chi' = anti_windup(-beta Gamma Z(eta)^T tanh(eta - eta_d) - sigma P (theta_hat -
    theta_nom)) written from docs/compensation.md with NumPy (Lambda = I): Z = d phi / d eta,
    phi = -[z, R_31, R_32, R_33] with R = R_z(psi) R_y(theta) R_x(phi)."""
    _, _, z, ph, th, _ = eta
    s = np.tanh(eta - eta_d)
    # d phi / d eta: columns z, phi, theta (x, y and psi do not enter phi)
    d_z = np.array([-1.0, 0.0, 0.0, 0.0])
    d_ph = -np.array([0.0, 0.0, np.cos(th) * np.cos(ph), -np.cos(th) * np.sin(ph)])
    d_th = -np.array([0.0, -np.cos(th), -np.sin(th) * np.sin(ph), -np.sin(th) * np.cos(ph)])
    zts = d_z * s[2] + d_ph * s[3] + d_th * s[4]
    phi = -np.array([z, -np.sin(th), np.cos(th) * np.sin(ph), np.cos(th) * np.cos(ph)])
    theta_hat = chi - gamma * phi
    nom = np.array([w - b, *(r_g * w - r_b * b)])
    if leakage == "full":
        p = np.eye(4)
    else:
        pd, td = eta_d[3], eta_d[4]
        n = np.array([0.0, -np.sin(td), np.cos(td) * np.sin(pd), np.cos(td) * np.cos(pd)])
        p = np.outer(n, n / gamma) / (n @ (n / gamma))
    raw = -beta * gamma * zts - sigma * p @ (theta_hat - nom)
    lo, hi = nom - bound, nom + bound
    m = 0.25 * (hi - lo) / 2
    up = np.clip((theta_hat - (hi - m)) / m, 0, 1)
    down = np.clip(((lo + m) - theta_hat) / m, 0, 1)
    return raw * np.where(raw > 0, 1 - up, 1 - down)


@pytest.mark.parametrize("leakage", ["unexcited", "full"])
def test_leakage_rate_matches_an_independent_numpy_law(leakage):
    """controller.compensation_rate with sigma > 0 equals the update law written out in NumPy,
    at random poses and estimates (one of them past the inner band, where the fade acts)."""
    gamma = np.array([1500.0, 120.0, 250.0, 80.0])
    system = _system(
        "adaptive", leak_rate=0.07, leakage=leakage, gamma="[1500,120,250,80]", beta=0.03
    )
    ctrl, model = system.ctrl, system.model
    eta_d = np.asarray(ctrl.eta_d)
    w, b = float(model.weight), float(model.buoyancy)
    r_g, r_b = np.asarray(model.r_g), np.asarray(model.r_b)
    nom = np.array([w - b, *(r_g * w - r_b * b)])
    rng = np.random.default_rng(11)
    for k in range(6):
        eta = eta_d + rng.normal(size=6) * [2, 2, 2, 0.4, 0.4, 0.6]
        phi = -np.array(
            [
                eta[2],
                -np.sin(eta[4]),
                np.cos(eta[4]) * np.sin(eta[3]),
                np.cos(eta[4]) * np.cos(eta[3]),
            ]
        )
        off = rng.normal(size=4) * [150, 10, 10, 10]
        if k == 0:
            off[3] = 45.0  # past the inner band (37.5 N m): the outward fade acts
        chi = nom + off + gamma * phi
        got = controller.compensation_rate(ctrl, model, jnp.asarray(eta), jnp.asarray(chi))
        ref = _numpy_rate(
            eta, chi, eta_d, gamma, 0.03, 0.07, [800, 50, 50, 50], leakage, w, b, r_g, r_b
        )
        leak_part = ref - _numpy_rate(
            eta, chi, eta_d, gamma, 0.03, 0.0, [800, 50, 50, 50], leakage, w, b, r_g, r_b
        )
        assert np.max(np.abs(leak_part)) > 1e-3  # the leakage matters: 1e6 times the tolerance
        # two float64 forms of the update: eps times the terms' size (gains ~1e2 to 1e3)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-12, atol=1e-9)
    # the unexcited direction: no restoring force or moment at the target pose
    n = compensation.unexcited_direction(jnp.asarray(eta_d))
    # a normalised float64 vector: a few ulp of 1; its restoring force a few eps of |n|
    np.testing.assert_allclose(np.linalg.norm(n), 1.0, rtol=1e-14)
    np.testing.assert_allclose(compensation.restoring(n, jnp.asarray(eta_d)), 0.0, atol=1e-14)


@pytest.mark.slow
def test_leakage_stops_the_noise_driven_drift_along_the_unexcited_direction():
    """Noisy 50 Hz pose sensing (2 cm, 0.02 rad), nominal plant, at rest at the target: without
    leakage the estimate at the target along n (compensation.unexcited_direction) drifts
    steadily (about -0.1 N m/s here) and leaves the 3 N m band by 35 s; with sigma = 0.2 1/s it
    stays inside the band (|n^T (theta_hat_d - theta_nom)| <= Gamma_4 q + r_0 / sigma, about
    2.4 + 0.6 N m with q the mean 1 - r(eta_m) . r(eta_d) and r_0 the drift rate without
    leakage; docs/compensation.md; it settles near 2 N m) and has stopped drifting."""
    sets = ["sensing.position_std=0.02", "sensing.attitude_std=0.02", "sensing.period=2"]
    members = [_system("adaptive", leak_rate=sg, sets=sets) for sg in (0.0, 0.0, 0.2, 0.2)]
    eta0 = jnp.asarray(np.tile(TARGET, (4, 1)))
    x0 = closed_loop.with_keys(batch.initial_states(members[0], eta0), sensing.member_keys(0, 4))
    traj, summ = batch.rollout_batch(
        batch.stack_systems(members), x0, 0.01, 3500, batched_system=True, sim=Sim(save_every=250)
    )
    assert not bool(np.any(summ.diverged))
    comp = members[0].ctrl.comp
    eta_d = jnp.asarray(TARGET)
    n = np.asarray(compensation.unexcited_direction(eta_d))
    at_target = np.asarray(traj.comp) - np.asarray(comp.gamma * compensation.potential_basis(eta_d))
    y = (at_target - np.asarray(compensation.theta_of(members[0].model))) @ n  # (4, T)
    late = y[:, -1] - y[:, -5]  # the last 10 s
    # without leakage: a steady drift out of the band
    assert np.all(y[:2, -1] < -3.0) and np.all(late[:2] < -1.0), y[:2]
    # with leakage: inside the band all along, and over the last 10 s it moves by less than half
    # of the drift without leakage (it settles with time constant 1 / sigma = 5 s)
    assert np.all(np.abs(y[2:]) <= 3.0), y[2:]
    assert np.max(np.abs(late[2:])) < 0.5 * np.min(np.abs(late[:2])), late


# ---- config: bad values name the key, exit 2 ----------------------------------------------------


@pytest.mark.parametrize(
    "override, key",
    [
        ("controller.compensation=adaptiv", "controller.compensation"),
        ("controller.gamma=[1,2,3]", "controller.gamma"),
        ("controller.gamma=[1,2,0,4]", "controller.gamma"),
        ("controller.beta=-0.1", "controller.beta"),
        ("controller.leak_rate=-0.01", "controller.leak_rate"),
        ("controller.leak_rate=nan", "controller.leak_rate"),
        ("controller.leakage=partial", "controller.leakage"),
        ("controller.theta_bound=[1,2,3,nan]", "controller.theta_bound"),
        ("controller.k_i=0", "controller.k_i"),
        ("controller.iota_max=[1,2,3]", "controller.iota_max"),
    ],
)
def test_bad_values_exit_2_naming_the_key(override, key, tmp_path, capsys):
    status = cli.main(["paper", "--out", str(tmp_path), "--set", override, "--no-figures"])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and key in err, err


# ---- Gamma in the tuning package ----------------------------------------------------------------


@pytest.mark.slow
def test_gamma_is_a_tuning_parameter():
    from tuning import params

    system = _system("adaptive")
    space = params.make_space(["k_d", "gamma"], ["gamma"], {"k_d": (10, 3000), "gamma": (10, 2e4)})
    assert space.shape("gamma") == (4,) and space.size == 5
    vals = params.current_values(space, system)
    np.testing.assert_array_equal(vals["gamma"], [2000.0, 200.0, 200.0, 200.0])
    theta = params.encode(space, vals, F64)
    tuned = params.apply(space, theta, system)
    # exp(log(gamma)) in float64: a few ulp
    np.testing.assert_allclose(tuned.ctrl.comp.gamma, system.ctrl.comp.gamma, rtol=1e-12)
    assert params.as_config(space, theta, system)["controller"]["gamma"] == pytest.approx(
        [2000.0, 200.0, 200.0, 200.0]
    )
    # one Gamma per member, batch last, equals one-vehicle rollouts with that Gamma
    gammas = np.array([[500.0, 50, 60, 70], [3000.0, 300, 200, 100]])
    theta_m = {
        "k_d": jnp.full((2,), theta["k_d"]),
        "gamma": jnp.stack(
            [params.encode(space, {"k_d": 300.0, "gamma": g}, F64)["gamma"] for g in gammas]
        ),
    }
    members = params.apply_members(space, theta_m, system)
    assert members.ctrl.comp.gamma.shape == (4, 2)
    eta0 = _poses(2, seed=8)
    x_last = jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), batch.initial_states(system, eta0))
    x_last = x_last._replace(
        comp=compensation.init(members.ctrl.comp, system.model, system.ctrl.eta_d, x_last.eta)
    )
    traj, _ = rollouts.rollout(members, x_last, 0.01, 200, sim=Sim(save_every=50))
    for i, g in enumerate(gammas):
        one = dataclasses.replace(
            system,
            ctrl=dataclasses.replace(
                system.ctrl, comp=dataclasses.replace(system.ctrl.comp, gamma=jnp.asarray(g))
            ),
        )
        ref, _ = rollouts.rollout(
            one, closed_loop.initial_state(one, eta0[i]), 0.01, 200, sim=Sim(save_every=50)
        )
        # batch-last against one rollout: eps per step, times 200 steps and the gains: 1e-9
        np.testing.assert_allclose(np.asarray(traj.eta)[..., i], ref.eta, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(traj.comp)[..., i], ref.comp, rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="tuning.params: gamma"):
        params.current_values(space, _system("none"))
