#!/usr/bin/env python3
"""Can the sweep's size be read from the frames by affine structure from motion? A measurement.

For an orthographic camera, Tomasi-Kanade factorisation of point tracks is exact: the centred
track matrix W (2F x P) has rank 3, W = M S, and the metric upgrade (rows of each frame's M
orthogonal and of equal length) gives every frame's rotation up to one common rotation and the
depth reversal. Its answer for the sweep's size rests on the foreshortening of the tracks
(x = X cos t + Z sin t: the size enters through cos t, a second-order effect at 30 degrees), so
it needs tracks good to a fraction of a pixel.

This script tracks corners of one pass's preprocessed frames (the output of `satd preprocess`:
normalised cross-correlation of 21 px patches on log-scaled frames, each track seeded in the
middle frame and followed outwards, kept only where every frame matches at NCC >= 0.9, subpixel
by a parabola through the peak), factorises them, and prints the singular values, the sweep it
gives (first frame to last) against the truth, and the mean rotation error after the best common
rotation. It is a probe, not part of satd: OpenCV, NumPy, SciPy and Astropy in a venv.

Usage:
    satd preprocess --out PRE PASS/drop/*.fits
    python3 scripts/affine_sfm_probe.py PRE PASS [PRE PASS ...]
PASS is a validation pass folder (truth/cameras.json, truth/meta.json).
"""
import json
import os
import sys

import cv2
import numpy as np
from astropy.io import fits
from scipy.spatial.transform import Rotation


def load(pre):
    names = json.load(open(os.path.join(pre, "decisions.json")))["frames"]
    names = [n for n in names if os.path.exists(os.path.join(pre, n + ".fits"))]
    ims = [np.clip(fits.getdata(os.path.join(pre, n + ".fits")).astype(np.float64), 0, None) for n in names]
    return names, ims


def log_scaled(im):
    return np.log1p(im / (np.percentile(im, 50) + 1e-9 + 0.02 * im.max())).astype(np.float32)


