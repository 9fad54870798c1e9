"""jaxhand.perception.bottle (a bottle's cap chosen by which upright bottle explains its box) and its use in localize.

References: z-depth images ray-cast here in float64 NumPy from the geometry (bottles as stacks of capped vertical
cylinders: body, shoulder steps, neck, cap; the table plane), no renderer. Each case names the edge it checks: a
bottle alone, a taller bottle behind whose cap is the box's highest point, a bottle whose lower body a shorter
bottle in front hides, two bottles of one height whose caps share a band, sensor-like noise and dropouts, a stray
high point, an empty table.
"""

import numpy as np

from jaxhand.perception import bottle as B
from jaxhand.perception import localize as L

import raycast as R

TABLE_Z, INTR = R.TABLE_Z, R.INTR
_camera = R.camera
_rays, _box_of = R.rays, R.box_of


def _hit_cylinder(o, r, x, y, radius, z0, z1):
    """Ray parameter (= z-depth) of the first hit of a solid vertical cylinder (side or top disc), inf if missed."""
    ox, oy = o[0] - x, o[1] - y
    a = r[..., 0] ** 2 + r[..., 1] ** 2
    b = 2 * (ox * r[..., 0] + oy * r[..., 1])
    c = ox ** 2 + oy ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
        z_side = o[2] + t_side * r[..., 2]
        side = np.where((disc >= 0) & (t_side > 0) & (z_side >= z0) & (z_side <= z1), t_side, np.inf)
        t_top = (z1 - o[2]) / r[..., 2]
        px, py = ox + t_top * r[..., 0], oy + t_top * r[..., 1]
        top = np.where((t_top > 0) & (px ** 2 + py ** 2 <= radius ** 2), t_top, np.inf)
    return np.minimum(side, top)


def _bottle(x, y, radius=0.0325, height=0.20, neck=0.014, neck_len=0.04, shoulder=0.04):
    """Capped cylinders of a bottle standing on the table at (x, y): body, three shoulder steps, neck, cap
    (radius 1.12 neck, 1.2 cm tall, as the simulator's visual bottle)."""
    z = TABLE_Z
    parts = [(radius, z, z + height - neck_len - shoulder)]
    for k in range(3):
        rk = radius - (k + 1) / 4 * (radius - neck)
        parts.append((rk, z + height - neck_len - shoulder, z + height - neck_len - shoulder + (k + 1) / 3 * shoulder))
    parts += [(neck, z, z + height - 0.012), (1.12 * neck, z + height - 0.012, z + height)]
    return [(x, y) + p for p in parts]


def _render(T, bottles):
    """z-depth [H, W] float32 (metres) and the index of the bottle seen ([H, W], -1 the table)."""
    r, o = _rays(T)
    with np.errstate(divide="ignore"):
        hits = [np.where(r[..., 2] < 0, (TABLE_Z - o[2]) / r[..., 2], np.inf)]
    owner = [-1]
    for k, bt in enumerate(bottles):
        for part in bt:
            hits.append(_hit_cylinder(o, r, *part))
            owner.append(k)
    t = np.stack(hits)
    i = np.argmin(t, axis=0)
    depth = np.take_along_axis(t, i[None], 0)[0]
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), np.asarray(owner)[i]


def _localize_err(T, depth, box, x, y):
    lo = L.localize("bottle", box, depth, INTR, T, table_z=TABLE_Z)
    return float(np.linalg.norm(lo.position[:2] - [x, y])), lo


def test_lone_bottle_exact():
    """A bottle alone: the fit's axis, cap level and body radius are the geometry's."""
    T = _camera()
    depth, seg = _render(T, [_bottle(0.01, 0.02, radius=0.033, height=0.2)])
    box = _box_of(seg, 0)
    fit = B.fit_bottle(depth, INTR, T, box, TABLE_Z, search_box=L._pad_box(box, L.BOTTLE_BOX_PAD, INTR))
    assert fit is not None and fit.candidates == 1
    assert np.linalg.norm(fit.axis - [0.01, 0.02]) < 0.5e-3
    assert abs(fit.top_z - (TABLE_Z + 0.2)) < 1e-3
    assert abs(fit.body_radius - 0.033) < 0.5e-3
    err, lo = _localize_err(T, depth, box, 0.01, 0.02)
    assert err < 1e-3 and abs(lo.height - 0.2) < 1e-3


