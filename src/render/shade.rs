//! The per-fragment math, CPU side: the reference that `shaders/relight.wgsl`
//! transcribes line by line.
//!
//! For each light: the direction toward it in world space (directional: fixed;
//! point: per fragment, with the inverse-square falloff), turned into the
//! fragment's tangent frame (t, b = sign·(n × t), n), rotated about the
//! normal by the texture's azimuth offset, then
//! [`crate::lighting::Grid::weights_dir`] gives four situations and the pole
//! plane (grid tables), or [`crate::lighting::Triangulation::weights_dir`]
//! up to three triangulation vertices, each standing for one situation or a
//! few merged near-duplicates (scattered tables); each is sampled
//! bilinearly at (u, v) and the blend is scaled by
//! [`crate::lighting::horizon_visibility`] and the light's intensity. The sum
//! over lights times the exposure is the linear output; sRGB encoding is
//! [`encode_srgb`].
//!
//! No cosine factor: ABTF planes are captured radiance and already contain
//! the foreshortening (see `horizon_visibility`).

use super::scene::{Light, any_perpendicular};
use crate::lighting::{Grid, GridWeights, Interpolation, horizon_visibility};
use glam::{DVec3, Vec3};

/// The tangent frame of a fragment from its interpolated normal and tangent
/// (xyz, sign): n normalized (the geometric `fallback_n` if degenerate),
/// t Gram-Schmidt against n (any perpendicular if degenerate), b = sign·(n × t).
pub fn tangent_frame(normal: Vec3, tangent: [f32; 4], fallback_n: Vec3) -> (Vec3, Vec3, Vec3) {
    // Thresholds as in the shader (length > 0, tangent length > 1e-20).
    let nl = normal.length();
    let n = if nl > 0.0 && nl.is_finite() {
        normal / nl
    } else {
        fallback_n.try_normalize().unwrap_or(Vec3::Z)
    };
    let t0 = Vec3::new(tangent[0], tangent[1], tangent[2]);
    let t = t0 - n * n.dot(t0);
    let tl = t.length();
    let t = if tl > 1e-20 && tl.is_finite() {
        t / tl
    } else {
        any_perpendicular(n)
    };
    let sign = if tangent[3] < 0.0 { -1.0 } else { 1.0 };
    (t, n.cross(t) * sign, n)
}

/// A light's world-space direction toward it from `pos`, and its intensity
/// there (falloff included); `None` when undefined (a point light at the
/// fragment) or zero.
pub fn light_at(light: &Light, pos: Vec3) -> Option<(Vec3, f32)> {
    match *light {
        Light::Directional {
            theta_deg,
            phi_deg,
            intensity,
        } => {
            let d = crate::lighting::dir_from_angles(theta_deg, phi_deg).as_vec3();
            (intensity > 0.0).then_some((d, intensity))
        }
        Light::Point {
            position_mm,
            intensity,
            reference_mm,
        } => {
            let v = Vec3::from_array(position_mm) - pos;
            let d2 = v.length_squared();
            if d2.is_nan() || d2 <= 1e-12 || intensity <= 0.0 {
                return None;
            }
            let l = v / d2.sqrt();
            Some((l, intensity * reference_mm * reference_mm / d2))
        }
    }
}

/// The light direction in the tangent frame, rotated by the azimuth offset
/// (cos, sin): what the situation lookup takes.
pub fn to_tangent(l: Vec3, frame: (Vec3, Vec3, Vec3), offset: (f32, f32)) -> Vec3 {
    let (t, b, n) = frame;
    let (x, y, z) = (l.dot(t), l.dot(b), l.dot(n));
    let (c, s) = offset;
    Vec3::new(c * x - s * y, s * x + c * y, z)
}

/// Number of situations an interpolation blends.
pub fn situation_count(interp: Interpolation<'_>) -> usize {
    match interp {
        Interpolation::Grid(g) => g.len(),
        Interpolation::Scattered(t) => t.situation_count(),
    }
}

/// Weights of one tangent-frame light direction and the visibility factor.
pub fn weights(grid: &Grid, lt: Vec3) -> (GridWeights, f32) {
    let d = DVec3::new(f64::from(lt.x), f64::from(lt.y), f64::from(lt.z));
    let vis = horizon_visibility(d) as f32;
    (grid.weights_dir(d), vis)
}

