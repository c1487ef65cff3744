"""ragnar identify on virtual logs: the nominal robot comes back within its standard errors,
a perturbed one close to its hidden values, a parameter without information keeps its prior,
and the written file round-trips.

Every identify call also checks that the torque residual is linear in the fitted parameters
(the linearised fit relies on it) and raises if it is not."""

import jax.numpy as jnp
import numpy as np
import pytest

from design.excitation import hold_arm_poses, prescribed_log, simulate_log
from ragnar_jax.excitation import ExcitationSpec
from design.identify import IdentifyOptions, identify, predicted_angles, run_identify
from ragnar_jax import identification as idn
from ragnar_jax.dynamics import forward_dynamics
from ragnar_jax.io import load_params, load_provenance, load_signals, save_signals

SPEC = ExcitationSpec(duration_s=20.0)


def perturbed(params):
    """Masses and inertias off by up to +-30 %, a 0.2 kg payload, friction per arm."""
    inr, f = params.inertia, params.friction
    return params._replace(
        inertia=inr._replace(effector_mass=np.float64(0.1 * 1.2 + 0.2),
                             subplatform_mass=np.array([0.05 * 0.75, 0.05 * 1.15]),
                             effector_inertia=np.float64(1e-4 * 1.3),
                             proximal_mass=np.float64(0.16 * 0.8),
                             proximal_inertia=np.float64(0.0035 * 1.25),
                             distal_mass=np.float64(0.126 * 1.3)),
        friction=f._replace(coulomb=np.array([0.02, 0.03, 0.04, 0.05]),
                            viscous=np.array([0.01, 0.02, 0.015, 0.025])))


def write_log(tmp, name, plant, prior, spec):
    arrays, meta = simulate_log(plant, prior, spec)
    path = tmp / name
    save_signals(path, arrays, meta)
    return path


@pytest.fixture(scope="module")
def nominal_log(params, tmp_path_factory):
    return write_log(tmp_path_factory.mktemp("nominal"), "nominal.npz", params, params,
                     SPEC.replace(seed=2))


