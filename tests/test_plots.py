"""The figures of tune, plan and identify: each builds a Figure without pyplot or a backend
switch, says what its data are (finite ranges, a colour scale about the target, the applied
trace in view, the regions where the path is) and is saved atomically."""

import importlib
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import matplotlib
import matplotlib.text
import numpy as np
import pytest
from matplotlib.figure import Figure

from design import identify_plots, plan_plots, plots, tune_plots
from design.identify import AnglePrediction
from ragnar_jax import contact as ct, plan as pl, regions, trajectory as tr

ROOT = Path(__file__).resolve().parents[1]
TARGET = np.full(4, 0.05)
NAMES = ("report gains", "tuned")


def tune_metrics(seed=0, poses=12, dead_axis=2):
    """Held-out metrics shaped like design.tune's: every axis x delay x pose; the baseline
    diverges on every run of `dead_axis` (an all-NaN row) and on some of the others, with
    overshoots far above the target; the tuned gains stay within 5 +- 2 %."""
    rng = np.random.default_rng(seed)
    xy = np.column_stack([rng.uniform(-0.15, 0.15, (poses, 2)), np.full(poses, -0.45),
                          np.zeros(poses)])
    a, d, i = (g.ravel() for g in np.meshgrid(np.arange(4), [0.0, 0.01], np.arange(poses),
                                              indexing="ij"))
    div = (rng.random(a.size) < 0.5) | (a == dead_axis)
    div[(a != dead_axis) & (i == 0)] = False  # a finite value on every other axis and delay
    before = {"axis": a, "delay": d, "pose_index": i, "diverged": div,
              "overshoot": np.where(div, np.nan, rng.uniform(0.01, 0.6, a.size))}
    after = {"axis": a, "delay": d, "pose_index": i, "diverged": np.zeros(a.size, bool),
             "overshoot": 0.05 + rng.uniform(-0.015, 0.015, a.size)}
    return xy, before, after


def _strict(build, *args, **kwargs):
    """build(*args) with every warning an error and the backend left as it was."""
    backend = matplotlib.get_backend()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig = build(*args, **kwargs)
    assert isinstance(fig, Figure)
    assert matplotlib.get_backend() == backend
    return fig


def _range(values) -> str:
    v = 100 * np.asarray(values)
    v = v[np.isfinite(v)]
    return f"{v.min():.1f} to {v.max():.1f} %"


# ---------------------------------------------------------------- no backend switching

PLOTTING = ("design.plots", "design.draw", "design.tune_plots", "design.plan_plots",
            "design.identify_plots")