/// Bilinear lookup of an RGB plane at (u, v) with clamp-to-edge addressing,
/// the sampler's rule: texel coordinates x = u·W − 0.5, y = v·H − 0.5.
#[inline]
pub fn bilinear(plane: &[f32], w: u32, h: u32, uv: [f32; 2]) -> [f32; 3] {
    let x = uv[0] * w as f32 - 0.5;
    let y = uv[1] * h as f32 - 0.5;
    let (x, y) = (
        if x.is_finite() { x } else { 0.0 },
        if y.is_finite() { y } else { 0.0 },
    );
    let x0f = x.floor();
    let y0f = y.floor();
    let (fx, fy) = (x - x0f, y - y0f);
    let clampi = |v: f32, n: u32| (v.max(0.0) as i64).min(i64::from(n) - 1) as usize;
    let (x0, x1) = (clampi(x0f, w), clampi(x0f + 1.0, w));
    let (y0, y1) = (clampi(y0f, h), clampi(y0f + 1.0, h));
    let wu = w as usize;
    let at = |xx: usize, yy: usize| {
        let i = (yy * wu + xx) * 3;
        [plane[i], plane[i + 1], plane[i + 2]]
    };
    let (a, b, c, d) = (at(x0, y0), at(x1, y0), at(x0, y1), at(x1, y1));
    let mut out = [0.0; 3];
    for k in 0..3 {
        let top = a[k] + (b[k] - a[k]) * fx;
        let bot = c[k] + (d[k] - c[k]) * fx;
        out[k] = top + (bot - top) * fy;
    }
    out
}

/// Linear → sRGB transfer (IEC 61966-2-1), clamped to [0, 1]; NaN gives 0.
#[inline]
pub fn encode_srgb(c: f32) -> f32 {
    let c = if c.is_nan() { 0.0 } else { c.clamp(0.0, 1.0) };
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// sRGB-encoded 8-bit value of a linear one (round to nearest, as a unorm
/// render target stores the shader's encoded value).
#[inline]
pub fn encode_srgb8(c: f32) -> u8 {
    encode_unorm8(encode_srgb(c))
}

/// A [0, 1] value as unorm8, rounded to nearest; NaN gives 0.
#[inline]
pub fn encode_unorm8(v: f32) -> u8 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    (v * 255.0 + 0.5) as u8
}

/// The situations one tangent-frame direction can touch, conservatively:
/// every corner of the grid cell around (θ ± margin, φ ± margin), and
/// whether the pole plane is involved. Used to decide what to upload.
pub fn mark_needed(grid: &Grid, lt: Vec3, margin_deg: f64, needed: &mut [bool], pole: &mut bool) {
    let d = DVec3::new(f64::from(lt.x), f64::from(lt.y), f64::from(lt.z));
    if horizon_visibility(d) <= 0.0 {
        return;
    }
    let Some((theta, phi)) = crate::lighting::angles_from_dir(d) else {
        *pole = true;
        return;
    };
    let m = margin_deg.max(0.0);
    for (dt, dp) in [(-m, -m), (-m, m), (m, -m), (m, m), (0.0, 0.0)] {
        let th = (theta + dt).max(0.0);
        // The corners of the cell, including zero-weight ones: a fragment
        // a rounding error away lands on them.
        let gw = grid.weights(th, phi + dp);
        let gw_cell = cell_corners(grid, th, phi + dp);
        for k in gw_cell.into_iter().flatten() {
            if let Some(s) = needed.get_mut(k) {
                *s = true;
            }
        }
        if gw.pole > 0.0 || th < grid.thetas_deg.first().copied().unwrap_or(0.0) + m {
            *pole = true;
        }
    }
}

/// [`mark_needed`] for any table: scattered tables mark what their
/// triangulation can reach within `margin_deg` of arc
/// ([`crate::lighting::Triangulation::mark_needed`]) and never the pole plane.
pub fn mark_needed_in(
    interp: Interpolation<'_>,
    lt: Vec3,
    margin_deg: f64,
    needed: &mut [bool],
    pole: &mut bool,
) {
    match interp {
        Interpolation::Grid(g) => mark_needed(g, lt, margin_deg, needed, pole),
        Interpolation::Scattered(t) => {
            let d = DVec3::new(f64::from(lt.x), f64::from(lt.y), f64::from(lt.z));
            if horizon_visibility(d) <= 0.0 {
                return;
            }
            t.mark_needed(d, margin_deg.max(0.0).to_radians(), needed);
        }
    }
}

/// All four corners of the grid cell holding (θ, φ) (θ clamped to the rings).
fn cell_corners(grid: &Grid, theta: f64, phi: f64) -> [Option<usize>; 4] {
    let th = &grid.thetas_deg;
    let ph = &grid.phis_deg;
    if th.is_empty() || ph.is_empty() {
        return [None; 4];
    }
    let theta = theta.min(90.0);
    let phi = crate::lighting::wrap_deg(phi);
    let k = th.partition_point(|&t| t <= theta);
    let (i0, i1) = (k.saturating_sub(1), k.min(th.len() - 1));
    let n = ph.len();
    let kp = ph.partition_point(|&p| p <= phi);
    let (j0, j1) = if kp == 0 || kp == n {
        (n - 1, 0)
    } else {
        (kp - 1, kp)
    };
    [
        Some(grid.index(i0, j0)),
        Some(grid.index(i0, j1)),
        Some(grid.index(i1, j0)),
        Some(grid.index(i1, j1)),
    ]
}

