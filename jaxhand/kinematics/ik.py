"""Batched inverse kinematics of the hand's fingertips: Levenberg-Marquardt in one jit, two problems.

``solve(hand, fingertip_targets [B, 5, 3], key, ...)`` finds joint angles ``q [B, 21]`` within the limits that put
the selected fingertips on their targets (metres, in the same frame as ``hand.fk(q).fingertips``)::

    solve(hand, tips, key)                    # default (wrist_target=None): all 21 joints, the wrist included
    solve(hand, tips, key, wrist_target=w)    # the wrist held at w (scalar or [B]): the 20 finger joints

**Wrist held** (grasp planning: the wrist pose comes from the approach direction). Every finger is then an
independent 4-joint chain whose base frame is known, so the problem splits into 5 independent 4-DOF position
problems: targets are moved into each finger's D-H frame 0 once, and all ``B x 5 x num_seeds`` little problems run
as ONE elementwise LM iteration (structure of arrays: every quantity is a ``[B, 5, S]`` array, no matmuls). Each
iteration does the finger's FK and analytic geometric Jacobian (``z_{i-1} x (p - o_{i-1})``), forms the 4x4
normal equations and solves them with an unrolled Cholesky factorization, then evaluates the trial point. LM
with Marquardt scaling, ``(J^T J + lam (diag(J^T J) + eps)) dq = -J^T r``, the step clipped to the joint box;
seeds a scrambled Halton sequence in the joint box (radical inverses in bases 2, 3, 5, 7, ..., shifted modulo 1
by ``key``: a Cranley-Patterson rotation shared by the batch); per (target, finger) the best seed is kept.

**Coupled** (the default: the wrist shared by all five chains). The normal matrix is block-arrow shaped (five 4x4
finger blocks coupled only through the wrist column), solved exactly by the Schur complement on the wrist; a
start is a whole hand. What made it reliable (measured on random 21-DOF targets, this module's tests and
``experiments/hand/bench_full_ik.py``):

* a projected Gauss-Newton step: a joint at a bound whose gradient points out of the box is held for that
  iteration (row and column dropped), so the other joints take the Gauss-Newton step of the free set instead of
  one computed as if the held joint moved and clipped afterwards. Without it LM crawled along the limits (from
  decoupled solutions 0.2 rad off the wrist, 39% were polished to 1 mm; with it 91%);
* Levenberg (identity) damping ``lam * 1e-2 * I`` rather than Marquardt scaling (97.5% vs 92.6% from one start);
* a cascade of phases (``_PHASES``), since one start solves most targets in ~5 iterations: phase 1 runs every
  target from the middle of the joint box for 8 iterations; phase 2 continues the targets still above
  ``tol / 10`` for 22 more; phase 3 restarts what is left from its current pose plus ``num_seeds - 1`` whole-hand
  Halton seeds (``max_iters`` iterations). An all-unreachable batch costs the full multi-start and an easy one
  little more than phase 1. A search over wrist candidates solved by the fixed-wrist path, then a coupled
  polish, was tried first and lost: 98.5-99.3% within 1 mm at lower speed than whole-hand starts (1000
  targets, this CPU).

What made it fast on a CPU (``solve(coupled_impl=..., coupled_lanes=...)``; issue #30: on the 2-core CPU of
BENCHMARKS.md 3.9-4.6x (batch 1000) and 4.4-4.9x (4096) the first implementation, which is still
``coupled_impl="world", coupled_lanes=0``, two runs of interleaved calls on the same targets; run K5):

* one LM iteration, three forms with the same steps (float64 iterates agree to 1e-9, tests): ``"world"``
  composes each fingertip into the parent frame through the wrist-dependent finger base and solves each block
  by Cholesky; ``"local"`` keeps every residual in its finger's own D-H frame 0 and moves the targets with the
  wrist instead (exactly ``cos(theta) a + sin(theta) b + k`` per target and finger, ``_wrist_affine``), so
  nothing is composed or rotated inside the loop, with one LDL^T per block; ``"planar"`` (the paper hand, no
  tip directions) also works in each finger's rotating basis of its flexion plane, where the abduction column
  is orthogonal to the three flexion ones and the flexion block is ``P^T P`` (P 2x3): a scalar and one 2x2
  solve per finger (``_kernel_planar``);
* the FK's sin/cos carried in the loop state (XLA, CPU, otherwise re-evaluates them inside each of the ~20
  fusions that read them: 12 -> 1.5 us per target-iteration), in float32 by polynomials (``_sincos_poly``):
  XLA's CPU ``sin`` / ``cos`` cost about 7 ns an element each;
* each phase as a pool of ``coupled_lanes`` LM lanes (start x target; 256 on a CPU): a target leaves its lane
  when it is frozen or at the phase's cap, and once a quarter of the lanes are free the waiting targets move in
  (``_run_pool``). So no lane iterates for a target that is done, the arrays stay in the first-level cache
  (256 lanes: 0.25 us per lane-iteration against 0.5 at 1024 and more), and the multi-start phase no longer
  runs every chunk for ``max_iters`` because one of its targets is hard. ``coupled_lanes=0``: chunks of
  ``B / divisor`` targets (the third entry of each phase), each run until all of them are done (what a GPU
  gets by default);
* arrays laid out lanes-last and contiguous (rows gathered along the last axis, lane ``s * R + r``), and the
  sums over the five fingers by a dot on the CPU (``_fsum``): XLA otherwise left a strided layout in the loop
  (1.6x slower iterations at 256 lanes) or reduce fusions that LLVM did not vectorize (2x).

Both problems: a step is accepted only if it lowers the objective (then ``lam /= 3``), otherwise ``lam *= 4``;
every iterate and the returned ``q`` are within ``[lower, upper]``. A target (or, wrist held, a (target, finger))
whose largest fingertip error is below ``tol / 10`` is frozen, and a loop ends when all are frozen or after its
iteration cap; so a row's answer depends on that row only (and the key): a batch equals its rows one by one.
Unreachable targets end at the closest pose found (least squares; the start that reached ``tol``, else the
smallest objective), with ``success=False``; the damping keeps every system positive definite, so no NaN comes
out of finite targets. Optional ``tip_directions`` add ``direction_weight^2 |x_tip - d|^2`` in both problems.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.kinematics.dh import _compose, _entries_from_matrix, _link_entries, _link_entries_cs
from jaxhand.kinematics.hand import HandModel

__all__ = ["IKResult", "solve", "halton", "default_num_seeds"]

default_num_seeds = 8
# Coupled LM damping: lam * _LEV * I with lam from 1e-3, /3 on an accepted step, *4 on a rejected one. Levenberg
# (identity) damping, not the fixed-wrist path's Marquardt scaling: from the middle of the box it solved 97.5% of
# 2000 random 21-DOF targets in 30 iterations against 92.6% with Marquardt scaling (this CPU, 2026-12-24).
_LEV = 1e-2
# Coupled solve: (starts, LM iterations, batch divisor: chunks of batch / divisor targets when coupled_lanes=0);
# None = num_seeds / max_iters.
_PHASES = ((1, 8, 1), (1, 22, 4), (None, None, 32))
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


def _finger_local(qs, P, bshape, pad=1):
    """qs: list of 4 arrays [..., 5, S] (or [5, S, B] with ``pad=2``); params broadcast as [5, 1] ([5, 1, 1]).
    Returns tip (3 arrays), J columns, tip x axis, its J columns."""
    conv, jt = P["convention"], P["joint_types"]
    ex = (slice(None),) + (None,) * pad

    def prm(name, i):
        return P[name][:, i][ex]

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
    tool = tuple(e[ex] for e in _entries_from_matrix(P["tool"]))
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


def _planar_sincos(qs, P, pad=1, cs=None):
    """cos/sin of the abduction angle and of the three cumulative flexion angles: 8 arrays (``cs(x)`` gives
    ``(cos x, sin x)``; default ``jnp.cos`` / ``jnp.sin``)."""
    ex = (slice(None),) + (None,) * pad
    off = lambda i: P["offset"][:, i][ex]
    t1 = qs[0] + off(0)
    ph2 = qs[1] + off(1)
    ph3 = ph2 + qs[2] + off(2)
    ph4 = ph3 + qs[3] + off(3)
    if cs is not None:
        return sum((cs(x) for x in (t1, ph2, ph3, ph4)), ())
    return (jnp.cos(t1), jnp.sin(t1), jnp.cos(ph2), jnp.sin(ph2), jnp.cos(ph3), jnp.sin(ph3), jnp.cos(ph4),
            jnp.sin(ph4))


def _finger_local_planar(qs, P, bshape, pad=1, sc=None):
    """Closed-form FK + Jacobian for the abduction + planar-3R structure (same result as ``_finger_local``).
    ``sc``: the 8 arrays of ``_planar_sincos`` when the caller has them (then ``qs`` is not read).

    Frame 1 = Rot_z(t1) Rot_x(+-90): the flexion plane is spanned by x1 = (c1, s1, 0) and y1 = (0, 0, sgn), so
    p = u x1 + v y1 with (u, v) the planar 3R position; about 20 flops and 4 sin/cos instead of three 3x4
    products, which matters because XLA recomputes the FK in every fusion that consumes it.
    """
    ex = (slice(None),) + (None,) * pad

    def prm(name, i):
        return P[name][:, i][ex]

    sg = jnp.sign(jnp.sin(P["alpha"][:, 0]))[ex]
    if sc is None:
        # Materialize the 8 sin/cos once: otherwise XLA re-evaluates them inside every consumer fusion.
        sc = jax.lax.optimization_barrier(_planar_sincos(qs, P, pad))
    c1, s1, c2, s2, c3, s3, c4, s4 = sc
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


def _halton_seeds(hand, S, shift, dt):
    """``S`` whole-hand seeds ``[S, 21]`` in the joint box (scrambled Halton, Cranley-Patterson ``shift [21]``)."""
    lo, hi = hand.lower, hand.upper
    u = (jnp.asarray(halton(S, 21), dt) + shift) % 1.0
    return lo + (hi - lo) * u


def _sincos_poly(x):
    """``(cos x, sin x)`` in float32 by Cody-Waite reduction to ``[-pi/4, pi/4]`` and the Cephes ``sinf`` /
    ``cosf`` polynomials: within 1e-7 of the exact values for ``|x| < 100`` (joint angles here stay within
    ``[-2 pi, 2 pi]``), in multiplies, adds and selects only. XLA's CPU sine and cosine cost about 7 ns an element
    each on this machine's 2 cores; this about a third of that, and XLA fuses it into its consumers. Other
    dtypes (float64 hands): ``jnp.cos`` / ``jnp.sin``, since these polynomials are float32-accurate."""
    if x.dtype != jnp.float32:
        return jnp.cos(x), jnp.sin(x)
    k = jnp.round(x * np.float32(2 / np.pi))
    r = x - k * np.float32(1.5703125) - k * np.float32(4.837512969970703125e-4) - k * np.float32(7.54978995489188216e-8)
    r2 = r * r
    s = r + r * r2 * (np.float32(-1.6666654611e-1) + r2 * (np.float32(8.3321608736e-3)
                                                           + r2 * np.float32(-1.9515295891e-4)))
    c = 1.0 - 0.5 * r2 + r2 * r2 * (np.float32(4.166664568298827e-2) + r2 * (np.float32(-1.388731625493765e-3)
                                                                             + r2 * np.float32(2.443315711809948e-5)))
    q = k.astype(jnp.int32)
    swap = (q & 1) == 1
    sn, cs = jnp.where(swap, c, s), jnp.where(swap, s, c)
    return jnp.where(((q + 1) & 2) == 2, -cs, cs), jnp.where((q & 2) == 2, -sn, sn)


def _wrist_affine(hand, v, translate=True):
    """Points (or, ``translate=False``, directions) ``v`` (3 arrays ``[5, 1, B]``, the mount's parent frame) in
    each finger's D-H frame 0 as functions of the wrist: ``v_f(theta) = cos(theta) a + sin(theta) b + k``
    exactly (the finger bases ride on a revolute joint: ``base_f(theta) = F Rot_z(theta) G_f``), with
    ``theta = q_wrist + offset``. Returns ``(a, b, k)``, each 3 arrays ``[5, 1, B]``, from three wrist angles."""
    off = hand.wrist.offset[0]
    ws = jnp.stack([-off, -off + 0.5 * jnp.pi, -off + jnp.pi]).astype(v[0].dtype)
    base, _ = _finger_base_entries(hand, ws)                                          # 12 x [3, 5]
    out = []
    for n in range(3):
        E = tuple(e[n][:, None, None] for e in base)                                  # [5, 1, 1]
        if translate:
            out.append(_invert_apply(E, v))
        else:
            out.append(tuple(E[j] * v[0] + E[4 + j] * v[1] + E[8 + j] * v[2] for j in range(3)))
    k = tuple(0.5 * (out[0][j] + out[2][j]) for j in range(3))
    a = tuple(0.5 * (out[0][j] - out[2][j]) for j in range(3))
    b = tuple(out[1][j] - k[j] for j in range(3))
    return a, b, k


def _wrist_axis_local(hand, dt):
    """The wrist's joint axis in each finger's D-H frame 0, ``3 x [5, 1, 1]`` (constant: both lie in the palm).
    From ``_wrist_affine`` of the three basis directions, ``R(theta) = cos A + sin B + K``: at theta = 0 a
    direction moves as ``dv/dtheta = B v = -z x R(0) v`` (the targets turn by -theta), so ``[z]_x = -B R(0)^T``."""
    eye = jnp.eye(3, dtype=dt)
    cols = [_wrist_affine(hand, tuple(jnp.broadcast_to(eye[k, j], (5, 1, 1)) for k in range(3)), translate=False)
            for j in range(3)]                                                        # column j: image of e_j
    A = lambda t, i, j: cols[j][t][i]                                                  # t: 0 a, 1 b, 2 k
    R0 = lambda i, j: A(0, i, j) + A(2, i, j)
    W = lambda i, j: -sum(A(1, i, m) * R0(j, m) for m in range(3))                    # -B R0^T
    return (0.5 * (W(2, 1) - W(1, 2)), 0.5 * (W(0, 2) - W(2, 0)), 0.5 * (W(1, 0) - W(0, 1)))


# ------------------------------------------------------------------------------------------------------------
# The coupled problem. An LM kernel works on "slots": data of one row has the slot axis R last (targets and
# mask 3 x / ``[5, 1, R]``), the state of each start ``[S, R]`` (wrist) or ``[5, S, R]`` (fingers; joint k of
# finger f). ``kernel.prep(tgt, mask, dtg) -> consts``; ``kernel.init(consts, qw0, qf0) -> st``, a dict of
# ``qw``, ``qf`` (4 arrays), ``sc`` (the FK's cos/sin at ``q``), ``cost`` (objective), ``worst`` (``_miss``: fingertips not within tol / 10, tol; was the largest squared
# fingertip distance) and ``lam``; ``kernel.step(consts, st, live [R]) -> st``: one LM iteration of the live slots.
class _Kernel(NamedTuple):
    prep: Callable
    init: Callable
    step: Callable


def _accept(st, qwn, qfn, scn, cn, wn, live):
    """The LM update of a trial point: taken where it lowers the objective (then ``lam / 3``), else ``lam * 4``."""
    acc = jnp.logical_and(cn < st["cost"], live)                                       # [S, R]
    sel = lambda a, b: jnp.where(acc, a, b)
    lam = st["lam"]
    return dict(qw=sel(qwn, st["qw"]), qf=tuple(map(sel, qfn, st["qf"])), sc=tuple(map(sel, scn, st["sc"])),
                cost=sel(cn, st["cost"]), worst=sel(wn, st["worst"]),
                lam=jnp.where(live, jnp.where(acc, jnp.maximum(lam / 3.0, 1e-9), jnp.minimum(lam * 4.0, 1e7)), lam))


def _init_state(qw0, qf0, sc0, c0, w0):
    S, R = qw0.shape
    shape = (5, S, R)
    sc0 = tuple(jnp.broadcast_to(x, qw0.shape if x.ndim < 3 else shape) for x in sc0)
    return dict(qw=qw0, qf=tuple(jnp.broadcast_to(x, shape) for x in qf0), sc=sc0, cost=c0, worst=w0,
                lam=jnp.full((S, R), 1e-3, qw0.dtype))


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _fsum(x):
    """Sum over the leading (finger) axis. On a CPU by a dot with ones: XLA (CPU) otherwise fuses the operand's
    whole computation into a reduce fusion that it does not vectorize (the reduce fusions of the planar kernel
    took 2x the rest of an LM iteration at 256 lanes); elsewhere a plain reduce."""
    return jax.lax.platform_dependent(
        x, cpu=lambda x: jnp.einsum("f,f...->...", jnp.ones((x.shape[0],), x.dtype), x),
        default=lambda x: jnp.sum(x, axis=0))


def _miss(pos2, tol):
    """Per start, from the squared fingertip distances ``pos2 [5, ...]``: the number of fingers not within
    ``tol / 10`` plus 8 x the number not within ``tol`` (exact small integers, as floats; NaN counts as not
    within). So ``miss == 0``: every fingertip within ``tol / 10`` (the row is frozen), ``miss < 8``: every one
    within ``tol``. (A max over the fingers would be the natural statistic; a sum vectorizes, see ``_fsum``.)"""
    far = jnp.logical_not(pos2 < (0.1 * tol) ** 2).astype(pos2.dtype)
    out = jnp.logical_not(pos2 < tol * tol).astype(pos2.dtype)
    return _fsum(far + 8.0 * out)


def _finger_limits(hand):
    return ([hand.fingers.lower[:, i][:, None, None] for i in range(4)],
            [hand.fingers.upper[:, i][:, None, None] for i in range(4)])


def _kernel_world(hand, planar, dir_weight, tol):
    """The fingertips composed into the mount's parent frame through the wrist-dependent finger bases, the
    normal equations by ``_coupled_step`` (unrolled Cholesky on each 4x4 block, Schur complement on the wrist)."""
    P = _finger_params(hand)
    W = hand.wrist
    lo, hi = hand.lower, hand.upper
    flo, fhi = _finger_limits(hand)
    fbase = tuple(e[:, None, None] for e in _entries_from_matrix(hand.fingers.base))  # [5, 1, 1]
    wtool = _entries_from_matrix(hand.wrist.tool)
    wrev = W.joint_types[0] == "revolute"
    f0 = _compose(_entries_from_matrix(hand.mount), _entries_from_matrix(W.base))
    ca, sa = jnp.cos(W.alpha[0]), jnp.sin(W.alpha[0])

    def sincos(qw, qf):
        """The transcendental part of the FK (wrist cos/sin, the fingers' 8 of ``_planar_sincos``): computed
        once per trial point and carried in the loop state, so no XLA fusion recomputes it."""
        th = qw + W.offset[0] if wrev else W.offset[0] + 0.0 * qw
        return (jnp.cos(th), jnp.sin(th)) + (_planar_sincos(qf, P, pad=2) if planar else ())

    def residual(consts, qw, qf, sc):
        tgt, m, dtg = consts
        shape = (5,) + qw.shape
        dw = W.d[0] + (0.0 if wrev else qw)
        wf = (f0, _compose(f0, _link_entries_cs(sc[0], sc[1], dw, W.a[0], ca, sa, W.convention)))   # [S, R]
        palm = _compose(wf[1], wtool)
        base = _compose(tuple(e[None] for e in palm), fbase)                          # [5, S, R]
        if planar:
            p, cols, xa, xcols = _finger_local_planar(None, P, shape, pad=2, sc=sc[2:])
        else:
            p, cols, xa, xcols = _finger_local(qf, P, shape, pad=2)
        rot = lambda v: tuple(base[4 * k] * v[0] + base[4 * k + 1] * v[1] + base[4 * k + 2] * v[2]
                              for k in range(3))
        pw = tuple(x + base[4 * k + 3] for k, x in enumerate(rot(p)))
        zw = tuple(wf[0][4 * k + 2][None] for k in range(3))                          # wrist axis [1, S, R]
        ow = tuple(wf[0][4 * k + 3][None] for k in range(3))
        r = tuple((pw[k] - tgt[k]) * m for k in range(3))
        cw = tuple(x * m for x in _cross(zw, tuple(pw[k] - ow[k] for k in range(3))))
        colsw = [tuple(x * m for x in rot(c)) for c in cols]
        pos2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]                                # [5, S, R]
        cost = jnp.sum(pos2, axis=0)                                                  # [S, R]
        rows = [(r, colsw, cw)]
        if dtg is not None:     # weighted direction residual w (x_tip - d): rotates with the wrist too
            wgt = dir_weight * m
            xw = rot(xa)
            rd = tuple((xw[k] - dtg[k]) * wgt for k in range(3))
            rows.append((rd, [tuple(x * wgt for x in rot(c)) for c in xcols], tuple(x * wgt for x in _cross(zw, xw))))
            cost = cost + jnp.sum(rd[0] * rd[0] + rd[1] * rd[1] + rd[2] * rd[2], axis=0)
        return rows, cost, _miss(pos2, tol)

    def prep(tgt, mask, dtg):
        return tgt, mask.astype(tgt[0].dtype), dtg

    def init(consts, qw0, qf0):
        sc0 = sincos(qw0, qf0)
        _, c0, w0 = residual(consts, qw0, qf0, sc0)
        return _init_state(qw0, qf0, sc0, c0, w0)

    def step(consts, st, live):
        rows, _, _ = residual(consts, st["qw"], st["qf"], st["sc"])
        qwn, qfn = _coupled_step(rows, st["qw"], st["qf"], st["lam"], lo[0], hi[0], flo, fhi)
        scn = sincos(qwn, qfn)
        _, cn, wn = residual(consts, qwn, qfn, scn)
        return _accept(st, qwn, qfn, scn, cn, wn, live)

    return _Kernel(prep, init, step)


def _kernel_local(hand, planar, dir_weight, tol):
    """``_kernel_world``'s steps with every residual in its finger's own D-H frame 0: the targets move with the
    wrist instead of the fingers (``_wrist_affine``), so no per-finger frame is composed or rotated in the loop.
    A rotation of each finger's 3 residual rows leaves ``J^T J`` and ``J^T r`` unchanged, so the steps are the
    same (float64 iterates agree to 1e-12). One LDL^T per finger block (``_coupled_step_ldl``), the polynomial
    sincos. Needs a revolute wrist."""
    P = _finger_params(hand)
    W = hand.wrist
    lo, hi = hand.lower, hand.upper
    flo, fhi = _finger_limits(hand)

    def sincos(qw, qf):
        return _sincos_poly(qw + W.offset[0]) + (_planar_sincos(qf, P, pad=2, cs=_sincos_poly) if planar else ())

    zl = _wrist_axis_local(hand, W.d.dtype)

    def prep(tgt, mask, dtg):
        m = mask.astype(tgt[0].dtype)
        d = None if dtg is None else (_wrist_affine(hand, dtg, translate=False), dir_weight * m)
        return _wrist_affine(hand, tgt), m, d

    def residual(consts, qf, sc):
        (ta, tb, tk), m, d = consts
        c, s = sc[0][None], sc[1][None]                                               # [1, S, R]
        shape = (5,) + sc[0].shape
        if planar:
            p, cols, xa, xcols = _finger_local_planar(None, P, shape, pad=2, sc=sc[2:])
        else:
            p, cols, xa, xcols = _finger_local(qf, P, shape, pad=2)
        r = tuple((p[k] - (c * ta[k] + s * tb[k] + tk[k])) * m for k in range(3))
        # The wrist column: the world frame's z x (p - o), rotated into frame 0, = z x (t - o) + z x r (the
        # derivative of r itself would differ by z x r: another Gauss-Newton model of the same objective).
        cw = tuple((s * ta[k] - c * tb[k]) * m + x for k, x in enumerate(_cross(zl, r)))
        pos2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]                                # [5, S, R]
        cost = jnp.sum(pos2, axis=0)
        rows = [(r, cols, cw)]
        if d is not None:
            (da, db, dk), wgt = d
            rd = tuple((xa[k] - (c * da[k] + s * db[k] + dk[k])) * wgt for k in range(3))
            cwd = tuple((s * da[k] - c * db[k]) * wgt + x for k, x in enumerate(_cross(zl, rd)))
            rows.append((rd, [tuple(x * wgt for x in col) for col in xcols], cwd))
            cost = cost + jnp.sum(rd[0] * rd[0] + rd[1] * rd[1] + rd[2] * rd[2], axis=0)
        return rows, cost, _miss(pos2, tol)

    def init(consts, qw0, qf0):
        sc0 = sincos(qw0, qf0)
        _, c0, w0 = residual(consts, qf0, sc0)
        return _init_state(qw0, qf0, sc0, c0, w0)

    def step(consts, st, live):
        rows, _, _ = residual(consts, st["qf"], st["sc"])
        qwn, qfn = _coupled_step_ldl(rows, st["qw"], st["qf"], st["lam"], lo[0], hi[0], flo, fhi)
        scn = sincos(qwn, qfn)
        _, cn, wn = residual(consts, qfn, scn)
        return _accept(st, qwn, qfn, scn, cn, wn, live)

    return _Kernel(prep, init, step)


def _kernel_planar(hand, tol):
    """``_kernel_local`` for the abduction + planar-3R fingers without tip directions.

    Residuals in each finger's frame 0, expressed in the finger's rotating basis ``(e_perp, e_r, e_z)`` (normal
    to the flexion plane, then the plane's two axes): there the abduction column of ``J`` is ``(u, 0, 0)`` and
    flexion column k is ``(0, -v_k, u_k)``, ``(u_k, v_k)`` the tip relative to joint k in the plane. So ``J^T J``
    has no abduction-flexion terms, and the 3x3 flexion block is ``P^T P`` with ``P`` 2x3:
    ``(P^T P + lam I)^{-1} P^T = P^T (P P^T + lam I)^{-1}`` leaves one scalar and one 2x2 solve per finger (its
    determinant by Cauchy-Binet, a sum of non-negative terms), and the wrist's Schur complement follows from
    the same 2x2 inverse. Same steps as ``_coupled_step`` in exact arithmetic (float64: 1e-12)."""
    P = _finger_params(hand)
    W = hand.wrist
    lo, hi = hand.lower, hand.upper
    flo, fhi = _finger_limits(hand)
    lev = _LEV
    sg = jnp.sign(jnp.sin(P["alpha"][:, 0]))[:, None, None]
    a1, a2, a3 = (P["a"][:, i][:, None, None] for i in (1, 2, 3))

    def sincos(qw, qf):
        return _sincos_poly(qw + W.offset[0]) + _planar_sincos(qf, P, pad=2, cs=_sincos_poly)

    zl = _wrist_axis_local(hand, W.d.dtype)

    def prep(tgt, mask, dtg):
        assert dtg is None
        return _wrist_affine(hand, tgt), mask.astype(tgt[0].dtype)

    def geometry(consts, sc):
        """Residual ``r'`` in the rotating basis, the target in frame 0 and the planar lever arms."""
        (ta, tb, tk), m = consts
        c, s = sc[0][None], sc[1][None]
        c1, s1, c2, s2, c3, s3, c4, s4 = sc[2:]
        t = tuple(c * ta[k] + s * tb[k] + tk[k] for k in range(3))
        u4, v4 = a3 * c4, a3 * s4
        u3, v3 = a2 * c3 + u4, a2 * s3 + v4
        u, v = a1 * c2 + u3, a1 * s2 + v3
        r = ((c1 * t[1] - s1 * t[0]) * -m, (u - (c1 * t[0] + s1 * t[1])) * m, (v - sg * t[2]) * m)
        return r, ((u, v), (u3, v3), (u4, v4))

    def cost_of(r):
        pos2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        return _fsum(pos2), _miss(pos2, tol)

    def init(consts, qw0, qf0):
        sc0 = sincos(qw0, qf0)
        return _init_state(qw0, qf0, sc0, *cost_of(geometry(consts, sc0)[0]))

    def newton(consts, qw, qf, sc, lam):
        (ta, tb, _), m = consts
        c, s = sc[0][None], sc[1][None]
        c1, s1 = sc[2], sc[3]
        r, levers = geometry(consts, sc)
        u = levers[0][0]
        rot = lambda x: (c1 * x[1] - s1 * x[0], c1 * x[0] + s1 * x[1], sg * x[2])          # -> (perp, r, z)
        mw = rot(tuple(s * ta[k] - c * tb[k] for k in range(3)))                          # z x (t - o)
        # z x r in the basis (e_perp, e_r, e_z), whose orientation is -sg: the cross product changes sign.
        zr = _cross(rot(zl), r)
        kap = tuple((mw[k] - sg * zr[k]) * m for k in range(3))                            # wrist column
        gf = [u * r[0]] + [u_k * r[2] - v_k * r[1] for u_k, v_k in levers]
        gw = _fsum(kap[0] * r[0] + kap[1] * r[1] + kap[2] * r[2])
        cww = _fsum(kap[0] * kap[0] + kap[1] * kap[1] + kap[2] * kap[2])
        held = lambda x, g, l, h: jnp.logical_or(jnp.logical_and(x <= l, g > 0), jnp.logical_and(x >= h, g < 0))
        fin = [jnp.logical_not(held(qf[i], gf[i], flo[i], fhi[i])).astype(qw.dtype) for i in range(4)]
        win = jnp.logical_not(held(qw, gw, lo[0], hi[0])).astype(qw.dtype)                # [S, R]
        lm_ = lam * lev
        al = fin[0] * u * u + lm_ + (1.0 - fin[0])                                          # abduction: a scalar
        # Flexion: M = lam I + P P^T over the free joints, P's columns (-v_k, u_k).
        w = fin[1:]
        m11 = lm_ + sum(wk * vk * vk for wk, (_, vk) in zip(w, levers))
        m22 = lm_ + sum(wk * uk * uk for wk, (uk, _) in zip(w, levers))
        m12 = -sum(wk * uk * vk for wk, (uk, vk) in zip(w, levers))
        cb = sum(w[i] * w[j] * (levers[i][0] * levers[j][1] - levers[j][0] * levers[i][1]) ** 2
                 for i in range(3) for j in range(i + 1, 3))
        det = lm_ * lm_ + lm_ * sum(wk * (uk * uk + vk * vk) for wk, (uk, vk) in zip(w, levers)) + cb
        idet = 1.0 / jnp.maximum(det, 1e-37)
        minv = lambda x: ((m22 * x[0] - m12 * x[1]) * idet, (m11 * x[1] - m12 * x[0]) * idet)
        rf, kf = (r[1], r[2]), (kap[1], kap[2])
        Mk, Mr = minv(kf), minv(rf)
        ia = fin[0] * u * u / al
        bab = ia * kap[0] * kap[0] + kf[0] * kf[0] + kf[1] * kf[1] - lm_ * (kf[0] * Mk[0] + kf[1] * Mk[1])
        bag = ia * kap[0] * r[0] + kf[0] * rf[0] + kf[1] * rf[1] - lm_ * (kf[0] * Mr[0] + kf[1] * Mr[1])
        sch = (cww * win + lm_ + (1.0 - win)) - win * _fsum(bab)
        dw = win * (_fsum(bag) - gw) / jnp.maximum(sch, 1e-12)
        kd = win * dw
        eta = (Mr[0] + Mk[0] * kd, Mr[1] + Mk[1] * kd)
        dqs = [-fin[0] * u * (r[0] + kap[0] * kd) / al] + [-wk * (uk * eta[1] - vk * eta[0])
                                                            for wk, (uk, vk) in zip(w, levers)]
        return jnp.clip(qw + dw, lo[0], hi[0]), tuple(jnp.clip(qf[i] + dqs[i], flo[i], fhi[i]) for i in range(4))

    def step(consts, st, live):
        qwn, qfn = newton(consts, st["qw"], st["qf"], st["sc"], st["lam"])
        scn = sincos(qwn, qfn)
        return _accept(st, qwn, qfn, scn, *cost_of(geometry(consts, scn)[0]), live)

    return _Kernel(prep, init, step)


def _coupled_normal_equations(rows, qw, qf, lam, wlo, whi, flo, fhi):
    """The damped normal equations of one coupled step, the active set applied (a held joint's row and column
    replaced by identity): ``(A {(i, j): [5, S, B]} the lower 4x4 finger blocks, bw 4 x [5, S, B] the
    finger-wrist coupling, cww [S, B] the wrist diagonal, gf 4 x [5, S, B] and gw [S, B] the gradients, fin 4 x
    and win the free-joint masks)``."""
    dt = qw.dtype
    lev = _LEV
    gf = [sum(sum(cols[i][k] * r[k] for k in range(3)) for r, cols, _ in rows) for i in range(4)]
    gw = sum(jnp.sum(cw[0] * r[0] + cw[1] * r[1] + cw[2] * r[2], axis=0) for r, _, cw in rows)
    # Active set (projected Gauss-Newton): a joint at a bound whose gradient points out of the box is held
    # this iteration (its row and column dropped), so the others take the Gauss-Newton step of the free
    # joints instead of a step that assumed the held joint would move and is clipped afterwards.
    held = lambda x, g, l, h: jnp.logical_or(jnp.logical_and(x <= l, g > 0), jnp.logical_and(x >= h, g < 0))
    fin = [jnp.logical_not(held(qf[i], gf[i], flo[i], fhi[i])).astype(dt) for i in range(4)]
    win = jnp.logical_not(held(qw, gw, wlo, whi)).astype(dt)                         # [S, B]
    A, bw, cww = {}, [0.0] * 4, 0.0
    for r, cols, cw in rows:
        for i in range(4):
            for j in range(i + 1):
                A[(i, j)] = A.get((i, j), 0.0) + sum(cols[i][k] * cols[j][k] for k in range(3))
            bw[i] = bw[i] + sum(cols[i][k] * cw[k] for k in range(3))             # coupling [5, S, B]
        cww = cww + jnp.sum(cw[0] * cw[0] + cw[1] * cw[1] + cw[2] * cw[2], axis=0)
    # Levenberg damping lam * lev * I (lev in m^2 per rad^2; the Jacobian's columns are lengths).
    for i in range(4):
        for j in range(i):
            A[(i, j)] = A[(i, j)] * fin[i] * fin[j]
        A[(i, i)] = A[(i, i)] * fin[i] + lam * lev + (1.0 - fin[i])
        bw[i] = bw[i] * fin[i] * win
        gf[i] = gf[i] * fin[i]
    gw = gw * win
    cww = cww * win + lam * lev + (1.0 - win)
    return A, bw, cww, gf, gw, fin, win


def _coupled_step_ldl(rows, qw, qf, lam, wlo, whi, flo, fhi):
    """``_coupled_step`` by one LDL^T factorization of each finger's 4x4 block (no square roots; one reciprocal
    per pivot) and the Schur complement on the wrist from the forward substitutions alone."""
    A, bw, cww, gf, gw, fin, win = _coupled_normal_equations(rows, qw, qf, lam, wlo, whi, flo, fhi)
    L, d, dinv = {}, [], []
    for j in range(4):
        dj = A[(j, j)]
        for k in range(j):
            dj = dj - L[(j, k)] * L[(j, k)] * d[k]
        d.append(jnp.maximum(dj, 1e-30))
        dinv.append(1.0 / d[j])
        for i in range(j + 1, 4):
            v = A[(i, j)]
            for k in range(j):
                v = v - L[(i, k)] * L[(j, k)] * d[k]
            L[(i, j)] = v * dinv[j]
    y, z = [], []
    for i in range(4):
        yi, zi = bw[i], gf[i]
        for k in range(i):
            yi = yi - L[(i, k)] * y[k]
            zi = zi - L[(i, k)] * z[k]
        y.append(yi)
        z.append(zi)
    s = cww - jnp.sum(sum(y[i] * y[i] * dinv[i] for i in range(4)), axis=0)
    rhs = -gw + jnp.sum(sum(y[i] * z[i] * dinv[i] for i in range(4)), axis=0)
    dw = rhs / jnp.maximum(s, 1e-12)
    u = [-(z[i] + y[i] * dw) * dinv[i] for i in range(4)]
    dq = [None] * 4
    for i in reversed(range(4)):
        v = u[i]
        for k in range(i + 1, 4):
            v = v - L[(k, i)] * dq[k]
        dq[i] = v
    qwn = jnp.clip(qw + dw, wlo, whi)
    qfn = tuple(jnp.clip(qf[i] + dq[i], flo[i], fhi[i]) for i in range(4))
    return qwn, qfn


def _coupled_step(rows, qw, qf, lam, wlo, whi, flo, fhi):
    """One damped projected Gauss-Newton step of the coupled problem, clipped to the box: ``qwn [S, B]``, 4 x
    ``qfn [5, S, B]``. ``rows``: ``(residual, finger columns, wrist column)`` triples (position, then direction)."""
    A, bw, cww, gf, gw, fin, win = _coupled_normal_equations(rows, qw, qf, lam, wlo, whi, flo, fhi)
    # Schur complement on the wrist: (cww - sum b^T A^-1 b) dw = -gw + sum b^T A^-1 gf.
    Ainv_b = _chol_solve(A, bw, 4)
    Ainv_g = _chol_solve(A, gf, 4)
    s = cww - jnp.sum(sum(bw[i] * Ainv_b[i] for i in range(4)), axis=0)
    rhs = -gw + jnp.sum(sum(bw[i] * Ainv_g[i] for i in range(4)), axis=0)
    dw = rhs / jnp.maximum(s, 1e-12)
    qwn = jnp.clip(qw + dw, wlo, whi)
    qfn = tuple(jnp.clip(qf[i] - (Ainv_g[i] + Ainv_b[i] * dw), flo[i], fhi[i]) for i in range(4))
    return qwn, qfn


def _run_pool(kernel, data, q, worst, iters, order, n, seeds, R, cap, tol, refill):
    """LM on rows ``order[:n]`` (the rest of ``order`` is padding), ``R`` at a time, each from its pose in ``q``
    plus the whole-hand ``seeds`` (``S = 1 + len(seeds)`` starts). A slot (row) is done when it is frozen (a start
    within ``tol / 10``) or at ``cap`` iterations; once ``ceil(refill * R)`` slots are done (all of them when the
    queue is empty), each done row's best start is written back to ``q`` / ``worst`` / ``iters`` and its slot
    takes the next row of the queue. ``refill=1`` runs the rows in chunks of ``R``. A row's iterations do not
    depend on its slot or on the other rows, so neither does its answer.

    Batch-minor throughout: ``data = (targets [3, 5, B], mask [5, B], dirs [3, 5, B] or None)``, ``q [21, B]``,
    rows gathered along the last axis, and the kernel sees ``S * R`` lanes of one start each (lane ``s * R + r``:
    start s of slot r), so every array it touches is contiguous along its lanes. (Gathering ``[B, ...]`` rows
    and transposing left XLA a strided layout inside the loop, 1.6x slower at 256 slots; ``[S, R]`` arrays of
    ``R = 32`` ran 1.6x slower than 256 lanes.) Returns the updated ``(q [21, B], worst [B], iters [B])``."""
    targets, mask, dirs = data
    B = q.shape[-1]
    S = 1 + seeds.shape[0]
    need = max(1, math.ceil(refill * R))
    seeds = [jnp.broadcast_to(x[:, None], (21, R)) for x in seeds]                      # S - 1 x [21, R]
    lanes = lambda x: jnp.tile(x, S)                                                     # [R] -> [S * R]
    per_row = lambda x: x[0].reshape(S, R)                                               # [1, S * R] -> [S, R]

    def load(rows, valid, q):
        take = lambda x: jnp.take(x, lanes(rows), axis=-1)
        consts = kernel.prep(tuple(x[:, None] for x in take(targets)), take(mask)[:, None],
                             None if dirs is None else tuple(x[:, None] for x in take(dirs)))
        q0 = jnp.concatenate([jnp.take(q, rows, axis=-1)] + seeds, -1)                 # [21, S * R]
        st = kernel.init(consts, q0[:1], tuple(q0[1 + i::4][:, None] for i in range(4)))
        idle = jnp.logical_or(jnp.logical_not(valid), jnp.logical_not(jnp.any(jnp.take(mask, rows, axis=-1), 0)))
        return consts, st, jnp.logical_or(idle, jnp.min(per_row(st["worst"]), 0) < 0.5)

    def live_of(c):
        return jnp.logical_and(jnp.logical_not(c["frozen"]), c["it"] < cap)

    def run_slots(c):
        """LM iterations until ``need`` slots are done, or all of them once the queue is empty."""
        consts, queue_empty = c["consts"], c["ptr"] >= n

        def iterate(s):
            live = live_of(s)
            st = kernel.step(consts, s["st"], lanes(live))
            return dict(st=st, it=s["it"] + live.astype(jnp.int32),
                        frozen=jnp.logical_or(s["frozen"], jnp.min(per_row(st["worst"]), 0) < 0.5))

        def keep_going(s):
            live = live_of(s)
            done = R - jnp.sum(live.astype(jnp.int32))
            return jnp.logical_and(jnp.any(live), jnp.logical_or(queue_empty, done < need))

        s = jax.lax.while_loop(keep_going, iterate, dict(st=c["st"], it=c["it"], frozen=c["frozen"]))
        return dict(c, **s)

    def best_starts(st):
        """Each slot's best start as ``q [21, R]``, ``worst [R]``: starts with every fingertip within ``tol``
        first, then the smallest objective (for an unreachable target: the closest pose in the least-squares
        sense, the objective LM minimized)."""
        ok = per_row(st["worst"]) < 7.5
        cost = jnp.where(jnp.logical_or(ok, jnp.logical_not(jnp.any(ok, 0))), per_row(st["cost"]), jnp.inf)
        lane = jnp.argmin(cost, axis=0) * R + jnp.arange(R)
        ql = jnp.concatenate([st["qw"]] + [st["qf"][k][f] for f in range(5) for k in range(4)], 0)   # [21, S * R]
        return jnp.take(ql, lane, axis=-1), jnp.take(st["worst"][0], lane)

    def refill_slots(c):
        live = live_of(c)
        qb, wb = best_starts(c["st"])
        dst = jnp.where(jnp.logical_and(c["valid"], jnp.logical_not(live)), c["rows"], B)   # finished rows
        q = c["q"].at[:, dst].set(qb, mode="drop")
        worst = c["worst"].at[dst].set(wb, mode="drop")
        iters = c["iters"].at[dst].add(c["it"], mode="drop")
        free = jnp.logical_not(live)
        idx = c["ptr"] + jnp.cumsum(free.astype(jnp.int32)) - 1
        valid = jnp.logical_and(free, idx < n)
        rows = order[jnp.minimum(idx, B - 1)]
        consts, st, frozen = load(rows, valid, q)
        pick = lambda a, b: jnp.where(free, a, b)
        pick_l = lambda a, b: jnp.where(lanes(free), a, b)
        return dict(ptr=c["ptr"] + jnp.sum(valid.astype(jnp.int32)), rows=pick(rows, c["rows"]),
                    valid=pick(valid, c["valid"]), consts=jax.tree.map(pick_l, consts, c["consts"]),
                    st=jax.tree.map(pick_l, st, c["st"]), frozen=pick(frozen, c["frozen"]),
                    it=jnp.where(free, 0, c["it"]), q=q, worst=worst, iters=iters)

    rows = order[jnp.minimum(jnp.arange(R), B - 1)]
    valid = jnp.arange(R) < n
    consts, st, frozen = load(rows, valid, q)
    c = dict(ptr=jnp.minimum(n, R).astype(jnp.int32), rows=rows, valid=valid, consts=consts, st=st, frozen=frozen,
             it=jnp.zeros((R,), jnp.int32), q=q, worst=worst, iters=iters)
    c = jax.lax.while_loop(lambda c: jnp.logical_or(c["ptr"] < n, jnp.any(live_of(c))),
                           lambda c: refill_slots(run_slots(c)), c)
    return c["q"], c["worst"], c["iters"]


COUPLED_IMPLS = ("auto", "planar", "local", "world")


def _platform_of(x) -> str:
    """The platform (``"cpu"``, ``"gpu"``, ...) of the device array ``x`` lives on; for a traced value, whose
    device the trace does not know, JAX's default backend."""
    if isinstance(x, jax.core.Tracer) or not hasattr(x, "devices"):
        return jax.default_backend()
    return next(iter(x.devices())).platform


def _coupled_settings(hand, impl, lanes, refill, planar, with_dirs, platform="cpu"):
    """``solve``'s ``coupled_impl`` / ``coupled_lanes`` / ``coupled_refill`` resolved and checked: the LM kernel
    (``COUPLED_IMPLS``; ``"auto"``: ``"planar"`` for the paper hand's finger structure without tip directions,
    else ``"local"``; both need a revolute wrist, else ``"world"``), the lanes (``None``: 256 where the targets
    live on a CPU (``platform``), where arrays of that size stay in the first-level cache, else 0) and the refill
    share."""
    if impl not in COUPLED_IMPLS:
        raise ValueError(f"coupled_impl must be one of {COUPLED_IMPLS}, got {impl!r}")
    revolute = hand.wrist.joint_types[0] == "revolute"
    if impl == "auto":
        impl = ("planar" if planar and not with_dirs else "local") if revolute else "world"
    if impl == "planar" and not (planar and not with_dirs and revolute):
        raise ValueError("coupled_impl='planar' needs closed-form (planar) fingers, a revolute wrist and no "
                         "tip_directions")
    if impl == "local" and not revolute:
        raise ValueError("coupled_impl='local' needs a revolute wrist")
    if lanes is None:
        lanes = 256 if platform == "cpu" else 0
    if int(lanes) < 0 or not 0 < refill <= 1:
        raise ValueError(f"need coupled_lanes >= 0 and 0 < coupled_refill <= 1; got {lanes}, {refill}")
    return impl, int(lanes), float(refill)


def _solve_coupled(hand, targets, mask, start, shift, num_seeds, max_iters, tol, planar, dirs, dir_weight,
                   impl="world", lanes=0, refill=1.0):
    """The coupled 21-joint solve (module docstring): a cascade of phases (``_PHASES``). Phase 1 runs every
    target from one start; each later phase takes the targets still above ``tol / 10`` and runs LM from their
    current pose plus ``starts - 1`` whole-hand Halton seeds. Each phase is one ``_run_pool``: ``lanes`` (static)
    LM lanes, ``lanes // starts`` rows at a time, refilled as rows finish (``refill``); ``lanes=0``: ``B / div``
    rows at a time, refilled when all are done (chunks). Each row's answer depends on that row only, so a batch
    equals its rows one by one. Returns ``q [B, 21]``, ``iters [B]`` (LM iterations, all phases)."""
    B = targets.shape[0]
    dt = targets.dtype
    kernel = {"planar": lambda: _kernel_planar(hand, tol), "local": lambda: _kernel_local(hand, planar, dir_weight, tol),
              "world": lambda: _kernel_world(hand, planar, dir_weight, tol)}[impl]()
    q = jnp.broadcast_to(start[:, None], (21, B))
    data = (jnp.transpose(targets, (2, 1, 0)), mask.T, None if dirs is None else jnp.transpose(dirs, (2, 1, 0)))
    worst = jnp.full((B,), jnp.inf, dt)
    iters = jnp.zeros((B,), jnp.int32)
    for k, (starts, its, div) in enumerate(_phases(num_seeds, max_iters)):
        if k == 0:
            order, n = jnp.arange(B), jnp.int32(B)
        else:
            todo = worst >= 0.5                                                       # not within tol / 10
            order, n = jnp.argsort(jnp.logical_not(todo), stable=True), jnp.sum(todo.astype(jnp.int32))
        seeds = _halton_seeds(hand, starts - 1, shift, dt) if starts > 1 else jnp.zeros((0, 21), dt)
        R = min(B, max(1, lanes // starts if lanes else -(-B // div)))
        q, worst, iters = _run_pool(kernel, data, q, worst, iters, order, n, seeds, R, its, tol,
                                    refill if lanes else 1.0)
    return q.T, iters


def _phases(num_seeds, max_iters):
    """``(starts, iterations, batch divisor)`` of each phase of the coupled solve."""
    return tuple((num_seeds if s is None else s, max_iters if i is None else i, d) for s, i, d in _PHASES)


@functools.partial(jax.jit, static_argnames=("num_seeds", "max_iters", "free_wrist", "planar", "coupled_impl",
                                             "coupled_lanes", "coupled_refill"))
def _solve_jit(hand, targets, key, mask, wrist, tol, dirs, dir_weight, num_seeds, max_iters, free_wrist, planar,
               coupled_impl="world", coupled_lanes=0, coupled_refill=1.0):
    dt = targets.dtype
    if free_wrist:
        start = (hand.lower + hand.upper) / 2
        q, iters = _solve_coupled(hand, targets, mask, start, jax.random.uniform(key, (21,), dt), num_seeds,
                                  max_iters, tol, planar, dirs, dir_weight, coupled_impl, coupled_lanes,
                                  coupled_refill)
        # Fingers not asked for rest at the limit-clipped zero pose (open hand), as with the wrist held.
        rest = jnp.clip(jnp.zeros((20,), dt), hand.fingers.lower.reshape(-1), hand.fingers.upper.reshape(-1))
        q = jnp.concatenate([q[:, :1], jnp.where(jnp.repeat(mask, 4, axis=1), q[:, 1:], rest)], -1)
        err = jnp.where(mask, jnp.linalg.norm(hand.fingertips(q) - targets, axis=-1), 0.0)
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


def _concrete(*xs) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in xs)


def _wrist_angles(wrist_target, B: int, dtype):
    """``[B]`` wrist angles (radians) of ``solve``'s ``wrist_target`` (None: zeros). Raises ValueError for a shape
    other than a scalar or ``[B]``, and, when the value is concrete (not under ``jit``), for NaN or inf, naming
    the value and rows."""
    if wrist_target is None:
        return jnp.zeros((B,), dtype)
    w = jnp.asarray(wrist_target, dtype)
    if w.ndim > 1 or (w.ndim == 1 and w.shape[0] != B):
        raise ValueError(f"wrist_target must be a scalar or [B] = [{B}] radians, got shape {tuple(w.shape)}")
    if _concrete(w) and not np.all(np.isfinite(np.asarray(w))):
        wn = np.asarray(w)
        rows = np.flatnonzero(~np.isfinite(wn))
        where = f"{float(wn)}" if wn.ndim == 0 else f"{wn[rows[0]]} at row(s) {rows[:8].tolist()}"
        raise ValueError(f"wrist_target contains NaN or inf ({where}): it must be finite radians")
    return jnp.broadcast_to(w, (B,))


def solve(hand: HandModel, fingertip_targets, key, *, fingers=None, wrist_target=None, free_wrist: bool | None = None,
          num_seeds: int = default_num_seeds, max_iters: int = 30, tol: float = 1e-3,
          tip_directions=None, direction_weight: float = 0.01, use_closed_form: bool = True,
          coupled_impl: str = "auto", coupled_lanes: int | None = None, coupled_refill: float = 0.25) -> IKResult:
    """Fingertip IK for a batch of targets (module docstring: algorithm and why it is fast).

    Two problems, chosen by ``wrist_target``::

        solve(hand, tips, key)                     # all 21 joints: the wrist is solved with the fingers
        solve(hand, tips, key, wrist_target=0.3)   # wrist held at 0.3 rad: five 4-joint problems (faster)

    Args:
      hand: ``HandModel`` (``paper_hand()``); targets are in its ``mount``'s parent frame (as ``hand.fk``).
      fingertip_targets: ``[B, 5, 3]`` float metres (thumb..little). Rows of fingers not selected are ignored.
      key: JAX PRNG key (randomizes the quasi-random seeds; same key -> same result).
      fingers: which fingertips to place: ``None`` (all), a list of names/indices, or a bool mask ``[5]`` /
        ``[B, 5]``. Unselected fingers are returned at the (clipped) zero pose.
      wrist_target: ``None`` (default): the wrist is unknown and solved for together with the fingers (the
        coupled 21-joint problem). A number or ``[B]`` array (radians, clipped to the wrist limits): the wrist is
        held at that angle and only the 20 finger joints are solved (what grasp planning does: its wrist comes
        from the approach direction).
      free_wrist: ``None`` (default) follows ``wrist_target`` (free if it is None). ``True`` forces the coupled
        solve (a ``wrist_target`` is then an error); ``False`` with ``wrist_target=None`` holds the wrist at 0,
        the default before the coupled solve became reliable.
      num_seeds: held wrist: seeds per (target, finger); coupled: whole-hand starts of the second phase (the
        first starts every target from the middle of the joint box). Static.
      max_iters: LM iteration cap (per phase in the coupled solve); static.
      tol: success threshold on the largest fingertip distance, metres.
      tip_directions: optional ``[B, 5, 3]`` unit vectors: desired fingertip orientation, as the direction of the
        tip frame's x axis (the distal segment's pointing direction), same frame as the targets. A soft
        objective: ``|p - t|^2 + direction_weight^2 |x_tip - d|^2`` (a 4-joint finger cannot meet 3 position
        and 2 direction constraints at once in general); success is still judged on position. Both problems.
      direction_weight: metres per unit of direction error (default 0.01: 1 rad of pointing error weighs like
        1 cm of position error).
      use_closed_form: use the closed-form finger FK/Jacobian when the fingers have the paper hand's structure
        (abduction then planar 3R; checked statically); False forces the generic D-H path (same answer).
      coupled_impl, coupled_lanes, coupled_refill: how the coupled solve runs (same steps; static; module
        docstring, ``_coupled_settings``): its LM iteration (``"auto"``, ``"planar"``, ``"local"``, ``"world"``),
        the LM lanes each phase keeps busy (``None``: 256 for targets on a CPU, else 0: chunks of ``batch / divisor``
        targets; ``"world"`` with 0 is the first implementation), the share of lanes free before a refill.
    Returns:
      ``IKResult`` (``.q [B, 21]``, ``.error [B]``, ``.success [B]``, ``.iterations [B]``, ``.finger_error``).
      ``q`` is always finite and within the limits. Under ``jit`` (values not checkable here), a row whose
      selected targets, tip directions or wrist angle hold NaN or inf comes back with ``success=False``,
      ``error = inf`` (``finger_error`` inf for its selected fingers) and the rest pose (every joint at the
      clipped zero); the other rows are unaffected.
    Raises:
      ValueError: targets not ``[B, 5, 3]``; NaN/inf in selected targets, tip directions or ``wrist_target``
        (checked when concrete, i.e. not under ``jit``); ``wrist_target`` not a scalar or ``[B]``; a
        ``wrist_target`` with ``free_wrist=True``; bad mask; bad sizes.
      TypeError: non-float targets; ``hand`` not a ``HandModel``.
    """
    if not isinstance(hand, HandModel):
        raise TypeError(f"hand must be a HandModel, got {type(hand).__name__}")
    t = jnp.asarray(fingertip_targets)
    if t.ndim != 3 or t.shape[1:] != (5, 3):
        raise ValueError(f"fingertip_targets must have shape [B, 5, 3], got {tuple(t.shape)}")
    if not jnp.issubdtype(t.dtype, jnp.floating):
        raise TypeError(f"fingertip_targets must be float metres, got dtype {t.dtype}")
    t = t.astype(hand.wrist.d.dtype)
    B = t.shape[0]
    mask = _finger_mask(fingers, B)
    if num_seeds < 1 or max_iters < 1 or not tol > 0:
        raise ValueError(f"need num_seeds >= 1, max_iters >= 1, tol > 0; got {num_seeds}, {max_iters}, {tol}")
    if free_wrist is None:
        free_wrist = wrist_target is None
    elif free_wrist and wrist_target is not None:
        raise ValueError("free_wrist=True solves the wrist; it cannot also be held at wrist_target (pass one)")
    free_wrist = bool(free_wrist)
    sel3 = mask[..., None]
    if _concrete(t, mask) and not np.all(np.isfinite(np.asarray(t)[np.asarray(sel3) & np.ones((1, 1, 3), bool)])):
        raise ValueError("fingertip_targets contain NaN or inf for a selected finger")
    bad_f = jnp.logical_and(mask, jnp.logical_not(jnp.all(jnp.isfinite(t), -1)))      # [B, 5]
    # Unselected or non-finite rows may hold anything; replace them so no NaN can enter the arithmetic.
    t = jnp.where(jnp.logical_and(mask, jnp.logical_not(bad_f))[..., None], t, 0.0)
    dirs = None
    if tip_directions is not None:
        dirs = jnp.asarray(tip_directions, t.dtype)
        if dirs.shape != t.shape:
            raise ValueError(f"tip_directions must have shape {tuple(t.shape)}, got {tuple(dirs.shape)}")
        if _concrete(dirs, mask) and not np.all(
                np.isfinite(np.asarray(dirs)[np.asarray(sel3) & np.ones((1, 1, 3), bool)])):
            raise ValueError("tip_directions contain NaN or inf for a selected finger")
        bad_f = jnp.logical_or(bad_f, jnp.logical_and(mask, jnp.logical_not(jnp.all(jnp.isfinite(dirs), -1))))
        dirs = jnp.where(jnp.logical_and(mask, jnp.logical_not(bad_f))[..., None], dirs,
                         jnp.array([1.0, 0.0, 0.0], t.dtype))
        dirs = dirs / jnp.maximum(jnp.linalg.norm(dirs, axis=-1, keepdims=True), 1e-12)
    w = _wrist_angles(wrist_target, B, t.dtype)
    bad_w = jnp.logical_not(jnp.isfinite(w))
    w = jnp.where(bad_w, 0.0, w)
    bad_f = jnp.logical_or(bad_f, jnp.logical_and(mask, bad_w[:, None]))
    planar = bool(_is_planar(hand.fingers)) if use_closed_form else False
    impl, lanes, refill = _coupled_settings(hand, coupled_impl, coupled_lanes, coupled_refill, planar,
                                            dirs is not None, _platform_of(t))
    res = _solve_jit(hand, t, key, mask, w, jnp.asarray(tol, t.dtype), dirs, jnp.asarray(direction_weight, t.dtype),
                     num_seeds=int(num_seeds), max_iters=int(max_iters), free_wrist=free_wrist, planar=planar,
                     coupled_impl=impl if free_wrist else "world", coupled_lanes=lanes, coupled_refill=refill)
    if _concrete(bad_f) and not np.any(np.asarray(bad_f)):
        return res
    return _flag_bad_rows(hand, res, mask, bad_f)


@jax.jit
def _flag_bad_rows(hand, res, mask, bad_f):
    """Rows with non-finite input (only possible under jit): rest pose, success False, error inf."""
    bad = jnp.any(bad_f, -1)
    rest = jnp.clip(jnp.zeros((21,), res.q.dtype), hand.lower, hand.upper)
    fe = jnp.where(bad[:, None], jnp.where(mask, jnp.inf, 0.0), res.finger_error)
    return IKResult(q=jnp.where(bad[:, None], rest, res.q), error=jnp.where(bad, jnp.inf, res.error),
                    success=jnp.logical_and(res.success, jnp.logical_not(bad)),
                    iterations=jnp.where(bad, 0, res.iterations), finger_error=fe,
                    direction_error=jnp.where(bad[:, None], 0.0, res.direction_error))

