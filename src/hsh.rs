//! Hemispherical harmonics (HSH, Gautron et al. 2004): the per-pixel fit
//! RTIViewer's `.rti` files hold, as a relighting baseline next to the PTM
//! (`relight_eval`).
//!
//! Why a second baseline: the PTM's biquadratic in (lu, lv) cannot bend
//! near the horizon, and HSH is what RTI tools use when they want more terms
//! than a PTM has. An HSH of order k has k² terms (1, 4, 9, 16); like the
//! PTM it is linear in its coefficients, so with all pixels sharing the
//! light directions the least-squares fit is one `terms × n` pseudo-inverse
//! `(AᵀA)⁻¹Aᵀ` applied to every pixel's n samples ([`HshFitter`]).
//!
//! Basis: exactly the functions RTIViewer evaluates (and `.rti` HSH files
//! are fitted with), in the light's polar angle θ (from the normal) and
//! azimuth φ of the tangent frame: with c = cos θ and s = √(c − c²),
//!
//! | i | function |
//! |---|---|
//! | 0 | 1/√(2π) |
//! | 1 | √(6/π) · cos φ · s |
//! | 2 | √(3/(2π)) · (2c − 1) |
//! | 3 | √(6/π) · sin φ · s |
//! | 4 | √(30/π) · cos 2φ · (c² − c) |
//! | 5 | √(30/π) · cos φ · (2c − 1) · s |
//! | 6 | √(5/(2π)) · (6c² − 6c + 1) |
//! | 7 | √(30/π) · sin φ · (2c − 1) · s |
//! | 8 | √(30/π) · sin 2φ · (c² − c) |
//!
//! (the hemisphere θ ∈ [0, 90°] mapped onto the sphere's polar angle 2θ).
//! Lights below the horizon are clamped to it (c = 0), as every renderer
//! here clamps them.

use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::PI;

/// Largest supported order (9 terms).
pub const MAX_ORDER: usize = 3;

/// Errors of the fit.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HshError {
    #[error("HSH order {order} is not supported (1 to {MAX_ORDER})")]
    Order { order: usize },
    #[error(
        "{n} light directions do not determine an order-{order} HSH (need at least {terms}, spread over the hemisphere)"
    )]
    Degenerate {
        n: usize,
        order: usize,
        terms: usize,
    },
}

/// Number of terms of an order-`order` HSH.
pub fn terms(order: usize) -> usize {
    order * order
}

/// The first `out.len()` (at most 9) basis functions at the light direction
/// `dir` (tangent frame, any length > 0). Returns false for a zero or
/// non-finite direction (then `out` is untouched).
pub fn basis_into(dir: DVec3, out: &mut [f64]) -> bool {
    let len = dir.length();
    if !len.is_finite() || len <= 0.0 {
        return false;
    }
    let d = dir / len;
    let c = d.z.clamp(0.0, 1.0);
    let phi = d.y.atan2(d.x);
    let (sp, cp) = phi.sin_cos();
    let (s2p, c2p) = (2.0 * phi).sin_cos();
    let s = (c - c * c).max(0.0).sqrt();
    let all = [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * cp * s,
        (3.0 / (2.0 * PI)).sqrt() * (2.0 * c - 1.0),
        (6.0 / PI).sqrt() * sp * s,
        (30.0 / PI).sqrt() * c2p * (c * c - c),
        (30.0 / PI).sqrt() * cp * (2.0 * c - 1.0) * s,
        (5.0 / (2.0 * PI)).sqrt() * (6.0 * c * c - 6.0 * c + 1.0),
        (30.0 / PI).sqrt() * sp * (2.0 * c - 1.0) * s,
        (30.0 / PI).sqrt() * s2p * (c * c - c),
    ];
    for (o, a) in out.iter_mut().zip(all) {
        *o = a;
    }
    true
}

/// The least-squares HSH fit for one set of light directions.
#[derive(Debug, Clone, PartialEq)]
pub struct HshFitter {
    order: usize,
    n: usize,
    /// Row-major terms × n.
    pinv: Vec<f64>,
}

