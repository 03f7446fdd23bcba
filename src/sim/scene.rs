//! The simulated satellite: parts and materials in the body frame (metres), the procedural
//! box-and-panel satellite, and analytic ray intersection against it.
//!
//! A [`Scene`] is plain serialisable data (it travels inside `SimSpec` and `truth.json`);
//! [`CompiledScene`] is the same geometry with unit vectors and bounding spheres precomputed for
//! the renderer. Every shape is intersected in closed form (slabs, planes, quadrics), so a test can
//! predict a rendered area or depth exactly. This module does no shading and knows nothing of
//! cameras or pixels; it deliberately has no mesh support and no acceleration structure beyond
//! per-part bounding spheres (a satellite is a dozen parts). The file is long because the two
//! satellite shapes, their compiled primitives and the closed-form ray intersections are one
//! geometry: the tests' exact area and depth predictions read all three together.

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::brdf::Microfacet;

/// Reflectance of one surface: Lambertian albedo plus a normalised Blinn–Phong lobe, and, for the
/// materials that glint, a GGX microfacet lobe ([`Microfacet`]).
///
/// Radiance under a directional sun of irradiance E is
/// `E·cos(i)·(albedo/π + specular·(shininess+8)/(8π)·cos(n,h)^shininess)`; the `(m+8)/(8π)` factor
/// keeps the lobe's reflected energy roughly independent of its width, so `specular` reads as the
/// fraction of light reflected specularly.
///
/// With a microfacet lobe the surface is a coat over a diffuse base: the coat reflects
/// `E·cos(i)·f_GGX` and the base receives only what the coat lets through, so its albedo term is
/// scaled by `1 − F(cos i)` (by `1 − f0` for the Earthshine). The total then stays below the
/// incident energy for any albedo ≤ 1, which [`super::SimSpec::validate`] checks.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Material {
    pub albedo: f64,
    pub specular: f64,
    pub shininess: f64,
    /// The glinting lobe of a rough conductor (absent in every material but the glinting ones,
    /// and in specs written before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub microfacet: Option<Microfacet>,
}

impl Material {
    /// A purely diffuse surface.
    pub const fn lambertian(albedo: f64) -> Material {
        Material { albedo, specular: 0.0, shininess: 1.0, microfacet: None }
    }
    /// A GGX rough conductor of roughness `alpha` and normal-incidence reflectance `f0` over a
    /// diffuse base of `albedo`.
    pub const fn rough_conductor(alpha: f64, f0: f64, albedo: f64) -> Material {
        Material { albedo, specular: 0.0, shininess: 1.0, microfacet: Some(Microfacet { alpha, f0 }) }
    }
    /// Gold/silver multi-layer insulation: bright, crinkled, a broad moderate lobe.
    pub const MLI_FOIL: Material = Material { albedo: 0.6, specular: 0.15, shininess: 12.0, microfacet: None };
    /// Solar cells under cover glass: dark blue, a strong narrow glint.
    pub const SOLAR_CELL: Material = Material { albedo: 0.1, specular: 0.35, shininess: 250.0, microfacet: None };
    /// Silver interconnect gaps between cells.
    pub const CELL_GAP: Material = Material { albedo: 0.45, specular: 0.1, shininess: 20.0, microfacet: None };
    /// The white-painted back of a solar wing.
    pub const WING_BACK: Material = Material { albedo: 0.3, specular: 0.05, shininess: 8.0, microfacet: None };
    /// White paint (antenna reflector).
    pub const WHITE_PAINT: Material = Material::lambertian(0.8);
    /// Bare or anodised metal (booms, mast).
    pub const METAL: Material = Material { albedo: 0.4, specular: 0.25, shininess: 40.0, microfacet: None };
    /// Polished solar cells seen as a physically based renderer models them: a rough conductor
    /// (GGX α = 0.05, f0 = 0.9) over a dark blue base. Toward the sun's mirror direction its
    /// radiance is about 30× the sun's irradiance; with the half-way vector 5° off the normal it
    /// is about 16× fainter, 10° off about 170× (the GGX tail), and the base under the coat adds
    /// less than 0.003: the glint and the dim wing around it.
    pub const GLINT_CELL: Material = Material::rough_conductor(0.05, 0.9, 0.08);
    /// Dark grey thermal paint: a dim, matte bus, darker than a wing even away from its glint.
    pub const DARK_PAINT: Material = Material::lambertian(0.15);
    /// Carbon-fibre tubes (booms, antennas): dark and matte, so nothing but the wing glints.
    pub const CARBON: Material = Material::lambertian(0.2);
}

/// A regular grid of solar cells on a plate's front, separated by gaps of another material.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CellGrid {
    /// Cells along the plate's u axis.
    pub n_u: u32,
    /// Cells along the plate's v axis.
    pub n_v: u32,
    /// Width of the gap between cells as a fraction of a cell's pitch (0..1).
    pub gap_fraction: f64,
    pub gap: Material,
}

