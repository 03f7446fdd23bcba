#!/usr/bin/env python3
"""satd against nerfmm (the NeRF-- authors' PyTorch code) on one pass, same machine, one run.

Both tools train on the same preprocessed frames of a validation pass (the layout of
scripts/score_validation.py) and are scored the same way, by this script:
  - training-view PSNR, the metric nerfmm reports: each training frame at its learned camera
    against the frame it trained on, both as clip(x / P)^(1/2.2) with P that frame's brightest
    target pixel (peak 1), scikit-image's PSNR with data_range = 1, averaged over the frames. Each
    frame has its own peak, as satd's per-frame metrics do: the pass's glint is 100× brighter than
    its other frames, which on the pass's peak are nearly black.
    nerfmm is scored on 512 fixed random pixels of every frame (its MLP renders a whole frame in
    tens of seconds on a CPU); satd on every pixel of each frame as `satd eval` renders it after
    fitting that frame's camera with the field frozen (its 200 steps are not counted as training);
  - held-out PSNR against the clean twins (satd only: nerfmm's any-folder task cannot fit an
    unseen frame's camera), by scripts/score_validation.py's rules;
  - rotation error after the best common rotation (and the depth reversal), the same function
    for both (scripts/score_validation.py's `rotation_error`).

satd runs once per `--budgets` value (train.time_budget_s), each from scratch; its point on the
curve is that run's whole wall time. nerfmm trains for `--minutes` with its own training loop
(`train_one_epoch` of tasks/any_folder/train.py, imported unchanged), its own model, focal and pose
parameters and schedules, at `--rays` rays (rows × columns) of `--samples` samples, denormals
flushed; it is scored every `--eval-every-s` seconds of training, the scoring time not counted.
The frames it gets are satd's preprocessed frames (crop, centre, denoise, blur) of the largest
budget's run at satd's training resolution, grey in all three channels, so both fit the same images.

Writes OUT/curve.csv (tool, setting, seconds, training-view PSNR, held-out PSNR, rotation error),
OUT/summary.md (time to 20, 25 and 27.6 dB training-view PSNR for each, and the ratio) and prints it.

Setup (nothing here is needed to build or test satd; PyTorch from PyPI pulls its CUDA libraries,
about 3 GB, and runs on the CPU):
    python3 -m venv /work/venv && /work/venv/bin/pip install numpy scikit-image astropy pillow \\
        torch tensorboard tqdm imageio
    nerfmm's source: a checkout, or the bare git directory the search tool's `fetch` of
    github:ActiveVisionLab/nerfmm gives (it is exported here with `git archive`); never vendored.
    cargo build --release
    /work/venv/bin/python scripts/bench_nerfmm.py --nerfmm /work/.mirror/ActiveVisionLab+nerfmm/repo \\
        --out /tmp/peer PASS_DIR        (e.g. a pinhole pass of scripts/validation/make_suite.sh)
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
from PIL import Image
from skimage.metrics import peak_signal_noise_ratio

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
import score_validation  # noqa: E402  (the held-out scoring and the rotation error, shared)

GAMMA = 1 / 2.2
THRESHOLDS = (20.0, 25.0, 27.6)


def encode(x, peak):
    return np.clip(x / peak, 0.0, 1.0) ** GAMMA


def nerfmm_source(path, out):
    """A directory holding nerfmm's tree: `path` itself, or `path` (a bare git dir) exported."""
    if os.path.isdir(os.path.join(path, "models")):
        return path
    dest = os.path.join(out, "nerfmm-src")
    if not os.path.isdir(os.path.join(dest, "models")):
        os.makedirs(dest, exist_ok=True)
        archive = subprocess.run(["git", "--git-dir", path, "archive", "HEAD"], check=True, capture_output=True)
        subprocess.run(["tar", "-x", "-C", dest], input=archive.stdout, check=True)
    return dest


