//! Rigs the tool was not tuned to: the virtual rig under other sensors,
//! exposures and geometries, written as capture folders (`eval --unseen-rig`).
//!
//! Why capture folders: a line's rig reaches the tool only through one, so
//! a benchmark of "a rig the tool has never seen" must too. The virtual rig
//! renders each frame noise-free (far below its own saturation), and
//! [`write_capture`] records it as that variant's camera would: electrons
//! with Poisson-Gaussian noise, a per-channel gain, a black level, the
//! sensor's bit depth, clipping at 0 and at full scale, stored as 8- or
//! 16-bit PNG. The exposure may differ per LED ring (auto-exposure), and is
//! then written in `capture.csv`'s `exposure_s` column.
//!
//! Every variant differs from every shipped profile (`profiles/*.toml`: all
//! 12-bit, 15 000 e⁻ full well, 5 e⁻ read noise, mono, 0.01 s, a 200 mm arc,
//! θ in steps of 4.5° or 9°) in its sensor *and* its geometry; the table is
//! in `docs/eval.md` ("Unseen rigs"). The values are what rigs of this kind
//! have, not what suits the inspection: nothing here was tuned to its
//! results.

use crate::image_buf::ImageF32;
use crate::profile::{Profile, Roi};
use crate::rig::folder::{CaptureToml, Transfer, capture_table};
use crate::rig::sim::SimRig;
use crate::rig::{FrameInfo, FrameLight, FrameSource, RigError};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use std::path::Path;

/// The virtual rig renders at this fraction of the variant's brightness,
/// so that its own clamp at full scale (1.0) lies 256× above the variant's
/// full well: clipping is the variant sensor's, not the renderer's.
const HEADROOM: f64 = 256.0;

/// How the exposure is set.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Exposure {
    /// One exposure for every frame; `column`: written in `capture.csv`
    /// (else the folder has no `exposure_s` column).
    Fixed { seconds: f64, column: bool },
    /// Auto-exposure per LED ring: from `first_s` at the first θ to
    /// `last_s` at the last, linear in the ring index; always written.
    PerRing { first_s: f64, last_s: f64 },
}

/// How a sensor's codes are stored in the image files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// 8-bit PNG, sRGB-encoded (the camera's own tone curve; the reader's
    /// default for 8-bit images). The black level is 0.
    Srgb8,
    /// 16-bit PNG, the code in the most significant bits (code << (16 − bits)).
    Png16Msb,
    /// 16-bit PNG, the code in the least significant bits (0 … 2^bits − 1).
    Png16Lsb,
}

/// A camera sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorVariant {
    /// ADC bits, 8..=16.
    pub bit_depth: u32,
    pub storage: Storage,
    pub full_well_e: f64,
    pub read_noise_e: f64,
    /// Black level in sensor codes (0 … 2^bits − 1).
    pub black_level: f64,
    /// Per-channel gain (R, G, B; mono uses the first): the relative
    /// sensitivity of the colour channels, unknown to the tool.
    pub channel_gain: [f64; 3],
    /// `capture.toml` declares `bit_depth`, `black_level`, `white_level`,
    /// `full_well_e`, `read_noise_e`.
    pub declared: bool,
}

impl SensorVariant {
    /// The largest sensor code.
    fn max_code(&self) -> f64 {
        ((1u64 << self.bit_depth) - 1) as f64
    }

    /// Factor from sensor codes to file codes.
    fn file_scale(&self) -> f64 {
        match self.storage {
            Storage::Srgb8 | Storage::Png16Lsb => 1.0,
            Storage::Png16Msb => (1u64 << (16 - self.bit_depth)) as f64,
        }
    }

    /// Black and white level in the files' code values.
    pub fn file_levels(&self) -> (f64, f64) {
        let s = self.file_scale();
        (self.black_level * s, self.max_code() * s)
    }

