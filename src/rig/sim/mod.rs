//! The virtual rig: renders a part under every lighting situation with
//! physically based reflectance, as the camera sees it on the turntable.
//!
//! Why a simulator at all: it is the embedded default rig, so the whole
//! chain (scan → build → inspect → report) runs and is tested without
//! hardware, and it knows the truth (where the defects are, what an ideal
//! ABTF plane looks like) that benchmarks and the builder's tests measure
//! against.
//!
//! # Scene
//!
//! An orthographic camera looks straight down (view v = (0, 0, 1), camera
//! frame x right, y up, z toward the camera; pixel y runs down). The part is
//! a flat plate on the turntable with a mesostructure height map and
//! spatially varying reflectance ([`Material`]); reflectance is
//! albedo/π + anisotropic GGX (module `shading`). The LEDs sit on the arc at the
//! finite distance `rig.arc_radius_mm` from the rotation centre: LED θ at
//! r·(sin θ cos α, sin θ sin α, cos θ) mm, so per pixel the light direction
//! and the irradiance E = irradiance · r²/d² vary across the field. That
//! pattern is fixed to the rig; the part turns under it.
//!
//! # Coordinates (DESIGN.md, contract)
//!
//! *Part pixels* are the ABTF pixels of a perfectly placed part: part pixel
//! a lies at rotary-0 camera pixel roi + a. The part is placed with an error
//! (shift d, rotation ψ about the rotation centre c), so part pixel a lies at
//! rotary-0 pixel q₀ = c + M(ψ)(roi + a − c) + d, and at turntable angle R
//! the camera sees it at c + M(R)(q₀ − c), M(R) = [[cos R, sin R],
//! [−sin R, cos R]] (counter-clockwise on screen). Vectors of the part frame
//! (height gradient, tangents) turn by R + ψ counter-clockwise in the
//! y-up camera frame. Frames are *not* back-rotated: the builder does that.
//!
//! # Sensor
//!
//! A reading is a fraction of full scale at the profile's exposure: π ×
//! radiance, the gain chosen so that a white Lambertian surface lit at
//! normal incidence by one LED from the arc radius reads `sim.irradiance`.
//! The builder stores reading / exposure_s. Readings saturate at 1 (metal
//! highlights do), and with `sim.noise` get Poisson-Gaussian noise and
//! quantization to `acquisition.bit_depth` (module `sensor`).
//! Each LED firing is scaled by a drift factor the tool does not know
//! (`intensity: None`).
//!
//! # Seeds
//!
//! The material's *design* depends only on the profile (its
//! [`material_seed_for`] the profile name), so all parts scanned with one
//! profile are the same product; the part seed draws the part's own
//! micro-texture (brushing, orange peel, thread irregularity, albedo; as
//! much as `sim.part_variation` says, module `material`), placement, drift,
//! noise and the position/outline of defects left to chance. Every random value is a function of (seed, frame, row), so a
//! frame does not depend on the order or the threads that load frames.
//!
//! # Performance
//!
//! The material is evaluated once per rig on a one-pixel lattice in part
//! space; per turntable angle a map of shading frames per camera pixel
//! (`Surfel`s) is built once and shared by that angle's LEDs (and dropped
//! once all of them were loaded), so one frame costs one short shading loop
//! per pixel. Pixels where a defect has sub-pixel detail (a narrow scratch)
//! are supersampled 4 × 4 so a 1 px groove is not aliased away.

mod defects;
mod material;
mod noise;
mod sensor;
mod shading;

pub use defects::{DefectKind, DefectSpec, DefectSpecError, Severity, random_defect};
pub use material::Material;

use crate::image_buf::ImageF32;
use crate::profile::Profile;
use crate::rig::{CaptureGeometry, FrameInfo, FrameLight, FrameSource, RigError};
use defects::{Effect, Shape};
use glam::Vec3;
use material::{MaterialCtx, MaterialGrid, texel};
use noise::{hash3, mix64};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use sensor::Sensor;
use shading::{Surfel, SurfelRows};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

/// How the part lies on the turntable relative to a perfect placement:
/// shifted by (dx, dy) pixels and turned by `rotation_deg` (counter-clockwise
/// on screen) about the rotation centre.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Placement {
    pub dx_px: f64,
    pub dy_px: f64,
    pub rotation_deg: f64,
}

// Stream tags: each random quantity has its own stream of the part seed.
const TAG_PLACEMENT: u64 = 0x706c_6163_656d_656e;
const TAG_DRIFT: u64 = 0x6472_6966_7400_0000;
const TAG_NOISE: u64 = 0x6e6f_6973_6500_0000;
const TAG_DEFECTS: u64 = 0x6465_6665_6374_7300;
const TAG_OUTLINE: u64 = 0x6f75_746c_696e_6500;
/// Salt of the material seed, so it shares no stream with part seeds.
const MATERIAL_SALT: u64 = 0x6d61_7465_7269_616c;

