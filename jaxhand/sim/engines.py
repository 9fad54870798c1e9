"""The two engines a validation runs on, behind one interface: ``run(cands) -> records`` of the checkpoint
states (``qpos [B, 3, nq]``, ``penetration [B, 3]``, ``max_speed [B]``, ``reset [B]``, ``invalid [B]``), the
input of :class:`~jaxhand.sim.verdict.Verdict`.

  :class:`MJXEngine`  ``jit(vmap(scan(mjx.step)))`` over the candidates, the schedule computed in-graph, on
                      MJX's JAX backend (engine ``"mjx"``) or on MuJoCo Warp (``impl="warp"``, engine ``"warp"``);
  :class:`CEngine`    MuJoCo's C engine: ``mujoco.rollout`` over chunks of candidates on all CPU threads, the
                      schedule precomputed (:func:`jaxhand.sim.schedule.controls`); or one candidate stepped
                      in Python (:meth:`CEngine.step_through`), e.g. to render it.

Both read checkpoint ``i`` as the state after ``i`` steps (see :mod:`jaxhand.sim.verdict`).
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from jaxhand.sim import cpu_cholesky as _cpu_cholesky
from jaxhand.sim import schedule as _schedule
from jaxhand.sim.model import ValidationModel

# MJX's batched Choleskys on the CPU: a loop of single-matrix LAPACK calls, not jaxlib 0.10's pool fan-out,
# which deadlocked a 2-core machine's validation (jaxhand.sim.cpu_cholesky)
_cpu_cholesky.install()

__all__ = ["MJXEngine", "CEngine", "IMPLS", "import_mjx", "cpu_device", "c_records", "constraint_rows_bound"]


def import_mjx():
    """``mujoco.mjx``, imported without the lines its optional Warp backend prints to stdout when NVIDIA Warp is
    not installed ("Failed to import warp: ..."): without it jaxhand runs MJX's JAX backend, and they are noise
    in a user's output. Anything else the import prints is passed on."""
    if "mujoco.mjx" in sys.modules:
        return sys.modules["mujoco.mjx"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        from mujoco import mjx
    rest = [ln for ln in buf.getvalue().splitlines()
            if not ln.startswith(("Failed to import warp:", "Failed to import mujoco_warp:"))]
    if rest:
        print("\n".join(rest))
    return mjx


def cpu_device():
    """The host CPU device (the C path's JAX helpers run there), or the default device if JAX hides it."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return jax.devices()[0]


def c_records(st, se, ck, adrs, nq, nv, expect, dt):
    """Checkpoint records of C rollouts: rollout ``state [n, T, nstate]`` and ``sensordata [n, T, ns]`` ->
    (qpos at the checkpoints [n, K, nq], hand-object penetration [n, K] (the deepest over the contact sensors
    at ``adrs``, one per hand), max |qvel| [n], reset [n])."""
    q = st[:, ck - 1, 1:1 + nq]
    pen = np.zeros(q.shape[:2])
    for adr in adrs:
        found = se[:, ck, adr] > 0
        pen = np.maximum(pen, np.where(found, np.maximum(-se[:, ck, adr + 1], 0.0), 0.0))
    vel = np.abs(st[:, :, 1 + nq:1 + nq + nv])
    vmax = np.where(np.isfinite(vel).all(axis=(1, 2)), vel.max(axis=(1, 2)), np.inf)
    reset = np.any(np.abs(st[:, :, 0] - expect) > 0.5 * dt, axis=1)
    return q, pen, vmax, reset


IMPLS = ("jax", "warp")


def _quiet_iteration_limit(mx):
    """The Warp model with the solver's "iterations limit reached" and "linesearch iterations limit reached"
    warnings off: the validation runs a fixed, small number of solver and line-search iterations by design
    (``ValidationConfig``; MuJoCo C runs the same limits silently), so Warp would print them every step (about
    two line-search warnings per step at batch 4096 on an H100). Its other overflow warnings (constraint and
    contact buffers) stay on."""
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

    o = mx.opt._impl
    return mx.replace(opt=mx.opt.replace(_impl=o.replace(
        warn_overflow=int(o.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS))))


def constraint_rows_bound(m: mujoco.MjModel, contacts: int) -> int:
    """An upper bound on the constraint rows of one candidate's step with at most ``contacts`` contacts: MuJoCo
    Warp's ``njmax`` (rows per world), which it allocates once; a step that makes more drops the rest (MuJoCo C
    sizes them per step). Each contact gives the rows of the model's largest ``condim`` (1 for frictionless;
    ``2 (condim - 1)`` on the pyramidal cone, ``condim`` on the elliptic one), plus one row per limited joint
    and tendon and per DOF with friction loss, and 6 per equality constraint. Warp's own guess ignores
    contacts: 64 rows for these models, while the cup's vessel of 13 convex parts makes up to 256 rows in C (63
    contacts, condim 3, pyramidal), and Warp then dropped rows on every candidate (69% unstable on an H100,
    ``experiments/results/archive/bench_sim_h100_s28_warp_cup.json``)."""
    if int(contacts) < 1:
        raise ValueError(f"contacts must be >= 1, got {contacts}")
    condim = max([int(m.geom_condim.max(initial=1))] + ([int(m.pair_dim.max())] if m.npair else []))
    elliptic = m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    per_contact = 1 if condim == 1 else (condim if elliptic else 2 * (condim - 1))
    other = (int(np.count_nonzero(m.jnt_limited)) + int(np.count_nonzero(m.tendon_limited))
             + int(np.count_nonzero(m.dof_frictionloss > 0)) + 6 * int(m.neq))
    return int(contacts) * per_contact + other


class MJXEngine:
    """MJX runs of a :class:`~jaxhand.sim.model.ValidationModel`.

    Args:
      vm: the validation model.
      impl: MJX's backend: ``"jax"`` (XLA) or ``"warp"`` (MuJoCo Warp's kernels behind MJX's interface;
        needs ``warp-lang``, the project's ``warp`` extra). The same controls, checkpoints and records.
      contacts_per_world: Warp only: contact slots per candidate. MuJoCo Warp keeps one contact list for all
        candidates of a call (``vmap`` rows are its worlds), sized ``rows * contacts_per_world``; a step that
        finds more contacts than that drops some, so :meth:`run` returns ``contact_overflow`` and
        :meth:`raise_on_overflow` (which the validators call after each run) raises on it.
      constraints_per_world: Warp only: constraint rows per candidate (Warp's ``njmax``); ``None``:
        :func:`constraint_rows_bound` of ``contacts_per_world`` contacts. A step that makes more drops rows,
        so :meth:`run` returns ``constraint_overflow`` and :meth:`raise_on_overflow` raises on it.
    Raises ValueError for an unknown ``impl``, ``contacts_per_world < 1`` or ``constraints_per_world < 1``.
    """

    def __init__(self, vm: ValidationModel, impl: str = "jax", contacts_per_world: int = 96,
                 constraints_per_world: Optional[int] = None):
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        if int(contacts_per_world) < 1:
            raise ValueError(f"contacts_per_world must be >= 1, got {contacts_per_world}")
        if constraints_per_world is not None and int(constraints_per_world) < 1:
            raise ValueError(f"constraints_per_world must be >= 1, got {constraints_per_world}")
        self.vm = vm
        self.impl = impl
        self.name = "mjx" if impl == "jax" else "warp"
        self.contacts_per_world = int(contacts_per_world)
        self.constraints_per_world = (constraint_rows_bound(vm.model, self.contacts_per_world)
                                      if constraints_per_world is None else int(constraints_per_world))
        self._model = None

    @property
    def model(self):
        """The MJX model (built on first use, then cached). Built under ``jax.ensure_compile_time_eval`` so
        that a first use inside a ``jit`` / ``shard_map`` trace still caches concrete device arrays, not that
        trace's tracers (which would leak into every later call).

        Raises: RuntimeError if the build still produced tracers (nothing is cached then)."""
        if self._model is None:
            mjx = import_mjx()
            with jax.ensure_compile_time_eval():
                mx = mjx.put_model(self.vm.model, impl=self.impl)
                if self.impl == "warp":
                    mx = _quiet_iteration_limit(mx)
            if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(mx)):
                raise RuntimeError("GraspValidator.mjx_model was built inside a JAX trace and holds tracers; "
                                   "touch validator.mjx_model once outside jit / shard_map first")
            self._model = mx
        return self._model

    def _penetration(self, d, world, rows, naconmax, obj_g, hand_g):
        """``(penetration, contact overflow, constraint overflow)`` of this row's step just taken: the depth
        (metres, >= 0) of its deepest hand-object contact. MJX's JAX backend keeps each row's own contacts.
        MuJoCo Warp keeps one list for every world of the call (entries below ``nacon``, each marked with its
        world) that every row of the ``vmap`` sees whole; the deepest contact of each of the ``rows`` worlds is
        one segment maximum over that list, which does not depend on the row and so runs once per step (a
        per-row filter of the list would cost rows x naconmax per step), and the row takes its own. Warp flags a
        world whose constraint rows exceeded ``njmax`` in its ``overflow`` bits."""
        def hand_object(g1, g2):
            return (jnp.isin(g1, obj_g) & jnp.isin(g2, hand_g)) | (jnp.isin(g2, obj_g) & jnp.isin(g1, hand_g))

        if self.impl == "jax":
            con = d._impl.contact
            no = jnp.zeros((), bool)
            return jnp.max(jnp.where(hand_object(con.geom1, con.geom2), -con.dist, 0.0), initial=0.0), no, no
        from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType

        w = d._impl
        n = jnp.reshape(w.nacon, ())
        ho = (jnp.arange(w.contact__dist.shape[0]) < n) & hand_object(w.contact__geom[:, 0], w.contact__geom[:, 1])
        deepest = jax.ops.segment_max(jnp.where(ho, -w.contact__dist, 0.0), jnp.where(ho, w.contact__worldid, 0),
                                      num_segments=rows)
        rows_over = jnp.any((w.overflow & int(OverflowType.NEFC)) != 0)
        return jnp.maximum(deepest[world], 0.0), n > naconmax, rows_over

    def rollout_one(self, mx, c1, qpos_object=None, force=None, *, world=0, rows=1, naconmax=None):
        """One candidate's rollout on MJX model ``mx``: ``(qpos [K, nq], penetration [K], max |qvel|,
        contact overflow, constraint overflow)`` at the checkpoints. ``qpos_object`` ``[7]`` (optional): the
        object's initial free-joint pose instead of the model's; ``force``: the disturbance magnitude instead of
        this object's; ``world``, ``rows`` and ``naconmax`` (Warp): this row's index, the call's rows and its
        contact slots (see the class)."""
        mjx = import_mjx()
        vm, lay = self.vm, self.vm.layout
        ck = jnp.asarray(vm.config.checkpoints, jnp.int32)
        obj_g, hand_g = jnp.asarray(vm.object_geoms), jnp.asarray(vm.hand_geoms)
        force = vm.force if force is None else force
        if self.impl == "jax":
            d = mjx.make_data(mx)
        else:
            naconmax = int(naconmax or self.contacts_per_world)
            d = mjx.make_data(vm.model, impl="warp", naconmax=naconmax, njmax=self.constraints_per_world)
        q0 = _schedule.initial_qpos(lay, vm.config, c1)
        if qpos_object is not None:
            q0 = q0.at[lay.q_object].set(qpos_object)
        d = d.replace(qpos=q0.astype(d.qpos.dtype))
        nq = d.qpos.shape[0]

        def body(carry, i):
            d, rec_q, rec_p, vmax, over, rows_over = carry
            qpre = d.qpos
            ctrl = _schedule.controls_at(lay, vm.config, c1, i.astype(jnp.float32), force)
            d = mjx.step(mx, d.replace(ctrl=ctrl.astype(d.ctrl.dtype)))
            pen, overflow, rows_overflow = self._penetration(d, world, rows, naconmax, obj_g, hand_g)
            hit = i == ck                                           # [K]
            rec_q = jnp.where(hit[:, None], qpre[None, :], rec_q)
            rec_p = jnp.where(hit, pen, rec_p)
            v = jnp.max(jnp.abs(d.qvel))
            vmax = jnp.where(jnp.isfinite(v), jnp.maximum(vmax, v), jnp.inf)
            return (d, rec_q, rec_p, vmax, over | overflow, rows_over | rows_overflow), None

        K = len(vm.config.checkpoints)
        init = (d, jnp.zeros((K, nq), d.qpos.dtype), jnp.zeros((K,), d.qpos.dtype), jnp.zeros((), d.qpos.dtype),
                jnp.zeros((), bool), jnp.zeros((), bool))
        (d, rec_q, rec_p, vmax, over, rows_over), _ = jax.lax.scan(body, init, jnp.arange(vm.T, dtype=jnp.int32))
        return rec_q, rec_p, vmax, over, rows_over

    def run(self, mx, c, per_row=(), rollout=None):
        """Records of checked candidates ``c`` ``[B]`` on MJX model ``mx`` (traceable; callers jit it).

        ``rollout(mx, c1, *row, world=, rows=, naconmax=)`` (default :meth:`rollout_one`) runs one candidate with
        its rows of the ``per_row`` arrays (each ``[B, ...]``), e.g. a model and an initial pose per object
        hypothesis, and passes the keywords (the row's place in Warp's shared contact list; unused on the JAX
        backend) on to :meth:`rollout_one`."""
        c, invalid = _schedule.sanitize(c)
        rows = c.batch_size
        rollout = self.rollout_one if rollout is None else rollout
        naconmax = rows * self.contacts_per_world
        rec_q, rec_p, vmax, over, rows_over = jax.vmap(
            lambda mx, c1, w, *r: rollout(mx, c1, *r, world=w, rows=rows, naconmax=naconmax),
            in_axes=(None, 0, 0) + (0,) * len(per_row))(mx, c, jnp.arange(rows, dtype=jnp.int32), *per_row)
        return dict(qpos=rec_q, penetration=rec_p, max_speed=vmax, reset=jnp.zeros(rec_p.shape[0], bool),
                    invalid=invalid, contact_overflow=over, constraint_overflow=rows_over)

    def raise_on_overflow(self, records: dict) -> None:
        """RuntimeError naming the buffer (contacts or constraint rows) Warp overflowed on some candidate of a
        :meth:`run`'s ``records``, and the engine field that sizes it; nothing on the JAX backend (which keeps
        every row's contacts) or inside a trace."""
        if self.impl == "jax":
            return
        for key, what, field, size in (
                ("contact_overflow", "contacts than its", "contacts_per_world", self.contacts_per_world),
                ("constraint_overflow", "constraint rows than its", "constraints_per_world",
                 self.constraints_per_world)):
            over = records[key]
            if not isinstance(over, jax.core.Tracer) and bool(np.any(np.asarray(over))):
                n = int(np.count_nonzero(np.asarray(over)))
                raise RuntimeError(f"MuJoCo Warp made more {what} {size} per candidate on {n} of "
                                   f"{np.asarray(over).size} candidates: raise "
                                   f"GraspValidator.engines['warp'].{field}")


