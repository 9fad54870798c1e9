#!/usr/bin/env bash
# One time-boxed piece of the paper study on a GPU machine: render tabletop-v1 (once; kept in .paper/data),
# run the cells of the given seeds (finished ones are skipped, cut ones resume from their checkpoints) and
# pack every cell's result.json and train log into OUT/cells.tgz.
# usage: LIMIT_S=560 PARALLEL=8 bash experiments/paper/run_gpu.sh OUT SEED...
# The GPU machine lacks MuJoCo and pycocotools: fetch their wheels here first with
#   bash ../shared/tools/device-wheels.sh pycocotools==2.0.10
# and start the device command with the pip line that script prints (carry .whl; for EGL also carry .gl, see
# the device README), e.g. LIMIT_S=$((575 - SECONDS)) PARALLEL=8 bash experiments/paper/run_gpu.sh $OUT 0 1 2
# A later call on the same warm machine finds the render and the cut cells' checkpoints in /tmp/paper; on a
# fresh machine it renders again (about 300 s on 16 cores) and skips the cells carried in .cells.
set -uo pipefail
out=${1:?usage: run_gpu.sh OUT SEED...}; shift
t0=$(date +%s)
limit=${LIMIT_S:-560}
# Outside the checkout: each call replaces the checkout's copy on the device machine, a warm machine keeps /tmp.
root=${ROOT:-/tmp/paper}
export MUJOCO_GL=${MUJOCO_GL:-egl} PYTHONUNBUFFERED=1
mkdir -p "$root/runs" "$out"
# Cells finished in an earlier call whose machine is gone: carry their unpacked cells.tgz as .cells (git-ignored)
# and they are skipped here (study.py skips a cell with result.json).
[ -d .cells ] && cp -rn .cells/. "$root/runs/"
out=$(cd "$out" && pwd)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$out/hardware.txt"
nproc >> "$out/hardware.txt"
python3 experiments/paper/benchmark.py --root "$root/data" --workers "$(nproc)" > "$out/benchmark.json" 2> "$out/render.log"
echo "render done at $(( $(date +%s) - t0 )) s"
pack() { (cd "$root/runs" 2>/dev/null && find . -name result.json -o -name train.log -o -name 'dense_*.png' | tar czf "$out/cells.tgz.tmp" -T - && mv "$out/cells.tgz.tmp" "$out/cells.tgz"); }
# Pack what is finished every 20 s, so a call cut at the device's limit still brings back every finished cell.
(while sleep 20; do pack; done) &
packer=$!
left=$(( limit - ($(date +%s) - t0) - 85 ))
timeout "$left" python3 experiments/paper/study.py --data "$root/data" --runs "$root/runs" --seeds "$@" \
  --parallel "${PARALLEL:-8}" 2>&1 | tee "$out/study.log"
echo "study stopped at $(( $(date +%s) - t0 )) s"
# The shipped detector on the benchmark's own test split.
timeout 55 python3 -m jaxdet eval --checkpoint jaxhand/assets/tabletop_detector --val "$root/data/annotations/test.json" \
  --images-root "$root/data/images" --out "$out/shipped_eval_test.json" > "$out/shipped_eval.log" 2>&1
kill $packer 2>/dev/null; pack
ls -la "$out"
