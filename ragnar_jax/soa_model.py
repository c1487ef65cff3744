"""Structure-of-arrays soa_model: the model laid out for the vector units.

A batch of B configurations is a set of (B,) arrays: the pose `z = (x, y, z, phi)` is four
of them, and per-arm quantities are Python lists over the four arms (`q[i]` is arm i), each
entry (B,); 3-vectors are 3-tuples. Everything, the 4x4 Cholesky included, is written out
element by element, so under `jit` XLA turns it into a few fused vector loops over the batch:
no batched small matmuls, no LAPACK calls, no autodiff passes, and no reductions over a
small axis (which XLA would materialise). `dynamics` and `simulate` are built on these; the
autodiff formulation in `dynamics` is the independent check.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .unrolled4x4 import cholesky_solve_entries, solve4_entries
from .types import Array, RobotParams

ARMS = range(4)


class Arms(NamedTuple):
    """Per-arm constants, lists over the arms of 3-tuples of scalars (0-d arrays)."""

    base: list  # a_i
    u1: list  # Rz(alpha) Ry(beta) e_x
    u2: list  # Rz(alpha) Ry(beta) e_y (its z component is 0)
    crank: list  # h_i
    offset: list  # r_i - a_i
    branch: list  # s_i, scalars


def arms(params: RobotParams) -> Arms:
    g = params.geometry
    dtype = jnp.asarray(g.proximal_length).dtype  # float64, or float32 for fast sweeps
    f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    ca, sa = cos_sin(params, f(g.alpha))
    cb, sb = cos_sin(params, f(g.beta))
    base, crank, attach = f(g.base), f(g.crank), f(g.attach)
    vec = lambda m, i: (m[i, 0], m[i, 1], m[i, 2])  # noqa: E731
    return Arms(
        base=[vec(base, i) for i in ARMS],
        u1=[(ca[i] * cb[i], sa[i] * cb[i], -sb[i]) for i in ARMS],
        u2=[(-sa[i], ca[i], 0.0) for i in ARMS],
        crank=[vec(crank, i) for i in ARMS],
        offset=[vec(attach - base, i) for i in ARMS],
        branch=[f(g.branch)[i] for i in ARMS],
    )


def cos_sin(params: RobotParams, angle):
    """(cos, sin) of an angle array, computed once: on the CPU inside a `lax.cond` with equal
    branches, since XLA would otherwise recompute both in every fused consumer. The predicate
    `l_d == l_d` is traced under jit (not folded away) and needs no reduction over the batch."""
    key = jnp.asarray(params.geometry.distal_length)
    both = lambda a: (jnp.cos(a), jnp.sin(a))  # noqa: E731
    once = lambda a: jax.lax.cond(key == key, both, both, a)  # noqa: E731
    # a GPU computes a sine cheaply, and its conditionals read the predicate back to the host
    return jax.lax.platform_dependent(angle, cpu=once, default=both)


def dot3(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def arm_sum(q):
    return (q[0] + q[1]) + (q[2] + q[3])


def arm_min(q):
    return jnp.minimum(jnp.minimum(q[0], q[1]), jnp.minimum(q[2], q[3]))


class Kinematics(NamedTuple):
    """One evaluation of the kinematics of a batch. Per-arm fields are lists over the arms;
    3-vector fields are (x, y, z) tuples of such lists, so `rod[k][i]` is component k of
    arm i's rod."""

    tan_half: list  # tan(theta_i / 2): theta = 2 atan(tan_half)
    cos_t: list
    sin_t: list
    disc: list  # IK discriminants
    rod: tuple  # u = C - B
    d_elbow: tuple  # dB/dtheta
    radial: tuple  # (B - a) / l_p
    crank_r: tuple  # Rx(phi) h
    crank_d: tuple  # Rx'(phi) h
    ja_phi: list  # u . Rx'(phi) h: the phi column of J_a (the others are u)
    jb: list  # u . dB/dtheta
    cphi: Array
    sphi: Array


def _per_component(per_arm):
    """[arm][k] -> (k)[arm]."""
    return tuple([per_arm[i][k] for i in ARMS] for k in range(3))


