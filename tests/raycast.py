"""Shared by the perception tests that ray-cast their own depth images (tests/test_face.py, test_bottle.py,
test_vessel.py): the table height, the Kinect v2 intrinsics, a camera looking down at the table, every pixel's
world ray and a segment's padded box. Float64 NumPy from the geometry, no renderer."""
import math

import numpy as np

from jaxhand.world import camera as C

TABLE_Z = 0.75
INTR = C.kinect_v2_intrinsics()


def camera(target=(0.0, 0.0, TABLE_Z), distance=0.8, elevation_deg=45.0, azimuth_deg=10.0):
    """``T_world_cam`` [4, 4] of a camera ``distance`` metres from ``target``, ``elevation_deg`` above the table
    and ``azimuth_deg`` around it from the -y side, looking at ``target``."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    back = np.array([math.sin(az), -math.cos(az), 0.0]) * math.cos(el) + np.array([0.0, 0.0, math.sin(el)])
    return C.look_at(np.asarray(target) + distance * back, target)


def rays(T, intr=INTR):
    """World ray per unit z-depth [H, W, 3] of every pixel centre, and the camera centre [3]."""
    v, u = np.mgrid[0:intr.height, 0:intr.width] + 0.5
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    return d @ T[:3, :3].T, T[:3, 3]


def box_of(seg, k, pad=0.05, intr=INTR):
    """xyxy box [4] of segment ``k``'s pixels in ``seg`` [H, W], padded by ``pad`` of its size, clipped to the
    image."""
    ii, jj = np.nonzero(seg == k)
    b = np.array([jj.min(), ii.min(), jj.max() + 1, ii.max() + 1], np.float64)
    w, h = b[2] - b[0], b[3] - b[1]
    return np.array([max(b[0] - pad * w, 0), max(b[1] - pad * h, 0), min(b[2] + pad * w, intr.width),
                     min(b[3] + pad * h, intr.height)])
