#!/usr/bin/env python3
"""Check that nerfstudio reads a published satd version folder as satd meant it.

    check_nerfstudio.py VERSION_DIR      (the folder holding transforms.json and frames/)

Loads the folder with nerfstudio's own dataparser and dataset, then compares what nerfstudio
holds with transforms.json and with the PNGs decoded independently: frame count, pixel values,
per-frame intrinsics, camera rotations and positions. Exit 0 when every check passes, 1 if not.

nerfstudio is not a satd dependency; run this from a venv of its own (PyPI only):

    python3 -m venv "$VENV"
    "$VENV"/bin/pip install -U pip
    "$VENV"/bin/pip install 'nerfstudio==1.1.5' 'torch==2.5.1' 'torchvision==0.20.1'
    "$VENV"/bin/python scripts/check_nerfstudio.py /path/to/version

torch is pinned because the newest torch on PyPI (2.16) has no `torch.jit.script`, which
nerfstudio 1.1.5's camera_utils uses at import time; 2.5.1 is the torch of nerfstudio 1.1.5's era.
"""
import json
import sys
from pathlib import Path

import numpy as np
from PIL import Image
from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.utils.rich_utils import CONSOLE

CONSOLE.quiet = True  # the dataparser's log lines (eval-mode=all caution, downscale) are noise here

# nerfstudio tops out at 8 bits, so even a perfect reader of a 16-bit file may be off by
# half an 8-bit step; a wrapped 16-bit value is off by up to ~1.
IMAGE_TOL = 0.5 / 255 + 1e-6
FOCAL_RTOL = 1e-6   # float32 in Cameras
ROT_TOL_DEG = 0.01  # float32 poses, and transforms.json's matrices are only near-orthonormal
POS_RTOL = 1e-5     # of the largest camera distance

# Keys nerfstudio_dataparser.py reads; anything else in transforms.json is silently ignored.
NS_FILE_KEYS = {"camera_model", "fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2",
                "distortion_params", "fisheye_crop_radius", "applied_transform", "applied_scale",
                "orientation_override", "ply_file_path", "train_filenames", "val_filenames",
                "test_filenames", "frames"}
NS_FRAME_KEYS = {"file_path", "transform_matrix", "mask_path", "depth_file_path", "k1", "k2", "k3",
                 "k4", "p1", "p2", "distortion_params"}
INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")

results = []  # (status, check, detail); WARN and INFO do not fail the run


def report(name, ok, detail):
    results.append((ok if isinstance(ok, str) else "PASS" if ok else "FAIL", name, detail))


def png_bit_depth(path):
    # Read IHDR directly so the bit depth does not depend on how Pillow names the mode.
    head = path.read_bytes()[:26]
    return head[24] if head[:8] == b"\x89PNG\r\n\x1a\n" else None


def rot_angle_deg(a, b):
    # Chord form: accurate for tiny angles, where arccos of the trace is not.
    return np.degrees(2 * np.arcsin(min(1.0, np.linalg.norm(a - b) / (2 * np.sqrt(2)))))


