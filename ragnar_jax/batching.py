"""Batching: input checks at the Python boundary and the lift from one batch layout to another.

Model cores act on one configuration (`kinematics`) or on a flat batch (`soa_model`, whose
structure-of-arrays layout is four (N,) arrays). Public functions take any leading batch
shape `(..., 4)`; the helpers here check such inputs, flatten them to (N, 4), call the core
and restore the leading shape.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(x) -> bool:
    """True for a value being traced by jit, vmap or grad: its numbers are not known yet."""
    return isinstance(x, jax.core.Tracer)


def as_batch(name: str, x, last: int):
    """Check that `x` is (..., last) numbers; finite too when it is a concrete value.

    Raises ValueError at the Python boundary instead of an error from inside JAX.
    """
    if is_traced(x):
        if x.ndim < 1 or x.shape[-1] != last:
            raise ValueError(f"{name}: expected shape (..., {last}), got {x.shape}")
        return x
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an array of shape (..., {last}), got {x!r}") from None
    if arr.ndim < 1 or arr.shape[-1] != last:
        raise ValueError(f"{name}: expected shape (..., {last}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr.reshape(-1, last)).all(axis=-1))[:3, 0].tolist()
        raise ValueError(f"{name}: expected finite values, got NaN or inf (flat rows {bad})")
    return x


def flat_batch(fn):
    """Run `fn(params, *arrays)` on inputs (..., k): broadcast them, flatten the batch to
    (N, k), call `fn` and give every output leaf the leading shape back."""

    def run(params, *arrays):
        arrays = jnp.broadcast_arrays(*[jnp.asarray(a) for a in arrays])
        lead = arrays[0].shape[:-1]
        out = fn(params, *[a.reshape((-1, a.shape[-1])) for a in arrays])
        return jax.tree_util.tree_map(lambda y: y.reshape(lead + y.shape[1:]), out)

    return run


def per_configuration(core):
    """Lift a one-configuration `core(params, *arrays)` to inputs with any leading shape."""
    return flat_batch(lambda params, *flat: jax.vmap(lambda *xs: core(params, *xs))(*flat))


def soa(x):
    """(N, 4) -> tuple of 4 (N,) arrays, the structure-of-arrays layout of `soa_model`."""
    return tuple(x[:, k] for k in range(4))


@jax.custom_jvp
def seed_tangents(tree, like):
    """`tree` itself. Under a jvp where `like` (or tree) has a tangent, every leaf of tree
    leaves with one (zeros where it had none): a scan started from it then finds its carry's
    tangents at the first pass, where a carry that starts without them makes JAX's scan jvp
    trace the body once more to find them, in every nested scan."""
    return tree


@seed_tangents.defjvp
def _seed_tangents_jvp(primals, tangents):
    return primals[0], tangents[0]
