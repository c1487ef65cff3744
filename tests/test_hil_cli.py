"""`ragnar hil` (hil.cli): refusals before any frame, the virtual run against simulate, SIGINT."""

import datetime
import os
import queue
import re
import signal
import struct
import subprocess
import sys
import threading
import time
import tomllib
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
import tomli_w

import ragnar_jax as rj
from ragnar_jax.controller import ControllerConfig, Gains
from ragnar_jax.io import GainsFile, gains_file_to_dict, params_digest, save_gains

sys.path.insert(0, os.path.dirname(__file__))
from hil_rig import frames, last_rpdo, read_log, rpdo_torques  # noqa: E402

from hil.cli import main  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TUNED = Gains(np.array([12.0, 8.0, 4.0, 0.05]), np.full(4, 0.69), "scheduled")
OVERSHOOT_LINE = re.compile(r"x: HIL \(pose estimate in the log\) (-?[\d.]+) %;  offline simulate (-?[\d.]+) % "
                            r"\(plant pose\), (-?[\d.]+) % \(pose estimate\)")


def write_gains(path, params, period_s=2e-3, digest=None, **fields):
    save_gains(GainsFile(
        gains=TUNED, control_period_s=period_s, delays_s=(0.0, 0.005, 0.01, 0.02),
        workspace_lower=tuple(params.workspace.lower.tolist()), workspace_upper=tuple(params.workspace.upper.tolist()),
        params_sha256=digest or params_digest(params), tool_version=rj.__version__,
        created="2026-01-01T00:00:00+00:00", command="test", **fields), path)
    return path


def edit_gains(path, **keys):
    """The gains file at ``path`` with top-level ``keys`` changed by hand (its digests kept)."""
    data = tomllib.loads(Path(path).read_text())
    data.update(keys)
    Path(path).write_text(tomli_w.dumps(data))
    return path


@pytest.fixture
def gains_2ms(tmp_path, params):
    return write_gains(tmp_path / "gains.toml", params)


def sniff(bus, settle_s=0.1):
    time.sleep(settle_s)
    out = []
    while (msg := bus.recv(0)) is not None:
        out.append(msg)
    return out


def _malformed(tmp_path, params):
    data = gains_file_to_dict(GainsFile(TUNED, 2e-3, (0.0,), (-0.1,) * 4, (0.1,) * 4, params_digest(params),
                                        "0", "now", "test"))
    del data["kp"]
    f = tmp_path / "malformed.toml"
    f.write_text(tomli_w.dumps(data))
    return [str(f)], "missing key 'kp'"


def _not_toml(tmp_path, params):
    f = tmp_path / "garbage.toml"
    f.write_text("kp = [1, 2,\n")
    return [str(f)], "not a valid TOML file"


def _wrong_period(tmp_path, params):
    return [str(write_gains(tmp_path / "g.toml", params)), "--period-ms", "1"], \
        "designed for a 2 ms control period, this run is 1 ms (--period-ms): leave --period-ms out"


def _other_robot(tmp_path, params):
    robot = tmp_path / "robot.toml"
    robot.write_text('schema = "ragnar-params/1"\n[inertia]\neffector_mass = 0.25\n')
    return [str(write_gains(tmp_path / "g.toml", params)), "--period-ms", "2", "--params", str(robot)], \
        "designed for robot parameters sha256"


def _bad_log_suffix(tmp_path, params):
    return [str(write_gains(tmp_path / "g.toml", params)), "--period-ms", "2", "--log", str(tmp_path / "run.mf4")], \
        "the format comes from the suffix"


def _edited(tmp_path, params):
    return [str(edit_gains(write_gains(tmp_path / "g.toml", params), kp=[2.7e9, 8.0, 4.0, 0.05]))], \
        "was edited after ragnar tune verified it (kp); re-run ragnar tune, or --force to run it anyway"


def _signals_under_a_file(tmp_path, params):
    (tmp_path / "a_file").write_text("")
    return [str(write_gains(tmp_path / "g.toml", params)), "--signals", str(tmp_path / "a_file" / "run.npz")], \
        f"--signals {tmp_path / 'a_file' / 'run.npz'}: cannot write into the folder {tmp_path / 'a_file'}"


