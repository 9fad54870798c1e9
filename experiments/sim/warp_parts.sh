#!/usr/bin/env bash
# NVIDIA Warp (the `warp` extra, MJX's Warp backend) onto a GPU machine whose transfers hold 64 MiB: its wheel
# (about 150 MB, 380 MB unpacked) is unpacked here without its examples and tests, packed as one xz tarball
# (about 96 MB), cut into three parts of at most 32 MiB (each leaves room for the checkout, about 20 MB, in one
# call's 64 MiB), carried over consecutive device calls after the one that installs .whl, and joined there.
#   here:      bash experiments/sim/warp_parts.sh split          # .warp/1 .. .warp/N + sha256
#   each call: carry one part folder, e.g. carry [".warp/1"], and start the command with
#              bash experiments/sim/warp_parts.sh collect && export PYTHONPATH=/tmp/site:$PWD
# `collect` moves the carried parts to /tmp/warp_parts (outside the checkout, which each call replaces; a warm
# machine keeps /tmp), and once every part is there and the joined tarball's SHA-256 matches, unpacks it into
# /tmp/site (where the device README's pip line puts MuJoCo; the tarball holds the wheel's dist-info, so pip
# sees warp-lang as installed). It prints what it still lacks.
set -euo pipefail
version=1.20.1
case "${1:-}" in
split)
  top=$(git rev-parse --show-toplevel); cd "$top"
  grep -qx '/.warp/' .git/info/exclude 2>/dev/null || echo '/.warp/' >> .git/info/exclude
  rm -rf .warp && mkdir -p .warp/tmp
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
    --platform manylinux_2_28_x86_64 -d .warp/tmp "warp-lang==$version"
  whl=$(ls .warp/tmp/*.whl)
  mkdir .warp/tmp/x && (cd .warp/tmp/x && python3 -m zipfile -e "../$(basename "$whl")" . && rm -rf warp/examples warp/tests)
  tar -C .warp/tmp/x -cf - . | xz -9 -T2 > .warp/tmp/warp.tar.xz
  (cd .warp/tmp && split -b 32M -d -a 1 warp.tar.xz part. && sha256sum warp.tar.xz > SHA256)
  i=1
  for p in .warp/tmp/part.*; do mkdir -p ".warp/$i"; mv "$p" ".warp/$i/"; cp .warp/tmp/SHA256 ".warp/$i/"; i=$((i+1)); done
  rm -rf .warp/tmp
  du -sh .warp/*;;
collect)
  mkdir -p /tmp/warp_parts /tmp/site
  for d in .warp/*/; do [ -d "$d" ] && cp "$d"/* /tmp/warp_parts/; done
  cd /tmp/warp_parts
  name=$(awk '{print $2}' SHA256)
  if python3 -c "import sys; sys.path.insert(0, '/tmp/site'); import warp" 2>/dev/null; then
    echo "warp already installed in /tmp/site"; exit 0
  fi
  cat part.* > "$name"
  if sha256sum -c SHA256 >/dev/null 2>&1; then
    tar -C /tmp/site -xJf "$name" && rm -f "$name"
    echo "warp-lang $version unpacked into /tmp/site"
  else
    rm -f "$name"; echo "warp parts so far: $(ls part.* | tr '\n' ' ')(not complete yet)"
  fi;;
*) echo "usage: warp_parts.sh split|collect" >&2; exit 2;;
esac
