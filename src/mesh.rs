//! The trained field as a 3-D model an analyst can open: a triangle surface at a stated density
//! level, with the view-independent radiance as vertex colour, and a point cloud of the opaque
//! lattice points; encoded as binary PLY and glTF 2.0 binary (`.glb`).
//!
//! The field is first sampled on its own vertex lattice (`DensityLattice`): a grid field's
//! vertices are read directly, an MLP field is evaluated at the same kind of lattice. The surface
//! is extracted by marching tetrahedra: every lattice cell is split into the six tetrahedra
//! around its main diagonal (Kuhn's split, which neighbouring cells share on every face, so the
//! surface has no cracks), and each tetrahedron crossing the level contributes one triangle or a
//! quad. It is the marching-cubes family's variant that needs no 256-case table and has no
//! ambiguous faces. Vertices on shared lattice edges are shared, so the mesh is indexed and, away
//! from the box's faces, closed. Triangles face outward (toward lower density).
//!
//! Coordinates are box units (the reconstruction box is [−1, 1]³) unless the caller knows the
//! metres per box unit and passes it to `Mesh::scaled`; the encoders write whatever the mesh
//! holds and the caller states the unit beside the files. Pure: bytes out, no filesystem.

use std::collections::HashMap;

use crate::train::field::grid::{sigmoid, softplus, DENSITY_SCALE};
use crate::train::field::Field;

/// The field's density σ (per box unit) and view-independent radiance at the vertices of a
/// `res`³ lattice over [−1, 1]³, x fastest.
#[derive(Clone, Debug, PartialEq)]
pub struct DensityLattice {
    pub res: usize,
    pub sigma: Vec<f32>,
    pub radiance: Vec<f32>,
}

/// The density of the published surface, per box unit: one box half-width of material at this
/// density stops 63 % of the light (unit optical depth). The trained fields are soft: on the
/// simulator's reference pass only 0.1 % of the lattice exceeds σ = 2.3, and the half-opaque
/// level of one lattice spacing (σ = 44 at 128³) leaves a core of 428 vertices whose Chamfer
/// distance to the true surface is 9.0 % of the object's size. Against the true surface
/// (`scripts/check_products.py --truth`, marching cubes at each level) σ = 0.1 / 0.35 / 0.75 /
/// 1 / 2 / 8 gave 7.8 / 5.6 / 4.9 / 4.9 / 10.1 / 8.7 %.
pub const SURFACE_SIGMA: f32 = 1.0;

/// Lattice size an MLP field is sampled at: the grid field's final resolution by default.
pub const MLP_LATTICE_RES: usize = 128;

impl DensityLattice {
    /// Samples `field`. A grid's own vertices are used as they are (σ = DENSITY_SCALE ·
    /// softplus(raw σ), c = sigmoid(raw c), the view-dependent terms left out); an MLP is evaluated
    /// at an `MLP_LATTICE_RES`³ lattice looking along −z with its full frequency band.
    pub fn of_field(field: &Field) -> DensityLattice {
        match field {
            Field::Grid(g) => {
                let (sigma, radiance) =
                    g.values.chunks_exact(g.channels).map(|v| (DENSITY_SCALE * softplus(v[0]), sigmoid(v[1]))).unzip();
                DensityLattice { res: g.res, sigma, radiance }
            }
            Field::Mlp(m) => {
                let res = MLP_LATTICE_RES;
                let step = 2.0 / (res - 1) as f32;
                let c2f = vec![1.0f32; m.spec.pos_freqs];
                let mut cache = crate::train::field::mlp::MlpCache::default();
                let (mut sigma, mut radiance) = (Vec::with_capacity(res.pow(3)), Vec::with_capacity(res.pow(3)));
                // One z-slab at a time keeps the MLP's activation cache to a slab's size.
                for k in 0..res {
                    let pos: Vec<[f32; 3]> = (0..res * res)
                        .map(|i| {
                            [-1.0 + (i % res) as f32 * step, -1.0 + (i / res) as f32 * step, -1.0 + k as f32 * step]
                        })
                        .collect();
                    let dirs = vec![[0.0, 0.0, -1.0]; pos.len()];
                    let (s, c) = m.forward(&pos, &dirs, &c2f, &mut cache);
                    sigma.extend(s);
                    radiance.extend(c);
                }
                DensityLattice { res, sigma, radiance }
            }
        }
    }

