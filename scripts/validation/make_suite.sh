#!/usr/bin/env bash
# Render and assemble satd's independent validation suite (Mitsuba 3 renders + telescope sensor
# model), then check every pass.
#
# Usage:  scripts/validation/make_suite.sh [OUT]        (OUT defaults to /work/valdata)
#
#   OUT/renders/NAME/   render_pass.py output, reused when it exists (delete a folder, or set
#                       RERENDER=1, to render again); renders are single-threaded, one at a time
#   OUT/NAME/           the pass in b30's layout (drop/, heldout/, truth/, preview.png), rebuilt
#                       from the cached render every run (seconds)
#   OUT/suite.json      one record per pass from check_pass.py; OUT/suite.log (appended) the
#                       render times and the check report
#
# Environment: PY (default /work/venv/bin/python), SPP (default 512), RERENDER=1 to ignore the
# cache.  Deterministic: every pass has its own render seed and sensor seed.
set -euo pipefail

OUT=${1:-/work/valdata}
PY=${PY:-/work/venv/bin/python}
SPP=${SPP:-512}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# Dr.Jit needs Debian's libLLVM for the llvm_* variants (otherwise only scalar_rgb works).
export DRJIT_LIBLLVM_PATH=${DRJIT_LIBLLVM_PATH:-/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1}

mkdir -p "$OUT/renders"
LOG="$OUT/suite.log"
echo "=== make_suite.sh $OUT, $(date -u +%Y-%m-%dT%H:%M:%SZ), SPP=$SPP ===" >> "$LOG"
TOTAL_RENDER=0
PASSES=()

# pass NAME RENDER_SEED SENSOR_SEED OBJECT NORAD START [make_pass options] -- [render_pass options]
pass() {
    local name=$1 rseed=$2 sseed=$3 object=$4 norad=$5 start=$6
    shift 6
    local make_opts=()
    while [ "$1" != "--" ]; do make_opts+=("$1"); shift; done
    shift
    local rdir="$OUT/renders/$name"
    if [ -f "$rdir/cameras.json" ] && [ -f "$rdir/arrays.npz" ] && [ "${RERENDER:-0}" != 1 ]; then
        local took
        took=$("$PY" -c 'import json, sys; print(round(json.load(open(sys.argv[1]))["total_s"]))' "$rdir/timing.json")
        echo "[$name] render cached: $rdir (took ${took} s when made)" | tee -a "$LOG"
    else
        echo "[$name] rendering: $*" | tee -a "$LOG"
        local t0=$SECONDS
        "$PY" "$HERE/render_pass.py" --seed "$rseed" --spp "$SPP" --out "$rdir" "$@" | tail -n 1 | tee -a "$LOG"
        local dt=$((SECONDS - t0))
        TOTAL_RENDER=$((TOTAL_RENDER + dt))
        echo "[$name] render took ${dt} s" | tee -a "$LOG"
    fi
    "$PY" "$HERE/make_pass.py" --render "$rdir" --out "$OUT/$name" --seed "$sseed" \
        --object "$object" --norad "$norad" --start "$start" "${make_opts[@]}" | tee -a "$LOG"
    PASSES+=("$OUT/$name")
}

# Orthographic passes.  Sweeps and cross-track angles as b30/b60 (30 deg: -20..+10 along track at
# 20 deg cross track); the glint frame, sun side and phase vary so the passes are not copies.
pass bw30 301 3011 "VALSAT BW-1" 83001 2026-11-03T18:12:05.200 -- \
    --geometry boxwing --sweep 30 --centre -5 --cross 20 --glint-frame 22 --phase 60 --sun-side 1
pass bw60 302 3021 "VALSAT BW-2" 83002 2026-11-04T17:58:41.600 -- \
    --geometry boxwing --sweep 60 --centre 8 --cross 28 --glint-frame 18 --phase 64 --sun-side -1
pass bw90 303 3031 "VALSAT BW-3" 83003 2026-11-06T05:21:17.900 -- \
    --geometry boxwing --sweep 90 --centre 5 --cross 15 --glint-frame 15 --phase 65 --sun-side 1
pass cw30 304 3041 "VALSAT CW-1" 83011 2026-11-08T04:47:33.300 -- \
    --geometry cylwing --sweep 30 --centre -5 --cross 20 --glint-frame 23 --phase 55 --sun-side 1
pass cw60 305 3051 "VALSAT CW-2" 83012 2026-11-09T18:33:09.000 -- \
    --geometry cylwing --sweep 60 --centre 8 --cross 30 --glint-frame 21 --phase 66 --sun-side -1
pass fs30 306 3061 "VALSAT FS-1" 83021 2026-11-11T19:02:56.450 -- \
    --geometry flatsat --sweep 30 --centre -4 --cross 18 --glint-frame 21 --phase 58 --sun-side 1

# Pinhole passes (20 deg horizontal FOV across the 128-px render; the FITS FOV card gives the
# 256-px frame's).  Same pass geometry as fs30 / bw60 so the camera model is the only change.
pass fs30p 307 3071 "VALSAT FS-2" 83022 2026-11-12T19:10:12.800 -- \
    --geometry flatsat --camera pinhole --fov 20 --sweep 30 --centre -4 --cross 18 --glint-frame 21 --phase 58 --sun-side 1
pass bw60p 308 3081 "VALSAT BW-4" 83004 2026-11-14T05:40:48.150 -- \
    --geometry boxwing --camera pinhole --fov 20 --sweep 60 --centre 8 --cross 28 --glint-frame 18 --phase 64 --sun-side -1

# Dim pass: the peak is set so that the median fully covered bus pixel gets 5 e- above sky.
pass bw30dim 309 3091 "VALSAT BW-5" 83005 2026-11-16T18:25:30.700 --bus-e 5 -- \
    --geometry boxwing --sweep 30 --centre -6 --cross 22 --glint-frame 21 --phase 62 --sun-side -1

echo "total render time this run: ${TOTAL_RENDER} s" | tee -a "$LOG"
"$PY" "$HERE/check_pass.py" "${PASSES[@]}" --summary "$OUT/suite.json" | tee -a "$LOG"
