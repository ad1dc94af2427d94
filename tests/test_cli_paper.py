"""``auvjax paper``: files, figures whose data equal the trajectory, CLI errors."""

import json
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from auvjax import batch
from auvjax.cli import main
from auvjax.experiments import paper
from auvjax.io import plots, results

T_FINAL = "2"  # s: 200 steps at the default dt keep the tests fast
N_ROWS = 201
ETA0 = np.array([1.5, 0.0, 1.0, 0.0, 0.0, 0.0])
ETA_D = np.array([8.0, 0.0, 5.0, 0.2, 0.15, 0.2])
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: A figure file smaller than this is almost surely empty; larger would bloat the README.
PNG_MIN_BYTES, PNG_MAX_BYTES = 10_000, 200_000


def _run_capturing(out: Path, *extra: str) -> tuple[int, dict]:
    """Run ``auvjax paper`` in-process and keep every figure it saves."""
    saved = {}
    original = results.save_figure

    def keep(fig, path, **kw):
        saved[Path(path).stem] = fig
        return original(fig, path, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(results, "save_figure", keep)
        status = main(["paper", "--t-final", T_FINAL, "--out", str(out), *extra])
    return status, saved


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    status, figs = _run_capturing(out)
    assert status == 0
    return out, figs


@pytest.fixture(scope="module")
def compare_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    status, figs = _run_capturing(out, "--compare")
    assert status == 0
    return out, figs


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
def test_trajectory_file(default_run):
    out, _ = default_run
    data = np.load(out / "trajectory.npz")
    assert set(data.files) == {"t", "eta", "nu", "tau", "eps", "V", "metadata"}
    meta = results.npz_metadata(out / "trajectory.npz")
    assert meta["dtype"] == "float32" and meta["jax_version"] and meta["version"]
    assert meta["device"] and "git_commit" in meta and "seed" in meta
    assert meta["config"]["sim"]["t_final"] == 2.0
    assert data["t"].shape == (N_ROWS,) and data["V"].shape == (N_ROWS,)
    for key in ("eta", "nu", "tau", "eps"):
        assert data[key].shape == (N_ROWS, 6)
        assert data[key].dtype == np.float32  # the default
    # float32 t up to 2 s: eps32 (1.2e-7) 2 / 0.01 ~ 2.4e-5 of a step; the end to approx's 1e-6
    np.testing.assert_allclose(np.diff(data["t"]), 0.01, rtol=1e-4)  # every integration step
    assert data["t"][-1] == pytest.approx(2.0)
    # the float32 start: eps32 / 2 of it, inside allclose's default rtol 1e-7
    np.testing.assert_allclose(data["eta"][0], ETA0)
    # float32 zf + K eb with zf = -K eb: eps32 |K eb| ~ 1e-7 x 8 m
    np.testing.assert_allclose(data["eps"][0], 0.0, atol=1e-6)  # eps(0) = 0
    np.testing.assert_allclose(data["nu"][0], 0.0)


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
def test_summary_file(default_run):
    out, _ = default_run
    s = json.loads((out / "summary.json").read_text())
    st = s["settings"]
    assert st["controller"]["law"] == "passive" and st["regions"]["inner"] == "printed"
    assert (st["dt"], st["t_final"], st["dtype"]) == (0.01, 2.0, "float32")
    data = np.load(out / "trajectory.npz")
    fe = s["final_error"]
    # the float32 trajectory: eps32 (1.2e-7) of |eta| <= 8 m in each subtraction and maximum
    np.testing.assert_allclose([fe[a] for a in ("x", "y", "z", "phi", "theta", "psi")],
                               data["eta"][-1] - ETA_D, atol=1e-6)  # fmt: skip
    peak = [s["peak_abs_tau"][a] for a in ("surge", "sway", "heave", "roll", "pitch", "yaw")]
    np.testing.assert_allclose(peak, np.max(np.abs(data["tau"]), axis=0), rtol=1e-6)
    v = s["v_check"]
    # float32 differences of V recomputed from the stored samples: eps32 |V| per difference
    assert v["largest_increase"] == pytest.approx(np.max(np.diff(data["V"])), rel=1e-5, abs=1e-7)
    # rtol * V(0) + 4 eps32 * (6 * 300 / 1 + 6 * 400 / 1): float32 rounding of the log-cosh terms
    eps32 = float(np.finfo(np.float32).eps)
    assert v["tolerance"] == pytest.approx(1e-6 * data["V"][0] + 4 * eps32 * 4200.0, rel=1e-6)
    assert v["non_increasing"] is True
    assert s["diverged"] is False
    assert set(s["settling_time_s"]) >= {"pose", "target_set", "x", "psi"}
    meta = s["metadata"]
    assert meta["dtype"] == "float32" and meta["jax_version"] and meta["version"]
    assert meta["config"]["sim"]["t_final"] == 2.0


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
@pytest.mark.parametrize("name", list(plots.PAPER_FIGURES))
def test_figure_files_are_sensible_pngs(default_run, name):
    out, _ = default_run
    png = (out / f"{name}.png").read_bytes()
    assert png[:8] == PNG_MAGIC
    assert PNG_MIN_BYTES < len(png) < PNG_MAX_BYTES
    width, height = struct.unpack(">II", png[16:24])
    assert 400 <= width <= 2000 and 300 <= height <= 2000


QUANTITY = {
    "e_x": lambda d: d["eta"][:, 0] - ETA_D[0],
    "e_y": lambda d: d["eta"][:, 1] - ETA_D[1],
    "e_z": lambda d: d["eta"][:, 2] - ETA_D[2],
    "e_roll": lambda d: d["eta"][:, 3] - ETA_D[3],
    "e_pitch": lambda d: d["eta"][:, 4] - ETA_D[4],
    "e_yaw": lambda d: d["eta"][:, 5] - ETA_D[5],
    **{
        f"tau_{a}": (lambda d, j=j: d["tau"][:, j])
        for j, a in enumerate(("surge", "sway", "heave", "roll", "pitch", "yaw"))
    },
    "V": lambda d: d["V"],
}


def _check_lines(figs, trajectories):
    """Every plotted line with a gid equals the trajectory's data; returns the gids seen."""
    seen = set()
    for name, fig in figs.items():
        for ax in fig.axes:
            for line in ax.get_lines():
                gid = line.get_gid()
                if not gid:
                    continue
                run, quantity = gid.split(":")
                d = trajectories[run]
                seen.add((name, gid))
                if quantity == "path":
                    x, y, z = line.get_data_3d()
                    np.testing.assert_array_equal(np.stack([x, y, z], 1), d["eta"][:, :3])
                    continue
                # bit-identical: the stored t; the quantities are float32 (eps32 1.2e-7 of
                # |eta| <= 8) recomputed in the plot's float64: 1e-6
                np.testing.assert_array_equal(line.get_xdata(), d["t"], err_msg=f"{name} {gid}")
                np.testing.assert_allclose(line.get_ydata(), QUANTITY[quantity](d), rtol=1e-6,
                                           atol=1e-6, err_msg=f"{name} {gid}")  # fmt: skip
    return seen


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
def test_plotted_data_equal_the_trajectory(default_run):
    out, figs = default_run
    assert set(figs) == set(plots.PAPER_FIGURES)
    d = dict(np.load(out / "trajectory.npz"))
    seen = _check_lines(figs, {"passive": d})
    names = {name for name, _ in seen}
    assert names == set(plots.PAPER_FIGURES)
    assert ("fig08_angle_errors", "passive:e_pitch") in seen
    assert ("fig10_forces", "passive:tau_heave") in seen
    ax3d = figs["fig09_path3d"].axes[0]
    lo, hi = ax3d.get_zlim()
    assert lo > hi  # NED: depth drawn downwards
    assert any(type(c).__name__ == "Line3DCollection" for c in ax3d.collections)  # the sphere
    assert figs["lyapunov"].axes[0].get_yscale() == "log"


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
def test_compare_overlays_both_laws(compare_run, default_run):
    out, figs = compare_run
    runs = {
        "passive": dict(np.load(out / "trajectory.npz")),
        "printed": dict(np.load(out / "trajectory_printed.npz")),
    }
    seen = _check_lines(figs, runs)
    for name in plots.PAPER_FIGURES:
        assert {gid.split(":")[0] for n, gid in seen if n == name} == {"passive", "printed"}
    s = json.loads((out / "summary.json").read_text())
    assert set(s["compare"]) == {"passive", "printed"}
    base = np.load(default_run[0] / "trajectory.npz")
    # bit-identical: the same program on the same inputs
    np.testing.assert_array_equal(runs["passive"]["eta"], base["eta"])
    assert not np.allclose(runs["printed"]["tau"], base["tau"])


@pytest.mark.xdist_group("paper-run")  # one worker builds default_run
def test_decimate_keeps_every_step_in_the_statistics(tmp_path, default_run):
    assert main(["paper", "--t-final", T_FINAL, "--decimate", "10", "--no-figures",
                 "--out", str(tmp_path)]) == 0  # fmt: skip
    data = np.load(tmp_path / "trajectory.npz")
    full = np.load(default_run[0] / "trajectory.npz")
    assert data["t"].shape == (21,) and data["t"][-1] == pytest.approx(2.0)
    # bit-identical: the same steps, every tenth stored
    np.testing.assert_array_equal(data["eta"], full["eta"][::10])
    a = json.loads((tmp_path / "summary.json").read_text())
    b = json.loads((default_run[0] / "summary.json").read_text())
    for key in ("final_error", "settling_time_s", "peak_abs_tau"):
        assert a[key] == b[key]
    assert a["v_check"]["largest_increase"] == b["v_check"]["largest_increase"]


#: Shared with tests/test_montecarlo.py so one compiled float64 rollout serves both.
X64_ARGS = ["--t-final", "20", "--set", "settle.pos_tol=0.5"]


def test_x64(tmp_path):
    assert main(["paper", *X64_ARGS, "--x64", "--no-figures", "--out", str(tmp_path)]) == 0
    data = np.load(tmp_path / "trajectory.npz")
    assert data["eta"].dtype == np.float64 and data["t"].shape == (2001,)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["settings"]["dtype"] == "float64"
    eps64 = float(np.finfo(np.float64).eps)
    # the same float64 formula recomputed: a few ulp, inside approx's default rel 1e-6
    assert s["v_check"]["tolerance"] == pytest.approx(1e-9 * data["V"][0] + 4 * eps64 * 4200.0)
    assert s["v_check"]["largest_increase"] <= s["v_check"]["tolerance"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--law", "foo"], "invalid choice"),
        (["--inner", "outer"], "invalid choice"),
        (["--set", "initial.eta0=[1, 0, 1, nan, 0, 0]"], "initial.eta0"),
        (["--set", "initial.eta0=[1, 0, 1, 0, 1.5708, 0]"], "initial.eta0"),
        (["--set", "initial.eta0=[1, 0, 1, 0, -2.0, 0]"], "|theta| must be below pi/2"),
        (["--set", "target.eta_d=[inf, 0, 1, 0, 0, 0]"], "target.eta_d"),
        (["--dt", "-0.01"], "sim.dt"),
        (["--decimate", "7"], "decimate"),
        (["--set", "controller.law=measure"], "controller.law"),
    ],
)
def test_bad_input_one_line_exit_2(tmp_path, capsys, args, needle):
    out = tmp_path / "o"
    status = main(["paper", "--t-final", T_FINAL, "--out", str(out), *args])
    err = capsys.readouterr().err
    assert status == 2
    assert needle in err
    assert "Traceback" not in err
    if needle != "invalid choice":  # argparse prints its usage line first
        assert err.count("\n") == 1 and err.startswith("auvjax: error: ")
    assert not (out / "trajectory.npz").exists()


