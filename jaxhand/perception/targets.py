"""Which detection to grasp, and which boxes are the other objects on the table.

:func:`choose_target`: among the detections of the target class, those whose measured height
and top width fit that class (:func:`jaxhand.perception.localize.plausible`) come first (the detector sometimes boxes a
ball as a cube), and among them one inside the class's own size ranges before one inside the widened ranges
only, then the best score; if none fits, a detection of another class that fits the target and not its own
label is taken, unless another box on the same object fits that box's own label (the object is then
explained as something else); failing that, a detection of the target class scoring between
``target_score_threshold`` and ``score_threshold`` that fits; failing that, one of another class in that score band that fits the target and
not its own label. A detection of the target class whose measured size contradicts the class is never taken
(the run reports the target absent, naming those detections).

:func:`perceived_obstacles`: the other localized objects, one per physical object (boxes on one object grouped
by :func:`same_object`), each modelled with its best-scoring label whose geometry fits.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from jaxhand.perception import localize as _loc
from jaxhand.world import camera as cam
from jaxhand.world import objects as _obj

__all__ = ["listed", "localize_detections", "choose_target", "same_object", "perceived_obstacles"]


def listed(dets: list, score_threshold: float) -> list:
    """Indices of the detections the pipeline considers: score >= ``score_threshold``, a graspable class."""
    return [i for i, d in enumerate(dets) if d["score"] >= score_threshold and d["class_name"] in _obj.CLASSES]


def localize_detections(indices, dets: list, boxes, depth, intr: cam.Intrinsics, T_world_cam, table_z: float):
    """Detections ``indices`` localized as their labels, and a function localizing any box as another class.

    Args: ``dets`` records (a box that cannot be placed gets ``localization_error``), ``boxes [n, 4]`` xyxy
    pixels, the z-depth image, its intrinsics and camera pose, the table height (metres).

    Returns: ``(located, relabel_as)``: ``{index: LocalizedObject}`` and ``relabel_as(index, kind)`` ->
    ``LocalizedObject`` or None when the box has too few depth readings (what :func:`choose_target` takes).
    """
    located = {}
    for i in indices:
        try:
            located[i] = _loc.localize(dets[i]["class_name"], boxes[i], depth, intr, T_world_cam, table_z=table_z)
        except ValueError as e:  # too few depth readings in this box: the object cannot be placed
            dets[i]["localization_error"] = str(e)

    def relabel_as(i, kind):
        try:
            return _loc.relabel(kind, boxes[i], depth, intr, T_world_cam, table_z=table_z)
        except ValueError:
            return None

    return located, relabel_as


def choose_target(dets: list, located: dict, target: Optional[str], relabel_as, score_threshold: float = 0.3,
                  target_score_threshold: float = 0.1) -> tuple[Optional[int], dict]:
    """The detection to grasp (module docstring, "Target choice").

    Args:
      dets: detection records (``class_name``, ``score``); the ones re-localized as the target are updated in
        place (``relabelled_as`` / ``low_score_target`` marks and the new localization).
      located: ``{index: LocalizedObject}`` of the listed detections (updated in place like ``dets``).
      target: class name, or None for any graspable class.
      relabel_as: ``(index, kind) -> LocalizedObject | None``, detection ``index`` localized as ``kind``.
      score_threshold, target_score_threshold: as :class:`PipelineConfig`.

    Returns: ``(index or None, fits)``; ``fits[i]``: whether detection i's geometry fits its (new) label.

    Ranking within the pool: a geometry inside the class's own size ranges (:func:`jaxhand.perception.localize.plausible`
    with ``tol=0``) before one that only fits the widened ranges, then the score. Why: the detector gives a can
    a high cup score when its height and width sit just outside a cup's (a can boxed as cup 0.69 would be
    grasped while a true cup scored 0.59).
    """
    fits = {i: _loc.plausible(lo) for i, lo in located.items()}

    def _fits_own(i):
        """Whether detection ``i`` (listed or not) fits its own label; unlocalizable boxes count as fitting."""
        if i in fits:
            return fits[i]
        lo = relabel_as(i, dets[i]["class_name"]) if dets[i]["class_name"] in _obj.CLASSES else None
        return lo is None or _loc.plausible(lo)

    if target is None:
        pool = [i for i in located if fits[i]] or list(located)
    else:
        named = [i for i in located if dets[i]["class_name"] == target]
        pool = [i for i in named if fits[i]]

        def as_target(idx, **mark):
            """Detections ``idx`` localized as the target class; those that fit it replace their entries."""
            found = {i: lo_t for i in idx if (lo_t := relabel_as(i, target)) is not None and _loc.plausible(lo_t)}
            for i, lo_t in found.items():
                located[i], fits[i] = lo_t, True
                dets[i].update(lo_t.to_dict(), **mark)
            return list(found)

        if not pool:
            # another label whose geometry contradicts it but fits the target (e.g. a cube boxed as a ball),
            # unless another box on the same object fits its own label (not the target's): that object is
            # explained, and one of its boxes measured small is not the target (a can boxed twice as "can",
            # once measured 4.3 cm wide, fits a cup and would outscore the true cup). Checked with
            # experiments/pipeline/target_choice_eval.py; its cost: a cup's "can" box that fits a can as well as a cup
            # (7.3 cm wide, 9.4 cm tall) is explained as a can.
            explained = {j for j in located if fits[j] and dets[j]["class_name"] != target}
            pool = as_target([i for i in located if i not in named and not fits[i]
                              and not any(j != i and same_object(located[i], located[j]) for j in explained)],
                             relabelled_as=target)
        low = [i for i, d in enumerate(dets) if target_score_threshold <= d["score"] < score_threshold]
        if not pool:
            # the named class below the listing threshold, confirmed by the depth
            pool = as_target([i for i in low if dets[i]["class_name"] == target], low_score_target=True)
        if not pool:
            # another label below the listing threshold whose box fits the target (and so not its own label)
            pool = as_target([i for i in low if dets[i]["class_name"] != target and not _fits_own(i)],
                             relabelled_as=target, low_score_target=True)
        # A named box whose depth contradicts the class is not taken: on 479 scenes of five seeds
        # (experiments/pipeline/target_choice_eval.py) all 8 such choices lay 3.6-19 cm from any true object of the class.
    if not pool:
        return None, fits
    strict = {i: _loc.plausible(located[i], tol=0.0) for i in pool}
    return max(pool, key=lambda i: (strict[i], dets[i]["score"])), fits


def _radius(lo) -> float:
    """Largest horizontal half extent of a localized object (metres)."""
    return float(np.max(_obj.object_half_extents(lo.spec)[:2]))


def same_object(a, b) -> bool:
    """Whether two localized boxes are on one physical object: their centres lie within the larger of the two
    objects' radii (horizontally; soft-NMS leaves overlapping boxes of different classes on one object)."""
    return bool(np.linalg.norm(a.position[:2] - b.position[:2]) < max(_radius(a), _radius(b)))


