//! Knob: the back-rotation method of the build (nearest, bilinear,
//! Catmull-Rom bicubic) against sub-pixel feature error.
//!
//! Two errors, because a method can be right in one and wrong in the other:
//!
//! - **Feature position.** Small Gaussian spots (σ = 0.8 px, the size of a
//!   pit or a scratch cross-section) at sub-pixel positions of the part are
//!   drawn analytically into raw frames at each turntable angle of the
//!   profile, back-rotated, and located again by their intensity centroid
//!   (window radius 3 px). The reference is the same estimator on the spots
//!   drawn directly in the ABTF frame, so the centroid's own bias cancels and
//!   what remains is the resampling's displacement (px) and its loss of peak
//!   height (blur).
//! - **Plane error.** A noise-free, drift-free scan of the virtual rig (the
//!   profile's material, with a scratch and a dent for sharp detail) is
//!   back-rotated with each method and compared with
//!   [`SimRig::render_ideal_plane`], the plane rendered directly in the ABTF
//!   frame: relative RMS (RMS of the difference over the mean value) and the
//!   99th percentile of |difference| / mean, over the planes with R ≠ 0 (at
//!   R = 0 every method is the same exact crop).
//!
//! Run time: back-rotating every frame of the scan with the method, the
//! frames already in memory (rayon over planes, as the builder does);
//! median of `repeats`.

use super::parts::CachedFrames;
use super::table::{KnobTable, median};
use super::{BenchConfig, BenchError, Progress};
use crate::build::BuildPlan;
use crate::image_buf::ImageF32;
use crate::profile::Resample;
use crate::resample::{BackRotation, back_rotate};
use crate::rig::FrameSource;
use crate::rig::sim::{DefectSpec, SimRig};
use rayon::prelude::*;
use std::path::Path;
use std::time::Instant;

/// Width of the spots, pixels.
pub const SPOT_SIGMA_PX: f64 = 0.8;
/// Spacing of the spot lattice, pixels.
const SPOT_SPACING_PX: f64 = 12.0;
/// Half-width of the centroid window, pixels.
const CENTROID_RADIUS: i64 = 3;

const METHODS: [Resample; 3] = [Resample::Nearest, Resample::Bilinear, Resample::Bicubic];

/// The label of a method in the tables ("catmull-rom" for bicubic).
pub fn method_label(m: Resample) -> &'static str {
    match m {
        Resample::Nearest => "nearest",
        Resample::Bilinear => "bilinear",
        Resample::Bicubic => "catmull-rom",
    }
}

/// Spot-lattice errors of one method.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SpotErrors {
    pub spots: usize,
    pub mean_px: f64,
    pub max_px: f64,
    /// Mean relative loss of peak height (positive: lower than drawn).
    pub peak_loss: f64,
}

