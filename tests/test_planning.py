"""design.planning without the closed loop: the spec's checks, pairs on opposite sides of the
singular surface refused with the reason, the schedule stiff in transfer and soft at contact,
time scales that keep the dwells, and the timing optimiser's reference figures."""

import numpy as np
import pytest

from design import planning as dp
from ragnar_jax import trajectory as tr


def test_spec_checks():
    spec = dp.PlanSpec.from_dict({"schema": "ragnar-plan-spec/1", "payload_kg": 0.2, "steps": 3,
                                  "delays_s": [0.0, 0.02]})
    assert spec.payload_kg == 0.2 and spec.delays_s == (0.0, 0.02)
    with pytest.raises(ValueError, match="unknown key"):
        dp.PlanSpec.from_dict({"speed": 2})
    with pytest.raises(ValueError, match="pick must have 4 values"):
        dp.PlanSpec.from_dict({"pick": [0.0, 0.0, -0.45]})
    with pytest.raises(ValueError, match="force_limit_n must be > 0"):
        dp.PlanSpec.from_dict({"force_limit_n": 0.0})
    with pytest.raises(ValueError, match="steps must be an integer"):
        dp.PlanSpec.from_dict({"steps": 2.5})
    assert spec.controller_config().friction_compensation  # the default
    off = dp.PlanSpec.from_dict({"friction_compensation": False})
    assert not off.controller_config().friction_compensation
    with pytest.raises(ValueError, match="friction_compensation must be a bool"):
        dp.PlanSpec.from_dict({"friction_compensation": "no"})


def test_opposite_sides_refused(params):
    spec = dp.PlanSpec()
    with pytest.raises(ValueError, match="opposite sides of the parallel-singular surface"):
        dp.make_task(params, spec, [-0.13, -0.10, -0.45, 0.0], [0.12, 0.0, -0.45, 0.0])


def test_schedule_and_scales(params):
    spec = dp.PlanSpec()
    task = dp.make_task(params, spec, spec.pick, spec.place)
    names = task.cycle.names
    kp, zeta = dp.default_schedule(spec, names)
    assert np.all(kp[names.index("contact")] < kp[names.index("transfer")])
    scale = np.full(len(names), 0.5)
    plan = dp.build_plan(spec, task, scale, kp, zeta)
    base = task.cycle.motion
    dur = np.asarray(tr.segment_durations(plan.motion.t_jerk, plan.motion.t_acc, plan.motion.t_cruise))
    own = np.asarray(tr.segment_durations(base.t_jerk, base.t_acc, base.t_cruise))
    for k, name in enumerate(names):
        want = own[k] if name in ("contact", "release") else 0.5 * own[k]
        assert dur[k] == pytest.approx(want), name
    # the jerk-limited profile stays continuous when scaled: the peaks go as 1/s^n
    peaks = tr.segment_peaks(plan.motion)
    ref = tr.segment_peaks(base)
    k = names.index("transfer")
    np.testing.assert_allclose(np.asarray(peaks.acceleration)[k], 4 * np.asarray(ref.acceleration)[k])


def test_cli_refuses_a_bad_spec(tmp_path, capsys):
    from design.cli import main

    spec = tmp_path / "plan.toml"
    spec.write_text('schema = "ragnar-plan-spec/1"\nforce_limit_n = -1.0\n')
    assert main(["plan", "--spec", str(spec), "--out", str(tmp_path / "out")]) == 2
    assert "force_limit_n must be > 0" in capsys.readouterr().err


def test_schedule_selection_breaks_near_ties_by_place_error():
    from design.planning import TIE_RATIO, select_schedule

    row = lambda div, worst, label, place: (div, worst, label, None, None,  # noqa: E731
                                            {"place_error": place})
    stiff, soft = row(False, 0.87, "x1", 0.22e-3), row(False, 0.86, "x0.5", 0.37e-3)
    assert select_schedule([stiff, soft])[2] == "x1"  # 0.01 apart: the better place wins
    far = row(False, 0.86 - 2 * TIE_RATIO, "x0.5", 0.37e-3)
    assert select_schedule([stiff, far])[2] == "x0.5"  # a real margin wins
    assert select_schedule([row(True, 0.1, "div", 0.0), stiff])[2] == "x1"  # never a divergence
