//! Reflectance: Lambertian diffuse plus anisotropic GGX specular
//! (REFERENCES.md, "Microfacet reflectance"), for an orthographic camera
//! looking straight down (view vector v = (0, 0, 1) in the camera frame).
//!
//! A [`Surfel`] holds one surface point's shading frame and parameters in
//! the camera frame with everything that does not depend on the light
//! precomputed (GGX normalisation, Smith G1 of the view), so shading one
//! LED is a short loop of dot products per pixel.

use glam::Vec3;
use std::f32::consts::PI;
use std::ops::{Add, Div, Mul, Sub};
use wide::{CmpGt, f32x4};

/// Roughness is clamped to this range: below it GGX becomes a delta the
/// pixel grid cannot represent, above it the model is no longer meaningful.
pub const ALPHA_MIN: f32 = 0.02;
pub const ALPHA_MAX: f32 = 1.0;

/// A surface point ready to shade, in the camera frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Surfel {
    /// Shading normal, tangent, bitangent (orthonormal, n.z > 0).
    pub n: Vec3,
    pub t: Vec3,
    pub b: Vec3,
    /// Diffuse albedo per channel (mono uses [0]).
    pub albedo: [f32; 3],
    pub f0: f32,
    /// αt², αb² (Smith Λ) and 1/αt², 1/αb² (D).
    pub at2: f32,
    pub ab2: f32,
    pub inv_at2: f32,
    pub inv_ab2: f32,
    /// π · G1(v) / (4 n·v) · 1/(π αt αb): the light-independent factor of
    /// π · D·G·F/(4 n·l n·v) · n·l, less D's denominator, G1(l) and F.
    pub spec_k: f32,
}

impl Surfel {
    /// A surfel from a unit normal `n` (n.z > 0), a tangent direction `t0`
    /// (projected onto the tangent plane here; any non-zero vector not
    /// parallel to n) and the material parameters.
    pub fn new(n: Vec3, t0: Vec3, albedo: [f32; 3], alpha_t: f32, alpha_b: f32, f0: f32) -> Self {
        let mut t = t0 - n * n.dot(t0);
        if t.length_squared() < 1e-12 {
            // t0 parallel to n: any tangent will do.
            t = n.any_orthonormal_vector();
        }
        let t = t.normalize();
        let b = n.cross(t);
        let at = alpha_t.clamp(ALPHA_MIN, ALPHA_MAX);
        let ab = alpha_b.clamp(ALPHA_MIN, ALPHA_MAX);
        let (at2, ab2) = (at * at, ab * ab);
        // v = (0, 0, 1): its components in the frame are t.z, b.z, n.z.
        let nv = n.z.max(1e-4);
        let g1v = smith_g1(at2, ab2, t.z, b.z, nv);
        let spec_k = PI * g1v / (4.0 * nv) / (PI * at * ab);
        Self {
            n,
            t,
            b,
            albedo,
            f0: f0.clamp(0.0, 1.0),
            at2,
            ab2,
            inv_at2: 1.0 / at2,
            inv_ab2: 1.0 / ab2,
            spec_k,
        }
    }

    /// Shade for a unit light direction `l` and irradiance `e` (normal to
    /// the beam). Returns (kd, ks) such that the sensor reading of channel c
    /// is `albedo[c] · kd + ks`; the reading is π × radiance, so a white
    /// Lambertian surface lit at normal incidence reads `e`:
    /// radiance = (albedo/π + D·G·F/(4 n·l n·v)) · n·l · E.
    #[inline(always)]
    pub fn shade(&self, l: Vec3, e: f32) -> (f32, f32) {
        let (n, t, b) = (self.n, self.t, self.b);
        shade_lanes::<f32>(
            [n.x, n.y, n.z],
            [t.x, t.y, t.z],
            [b.x, b.y, b.z],
            [
                self.f0,
                self.at2,
                self.ab2,
                self.inv_at2,
                self.inv_ab2,
                self.spec_k,
            ],
            [l.x, l.y, l.z],
            e,
        )
    }
}

/// What the shading formula needs of a number: `f32` for one pixel, `f32x4`
/// for four at once (SSE2 on x86-64; IEEE-exact sqrt and division, so both
/// give the same bits per lane).
pub(crate) trait Lane:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self>
{
    fn splat(v: f32) -> Self;
    fn sqrt(self) -> Self;
    fn max0(self) -> Self;
    /// `v` where `c > 0`, else 0.
    fn where_positive(c: Self, v: Self) -> Self;
}

