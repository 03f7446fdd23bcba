//! Cameras: how a pixel of a training frame becomes a ray through the object's box, and how a
//! gradient on that ray flows back into the camera's parameters.
//!
//! Two models. `Orthographic` is the telescope camera: a satellite 500–2000 km away seen through a
//! field of arcseconds projects orthographically, so a frame has a rotation about the object centre,
//! an image-plane offset and a scale (the range), and no focal. `Pinhole` is NeRF-- as published: a
//! camera-to-world rotation and translation per frame and one focal. Its translation is counted
//! from the point its rotation orbits the camera to (`Pinhole::centre`): the same poses as
//! NeRF--'s free translation, but a rotation alone keeps the box in view, so a shared sweep turns
//! the camera about the object as it turns an orthographic one. Rotations are axis-angle
//! vectors (`so3_exp`), the parametrisation NeRF-- uses. The math here runs in f64 because it is
//! per ray, not per sample, and so cheap; the hot per-sample loop gets f32 rays. This module does
//! not sample along rays or touch the field: it only maps pixels to rays and back.
//!
//! Image coordinates: pixel (u, v) has its centre at (u + 0.5, v + 0.5), u to the right, v down the
//! rows. Orthographic image-plane coordinates `q` are scaled so the half-width of the frame is 1.
//! The orthographic camera frame is x right, y down, z forward (into the scene), right-handed.

use serde::{Deserialize, Serialize};

/// Half the diagonal of the unit box [-1, 1]³: every ray chord through the box lies within this
/// distance of the point where the ray passes the box centre.
pub const BOX_HALF_DIAGONAL: f64 = 1.732_050_807_568_877_2;

/// Distance from the box centre at which a pinhole camera sits (before its translation), looking
/// down its −z axis at the box (nerfmm's OpenGL convention). At NeRF--'s start f = W (a 53° field)
/// the frame spans 1.5 box half-widths at the box centre; a narrower known field of view starts
/// the focal longer (`setup::initial_focal_a`), and the frame then covers less of the box.
pub const PINHOLE_INIT_DISTANCE: f64 = 3.0;

/// A 3×3 matrix, rows first.
pub type Mat3 = [[f64; 3]; 3];

/// The camera of one frame, with all per-pass sharing (sweep, shared focal) already folded in.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Camera {
    Orthographic(Orthographic),
    Pinhole(Pinhole),
}

/// Orthographic projection: a body point X lands at image point q = s · (R X)_xy + t.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Orthographic {
    /// Axis-angle of the body-to-camera rotation R.
    pub rot: [f64; 3],
    /// Image-plane offset t of the box centre, in half-widths of the frame.
    pub offset: [f64; 2],
    /// ln s, where s is the frame's magnification (1: the box half-width fills the frame half-width).
    pub log_scale: f64,
}

/// Pinhole projection in nerfmm's convention: camera-to-world rotation R, camera centre
/// `R · (0, 0, PINHOLE_INIT_DISTANCE) + trans`, ray direction R · ((u − W/2)/f, −(v − H/2)/f, −1).
/// With `trans` = 0 the camera sits on a sphere about the box centre, looking at it: a rotation
/// alone orbits the object instead of turning the camera away from it, which is what a pass's
/// shared sweep and the pose search's starts mean.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pinhole {
    /// Axis-angle of the camera-to-world rotation.
    pub rot: [f64; 3],
    /// Translation of the camera centre from its initial position, in box half-widths.
    pub trans: [f64; 3],
    /// Focal length in pixels of the frame being rendered.
    pub focal_px: f64,
}

impl Pinhole {
    /// The camera centre in box coordinates.
    pub fn centre(&self) -> [f64; 3] {
        self.centre_at(&so3_exp(self.rot))
    }

    /// The centre for the camera-to-world rotation `r = so3_exp(self.rot)`, which the caller has.
    fn centre_at(&self, r: &Mat3) -> [f64; 3] {
        let d = PINHOLE_INIT_DISTANCE;
        [r[0][2] * d + self.trans[0], r[1][2] * d + self.trans[1], r[2][2] * d + self.trans[2]]
    }
}

