"""Draw the Ragnar 3T1R in 3D (the report's `draw_ragnar_rotated`) and animate a journal run.

`robot_geometry` computes every drawn primitive from the kinematics (nothing is placed by
eye), `draw_robot` puts them on a 3D axes, `robot_figure` returns the whole robot and a zoom
as a Figure (`draw_robot_file` saves it), `animate_run` writes a GIF of a run. Matplotlib is
used through `Figure` objects only (no pyplot, no GUI backend); files are written atomically.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ragnar_jax.io import write_atomic
from ragnar_jax.types import AXES

from .plots import AXIS_COLOURS, LABELS, alive_mask, save_png

ROD_SPACING = 0.05  # m between the two rods of a distal pair (drawing only)
MOTOR_RADIUS = 0.032  # m (drawing only)
MOTOR_LENGTH = 0.075  # m (drawing only)
COLOURS = {"base": "0.25", "motor": "0.15", "proximal": "tab:blue", "rod": "tab:orange",
           "sub": "teal", "shaft": "0.35", "crank": "purple", "tool": "crimson"}
DEFAULT_VIEW = (22.0, -58.0)  # elevation, azimuth (deg)
ZOOM_VIEW = (14.0, -25.0)


def robot_geometry(params, pose, theta=None) -> dict:
    """Every drawn primitive of the robot at `pose` (4,), in m (base frame).

    Returns a dict of numpy arrays: base (4, 3) motor points a_i; motor_axis (4, 3) unit;
    elbow B (4, 3); attach C (4, 3); rods (4, 2, 2, 3) [arm, rod of the pair, end, xyz];
    sub_centre (2, 3) for arms (1, 2) and (3, 4); platform p (3,); shaft (2, 3); tool (2, 3)
    from p to the tool point; theta (4,) rad. Raises ValueError for an unreachable pose.
    """
    import ragnar_jax as rj
    from ragnar_jax.kinematics import arm_axes

    pose = np.asarray(pose, dtype=np.float64).reshape(4)
    rj.check_reachable(params, pose)
    if theta is None:
        theta = np.asarray(rj.inverse_kinematics(params, pose).theta)
    b, c, sub = (np.asarray(v) for v in rj.link_points(params, theta, pose))
    geom = params.geometry
    u1, u2 = (np.asarray(v) for v in arm_axes(geom))
    axis = np.cross(u1, u2)
    a = np.asarray(geom.base)
    # the two rods of a pair are parallel: the same offset at both ends, across the rod and
    # along the motor axis as far as that is possible
    rod = c - b
    rod_u = rod / np.linalg.norm(rod, axis=-1, keepdims=True)
    off = axis - np.sum(axis * rod_u, -1, keepdims=True) * rod_u
    off = 0.5 * ROD_SPACING * off / np.linalg.norm(off, axis=-1, keepdims=True)
    rods = np.stack([np.stack([b + s * off, c + s * off], axis=1) for s in (-1.0, 1.0)], axis=1)
    p = pose[:3]
    phi = pose[3]
    rx = np.array([[1, 0, 0], [0, np.cos(phi), -np.sin(phi)], [0, np.sin(phi), np.cos(phi)]])
    tool = p + rx @ np.asarray(geom.tool)
    r = np.asarray(geom.attach)
    shaft = np.array([p + [r[:, 0].min() - 0.03, 0, 0], p + [r[:, 0].max() + 0.03, 0, 0]])
    return {"base": a, "motor_axis": axis, "elbow": b, "attach": c, "rods": rods,
            "rod_offset": off, "sub_centre": sub[[0, 2]], "platform": p, "shaft": shaft,
            "tool": np.stack([p, tool]), "theta": np.asarray(theta)}


def _line(ax, pts, gid, clip=False, **kw):
    """A polyline; with clip, densified so that clipping to the axes box keeps partial lines."""
    pts = np.asarray(pts, dtype=float)
    ends = pts
    if clip and len(pts) > 1:
        s = np.linspace(0.0, 1.0, 80)[:, None]
        pts = np.concatenate([p0 + s * (p1 - p0) for p0, p1 in zip(pts[:-1], pts[1:])])
    (ln,) = ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], axlim_clip=clip, **kw)
    ln.set_gid(gid)
    ln.ends = ends  # the segment's true end points (m), for tests and callers
    return ln


def _cylinder(ax, centre, axis, radius, length, colour, clip=False):
    n = np.asarray(axis) / np.linalg.norm(axis)
    ref = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(n, ref)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    ang = np.linspace(0, 2 * np.pi, 16)
    s = np.array([-0.5, 0.5]) * length
    ang_g, s_g = np.meshgrid(ang, s)
    pts = (centre[None, None, :] + s_g[..., None] * n
           + radius * (np.cos(ang_g)[..., None] * e1 + np.sin(ang_g)[..., None] * e2))
    ax.plot_surface(pts[..., 0], pts[..., 1], pts[..., 2], color=colour, alpha=0.85,
                    linewidth=0, shade=True, axlim_clip=clip)


def _star_order(pts):
    """Vertices sorted by angle about their centroid in their best-fit plane (a simple polygon)."""
    pts = np.asarray(pts, dtype=float)
    centre = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - centre)
    two = (pts - centre) @ vt[:2].T
    return pts[np.argsort(np.arctan2(two[:, 1], two[:, 0]))]


def _polygon(ax, pts, colour, gid, alpha=0.55, clip=False):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    poly = Poly3DCollection([_star_order(pts)], facecolor=colour, edgecolor="k", linewidths=0.8,
                            alpha=alpha, axlim_clip=clip)
    poly.set_gid(gid)
    ax.add_collection3d(poly)


def moving_parts(g: dict) -> dict:
    """Points (m) of every part that moves with the pose, by gid: polylines (n, 3) for lines,
    vertex lists for the sub-platform polygons."""
    b, c, off = g["elbow"], g["attach"], g["rod_offset"]
    parts = {}
    for i in range(4):
        parts[f"proximal-{i + 1}"] = np.stack([g["base"][i], b[i]])
        for j in range(2):
            parts[f"rod-{i + 1}-{j + 1}"] = g["rods"][i, j]
        parts[f"elbow-bar-{i + 1}"] = np.stack([b[i] - off[i], b[i] + off[i]])
    for k, (i, j) in enumerate(((0, 1), (2, 3))):
        s = g["sub_centre"][k]
        parts[f"sub-platform-{k + 1}"] = np.stack(
            [c[i] - off[i], c[i] + off[i], c[j] - off[j], c[j] + off[j], s])
        parts[f"crank-{k + 1}"] = np.stack([g["platform"], s])
    parts["shaft"] = g["shaft"]
    parts["tool"] = g["tool"]
    parts["tool-tip"] = g["tool"][1:]
    return parts


def draw_robot(params, pose, ax=None, theta=None, *, labels=True, legend=True, title=True,
               view=DEFAULT_VIEW, alpha=1.0, zoom=None):
    """Draw the robot at `pose` on a 3D axes (made on a new Figure if None); returns the axes.

    Drawn: base frame through the motors, the four motors a_i (cylinders on their axes, axis
    lines dash-dotted), proximal arms a_i -> B_i, each distal link as its parallel rod pair
    B_i -> C_i, the two sub-platforms, the shaft along x with its cranks h_i, and the tool.
    Artists carry gids (`proximal-i`, `rod-i-j`, `crank-k`, `shaft`, `tool`, ...) and lines
    their true end points as `.ends`, so a test can read back what was drawn and
    `update_robot` can move them. legend: True (in the axes), "figure" (below the figure) or
    False. zoom: None for the whole robot, or the half-width (m) of a cube around the
    platform (lines clipped to it).
    """
    g = robot_geometry(params, pose, theta)
    parts = moving_parts(g)
    clip = zoom is not None
    if ax is None:
        fig = Figure(figsize=(8, 6.5), dpi=110)
        ax = fig.add_subplot(projection="3d")
    a, n = g["base"], g["motor_axis"]
    col = COLOURS

    def line(gid, pts=None, **kw):
        return _line(ax, parts[gid] if pts is None else pts, gid, clip=clip, alpha=alpha, **kw)

    line("base", np.vstack([a, a[:1]]), color=col["base"], lw=3, label="base frame")
    _polygon(ax, a, "0.8", "base-plate", alpha=0.25 * alpha)
    for i in range(4):
        _cylinder(ax, a[i], n[i], MOTOR_RADIUS, MOTOR_LENGTH, col["motor"], clip)
        line(f"motor-axis-{i + 1}", [a[i] - 0.09 * n[i], a[i] + 0.09 * n[i]], color="0.4",
             lw=0.9, ls="-.", label="motor axes" if i == 0 else None)
        line(f"proximal-{i + 1}", color=col["proximal"], lw=4.5, solid_capstyle="round",
             label="proximal arms" if i == 0 else None)
        for j in range(2):
            line(f"rod-{i + 1}-{j + 1}", color=col["rod"], lw=1.8,
                 label="distal rod pairs" if i == j == 0 else None)
        line(f"elbow-bar-{i + 1}", color=col["proximal"], lw=2.5)
        if labels:
            ax.text(*(a[i] + np.array([0.0, 0.0, 0.06])), f"arm {i + 1}", fontsize=9,
                    ha="center", color="0.1")
    for k, (i, j) in enumerate(((0, 1), (2, 3))):
        pts = parts[f"sub-platform-{k + 1}"]
        _polygon(ax, pts, col["sub"], f"sub-platform-{k + 1}", alpha=0.6 * alpha, clip=clip)
        line(f"crank-{k + 1}", color=col["crank"], lw=3, label="cranks h_i" if k == 0 else None)
        if clip and labels:
            s = g["sub_centre"][k]
            ax.text(s[0], s[1], pts[:, 2].max() + 0.012, f"sub-platform {i + 1}-{j + 1}",
                    fontsize=8, ha="center")
    line("shaft", color=col["shaft"], lw=5, solid_capstyle="round",
         label="shaft (rotates φ about x)")
    line("tool", color=col["tool"], lw=3, label="tool")
    line("tool-tip", marker="v", color=col["tool"], ms=8, ls="none")
    tip = g["tool"][1]
    if clip and labels:
        ax.text(*(tip + np.array([0.0, 0.0, -0.015])), "tool", fontsize=8, ha="center",
                color=col["tool"])
        ax.text(*(g["shaft"][1] + np.array([0.01, 0.0, 0.0])), "shaft", fontsize=8)
    if legend:
        from matplotlib.patches import Patch

        handles, names = ax.get_legend_handles_labels()
        handles.append(Patch(color=col["sub"], alpha=0.6))
        names.append("sub-platforms (arms 1-2, 3-4)")
        on_fig = legend == "figure"
        (ax.figure if on_fig else ax).legend(
            handles, names, loc="lower center" if on_fig else "upper left", fontsize=8.5,
            framealpha=0.85, ncol=4 if on_fig else 1)
    if zoom is None:
        _frame(ax, params, view)
    else:
        _zoom(ax, g, zoom, view)
    if title:
        pose = np.asarray(pose, dtype=float)
        th = np.degrees(g["theta"])
        ax.set_title(f"Ragnar 3T1R at pose x {pose[0]:.3f} m, y {pose[1]:.3f} m, z {pose[2]:.3f} m,"
                     f" φ {pose[3]:.3f} rad\nθ = ({', '.join(f'{v:.1f}' for v in th)}) deg",
                     fontsize=10)
    return ax


def update_robot(ax, params, pose) -> dict:
    """Move the parts drawn by `draw_robot` (whole-robot view) to `pose`; returns the geometry."""
    g = robot_geometry(params, pose)
    parts = moving_parts(g)
    for ln in ax.lines:
        pts = parts.get(ln.get_gid())
        if pts is not None:
            ln.set_data_3d(pts[:, 0], pts[:, 1], pts[:, 2])
            ln.ends = pts
    for coll in ax.collections:
        pts = parts.get(coll.get_gid())
        if pts is not None:
            coll.set_verts([_star_order(pts)])
    return g


def _frame(ax, params, view):
    """Fixed, equal-scale limits that hold the whole robot anywhere in its workspace box."""
    lo = np.asarray(params.workspace.lower)
    a = np.asarray(params.geometry.base)
    reach = float(params.geometry.proximal_length) + 0.05
    xlim = (a[:, 0].min() - 0.1, a[:, 0].max() + 0.1)
    ylim = (a[:, 1].min() - reach, a[:, 1].max() + reach)
    zlim = (lo[2] - 0.15, 0.12)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_zlim(*zlim)
    ax.set_box_aspect((xlim[1] - xlim[0], ylim[1] - ylim[0], zlim[1] - zlim[0]))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=view[0], azim=view[1])
    ax.tick_params(labelsize=8)


def _zoom(ax, g, half, view):
    centre = g["platform"] + np.array([0.0, 0.0, 0.02])
    for k, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        setter(centre[k] - half, centre[k] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=view[0], azim=view[1])
    ax.tick_params(labelsize=7)


def draw_robot_file(params, pose, path, view=DEFAULT_VIEW, dpi=110) -> Path:
    """`robot_figure` saved as a PNG at `path`; ValueError (naming the arm and the shortfall)
    if the pose is unreachable, and then no file is written."""
    return save_png(robot_figure(params, pose, view, dpi), path)


def robot_figure(params, pose, view=DEFAULT_VIEW, dpi=110) -> Figure:
    """The robot at `pose`: the whole robot and a zoom on the mobile platform; ValueError if
    the pose is unreachable."""
    fig = Figure(figsize=(13, 6.6), dpi=dpi)
    ax = fig.add_axes((0.0, 0.08, 0.6, 0.86), projection="3d")
    draw_robot(params, pose, ax, view=view, legend="figure")
    zoom = fig.add_axes((0.58, 0.12, 0.42, 0.76), projection="3d")
    draw_robot(params, pose, zoom, view=ZOOM_VIEW, legend=False, title=False, zoom=0.14)
    zoom.set_title("mobile platform: shaft, cranks h_i, sub-platforms, tool", fontsize=10)
    return fig


def animate_run(params, journal: dict, k: int, path, frames: int = 50, dpi: int = 72,
                fps: int = 10, view=DEFAULT_VIEW) -> Path:
    """A GIF of run k of a journal: the robot (tool path traced) beside its normalised
    response with a moving cursor. The plant pose drives the drawing; after a divergence the
    frozen state is shown, flagged in the title."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if int(frames) != frames or frames < 2:
        raise ValueError(f"an animation needs at least 2 frames, got {frames}")
    run, trace = journal["runs"][k], journal["traces"][k]
    t = np.asarray(trace["t"])
    pose = np.asarray(trace["pose"])
    start = np.asarray(run["start_pose"])
    t_end = t[-1]
    idx = np.unique(np.searchsorted(t, np.linspace(t[0], t_end, frames)).clip(0, len(t) - 1))
    alive = alive_mask(t, run)
    last = int(np.flatnonzero(alive)[-1])
    shown = np.minimum(idx, last)  # after a divergence the state is frozen: show it frozen
    tips = np.array([robot_geometry(params, pose[i])["tool"][1] for i in shown])

    fig = Figure(figsize=(10, 4.4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax3 = fig.add_axes((-0.02, -0.04, 0.58, 1.06), projection="3d")
    ax2 = fig.add_axes((0.60, 0.14, 0.37, 0.72))
    for a in range(4):
        target = run["axes"][AXES[a]]["target"]
        if not target:
            continue
        ax2.plot(t[alive], (pose[alive, a] - start[a]) / target, color=AXIS_COLOURS[a], lw=1.5,
                 label=LABELS[a])
    ax2.axhline(1.0, color="0.3", ls=":", lw=0.8)
    ax2.set_xlim(t[0], t_end)
    ax2.set_ylim(-0.2, 1.6)
    ax2.set_xlabel("time (s)")
    ax2.set_ylabel("deflection / (w/kp)")
    ax2.grid(alpha=0.3)
    ax2.legend(loc="lower right", fontsize=8)
    cursor = ax2.axvline(t[0], color="k", lw=1)
    head = f"{journal['title']}: {run['name']}"

    draw_robot(params, pose[shown[0]], ax3, labels=False, legend=False, title=False, view=view)
    (trail,) = ax3.plot(tips[:1, 0], tips[:1, 1], tips[:1, 2], color="crimson", lw=1.2)
    lims = [ax3.get_xlim(), ax3.get_ylim(), ax3.get_zlim()]
    ax3.set_box_aspect([hi - lo for lo, hi in lims], zoom=1.12)
    ax3.grid(False)  # plain panes: a GIF of flat colours stays small
    for axis in (ax3.xaxis, ax3.yaxis, ax3.zaxis):  # tick labels cost most of each frame
        axis.set_ticklabels([])
        axis.label.set_visible(False)
        axis.set_pane_color((0.97, 0.97, 0.97, 1.0))

    def frame(f):
        update_robot(ax3, params, pose[shown[f]])
        trail.set_data_3d(tips[: f + 1, 0], tips[: f + 1, 1], tips[: f + 1, 2])
        now = t[idx[f]]
        cursor.set_xdata([now, now])
        dead = run["diverged"] and run["t_diverged_s"] is not None and now >= run["t_diverged_s"]
        ax2.set_title(f"{head}\nt = {now:4.1f} s" + (f"  DIVERGED ({run['status']})" if dead else ""),
                      fontsize=9, color="crimson" if dead else "k")
        return []

    anim = FuncAnimation(fig, frame, frames=len(idx), blit=False)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:  # rendered aside, then written atomically
        gif = Path(tmp) / "run.gif"
        anim.save(gif, writer=PillowWriter(fps=fps), dpi=dpi)
        write_atomic(path, gif.read_bytes())
    return path
