#!/usr/bin/env bash
# Viewer frame times and stroke latencies on the phantom, in a real window
# (Xvfb unless DISPLAY is set), lavapipe unless VOLPAINT_REAL_GPU is set.
# Usage: tools/bench_viewer.sh [size ...]   (default: 128 256)
#        tools/bench_viewer.sh --orbit VOLUME  (orbit while painted and trained,
#        compare off and on: interactive 3-D fps, refine time, levels)
#        tools/bench_viewer.sh --strokes VOLUME  (--live, PRE: a stroke every
#        1.5 s while the trainer runs; stroke -> updated 3-D view per stroke)
# Writes target/bench-viewer/<size>-{idle,paint,train}.json and prints two tables
# (frame times and latencies; the parts of the UI frame). VOLPAINT_BIN picks the
# binary (e.g. an older build, for before/after runs side by side).
set -euo pipefail
cd "$(dirname "$0")/.."
orbit_volume=
strokes_volume=
if [[ ${1:-} == --orbit ]]; then
  orbit_volume=${2:?usage: tools/bench_viewer.sh --orbit VOLUME}
  shift 2
elif [[ ${1:-} == --strokes ]]; then
  strokes_volume=${2:?usage: tools/bench_viewer.sh --strokes VOLUME}
  shift 2
fi
sizes=("${@:-128 256}")
[[ $# -eq 0 ]] && sizes=(128 256)
bin=${VOLPAINT_BIN:-target/release/volpaint}
[[ -x $bin ]] || cargo build --release --bin volpaint
out=target/bench-viewer
mkdir -p "$out"
if [[ -z ${VOLPAINT_REAL_GPU:-} ]]; then
  export VK_DRIVER_FILES=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
fi
xvfb_pid=
if [[ -z ${DISPLAY:-} ]]; then
  export DISPLAY=:$((200 + $$ % 300))
  Xvfb "$DISPLAY" -screen 0 1600x1000x24 -nolisten tcp >/dev/null 2>&1 &
  xvfb_pid=$!
  trap 'kill $xvfb_pid 2>/dev/null || true' EXIT
  sleep 1
fi
export VOLPAINT_RECOVERY_DIR=$out/recovery

# Strokes in voxel coordinates of the Z slice through the centre, scaled to
# the phantom size: "in" inside the brain, "out" outside the head.
script() { # size kind
  local s=$1 kind=$2 c=$(( $1 / 2 )) q=$(( $1 / 8 )) e=$(( $1 / 16 ))
  local steps="{\"action\":\"set_slice\",\"axis\":\"z\",\"slice\":$c}"
  if [[ $kind == idle ]]; then
    # Baseline: the same window with nothing to train or render.
    echo "[$steps,{\"action\":\"wait\",\"ms\":3000}]"
    return
  fi
  steps+=",{\"action\":\"set_view_mode\",\"mode\":\"overlay\"}"
  steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$e,$e],[$((s - e)),$e]],\"tool\":\"out\",\"radius_mm\":2}"
  steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((c - q)),$c],[$((c + q)),$c]],\"tool\":\"in\",\"radius_mm\":2}"
  if [[ $kind == paint ]]; then
    # A stroke every ~150 ms while the trainer refines the network.
    for i in $(seq 1 12); do
      local y=$(( c - q + (i * 2 * q) / 12 ))
      local tool=in; (( i % 3 == 0 )) && tool=out && y=$(( s - e - i % 4 ))
      local x0=$(( c - q )); local x1=$(( c + q ))
      [[ $tool == out ]] && x0=$e && x1=$(( s - e ))
      steps+=",{\"action\":\"wait\",\"ms\":150}"
      steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$x0,$y],[$x1,$y]],\"tool\":\"$tool\",\"radius_mm\":2}"
    done
    steps+=",{\"action\":\"wait\",\"ms\":1000}"
  else
    steps+=",{\"action\":\"wait\",\"ms\":4000}"
  fi
  echo "[$steps]"
}

