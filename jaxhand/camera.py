"""Pinhole RGB-D camera geometry: intrinsics, depth to 3D points, camera poses, object position from a box.

Conventions
- Pixel coordinates (u, v) are continuous, u to the right, v down; pixel (row i, column j) covers
  [j, j+1) x [i, i+1) and its centre is (j + 0.5, i + 0.5). Boxes are xyxy in these coordinates (no +1).
- Camera frame: OpenCV (x right, y down, z forward along the optical axis). MuJoCo cameras look along their
  -z axis with +y up; a MuJoCo camera rotation ``cam_xmat`` becomes the OpenCV one by flipping y and z:
  ``R_world_cv = R_world_mj @ diag(1, -1, -1)`` (:func:`pose_from_mujoco`).
- Depth is z-depth in metres: the distance along the optical axis (not along the pixel's ray), which is what
  MuJoCo's depth render returns after its linearization and what a Kinect v2 reports. 0 (or any
  non-finite / non-positive value) means "no reading".
- ``T_world_cam`` [4, 4] maps OpenCV camera coordinates to world coordinates.

A Kinect v2 depth camera is 512 x 424 pixels with a 70.6 x 60 degree field of view; MuJoCo renders square
pixels, so :func:`kinect_v2_intrinsics` keeps the 60 degree vertical FOV (fx = fy = 367.2 px at 424 x 512, a
horizontal FOV of 69.8 degrees). Colour is rendered registered to depth with the same intrinsics.

The projection functions take NumPy or JAX arrays (only elementwise ops and stacking); the box estimator is
NumPy (host side, data-dependent sizes).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

KINECT_V2_DEPTH_HW = (424, 512)
KINECT_V2_DEPTH_FOV_DEG = (70.6, 60.0)  # horizontal, vertical (datasheet)
KINECT_V2_RANGE_M = (0.5, 4.5)


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels.

    Attributes: fx, fy focal lengths (pixels); cx, cy principal point (pixels, continuous coordinates, so
    the image centre is (W/2, H/2)); height, width image size (pixels).

    Raises: ValueError on non-finite or non-positive focal lengths or sizes.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    height: int
    width: int

    def __post_init__(self):
        for k in ("fx", "fy", "cx", "cy"):
            v = float(getattr(self, k))
            if not math.isfinite(v):
                raise ValueError(f"Intrinsics.{k} must be finite, got {v}")
            object.__setattr__(self, k, v)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        for k in ("height", "width"):
            v = getattr(self, k)
            if int(v) != v or int(v) <= 0:
                raise ValueError(f"Intrinsics.{k} must be a positive integer, got {v}")
            object.__setattr__(self, k, int(v))

    @classmethod
    def from_fovy(cls, fovy: float, height: int, width: int) -> "Intrinsics":
        """Square-pixel intrinsics of a camera with vertical field of view ``fovy`` (radians), centred
        principal point; this is MuJoCo's camera model (``fovy`` attribute, in degrees there)."""
        if not (0 < fovy < math.pi):
            raise ValueError(f"fovy must be in (0, pi) radians, got {fovy}")
        f = 0.5 * height / math.tan(0.5 * fovy)
        return cls(f, f, 0.5 * width, 0.5 * height, height, width)

    @property
    def K(self) -> np.ndarray:
        """[3, 3] float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def fovx(self) -> float:
        """Horizontal field of view (radians)."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    @property
    def fovy(self) -> float:
        """Vertical field of view (radians)."""
        return 2.0 * math.atan(0.5 * self.height / self.fy)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Intrinsics":
        return cls(**{k: d[k] for k in ("fx", "fy", "cx", "cy", "height", "width")})


def kinect_v2_intrinsics(height: int = KINECT_V2_DEPTH_HW[0], width: int = KINECT_V2_DEPTH_HW[1]) -> Intrinsics:
    """Kinect v2-like depth intrinsics: 60 degree vertical FOV, square pixels; smaller sizes keep the FOV."""
    return Intrinsics.from_fovy(math.radians(KINECT_V2_DEPTH_FOV_DEG[1]), height, width)


# ----------------------------------------------------------------------------------------------------------
# Poses

