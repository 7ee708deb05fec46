//! Lighting situations, angle conventions and interpolation weights.
//!
//! Conventions (DESIGN.md, contract): θ is the polar angle of the light from
//! the sample normal (0 = zenith, 90 = horizon); φ is the azimuth in the
//! sample's tangent frame, counter-clockwise from +u (image right) toward +v
//! (image **up**), in [0, 360). A direction (x, y, z) in that frame is
//! (sin θ cos φ, sin θ sin φ, cos θ).
//!
//! The interpolation weights defined here are the single definition that the
//! CPU renderer, the GPU shader and inspection share. They are deliberately
//! shader-shaped: a light direction maps to a fixed-size [`GridWeights`] (at
//! most four grid situations plus one "pole plane"), computed with nothing
//! but binary searches over the two axes and a handful of branches, so the
//! WGSL port is a line-by-line transcription and both sides agree to float
//! precision.
//!
//! Why a pole plane: a rig has no LED at the zenith, so the region between
//! the zenith and the first θ ring has no situation on its far side to
//! interpolate towards. Using the mean of the first ring as a virtual zenith
//! makes the weights continuous at θ = 0 (where φ is undefined) instead of
//! snapping to whichever φ the direction happened to round to.
//!
//! Tables that are not a grid (dome and `.lp` captures) interpolate over a
//! Delaunay triangulation of their projected directions instead
//! ([`scattered`], `docs/scattered.md`); [`SituationTable::weights`] and
//! [`SituationTable::interpolation`] pick the right one, so inspection and
//! both renderers share it.

pub mod scattered;

pub use scattered::{ScatteredWeights, Triangulation};

use glam::DVec3;
use std::sync::{Arc, OnceLock};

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
            // Scaled like `angles_from_dir`, so that a length that overflows
            // or underflows cannot make the unit vector NaN or zero.
            dir: scaled_for_length(dir)?.normalize(),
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

/// The situations of one ABTF, and the grid they form if they form one
/// (otherwise their triangulation, built on first use).
#[derive(Debug, Clone)]
pub struct SituationTable {
    situations: Vec<Situation>,
    grid: Option<Grid>,
    /// Built lazily for non-grid tables (readers construct tables they may
    /// never interpolate over); not part of equality.
    scattered: OnceLock<Arc<Triangulation>>,
}

impl PartialEq for SituationTable {
    fn eq(&self, other: &Self) -> bool {
        self.situations == other.situations && self.grid == other.grid
    }
}

