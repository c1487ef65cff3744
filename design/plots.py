"""Figures of the test journals and the workspace map (PNG, matplotlib without pyplot).

Each figure is built by a `*_figure` function that returns a `matplotlib.figure.Figure` (shown
in a notebook as it is); the path-taking functions beside them save it as a PNG with
`save_png`. Nothing here touches a GUI backend or pyplot's global state. Lengths are shown in
mm and angles in mrad.
"""

from __future__ import annotations

import functools
import io
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import NullFormatter

from ragnar_jax.io import write_atomic
from ragnar_jax.types import AXES

LABELS = ("x", "y", "z", "φ")
UNITS = ("mm", "mm", "mm", "mrad")
SCALE = 1e3  # m -> mm and rad -> mrad
AXIS_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
DIVERGED = "crimson"
RC = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 8.5,
      "xtick.labelsize": 9, "ytick.labelsize": 9, "axes.grid": True, "grid.alpha": 0.3}


def styled(build):
    """Build the figure under the journals' style (RC), leaving the caller's rcParams as they
    were."""

    @functools.wraps(build)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(RC):
            return build(*args, **kwargs)

    return wrapper


def _figure(width, height, layout="constrained"):
    return Figure(figsize=(width, height), dpi=100, layout=layout)


def save_png(fig: Figure, path, **savefig_kw) -> Path:
    """Render `fig` to PNG in memory and write it atomically (a temporary file beside `path`,
    renamed over it): an interrupted save leaves the previous file, never half a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", **savefig_kw)
    write_atomic(path, buf.getvalue())
    return path


def finite_range(values, unit: str = "%", fmt: str = ".1f") -> str:
    """'lo to hi unit' over the finite values only, or 'no finite value' (never a NaN)."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        return "no finite value"

    def num(x):  # no "-0.0" for a value that rounds to zero
        text = f"{x:{fmt}}"
        return text.lstrip("-") if float(text) == 0 else text

    return f"{num(v.min())} to {num(v.max())} {unit}"


def alive_mask(t, run: dict):
    """Samples up to the divergence (the state is frozen after it); all if it never diverged."""
    t_div = run.get("t_diverged_s")
    return np.ones_like(t, bool) if not run["diverged"] or t_div is None else t <= t_div + 1e-12


def _status_text(run: dict) -> str:
    if run["diverged"]:
        return f"DIVERGED: {run['status']} at t = {run['t_diverged_s']:.3f} s"
    return "stable"


def _pct(v):
    return "n/a" if v is None else f"{100 * v + 0.0:.1f} %".replace("-0.0 %", "0.0 %")


def _run_line(run: dict) -> str:
    if run["diverged"]:
        return _status_text(run)
    parts = []
    for a, lab in zip(AXES, LABELS):
        e = run["axes"][a]
        if e["wrench"]:
            ts = e.get("settling_time_s")
            parts.append(f"{lab}: overshoot {_pct(e.get('overshoot'))}, "
                         + ("not settled" if ts is None else f"settling {ts:.2f} s"))
    parts.append(f"peak torque {100 * run['peak_torque_ratio']:.0f} % of limit")
    return ";  ".join(parts)


def _mark_divergence(ax, t, y, alive, run):
    if not run["diverged"]:
        return
    k = np.flatnonzero(alive)
    if len(k):
        ax.plot(t[k[-1]], y[k[-1]], "x", color=DIVERGED, ms=9, mew=2, zorder=5)
    ax.axvline(run["t_diverged_s"], color=DIVERGED, lw=1, ls=":")


def _wrench_text(w) -> str:
    names = ("Fx", "Fy", "Fz", "Mφ")
    units = ("N", "N", "N", "N m")
    parts = [f"{n} = {v:+g} {u}" for n, v, u in zip(names, w, units) if v]
    return ", ".join(parts) if parts else "no load"


def run_figure(journal: dict, k: int, path: Path) -> Path:
    """`journal_run_figure` saved as a PNG at `path`."""
    return save_png(journal_run_figure(journal, k), path)


