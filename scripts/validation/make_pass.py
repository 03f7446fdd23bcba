#!/usr/bin/env python3
"""Turn a render folder (from render_pass.py) into a validation pass: the telescope sensor and
tracking model the b30/b60 validation passes were made with (described in its steps below), in
b30's layout.

What it does
    1. Electrons: e_obj = s * radiance, with s chosen so that the brightest pixel of the pass after
       the PSF is --peak e- above sky (25 000 by default), or, with --bus-e, so that the median
       fully covered bus pixel gets that many e- (the dim variant).
    2. Tracking drift: a smooth random walk (damped velocity, Gaussian accelerations), centred and
       scaled to at most +-30 px, in whole pixels: the 128^2 render is pasted into a 256^2 canvas at
       (64, 64) + rint(drift).
    3. Seeing: a Gaussian PSF, sigma 0.8 px (sampled, radius ceil(4 sigma), normalised to sum 1,
       zero outside the canvas).
    4. Sky 150 e-/px; 20 fixed hot pixels of 1 000-30 000 e-; 0-2 cosmic-ray streaks per frame
       (4-30 px long, 1 500-12 000 e-/px, not blurred).
    5. Poisson noise on the total, read noise 7 e- rms, then ADU = rint(500 + e / 1.5) clipped to
       0..65535, written as BITPIX 16 / BZERO 32768 FITS with b30's header cards (plus FOV, the
       full horizontal field of view of the frame in degrees, for pinhole renders).
    The clean twin of a held-out frame is
        clean ADU = clip(rint(500 + (PSF * place(s * radiance) + 150) / 1.5), 0, 65535)
    with the same header plus SIMCLEAN = T.

Output (OUT/)
    drop/NAME.fits, heldout/{noisy,clean}/NAME.fits, heldout/truth/NAME.{radiance,depth,mask}.npy
    and NAME.pose.json, heldout/index.json, truth/{cameras.json,arrays.npz,meta.json,timing.json},
    preview.png.  NAME = PREFIX_YYYYMMDD_HHMMSS_mmm.  Frames with index % 8 == 4 are held out.

How to run
    /work/venv/bin/python scripts/validation/make_pass.py --render /work/valdata/renders/bw30 \\
        --out /work/valdata/bw30 --seed 301 --object "VALSAT BW-1" --norad 83001 \\
        --start 2026-11-03T18:12:05.200
    Add --bus-e 5 for a dim pass.  Deterministic given the render and --seed.  Needs only numpy,
    astropy and Pillow (no Mitsuba), so the sensor stage can be rerun in seconds.
"""

import argparse
import datetime as dt
import json
import os
import shutil
import sys

import numpy as np
from astropy.io import fits
from astropy.time import Time

N_HOLDOUT_EVERY = 8
N_HOLDOUT_PHASE = 4


