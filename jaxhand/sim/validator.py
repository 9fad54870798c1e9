"""Batched grasp validation of the D-H hand on one object: MJX (``jit(vmap(scan(mjx.step)))``) and MuJoCo's C
engine (``mujoco.rollout``, multi-threaded) on the same candidates, controls and steps.

:class:`GraspValidator` puts the pieces together: the model and its layout by name
(:mod:`jaxhand.sim.model`), the control schedule (:mod:`jaxhand.sim.schedule`), the two engines behind one
interface (:mod:`jaxhand.sim.engines`) and the verdict (:mod:`jaxhand.sim.verdict`, which documents the success
criteria). Nothing raises for a bad or unstable candidate; shape / type errors of the inputs raise at the
boundary.

Two hands (``GraspValidator((right, left), ...)``, :class:`jaxhand.planning.BimanualCandidates`): both hands on
their own mounts in one model (qpos: right mount 6 + hand 21, left mount 6 + hand 21, object 7, obstacles;
ctrl: right 28, left 28, disturbance 3), on the same schedule. Used for the two-palm clamps of
:mod:`jaxhand.planning.bimanual` (the seed's Figure 9 b).
"""
from __future__ import annotations

import functools
import time
from typing import Optional

import jax
import numpy as np

from jaxhand.planning.candidates import BimanualCandidates, GraspCandidates
from jaxhand.sim import schedule as _schedule
from jaxhand.sim.config import ValidationConfig, check_engine
from jaxhand.sim.engines import IMPLS, CEngine, MJXEngine, cpu_device
from jaxhand.sim.model import ValidationModel
from jaxhand.sim.verdict import ValidationResult, Verdict

__all__ = ["GraspValidator"]


