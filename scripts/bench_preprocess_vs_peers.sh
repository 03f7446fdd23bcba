#!/usr/bin/env bash
# satd's filters against OpenCV on the same images (512×512, and one 1960×920 raw frame for the
# Gaussian), interleaved so both see the same load: `rounds` alternations of satd's single-step
# bench and scripts/bench_preprocess_peers.py, the fastest time of each step over all rounds, and
# the ratio satd / OpenCV (targets: denoise ≤ 2×, Gaussian and median ≤ 1.5×). Both use
# RAYON_NUM_THREADS threads (default: every core); OpenCV's side is float32 like satd's, except
# NLM, which OpenCV runs on uint8 only. Needs the fixture venv (.venv with numpy, opencv, pillow;
# PYTHON overrides the interpreter); satd itself never needs Python.
# Usage: [RAYON_NUM_THREADS=n] scripts/bench_preprocess_vs_peers.sh [rounds]   (about 1 minute on 2 cores for 3)
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
py=${PYTHON:-.venv/bin/python}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
cargo bench --bench preprocess --no-run >/dev/null 2>&1
for r in $(seq "$rounds"); do
  cargo bench --bench preprocess -- --steps-only 2>/dev/null | grep ' ms$' >>"$out/satd.txt"
  "$py" scripts/bench_preprocess_peers.py | grep -E ' ms$|threads$' >>"$out/peers.txt"
done
"$py" - "$out/satd.txt" "$out/peers.txt" <<'PY'
import re, sys
def best(path):
    t = {}
    for line in open(path):
        m = re.match(r"(.*?)\s+([0-9.]+) ms$", line.rstrip())
        if m:
            t[m.group(1).strip()] = min(t.get(m.group(1).strip(), float("inf")), float(m.group(2)))
    return t
s, p = best(sys.argv[1]), best(sys.argv[2])
pairs = [
    ("denoise (NLM h=3, 7, 21)", "denoise (NLM h=3, 7, 21) 512², 8-bit values", "OpenCV fastNlMeansDenoising h=3,7,21 uint8", 2.0),
    ("Gaussian σ=1.5", "gaussian_blur σ=1.5 512²", "OpenCV GaussianBlur sigma=1.5 float32", 1.5),
    ("Gaussian σ=2", "gaussian_blur σ=2 512²", "OpenCV GaussianBlur sigma=2 float32", 1.5),
    ("Gaussian σ=1.5, 1960×920", "gaussian_blur σ=1.5 1960×920", "OpenCV GaussianBlur sigma=1.5 float32 1960x920", 1.5),
    ("Gaussian σ=2, 1960×920", "gaussian_blur σ=2 1960×920", "OpenCV GaussianBlur sigma=2 float32 1960x920", 1.5),
    ("Gaussian σ=2, box (Pillow's)", "gaussian_blur box σ=2 512²", "OpenCV GaussianBlur sigma=2 float32", None),
    ("median 3×3", "median_filter 3 512²", "OpenCV medianBlur 3 float32", 1.5),
    ("median 5×5", "median_filter 5 512²", "OpenCV medianBlur 5 float32", 1.5),
    ("max 3×3", "max_filter 3 512²", "OpenCV dilate 3x3 (max filter) float32", None),
]
threads = re.search(r"(\d+) threads", open(sys.argv[2]).read() or "")
print(f"{threads.group(1) if threads else '?'} threads each")
print("| step, 512² unless stated | satd ms | OpenCV ms | satd / OpenCV | target |")
print("|---|---:|---:|---:|---|")
for name, sk, pk, target in pairs:
    if sk in s and pk in p:
        ratio = s[sk] / p[pk]
        verdict = "-" if target is None else ("≤ %.1f× met" % target if ratio <= target else "≤ %.1f× NOT met" % target)
        print(f"| {name} | {s[sk]:.2f} | {p[pk]:.2f} | {ratio:.2f}× | {verdict} |")
PY
