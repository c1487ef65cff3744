import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    f.write_text('schema = "ragnar-params/1"\n[geometry]\nproximal_length = 0\n')
    assert main(["info", "--params", str(f)]) == 2
    assert "geometry.proximal_length: expected values > 0" in capsys.readouterr().err


def test_importing_the_library_leaves_x64_alone():
    code = "import jax, ragnar_jax; print(jax.config.jax_enable_x64)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_tune_controller_overrides_the_spec(capsys):
    from design.cli import spec_from_args, build_parser

    args = build_parser().parse_args(["tune", "--controller", "estimate", "--law", "modal"])
    spec = spec_from_args(args)
    assert (spec.controller, spec.damping_law) == ("estimate", "modal")
    assert spec_from_args(build_parser().parse_args(["tune"])).controller == "predicted_rate"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["tune", "--controller", "smith"])
    assert "invalid choice: 'smith'" in capsys.readouterr().err


# ---------------------------------------------------------------- exit codes, pipes, Ctrl-C

COMMANDS = ("info", "report", "draw", "tune", "sweep", "identify", "plan", "export")


def _no_traceback(err: str):
    assert "Traceback" not in err and "Exception ignored" not in err, err


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_version_and_the_exit_codes_in_every_help(capsys):
    from design.cli import build_parser

    from ragnar_jax import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out == f"ragnar {__version__}\n"
    for argv in [["--help"]] + [[name, "--help"] for name in COMMANDS]:
        with pytest.raises(SystemExit) as exc:
            build_parser().parse_args(argv)
        assert exc.value.code == 0
        text = capsys.readouterr().out
        assert "exit codes:" in text, argv
        for code in ("0    done", "1    a failure while running", "2    refused input",
                     "130  interrupted (Ctrl-C)"):
            assert code in text, (argv, code)


def _blocked(tmp_path) -> Path:
    """A path under a regular file: no folder can be made there, not even by root."""
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder\n")
    return blocker / "out"