def _log_under_a_file(tmp_path, params):
    (tmp_path / "a_file").write_text("")
    return [str(write_gains(tmp_path / "g.toml", params)), "--log", str(tmp_path / "a_file" / "sub" / "run.blf")], \
        f"--log {tmp_path / 'a_file' / 'sub' / 'run.blf'}: cannot write into the folder"


def _signals_is_a_folder(tmp_path, params):
    (tmp_path / "run.npz").mkdir()
    return [str(write_gains(tmp_path / "g.toml", params)), "--signals", str(tmp_path / "run.npz")], \
        f"--signals {tmp_path / 'run.npz'} is a folder"


def _start_below_the_margins(tmp_path, params):
    return [str(write_gains(tmp_path / "g.toml", params, serial_margin=0.25, parallel_margin=0.1)),
            "--start-pose", "0", "0", "-0.45", "0"], \
        ("--start-pose 0 0 -0.45 0: the parallel singularity measure 0.0571 below the gains file's margin 0.1 at pose "
         "[0.0, 0.0, -0.45, 0.0] (the gains were verified only above it); start at a pose inside the margins, given "
         "with --start-pose X Y Z PHI, e.g. --start-pose -0.06 0 -0.45 0")


REFUSALS = {"malformed": _malformed, "not toml": _not_toml, "wrong period": _wrong_period,
            "other robot": _other_robot, "log suffix": _bad_log_suffix, "edited": _edited,
            "signals under a file": _signals_under_a_file, "log under a file": _log_under_a_file,
            "signals is a folder": _signals_is_a_folder, "start below the margins": _start_below_the_margins}


@pytest.mark.parametrize("case", list(REFUSALS))
def test_a_refused_gains_file_sends_no_frame(tmp_path, params, capsys, case):
    argv, reason = REFUSALS[case](tmp_path, params)
    channel = f"hil-cli-{uuid.uuid4().hex}"
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        code = main(["--gains", *argv, "--interface", "virtual", "--channel", channel, "--duration", "0.1"])
        seen = sniff(sniffer)
    finally:
        sniffer.shutdown()
    captured = capsys.readouterr()
    err = captured.err
    assert code == 2
    assert reason in err and "nothing was sent" in err, err
    assert seen == []
    assert "loop running" not in captured.out and "cycles" not in captured.out  # no run, so no run summary


def test_force_runs_other_parameters_and_the_sniffer_sees_it(tmp_path, params, capsys):
    """The positive control of the test above: with --force the mismatched file is used, the
    host starts bring-up (no drive answers here, so it stops with an SDO error, exit 1)."""
    argv, _ = _other_robot(tmp_path, params)
    channel = f"hil-cli-{uuid.uuid4().hex}"
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        code = main(["--gains", *argv, "--force", "--interface", "virtual", "--channel", channel, "--duration", "0.1"])
        seen = frames(sniff(sniffer))
    finally:
        sniffer.shutdown()
    err = capsys.readouterr().err
    assert code == 1
    assert "running anyway (--force)" in err and "DriveSdoError" in err
    assert seen[0] == (0x000, bytes([0x80, 1]))  # NMT pre-operational to node 1 comes first
    assert any(cob == 0x601 for cob, _ in seen)
    assert not any(cob == 0x080 for cob, _ in seen)  # no SYNC: the loop never started


def test_force_runs_an_edited_file_with_a_warning(tmp_path, params, capsys):
    """The positive control of the "edited" refusal: with --force the file is run (bring-up starts
    on a bus where no drive answers: an SDO error, exit 1)."""
    argv, _ = _edited(tmp_path, params)
    channel = f"hil-cli-{uuid.uuid4().hex}"
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        code = main(["--gains", *argv, "--force", "--interface", "virtual", "--channel", channel, "--duration", "0.1"])
        seen = frames(sniff(sniffer))
    finally:
        sniffer.shutdown()
    err = capsys.readouterr().err
    assert code == 1 and "DriveSdoError" in err, err
    assert (f"ragnar hil: warning: {argv[0]} was edited after ragnar tune verified it (kp); running it anyway "
            "(--force)") in err
    assert seen[0] == (0x000, bytes([0x80, 1]))  # NMT pre-operational: bring-up began


