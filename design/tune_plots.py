"""Figures of a gain design (matplotlib, PNG): what a person looks at after `ragnar tune`.

Each `*_figure` function returns a `matplotlib.figure.Figure` (no pyplot, no backend switch);
the function of the same name without the suffix saves it as a PNG and returns the path.
Metric dicts are those of `design.tune` (overshoot, diverged, axis, delay, pose_index per
scenario); overshoot is a fraction, NaN where the run diverged.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ragnar_jax.types import AXES

from .plots import finite_range, save_png

BEFORE, AFTER = "tab:red", "tab:blue"
# diverging about the target; values beyond the scale get the darkest ends and an arrow
OVERSHOOT_CMAP = matplotlib.colormaps["coolwarm"].with_extremes(over="#67001f", under="#053061")


def _save(fig: Figure, path) -> Path:
    return save_png(fig, path, dpi=110, bbox_inches="tight")


def _finite(v) -> np.ndarray:
    v = np.asarray(v, dtype=float).ravel()
    return v[np.isfinite(v)]


NICE_PP = sorted(m * 10.0**e for e in range(5) for m in (1, 1.5, 2, 3, 5))


def _half_width(target_pct: float, *rows) -> float:
    """Half-width (pp) of a colour or y scale centred on the target: the first row with a
    finite value sets it (the tuned gains, so that their spread shows), at least 1 pp, rounded
    up to 1, 1.5, 2, 3 or 5 times a power of ten."""
    for row in rows:
        v = _finite(row)
        if v.size:
            need = 1.05 * float(np.max(np.abs(v - target_pct)))
            return next((h for h in NICE_PP if h >= need), math.ceil(need))
    return 5.0


def _extend(values, lo: float, hi: float) -> str:
    v = _finite(values)
    below, above = bool(np.any(v < lo)), bool(np.any(v > hi))
    return {(False, False): "neither", (True, False): "min", (False, True): "max"}.get(
        (below, above), "both")


def heatmaps(poses, before: dict, after: dict, names, target, path) -> Path:
    """`heatmaps_figure` saved as a PNG at `path`."""
    return _save(heatmaps_figure(poses, before, after, names, target), path)


def heatmaps_figure(poses, before: dict, after: dict, names, target) -> Figure:
    """Overshoot per axis over the held-out poses (x-y position, colour), before (top row) and
    after (bottom row), at the smallest held-out delay. One colour scale per axis, centred on
    its target and as wide as the tuned spread; values beyond it take the end colours (the
    colour bar's arrows); diverged runs are crosses."""
    poses = np.asarray(poses, dtype=float)
    target = np.asarray(target, dtype=float)
    rows = ((before, names[0]), (after, names[1]))
    delay = min(float(np.min(m["delay"])) for m, _ in rows)
    fig = Figure(figsize=(14, 7.6), layout="constrained")
    axs = fig.subplots(2, 4, squeeze=False, sharex=True, sharey=True)
    pad = 0.02
    for a in range(4):
        sels = [(m["axis"] == a) & np.isclose(m["delay"], delay) for m, _ in rows]
        if not any(sel.any() for sel in sels):
            _not_tuned(axs[:, a], a)
            continue
        values = [100 * np.asarray(m["overshoot"], float)[s] for (m, _), s in zip(rows, sels)]
        t = 100 * float(target[a])
        h = _half_width(t, values[1], values[0])
        norm = Normalize(vmin=t - h, vmax=t + h)
        sc = None
        for row, ((m, name), sel, os) in enumerate(zip(rows, sels, values)):
            ax = axs[row, a]
            if not sel.any():
                ax.set_title(f"{name}\n{AXES[a]} step: no scenario", fontsize=9)
                continue
            ax.set_title(f"{name}\n{AXES[a]} step: {_os_text(os)}{_diverged_text(m, sel)}",
                         fontsize=9)
            p = poses[np.asarray(m["pose_index"])[sel]]
            ok = np.isfinite(os)
            sc = ax.scatter(p[ok, 0], p[ok, 1], c=os[ok], cmap=OVERSHOOT_CMAP, norm=norm, s=60,
                            edgecolors="k", linewidths=0.4, zorder=2)
            ax.scatter(p[~ok, 0], p[~ok, 1], marker="x", c="k", s=36, linewidths=1.2, zorder=3)
        for ax in axs[:, a]:
            ax.set_aspect("equal")
            ax.grid(alpha=0.3)
        axs[1, a].set_xlabel("x (m)")
        if sc is not None:
            cb = fig.colorbar(sc, ax=axs[:, a], location="bottom", shrink=0.9, aspect=30,
                              extend=_extend(np.concatenate(values), t - h, t + h))
            cb.set_label(f"overshoot (%), target {t:g} %")
            cb.ax.axvline(t, color="k", lw=1.2)  # the target on the scale
    for ax in axs[:, 0]:
        ax.set_ylabel("y (m)")
    lo, hi = poses[:, :2].min(0) - pad, poses[:, :2].max(0) + pad
    axs[0, 0].set_xlim(lo[0], hi[0])
    axs[0, 0].set_ylim(lo[1], hi[1])
    fig.legend(handles=[Line2D([], [], marker="x", color="k", ls="none", mew=1.2,
                               label="diverged (no overshoot)")],
               loc="outside upper right", fontsize=8, frameon=False)
    fig.suptitle(f"Overshoot over the held-out workspace poses at a measurement delay of "
                 f"{1e3 * delay:g} ms (targets {_targets(target)})")
    return fig


def _not_tuned(axes, a: int) -> None:
    """Switch off the panels of an axis that has no held-out scenario, saying so."""
    for ax in axes:
        ax.set_axis_off()
    axes[0].set_title(f"{AXES[a]} step: no held-out scenario", fontsize=9)


def _os_text(os) -> str:
    text = finite_range(os)
    return f"OS {text}" if _finite(os).size else f"OS: {text}"


def _diverged_text(m: dict, sel) -> str:
    n, k = int(np.sum(sel)), int(np.sum(np.asarray(m["diverged"])[sel]))
    return f", {k} of {n} diverged" if k else f" over {n} pose{'s' if n != 1 else ''}"


def _targets(target) -> str:
    pct = 100 * np.asarray(target, dtype=float)
    if np.allclose(pct, pct[0]):
        return f"{pct[0]:g} %"
    return ", ".join(f"{ax} {v:g} %" for ax, v in zip(AXES, pct))


def histogram(before: dict, after: dict, names, target, path) -> Path:
    """`histogram_figure` saved as a PNG at `path`."""
    return _save(histogram_figure(before, after, names, target), path)


def histogram_figure(before: dict, after: dict, names, target) -> Figure:
    """Overshoot of every held-out scenario: the whole range (left; a log count when the bins
    are tall) and a zoom on the target (right), with the number of runs outside the zoom."""
    t = 100 * float(np.asarray(target, dtype=float)[0])
    sets = ((before, names[0], BEFORE), (after, names[1], AFTER))
    h = _half_width(t, 100 * after["overshoot"], 100 * before["overshoot"])
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    whole, zoom = fig.subplots(1, 2)
    every = 100 * np.concatenate([_finite(m["overshoot"]) for m, _, _ in sets])
    lo = max(-100.0, min(-5.0, 5 * math.floor(every.min() / 5))) if every.size else -5.0
    hi = 150.0
    outside, tallest = [], 0
    for m, name, color in sets:
        os = 100 * _finite(m["overshoot"])
        nd = int(np.sum(m["diverged"]))
        counts, _, _ = whole.hist(np.clip(os, lo, hi), bins=np.linspace(lo, hi, 63), alpha=0.6,
                                  color=color,
                                  label=f"{name}: {len(m['overshoot'])} runs, {nd} diverged")
        tallest = max(tallest, int(np.max(counts, initial=0)))
        inside = (os >= t - h) & (os <= t + h)
        zoom.hist(os[inside], bins=np.linspace(t - h, t + h, 41), alpha=0.6, color=color)
        outside.append(f"{name} {int(np.sum(~inside))}")
    for ax in (whole, zoom):
        ax.axvline(t, color="k", ls="--", lw=1, label=f"target {t:g} %" if ax is whole else None)
        ax.set_ylabel("scenarios")
        ax.grid(alpha=0.3)
    if tallest >= 50:  # a log count shows the few far-off runs beside the many on target
        whole.set_yscale("log")
    whole.set_xlabel(f"overshoot (%), values beyond [{lo:g}, {hi:g}] in the end bins")
    whole.set_title("every held-out scenario (poses x delays x axes)", fontsize=10)
    zoom.set_xlabel("overshoot (%)")
    zoom.set_title(f"zoom on the target ± {h:g} pp; finite runs outside it: "
                   f"{', '.join(outside)}", fontsize=9)
    fig.legend(*whole.get_legend_handles_labels(), loc="outside lower center", ncol=3,
               fontsize=8, frameon=False)
    return fig


def loss_curve(history, path) -> Path:
    """`loss_curve_figure` saved as a PNG at `path`."""
    return _save(loss_curve_figure(history), path)


def loss_curve_figure(history) -> Figure:
    """The training loss (shifted to stay positive) and the worst and mean overshoot error
    (percentage points) per optimiser step, on a log scale."""
    fig = Figure(figsize=(8, 4), layout="constrained")
    ax = fig.subplots()
    steps = np.arange(len(history))
    shift = min(0.0, min(h["loss"] for h in history)) if history else 0.0
    ax.semilogy(steps, [h["loss"] - shift + 1e-6 for h in history], label="loss (shifted > 0)")
    ax.semilogy(steps, [100 * h["worst"] for h in history], label="worst |OS - OS*| (pp)")
    ax.semilogy(steps, [100 * h["mean"] for h in history], label="mean |OS - OS*| (pp)")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("loss; |OS - OS*| (pp)")
    ax.set_title("Training loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    return fig


def overshoot_vs_delay(before: dict, after: dict, names, target, path) -> Path:
    """`overshoot_vs_delay_figure` saved as a PNG at `path`."""
    return _save(overshoot_vs_delay_figure(before, after, names, target), path)


def _per_delay(m: dict, a: int):
    """(delays (s), median, min, max (%), diverged count) of axis a, per held-out delay."""
    sel = m["axis"] == a
    delays = np.unique(m["delay"][sel])
    stats, nd = [], []
    for d in delays:
        at = sel & (m["delay"] == d)
        os = 100 * _finite(m["overshoot"][at])
        stats.append((np.median(os), os.min(), os.max()) if os.size else (np.nan,) * 3)
        nd.append(int(np.sum(m["diverged"][at])))
    mid, lo, hi = (np.array(v) for v in zip(*stats)) if stats else (np.zeros(0),) * 3
    return delays, mid, lo, hi, nd


def overshoot_vs_delay_figure(before: dict, after: dict, names, target) -> Figure:
    """Per axis: median and range of the overshoot against the measurement delay, before and
    after. The y scale shows the tuned spread about the target; a median beyond it is an
    arrow at the edge with its value; the number of diverged runs is written at the bottom."""
    target = np.asarray(target, dtype=float)
    fig = Figure(figsize=(13, 4.2), layout="constrained")
    axs = fig.subplots(1, 4)
    sets = ((before, names[0], BEFORE), (after, names[1], AFTER))
    for a, ax in enumerate(axs):
        t = 100 * float(target[a])
        per = [_per_delay(m, a) for m, _, _ in sets]
        if not any(len(p[0]) for p in per):
            _not_tuned([ax], a)
            continue
        h = 1.5 * _half_width(t, *(np.concatenate(p[2:4]) for p in per[::-1]))
        bottom, top = t - h, t + h
        xs = np.concatenate([p[0] for p in per]) if per else np.zeros(0)
        for row, ((m, name, color), (delays, mid, lo, hi, nd)) in enumerate(zip(sets, per)):
            ms = 1e3 * delays
            ax.fill_between(ms, lo, hi, color=color, alpha=0.2, lw=0)
            ax.plot(ms, mid, "o-", color=color, label=f"{name}: median, range")
            for x, y in zip(ms, mid):
                if np.isfinite(y) and not bottom <= y <= top:
                    edge = top if y > top else bottom
                    ax.plot(x, edge, "^" if y > top else "v", color=color, ms=8, clip_on=False)
                    ax.annotate(f"{y:.0f} %", (x, edge), xytext=(4, -10 if y > top else 4),
                                textcoords="offset points", fontsize=7, color=color)
            for x, k in zip(ms, nd):
                if k:
                    ax.text(x, 0.03 + 0.07 * row, f"{k} div", transform=ax.get_xaxis_transform(),
                            ha="center", fontsize=7, color=color)
        ax.axhline(t, color="k", ls="--", lw=0.8)
        ax.set_ylim(bottom, top)
        if xs.size:
            span = max(1.0, 1e3 * float(np.ptp(xs)))
            ax.set_xlim(1e3 * xs.min() - 0.08 * span, 1e3 * xs.max() + 0.08 * span)
        ax.set_title(f"{AXES[a]} step (target {t:g} %)")
        ax.set_xlabel("measurement delay (ms)")
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("overshoot (%)")
    shown = {}
    for ax in axs:  # an axis without scenarios has no lines: take them where they are
        for h, label in zip(*ax.get_legend_handles_labels()):
            shown.setdefault(label, h)
    handles, labels = list(shown.values()), list(shown)
    handles.append(Line2D([], [], marker="^", color="0.3", ls="none"))
    labels.append("median beyond the scale (value written)")
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=8, frameon=False)
    return fig


def step_responses(t, runs, path) -> Path:
    """`step_responses_figure` saved as a PNG at `path`."""
    return _save(step_responses_figure(t, runs), path)


def step_responses_figure(t, runs) -> Figure:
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
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return fig
