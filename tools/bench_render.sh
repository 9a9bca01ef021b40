#!/usr/bin/env bash
# Ray casting side by side in one run: volpaint's ray caster (lavapipe, via
# the ignored `bench_render` test) and VTK's CPU ray caster
# (vtkFixedPointVolumeRayCastMapper, tools/bench_vtk.py) on the same 256³
# phantom certainty volume, the same ramp (0.4..0.8), both opacity settings
# (max opacity 0.05 and 1 per voxel), 512², 2 threads, at step ½ and 1
# voxel. Prints each line, then volpaint / VTK ratios of wall-clock fps
# and of CPU seconds per frame (median over the frames, all threads of each
# process: on a shared machine the comparable figure), and the load average.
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
echo "== load before: $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$LOG"

echo "== volpaint (lavapipe), ${SIZE}³ → 512², best of $FRAMES frames" | tee -a "$LOG"
VOLPAINT_BENCH_SIZE=$SIZE VOLPAINT_BENCH_FRAMES=$FRAMES VOLPAINT_BENCH_OUT="$OUT" \
    LP_NUM_THREADS=${LP_NUM_THREADS:-2} \
    cargo test --release --test raycast bench_render -- --ignored --nocapture 2>&1 |
    grep -E "^adapter|bench_render ${SIZE}|panicked|^error" | tee -a "$LOG"

for step in 0.5 1; do
    echo "== VTK fixed-point CPU ray caster, step $step voxel" | tee -a "$LOG"
    python3 tools/bench_vtk.py --raw "$OUT/certainty.raw" --dims "$SIZE" "$SIZE" "$SIZE" \
        --frames $((FRAMES * 2)) --threads 2 --step "$step" --png "$OUT/vtk_step${step}_" 2>/dev/null |
        tee -a "$LOG"
done

echo "== load after: $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$LOG"

python3 - "$LOG" "$SIZE" <<'EOF'
import re, sys
log, size = open(sys.argv[1]).read(), sys.argv[2]
# (fps, median CPU s/frame) per (mode, max opacity) and per (step, max opacity).
ours = {}
for m in re.finditer(rf"bench_render {size}³ → 512² (.+?) max_opacity ([\d.]+): [\d.]+ s/frame = ([\d.]+) fps; "
                     r"CPU [\d.]+ s/frame \(median ([\d.]+)\)", log):
    ours[(m.group(1), float(m.group(2)))] = (float(m.group(3)), float(m.group(4)))
vtk = {}
for m in re.finditer(r"vtk fixed-point max_opacity ([\d.]+) step ([\d.]+): [\d.]+ s/frame = ([\d.]+) fps.*?CPU ([\d.]+) s/frame", log):
    vtk[(float(m.group(2)), float(m.group(1)))] = (float(m.group(3)), float(m.group(4)))
if not ours or not vtk:
    sys.exit("bench_render.sh: no volpaint or no VTK results in the log (see above)")
print("== volpaint PRE (with skipping) vs VTK fixed-point, same step and opacity")
print("   (speed ratio = VTK CPU s / volpaint CPU s: >= 1 means volpaint needs no more CPU per frame)")
for (mode, step) in [("pre+skip", 0.5), ("pre+skip step1", 1.0)]:
    for op in (0.05, 1.0):
        a, b = ours.get((mode, op)), vtk.get((step, op))
        if a and b:
            print(f"step {step} max_opacity {op}: volpaint {a[0]:.2f} fps, CPU {a[1]:.2f} s/frame; "
                  f"VTK {b[0]:.2f} fps, CPU {b[1]:.2f} s/frame; fps ratio {a[0] / b[0]:.2f}, "
                  f"speed ratio (CPU) {b[1] / a[1]:.2f}")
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