impl Lane for f32 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    #[inline(always)]
    fn max0(self) -> Self {
        self.max(0.0)
    }
    #[inline(always)]
    fn where_positive(c: Self, v: Self) -> Self {
        if c > 0.0 { v } else { 0.0 }
    }
}

impl Lane for f32x4 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        f32x4::splat(v)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        f32x4::sqrt(self)
    }
    #[inline(always)]
    fn max0(self) -> Self {
        self.max(f32x4::ZERO)
    }
    #[inline(always)]
    fn where_positive(c: Self, v: Self) -> Self {
        c.cmp_gt(f32x4::ZERO).blend(v, f32x4::ZERO)
    }
}

/// The shading formula of [`Surfel::shade`], branch-free and generic over
/// [`Lane`] so one row is shaded four pixels at a time by the very same
/// expression. `p` = [F0, αt², αb², 1/αt², 1/αb², spec_k]; returns (kd, ks).
///
/// Radiance = (albedo/π + D·G·F/(4 n·l n·v)) · n·l · E, reading = π·radiance.
/// With the unnormalised half vector hv = l + v, |hv|² = q = 2 (1 + l.z):
/// D = q² / (π αt αb (ht²/αt² + hb²/αb² + hn²)²) with ht = hv·t etc.
/// (D is homogeneous of degree 0 in h); Smith G1(l) = 2 nl / (nl +
/// √(nl² + αt² lt² + αb² lb²)); Schlick F = F0 + (1 − F0)(1 − v·h)⁵ with
/// v·h = √((1 + l.z)/2). Light behind the facet (n·l ≤ 0) gives nothing
/// (attached shadow), a half vector behind it (h·n ≤ 0) no specular.
#[inline(always)]
fn shade_lanes<T: Lane>(n: [T; 3], t: [T; 3], b: [T; 3], p: [T; 6], l: [T; 3], e: T) -> (T, T) {
    let [f0, at2, ab2, inv_at2, inv_ab2, spec_k] = p;
    let one = T::splat(1.0);
    let two = T::splat(2.0);
    let nl = n[0] * l[0] + n[1] * l[1] + n[2] * l[2];
    let hz = l[2] + one;
    let hn = n[0] * l[0] + n[1] * l[1] + n[2] * hz;
    let ht = t[0] * l[0] + t[1] * l[1] + t[2] * hz;
    let hb = b[0] * l[0] + b[1] * l[1] + b[2] * hz;
    let lt = t[0] * l[0] + t[1] * l[1] + t[2] * l[2];
    let lb = b[0] * l[0] + b[1] * l[1] + b[2] * l[2];
    let q = two * hz;
    let den = ht * ht * inv_at2 + hb * hb * inv_ab2 + hn * hn;
    let g_den = nl + (nl * nl + at2 * lt * lt + ab2 * lb * lb).max0().sqrt();
    let m = one - (T::splat(0.5) * hz).max0().sqrt();
    let m2 = m * m;
    let f = f0 + (one - f0) * (m2 * m2 * m);
    let ks = spec_k * f * e * (q * q) * (two * nl) / (den * den * g_den);
    let kd = T::where_positive(nl, nl * e);
    let ks = T::where_positive(nl, T::where_positive(hn, ks));
    (kd, ks)
}

/// Surfels of an image as structure-of-arrays, for the loop that shades one
/// LED over a whole row.
#[derive(Debug, Clone, Default)]
pub(crate) struct SurfelRows {
    n: [Vec<f32>; 3],
    t: [Vec<f32>; 3],
    b: [Vec<f32>; 3],
    /// The channels' albedos.
    pub albedo: [Vec<f32>; 3],
    p: [Vec<f32>; 6],
}

impl SurfelRows {
    pub fn with_capacity(n: usize) -> Self {
        let v = || Vec::with_capacity(n);
        Self {
            n: [v(), v(), v()],
            t: [v(), v(), v()],
            b: [v(), v(), v()],
            albedo: [v(), v(), v()],
            p: [v(), v(), v(), v(), v(), v()],
        }
    }

