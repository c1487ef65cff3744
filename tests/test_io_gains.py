import numpy as np
import pytest

from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.io import GainsFile, gains_file_to_dict, load_gains, params_digest, save_gains

import tomli_w


def sample(params):
    return GainsFile(
        gains=Gains(np.array([3.1, 2.7, 4.4, 0.0123456789]), np.full(4, 0.6931), "modal"),
        control_period_s=0.002, delays_s=(0.0, 0.005, 0.01, 0.02),
        workspace_lower=(-0.15, -0.15, -0.55, -0.3), workspace_upper=(0.15, 0.15, -0.3, 0.3),
        params_sha256=params_digest(params), tool_version="0.1.0",
        created="2026-12-13T15:00:00+00:00", command='ragnar tune --spec "my spec.toml"',
        metrics={"target_overshoot": np.full(4, 0.05), "worst_abs_error": 0.0123,
                 "mean_abs_error": 0.004, "spread": 0.02, "divergences": 0,
                 "peak_torque_over_limit": 0.0, "ideal_worst_abs_error": 0.01,
                 "ideal_divergences": 0, "smallest_load": np.array([0.4, 0.4, 0.6, 0.02])},
        controller=ControllerConfig(structure="predicted_rate", cutoff_hz=80.0,
                                    friction_compensation=True, torque_rounding="error_feedback"),
        compensated_delay_s=0.01,
        serial_margin=0.15, parallel_margin=0.06, test_load=(1.0, 1.0, 1.0, 0.02))


def test_round_trip_is_exact(params, tmp_path):
    gf = sample(params)
    save_gains(gf, tmp_path / "gains.toml")
    back = load_gains(tmp_path / "gains.toml")
    np.testing.assert_array_equal(back.gains.kp, gf.gains.kp)
    np.testing.assert_array_equal(back.gains.zeta, gf.gains.zeta)
    assert back.gains.damping_law == "modal"
    assert (back.controller, back.compensated_delay_s) == (gf.controller, 0.01)
    assert (back.serial_margin, back.parallel_margin, back.test_load) == (0.15, 0.06, gf.test_load)
    assert gains_file_to_dict(back) == gains_file_to_dict(gf)


def test_a_version_1_file_loads_as_the_estimate_structure_without_margins(params, tmp_path):
    data = gains_file_to_dict(sample(params))
    data["schema"] = "ragnar-gains/1"
    del data["controller"]
    for key in ("serial_margin", "parallel_margin", "test_load"):
        del data["validity"][key]
    for key in ("ideal_worst_abs_error", "ideal_divergences", "smallest_load"):
        del data["metrics"][key]
    back = load_gains(_write(tmp_path, data))
    assert (back.controller, back.compensated_delay_s) == (ControllerConfig(), 0.0)
    assert (back.serial_margin, back.parallel_margin, back.test_load) == (0.0, 0.0, None)
    np.testing.assert_array_equal(back.gains.kp, sample(params).gains.kp)
    data["controller"] = {"structure": "estimate", "compensated_delay_s": 0.0}
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['controller'\] in the top level"):
        load_gains(_write(tmp_path, data))  # /1 had no [controller]: a mixed file is refused


def test_a_version_2_file_without_friction_compensation_loads_with_it_off(params, tmp_path):
    data = gains_file_to_dict(sample(params))
    assert data["controller"]["friction_compensation"] is True
    del data["controller"]["friction_compensation"]
    back = load_gains(_write(tmp_path, data))
    assert back.controller == sample(params).controller.replace(friction_compensation=False)


def test_a_version_2_file_without_torque_rounding_rounds_each_command_on_its_own(params, tmp_path):
    data = gains_file_to_dict(sample(params))
    assert data["controller"]["torque_rounding"] == "error_feedback"
    del data["controller"]["torque_rounding"]
    back = load_gains(_write(tmp_path, data))
    assert back.controller == sample(params).controller.replace(torque_rounding="nearest")


def _write(tmp_path, data=None, text=None):
    f = tmp_path / "g.toml"
    f.write_text(text if text is not None else tomli_w.dumps(data))
    return f


