#!/usr/bin/env python3
"""Train satd on independently rendered validation passes and score it with scikit-image.

A pass folder has the layout of the Mitsuba validation passes (scripts/validation/ makes more):
    drop/*.fits                 the frames satd trains on, exactly as a camera delivered them
    heldout/index.json          the held-out frames: noisy/NAME.fits, clean/NAME.fits, truth/NAME.*
    heldout/truth/NAME.mask.npy render-size object mask; NAME.pose.json its camera and footprint
    truth/cameras.json          poses of all frames (OpenGL c2w); truth/meta.json every parameter

For each pass this script runs, with one satd binary:
    satd train drop/*.fits --out OUT/NAME/model [--set ...]
    satd eval  OUT/NAME/model/model.safetensors heldout/clean/*.fits --mask ... --out OUT/NAME/clean
    satd eval  ...                               heldout/noisy/*.fits --mask ... --out OUT/NAME/noisy
`satd eval` puts each raw held-out frame through the model's recorded preprocessing, fits its
camera with the field frozen and writes the render and the target at the model's resolution.
Every figure below is then computed here, independently of satd's own metrics:
  - PSNR and SSIM per frame with scikit-image, data_range = target.max() - target.min() of that
    frame's target (SSIM: gaussian_weights=True, sigma=1.5, use_sample_covariance=False), averaged
    over the held-out frames; in-mask PSNR over the truth mask mapped through the frame's crop.
  - noise floor: the preprocessed noisy frame against the preprocessed clean twin (each centred
    on its own by satd's rule, so a subpixel misalignment lowers it slightly).
  - rotation error: satd's learned body-to-camera rotations of the training frames against the
    truth, after the best common body rotation (and the orthographic depth reversal), in degrees.
  - sweep learned / true: the camera's total turn from the first training frame to the last, in
    satd's learned rotations and in the truth.
  - axis estimate: satd's sweep-axis estimate from the frames (manifest metrics.pose_search_axis)
    against the image-plane axis the true camera turns about, first frame to last, in degrees.
  - centring: where satd's crop centre sits against the projection of the body origin, over the
    training frames: the worst deviation from its mean offset (the mean is a fixed point of the
    object other than its origin, which the learned offsets absorb), as % of the crop window.
Writes OUT/scores.csv and prints a markdown table.

Usage (from the repository root, with a venv holding numpy, scikit-image, astropy):
    cargo build --release
    python3 scripts/score_validation.py --out /tmp/val PASS_DIR... [--set 'train.x=y' ...]
"""
import argparse
import csv
import glob
import json
import os
import subprocess
import sys
import time

import numpy as np
from astropy.io import fits
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(cmd, log):
    """Runs a command with its output into `log`; returns (seconds, return code)."""
    t0 = time.time()
    with open(log, "w") as f:
        rc = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT)
    return time.time() - t0, rc


def canvas_mask(truth_prefix, canvas_hw):
    """The held-out frame's render-size truth mask pasted at its footprint origin on the canvas."""
    mask = np.load(truth_prefix + ".mask.npy") > 0
    pose = json.load(open(truth_prefix + ".pose.json"))
    x0, y0 = (int(round(v)) for v in pose["footprint_origin_xy"])
    out = np.zeros(canvas_hw, dtype=bool)
    h, w = mask.shape
    ys, xs = slice(max(y0, 0), min(y0 + h, canvas_hw[0])), slice(max(x0, 0), min(x0 + w, canvas_hw[1]))
    out[ys, xs] = mask[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]
    return out


def map_mask(mask, crop, preprocessed_size, model_hw):
    """The canvas mask averaged over each model pixel's footprint in the source frame (crop maps
    preprocessed pixel p to source x0 + p * scale); a model pixel is in the mask when >= half is."""
    mh, mw = model_hw
    pw, ph = preprocessed_size
    sx = crop["scale"] * pw / mw
    sy = crop["scale"] * ph / mh
    out = np.zeros(model_hw, dtype=bool)
    sub = 8  # 8x8 sample points per model pixel
    offs = (np.arange(sub) + 0.5) / sub
    for v in range(mh):
        ys = crop["y0"] + (v + offs) * sy
        for u in range(mw):
            xs = crop["x0"] + (u + offs) * sx
            yy, xx = np.meshgrid(np.floor(ys).astype(int), np.floor(xs).astype(int), indexing="ij")
            inside = (yy >= 0) & (xx >= 0) & (yy < mask.shape[0]) & (xx < mask.shape[1])
            vals = np.zeros(yy.shape, dtype=bool)
            vals[inside] = mask[yy[inside], xx[inside]]
            out[v, u] = vals.mean() >= 0.5
    return out


