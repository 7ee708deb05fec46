//! `compare`: inspect one part's ABTF against a golden model, end to end.
//!
//! Stages, and why they are shaped this way (details in
//! `docs/inspection.md`):
//!
//! 1. **Open and check.** Golden and sample must have the same size,
//!    channels, situation table (θ, φ within 1e-6°) and pixel pitch, or no
//!    pixel of one means anything for the other: that is an error. A
//!    different profile *name* is only a warning (the geometry checks are what
//!    make the comparison valid), recorded in `summary.json`.
//! 2. **Register** the sample's registration image (mean over situations;
//!    non-finite pixels masked) to the golden's. A failure (wrong part, empty
//!    turntable, out of range) is [`CompareError::Registration`], never a
//!    transform that would turn into a flood of false defects.
//! 3. **Score** (first streamed pass, situations in parallel chunks, one
//!    accumulator per worker): per situation read and decode the sample
//!    planes, blend them at the sample-frame azimuth φ − ψ that golden φ
//!    needs (the part is turned by ψ: azimuth compensation,
//!    [`super::planes`]), warp into the golden frame (and the plane itself,
//!    for the envelope of the two values), read the golden mean and spread,
//!    estimate the situation's gain ([`super::normalize`]), and fold the
//!    signed z of every pixel into per-pixel and per-situation aggregates
//!    ([`super::deviation`]). Situations go ring by ring with φ ascending
//!    and a two-plane cache per worker decodes each sample plane about
//!    once; no other plane outlives its iteration.
//! 4. **Segment** the anomaly map (per pixel the `score_rank`-th largest |z|)
//!    into defects ([`super::defects`]).
//! 5. **Angular responses** (second pass, defect pixels only): per situation
//!    the mean z, mean |z| and dipole over each defect, from the stored
//!    bytes of the planes (checksummed again, but not decoded or warped as a
//!    whole; the same azimuth blend and envelope, bit for bit), which
//!    classify the defect and tell where it shows most.
//! 6. **Verdict** from the profile's rules ([`super::verdict`]) and the
//!    **outputs** of the DESIGN.md contract ([`super::output`]).

use super::coherent::{self, CoherentAccum};
use super::defects::{self, Defect, DefectClass, ResponseSample};
use super::deviation::{
    PixelAccum, PlaneLimits, PointTaps, PointWarp, ScorePass, SituationScore, SpreadModel,
    misregistration_var_at, misregistration_variance, pixel_z, score_plane,
};
use super::fused::{MonoPass, fine_pass_mono, first_pass_mono, golden_plane, stored_f32};
use super::normalize::{GainRows, estimate_gain, estimate_gain_frame};
use super::output::{self, SummaryContext};
use super::planes::{
    AzimuthBlend, AzimuthCompensation, AzimuthSummary, AzimuthValue, PlaneCache, PlaneView, Recipe,
    envelope_value, max_phi_step_deg, registration_image_checked_with,
};
use super::select::auto_select;
use super::verdict::{self, Evidence, RuleOutcome, Verdict};
use super::warp::WarpMap;
use super::{RegisterError, RegisterOptions, RegistrationResult, Rigid, register_with_angular};
use crate::abtf::{AbtfError, AbtfReader, MAX_CHANNELS};
use crate::golden::{GoldenError, GoldenModel};
use crate::image_buf::ImageF32;
use crate::profile::{InspectionSettings, Profile, Resample, SituationSelection};
use crate::resample::ResampleError;
use image::GrayImage;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Situations per work item of the scoring pass: at least this many, and
/// about this many items per thread.
const MIN_CHUNK: usize = 8;
const CHUNKS_PER_THREAD: usize = 6;

/// Coarse-to-fine: the first pass scores this fraction of the selected
/// situations (at least one per θ ring).
pub const COARSE_FRACTION: f64 = 0.25;
/// A tile is suspicious when the first pass's score (the `score_rank`-th
/// largest |z|, over its situations only) reaches this fraction of
/// `threshold_high` somewhere in it: a defect needs a seed at
/// `threshold_high` over all situations, and its fewer coarse situations
/// show it less. The rank keeps single-situation noise out (the largest |z|
/// of a good pixel over 20 situations exceeds 3 in one pixel of a few
/// hundred, which would flag every tile).
pub const COARSE_FACTOR: f32 = 0.5;
/// A tile is suspicious only with at least this fraction of the minimum
/// defect area (and at least 2 pixels) over the threshold.
pub const COARSE_MIN_AREA_FRACTION: f64 = 0.25;
/// Golden pixels whose source lies within this of the sample's edge are not
/// scored (see `WarpMap::with_margin`; measured: brushed-steel good parts
/// turned 3-5° drew false lines along it, peak z 7-13).
pub const EDGE_MARGIN_PX: f64 = 3.0;
/// Side of a coarse-to-fine tile, pixels.
pub const TILE_PX: u32 = 16;
/// Tiles of margin around a suspicious tile that the fine pass scores too.
/// 0: the first pass's score exists at every pixel, so a defect across a
/// tile border makes both tiles hot by itself. Measured on the skip table
/// (default profile, brushed steel, 8 damaged + 4 good parts): one tile of
/// margin flagged 21.5 % of the tiles (median; fine pass 0.117 s), none
/// 5.1 % (0.064 s), with the same recall (8/8), false defects (0) and pixel
/// AUROC (0.9995).
pub const COARSE_MARGIN_TILES: usize = 0;
/// Pixels sampled per situation for the gain in the fine pass.
const FINE_GAIN_SAMPLES: usize = 4096;

/// θ and φ of two situations are the same within this (degrees).
pub const ANGLE_TOL_DEG: f64 = 1e-6;
/// Relative tolerance on the pixel pitch of golden and sample.
pub const MM_PER_PX_REL_TOL: f64 = 1e-6;
/// A situation whose gain lies outside [1 / this, this] is not scored: no
/// LED drift or exposure error does that, a failed LED or a broken frame
/// does, and scoring it would amplify noise (or hide everything).
pub const MAX_GAIN_FACTOR: f64 = 2.0;
/// Stored anomaly value = round(score × this), clamped to 65535: 0.01 z
/// resolution up to a score of 655.35.
pub const ANOMALY_SCALE: f64 = 100.0;

/// How to compare.
#[derive(Debug, Clone, Default)]
pub struct CompareOptions {
    /// Registration of the sample to the golden's registration image.
    pub register: RegisterOptions,
    /// How sample planes are warped into the golden frame; `None` (default):
    /// the method the golden model was built with.
    pub resample: Option<Resample>,
    /// How the lighting azimuth of a turned sample is compensated
    /// (default: by the registered rotation; see `inspect::planes`).
    pub azimuth: AzimuthCompensation,
    /// What value a compensated situation is judged by (default: the
    /// envelope of the uncompensated and the interpolated value).
    pub azimuth_value: AzimuthValue,
    /// Which situations to score; `None`: the profile's
    /// `inspection.situations`.
    pub situations: Option<SituationSelection>,
    /// Coarse-to-fine; `None`: the profile's `inspection.coarse_to_fine`.
    pub coarse_to_fine: Option<bool>,
    /// Set it to stop early; the call then fails with
    /// [`CompareError::Cancelled`] and writes nothing.
    pub cancel: Option<Arc<AtomicBool>>,
    /// Score with the plane-at-a-time reference pass even where the fused
    /// one applies (one channel, `score_rank` 2): for tests that check the
    /// two agree, and for measurements.
    pub reference_pass: bool,
    /// Replace an output folder that is not a results folder of ours
    /// (`compare --force`; see `fsutil::check_output`).
    pub force: bool,
}

impl CompareOptions {
    /// Options for parts scanned with `profile`: the registration search
    /// covers two placements at opposite extremes of the profile's placement
    /// tolerance (`sim.placement_shift_px`, `sim.placement_rotation_deg`;
    /// golden reference and sample are each placed within it), with a margin,
    /// and never less than the registration defaults.
    pub fn from_profile(profile: &Profile) -> Self {
        let register = RegisterOptions::for_profile(profile);
        Self {
            register,
            ..Self::default()
        }
    }
}

/// Wall time of each stage, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Timings {
    pub open_s: f64,
    pub registration_image_s: f64,
    pub register_s: f64,
    pub deviation_s: f64,
    pub segment_s: f64,
    pub response_s: f64,
    /// The coherent pass (`inspect::coherent`).
    pub coherent_s: f64,
    pub write_s: f64,
    pub total_s: f64,
}

/// What could not be scored, in (pixel, situation) pairs unless named
/// otherwise.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Unreliable {
    /// Pixels × situations of the golden frame.
    pub total: u64,
    pub scored: u64,
    pub outside: u64,
    pub non_finite: u64,
    pub saturated: u64,
    pub dark: u64,
    /// Pairs in situations that were not scored for an implausible gain.
    pub rejected: u64,
    /// Situations (plane indices) not scored for an implausible gain.
    pub rejected_situations: Vec<usize>,
    /// Golden pixels scored in no situation at all (outside the sample,
    /// always dark or saturated): nothing is known about them.
    pub unscored_px: u64,
    /// Stored sample values (pixels × channels × situations) that are NaN
    /// or infinite.
    pub non_finite_values: u64,
    /// Stored sample values in all.
    pub sample_values: u64,
    /// (non-finite values + values of rejected situations) / sample values:
    /// what the `max_invalid_fraction` rule checks.
    pub invalid_fraction: f64,
}

