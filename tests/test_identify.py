"""ragnar identify on virtual logs: the nominal robot comes back within its standard errors
and a biased fit does not, a perturbed one close to its hidden values, a parameter without
information keeps its prior, the fit converges and does not move with the last digits of its
input, an unconverged fit or an unwritable output is an error, and the written file
round-trips.

Every identify call also checks that the torque residual is linear in the fitted parameters
(the linear fit relies on it) and raises if it is not."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from design.excitation import hold_arm_poses, prescribed_log, simulate_log
from ragnar_jax.excitation import ExcitationSpec
import design.identify as ident
from design.identify import IdentifyOptions, bounded_lstsq, identify, predicted_angles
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


@pytest.fixture(scope="module")
def nominal_fit(params, nominal_log):
    return identify(params, [load_signals(nominal_log, drive=params.drive)])[0]


#: False-alarm probability of the chi-square check below: the chance that an unbiased fit
#: with honest standard errors fails it on one log.
FALSE_ALARM = 1e-6


def chi_square(rep, truth):
    """(statistic, bound): the squared distance of the identified values from `truth` in the
    metric of their covariance, and the chi-square quantile it stays under with probability
    1 - FALSE_ALARM. A value at a bound (friction of a robot without any) is where the bounded
    fit projected it, which is only nearer the truth (a projection onto a convex set that holds
    the truth), so the bound holds there too."""
    ok = rep.identifiable
    z = (rep.value[ok] - truth[ok]) / rep.std_error[ok]
    return float(z @ np.linalg.solve(rep.correlation, z)), stats.chi2.isf(FALSE_ALARM, ok.sum())


def test_nominal_robot_comes_back_within_standard_errors(params, nominal_fit):
    rep = nominal_fit
    ok = rep.identifiable
    assert ok.sum() >= 7, rep.table()  # at least the masses and inertias of the arms
    # one statistical check of the whole vector at a false-alarm rate of 1e-6, not |z| < 3
    # on each of 15 parameters (a 4 % chance per log); measured here 13.4, bound 56.5
    stat, bound = chi_square(rep, rep.prior)
    assert stat < bound, (stat, bound, rep.table())
    assert np.array_equal(rep.value[~ok], rep.prior[~ok])
    assert rep.rms_fit_nm <= rep.rms_prior_nm
    lower = np.array([idn.parameter(n).lower for n in rep.names])
    assert np.all(rep.value >= lower) and np.any(rep.value == 0.0)  # friction at its bound


def test_a_biased_fit_fails_the_same_check(params, nominal_log):
    # torques read 1 % high (a wrong torque constant): every identified value is 1 % high,
    # tens of standard errors; measured here a statistic of 3.7e4 against 56.5 (0.1 %: 405)
    sig = load_signals(nominal_log, drive=params.drive)
    biased = sig._replace(torque_permille=1.01 * np.asarray(sig.torque_permille, float))
    rep, _ = identify(params, [biased])
    stat, bound = chi_square(rep, rep.prior)
    assert stat > 10 * bound, (stat, bound, rep.table())


def test_the_fit_converges_and_says_so(nominal_fit):
    assert nominal_fit.solver.startswith("converged (lsq_linear bvls"), nominal_fit.solver
    assert nominal_fit.solver in nominal_fit.table()


def test_the_fit_does_not_move_with_the_last_digits_of_the_torques(params, nominal_log,
                                                                    nominal_fit):
    # 1e-12 relative noise on the logged torques: the same selection and, within a ten
    # thousandth of a standard error, the same values (measured: 4e-10 of one), with six
    # friction coefficients at their bound
    sig = load_signals(nominal_log, drive=params.drive)
    tau = np.asarray(sig.torque_permille, float)
    noisy = tau * (1 + 1e-12 * np.random.default_rng(3).standard_normal(tau.shape))
    assert not np.array_equal(noisy, tau)
    rep, _ = identify(params, [sig._replace(torque_permille=noisy)])
    ok = nominal_fit.identifiable
    np.testing.assert_array_equal(rep.identifiable, ok)
    assert np.all(np.abs(rep.value[ok] - nominal_fit.value[ok])
                  < 1e-4 * nominal_fit.std_error[ok]), rep.table()
    np.testing.assert_allclose(rep.rel_std_error, nominal_fit.rel_std_error, rtol=1e-6)


def test_bounded_lstsq_solves_to_optimality_and_refuses_to_stop_early():
    # the unbounded solution breaks two bounds, the bounded one keeps only one of them
    a = np.array([[0.0, 3, 0], [-3, 1, 1], [-3, 0, -1], [1, 1, -3]])
    b = np.array([-2.0, -3, 2, -2])
    fit = bounded_lstsq(a, b, np.zeros(3))
    g = a.T @ (a @ fit.x - b)  # KKT: zero gradient where free, pointing up at a bound
    np.testing.assert_array_equal(fit.at_bound, [False, True, False])
    assert np.all(np.abs(g[~fit.at_bound]) < 1e-12) and np.all(g[fit.at_bound] > 0.1)
    np.testing.assert_allclose(fit.x, [0.07, 0.0, 0.11], atol=1e-12)
    with pytest.raises(ValueError, match="did not converge"):
        bounded_lstsq(a, b, np.zeros(3), max_iter=1)  # stops at [0.053, 0, 0]


def test_perturbed_robot_is_recovered(params, hidden_logs):
    hidden = perturbed(params)
    rep, _ = identify(params, [load_signals(p, drive=params.drive) for p in hidden_logs])
    truth = idn.values_of(hidden, rep.names)
    err = np.abs(rep.value - truth) / np.abs(truth)
    is_friction = np.array([n.startswith("friction") for n in rep.names])
    # measured on these logs: every parameter identifiable, worst errors 0.78 % on the masses
    # and inertias (effector_inertia) and 1.23 % on friction (viscous[3]); the bounds
    # are 5 % and 10 %
    assert rep.solver.startswith("converged"), rep.table()
    assert rep.identifiable.all(), rep.table()
    assert np.all(err[~is_friction] < 0.05), rep.table()
    assert np.all(err[is_friction] < 0.10), rep.table()
    assert rep.rms_fit_nm < 0.05 * rep.rms_prior_nm
    stat, bound = chi_square(rep, truth)  # and within its standard errors: measured 15.8
    assert stat < bound, (stat, bound, rep.table())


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
    # the others still come from the moving arms (arm 4's constant rounding, an unknown
    # offset of up to half a count, costs arm 1's friction its precision here)
    for name in ("friction.coulomb[1]", "friction.viscous[1]", "inertia.effector_mass"):
        assert rep.identifiable[rep.names.index(name)], rep.table()
    assert not rep.ok and "too little motion: arm(s) 4 (" in "\n".join(rep.problems())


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


def written(folder):
    """The files under `folder` (names relative to it), and any staging folder left over."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*")
                  if p.is_file() or p.name.startswith("."))