def test_an_unwritable_out_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    import design.identify
    import design.plan_workflow
    import design.report
    import design.workflow

    def never(*args, **kwargs):
        raise AssertionError("the work started although --out cannot be written")

    monkeypatch.setattr(design.workflow, "tune", never)
    monkeypatch.setattr(design.plan_workflow, "_design_and_write", never)
    monkeypatch.setattr(design.identify, "run_identify", never)
    monkeypatch.setattr(design.report, "run_journals", never)
    out = _blocked(tmp_path)
    for argv in (["tune", "--out", str(out)], ["plan", "--out", str(out)],
                 ["report", "--out", str(out)], ["draw", "--out", str(out / "robot.png")],
                 ["identify", "--signals", "run.npz", "--out", str(out / "p.toml")],
                 ["identify", "--signals", "run.npz", "--out", str(tmp_path / "p.toml"),
                  "--plots", str(out)],
                 ["export", "--signals", "run.npz", "--out", str(out / "run.csv")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        _no_traceback(err)
        line = _one_line(err)
        assert line.startswith(f"ragnar {argv[0]}: error: ") and str(tmp_path / "blocker") in line
    assert not (tmp_path / "p.toml").exists()
    # a folder given where a file is wanted
    assert main(["draw", "--out", str(tmp_path)]) == 2
    assert f"{tmp_path} is a folder; give a file name" in capsys.readouterr().err


class _ClosedPipe:
    """A stdout whose reader has gone."""

    def write(self, text):
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")


def test_info_into_a_closed_pipe_ends_quietly(capsys, monkeypatch):
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(["info"]) == 1
    monkeypatch.undo()
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out == ""


def test_a_closed_pipe_at_the_interpreters_exit_prints_no_traceback():
    """`ragnar info | head`, with the reader gone before the first byte: the output fails at
    the command's flush, and the interpreter's own flush at exit finds /dev/null."""
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([sys.executable, "-m", "design.cli", "info"], stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(write)
    _no_traceback(proc.stderr)
    assert "BrokenPipe" not in proc.stderr and proc.returncode == 1


def _marked_out(tmp_path) -> Path:
    """An out folder from a previous tune or plan: its files hold a marker."""
    out = tmp_path / "out"
    out.mkdir()
    for name in ("gains.toml", "tune.json", "loss.png", "plan.toml", "path.png"):
        (out / name).write_text(f"previous {name}\n")
    return out


def _unchanged(out: Path):
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ("gains.toml", "tune.json", "loss.png", "plan.toml", "path.png"))
    for p in out.iterdir():
        assert p.read_text() == f"previous {p.name}\n"
    assert [p.name for p in out.parent.iterdir() if "staging" in p.name] == []


def test_ctrl_c_in_tune_exits_130_and_leaves_the_previous_out(tmp_path, capsys, monkeypatch):
    import design.workflow

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(design.workflow, "tune", interrupted)
    out = _marked_out(tmp_path)
    assert main(["tune", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err == "ragnar tune: interrupted\n"
    _unchanged(out)


def test_ctrl_c_in_plan_after_the_plan_was_staged_leaves_the_previous_out(tmp_path, capsys,
                                                                         monkeypatch):
    import design.plan_workflow

    def staged_then_interrupted(params, spec, folder, *args):
        (folder / "plan.toml").write_text("new plan\n")
        raise KeyboardInterrupt

    monkeypatch.setattr(design.plan_workflow, "_design_and_write", staged_then_interrupted)
    out = _marked_out(tmp_path)
    assert main(["plan", "--out", str(out)]) == 130
    assert capsys.readouterr().err == "ragnar plan: interrupted\n"
    _unchanged(out)


def test_ctrl_c_exits_at_once_while_a_thread_still_works(tmp_path):
    """The process's own command: SIGINT while a non-daemon thread (tune's compiling one) runs
    on; the process ends with 130 and one line instead of waiting for the thread."""
    out = _marked_out(tmp_path)
    code = f"""
import os, signal, sys, threading
signal.signal(signal.SIGINT, signal.default_int_handler)  # as an interactive shell leaves it
import design.workflow

def tune(*args, **kwargs):
    threading.Thread(target=threading.Event().wait, name="compiling").start()  # never ends
    os.kill(os.getpid(), signal.SIGINT)
    threading.Event().wait()

design.workflow.tune = tune
sys.argv = ["ragnar", "tune", "--out", {str(out)!r}]
from design.cli import main
sys.exit(main())
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip().splitlines()[-1] == "ragnar tune: interrupted"
    _no_traceback(proc.stderr)
    _unchanged(out)


def test_specs_without_their_schema_are_refused(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    for command, text, want in (
            ("plan", "payload_kg = 0.2\n", "not a plan spec (no schema key; expected schema = "
                                           "'ragnar-plan-spec/1'"),
            ("plan", 'schema = "ragnar-plan/1"\npayload_kg = 0.2\n',
             "schema must be 'ragnar-plan-spec/1', got 'ragnar-plan/1' (that is a plan file"),
            ("plan", 'schema = "ragnar-tune-spec/1"\n',
             "schema must be 'ragnar-plan-spec/1', got 'ragnar-tune-spec/1'"),
            ("tune", "[tune]\nposes = 3\n", "not a tuning spec (no schema key; expected "
                                            "schema = 'ragnar-tune-spec/1'"),
            ("tune", 'schema = "ragnar-plan-spec/1"\n[tune]\nposes = 3\n',
             "schema must be 'ragnar-tune-spec/1', got 'ragnar-plan-spec/1'")):
        spec.write_text(text)
        assert main([command, "--spec", str(spec), "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        _no_traceback(err)
        assert _one_line(err).startswith(f"ragnar {command}: error: {spec}: {want}"), err
    assert not (tmp_path / "out").exists()


def test_the_plan_spec_with_its_schema_loads(tmp_path):
    from design.plan_workflow import PLAN_SPEC_SCHEMA, load_spec

    spec = tmp_path / "plan.toml"
    spec.write_text(f'schema = "{PLAN_SPEC_SCHEMA}"\npayload_kg = 0.2\n')
    assert load_spec(spec).payload_kg == 0.2 and PLAN_SPEC_SCHEMA == "ragnar-plan-spec/1"


def test_draw_replaces_the_file_whole(tmp_path, capsys, monkeypatch):
    import design.draw

    out = tmp_path / "robot.png"
    out.write_bytes(b"previous")

    def fails_midway(params, pose, path, view):
        Path(path).write_bytes(b"half a png")
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(design.draw, "draw_robot_file", fails_midway)
    assert main(["draw", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    _no_traceback(err)
    assert "No space left on device" in _one_line(err)
    assert out.read_bytes() == b"previous" and sorted(p.name for p in tmp_path.iterdir()) == [
        "robot.png"]

    def draws(params, pose, path, view):
        Path(path).write_bytes(b"new png")
        return Path(path)

    monkeypatch.setattr(design.draw, "draw_robot_file", draws)
    assert main(["draw", "--out", str(out)]) == 0
    assert out.read_bytes() == b"new png" and sorted(p.name for p in tmp_path.iterdir()) == [
        "robot.png"]
    assert capsys.readouterr().out == f"wrote {out}\n"
    assert out.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask() -> int:
    current = os.umask(0)
    os.umask(current)
    return current