/// Radiance of one fragment: the sum over lights of the blended situations
/// (see the module docs), not yet exposed. `plane(k)` returns the RGB plane
/// of situation k, `pole` the pole plane; both must cover every situation the
/// weights name (the CPU renderer loads them first).
#[allow(
    clippy::too_many_arguments,
    reason = "the fragment inputs, as the shader takes them"
)]
pub fn shade_fragment<'a>(
    interp: Interpolation<'_>,
    lights: &[Light],
    pos: Vec3,
    frame: (Vec3, Vec3, Vec3),
    uv: [f32; 2],
    offset: (f32, f32),
    size: (u32, u32),
    plane: &dyn Fn(usize) -> Option<&'a [f32]>,
    pole: Option<&'a [f32]>,
) -> [f32; 3] {
    let mut acc = [0.0f32; 3];
    for light in lights {
        let Some((l, intensity)) = light_at(light, pos) else {
            continue;
        };
        let lt = to_tangent(l, frame, offset);
        let d = DVec3::new(f64::from(lt.x), f64::from(lt.y), f64::from(lt.z));
        let scale = horizon_visibility(d) as f32 * intensity;
        if scale.is_nan() || scale <= 0.0 {
            continue;
        }
        let mut c = [0.0f32; 3];
        let mut add = |p: &[f32], w: f32| {
            let s = bilinear(p, size.0, size.1, uv);
            for i in 0..3 {
                c[i] += w * s[i];
            }
        };
        match interp {
            Interpolation::Grid(grid) => {
                let gw = grid.weights_dir(d);
                for (&k, &w) in gw.idx.iter().zip(gw.w.iter()) {
                    if w <= 0.0 {
                        continue;
                    }
                    if let Some(p) = plane(k as usize) {
                        add(p, w as f32);
                    }
                }
                if let (true, Some(p)) = (gw.pole > 0.0, pole) {
                    add(p, gw.pole as f32);
                }
            }
            Interpolation::Scattered(tri) => {
                // Each vertex's weight is shared by its (merged) situations.
                let sw = tri.weights_dir(d);
                for (&v, &w) in sw.vert.iter().zip(sw.w.iter()) {
                    if w <= 0.0 {
                        continue;
                    }
                    let members = tri.members(v as usize);
                    let share = w as f32 / members.len().max(1) as f32;
                    for &k in members {
                        if let Some(p) = plane(k as usize) {
                            add(p, share);
                        }
                    }
                }
            }
        }
        for i in 0..3 {
            acc[i] += c[i] * scale;
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_encoder_known_values() {
        assert_eq!(encode_srgb8(0.0), 0);
        assert_eq!(encode_srgb8(1.0), 255);
        assert_eq!(encode_srgb8(0.5), 188);
        assert_eq!(encode_srgb8(0.215_861), 128);
        assert_eq!(encode_srgb8(0.212), 127);
        assert_eq!(encode_srgb8(f32::NAN), 0);
        assert_eq!(encode_srgb8(7.0), 255);
    }

    #[test]
    fn bilinear_hits_texel_centres_and_clamps() {
        // 2x1 RGB plane: texel 0 = 1, texel 1 = 3.
        let p = [1.0, 1.0, 1.0, 3.0, 3.0, 3.0];
        assert_eq!(bilinear(&p, 2, 1, [0.25, 0.5])[0], 1.0);
        assert_eq!(bilinear(&p, 2, 1, [0.75, 0.5])[0], 3.0);
        assert_eq!(bilinear(&p, 2, 1, [0.5, 0.5])[0], 2.0);
        assert_eq!(bilinear(&p, 2, 1, [-4.0, 0.5])[0], 1.0);
        assert_eq!(bilinear(&p, 2, 1, [9.0, 9.0])[0], 3.0);
        assert_eq!(bilinear(&p, 2, 1, [f32::NAN, 0.5])[0], 1.0);
    }

    #[test]
    fn needed_cell_covers_weights() {
        let g = Grid {
            thetas_deg: vec![10.0, 30.0, 50.0],
            phis_deg: vec![0.0, 90.0, 180.0, 270.0],
        };
        for (t, p) in [(20.0, 45.0), (5.0, 300.0), (50.0, 359.999), (89.0, 0.0)] {
            let lt = crate::lighting::dir_from_angles(t, p).as_vec3();
            let mut need = vec![false; g.len()];
            let mut pole = false;
            mark_needed(&g, lt, 0.01, &mut need, &mut pole);
            let gw = g.weights_dir(crate::lighting::dir_from_angles(t, p));
            for (&k, &w) in gw.idx.iter().zip(&gw.w) {
                assert!(
                    w <= 0.0 || need[k as usize],
                    "θ={t} φ={p}: situation {k} (w {w}) not marked"
                );
            }
            assert!(gw.pole <= 0.0 || pole, "θ={t} φ={p}: pole not marked");
        }
    }

    #[test]
    fn frame_survives_degenerate_input() {
        let (t, b, n) = tangent_frame(Vec3::ZERO, [0.0; 4], Vec3::ZERO);
        assert!(t.is_finite() && b.is_finite() && n.is_finite());
        let (t, _, n) = tangent_frame(Vec3::Z, [0.0, 0.0, 1.0, 1.0], Vec3::Z);
        assert!(t.dot(n).abs() < 1e-6 && (t.length() - 1.0).abs() < 1e-6);
    }
}
