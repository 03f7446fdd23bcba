#!/usr/bin/env python3
"""Render one satellite pass with Mitsuba 3 for satd's independent validation suite.

What it does
    Builds a physically based Mitsuba scene for a named geometry ("boxwing", "cylwing" or
    "flatsat"), then renders 32 frames along a single linear pass: the along-track aspect angle
    sweeps S degrees around a centre angle at a fixed cross-track angle, with the sun and the
    attitude fixed in the body frame.  Per frame it writes the (mono) radiance, the depth (metres,
    distance from the camera plane along the view axis), the coverage alpha and the object mask, and
    a part label at the pixel centre.  The camera is orthographic (as in the b30/b60 passes) or a
    pinhole with a stated field of view.  The output folder is what `make_pass.py` turns into a
    pass (drop/, heldout/, truth/), in the layout of the b30/b60 validation passes.

    The sun is placed so that the solar panels mirror it toward the telescope at one frame of the
    pass (`--glint-frame`), a little off exact specular (`--glint-deg`), so the brightest object
    pixel varies by one to three orders of magnitude along the pass while the bus stays dim.

Output (OUT/)
    cameras.json   poses (c2w in OpenGL axes, u right, v down) and the pixel-to-ray model of all
                   frames, the sun, the scene description and every render parameter
    arrays.npz     radiance, depth, mask, alpha (32 x H x W) and part (int16 label at pixel centre:
                   -1 background, else an index into cameras.json "parts")
    timing.json    seconds per frame
    images/NNN.png 8-bit preview of each frame's radiance (gamma 2.2, white = the pass maximum)
    assets/        the meshes (PLY) and textures the scene loads

How to run
    DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1 \\
      /work/venv/bin/python scripts/validation/render_pass.py \\
        --geometry boxwing --camera orthographic --sweep 30 --centre -5 --cross 20 \\
        --glint-frame 22 --seed 301 --out /work/valdata/renders/bw30

    The render is single-threaded (Dr.Jit thread count 1) so that the output is bit-reproducible
    for a given seed.  A 32-frame pass takes about 1-2 minutes on one core.  The folder is written
    to OUT.tmp and renamed to OUT at the end, so an existing OUT is always a complete render.
"""

import argparse
import json
import os
import shutil
import sys
import time

import numpy as np

LLVM_DEFAULT = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"
# Dr.Jit reads DRJIT_LIBLLVM_PATH when the module is imported; set the Debian path if the caller
# did not, because without it only the scalar variant works (6x slower).
os.environ.setdefault("DRJIT_LIBLLVM_PATH", LLVM_DEFAULT)

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

VARIANT = "llvm_ad_mono"
N_FRAMES = 32
SUN_IRRADIANCE = 3.0  # same units as b30: a diffuse albedo-0.55 face lit head-on gives ~0.5
CAM_DIST_ORTHO = 20.0  # metres; only sets where the orthographic rays start (b30 used 20 m)
NEAR_CLIP = 0.01
PANEL_ALPHA = 0.05  # GGX roughness of the solar cells' cover glass / conductor
MLI_ALPHA = 0.3  # rougher, crinkled foil

# Geometry-specific constants.  The default geometry seed fixes the crinkles of the MLI and the
# whip's angle, so that every pass of one geometry shows the same object.
GEOM_SEED = {"boxwing": 11, "cylwing": 22, "flatsat": 33}


# --------------------------------------------------------------------------------------------
# Small vector helpers (numpy, float64)
# --------------------------------------------------------------------------------------------

def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def rotate(v, axis, angle_rad):
    """Rodrigues rotation of vector v about a unit axis."""
    k = unit(axis)
    v = np.asarray(v, dtype=np.float64)
    return (v * np.cos(angle_rad) + np.cross(k, v) * np.sin(angle_rad)
            + k * np.dot(k, v) * (1.0 - np.cos(angle_rad)))


def view_dir(theta_deg, cross_deg):
    """Unit vector from the object toward the telescope in the body frame.

    Body frame as in b30: +x along track, +y cross track (wing axis), +z nadir.  theta is the
    along-track aspect angle, cross the fixed cross-track angle; theta = cross = 0 looks straight
    up from the ground (the camera sits on +z)."""
    t, c = np.radians(theta_deg), np.radians(cross_deg)
    return np.array([np.cos(c) * np.sin(t), np.sin(c), np.cos(c) * np.cos(t)])


def frame_matrix(a, b, n, centre, scale=(1.0, 1.0, 1.0)):
    """4x4 to_world whose local x, y, z axes map to a*sx, b*sy, n*sz, origin at centre."""
    m = np.eye(4)
    m[:3, 0] = np.asarray(a) * scale[0]
    m[:3, 1] = np.asarray(b) * scale[1]
    m[:3, 2] = np.asarray(n) * scale[2]
    m[:3, 3] = centre
    return m


def T(m):
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def c2w_opengl(view, target, dist, roll_deg):
    """Camera-to-world in OpenGL axes (x right, y up, z toward the viewer).

    The up hint is body +x (along track), rolled about the line of sight by roll_deg, which is
    b30's convention (its c2w_opengl columns reproduce exactly with this)."""
    z = unit(view)
    up_hint = rotate(np.array([1.0, 0.0, 0.0]), z, np.radians(roll_deg))
    right = unit(np.cross(up_hint, z))
    up = np.cross(z, right)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = right, up, z
    m[:3, 3] = np.asarray(target) + dist * z
    return m


def opengl_to_mitsuba(c2w):
    """Mitsuba cameras look along +z with +x to the left: negate the x and z columns."""
    m = c2w.copy()
    m[:3, 0] *= -1.0
    m[:3, 2] *= -1.0
    return m


# --------------------------------------------------------------------------------------------
# Meshes written as PLY (Mitsuba loads them with the "ply" plugin)
# --------------------------------------------------------------------------------------------