def test_a_signal_log_write_that_fails_after_the_run_keeps_the_summary_and_the_data(tmp_path, gains_2ms, params,
                                                                                     monkeypatch, capsys):
    """The folder passes the check before the run and cannot be written after it (here: the check is
    skipped, the folder is a regular file): the summary is printed, the log goes to the system temp
    folder, and the exit code says the run failed."""
    from ragnar_jax.io import load_signals

    monkeypatch.setattr("hil.cli.check_outputs", lambda args: [])
    monkeypatch.setattr("tempfile.tempdir", str(tmp_path))
    (tmp_path / "a_file").write_text("")
    target = tmp_path / "a_file" / "run.npz"
    code = main(["--gains", str(gains_2ms), "--virtual", "--duration", "0.2", "--wrench", "0", "0", "0", "0",
                 "--signals", str(target), "--log", str(tmp_path / "run.log")])
    captured = capsys.readouterr()
    assert code == 1, captured.out + captured.err
    assert "cycles 100 " in captured.out and "trip: none" in captured.out
    found = re.search(rf"signal log: could not write {re.escape(str(target))} \(.+\); written to (\S+) instead",
                      captured.out)
    assert found, captured.out
    fallback = Path(found.group(1))
    assert fallback.parent == tmp_path and f"it is in {fallback}" in captured.err
    assert load_signals(fallback, drive=params.drive).t_s.size == 100
    assert f"CAN log: {tmp_path / 'run.log'} (" in captured.out


class _ClosedAfter:
    """A stdout whose reader went away when ``marker`` is written (`ragnar hil ... | head`)."""

    def __init__(self, marker):
        self.marker, self.text = marker, []

    def write(self, text):
        if self.marker in text:
            raise BrokenPipeError(32, "Broken pipe")
        self.text.append(text)
        return len(text)

    def flush(self):
        pass

    def fileno(self):
        raise OSError("no file descriptor")


def test_a_closed_stdout_stops_the_run_safely_without_a_traceback(tmp_path, gains_2ms, monkeypatch, capsys):
    signals = tmp_path / "run.npz"
    stdout = _ClosedAfter("loop running")
    monkeypatch.setattr(sys, "stdout", stdout)
    code = main(["--gains", str(gains_2ms), "--virtual", "--duration", "0.2", "--signals", str(signals)])
    err = capsys.readouterr().err
    assert code == 1
    assert err == "ragnar hil: stopped: its output was closed (broken pipe)\n"
    assert any("virtual Ragnar (lockstep)" in line for line in stdout.text)
    s = np.load(signals)  # the Runner's shutdown ran and wrote the log
    assert str(s["meta_error"]).startswith("BrokenPipeError")


def test_virtual_run_prints_its_overshoot_next_to_simulate(tmp_path, gains_2ms, capsys):
    log, signals = tmp_path / "run.log", tmp_path / "run.npz"
    code = main(["--gains", str(gains_2ms), "--virtual", "--period-ms", "2", "--duration", "1.4",
                 "--log", str(log), "--signals", str(signals)])
    out = capsys.readouterr().out
    assert code == 0, out
    hil, offline_plant, offline_estimate = map(float, OVERSHOOT_LINE.search(out).groups())
    assert 1.0 < offline_plant < 20.0
    assert abs(hil - offline_plant) <= 1.0, out
    assert abs(hil - offline_estimate) <= 1.0, out
    assert "virtual drives: node 1 READY TO SWITCH ON, target torque 0" in out
    assert "cycles 700 " in out and "trip: none" in out
    s = np.load(signals)
    assert s["pose"].shape == (700, 4) and float(s["meta_period_s"]) == 2e-3
    assert s["pose"][:, 0].max() > 0.2 / 12  # it overshot the static deflection
    messages = read_log(log)
    assert f"CAN log: {log} ({len(messages)} frames)" in out
    assert all(abs(t) <= 1000 for torques in rpdo_torques(messages).values() for t in torques)


def _reader(stream, lines):
    for line in stream:
        lines.put(line)
    lines.put(None)


