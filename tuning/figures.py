"""The tuning's figures: its curves against iterations, budget and wall time, the before/after
bars of the held-out figures of merit, and the worst-case searches' curves."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


def _figure(**kw):
    # matplotlib is imported when a figure is drawn, not with the package: a tuning run's
    # start does not wait for it
    from matplotlib.figure import Figure

    return Figure(**kw)


def curve_figure(history: Sequence[Mapping], baselines: Sequence = ()):
    """Tuning curves: train and held-out cost vs iteration (left); held-out cost vs training
    rollouts spent (middle) and vs wall time from the start, compilation included (right), for
    the gradient run and each baseline."""
    fig = _figure(figsize=(16, 4))
    ax1, ax2, ax3 = fig.subplots(1, 3)
    tr = [(h["iteration"], h["train_cost"]) for h in history if h.get("train_cost") is not None]
    ho = [(h["iteration"], h["heldout_cost"]) for h in history if h.get("heldout_cost") is not None]
    if tr:
        ax1.plot(*zip(*tr, strict=True), ".-", lw=1, ms=3, label="train (its batch)")
    ax1.plot(*zip(*ho, strict=True), "o-", ms=4, label="held-out")
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("cost")
    ax1.set_yscale("log")
    ax1.set_title("gradient tuning")
    ax1.legend()
    for ax, key, xlabel, title in (
        (ax2, "rollouts", "training rollouts spent", "held-out cost vs budget"),
        (ax3, "wall_s", "wall time, s (compilation included)", "held-out cost vs wall time"),
    ):
        hr = [(h[key], h["heldout_cost"]) for h in history if h.get("heldout_cost") is not None]
        ax.plot(*zip(*hr, strict=True), "o-", ms=3, label="gradient")
        for b in baselines:
            pts = [
                (h[key], h["heldout_cost"]) for h in b.history if h.get("heldout_cost") is not None
            ]
            ax.plot(*zip(*pts, strict=True), "s-", ms=3, label=f"{b.method} (gradient-free)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("held-out cost")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.legend()
    fig.tight_layout()
    return fig


def before_after_figure(rows: Mapping[str, Mapping], title: str = "held-out set"):
    """Grouped bars of the held-out figures of merit, one group per metric, one bar per row."""
    keys = [
        ("cost", "cost"),
        ("settle_p50_s", "settle p50 [s]"),
        ("settle_p90_s", "settle p90 [s]"),
        ("peak_force_N", "peak force [N]"),
        ("peak_moment_Nm", "peak moment [N m]"),
        ("success_rate", "success rate"),
    ]
    fig = _figure(figsize=(2.2 * len(keys) + 1, 3.4))
    axes = fig.subplots(1, len(keys))
    names = list(rows)
    colors = [f"C{i}" for i in range(len(names))]
    for ax, (key, label) in zip(axes, keys, strict=True):
        vals = [rows[n].get(key) for n in names]
        ys = [np.nan if v is None else v for v in vals]
        ax.bar(range(len(names)), ys, color=colors)
        ax.set_xlim(-0.6, len(names) - 0.4)
        if all(v is None for v in vals):
            ax.set_ylim(0, 1)
            ax.set_yticks([])
        else:
            ax.set_ylim(bottom=0)
        for i, v in enumerate(vals):
            if v is None:
                ax.text(
                    i,
                    0.02,
                    "n/a",
                    ha="center",
                    va="bottom",
                    fontsize=8,
                    rotation=90,
                    transform=ax.get_xaxis_transform(),
                )
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(label, fontsize=9)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def worst_figure(curves: dict, objective: str, title: str = ""):
    """Worst objective found against rollouts spent, one line per method (``curves``: name ->
    [[rollouts, worst], ...], or name -> list of such curves, one per seed)."""
    fig = _figure(figsize=(6.4, 3.8))
    ax = fig.subplots()
    for i, (name, cs) in enumerate(curves.items()):
        runs = cs if cs and isinstance(cs[0][0], (list, tuple)) else [cs]
        for j, c in enumerate(runs):
            x, y = zip(*c, strict=True)
            ax.plot(
                x,
                y,
                color=f"C{i}",
                lw=1.2,
                alpha=0.85,
                ls=("-", "--", ":", "-.")[j % 4],
                label=name if j == 0 else None,
                gid=f"{name}:{j}",
            )
    ax.set_xlabel("rollouts spent")
    ax.set_ylabel(f"worst {objective} found")
    ax.set_title(title or f"worst-case search: {objective}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def rare_figure(estimate: Mapping, brute_values=None, title: str = ""):
    """The failure probability's ladder: ``P(robustness <= b)`` against ``b`` at each subset
    level's threshold (``p0^j``) and at 0 (the estimate, with its 95 % interval), beside the
    empirical distribution of plain Monte Carlo's robustness where it was run."""
    fig = _figure(figsize=(7, 4.5))
    ax = fig.subplots()
    p, ladder = 1.0, []
    for row in estimate["levels"]:
        p *= row["p"] if row["threshold"] <= 0 else estimate["p0"]
        ladder.append((row["threshold"], p))
    if brute_values is not None and len(brute_values):
        v = np.sort(np.asarray(brute_values, float))
        ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", lw=1, label="plain Monte Carlo")
    b, q = zip(*ladder, strict=True)
    ax.plot(b, q, "o-", ms=4, label="subset simulation (level thresholds)")
    lo, hi = estimate["interval"]
    if estimate["probability"] > 0:
        prob = estimate["probability"]
        ax.errorbar([0.0], [prob], yerr=[[prob - lo], [hi - prob]], fmt="s", capsize=4, color="C3")
    ax.axvline(0.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("robustness threshold b, m (below 0: the requirement fails)")
    ax.set_ylabel("P(robustness <= b)")
    ax.set_title(title or "failure probability")
    ax.legend()
    fig.tight_layout()
    return fig