/// A ray in box coordinates: points o + z·d for z in [z_near, z_far]. For the orthographic camera
/// |d| = 1 and z is the distance along the view axis from the plane through the box centre; for the
/// pinhole z is the depth along the camera's axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    pub o: [f64; 3],
    pub d: [f64; 3],
    pub z_near: f64,
    pub z_far: f64,
}

/// Gradient of a loss with respect to a `Camera`'s parameters (same layout as the camera).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CameraGrad {
    pub rot: [f64; 3],
    /// Orthographic: offset (x, y, unused); pinhole: translation.
    pub trans: [f64; 3],
    /// Orthographic: d/d ln s; pinhole: d/d focal_px.
    pub scale: f64,
}

impl CameraGrad {
    pub fn add_scaled(&mut self, other: &CameraGrad, k: f64) {
        for a in 0..3 {
            self.rot[a] += k * other.rot[a];
            self.trans[a] += k * other.trans[a];
        }
        self.scale += k * other.scale;
    }
}

impl Camera {
    /// The identity camera of a kind: orthographic looking along the body's +z, or the pinhole at
    /// its initial distance with focal f = W (a = 1).
    pub fn identity(kind: CameraKind, width: usize) -> Camera {
        match kind {
            CameraKind::Orthographic => {
                Camera::Orthographic(Orthographic { rot: [0.0; 3], offset: [0.0; 2], log_scale: 0.0 })
            }
            CameraKind::Pinhole => Camera::Pinhole(Pinhole { rot: [0.0; 3], trans: [0.0; 3], focal_px: width as f64 }),
        }
    }

    /// The camera of a kind whose body-to-camera rotation is `b2c` (x right, y down, z along the
    /// line of sight), everything else at its identity value. For the pinhole this orbits the
    /// camera about the box centre at its initial distance, so the box stays in view.
    pub fn from_rotation(kind: CameraKind, b2c: &Mat3, width: usize) -> Camera {
        match Camera::identity(kind, width) {
            Camera::Orthographic(c) => Camera::Orthographic(Orthographic { rot: so3_log(b2c), ..c }),
            Camera::Pinhole(c) => {
                // rotation_body_to_camera = flip · c2wᵀ, so c2w = b2cᵀ · flip (flip is its own inverse).
                let flip = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
                let c2w = mat_mul(&transpose(b2c), &flip);
                Camera::Pinhole(Pinhole { rot: so3_log(&c2w), trans: [0.0; 3], ..c })
            }
        }
    }

    pub fn kind(&self) -> CameraKind {
        match self {
            Camera::Orthographic(_) => CameraKind::Orthographic,
            Camera::Pinhole(_) => CameraKind::Pinhole,
        }
    }

    /// The rotation part as an axis-angle vector.
    pub fn rot(&self) -> [f64; 3] {
        match self {
            Camera::Orthographic(c) => c.rot,
            Camera::Pinhole(c) => c.rot,
        }
    }

    /// The body-to-camera rotation (for the pinhole the inverse of its camera-to-world rotation,
    /// with the OpenGL axes turned to x right, y down, z forward so both kinds compare to truth).
    pub fn rotation_body_to_camera(&self) -> Mat3 {
        match self {
            Camera::Orthographic(c) => so3_exp(c.rot),
            Camera::Pinhole(c) => {
                let c2w = so3_exp(c.rot);
                // OpenGL camera (x right, y up, z back) to vision camera (x right, y down, z forward).
                let flip = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
                mat_mul(&flip, &transpose(&c2w))
            }
        }
    }

    /// The ray through the centre of pixel (u, v) of a `width` × `height` frame.
    pub fn ray(&self, u: f64, v: f64, width: usize, height: usize) -> Ray {
        let (w, h) = (width as f64, height as f64);
        match self {
            Camera::Orthographic(c) => {
                let r = so3_exp(c.rot);
                let s = c.log_scale.exp();
                let q = ortho_image_coords(u, v, w, h);
                let p = [(q[0] - c.offset[0]) / s, (q[1] - c.offset[1]) / s, 0.0];
                let o = mat_t_vec(&r, p);
                let d = [r[2][0], r[2][1], r[2][2]];
                Ray { o, d, z_near: -BOX_HALF_DIAGONAL, z_far: BOX_HALF_DIAGONAL }
            }
            Camera::Pinhole(c) => {
                let r = so3_exp(c.rot);
                let dc = pinhole_dir_camera(u, v, w, h, c.focal_px);
                let d = mat_vec(&r, dc);
                let o = c.centre_at(&r);
                // Depth range that covers the box from any pose near the initial one; samples outside
                // the box are culled by the caller, so a loose range costs nothing.
                let dist = norm(o).max(BOX_HALF_DIAGONAL);
                Ray { o, d, z_near: (dist - BOX_HALF_DIAGONAL).max(0.0), z_far: dist + BOX_HALF_DIAGONAL }
            }
        }
    }