class GraspValidator:
    """Validation of grasp candidates on one object, in MJX and in MuJoCo C.

    Args:
      hand: ``HandModel`` (identity mount); or ``(right, left)`` for grasps with both hands at once, whose
        candidates are then :class:`BimanualCandidates` (both hands follow one schedule; the verdict's
        displacement is the larger of the object's displacements in either hand, the penetration the deepest
        of either hand's contacts, the table check covers both hands).
      spec: ``ObjectSpec`` of the object.
      object_pos: ``[3]`` object position (world); default: resting upright on the table at the origin.
      object_quat: optional ``[4]`` (w, x, y, z).
      config: :class:`ValidationConfig`; mjcf_config: ``MJCFConfig`` of the hand.
      obstacles: other objects on the table (see :func:`jaxhand.sim.model.validation_spec`); their free joints
        follow the object's in qpos. Default none. static_boxes: fixed boxes ``[M, 6]`` (ditto).

    Attributes:
      vm (the :class:`~jaxhand.sim.model.ValidationModel`), engines (``{"mjx": MJXEngine, "c": CEngine}``),
      verdict (:class:`~jaxhand.sim.verdict.Verdict`); from the model: config, hand (the first hand), hands
      (all), spec, ``mjspec`` / ``mjspec_c`` (MJX / C variants), ``model`` / ``model_c`` (MjModel), ``layout``,
      ``T`` (steps), ``nu``, ``q_object`` (the object's qpos slice), object_body, object_geoms, hand_geoms,
      object_mass, force, object_z0; ``mjx_model`` (created on first MJX use); ``last_c_timing``.

    Raises:
      ValueError: as :func:`jaxhand.sim.model.validation_spec`.
    """

    def __init__(self, hand, spec, object_pos=None, object_quat=None, config: ValidationConfig | None = None,
                 mjcf_config=None, obstacles=(), static_boxes=()):
        self.vm = vm = ValidationModel(hand, spec, object_pos, object_quat, config, mjcf_config, obstacles,
                                       static_boxes)
        self.config, self.hands, self.hand, self.spec = vm.config, vm.hands, vm.hands[0], vm.spec
        self.mjcf_config, self.prefixes, self.layout, self.T = vm.mjcf_config, vm.prefixes, vm.layout, vm.T
        self.object_pos, self.obstacles, self.static_boxes = vm.object_pos, vm.obstacles, vm.static_boxes
        self.mjspec, self.mjspec_c, self.model, self.model_c = vm.mjspec, vm.mjspec_c, vm.model, vm.model_c
        self.nu, self.q_object = vm.model.nu, vm.layout.q_object
        self.object_body, self.object_geoms, self.hand_geoms = vm.object_body, vm.object_geoms, vm.hand_geoms
        self.object_mass, self.force, self.object_z0 = vm.object_mass, vm.force, vm.object_z0
        self.verdict = Verdict(vm)
        self.engines = {"mjx": MJXEngine(vm), "c": CEngine(vm), "warp": MJXEngine(vm, impl="warp")}
        self._mjx_fn = {}
        self._eval_fn = None
        self.last_c_timing = None

    def checked(self, cands):
        """``cands.checked()``, of the kind this model's hands take (:class:`GraspCandidates` for one hand,
        :class:`BimanualCandidates` for two). Raises TypeError / ValueError for the wrong kind or shapes."""
        want = GraspCandidates if len(self.hands) == 1 else BimanualCandidates
        if not isinstance(cands, want):
            raise TypeError(f"a validator with {len(self.hands)} hand(s) takes {want.__name__}, got "
                            f"{type(cands).__name__}")
        return cands.checked()

    def controls(self, cands):
        """``[B, T, nu]`` float32 controls of the whole schedule (the C engine's input; MJX computes the same
        values step by step in-graph). Non-finite candidates get the stand-in's controls."""
        return self.engines["c"].inputs(self.checked(cands))[0]

    def initial_qpos(self, cands):
        """``[B, nq]`` float32 initial joint values (mounts at the approach start, fingers at ``q_pre``)."""
        return self.engines["c"].inputs(self.checked(cands))[1]

    @property
    def mjx_model(self):
        """The MJX model (:attr:`jaxhand.sim.engines.MJXEngine.model`: built on first use, outside any trace)."""
        return self.engines["mjx"].model

    # -- engines -----------------------------------------------------------------------------------------
    def mjx_engine(self, impl: str) -> MJXEngine:
        """The MJX engine of backend ``impl`` ("jax": ``engines["mjx"]``, "warp": ``engines["warp"]``)."""
        if impl not in IMPLS:
            raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
        return self.engines["mjx" if impl == "jax" else "warp"]

    def _mjx_run(self, mx, c, impl="jax"):
        records = self.mjx_engine(impl).run(mx, c)
        return records, self.verdict(records)

    def run_mjx(self, cands, impl: str = "jax"):
        """Simulate in MJX (one jit(vmap(scan)) per batch size, compiled once and cached), on MJX's JAX backend
        (``impl="jax"``) or on MuJoCo Warp (``"warp"``, what ``run(cands, "warp")`` calls).

        Returns:
          ``(records, ValidationResult)``; records: ``qpos [B, 3, nq]`` at the checkpoints, ``penetration
          [B, 3]``, ``max_speed [B]``, ``reset [B]`` (always False), ``invalid [B]``, ``contact_overflow [B]``,
          ``constraint_overflow [B]`` (False on the JAX backend; on Warp either overflow raises, outside a trace).
        Raises:
          ValueError / TypeError: bad candidate shapes or types (:class:`BimanualCandidates` for two hands), an
            unknown ``impl``.
          RuntimeError: Warp's contact list overflowed (raise ``engines["warp"].contacts_per_world``) or a
            candidate's step made more constraint rows than Warp allocated (``constraints_per_world``).
        """
        engine = self.mjx_engine(impl)
        c = self.checked(cands)
        if impl not in self._mjx_fn:
            self._mjx_fn[impl] = jax.jit(functools.partial(self._mjx_run, impl=impl))
        records, res = self._mjx_fn[impl](engine.model, c)
        engine.raise_on_overflow(records)
        return records, res

    def run_c(self, cands: GraspCandidates, nthread: Optional[int] = None, chunk: int = 1024):
        """Simulate on MuJoCo's C engine through ``mujoco.rollout`` with ``nthread`` threads (default: all
        CPUs), ``chunk`` candidates per rollout call (bounds the state buffers: chunk x T x nstate float64).

        Returns:
          ``(records, ValidationResult)`` as :meth:`run_mjx` (``reset`` flags MuJoCo's automatic reset).
        Raises:
          ValueError / TypeError: bad candidate shapes or types, chunk < 1.
        """
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        t_start = time.perf_counter()
        cpu = cpu_device()
        with jax.default_device(cpu):
            c = jax.device_put(self.checked(cands), cpu)
        engine = self.engines["c"]
        records = engine.run(c, nthread=nthread, chunk=chunk)
        res = self.evaluate_on_cpu(records)
        self.last_c_timing = dict(total=time.perf_counter() - t_start, **engine.last_timing)
        return records, res

    def run(self, cands, engine: str = "mjx"):
        """``(records, ValidationResult)`` on ``engine``: "mjx" (:meth:`run_mjx`), "c" (:meth:`run_c`) or
        "warp" (:meth:`run_mjx` on MuJoCo Warp)."""
        runs = {"mjx": self.run_mjx, "c": self.run_c, "warp": lambda c: self.run_mjx(c, impl="warp")}
        return runs[check_engine(engine)](cands)

    def validate(self, cands, engine: str = "mjx") -> ValidationResult:
        """Verdicts ``[B]`` on ``engine``: "mjx", "c" or "warp"."""
        return self.run(cands, engine)[1]

    def validate_mjx(self, cands: GraspCandidates) -> ValidationResult:
        """MJX verdicts ``[B]`` (see :meth:`run_mjx`)."""
        return self.run_mjx(cands)[1]

    def validate_c(self, cands: GraspCandidates, nthread: Optional[int] = None, chunk: int = 1024):
        """MuJoCo C verdicts ``[B]`` (see :meth:`run_c`)."""
        return self.run_c(cands, nthread=nthread, chunk=chunk)[1]

    def step_through(self, cand, on_step=None) -> tuple:
        """One candidate ``[1]`` run once on MuJoCo C, stepped in Python (:meth:`CEngine.step_through`; e.g. to
        render it with ``on_step(t, data)``): ``(records, ValidationResult)``, equal to :meth:`run_c`'s."""
        records = self.engines["c"].step_through(self.checked(cand), on_step)
        return records, self.evaluate(records)

    def warm_c(self, batch_size: int, chunk: int = 1024) -> None:
        """Compile the C path's JAX helpers (controls per chunk, verdicts per batch) for these sizes, so that
        a following :meth:`run_c` of ``batch_size`` candidates times only the engine (benchmarks)."""
        if batch_size < 1 or chunk < 1:
            raise ValueError(f"batch_size and chunk must be >= 1, got {batch_size}, {chunk}")
        n = min(chunk, batch_size)
        z = lambda *s: np.zeros(s, np.float32)  # noqa: E731
        dummy = _schedule.whole([GraspCandidates(
            wrist_pos=z(n, 3), wrist_quat=z(n, 4) + np.array([1, 0, 0, 0], np.float32),
            approach=z(n, 3) + np.array([0, 0, -1], np.float32), q_pre=z(n, 21), q_close=z(n, 21))
            for _ in self.hands])
        K = len(self.config.checkpoints)
        rec = dict(qpos=z(batch_size, K, self.model.nq), penetration=z(batch_size, K), max_speed=z(batch_size),
                   reset=np.zeros(batch_size, bool), invalid=np.zeros(batch_size, bool))
        cpu = cpu_device()
        with jax.default_device(cpu):
            jax.block_until_ready(self.engines["c"].inputs(jax.device_put(dummy, cpu)))
        self.evaluate_on_cpu(rec)

    # -- verdict -----------------------------------------------------------------------------------------
    def evaluate(self, records, object_z0=None, obstacle_xy0=None) -> ValidationResult:
        """Verdicts from checkpoint records (:class:`jaxhand.sim.verdict.Verdict`). JAX; jit-able.

        Args:
          records: dict with ``qpos [B, 3, nq]``, ``penetration [B, 3]``, ``max_speed [B]``, ``reset [B]``,
            ``invalid [B]`` (as returned by :meth:`run_mjx` / :meth:`run_c`).
          object_z0: optional ``[B]`` initial object heights (metres; rows simulated on other object
            hypotheses, :class:`jaxhand.sim.RobustValidator`); default this model's.
          obstacle_xy0: optional ``[B, n_obstacles, 2]`` initial obstacle positions (world xy, metres; rows
            with obstacles at other places); default this model's.
        """
        return self.verdict(records, object_z0, obstacle_xy0)

    def evaluate_on_cpu(self, records, object_z0=None, obstacle_xy0=None) -> ValidationResult:
        """:meth:`evaluate`, jitted once, on the host CPU (where the C engine's records are), waited for."""
        if self._eval_fn is None:
            self._eval_fn = jax.jit(self.verdict)
        cpu = cpu_device()
        with jax.default_device(cpu):
            return jax.block_until_ready(self._eval_fn(jax.device_put(records, cpu), object_z0, obstacle_xy0))

    def hand_lowest_z(self, qpos):
        """``[...]`` lowest z (world) of the hands' capsules (fingers and palm) from joint values ``qpos [...,
        nq]``, by the D-H FK of ``jaxhand.kinematics.hand`` (:meth:`jaxhand.sim.verdict.Verdict.hand_lowest_z`)."""
        return self.verdict.hand_lowest_z(qpos)