def test_sigint_ends_with_drives_disabled_and_the_log_complete(tmp_path, gains_2ms):
    log, signals = tmp_path / "run.log", tmp_path / "run.npz"
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "design.cli", "hil", "--gains", str(gains_2ms), "--virtual", "--period-ms", "2",
         "--duration", "120", "--log", str(log), "--signals", str(signals)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    out = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = lines.get(timeout=max(deadline - time.monotonic(), 0.1))
            assert line is not None, "".join(out)
            out.append(line)
            if "loop running" in line:
                break
        time.sleep(0.5)  # let it cycle
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    while (line := lines.get(timeout=10)) is not None:
        out.append(line)
    text = "".join(out)
    assert code == 130, text
    assert "trip: interrupted (SIGINT)" in text
    for node_id in (1, 2, 3, 4):
        assert f"node {node_id} READY TO SWITCH ON, target torque 0" in text  # the emulated drives themselves

    s = np.load(signals)
    cycles = s["t_s"].shape[0]
    assert cycles >= 1 and str(s["meta_trip"]) == "interrupted (SIGINT)"
    messages = read_log(log)
    assert f"({len(messages)} frames)" in text
    f = frames(messages)
    syncs = [i for i, (cob, _) in enumerate(f) if cob == 0x080]
    assert len(syncs) == cycles
    for node_id in (1, 2, 3, 4):  # every SYNC answered by each drive's position TPDO, and all logged
        assert sum(cob == 0x180 + node_id for cob, _ in f) == cycles
    torques = rpdo_torques(messages)
    assert all(len(t) >= cycles for t in torques.values())
    assert all(abs(t) <= 1000 for t_node in torques.values() for t in t_node)
    for node_id in (1, 2, 3, 4):
        assert last_rpdo(messages, node_id) == (0, 0x06)
    after_loop = f[syncs[-1]:]
    controlwords = [struct.unpack("<H", d)[0] for cob, d in after_loop if cob == 0x301]  # RPDO2
    assert controlwords[-2:] == [0x02, 0x06]  # quick stop, then disable


def test_busy_wait_makes_the_loop_spin_the_whole_period(gains_2ms):
    from hil.cli import build_parser, load_inputs, runner_config

    base = ["--gains", str(gains_2ms), "--virtual", "--realtime", "--period-ms", "2"]
    configs = []
    for extra in ([], ["--busy-wait"]):
        args = build_parser().parse_args(base + extra)
        params, gf, _ = load_inputs(args)
        configs.append(runner_config(args, params, gf))
    assert configs[0].spin_s < 2e-3 <= configs[1].spin_s
    assert configs[1].paced


def test_realtime_virtual_run_has_its_drives_in_a_second_process(tmp_path, gains_2ms, capsys):
    signals = tmp_path / "rt.npz"
    code = main(["--gains", str(gains_2ms), "--virtual", "--realtime", "--period-ms", "2", "--duration", "0.6",
                 "--velocity-cutoff-hz", "25", "--signals", str(signals)])
    out = capsys.readouterr().out
    # real time on a shared machine: a stall may trip the loop (watchdog, missing TPDOs); whatever
    # the timing, the drives end disabled with zero torque (the timing is bench_hil's to measure)
    assert code == 0 or (code == 1 and "trip: " in out and "trip: none" not in out), out
    assert "(drives in a second process)" in out
    if code == 0:
        assert "cycles 300 " in out and "trip: none" in out
    for node_id in (1, 2, 3, 4):  # powered off; FAULT too, where a starved loop let the plant fall
        assert re.search(f"node {node_id} (READY TO SWITCH ON|SWITCH ON DISABLED|FAULT), target torque 0", out), out
    s = np.load(signals)
    assert s["t_s"].shape[0] >= 1 and np.all(np.abs(s["torque_permille"]) <= 1000)


def test_the_run_is_the_files_controller_and_an_override_says_so(tmp_path, params, capsys):
    """A /2 file's structure, low-pass and compensated delay are what runs, and what the offline
    comparison simulates; --compensated-delay-ms overrides the delay with a warning."""
    gains = write_gains(tmp_path / "g.toml", params, controller=ControllerConfig(structure="predicted_gravity",
                                                                                 cutoff_hz=40.0),
                        compensated_delay_s=0.01)
    code = main(["--gains", str(gains), "--virtual", "--period-ms", "2", "--duration", "1.4",
                 "--compensated-delay-ms", "4"])
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    assert ("ragnar hil: warning: this run differs from the verified design: compensated delay 4 ms instead of the "
            "file's 10 ms (--compensated-delay-ms)") in captured.err
    assert ("controller predicted_gravity, compensated delay 4 ms, velocity difference, low-pass 40 Hz, "
            "3 FK iterations") in captured.out
    assert "no delay, quantised, predicted_gravity compensating 4 ms):" in captured.out
    assert "verified delays [0, 20] ms (not checked: lockstep is not paced)" in captured.out
    hil, _, offline_estimate = map(float, OVERSHOOT_LINE.search(captured.out).groups())
    # the run holds its quantised start estimate, simulate the exact start pose (exactness is test_hil_model's)
    assert abs(hil - offline_estimate) <= 2.0, captured.out


