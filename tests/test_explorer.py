"""The gain explorer (``auvjax.experiments.explorer``): driven through slider moves and toggles,
its figures hold exactly what the direct rollouts at the same settings give, and after the
first call of a combination of toggles no move compiles anything."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from auvjax import config
from auvjax.experiments import explorer, montecarlo, paper

DTYPE = jnp.float64
T_FINAL = 5.0  # s: short, the program (and its compilation) is the same as for 60 s
N_BATCH = 6
SAVE_EVERY = 10
#: Float64 round-off between the explorer's batch program and the direct rollouts: the ideal
#: loop, and with every toggle on (the thrust allocation's limits and the noisy, held pose fix
#: amplify round-off).
#: Ideal loop: round-off ~1e-16 of each RK4 step, times 500 steps (5 s at dt = 0.01) and the
#: stable loop's amplification of a perturbation (its gains, K_d up to 900): 1e-9.
TOL_IDEAL = 1e-9
#: Toggled: the same, times the allocation's conditioning and the thrusters' lag and limits,
#: which the ideal loop lacks (no derivation finer than these factors): 1e-6.
TOL_TOGGLED = 1e-6
#: The compile events of JAX: a traced jaxpr and a backend compilation.
COMPILE_EVENTS = (
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/backend_compile_duration",
)


class CompileCounter:
    """Counts JAX's trace and compile events while registered."""

    def __init__(self):
        self.count = 0

    def __call__(self, event: str, duration: float, **kwargs) -> None:
        if event in COMPILE_EVENTS:
            self.count += 1


@pytest.fixture
def compiles():
    counter = CompileCounter()
    jax.monitoring.register_event_duration_secs_listener(counter)
    yield counter
    jax.monitoring.unregister_event_duration_listener(counter)


def _lines(figs) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for fig in figs.values():
        for ax in fig.axes:
            for line in ax.lines:
                if line.get_gid():
                    out[line.get_gid()] = (
                        np.asarray(line.get_xdata(), float),
                        np.asarray(line.get_ydata(), float),
                    )
    return out


def _close(a, b, tol: float = TOL_IDEAL) -> None:
    np.testing.assert_allclose(a, b, rtol=tol, atol=tol)


def _check_against_direct(ex: explorer.Exploration, tol: float = TOL_IDEAL) -> None:
    """The figures' data and the numbers equal ``auvjax paper``'s rollout from the start and
    ``auvjax montecarlo``'s batch of the same config and starts."""
    cfg = config.merge(ex.cfg, {"initial": {"eta0": ex.eta0.tolist()}})
    single = paper.simulate(cfg, DTYPE, save_every=SAVE_EVERY)
    tr = single["trajectory"]
    system = config.build_system(cfg, DTYPE)
    mc = montecarlo.simulate_batch(system, ex.eta0_batch, cfg, DTYPE, save_every=SAVE_EVERY)
    eta_d = np.asarray(cfg.target.eta_d)
    lines = _lines(ex.figures)

    _close(lines["start:path_xy"][0], tr["eta"][:, 0], tol)
    _close(lines["start:path_xy"][1], tr["eta"][:, 1], tol)
    _close(lines["start:path_xz"][1], tr["eta"][:, 2], tol)
    for j, name in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        _close(lines[f"start:e_{name}"][0], tr["t"], tol)
        _close(lines[f"start:e_{name}"][1], tr["eta"][:, j] - eta_d[j], tol)
    for j, name in enumerate(("surge", "sway", "heave")):
        _close(lines[f"start:tau_{name}"][1], tr["tau"][:, j], tol)
    _close(lines["start:V"][1], tr["V"], tol)
    for k in range(N_BATCH):
        _close(lines[f"{k}:path_xy"][0], mc["eta"][k, :, 0], tol)
        _close(lines[f"{k}:path_xy"][1], mc["eta"][k, :, 1], tol)
    settled = np.isfinite(mc["settle_time"])
    dist = np.linalg.norm(ex.eta0_batch[:, :3] - eta_d[:3], axis=1)
    _close(lines["batch:settle"][0], dist[settled], tol)
    # a settling time is a sampled instant: round-off may move it by one step at most
    # (dt = 0.01, plus the instant's own round-off): 0.011
    np.testing.assert_allclose(lines["batch:settle"][1], mc["settle_time"][settled], atol=0.011)

    want = single["summary"]
    got = ex.numbers["rollout"]
    assert got["v_check"]["non_increasing"] == want["v_check"]["non_increasing"]
    _close(got["final_error"]["position_norm_m"], want["final_error"]["position_norm_m"], tol)
    _close(got["peak_abs_tau"]["surge"], want["peak_abs_tau"]["surge"], tol)
    stats = montecarlo.batch_statistics(mc, cfg, DTYPE)
    assert ex.numbers["batch"]["success_rate"] == stats["success_rate"]
    assert ex.numbers["batch"]["diverged"]["count"] == stats["diverged"]["count"]


