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
from hil.safety import SafetyConfig
from hil.virtual import VirtualConfig, VirtualRagnar
from hil_rig import LOCKSTEP_HEARTBEAT_TIMEOUT_S, LOCKSTEP_TPDO_TIMEOUT_S, drive_settings
from ragnar_jax.excitation import ExcitationSpec

SPEC = ExcitationSpec(duration_s=1.5, fade_s=0.5)


def _run(params, tmp_path, start, n_cycles, **drive):
    channel = f"hil-excite-{uuid.uuid4().hex}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(2)]
    robot = VirtualRagnar(buses[0], RagnarPlant(params, start, dt_s=SPEC.period_s),
                          VirtualConfig(mode="lockstep", period_s=SPEC.period_s))
    config = RunnerConfig(period_s=SPEC.period_s, paced=False, drive=drive_settings(**drive),
                          tpdo_timeout_s=LOCKSTEP_TPDO_TIMEOUT_S,
                          safety=SafetyConfig(heartbeat_timeout_s=LOCKSTEP_HEARTBEAT_TIMEOUT_S),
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
    """Count for count and per mille for per mille. The offline run has no torque slope, so the
    drives' 0x6087 is set where it never binds: at the runner's 100 per mille per ms the offline
    torque steps past it at cycle 37 and the runs part (as motions, a count or two) at cycle 45.
    The jitted HIL cycle and the scanned offline one are two programs, but no rounding of this
    run comes near a half count or step (the plant's gravity moved by 1e-9 flips none, by 1e-8
    the first), so their last bits, whatever the CPU, cannot part them."""
    n = int(round(SPEC.duration_s / SPEC.period_s))
    report = _run(params, tmp_path, np.asarray(SPEC.centre), n, torque_slope_permille_per_s=10**8)
    assert report.clean and report.cycles == n, report.summary()
    hil = np.load(tmp_path / "run.npz")
    offline, _ = simulate_log(params, params, SPEC)
    np.testing.assert_array_equal(hil["counts"][:n], offline["counts"])
    np.testing.assert_array_equal(hil["torque_permille"][:n], offline["torque_permille"])
    np.testing.assert_allclose(hil["pose"][:n], offline["pose"], rtol=0, atol=1e-12)  # 6e-15 here
    assert np.ptp(hil["pose"][:n], axis=0).min() > 1e-3  # every axis moved


def test_an_excitation_away_from_its_centre_is_refused_before_enabling(params, tmp_path):
    start = np.asarray(SPEC.centre) + np.array([0.02, 0.0, 0.0, 0.0])
    with pytest.raises(EstimateLost, match="excitation starts at its centre"):
        _run(params, tmp_path, start, 10)