/// One analytic shape, in body-frame metres. Vectors need not be unit length; they are
/// normalised (and made orthogonal where stated) when the scene is compiled.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Shape {
    /// A closed box: centre, half extents along its own x/y/z axes; `z_axis = x_axis × y_axis`
    /// (`y_axis` is orthogonalised against `x_axis`).
    Cuboid { center: [f64; 3], half: [f64; 3], x_axis: [f64; 3], y_axis: [f64; 3] },
    /// A flat rectangle of zero thickness; its front faces `u_axis × v_axis`.
    Plate { center: [f64; 3], u_axis: [f64; 3], v_axis: [f64; 3], half_u: f64, half_v: f64, cells: Option<CellGrid> },
    /// A flat disc of zero thickness; its front faces `normal`.
    Disc { center: [f64; 3], normal: [f64; 3], radius: f64 },
    /// A paraboloidal reflector shell `r² = 4·focal_length·h` (h along `axis` from `apex`), cut at
    /// `radius`; the front is the concave side, which faces along `axis`.
    Paraboloid { apex: [f64; 3], axis: [f64; 3], focal_length: f64, radius: f64 },
    /// A closed circular cylinder from `base` along `axis` for `length`, with flat caps.
    Cylinder { base: [f64; 3], axis: [f64; 3], length: f64, radius: f64 },
}

/// A named part with front and back materials (closed solids use only `front`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Part {
    pub name: String,
    pub shape: Shape,
    pub front: Material,
    pub back: Material,
}

/// Everything that reflects light, in the satellite's body frame.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub parts: Vec<Part>,
}

/// Dimensions of the procedural satellite, in metres and degrees.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SatelliteShape {
    /// Bus size along body x, y, z.
    pub bus_size: [f64; 3],
    /// Boom length from the bus face to a wing's inner edge.
    pub boom_length: f64,
    /// One wing's length along x and width.
    pub wing_length: f64,
    pub wing_width: f64,
    /// Rotation of both wings about the body x axis: 0 has their cells facing −y; positive tips
    /// the cells toward +z.
    pub wing_tilt_deg: f64,
    pub dish_radius: f64,
    pub dish_focal_length: f64,
    pub mast_length: f64,
}

impl Default for SatelliteShape {
    fn default() -> Self {
        SatelliteShape {
            bus_size: [1.0, 0.9, 1.2],
            boom_length: 0.4,
            wing_length: 1.7,
            wing_width: 1.0,
            wing_tilt_deg: 12.0,
            dish_radius: 0.4,
            dish_focal_length: 0.3,
            mast_length: 0.7,
        }
    }
}

impl SatelliteShape {
    /// Tip-to-tip span along body x.
    pub fn span(&self) -> f64 {
        self.bus_size[0] + 2.0 * (self.boom_length + self.wing_length)
    }
}

/// Dimensions of the glinting satellite of the `glint` presets, in metres: a cylindrical bus along
/// body z, one solar wing on a boom along +x, and a whip antenna on the bus's top.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct WingedCylinderShape {
    pub bus_radius: f64,
    pub bus_length: f64,
    /// From the bus's side to the wing's inner edge.
    pub boom_length: f64,
    /// The wing's extent along the boom and across it.
    pub wing_length: f64,
    pub wing_width: f64,
    /// The direction the wing's cells face, body frame (need not be unit length): the wing's
    /// two-axis drive points it where the glint of the pass is to be. The wing's long edge is the
    /// boom axis (+x) made perpendicular to it, so a normal with an x component cants the wing
    /// about its inner edge.
    pub wing_normal: [f64; 3],
    pub whip_length: f64,
}

impl Default for WingedCylinderShape {
    fn default() -> Self {
        WingedCylinderShape {
            bus_radius: 0.7,
            bus_length: 1.8,
            boom_length: 0.6,
            wing_length: 3.4,
            wing_width: 1.3,
            wing_normal: [0.0, -1.0, 0.0],
            whip_length: 1.4,
        }
    }
}

impl WingedCylinderShape {
    /// From the bus's far side to the wing's tip, along body x, for a wing facing across the
    /// boom (a canted wing's tip falls short of it).
    pub fn span(&self) -> f64 {
        2.0 * self.bus_radius + self.boom_length + self.wing_length
    }
}

