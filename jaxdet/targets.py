"""Training targets of Faster R-CNN: RPN anchor labels and RoI sampling, with static shapes.

Both assignments work on one image with ground truth padded to a fixed maximum ``G`` and a validity mask, and
``jax.vmap`` over a batch (one PRNG key per image). Nothing here loops over boxes in Python, so a train step
compiles once per shape bucket.

RPN (Ren et al. 2015, the seed's eqs. (2)-(6)):
  * an anchor whose IoU with some ground-truth box is ``>= pos_iou`` (0.7) is positive, one whose best IoU is
    ``< neg_iou`` (0.3) negative, the rest ignored;
  * for every ground-truth box the anchor(s) with the highest IoU are positive too (ties all count, as in
    py-faster-rcnn and torchvision), unless that best IoU is 0 (a box no anchor touches matches nothing);
  * anchors crossing the image border by more than ``border`` pixels are ignored (label -1);
  * ``num_samples`` (256) anchors are sampled uniformly at random, at most ``pos_fraction`` (1/2) positive,
    negatives filling the rest.

RoI head (Fast R-CNN): the ground-truth boxes join the proposals; ``num_samples`` (128) RoIs per image, at most
``fg_fraction`` (1/4) foreground (IoU ``>= fg_iou`` = 0.5), the rest background with IoU in
``[bg_iou_lo, bg_iou_hi)`` = ``[0.1, 0.5)`` (Fast R-CNN's hard-negative range; set ``bg_iou_lo=0`` for
torchvision's ``[0, 0.5)``).

Label conventions: anchor labels int32 ``1`` positive, ``0`` negative, ``-1`` ignored/unsampled. RoI labels
int32 ``0`` background, ``1..K`` foreground class ``gt_label + 1`` (ground-truth labels are ``0..K-1``).
Regression targets are :func:`jaxdet.ops.encode_boxes` of the matched ground truth against the anchor/RoI
(zeros where not positive/foreground, so masked losses never see ``log 0``).
"""
from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxdet import ops

__all__ = [
    "TargetConfig",
    "AnchorTargets",
    "RoiTargets",
    "anchor_targets",
    "roi_targets",
    "batched_anchor_targets",
    "batched_roi_targets",
    "sample_mask",
]


