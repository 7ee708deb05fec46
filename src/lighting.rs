//! Lighting situations, angle conventions and interpolation weights.
//!
//! Conventions (DESIGN.md, contract): θ is the polar angle of the light from
//! the sample normal (0 = zenith, 90 = horizon); φ is the azimuth in the
//! sample's tangent frame, counter-clockwise from +u (image right) toward +v
//! (image **up**), in [0, 360). A direction (x, y, z) in that frame is
//! (sin θ cos φ, sin θ sin φ, cos θ).
//!
//! The interpolation weights defined here are the single definition that the
//! CPU renderer, the GPU shader and inspection share.

use glam::DVec3;

/// One lighting situation: where the light came from, in the part's
/// (ABTF) tangent frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Situation {
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Unit light direction in the tangent frame (x = +u, y = +v up, z = normal).
    pub dir: DVec3,
}

impl Situation {
    /// A situation from its angles (φ is wrapped into [0, 360)).
    pub fn from_angles(theta_deg: f64, phi_deg: f64) -> Self {
        let phi = wrap_deg(phi_deg);
        Self {
            theta_deg,
            phi_deg: phi,
            dir: dir_from_angles(theta_deg, phi),
        }
    }

    /// A situation from a direction (normalized here; must be non-zero and finite).
    pub fn from_dir(dir: DVec3) -> Option<Self> {
        let (theta_deg, phi_deg) = angles_from_dir(dir)?;
        Some(Self {
            theta_deg,
            phi_deg,
            dir: dir.normalize(),
        })
    }
}

/// A θ × φ grid: the planes are stored φ-major, `index = iphi * n_theta + itheta`,
/// both axes strictly increasing.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub thetas_deg: Vec<f64>,
    pub phis_deg: Vec<f64>,
}

/// The situations of one ABTF, and the grid they form if they form one.
#[derive(Debug, Clone, PartialEq)]
pub struct SituationTable {
    situations: Vec<Situation>,
    grid: Option<Grid>,
}

/// Wrap an angle in degrees into [0, 360).
pub fn wrap_deg(a: f64) -> f64 {
    let w = a.rem_euclid(360.0);
    // rem_euclid can return 360.0 for tiny negative inputs due to rounding.
    if w >= 360.0 { 0.0 } else { w }
}

/// (θ, φ) in degrees to a unit direction in the tangent frame.
pub fn dir_from_angles(theta_deg: f64, phi_deg: f64) -> DVec3 {
    let (st, ct) = theta_deg.to_radians().sin_cos();
    let (sp, cp) = phi_deg.to_radians().sin_cos();
    DVec3::new(st * cp, st * sp, ct)
}

/// A direction (any length > 0, finite) to (θ, φ) in degrees; φ is 0 at the
/// pole. `None` for a zero or non-finite vector.
pub fn angles_from_dir(dir: DVec3) -> Option<(f64, f64)> {
    let len = dir.length();
    if !len.is_finite() || len <= 0.0 {
        return None;
    }
    let d = dir / len;
    let rho = (d.x * d.x + d.y * d.y).sqrt();
    let theta = rho.atan2(d.z).to_degrees();
    let phi = if rho == 0.0 {
        0.0
    } else {
        wrap_deg(d.y.atan2(d.x).to_degrees())
    };
    Some((theta, phi))
}

impl SituationTable {
    /// A table in the given order; detects whether it is a φ-major grid.
    pub fn new(situations: Vec<Situation>) -> Self {
        let grid = detect_grid(&situations);
        Self { situations, grid }
    }

    /// The full grid θ × φ in φ-major order.
    pub fn from_grid(thetas_deg: &[f64], phis_deg: &[f64]) -> Self {
        let mut situations = Vec::with_capacity(thetas_deg.len() * phis_deg.len());
        for &p in phis_deg {
            for &t in thetas_deg {
                situations.push(Situation::from_angles(t, p));
            }
        }
        Self::new(situations)
    }

    pub fn situations(&self) -> &[Situation] {
        &self.situations
    }

    pub fn len(&self) -> usize {
        self.situations.len()
    }

    pub fn is_empty(&self) -> bool {
        self.situations.is_empty()
    }

    pub fn grid(&self) -> Option<&Grid> {
        self.grid.as_ref()
    }
}

/// Tolerance for deciding two angles are the same grid line.
const GRID_TOL_DEG: f64 = 1e-6;

fn detect_grid(s: &[Situation]) -> Option<Grid> {
    let first_phi = s.first()?.phi_deg;
    let n_theta = s
        .iter()
        .take_while(|x| (x.phi_deg - first_phi).abs() < GRID_TOL_DEG)
        .count();
    if n_theta == 0 || s.len() % n_theta != 0 {
        return None;
    }
    let thetas: Vec<f64> = s[..n_theta].iter().map(|x| x.theta_deg).collect();
    let phis: Vec<f64> = s.chunks(n_theta).map(|c| c[0].phi_deg).collect();
    let increasing = |v: &[f64]| v.windows(2).all(|w| w[1] - w[0] > GRID_TOL_DEG);
    if !increasing(&thetas) || !increasing(&phis) {
        return None;
    }
    for (ip, chunk) in s.chunks(n_theta).enumerate() {
        for (it, x) in chunk.iter().enumerate() {
            if (x.theta_deg - thetas[it]).abs() > GRID_TOL_DEG
                || (x.phi_deg - phis[ip]).abs() > GRID_TOL_DEG
            {
                return None;
            }
        }
    }
    Some(Grid {
        thetas_deg: thetas,
        phis_deg: phis,
    })
}
