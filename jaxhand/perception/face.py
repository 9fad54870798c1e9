"""A cube's top face placed by what the depth sees through the plane of its top (host-side NumPy).

A detection box's top band (:func:`jaxhand.perception.depth.estimate_from_box`) gives a cube's centre as the
band's midrange, which is the axis only when the whole face is seen. A neighbour in front hides part of it (a
bowl's rim over the near edge, a bottle across the middle), and a neighbour behind or beside it whose side
crosses the same height adds points that are no part of it; then the midrange sits up to a half edge off. But a
cube's top is a square whose side the class knows (its edge is its height above the table), and every pixel
says something about where that square can lie. Intersect the pixel's ray with the horizontal plane ``z = top``
at ``q`` (world x, y) and compare the observed point's height with ``top``:

  face     within ``tol`` of ``top``: the ray ends on the plane there (the face, or a neighbour's part at the
           same height);
  free     below ``top - tol``: the ray went through the plane at ``q`` and on, so nothing opaque lies at ``q``
           on the plane (the face cannot cover ``q``);
  unknown  above ``top + tol`` (something nearer hides the plane at ``q``: an occluder) or no reading.

:func:`fit_square_face` places the square of the known side that holds the most face points of the box and the
fewest free points (score = face - ``free_weight`` free), over yaws and centres on a ``cell`` grid; the centre is
the middle of the best placements, so a face hidden along one direction (no free pixel pins it there) gets the
middle of what the depth allows. Exact for a fully seen face (free pixels ring it); for a face hidden on one side,
the far edges pin it and the known side places the hidden one.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxhand.perception.region import Crop, crop
from jaxhand.world.camera import Intrinsics

__all__ = ["SquareFit", "plane_evidence", "fit_square_face", "level_candidates", "fit_cube_top"]


@dataclasses.dataclass(frozen=True)
class SquareFit:
    """What :func:`fit_square_face` found.

    Attributes:
      centre: [2] float64 world x, y of the square's centre (metres).
      yaw: its orientation about world +z, folded into [-pi/4, pi/4) (radians; a square repeats each quarter turn).
      face: face points of the box inside the square. free: free points inside it. face_out: face points
        outside the box inside it. over: points seen above the plane whose place is inside the square (counts;
        nothing stands on a cube's top, while a ball's crown or a can's side above the level does).
      face_total: face points of the box. spread: [2] half range of the best centres along the square's axes
        (metres): 0 where the depth pins the face, up to the hidden part's size where it does not.
    """

    centre: np.ndarray
    yaw: float
    face: int
    free: int
    face_out: int
    over: int
    face_total: int
    spread: np.ndarray


def _labels(c: Crop, top_z: float, tol: float):
    """``(xy [n, 2], face [n], free [n], above [n], in_box [n])`` of the crop's rays that go down to the plane
    ``z = top_z`` (``above``: seen higher than ``top_z + tol``, placed where seen)."""
    down = c.ray[:, 2] < -1e-6
    s = (float(top_z) - c.t[2]) / np.where(down, c.ray[:, 2], -1.0)
    keep = down & (s > 0)
    with np.errstate(invalid="ignore"):
        face = np.abs(c.z - float(top_z)) <= tol
        free = c.z < float(top_z) - tol
        above = c.z > float(top_z) + tol
    # a free pixel's ray crosses the plane at q; a face pixel is placed where it was seen (on the plane it is
    # q, and the strip of a side face within tol below the edge stays on the edge instead of sliding out along
    # its rays by up to tol / tan(elevation)); so is a pixel seen above the plane
    q = c.t[:2] + s[:, None] * c.ray[:, :2]
    xy = np.where((face | above)[:, None], c.t[:2] + c.d[:, None] * c.ray[:, :2], q)
    return xy[keep], face[keep], free[keep], above[keep], c.in_box[keep]


def plane_evidence(depth, intr: Intrinsics, T_world_cam, box, top_z: float, *, tol: float = 0.0025,
                   margin: float = 0.6, smooth_px: int = 2):
    """Each pixel of ``box`` widened by ``margin`` of its longer side (clipped to the image) against the plane
    ``z = top_z``, labelled by the local median (:func:`jaxhand.perception.region.local_median`, radius ``smooth_px`` pixels) of the
    observed points' heights.

    Args:
      depth: [H, W] float z-depth (metres; 0 / non-finite = no reading). intr: its intrinsics.
      T_world_cam: [4, 4] camera pose (OpenCV axes, world z up). box: [4] xyxy pixels. top_z: metres.
      tol: metres, the face label's half thickness. margin: fraction. smooth_px: pixels (0: raw heights).

    Returns: ``(xy [n, 2], face [n] bool, free [n] bool, above [n] bool, in_box [n] bool)``: world x, y
    (metres) of each pixel, where its ray crosses the plane, or for a pixel seen on or above the plane where it
    was seen; and its label (module docstring; ``above`` the unknown pixels with a reading). Rays that do not go
    down to the plane are left out.
    """
    return _labels(crop(depth, intr, T_world_cam, box, margin, smooth_px), top_z, tol)


def _window_sums(ab: np.ndarray, w: np.ndarray, lo: np.ndarray, shape, n: int) -> np.ndarray:
    """Sums of weights ``w`` [m] of the points ``ab`` [m, 2] over every n x n window of a grid of ``shape``
    cells from ``lo`` (cell units): [shape[0] - n + 1, shape[1] - n + 1]."""
    ij = np.floor(ab - lo).astype(np.int64)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < shape[1])
    grid = np.bincount(ij[ok, 0] * shape[1] + ij[ok, 1], weights=w[ok], minlength=shape[0] * shape[1])
    c = np.zeros((shape[0] + 1, shape[1] + 1))
    c[1:, 1:] = grid.reshape(shape).cumsum(0).cumsum(1)
    return c[n:, n:] - c[:-n, n:] - c[n:, :-n] + c[:-n, :-n]


def _best_at_yaw(q, w, yaw: float, side: float, cell: float):
    """Best score (sum of ``w`` inside) of a square of ``side`` at ``yaw`` over centres on the ``cell`` grid,
    and the centres (world x, y [k, 2]) that reach it. A square holding a face point (``w > 0``) lies within a
    side of it along each of its axes, so the grid spans the face points' range plus a side."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, s], [-s, c]])  # world -> square frame
    ab = (q @ rot.T) / cell
    n = max(int(round(side / cell)), 1)
    lo = np.floor(ab[w > 0].min(0)) - n
    shape = tuple((np.ceil(ab[w > 0].max(0)) + n + 1 - lo).astype(int))
    sums = _window_sums(ab, w, lo, shape, n)
    best = float(sums.max())
    ii, jj = np.nonzero(sums >= best - 1e-9)
    centre_ab = (np.stack([ii, jj], 1) + lo + 0.5 * n) * cell
    return best, centre_ab @ rot  # square frame -> world


# yaw search: a quarter turn every YAW_STEPS[0] degrees, then around the best at each later step (+-5 steps)
YAW_STEPS = (6.0, 1.0, 0.2)


def _fit(c: Crop, top_z: float, side: float, tol: float, cell: float, free_weight: float, steps,
         min_face: int) -> SquareFit | None:
    """:func:`fit_square_face` on a prepared crop; ``steps`` the yaw steps (degrees)."""
    xy, face, free, above, in_box = _labels(c, top_z, tol)
    fb = face & in_box
    if fb.sum() < min_face or not side > 0:
        return None
    use = fb | free
    q, w = xy[use], np.where(fb[use], 1.0, -float(free_weight))
    best = None
    for k, step in enumerate(np.radians(steps)):
        yaws = np.arange(-math.pi / 4, math.pi / 4, step) if k == 0 else best[2] + np.arange(-5, 6) * step
        best = max(((*_best_at_yaw(q, w, float(y), side, cell), float(y)) for y in yaws), key=lambda r: r[0])
    _, centres, yaw = best
    centre = centres.mean(0)
    rot = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]])
    inside = np.all(np.abs((xy - centre) @ rot.T) <= 0.5 * side, axis=1)
    cab = centres @ rot.T
    return SquareFit(centre=centre, yaw=float((yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4),
                     face=int(np.sum(inside & fb)), free=int(np.sum(inside & free)),
                     face_out=int(np.sum(inside & face & ~in_box)), over=int(np.sum(inside & above)),
                     face_total=int(fb.sum()),
                     spread=0.5 * (cab.max(0) - cab.min(0)))


def fit_square_face(depth, intr: Intrinsics, T_world_cam, box, top_z: float, side: float, *, tol: float = 0.0025,
                    margin: float = 0.6, smooth_px: int = 2, cell: float = 0.001, free_weight: float = 1.0,
                    min_face: int = 20) -> SquareFit | None:
    """Places a horizontal square of ``side`` (metres) at height ``top_z`` where the depth of ``box`` says the
    face is: most face points of the box inside it, fewest free points (module docstring).

    Yaws over a quarter turn at the steps of :data:`YAW_STEPS` (coarse to fine); centres on a ``cell`` grid.
    Among the placements of the best score at the best yaw the centre is their mean (the middle of what the
    depth allows where a hidden side leaves the square free to slide). Deterministic (no sampling).

    Args:
      depth, intr, T_world_cam, box, top_z, tol, margin, smooth_px: as :func:`plane_evidence`.
      side: the square's side (metres; a cube's edge). cell: metres. free_weight: cost of a free point inside
        the square against a face point. min_face: fewest face points in the box.

    Returns: :class:`SquareFit`, or None when the box holds fewer than ``min_face`` face points.
    """
    c = crop(depth, intr, T_world_cam, box, margin, smooth_px)
    return _fit(c, top_z, side, tol, cell, free_weight, YAW_STEPS, min_face)


def _levels(c: Crop, lo_z: float, hi_z: float, bin_size: float, smooth: float, min_points: int, k: int) -> list:
    z = c.z[c.in_box]
    z = z[np.isfinite(z) & (z >= lo_z) & (z <= hi_z)]
    if len(z) < min_points:
        return []
    nb = int(math.ceil((hi_z - lo_z) / bin_size)) + 1
    counts = np.bincount(np.floor((z - lo_z) / bin_size).astype(np.int64), minlength=nb)[:nb].astype(np.float64)
    r = int(math.ceil(3 * smooth))
    g = np.exp(-0.5 * (np.arange(-r, r + 1) / smooth) ** 2)
    sm = np.convolve(counts, g / g.sum(), mode="same")
    pad = np.r_[-1.0, sm, -1.0]
    peaks = np.flatnonzero((sm > pad[:-2]) & (sm >= pad[2:]))
    out = []
    for p in peaks[np.argsort(-sm[peaks], kind="stable")]:
        near = np.abs(z - (lo_z + (p + 0.5) * bin_size)) <= 3 * bin_size
        if near.sum() >= min_points:
            out.append(float(z[near].mean()))
        if len(out) == k:
            break
    return out


def level_candidates(depth, intr: Intrinsics, T_world_cam, box, lo_z: float, hi_z: float, *, bin_size: float = 0.001,
                     smooth: float = 1.0, min_points: int = 20, k: int = 4, smooth_px: int = 2) -> list:
    """Heights (metres, world z) where the box's points pile up between ``lo_z`` and ``hi_z``: a horizontal face
    is a peak of the points' z histogram (local medians, :func:`jaxhand.perception.region.local_median`), a vertical side a flat stretch.
    The ``k`` tallest local maxima of the histogram (``bin_size`` bins smoothed by a Gaussian of ``smooth``
    bins) holding at least ``min_points`` points within 3 bins, each refined to the mean z of those points;
    the tallest first."""
    return _levels(crop(depth, intr, T_world_cam, box, 0.0, smooth_px), lo_z, hi_z, bin_size, smooth,
                   min_points, k)


def fit_cube_top(depth, intr: Intrinsics, T_world_cam, box, table_z: float, edge_range, *, tol: float = 0.0025,
                 margin: float = 0.6, smooth_px: int = 2, cell: float = 0.001, free_weight: float = 1.0,
                 min_face: int = 20):
    """A cube's top face in ``box``: ``(SquareFit, top_z)``, or None when no level has a face.

    The levels are :func:`level_candidates` between ``table_z`` plus the shortest and the tallest edge of
    ``edge_range`` (metres); each gets its square (:func:`fit_square_face`, side = level - ``table_z``, the
    class's known shape) and the level whose square holds the most face points of the box, less its free
    points and less the face points it holds outside the box, wins: a neighbour's face at another height that
    reaches into the box also continues beyond it, the box's own object does not. Levels are compared on a
    grid of twice ``cell`` at the coarsest yaw step; the winner is then fitted in full. Other arguments as
    :func:`fit_square_face`."""
    c = crop(depth, intr, T_world_cam, box, margin, smooth_px)
    best, best_score = None, -math.inf
    for level in _levels(c, table_z + edge_range[0], table_z + edge_range[1], 0.001, 1.0, min_face, 4):
        fit = _fit(c, level, level - table_z, tol, 2 * cell, free_weight, YAW_STEPS[:1], min_face)
        if fit is not None and fit.face - fit.free - fit.face_out > best_score:
            best, best_score = level, fit.face - fit.free - fit.face_out
    if best is None:
        return None
    fit = _fit(c, best, best - table_z, tol, cell, free_weight, YAW_STEPS, min_face)
    return None if fit is None else (fit, best)