impl HshFitter {
    /// The fitter of order `order` (1 to 3) for `lights` (tangent frame).
    /// Errors when there are fewer lights than terms, a light is zero or not
    /// finite, or the lights do not determine the terms (singular normal
    /// matrix: e.g. all on one ring for order ≥ 2).
    pub fn new(order: usize, lights: &[DVec3]) -> Result<Self, HshError> {
        if !(1..=MAX_ORDER).contains(&order) {
            return Err(HshError::Order { order });
        }
        let t = terms(order);
        let n = lights.len();
        let degenerate = HshError::Degenerate { n, order, terms: t };
        if n < t {
            return Err(degenerate);
        }
        let mut rows = vec![0.0; n * t];
        for (row, d) in rows.chunks_exact_mut(t).zip(lights) {
            if !basis_into(*d, row) {
                return Err(degenerate);
            }
        }
        let mut m = vec![0.0; t * t];
        for r in rows.chunks_exact(t) {
            for i in 0..t {
                for j in 0..t {
                    m[i * t + j] += r[i] * r[j];
                }
            }
        }
        let inv = invert(m, t).ok_or(degenerate)?;
        let mut pinv = vec![0.0; t * n];
        for i in 0..t {
            for (k, r) in rows.chunks_exact(t).enumerate() {
                pinv[i * n + k] = (0..t).map(|j| inv[i * t + j] * r[j]).sum();
            }
        }
        Ok(Self { order, n, pinv })
    }

    pub fn order(&self) -> usize {
        self.order
    }

    /// Number of coefficients per sample.
    pub fn terms(&self) -> usize {
        terms(self.order)
    }

    /// Number of lights.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Fits every sample of `planes` (one per light, equal lengths):
    /// `out[s * terms + i]` is coefficient i of sample s, each sample first
    /// mapped through `f`.
    pub fn fit_planes(&self, planes: &[&[f32]], f: impl Fn(f32) -> f64 + Sync) -> Vec<f64> {
        let t = self.terms();
        let len = planes.first().map_or(0, |p| p.len());
        let mut out = vec![0.0; len * t];
        out.par_chunks_mut(t * 4096)
            .enumerate()
            .for_each(|(chunk, o)| {
                let s0 = chunk * 4096;
                for (k, p) in planes.iter().enumerate().take(self.n) {
                    let w: Vec<f64> = (0..t).map(|i| self.pinv[i * self.n + k]).collect();
                    for (j, a) in o.chunks_exact_mut(t).enumerate() {
                        let v = f(p.get(s0 + j).copied().unwrap_or(0.0));
                        for (ai, wi) in a.iter_mut().zip(&w) {
                            *ai += wi * v;
                        }
                    }
                }
            });
        out
    }

    /// Evaluates fitted coefficients (as [`HshFitter::fit_planes`] lays them
    /// out) at the light `dir`: one value per sample. A zero or non-finite
    /// direction evaluates at the zenith.
    pub fn eval(&self, coefs: &[f64], dir: DVec3) -> Vec<f64> {
        let t = self.terms();
        let mut b = vec![0.0; t];
        if !basis_into(dir, &mut b) {
            basis_into(DVec3::Z, &mut b);
        }
        coefs
            .par_chunks_exact(t)
            .map(|a| a.iter().zip(&b).map(|(a, b)| a * b).sum())
            .collect()
    }
}