def test_keyboard_interrupt_exits_130(tmp_path, capsys, monkeypatch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(paper, "simulate", interrupted)
    assert main(["paper", "--out", str(tmp_path)]) == 130
    assert capsys.readouterr().err.strip() == "auvjax: interrupted"


@pytest.mark.parametrize(
    ("args", "status", "needle"),
    [
        (["paper", "--set", "initial.eta0=[0, 0, 0, 0, 2, 0]", "--out", "x"], 2, "initial.eta0"),
        (["config", "show", "--set", "sim.dtt=1"], 2, "sim.dtt"),
    ],
)
def test_console_script(tmp_path, args, status, needle):
    script = Path(sys.executable).with_name("auvjax")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "auvjax.cli"]
    proc = subprocess.run(cmd + args, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == status
    assert proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and needle in proc.stderr
    assert "Traceback" not in proc.stderr


def test_result_writers_are_atomic_and_refuse_nan(tmp_path):
    path = results.write_npz(tmp_path / "a.npz", x=np.arange(3.0))
    # bit-identical: npz stores the array exactly
    np.testing.assert_array_equal(np.load(path)["x"], np.arange(3.0))
    with pytest.raises(ValueError, match="x: refusing to write non-finite"):
        results.write_npz(tmp_path / "b.npz", x=np.array([1.0, np.nan]))
    results.write_json(tmp_path / "c.json", {"a": np.float32(1.5), "b": np.inf, "c": np.arange(2)})
    assert json.loads((tmp_path / "c.json").read_text()) == {"a": 1.5, "b": None, "c": [0, 1]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npz", "c.json"]  # no temporaries


def test_entry_point_commands_are_registered(monkeypatch, capsys):
    from importlib import metadata

    from auvjax import cli

    def register(subparsers):
        p = subparsers.add_parser("hello")
        p.set_defaults(func=lambda args: print("hi") or 0)

    class EntryPoint:
        def load(self):
            return register

    monkeypatch.setattr(metadata, "entry_points", lambda group: [EntryPoint()])
    assert cli.main(["hello"]) == 0
    assert capsys.readouterr().out == "hi\n"


def test_new_gains_do_not_recompile_the_rollout():
    """Gains are traced data: a second gain set of the same shapes reuses the compiled rollout,
    and the V check (tolerance from the traced gains) agrees with a count over every stored step
    against the tolerance the summary reports."""
    from auvjax import config

    runs = []
    for k_d in (300.0, 250.0):
        cfg = config.load_config(overrides=["sim.t_final=1.0", f"controller.k_d={k_d}"])
        runs.append(paper.simulate(cfg, np.float32))
        if k_d == 300.0:
            size = batch.rollout_jit._cache_size()
    assert batch.rollout_jit._cache_size() == size
    a, b = (r["summary"]["v_check"] for r in runs)
    assert b["tolerance"] < a["tolerance"]
    assert not np.allclose(runs[0]["trajectory"]["tau"], runs[1]["trajectory"]["tau"])
    for r in runs:
        v = r["trajectory"]["V"].astype(np.float64)
        tol = r["summary"]["v_check"]["tolerance"]
        assert r["summary"]["v_check"]["steps_beyond_tolerance"] == int(np.sum(np.diff(v) > tol))