/// One situation's results.
#[derive(Debug, Clone, PartialEq)]
pub struct SituationResult {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub score: SituationScore,
}

/// Everything `compare` found; also written to the output folder.
#[derive(Debug, Clone)]
pub struct CompareResult {
    /// Pass, fail, or invalid (too little evidence, see `evidence`).
    pub verdict: Verdict,
    /// How much of the part was scored (`inspection.min_scored_fraction`).
    pub evidence: Evidence,
    /// Every rule with its limit and value (the failed ones decide).
    pub rules: Vec<RuleOutcome>,
    /// In order of decreasing peak score (ids 1, 2, ...).
    pub defects: Vec<Defect>,
    pub registration: RegistrationResult,
    pub timings: Timings,
    /// In the golden's plane order.
    pub situations: Vec<SituationResult>,
    pub unreliable: Unreliable,
    /// Per-pixel anomaly score (1 channel, golden frame).
    pub anomaly: ImageF32,
    /// Defect mask, 255 = defect (golden frame).
    pub mask: GrayImage,
    /// Stored anomaly value = score × this.
    pub anomaly_scale: f64,
    /// What was done about the sample's lighting azimuth.
    pub azimuth: AzimuthSummary,
    /// Which situations were scored, and how.
    pub selection: SituationsSummary,
    /// The coherent score (`inspect::coherent`).
    pub coherent: CoherentSummary,
    /// Things worth knowing that did not stop the comparison.
    pub warnings: Vec<String>,
    /// Where the results were written.
    pub out_dir: PathBuf,
}

impl CompareResult {
    /// Number of defects of `class`.
    pub fn count(&self, class: DefectClass) -> usize {
        self.defects.iter().filter(|d| d.class == class).count()
    }
}

