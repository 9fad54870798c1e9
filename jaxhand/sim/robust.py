"""Validation of grasp candidates on K hypotheses of one object at once (candidates x hypotheses in one batched
call), for choosing the grasp that holds across what one view of the object cannot pin down."""
from __future__ import annotations

import functools
import time
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.planning.candidates import GraspCandidates
from jaxhand.sim.config import ValidationConfig, check_engine
from jaxhand.sim.engines import cpu_device
from jaxhand.sim.validator import GraspValidator
from jaxhand.sim.verdict import ValidationResult

__all__ = ["RobustValidator"]


class RobustValidator:
    """Validation of B candidates on K hypotheses of the same object at once (``K * B`` rollouts in one
    batched call), for choosing the grasp that holds across the perception's uncertainty.

    Args:
      hand: ``HandModel`` (identity mount), or ``(right, left)`` (:class:`GraspValidator`).
      hypotheses: K >= 1 tuples ``(ObjectSpec, pos [3], quat [4] | None)`` of one object (same kind; e.g.
        :func:`jaxhand.perception.localize.hypotheses`); hypothesis 0 is the nominal one.
      config, mjcf_config, obstacles, static_boxes: as :class:`GraspValidator` (the same for every
        hypothesis).
      hypothesis_obstacles: optional K obstacle lists, one per hypothesis, replacing ``obstacles`` (e.g. the
        neighbours at jittered poses); MuJoCo C only (MJX runs every row on hypothesis 0's model).

    Engines:
      C (:meth:`run_c`): one ``mujoco.rollout`` call over ``K * B`` rows, row ``k * B + b`` on hypothesis
        ``k``'s own MjModel (size, mass, friction and pose may all differ).
      MJX (:meth:`run_mjx`): one ``jit(vmap(scan(mjx.step)))`` over the ``K * B`` rows on hypothesis 0's
        compiled model, with the object's mass, inertia, friction, initial pose and disturbance force set per
        row; so the hypotheses must share hypothesis 0's geometry (sizes), else ``ValueError``. It compiles
        once per ``K * B``.

    Attributes: ``validators`` (one :class:`GraspValidator` per hypothesis), ``K``.

    Raises: ValueError for no hypotheses, mixed kinds, or models of different sizes.
    """

    def __init__(self, hand, hypotheses, config: ValidationConfig | None = None, mjcf_config=None,
                 obstacles=(), static_boxes=(), hypothesis_obstacles=None):
        hyps = [tuple(h) + (None,) * (3 - len(h)) for h in hypotheses]
        if not hyps:
            raise ValueError("need at least one object hypothesis")
        kinds = {h[0].kind for h in hyps}
        if len(kinds) != 1:
            raise ValueError(f"hypotheses must be of one object kind, got {sorted(kinds)}")
        if hypothesis_obstacles is not None and len(hypothesis_obstacles) != len(hyps):
            raise ValueError(f"hypothesis_obstacles needs one obstacle list per hypothesis ({len(hyps)}), "
                             f"got {len(hypothesis_obstacles)}")
        per = [obstacles] * len(hyps) if hypothesis_obstacles is None else list(hypothesis_obstacles)
        self.per_hypothesis_obstacles = hypothesis_obstacles is not None
        self.validators = [GraspValidator(hand, s, p, q, config, mjcf_config, o, static_boxes)
                           for (s, p, q), o in zip(hyps, per)]
        self.K = len(self.validators)
        v0 = self.validators[0]
        self.config, self.T = v0.config, v0.T
        for v in self.validators[1:]:
            if (v.model_c.nq, v.model_c.nv, v.model_c.nu, v.model_c.nsensordata) != \
                    (v0.model_c.nq, v0.model_c.nv, v0.model_c.nu, v0.model_c.nsensordata):
                raise ValueError("object hypotheses give validation models of different sizes")
        self.object_z0 = np.array([v.object_z0 for v in self.validators], np.float32)
        self.force = np.array([v.force for v in self.validators], np.float32)
        self._mjx_fn = {}
        self._eval_fn = None
        self.last_c_timing = None

    def _reshape(self, res: ValidationResult, B: int) -> ValidationResult:
        return jax.tree.map(lambda x: jnp.reshape(x, (self.K, B)), res)

    def _obstacle_xy0(self, B: int) -> np.ndarray:
        """``[K * B, n, 2]`` each row's initial obstacle positions (its hypothesis's obstacles)."""
        return np.repeat(np.stack([v.vm.obstacle_xy0 for v in self.validators]), B, axis=0)

    def run_c(self, cands: GraspCandidates, nthread: Optional[int] = None):
        """All ``K * B`` rollouts in one ``mujoco.rollout`` call (threads: ``nthread``, default all CPUs).

        Returns: ``(records, ValidationResult)``; records as :meth:`GraspValidator.run_c` with ``K * B`` rows
        (hypothesis-major), verdict fields shaped ``[K, B]``.
        """
        t_start = time.perf_counter()
        v0 = self.validators[0]
        engine = v0.engines["c"]
        cpu = cpu_device()
        with jax.default_device(cpu):
            c = jax.device_put(v0.checked(cands), cpu)
            ctrl, qpos0, bad = engine.inputs(c)
        B, K = c.batch_size, self.K
        ctrl, qpos0 = np.asarray(ctrl, np.float64), np.asarray(qpos0, np.float64)
        st0 = engine.initial_state()
        o, nq = v0.layout.object_qpos, v0.model_c.nq
        ctrls, inits, models = [], [], []
        for v in self.validators:
            ck_ = ctrl.copy()
            # the disturbance is per kilogram of this hypothesis (the same float32 value its own controls have)
            d = v.layout.disturb_ctrl
            ck_[..., d:d + 3] = np.sign(ck_[..., d:d + 3]) * np.float64(np.float32(v.force))
            q = qpos0.copy()
            q[:, o:] = v.model_c.qpos0[o:]        # this hypothesis's object (and the obstacles) at rest
            init = np.tile(st0, (B, 1))
            init[:, 1:1 + nq] = q
            ctrls.append(ck_)
            inits.append(init)
            models += [v.model_c] * B
        t1 = time.perf_counter()
        st, se = engine.rollout_models(models, np.concatenate(inits), np.concatenate(ctrls), nthread)
        t2 = time.perf_counter()
        q, pen, vmax, reset = engine.records_of(st, se)
        records = dict(qpos=q.astype(np.float32), penetration=pen.astype(np.float32),
                       max_speed=vmax.astype(np.float32), reset=reset, invalid=np.tile(np.asarray(bad), K))
        res = v0.evaluate_on_cpu(records, np.repeat(self.object_z0, B), self._obstacle_xy0(B))
        self.last_c_timing = dict(total=time.perf_counter() - t_start, rollout=t2 - t1)
        return records, self._reshape(res, B)

    def validate_c(self, cands: GraspCandidates, nthread: Optional[int] = None) -> ValidationResult:
        """MuJoCo C verdicts ``[K, B]`` (see :meth:`run_c`)."""
        return self.run_c(cands, nthread=nthread)[1]

    # -- MJX ---------------------------------------------------------------------------------------------
    def mjx_rows(self):
        """Per-hypothesis object parameters for MJX rows: (qpos of the object's free joint [K, 7], dict of the
        object's model rows [K, ...] (mass, inertia, inverse weights, disturbance motor ranges, geom
        friction), force [K]).

        Raises: ValueError when a hypothesis's object geometry differs from hypothesis 0's."""
        v0 = self.validators[0]
        m0, ob, og = v0.model, v0.object_body, v0.object_geoms
        for v in self.validators[1:]:
            m = v.model
            if not (np.allclose(m.geom_size[og], m0.geom_size[og]) and np.allclose(m.geom_pos[og], m0.geom_pos[og])
                    and m.nmeshvert == m0.nmeshvert and np.allclose(m.mesh_vert, m0.mesh_vert)):
                raise ValueError("MJX hypotheses must share the nominal object's geometry (sample them with "
                                 "vary_size=False); only mass, friction and pose may differ")
        qo = np.stack([v.model.qpos0[v0.q_object] for v in self.validators])
        dofs, d = v0.layout.object_dofs, v0.layout.disturb_ctrl
        # mass-dependent model constants as well: the inverse weights set the contacts' softness (MuJoCo's
        # constraint regularization), the disturbance motors' range scales with the mass
        rows = dict(body_mass=np.array([v.model.body_mass[ob] for v in self.validators]),
                    body_inertia=np.stack([v.model.body_inertia[ob] for v in self.validators]),
                    body_invweight0=np.stack([v.model.body_invweight0[ob] for v in self.validators]),
                    dof_invweight0=np.stack([v.model.dof_invweight0[dofs] for v in self.validators]),
                    actuator_ctrlrange=np.stack([v.model.actuator_ctrlrange[d:d + 3] for v in self.validators]),
                    geom_friction=np.stack([v.model.geom_friction[og] for v in self.validators]))
        return qo, rows, self.force

    def _mjx_run(self, mx, c, qo, rows, force, impl="jax"):
        v0 = self.validators[0]
        engine = v0.mjx_engine(impl)
        d = v0.layout.disturb_ctrl
        where = dict(body_mass=v0.object_body, body_inertia=v0.object_body, body_invweight0=v0.object_body,
                     dof_invweight0=v0.layout.object_dofs, actuator_ctrlrange=slice(d, d + 3),
                     geom_friction=jnp.asarray(v0.object_geoms))

        def one(mx, c1, qo1, r1, force1, **place):
            mx1 = mx.replace(**{k: getattr(mx, k).at[where[k]].set(r1[k].astype(getattr(mx, k).dtype))
                                for k in r1})
            return engine.rollout_one(mx1, c1, qpos_object=qo1, force=force1, **place)

        return engine.run(mx, c, per_row=(qo, rows, force), rollout=one)

    def run_mjx(self, cands: GraspCandidates, impl: str = "jax"):
        """All ``K * B`` rollouts in one MJX call (see the class docstring), on MJX's JAX backend (``impl="jax"``)
        or on MuJoCo Warp (``"warp"``).

        Returns: ``(records, ValidationResult)`` as :meth:`run_c`.
        Raises: ValueError when the hypotheses differ in geometry; as :meth:`GraspValidator.run_mjx`.
        """
        if self.per_hypothesis_obstacles:
            raise ValueError("per-hypothesis obstacles need the C engine (MJX runs every row on hypothesis 0's "
                             "model)")
        v0 = self.validators[0]
        c = v0.checked(cands)
        B, K = c.batch_size, self.K
        qo, rows, force = self.mjx_rows()
        rep = lambda x: jnp.asarray(np.repeat(x, B, axis=0), jnp.float32)  # noqa: E731
        c_all = type(c).concatenate([c] * K)
        engine = v0.mjx_engine(impl)
        if impl not in self._mjx_fn:
            self._mjx_fn[impl] = jax.jit(functools.partial(self._mjx_run, impl=impl))
        records = self._mjx_fn[impl](engine.model, c_all, rep(qo), jax.tree.map(rep, rows), rep(force))
        engine.raise_on_overflow(records)
        if self._eval_fn is None:
            self._eval_fn = jax.jit(v0.verdict)
        res = self._eval_fn(records, jnp.asarray(np.repeat(self.object_z0, B)), jnp.asarray(self._obstacle_xy0(B)))
        return records, self._reshape(res, B)

    def validate_mjx(self, cands: GraspCandidates, impl: str = "jax") -> ValidationResult:
        """MJX verdicts ``[K, B]`` (see :meth:`run_mjx`)."""
        return self.run_mjx(cands, impl)[1]

    def validate(self, cands: GraspCandidates, engine: str = "mjx") -> ValidationResult:
        """Verdicts ``[K, B]`` on ``engine``: "mjx" (:meth:`validate_mjx`), "c" (:meth:`validate_c`) or "warp"
        (:meth:`validate_mjx` on MuJoCo Warp)."""
        runs = {"mjx": self.validate_mjx, "c": self.validate_c, "warp": lambda c: self.validate_mjx(c, "warp")}
        return runs[check_engine(engine)](cands)
