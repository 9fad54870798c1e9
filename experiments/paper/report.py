"""Collects the paper study's cells into ``summary.json``, ``docs/paper_results.md`` and Figure 5.

    python experiments/paper/report.py --runs RUNS --benchmark BENCHMARK.json [--gpu-timing GPU.json]
        [--cpu-timing CPU.json] [--out experiments/results/paper] [--doc docs/paper_results.md]

``--gpu-timing`` and ``--cpu-timing`` are ``study.py --time-here`` outputs (one process alone on the machine);
without ``--gpu-timing`` the GPU column is each cell's own timing, taken while other cells shared the card.

Every number is a mean +- standard deviation over the training seeds of a variant (the seeds are listed);
a claim of the paper "holds" when our difference has the paper's sign and is at least twice its standard
error over seeds (sqrt(s1^2/n1 + s2^2/n2)), "does not hold" when it is that large with the other sign, and
"cannot tell" otherwise. Comparisons of one trained model under two test settings (Table 3's proposal counts,
AR@100 of soft against hard NMS) are paired by seed: the mean of the per-seed differences against twice its
standard error. The soft-NMS against hard-NMS AP claim is judged by the paired bootstrap over test images (95%
interval excluding 0) on each seed's model.
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import shutil
import sys

import numpy as np

from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository root (experiments/common.py)
from experiments import common  # noqa: E402,F401
from experiments.paper import study as S  # noqa: E402

# The paper's own numbers (Xiao et al. 2020): Table 4 on MS COCO (AP@0.5, AP, "mAP", test s/img) and Table 3.
PAPER_TABLE4 = {
    "c4_2fc": {"row": "Baseline from He, et al. (RPN, C4, 2fc)", "ap50": 47.3, "ap": 26.3, "map": 21.9, "s": 3.36},
    "c5_2fc": {"row": "Baseline with conv5 (RPN, C5, 2fc)", "ap50": 51.7, "ap": 30.6, "map": 30.9, "s": 3.31},
    "c4c5_2fc_s8": {"row": "Baseline with conv4 and conv5 (RPN, C4, C5, 2fc)", "ap50": 53.6, "ap": 32.3, "map": 31.6,
                    "s": 3.02},
    "c4c5_fullyconv_s8": {"row": "Baseline with conv4 and con5 (2 fully conv)", "ap50": 53.8, "ap": 32.1, "map": 31.8,
                          "s": 2.83},
}
PAPER_TABLE3 = {  # proposals -> metrics (AP, AP50, AP75, APS, APM, APL, ARS, ARM, ARL)
    2000: [0.428, 0.590, 0.472, 0.254, 0.433, 0.511, 0.451, 0.592, 0.650],
    1800: [0.420, 0.579, 0.453, 0.237, 0.421, 0.490, 0.438, 0.586, 0.647],
    1000: [0.340, 0.465, 0.380, 0.172, 0.290, 0.383, 0.391, 0.520, 0.578],
}
TABLE3_KEYS = ("AP", "AP50", "AP75", "APS", "APM", "APL", "ARS", "ARM", "ARL")  # the paper's Table 3 columns
COCO_KEYS = ("AP", "AP50", "AP75", "APS", "APM", "APL", "AR1", "AR10", "AR100", "ARS", "ARM", "ARL")


def load_cells(runs: str) -> dict[str, dict[int, dict]]:
    """{variant: {seed: result}} of every finished cell under ``runs``."""
    out: dict[str, dict[int, dict]] = {}
    for p in sorted(glob.glob(os.path.join(runs, "*", "seed*", "result.json"))):
        variant, seed = p.split(os.sep)[-3], int(p.split(os.sep)[-2][4:])
        with open(p) as f:
            out.setdefault(variant, {})[seed] = json.load(f)
    return out


def _ms(xs) -> str:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    if not xs:
        return "-"
    if len(xs) == 1:
        return f"{xs[0]:.3f}"
    return f"{np.mean(xs):.3f} +- {np.std(xs, ddof=1):.3f}"


def _verdict(a: list[float], b: list[float], sign: int = 1) -> tuple[str, float, float]:
    """(verdict, mean(a) - mean(b), its standard error) for the claim sign * (a - b) > 0."""
    if len(a) < 2 or len(b) < 2:
        return "cannot tell (fewer than 2 seeds)", float(np.mean(a) - np.mean(b)) if a and b else float("nan"), float("nan")
    d = float(np.mean(a) - np.mean(b))
    se = float(math.sqrt(np.var(a, ddof=1) / len(a) + np.var(b, ddof=1) / len(b)))
    if sign * d >= 2 * se and se > 0 or (se == 0 and sign * d > 0):
        return "holds", d, se
    if -sign * d >= 2 * se and se > 0 or (se == 0 and sign * d < 0):
        return "does not hold", d, se
    return "cannot tell", d, se


def _paired_verdict(a: list[float], b: list[float], sign: int = 1) -> tuple[str, float, float]:
    """(verdict, mean of a_i - b_i, its standard error) for the claim sign * (a - b) > 0, where a_i and b_i are
    the same seed's model under two test settings."""
    d = np.asarray(a, float) - np.asarray(b, float)
    if d.size < 2:
        return "cannot tell (fewer than 2 seeds)", float(d.mean()) if d.size else float("nan"), float("nan")
    m, se = float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))
    if sign * m > 2 * se:
        return "holds", m, se
    if -sign * m > 2 * se:
        return "does not hold", m, se
    return "cannot tell", m, se


