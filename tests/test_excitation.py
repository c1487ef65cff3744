import numpy as np
import pytest

from ragnar_jax.excitation import ExcitationSpec, check_reference, commanded_reference, reference
from ragnar_jax.io import load_excitation


def test_the_reference_starts_and_ends_at_the_centre_and_stays_safe(params):
    spec = ExcitationSpec(duration_s=4.0)
    ref, cmd = commanded_reference(params, spec)
    np.testing.assert_allclose(ref[0], spec.centre, atol=1e-12)
    np.testing.assert_allclose(ref[-1], spec.centre, atol=1e-12)
    assert np.ptp(ref, axis=0).min() > 0  # every axis moves
    np.testing.assert_array_equal(ref, check_reference(params, spec))
    assert np.max(np.abs(cmd - ref)) > 0 and np.all(np.isfinite(cmd))


def test_an_unsafe_reference_is_refused(params):
    with pytest.raises(ValueError, match="leaves the workspace box on axis p"):
        check_reference(params, ExcitationSpec(duration_s=4.0, amplitude=(0.04, 0.07, 0.06, 0.4)))


def test_spec_files_load_and_bad_ones_name_the_field(tmp_path):
    f = tmp_path / "excite.toml"
    f.write_text('schema = "ragnar-excite/1"\nduration_s = 10.0\ncentre = [-0.05, 0.0, -0.42, 0.0]\n')
    spec = load_excitation(f)
    assert spec.duration_s == 10.0 and spec.centre == (-0.05, 0.0, -0.42, 0.0)
    assert spec.kp == ExcitationSpec().kp
    np.testing.assert_array_equal(reference(spec, spec.times()[:3]).shape, (3, 4))
    for text, match in [('schema = "ragnar-excite/1"\nspeed = 2\n', r"unknown key\(s\) \['speed'\]"),
                        ('duration_s = 10.0\n', "schema must be 'ragnar-excite/1'"),
                        ('schema = "ragnar-excite/1"\nkp = [1, 2, 3]\n', "excitation kp: expected 4"),
                        ('schema = "ragnar-excite/1"\nperiod_s = 0\n', "period_s must be a number > 0"),
                        ('schema = "ragnar-excite/1"\nduration_s = 10.0005\n', "whole number of periods")]:
        f.write_text(text)
        with pytest.raises(ValueError, match=match):
            load_excitation(f)
