"""A bottle's axis chosen among the caps its box holds, by which upright bottle explains the box (host-side NumPy).

:func:`jaxhand.perception.depth.estimate_from_box` takes the depth region that best matches a box and its highest
band. A bottle's box, widened so a detector box that cuts the cap still holds it, often holds another bottle too:
a taller one behind whose cap is the highest point, one in front whose region matches the box better than the
partly hidden bottle's own, or two caps at one height that share a band (its midrange then lies between them).
But a bottle is the tallest class (18-22 cm; nothing else reaches 15 cm above the table), its cap is a small flat
disc at its top, and its body is a vertical cylinder of radius 3.0-3.5 cm: so

  1. every cap in the box is a local top of the points over 13 cm above the table (:func:`cap_candidates`:
     the highest point's cap, its neighbourhood suppressed out to a body's radius, then the next);
  2. each cap gives an axis (the body's circle fitted to its visible side near the cap,
     :func:`jaxhand.perception.localize._fit_body_circle`'s method, else the cap's midrange) and an upright
     cylinder from the table to the cap;
  3. the pixels whose points lie inside that cylinder are what that bottle explains; their box (0.5-99.5th
     percentile of the pixel coordinates) is the bottle's visible box, which for the detected bottle is the
     detection box itself and for a neighbour is the neighbour's box. The cap whose explained box overlaps the
     detection box most (IoU) is the box's bottle.

Solid objects do not interpenetrate, so another object's points never fall inside the bottle's cylinder (only a
sensor's flying pixels between two objects do, and they are few).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxhand.perception import region as _region
from jaxhand.world.camera import Intrinsics

__all__ = ["BottleFit", "cap_candidates", "fit_bottle"]


@dataclasses.dataclass(frozen=True)
class BottleFit:
    """What :func:`fit_bottle` chose.

    Attributes:
      axis: [2] float64 world x, y of the bottle's axis (metres). top_z: world z of its cap (metres).
      cap_half: mean half extent of the cap's top band in world x, y (metres; the neck's radius, as the band of
        :func:`jaxhand.perception.depth.estimate_from_box` measures it). body_radius: fitted body radius (metres;
        NaN when the body's side was too hidden to fit). iou: overlap of the explained pixels' box with the
        detection box. support: pixels explained. candidates: caps compared.
    """

    axis: np.ndarray
    top_z: float
    cap_half: float
    body_radius: float
    iou: float
    support: int
    candidates: int


def _midrange(xy: np.ndarray, trim: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.percentile(xy, trim, axis=0), np.percentile(xy, 100 - trim, axis=0)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def cap_candidates(pts: np.ndarray, table_z: float, *, min_height: float = 0.13, cap_radius: float = 0.022,
                   band: float = 0.005, suppress: float = 0.04, min_points: int = 8,
                   max_candidates: int = 4) -> list:
    """Caps among the world points ``pts`` [n, 3] (metres): ``[(centre [2], top_z, half [2], members [n] bool)]``,
    highest first.

    The highest remaining point over ``min_height`` above the table seeds a cap: the points within ``cap_radius``
    of it (world x, y) and ``band`` below its level (their 99th percentile z) are its top band, recentred once on
    the band's midrange (a seed on the cap's edge does not reach its far side). A seed with fewer than
    ``min_points`` such points is a stray point (a flying pixel) and only it is dropped. Then every point within
    ``suppress`` of the cap's centre (its own neck, shoulder and body) leaves the pool: two bottles' axes are at
    least two body radii (6 cm) apart, so the neighbour's cap stays. At most ``max_candidates`` caps."""
    pts = np.asarray(pts, np.float64).reshape(-1, 3)
    live = pts[:, 2] > float(table_z) + min_height
    out = []
    for _ in range(64):
        if len(out) >= max_candidates or not live.any():
            break
        idx = np.flatnonzero(live)
        seed = idx[np.argmax(pts[idx, 2])]
        centre = pts[seed, :2]
        mem = None
        for _ in range(2):
            near = live & (np.linalg.norm(pts[:, :2] - centre, axis=1) < cap_radius)
            if near.sum() < min_points:
                break
            level = float(np.percentile(pts[near, 2], 99))
            mem = near & (pts[:, 2] >= level - band)
            if mem.sum() < min_points:
                mem = None
                break
            centre, half = _midrange(pts[mem, :2])
        if mem is None:
            live[seed] = False
            continue
        out.append((centre, level, half, mem))
        live &= np.linalg.norm(pts[:, :2] - centre, axis=1) >= suppress
    return out


