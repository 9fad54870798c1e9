"""A cup's or bowl's rim chosen among the rims its box holds, by which upright vessel explains the box (host-side NumPy).

:func:`jaxhand.perception.depth.estimate_from_box` takes the depth region that best matches a box and its highest
band over the box centre. Under heavy occlusion that band is often not the vessel's rim: a taller neighbour (a
bottle or can behind or in front, touching it in the image) is joined to its region and its top or its side is
taken (heights 2-14 cm off), or a neighbour's points at the rim's level widen the band (its midrange 2-3 cm off).
But the class fixes the geometry: a rim is a horizontal circle of the class's radius (cup 3.5-4.5 cm, bowl 6-7.5
cm) at the class's height above the table (cup 7-10 cm, bowl 5-7 cm), nothing of the vessel lies above it, and
solid objects do not interpenetrate, so no point lies inside the circle over the rim's level. So

  1. every rim candidate lies at a peak of the height histogram of the box's points within the class's height
     range (widened): a rim's flat top puts many points at one height, a wall spreads them over its height;
     at each such level the points vote for a circle of the class's radius (a deterministic Hough transform,
     :func:`_hough_circle`), which is refitted on the points near it
     (:func:`jaxhand.perception.localize._refit_circle`); arcs of the rim on both sides of an occluder vote
     for one circle, and a second circle is looked for at the same level (two vessels at one height);
  2. a candidate stands when its radius is in the class's range, few points lie inside its circle above its
     level (a neighbour's wall cut at that level is a circle of a similar size with the rest of its wall over
     it) and few of the level's points lie near its centre (a rim is a ring, a flat top a disc);
  3. the pixels whose points lie inside the candidate's vessel (a frustum from the class's smallest base
     ratio on the table up to the rim) are what it explains; their box is compared to the detection box (IoU),
     as :func:`jaxhand.perception.bottle.fit_bottle` does for caps; the best candidate is the box's vessel.

On seed 4747 (60 scenes, visible boxes) the tail rows were all of the first kind or the second: a bowl whose
region joined a bottle behind it (14 cm too tall), cups under a can's or a bottle's top (2-9 cm too tall), and
rims whose band took in a neighbour's points at the rim's level (band radii 48-87 mm for rims of 36-69 mm).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxhand.perception import region as _region
from jaxhand.world.camera import Intrinsics

__all__ = ["RimFit", "rim_candidates", "fit_vessel", "VESSEL_GEOMETRY"]

# (rim radius range, height range, smallest base / rim radius ratio), metres: jaxhand.world.objects' sampling
# ranges; the ranges are widened by 30% of their span plus 3 mm on each side (as localize's plausibility tests).
VESSEL_GEOMETRY = {"cup": ((0.035, 0.045), (0.07, 0.10), 0.70), "bowl": ((0.060, 0.075), (0.05, 0.07), 0.40)}


def _widen(lo: float, hi: float) -> tuple[float, float]:
    pad = 0.3 * (hi - lo) + 0.003
    return lo - pad, hi + pad


@dataclasses.dataclass(frozen=True)
class RimFit:
    """One rim (:func:`rim_candidates`) and, from :func:`fit_vessel`, how well its vessel explains the box.

    Attributes:
      centre: [2] float64 world x, y of the circle's centre (the vessel's axis, metres). radius: the fitted
        circle's radius (metres: the rim's centre line, inside the outer radius by about half the shell).
      top_z: world z of the rim (metres). coverage: share of 36 angular sectors the rim's points fill.
      members: number of points on the circle. iou: overlap of the explained pixels' box with the detection box
        (NaN before :func:`fit_vessel`). support: pixels explained.
    """

    centre: np.ndarray
    radius: float
    top_z: float
    coverage: float
    members: int
    iou: float = math.nan
    support: int = 0


def _hough_circle(xy: np.ndarray, r_lo: float, r_hi: float, cell: float, rbin: float,
                  centre_box=None) -> tuple[np.ndarray, float, int]:
    """``(centre [2], radius, votes)`` of the circle with radius in [``r_lo``, ``r_hi``] (metres) through the
    most points of ``xy`` [n, 2]: centres on a ``cell`` grid over the points' extent widened by ``r_hi`` (or
    over ``centre_box`` = (lo [2], hi [2])), radii in ``rbin`` bins, a point voting for the bins within one
    bin of its distance (deterministic; no random sampling)."""
    if centre_box is None:
        lo, hi = xy.min(axis=0) - r_hi, xy.max(axis=0) + r_hi
    else:
        lo, hi = centre_box
    gx = np.arange(lo[0], hi[0] + 0.5 * cell, cell)
    gy = np.arange(lo[1], hi[1] + 0.5 * cell, cell)
    g = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    nb = int(math.ceil((r_hi - r_lo) / rbin)) + 1
    d = np.linalg.norm(g[:, None, :] - xy[None, :, :], axis=2)
    k = np.floor((d - r_lo) / rbin).astype(np.int64)
    votes = np.zeros((len(g), nb + 2), np.int64)
    rows = np.broadcast_to(np.arange(len(g))[:, None], k.shape)
    ok = (k >= -1) & (k <= nb)
    np.add.at(votes, (rows[ok], k[ok] + 1), 1)
    votes = votes[:, :-2] + votes[:, 1:-1] + votes[:, 2:]   # bin j and its two neighbours
    i, j = np.unravel_index(int(np.argmax(votes)), votes.shape)
    return g[i], r_lo + (j + 0.5) * rbin, int(votes[i, j])


def rim_candidates(pts: np.ndarray, table_z: float, kind: str, *, band: float = 0.003, ring_tol: float = 0.0025,
                   over_tol: float = 0.006, max_over: float = 0.25, max_inner: float = 0.3, min_points: int = 15,
                   max_levels: int = 6, per_level: int = 2, max_hough: int = 600, over_z=None) -> list:
    """Rims of ``kind`` (``"cup"`` or ``"bowl"``) among the world points ``pts`` [n, 3] (metres): a list of
    :class:`RimFit` (module docstring, steps 1-2).

    Levels: the peaks of the histogram of the points' heights (1 mm bins, summed over 5) within the class's
    height range (widened), the fullest first, at least ``2 band`` apart: a rim's flat top puts many points at
    one height, a wall spreads them. At each level the points within ``band`` vote for a circle of the class's
    radius (:func:`_hough_circle`, at most ``max_hough`` of them, evenly strided), which is refitted on the
    points within ``ring_tol`` of it (:func:`jaxhand.perception.localize._refit_circle`); its inliers are
    removed and a second circle is looked for (``per_level``: two vessels of a class at one height). A circle
    stands when its radius is in range, fewer than ``max_over`` of its inliers' count lie inside it (less 3 mm)
    over ``over_tol`` above its level (heights ``over_z``, default the points' own: a neighbour's wall cut at
    that level has the rest of its wall over it), and fewer than ``max_inner`` as many of the level's points
    lie within 0.6 of its radius of its centre (a rim is a ring; a flat top, a cube's face, is a disc)."""
    from jaxhand.perception.localize import _refit_circle

    rr, hh, _ = VESSEL_GEOMETRY[kind]
    r_lo, r_hi = _widen(*rr)
    h_lo, h_hi = _widen(*hh)
    pts = np.asarray(pts, np.float64).reshape(-1, 3)
    zo = pts[:, 2] if over_z is None else np.asarray(over_z, np.float64).reshape(-1)
    z = pts[:, 2] - float(table_z)
    win = (z >= h_lo) & (z <= h_hi)
    if win.sum() < min_points:
        return []
    edges = np.arange(h_lo, h_hi + 0.001, 0.001)
    hist = np.convolve(np.histogram(z[win], edges)[0], np.ones(5), mode="same")
    order = np.argsort(-hist, kind="stable")
    levels = []
    for j in order:
        if hist[j] < min_points or len(levels) >= max_levels:
            break
        lz = float(edges[j] + 0.0005)
        if all(abs(lz - l) >= 2 * band for l in levels):
            levels.append(lz)
    out = []
    for lz in levels:
        at = win & (np.abs(z - lz) <= band)
        for _ in range(int(per_level)):
            idx = np.flatnonzero(at)
            if len(idx) < min_points:
                break
            sub = idx[:: max(1, int(math.ceil(len(idx) / max_hough)))]
            c0, r0, _ = _hough_circle(pts[sub, :2], r_lo, r_hi, 0.005, 0.003)
            c0, r0, _ = _hough_circle(pts[sub, :2], r_lo, r_hi, 0.0015, 0.0015, (c0 - 0.005, c0 + 0.005))
            fit = _refit_circle(pts[idx, :2], c0, r0, (0.004, ring_tol, ring_tol), min_points)
            if fit is None:
                break
            c, r, on = fit
            d = np.linalg.norm(pts[:, :2] - c, axis=1)
            ring = at & (np.abs(d - r) < ring_tol)
            at &= ~ring
            if not r_lo <= r <= r_hi:
                continue
            # the rim's top: the ring's points up to the window's top (the level's band may hold the inner wall)
            rim = win & (np.abs(d - r) < ring_tol) & (z >= lz - band)
            level = float(np.percentile(pts[rim, 2], 95))
            with np.errstate(invalid="ignore"):
                over = int(np.sum((d < r - 0.003) & (zo > level + over_tol)))
            inner = int(np.sum(win & (np.abs(z - lz) <= band) & (d < 0.6 * r)))
            if over > max_over * len(on) or inner > max_inner * len(on):
                continue
            ang = np.arctan2(on[:, 1] - c[1], on[:, 0] - c[0])
            coverage = len(np.unique(np.floor((ang + math.pi) / (2 * math.pi / 36)))) / 36
            out.append(RimFit(centre=np.asarray(c, np.float64), radius=float(r), top_z=level,
                              coverage=float(coverage), members=int(len(on))))
    return out


def fit_vessel(depth, intr: Intrinsics, T_world_cam, box, table_z: float, kind: str, *, tol: float = 0.004,
               margin: float = 0.3, trim: float = 0.5) -> RimFit | None:
    """The upright cup or bowl (``kind``) that best explains detection box ``box`` (module docstring), or None
    when the box holds no rim of the class.

    Args:
      depth: [H, W] float z-depth (metres; 0 / non-finite = no reading). intr: its intrinsics.
      T_world_cam: [4, 4] camera pose (OpenCV axes, world z up). box: [4] xyxy pixels. table_z: metres.
      tol: metres added to the vessel's radius and rim level for the explained points. margin: the box is
        widened by this fraction of its longer side for the explained pixels (a neighbour's explained box reaches
        outside the detection box). trim: percent of the explained pixels' coordinates left out at each end.

    Returns: the chosen :class:`RimFit` (its ``iou`` and ``support`` set), or None.
    """
    b = np.asarray(box, np.float64).reshape(-1)
    c = _region.crop(depth, intr, T_world_cam, b, margin, 2)     # z: 5 x 5 median heights; d: the raw depth
    seen = c.d > 0
    uv = c.uv[seen]
    pts = c.t + c.d[seen, None] * c.ray[seen]
    above = pts[:, 2] > float(table_z) + 0.004
    uv, pts, in_box, zs = uv[above], pts[above], c.in_box[seen][above], c.z[seen][above]
    cands = rim_candidates(pts[in_box], float(table_z), kind, over_z=zs[in_box])
    _, _, ratio = VESSEL_GEOMETRY[kind]
    best = None
    for cand in cands:
        hgt = cand.top_z - float(table_z)
        frac = np.clip((pts[:, 2] - float(table_z)) / max(hgt, 1e-6), 0.0, 1.0)
        env = (cand.radius + tol) * (ratio + (1.0 - ratio) * frac)
        inside = (np.linalg.norm(pts[:, :2] - cand.centre, axis=1) <= env) & (pts[:, 2] <= cand.top_z + tol)
        score = _region.explained_iou(uv, inside, b, trim)
        if score is None:
            continue
        if best is None or score > best.iou + 1e-9:
            best = dataclasses.replace(cand, iou=score, support=int(inside.sum()))
    return best
