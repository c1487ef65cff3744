"""A compliant object at the pick point (issue 15, item 4): a unilateral spring-damper between
the tool tip and the top of the object, giving the wrench [Fx, Fy, Fz, Mphi] on the platform.

The tool tip is p + Rx(phi) e (docs/model.md#geometry and #dynamics). With penetration d = surface_height -
tip_z and its rate d_dot = -tip_z_dot, the normal force (along +z, on the tool) is

    F = lateral * (k ramp(d, w) + c step(d, w) ramp(d_dot, w_v)),
    ramp(x, w) = x^2 / sqrt(x^2 + w^2) for x > 0 else 0,  step(x, w) = x / sqrt(x^2 + w^2) for x > 0 else 0,

ramp -> x - w^2 / (2 x) once x >> w, and both are C1, so F is exactly zero above the surface,
k d + c d_dot in contact, smooth enough for gradients, and never negative: the damper acts only
while pressing (when releasing, the force is the spring's alone), so the object never pulls.
`lateral` = step(radius - rho, edge_smoothing) confines it to the object's footprint (rho the
horizontal distance of the tip from the object's centre). No friction: Fx = Fy = 0. The
generalised wrench is (d tip / d pose)^T [0, 0, F]: Mphi = (d tip_z / d phi) F.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .batching import as_batch
from .types import Array, RobotParams


class Contact(NamedTuple):
    """A compliant object under the tool; every leaf a float array (vmap over objects)."""

    stiffness: Array  # () N/m, k
    damping: Array  # () N s/m, c (acts only while pressing)
    surface_height: Array  # () m, z of the object's top
    centre: Array  # (2,) m, x, y of the object's axis
    radius: Array  # () m, the footprint: no force beyond it
    smoothing: Array  # () m, w of the penetration ramp
    velocity_smoothing: Array  # () m/s, w_v of the pressing-rate ramp
    edge_smoothing: Array  # () m, width of the footprint's edge


#: A ripe tomato under a small gripper, order-of-magnitude figures (to be identified): about
#: 1 N/mm, so the issue's 5 N bruising limit is reached at 5 mm; a light damper (zeta ~ 0.15
#: against the platform's ~1 kg vertical apparent mass at 1000 N/m); a 60 mm fruit. The ramp's
#: 50 um width makes k * penetration exact to 0.13 % from 1 mm in (bias k w^2 / (2 d)).
TOMATO = dict(stiffness=1000.0, damping=10.0, radius=0.03, smoothing=5e-5,
              velocity_smoothing=1e-3, edge_smoothing=1e-3)


def tool_tip(params: RobotParams, x, y, z, phi):
    """Tool tip p + Rx(phi) e and d/dphi of its (y, z): ((tx, ty, tz), (dty, dtz)), elementwise."""
    e = params.geometry.tool
    c, s = jnp.cos(phi), jnp.sin(phi)
    ry, rz = c * e[1] - s * e[2], s * e[1] + c * e[2]
    return (x + e[0], y + ry, z + rz), (-rz, ry)


def ramp(x, w):
    """x^2 / sqrt(x^2 + w^2) for x > 0, else 0: a C1 ramp that tends to x - w^2 / (2 x)."""
    pos = x > 0
    xs = jnp.where(pos, x, 0.0)
    return jnp.where(pos, xs * xs / jnp.sqrt(xs * xs + w * w), 0.0)


def step(x, w):
    """x / sqrt(x^2 + w^2) for x > 0, else 0: a C0 step from 0 to 1 over about w."""
    pos = x > 0
    xs = jnp.where(pos, x, 0.0)
    return jnp.where(pos, xs / jnp.sqrt(xs * xs + w * w), 0.0)


def normal_force(contact: Contact, tip, tip_z_dot):
    """F (N, along +z on the tool) for tip = (x, y, z) and the tip's vertical rate, elementwise."""
    depth = contact.surface_height - tip[2]
    dx, dy = tip[0] - contact.centre[0], tip[1] - contact.centre[1]
    rho = jnp.sqrt(dx * dx + dy * dy + 1e-18)  # +1 nm^2: finite gradient on the axis
    lateral = step(contact.radius - rho, contact.edge_smoothing)
    spring = contact.stiffness * ramp(depth, contact.smoothing)
    damper = contact.damping * step(depth, contact.smoothing) * ramp(-tip_z_dot,
                                                                      contact.velocity_smoothing)
    return lateral * (spring + damper)


def wrench_components(params: RobotParams, contact: Contact, z, zd):
    """The wrench on the platform as 4 arrays from the pose z and rate zd as 4 arrays each (the
    structure-of-arrays layout of `soa_model`, or scalars): (Fx, Fy, Fz, Mphi)."""
    tip, (_, dtz) = tool_tip(params, z[0], z[1], z[2], z[3])
    tip_z_dot = zd[2] + dtz * zd[3]
    force = normal_force(contact, tip, tip_z_dot)
    zero = jnp.zeros_like(force)
    return zero, zero, force, dtz * force


@jax.jit
def _wrench(params, contact, pose, pose_dot):
    cols = lambda a: tuple(a[..., k] for k in range(4))  # noqa: E731
    return jnp.stack(wrench_components(params, contact, cols(pose), cols(pose_dot)), axis=-1)


def contact_wrench(params: RobotParams, contact: Contact, pose, pose_dot):
    """[Fx, Fy, Fz, Mphi] (..., 4) on the platform at poses and rates (..., 4) (broadcast)."""
    pose = as_batch("pose", pose, 4)
    pose_dot = as_batch("pose_dot", pose_dot, 4)
    return _wrench(params, contact, jnp.asarray(pose), jnp.asarray(pose_dot))


def check_contact(contact: Contact) -> Contact:
    """A Contact with float64 leaves, or a ValueError naming the field that is wrong."""
    shapes = {"centre": (2,)}
    positive = {"smoothing", "velocity_smoothing", "edge_smoothing", "radius"}
    out = {}
    for name in Contact._fields:
        arr = np.asarray(getattr(contact, name), dtype=np.float64)
        shape = shapes.get(name, ())
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            raise ValueError(f"contact.{name}: expected finite numbers of shape {shape}, got "
                             f"{getattr(contact, name)!r}")
        if name in positive and not np.all(arr > 0):
            raise ValueError(f"contact.{name}: expected a value > 0, got {arr.tolist()}")
        if name in ("stiffness", "damping") and not np.all(arr >= 0):
            raise ValueError(f"contact.{name}: expected a value >= 0, got {arr.tolist()}")
        out[name] = arr
    return Contact(**out)


def object_at(params: RobotParams, pick, *, squeeze: float = 0.002, **overrides) -> Contact:
    """The object under the tool at the pick pose (4,), its top `squeeze` m above the tool tip
    there (so holding the pick pose presses k * squeeze: 2 N with the defaults); the TOMATO
    figures unless overridden (stiffness=..., damping=..., radius=..., ...)."""
    pick = np.asarray(as_batch("pick", pick, 4), dtype=np.float64).reshape(4)
    unknown = set(overrides) - set(TOMATO)
    if unknown:
        raise ValueError(f"object_at: unknown fields {sorted(unknown)}; expected some of "
                         f"{sorted(TOMATO)}")
    if not (np.isfinite(squeeze) and squeeze >= 0):
        raise ValueError(f"squeeze: expected a finite depth >= 0 m, got {squeeze}")
    tip, _ = tool_tip(params, *pick)
    fields = {**TOMATO, **overrides}
    return check_contact(Contact(surface_height=float(tip[2]) + squeeze,
                                 centre=np.array([float(tip[0]), float(tip[1])]), **fields))