    /// Chain rule from ∂L/∂o and ∂L/∂d of `ray(u, v, …)` to the camera's parameters. Sample depths
    /// are fixed per ray (they do not depend on the pose), so this is exact.
    pub fn ray_backward(
        &self,
        u: f64,
        v: f64,
        width: usize,
        height: usize,
        grad_o: [f64; 3],
        grad_d: [f64; 3],
    ) -> CameraGrad {
        let (w, h) = (width as f64, height as f64);
        match self {
            Camera::Orthographic(c) => {
                let r = so3_exp(c.rot);
                let s = c.log_scale.exp();
                let q = ortho_image_coords(u, v, w, h);
                let p = [(q[0] - c.offset[0]) / s, (q[1] - c.offset[1]) / s, 0.0];
                let o = mat_t_vec(&r, p);
                let d = [r[2][0], r[2][1], r[2][2]];
                // d(Rᵀv)/dω = [Rᵀv]× J_r(ω), so ∂L/∂ω = J_rᵀ (g × Rᵀv) summed over both vectors.
                let x = add(cross(grad_o, o), cross(grad_d, d));
                let rot = mat_t_vec(&right_jacobian(c.rot), x);
                let gp = mat_vec(&r, grad_o);
                CameraGrad { rot, trans: [-gp[0] / s, -gp[1] / s, 0.0], scale: -(gp[0] * p[0] + gp[1] * p[1]) }
            }
            Camera::Pinhole(c) => {
                let r = so3_exp(c.rot);
                let dc = pinhole_dir_camera(u, v, w, h, c.focal_px);
                // d(Rv)/dω = −R[v]× J_r(ω), so ∂L/∂ω = J_rᵀ (v × Rᵀg), for the direction R·dc and
                // for the orbiting centre R·(0, 0, D) alike.
                let rtg = mat_t_vec(&r, grad_d);
                let orbit = [0.0, 0.0, PINHOLE_INIT_DISTANCE];
                let x = add(cross(dc, rtg), cross(orbit, mat_t_vec(&r, grad_o)));
                let rot = mat_t_vec(&right_jacobian(c.rot), x);
                let f = c.focal_px;
                let scale = rtg[0] * (-dc[0] / f) + rtg[1] * (-dc[1] / f);
                CameraGrad { rot, trans: grad_o, scale }
            }
        }
    }
}

/// Which camera model a pass uses, after `"auto"` has been resolved.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraKind {
    Orthographic,
    Pinhole,
}

/// Orthographic image-plane coordinates of a pixel centre: the frame's half-width is 1.
#[inline]
pub fn ortho_image_coords(u: f64, v: f64, w: f64, h: f64) -> [f64; 2] {
    let half = 0.5 * w;
    [(u + 0.5 - half) / half, (v + 0.5 - 0.5 * h) / half]
}

/// Inverse of `ortho_image_coords`: the pixel (continuous, centre at +0.5) of image point q.
#[inline]
pub fn ortho_pixel_of(q: [f64; 2], w: f64, h: f64) -> [f64; 2] {
    let half = 0.5 * w;
    [q[0] * half + half - 0.5, q[1] * half + 0.5 * h - 0.5]
}

#[inline]
fn pinhole_dir_camera(u: f64, v: f64, w: f64, h: f64, f: f64) -> [f64; 3] {
    [(u + 0.5 - 0.5 * w) / f, -(v + 0.5 - 0.5 * h) / f, -1.0]
}