impl Scene {
    /// The procedural satellite: an MLI-covered bus, two cell-covered wings on booms along ±x,
    /// a white dish on a short stand on the +z face, tilted toward −y, and a thin mast on +z.
    pub fn satellite(shape: &SatelliteShape) -> Scene {
        let [bx, by, bz] = shape.bus_size.map(|s| 0.5 * s);
        let tilt = shape.wing_tilt_deg.to_radians();
        // Cells face n = (0, −cos τ, sin τ); v = n × u keeps u × v = n with u = +x.
        let wing_v = [0.0, tilt.sin(), tilt.cos()];
        let wing_center_x = bx + shape.boom_length + 0.5 * shape.wing_length;
        let cells = CellGrid { n_u: 6, n_v: 3, gap_fraction: 0.06, gap: Material::CELL_GAP };
        let mut parts = vec![Part {
            name: "bus".into(),
            shape: Shape::Cuboid {
                center: [0.0; 3],
                half: [bx, by, bz],
                x_axis: [1.0, 0.0, 0.0],
                y_axis: [0.0, 1.0, 0.0],
            },
            front: Material::MLI_FOIL,
            back: Material::MLI_FOIL,
        }];
        for (side, name) in [(1.0, "+x"), (-1.0, "-x")] {
            parts.push(Part {
                name: format!("boom {name}"),
                shape: Shape::Cylinder {
                    base: [side * bx, 0.0, 0.0],
                    axis: [side, 0.0, 0.0],
                    length: shape.boom_length,
                    radius: 0.03,
                },
                front: Material::METAL,
                back: Material::METAL,
            });
            parts.push(Part {
                name: format!("wing {name}"),
                shape: Shape::Plate {
                    center: [side * wing_center_x, 0.0, 0.0],
                    u_axis: [1.0, 0.0, 0.0],
                    v_axis: wing_v,
                    half_u: 0.5 * shape.wing_length,
                    half_v: 0.5 * shape.wing_width,
                    cells: Some(cells),
                },
                front: Material::SOLAR_CELL,
                back: Material::WING_BACK,
            });
        }
        let dish_foot = [-0.15, -0.05, bz];
        let stand = 0.18;
        parts.push(Part {
            name: "dish stand".into(),
            shape: Shape::Cylinder { base: dish_foot, axis: [0.0, 0.0, 1.0], length: stand, radius: 0.05 },
            front: Material::METAL,
            back: Material::METAL,
        });
        parts.push(Part {
            name: "dish".into(),
            shape: Shape::Paraboloid {
                apex: [dish_foot[0], dish_foot[1], bz + stand],
                axis: [0.0, -0.5, 1.0],
                focal_length: shape.dish_focal_length,
                radius: shape.dish_radius,
            },
            front: Material::WHITE_PAINT,
            back: Material::lambertian(0.7),
        });
        parts.push(Part {
            name: "mast".into(),
            shape: Shape::Cylinder {
                base: [0.3, 0.25, bz],
                axis: [0.0, 0.0, 1.0],
                length: shape.mast_length,
                radius: 0.03,
            },
            front: Material::METAL,
            back: Material::METAL,
        });
        Scene { parts }
    }
}

impl Scene {
    /// The glinting satellite: a dim, matte cylindrical bus, a carbon boom along +x carrying one
    /// wing of polished cells ([`Material::GLINT_CELL`], interconnect gaps of
    /// [`Material::CELL_GAP`]) facing `shape.wing_normal`, and a whip antenna up from the bus's top.
    /// The body origin is the middle of the span, so the object stays about the frame centre as
    /// it turns, whichever way the wing points.
    pub fn winged_cylinder(shape: &WingedCylinderShape) -> Scene {
        let half_span = 0.5 * shape.span();
        let bus_x = -half_span + shape.bus_radius;
        let half_length = 0.5 * shape.bus_length;
        let normal = DVec3::from_array(shape.wing_normal).try_normalize().unwrap_or(DVec3::NEG_Y);
        // The wing's long edge follows the boom as closely as its facing allows (u × v = normal),
        // and its inner edge hangs from the boom's end, where a two-axis drive would hold it.
        let u = (DVec3::X - normal * normal.x).try_normalize().unwrap_or_else(|| normal.any_orthonormal_vector());
        let v = normal.cross(u);
        let boom_end = DVec3::new(half_span - shape.wing_length, 0.0, 0.0);
        let wing_center = boom_end + u * (0.5 * shape.wing_length);
        let cells = CellGrid { n_u: 8, n_v: 3, gap_fraction: 0.04, gap: Material::CELL_GAP };
        let parts = vec![
            Part {
                name: "bus".into(),
                shape: Shape::Cylinder {
                    base: [bus_x, 0.0, -half_length],
                    axis: [0.0, 0.0, 1.0],
                    length: shape.bus_length,
                    radius: shape.bus_radius,
                },
                front: Material::DARK_PAINT,
                back: Material::DARK_PAINT,
            },
            Part {
                name: "boom".into(),
                shape: Shape::Cylinder {
                    base: [bus_x + shape.bus_radius, 0.0, 0.0],
                    axis: [1.0, 0.0, 0.0],
                    length: shape.boom_length,
                    radius: 0.03,
                },
                front: Material::CARBON,
                back: Material::CARBON,
            },
            Part {
                name: "wing".into(),
                shape: Shape::Plate {
                    center: wing_center.to_array(),
                    u_axis: u.to_array(),
                    v_axis: v.to_array(),
                    half_u: 0.5 * shape.wing_length,
                    half_v: 0.5 * shape.wing_width,
                    cells: Some(cells),
                },
                front: Material::GLINT_CELL,
                back: Material::WING_BACK,
            },
            Part {
                name: "whip".into(),
                shape: Shape::Cylinder {
                    base: [bus_x - 0.4 * shape.bus_radius, 0.3 * shape.bus_radius, half_length],
                    axis: [0.0, 0.0, 1.0],
                    length: shape.whip_length,
                    radius: 0.015,
                },
                front: Material::CARBON,
                back: Material::CARBON,
            },
        ];
        Scene { parts }
    }
}

