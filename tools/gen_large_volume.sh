#!/usr/bin/env bash
# Generates the large synthetic volume for the out-of-core benchmark (not
# committed): the procedural phantom at SIZE³ u8 (default 1024³ = 1 GiB),
# streamed chunk by chunk into OUT/phantom.zarr (OME-Zarr 0.5, zstd, 64³
# chunks) without holding the volume in memory, plus a model trained on the
# 128³ phantom's built-in strokes (OUT/model.json) to classify it with.
#
#   tools/gen_large_volume.sh [OUT=/tmp/volpaint-large] [SIZE=1024]
#
# Then, for example:
#   /usr/bin/time -v target/release/volpaint classify --device cpu \
#       --model OUT/model.json --volume OUT/phantom.zarr \
#       --out OUT/certainty.zarr --memory-limit 512M
set -euo pipefail
OUT=${1:-/tmp/volpaint-large}
SIZE=${2:-1024}
BIN=${VOLPAINT:-target/release/volpaint}
[ -x "$BIN" ] || cargo build --release
mkdir -p "$OUT/train"
"$BIN" phantom --out "$OUT/train" --size 128 --force >/dev/null
"$BIN" train --volume "$OUT/train/phantom.nii.gz" --labels "$OUT/train/labels.nii.gz" \
    --out "$OUT/model.json" >/dev/null
"$BIN" phantom --out "$OUT" --size "$SIZE" --format zarr --chunk 64 --force
du -sh "$OUT/phantom.zarr"
