"""The report: simulate the journals of `design.journals`, measure them, and write the files.

`simulate_runs` groups the runs of any number of journals by their static settings and runs
each group as one `simulate_batch` call, so a report compiles once per group;
`journal_data` turns the trajectories into plain data (metrics per run and axis, and the
journal's own comparison). `journal_9` ... `journal_12` do both for one journal;
`run_journals` does it for several and writes PNG (`design.plots`, `design.draw`), JSON and
CSV. Overshoot and steady-state error are fractions of the static deflection w/kp.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

import ragnar_jax as rj
from ragnar_jax import metrics
from ragnar_jax.controller import REPORT_KP, REPORT_ZETA, Gains, damping_gains
from ragnar_jax.dynamics import dynamics_terms
from ragnar_jax.io import write_atomic
from ragnar_jax.simulate import Status, simulate_batch, stack_scenarios, step_scenario
from ragnar_jax.types import AXES

from . import plots
from .draw import animate_run, draw_robot_file
from .journals import (CLAIMS, DELAY_KP, DELAY_START, JOURNAL_RUNS, TEST_LOAD, TITLES, RunSpec,
                       Settings, overshoot_map_runs, parse_which)


# ---------------------------------------------------------------- simulation

def simulate_runs(params, runs: list[RunSpec], settings: Settings = Settings()) -> list[dict]:
    """Simulate every run; one `simulate_batch` call per group of equal static settings.

    Returns per run a dict of numpy arrays: t (R,), pose, pose_estimate, tau (R, 4), status
    (int), t_diverged (s, inf if never), dz_max, dz_min, peak_tau (4,).
    """
    unique: dict = {}
    for run in runs:
        unique.setdefault(run.key(), run)
    groups: dict = {}
    for key, run in unique.items():
        groups.setdefault((run.damping_law, run.max_delay, run.fine), []).append(key)
    results = {}
    for (law, max_delay, fine), keys in groups.items():
        specs = [unique[k] for k in keys]
        scenarios = [step_scenario(s.start_pose, s.wrench, measurement_delay=s.measurement_delay,
                                   max_delay=max_delay, dt=settings.dt,
                                   control_period=settings.control_period,
                                   duration=settings.duration, quantise=settings.quantise,
                                   record_every=1 if fine else settings.recording())
                     for s in specs]
        gains = Gains(np.array([s.kp for s in specs]), np.array([s.zeta for s in specs]), law)
        traj = simulate_batch(params, gains, stack_scenarios(scenarios))
        arrays = {k: np.asarray(v) for k, v in traj._asdict().items()}
        for i, key in enumerate(keys):
            results[key] = {k: (v if k == "t" else v[i]) for k, v in arrays.items()}
    return [results[run.key()] for run in runs]


# ---------------------------------------------------------------- metrics

def _num(x):
    """A JSON-safe float: None for inf / NaN."""
    x = float(x)
    return x if math.isfinite(x) else None


def one_dof_overshoot(kp, zeta, mass, law: str = "report"):
    """Overshoot (fraction) of a mass-spring-damper per axis, coupling ignored.

    The physics behind the journals: under the `report` law kv = zeta sqrt(kp), so the true
    damping ratio is zeta / (2 sqrt(m)), independent of kp; `listing` doubles it; the
    mass-based laws take `mass` as their own masses, so the ratio is zeta. mass (4,) is
    diag(M_z) in kg, kg, kg, kg m^2.
    """
    kp, zeta, mass = (np.asarray(v, dtype=float) for v in (kp, zeta, mass))
    own = law if law in ("report", "listing") else "mass"  # mass laws: `mass` is their own
    kv = np.asarray(damping_gains(own, kp, zeta, mass, mass))
    ratio = kv / (2 * np.sqrt(kp * mass))
    under = ratio < 1
    return np.where(under, np.exp(-np.pi * ratio / np.sqrt(np.where(under, 1 - ratio**2, 1.0))), 0.0)


def mass_diagonal(params, pose) -> np.ndarray:
    """diag(M_z) (4,) at a pose: kg, kg, kg, kg m^2."""
    mass, _, _ = dynamics_terms(params, np.asarray(pose, dtype=float)[None], np.zeros((1, 4)))
    return np.diag(np.asarray(mass)[0])


def run_metrics(params, run: RunSpec, res: dict) -> dict:
    """Plain metrics of one run: status, divergence, peak torque, and per axis the step metrics.

    Axes without a load report only their peak deflection. A diverged run has no step metrics
    (None): its trace stops at the divergence and says nothing about the designed response.
    """
    status = Status(int(res["status"]))
    diverged = status != Status.OK
    target = run.target()
    dz = (res["pose"] - np.asarray(run.start_pose)).T  # (4, R)
    t = res["t"]
    peak_abs = np.maximum(np.abs(res["dz_max"]), np.abs(res["dz_min"]))
    limit = float(rj.arm_torque_limit(params))
    axes = {}
    for a, name in enumerate(AXES):
        entry = {"wrench": float(run.wrench[a]), "target": float(target[a]),
                 "peak_abs_deflection": float(peak_abs[a])}
        if run.wrench[a] != 0:
            if diverged:
                entry.update(overshoot=None, settling_time_s=None, settled=False,
                             steady_state_error=None, peak_time_s=None)
            else:
                info = metrics.step_info(t, dz[a], target[a])
                s = np.sign(target[a])
                entry.update(overshoot=_num(info.overshoot), settling_time_s=_num(info.settling_time),
                             settled=bool(info.settled),
                             steady_state_error=_num(info.steady_state_error),
                             peak_time_s=float(t[int(np.argmax(s * dz[a]))]))
        axes[name] = entry
    return {
        "name": run.name,
        "start_pose": list(run.start_pose), "wrench": list(run.wrench), "kp": list(run.kp),
        "zeta": list(run.zeta), "damping_law": run.damping_law,
        "measurement_delay_ms": 1e3 * run.measurement_delay,
        "status": status.name, "diverged": bool(diverged),
        "t_diverged_s": _num(res["t_diverged"]),
        "peak_torque_ratio": float(np.max(res["peak_tau"]) / limit),
        "axes": axes,
    }


# ---------------------------------------------------------------- journal summaries

def _excited(run_m: dict) -> list[str]:
    return [a for a in AXES if run_m["axes"][a]["wrench"] != 0]


def _summary_9(params, runs, ms) -> dict:
    singles = {AXES[r.tags["axis"]]: m for r, m in zip(runs, ms) if r.tags.get("axis") is not None}
    both = next(m for r, m in zip(runs, ms) if r.tags.get("axis") is None)
    kp = np.asarray(REPORT_KP)
    per_axis, coupling = {}, {}
    for a, name in enumerate(AXES):
        alone = singles[name]["axes"][name]
        together = both["axes"][name]
        per_axis[name] = {
            "overshoot_alone": alone.get("overshoot"), "overshoot_all": together.get("overshoot"),
            "settling_alone_s": alone.get("settling_time_s"),
            "settling_all_s": together.get("settling_time_s")}
        # deflection of axis b in the a-step, as a fraction of axis b's own static deflection
        # under the same test load
        coupling[name] = {b: singles[name]["axes"][b]["peak_abs_deflection"] / (TEST_LOAD / kp[j])
                          for j, b in enumerate(AXES)}
    cross = [coupling[a][b] for a in AXES for b in AXES if a != b]
    return {"claim": CLAIMS[9], "per_axis": per_axis, "coupling": coupling,
            "max_cross_coupling": float(max(cross)),
            "note": "coupling[a][b]: peak |dz_b| in the a-step over 0.2/kp_b (diagonal: 1 + overshoot)"}


def _summary_10(params, runs, ms) -> dict:
    full = ms[0]
    mass = mass_diagonal(params, runs[0].start_pose)
    predicted = one_dof_overshoot(runs[0].kp, runs[0].zeta, mass)
    comparisons = {}
    for r, m in zip(runs[1:], ms[1:]):
        per_axis = {}
        for j, name in enumerate(AXES):
            ea, eb = full["axes"][name], m["axes"][name]
            oa, ob = ea.get("overshoot"), eb.get("overshoot")
            ta, tb = ea.get("peak_time_s"), eb.get("peak_time_s")
            per_axis[name] = {
                "overshoot_kp": oa, "overshoot_half_kp": ob,
                "overshoot_difference": None if oa is None or ob is None else ob - oa,
                "one_dof_prediction": float(predicted[j]),
                "peak_time_ratio": None if not (ta and tb) else tb / ta}
        comparisons[r.name] = {"status": m["status"], "t_diverged_s": m["t_diverged_s"],
                               "per_axis": per_axis}
    return {"claim": CLAIMS[10], "reference_run": full["name"], "comparisons": comparisons,
            "diag_mass": mass.tolist(),
            "note": "report law: the true damping ratio zeta/(2 sqrt(m)) does not depend on kp; "
                    "halving kp should keep the overshoot and stretch time by sqrt(2) = 1.414"}


def _summary_11(params, runs, ms) -> dict:
    rows = {}
    for r, m in zip(runs, ms):
        rows[f"{r.tags['delay_ms']:g}"] = {
            "status": m["status"], "t_diverged_s": m["t_diverged_s"],
            "overshoot": {a: m["axes"][a].get("overshoot") for a in _excited(m)},
            "peak_phi_deflection_rad": m["axes"]["phi"]["peak_abs_deflection"]}
    stable = [r.tags["delay_ms"] for r, m in zip(runs, ms) if not m["diverged"]]
    first_bad = next((r.tags["delay_ms"] for r, m in zip(runs, ms) if m["diverged"]), None)
    return {"claim": CLAIMS[11], "per_delay_ms": rows,
            "largest_stable_delay_ms": max(stable) if stable else None,
            "smallest_diverged_delay_ms": first_bad,
            "kp": list(DELAY_KP), "start_pose": list(DELAY_START)}


def _summary_12(params, runs, ms) -> dict:
    per_axis = {}
    for j, name in enumerate(AXES):
        os_ = [m["axes"][name].get("overshoot") for m in ms]
        ts = [m["axes"][name].get("settling_time_s") for m in ms]
        pred = [float(one_dof_overshoot(r.kp, r.zeta, mass_diagonal(params, r.start_pose))[j])
                for r in runs]
        ok = [v for v in os_ if v is not None]
        per_axis[name] = {"overshoot": os_, "settling_time_s": ts, "one_dof_prediction": pred,
                          "overshoot_spread": (max(ok) - min(ok)) if len(ok) > 1 else None}
    return {"claim": CLAIMS[12], "per_axis": per_axis,
            "diag_mass": [mass_diagonal(params, r.start_pose).tolist() for r in runs]}


SUMMARIES = {9: _summary_9, 10: _summary_10, 11: _summary_11, 12: _summary_12}


def journal_data(params, number: int, runs: list[RunSpec], results: list[dict],
                 settings: Settings) -> dict:
    """Plain data of one journal: settings, per-run metrics and traces, and its summary."""
    ms = [run_metrics(params, r, res) for r, res in zip(runs, results)]
    return {
        "journal": number, "title": TITLES[number], "claim": CLAIMS[number],
        "settings": {**asdict(settings), "record_every": settings.recording()},
        "runs": ms,
        "summary": SUMMARIES[number](params, runs, ms),
        "traces": [{"t": res["t"], "pose": res["pose"], "pose_estimate": res["pose_estimate"],
                    "tau": res["tau"]} for res in results],
        "specs": runs,
    }


def _journal(number: int, params, duration: float, quantise: bool) -> dict:
    settings = Settings(duration=duration, quantise=quantise)
    runs = JOURNAL_RUNS[number]()
    return journal_data(params, number, runs, simulate_runs(params, runs, settings), settings)


def journal_9(params, duration: float = 10.0, quantise: bool = False) -> dict:
    """Axis independence: kp (12, 8, 4, 4), zeta 0.8, report law, start (0.1, -0.1, -0.4, 0.1)."""
    return _journal(9, params, duration, quantise)


def journal_10(params, duration: float = 10.0, quantise: bool = False) -> dict:
    """kp scaling: (12, 8, 4, 4) against (6, 4, 2, 2), all-axes step."""
    return _journal(10, params, duration, quantise)


def journal_11(params, duration: float = 10.0, quantise: bool = False) -> dict:
    """Measurement delay 0-80 ms, kp (30, 20, 10, 4), 1 N on x, y, z, start phi = 0."""
    return _journal(11, params, duration, quantise)


def journal_12(params, duration: float = 10.0, quantise: bool = False) -> dict:
    """Position independence: the all-axes step at three start poses."""
    return _journal(12, params, duration, quantise)


def overshoot_map(params, runs, results, xs, ys, mask, settings: Settings) -> dict:
    """Overshoot (fraction) per axis-step on the grid, (4, ny, nx): NaN off the reachable set;
    diverged cells are NaN in `overshoot` and True in `diverged`."""
    n = int(mask.sum())
    over = np.full((4,) + mask.shape, np.nan)
    div = np.zeros((4,) + mask.shape, bool)
    status = np.full((4,) + mask.shape, "", dtype=object)
    cells = np.argwhere(mask)
    for k, (run, res) in enumerate(zip(runs, results)):
        a, (iy, ix) = k // n, cells[k % n]
        m = run_metrics(params, run, res)
        status[a, iy, ix] = m["status"]
        div[a, iy, ix] = m["diverged"]
        o = m["axes"][AXES[a]]["overshoot"]
        over[a, iy, ix] = np.nan if o is None else o
    return {"x": xs, "y": ys, "z": runs[0].start_pose[2] if runs else None,
            "phi": runs[0].start_pose[3] if runs else None, "reachable": mask,
            "overshoot": over, "diverged": div, "status": status,
            "kp": list(REPORT_KP), "zeta": REPORT_ZETA, "settings": asdict(settings)}


# ---------------------------------------------------------------- writing a report

def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(x):
    """Replace non-finite floats by None, recursively (JSON has no inf)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def public(data: dict) -> dict:
    """A journal's data without traces and specs (what the JSON holds)."""
    return _clean({k: v for k, v in data.items() if k not in ("traces", "specs")})