    /// Distance between neighbouring lattice points, box units.
    pub fn spacing(&self) -> f32 {
        2.0 / (self.res.max(2) - 1) as f32
    }

    fn position(&self, v: usize) -> [f32; 3] {
        let r = self.res;
        let s = self.spacing();
        [-1.0 + (v % r) as f32 * s, -1.0 + ((v / r) % r) as f32 * s, -1.0 + (v / (r * r)) as f32 * s]
    }
}

/// An indexed triangle mesh with one radiance value per vertex.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub positions: Vec<[f32; 3]>,
    pub radiance: Vec<f32>,
    pub triangles: Vec<[u32; 3]>,
}

/// Points with one radiance value each.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    pub positions: Vec<[f32; 3]>,
    pub radiance: Vec<f32>,
}

/// The six tetrahedra of a cell around its diagonal from corner 0 to corner 7 (corner bits: x = 1,
/// y = 2, z = 4). Each face of the cell is cut along its diagonal through corner 0 or corner 7, which
/// is the same diagonal in the neighbouring cell, so two cells sharing a face cut it alike.
const KUHN_TETS: [[usize; 4]; 6] = [[0, 1, 3, 7], [0, 3, 2, 7], [0, 2, 6, 7], [0, 6, 4, 7], [0, 4, 5, 7], [0, 5, 1, 7]];

/// The surface σ = `level` of the lattice by marching tetrahedra.
pub fn extract_surface(lat: &DensityLattice, level: f32) -> Mesh {
    let r = lat.res;
    let mut mesh = Mesh::default();
    if r < 2 {
        return mesh;
    }
    // One mesh vertex per crossed lattice edge, keyed by its two lattice vertices (low first).
    let mut on_edge: HashMap<(u32, u32), u32> = HashMap::new();
    let mut vertex_on = |a: usize, b: usize, mesh: &mut Mesh| -> u32 {
        let key = if a < b { (a as u32, b as u32) } else { (b as u32, a as u32) };
        *on_edge.entry(key).or_insert_with(|| {
            let (sa, sb) = (lat.sigma[a], lat.sigma[b]);
            // Kept a thousandth of the edge off its ends: where the level meets a lattice vertex
            // exactly, the vertices of its several crossed edges would coincide, and triangles of
            // zero area have no normal to wind them by.
            let t =
                if (sb - sa).abs() > f32::EPSILON { ((level - sa) / (sb - sa)).clamp(1e-3, 1.0 - 1e-3) } else { 0.5 };
            let (pa, pb) = (lat.position(a), lat.position(b));
            mesh.positions.push([0, 1, 2].map(|k| pa[k] + t * (pb[k] - pa[k])));
            mesh.radiance.push(lat.radiance[a] + t * (lat.radiance[b] - lat.radiance[a]));
            (mesh.positions.len() - 1) as u32
        })
    };
    for z in 0..r - 1 {
        for y in 0..r - 1 {
            for x in 0..r - 1 {
                let base = x + r * (y + r * z);
                let corner = |c: usize| base + (c & 1) + r * ((c >> 1) & 1) + r * r * ((c >> 2) & 1);
                let corners: [usize; 8] = std::array::from_fn(corner);
                let inside = corners.map(|v| lat.sigma[v] >= level);
                if inside.iter().all(|&i| i) || inside.iter().all(|&i| !i) {
                    continue;
                }
                for tet in KUHN_TETS {
                    let v = tet.map(|c| corners[c]);
                    let (ins, outs): (Vec<usize>, Vec<usize>) = v.iter().partition(|&&p| lat.sigma[p] >= level);
                    let polygon: Vec<u32> = match (ins.len(), outs.len()) {
                        (1, 3) => outs.iter().map(|&o| vertex_on(ins[0], o, &mut mesh)).collect(),
                        (3, 1) => ins.iter().map(|&i| vertex_on(i, outs[0], &mut mesh)).collect(),
                        // The four crossed edges in cyclic order around the quad.
                        (2, 2) => [(ins[0], outs[0]), (ins[0], outs[1]), (ins[1], outs[1]), (ins[1], outs[0])]
                            .iter()
                            .map(|&(i, o)| vertex_on(i, o, &mut mesh))
                            .collect(),
                        _ => continue,
                    };
                    let inner = centroid(ins.iter().map(|&p| lat.position(p)));
                    let outer = centroid(outs.iter().map(|&p| lat.position(p)));
                    let outward = [0, 1, 2].map(|k| outer[k] - inner[k]);
                    for k in 1..polygon.len() - 1 {
                        push_facing(&mut mesh, [polygon[0], polygon[k], polygon[k + 1]], outward);
                    }
                }
            }
        }
    }
    mesh
}

