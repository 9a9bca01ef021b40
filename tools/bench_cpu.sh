#!/usr/bin/env bash
# CPU benchmark for BENCHMARKS.md: volpaint and scikit-learn on the same
# machine in one run. 256³ phantom (train + classify per learner, SVMs with
# exactly 100 and 800 SVs), then Colin27 with the same strokes for both.
# Needs python3 with numpy, scikit-learn, nibabel (pip install ...).
# Usage: tools/bench_cpu.sh [OUT_DIR]   (results as JSON in OUT_DIR)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
out="${1:-$root/data/bench}"
mkdir -p "$out"
cd "$root"
cargo build --release --quiet
vp="$root/target/release/volpaint"
echo "== machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores, $(date -u +%F)"
echo "== volpaint, 256³ phantom"
"$vp" bench --classic --size 256 --json "$out/volpaint_phantom256.json"
echo "== scikit-learn / numpy, 256³ timing (synthetic features, same shapes)"
python3 tools/bench_sklearn.py --synthetic 256 --json "$out/sklearn_synth256.json"
colin="$(bash tools/fetch_colin27.sh)"
python3 tools/bench_sklearn.py --make-colin27-labels "$out/colin27_labels.nii.gz" \
  --volume "$colin/ch2.nii.gz" --truth "$colin/ch2bet.nii.gz" >/dev/null
echo "== volpaint, Colin27 (same strokes as scikit-learn below)"
"$vp" bench --classic --volume "$colin/ch2.nii.gz" --labels "$out/colin27_labels.nii.gz" \
  --truth "$colin/ch2bet.nii.gz" --json "$out/volpaint_colin27.json"
echo "== scikit-learn, Colin27"
python3 tools/bench_sklearn.py --volume "$colin/ch2.nii.gz" --labels "$out/colin27_labels.nii.gz" \
  --truth "$colin/ch2bet.nii.gz" --truth-positive --classify-limit-voxels 1000000 \
  --json "$out/sklearn_colin27.json"
