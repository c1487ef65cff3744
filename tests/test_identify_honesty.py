"""ragnar identify never reports a wrong value as identified: on a log without motion, with an
encoder zero offset, with per-arm masses the model lacks or with a torque delay it is not told
of, no value outside its reported 3-sigma interval is reported identified and the log is
called not good enough; a log that contradicts itself is refused; what is identified does not
follow the prior.

Logs are short virtual runs of a hidden robot (`test_identify.perturbed`) written with the
helpers of design.excitation, shared per module. Statistical checks are bounds with a stated
false-alarm rate (FALSE_ALARM, per check)."""

import numpy as np
import pytest
from scipy import stats

import design.identify as ident
from design.excitation import (prescribed_log, simulate_log, with_encoder_offset,
                               with_encoder_jitter)
from design.identify import IdentifyOptions, acting_torque, assess, identify, true_values
from ragnar_jax import identification as idn
from ragnar_jax.excitation import ExcitationSpec, reference
from ragnar_jax.io import load_params, load_provenance, load_signals, save_signals
from test_identify import perturbed

SPEC = ExcitationSpec(duration_s=10.0)
#: Chance that a check below fails on an honest fit (a Gaussian tail or a chi-square quantile).
FALSE_ALARM = 1e-6
Z = float(stats.norm.isf(FALSE_ALARM / 2))  # 4.9: a two-sided bound on one standard error
#: Per-arm mass offsets (kg, proximal arms 1-4 then distal) of the robot the model cannot hold.
ARM_MASS_OFFSETS = np.array([0.03, -0.02, 0.0, 0.01, -0.02, 0.0, 0.025, 0.0])


truth_of = true_values  # the hidden values a fit should find


def wrongly_identified(rep, truth, z=3.0):
    """Names of the parameters reported identified whose value is more than z of their
    standard errors from the truth: what must never happen on a log that cannot determine
    them (z = 3, the issue's bound: those logs identify nothing here); on a log that can, z
    is the FALSE_ALARM bound Z (an honest fit of 15 values leaves 3 sigma 4 % of the time)."""
    bad = rep.identifiable & (np.abs(rep.value - truth) > z * rep.std_error)
    return [n for n, b in zip(rep.names, bad) if b]


def chi_square(rep, truth, mask):
    """(statistic, bound at FALSE_ALARM) of the values on `mask` against `truth` in the metric
    of their covariance (mask within the selected set)."""
    sel = np.flatnonzero(rep.selected)
    idx = [int(np.flatnonzero(sel == j)[0]) for j in np.flatnonzero(mask)]
    z = (rep.value[mask] - truth[mask]) / rep.std_error[mask]
    corr = rep.correlation[np.ix_(idx, idx)]
    return float(z @ np.linalg.solve(corr, z)), float(stats.chi2.isf(FALSE_ALARM, mask.sum()))


def scaled_prior(params, factor):
    inr = params.inertia
    keys = ("proximal_mass", "proximal_inertia", "distal_mass", "subplatform_mass",
            "effector_mass", "effector_inertia")
    return params._replace(inertia=inr._replace(
        **{k: factor * np.asarray(getattr(inr, k)) for k in keys}))


def save(folder, name, arrays, meta):
    save_signals(folder / name, arrays, meta)
    return folder / name


@pytest.fixture(scope="module")
def hidden(params):
    return perturbed(params)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("honesty")


@pytest.fixture(scope="module")
def static_log(params, hidden, folder):
    """The excitation at amplitude 0 on the hidden robot: it holds its pose for 6 s."""
    spec = SPEC.replace(duration_s=6.0, amplitude=(0.0, 0.0, 0.0, 0.0))
    return save(folder, "static.npz", *simulate_log(hidden, params, spec))


@pytest.fixture(scope="module")
def delayed(params, hidden):
    """(arrays, meta) of a 10 s excitation whose torques act one cycle after their sample."""
    return simulate_log(hidden, params, SPEC, delay_s=SPEC.period_s)


@pytest.fixture(scope="module")
def delayed_log(delayed, folder):
    return save(folder, "delayed.npz", *delayed)


@pytest.fixture(scope="module")
def static_fit(params, static_log):
    return identify(params, [load_signals(static_log, drive=params.drive)])[0]


@pytest.fixture(scope="module")
def delayed_fit(params, delayed_log):
    return identify(params, [load_signals(delayed_log, drive=params.drive)])[0]


# ---------------------------------------------------------------- no motion