/// A ray–surface intersection.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter (distance, for a unit direction).
    pub t: f64,
    pub point: DVec3,
    /// Unit surface normal on the side the ray came from.
    pub normal: DVec3,
    pub material: Material,
}

#[derive(Clone, Debug)]
enum Geom {
    Cuboid { center: DVec3, axes: [DVec3; 3], half: DVec3 },
    Plate { center: DVec3, u: DVec3, v: DVec3, n: DVec3, half_u: f64, half_v: f64, cells: Option<CellGrid> },
    Disc { center: DVec3, n: DVec3, radius: f64 },
    Paraboloid { apex: DVec3, ex: DVec3, ey: DVec3, ez: DVec3, focal: f64, radius: f64 },
    Cylinder { base: DVec3, axis: DVec3, length: f64, radius: f64 },
}

#[derive(Clone, Debug)]
struct Prim {
    geom: Geom,
    front: Material,
    back: Material,
    bound_center: DVec3,
    bound_radius: f64,
}

/// A scene ready for ray casting.
#[derive(Clone, Debug)]
pub struct CompiledScene {
    prims: Vec<Prim>,
    /// A sphere containing every part (radius 0 for an empty scene).
    pub bound_center: DVec3,
    pub bound_radius: f64,
}

fn v3(a: [f64; 3]) -> DVec3 {
    DVec3::from_array(a)
}

/// Two unit vectors completing `n` (unit) to an orthonormal basis.
fn basis_around(n: DVec3) -> (DVec3, DVec3) {
    let helper = if n.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let a = n.cross(helper).normalize();
    (a, n.cross(a))
}

impl CompiledScene {
    pub fn new(scene: &Scene) -> CompiledScene {
        let prims: Vec<Prim> = scene.parts.iter().map(compile_part).collect();
        let (bound_center, bound_radius) = if prims.is_empty() {
            (DVec3::ZERO, 0.0)
        } else {
            // A sphere about the centroid of the part spheres: not minimal, but always enclosing.
            let c = prims.iter().map(|p| p.bound_center).sum::<DVec3>() / prims.len() as f64;
            let r = prims.iter().map(|p| (p.bound_center - c).length() + p.bound_radius).fold(0.0, f64::max);
            (c, r)
        };
        CompiledScene { prims, bound_center, bound_radius }
    }

    pub fn is_empty(&self) -> bool {
        self.prims.is_empty()
    }

    /// Axis-aligned bounding box of all parts in the body frame (`None` for an empty scene).
    pub fn aabb(&self) -> Option<(DVec3, DVec3)> {
        self.prims.iter().map(Prim::aabb).reduce(|(lo_a, hi_a), (lo_b, hi_b)| (lo_a.min(lo_b), hi_a.max(hi_b)))
    }

    /// The largest edge of [`CompiledScene::aabb`] (0 for an empty scene): the object's size.
    pub fn aabb_max_edge(&self) -> f64 {
        self.aabb().map_or(0.0, |(lo, hi)| (hi - lo).max_element())
    }

    /// Whether a ray (unit `dir`) passes within the scene's bounding sphere.
    #[inline]
    pub fn ray_may_hit(&self, origin: DVec3, dir: DVec3) -> bool {
        !self.prims.is_empty() && ray_near_sphere(origin, dir, self.bound_center, self.bound_radius)
    }