    pub fn push(&mut self, s: &Surfel) {
        for (v, dst) in [s.n, s.t, s.b]
            .iter()
            .zip([&mut self.n, &mut self.t, &mut self.b])
        {
            dst[0].push(v.x);
            dst[1].push(v.y);
            dst[2].push(v.z);
        }
        for (v, a) in self.albedo.iter_mut().zip(s.albedo) {
            v.push(a);
        }
        let p = [s.f0, s.at2, s.ab2, s.inv_at2, s.inv_ab2, s.spec_k];
        for (v, x) in self.p.iter_mut().zip(p) {
            v.push(x);
        }
    }

    /// Gather lane `i` of the surfel streams into plain arrays.
    #[inline(always)]
    fn gather<T: Lane>(&self, load: impl Fn(&[f32]) -> T) -> ([T; 3], [T; 3], [T; 3], [T; 6]) {
        let v3 = |a: &[Vec<f32>; 3]| [load(&a[0]), load(&a[1]), load(&a[2])];
        let p = &self.p;
        (
            v3(&self.n),
            v3(&self.t),
            v3(&self.b),
            [
                load(&p[0]),
                load(&p[1]),
                load(&p[2]),
                load(&p[3]),
                load(&p[4]),
                load(&p[5]),
            ],
        )
    }

    /// Shade pixels `start .. start + kd.len()` lit from `led` (camera frame,
    /// mm) with irradiance scale `e_r2` (E = e_r2 / d²); pixel i sits at
    /// (xs[i], y_mm, 0). Writes the diffuse and specular factors of
    /// [`Surfel::shade`], bit for bit.
    #[allow(
        clippy::too_many_arguments,
        reason = "one row's inputs, all plain numbers"
    )]
    pub fn shade_row(
        &self,
        start: usize,
        xs: &[f32],
        y_mm: f32,
        led: Vec3,
        e_r2: f32,
        kd: &mut [f32],
        ks: &mut [f32],
    ) {
        let w = kd.len().min(ks.len()).min(xs.len());
        let ly = led.y - y_mm;
        let lz = led.z - 0.0;
        let mut i = 0;
        while i + 4 <= w {
            let at = start + i;
            let load4 = |v: &[f32]| f32x4::new([v[at], v[at + 1], v[at + 2], v[at + 3]]);
            let (n, t, b, p) = self.gather(load4);
            let lx = f32x4::splat(led.x) - f32x4::new([xs[i], xs[i + 1], xs[i + 2], xs[i + 3]]);
            let (ly, lz) = (f32x4::splat(ly), f32x4::splat(lz));
            let inv_d = f32x4::ONE / (lx * lx + ly * ly + lz * lz).sqrt();
            let e = f32x4::splat(e_r2) * inv_d * inv_d;
            let (d, s) = shade_lanes(n, t, b, p, [lx * inv_d, ly * inv_d, lz * inv_d], e);
            kd[i..i + 4].copy_from_slice(&d.to_array());
            ks[i..i + 4].copy_from_slice(&s.to_array());
            i += 4;
        }
        for i in i..w {
            let at = start + i;
            let (n, t, b, p) = self.gather(|v: &[f32]| v[at]);
            let lx = led.x - xs[i];
            let inv_d = 1.0 / (lx * lx + ly * ly + lz * lz).sqrt();
            let e = e_r2 * inv_d * inv_d;
            let (d, s) = shade_lanes(n, t, b, p, [lx * inv_d, ly * inv_d, lz * inv_d], e);
            kd[i] = d;
            ks[i] = s;
        }
    }
}