def _mutations(base):
    def drop(*path):
        d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        t = d
        for p in path[:-1]:
            t = t[p]
        del t[path[-1]]
        return d

    def setv(value, *path):
        d = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
        t = d
        for p in path[:-1]:
            t = t[p]
        t[path[-1]] = value
        return d

    return [
        (setv("ragnar-gains/3", "schema"), r"schema must be 'ragnar-gains/2'"),
        (drop("controller"), r"missing key 'controller'"),
        (setv("clairvoyant", "controller", "structure"), r"structure must be one of"),
        (setv(-0.01, "controller", "compensated_delay_s"), r"compensated_delay_s: expected values >= 0"),
        (setv(0.0, "controller", "velocity_cutoff_hz"), r"velocity_cutoff_hz: expected values > 0"),
        (setv(2.5, "controller", "fk_iterations"), r"fk_iterations must be a positive integer"),
        (setv("yes", "controller", "friction_compensation"),
         r"friction_compensation must be true or false, got 'yes'"),
        (setv("dither", "controller", "torque_rounding"),
         r"torque_rounding must be one of \('nearest', 'error_feedback'\), got 'dither'"),
        (setv(1, "controller", "torque_rounding"), r"controller.torque_rounding must be a string"),
        (drop("validity", "parallel_margin"), r"missing key 'parallel_margin' in \[validity\]"),
        (setv([1.0, 1.0, 1.0], "validity", "test_load"), r"test_load: expected shape \(4,\)"),
        (drop("schema"), r"not a gains file"),
        (drop("kp"), r"missing key 'kp'"),
        (setv([1.0, float("nan"), 1.0, 1.0], "kp"), r"kp: expected finite"),
        (setv([1.0, -2.0, 1.0, 1.0], "kp"), r"kp: expected values > 0"),
        (setv([0.5, 0.5, 0.5], "zeta"), r"zeta: expected shape \(4,\)"),
        (setv("fast", "damping_law"), r"damping_law must be one of"),
        (setv(0.0, "control_period_s"), r"control_period_s: expected values > 0"),
        (drop("validity", "delays_s"), r"missing key 'delays_s' in \[validity\]"),
        (setv([0.0, -0.01], "validity", "delays_s"), r"validity.delays_s: expected values >= 0"),
        (setv("abc", "provenance", "params_sha256"), r"params_sha256 must be 64 hex digits"),
        (setv(1, "metrics", "bogus"), r"unknown key\(s\) \['bogus'\] in \[metrics\]"),
        (setv("x", "extra"), r"unknown key\(s\) \['extra'\] in the top level"),
        (setv([0.5, 0.6, 0.7, 0.8], "zeta"), r"modal law takes one damping ratio"),
    ]


def test_malformed_files_are_rejected_naming_the_problem(params, tmp_path):
    base = gains_file_to_dict(sample(params))
    cases = _mutations(base)
    assert len(cases) >= 10
    for data, match in cases:
        with pytest.raises(ValueError, match=match):
            load_gains(_write(tmp_path, data))
    with pytest.raises(ValueError, match="not a valid TOML file"):
        load_gains(_write(tmp_path, text="kp = [1, 2,\n junk"))
    with pytest.raises(ValueError, match="not a valid TOML file"):
        load_gains(_write(tmp_path, text="\x00\x01binary\xff"))
    with pytest.raises(ValueError, match="not a gains file"):  # a robot parameter file
        load_gains(_write(tmp_path, text='[geometry]\ndistal_length = 0.6\n'))
    with pytest.raises(ValueError, match="schema must be 'ragnar-gains/2'"):
        load_gains(_write(tmp_path, text='schema = "ragnar-params/1"\n'))
    with pytest.raises(ValueError, match="cannot read"):
        load_gains(tmp_path / "missing.toml")


def test_a_saved_file_is_intact_and_an_edit_names_the_key(params, tmp_path):
    save_gains(sample(params), tmp_path / "gains.toml")
    assert load_gains(tmp_path / "gains.toml").edited == ()
    text = (tmp_path / "gains.toml").read_text()
    assert "verified_sha256" in text
    edited = text.replace("kp = [\n    3.1,", "kp = [\n    2.7e9,")
    assert edited != text
    (tmp_path / "gains.toml").write_text(edited)
    assert load_gains(tmp_path / "gains.toml").edited == ("kp",)
    data = gains_file_to_dict(sample(params))
    data["provenance"]["created"] = "2027-01-01T00:00:00+00:00"  # provenance is not verified content
    data["validity"]["parallel_margin"] = 0.0
    assert load_gains(_write(tmp_path, data)).edited == ("validity",)


def test_a_file_without_digests_reads_as_unchecked(params, tmp_path):
    data = gains_file_to_dict(sample(params))
    del data["provenance"]["verified_sha256"]
    assert load_gains(_write(tmp_path, data)).edited is None
    data["provenance"]["verified_sha256"] = {"kp": "abc"}
    with pytest.raises(ValueError, match="verified_sha256 must be a table of sha256 digests"):
        load_gains(_write(tmp_path, data))
