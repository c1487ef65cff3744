import jax
import numpy as np
import pytest

from ragnar_jax.io import load_params, params_digest, save_params


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in
               zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_round_trip_is_exact(params, tmp_path):
    p = params._replace(geometry=params.geometry._replace(distal_length=np.float64(0.6 + 1e-15)))
    save_params(p, tmp_path / "robot.toml")
    q = load_params(tmp_path / "robot.toml")
    assert leaves_equal(p, q)
    assert params_digest(p) == params_digest(q) != params_digest(params)


def test_partial_file_overrides_defaults(tmp_path):
    f = tmp_path / "robot.toml"
    f.write_text('[inertia]\neffector_mass = 0.25\n')
    p = load_params(f)
    assert float(p.inertia.effector_mass) == 0.25
    assert float(p.geometry.distal_length) == 0.6


@pytest.mark.parametrize("text,match", [
    ('[geometry]\ndistal_lenght = 0.6\n', r"unknown key\(s\) \['distal_lenght'\] in \[geometry\]"),
    ('[geomtry]\n', r"unknown section\(s\) \['geomtry'\]"),
    ('[geometry]\nbase = [1.0, 2.0]\n', r"geometry.base: expected shape \(4, 3\)"),
    ('[geometry]\ndistal_length = -0.6\n', r"geometry.distal_length: expected values > 0"),
    ('[inertia]\ndistal_mass = 0.0\n', r"inertia.distal_mass: expected values > 0"),
    ('[inertia]\nsubplatform_mass = [0.05, nan]\n', r"expected finite numbers"),
    ('[geometry]\nalpha = "fifteen"\n', r"geometry.alpha: expected numbers of shape \(4,\)"),
    ('schema = "ragnar-gains/1"\n', r"schema must be 'ragnar-params/1'"),
    ('this is not toml ]]\n', r"not a valid TOML file"),
    ('[workspace]\nlower = [0, 0, 0, 0]\nupper = [0, 1, 1, 1]\n', r"workspace.lower must be below"),
])
def test_bad_files_are_rejected_with_a_clear_message(tmp_path, text, match):
    f = tmp_path / "robot.toml"
    f.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_params(f)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        load_params(tmp_path / "nope.toml")
