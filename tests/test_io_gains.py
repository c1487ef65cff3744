import numpy as np
import pytest

from ragnar_jax.controller import Gains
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
                 "peak_torque_over_limit": 0.0})


def test_round_trip_is_exact(params, tmp_path):
    gf = sample(params)
    save_gains(gf, tmp_path / "gains.toml")
    back = load_gains(tmp_path / "gains.toml")
    np.testing.assert_array_equal(back.gains.kp, gf.gains.kp)
    np.testing.assert_array_equal(back.gains.zeta, gf.gains.zeta)
    assert back.gains.damping_law == "modal"
    assert gains_file_to_dict(back) == gains_file_to_dict(gf)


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
        (setv("ragnar-gains/2", "schema"), r"schema must be 'ragnar-gains/1'"),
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
    with pytest.raises(ValueError, match="schema must be 'ragnar-gains/1'"):
        load_gains(_write(tmp_path, text='schema = "ragnar-params/1"\n'))
    with pytest.raises(ValueError, match="cannot read"):
        load_gains(tmp_path / "missing.toml")
