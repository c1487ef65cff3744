"""design.export: a signal log as CSV, read back by numpy's CSV reader column by column."""

import json

import numpy as np
import pytest

from design.cli import main
from design.export import column_names, export_signals
from hil.loop import SignalLog
from ragnar_jax.sampled import counts_per_arm_rad

META = {"period_s": 0.002, "node_ids": np.array([1, 2, 3, 4]), "dry_run": False, "paced": True,
        "trip": "", "error": "line one\nline two", "counts_per_rev": 4000,
        "belt_ratio": 60 / 14, "rated_torque_nm": 3.5, "zero_offset_counts": np.zeros(4, np.int64)}


def _log(params, tmp_path, n=40):
    """A log as `ragnar hil` writes it (every SignalLog key), odd values and NaN included."""
    rng = np.random.default_rng(3)
    per_rad = float(counts_per_arm_rad(params.drive.counts_per_rev, params.drive.belt_ratio))
    log = SignalLog(n, 4)
    for k in range(n):
        counts = np.rint((np.array([1.5, 1.6, -1.6, -1.5]) + 0.01 * k) * per_rad).astype(np.int64)
        log.record(t_s=0.002 * k + 1e-9 * rng.random(), t_sync_s=0.002 * k, cycle_period_s=0.002,
                   tpdo_wait_s=rng.random() * 1e-4, compute_s=1 / 3 * 1e-4, delay_s=0.001,
                   counts=counts, velocity_raw=rng.integers(-500, 500, 4), theta=counts / per_rad,
                   tau_cmd_nm=None if k == 0 else rng.normal(size=4) * 0.3,  # NaN: none yet
                   torque_permille=rng.integers(-50, 50, 4), statusword=np.full(4, 0x1237),
                   tpdo_fresh=rng.random(4) > 0.1, pose=rng.normal(size=4) * 0.1,
                   reference=rng.normal(size=4) * 0.1, singularity=rng.random(2),
                   late=k == 7)
    path = tmp_path / "run.npz"
    log.save(path, META)
    return path, {key: value[:n] for key, value in log.arrays.items()}


def _read(path):
    lines = path.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    assert lines[:len(comments)] == comments  # the comments come first
    table = np.genfromtxt(path, delimiter=",", names=True, skip_header=len(comments),
                          dtype=None, encoding="utf-8")
    return comments, table


def test_a_signal_log_round_trips_through_csv(params, tmp_path, capsys):
    path, arrays = _log(params, tmp_path)
    out = tmp_path / "run.csv"
    assert main(["export", "--signals", str(path), "--out", str(out)]) == 0
    comments, table = _read(out)
    names = table.dtype.names
    assert names[:6] == ("t_s", "t_sync_s", "cycle_period_s", "tpdo_wait_s", "compute_s",
                         "delay_s")
    for want in ("counts_1", "counts_4", "theta_1_rad", "theta_4_rad", "tau_cmd_1_nm",
                 "torque_permille_3", "tpdo_fresh_2", "velocity_raw_1", "statusword_4",
                 "pose_x_m", "pose_y_m", "pose_z_m", "pose_phi_rad", "reference_phi_rad",
                 "singularity_serial", "singularity_parallel", "late"):
        assert want in names, want
    # one column per value of every per-cycle array the log holds
    width = sum(int(np.prod(np.shape(v)[1:], dtype=int)) for v in arrays.values())
    assert len(names) == width and len(table) == 40
    assert capsys.readouterr().out == f"wrote {out}: 40 cycles x {len(names)} columns\n"
    for key, arr in arrays.items():
        cols = arr[:, None] if arr.ndim == 1 else arr
        for j, name in enumerate(column_names(key, 0 if arr.ndim == 1 else arr.shape[1])):
            got = table[name]
            if arr.dtype == np.float64:  # the shortest text that reads back to the same float
                np.testing.assert_array_equal(got, cols[:, j], err_msg=name)
            else:
                np.testing.assert_array_equal(got, cols[:, j].astype(np.int64), err_msg=name)
    assert np.isnan(table["tau_cmd_1_nm"][0]) and table["late"].tolist() == [
        int(k == 7) for k in range(40)]
    meta = dict(ln[2:].split(" = ", 1) for ln in comments[1:])
    assert set(meta) == set(META)
    for key, value in META.items():
        assert json.loads(meta[key]) == np.asarray(value).tolist(), key
    assert "run.npz" in comments[0] and "40 cycles" in comments[0]


def test_a_bad_log_is_refused(params, tmp_path, capsys):
    path, arrays = _log(params, tmp_path)
    data = dict(np.load(path))
    del data["theta"]
    np.savez(path, **data)
    out = tmp_path / "run.csv"
    with pytest.raises(ValueError, match=r"missing key\(s\) \['theta'\]"):
        export_signals(path, out)
    assert main(["export", "--signals", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "missing key(s) ['theta']" in err
    assert main(["export", "--signals", str(tmp_path / "none.npz"), "--out", str(out)]) == 2
    assert "no such signal log" in capsys.readouterr().err
    assert not out.exists()


def test_column_names():
    assert column_names("theta", 4) == ("theta_1_rad", "theta_2_rad", "theta_3_rad", "theta_4_rad")
    assert column_names("pose", 4)[3] == "pose_phi_rad"
    assert column_names("late", 0) == ("late",)
    assert column_names("something_new", 2) == ("something_new_1", "something_new_2")
    assert column_names("pose", 3) == ("pose_1", "pose_2", "pose_3")  # not the 4 labels