# Strokes: two strokes, 3 s, then eight more 1.5 s apart (in on the brain,
# every third out at the left edge) on the mid axial slice, while --live
# training runs; prints each stroke's latency to the updated 3-D view (the
# first includes building pipelines) and the median of the others.
if [[ -n $strokes_volume ]]; then
  dims=$("$bin" info "$strokes_volume" 2>/dev/null | grep -oE '[0-9]+ ?[x×] ?[0-9]+ ?[x×] ?[0-9]+' | head -1 | tr -c '0-9\n' ' ')
  read -r nx ny nz <<<"$dims"
  steps="{\"action\":\"set_slice\",\"axis\":\"z\",\"slice\":$(( nz / 2 ))}"
  steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$(( nx / 16 )),$(( ny / 16 ))],[$(( nx - nx / 16 )),$(( ny / 16 ))]],\"tool\":\"out\",\"radius_mm\":3}"
  steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$(( nx * 3 / 8 )),$(( ny / 2 ))],[$(( nx * 5 / 8 )),$(( ny / 2 ))]],\"tool\":\"in\",\"radius_mm\":3}"
  steps+=",{\"action\":\"wait\",\"ms\":3000}"
  for i in 0 1 2 3 4 5 6 7; do
    if (( i % 3 )); then
      y=$(( ny / 3 + i * ny / 24 ))
      pts="[[$(( nx * 3 / 8 )),$y],[$(( nx * 5 / 8 )),$y]]"; tool=in
    else
      pts="[[$(( nx / 16 )),$(( ny / 8 + i * 5 ))],[$(( nx / 16 )),$(( ny - ny / 8 - i * 5 ))]]"; tool=out
    fi
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":$pts,\"tool\":\"$tool\",\"radius_mm\":2}"
    steps+=",{\"action\":\"wait\",\"ms\":1500}"
  done
  echo "[$steps]" > "$out/strokes-steps.json"
  "$bin" view "$strokes_volume" --live --script "$out/strokes-steps.json" \
    --screenshot "$out/strokes.png" --report "$out/strokes.json" 2>/dev/null
  jq -r '[.ui.stroke_latencies[].to_3d_ms // empty | floor] as $l
    | ($l[1:] | sort) as $s
    | "stroke_to_3d_ms \($l | map(tostring) | join(" ")); median after the first \($s[($s | length) / 2 | floor])"' \
    "$out/strokes.json"
  exit 0
fi