def score_frame(render, target, mask):
    rng = float(target.max() - target.min()) or 1.0
    psnr = peak_signal_noise_ratio(target, render, data_range=rng)
    ssim = structural_similarity(target, render, gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=rng)
    psnr_mask = None
    if mask is not None and mask.any():
        mse = float(np.mean((render[mask] - target[mask]) ** 2))
        psnr_mask = 10 * np.log10(rng * rng / mse) if mse > 0 else float("inf")
    return psnr, ssim, psnr_mask


def sweep_deg(model_dir, pass_dir):
    """(learned, true) total turn of the camera from the first training frame to the last, in
    degrees: the sweep's size, which orthographic frames carry only in second order (their
    foreshortening across the axis), so a run can end at its start's size with the rest absorbed
    by the field."""
    pairs = trained_rotations(model_dir, pass_dir)
    if len(pairs[0]) < 2:
        return None, None
    angle = lambda a, b: float(np.degrees(np.arccos(np.clip((np.trace(b @ a.T) - 1) / 2, -1, 1))))
    return tuple(angle(rs[0], rs[-1]) for rs in pairs)


def trained_rotations(model_dir, pass_dir):
    """Learned and true body-to-camera rotations (x right, y down, z forward) of the frames satd
    trained on, in cameras.json's order (time order)."""
    cams = json.load(open(os.path.join(model_dir, "cameras.json")))
    truth = json.load(open(os.path.join(pass_dir, "truth", "cameras.json")))
    meta = json.load(open(os.path.join(pass_dir, "truth", "meta.json")))
    by_name = {}
    for f, t in zip(meta["frames"], truth["frames"]):
        c2w = np.array(t["c2w_opengl"], dtype=float)[:3, :3]
        flip = np.diag([1.0, -1.0, -1.0])  # OpenGL (x right, y up, z back) -> x right, y down, z forward
        by_name[os.path.splitext(f["file"])[0]] = flip @ c2w.T
    learned, true = [], []
    for e in cams["frames"]:
        if e.get("heldout"):
            continue
        t = by_name.get(e["name"])
        if t is not None:
            learned.append(np.array(e["rotation_body_to_camera"], dtype=float))
            true.append(t)
    return learned, true


def rotation_error(model_dir, pass_dir):
    """Mean angle between learned and true body-to-camera rotations of the frames satd trained on."""
    learned, true = trained_rotations(model_dir, pass_dir)
    if not learned:
        return None

    def solve(ts):
        m = sum(t.T @ l for l, t in zip(learned, ts))
        u, _, vt = np.linalg.svd(m)
        g = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
        errs = []
        for l, t in zip(learned, ts):
            r = l.T @ t @ g
            errs.append(np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))))
        return float(np.mean(errs))

    flip = np.diag([1.0, 1.0, -1.0])
    return min(solve(true), solve([flip @ t @ flip for t in true]))


def true_axis_deg(pass_dir):
    """Image-plane direction (degrees in [0, 180), 0 along x, 90 along y downwards) of the axis the
    true camera turns about from the first to the last frame, as satd's axis estimate reports it."""
    truth = json.load(open(os.path.join(pass_dir, "truth", "cameras.json")))["frames"]
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL -> x right, y down, z forward
    r0, r1 = (flip @ np.array(t["c2w_opengl"], dtype=float)[:3, :3].T for t in (truth[0], truth[-1]))
    rel = r1 @ r0.T  # camera-frame rotation from the first view to the last
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    return float(np.degrees(np.arctan2(axis[1], axis[0])) % 180.0)


def axis_error_deg(manifest, pass_dir):
    """Angle between satd's sweep-axis estimate (manifest metrics.pose_search_axis) and the true
    axis, over the half turn (the estimate has no sense); None when satd made no estimate."""
    est = manifest["metrics"].get("pose_search_axis")
    if not est:
        return None
    d = (est["angle_deg"] - true_axis_deg(pass_dir)) % 180.0
    return float(min(d, 180.0 - d))


def centring(model_dir, pass_dir):
    """Worst deviation of satd's crop centre from the body origin's projection, about its mean
    offset, as a fraction of the window, over the frames satd trained on."""
    manifest = json.load(open(os.path.join(model_dir, "manifest.json")))
    meta = json.load(open(os.path.join(pass_dir, "truth", "meta.json")))
    rw, rh = meta["geometry"]["render_size"]
    origins = {os.path.splitext(f["file"])[0]: f["footprint_origin_xy"] for f in meta["frames"]}
    drop = sorted(os.path.splitext(os.path.basename(p))[0] for p in glob.glob(os.path.join(pass_dir, "drop", "*.fits")))
    window, d = None, []
    for dec in manifest["decisions"]:
        if dec["step"] != "crop_center_resize":
            continue
        n = dict(dec["numbers"])
        if dec["frame_idx"] is None:
            window = n.get("window", window)
            continue
        if "cx" not in n:  # a frame the crop rejected (no object found): nothing was centred
            continue
        ox, oy = origins[drop[dec["frame_idx"]]]
        d.append((n["cx"] - ox - rw / 2, n["cy"] - oy - rh / 2))
    if not d or not window:
        return None, None
    d = np.array(d)
    dev = np.hypot(*(d - d.mean(0)).T)
    return float(dev.max() / window), window


