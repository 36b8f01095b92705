"""Figures of closed-loop runs (needs the ``plot`` extra: matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# Target and source stay visible where they overlap: the target a wide translucent band, the source a thin
# dashed line drawn on top of it (and the error has its own panel below).
TARGET_STYLE = {"color": "tab:blue", "lw": 2.4, "ls": "-", "alpha": 0.35, "zorder": 2}
SOURCE_STYLE = {"color": "tab:orange", "lw": 0.9, "ls": "--", "alpha": 0.95, "zorder": 3}
EXIT_STYLE = {"color": "red", "marker": "X", "ms": 8, "ls": "none", "zorder": 4}
EXIT_LABEL = "target leaves X"


def trajectory_figure(res, epsilon: float, names: tuple[str, ...]):
    """The outputs of both systems (the first runs), over time for 1-D outputs and in the plane for 2-D,
    a red X where a target run first leaves X, and the output error against epsilon in a panel below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(res.err.shape[1])
    fig, (ax, ex) = plt.subplots(2, 1, figsize=(7, 6.5), height_ratios=(2.2, 1))
    plane = res.y.shape[2] >= 2
    exits = res.target_exits if getattr(res, "target_exits", None) is not None else np.full(res.y.shape[0], -1)
    marked = False
    for i in range(res.y.shape[0]):
        y, yh = res.y[i], res.yh[i]
        first = i == 0
        if plane:
            ax.plot(y[:, 0], y[:, 1], label="target" if first else None, **TARGET_STYLE)
            ax.plot(yh[:, 0], yh[:, 1], label="source" if first else None, **SOURCE_STYLE)
        else:
            ax.plot(t, y[:, 0], label="target" if first else None, **TARGET_STYLE)
            ax.plot(t, yh[:, 0], label="source" if first else None, **SOURCE_STYLE)
        s = int(exits[i]) if i < len(exits) else -1
        if 0 <= s < y.shape[0] and np.all(np.isfinite(y[s])):
            px, py = (y[s, 0], y[s, 1]) if plane else (t[s], y[s, 0])
            ax.plot([px], [py], label=None if marked else EXIT_LABEL, gid=f"target-exit-{i}-{s}", **EXIT_STYLE)
            marked = True
        ex.plot(t, res.err[i], lw=0.7, alpha=0.6)
    if plane:
        ax.set_xlabel(names[0] if names else "y1")
        ax.set_ylabel(names[1] if len(names) > 1 else "y2")
    else:
        ax.set_xlabel("step")
        ax.set_ylabel(names[0] if names else "y")
    left = int((exits[: res.y.shape[0]] >= 0).sum())  # among the runs drawn
    ax.set_title(
        f"outputs, {res.y.shape[0]} runs, inputs: {res.mode}"
        + (f"; the target left X in {left} of them" if left else "")
    )
    ax.legend()
    ex.axhline(epsilon, color="red", ls="--", lw=1.0, label=f"epsilon = {epsilon:g}")
    top = np.nanmax(res.err) if np.any(np.isfinite(res.err)) else 0.0
    ex.set_ylim(0, max(epsilon * 1.2, float(top) * 1.05))
    ex.set_xlabel("step")
    ex.set_ylabel("||h(x) - hh(xh)||_inf")
    ex.legend(loc="upper right")
    fig.tight_layout()
    return fig


def figures(res, epsilon: float, out: Path, names: tuple[str, ...]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    t = np.arange(res.err.shape[1])
    fig = trajectory_figure(res, epsilon, names)
    p = out / "trajectories.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    # The error over time against epsilon, one line per run, and the maximum over all runs.
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i in range(res.err.shape[0]):
        ax.plot(t, res.err[i], lw=0.7, alpha=0.6)
    ax.plot(t, res.max_err_per_step, color="black", lw=1.2, label=f"max over {res.runs} runs")
    ax.axhline(epsilon, color="red", ls="--", label=f"epsilon = {epsilon:g}")
    ax.set_xlabel("step")
    ax.set_ylabel("||h(x) - hh(xh)||_inf")
    ax.set_ylim(0, max(epsilon * 1.2, float(np.nanmax(res.max_err_per_step)) * 1.05))
    ax.set_title("output error while the source stays in its domain")
    ax.legend()
    p = out / "error.png"
    fig.tight_layout()
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(p)
    return paths