def kinematics(params: RobotParams, ar: Arms, z) -> Kinematics:
    """IK (docs/model.md#kinematics) and the Jacobian blocks for a batch z = (x, y, z, phi)."""
    g = params.geometry
    lp, ld = g.proximal_length, g.distal_length
    x, y, zz, phi = z[0], z[1], z[2], z[3]
    cphi, sphi = cos_sin(params, phi)
    tiny = jnp.finfo(jnp.result_type(x)).tiny
    out = {k: [] for k in ("t", "c", "s", "disc", "rod", "db", "rad", "hr", "hd", "japhi", "jb")}
    for i in ARMS:
        h, off, u1, u2 = ar.crank[i], ar.offset[i], ar.u1[i], ar.u2[i]
        hr = (h[0] + 0.0 * phi, cphi * h[1] - sphi * h[2], sphi * h[1] + cphi * h[2])
        hd = (0.0 * phi, -hr[2], hr[1])
        d = (x + hr[0] + off[0], y + hr[1] + off[1], zz + hr[2] + off[2])
        t, ct, st, disc, _ = arm_ik(d, u1, u2, lp, ld, ar.branch[i], tiny)
        rad = tuple(ct * a + st * b for a, b in zip(u1, u2))
        db = tuple(lp * (ct * b - st * a) for a, b in zip(u1, u2))
        rod = tuple(dk - lp * rk for dk, rk in zip(d, rad))
        for key, val in (("t", t), ("c", ct), ("s", st), ("disc", disc), ("rod", rod),
                         ("db", db), ("rad", rad), ("hr", hr), ("hd", hd),
                         ("japhi", rod[1] * hd[1] + rod[2] * hd[2]), ("jb", dot3(rod, db))):
            out[key].append(val)
    return Kinematics(out["t"], out["c"], out["s"], out["disc"], _per_component(out["rod"]),
                      _per_component(out["db"]), _per_component(out["rad"]),
                      _per_component(out["hr"]), _per_component(out["hd"]), out["japhi"],
                      out["jb"], cphi, sphi)


def arm_ik(d, u1, u2, lp, ld, branch, tiny):
    """Closed-form IK of one arm (docs/model.md#kinematics), elementwise over any array shape.

    d = C - a, and the arm's axes u1, u2 (u2's z is 0), as (x, y, z) components; lp, ld the
    link lengths, branch s_i, tiny the smallest normal number of the dtype. Returns
    (tan(theta / 2), cos theta, sin theta, discriminant D, (I, J, K)). Where D < 0 (out of
    reach) the root counts as 0, so theta stays finite.
    """
    i_ = -2.0 * lp * (d[0] * u2[0] + d[1] * u2[1])
    j_ = -2.0 * lp * dot3(d, u1)
    k_ = dot3(d, d) + (lp * lp - ld * ld)
    disc = i_ * i_ + j_ * j_ - k_ * k_
    den = k_ - j_
    t = (-i_ + branch * jnp.sqrt(jnp.maximum(disc, 0.0))) / jnp.where(den == 0, tiny, den)
    tt = t * t
    inv = 1.0 / (1.0 + tt)
    return t, (1.0 - tt) * inv, 2.0 * t * inv, disc, (i_, j_, k_)


# symmetric 4x4 as its 10 upper entries, row-major
SYM = [(0, 0), (0, 1), (0, 2), (0, 3), (1, 1), (1, 2), (1, 3), (2, 2), (2, 3), (3, 3)]


class Terms(NamedTuple):
    mass: dict  # {(i, j): (B,)} for i <= j
    coriolis: tuple  # 4 x (B,)
    gravity: tuple  # 4 x (B,)
    inv_jac: tuple  # J^-1 = dtheta/dz: inv_jac[k][i] = dtheta_i / dz_k
    theta_dot: list  # per arm, rad/s
    disc: list  # per arm
    kin: Kinematics