CSV_FIELDS = ("journal", "run", "axis", "wrench", "target", "overshoot", "settling_time_s",
              "settled", "steady_state_error", "peak_abs_deflection", "peak_torque_ratio",
              "measurement_delay_ms", "status", "t_diverged_s")


def csv_rows(data: dict) -> list[dict]:
    rows = []
    for m in data["runs"]:
        for axis, e in m["axes"].items():
            rows.append({"journal": data["journal"], "run": m["name"], "axis": axis,
                         "wrench": e["wrench"], "target": e["target"],
                         "overshoot": e.get("overshoot"), "settling_time_s": e.get("settling_time_s"),
                         "settled": e.get("settled"),
                         "steady_state_error": e.get("steady_state_error"),
                         "peak_abs_deflection": e["peak_abs_deflection"],
                         "peak_torque_ratio": m["peak_torque_ratio"],
                         "measurement_delay_ms": m["measurement_delay_ms"], "status": m["status"],
                         "t_diverged_s": m["t_diverged_s"]})
    return rows


def _write_json(path: Path, data, indent: int) -> Path:
    write_atomic(path, (json.dumps(_clean(data), indent=indent, default=_json_default)
                        + "\n").encode())
    return path


def write_metrics(data: dict, folder: Path) -> tuple[Path, Path]:
    """metrics.json and metrics.csv of one journal in `folder`, each written atomically."""
    folder.mkdir(parents=True, exist_ok=True)
    jpath, cpath = folder / "metrics.json", folder / "metrics.csv"
    _write_json(jpath, public(data), indent=2)
    buf = io.StringIO(newline="")
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS)
    writer.writeheader()
    for row in csv_rows(data):
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    write_atomic(cpath, buf.getvalue().encode())
    return jpath, cpath