/// Why a comparison could not be made; names the file or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum CompareError {
    #[error("{0}")]
    Golden(#[from] GoldenError),
    #[error("{0}")]
    Sample(#[from] AbtfError),
    #[error("{sample}: cannot be compared with golden model {golden}: {what}")]
    Incompatible {
        sample: PathBuf,
        golden: PathBuf,
        what: String,
    },
    #[error("{sample}: {source} (golden model {golden})")]
    Registration {
        sample: PathBuf,
        golden: PathBuf,
        source: RegisterError,
    },
    #[error("{sample}: warping into the golden frame failed: {source}")]
    Warp {
        sample: PathBuf,
        source: ResampleError,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot encode image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("inspection.situations: {0}")]
    Selection(String),
    #[error("cancelled; nothing was written")]
    Cancelled,
    #[error("{0}")]
    Output(#[from] crate::fsutil::OutputError),
}

/// Inspect `sample` against the golden model in `golden_dir` with the
/// inspection settings of `profile`, and write the results of DESIGN.md
/// ("Inspection results") into `out_dir` (created if missing).
pub fn compare(
    golden_dir: &Path,
    sample: &Path,
    profile: &Profile,
    out_dir: &Path,
    opts: &CompareOptions,
) -> Result<CompareResult, CompareError> {
    let t_start = Instant::now();
    let mut timings = Timings::default();
    let mut warnings = Vec::new();
    let cancelled = || {
        opts.cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
    };

    // 0. The output folder: ours (or --force), locked against a second
    // writer for the whole comparison.
    let out = output::prepare_out(out_dir, opts.force)?;
    if let Some(note) = &out.note {
        warnings.push(note.clone());
    }

    // 1. Open and check.
    let golden = GoldenModel::open(golden_dir)?;
    let effective = effective_settings(profile, &golden);
    let settings = &effective;
    let reader = AbtfReader::open(sample)?;
    check_compatible(&golden, golden_dir, &reader, sample)?;
    collect_warnings(&golden, &reader, profile, &mut warnings);
    let gh = golden.header();
    let (width, height, ch) = (gh.width, gh.height, gh.channels as usize);
    let pixels = width as usize * height as usize;
    let n_sit = golden.situation_count();
    let method = opts.resample.unwrap_or(golden.info().resample);
    timings.open_s = t_start.elapsed().as_secs_f64();

    // 2. Register.
    let t = Instant::now();
    let (sample_reg, bad_per_plane) =
        registration_image_checked_with(&reader, golden.info().registration_image)?;
    timings.registration_image_s = t.elapsed().as_secs_f64();
    if cancelled() {
        return Err(CompareError::Cancelled);
    }
    let t = Instant::now();
    // Where the image cannot pin the rotation, the φ-shift of the angular
    // response can (`inspect::angular`).
    let angular = super::angular::Reference::of_golden(&golden);
    let registration = register_with_angular(
        golden.registration_image(),
        &sample_reg,
        &opts.register,
        |hint| {
            angular
                .estimate(&reader, opts.register.max_rotation_deg, hint)
                .ok()
        },
    )
    .map_err(|source| CompareError::Registration {
        sample: sample.to_path_buf(),
        golden: golden_dir.to_path_buf(),
        source,
    })?;
    drop(sample_reg);
    timings.register_s = t.elapsed().as_secs_f64();
    let gfs = registration.golden_from_sample;
    let golden_range = golden_rotation_range(&golden);
    let (blend, azimuth) = azimuth_blend(
        &reader,
        &gfs,
        golden_range,
        opts.azimuth,
        opts.azimuth_value,
    );
    let envelope = opts.azimuth_value == AzimuthValue::Envelope;
    azimuth_warning(&gfs, &azimuth, &mut warnings);

    // 3. Score.
    let t = Instant::now();
    let exposure = profile.acquisition.exposure_s;
    let noise = *golden.noise_model();
    let lims = PlaneLimits(
        (0..n_sit)
            .map(|i| {
                golden.info().score_limits(
                    i,
                    ch,
                    settings.saturation_level,
                    settings.dark_sigma,
                    exposure,
                )
            })
            .collect(),
    );
    let low = settings.threshold_low as f32;
    let rank = settings.score_rank as usize;
    // Which situations, in which pass.
    let selection = opts
        .situations
        .clone()
        .unwrap_or_else(|| settings.situations.clone());
    let coarse_to_fine = opts.coarse_to_fine.unwrap_or(settings.coarse_to_fine);
    let plan = ScorePlan::new(&golden, &selection, coarse_to_fine).map_err(|e| match e {
        PlanError::Abtf(e) => CompareError::Golden(e.into()),
        PlanError::Selection(what) => CompareError::Selection(what),
    })?;
    let mut pass = vec![ScorePass::Skipped; n_sit];
    for &i in &plan.full {
        pass[i] = ScorePass::Full;
    }
    for &i in &plan.tiles {
        pass[i] = ScorePass::Tiles;
    }
    let first_order: Vec<usize> = blend
        .order()
        .iter()
        .copied()
        .filter(|&i| pass[i] == ScorePass::Full)
        .collect();

    // The warp's taps, once for every plane.
    let wmap = WarpMap::with_margin(&gfs, width, height, method, EDGE_MARGIN_PX);
    let inside = wmap.inside();
    let spread_model = SpreadModel::new(golden.valid_count(), width, height, ch, noise);
    // Chunks of the blend's order (ring by ring, φ ascending), so that a
    // worker's consecutive situations share a sample plane and its cache
    // (of warped planes) decodes and warps each plane about once.
    // Several chunks per thread so that a slow worker (a busy core) does
    // not hold up the rest; each chunk start costs one extra decode.
    let threads = rayon::current_num_threads().max(1);
    let chunk = first_order
        .len()
        .div_ceil(threads * CHUNKS_PER_THREAD)
        .max(MIN_CHUNK);
    let ctx = SparseContext {
        golden: &golden,
        reader: &reader,
        spread: &spread_model,
        wmap: &wmap,
        blend: &blend,
        envelope,
        lim: &lims,
        low,
        bad_per_plane: &bad_per_plane,
    };
    let fused_pass = ch == 1 && rank == 2 && !opts.reference_pass && golden.has_stored_spread();
    let parts: Vec<(PixelAccum, Vec<(usize, SituationScore)>)> = if fused_pass {
        // The common case, fused and vectorized (the same values).
        let pass = MonoPass {
            reader: &reader,
            golden: &golden,
            wmap: &wmap,
            blend: &blend,
            envelope,
            lim: &lims,
            low,
            bad_per_plane: &bad_per_plane,
        };
        vec![first_pass_mono(&pass, &first_order, &cancelled)?]
    } else {
        first_order
            .par_chunks(chunk)
            .map(|situations| {
                let mut acc = PixelAccum::new(pixels, rank);
                let mut stats = Vec::with_capacity(situations.len());
                let spp = reader.samples_per_plane();
                let mut decoded = vec![0f32; spp];
                let mut cache = PlaneCache::new();
                let mut warped = vec![0f32; spp];
                let mut valid = Vec::new();
                let mut plain = vec![0f32; spp];
                let mut valid_plain = Vec::new();
                let mut mean = vec![0f32; spp];
                let mut spread = vec![0f32; spp];
                let mut mean_spread = PlaneSpread::new(&golden, &spread_model);
                let mut scratch = Vec::new();
                // A part plane as the cache holds it: decoded and warped into
                // the golden frame (a warp is linear: blending warped planes is
                // warping the blend; the second pass blends in the same order).
                let mut decode_warp = |j: usize, buf: &mut [f32]| -> Result<(), CompareError> {
                    PlaneView::open(&reader, j)?.decode_into(&mut decoded);
                    wmap.warp_slice(&decoded, ch, buf);
                    Ok(())
                };
                for &i in situations {
                    if cancelled() {
                        return Err(CompareError::Cancelled);
                    }
                    // The sample at golden situation i: its planes blended at
                    // sample-frame azimuth φ_i − ψ, in the golden frame.
                    let recipe = blend.recipe(i);
                    cache.blend_into(recipe, &mut warped, &mut decode_warp)?;
                    wmap.validity(&warped, ch, &mut valid);
                    let mut st = SituationScore {
                        non_finite_values: bad_per_plane.get(i).copied().unwrap_or(0),
                        ..SituationScore::default()
                    };
                    let two_values = envelope && !recipe.is_single(i);
                    if two_values {
                        // And the plane itself, uncompensated (usually held by
                        // the cache: it is one of the blended planes).
                        cache.blend_into(&Recipe::single(i), &mut plain, &mut decode_warp)?;
                        wmap.validity(&plain, ch, &mut valid_plain);
                    }
                    golden.mean_plane(i, &mut mean)?;
                    mean_spread.spread(i, &mean, &mut spread)?;
                    // The gain from the interpolated value, also for the
                    // envelope: the uncompensated one is biased by the very
                    // azimuth shift being compensated (with it the synthetic
                    // turned sheen of tests/compare.rs failed, peak score 9.3).
                    let g = estimate_gain_frame(
                        &warped,
                        &mean,
                        &valid,
                        width as usize,
                        ch,
                        lims.at(i).dark,
                        lims.at(i).saturated,
                        &mut scratch,
                    );
                    st.gain = g.gain;
                    st.gain_samples = g.samples;
                    st.rejected = !(g.gain >= 1.0 / MAX_GAIN_FACTOR && g.gain <= MAX_GAIN_FACTOR);
                    if two_values {
                        // The envelope.
                        let gain = g.gain as f32;
                        for ((w, &p), &m) in warped.iter_mut().zip(&plain).zip(&mean) {
                            *w = envelope_value(p, *w, m * gain);
                        }
                        for (v, &vp) in valid.iter_mut().zip(&valid_plain) {
                            *v = *v && vp;
                        }
                    }
                    if !st.rejected {
                        score_plane(
                            i as u32,
                            &warped,
                            &valid,
                            inside,
                            &mean,
                            &spread,
                            ch,
                            (1.0 / g.gain) as f32,
                            lims.at(i),
                            low,
                            &mut acc,
                            &mut st,
                        );
                    }
                    stats.push((i, st));
                }
                Ok((acc, stats))
            })
            .collect::<Result<_, CompareError>>()?
    };
    let mut stats: Vec<SituationScore> = pass
        .iter()
        .map(|&p| SituationScore {
            pass: p,
            ..SituationScore::default()
        })
        .collect();
    let mut acc: Option<PixelAccum> = None;
    for (a, s) in parts {
        for (i, st) in s {
            stats[i] = st;
        }
        match acc.as_mut() {
            None => acc = Some(a),
            Some(x) => x.merge(&a),
        }
    }
    let mut acc = acc.unwrap_or_else(|| PixelAccum::new(pixels, rank));
    // Coarse-to-fine: the other situations only where the first pass saw
    // something.
    let mut tiles_summary = None;
    if !plan.tiles.is_empty() {
        let t_fine = Instant::now();
        let coarse_threshold = settings.threshold_high as f32 * COARSE_FACTOR;
        // A defect is a region: a lone pixel over the threshold (noise, a
        // highlight edge) does not make its tile suspicious.
        let px_area = gh.mm_per_px * gh.mm_per_px;
        let min_hot = if px_area > 0.0 {
            ((settings.min_defect_area_mm2 / px_area * COARSE_MIN_AREA_FRACTION).ceil() as usize)
                .max(2)
        } else {
            2
        };
        let suspicious = suspicious_pixels(&acc, width, height, inside, coarse_threshold, min_hot);
        let (fine_acc, fine_stats) = if fused_pass {
            // The first pass's fused kernel over the suspicious tile rows.
            let mut mask = vec![false; pixels];
            for &p in &suspicious.pixels {
                mask[p as usize] = true;
            }
            let pass = MonoPass {
                reader: &reader,
                golden: &golden,
                wmap: &wmap,
                blend: &blend,
                envelope,
                lim: &lims,
                low,
                bad_per_plane: &bad_per_plane,
            };
            fine_pass_mono(
                &pass,
                &in_blend_order(&blend, &plan.tiles),
                fine_gain_rows(width as usize, height as usize, 1),
                &mask,
                TILE_PX as usize,
                &cancelled,
            )?
        } else {
            score_sparse(&ctx, &plan.tiles, &suspicious.pixels, rank, &cancelled)?
        };
        acc.merge(&fine_acc);
        for (i, st) in fine_stats {
            stats[i] = st;
        }
        tiles_summary = Some(TilesSummary {
            tile_px: TILE_PX,
            tiles: suspicious.tiles,
            suspicious_tiles: suspicious.flagged,
            pixels: suspicious.pixels.len() as u64,
            threshold: f64::from(coarse_threshold),
            fine_s: t_fine.elapsed().as_secs_f64(),
        });
    }
    let situations_summary = SituationsSummary {
        selection: selection.to_spec(),
        coarse_to_fine,
        full: plan.full.len(),
        tiles: plan.tiles.len(),
        skipped: n_sit - plan.full.len() - plan.tiles.len(),
        coarse: tiles_summary,
    };
    let mut scores = acc.scores();
    timings.deviation_s = t.elapsed().as_secs_f64();
    // The per-situation score alone, for the extended-region rule.
    let mut plain_scores = None;
    // Evidence over all situations (`inspect::coherent`), against how the
    // golden parts differ: the larger of the two scores.
    let t = Instant::now();
    // Only with calibrated thresholds: they are set on the same maximum of
    // the scores; a threshold written in the profile was chosen for the
    // per-situation score alone.
    let use_coherent = settings.coherent && !settings.explicit_thresholds;
    let coherent = match golden.coherent_null().filter(|_| use_coherent) {
        None => CoherentSummary::absent(settings.coherent, settings.explicit_thresholds),
        Some(null) => {
            let (cacc, smooth) = coherent_pass(&ctx, &plan.full, &stats, inside, rank, &cancelled)?;
            plain_scores = Some(scores.clone());
            let factors = golden.info().score_factors;
            let (f_coh, f_sm) =
                factors.map_or((1.0, 1.0), |f| (f.coherent as f32, f.smoothed as f32));
            let cs: Vec<f32> = null
                .scores(&cacc.stats())
                .into_iter()
                .map(|c| c * f_coh)
                .collect();
            let smooth = smooth.map(|v| v.into_iter().map(|c| c * f_sm).collect::<Vec<f32>>());

            let mut raised = 0u64;
            let (mut max, mut max_smooth) = (0f32, 0f32);
            for (p, (s, c)) in scores.iter_mut().zip(cs).enumerate() {
                max = max.max(c);
                let m = smooth.as_ref().map_or(0.0, |sm| sm[p]);
                max_smooth = max_smooth.max(m);
                let c = c.max(m);
                if c > *s {
                    *s = c;
                    if c >= low {
                        raised += 1;
                    }
                }
            }
            CoherentSummary {
                used: true,
                parts: null.parts(),
                situations: plan.full.len(),
                max_score: max,
                smoothed: smooth.is_some(),
                max_smoothed_score: max_smooth,
                factors,
                pixels_raised_over_low: raised,
                note: None,
            }
        }
    };
    timings.coherent_s = t.elapsed().as_secs_f64();

    // 4. Segment.
    let t = Instant::now();
    let mm_per_px = gh.mm_per_px;
    let px_area_mm2 = mm_per_px * mm_per_px;
    let min_area_px = if px_area_mm2 > 0.0 {
        settings.min_defect_area_mm2 / px_area_mm2
    } else {
        0.0
    };
    let seg = defects::segment_with_core(
        &scores,
        plain_scores.as_deref(),
        width,
        height,
        settings.threshold_high as f32,
        low,
        settings.closing_radius_px,
        min_area_px,
    );
    timings.segment_s = t.elapsed().as_secs_f64();
    if cancelled() {
        return Err(CompareError::Cancelled);
    }

    // 5. Angular responses of the defects.
    let t = Instant::now();
    let table = gh.situations.situations();
    let responses = angular_responses(
        &golden,
        &reader,
        &spread_model,
        &seg.regions,
        &gfs,
        method,
        &blend,
        envelope,
        &lims,
        low,
        &stats,
    )?;
    let mut found: Vec<Defect> = seg
        .regions
        .iter()
        .zip(responses)
        .map(|(region, response)| {
            let (peak, sum) = region.pixels.iter().fold((0f32, 0f64), |(p, s), &i| {
                let v = scores[i as usize];
                (p.max(v), s + f64::from(v))
            });
            let situation = response
                .iter()
                .enumerate()
                .filter(|(_, r)| r.scored_px > 0)
                .max_by(|a, b| a.1.mean_abs_z.total_cmp(&b.1.mean_abs_z))
                .map_or(0, |(i, _)| i);
            let features = defects::features(region, &response, low);
            let [x, y, w, h] = region.bbox;
            Defect {
                id: 0,
                x,
                y,
                width: w,
                height: h,
                area_px: region.area_px() as u64,
                area_mm2: region.area_px() as f64 * px_area_mm2,
                centroid_x: region.centroid[0],
                centroid_y: region.centroid[1],
                peak_score: peak,
                mean_score: (sum / region.area_px().max(1) as f64) as f32,
                situation,
                theta_deg: table.get(situation).map_or(0.0, |s| s.theta_deg),
                phi_deg: table.get(situation).map_or(0.0, |s| s.phi_deg),
                class: defects::classify(&features, settings.threshold_low),
                features,
                response,
                pixels: region.pixels.clone(),
            }
        })
        .collect();
    found.sort_by(|a, b| {
        b.peak_score
            .total_cmp(&a.peak_score)
            .then(a.pixels.first().cmp(&b.pixels.first()))
    });
    for (k, d) in found.iter_mut().enumerate() {
        d.id = k as u32 + 1;
    }
    let mut situations: Vec<SituationResult> = stats
        .into_iter()
        .zip(table)
        .map(|(score, s)| SituationResult {
            theta_deg: s.theta_deg,
            phi_deg: s.phi_deg,
            score,
        })
        .collect();
    for d in &found {
        for (s, r) in situations.iter_mut().zip(&d.response) {
            s.score.defect_px += u64::from(r.over_low_px);
        }
    }
    timings.response_s = t.elapsed().as_secs_f64();

    // 6. Verdict and outputs.
    let unreliable = unreliable_counts(&situations, &acc, pixels, ch);
    if unreliable.non_finite_values > 0 {
        warnings.push(format!(
            "{}: {} stored values are NaN or infinite; they were not scored",
            sample.display(),
            unreliable.non_finite_values
        ));
    }
    if !unreliable.rejected_situations.is_empty() {
        warnings.push(format!(
            "{} situations were not scored: their gain lies outside [{}, {}] (failed LED or broken frame?): planes {:?}",
            unreliable.rejected_situations.len(),
            1.0 / MAX_GAIN_FACTOR,
            MAX_GAIN_FACTOR,
            unreliable.rejected_situations
        ));
    }
    let (mut verdict, rules) = verdict::evaluate(&found, settings, unreliable.invalid_fraction);
    let evidence = verdict::evidence(
        pixels as u64,
        pixels as u64 - unreliable.unscored_px,
        unreliable.scored,
        unreliable.total,
        settings.min_scored_fraction,
        &[
            ("too dark", unreliable.dark),
            ("saturated", unreliable.saturated),
            ("outside the sample", unreliable.outside),
            ("not finite", unreliable.non_finite),
            ("in situations of implausible gain", unreliable.rejected),
        ],
    );
    if !evidence.valid {
        verdict = Verdict::Invalid;
    }
    let anomaly = ImageF32 {
        width,
        height,
        channels: 1,
        data: scores,
    };
    let mut result = CompareResult {
        verdict,
        evidence,
        rules,
        defects: found,
        registration,
        timings,
        situations,
        unreliable,
        anomaly,
        mask: seg.mask,
        anomaly_scale: ANOMALY_SCALE,
        azimuth,
        selection: situations_summary,
        coherent,
        warnings,
        out_dir: out.path.clone(),
    };
    if cancelled() {
        return Err(CompareError::Cancelled);
    }
    // No verdict from a file that changed (or shrank) while it was read.
    reader.check_unchanged()?;
    golden.check_unchanged()?;
    let t = Instant::now();
    let ctx = SummaryContext {
        golden_dir,
        golden: &golden,
        sample_path: sample,
        sample: reader.header(),
        profile,
        inspection: settings,
        threshold_source: threshold_source(profile, &golden),
        limits: &lims,
        mm_per_px,
        resample: method,
    };
    // Timings are final except for writing, which is measured around it.
    result.timings.total_s = t_start.elapsed().as_secs_f64();
    output::write_results(&out, &result, &ctx, t)?;
    result.timings.write_s = t.elapsed().as_secs_f64();
    result.timings.total_s = t_start.elapsed().as_secs_f64();
    Ok(result)
}

/// The coherent score of a comparison (`summary.json` → `anomaly.coherent`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CoherentSummary {
    /// Whether it joined the anomaly score.
    pub used: bool,
    /// Golden parts behind its null (at the pixel with the most).
    pub parts: u32,
    /// Situations behind each pixel's statistics (those of the first pass).
    pub situations: usize,
    /// Its largest value over the part.
    pub max_score: f32,
    /// Whether the smoothed per-situation score joined it (the model has
    /// `smooth_scale`).
    pub smoothed: bool,
    /// The smoothed score's largest value.
    pub max_smoothed_score: f32,
    /// The factors both were multiplied by (`golden.json` → `score_factors`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub factors: Option<crate::golden::ScoreFactors>,
    /// Pixels where it, not the per-situation score, set a score at or
    /// over `threshold_low`.
    pub pixels_raised_over_low: u64,
    /// Why it was not used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl CoherentSummary {
    /// Not used: switched off (`inspection.coherent = false`) or a model
    /// without the null (one part, or written before it existed).
    fn absent(enabled: bool, explicit_thresholds: bool) -> Self {
        Self {
            used: false,
            parts: 0,
            situations: 0,
            max_score: 0.0,
            smoothed: false,
            max_smoothed_score: 0.0,
            factors: None,
            pixels_raised_over_low: 0,
            note: Some(if !enabled {
                "inspection.coherent = false".to_string()
            } else if explicit_thresholds {
                "the profile writes threshold_high / threshold_low: they were chosen for the per-situation score alone, so the coherent and smoothed scores join only calibrated thresholds".to_string()
            } else {
                "the golden model has no coherent statistics (one part, or built before they existed; rebuild it to use them)".to_string()
            }),
        }
    }
}

/// Which situations were scored, and how (in `summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SituationsSummary {
    /// `all`, `auto:N` or the list of plane indices.
    pub selection: String,
    pub coarse_to_fine: bool,
    /// Situations scored at every pixel.
    pub full: usize,
    /// Situations scored only in suspicious tiles (coarse-to-fine).
    pub tiles: usize,
    /// Situations not scored.
    pub skipped: usize,
    /// The tiles of coarse-to-fine.
    pub coarse: Option<TilesSummary>,
}

