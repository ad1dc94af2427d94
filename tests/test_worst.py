"""Worst-case search (``tuning.worst``, ``auvjax worst``): the projection keeps cases in the set,
the gradient the search ascends (through the projection, and through the thruster path with a
searched current and plant) equals forward mode and central differences in float64, the worst
case re-simulates to its reported value, ``worst.json`` has its keys, and bad input gets one line
and exit status 2."""

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tuning
from auvjax import cli, config as scenario, rollouts
from auvjax.closed_loop import initial_state
from auvjax.dynamics import restoring
from tuning import config as tconfig, cost, report, run, sampling, worst
from tuning.cli import worst as worst_cli
from tuning.methods import minmax, worst as worst_methods

ROOT = Path(__file__).resolve().parents[1]
#: Central-difference step in unit coordinates (1 unit = 8 m of position, 0.3 rad of angle) and
#: the tolerance relative to the gradient's norm: truncation ~ step^2, rounding ~ eps / step.
#: (float64: h^2 ~ 1e-10 times the third derivative, eps / h ~ 2e-11: 1e-6)
FD_STEP = 1e-5
GRAD_RTOL = 1e-6
#: The worst case simulated again (a different program form, float32): round-off only.
#: eps32 (1.2e-7) per step, times the steps and the loop's gains: 1e-4.
#: (SHORT: 40 steps; the search's float32 monitor sums 41 samples where the re-simulation sums
#: in float64: a few 1e-6 of the cost, more where tau - g cancels, eps32 |tau| / |tau - g|.)
RESIM_RTOL = 1e-4
#: A short horizon keeps each compile and rollout to seconds.
SHORT = {"cost.t_final": 2.0, "cost.dt": 0.05, "cost.segment": 10}
#: The current's box of the worst.json test's search, NED m/s.
JSON_CURRENT_LO, JSON_CURRENT_HI = [-0.2, -0.2, 0.0], [0.2, 0.2, 0.0]


def _problem(
    objective="cost",
    dtype=jnp.float64,
    actuated=False,
    current=False,
    plant=False,
    gains=None,
):
    cfg = scenario.load_config()
    if actuated:
        cfg = scenario.merge(
            cfg,
            {
                "actuators": {
                    "thrusters": "odin",
                    "lag": True,
                    "saturation": "tanh",
                    "tau_max": [424.0, 424.0, 600.0, 120.0, 120.0, 240.0],
                }
            },
        )
    if gains:
        cfg = scenario.merge(cfg, {"controller": gains})
    settings = tuning.settings(SHORT)
    system = scenario.build_system(cfg, dtype)
    space = worst.make_space(
        cfg.target.eta_d,
        settings.poses.distance,
        settings.poses.angle,
        (-0.3, -0.2, 0.0) if current else None,
        (0.3, 0.2, 0.1) if current else None,
        settings.perturb if plant else None,
    )
    cs = cost.settings_of(settings.cost, cfg.settle)
    return worst.make_problem(system, cs, objective, space)


def _vector_fn(pr, objectives):
    """u (d,) -> the objectives (k,) of the case at unit coordinates u, through the projection;
    and the same for a batch of cases (n, d) -> (n, k), the central differences' one call."""

    def batch(u):
        z = worst.project(pr.space, worst.from_unit(pr.space, u))
        v = worst.values(pr, z, for_gradient=True)
        return jnp.stack([getattr(v, o) for o in objectives], axis=-1)

    return (lambda u: batch(u[None])[0]), batch


def _jacobians(pr, objectives, u):
    """(reverse, central differences) Jacobians (k, d) of the objectives at u, and the
    objectives (k,) at u. Reverse mode is the search's; forward mode of the rollout is checked
    on the gradient form (tests/test_gradient_form.py)."""
    one, batch = _vector_fn(pr, objectives)
    rev = jax.jit(jax.jacrev(one))(u)
    eye = np.eye(u.shape[0])
    # the differences' points and u itself, in one call: the objectives at u come for free
    pts = jnp.concatenate([u + FD_STEP * eye, u - FD_STEP * eye, u[None]])
    vals = np.asarray(jax.jit(batch)(pts))
    d = u.shape[0]
    cd = ((vals[:d] - vals[d : 2 * d]) / (2 * FD_STEP)).T
    return np.asarray(rev), cd, vals[-1]


def _check(rev, cd):
    """Row by row (one objective each), relative to that row's norm: differences at GRAD_RTOL."""
    assert np.all(np.isfinite(rev))
    for r, c in zip(rev, cd, strict=True):
        scale = np.linalg.norm(r)
        assert scale > 0
        np.testing.assert_allclose(c, r, rtol=0, atol=GRAD_RTOL * scale)


