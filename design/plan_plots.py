"""Plots of `ragnar plan`: the path over the singularity regions, and the cycle against time
(speed, acceleration, torque with its limit, tracking error, contact force).

The regions are drawn on the vertical plane through the pick and the place, where the path
runs, so every pose of a straight transfer is shown at its own x, y and phi.
`plan_path_figure` and `plan_cycle_figure` return `matplotlib.figure.Figure`s (no pyplot, no
backend switch); `path_figure` and `time_figure` save them as PNGs and return the paths.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from ragnar_jax import plan as pl, regions, trajectory as tr
from ragnar_jax.params import arm_torque_limit

from .plots import save_png

# one compile per sample count instead of some thirty op-by-op ones
_evaluate = jax.jit(tr.evaluate)

COLOURS = {regions.POSITIVE: "#cfe8cf", regions.NEGATIVE: "#cfdcf2",
           regions.NEAR_SINGULAR: "#f2b8b8", regions.UNREACHABLE: "#dddddd"}
PATH_SAMPLES = 400
SECTION_SHAPE = (51, 61)  # (nz, nu) cells of the section


def path_figure(params, plan: pl.Plan, path) -> Path:
    """`plan_path_figure` saved as a PNG at `path`."""
    return save_png(plan_path_figure(params, plan), path, dpi=110)


class Section(NamedTuple):
    """The regions on the vertical plane through the pick and the place: u runs along pick ->
    place in the x-y plane (0 at the pick), across the whole workspace box."""

    u: np.ndarray  # (nu,) m along the plane, 0 at the pick
    z: np.ndarray  # (nz,) m
    xy: np.ndarray  # (nu, 2) m: x and y of each u
    phi: np.ndarray  # (nu,) rad: the pick's phi to the place's, linear in u between them
    label: np.ndarray  # (nz, nu) POSITIVE, NEGATIVE, NEAR_SINGULAR or UNREACHABLE
    signed_parallel: np.ndarray  # (nz, nu)
    origin: np.ndarray  # (2,) m: x and y of the pick
    direction: np.ndarray  # (2,) unit: pick -> place in x-y (x when they share x and y)
    path_u: np.ndarray  # (n,) the path samples' u
    off_plane: float  # m: the largest horizontal distance of a path sample from the plane


def _box_span(origin, direction, lo, hi):
    """The interval of u over which origin + u direction stays in the box's x-y rectangle."""
    ends = []
    for k in range(2):
        if abs(direction[k]) > 1e-12:
            ends.append(sorted(((lo[k] - origin[k]) / direction[k],
                                (hi[k] - origin[k]) / direction[k])))
    return max(e[0] for e in ends), min(e[1] for e in ends)


def path_section(params, plan: pl.Plan, poses, shape=SECTION_SHAPE) -> Section:
    """The regions on the vertical plane through the plan's pick and place (`Section`), at
    the y (and phi) the path has there; `poses` (n, 4) are the path's samples."""
    names = plan.phase_names
    w = np.asarray(plan.motion.waypoints, dtype=float)
    pick, place = w[names.index("contact")], w[names.index("release")]
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    origin, run = pick[:2], place[:2] - pick[:2]
    length = float(np.linalg.norm(run))
    direction = run / length if length > 1e-3 else np.array([1.0, 0.0])
    u0, u1 = _box_span(origin, direction, lo, hi)
    u = np.linspace(u0, u1, shape[1])
    z = np.linspace(lo[2], hi[2], shape[0])
    xy = origin + u[:, None] * direction
    frac = np.clip(u / length, 0.0, 1.0) if length > 1e-3 else np.zeros_like(u)
    phi = pick[3] + frac * (place[3] - pick[3])
    gu, gz = np.meshgrid(np.arange(len(u)), z)
    grid = np.stack([xy[gu, 0], xy[gu, 1], gz, phi[gu]], -1).reshape(-1, 4)
    r = regions.chunked_regions(params, grid, regions.check_margins(plan.margins))
    rel = np.asarray(poses, dtype=float)[:, :2] - origin
    path_u = rel @ direction
    off = np.abs(rel @ np.array([-direction[1], direction[0]]))
    return Section(u, z, xy, phi, r.label.reshape(gu.shape), r.signed_parallel.reshape(gu.shape),
                   origin, direction, path_u, float(off.max()))