    /// The nearest hit with `t` in `(t_min, t_max)`.
    pub fn intersect(&self, origin: DVec3, dir: DVec3, t_min: f64, t_max: f64) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut t_best = t_max;
        for prim in &self.prims {
            if !ray_near_sphere(origin, dir, prim.bound_center, prim.bound_radius) {
                continue;
            }
            if let Some(hit) = prim.intersect(origin, dir, t_min, t_best) {
                t_best = hit.t;
                best = Some(hit);
            }
        }
        best
    }

    /// Whether anything lies along the ray beyond `t_min` (a shadow ray toward the sun).
    pub fn occluded(&self, origin: DVec3, dir: DVec3, t_min: f64) -> bool {
        self.prims.iter().any(|prim| {
            ray_near_sphere(origin, dir, prim.bound_center, prim.bound_radius)
                && prim.intersect(origin, dir, t_min, f64::INFINITY).is_some()
        })
    }
}

/// Whether the ray's line comes within `radius` of `center` and the sphere is not wholly behind
/// the origin.
#[inline]
fn ray_near_sphere(origin: DVec3, dir: DVec3, center: DVec3, radius: f64) -> bool {
    let oc = center - origin;
    let along = oc.dot(dir);
    let perp2 = oc.length_squared() - along * along;
    perp2 <= radius * radius && along + radius >= 0.0
}

fn compile_part(part: &Part) -> Prim {
    let (geom, bound_center, bound_radius) = match &part.shape {
        Shape::Cuboid { center, half, x_axis, y_axis } => {
            let ex = v3(*x_axis).normalize();
            let ey = (v3(*y_axis) - ex * ex.dot(v3(*y_axis))).normalize();
            let ez = ex.cross(ey);
            let half = v3(*half).abs();
            (Geom::Cuboid { center: v3(*center), axes: [ex, ey, ez], half }, v3(*center), half.length())
        }
        Shape::Plate { center, u_axis, v_axis, half_u, half_v, cells } => {
            let u = v3(*u_axis).normalize();
            let v = (v3(*v_axis) - u * u.dot(v3(*v_axis))).normalize();
            let n = u.cross(v);
            let r = half_u.hypot(*half_v);
            (
                Geom::Plate { center: v3(*center), u, v, n, half_u: half_u.abs(), half_v: half_v.abs(), cells: *cells },
                v3(*center),
                r,
            )
        }
        Shape::Disc { center, normal, radius } => (
            Geom::Disc { center: v3(*center), n: v3(*normal).normalize(), radius: radius.abs() },
            v3(*center),
            radius.abs(),
        ),
        Shape::Paraboloid { apex, axis, focal_length, radius } => {
            let ez = v3(*axis).normalize();
            let (ex, ey) = basis_around(ez);
            let focal = focal_length.abs();
            let depth = radius * radius / (4.0 * focal);
            let center = v3(*apex) + ez * (0.5 * depth);
            (
                Geom::Paraboloid { apex: v3(*apex), ex, ey, ez, focal, radius: radius.abs() },
                center,
                radius.hypot(0.5 * depth),
            )
        }
        Shape::Cylinder { base, axis, length, radius } => {
            let a = v3(*axis).normalize();
            let center = v3(*base) + a * (0.5 * length);
            (
                Geom::Cylinder { base: v3(*base), axis: a, length: length.abs(), radius: radius.abs() },
                center,
                radius.hypot(0.5 * length),
            )
        }
    };
    // A hair of slack so rays grazing a part's bounding sphere are not culled by rounding.
    Prim { geom, front: part.front, back: part.back, bound_center, bound_radius: bound_radius * (1.0 + 1e-9) + 1e-9 }
}

/// Bounding box of a disc of `radius` about `center` with unit `normal`.
fn disc_aabb(center: DVec3, normal: DVec3, radius: f64) -> (DVec3, DVec3) {
    let ext = (DVec3::ONE - normal * normal).max(DVec3::ZERO).to_array().map(f64::sqrt);
    let ext = DVec3::from_array(ext) * radius;
    (center - ext, center + ext)
}

fn union(a: (DVec3, DVec3), b: (DVec3, DVec3)) -> (DVec3, DVec3) {
    (a.0.min(b.0), a.1.max(b.1))
}

impl Prim {
    fn aabb(&self) -> (DVec3, DVec3) {
        match &self.geom {
            Geom::Cuboid { center, axes, half } => {
                let ext = axes[0].abs() * half.x + axes[1].abs() * half.y + axes[2].abs() * half.z;
                (*center - ext, *center + ext)
            }
            Geom::Plate { center, u, v, half_u, half_v, .. } => {
                let ext = u.abs() * *half_u + v.abs() * *half_v;
                (*center - ext, *center + ext)
            }
            Geom::Disc { center, n, radius } => disc_aabb(*center, *n, *radius),
            Geom::Paraboloid { apex, ez, focal, radius, .. } => {
                let rim = *apex + *ez * (radius * radius / (4.0 * focal));
                union((*apex, *apex), disc_aabb(rim, *ez, *radius))
            }
            Geom::Cylinder { base, axis, length, radius } => {
                union(disc_aabb(*base, *axis, *radius), disc_aabb(*base + *axis * *length, *axis, *radius))
            }
        }
    }

