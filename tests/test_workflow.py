"""design.workflow: `ragnar tune` and `ragnar sweep` end to end on a small spec."""

import json

import numpy as np
import tomli_w

from design.cli import main
from design.spec import TUNE_SPEC_SCHEMA, load_spec
from design.tune import heldout_set, metrics_on_set, sample_poses, summary_row
from design.workflow import score_gains_file
from ragnar_jax.controller import ControllerConfig
from ragnar_jax.io import gains_file_to_dict, load_gains
from test_tune import SMALL


def _spec_file(tmp_path):
    spec = tmp_path / "spec.toml"
    lines = [f'schema = "{TUNE_SPEC_SCHEMA}"', "[tune]"] + [
        f"{k} = {list(v) if isinstance(v, tuple) else v}".replace("(", "[")
        for k, v in SMALL.items()]
    spec.write_text("\n".join(lines).replace("True", "true") + '\ndamping_law = "scheduled"\n')
    return spec


def test_ragnar_tune_and_sweep_end_to_end(tmp_path, capsys, params):
    spec = _spec_file(tmp_path)
    out = tmp_path / "out"
    assert main(["tune", "--spec", str(spec), "--out", str(out), "--controller", "predicted_rate"]) == 0
    text = capsys.readouterr().out
    assert "report" in text and "tuned" in text and "worst" in text and "region:" in text
    gf = load_gains(out / "gains.toml")
    assert gf.gains.damping_law == "scheduled" and gf.control_period_s == 0.002
    assert gf.delays_s == (0.0, 0.002, 0.004)
    s = load_spec(spec)
    assert gf.controller == s.replace(controller="predicted_rate").controller_config()
    assert (gf.serial_margin, gf.parallel_margin) == (s.serial_margin, s.parallel_margin)
    assert gf.test_load == tuple(abs(w) for w in s.wrench)
    assert gf.compensated_delay_s == s.compensated_delay_s
    # what `ragnar tune` prints and returns (tune.json) is what [metrics] holds: the
    # deployed chain (quantised), with ideal sensors and the delay mismatch beside it
    summary = json.loads((out / "tune.json").read_text())
    rows = {r["gains"]: r for r in summary["rows"]}
    m = gf.metrics
    tuned = rows["tuned"]
    assert tuned["worst_pp"] == 100 * m["worst_abs_error"]
    assert tuned["mean_pp"] == 100 * m["mean_abs_error"]
    assert tuned["spread_pp"] == 100 * m["spread"]
    assert tuned["divergences"] == m["divergences"]
    assert rows["tuned, ideal"]["worst_pp"] == 100 * m["ideal_worst_abs_error"]
    assert rows["tuned, ideal"]["divergences"] == m["ideal_divergences"]
    assert rows["tuned, +-5 ms"]["worst_pp"] == 100 * m["mismatch_worst_abs_error"]
    line = next(ln for ln in text.splitlines() if ln.startswith("tuned ") and "ideal" not in ln
                and "ms" not in ln)
    assert f"{tuned['worst_pp']:7.2f}pp" in line and f"{tuned['mean_pp']:6.2f}pp" in line
    # the predicting structure trains on the quantised chain: a finite loss and a gradient that
    # moves the gains (straight-through rounding, the velocity low-pass of the file)
    hist = summary["history"]
    assert all(np.isfinite(h["loss"]) for h in hist) and hist[-1]["zeta"] != hist[0]["zeta"]
    assert s.velocity_cutoff_hz is not None and gf.controller.cutoff_hz == s.velocity_cutoff_hz
    if "smallest_load" in m:
        np.testing.assert_array_equal(m["smallest_load"], summary["smallest_load"])
    assert set(summary["per_axis"]["tuned"]) == {"x", "phi"}
    for name in ("heatmap_overshoot", "histogram_overshoot", "loss", "overshoot_vs_delay",
                 "step_responses"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert main(["sweep", "--gains", str(out / "gains.toml"), "--spec", str(spec)]) == 0
    swept = capsys.readouterr().out
    assert "controller: predicted" in swept
    file_line = next(ln for ln in swept.splitlines() if ln.startswith("file "))
    # the same held-out check as the tune, run in another batch (the tune's one sweep holds more
    # rows), so XLA may vectorise it differently: a last-bit difference can flip an encoder or
    # per-mille rounding, hence a tolerance rather than equal digits
    swept_worst = float(file_line.split("pp")[0].split()[-1])
    assert abs(swept_worst - tuned["worst_pp"]) <= 0.02 * tuned["worst_pp"] + 0.05, (file_line, tuned)
    bad = tmp_path / "bad.toml"
    bad.write_text('schema = "ragnar-gains/1"\nkp = [1, 2, 3]\n')
    assert main(["sweep", "--gains", str(bad)]) == 2
    assert "missing key 'damping_law'" in capsys.readouterr().err


def test_a_version_1_file_sweeps_as_the_estimate_structure(tmp_path, capsys, params):
    """A /1 gains file (no [controller]) runs today's law, uncompensated: its sweep row is the
    estimate structure's metrics on the same held-out set."""
    from ragnar_jax.io import GainsFile
    from ragnar_jax.controller import Gains

    gains = Gains(np.array([34.0, 34.0, 34.0, 0.6]), np.full(4, 0.7), "scheduled")
    gf = GainsFile(gains=gains, control_period_s=0.002, delays_s=(0.0, 0.004),
                   workspace_lower=tuple(params.workspace.lower.tolist()),
                   workspace_upper=tuple(params.workspace.upper.tolist()),
                   params_sha256="0" * 64, tool_version="0", created="2026-01-01T00:00:00+00:00",
                   command="test", metrics={"target_overshoot": np.full(4, 0.05)})
    data = gains_file_to_dict(gf)
    data["schema"] = "ragnar-gains/1"
    del data["controller"]
    for key in ("serial_margin", "parallel_margin", "test_load"):
        data["validity"].pop(key, None)
    v1 = tmp_path / "v1.toml"
    v1.write_text(tomli_w.dumps(data))
    spec_path = _spec_file(tmp_path)
    assert main(["sweep", "--gains", str(v1), "--spec", str(spec_path)]) == 0
    text = capsys.readouterr().out
    assert "controller: estimate (compensating nothing)" in text
    spec = load_spec(spec_path)
    held = heldout_set(params, spec, sample_poses(params, spec, spec.poses, seed=spec.seed))
    m = metrics_on_set(params, gains, held, spec, ControllerConfig())
    rows = score_gains_file(params, load_gains(v1), spec, progress=False)
    # the exact-delay row is the plain held-out set's; the file's row runs it as deployed (the
    # fixed delay it states, a wandering delay too), which is no better
    # (one sweep batches it with the other sets: equal up to a flipped rounding, not to the bit)
    assert abs(rows[2]["worst_pp"] - 100 * m["worst_abs_error"]) <= 0.05 + 0.02 * rows[2]["worst_pp"]
    assert rows[2]["divergences"] == m["divergences"]
    assert rows[1]["worst_pp"] >= rows[2]["worst_pp"] - 0.05
    line = next(ln for ln in text.splitlines() if ln.startswith("file ") and "exact" not in ln)
    assert f"{rows[1]['worst_pp']:7.2f}pp" in line


def _previous_tune(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for name in ("gains.toml", "tune.json", "loss.png"):
        (out / name).write_text(f"previous {name}\n")
    return out


def test_a_tune_that_fails_after_staging_its_gains_leaves_the_previous_out(tmp_path, capsys,
                                                                          monkeypatch):
    """gains.toml is written first, the plots after it: a failure among the plots (a full disk)
    must not leave the new gains beside the previous tune's plots and tune.json."""
    import errno

    import design.workflow as wf

    monkeypatch.setattr(wf, "tune", lambda *args, **kwargs: "a tune result")

    def gains_then_full_disk(params, spec, res, report, command, folder):
        assert res == "a tune result"
        (folder / "gains.toml").write_text("new gains\n")
        raise OSError(errno.ENOSPC, "No space left on device", str(folder / "loss.png"))

    monkeypatch.setattr(wf, "write_outputs", gains_then_full_disk)
    out = _previous_tune(tmp_path)
    assert main(["tune", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert err.startswith("ragnar tune: error: ") and "loss.png: No space left on device" in err
    assert {p.name: p.read_text() for p in out.iterdir()} == {
        n: f"previous {n}\n" for n in ("gains.toml", "tune.json", "loss.png")}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left

    def writes(params, spec, res, report, command, folder):
        for name in ("gains.toml", "tune.json"):
            (folder / name).write_text(f"new {name}\n")
        return {"rows": []}, "the tables"

    monkeypatch.setattr(wf, "write_outputs", writes)
    assert main(["tune", "--out", str(out)]) == 0
    assert capsys.readouterr().out == (f"the tables\n\nwrote {out / 'gains.toml'} and plots in "
                                       f"{out}\n")
    assert {p.name: p.read_text() for p in out.iterdir()} == {
        "gains.toml": "new gains.toml\n", "tune.json": "new tune.json\n",
        "loss.png": "previous loss.png\n"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
