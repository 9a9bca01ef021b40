#!/usr/bin/env bash
# The real-GPU check (issue 14): one command that writes DIR/report.json and
# DIR/report.md with the adapter, the GPU tests run on it with validation
# on, whole-volume classification times and PRE/POST frame times
# (`volpaint gpu-report`).
#
#   tools/gpu-check.sh --pack               # here: build, strip and bundle into .gpucheck/
#   tools/gpu-check.sh --out DIR [--quick] [--no-tests] [--lavapipe]
#
# --pack builds the release binary and the GPU test binaries, strips them
# and stores them xz-compressed in .gpucheck/ (ignored by git; well under
# the device tool's 64 MiB), with the Vulkan loader and the validation
# layer as Debian packages, so that a machine that reaches no package
# registry needs nothing but this repository and its driver. On such a
# machine (device tool: carry .gpucheck):
#
#   tools/gpu-check.sh --out $OUT/gpu
#
# Without a bundle the binaries come from target/ (built when missing).
# The loader is unpacked only when none is installed; the validation layer
# only when none is found, into /tmp. The NVIDIA ICD is used when present
# (VK_DRIVER_FILES wins if set); --lavapipe pins Mesa's CPU driver.
# --quick is the smoke run the test suite does (small volume, one frame
# size); --no-tests skips the GPU test binaries.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
BUNDLE=$ROOT/.gpucheck
TESTS=(gpu_context gpu_classify gpu_bricks gpu_bank raycast)
LOADER_DEBS=(libvulkan1)
LAYER_DEBS=(vulkan-validationlayers)

die() { echo "gpu-check: $*" >&2; exit 1; }