def terms(params: RobotParams, ar: Arms, z, zd) -> Terms:
    """M, h, g (docs/model.md#dynamics) of a batch, lean closed form (see `dynamics`)."""
    geo, inr = params.geometry, params.inertia
    lp = geo.proximal_length
    md, mp = inr.distal_mass, inr.proximal_mass
    # one barrier per layer: the shared kinematics (and below, each arm's accelerations) are
    # meant to be computed once, not fused into every consumer (for the sines see `cos_sin`)
    kin = jax.lax.optimization_barrier(kinematics(params, ar, z))
    phid = zd[3]
    phid2 = phid * phid
    i_arm = inr.proximal_inertia + mp * lp * lp / 4.0
    q = 0.25 * md
    gg = i_arm + q * lp * lp
    mass = {key: 0.0 for key in SYM}
    cor = [0.0] * 4
    gms, tds = [], []
    for i in ARMS:
        rod = tuple(kin.rod[k][i] for k in range(3))
        db = tuple(kin.d_elbow[k][i] for k in range(3))
        hr = tuple(kin.crank_r[k][i] for k in range(3))
        hd = tuple(kin.crank_d[k][i] for k in range(3))
        ddb = tuple(-lp * kin.radial[k][i] for k in range(3))
        inv_jb = 1.0 / kin.jb[i]
        gm = (rod[0] * inv_jb, rod[1] * inv_jb, rod[2] * inv_jb, kin.ja_phi[i] * inv_jb)
        td = gm[0] * zd[0] + gm[1] * zd[1] + gm[2] * zd[2] + gm[3] * zd[3]
        # accelerations at z_ddot = 0, closed form from d^2/dt^2 g_i = 0
        c_bias = (0.0, -hr[1] * phid2, -hr[2] * phid2)  # Rx''(phi) h phi_dot^2
        rod_dot = (zd[0] - db[0] * td, zd[1] + hd[1] * phid - db[1] * td,
                   zd[2] + hd[2] * phid - db[2] * td)
        td2 = td * td
        thdd = (rod[1] * c_bias[1] + rod[2] * c_bias[2] - td2 * dot3(rod, ddb)
                + dot3(rod_dot, rod_dot)) * inv_jb
        acc = tuple(db[k] * thdd + ddb[k] * td2 + c_bias[k] for k in range(3))  # B + C bias
        gm, thdd, acc = jax.lax.optimization_barrier((gm, thdd, acc))
        w = (db[0], db[1], db[2], db[1] * hd[1] + db[2] * hd[2])  # [I, hd]^T dB
        # proximal link (1/2 I_arm theta_dot^2) and distal rod (point mass at (B + C)/2)
        for a, b in SYM:
            entry = gg * gm[a] * gm[b] + q * (w[a] * gm[b] + gm[a] * w[b])
            if b < 3:
                entry = entry + (q if a == b else 0.0)  # [I, hd]^T [I, hd]: identity block
            elif a < 3:
                entry = entry + q * hd[a]
            else:
                entry = entry + q * (hd[1] * hd[1] + hd[2] * hd[2])
            mass[(a, b)] = mass[(a, b)] + entry
        acc_hd = acc[1] * hd[1] + acc[2] * hd[2]
        db_acc = dot3(db, acc)
        for k in range(4):
            cor[k] = cor[k] + (i_arm * thdd + q * db_acc) * gm[k] + q * (acc[k] if k < 3 else acc_hd)
        gms.append(gm)
        tds.append(td)

    # sub-platforms at p + Rx h_1 and p + Rx h_3, the effector at p + Rx e
    c, sn = kin.cphi, kin.sphi
    e = geo.tool
    tool_r = (e[1] * c - e[2] * sn, e[1] * sn + e[2] * c)  # (y, z) of Rx(phi) e
    bodies = [(inr.subplatform_mass[0], (kin.crank_r[1][0], kin.crank_r[2][0])),
              (inr.subplatform_mass[1], (kin.crank_r[1][2], kin.crank_r[2][2])),
              (inr.effector_mass, tool_r)]
    for m, (ry, rz) in bodies:
        vy, vz = -rz, ry  # d/dphi of Rx(phi) r
        for k in range(3):
            mass[(k, k)] = mass[(k, k)] + m
        mass[(1, 3)] = mass[(1, 3)] + m * vy
        mass[(2, 3)] = mass[(2, 3)] + m * vz
        mass[(3, 3)] = mass[(3, 3)] + m * (vy * vy + vz * vz)
        ay, az = -ry * phid2, -rz * phid2
        cor[1] = cor[1] + m * ay
        cor[2] = cor[2] + m * az
        cor[3] = cor[3] + m * (ay * vy + az * vz)  # zero for a rigid rotation, kept for clarity
    mass[(3, 3)] = mass[(3, 3)] + inr.effector_inertia
    inv_jac = tuple([gms[i][k] for i in ARMS] for k in range(4))
    return Terms(mass, tuple(cor), gravity(params, kin, gms), inv_jac, tds, kin.disc, kin)


