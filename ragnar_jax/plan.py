"""A pick-and-place plan (issue 15, items 1-3): the jerk-limited Motion, its phases, the
impedance schedule per phase, the object at the pick point, the part's mass, the singularity
margins and the control period, as one frozen pytree; and what a controller reads from it
per cycle (`Sampled`: the reference, its velocity and acceleration, kp and zeta, the phase).

A phase is a segment of the Motion (one name per segment, `trajectory.CYCLE_SEGMENTS` for a
cycle): its schedule holds over the segment, [start_k, start_{k+1}). The model feedforward of
docs/model.md#tracking, M_z(z_d) z_ddot_d + h(z_d, z_dot_d) + g(z_d), is a task-space
force that `controller.control_update` takes in place of h_hat + g_hat.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import soa_model, trajectory as tr
from .contact import Contact, check_contact, wrench_components
from .params import with_payload
from .controller import DAMPING_LAWS, Gains, velocity_lowpass
from .regions import Margins, check_margins, check_path, outside_box
from .types import Array, RobotParams

_static = dict(static=True)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Plan:
    """One task. Array leaves (differentiable): the Motion (waypoints (S + 1, 4), t_jerk,
    t_acc, t_cruise (S,)), kp and zeta (P, 4) per phase (P = S), the contact object and the
    part's mass payload (kg, carried from the end of the contact phase to the end of release).
    Static: phase names (P,), the damping law, the margins and the control period (s)."""

    motion: tr.Motion
    kp: Array  # (P, 4) N/m, N/m, N/m, N m/rad
    zeta: Array  # (P, 4)
    contact: Contact
    payload: Array  # () kg
    phase_names: tuple = field(default=(), metadata=_static)
    damping_law: str = field(default="mass", metadata=_static)
    margins: Margins = field(default=Margins(), metadata=_static)
    control_period: float = field(default=2e-3, metadata=_static)

    @property
    def phase_starts(self):
        """Start time of every phase and the end time, (P + 1,) s."""
        return tr.segment_starts(self.motion)

    @property
    def duration(self):
        return tr.motion_duration(self.motion)

    def phase_index(self, name: str) -> int:
        """Index of the first phase called `name`, or a ValueError listing the phases."""
        if name not in self.phase_names:
            raise ValueError(f"plan has no phase {name!r}; its phases are {list(self.phase_names)}")
        return self.phase_names.index(name)

    def gains(self, phase: int) -> Gains:
        """The schedule of one phase as Gains."""
        return Gains(np.asarray(self.kp)[phase], np.asarray(self.zeta)[phase], self.damping_law)

    def replace(self, **kw) -> "Plan":
        return dataclasses.replace(self, **kw)


class Sampled(NamedTuple):
    """A plan on a control clock: what the controller reads each cycle."""

    t: Array  # (N,) s
    pose: Array  # (N, 4) z_d
    velocity: Array  # (N, 4) z_dot_d
    acceleration: Array  # (N, 4) z_ddot_d
    kp: Array  # (N, 4)
    zeta: Array  # (N, 4)
    phase: Array  # (N,) int, index into plan.phase_names


def sample_at(plan: Plan, t) -> Sampled:
    """The plan at times t (N,) (traceable; before 0 and after the end it holds the ends)."""
    t = jnp.asarray(t)
    ref = tr.evaluate_core(plan.motion, t)
    starts = plan.phase_starts
    n_phase = jnp.shape(plan.kp)[0]
    phase = jnp.clip(jnp.searchsorted(starts, t, side="right") - 1, 0, n_phase - 1)
    kp, zeta = jnp.asarray(plan.kp)[phase], jnp.asarray(plan.zeta)[phase]
    return Sampled(t, ref.pose, ref.velocity, ref.acceleration, kp, zeta, phase)


def sample_times(plan: Plan, period_s: float) -> np.ndarray:
    """0, period, ... up to the end of the plan (concrete), (N,) s."""
    return tr.sample_times(plan.motion, 1.0 / period_s)


def sample(plan: Plan, period_s: float | None = None) -> Sampled:
    """The plan every period_s (default: its control period) from 0 to its end, as numpy."""
    period = plan.control_period if period_s is None else float(period_s)
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"period_s: expected a finite period > 0 s, got {period_s}")
    out = _sample_jit(plan, jnp.asarray(sample_times(plan, period)))
    return Sampled(*(np.asarray(x) for x in out))


_sample_jit = jax.jit(sample_at)


# ---------------------------------------------------------------- feedforward

def feedforward_soa(params: RobotParams, ar: soa_model.Arms, z, zd, zdd):
    """M_z(z) zdd + h(z, zd) + g(z), 4 entries each (B,) in and out: the task-space force
    under which the plant (no friction, no wrench) follows the reference."""
    tm = soa_model.terms(params, ar, z, zd)
    m = tm.mass
    sym = lambda a, b: m[(min(a, b), max(a, b))]  # noqa: E731
    return [sum(sym(k, j) * zdd[j] for j in range(4)) + tm.coriolis[k] + tm.gravity[k]
            for k in range(4)]


MIDSHIFT = 0.5
FF_CHUNK = 1024  # samples per compiled call: one compilation for every plan length


@jax.jit
def _ff_chunk(params, pose, vel, acc):
    cols = lambda a: [a[:, k] for k in range(4)]  # noqa: E731
    out = feedforward_soa(params, soa_model.arms(params), cols(pose), cols(vel), cols(acc))
    return jnp.stack(out, -1)


def feedforward_forces(params: RobotParams, sampled: Sampled) -> np.ndarray:
    """Task-space feedforward M_z(z_d) z_ddot_d + h(z_d, z_dot_d) + g(z_d), (N, 4) N, N, N,
    N m, for every sample; `params` is the controller's model (add a carried payload to its
    effector mass to feed it forward). In fixed chunks, so any N reuses one compilation."""
    pose, vel, acc = (np.asarray(x, dtype=np.float64) for x in
                      (sampled.pose, sampled.velocity, sampled.acceleration))
    n = len(pose)
    pad = (-n) % FF_CHUNK
    grow = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, axis=0)])  # noqa: E731
    pose, vel, acc = grow(pose), grow(vel), grow(acc)
    parts = [np.asarray(_ff_chunk(params, pose[k:k + FF_CHUNK], vel[k:k + FF_CHUNK],
                                  acc[k:k + FF_CHUNK])) for k in range(0, len(pose), FF_CHUNK)]
    return np.concatenate(parts)[:n]


# ---------------------------------------------------------------- per-cycle controller inputs

class CycleInputs(NamedTuple):
    """What the tracking controller takes in cycle k (leaves (..., 4) or (...,)): pass
    reference, reference_velocity and feedforward to `controller.control_update` as they are."""

    reference: Array  # z_d(t_k - tau_c): the pose the delayed measurement is compared with
    # z_dot_d(t_k - tau_c - T/2), a backward difference's instant; with the controller's
    # velocity low-pass, the backward differences of the reference through that filter
    reference_velocity: Array
    feedforward: Array  # M z_ddot_d + h + g at t_k + T/2 (the middle of the held torque)
    kp: Array
    zeta: Array
    phase: Array  # int, the phase at t_k


def retarget(params: RobotParams, ar: soa_model.Arms, at, to, force):
    """The task force f' with J^T(to) f' = J^T(at) f: the arm torques of `force` at pose `at`
    (..., 4), expressed at pose `to`, where the controller maps its force (J^T at its estimate,
    about the reference at t_k - tau_c). 4 entries in and out."""
    cols = lambda a: [a[..., k] for k in range(4)]  # noqa: E731
    tau = soa_model.joint_torques(soa_model.kinematics(params, ar, cols(at)), force)
    kin = soa_model.kinematics(params, ar, cols(to))
    y = [tau[i] / kin.jb[i] for i in range(4)]  # J_a^T y = f', tau_i = jb_i y_i
    rows = [kin.rod[0], kin.rod[1], kin.rod[2], kin.ja_phi]  # J_a[i] = (rod_i, ja_phi_i)
    return [sum(rows[c][i] * y[i] for i in range(4)) for c in range(4)]


def reference_rate(plan: Plan, t, compensated_delay, velocity_cutoff_hz: float | None = None):
    """The reference velocity the damping compares z_dot_hat with, at control times t (N,),
    traceable. Without a low-pass: z_dot_d(t - tau_c - T/2), the instant of a backward
    difference of the delayed measurement. With the controller's low-pass (Hz): the backward
    differences of the reference at t - tau_c through the same filter (`controller.
    velocity_lowpass`; t must then be the control clock, consecutive periods, starting at
    rest), so the filter's lag (1 / (2 pi f_c), 6.4 ms at 25 Hz) is on both sides."""
    period = plan.control_period
    if velocity_cutoff_hz is None:
        return tr.evaluate_core(plan.motion, t - compensated_delay - 0.5 * period).velocity
    now = tr.evaluate_core(plan.motion, t - compensated_delay).pose
    before = tr.evaluate_core(plan.motion, t - compensated_delay - period).pose
    return velocity_lowpass((now - before) / period, period, velocity_cutoff_hz)