/// Smith G1 for anisotropic GGX: 1 / (1 + Λ),
/// Λ = (−1 + √(1 + (αt² wt² + αb² wb²)/wn²)) / 2.
#[inline(always)]
fn smith_g1(at2: f32, ab2: f32, wt: f32, wb: f32, wn: f32) -> f32 {
    let a2 = (at2 * wt * wt + ab2 * wb * wb) / (wn * wn);
    2.0 / (1.0 + (1.0 + a2).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(albedo: f32, alpha_t: f32, alpha_b: f32, f0: f32) -> Surfel {
        Surfel::new(Vec3::Z, Vec3::X, [albedo; 3], alpha_t, alpha_b, f0)
    }

    #[test]
    fn white_lambertian_reads_the_irradiance_times_cosine() {
        let s = flat(1.0, 0.5, 0.5, 0.0);
        for theta in [0.0f32, 30.0, 60.0, 89.0] {
            let (st, ct) = theta.to_radians().sin_cos();
            let (kd, ks) = s.shade(Vec3::new(st, 0.0, ct), 0.5);
            assert!((kd - 0.5 * ct).abs() < 1e-6, "θ={theta}: kd {kd}");
            // Schlick's F is not 0 for F0 = 0, only tiny off grazing.
            assert!(ks.abs() < 1e-4, "θ={theta}: F0 = 0 gives ks {ks}");
        }
        assert_eq!(s.shade(Vec3::new(0.0, 0.6, -0.8), 1.0), (0.0, 0.0));
    }

    /// A white furnace check: the specular lobe with F = 1 integrates to at
    /// most 1 over the hemisphere (energy is never created); single-scattering
    /// GGX loses some energy as roughness grows (about 0.7 left at α = 0.5).
    #[test]
    fn specular_lobe_conserves_energy() {
        for (at, ab) in [(0.1, 0.1), (0.08, 0.4), (0.5, 0.5)] {
            let s = flat(0.0, at, ab, 1.0);
            // ∫ f cosθ dω with reading = π · radiance, so sum ks/π · dω.
            let n = 600;
            let mut sum = 0.0f64;
            for i in 0..n {
                let theta = (i as f64 + 0.5) / n as f64 * std::f64::consts::FRAC_PI_2;
                for j in 0..(2 * n) {
                    let phi = (j as f64 + 0.5) / (2 * n) as f64 * std::f64::consts::TAU;
                    let l = Vec3::new(
                        (theta.sin() * phi.cos()) as f32,
                        (theta.sin() * phi.sin()) as f32,
                        theta.cos() as f32,
                    );
                    let (_, ks) = s.shade(l, 1.0);
                    let dw = theta.sin()
                        * (std::f64::consts::FRAC_PI_2 / n as f64)
                        * (std::f64::consts::TAU / (2 * n) as f64);
                    sum += ks as f64 / std::f64::consts::PI * dw;
                }
            }
            let floor = if at.max(ab) < 0.2 { 0.9 } else { 0.6 };
            assert!(sum <= 1.01 && sum > floor, "αt {at} αb {ab}: albedo {sum}");
        }
    }

    #[test]
    fn row_shading_matches_the_scalar_path_bit_for_bit() {
        // Seven pixels: one SIMD block of four and a scalar tail of three,
        // with normals tilted every way (some facets facing away).
        let mut rows = SurfelRows::with_capacity(7);
        let mut surfels = Vec::new();
        for i in 0..7 {
            let a = i as f32 * 0.9;
            let n = Vec3::new(0.6 * a.cos(), 0.6 * a.sin(), 0.8).normalize();
            let s = Surfel::new(
                n,
                Vec3::new(a.sin(), a.cos(), 0.0),
                [0.3; 3],
                0.05 + 0.05 * i as f32,
                0.3,
                0.5,
            );
            rows.push(&s);
            surfels.push(s);
        }
        let xs: Vec<f32> = (0..7).map(|i| -3.0 + i as f32).collect();
        let led = Vec3::new(190.0, 10.0, 40.0);
        let (mut kd, mut ks) = (vec![0.0; 7], vec![0.0; 7]);
        rows.shade_row(0, &xs, 1.5, led, 2.0e4, &mut kd, &mut ks);
        for i in 0..7 {
            let lv = led - Vec3::new(xs[i], 1.5, 0.0);
            let inv_d = 1.0 / lv.length_squared().sqrt();
            let want = surfels[i].shade(lv * inv_d, 2.0e4 * inv_d * inv_d);
            assert_eq!((kd[i], ks[i]), want, "pixel {i}");
        }
    }

    #[test]
    fn anisotropic_lobe_is_wide_across_the_tangent() {
        // Tangent along x, αt ≪ αb: the highlight spreads along y (across
        // the brushing... b = y), so off-specular light tilted in y stays
        // brighter than light tilted in x.
        let s = flat(0.0, 0.05, 0.4, 0.6);
        let tilt = 20.0f32.to_radians();
        let (_, along_b) = s.shade(Vec3::new(0.0, tilt.sin(), tilt.cos()), 1.0);
        let (_, along_t) = s.shade(Vec3::new(tilt.sin(), 0.0, tilt.cos()), 1.0);
        assert!(
            along_b > 20.0 * along_t,
            "b-tilt {along_b} vs t-tilt {along_t}"
        );
    }
}