/// Supersampling of pixels with sub-pixel defect detail: SS_SIDE² samples.
const SS_SIDE: usize = 4;
const SS: usize = SS_SIDE * SS_SIDE;

/// The rotation of the `k`-th (1-based) of `n` good parts laid evenly
/// across the placement tolerance `±max_deg` (−max and +max at the ends),
/// as a golden model should be built: a sample turned within the parts'
/// range needs no azimuth compensation. The parts come from the centre
/// outwards (n = 4: −max/3, +max/3, −max, +max), so that the first, the
/// golden model's reference, is one nearest 0° and a sample anywhere in the
/// tolerance lies at most max + max/(n − 1) from it (registration on
/// brushed steel is less exact beyond about 3°). One part lies at 0°.
pub fn rotation_across_tolerance(max_deg: f64, k: usize, n: usize) -> f64 {
    if n < 2 {
        return 0.0;
    }
    // Symmetric numerators, so that ±r are exact negatives of each other.
    let at = |j: usize| max_deg * ((2 * j) as f64 - (n - 1) as f64) / (n - 1) as f64;
    let mut order: Vec<f64> = (0..n).map(at).collect();
    order.sort_by(|a, b| a.abs().total_cmp(&b.abs()).then(a.total_cmp(b)));
    order[k.clamp(1, n) - 1]
}

/// The material seed of a profile: FNV-1a of its name, mixed. Parts scanned
/// with one profile share the material texture whatever their part seed.
pub fn material_seed_for(profile_name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in profile_name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    mix64(h ^ MATERIAL_SALT)
}

/// One LED: position in the camera frame (mm, origin at the rotation centre
/// on the part plane).
#[derive(Debug, Clone, Copy)]
struct Led {
    pos: Vec3,
}

/// Shading frames of every camera pixel at one turntable angle.
struct RotaryMap {
    surfels: SurfelRows,
    /// Supersampled pixels: (pixel index, start in `sub`), SS surfels each.
    complex: Vec<(usize, usize)>,
    sub: Vec<Surfel>,
}

/// The rig's map cache slot: a map and how many frames it has served.
type Slot = Mutex<Option<(Arc<RotaryMap>, usize)>>;

/// Part placement transforms (see the module docs).
#[derive(Debug, Clone, Copy)]
struct Xf {
    c: [f64; 2],
    roi: [f64; 2],
    d: [f64; 2],
    cos_psi: f64,
    sin_psi: f64,
}

/// M(θ) v in pixel coordinates for (cos θ, sin θ): counter-clockwise on screen.
#[inline]
fn m_rot(c: f64, s: f64, v: [f64; 2]) -> [f64; 2] {
    [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
}

/// M(θ)ᵀ v = M(−θ) v.
#[inline]
fn m_rot_t(c: f64, s: f64, v: [f64; 2]) -> [f64; 2] {
    [c * v[0] - s * v[1], s * v[0] + c * v[1]]
}

impl Xf {
    /// Part pixel of the part point at rotary-0 pixel q0.
    #[inline]
    fn part_from_rot0(&self, q0: [f64; 2]) -> [f64; 2] {
        let v = [q0[0] - self.d[0] - self.c[0], q0[1] - self.d[1] - self.c[1]];
        let w = m_rot_t(self.cos_psi, self.sin_psi, v);
        [
            self.c[0] + w[0] - self.roi[0],
            self.c[1] + w[1] - self.roi[1],
        ]
    }

    /// Rotary-0 pixel of part pixel a.
    #[inline]
    fn rot0_from_part(&self, a: [f64; 2]) -> [f64; 2] {
        let v = [
            a[0] + self.roi[0] - self.c[0],
            a[1] + self.roi[1] - self.c[1],
        ];
        let w = m_rot(self.cos_psi, self.sin_psi, v);
        [self.c[0] + w[0] + self.d[0], self.c[1] + w[1] + self.d[1]]
    }
}

/// The virtual rig for one part: a [`FrameSource`] with one frame per
/// (LED, turntable step), rotary-major (`frame = rotary · n_led + led`).
pub struct SimRig {
    geometry: CaptureGeometry,
    frames: Vec<FrameInfo>,
    /// (led, rotary) of each frame.
    situations: Vec<(usize, usize)>,
    material: Material,
    material_seed: u64,
    seed: u64,
    /// `sim.part_variation`: how much the micro-texture is the part's own.
    part_variation: f64,
    placement: Placement,
    /// Largest placement shift the material lattice was built for.
    grid_shift_px: f64,
    defects: Vec<DefectSpec>,
    shapes: Vec<Shape>,
    grid: Arc<MaterialGrid>,
    leds: Vec<Led>,
    /// (cos R, sin R) per turntable step.
    rotary_cs: Vec<(f64, f64)>,
    rotary_rad: Vec<f64>,
    /// Drift factor per frame.
    drift: Vec<f64>,
    sensor: Sensor,
    exposure_s: f64,
    /// irradiance · r²: E at distance d is this / d².
    e_r2: f64,
    mono: bool,
    cache: Vec<Slot>,
}

impl std::fmt::Debug for SimRig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimRig")
            .field("part_id", &self.geometry.part_id)
            .field("material", &self.material)
            .field("seed", &self.seed)
            .field("placement", &self.placement)
            .field("defects", &self.defects)
            .finish_non_exhaustive()
    }
}

