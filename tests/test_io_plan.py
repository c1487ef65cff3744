"""Plan files (ragnar-plan/1): the round trip, and malformed plans refused with a message that
names the problem before anything uses them."""

import tomllib

import numpy as np
import pytest
import tomli_w

import ragnar_jax as rj
from ragnar_jax import contact as ct, io, plan as pl, trajectory as tr

PICK = np.array([-0.13, -0.10, -0.45, 0.0])
PLACE = np.array([-0.02, 0.10, -0.45, 0.0])


@pytest.fixture(scope="module")
def plan_file(params):
    cycle = tr.pick_and_place(PICK, PLACE, params=params)
    plan = pl.build(cycle, ct.object_at(params, PICK),
                    kp={"default": [400.0, 400.0, 400.0, 4.0], "contact": [80.0, 80.0, 60.0, 2.0]},
                    zeta=0.7, payload=0.1)
    return io.PlanFile(plan, (0.0, 0.01, 0.02), (0.0, 0.5), io.params_digest(params),
                       rj.__version__, "2026-12-16T00:00:00Z", "ragnar plan --spec plan.toml",
                       {"cycle_time_s": 1.2, "divergences": 0}, rj.controller.ControllerConfig(
                           structure="predicted_gravity", cutoff_hz=80.0), 0.01)


def test_round_trip(tmp_path, plan_file):
    path = tmp_path / "plan.toml"
    io.save_plan(path, plan_file)
    back = io.load_plan(path)
    p, q = plan_file.plan, back.plan
    for a, b in zip(p.motion, q.motion):
        np.testing.assert_array_equal(np.asarray(a), b)
    np.testing.assert_array_equal(p.kp, q.kp)
    np.testing.assert_array_equal(p.zeta, q.zeta)
    for a, b in zip(p.contact, q.contact):
        np.testing.assert_array_equal(a, b)
    assert (q.phase_names, q.damping_law, q.margins, q.control_period, float(q.payload)) == \
        (p.phase_names, p.damping_law, p.margins, p.control_period, 0.1)
    assert back.controller == plan_file.controller and back.compensated_delay_s == 0.01
    assert (back.delays_s, back.payloads_kg, back.metrics) == \
        (plan_file.delays_s, plan_file.payloads_kg, plan_file.metrics)
    io.save_plan(tmp_path / "again.toml", back)
    assert (tmp_path / "again.toml").read_text() == path.read_text()
    assert back.edited == ()


def test_an_edited_plan_names_what_was_edited(tmp_path, plan_file):
    data = io.plan_file_to_dict(plan_file)
    data["schedule"]["kp"][0][2] = 4000.0
    data["provenance"]["command"] = "edited by hand"  # provenance is not verified content
    path = tmp_path / "plan.toml"
    path.write_text(tomli_w.dumps(data))
    assert io.load_plan(path).edited == ("schedule",)
    del data["provenance"]["verified_sha256"]
    path.write_text(tomli_w.dumps(data))
    assert io.load_plan(path).edited is None


def test_malformed_plans_refused(tmp_path, plan_file):
    good = io.plan_file_to_dict(plan_file)

    def refused(match, edit):
        data = tomllib.loads(tomli_w.dumps(good))
        edit(data)
        path = tmp_path / "bad.toml"
        path.write_text(tomli_w.dumps(data))
        with pytest.raises(ValueError, match=match) as err:
            io.load_plan(path)
        assert str(path) in str(err.value)

    refused("schema must be 'ragnar-plan/1'", lambda d: d.update(schema="ragnar-gains/2"))
    refused("not a plan file", lambda d: d.pop("schema"))
    refused("unknown key", lambda d: d.update(extra=1))
    refused("missing key 'kp'", lambda d: d["schedule"].pop("kp"))
    refused("phase_start_s is not monotonic",
            lambda d: d["timing"]["phase_start_s"].__setitem__(3, 0.0))
    refused("disagrees with the segment durations",
            lambda d: d["timing"]["phase_start_s"].__setitem__(-1, 9.0))
    refused("timing.t_cruise_s: negative", lambda d: d["timing"]["t_cruise_s"].__setitem__(2, -0.1))
    refused("timing.t_acc_s: NaN", lambda d: d["timing"]["t_acc_s"].__setitem__(2, float("nan")))
    refused("waypoint.*not finite|row 3 is not finite",
            lambda d: d["waypoints"]["pose"][3].__setitem__(0, float("nan")))
    refused("outside the workspace box", lambda d: d["waypoints"]["pose"][5].__setitem__(0, 0.5))

    def across(d):  # the place on the other side of the parallel-singular surface
        for k in (5, 6, 7):
            d["waypoints"]["pose"][k][0] = 0.10
    refused("crosses the parallel-singular surface", across)
    refused("schedule.kp: expected shape", lambda d: d["schedule"]["kp"].pop())
    refused(r"plan.zeta: phase 0", lambda d: d["schedule"]["zeta"][0].__setitem__(1, -0.7))
    refused("validity.delays_s", lambda d: d["validity"].update(delays_s=[]))
    refused("params_sha256", lambda d: d["provenance"].update(params_sha256="abc"))
    refused("contact.radius", lambda d: d["contact"].update(radius=0.0))
    refused("metrics.cycle_time_s", lambda d: d["metrics"].update(cycle_time_s=float("nan")))
    with pytest.raises(ValueError, match="not a valid TOML"):
        (tmp_path / "junk.toml").write_text("schema = [")
        io.load_plan(tmp_path / "junk.toml")


def test_save_refuses_a_plan_it_would_not_load(tmp_path, plan_file):
    bad = plan_file.plan.replace(kp=np.zeros((9, 4)))
    with pytest.raises(ValueError, match="plan to save: plan.kp"):
        io.save_plan(tmp_path / "p.toml", io.PlanFile(**{**plan_file.__dict__, "plan": bad}))
    assert not (tmp_path / "p.toml").exists()