def table4(cells, cpu_timing: dict, gpu_timing: dict | None = None) -> list[dict]:
    """One row per variant; ``gpu_timing`` ({variant: ms}, one process alone on the card) replaces the cells'
    own GPU timings (taken while other cells shared the card) when given."""
    rows = []
    for v in S.VARIANTS:
        if v not in cells:
            continue
        seeds = sorted(cells[v])
        rs = [cells[v][s] for s in seeds]
        m = [r["nms"][S.DEFAULT_NMS]["all"]["coco"] for r in rs]
        small = [r["nms"][S.DEFAULT_NMS]["small"]["coco"] for r in rs]
        rows.append({"variant": v, "seeds": seeds, "ap": [x["AP"] for x in m], "ap50": [x["AP50"] for x in m],
                     "ap75": [x["AP75"] for x in m], "ap_small": [x["APS"] for x in m],
                     "ap_small_subset": [x["AP"] for x in small], "ar100": [x["AR100"] for x in m],
                     "params": rs[0]["params"], "model_mb": rs[0]["model_bytes"] / 2**20,
                     "gpu_ms_per_image": ([gpu_timing[v]] if gpu_timing and v in gpu_timing
                                          else [r["ms_per_image_batch1"] for r in rs]),
                     "gpu_ms_shared_card": [r["ms_per_image_batch1"] for r in rs], "gpu": rs[0]["device"],
                     "cpu_ms_per_image": cpu_timing.get(v), "per_class_ap": {
                         k: [r["nms"][S.DEFAULT_NMS]["all"]["per_class_ap"][k] for r in rs]
                         for k in rs[0]["nms"][S.DEFAULT_NMS]["all"]["per_class_ap"]}})
    return rows


def table3(cells) -> list[dict]:
    rs = [cells[S.PAPER_VARIANT][s] for s in sorted(cells.get(S.PAPER_VARIANT, {}))]
    out = []
    for n in S.TABLE3_PROPOSALS:
        ms = [r["by_proposals"][str(n)] for r in rs if str(n) in r["by_proposals"]]
        if ms:
            out.append({"proposals": n, "seeds": sorted(cells[S.PAPER_VARIANT]),
                        **{k.lower(): float(np.mean([m[k] for m in ms])) for k in ms[0]},
                        **{k.lower() + "_per_seed": [m[k] for m in ms] for k in ms[0]}})
    return out