def test_bad_log_writes_nothing(params, nominal_log, tmp_path, capsys):
    from design.cli import main

    data = nominal_log.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[:1000])
    out = tmp_path / "identified.toml"
    rc = main(["identify", "--signals", str(nominal_log), "--signals",
               str(tmp_path / "cut.npz"), "--out", str(out), "--plots", str(tmp_path / "plots")])
    assert rc == 2
    assert "cut.npz: not a readable NPZ signal log" in capsys.readouterr().err
    assert not out.exists() and written(tmp_path) == ["cut.npz"]


def test_an_unconverged_fit_is_an_error_and_writes_nothing(params, nominal_log, tmp_path,
                                                           monkeypatch, capsys):
    from design.cli import main

    real = ident.lsq_linear
    # the same problem, but a solver that stops after one step (friction's bounds are active
    # on the nominal log, so the unbounded solution is not the answer)
    monkeypatch.setattr(ident, "lsq_linear", lambda *a, **k: real(
        *a, **{**k, "method": "trf", "max_iter": 1}))
    out = tmp_path / "identified.toml"
    rc = main(["identify", "--signals", str(nominal_log), "--out", str(out),
               "--plots", str(tmp_path / "plots")])
    assert rc == 2
    assert "the bounded least-squares fit did not converge" in capsys.readouterr().err
    assert written(tmp_path) == []


def test_unwritable_outputs_are_refused_before_the_fit(params, nominal_log, tmp_path,
                                                        monkeypatch, capsys):
    from design.cli import main

    def no_fit(*args, **kwargs):
        raise AssertionError("identify ran before the outputs were checked")

    monkeypatch.setattr(ident, "identify", no_fit)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    (tmp_path / "folder").mkdir()
    ok = tmp_path / "ok.toml"
    cases = [(blocker / "identified.toml", None, blocker),
             (blocker / "sub" / "identified.toml", None, blocker),
             (tmp_path / "folder", None, tmp_path / "folder"),
             (ok, blocker, blocker),
             (ok, blocker / "plots", blocker)]
    for out, plots, named in cases:
        with pytest.raises(ValueError, match=str(named)):
            ident.run_identify(params, [nominal_log], out, command="test", plots=plots)
        rc = main(["identify", "--signals", str(nominal_log), "--out", str(out),
                   *([] if plots is None else ["--plots", str(plots)])])
        err = capsys.readouterr().err
        assert rc == 2 and str(named) in err, (out, plots, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder"]


def test_the_applied_torque_follows_the_commands_at_the_drives_slope():
    from design.identify import applied_permille

    cmd = np.array([[0, 0], [250, -30], [250, -30], [0, 0]], float)
    np.testing.assert_array_equal(applied_permille(cmd, 0.0, 1e-3), cmd)  # no slope: as sent
    np.testing.assert_array_equal(applied_permille(cmd, 1e5, 1e-3),  # 100 per mille per 1 ms cycle
                                  [[0, 0], [100, -30], [200, -30], [100, 0]])