def satd_train_view_psnr(satd, model_dir, drop, work):
    """satd's training-view PSNR (see the module doc), from `satd eval` of the training frames."""
    ev = os.path.join(work, "trainview")
    subprocess.call(["rm", "-rf", ev])
    _, rc = score_validation.run([satd, "eval", os.path.join(model_dir, "model.safetensors"), *drop, "--out", ev],
                                 os.path.join(work, "eval_trainview.log"))
    if rc != 0:
        raise SystemExit(f"satd eval of the training frames failed (exit {rc}); see {work}/eval_trainview.log")
    rep = json.load(open(os.path.join(ev, "metrics.json")))
    at = lambda p: p if os.path.isabs(p) else os.path.join(ev, p)
    pairs = [(fits.getdata(at(f["render"])).astype(np.float64), fits.getdata(at(f["target"])).astype(np.float64))
             for f in rep["frames"]]
    return float(np.mean([peak_signal_noise_ratio(encode(t, t.max()), encode(r, t.max()), data_range=1.0)
                          for r, t in pairs]))


def run_satd(args, pass_dir):
    rows = []
    drop = sorted(glob.glob(os.path.join(pass_dir, "drop", "*.fits")))
    for budget in args.budgets:
        out = os.path.join(args.out, f"satd_{budget:g}s")
        os.makedirs(out, exist_ok=True)
        r = score_validation.score_pass(args.satd, pass_dir, out, [f"train.time_budget_s={budget}", *args.set])
        if r is None:
            raise SystemExit(f"satd failed at time_budget_s = {budget}")
        work = os.path.join(out, os.path.basename(os.path.normpath(pass_dir)))
        tv = satd_train_view_psnr(args.satd, os.path.join(work, "model"), drop, work)
        rows.append(dict(tool="satd", setting=f"time_budget_s={budget:g}", seconds=r["train_s"], train_view_psnr=tv,
                         heldout_psnr=r["psnr"], rotation_deg=r["rotation_deg"], model=os.path.join(work, "model")))
        print(f"satd  budget {budget:6.1f} s: {r['train_s']:6.1f} s wall, training views {tv:5.2f} dB, "
              f"held-out {r['psnr']:5.2f} dB, rotation {r['rotation_deg']:.2f} deg", flush=True)
    return rows


def nerfmm_frames(model_dir, size):
    """satd's preprocessed training frames (16-bit linear PNGs) at `size`², by area, with names."""
    cams = json.load(open(os.path.join(model_dir, "cameras.json")))
    names = [e["name"] for e in cams["frames"] if not e.get("heldout")]
    imgs = []
    for n in names:
        im = Image.open(os.path.join(model_dir, "frames", n + ".png"))
        a = np.asarray(im, dtype=np.float64)
        imgs.append(np.asarray(Image.fromarray(a.astype(np.float32)).resize((size, size), Image.BOX)))
    return names, np.stack([encode(i, float(i.max())) for i in imgs]).astype(np.float32)


