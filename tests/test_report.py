"""design.report (`ragnar report`): the report's test journals 9-12 end to end on a reduced
horizon, and the physics their numbers must show."""

import csv
import json
import math

import numpy as np
import pytest
from PIL import Image

from design.cli import main
from design.journals import JOURNAL_RUNS
from design.report import mass_diagonal, one_dof_overshoot
from ragnar_jax.simulate import Status
from ragnar_jax.types import AXES

DURATION = 3.0  # s: long enough for the report gains' peaks (x ~0.8 s, z ~1.8 s at half kp 2.5 s)
GRID = 3
FRAMES = 8


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    import io
    from contextlib import redirect_stdout

    buf = io.StringIO()
    with redirect_stdout(buf):
        rc = main(["report", "--journal", "all", "--out", str(out), "--duration", str(DURATION),
                   "--grid", str(GRID), "--frames", str(FRAMES)])
    assert rc == 0
    data = {n: json.loads((out / f"journal_{n:02d}" / "metrics.json").read_text())
            for n in JOURNAL_RUNS}
    return out, data, buf.getvalue()


def _run(data, journal, name):
    return next(r for r in data[journal]["runs"] if r["name"] == name)


def test_report_writes_every_file(report):
    out, data, _ = report
    for n, runs in JOURNAL_RUNS.items():
        folder = out / f"journal_{n:02d}"
        pngs = sorted(folder.glob("run_*.png"))
        assert len(pngs) == len(runs())
        for png in pngs + [folder / "comparison.png"]:
            with Image.open(png) as im:
                assert im.format == "PNG" and im.size[0] >= 1000
        rows = list(csv.DictReader((folder / "metrics.csv").open()))
        assert len(rows) == 4 * len(runs()) and set(rows[0]) >= {"overshoot", "status", "axis"}
    for name in ("workspace_overshoot.png", "robot.png"):
        with Image.open(out / name) as im:
            assert im.format == "PNG"
    with Image.open(out / "journal_09_run.gif") as gif:
        assert gif.format == "GIF" and gif.n_frames == FRAMES
    assert (out / "report.json").exists() and (out / "workspace_overshoot.json").exists()


def test_metrics_are_sane_and_divergence_is_named(report):
    _, data, table = report
    names = {s.name for s in Status}
    for n, journal in data.items():
        assert journal["settings"]["duration"] == DURATION
        for run in journal["runs"]:
            assert run["status"] in names
            assert run["diverged"] == (run["status"] != "OK")
            loaded = [run["axes"][a] for a in AXES if run["axes"][a]["wrench"]]
            assert loaded
            if run["diverged"]:
                # shown as diverged, with its time, and no step metrics made of a frozen state
                assert 0 < run["t_diverged_s"] <= DURATION
                assert all(e["overshoot"] is None and e["settled"] is False for e in loaded)
                assert f"{run['status']} @" in table
            else:
                assert run["t_diverged_s"] is None
                assert 0 < run["peak_torque_ratio"] <= 1.0 + 1e-12
                for e in loaded:
                    assert math.isfinite(e["overshoot"]) and math.isfinite(e["steady_state_error"])
                    assert e["settled"] == (e["settling_time_s"] is not None)
                    if e["settled"]:
                        assert 0 <= e["settling_time_s"] <= DURATION
                    if e["settled"] and e["settling_time_s"] < 0.9 * DURATION:
                        # the tail the error is averaged over lies inside the 2 % band
                        assert abs(e["steady_state_error"]) <= 0.02 + 1e-9


def test_the_x_step_settles_with_the_report_gains(report):
    _, data, _ = report
    x = _run(data, 9, "x step")
    e = x["axes"]["x"]
    assert x["status"] == "OK"
    assert e["target"] == pytest.approx(0.2 / 12.0)
    assert e["settled"] and e["settling_time_s"] < DURATION
    assert abs(e["steady_state_error"]) < 0.02
    assert 0 < e["overshoot"] < 1  # under-damped (report law), but far from unstable


def test_kp_scaling_keeps_the_overshoot_at_equal_deflection(report, params):
    """Under the report law kv = zeta sqrt(kp), so the true damping ratio zeta / (2 sqrt(m))
    does not depend on kp: halving kp (and the load, so the robot crosses the same poses)
    keeps the overshoot and stretches time by sqrt(2)."""
    _, data, _ = report
    full = _run(data, 10, "kp (12, 8, 4, 4)")
    half = _run(data, 10, "kp (6, 4, 2, 2), load 0.1")
    assert full["status"] == half["status"] == "OK"
    mass = mass_diagonal(params, full["start_pose"])
    predicted = one_dof_overshoot(full["kp"], full["zeta"], mass)
    for j, a in enumerate(AXES):
        ef, eh = full["axes"][a], half["axes"][a]
        assert eh["target"] == pytest.approx(ef["target"])  # same static deflection
        assert eh["overshoot"] == pytest.approx(ef["overshoot"], abs=0.03)
        # the mass-spring-damper of the diagonal of M_z, coupling ignored
        assert ef["overshoot"] == pytest.approx(predicted[j], abs=0.08)
        if predicted[j] > 0.05:  # under-damped: a peak whose time scales with 1/sqrt(kp)
            assert eh["peak_time_s"] / ef["peak_time_s"] == pytest.approx(np.sqrt(2), rel=0.1)
    summary = data[10]["summary"]["comparisons"]["kp (6, 4, 2, 2), load 0.1"]["per_axis"]
    assert summary["x"]["overshoot_difference"] == pytest.approx(
        half["axes"]["x"]["overshoot"] - full["axes"]["x"]["overshoot"])


def test_axis_independence_summary(report):
    _, data, _ = report
    summary = data[9]["summary"]
    for a in AXES:
        alone = _run(data, 9, f"{a} step")["axes"][a]["overshoot"]
        assert summary["per_axis"][a]["overshoot_alone"] == alone
        # the diagonal of the coupling matrix is the axis's own peak over its target
        assert summary["coupling"][a][a] == pytest.approx(1 + alone, abs=0.02)
    assert summary["max_cross_coupling"] >= 0


def test_workspace_map(report):
    out, _, table = report
    hm = json.loads((out / "workspace_overshoot.json").read_text())
    over = np.array(hm["overshoot"], dtype=float)
    reach = np.array(hm["reachable"], dtype=bool)
    div = np.array(hm["diverged"], dtype=bool)
    assert over.shape == (4, GRID, GRID) and reach.any()
    # a number exactly where a pose is reachable and its run did not diverge
    assert np.array_equal(np.isfinite(over), reach[None] & ~div)
    assert "workspace map" in table


def test_report_table_lists_every_journal(report):
    _, _, table = report
    for n in JOURNAL_RUNS:
        assert f"Journal {n}:" in table


def test_bad_horizon_is_a_clear_error(tmp_path, capsys):
    assert main(["report", "--journal", "9", "--out", str(tmp_path), "--duration", "0.0031"]) == 2
    assert "duration" in capsys.readouterr().err


def test_one_dof_overshoot():
    # zeta_true = 0.8 sqrt(kp) / (2 sqrt(kp m)) = 0.4 / sqrt(m): m = 0.16 gives zeta 1
    assert one_dof_overshoot([12.0] * 4, [0.8] * 4, [0.16, 0.2, 1.0, 0.04]) == pytest.approx(
        [0.0, math.exp(-math.pi * 0.4 / math.sqrt(0.2) / math.sqrt(1 - 0.8)),
         math.exp(-math.pi * 0.4 / math.sqrt(1 - 0.16)), 0.0])
