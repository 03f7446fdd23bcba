#!/usr/bin/env bash
# Device check of the GPU backend (issue 6), for a machine with a real GPU; one run fits in
# 5 minutes on a 16-core host. It builds, runs the GPU parity tests on the GPU, then trains the
# simulated reference pass with backend = "gpu" and, for the same-machine baseline, "cpu", and
# prints one table:
#   adapter | backend | steps | s/step | time to 30 dB | time to 35 dB | final val PSNR | held-out PSNR
# "time to N dB" is training wall time until the validation split of the training pixels first
# reaches N dB (the curve in report/curve.csv); the held-out PSNR (after the pose fit, vs the
# noisy frames) is the run's final metrics.json figure.
#
# Usage: scripts/gpu-check.sh            (adapter: the first hardware GPU)
#        SATD_GPU_ADAPTER=H100 scripts/gpu-check.sh
#        SATD_GPU_ADAPTER=llvmpipe SATD_CHECK_STEPS=100 scripts/gpu-check.sh   (a dry run on lavapipe)
# Writes under ${OUT:-a temporary folder}: the pass, both model folders, logs and table.md.
set -uo pipefail
cd "$(dirname "$0")/.."
adapter="${SATD_GPU_ADAPTER:-}"
steps=()
[ -n "${SATD_CHECK_STEPS:-}" ] && steps=(--set "train.max_steps=$SATD_CHECK_STEPS")
out="${OUT:-$(mktemp -d)}"
mkdir -p "$out"
t0=$(date +%s)
say() { echo "[gpu-check $(( $(date +%s) - t0 )) s] $*"; }

command -v nvidia-smi >/dev/null && nvidia-smi -L
ls /usr/share/vulkan/icd.d/ /etc/vulkan/icd.d/ 2>/dev/null | tr '\n' ' '; echo
if ! ldconfig -p 2>/dev/null | grep -q libvulkan.so.1 && command -v apt-get >/dev/null; then
  say "installing the Vulkan loader"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libvulkan1 mesa-vulkan-drivers) >/dev/null 2>&1 \
    || say "could not install libvulkan1"
fi

# Mesa's device-select Vulkan layer probes for a Wayland display and prints
# "XDG_RUNTIME_DIR is invalid" on headless machines; it picks nothing we use.
export NODEVICE_SELECT=1
say "building (release)"
jobs=$(nproc)
# A clean build takes ~2–3 min on 16 cores (SQLite, naga, wgpu-core, cfitsio dominate).
timeout "${SATD_CHECK_BUILD_S:-240}" cargo build --release --bin satd --test gpu_parity -j "$jobs" 2>&1 | tail -3 \
  || { say "build failed or timed out"; exit 1; }

# Parity on the GPU itself (the tests default to lavapipe; point them at the hardware).
say "parity tests"
SATD_TEST_ADAPTER="${adapter:-NVIDIA}" timeout 90 cargo test --release --test gpu_parity -- --nocapture \
  > "$out/parity.log" 2>&1
parity_rc=$?
grep -E "\]:|SKIPPED|test result" "$out/parity.log"

say "simulating the reference pass"
timeout 30 target/release/satd simulate --preset reference --out "$out/pass" >/dev/null 2>&1 || { say "simulate failed"; exit 1; }

train() { # backend, extra --set
  local backend=$1; shift
  local t=$(date +%s%N)
  # `satd train` logs at warn; info brings the "training backend" line naming the adapter.
  RUST_LOG=info timeout 120 target/release/satd train "$out"/pass/frame_*.fits --out "$out/model-$backend" \
    --set "train.backend=\"$backend\"" --set 'log.format="json"' "$@" > "$out/train-$backend.log" 2>&1
  local rc=$?
  echo "$rc" > "$out/train-$backend.rc"
  say "train backend=$backend rc=$rc in $(( ($(date +%s%N) - t) / 1000000 )) ms"
}
if [ -n "$adapter" ]; then train gpu --set "train.adapter=\"$adapter\"" "${steps[@]}"; else train gpu "${steps[@]}"; fi
train cpu "${steps[@]}"

row() { # backend
  local dir="$out/model-$1"
  local csv="$dir/report/curve.csv"
  [ -f "$csv" ] || { echo "| - | $1 | failed (see $out/train-$1.log) | | | | | |"; return; }
  local name
  name=$(grep '"message":"training backend"' "$out/train-$1.log" | grep -o '"adapter":"[^"]*"' | head -1 | cut -d'"' -f4)
  [ -n "$name" ] || name=$([ "$1" = cpu ] && echo "cpu ($(nproc) threads)" || echo "?")
  local heldout
  heldout=$(grep -o '"mean_heldout_psnr": *[0-9.]*' "$dir/report/metrics.json" 2>/dev/null | head -1 | cut -d: -f2 | tr -d ' ')
  awk -F, -v name="$name" -v be="$1" -v ho="${heldout:-?}" '
    NR > 1 { last_step = $1; last_wall = $2
             if ($4 != "") { val = $4; if (t30 == "" && $4 >= 30) t30 = $2; if (t35 == "" && $4 >= 35) t35 = $2 } }
    END { printf "| %s | %s | %d | %.4f | %s | %s | %.2f dB | %.2f dB |\n", name, be, last_step, last_wall / last_step,
                 (t30 == "" ? "not reached" : t30 " s"), (t35 == "" ? "not reached" : t35 " s"), val, ho }' "$csv"
}
{
  echo "| adapter | backend | steps | s/step | time to 30 dB (val) | time to 35 dB (val) | final val PSNR | held-out PSNR |"
  echo "|---|---|---:|---:|---:|---:|---:|---:|"
  row gpu
  row cpu
} | tee "$out/table.md"
say "parity tests rc=$parity_rc; everything is under $out"