def test_importing_and_drawing_switches_no_backend(monkeypatch, tmp_path):
    """Importing the plotting modules (run again here) and saving a figure neither calls
    matplotlib.use nor changes the backend the user has."""

    def refuse(*args, **kwargs):
        raise AssertionError(f"matplotlib.use{args} called")

    backend = matplotlib.get_backend()
    monkeypatch.setattr(matplotlib, "use", refuse)
    for name in PLOTTING:
        importlib.reload(importlib.import_module(name))
    poses, before, after = tune_metrics()
    path = importlib.import_module("design.tune_plots").heatmaps(
        poses, before, after, NAMES, TARGET, tmp_path / "h.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend() == backend


def test_no_module_switches_the_backend_or_uses_pyplot():
    pattern = re.compile(r"matplotlib\.use\(|import matplotlib\.pyplot|from matplotlib import "
                         r"pyplot")
    offenders = [str(p.relative_to(ROOT)) for folder in ("design", "hil", "benchmarks")
                 for p in sorted((ROOT / folder).rglob("*.py"))
                 if pattern.search(p.read_text())]
    assert offenders == []


# ---------------------------------------------------------------- tune

def test_heatmap_titles_show_finite_ranges_and_an_all_nan_row_warns_nothing():
    poses, before, after = tune_metrics()
    fig = _strict(tune_plots.heatmaps_figure, poses, before, after, NAMES, TARGET)
    axes = [ax for ax in fig.axes if ax.get_title()]
    assert len(axes) == 8
    titles = [ax.get_title() for ax in axes]
    assert not any("nan" in t.lower() for t in titles)
    at0 = before["delay"] == 0
    for a in range(4):
        rows = [t for t in titles if f"\n{tune_plots.AXES[a]} step" in t]
        sel = at0 & (before["axis"] == a)
        if a == 2:
            n = int(sel.sum())
            assert "no finite value" in rows[0] and f"{n} of {n} diverged" in rows[0]
        else:
            assert _range(before["overshoot"][sel]) in rows[0]
        assert _range(after["overshoot"][sel]) in rows[1]


def test_heatmap_colour_scale_is_centred_on_the_target_and_clips_the_baseline():
    poses, before, after = tune_metrics()
    fig = _strict(tune_plots.heatmaps_figure, poses, before, after, NAMES, TARGET)
    bars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    scatters = [c for ax in fig.axes if ax not in bars for c in ax.collections
                if c.get_array() is not None]
    assert len(scatters) == 8
    tuned = 100 * after["overshoot"][after["delay"] == 0]
    for sc in scatters:
        lo, hi = sc.norm.vmin, sc.norm.vmax
        assert (lo + hi) / 2 == pytest.approx(5.0)  # centred on the 5 % target
        assert hi - lo <= 10.0  # narrow enough to tell 4 % from 6 %
        assert lo <= tuned.min() and tuned.max() <= hi  # the tuned spread is on the scale
    assert len(bars) == 4  # one scale per axis, shared by its two rows
    # the baseline's far-off overshoots are clipped, and the colour bars say so with an arrow
    for a, bar in enumerate(bars):
        lo, hi = scatters[2 * a].norm.vmin, scatters[2 * a].norm.vmax
        v = 100 * before["overshoot"][(before["axis"] == a) & (before["delay"] == 0)]
        below, above = np.any(v < lo), np.any(v > hi)  # NaN compares False
        expected = "both" if below and above else "min" if below else "max" if above else "neither"
        assert bar._colorbar.extend == expected
        assert expected != "neither" or a == 2  # only the all-diverged axis has nothing to clip


@pytest.mark.parametrize("build", ["histogram_figure", "overshoot_vs_delay_figure"])
def test_summary_figures_take_an_all_nan_row(build):
    _, before, after = tune_metrics()
    fig = _strict(getattr(tune_plots, build), before, after, NAMES, TARGET)
    assert not any("nan" in t.get_text().lower() for t in fig.findobj(matplotlib.text.Text))


def test_overshoot_vs_delay_shows_the_tuned_spread():
    _, before, after = tune_metrics()
    fig = _strict(tune_plots.overshoot_vs_delay_figure, before, after, NAMES, TARGET)
    for a, ax in enumerate(fig.axes[:4]):
        lo, hi = ax.get_ylim()
        tuned = 100 * after["overshoot"][after["axis"] == a]
        assert lo <= tuned.min() and tuned.max() <= hi and hi - lo < 20.0


def test_axes_without_scenarios_are_switched_off():
    """A tune of some axes only (here x and phi): the others say so instead of empty panels."""
    poses, before, after = tune_metrics()
    keep = np.isin(before["axis"], (0, 3))
    before, after = ({k: v[keep] for k, v in m.items()} for m in (before, after))
    fig = _strict(tune_plots.heatmaps_figure, poses, before, after, NAMES, TARGET)
    off = [ax.get_title() for ax in fig.axes if not ax.axison and ax.get_title()]
    assert off == ["y step: no held-out scenario", "z step: no held-out scenario"]
    fig = _strict(tune_plots.overshoot_vs_delay_figure, before, after, NAMES, TARGET)
    assert [ax.axison for ax in fig.axes[:4]] == [True, False, False, True]
    assert {t.get_text() for t in fig.legends[0].get_texts()} >= {
        f"{n}: median, range" for n in NAMES}


def test_loss_and_step_figures():
    history = [{"loss": -0.1 + 1 / (k + 1), "worst": 0.05 / (k + 1), "mean": 0.01 / (k + 1)}
               for k in range(4)]
    fig = _strict(tune_plots.loss_curve_figure, history)
    assert len(fig.axes[0].lines) == 3
    t = np.linspace(0.0, 1.0, 50)
    fig = _strict(tune_plots.step_responses_figure, t, [("best", 0.01 * (1 - np.exp(-5 * t)),
                                                         0.01)])
    assert fig.axes[0].get_xlabel() == "time (s)"


def test_saved_png_is_written_whole(tmp_path):
    poses, before, after = tune_metrics()
    out = tmp_path / "heat.png"
    out.write_bytes(b"old")
    assert tune_plots.heatmaps(poses, before, after, NAMES, TARGET, out) == out
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in tmp_path.iterdir()] == ["heat.png"]  # no temporary left over


