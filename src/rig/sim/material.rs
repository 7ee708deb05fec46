//! The virtual part's materials: spatially varying reflectance parameters
//! and mesostructure (a height map) over the part plane.
//!
//! Every material is a deterministic function of a part point and the
//! material seed, evaluated once per rig on a one-pixel lattice in part
//! coordinates ([`MaterialGrid`]) and bilinearly interpolated from there, so
//! the camera at any turntable angle and the ideal ABTF plane see exactly the
//! same continuous surface. Physical scales are in millimetres (converted with
//! the profile's mm/px) with a floor in pixels where a pattern would
//! otherwise fall under the camera's resolution.
//!
//! # Design and micro-texture
//!
//! Real parts of one product share their *design* (print, pigment clouds,
//! dye, the layout of features) but not their *micro-texture*: every part is
//! brushed, sprayed or woven on its own. So a material here has two seeds.
//! The material seed (per product, [`MaterialCtx::seed`]) draws the design;
//! the part seed ([`MaterialCtx::part_seed`]) draws the micro-texture,
//! scaled by `sim.part_variation` ([`MaterialCtx::variation`]; 0 makes
//! every part of a product identical down to the pixel). At variation 1:
//!
//! | material | per part |
//! |---|---|
//! | every material | albedo × (1 ± 2 %) overall and a ±2 % field over 6 mm |
//! | brushed steel | brushing direction ±0.3°, phase along the brushing ±0.5 mm, 25 % of the groove pattern (RMS) its own |
//! | coated plastic | 30 % of the orange peel and of the stipple its own, gloss ±3 % |
//! | woven textile | threads meander by ±6 % of the pitch (wavelength 3 pitches), yarn tone ±2 % per thread |
//! | embossed leather | 30 % of the fine bumps its own |
//! | turned metal | 30 % of the tool chatter and fine texture its own |
//!
//! A share w of a pattern is mixed as √(1 − w²)·design + w·part, so the
//! RMS slope of the surface does not change with the variation.
//!
//! Conventions: part points are in part pixels (x right, y **down**, like
//! the image); vector quantities (height gradient, tangent direction) are in
//! the part frame with y **up**, like the camera frame.

use super::noise::{Fbm, hash3, mix64, smoothstep, unit, worley};
use rayon::prelude::*;
use std::fmt;

/// The materials the virtual rig can simulate (`sim.material`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Material {
    /// Stainless steel brushed along +u: metallic (F0 ≈ 0.6), very little
    /// diffuse, strongly anisotropic roughness, fine streaks along the brushing.
    BrushedSteel,
    /// Textured painted plastic: coloured diffuse with pigment texture under
    /// an isotropic clear coat (F0 0.04) with orange peel.
    CoatedPlastic,
    /// Plain weave of warp (along v) and weft (along u) threads: high
    /// diffuse, anisotropic sheen along the visible thread.
    WovenTextile,
    /// Embossed leather grain: cellular plateaus with creases, medium roughness.
    EmbossedLeather,
    /// Face-turned metal: concentric grooves around the part centre, the
    /// anisotropy tangent running around it.
    TurnedMetal,
}

impl Material {
    /// The names accepted in profiles, in the order of [`Material::ALL`].
    pub const NAMES: &'static [&'static str] = &[
        "brushed-steel",
        "coated-plastic",
        "woven-textile",
        "embossed-leather",
        "turned-metal",
    ];

    pub const ALL: [Material; 5] = [
        Material::BrushedSteel,
        Material::CoatedPlastic,
        Material::WovenTextile,
        Material::EmbossedLeather,
        Material::TurnedMetal,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Material::BrushedSteel => "brushed-steel",
            Material::CoatedPlastic => "coated-plastic",
            Material::WovenTextile => "woven-textile",
            Material::EmbossedLeather => "embossed-leather",
            Material::TurnedMetal => "turned-metal",
        }
    }

    /// The material of a profile name; `None` for an unknown name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }
}

