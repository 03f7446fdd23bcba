#!/usr/bin/env python3
"""Time OpenCV and Pillow on the image satd's preprocessing bench uses, for the speed comparison.

Run right after `cargo bench --bench preprocess` (which writes target/bench_preprocess_512.f32, a
512x512 float32 image with 8-bit values, and target/bench_preprocess_1960x920.f32, one raw-size
frame with 16-bit values), on the same machine and core count:
    .venv/bin/python scripts/bench_preprocess_peers.py
OpenCV gets as many threads as satd's rayon pool: RAYON_NUM_THREADS, else every core.
Needs numpy, opencv-python-headless, pillow (the fixture venv); satd itself never needs Python.
"""
import os
import sys
import time

import cv2
import numpy as np
from PIL import Image, ImageFilter

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
path = os.path.join(ROOT, "target", "bench_preprocess_512.f32")
if not os.path.exists(path):
    sys.exit(f"{path} missing: run `cargo bench --bench preprocess` first")
img32 = np.fromfile(path, dtype="<f4").reshape(512, 512)
raw_path = os.path.join(ROOT, "target", "bench_preprocess_1960x920.f32")
raw32 = np.fromfile(raw_path, dtype="<f4").reshape(920, 1960) if os.path.exists(raw_path) else None
img8 = np.clip(np.rint(img32), 0, 255).astype(np.uint8)
pil = Image.fromarray(img8, mode="L")
threads = int(os.environ.get("RAYON_NUM_THREADS", os.cpu_count() or 1))
cv2.setNumThreads(threads)
print(f"peers on 512x512, OpenCV {cv2.__version__} with {cv2.getNumThreads()} threads")


def bench(label, reps, fn):
    """The fastest of `reps` runs after a warm-up, as satd's bench reports."""
    fn()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    print(f"{label:<48} {best * 1e3:9.2f} ms")


bench("OpenCV fastNlMeansDenoising h=3,7,21 uint8", 3,
      lambda: cv2.fastNlMeansDenoising(img8, None, h=3, templateWindowSize=7, searchWindowSize=21))
for sigma in (1.5, 2.0):
    bench(f"OpenCV GaussianBlur sigma={sigma:g} float32", 20, lambda: cv2.GaussianBlur(img32, (0, 0), sigma))
    bench(f"OpenCV GaussianBlur sigma={sigma:g} uint8", 20, lambda: cv2.GaussianBlur(img8, (0, 0), sigma))
    if raw32 is not None:
        bench(f"OpenCV GaussianBlur sigma={sigma:g} float32 1960x920", 10,
              lambda: cv2.GaussianBlur(raw32, (0, 0), sigma))
bench("OpenCV medianBlur 3 float32", 20, lambda: cv2.medianBlur(img32, 3))
bench("OpenCV medianBlur 3 uint8", 20, lambda: cv2.medianBlur(img8, 3))
bench("OpenCV medianBlur 5 uint8", 20, lambda: cv2.medianBlur(img8, 5))
bench("OpenCV medianBlur 5 float32", 20, lambda: cv2.medianBlur(img32, 5))
bench("OpenCV dilate 3x3 (max filter) float32", 20, lambda: cv2.dilate(img32, np.ones((3, 3), np.uint8)))
bench("Pillow GaussianBlur(2)", 20, lambda: pil.filter(ImageFilter.GaussianBlur(2)))
bench("Pillow MedianFilter(3)", 20, lambda: pil.filter(ImageFilter.MedianFilter(3)))