fn centroid(points: impl Iterator<Item = [f32; 3]>) -> [f32; 3] {
    let (mut s, mut n) = ([0.0f32; 3], 0.0f32);
    for p in points {
        (0..3).for_each(|k| s[k] += p[k]);
        n += 1.0;
    }
    s.map(|v| v / n.max(1.0))
}

/// Adds the triangle wound so that its normal points along `outward`. Every triangle is kept, the
/// smallest too: its edges are shared with its neighbours, and dropping tiny ones opened holes
/// (48 open edges on the reference pass's surface).
fn push_facing(mesh: &mut Mesh, tri: [u32; 3], outward: [f32; 3]) {
    let [a, b, c] = tri.map(|i| mesh.positions[i as usize]);
    let (e1, e2) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
    let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
    let d = n[0] * outward[0] + n[1] * outward[1] + n[2] * outward[2];
    mesh.triangles.push(if d >= 0.0 { tri } else { [tri[0], tri[2], tri[1]] });
}

/// The lattice points at or above `level`: the opaque voxels' centres.
pub fn opaque_points(lat: &DensityLattice, level: f32) -> PointCloud {
    let mut cloud = PointCloud::default();
    for (v, (&s, &c)) in lat.sigma.iter().zip(&lat.radiance).enumerate() {
        if s >= level {
            cloud.positions.push(lat.position(v));
            cloud.radiance.push(c);
        }
    }
    cloud
}

/// Multiplies every coordinate by `factor` (box units → metres).
fn scale_positions(positions: &mut [[f32; 3]], factor: f32) {
    positions.iter_mut().for_each(|p| *p = p.map(|v| v * factor));
}

impl Mesh {
    /// The mesh with every coordinate multiplied by `factor` (box units → metres).
    pub fn scaled(mut self, factor: f32) -> Mesh {
        scale_positions(&mut self.positions, factor);
        self
    }

    /// Sum of the triangles' areas, in the mesh's unit squared.
    pub fn area(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize].map(f64::from));
                let (e1, e2) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
                let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
                0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
            })
            .sum()
    }

    /// Enclosed volume by the divergence theorem (positive for a closed, outward-facing mesh).
    pub fn volume(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|i| self.positions[i as usize].map(f64::from));
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                    + a[2] * (b[0] * c[1] - b[1] * c[0]))
                    / 6.0
            })
            .sum()
    }
}

impl PointCloud {
    /// The points with every coordinate multiplied by `factor` (box units → metres).
    pub fn scaled(mut self, factor: f32) -> PointCloud {
        scale_positions(&mut self.positions, factor);
        self
    }
}

