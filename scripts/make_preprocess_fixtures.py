#!/usr/bin/env python3
"""Generate the reference fixtures for satd's preprocessing and metrics tests, once.

Run from the repository root with the fixture venv (never needed to build or test satd):
    python3 -m venv .venv && .venv/bin/pip install numpy pillow opencv-python-headless scikit-image
    .venv/bin/python scripts/make_preprocess_fixtures.py

Writes small headerless little-endian files (u8 images 64x48 row-major, f32 and f64 images 64x48
unless their README row says otherwise) plus JSON with scalar values into tests/fixtures/preprocess/
and tests/fixtures/metrics/. The inputs are made here from fixed seeds, so rerunning reproduces the
committed files byte for byte (given the same library versions, which are recorded in versions.json).
"""
import json
import os

import cv2
import numpy as np
import PIL
import scipy
import skimage
from PIL import Image, ImageFilter
from skimage import exposure, metrics, util

W, H = 64, 48
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "tests", "fixtures")
PRE = os.path.join(ROOT, "preprocess")
MET = os.path.join(ROOT, "metrics")
os.makedirs(PRE, exist_ok=True)
os.makedirs(MET, exist_ok=True)

rng = np.random.default_rng(20260312)


def scene():
    """A satellite-like test card: dark sky gradient, a bright box, a panel, noise, a few hot pixels."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    img = 12 + 0.3 * x + 0.2 * y
    img += 140 * np.exp(-(((x - 30) / 7.0) ** 2 + ((y - 22) / 5.0) ** 2))
    img[18:27, 40:56] += 60  # solar panel with hard edges
    img += rng.normal(0, 4.0, size=img.shape)
    for (yy, xx) in [(5, 5), (40, 10), (30, 60), (0, 63), (47, 0)]:
        img[yy, xx] = 250
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def save_u8(dirname, name, arr):
    assert arr.dtype == np.uint8 and arr.shape == (H, W), (name, arr.dtype, arr.shape)
    arr.tofile(os.path.join(dirname, name + ".u8"))


def save_f32(dirname, name, arr, shape=(H, W)):
    assert arr.dtype == np.float32 and arr.shape == shape, (name, arr.dtype, arr.shape)
    arr.astype("<f4").tofile(os.path.join(dirname, name + ".f32"))


def save_f64(dirname, name, arr):
    np.asarray(arr, dtype="<f8").tofile(os.path.join(dirname, name + ".f64"))


src = scene()
save_u8(PRE, "input", src)
pil = Image.fromarray(src, mode="L")


def pil_out(f):
    return np.asarray(pil.filter(f), dtype=np.uint8)


# Pillow ImageFilter: rank filters, mode filter, box-approximated Gaussian, 3x3 kernels.
for size in (3, 5):
    save_u8(PRE, f"pil_median{size}", pil_out(ImageFilter.MedianFilter(size)))
    save_u8(PRE, f"pil_min{size}", pil_out(ImageFilter.MinFilter(size)))
    save_u8(PRE, f"pil_max{size}", pil_out(ImageFilter.MaxFilter(size)))
    save_u8(PRE, f"pil_mode{size}", pil_out(ImageFilter.ModeFilter(size)))
for r in (1.5, 2.0, 4.0):
    save_u8(PRE, f"pil_gauss{r:g}", pil_out(ImageFilter.GaussianBlur(r)))
save_u8(PRE, "pil_smooth", pil_out(ImageFilter.SMOOTH))
save_u8(PRE, "pil_sharpen", pil_out(ImageFilter.SHARPEN))
save_u8(PRE, "pil_edge_enhance", pil_out(ImageFilter.EDGE_ENHANCE))

# OpenCV non-local means with its defaults (h=3, template 7, search 21) and a stronger h.
save_u8(PRE, "cv_nlm_h3", cv2.fastNlMeansDenoising(src, None, h=3, templateWindowSize=7, searchWindowSize=21))
save_u8(PRE, "cv_nlm_h10", cv2.fastNlMeansDenoising(src, None, h=10, templateWindowSize=7, searchWindowSize=21))

# OpenCV GaussianBlur with sigma given and the kernel size left to it, the reference for satd's exact
# Gaussian: on uint8 (3-sigma kernel, taps rounded to 1/256, fixed-point sums), on the same image as
# float32 (4-sigma kernel, float sums), and on a float image with 16-bit-like data values (ADU).
# The ADU image has its own generator so the draws of the other fixtures stay as they were.
adu_rng = np.random.default_rng(20260313)
adu = (1000.0 + 60.0 * src.astype(np.float64) + adu_rng.normal(0, 3.0, size=src.shape)).astype(np.float32)
save_f32(PRE, "input_adu", adu)
for sigma in (1.0, 1.5, 2.0, 4.0):
    save_u8(PRE, f"cv_gauss{sigma:g}", cv2.GaussianBlur(src, (0, 0), sigma))
    save_f32(PRE, f"cv_gauss{sigma:g}_f32", cv2.GaussianBlur(src.astype(np.float32), (0, 0), sigma))
    save_f32(PRE, f"cv_gauss{sigma:g}_adu", cv2.GaussianBlur(adu, (0, 0), sigma))
# A 9x7 crop, narrower than the sigma-4 kernel's reach (16 px), so borders reflect more than once.
small = np.ascontiguousarray(adu[20:27, 30:39])
save_f32(PRE, "input_small", small, shape=(7, 9))
save_f32(PRE, "cv_gauss4_small", cv2.GaussianBlur(small, (0, 0), 4.0), shape=(7, 9))

# scikit-image exposure / util.
p2, p98 = np.percentile(src, (2, 98))
save_u8(PRE, "sk_contrast_stretch", exposure.rescale_intensity(src, in_range=(p2, p98)))
save_u8(PRE, "sk_adjust_log", exposure.adjust_log(src, gain=1))
save_u8(PRE, "sk_adjust_gamma0.5", exposure.adjust_gamma(src, gamma=0.5, gain=1))
save_u8(PRE, "sk_invert", util.invert(src))

# Immerkaer noise estimate on the NLM input, as a closed form computed in float64.
k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float64)
s = src.astype(np.float64)
conv = sum(k[dy, dx] * s[dy:H - 2 + dy, dx:W - 2 + dx] for dy in range(3) for dx in range(3))
sigma_immerkaer = np.sqrt(np.pi / 2) * np.abs(conv).sum() / (6.0 * (W - 2) * (H - 2))

with open(os.path.join(PRE, "values.json"), "w") as f:
    json.dump({"width": W, "height": H, "percentile_2": float(p2), "percentile_98": float(p98),
               "sigma_immerkaer": float(sigma_immerkaer)}, f, indent=1)

# Metrics: two float images, a mask, and scikit-image's PSNR / SSIM on them.
ref = src.astype(np.float64)
noisy = np.clip(ref + rng.normal(0, 8.0, size=ref.shape), 0, 255)
blurred = np.asarray(pil.filter(ImageFilter.GaussianBlur(1.5)), dtype=np.float64)
mask = np.zeros((H, W), dtype=bool)
mask[10:38, 16:58] = True
save_f64(MET, "ref", ref)
save_f64(MET, "noisy", noisy)
save_f64(MET, "blurred", blurred)
mask.astype(np.uint8).tofile(os.path.join(MET, "mask.u8"))

vals = {}
for name, img in (("noisy", noisy), ("blurred", blurred)):
    psnr = metrics.peak_signal_noise_ratio(ref, img, data_range=255.0)
    psnr_masked = 10 * np.log10(255.0 ** 2 / np.mean((ref[mask] - img[mask]) ** 2))
    ssim, smap = metrics.structural_similarity(ref, img, gaussian_weights=True, sigma=1.5,
                                              use_sample_covariance=False, data_range=255.0, full=True)
    vals[name] = {"psnr": float(psnr), "psnr_masked": float(psnr_masked), "ssim": float(ssim),
                  "ssim_masked": float(smap[mask].mean())}
    # Also at a different data range, so the constants C1/C2 are exercised.
    vals[name]["ssim_range100"] = float(metrics.structural_similarity(
        ref, img, gaussian_weights=True, sigma=1.5, use_sample_covariance=False, data_range=100.0))
with open(os.path.join(MET, "values.json"), "w") as f:
    json.dump({"width": W, "height": H, **vals}, f, indent=1)

with open(os.path.join(ROOT, "versions.json"), "w") as f:
    json.dump({"numpy": np.__version__, "pillow": PIL.__version__, "opencv": cv2.__version__,
               "scikit-image": skimage.__version__, "scipy": scipy.__version__}, f, indent=1)
print("fixtures written to", ROOT)