def truth_cameras_file(pass_dir, path):
    """The pass's true rotations as a satd cameras file (name + rotation_body_to_camera)."""
    truth = json.load(open(os.path.join(pass_dir, "truth", "cameras.json")))
    meta = json.load(open(os.path.join(pass_dir, "truth", "meta.json")))
    frames = []
    for f, t in zip(meta["frames"], truth["frames"]):
        c2w = np.array(t["c2w_opengl"], dtype=float)[:3, :3]
        b2c = np.diag([1.0, -1.0, -1.0]) @ c2w.T
        frames.append({"name": os.path.splitext(f["file"])[0], "rotation_body_to_camera": b2c.tolist()})
    json.dump({"frames": frames}, open(path, "w"))


def score_pass(satd, pass_dir, out, extra, known_poses=False, reuse=False):
    name = os.path.basename(os.path.normpath(pass_dir))
    work = os.path.join(out, name)
    os.makedirs(work, exist_ok=True)
    model = os.path.join(work, "model")
    timing = os.path.join(work, "train_seconds.txt")
    sets = [a for s in extra for a in ("--set", s)]
    if reuse and os.path.exists(os.path.join(model, "manifest.json")) and os.path.exists(timing):
        train_s, rc = float(open(timing).read()), 0
    else:
        if os.path.exists(model):
            subprocess.call(["rm", "-rf", model])
        drop = sorted(glob.glob(os.path.join(pass_dir, "drop", "*.fits")))
        cams = []
        if known_poses:
            truth_cameras_file(pass_dir, os.path.join(work, "truth_cameras.json"))
            cams = ["--cameras", os.path.join(work, "truth_cameras.json")]
        train_s, rc = run([satd, *sets, "train", *drop, "--out", model, *cams], os.path.join(work, "train.log"))
        if rc == 0:
            open(timing, "w").write(f"{train_s:.3f}\n")
    if rc != 0:
        print(f"{name}: satd train failed (exit {rc}); see {work}/train.log", file=sys.stderr)
        return None
    index = json.load(open(os.path.join(pass_dir, "heldout", "index.json")))
    canvas = fits.getdata(os.path.join(pass_dir, "heldout", index[0]["clean"])).shape
    masks = []
    for e in index:
        m = canvas_mask(os.path.join(pass_dir, "heldout", e["truth_prefix"]), canvas)
        p = os.path.join(work, "masks", os.path.basename(e["clean"]))
        os.makedirs(os.path.dirname(p), exist_ok=True)
        fits.writeto(p, m.astype(np.uint8), overwrite=True)
        masks.append((p, m))
    rows = {}
    for kind in ("clean", "noisy"):
        files = [os.path.join(pass_dir, "heldout", e[kind]) for e in index]
        ev = os.path.join(work, kind)
        subprocess.call(["rm", "-rf", ev])
        mask_args = [a for p, _ in masks for a in ("--mask", p)]
        eval_s, rc = run([satd, *sets, "eval", os.path.join(model, "model.safetensors"), *files, *mask_args,
                          "--out", ev], os.path.join(work, f"eval_{kind}.log"))
        if rc != 0:
            print(f"{name}: satd eval {kind} failed (exit {rc}); see {work}/eval_{kind}.log", file=sys.stderr)
            return None
        rep = json.load(open(os.path.join(ev, "metrics.json")))
        rows[kind] = rep
    model_hw = (rows["clean"]["model_height"], rows["clean"]["model_width"])
    per = []
    at = lambda kind, p: p if os.path.isabs(p) else os.path.join(work, kind, p)
    # Eval's frames matched to the held-out list by file name, not by order.
    by_name = {kind: {os.path.basename(f["path"]): f for f in rows[kind]["frames"]} for kind in rows}
    for e, (_, m) in zip(index, masks):
        fr_clean = by_name["clean"].get(os.path.basename(e["clean"]))
        fr_noisy = by_name["noisy"].get(os.path.basename(e["noisy"]))
        if fr_clean is None or fr_noisy is None:
            print(f"{name}: satd eval gave no result for {e['clean']}", file=sys.stderr)
            return None
        render = fits.getdata(at("clean", fr_clean["render"])).astype(np.float64)
        target = fits.getdata(at("clean", fr_clean["target"])).astype(np.float64)
        mm = map_mask(m, fr_clean["crop"], fr_clean.get("preprocessed_size") or (512, 512), model_hw) \
            if fr_clean["crop"] else None
        p, s, pm = score_frame(render, target, mm)
        noisy_target = fits.getdata(at("noisy", fr_noisy["target"])).astype(np.float64)
        floor, floor_ssim, _ = score_frame(noisy_target, target, None)
        per.append(dict(psnr=p, ssim=s, psnr_mask=pm, floor=floor, floor_ssim=floor_ssim,
                        satd_psnr=fr_clean["metrics"]["psnr"], satd_psnr_mask=fr_clean["metrics"].get("psnr_mask")))
    manifest = json.load(open(os.path.join(model, "manifest.json")))
    metrics = manifest["metrics"]
    rot = rotation_error(model, pass_dir)
    sweep, true_sweep = sweep_deg(model, pass_dir)
    centre, window = centring(model, pass_dir)
    mean = lambda k: float(np.mean([r[k] for r in per if r[k] is not None])) if any(r[k] is not None for r in per) else None
    return dict(pass_name=name, psnr=mean("psnr"), ssim=mean("ssim"), psnr_mask=mean("psnr_mask"),
                psnr_min=min(r["psnr"] for r in per), noise_floor=mean("floor"), satd_psnr=mean("satd_psnr"),
                satd_psnr_mask=mean("satd_psnr_mask"), rotation_deg=rot, sweep_deg=sweep, true_sweep_deg=true_sweep,
                axis_error_deg=axis_error_deg(manifest, pass_dir),
                centring=centre, window=window,
                train_s=train_s, train_wall_s=metrics["train_wall_s"], steps=metrics["train_steps"],
                stop=metrics["stop_reason"], per_frame=[round(r["psnr"], 2) for r in per])


