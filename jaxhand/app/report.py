"""Pictures and reports of a pipeline run: ``detections.png``, ``grasp.png`` (the executed grasp, a strip of
frames), ``report.json`` and ``report.md`` in one output directory."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

__all__ = ["write_report", "draw_detections"]

_PHASES = ("approach", "close", "lift", "hold", "disturb", "end")


def draw_detections(rgb: np.ndarray, detections: list, target: Optional[int], score_threshold: float = 0.3
                    ) -> np.ndarray:
    """RGB uint8 copy of ``rgb`` with the detections at ``score_threshold`` or above (the ones the pipeline
    considers; :class:`jaxhand.pipeline.PipelineConfig.score_threshold`) and the target, each box in a colour
    of its class with "class score"; the target thick and red. The detector returns up to 100 boxes down to
    score 0.001 (soft-NMS keeps the overlapping ones at lowered scores, as evaluation wants), which would bury
    the picture, so the rest are left out and counted in the corner. Lower scores are drawn first, so the best
    box of a cluster ends up on top."""
    from jaxdet.visualize import class_color
    from jaxhand.world.objects import CLASSES

    img = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    fs = 0.4 * min(1.0, max(0.6, min(img.shape[:2]) / 424))  # the label size of a Kinect v2 frame, less on small ones
    # a colour per class name that stays the same across pictures (the tabletop classes first, others after)
    names = list(CLASSES) + sorted({d["class_name"] for d in detections} - set(CLASSES))
    shown = [i for i, d in enumerate(detections) if d["score"] >= score_threshold or i == target]
    for i in sorted(shown, key=lambda i: (i == target, detections[i]["score"])):
        d = detections[i]
        x0, y0, x1, y1 = (int(round(v)) for v in d["box"])
        r, g, b = class_color(names.index(d["class_name"]))
        colour = (0, 0, 255) if i == target else (b, g, r)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 3 if i == target else 2)
        label = f"{d['class_name']} {d['score']:.2f}" + (" (target)" if i == target else "")
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
        cv2.rectangle(img, (x0, max(y0 - th - 4, 0)), (x0 + tw + 2, max(y0, th + 4)), colour, -1)
        cv2.putText(img, label, (x0 + 1, max(y0 - 3, th + 1)), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1,
                    cv2.LINE_AA)
    left_out = len(detections) - len(shown)
    if left_out:
        note = f"{left_out} below {score_threshold:.2f} not drawn"
        (tw, th), _ = cv2.getTextSize(note, cv2.FONT_HERSHEY_SIMPLEX, fs, 1)
        cv2.rectangle(img, (0, img.shape[0] - th - 8), (tw + 8, img.shape[0]), (0, 0, 0), -1)
        cv2.putText(img, note, (4, img.shape[0] - 5), cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _strip(frames: list) -> np.ndarray:
    tiles = []
    for k, f in enumerate(frames):
        t = cv2.cvtColor(np.ascontiguousarray(f), cv2.COLOR_RGB2BGR)
        name = f"t{k}" if len(frames) != len(_PHASES) else _PHASES[k]
        cv2.putText(t, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(t)
    return cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_BGR2RGB)


def _md(report: dict, pictures: dict) -> str:
    lines = ["# Grasp pipeline report", "", f"**Status:** {report['status']}"
             + (f" ({report['message']})" if report["message"] else ""),
             f"**Executed grasp succeeded:** {report['success']}", ""]
    if "detections.png" in pictures:
        lines += ["![detections](detections.png)", ""]
    lines += ["## Detections", "", "| # | class | score | box (px) | position (m) | localization error (mm) |",
              "|---|---|---|---|---|---|"]
    shown = [i for i, d in enumerate(report["detections"]) if "position" in d or i == report["target"]][:20]
    for i in shown:
        d = report["detections"][i]
        pos = d.get("position")
        err = d.get("localization_error_mm")
        lines.append(f"| {i}{' (target)' if i == report['target'] else ''} | {d['class_name']} | {d['score']:.3f} | "
                     + ", ".join(f"{v:.0f}" for v in d["box"]) + " | "
                     + (", ".join(f"{v:.3f}" for v in pos) if pos else "-") + " | "
                     + (f"{err:.1f}" if err is not None else "-") + " |")
    rest = len(report["detections"]) - len(shown)
    if rest:
        lines += ["", f"({rest} more detections below the score threshold or not localized are in report.json.)"]
    cands = report["candidates"]
    if cands:
        n_val = sum(1 for c in cands if c.get("validated"))
        n_ok = sum(1 for c in cands if c.get("success"))
        lines += ["", "## Grasp search", "",
                  f"{len(cands)} candidates planned, {sum(c['feasible'] for c in cands)} "
                  + ("feasible (reachable by IK; a two-hand clamp: both hands clear of the table and of each other), "
                     if any(c.get("hand") == "both" for c in cands) else "reachable by IK, ")
                  + f"{n_val} validated in simulation, {n_ok} held the perceived object.", ""]
    g = report.get("grasp")
    if g:
        v = g["validation"]
        lines += [f"Chosen: candidate {g['candidate']}, {g['approach']} approach, {g['preshape']} pre-shape"
                  + (f" wrapping {math.degrees(g['wrap']):.0f} deg past the widest chord" if g.get("wrap") else "")
                  + ", "
                  + ("both hands (a two-palm clamp), " if g["hand"] == "both" else f"{g['hand']} hand, ")
                  + f"IK error {g['ik_error'] * 1000:.2f} mm; validation: lift "
                  f"{v['lift'] * 100:.1f} cm, displacement under disturbance {v['displacement'] * 1000:.1f} mm"
                  + (f"; held on {g['hypotheses_held']:.0%} of {g['hypotheses']} object hypotheses (the perceived "
                     "object and draws from its class and the localization error)" if "hypotheses" in g else "")
                  + ".", ""]
    ex = report.get("execution")
    if ex:
        lines += ["## Execution", "", f"Run on the {ex['on'].replace('_', ' ')} object: success **{ex['success']}**, "
                  f"lift {ex['lift'] * 100:.1f} cm, displacement {ex['displacement'] * 1000:.1f} mm, "
                  f"deepest penetration {ex['penetration'] * 1000:.1f} mm"
                  + (f"; the other objects: the one moved most ended {ex['neighbour_shift'] * 100:.1f} cm from its "
                     f"place, the one leaning most {math.degrees(ex['neighbour_tilt']):.0f} deg"
                     if ex.get("obstacles") and ex.get("neighbour_shift") is not None else "") + ".", ""]
        if "grasp.png" in pictures:
            lines += ["![grasp](grasp.png)", ""]
    lines += ["## Timings (s)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in report["timings"].items()]
    return "\n".join(lines) + "\n"


def write_report(result, out_dir, rgb: Optional[np.ndarray] = None, *, extra: Optional[dict] = None,
                 score_threshold: float = 0.3) -> dict:
    """Writes the pictures, ``report.json`` and ``report.md`` of a :class:`jaxhand.pipeline.PipelineResult`.

    Args:
      result: the pipeline's result. out_dir: directory (created). rgb: the input image for
        ``detections.png``. extra: more keys merged into the JSON report (e.g. ground truth).
        score_threshold: the lowest score drawn in ``detections.png`` (pass the run's
        ``PipelineConfig.score_threshold``; the target is drawn whatever its score).

    Returns: dict of the files written (name -> path).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    if rgb is not None:
        p = out / "detections.png"
        cv2.imwrite(str(p), cv2.cvtColor(draw_detections(rgb, result.detections, result.target, score_threshold),
                                           cv2.COLOR_RGB2BGR))
        files["detections.png"] = str(p)
    if result.frames:
        p = out / "grasp.png"
        cv2.imwrite(str(p), cv2.cvtColor(_strip(result.frames), cv2.COLOR_RGB2BGR))
        files["grasp.png"] = str(p)
    report = result.to_dict()
    if extra:
        report.update(extra)
    tmp = out / "report.json.tmp"
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out / "report.json")
    files["report.json"] = str(out / "report.json")
    (out / "report.md").write_text(_md(report, files))
    files["report.md"] = str(out / "report.md")
    return files