def test_taller_bottle_behind():
    """Edge case: a 22 cm bottle 6.8 cm behind a 18 cm one, touching it in the image without a depth jump; its
    cap is the highest point of the front bottle's (widened) box, and the front bottle, not the one behind, is
    located (the top band alone: 29 mm off)."""
    T = _camera()
    depth, seg = _render(T, [_bottle(0.0, 0.0, height=0.18), _bottle(0.02, 0.065, height=0.22)])
    box = _box_of(seg, 0)
    err, lo = _localize_err(T, depth, box, 0.0, 0.0)
    assert err < 1.5e-3 and abs(lo.height - 0.18) < 2e-3


def test_bottle_behind_a_shorter_one_in_front():
    """Edge case: the detected bottle stands behind a shorter bottle that hides its lower body; the front
    bottle's region is the larger in the box, but the box is the rear bottle's (the top band alone: 78 mm off,
    the front bottle's cap)."""
    T = _camera(elevation_deg=35.0)
    depth, seg = _render(T, [_bottle(0.0, 0.0, height=0.22), _bottle(0.02, -0.075, height=0.185)])
    box = _box_of(seg, 0)
    err, lo = _localize_err(T, depth, box, 0.0, 0.0)
    assert err < 2e-3 and abs(lo.height - 0.22) < 2e-3
    box1 = _box_of(seg, 1)  # and the front bottle's own box still gives the front bottle
    err1, _ = _localize_err(T, depth, box1, 0.02, -0.075)
    assert err1 < 1.5e-3


def test_two_caps_at_one_height():
    """Edge case: two 20 cm bottles, one 6.8 cm behind the other: their caps share a top band, whose midrange
    lies between them (the top band alone: 31-33 mm off); each box gets its own bottle."""
    T = _camera()
    depth, seg = _render(T, [_bottle(0.0, 0.0), _bottle(0.02, 0.065)])
    for k, xy in enumerate([(0.0, 0.0), (0.02, 0.065)]):
        err, _ = _localize_err(T, depth, _box_of(seg, k), *xy)
        assert err < 1.5e-3, (k, err)


def test_noise_and_dropouts():
    """Edge case: Kinect-like depth (Gaussian noise of 1.5 mm, 2% of pixels without a reading) on the taller
    bottle behind: still the front bottle, within 4 mm."""
    T = _camera()
    depth, seg = _render(T, [_bottle(0.0, 0.0, height=0.18), _bottle(0.02, 0.065, height=0.22)])
    rng = np.random.default_rng(0)
    d = depth.astype(np.float64) + rng.normal(0.0, 0.0015, depth.shape)
    d[rng.random(depth.shape) < 0.02] = 0.0
    err, lo = _localize_err(T, d.astype(np.float32), _box_of(seg, 0), 0.0, 0.0)
    assert err < 4e-3 and abs(lo.height - 0.18) < 5e-3


def test_stray_high_point_is_not_a_cap():
    """Edge case: a single point 10 cm over the cap (a flying pixel) seeds no candidate; the cap is found."""
    pts = np.array([[0.0, 0.0, TABLE_Z + 0.2]] * 1 + [[0.3, 0.3, TABLE_Z + 0.3]], np.float64)
    ring = np.stack(np.meshgrid(np.linspace(-0.012, 0.012, 9), np.linspace(-0.012, 0.012, 9)), -1).reshape(-1, 2)
    pts = np.concatenate([pts, np.c_[ring, np.full(len(ring), TABLE_Z + 0.2)]])
    cands = B.cap_candidates(pts, TABLE_Z)
    assert len(cands) == 1
    centre, top, half, _ = cands[0]
    assert np.linalg.norm(centre) < 1e-9 and abs(top - (TABLE_Z + 0.2)) < 1e-9 and abs(half.mean() - 0.012) < 1e-3


def test_empty_table_has_no_bottle():
    """Edge case: nothing over 13 cm above the table: no cap, no fit."""
    T = _camera()
    depth, _ = _render(T, [])
    assert B.fit_bottle(depth, INTR, T, [200, 150, 260, 300], TABLE_Z) is None