def gravity(params: RobotParams, kin: Kinematics, inv_jac_rows=None) -> tuple:
    """g_z (4 x (B,)) at the pose of `kin`: R^T dV/dq_x (docs/model.md#dynamics).

    inv_jac_rows: per arm the row dtheta_i/dz (as `terms` has them); computed from `kin` if None.
    """
    geo, inr = params.geometry, params.inertia
    grav, md = inr.gravity, inr.distal_mass
    gcoef = 0.5 * grav * (inr.proximal_mass + md)
    gvec = [0.0] * 4
    for i in ARMS:
        if inv_jac_rows is None:
            inv_jb = 1.0 / kin.jb[i]
            gm = (kin.rod[0][i] * inv_jb, kin.rod[1][i] * inv_jb, kin.rod[2][i] * inv_jb,
                  kin.ja_phi[i] * inv_jb)
        else:
            gm = inv_jac_rows[i]
        gz = gcoef * kin.d_elbow[2][i]
        for k in range(4):
            gvec[k] = gvec[k] + gz * gm[k]
        gvec[3] = gvec[3] + 0.5 * md * grav * kin.crank_d[2][i]
    gvec[2] = gvec[2] + 2.0 * md * grav  # 4 rods x 1/2 m_d g
    e = geo.tool
    # d/dphi of the height of each body's centre: the y of Rx(phi) r
    tool_y = e[1] * kin.cphi - e[2] * kin.sphi
    for m, vz in ((inr.subplatform_mass[0], kin.crank_r[1][0]),
                  (inr.subplatform_mass[1], kin.crank_r[1][2]), (inr.effector_mass, tool_y)):
        gvec[2] = gvec[2] + m * grav
        gvec[3] = gvec[3] + m * grav * vz
    return tuple(gvec)


def friction(params: RobotParams, theta_dot):
    """Joint friction per arm (N m) for joint rates `theta_dot[i]` (zero by default)."""
    f = params.friction
    return [f.coulomb[i] * jnp.sign(w) * (1.0 - jnp.exp(-f.rate * jnp.abs(w)))
            + f.viscous[i] * w for i, w in zip(ARMS, theta_dot)]


def friction_slope(params: RobotParams, theta_dot):
    """d friction / d theta_dot per arm (N m s/rad) at the joint rates `theta_dot[i]`."""
    f = params.friction
    return [f.coulomb[i] * f.rate * jnp.exp(-f.rate * jnp.abs(w)) + f.viscous[i]
            for i, w in zip(ARMS, theta_dot)]


def acceleration(params: RobotParams, ar: Arms, z, zd, tau, wrench, with_friction=True):
    """z_ddot, 4 x (B,), and the smallest IK discriminant (B,).

    tau: arm torques N m, tau[i] (B,) per arm; wrench: 4 entries (B,) or scalars.
    """
    tm = terms(params, ar, z, zd)
    tau = [tau[i] for i in ARMS]
    if with_friction:
        fr = friction(params, tm.theta_dot)
        tau = [t - f for t, f in zip(tau, fr)]
    force = [arm_sum([tm.inv_jac[k][i] * tau[i] for i in ARMS]) + wrench[k]
             - tm.coriolis[k] - tm.gravity[k] for k in range(4)]
    acc, _ = cholesky_solve_entries(tm.mass, force)
    return tuple(acc), arm_min(tm.disc)


def stack_rows(rows):
    """Stack 4 (B,) rows into (4, B), each row computed once in its own vector loop.

    Built by in-place updates: from `jnp.stack`, XLA fuses the rows' whole expressions into
    one concatenation whose per-element row select keeps the loop from vectorising.
    """
    rows = [jnp.asarray(r) for r in rows]
    out = jnp.zeros((len(rows),) + rows[0].shape, rows[0].dtype)
    for i, r in enumerate(rows):
        out = jax.lax.dynamic_update_index_in_dim(out, r, i, 0)
    return out