def fmt(v, f):
    return "-" if v is None else f % v


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("passes", nargs="+", help="pass folders in the validation layout")
    ap.add_argument("--out", required=True)
    ap.add_argument("--satd", default=os.path.join(ROOT, "target", "release", "satd"))
    ap.add_argument("--set", action="append", default=[], help="satd --set override, repeatable")
    ap.add_argument("--reuse", action="store_true",
                    help="score the model already in OUT/NAME/model (trained by an earlier run) instead of training")
    ap.add_argument("--known-poses", action="store_true",
                    help="start training from the true rotations (a control: what the field can do given the poses)")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    results = []
    for p in args.passes:
        r = score_pass(args.satd, p, args.out, args.set, args.known_poses, args.reuse)
        if r is None:
            continue
        results.append(r)
        print(f"{r['pass_name']}: PSNR {r['psnr']:.2f} dB (in mask {fmt(r['psnr_mask'], '%.2f')}), SSIM {r['ssim']:.4f}, "
              f"per frame {r['per_frame']}, rotation {fmt(r['rotation_deg'], '%.3f')}°, "
              f"axis estimate {fmt(r['axis_error_deg'], '%.1f')}° off, train {r['train_s']:.1f} s",
              flush=True)
    keys = ["pass_name", "psnr", "ssim", "psnr_mask", "psnr_min", "noise_floor", "satd_psnr", "satd_psnr_mask",
            "rotation_deg", "sweep_deg", "true_sweep_deg", "axis_error_deg", "centring", "window", "train_s", "train_wall_s", "steps", "stop"]
    with open(os.path.join(args.out, "scores.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for r in results:
            w.writerow([r[k] for k in keys])
    print()
    print("| pass | PSNR | SSIM | PSNR in mask | worst frame | noise floor | rotation | sweep learned / true | axis estimate | centring | satd train |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(f"| {r['pass_name']} | {r['psnr']:.2f} | {r['ssim']:.4f} | {fmt(r['psnr_mask'], '%.2f')} | "
              f"{r['psnr_min']:.2f} | {fmt(r['noise_floor'], '%.2f')} | {fmt(r['rotation_deg'], '%.2f°')} | "
              f"{fmt(r['sweep_deg'], '%.1f')} / {fmt(r['true_sweep_deg'], '%.1f°')} | "
              f"{fmt(r['axis_error_deg'], '%.1f°')} | {fmt(None if r['centring'] is None else 100 * r['centring'], '%.1f %%')} | {r['train_s']:.1f} s |")
    if args.set:
        print("\nwith " + " ".join(f"--set '{s}'" for s in args.set))


if __name__ == "__main__":
    main()
