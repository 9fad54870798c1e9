#!/usr/bin/env bash
# Trains the detector shipped in jaxhand/assets/tabletop_detector: render the synthetic tabletop set, train a
# reduced-width vgg16_c4c5_2fc from scratch (GroupNorm), evaluate on the held-out test split.
# usage: [BATCH=4] [SEED=2026] [SENSOR=ideal] [EXTRA="key=value ..."] bash experiments/detector/train_tabletop_detector.sh RUN_DIR [N_IMAGES]
#        [STEPS] [WORKERS]      (EXTRA: more `jaxdet train --set` overrides; they win over the ones below)
# The shipped model (jaxhand/assets/tabletop_detector/README.md), on one H100:
#   SEED=2028 BATCH=8 EXTRA="min_size=320 max_size=400 anchor_sizes=24,48,96" bash ... RUN_DIR 2400 5000 16
# (SENSOR: render-dataset's --sensor; the shipped model was trained on ideal frames.)
# The same commands with width=1 head_dim=4096 min_size=424 max_size=512 give the full-size model on a GPU.
set -euo pipefail
run=${1:?usage: train_tabletop_detector.sh RUN_DIR [N_IMAGES] [STEPS] [WORKERS]}
n=${2:-2400}
steps=${3:-2000}
workers=${4:-$(nproc)}
batch=${BATCH:-4}
seed=${SEED:-2026}
sensor=${SENSOR:-ideal}
read -r -a extra <<< "${EXTRA:-}"
py=${PYTHON:-python3}
export MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$run"
t0=$(date +%s)
[ -f "$run/data/annotations/train.json" ] || \
  $py -m jaxhand render-dataset --out "$run/data" --n "$n" --seed "$seed" --sensor "$sensor" --workers "$workers" --quiet
t1=$(date +%s)
$py -m jaxdet train --preset vgg16_c4c5_2fc --train "$run/data/annotations/train.json" \
  --val "$run/data/annotations/val.json" --images-root "$run/data/images" --workdir "$run/work" \
  --set width=0.25 norm=group head_dim=256 roi_op=align min_size=224 max_size=288 fusion_stride=8 \
        anchor_sizes=16,32,64 rpn_pre_nms_top_n_train=2000 rpn_post_nms_top_n_train=256 \
        rpn_pre_nms_top_n_test=1000 rpn_post_nms_top_n_test=100 batch_size="$batch" steps="$steps" lr=0.02 \
        warmup_steps=200 checkpoint_every=250 log_every=25 progress=false "${extra[@]}"
t2=$(date +%s)
$py -m jaxdet eval --checkpoint "$run/work/model" --val "$run/data/annotations/test.json" \
  --images-root "$run/data/images" --out "$run/eval_test.json"
t3=$(date +%s)
echo "{\"render_s\": $((t1 - t0)), \"train_s\": $((t2 - t1)), \"eval_s\": $((t3 - t2)), \"n_images\": $n, \"steps\": $steps, \"seed\": $seed, \"batch\": $batch, \"extra\": \"${EXTRA:-}\"}" \
  | tee "$run/times.json"