    /// The file code of `electrons` (noise already drawn): black level plus
    /// electrons at (max code − black) / full well, rounded, clipped to
    /// [0, max code]; for `Srgb8` the linear fraction of full well,
    /// sRGB-encoded and quantized to 8 bits.
    fn code(&self, electrons: f64) -> u16 {
        match self.storage {
            Storage::Srgb8 => {
                let l = (electrons / self.full_well_e).clamp(0.0, 1.0);
                (linear_to_srgb(l) * 255.0).round() as u16
            }
            Storage::Png16Msb | Storage::Png16Lsb => {
                let max = self.max_code();
                let gain = (max - self.black_level) / self.full_well_e;
                let dn = (self.black_level + electrons * gain)
                    .round()
                    .clamp(0.0, max);
                (dn * self.file_scale()) as u16
            }
        }
    }
}

/// The sRGB OETF (IEC 61966-2-1), linear [0, 1] to encoded [0, 1].
fn linear_to_srgb(l: f64) -> f64 {
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

/// One rig the tool was not tuned to.
#[derive(Debug, Clone, PartialEq)]
pub struct RigVariant {
    pub name: &'static str,
    /// One line for the report.
    pub summary: &'static str,
    pub sensor: SensorVariant,
    /// 1 (mono) or 3 (RGB).
    pub channels: u32,
    pub led_theta_deg: Vec<f64>,
    pub rotary_deg: Vec<f64>,
    pub arc_radius_mm: f64,
    pub camera_px: [u32; 2],
    pub rotation_center_px: [f64; 2],
    /// Side of the square ROI, centred on the rotation centre.
    pub roi_side_px: u32,
    pub mm_per_px: f64,
    pub exposure: Exposure,
    /// A white diffuse surface at normal incidence reaches this fraction of
    /// the full well at the first ring's exposure (before the channel gain).
    pub white_fraction: f64,
    pub placement_shift_px: f64,
    pub placement_rotation_deg: f64,
    pub led_drift: f64,
}

fn steps(first: f64, step: f64, count: usize) -> Vec<f64> {
    (0..count).map(|i| first + step * i as f64).collect()
}

/// The variants of `eval --unseen-rig`, in report order.
pub fn variants() -> Vec<RigVariant> {
    vec![
        RigVariant {
            name: "arc150-rgb16",
            summary: "8 rings θ 5-75° × 12 steps of 30°, 184² RGB, 16-bit PNG with black level, \
                      12 000 e⁻ / 4 e⁻, auto-exposure 0.20-0.25 s, 150 mm arc; declares its sensor",
            sensor: SensorVariant {
                bit_depth: 16,
                storage: Storage::Png16Msb,
                full_well_e: 12000.0,
                read_noise_e: 4.0,
                black_level: 2048.0,
                channel_gain: [1.0, 0.93, 1.12],
                declared: true,
            },
            channels: 3,
            led_theta_deg: steps(5.0, 10.0, 8),
            rotary_deg: steps(0.0, 30.0, 12),
            arc_radius_mm: 150.0,
            camera_px: [184, 184],
            rotation_center_px: [92.0, 91.0],
            roi_side_px: 112,
            mm_per_px: 0.12,
            exposure: Exposure::PerRing {
                first_s: 0.20,
                last_s: 0.25,
            },
            white_fraction: 0.45,
            placement_shift_px: 5.0,
            placement_rotation_deg: 2.5,
            led_drift: 0.02,
        },
        RigVariant {
            name: "nearfield-srgb8",
            summary: "6 rings θ 8-68° × 10 steps of 36°, 144² mono, 8-bit sRGB PNG, \
                      6 000 e⁻ / 9 e⁻, fixed 0.03 s (no exposure column), 90 mm arc; declares nothing",
            sensor: SensorVariant {
                bit_depth: 8,
                storage: Storage::Srgb8,
                full_well_e: 6000.0,
                read_noise_e: 9.0,
                black_level: 0.0,
                channel_gain: [1.0; 3],
                declared: false,
            },
            channels: 1,
            led_theta_deg: steps(8.0, 12.0, 6),
            rotary_deg: steps(0.0, 36.0, 10),
            arc_radius_mm: 90.0,
            camera_px: [144, 144],
            rotation_center_px: [71.5, 72.5],
            roi_side_px: 88,
            mm_per_px: 0.125,
            exposure: Exposure::Fixed {
                seconds: 0.03,
                column: false,
            },
            white_fraction: 0.5,
            placement_shift_px: 4.0,
            placement_rotation_deg: 2.0,
            led_drift: 0.03,
        },
        RigVariant {
            name: "grid12x16-mono12",
            summary: "12 rings θ 4-81° × 16 steps of 22.5°, 160² mono, 12-bit in the low bits \
                      of a 16-bit PNG with black level 64, 25 000 e⁻ / 3 e⁻, auto-exposure \
                      4-12 ms, 260 mm arc; declares its sensor",
            sensor: SensorVariant {
                bit_depth: 12,
                storage: Storage::Png16Lsb,
                full_well_e: 25000.0,
                read_noise_e: 3.0,
                black_level: 64.0,
                channel_gain: [1.0; 3],
                declared: true,
            },
            channels: 1,
            led_theta_deg: steps(4.0, 7.0, 12),
            rotary_deg: steps(0.0, 22.5, 16),
            arc_radius_mm: 260.0,
            camera_px: [160, 160],
            rotation_center_px: [80.3, 79.6],
            roi_side_px: 96,
            mm_per_px: 0.09,
            exposure: Exposure::PerRing {
                first_s: 0.004,
                last_s: 0.012,
            },
            white_fraction: 0.35,
            placement_shift_px: 3.0,
            placement_rotation_deg: 1.5,
            led_drift: 0.015,
        },
        RigVariant {
            name: "nonuniform-rgb10",
            summary: "9 rings at non-uniform θ 3-82° × 8 steps of 45° from 10°, 176² RGB, \
                      10-bit in the high bits of a 16-bit PNG with an undeclared black level 32, \
                      9 000 e⁻ / 6 e⁻, fixed 0.05 s, 120 mm arc; declares nothing",
            sensor: SensorVariant {
                bit_depth: 10,
                storage: Storage::Png16Msb,
                full_well_e: 9000.0,
                read_noise_e: 6.0,
                black_level: 32.0,
                channel_gain: [1.08, 1.0, 0.9],
                declared: false,
            },
            channels: 3,
            led_theta_deg: vec![3.0, 9.0, 17.0, 27.0, 39.0, 52.0, 64.0, 74.0, 82.0],
            rotary_deg: steps(10.0, 45.0, 8),
            arc_radius_mm: 120.0,
            camera_px: [176, 176],
            rotation_center_px: [87.5, 88.5],
            roi_side_px: 112,
            mm_per_px: 0.11,
            exposure: Exposure::Fixed {
                seconds: 0.05,
                column: true,
            },
            white_fraction: 0.4,
            placement_shift_px: 5.0,
            placement_rotation_deg: 3.0,
            led_drift: 0.03,
        },
    ]
}

/// The variant called `name`.
pub fn variant(name: &str) -> Option<RigVariant> {
    variants().into_iter().find(|v| v.name == name)
}

impl RigVariant {
    /// The ROI: the square of `roi_side_px` centred on the rotation centre.
    pub fn roi(&self) -> Roi {
        let s = self.roi_side_px;
        let half = 0.5 * (f64::from(s) - 1.0);
        let x = (self.rotation_center_px[0] - half).round().max(0.0) as u32;
        let y = (self.rotation_center_px[1] - half).round().max(0.0) as u32;
        Roi {
            x,
            y,
            width: s,
            height: s,
        }
    }

    /// The exposure of LED ring `ring`.
    pub fn exposure_s(&self, ring: usize) -> f64 {
        match self.exposure {
            Exposure::Fixed { seconds, .. } => seconds,
            Exposure::PerRing { first_s, last_s } => {
                let n = self.led_theta_deg.len();
                if n < 2 {
                    first_s
                } else {
                    first_s + (last_s - first_s) * ring as f64 / (n - 1) as f64
                }
            }
        }
    }

    fn writes_exposure(&self) -> bool {
        !matches!(self.exposure, Exposure::Fixed { column: false, .. })
    }

    /// The virtual rig's profile for this variant made of `material`: its
    /// geometry and nuisances, the virtual sensor off (the variant's sensor
    /// is applied by [`write_capture`]), the brightness scaled down by
    /// [`HEADROOM`] at an exposure of 1 s. The name fixes the design of the
    /// material (one product per variant and material).
    pub fn sim_profile(&self, material: &str) -> Result<Profile, RigError> {
        let mut p = Profile::builtin("default")
            .ok_or_else(|| RigError::Other("the shipped profile `default` is missing".into()))?;
        p.name = format!("unseen-{}", self.name);
        p.description = self.summary.to_string();
        p.source = None;
        p.rig.led_theta_deg = self.led_theta_deg.clone();
        p.rig.rotary_deg = self.rotary_deg.clone();
        p.rig.arc_radius_mm = self.arc_radius_mm;
        p.rig.arc_azimuth_deg = 0.0;
        p.rig.camera_px = self.camera_px;
        p.rig.rotation_center_px = self.rotation_center_px;
        p.rig.mm_per_px = self.mm_per_px;
        p.rig.roi = self.roi();
        p.acquisition.channels = self.channels;
        p.acquisition.exposure_s = 1.0;
        p.acquisition.bit_depth = self.sensor.bit_depth;
        p.acquisition.full_well_e = self.sensor.full_well_e;
        p.acquisition.read_noise_e = self.sensor.read_noise_e;
        p.sim.material = material.to_string();
        p.sim.noise = false;
        p.sim.irradiance = self.white_fraction / HEADROOM;
        p.sim.placement_shift_px = self.placement_shift_px;
        p.sim.placement_rotation_deg = self.placement_rotation_deg;
        p.sim.led_drift = self.led_drift;
        Ok(p)
    }

    /// `capture.toml` of a part: geometry, part id, transfer and (if the
    /// variant declares it) the sensor.
    fn capture_toml(&self, rig: &SimRig) -> CaptureToml {
        let g = rig.geometry();
        let (black, white) = self.sensor.file_levels();
        let declared = self.sensor.declared;
        CaptureToml {
            rotation_center_px: Some(g.rotation_center_px),
            arc_azimuth_deg: Some(g.arc_azimuth_deg),
            roi_px: Some(g.roi_px),
            mm_per_px: Some(g.mm_per_px),
            part_id: Some(g.part_id.clone()),
            transfer: match self.sensor.storage {
                // The reader's default for 8-bit images; said only when
                // the sensor is declared.
                Storage::Srgb8 => declared.then_some(Transfer::Srgb),
                Storage::Png16Msb | Storage::Png16Lsb => declared.then_some(Transfer::Linear),
            },
            bit_depth: declared.then_some(self.sensor.bit_depth),
            black_level: declared.then_some(black),
            white_level: declared.then_some(white),
            full_well_e: declared.then_some(self.sensor.full_well_e),
            read_noise_e: declared.then_some(self.sensor.read_noise_e),
        }
    }
}

/// Stream tag of the variant sensor's noise.
const TAG_SENSOR: u64 = 0x7661_7269_616e_7473;

/// SplitMix64 finalizer.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A Poisson deviate: exact (Knuth) below 16, else its Gaussian
/// approximation (mean and variance λ), exact to well under a code step.
fn poisson<R: Rng>(lambda: f64, rng: &mut R) -> f64 {
    if lambda <= 0.0 {
        0.0
    } else if lambda < 16.0 {
        let limit = (-lambda).exp();
        let mut k = 0.0;
        let mut p: f64 = rng.random();
        while p > limit {
            k += 1.0;
            p *= rng.random::<f64>();
        }
        k
    } else {
        let z: f64 = rng.sample(StandardNormal);
        lambda + lambda.sqrt() * z
    }
}

/// Record one noise-free frame of `rig` (rendered by [`RigVariant::sim_profile`])
/// as the variant's camera at `exposure_s`: file codes, interleaved. The
/// noise of pixel row y of frame `index` is a function of (part seed,
/// frame, row) only.
fn record(
    variant: &RigVariant,
    img: &ImageF32,
    exposure_s: f64,
    seed: u64,
    index: usize,
) -> Vec<u16> {
    let s = &variant.sensor;
    let ch = img.channels as usize;
    let w = img.width as usize;
    // Sim reading × this = fraction of full well (before the channel gain).
    let first = variant.exposure_s(0);
    let scale = HEADROOM * exposure_s / first;
    let mut out = vec![0u16; img.data.len()];
    let stream = mix64(seed ^ TAG_SENSOR);
    for (y, (row, orow)) in img
        .data
        .chunks(w * ch)
        .zip(out.chunks_mut(w * ch))
        .enumerate()
    {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(mix64(
            stream ^ mix64(((index as u64) << 32) | y as u64),
        ));
        for (i, (v, o)) in row.iter().zip(orow.iter_mut()).enumerate() {
            let gain = s.channel_gain[if ch == 1 { 0 } else { i % ch }];
            let lambda = f64::from(v.max(0.0)) * scale * gain * s.full_well_e;
            // Far beyond saturation the noise cannot bring it back.
            let e = if lambda > 4.0 * s.full_well_e {
                lambda
            } else {
                let z: f64 = rng.sample(StandardNormal);
                poisson(lambda, &mut rng) + s.read_noise_e * z
            };
            *o = s.code(e);
        }
    }
    out
}

fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    ch: u32,
    codes: Vec<u16>,
    eight: bool,
) -> Result<(), RigError> {
    let err = |e: image::ImageError| RigError::Invalid {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let size = || RigError::Other(format!("{}: image buffer size mismatch", path.display()));
    match (eight, ch) {
        (true, 1) => {
            let b: Vec<u8> = codes.into_iter().map(|c| c.min(255) as u8).collect();
            image::GrayImage::from_raw(w, h, b)
                .ok_or_else(size)?
                .save(path)
                .map_err(err)
        }
        (true, _) => {
            let b: Vec<u8> = codes.into_iter().map(|c| c.min(255) as u8).collect();
            image::RgbImage::from_raw(w, h, b)
                .ok_or_else(size)?
                .save(path)
                .map_err(err)
        }
        (false, 1) => image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, codes)
            .ok_or_else(size)?
            .save(path)
            .map_err(err),
        (false, _) => image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(w, h, codes)
            .ok_or_else(size)?
            .save(path)
            .map_err(err),
    }
}