def test_a_log_without_motion_reports_nothing_wrong_as_identified_and_says_why(
        static_fit, hidden):
    rep = static_fit
    truth = truth_of(hidden, rep.names)
    assert wrongly_identified(rep, truth) == [], rep.table()
    assert not rep.ok and not rep.identifiable.all(), rep.table()
    # measured: nothing identified; every arm's speed 3-7 x its quantisation noise
    problems = "\n".join(rep.problems())
    assert "too little motion" in problems and "ragnar hil --excite" in problems, rep.table()
    assert rep.fit_ok, rep.table()  # the model can fit the log: it just cannot separate
    # what it does determine, it determines right: the gravity combinations (measured within
    # 2 standard errors of the truth)
    assert rep.combinations, rep.table()
    for c in rep.combinations:
        idx = [rep.names.index(n) for n in c.names]
        assert abs(c.coefficients @ truth[idx] - c.value) < Z * c.std_error, c.describe()


def test_a_prior_1_5_times_the_default_changes_no_identified_value(params, static_fit,
                                                                   static_log, hidden):
    rep15, _ = identify(scaled_prior(params, 1.5), [load_signals(static_log, drive=params.drive)])
    truth = truth_of(hidden, rep15.names)
    assert wrongly_identified(rep15, truth) == [], rep15.table()
    both = static_fit.identifiable & rep15.identifiable
    shift = np.abs(static_fit.value - rep15.value)[both]
    assert np.all(shift <= np.maximum(static_fit.std_error, rep15.std_error)[both]), (
        static_fit.table(), rep15.table())
    for c in rep15.combinations:  # the combinations are the logs', not the prior's
        idx = [rep15.names.index(n) for n in c.names]
        assert abs(c.coefficients @ truth[idx] - c.value) < Z * c.std_error, c.describe()


