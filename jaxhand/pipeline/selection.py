"""Which validated grasp to execute: each verdict's margin to the success bounds (:func:`verdict_margins`),
whether it left the neighbours standing (:func:`spared`), and the choice over object hypotheses
(:func:`margin_choice`)."""
from __future__ import annotations

import numpy as np

from jaxhand import sim as _sim

__all__ = ["verdict_margins", "margin_choice", "spared"]


def verdict_margins(verdicts: dict, vcfg: _sim.ValidationConfig) -> np.ndarray:
    """How far each simulated grasp stayed inside the validation's success bounds (:mod:`jaxhand.sim`),
    as the smallest of its normalized margins:

      lift          ``(lift - min_lift) / (lift_height - min_lift)``;
      displacement  ``(max_displacement - displacement) / max_displacement``;
      penetration   ``(max_penetration - penetration) / max_penetration``;
      table         ``(max_table_penetration - table_penetration) / max_table_penetration`` (or / 5 mm if
                    that bound is 0);

    each clipped to [-1, 1]; an unstable or invalid run gets -1. Positive means every bound held with that
    fraction of room; the verdict's ``success`` is exactly ``margin >= 0`` up to the bounds' equality cases.

    Args:
      verdicts: dict of arrays ``[...]`` with the fields of :class:`jaxhand.sim.ValidationResult`
        (``lift``, ``displacement``, ``penetration``, ``table_penetration`` in metres, ``unstable``,
        ``invalid`` bool), e.g. ``ValidationResult.numpy()``.
      vcfg: the :class:`jaxhand.sim.ValidationConfig` the verdicts were made with.

    Returns: float64 array of the fields' shape.
    """
    f = lambda k: np.asarray(verdicts[k], np.float64)
    span_lift = max(vcfg.lift_height - vcfg.min_lift, 1e-6)
    tab = vcfg.max_table_penetration if vcfg.max_table_penetration > 0 else 0.005
    terms = np.stack([(f("lift") - vcfg.min_lift) / span_lift,
                      (vcfg.max_displacement - f("displacement")) / vcfg.max_displacement,
                      (vcfg.max_penetration - f("penetration")) / vcfg.max_penetration,
                      (vcfg.max_table_penetration - f("table_penetration")) / tab])
    m = np.min(np.clip(np.nan_to_num(terms, nan=-1.0), -1.0, 1.0), axis=0)
    bad = np.asarray(verdicts["unstable"], bool) | np.asarray(verdicts["invalid"], bool)
    return np.where(bad, -1.0, m)


def margin_choice(success, margin, ik_error, prefer=None) -> int:
    """Index of the grasp to execute from verdicts on K object hypotheses: the most hypotheses held, then
    the largest worst-case margin over all K hypotheses (:func:`verdict_margins`; a grasp that held the
    perceived object with 1 mm of penetration to spare loses to one with 5 mm), then the smaller IK error.

    Why the margin: the executed object differs from every hypothesis (its friction, mass and exact shape
    are unseen), and grasps at a bound's edge on the hypotheses pass or fail on the true object by chance
    (experiments/results/pipeline/pipeline.md: cups pressed to 10.2 mm against the 10 mm penetration bound).

    Args:
      success: ``[K, B]`` bool. margin: ``[K, B]`` float. ik_error: ``[B]`` metres.
      prefer: optional ``[K, B]`` bool (e.g. :func:`spared`): ranked first by the hypotheses held where it
        holds too, then as above.

    Returns: candidate index, or -1 when no candidate held on any hypothesis.
    Raises: ValueError for mismatched shapes.
    """
    s = np.asarray(success, bool)
    m = np.asarray(margin, np.float64)
    e = np.asarray(ik_error, np.float64)
    if s.ndim != 2 or m.shape != s.shape or e.shape != (s.shape[1],):
        raise ValueError(f"success and margin must be [K, B] and ik_error [B], got {s.shape}, {m.shape}, {e.shape}")
    count = s.sum(axis=0)
    if not np.any(count > 0):
        return -1
    worst = m.min(axis=0)
    keys = (e, -worst, -count)
    if prefer is not None:
        p = np.asarray(prefer, bool)
        if p.shape != s.shape:
            raise ValueError(f"prefer must be [K, B] like success, got {p.shape}")
        keys += (-(s & p).sum(axis=0),)
    order = np.lexsort(keys)          # last key is primary
    return int(order[0])


def spared(verdicts: dict, tilt: float = 0.5, shift: float = 0.02) -> np.ndarray:
    """Whether each simulated grasp left the neighbours in place: no obstacle ended leaning more than ``tilt``
    radians nor moved more than ``shift`` metres on the table (``neighbour_tilt`` / ``neighbour_shift`` of
    :class:`jaxhand.sim.ValidationResult`; an unstable run's NaN counts as disturbed). Bool array of the
    fields' shape."""
    t = np.asarray(verdicts["neighbour_tilt"], np.float64)
    d = np.asarray(verdicts["neighbour_shift"], np.float64)
    return (t <= tilt) & (d <= shift)