def _explore(settings, compiles, reuse=None):
    before = compiles.count
    ex = explorer.explore(
        settings,
        base=explorer.base_config(T_FINAL),
        dtype=DTYPE,
        n_batch=N_BATCH,
        save_every=SAVE_EVERY,
        reuse=reuse,
    )
    return ex, compiles.count - before


@pytest.mark.slow
def test_slider_moves_match_direct_rollouts_and_never_recompile(compiles):
    paper_gains = explorer.Settings()
    moves = [
        paper_gains,
        dataclasses.replace(paper_gains, k_d=120.0, k_v=900.0),  # gains
        dataclasses.replace(paper_gains, alpha=2.0, lam=0.3, delta=3.0, k1=40.0, k2=2.0),
        dataclasses.replace(paper_gains, eta0=(3.0, -2.0, 2.0, 0.1, -0.1, 0.3)),  # start
        dataclasses.replace(paper_gains, random_start=True, start_seed=3),
        dataclasses.replace(paper_gains, random_start=True, start_seed=4, k_d=800.0),
    ]
    toggled = dataclasses.replace(paper_gains, thrusters=True, sensing=True, current=True)
    toggled_moves = [toggled, dataclasses.replace(toggled, k_v=250.0, start_seed=1)]

    figs = None
    counts = []
    for settings in moves:
        ex, n = _explore(settings, compiles, reuse=figs)
        figs = ex.figures
        counts.append(n)
        _check_against_direct(ex)
    assert all(n == 0 for n in counts[1:]), counts
    # every toggle on: one more program, compiled once and then reused
    for i, settings in enumerate(toggled_moves):
        ex, n = _explore(settings, compiles, reuse=figs)
        assert (n > 0) == (i == 0), (i, n)
        _check_against_direct(ex, TOL_TOGGLED)
    assert ex.cfg.actuators.thrusters == "odin" and ex.cfg.current.velocity[0] > 0
    # back to the ideal loop, new gains: the first program is still there
    ex, n = _explore(dataclasses.replace(paper_gains, k_d=50.0), compiles, reuse=figs)
    assert n == 0
    _check_against_direct(ex)
    # new figures (no reuse) hold the same data as the updated ones
    again, _ = _explore(dataclasses.replace(paper_gains, k_d=50.0), compiles)
    updated = _lines(ex.figures)
    for gid, (x, y) in _lines(again.figures).items():
        _close(updated[gid][0], x)
        _close(updated[gid][1], y)


def test_settings_become_the_config_sections():
    cfg = explorer.config_of(
        explorer.Settings(k_d=10.0, k1=5.0, thrusters=True, sensing=True, current=True)
    )
    assert cfg.controller.k_d == 10.0 and cfg.regions.k1 == 5.0
    assert cfg.actuators.thrusters == "odin" and cfg.actuators.lag is True
    # a 50 Hz fix at the scenario's step of 0.01 s: every second step
    assert cfg.sensing.period == 2 and cfg.sensing.position_std > 0
    assert cfg.current.velocity == tuple(explorer.CURRENT_VELOCITY)
    plain = explorer.config_of(explorer.Settings())
    assert plain.actuators.thrusters == "" and plain.sensing.period == 1
    assert explorer.Settings(sensing=True).structure() != explorer.Settings().structure()


def test_random_start_is_drawn_from_the_pose_distribution():
    cfg = explorer.base_config()
    a = explorer.start_pose(explorer.Settings(random_start=True, start_seed=2), cfg)
    b = explorer.start_pose(explorer.Settings(random_start=True, start_seed=2), cfg)
    c = explorer.start_pose(explorer.Settings(random_start=True, start_seed=3), cfg)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    eta_d = np.asarray(cfg.target.eta_d)
    assert np.linalg.norm(a[:3] - eta_d[:3]) <= cfg.poses.distance[1]


@pytest.mark.parametrize(
    ("settings", "kw", "match"),
    [
        (explorer.Settings(k_d=-1.0), {}, "controller.k_d"),
        (explorer.Settings(eta0=(0.0, 0.0, 0.0, 0.0, 1.6, 0.0)), {}, "eta0"),
        (explorer.Settings(), {"save_every": 7}, "save_every"),
        (explorer.Settings(), {"n_batch": 0}, "n_batch"),
    ],
)
def test_bad_settings_are_refused_before_anything_runs(settings, kw, match):
    with pytest.raises(ValueError, match=match):
        explorer.explore(settings, **kw)