def plan_path_figure(params, plan: pl.Plan, shape=SECTION_SHAPE) -> Figure:
    """Left: the path over the regions of the vertical plane through its pick and place, at
    the y (and phi) the path has there; the path's own poses under the margins are marked.
    Right: the path seen from above in the workspace box, with the plane's trace."""
    w = np.asarray(plan.motion.waypoints)
    ref = _evaluate(plan.motion, np.linspace(0, float(plan.duration), PATH_SAMPLES))
    pose = np.asarray(ref.pose)
    sec = path_section(params, plan, pose, shape)
    own = regions.chunked_regions(params, pose, regions.check_margins(plan.margins))
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    names = plan.phase_names
    pick, place = w[names.index("contact")], w[names.index("release")]
    bad = ~np.isin(own.label, (regions.POSITIVE, regions.NEGATIVE))

    fig = Figure(figsize=(12, 5.8), layout="constrained")
    side, top = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.25, 1]})
    img = np.zeros(sec.label.shape + (3,))
    for lab, col in COLOURS.items():
        img[sec.label == lab] = to_rgb(col)
    du = 0.5 * (sec.u[1] - sec.u[0])
    dz = 0.5 * (sec.z[1] - sec.z[0])
    side.imshow(img, origin="lower", extent=(sec.u[0] - du, sec.u[-1] + du, sec.z[0] - dz,
                                             sec.z[-1] + dz), aspect="auto",
                interpolation="nearest")
    # signed_parallel is 0 where unreachable: masked there, the level 0 is the singular surface
    reach = np.ma.masked_where(sec.label == regions.UNREACHABLE, sec.signed_parallel)
    singular = bool(reach.count()) and reach.min() < 0 < reach.max()
    if singular:
        side.contour(sec.u, sec.z, reach, levels=[0.0], colors="#a00000", linewidths=1.0)
    pick_u, place_u = ((p[:2] - sec.origin) @ sec.direction for p in (pick, place))
    side.plot(sec.path_u, pose[:, 2], "k-", lw=1.5, zorder=3, gid="path")
    side.plot(pick_u, pick[2], "o", color="#2a7", ms=7, zorder=4)
    side.plot(place_u, place[2], "s", color="#c60", ms=7, zorder=4)
    top.plot(pose[:, 0], pose[:, 1], "k-", lw=1.5, zorder=3)
    top.plot(pick[0], pick[1], "o", color="#2a7", ms=7, zorder=4)
    top.plot(place[0], place[1], "s", color="#c60", ms=7, zorder=4)
    if bad.any():
        side.plot(sec.path_u[bad], pose[bad, 2], ".", color="#c00", ms=6, zorder=5)
        top.plot(pose[bad, 0], pose[bad, 1], ".", color="#c00", ms=6, zorder=5)
    side.set_xlim(sec.u[0] - du, sec.u[-1] + du)
    side.set_ylim(lo[2], hi[2])
    d = sec.direction
    side.set_xlabel(f"u: distance from the pick towards the place in x-y (m), "
                    f"direction ({d[0]:.2f}, {d[1]:.2f})")
    side.set_ylabel("z (m)")
    k = 1 if abs(d[1]) >= abs(d[0]) else 0
    side.secondary_xaxis("top", functions=(lambda v: sec.origin[k] + v * d[k],
                                           lambda c: (c - sec.origin[k]) / d[k])
                         ).set_xlabel(f"{'xy'[k]} on the plane (m)")
    where = (f"y = {sec.xy[0, 1]:.3f} to {sec.xy[-1, 1]:.3f} m" if np.ptp(sec.xy[:, 1]) > 1e-4
             else f"y = {sec.xy[0, 1]:.3f} m")
    phis = (f"phi {sec.phi.min():.2f} to {sec.phi.max():.2f} rad" if np.ptp(sec.phi) > 1e-4
            else f"phi {sec.phi[0]:.2f} rad")
    side.set_title(f"regions on the vertical plane through the pick and the place\n({where}, "
                   f"{phis}; the path leaves the plane by at most {1e3 * sec.off_plane:.1f} mm)",
                   fontsize=9)

    top.add_patch(Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False, ec="0.3",
                            lw=1.0, zorder=1))
    top.plot(sec.xy[[0, -1], 0], sec.xy[[0, -1], 1], color="#a00000", lw=1.2, ls=":", zorder=2)
    pad = 0.05 * max(hi[0] - lo[0], hi[1] - lo[1])
    top.set_xlim(lo[0] - pad, hi[0] + pad)
    top.set_ylim(lo[1] - pad, hi[1] + pad)
    top.set_aspect("equal")
    top.grid(alpha=0.3)
    top.set_xlabel("x (m)")
    top.set_ylabel("y (m)")
    top.set_title("seen from above: the workspace box and the plane of the left panel",
                  fontsize=9)

    handles = [Line2D([], [], color="k", lw=1.5, label="path"),
               Line2D([], [], marker="o", color="#2a7", ls="none", label="pick"),
               Line2D([], [], marker="s", color="#c60", ls="none", label="place"),
               Line2D([], [], color="#a00000", lw=1.2, ls=":", label="the plane (from above)"),
               Line2D([], [], color="0.3", lw=1.0, label="workspace box")]
    if singular:
        handles.append(Line2D([], [], color="#a00000", lw=1.0,
                              label="det J_a = 0 (parallel singular)"))
    if bad.any():
        handles.append(Line2D([], [], marker=".", color="#c00", ls="none", ms=8,
                              label=f"path under the margins at its own pose ({int(bad.sum())} "
                                    f"of {len(bad)} samples)"))
    handles += [Patch(color=COLOURS[k], label=t) for k, t in (
        (regions.POSITIVE, "det J_a > 0, clear of the margins"),
        (regions.NEGATIVE, "det J_a < 0, clear of the margins"),
        (regions.NEAR_SINGULAR, f"under the margins (serial {plan.margins.serial:g}, "
                                f"parallel {plan.margins.parallel:g})"),
        (regions.UNREACHABLE, "unreachable")) if np.any(sec.label == k)]
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=8, frameon=False)
    reach = "reachable" if bool(np.all(own.reachable)) else "NOT reachable everywhere"
    fig.suptitle(f"pick-and-place path over the singularity regions: at its own poses {reach}, "
                 f"least serial measure {float(np.min(own.serial)):.3f}, least parallel "
                 f"{float(np.min(own.parallel)):.3f}", fontsize=10)
    return fig


