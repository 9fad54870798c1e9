"""jaxhand.perception.face (a cube's top face fitted as a square of its known side) and its use in localize.

References: z-depth images ray-cast here in float64 NumPy from the geometry (boxes of known pose and size, a
sphere, the table plane), no renderer; brute-force loops for the window statistics. Each case names the edge it
checks: a face partly hidden by a taller box in front, a neighbour whose top is 4 mm higher touching the cube, a
face cut by the image border, sensor-like noise and dropouts, a ball (no face), an empty table (no face).
"""
import functools
import math

import numpy as np
import pytest

from jaxhand.perception import depth as D
from jaxhand.perception import face as F
from jaxhand.perception import region
from jaxhand.perception import localize as L

import raycast as R

TABLE_Z, INTR = R.TABLE_Z, R.INTR
_camera = functools.partial(R.camera, distance=0.7, elevation_deg=50.0)
_rays, _box_of = R.rays, R.box_of


def _hit_box(o, r, centre, half, yaw):
    """Ray parameter (= z-depth) of the first hit of an oriented box (slab method), inf where missed."""
    c, s = math.cos(yaw), math.sin(yaw)
    Rt = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # world -> box frame
    ol, rl = Rt @ (o - np.asarray(centre)), r @ Rt.T
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half) - ol) / rl, (np.asarray(half) - ol) / rl
    tn = np.nanmax(np.minimum(t1, t2), axis=-1)
    tf = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where((tn <= tf) & (tf > 0), tn, np.inf)


def _hit_sphere(o, r, centre, radius):
    oc = o - np.asarray(centre)
    a, b, c = np.sum(r * r, -1), 2 * np.sum(r * oc, -1), oc @ oc - radius ** 2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _render(T, boxes=(), spheres=()):
    """z-depth [H, W] float32 (metres) and the index of the primitive seen ([H, W]: boxes, then spheres, -1 the
    table) of ``boxes`` ``(centre, half extents, yaw)`` and ``spheres`` ``(centre, radius)`` on the table plane."""
    r, o = _rays(T)
    with np.errstate(divide="ignore"):
        table = np.where(r[..., 2] < 0, (TABLE_Z - o[2]) / r[..., 2], np.inf)
    hits = [table] + [_hit_box(o, r, *b) for b in boxes] + [_hit_sphere(o, r, *s) for s in spheres]
    t = np.stack(hits)
    k = np.argmin(t, axis=0)
    depth = np.take_along_axis(t, k[None], 0)[0]
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), k - 1


def _cube(edge, x, y, yaw):
    return ((x, y, TABLE_Z + edge / 2), (edge / 2,) * 3, yaw)


def _yaw_err(a, b):
    return abs((a - b + math.pi / 4) % (math.pi / 2) - math.pi / 4)


EDGES = (0.0295, 0.0805)


def _fit(depth, T, box):
    out = F.fit_cube_top(depth, INTR, T, box, TABLE_Z, EDGES)
    assert out is not None
    return out


def test_fully_seen_cube_face_exact():
    """Edge case: nothing hides the face. Centre within 1 mm, yaw within 1 degree, level within 0.5 mm, and the
    depth pins the square (no spread)."""
    T = _camera()
    edge, yaw = 0.055, 0.4
    depth, seg = _render(T, [_cube(edge, 0.01, 0.02, yaw)])
    fit, top = _fit(depth, T, _box_of(seg, 0))
    assert np.linalg.norm(fit.centre - [0.01, 0.02]) < 1e-3
    assert math.degrees(_yaw_err(fit.yaw, yaw)) < 1.0
    assert abs(top - (TABLE_Z + edge)) < 5e-4
    assert np.all(fit.spread <= 1e-3) and fit.free <= 0.01 * fit.face and fit.over == 0


def test_face_hidden_by_a_taller_box_in_front():
    """Edge case: a 12 cm box in front hides the near third of the face (the cube's visible box still spans it
    sideways). The top band's midrange (estimate_from_box) is off by more than 5 mm, the fitted square within
    2 mm, and localize reports the square's centre."""
    T = _camera(azimuth_deg=0.0)
    edge = 0.06
    cube = _cube(edge, 0.0, 0.0, 0.3)
    wall = ((0.0, -0.075, TABLE_Z + 0.06), (0.05, 0.01, 0.06), 0.0)  # 12 cm tall, 2 cm thick, 4.5 cm in front
    depth, seg = _render(T, [cube, wall])
    box = _box_of(seg, 0)
    alone, seg_alone = _render(T, [cube])
    top_px = np.sum((seg == 0) & (np.abs(_world_z(depth, T) - (TABLE_Z + edge)) < 1e-4))
    full_px = np.sum((seg_alone == 0) & (np.abs(_world_z(alone, T) - (TABLE_Z + edge)) < 1e-4))
    assert 0.4 * full_px < top_px < 0.8 * full_px  # a third of the face is hidden
    band = D.estimate_from_box(box, depth, INTR, T, table_z=TABLE_Z)
    assert np.linalg.norm(band.position[:2]) > 5e-3  # the failure the fit removes
    fit, top = _fit(depth, T, box)
    assert np.linalg.norm(fit.centre) < 2e-3 and abs(top - (TABLE_Z + edge)) < 5e-4
    lo = L.localize("cube", box, depth, INTR, T, table_z=TABLE_Z)
    assert np.linalg.norm(lo.position - [0.0, 0.0, TABLE_Z + edge / 2]) < 2e-3 and L.plausible(lo, tol=0)