def run_nerfmm(args, pass_dir, model_dir, size):
    src = nerfmm_source(args.nerfmm, args.out)
    sys.path.insert(0, src)
    sys.argv = ["train.py", "--train_rand_rows", str(args.rays[0]), "--train_rand_cols", str(args.rays[1]),
                "--num_sample", str(args.samples), "--rand_seed", str(args.seed)]
    import torch
    torch.set_flush_denormal(True)
    torch.set_num_threads(args.threads)
    import importlib.util
    spec = importlib.util.spec_from_file_location("nerfmm_train", os.path.join(src, "tasks", "any_folder", "train.py"))
    tr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tr)
    nargs = tr.parse_args()
    tr.set_randomness(nargs)

    names, imgs = nerfmm_frames(model_dir, size)
    # What a render of empty sky scores: the floor every figure must clear to mean anything (the
    # object covers a small part of each frame, so an all-black render already scores well).
    empty = float(np.mean([peak_signal_noise_ratio(i.astype(np.float64), np.zeros(i.shape), data_range=1.0)
                           for i in imgs]))
    scene = argparse.Namespace(imgs=torch.from_numpy(np.repeat(imgs[..., None], 3, axis=-1)), N_imgs=len(names),
                               H=size, W=size, near=0.0, far=1.0)
    dev = torch.device("cpu")
    pos_in = (2 * nargs.pos_enc_levels + int(nargs.pos_enc_inc_in)) * 3
    dir_in = (2 * nargs.dir_enc_levels + int(nargs.dir_enc_inc_in)) * 3 if nargs.use_dir_enc else 0
    model = tr.OfficialNerf(pos_in, dir_in, nargs.hidden_dims)
    focal = tr.LearnFocal(size, size, nargs.learn_focal, nargs.fx_only, order=nargs.focal_order)
    poses = tr.LearnPose(len(names), nargs.learn_R, nargs.learn_t, None)
    opt = [torch.optim.Adam(m.parameters(), lr=lr) for m, lr in
           ((model, nargs.nerf_lr), (focal, nargs.focal_lr), (poses, nargs.pose_lr))]
    sched = [torch.optim.lr_scheduler.MultiStepLR(o, milestones=ms, gamma=g) for o, ms, g in
             zip(opt, (nargs.nerf_milestones, nargs.focal_milestones, nargs.pose_milestones),
                 (nargs.nerf_lr_gamma, nargs.focal_lr_gamma, nargs.pose_lr_gamma))]

    rng = np.random.default_rng(args.seed)
    pix = [rng.choice(size * size, 512, replace=False) for _ in names]

    def score():
        model.eval()
        psnrs = []
        with torch.no_grad():
            fxfy = focal(0)
            dirs = tr.comp_ray_dir_cam_fxfy(size, size, fxfy[0], fxfy[1]).reshape(-1, 3)
            t_vals = torch.linspace(0.0, 1.0, nargs.num_sample)
            for i, p in enumerate(pix):
                sel = dirs[torch.from_numpy(p)].reshape(16, 32, 3)
                res = tr.model_render_image(poses(i), sel, t_vals, 0.0, 1.0, size, size, fxfy, model, False, 0.0,
                                            nargs, torch.sigmoid)
                render = res["rgb"].reshape(-1, 3).mean(dim=1).numpy().astype(np.float64)
                target = imgs[i].reshape(-1)[p].astype(np.float64)
                psnrs.append(peak_signal_noise_ratio(target, np.clip(render, 0, 1), data_range=1.0))
        model.train()
        cams = {"frames": [{"name": n, "rotation_body_to_camera":
                            (np.diag([1.0, -1.0, -1.0]) @ poses(i).detach().numpy()[:3, :3].T).tolist()}
                           for i, n in enumerate(names)]}
        d = os.path.join(args.out, "nerfmm")
        os.makedirs(d, exist_ok=True)
        json.dump(cams, open(os.path.join(d, "cameras.json"), "w"))
        return float(np.mean(psnrs)), score_validation.rotation_error(d, pass_dir), float(fxfy[0])

    rows, trained, next_eval, epoch = [], 0.0, args.eval_every_s, 0
    while trained < args.minutes * 60:
        t0 = time.time()
        tr.train_one_epoch(scene, *opt, model, focal, poses, dev, nargs, torch.sigmoid)
        for s in sched:
            s.step()
        trained += time.time() - t0
        epoch += 1
        if trained >= next_eval or trained >= args.minutes * 60:
            next_eval += args.eval_every_s
            psnr, rot, fx = score()
            rows.append(dict(tool="nerfmm", setting=f"epoch={epoch}", seconds=trained, train_view_psnr=psnr,
                             heldout_psnr=None, rotation_deg=rot, model=f"focal {fx:.1f} px"))
            print(f"nerfmm epoch {epoch:5d}: {trained:7.1f} s trained, training views {psnr:5.2f} dB, "
                  f"rotation {rot:.2f} deg, focal {fx:.1f} px", flush=True)
    return rows, empty


