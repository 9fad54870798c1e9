"""What the depth image shows near the target that no perceived object explains, as static boxes.

The validation models the target and its localized neighbours as objects of their classes. A neighbour the
detector missed, labelled with a wrong class or localized off (an occluded bowl whose visible rim is half its
own) is then absent or misplaced in the validation, and grasps pass there that hit it on the table (the
diagnosis of experiments/results/pipeline/pipeline.md: on the seed-4242 scenes, 4 of 18 failed runs held the perceived
target among the true neighbours' stand-ins and failed among the true neighbours).

:func:`unexplained_boxes` turns the depth readings above the table, around the target, that lie outside
every modelled object, into a 2.5D occupancy: per ``cell`` x ``cell`` column of the world's xy grid with at
least ``min_points`` such readings, a box from the table up to the highest of them (what the camera cannot see
below a surface is taken as solid, the conservative reading of one view). The boxes enter the validation as
static geoms (:func:`jaxhand.sim.validation_xml`'s ``static_boxes``).
"""
from __future__ import annotations

import numpy as np

from jaxhand.world import camera as cam

__all__ = ["unexplained_boxes"]


def unexplained_boxes(depth, intr: cam.Intrinsics, T_world_cam, table_z: float, centre_xy, keep_out=(), *,
                      radius: float = 0.25, cell: float = 0.015, min_points: int = 4, min_height: float = 0.01,
                      margin: float = 0.01, max_boxes: int = 64) -> np.ndarray:
    """Static occupancy boxes of the depth readings that no modelled object explains (module docstring).

    Args:
      depth: [H, W] float z-depth metres (0 / non-finite: no reading). intr, T_world_cam: the camera.
      table_z: the table height (metres). centre_xy: [2] world xy of the target (metres).
      keep_out: sequence of ``(xy [2], r, top_z)``: vertical cylinders of the modelled objects (the target
        included); readings within ``r + margin`` of ``xy`` horizontally and below ``top_z + margin`` are
        explained.
      radius: only readings within this horizontal distance of ``centre_xy`` count (the hand's workspace
        around the grasp). cell: grid pitch (metres). min_points: readings per cell for a box (fewer is
        noise). min_height: readings less than this above the table are the table.
      max_boxes: at most this many boxes, the cells nearest ``centre_xy`` first.

    Returns: float64 ``[M, 6]``: box centre (x, y, z) and half sizes (hx, hy, hz) in the world, metres;
    ``M = 0`` when everything seen is explained.

    Raises: ValueError for a depth image of the wrong shape or a non-finite pose, centre or table height.
    """
    d = np.asarray(depth, np.float64)
    if d.shape != (intr.height, intr.width):
        raise ValueError(f"depth must be [{intr.height}, {intr.width}] for these intrinsics, got {d.shape}")
    T = np.asarray(T_world_cam, np.float64)
    c = np.asarray(centre_xy, np.float64).reshape(-1)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)) or c.shape != (2,) or not np.all(np.isfinite(c)) \
            or not np.isfinite(table_z):
        raise ValueError("T_world_cam must be a finite [4, 4], centre_xy 2 finite numbers, table_z finite")
    ok = np.isfinite(d) & (d > 0)
    grid = cam.pixel_grid(intr.height, intr.width)
    pts = cam.transform_points(T, cam.unproject(grid[ok], d[ok], intr))          # [P, 3]
    pts = pts[(pts[:, 2] > table_z + min_height) & (np.linalg.norm(pts[:, :2] - c, axis=1) <= radius)]
    for xy, r, top in keep_out:
        near = np.linalg.norm(pts[:, :2] - np.asarray(xy, np.float64)[:2], axis=1) <= r + margin
        pts = pts[~(near & (pts[:, 2] <= top + margin))]
    if len(pts) == 0:
        return np.zeros((0, 6))
    ij = np.floor((pts[:, :2] - c) / cell).astype(np.int64)
    cells, inv, count = np.unique(ij, axis=0, return_inverse=True, return_counts=True)
    top = np.full(len(cells), -np.inf)
    np.maximum.at(top, inv.reshape(-1), pts[:, 2])
    keep = count >= min_points
    cells, top = cells[keep], top[keep]
    ctr = c + (cells + 0.5) * cell
    order = np.argsort(np.linalg.norm(ctr - c, axis=1), kind="stable")[:max_boxes]
    ctr, top = ctr[order], top[order]
    hz = 0.5 * (top - table_z)
    return np.column_stack([ctr, table_z + hz, np.full((len(ctr), 2), 0.5 * cell), hz])
