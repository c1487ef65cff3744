"""design.spec: the tuning spec and its TOML file."""

import pytest

from design.spec import load_spec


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