@pytest.fixture(scope="module")
def hidden_logs(params, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hidden")
    return [write_log(tmp, f"hidden{s}.npz", perturbed(params), params, SPEC.replace(seed=s))
            for s in (0, 1)]


def test_arm_torques_invert_forward_dynamics(params):
    p = perturbed(params)
    rng = np.random.default_rng(0)
    pose = np.array([[0.0, 0.0, -0.45, 0.0], [0.1, -0.1, -0.4, 0.1], [-0.05, 0.05, -0.42, -0.1]])
    pose_dot = 0.3 * rng.normal(size=(3, 4))
    tau = rng.normal(size=(3, 4))
    acc = forward_dynamics(p, pose, pose_dot, tau)
    back = idn.arm_torques(p, jnp.asarray(pose), jnp.asarray(pose_dot), acc)
    np.testing.assert_allclose(back, tau, atol=1e-12)


def test_nominal_robot_comes_back_within_standard_errors(params, nominal_log):
    rep, _ = identify(params, [load_signals(nominal_log, drive=params.drive)])
    ok = rep.identifiable
    assert ok.sum() >= 7, rep.table()  # at least the masses and inertias of the arms
    z = (rep.value[ok] - rep.prior[ok]) / rep.std_error[ok]
    assert np.all(np.abs(z) < 3.0), rep.table()
    assert np.array_equal(rep.value[~ok], rep.prior[~ok])
    assert rep.rms_fit_nm <= rep.rms_prior_nm + 1e-12


def test_perturbed_robot_is_recovered(params, hidden_logs):
    hidden = perturbed(params)
    rep, _ = identify(params, [load_signals(p, drive=params.drive) for p in hidden_logs])
    truth = idn.values_of(hidden, rep.names)
    err = np.abs(rep.value - truth) / np.abs(truth)
    is_friction = np.array([n.startswith("friction") for n in rep.names])
    # measured on these logs: every parameter identifiable, worst errors 0.8 % on the masses
    # and inertias and 1.2 % on friction; the bounds are 5 % and 10 %
    assert rep.identifiable.all(), rep.table()
    assert np.all(err[~is_friction] < 0.05), rep.table()
    assert np.all(err[is_friction] < 0.10), rep.table()
    assert rep.rms_fit_nm < 0.05 * rep.rms_prior_nm


def test_friction_of_an_arm_that_never_moved_keeps_its_prior(params, tmp_path):
    hidden = perturbed(params)
    prior = params._replace(friction=params.friction._replace(
        coulomb=np.array([0.0, 0.0, 0.0, 0.03]), viscous=np.array([0.0, 0.0, 0.0, 0.01])))
    spec = SPEC.replace(seed=0)  # 20 s: the shapes of the other logs
    arrays, meta = prescribed_log(hidden, hold_arm_poses(params, spec, arm=3), spec.period_s)
    assert np.ptp(arrays["counts"][:, 3]) == 0 and np.ptp(arrays["counts"][:, 0]) > 100
    save_signals(tmp_path / "still4.npz", arrays, meta)
    rep, _ = identify(prior, [load_signals(tmp_path / "still4.npz", drive=params.drive)])
    for name, value in (("friction.coulomb[3]", 0.03), ("friction.viscous[3]", 0.01)):
        j = rep.names.index(name)
        assert not rep.identifiable[j], rep.table()
        assert rep.value[j] == value
        assert rep.rel_std_error[j] > 10  # no information at all, not a near miss
    assert rep.identifiable[rep.names.index("friction.coulomb[0]")]
    assert rep.identifiable[rep.names.index("inertia.effector_mass")]
    assert "unidentifiable: kept prior" in rep.table()


def test_command_writes_a_loadable_file_with_provenance(params, nominal_log, tmp_path, capsys):
    from design.cli import main

    out = tmp_path / "identified.toml"
    rc = main(["identify", "--signals", str(nominal_log), "--out", str(out),
               "--plots", str(tmp_path / "plots")])
    assert rc == 0
    q = load_params(out)  # what tune, sweep and hil --params read
    assert abs(float(q.inertia.effector_mass) - 0.1) < 0.01
    prov = load_provenance(out)
    sig = load_signals(nominal_log)
    assert prov["signals"][0]["sha256"] == sig.sha256
    assert prov["tool"] == "ragnar identify" and prov["fit_rms_nm"] > 0
    assert (tmp_path / "plots" / "identify_torques.png").stat().st_size > 10_000
    assert (tmp_path / "plots" / "identify_angles.png").stat().st_size > 10_000
    assert "identified" in capsys.readouterr().out


def test_the_true_model_predicts_the_logged_angles_and_a_wrong_one_does_not(params, hidden_logs):
    # windows restart from the log's state under the torques the drives applied: the robot's own
    # parameters stay within a few encoder counts, the nominal ones (30 % off, no payload) drift
    log = load_signals(hidden_logs[0], drive=params.drive)
    pred = predicted_angles([perturbed(params), params], log, IdentifyOptions(), window_s=0.1)
    count = 2 * np.pi / (params.drive.counts_per_rev * params.drive.belt_ratio)
    rms = [float(np.sqrt(np.mean((p - pred.measured) ** 2))) for p in pred.predicted]
    assert pred.measured.shape == pred.predicted[0].shape and pred.t_s.size > 10_000
    assert rms[0] < 2 * count, (rms, count)
    assert rms[1] > 2 * rms[0], (rms, count)


def test_bad_log_writes_nothing(params, nominal_log, tmp_path, capsys):
    from design.cli import main

    data = nominal_log.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[:1000])
    out = tmp_path / "identified.toml"
    rc = main(["identify", "--signals", str(nominal_log), "--signals",
               str(tmp_path / "cut.npz"), "--out", str(out)])
    assert rc == 2
    assert "cut.npz: not a readable NPZ signal log" in capsys.readouterr().err
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["cut.npz"]


def test_the_applied_torque_follows_the_commands_at_the_drives_slope():
    from design.identify import applied_permille

    cmd = np.array([[0, 0], [250, -30], [250, -30], [0, 0]], float)
    np.testing.assert_array_equal(applied_permille(cmd, 0.0, 1e-3), cmd)  # no slope: as sent
    np.testing.assert_array_equal(applied_permille(cmd, 1e5, 1e-3),  # 100 per mille per 1 ms cycle
                                  [[0, 0], [100, -30], [200, -30], [100, 0]])