def psf_kernel(sigma):
    """Sampled 1-D Gaussian, radius ceil(4 sigma), normalised to sum 1 (the PSF is separable)."""
    r = int(np.ceil(4 * sigma))
    x = np.arange(-r, r + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def blur(img, k):
    """Separable convolution with zero padding; same size as img (float64)."""
    r = len(k) // 2
    h, w = img.shape
    p = np.pad(img, ((r, r), (0, 0)))
    rows = sum(k[i] * p[i:i + h, :] for i in range(len(k)))
    p = np.pad(rows, ((0, 0), (r, r)))
    return sum(k[i] * p[:, i:i + w] for i in range(len(k)))


def place(render, origin_xy, canvas):
    """Paste a render into a zero canvas with its (0, 0) pixel at canvas (x0, y0)."""
    out = np.zeros((canvas, canvas), dtype=np.float64)
    x0, y0 = int(origin_xy[0]), int(origin_xy[1])
    h, w = render.shape
    out[y0:y0 + h, x0:x0 + w] = render
    return out


def drift_walk(rng, n, max_px, damping=0.85, accel=1.0):
    """Smooth tracking error: damped velocity driven by Gaussian accelerations, integrated,
    then centred and scaled so that the largest |offset| on either axis is max_px."""
    vel = np.zeros(2)
    pos = np.zeros(2)
    out = []
    for _ in range(n):
        vel = damping * vel + rng.normal(0.0, accel, 2)
        pos = pos + vel
        out.append(pos.copy())
    out = np.array(out)
    out -= out.mean(0)
    return out * (max_px / np.abs(out).max())


def streak_pixels(x0, y0, angle_deg, length, canvas):
    """Canvas pixels (x, y) a straight streak crosses, sampled every 1/8 px."""
    t = np.linspace(0.0, length, int(np.ceil(length * 8)) + 1)
    a = np.radians(angle_deg)
    xs = np.floor(x0 + t * np.cos(a)).astype(int)
    ys = np.floor(y0 + t * np.sin(a)).astype(int)
    keep = (xs >= 0) & (xs < canvas) & (ys >= 0) & (ys < canvas)
    return np.unique(np.stack([xs[keep], ys[keep]], 1), axis=0)


def frame_times(start, n, cadence):
    """(date_obs text with ms, file stamp, MJD) per frame; times on whole milliseconds."""
    t0 = dt.datetime.fromisoformat(start)
    out = []
    for i in range(n):
        t = t0 + dt.timedelta(milliseconds=int(round(i * cadence * 1000)))
        ms = t.microsecond // 1000
        date_obs = t.strftime("%Y-%m-%dT%H:%M:%S") + f".{ms:03d}"
        stamp = t.strftime("%Y%m%d_%H%M%S") + f"_{ms:03d}"
        out.append((date_obs, stamp, float(Time(date_obs, format="isot", scale="utc").mjd)))
    return out


def header_cards(p, date_obs, mjd, frameno, fov_deg):
    """b30's header, card for card (FOV added for pinhole renders)."""
    cards = [
        ("DATE-OBS", date_obs, "UTC start of exposure"),
        ("MJD-OBS", mjd, "[d] MJD (UTC) start of exposure"),
        ("TIMESYS", "UTC", "time scale of DATE-OBS / MJD-OBS"),
        ("EXPTIME", p.exptime, "[s] exposure time"),
        ("OBJECT", p.object, "target name"),
        ("NORAD_ID", p.norad, "NORAD catalogue number of the target"),
        ("TELESCOP", p.telescope, "telescope"),
        ("INSTRUME", p.instrument, "camera"),
        ("SITELAT", p.site[0], "[deg] observatory latitude (N)"),
        ("SITELONG", p.site[1], "[deg] observatory longitude (E)"),
        ("SITEELEV", p.site[2], "[m] observatory elevation"),
        ("GAIN", p.gain, "[e-/ADU] detector gain"),
        ("RDNOISE", p.read_noise, "[e-] read noise"),
        ("BUNIT", "ADU", "pixel unit"),
        ("IMAGETYP", "LIGHT", "frame type"),
        ("FRAMENO", frameno, "camera frame counter"),
        ("XBINNING", 1, None),
        ("YBINNING", 1, None),
        ("SATURATE", 65535, "[ADU] saturation level"),
    ]
    if fov_deg is not None:
        cards.append(("FOV", round(fov_deg, 6), "[deg] full horizontal field of view"))
    cards.append(("TRACKMOD", "RATE", "telescope tracks the satellite"))
    return cards


def write_fits(path, adu, cards, clean):
    """uint16 data -> astropy writes BITPIX = 16, BZERO = 32768, BSCALE = 1."""
    hdu = fits.PrimaryHDU(data=adu.astype(np.uint16))
    for key, val, comment in cards:
        hdu.header[key] = (val, comment) if comment else val
    if clean:
        hdu.header["SIMCLEAN"] = (True, "noise-free twin (hidden benchmark target)")
        hdu.header["COMMENT"] = ("Clean twin: same drift, PSF, bias, sky and gain; no noise, hot pixels "
                                 "or cosmic rays.")
    hdu.writeto(path, overwrite=True, output_verify="exception")


def to_adu(e, bias, gain):
    return np.clip(np.rint(bias + e / gain), 0, 65535).astype(np.uint16)


def bus_pixels(part, alpha, bus_labels):
    """Fully covered bus pixels whose 4 neighbours are bus too (keeps PSF spill from the bright
    panels and the edges out of the bus statistic)."""
    b = np.isin(part, bus_labels) & (alpha >= 1.0)
    inner = b.copy()
    inner[1:, :] &= b[:-1, :]
    inner[:-1, :] &= b[1:, :]
    inner[:, 1:] &= b[:, :-1]
    inner[:, :-1] &= b[:, 1:]
    return inner


def stretch(e, white, gamma):
    return (np.clip(e / white, 0, 1) ** (1 / gamma) * 255 + 0.5).astype(np.uint8)


def make_preview(path, noisy_e, clean_e, rad, depth, origins, held, white, gamma):
    """Contact sheet (8 x 4 thumbnails of the noisy canvas, red = held out), then per held-out
    frame: noisy | clean | radiance | depth of the render footprint."""
    from PIL import Image, ImageDraw
    n, canvas = len(noisy_e), noisy_e[0].shape[0]
    t = 128
    rows_top = int(np.ceil(n / 8))
    rows_bottom = int(np.ceil(len(held) * 4 / 8))
    sheet = Image.new("RGB", (8 * t, (rows_top + rows_bottom) * t))
    draw = ImageDraw.Draw(sheet)
    f = canvas // t
    for i in range(n):
        small = noisy_e[i].reshape(t, f, t, f).mean((1, 3)) if f > 1 else noisy_e[i]
        x, y = (i % 8) * t, (i // 8) * t
        sheet.paste(Image.fromarray(stretch(small, white, gamma)).convert("RGB"), (x, y))
        draw.text((x + 3, y + 2), str(i), fill=(255, 255, 0))
        if i in held:
            draw.rectangle([x, y, x + t - 1, y + t - 1], outline=(255, 0, 0), width=2)
    rmax = max(float(rad.max()), 1e-9)
    for k, i in enumerate(held):
        x0, y0 = int(origins[i][0]), int(origins[i][1])
        d = depth[i]
        if (d > 0).any():
            lo, hi = d[d > 0].min(), d.max()
            dimg = np.where(d > 0, 0.25 + 0.75 * (hi - d) / max(hi - lo, 1e-9), 0.0)
        else:
            dimg = np.zeros_like(d)
        tiles = [("noisy", stretch(noisy_e[i][y0:y0 + t, x0:x0 + t], white, gamma)),
                 ("clean", stretch(clean_e[i][y0:y0 + t, x0:x0 + t], white, gamma)),
                 ("truth rad", stretch(rad[i], rmax, gamma)),
                 ("depth", (dimg * 255 + 0.5).astype(np.uint8))]
        for j, (label, img) in enumerate(tiles):
            slot = k * 4 + j
            x, y = (slot % 8) * t, (rows_top + slot // 8) * t
            sheet.paste(Image.fromarray(img).convert("RGB"), (x, y))
            draw.text((x + 3, y + 2), f"{i} {label}", fill=(255, 255, 0))
    sheet.save(path)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--render", required=True, help="folder written by render_pass.py")
    p.add_argument("--out", required=True)
    p.add_argument("--name", default=None, help="dataset name (default: basename of --out)")
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--object", required=True, help="OBJECT card (target name)")
    p.add_argument("--norad", type=int, required=True)
    p.add_argument("--start", required=True, help="UTC start of frame 0, ISO with ms")
    p.add_argument("--prefix", default="obs")
    p.add_argument("--cadence", type=float, default=None,
                   help="seconds between frames (default 0.8 s per 30 deg of sweep, as b30/b60)")
    p.add_argument("--exptime", type=float, default=0.005)
    p.add_argument("--peak", type=float, default=25000.0, help="brightest pixel after the PSF, e- above sky")
    p.add_argument("--bus-e", type=float, default=None,
                   help="instead of --peak: median fully covered bus pixel, e- above sky (dim pass)")
    p.add_argument("--canvas", type=int, default=256)
    p.add_argument("--drift", type=float, default=30.0, help="largest tracking offset, px")
    p.add_argument("--sky", type=float, default=150.0)
    p.add_argument("--psf-sigma", type=float, default=0.8)
    p.add_argument("--read-noise", type=float, default=7.0)
    p.add_argument("--gain", type=float, default=1.5)
    p.add_argument("--bias", type=float, default=500.0)
    p.add_argument("--hot-pixels", type=int, default=20)
    p.add_argument("--hot-range", type=float, nargs=2, default=[1000.0, 30000.0])
    p.add_argument("--max-cosmics", type=int, default=2)
    p.add_argument("--cosmic-len", type=float, nargs=2, default=[4.0, 30.0])
    p.add_argument("--cosmic-e", type=float, nargs=2, default=[1500.0, 12000.0])
    p.add_argument("--telescope", default="AEOS 3.6m")
    p.add_argument("--instrument", default="SATD-SIM sCMOS")
    p.add_argument("--site", type=float, nargs=3, default=[20.7082, -156.2571, 3058.0])
    p.add_argument("--png-gamma", type=float, default=2.2)
    p.add_argument("--no-preview", action="store_true")
    return p.parse_args(argv)


def main(argv=None):
    p = parse_args(argv)
    render = os.path.abspath(p.render)
    out = os.path.abspath(p.out)
    name = p.name or os.path.basename(out.rstrip("/"))
    with open(os.path.join(render, "cameras.json")) as f:
        cams = json.load(f)
    arr = np.load(os.path.join(render, "arrays.npz"))
    rad = arr["radiance"].astype(np.float64)
    alpha, depth, mask, part = arr["alpha"], arr["depth"], arr["mask"], arr["part"]
    n, h, w = rad.shape
    canvas = p.canvas
    cadence = p.cadence if p.cadence is not None else 0.8 * cams["pass"]["sweep_deg"] / 30.0
    cam = cams["camera"]
    fov_deg = None
    if cam["model"] == "pinhole":
        # the FITS frame is the canvas, so its FOV follows from the render's focal length
        fov_deg = float(np.degrees(2 * np.arctan(canvas / (2 * cam["focal_px"]))))

    # Independent random streams so that e.g. changing the cosmic-ray model leaves the drift alone.
    ss = np.random.SeedSequence(p.seed)
    ss_drift, ss_hot, ss_cosmic, ss_noise = ss.spawn(4)
    drift = drift_walk(np.random.default_rng(ss_drift), n, p.drift)
    centre = (canvas - w) // 2
    origins = centre + np.rint(drift)

    k = psf_kernel(p.psf_sigma)
    blurred = np.stack([blur(place(rad[i], origins[i], canvas), k) for i in range(n)])
    bus_labels = [q["index"] for q in cams["parts"] if q["role"] == "bus"]
    bus_vals, bus_frame_medians = [], []
    for i in range(n):
        bp = bus_pixels(part[i], alpha[i], bus_labels)
        vv, uu = np.nonzero(bp)
        vals = blurred[i][vv + int(origins[i][1]), uu + int(origins[i][0])]
        bus_vals.append(vals)
        if vals.size:
            bus_frame_medians.append(float(np.median(vals)))
    bus_vals = np.concatenate(bus_vals)
    bus_median_rad = float(np.median(bus_vals)) if bus_vals.size else float("nan")
    if p.bus_e is not None:
        scale = p.bus_e / bus_median_rad
        peak = float(scale * blurred.max())
    else:
        scale = p.peak / blurred.max()
        peak = p.peak
    obj_e = scale * blurred  # = PSF * place(s * radiance), the clean object electrons

    rng_hot = np.random.default_rng(ss_hot)
    flat = rng_hot.choice(canvas * canvas, size=p.hot_pixels, replace=False)
    hot_xy = np.stack([flat % canvas, flat // canvas], 1)
    hot_e = rng_hot.uniform(p.hot_range[0], p.hot_range[1], p.hot_pixels)
    hot_img = np.zeros((canvas, canvas))
    hot_img[hot_xy[:, 1], hot_xy[:, 0]] = hot_e

    rng_cr = np.random.default_rng(ss_cosmic)
    noise_rngs = [np.random.default_rng(s) for s in ss_noise.spawn(n)]
    times = frame_times(p.start, n, cadence)
    held = [i for i in range(n) if i % N_HOLDOUT_EVERY == N_HOLDOUT_PHASE]

    tmp = out + ".tmp"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    for d in ("drop", "heldout/noisy", "heldout/clean", "heldout/truth", "truth"):
        os.makedirs(os.path.join(tmp, d))

    frames_meta, index, noisy_e_all, clean_e_all = [], [], [], []
    n_cr = 0
    for i in range(n):
        cosmics = []
        cr_img = np.zeros((canvas, canvas))
        for _ in range(int(rng_cr.integers(0, p.max_cosmics + 1))):
            c = {"x0": float(rng_cr.uniform(0, canvas)), "y0": float(rng_cr.uniform(0, canvas)),
                 "angle_deg": float(rng_cr.uniform(0, 180)),
                 "length_px": float(rng_cr.uniform(*p.cosmic_len)),
                 "e_per_px": float(rng_cr.uniform(*p.cosmic_e))}
            px = streak_pixels(c["x0"], c["y0"], c["angle_deg"], c["length_px"], canvas)
            cr_img[px[:, 1], px[:, 0]] += c["e_per_px"]  # each streak deposits once per pixel it crosses
            c["pixels"] = int(len(px))
            cosmics.append(c)
        n_cr += len(cosmics)
        expected = obj_e[i] + p.sky + hot_img + cr_img
        rng = noise_rngs[i]
        e = rng.poisson(expected).astype(np.float64) + rng.normal(0.0, p.read_noise, expected.shape)
        noisy = to_adu(e, p.bias, p.gain)
        clean = to_adu(obj_e[i] + p.sky, p.bias, p.gain)
        date_obs, stamp, mjd = times[i]
        fname = f"{p.prefix}_{stamp}.fits"
        cards = header_cards(p, date_obs, mjd, i + 1, fov_deg)
        is_held = i in held
        if is_held:
            write_fits(os.path.join(tmp, "heldout/noisy", fname), noisy, cards, False)
            write_fits(os.path.join(tmp, "heldout/clean", fname), clean, cards, True)
            stem = fname[:-5]
            tdir = os.path.join(tmp, "heldout/truth")
            np.save(os.path.join(tdir, stem + ".radiance.npy"), arr["radiance"][i])
            np.save(os.path.join(tdir, stem + ".depth.npy"), depth[i])
            np.save(os.path.join(tdir, stem + ".mask.npy"), mask[i])
            fr = cams["frames"][i]
            pose = {"index": i, "file": fname, "date_obs": date_obs, "mjd_obs": mjd,
                    "theta_deg": fr["theta_deg"], "roll_deg": fr["roll_deg"],
                    "view_dir_body": fr["view_dir_body"], "c2w_opengl": fr["c2w_opengl"],
                    "to_world_mitsuba": fr["to_world_mitsuba"], "camera": cam,
                    "render_size": [w, h], "footprint_origin_xy": origins[i].tolist(),
                    "note": "render pixel (u,v) sits at canvas pixel (u + footprint_origin_xy[0], v + "
                            "footprint_origin_xy[1]); camera model of cameras.json applies to (u,v)"}
            with open(os.path.join(tdir, stem + ".pose.json"), "w") as f:
                json.dump(pose, f, indent=1)
            index.append({"index": i, "noisy": f"noisy/{fname}", "clean": f"clean/{fname}",
                          "truth_prefix": f"truth/{stem}", "date_obs": date_obs})
        else:
            write_fits(os.path.join(tmp, "drop", fname), noisy, cards, False)
        frames_meta.append({
            "index": i, "file": fname, "heldout": is_held, "date_obs": date_obs, "mjd_obs": mjd,
            "drift_px": drift[i].tolist(), "footprint_origin_xy": origins[i].tolist(),
            "cosmic_rays": cosmics, "saturated_px": int((noisy == 65535).sum()),
            "saturated_px_clean": int((clean == 65535).sum()), "max_adu": int(noisy.max()),
            "object_peak_e": float(obj_e[i].max()), "radiance_peak": float(rad[i].max()),
            "theta_deg": cams["frames"][i]["theta_deg"]})
        noisy_e_all.append((noisy.astype(np.float64) - p.bias) * p.gain - p.sky)
        clean_e_all.append((clean.astype(np.float64) - p.bias) * p.gain - p.sky)

    with open(os.path.join(tmp, "heldout/index.json"), "w") as f:
        json.dump(index, f, indent=1)
    shutil.copy(os.path.join(render, "cameras.json"), os.path.join(tmp, "truth/cameras.json"))
    if os.path.exists(os.path.join(render, "timing.json")):
        shutil.copy(os.path.join(render, "timing.json"), os.path.join(tmp, "truth/timing.json"))
    np.savez_compressed(os.path.join(tmp, "truth/arrays.npz"), radiance=arr["radiance"], depth=depth,
                        mask=mask, alpha=alpha, part=part)

    peaks = rad.reshape(n, -1).max(1)
    meta = {
        "dataset": name,
        "generator": "make_pass.py",
        "command": " ".join(["make_pass.py"] + (sys.argv[1:] if argv is None else list(argv))),
        "params": {
            "render": p.render, "out": p.out, "canvas": canvas, "drift": p.drift, "subpixel": False,
            "peak": peak, "peak_requested": None if p.bus_e is not None else p.peak, "bus_e": p.bus_e,
            "sky": p.sky, "psf_sigma": p.psf_sigma, "read_noise": p.read_noise, "gain": p.gain,
            "bias": p.bias, "hot_pixels": p.hot_pixels, "hot_range": p.hot_range,
            "max_cosmics": p.max_cosmics, "cosmic_len": p.cosmic_len, "cosmic_e": p.cosmic_e,
            "seed": p.seed,
            "sensor_seed": f"numpy SeedSequence({p.seed}).spawn(4) -> drift, hot pixels, cosmics, noise "
                           "(noise spawns one stream per frame)",
            "start": p.start, "cadence": cadence, "exptime": p.exptime, "object": p.object,
            "norad": p.norad, "telescope": p.telescope, "instrument": p.instrument, "site": p.site,
            "holdout_every": N_HOLDOUT_EVERY, "holdout_phase": N_HOLDOUT_PHASE, "prefix": p.prefix,
            "png_gamma": p.png_gamma, "png_white": 0.0, "name": p.name,
        },
        "render": {
            "folder_at_build": p.render, "camera": cam, "variant": cams["variant"], "spp": cams["spp"],
            "spp_effective": cams.get("spp_effective"), "width": w, "height": h, "pass": cams["pass"],
            "sun_dir_body": cams["sun_dir_body"], "scene_model": cams["scene"]["model"],
            "radiance_peak": {"min": float(peaks.min()), "max": float(peaks.max()),
                              "ratio": float(peaks.max() / peaks.min()), "per_frame": peaks.tolist()},
        },
        "photometry": {
            "e_per_radiance_unit": float(scale), "peak_e": peak, "sky_e": p.sky,
            "gain_e_per_adu": p.gain, "bias_adu": p.bias, "read_noise_e": p.read_noise,
            "psf_sigma_px": p.psf_sigma, "psf_kernel_1d": k.tolist(),
            "psf_note": "separable sampled Gaussian, radius ceil(4 sigma), sum 1, zero padding at the canvas edge",
            "saturation_adu": 65535,
            "to_electrons": "e = (ADU - bias) * gain;  object e = e - sky",
            "clean_model": "clean ADU = clip(rint(bias + (PSF * place(scale * radiance) + sky) / gain), 0, 65535)",
            "noise_model": "noisy e = Poisson(PSF * place(scale * radiance) + sky + hot + cosmic) + Normal(0, read_noise)",
            "bus_median_e_per_px": float(scale * bus_median_rad),
            "bus_frame_median_e_range": [float(scale * min(bus_frame_medians)), float(scale * max(bus_frame_medians))]
            if bus_frame_medians else None,
            "bus_pixels": int(bus_vals.size),
            "bus_definition": "render pixels labelled with a 'bus' part, alpha = 1, 4 neighbours bus too, all "
                              "frames; value = PSF-blurred object e- above sky",
        },
        "geometry": {
            "canvas": [canvas, canvas], "render_size": [w, h], "centre_origin_xy": [centre, centre],
            "drift_max_px": p.drift, "subpixel": False,
            "footprint": "render pixel (u,v) -> canvas pixel (u + x0, v + y0); (x0, y0) = footprint_origin_xy",
            "fits_orientation": "hdu.data[y, x] (numpy order) == render [v, u]; render row 0 = first FITS row",
            "fov_header_deg": fov_deg,
        },
        "timing": {"start": p.start, "cadence_s": cadence, "exptime_s": p.exptime},
        "holdout": {"rule": f"index % {N_HOLDOUT_EVERY} == {N_HOLDOUT_PHASE}", "indices": held},
        "hot_pixels_xy_e": [[int(x), int(y), float(e)] for (x, y), e in zip(hot_xy, hot_e)],
        "png": None,
        "preview": None if p.no_preview else "preview.png",
        "counts": {"frames": n, "drop": n - len(held), "heldout": len(held),
                   "frames_with_saturation": int(sum(fm["saturated_px"] > 0 for fm in frames_meta)),
                   "cosmic_rays": n_cr},
        "frames": frames_meta,
    }
    with open(os.path.join(tmp, "truth/meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    if not p.no_preview:
        make_preview(os.path.join(tmp, "preview.png"), noisy_e_all, clean_e_all, arr["radiance"], depth,
                     origins, held, peak, p.png_gamma)
    if os.path.exists(out):
        shutil.rmtree(out)
    os.rename(tmp, out)
    print(f"{name}: {n} frames ({n - len(held)} drop, {len(held)} held out), peak {peak:.0f} e-, "
          f"{scale:.2f} e-/radiance unit, bus median {scale * bus_median_rad:.1f} e-/px, radiance peak "
          f"{peaks.min():.3f}..{peaks.max():.3f} (x{peaks.max() / peaks.min():.0f}), "
          f"drift x {drift[:, 0].min():+.1f}..{drift[:, 0].max():+.1f} y {drift[:, 1].min():+.1f}.."
          f"{drift[:, 1].max():+.1f} px, {n_cr} cosmic rays -> {out}")


if __name__ == "__main__":
    main()
