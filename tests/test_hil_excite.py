"""The identification excitation on the virtual Ragnar (lockstep): the same run as the offline
virtual excitation of design.excitation, and a refusal away from its centre."""

import uuid

import can
import numpy as np
import pytest

from design.excitation import simulate_log
from hil.excite import excitation_controller
from hil.loop import Runner, RunnerConfig
from hil.model import EstimateLost, RagnarPlant
from hil.virtual import VirtualConfig, VirtualRagnar
from hil_rig import drive_settings
from ragnar_jax.excitation import ExcitationSpec

SPEC = ExcitationSpec(duration_s=1.5, fade_s=0.5)


def _run(params, tmp_path, start, n_cycles):
    channel = f"hil-excite-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    robot = VirtualRagnar(buses[0], RagnarPlant(params, start, dt_s=SPEC.period_s),
                          VirtualConfig(mode="lockstep", period_s=SPEC.period_s))
    config = RunnerConfig(period_s=SPEC.period_s, paced=False, drive=drive_settings(),
                          signal_log=tmp_path / "run.npz")
    init_state, control_step, _ = excitation_controller(params, SPEC)
    try:
        robot.start()
        return Runner(buses[1], config, control_step, init_state).run(n_cycles * SPEC.period_s)
    finally:
        robot.stop()
        for bus in buses:
            bus.shutdown()


def test_the_excitation_on_the_virtual_drives_is_the_offline_virtual_run(params, tmp_path):
    n = int(round(SPEC.duration_s / SPEC.period_s))
    report = _run(params, tmp_path, np.asarray(SPEC.centre), n)
    assert report.clean and report.cycles == n, report.summary()
    hil = np.load(tmp_path / "run.npz")
    offline, _ = simulate_log(params, params, SPEC)
    # The jitted HIL cycle and the scanned offline one differ in the last bits; at kp 400 one
    # count of difference moves the command by tens of per mille, so the runs agree exactly at
    # first and then only as motions: the same path to a few counts, torques of the same size.
    np.testing.assert_array_equal(hil["counts"][:40], offline["counts"][:40])
    dc = np.abs(hil["counts"][:n] - offline["counts"])
    rms = lambda x: np.sqrt(np.mean(np.square(x.astype(float)), axis=0))  # noqa: E731
    ratio = rms(hil["torque_permille"][:n]) / rms(offline["torque_permille"])
    print("max count difference", dc.max(), "torque rms ratio", ratio)
    assert dc.max() <= 6 and np.all(np.abs(ratio - 1) < 0.1)
    assert np.ptp(hil["pose"][:n], axis=0).min() > 1e-3  # every axis moved


def test_an_excitation_away_from_its_centre_is_refused_before_enabling(params, tmp_path):
    start = np.asarray(SPEC.centre) + np.array([0.02, 0.0, 0.0, 0.0])
    with pytest.raises(EstimateLost, match="excitation starts at its centre"):
        _run(params, tmp_path, start, 10)
