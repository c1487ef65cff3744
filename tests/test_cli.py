import subprocess
import sys

from design.cli import main


def test_info_prints_the_robot(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    assert "87.6487" in out and "reachable share" in out and "diag(M_z)" in out


def test_info_unreachable_pose_is_a_clear_error(capsys):
    assert main(["info", "--pose", "0", "0", "-0.1", "0"]) == 2
    assert "unreachable" in capsys.readouterr().err


def test_info_bad_params_file(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text("[geometry]\nproximal_length = 0\n")
    assert main(["info", "--params", str(f)]) == 2
    assert "geometry.proximal_length: expected values > 0" in capsys.readouterr().err


def test_importing_the_library_leaves_x64_alone():
    code = "import jax, ragnar_jax; print(jax.config.jax_enable_x64)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_tune_controller_overrides_the_spec(capsys):
    import pytest

    from design.cli import spec_from_args, build_parser

    args = build_parser().parse_args(["tune", "--controller", "estimate", "--law", "modal"])
    spec = spec_from_args(args)
    assert (spec.controller, spec.damping_law) == ("estimate", "modal")
    assert spec_from_args(build_parser().parse_args(["tune"])).controller == "predicted_rate"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--controller", "smith"])
    assert "invalid choice: 'smith'" in capsys.readouterr().err