def test_projection_keeps_cases_in_the_set():
    pr = _problem(current=True, plant=True)
    sp = pr.space
    rng = np.random.default_rng(0)
    z = jnp.asarray(worst.from_unit(sp, jnp.asarray(3.0 * rng.standard_normal((200, sp.dim)))))
    p = np.asarray(worst.project(sp, z))
    r = np.linalg.norm(p[:, :3] - np.asarray(sp.eta_d[:3]), axis=1)
    lo, hi = sp.box()
    # float64 rounding of the rescaled offset's norm and of the clip: a few ulp of 8 m
    assert np.all(r >= sp.distance[0] - 1e-12) and np.all(r <= sp.distance[1] + 1e-12)
    assert np.all(p[:, 3:] >= lo[3:] - 1e-12) and np.all(p[:, 3:] <= hi[3:] + 1e-12)
    # the direction of the offset is kept, and the projection is the identity on the set
    off, off_p = np.asarray(z)[:, :3] - sp.eta_d[:3], p[:, :3] - sp.eta_d[:3]
    cos = np.sum(off * off_p, axis=1) / (np.linalg.norm(off, axis=1) * r)
    # float64 cosines of parallel vectors: a few eps
    np.testing.assert_allclose(cos, 1.0, atol=1e-12)
    inside = worst.draw(sp, jax.random.PRNGKey(1), 50, jnp.float64)
    # inside the scale is clip(r) / r = 1 to an ulp: a few ulp of the 8 m offsets
    np.testing.assert_allclose(np.asarray(worst.project(sp, inside)), inside, atol=1e-12)
    # a zero offset goes to the near edge of the shell, not to NaN
    at_target = jnp.asarray(np.r_[sp.eta_d, np.ones(sp.dim - 6)])[None]
    q = np.asarray(worst.project(sp, at_target))
    assert np.isfinite(q).all()
    # p_d + [lo, 0, 0] less p_d: a few ulp of |p_d| ~ 9 m, inside isclose's default rtol 1e-5
    assert np.isclose(np.linalg.norm(q[0, :3] - sp.eta_d[:3]), sp.distance[0])


@pytest.mark.slow
def test_projected_search_gradient_equals_central_differences():
    """The gradient of the ascent's step (reverse mode, as the search takes it), through the
    projection (the start lies outside the shell: the radial projection is active), at a
    generic point, for three objectives."""
    objectives = ("cost", "settle", "final_error")
    pr = _problem("cost")
    u = jnp.asarray([1.1, -0.45, 0.6, 0.37, -0.52, 0.21])
    assert np.linalg.norm(worst.from_unit(pr.space, u)[:3] - np.asarray(pr.space.eta_d[:3])) > 8
    rev, cd, _ = _jacobians(pr, objectives, u)
    _check(rev, cd)
    # the radial component is projected away: no gradient along the offset outside the shell
    radial = np.asarray(u[:3]) / np.linalg.norm(u[:3])
    for r in rev:
        # zero in exact arithmetic (the projection is constant along the ray): the float64
        # reverse pass's rounding, ~1e-16 of the chain's terms, far under GRAD_RTOL
        assert abs(r[:3] @ radial) < GRAD_RTOL * np.linalg.norm(r)


@pytest.mark.slow
def test_objective_gradients_through_the_thruster_path():
    """ODIN-like thrusters with lag behind the smooth per-axis limit, a searched current and
    plant (the vmap path): reverse mode (the search's) = central differences at a generic case,
    for the four objectives' sum weighted so that each counts alike.
    Forward mode through the thrusters is checked on the gradient form
    (tests/test_gradient_form.py); its compile here cost 15 s."""
    objectives = ("cost", "settle", "peak_thrust", "final_error")
    pr = _problem("cost", actuated=True, current=True, plant=True, gains=dict(k_d=20.0))
    z = jnp.asarray([8.9, 0.7, 5.4, 0.31, 0.05, 0.27, 0.11, -0.07, 0.04, 1.01, 0.93, 1.12, 0.995])
    u = worst.to_unit(pr.space, z)
    # an interior point: the projection's scale clip(r) / r = 1 and the clips leave z, to an
    # ulp or two, inside allclose's default rtol 1e-7
    np.testing.assert_allclose(worst.project(pr.space, z), z)  # an interior point
    # the differences first (one batch program), then reverse mode of one scalar: the
    # objectives weighted by the inverse norms of their differenced gradients, so that each
    # counts alike (reverse mode of the four rows, jacrev, traced 4 s and compiled 4 s longer);
    # a wrong row shows in the sum unless the rows' errors cancel, which no one error does
    one, batch = _vector_fn(pr, objectives)
    d = u.shape[0]
    pts = jnp.concatenate([u + FD_STEP * np.eye(d), u - FD_STEP * np.eye(d), u[None]])
    vals = np.asarray(jax.jit(batch)(pts))
    cd = ((vals[:d] - vals[d : 2 * d]) / (2 * FD_STEP)).T
    w = 1.0 / np.linalg.norm(cd, axis=1)
    rev = np.asarray(jax.jit(jax.grad(lambda u: jnp.dot(jnp.asarray(w), one(u))))(u))
    _check(rev[None], (w @ cd)[None])
    at_u = vals[-1]
    # the thrusters stay inside their limits here, so the check is of the smooth path
    assert 0.0 < at_u[objectives.index("peak_thrust")] < 1.0


