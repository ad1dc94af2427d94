"""Figures: plotted data equal the data given, on hand-built trajectories (no simulation)."""

import numpy as np
import pytest

from auvjax import config
from auvjax.experiments import montecarlo
from auvjax.io import plots

CFG = config.load_config()
ETA_D = np.asarray(CFG.target.eta_d)


def _trajectory(seed: int, n: int = 50) -> dict:
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 5.0, n)
    return {
        "t": t,
        "eta": ETA_D + rng.normal(size=(n, 6)) * np.exp(-t)[:, None],
        "tau": rng.normal(size=(n, 6)) * 100.0,
        "V": 1e4 * np.exp(-t),
    }


def _lines(fig):
    return {line.get_gid(): line for ax in fig.axes for line in ax.get_lines() if line.get_gid()}


@pytest.mark.parametrize("runs", [("passive",), ("passive", "printed")])
def test_paper_figures_plot_the_given_data(runs):
    data = {name: _trajectory(i) for i, name in enumerate(runs)}
    figs = plots.paper_figures(data, CFG)
    try:
        assert set(figs) == set(plots.PAPER_FIGURES)
        for run, d in data.items():
            # bit-identical: each line holds the run's arrays through the same NumPy expression
            lines = _lines(figs["fig06_y_error"])
            np.testing.assert_array_equal(
                lines[f"{run}:e_y"].get_ydata(), d["eta"][:, 1] - ETA_D[1]
            )
            lines = _lines(figs["fig08_angle_errors"])
            np.testing.assert_array_equal(
                lines[f"{run}:e_yaw"].get_ydata(), d["eta"][:, 5] - ETA_D[5]
            )
            lines = _lines(figs["fig12_pitch_torque"])
            np.testing.assert_array_equal(lines[f"{run}:tau_pitch"].get_xdata(), d["t"])
            np.testing.assert_array_equal(lines[f"{run}:tau_pitch"].get_ydata(), d["tau"][:, 4])
            x, y, z = _lines(figs["fig09_path3d"])[f"{run}:path"].get_data_3d()
            np.testing.assert_array_equal(np.stack([x, y, z], 1), d["eta"][:, :3])
            np.testing.assert_array_equal(_lines(figs["lyapunov"])[f"{run}:V"].get_ydata(), d["V"])
        for name, fig in figs.items():
            if name != "fig09_path3d":
                assert fig.axes[-1].get_xlabel() == "time (s)", name
                assert all(ax.get_ylabel() for ax in fig.axes), name
        assert "z (m, down)" == figs["fig09_path3d"].axes[0].get_zlabel()
    finally:
        plots.close(figs)


def test_lyapunov_figure_leaves_out_non_positive_values():
    d = _trajectory(0)
    d["V"] = d["V"].copy()
    d["V"][10] = 0.0
    figs = plots.paper_figures({"passive": d}, CFG)
    try:
        y = _lines(figs["lyapunov"])["passive:V"].get_ydata()
        assert np.isnan(y[10]) and np.all(np.isfinite(np.delete(y, 10)))
    finally:
        plots.close(figs)


def _batch(n=40, t_len=30, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 6.0, t_len)
    eta = ETA_D + rng.normal(size=(n, 1, 6)) * np.exp(-t)[None, :, None]
    tau = rng.normal(size=(n, t_len, 6)) * 50.0
    settle = rng.uniform(1.0, 5.0, size=n)
    settle[:3] = np.inf
    diverged = np.zeros(n, bool)
    diverged[5] = True
    eta[5] = 1e6  # a diverged member must not distort the envelopes
    return {"t": t, "eta": eta, "tau": tau, "settle_time": settle, "diverged": diverged}


def test_montecarlo_figures_plot_percentiles_of_the_batch():
    res = _batch()
    figs = plots.montecarlo_figures(res, CFG, max_paths=10)
    try:
        assert set(figs) == set(plots.MC_FIGURES)
        ok = ~res["diverged"]
        eb = res["eta"][ok] - ETA_D
        med = np.median(np.linalg.norm(eb[..., :3], axis=-1), axis=0)
        lines = _lines(figs["mc_error_envelope"])
        # the same float64 statistics recomputed: a few ulp at most, inside allclose's 1e-7
        np.testing.assert_allclose(lines["batch:position_error"].get_ydata(), med)
        ang = np.median(np.max(np.abs(eb[..., 3:]), axis=-1), axis=0)
        np.testing.assert_allclose(lines["batch:angle_error"].get_ydata(), ang)
        lines = _lines(figs["mc_torque_envelope"])
        np.testing.assert_allclose(
            lines["batch:tau_yaw"].get_ydata(), np.median(res["tau"][ok, :, 5], axis=0)
        )
        paths = [g for g in _lines(figs["mc_paths3d"]) if g.endswith(":path")]
        assert len(paths) == 10
        hist = figs["mc_settling_hist"].axes[0]
        counts = sum(p.get_height() for p in hist.patches)
        finite = np.isfinite(res["settle_time"]) & ok
        assert counts == finite.sum()
        assert any("3 not settled" in t.get_text() for t in hist.texts)
    finally:
        plots.close(figs)