def test_a_virtual_start_below_the_files_margins_is_refused_with_a_pose_that_clears_them(tmp_path, params, capsys):
    """Home's parallel measure is 0.057; a file verified above 0.1 refuses --start-pose there before
    the compile, names the flag and a pose that clears the margins, and prints no run summary."""
    gains = write_gains(tmp_path / "g.toml", params, serial_margin=0.25, parallel_margin=0.1)
    code = main(["--gains", str(gains), "--virtual", "--start-pose", "0", "0", "-0.45", "0", "--duration", "0.2"])
    captured = capsys.readouterr()
    assert code == 2, captured.out + captured.err
    assert captured.err.startswith("ragnar hil: error: --start-pose 0 0 -0.45 0: the parallel singularity measure "
                                   "0.0571 below the gains file's margin 0.1"), captured.err
    assert "e.g. --start-pose -0.06 0 -0.45 0" in captured.err and captured.err.endswith("; nothing was sent\n")
    assert captured.out == ""  # no start line, no summary


def test_the_default_virtual_run_starts_inside_the_files_margins(tmp_path, params, capsys):
    """No --period-ms, no --start-pose: a 2 ms file whose margins exclude home runs at 2 ms from
    the nearest pose that clears them (x = -0.06 m: parallel 0.143, 1.3 x 0.1), ends cleanly, and
    its signal log (in a folder created for it) holds where the run came from."""
    from ragnar_jax.io import file_sha256, load_signals

    gains = write_gains(tmp_path / "g.toml", params, serial_margin=0.25, parallel_margin=0.1)
    signals = tmp_path / "new" / "folder" / "run.npz"
    argv = ["--gains", str(gains), "--virtual", "--duration", "1.4", "--signals", str(signals)]
    code = main(argv)
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"ragnar hil: created the folder {signals.parent} (for --signals)" in out
    assert "period 2 ms, 1.4 s" in out
    assert ("virtual Ragnar (lockstep) at pose [-0.06, 0.0, -0.45, 0.0] (not home: its parallel measure 0.057 is "
            "below the gains file's margin 0.1; this is the nearest pose to home with 1.3 x the margins") in out
    assert "cycles 700 " in out and "trip: none" in out and OVERSHOOT_LINE.search(out), out
    log = load_signals(signals, drive=params.drive)
    meta = {key: value.item() for key, value in log.meta.items() if value.ndim == 0}
    assert meta["input_kind"] == "gains" and meta["input_path"] == str(gains)
    assert meta["input_sha256"] == file_sha256(gains) and meta["params_digest"] == params_digest(params)
    assert meta["params_source"] == "the built-in robot" and meta["tool_version"] == rj.__version__
    assert meta["command"] == "ragnar hil " + " ".join(argv) and meta["virtual"] is True
    assert datetime.datetime.fromisoformat(meta["started_utc"]).utcoffset() == datetime.timedelta(0)
    np.testing.assert_array_equal(log.meta["start_pose"], [-0.06, 0.0, -0.45, 0.0])
    assert log.pose[0, 0] == pytest.approx(-0.06, abs=1e-3)  # the estimate started where the robot stood


def test_the_runners_start_check_refuses_without_a_summary(tmp_path, params, capsys):
    """The virtual robot's platform is 40 mm off in x from the controller's model: at --start-pose
    -0.06 (clear of the margins) the estimate is near x = -0.02, below the parallel margin, so
    the Runner does not enable. That is a refusal (exit 2) with the flag to fix it, and no run summary."""
    from ragnar_jax.io import save_params

    geometry = params.geometry
    shifted = tmp_path / "shifted.toml"
    save_params(params._replace(geometry=geometry._replace(
        attach=np.asarray(geometry.attach) + np.array([0.04, 0.0, 0.0]))), shifted)
    gains = write_gains(tmp_path / "g.toml", params, serial_margin=0.25, parallel_margin=0.1)
    code = main(["--gains", str(gains), "--virtual", "--virtual-params", str(shifted), "--start-pose", "-0.06", "0",
                 "-0.45", "0", "--duration", "0.2"])
    captured = capsys.readouterr()
    assert code == 2, captured.out + captured.err
    assert captured.err.startswith("ragnar hil: error: not enabling: at the start pose the parallel singularity "
                                   "measure"), captured.err
    assert "e.g. --start-pose -0.06 0 -0.45 0" in captured.err
    assert captured.err.endswith("; the drives were not enabled, no torque was sent\n"), captured.err
    assert "loop running" not in captured.out
    assert "cycles" not in captured.out + captured.err and "nan" not in captured.out + captured.err


