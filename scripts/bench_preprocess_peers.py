#!/usr/bin/env python3
"""Time OpenCV and Pillow on the image satd's preprocessing bench uses, for the speed comparison.

Run right after `cargo bench --bench preprocess` (which writes target/bench_preprocess_512.f32, a
512x512 float32 image with 8-bit values), on the same machine and core count:
    .venv/bin/python scripts/bench_preprocess_peers.py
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
bench("OpenCV GaussianBlur sigma=2 float32", 20, lambda: cv2.GaussianBlur(img32, (0, 0), 2.0))
bench("OpenCV GaussianBlur sigma=2 uint8", 20, lambda: cv2.GaussianBlur(img8, (0, 0), 2.0))
bench("OpenCV medianBlur 3 float32", 20, lambda: cv2.medianBlur(img32, 3))
bench("OpenCV medianBlur 3 uint8", 20, lambda: cv2.medianBlur(img8, 3))
bench("OpenCV medianBlur 5 uint8", 20, lambda: cv2.medianBlur(img8, 5))
bench("OpenCV medianBlur 5 float32", 20, lambda: cv2.medianBlur(img32, 5))
bench("OpenCV dilate 3x3 (max filter) float32", 20, lambda: cv2.dilate(img32, np.ones((3, 3), np.uint8)))
bench("Pillow GaussianBlur(2)", 20, lambda: pil.filter(ImageFilter.GaussianBlur(2)))
bench("Pillow MedianFilter(3)", 20, lambda: pil.filter(ImageFilter.MedianFilter(3)))