def test_journal_heatmap_with_an_all_nan_axis():
    over = np.full((4, 3, 3), np.nan)
    over[0] = 0.1
    hm = {"x": np.array([-0.1, 0.0, 0.1]), "y": np.array([-0.1, 0.0, 0.1]), "overshoot": over,
          "diverged": np.isnan(over), "reachable": np.ones((3, 3), bool), "kp": [12, 8, 4, 4],
          "zeta": 0.8, "z": -0.4, "phi": 0.0,
          "settings": {"duration": 3.0, "dt": 1e-3, "control_period": 2e-3}}
    fig = _strict(plots.overshoot_heatmap_figure, hm)
    titles = [ax.get_title() for ax in fig.axes if ax.get_title()]
    assert "10.0 to 10.0 %" in titles[0] and all("no finite value" in t for t in titles[1:])


# ---------------------------------------------------------------- identify

class Part(NamedTuple):
    tau: np.ndarray
    t_s: np.ndarray
    source: str


def _line(ax, label):
    return next(ln for ln in ax.lines if ln.get_label().startswith(label))


def test_identify_draws_the_applied_torque_above_the_identified():
    t = np.linspace(0.0, 2.0, 40)
    tau = np.stack([np.sin(t + k) for k in range(4)], 1)
    part = Part(tau, t, "/logs/run.npz")
    fig = _strict(identify_plots.torque_fit_figure, part, 0.6 * tau, tau + 1e-3)
    left = [ax for ax in fig.axes if ax.get_ylabel().endswith("torque (N m)")]
    assert len(left) == 4
    for i, ax in enumerate(left):
        applied, ident = _line(ax, "applied"), _line(ax, "identified")
        assert applied.get_zorder() > ident.get_zorder()
        assert ax.lines.index(applied) > ax.lines.index(ident)  # drawn last, on top
        assert applied.get_linewidth() < ident.get_linewidth()  # the wide line shows around it
        np.testing.assert_array_equal(applied.get_ydata(), tau[:, i])
    residuals = [ax for ax in fig.axes if "identified - applied" in ax.get_ylabel()]
    np.testing.assert_allclose(residuals[0].lines[0].get_ydata(), 1.0)  # mN m, own scale
    assert "run.npz" in fig.get_suptitle()


def test_identify_angles_draw_the_measurement_on_top(tmp_path):
    t = 0.4 + 0.002 * np.arange(100)
    meas = np.stack([1.6 + 0.1 * np.sin(t + k) for k in range(4)], 1)
    pred = AnglePrediction(t, meas, [meas + 0.01, meas + 1e-4], 0.1)
    fig = _strict(identify_plots.angle_fit_figure, pred)
    for ax in (ax for ax in fig.axes if ax.get_ylabel().endswith("angle (mrad)")):
        assert _line(ax, "measured").get_zorder() > _line(ax, "identified").get_zorder()
    path = identify_plots.angle_fit(pred, tmp_path / "a.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------- plan

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])


@pytest.fixture(scope="module")
def plan(params):
    cycle = tr.pick_and_place(PICK, PLACE, params=params)
    kp = {"default": [400.0, 400.0, 400.0, 4.0], "contact": [100.0, 100.0, 100.0, 2.0]}
    return pl.build(cycle, ct.object_at(params, PICK), kp=kp, zeta=0.7, payload=0.1)