/// Scan `rig` (made with `variant.sim_profile`) into the capture folder
/// `dir` (created; must not hold a capture already): one PNG per frame as
/// the variant's camera records it, `capture.csv` in the rig form
/// (`file,theta_deg,rotary_deg[,exposure_s]`) and `capture.toml`.
pub fn write_capture(variant: &RigVariant, rig: &SimRig, dir: &Path) -> Result<(), RigError> {
    let io = |e: std::io::Error| RigError::Io {
        path: dir.to_path_buf(),
        source: e,
    };
    std::fs::create_dir_all(dir).map_err(io)?;
    let g = rig.geometry();
    let (w, h) = (g.camera_px[0], g.camera_px[1]);
    let eight = variant.sensor.storage == Storage::Srgb8;
    let n_led = variant.led_theta_deg.len();
    let seed = rig.seed();
    let frames: Vec<(String, FrameInfo)> = rig
        .frames()
        .par_iter()
        .enumerate()
        .map(|(index, f)| {
            let (led, _) = rig
                .situation_of(index)
                .ok_or_else(|| RigError::Other(format!("sim: frame {index} has no situation")))?;
            debug_assert!(led < n_led);
            let exposure = variant.exposure_s(led);
            let img = rig.load(index)?;
            let codes = record(variant, &img, exposure, seed, index);
            let name = format!("frame_{index:04}.png");
            write_png(&dir.join(&name), w, h, img.channels, codes, eight)?;
            let (theta_deg, rotary_deg) = match f.light {
                FrameLight::Rig {
                    theta_deg,
                    rotary_deg,
                } => (theta_deg, rotary_deg),
                FrameLight::Dome { .. } => {
                    return Err(RigError::Other("sim: a dome frame".into()));
                }
            };
            Ok((
                name,
                FrameInfo {
                    label: String::new(),
                    light: FrameLight::Rig {
                        theta_deg,
                        rotary_deg,
                    },
                    intensity: None,
                    exposure_s: variant.writes_exposure().then_some(exposure),
                },
            ))
        })
        .collect::<Result<_, RigError>>()?;
    let csv_path = dir.join("capture.csv");
    let rows: Vec<(&str, &FrameInfo)> = frames.iter().map(|(n, f)| (n.as_str(), f)).collect();
    let table = capture_table(&csv_path, &rows)?;
    std::fs::write(&csv_path, table).map_err(|e| RigError::Io {
        path: csv_path.clone(),
        source: e,
    })?;
    let toml_path = dir.join("capture.toml");
    let text = toml::to_string(&variant.capture_toml(rig)).map_err(|e| RigError::Invalid {
        path: toml_path.clone(),
        message: e.to_string(),
    })?;
    std::fs::write(&toml_path, text).map_err(|e| RigError::Io {
        path: toml_path,
        source: e,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::folder::FolderRig;

    /// Every variant differs from every shipped profile in its sensor and
    /// its geometry, and its ROI stays in view at every turn and placement.
    #[test]
    fn variants_differ_from_every_shipped_profile() {
        for v in variants() {
            let shipped = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/profiles"))
                .expect("profiles/")
                .map(|e| e.expect("profiles/ entry").path())
                .filter(|p| p.extension().is_some_and(|x| x == "toml"));
            for path in shipped {
                let name = path.display();
                let p = Profile::resolve(&path.to_string_lossy()).expect("shipped profile");
                let a = &p.acquisition;
                let sensor_differs = a.bit_depth != v.sensor.bit_depth
                    || a.full_well_e != v.sensor.full_well_e
                    || a.read_noise_e != v.sensor.read_noise_e
                    || a.channels != v.channels;
                let r = &p.rig;
                let geometry_differs = r.led_theta_deg != v.led_theta_deg
                    && r.rotary_deg != v.rotary_deg
                    && r.arc_radius_mm != v.arc_radius_mm
                    && r.camera_px != v.camera_px;
                assert!(sensor_differs, "{}: the sensor of {name}", v.name);
                assert!(geometry_differs, "{}: the geometry of {name}", v.name);
            }
            let roi = v.roi();
            let half_diag = 0.5 * f64::from(roi.width) * std::f64::consts::SQRT_2;
            let c = v.rotation_center_px;
            let edge = c[0]
                .min(c[1])
                .min(f64::from(v.camera_px[0]) - 1.0 - c[0])
                .min(f64::from(v.camera_px[1]) - 1.0 - c[1]);
            assert!(
                half_diag + v.placement_shift_px * std::f64::consts::SQRT_2 < edge,
                "{}: ROI {roi:?} leaves the image when turned",
                v.name
            );
            assert!(v.sim_profile("woven-textile").is_ok());
        }
        assert!(variant("nearfield-srgb8").is_some() && variant("nope").is_none());
    }

    #[test]
    fn codes_follow_the_sensor() {
        let s = SensorVariant {
            bit_depth: 12,
            storage: Storage::Png16Lsb,
            full_well_e: 10000.0,
            read_noise_e: 0.0,
            black_level: 64.0,
            channel_gain: [1.0; 3],
            declared: true,
        };
        assert_eq!(s.code(0.0), 64);
        assert_eq!(s.code(-1e6), 0, "clipped at 0");
        assert_eq!(s.code(10000.0), 4095);
        assert_eq!(s.code(1e9), 4095, "clipped at full scale");
        let msb = SensorVariant {
            storage: Storage::Png16Msb,
            ..s
        };
        assert_eq!(msb.code(10000.0), 4095 * 16);
        assert_eq!(msb.file_levels(), (64.0 * 16.0, 4095.0 * 16.0));
        let srgb = SensorVariant {
            bit_depth: 8,
            storage: Storage::Srgb8,
            black_level: 0.0,
            ..s
        };
        assert_eq!(srgb.code(10000.0), 255);
        // Linear 0.214 is sRGB 0.5 (code 127.5).
        assert!((127..=128).contains(&srgb.code(2140.0)));
    }

    /// A variant's capture folder reads back through `FolderRig`: the
    /// geometry, the declared sensor, per-ring exposures and the codes (the
    /// noise-free mean within the noise), deterministic per part seed.
    #[test]
    fn capture_folders_read_back_with_the_declared_sensor() {
        let tmp = tempfile::tempdir().unwrap();
        for mut v in [variant("grid12x16-mono12"), variant("nearfield-srgb8")]
            .into_iter()
            .flatten()
        {
            // Test size: fewer situations.
            v.led_theta_deg.truncate(3);
            v.rotary_deg.truncate(2);
            let p = v.sim_profile("coated-plastic").unwrap();
            let rig = SimRig::new(&p, &format!("{}-part", v.name), 9, Vec::new()).unwrap();
            let dir = tmp.path().join(v.name);
            write_capture(&v, &rig, &dir).unwrap();
            let f = FolderRig::open(&dir, None).unwrap();
            let g = f.geometry();
            assert_eq!(g.roi_px, rig.geometry().roi_px, "{}", v.name);
            assert_eq!(g.rotation_center_px, v.rotation_center_px);
            assert_eq!(g.mm_per_px, v.mm_per_px);
            assert_eq!(g.camera_px, v.camera_px);
            assert_eq!(f.frames().len(), 6);
            let ds = f.declared_sensor();
            if v.sensor.declared {
                assert_eq!(ds.bit_depth, Some(12));
                assert_eq!(ds.black_level, Some(64.0));
                assert_eq!(ds.white_level, Some(4095.0));
                assert_eq!(ds.full_well_e, Some(25000.0));
                assert_eq!(ds.read_noise_e, Some(3.0));
                // Auto-exposure: rings 0, 1, 2 of 12.
                for (i, fr) in f.frames().iter().enumerate() {
                    let ring = i % 3;
                    let want = v.exposure_s(ring);
                    assert_eq!(fr.exposure_s, Some(want), "frame {i}");
                }
                assert!(v.exposure_s(1) > v.exposure_s(0));
                // Codes: black + signal in the low 12 bits; the folder
                // maps them through the declared levels to readings,
                // (code − 64) / (4095 − 64): dark pixels near 0 (noise
                // around the black level may go below), full scale 1.
                let img = f.load(0).unwrap();
                let min = img.data.iter().copied().fold(f32::MAX, f32::min);
                let max = img.data.iter().copied().fold(0.0, f32::max);
                assert!(min > -0.01, "{}: min {min}", v.name);
                assert!(max > 0.05 && max <= 1.0 + 1e-6, "{}: max {max}", v.name);
            } else {
                assert_eq!(ds, Default::default(), "{}", v.name);
                assert!(f.frames().iter().all(|fr| fr.exposure_s.is_none()));
                // 8-bit sRGB: decoded to linear, within [0, 1], not empty.
                let img = f.load(0).unwrap();
                let mean =
                    img.data.iter().map(|&x| f64::from(x)).sum::<f64>() / img.data.len() as f64;
                assert!(mean > 0.01 && mean < 1.0, "{}: mean {mean}", v.name);
            }
            // The same part again: the same files, byte for byte.
            let again = tmp.path().join(format!("{}-again", v.name));
            let rig2 = SimRig::new(&p, &format!("{}-part", v.name), 9, Vec::new()).unwrap();
            write_capture(&v, &rig2, &again).unwrap();
            for name in [
                "frame_0000.png",
                "frame_0005.png",
                "capture.csv",
                "capture.toml",
            ] {
                assert_eq!(
                    std::fs::read(dir.join(name)).unwrap(),
                    std::fs::read(again.join(name)).unwrap(),
                    "{}: {name} differs between two writes",
                    v.name
                );
            }
        }
    }

    /// The recorded codes have the Poisson-Gaussian variance of the
    /// variant's sensor.
    #[test]
    fn recorded_noise_has_the_sensor_variance() {
        let mut v = variant("grid12x16-mono12").unwrap();
        v.sensor.black_level = 100.0;
        let n = 40_000usize;
        // Mean fraction of full well 0.2 at the first ring.
        let reading = (0.2 / HEADROOM) as f32;
        let img = ImageF32 {
            width: n as u32,
            height: 1,
            channels: 1,
            data: vec![reading; n],
        };
        let codes = record(&v, &img, v.exposure_s(0), 3, 0);
        let xs: Vec<f64> = codes.iter().map(|&c| f64::from(c)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        let s = &v.sensor;
        let g = (4095.0 - s.black_level) / s.full_well_e;
        let lambda = 0.2 * s.full_well_e;
        let want_mean = s.black_level + lambda * g;
        let want_var = (lambda + s.read_noise_e.powi(2)) * g * g + 1.0 / 12.0;
        assert!(
            (mean - want_mean).abs() < 0.3,
            "mean {mean} want {want_mean}"
        );
        assert!(
            (var / want_var - 1.0).abs() < 0.05,
            "var {var} want {want_var}"
        );
    }
}
