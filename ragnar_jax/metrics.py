"""Step-response metrics on arrays (docs/model.md#metrics).

Plain arrays in, plain numbers out, so the same code reads simulated and HIL
logs. Every function is pure ``jax.numpy`` (jit / vmap / grad safe), is
already wrapped in ``jax.jit`` (``tail`` and ``ndim`` are static), and also
accepts numpy arrays.

Conventions
-----------
* Time is the LAST axis; leading axes are batch axes: ``dz`` is ``(..., T)``.
* ``dz`` is the displacement from the start value on one axis (m or rad).
* ``target`` is the signed static deflection ``w/kp`` of a step wrench ``w``
  on an axis with gain ``kp`` (gravity compensated), shape ``(...)``,
  broadcast against ``dz.shape[:-1]``.
* ``s = sign(target)`` (+1 for a zero target); "along the step" means ``s*dz``.
* ``target`` must be non-zero. A ValueError cannot be raised under jit, so
  ``|target|`` is floored at ``1e-12`` instead: a zero target gives huge but
  finite numbers, never NaN.
* Non-finite samples propagate into ``overshoot``, ``peak`` and
  ``steady_state_error``; the settling metrics count them as outside the band.
  Use :func:`diverged` to flag such runs.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "StepInfo",
    "diverged",
    "overshoot",
    "peak_torque_ratio",
    "settling_time",
    "soft_overshoot",
    "soft_peak_torque_ratio",
    "soft_settling_time",
    "steady_state_error",
    "step_info",
]

_TINY = 1e-12  # floor on |target| (m or rad)


def _sign_mag(target):
    """Return ``(s, |target|_floored)``, both shaped like ``target``."""
    target = jnp.asarray(target)
    s = jnp.where(target < 0, -1.0, 1.0)
    return s, jnp.maximum(jnp.abs(target), _TINY)


def _along(dz, target):
    """Normalised response ``s*dz/|target|`` (..., T); 1 is the target."""
    s, mag = _sign_mag(target)
    return s[..., None] * jnp.asarray(dz) / mag[..., None]


def _band_error(dz, target, band):
    """``|dz - target| / (band*|target|)`` (..., T); > 1 is outside the band."""
    target = jnp.asarray(target)
    _, mag = _sign_mag(target)
    return jnp.abs(jnp.asarray(dz) - target[..., None]) / (band * mag[..., None])


def _logsumexp_max(x, temperature, axis):
    """Soft maximum ``temperature*logsumexp(x/temperature)``; in [max, max + temperature*log N]."""
    return temperature * jax.nn.logsumexp(x / temperature, axis=axis)


def _future_max(x):
    """``max_{j>=k} x_j`` along the last axis; the gradient goes to the arg-max sample.

    Gathering ``x`` at the first right-to-left record ``j >= k`` (where ``x_j``
    is at least every later value) gives the same values as a reverse cummax,
    with a cheap gather gradient instead of an associative scan.
    """
    xs = jax.lax.stop_gradient(x)
    n = x.shape[-1]
    fut = jax.lax.cummax(xs, axis=xs.ndim - 1, reverse=True)
    rec = jnp.where(xs >= fut, jnp.arange(n), n - 1)
    idx = jax.lax.cummin(rec, axis=rec.ndim - 1, reverse=True)
    return jnp.take_along_axis(x, idx, axis=-1)


# --------------------------------------------------------------------- overshoot
@jax.jit
def overshoot(dz, target):
    """Overshoot as a fraction (0.05 = 5 %).

    ``max_t(s*dz) / |target| - 1`` for ``dz`` (..., T) and ``target`` (...).
    Negative when the response never reaches the target (no clipping at 0).
    Returns shape (...).
    """
    return jnp.max(_along(dz, target), axis=-1) - 1.0


@jax.jit
def soft_overshoot(dz, target, temperature=1e-3):
    """Smooth overshoot (fraction) via a log-sum-exp soft maximum over time.

    ``temperature * logsumexp((s*dz/|target| - 1) / temperature)``, i.e. the
    soft-max temperature is ``temperature*|target|`` in the units of ``dz``, so
    ``temperature`` is unit-free (a fraction of ``|target|``).
    Bounds: ``0 <= soft - overshoot <= temperature*log(T)``; exact as
    ``temperature -> 0``. For a smooth peak the excess is about
    ``temperature*log(number of samples within temperature of the peak)``.
    Differentiable in ``dz`` and ``target``. Returns shape (...).
    """
    return _logsumexp_max(_along(dz, target) - 1.0, temperature, axis=-1)


# ----------------------------------------------------------------- settling time
def _settle_index(dz, target, band):
    """Index of the first sample after the last band exit, and the settled flag."""
    dz = jnp.asarray(dz)
    target = jnp.asarray(target)[..., None]
    _, mag = _sign_mag(target)
    outside = ~(jnp.abs(dz - target) <= band * mag)  # NaN counts as outside
    n = outside.shape[-1]
    last = n - 1 - jnp.argmax(outside[..., ::-1], axis=-1)
    k = jnp.where(jnp.any(outside, axis=-1), last + 1, 0)
    return jnp.minimum(k, n - 1), ~outside[..., -1]


@jax.jit
def settling_time(t, dz, target, band=0.02):
    """Settling time in seconds, measured from ``t[0]`` (the step instant).

    ``t`` (T,) s (or broadcastable to ``dz``), ``dz`` (..., T), ``target`` (...).
    It is ``t[k] - t[0]`` with ``k`` the first sample after which
    ``|dz - target| <= band*|target|`` holds up to the end of the record
    (0 if it is inside throughout). Returns ``jnp.inf`` where the last sample is
    outside the band (not settled within the record). Shape (...).
    """
    t = jnp.asarray(t)
    k, settled = _settle_index(dz, target, band)
    tb = jnp.broadcast_to(t, k.shape + t.shape[-1:])
    t_k = jnp.take_along_axis(tb, k[..., None], axis=-1)[..., 0]
    return jnp.where(settled, t_k - tb[..., 0], jnp.inf)


@jax.jit
def soft_settling_time(t, dz, target, band=0.02, sharpness=100.0):
    """Smooth surrogate of :func:`settling_time` (s), usable as a penalty.

    With ``M_k = max_{j>=k} |dz_j - target| / (band*|target|)`` (the largest
    band violation from sample ``k`` on; ``M_k > 1`` means "not yet settled"),
    the exact settling time of a settled record is
    ``sum_k 1[M_k > 1] * (t[k+1] - t[k])``. This returns the same sum with the
    indicator replaced by ``sigmoid(sharpness*(M_k - 1))``: a soft "last
    exceedance time". It is continuous in ``dz``, differentiable almost
    everywhere, lies in ``[0, t[-1] - t[0]]``, and tends to the exact value as
    ``sharpness -> inf`` (``sharpness`` is per band width: 100 resolves 1 % of
    the band). Where the exact one is ``inf`` it saturates at the record length
    ``t[-1] - t[0]``. Non-finite samples count as outside the band.
    Shapes as in :func:`settling_time`; returns shape (...).
    """
    t = jnp.asarray(t)
    dz = jnp.asarray(dz)
    finite = jnp.isfinite(dz)
    err = _band_error(jnp.where(finite, dz, 0.0), target, band)
    err = jnp.where(finite, err, jnp.inf)
    future = _future_max(err)
    v = jax.nn.sigmoid(sharpness * (future - 1.0))
    return jnp.sum(v[..., :-1] * jnp.diff(t, axis=-1), axis=-1)


# --------------------------------------------------------------- steady state
@partial(jax.jit, static_argnames=("tail",))
def steady_state_error(dz, target, tail=0.1):
    """Signed steady-state error as a fraction of ``|target|``.

    ``(mean(dz over the last tail*T samples) - target) / |target|``, at least one
    sample. The sign is in axis coordinates (positive = above the target); multiply
    by ``sign(target)`` for "beyond the target along the step". ``tail`` is a
    static Python float. Shape (...).
    """
    dz = jnp.asarray(dz)
    target = jnp.asarray(target)
    n = max(1, int(round(float(tail) * dz.shape[-1])))
    _, mag = _sign_mag(target)
    return (jnp.mean(dz[..., -n:], axis=-1) - target) / mag


# ---------------------------------------------------------------------- torque
@jax.jit
def peak_torque_ratio(tau, limit):
    """Peak ``|tau| / limit`` over time and joints; > 1 means over the limit.

    ``tau`` (..., T, 4) arm torques N·m, ``limit`` () or (4,) N·m (positive).
    Returns shape (...).
    """
    return jnp.max(jnp.abs(jnp.asarray(tau)) / jnp.asarray(limit), axis=(-2, -1))


@jax.jit
def soft_peak_torque_ratio(tau, limit, temperature=1e-3):
    """Smooth :func:`peak_torque_ratio` (log-sum-exp over time and joints).

    ``temperature`` is in units of the ratio (a fraction of the limit).
    Bounds: ``0 <= soft - exact <= temperature*log(4*T)``, so it never
    under-reports a violation. Returns shape (...).
    """
    r = jnp.abs(jnp.asarray(tau)) / jnp.asarray(limit)
    return _logsumexp_max(r, temperature, axis=(-2, -1))


# ------------------------------------------------------------------ divergence
@partial(jax.jit, static_argnames=("ndim",))
def diverged(x, flag=None, bound=None, ndim=1):
    """True where a run diverged.

    Reduces over the last ``ndim`` axes of ``x`` (1 for ``dz`` (..., T), 2 for a
    trajectory (..., T, n)): True if any value is non-finite, or, when ``bound``
    is given, has ``|x| > bound``. ``flag`` (bool, broadcastable to the result,
    e.g. a simulator's own blow-up flag) is OR-ed in. Returns bool of shape
    ``x.shape[:-ndim]``.
    """
    x = jnp.asarray(x)
    bad = ~jnp.isfinite(x)
    if bound is not None:
        bad = bad | ~(jnp.abs(x) <= bound)
    if ndim:
        bad = jnp.any(bad, axis=tuple(range(-ndim, 0)))
    if flag is not None:
        bad = bad | jnp.asarray(flag, dtype=bool)
    return bad


# ------------------------------------------------------------------- step_info
class StepInfo(NamedTuple):
    """Step-response summary for one axis; every field has shape (...)."""

    overshoot: jax.Array  # fraction, max_t(s*dz)/|target| - 1
    settling_time: jax.Array  # s since t[0]; inf if not settled
    settled: jax.Array  # bool, inside the band at the end of the record
    steady_state_error: jax.Array  # signed fraction of |target|
    peak: jax.Array  # max_t(s*dz), m or rad (magnitude along the step)


@partial(jax.jit, static_argnames=("tail",))
def step_info(t, dz, target, band=0.02, tail=0.1):
    """All step metrics at once (like python-control's ``step_info``).

    ``t`` (T,) s, ``dz`` (..., T) m or rad, ``target`` (...) signed static
    deflection ``w/kp``, ``band`` settling band as a fraction of ``|target|``,
    ``tail`` the fraction of samples averaged for the steady-state error.
    Returns a :class:`StepInfo` (a pytree, so it passes through jit / vmap).
    """
    dz = jnp.asarray(dz)
    s, _ = _sign_mag(target)
    _, settled = _settle_index(dz, target, band)
    return StepInfo(
        overshoot=overshoot(dz, target),
        settling_time=settling_time(t, dz, target, band),
        settled=settled,
        steady_state_error=steady_state_error(dz, target, tail),
        peak=jnp.max(s[..., None] * dz, axis=-1),
    )