/// Coarse-to-fine's tiles.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TilesSummary {
    pub tile_px: u32,
    pub tiles: usize,
    pub suspicious_tiles: usize,
    /// Pixels of the suspicious tiles (inside the sample).
    pub pixels: u64,
    /// The first pass's score that makes a tile suspicious.
    pub threshold: f64,
    pub fine_s: f64,
}

/// Situations of each pass, plane indices in ascending order.
struct ScorePlan {
    full: Vec<usize>,
    tiles: Vec<usize>,
}

enum PlanError {
    Abtf(AbtfError),
    Selection(String),
}

impl ScorePlan {
    fn new(
        golden: &GoldenModel,
        selection: &SituationSelection,
        coarse_to_fine: bool,
    ) -> Result<Self, PlanError> {
        let n = golden.situation_count();
        let all: Vec<usize> = (0..n).collect();
        let selected = match selection {
            SituationSelection::All => all,
            SituationSelection::Auto(k) if *k > n => {
                return Err(PlanError::Selection(format!(
                    "auto:{k} asks for more situations than the golden model has ({n}): use all, or auto:N with N ≤ {n}"
                )));
            }
            SituationSelection::Auto(k) => {
                auto_select(golden, *k, &all).map_err(PlanError::Abtf)?
            }
            SituationSelection::List(list) => {
                if let Some(&bad) = list.iter().find(|&&i| i >= n) {
                    return Err(PlanError::Selection(format!(
                        "plane {bad} does not exist (the golden model has {n} situations, 0..={})",
                        n.saturating_sub(1)
                    )));
                }
                let mut l = list.clone();
                l.sort_unstable();
                l.dedup();
                l
            }
        };
        if !coarse_to_fine {
            return Ok(Self {
                full: selected,
                tiles: Vec::new(),
            });
        }
        let k = ((selected.len() as f64 * COARSE_FRACTION).ceil() as usize).max(1);
        let full = auto_select(golden, k, &selected).map_err(PlanError::Abtf)?;
        let tiles = selected
            .iter()
            .copied()
            .filter(|i| full.binary_search(i).is_err())
            .collect();
        Ok(Self { full, tiles })
    }
}

/// The pixels of the tiles where the first pass's score reaches
/// `threshold`, with [`COARSE_MARGIN_TILES`] of margin, inside the sample
/// only.
struct Suspicious {
    tiles: usize,
    flagged: usize,
    pixels: Vec<u32>,
}