def write_ply(path, verts, faces):
    """Binary little-endian PLY with float32 positions and uint8-counted int32 triangles."""
    verts = np.asarray(verts, dtype="<f4")
    faces = np.asarray(faces, dtype="<i4")
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", 3)])
    rec["n"] = 3
    rec["i"] = faces
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(verts.tobytes())
        f.write(rec.tobytes())


def grid_faces(nu, nv, offset=0):
    """Triangles of an nu x nv vertex grid, wound so that the normal is du x dv."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    a = (i * nv + j).ravel() + offset
    b = ((i + 1) * nv + j).ravel() + offset
    c = ((i + 1) * nv + j + 1).ravel() + offset
    d = (i * nv + j + 1).ravel() + offset
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def crinkle_field(rng, n_waves=14, wl_range=(0.12, 0.45)):
    """A smooth random height field h(s, t) (metres in, unit amplitude out): a sum of plane waves.

    Deterministic given rng; used to crinkle MLI blankets so that their highlight breaks up."""
    k = rng.uniform(2 * np.pi / wl_range[1], 2 * np.pi / wl_range[0], n_waves)
    ang = rng.uniform(0, 2 * np.pi, n_waves)
    ph = rng.uniform(0, 2 * np.pi, n_waves)
    amp = rng.uniform(0.5, 1.0, n_waves)
    amp /= np.sqrt(np.sum(amp ** 2) / 2)

    def h(s, t):
        out = np.zeros_like(s)
        for kk, aa, pp, am in zip(k, ang, ph, amp):
            out += am * np.sin(kk * (np.cos(aa) * s + np.sin(aa) * t) + pp)
        return out
    return h


def box_face(centre, a, b, n, ha, hb, rng=None, amp=0.0, step=0.025):
    """One face of a box: a grid on centre + s*a + t*b (|s| <= ha, |t| <= hb), normal n = a x b.

    With amp > 0 the face bulges and crinkles along n (MLI blanket), with the displacement going
    to zero at the edges so that neighbouring faces still meet without cracks."""
    nu = max(2, int(np.ceil(2 * ha / step)) + 1)
    nv = max(2, int(np.ceil(2 * hb / step)) + 1)
    s, t = np.meshgrid(np.linspace(-ha, ha, nu), np.linspace(-hb, hb, nv), indexing="ij")
    disp = np.zeros_like(s)
    if amp > 0:
        h = crinkle_field(rng)
        window = np.sqrt(np.clip(np.cos(0.5 * np.pi * s / ha) * np.cos(0.5 * np.pi * t / hb), 0, 1))
        disp = amp * window * (0.6 + 0.4 * h(s, t))  # outward pillow plus crinkles
    p = (np.asarray(centre)[None, None, :] + s[..., None] * a + t[..., None] * b
         + disp[..., None] * n)
    return p.reshape(-1, 3), grid_faces(nu, nv)


def box_faces(centre, half, rng=None, amp=0.0):
    """The six faces of an axis-aligned box, keyed by '+x', '-x', ..., each (verts, faces).

    Each face has its own vertices so that smooth vertex normals do not round the box's edges."""
    c = np.asarray(centre, dtype=np.float64)
    hx, hy, hz = half
    ex, ey, ez = np.eye(3)
    spec = {
        "+x": (c + hx * ex, ey, ez, ex, hy, hz), "-x": (c - hx * ex, ez, ey, -ex, hz, hy),
        "+y": (c + hy * ey, ez, ex, ey, hz, hx), "-y": (c - hy * ey, ex, ez, -ey, hx, hz),
        "+z": (c + hz * ez, ex, ey, ez, hx, hy), "-z": (c - hz * ez, ey, ex, -ez, hy, hx),
    }
    return {k: box_face(fc, a, b, n, ha, hb, rng, amp) for k, (fc, a, b, n, ha, hb) in spec.items()}


def merge(meshes):
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def dish_mesh(radius, focal, n_r=18, n_phi=64):
    """Paraboloid z = r^2 / (4 f) in the dish's own frame (opening toward +z), as a shell."""
    r = np.linspace(0.0, radius, n_r + 1)[1:]
    phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    rr, pp = np.meshgrid(r, phi, indexing="ij")
    ring = np.stack([rr * np.cos(pp), rr * np.sin(pp), rr ** 2 / (4 * focal)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0.0, 0.0, 0.0]], ring])
    faces = []
    for j in range(n_phi):  # the cap fan around the vertex
        faces.append([0, 1 + j, 1 + (j + 1) % n_phi])
    for i in range(n_r - 1):
        for j in range(n_phi):
            a = 1 + i * n_phi + j
            b = 1 + i * n_phi + (j + 1) % n_phi
            c = 1 + (i + 1) * n_phi + (j + 1) % n_phi
            d = 1 + (i + 1) * n_phi + j
            faces += [[a, d, c], [a, c, b]]
    return verts, np.array(faces)


def transform_points(m, p):
    p = np.asarray(p, dtype=np.float64)
    return p @ m[:3, :3].T + m[:3, 3]


