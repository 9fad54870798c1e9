"""Grasp candidates: the batched wrist poses and joint targets that planning produces and simulation consumes.

:class:`GraspCandidates` holds B candidates of one hand, :class:`BimanualCandidates` B candidates of two hands at
once (row b of each hand together). Both are JAX pytrees whose leaves are batched along axis 0, so they index,
slice and concatenate by rows and pass through ``jit`` / ``vmap`` / ``shard_map``.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

__all__ = ["GraspCandidates", "BimanualCandidates"]


class _Rows:
    """Row indexing and concatenation of a candidate pytree (every leaf batched along axis 0)."""

    def __getitem__(self, idx):
        return jax.tree.map(lambda x: x[idx], self)

    @staticmethod
    def concatenate(parts):
        return jax.tree.map(lambda *xs: jnp.concatenate(xs, 0), *parts)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GraspCandidates(_Rows):
    """B grasp candidates (float32 arrays; world frame; metres, radians).

    Attributes:
      wrist_pos: ``[B, 3]`` hand base frame origin at the grasp (end of approach).
      wrist_quat: ``[B, 4]`` hand base orientation (w, x, y, z), normalized on use.
      approach: ``[B, 3]`` direction the hand moves during the approach (normalized on use; e.g. the palm
        normal in the world for a palm-first approach).
      q_pre: ``[B, 21]`` pre-shape joint targets (``hand.joint_names`` order), held during the approach.
      q_close: ``[B, 21]`` closing joint targets (reached by the end of the close phase unless blocked by
        the object; beyond-contact targets set the squeeze through the servos' gain and torque limit).
    """

    wrist_pos: jax.Array
    wrist_quat: jax.Array
    approach: jax.Array
    q_pre: jax.Array
    q_close: jax.Array

    @property
    def batch_size(self) -> int:
        return int(self.wrist_pos.shape[0])

    def checked(self) -> "GraspCandidates":
        """Shapes and dtypes validated, arrays as float32.

        Raises:
          ValueError: a field is not ``[B, k]`` with the documented k, or the batch sizes differ.
          TypeError: a non-numeric field.
        """
        want = dict(wrist_pos=3, wrist_quat=4, approach=3, q_pre=21, q_close=21)
        out = {}
        B = None
        for name, k in want.items():
            x = getattr(self, name)
            x = jnp.asarray(x) if not isinstance(x, jax.Array) else x
            if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
                raise TypeError(f"{name} must be numeric, got dtype {x.dtype}")
            if x.ndim != 2 or x.shape[1] != k:
                raise ValueError(f"{name} must have shape [B, {k}], got {tuple(x.shape)}")
            if B is None:
                B = x.shape[0]
            elif x.shape[0] != B:
                raise ValueError(f"{name} has batch size {x.shape[0]}, expected {B}")
            out[name] = x.astype(jnp.float32)
        if B == 0:
            raise ValueError("need at least one candidate")
        return GraspCandidates(**out)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BimanualCandidates(_Rows):
    """B grasp candidates of two hands on one object at once: row b is ``right[b]`` and ``left[b]`` together
    (each a :class:`GraspCandidates` ``[B]`` of that hand; world frame, metres, radians). Both hands follow the
    same schedule (approach, close, lift, hold, disturbance) in the same steps."""

    right: GraspCandidates
    left: GraspCandidates

    @property
    def batch_size(self) -> int:
        return int(self.right.wrist_pos.shape[0])

    def checked(self) -> "BimanualCandidates":
        """Both hands' candidates checked (:meth:`GraspCandidates.checked`), with one batch size.

        Raises: ValueError / TypeError as :meth:`GraspCandidates.checked`, or when the batch sizes differ.
        """
        if not isinstance(self.right, GraspCandidates) or not isinstance(self.left, GraspCandidates):
            raise TypeError("BimanualCandidates.right and .left must be GraspCandidates, got "
                            f"{type(self.right).__name__}, {type(self.left).__name__}")
        r, l = self.right.checked(), self.left.checked()
        if r.batch_size != l.batch_size:
            raise ValueError(f"the right hand has {r.batch_size} candidates and the left {l.batch_size}")
        return BimanualCandidates(right=r, left=l)

    def hands(self) -> tuple:
        """(right, left) :class:`GraspCandidates`."""
        return (self.right, self.left)