def nms_rows(cells) -> list[dict]:
    rs = [cells[S.PAPER_VARIANT][s] for s in sorted(cells.get(S.PAPER_VARIANT, {}))]
    out = []
    for name in S.NMS_SETTINGS:
        method = "hard" if name.startswith("hard") else ("soft_gaussian" if "gaussian" in name else "soft_linear")
        thr = S.NMS_SETTINGS[name].get("soft_nms_threshold", S.NMS_SETTINGS[name].get("nms_threshold"))
        for subset in ("all", "dense"):
            ms = [r["nms"][name][subset]["coco"] for r in rs]
            out.append({"method": method, "threshold": thr, "subset": subset, "setting": name,
                        "seeds": sorted(cells[S.PAPER_VARIANT]),
                        "ap": float(np.mean([m["AP"] for m in ms])), "ap50": float(np.mean([m["AP50"] for m in ms])),
                        "ap75": float(np.mean([m["AP75"] for m in ms])), "ar100": float(np.mean([m["AR100"] for m in ms])),
                        "ap_per_seed": [m["AP"] for m in ms], "ar100_per_seed": [m["AR100"] for m in ms]})
    return out


def soft_vs_hard(cells) -> list[dict]:
    out = []
    seeds = sorted(cells.get(S.PAPER_VARIANT, {}))
    for subset in ("all", "dense"):
        bs = [cells[S.PAPER_VARIANT][s]["bootstrap"][subset] for s in seeds]
        if bs:
            out.append({"subset": subset, "soft": S.DEFAULT_NMS, "hard": S.HARD_REF, "seeds": seeds,
                        "delta_ap": float(np.mean([b["delta"] for b in bs])),
                        "ci95": [float(np.mean([b["ci95"][0] for b in bs])), float(np.mean([b["ci95"][1] for b in bs]))],
                        "per_seed": bs})
    return out