@styled
def journal_run_figure(journal: dict, k: int) -> Figure:
    """The report's three plots of run k (position, error, |error|), one row per axis."""
    run, trace = journal["runs"][k], journal["traces"][k]
    t = np.asarray(trace["t"])
    pose = np.asarray(trace["pose"])
    start = np.asarray(run["start_pose"])
    alive = alive_mask(t, run)
    err = start[None, :] - pose  # reference held at the start pose
    fig = _figure(13, 9.5, layout=None)  # a fixed layout: constrained layout costs seconds here
    axs = fig.subplots(4, 3, sharex=True)
    fig.subplots_adjust(left=0.065, right=0.99, top=0.86, bottom=0.06, wspace=0.26, hspace=0.1)
    for a in range(4):
        colour = AXIS_COLOURS[a]
        e = run["axes"][AXES[a]]
        target = e["target"]
        # position
        ax = axs[a, 0]
        ax.plot(t[alive], SCALE * pose[alive, a], color=colour, lw=1.4)
        ax.axhline(SCALE * start[a], color="0.4", lw=0.8, ls="--", label="reference")
        if target:
            ax.axhline(SCALE * (start[a] + target), color="k", lw=0.8, ls=":",
                       label="reference + w/kp")
        _mark_divergence(ax, t, SCALE * pose[:, a], alive, run)
        ax.set_ylabel(f"{LABELS[a]} ({UNITS[a]})")
        # error
        ax = axs[a, 1]
        ax.plot(t[alive], SCALE * err[alive, a], color=colour, lw=1.4)
        if target:
            ax.axhline(-SCALE * target, color="k", lw=0.8, ls=":", label="static error −w/kp")
            ax.axhspan(-SCALE * target * 0.98, -SCALE * target * 1.02, color="0.5", alpha=0.25,
                       label="2 % band")
        else:
            ax.axhline(0.0, color="0.4", lw=0.8, ls="--")
        _mark_divergence(ax, t, SCALE * err[:, a], alive, run)
        ax.set_ylabel(f"e{LABELS[a]} ({UNITS[a]})")
        # |error|, log scale
        ax = axs[a, 2]
        mag = np.abs(SCALE * err[:, a])
        good = alive & (mag > 0)
        if good.any():
            ax.semilogy(t[good], mag[good], color=colour, lw=1.4)
            ax.yaxis.set_minor_formatter(NullFormatter())
        if target:
            ax.axhline(SCALE * abs(target), color="k", lw=0.8, ls=":", label="|w/kp|")
        _mark_divergence(ax, t, mag, good, run)
        ax.set_ylabel(f"|e{LABELS[a]}| ({UNITS[a]})")
        if a == 0:
            axs[a, 0].set_title("position")
            axs[a, 1].set_title("error e = reference − pose")
            axs[a, 2].set_title("|error| (log scale)")
        for ax in axs[a]:
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", framealpha=0.8)
    for ax in axs[-1]:
        ax.set_xlabel("time (s)")
        ax.set_xlim(t[0], t[-1])
    delay = run["measurement_delay_ms"]
    head = f"{journal['title']} — {run['name']}"
    sub = (f"{_wrench_text(run['wrench'])} from t = 0;  kp = {_tuple(run['kp'])}, "
           f"ζ = {run['zeta'][0]:g} ({run['damping_law']} law)\nstart {_tuple(run['start_pose'])};"
           f"  measurement delay {delay:g} ms;  {_settings_text(journal)}")
    fig.suptitle(f"{head}\n{sub}\n{_run_line(run)}", fontsize=10,
                 color=DIVERGED if run["diverged"] else "k")
    return fig


