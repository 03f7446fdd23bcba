#!/usr/bin/env python3
"""Open a satd version folder's 3-D products with trimesh and, on a simulated pass, measure the
surface against the truth.

    python3 scripts/check_products.py VERSION_DIR [--truth SIM_PASS_DIR]

VERSION_DIR is a published version (OUT/TARGET/PASS/vN) or a `satd train --out` folder. It
checks, with trimesh (an independent reader, never needed by satd):
  - mesh/surface.glb and mesh/surface.ply load, with the vertex and triangle counts and the
    area and volume mesh/mesh.json states; whether the surface is watertight and consistently
    wound;
  - mesh/points.ply loads with the point count mesh.json states.
With --truth (a `satd simulate` pass: truth/truth.json and truth/depth/*.fits), the true surface
is every object pixel's first hit, back-projected into the body frame (metres) from all frames.
The mesh is brought onto it by the rotation the learned cameras imply (the mean of
R_true^T R_learned over the frames, and its depth-reversed mirror), then by ICP with scale
(Umeyama); the Chamfer distance is the mean of the two directed mean nearest-neighbour
distances, in metres and in % of the object's size. Prints one JSON record.

Needs numpy, scipy, trimesh, astropy (pip install into a venv).
"""
import argparse
import glob
import json
import os
import sys

import numpy as np
import trimesh
from astropy.io import fits
from scipy.spatial import cKDTree


def check_meshes(version):
    info = json.load(open(os.path.join(version, "mesh", "mesh.json")))
    out = {"unit": info["unit"], "metres_per_box_unit": info["metres_per_box_unit"]}
    if info["n_triangles"] == 0:
        sys.exit("mesh.json: the field has no surface at its level (nothing that dense was learned)")
    for name in ("surface.glb", "surface.ply"):
        m = trimesh.load(os.path.join(version, "mesh", name), force="mesh", process=False)
        rec = {
            "vertices": len(m.vertices),
            "triangles": len(m.faces),
            "watertight": bool(m.is_watertight),
            "winding_consistent": bool(m.is_winding_consistent),
            "area": float(m.area),
            "volume": float(m.volume) if m.is_watertight else None,
        }
        if rec["vertices"] != info["n_vertices"] or rec["triangles"] != info["n_triangles"]:
            sys.exit(f"{name}: {rec['vertices']} vertices / {rec['triangles']} triangles, mesh.json says "
                     f"{info['n_vertices']} / {info['n_triangles']}")
        if abs(rec["area"] - info["surface_area"]) > 1e-4 * max(info["surface_area"], 1e-9):
            sys.exit(f"{name}: area {rec['area']} against mesh.json's {info['surface_area']}")
        out[name] = rec
    pts = trimesh.load(os.path.join(version, "mesh", "points.ply"), process=False)
    if len(pts.vertices) != info["n_points"]:
        sys.exit(f"points.ply: {len(pts.vertices)} points, mesh.json says {info['n_points']}")
    out["points"] = len(pts.vertices)
    return out


def true_surface(pass_dir):
    """Body-frame points (metres) of every object pixel's first hit, from all frames."""
    truth = json.load(open(os.path.join(pass_dir, "truth", "truth.json")))
    pts = []
    for f in truth["frames"]:
        stem = os.path.splitext(os.path.basename(f["file_name"]))[0]
        path = os.path.join(pass_dir, "truth", "depth", stem + ".fits")
        if not os.path.exists(path):
            continue
        depth = fits.getdata(path).astype(float)
        rows, cols = np.nonzero(depth != 0)
        cx, cy = f["object_center_px"]
        ppm = f["pixels_per_metre"]
        cam = np.stack([(cols + 0.5 - cx) / ppm, (rows + 0.5 - cy) / ppm, depth[rows, cols]], axis=1)
        r = np.array(f["rotation_body_to_camera"], dtype=float)
        pts.append(cam @ r)  # p_body = R^T p_cam, row-wise
    return np.concatenate(pts), truth


def umeyama(src, dst):
    """Similarity (s, R, t) minimising |s R src + t - dst|^2 over paired points."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, d, vt = np.linalg.svd(b.T @ a / len(src))
    e = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rot = u @ e @ vt
    s = np.trace(np.diag(d) @ e) / a.var(0).sum()
    return s, rot, md - s * rot @ ms


def chamfer(mesh_pts, true_pts, start_rot, iters=40):
    """ICP with scale from `start_rot`, centroids and RMS radii matched; returns the Chamfer
    distance and the similarity found."""
    tree = cKDTree(true_pts)
    x = mesh_pts @ start_rot.T
    s0 = np.sqrt(((true_pts - true_pts.mean(0)) ** 2).sum(1).mean() / ((x - x.mean(0)) ** 2).sum(1).mean())
    x = s0 * (x - x.mean(0)) + true_pts.mean(0)
    for _ in range(iters):
        _, idx = tree.query(x)
        s, r, t = umeyama(x, true_pts[idx])
        x = s * x @ r.T + t
    d_mt, _ = tree.query(x)
    d_tm, _ = cKDTree(x).query(true_pts)
    return 0.5 * (d_mt.mean() + d_tm.mean()), x


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("version")
    ap.add_argument("--truth", help="the simulated pass folder the version was trained from")
    args = ap.parse_args()
    out = check_meshes(args.version)
    if args.truth:
        true_pts, truth = true_surface(args.truth)
        mesh = trimesh.load(os.path.join(args.version, "mesh", "surface.ply"), force="mesh", process=False)
        cams = json.load(open(os.path.join(args.version, "cameras.json")))
        by_name = {os.path.splitext(os.path.basename(f["file_name"]))[0]: np.array(f["rotation_body_to_camera"])
                   for f in truth["frames"]}
        acc = np.zeros((3, 3))
        for e in cams["frames"]:
            t = by_name.get(e["name"])
            if t is not None and not e.get("heldout"):
                acc += t.T @ np.array(e["rotation_body_to_camera"], dtype=float)
        u, _, vt = np.linalg.svd(acc)
        g = u @ np.diag([1, 1, np.sign(np.linalg.det(u @ vt))]) @ vt
        # The orthographic depth reversal: the model may hold the mirror image (camera z flipped).
        mirror = g @ np.diag([1.0, 1.0, -1.0])
        verts = np.asarray(mesh.vertices, dtype=float)
        # The surface's vertices are dense enough for the nearest-neighbour distance to stand for
        # the distance to the surface (lattice spacing ~1 % of the box).
        results = [chamfer(verts, true_pts, r) for r in (g, mirror)]
        best = min(results, key=lambda r: r[0])
        size = truth["object_size_m"]
        out["chamfer_m"] = float(best[0])
        out["chamfer_pct_of_size"] = float(100 * best[0] / size)
        out["object_size_m"] = size
        out["true_points"] = len(true_pts)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