def run_journals(params, which="all", duration: float = 10.0, out_dir="out/report",
                 quantise: bool = False, grid: int = 11, heatmap: bool = True,
                 animation: bool = True, frames: int = 50, progress=print) -> dict:
    """Run the chosen journals (and the workspace map), write PNG / GIF / JSON / CSV to out_dir.

    One `simulate_batch` call per group of equal static settings: the journals without delay
    and the map share one, journal 11 has its own. Returns {journal number: data} plus
    "heatmap" and "files" (every file written).
    """
    numbers = parse_which(which)
    settings = Settings(duration=float(duration), quantise=bool(quantise))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {n: JOURNAL_RUNS[n]() for n in numbers}
    everything = [r for n in numbers for r in runs[n]]
    if heatmap:
        xs, ys, mask, map_runs = overshoot_map_runs(params, grid)
        everything += map_runs
    progress(f"simulating {len({r.key() for r in everything})} runs of {settings.duration:g} s "
             f"(dt {1e3 * settings.dt:g} ms, control {1e3 * settings.control_period:g} ms"
             f"{', quantised' if settings.quantise else ''}) ...")
    results = dict(zip([r.key() for r in everything], simulate_runs(params, everything, settings)))

    report: dict = {"files": []}
    for n in numbers:
        data = journal_data(params, n, runs[n], [results[r.key()] for r in runs[n]], settings)
        folder = out / f"journal_{n:02d}"
        report["files"] += list(write_metrics(data, folder))
        report["files"] += plots.journal_figures(data, folder)
        report[n] = data
    if heatmap:
        hm = overshoot_map(params, map_runs, [results[r.key()] for r in map_runs], xs, ys, mask,
                           settings)
        report["heatmap"] = hm
        _write_json(out / "workspace_overshoot.json", hm, indent=1)
        report["files"] += [out / "workspace_overshoot.json",
                            plots.overshoot_heatmap(hm, out / "workspace_overshoot.png")]
    if animation and numbers:
        n = numbers[0]
        data = report[n]
        k = next((i for i, m in enumerate(data["runs"]) if m["name"] == "all axes"), 0)
        report["files"].append(animate_run(params, data, k, out / f"journal_{n:02d}_run.gif",
                                           frames=frames))
        report["files"].append(draw_robot_file(params, data["specs"][k].start_pose,
                                               out / "robot.png"))
    summary = {n: public(report[n]) for n in numbers}
    report["files"].append(_write_json(out / "report.json", summary, indent=2))
    return report