def _tuple(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


def _settings_text(journal: dict) -> str:
    s = journal["settings"]
    return (f"RK4 dt {1e3 * s['dt']:g} ms, control {1e3 * s['control_period']:g} ms"
            f"{', quantised' if s['quantise'] else ''}")


def _normalised(run: dict, trace: dict, a: int):
    """(t, y, unit) of axis a: deflection over w/kp when the axis is loaded, else mm / mrad."""
    t = np.asarray(trace["t"])
    dz = np.asarray(trace["pose"])[:, a] - run["start_pose"][a]
    target = run["axes"][AXES[a]]["target"]
    if target:
        return t, dz / target, None
    return t, SCALE * dz, UNITS[a]


def _clip_limits(ax, ys, lo=-0.3, hi=1.8):
    """Limits that show the designed response; diverged traces leave the frame, marked."""
    finite = np.concatenate([y[np.isfinite(y)] for y in ys]) if ys else np.zeros(1)
    top = min(max(hi, float(finite.max()) * 1.05 if finite.size else hi), 3.0)
    bottom = max(min(lo, float(finite.min()) * 1.05 if finite.size else lo), -1.5)
    ax.set_ylim(bottom, top)


def _early_window(journal: dict):
    """A zoom window (s) when runs diverge early in the horizon (else None)."""
    t_end = float(np.asarray(journal["traces"][0]["t"])[-1])
    early = [r["t_diverged_s"] for r in journal["runs"]
             if r["diverged"] and r["t_diverged_s"] is not None and r["t_diverged_s"] < 0.2 * t_end]
    return None if not early else min(t_end, max(0.1, 1.6 * max(early)))


def _comparison_panel(ax, journal: dict, a: int, cmap, legend: bool) -> bool:
    """Overlay the runs on axis a; False when no run loads that axis and it is not shown."""
    n = journal["journal"]
    runs, traces = journal["runs"], journal["traces"]
    loaded_any = any(r["axes"][AXES[a]]["wrench"] for r in runs)
    if n == 9:
        own_target = next(r for r in runs if r["name"] == "all axes")["axes"][AXES[a]]["target"]
    ys, marks = [], []
    for k, (run, trace) in enumerate(zip(runs, traces)):
        t, y, unit = _normalised(run, trace, a)
        if n == 9:
            loaded = run["axes"][AXES[a]]["wrench"] != 0
            if run["name"] == "all axes":
                style = dict(color="k", lw=1.6, ls="--", label="all four axes loaded")
            elif loaded:
                style = dict(color=AXIS_COLOURS[a], lw=2.0, label=f"{LABELS[a]} loaded alone")
            else:
                # cross-talk, in units of this axis's own static deflection under its own test
                # load, the target of this axis in the all-axes run
                y = (np.asarray(trace["pose"])[:, a] - run["start_pose"][a]) / own_target
                src = AXES.index(run["name"].split()[0])
                style = dict(color=AXIS_COLOURS[src], lw=1.0, alpha=0.8,
                             label=f"{LABELS[src]} step (cross-talk)")
        else:
            if unit is not None and loaded_any:
                continue
            style = dict(color=cmap[k], lw=1.6, label=_legend(run, None))
        alive = alive_mask(t, run)
        ax.plot(t[alive], y[alive], **style)
        kk = np.flatnonzero(alive)
        if run["diverged"] and len(kk):
            marks.append((t[kk[-1]], y[kk[-1]]))
        ys.append(y[alive])
    if not loaded_any and n == 9:
        return False
    if loaded_any:
        ax.axhline(1.0, color="0.3", lw=0.8, ls=":")
        ax.axhspan(0.98, 1.02, color="0.5", alpha=0.25, lw=0)
        _clip_limits(ax, ys)
        ax.set_ylabel(f"Δ{LABELS[a]} / (w/kp)")
        ax.set_title(f"{LABELS[a]} axis")
        if n != 9 and legend:
            lines = [f"{r['name']}: {_pct(r['axes'][AXES[a]].get('overshoot'))}"
                     for r in runs if not r["diverged"] and r["axes"][AXES[a]]["wrench"]]
            if lines:
                ax.text(0.98, 0.04, "overshoot\n" + "\n".join(lines), transform=ax.transAxes,
                        ha="right", va="bottom", fontsize=8.5,
                        bbox=dict(boxstyle="round", fc="w", ec="0.7", alpha=0.9))
    else:
        ax.set_ylabel(f"Δ{LABELS[a]} ({UNITS[a]})")
        ax.set_title(f"{LABELS[a]} (not loaded)")
        finite = np.concatenate(ys)
        finite = finite[np.isfinite(finite)]
        if finite.size:
            lim = min(max(abs(finite.min()), abs(finite.max()), 1.0) * 1.1, 500.0)
            ax.set_ylim(-lim, lim)
    ax.axhline(0.0, color="0.3", lw=0.6)
    lo, hi = ax.get_ylim()
    for tm, ym in marks:  # where each diverged run left off, pinned to the frame if outside
        ax.plot(tm, np.clip(ym, lo + 0.02 * (hi - lo), hi - 0.02 * (hi - lo)), "x",
                color=DIVERGED, ms=9, mew=2, zorder=5)
    if legend and n == 9:
        ax.legend(loc="lower right", framealpha=0.85)
    return True


def comparison_figure(journal: dict, path: Path) -> Path:
    """`journal_comparison_figure` saved as a PNG at `path`."""
    return save_png(journal_comparison_figure(journal), path)


@styled
def journal_comparison_figure(journal: dict) -> Figure:
    """The runs of a journal overlaid: per axis, deflection / (w/kp) over time (an axis no run
    loads shows its own deflection). When runs diverge early, a second row zooms on the start."""
    runs, traces = journal["runs"], journal["traces"]
    t = np.asarray(traces[0]["t"])
    window = _early_window(journal)
    cmap = _run_colours(len(runs))
    if window is None:
        fig = _figure(12, 7.5)
        rows = [fig.subplots(2, 2, sharex=True).ravel()]
    else:
        fig = _figure(17, 8.2)
        grid = fig.subplots(2, 4)
        rows = [grid[0], grid[1]]
    for r, axs in enumerate(rows):
        for a, ax in enumerate(axs):
            shown = _comparison_panel(ax, journal, a, cmap, legend=(r == 0))
            if r == 1:
                ax.set_xlim(t[0], window)
                ax.set_title(ax.get_title() + f", first {window:.2g} s")
            else:
                ax.set_xlim(t[0], t[-1])
            if not shown:
                ax.set_visible(False)
    for ax in (rows[-1] if window is not None else rows[0][2:]):
        ax.set_xlabel("time (s)")
    if journal["journal"] != 9:
        handles, labels = rows[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 3),
                   framealpha=0.9, fontsize=9)
    fig.suptitle(f"{journal['title']} — {_comparison_caption(journal)}\n"
                 f"claim of the report: {journal['claim']};  {_settings_text(journal)}",
                 fontsize=10.5)
    return fig


