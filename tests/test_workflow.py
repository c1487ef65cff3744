"""design.workflow: `ragnar tune` and `ragnar sweep` end to end on a small spec."""

from design.cli import main
from ragnar_jax.io import load_gains
from test_tune import SMALL


def test_ragnar_tune_and_sweep_end_to_end(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    lines = ["[tune]"] + [f"{k} = {list(v) if isinstance(v, tuple) else v}".replace("(", "[")
                          for k, v in SMALL.items()]
    spec.write_text("\n".join(lines).replace("True", "true") + '\ndamping_law = "scheduled"\n')
    out = tmp_path / "out"
    assert main(["tune", "--spec", str(spec), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "report" in text and "tuned" in text and "worst" in text
    gf = load_gains(out / "gains.toml")
    assert gf.gains.damping_law == "scheduled" and gf.control_period_s == 0.002
    assert gf.delays_s == (0.0, 0.002, 0.004)
    # the margins and the load the held-out poses were drawn and stepped with: the runner holds to them
    from design.spec import TuneSpec

    small = TuneSpec().replace(**SMALL)
    assert (gf.serial_margin, gf.parallel_margin) == (small.serial_margin, small.parallel_margin)
    assert gf.test_load == tuple(abs(w) for w in small.wrench)
    for name in ("heatmap_overshoot", "histogram_overshoot", "loss", "overshoot_vs_delay",
                 "step_responses"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert main(["sweep", "--gains", str(out / "gains.toml"), "--spec", str(spec)]) == 0
    assert "file" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('schema = "ragnar-gains/1"\nkp = [1, 2, 3]\n')
    assert main(["sweep", "--gains", str(bad)]) == 2
    assert "missing key 'damping_law'" in capsys.readouterr().err