@pytest.mark.slow
def test_worst_case_resimulates_to_the_reported_value():
    pr = _problem("cost", dtype=jnp.float32)
    for method in ("gradient", "random"):
        res = run.search_worst(pr, method, 8, batch=4, progress=False, starts=4)
        assert res.rollouts == 8 and len(res.curve) == 2
        e = report.worst_entry(pr, res)
        # the search's float32 value against the float64 re-simulation: RESIM_RTOL
        assert e["rel_diff"] < RESIM_RTOL, e
        # the reported case lies in the set and its curve never decreases
        r = np.linalg.norm(np.asarray(e["eta0"][:3]) - np.asarray(pr.space.eta_d[:3]))
        # the float32 projection: eps32 (1.2e-7) of positions up to ~17 m, ~2e-6 m
        assert pr.space.distance[0] - 1e-5 <= r <= pr.space.distance[1] + 1e-5
        ys = [c[1] for c in e["curve"]]
        # the curve's last value is a fresh plain re-simulation of the reported case
        assert abs(ys[-1] - e["resimulated"]) <= RESIM_RTOL * abs(e["resimulated"]), e
        # each curve entry is the worst cost over the cases evaluated so far, recomputed by
        # re-simulating them: the draws of the seed's key (random: call c from the key folded
        # with c; gradient: its first call evaluates the starts, the later ones move)
        key = jax.random.fold_in(jax.random.PRNGKey(0), worst_methods.METHODS.index(method))
        calls = range(len(ys)) if method == "random" else range(1)
        so_far = -np.inf
        for c in calls:
            k = jax.random.fold_in(key, c) if method == "random" else key
            zs = np.asarray(worst.draw(pr.space, k, 4, pr.dtype))
            so_far = max(so_far, *(worst.resimulate(pr, z)["cost"] for z in zs))
            # the search's float32 values against float64 re-simulations: RESIM_RTOL
            assert abs(ys[c] - so_far) <= RESIM_RTOL * abs(so_far), (method, c, ys, so_far)
        if method == "gradient":
            # the ascent climbs: one projected step from the starts finds a case worse than
            # every start
            assert ys[-1] > ys[0]


@pytest.mark.slow
def test_worst_json(tmp_path, entry_points):
    out = tmp_path / "w"
    argv = ["worst", "--budget", "4", "--batch", "2", "--no-progress", "--out", str(out)]
    argv += ["--methods", "gradient,random,cmaes", "--current-lo", *map(str, JSON_CURRENT_LO)]
    argv += ["--current-hi", *map(str, JSON_CURRENT_HI), "--search-plant"]
    for k, v in SHORT.items():
        argv += ["--set", f"tuning.{k}={v}"]
    assert cli.main(argv) == 0
    d = json.loads((out / "worst.json").read_text())
    assert {"metadata", "objective", "budget", "space", "methods"} <= set(d)
    assert {"git_commit", "device_count", "cpu", "created_utc"} <= set(d["metadata"])
    assert set(d["methods"]) == {"gradient", "random", "cmaes"}
    for e in d["methods"].values():
        assert {"worst_cost", "eta0", "rollouts", "current", "plant", "curve"} <= set(e)
        assert e["rollouts"] == 4 and len(e["eta0"]) == 6 and len(e["current"]) == 3
        assert set(e["plant"]) == {"mass", "added_mass", "damping", "volume"}
        assert e["rel_diff"] < RESIM_RTOL
    assert (out / "worst_curve.png").stat().st_size > 1000
    # every value reported at each method's case against a plain rollout of that case with the
    # trajectory stored, evaluated in float64 NumPy by the definitions
    pr = _json_problem()
    for name, e in d["methods"].items():
        again = _plain_values(pr, e)
        assert e["values"]["diverged"] is again["diverged"] is e["resimulated_values"]["diverged"]
        assert e["values"]["settle_time"] == again["settle_time"], name
        assert e["values"]["peak_thrust"] is None and e["resimulated_values"]["peak_thrust"] is None
        for k in ("cost", "settle", "peak_tau", "final_error"):
            for got in (e["values"][k], e["resimulated_values"][k]):
                assert got == pytest.approx(again[k], rel=RESIM_RTOL), (name, k)
        assert e["worst_cost"] == e["values"]["cost"] and e["resimulated"] == pytest.approx(
            again["cost"], rel=RESIM_RTOL
        )
        rel = abs(e["resimulated"] - e["worst_cost"]) / abs(e["worst_cost"])
        assert e["rel_diff"] == pytest.approx(rel, rel=1e-12, abs=1e-15)
    # the worst method is the one of the largest worst case
    assert d["worst_method"] == max(d["methods"], key=lambda m: d["methods"][m]["worst_cost"])