def _world_z(depth, T):
    r, o = _rays(T)
    return o[2] + depth.astype(np.float64) * r[..., 2]


def test_touching_neighbour_4mm_taller_is_not_taken():
    """Edge case: a cube 4 mm taller touches the target and reaches into its box; the level whose square would
    also cover face points past the box (the neighbour's) loses, and the target's own face is found."""
    T = _camera(azimuth_deg=0.0)
    a, b = _cube(0.046, -0.02, 0.025, 0.5), _cube(0.050, 0.015, -0.012, 0.5)
    depth, seg = _render(T, [a, b])
    box = _box_of(seg, 0)
    assert np.sum(seg[int(box[1]):int(box[3]), int(box[0]):int(box[2])] == 1) > 50  # the neighbour is in the box
    fit, top = _fit(depth, T, box)
    assert abs(top - (TABLE_Z + 0.046)) < 1e-3
    assert np.linalg.norm(fit.centre - [-0.02, 0.025]) < 2e-3


def test_face_cut_by_the_image_border():
    """Edge case: the cube sits across the left image border (a third of its face outside); the visible right
    edge and the known side still place the square within 2 mm."""
    T = _camera()
    r, o = _rays(T)
    # the world point on the top plane seen at column 0, the image's middle row
    ray = r[INTR.height // 2, 0]
    top = TABLE_Z + 0.05
    p = o + (top - o[2]) / ray[2] * ray
    x = p[0] + 0.01  # the face's centre 1 cm inside the image: more than a fifth of it outside
    depth, seg = _render(T, [_cube(0.05, x, p[1], 0.0)])
    box = _box_of(seg, 0)
    assert box[0] == 0.0
    fit, lev = _fit(depth, T, box)
    assert np.linalg.norm(fit.centre - [x, p[1]]) < 2e-3 and abs(lev - top) < 5e-4


def test_noise_and_dropouts():
    """Edge case: Kinect-like depth (Gaussian noise of 2 mm along the ray, 2% of pixels without a reading, a
    one-pixel band without readings along depth jumps). Centre within 2.5 mm, yaw within 3 degrees, level within
    1.5 mm; the same input gives the same fit bit for bit."""
    T = _camera(azimuth_deg=-20.0)
    edge, yaw = 0.065, -0.6
    depth, seg = _render(T, [_cube(edge, 0.03, -0.01, yaw), ((-0.06, 0.07, TABLE_Z + 0.05), (0.03, 0.03, 0.05), 0.2)])
    rng = np.random.default_rng(0)
    d = depth.astype(np.float64) + rng.normal(0.0, 0.002, depth.shape)
    jump = np.zeros(depth.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(depth, axis=1)) > 0.02
    jump[1:] |= np.abs(np.diff(depth, axis=0)) > 0.02
    d[jump | (rng.random(depth.shape) < 0.02)] = 0.0
    d = d.astype(np.float32)
    box = _box_of(seg, 0)
    fit, top = _fit(d, T, box)
    assert np.linalg.norm(fit.centre - [0.03, -0.01]) < 2.5e-3
    assert math.degrees(_yaw_err(fit.yaw, yaw)) < 3.0 and abs(top - (TABLE_Z + edge)) < 1.5e-3
    again, top2 = _fit(d.copy(), T, box.copy())
    assert top2 == top and np.array_equal(again.centre, fit.centre) and again.yaw == fit.yaw
    lo = L.localize("cube", box, d, INTR, T, table_z=TABLE_Z)
    assert np.linalg.norm(lo.position[:2] - [0.03, -0.01]) < 2.5e-3 and L.plausible(lo, tol=0)


def test_ball_has_no_cube_face():
    """Edge case: a 6 cm ball boxed as a cube. Whatever square a level gets holds the crown seen above it, so
    localize's test rejects the fit (and the band's measurements, a crown, do not fit a cube)."""
    T = _camera()
    depth, seg = _render(T, spheres=[((0.0, 0.0, TABLE_Z + 0.03), 0.03)])
    box = _box_of(seg, 0)
    assert L._cube_top(box, depth, INTR, T, TABLE_Z) is None
    assert not L.plausible(L.localize("cube", box, depth, INTR, T, table_z=TABLE_Z))


def test_empty_table_has_no_face():
    """Edge case: a box over the bare table: no level in a cube's range, so no fit."""
    T = _camera()
    depth, _ = _render(T)
    assert F.fit_cube_top(depth, INTR, T, [240, 200, 280, 240], TABLE_Z, EDGES) is None
    assert F.fit_square_face(depth, INTR, T, [240, 200, 280, 240], TABLE_Z + 0.05, 0.05) is None


def test_plane_evidence_labels_against_geometry():
    """Each label against the ray-cast primitive: face pixels are the cube's top (seen within 2.5 mm of it),
    free pixels see the table or the cube's sides below it, and every free ray crosses the top plane outside the
    square (a ray through the face would end on it)."""
    T = _camera()
    edge, yaw = 0.05, 0.2
    depth, seg = _render(T, [_cube(edge, 0.0, 0.0, yaw)])
    box = _box_of(seg, 0)
    xy, face, free, above, in_box = F.plane_evidence(depth, INTR, T, box, TABLE_Z + edge, smooth_px=0)
    assert not above.any()
    c, s = math.cos(yaw), math.sin(yaw)
    local = xy @ np.array([[c, -s], [s, c]])
    inside = np.all(np.abs(local) <= edge / 2 + 1e-6, axis=1)
    assert face.sum() > 100 and np.all(inside[face])
    assert np.all(~inside[free] | (np.abs(local[free]).max(1) > edge / 2 - 1.5e-3))  # within a pixel of the edge


def test_local_median_against_brute_force():
    rng = np.random.default_rng(3)
    z = rng.normal(size=(9, 11))
    z[rng.random(z.shape) < 0.3] = np.nan
    got = region.local_median(z, 2)
    for i in range(9):
        for j in range(11):
            if np.isnan(z[i, j]):
                assert np.isnan(got[i, j])
                continue
            w = z[max(i - 2, 0):i + 3, max(j - 2, 0):j + 3]
            v = np.sort(w[~np.isnan(w)])
            assert got[i, j] == v[(len(v) - 1) // 2]  # the lower median, a value of the window
    assert region.local_median(z, 0) is z


def test_window_sums_against_brute_force():
    rng = np.random.default_rng(4)
    ab = rng.uniform(0, 12, (300, 2))
    w = rng.choice([-1.0, 1.0], 300)
    got = F._window_sums(ab, w, np.zeros(2), (12, 12), 4)
    ij = np.floor(ab).astype(int)
    for a in range(9):
        for b in range(9):
            sel = (ij[:, 0] >= a) & (ij[:, 0] < a + 4) & (ij[:, 1] >= b) & (ij[:, 1] < b + 4)
            assert got[a, b] == pytest.approx(w[sel].sum())


def _ring_regions():
    """labels [40, 60] and world points [40, 60, 3] of four touching regions: 1 and 2 each hold one half of a
    rim (circle of 4 cm about the origin at z = 0.83) in their first row and lower wall points below it; 3 holds
    an arc of another 4 cm circle 9 cm away at the same height; 4 an arc of the first circle 1 cm lower."""
    labels = np.zeros((40, 60), np.int32)
    labels[0:10] = 1
    labels[10:20] = 2
    labels[20:30, :50] = 3
    labels[20:30, 50:] = 4
    world = np.zeros((40, 60, 3))
    top = 0.83

    def fill(rows, cols, centre, a0, a1, z):
        ang = np.linspace(a0, a1, len(cols))
        for r in rows:
            world[r, cols, 0] = centre[0] + 0.04 * np.cos(ang)
            world[r, cols, 1] = centre[1] + 0.04 * np.sin(ang)
            world[r, cols, 2] = z if r == rows[0] else z - 0.02 - 0.001 * (r - rows[0])

    fill(range(0, 10), np.arange(60), (0.0, 0.0), 0.2, math.pi - 0.2, top)             # far rim
    fill(range(10, 20), np.arange(60), (0.0, 0.0), math.pi + 0.2, 2 * math.pi - 0.2, top)  # near rim
    fill(range(20, 30), np.arange(50), (0.09, 0.0), math.pi / 2, 3 * math.pi / 2, top)   # a neighbour's rim
    fill(range(20, 30), np.arange(50, 60), (0.0, 0.0), 1.5 * math.pi, 1.7 * math.pi, top - 0.01)
    area = np.bincount(labels.ravel())[1:]
    return labels, area, world


def test_vessel_split_along_its_rim_is_joined_on_one_ring():
    """jaxhand.perception.depth._merge_ring_parts: the region of a cup's near rim joins the region of its far
    rim (one 4 cm circle), not a touching neighbour whose rim shares the height (another circle), not a region
    on the circle 1 cm lower, and nothing when the ring's radius is outside the range."""
    labels, area, world = _ring_regions()
    out = D._merge_ring_parts(labels, area, labels == 2, world, 0.005, (0.03, 0.05), 5)
    assert np.array_equal(out, (labels == 1) | (labels == 2))
    out = D._merge_ring_parts(labels, area, labels == 2, world, 0.005, (0.05, 0.08), 5)
    assert np.array_equal(out, labels == 2)
    out = D._merge_ring_parts(labels, area, labels == 3, world, 0.005, (0.03, 0.05), 5)
    assert np.array_equal(out, labels == 3)