def main(vdir):
    meta = json.loads((vdir / "transforms.json").read_text())
    frames = {(vdir / f["file_path"]).resolve(): f for f in meta["frames"]}
    # eval_mode="all": no frame is held out; downscale_factor=1: no hunt for images_N folders.
    # Orientation, centring and scaling stay at nerfstudio's defaults, as `ns-train` would use them.
    out = NerfstudioDataParserConfig(data=vdir, eval_mode="all", downscale_factor=1).setup() \
        .get_dataparser_outputs(split="train")
    cams, n = out.cameras, len(out.image_filenames)
    report("frame count", n == len(frames), f"nerfstudio {n}, transforms.json {len(frames)}")
    # nerfstudio sorts frames by file name; pair them by path, not by position.
    ours = [frames[Path(p).resolve()] for p in out.image_filenames]

    # Pixels: nerfstudio's float image against the file's own values scaled by its bit depth.
    dataset, by_kind = InputDataset(out), {}
    for i, path in enumerate(out.image_filenames):
        path = Path(path)
        ns = dataset.get_image_float32(i).numpy()
        im = Image.open(path)
        raw = np.asarray(im)
        depth = png_bit_depth(path) or 8 * raw.dtype.itemsize
        want = raw.astype(np.float64) / (2 ** depth - 1)
        if want.ndim == 2:  # nerfstudio repeats a greyscale plane into 3 channels
            want = np.repeat(want[:, :, None], 3, axis=2)
        shape_ok = ns.shape == want.shape and ns.shape[:2] == (int(cams.height[i]), int(cams.width[i]))
        diff = float(np.abs(ns - want).max()) if ns.shape == want.shape else float("inf")
        k = by_kind.setdefault(f"{im.mode}/{raw.dtype}/{depth}-bit", [0, 1.0, 0.0, 0.0, "", True])
        k[0] += 1
        k[1], k[2] = min(k[1], float(ns.min())), max(k[2], float(ns.max()))
        if diff > k[3]:
            k[3], k[4] = diff, path.name
        k[5] &= shape_ok
    for kind, (count, lo, hi, diff, worst, shape_ok) in by_kind.items():
        ok = diff <= IMAGE_TOL and shape_ok
        why = "" if ok else ("  <- nerfstudio casts to uint8: 16-bit values wrap modulo 256"
                             if kind.endswith("16-bit") else "  <- pixel values or shape differ")
        report(f"images {kind}", ok, f"{count} files, nerfstudio range {lo:.3f}..{hi:.3f}, "
               f"max |diff| {diff:.4f} ({worst}){'' if shape_ok else ', shape != w/h'}{why}")

    # Intrinsics: satd's frame-level fl_x/fl_y/cx/cy/w/h are meant to override the file-level ones.
    def intended(f, key):
        return float(f.get(key, meta.get(key, np.nan)))
    for key, attr in zip(INTRINSICS, ("fx", "fy", "cx", "cy", "width", "height")):
        want = np.array([intended(f, key) for f in ours])
        got = getattr(cams, attr).double().numpy().reshape(-1)
        ok = bool(np.all(np.abs(got - want) <= FOCAL_RTOL * np.abs(want) + 1e-3))
        detail = f"transforms.json {want.min():.6g}..{want.max():.6g}, nerfstudio {got.min():.6g}..{got.max():.6g}"
        if not ok and np.ptp(got) == 0 and key in meta:
            detail += f"  <- nerfstudio used the file-level {key} for every frame"
        report(f"intrinsics {key}", ok, detail)

    # Geometry: nerfstudio maps c2w to T @ c2w (translation then times scale); undo it.
    T, s = out.dataparser_transform.double().numpy(), float(out.dataparser_scale)
    c2w_ns = cams.camera_to_worlds.double().numpy()
    R_back = np.einsum("ji,njk->nik", T[:, :3], c2w_ns[:, :, :3])
    t_back = np.einsum("ji,nj->ni", T[:, :3], c2w_ns[:, :, 3] / s - T[:, 3])
    c2w = np.array([f["transform_matrix"] for f in ours], dtype=np.float64)
    rot = max(rot_angle_deg(a, b) for a, b in zip(R_back, c2w[:, :3, :3]))
    report("rotations", rot <= ROT_TOL_DEG, f"max difference {rot:.2e} deg after undoing nerfstudio's transform")
    dist = np.linalg.norm(c2w[:, :3, 3], axis=1)
    pos = float(np.linalg.norm(t_back - c2w[:, :3, 3], axis=1).max())
    report("positions", pos <= POS_RTOL * dist.max(), f"max difference {pos:.2e} (cameras {dist.min():.4g}..{dist.max():.4g} from origin)")
    # OpenGL convention: a camera looks down its -z axis; satd's cameras look at the box centre.
    look = max(np.degrees(np.arccos(np.clip(-c[:3, 2] @ (-c[:3, 3]) / np.linalg.norm(c[:3, 3]), -1, 1))) for c in c2w)
    report("look at origin", look < 1.0, f"max angle between -z and the box centre {look:.3f} deg")
    # satd's box (-1..1, centred on the origin) should land inside nerfstudio's scene box.
    centre, half = (T[:, 3] * s), float(out.scene_box.aabb[1].max())
    inside = bool(np.all(np.abs(centre) <= half))
    report("box in scene box", True if inside else "WARN",
           f"satd box centre -> {np.round(centre, 4).tolist()}, half-width 1 -> {s:.3g}; nerfstudio box +-{half:g}"
           + ("" if inside else "  (nerfstudio centres on the cameras; orientation_method/center_method=none,"
                                  " auto_scale_poses=False keep satd's box)"))
    # Frame-level intrinsics are only read when the file level lacks them.
    frame_keys = NS_FRAME_KEYS | {k for k in INTRINSICS if k not in meta}
    report("keys ignored", "INFO", f"file: {sorted(set(meta) - NS_FILE_KEYS)}, frames: "
           f"{sorted({k for f in ours for k in f} - frame_keys)}")

    width = max(len(r[1]) for r in results)
    for status, name, detail in results:
        print(f"{status}  {name:<{width}}  {detail}")
    failed = [r[1] for r in results if r[0] == "FAIL"]
    print(f"\n{len(failed)} failed: {', '.join(failed)}" if failed else "\nall checks passed")
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 2 or not (Path(sys.argv[1]) / "transforms.json").is_file():
        sys.exit(__doc__)
    sys.exit(main(Path(sys.argv[1])))
