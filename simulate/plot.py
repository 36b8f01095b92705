"""Figures of closed-loop runs (needs the ``plot`` extra: matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def figures(res, epsilon: float, out: Path, names: tuple[str, ...]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    t = np.arange(res.err.shape[1])
    # Output trajectories of both systems (first runs): over time for 1-D outputs, in the plane for 2-D.
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i in range(res.y.shape[0]):
        y, yh = res.y[i], res.yh[i]
        if y.shape[1] >= 2:
            ax.plot(y[:, 0], y[:, 1], color="tab:blue", lw=0.8, alpha=0.7, label="target" if i == 0 else None)
            ax.plot(
                yh[:, 0], yh[:, 1], color="tab:orange", lw=0.8, ls="--", alpha=0.7, label="source" if i == 0 else None
            )
        else:
            ax.plot(t, y[:, 0], color="tab:blue", lw=0.8, alpha=0.7, label="target" if i == 0 else None)
            ax.plot(t, yh[:, 0], color="tab:orange", lw=0.8, ls="--", alpha=0.7, label="source" if i == 0 else None)
    if res.y.shape[2] >= 2:
        ax.set_xlabel(names[0] if names else "y1")
        ax.set_ylabel(names[1] if len(names) > 1 else "y2")
    else:
        ax.set_xlabel("step")
        ax.set_ylabel(names[0] if names else "y")
    ax.set_title(f"outputs, {res.y.shape[0]} runs, inputs: {res.mode}")
    ax.legend()
    p = out / "trajectories.png"
    fig.tight_layout()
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
