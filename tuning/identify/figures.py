"""Figures of an identification: logged against simulated pose per log, the residuals, the
parameters with their intervals, and an excitation plan."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from auvjax.vehicle import AXES, FORCE_AXES

UNITS = ("m", "m", "m", "rad", "rad", "rad")


def pose_figure(t: np.ndarray, logged: np.ndarray, simulated: np.ndarray, title: str):
    """Six panels: each pose component logged (dots) against simulated (line); ``logged``,
    ``simulated`` (n, 6) at times ``t`` (n,) (NaN breaks a line between segments)."""
    fig = Figure(figsize=(11, 7))
    axes = fig.subplots(3, 2, sharex=True)
    for i, ax in enumerate(axes.T.ravel()):
        ax.plot(t, logged[:, i], ".", ms=1.5, color="0.55", label="logged")
        ax.plot(t, simulated[:, i], "-", lw=1.0, color="C0", label="simulated")
        ax.set_ylabel(f"{AXES[i]} [{UNITS[i]}]")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def residual_figure(t_list, residual_list, names, std: np.ndarray):
    """Residuals (logged - simulated) of every log per pose component, with +-2 noise std."""
    fig = Figure(figsize=(11, 7))
    axes = fig.subplots(3, 2, sharex=True)
    for i, ax in enumerate(axes.T.ravel()):
        for k, (t, r) in enumerate(zip(t_list, residual_list, strict=True)):
            ax.plot(t, r[:, i], lw=0.6, color=f"C{k % 10}", label=names[k] if i == 0 else None)
        for s in (-2 * std[i], 2 * std[i]):
            ax.axhline(s, color="k", lw=0.7, ls="--")
        ax.set_ylabel(f"{AXES[i]} residual [{UNITS[i]}]")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(
        "residuals; dashed: +-2 x the logged noise (identify.position_std, attitude_std)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def parameter_figure(entries: list[dict], truth: dict | None = None):
    """Each parameter's fit over its start with a 95 % interval (+-1.96 standard errors), the
    equation-error baseline and the truth where given; undetermined ones in red."""
    n = len(entries)
    fig = Figure(figsize=(8, 0.32 * n + 1.5))
    ax = fig.subplots()
    y = np.arange(n)[::-1]
    for k, e in enumerate(entries):
        ref = abs(e["start"]) if e["start"] else 1.0
        v = e["value"] / ref
        half = 1.96 * (e["se"] if e["se"] is not None else np.inf) / ref
        color = "C0" if e["determined"] else "C3"
        ax.errorbar(v, y[k], xerr=min(half, 10.0), fmt="o", color=color, ms=4, capsize=2)
        if "equation_error" in e:
            ax.plot(e["equation_error"] / ref, y[k], "x", color="C1", ms=5)
        if truth is not None and e["name"] in truth:
            ax.plot(truth[e["name"]] / ref, y[k], "|", color="k", ms=10, mew=2)
    ax.set_yticks(y, [e["name"] for e in entries], fontsize=7)
    ax.axvline(1.0, color="0.6", lw=0.8)
    ax.set_xlabel("value / start (o: fit with 95 % interval, x: equation error, |: truth)")
    ax.set_xlim(0.0, 3.0)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return fig


def plan_figure(t: np.ndarray, inputs: np.ndarray, names=FORCE_AXES):
    """An excitation plan: every run's inputs (R, n, m) against time."""
    m = inputs.shape[2]
    fig = Figure(figsize=(10, 1.3 * m + 1))
    axes = fig.subplots(m, 1, sharex=True)
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        for r in range(inputs.shape[0]):
            ax.plot(t, inputs[r, :, i], lw=0.7, color=f"C{r % 10}")
        ax.set_ylabel(str(names[i]) if i < len(names) else f"f_{i + 1}", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    return fig