def mass_matrix(mass: dict):
    """Full (B, 4, 4) array from the upper entries."""
    full = lambda v: jnp.asarray(v)  # noqa: E731
    rows = [[full(mass[(min(i, j), max(i, j))]) for j in range(4)] for i in range(4)]
    rows = [jnp.broadcast_arrays(*r) for r in rows]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def joint_torques(kin: Kinematics, force):
    """tau = J^T f = J_b J_a^-T f for a task-space force f (4 entries, each (B,)): 4 x (B,)."""
    rows = [kin.rod[0], kin.rod[1], kin.rod[2], kin.ja_phi]  # J_a[i] = (rod_i, ja_phi_i)
    y, _ = solve4_entries([[rows[r][c] for c in range(4)] for r in range(4)], force)  # J_a^T y = f
    return tuple(kin.jb[i] * y[i] for i in range(4))


def joint_angles(kin: Kinematics):
    """theta (4, B) rad from a kinematics evaluation."""
    return stack_rows([2.0 * jnp.arctan(t) for t in kin.tan_half])


def fk_newton(params: RobotParams, ar: Arms, cos_t, sin_t, guess, iterations: int,
              step_m: float = 0.05, step_rad: float = 0.3):
    """Forward kinematics of a batch by damped Newton, z <- z - s (2 J_a)^-1 g.

    The step is scaled down so it moves the platform at most `step_m` and phi at most
    `step_rad`: far from the solution it follows the Newton direction without overshooting,
    near it the full quadratic step is taken.

    cos_t[i], sin_t[i] (B,) of the measured theta; guess 4 x (B,). Returns (pose 4 x (B,),
    residual (B,) m: max_i | |C_i - B_i| - l_d |).
    """
    g = params.geometry
    lp, ld = g.proximal_length, g.distal_length
    # C_i - B_i = p + Rx(phi) h_i + const_i
    const = [tuple(ar.offset[i][k] - lp * (cos_t[i] * ar.u1[i][k] + sin_t[i] * ar.u2[i][k])
                   for k in range(3)) for i in ARMS]

    def rods(z):
        c, s = cos_sin(params, z[3])
        out = []
        for i in ARMS:
            h = ar.crank[i]
            hr = (h[0], c * h[1] - s * h[2], s * h[1] + c * h[2])
            out.append((tuple(z[k] + hr[k] + const[i][k] for k in range(3)), hr))
        return out

    def newton(z, _):
        res, entries = [], []
        for u, hr in rods(z):
            res.append(dot3(u, u) - ld * ld)
            entries.append([2.0 * u[0], 2.0 * u[1], 2.0 * u[2], 2.0 * (u[2] * hr[1] - u[1] * hr[2])])
        dz, det = solve4_entries(entries, res)
        ok = jnp.isfinite(det) & (det != 0)
        for k in range(4):
            ok = ok & jnp.isfinite(dz[k])
        dz = [jnp.where(ok, d, 0.0) for d in dz]
        # gradient-safe step bound: no tiny floors (their derivatives overflow to NaN)
        norm_p = jnp.sqrt(jnp.maximum(dz[0] * dz[0] + dz[1] * dz[1] + dz[2] * dz[2], 1e-30))
        scale = jnp.minimum(step_m / jnp.maximum(norm_p, step_m),
                            step_rad / jnp.maximum(jnp.abs(dz[3]), step_rad))
        return tuple(z[k] - scale * dz[k] for k in range(4)), None

    z, _ = jax.lax.scan(newton, tuple(guess[k] for k in range(4)), None, length=iterations)
    residual = None
    for u, _ in rods(z):
        err = jnp.abs(jnp.sqrt(dot3(u, u)) - ld)
        residual = err if residual is None else jnp.maximum(residual, err)
    finite = jnp.isfinite(z[0]) & jnp.isfinite(z[1]) & jnp.isfinite(z[2]) & jnp.isfinite(z[3])
    return z, jnp.where(finite, residual, jnp.inf)
