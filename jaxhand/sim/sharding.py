"""Batched grasp search over several devices with ``jax.sharding``: the candidate (batch) axis is split over a
1-D device mesh, everything else is replicated. On one device this is the plain call.

    mesh = batch_mesh()                                   # all local devices on axis "batch"
    sol = solve_sharded(hand, targets, key, mesh=mesh, num_seeds=8)
    res = validate_sharded(validator, candidates, mesh=mesh)      # MJX verdicts [B]

IK (:func:`solve_sharded`): the inputs are placed with a ``NamedSharding`` and XLA partitions the jitted solver
(computation follows the data; no hand-written scheduler). Batches that do not divide by the device count are
padded by repeating the last row and cut back afterwards, so results equal the unsharded call row for row (the
IK is independent per target).

MJX validation (:func:`validate_sharded` / :func:`run_sharded`): ``shard_map`` runs the validator's own
``run_mjx`` on each device's block of candidates, with the MJX model replicated. shard_map rather than
sharding propagation because MJX's constraint solver is a ``while_loop`` whose vmapped condition is "any
candidate still iterating": partitioned by XLA, that condition is a cross-device reduction every solver
iteration of every step; per shard it is local, each device stops when its own candidates converge, and no
collective runs at all. Per candidate the result does not depend on its batch neighbours (a vmapped
while_loop freezes finished rows), so the verdicts equal the unsharded ``validate_mjx``. Padding rows are
zero candidates (zero quaternion and approach), which the validator marks ``invalid`` and simulates from its
contact-free stand-in pose; they are cut off the results.
"""
from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxhand.kinematics import ik as _ik

__all__ = ["batch_mesh", "shard_batch", "solve_sharded", "run_sharded", "validate_sharded"]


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
    """:func:`jaxhand.kinematics.ik.solve` with the batch split over ``mesh`` (default: all local devices).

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


# -- MJX grasp validation -------------------------------------------------------------------------------------
# Per validator (weakly held, so a dropped validator frees its compiled functions) and per mesh: the
# shard_map-ped, jitted run_mjx. One compile per (mesh, padded batch size), as run_mjx compiles per batch size.
_VALIDATE_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _pad_candidates(cands, n: int):
    """Pads checked candidates (one or two hands) to a multiple of ``n`` rows with zero candidates (reported
    invalid)."""
    b = cands.batch_size
    pad = -(-b // n) * n - b
    if pad == 0:
        return cands
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)], 0), cands)


def _sharded_run_fn(validator, mesh: Mesh, axis: str):
    per_mesh = _VALIDATE_CACHE.setdefault(validator, {})
    key = (tuple(d.id for d in mesh.devices.flat), mesh.axis_names, axis)
    if key not in per_mesh:
        # run_mjx's first use may build the validator's MJX model inside this shard_map trace: mjx_model builds
        # it under jax.ensure_compile_time_eval (concrete, uncommitted arrays, not tied to this mesh).
        # run_mjx on the local block: its checks run on the block's (static) shapes, its jit inlines here and
        # the MJX model (captured, uncommitted) is replicated onto every device of the mesh.
        body = jax.shard_map(validator.run_mjx, mesh=mesh, in_specs=P(axis), out_specs=P(axis),
                             check_vma=False)
        per_mesh[key] = jax.jit(body)
    return per_mesh[key]


def run_sharded(validator, candidates, *, mesh: Mesh | None = None, axis: str | None = None):
    """``validator.run_mjx(candidates)`` with the candidates split over ``mesh`` (default: all local devices).

    Args:
      validator: ``jaxhand.sim.GraspValidator``.
      candidates: ``jaxhand.sim.GraspCandidates`` (``BimanualCandidates`` for a two-hand validator) with
        ``B >= 1`` rows (any B: padded to a multiple of the device count with invalid zero candidates, cut
        back afterwards).
      mesh: a ``jax.sharding.Mesh``; ``axis`` the mesh axis the batch is split over (default: its first).

    Returns:
      ``(records, ValidationResult)`` as ``run_mjx``, every field ``[B, ...]``, sharded over ``axis`` where B
      divides by the device count (otherwise cut from the padded, sharded arrays).

    Raises:
      ValueError / TypeError: bad candidate shapes or types (``GraspCandidates.checked``), an unknown axis.
    """
    mesh = batch_mesh() if mesh is None else mesh
    axis = mesh.axis_names[0] if axis is None else axis
    if axis not in mesh.axis_names:
        raise ValueError(f"axis {axis!r} is not an axis of the mesh {mesh.axis_names}")
    cands = candidates.checked()
    b = cands.batch_size
    padded = _pad_candidates(cands, mesh.shape[axis])
    placed = jax.device_put(padded, NamedSharding(mesh, P(axis)))
    records, res = _sharded_run_fn(validator, mesh, axis)(placed)
    if padded.batch_size != b:
        records, res = jax.tree.map(lambda x: x[:b], (records, res))
    return records, res


def validate_sharded(validator, candidates, *, mesh: Mesh | None = None, axis: str | None = None):
    """MJX verdicts ``[B]`` (a ``jaxhand.sim.ValidationResult``) with the batch split over ``mesh``; equal to
    ``validator.validate_mjx(candidates)``. See :func:`run_sharded`."""
    return run_sharded(validator, candidates, mesh=mesh, axis=axis)[1]