_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def pose_from_mujoco(cam_xpos, cam_xmat) -> np.ndarray:
    """T_world_cam [4, 4] float64 (OpenCV camera axes) from MuJoCo's ``data.cam_xpos[i]`` [3] and
    ``data.cam_xmat[i]`` [9] or [3, 3] (columns: the MuJoCo camera's x right, y up, z backwards).

    Raises: ValueError on wrong shapes or non-finite values."""
    p = np.asarray(cam_xpos, dtype=np.float64).reshape(-1)
    R = np.asarray(cam_xmat, dtype=np.float64)
    if p.shape != (3,) or R.size != 9:
        raise ValueError(f"cam_xpos must be [3] and cam_xmat [9] or [3,3], got {p.shape} and {R.shape}")
    R = R.reshape(3, 3)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
        raise ValueError("camera pose has non-finite values")
    T = np.eye(4)
    T[:3, :3] = R @ _MJ_TO_CV
    T[:3, 3] = p
    return T


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam [4, 4] (OpenCV axes) of a camera at ``eye`` [3] whose optical axis points at ``target``
    [3], image "up" (-y) as close to ``up`` as possible. Raises ValueError if eye == target or the view
    direction is parallel to ``up``."""
    eye, target, up = (np.asarray(a, dtype=np.float64).reshape(3) for a in (eye, target, up))
    z = target - eye
    n = np.linalg.norm(z)
    if n < 1e-9:
        raise ValueError("look_at: eye and target coincide")
    z /= n
    x = np.cross(z, up)
    nx = np.linalg.norm(x)
    if nx < 1e-9:
        raise ValueError("look_at: view direction is parallel to up")
    x /= nx
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def mujoco_xyaxes(T_world_cam) -> np.ndarray:
    """MJCF ``xyaxes`` [6] (MuJoCo camera x then y axis, in world) of an OpenCV pose T_world_cam."""
    R = np.asarray(T_world_cam, dtype=np.float64)[:3, :3] @ _MJ_TO_CV
    return np.concatenate([R[:, 0], R[:, 1]])


def invert_pose(T) -> np.ndarray:
    """Inverse [4, 4] of a rigid transform [4, 4]."""
    T = np.asarray(T, dtype=np.float64)
    R, p = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ p
    return out


def transform_points(T, points):
    """Apply T [4, 4] to points [..., 3] (NumPy or JAX) -> [..., 3]."""
    return points @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------------------------------------
# Projection


def _xp(*arrays):
    # JAX arrays keep JAX (traceable under jit); everything else is NumPy. jax is imported only if used.
    if any(type(a).__module__.startswith("jax") for a in arrays):
        import jax.numpy as jnp

        return jnp
    return np


def unproject(uv, depth, intr: Intrinsics):
    """Camera-frame points [..., 3] (OpenCV, metres) of pixel coordinates ``uv`` [..., 2] at z-depth
    ``depth`` [...] (metres). Works on NumPy and JAX arrays."""
    u, v = uv[..., 0], uv[..., 1]
    x = (u - intr.cx) / intr.fx * depth
    y = (v - intr.cy) / intr.fy * depth
    xp = _xp(uv, depth)
    return xp.stack(xp.broadcast_arrays(x, y, depth), axis=-1)


def project(points_cam, intr: Intrinsics):
    """Pixel coordinates [..., 2] and z-depth [...] of camera-frame points [..., 3] (OpenCV). Points at
    z <= 0 give non-finite or meaningless pixels; mask them with the returned depth."""
    z = points_cam[..., 2]
    u = intr.fx * points_cam[..., 0] / z + intr.cx
    v = intr.fy * points_cam[..., 1] / z + intr.cy
    return _xp(points_cam).stack([u, v], axis=-1), z


def pixel_grid(height: int, width: int) -> np.ndarray:
    """[H, W, 2] float64 pixel-centre coordinates (u = j + 0.5, v = i + 0.5)."""
    v, u = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    return np.stack([u, v], axis=-1)


def _check_depth(depth, intr: Intrinsics | None = None) -> np.ndarray:
    d = np.asarray(depth)
    if d.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {d.shape}")
    if not np.issubdtype(d.dtype, np.floating):
        raise TypeError(f"depth must be float metres, got dtype {d.dtype}")
    if intr is not None and d.shape != (intr.height, intr.width):
        raise ValueError(f"depth shape {d.shape} does not match intrinsics {(intr.height, intr.width)}")
    return d


def depth_to_points(depth, intr: Intrinsics, T_world_cam=None) -> tuple[np.ndarray, np.ndarray]:
    """Points of every pixel of a depth image.

    Args:
      depth: [H, W] float z-depth (metres); 0 / non-finite = no reading.
      intr: intrinsics matching the image size.
      T_world_cam: optional [4, 4]; if given, points are returned in the world frame.

    Returns:
      points [H, W, 3] float64 (camera OpenCV frame, or world), valid [H, W] bool.

    Raises:
      ValueError / TypeError: depth not a 2-D float array or shape not matching the intrinsics.
    """
    d = _check_depth(depth, intr).astype(np.float64)
    valid = np.isfinite(d) & (d > 0)
    pts = unproject(pixel_grid(intr.height, intr.width), np.where(valid, d, 0.0), intr)
    if T_world_cam is not None:
        pts = transform_points(np.asarray(T_world_cam, dtype=np.float64), pts)
    return pts, valid


# ----------------------------------------------------------------------------------------------------------
# Object position from a detection box


@dataclasses.dataclass(frozen=True)
class BoxEstimate:
    """What :func:`estimate_from_box` found.

    Attributes:
      position: [3] float64 world estimate of the object's centre (metres).
      top_z: world z of the object's highest visible surface (metres).
      half_extents_xy: [2] float64 half width of the top band along world x and y (metres).
      num_points: pixels of the chosen surface region (background and other objects' regions removed).
      used_table: whether the table plane bounded the object from below.
    """

    position: np.ndarray
    top_z: float
    half_extents_xy: np.ndarray
    num_points: int
    used_table: bool


def _check_box(box, intr: Intrinsics) -> np.ndarray:
    b = np.asarray(box, dtype=np.float64).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)):
        raise ValueError(f"box must be 4 finite numbers xyxy, got {box!r}")
    if b[2] <= b[0] or b[3] <= b[1]:
        raise ValueError(f"box must have x1 > x0 and y1 > y0, got {b.tolist()}")
    return b


def _surface_components(depth: np.ndarray, usable: np.ndarray, jump: float,
                        jump_rel: float) -> tuple[np.ndarray, np.ndarray]:
    """4-connected image regions of ``usable`` pixels whose depth is continuous: pixels next to a neighbour
    more than ``jump + jump_rel * depth`` nearer or farther are cut out, which separates objects that
    occlude one another. Returns labels [h, w] int32 (0 = none) and stats [n+1, 5] (x, y, w, h, area) of
    OpenCV's connectedComponentsWithStats."""
    import cv2

    d = np.where(usable, depth, np.inf)
    thr = jump + jump_rel * np.where(usable, depth, 0.0)
    edge = np.zeros_like(usable)
    for axis in (0, 1):
        with np.errstate(invalid="ignore"):  # inf - inf between two unusable pixels; masked below
            diff = np.abs(np.diff(d, axis=axis))
        bad = ~(diff <= np.minimum(np.delete(thr, -1, axis), np.delete(thr, 0, axis)))
        both_usable = np.delete(usable, -1, axis) & np.delete(usable, 0, axis)
        bad &= both_usable
        if axis == 0:
            edge[:-1] |= bad
            edge[1:] |= bad
        else:
            edge[:, :-1] |= bad
            edge[:, 1:] |= bad
    mask = (usable & ~edge).astype(np.uint8)
    _, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    return labels.astype(np.int32), stats


def _xy_clusters(xy: np.ndarray, cell: float) -> list:
    """Index arrays of the clusters of ``xy`` [n, 2] (world x, y, metres): points in 8-connected occupied
    cells of a ``cell``-sized grid (so points up to ~2.8 cells apart link), the largest cluster first."""
    import cv2

    ij = np.floor((xy - xy.min(axis=0)) / cell).astype(np.int64)
    occ = np.zeros(tuple(ij.max(axis=0) + 1), np.uint8)
    occ[ij[:, 0], ij[:, 1]] = 1
    _, lab = cv2.connectedComponents(occ, connectivity=8)
    ids = lab[ij[:, 0], ij[:, 1]]
    groups = [np.flatnonzero(ids == k) for k in np.unique(ids)]
    return sorted(groups, key=len, reverse=True)


def estimate_from_box(box, depth, intr: Intrinsics, T_world_cam, *, table_z: float | None = None,
                      min_height: float = 0.004, depth_jump: float = 0.02, depth_jump_rel: float = 0.02,
                      top_band: float = 0.005, centre_tol: float = 0.25, centre_test: str = "band",
                      trim: float = 1.0, min_points: int = 5, accept=None,
                      split_cell: float = 0.003) -> BoxEstimate:
    """Estimates the 3D centre of the upright object inside a detection box from a depth image.

    Method (robust to background inside the box):
      1. Unproject the box's pixels with a reading to world points.
      2. If ``table_z`` is given, drop points within ``min_height`` of the table plane or below it (the
         table and floor showing around the object).
      3. Split the remaining pixels into image regions of continuous depth (cut where neighbouring depths
         jump by more than ``depth_jump + depth_jump_rel * depth``) and keep the region whose bounding box
         best matches the detection box (IoU; ties to the larger): the detected object's visible surface
         spans its box, while an occluder in front or another object peeking in from behind covers only
         part of it.
      4. The top band (points within ``top_band`` of the highest visible point, its 99th percentile z) is
         seen from an elevated camera all around the object's vertical axis for a box top, a cup or bowl
         rim, a bottle cap or a ball's crown, so the midpoint of its ``trim``..``100 - trim`` percentile
         range in world x and y is the axis position (exact for shapes symmetric about their axis). A band
         off the box centre by more than ``centre_tol`` box widths belongs to a taller touching neighbour (no
         depth jump separates them); it is dropped and the next lower band tried. ``centre_test="band"``
         measures the band pixels' mean column; ``"foot"`` the column where the band's axis meets the support
         plane, which perspective does not shift: a tall object's top (a bottle's cap) sits up to a third of
         its box width off the centre near the image's edge. On 60 scenes of seed 4242 "foot" cut the
         shipped detector's bottle-box errors' 95th percentile from 7.4 to 2.5 mm but accepted taller
         neighbours' rims over cups and bowls (their 95th percentile 10-14 mm -> 10-16 mm; visible-box cups
         27 -> 44 mm), so "band" is the default and :func:`jaxhand.localize.localize` uses "foot" for bottles.
      5. Centre z: halfway between the top and the table plane when ``table_z`` is given, else halfway
         between the region's 1st and 99th percentile z.
      ``accept`` (optional) adds a test to step 4: ``accept(band [n, 3], top_z, above [m, 3]) -> bool`` gets a
      centred band's world points, its level and the region's points above it; a rejected band is dropped
      and lower ones tried (up to 24 levels), and when none passes the first centred band is used as
      without ``accept``. :func:`jaxhand.localize.localize` uses it for cubes: a flat face of the class's size
      with the higher points beside it, not over it (a taller touching neighbour merged into the region).
      A band that ``accept`` rejects whole and that falls into several clusters in world x, y (``split_cell``
      grid, 8-connected: parts more than ~8 mm apart, each of at least ``min_points``) is then offered
      cluster by cluster (the largest first, each at its own top where lower): two objects whose tops lie at
      the same height share a band (seed 4646 scene 78: a cube's face and a ball's crown; seed 5757 scene 6: a
      cube's face and the rim of the bowl in front of it), and the band's midrange would sit between them.

    Args:
      box: [4] xyxy pixels. depth: [H, W] float z-depth metres (0 / non-finite = no reading).
      intr: intrinsics of the depth image. T_world_cam: [4, 4] (OpenCV camera axes; world z up).
      table_z: height of the supporting plane (metres), if known.
      min_height, depth_jump, top_band: metres; depth_jump_rel, centre_tol: fractions; centre_test:
        ``"band"`` or ``"foot"`` (step 4); trim: percent; min_points: fewest usable pixels; accept: see
        step 4.

    Accuracy (40 default scenes at 424 x 512, ground-truth visible boxes padded 5%, 165 objects): median
    error 0.6-1.9 mm per kind; objects at least 90% visible (136): median 0.9 mm, 83% within 5 mm, 90%
    within 10 mm, 96% within 20 mm; 60-90% visible (16): median 2.5 mm, 94% within 20 mm; under 60%
    visible (13): median 6.8 mm, 69% within 20 mm. The misses are objects whose visible surface is split
    by an occluder in front (the occluder's region then matches the box better) or merged with a taller
    touching neighbour whose top also sits over the box centre.

    Raises:
      ValueError: bad box / depth / pose, a box outside the image, or fewer than ``min_points`` usable
        pixels in the box. TypeError: depth not float.
    """
    if centre_test not in ("band", "foot"):
        raise ValueError(f"centre_test must be 'band' or 'foot', got {centre_test!r}")
    b = _check_box(box, intr)
    d = _check_depth(depth, intr)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_cam must be a finite [4, 4], got shape {T.shape}")
    j0, i0 = max(int(np.floor(b[0])), 0), max(int(np.floor(b[1])), 0)
    j1, i1 = min(int(np.ceil(b[2])), intr.width), min(int(np.ceil(b[3])), intr.height)
    if j1 <= j0 or i1 <= i0:
        raise ValueError(f"box {b.tolist()} lies outside the {intr.height}x{intr.width} image")
    crop = d[i0:i1, j0:j1].astype(np.float64)
    grid = pixel_grid(intr.height, intr.width)[i0:i1, j0:j1]
    ok = np.isfinite(crop) & (crop > 0)
    world = transform_points(T, unproject(grid, np.where(ok, crop, 0.0), intr))
    usable = ok.copy()
    if table_z is not None:
        usable &= world[..., 2] > float(table_z) + min_height
    if usable.sum() < min_points:
        raise ValueError(f"only {int(usable.sum())} usable depth pixels in box {b.tolist()} (need {min_points})")
    labels, stats = _surface_components(crop, usable, depth_jump, depth_jump_rel)
    # Each region's pixel bounding box against the detection box: the detected object's visible surface
    # spans its box, while an occluder in front or another object peeking in from behind covers only part.
    ids = np.arange(1, len(stats))
    rx0, ry0 = j0 + stats[1:, 0], i0 + stats[1:, 1]
    rx1, ry1 = rx0 + stats[1:, 2], ry0 + stats[1:, 3]
    area = stats[1:, 4]
    iw = np.clip(np.minimum(rx1, b[2]) - np.maximum(rx0, b[0]), 0, None)
    ih = np.clip(np.minimum(ry1, b[3]) - np.maximum(ry0, b[1]), 0, None)
    inter = iw * ih
    iou = inter / ((b[2] - b[0]) * (b[3] - b[1]) + (rx1 - rx0) * (ry1 - ry0) - inter)
    # IoU to 2 decimals, ties to the larger region (area * 1e-9 < 0.005 for any image).
    score = np.where(area >= min_points, np.round(iou, 2) + 1e-9 * area, -1.0)
    if len(score) == 0 or score.max() < 0:
        raise ValueError(f"no surface region of >= {min_points} pixels in box {b.tolist()}")
    best = int(ids[np.argmax(score)])
    sel = labels == best
    pts, u = world[sel], grid[sel][:, 0]
    # The top band must sit over the box centre: a taller neighbour touching the object merges into its
    # region (no depth jump where they touch) but shows up at the side of the box; skip such levels.
    box_cu, box_w = 0.5 * (b[0] + b[2]), b[2] - b[0]
    if centre_test == "foot":
        foot_z = float(table_z) if table_z is not None else float(np.percentile(pts[:, 2], 1))
        T_cam_world = invert_pose(T)

    def column(inband):
        if centre_test == "band":
            return float(u[inband].mean())
        mid = 0.5 * (np.percentile(pts[inband, :2], trim, axis=0) + np.percentile(pts[inband, :2], 100 - trim, axis=0))
        uv, _ = project(transform_points(T_cam_world, np.array([mid[0], mid[1], foot_z])), intr)
        return float(uv[0])

    def _band_parts(inband, level):
        # the band whole, then, when it falls into several clusters in world x, y, each cluster, the largest
        # first, at its own top where that is lower (the band's level may be set by another cluster's higher
        # points; a cluster's own top can be higher, when a neighbour's higher points touch it)
        # (a generator: the clusters are only computed once the whole band has been rejected)
        yield inband, level
        idx = np.flatnonzero(inband)
        parts = [p for p in _xy_clusters(pts[idx, :2], split_cell) if len(p) >= min_points] if len(idx) else []
        if len(parts) <= 1:
            return
        for p in parts:
            m = np.zeros_like(inband)
            m[idx[p]] = True
            yield m, min(level, float(np.percentile(pts[idx[p], 2], 99)))

    def is_centred(m):
        return m.sum() >= 3 and abs(column(m) - box_cu) <= centre_tol * box_w

    remaining = np.ones(len(pts), dtype=bool)
    highest = centred = accepted = None
    for _ in range(8 if accept is None else 24):
        level = float(np.percentile(pts[remaining, 2], 99))
        inband = remaining & (pts[:, 2] >= level - top_band)
        highest = highest or (inband, level)
        if is_centred(inband):
            centred = centred or (inband, level)
        for cand, top in ([(inband, level)] if accept is None else _band_parts(inband, level)):
            if is_centred(cand) and (accept is None or accept(pts[cand], top, pts[~remaining])):
                accepted = (cand, top)
                break
        if accepted is not None:
            break
        remaining &= pts[:, 2] < level - top_band
        if remaining.sum() < min_points:
            break
    # the first centred band that ``accept`` takes, else the first centred one, else the highest
    chosen = accepted or centred or highest
    band, top = chosen
    band = pts[band]
    if len(band) < 3:
        band = pts
    # Percentiles of a shape symmetric about its axis are symmetric, so the trimmed midrange is the axis
    # while a few stray points of a neighbour at the same height are trimmed.
    lo = np.percentile(band[:, :2], trim, axis=0)
    hi = np.percentile(band[:, :2], 100 - trim, axis=0)
    xy = 0.5 * (lo + hi)
    if table_z is not None:
        zc = 0.5 * (top + float(table_z))
    else:
        zc = 0.5 * (top + float(np.percentile(pts[:, 2], 1)))
    return BoxEstimate(position=np.array([xy[0], xy[1], zc]), top_z=top, half_extents_xy=0.5 * (hi - lo),
                       num_points=int(len(pts)), used_table=table_z is not None)


def estimate_support_z(depth, intr: Intrinsics, T_world_cam, *, bin_size: float = 0.004,
                       min_fraction: float = 0.1) -> float:
    """Height (metres, world z) of the highest horizontal plane that covers at least ``min_fraction`` of
    the depth image's readings, e.g. the table top under the objects (the floor is lower, object tops
    cover less). Histogram of world z in ``bin_size`` bins; the chosen bin's points are averaged.

    Raises: ValueError if no plane covers ``min_fraction`` (or there are no readings), or on bad inputs."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_cam must be a finite [4, 4], got shape {T.shape}")
    pts, valid = depth_to_points(depth, intr, T)
    z = pts[..., 2][valid]
    if len(z) == 0:
        raise ValueError("depth image has no readings")
    lo = z.min()
    idx = np.floor((z - lo) / bin_size).astype(np.int64)
    counts = np.bincount(idx)
    # A plane can straddle two bins: count pairs of neighbouring bins.
    pair = counts + np.r_[counts[1:], 0]
    ok = np.nonzero(pair >= min_fraction * len(z))[0]
    if len(ok) == 0:
        raise ValueError(f"no horizontal plane covers {min_fraction:.0%} of the depth readings")
    k = ok.max()
    sel = (idx == k) | (idx == k + 1)
    return float(z[sel].mean())


def object_position_from_box(box, depth, intr: Intrinsics, T_world_cam, *, table_z: float | None = None,
                             **kwargs) -> np.ndarray:
    """World position [3] float64 (metres) of the object centre in a detection box; see
    :func:`estimate_from_box` for the method, arguments and what it raises."""
    return estimate_from_box(box, depth, intr, T_world_cam, table_z=table_z, **kwargs).position