def _json_problem():
    """The worst-case problem that the command searched (float32, as the command
    runs without --x64): the same config, set, horizon and cost."""
    over = [f"tuning.{k}={v}" for k, v in SHORT.items()]
    args = argparse.Namespace(
        config=None,
        overrides=over,
        preset=None,
        x64=False,
        current_lo=JSON_CURRENT_LO,
        current_hi=JSON_CURRENT_HI,
        search_plant=True,
        objective="cost",
        noise_seed=0,
    )
    _, dtype, pr = worst_cli.problem_from_args(args)
    assert dtype == jnp.float32
    return pr


def _plain_values(pr, e) -> dict:
    """Each objective and figure of worst.json's entry ``e`` (its eta0, current and plant
    factors) from a plain rollout with the trajectory stored, in float64 NumPy by the
    definitions of ``tuning.worst``'s docstring and ``auvjax.analysis.statistics`` (the
    settling time: the first sample from which the pose stays inside the tolerance ball)."""
    cs = pr.cs
    z = np.concatenate([e["eta0"], e["current"], [e["plant"][f] for f in sampling.FACTORS]])
    zz = jnp.asarray(z, pr.dtype)
    sys = worst.system_of(pr, zz)
    x0 = initial_state(sys, zz[:6], key=jax.random.PRNGKey(0))
    traj, summ = jax.jit(rollouts.rollout, static_argnames=("n_steps", "sim"))(
        sys, x0, cs.dt, n_steps=cs.n_steps, sim=cs.sim(for_gradient=False)
    )
    diverged = bool(summ.diverged)
    n, t_final = cs.n_steps, cs.n_steps * cs.dt
    w = np.full(n + 1, cs.dt)
    w[0] = w[-1] = 0.5 * cs.dt
    t = np.asarray(traj.t, np.float64)
    eb = np.asarray(traj.eta, np.float64) - np.asarray(sys.ctrl.eta_d, np.float64)
    tau = np.asarray(traj.tau, np.float64)
    g = np.asarray(restoring(sys.model, traj.eta.T), np.float64).T
    e_s = eb / np.asarray(cs.error_scale)
    u_s = (tau - g) / np.asarray(cs.torque_scale)
    cost_ = cs.w_error * 2.0 / t_final**2 * np.sum(w * t * np.sum(e_s**2, axis=1))
    cost_ += cs.w_torque / t_final * np.sum(w * np.sum(u_s**2, axis=1))
    dist = np.sqrt(np.sum((eb[:, :3] / cs.pos_tol) ** 2 + (eb[:, 3:] / cs.ang_tol) ** 2, axis=1))
    hinge = np.logaddexp(0.0, worst.SETTLE_SHARPNESS * (dist - 1.0)) / worst.SETTLE_SHARPNESS
    inside = (np.linalg.norm(eb[:, :3], axis=1) <= cs.pos_tol) & np.all(
        np.abs(eb[:, 3:]) <= cs.ang_tol, axis=1
    )
    outside = np.flatnonzero(~inside)
    if not inside[-1]:
        settle_time = None  # never settled: inf, which worst.json writes as null
    else:
        settle_time = float(t[outside[-1] + 1] if outside.size else t[0])
    out = dict(
        cost=cost_,
        settle=2.0 / t_final**2 * np.sum(w * t * hinge),
        peak_tau=np.max(np.abs(tau) / np.asarray(cs.torque_scale)),
        final_error=np.sqrt(np.sum(e_s[-1] ** 2)),
    )
    if diverged:
        out = {k: cs.divergence_cost for k in out}
    return {k: float(v) for k, v in out.items()} | dict(diverged=diverged, settle_time=settle_time)


