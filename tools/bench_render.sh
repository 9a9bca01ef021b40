#!/usr/bin/env bash
# Ray casting side by side in one run: volpaint's ray caster (lavapipe, via
# the ignored `bench_render` test) and VTK's CPU ray caster
# (vtkFixedPointVolumeRayCastMapper, tools/bench_vtk.py) on the same 256³
# phantom certainty volume, the same ramp (0.4..0.8), both opacity settings
# (max opacity 0.05 and 1 per voxel), 512², 2 threads, at step ½ and 1
# voxel. Prints each line and then fps ratios volpaint / VTK.
#
#   tools/bench_render.sh            # needs `pip install vtk` (9.x)
#   FRAMES=4 SIZE=256 tools/bench_render.sh
set -euo pipefail
cd "$(dirname "$0")/.."
SIZE=${SIZE:-256}
FRAMES=${FRAMES:-3}
OUT=${OUT:-target/bench_render}
mkdir -p "$OUT"
LOG="$OUT/log.txt"
: >"$LOG"

echo "== volpaint (lavapipe), ${SIZE}³ → 512², best of $FRAMES frames" | tee -a "$LOG"
VOLPAINT_BENCH_SIZE=$SIZE VOLPAINT_BENCH_FRAMES=$FRAMES VOLPAINT_BENCH_OUT="$OUT" \
    LP_NUM_THREADS=${LP_NUM_THREADS:-2} \
    cargo test --release --test raycast bench_render -- --ignored --nocapture 2>&1 |
    grep -E "^adapter|bench_render ${SIZE}" | tee -a "$LOG"

for step in 0.5 1; do
    echo "== VTK fixed-point CPU ray caster, step $step voxel" | tee -a "$LOG"
    python3 tools/bench_vtk.py --raw "$OUT/certainty.raw" --dims "$SIZE" "$SIZE" "$SIZE" \
        --frames $((FRAMES * 2)) --threads 2 --step "$step" --png "$OUT/vtk_step${step}_" 2>/dev/null |
        tee -a "$LOG"
done

python3 - "$LOG" "$SIZE" <<'EOF'
import re, sys
log, size = open(sys.argv[1]).read(), sys.argv[2]
ours = {}
for m in re.finditer(rf"bench_render {size}³ → 512² (.+?) max_opacity ([\d.]+): [\d.]+ s/frame = ([\d.]+) fps", log):
    ours[(m.group(1), float(m.group(2)))] = float(m.group(3))
vtk = {}
for m in re.finditer(r"vtk fixed-point max_opacity ([\d.]+) step ([\d.]+): [\d.]+ s/frame = ([\d.]+) fps", log):
    vtk[(float(m.group(2)), float(m.group(1)))] = float(m.group(3))
print("== volpaint PRE (with skipping) / VTK fixed-point, same step and opacity")
for (mode, step) in [("pre+skip", 0.5), ("pre+skip step1", 1.0)]:
    for op in (0.05, 1.0):
        a, b = ours.get((mode, op)), vtk.get((step, op))
        if a and b:
            print(f"step {step} max_opacity {op}: volpaint {a:.2f} fps, VTK {b:.2f} fps, ratio {a / b:.2f}")
cpu = {}
for m in re.finditer(rf"bench_render {size}³ → 512² (post.*?) max_opacity ([\d.]+): .*CPU ([\d.]+) s/frame", log):
    cpu[(m.group(1), float(m.group(2)))] = float(m.group(3))
print("== POST with certified brick bounds vs without (CPU s/frame; fps goal >= 2 translucent)")
for net in ("11-2-1", "11-8-1"):
    for plain, skip in [("post", "post+skip"), ("post step1", "post+skip step1")]:
        for op in (0.05, 1.0):
            a, b = cpu.get((f"{plain} MLP {net}", op)), cpu.get((f"{skip} MLP {net}", op))
            if a and b:
                print(f"MLP {net} {plain} max_opacity {op}: {a:.2f} -> {b:.2f} CPU s/frame ({a / b:.1f}x)")
EOF