def cycle_inputs_core(params: RobotParams, ar: soa_model.Arms, plan: Plan, t,
                      compensated_delay, payload_known, contact_feedforward: bool = True,
                      dynamic: bool = True, velocity_cutoff_hz: float | None = None):
    """`CycleInputs` of one plan (no batch axes) at control times t (N,), traceable.

    Timing (docs/model.md#sampling-delays-and-quantisation): the measurement is compensated_delay tau_c old and the
    velocity estimate half a period older still, so the feedback compares them with the
    reference at those instants; the torque is held for one period T, so the feedforward is
    taken at its middle, as arm torques, and expressed as the task force that the controller's
    J^T (at its estimate, about the reference at t_k - tau_c) maps to them. With tau_c the true delay and a true model, the feedback then sees
    only real deviations. payload_known (kg) is fed forward while the part is held
    (`carrying`); with contact_feedforward (static) the plan's object's wrench along the
    reference too (without it the object pushes the soft contact phase off its reference).
    velocity_cutoff_hz (static): the controller's velocity low-pass (`reference_rate`)."""
    period = plan.control_period
    t = jnp.asarray(t)
    now = sample_at(plan, t)
    fb = tr.evaluate_core(plan.motion, t - compensated_delay)
    mid = tr.evaluate_core(plan.motion, t + MIDSHIFT * period)
    held = carrying(plan, now.phase)
    model = with_payload(params, jnp.where(held, payload_known, 0.0))
    cols = lambda a: [a[..., k] for k in range(4)]  # noqa: E731
    if dynamic:
        force = feedforward_soa(model, ar, cols(mid.pose), cols(mid.velocity), cols(mid.acceleration))
    else:  # gravity at the reference only (a baseline)
        zero = [jnp.zeros_like(a) for a in cols(mid.pose)]
        force = feedforward_soa(model, ar, cols(fb.pose), zero, zero)
    if contact_feedforward:  # the object's push along the reference, from the plan's contact model
        w = object_wrench(params, plan, now.phase, cols(mid.pose), cols(mid.velocity))
        force = [f - wk for f, wk in zip(force, w)]
    ff = jnp.stack(retarget(params, ar, mid.pose, fb.pose, force), -1)
    rate = reference_rate(plan, t, compensated_delay, velocity_cutoff_hz)
    return CycleInputs(fb.pose, rate, ff, now.kp, now.zeta, now.phase)


