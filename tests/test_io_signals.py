"""Signal logs (hil.loop.SignalLog layout) are read only through ragnar_jax.io and refused,
with the problem named, when malformed; parameter files carry a [provenance] table."""

import numpy as np
import pytest

from ragnar_jax.io import (load_params, load_provenance, load_signals, save_params,
                           save_signals)
from ragnar_jax.sampled import counts_per_arm_rad


def small_log(params, n=200):
    """A well-formed log of n cycles at 1 ms: slow sines on the arms, some torque."""
    t = np.arange(n) * 1e-3
    per_rad = float(counts_per_arm_rad(params.drive.counts_per_rev, params.drive.belt_ratio))
    theta = np.array([1.53, 1.65, -1.65, -1.53]) + 0.1 * np.sin(2 * np.pi * t)[:, None]
    counts = np.rint(theta * per_rad).astype(np.int64)
    arrays = {"t_s": t, "counts": counts, "theta": counts / per_rad,
              "tau_cmd_nm": np.full((n, 4), 0.3), "torque_permille": np.full((n, 4), 20),
              "tpdo_fresh": np.ones((n, 4), bool), "pose": np.tile([0, 0, -0.45, 0.0], (n, 1))}
    meta = {"period_s": 1e-3, "dry_run": False, "trip": "", "counts_per_rev": 4000,
            "belt_ratio": 60 / 14, "rated_torque_nm": 3.5, "zero_offset_counts": np.zeros(4)}
    return arrays, meta


def test_signal_log_round_trip(params, tmp_path):
    arrays, meta = small_log(params)
    save_signals(tmp_path / "run.npz", arrays, meta)
    sig = load_signals(tmp_path / "run.npz", drive=params.drive)
    assert np.array_equal(sig.counts, arrays["counts"])
    assert np.array_equal(sig.theta, arrays["theta"])
    assert sig.torque_permille.shape == (200, 4) and len(sig.sha256) == 64
    assert float(sig.meta["period_s"]) == 1e-3


def test_reads_what_the_hil_runner_writes(params, tmp_path):
    from hil.loop import SignalLog

    log = SignalLog(50, 4)
    arrays, _ = small_log(params, 50)
    for k in range(50):
        log.record(**{key: arrays[key][k] for key in arrays})
    log.save(tmp_path / "hil.npz", {"period_s": 1e-3, "dry_run": False, "trip": "",
                                    "counts_per_rev": 4000, "belt_ratio": 60 / 14,
                                    "rated_torque_nm": 3.5,
                                    "zero_offset_counts": np.zeros(4, np.int64)})
    sig = load_signals(tmp_path / "hil.npz", drive=params.drive)
    assert np.array_equal(sig.torque_permille, arrays["torque_permille"])


def _broken(arrays, meta, what):
    arrays = {k: v.copy() for k, v in arrays.items()}
    meta = dict(meta)
    if what == "missing":
        del arrays["torque_permille"]
    elif what == "drives":
        arrays["counts"] = arrays["counts"][:, :3]
    elif what == "length":
        arrays["theta"] = arrays["theta"][:-5]
    elif what == "nan":
        arrays["theta"][17, 2] = np.nan
    elif what == "time":
        arrays["t_s"][50] = arrays["t_s"][49]
    elif what == "units":
        meta["rated_torque_nm"] = 3.0
    elif what == "counts":
        arrays["theta"] = arrays["theta"] + 0.01  # angles not from these counts
    elif what == "dry":
        meta["dry_run"] = True
    return arrays, meta


@pytest.mark.parametrize("what,match", [
    ("missing", r"missing key\(s\) \['torque_permille'\]"),
    ("drives", r"counts has 3 columns, expected 4"),
    ("length", r"theta has shape \(195, 4\), expected \(200, 4\)"),
    ("nan", r"theta holds NaN or inf \(cycle 17, drive 3\)"),
    ("time", r"t_s is not strictly increasing at cycle 50"),
    ("units", r"rated_torque_nm = 3, but the robot parameters have drive.rated_torque = 3.5"),
    ("counts", r"theta disagrees with counts"),
    ("dry", r"a dry run"),
])
def test_malformed_logs_are_refused_by_name(params, tmp_path, what, match):
    arrays, meta = _broken(*small_log(params), what)
    save_signals(tmp_path / "bad.npz", arrays, meta)
    with pytest.raises(ValueError, match=match):
        load_signals(tmp_path / "bad.npz", drive=params.drive)


def test_truncated_and_missing_files_are_refused(params, tmp_path):
    save_signals(tmp_path / "run.npz", *small_log(params))
    data = (tmp_path / "run.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut.npz: not a readable NPZ signal log"):
        load_signals(tmp_path / "cut.npz")
    with pytest.raises(ValueError, match=r"no such signal log"):
        load_signals(tmp_path / "absent.npz")


def test_params_with_provenance_round_trip(params, tmp_path):
    prov = {"tool": "ragnar identify", "fit_rms_nm": 0.0061,
            "signals": [{"file": "run.npz", "sha256": "ab" * 32, "cycles": 20000}],
            "std_error": {"inertia.effector_mass": 0.0005}}
    p = params._replace(inertia=params.inertia._replace(effector_mass=np.float64(0.3187)))
    save_params(p, tmp_path / "id.toml", provenance=prov)
    q = load_params(tmp_path / "id.toml")
    assert float(q.inertia.effector_mass) == 0.3187
    assert load_provenance(tmp_path / "id.toml") == prov
    assert load_provenance(tmp_path / "id.toml")["signals"][0]["cycles"] == 20000


def test_failed_save_leaves_no_file(params, tmp_path):
    bad = params._replace(inertia=params.inertia._replace(effector_mass=np.float64(-1.0)))
    with pytest.raises(ValueError, match="effector_mass"):
        save_params(bad, tmp_path / "id.toml", provenance={"tool": "x"})
    with pytest.raises(TypeError):  # not TOML-serialisable: fails while writing
        save_params(params, tmp_path / "id2.toml", provenance={"tool": object()})
    assert list(tmp_path.iterdir()) == []


def test_late_cycles_are_read_and_checked(params, tmp_path):
    arrays, meta = small_log(params)
    assert not load_signals(_saved(tmp_path / "a.npz", arrays, meta)).late.any()
    arrays["late"] = np.zeros(200, bool)
    arrays["late"][[3, 70]] = True
    assert np.flatnonzero(load_signals(_saved(tmp_path / "b.npz", arrays, meta)).late).tolist() \
        == [3, 70]
    arrays["late"] = np.zeros(150, bool)
    with pytest.raises(ValueError, match=r"late has shape \(150,\), expected \(200,\)"):
        load_signals(_saved(tmp_path / "c.npz", arrays, meta))


def _saved(path, arrays, meta):
    save_signals(path, arrays, meta)
    return path