# Orbit: paint strokes in (brain) and out (background, scalp) on the mid axial slice (positions as
# fractions of the grid), train, then drag 120° in azimuth over 3 s and wait
# for the refined frame; once with compare off, once on.
if [[ -n $orbit_volume ]]; then
  dims=$("$bin" info "$orbit_volume" 2>/dev/null | grep -oE '[0-9]+ ?[x×] ?[0-9]+ ?[x×] ?[0-9]+' | head -1 | tr -c '0-9\n' ' ')
  read -r nx ny nz <<<"$dims"
  c=$(( nz / 2 ))
  # complete_fps counts only frames with both halves of a compare (POST is
  # left out while its first pipeline builds in the background); drag 2 is
  # what every drag after a session's first gets.
  printf '%-8s %5s %9s %12s %10s %11s %9s  %s\n' compare drag drag_fps complete_fps drag_frames refine_ms frame_ms levels
  for compare in false true; do
    steps="{\"action\":\"set_slice\",\"axis\":\"z\",\"slice\":$c}"
    steps+=",{\"action\":\"set_compare\",\"compare\":$compare}"
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((nx / 16)),$((ny / 16))],[$((nx - nx / 16)),$((ny / 16))]],\"tool\":\"out\",\"radius_mm\":3}"
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((nx / 16)),$((ny / 8))],[$((nx / 16)),$((ny - ny / 8))]],\"tool\":\"out\",\"radius_mm\":3}"
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((nx * 2 / 5)),$((ny * 2 / 25))],[$((nx * 3 / 5)),$((ny * 2 / 25))]],\"tool\":\"out\",\"radius_mm\":2}"
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((nx * 3 / 8)),$((ny / 2))],[$((nx * 5 / 8)),$((ny / 2))]],\"tool\":\"in\",\"radius_mm\":3}"
    steps+=",{\"action\":\"paint\",\"axis\":\"z\",\"points\":[[$((nx * 3 / 10)),$((ny / 3))],[$((nx * 3 / 10)),$((ny * 2 / 3))]],\"tool\":\"in\",\"radius_mm\":3}"
    steps+=",{\"action\":\"train\",\"ms\":1500},{\"action\":\"wait\",\"ms\":4000}"
    steps+=",{\"action\":\"orbit\",\"d_azimuth_deg\":120,\"d_elevation_deg\":10,\"over_ms\":3000}"
    steps+=",{\"action\":\"wait\",\"ms\":3000}"
    # A second drag: what every drag after the first of a session gets.
    steps+=",{\"action\":\"orbit\",\"d_azimuth_deg\":-120,\"d_elevation_deg\":-10,\"over_ms\":3000}"
    steps+=",{\"action\":\"wait\",\"ms\":3000}"
    echo "[$steps]" > "$out/orbit-$compare-steps.json"
    "$bin" view "$orbit_volume" --live --script "$out/orbit-$compare-steps.json" \
      --screenshot "$out/orbit-$compare.png" --report "$out/orbit-$compare.json" 2>/dev/null
    jq -r --arg c "$compare" '
      . as $r | .ui.view3d.drags | to_entries[] |
      [$c, (.key + 1), (.value.interactive_fps * 10 | floor / 10),
       (.value.complete_fps * 10 | floor / 10), .value.frames,
       (.value.refine_ms // "-" | if type == "number" then floor else . end),
       ($r.frame_ms_mean | floor), ($r.ui.view3d.levels | tostring)] | @tsv' "$out/orbit-$compare.json"
  done
  exit 0
fi

printf '%-6s %-6s %8s %8s %8s %8s %10s %12s %12s %10s %10s\n' size phase frames mean_ms p95_ms max_ms 3d_frames stroke_slice trained_slc stroke_3d 3d_frame_ms
for s in "${sizes[@]}"; do
  for kind in idle paint train; do
    script "$s" "$kind" > "$out/$s-$kind-steps.json"
    "$bin" view --live --size "$s" --script "$out/$s-$kind-steps.json" \
      --screenshot "$out/$s-$kind.png" --report "$out/$s-$kind.json" 2>/dev/null
    jq -r --arg s "$s" --arg k "$kind" '
      def med: if length == 0 then null else sort | .[(length / 2 | floor)] end;
      [$s, $k, .frames, (.frame_ms_mean | floor), (.frame_ms_p95 | floor), (.frame_ms_max | floor),
       .ui.frames_3d,
       ([.ui.stroke_latencies[].to_slice_ms // empty] | med | if . then floor else "-" end),
       ([.ui.stroke_latencies[].to_trained_slice_ms // empty] | med | if . then floor else "-" end),
       ([.ui.stroke_latencies[].to_3d_ms // empty] | med | if . then floor else "-" end),
       (.ui.render_ms // "-" | if type == "number" then floor else . end)]
      | @tsv' "$out/$s-$kind.json"
  done
done

# Where the UI thread's frame went (report's frame_parts_ms, means per frame).
echo
printf '%-6s %-6s %8s %7s %7s %7s %8s %8s %7s %8s %9s %9s\n' size phase frame_ms ui_ms tess_ms upl_ms uploads upl_KiB wait_ms present rebuilds rebuild_ms
for s in "${sizes[@]}"; do
  for kind in idle paint train; do
    jq -r --arg s "$s" --arg k "$kind" '
      def r: (. // 0) * 10 | floor / 10;
      [$s, $k, (.frame_ms_mean | r), (.frame_parts_ms | .ui_ms, .tessellate_ms, .upload_ms, .uploads | r),
       (.frame_parts_ms.upload_kib // 0 | floor), (.frame_parts_ms | .wait_ms, .present_ms | r),
       .ui.slice_rebuilds, (.ui.slice_rebuild_ms // 0 | floor)] | @tsv' "$out/$s-$kind.json"
  done
done