def cell_texture(n_short, n_long, px_per_cell=24, gap_px=2, cell=0.6, gap=0.25):
    """Specular-reflectance map of a solar panel: n_short x n_long cells with dimmer gaps.

    Row axis = the panel's long axis (texture v), column axis = short axis (texture u)."""
    h, w = n_long * px_per_cell, n_short * px_per_cell
    tex = np.full((h, w), cell, dtype=np.float32)
    for k in range(n_long + 1):
        tex[max(0, k * px_per_cell - gap_px // 2): k * px_per_cell + gap_px // 2 + 1, :] = gap
    for k in range(n_short + 1):
        tex[:, max(0, k * px_per_cell - gap_px // 2): k * px_per_cell + gap_px // 2 + 1] = gap
    return tex


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------

def diffuse(albedo):
    return {"type": "diffuse", "reflectance": {"type": "uniform", "value": float(albedo)}}


def twosided(bsdf):
    return {"type": "twosided", "bsdf": bsdf}


def mli(material, alpha=MLI_ALPHA, scale=1.0):
    return {"type": "roughconductor", "material": material, "distribution": "ggx",
            "alpha": float(alpha), "specular_reflectance": {"type": "uniform", "value": float(scale)}}


def panel_bsdf(texture):
    # The texture goes in as an in-memory Bitmap: Bitmap.write() to EXR deadlocks with Dr.Jit's
    # thread count at 1.  "raw" keeps the stored values linear.
    return {"type": "roughconductor", "material": "Al", "distribution": "ggx",
            "alpha": PANEL_ALPHA,
            "specular_reflectance": {"type": "bitmap", "bitmap": mi.Bitmap(texture), "raw": True,
                                     "filter_type": "bilinear"}}


def panel_texture(assets, name, n_short, n_long):
    """The cell texture, also saved as an 8-bit PNG under assets/ for the record."""
    from PIL import Image
    tex = cell_texture(n_short, n_long)
    Image.fromarray((tex * 255 + 0.5).astype(np.uint8)).save(os.path.join(assets, name + ".png"))
    return tex


# --------------------------------------------------------------------------------------------
# Geometry builders.  Each returns (shapes, parts, points, description):
#   shapes: name -> Mitsuba shape dict; parts: name -> role ("bus", "panel", "boom", "antenna",
#   "dish", "panel_back"); points: N x 3 body-frame points that bound the object (for framing);
#   description: JSON-able dimensions and materials.
# --------------------------------------------------------------------------------------------

def add_panel(shapes, parts, points, assets, name, centre, n, half_short, half_long, tex,
              thickness=0.03, back_albedo=0.2):
    """A solar panel: a reflecting front rectangle on a thin diffuse slab.

    The long axis is body +y projected into the panel plane (the panel turns about its boom);
    the front faces n."""
    n = unit(n)
    a_long = unit(np.array([0.0, 1.0, 0.0]) - n[1] * n)
    a_short = np.cross(a_long, n)
    centre = np.asarray(centre, dtype=np.float64)
    front = frame_matrix(a_short, a_long, n, centre, (half_short, half_long, 1.0))
    shapes[name] = {"type": "rectangle", "to_world": T(front), "bsdf": panel_bsdf(tex)}
    parts[name] = "panel"
    slab_c = centre - n * (thickness / 2 + 1e-3)
    slab = frame_matrix(a_short, a_long, n, slab_c, (half_short, half_long, thickness / 2))
    v, f = merge(list(box_faces((0, 0, 0), (1, 1, 1)).values()))
    path = os.path.join(assets, name + "_back.ply")
    write_ply(path, transform_points(slab, v), f)
    shapes[name + "_back"] = {"type": "ply", "filename": path, "face_normals": True,
                              "bsdf": diffuse(back_albedo)}
    parts[name + "_back"] = "panel_back"
    corners = [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    points.append(transform_points(slab, corners))
    return {"centre_m": centre.tolist(), "normal_body": n.tolist(),
            "long_axis_body": a_long.tolist(), "half_m": [half_short, half_long, thickness / 2]}


def add_cylinder(shapes, parts, points, name, role, p0, p1, radius, bsdf, caps=None):
    """A tube from p0 to p1; caps = (bsdf0, bsdf1) closes it with disks."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    shapes[name] = {"type": "cylinder", "p0": p0.tolist(), "p1": p1.tolist(),
                    "radius": float(radius), "bsdf": bsdf}
    parts[name] = role
    axis = unit(p1 - p0)
    tmp = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = unit(np.cross(axis, tmp))
    e2 = np.cross(axis, e1)
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ring = radius * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
    points.append(np.concatenate([p0 + ring, p1 + ring]))
    if caps:
        for k, (pc, sgn, bsdf_c) in enumerate([(p0, -1.0, caps[0]), (p1, 1.0, caps[1])]):
            n = sgn * axis
            a = e1 if sgn > 0 else e2
            b = np.cross(n, a)
            shapes[f"{name}_cap{k}"] = {"type": "disk", "to_world": T(frame_matrix(a, b, n, pc, (radius, radius, 1))),
                                        "bsdf": bsdf_c}
            parts[f"{name}_cap{k}"] = role


def add_dish(shapes, parts, points, assets, name, base, axis, radius, focal, albedo=0.7):
    """A parabolic dish on a mast: base = mast foot on the bus, axis = boresight (unit)."""
    axis = unit(axis)
    mast_len = 0.18
    vertex = np.asarray(base, dtype=np.float64) + axis * mast_len
    add_cylinder(shapes, parts, points, name + "_mast", "dish", base, vertex, 0.035, diffuse(0.35))
    tmp = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = unit(np.cross(axis, tmp))
    e2 = np.cross(axis, e1)
    m = frame_matrix(e1, e2, axis, vertex)
    v, f = dish_mesh(radius, focal)
    path = os.path.join(assets, name + ".ply")
    write_ply(path, v, f)
    shapes[name] = {"type": "ply", "filename": path, "to_world": T(m), "face_normals": False,
                    "bsdf": twosided(diffuse(albedo))}
    parts[name] = "dish"
    points.append(transform_points(m, v[:: max(1, len(v) // 200)]))
    # the feed: a thin rod from the dish vertex to the focus, with a small horn
    add_cylinder(shapes, parts, points, name + "_feed", "dish", vertex + axis * 0.005,
                 vertex + axis * focal, 0.015, diffuse(0.5))
    shapes[name + "_horn"] = {"type": "sphere", "center": (vertex + axis * focal).tolist(),
                              "radius": 0.04, "bsdf": diffuse(0.5)}
    parts[name + "_horn"] = "dish"
    return {"vertex_m": vertex.tolist(), "boresight_body": axis.tolist(), "radius_m": radius,
            "focal_m": focal, "material": f"twosided diffuse {albedo}"}


def add_box_mesh(shapes, parts, points, assets, name, centre, half, face_bsdfs, rng, amp):
    """A box from per-face meshes; face_bsdfs maps a face group name -> (faces, bsdf, crinkled)."""
    faces = box_faces(centre, half, rng, amp)
    flat = box_faces(centre, half)
    desc = {}
    for group, (keys, bsdf, crinkled) in face_bsdfs.items():
        v, f = merge([(faces if crinkled else flat)[k] for k in keys])
        path = os.path.join(assets, f"{name}_{group}.ply")
        write_ply(path, v, f)
        shapes[f"{name}_{group}"] = {"type": "ply", "filename": path, "face_normals": not crinkled,
                                     "bsdf": bsdf}
        parts[f"{name}_{group}"] = "bus"
        points.append(v[:: max(1, len(v) // 400)])
        desc[group] = keys
    c, h = np.asarray(centre), np.asarray(half)
    points.append(np.array([c + h * np.array([sx, sy, sz]) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]))
    return desc


def build_boxwing(n_panel, assets, geom_seed):
    """Box bus in gold MLI with a white nadir deck, two wings on booms, a parabolic dish."""
    rng = np.random.default_rng(geom_seed)
    shapes, parts, points = {}, {}, []
    half = (0.85, 0.75, 0.75)
    add_box_mesh(shapes, parts, points, assets, "bus", (0, 0, 0), half, {
        "mli": (["+x", "-x", "+y", "-y", "-z"], mli("Au", MLI_ALPHA, 0.9), True),
        "deck": (["+z"], diffuse(0.5), False),
    }, rng, amp=0.012)
    tex = panel_texture(assets, "cells_boxwing", 4, 10)
    wings = {}
    boom_end, hs, hl = 1.05, 0.55, 1.15
    for side, sgn in (("pos", 1.0), ("neg", -1.0)):
        add_cylinder(shapes, parts, points, f"boom_{side}", "boom", (0, sgn * half[1], 0),
                     (0, sgn * (boom_end + 0.02), 0), 0.035, diffuse(0.3))
        wings[side] = add_panel(shapes, parts, points, assets, f"wing_{side}", (0, sgn * (boom_end + hl), 0),
                                n_panel, hs, hl, tex)
    dish = add_dish(shapes, parts, points, assets, "dish", (0.35, -0.2, half[2]),
                    unit([0.25, 0.1, 1.0]), 0.42, 0.32)
    desc = {
        "frame": "+x along-track, +y cross-track (wing axis), +z nadir; boxwing: box bus, wings on +y and -y booms, dish on the nadir deck",
        "bus_half_m": list(half),
        "wing_half_m": [hs, hl, 0.015],
        "wing_center_y_m": boom_end + hl,
        "wings": wings,
        "dish": dish,
        "materials": {
            "bus sides and zenith": f"crinkled MLI: roughconductor Au ggx alpha={MLI_ALPHA} x0.9, 12 mm pillow + crinkles",
            "bus nadir deck": "diffuse 0.5",
            "wing front": f"roughconductor Al ggx alpha={PANEL_ALPHA}, cell texture 0.6 (gaps 0.25), 4x10 cells",
            "wing back": "diffuse 0.2",
            "boom": "diffuse 0.3",
            "dish": "twosided diffuse 0.7, mast 0.35, feed 0.5",
        },
    }
    return shapes, parts, np.concatenate(points), desc


def build_cylwing(n_panel, assets, geom_seed):
    """Cylinder bus (white paint) with one gold-MLI end, one wing on +y, a whip on -y."""
    rng = np.random.default_rng(geom_seed)
    shapes, parts, points = {}, {}, []
    r, hlen = 0.62, 1.05
    add_cylinder(shapes, parts, points, "bus", "bus", (-hlen, 0, 0), (hlen, 0, 0), r, diffuse(0.45),
                 caps=(mli("Au", MLI_ALPHA, 0.9), diffuse(0.3)))
    tex = panel_texture(assets, "cells_cylwing", 4, 12)
    boom_end, hs, hl = 1.0, 0.5, 1.55
    add_cylinder(shapes, parts, points, "boom", "boom", (0, r - 0.05, 0), (0, boom_end + 0.02, 0),
                 0.04, diffuse(0.3))
    wing = add_panel(shapes, parts, points, assets, "wing", (0, boom_end + hl, 0), n_panel, hs, hl, tex)
    # the whip leaves the bus on -y, tilted toward nadir and along track by a fixed random amount
    tilt = rng.uniform(15, 25)
    lead = rng.uniform(5, 12)
    d = unit([np.sin(np.radians(lead)), -1.0, np.tan(np.radians(tilt))])
    base = np.array([0.35, -r + 0.02, 0.0])
    add_cylinder(shapes, parts, points, "whip", "antenna", base, base + 1.9 * d, 0.035, diffuse(0.7))
    desc = {
        "frame": "+x along-track, +y cross-track (wing axis), +z nadir; cylwing: cylinder bus along x, one wing on +y, whip antenna on -y",
        "bus_radius_m": r, "bus_half_length_m": hlen,
        "wing_half_m": [hs, hl, 0.015], "wing_center_y_m": boom_end + hl, "wing": wing,
        "whip": {"base_m": base.tolist(), "dir_body": d.tolist(), "length_m": 1.9, "radius_m": 0.035},
        "materials": {
            "bus": "diffuse 0.45 (white paint)", "bus -x end": f"roughconductor Au ggx alpha={MLI_ALPHA} x0.9 (flat MLI)",
            "bus +x end": "diffuse 0.3",
            "wing front": f"roughconductor Al ggx alpha={PANEL_ALPHA}, cell texture 0.6 (gaps 0.25), 4x12 cells",
            "wing back": "diffuse 0.2", "boom": "diffuse 0.3", "whip antenna": "diffuse 0.7",
        },
    }
    return shapes, parts, np.concatenate(points), desc


def build_flatsat(n_panel, assets, geom_seed):
    """Starlink-like flat chassis (dark deck, silver MLI edges), one large panel, a small dish."""
    rng = np.random.default_rng(geom_seed)
    shapes, parts, points = {}, {}, []
    half = (0.7, 1.4, 0.16)
    add_box_mesh(shapes, parts, points, assets, "chassis", (0, 0, 0), half, {
        "edges": (["+x", "-x", "+y", "-y"], mli("Ag", MLI_ALPHA, 0.8), True),
        "zenith": (["-z"], mli("Ag", MLI_ALPHA, 0.8), True),
        "deck": (["+z"], diffuse(0.28), False),
    }, rng, amp=0.008)
    # phased-array tiles on the nadir deck: darker rectangles just proud of it
    for k, (cx, cy) in enumerate([(-0.32, -0.7), (0.32, -0.7), (-0.32, 0.7), (0.32, 0.7)]):
        m = frame_matrix([1, 0, 0], [0, 1, 0], [0, 0, 1], (cx, cy, half[2] + 0.004), (0.28, 0.6, 1))
        shapes[f"array_{k}"] = {"type": "rectangle", "to_world": T(m), "bsdf": diffuse(0.12)}
        parts[f"array_{k}"] = "bus"
    tex = panel_texture(assets, "cells_flatsat", 5, 16)
    boom_end, hs, hl = 1.62, 0.72, 2.3
    add_cylinder(shapes, parts, points, "hinge", "boom", (0, half[1] - 0.02, 0), (0, boom_end + 0.02, 0),
                 0.045, diffuse(0.3))
    panel = add_panel(shapes, parts, points, assets, "panel", (0, boom_end + hl, 0), n_panel, hs, hl, tex)
    dish = add_dish(shapes, parts, points, assets, "dish", (0.0, -1.02, half[2]), unit([-0.2, 0.0, 1.0]),
                    0.26, 0.2)
    desc = {
        "frame": "+x along-track, +y cross-track (panel axis), +z nadir; flatsat: flat chassis, one large panel on +y, small dish on the nadir deck",
        "chassis_half_m": list(half),
        "panel_half_m": [hs, hl, 0.015], "panel_center_y_m": boom_end + hl, "panel": panel, "dish": dish,
        "materials": {
            "chassis nadir deck": "diffuse 0.28, four phased-array tiles diffuse 0.12",
            "chassis edges and zenith": f"crinkled MLI: roughconductor Ag ggx alpha={MLI_ALPHA} x0.8, 8 mm pillow + crinkles",
            "panel front": f"roughconductor Al ggx alpha={PANEL_ALPHA}, cell texture 0.6 (gaps 0.25), 5x16 cells",
            "panel back": "diffuse 0.2", "hinge": "diffuse 0.3", "dish": "twosided diffuse 0.7",
        },
    }
    return shapes, parts, np.concatenate(points), desc


GEOMETRIES = {"boxwing": build_boxwing, "cylwing": build_cylwing, "flatsat": build_flatsat}


# --------------------------------------------------------------------------------------------
# Pass design: views, sun, panel normal, framing
# --------------------------------------------------------------------------------------------

def pass_thetas(sweep, centre, n=N_FRAMES):
    return np.linspace(centre - sweep / 2, centre + sweep / 2, n)


def solve_sun(v_g, phase_deg, side):
    """Sun direction s (unit, body frame, pointing toward the sun) at angle phase_deg from v_g.

    s_y = -v_g_y makes the mirror half-vector (s + v_g) lie in the x-z plane, so a panel that
    turns about its boom (+y) can mirror the sun: that is how real arrays track.  side (+1/-1)
    picks which of the two solutions (sun ahead of or behind the telescope along track)."""
    sy = -v_g[1]
    rho = np.sqrt(1 - sy ** 2)
    w = np.array([v_g[0], v_g[2]])
    m = np.linalg.norm(w)
    q = np.cos(np.radians(phase_deg)) - v_g[1] * sy
    if abs(q) > rho * m:
        raise ValueError(f"no sun at phase {phase_deg} deg for this view; raise --phase")
    alpha = np.arctan2(w[1], w[0])
    psi = alpha + side * np.arccos(q / (rho * m))
    return np.array([rho * np.cos(psi), sy, rho * np.sin(psi)])


def panel_normal(thetas, cross, k_glint, sun, glint_deg):
    """Panel normal: the mirror half-vector at the glint frame, turned glint_deg off it.

    The offset is a rotation about the direction in which the half-vector moves along the pass,
    so the half-vector passes glint_deg from the normal at its closest and the glint peak never
    hits exact specular (as b30)."""
    h = lambda th: unit(sun + view_dir(th, cross))  # noqa: E731
    th = thetas[k_glint]
    dh = h(th + 0.05) - h(th - 0.05)
    return unit(rotate(h(th), unit(dh), np.radians(glint_deg)))


def project(points, c2w, cam):
    """Pixel coordinates (u, v) (continuous, pixel centres at integer + 0.5) and view depth of
    body-frame points, with the camera model written in cameras.json."""
    w2c = np.linalg.inv(c2w)
    pc = transform_points(w2c, points)
    depth = -pc[:, 2]
    W, H = cam["width"], cam["height"]
    if cam["model"] == "orthographic":
        x, y = pc[:, 0] / cam["pixel_size_m"], pc[:, 1] / cam["pixel_size_m"]
    else:
        x, y = cam["focal_px"] * pc[:, 0] / depth, cam["focal_px"] * pc[:, 1] / depth
    return np.stack([x + W / 2, H / 2 - y], 1), depth


def design_camera(model, points, views, target, width, fov_deg, fill, roll_deg):
    """Pick the orthographic half-width or the pinhole distance so that the object's largest
    projected extent over the pass is `fill` of the render width, and it stays inside the frame."""
    cam = {"model": model, "width": width, "height": width}
    if model == "orthographic":
        cam["pixel_size_m"] = 1.0
        ext, reach = 0.0, 0.0
        for v in views:
            uv, _ = project(points, c2w_opengl(v, target, CAM_DIST_ORTHO, roll_deg), cam)
            uv -= width / 2
            ext = max(ext, np.ptp(uv[:, 0]), np.ptp(uv[:, 1]))
            reach = max(reach, np.abs(uv).max())
        half = max(ext / (2 * fill), reach / 0.96)  # keep 2 % of the width clear on each side
        half = float(np.ceil(half * 1000) / 1000)
        return {"model": "orthographic", "fov_deg": None, "focal_px": None,
                "half_width_m": half, "half_height_m": half, "pixel_size_m": 2 * half / width,
                "near_clip": NEAR_CLIP, "cam_dist": CAM_DIST_ORTHO}
    focal = (width / 2) / np.tan(np.radians(fov_deg) / 2)
    cam.update(focal_px=focal)
    # start from the distance at which the bounding sphere fills the frame, then refine
    radius = np.linalg.norm(points - target, axis=1).max()
    dist = radius / (fill * np.tan(np.radians(fov_deg) / 2)) + radius
    for _ in range(60):  # fixed point: extent scales roughly as 1/dist
        ext, reach = 0.0, 0.0
        for v in views:
            uv, depth = project(points, c2w_opengl(v, target, dist, roll_deg), cam)
            uv -= width / 2
            ext = max(ext, np.ptp(uv[:, 0]), np.ptp(uv[:, 1]))
            reach = max(reach, np.abs(uv).max())
        scale = max(ext / (fill * width), reach / (0.48 * width))
        if abs(scale - 1) < 1e-4:
            break
        dist *= scale
    dist = float(np.ceil(dist * 100) / 100)
    return {"model": "pinhole", "fov_deg": float(fov_deg), "focal_px": float(focal),
            "cx": width / 2, "cy": width / 2, "half_width_m": None, "half_height_m": None,
            "pixel_size_m": None, "pixel_size_at_target_m": dist / focal,
            "near_clip": NEAR_CLIP, "cam_dist": dist}


def pixel_to_camera_text(model):
    if model == "orthographic":
        return ("orthographic: pixel centre (u,v) (u right, v down, 0-based) -> OpenGL camera point "
                "x = (u + 0.5 - W/2) * pixel_size_m, y = (H/2 - v - 0.5) * pixel_size_m, z = 0; ray "
                "direction -z; world point = c2w_opengl @ (x, y, -depth, 1)")
    return ("pinhole: pixel centre (u,v) (u right, v down, 0-based) -> OpenGL camera ray direction "
            "d = ((u + 0.5 - cx) / focal_px, (cy - v - 0.5) / focal_px, -1) from the camera centre "
            "(c2w translation), cx = W/2, cy = H/2, square pixels, no distortion; world point = "
            "c2w_opengl @ (d * depth, 1) with depth the distance along the view axis (z-depth); "
            "fov_deg = 2 atan(W / (2 focal_px)) is the full horizontal field of view of the render")


def sensor_dict(cam, c2w, width, spp, seed):
    film = {"type": "hdrfilm", "width": width, "height": width, "pixel_format": "luminance_alpha",
            "component_format": "float32", "rfilter": {"type": "box"}}
    sampler = {"type": "multijitter", "sample_count": spp, "seed": seed}
    m = opengl_to_mitsuba(c2w)
    if cam["model"] == "orthographic":
        # Mitsuba's orthographic sensor images [-1, 1]^2 of its local frame (square film), so the
        # to_world scale is the half-width in metres.
        m = m @ np.diag([cam["half_width_m"], cam["half_height_m"], 1.0, 1.0])
        return {"type": "orthographic", "to_world": T(m), "near_clip": NEAR_CLIP, "far_clip": 1000.0,
                "film": film, "sampler": sampler}
    return {"type": "perspective", "to_world": T(m), "fov": cam["fov_deg"], "fov_axis": "x",
            "near_clip": NEAR_CLIP, "far_clip": 1000.0, "film": film, "sampler": sampler}


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------

def render_frame(scene, sensor, spp, seed, width, shape_ids):
    """Radiance (+alpha) with the path tracer, then depth/position with the AOV integrator.

    Both passes use the same sampler, seed and spp; the pixel position is the first sample either
    integrator draws, so they see the same sub-pixel positions and the AOV coverage equals the
    radiance alpha (checked).  The box filter keeps every sample inside its own pixel."""
    img = np.array(mi.render(scene, sensor=sensor, spp=spp, seed=seed), dtype=np.float64)
    rad, alpha = img[..., 0], img[..., 1]
    aov = mi.load_dict({"type": "aov", "aovs": "dd:depth,pp:position"})
    a = np.array(mi.render(scene, sensor=sensor, integrator=aov, spp=spp, seed=seed), dtype=np.float64)
    if not np.array_equal(a[..., 0] > 0, alpha > 0):
        print("  warning: AOV coverage differs from the radiance alpha", file=sys.stderr)
    mean_pos = a[..., 1:4] / np.maximum(alpha, 1e-12)[..., None]
    # part label from one ray through each pixel centre
    u, v = np.meshgrid(np.arange(width), np.arange(width))
    pos = mi.Point2f(((u.ravel() + 0.5) / width).astype(np.float32),
                     ((v.ravel() + 0.5) / width).astype(np.float32))
    ray, _ = sensor.sample_ray(0.0, 0.0, pos, mi.Point2f(0.5, 0.5))
    si = scene.ray_intersect(ray)
    sid = np.array(dr.select(si.is_valid(), dr.reinterpret_array(mi.UInt32, si.shape), 0))
    part = np.full(width * width, -1, dtype=np.int16)
    for k, ident in enumerate(shape_ids):
        part[sid == ident] = k
    return rad, alpha, mean_pos, part.reshape(width, width)


def check_pixel_model(mean_pos, alpha, c2w, cam):
    """Project each fully covered pixel's mean hit point with the cameras.json model and return
    the largest distance from that pixel's centre (px) and the depth array."""
    W = cam["width"]
    full = alpha >= 1.0
    pts = mean_pos.reshape(-1, 3)
    uv, depth = project(pts, c2w, cam)
    depth = depth.reshape(W, W)
    vv, uu = np.nonzero(full)
    err = np.hypot(uv.reshape(W, W, 2)[vv, uu, 0] - (uu + 0.5), uv.reshape(W, W, 2)[vv, uu, 1] - (vv + 0.5))
    return (float(err.max()) if err.size else 0.0), (float(np.percentile(err, 99)) if err.size else 0.0), depth


def write_png(path, img8):
    from PIL import Image
    Image.fromarray(img8).save(path)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--geometry", choices=sorted(GEOMETRIES), required=True)
    p.add_argument("--camera", choices=["orthographic", "pinhole"], default="orthographic")
    p.add_argument("--fov", type=float, default=20.0, help="pinhole: full horizontal FOV of the render, degrees")
    p.add_argument("--sweep", type=float, default=30.0, help="along-track aspect sweep S, degrees")
    p.add_argument("--centre", type=float, default=-5.0, help="along-track angle at mid-pass, degrees")
    p.add_argument("--cross", type=float, default=20.0, help="fixed cross-track angle, degrees")
    p.add_argument("--roll", type=float, default=0.0, help="camera roll about the line of sight, degrees")
    p.add_argument("--glint-frame", type=int, default=22, help="frame at which the panels mirror the sun")
    p.add_argument("--glint-deg", type=float, default=1.0, help="closest approach of the half-vector to the panel normal")
    p.add_argument("--phase", type=float, default=60.0, help="sun-object-telescope angle at the glint frame, degrees")
    p.add_argument("--sun-side", type=int, choices=[-1, 1], default=1)
    p.add_argument("--fill", type=float, default=0.8, help="largest projected extent over the pass / render width")
    p.add_argument("--width", type=int, default=128)
    p.add_argument("--spp", type=int, default=512)
    p.add_argument("--max-depth", type=int, default=4)
    p.add_argument("--seed", type=int, required=True, help="sampler seeds are seed * 1000 + frame")
    p.add_argument("--geom-seed", type=int, default=None, help="MLI crinkles / whip angle (default per geometry)")
    p.add_argument("--frames", type=int, default=N_FRAMES)
    p.add_argument("--out", required=True)
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    t_start = time.time()
    mi.set_variant(VARIANT)
    dr.set_thread_count(1)  # one thread: bit-reproducible output, and the machine is shared
    # multijitter rounds 512 up to 528 (a 22 x 24 grid) and warns on every load; the effective
    # count is recorded in cameras.json instead.
    mi.set_log_level(mi.LogLevel.Error)

    out = os.path.abspath(args.out)
    tmp = out + ".tmp"
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(os.path.join(tmp, "assets"))
    os.makedirs(os.path.join(tmp, "images"))

    n = args.frames
    thetas = pass_thetas(args.sweep, args.centre, n)
    views = [view_dir(t, args.cross) for t in thetas]
    sun = solve_sun(views[args.glint_frame], args.phase, args.sun_side)
    n_panel = panel_normal(thetas, args.cross, args.glint_frame, sun, args.glint_deg)
    geom_seed = GEOM_SEED[args.geometry] if args.geom_seed is None else args.geom_seed

    # Assets are written into the final folder's path so cameras.json names where they will be.
    shapes, parts, points, desc = GEOMETRIES[args.geometry](n_panel, os.path.join(tmp, "assets"), geom_seed)
    lo, hi = points.min(0), points.max(0)
    target = np.round((lo + hi) / 2, 3)  # look at the bounding-box centre so the object is centred
    cam = design_camera(args.camera, points, views, target, args.width, args.fov, args.fill, args.roll)
    cam_full = dict(cam, width=args.width, height=args.width)

    scene_dict = {"type": "scene",
                  "integrator": {"type": "path", "max_depth": args.max_depth},
                  "sun": {"type": "directional", "direction": (-sun).tolist(), "irradiance": SUN_IRRADIANCE}}
    scene_dict.update(shapes)
    # optimize=False: Mitsuba would otherwise merge shapes with equal BSDFs into one nameless
    # mesh, and the part labels need one id per part.
    scene = mi.load_dict(scene_dict, parallel=False, optimize=False)
    shape_by_name = {s.id(): s for s in scene.shapes()}
    missing = [k for k in parts if k not in shape_by_name]
    if missing:
        raise RuntimeError(f"shapes without an id in the loaded scene: {missing}")
    part_names = list(parts)
    shape_ids = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape_by_name[k]))[0]) for k in part_names]
    t_load = time.time() - t_start

    rads, alphas, depths, masks, labels, frames, per_frame = [], [], [], [], [], [], []
    worst = 0.0
    for i, (th, v) in enumerate(zip(thetas, views)):
        t0 = time.time()
        c2w = c2w_opengl(v, target, cam["cam_dist"], args.roll)
        sensor = mi.load_dict(sensor_dict(cam, c2w, args.width, args.spp, args.seed * 1000 + i))
        spp_eff = int(sensor.sampler().sample_count())
        rad, alpha, mean_pos, part = render_frame(scene, sensor, args.spp, args.seed * 1000 + i,
                                                  args.width, shape_ids)
        err_max, err99, depth = check_pixel_model(mean_pos, alpha, c2w, cam_full)
        worst = max(worst, err99)
        mask = alpha > 0
        depth = np.where(mask, depth, 0.0)
        rads.append(rad.astype(np.float32))
        alphas.append(alpha.astype(np.float32))
        depths.append(depth.astype(np.float32))
        masks.append(mask)
        labels.append(part)
        frames.append({"index": i, "file": f"images/{i:03d}.png", "theta_deg": float(th),
                       "roll_deg": args.roll, "view_dir_body": v.tolist(),
                       "c2w_opengl": c2w.tolist(), "to_world_mitsuba": opengl_to_mitsuba(c2w).tolist(),
                       "radiance_peak": float(rad.max()),
                       "pixel_model_err_px": {"max": err_max, "p99": err99}})
        per_frame.append(time.time() - t0)
        print(f"  frame {i:2d} theta {th:7.2f}  peak radiance {rad.max():8.3f}  "
              f"covered px {int(mask.sum()):5d}  model err p99 {err99:.3f} px  {per_frame[-1]:.2f} s",
              flush=True)

    rad = np.stack(rads)
    peaks = rad.reshape(n, -1).max(1)
    white = float(rad.max())
    for i in range(n):
        img8 = (np.clip(rad[i] / white, 0, 1) ** (1 / 2.2) * 255 + 0.5).astype(np.uint8)
        write_png(os.path.join(tmp, "images", f"{i:03d}.png"), img8)
    np.savez_compressed(os.path.join(tmp, "arrays.npz"), radiance=rad, depth=np.stack(depths),
                        mask=np.stack(masks), alpha=np.stack(alphas), part=np.stack(labels))

    cam_json = dict(cam)
    cam_json["pixel_to_camera"] = pixel_to_camera_text(cam["model"])
    if cam["model"] == "pinhole":
        cam_json["fov_canvas_note"] = ("make_pass.py writes FOV = 2 atan(canvas / (2 focal_px)) degrees, "
                                       "the FOV of the whole FITS frame")
    depth_all = np.stack(depths)
    cameras = {
        "generator": "render_pass.py",
        "command": " ".join(["render_pass.py"] + (sys.argv[1:] if argv is None else list(argv))),
        "mitsuba": mi.__version__, "drjit": dr.__version__, "variant": VARIANT,
        "spp": args.spp, "spp_effective": spp_eff, "sampler": "multijitter", "rfilter": "box", "threads": 1,
        "max_depth": args.max_depth, "width": args.width, "height": args.width,
        "camera": cam_json,
        "png_scale": {"radiance_white": white, "gamma": 2.2,
                      "note": "png = (clip(radiance / radiance_white, 0, 1)) ** (1/2.2) * 255"},
        "depth": {"kind": "plane distance (z-depth)", "file": "arrays.npz:depth",
                  "meaning": "distance from the camera plane (through the c2w translation) along the view "
                             "axis, metres, mean over the pixel's covered samples; 0 = background",
                  "range_m": [float(depth_all[depth_all > 0].min()), float(depth_all.max())]},
        "alpha": "fraction of the pixel's samples that hit the object (box filter); mask = alpha > 0",
        "part": "int16 label of the surface under the pixel centre: -1 background, else index into parts",
        "parts": [{"index": k, "name": nm, "role": parts[nm]} for k, nm in enumerate(part_names)],
        "sun_dir_body": sun.tolist(), "sun_irradiance": SUN_IRRADIANCE,
        "look_at_body": target.tolist(),
        "object_bbox_body_m": [lo.tolist(), hi.tolist()],
        "scene": dict(desc, model=args.geometry, geom_seed=geom_seed,
                      panel_normal_body=n_panel.tolist()),
        "pass": {"sweep_deg": args.sweep, "cross_deg": args.cross, "roll_deg": args.roll,
                 "sweep_center_deg": args.centre, "glint_frame": args.glint_frame,
                 "glint_deg": args.glint_deg, "phase_deg_at_glint": args.phase, "sun_side": args.sun_side,
                 "fill": args.fill, "frames": n,
                 "true_arc_deg": float(np.degrees(np.arccos(np.clip(np.dot(views[0], views[-1]), -1, 1)))),
                 "note": "view_dir_body = (cos(cross) sin(theta), sin(cross), cos(cross) cos(theta)), "
                         "theta = linspace(centre - sweep/2, centre + sweep/2, frames)"},
        "radiance_peak": {"min": float(peaks.min()), "max": float(peaks.max()),
                          "ratio": float(peaks.max() / peaks.min())},
        "pixel_model_check_px_p99_worst": worst,
        "frames": frames,
    }
    with open(os.path.join(tmp, "cameras.json"), "w") as f:
        json.dump(cameras, f, indent=1)
    total = time.time() - t_start
    with open(os.path.join(tmp, "timing.json"), "w") as f:
        json.dump({"scene_load": t_load, "per_frame_s": per_frame,
                   "per_frame_mean": float(np.mean(per_frame)), "first_frame": per_frame[0],
                   "per_frame_after_first": float(np.mean(per_frame[1:])) if n > 1 else per_frame[0],
                   "total_s": total}, f, indent=1)
    if os.path.exists(out):
        shutil.rmtree(out)
    os.rename(tmp, out)
    print(f"{args.geometry} {args.camera} sweep {args.sweep:g}: peak radiance per frame "
          f"{peaks.min():.3f} .. {peaks.max():.3f} (x{peaks.max() / peaks.min():.0f}); "
          f"pixel-model check p99 {worst:.3f} px; render {total:.1f} s -> {out}")


if __name__ == "__main__":
    main()