/// Inverse of a symmetric positive semi-definite t × t matrix (row-major),
/// Gauss-Jordan with partial pivoting; `None` when a pivot is below 1e-12 of
/// the largest diagonal entry.
fn invert(mut m: Vec<f64>, t: usize) -> Option<Vec<f64>> {
    let scale = (0..t).map(|i| m[i * t + i].abs()).fold(0.0, f64::max);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut inv = vec![0.0; t * t];
    for i in 0..t {
        inv[i * t + i] = 1.0;
    }
    for c in 0..t {
        let p = (c..t).max_by(|&a, &b| m[a * t + c].abs().total_cmp(&m[b * t + c].abs()))?;
        if m[p * t + c].abs() <= 1e-12 * scale {
            return None;
        }
        if p != c {
            for j in 0..t {
                m.swap(c * t + j, p * t + j);
                inv.swap(c * t + j, p * t + j);
            }
        }
        let d = m[c * t + c];
        for j in 0..t {
            m[c * t + j] /= d;
            inv[c * t + j] /= d;
        }
        for r in 0..t {
            if r == c {
                continue;
            }
            let f = m[r * t + c];
            if f != 0.0 {
                for j in 0..t {
                    m[r * t + j] -= f * m[c * t + j];
                    inv[r * t + j] -= f * inv[c * t + j];
                }
            }
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::dir_from_angles;

    fn dome(n_rings: usize, per_ring: usize) -> Vec<DVec3> {
        let mut v = vec![DVec3::Z];
        for r in 1..=n_rings {
            let theta = 80.0 * r as f64 / n_rings as f64;
            for k in 0..per_ring {
                let phi = 360.0 * k as f64 / per_ring as f64 + 7.0 * r as f64;
                v.push(dir_from_angles(theta, phi));
            }
        }
        v
    }

    #[test]
    fn the_basis_is_orthonormal_on_the_hemisphere() {
        // ∫ H_i H_j dω over the hemisphere = δ_ij (midpoint rule in θ, φ).
        let (nt, np) = (400, 400);
        let mut g = [[0.0f64; 9]; 9];
        let mut b = [0.0; 9];
        for it in 0..nt {
            let theta = (it as f64 + 0.5) / nt as f64 * PI / 2.0;
            for ip in 0..np {
                let phi = (ip as f64 + 0.5) / np as f64 * 2.0 * PI;
                let d = DVec3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                assert!(basis_into(d, &mut b));
                let dw = theta.sin() * (PI / 2.0 / nt as f64) * (2.0 * PI / np as f64);
                for i in 0..9 {
                    for j in 0..9 {
                        g[i][j] += b[i] * b[j] * dw;
                    }
                }
            }
        }
        for i in 0..9 {
            for j in 0..9 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (g[i][j] - want).abs() < 2e-3,
                    "<H{i}, H{j}> = {} (want {want})",
                    g[i][j]
                );
            }
        }
    }

    #[test]
    fn a_function_in_the_span_is_fitted_exactly() {
        let lights = dome(3, 6);
        let f = HshFitter::new(3, &lights).expect("fitter");
        let truth: Vec<f64> = (0..9).map(|i| 0.3 - 0.07 * i as f64).collect();
        let planes: Vec<Vec<f32>> = lights
            .iter()
            .map(|d| {
                let mut b = [0.0; 9];
                basis_into(*d, &mut b);
                vec![b.iter().zip(&truth).map(|(b, a)| b * a).sum::<f64>() as f32]
            })
            .collect();
        let refs: Vec<&[f32]> = planes.iter().map(|p| p.as_slice()).collect();
        let c = f.fit_planes(&refs, f64::from);
        for (i, (got, want)) in c.iter().zip(&truth).enumerate() {
            assert!(
                (got - want).abs() < 1e-5,
                "coefficient {i}: {got} vs {want}"
            );
        }
        let probe = dir_from_angles(33.0, 123.0);
        let mut b = [0.0; 9];
        basis_into(probe, &mut b);
        let want: f64 = b.iter().zip(&truth).map(|(b, a)| b * a).sum();
        let got = f.eval(&c, probe)[0];
        assert!((got - want).abs() < 1e-5, "at the probe: {got} vs {want}");
    }

    #[test]
    fn too_few_or_degenerate_lights_are_errors() {
        let lights = dome(1, 3); // 4 lights
        assert!(HshFitter::new(2, &lights).is_ok());
        assert_eq!(
            HshFitter::new(3, &lights),
            Err(HshError::Degenerate {
                n: 4,
                order: 3,
                terms: 9
            })
        );
        // Ten lights on one ring cannot separate the θ terms.
        let ring: Vec<DVec3> = (0..10)
            .map(|k| dir_from_angles(40.0, 36.0 * k as f64))
            .collect();
        assert!(HshFitter::new(3, &ring).is_err());
        assert!(HshFitter::new(4, &dome(3, 6)).is_err());
        let mut bad = dome(3, 6);
        bad[2] = DVec3::new(f64::NAN, 0.0, 1.0);
        assert!(HshFitter::new(2, &bad).is_err());
        // Below the horizon clamps to it: the same basis as θ = 90°.
        let (mut a, mut b) = ([0.0; 9], [0.0; 9]);
        basis_into(dir_from_angles(120.0, 40.0), &mut a);
        basis_into(dir_from_angles(90.0, 40.0), &mut b);
        for i in 0..9 {
            assert!(
                (a[i] - b[i]).abs() < 1e-7,
                "term {i}: {} vs {}",
                a[i],
                b[i]
            );
        }
    }
}