def tracks(ims, max_corners=300, half=10, search=12, min_ncc=0.9):
    g = [log_scaled(i) for i in ims]
    n, mid = len(g), len(g) // 2
    u8 = cv2.normalize(g[mid], None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    p0 = cv2.goodFeaturesToTrack(u8, max_corners, 0.02, 8, blockSize=7)
    if p0 is None:
        return np.zeros((n, 0, 2))
    p0 = p0[:, 0]
    h, w = g[0].shape
    margin = half + search + 1
    p0 = p0[(p0[:, 0] > margin) & (p0[:, 0] < w - margin) & (p0[:, 1] > margin) & (p0[:, 1] < h - margin)]
    P = np.full((n, len(p0), 2), np.nan)
    P[mid] = p0
    ok = np.ones(len(p0), bool)
    for order in (range(mid + 1, n), range(mid - 1, -1, -1)):
        for j in order:
            prev = j - 1 if order.step == 1 else j + 1
            for k, (x0, y0) in enumerate(P[mid]):
                if not ok[k]:
                    continue
                xi, yi = int(round(x0)), int(round(y0))
                tpl = g[mid][yi - half:yi + half + 1, xi - half:xi + half + 1]
                cx, cy = (np.round(P[prev][k] - P[mid][k]) + [xi, yi]).astype(int)
                x1, y1 = cx - half - search, cy - half - search
                if x1 < 0 or y1 < 0 or cx + half + search + 1 > w or cy + half + search + 1 > h:
                    ok[k] = False
                    continue
                r = cv2.matchTemplate(g[j][y1:cy + half + search + 1, x1:cx + half + search + 1], tpl, cv2.TM_CCOEFF_NORMED)
                _, peak, _, (mx, my) = cv2.minMaxLoc(r)
                if peak < min_ncc:
                    ok[k] = False
                    continue

                def vertex(a, b, c):
                    d = a - 2 * b + c
                    return 0.5 * (a - c) / d if d != 0 else 0.0

                dx = vertex(r[my, mx - 1], r[my, mx], r[my, mx + 1]) if 0 < mx < r.shape[1] - 1 else 0.0
                dy = vertex(r[my - 1, mx], r[my, mx], r[my + 1, mx]) if 0 < my < r.shape[0] - 1 else 0.0
                P[j][k] = [x1 + mx + dx + half + (x0 - xi), y1 + my + dy + half + (y0 - yi)]
    return P[:, ok]


def factorise(W):
    """Tomasi-Kanade with the metric upgrade; rotations (F x 3 x 3, camera rows) and the
    normalised singular values."""
    n = W.shape[0]
    Wc = W - W.mean(1, keepdims=True)
    U, s, Vt = np.linalg.svd(np.concatenate([Wc[:, :, 0], Wc[:, :, 1]], 0), full_matrices=False)
    M = U[:, :3] * np.sqrt(s[:3])
    a, b = M[:n], M[n:]

    def sym(x, y):
        return np.array([x[0] * y[0], x[0] * y[1] + x[1] * y[0], x[0] * y[2] + x[2] * y[0],
                         x[1] * y[1], x[1] * y[2] + x[2] * y[1], x[2] * y[2]])

    rows = [r for i in range(n) for r in (sym(a[i], a[i]) - sym(b[i], b[i]), sym(a[i], b[i]))]
    rows.append(sym(a[0], a[0]))
    rhs = np.zeros(len(rows))
    rhs[-1] = 1.0
    l = np.linalg.lstsq(np.array(rows), rhs, rcond=None)[0]
    L = np.array([[l[0], l[1], l[2]], [l[1], l[3], l[4]], [l[2], l[4], l[5]]])
    ev, V = np.linalg.eigh(L)
    Q = V * np.sqrt(np.clip(ev, 1e-9, None))
    out = []
    for i in range(n):
        r1, r2 = a[i] @ Q, b[i] @ Q
        r1 /= np.linalg.norm(r1)
        r2 -= r1 * (r1 @ r2)
        r2 /= np.linalg.norm(r2)
        out.append(np.stack([r1, r2, np.cross(r1, r2)]))
    return np.array(out), s[:4] / s[0]


def angle(Rm):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(Rm).as_rotvec()))


def probe(pre, pass_dir):
    names, ims = load(pre)
    cams = json.load(open(os.path.join(pass_dir, "truth", "cameras.json")))["frames"]
    meta = json.load(open(os.path.join(pass_dir, "truth", "meta.json")))["frames"]
    c2w = {m["file"].rsplit(".", 1)[0]: np.array(c["c2w_opengl"])[:3, :3] for m, c in zip(meta, cams)}
    flip = np.diag([1.0, -1.0, -1.0])  # OpenGL camera axes to image axes (u right, v down)
    truth = np.array([flip @ c2w[n].T for n in names])
    P = tracks(ims)
    label = os.path.basename(os.path.normpath(pass_dir))
    if P.shape[1] < 6:
        print(f"{label:10s} {P.shape[1]:4d} tracks: too few to factorise")
        return
    est, sv = factorise(P)
    best = np.inf
    for D in (np.eye(3), np.diag([1.0, 1.0, -1.0])):
        e = np.array([D @ r @ D for r in est])
        U, _, Vt = np.linalg.svd(sum(e[i].T @ truth[i] for i in range(len(e))))
        G = U @ Vt if np.linalg.det(U @ Vt) > 0 else U @ np.diag([1.0, 1.0, -1.0]) @ Vt
        best = min(best, np.mean([angle((e[i] @ G).T @ truth[i]) for i in range(len(e))]))
    print(f"{label:10s} {P.shape[1]:4d} tracks  singular values {np.round(sv, 3)}  "
          f"sweep {angle(est[0] @ est[-1].T):6.2f} (true {angle(truth[0] @ truth[-1].T):6.2f})  "
          f"rotation error {best:5.2f} deg")


if __name__ == "__main__":
    args = sys.argv[1:]
    if not args or len(args) % 2:
        sys.exit(__doc__)
    for pre, pass_dir in zip(args[::2], args[1::2]):
        probe(pre, pass_dir)