def _cycle_inputs_fn(params, plan, t, compensated_delay, payload_known, contact_feedforward,
                     velocity_cutoff_hz):
    return cycle_inputs_core(params, soa_model.arms(params), plan, t, compensated_delay,
                             payload_known, contact_feedforward,
                             velocity_cutoff_hz=velocity_cutoff_hz)


_cycle_inputs = jax.jit(_cycle_inputs_fn,
                        static_argnames=("contact_feedforward", "velocity_cutoff_hz"))


def cycle_inputs(params: RobotParams, plan: Plan, compensated_delay: float = 0.0,
                 payload_known: float | None = None, period_s: float | None = None,
                 contact_feedforward: bool = True, velocity_cutoff_hz: float | None = None,
                 settle_s: float = 0.0):
    """(t (N,), CycleInputs (N, ...)) for every control cycle of a plan, as numpy: the stream
    a runner feeds `control_update`, the same as `tracking` simulates. params: the
    controller's model; payload_known defaults to the plan's part mass; period_s to its
    control period; contact_feedforward: see `cycle_inputs_core`; velocity_cutoff_hz: the
    controller's velocity low-pass (its `ControllerConfig.cutoff_hz`; None: off); settle_s:
    the clock runs on this long past the plan's end (the plan held there), so that a filtered
    reference velocity comes to rest in the last rows."""
    period = plan.control_period if period_s is None else float(period_s)
    if period != plan.control_period:
        plan = plan.replace(control_period=period)
    if not (np.isfinite(compensated_delay) and compensated_delay >= 0):
        raise ValueError(f"compensated_delay: expected a finite delay >= 0 s, got "
                         f"{compensated_delay}")
    known = float(plan.payload) if payload_known is None else float(payload_known)
    if not (np.isfinite(settle_s) and settle_s >= 0):
        raise ValueError(f"settle_s: expected a finite time >= 0 s, got {settle_s}")
    t = sample_times(plan, period)
    t = np.concatenate([t, t[-1] + period * np.arange(1, int(np.ceil(settle_s / period - 1e-9)) + 1)])
    if velocity_cutoff_hz is not None and not (np.isfinite(velocity_cutoff_hz)
                                               and velocity_cutoff_hz > 0):
        raise ValueError(f"velocity_cutoff_hz: expected a frequency > 0 Hz or None (off), got "
                         f"{velocity_cutoff_hz}")
    out = _cycle_inputs(params, plan, jnp.asarray(t), compensated_delay, known,
                        contact_feedforward=bool(contact_feedforward),
                        velocity_cutoff_hz=None if velocity_cutoff_hz is None
                        else float(velocity_cutoff_hz))
    return t, CycleInputs(*(np.asarray(x) for x in out))