SHAPE = (11, 13)


def test_plan_regions_lie_at_the_paths_own_y(params, plan):
    poses = np.asarray(tr.evaluate(plan.motion, np.linspace(0, float(plan.duration), 60)).pose)
    sec = plan_plots.path_section(params, plan, poses, SHAPE)
    # the plane runs through the pick and the place, so every path sample lies on it
    assert sec.off_plane < 1e-9
    np.testing.assert_allclose(np.interp(sec.path_u, sec.u, sec.xy[:, 0]), poses[:, 0], atol=1e-9)
    np.testing.assert_allclose(np.interp(sec.path_u, sec.u, sec.xy[:, 1]), poses[:, 1], atol=1e-9)
    assert sec.xy[:, 1].min() <= PICK[1] and sec.xy[:, 1].max() >= PLACE[1]
    assert sec.path_u.min() == pytest.approx(0.0, abs=1e-12)
    assert sec.path_u.max() == pytest.approx(np.linalg.norm(PLACE[:2] - PICK[:2]))
    # each cell's label is the region of the pose at that cell (u, z), phi as the path's
    cells = [(0, 0), (SHAPE[0] // 2, SHAPE[1] // 2), (SHAPE[0] - 1, SHAPE[1] - 1), (3, 9)]
    grid = np.array([[*sec.xy[iu], sec.z[iz], sec.phi[iu]] for iz, iu in cells])
    own = regions.chunked_regions(params, grid, plan.margins)
    np.testing.assert_array_equal([sec.label[c] for c in cells], own.label)


def test_plan_path_figure_draws_the_path_on_its_section(params, plan):
    fig = _strict(plan_plots.plan_path_figure, params, plan, SHAPE)
    side = fig.axes[0]
    (path,) = [ln for ln in side.lines if ln.get_gid() == "path"]
    ref = np.asarray(tr.evaluate(plan.motion, np.linspace(0, float(plan.duration),
                                                          plan_plots.PATH_SAMPLES)).pose)
    np.testing.assert_allclose(path.get_ydata(), ref[:, 2], atol=1e-12)
    assert np.asarray(path.get_xdata()).max() == pytest.approx(
        np.linalg.norm(PLACE[:2] - PICK[:2]), abs=1e-9)
    title = side.get_title()
    assert side.get_xlabel().startswith("u:") and side.get_ylabel() == "z (m)"
    low, high = (float(v) for v in re.search(r"y = (-?[\d.]+) to (-?[\d.]+) m", title).groups())
    assert low <= PICK[1] and high >= PLACE[1]
    assert "least parallel" in fig.get_suptitle()


class Outcome(NamedTuple):
    t: np.ndarray
    tau: np.ndarray
    pose: np.ndarray
    reference: np.ndarray
    force: np.ndarray


class Spec(NamedTuple):
    force_limit_n: float = 20.0


def test_plan_cycle_figure(params, plan):
    t = np.arange(0.0, float(plan.duration), 0.004)
    ref = np.broadcast_to(np.asarray(tr.evaluate(plan.motion, t).pose), (2, len(t), 4))
    out = Outcome(t, np.full((2, len(t), 4), 0.5), ref + 1e-4, ref, np.zeros((2, len(t))))
    fig = _strict(plan_plots.plan_cycle_figure, params, plan, out, Spec(), 2)
    assert len(fig.axes) == 5 and fig.axes[-1].get_xlabel() == "t (s)"
    np.testing.assert_allclose(fig.axes[3].lines[0].get_ydata(), 1e3 * np.sqrt(3) * 1e-4)


def test_finite_range_reads_only_finite_values():
    assert plots.finite_range([np.nan, 0.031, -0.004, np.inf], unit="pp", fmt=".2f") == (
        "0.00 to 0.03 pp")  # -0.004 rounds to zero: no "-0.00"
    assert plots.finite_range([12.345, np.nan, 7.0]) == "7.0 to 12.3 %"
    assert plots.finite_range([np.nan, -np.inf]) == "no finite value"
    assert plots.finite_range([]) == "no finite value"