fn invalid(profile: &Profile, message: String) -> RigError {
    RigError::Invalid {
        path: profile
            .source
            .clone()
            .unwrap_or_else(|| PathBuf::from(format!("profile {}", profile.name))),
        message,
    }
}

impl SimRig {
    /// The virtual rig for part `part_id` scanned with `profile`; `seed`
    /// draws placement, drift, noise and whatever the defect specs leave to
    /// chance (their position, a scratch's direction).
    pub fn new(
        profile: &Profile,
        part_id: &str,
        seed: u64,
        defects: Vec<DefectSpec>,
    ) -> Result<SimRig, RigError> {
        let rig = &profile.rig;
        let acq = &profile.acquisition;
        let sim = &profile.sim;
        let material = Material::from_name(&sim.material).ok_or_else(|| {
            invalid(
                profile,
                format!(
                    "sim.material: unknown material `{}` (expected one of {})",
                    sim.material,
                    Material::NAMES.join(", ")
                ),
            )
        })?;
        if acq.channels != 1 && acq.channels != 3 {
            return Err(invalid(
                profile,
                format!("acquisition.channels: {} (expected 1 or 3)", acq.channels),
            ));
        }
        let [w, h] = rig.camera_px;
        let roi = rig.roi;
        if w == 0
            || h == 0
            || roi.width == 0
            || roi.height == 0
            || u64::from(roi.x) + u64::from(roi.width) > u64::from(w)
            || u64::from(roi.y) + u64::from(roi.height) > u64::from(h)
        {
            return Err(invalid(
                profile,
                format!(
                    "rig.roi_px: [{}, {}, {}, {}] is empty or leaves the {w}x{h} camera image",
                    roi.x, roi.y, roi.width, roi.height
                ),
            ));
        }
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(invalid(profile, format!("{key}: {v} (expected > 0)")))
            }
        };
        positive("rig.arc_radius_mm", rig.arc_radius_mm)?;
        positive("rig.mm_per_px", rig.mm_per_px)?;
        positive("acquisition.exposure_s", acq.exposure_s)?;
        positive("acquisition.full_well_e", acq.full_well_e)?;
        positive("sim.irradiance", sim.irradiance)?;
        if !(1..=24).contains(&acq.bit_depth) {
            return Err(invalid(
                profile,
                format!("acquisition.bit_depth: {} (expected 1..=24)", acq.bit_depth),
            ));
        }
        let nonneg = |key: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(invalid(profile, format!("{key}: {v} (expected >= 0)")))
            }
        };
        nonneg("acquisition.read_noise_e", acq.read_noise_e)?;
        nonneg("sim.placement_shift_px", sim.placement_shift_px)?;
        nonneg("sim.placement_rotation_deg", sim.placement_rotation_deg)?;
        nonneg("sim.led_drift", sim.led_drift)?;
        nonneg("sim.part_variation", sim.part_variation)?;
        if rig.led_theta_deg.is_empty() || rig.rotary_deg.is_empty() {
            return Err(invalid(
                profile,
                "rig: no LEDs or no turntable steps".to_string(),
            ));
        }
        if let Some(t) = rig
            .led_theta_deg
            .iter()
            .find(|t| !(t.is_finite() && **t >= 0.0 && **t < 90.0))
        {
            return Err(invalid(
                profile,
                format!("rig.led_theta_deg: {t} (expected in [0, 90))"),
            ));
        }
        if let Some(r) = rig.rotary_deg.iter().find(|r| !r.is_finite()) {
            return Err(invalid(
                profile,
                format!("rig.rotary_deg: {r} (not finite)"),
            ));
        }
        for (i, d) in defects.iter().enumerate() {
            let finite = [d.length_px, d.width_px, d.strength]
                .into_iter()
                .chain(d.x_px)
                .chain(d.y_px)
                .chain(d.angle_deg)
                .all(f64::is_finite);
            if !finite || d.length_px <= 0.0 || d.width_px <= 0.0 || d.strength < 0.0 {
                return Err(RigError::Other(format!(
                    "sim: defect {} `{d}`: sizes must be finite and > 0, depth/strength >= 0",
                    i + 1
                )));
            }
        }

        // Placement: uniform within ± the profile's maxima.
        let mut prng = Xoshiro256PlusPlus::seed_from_u64(mix64(seed ^ TAG_PLACEMENT));
        let mut sym = |max: f64| (prng.random::<f64>() * 2.0 - 1.0) * max;
        let placement = Placement {
            dx_px: sym(sim.placement_shift_px),
            dy_px: sym(sim.placement_shift_px),
            rotation_deg: sym(sim.placement_rotation_deg),
        };

        // Drift: half of the variance is the LED's own offset for this scan,
        // half varies from firing to firing.
        let mut drng = Xoshiro256PlusPlus::seed_from_u64(mix64(seed ^ TAG_DRIFT));
        let n_led = rig.led_theta_deg.len();
        let n_rot = rig.rotary_deg.len();
        let led_z: Vec<f64> = (0..n_led).map(|_| drng.sample(StandardNormal)).collect();
        let mut situations = Vec::with_capacity(n_led * n_rot);
        let mut frames = Vec::with_capacity(n_led * n_rot);
        let mut drift = Vec::with_capacity(n_led * n_rot);
        for (ir, &rot) in rig.rotary_deg.iter().enumerate() {
            for (il, &theta) in rig.led_theta_deg.iter().enumerate() {
                let z: f64 = drng.sample(StandardNormal);
                let g = 1.0 + sim.led_drift * std::f64::consts::FRAC_1_SQRT_2 * (led_z[il] + z);
                drift.push(g.max(0.0));
                situations.push((il, ir));
                frames.push(FrameInfo {
                    label: format!("θ={theta:.2},R={rot:.2}"),
                    light: FrameLight::Rig {
                        theta_deg: theta,
                        rotary_deg: rot,
                    },
                    intensity: None,
                    exposure_s: Some(acq.exposure_s),
                });
            }
        }

        let r_mm = rig.arc_radius_mm;
        let (sa, ca) = rig.arc_azimuth_deg.to_radians().sin_cos();
        let leds = rig
            .led_theta_deg
            .iter()
            .map(|t| {
                let (st, ct) = t.to_radians().sin_cos();
                Led {
                    pos: Vec3::new(
                        (r_mm * st * ca) as f32,
                        (r_mm * st * sa) as f32,
                        (r_mm * ct) as f32,
                    ),
                }
            })
            .collect();

        // Defects: resolve what was left to chance, in spec order.
        let mut krng = Xoshiro256PlusPlus::seed_from_u64(mix64(seed ^ TAG_DEFECTS));
        let defects: Vec<DefectSpec> = defects
            .iter()
            .map(|d| defects::resolve(d, [roi.width, roi.height], &mut krng))
            .collect();
        let shapes = defects
            .iter()
            .enumerate()
            .map(|(i, d)| Shape::new(d, hash3(seed, TAG_OUTLINE, i as u64)))
            .collect();

        let geometry = CaptureGeometry {
            camera_px: rig.camera_px,
            channels: acq.channels,
            rotation_center_px: rig.rotation_center_px,
            arc_azimuth_deg: rig.arc_azimuth_deg,
            roi_px: [roi.x, roi.y, roi.width, roi.height],
            mm_per_px: rig.mm_per_px,
            part_id: part_id.to_string(),
        };
        let material_seed = material_seed_for(&profile.name);
        let mono = acq.channels == 1;
        let grid_shift_px = grid_shift(&geometry, sim.placement_shift_px);
        let texture = Texture {
            material,
            material_seed,
            part_seed: seed,
            variation: sim.part_variation,
            mono,
        };
        let grid = Arc::new(build_grid(&geometry, &texture, grid_shift_px));
        let rotary_rad: Vec<f64> = rig.rotary_deg.iter().map(|r| r.to_radians()).collect();
        Ok(SimRig {
            frames,
            situations,
            material,
            material_seed,
            seed,
            part_variation: sim.part_variation,
            placement,
            grid_shift_px,
            defects,
            shapes,
            grid,
            leds,
            rotary_cs: rotary_rad.iter().map(|r| (r.cos(), r.sin())).collect(),
            cache: (0..n_rot).map(|_| Mutex::new(None)).collect(),
            rotary_rad,
            drift,
            sensor: Sensor {
                noise: sim.noise,
                full_well_e: acq.full_well_e,
                read_noise_e: acq.read_noise_e,
                levels: ((1u64 << acq.bit_depth) - 1) as f64,
            },
            exposure_s: acq.exposure_s,
            e_r2: sim.irradiance * r_mm * r_mm,
            mono,
            geometry,
        })
    }

    /// The same part placed as given instead of as drawn from the seed
    /// (values must be finite; a part shifted out of view shows the edge of
    /// the material lattice stretched).
    pub fn with_placement(mut self, placement: Placement) -> Self {
        let shift = grid_shift(
            &self.geometry,
            placement.dx_px.abs().max(placement.dy_px.abs()),
        );
        if shift > self.grid_shift_px {
            self.grid_shift_px = shift;
            self.grid = Arc::new(build_grid(&self.geometry, &self.texture(), shift));
        }
        self.placement = placement;
        self.clear_cache();
        self
    }

    /// The same part turned by `rotation_deg` instead of the drawn rotation
    /// (the drawn shift kept): `scan --rotation`, golden parts laid across
    /// the placement tolerance.
    pub fn with_rotation(self, rotation_deg: f64) -> Self {
        let drawn = self.placement;
        self.with_placement(Placement {
            rotation_deg,
            ..drawn
        })
    }

    /// The same part made of a differently seeded material texture (another
    /// batch or product); the default is [`material_seed_for`] the profile name.
    pub fn with_material_seed(mut self, material_seed: u64) -> Self {
        self.material_seed = material_seed;
        self.grid = Arc::new(build_grid(
            &self.geometry,
            &self.texture(),
            self.grid_shift_px,
        ));
        self.clear_cache();
        self
    }

    fn texture(&self) -> Texture {
        Texture {
            material: self.material,
            material_seed: self.material_seed,
            part_seed: self.seed,
            variation: self.part_variation,
            mono: self.mono,
        }
    }

    /// `sim.part_variation` this part was made with.
    pub fn part_variation(&self) -> f64 {
        self.part_variation
    }

    fn clear_cache(&mut self) {
        for slot in &mut self.cache {
            *slot.get_mut().unwrap_or_else(|p| p.into_inner()) = None;
        }
    }

    pub fn placement(&self) -> Placement {
        self.placement
    }

    pub fn material(&self) -> Material {
        self.material
    }

    pub fn material_seed(&self) -> u64 {
        self.material_seed
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The defects on this part, with every position and direction resolved.
    pub fn defects(&self) -> &[DefectSpec] {
        &self.defects
    }

    /// Frame index of LED `led` at turntable step `rotary`.
    pub fn frame_index(&self, led: usize, rotary: usize) -> Option<usize> {
        (led < self.leds.len() && rotary < self.rotary_rad.len())
            .then(|| rotary * self.leds.len() + led)
    }

    /// (led, rotary) of frame `index`.
    pub fn situation_of(&self, index: usize) -> Option<(usize, usize)> {
        self.situations.get(index).copied()
    }

    /// The intensity factor of frame `index`'s LED firing (unknown to the tool).
    pub fn led_drift(&self, index: usize) -> Option<f64> {
        self.drift.get(index).copied()
    }

    fn xf(&self) -> Xf {
        let (s, c) = self.placement.rotation_deg.to_radians().sin_cos();
        let g = &self.geometry;
        Xf {
            c: g.rotation_center_px,
            roi: [f64::from(g.roi_px[0]), f64::from(g.roi_px[1])],
            d: [self.placement.dx_px, self.placement.dy_px],
            cos_psi: c,
            sin_psi: s,
        }
    }

    /// Where part pixel `part` lies in this part's ABTF (back-rotated, cropped).
    pub fn abtf_from_part(&self, part: [f64; 2]) -> [f64; 2] {
        let xf = self.xf();
        let q0 = xf.rot0_from_part(part);
        [q0[0] - xf.roi[0], q0[1] - xf.roi[1]]
    }

    /// Where the camera sees part pixel `part` at turntable step `rotary`.
    pub fn camera_from_part(&self, part: [f64; 2], rotary: usize) -> Option<[f64; 2]> {
        let &(cr, sr) = self.rotary_cs.get(rotary)?;
        let xf = self.xf();
        let q0 = xf.rot0_from_part(part);
        let v = m_rot(cr, sr, [q0[0] - xf.c[0], q0[1] - xf.c[1]]);
        Some([xf.c[0] + v[0], xf.c[1] + v[1]])
    }

    /// The ground truth in this part's ABTF frame (ROI size): 255 where a
    /// defect is. Scratch: pixels within half a pixel of the groove; dent:
    /// where it is at least 10 % of its depth; stain and coating: where
    /// their weight is at least one half.
    pub fn truth_mask(&self) -> image::GrayImage {
        let [rx, ry, rw, rh] = self.geometry.roi_px;
        let xf = self.xf();
        image::GrayImage::from_fn(rw, rh, |u, v| {
            let q0 = [f64::from(rx + u), f64::from(ry + v)];
            let a = xf.part_from_rot0(q0);
            let hit = self.shapes.iter().any(|s| s.covers(a[0], a[1]));
            image::Luma([if hit { 255 } else { 0 }])
        })
    }

    /// The surface at part pixel `a`, its frame turned by (cos β, sin β)
    /// into the camera frame (β = R + ψ).
    fn surfel_at(&self, a: [f64; 2], cb: f64, sb: f64) -> Surfel {
        let t = self.grid.sample(a[0], a[1]);
        let mut e = Effect::NONE;
        for s in &self.shapes {
            s.apply(a[0], a[1], &mut e);
        }
        let gx = f64::from(t[texel::GX]) + e.grad[0];
        let gy = f64::from(t[texel::GY]) + e.grad[1];
        // Normal of the height field h: (−∂h/∂x, −∂h/∂y, 1), y up, turned by β.
        let (nx, ny) = (-gx, -gy);
        let n = Vec3::new((nx * cb - ny * sb) as f32, (nx * sb + ny * cb) as f32, 1.0).normalize();
        // Tangent axis from the doubled angle (cos 2τ, sin 2τ).
        let (c2, s2) = (f64::from(t[texel::C2]), f64::from(t[texel::S2]));
        let len = (c2 * c2 + s2 * s2).sqrt();
        let (tx, ty) = if len < 1e-6 {
            (1.0, 0.0)
        } else {
            let c2 = c2 / len;
            let sign = if s2 < 0.0 { -1.0 } else { 1.0 };
            (
                (0.5 * (1.0 + c2)).max(0.0).sqrt(),
                sign * (0.5 * (1.0 - c2)).max(0.0).sqrt(),
            )
        };
        let t0 = Vec3::new((tx * cb - ty * sb) as f32, (tx * sb + ty * cb) as f32, 0.0);
        let mut albedo = [0.0f32; 3];
        for (k, a) in albedo.iter_mut().enumerate() {
            *a = (f64::from(t[texel::ALBEDO + k]) * e.albedo_mul[k]) as f32;
        }
        let am = e.alpha_mul as f32;
        Surfel::new(
            n,
            t0,
            albedo,
            t[texel::ALPHA_T] * am,
            t[texel::ALPHA_B] * am,
            (f64::from(t[texel::F0]) * e.f0_mul) as f32,
        )
    }

    fn needs_supersampling(&self, a: [f64; 2]) -> bool {
        self.shapes
            .iter()
            .any(|s| s.needs_supersampling(a[0], a[1]))
    }

    /// Offsets of the supersamples inside a pixel (pixel units).
    fn ss_offsets() -> [[f64; 2]; SS] {
        let mut o = [[0.0; 2]; SS];
        for (k, v) in o.iter_mut().enumerate() {
            let i = (k % SS_SIDE) as f64;
            let j = (k / SS_SIDE) as f64;
            *v = [
                (i + 0.5) / SS_SIDE as f64 - 0.5,
                (j + 0.5) / SS_SIDE as f64 - 0.5,
            ];
        }
        o
    }

    /// Shading frames for every camera pixel at turntable step `r`.
    fn build_rotary_map(&self, r: usize) -> RotaryMap {
        let [w, h] = self.geometry.camera_px;
        let (cr, sr) = self.rotary_cs[r];
        let xf = self.xf();
        let beta = self.rotary_rad[r] + self.placement.rotation_deg.to_radians();
        let (sb, cb) = beta.sin_cos();
        let offsets = Self::ss_offsets();
        let part_of = |p: [f64; 2]| {
            let v = m_rot_t(cr, sr, [p[0] - xf.c[0], p[1] - xf.c[1]]);
            xf.part_from_rot0([xf.c[0] + v[0], xf.c[1] + v[1]])
        };
        let mut surfels = SurfelRows::with_capacity(w as usize * h as usize);
        let mut complex = Vec::new();
        let mut sub = Vec::new();
        for y in 0..h {
            for x in 0..w {
                let p = [f64::from(x), f64::from(y)];
                let a = part_of(p);
                surfels.push(&self.surfel_at(a, cb, sb));
                if !self.shapes.is_empty() && self.needs_supersampling(a) {
                    let pix = y as usize * w as usize + x as usize;
                    complex.push((pix, sub.len()));
                    for o in &offsets {
                        let ak = part_of([p[0] + o[0], p[1] + o[1]]);
                        sub.push(self.surfel_at(ak, cb, sb));
                    }
                }
            }
        }
        RotaryMap {
            surfels,
            complex,
            sub,
        }
    }

    /// The map of step `r`, built on first use; it is dropped from the cache
    /// after it has served one frame per LED (a later request rebuilds it,
    /// identically).
    fn rotary_map(&self, r: usize) -> Arc<RotaryMap> {
        // A poisoned slot only means another load panicked; its content is
        // either a complete map or None.
        let mut slot = self.cache[r].lock().unwrap_or_else(|p| p.into_inner());
        let entry = slot.get_or_insert_with(|| (Arc::new(self.build_rotary_map(r)), 0));
        entry.1 += 1;
        let map = Arc::clone(&entry.0);
        if entry.1 >= self.leds.len() {
            *slot = None;
        }
        map
    }

    /// Light direction and irradiance at camera pixel p from LED `led`
    /// with irradiance scale `e_r2` (irradiance · r² · drift).
    #[inline]
    fn light_at(&self, led: &Led, p: [f64; 2], e_r2: f32) -> (Vec3, f32) {
        let c = self.geometry.rotation_center_px;
        let s = self.geometry.mm_per_px;
        let pos = Vec3::new(((p[0] - c[0]) * s) as f32, (-(p[1] - c[1]) * s) as f32, 0.0);
        // The same expression as the row loop of `SurfelRows::shade_row`.
        let lv = led.pos - pos;
        let inv_d = 1.0 / lv.length_squared().sqrt();
        (lv * inv_d, e_r2 * inv_d * inv_d)
    }

    /// Write the reading of one surfel (or the mean of its supersamples)
    /// into `out` (one value per channel).
    #[inline]
    fn reading(&self, s: &Surfel, l: Vec3, e: f32, out: &mut [f32]) {
        let (kd, ks) = s.shade(l, e);
        for (o, a) in out.iter_mut().zip(s.albedo) {
            *o = a * kd + ks;
        }
    }

    fn reading_mean(&self, subs: &[Surfel], l: Vec3, e: f32, out: &mut [f32]) {
        let mut acc = [0.0f32; 3];
        for s in subs {
            let (kd, ks) = s.shade(l, e);
            for (k, a) in acc.iter_mut().enumerate().take(out.len()) {
                *a += s.albedo[k] * kd + ks;
            }
        }
        let inv = 1.0 / subs.len() as f32;
        for (o, a) in out.iter_mut().zip(acc) {
            *o = a * inv;
        }
    }

    /// The noise-free, drift-free reading divided by the exposure (what the
    /// builder stores: reading / exposure_s) of situation (led index,
    /// rotary index), rendered directly in this part's ABTF frame: every
    /// ABTF pixel evaluates the part at its exact part point, lit as the
    /// camera pixel that sees that point at this turntable angle. Readings
    /// saturate at 1 as the camera's do. Panics if an index is out of range.
    pub fn render_ideal_plane(&self, situation: (usize, usize)) -> ImageF32 {
        let (il, ir) = situation;
        let led = self.leds[il];
        let (cr, sr) = self.rotary_cs[ir];
        let xf = self.xf();
        let beta = self.rotary_rad[ir] + self.placement.rotation_deg.to_radians();
        let (sb, cb) = beta.sin_cos();
        let [rx, ry, rw, rh] = self.geometry.roi_px;
        let ch = self.geometry.channels as usize;
        let offsets = Self::ss_offsets();
        let e_r2 = self.e_r2 as f32;
        let inv_exp = (1.0 / self.exposure_s) as f32;
        let mut img = ImageF32::new(rw, rh, self.geometry.channels);
        img.data
            .par_chunks_mut(rw as usize * ch)
            .enumerate()
            .for_each(|(v, row)| {
                let mut subs = Vec::with_capacity(SS);
                for (u, out) in row.chunks_mut(ch).enumerate() {
                    let q0 = [f64::from(rx) + u as f64, f64::from(ry) + v as f64];
                    let vc = m_rot(cr, sr, [q0[0] - xf.c[0], q0[1] - xf.c[1]]);
                    let p = [xf.c[0] + vc[0], xf.c[1] + vc[1]];
                    let (l, e) = self.light_at(&led, p, e_r2);
                    let a = xf.part_from_rot0(q0);
                    if !self.shapes.is_empty() && self.needs_supersampling(a) {
                        subs.clear();
                        subs.extend(offsets.iter().map(|o| {
                            let ak = xf.part_from_rot0([q0[0] + o[0], q0[1] + o[1]]);
                            self.surfel_at(ak, cb, sb)
                        }));
                        self.reading_mean(&subs, l, e, out);
                    } else {
                        self.reading(&self.surfel_at(a, cb, sb), l, e, out);
                    }
                    for o in out.iter_mut() {
                        *o = o.min(1.0) * inv_exp;
                    }
                }
            });
        img
    }

    /// Render frame (led, rotary) as the camera records it.
    fn render_frame(&self, index: usize, il: usize, ir: usize) -> ImageF32 {
        let map = self.rotary_map(ir);
        let mut img = self.shade_frame(&map, index, il);
        self.record(&mut img, index);
        img
    }

    /// The ideal readings (drift included) of frame `index` lit by LED `il`.
    fn shade_frame(&self, map: &RotaryMap, index: usize, il: usize) -> ImageF32 {
        let led = self.leds[il];
        let [w, h] = self.geometry.camera_px;
        let ch = self.geometry.channels as usize;
        let e_r2 = (self.e_r2 * self.drift[index]) as f32;
        let mut img = ImageF32::new(w, h, self.geometry.channels);
        let c = self.geometry.rotation_center_px;
        let s = self.geometry.mm_per_px;
        let w = w as usize;
        let xs: Vec<f32> = (0..w).map(|x| ((x as f64 - c[0]) * s) as f32).collect();
        let mut kd = vec![0.0f32; w];
        let mut ks = vec![0.0f32; w];
        for (y, row) in img.data.chunks_exact_mut(w * ch).enumerate() {
            let y_mm = (-(y as f64 - c[1]) * s) as f32;
            map.surfels
                .shade_row(y * w, &xs, y_mm, led.pos, e_r2, &mut kd, &mut ks);
            if ch == 1 {
                let albedo = &map.surfels.albedo[0][y * w..(y + 1) * w];
                for (((o, a), d), s) in row.iter_mut().zip(albedo).zip(&kd).zip(&ks) {
                    *o = a * d + s;
                }
            } else {
                for (k, albedo) in map.surfels.albedo.iter().enumerate().take(ch) {
                    let albedo = &albedo[y * w..(y + 1) * w];
                    for (i, (a, (d, s))) in albedo.iter().zip(kd.iter().zip(&ks)).enumerate() {
                        row[i * ch + k] = a * d + s;
                    }
                }
            }
        }
        for &(pix, start) in &map.complex {
            let p = [(pix % w) as f64, (pix / w) as f64];
            let (l, e) = self.light_at(&led, p, e_r2);
            let out = &mut img.data[pix * ch..(pix + 1) * ch];
            self.reading_mean(&map.sub[start..start + SS], l, e, out);
        }
        img
    }

    /// What the sensor records of the ideal readings of frame `index`.
    fn record(&self, img: &mut ImageF32, index: usize) {
        let ch = img.channels as usize;
        let w = img.width as usize;
        // One stream per (seed, frame, row).
        let noise_seed = mix64(self.seed ^ TAG_NOISE);
        for (y, row) in img.data.chunks_mut(w * ch).enumerate() {
            let mut rng =
                Xoshiro256PlusPlus::seed_from_u64(hash3(noise_seed, index as u64, y as u64));
            for v in row {
                *v = self.sensor.record(*v, &mut rng);
            }
        }
    }
}