impl fmt::Display for Material {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Reflectance parameters and height at one part point (part frame, y up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MaterialSample {
    /// Height of the mesostructure in pixel units (so gradients are slopes).
    pub height_px: f64,
    /// Diffuse albedo, linear RGB.
    pub albedo: [f64; 3],
    /// GGX roughness along the tangent and along the bitangent.
    pub alpha_t: f64,
    pub alpha_b: f64,
    /// Tangent direction, radians counter-clockwise from +u (y up); only its
    /// axis matters (GGX is symmetric under t → −t).
    pub tangent_rad: f64,
    /// Fresnel reflectance at normal incidence.
    pub f0: f64,
}

/// What a material needs besides the point.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MaterialCtx {
    /// The product's seed: the design.
    pub seed: u64,
    /// The part's seed: its micro-texture.
    pub part_seed: u64,
    /// Multiplier of the micro-texture's variation (`sim.part_variation`).
    pub variation: f64,
    pub px_per_mm: f64,
    /// Part centre in part pixels (y down): the turning axis.
    pub centre: [f64; 2],
}

impl MaterialCtx {
    /// A physical length in pixels, at least `min_px`.
    fn px(&self, mm: f64, min_px: f64) -> f64 {
        (mm * self.px_per_mm).max(min_px)
    }

    fn sub(&self, k: u64) -> u64 {
        mix64(self.seed ^ k.wrapping_mul(0xA076_1D64_78BD_642F))
    }

    /// A stream of the part seed (salted, so it shares none with the
    /// design's streams nor with the rig's own part-seed streams).
    fn part_sub(&self, k: u64) -> u64 {
        mix64(self.part_seed ^ MICRO_SALT ^ k.wrapping_mul(0xE703_7ED1_A0B4_28DB))
    }

    /// A per-part value uniform in [−1, 1].
    fn part_sym(&self, k: u64) -> f64 {
        2.0 * unit(self.part_sub(k)) - 1.0
    }

    /// The share of a pattern that is the part's own: `w0` at variation 1,
    /// at most 1.
    fn own_share(&self, w0: f64) -> f64 {
        (w0 * self.variation).clamp(0.0, 1.0)
    }

    /// The design value `design` with a share `w` replaced by the part's
    /// own `part` (equal RMS for independent patterns of equal RMS).
    fn blend(w: f64, design: f64, part: f64) -> f64 {
        if w <= 0.0 {
            design
        } else {
            (1.0 - w * w).max(0.0).sqrt() * design + w * part
        }
    }

