"""What a user asks of the gains: the tuning spec (TOML or Python).

    schema = "ragnar-tune-spec/1"
    [tune]
    damping_law = "scheduled"          # mass | scheduled | modal (report, listing also run)
    controller = "predicted_rate"      # estimate | predicted_gravity | predicted | predicted_rate
    torque_rounding = "error_feedback" # nearest | error_feedback (the runner's per-mille rounding)
    wrench = [0.5, 0.5, 0.6, 0.04]     # the test load per axis, N, N, N, N m
    max_deflection = [0.02, 0.02, 0.025, 0.12]  # kp >= |wrench| / max_deflection
    target_overshoot = [0.05, 0.05, 0.05, 0.05]
    delays_s = [0.0, 0.01, 0.02]       # trained; the held-out set adds the midpoints
    velocity_cutoff_hz = 25.0          # the velocity low-pass the runner uses (0: off)
    friction_compensation = true       # the controller adds its model's joint friction
    kp_free = [true, true, true, true]  # false keeps kp_init on that axis
    kp_min = [...]; kp_max = [...]

The schema line is required; every key of [tune] has a default (the fields of TuneSpec);
unknown keys are errors.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from ragnar_jax.controller import (DAMPING_LAWS, STRUCTURES, TORQUE_ROUNDINGS, VELOCITY_SOURCES,
                                   ControllerConfig)
from ragnar_jax.delay import ESTIMATE_ERROR_S, UNSEEN_DELAY_S
from ragnar_jax.io import read_toml


#: The schema line of a tuning spec file.
TUNE_SPEC_SCHEMA = "ragnar-tune-spec/1"


def closed_form_zeta(overshoot: float) -> float:
    """Damping ratio of a second-order system with the given step overshoot (fraction)."""
    log_os = math.log(overshoot)
    return -log_os / math.sqrt(math.pi ** 2 + log_os ** 2)


@dataclass(frozen=True)
class TuneSpec:
    """Targets, scenario set and optimiser settings of a gain design (SI units)."""

    damping_law: str = "scheduled"
    # the controller the gains are for (written to the file's [controller]): where the law is
    # evaluated (controller.STRUCTURES) and the velocity estimate and its low-pass (None: off;
    # 0 in a TOML file)
    controller: str = "predicted_rate"
    velocity: str = "difference"
    velocity_cutoff_hz: float | None = 25.0
    # the controller adds its model's joint friction at the estimated rates (a no-op for a
    # model without friction, as the default parameters are)
    friction_compensation: bool = True
    # how the runner rounds torque requests to per-mille steps (controller.TORQUE_ROUNDINGS):
    # with error feedback the commands average to the law's torques
    torque_rounding: str = "error_feedback"
    # every scenario compensates its own nominal delay (tau_c = d, as the runner measures it);
    # mismatch scenarios run the actual delay d +- delay_mismatch_s (clipped at 0)
    delay_mismatch_s: float = 0.005
    # the delay the runner compensates when it has not measured one: one 2 ms period, what the
    # SYNC -> TPDO -> RPDO cycle adds; the lockstep rehearsal's 0 is within the mismatch
    compensated_delay_s: float = 0.002
    # how the runner gets the delay it compensates, and what the held-out check verifies:
    # "measured" (its running estimate of SYNC -> torque RPDO plus unseen_delay_s, clamped to
    # the verified delays, `ragnar_jax.delay`; verified at the actual delay +-
    # delay_estimate_error_s and with a delay that wanders) or "fixed" (compensated_delay_s
    # whatever the bus does)
    compensated_delay: str = "measured"
    delay_estimate_error_s: float = ESTIMATE_ERROR_S
    unseen_delay_s: float = UNSEEN_DELAY_S
    # the deployed chain: encoder counts and per-mille torque in training (straight-through
    # rounding) and in the held-out check (exact)
    quantise: bool = True
    target_overshoot: tuple = (0.05, 0.05, 0.05, 0.05)
    # scenario set: workspace poses x delays x one step per axis
    poses: int = 8
    heldout_poses: int = 96
    sampler: str = "sobol"  # or "lhs": scrambled, from `seed`
    seed: int = 0
    # the poses the gains are verified at (and the runner holds to): a step of the test load
    # must stay reachable (near serial measure 0.2, 17 mm of x can leave the reachable set) and
    # off the parallel-singular band (0.014 of parallel measure per cm of x near it)
    serial_margin: float = 0.25
    parallel_margin: float = 0.1
    box_lower: tuple | None = None  # default: the robot's workspace box
    box_upper: tuple | None = None
    delays_s: tuple = (0.0, 0.01, 0.02)  # measurement delay (encoder read to control)
    axes: tuple = (0, 1, 2, 3)  # which axes get a step (0 x, 1 y, 2 z, 3 phi)
    # the test load per axis (N, N, N, N m): one per-mille torque step is about 0.05 N at the
    # platform, so a 0.2 N step is four steps and its overshoot largely quantisation; the
    # largest deflection keeps a step off the parallel-singular band (about 0.014 of parallel
    # measure per cm of x there) and inside the box's margin: kp >= |wrench| / max_deflection
    wrench: tuple = (0.5, 0.5, 0.6, 0.04)
    max_deflection: tuple = (0.02, 0.02, 0.025, 0.12)  # m, m, m, rad
    # the smallest load that holds: load scales tried on the first `load_poses` held-out poses;
    # "holds" is worst |OS - OS*| <= hold_tolerance on an axis and no divergence
    load_scales: tuple = (0.25, 0.5, 1.0)
    load_poses: int = 8
    hold_tolerance: float = 0.02
    # of the held-out runs: the slowest peak (z, kp 24 N/m, M_zz up to 2.4 kg) is at about 1.4 s
    horizon_s: float = 1.6
    train_horizon_s: float | None = None  # of the training runs (None: horizon_s)
    dt: float = 0.001
    control_period_s: float = 0.002
    # the plant step of the training runs (None: one control period); the held-out checks
    # always run at dt
    train_dt: float | None = None
    # decision variables
    kp_init: tuple = (28.0, 26.0, 26.0, 0.4)
    kp_free: tuple = (True, True, True, True)
    kp_min: tuple = (0.5, 0.5, 0.5, 0.002)
    kp_max: tuple = (60.0, 60.0, 60.0, 1.0)
    stiffness_weight: float = 0.002  # loss - weight * mean(log kp): prefers stiffness
    zeta_init: tuple | None = None  # default: the closed-form zeta of the target overshoot
    zeta_min: float = 0.2
    zeta_max: float = 1.5
    # optimiser
    optimizer: str = "adam"  # or "lbfgs"
    # "axis": each run's derivative along its own axis's kp and zeta only (two tangents);
    # "full": every parameter (one tangent each, the exact gradient)
    gradient: str = "axis"
    steps: int = 12
    learning_rate: float = 0.06
    patience: int = 6
    temperature: float = 0.004  # soft maximum over scenarios, in overshoot fraction
    divergence_weight: float = 1.0
    torque_weight: float = 1.0
    settle_weight: float = 0.2
    precision: str = "float32"  # of the training runs (faster); held-out checks run in float64

    def replace(self, **kw) -> "TuneSpec":
        return dataclasses.replace(self, **kw).check()

    def check(self) -> "TuneSpec":
        if self.damping_law not in DAMPING_LAWS:
            raise ValueError(f"damping_law must be one of {DAMPING_LAWS}, got {self.damping_law!r}")
        if self.controller not in STRUCTURES:
            raise ValueError(f"controller must be one of {STRUCTURES}, got {self.controller!r}")
        if self.torque_rounding not in TORQUE_ROUNDINGS:
            raise ValueError(f"torque_rounding must be one of {TORQUE_ROUNDINGS}, got "
                             f"{self.torque_rounding!r}")
        if self.velocity not in VELOCITY_SOURCES:
            raise ValueError(f"velocity must be one of {VELOCITY_SOURCES}, got {self.velocity!r}")
        if not isinstance(self.friction_compensation, bool):
            raise ValueError(f"friction_compensation must be true or false, got "
                             f"{self.friction_compensation!r}")
        if self.velocity_cutoff_hz is not None and not (
                math.isfinite(self.velocity_cutoff_hz) and self.velocity_cutoff_hz > 0):
            raise ValueError(f"velocity_cutoff_hz must be > 0 Hz (or None, 0 in TOML: off), got "
                             f"{self.velocity_cutoff_hz!r}")
        for name in ("delay_mismatch_s", "compensated_delay_s", "delay_estimate_error_s",
                     "unseen_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a delay >= 0 s, got {v!r}")
        if self.compensated_delay not in ("measured", "fixed"):
            raise ValueError(f"compensated_delay must be 'measured' (the runner's estimate of the "
                             f"delay it measures) or 'fixed' (compensated_delay_s), got "
                             f"{self.compensated_delay!r}")
        four = ("target_overshoot", "wrench", "kp_init", "kp_free", "kp_min", "kp_max",
                "max_deflection")
        for name in four:
            if len(getattr(self, name)) != 4:
                raise ValueError(f"{name} must have 4 entries (x, y, z, phi), got "
                                 f"{getattr(self, name)!r}")
        pos = lambda name, v: (_ for _ in ()).throw(  # noqa: E731
            ValueError(f"{name} must be > 0, got {v!r}"))
        for name in ("target_overshoot", "kp_init", "kp_min", "kp_max", "max_deflection"):
            arr = np.asarray(getattr(self, name), dtype=float)
            if not (np.all(np.isfinite(arr)) and np.all(arr > 0)):
                pos(name, getattr(self, name))
        if not np.all(np.asarray(self.target_overshoot) < 1):
            raise ValueError(f"target_overshoot must be below 1 (a fraction: 0.05 is 5 %), got "
                             f"{self.target_overshoot!r}")
        lo, hi, k0 = (np.asarray(getattr(self, n), float) for n in ("kp_min", "kp_max", "kp_init"))
        if np.any(lo > k0) or np.any(k0 > hi):
            raise ValueError(f"kp_init {self.kp_init} must lie within kp_min {self.kp_min} and "
                             f"kp_max {self.kp_max}")
        if not 0 < self.zeta_min < self.zeta_max:
            raise ValueError(f"need 0 < zeta_min < zeta_max, got {self.zeta_min}, {self.zeta_max}")
        if self.zeta_init is not None:
            z = np.asarray(self.zeta_init, float)
            if z.shape != (4,) or np.any(z <= self.zeta_min) or np.any(z >= self.zeta_max):
                raise ValueError(f"zeta_init must be 4 values inside (zeta_min, zeta_max), got "
                                 f"{self.zeta_init!r}")
        if not self.delays_s or any(d < 0 or not math.isfinite(d) for d in self.delays_s):
            raise ValueError(f"delays_s must be a non-empty list of delays >= 0 s, got "
                             f"{self.delays_s!r}")
        if not self.axes or any(a not in (0, 1, 2, 3) for a in self.axes):
            raise ValueError(f"axes must be a non-empty subset of 0..3, got {self.axes!r}")
        if any(abs(self.wrench[a]) == 0 for a in self.axes):
            raise ValueError(f"wrench must be non-zero on every stepped axis, got {self.wrench!r}")
        floor = self.kp_lower()
        if np.any(floor > np.asarray(self.kp_max, float)):
            raise ValueError(f"the load {self.wrench} over max_deflection {self.max_deflection} "
                             f"needs kp >= {np.round(floor, 4).tolist()}, above kp_max "
                             f"{self.kp_max}: raise kp_max or max_deflection, or lower the load")
        fixed = ~np.asarray(self.kp_free, bool)
        if np.any(fixed & (np.asarray(self.kp_init, float) < floor)):
            raise ValueError(f"kp_init {self.kp_init} on a fixed axis is below |wrench| / "
                             f"max_deflection = {np.round(floor, 4).tolist()}: the test load "
                             f"would deflect it further than max_deflection {self.max_deflection}")
        if not self.load_scales or any(not (math.isfinite(s) and s > 0) for s in self.load_scales):
            raise ValueError(f"load_scales must be a non-empty list of factors > 0, got "
                             f"{self.load_scales!r}")
        if not (math.isfinite(self.hold_tolerance) and self.hold_tolerance > 0):
            pos("hold_tolerance", self.hold_tolerance)
        for name in ("poses", "heldout_poses", "steps", "patience", "load_poses"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("horizon_s", "dt", "control_period_s", "learning_rate", "temperature"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                pos(name, v)
        if self.sampler not in ("sobol", "lhs"):
            raise ValueError(f"sampler must be 'sobol' or 'lhs', got {self.sampler!r}")
        if self.gradient not in ("axis", "full"):
            raise ValueError(f"gradient must be 'axis' or 'full', got {self.gradient!r}")
        if self.train_horizon_s is not None and not (
                math.isfinite(self.train_horizon_s) and self.train_horizon_s > 0):
            pos("train_horizon_s", self.train_horizon_s)
        if self.train_dt is not None:
            if not (math.isfinite(self.train_dt) and self.train_dt > 0):
                pos("train_dt", self.train_dt)
            n = self.control_period_s / self.train_dt
            if abs(n - round(n)) > 1e-9 * n:
                raise ValueError(f"train_dt = {self.train_dt} s must divide control_period_s = "
                                 f"{self.control_period_s} s (a whole number of plant steps "
                                 "per control period)")
        if self.optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer must be 'adam' or 'lbfgs', got {self.optimizer!r}")
        if self.precision not in ("float64", "float32"):
            raise ValueError(f"precision must be 'float64' or 'float32', got {self.precision!r}")
        if (self.box_lower is None) != (self.box_upper is None):
            raise ValueError("give both box_lower and box_upper, or neither")
        return self

    def training_horizon(self) -> float:
        return self.horizon_s if self.train_horizon_s is None else self.train_horizon_s

    def training_dt(self) -> float:
        return self.control_period_s if self.train_dt is None else self.train_dt

    def kp_lower(self) -> np.ndarray:
        """The lower kp bound per axis: kp_min, raised to |wrench| / max_deflection."""
        return np.maximum(np.asarray(self.kp_min, float),
                          np.abs(np.asarray(self.wrench, float))
                          / np.asarray(self.max_deflection, float))

    def initial_kp(self) -> np.ndarray:
        """kp_init, within the bounds (kp_lower, kp_max) on the free axes."""
        k0 = np.asarray(self.kp_init, float)
        clipped = np.clip(k0, self.kp_lower(), np.asarray(self.kp_max, float))
        return np.where(np.asarray(self.kp_free, bool), clipped, k0)

    def controller_config(self) -> ControllerConfig:
        """The ControllerConfig the gains are designed for and the file records."""
        return ControllerConfig(structure=self.controller, velocity=self.velocity,
                                cutoff_hz=self.velocity_cutoff_hz,
                                friction_compensation=self.friction_compensation,
                                torque_rounding=self.torque_rounding)

    def initial_zeta(self) -> np.ndarray:
        if self.zeta_init is not None:
            return np.asarray(self.zeta_init, float)
        return np.array([closed_form_zeta(o) for o in self.target_overshoot])


_TUPLES = {f.name for f in dataclasses.fields(TuneSpec)
           if "tuple" in str(f.type)}


def spec_from_dict(data: dict, *, source: str = "spec") -> TuneSpec:
    """The spec of a parsed spec file: `schema = TUNE_SPEC_SCHEMA` and a [tune] table."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a table")
    if "schema" not in data:
        raise ValueError(f"{source}: not a tuning spec (no schema key; expected schema = "
                         f"{TUNE_SPEC_SCHEMA!r} on its first line, before [tune])")
    if data["schema"] != TUNE_SPEC_SCHEMA:
        raise ValueError(f"{source}: schema must be {TUNE_SPEC_SCHEMA!r}, got {data['schema']!r}")
    unknown = set(data) - {"schema", "tune"}
    if unknown:
        raise ValueError(f"{source}: unknown table(s) {sorted(unknown)}; expected [tune]")
    if not isinstance(data.get("tune", {}), dict):
        raise ValueError(f"{source}: tune must be a table ([tune]), got {data['tune']!r}")
    table = dict(data.get("tune", {}))
    names = {f.name for f in dataclasses.fields(TuneSpec)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ValueError(f"{source}: unknown key(s) {unknown} in [tune]; expected some of "
                         f"{sorted(names)}")
    for key in list(table):
        if key in _TUPLES and isinstance(table[key], list):
            table[key] = tuple(table[key])
    if table.get("velocity_cutoff_hz") == 0:  # TOML has no None: 0 is off
        table["velocity_cutoff_hz"] = None
    try:
        return TuneSpec(**table).check()
    except (TypeError, ValueError) as err:
        raise ValueError(f"{source}: {err}") from None


def load_spec(path) -> TuneSpec:
    """A spec from a TOML file (ValueError naming the file and the key on any error)."""
    return spec_from_dict(read_toml(path), source=str(path))
