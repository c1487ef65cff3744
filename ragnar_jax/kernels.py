"""Structure-of-arrays kernels: the model laid out for the vector units.

Each function takes a batch of B configurations as separate component arrays, pose
`z = (x, y, z, phi)` with each entry (B,), and per-arm quantities as (4, B) arrays. All
algebra, the 4x4 Cholesky included, is written element by element, so under `jit` XLA
fuses it into a few loops over the batch: no batched small matmuls, no LAPACK calls, no
autodiff passes. `dynamics.lean_terms` and `simulate` are built on these; the autodiff
formulation in `dynamics` is the independent check.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .linalg4 import cholesky_solve_entries, solve4_entries
from .types import Array, RobotParams


class Arms(NamedTuple):
    """Per-arm constants as (4, 1) arrays (broadcast against (4, B))."""

    base: tuple  # a_i, 3 x (4, 1)
    u1: tuple  # Rz(alpha) Ry(beta) e_x, 3 x (4, 1)
    u2: tuple  # Rz(alpha) Ry(beta) e_y, 3 x (4, 1)
    crank: tuple  # h_i, 3 x (4, 1)
    offset: tuple  # r_i - a_i, 3 x (4, 1)
    branch: Array  # (4, 1)


def arms(params: RobotParams) -> Arms:
    g = params.geometry
    col = lambda v: jnp.asarray(v, dtype=jnp.result_type(float))[:, None]  # noqa: E731
    ca, sa = jnp.cos(g.alpha), jnp.sin(g.alpha)
    cb, sb = jnp.cos(g.beta), jnp.sin(g.beta)
    base = tuple(col(g.base[:, k]) for k in range(3))
    return Arms(
        base=base,
        u1=(col(ca * cb), col(sa * cb), col(-sb)),
        u2=(col(-sa), col(ca), col(jnp.zeros_like(ca))),
        crank=tuple(col(g.crank[:, k]) for k in range(3)),
        offset=tuple(col(g.attach[:, k] - g.base[:, k]) for k in range(3)),
        branch=col(g.branch),
    )


def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class Kinematics(NamedTuple):
    """One evaluation of the kinematics of a batch; arm quantities (4, B), others (B,)."""

    tan_half: Array  # tan(theta / 2): theta = 2 atan(tan_half)
    cos_t: Array
    sin_t: Array
    disc: Array  # IK discriminants
    rod: tuple  # u = C - B, 3 x (4, B)
    d_elbow: tuple  # dB/dtheta, 3 x (4, B)
    radial: tuple  # (B - a) / l_p, 3 x (4, B)
    crank_r: tuple  # Rx(phi) h, 3 x (4, B)
    crank_d: tuple  # Rx'(phi) h, 3 x (4, B)
    ja_phi: Array  # u . Rx'(phi) h  (4, B): the phi column of J_a (others are u)
    jb: Array  # u . dB/dtheta (4, B)
    cphi: Array
    sphi: Array


def kinematics(params: RobotParams, ar: Arms, z) -> Kinematics:
    """IK (MODEL.md section 3) and the Jacobian blocks for a batch z = (x, y, z, phi)."""
    g = params.geometry
    lp, ld = g.proximal_length, g.distal_length
    x, y, zz, phi = z
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    hr = (ar.crank[0] + 0 * phi, cphi * ar.crank[1] - sphi * ar.crank[2],
          sphi * ar.crank[1] + cphi * ar.crank[2])
    hd = (0 * hr[0], -hr[2], hr[1])
    d = (x + hr[0] + ar.offset[0], y + hr[1] + ar.offset[1], zz + hr[2] + ar.offset[2])
    i_ = -2.0 * lp * dot3(d, ar.u2)
    j_ = -2.0 * lp * dot3(d, ar.u1)
    k_ = dot3(d, d) + (lp * lp - ld * ld)
    disc = i_ * i_ + j_ * j_ - k_ * k_
    root = jnp.sqrt(jnp.maximum(disc, 0.0))
    den = k_ - j_
    t = (-i_ + ar.branch * root) / jnp.where(den == 0, 1e-300, den)
    tt = t * t
    inv = 1.0 / (1.0 + tt)
    cos_t = (1.0 - tt) * inv
    sin_t = 2.0 * t * inv
    radial = tuple(cos_t * a + sin_t * b for a, b in zip(ar.u1, ar.u2))
    d_elbow = tuple(lp * (cos_t * b - sin_t * a) for a, b in zip(ar.u1, ar.u2))
    rod = tuple(dk - lp * rk for dk, rk in zip(d, radial))
    return Kinematics(t, cos_t, sin_t, disc, rod, d_elbow, radial, hr, hd, dot3(rod, hd),
                      dot3(rod, d_elbow), cphi, sphi)


# symmetric 4x4 as its 10 upper entries, row-major
SYM = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


class Terms(NamedTuple):
    mass: dict  # {(i, j): (B,)} for i <= j
    coriolis: tuple  # 4 x (B,)
    gravity: tuple  # 4 x (B,)
    inv_jac: tuple  # J^-1 rows: 4 x (4, B), entry k is dtheta_i/dz_k for arms i
    theta_dot: Array  # (4, B)
    disc: Array  # (4, B)
    kin: Kinematics


def terms(params: RobotParams, ar: Arms, z, zd) -> Terms:
    """M, h, g (MODEL.md section 4) of a batch, lean closed form (see `dynamics`)."""
    geo, inr = params.geometry, params.inertia
    lp, grav = geo.proximal_length, inr.gravity
    md, mp = inr.distal_mass, inr.proximal_mass
    kin = kinematics(params, ar, z)
    phid = zd[3]
    inv_jb = 1.0 / kin.jb
    gm = (kin.rod[0] * inv_jb, kin.rod[1] * inv_jb, kin.rod[2] * inv_jb, kin.ja_phi * inv_jb)
    theta_dot = gm[0] * zd[0] + gm[1] * zd[1] + gm[2] * zd[2] + gm[3] * zd[3]
    phid2 = phid * phid
    hr, hd, db = kin.crank_r, kin.crank_d, kin.d_elbow
    ddb = tuple(-lp * r for r in kin.radial)
    c_bias = (0.0, -hr[1] * phid2, -hr[2] * phid2)
    rod_dot = (zd[0] - db[0] * theta_dot, zd[1] + hd[1] * phid - db[1] * theta_dot,
               zd[2] + hd[2] * phid - db[2] * theta_dot)
    thdd = (kin.rod[1] * c_bias[1] + kin.rod[2] * c_bias[2]
            - theta_dot * theta_dot * dot3(kin.rod, ddb) + dot3(rod_dot, rod_dot)) * inv_jb
    td2 = theta_dot * theta_dot
    acc = tuple(db[k] * thdd + ddb[k] * td2 + c_bias[k] for k in range(3))  # B_bias + C_bias

    i_arm = inr.proximal_inertia + mp * lp * lp / 4.0
    w = (db[0], db[1], db[2], dot3(db, hd))  # [I, hd]^T dB
    q = 0.25 * md
    gg = i_arm + q * lp * lp
    s = lambda a: jnp.sum(a, axis=0)  # noqa: E731  sum over arms
    mass = {}
    for i, j in SYM:
        entry = gg * gm[i] * gm[j] + q * (w[i] * gm[j] + gm[i] * w[j])
        if i < 3 and j < 3:
            base_ij = q * 4.0 if i == j else 0.0  # [I, hd]^T [I, hd] upper-left identity
        elif i < 3:
            base_ij = q * hd[i]
        else:
            base_ij = q * (hd[1] * hd[1] + hd[2] * hd[2])
        mass[(i, j)] = s(entry) + (base_ij if jnp.ndim(base_ij) == 0 else s(base_ij))
    acc_hd = acc[1] * hd[1] + acc[2] * hd[2]
    db_acc = dot3(db, acc)
    cor = [s(i_arm * gm[k] * thdd + q * (acc[k] if k < 3 else acc_hd) + q * gm[k] * db_acc)
           for k in range(4)]
    gcoef = 0.5 * grav * (mp + md) * db[2]
    gvec = [s(gm[k] * gcoef) for k in range(4)]
    gvec[2] = gvec[2] + 2.0 * md * grav  # 4 rods x 1/2 m_d g
    gvec[3] = gvec[3] + s(0.5 * md * grav * hd[2])

    # sub-platforms at p + Rx h_1 and p + Rx h_3, the effector at p + Rx e
    c, sn = kin.cphi, kin.sphi
    e = geo.tool
    tool_r = (e[1] * c - e[2] * sn, e[1] * sn + e[2] * c)  # (y, z) of Rx(phi) e
    bodies = [(inr.subplatform_mass[0], (hr[1][0], hr[2][0])),
              (inr.subplatform_mass[1], (hr[1][2], hr[2][2])),
              (inr.effector_mass, tool_r)]
    for m, (ry, rz) in bodies:
        vy, vz = -rz, ry  # d/dphi of Rx(phi) r
        mass[(0, 0)] = mass[(0, 0)] + m
        mass[(1, 1)] = mass[(1, 1)] + m
        mass[(2, 2)] = mass[(2, 2)] + m
        mass[(1, 3)] = mass[(1, 3)] + m * vy
        mass[(2, 3)] = mass[(2, 3)] + m * vz
        mass[(3, 3)] = mass[(3, 3)] + m * (vy * vy + vz * vz)
        ay, az = -ry * phid2, -rz * phid2
        cor[1] = cor[1] + m * ay
        cor[2] = cor[2] + m * az
        cor[3] = cor[3] + m * (ay * vy + az * vz)  # = 0 for a rigid rotation, kept for clarity
        gvec[2] = gvec[2] + m * grav
        gvec[3] = gvec[3] + m * grav * vz
    mass[(3, 3)] = mass[(3, 3)] + inr.effector_inertia
    return Terms(mass, tuple(cor), tuple(gvec), gm, theta_dot, kin.disc, kin)


def friction(params: RobotParams, theta_dot):
    """Joint friction (4, B) N m for joint rates (4, B) (zero with the default parameters)."""
    f = params.friction
    c, b = f.coulomb[:, None], f.viscous[:, None]
    return c * jnp.sign(theta_dot) * (1.0 - jnp.exp(-f.rate * jnp.abs(theta_dot))) + b * theta_dot


def acceleration(params: RobotParams, ar: Arms, z, zd, tau, wrench, with_friction=True):
    """z_ddot, 4 x (B,), and the smallest IK discriminant (B,).

    tau (4, B) arm torques N m; wrench 4 x (B,) or broadcastable.
    """
    tm = terms(params, ar, z, zd)
    if with_friction:
        tau = tau - friction(params, tm.theta_dot)
    force = [jnp.sum(tm.inv_jac[k] * tau, axis=0) + wrench[k] - tm.coriolis[k] - tm.gravity[k]
             for k in range(4)]
    acc, _ = cholesky_solve_entries(tm.mass, force)
    return tuple(acc), jnp.min(tm.disc, axis=0)


def mass_matrix(mass: dict):
    """Full (B, 4, 4) array from the upper entries."""
    rows = [[mass[(min(i, j), max(i, j))] for j in range(4)] for i in range(4)]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def joint_angles(kin: Kinematics):
    """theta (4, B) rad from a kinematics evaluation."""
    return 2.0 * jnp.arctan(kin.tan_half)


def fk_newton(params: RobotParams, ar: Arms, cos_t, sin_t, guess, iterations: int,
              step_m: float = 0.05, step_rad: float = 0.3):
    """Forward kinematics of a batch by damped Newton (see `kinematics.fk_core`).

    cos_t, sin_t (4, B) of the measured theta; guess 4 x (B,). Returns (pose 4 x (B,),
    residual (B,) m: max_i | |C_i - B_i| - l_d |).
    """
    g = params.geometry
    lp, ld = g.proximal_length, g.distal_length
    elbow = tuple(ar.base[k] + lp * (cos_t * ar.u1[k] + sin_t * ar.u2[k]) for k in range(3))
    const = tuple(ar.base[k] + ar.offset[k] - elbow[k] for k in range(3))  # C - B without p, hr

    def rods(z):
        c, s = jnp.cos(z[3]), jnp.sin(z[3])
        hr = (ar.crank[0], c * ar.crank[1] - s * ar.crank[2], s * ar.crank[1] + c * ar.crank[2])
        u = tuple(z[k] + hr[k] + const[k] for k in range(3))
        return u, hr

    def newton(z, _):
        u, hr = rods(z)
        res = dot3(u, u) - ld * ld
        ja_phi = u[2] * hr[1] - u[1] * hr[2]  # u . Rx'(phi) h
        rows = [u[0], u[1], u[2], ja_phi]
        entries = [[2.0 * rows[k][i] for k in range(4)] for i in range(4)]
        dz, det = solve4_entries(entries, [res[i] for i in range(4)])
        ok = jnp.isfinite(det) & (jnp.abs(det) > 1e-300)
        for k in range(4):
            ok = ok & jnp.isfinite(dz[k])
        dz = [jnp.where(ok, d, 0.0) for d in dz]
        # gradient-safe step bound: no tiny floors (their derivatives overflow to NaN)
        norm_p = jnp.sqrt(jnp.maximum(dz[0] * dz[0] + dz[1] * dz[1] + dz[2] * dz[2], 1e-30))
        scale = jnp.minimum(step_m / jnp.maximum(norm_p, step_m),
                            step_rad / jnp.maximum(jnp.abs(dz[3]), step_rad))
        return tuple(z[k] - scale * dz[k] for k in range(4)), None

    z, _ = jax.lax.scan(newton, tuple(guess), None, length=iterations)
    u, _ = rods(z)
    err = jnp.abs(jnp.sqrt(dot3(u, u)) - ld)
    residual = jnp.max(err, axis=0)
    finite = jnp.isfinite(z[0]) & jnp.isfinite(z[1]) & jnp.isfinite(z[2]) & jnp.isfinite(z[3])
    return z, jnp.where(finite, residual, jnp.inf)