class CEngine:
    """MuJoCo C runs of a :class:`~jaxhand.sim.model.ValidationModel` (its ``model_c``, with the contact
    sensors); the schedule's controls come from one jitted JAX function on the host CPU."""

    name = "c"

    def __init__(self, vm: ValidationModel):
        self.vm = vm
        self._inputs_fn = None
        self.last_timing = None

    def inputs(self, c):
        """``(controls [B, T, nu], initial qpos [B, nq], invalid [B])`` float32 / bool of checked candidates
        ``c`` (:func:`jaxhand.sim.schedule.controls`; jitted once per batch size)."""
        if self._inputs_fn is None:
            vm = self.vm
            self._inputs_fn = jax.jit(lambda c: _schedule.controls(vm.layout, vm.config, c, vm.force))
        return self._inputs_fn(c)

    def initial_state(self, m=None) -> np.ndarray:
        """``[nstate]`` float64 full physics state of model ``m`` (default this model's) at rest."""
        m = self.vm.model_c if m is None else m
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        st0 = np.zeros(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, mujoco.MjData(m), st0, spec)
        return st0

    def records_of(self, state, sensordata) -> tuple:
        """``(qpos [n, K, nq], penetration [n, K], max |qvel| [n], reset [n])`` of rollout outputs
        ``state [n, T, nstate]`` and ``sensordata [n, T, ns]`` (:func:`c_records`)."""
        m = self.vm.model_c
        expect = (np.arange(1, self.vm.T + 1) * m.opt.timestep)[None]
        return c_records(state, sensordata, np.asarray(self.vm.config.checkpoints), self.vm.layout.sensors, m.nq,
                         m.nv, expect, m.opt.timestep)

    def run(self, c, nthread: Optional[int] = None, chunk: int = 1024) -> dict:
        """Records of checked candidates ``c`` (on the CPU device) through ``mujoco.rollout`` with ``nthread``
        threads (default: all CPUs), ``chunk`` candidates per rollout call (bounds the state buffers: chunk x T
        x nstate float64; the last chunk is padded so the controls compile once). ``last_timing``: seconds of
        the rollouts and of the rest."""
        from mujoco import rollout

        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        m, T, K = self.vm.model_c, self.vm.T, len(self.vm.config.checkpoints)
        nthread = (os.cpu_count() or 1) if nthread is None else int(nthread)
        B = c.batch_size
        st0 = self.initial_state()
        out_q, out_p = np.zeros((B, K, m.nq)), np.zeros((B, K))
        vmax, reset, invalid = np.zeros(B), np.zeros(B, bool), np.zeros(B, bool)
        datas = [mujoco.MjData(m) for _ in range(max(nthread, 1))]
        n = min(chunk, B)
        state, sens = np.empty((n, T, st0.size)), np.empty((n, T, m.nsensordata))
        t_prep = t_sim = 0.0
        with rollout.Rollout(nthread=nthread) as r:
            for b0 in range(0, B, n):
                t0 = time.perf_counter()
                b1 = min(B, b0 + n)
                k = b1 - b0
                with jax.default_device(cpu_device()):
                    ctrl, qpos0, bad = self.inputs(c[np.minimum(np.arange(b0, b0 + n), B - 1)])
                invalid[b0:b1] = np.asarray(bad)[:k]
                init = np.tile(st0, (k, 1))
                init[:, 1:1 + m.nq] = np.asarray(qpos0, np.float64)[:k]
                st, se = state[:k], sens[:k]
                t1 = time.perf_counter()
                r.rollout(m, datas, init, np.asarray(ctrl, np.float64)[:k], state=st, sensordata=se)
                t2 = time.perf_counter()
                out_q[b0:b1], out_p[b0:b1], vmax[b0:b1], reset[b0:b1] = self.records_of(st, se)
                t_prep += (t1 - t0) + (time.perf_counter() - t2)
                t_sim += t2 - t1
        self.last_timing = dict(rollout=t_sim, io=t_prep)
        return dict(qpos=out_q.astype(np.float32), penetration=out_p.astype(np.float32),
                    max_speed=vmax.astype(np.float32), reset=reset, invalid=invalid)

    def rollout_models(self, models, init, ctrl, nthread: Optional[int] = None) -> tuple:
        """One ``mujoco.rollout`` call over rows on their own models (``models`` [n] MjModels of this model's
        sizes, ``init`` [n, nstate], ``ctrl`` [n, T, nu] float64): ``(state, sensordata)``."""
        from mujoco import rollout

        nthread = (os.cpu_count() or 1) if nthread is None else int(nthread)
        with rollout.Rollout(nthread=nthread) as r:
            return r.rollout(models, [mujoco.MjData(self.vm.model_c) for _ in range(max(nthread, 1))], init, ctrl)

    def step_through(self, c1, on_step: Optional[Callable] = None) -> dict:
        """One checked candidate ``c1`` ``[1]`` stepped in Python with ``mj_step`` (bit-identical to its
        rollout), calling ``on_step(t, data)`` before step ``t`` (e.g. to render it). Returns its records."""
        vm = self.vm
        m = vm.model_c
        with jax.default_device(cpu_device()):
            ctrl, qpos0, bad = (np.asarray(x) for x in self.inputs(c1))
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(qpos0, np.float64)[0]
        ctrl = np.asarray(ctrl, np.float64)[0]
        ck = list(vm.config.checkpoints)
        rec_q, rec_p = np.zeros((len(ck), m.nq)), np.zeros(len(ck))
        vmax, reset = 0.0, False
        for t in range(vm.T):
            if on_step is not None:
                on_step(t, d)
            d.ctrl[:] = ctrl[t]
            mujoco.mj_step(m, d)
            # checkpoint k = state after k steps (recorded after step k); its contact sensor is computed by
            # step k + 1 at that state (as the rollout's rows k - 1 and k)
            for i, c in enumerate(ck):
                if t + 1 == c:
                    rec_q[i] = d.qpos
                if t == c:     # the deepest of each hand's hand-object contacts
                    rec_p[i] = max([max(-d.sensordata[a + 1], 0.0) if d.sensordata[a] > 0 else 0.0
                                    for a in vm.layout.sensors])
            vel = np.abs(d.qvel)
            vmax = max(vmax, float(vel.max())) if np.all(np.isfinite(vel)) else math.inf
            reset |= abs(d.time - (t + 1) * m.opt.timestep) > 0.5 * m.opt.timestep
        return dict(qpos=rec_q[None].astype(np.float32), penetration=rec_p[None].astype(np.float32),
                    max_speed=np.array([vmax], np.float32), reset=np.array([reset]), invalid=bad[:1])