fn suspicious_pixels(
    acc: &PixelAccum,
    width: u32,
    height: u32,
    inside: &[bool],
    threshold: f32,
    min_hot: usize,
) -> Suspicious {
    let (w, h, t) = (width as usize, height as usize, TILE_PX as usize);
    let (tw, th) = (w.div_ceil(t), h.div_ceil(t));
    let scores = acc.scores();
    let mut count = vec![0usize; tw * th];
    for (p, &a) in scores.iter().enumerate() {
        if a >= threshold {
            count[(p / w / t) * tw + (p % w) / t] += 1;
        }
    }
    let hot: Vec<bool> = count.iter().map(|&c| c >= min_hot).collect();
    let mut flagged = vec![false; tw * th];
    for ty in 0..th {
        for tx in 0..tw {
            if hot[ty * tw + tx] {
                let mg = COARSE_MARGIN_TILES;
                for y in ty.saturating_sub(mg)..(ty + 1 + mg).min(th) {
                    for x in tx.saturating_sub(mg)..(tx + 1 + mg).min(tw) {
                        flagged[y * tw + x] = true;
                    }
                }
            }
        }
    }
    let pixels = (0..w * h)
        .filter(|&p| inside[p] && flagged[(p / w / t) * tw + (p % w) / t])
        .map(|p| p as u32)
        .collect();
    Suspicious {
        tiles: tw * th,
        flagged: flagged.iter().filter(|&&f| f).count(),
        pixels,
    }
}

/// What the fine pass reads.
struct SparseContext<'a> {
    golden: &'a GoldenModel,
    reader: &'a AbtfReader,
    spread: &'a SpreadModel,
    wmap: &'a WarpMap,
    blend: &'a AzimuthBlend,
    envelope: bool,
    lim: &'a PlaneLimits,
    low: f32,
    bad_per_plane: &'a [u64],
}

/// A few decoded sample planes, the oldest replaced first.
#[derive(Default)]
struct DecodedPlanes {
    slots: Vec<(usize, Vec<f32>)>,
    next: usize,
}

impl DecodedPlanes {
    /// Slots kept: a recipe reads up to two planes, plus the plane itself.
    const SLOTS: usize = 4;

    /// Make sure plane `j` is held (decoded from `reader`).
    fn get(&mut self, reader: &AbtfReader, j: usize, spp: usize) -> Result<(), AbtfError> {
        if self.slots.iter().any(|(k, _)| *k == j) {
            return Ok(());
        }
        let n = if self.slots.len() < Self::SLOTS {
            self.slots.push((usize::MAX, vec![0.0; spp]));
            self.slots.len() - 1
        } else {
            let n = self.next;
            self.next = (self.next + 1) % Self::SLOTS;
            n
        };
        let slot = &mut self.slots[n];
        slot.0 = usize::MAX;
        PlaneView::open(reader, j)?.decode_into(&mut slot.1);
        slot.0 = j;
        Ok(())
    }

    /// Plane `j`, which [`Self::get`] made sure of (empty otherwise).
    fn plane(&self, j: usize) -> &[f32] {
        self.slots
            .iter()
            .find(|(k, _)| *k == j)
            .map_or(&[][..], |(_, d)| d.as_slice())
    }
}

/// The fine pass's gain sample: whole rows (a row is what the vectorized
/// warp produces) holding at most about [`FINE_GAIN_SAMPLES`] values, every
/// `col_step`-th pixel of a row wider than that.
fn fine_gain_rows(width: usize, height: usize, channels: usize) -> GainRows {
    let per_row = (width * channels.max(1)).max(1);
    let col_step = per_row.div_ceil(FINE_GAIN_SAMPLES).max(1);
    let rows = (FINE_GAIN_SAMPLES / per_row.div_ceil(col_step)).max(1);
    GainRows {
        width,
        height,
        step: height.div_ceil(rows).max(1),
        col_step,
    }
}

/// The situations of `situations` in the blend's order (a worker's
/// consecutive situations then share sample planes).
fn in_blend_order(blend: &AzimuthBlend, situations: &[usize]) -> Vec<usize> {
    let mut rank_of = vec![usize::MAX; blend.len()];
    for (k, &i) in blend.order().iter().enumerate() {
        if let Some(r) = rank_of.get_mut(i) {
            *r = k;
        }
    }
    let mut out = situations.to_vec();
    out.sort_by_key(|&i| rank_of.get(i).copied().unwrap_or(usize::MAX));
    out
}

/// Score `situations` at `pixels` only (the fine pass of coarse-to-fine):
/// the first pass's arithmetic per pixel, read sample by sample from the
/// stored bytes, with each situation's gain estimated from a sparse sample
/// of its inside pixels.
fn score_sparse(
    ctx: &SparseContext<'_>,
    situations: &[usize],
    pixels: &[u32],
    rank: usize,
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(PixelAccum, Vec<(usize, SituationScore)>), CompareError> {
    let g = ctx.golden;
    let h = g.header();
    let (w, ch) = (h.width as usize, h.channels as usize);
    let (gw, gh) = (w, h.height as usize);
    let n_px = w * h.height as usize;
    let spp = n_px * ch;
    // In the blend's order, so that a worker's consecutive situations share
    // decoded planes.
    let situations = in_blend_order(ctx.blend, situations);
    let situations = &situations[..];
    // Pixels outside the sample enter as invalid (NaN), as in the fused
    // fine pass.
    let gain_px: Vec<u32> = fine_gain_rows(w, h.height as usize, ch)
        .pixels()
        .map(|p| p as u32)
        .collect();
    let threads = rayon::current_num_threads().max(1);
    let chunk = situations
        .len()
        .div_ceil(threads * CHUNKS_PER_THREAD)
        .max(1);
    let parts: Vec<(PixelAccum, Vec<(usize, SituationScore)>)> = situations
        .par_chunks(chunk)
        .map(|chunk| {
            let mut acc = PixelAccum::new(n_px, rank);
            let mut out = Vec::with_capacity(chunk.len());
            let (mut gs, mut gm, mut gv, mut scratch) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let mut tables: Vec<Vec<f64>> = vec![Vec::new(); ch];
            let mut decoded = DecodedPlanes::default();
            for &i in chunk {
                if cancelled() {
                    return Err(CompareError::Cancelled);
                }
                let recipe = ctx.blend.recipe(i);
                // Whole sample planes are decoded (cheap, vectorized) and
                // sampled through the warp's taps at the few pixels needed.
                let two_values = ctx.envelope && !recipe.is_single(i);
                for &j in recipe.planes().iter().chain(two_values.then_some(&i)) {
                    decoded.get(ctx.reader, j, spp)?;
                }
                let views: Vec<&[f32]> =
                    recipe.planes().iter().map(|&j| decoded.plane(j)).collect();
                let pv: Option<&[f32]> = two_values.then(|| decoded.plane(i));
                let mv = PlaneView::open(g.mean_reader(), i)?;
                let sdv = g
                    .spread_reader()
                    .map(|r| PlaneView::open(r, i))
                    .transpose()?;
                let m2v = match sdv {
                    Some(_) => None,
                    None => Some(PlaneView::open(g.m2_reader(), i)?),
                };
                if let Some(m2v) = &m2v {
                    for (k, t) in tables.iter_mut().enumerate() {
                        ctx.spread.m2_table(k, |j| m2v.get(j), t);
                    }
                }
                // The interpolated value of channel k at golden pixel p:
                // each plane warped, then blended, as in the first pass.
                let interp =
                    |p: usize, k: usize| recipe.value(|q| ctx.wmap.sample_at(views[q], ch, p, k));
                // The gain, from the sampled pixels.
                gs.clear();
                gm.clear();
                gv.clear();
                for &p in &gain_px {
                    let mut ok = true;
                    for k in 0..ch {
                        let v = interp(p as usize, k);
                        ok &= v.is_finite();
                        gs.push(v);
                        gm.push(mv.get(p as usize * ch + k));
                    }
                    gv.push(ok);
                }
                let ge = estimate_gain(
                    &gs,
                    &gm,
                    &gv,
                    ch,
                    ctx.lim.at(i).dark,
                    ctx.lim.at(i).saturated,
                    &mut scratch,
                );
                let mut st = SituationScore {
                    gain: ge.gain,
                    gain_samples: ge.samples,
                    rejected: !(ge.gain >= 1.0 / MAX_GAIN_FACTOR && ge.gain <= MAX_GAIN_FACTOR),
                    non_finite_values: ctx.bad_per_plane.get(i).copied().unwrap_or(0),
                    pass: ScorePass::Tiles,
                    ..SituationScore::default()
                };
                if !st.rejected {
                    let (gain, inv_gain) = (ge.gain as f32, (1.0 / ge.gain) as f32);
                    let (mut s, mut m, mut sd) = (
                        [0f32; MAX_CHANNELS as usize],
                        [0f32; MAX_CHANNELS as usize],
                        [0f32; MAX_CHANNELS as usize],
                    );
                    'pixel: for &p in pixels {
                        let p = p as usize;
                        for k in 0..ch {
                            let v = interp(p, k);
                            m[k] = mv.get(p * ch + k);
                            s[k] = match pv {
                                None => v,
                                Some(pv) => {
                                    envelope_value(ctx.wmap.sample_at(pv, ch, p, k), v, m[k] * gain)
                                }
                            };
                            sd[k] = match (&sdv, &m2v) {
                                (Some(v), _) => v.get(p * ch + k),
                                (None, Some(m2v)) => ctx.spread.spread_at_with(
                                    p,
                                    m[k],
                                    m2v.get(p * ch + k),
                                    &tables[k],
                                    g.info().floor_coefficients(i, k),
                                    misregistration_var_at(|j| mv.get(j), gw, gh, ch, p, k),
                                ),
                                (None, None) => continue 'pixel,
                            };
                        }
                        match pixel_z(&s[..ch], &m[..ch], &sd[..ch], inv_gain, ctx.lim.at(i)) {
                            Ok(z) => {
                                let a = z.abs();
                                st.scored_px += 1;
                                st.sum_score += f64::from(a);
                                st.max_score = st.max_score.max(a);
                                acc.push(p, z, i as u32, ctx.low);
                            }
                            Err(super::deviation::Unscored::NonFinite) => st.non_finite_px += 1,
                            Err(super::deviation::Unscored::Saturated) => st.saturated_px += 1,
                            Err(super::deviation::Unscored::Dark) => st.dark_px += 1,
                            Err(super::deviation::Unscored::Outside) => st.outside_px += 1,
                        }
                    }
                }
                out.push((i, st));
            }
            Ok((acc, out))
        })
        .collect::<Result<_, CompareError>>()?;
    let mut acc = PixelAccum::new(n_px, rank);
    let mut stats = Vec::new();
    for (a, s) in parts {
        acc.merge(&a);
        stats.extend(s);
    }
    Ok((acc, stats))
}