def test_bad_overrides_are_refused(tmp_path, gains_2ms, capsys):
    for flag, value, reason in (("--compensated-delay-ms", "-1", "--compensated-delay-ms must be a delay >= 0 ms"),
                                ("--velocity-cutoff-hz", "nan", "--velocity-cutoff-hz must be a frequency > 0 Hz")):
        assert main(["--gains", str(gains_2ms), "--virtual", "--period-ms", "2", flag, value]) == 2
        assert reason in capsys.readouterr().err


def test_a_v1_file_runs_the_estimate_structure_without_margins(tmp_path, params, capsys):
    """A ragnar-gains/1 file: today's law at the estimate, no compensation, no low-pass, no margins."""
    data = gains_file_to_dict(GainsFile(TUNED, 2e-3, (0.0, 0.02), tuple(params.workspace.lower.tolist()),
                                        tuple(params.workspace.upper.tolist()), params_digest(params), "0", "now",
                                        "test"))
    data["schema"] = "ragnar-gains/1"
    del data["controller"], data["validity"]["serial_margin"], data["validity"]["parallel_margin"]
    del data["provenance"]["verified_sha256"]  # an older version wrote no digests
    f = tmp_path / "v1.toml"
    f.write_text(tomli_w.dumps(data))
    code = main(["--gains", str(f), "--virtual", "--period-ms", "2", "--duration", "0.2"])
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    assert "controller estimate, compensated delay 0 ms, velocity difference, low-pass off" in captured.out
    assert "singularity margins none in the file" in captured.out
    assert captured.err == (f"ragnar hil: warning: {f} cannot be checked against what ragnar tune verified (written "
                            "by an older version, without digests of its content); re-run ragnar tune to have it "
                            "checked\n")
    assert "checks off: watchdog, statusword age, singularity margins, delay" in captured.out


def test_an_excitation_runs_on_a_virtual_robot_of_other_parameters_and_identify_reads_its_log(tmp_path, params,
                                                                                              capsys):
    from ragnar_jax.io import load_signals, save_params

    spec = tmp_path / "excite.toml"
    spec.write_text('schema = "ragnar-excite/1"\nduration_s = 1.5\nfade_s = 0.5\n')
    heavier = tmp_path / "heavier.toml"
    save_params(params._replace(inertia=params.inertia._replace(effector_mass=np.float64(0.2))), heavier)
    signals = tmp_path / "run.npz"
    code = main(["--excite", str(spec), "--virtual", "--virtual-params", str(heavier), "--signals", str(signals)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"excitation {spec} (1.5 s multi-sine)" in out and f"with the parameters of {heavier}" in out
    log = load_signals(signals, drive=params.drive)
    assert log.t_s.size == 1500 and float(log.meta["torque_slope_permille_per_s"]) > 0
    assert np.ptp(log.pose, axis=0).min() > 1e-3  # every axis moved


def test_excitation_arguments_are_checked_before_a_frame(tmp_path, capsys):
    spec = tmp_path / "excite.toml"
    spec.write_text('schema = "ragnar-excite/1"\nduration_s = 1.5\nfade_s = 0.5\n')
    assert main(["--excite", str(spec), "--virtual", "--duration", "3"]) == 2
    assert "--duration does not apply to --excite" in capsys.readouterr().err
    assert main(["--excite", str(spec), "--virtual", "--period-ms", "2"]) == 2
    assert "runs at a 1 ms control period" in capsys.readouterr().err
    spec.write_text('schema = "ragnar-excite/1"\namplitude = [0.04, 0.07, 0.06, 0.4]\n')
    assert main(["--excite", str(spec), "--virtual"]) == 2
    assert "leaves the workspace box on axis p" in capsys.readouterr().err
    assert main(["--gains", str(spec), "--excite", str(spec), "--virtual"]) == 2  # one task at a time (argparse)
