"""Batched inverse kinematics of the hand's fingertips: multi-seed Levenberg-Marquardt in one jit.

``solve(hand, fingertip_targets [B, 5, 3], key, ...)`` finds joint angles ``q [B, 21]`` within the limits that put
the selected fingertips on their targets (metres, in the same frame as ``hand.fk(q).fingertips``).

Why it is fast. With the wrist held (its angle given by ``wrist_target``, default 0, which is how grasp search
uses it: the wrist pose comes from the approach direction), every finger is an independent 4-joint chain whose
base frame is known. So the 21-DOF problem splits into 5 independent 4-DOF position problems: targets are
moved into each finger's D-H frame 0 once, and all ``B x 5 x num_seeds`` little problems run as ONE elementwise
LM iteration (structure of arrays: every quantity is a ``[B, 5, S]`` array, no matmuls). Each iteration does
the finger's FK and analytic geometric Jacobian (``z_{i-1} x (p - o_{i-1})``), forms the 4x4 normal equations
and solves them with an unrolled Cholesky factorization, then evaluates the trial point. XLA fuses this into a
few kernels per iteration, so the cost is a few hundred flops per (target, finger, seed, iteration).
``free_wrist=True`` solves the coupled 21-DOF problem instead (wrist shared by all fingers): the normal matrix is
block-arrow shaped (five 4x4 finger blocks coupled only through the wrist column), solved exactly by the Schur
complement on the wrist with the same unrolled 4x4 Cholesky factors; there a seed is a whole hand.

Algorithm (per problem): Levenberg-Marquardt with Marquardt scaling,
``(J^T J + lam (diag(J^T J) + eps)) dq = -J^T r``; the step is projected onto the joint box (clip) so every
iterate and the returned q are within ``[lower, upper]``; a step is accepted only if it lowers the squared
error (then ``lam /= 3``), otherwise ``lam *= 4`` (adaptive damping). Seeds are a scrambled Halton sequence in the
joint box (radical inverses in bases 2, 3, 5, 7, ..., randomly shifted modulo 1 by ``key``: a Cranley-Patterson
rotation shared by the whole batch). Per (target, finger) the best seed is kept. A (target, finger) whose best
error is below ``tol / 10`` is frozen (no further updates), and the loop ends when all are frozen or after
``max_iters`` iterations; so solving a batch gives the same answer as solving each target alone (with the same
key). Unreachable targets end at the closest pose found, with ``success=False``; the iteration never divides by
zero (the damping keeps the system positive definite), so no NaN comes out of finite targets.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.kinematics.dh import _compose, _entries_from_matrix, _link_entries
from jaxhand.kinematics.hand import HandModel

__all__ = ["IKResult", "solve", "halton", "default_num_seeds"]

default_num_seeds = 8
_PRIMES = (2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53, 59, 61, 67, 71, 73, 79, 83, 89, 97)


def halton(n: int, dim: int, start: int = 1) -> np.ndarray:
    """First ``n`` points of the ``dim``-dimensional Halton sequence (index ``start`` on; 0 would be the origin).

    Returns:
      ``[n, dim]`` float64 NumPy array in ``[0, 1)``; coordinate j is the radical inverse of the index in the
      j-th prime base.
    Raises:
      ValueError: ``dim`` above 25 or non-positive sizes.
    """
    if n < 1 or dim < 1 or dim > len(_PRIMES):
        raise ValueError(f"halton needs n >= 1 and 1 <= dim <= {len(_PRIMES)}, got n={n}, dim={dim}")
    out = np.zeros((n, dim))
    for j in range(dim):
        b = _PRIMES[j]
        for i in range(n):
            k, f, x = i + start, 1.0, 0.0
            while k > 0:
                f /= b
                x += f * (k % b)
                k //= b
            out[i, j] = x
    return out


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class IKResult:
    """IK output.

    q:            ``[B, 21]`` float32 joint angles (radians), always within ``[hand.lower, hand.upper]``.
    error:        ``[B]`` largest distance (metres) between a selected fingertip and its target.
    success:      ``[B]`` bool, ``error < tol``.
    iterations:   ``[B]`` int32 LM iterations until every selected finger of that target converged (or max).
    finger_error: ``[B, 5]`` per-finger distance (0 for fingers not selected).
    direction_error: ``[B, 5]`` angle (radians) between each fingertip's x axis (pointing direction) and the
                  requested ``tip_directions`` (0 when none were given or for unselected fingers).
    """
    q: jax.Array
    error: jax.Array
    success: jax.Array
    iterations: jax.Array
    finger_error: jax.Array
    direction_error: jax.Array


# ------------------------------------------------------------------------------------------------------------
# Small dense linear algebra on tuples of arrays (unrolled, elementwise).
def _chol_solve(A, b, n):
    """Solve A x = b for SPD A given as dict {(i, j): array} (i >= j), b list of n arrays."""
    L = {}
    for j in range(n):
        s = A[(j, j)]
        for k in range(j):
            s = s - L[(j, k)] * L[(j, k)]
        L[(j, j)] = jnp.sqrt(jnp.maximum(s, 1e-30))
        inv = 1.0 / L[(j, j)]
        for i in range(j + 1, n):
            s = A[(i, j)]
            for k in range(j):
                s = s - L[(i, k)] * L[(j, k)]
            L[(i, j)] = s * inv
    y = []
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[(i, k)] * y[k]
        y.append(s / L[(i, i)])
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[(k, i)] * x[k]
        x[i] = s / L[(i, i)]
    return x


# ------------------------------------------------------------------------------------------------------------
# Finger FK + Jacobian in the finger's own D-H frame 0 (structure of arrays).
def _finger_params(hand: HandModel):
    F = hand.fingers
    return dict(d=F.d, a=F.a, alpha=F.alpha, offset=F.offset, tool=F.tool, convention=F.convention,
                joint_types=F.joint_types)


def _finger_local(qs, P, bshape):
    """qs: list of 4 arrays [..., 5, S]; params broadcast as [5, 1]. Returns tip (3 arrays), J columns."""
    conv, jt = P["convention"], P["joint_types"]

    def prm(name, i):
        return P[name][:, i][:, None]

    frames = [None]
    cur = None
    for i in range(4):
        qi = qs[i]
        if jt[i] == "revolute":
            th, d = qi + prm("offset", i), prm("d", i) + 0.0 * qi
        else:
            th, d = prm("offset", i) + 0.0 * qi, prm("d", i) + qi
        A = _link_entries(th, d, prm("a", i), prm("alpha", i), conv)
        cur = A if cur is None else _compose(cur, A)
        frames.append(cur)
    tool = tuple(e[:, None] for e in _entries_from_matrix(P["tool"]))
    tip = _compose(cur, tool)
    p = (tip[3], tip[7], tip[11])
    xa = (tip[0], tip[4], tip[8])
    cols, xcols = [], []
    for i in range(4):
        F = frames[i] if conv == "standard" else frames[i + 1]
        if F is None:      # D-H frame 0 is the identity here
            z, o = (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)
        else:
            z, o = (F[2], F[6], F[10]), (F[3], F[7], F[11])
        if jt[i] == "revolute":
            v = (p[0] - o[0], p[1] - o[1], p[2] - o[2])
            c = (z[1] * v[2] - z[2] * v[1], z[2] * v[0] - z[0] * v[2], z[0] * v[1] - z[1] * v[0])
            xc = (z[1] * xa[2] - z[2] * xa[1], z[2] * xa[0] - z[0] * xa[2], z[0] * xa[1] - z[1] * xa[0])
        else:
            c, xc = z, (0.0, 0.0, 0.0)
        cols.append(tuple(jnp.broadcast_to(x, bshape) for x in c))
        xcols.append(tuple(jnp.broadcast_to(x, bshape) for x in xc))
    bc = lambda t: tuple(jnp.broadcast_to(x, bshape) for x in t)
    return bc(p), cols, bc(xa), xcols


def _is_planar(F) -> bool:
    """Static check: standard D-H fingers = one abduction joint (a=d=0, alpha=+-90 deg) then a planar 3R chain."""
    try:
        d, a, al, tool = (np.asarray(x, np.float64) for x in (F.d, F.a, F.alpha, F.tool))
    except Exception:        # traced parameters: fall back to the generic D-H path
        return False
    return (F.convention == "standard" and all(t == "revolute" for t in F.joint_types) and F.num_joints == 4
            and np.all(d == 0) and np.all(a[..., 0] == 0) and np.all(al[..., 1:] == 0)
            and np.allclose(np.abs(al[..., 0]), np.pi / 2, atol=1e-6)
            and np.allclose(tool, np.eye(4), atol=1e-7))


def _finger_local_planar(qs, P, bshape):
    """Closed-form FK + Jacobian for the abduction + planar-3R structure (same result as ``_finger_local``).

    Frame 1 = Rot_z(t1) Rot_x(+-90): the flexion plane is spanned by x1 = (c1, s1, 0) and y1 = (0, 0, sgn), so
    p = u x1 + v y1 with (u, v) the planar 3R position; about 20 flops and 4 sin/cos instead of three 3x4
    products, which matters because XLA recomputes the FK in every fusion that consumes it.
    """
    def prm(name, i):
        return P[name][:, i][:, None]

    sg = jnp.sign(jnp.sin(P["alpha"][:, 0]))[:, None]
    t1 = qs[0] + prm("offset", 0)
    ph2 = qs[1] + prm("offset", 1)
    ph3 = ph2 + qs[2] + prm("offset", 2)
    ph4 = ph3 + qs[3] + prm("offset", 3)
    # Materialize the 8 sin/cos once: otherwise XLA re-evaluates them inside every consumer fusion.
    c1, s1, c2, s2, c3, s3, c4, s4 = jax.lax.optimization_barrier(
        (jnp.cos(t1), jnp.sin(t1), jnp.cos(ph2), jnp.sin(ph2), jnp.cos(ph3), jnp.sin(ph3), jnp.cos(ph4),
         jnp.sin(ph4)))
    u4, v4 = prm("a", 3) * c4, prm("a", 3) * s4
    u3, v3 = prm("a", 2) * c3 + u4, prm("a", 2) * s3 + v4
    u, v = prm("a", 1) * c2 + u3, prm("a", 1) * s2 + v3
    p = (u * c1, u * s1, sg * v)
    cols = [(-u * s1, u * c1, jnp.zeros_like(u))]
    for uk, vk in ((u, v), (u3, v3), (u4, v4)):
        cols.append((-vk * c1, -vk * s1, sg * uk))
    # Fingertip x axis (pointing direction) and its derivatives.
    xa = (c1 * c4, s1 * c4, sg * s4)
    xcols = [(-s1 * c4, c1 * c4, jnp.zeros_like(c4))] + [(-c1 * s4, -s1 * s4, sg * c4)] * 3
    bc = lambda t: tuple(jnp.broadcast_to(x, bshape) for x in t)
    return bc(p), [bc(c) for c in cols], bc(xa), [bc(c) for c in xcols]


def _invert_apply(E, p):
    """Apply the inverse of affine 12-tuple E to points p (3 arrays)."""
    v = (p[0] - E[3], p[1] - E[7], p[2] - E[11])
    return tuple(E[j] * v[0] + E[4 + j] * v[1] + E[8 + j] * v[2] for j in range(3))


def _finger_base_entries(hand: HandModel, w):
    """12-tuple of T_mount-parent_fingerbase for wrist angles w [B] -> arrays [B, 5]."""
    mount = _entries_from_matrix(hand.mount)
    wf = hand.wrist._frame_entries(w[:, None], parent=mount)
    palm = _compose(wf[1], _entries_from_matrix(hand.wrist.tool))
    return _compose(tuple(e[:, None] for e in palm), _entries_from_matrix(hand.fingers.base)), wf


# ------------------------------------------------------------------------------------------------------------
def _lm_fixed_wrist(hand, targets, mask, w, shift, num_seeds, max_iters, tol, planar, dirs=None, dir_weight=0.0):
    B = targets.shape[0]
    S = num_seeds
    dt = targets.dtype
    P = _finger_params(hand)
    base, _ = _finger_base_entries(hand, w)
    tl = _invert_apply(base, (targets[..., 0], targets[..., 1], targets[..., 2]))    # [B, 5] in finger frame 0
    tl = tuple(x[..., None] for x in tl)                                              # [B, 5, 1]
    if dirs is not None:       # rotate target directions into finger frame 0 (R^T d)
        dl = tuple(base[j] * dirs[..., 0] + base[4 + j] * dirs[..., 1] + base[8 + j] * dirs[..., 2]
                   for j in range(3))
        dl = tuple(x[..., None] for x in dl)
        wgt2 = dir_weight * dir_weight
    lo, hi = hand.fingers.lower, hand.fingers.upper                                   # [5, 4]
    u = (jnp.asarray(halton(S, 4), dt)[None] + shift[:, None, :]) % 1.0               # [5, S, 4]
    seeds = lo[:, None, :] + (hi - lo)[:, None, :] * u
    shape = (B, 5, S)
    q0 = tuple(jnp.broadcast_to(seeds[None, ..., i], shape) for i in range(4))
    loi = [lo[:, i][:, None] for i in range(4)]
    hii = [hi[:, i][:, None] for i in range(4)]
    freeze2 = (0.1 * tol) ** 2

    local = _finger_local_planar if planar else _finger_local

    def residual(qs):
        p, cols, xa, xcols = local(qs, P, shape)
        r = tuple(p[k] - tl[k] for k in range(3))
        cost = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        if dirs is None:
            return r, cols, cost, None
        rd = tuple(xa[k] - dl[k] for k in range(3))
        return r, cols, cost + wgt2 * (rd[0] * rd[0] + rd[1] * rd[1] + rd[2] * rd[2]), (rd, xcols)

    r0, _, c0, _ = residual(q0)

    def cond(state):
        it, _, _, _, frozen, _ = state
        return jnp.logical_and(it < max_iters, jnp.logical_not(jnp.all(frozen)))

    def body(state):
        it, qs, cost, lam, frozen, iters = state
        r, cols, _, extra = residual(qs)
        A = {}
        for i in range(4):
            for j in range(i + 1):
                A[(i, j)] = sum(cols[i][k] * cols[j][k] for k in range(3))
        g = [sum(cols[i][k] * r[k] for k in range(3)) for i in range(4)]
        if extra is not None:
            rd, xc = extra
            for i in range(4):
                for j in range(i + 1):
                    A[(i, j)] = A[(i, j)] + wgt2 * sum(xc[i][k] * xc[j][k] for k in range(3))
                g[i] = g[i] + wgt2 * sum(xc[i][k] * rd[k] for k in range(3))
        Ad = dict(A)
        for i in range(4):
            Ad[(i, i)] = A[(i, i)] * (1.0 + lam) + lam * 1e-6
        dq = _chol_solve(Ad, [-x for x in g], 4)
        qn = tuple(jnp.clip(qs[i] + dq[i], loi[i], hii[i]) for i in range(4))
        _, _, cn, _ = residual(qn)
        live = jnp.logical_not(frozen)[..., None]
        acc = jnp.logical_and(cn < cost, live)
        qs = tuple(jnp.where(acc, qn[i], qs[i]) for i in range(4))
        cost = jnp.where(acc, cn, cost)
        lam = jnp.where(live, jnp.where(acc, jnp.maximum(lam / 3.0, 1e-7), jnp.minimum(lam * 4.0, 1e7)), lam)
        iters = iters + jnp.logical_not(frozen).astype(jnp.int32)
        frozen = jnp.logical_or(frozen, jnp.min(cost, axis=-1) < freeze2)
        return it + 1, qs, cost, lam, frozen, iters

    frozen0 = jnp.logical_or(jnp.logical_not(mask), jnp.min(c0, axis=-1) < freeze2)
    state = (jnp.int32(0), q0, c0, jnp.full(shape, 1e-2, dt), frozen0, jnp.zeros((B, 5), jnp.int32))
    _, qs, cost, _, _, iters = jax.lax.while_loop(cond, body, state)
    best = jnp.argmin(cost, axis=-1)                                                  # [B, 5]
    qf = jnp.stack([jnp.take_along_axis(qs[i], best[..., None], -1)[..., 0] for i in range(4)], -1)
    # Position error of the kept seed, recomputed (the cost also holds the direction term when used).
    pb, _, _, _ = local(tuple(qf[..., None, i] for i in range(4)), P, (B, 5, 1))
    err = jnp.sqrt(sum((pb[k] - tl[k]) ** 2 for k in range(3)))[..., 0]
    # Fingers not asked for rest at the limit-clipped zero pose (open hand).
    rest = jnp.clip(jnp.zeros_like(lo), lo, hi)
    qf = jnp.where(mask[..., None], qf, rest)
    err = jnp.where(mask, err, 0.0)
    iters = jnp.where(mask, iters, 0)
    return qf, err, jnp.max(iters, axis=-1)


def _lm_free_wrist(hand, targets, mask, w0, shift, num_seeds, max_iters, tol, planar):
    """Coupled wrist + 5 fingers LM; one seed = one whole hand (Schur complement on the wrist)."""
    B = targets.shape[0]
    S = num_seeds
    dt = targets.dtype
    P = _finger_params(hand)
    lo, hi = hand.lower, hand.upper
    u = (jnp.asarray(halton(S, 21), dt) + shift) % 1.0                               # [S, 21]
    seeds = lo + (hi - lo) * u
    shape = (B, 5, S)
    q0w = jnp.broadcast_to(seeds[None, :, 0], (B, S))
    q0f = tuple(jnp.broadcast_to(jnp.swapaxes(seeds[:, 1:].reshape(S, 5, 4)[..., i], 0, 1)[None], shape)
                for i in range(4))
    flo = [hand.fingers.lower[:, i][:, None] for i in range(4)]
    fhi = [hand.fingers.upper[:, i][:, None] for i in range(4)]
    m = mask[..., None].astype(dt)                                                    # [B, 5, 1]
    freeze2 = (0.1 * tol) ** 2
    tgt = tuple(targets[..., k][..., None] for k in range(3))                         # [B, 5, 1]

    def residual(qw, qf):
        # Finger FK in frame 0, then into the parent frame through the wrist-dependent finger base.
        base, wf = _finger_base_entries(hand, qw.reshape(-1))
        base = tuple(e.reshape(B, S, 5).swapaxes(1, 2) for e in base)                # [B, 5, S]
        p, cols, _, _ = (_finger_local_planar if planar else _finger_local)(qf, P, shape)
        pw = tuple(base[4 * k] * p[0] + base[4 * k + 1] * p[1] + base[4 * k + 2] * p[2] + base[4 * k + 3]
                   for k in range(3))
        colsw = [tuple(base[4 * k] * c[0] + base[4 * k + 1] * c[1] + base[4 * k + 2] * c[2] for k in range(3))
                 for c in cols]
        zw = tuple(jnp.broadcast_to(wf[0][4 * k + 2], (B * S,)).reshape(B, S)[:, None] for k in range(3))
        ow = tuple(jnp.broadcast_to(wf[0][4 * k + 3], (B * S,)).reshape(B, S)[:, None] for k in range(3))
        v = tuple(pw[k] - ow[k] for k in range(3))
        cw = (zw[1] * v[2] - zw[2] * v[1], zw[2] * v[0] - zw[0] * v[2], zw[0] * v[1] - zw[1] * v[0])
        r = tuple((pw[k] - tgt[k]) * m for k in range(3))
        cw = tuple(x * m for x in cw)
        colsw = [tuple(x * m for x in c) for c in colsw]
        cost = jnp.sum(r[0] ** 2 + r[1] ** 2 + r[2] ** 2, axis=1)                    # [B, S]
        return r, colsw, cw, cost

    _, _, _, c0 = residual(q0w, q0f)

    def worst(cost_unused, qw, qf):
        r, _, _, _ = residual(qw, qf)
        return jnp.max(r[0] ** 2 + r[1] ** 2 + r[2] ** 2, axis=1)                    # [B, S]

    def cond(state):
        it, _, _, _, _, frozen, _ = state
        return jnp.logical_and(it < max_iters, jnp.logical_not(jnp.all(frozen)))

    def body(state):
        it, qw, qf, cost, lam, frozen, iters = state
        r, cols, cw, _ = residual(qw, qf)
        lam5 = lam[:, None]
        for_f_A = {}
        for i in range(4):
            for j in range(i + 1):
                for_f_A[(i, j)] = sum(cols[i][k] * cols[j][k] for k in range(3))
        for i in range(4):
            for_f_A[(i, i)] = for_f_A[(i, i)] * (1.0 + lam5) + lam5 * 1e-6
        bw = [sum(cols[i][k] * cw[k] for k in range(3)) for i in range(4)]           # coupling [B, 5, S]
        gf = [sum(cols[i][k] * r[k] for k in range(3)) for i in range(4)]
        cww = jnp.sum(cw[0] ** 2 + cw[1] ** 2 + cw[2] ** 2, axis=1)
        gw = jnp.sum(cw[0] * r[0] + cw[1] * r[1] + cw[2] * r[2], axis=1)
        cww = cww * (1.0 + lam) + lam * 1e-6
        # Schur complement on the wrist: (cww - sum b^T A^-1 b) dw = -gw + sum b^T A^-1 gf.
        Ainv_b = _chol_solve(for_f_A, bw, 4)
        Ainv_g = _chol_solve(for_f_A, gf, 4)
        s = cww - jnp.sum(sum(bw[i] * Ainv_b[i] for i in range(4)), axis=1)
        rhs = -gw + jnp.sum(sum(bw[i] * Ainv_g[i] for i in range(4)), axis=1)
        dw = rhs / jnp.maximum(s, 1e-12)
        dqf = [-(Ainv_g[i] + Ainv_b[i] * dw[:, None]) for i in range(4)]
        qwn = jnp.clip(qw + dw, lo[0], hi[0])
        qfn = tuple(jnp.clip(qf[i] + dqf[i], flo[i], fhi[i]) for i in range(4))
        _, _, _, cn = residual(qwn, qfn)
        live = jnp.logical_not(frozen)[:, None]
        acc = jnp.logical_and(cn < cost, live)
        qw = jnp.where(acc, qwn, qw)
        qf = tuple(jnp.where(acc[:, None], qfn[i], qf[i]) for i in range(4))
        cost = jnp.where(acc, cn, cost)
        lam = jnp.where(live, jnp.where(acc, jnp.maximum(lam / 3.0, 1e-7), jnp.minimum(lam * 4.0, 1e7)), lam)
        iters = iters + jnp.logical_not(frozen).astype(jnp.int32)
        frozen = jnp.logical_or(frozen, jnp.min(worst(cost, qw, qf), axis=-1) < freeze2)
        return it + 1, qw, qf, cost, lam, frozen, iters

    frozen0 = jnp.logical_or(jnp.logical_not(jnp.any(mask, axis=-1)), jnp.min(worst(c0, q0w, q0f), -1) < freeze2)
    state = (jnp.int32(0), q0w, q0f, c0, jnp.full((B, S), 1e-2, dt), frozen0, jnp.zeros((B,), jnp.int32))
    _, qw, qf, cost, _, _, iters = jax.lax.while_loop(cond, body, state)
    # Best seed: smallest worst-finger error (ties broken by total cost).
    wc = worst(cost, qw, qf)
    best = jnp.argmin(wc + 1e-3 * cost, axis=-1)                                     # [B]
    qwb = jnp.take_along_axis(qw, best[:, None], 1)[:, 0]
    qfb = jnp.stack([jnp.take_along_axis(qf[i], best[:, None, None], 2)[..., 0] for i in range(4)], -1)
    rest = jnp.clip(jnp.zeros_like(hand.fingers.lower), hand.fingers.lower, hand.fingers.upper)
    qfb = jnp.where(mask[..., None], qfb, rest)
    q = jnp.concatenate([qwb[:, None], qfb.reshape(B, 20)], -1)
    tips = hand.fingertips(q)
    err = jnp.where(mask, jnp.linalg.norm(tips - targets, axis=-1), 0.0)
    return q, err, iters


@functools.partial(jax.jit, static_argnames=("num_seeds", "max_iters", "free_wrist", "planar"))
def _solve_jit(hand, targets, key, mask, wrist, tol, dirs, dir_weight, num_seeds, max_iters, free_wrist, planar):
    dt = targets.dtype
    if free_wrist:
        shift = jax.random.uniform(key, (21,), dt)
        q, err, iters = _lm_free_wrist(hand, targets, mask, wrist, shift, num_seeds, max_iters, tol, planar)
    else:
        shift = jax.random.uniform(key, (5, 4), dt)
        w = jnp.clip(wrist, hand.wrist.lower[0], hand.wrist.upper[0])
        qf, err, iters = _lm_fixed_wrist(hand, targets, mask, w, shift, num_seeds, max_iters, tol, planar,
                                         dirs, dir_weight)
        q = jnp.concatenate([w[:, None], qf.reshape(-1, 20)], -1)
    # Belt and braces against float rounding at the box edges.
    q = jnp.clip(q, hand.lower, hand.upper)
    e = jnp.max(err, axis=-1)
    if dirs is None:
        derr = jnp.zeros_like(err)
    else:
        xa = hand.fk(q).tips[..., :3, 0]
        derr = jnp.where(mask, jnp.arccos(jnp.clip(jnp.sum(xa * dirs, -1), -1.0, 1.0)), 0.0)
    return IKResult(q=q, error=e, success=e < tol, iterations=iters, finger_error=err, direction_error=derr)


def _finger_mask(fingers, B):
    names = ("thumb", "index", "middle", "ring", "little")
    if fingers is None:
        return jnp.ones((B, 5), bool)
    if isinstance(fingers, (list, tuple)) and all(isinstance(f, (str, int, np.integer)) for f in fingers):
        m = np.zeros(5, bool)
        for f in fingers:
            if isinstance(f, str):
                if f not in names:
                    raise ValueError(f"unknown finger {f!r}; use one of {names}")
                m[names.index(f)] = True
            else:
                if not 0 <= int(f) < 5:
                    raise ValueError(f"finger index must be in 0..4, got {f}")
                m[int(f)] = True
        return jnp.broadcast_to(jnp.asarray(m), (B, 5))
    m = jnp.asarray(fingers)
    if m.dtype != bool or m.shape not in ((5,), (B, 5)):
        raise ValueError(f"fingers must be None, a list of names/indices, or a bool mask [5] or [B, 5]; "
                         f"got dtype {m.dtype} shape {m.shape}")
    return jnp.broadcast_to(m, (B, 5))


def solve(hand: HandModel, fingertip_targets, key, *, fingers=None, wrist_target=None, free_wrist: bool = False,
          num_seeds: int = default_num_seeds, max_iters: int = 30, tol: float = 1e-3,
          tip_directions=None, direction_weight: float = 0.01, use_closed_form: bool = True) -> IKResult:
    """Fingertip IK for a batch of targets (module docstring: algorithm and why it is fast).

    Args:
      hand: ``HandModel`` (``paper_hand()``); targets are in its ``mount``'s parent frame (as ``hand.fk``).
      fingertip_targets: ``[B, 5, 3]`` float metres (thumb..little). Rows of fingers not selected are ignored.
      key: JAX PRNG key (randomizes the quasi-random seeds; same key -> same result).
      fingers: which fingertips to place: ``None`` (all), a list of names/indices, or a bool mask ``[5]`` /
        ``[B, 5]``. Unselected fingers are returned at the (clipped) zero pose.
      wrist_target: wrist angle(s) in radians, scalar or ``[B]`` (clipped to the wrist limits); default 0. Held
        fixed unless ``free_wrist``, where it is ignored and the wrist is solved for as well.
      free_wrist: solve the coupled 21-DOF problem (slower) instead of five 4-DOF problems.
      num_seeds: seeds per (target, finger) (per target with ``free_wrist``); static.
      max_iters: LM iteration cap; static.
      tol: success threshold on the largest fingertip distance, metres.
      tip_directions: optional ``[B, 5, 3]`` unit vectors: desired fingertip orientation, as the direction of the
        tip frame's x axis (the distal segment's pointing direction), same frame as the targets. A soft
        objective: ``|p - t|^2 + direction_weight^2 |x_tip - d|^2`` (a 4-joint finger cannot meet 3 position
        and 2 direction constraints at once in general); success is still judged on position. Fixed wrist only.
      direction_weight: metres per unit of direction error (default 0.01: 1 rad of pointing error weighs like
        1 cm of position error).
      use_closed_form: use the closed-form finger FK/Jacobian when the fingers have the paper hand's structure
        (abduction then planar 3R; checked statically); False forces the generic D-H path (same answer).
    Returns:
      ``IKResult`` (``.q [B, 21]``, ``.error [B]``, ``.success [B]``, ``.iterations [B]``, ``.finger_error``).
    Raises:
      ValueError: targets not ``[B, 5, 3]``, NaN/inf targets (checked when concrete), bad mask, bad sizes.
      TypeError: non-float targets.
    """
    if not isinstance(hand, HandModel):
        raise TypeError(f"hand must be a HandModel, got {type(hand).__name__}")
    t = fingertip_targets
    t = jnp.asarray(t)
    if t.ndim != 3 or t.shape[1:] != (5, 3):
        raise ValueError(f"fingertip_targets must have shape [B, 5, 3], got {tuple(t.shape)}")
    if not jnp.issubdtype(t.dtype, jnp.floating):
        raise TypeError(f"fingertip_targets must be float metres, got dtype {t.dtype}")
    t = t.astype(hand.wrist.d.dtype)
    B = t.shape[0]
    mask = _finger_mask(fingers, B)
    if not isinstance(t, jax.core.Tracer) and not isinstance(mask, jax.core.Tracer):
        sel = np.asarray(mask)[..., None] & np.ones((1, 1, 3), bool)
        if not np.all(np.isfinite(np.asarray(t)[sel])):
            raise ValueError("fingertip_targets contain NaN or inf for a selected finger")
    # Unselected rows may hold anything (NaN included); replace them so no NaN can enter the arithmetic.
    t = jnp.where(mask[..., None], t, 0.0)
    if num_seeds < 1 or max_iters < 1 or not tol > 0:
        raise ValueError(f"need num_seeds >= 1, max_iters >= 1, tol > 0; got {num_seeds}, {max_iters}, {tol}")
    dirs = None
    if tip_directions is not None:
        if free_wrist:
            raise ValueError("tip_directions is supported with the wrist held (free_wrist=False)")
        dirs = jnp.asarray(tip_directions, t.dtype)
        if dirs.shape != t.shape:
            raise ValueError(f"tip_directions must have shape {tuple(t.shape)}, got {tuple(dirs.shape)}")
        if not isinstance(dirs, jax.core.Tracer) and not isinstance(mask, jax.core.Tracer):
            dsel = np.asarray(mask)[..., None] & np.ones((1, 1, 3), bool)
            if not np.all(np.isfinite(np.asarray(dirs)[dsel])):
                raise ValueError("tip_directions contain NaN or inf for a selected finger")
        dirs = jnp.where(mask[..., None], dirs, jnp.array([1.0, 0.0, 0.0], t.dtype))
        dirs = dirs / jnp.maximum(jnp.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)
    w = jnp.zeros((B,), t.dtype) if wrist_target is None else jnp.broadcast_to(
        jnp.asarray(wrist_target, t.dtype), (B,))
    return _solve_jit(hand, t, key, mask, w, jnp.asarray(tol, t.dtype), dirs, jnp.asarray(direction_weight, t.dtype),
                      num_seeds=int(num_seeds),
                      max_iters=int(max_iters), free_wrist=bool(free_wrist),
                      planar=bool(_is_planar(hand.fingers)) if use_closed_form else False)
