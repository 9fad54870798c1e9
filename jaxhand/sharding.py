"""Batched grasp search over several devices with ``jax.sharding``: the candidate (batch) axis is split over a
1-D device mesh, everything else is replicated, and XLA partitions the jitted solver (computation follows the
data; no hand-written scheduler). On one device this is the plain call.

    mesh = batch_mesh()                                   # all local devices on axis "batch"
    sol = solve_sharded(hand, targets, key, mesh=mesh, num_seeds=8)

Batches that do not divide by the device count are padded by repeating the last row and cut back afterwards,
so results equal the unsharded call row for row (the IK is independent per target).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxhand import ik as _ik

__all__ = ["batch_mesh", "shard_batch", "solve_sharded"]


def batch_mesh(devices=None, axis: str = "batch") -> Mesh:
    """A 1-D mesh over ``devices`` (default: ``jax.local_devices()``) with the single axis ``axis``."""
    devs = list(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("batch_mesh needs at least one device")
    return Mesh(np.asarray(devs), (axis,))


def _pad_rows(x, n: int):
    b = x.shape[0]
    if b % n == 0:
        return x
    idx = np.minimum(np.arange(-(-b // n) * n), b - 1)
    return x[idx]


def shard_batch(tree, mesh: Mesh, axis: str | None = None):
    """Pads every leaf's leading axis to a multiple of the mesh size and places it split over ``axis``.

    Returns: (sharded tree, original batch size). Raises ValueError for leaves of different batch sizes."""
    axis = mesh.axis_names[0] if axis is None else axis
    n = mesh.shape[axis]
    leaves = jax.tree.leaves(tree)
    sizes = {int(np.shape(x)[0]) for x in leaves}
    if len(sizes) != 1:
        raise ValueError(f"leaves have different batch sizes {sorted(sizes)}")
    b = sizes.pop()
    sharding = NamedSharding(mesh, P(axis))
    placed = jax.tree.map(lambda x: jax.device_put(_pad_rows(jnp.asarray(x), n), sharding), tree)
    return placed, b


def solve_sharded(hand, fingertip_targets, key, *, mesh: Mesh | None = None, fingers=None, wrist_target=None,
                  **kwargs) -> _ik.IKResult:
    """:func:`jaxhand.ik.solve` with the batch split over ``mesh`` (default: all local devices).

    ``fingers`` may be None, names/indices (shared by all rows) or a ``[B, 5]`` mask (sharded with the targets);
    ``wrist_target`` a scalar or ``[B]``; ``tip_directions`` ``[B, 5, 3]`` is sharded too. Other keyword arguments go to ``ik.solve``. Returns an ``IKResult``
    with ``[B, ...]`` fields, equal to the unsharded solve."""
    mesh = batch_mesh() if mesh is None else mesh
    rows = {"targets": jnp.asarray(fingertip_targets)}
    if fingers is not None and np.ndim(fingers) == 2:
        rows["fingers"] = jnp.asarray(fingers)
    if wrist_target is not None and np.ndim(wrist_target) == 1:
        rows["wrist"] = jnp.asarray(wrist_target)
    if kwargs.get("tip_directions") is not None:
        rows["tip_directions"] = jnp.asarray(kwargs.pop("tip_directions"))
    placed, b = shard_batch(rows, mesh)
    res = _ik.solve(hand, placed["targets"], key, fingers=placed.get("fingers", fingers),
                    wrist_target=placed.get("wrist", wrist_target), tip_directions=placed.get("tip_directions"),
                    **kwargs)
    return jax.tree.map(lambda x: x[:b] if getattr(x, "ndim", 0) and x.shape[0] == placed["targets"].shape[0]
                        else x, res)
