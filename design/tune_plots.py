"""Figures of a gain design (matplotlib, PNG): what a person looks at after `ragnar tune`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ragnar_jax.types import AXES


def _save(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return path


def heatmaps(poses, before: dict, after: dict, names, target, path) -> Path:
    """Overshoot per axis over the held-out poses (x-y position, colour), before and after."""
    fig = Figure(figsize=(13, 6.2), layout="constrained")
    axs = fig.subplots(2, 4, squeeze=False)
    for row, (m, name) in enumerate(((before, names[0]), (after, names[1]))):
        for a in range(4):
            ax = axs[row, a]
            sel = (m["axis"] == a) & (m["delay"] == 0)
            if not sel.any():
                ax.set_axis_off()
                continue
            p = poses[m["pose_index"][sel]]
            os = 100 * m["overshoot"][sel]
            lo, hi = 0.0, max(20.0, 2 * 100 * target[a])
            sc = ax.scatter(p[:, 0], p[:, 1], c=np.nan_to_num(os, nan=hi), cmap="viridis",
                            vmin=lo, vmax=hi, s=70, edgecolors="k", linewidths=0.4)
            div = ~np.isfinite(os)
            if div.any():
                ax.scatter(p[div, 0], p[div, 1], marker="x", c="red", s=80, label="diverged")
                ax.legend(loc="lower right", fontsize=7)
            ax.set_title(f"{name}\n{AXES[a]} step: OS {np.nanmin(os):.1f} to {np.nanmax(os):.1f} %",
                         fontsize=9)
            ax.set_xlabel("x (m)")
            ax.set_ylabel("y (m)")
            ax.set_aspect("equal")
            fig.colorbar(sc, ax=ax, label="overshoot (%)", shrink=0.8)
    fig.suptitle(f"Overshoot over the held-out workspace poses, no delay (target "
                 f"{100 * target[0]:.0f} %)")
    return _save(fig, path)


def histogram(before: dict, after: dict, names, target, path) -> Path:
    fig = Figure(figsize=(8, 4.2), layout="constrained")
    ax = fig.subplots()
    for m, name, color in ((before, names[0], "tab:red"), (after, names[1], "tab:blue")):
        os = 100 * m["overshoot"][np.isfinite(m["overshoot"])]
        nd = int(np.sum(m["diverged"]))
        ax.hist(np.clip(os, -5, 150), bins=60, alpha=0.6, color=color,
                label=f"{name} ({len(os)} runs, {nd} diverged)")
    ax.axvline(100 * target[0], color="k", ls="--", label="target")
    ax.set_xlabel("overshoot (%), clipped to [-5, 150]")
    ax.set_ylabel("scenarios")
    ax.set_title("Overshoot over every held-out scenario (poses x delays x axes)")
    ax.legend()
    return _save(fig, path)


def loss_curve(history, path) -> Path:
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.subplots()
    steps = np.arange(len(history))
    ax.semilogy(steps, [h["loss"] - min(0.0, min(x["loss"] for x in history)) + 1e-6
                        for h in history], label="loss (shifted > 0)")
    ax.semilogy(steps, [100 * h["worst"] for h in history], label="worst |OS - OS*| (pp)")
    ax.semilogy(steps, [100 * h["mean"] for h in history], label="mean |OS - OS*| (pp)")
    ax.set_xlabel("optimiser step")
    ax.set_title("Training loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return _save(fig, path)


def overshoot_vs_delay(before: dict, after: dict, names, target, path) -> Path:
    fig = Figure(figsize=(12, 3.6), layout="constrained")
    axs = fig.subplots(1, 4)
    for a in range(4):
        ax = axs[a]
        for m, name, color in ((before, names[0], "tab:red"), (after, names[1], "tab:blue")):
            sel = m["axis"] == a
            if not sel.any():
                continue
            delays = np.unique(m["delay"][sel])
            os = [100 * m["overshoot"][sel & (m["delay"] == d)] for d in delays]
            mid = [np.nanmedian(o) if np.isfinite(o).any() else np.nan for o in os]
            lo = [np.nanmin(o) if np.isfinite(o).any() else np.nan for o in os]
            hi = [np.nanmax(o) if np.isfinite(o).any() else np.nan for o in os]
            ax.fill_between(1e3 * delays, lo, hi, color=color, alpha=0.2)
            ax.plot(1e3 * delays, mid, "o-", color=color, label=name)
            nd = [int(np.sum(m["diverged"][sel & (m["delay"] == d)])) for d in delays]
            for d, k, y in zip(delays, nd, hi):
                if k:
                    ax.annotate(f"{k} div", (1e3 * d, np.nan_to_num(y, nan=0)), fontsize=7,
                                color=color)
        ax.axhline(100 * target[a], color="k", ls="--", lw=0.8)
        ax.set_title(f"{AXES[a]} step")
        ax.set_xlabel("measurement delay (ms)")
        ax.set_ylabel("overshoot (%): median, range")
        ax.set_ylim(bottom=-2)
    axs[0].legend(fontsize=8)
    return _save(fig, path)


def step_responses(t, runs, path) -> Path:
    """runs: list of (label, dz (R,), target) for the best and the worst scenarios."""
    fig = Figure(figsize=(8, 4.2), layout="constrained")
    ax = fig.subplots()
    for label, dz, target in runs:
        ax.plot(t, dz / abs(target), label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhspan(0.98, 1.02, color="k", alpha=0.08, label="2 % band")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("deflection / (w / kp)")
    ax.set_title("Step responses of the tuned gains at the best and the worst held-out scenario")
    ax.legend(fontsize=8)
    return _save(fig, path)