def figure5(t4: list[dict], path: str) -> str | None:
    """Per-class AP (mean over seeds) of the best variant beside the C5 baseline (when it was run), as a grouped
    bar chart."""
    import cv2

    by = {r["variant"]: r for r in t4}
    if not t4:
        return None
    best = max(t4, key=lambda r: np.mean(r["ap"]))
    names = list(best["per_class_ap"])
    series = [(best["variant"], [np.mean(best["per_class_ap"][n]) for n in names], (180, 110, 40))]
    if "c5_2fc" in by and best["variant"] != "c5_2fc":
        series.append(("c5_2fc", [np.mean(by["c5_2fc"]["per_class_ap"][n]) for n in names], (60, 160, 60)))
    top, left, right, bar, gap = 50, 90, 80, 16, 12
    h = top + len(names) * (2 * bar + gap) + 40
    w = 760
    img = np.full((h, w, 3), 255, np.uint8)
    cv2.putText(img, "AP per class (tabletop-v1 test, mean over seeds)", (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 1, cv2.LINE_AA)
    for k, (label, _, col) in enumerate(series):
        cv2.rectangle(img, (10 + 230 * k, 32), (24 + 230 * k, 44), col, -1)
        cv2.putText(img, label, (30 + 230 * k, 43), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    span = w - left - right
    for t in np.linspace(0, 1, 6):
        x = int(left + t * span)
        cv2.line(img, (x, top), (x, h - 30), (225, 225, 225), 1)
        cv2.putText(img, f"{t:.1f}", (x - 10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    for i, n in enumerate(names):
        y0 = top + i * (2 * bar + gap)
        cv2.putText(img, n, (8, y0 + bar + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        for k, (_, vals, col) in enumerate(series):
            y = y0 + k * bar
            ok = not np.isnan(vals[i])  # NaN: the class has no ground truth in the test split
            x2 = int(left + (float(np.clip(vals[i], 0, 1)) if ok else 0.0) * span)
            cv2.rectangle(img, (left, y), (max(x2, left + 1), y + bar - 2), col, -1)
            cv2.putText(img, f"{vals[i]:.3f}" if ok else "n/a", (x2 + 4, y + bar - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 1, cv2.LINE_AA)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    cv2.imwrite(path, img)
    return path

DIFFERENCES = """- **Data.** The paper trains and tests on MS COCO, PASCAL VOC 2012 and a self-built set of about 400
  photos. This study uses `tabletop-v1`, the project's own rendered tabletop scenes (6 classes, 2 to 6
  objects per image, MuJoCo's renderer); no real image is involved. Absolute AP values are therefore not
  comparable with the paper's COCO numbers; only the direction and size of the differences between variants
  are.
- **Initialisation.** The paper fine-tunes an ImageNet-pretrained VGG16 (lr 1e-3, 11 epochs). No pretrained
  weights may be downloaded here, so every variant trains from scratch with GroupNorm, which needs a larger
  learning rate (0.02 after 150 warm-up steps); each run is 1500 steps of 8 images (6.25 epochs of the 1920
  training images), decayed by 10 at 7/11 and 10/11 of the run as the paper's schedule.
- **Width and input size.** The trunk runs at a quarter of VGG16's width (16 ... 128 channels), a 256-wide
  head, and 320-pixel inputs, so that 24 training runs fit into the GPU time of one session.
- **Seeds.** Each variant is trained with several seeds (the table lists them); the paper reports one run.
- **Test time.** The paper's test times (about 3 s per image) come from its hardware and TensorFlow; ours are
  one image at a time on the GPU named beside them and, separately, on the CPU.
"""


def _fmt_mean(xs, scale=1.0):
    xs = [x * scale for x in xs]
    return _ms(xs)


def _claims(summary) -> list[tuple[str, str, str]]:
    by = {r["variant"]: r for r in summary["table4"]}
    rows = []

    def cmp(a, b, key, claim, sign=1):
        if a in by and b in by:
            v, d, se = _verdict(by[a][key], by[b][key], sign)
            rows.append((claim, f"{key.upper()} {a} - {b} = {d:+.3f} (s.e. {se:.3f}, seeds {by[a]['seeds']} / "
                         f"{by[b]['seeds']})", v))

    cmp("c5_2fc", "c4_2fc", "ap", "conv5_3 features beat conv4_3 alone (Table 4: AP 30.6 vs 26.3)")
    cmp("c4c5_2fc_s8", "c5_2fc", "ap", "the conv4_3 + conv5_3 fusion beats conv5_3 (Table 4: AP 32.3 vs 30.6)")
    cmp("c4c5_2fc_s8", "c5_2fc", "ap50", "the fusion beats conv5_3 at AP50 (Table 4: 53.6 vs 51.7)")
    cmp("c4c5_2fc_s8", "c5_2fc", "ap_small", "the fusion helps small objects (the paper's motivation for conv4_3)")
    cmp("c4c5_2fc_s8", "c4c5_2fc_s16", "ap", "upsampling conv5_3 (stride 8, the paper) beats pooling conv4_3 (stride 16)")
    cmp("c4c5_fullyconv_s8", "c4c5_2fc_s8", "ap50", "a fully convolutional head matches 2fc (Table 4: AP50 53.8 vs 53.6)")
    if "c4c5_fullyconv_s8" in by and "c4c5_2fc_s8" in by:
        a, b = by["c4c5_2fc_s8"]["gpu_ms_per_image"], by["c4c5_fullyconv_s8"]["gpu_ms_per_image"]
        if len(a) == 1 and len(b) == 1:  # one timing each (median of repeats, one process alone on the card)
            d = a[0] - b[0]
            v = "holds" if d > 0.05 * a[0] else ("does not hold" if d < -0.05 * a[0] else "cannot tell (within 5%)")
            m = f"GPU ms/img 2fc {a[0]:.2f}, fullyconv {b[0]:.2f} (one process alone on the card)"
        else:
            v, d, se = _verdict(a, b)
            m = f"GPU ms/img 2fc - fullyconv = {d:+.2f} (s.e. {se:.2f}; cells sharing the card)"
        rows.append(("the fully convolutional head is faster than 2fc (Table 4: 2.83 vs 3.02 s/img)", m, v))
    for small, what in (("c4c5_1fc_s8", "one fc layer"), ("c4c5_2fc_s8_half_width", "half the width"),
                        ("c4c5_2fc_s8_no_conv5_3", "conv5_3 removed")):
        if small in by and "c4c5_2fc_s8" in by:
            v, d, se = _verdict(by[small]["ap"], by["c4c5_2fc_s8"]["ap"], 1)
            rows.append((f"{what}: a smaller model (paper: the optimizations keep accuracy)",
                         f"params {by[small]['params']:,} vs {by['c4c5_2fc_s8']['params']:,}; AP {d:+.3f} (s.e. {se:.3f})",
                         "does not hold" if v == "does not hold" else "holds (no AP loss beyond 2 s.e.)"))
    t3 = {r["proposals"]: r for r in summary["table3"]}
    for lo in (1000, 100):
        if 2000 in t3 and lo in t3:
            v, d, se = _paired_verdict(t3[2000]["ap_per_seed"], t3[lo]["ap_per_seed"])
            rows.append((f"more test proposals give a higher AP (Table 3: 0.428 at 2000, 0.340 at 1000; here 2000 "
                         f"against {lo})", f"AP(2000) - AP({lo}) = {d:+.4f} (paired s.e. {se:.4f})", v))
    nms = {(r["setting"], r["subset"]): r for r in summary["nms"]}
    for subset in ("all", "dense"):
        a, b = nms.get((S.DEFAULT_NMS, subset)), nms.get((S.HARD_REF, subset))
        if a and b:
            v, d, se = _paired_verdict(a["ar100_per_seed"], b["ar100_per_seed"])
            rows.append((f"soft-NMS (T=0.3) recalls more objects than hard NMS (T=0.5) on `{subset}` images "
                         "(the paper's Figures 6-7: neighbours no longer suppressed)",
                         f"AR@100 soft - hard = {d:+.4f} (paired s.e. {se:.4f})", v))
    for sv in summary["soft_vs_hard"]:
        lo_all = all(b["ci95"][0] > 0 for b in sv["per_seed"])
        hi_all = all(b["ci95"][1] < 0 for b in sv["per_seed"])
        v = "holds" if lo_all else ("does not hold" if hi_all else "cannot tell")
        rows.append((f"soft-NMS (eq. 8, T=0.3) beats hard NMS (eq. 7, T=0.5) on `{sv['subset']}` images (Figures 6-7)",
                     "AP delta per seed " + ", ".join(f"{b['delta']:+.4f} [{b['ci95'][0]:+.4f}, {b['ci95'][1]:+.4f}]"
                                                      for b in sv["per_seed"]), v))
    if summary["table4"]:
        best = max(summary["table4"], key=lambda r: np.mean(r["ap"]))
        rows.append(("about 95% accuracy on a self-built tabletop set; our target AP50 >= 0.95 and AP >= 0.75",
                     f"best variant {best['variant']}: AP50 {_ms(best['ap50'])}, AP {_ms(best['ap'])}",
                     "holds" if np.mean(best["ap50"]) >= 0.95 and np.mean(best["ap"]) >= 0.75 else "does not hold"))
    return rows


def write_doc(summary: dict, path: str, figure: str | None) -> None:
    b = summary["benchmark"]
    L = ["# The paper's evidence, measured", "",
         "Xiao et al. 2020 argue with Table 4 (feature maps and heads), Table 3 (test proposals), soft-NMS against",
         "NMS (Figures 6 and 7) and Figure 5 (per-class AP). This page lays each out as the paper does, the",
         "paper's numbers beside ours, from `experiments/results/paper/summary.json`, which",
         "`python experiments/paper/report.py` writes from the cells of `experiments/paper/study.py`.", "",
         *([summary["note"], ""] if summary.get("note") else []),
         f"**Benchmark:** `{b['name']}` ({b['scale']} scale): {b['n']} rendered scenes of {b['height']} x {b['width']}, "
         f"seed {b['seed']}, splits {b['splits']['train']['images']} / {b['splits']['val']['images']} / "
         f"{b['splits']['test']['images']} (train / val / test); test subsets `dense` "
         f"({b['test_subsets']['dense']} images: two boxes with IoU >= {b['dense_iou']}) and `small` "
         f"({b['test_subsets']['small']} images: an object under {int(math.sqrt(b['small_area']))}^2 px). Annotation SHA-256: "
         + ", ".join(f"{k} `{v[:16]}`" for k, v in b["sha256"].items()) + ". All numbers below are on its test split.",
         "", f"**Recipe:** `{json.dumps(summary['recipe'])}`.", "",
         "## What differs from the paper", "", DIFFERENCES, "## Table 4: feature maps, heads, size, speed", "",
         "| variant | paper row | paper AP@0.5 / AP | seeds | AP50 | AP | AP75 | AP small | params | size MB | "
         "GPU ms/img | CPU ms/img |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary["table4"]:
        p = PAPER_TABLE4.get(r["variant"])
        cpu = r.get("cpu_ms_per_image")
        paper = f"{p['ap50']} / {p['ap']}" if p else "-"
        L.append(f"| `{r['variant']}` | {p['row'] if p else '-'} | {paper} | "
                 f"{r['seeds']} | {_ms(r['ap50'])} | {_ms(r['ap'])} | {_ms(r['ap75'])} | {_ms(r['ap_small'])} | "
                 f"{r['params']:,} | {r['model_mb']:.1f} | {_ms(r['gpu_ms_per_image'])} | "
                 f"{f'{cpu:.0f}' if cpu else '-'} |")
    gpu = summary["table4"][0]["gpu"] if summary["table4"] else "-"
    gt, ct = summary.get("gpu_timing") or {}, summary.get("cpu_timing") or {}
    if gt:
        L += ["", f"GPU times: one Kinect-sized frame (batch 1, the whole detector, median of 10, random weights: "
              f"`study.py --time-here`) on an {gt.get('device', gpu)}, one process alone on the card."]
    else:
        L += ["", f"GPU times: one image (batch 1, the whole detector, median of 20) on a {gpu}, several cells "
              "sharing the card."]
    L += [f"CPU times: the same with JAX on the CPU ({ct.get('cores', '?')} cores; {ct.get('cpu', '?')})."
          f"{' ' + ct['note'] if ct.get('note') else ''}" if ct else "CPU times: not measured.", ""]
    L += ["## Table 3: test proposals (the paper variant, trained with 2000 post-NMS proposals)", "",
          f"The paper's variant (`{S.PAPER_VARIANT}`, fixed before the study), not the best one on our data; the 12 "
          "COCO metrics (the paper's table has 9).", "",
          "| metric | " + " | ".join(f"ours {r['proposals']}" for r in summary["table3"]) + " | paper 2000 | paper 1800 | paper 1000 |",
          "|---|" + "---|" * (len(summary["table3"]) + 3)]
    for k in COCO_KEYS:
        paper = [f"{PAPER_TABLE3[n][TABLE3_KEYS.index(k)]:.3f}" if k in TABLE3_KEYS else "-" for n in (2000, 1800, 1000)]
        L.append(f"| {k} | " + " | ".join(_ms(r[k.lower() + "_per_seed"]) for r in summary["table3"]) + " | "
                 + " | ".join(paper) + " |")
    L += ["", "## Soft-NMS against NMS (the paper variant; only the post-processing changes)", "",
          "`jaxdet.ops.nms` suppresses a box whose IoU with a kept box is strictly greater than the threshold",
          "(torchvision's rule); eq. 7 writes `IoU >= T`. The two differ only for an IoU exactly equal to T.", "",
          "| method | T | subset | AP | AP50 | AP75 | AR@100 |", "|---|---|---|---|---|---|---|"]
    for r in summary["nms"]:
        L.append(f"| {r['method']} | {r['threshold'] if r['threshold'] is not None else 'sigma 0.5'} | {r['subset']} | "
                 f"{_ms(r['ap_per_seed'])} | {r['ap50']:.3f} | {r['ap75']:.3f} | {_ms(r['ar100_per_seed'])} |")
    L += ["", "Paired bootstrap over test images (500 resamples, the same images for both), soft-NMS minus hard NMS:", "",
          "| subset | seed | AP soft | AP hard | delta | 95% interval |", "|---|---|---|---|---|---|"]
    for sv in summary["soft_vs_hard"]:
        for s, bb in zip(sv["seeds"], sv["per_seed"]):
            L.append(f"| {sv['subset']} | {s} | {bb['ap_a']:.4f} | {bb['ap_b']:.4f} | {bb['delta']:+.4f} | "
                     f"[{bb['ci95'][0]:+.4f}, {bb['ci95'][1]:+.4f}] |")
    pics = sorted(glob.glob(os.path.join(os.path.dirname(path), "paper_dense_soft_vs_hard_*.png")))
    if pics:
        L += ["", "Dense test images, hard NMS (left) and soft-NMS (right), detections scoring 0.3 and up:", ""]
        L += [f"![dense {i}]({os.path.basename(p)})" for i, p in enumerate(pics)]
    L += ["", "## Figure 5: AP per class", ""]
    if figure:
        L += [f"![per-class AP]({os.path.relpath(figure, os.path.dirname(path))})", ""]
    L += ["## Claims", "", "| the paper's claim | our measurement | verdict |", "|---|---|---|"]
    L += [f"| {c} | {m} | {v} |" for c, m, v in _claims(summary)]
    L += ["", "Verdict rule: a difference counts when it is at least twice its standard error over seeds; the",
          "soft-NMS claims need every seed's bootstrap interval on one side of 0.", ""]
    with open(path, "w") as f:
        f.write("\n".join(L))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", required=True)
    ap.add_argument("--benchmark", required=True, help="benchmark.py's JSON output for the data the cells used")
    ap.add_argument("--gpu-timing", help="study.py --time-here's JSON output on the GPU (one process alone)")
    ap.add_argument("--cpu-timing", help="study.py --time-here's JSON output on the CPU")
    ap.add_argument("--pictures", type=int, default=3,
                    help="dense soft-vs-hard pictures of the paper variant's first seed copied beside the doc")
    ap.add_argument("--out", default="experiments/results/paper")
    ap.add_argument("--doc", default="docs/paper_results.md")
    ap.add_argument("--note", default="", help="a paragraph under the title (what the cells are, what is missing)")
    ap.add_argument("--recipe", help="JSON file of the recipe the cells were trained with (default: the study's)")
    a = ap.parse_args(argv)
    cells = load_cells(a.runs)
    with open(a.benchmark) as f:
        bench = json.load(f)
    cpu = {}
    if a.cpu_timing:
        with open(a.cpu_timing) as f:
            cpu = json.load(f)
    gpu = {}
    if a.gpu_timing:
        with open(a.gpu_timing) as f:
            gpu = json.load(f)
    t4 = table4(cells, cpu.get("ms_per_image", {}), gpu.get("ms_per_image"))
    recipe = S.RECIPES[bench.get("scale", "gpu")]
    if a.recipe:
        with open(a.recipe) as f:
            recipe = json.load(f)
    summary = {"benchmark": bench, "recipe": recipe, "note": a.note, "table4": t4,
               "table3": table3(cells), "nms": nms_rows(cells), "soft_vs_hard": soft_vs_hard(cells),
               "cpu_timing": cpu, "gpu_timing": gpu, "paper_variant": S.PAPER_VARIANT}
    if t4:
        summary["best_variant"] = max(t4, key=lambda r: np.mean(r["ap"]))["variant"]
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    fig = figure5(t4, os.path.join(a.out, "figure5_per_class_ap.png"))
    seeds = sorted(cells.get(S.PAPER_VARIANT, {}))
    if seeds:  # the seed's Figures 6-7: the same dense test images under hard and soft NMS
        src = S.cell_dir(a.runs, S.PAPER_VARIANT, seeds[0])
        for k in range(a.pictures):
            p = os.path.join(src, f"dense_soft_vs_hard_{k}.png")
            if os.path.isfile(p):
                shutil.copyfile(p, os.path.join(os.path.dirname(os.path.abspath(a.doc)), f"paper_dense_soft_vs_hard_{k}.png"))
    write_doc(summary, a.doc, fig)
    print(json.dumps({"cells": {v: sorted(c) for v, c in cells.items()}, "figure5": fig}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
