"""The excitation reference for identification: a safe multi-sine around a centre pose.

`reference(spec, t)` is a sum of sines per task axis around a centre pose, faded in and out
so it starts and ends at rest. Every axis has its own frequencies (no two axes share one),
so the motion is rich enough to separate the masses, inertias and per-arm friction of
`identification`. `check_reference` refuses a reference that leaves the workspace box or
comes near a singularity (docs/model.md#validity: the parallel measure reaches 0 on a band near
x = 0.03-0.07 m at z = -0.45 m; the default centre sits at x = -0.06 m, clear of it).
`commanded_reference` is what the controller is sent each cycle, the same for the virtual
run of `design.excitation` and `ragnar hil --excite`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .controller import home_masses
from .kinematics import inverse_kinematics, singularity_measures
from .types import RobotParams


@dataclass(frozen=True)
class ExcitationSpec:
    """A multi-sine excitation. Poses are [x, y, z, phi] (m, m, m, rad).

    amplitude: peak deviation from `centre` per axis (the sum of its sines is scaled to it);
    base_hz: frequency grid step; the sines of axis a sit at base_hz * (a + 1 + 4 k),
    k = 0..sines-1, with seeded random phases; fade_s: raised-cosine fade in and out. The
    defaults (0.15-2.4 Hz, 0.2 rad in phi) drive the effector's small rotational inertia and
    every arm's velocity hard enough for the fit, within 80 % of the torque limit.
    Control: period_s (the HIL cycle, 1 ms by default), kp (N/m, N m/rad) and zeta of the
    `mass` damping law, stiff enough to follow the reference; velocity_cutoff_hz low-passes
    the controller's velocity estimate (the raw difference of encoder counts is coarse).
    """

    centre: tuple = (-0.06, 0.0, -0.42, 0.0)
    amplitude: tuple = (0.035, 0.058, 0.05, 0.2)
    base_hz: float = 0.15
    sines: int = 4
    duration_s: float = 20.0
    fade_s: float = 1.0
    seed: int = 0
    period_s: float = 1e-3
    kp: tuple = (400.0, 400.0, 400.0, 4.0)
    zeta: float = 0.7
    velocity_cutoff_hz: float = 40.0
    torque_margin: float = 0.8  # largest |command| as a share of the drive limit
    serial_margin: float = 0.1
    parallel_margin: float = 0.05

    def replace(self, **kw) -> "ExcitationSpec":
        return dataclasses.replace(self, **kw).check()

    def check(self) -> "ExcitationSpec":
        """ValueError naming the field unless every setting is usable."""
        for name in ("centre", "amplitude", "kp"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (4,) or not np.all(np.isfinite(v)):
                raise ValueError(f"excitation {name}: expected 4 finite numbers (x, y, z, phi), "
                                 f"got {getattr(self, name)!r}")
        if np.any(np.asarray(self.amplitude) < 0) or np.any(np.asarray(self.kp) <= 0):
            raise ValueError("excitation amplitude must be >= 0 and kp > 0 on every axis")
        positive = ("base_hz", "duration_s", "period_s", "zeta", "velocity_cutoff_hz")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"excitation {name} must be a number > 0, got {v!r}")
        if not (isinstance(self.sines, int) and self.sines >= 1):
            raise ValueError(f"excitation sines must be a whole number >= 1, got {self.sines!r}")
        if not 0 <= self.fade_s <= self.duration_s / 2:
            raise ValueError(f"excitation fade_s must lie in [0, duration_s / 2], got {self.fade_s}")
        if not 0 < self.torque_margin <= 1:
            raise ValueError(f"excitation torque_margin must lie in (0, 1], got {self.torque_margin}")
        if abs(round(self.duration_s / self.period_s) * self.period_s - self.duration_s) > 1e-9:
            raise ValueError(f"excitation duration_s {self.duration_s} must be a whole number of "
                             f"periods ({self.period_s} s)")
        return self

    @classmethod
    def from_dict(cls, data: dict, source: str = "excitation spec") -> "ExcitationSpec":
        """From the keys of a TOML table; unknown keys are errors."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {unknown}; expected {sorted(fields)}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        try:
            return cls(**kw).check()
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from None

    def times(self) -> np.ndarray:
        n = int(round(self.duration_s / self.period_s))
        return np.arange(n) * self.period_s


