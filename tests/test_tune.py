import numpy as np
import pytest

from design.cli import main
from design.spec import TuneSpec, closed_form_zeta, load_spec
from design.tune import heldout_set, sample_poses, tune
from ragnar_jax.dynamics import dynamics_terms
from ragnar_jax.io import load_gains

HOME = np.array([0.0, 0.0, -0.45, 0.0])

# a small spec that CI can afford: 2 poses x 2 delays x 2 axes, 0.6 s
SMALL = dict(poses=2, heldout_poses=2, delays_s=(0.0, 0.004), axes=(0, 3), horizon_s=0.6,
             steps=3, kp_init=(12.0, 8.0, 4.0, 0.05))


def test_tiny_spec_finds_the_closed_form_zeta(params):
    """One pose (home), no delay, the x axis (coupled to z by M_xz / sqrt(M_xx M_zz) = 0.006
    only): the tuned zeta must be the second-order answer for the target overshoot, using
    the apparent mass of the model (the `scheduled` law, kv = 2 zeta sqrt(kp M_xx(z_hat)),
    makes zeta the true damping ratio there; `modal` gives the same zeta to 3e-5 but takes
    twice as long)."""
    mass, _, _ = dynamics_terms(params, HOME, np.zeros(4))
    m_x = float(np.asarray(mass)[0, 0])
    target = 0.08
    spec = TuneSpec(damping_law="scheduled", poses=1, heldout_poses=1,
                    box_lower=tuple(HOME - 1e-9), box_upper=tuple(HOME + 1e-9),
                    serial_margin=0.0, parallel_margin=0.0,
                    delays_s=(0.0,), axes=(0,), wrench=(0.02, 0.2, 0.2, 0.01),
                    target_overshoot=(target,) * 4,
                    kp_init=(48.0, 8.0, 4.0, 0.25), kp_max=(60.0, 60.0, 60.0, 1.0),
                    kp_free=(False,) * 4, horizon_s=0.66, dt=1e-4, control_period_s=1e-4,
                    zeta_init=(0.5,) * 4, steps=30, learning_rate=0.3, patience=30,
                    temperature=1e-3, precision="float64")
    res = tune(params, spec, progress=False)
    zeta = float(res.gains.zeta[0])
    assert abs(zeta - closed_form_zeta(target)) <= 1e-3, (zeta, closed_form_zeta(target), m_x)
    assert abs(res.train_metrics["overshoot"][0] - target) < 5e-4


def test_same_seed_same_gains_and_heldout_is_new(params):
    from design.tune import loss_and_gradient

    spec = TuneSpec(**SMALL)
    before = loss_and_gradient._cache_size()
    a = tune(params, spec, progress=False)
    compiled = loss_and_gradient._cache_size()
    b = tune(params, spec, progress=False)
    assert compiled - before <= 1 and loss_and_gradient._cache_size() == compiled  # compiled once
    np.testing.assert_array_equal(a.gains.kp, b.gains.kp)
    np.testing.assert_array_equal(a.gains.zeta, b.gains.zeta)
    train = sample_poses(params, spec, spec.poses, seed=spec.seed)
    held = heldout_set(params, spec, train)
    d = np.linalg.norm(held.poses[:, None] - train[None], axis=-1)
    assert d.min() > 1e-3
    assert set(np.round(held.delay, 6)) == {0.0, 0.002, 0.004}  # the delays and midpoints
    assert len(a.history) >= 1 and np.isfinite(a.history[0]["loss"])


def test_spec_file_errors(tmp_path):
    f = tmp_path / "spec.toml"
    f.write_text("[tune]\nposes = 3\ndelay_s = [0.0]\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['delay_s'\]"):
        load_spec(f)
    f.write_text("[tune]\ntarget_overshoot = [5, 5, 5, 5]\n")
    with pytest.raises(ValueError, match="target_overshoot must be below 1"):
        load_spec(f)
    f.write_text('[tune]\ndamping_law = "pid"\n')
    with pytest.raises(ValueError, match="damping_law must be one of"):
        load_spec(f)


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
    for name in ("heatmap_overshoot", "histogram_overshoot", "loss", "overshoot_vs_delay",
                 "step_responses"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    assert main(["sweep", "--gains", str(out / "gains.toml"), "--spec", str(spec)]) == 0
    assert "file" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text('schema = "ragnar-gains/1"\nkp = [1, 2, 3]\n')
    assert main(["sweep", "--gains", str(bad)]) == 2
    assert "missing key 'damping_law'" in capsys.readouterr().err
