"""jaxhand.perception.vessel (a cup's or bowl's rim chosen by which upright vessel explains its box) and its use in
localize.

References: z-depth images ray-cast here in float64 NumPy from the geometry (an open vessel as a thin-walled
vertical cylinder: outer side, the rim's annulus, the inner side and the floor seen through the opening; solid
cylinders for a can or a bottle's body; the table plane), no renderer. Each case names the edge it checks: a vessel
alone, one whose region joins a taller neighbour's (in front, hiding half of it, or behind), an empty table.
"""

import numpy as np

from jaxhand.perception import localize as L
from jaxhand.perception import vessel as V
from jaxhand.world import camera as C

import raycast as R

TABLE_Z, INTR = R.TABLE_Z, R.INTR
_camera = R.camera
_rays, _box_of = R.rays, R.box_of


def _roots(o, r, x, y, radius):
    ox, oy = o[0] - x, o[1] - y
    a = r[..., 0] ** 2 + r[..., 1] ** 2
    b = 2 * (ox * r[..., 0] + oy * r[..., 1])
    c = ox ** 2 + oy ** 2 - radius ** 2
    disc = b * b - 4 * a * c
    s = np.sqrt(np.maximum(disc, 0))
    return disc >= 0, (-b - s) / (2 * a), (-b + s) / (2 * a)


def _at_z(o, r, z):
    t = (z - o[2]) / r[..., 2]
    return t, o[0] + t * r[..., 0], o[1] + t * r[..., 1]


def _solid(o, r, x, y, radius, height):
    """First hit (ray parameter = z-depth) of a solid upright cylinder on the table, inf if missed."""
    with np.errstate(invalid="ignore", divide="ignore"):
        ok, t0, _ = _roots(o, r, x, y, radius)
        z = o[2] + t0 * r[..., 2]
        side = np.where(ok & (t0 > 0) & (z >= TABLE_Z) & (z <= TABLE_Z + height), t0, np.inf)
        t, px, py = _at_z(o, r, TABLE_Z + height)
        top = np.where((t > 0) & ((px - x) ** 2 + (py - y) ** 2 <= radius ** 2), t, np.inf)
    return np.minimum(side, top)


def _vessel(o, r, x, y, radius, height, wall=0.003, floor=0.005):
    """First hit of an open thin-walled upright cylinder (outer radius ``radius``, ``wall`` thick, its floor
    ``floor`` thick): outer side, rim annulus, and through the opening the inner side or the floor."""
    z1, ri = TABLE_Z + height, radius - wall
    with np.errstate(invalid="ignore", divide="ignore"):
        ok, t0, _ = _roots(o, r, x, y, radius)
        z = o[2] + t0 * r[..., 2]
        side = np.where(ok & (t0 > 0) & (z >= TABLE_Z) & (z <= z1), t0, np.inf)
        t, px, py = _at_z(o, r, z1)
        q = (px - x) ** 2 + (py - y) ** 2
        rim = np.where((t > 0) & (q <= radius ** 2) & (q > ri ** 2), t, np.inf)
        into = (t > 0) & (q <= ri ** 2)
        oki, _, t1 = _roots(o, r, x, y, ri)
        zi = o[2] + t1 * r[..., 2]
        inner = np.where(into & oki & (zi >= TABLE_Z + floor) & (zi <= z1), t1, np.inf)
        tf, fx, fy = _at_z(o, r, TABLE_Z + floor)
        bottom = np.where(into & ((fx - x) ** 2 + (fy - y) ** 2 <= ri ** 2), tf, np.inf)
    return np.minimum.reduce([side, rim, np.minimum(inner, bottom)])


def _render(T, objects):
    """z-depth [H, W] float32 (metres) and the index of the object seen ([H, W], -1 the table); ``objects``:
    ``("vessel" | "solid", x, y, radius, height)``."""
    r, o = _rays(T)
    with np.errstate(divide="ignore"):
        hits = [np.where(r[..., 2] < 0, (TABLE_Z - o[2]) / r[..., 2], np.inf)]
    for kind, *g in objects:
        hits.append((_vessel if kind == "vessel" else _solid)(o, r, *g))
    t = np.stack(hits)
    i = np.argmin(t, axis=0)
    depth = np.take_along_axis(t, i[None], 0)[0]
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32), i - 1


def _check(kind, objects, x, y, radius, height, tol=2e-3):
    T = _camera()
    depth, seg = _render(T, objects)
    box = _box_of(seg, 0)
    fit = V.fit_vessel(depth, INTR, T, box, TABLE_Z, kind)
    assert fit is not None
    assert np.linalg.norm(fit.centre - [x, y]) < tol, fit
    assert abs(fit.top_z - (TABLE_Z + height)) < 1.5e-3
    assert abs(fit.radius - (radius - 0.0015)) < 2e-3     # the rim's centre line
    lo = L.localize(kind, box, depth, INTR, T, table_z=TABLE_Z)
    assert np.linalg.norm(lo.position[:2] - [x, y]) < tol
    assert abs(lo.height - height) < 1.5e-3
    assert abs(lo.spec.params["radius_top"] - radius) < 3e-3
    return lo


def test_lone_cup_and_bowl():
    """A cup and a bowl alone: the chosen rim is the geometry's."""
    _check("cup", [("vessel", 0.01, 0.02, 0.04, 0.085)], 0.01, 0.02, 0.04, 0.085)
    _check("bowl", [("vessel", -0.01, 0.0, 0.068, 0.06)], -0.01, 0.0, 0.068, 0.06)


def test_cup_half_hidden_by_a_taller_can_in_front():
    """Edge case: a 12 cm can in front of a 8.5 cm cup hides half of it; the can's top and its side at the
    cup's level are rim candidates of a cup's size, and the cup's own rim is chosen (a depth jump separates the
    two here, so the top band alone is right too: 1.1 mm)."""
    _check("cup", [("vessel", 0.0, 0.0, 0.04, 0.085), ("solid", 0.03, -0.075, 0.032, 0.12)], 0.0, 0.0, 0.04, 0.085)


def test_bowl_before_a_bottle_body_behind():
    """Edge case: a 20 cm cylinder (a bottle's body) stands right behind a bowl, touching it in the image; its
    side at the bowl's level joins the top band (the band alone: 8.2 mm off, its level 3.7 mm high), and the
    bowl's own whole rim is chosen."""
    _check("bowl", [("vessel", 0.0, 0.0, 0.068, 0.055), ("solid", 0.02, 0.105, 0.033, 0.20)], 0.0, 0.0, 0.068, 0.055)


def test_empty_table_has_no_rim():
    """No vessel: an empty table gives no rim candidates (and fit_vessel None)."""
    T = _camera()
    depth, _ = _render(T, [])
    pts = C.depth_to_points(depth, INTR, T)[0].reshape(-1, 3)
    assert V.rim_candidates(pts, TABLE_Z, "cup") == []
    assert V.fit_vessel(depth, INTR, T, [200, 150, 300, 250], TABLE_Z, "bowl") is None