def time_figure(params, plan: pl.Plan, outcome, spec, path, per_pair: int) -> Path:
    """`plan_cycle_figure` saved as a PNG at `path`."""
    return save_png(plan_cycle_figure(params, plan, outcome, spec, per_pair), path, dpi=100)


def plan_cycle_figure(params, plan: pl.Plan, outcome, spec, per_pair: int) -> Figure:
    """The spec's own pair (the first per_pair scenarios of the outcome) against time: outcome
    t (R,) s, tau (B, R, 4) N m, pose and reference (B, R, 4), force (B, R) N."""
    t = np.asarray(outcome.t)
    dt = t[1] - t[0]
    ref = _evaluate(plan.motion, t)
    speed = np.linalg.norm(np.asarray(ref.velocity)[:, :3], axis=1)
    acc = np.linalg.norm(np.asarray(ref.acceleration)[:, :3], axis=1)
    fig = Figure(figsize=(7.5, 9.0), layout="constrained")
    axes = fig.subplots(5, 1, sharex=True)
    axes[0].plot(t, speed, "k")
    axes[0].set_ylabel("speed (m/s)")
    axes[1].plot(t, acc, "k")
    axes[1].set_ylabel("accel. (m/s^2)")
    limit = float(arm_torque_limit(params))
    tau = np.asarray(outcome.tau[:per_pair])
    err = np.linalg.norm(np.asarray(outcome.pose - outcome.reference)[:per_pair, :, :3], axis=-1)
    force = np.asarray(outcome.force[:per_pair])
    for k in range(per_pair):
        axes[2].plot(t, np.max(np.abs(tau[k]), axis=1), lw=0.6, alpha=0.6)
        axes[3].plot(t, 1e3 * err[k], lw=0.6, alpha=0.6)
        axes[4].plot(t, force[k], lw=0.6, alpha=0.6)
    axes[2].axhline(limit, color="r", ls="--", lw=1, label=f"limit {limit:.1f} N m")
    axes[2].set_ylabel("max |tau| (N m)")
    axes[2].legend(fontsize=7, loc="upper right")
    axes[3].set_ylabel("tracking err. (mm)")
    axes[4].axhline(spec.force_limit_n, color="r", ls="--", lw=1,
                    label=f"limit {spec.force_limit_n:g} N")
    axes[4].set_ylabel("contact force (N)")
    axes[4].legend(fontsize=7, loc="upper right")
    axes[4].set_xlabel("t (s)")
    axes[4].set_xlim(t[0], t[-1])
    starts = np.asarray(plan.phase_starts)
    for ax in axes:
        ax.grid(alpha=0.3)
        for s in starts[1:-1]:
            ax.axvline(s, color="#999", lw=0.4)
    axes[0].set_ylim(0, 1.35 * max(float(speed.max()), 1e-6))  # room for the phase names
    for k, name in enumerate(plan.phase_names):
        if starts[k + 1] > starts[k] + 2 * dt:
            axes[0].text(0.5 * (starts[k] + starts[k + 1]), axes[0].get_ylim()[1] * 0.97, name,
                         fontsize=6, ha="center", va="top")
    axes[0].set_title(f"the spec's cycle ({float(plan.duration):.3f} s), every held-out delay x "
                      f"payload, quantised", fontsize=9)
    return fig
