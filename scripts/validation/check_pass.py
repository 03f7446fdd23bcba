#!/usr/bin/env python3
"""Check validation passes made by make_pass.py (or b30/b60) against the README's conventions.

What it checks, per pass folder
    - every frame of truth/meta.json is a FITS file in drop/ or heldout/noisy (28 + 4, held out =
      index % 8 == 4), with nothing else there; each reads back with astropy as uint16 with
      BITPIX = 16, BZERO = 32768, BSCALE = 1 on disk, the b30 header set, DATE-OBS equal to the
      file name's stamp, MJD-OBS equal to DATE-OBS, FRAMENO = index + 1, FOV only on pinhole passes;
    - the clean twins carry the same header plus SIMCLEAN = T, and equal
      clip(rint(500 + (PSF * place(s * radiance) + 150) / 1.5)) exactly, recomputed here from
      truth/arrays.npz with an independent PSF (the Gaussian rebuilt from sigma, applied with
      OpenCV's 2-D filter instead of make_pass's separable sums);
    - the drift stays within +-30 px and the footprint is the canvas centre plus rint(drift);
    - the brightest blurred object pixel of the pass is the recorded peak;
    - the held-out truth (.npy, pose.json, index.json) matches truth/arrays.npz and cameras.json;
    - noisy minus clean off the object has the expected spread sqrt(sky + read_noise^2).

How to run
    /work/venv/bin/python scripts/validation/check_pass.py /work/valdata/bw30 [more passes...]
        [--summary /work/valdata/suite.json]
    Exit status 1 when any check fails.  --summary writes one record per pass (geometry, camera,
    sweep, peak radiance range, bus median e-/px, ...).
"""

import argparse
import glob
import json
import os
import sys

import cv2
import numpy as np
from astropy.io import fits
from astropy.time import Time

REQUIRED = ["DATE-OBS", "MJD-OBS", "TIMESYS", "EXPTIME", "OBJECT", "NORAD_ID", "TELESCOP", "INSTRUME",
            "SITELAT", "SITELONG", "SITEELEV", "GAIN", "RDNOISE", "FRAMENO", "SATURATE"]


def gaussian_2d(sigma):
    r = int(np.ceil(4 * sigma))
    x = np.arange(-r, r + 1)
    g = np.exp(-(x[:, None] ** 2 + x[None, :] ** 2) / (2 * sigma ** 2))
    return g / g.sum()


def read_fits(path, fails):
    with fits.open(path, do_not_scale_image_data=True) as h:
        hdr = h[0].header.copy()
        raw = h[0].data.copy()
    if hdr.get("BITPIX") != 16 or hdr.get("BZERO") != 32768 or hdr.get("BSCALE", 1) != 1:
        fails.append(f"{path}: BITPIX/BZERO/BSCALE = {hdr.get('BITPIX')}/{hdr.get('BZERO')}/{hdr.get('BSCALE')}")
    if raw.dtype != np.dtype(">i2"):
        fails.append(f"{path}: raw data type {raw.dtype}")
    data = fits.getdata(path)
    if data.dtype != np.uint16:
        fails.append(f"{path}: scaled data type {data.dtype}")
    if not np.array_equal(data.astype(np.int64), raw.astype(np.int64) + 32768):
        fails.append(f"{path}: scaled data != raw + 32768")
    return hdr, data.astype(np.int64)