    fn intersect(&self, o: DVec3, d: DVec3, t_min: f64, t_max: f64) -> Option<Hit> {
        let within = |t: f64| t > t_min && t < t_max;
        match &self.geom {
            Geom::Cuboid { center, axes, half } => {
                let rel = o - *center;
                let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
                let (mut near_axis, mut far_axis) = (0usize, 0usize);
                for i in 0..3 {
                    let ol = rel.dot(axes[i]);
                    let dl = d.dot(axes[i]);
                    let h = half[i];
                    if dl.abs() < 1e-300 {
                        if ol.abs() > h {
                            return None;
                        }
                        continue;
                    }
                    let (mut t0, mut t1) = ((-h - ol) / dl, (h - ol) / dl);
                    if t0 > t1 {
                        std::mem::swap(&mut t0, &mut t1);
                    }
                    if t0 > t_near {
                        t_near = t0;
                        near_axis = i;
                    }
                    if t1 < t_far {
                        t_far = t1;
                        far_axis = i;
                    }
                }
                if t_near > t_far {
                    return None;
                }
                let (t, axis) = if within(t_near) {
                    (t_near, near_axis)
                } else if within(t_far) {
                    (t_far, far_axis)
                } else {
                    return None;
                };
                // The face normal along the slab axis, pointing back toward the ray.
                let a = axes[axis];
                let normal = if d.dot(a) > 0.0 { -a } else { a };
                Some(Hit { t, point: o + d * t, normal, material: self.front })
            }
            Geom::Plate { center, u, v, n, half_u, half_v, cells } => {
                let denom = d.dot(*n);
                if denom.abs() < 1e-15 {
                    return None;
                }
                let t = (*center - o).dot(*n) / denom;
                if !within(t) {
                    return None;
                }
                let p = o + d * t;
                let (lu, lv) = ((p - *center).dot(*u), (p - *center).dot(*v));
                if lu.abs() > *half_u || lv.abs() > *half_v {
                    return None;
                }
                let from_front = denom < 0.0;
                let material = if from_front {
                    match cells {
                        Some(grid) if in_cell_gap(grid, lu / half_u, lv / half_v) => grid.gap,
                        _ => self.front,
                    }
                } else {
                    self.back
                };
                Some(Hit { t, point: p, normal: if from_front { *n } else { -*n }, material })
            }
            Geom::Disc { center, n, radius } => {
                let denom = d.dot(*n);
                if denom.abs() < 1e-15 {
                    return None;
                }
                let t = (*center - o).dot(*n) / denom;
                if !within(t) {
                    return None;
                }
                let p = o + d * t;
                if (p - *center).length_squared() > radius * radius {
                    return None;
                }
                let from_front = denom < 0.0;
                Some(Hit {
                    t,
                    point: p,
                    normal: if from_front { *n } else { -*n },
                    material: if from_front { self.front } else { self.back },
                })
            }
            Geom::Paraboloid { apex, ex, ey, ez, focal, radius } => {
                let rel = o - *apex;
                let (ox, oy, oz) = (rel.dot(*ex), rel.dot(*ey), rel.dot(*ez));
                let (dx, dy, dz) = (d.dot(*ex), d.dot(*ey), d.dot(*ez));
                let f4 = 4.0 * focal;
                // (ox + t dx)² + (oy + t dy)² = 4f (oz + t dz)
                let qa = dx * dx + dy * dy;
                let qb = 2.0 * (ox * dx + oy * dy) - f4 * dz;
                let qc = ox * ox + oy * oy - f4 * oz;
                let roots = solve_quadratic(qa, qb, qc)?;
                for t in roots {
                    if !within(t) {
                        continue;
                    }
                    let (x, y) = (ox + t * dx, oy + t * dy);
                    if x * x + y * y > radius * radius {
                        continue;
                    }
                    // Inward (concave-side) normal of x² + y² − 4f z = 0.
                    let inward = (*ex * (-2.0 * x) + *ey * (-2.0 * y) + *ez * f4).normalize();
                    let from_front = d.dot(inward) < 0.0;
                    return Some(Hit {
                        t,
                        point: o + d * t,
                        normal: if from_front { inward } else { -inward },
                        material: if from_front { self.front } else { self.back },
                    });
                }
                None
            }
            Geom::Cylinder { base, axis, length, radius } => {
                let rel = o - *base;
                let (oa, da) = (rel.dot(*axis), d.dot(*axis));
                let oc = rel - *axis * oa;
                let dc = d - *axis * da;
                let mut best: Option<(f64, DVec3)> = None;
                let mut consider = |t: f64, normal: DVec3| {
                    if within(t) && best.is_none_or(|(tb, _)| t < tb) {
                        best = Some((t, normal));
                    }
                };
                if let Some(roots) =
                    solve_quadratic(dc.length_squared(), 2.0 * oc.dot(dc), oc.length_squared() - radius * radius)
                {
                    for t in roots {
                        let s = oa + t * da;
                        if (0.0..=*length).contains(&s) {
                            let radial = (oc + dc * t) / *radius;
                            consider(t, radial);
                        }
                    }
                }
                if da.abs() > 1e-15 {
                    for (s_cap, cap_normal) in [(0.0, -*axis), (*length, *axis)] {
                        let t = (s_cap - oa) / da;
                        if (oc + dc * t).length_squared() <= radius * radius {
                            consider(t, cap_normal);
                        }
                    }
                }
                best.map(|(t, normal)| {
                    let normal = if normal.dot(d) > 0.0 { -normal } else { normal };
                    Hit { t, point: o + d * t, normal, material: self.front }
                })
            }
        }
    }
}

