"""The scene the validation simulates, as perception sees it (:class:`SceneModel`): the target's object
hypotheses, the perceived neighbours grown by a collision padding (:func:`padded`) and optionally shifted per
hypothesis (:func:`jittered`), and static boxes where the depth shows something no perceived object explains."""
from __future__ import annotations

import dataclasses

import numpy as np

from jaxhand.perception import localize as _loc
from jaxhand.perception import occupancy as _occ
from jaxhand.perception import targets as _targets
from jaxhand.world import objects as _obj

__all__ = ["SceneModel", "model_scene", "footprint", "jittered", "padded"]


@dataclasses.dataclass(frozen=True)
class SceneModel:
    """What the validation simulates around the target.

    Attributes:
      target: the target's ``LocalizedObject``.
      hypotheses: K ``(ObjectSpec, pos [3], yaw)`` of the target (:func:`jaxhand.perception.localize.hypotheses`;
        the perceived object first).
      obstacles: the perceived neighbours ``(spec, pos, quat)`` grown by ``obstacle_margin`` (validation).
      perceived: the same neighbours as perceived (execution on the perceived scene).
      static: ``[M, 6]`` static boxes (centre, half sizes; metres) of unexplained depth.
    """

    target: object
    hypotheses: list
    obstacles: list
    perceived: list
    static: np.ndarray


def model_scene(depth, intr, T, seen, settings) -> SceneModel:
    """The :class:`SceneModel` of a perceived frame: ``seen`` the perception stage's output (localized
    detections, target, fits), ``settings`` the frame's :class:`jaxhand.pipeline.config.FrameSettings`."""
    cfg = settings.config
    lo = seen.located[seen.target]
    obstacles = (_targets.perceived_obstacles(seen.located, seen.target, seen.records, seen.fits, seen.relabel_as)
                 if settings.obstacles else [])
    static = np.zeros((0, 6))
    if settings.occupancy:
        keep_out = [footprint(lo.spec, lo.position)] + [footprint(sp, p) for sp, p, _ in obstacles]
        static = _occ.unexplained_boxes(depth, intr, T, settings.table_z, lo.position[:2], keep_out)
    hyps = _loc.hypotheses(lo, settings.hypotheses, np.random.default_rng([int(cfg.seed), 7]),
                           vary_size=settings.vary_size)
    return SceneModel(target=lo, hypotheses=hyps, obstacles=padded(obstacles, cfg.obstacle_margin),
                      perceived=obstacles, static=static)


def footprint(spec, pos) -> tuple:
    """``(xy, r, top_z)`` of an object's vertical bounding cylinder, visual parts (a cup's handle) included."""
    e = _obj.object_half_extents(spec, visual=True)
    return (np.asarray(pos, np.float64)[:2], float(np.hypot(e[0], e[1])), float(pos[2] + e[2]))


def jittered(obstacles: list, sigma: float, rng: np.random.Generator, target) -> list:
    """The obstacles ``(spec, pos, quat)`` each moved by a horizontal offset drawn from N(0, sigma^2) per axis
    (clipped at 2 sigma), for validating among neighbours whose exact place is uncertain. A draw that would
    bring its bounding cylinder into the target's (``target = (spec, pos)``) or another obstacle's, closer than
    the perceived scene has them, is drawn again (up to 8 times, then the obstacle stays put): a simulation must
    not start with bodies inside each other."""
    feet = [footprint(sp, p) for sp, p, _ in obstacles]
    t_xy, t_r, _ = footprint(*target)
    out = []
    for i, (spec, pos, quat) in enumerate(obstacles):
        xy, r, _ = feet[i]
        new = np.asarray(pos, np.float64)
        for _ in range(8):
            d = np.clip(rng.normal(0.0, sigma, 2), -2 * sigma, 2 * sigma)
            c = xy + d
            # apart by the bounding cylinders, or at least no closer than the perceived scene put them
            clear = np.linalg.norm(c - t_xy) >= min(r + t_r, np.linalg.norm(xy - t_xy)) and all(
                np.linalg.norm(c - f[0]) >= min(r + f[1], np.linalg.norm(xy - f[0]))
                for j, f in enumerate(feet) if j != i)
            if clear:
                new = new + np.array([d[0], d[1], 0.0])
                break
        out.append((spec, new, quat))
    return out


def padded(obstacles: list, margin: float) -> list:
    """Obstacles ``(spec, pos, quat)`` grown by ``margin`` (:func:`jaxhand.world.objects.inflated`), each body
    raised by what its half height grew so that it still stands on the table."""
    out = []
    for spec, pos, quat in obstacles:
        big = _obj.inflated(spec, margin)
        dz = _obj.object_half_height(big) - _obj.object_half_height(spec)
        out.append((big, np.asarray(pos, np.float64) + np.array([0.0, 0.0, dz]), quat))
    return out
