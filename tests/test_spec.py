"""design.spec: the tuning spec and its TOML file."""

import numpy as np
import pytest

from design.spec import TUNE_SPEC_SCHEMA, load_spec

HEAD = f'schema = "{TUNE_SPEC_SCHEMA}"\n'


def test_spec_file_needs_its_schema(tmp_path):
    f = tmp_path / "spec.toml"
    f.write_text("[tune]\nposes = 3\n")
    with pytest.raises(ValueError, match=r"not a tuning spec \(no schema key; expected schema = "
                                         r"'ragnar-tune-spec/1'"):
        load_spec(f)
    f.write_text('schema = "ragnar-gains/2"\n[tune]\nposes = 3\n')
    with pytest.raises(ValueError,
                       match=r"schema must be 'ragnar-tune-spec/1', got 'ragnar-gains/2'"):
        load_spec(f)
    f.write_text(HEAD + "tune = 3\n")
    with pytest.raises(ValueError, match=r"tune must be a table"):
        load_spec(f)
    f.write_text(HEAD + "[tune]\nposes = 3\n")
    assert load_spec(f).poses == 3


def test_spec_file_errors(tmp_path):
    f = tmp_path / "spec.toml"
    f.write_text(HEAD + "[tune]\nposes = 3\ndelay_s = [0.0]\n")
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['delay_s'\]"):
        load_spec(f)
    f.write_text(HEAD + "[tune]\ntarget_overshoot = [5, 5, 5, 5]\n")
    with pytest.raises(ValueError, match="target_overshoot must be below 1"):
        load_spec(f)
    f.write_text(HEAD + '[tune]\ndamping_law = "pid"\n')
    with pytest.raises(ValueError, match="damping_law must be one of"):
        load_spec(f)


def test_spec_controller_load_and_stiffness(tmp_path):
    from design.spec import TuneSpec

    f = tmp_path / "spec.toml"
    f.write_text(HEAD + '[tune]\ncontroller = "smith"\n')
    with pytest.raises(ValueError, match="controller must be one of"):
        load_spec(f)
    f.write_text(HEAD + "[tune]\nvelocity_cutoff_hz = 0\n")  # TOML has no None: 0 is off
    assert load_spec(f).velocity_cutoff_hz is None
    f.write_text(HEAD + '[tune]\nvelocity_cutoff_hz = 25.0\nvelocity = "jacobian"\n')
    cfg = load_spec(f).controller_config()
    assert (cfg.cutoff_hz, cfg.velocity, cfg.structure) == (25.0, "jacobian", "predicted_rate")
    assert cfg.friction_compensation and cfg.torque_rounding == "error_feedback"  # the defaults
    f.write_text(HEAD + '[tune]\ntorque_rounding = "stochastic"\n')
    with pytest.raises(ValueError, match="torque_rounding must be one of"):
        load_spec(f)
    f.write_text(HEAD + "[tune]\nfriction_compensation = false\n")
    assert not load_spec(f).controller_config().friction_compensation
    f.write_text(HEAD + "[tune]\nfriction_compensation = 1\n")
    with pytest.raises(ValueError, match="friction_compensation must be true or false, got 1"):
        load_spec(f)
    f.write_text(HEAD + "[tune]\nwrench = [0.5, 0.5, 3.0, 0.04]\n")  # 3 N / 0.025 m = 120 N/m > 60
    with pytest.raises(ValueError, match=r"needs kp >= \[25.0, 25.0, 120.0, 0.3333\]"):
        load_spec(f)
    spec = TuneSpec()
    np.testing.assert_allclose(spec.kp_lower(), np.abs(spec.wrench) / np.asarray(spec.max_deflection))
    assert np.all(spec.initial_kp() >= spec.kp_lower())
    with pytest.raises(ValueError, match="on a fixed axis is below"):
        TuneSpec(kp_free=(True, True, False, True), kp_init=(28.0, 26.0, 5.0, 0.4)).check()
    with pytest.raises(ValueError, match="delay_mismatch_s must be a delay >= 0"):
        TuneSpec(delay_mismatch_s=-0.001).check()
    assert TuneSpec().check().heldout_poses >= 96


def test_the_default_design_filters_the_velocity_and_checks_its_options():
    from design.spec import TuneSpec

    spec = TuneSpec().check()
    # the raw difference of quantised encoders is coarse (docs/model.md#controller): the default
    # design, and so the file and the runner, low-pass the velocity estimate
    assert spec.velocity_cutoff_hz is not None and spec.controller_config().cutoff_hz > 0
    assert spec.training_horizon() == spec.horizon_s
    assert spec.replace(train_horizon_s=0.5).training_horizon() == 0.5
    with pytest.raises(ValueError, match="gradient must be 'axis' or 'full'"):
        TuneSpec(gradient="reverse").check()
    with pytest.raises(ValueError, match="train_horizon_s must be > 0"):
        TuneSpec(train_horizon_s=0.0).check()
    # training integrates the plant at one control period unless told; it must divide it
    assert spec.training_dt() == spec.control_period_s
    assert spec.replace(train_dt=spec.dt).training_dt() == spec.dt
    with pytest.raises(ValueError, match="train_dt = 0.0015 s must divide control_period_s"):
        TuneSpec(train_dt=0.0015).check()
    with pytest.raises(ValueError, match="train_dt must be > 0"):
        TuneSpec(train_dt=-0.001).check()