def _body_axis(pts: np.ndarray, centre: np.ndarray, table_z: float, top_z: float, radius_range, body_band,
               max_shift: float, min_points: int = 20):
    """``(axis [2], radius)`` of the body circle fitted to the points ``pts`` [n, 3] between ``body_band`` of the
    height above the table and within 5 cm of the cap's ``centre``, or None (see
    :func:`jaxhand.perception.localize._refit_circle`)."""
    from jaxhand.perception.localize import _refit_circle

    h = top_z - table_z
    z = pts[:, 2] - table_z
    d = np.linalg.norm(pts[:, :2] - centre, axis=1)
    sel = (z > body_band[0] * h) & (z < body_band[1] * h) & (d > 0.018) & (d < 0.05)
    if sel.sum() < min_points:
        return None
    fit = _refit_circle(pts[sel, :2], centre, float(np.median(d[sel])), (0.004, 0.002, 0.0015, 0.0015), min_points)
    if fit is None:
        return None
    c, r, _ = fit
    if np.linalg.norm(c - centre) > max_shift or not radius_range[0] < r < radius_range[1]:
        return None
    return c, r


def fit_bottle(depth, intr: Intrinsics, T_world_cam, box, table_z: float, *, search_box=None,
               radius_range=(0.024, 0.042), body_band=(0.10, 0.35), envelope_radius: float = 0.038,
               tol: float = 0.004, margin: float = 0.3, max_shift: float = 0.01, trim: float = 0.5) -> BottleFit | None:
    """The upright bottle that best explains detection box ``box`` (module docstring), or None when the box holds
    no cap.

    Args:
      depth: [H, W] float z-depth (metres; 0 / non-finite = no reading). intr: its intrinsics.
      T_world_cam: [4, 4] camera pose (OpenCV axes, world z up). box: [4] xyxy pixels, the detection box.
      table_z: the table's height (metres). search_box: [4] xyxy pixels where caps are looked for (default
        ``box``; a detector box may cut its cap's far edge, so a widened box is passed).
      radius_range: body radii (metres) a fitted circle may have. body_band: fractions of the height above the
        table where the body is fitted (below any shoulder, above the table's contact shadow).
      envelope_radius: radius (metres) of the cylinder whose points a cap's bottle explains when its body was not
        fitted (the class's largest); a fitted body uses its own. tol: metres added to it. margin: the box is
        widened by this fraction of its longer side for the explained pixels (a neighbour's explained box
        reaches outside the detection box). max_shift: metres, how far a fitted body axis may lie from its cap's
        midrange. trim: percent of the explained pixels' coordinates left out at each end of their box (a few
        stray points; the cap's thin top and a body's edge seen past an occluder are few pixels but span the box).

    Returns: :class:`BottleFit`, or None.
    """
    b = np.asarray(box, np.float64).reshape(-1)
    sb = b if search_box is None else np.asarray(search_box, np.float64).reshape(-1)
    c = _region.crop(depth, intr, T_world_cam, sb if search_box is not None else b, margin, 0)
    seen = c.d > 0
    uv = c.uv[seen]
    pts = c.t + c.d[seen, None] * c.ray[seen]
    above = pts[:, 2] > float(table_z) + 0.004
    uv, pts = uv[above], pts[above]
    in_search = (uv[:, 0] >= sb[0]) & (uv[:, 0] <= sb[2]) & (uv[:, 1] >= sb[1]) & (uv[:, 1] <= sb[3])
    cands = cap_candidates(pts[in_search], float(table_z))
    best = None
    for centre, top, half, _ in cands:
        fit = _body_axis(pts, centre, float(table_z), top, radius_range, body_band, max_shift)
        axis, r = (fit if fit is not None else (centre, math.nan))
        env = (r if math.isfinite(r) else envelope_radius) + tol
        inside = (np.linalg.norm(pts[:, :2] - axis, axis=1) <= env) & (pts[:, 2] <= top + tol)
        score = _region.explained_iou(uv, inside, b, trim)
        if score is None:
            continue
        if best is None or score > best.iou + 1e-9:
            best = BottleFit(axis=np.asarray(axis, np.float64), top_z=float(top), cap_half=float(np.mean(half)),
                             body_radius=float(r), iou=score, support=int(inside.sum()), candidates=len(cands))
    return best