def _worst_batch(n=12, t_len=20, seed=1):
    """A batch whose settling time grows with the start distance; member 2 never settles and
    member 4 diverges."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 6.0, t_len)
    eta0 = ETA_D + np.concatenate([rng.normal(size=(n, 3)) * 4.0, rng.normal(size=(n, 3)) * 0.1], 1)
    dist = np.linalg.norm(eta0[:, :3] - ETA_D[:3], axis=1)
    eta = ETA_D + (eta0 - ETA_D)[:, None, :] * np.exp(-t)[None, :, None]
    settle = 0.5 * dist
    settle[2] = np.inf
    diverged = np.zeros(n, bool)
    diverged[4] = True
    res = {
        "t": t,
        "eta": eta,
        "tau": rng.normal(size=(n, t_len, 6)),
        "settle_time": settle,
        "settle_time_axis": np.tile(settle[:, None], (1, 6)) * np.linspace(0.5, 1.0, 6),
        "diverged": diverged,
        "eta_final": eta[:, -1],
        "peak_tau": np.abs(rng.normal(size=(n, 6))) * 1e3,
    }
    return res, eta0


def test_worst_members_rank_diverged_then_never_settled_then_latest():
    res, eta0 = _worst_batch()
    worst = montecarlo.worst_members(res, eta0, ETA_D, k=4)
    latest = [i for i in np.argsort(-res["settle_time"]) if i not in (2, 4)]
    assert worst["indices"] == [4, 2, *latest[:2]]
    row = worst["rows"][2]
    assert row["index"] == latest[0] and row["slowest_axis"] == "psi"
    # the same float64 norm recomputed: a few ulp, inside allclose's default rtol 1e-7
    np.testing.assert_allclose(
        row["start_distance_m"], np.linalg.norm(eta0[latest[0], :3] - ETA_D[:3])
    )
    # the settling time was made proportional to the start distance: correlation one
    # (exact in exact arithmetic; the float64 sums of the correlation round to ~1e-15)
    np.testing.assert_allclose(worst["batch"]["corr_settling_start_distance"], 1.0)
    assert abs(worst["batch"]["corr_settling_start_angle"]) < 1.0


def test_worst_members_figure_rings_the_worst_and_plots_their_errors():
    res, eta0 = _worst_batch()
    worst = montecarlo.worst_members(res, eta0, ETA_D, k=3)
    fig = plots.worst_members_figure(res, eta0, CFG, worst)
    lines = _lines(fig)
    dist = np.linalg.norm(eta0[:, :3] - ETA_D[:3], axis=1)
    settled = np.isfinite(res["settle_time"]) & ~res["diverged"]
    # the same float64 norms recomputed: a few ulp, inside allclose's default rtol 1e-7
    np.testing.assert_allclose(lines["batch:settle"].get_xdata(), dist[settled])
    for i in worst["indices"]:
        np.testing.assert_allclose(lines[f"{i}:worst_settle"].get_xdata(), [dist[i]])
        pos = np.linalg.norm(res["eta"][i, :, :3] - ETA_D[:3], axis=1)
        np.testing.assert_allclose(lines[f"{i}:position_error"].get_ydata(), pos)


def test_small_multiples_draw_every_run_from_every_start():
    a, _ = _worst_batch(seed=2)
    b, _ = _worst_batch(seed=3)
    fig = plots.paths_small_multiples({"paper": a, "tuned": b}, CFG, n=6)
    lines = _lines(fig)
    assert sum(ax.get_visible() for ax in fig.axes) == 6
    for label, res in (("paper", a), ("tuned", b)):
        for k in range(6):
            line = lines[f"{label}:{k}:path_xy"]
            # bit-identical: the line holds the member's stored array
            np.testing.assert_array_equal(line.get_xdata(), res["eta"][k, :, 0])
            np.testing.assert_array_equal(line.get_ydata(), res["eta"][k, :, 1])
    assert f"paper {a['settle_time'][0]:.1f} s" in fig.axes[0].get_title()


_NO_PYPLOT = """
import io, sys
import numpy as np
import matplotlib

before = dict.__getitem__(matplotlib.rcParams, "backend")
from auvjax import config
from auvjax.experiments import montecarlo, paper
from auvjax.io import plots, results

cfg = config.load_config()
t = np.linspace(0.0, 1.0, 11)
run = {"t": t, "eta": np.tile(cfg.target.eta_d, (11, 1)) + t[:, None],
       "tau": np.ones((11, 6)), "V": 1.0 + t}
figs = plots.paper_figures({"passive": run}, cfg)
buf = io.BytesIO()
figs["fig09_path3d"].savefig(buf, format="png")
assert buf.getvalue()[:4] == b"\\x89PNG"
assert "matplotlib.pyplot" not in sys.modules, "pyplot was imported"
after = dict.__getitem__(matplotlib.rcParams, "backend")
assert after == before, (before, after)
print("ok")
"""


def test_figures_select_no_backend_and_skip_pyplot():
    """Importing the package and making and saving figures leaves the Matplotlib backend alone
    (so notebooks keep their inline figures) and never imports pyplot."""
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-c", _NO_PYPLOT], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
