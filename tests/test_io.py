import os
import stat

import jax
import numpy as np
import pytest

from ragnar_jax.io import load_params, params_digest, save_params, staged_output, write_atomic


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
    f.write_text('schema = "ragnar-params/1"\n[inertia]\neffector_mass = 0.25\n')
    p = load_params(f)
    assert float(p.inertia.effector_mass) == 0.25
    assert float(p.geometry.distal_length) == 0.6


@pytest.mark.parametrize("text,match", [
    ('', r"not a robot parameter file \(no schema key"),
    ('[inertia]\neffector_mass = 0.25\n', r"not a robot parameter file \(no schema key"),
    ('SCHEMA[geometry]\ndistal_lenght = 0.6\n', r"unknown key\(s\) \['distal_lenght'\] in \[geometry\]"),
    ('SCHEMA[geomtry]\n', r"unknown section\(s\) \['geomtry'\]"),
    ('SCHEMA[geometry]\nbase = [1.0, 2.0]\n', r"geometry.base: expected shape \(4, 3\)"),
    ('SCHEMA[geometry]\ndistal_length = -0.6\n', r"geometry.distal_length: expected values > 0"),
    ('SCHEMA[inertia]\ndistal_mass = 0.0\n', r"inertia.distal_mass: expected values > 0"),
    ('SCHEMA[inertia]\nsubplatform_mass = [0.05, nan]\n', r"expected finite numbers"),
    ('SCHEMA[geometry]\nalpha = "fifteen"\n', r"geometry.alpha: expected numbers of shape \(4,\)"),
    ('schema = "ragnar-gains/1"\n', r"schema must be 'ragnar-params/1'"),
    ('this is not toml ]]\n', r"not a valid TOML file"),
    ('SCHEMA[workspace]\nlower = [0, 0, 0, 0]\nupper = [0, 1, 1, 1]\n', r"workspace.lower must be below"),
])
def test_bad_files_are_rejected_with_a_clear_message(tmp_path, text, match):
    f = tmp_path / "robot.toml"
    f.write_text(text.replace("SCHEMA", 'schema = "ragnar-params/1"\n'))
    with pytest.raises(ValueError, match=match):
        load_params(f)


def test_missing_file(tmp_path):
    with pytest.raises(ValueError, match="cannot read"):
        load_params(tmp_path / "nope.toml")


def test_an_atomic_write_keeps_the_old_file_when_it_fails(tmp_path, monkeypatch):
    f = tmp_path / "gains.toml"
    f.write_bytes(b"old")

    def fail(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        write_atomic(f, b"new")
    assert f.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["gains.toml"]


def test_an_atomic_write_has_the_normal_file_mode(tmp_path):
    old = os.umask(0o022)
    try:
        write_atomic(tmp_path / "new.toml", b"x")
        assert stat.S_IMODE((tmp_path / "new.toml").stat().st_mode) == 0o644
        os.chmod(tmp_path / "new.toml", 0o640)
        write_atomic(tmp_path / "new.toml", b"y")  # a replaced file keeps its own mode
        assert stat.S_IMODE((tmp_path / "new.toml").stat().st_mode) == 0o640
    finally:
        os.umask(old)


def test_a_staged_folder_is_committed_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    with staged_output(out) as stage:
        (stage / "gains.toml").write_text("1")
        (stage / "plots").mkdir()
        (stage / "plots" / "a.png").write_text("1")
        assert not out.exists()
    assert (out / "gains.toml").read_text() == "1" and (out / "plots" / "a.png").read_text() == "1"
    (out / "notes.txt").write_text("mine")
    with pytest.raises(KeyboardInterrupt):
        with staged_output(out) as stage:
            (stage / "gains.toml").write_text("2")
            raise KeyboardInterrupt
    assert (out / "gains.toml").read_text() == "1"
    with staged_output(out) as stage:
        (stage / "gains.toml").write_text("3")
    assert (out / "gains.toml").read_text() == "3" and (out / "plots" / "a.png").read_text() == "1"
    assert (out / "notes.txt").read_text() == "mine"  # files it did not write are kept
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left


def test_an_unwritable_output_folder_is_refused_before_any_work(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="cannot write the output folder"):
        with staged_output(tmp_path / "file" / "out"):
            raise AssertionError("the block must not run")
    with pytest.raises(ValueError, match="exists and is not a folder"):
        with staged_output(tmp_path / "file"):
            raise AssertionError("the block must not run")