def _run_colours(n):
    cmap = matplotlib.colormaps["viridis"]
    return [cmap(v) for v in np.linspace(0.0, 0.85, max(n, 2))]


def _legend(run: dict, a) -> str:
    if run["diverged"]:
        return f"{run['name']}: {run['status']} at {run['t_diverged_s']:.3g} s"
    if a is None:
        return f"{run['name']}: stable" if run["axes"] else run["name"]
    return f"{run['name']}: overshoot {_pct(run['axes'][AXES[a]].get('overshoot'))}"


def _comparison_caption(journal: dict) -> str:
    n = journal["journal"]
    r0 = journal["runs"][0]
    if n == 9:
        return ("each axis loaded alone (0.2 N / N m, +x −y −z +φ) against all four at once, "
                "and the cross-talk of the other single-axis steps")
    if n == 10:
        return ("all-axes step (+x −y −z +φ), kp (12, 8, 4, 4) against (6, 4, 2, 2), ζ 0.8;\n"
                "load 0.2 as the report, and 0.1 with half kp (same static deflection)")
    if n == 11:
        return (f"1 N on +x −y −z, kp {tuple(r0['kp'])}, start {tuple(r0['start_pose'])}, "
                "measurement delay 0–80 ms")
    return "all-axes 0.2 step at three start poses, kp (12, 8, 4, 4), ζ 0.8"