# ---------------------------------------------------------------- checks (Python boundary)

def check_plan(params: RobotParams, plan: Plan) -> Plan:
    """The plan with float64 leaves, or a ValueError naming the problem: a malformed or
    non-finite Motion (NaN, negative or non-monotonic time), a schedule of the wrong shape or
    not > 0, a bad contact or payload, an unknown damping law, a waypoint outside the
    workspace box, or a path that crosses or comes closer to a singularity than the plan's
    margins (`regions.check_path`)."""
    if not isinstance(plan, Plan):
        raise ValueError(f"plan: expected a ragnar_jax.plan.Plan, got {type(plan).__name__}")
    try:
        motion = tr.check_motion(plan.motion)
    except ValueError as err:
        raise ValueError(f"plan timing: {err}") from None
    n_seg = len(motion.t_jerk)
    total = float(np.sum(tr.segment_durations(motion.t_jerk, motion.t_acc, motion.t_cruise)))
    if not total > 0:
        raise ValueError("plan timing: the plan lasts 0 s (every segment has zero duration)")
    names = tuple(plan.phase_names)
    if len(names) != n_seg or not all(isinstance(n, str) and n for n in names):
        raise ValueError(f"plan.phase_names: expected {n_seg} names, one per segment, got "
                         f"{list(names)}")
    sched = {}
    for key in ("kp", "zeta"):
        arr = np.asarray(getattr(plan, key), dtype=np.float64)
        if arr.shape != (n_seg, 4):
            raise ValueError(f"plan.{key}: expected shape ({n_seg}, 4), one row per phase, got "
                             f"{arr.shape}")
        bad = np.argwhere(~(np.isfinite(arr) & (arr > 0)))
        if len(bad):
            k = int(bad[0][0])
            raise ValueError(f"plan.{key}: phase {k} ({names[k]}) has {arr[k].tolist()}; "
                             f"expected finite values > 0")
        sched[key] = arr
    if plan.damping_law not in DAMPING_LAWS:
        raise ValueError(f"plan.damping_law must be one of {DAMPING_LAWS}, got "
                         f"{plan.damping_law!r}")
    if plan.damping_law == "modal" and not np.all(sched["zeta"] == sched["zeta"][:, :1]):
        raise ValueError("plan.zeta: the modal law takes one damping ratio per phase (four "
                         "equal values per row)")
    contact = check_contact(plan.contact)
    payload = np.asarray(plan.payload, dtype=np.float64)
    if payload.shape != () or not (np.isfinite(payload) and payload >= 0):
        raise ValueError(f"plan.payload: expected a finite mass >= 0 kg, got {plan.payload!r}")
    period = float(plan.control_period)
    if not (np.isfinite(period) and period > 0):
        raise ValueError(f"plan.control_period: expected a finite period > 0 s, got {period}")
    margins = check_margins(plan.margins)
    outside = outside_box(params, motion.waypoints)
    if outside is not None:
        raise ValueError(f"plan path: {outside}")
    path = check_path(params, motion.waypoints, margins)
    if not path.clear:
        raise ValueError(f"plan path: {path.reason} (margins: serial {margins.serial}, "
                         f"parallel {margins.parallel})")
    return Plan(motion, sched["kp"], sched["zeta"], contact, payload, names, plan.damping_law,
                margins, period)