def perceived_obstacles(located: dict, target: int, dets: list, fits: dict, relabel=None) -> list:
    """The other localized objects as validation obstacles ``(spec, pos, quat)``, one per physical object.

    Detections are taken in score order; one whose centre lies within the larger of the two objects' radii of
    the target or of an object already found is another box on that object (soft-NMS leaves overlapping boxes
    of different classes on one object) and joins it. Each object is then modelled with its highest-scoring
    label whose measured geometry fits that class (``fits``: :func:`jaxhand.perception.localize.plausible`), as the
    target is: a wrong neighbour shape (a bowl modelled as a cup, a cube as a ball) lets grasps pass in the
    validation that hit the real neighbour. If no label of the object fits, ``relabel(i, kind)`` (a
    :class:`jaxhand.perception.localize.LocalizedObject` of detection ``i`` as ``kind``, or None) is tried for the other
    classes in :data:`jaxhand.world.objects.CLASSES` order and the first that fits is used; else the top label."""
    leads, groups = [located[target]], [None]       # group None: boxes on the target itself
    for i in sorted(located, key=lambda i: -dets[i]["score"]):
        if i == target:
            continue
        lo = located[i]
        near = [k for k, ld in enumerate(leads) if same_object(lo, ld)]
        if near:
            if groups[near[0]] is not None:
                groups[near[0]].append(i)
            continue
        leads.append(lo)
        groups.append([i])
    out = []
    for g in groups[1:]:
        pick = next((located[i] for i in g if fits.get(i, True)), None)
        if pick is None and relabel is not None:
            tried = {located[i].kind for i in g}
            for kind in _obj.CLASSES:
                lo_k = None if kind in tried else relabel(g[0], kind)
                if lo_k is not None and _loc.plausible(lo_k):
                    pick = lo_k
                    break
        pick = located[g[0]] if pick is None else pick
        out.append((pick.spec, pick.position, _obj.yaw_quat(pick.yaw)))
    return out