/// Whether plate-normalised coordinates (−1..1 each) fall in a gap between cells.
fn in_cell_gap(grid: &CellGrid, su: f64, sv: f64) -> bool {
    let frac = |s: f64, n: u32| {
        let x = (s + 1.0) * 0.5 * n.max(1) as f64;
        x - x.floor()
    };
    let half_gap = 0.5 * grid.gap_fraction;
    let (fu, fv) = (frac(su, grid.n_u), frac(sv, grid.n_v));
    fu < half_gap || fu > 1.0 - half_gap || fv < half_gap || fv > 1.0 - half_gap
}

/// Real roots of a·t² + b·t + c = 0 in ascending order, in the numerically stable form; a linear
/// equation when `a` vanishes (a ray parallel to a paraboloid's axis).
fn solve_quadratic(a: f64, b: f64, c: f64) -> Option<[f64; 2]> {
    if a.abs() < 1e-14 * (b.abs() + c.abs()).max(1e-300) {
        if b.abs() < 1e-300 {
            return None;
        }
        let t = -c / b;
        return Some([t, t]);
    }
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let q = -0.5 * (b + b.signum() * disc.sqrt());
    let (t0, t1) = if q == 0.0 { (0.0, 0.0) } else { (q / a, c / q) };
    Some(if t0 <= t1 { [t0, t1] } else { [t1, t0] })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn single(shape: Shape) -> CompiledScene {
        CompiledScene::new(&Scene {
            parts: vec![Part {
                name: "p".into(),
                shape,
                front: Material::lambertian(0.5),
                back: Material::lambertian(0.2),
            }],
        })
    }

    #[test]
    fn box_hit_distance_and_normal() {
        let s = single(Shape::Cuboid {
            center: [0.0; 3],
            half: [1.0, 2.0, 3.0],
            x_axis: [1.0, 0.0, 0.0],
            y_axis: [0.0, 1.0, 0.0],
        });
        let h = s.intersect(DVec3::new(0.3, -10.0, 0.5), DVec3::Y, 1e-9, f64::INFINITY).unwrap();
        assert!((h.t - 8.0).abs() < 1e-12);
        assert!((h.normal - DVec3::NEG_Y).length() < 1e-12);
        assert!(s.intersect(DVec3::new(1.2, -10.0, 0.5), DVec3::Y, 1e-9, f64::INFINITY).is_none());
    }

    #[test]
    fn plate_sides_and_cells() {
        let s = single(Shape::Plate {
            center: [0.0; 3],
            u_axis: [1.0, 0.0, 0.0],
            v_axis: [0.0, 0.0, 1.0],
            half_u: 1.0,
            half_v: 0.5,
            cells: None,
        });
        // Front is x × z = −y.
        let front = s.intersect(DVec3::new(0.2, -5.0, 0.1), DVec3::Y, 0.0, f64::INFINITY).unwrap();
        assert_eq!(front.material.albedo, 0.5);
        assert!((front.normal - DVec3::NEG_Y).length() < 1e-12);
        let back = s.intersect(DVec3::new(0.2, 5.0, 0.1), DVec3::NEG_Y, 0.0, f64::INFINITY).unwrap();
        assert_eq!(back.material.albedo, 0.2);
        assert!(s.intersect(DVec3::new(0.2, -5.0, 0.6), DVec3::Y, 0.0, f64::INFINITY).is_none());
        let grid = CellGrid { n_u: 2, n_v: 1, gap_fraction: 0.1, gap: Material::lambertian(0.9) };
        assert!(in_cell_gap(&grid, 0.0, 0.0), "the middle of a 2-cell row is a gap");
        assert!(!in_cell_gap(&grid, 0.5, 0.0));
    }

    #[test]
    fn paraboloid_depth_at_rim_and_apex() {
        let s = single(Shape::Paraboloid { apex: [0.0; 3], axis: [0.0, 0.0, 1.0], focal_length: 0.25, radius: 0.5 });
        // Straight down the axis from above: the apex, seen from the concave (front) side.
        let h = s.intersect(DVec3::new(0.0, 0.0, 5.0), DVec3::NEG_Z, 0.0, f64::INFINITY).unwrap();
        assert!((h.t - 5.0).abs() < 1e-12);
        assert_eq!(h.material.albedo, 0.5);
        // At r = 0.4 the surface is at h = r²/(4f) = 0.16.
        let h = s.intersect(DVec3::new(0.4, 0.0, 5.0), DVec3::NEG_Z, 0.0, f64::INFINITY).unwrap();
        assert!((h.point.z - 0.16).abs() < 1e-12);
        // From below, the convex back.
        let h = s.intersect(DVec3::new(0.4, 0.0, -5.0), DVec3::Z, 0.0, f64::INFINITY).unwrap();
        assert_eq!(h.material.albedo, 0.2);
        assert!(s.intersect(DVec3::new(0.6, 0.0, 5.0), DVec3::NEG_Z, 0.0, f64::INFINITY).is_none());
    }

    #[test]
    fn cylinder_side_and_cap() {
        let s = single(Shape::Cylinder { base: [0.0; 3], axis: [0.0, 0.0, 1.0], length: 2.0, radius: 0.5 });
        let h = s.intersect(DVec3::new(-5.0, 0.0, 1.0), DVec3::X, 0.0, f64::INFINITY).unwrap();
        assert!((h.t - 4.5).abs() < 1e-12);
        assert!((h.normal - DVec3::NEG_X).length() < 1e-12);
        let h = s.intersect(DVec3::new(0.1, 0.2, 7.0), DVec3::NEG_Z, 0.0, f64::INFINITY).unwrap();
        assert!((h.t - 5.0).abs() < 1e-12);
        assert!((h.normal - DVec3::Z).length() < 1e-12);
        assert!(s.intersect(DVec3::new(-5.0, 0.0, 2.1), DVec3::X, 0.0, f64::INFINITY).is_none());
    }

    #[test]
    fn winged_cylinder_is_centred_and_its_wing_faces_where_asked() {
        let normal = DVec3::new(0.1, -0.8, 0.3).normalize();
        let shape = WingedCylinderShape { wing_normal: normal.to_array(), ..WingedCylinderShape::default() };
        let s = CompiledScene::new(&Scene::winged_cylinder(&shape));
        let (lo, hi) = s.aabb().unwrap();
        // The span is centred on the body origin (the wing's cant only shortens it a little).
        assert!((lo.x + 0.5 * shape.span()).abs() < 1e-12, "bus side at {}", lo.x);
        assert!(hi.x <= 0.5 * shape.span() + 1e-12 && hi.x > 0.45 * shape.span());
        // The wing's inner edge meets the boom's end.
        let boom_end = DVec3::new(0.5 * shape.span() - shape.wing_length, 0.0, 0.0);
        let u = (DVec3::X - normal * normal.x).normalize();
        let inner_edge = boom_end + u * 1e-3;
        let h = s.intersect(inner_edge + normal * 20.0, -normal, 0.0, f64::INFINITY).unwrap();
        assert!((h.point - inner_edge).length() < 1e-9, "the wing starts at {:?}", h.point);
        // A ray straight down the wing's normal onto the middle of a cell meets the glinting front.
        // (8 cells along the wing: its centre is a gap, half a cell pitch along u is a cell.)
        let cell_middle = boom_end + u * (0.5 * shape.wing_length + 0.5 * shape.wing_length / 8.0);
        let h = s.intersect(cell_middle + normal * 20.0, -normal, 0.0, f64::INFINITY).unwrap();
        assert_eq!(h.material, Material::GLINT_CELL);
        assert!((h.normal - normal).length() < 1e-12);
        let back = s.intersect(cell_middle - normal * 20.0, normal, 0.0, f64::INFINITY).unwrap();
        assert_eq!(back.material, Material::WING_BACK);
    }

    #[test]
    fn satellite_bound_contains_the_wing_tips() {
        let shape = SatelliteShape::default();
        let s = CompiledScene::new(&Scene::satellite(&shape));
        assert!((shape.span() - 5.2).abs() < 1e-12);
        let tip = DVec3::new(0.5 * shape.span(), 0.0, 0.0);
        assert!((tip - s.bound_center).length() <= s.bound_radius);
        // A ray along −y through the wing's middle hits the cell side.
        let h = s.intersect(DVec3::new(1.75, -10.0, 0.05), DVec3::Y, 0.0, f64::INFINITY).unwrap();
        assert!(h.material == Material::SOLAR_CELL || h.material == Material::CELL_GAP);
    }
}