    /// The part's albedo factor at (x, y): ±2 % overall and a ±2 % field
    /// over 6 mm (at variation 1).
    fn albedo_variation(&self, x: f64, y: f64) -> f64 {
        if self.variation <= 0.0 {
            return 1.0;
        }
        let field = Fbm::iso(self.px(6.0, 40.0), 2).eval(self.part_sub(0xA1), x, y);
        // The field's RMS is about 0.3: scale it to about 2 %.
        1.0 + self.variation * (0.02 * self.part_sym(0xA0) + 0.067 * field)
    }
}

/// Salt of the micro-texture streams of the part seed.
const MICRO_SALT: u64 = 0x6d69_6372_6f74_6578;

/// Luminance of linear RGB (Rec. 709 weights): the mono sensor's albedo.
pub(crate) fn luminance(rgb: [f64; 3]) -> f64 {
    0.2126 * rgb[0] + 0.7152 * rgb[1] + 0.0722 * rgb[2]
}

impl Material {
    /// The material at part point (x, y) (part pixels, y down).
    pub(crate) fn sample(self, ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
        // y up for everything directional.
        let (px, py) = (x, -y);
        let mut s = match self {
            Material::BrushedSteel => brushed_steel(ctx, px, py),
            Material::CoatedPlastic => coated_plastic(ctx, px, py),
            Material::WovenTextile => woven_textile(ctx, px, py),
            Material::EmbossedLeather => embossed_leather(ctx, px, py),
            Material::TurnedMetal => turned_metal(ctx, x - ctx.centre[0], ctx.centre[1] - y),
        };
        let k = ctx.albedo_variation(px, py);
        s.albedo = scale3(s.albedo, k);
        s
    }
}

fn scale3(c: [f64; 3], k: f64) -> [f64; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// Brushed along +u with a slow wander of the brushing direction. The
/// brushing grooves tilt the normal across the brushing, so the roughness
/// across (αb) is several times the roughness along (αt). Per part: the
/// brushing is turned by a fraction of a degree about the part centre and
/// shifted along itself, and a share of the grooves is the part's own.
fn brushed_steel(ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
    let wander = 0.04 * Fbm::iso(ctx.px(8.0, 60.0), 2).eval(ctx.sub(1), x, y);
    let v = ctx.variation;
    let jitter = v * 0.3f64.to_radians() * ctx.part_sym(0xB0);
    let phase = v * ctx.px(0.5, 5.0) * ctx.part_sym(0xB1);
    // The part's turn is about the part centre (y up), so that it does not
    // move the pattern far from the centre.
    let (bx, by) = if jitter != 0.0 {
        let (sj, cj) = jitter.sin_cos();
        let (cx, cy) = (ctx.centre[0], -ctx.centre[1]);
        let (rx, ry) = (x - cx, y - cy);
        (cx + rx * cj - ry * sj, cy + rx * sj + ry * cj)
    } else {
        (x, y)
    };
    let (s, c) = wander.sin_cos();
    let along = bx * c + by * s + phase;
    let across = -bx * s + by * c;
    let tau = wander + jitter;
    // Streaks: noise 40× longer along the brushing than across; amplitude
    // proportional to the wavelength keeps the slope of each octave alike.
    let lam = ctx.px(0.4, 6.0);
    let streaks = Fbm {
        wavelength_px: lam,
        octaves: 4,
        gain: 0.5,
        stretch: 40.0,
    };
    let w = ctx.own_share(0.25);
    let design = streaks.eval(ctx.sub(2), along, across);
    let own = if w > 0.0 {
        streaks.eval(ctx.part_sub(0xB2), along, across)
    } else {
        0.0
    };
    let height = 0.12 * lam * MaterialCtx::blend(w, design, own);
    let blotch = Fbm::iso(ctx.px(3.0, 20.0), 3).eval(ctx.sub(3), x, y);
    let rough_var = Fbm {
        wavelength_px: ctx.px(1.0, 8.0),
        octaves: 2,
        gain: 0.5,
        stretch: 20.0,
    }
    .eval(ctx.sub(4), along, across);
    MaterialSample {
        height_px: height,
        albedo: scale3([0.050, 0.052, 0.056], 1.0 + 0.3 * blotch),
        alpha_t: 0.06 * (1.0 + 0.5 * rough_var),
        alpha_b: 0.30 * (1.0 + 0.4 * rough_var + 0.2 * blotch),
        tangent_rad: tau,
        f0: 0.60 * (1.0 + 0.05 * blotch),
    }
}

/// Textured paint: pigment texture in the albedo, orange peel and a fine
/// stipple in the height, an isotropic clear coat. Per part: a share of the
/// peel and the stipple (each part is sprayed on its own) and the gloss.
fn coated_plastic(ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
    let peel_l = ctx.px(1.6, 16.0);
    let stip_l = ctx.px(0.3, 3.0);
    let w = ctx.own_share(0.3);
    let peel = Fbm::iso(peel_l, 3).eval(ctx.sub(1), x, y);
    let stipple = Fbm::iso(stip_l, 2).eval(ctx.sub(2), x, y);
    let (peel, stipple) = if w > 0.0 {
        (
            MaterialCtx::blend(w, peel, Fbm::iso(peel_l, 3).eval(ctx.part_sub(0xC1), x, y)),
            MaterialCtx::blend(
                w,
                stipple,
                Fbm::iso(stip_l, 2).eval(ctx.part_sub(0xC2), x, y),
            ),
        )
    } else {
        (peel, stipple)
    };
    let height = 0.05 * peel_l * peel + 0.06 * stip_l * stipple;
    let cloud = Fbm::iso(ctx.px(2.5, 20.0), 3).eval(ctx.sub(3), x, y);
    let speck = Fbm::iso(ctx.px(0.25, 3.0), 2).eval(ctx.sub(4), x, y);
    let gloss = Fbm::iso(ctx.px(1.2, 10.0), 2).eval(ctx.sub(5), x, y);
    let base = [0.62, 0.26, 0.11];
    let k = 1.0 + 0.25 * cloud + 0.2 * speck;
    // Pigment variation is slightly hue-dependent (the red binder varies less).
    let albedo = [
        base[0] * k,
        base[1] * (k + 0.05 * speck),
        base[2] * (k + 0.1 * speck),
    ];
    let alpha = 0.11 * (1.0 + 0.4 * gloss) * (1.0 + 0.03 * ctx.variation * ctx.part_sym(0xC3));
    MaterialSample {
        height_px: height,
        albedo,
        alpha_t: alpha,
        alpha_b: alpha,
        tangent_rad: 0.0,
        f0: 0.04,
    }
}

/// Plain weave: warp thread i (along v) lies over weft thread j where i + j
/// is even. Each thread has a rounded cross-section and undulates over and
/// under the crossing threads; the visible thread is the higher one.
fn woven_textile(ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
    use std::f64::consts::PI;
    let p = ctx.px(0.5, 6.0);
    // Per part: the threads meander (a smooth displacement of the weave,
    // RMS about 6 % of the pitch at variation 1, over about 3 pitches).
    let (x, y) = if ctx.variation > 0.0 {
        let amp = ctx.variation * 0.2 * p;
        let meander = Fbm::iso(3.0 * p, 2);
        (
            x + amp * meander.eval(ctx.part_sub(0xD0), x, y),
            y + amp * meander.eval(ctx.part_sub(0xD1), x, y),
        )
    } else {
        (x, y)
    };
    let fi = (x / p).floor();
    let fj = (y / p).floor();
    let fx = x / p - fi - 0.5;
    let fy = y / p - fj - 0.5;
    let (i, j) = (fi as i64, fj as i64);
    let parity = |k: i64| if k.rem_euclid(2) == 0 { 1.0 } else { -1.0 };
    let a = 0.14 * p;
    // Undulation is +1 at the crossings a thread passes over.
    let warp_und = (PI * (y / p - 0.5)).cos() * parity(i);
    let weft_und = -(PI * (x / p - 0.5)).cos() * parity(j);
    let warp_prof = (PI * fx).cos();
    let weft_prof = (PI * fy).cos();
    let fibre_l = ctx.px(0.1, 3.0);
    let warp_h = a * (0.55 * warp_prof + 0.45 * warp_und);
    let weft_h = a * (0.55 * weft_prof + 0.45 * weft_und);
    let (height, tangent, prof, thread_hash) = if warp_h >= weft_h {
        let fibre = Fbm {
            wavelength_px: fibre_l,
            octaves: 2,
            gain: 0.5,
            stretch: 6.0,
        }
        .eval(ctx.sub(1), y, x);
        (
            warp_h + 0.1 * fibre_l * fibre,
            PI / 2.0,
            warp_prof,
            hash3(ctx.sub(2), i as u64, 0),
        )
    } else {
        let fibre = Fbm {
            wavelength_px: fibre_l,
            octaves: 2,
            gain: 0.5,
            stretch: 6.0,
        }
        .eval(ctx.sub(3), x, y);
        (
            weft_h + 0.1 * fibre_l * fibre,
            0.0,
            weft_prof,
            hash3(ctx.sub(4), j as u64, 1),
        )
    };
    // Yarn tone per thread: the design's, and ±2 % the part's own.
    let own_yarn = 2.0 * unit(mix64(thread_hash ^ ctx.part_sub(0xD2))) - 1.0;
    let yarn = 1.0 + 0.16 * (unit(thread_hash) - 0.5) + 0.02 * ctx.variation * own_yarn;
    let dye = Fbm::iso(ctx.px(3.0, 24.0), 2).eval(ctx.sub(5), x, y);
    // Thread edges are darker: the fibres there face away and shade each other.
    let k = yarn * (1.0 + 0.2 * dye) * (0.72 + 0.28 * prof);
    MaterialSample {
        height_px: height,
        albedo: scale3([0.50, 0.46, 0.38], k),
        alpha_t: 0.22,
        alpha_b: 0.55,
        tangent_rad: tangent,
        f0: 0.045,
    }
}

/// Leather grain: Worley cells are the plateaus, their borders (F2 ≈ F1)
/// the creases; creases are darker and rougher.
fn embossed_leather(ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
    let cell = ctx.px(0.8, 7.0);
    let (f1, f2) = worley(ctx.sub(1), x / cell, y / cell);
    let plateau = smoothstep(0.0, 0.3, f2 - f1);
    let w = ctx.own_share(0.3);
    let bumps = Fbm::iso(cell * 0.5, 2).eval(ctx.sub(2), x, y);
    let bumps = if w > 0.0 {
        MaterialCtx::blend(
            w,
            bumps,
            Fbm::iso(cell * 0.5, 2).eval(ctx.part_sub(0xE0), x, y),
        )
    } else {
        bumps
    };
    let a = 0.05 * cell;
    let height = a * (0.75 * plateau + 0.25 * (1.0 - f1).max(0.0)) + 0.02 * cell * bumps;
    let tone = Fbm::iso(ctx.px(4.0, 30.0), 3).eval(ctx.sub(3), x, y);
    let gloss = Fbm::iso(ctx.px(1.5, 12.0), 2).eval(ctx.sub(4), x, y);
    let k = (1.0 + 0.3 * tone) * (0.7 + 0.3 * plateau);
    let alpha = 0.32 * (1.0 + 0.3 * gloss) * (1.0 + 0.4 * (1.0 - plateau));
    MaterialSample {
        height_px: height,
        albedo: scale3([0.30, 0.17, 0.09], k),
        alpha_t: alpha,
        alpha_b: alpha,
        tangent_rad: 0.0,
        f0: 0.04,
    }
}

/// Face turning: (x, y) relative to the turning axis, y up. Concentric
/// grooves with tool chatter modulating their phase; the tangent runs along
/// the grooves (around the axis), the rough direction is radial.
fn turned_metal(ctx: &MaterialCtx, x: f64, y: f64) -> MaterialSample {
    use std::f64::consts::{PI, TAU};
    let rho = (x * x + y * y).sqrt();
    let tangent = y.atan2(x) + PI / 2.0;
    let pitch = ctx.px(0.3, 6.0);
    let w = ctx.own_share(0.3);
    let chatter_f = Fbm::iso(ctx.px(3.0, 24.0), 2);
    let fine_f = Fbm::iso(ctx.px(0.3, 4.0), 2);
    let mut chatter = chatter_f.eval(ctx.sub(1), x, y);
    let mut fine = fine_f.eval(ctx.sub(2), x, y);
    if w > 0.0 {
        chatter = MaterialCtx::blend(w, chatter, chatter_f.eval(ctx.part_sub(0xF0), x, y));
        fine = MaterialCtx::blend(w, fine, fine_f.eval(ctx.part_sub(0xF1), x, y));
    }
    let phase = TAU * rho / pitch + 1.5 * chatter;
    // Slope amplitude 0.06: A·2π/pitch.
    let amp = 0.06 * pitch / TAU;
    let height = amp * phase.sin() + 0.02 * pitch * fine;
    let blotch = Fbm::iso(ctx.px(3.0, 20.0), 3).eval(ctx.sub(3), x, y);
    MaterialSample {
        height_px: height,
        albedo: scale3([0.055, 0.055, 0.058], 1.0 + 0.3 * blotch),
        alpha_t: 0.07 * (1.0 + 0.3 * blotch),
        alpha_b: 0.24 * (1.0 + 0.3 * chatter),
        tangent_rad: tangent,
        f0: 0.55 * (1.0 + 0.04 * blotch),
    }
}

/// Field layout of one lattice texel.
pub(crate) mod texel {
    /// Height gradient ∂h/∂x, ∂h/∂y (part frame, y up).
    pub const GX: usize = 0;
    pub const GY: usize = 1;
    /// Diffuse albedo R, G, B (for a mono sensor all three hold the luminance).
    pub const ALBEDO: usize = 2;
    pub const ALPHA_T: usize = 5;
    pub const ALPHA_B: usize = 6;
    /// Tangent axis as the doubled angle (cos 2τ, sin 2τ), which interpolates
    /// without the t / −t ambiguity.
    pub const C2: usize = 7;
    pub const S2: usize = 8;
    pub const F0: usize = 9;
    pub const N: usize = 10;
}

pub(crate) type Texel = [f32; texel::N];

/// A material evaluated on the integer part-pixel lattice covering every
/// point any camera pixel can see; gradients by central differences.
#[derive(Debug, Clone)]
pub(crate) struct MaterialGrid {
    /// Part pixel of texel (0, 0); integral, so grids built for different
    /// extents agree where they overlap.
    origin: [i64; 2],
    width: usize,
    height: usize,
    texels: Vec<Texel>,
}

impl MaterialGrid {
    /// Evaluate `material` on the lattice [x0, x0 + width) × [y0, y0 + height).
    pub fn build(
        material: Material,
        ctx: &MaterialCtx,
        origin: [i64; 2],
        width: usize,
        height: usize,
        mono: bool,
    ) -> Self {
        // Samples with a one-texel border for the central differences.
        let sw = width + 2;
        let sh = height + 2;
        let samples: Vec<MaterialSample> = (0..sh)
            .into_par_iter()
            .flat_map_iter(|j| {
                let y = (origin[1] + j as i64 - 1) as f64;
                (0..sw).map(move |i| {
                    let x = (origin[0] + i as i64 - 1) as f64;
                    material.sample(ctx, x, y)
                })
            })
            .collect();
        let texels: Vec<Texel> = (0..height)
            .into_par_iter()
            .flat_map_iter(|j| {
                let samples = &samples;
                (0..width).map(move |i| {
                    let at = |di: isize, dj: isize| {
                        let si = (i as isize + 1 + di) as usize;
                        let sj = (j as isize + 1 + dj) as usize;
                        &samples[sj * sw + si]
                    };
                    let s = at(0, 0);
                    let gx = 0.5 * (at(1, 0).height_px - at(-1, 0).height_px);
                    // Pixel y runs down, the part frame's y up.
                    let gy = -0.5 * (at(0, 1).height_px - at(0, -1).height_px);
                    let albedo = if mono {
                        [luminance(s.albedo); 3]
                    } else {
                        s.albedo
                    };
                    let (s2, c2) = (2.0 * s.tangent_rad).sin_cos();
                    let mut t = [0.0f32; texel::N];
                    t[texel::GX] = gx as f32;
                    t[texel::GY] = gy as f32;
                    for (k, a) in albedo.iter().enumerate() {
                        t[texel::ALBEDO + k] = a.max(0.0) as f32;
                    }
                    t[texel::ALPHA_T] = s.alpha_t as f32;
                    t[texel::ALPHA_B] = s.alpha_b as f32;
                    t[texel::C2] = c2 as f32;
                    t[texel::S2] = s2 as f32;
                    t[texel::F0] = s.f0.clamp(0.0, 1.0) as f32;
                    t
                })
            })
            .collect();
        Self {
            origin,
            width,
            height,
            texels,
        }
    }

    /// Bilinear interpolation at part point (x, y); clamped at the border
    /// (which the rig builds the lattice large enough to keep out of view).
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Texel {
        let gx = (x - self.origin[0] as f64).clamp(0.0, (self.width - 1) as f64);
        let gy = (y - self.origin[1] as f64).clamp(0.0, (self.height - 1) as f64);
        let i0 = (gx.floor() as usize).min(self.width.saturating_sub(2));
        let j0 = (gy.floor() as usize).min(self.height.saturating_sub(2));
        let fx = (gx - i0 as f64) as f32;
        let fy = (gy - j0 as f64) as f32;
        let i1 = (i0 + 1).min(self.width - 1);
        let j1 = (j0 + 1).min(self.height - 1);
        let t00 = &self.texels[j0 * self.width + i0];
        let t10 = &self.texels[j0 * self.width + i1];
        let t01 = &self.texels[j1 * self.width + i0];
        let t11 = &self.texels[j1 * self.width + i1];
        let w00 = (1.0 - fx) * (1.0 - fy);
        let w10 = fx * (1.0 - fy);
        let w01 = (1.0 - fx) * fy;
        let w11 = fx * fy;
        let mut out = [0.0f32; texel::N];
        for k in 0..texel::N {
            out[k] = t00[k] * w00 + t10[k] * w10 + t01[k] * w01 + t11[k] * w11;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> MaterialCtx {
        MaterialCtx {
            seed: 42,
            part_seed: 7,
            variation: 1.0,
            px_per_mm: 20.0,
            centre: [127.5, 127.5],
        }
    }

    #[test]
    fn names_match_the_profile_list() {
        assert_eq!(Material::NAMES, crate::profile::MATERIALS);
        for (m, n) in Material::ALL.iter().zip(Material::NAMES) {
            assert_eq!(m.name(), *n);
            assert_eq!(Material::from_name(n), Some(*m));
        }
        assert_eq!(Material::from_name("chrome"), None);
    }

    /// Every material stays physically plausible everywhere and has the
    /// texture it promises (non-zero slope and albedo variation).
    #[test]
    fn materials_are_plausible_and_textured() {
        let c = ctx();
        for m in Material::ALL {
            let g = MaterialGrid::build(m, &c, [0, 0], 96, 96, false);
            let mut slope2 = 0.0;
            let (mut amin, mut amax) = (f32::MAX, f32::MIN);
            for t in &g.texels {
                assert!(
                    t.iter().all(|v| v.is_finite()),
                    "{m}: non-finite texel {t:?}"
                );
                assert!(
                    t[texel::ALPHA_T] > 0.0 && t[texel::ALPHA_B] > 0.0,
                    "{m}: {t:?}"
                );
                for k in 0..3 {
                    let a = t[texel::ALBEDO + k];
                    assert!((0.0..=1.0).contains(&a), "{m}: albedo {a}");
                }
                slope2 += (t[texel::GX].powi(2) + t[texel::GY].powi(2)) as f64;
                amin = amin.min(t[texel::ALBEDO + 1]);
                amax = amax.max(t[texel::ALBEDO + 1]);
            }
            let rms = (slope2 / g.texels.len() as f64).sqrt();
            assert!(
                (0.003..0.6).contains(&rms),
                "{m}: RMS slope {rms} out of range"
            );
            assert!(
                amax > amin * 1.05,
                "{m}: albedo hardly varies ({amin}..{amax})"
            );
        }
    }

    #[test]
    fn brushed_steel_is_anisotropic_along_u() {
        let s = Material::BrushedSteel.sample(&ctx(), 10.0, 20.0);
        assert!(
            s.alpha_t * 3.0 < s.alpha_b,
            "αt {} αb {}",
            s.alpha_t,
            s.alpha_b
        );
        assert!(s.tangent_rad.abs() < 0.2, "tangent {}", s.tangent_rad);
        assert!(s.f0 > 0.5);
    }

    #[test]
    fn turned_metal_tangent_circles_the_centre() {
        let c = ctx();
        // Straight right of the centre the tangent is vertical; straight
        // above it, horizontal.
        let right = Material::TurnedMetal.sample(&c, c.centre[0] + 50.0, c.centre[1]);
        assert!((right.tangent_rad.sin().abs() - 1.0).abs() < 1e-9);
        let above = Material::TurnedMetal.sample(&c, c.centre[0], c.centre[1] - 50.0);
        assert!(above.tangent_rad.sin().abs() < 1e-9);
    }

    #[test]
    fn grid_interpolates_between_lattice_points() {
        let g = MaterialGrid::build(Material::CoatedPlastic, &ctx(), [-5, -5], 20, 20, true);
        let a = g.sample(3.0, 4.0);
        let b = g.sample(4.0, 4.0);
        let m = g.sample(3.5, 4.0);
        for k in 0..texel::N {
            let want = 0.5 * (a[k] + b[k]);
            assert!((m[k] - want).abs() < 1e-5, "field {k}: {} vs {want}", m[k]);
        }
        // Mono: the three albedo fields hold the luminance.
        assert_eq!(a[texel::ALBEDO], a[texel::ALBEDO + 2]);
    }
}