@dataclasses.dataclass(frozen=True)
class TargetConfig:
    """Target-assignment settings (defaults: the seed / Ren et al. 2015 / Fast R-CNN). Frozen: hashable, static
    under jit.

    Attributes:
      rpn_pos_iou: anchor positive at IoU >= this (0.7).
      rpn_neg_iou: anchor negative when its best IoU < this (0.3).
      rpn_batch: anchors sampled per image (256); also N_cls of eq. (2).
      rpn_pos_fraction: at most this share of the sampled anchors positive (0.5).
      rpn_border: anchors reaching more than this many pixels outside the valid image are ignored (0).
      rpn_weights: box-coding weights of the RPN (1, 1, 1, 1).
      roi_batch: RoIs sampled per image (128).
      roi_fg_fraction: at most this share foreground (0.25).
      roi_fg_iou: foreground at IoU >= this (0.5).
      roi_bg_iou_lo, roi_bg_iou_hi: background IoU range [lo, hi) ([0.1, 0.5)).
      roi_weights: box-coding weights of the head (10, 10, 5, 5).
    """

    rpn_pos_iou: float = 0.7
    rpn_neg_iou: float = 0.3
    rpn_batch: int = 256
    rpn_pos_fraction: float = 0.5
    rpn_border: float = 0.0
    rpn_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    roi_batch: int = 128
    roi_fg_fraction: float = 0.25
    roi_fg_iou: float = 0.5
    roi_bg_iou_lo: float = 0.1
    roi_bg_iou_hi: float = 0.5
    roi_weights: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)

    def __post_init__(self):
        for name in ("rpn_weights", "roi_weights"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if not 0.0 <= self.rpn_neg_iou <= self.rpn_pos_iou <= 1.0:
            raise ValueError(f"need 0 <= rpn_neg_iou <= rpn_pos_iou <= 1, got {self.rpn_neg_iou}, {self.rpn_pos_iou}")
        if not 0.0 <= self.roi_bg_iou_lo < self.roi_bg_iou_hi <= self.roi_fg_iou + 1e-9:
            raise ValueError(
                f"need 0 <= roi_bg_iou_lo < roi_bg_iou_hi <= roi_fg_iou, got "
                f"{self.roi_bg_iou_lo}, {self.roi_bg_iou_hi}, {self.roi_fg_iou}")
        for name in ("rpn_pos_fraction", "roi_fg_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {v}")
        for name in ("rpn_batch", "roi_batch"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def default_config() -> TargetConfig:
    """The paper's target settings."""
    return TargetConfig()


class AnchorTargets(NamedTuple):
    """RPN targets for ``A`` anchors (leading batch axis when batched).

    labels: int32 [A]: 1 sampled positive, 0 sampled negative, -1 not sampled / ignored.
    box_targets: float32 [A, 4] encoded deltas (weights ``rpn_weights``); zero where label != 1.
    matched: int32 [A] index of the matched ground-truth box (argmax IoU), -1 where no valid box exists.
    """

    labels: jax.Array
    box_targets: jax.Array
    matched: jax.Array


class RoiTargets(NamedTuple):
    """Sampled RoIs for the box head (``R = roi_batch``; leading batch axis when batched).

    rois: float32 [R, 4] xyxy pixels (proposals or ground-truth boxes); zero where not valid.
    labels: int32 [R]: 0 background, 1..K foreground class; 0 where not valid.
    box_targets: float32 [R, 4] deltas of the matched box (weights ``roi_weights``); zero unless foreground.
    valid: bool [R] whether the slot holds a sampled RoI (fewer than R candidates may qualify).
    """

    rois: jax.Array
    labels: jax.Array
    box_targets: jax.Array
    valid: jax.Array


def _check_boxes(name, x, ndim=2):
    if x.ndim != ndim or x.shape[-1] != 4:
        raise ValueError(f"{name} must have shape [..., 4] with rank {ndim}, got {tuple(x.shape)}")


def _pad_gt(gt_boxes, gt_mask, gt_labels=None):
    """Static zero-length ground truth becomes one invalid slot, so reductions over G are defined."""
    if gt_boxes.shape[0] == 0:
        gt_boxes = jnp.zeros((1, 4), jnp.float32)
        gt_mask = jnp.zeros((1,), bool)
        if gt_labels is not None:
            gt_labels = jnp.zeros((1,), jnp.int32)
    return gt_boxes, gt_mask, gt_labels


def sample_mask(key: jax.Array, eligible: jax.Array, quota: jax.Array, max_count: int) -> jax.Array:
    """Uniformly sample ``min(quota, #eligible)`` entries of a boolean mask (at most ``max_count``).

    Args:
      key: PRNG key.
      eligible: bool [N].
      quota: int scalar (traced is fine), how many to take.
      max_count: static upper bound on ``quota`` (the ``top_k`` size).

    Returns:
      bool [N]: the sampled subset of ``eligible``. Random priorities and ``top_k`` keep shapes static.
    """
    n = eligible.shape[0]
    k = int(min(max_count, n))
    if k == 0:
        return jnp.zeros_like(eligible)
    prio = jnp.where(eligible, jax.random.uniform(key, (n,)), -1.0)
    top_val, top_idx = jax.lax.top_k(prio, k)
    take = (jnp.arange(k) < quota) & (top_val >= 0.0)
    return jnp.zeros((n,), bool).at[top_idx].max(take)


def anchor_targets(
    key: jax.Array,
    anchors: jax.Array,
    gt_boxes: jax.Array,
    gt_mask: jax.Array,
    image_hw: jax.Array,
    cfg: TargetConfig | None = None,
) -> AnchorTargets:
    """Label and sample the anchors of one image for the RPN loss.

    Args:
      key: PRNG key for the sampling.
      anchors: float32 [A, 4] xyxy pixels (the model's ``anchors((Hf, Wf))``).
      gt_boxes: float32 [G, 4] xyxy pixels, padded; rows where ``gt_mask`` is False are ignored.
      gt_mask: bool [G].
      image_hw: float [2] valid (height, width) of the image inside its padded bucket, pixels.
      cfg: :class:`TargetConfig` (defaults if None).

    Returns:
      :class:`AnchorTargets`. With no valid ground truth every sampled anchor is negative.

    Raises:
      ValueError: on wrong shapes.
    """
    cfg = cfg or TargetConfig()
    anchors = jnp.asarray(anchors, jnp.float32)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_mask = jnp.asarray(gt_mask, bool)
    _check_boxes("anchors", anchors)
    _check_boxes("gt_boxes", gt_boxes)
    if gt_mask.shape != gt_boxes.shape[:1]:
        raise ValueError(f"gt_mask shape {tuple(gt_mask.shape)} must be [G] = {gt_boxes.shape[:1]}")
    image_hw = jnp.asarray(image_hw, jnp.float32)
    if image_hw.shape != (2,):
        raise ValueError(f"image_hw must have shape [2] (h, w), got {tuple(image_hw.shape)}")
    gt_boxes, gt_mask, _ = _pad_gt(gt_boxes, gt_mask)

    b = cfg.rpn_border
    h, w = image_hw[0], image_hw[1]
    inside = (
        (anchors[:, 0] >= -b) & (anchors[:, 1] >= -b) & (anchors[:, 2] <= w + b) & (anchors[:, 3] <= h + b)
    )

    iou = ops.box_iou(anchors, gt_boxes)  # [A, G]
    # Invalid GT columns and border-crossing rows can never win a max.
    iou = jnp.where(gt_mask[None, :], iou, -1.0)
    iou = jnp.where(inside[:, None], iou, -1.0)
    best_gt = jnp.argmax(iou, axis=1)
    best_iou = jnp.max(iou, axis=1)  # -1 for outside anchors or no GT
    has_gt = jnp.any(gt_mask)

    gt_best = jnp.max(iou, axis=0)  # [G] best IoU of each GT over inside anchors
    is_best_for_some_gt = jnp.any(
        (iou == gt_best[None, :]) & (gt_best[None, :] > 0.0) & gt_mask[None, :], axis=1
    )
    pos = inside & ((best_iou >= cfg.rpn_pos_iou) | is_best_for_some_gt)
    neg = inside & (best_iou < cfg.rpn_neg_iou) & ~pos

    k_pos, k_neg = jax.random.split(key)
    max_pos = int(cfg.rpn_batch * cfg.rpn_pos_fraction)
    pos_s = sample_mask(k_pos, pos, max_pos, max_pos)
    num_pos = jnp.sum(pos_s)
    neg_s = sample_mask(k_neg, neg, cfg.rpn_batch - num_pos, cfg.rpn_batch)

    labels = jnp.where(pos_s, 1, jnp.where(neg_s, 0, -1)).astype(jnp.int32)
    matched_boxes = jnp.where(pos_s[:, None], gt_boxes[best_gt], anchors)
    deltas = ops.encode_boxes(matched_boxes, anchors, cfg.rpn_weights)
    deltas = jnp.where(pos_s[:, None], deltas, 0.0).astype(jnp.float32)
    matched = jnp.where(has_gt & inside, best_gt, -1).astype(jnp.int32)
    return AnchorTargets(labels, deltas, matched)


def roi_targets(
    key: jax.Array,
    proposals: jax.Array,
    proposal_valid: jax.Array,
    gt_boxes: jax.Array,
    gt_labels: jax.Array,
    gt_mask: jax.Array,
    cfg: TargetConfig | None = None,
) -> RoiTargets:
    """Sample ``cfg.roi_batch`` RoIs of one image for the box head, ground truth included as candidates.

    Args:
      key: PRNG key.
      proposals: float32 [P, 4] xyxy pixels (RPN output, gradients already stopped).
      proposal_valid: bool [P].
      gt_boxes: float32 [G, 4]; gt_labels: int32 [G] in ``0..K-1``; gt_mask: bool [G].
      cfg: :class:`TargetConfig`.

    Returns:
      :class:`RoiTargets` with ``R = cfg.roi_batch`` slots: foreground first, then background, then invalid
      padding. Foreground labels are ``gt_label + 1``.

    Raises:
      ValueError: on wrong shapes.
    """
    cfg = cfg or TargetConfig()
    proposals = jnp.asarray(proposals, jnp.float32)
    proposal_valid = jnp.asarray(proposal_valid, bool)
    gt_boxes = jnp.asarray(gt_boxes, jnp.float32)
    gt_labels = jnp.asarray(gt_labels, jnp.int32)
    gt_mask = jnp.asarray(gt_mask, bool)
    _check_boxes("proposals", proposals)
    _check_boxes("gt_boxes", gt_boxes)
    if proposal_valid.shape != proposals.shape[:1]:
        raise ValueError(f"proposal_valid shape {tuple(proposal_valid.shape)} must be {proposals.shape[:1]}")
    if gt_mask.shape != gt_boxes.shape[:1] or gt_labels.shape != gt_boxes.shape[:1]:
        raise ValueError(
            f"gt_labels {tuple(gt_labels.shape)} and gt_mask {tuple(gt_mask.shape)} must be [G] = "
            f"{gt_boxes.shape[:1]}")
    gt_boxes, gt_mask, gt_labels = _pad_gt(gt_boxes, gt_mask, gt_labels)

    cand = jnp.concatenate([proposals, gt_boxes], axis=0)
    cand_valid = jnp.concatenate([proposal_valid, gt_mask], axis=0)
    iou = ops.box_iou(cand, gt_boxes)
    iou = jnp.where(gt_mask[None, :], iou, -1.0)
    best_gt = jnp.argmax(iou, axis=1)
    best_iou = jnp.max(iou, axis=1)
    fg = cand_valid & (best_iou >= cfg.roi_fg_iou)
    # With no valid GT best_iou is -1: such candidates count as IoU 0 for the background range.
    best_iou0 = jnp.maximum(best_iou, 0.0)
    bg = cand_valid & ~fg & (best_iou0 >= cfg.roi_bg_iou_lo) & (best_iou0 < cfg.roi_bg_iou_hi)

    r = cfg.roi_batch
    max_fg = int(round(r * cfg.roi_fg_fraction))
    n = cand.shape[0]
    k_fg, k_bg = jax.random.split(key)
    kf = min(max_fg, n)
    kb = min(r, n)
    fg_prio = jnp.where(fg, jax.random.uniform(k_fg, (n,)), -1.0)
    bg_prio = jnp.where(bg, jax.random.uniform(k_bg, (n,)), -1.0)
    if kf > 0:
        fg_val, fg_idx = jax.lax.top_k(fg_prio, kf)
        num_fg = jnp.sum(fg_val >= 0.0)
    else:
        fg_idx = jnp.zeros((1,), jnp.int32)
        num_fg = jnp.int32(0)
    bg_val, bg_idx = jax.lax.top_k(bg_prio, kb)
    num_bg = jnp.minimum(jnp.sum(bg_val >= 0.0), r - num_fg)

    slot = jnp.arange(r)
    is_fg_slot = slot < num_fg
    bg_slot = slot - num_fg
    valid = is_fg_slot | ((bg_slot >= 0) & (bg_slot < num_bg))
    idx = jnp.where(
        is_fg_slot,
        fg_idx[jnp.clip(slot, 0, fg_idx.shape[0] - 1)],
        bg_idx[jnp.clip(bg_slot, 0, kb - 1)],
    )
    rois = jnp.where(valid[:, None], cand[idx], 0.0)
    matched = best_gt[idx]
    labels = jnp.where(is_fg_slot, gt_labels[matched] + 1, 0).astype(jnp.int32)
    # Background/invalid slots encode a unit box against itself: finite zeros, never log(0).
    safe_rois = jnp.where(is_fg_slot[:, None], rois, jnp.array([0.0, 0.0, 1.0, 1.0], jnp.float32))
    target_boxes = jnp.where(is_fg_slot[:, None], gt_boxes[matched], safe_rois)
    deltas = ops.encode_boxes(target_boxes, safe_rois, cfg.roi_weights)
    deltas = jnp.where(is_fg_slot[:, None], deltas, 0.0).astype(jnp.float32)
    return RoiTargets(rois.astype(jnp.float32), labels, deltas, valid)


def batched_anchor_targets(key, anchors, gt_boxes, gt_mask, image_hw, cfg=None) -> AnchorTargets:
    """:func:`anchor_targets` over a batch: gt_boxes [B, G, 4], gt_mask [B, G], image_hw [B, 2]; anchors shared.

    ``key`` is one PRNG key, split per image. Returns fields with a leading ``B`` axis.
    """
    keys = jax.random.split(key, gt_boxes.shape[0])
    return jax.vmap(lambda k, g, m, hw: anchor_targets(k, anchors, g, m, hw, cfg))(keys, gt_boxes, gt_mask, image_hw)


def batched_roi_targets(key, proposals, proposal_valid, gt_boxes, gt_labels, gt_mask, cfg=None) -> RoiTargets:
    """:func:`roi_targets` over a batch (leading ``B`` on every array but ``key``, split per image)."""
    keys = jax.random.split(key, proposals.shape[0])
    return jax.vmap(lambda k, p, pv, g, gl, m: roi_targets(k, p, pv, g, gl, m, cfg))(
        keys, proposals, proposal_valid, gt_boxes, gt_labels, gt_mask)