def object_present(plan: Plan, phase):
    """Whether the plan's object stands at the pick point in `phase` (int array): until the
    part is picked, through the contact phase; from then on it is the part the platform
    carries (`carrying`) and then the part placed. True throughout if the plan has no
    contact or release phase (the object is then only an obstacle)."""
    names = plan.phase_names
    if "contact" not in names or "release" not in names:
        return jnp.ones(jnp.shape(phase), bool)
    return phase <= names.index("contact")


def present_wrench(params: RobotParams, contact: Contact, present, pose, pose_dot):
    """The wrench components of `contact` (`contact.wrench_components`) on the tool at pose,
    pose_dot (lists of 4 arrays), zero where `present` (an `object_present` result) is False."""
    return [jnp.where(present, w, 0.0) for w in wrench_components(params, contact, pose, pose_dot)]


def object_wrench(params: RobotParams, plan: Plan, phase, pose, pose_dot):
    """The plan's object's wrench on the tool at pose, pose_dot in `phase` (`present_wrench`
    of `object_present`)."""
    return present_wrench(params, plan.contact, object_present(plan, phase), pose, pose_dot)


def carrying(plan: Plan, phase):
    """Whether the part is held in `phase` (int array): from after the contact phase to the
    end of the release phase (a cycle's names; False throughout if it has no such phases)."""
    names = plan.phase_names
    if "contact" not in names or "release" not in names:
        return jnp.zeros(jnp.shape(phase), bool)
    return (phase > names.index("contact")) & (phase <= names.index("release"))


def build(cycle: tr.Cycle, contact: Contact, *, kp, zeta, payload: float = 0.0,
          damping_law: str = "mass", margins: Margins = Margins(),
          control_period: float = 2e-3) -> Plan:
    """A Plan from a `trajectory.Cycle` (or any Motion with names) and a schedule: kp, zeta
    (P, 4), or a dict {phase name: (4,)} with a "default" entry for the phases it omits."""
    names = tuple(cycle.names)

    def rows(value, key):
        if isinstance(value, dict):
            if "default" not in value and not set(names) <= set(value):
                raise ValueError(f"{key}: a schedule dict needs a 'default' entry or every phase "
                                 f"{list(names)}")
            unknown = set(value) - set(names) - {"default"}
            if unknown:
                raise ValueError(f"{key}: unknown phase(s) {sorted(unknown)}; phases are "
                                 f"{list(names)}")
            return np.stack([np.broadcast_to(np.asarray(value.get(n, value.get("default")),
                                                        dtype=np.float64), (4,)) for n in names])
        return np.broadcast_to(np.asarray(value, dtype=np.float64), (len(names), 4)).copy()

    return Plan(cycle.motion, rows(kp, "kp"), rows(zeta, "zeta"), contact,
                np.asarray(payload, dtype=np.float64), names, damping_law, margins,
                float(control_period))