/// Rodrigues: the rotation matrix of axis-angle ω.
pub fn so3_exp(w: [f64; 3]) -> Mat3 {
    let th2 = dot(w, w);
    let th = th2.sqrt();
    // Series below 1e-4 rad keep the coefficients accurate where sin θ / θ loses digits.
    let (a, b) = if th < 1e-4 { (1.0 - th2 / 6.0, 0.5 - th2 / 24.0) } else { (th.sin() / th, (1.0 - th.cos()) / th2) };
    let k = skew(w);
    let k2 = mat_mul(&k, &k);
    let mut r = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = if i == j { 1.0 } else { 0.0 } + a * k[i][j] + b * k2[i][j];
        }
    }
    r
}

/// The axis-angle vector of a rotation matrix (angle in [0, π]).
pub fn so3_log(r: &Mat3) -> [f64; 3] {
    let tr = r[0][0] + r[1][1] + r[2][2];
    let cos = ((tr - 1.0) * 0.5).clamp(-1.0, 1.0);
    let th = cos.acos();
    let v = [r[2][1] - r[1][2], r[0][2] - r[2][0], r[1][0] - r[0][1]];
    if th < 1e-6 {
        return [0.5 * v[0], 0.5 * v[1], 0.5 * v[2]];
    }
    if th > std::f64::consts::PI - 1e-4 {
        // Near π the antisymmetric part vanishes: take the axis from the symmetric part.
        let mut i = 0;
        for k in 1..3 {
            if r[k][k] > r[i][i] {
                i = k;
            }
        }
        let mut axis = [0.0; 3];
        let denom = (2.0 * (1.0 + r[i][i])).max(1e-12).sqrt();
        for k in 0..3 {
            axis[k] = (r[k][i] + if k == i { 1.0 } else { 0.0 }) / denom;
        }
        let n = norm(axis).max(1e-12);
        return [axis[0] / n * th, axis[1] / n * th, axis[2] / n * th];
    }
    let k = th / (2.0 * th.sin());
    [k * v[0], k * v[1], k * v[2]]
}

/// Angle of a rotation in degrees.
pub fn rotation_angle_deg(r: &Mat3) -> f64 {
    let tr = r[0][0] + r[1][1] + r[2][2];
    ((tr - 1.0) * 0.5).clamp(-1.0, 1.0).acos().to_degrees()
}

/// The right Jacobian of SO(3): exp(ω + δ) ≈ exp(ω) exp(J_r(ω) δ).
pub fn right_jacobian(w: [f64; 3]) -> Mat3 {
    let th2 = dot(w, w);
    let th = th2.sqrt();
    let (a, b) = if th < 1e-4 {
        (0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0)
    } else {
        ((1.0 - th.cos()) / th2, (th - th.sin()) / (th2 * th))
    };
    let k = skew(w);
    let k2 = mat_mul(&k, &k);
    let mut j = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            j[r][c] = if r == c { 1.0 } else { 0.0 } - a * k[r][c] + b * k2[r][c];
        }
    }
    j
}

pub fn skew(w: [f64; 3]) -> Mat3 {
    [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
}

pub fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    m
}

pub fn transpose(a: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = a[j][i];
        }
    }
    m
}

pub fn mat_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [dot(a[0], v), dot(a[1], v), dot(a[2], v)]
}

pub fn mat_t_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[1][0] * v[1] + a[2][0] * v[2],
        a[0][1] * v[0] + a[1][1] * v[1] + a[2][1] * v[2],
        a[0][2] * v[0] + a[1][2] * v[1] + a[2][2] * v[2],
    ]
}

#[inline]
pub fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline]
fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// Constant-rate extrapolation on SO(3) from two registered rotations: `prev` at time `t_prev`
/// and `last` at `t_last`, to time `t_new`. The step between them is taken in the body frame,
/// R_new = R_last · exp(k · log(R_prevᵀ R_last)) with k = (t_new − t_last)/(t_last − t_prev), which
/// is exact for any constant-rate rotation (a fixed axis at a fixed rate, in the body or the camera
/// frame alike: one is the other conjugated by R₀); it does not depend on which body frame the
/// rotations are expressed in. Equal times (no rate to measure) give `last`.
pub fn extrapolate_rotation(prev: &Mat3, t_prev: f64, last: &Mat3, t_last: f64, t_new: f64) -> Mat3 {
    let dt = t_last - t_prev;
    if !(dt.abs() > 0.0) || !dt.is_finite() || !t_new.is_finite() {
        return *last;
    }
    let k = (t_new - t_last) / dt;
    let step = so3_log(&mat_mul(&transpose(prev), last));
    mat_mul(last, &so3_exp([k * step[0], k * step[1], k * step[2]]))
}

