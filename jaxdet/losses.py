"""Faster R-CNN losses: the seed's eqs. (2)-(5) for the RPN and Fast R-CNN's multi-task loss for the head.

RPN, eq. (2) per image, averaged over the batch::

    L = 1/N_cls * sum_i L_cls(p_i, p_i*) + lambda/N_reg * sum_i p_i* L_reg(t_i, t_i*)

with L_cls the log loss of eq. (3) (a sigmoid on the one objectness logit per anchor is exactly the
two-class softmax log loss), L_reg the smooth-L1 of eqs. (4)-(5) summed over the four coordinates,
N_cls = the anchor sample size (256), N_reg = the number of anchor *locations* Hf*Wf (about 2400 at
600x1000), lambda = 10 (Ren et al.'s choice, which makes both terms weigh about the same).

Head: softmax cross-entropy over K+1 classes averaged over the sampled RoIs, plus smooth-L1 on the deltas of
each foreground RoI's ground-truth class, summed over coordinates and divided by the number of sampled RoIs
(Fast R-CNN / torchvision normalization).

All functions take padded, masked inputs (labels -1 / ``valid`` False are left out) and are jit-able.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["smooth_l1", "rpn_loss", "head_loss"]


def smooth_l1(x: jax.Array, beta: float = 1.0) -> jax.Array:
    """Elementwise smooth-L1, eq. (5) at ``beta = 1``: ``0.5 x^2 / beta`` if ``|x| < beta`` else ``|x| - beta/2``.

    ``beta`` generalizes the transition point (torchvision's ``beta``; py-faster-rcnn's ``1/sigma^2``).
    Raises ValueError if beta <= 0.
    """
    if beta <= 0:
        raise ValueError(f"smooth_l1 beta must be > 0, got {beta}")
    ax = jnp.abs(x)
    return jnp.where(ax < beta, 0.5 * x * x / beta, ax - 0.5 * beta)


def _check(name, x, shape_prefix):
    if tuple(x.shape[: len(shape_prefix)]) != tuple(shape_prefix):
        raise ValueError(f"{name} has shape {tuple(x.shape)}, expected leading dims {tuple(shape_prefix)}")


def rpn_loss(
    objectness: jax.Array,
    deltas: jax.Array,
    labels: jax.Array,
    box_targets: jax.Array,
    *,
    num_locations: int,
    n_cls: int = 256,
    lam: float = 10.0,
    beta: float = 1.0,
) -> dict[str, jax.Array]:
    """RPN loss of eq. (2).

    Args:
      objectness: float [B, A] logits (object vs. not).
      deltas: float [B, A, 4] predicted t_i.
      labels: int32 [B, A] from :func:`jaxdet.targets.anchor_targets` (1 pos, 0 neg, -1 ignored).
      box_targets: float [B, A, 4] t_i*.
      num_locations: N_reg, the number of anchor locations Hf*Wf of the feature map (static int).
      n_cls: N_cls (the anchor sample size).
      lam: lambda of eq. (2).
      beta: smooth-L1 transition (1 in eq. (5)).

    Returns:
      dict ``rpn_cls``, ``rpn_reg`` (already multiplied by lambda): float32 scalars, means over the batch.

    Raises:
      ValueError: on inconsistent shapes or non-positive normalizers.
    """
    if objectness.ndim != 2:
        raise ValueError(f"objectness must be [B, A], got {tuple(objectness.shape)}")
    b, a = objectness.shape
    _check("deltas", deltas, (b, a, 4))
    _check("labels", labels, (b, a))
    _check("box_targets", box_targets, (b, a, 4))
    if num_locations <= 0 or n_cls <= 0:
        raise ValueError(f"num_locations and n_cls must be > 0, got {num_locations}, {n_cls}")
    logits = objectness.astype(jnp.float32)
    sampled = labels >= 0
    target = (labels == 1).astype(jnp.float32)
    # -log sigmoid(z) for positives, -log(1 - sigmoid(z)) for negatives, stably.
    ce = jnp.maximum(logits, 0.0) - logits * target + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    cls = jnp.sum(jnp.where(sampled, ce, 0.0), axis=1) / n_cls
    reg_el = smooth_l1(deltas.astype(jnp.float32) - box_targets.astype(jnp.float32), beta).sum(-1)
    reg = lam * jnp.sum(jnp.where(labels == 1, reg_el, 0.0), axis=1) / num_locations
    return {"rpn_cls": jnp.mean(cls), "rpn_reg": jnp.mean(reg)}


def head_loss(
    cls_logits: jax.Array,
    box_deltas: jax.Array,
    labels: jax.Array,
    box_targets: jax.Array,
    valid: jax.Array,
    *,
    beta: float = 1.0,
    lam: float = 1.0,
) -> dict[str, jax.Array]:
    """Fast R-CNN head loss over the sampled RoIs of a batch.

    Args:
      cls_logits: float [B, R, K+1] (class 0 = background).
      box_deltas: float [B, R, K+1, 4] class-specific deltas.
      labels: int32 [B, R] in 0..K.
      box_targets: float [B, R, 4] deltas of the matched box (used where label > 0).
      valid: bool [B, R] sampled slots.
      beta: smooth-L1 transition; lam: weight of the box term.

    Returns:
      dict ``head_cls`` (mean cross-entropy over valid RoIs) and ``head_reg`` (smooth-L1 summed over
      coordinates of foreground RoIs, divided by the number of valid RoIs); 0 when nothing is valid.

    Raises:
      ValueError: on inconsistent shapes.
    """
    if cls_logits.ndim != 3:
        raise ValueError(f"cls_logits must be [B, R, K+1], got {tuple(cls_logits.shape)}")
    b, r, k1 = cls_logits.shape
    _check("box_deltas", box_deltas, (b, r, k1, 4))
    _check("labels", labels, (b, r))
    _check("box_targets", box_targets, (b, r, 4))
    _check("valid", valid, (b, r))
    logp = jax.nn.log_softmax(cls_logits.astype(jnp.float32), axis=-1)
    lab = jnp.clip(labels, 0, k1 - 1)
    nll = -jnp.take_along_axis(logp, lab[..., None], axis=-1)[..., 0]
    denom = jnp.maximum(jnp.sum(valid), 1).astype(jnp.float32)
    cls = jnp.sum(jnp.where(valid, nll, 0.0)) / denom
    pred = jnp.take_along_axis(box_deltas.astype(jnp.float32), lab[..., None, None], axis=2)[:, :, 0]
    reg_el = smooth_l1(pred - box_targets.astype(jnp.float32), beta).sum(-1)
    fg = valid & (labels > 0)
    reg = lam * jnp.sum(jnp.where(fg, reg_el, 0.0)) / denom
    return {"head_cls": cls, "head_reg": reg}
