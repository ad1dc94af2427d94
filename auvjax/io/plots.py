"""Figures of the paper scenario (the seed's Figs. 5-13 plus V(t)), of Monte-Carlo batches (with
their worst members), of paths side by side (paper against tuned gains), of the sensing and
model-mismatch studies, and of the gain explorer.

Every function returns :class:`matplotlib.figure.Figure` objects built directly, without pyplot:
no backend is selected and no global figure state is touched, so the same functions serve the
command line (saved with :func:`auvjax.io.results.save_figure`) and notebooks (``display(fig)``
shows a figure inline). Nothing is shown by the functions themselves. Each plotted line
carries a ``gid`` ``"<run>:<quantity>"`` so a test can read the plotted data back and compare it
with the trajectory. Saving is left to :func:`auvjax.io.results.save_figure`.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
from matplotlib import ticker
from matplotlib.figure import Figure

from auvjax.vehicle import FORCE_AXES

RUN_COLORS = {"passive": "C0", "printed": "C1", "measured": "C2"}
AXIS_COLORS = ("C0", "C1", "C2")
RUN_STYLES = ("-", "--", ":")
FIGSIZE = (6.4, 3.6)

#: Paper scenario figures: name -> (paper figure, title).
PAPER_FIGURES = {
    "fig05_x_error": "Fig. 5: error in x-position",
    "fig06_y_error": "Fig. 6: error in y-position",
    "fig07_z_error": "Fig. 7: error in z-position",
    "fig08_angle_errors": "Fig. 8: error in roll, pitch and yaw",
    "fig09_path3d": "Fig. 9: path to the target sphere",
    "fig10_forces": "Fig. 10: control force in surge, sway and heave",
    "fig11_roll_torque": "Fig. 11: control torque in roll",
    "fig12_pitch_torque": "Fig. 12: control torque in pitch",
    "fig13_yaw_torque": "Fig. 13: control torque in yaw",
    "lyapunov": "Lyapunov function V(t) (check of Theorem 1)",
}


def close(figs: dict[str, Any]) -> None:
    """Release figures. The figures made here are not registered with pyplot, so dropping the
    last reference frees them; a figure that is registered (made with pyplot) is closed there."""
    pyplot = sys.modules.get("matplotlib.pyplot")  # never imported here just to close
    if pyplot is not None:
        for fig in figs.values():
            pyplot.close(fig)


def _color(name: str, i: int) -> str:
    return RUN_COLORS.get(name, f"C{i + 3}")


def _line(ax, t, y, run: str, quantity: str, **kw):
    (line,) = ax.plot(t, y, gid=f"{run}:{quantity}", **kw)
    return line


def _overlay_error(ax, runs: dict, eta_d, k: int, quantity: str, lab) -> None:
    """One line per run of the error in pose component ``k`` (first run on top), and zero."""
    for i, (run, tr) in enumerate(runs.items()):
        _line(
            ax,
            tr["t"],
            tr["eta"][:, k] - eta_d[k],
            run,
            quantity,
            color=_color(run, i),
            zorder=len(runs) - i,
            label=lab(run),
        )
    ax.axhline(0.0, color="k", linewidth=0.6)


def _finish(fig, ax, title: str, xlabel: str, ylabel: str, legend: bool = True):
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    fig.tight_layout()


def _sphere_wire(ax, center, radius, color="0.5", label=None):
    u = np.linspace(0.0, 2.0 * np.pi, 25)
    v = np.linspace(0.0, np.pi, 13)
    x = center[0] + radius * np.outer(np.cos(u), np.sin(v))
    y = center[1] + radius * np.outer(np.sin(u), np.sin(v))
    z = center[2] + radius * np.outer(np.ones_like(u), np.cos(v))
    ax.plot_wireframe(x, y, z, color=color, linewidth=0.4, alpha=0.6, label=label)


def _equal_3d(ax, pts: np.ndarray) -> None:
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    mid, half = 0.5 * (lo + hi), 0.5 * max(float(np.max(hi - lo)), 1e-6) * 1.05
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    # NED: z points down, so depth increases downwards in the figure
    ax.set_zlim(mid[2] + half, mid[2] - half)
    ax.set_box_aspect((1, 1, 1))


def paper_figures(runs: dict[str, dict[str, np.ndarray]], cfg) -> dict[str, Any]:
    """The seed's Figs. 5-13 and V(t) for one or more runs (``--compare`` overlays the laws).

    runs: label (law name) -> trajectory dict with t (T,), eta, tau (T, 6), V (T,).
    cfg: the config (target, regions). Returns name -> Figure (see :data:`PAPER_FIGURES`).
    """
    eta_d = np.asarray(cfg.target.eta_d, float)
    r1 = float(cfg.regions.r1)
    several = len(runs) > 1
    figs: dict[str, Any] = {}

    def lab(run: str, what: str | None = None) -> str:
        parts = [what] if what else []
        if several or what is None:
            parts.append(f"{run} law" if what is None else f"({run})")
        return " ".join(parts)

    for k, (name, axis) in enumerate(
        [("fig05_x_error", "x"), ("fig06_y_error", "y"), ("fig07_z_error", "z")]
    ):
        fig = Figure(figsize=FIGSIZE)
        ax = fig.subplots()
        _overlay_error(ax, runs, eta_d, k, f"e_{axis}", lab)
        _finish(fig, ax, PAPER_FIGURES[name], "time (s)", f"error in {axis} (m)", several)
        figs[name] = fig

    if several:
        # one panel per angle: overlaid laws on one axes would hide each other
        fig = Figure(figsize=(6.4, 6.4))
        axs = fig.subplots(3, 1, sharex=True)
        for j, (ang, ax) in enumerate(zip(("roll", "pitch", "yaw"), axs, strict=True)):
            _overlay_error(ax, runs, eta_d, 3 + j, f"e_{ang}", lab)
            ax.set_ylabel(f"{ang} error (rad)")
            ax.grid(True, alpha=0.3)
        axs[0].legend(fontsize="small")
        axs[0].set_title(PAPER_FIGURES["fig08_angle_errors"])
        axs[-1].set_xlabel("time (s)")
        fig.tight_layout()
    else:
        fig = Figure(figsize=FIGSIZE)
        ax = fig.subplots()
        for run, tr in runs.items():
            for j, ang in enumerate(("roll", "pitch", "yaw")):
                _line(
                    ax,
                    tr["t"],
                    tr["eta"][:, 3 + j] - eta_d[3 + j],
                    run,
                    f"e_{ang}",
                    color=AXIS_COLORS[j],
                    label=ang,
                )
        ax.axhline(0.0, color="k", linewidth=0.6)
        _finish(fig, ax, PAPER_FIGURES["fig08_angle_errors"], "time (s)", "angle error (rad)")
    figs["fig08_angle_errors"] = fig

    fig = Figure(figsize=(6.0, 5.4))
    ax = fig.add_subplot(projection="3d")
    pts = [eta_d[:3] + r1, eta_d[:3] - r1]
    for i, (run, tr) in enumerate(runs.items()):
        p = tr["eta"][:, :3]
        pts.append(p)
        ax.plot(
            p[:, 0],
            p[:, 1],
            p[:, 2],
            color=_color(run, i),
            gid=f"{run}:path",
            label=lab(run, "path") if several else "path",
        )
    first = next(iter(runs.values()))["eta"][0, :3]
    ax.scatter(*first, color="k", marker="o", s=20, label="start")
    ax.scatter(*eta_d[:3], color="r", marker="x", s=30, label="target")
    _sphere_wire(ax, eta_d[:3], r1, label=f"target sphere r1 = {r1:g} m")
    _equal_3d(ax, np.vstack(pts))
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_zlabel("z (m, down)")
    ax.set_title(PAPER_FIGURES["fig09_path3d"])
    ax.legend(fontsize="small", loc="upper left")
    fig.tight_layout()
    figs["fig09_path3d"] = fig

    fig = Figure(figsize=FIGSIZE)
    ax = fig.subplots()
    for i, (run, tr) in enumerate(runs.items()):
        for j in range(3):
            _line(
                ax,
                tr["t"],
                tr["tau"][:, j],
                run,
                f"tau_{FORCE_AXES[j]}",
                color=AXIS_COLORS[j],
                linestyle=RUN_STYLES[i % 3],
                label=lab(run, FORCE_AXES[j]),
            )
    # the region force at the start is two orders of magnitude above the later forces
    ax.set_yscale("symlog", linthresh=100.0)
    _finish(fig, ax, PAPER_FIGURES["fig10_forces"], "time (s)", "force (N, symlog scale)")
    figs["fig10_forces"] = fig

    for j, name in zip(
        (3, 4, 5), ("fig11_roll_torque", "fig12_pitch_torque", "fig13_yaw_torque"), strict=True
    ):
        fig = Figure(figsize=FIGSIZE)
        ax = fig.subplots()
        for i, (run, tr) in enumerate(runs.items()):
            _line(
                ax,
                tr["t"],
                tr["tau"][:, j],
                run,
                f"tau_{FORCE_AXES[j]}",
                color=_color(run, i),
                zorder=len(runs) - i,
                label=lab(run),
            )
        _finish(fig, ax, PAPER_FIGURES[name], "time (s)", f"{FORCE_AXES[j]} torque (N m)", several)
        figs[name] = fig

    fig = Figure(figsize=FIGSIZE)
    ax = fig.subplots()
    for i, (run, tr) in enumerate(runs.items()):
        v = np.asarray(tr["V"], float)
        # log axis: non-positive values (none in exact arithmetic) are left out, not clipped
        _line(
            ax, tr["t"], np.where(v > 0, v, np.nan), run, "V", color=_color(run, i), label=lab(run)
        )
    ax.set_yscale("log")
    _finish(fig, ax, PAPER_FIGURES["lyapunov"], "time (s)", "V (J)", several)
    figs["lyapunov"] = fig
    return figs


def _band(ax, t, data, color, label, quantity, run="batch"):
    lo, med, hi = np.percentile(data, [5, 50, 95], axis=0)
    ax.fill_between(t, lo, hi, color=color, alpha=0.25, linewidth=0, label=f"{label} 5-95 %")
    _line(ax, t, med, run, quantity, color=color, label=f"{label} median")
    return lo, med, hi


#: Monte-Carlo figures: name -> title.
MC_FIGURES = {
    "mc_paths3d": "Monte Carlo: paths",
    "mc_error_envelope": "Monte Carlo: pose error envelopes",
    "mc_settling_hist": "Monte Carlo: settling times",
    "mc_torque_envelope": "Monte Carlo: control force envelopes",
}


def montecarlo_figures(res: dict[str, np.ndarray], cfg, max_paths: int = 100) -> dict:
    """Spaghetti of paths, error envelopes, settling-time histogram and torque envelopes.

    res: the arrays of :func:`auvjax.experiments.montecarlo.simulate_batch` (t, eta, tau, diverged,
    settle_time). Diverged members are left out of the envelopes. Returns name -> Figure.
    """
    eta_d = np.asarray(cfg.target.eta_d, float)
    r1 = float(cfg.regions.r1)
    ok = ~np.asarray(res["diverged"], bool)
    t = np.asarray(res["t"], float)
    eta = np.asarray(res["eta"], float)[ok]
    tau = np.asarray(res["tau"], float)[ok]
    n_all = int(ok.size)
    figs: dict[str, Any] = {}

    fig = Figure(figsize=(6.0, 5.4))
    ax = fig.add_subplot(projection="3d")
    shown = eta[:max_paths]
    for k, p in enumerate(shown):
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="C0", linewidth=0.5, alpha=0.5, gid=f"{k}:path")
    if len(shown):
        ax.scatter(shown[:, 0, 0], shown[:, 0, 1], shown[:, 0, 2], color="k", s=4, label="starts")
    _sphere_wire(ax, eta_d[:3], r1, color="r", label=f"target sphere r1 = {r1:g} m")
    pts = np.vstack([shown.reshape(-1, 3), eta_d[None, :3] + r1, eta_d[None, :3] - r1])
    _equal_3d(ax, pts)
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_zlabel("z (m, down)")
    ax.set_title(f"{MC_FIGURES['mc_paths3d']} ({len(shown)} of {n_all})")
    ax.legend(fontsize="small", loc="upper left")
    fig.tight_layout()
    figs["mc_paths3d"] = fig

    fig = Figure(figsize=(10.0, 3.6))
    axs = fig.subplots(1, 2)
    eb = eta - eta_d
    pos = np.linalg.norm(eb[..., :3], axis=-1)
    ang = np.max(np.abs(eb[..., 3:]), axis=-1)
    if len(eta):
        _band(axs[0], t, pos, "C0", "|p - p_d|", "position_error")
        _band(axs[1], t, ang, "C1", "max |angle error|", "angle_error")
    axs[0].axhline(cfg.settle.pos_tol, color="k", linestyle=":", linewidth=0.8, label="tolerance")
    axs[1].axhline(cfg.settle.ang_tol, color="k", linestyle=":", linewidth=0.8, label="tolerance")
    for a, ylabel in zip(axs, ("position error (m)", "angle error (rad)"), strict=True):
        a.set_yscale("log")
        _finish(fig, a, "", "time (s)", ylabel)
    fig.suptitle(f"{MC_FIGURES['mc_error_envelope']} ({len(eta)} rollouts)")
    fig.tight_layout()
    figs["mc_error_envelope"] = fig

    fig = Figure(figsize=FIGSIZE)
    ax = fig.subplots()
    ts = np.asarray(res["settle_time"], float)[ok]
    fin = ts[np.isfinite(ts)]
    if fin.size:
        ax.hist(fin, bins=40, color="C0", gid="batch:settle_hist")
    never = int(np.sum(~np.isfinite(ts)))
    ax.text(
        0.02,
        0.95,
        f"{fin.size} settled, {never} not settled by t = {t[-1]:g} s",
        transform=ax.transAxes,
        ha="left",
        va="top",
        fontsize="small",
    )
    _finish(fig, ax, MC_FIGURES["mc_settling_hist"], "settling time (s)", "rollouts", False)
    figs["mc_settling_hist"] = fig

    fig = Figure(figsize=(11.0, 5.6))
    axs = fig.subplots(2, 3, sharex=True)
    for j, a in enumerate(axs.ravel()):
        if len(tau):
            _band(a, t, tau[..., j], f"C{j}", FORCE_AXES[j], f"tau_{FORCE_AXES[j]}")
        a.set_title(FORCE_AXES[j])
        if j < 3:
            # the region force at the start dwarfs everything after it
            a.set_yscale("symlog", linthresh=100.0)
            a.set_ylabel("force (N, symlog)")
        else:
            a.set_ylabel("torque (N m)")
        a.grid(True, alpha=0.3)
        if j >= 3:
            a.set_xlabel("time (s)")
    fig.suptitle(f"{MC_FIGURES['mc_torque_envelope']}: median and 5-95 % band")
    fig.tight_layout()
    figs["mc_torque_envelope"] = fig
    return figs


def worst_members_figure(res: dict[str, np.ndarray], eta0: np.ndarray, cfg, worst: dict[str, Any]):
    """Why the worst members of a batch are worst: each member's settling time against its start
    distance with the worst ones ringed (left), and the position error of each worst member
    against the batch's median and 5-95 % band (right, log axis, the tolerance dotted).

    res: the arrays of :func:`auvjax.experiments.montecarlo.simulate_batch`; eta0: the starts
    (N, 6); worst: :func:`auvjax.experiments.montecarlo.worst_members`. Lines carry the gids
    ``"batch:settle"``, ``"<member>:worst_settle"`` and ``"<member>:position_error"``.
    """
    eta_d = np.asarray(cfg.target.eta_d, float)
    t = np.asarray(res["t"], float)
    ok = ~np.asarray(res["diverged"], bool)
    ts = np.asarray(res["settle_time"], float)
    dist = np.linalg.norm(np.asarray(eta0, float)[:, :3] - eta_d[:3], axis=1)
    fig = Figure(figsize=(11.0, 4.0))
    ax0, ax1 = fig.subplots(1, 2)
    settled = np.isfinite(ts) & ok
    ax0.plot(dist[settled], ts[settled], "o", ms=3, color="C0", gid="batch:settle", label="member")
    pos = np.linalg.norm(np.asarray(res["eta"], float)[..., :3] - eta_d[:3], axis=-1)
    if ok.any():
        _band(ax1, t, pos[ok], "0.5", "batch", "position_error")
    for j, i in enumerate(worst["indices"]):
        color = f"C{j + 1}"
        y = ts[i] if np.isfinite(ts[i]) else float(t[-1])
        ax0.plot(
            [dist[i]],
            [y],
            "o",
            ms=9,
            mfc="none",
            color=color,
            gid=f"{i}:worst_settle",
            label=f"member {i}" + ("" if np.isfinite(ts[i]) else " (not settled)"),
        )
        _line(ax1, t, pos[i], str(i), "position_error", color=color, label=f"member {i}")
    ax1.axhline(cfg.settle.pos_tol, color="k", linestyle=":", linewidth=0.8, label="tolerance")
    ax1.set_yscale("log")
    _finish(
        fig, ax0, "settling time against start distance", "start distance (m)", "settling time (s)"
    )
    _finish(fig, ax1, "position error of the worst members", "time (s)", "|p - p_d| (m)")
    return fig


#: Small multiples of paths: how many panels per row.
SMALL_MULTIPLE_COLUMNS = 4


def paths_small_multiples(runs: dict[str, dict[str, np.ndarray]], cfg, n: int = 8, title: str = ""):
    """One panel per start: the path from above (north-east) of every run from that start, the
    target sphere's outline, and each run's settling time in the panel's title.

    runs: label -> the arrays of :func:`auvjax.experiments.montecarlo.simulate_batch` (the same
    starts in the same order, e.g. the paper's and the tuned gains). The first ``n`` starts are
    drawn. Lines carry the gid ``"<label>:<member>:path_xy"``.
    """
    eta_d = np.asarray(cfg.target.eta_d, float)
    r1 = float(cfg.regions.r1)
    first = next(iter(runs.values()))
    n = min(int(n), np.asarray(first["eta"]).shape[0])
    cols = min(SMALL_MULTIPLE_COLUMNS, n)
    rows = -(-n // cols)
    fig = Figure(figsize=(2.9 * cols, 2.7 * rows + 0.5))
    axs = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for k, ax in enumerate(axs):
        if k >= n:
            ax.set_visible(False)
            continue
        times = []
        for i, (label, res) in enumerate(runs.items()):
            p = np.asarray(res["eta"], float)[k]
            color = f"C{i}"
            ax.plot(
                p[:, 0],
                p[:, 1],
                color=color,
                linewidth=1.0,
                gid=f"{label}:{k}:path_xy",
                label=label,
            )
            ts = float(np.asarray(res["settle_time"], float)[k])
            times.append(f"{label} {ts:.1f} s" if np.isfinite(ts) else f"{label} never")
        ax.plot(p[0, 0], p[0, 1], "ko", ms=3)
        _circle(ax, eta_d[0], eta_d[1], r1)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title("settled: " + ", ".join(times), fontsize="small")
        ax.tick_params(labelsize="x-small")
        ax.grid(True, alpha=0.3)
    axs[0].legend(fontsize="x-small", loc="best")
    fig.supxlabel("x (m, north)", fontsize="small")
    fig.supylabel("y (m, east)", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def sensing_figure(res: dict[str, Any]):
    """Figure of the sensing comparison: per method, pose error and control-force rate vs time."""
    fig = Figure(figsize=(11, 4))
    axes = fig.subplots(1, 2)
    for i, method in enumerate(res["methods"]):
        m = res["methods"][method]
        color = "0.4" if method == "exact" else f"C{i - 1}"
        lo, med, hi = np.percentile(m["pos_error"], [10, 50, 90], axis=0)
        axes[0].plot(m["t"], med, color=color, label=res["method_text"][method])
        axes[0].fill_between(m["t"], lo, hi, color=color, alpha=0.2)
        axes[1].plot(m["t"], m["tau"][:, 0], color=color, lw=0.8, label=res["method_text"][method])
    axes[0].set(
        yscale="log",
        xlabel="t, s",
        ylabel="|p - p_d|, m",
        title="position error (median, 10-90 % band)",
    )
    axes[1].set(xlabel="t, s", ylabel="surge force, N", title="surge force, first member")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def mismatch_figure(res: dict[str, Any]):
    """Figure of the mismatch study: success rate and final position error vs spread (%), one
    line per compensation mode run (none / integral / adaptive overlaid when there are several)."""
    lv = 100 * np.asarray(res["levels"])
    fig = Figure(figsize=(10, 3.8))
    ax = fig.subplots(1, 2)
    modes = res.get("modes") or {"none": res["results"]}
    several = len(modes) > 1
    for i, (mode, stats) in enumerate(modes.items()):
        color = f"C{i}"
        tag = f"{mode}: " if several else ""
        ax[0].plot(
            lv, [100 * s["success_rate"] for s in stats], "o-", color=color, label=f"{tag}success"
        )
        ax[0].plot(
            lv, [100 * s["settled_rate"] for s in stats], "s--", color=color, label=f"{tag}settled"
        )
        for q, style in (("p50", "o-"), ("p90", "s--")):
            ys = [s["final_position_error_m"][q] for s in stats]
            ax[1].plot(lv, ys, style, color=color, label=f"{tag}{q}")
    ax[0].set(xlabel="parameter spread, %", ylabel="rate, %", title="success and settling")
    ax[0].legend(fontsize="small")
    ax[1].set(xlabel="parameter spread, %", ylabel="m", title="final position error")
    if several:
        ax[1].set_yscale("log")
    ax[1].legend(fontsize="small")
    fig.tight_layout()
    return fig


#: Explorer figures: name -> title.
EXPLORER_FIGURES = {
    "explorer_rollout": "The rollout from the start",
    "explorer_batch": "The batch of random starts",
}
#: Resolution of the explorer's figures (dots per inch): each slider move redraws them.
EXPLORER_DPI = 72


def _circle(ax, center_a: float, center_b: float, radius: float, label: str | None = None):
    u = np.linspace(0.0, 2.0 * np.pi, 73)
    ax.plot(
        center_a + radius * np.cos(u),
        center_b + radius * np.sin(u),
        color="r",
        linewidth=0.8,
        label=label,
    )


def _plain_log_ticks(ax) -> None:
    """Major ticks only, labelled as plain numbers (no mathtext) on a log or symlog y axis."""
    ax.yaxis.set_minor_locator(ticker.NullLocator())
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(_plain_number))


def _plain_number(v: float, _pos=None) -> str:
    if v == 0 or 1e-2 <= abs(v) < 1e4:
        return f"{v:g}"
    mantissa, exponent = f"{v:.0e}".split("e")
    return f"{mantissa}e{int(exponent)}"


def explorer_figures(
    traj: dict[str, np.ndarray], res: dict[str, np.ndarray], cfg, numbers: dict
) -> dict[str, Any]:
    """The gain explorer's two figures (:data:`EXPLORER_FIGURES`), filled by
    :func:`update_explorer_figures`.

    ``explorer_rollout``: the rollout's path seen from above (north-east) and from the side
    (north-down), its position and angle errors, V(t) and the control forces.
    ``explorer_batch``: the batch's paths from above and each member's settling time against its
    start distance. traj: the rollout's arrays (t, eta, tau (T, 6), V); res: the batch's arrays
    (:func:`auvjax.experiments.montecarlo.simulate_batch`); numbers: the explorer's numbers
    (``rollout`` summary, ``batch`` statistics) for the titles. Every line carries a ``gid``
    (``"start:<quantity>"``, ``"<member>:path_xy"``, ``"batch:settle"``, ``"batch:not_settled"``).
    """
    eta_d = np.asarray(cfg.target.eta_d, float)
    r1 = float(cfg.regions.r1)
    empty = np.empty(0)
    figs: dict[str, Any] = {}

    fig = Figure(figsize=(12.0, 6.4), dpi=EXPLORER_DPI)
    # fixed margins instead of a layout engine, and plain tick labels on the log axes: both
    # would be computed again at every redraw, the costliest part of drawing these figures
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.08, top=0.9, wspace=0.28, hspace=0.42)
    axs = fig.subplots(2, 3)
    for ax, (j, name) in zip(axs[0, :2], ((1, "y (m, east)"), (2, "z (m, down)")), strict=True):
        q = f"path_x{'yz'[j - 1]}"
        _line(ax, empty, empty, "start", q, color="C0", label="path")
        ax.plot([], [], "ko", markersize=4, label="start", gid=f"start:{q}_start")
        ax.plot(eta_d[0], eta_d[j], "rx", markersize=6, label="target")
        _circle(ax, eta_d[0], eta_d[j], r1, label=f"r1 = {r1:g} m")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x (m, north)", ylabel=name)
    axs[0, 0].set_title("path from above")
    axs[0, 1].set_title("path from the side")
    axs[0, 1].invert_yaxis()  # NED: depth grows downwards
    axs[0, 0].legend(fontsize="small", loc="upper left")
    for j, axis in enumerate(("x", "y", "z")):
        _line(axs[0, 2], empty, empty, "start", f"e_{axis}", color=AXIS_COLORS[j], label=axis)
    for j, ang in enumerate(("roll", "pitch", "yaw")):
        _line(axs[1, 0], empty, empty, "start", f"e_{ang}", color=AXIS_COLORS[j], label=ang)
    _line(axs[1, 1], empty, empty, "start", "V", color="C0")
    axs[1, 1].set_yscale("log")
    _plain_log_ticks(axs[1, 1])
    for j in range(3):
        f_axis = FORCE_AXES[j]
        _line(axs[1, 2], empty, empty, "start", f"tau_{f_axis}", color=AXIS_COLORS[j], label=f_axis)
    axs[1, 2].set_yscale("symlog", linthresh=100.0)
    _plain_log_ticks(axs[1, 2])
    for ax, title, ylabel in (
        (axs[0, 2], "position error", "m"),
        (axs[1, 0], "angle error", "rad"),
        (axs[1, 1], "V", "J"),
        (axs[1, 2], "control force", "N (symlog)"),
    ):
        ax.set(title=title, xlabel="time (s)", ylabel=ylabel)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize="small", loc="upper right")
    for ax in axs.ravel():
        ax.grid(True, alpha=0.3)
    figs["explorer_rollout"] = fig

    fig = Figure(figsize=(11.0, 4.0), dpi=EXPLORER_DPI)
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.13, top=0.85, wspace=0.18)
    ax0, ax1 = fig.subplots(1, 2)
    for k in range(np.asarray(res["eta"]).shape[0]):
        ax0.plot([], [], color="C0", linewidth=0.5, alpha=0.5, gid=f"{k}:path_xy")
    ax0.plot([], [], "k.", markersize=3, label="starts", gid="batch:starts")
    _circle(ax0, eta_d[0], eta_d[1], r1, label=f"r1 = {r1:g} m")
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set(title="paths from above", xlabel="x (m, north)", ylabel="y (m, east)")
    ax0.legend(fontsize="small", loc="upper left")
    ax1.plot([], [], "o", markersize=3.5, color="C0", label="settled", gid="batch:settle")
    ax1.plot([], [], "x", markersize=4, color="C3", label="not settled", gid="batch:not_settled")
    ax1.set(
        title="settling time against start distance",
        xlabel="start distance (m)",
        ylabel="settling time (s)",
    )
    ax1.legend(fontsize="small", loc="upper left")
    for ax in (ax0, ax1):
        ax.grid(True, alpha=0.3)
    figs["explorer_batch"] = fig
    update_explorer_figures(figs, traj, res, cfg, numbers)
    return figs


def update_explorer_figures(
    figs: dict[str, Any],
    traj: dict[str, np.ndarray],
    res: dict[str, np.ndarray],
    cfg,
    numbers: dict,
) -> dict[str, Any]:
    """Put new data into figures made by :func:`explorer_figures` (same target, same batch size)
    and rescale their axes: what a slider move costs, without building figures again. Returns
    ``figs``."""
    eta_d = np.asarray(cfg.target.eta_d, float)
    t, eta, tau = np.asarray(traj["t"]), np.asarray(traj["eta"]), np.asarray(traj["tau"])
    v = np.asarray(traj["V"], float)
    r, b = numbers["rollout"], numbers["batch"]
    data = {
        "start:path_xy": (eta[:, 0], eta[:, 1]),
        "start:path_xz": (eta[:, 0], eta[:, 2]),
        "start:path_xy_start": (eta[:1, 0], eta[:1, 1]),
        "start:path_xz_start": (eta[:1, 0], eta[:1, 2]),
        # log axis: non-positive values (none in exact arithmetic) are left out, not clipped
        "start:V": (t, np.where(v > 0, v, np.nan)),
    }
    for j, name in enumerate(("x", "y", "z", "roll", "pitch", "yaw")):
        data[f"start:e_{name}"] = (t, eta[:, j] - eta_d[j])
    for j in range(3):
        data[f"start:tau_{FORCE_AXES[j]}"] = (t, tau[:, j])
    paths = np.asarray(res["eta"], float)
    ok = ~np.asarray(res["diverged"], bool)
    for k in range(paths.shape[0]):
        # a diverged member's frozen state is no path: its line is left empty
        data[f"{k}:path_xy"] = (paths[k, :, 0], paths[k, :, 1]) if ok[k] else ((), ())
    data["batch:starts"] = (paths[:, 0, 0], paths[:, 0, 1])
    dist = np.linalg.norm(paths[:, 0, :3] - eta_d[:3], axis=1)
    ts = np.asarray(res["settle_time"], float)
    settled = np.isfinite(ts) & ok
    data["batch:settle"] = (dist[settled], ts[settled])
    data["batch:not_settled"] = (dist[~settled], np.full(int((~settled).sum()), float(t[-1])))

    for fig in figs.values():
        for ax in fig.axes:
            for line in ax.lines:
                gid = line.get_gid()
                if gid in data:
                    line.set_data(*data[gid])
            ax.relim()
            ax.autoscale_view()
    axs = figs["explorer_rollout"].axes
    axs[4].set_title(f"V (non-increasing: {r['v_check']['non_increasing']})")
    settle = r["settling_time_s"]["pose"]
    figs["explorer_rollout"].suptitle(
        f"{EXPLORER_FIGURES['explorer_rollout']}: "
        f"{'not settled' if settle is None else f'settled at {settle:.1f} s'}, final error "
        f"{r['final_error']['position_norm_m']:.2g} m"
    )
    bx = figs["explorer_batch"].axes
    bx[1].lines[1].set_label(f"not settled by {float(t[-1]):g} s")
    bx[1].legend(fontsize="small", loc="upper left")
    st = {
        q: ("never" if not np.isfinite(v) else f"{v:.1f} s")
        for q, v in b["settling_time_s"].items()
    }
    figs["explorer_batch"].suptitle(
        f"{EXPLORER_FIGURES['explorer_batch']} ({b['n']}): success "
        f"{100 * b['success_rate']:.0f} %, settling p50 {st['p50']}, p90 {st['p90']}, "
        f"diverged {b['diverged']['count']}"
    )
    return figs


#: Basin figures: name -> title.
BASIN_FIGURES = {
    "basin_distances": "Critical distance per direction",
    "basin_bounds": "Where the basin is bounded: the critical start's offsets",
    "basin_section_xz": "x-z section at the target attitude, at rest",
}


def basin_figures(arrays: dict[str, np.ndarray], summary: dict[str, Any], n_dirs: int) -> dict:
    """Figures of ``auvjax basin`` (:func:`auvjax.experiments.basin.run`): the critical
    distances sorted (bracket, confirmation, settling throughout at the range's end), the
    critical starts' position offset against their largest attitude offset, and the x-z
    section coloured by settling time with the boundary from the section's rays. ``arrays``:
    the arrays of ``basin.npz``; ``summary``: that of ``basin.json``; ``n_dirs``: how many of
    the directions are the random ones (the rest are the section's rays)."""
    figs: dict[str, Any] = {}
    s_max = float(summary["settings"]["basin"]["distance_max"])
    lo, hi = np.asarray(arrays["lo"])[:n_dirs], np.asarray(arrays["hi"])[:n_dirs]
    s = np.asarray(arrays["s_star"])[:n_dirs]
    through = np.asarray(arrays["throughout"], bool)[:n_dirs]
    ok = np.asarray(arrays["confirmed"], bool)[:n_dirs]
    order = np.argsort(np.where(through, np.inf, s), kind="stable")
    fig = Figure(figsize=FIGSIZE)
    ax = fig.add_subplot()
    k = np.arange(n_dirs)
    fin = ~through[order]
    conf = ok[order]
    ax.vlines(k[fin], lo[order][fin], hi[order][fin], color="0.6", linewidth=3)
    ax.plot(
        k[fin & conf],
        s[order][fin & conf],
        "o",
        ms=3,
        color="C0",
        label="confirmed",
        gid="basin:confirmed",
    )
    ax.plot(
        k[fin & ~conf],
        s[order][fin & ~conf],
        "x",
        color="C3",
        label="unconfirmed",
        gid="basin:unconfirmed",
    )
    ax.plot(
        k[~fin],
        np.full((~fin).sum(), s_max),
        "^",
        ms=4,
        color="C2",
        label="settles throughout the range",
        gid="basin:throughout",
    )
    ax.axhline(s_max, color="0.5", linewidth=0.8, linestyle="--")
    _finish(
        fig,
        ax,
        BASIN_FIGURES["basin_distances"],
        "direction (sorted)",
        "critical distance s* (scaled, m)",
    )
    figs["basin_distances"] = fig

    u = np.asarray(arrays["directions"])[:n_dirs]
    scale = np.asarray(summary["settings"]["scale"], float)
    z = np.where(through, s_max, s)[:, None] * u * scale
    pos = np.linalg.norm(z[:, :3], axis=1)
    ang = np.max(np.abs(z[:, 3:6]), axis=1)
    pitch = np.abs(np.asarray(summary["settings"]["target"]["eta_d"], float)[4] + z[:, 4])
    fig = Figure(figsize=FIGSIZE)
    ax = fig.add_subplot()
    sc = ax.scatter(
        pos[~through],
        ang[~through],
        c=pitch[~through],
        s=14,
        cmap="viridis",
        vmin=0.0,
        vmax=np.pi / 2,
        label="critical start",
    )
    ax.scatter(
        pos[through],
        ang[through],
        marker="^",
        facecolors="none",
        edgecolors="C2",
        s=18,
        label="at the range's end (settles)",
    )
    fig.colorbar(sc, ax=ax, label="|pitch| at the start (rad)")
    _finish(
        fig,
        ax,
        BASIN_FIGURES["basin_bounds"],
        "position offset (m)",
        "largest attitude offset (rad)",
    )
    figs["basin_bounds"] = fig

    x, zz = np.asarray(arrays["section_x"]), np.asarray(arrays["section_z"])
    ts = np.asarray(arrays["section_settle_time"], float)
    fig = Figure(figsize=(5.4, 4.6))
    ax = fig.add_subplot()
    mesh = ax.pcolormesh(
        x, zz, np.where(np.isfinite(ts), ts, np.nan).T, shading="nearest", cmap="viridis"
    )
    mesh.cmap.set_bad("0.85")
    fig.colorbar(mesh, ax=ax, label="settling time (s); grey: does not settle")
    ru = np.asarray(arrays["directions"])[n_dirs:]
    if ru.size:
        rs = np.where(
            np.asarray(arrays["throughout"], bool)[n_dirs:],
            s_max,
            np.asarray(arrays["s_star"])[n_dirs:],
        )
        bx, bz = (
            np.append(rs * ru[:, 0], rs[0] * ru[0, 0]),
            np.append(rs * ru[:, 2], rs[0] * ru[0, 2]),
        )
        ax.plot(bx, bz, "r-", linewidth=1.2, label="boundary (section rays)", gid="basin:boundary")
    ax.set_aspect("equal")
    _finish(
        fig,
        ax,
        BASIN_FIGURES["basin_section_xz"],
        "x offset (m, north)",
        "z offset (m, down)",
        legend=bool(ru.size),
    )
    figs["basin_section_xz"] = fig
    return figs