/// The golden spread of a plane: the stored one, or (a model written
/// before the builder stored it) the same computed from M2.
struct PlaneSpread<'a> {
    golden: &'a GoldenModel,
    model: &'a SpreadModel,
    m2: Vec<f32>,
    table: Vec<f64>,
    extra: Vec<f32>,
}

impl<'a> PlaneSpread<'a> {
    fn new(golden: &'a GoldenModel, model: &'a SpreadModel) -> Self {
        Self {
            golden,
            model,
            m2: Vec::new(),
            table: Vec::new(),
            extra: Vec::new(),
        }
    }

    /// The spread of plane `i` (golden mean `mean`) into `out`.
    fn spread(&mut self, i: usize, mean: &[f32], out: &mut [f32]) -> Result<(), CompareError> {
        let g = self.golden;
        if g.stored_spread_plane(i, out)? {
            return Ok(());
        }
        let ch = g.header().channels as usize;
        self.m2.resize(mean.len(), 0.0);
        g.m2_plane(i, &mut self.m2)?;
        let floors: Vec<[f64; 3]> = (0..ch).map(|k| g.info().floor_coefficients(i, k)).collect();
        misregistration_variance(mean, g.header().width as usize, ch, &mut self.extra);
        self.model
            .spread_plane_with(mean, &self.m2, out, &mut self.table, &floors, &self.extra);
        Ok(())
    }
}

/// The sample's coherent statistics (`inspect::coherent`) over
/// `situations` (those the first pass scored everywhere, with their
/// gains in `stats`): every plane read once more, blended and warped as
/// in the first pass.
fn coherent_pass(
    ctx: &SparseContext<'_>,
    situations: &[usize],
    stats: &[SituationScore],
    inside: &[bool],
    rank: usize,
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<(CoherentAccum, Option<Vec<f32>>), CompareError> {
    let smooth_scale = ctx.golden.info().smooth_scale.as_deref();
    let radii = coherent::SMOOTH_RADII_PX.to_vec();
    let n_sit = ctx.golden.situation_count();
    // A model's scales are per radius of this build: another count is
    // another build's layout.
    let smooth_scale = smooth_scale.filter(|s| s.len() == radii.len() * n_sit && !radii.is_empty());
    let g = ctx.golden;
    let h = g.header();
    let ch = h.channels as usize;
    let pixels = h.width as usize * h.height as usize;
    let spp = pixels * ch;
    let usable: Vec<usize> = situations
        .iter()
        .copied()
        .filter(|&i| {
            stats
                .get(i)
                .is_some_and(|st| !st.rejected && st.gain.is_finite() && st.gain > 0.0)
        })
        .collect();
    let threads = rayon::current_num_threads().max(1);
    let chunk = usable
        .len()
        .div_ceil(threads * CHUNKS_PER_THREAD)
        .max(MIN_CHUNK);
    let (w, h) = (h.width as usize, h.height as usize);
    let parts: Vec<(CoherentAccum, Option<Vec<PixelAccum>>)> = usable
        .par_chunks(chunk)
        .map(|chunk| {
            let mut acc = CoherentAccum::new(pixels);
            let mut smooth: Option<Vec<PixelAccum>> = smooth_scale.map(|_| {
                radii
                    .iter()
                    .map(|_| PixelAccum::new(pixels, rank))
                    .collect()
            });
            let (mut z, mut sz) = (Vec::new(), Vec::new());
            let mut decoded = vec![0f32; spp];
            let mut cache = PlaneCache::new();
            let mut warped = vec![0f32; spp];
            let mut valid = Vec::new();
            let mut plain = vec![0f32; spp];
            let mut valid_plain = Vec::new();
            let mut mean = vec![0f32; spp];
            let mut spread = vec![0f32; spp];
            let mut mean_spread = PlaneSpread::new(g, ctx.spread);
            let mut decode_warp = |j: usize, buf: &mut [f32]| -> Result<(), CompareError> {
                PlaneView::open(ctx.reader, j)?.decode_into(&mut decoded);
                ctx.wmap.warp_slice(&decoded, ch, buf);
                Ok(())
            };
            for &i in chunk {
                if cancelled() {
                    return Err(CompareError::Cancelled);
                }
                let recipe = ctx.blend.recipe(i);
                cache.blend_into(recipe, &mut warped, &mut decode_warp)?;
                ctx.wmap.validity(&warped, ch, &mut valid);
                g.mean_plane(i, &mut mean)?;
                mean_spread.spread(i, &mean, &mut spread)?;
                let gain = stats[i].gain as f32;
                if ctx.envelope && !recipe.is_single(i) {
                    cache.blend_into(&Recipe::single(i), &mut plain, &mut decode_warp)?;
                    ctx.wmap.validity(&plain, ch, &mut valid_plain);
                    for ((w, &p), &m) in warped.iter_mut().zip(&plain).zip(&mean) {
                        *w = envelope_value(p, *w, m * gain);
                    }
                    for (v, &vp) in valid.iter_mut().zip(&valid_plain) {
                        *v = *v && vp;
                    }
                }
                coherent::push_plane(
                    &mut acc,
                    &warped,
                    &valid,
                    Some(inside),
                    &mean,
                    &spread,
                    ch,
                    1.0 / gain,
                    ctx.lim.at(i),
                );
                if let (Some(sms), Some(scales)) = (smooth.as_mut(), smooth_scale) {
                    coherent::z_plane(
                        &warped,
                        &valid,
                        Some(inside),
                        &mean,
                        &spread,
                        ch,
                        1.0 / gain,
                        ctx.lim.at(i),
                        &mut z,
                    );
                    coherent::detrend_affine(&mut z, w, h);
                    for (r_idx, (&r, sm)) in radii.iter().zip(sms.iter_mut()).enumerate() {
                        let scale = scales.get(r_idx * n_sit + i).copied().unwrap_or(0.0);
                        if !(scale.is_finite() && scale > 0.0) {
                            continue;
                        }
                        coherent::smoothed_z(&z, w, h, r, &mut sz);
                        let inv = (1.0 / scale) as f32;
                        for (p, &v) in sz.iter().enumerate() {
                            if v.is_finite() {
                                sm.push(p, v * inv, i as u32, f32::INFINITY);
                            }
                        }
                    }
                }
            }
            Ok((acc, smooth))
        })
        .collect::<Result<_, CompareError>>()?;
    let mut acc = CoherentAccum::new(pixels);
    let mut smooth: Option<Vec<PixelAccum>> = None;
    for (a, sm) in &parts {
        acc.merge(a);
        if let Some(sm) = sm {
            match smooth.as_mut() {
                None => smooth = Some(sm.clone()),
                Some(x) => {
                    for (x, s) in x.iter_mut().zip(sm) {
                        x.merge(s);
                    }
                }
            }
        }
    }
    // The largest over the radii.
    let smooth = smooth.map(|accs| {
        let mut out = accs[0].scores();
        for a in &accs[1..] {
            for (o, v) in out.iter_mut().zip(a.scores()) {
                *o = o.max(v);
            }
        }
        out
    });
    Ok((acc, smooth))
}

/// A defect pixel of the second pass: its index, offset from the centroid
/// (y up) and its taps in the sample (`None`: outside).
type DefectPixel = (usize, [f64; 2], Option<PointTaps>);

fn angle_diff_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

fn check_compatible(
    golden: &GoldenModel,
    golden_dir: &Path,
    reader: &AbtfReader,
    sample: &Path,
) -> Result<(), CompareError> {
    let differs = |what: String| {
        Err(CompareError::Incompatible {
            sample: sample.to_path_buf(),
            golden: golden_dir.to_path_buf(),
            what,
        })
    };
    let (g, s) = (golden.header(), reader.header());
    if (g.width, g.height) != (s.width, s.height) {
        return differs(format!(
            "size {}x{} pixels, the golden model has {}x{}",
            s.width, s.height, g.width, g.height
        ));
    }
    if g.channels != s.channels {
        return differs(format!(
            "{} channels, the golden model has {}",
            s.channels, g.channels
        ));
    }
    if s.channels as usize > MAX_CHANNELS as usize {
        return differs(format!("{} channels (at most {MAX_CHANNELS})", s.channels));
    }
    let (a, b) = (s.situations.situations(), g.situations.situations());
    if a.len() != b.len() {
        return differs(format!(
            "{} lighting situations, the golden model has {}",
            a.len(),
            b.len()
        ));
    }
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if (x.theta_deg - y.theta_deg).abs() > ANGLE_TOL_DEG
            || angle_diff_deg(x.phi_deg, y.phi_deg) > ANGLE_TOL_DEG
        {
            return differs(format!(
                "situation {i} is (theta {}, phi {}) deg, the golden model has (theta {}, phi {}) deg",
                x.theta_deg, x.phi_deg, y.theta_deg, y.phi_deg
            ));
        }
    }
    let rel = (s.mm_per_px - g.mm_per_px).abs() / g.mm_per_px.abs().max(f64::MIN_POSITIVE);
    if rel.is_nan() || rel > MM_PER_PX_REL_TOL {
        return differs(format!(
            "pixel pitch {} mm/px, the golden model has {}",
            s.mm_per_px, g.mm_per_px
        ));
    }
    Ok(())
}

