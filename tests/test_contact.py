"""The compliant object (ragnar_jax.contact): no force above the surface or beside the object,
k * penetration (+ c * rate when pressing) in contact, never attractive, the moment from the tool
offset, gradients, and the two layouts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ragnar_jax import contact as ct

PICK = np.array([-0.13, -0.10, -0.45, 0.0])


@pytest.fixture(scope="module")
def tomato(params):
    return ct.object_at(params, PICK, squeeze=0.002)


def at_depth(depth, phi=0.0, dx=0.0):
    """Poses whose tool tip is `depth` m below the object's top (phi = 0: the tip is 0.1 m below p)."""
    depth = np.atleast_1d(depth)
    phi = np.broadcast_to(phi, depth.shape)
    z = PICK[2] + 0.002 - depth  # the pick pose is 2 mm in
    return np.stack([np.full_like(depth, PICK[0]) + dx, np.full_like(depth, PICK[1]),
                     z - 0.1 * (1.0 - np.cos(phi)), phi], -1)


def test_defaults_and_pick_squeeze(params, tomato):
    assert float(tomato.stiffness) == 1000.0 and float(tomato.damping) == 10.0
    w = ct.contact_wrench(params, tomato, PICK, np.zeros(4))
    assert float(w[2]) == pytest.approx(1000.0 * 0.002, rel=2e-3)  # 2 N holding the pick pose


def test_zero_above_the_surface(params, tomato):
    above = at_depth(-np.geomspace(1e-7, 0.05, 40))
    press = np.tile([0.0, 0.0, -0.5, 0.0], (40, 1))  # moving down fast, still above
    for rate in (np.zeros((40, 4)), press):
        np.testing.assert_array_equal(ct.contact_wrench(params, tomato, above, rate), 0.0)


def test_zero_beside_the_object(params, tomato):
    beside = at_depth(np.full(5, 0.003), dx=np.array([0.032, 0.05, 0.1, -0.04, -0.2]))
    np.testing.assert_array_equal(ct.contact_wrench(params, tomato, beside, np.zeros((5, 4))), 0.0)


def test_linear_regime(params, tomato):
    depth = np.linspace(0.001, 0.006, 11)
    f = np.asarray(ct.contact_wrench(params, tomato, at_depth(depth), np.zeros((11, 4))))
    np.testing.assert_allclose(f[:, 2], 1000.0 * depth, rtol=2e-3)
    np.testing.assert_array_equal(f[:, [0, 1, 3]], 0.0)  # phi = 0: no moment, no friction
    # pressing at 0.05 m/s adds c * rate
    rate = np.tile([0.0, 0.0, -0.05, 0.0], (11, 1))
    f = np.asarray(ct.contact_wrench(params, tomato, at_depth(depth), rate))
    np.testing.assert_allclose(f[:, 2], 1000.0 * depth + 10.0 * 0.05, rtol=2e-3)


def test_never_attractive(params, tomato):
    rng = np.random.default_rng(0)
    depth = rng.uniform(-0.01, 0.01, 500)
    poses = at_depth(depth, phi=rng.uniform(-0.3, 0.3, 500), dx=rng.uniform(-0.04, 0.04, 500))
    rates = rng.normal(0.0, 1.0, (500, 4))  # releasing as fast as 3 m/s
    f = np.asarray(ct.contact_wrench(params, tomato, poses, rates))
    assert np.all(f[:, 2] >= 0.0) and np.any(f[:, 2] > 0.0)
    # releasing: the spring's force alone (the damper does not pull)
    d = np.array([0.003])
    up = ct.contact_wrench(params, tomato, at_depth(d), [[0.0, 0.0, 2.0, 0.0]])
    assert float(up[0, 2]) == pytest.approx(3.0, rel=1e-3)


def test_moment_is_virtual_work(params, tomato):
    """The wrench is (d tip / d pose)^T [0, 0, F]: check Mphi against autodiff of the tip."""
    pose = at_depth(np.array([0.003]), phi=0.25)[0]
    w = np.asarray(ct.contact_wrench(params, tomato, pose, np.zeros(4)))
    jac = jax.jacfwd(lambda z: jnp.stack(ct.tool_tip(params, *z)[0]))(jnp.asarray(pose))
    np.testing.assert_allclose(w, jac.T @ np.array([0.0, 0.0, w[2]]), rtol=1e-12, atol=1e-15)
    assert w[3] == pytest.approx(0.1 * np.sin(0.25) * w[2], rel=1e-12)


def test_differentiable_and_layouts(params, tomato):
    pose = jnp.asarray(at_depth(np.array([0.002]))[0])
    rate = jnp.array([0.0, 0.0, -0.02, 0.1])
    fz = lambda c, z: ct.contact_wrench(params, c, z, rate)[2]  # noqa: E731
    dk, dz = jax.jit(jax.grad(fz, argnums=(0, 1)))(tomato, pose)
    assert float(dk.stiffness) == pytest.approx(0.002, rel=1e-3)  # dF/dk = penetration
    assert float(dz[2]) == pytest.approx(-1000.0, rel=1e-2)  # dF/dz = -k
    for leaf in jax.tree_util.tree_leaves((dk, dz)):
        assert np.all(np.isfinite(leaf))
    # at and above the surface the gradient is finite (zero) too
    g = jax.grad(fz, argnums=1)(tomato, jnp.asarray(at_depth(np.array([0.0]))[0]))
    assert np.all(np.isfinite(g))
    # the structure-of-arrays components give the same numbers as the (..., 4) layout
    poses = at_depth(np.linspace(-0.002, 0.004, 7), phi=0.1)
    rates = np.tile(np.asarray(rate), (7, 1))
    soa = ct.wrench_components(params, tomato, tuple(poses.T), tuple(rates.T))
    np.testing.assert_allclose(np.stack(soa, -1), ct.contact_wrench(params, tomato, poses, rates),
                               rtol=1e-14)


def test_bad_input(params, tomato):
    with pytest.raises(ValueError, match=r"contact.stiffness: expected a value >= 0"):
        ct.check_contact(tomato._replace(stiffness=-1.0))
    with pytest.raises(ValueError, match=r"contact.centre: expected finite numbers of shape \(2,\)"):
        ct.check_contact(tomato._replace(centre=[0.0]))
    with pytest.raises(ValueError, match="contact.smoothing: expected a value > 0"):
        ct.check_contact(tomato._replace(smoothing=0.0))
    with pytest.raises(ValueError, match="unknown fields"):
        ct.object_at(params, PICK, stifness=1.0)
    with pytest.raises(ValueError, match="pose: expected finite values"):
        ct.contact_wrench(params, tomato, [np.nan, 0, -0.4, 0], np.zeros(4))