def test_the_command_exits_non_zero_on_a_static_log_and_writes_only_when_told(
        params, static_log, tmp_path, capsys):
    from design.cli import main

    out = tmp_path / "identified.toml"
    rc = main(["identify", "--signals", str(static_log), "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 2 and not out.exists(), captured.out + captured.err
    assert "not good enough" in captured.err and "too little motion" in captured.err
    assert "NOT GOOD ENOUGH" in captured.out
    rep = ident.run_identify(params, [static_log], out, command="test", write_anyway=True)
    written = load_params(out)
    prov = load_provenance(out)
    assert prov["good_enough"] is False and prov["problems"]
    for j, name in enumerate(rep.names):  # what was not identified keeps its prior
        if not rep.selected[j]:
            assert idn.values_of(written, [name])[0] == rep.prior[j]


# ---------------------------------------------------------------- the delay

def test_the_torque_acts_when_the_log_says(params):
    sent = np.array([[0.0], [10.0], [20.0], [30.0]])
    t = np.arange(4) * 1e-3
    centred, held = acting_torque(sent, t, np.zeros(4), 1e-3)
    np.testing.assert_allclose(centred[1:, 0], [5.0, 15.0, 25.0])  # ZOH: the mean of k-1, k
    np.testing.assert_allclose(held[:, 0], [0.0, 10.0, 20.0, 30.0])
    centred, held = acting_torque(sent, t, np.full(4, 1e-3), 1e-3)  # one cycle late
    np.testing.assert_allclose(centred[1:, 0], [0.0, 5.0, 15.0])
    np.testing.assert_allclose(held[:3, 0], [0.0, 0.0, 10.0])
    centred, _ = acting_torque(sent, t, np.full(4, 0.25e-3), 1e-3)
    # a quarter cycle late: three quarters of command k-1 and one of command k
    np.testing.assert_allclose(centred[2:, 0], [0.75 * 10 + 0.25 * 20, 0.75 * 20 + 0.25 * 30])


def test_a_delayed_log_is_identified_with_its_delay_and_rejected_without(
        params, hidden, delayed_log, delayed_fit):
    rep = delayed_fit
    truth = truth_of(hidden, rep.names)
    assert rep.ok, rep.table()
    assert "delay_s, median 1.000 ms" in rep.table()
    err = np.abs(rep.value - truth) / truth
    friction = np.array([n.startswith("friction") for n in rep.names])
    # measured on this log: 0.6 % (masses, inertias) and 2.5 % (friction)
    assert np.all(err[~friction] < 0.05) and np.all(err[friction] < 0.10), rep.table()
    stat, bound = chi_square(rep, truth, rep.identifiable)
    assert stat < bound, (stat, bound, rep.table())
    # the same log read as if the torque acted at once: the model no longer fits it
    sig = load_signals(delayed_log, drive=params.drive)
    blind, _ = identify(params, [sig._replace(delay_s=np.full(sig.t_s.size, np.nan))])
    assert not blind.fit_ok and not blind.identifiable.any(), blind.table()
    assert wrongly_identified(blind, truth) == []


def test_identified_values_do_not_follow_the_prior(params, delayed_log, delayed_fit):
    rep15, _ = identify(scaled_prior(params, 1.5),
                        [load_signals(delayed_log, drive=params.drive)])
    np.testing.assert_array_equal(rep15.identifiable, delayed_fit.identifiable)
    # measured: 1e-6 of a standard error apart (the prior only weighs 1e-6 in the fit)
    assert np.all(np.abs(rep15.value - delayed_fit.value) < 0.01 * delayed_fit.std_error), (
        rep15.table())


# ---------------------------------------------------------------- models that do not fit

def test_an_encoder_zero_offset_fails_the_fit_check(params, hidden, delayed, delayed_fit,
                                                    folder):
    arrays, meta = delayed
    path = save(folder, "offset.npz", with_encoder_offset(arrays, meta, arm=1, counts=100), meta)
    rep, _ = identify(params, [load_signals(path, drive=params.drive)])
    assert wrongly_identified(rep, truth_of(hidden, rep.names)) == []
    assert not rep.fit_ok and not rep.identifiable.any() and not rep.ok, rep.table()
    assert "arm 2: the model fitted to the logs leaves" in "\n".join(rep.problems())
    assert "encoder zero offset" in rep.table()
    # measured: 200-240 x the floor here, 1.0 x on the same log without the offset
    assert rep.residual_ratio[1] > 10 * rep.max_residual_ratio
    assert np.all(delayed_fit.residual_ratio < 0.5 * rep.max_residual_ratio)


@pytest.fixture(scope="module")
def per_arm_log(hidden, folder):
    spec = SPEC.replace(seed=4)
    return save(folder, "per_arm.npz", *prescribed_log(
        hidden, reference(spec, spec.times()), spec.period_s, arm_mass_offsets=ARM_MASS_OFFSETS))


def test_per_arm_masses_fail_the_fit_check_and_the_option_fits_them(params, hidden,
                                                                     per_arm_log):
    sig = load_signals(per_arm_log, drive=params.drive)
    rep, _ = identify(params, [sig])
    assert not rep.fit_ok and not rep.identifiable.any(), rep.table()
    assert "per_arm_masses" in "\n".join(rep.problems())
    per_arm, _ = identify(params, [sig], IdentifyOptions(per_arm_masses=True))
    truth = truth_of(hidden, per_arm.names, ARM_MASS_OFFSETS)
    assert per_arm.ok, per_arm.table()
    assert wrongly_identified(per_arm, truth, Z) == [], per_arm.table()
    stat, bound = chi_square(per_arm, truth, per_arm.identifiable)
    assert stat < bound, (stat, bound, per_arm.table())
    assert "written their means over the arms" in per_arm.table()
    proximal = [per_arm.value[per_arm.names.index(f"inertia.proximal_mass.arm[{i}]")]
                for i in range(4)]
    assert float(per_arm.params.inertia.proximal_mass) == pytest.approx(np.mean(proximal))


def test_per_arm_columns_sum_to_the_models_mass_columns(params, per_arm_log):
    # on the log's own samples (identify also checks this at every run)
    opts = IdentifyOptions(per_arm_masses=True)
    part = ident.prepare(params, load_signals(per_arm_log, drive=params.drive), opts)
    names = idn.PARAMETER_NAMES
    _, jac, cols = ident._stacked(params, names, idn.values_of(params, names), [part],
                                  per_arm=True)
    for k, key in enumerate(("inertia.proximal_mass", "inertia.distal_mass")):
        total = jac[:, names.index(key)]
        np.testing.assert_allclose(cols[:, 4 * k:4 * k + 4].sum(axis=1), total,
                                   atol=1e-10 * np.abs(total).max())
    # a proximal link loads its own arm only
    arm_of_sample = np.arange(cols.shape[0]) % 4
    assert np.all(cols[arm_of_sample != 0, 0] == 0) and np.any(cols[arm_of_sample == 0, 0] != 0)


# ---------------------------------------------------------------- logs that contradict themselves

@pytest.mark.parametrize("what, fields", [
    ("period", ("t_s", "meta_period_s")),
    ("units", ("torque_permille", "tau_cmd_nm")),
    ("limit", ("torque_permille", "meta_torque_limit_permille")),
    ("delay", ("delay_s",)),
])
def test_a_log_that_contradicts_itself_is_refused_naming_both_fields(params, delayed, tmp_path,
                                                                     what, fields):
    arrays, meta = delayed
    arrays, meta = dict(arrays), dict(meta)
    if what == "period":  # 2 ms steps, a 1 ms period
        arrays["t_s"] = 2.0 * arrays["t_s"]
    elif what == "units":  # the per-mille torques 3.5 x what was asked
        arrays["torque_permille"] = np.rint(3.5 * arrays["torque_permille"]).astype(np.int64)
        meta["torque_limit_permille"] = 1e4
    elif what == "limit":
        meta["torque_limit_permille"] = 0.5 * np.abs(arrays["torque_permille"]).max()
    else:
        arrays["delay_s"] = np.where(np.arange(arrays["t_s"].size) == 7, -1e-4, arrays["delay_s"])
    save_signals(tmp_path / "bad.npz", arrays, meta)
    with pytest.raises(ValueError) as err:
        load_signals(tmp_path / "bad.npz", drive=params.drive)
    for name in fields:
        assert name in str(err.value), str(err.value)
    assert str(tmp_path / "bad.npz") in str(err.value)


# ---------------------------------------------------------------- the error budget

def test_a_value_that_moves_with_a_frozen_prior_is_not_identified():
    # two candidates the data see only as their sum, and a third seen alone: the pair cannot
    # both be fitted, and the one fitted alone absorbs the other's prior error (0.3)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(400, 1))
    a = np.hstack([u, u, rng.normal(size=(400, 1))])
    r0 = -a @ np.array([0.2, -0.1, 0.05])
    x0, sd = np.ones(3), np.full(3, 0.3)
    found = assess(a, np.zeros_like(a), r0, 1e-3, x0, sd, np.full(3, 1e-3), np.zeros(3), 0.1)
    np.testing.assert_array_equal(found.keep, [False, False, True])
    np.testing.assert_array_equal(found.x[:2], x0[:2])  # the pair keeps its priors
    # the third absorbs what the pair shares with it (0.0085 here), within its error, which
    # holds the pair's prior uncertainty carried through the fit
    off = abs(found.x[2] - 1.05)
    assert 1e-3 < off < found.budget.prior[2] < found.budget.total[2] < 0.1 * found.x[2]
    # the one of the pair dropped last was fitted alone: exact on the noise alone (5e-5),
    # but off by as much as the other's prior (0.3)
    j = int(np.argmin(found.budget.noise[:2]))
    assert found.budget.noise[j] < 1e-4 and found.budget.prior[j] == pytest.approx(0.3)


def test_errors_are_judged_against_the_value_above_the_floor():
    # one column (|a|^2 = 100, so the error is sigma / 10), a floor of 0.005: a value of
    # 0.0061 needs an error below 0.00061, a value of 0 one below 0.0005
    a = np.random.default_rng(2).normal(size=(100, 1))
    a *= 10.0 / np.linalg.norm(a)
    for value, sigma, kept in ((0.0061, 0.013, False), (0.0061, 0.003, True),
                               (0.0, 0.003, True), (0.0, 0.02, False)):
        found = assess(a, np.zeros_like(a), -a[:, 0] * value, sigma, np.zeros(1), np.ones(1),
                       np.full(1, 0.005), np.full(1, -1.0), 0.1)
        assert found.keep[0] == kept, (value, sigma, found)
        assert found.budget.total[0] == pytest.approx(sigma / 10, rel=1e-6)


def test_a_jittery_encoder_raises_the_noise_not_the_fit_check(params, hidden, delayed, folder):
    # one count of jitter on 10 % of the samples: still a fitting model, values within their
    # (larger) errors
    arrays, meta = delayed
    path = save(folder, "jitter.npz", with_encoder_jitter(arrays, meta, 0.1, seed=3), meta)
    rep, _ = identify(params, [load_signals(path, drive=params.drive)])
    truth = truth_of(hidden, rep.names)
    assert rep.fit_ok and rep.identifiable.all(), rep.table()
    assert wrongly_identified(rep, truth, Z) == [], rep.table()
    stat, bound = chi_square(rep, truth, rep.identifiable)
    assert stat < bound, (stat, bound, rep.table())