fn collect_warnings(
    golden: &GoldenModel,
    reader: &AbtfReader,
    profile: &Profile,
    warnings: &mut Vec<String>,
) {
    let sample_profile = &reader.header().metadata.profile;
    if sample_profile != golden.profile_name() {
        warnings.push(format!(
            "{}: scanned with profile {sample_profile:?}, the golden model with {:?}",
            reader.path().display(),
            golden.profile_name()
        ));
    }
    // A model built from captures without a profile carries its own
    // settings; the profile compare inspects with is then made from them.
    if profile.name != golden.profile_name() && !golden.profile_name().is_empty() {
        warnings.push(format!(
            "inspection profile {:?} is not the golden model's profile {:?}",
            profile.name,
            golden.profile_name()
        ));
    }
    let (pe, ge) = (
        profile.acquisition.exposure_s,
        golden.noise_model().exposure_s,
    );
    if (pe - ge).abs() > 1e-9 * ge.abs() && golden.info().plane_gain.is_none() {
        warnings.push(format!(
            "profile exposure_s {pe} differs from the golden model's {ge}; saturation is judged with the profile's"
        ));
    }
    let rel = (profile.rig.mm_per_px - golden.header().mm_per_px).abs() / golden.header().mm_per_px;
    if rel > MM_PER_PX_REL_TOL {
        warnings.push(format!(
            "profile rig.mm_per_px {} differs from the ABTF's {}; areas use the ABTF's",
            profile.rig.mm_per_px,
            golden.header().mm_per_px
        ));
    }
    if golden.count() == 1 {
        warnings.push(
            "the golden model holds one part: its spread is the noise model's floor only".into(),
        );
    }
    for w in &golden.info().warnings {
        warnings.push(format!("golden model: {w}"));
    }
}

/// Where the thresholds of a comparison came from (`summary.json` →
/// `thresholds.source`).
pub fn threshold_source(profile: &Profile, golden: &GoldenModel) -> String {
    let i = &profile.inspection;
    match (&golden.info().thresholds, i.explicit_thresholds) {
        (_, true) => format!("profile {} (explicit)", profile.name),
        (Some(c), false) => format!(
            "calibrated: {} over {} golden parts, false-reject rate {} per part",
            c.method, c.parts, c.false_reject_rate
        ),
        (None, false) => format!(
            "profile {} defaults (the golden model is not calibrated)",
            profile.name
        ),
    }
}

/// The inspection settings a comparison uses: the profile's, with the
/// golden model's calibrated thresholds unless the profile sets its own.
pub fn effective_settings(profile: &Profile, golden: &GoldenModel) -> InspectionSettings {
    let mut s = profile.inspection.clone();
    if let (Some(c), false) = (&golden.info().thresholds, s.explicit_thresholds) {
        s.threshold_high = c.threshold_high;
        s.threshold_low = c.threshold_low;
    }
    s
}

/// Degrees by which a sample's rotation may lie outside the rotations of
/// the golden parts before a warning (and, by default, azimuth
/// compensation).
pub const ROTATION_SPAN_MARGIN_DEG: f64 = 1.0;

/// The rotations [lo, hi] the golden model's parts lay at, as far as its
/// spread is concerned: each part's registered rotation less the azimuth
/// compensation it had (a compensated part stands for the reference's
/// azimuths). The reference counts, at 0.
pub fn golden_rotation_range(golden: &GoldenModel) -> [f64; 2] {
    let (lo, hi) = golden
        .parts()
        .iter()
        .map(|p| p.golden_from_sample.rotation_deg - p.azimuth_compensation_deg)
        .filter(|r| r.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
            (lo.min(r), hi.max(r))
        });
    if lo <= hi { [lo, hi] } else { [0.0, 0.0] }
}

/// The recipe of sample planes for each golden situation and its summary:
/// compensation by `mode` where the sample's table is a grid, else plane i
/// for situation i.
fn azimuth_blend(
    reader: &AbtfReader,
    gfs: &Rigid,
    golden_range: [f64; 2],
    mode: AzimuthCompensation,
    value: AzimuthValue,
) -> (AzimuthBlend, AzimuthSummary) {
    let table = &reader.header().situations;
    let n = table.len();
    let step = table.grid().map_or(0.0, max_phi_step_deg);
    let covered = [
        golden_range[0] - ROTATION_SPAN_MARGIN_DEG,
        golden_range[1] + ROTATION_SPAN_MARGIN_DEG,
    ];
    let summary = |blend: &AzimuthBlend, shift: f64, note: &str| AzimuthSummary {
        mode: mode.name(),
        value: value.name(),
        applied: !blend.is_identity(),
        shift_deg: if blend.is_identity() { 0.0 } else { shift },
        golden_rotation_range_deg: golden_range,
        covered_rotation_range_deg: covered,
        phi_step_deg: step,
        compensated_situations: blend.compensated(),
        situations: n,
        note: note.into(),
    };
    let (blend, shift, note) = match mode.shift_for(gfs.rotation_deg, covered) {
        None => (None, 0.0, "compensation is off"),
        Some(shift) => match AzimuthBlend::new(table, shift) {
            Some(b) => (Some(b), shift, ""),
            None if table.grid().is_none() => (
                None,
                0.0,
                "the situation table is not a grid: no phi rings to interpolate along",
            ),
            None => (None, 0.0, "the situation grid has a single phi"),
        },
    };
    let note = match &blend {
        Some(b) if b.is_identity() && mode == AzimuthCompensation::OutsideGolden => {
            "the sample's rotation lies within the rotations the golden parts' spread covers"
        }
        Some(b) if b.is_identity() => "no azimuth shift",
        _ => note,
    };
    let blend = blend.unwrap_or_else(|| AzimuthBlend::identity(n));
    let s = summary(&blend, shift, note);
    (blend, s)
}

/// A part placed turned by ψ sees every lighting azimuth shifted by ψ in
/// its own frame. Without compensation the golden spread only covers the
/// rotations its parts had: measured on the virtual rig (default profile,
/// brushed steel), a sample turned 2° beyond the golden parts showed large
/// faint regions (scores 6-15), one turned 4.1° (1.8° beyond) a false
/// region of 44 mm² with peak score 1156. The envelope compensation removes
/// most of it (that sample: the scratch and the dent, and two faint regions
/// of 3.7 and 1.0 mm², peaks 9.8 and 6.6), but where the φ grid does not
/// resolve the response (brushed steel's narrow highlights, a few degrees
/// wide against a 15° step) only the golden parts' rotations help, whatever
/// ψ is relative to the step. So the warning stays, and says whether the
/// azimuth was compensated.
fn azimuth_warning(gfs: &Rigid, azimuth: &AzimuthSummary, warnings: &mut Vec<String>) {
    let [lo, hi] = azimuth.golden_rotation_range_deg;
    let [clo, chi] = azimuth.covered_rotation_range_deg;
    let r = gfs.rotation_deg;
    if (clo..=chi).contains(&r) {
        return;
    }
    let what = if azimuth.applied {
        format!(
            "its lighting azimuth is compensated by {:.2} deg by interpolating over phi (step {:.1} deg), which cannot resolve narrow highlights",
            azimuth.shift_deg, azimuth.phi_step_deg
        )
    } else {
        format!("its lighting azimuth is not compensated ({})", azimuth.note)
    };
    warnings.push(format!(
        "the sample is turned {r:.2} deg relative to the golden reference, outside the golden parts' range [{lo:.2}, {hi:.2}] deg, and {what}; anisotropic materials may show false regions (add good parts that cover the placement tolerance)"
    ));
}

/// Per-defect sums of one situation.
#[derive(Debug, Clone, Copy, Default)]
struct RespAcc {
    sum_z: f64,
    sum_abs: f64,
    /// Σ z·d over the defect (d = pixel − centroid, y up).
    sum_zd: [f64; 2],
    n: u32,
    over_low: u32,
}