/// The placement shift the material lattice is built for: beyond a camera
/// side the part is out of view anyway, which bounds the lattice's size.
fn grid_shift(g: &CaptureGeometry, shift_px: f64) -> f64 {
    let side = f64::from(g.camera_px[0].max(g.camera_px[1]));
    if shift_px.is_finite() {
        shift_px.clamp(0.0, side)
    } else {
        side
    }
}

/// What the material lattice of a part is made of.
#[derive(Debug, Clone, Copy)]
struct Texture {
    material: Material,
    /// The product's design.
    material_seed: u64,
    /// The part's own micro-texture, as much as `variation` says.
    part_seed: u64,
    variation: f64,
    mono: bool,
}

/// The material lattice covering every part point the camera can see at
/// any turntable angle with a placement shift up to `shift_px` (and the
/// interpolation and supersampling neighbourhoods).
fn build_grid(g: &CaptureGeometry, texture: &Texture, shift_px: f64) -> MaterialGrid {
    let c = g.rotation_center_px;
    let [w, h] = g.camera_px.map(f64::from);
    let corner = [
        [0.0, 0.0],
        [w - 1.0, 0.0],
        [0.0, h - 1.0],
        [w - 1.0, h - 1.0],
    ]
    .iter()
    .map(|p| (p[0] - c[0]).hypot(p[1] - c[1]))
    .fold(0.0, f64::max);
    let ext = corner + shift_px * std::f64::consts::SQRT_2 + 3.0;
    // The part point at the rotation centre, for a perfect placement.
    let pc = [c[0] - f64::from(g.roi_px[0]), c[1] - f64::from(g.roi_px[1])];
    let origin = [(pc[0] - ext).floor() as i64, (pc[1] - ext).floor() as i64];
    let size = (2.0 * ext).ceil() as usize + 3;
    let ctx = MaterialCtx {
        seed: texture.material_seed,
        part_seed: texture.part_seed,
        variation: texture.variation,
        px_per_mm: 1.0 / g.mm_per_px,
        centre: [
            0.5 * (f64::from(g.roi_px[2]) - 1.0),
            0.5 * (f64::from(g.roi_px[3]) - 1.0),
        ],
    };
    MaterialGrid::build(texture.material, &ctx, origin, size, size, texture.mono)
}

impl FrameSource for SimRig {
    fn geometry(&self) -> &CaptureGeometry {
        &self.geometry
    }

    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        let (il, ir) = self.situation_of(index).ok_or_else(|| {
            RigError::Other(format!(
                "sim: frame {index} out of range ({} frames)",
                self.frames.len()
            ))
        })?;
        Ok(self.render_frame(index, il, ir))
    }

    fn describe(&self) -> String {
        "sim".to_string()
    }

    fn sensor(&self) -> Option<crate::rig::DeclaredSensor> {
        Some(crate::rig::DeclaredSensor {
            bit_depth: Some((self.sensor.levels + 1.0).log2().round() as u32),
            black_level: None,
            white_level: None,
            full_well_e: Some(self.sensor.full_well_e),
            read_noise_e: Some(self.sensor.read_noise_e),
        })
    }
}

#[cfg(test)]
mod tests;
