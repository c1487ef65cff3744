"""design.tune: the gradient-based gain design."""

import numpy as np

from design.spec import TuneSpec, closed_form_zeta
from design.tune import heldout_set, sample_poses, tune
from ragnar_jax.dynamics import dynamics_terms

HOME = np.array([0.0, 0.0, -0.45, 0.0])

# a small spec that CI can afford: 2 poses x 2 delays x 2 axes, 0.6 s
SMALL = dict(poses=2, heldout_poses=2, delays_s=(0.0, 0.004), axes=(0, 3), horizon_s=0.6,
             steps=3, kp_init=(12.0, 8.0, 4.0, 0.05))


def test_tiny_spec_finds_the_closed_form_zeta(params):
    """One pose (home), no delay, the x axis (coupled to z by M_xz / sqrt(M_xx M_zz) = 0.006
    only): the tuned zeta must be the second-order answer for the target overshoot, using
    the apparent mass of the model (the `scheduled` law, kv = 2 zeta sqrt(kp M_xx(z_hat)),
    makes zeta the true damping ratio there; `modal` gives the same zeta to 3e-5 but takes
    twice as long)."""
    mass, _, _ = dynamics_terms(params, HOME, np.zeros(4))
    m_x = float(np.asarray(mass)[0, 0])
    target = 0.08
    spec = TuneSpec(damping_law="scheduled", poses=1, heldout_poses=1,
                    box_lower=tuple(HOME - 1e-9), box_upper=tuple(HOME + 1e-9),
                    serial_margin=0.0, parallel_margin=0.0,
                    delays_s=(0.0,), axes=(0,), wrench=(0.02, 0.2, 0.2, 0.01),
                    target_overshoot=(target,) * 4,
                    kp_init=(48.0, 8.0, 4.0, 0.25), kp_max=(60.0, 60.0, 60.0, 1.0),
                    kp_free=(False,) * 4, horizon_s=0.66, dt=1e-4, control_period_s=1e-4,
                    zeta_init=(0.5,) * 4, steps=30, learning_rate=0.3, patience=30,
                    temperature=1e-3, precision="float64")
    res = tune(params, spec, progress=False)
    zeta = float(res.gains.zeta[0])
    assert abs(zeta - closed_form_zeta(target)) <= 1e-3, (zeta, closed_form_zeta(target), m_x)
    assert abs(res.train_metrics["overshoot"][0] - target) < 5e-4


def test_same_seed_same_gains_and_heldout_is_new(params):
    from design.tune import loss_and_gradient

    spec = TuneSpec(**SMALL)
    before = loss_and_gradient._cache_size()
    a = tune(params, spec, progress=False)
    compiled = loss_and_gradient._cache_size()
    b = tune(params, spec, progress=False)
    assert compiled - before <= 1 and loss_and_gradient._cache_size() == compiled  # compiled once
    np.testing.assert_array_equal(a.gains.kp, b.gains.kp)
    np.testing.assert_array_equal(a.gains.zeta, b.gains.zeta)
    train = sample_poses(params, spec, spec.poses, seed=spec.seed)
    held = heldout_set(params, spec, train)
    d = np.linalg.norm(held.poses[:, None] - train[None], axis=-1)
    assert d.min() > 1e-3
    assert set(np.round(held.delay, 6)) == {0.0, 0.002, 0.004}  # the delays and midpoints
    assert len(a.history) >= 1 and np.isfinite(a.history[0]["loss"])