pack() {
    command -v xz >/dev/null || die "xz is needed to pack"
    cargo build --release --bin volpaint
    cargo test --release --no-run "${TESTS[@]/#/--test=}" 2>&1 | tail -n 3
    rm -rf "$BUNDLE"
    mkdir -p "$BUNDLE/bin" "$BUNDLE/debs"
    grep -qx '/.gpucheck/' .git/info/exclude 2>/dev/null || echo '/.gpucheck/' >> .git/info/exclude
    strip -o "$BUNDLE/bin/volpaint" target/release/volpaint
    for t in "${TESTS[@]}"; do
        local bin
        bin=$(ls -t target/release/deps/"$t"-* | grep -v '\.d$' | head -n 1)
        strip -o "$BUNDLE/bin/$t" "$bin"
    done
    xz -T0 -6 "$BUNDLE"/bin/*
    # The crate root baked into the test binaries (CARGO_MANIFEST_DIR):
    # fixtures are read from there, so the run links it to its checkout.
    echo "$ROOT" > "$BUNDLE/built_at"
    git rev-parse HEAD > "$BUNDLE/commit" 2>/dev/null || true
    (cd "$BUNDLE/debs" && apt-get download "${LOADER_DEBS[@]}" "${LAYER_DEBS[@]}" >/dev/null) ||
        die "apt-get download failed (the loader and layer packages)"
    du -sh "$BUNDLE"
    local bytes
    bytes=$(du -sb "$BUNDLE" | cut -f1)
    [ "$bytes" -lt $((60 << 20)) ] || die "bundle is $bytes bytes, over 60 MiB"
}

OUT="" QUICK=0 NO_TESTS=0 LAVAPIPE=0
while [ $# -gt 0 ]; do
    case "$1" in
        --pack) pack; exit 0 ;;
        --out) OUT=$2; shift ;;
        --quick) QUICK=1 ;;
        --no-tests) NO_TESTS=1 ;;
        --lavapipe) LAVAPIPE=1 ;;
        -h | --help) sed -n '2,26p' "$0"; exit 0 ;;
        *) die "unknown argument $1 (see --help)" ;;
    esac
    shift
done
[ -n "$OUT" ] || die "--out DIR is required (see --help)"
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
START=$(date +%s)

# Binaries: the bundle, else target/; VOLPAINT (the main binary) and
# VOLPAINT_TEST_BINS, when set, win over the bundle.
# Not under DIR: the device tool brings back only a few small files.
BIN=$(mktemp -d /tmp/volpaint-gpucheck.XXXXXX)
trap 'rm -rf "$BIN"' EXIT
if [ -z "${VOLPAINT:-}" ] && [ -f "$BUNDLE/bin/volpaint.xz" ]; then
    for f in "$BUNDLE"/bin/*.xz; do
        xz -dc "$f" > "$BIN/$(basename "$f" .xz)"
        chmod +x "$BIN/$(basename "$f" .xz)"
    done
    built_at=$(cat "$BUNDLE/built_at")
    if [ "$built_at" != "$ROOT" ] && [ ! -e "$built_at" ]; then
        mkdir -p "$(dirname "$built_at")"
        ln -s "$ROOT" "$built_at"
    fi
    # Tests spawn the CLI from the crate's target folder.
    if [ ! -x target/release/volpaint ]; then
        mkdir -p target/release
        cp "$BIN/volpaint" target/release/volpaint
    fi
else
    if [ -n "${VOLPAINT:-}" ]; then
        cp "$VOLPAINT" "$BIN/volpaint"
    else
        [ -x target/release/volpaint ] || cargo build --release --bin volpaint
        cp target/release/volpaint "$BIN/volpaint"
    fi
    if [ "$NO_TESTS" = 0 ]; then
        # VOLPAINT_TEST_BINS: a folder of built test binaries (the suite
        # passes its own, so nothing is built inside a test).
        deps=${VOLPAINT_TEST_BINS:-}
        if [ -z "$deps" ]; then
            cargo test --release --no-run "${TESTS[@]/#/--test=}" >/dev/null 2>&1 || die "cannot build the GPU tests"
            deps=target/release/deps
        fi
        for t in "${TESTS[@]}"; do
            bin=$(ls -t "$deps/$t"-* 2>/dev/null | grep -v '\.d$' | head -n 1 || true)
            [ -n "$bin" ] || die "no $t test binary in $deps"
            cp "$bin" "$BIN/$t"
        done
    fi
fi

# Vulkan loader, driver and validation layer.
if ! ldconfig -p | grep -q 'libvulkan\.so\.1'; then
    ls "$BUNDLE"/debs/libvulkan1_*.deb >/dev/null 2>&1 || die "no Vulkan loader installed and none bundled (run --pack where apt works)"
    for f in "$BUNDLE"/debs/libvulkan1_*.deb; do dpkg -x "$f" /; done
    ldconfig
fi
LAVAPIPE_ICD=/usr/share/vulkan/icd.d/lvp_icd.x86_64.json
NVIDIA_ICD=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ "$LAVAPIPE" = 1 ]; then
    export VK_DRIVER_FILES=$LAVAPIPE_ICD
elif [ -z "${VK_DRIVER_FILES:-}" ] && [ -f "$NVIDIA_ICD" ]; then
    export VK_DRIVER_FILES=$NVIDIA_ICD
fi
layer_found() {
    local extra=${VK_ADD_LAYER_PATH:-}
    for d in ${extra//:/ } /usr/share/vulkan/explicit_layer.d /etc/vulkan/explicit_layer.d; do
        [ -f "$d/VkLayer_khronos_validation.json" ] && return 0
    done
    return 1
}
if ! layer_found && ls "$BUNDLE"/debs/vulkan-validationlayers_*.deb >/dev/null 2>&1; then
    LAYER_ROOT=/tmp/volpaint-layer
    rm -rf "$LAYER_ROOT"
    for f in "$BUNDLE"/debs/vulkan-validationlayers_*.deb; do dpkg -x "$f" "$LAYER_ROOT"; done
    export VK_ADD_LAYER_PATH=$LAYER_ROOT/usr/share/vulkan/explicit_layer.d
    export LD_LIBRARY_PATH=$LAYER_ROOT/usr/lib/x86_64-linux-gnu${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
fi
layer_found || echo "gpu-check: warning: no validation layer; the GPU tests will fail their validation check" >&2
# Every command validates and fails on any message.
export VOLPAINT_VALIDATION=1
echo "gpu-check: driver ${VK_DRIVER_FILES:-<loader default>}, output $OUT"

# The GPU tests, pinned to the chosen driver (VOLPAINT_REAL_GPU keeps the
# harness from pinning lavapipe).
TESTS_JSON=$OUT/tests.json
echo "[" > "$TESTS_JSON"
first=1
if [ "$NO_TESTS" = 0 ]; then
    [ "$LAVAPIPE" = 1 ] || export VOLPAINT_REAL_GPU=1
    run_tests=("${TESTS[@]}")
    [ "$QUICK" = 1 ] && run_tests=(gpu_context)
    for t in "${run_tests[@]}"; do
        t0=$(date +%s)
        set +e
        (cd "$ROOT" && "$BIN/$t" --test-threads 2) > "$OUT/test-$t.log" 2>&1
        rc=$?
        set -e
        line=$(grep -E '^test result:' "$OUT/test-$t.log" | tail -n 1 || true)
        passed=$(echo "$line" | sed -n 's/.* \([0-9]*\) passed.*/\1/p')
        failed=$(echo "$line" | sed -n 's/.* \([0-9]*\) failed.*/\1/p')
        failures=$(grep -E '^test .* FAILED$' "$OUT/test-$t.log" | sed 's/^test \(.*\) \.\.\. FAILED$/"\1"/' | paste -sd, - || true)
        [ "$first" = 1 ] || echo "," >> "$TESTS_JSON"
        first=0
        printf '{"binary": "%s", "exit": %d, "passed": %s, "failed": %s, "seconds": %d, "failures": [%s]}' \
            "$t" "$rc" "${passed:-0}" "${failed:-0}" $(( $(date +%s) - t0 )) "$failures" >> "$TESTS_JSON"
        echo "gpu-check: $t: ${line:-no result (exit $rc)}"
    done
fi
echo "]" >> "$TESTS_JSON"

# Timings.
report_args=(--out "$OUT")
[ "$QUICK" = 1 ] && report_args+=(--quick)
"$BIN/volpaint" gpu-report "${report_args[@]}" > "$OUT/gpu-report.log" 2>&1 ||
    { tail -n 20 "$OUT/gpu-report.log" >&2; die "volpaint gpu-report failed (log: $OUT/gpu-report.log)"; }

# Merge: the tests and the run's context into the report.
python3 - "$OUT" "$(( $(date +%s) - START ))" "$(cat "$BUNDLE/commit" 2>/dev/null || git rev-parse HEAD 2>/dev/null || echo unknown)" <<'PY'
import json, os, sys, datetime
out, seconds, commit = sys.argv[1], int(sys.argv[2]), sys.argv[3]
report = json.load(open(os.path.join(out, "report.json")))
tests = json.load(open(os.path.join(out, "tests.json")))
report["tests"] = tests
report["check"] = {"seconds": seconds, "commit": commit,
                   "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
                   "driver_files": os.environ.get("VK_DRIVER_FILES", "")}
with open(os.path.join(out, "report.json.tmp"), "w") as f:
    json.dump(report, f, indent=2)
os.replace(os.path.join(out, "report.json.tmp"), os.path.join(out, "report.json"))
md = open(os.path.join(out, "report.md")).read()
md += "\n## GPU tests (validation on)\n\n| binary | passed | failed | s | failures |\n|---|---|---|---|---|\n"
for t in tests:
    md += f"| {t['binary']} | {t['passed']} | {t['failed']} | {t['seconds']} | {', '.join(t['failures'])} |\n"
if not tests:
    md += "| (not run) | | | | |\n"
md += f"\nCommit {commit}, {report['check']['date_utc']} UTC, {seconds} s end to end.\n"
with open(os.path.join(out, "report.md.tmp"), "w") as f:
    f.write(md)
os.replace(os.path.join(out, "report.md.tmp"), os.path.join(out, "report.md"))
failed = sum(t["failed"] for t in tests) + sum(1 for t in tests if t["exit"] != 0 and t["failed"] == 0)
print(f"gpu-check: {len(tests)} test binaries, {failed} with failures; report in {out}")
sys.exit(1 if failed else 0)
PY
