#!/usr/bin/env bash
# POST ray casting, this build against a baseline build, side by side in one
# run (alternating, so machine noise hits both): 256³ phantom → 512²,
# translucent (max opacity 0.05) and opaque (1), ½ and 1 voxel, MLP 11-2-1
# and 11-8-1, certified brick skipping. Each binary is a `raycast` test
# binary (cargo test --release --test raycast --no-run); BASE defaults to
# the current one (then both columns measure the same build).
#
#   BASE=/tmp/raycast_old tools/bench_post.sh        # ROUNDS=2 FRAMES=3
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --release --test raycast --no-run 2>/dev/null
NEW=$(ls -t target/release/deps/raycast-* | grep -v '\.d$' | head -1)
BASE=${BASE:-$NEW}
ROUNDS=${ROUNDS:-2}
FRAMES=${FRAMES:-3}
echo "== load before: $(cut -d' ' -f1-3 /proc/loadavg); base $BASE, new $NEW"
run() {
    VOLPAINT_BENCH_OPACITIES=0.05,1 VOLPAINT_BENCH_NETS=11-2-1,11-8-1 \
        VOLPAINT_BENCH_MODES="post+skip,post+skip step1" VOLPAINT_BENCH_FRAMES=$FRAMES \
        LP_NUM_THREADS=${LP_NUM_THREADS:-2} "$1" bench_render --ignored --nocapture 2>&1 |
        grep "^bench_render 256" | sed "s/^/$2 /"
}
for r in $(seq "$ROUNDS"); do
    run "$BASE" base
    run "$NEW" new
done | tee target/bench_post.log
echo "== load after: $(cut -d' ' -f1-3 /proc/loadavg)"
python3 - target/bench_post.log <<'PY'
import re, sys, collections
best = collections.defaultdict(lambda: float("inf"))
for line in open(sys.argv[1]):
    m = re.match(r"(base|new) bench_render \S+ → 512² (.+?) max_opacity ([\d.]+): ([\d.]+) s/frame", line)
    if m:
        key = (m.group(2), m.group(3))
        best[(m.group(1),) + key] = min(best[(m.group(1),) + key], float(m.group(4)))
print("== best wall s/frame over the rounds; fps; speed-up new vs base")
for (who, mode, op) in sorted(k for k in best if k[0] == "new"):
    b, n = best[("base", mode, op)], best[("new", mode, op)]
    print(f"{mode:28s} max_opacity {op:4s}: base {1/b:5.2f} fps, new {1/n:5.2f} fps, {b/n:4.2f}x")
PY