/// How a table interpolates between its situations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Interpolation<'a> {
    /// A θ × φ grid: [`Grid::weights`] (bilinear, pole plane).
    Grid(&'a Grid),
    /// Scattered directions: [`Triangulation::weights_dir`] (barycentric).
    Scattered(&'a Triangulation),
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

/// `dir` ready for its length to be computed in f64: as it is when its
/// largest component lies in [1e-150, 1e150] (the squares neither overflow
/// nor lose bits to underflow, and results are those of the plain formula),
/// else divided by its largest |component| (which is then ±1). `None` for a
/// zero or non-finite vector.
fn scaled_for_length(dir: DVec3) -> Option<DVec3> {
    if !dir.is_finite() {
        return None;
    }
    let m = dir.abs().max_element();
    if m == 0.0 {
        return None;
    }
    Some(if (1e-150..=1e150).contains(&m) {
        dir
    } else {
        dir / m
    })
}

/// A direction (any length > 0, finite) to (θ, φ) in degrees; φ is 0 at the
/// pole. `None` for a zero or non-finite vector. Any finite non-zero vector
/// is a direction, also one whose length overflows or underflows f64
/// (1e300, 1e300, 1e300): it is scaled by its largest component first.
pub fn angles_from_dir(dir: DVec3) -> Option<(f64, f64)> {
    let dir = scaled_for_length(dir)?;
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

/// φ of the light of an LED on the arc at azimuth α when the turntable is at
/// R, in the part's frame: φ = (α − R) mod 360 (DESIGN.md, turntable
/// convention: the part turns counter-clockwise by R, so in the part's frame
/// the arc has turned clockwise by R).
pub fn rig_phi_deg(arc_azimuth_deg: f64, rotary_deg: f64) -> f64 {
    wrap_deg(arc_azimuth_deg - rotary_deg)
}

/// Whether a light direction is strictly above the sample's horizon
/// (z > 0 after normalizing). False for zero or non-finite vectors.
pub fn above_horizon(dir: DVec3) -> bool {
    let len = dir.length();
    len.is_finite() && len > 0.0 && dir.z / len > 0.0
}

/// Width of the band just above the horizon over which
/// [`horizon_visibility`] fades a light out.
pub const HORIZON_FADE_DEG: f64 = 2.0;

/// How much of a light a renderer lets through, in [0, 1]:
/// `clamp(max(z, 0) / sin(HORIZON_FADE_DEG), 0, 1)` with z the cosine of θ
/// of the normalized direction.
///
/// This is deliberately *not* the cosine factor n·l: the ABTF planes are
/// captured radiance and already contain the foreshortening of the real
/// scene, so multiplying by cos θ again would darken grazing light twice.
/// What a renderer still needs is to switch a light off once it passes below
/// the local horizon (curved meshes tilt the normal away from the light), and
/// to do so continuously: the factor is 1 over the measured hemisphere
/// (every rig ring sits at θ ≤ 88°), ramps linearly in z to 0 over the last
/// [`HORIZON_FADE_DEG`] degrees, and is 0 below the horizon. Zero or
/// non-finite vectors give 0 (never NaN).
pub fn horizon_visibility(dir: DVec3) -> f64 {
    let len = dir.length();
    if !len.is_finite() || len <= 0.0 {
        return 0.0;
    }
    let z = (dir.z / len).max(0.0);
    (z / HORIZON_FADE_DEG.to_radians().sin()).clamp(0.0, 1.0)
}

/// Interpolation weights of one light direction over a [`Grid`]: up to four
/// grid situations (`idx`, `w`) plus the pole plane (`pole`), the mean of all
/// situations of the first θ ring (see the module docs). All weights are
/// ≥ 0 and `w.iter().sum() + pole == 1` (to rounding). Unused slots have
/// weight 0 and index 0. Use [`GridWeights::expand`] to get plain
/// per-situation weights; a renderer that holds the planes as texture
/// layers can instead precompute the pole plane as one extra layer and use
/// the five weights directly.
///
/// Weights are f64 so that CPU consumers (inspection, the CPU reference
/// renderer) sum to 1 to 1e-15; [`GridWeights::to_gpu`] gives the f32 layout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridWeights {
    /// Situation (plane) indices, `Grid::index(itheta, iphi)`.
    pub idx: [u32; 4],
    pub w: [f64; 4],
    /// Weight of the pole plane: the mean of ring 0 (`itheta = 0`, every φ).
    pub pole: f64,
}

/// [`GridWeights`] in the layout a GPU uniform or storage buffer takes
/// (16-byte aligned vec4s; `pole` in `.x` of the last one).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GpuGridWeights {
    pub idx: [u32; 4],
    pub w: [f32; 4],
    pub pole: [f32; 4],
}

impl GridWeights {
    /// Only the pole plane: what θ = 0 and undefined directions map to.
    pub const POLE: GridWeights = GridWeights {
        idx: [0; 4],
        w: [0.0; 4],
        pole: 1.0,
    };

    /// Plain per-situation weights: the four grid entries (those with a
    /// non-zero weight) followed by the pole weight shared equally among the
    /// ring-0 situations. An index may occur more than once; consumers add.
    pub fn expand<'a>(&'a self, grid: &'a Grid) -> impl Iterator<Item = (usize, f64)> + 'a {
        let n_phi = grid.phis_deg.len();
        let ring_w = if n_phi > 0 && !grid.thetas_deg.is_empty() {
            self.pole / n_phi as f64
        } else {
            0.0
        };
        let ring_len = if ring_w > 0.0 { n_phi } else { 0 };
        self.idx
            .iter()
            .zip(self.w.iter())
            .filter(|(_, w)| **w > 0.0)
            .map(|(&i, &w)| (i as usize, w))
            .chain((0..ring_len).map(move |iphi| (grid.index(0, iphi), ring_w)))
    }

    /// Calls `f(index, weight)` for every expanded entry (see [`Self::expand`]).
    pub fn for_each(&self, grid: &Grid, mut f: impl FnMut(usize, f64)) {
        for (i, w) in self.expand(grid) {
            f(i, w);
        }
    }

    /// Adds the expanded weights into `dense` (one slot per situation);
    /// entries beyond `dense.len()` are ignored.
    pub fn accumulate(&self, grid: &Grid, dense: &mut [f64]) {
        for (i, w) in self.expand(grid) {
            if let Some(slot) = dense.get_mut(i) {
                *slot += w;
            }
        }
    }

    /// The GPU layout (weights rounded to f32).
    pub fn to_gpu(&self) -> GpuGridWeights {
        GpuGridWeights {
            idx: self.idx,
            w: self.w.map(|w| w as f32),
            pole: [self.pole as f32, 0.0, 0.0, 0.0],
        }
    }
}

/// Interpolation along one ring of φ (wrapping): `(j0, j1, t)` meaning weight
/// `1 − t` on `j0` and `t` on `j1`. `phi` is in [0, 360); `phis` strictly
/// increasing in [0, 360) and non-empty.
fn phi_cell(phis: &[f64], phi: f64) -> (usize, usize, f64) {
    let n = phis.len();
    if n <= 1 {
        return (0, 0, 0.0);
    }
    // Number of grid φ ≤ phi; the cell [phis[k-1], phis[k]) holds phi.
    let k = phis.partition_point(|&p| p <= phi);
    let (j0, j1, start, span) = if k == 0 || k == n {
        // The wrap cell between the last φ and the first φ + 360.
        let last = phis[n - 1];
        let start = if phi >= last { last } else { last - 360.0 };
        (n - 1, 0, start, phis[0] + 360.0 - last)
    } else {
        (k - 1, k, phis[k - 1], phis[k] - phis[k - 1])
    };
    if span.is_nan() || span <= 0.0 || span.is_infinite() {
        return (j0, j0, 0.0);
    }
    let t = ((phi - start) / span).clamp(0.0, 1.0);
    (j0, j1, t)
}

/// Brings any finite (θ, φ) to θ in [0, 180] with the same direction.
fn canonical_angles(theta_deg: f64, phi_deg: f64) -> (f64, f64) {
    let mut theta = theta_deg.rem_euclid(360.0);
    let mut phi = phi_deg;
    if theta > 180.0 {
        // Going past the nadir comes back up on the opposite side.
        theta = 360.0 - theta;
        phi += 180.0;
    }
    (theta, wrap_deg(phi))
}

impl Grid {
    pub fn n_theta(&self) -> usize {
        self.thetas_deg.len()
    }

    pub fn n_phi(&self) -> usize {
        self.phis_deg.len()
    }

    /// Number of situations (planes) of the grid.
    pub fn len(&self) -> usize {
        self.n_theta() * self.n_phi()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Plane index of (θ ring, φ column): φ-major, `iphi * n_theta + itheta`.
    pub fn index(&self, itheta: usize, iphi: usize) -> usize {
        iphi * self.thetas_deg.len() + itheta
    }

    /// Interpolation weights of the light at (θ, φ) in degrees.
    ///
    /// - Inside the grid: bilinear in (θ, φ), cells found by binary search
    ///   (the axes need not be uniform); φ wraps, the last cell running from
    ///   the last φ to the first φ + 360. With a single φ only θ interpolates.
    /// - 0 ≤ θ < first ring: the φ-interpolated ring 0 blended with the pole
    ///   plane by t = θ / θ₀, so θ = 0 is the pole plane alone, whatever φ.
    /// - θ ≥ last ring: clamped to the last ring.
    /// - Below the horizon (θ > 90): the horizon clamp (θ = 90, same φ);
    ///   renderers multiply by [`horizon_visibility`] to switch it off.
    /// - θ < 0 or > 180 name the same direction as |θ| mod 360 (with φ + 180
    ///   where that crosses the pole); NaN or infinite input gives
    ///   [`GridWeights::POLE`].
    pub fn weights(&self, theta_deg: f64, phi_deg: f64) -> GridWeights {
        let n_theta = self.thetas_deg.len();
        if !theta_deg.is_finite()
            || !phi_deg.is_finite()
            || n_theta == 0
            || self.phis_deg.is_empty()
        {
            return GridWeights::POLE;
        }
        let (theta, phi) = canonical_angles(theta_deg, phi_deg);
        // Horizon clamp; then the last-ring clamp.
        let theta = theta.min(90.0);
        let (j0, j1, tp) = phi_cell(&self.phis_deg, phi);
        let th = &self.thetas_deg;
        let (i0, i1, tt, ring_share) = if theta < th[0] {
            // Pole blend: ring 0 gets t = θ/θ₀, the pole plane the rest.
            // th[0] > theta ≥ 0, so th[0] > 0 here.
            (0, 0, 0.0, (theta / th[0]).clamp(0.0, 1.0))
        } else if theta >= th[n_theta - 1] {
            (n_theta - 1, n_theta - 1, 0.0, 1.0)
        } else {
            let k = th.partition_point(|&t| t <= theta);
            // th[0] ≤ theta < th[last] ⇒ 1 ≤ k ≤ n_theta − 1.
            let i0 = k.saturating_sub(1);
            let i1 = k.min(n_theta - 1);
            let span = th[i1] - th[i0];
            let tt = if span > 0.0 {
                ((theta - th[i0]) / span).clamp(0.0, 1.0)
            } else {
                0.0
            };
            (i0, i1, tt, 1.0)
        };
        let mut w = [
            ring_share * (1.0 - tt) * (1.0 - tp),
            ring_share * (1.0 - tt) * tp,
            ring_share * tt * (1.0 - tp),
            ring_share * tt * tp,
        ];
        let mut idx = [
            self.index(i0, j0),
            self.index(i0, j1),
            self.index(i1, j0),
            self.index(i1, j1),
        ]
        .map(|i| i as u32);
        for (i, wk) in idx.iter_mut().zip(w.iter_mut()) {
            if *wk <= 0.0 {
                *wk = 0.0;
                *i = 0;
            }
        }
        GridWeights {
            idx,
            w,
            pole: 1.0 - ring_share,
        }
    }

    /// [`Grid::weights`] of a light direction in the tangent frame (any
    /// length; z < 0 is below the horizon). Zero or non-finite vectors give
    /// [`GridWeights::POLE`].
    pub fn weights_dir(&self, dir: DVec3) -> GridWeights {
        match angles_from_dir(dir) {
            Some((theta, phi)) => self.weights(theta, phi),
            None => GridWeights::POLE,
        }
    }
}

/// Where each (LED, rotary) frame of a rig scan lands in the situation table
/// built by [`SituationTable::from_rig`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RigLayout {
    pub n_led: usize,
    pub n_rotary: usize,
    /// `plane_of[rotary * n_led + led]`.
    plane_of: Vec<usize>,
}

impl RigLayout {
    /// Plane index of the frame taken with LED `led` at turntable step
    /// `rotary` (indices into the lists given to `from_rig`); `None` when
    /// out of range.
    pub fn plane(&self, led: usize, rotary: usize) -> Option<usize> {
        if led >= self.n_led || rotary >= self.n_rotary {
            return None;
        }
        self.plane_of.get(rotary * self.n_led + led).copied()
    }

    /// The (led, rotary) frame that fills plane `plane`.
    pub fn source_of(&self, plane: usize) -> Option<(usize, usize)> {
        let k = self.plane_of.iter().position(|&p| p == plane)?;
        Some((k % self.n_led, k / self.n_led))
    }
}

impl SituationTable {
    /// A table in the given order; detects whether it is a φ-major grid.
    pub fn new(situations: Vec<Situation>) -> Self {
        let grid = detect_grid(&situations);
        Self {
            situations,
            grid,
            scattered: OnceLock::new(),
        }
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

    /// The situations of a turntable rig: LED polar angles × rotary angles,
    /// the LED arc at azimuth α. Each frame lights the part from
    /// (θ, [`rig_phi_deg`](α, R)); the table is in φ-major order with both
    /// axes sorted ascending, so it is a [`Grid`] whenever the angles are
    /// distinct (as a validated profile guarantees). The layout maps each
    /// (LED, rotary) frame to its plane.
    pub fn from_rig(
        led_theta_deg: &[f64],
        rotary_deg: &[f64],
        arc_azimuth_deg: f64,
    ) -> (Self, RigLayout) {
        let n_led = led_theta_deg.len();
        let n_rotary = rotary_deg.len();
        let mut led_order: Vec<usize> = (0..n_led).collect();
        led_order.sort_by(|&a, &b| led_theta_deg[a].total_cmp(&led_theta_deg[b]));
        let phis: Vec<f64> = rotary_deg
            .iter()
            .map(|&r| rig_phi_deg(arc_azimuth_deg, r))
            .collect();
        let mut rot_order: Vec<usize> = (0..n_rotary).collect();
        rot_order.sort_by(|&a, &b| phis[a].total_cmp(&phis[b]));

        let mut situations = Vec::with_capacity(n_led * n_rotary);
        let mut plane_of = vec![0; n_led * n_rotary];
        for (iphi, &ir) in rot_order.iter().enumerate() {
            for (itheta, &il) in led_order.iter().enumerate() {
                situations.push(Situation::from_angles(led_theta_deg[il], phis[ir]));
                plane_of[ir * n_led + il] = iphi * n_led + itheta;
            }
        }
        (
            Self::new(situations),
            RigLayout {
                n_led,
                n_rotary,
                plane_of,
            },
        )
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

    /// The triangulation of a table that is not a grid (built on first
    /// call); `None` for grid and empty tables.
    pub fn triangulation(&self) -> Option<&Triangulation> {
        if self.grid.is_some() || self.situations.is_empty() {
            return None;
        }
        Some(
            self.scattered
                .get_or_init(|| Arc::new(Triangulation::new(&self.situations))),
        )
    }

    /// How this table interpolates; `None` when it is empty.
    pub fn interpolation(&self) -> Option<Interpolation<'_>> {
        match &self.grid {
            Some(g) => Some(Interpolation::Grid(g)),
            None => self.triangulation().map(Interpolation::Scattered),
        }
    }

    /// Per-situation interpolation weights of a light direction: distinct
    /// indices in ascending order, weights > 0 summing to 1. Grid tables use
    /// [`Grid::weights`], others their [`Triangulation`] (barycentric inside
    /// the hull, the nearest hull point outside it; see
    /// [`scattered`]). `None` when the table is empty (or no situation has a
    /// finite direction).
    pub fn weights(&self, dir: DVec3) -> Option<Vec<(usize, f64)>> {
        let mut out: Vec<(usize, f64)> = match self.interpolation()? {
            Interpolation::Grid(grid) => grid.weights_dir(dir).expand(grid).collect(),
            Interpolation::Scattered(t) => t.weights_dir(dir).expand(t).collect(),
        };
        if out.is_empty() {
            return None;
        }
        out.sort_by_key(|&(i, _)| i);
        let mut merged: Vec<(usize, f64)> = Vec::with_capacity(out.len());
        for (i, w) in out {
            match merged.last_mut() {
                Some((j, acc)) if *j == i => *acc += w,
                _ => merged.push((i, w)),
            }
        }
        Some(merged)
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
    if n_theta == 0 || !s.len().is_multiple_of(n_theta) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn default_grid() -> Grid {
        let thetas: Vec<f64> = (0..20).map(|i| 2.25 + 4.5 * i as f64).collect();
        let rotary: Vec<f64> = (0..24).map(|i| 15.0 * i as f64).collect();
        let (table, _) = SituationTable::from_rig(&thetas, &rotary, 0.0);
        table.grid().cloned().expect("default rig forms a grid")
    }

    fn quick_grid() -> Grid {
        let thetas: Vec<f64> = (0..10).map(|i| 4.5 + 9.0 * i as f64).collect();
        let rotary: Vec<f64> = (0..8).map(|i| 45.0 * i as f64).collect();
        let (table, _) = SituationTable::from_rig(&thetas, &rotary, 0.0);
        table.grid().cloned().expect("quick rig forms a grid")
    }

    /// Uneven in both axes, like rig-conformance data.
    fn irregular_grid() -> Grid {
        Grid {
            thetas_deg: vec![5.0, 12.0, 30.0, 61.0, 80.0],
            phis_deg: vec![0.0, 90.0, 180.0, 270.0, 315.0],
        }
    }

    fn single_phi_grid() -> Grid {
        Grid {
            thetas_deg: vec![10.0, 40.0, 70.0],
            phis_deg: vec![30.0],
        }
    }

    fn grids() -> Vec<(&'static str, Grid)> {
        vec![
            ("default", default_grid()),
            ("quick", quick_grid()),
            ("irregular", irregular_grid()),
            ("single-phi", single_phi_grid()),
        ]
    }

    fn dense(grid: &Grid, gw: &GridWeights) -> Vec<f64> {
        let mut d = vec![0.0; grid.len()];
        gw.accumulate(grid, &mut d);
        d
    }

    fn max_diff(a: &[f64], b: &[f64]) -> (usize, f64) {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .enumerate()
            .fold((0, 0.0), |acc, (i, d)| if d > acc.1 { (i, d) } else { acc })
    }

    /// Smallest φ cell, including the wrap cell.
    fn min_phi_span(grid: &Grid) -> f64 {
        let p = &grid.phis_deg;
        let wrap = p[0] + 360.0 - p[p.len() - 1];
        p.windows(2).map(|w| w[1] - w[0]).fold(wrap, f64::min)
    }

    fn check_valid(name: &str, grid: &Grid, gw: &GridWeights, what: &str) {
        for (i, w) in gw.expand(grid) {
            assert!(i < grid.len(), "{name}: {what}: index {i} out of range");
            assert!(
                w.is_finite() && w >= 0.0,
                "{name}: {what}: weight of situation {i} = {w}"
            );
        }
        let sum: f64 = gw.expand(grid).map(|(_, w)| w).sum();
        assert!(
            (sum - 1.0).abs() < 1e-9,
            "{name}: {what}: weights sum to {sum}, expected 1 ({gw:?})"
        );
    }

    fn any_dir() -> impl Strategy<Value = DVec3> {
        prop_oneof![
            // Uniform on the sphere.
            (-1.0f64..=1.0, 0.0f64..360.0).prop_map(|(z, phi)| {
                let r = (1.0 - z * z).max(0.0).sqrt();
                let (s, c) = phi.to_radians().sin_cos();
                DVec3::new(r * c, r * s, z)
            }),
            // Unnormalized, including near-zero.
            (-10.0f64..10.0, -10.0f64..10.0, -10.0f64..10.0)
                .prop_map(|(x, y, z)| DVec3::new(x, y, z)),
            Just(DVec3::Z),
            Just(DVec3::NEG_Z),
            Just(DVec3::ZERO),
            (0.0f64..360.0).prop_map(|p| dir_from_angles(90.0, p)),
            (0.0f64..90.0).prop_map(|t| dir_from_angles(t, 359.999)),
            (0.0f64..360.0).prop_map(|p| dir_from_angles(1e-7, p)),
            (90.0f64..=180.0, 0.0f64..360.0).prop_map(|(t, p)| dir_from_angles(t, p)),
        ]
    }

    proptest! {
        #[test]
        fn weights_valid_on_whole_sphere(dir in any_dir()) {
            for (name, grid) in grids() {
                let gw = grid.weights_dir(dir);
                check_valid(name, &grid, &gw, &format!("dir {dir:?}"));
            }
        }

        #[test]
        fn weights_valid_for_any_angles(theta in -720.0f64..720.0, phi in -720.0f64..720.0) {
            for (name, grid) in grids() {
                let gw = grid.weights(theta, phi);
                check_valid(name, &grid, &gw, &format!("θ={theta} φ={phi}"));
            }
        }

        #[test]
        fn continuous_across_phi_wrap(theta in 0.0f64..120.0, eps in 1e-9f64..1e-3) {
            for (name, grid) in grids() {
                let a = dense(&grid, &grid.weights(theta, 360.0 - eps));
                let b = dense(&grid, &grid.weights(theta, eps));
                let (i, d) = max_diff(&a, &b);
                let tol = 2.0 * eps / min_phi_span(&grid) + 1e-12;
                prop_assert!(d <= tol,
                    "{}: θ={} φ=360−{} vs {}: situation {} differs by {} > {}",
                    name, theta, eps, eps, i, d, tol);
            }
        }

        #[test]
        fn continuous_at_pole(phi in 0.0f64..360.0, eps in 1e-9f64..1e-2) {
            for (name, grid) in grids() {
                let at_pole = dense(&grid, &grid.weights(0.0, 0.0));
                let near = dense(&grid, &grid.weights(eps, phi));
                let (i, d) = max_diff(&at_pole, &near);
                let tol = 2.0 * eps / grid.thetas_deg[0] + 1e-12;
                prop_assert!(d <= tol,
                    "{}: θ={} φ={} vs pole: situation {} differs by {} > {}",
                    name, eps, phi, i, d, tol);
            }
        }

        #[test]
        fn pole_independent_of_phi(phi in -1000.0f64..1000.0) {
            for (name, grid) in grids() {
                let a = dense(&grid, &grid.weights(0.0, 0.0));
                let b = dense(&grid, &grid.weights(0.0, phi));
                prop_assert_eq!(&a, &b, "{}: θ=0 at φ={} differs from φ=0", name, phi);
            }
        }
    }

    #[test]
    fn grid_nodes_reproduce_exactly() {
        for (name, grid) in grids() {
            for (iphi, &phi) in grid.phis_deg.iter().enumerate() {
                for (itheta, &theta) in grid.thetas_deg.iter().enumerate() {
                    let k = grid.index(itheta, iphi);
                    let d = dense(&grid, &grid.weights(theta, phi));
                    assert_eq!(
                        d[k], 1.0,
                        "{name}: node θ={theta} φ={phi} (plane {k}): {d:?}"
                    );
                    let d = dense(&grid, &grid.weights_dir(dir_from_angles(theta, phi)));
                    assert!(
                        (d[k] - 1.0).abs() < 1e-9,
                        "{name}: node θ={theta} φ={phi} via direction: weight {}",
                        d[k]
                    );
                }
            }
        }
    }

    #[test]
    fn bilinear_inside_irregular_cells() {
        let g = irregular_grid();
        // θ halfway between 5 and 12, φ halfway through the wrap cell 315 → 360.
        let d = dense(&g, &g.weights(8.5, 337.5));
        for (it, ip) in [(0, 4), (0, 0), (1, 4), (1, 0)] {
            let k = g.index(it, ip);
            assert!(
                (d[k] - 0.25).abs() < 1e-12,
                "θ ring {it}, φ column {ip}: weight {}",
                d[k]
            );
        }
        // A quarter of the way from 90 to 180, on ring 30°.
        let d = dense(&g, &g.weights(30.0, 112.5));
        assert!((d[g.index(2, 1)] - 0.75).abs() < 1e-12, "{d:?}");
        assert!((d[g.index(2, 2)] - 0.25).abs() < 1e-12, "{d:?}");
    }

    #[test]
    fn pole_blend_and_clamps() {
        let g = quick_grid(); // θ₀ = 4.5, last ring 85.5
        // Halfway to the first ring on a node's φ: half that node, half the pole plane.
        let d = dense(&g, &g.weights(2.25, 45.0));
        let k = g.index(0, 1);
        let ring = 0.5 / g.n_phi() as f64;
        assert!((d[k] - (0.5 + ring)).abs() < 1e-12, "plane {k}: {}", d[k]);
        assert!((d[g.index(0, 0)] - ring).abs() < 1e-12);
        // Beyond the last ring and below the horizon: the last ring.
        for theta in [87.0, 90.0, 135.0] {
            let d = dense(&g, &g.weights(theta, 90.0));
            assert_eq!(d[g.index(9, 2)], 1.0, "θ={theta}");
        }
        // Below the horizon by direction keeps φ.
        let d = dense(&g, &g.weights_dir(DVec3::new(0.0, 1.0, -0.5)));
        assert!((d[g.index(9, 2)] - 1.0).abs() < 1e-12, "{d:?}");
    }

    #[test]
    fn single_phi_interpolates_theta_only() {
        let g = single_phi_grid();
        for phi in [0.0, 30.0, 200.0] {
            let d = dense(&g, &g.weights(25.0, phi));
            assert_eq!(d, vec![0.5, 0.5, 0.0], "φ={phi}");
        }
    }

    #[test]
    fn non_finite_input_is_the_pole_plane() {
        let g = default_grid();
        for gw in [
            g.weights(f64::NAN, 10.0),
            g.weights(10.0, f64::INFINITY),
            g.weights_dir(DVec3::new(f64::NAN, 0.0, 1.0)),
            g.weights_dir(DVec3::new(0.0, f64::INFINITY, 1.0)),
            g.weights_dir(DVec3::ZERO),
        ] {
            assert_eq!(gw, GridWeights::POLE);
            check_valid("default", &g, &gw, "non-finite");
        }
        assert_eq!(horizon_visibility(DVec3::new(f64::NAN, 0.0, 1.0)), 0.0);
        assert!(!above_horizon(DVec3::ZERO));
    }

    #[test]
    fn horizon_visibility_ramps_to_zero() {
        assert_eq!(horizon_visibility(DVec3::Z), 1.0);
        assert_eq!(horizon_visibility(dir_from_angles(87.75, 10.0)), 1.0);
        assert!(horizon_visibility(dir_from_angles(90.0, 10.0)) < 1e-12);
        assert_eq!(horizon_visibility(DVec3::new(1.0, 0.0, -0.1)), 0.0);
        let mid = horizon_visibility(dir_from_angles(89.0, 0.0));
        assert!((mid - 0.5).abs() < 1e-3, "θ=89: {mid}");
        assert!(above_horizon(DVec3::new(5.0, 0.0, 0.01)));
        assert!(!above_horizon(DVec3::new(5.0, 0.0, 0.0)));
    }

    #[test]
    fn table_weights_merge_grid_and_scattered() {
        let g = quick_grid();
        let table = SituationTable::from_grid(&g.thetas_deg, &g.phis_deg);
        let w = table
            .weights(dir_from_angles(2.0, 10.0))
            .expect("grid table");
        assert!(
            w.windows(2).all(|p| p[0].0 < p[1].0),
            "indices not distinct ascending: {w:?}"
        );
        let sum: f64 = w.iter().map(|x| x.1).sum();
        assert!((sum - 1.0).abs() < 1e-12, "sum {sum}");
        assert_eq!(
            w.len(),
            g.n_phi(),
            "pole blend touches every ring-0 situation"
        );

        let scattered = SituationTable::new(vec![
            Situation::from_angles(30.0, 10.0),
            Situation::from_angles(50.0, 200.0),
            Situation::from_angles(20.0, 100.0),
        ]);
        assert!(scattered.grid().is_none());
        // Scattered: the triangulation's weights, exact at a situation.
        let w = scattered
            .weights(dir_from_angles(50.0, 200.0))
            .expect("scattered table has weights");
        assert_eq!(w, vec![(1, 1.0)]);
        let w = scattered.weights(DVec3::Z).expect("weights");
        let sum: f64 = w.iter().map(|x| x.1).sum();
        assert!((sum - 1.0).abs() < 1e-12, "zenith: {w:?}");
        assert_eq!(scattered.clone(), scattered, "equality ignores the cache");
        assert!(SituationTable::new(Vec::new()).weights(DVec3::Z).is_none());
    }

    #[test]
    fn gpu_layout_is_48_bytes() {
        assert_eq!(std::mem::size_of::<GpuGridWeights>(), 48);
        let g = quick_grid();
        let gpu = g.weights(20.0, 30.0).to_gpu();
        let sum: f32 = gpu.w.iter().sum::<f32>() + gpu.pole[0];
        assert!((sum - 1.0).abs() < 1e-6);
    }

    #[test]
    fn angles_round_trip() {
        for theta in [0.5, 10.0, 45.0, 89.9, 90.0, 135.0, 179.5] {
            for phi in [0.0, 0.1, 90.0, 180.0, 270.0, 359.9] {
                let d = dir_from_angles(theta, phi);
                assert!((d.length() - 1.0).abs() < 1e-12);
                let (t, p) = angles_from_dir(d * 3.0).expect("finite non-zero");
                assert!((t - theta).abs() < 1e-9, "θ {theta} → {t}");
                let dp = (p - phi + 540.0).rem_euclid(360.0) - 180.0;
                assert!(dp.abs() < 1e-9, "θ {theta} φ {phi} → φ {p}");
            }
        }
        assert_eq!(angles_from_dir(DVec3::Z), Some((0.0, 0.0)));
        assert_eq!(
            angles_from_dir(DVec3::new(0.0, 0.0, -2.0)),
            Some((180.0, 0.0))
        );
        assert_eq!(angles_from_dir(DVec3::ZERO), None);
        assert_eq!(angles_from_dir(DVec3::new(f64::NAN, 0.0, 1.0)), None);
        let s = Situation::from_dir(DVec3::new(0.0, 2.0, 0.0)).expect("non-zero");
        assert!((s.theta_deg - 90.0).abs() < 1e-12 && (s.phi_deg - 90.0).abs() < 1e-12);
    }

    #[test]
    fn directions_whose_length_overflows_or_underflows_are_directions() {
        // θ of (1, 1, 1) is atan(√2), φ 45°.
        let diag = 2f64.sqrt().atan().to_degrees();
        for (v, theta, phi) in [
            (DVec3::splat(1e300), diag, 45.0),
            (DVec3::splat(1e-300), diag, 45.0),
            (DVec3::splat(f64::MAX), diag, 45.0),
            (DVec3::new(5e-324, 0.0, 5e-324), 45.0, 0.0),
            (DVec3::new(0.0, -1e200, 0.0), 90.0, 270.0),
            (DVec3::new(0.0, 0.0, -1e-320), 180.0, 0.0),
            (DVec3::new(1e-170, 1e-170, 0.0), 90.0, 45.0),
        ] {
            let (t, p) = angles_from_dir(v).unwrap_or_else(|| panic!("{v:?} rejected"));
            assert!(
                (t - theta).abs() < 1e-12 && (p - phi).abs() < 1e-12,
                "{v:?}: expected ({theta}, {phi}), got ({t}, {p})"
            );
            let s = Situation::from_dir(v).unwrap_or_else(|| panic!("{v:?} rejected"));
            assert!(
                (s.dir.length() - 1.0).abs() < 1e-15,
                "{v:?}: |dir| = {}",
                s.dir.length()
            );
            assert!(
                (s.dir - dir_from_angles(theta, phi)).length() < 1e-12,
                "{v:?}: dir {:?}",
                s.dir
            );
        }
        // Unchanged inside the range: the plain formula's bits.
        let v = DVec3::new(0.3, -0.4, 1.2);
        let d = v / v.length();
        let rho = (d.x * d.x + d.y * d.y).sqrt();
        assert_eq!(
            angles_from_dir(v),
            Some((
                rho.atan2(d.z).to_degrees(),
                wrap_deg(d.y.atan2(d.x).to_degrees())
            ))
        );
        for v in [
            DVec3::ZERO,
            DVec3::new(f64::INFINITY, 0.0, 0.0),
            DVec3::new(f64::NAN, 1e300, 0.0),
        ] {
            assert_eq!(angles_from_dir(v), None, "{v:?}");
        }
    }

    #[test]
    fn wrap_deg_cases() {
        for (a, want) in [
            (0.0, 0.0),
            (360.0, 0.0),
            (-15.0, 345.0),
            (725.0, 5.0),
            (-720.0, 0.0),
            (359.5, 359.5),
        ] {
            assert_eq!(wrap_deg(a), want, "wrap_deg({a})");
        }
        let tiny = wrap_deg(-1e-20);
        assert!((0.0..360.0).contains(&tiny), "wrap_deg(-1e-20) = {tiny}");
        assert_eq!(rig_phi_deg(0.0, 15.0), 345.0);
        assert_eq!(rig_phi_deg(90.0, 45.0), 45.0);
    }

    #[test]
    fn detect_grid_phi_major_vs_shuffled() {
        let thetas = [10.0, 30.0, 50.0];
        let phis = [0.0, 120.0, 240.0];
        let table = SituationTable::from_grid(&thetas, &phis);
        let g = table.grid().expect("φ-major table is a grid");
        assert_eq!(g.thetas_deg, thetas);
        assert_eq!(g.phis_deg, phis);

        let mut shuffled = table.situations().to_vec();
        shuffled.swap(1, 5);
        assert!(
            SituationTable::new(shuffled).grid().is_none(),
            "shuffled table detected as grid"
        );
        // θ-major order is not the grid layout either.
        let theta_major: Vec<Situation> = thetas
            .iter()
            .flat_map(|&t| phis.iter().map(move |&p| Situation::from_angles(t, p)))
            .collect();
        assert!(SituationTable::new(theta_major).grid().is_none());
        assert!(SituationTable::new(Vec::new()).grid().is_none());
    }

    #[test]
    fn from_rig_layout_maps_frames_to_sorted_planes() {
        let thetas = [30.0, 10.0]; // deliberately unsorted
        let rotary = [0.0, 90.0, 180.0, 270.0];
        let (table, layout) = SituationTable::from_rig(&thetas, &rotary, 0.0);
        let g = table.grid().expect("grid");
        assert_eq!(g.thetas_deg, vec![10.0, 30.0]);
        assert_eq!(g.phis_deg, vec![0.0, 90.0, 180.0, 270.0]);
        for (il, &t) in thetas.iter().enumerate() {
            for (ir, &r) in rotary.iter().enumerate() {
                let k = layout.plane(il, ir).expect("in range");
                let s = table.situations()[k];
                assert_eq!(s.theta_deg, t, "led {il} rotary {ir} → plane {k}");
                assert_eq!(
                    s.phi_deg,
                    rig_phi_deg(0.0, r),
                    "led {il} rotary {ir} → plane {k}"
                );
                assert_eq!(layout.source_of(k), Some((il, ir)));
            }
        }
        // R = 90 lights from φ = 270.
        assert_eq!(layout.plane(1, 1), Some(g.index(0, 3)));
        assert_eq!(layout.plane(2, 0), None);
    }
}