def journal_figures(journal: dict, folder: Path) -> list[Path]:
    """Every run's figure and the comparison of one journal; returns the paths."""
    files = []
    for k, run in enumerate(journal["runs"]):
        slug = "".join(c if c.isalnum() else "_" for c in run["name"]).strip("_")
        while "__" in slug:
            slug = slug.replace("__", "_")
        files.append(run_figure(journal, k, folder / f"run_{k + 1}_{slug}.png"))
    files.append(comparison_figure(journal, folder / "comparison.png"))
    return files


def overshoot_heatmap(hm: dict, path: Path) -> Path:
    """`overshoot_heatmap_figure` saved as a PNG at `path`."""
    return save_png(overshoot_heatmap_figure(hm), path)


@styled
def overshoot_heatmap_figure(hm: dict) -> Figure:
    """Overshoot per axis-step over an x-y grid of start poses; diverged and unreachable cells
    are drawn as such, not as colours."""
    xs, ys = SCALE * np.asarray(hm["x"]), SCALE * np.asarray(hm["y"])
    over = 100 * np.asarray(hm["overshoot"], dtype=float)
    div = np.asarray(hm["diverged"], dtype=bool)
    reach = np.asarray(hm["reachable"], dtype=bool)
    dx = xs[1] - xs[0] if len(xs) > 1 else 10.0
    dy = ys[1] - ys[0] if len(ys) > 1 else 10.0
    ex = [xs[0] - dx / 2, xs[-1] + dx / 2, ys[0] - dy / 2, ys[-1] + dy / 2]
    fig = _figure(11.5, 9.5)
    axs = fig.subplots(2, 2).ravel()
    cmap = matplotlib.colormaps["magma_r"].with_extremes(bad=(0.93, 0.93, 0.93))
    for a, ax in enumerate(axs):
        img = np.ma.masked_invalid(over[a])
        finite = over[a][np.isfinite(over[a])]
        vmax = max(5.0, float(np.ceil(finite.max() / 5) * 5)) if finite.size else 5.0
        im = ax.imshow(img, origin="lower", extent=ex, cmap=cmap, vmin=0.0, vmax=vmax,
                       aspect="equal", interpolation="nearest")
        cb = fig.colorbar(im, ax=ax, shrink=0.85)
        cb.set_label("overshoot (%)")
        iy, ix = np.nonzero(div[a])
        ax.plot(xs[ix], ys[iy], "x", color=DIVERGED, ms=10, mew=2.2, ls="none")
        iy, ix = np.nonzero(~reach)
        ax.plot(xs[ix], ys[iy], ".", color="0.6", ms=4, ls="none")
        if len(xs) <= 13:
            for j in range(len(ys)):
                for i in range(len(xs)):
                    v = over[a, j, i]
                    if np.isfinite(v):
                        ax.text(xs[i], ys[j], f"{int(round(v))}", ha="center", va="center", fontsize=7,
                                color="w" if v > 0.6 * vmax else "k")
        n_ok = int(np.isfinite(over[a]).sum())
        n_div = int(div[a].sum())
        ax.set_title(f"{LABELS[a]} step: overshoot {finite_range(finite)} over {n_ok} poses"
                     + (f", {n_div} diverged" if n_div else ""),
                     color=DIVERGED if n_div else "k")
        ax.set_xlabel("start x (mm)")
        ax.set_ylabel("start y (mm)")
        ax.grid(False)
    handles = [Patch(color=(0.93, 0.93, 0.93), label="not reachable (with singularity margins)"),
               Line2D([], [], marker="x", color=DIVERGED, ls="none", mew=2, label="diverged")]
    fig.legend(handles=handles, loc="lower center", ncol=2, frameon=False)
    s = hm["settings"]
    fig.suptitle(
        f"Workspace map: overshoot of a 0.2 N / N m step per axis (+x −y −z +φ), report gains "
        f"kp {tuple(hm['kp'])}, ζ {hm['zeta']:g}\nstart z = {SCALE * hm['z']:.0f} mm, "
        f"φ = {hm['phi']:g} rad;  {s['duration']:g} s, RK4 dt {1e3 * s['dt']:g} ms, "
        f"control {1e3 * s['control_period']:g} ms", fontsize=10.5)
    fig.get_layout_engine().set(rect=(0, 0.04, 1, 0.96))
    return fig