def check_pass(folder):
    fails = []
    meta = json.load(open(os.path.join(folder, "truth/meta.json")))
    cams = json.load(open(os.path.join(folder, "truth/cameras.json")))
    arr = np.load(os.path.join(folder, "truth/arrays.npz"))
    ph, geo, prm = meta["photometry"], meta["geometry"], meta["params"]
    canvas = geo["canvas"][0]
    rw, rh = geo["render_size"]
    centre = geo["centre_origin_xy"]
    pinhole = cams["camera"]["model"] == "pinhole"
    frames = meta["frames"]
    n = len(frames)
    held = [f["index"] for f in frames if f["heldout"]]
    if held != [i for i in range(n) if i % 8 == 4]:
        fails.append(f"held-out indices {held}")
    drop_files = sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, "drop/*.fits")))
    noisy_files = sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, "heldout/noisy/*.fits")))
    clean_files = sorted(os.path.basename(p) for p in glob.glob(os.path.join(folder, "heldout/clean/*.fits")))
    if drop_files != sorted(f["file"] for f in frames if not f["heldout"]):
        fails.append("drop/ does not hold exactly the non-held-out frames")
    if noisy_files != sorted(f["file"] for f in frames if f["heldout"]) or clean_files != noisy_files:
        fails.append("heldout/noisy or heldout/clean does not hold exactly the held-out frames")

    k2 = gaussian_2d(ph["psf_sigma_px"])
    if "psf_kernel_1d" in ph and not np.allclose(np.outer(ph["psf_kernel_1d"], ph["psf_kernel_1d"]), k2,
                                                 rtol=1e-12, atol=1e-15):
        fails.append("recorded PSF kernel is not the sampled Gaussian")
    rad = arr["radiance"].astype(np.float64)
    s = ph["e_per_radiance_unit"]
    bias, gain, sky = ph["bias_adu"], ph["gain_e_per_adu"], ph["sky_e"]
    max_obj = 0.0
    max_drift = 0.0
    clean_mismatch, clean_px = 0, 0
    noise_std = []
    for f in frames:
        i = f["index"]
        dx, dy = f["drift_px"]
        max_drift = max(max_drift, abs(dx), abs(dy))
        x0, y0 = f["footprint_origin_xy"]
        if [x0, y0] != [centre[0] + np.rint(dx), centre[1] + np.rint(dy)]:
            fails.append(f"frame {i}: footprint {x0, y0} != centre + rint(drift)")
        if not (0 <= x0 and x0 + rw <= canvas and 0 <= y0 and y0 + rh <= canvas):
            fails.append(f"frame {i}: footprint leaves the canvas")
        placed = np.zeros((canvas, canvas))
        placed[int(y0):int(y0) + rh, int(x0):int(x0) + rw] = s * rad[i]
        obj = cv2.filter2D(placed, cv2.CV_64F, k2, borderType=cv2.BORDER_CONSTANT)
        max_obj = max(max_obj, obj.max())
        clean_expected = np.clip(np.rint(bias + (obj + sky) / gain), 0, 65535).astype(np.int64)
        path = os.path.join(folder, "heldout/noisy" if f["heldout"] else "drop", f["file"])
        if not os.path.exists(path):
            fails.append(f"missing {path}")
            continue
        hdr, data = read_fits(path, fails)
        if data.shape != (canvas, canvas):
            fails.append(f"{path}: shape {data.shape}")
        missing = [k for k in REQUIRED if k not in hdr]
        if missing:
            fails.append(f"{path}: missing cards {missing}")
        if hdr.get("DATE-OBS") != f["date_obs"]:
            fails.append(f"{path}: DATE-OBS {hdr.get('DATE-OBS')} != meta {f['date_obs']}")
        stamp = f["date_obs"].replace("-", "").replace(":", "").replace("T", "_").replace(".", "_")
        if not f["file"].endswith(stamp + ".fits"):
            fails.append(f"{path}: file name does not match DATE-OBS")
        if abs(Time(hdr["DATE-OBS"], format="isot", scale="utc").mjd - hdr["MJD-OBS"]) > 1e-9:
            fails.append(f"{path}: MJD-OBS disagrees with DATE-OBS")
        if hdr.get("TIMESYS") != "UTC" or hdr.get("FRAMENO") != i + 1:
            fails.append(f"{path}: TIMESYS/FRAMENO")
        if pinhole != ("FOV" in hdr):
            fails.append(f"{path}: FOV card {'missing' if pinhole else 'present'}")
        if pinhole and abs(hdr["FOV"] - geo["fov_header_deg"]) > 1e-5:
            fails.append(f"{path}: FOV {hdr['FOV']} != {geo['fov_header_deg']}")
        if "SIMCLEAN" in hdr:
            fails.append(f"{path}: noisy frame has SIMCLEAN")
        if data.max() != f["max_adu"]:
            fails.append(f"{path}: max ADU {data.max()} != meta {f['max_adu']}")
        if f["heldout"]:
            cpath = os.path.join(folder, "heldout/clean", f["file"])
            chdr, cdata = read_fits(cpath, fails)
            if chdr.get("SIMCLEAN") is not True:
                fails.append(f"{cpath}: SIMCLEAN missing")
            for key in hdr:
                if key not in ("COMMENT", "") and chdr.get(key) != hdr[key]:
                    fails.append(f"{cpath}: card {key} differs from the noisy frame")
            clean_mismatch += int((cdata != clean_expected).sum())
            clean_px += cdata.size
            # noise off the object, away from hot pixels and cosmic rays
            quiet = (obj < 1e-3) & (np.abs(data - cdata) * gain < 8 * np.sqrt(sky + ph["read_noise_e"] ** 2))
            noise_std.append(float(np.std((data - cdata)[quiet] * gain)))
            stem = f["file"][:-5]
            tdir = os.path.join(folder, "heldout/truth")
            for key in ("radiance", "depth", "mask"):
                t = np.load(os.path.join(tdir, f"{stem}.{key}.npy"))
                if not np.array_equal(t, arr[key][i]):
                    fails.append(f"heldout truth {stem}.{key} != arrays.npz frame {i}")
            pose = json.load(open(os.path.join(tdir, stem + ".pose.json")))
            cf = cams["frames"][i]
            if (pose["c2w_opengl"] != cf["c2w_opengl"] or pose["index"] != i
                    or pose["footprint_origin_xy"] != f["footprint_origin_xy"]
                    or pose["camera"] != cams["camera"]):
                fails.append(f"pose.json of frame {i} disagrees with cameras.json / meta.json")
    if max_drift > geo["drift_max_px"] + 1e-9:
        fails.append(f"drift {max_drift:.2f} px beyond +-{geo['drift_max_px']}")
    if abs(max_obj - ph["peak_e"]) > 1e-6 * ph["peak_e"]:
        fails.append(f"brightest blurred object pixel {max_obj:.3f} e- != peak {ph['peak_e']:.3f}")
    if clean_mismatch:
        fails.append(f"clean twins differ from the formula at {clean_mismatch} of {clean_px} pixels")
    index = json.load(open(os.path.join(folder, "heldout/index.json")))
    if [e["index"] for e in index] != held:
        fails.append("index.json indices")
    for e in index:
        for key in ("noisy", "clean"):
            if not os.path.exists(os.path.join(folder, "heldout", e[key])):
                fails.append(f"index.json names a missing {e[key]}")
    expected_std = np.sqrt(sky + ph["read_noise_e"] ** 2)
    if noise_std and not all(abs(sd / expected_std - 1) < 0.05 for sd in noise_std):
        fails.append(f"background noise {noise_std} e- vs expected {expected_std:.2f}")
    peaks = rad.reshape(n, -1).max(1)
    summary = {
        "name": meta["dataset"], "folder": os.path.abspath(folder),
        "geometry": meta["render"].get("scene_model"), "camera": cams["camera"]["model"],
        "fov_deg": cams["camera"].get("fov_deg"), "fov_header_deg": geo.get("fov_header_deg"),
        "sweep_deg": cams["pass"]["sweep_deg"], "cross_deg": cams["pass"]["cross_deg"],
        "sweep_center_deg": cams["pass"]["sweep_center_deg"], "cadence_s": meta["timing"]["cadence_s"],
        "object": prm["object"], "norad": prm["norad"], "start": prm["start"], "seed": prm["seed"],
        "peak_e": ph["peak_e"], "radiance_peak_min": float(peaks.min()), "radiance_peak_max": float(peaks.max()),
        "radiance_peak_ratio": float(peaks.max() / peaks.min()),
        "bus_median_e_per_px": ph.get("bus_median_e_per_px"),
        "max_drift_px": max_drift, "clean_pixels_checked": clean_px, "clean_mismatches": clean_mismatch,
        "background_noise_e": noise_std, "expected_noise_e": float(expected_std),
        "frames_with_saturation": meta["counts"]["frames_with_saturation"],
        "cosmic_rays": meta["counts"]["cosmic_rays"], "ok": not fails,
    }
    return fails, summary


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("passes", nargs="+")
    ap.add_argument("--summary", default=None, help="write the per-pass records here (JSON)")
    args = ap.parse_args(argv)
    records, bad = [], 0
    for folder in args.passes:
        fails, rec = check_pass(folder)
        records.append(rec)
        bus = rec["bus_median_e_per_px"]
        print(f"{rec['name']:9s} {rec['geometry']:8s} {rec['camera']:12s} sweep {rec['sweep_deg']:4.0f}  "
              f"radiance peak {rec['radiance_peak_min']:6.3f}..{rec['radiance_peak_max']:6.2f} "
              f"(x{rec['radiance_peak_ratio']:4.0f})  peak {rec['peak_e']:7.0f} e-  bus {'    n/a' if bus is None else f'{bus:7.1f}'} e-/px  "
              f"drift {rec['max_drift_px']:4.1f}  clean mismatches {rec['clean_mismatches']}/{rec['clean_pixels_checked']}  "
              f"{'OK' if not fails else 'FAIL'}")
        for msg in fails:
            print("    " + msg)
        bad += bool(fails)
    if args.summary:
        with open(args.summary, "w") as f:
            json.dump(records, f, indent=1)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
