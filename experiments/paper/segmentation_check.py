"""The segmentation render against the projected geometry, with and without offscreen multisampling.

    python experiments/paper/segmentation_check.py [--seed 2028] [--scenes 3] [--out FILE.json]

For each scene of ``render-dataset``'s scene distribution (424 x 512), renders the segmentation in a context
with the model's default ``offsamples`` (4) and in one with 0, and reports how far each object's box lies
outside the projection of its own geometry (``jaxhand.world.scene.projected_boxes``; 0.5 px is the pixel
grid). On an NVIDIA H100's EGL the multisampled ID render put labels up to 207 px outside their objects; with
0 samples every box was within half a pixel, and equal to the CPU's (``experiments/results/paper/
segmentation_render_h100_vs_cpu.json``). ``SceneRenderer`` renders segmentation with 0 samples since.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402


def check(seed: int, scenes: int) -> dict:
    import mujoco

    from jaxhand.perception import dataset as D
    from jaxhand.world import scene as S

    cfg = D.default_config()
    rows = []
    for i in range(scenes):
        sc = S.sample_scene(np.random.default_rng([seed, i]), cfg.scene_config())
        rec = {"index": i}
        for key, samples in (("default", None), ("off0", 0)):
            model = S.build_model(sc)
            data = S.initial_data(model, sc)
            if samples is not None:
                model.vis.quality.offsamples = samples
            with mujoco.Renderer(model, cfg.height, cfg.width) as r:
                r.enable_segmentation_rendering()
                r.update_scene(data, S.CAMERA_NAME)
                raw = r.render()
            ids, types = raw[..., 0], raw[..., 1]
            labels = S.geom_labels(model, sc)
            seg = np.full(ids.shape, S.SEG_BACKGROUND, np.int32)
            ok = (types == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0)
            seg[ok] = labels[ids[ok]]
            cam_id = model.camera(S.CAMERA_NAME).id
            T = S.cam.pose_from_mujoco(data.cam_xpos[cam_id], data.cam_xmat[cam_id])
            pb = S.projected_boxes(model, data, sc, sc.intrinsics, T)
            boxes, areas = S.visible_boxes(seg, len(sc.objects), 30)
            rec[key] = {"boxes": boxes.tolist(), "outside": [
                float(max(0, *(pb[k, :2] - boxes[k, :2]), *(boxes[k, 2:] - pb[k, 2:]))) if areas[k] else 0.0
                for k in range(len(sc.objects))]}
        rows.append(rec)
    return {"seed": seed, "rows": rows}


def main(argv=None) -> int:
    ap = common.parser(__doc__)
    ap.add_argument("--seed", type=int, default=2028)
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--out")
    a = ap.parse_args(argv)
    res = {"hardware": common.hardware(jax_devices=False), **check(a.seed, a.scenes)}
    for r in res["rows"]:
        print(r["index"], "outside (px), multisampled:", [round(x, 1) for x in r["default"]["outside"]],
              "0 samples:", [round(x, 1) for x in r["off0"]["outside"]], flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