def _fade(spec: ExcitationSpec, t):
    up = np.clip(t / spec.fade_s, 0.0, 1.0)
    down = np.clip((spec.duration_s - spec.period_s - t) / spec.fade_s, 0.0, 1.0)
    return 0.5 * (1 - np.cos(np.pi * up)) * 0.5 * (1 - np.cos(np.pi * down))


def reference(spec: ExcitationSpec, t) -> np.ndarray:
    """Reference poses (N, 4) at times t (N,) s."""
    t = np.asarray(t, dtype=np.float64)
    rng = np.random.default_rng(spec.seed)
    grid = np.arange(0.0, spec.duration_s, 1e-2)
    out = np.tile(np.asarray(spec.centre, dtype=np.float64), (t.size, 1))
    for a in range(4):
        freqs = spec.base_hz * (a + 1 + 4 * np.arange(spec.sines))
        phases = rng.uniform(0, 2 * np.pi, spec.sines)
        weights = 1.0 / np.sqrt(freqs / freqs[0])  # less displacement at higher frequency
        wave = lambda tt: np.sin(2 * np.pi * freqs * tt[:, None] + phases) @ weights  # noqa
        peak = np.max(np.abs(wave(grid)))
        out[:, a] += spec.amplitude[a] * wave(t) / peak * _fade(spec, t)
    return out


def check_reference(params: RobotParams, spec: ExcitationSpec) -> np.ndarray:
    """The reference on the control grid (N, 4), or ValueError if it is unsafe: outside the
    workspace box, unreachable, or nearer a singularity than the spec's margins."""
    ref = reference(spec, spec.times())
    lo, hi = np.asarray(params.workspace.lower), np.asarray(params.workspace.upper)
    if np.any(ref < lo) or np.any(ref > hi):
        bad = np.argwhere((ref < lo) | (ref > hi))[0]
        raise ValueError(f"excitation leaves the workspace box on axis {'xyzp'[bad[1]]} at "
                         f"t = {spec.times()[bad[0]]:.3f} s: pose {ref[bad[0]].tolist()}")
    coarse = ref[:: max(1, int(round(0.01 / spec.period_s)))]
    if not bool(np.all(np.asarray(inverse_kinematics(params, coarse).reachable))):
        raise ValueError("excitation reaches an unreachable pose; reduce the amplitude")
    serial, parallel = (np.asarray(m) for m in singularity_measures(params, coarse))
    if serial.min() < spec.serial_margin or parallel.min() < spec.parallel_margin:
        k = int(np.argmin(np.minimum(serial / spec.serial_margin, parallel / spec.parallel_margin)))
        raise ValueError(f"excitation comes near a singularity at pose {coarse[k].tolist()} "
                         f"(serial {serial[k]:.3f}, parallel {parallel[k]:.3f}; margins "
                         f"{spec.serial_margin}, {spec.parallel_margin})")
    return ref

def commanded_reference(params: RobotParams, spec: ExcitationSpec) -> tuple[np.ndarray, np.ndarray]:
    """(reference (N, 4), commanded (N, 4)) on the control grid, checked by `check_reference`.

    The impedance controller holds no velocity reference (it damps toward rest); leading the
    pose reference by K_v / K_p times its rate makes K_p e + K_v (0 - z_dot) the tracking law
    K_p (r - z) + K_v (r_dot - z_dot) of the `mass` damping law exactly.
    """
    ref = check_reference(params, spec)
    kp = np.asarray(spec.kp, dtype=np.float64)
    kv = 2.0 * spec.zeta * np.sqrt(kp * np.asarray(home_masses(params)))
    return ref, ref + kv / kp * np.gradient(ref, spec.period_s, axis=0)
