#!/usr/bin/env bash
# Pose accuracy on the simulator: reference (default pose-free flyby search on three seeds, the
# sweep start without a search, true start, fixed), overhead (ephemeris, fixed, pose-free) and
# wide (default, the search over its own 90°, no search), with one binary on fresh simulations;
# prints a markdown table.
# Usage: cargo build --release && scripts/measure_poses.sh   (about 10 minutes on 2 cores)
set -u
B=${B:-$(cd "$(dirname "$0")/.." && pwd)/target/release/satd}
W=${W:-/tmp/satd-poses}; rm -rf $W; mkdir -p $W; cd $W
export NODEVICE_SELECT=1
$B simulate --preset reference --out ref >/dev/null
$B simulate --preset reference --seed 2 --out ref2 >/dev/null
$B simulate --preset reference --seed 3 --out ref3 >/dev/null
$B simulate --preset overhead --out ovh >/dev/null
$B simulate --preset wide --out wide >/dev/null
row() { # name, pass dir, then extra args placed after `train FRAMES --out DIR`
  local name=$1 pass=$2; shift 2
  local t0=$(date +%s.%N)
  $B train $pass/frame_*.fits --out $W/m_$name "$@" > $W/$name.log 2>&1
  local t1=$(date +%s.%N)
  python3 - "$W/m_$name/report/metrics.json" "$name" "$t0" "$t1" <<'PY'
import json,sys
m=json.load(open(sys.argv[1]))
f=lambda v,fmt: (fmt%v) if v is not None else '-'
whole=float(sys.argv[4])-float(sys.argv[3])
d=m['depth_error_rel']
print('| %s | %s | %s | %s | %s | %s | %s s | %.1f s | %s |'%(sys.argv[2], f(m['mean_heldout_psnr_vs_truth'],'%.2f'), f(m['mean_heldout_ssim_vs_truth'],'%.4f'), f(m['mean_heldout_psnr'],'%.2f'),
  f(m['rotation_error_deg'],'%.3f°'), f(d*100 if d is not None else None,'%.2f %%'), f(m['train_wall_s'],'%.1f'), whole, m['pose_source']))
PY
}
echo "| run | PSNR vs truth | SSIM vs truth | PSNR vs frame | rotation err | depth err | train | whole | pose start |"
echo "|---|---:|---:|---:|---:|---:|---:|---:|---|"
NOSEARCH=(--set 'train.pose_init="sweep"' --set 'train.sweep_search_deg=[]')
row reference ref
row reference_seed2 ref2
row reference_seed3 ref3
row reference_sweep_start_no_search ref "${NOSEARCH[@]}"
row reference_true_start ref --cameras ref/truth/truth.json
row reference_true_fixed ref --cameras ref/truth/truth.json --set 'train.poses="fixed"'
row overhead_ephemeris ovh
row overhead_ephemeris_fixed ovh --set 'train.poses="fixed"'
row overhead_pose_free ovh --set 'ephemeris.start="off"'
row wide wide
row wide_search90 wide --set 'train.sweep_search_deg=[90.0]'
row wide_sweep_start_no_search wide "${NOSEARCH[@]}"
