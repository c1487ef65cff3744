"""The report's test journals 9-12 (docs/model.md#test-journals) as data: each journal is a list of
`RunSpec`s (plain numbers), with its title, its claim and the settings shared by its runs,
and the run list of the workspace overshoot map. Nothing here simulates or writes; that is
`design.report`.

Units: poses m / rad, wrenches N / N m, delays s (ms where the name says so), times s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ragnar_jax.controller import REPORT_KP, REPORT_ZETA
from ragnar_jax.types import AXES

REPORT_START = (0.1, -0.1, -0.4, 0.1)
REPORT_SIGNS = (1.0, -1.0, -1.0, 1.0)  # the report's step directions: +x, -y, -z, +phi
TEST_LOAD = 0.2  # N and N m, the report's step size

# Journal 11: the model specification (docs/model.md#test-journals) leaves the phi gain and start angle free (the report's model had no phi).
DELAY_KP = (30.0, 20.0, 10.0, 4.0)  # kp_phi = 4, as in the other journals
DELAY_START = (0.1, -0.1, -0.4, 0.0)
DELAY_LOAD = 1.0  # N on x, y, z with the signs of journal 9 (+x, -y, -z); no torque
DELAYS_MS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0)

POSITION_STARTS = ((0.1, -0.1, -0.4, 0.1), (0.0, 0.1, -0.4, -0.1), (0.0, 0.0, -0.3, 0.005))

TITLES = {
    9: "Journal 9: axis independence",
    10: "Journal 10: kp scaling",
    11: "Journal 11: measurement delay",
    12: "Journal 12: position independence",
}
CLAIMS = {
    9: "the response of each axis is independent of the forces on the other axes",
    10: "scaling kp (same zeta) scales the response and keeps the overshoot",
    11: "measurement delays up to 80 ms are tolerated without instability",
    12: "the response does not depend on the platform's position",
}


@dataclass(frozen=True)
class Settings:
    """Static settings shared by every run of a report (they set the compiled computation)."""

    duration: float = 10.0  # s, the report's horizon
    dt: float = 1e-3  # s, plant RK4 step
    control_period: float = 2e-3  # s
    quantise: bool = False
    record_every: int | None = None  # control periods per sample; None: 10 ms where it divides

    def recording(self) -> int:
        if self.record_every is not None:
            return int(self.record_every)
        periods = int(round(self.duration / self.control_period))
        return next(r for r in (5, 4, 2, 1) if periods % r == 0)


@dataclass(frozen=True)
class RunSpec:
    """One step test: start pose (4,), wrench (4,) from t = 0, gains, measurement delay (s)."""

    name: str
    start_pose: tuple
    wrench: tuple
    kp: tuple = REPORT_KP
    zeta: tuple = (REPORT_ZETA,) * 4
    damping_law: str = "report"
    measurement_delay: float = 0.0
    max_delay: float = 0.0  # sizes the delay line; equal across runs that share a batch
    fine: bool = False  # record every control period (fast modes, e.g. delay instabilities)
    tags: dict = field(default_factory=dict, compare=False, hash=False)

    def key(self):
        """Identical tests share one simulation."""
        return (self.start_pose, self.wrench, self.kp, self.zeta, self.damping_law,
                self.measurement_delay, self.max_delay, self.fine)

    def target(self) -> np.ndarray:
        """Signed static deflection w/kp (4,) m / rad."""
        return np.asarray(self.wrench) / np.asarray(self.kp)


def _t(x) -> tuple:
    return tuple(float(v) for v in x)


def _step(axis: int, load: float = TEST_LOAD) -> tuple:
    w = np.zeros(4)
    w[axis] = load * REPORT_SIGNS[axis]
    return _t(w)


def _all_axes(load: float = TEST_LOAD) -> tuple:
    return _t(load * np.asarray(REPORT_SIGNS))


def _fmt(v) -> str:
    return "(" + ", ".join(f"{x:g}" for x in v) + ")"


# ---------------------------------------------------------------- the journals as run lists

def journal_9_runs() -> list[RunSpec]:
    """One axis at a time (+x, -y, -z, +phi, 0.2 N / N m), then all four, at the report pose."""
    runs = [RunSpec(f"{AXES[a]} step", REPORT_START, _step(a), tags={"axis": a}) for a in range(4)]
    return runs + [RunSpec("all axes", REPORT_START, _all_axes(), tags={"axis": None})]


def journal_10_runs() -> list[RunSpec]:
    """The all-axes 0.2 step with kp (12, 8, 4, 4) and with half of it (the report), zeta 0.8;
    and, added here, half kp under half the load, so that the static deflection and with it
    the part of the workspace the test crosses stay the same and only kp changes."""
    half = _t(np.asarray(REPORT_KP) / 2)
    return [RunSpec(f"kp {_fmt(REPORT_KP)}", REPORT_START, _all_axes(), tags={"role": "kp"}),
            RunSpec(f"kp {_fmt(half)}", REPORT_START, _all_axes(), kp=half,
                    tags={"role": "half"}),
            RunSpec(f"kp {_fmt(half)}, load 0.1", REPORT_START, _all_axes(TEST_LOAD / 2), kp=half,
                    tags={"role": "half, same deflection"})]


def journal_11_runs() -> list[RunSpec]:
    """1 N on x, y, z (+x, -y, -z) with kp (30, 20, 10, 4), measurement delays 0-80 ms."""
    wrench = _t(DELAY_LOAD * np.array([REPORT_SIGNS[0], REPORT_SIGNS[1], REPORT_SIGNS[2], 0.0]))
    top = max(DELAYS_MS) * 1e-3
    return [RunSpec(f"{d:g} ms", DELAY_START, wrench, kp=DELAY_KP, measurement_delay=d * 1e-3,
                    max_delay=top, fine=True, tags={"delay_ms": d}) for d in DELAYS_MS]


def journal_12_runs() -> list[RunSpec]:
    """The all-axes step at three start poses."""
    return [RunSpec(f"pose {_fmt(p)}", _t(p), _all_axes()) for p in POSITION_STARTS]


JOURNAL_RUNS = {9: journal_9_runs, 10: journal_10_runs, 11: journal_11_runs, 12: journal_12_runs}


# ---------------------------------------------------------------- the workspace map as a run list

def overshoot_map_runs(params, per_side: int = 11, z: float = -0.4, phi: float = 0.0,
                       serial_margin: float = 0.05, parallel_margin: float = 0.02):
    """Step runs on an x-y grid of reachable start poses (report gains, one axis at a time).

    Returns (xs (nx,), ys (ny,), reachable mask (ny, nx), runs: list[RunSpec]), the runs
    ordered axis-major over the reachable cells.
    """
    from ragnar_jax.workspace import reachable_poses

    if int(per_side) != per_side or per_side < 2:
        raise ValueError(f"the workspace map needs at least 2 poses per side, got {per_side}")
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    xs, ys = np.linspace(lo[0], hi[0], per_side), np.linspace(lo[1], hi[1], per_side)
    gx, gy = np.meshgrid(xs, ys)
    cand = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z), np.full(gx.size, phi)], -1)
    kept = reachable_poses(params, cand, serial_margin=serial_margin,
                           parallel_margin=parallel_margin).poses
    keep = {tuple(p) for p in np.asarray(kept)}
    mask = np.array([tuple(p) in keep for p in cand]).reshape(gx.shape)
    poses = cand[mask.ravel()]
    runs = [RunSpec(f"{AXES[a]} step at {_fmt(p)}", _t(p), _step(a), tags={"axis": a})
            for a in range(4) for p in poses]
    return xs, ys, mask, runs


def parse_which(which) -> list[int]:
    """'all', an int or a list of them -> sorted journal numbers (ValueError if unknown)."""
    if which in ("all", None):
        return sorted(JOURNAL_RUNS)
    items = [which] if isinstance(which, (int, str)) else list(which)
    out = []
    for item in items:
        try:
            n = int(item)
        except (TypeError, ValueError):
            n = None
        if n not in JOURNAL_RUNS:
            raise ValueError(f"unknown journal {item!r}; choose from {sorted(JOURNAL_RUNS)} or 'all'")
        out.append(n)
    return sorted(set(out))