/// Second pass: per situation and defect, the response sums, from the
/// planes' stored bytes at the defect pixels only.
#[allow(clippy::too_many_arguments, reason = "the pass's shared inputs")]
fn angular_responses(
    golden: &GoldenModel,
    reader: &AbtfReader,
    spread: &SpreadModel,
    regions: &[defects::Region],
    gfs: &Rigid,
    method: Resample,
    blend: &AzimuthBlend,
    envelope: bool,
    lim: &PlaneLimits,
    low: f32,
    stats: &[SituationScore],
) -> Result<Vec<Vec<ResponseSample>>, CompareError> {
    let table = golden.header().situations.situations();
    if regions.is_empty() {
        return Ok(Vec::new());
    }
    let h = golden.header();
    let (w, ch) = (h.width as usize, h.channels as usize);
    let pw = PointWarp::new(gfs, h.width, h.height, method);
    // Per defect pixel: index, offset from the centroid (y up) and its taps
    // in the sample (None: outside), computed once for every situation.
    let geo: Vec<Vec<DefectPixel>> = regions
        .iter()
        .map(|r| {
            r.pixels
                .iter()
                .map(|&p| {
                    let p = p as usize;
                    let (x, y) = (p % w, p / w);
                    let d = [x as f64 - r.centroid[0], r.centroid[1] - y as f64];
                    (p, d, pw.taps(x, y))
                })
                .collect()
        })
        .collect();
    // The sample pixels the taps read, each once: per situation only
    // these values are read from the stored bytes, and the taps point into
    // them.
    let mut uniq: Vec<u32> = geo
        .iter()
        .flatten()
        .filter_map(|g| g.2)
        .flat_map(|t| match t {
            PointTaps::Nearest(i) => vec![i],
            PointTaps::Bilinear { a, b, c, d, .. } => vec![a, b, c, d],
        })
        .collect();
    uniq.sort_unstable();
    uniq.dedup();
    let slot = |i: u32| uniq.binary_search(&i).unwrap_or(0) as u32;
    let geo: Vec<Vec<DefectPixel>> = geo
        .into_iter()
        .map(|px| {
            px.into_iter()
                .map(|(p, d, t)| {
                    let t = t.map(|t| match t {
                        PointTaps::Nearest(i) => PointTaps::Nearest(slot(i)),
                        PointTaps::Bilinear { a, b, c, d, tx, ty } => PointTaps::Bilinear {
                            a: slot(a),
                            b: slot(b),
                            c: slot(c),
                            d: slot(d),
                            tx,
                            ty,
                        },
                    });
                    (p, d, t)
                })
                .collect()
        })
        .collect();
    let len = uniq.len() * ch;
    let per_situation: Vec<Vec<RespAcc>> = (0..table.len())
        .into_par_iter()
        .map_init(
            || (Vec::<Vec<f32>>::new(), Vec::new(), Vec::new()),
            |(bufs, mean_buf, spread_buf), i| {
                let mut accs = vec![RespAcc::default(); regions.len()];
                if stats
                    .get(i)
                    .is_none_or(|s| s.rejected || s.pass == ScorePass::Skipped)
                    || len == 0
                {
                    return Ok(accs);
                }
                let inv_gain = (1.0 / stats[i].gain) as f32;
                let gain = stats[i].gain as f32;
                // The same values as the scoring pass: the blend of sample
                // planes and, for the envelope, the plane itself.
                let recipe = blend.recipe(i);
                let with_plain = envelope && !recipe.is_single(i);
                let planes: Vec<usize> = recipe
                    .planes()
                    .iter()
                    .copied()
                    .chain(with_plain.then_some(i))
                    .collect();
                bufs.resize_with(planes.len(), Vec::new);
                for (buf, &j) in bufs.iter_mut().zip(&planes) {
                    buf.resize(len, 0.0);
                    let view = PlaneView::open(reader, j)?;
                    for (v, &u) in buf.chunks_exact_mut(ch).zip(&uniq) {
                        for (k, x) in v.iter_mut().enumerate() {
                            *x = view.get(u as usize * ch + k);
                        }
                    }
                }
                let mean = golden_plane(golden.mean_reader(), i, mean_buf)?;
                // The stored spread, or M2 and its summed-area tables (the
                // pooled spread needs whole windows, and one pass over the
                // plane is cheaper than summing a window per defect pixel).
                let sd_plane = match golden.spread_reader() {
                    Some(r) => Some(golden_plane(r, i, spread_buf)?),
                    None => None,
                };
                let m2v = match sd_plane {
                    Some(_) => None,
                    None => Some(PlaneView::open(golden.m2_reader(), i)?),
                };
                let mut tables: Vec<Vec<f64>> = vec![Vec::new(); ch];
                if let Some(m2v) = &m2v {
                    for (k, t) in tables.iter_mut().enumerate() {
                        spread.m2_table(k, |j| m2v.get(j), t);
                    }
                }
                let np = recipe.planes().len();
                let (mut s, mut m, mut sd) = ([0f32; 4], [0f32; 4], [0f32; 4]);
                for (acc, pixels) in accs.iter_mut().zip(&geo) {
                    'pixel: for &(p, d, taps) in pixels {
                        let Some(taps) = taps else {
                            continue 'pixel;
                        };
                        for k in 0..ch {
                            // Each plane warped, then blended (the first
                            // pass's order of operations, bit for bit).
                            let at = |q: usize| {
                                let b = &bufs[q];
                                taps.value(|j| b[j * ch + k])
                            };
                            let v = recipe.value(at);
                            m[k] = stored_f32(mean[p * ch + k]);
                            s[k] = if with_plain {
                                envelope_value(at(np), v, m[k] * gain)
                            } else {
                                v
                            };
                            sd[k] = match (sd_plane, &m2v) {
                                (Some(v), _) => stored_f32(v[p * ch + k]),
                                (None, Some(m2v)) => spread.spread_at_with(
                                    p,
                                    m[k],
                                    m2v.get(p * ch + k),
                                    &tables[k],
                                    golden.info().floor_coefficients(i, k),
                                    misregistration_var_at(
                                        |j| stored_f32(mean[j]),
                                        w,
                                        h.height as usize,
                                        ch,
                                        p,
                                        k,
                                    ),
                                ),
                                (None, None) => continue 'pixel,
                            };
                        }
                        if let Ok(z) = pixel_z(&s[..ch], &m[..ch], &sd[..ch], inv_gain, lim.at(i)) {
                            let zf = f64::from(z);
                            acc.sum_z += zf;
                            acc.sum_abs += zf.abs();
                            acc.sum_zd[0] += zf * d[0];
                            acc.sum_zd[1] += zf * d[1];
                            acc.n += 1;
                            if z.abs() > low {
                                acc.over_low += 1;
                            }
                        }
                    }
                }
                Ok(accs)
            },
        )
        .collect::<Result<_, CompareError>>()?;
    Ok(regions
        .iter()
        .enumerate()
        .map(|(k, r)| {
            let [sxx, sxy, syy] = r.moments;
            let area = r.area_px() as f64;
            per_situation
                .iter()
                .zip(table)
                .map(|(accs, sit)| {
                    let a = accs[k];
                    let n = f64::from(a.n.max(1));
                    let (sp, cp) = sit.phi_deg.to_radians().sin_cos();
                    let ramp2 = cp * cp * sxx + 2.0 * cp * sp * sxy + sp * sp * syy;
                    let denom = (area * ramp2).sqrt();
                    let proj = cp * a.sum_zd[0] + sp * a.sum_zd[1];
                    ResponseSample {
                        theta_deg: sit.theta_deg,
                        phi_deg: sit.phi_deg,
                        mean_z: (a.sum_z / n) as f32,
                        mean_abs_z: (a.sum_abs / n) as f32,
                        dipole_z: if denom > 0.0 && a.n > 0 {
                            (proj / denom * (area / n)) as f32
                        } else {
                            0.0
                        },
                        scored_px: a.n,
                        over_low_px: a.over_low,
                    }
                })
                .collect()
        })
        .collect())
}

fn unreliable_counts(
    situations: &[SituationResult],
    acc: &PixelAccum,
    pixels: usize,
    ch: usize,
) -> Unreliable {
    // Skipped situations (not in the selected subset) were never looked at:
    // they count neither as scored nor as invalid.
    let looked_at = situations
        .iter()
        .filter(|s| s.score.pass != ScorePass::Skipped)
        .count();
    let mut u = Unreliable {
        total: (pixels * looked_at) as u64,
        sample_values: (pixels * ch * looked_at) as u64,
        ..Unreliable::default()
    };
    // Every value of a rejected situation is invalid; elsewhere the
    // non-finite ones.
    let mut invalid_values = 0u64;
    for (i, s) in situations.iter().enumerate() {
        let c = &s.score;
        if c.pass == ScorePass::Skipped {
            continue;
        }
        u.scored += c.scored_px;
        u.outside += c.outside_px;
        u.non_finite += c.non_finite_px;
        u.saturated += c.saturated_px;
        u.dark += c.dark_px;
        u.non_finite_values += c.non_finite_values;
        if c.rejected {
            u.rejected += pixels as u64;
            u.rejected_situations.push(i);
        } else {
            invalid_values += c.non_finite_values;
        }
    }
    u.unscored_px = acc.scored().iter().filter(|&&n| n == 0).count() as u64;
    invalid_values += u.rejected * ch as u64;
    u.invalid_fraction = if u.sample_values == 0 {
        0.0
    } else {
        invalid_values as f64 / u.sample_values as f64
    };
    u
}
