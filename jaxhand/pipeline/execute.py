"""The chosen grasp run once more on MuJoCo's C engine, rendered (:func:`execute_grasp`)."""
from __future__ import annotations

import math

import mujoco
import numpy as np

from jaxhand import sim as _sim
from jaxhand.world import objects as _obj

__all__ = ["execute_grasp"]


def execute_grasp(hand, spec, pos, yaw, cand: _sim.GraspCandidates, vcfg: _sim.ValidationConfig, *,
                  frames: int = 6, frame_size=(360, 480), obstacles=(), static_boxes=()) -> dict:
    """Runs one candidate (``hand`` a ``HandModel`` and ``cand`` :class:`jaxhand.sim.GraspCandidates` ``[1]``, or
    ``hand`` the (right, left) pair and ``cand`` :class:`jaxhand.sim.BimanualCandidates` ``[1]``) once on MuJoCo's C
    engine on the given object (and ``obstacles``, ``(spec, pos,
    quat)`` of the other objects on the table; ``static_boxes``, ``[M, 6]`` fixed boxes) and renders ``frames``
    RGB frames evenly over the schedule (first and last included). The verdict comes from the same run, with
    the validation's criteria and checkpoint conventions (:meth:`jaxhand.sim.GraspValidator.run_c`), so it
    equals ``validate_c`` on that model.

    Returns: dict ``verdict`` (the validation fields of that run) and ``frames`` (list of uint8 [h, w, 3]).
    """
    v = _sim.GraspValidator(hand, spec, pos, _obj.yaw_quat(yaw), vcfg, obstacles=obstacles, static_boxes=static_boxes)
    m = v.model_c
    d = mujoco.MjData(m)
    ctrl = np.asarray(v.controls(cand), np.float64)[0]
    d.qpos[:] = np.asarray(v.initial_qpos(cand), np.float64)[0]
    ck = list(v.config.checkpoints)
    rec_q = np.zeros((len(ck), m.nq))
    rec_p = np.zeros(len(ck))
    vmax, reset = 0.0, False
    adrs = v._sensor_adrs
    out = []
    at = set(np.linspace(0, v.T - 1, frames).round().astype(int).tolist()) if frames > 0 else set()
    h, w = frame_size
    renderer = mujoco.Renderer(m, h, w) if frames > 0 else None
    cam_ = mujoco.MjvCamera()
    cam_.lookat[:] = np.asarray(pos, np.float64) + np.array([0.0, 0.0, 0.05])
    cam_.distance, cam_.azimuth, cam_.elevation = 0.55, 135.0, -25.0
    try:
        for t in range(v.T):
            if t in at:
                src = d
                if t == 0:
                    # body poses exist only after a forward pass (mj_step makes them for t > 0): render a
                    # forwarded copy, so the run itself stays bit-identical to the validation's
                    src = mujoco.MjData(m)
                    src.qpos[:] = d.qpos
                    mujoco.mj_forward(m, src)
                renderer.update_scene(src, cam_)
                out.append(renderer.render().copy())
            d.ctrl[:] = ctrl[t]
            mujoco.mj_step(m, d)
            # checkpoint k = state after k steps (recorded after step k); its contact sensor is computed by
            # step k + 1 at that state (as run_c reads rollout rows k - 1 and k)
            for i, c in enumerate(ck):
                if t + 1 == c:
                    rec_q[i] = d.qpos
                if t == c:     # the deepest of each hand's hand-object contacts
                    rec_p[i] = max([max(-d.sensordata[a + 1], 0.0) if d.sensordata[a] > 0 else 0.0 for a in adrs])
            vel = np.abs(d.qvel)
            vmax = max(vmax, float(vel.max())) if np.all(np.isfinite(vel)) else math.inf
            reset |= abs(d.time - (t + 1) * m.opt.timestep) > 0.5 * m.opt.timestep
    finally:
        if renderer is not None:
            renderer.close()
    bad = np.asarray(v._c_inputs(cand.checked())[2])
    records = dict(qpos=rec_q[None].astype(np.float32), penetration=rec_p[None].astype(np.float32),
                   max_speed=np.array([vmax], np.float32), reset=np.array([reset]), invalid=bad[:1])
    d = v.evaluate(records).numpy()
    verdict = {k: (bool(x[0]) if x.dtype == bool else float(x[0])) for k, x in d.items()}
    return {"verdict": verdict, "frames": out}
