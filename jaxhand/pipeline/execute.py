"""The chosen grasp run once more on MuJoCo's C engine, rendered (:func:`execute_grasp`)."""
from __future__ import annotations

import mujoco
import numpy as np

from jaxhand import sim as _sim
from jaxhand.world import objects as _obj

__all__ = ["execute_grasp", "FrameRecorder"]


class FrameRecorder:
    """Renders the simulation at chosen steps (``on_step(t, data)`` of
    :meth:`jaxhand.sim.GraspValidator.step_through`) from a fixed camera looking at ``target`` ``[3]``; the RGB
    frames (uint8 ``[h, w, 3]``) collect in ``frames``. Close it (or use it as a context manager)."""

    def __init__(self, model, steps, target, size=(360, 480)):
        self.model, self.steps, self.frames = model, set(steps), []
        self.renderer = mujoco.Renderer(model, *size) if self.steps else None
        self.camera = mujoco.MjvCamera()
        self.camera.lookat[:] = np.asarray(target, np.float64) + np.array([0.0, 0.0, 0.05])
        self.camera.distance, self.camera.azimuth, self.camera.elevation = 0.55, 135.0, -25.0

    def __call__(self, t: int, data) -> None:
        if t not in self.steps:
            return
        src = data
        if t == 0:
            # body poses exist only after a forward pass (mj_step makes them for t > 0): render a forwarded
            # copy, so the run itself stays bit-identical to the validation's
            src = mujoco.MjData(self.model)
            src.qpos[:] = data.qpos
            mujoco.mj_forward(self.model, src)
        self.renderer.update_scene(src, self.camera)
        self.frames.append(self.renderer.render().copy())

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def execute_grasp(hand, spec, pos, yaw, cand, vcfg: _sim.ValidationConfig, *, frames: int = 6,
                  frame_size=(360, 480), obstacles=(), static_boxes=()) -> dict:
    """Runs one candidate (``hand`` a ``HandModel`` and ``cand`` :class:`jaxhand.planning.GraspCandidates`
    ``[1]``, or ``hand`` the (right, left) pair and ``cand`` :class:`jaxhand.planning.BimanualCandidates` ``[1]``)
    once on MuJoCo's C engine on the given object (and ``obstacles``, ``(spec, pos, quat)`` of the other objects on
    the table; ``static_boxes``, ``[M, 6]`` fixed boxes) and renders ``frames`` RGB frames evenly over the
    schedule (first and last included). The verdict comes from the same run, with the validation's criteria and
    checkpoint conventions (:meth:`jaxhand.sim.GraspValidator.step_through`), so it equals ``validate_c`` on that
    model.

    Returns: dict ``verdict`` (the validation fields of that run) and ``frames`` (list of uint8 [h, w, 3]).
    """
    v = _sim.GraspValidator(hand, spec, pos, _obj.yaw_quat(yaw), vcfg, obstacles=obstacles, static_boxes=static_boxes)
    steps = np.linspace(0, v.T - 1, frames).round().astype(int).tolist() if frames > 0 else []
    with FrameRecorder(v.model_c, steps, pos, frame_size) as rec:
        _, res = v.step_through(cand, rec)
    verdict = {k: (bool(x[0]) if x.dtype == bool else float(x[0])) for k, x in res.numpy().items()}
    return {"verdict": verdict, "frames": rec.frames}