def first_reach(rows, tool, db):
    hit = [r["seconds"] for r in rows if r["tool"] == tool and r["train_view_psnr"] >= db]
    return min(hit) if hit else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("pass_dir")
    ap.add_argument("--out", required=True)
    ap.add_argument("--nerfmm", required=True, help="nerfmm checkout or bare git directory")
    ap.add_argument("--satd", default=os.path.join(ROOT, "target", "release", "satd"))
    ap.add_argument("--budgets", default="6,12,24,60", help="satd train.time_budget_s values")
    ap.add_argument("--set", action="append", default=[], help="extra satd --set for every run")
    ap.add_argument("--minutes", type=float, default=20.0, help="nerfmm training time")
    ap.add_argument("--rays", default="16x16", help="nerfmm rays per step, rows x columns")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--eval-every-s", type=float, default=120.0)
    ap.add_argument("--threads", type=int, default=2)
    # With nerfmm's own default seed (17), and with 2, it stays an empty render on fs30p: 15.5 dB,
    # flat for 6 minutes, its poses unmoved. With seed 1 it learns (22.5 dB after 33 s, 24.9 after
    # 63 s).
    ap.add_argument("--seed", type=int, default=1, help="nerfmm's seed (and its pixel sample's)")
    args = ap.parse_args()
    args.budgets = [float(b) for b in args.budgets.split(",")]
    args.rays = [int(v) for v in args.rays.split("x")]
    os.makedirs(args.out, exist_ok=True)

    rows = run_satd(args, args.pass_dir)
    largest = max(rows, key=lambda r: float(r["setting"].split("=")[1]))
    size = json.load(open(os.path.join(largest["model"], "cameras.json")))["width"]
    size = min(size, 96) if size else 96
    nerfmm_rows, empty = run_nerfmm(args, args.pass_dir, largest["model"], size)
    rows += nerfmm_rows

    with open(os.path.join(args.out, "curve.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["tool", "setting", "seconds", "train_view_psnr", "heldout_psnr",
                                          "rotation_deg", "model"])
        w.writeheader()
        w.writerows(rows)
    lines = [f"pass `{os.path.basename(os.path.normpath(args.pass_dir))}`, training views at {size}², "
             f"nerfmm {args.rays[0]}×{args.rays[1]} rays × {args.samples} samples, {args.minutes:g} min", "",
             "| training-view PSNR | satd | nerfmm | ratio |", "|---|---:|---:|---:|"]
    for db in THRESHOLDS:
        s, n = first_reach(rows, "satd", db), first_reach(rows, "nerfmm", db)
        ratio = f"{n / s:.0f}×" if s and n else "-"
        fmt = lambda v: "not reached" if v is None else f"{v:.1f} s"
        lines.append(f"| {db:g} dB | {fmt(s)} | {fmt(n)} | {ratio} |")
    best = {t: max((r for r in rows if r["tool"] == t), key=lambda r: r["seconds"]) for t in ("satd", "nerfmm")}
    lines += ["", "| at its longest run | seconds | training views | held-out | rotation |", "|---|---:|---:|---:|---:|"]
    for t, r in best.items():
        ho = "-" if r["heldout_psnr"] is None else f"{r['heldout_psnr']:.2f} dB"
        lines.append(f"| {t} ({r['setting']}) | {r['seconds']:.1f} | {r['train_view_psnr']:.2f} dB | {ho} | "
                     f"{r['rotation_deg']:.2f}° |")
    lines += ["", f"An empty (all-black) render scores {empty:.2f} dB training-view PSNR on these frames."]
    text = "\n".join(lines) + "\n"
    open(os.path.join(args.out, "summary.md"), "w").write(text)
    print(text)


if __name__ == "__main__":
    main()