def metrics_table(data: dict) -> str:
    """A short text table of one journal's metrics: overshoot (OS) and settling time (Ts) per
    loaded axis, peak torque over the limit; '>T' is not settled within the horizon."""
    lines = [f"{data['title']}  (the report: {data['claim']})"]
    lines.append(f"  {'run':<28} {'status':<22}" + "".join(f"{'OS ' + a:>9}" for a in AXES)
                 + "".join(f"{'Ts ' + a:>8}" for a in AXES) + f"{'tau/lim':>9}")
    for m in data["runs"]:
        st = m["status"] if not m["diverged"] else f"{m['status']} @ {m['t_diverged_s']:.3g} s"
        os_, ts = "", ""
        for a in AXES:
            e = m["axes"][a]
            if not e["wrench"]:
                os_, ts = os_ + f"{'':>9}", ts + f"{'':>8}"
            elif m["diverged"]:
                os_, ts = os_ + f"{'-':>9}", ts + f"{'-':>8}"
            else:
                os_ += f"{100 * e['overshoot']:8.1f}%"
                t_s = e["settling_time_s"]
                ts += f"{'>T':>8}" if t_s is None else f"{t_s:7.2f}s"
        lines.append(f"  {m['name'][:28]:<28} {st:<22}{os_}{ts}{100 * m['peak_torque_ratio']:8.1f}%")
    return "\n".join(lines)


__all__ = ["Settings", "RunSpec", "journal_9", "journal_10", "journal_11", "journal_12",
           "simulate_runs", "journal_data", "run_metrics", "overshoot_map_runs", "overshoot_map",
           "run_journals", "metrics_table", "one_dof_overshoot"]