/// Run the knob.
pub fn run(
    cfg: &BenchConfig,
    _work: &Path,
    progress: Progress<'_>,
) -> Result<KnobTable, BenchError> {
    let mut profile = cfg.profile.clone();
    profile.sim.noise = false;
    profile.sim.led_drift = 0.0;
    if let Some(m) = cfg.materials.first() {
        profile.sim.material = m.clone();
    }
    let (w, h) = (
        f64::from(profile.rig.roi.width),
        f64::from(profile.rig.roi.height),
    );
    let specs = [
        format!(
            "scratch:x={:.1},y={:.1},length={:.1},angle=30,width=1.5",
            0.35 * w,
            0.35 * h,
            0.3 * w
        ),
        format!(
            "dent:x={:.1},y={:.1},radius={:.1}",
            0.68 * w,
            0.66 * h,
            (0.05 * w).max(3.0)
        ),
    ];
    let defects = specs
        .iter()
        .map(|s| {
            s.parse::<DefectSpec>().map_err(|e| BenchError::Other {
                what: format!("defect {s:?}"),
                message: e.to_string(),
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    let t = Instant::now();
    let rig = SimRig::new(&profile, "resample", cfg.seed, defects)?;
    let frames = CachedFrames::load(&rig)?;
    let plan = BuildPlan::new(&frames).map_err(|e| BenchError::Other {
        what: "resample knob".into(),
        message: e.to_string(),
    })?;
    progress(&format!(
        "resample: scanned {} noise-free frames in {:.1} s",
        plan.len(),
        t.elapsed().as_secs_f64()
    ));
    let rotated: Vec<usize> = (0..plan.len())
        .filter(|&k| !plan.rotations[k].is_identity())
        .collect();
    let t = Instant::now();
    let ideal: Vec<ImageF32> = rotated
        .iter()
        .map(|&k| {
            let f = plan.frame_of_plane[k];
            rig.situation_of(f)
                .map(|s| rig.render_ideal_plane(s))
                .ok_or_else(|| BenchError::Other {
                    what: "resample knob".into(),
                    message: format!("frame {f} has no (LED, rotary) situation"),
                })
        })
        .collect::<Result<_, _>>()?;
    progress(&format!(
        "resample: rendered {} ideal planes in {:.1} s",
        ideal.len(),
        t.elapsed().as_secs_f64()
    ));

    let mut table = KnobTable::new(
        "resample",
        "Build resampling: back-rotation method against sub-pixel error",
        &[
            "method",
            "back_rotation_s",
            "ms_per_plane",
            "spot_error_mean_px",
            "spot_error_max_px",
            "spot_peak_loss",
            "plane_rel_rms",
            "plane_rel_p99",
        ],
    );
    table.description = vec![
        format!(
            "Run time: back-rotating all {} frames of a {} scan ({}×{} ABTF from {}×{} frames), frames in memory, rayon over planes; median of {} runs.",
            plan.len(),
            profile.name,
            profile.rig.roi.width,
            profile.rig.roi.height,
            profile.rig.camera_px[0],
            profile.rig.camera_px[1],
            cfg.repeats
        ),
        format!(
            "Spot errors: Gaussian spots (σ = {SPOT_SIGMA_PX} px, every {SPOT_SPACING_PX} px at sub-pixel offsets) drawn analytically at every non-zero turntable angle of the profile, back-rotated and located by their centroid (window ±{CENTROID_RADIUS} px) against the same estimator on spots drawn in the ABTF frame: mean and largest displacement (px), mean loss of peak height."
        ),
        format!(
            "Plane errors: noise-free, drift-free scan ({}, a scratch and a dent) against the plane the virtual rig renders directly in the ABTF frame, over the {} planes with R ≠ 0: RMS of the difference over the mean value, and the 99th percentile of |difference| over the mean value.",
            profile.sim.material,
            rotated.len()
        ),
    ];
    let spots = SpotScene::new(&profile);
    for m in METHODS {
        let secs = time_back_rotation(&plan, frames.images(), &frames, m, cfg.repeats)?;
        let (rms, p99) = plane_errors(&plan, &frames, &rotated, &ideal, m)?;
        let se = spots.errors(m)?;
        progress(&format!(
            "resample: {}: {:.4} s, spot error {:.4} px (max {:.4}), plane RMS {:.2e}",
            method_label(m),
            secs,
            se.mean_px,
            se.max_px,
            rms
        ));
        table.push(vec![
            method_label(m).into(),
            secs.into(),
            (1e3 * secs / plan.len().max(1) as f64).into(),
            se.mean_px.into(),
            se.max_px.into(),
            se.peak_loss.into(),
            rms.into(),
            p99.into(),
        ]);
    }
    table.plot(
        "back_rotation_s",
        "spot_error_mean_px",
        "back-rotation time against spot position error",
    );
    table.plot(
        "back_rotation_s",
        "plane_rel_rms",
        "back-rotation time against plane error",
    );
    Ok(table)
}

fn resample_err(e: crate::resample::ResampleError) -> BenchError {
    BenchError::Other {
        what: "back-rotation".into(),
        message: e.to_string(),
    }
}

/// Median wall time of back-rotating every plane with `method`.
fn time_back_rotation(
    plan: &BuildPlan,
    images: &[ImageF32],
    src: &dyn FrameSource,
    method: Resample,
    repeats: usize,
) -> Result<f64, BenchError> {
    let g = src.geometry();
    let len = g.roi_px[2] as usize * g.roi_px[3] as usize * g.channels as usize;
    let mut outs: Vec<Vec<f32>> = vec![vec![0.0; len]; plan.len()];
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t = Instant::now();
        outs.par_iter_mut()
            .enumerate()
            .try_for_each(|(k, out)| {
                back_rotate(
                    &images[plan.frame_of_plane[k]],
                    &plan.rotations[k],
                    method,
                    out,
                )
            })
            .map_err(resample_err)?;
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(median(&times).unwrap_or(f64::NAN))
}

/// Pooled relative RMS and 99th percentile of |difference| / mean of the
/// rotated planes against the ideal ones.
fn plane_errors(
    plan: &BuildPlan,
    frames: &CachedFrames,
    rotated: &[usize],
    ideal: &[ImageF32],
    method: Resample,
) -> Result<(f64, f64), BenchError> {
    let g = frames.geometry();
    let ch = g.channels as usize;
    let len = g.roi_px[2] as usize * g.roi_px[3] as usize * ch;
    let per_plane: Vec<(f64, f64, usize, Vec<f32>)> = rotated
        .par_iter()
        .zip(ideal)
        .map(|(&k, ideal)| {
            let mut out = vec![0f32; len];
            back_rotate(
                &frames.images()[plan.frame_of_plane[k]],
                &plan.rotations[k],
                method,
                &mut out,
            )
            .map_err(resample_err)?;
            let gain = plan.gains[k];
            let (mut sq, mut sum) = (0f64, 0f64);
            let mut diffs = Vec::with_capacity(len);
            for (i, (&a, &b)) in out.iter().zip(&ideal.data).enumerate() {
                let a = f64::from(a) * f64::from(gain[(i % ch).min(2)]);
                let b = f64::from(b);
                sq += (a - b) * (a - b);
                sum += b;
                diffs.push((a - b).abs() as f32);
            }
            Ok((sq, sum, out.len(), diffs))
        })
        .collect::<Result<_, BenchError>>()?;
    let n: usize = per_plane.iter().map(|p| p.2).sum();
    if n == 0 {
        return Ok((f64::NAN, f64::NAN));
    }
    let sq: f64 = per_plane.iter().map(|p| p.0).sum();
    let mean = per_plane.iter().map(|p| p.1).sum::<f64>() / n as f64;
    let mut all: Vec<f32> = per_plane.into_iter().flat_map(|p| p.3).collect();
    let k = ((all.len() as f64 * 0.99) as usize).min(all.len() - 1);
    let (_, &mut p99, _) = all.select_nth_unstable_by(k, f32::total_cmp);
    let mean = mean.max(f64::MIN_POSITIVE);
    Ok(((sq / n as f64).sqrt() / mean, f64::from(p99) / mean))
}

/// The spot lattice of the feature-position error.
struct SpotScene {
    camera: [u32; 2],
    center: [f64; 2],
    roi: [u32; 4],
    rotaries: Vec<f64>,
    /// Spot centres in back-rotated (rotary 0) pixels.
    spots: Vec<[f64; 2]>,
    /// Centroid and peak of each spot drawn directly in the ABTF frame.
    reference: Vec<([f64; 2], f64)>,
}

impl SpotScene {
    fn new(profile: &crate::profile::Profile) -> Self {
        let rig = &profile.rig;
        let roi = [rig.roi.x, rig.roi.y, rig.roi.width, rig.roi.height];
        let rotaries: Vec<f64> = rig
            .rotary_deg
            .iter()
            .copied()
            .filter(|r| crate::lighting::wrap_deg(*r) != 0.0)
            .collect();
        let mut spots = Vec::new();
        let margin = 6.0;
        let (x0, y0) = (f64::from(roi[0]) + margin, f64::from(roi[1]) + margin);
        let (x1, y1) = (
            f64::from(roi[0] + roi[2]) - 1.0 - margin,
            f64::from(roi[1] + roi[3]) - 1.0 - margin,
        );
        let mut k = 0u64;
        let mut y = y0;
        while y <= y1 {
            let mut x = x0;
            while x <= x1 {
                // Deterministic sub-pixel offsets (golden-ratio sequence).
                let fx = ((k as f64) * 0.618_033_988_75).fract();
                let fy = ((k as f64) * 0.754_877_666_25).fract();
                spots.push([x + fx, y + fy]);
                k += 1;
                x += SPOT_SPACING_PX;
            }
            y += SPOT_SPACING_PX;
        }
        let (w, h) = (roi[2] as usize, roi[3] as usize);
        let mut plane = vec![0f32; w * h];
        for s in &spots {
            draw_spot(
                &mut plane,
                w,
                h,
                [s[0] - f64::from(roi[0]), s[1] - f64::from(roi[1])],
            );
        }
        let reference = spots
            .iter()
            .map(|s| {
                locate(
                    &plane,
                    w,
                    h,
                    [s[0] - f64::from(roi[0]), s[1] - f64::from(roi[1])],
                )
            })
            .collect();
        Self {
            camera: rig.camera_px,
            center: rig.rotation_center_px,
            roi,
            rotaries,
            spots,
            reference,
        }
    }

    fn errors(&self, method: Resample) -> Result<SpotErrors, BenchError> {
        let (cw, chh) = (self.camera[0] as usize, self.camera[1] as usize);
        let (w, h) = (self.roi[2] as usize, self.roi[3] as usize);
        let per_rotary: Vec<Vec<(f64, f64)>> = self
            .rotaries
            .par_iter()
            .map(|&r| {
                let rot = BackRotation {
                    center_px: self.center,
                    rotary_deg: r,
                    roi_px: self.roi,
                };
                let mut frame = vec![0f32; cw * chh];
                let (s, c) = r.to_radians().sin_cos();
                for q in &self.spots {
                    // p = c + M(R)(q − c), M(R) = [[cos, sin], [−sin, cos]].
                    let d = [q[0] - self.center[0], q[1] - self.center[1]];
                    let p = [
                        self.center[0] + c * d[0] + s * d[1],
                        self.center[1] - s * d[0] + c * d[1],
                    ];
                    draw_spot(&mut frame, cw, chh, p);
                }
                let src = ImageF32 {
                    width: self.camera[0],
                    height: self.camera[1],
                    channels: 1,
                    data: frame,
                };
                let mut out = vec![0f32; w * h];
                back_rotate(&src, &rot, method, &mut out).map_err(resample_err)?;
                Ok(self
                    .spots
                    .iter()
                    .zip(&self.reference)
                    .map(|(q, (rc, rpeak))| {
                        let at = [q[0] - f64::from(self.roi[0]), q[1] - f64::from(self.roi[1])];
                        let (c, peak) = locate(&out, w, h, at);
                        (
                            (c[0] - rc[0]).hypot(c[1] - rc[1]),
                            (rpeak - peak) / rpeak.max(f64::MIN_POSITIVE),
                        )
                    })
                    .collect())
            })
            .collect::<Result<_, BenchError>>()?;
        let all: Vec<(f64, f64)> = per_rotary.into_iter().flatten().collect();
        if all.is_empty() {
            return Ok(SpotErrors::default());
        }
        let n = all.len() as f64;
        Ok(SpotErrors {
            spots: all.len(),
            mean_px: all.iter().map(|e| e.0).sum::<f64>() / n,
            max_px: all.iter().map(|e| e.0).fold(0.0, f64::max),
            peak_loss: all.iter().map(|e| e.1).sum::<f64>() / n,
        })
    }
}

/// Add a unit-height Gaussian spot centred at `p` (pixel coordinates) to
/// `img` (`w × h`, one channel), evaluated at the pixel centres within 4σ.
fn draw_spot(img: &mut [f32], w: usize, h: usize, p: [f64; 2]) {
    let r = (4.0 * SPOT_SIGMA_PX).ceil() as i64;
    let (cx, cy) = (p[0].round() as i64, p[1].round() as i64);
    let k = -0.5 / (SPOT_SIGMA_PX * SPOT_SIGMA_PX);
    for y in (cy - r).max(0)..=(cy + r).min(h as i64 - 1) {
        for x in (cx - r).max(0)..=(cx + r).min(w as i64 - 1) {
            let (dx, dy) = (x as f64 - p[0], y as f64 - p[1]);
            img[y as usize * w + x as usize] += (k * (dx * dx + dy * dy)).exp() as f32;
        }
    }
}

/// Intensity centroid and peak of the spot near `at` (window of radius
/// [`CENTROID_RADIUS`] around the nearest pixel).
fn locate(img: &[f32], w: usize, h: usize, at: [f64; 2]) -> ([f64; 2], f64) {
    let (cx, cy) = (at[0].round() as i64, at[1].round() as i64);
    let (mut sx, mut sy, mut s, mut peak) = (0f64, 0f64, 0f64, 0f64);
    for y in (cy - CENTROID_RADIUS).max(0)..=(cy + CENTROID_RADIUS).min(h as i64 - 1) {
        for x in (cx - CENTROID_RADIUS).max(0)..=(cx + CENTROID_RADIUS).min(w as i64 - 1) {
            let v = f64::from(img[y as usize * w + x as usize]).max(0.0);
            sx += v * x as f64;
            sy += v * y as f64;
            s += v;
            peak = peak.max(v);
        }
    }
    if s > 0.0 {
        ([sx / s, sy / s], peak)
    } else {
        (at, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spots_are_located_where_they_were_drawn() {
        let (w, h) = (32, 32);
        let mut img = vec![0f32; w * h];
        draw_spot(&mut img, w, h, [10.3, 20.7]);
        let (c, peak) = locate(&img, w, h, [10.3, 20.7]);
        // The truncated window biases the centroid towards the window centre
        // by a few hundredths of a pixel at σ = 0.8: the reference cancels it.
        assert!(
            (c[0] - 10.3).abs() < 0.05 && (c[1] - 20.7).abs() < 0.05,
            "{c:?}"
        );
        assert!(peak > 0.7 && peak <= 1.0, "{peak}");
    }

    #[test]
    fn bicubic_places_spots_better_than_nearest() {
        let p = crate::profile::Profile::builtin("quick").expect("quick");
        let scene = SpotScene::new(&p);
        let n = scene.errors(Resample::Nearest).unwrap();
        let b = scene.errors(Resample::Bicubic).unwrap();
        assert!(n.spots > 50, "{n:?}");
        assert!(b.mean_px < n.mean_px, "bicubic {b:?} vs nearest {n:?}");
        // Nearest moves a spot by up to half a pixel diagonal.
        assert!(n.max_px <= 0.75, "{n:?}");
    }
}
