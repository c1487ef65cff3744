"""Plots of `ragnar plan`: the path over the singularity regions, and the cycle against time
(speed, acceleration, torque with its limit, tracking error, contact force)."""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ragnar_jax import plan as pl, regions, trajectory as tr  # noqa: E402
from ragnar_jax.params import arm_torque_limit  # noqa: E402

# one compile per sample count instead of some thirty op-by-op ones
_evaluate = jax.jit(tr.evaluate)


def path_figure(params, plan: pl.Plan, path) -> Path:
    """The path's x-z projection over the region map at the path's mean y and phi: the two
    singularity-free regions, the band under the margins, the unreachable corners."""
    w = np.asarray(plan.motion.waypoints)
    y, phi = float(np.mean(w[:, 1])), float(np.mean(w[:, 3]))
    rm = regions.region_map(params, y=y, phi=phi, margins=plan.margins)
    fig, ax = plt.subplots(figsize=(6.4, 4.6), layout="constrained")
    colours = {regions.POSITIVE: "#cfe8cf", regions.NEGATIVE: "#cfdcf2",
               regions.NEAR_SINGULAR: "#f2b8b8", regions.UNREACHABLE: "#dddddd"}
    img = np.zeros(rm.label.shape + (3,))
    for lab, col in colours.items():
        img[rm.label == lab] = matplotlib.colors.to_rgb(col)
    ax.imshow(img, origin="lower", extent=(rm.x[0], rm.x[-1], rm.z[0], rm.z[-1]), aspect="auto")
    ax.contour(rm.x, rm.z, rm.signed_parallel, levels=[0.0], colors="#a00000", linewidths=1.0)
    ref = _evaluate(plan.motion, np.linspace(0, float(plan.duration), 400))
    ax.plot(ref.pose[:, 0], ref.pose[:, 2], "k-", lw=1.5, label="path (x-z projection)")
    names = plan.phase_names
    ax.plot(*w[names.index("contact"), [0, 2]], "o", color="#2a7", label="pick")
    ax.plot(*w[names.index("release"), [0, 2]], "s", color="#c60", label="place")
    handles = [matplotlib.patches.Patch(color=colours[k], label=t) for k, t in
               ((regions.POSITIVE, "det J_a > 0"), (regions.NEGATIVE, "det J_a < 0"),
                (regions.NEAR_SINGULAR, f"under the margins (serial {plan.margins.serial}, "
                                        f"parallel {plan.margins.parallel})"),
                (regions.UNREACHABLE, "unreachable"))]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=7, loc="lower right")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"pick-and-place path over the regions at y = {y:.3f} m, phi = {phi:.2f} rad",
                 fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def time_figure(params, plan: pl.Plan, outcome, spec, path, per_pair: int) -> Path:
    """The spec's own pair (the first per_pair scenarios of the outcome) against time."""
    t = np.asarray(outcome.t)
    dt = t[1] - t[0]
    ref = _evaluate(plan.motion, t)
    speed = np.linalg.norm(ref.velocity[:, :3], axis=1)
    acc = np.linalg.norm(ref.acceleration[:, :3], axis=1)
    fig, axes = plt.subplots(5, 1, figsize=(7.5, 9.0), sharex=True, layout="constrained")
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
    axes[2].legend(fontsize=7)
    axes[3].set_ylabel("tracking err. (mm)")
    axes[4].axhline(spec.force_limit_n, color="r", ls="--", lw=1,
                    label=f"limit {spec.force_limit_n:g} N")
    axes[4].set_ylabel("contact force (N)")
    axes[4].legend(fontsize=7)
    axes[4].set_xlabel("t (s)")
    starts = np.asarray(plan.phase_starts)
    for ax in axes:
        for s in starts[1:-1]:
            ax.axvline(s, color="#999", lw=0.4)
    for k, name in enumerate(plan.phase_names):
        if starts[k + 1] > starts[k] + 2 * dt:
            axes[0].text(0.5 * (starts[k] + starts[k + 1]), axes[0].get_ylim()[1] * 0.92, name,
                         fontsize=6, ha="center")
    axes[0].set_title(f"the spec's cycle ({float(plan.duration):.3f} s), every held-out delay x "
                      f"payload, quantised", fontsize=9)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)
