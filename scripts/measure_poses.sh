#!/usr/bin/env bash
# Pose accuracy on the simulator: reference (pose-free, true start, fixed), overhead (ephemeris,
# fixed, pose-free) and wide (pose-free from identity, sequential registration, the searched flyby
# start with and without it), with one binary on fresh simulations; prints a markdown table.
# Usage: cargo build --release && scripts/measure_poses.sh   (about 12 minutes on 2 cores)
set -u
B=${B:-$(cd "$(dirname "$0")/.." && pwd)/target/release/satd}
W=${W:-/tmp/satd-poses}; rm -rf $W; mkdir -p $W; cd $W
export NODEVICE_SELECT=1
$B simulate --preset reference --out ref >/dev/null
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
row reference ref
row reference_search30 ref --set 'train.sweep_search_deg=[30.0]'
row reference_flyby_search15_30_60 ref --set 'train.pose_init="flyby"' --set 'train.sweep_search_deg=[15.0, 30.0, 60.0]'
row reference_true_start ref --cameras ref/truth/truth.json
row reference_true_fixed ref --cameras ref/truth/truth.json --set 'train.poses="fixed"'
row overhead_ephemeris ovh
row overhead_ephemeris_fixed ovh --set 'train.poses="fixed"'
row overhead_pose_free ovh --set 'ephemeris.start="off"'
row wide wide
row wide_sequential wide --set 'train.registration="sequential"'
row wide_flyby_search90 wide --set 'train.pose_init="flyby"' --set 'train.sweep_search_deg=[90.0]'
row wide_flyby_search90_sequential wide --set 'train.pose_init="flyby"' --set 'train.sweep_search_deg=[90.0]' \
  --set 'train.registration="sequential"'
row wide_flyby_search60_120 wide --set 'train.pose_init="flyby"' --set 'train.sweep_search_deg=[60.0, 120.0]'