/// The rotation in SO(3) nearest (Frobenius) to a 3×3 matrix, by polar decomposition through
/// Newton iterations (no SVD dependency; converges quadratically for the well-conditioned sums of
/// rotations that alignment produces).
pub fn project_to_so3(m: &Mat3) -> Mat3 {
    let mut x = *m;
    if det(&x) < 0.0 {
        // Reflect so Newton converges to the rotation, not the reflection, of the polar factor.
        for row in x.iter_mut() {
            row[2] = -row[2];
        }
    }
    for _ in 0..50 {
        let inv_t = transpose(&inverse(&x).unwrap_or(x));
        let mut next = [[0.0; 3]; 3];
        let mut diff = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                next[i][j] = 0.5 * (x[i][j] + inv_t[i][j]);
                diff += (next[i][j] - x[i][j]).abs();
            }
        }
        x = next;
        if diff < 1e-14 {
            break;
        }
    }
    x
}

pub fn det(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

pub fn inverse(m: &Mat3) -> Option<Mat3> {
    let d = det(m);
    if d.abs() < 1e-300 {
        return None;
    }
    let mut inv = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let (a, b) = ((j + 1) % 3, (j + 2) % 3);
            let (c, e) = ((i + 1) % 3, (i + 2) % 3);
            inv[i][j] = (m[a][c] * m[b][e] - m[a][e] * m[b][c]) / d;
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_log_round_trip() {
        for w in [[0.1, -0.2, 0.3], [1e-6, 0.0, 2e-6], [0.0, 3.0, 0.1]] {
            let back = so3_log(&so3_exp(w));
            for k in 0..3 {
                assert!((back[k] - w[k]).abs() < 1e-9, "{w:?} -> {back:?}");
            }
        }
    }

    /// Against the closed form R(t) = R₀ exp(t ω) (a body-fixed axis at a constant rate), with
    /// unequal spacing, extrapolation both forward and backward in time, and a step near π/2.
    #[test]
    fn extrapolation_follows_a_constant_rate_rotation() {
        let r0 = so3_exp([0.4, -1.1, 0.7]);
        let omega = [0.05, 0.9, -0.3];
        let at = |t: f64| mat_mul(&r0, &so3_exp([omega[0] * t, omega[1] * t, omega[2] * t]));
        for (tp, tl, tn) in [(0.0, 1.0, 2.0), (2.0, 2.5, 4.25), (1.0, 0.0, -1.7), (-0.3, 0.2, 1.6)] {
            let got = extrapolate_rotation(&at(tp), tp, &at(tl), tl, tn);
            let err = rotation_angle_deg(&mat_mul(&transpose(&got), &at(tn)));
            assert!(err < 1e-9, "t = {tp}, {tl} -> {tn}: {err:e}°");
        }
        // A constant rate about a camera-fixed axis is one about a body-fixed axis too
        // (exp(ωt) R₀ = R₀ exp(R₀ᵀω t)), so it is followed as exactly.
        let left = |t: f64| mat_mul(&so3_exp([omega[0] * t, omega[1] * t, omega[2] * t]), &r0);
        let got = extrapolate_rotation(&left(0.0), 0.0, &left(1.0), 1.0, 2.0);
        assert!(rotation_angle_deg(&mat_mul(&transpose(&got), &left(2.0))) < 1e-9);
        let r = so3_exp([0.1, 0.2, 0.3]);
        assert_eq!(extrapolate_rotation(&r0, 1.0, &r, 1.0, 3.0), r);
    }

    #[test]
    fn inverse_and_projection() {
        let r = so3_exp([0.3, 0.5, -0.2]);
        let i = inverse(&r).unwrap();
        let id = mat_mul(&r, &i);
        for a in 0..3 {
            for b in 0..3 {
                assert!((id[a][b] - if a == b { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
        let mut noisy = r;
        noisy[0][1] += 0.01;
        let p = project_to_so3(&noisy);
        assert!((det(&p) - 1.0).abs() < 1e-9);
        assert!(rotation_angle_deg(&mat_mul(&transpose(&p), &r)) < 1.0);
    }
}