/// 8-bit grey of each radiance value, 255 at the largest (radiance is ≥ 0 by its sigmoid).
fn grey_levels(radiance: &[f32]) -> Vec<u8> {
    let peak = radiance.iter().copied().fold(0.0f32, f32::max);
    let scale = if peak > 0.0 { 255.0 / peak } else { 0.0 };
    radiance.iter().map(|&c| (c * scale).round().clamp(0.0, 255.0) as u8).collect()
}

/// Binary little-endian PLY: vertices (x, y, z float; red, green, blue uchar grey scaled to the
/// peak; radiance float, unscaled) and, for a mesh, faces as uchar-counted uint index lists.
/// `comments` become PLY comment lines (units, level, provenance).
fn ply_bytes(positions: &[[f32; 3]], radiance: &[f32], triangles: &[[u32; 3]], comments: &[String]) -> Vec<u8> {
    let mut header = String::from("ply\nformat binary_little_endian 1.0\n");
    for c in comments {
        // A newline inside a comment would end the header early.
        header.push_str(&format!("comment {}\n", c.replace(['\n', '\r'], " ")));
    }
    header.push_str(&format!(
        "element vertex {}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nproperty float radiance\n",
        positions.len()
    ));
    if !triangles.is_empty() {
        header.push_str(&format!("element face {}\nproperty list uchar uint vertex_indices\n", triangles.len()));
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();
    let grey = grey_levels(radiance);
    for ((p, &g), &c) in positions.iter().zip(&grey).zip(radiance) {
        p.iter().for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
        out.extend_from_slice(&[g, g, g]);
        out.extend_from_slice(&c.to_le_bytes());
    }
    for t in triangles {
        out.push(3);
        t.iter().for_each(|i| out.extend_from_slice(&i.to_le_bytes()));
    }
    out
}

impl Mesh {
    pub fn to_ply(&self, comments: &[String]) -> Vec<u8> {
        ply_bytes(&self.positions, &self.radiance, &self.triangles, comments)
    }

    /// glTF 2.0 binary: one mesh of one triangle primitive with POSITION (with its bounds, which
    /// glTF requires), COLOR_0 (linear grey, scaled to the peak radiance) and u32 indices, in one
    /// buffer. glTF's unit is the metre; `extras` carries the unit actually used and any notes.
    pub fn to_glb(&self, extras: &serde_json::Value) -> Vec<u8> {
        let n = self.positions.len();
        let peak = self.radiance.iter().copied().fold(0.0f32, f32::max);
        let mut bin = Vec::with_capacity(n * 24 + self.triangles.len() * 12);
        self.positions.iter().for_each(|p| p.iter().for_each(|v| bin.extend_from_slice(&v.to_le_bytes())));
        let colour_offset = bin.len();
        for &c in &self.radiance {
            let g = if peak > 0.0 { (c / peak).clamp(0.0, 1.0) } else { 0.0 };
            (0..3).for_each(|_| bin.extend_from_slice(&g.to_le_bytes()));
        }
        let index_offset = bin.len();
        self.triangles.iter().for_each(|t| t.iter().for_each(|i| bin.extend_from_slice(&i.to_le_bytes())));
        let index_len = bin.len() - index_offset;
        let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
        for p in &self.positions {
            (0..3).for_each(|k| {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            });
        }
        if n == 0 {
            (lo, hi) = ([0.0; 3], [0.0; 3]);
        }
        const ARRAY_BUFFER: u32 = 34962;
        const ELEMENT_ARRAY_BUFFER: u32 = 34963;
        const FLOAT: u32 = 5126;
        const UNSIGNED_INT: u32 = 5125;
        let doc = serde_json::json!({
            "asset": { "version": "2.0", "generator": concat!("satd ", env!("CARGO_PKG_VERSION")) },
            "scene": 0,
            "scenes": [{ "nodes": [0] }],
            "nodes": [{ "mesh": 0, "name": "satellite" }],
            "meshes": [{ "name": "surface", "primitives": [{
                "attributes": { "POSITION": 0, "COLOR_0": 1 }, "indices": 2, "mode": 4 }] }],
            "buffers": [{ "byteLength": bin.len() }],
            "bufferViews": [
                { "buffer": 0, "byteOffset": 0, "byteLength": colour_offset, "target": ARRAY_BUFFER },
                { "buffer": 0, "byteOffset": colour_offset, "byteLength": index_offset - colour_offset, "target": ARRAY_BUFFER },
                { "buffer": 0, "byteOffset": index_offset, "byteLength": index_len, "target": ELEMENT_ARRAY_BUFFER }
            ],
            "accessors": [
                { "bufferView": 0, "componentType": FLOAT, "count": n, "type": "VEC3", "min": lo, "max": hi },
                { "bufferView": 1, "componentType": FLOAT, "count": n, "type": "VEC3" },
                { "bufferView": 2, "componentType": UNSIGNED_INT, "count": self.triangles.len() * 3, "type": "SCALAR" }
            ],
            "extras": extras,
        });
        glb_container(&serde_json::to_vec(&doc).unwrap_or_default(), &bin)
    }
}

impl PointCloud {
    pub fn to_ply(&self, comments: &[String]) -> Vec<u8> {
        ply_bytes(&self.positions, &self.radiance, &[], comments)
    }
}

/// The GLB container: 12-byte header, a JSON chunk padded with spaces and a BIN chunk padded with
/// zeros, each to 4 bytes as the format requires.
fn glb_container(json: &[u8], bin: &[u8]) -> Vec<u8> {
    let pad = |len: usize| (4 - len % 4) % 4;
    let (jp, bp) = (pad(json.len()), pad(bin.len()));
    let total = 12 + 8 + json.len() + jp + 8 + bin.len() + bp;
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&((json.len() + jp) as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(json);
    out.extend(std::iter::repeat_n(b' ', jp));
    out.extend_from_slice(&((bin.len() + bp) as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(bin);
    out.extend(std::iter::repeat_n(0u8, bp));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A consistently wound closed surface uses each undirected edge once in each direction.
    fn assert_closed_and_consistently_wound(mesh: &Mesh) {
        let mut edges: HashMap<(u32, u32), i32> = HashMap::new();
        for t in &mesh.triangles {
            for k in 0..3 {
                let (a, b) = (t[k], t[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_default() += if a < b { 1 } else { -1 };
            }
        }
        assert!(edges.values().all(|&c| c == 0), "an open or inconsistently wound edge");
    }

    /// The density at which one lattice spacing of material is half opaque (σ · spacing = ln 2):
    /// a level whose surface sits within one spacing of a sharp edge.
    fn half_opaque_level(lat: &DensityLattice) -> f32 {
        std::f32::consts::LN_2 / lat.spacing()
    }

    /// A lattice holding the density of a solid ball of radius `radius` (σ falls linearly across
    /// the level over one spacing, as a trained field's edge does).
    fn ball(res: usize, radius: f32) -> DensityLattice {
        let mut lat = DensityLattice { res, sigma: vec![0.0; res.pow(3)], radiance: vec![0.5; res.pow(3)] };
        let level = half_opaque_level(&lat);
        for v in 0..res.pow(3) {
            let p = lat.position(v);
            let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            lat.sigma[v] = (level * (1.0 + (radius - d) / lat.spacing())).max(0.0);
            lat.radiance[v] = 0.25 + 0.5 * (p[0] + 1.0) / 2.0;
        }
        lat
    }

    /// Closed form: a ball of radius 0.6 has area 4πr² and volume 4πr³/3; the extracted surface,
    /// closed and facing outward, must match both to the lattice's discretisation, and every edge
    /// must be shared by exactly two triangles (a closed 2-manifold).
    #[test]
    fn a_ball_comes_out_closed_outward_with_its_area_and_volume() {
        let lat = ball(48, 0.6);
        let mesh = extract_surface(&lat, half_opaque_level(&lat));
        let (area, volume) = (mesh.area(), mesh.volume());
        let r = 0.6f64;
        let (want_a, want_v) = (4.0 * std::f64::consts::PI * r * r, 4.0 / 3.0 * std::f64::consts::PI * r.powi(3));
        assert!((area / want_a - 1.0).abs() < 0.05, "area {area} vs {want_a}");
        assert!((volume / want_v - 1.0).abs() < 0.01, "volume {volume} vs {want_v}");
        assert_closed_and_consistently_wound(&mesh);
        // Every vertex lies on the sphere to a fraction of a spacing.
        let worst = mesh
            .positions
            .iter()
            .map(|p| ((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 0.6).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 0.1 * lat.spacing(), "worst radial error {worst}");
    }

    /// A lattice of small integers with the level equal to many vertex values: the surface still
    /// closes (every undirected edge in exactly two triangles, once each way).
    #[test]
    fn a_level_meeting_lattice_vertices_exactly_still_gives_a_closed_surface() {
        let res = 12;
        let mut lat = DensityLattice { res, sigma: vec![0.0; res.pow(3)], radiance: vec![0.5; res.pow(3)] };
        for v in 0..res.pow(3) {
            let p = lat.position(v);
            let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            lat.sigma[v] = ((1.0 - d) * 4.0).round().max(0.0);
        }
        let mesh = extract_surface(&lat, 2.0);
        assert!(!mesh.triangles.is_empty());
        assert_closed_and_consistently_wound(&mesh);
    }

    #[test]
    fn an_empty_or_full_lattice_has_no_surface_and_points_are_the_opaque_vertices() {
        let lat = ball(16, 0.5);
        let level = half_opaque_level(&lat);
        let empty = DensityLattice { sigma: vec![0.0; lat.sigma.len()], ..lat.clone() };
        assert!(extract_surface(&empty, level).triangles.is_empty());
        let full = DensityLattice { sigma: vec![10.0 * level; lat.sigma.len()], ..lat.clone() };
        assert!(extract_surface(&full, level).triangles.is_empty());
        let cloud = opaque_points(&lat, level);
        let want = lat.sigma.iter().filter(|&&s| s >= level).count();
        assert_eq!(cloud.positions.len(), want);
        assert!(cloud
            .positions
            .iter()
            .all(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 0.5 + lat.spacing()));
    }

    /// The PLY header counts what follows, and the body has exactly the bytes it announces.
    #[test]
    fn ply_and_glb_have_the_sizes_their_headers_announce() {
        let lat = ball(12, 0.5);
        let mesh = extract_surface(&lat, half_opaque_level(&lat));
        let ply = mesh.to_ply(&["unit box".into()]);
        let end = ply.windows(11).position(|w| w == b"end_header\n").expect("header end") + 11;
        let head = std::str::from_utf8(&ply[..end]).unwrap();
        assert!(head.contains(&format!("element vertex {}", mesh.positions.len())));
        assert!(head.contains(&format!("element face {}", mesh.triangles.len())));
        assert_eq!(ply.len() - end, mesh.positions.len() * 19 + mesh.triangles.len() * 13);
        let glb = mesh.to_glb(&serde_json::json!({"unit": "box"}));
        assert_eq!(&glb[..4], b"glTF");
        assert_eq!(u32::from_le_bytes(glb[8..12].try_into().unwrap()) as usize, glb.len());
        assert_eq!(glb.len() % 4, 0);
        let json_len = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
        let doc: serde_json::Value = serde_json::from_slice(&glb[20..20 + json_len]).unwrap();
        assert_eq!(doc["accessors"][0]["count"], mesh.positions.len());
        assert_eq!(doc["accessors"][2]["count"], mesh.triangles.len() * 3);
    }
}