@pytest.mark.parametrize(
    "extra, key",
    [
        (["--budget", "0"], "--budget"),
        (["--objective", "overshoot"], "--objective"),
        (["--current-lo", "0", "0", "0", "--current-hi", "-1", "0", "0"], "--current-lo"),
        (["--set", "tuning.poses.distance=[3.0, 1.0]"], "tuning.poses.distance"),
        (["--methods", "gradient,annealing"], "--methods"),
        (["--objective", "peak_thrust"], "--objective"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path, capsys, entry_points, extra, key):
    status = cli.main(["worst", "--no-progress", "--out", str(tmp_path / "o"), *extra])
    err = capsys.readouterr().err.strip()
    assert status == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"auvjax: error: {key}"), err
    assert not (tmp_path / "o" / "worst.json").exists()


@pytest.mark.slow
def test_peak_thrust_is_the_least_norm_thrust_of_the_force():
    """The monitor's peak thrust equals max |B^+ tau| / f_max over the stored trajectory."""
    pr = _problem("peak_thrust", actuated=True, gains=dict(k_d=20.0))
    z = jnp.asarray([[8.9, 0.7, 5.4, 0.31, 0.05, 0.27]])
    v = worst.values(pr, z)
    again = worst.resimulate(pr, np.asarray(z[0]))
    # float64: the monitors against NumPy on the stored trajectory of a separate rollout,
    # rounding ~1e-16 per step times 40 steps and the loop's amplification: ~1e-13
    np.testing.assert_allclose(float(v.peak_thrust[0]), again["peak_thrust"], rtol=1e-10)
    np.testing.assert_allclose(float(v.cost[0]), again["cost"], rtol=1e-10)
    np.testing.assert_allclose(float(v.settle[0]), again["settle"], rtol=1e-10)


@pytest.mark.slow
def test_thrust_cost_monitor_equals_its_residuals():
    """Effort "thrust" (the vehicle preset's cost): the monitor's cost equals the sum of the
    squared residuals the Levenberg-Marquardt solver works on (float64), and it charges the
    saturation term."""
    from tuning import members, params

    cfg = scenario.merge(
        scenario.load_config(),
        {"actuators": {"thrusters": "odin", "lag": True, "saturation": "tanh", "tau_max": 500.0}},
    )
    settings = tuning.settings({**SHORT, "cost.effort": "thrust", "cost.w_saturation": 2.0})
    system = scenario.build_system(cfg, jnp.float64)
    space = params.space_of(settings)
    cs = cost.settings_of(settings.cost, cfg.settle)
    pr = tuning.make_problem(system, space, cs)
    theta = tuning.initial_theta(pr)
    eta0 = jnp.asarray([[9.5, 1.0, 5.5, 0.3, 0.1, 0.25], [6.0, -2.0, 4.0, 0.0, 0.3, 0.1]])
    res = members.results(pr, members.broadcast(theta, 2), eta0)
    r = members.residuals(pr, members.broadcast(theta, 2), eta0)
    assert r.r.shape[-1] == 6 + 2 * system.actuator.thrusters.n
    # float64: the monitor's sum against the stored residuals' squares of a separate rollout,
    # rounding ~1e-16 per step times 40 steps, the 41 x 22 positive terms: ~1e-13
    np.testing.assert_allclose(res.cost, np.sum(np.asarray(r.r) ** 2, axis=(1, 2)), rtol=1e-10)
    no_sat = tuning.make_problem(system, space, cs._replace(w_saturation=0.0))
    lower = members.results(no_sat, members.broadcast(theta, 2), eta0).cost
    assert np.all(np.asarray(res.cost) > np.asarray(lower))


def test_minmax_preset_refuses_a_robust_run(tmp_path, capsys):
    status = cli.main(
        ["tune", "--preset", "minmax", "--set", "tuning.robust=true", "--out", str(tmp_path)]
    )
    err = capsys.readouterr().err.strip()
    assert status == 2 and err.startswith("auvjax: error: tuning.robust"), err


@pytest.mark.parametrize(
    "setting, key",
    [
        ('tuning.minmax.objective="max"', "minmax.objective"),
        ("tuning.minmax.q=1.5", "minmax.q"),
        ("tuning.minmax.temperature=0", "minmax.temperature"),
        ("tuning.minmax.w_average=1.0", "minmax.w_average"),
        ("tuning.minmax.keep=17", "minmax.keep"),
        ("tuning.minmax.warmup=40", "minmax.warmup"),
    ],
)
def test_minmax_bad_objective_settings_one_line_exit_2(tmp_path, capsys, setting, key):
    status = cli.main(["tune", "--preset", "minmax", "--set", setting, "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert status == 2 and err.startswith(f"auvjax: error: tuning.{key}:"), err
    assert "\n" not in err


#: Gains and a start from which they approach the Euler singularity within the first quarter
#: second (the pitch peaks near 1.4 rad) without reaching it: a stiff attitude loop pitched
#: up by the heave force of a start 6 m above the target. At pitch 0.45 (the set's edge) the
#: same gains diverge at dt = 0.05.
STIFF = dict(k_d=66.64, k_v=317.3, lam=0.9053, delta=0.6243, alpha=2.078)
NEAR = [11.729, 3.0909, -1.3672, 0.316, 0.40, 0.4664]
EDGE = [11.729, 3.0909, -1.3672, 0.316, 0.45, 0.4664]


def _penalty_problem(w_divergence, dtype=jnp.float64):
    from tuning import params

    cfg = scenario.merge(scenario.load_config(), {"controller": STIFF})
    settings = tuning.settings({**SHORT, "cost.w_divergence": w_divergence})
    system = scenario.build_system(cfg, dtype)
    space = params.space_of(settings)
    return tuning.make_problem(system, space, cost.settings_of(settings.cost, cfg.settle))


@pytest.mark.slow
def test_divergence_penalty_gradient_near_the_singularity():
    """The smooth divergence penalty (``tuning.cost.w_divergence``) near the Euler singularity: its
    gradient in the gains is finite and nonzero, and the cost's forward-mode gradient equals
    central differences (float64); with the weight at 0 the cost is the plain one."""
    from jax.flatten_util import ravel_pytree

    from auvjax.closed_loop import initial_state
    from auvjax.rollouts import rollout
    from tuning import params

    on, off = _penalty_problem(1000.0), _penalty_problem(0.0)
    eta0 = jnp.asarray(NEAR, jnp.float64)
    traj, summ = rollout(on.system, initial_state(on.system, eta0), 0.05, 40, store=True)
    assert not bool(summ.diverged) and float(jnp.max(jnp.abs(traj.eta[:, 4]))) > 1.3
    x0, unravel = ravel_pytree(tuning.initial_theta(on))

    def costs(x):
        """(cost with the penalty, cost without it, diverged) at gains x."""
        out = []
        for pr in (on, off):
            sys_ = params.apply(pr.space, unravel(x), pr.system)
            r = cost.member(sys_, eta0, pr.cs, pr.cost_mon, pr.settle_mon, checkpoint=False)
            out.append(r)
        return jnp.stack([out[0].cost, out[1].cost]), out[0].diverged

    # two programs: the values at x0 and at the differences' points in one call, and forward
    # mode of both costs at once (eager calls would each compile the rollout)
    eye = np.eye(x0.shape[0])
    d = x0.shape[0]
    pts = jnp.concatenate([x0 + FD_STEP * eye, x0 - FD_STEP * eye, x0[None]])
    vals, div = jax.jit(jax.vmap(costs))(pts)
    vals = np.asarray(vals)
    (c_on, c_off), d_on = vals[-1], bool(div[-1])
    assert not d_on
    pen = float(c_on - c_off)
    assert pen > 0.1, pen  # near the singularity the penalty is felt
    g = np.asarray(jax.jit(jax.jacfwd(lambda x: costs(x)[0]))(x0))
    g_on, g_pen = g[0], g[0] - g[1]
    assert np.all(np.isfinite(g_on)) and np.linalg.norm(g_pen) > 1e-3 * abs(pen)
    cd = (vals[:d, 0] - vals[d : 2 * d, 0]) / (2 * FD_STEP)
    # central differences at FD_STEP: truncation h^2 = 1e-10 times the third derivative over
    # the first, large where the penalty's 8th power steepens (1e-5 admits 1e5), rounding
    # eps |cost| / h ~ 2e-11 |cost|
    np.testing.assert_allclose(g_on, cd, rtol=0, atol=1e-5 * np.linalg.norm(g_on))


@pytest.mark.slow
def test_divergence_penalty_monitor_equals_residuals_and_stored_sum():
    """The penalty's monitor integral equals its residual row (the cost is the residuals' sum
    of squares) and the trapezoid sum over the stored trajectory (float64); the worst-case
    search's cost is the tuning's."""
    from tuning import members

    pr = _penalty_problem(1000.0)
    theta = tuning.initial_theta(pr)
    eta0 = jnp.asarray([NEAR, [6.0, -2.0, 4.0, 0.0, 0.3, 0.1]], jnp.float64)
    res = jax.jit(lambda th, e: members.results(pr, members.broadcast(th, 2), e))(theta, eta0)
    r = jax.jit(lambda th, e: members.residuals(pr, members.broadcast(th, 2), e))(theta, eta0)
    assert r.r.shape[-1] == 13
    # as for the thrust cost: float64 rounding of 40 steps and of the 41 x 13 positive terms,
    # the penalty's (theta / theta_lim)^8 raising the pitch's relative rounding 8 times: ~1e-13
    np.testing.assert_allclose(res.cost, np.sum(np.asarray(r.r) ** 2, axis=(1, 2)), rtol=1e-10)
    sp = worst.make_space(np.asarray(pr.system.ctrl.eta_d), [1.0, 8.0], 0.3)
    wp = worst.make_problem(pr.system, pr.cs, "cost", sp)
    v = worst.values(wp, eta0)
    # the same float64 cost from the worst-case program and from the stored trajectory
    # (NumPy trapezoid sums): rounding as above
    np.testing.assert_allclose(v.cost, res.cost, rtol=1e-10)
    again = worst.resimulate(wp, np.asarray(eta0[0]))
    np.testing.assert_allclose(float(v.cost[0]), again["cost"], rtol=1e-10)


@pytest.mark.slow
def test_pool_ascent_does_not_step_into_divergence():
    """A min-max pool member whose ascent step would end where the gains diverge keeps its
    start (and is reported held); a member elsewhere takes its step."""
    pr = _penalty_problem(1000.0, jnp.float32)
    sp = worst.make_space(np.asarray(pr.system.ctrl.eta_d), [1.0, 8.0], 0.3)
    wp = worst.make_problem(pr.system, pr.cs, "cost", sp)
    theta = tuning.initial_theta(pr)
    z = jnp.asarray([NEAR, [6.0, -2.0, 4.0, 0.0, 0.1, 0.1]], jnp.float32)
    # one evaluation (one compile): the edge diverges, the pool's two starts do not
    div = np.asarray(worst.values(wp, jnp.concatenate([jnp.asarray([EDGE], z.dtype), z])).diverged)
    assert div.tolist() == [True, False, False], div
    ascent, ascend = minmax.pool_ascent(pr, wp, 0.1)
    u = worst.to_unit(sp, z)
    u_new, _, obj, held = ascend(u, ascent.init(u), theta)
    held = np.asarray(held)
    assert held.tolist() == [True, False], held
    # bit-identical: a held member keeps its start
    np.testing.assert_array_equal(np.asarray(u_new[0]), np.asarray(u[0]))
    assert np.max(np.abs(np.asarray(u_new[1] - u[1]))) > 0.05
    assert np.all(np.isfinite(np.asarray(obj)))


@pytest.mark.slow
def test_minmax_objective_weights_the_pools_worst_members():
    """The min-max gains' step: cvar puts the pool's weight on its ceil(q n) costliest usable
    members, softmax in proportion to exp(cost / (T mean)), the fresh batch shares w_average,
    and the step's per-pose gradients (float32, a short horizon) weighted so give the mean
    gradient of the tuning (``batch_gradient``) for the mean objective and the worst member's
    own gradient (``batch_gradient`` of that pose alone) for cvar at q = 1/n, which is not the
    mean's direction."""
    from jax.flatten_util import ravel_pytree

    costs = jnp.asarray([1.0, 3.0, 2.0, 5.0, 0.5, 0.7])
    usable = jnp.asarray([True, True, True, False, True, True])  # member 3 diverged
    w = np.asarray(minmax.objective_weights(costs, usable, 4, "cvar", 0.5, w_average=0.2))
    # float64 weights (x64): 0.8 / 2 and 0.2 / 2 to an ulp, far inside 1e-7
    np.testing.assert_allclose(w, [0.0, 0.4, 0.4, 0.0, 0.1, 0.1], atol=1e-7)
    w = np.asarray(minmax.objective_weights(costs, usable, 4, "softmax", 0.5, 0.1, 0.2))
    e = np.exp(np.asarray([1.0, 3.0, 2.0]) / (0.1 * 2.0))
    # float64 softmax against NumPy's exp of the same quotients (arguments <= 15): ~15 eps
    # relative, 3e-15, far inside rtol 1e-5 and, for the smallest weight (4e-5), atol 1e-7
    np.testing.assert_allclose(w, [*(0.8 * e / e.sum()), 0.0, 0.1, 0.1], rtol=1e-5, atol=1e-7)
    w = np.asarray(minmax.objective_weights(costs, usable, 4, "mean"))
    # 1 / 6 in float64 on both sides: an ulp at most
    np.testing.assert_allclose(w, np.full(6, 1 / 6), rtol=1e-7)

    pr = _penalty_problem(0.0, jnp.float32)
    theta = tuning.initial_theta(pr)
    eta0 = jnp.asarray(
        [
            [6.0, -2.0, 4.0, 0.0, 0.1, 0.1],
            [3.0, 1.0, 2.5, 0.2, -0.1, 0.0],
            [2.0, 0.5, 1.0, 0, 0, 0],
        ],
        jnp.float32,
    )
    c, g, ok = minmax.member_gradients(pr)(theta, eta0)
    assert np.all(np.asarray(ok))
    c_mean, g_mean, _ = pr.programs.gradient["forward"](theta, eta0, None)
    flat = np.asarray(ravel_pytree(g_mean)[0])
    w = minmax.objective_weights(c, ok, 3, "mean")
    # float32, 40 steps: eps32 (1.2e-7) per step, ~5e-6 of each member's gradient, times the
    # members' cancellation in the mean (1e-4 admits 20); the cost, positive terms: 1e-5
    np.testing.assert_allclose(np.asarray(w @ g), flat, rtol=1e-4, atol=1e-6 * np.abs(flat).max())
    np.testing.assert_allclose(float(w @ c), float(c_mean), rtol=1e-5)
    # cvar at q = 1/3 over a pool of 3: the step is the worst member's own gradient
    worst_b = int(np.argmax(np.asarray(c)))
    w = minmax.objective_weights(c, ok, 3, "cvar", 1 / 3)
    assert np.asarray(w).tolist() == [1.0 if b == worst_b else 0.0 for b in range(3)]
    # (that pose three times: the same program as above, no second compile)
    again = jnp.repeat(eta0[worst_b : worst_b + 1], 3, axis=0)
    _, g_one, _ = pr.programs.gradient["forward"](theta, again, None)
    one = np.asarray(ravel_pytree(g_one)[0])
    # float32, as for the mean: the member's gradient against the program's mean of three
    # copies of it (no cancellation between them): 1e-4
    np.testing.assert_allclose(np.asarray(w @ g), one, rtol=1e-4, atol=1e-6 * np.abs(one).max())
    # and it is not the mean's direction
    assert np.linalg.norm(one - flat) > 0.1 * np.linalg.norm(flat)


def test_minmax_scores_its_gains_by_its_objective_on_the_heldout_set():
    """A min-max run picks its gains by the held-out objective: the held-out pool's worst part
    (cvar: the mean of its costliest quarter; softmax: its smooth maximum) at weight
    1 - w_average and the random held-out starts' mean at w_average; mean: the mean of both."""
    pool, rest = np.array([1.0, 2.0, 3.0, 10.0]), np.array([2.0, 6.0])
    mm = tuning.Tuning().minmax
    assert (mm.objective, mm.q, mm.w_average) == ("cvar", 0.25, 0.35)
    # float64 host arithmetic, a few operations on O(10) numbers: a few ulp, inside approx's
    # default rel 1e-6 (the softmax's smooth maximum below included)
    assert minmax.heldout_objective(pool, rest, mm) == pytest.approx(0.65 * 10.0 + 0.35 * 4.0)
    mean = dataclasses.replace(mm, objective="mean")
    assert minmax.heldout_objective(pool, rest, mean) == pytest.approx(24.0 / 6.0)
    half = dataclasses.replace(mm, q=0.5)
    assert minmax.heldout_objective(pool, rest, half) == pytest.approx(0.65 * 6.5 + 0.35 * 4.0)
    soft = dataclasses.replace(mm, objective="softmax")
    # t = 0.05 * 4 = 0.2: the smooth maximum is the maximum to rounding (it exceeds it by
    # t e^(-7 / t) ~ 1e-16); t = 4: log-sum-exp, shifted by the maximum there and not here
    assert minmax.heldout_objective(pool, rest, soft) == pytest.approx(0.65 * 10.0 + 0.35 * 4.0)
    lse = 4.0 * np.log(np.sum(np.exp(pool / 4.0)))
    warm = dataclasses.replace(soft, temperature=1.0)
    assert minmax.heldout_objective(pool, rest, warm) == pytest.approx(0.65 * lse + 0.35 * 4.0)


@pytest.mark.slow
def test_minmax_heldout_pool_is_a_function_of_the_gains_and_ascends():
    """The held-out pool starts from its own draw every time (the same costs for the same
    gains, twice), not the training pool's, and its ascent raises the pool's worst cost above
    that of its starts."""
    pr = _penalty_problem(1000.0, jnp.float32)
    settings = tuning.settings(
        {"minmax": {"pool": 4, "steps": 3, "lr": 0.2}, "poses": {"distance": [1.0, 8.0]}}
    )
    wp = minmax.pool_problem(pr, settings)
    ascent, ascend = minmax.pool_ascent(pr, wp, settings.minmax.lr)
    costs = minmax.heldout_pool(pr, settings, wp, ascend, ascent)
    theta = tuning.initial_theta(pr)
    first, second = costs(theta), costs(theta)
    # bit-identical: the same programs from the same start
    np.testing.assert_array_equal(first, second)
    # the training pool's start (minmax.build's init), ascended as the held-out pool is
    sp, key = wp.space, jax.random.fold_in(jax.random.PRNGKey(settings.seed), 7)
    u = worst.to_unit(sp, worst.draw(sp, key, 4, pr.dtype))
    state, start = ascent.init(u), None
    for _ in range(settings.minmax.steps + 1):
        u, state, obj, _ = ascend(u, state, theta)
        start = np.asarray(obj) if start is None else start
    assert not np.allclose(np.asarray(obj), first)
    assert first.shape == (4,) and np.max(first) > np.max(start)


def test_vehicle_preset_starting_gains_yield_to_a_config_and_set(tmp_path):
    """``--preset vehicle`` starts from its per-axis gains unless the config file or a --set
    gives gains of its own (a tuned gains.toml passed back keeps its values)."""
    import argparse

    from tuning.cli import load_config

    def controller(config=None, overrides=()):
        args = argparse.Namespace(config=config, overrides=list(overrides), preset="vehicle")
        return load_config(args).controller

    start = tconfig.START_PRESETS["vehicle"]["controller"]
    c = controller()
    assert list(c.k_d) == start["k_d"] and list(c.k_v) == start["k_v"]
    path = tmp_path / "gains.toml"
    path.write_text("[controller]\nk_d = 200.0\n")
    c = controller(str(path))
    assert c.k_d == 200.0 and list(c.k_v) == start["k_v"]
    assert controller(str(path), ["controller.k_d=150.0"]).k_d == 150.0
