//! The parts every detection knob is measured on, scanned once.
//!
//! Why scan once and build many times: the knobs that change how an ABTF is
//! stored (sample type) or judged (situation subsets, coarse-to-fine, the
//! number of golden parts) must be compared on the *same* parts, or the
//! differences between settings drown in the differences between parts.
//! The virtual rig is deterministic per seed, but rendering a scan costs
//! far more than building or comparing it, so each part's frames are
//! rendered once into memory ([`CachedFrames`]), every sample type is built
//! from them, and the frames are dropped before the next part.
//!
//! The plan (which parts, which seeds, which defects) is `eval`'s
//! ([`crate::eval::plan::plan_material`]), so a bench part with the same
//! seed is the eval part of the same name. Truth in the golden frame is
//! made as `eval` makes it: the same defects on a twin rig placed like the
//! golden reference part.

use super::BenchError;
use super::table::median;
use crate::abtf::SampleType;
use crate::build::{BuildOptions, build_abtf};
use crate::eval::metrics::{auroc, match_detections};
use crate::eval::plan::{PartPlan, PlanCounts, plan_material};
use crate::image_buf::ImageF32;
use crate::inspect::{CompareError, CompareOptions, CompareResult, Verdict, compare};
use crate::profile::Profile;
use crate::rig::sim::{DefectKind, Placement, Severity, SimRig};
use crate::rig::{CaptureGeometry, FrameInfo, FrameSource, RigError};
use image::GrayImage;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Every frame of a source, loaded once (in parallel) and served from
/// memory.
pub struct CachedFrames {
    geometry: CaptureGeometry,
    frames: Vec<FrameInfo>,
    images: Vec<ImageF32>,
    describe: String,
}

impl CachedFrames {
    /// Load all frames of `source`.
    pub fn load(source: &dyn FrameSource) -> Result<Self, RigError> {
        let n = source.frames().len();
        let images = (0..n)
            .into_par_iter()
            .map(|i| source.load(i))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            geometry: source.geometry().clone(),
            frames: source.frames().to_vec(),
            images,
            describe: source.describe(),
        })
    }

    /// The loaded frames, in frame order.
    pub fn images(&self) -> &[ImageF32] {
        &self.images
    }
}

impl FrameSource for CachedFrames {
    fn geometry(&self) -> &CaptureGeometry {
        &self.geometry
    }

    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        self.images.get(index).cloned().ok_or_else(|| {
            RigError::Other(format!(
                "frame index {index} out of range ({} frames)",
                self.images.len()
            ))
        })
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }
}

/// One ABTF of a part.
#[derive(Debug, Clone, PartialEq)]
pub struct PartFile {
    pub sample_type: SampleType,
    pub path: PathBuf,
    pub bytes: u64,
    /// Wall time of `build_abtf` from the cached frames.
    pub build_s: f64,
}

/// A scanned part and its builds.
#[derive(Debug, Clone)]
pub struct ScannedPart {
    pub plan: PartPlan,
    pub placement: Placement,
    /// The defects in the golden frame (255 = defect; all 0 for good parts
    /// and golden parts).
    pub truth: GrayImage,
    pub files: Vec<PartFile>,
    /// Wall time of rendering the frames.
    pub scan_s: f64,
}

impl ScannedPart {
    /// The ABTF of `t`.
    pub fn file(&self, t: SampleType) -> Option<&PartFile> {
        self.files.iter().find(|f| f.sample_type == t)
    }

    pub fn is_defective(&self) -> bool {
        self.plan.defect.is_some()
    }
}

/// The parts of one material: the golden candidates (the first is the
/// reference) and the test parts.
#[derive(Debug, Clone)]
pub struct PartSet {
    pub material: String,
    /// The profile with `sim.material` set to the material.
    pub profile: Profile,
    pub golden: Vec<ScannedPart>,
    pub tests: Vec<ScannedPart>,
}

/// What to scan per material.
#[derive(Debug, Clone)]
pub struct PartCounts {
    pub classes: Vec<DefectKind>,
    pub severities: Vec<Severity>,
    pub per_cell: usize,
    pub good: usize,
    pub golden: usize,
}

/// Scan the parts of `material` into `dir` and build each as every type in
/// `types`. Parts are scanned one after another (each scan and build is
/// parallel inside), so at most one part's frames are in memory.
pub fn scan_material(
    base: &Profile,
    material: &str,
    seed: u64,
    counts: &PartCounts,
    types: &[SampleType],
    dir: &Path,
    progress: &dyn Fn(&str),
) -> Result<PartSet, BenchError> {
    let mut profile = base.clone();
    profile.sim.material = material.to_string();
    std::fs::create_dir_all(dir).map_err(super::io_err(dir))?;
    let plan = plan_material(
        &profile,
        material,
        seed,
        &counts.classes,
        &counts.severities,
        PlanCounts {
            per_cell: counts.per_cell,
            good: counts.good,
            golden: counts.golden,
        },
    );
    let (w, h) = (profile.rig.roi.width, profile.rig.roi.height);
    let mut golden = Vec::with_capacity(plan.golden.len());
    let mut reference: Option<Placement> = None;
    for p in &plan.golden {
        let part = scan_part(&profile, p, types, dir, None, (w, h))?;
        reference.get_or_insert(part.placement);
        progress(&format!("scanned {} ({:.1} s)", p.id, part.scan_s));
        golden.push(part);
    }
    let reference = reference.unwrap_or_default();
    let mut tests = Vec::with_capacity(plan.tests.len());
    for p in &plan.tests {
        let part = scan_part(&profile, p, types, dir, Some(reference), (w, h))?;
        progress(&format!("scanned {} ({:.1} s)", p.id, part.scan_s));
        tests.push(part);
    }
    Ok(PartSet {
        material: material.to_string(),
        profile,
        golden,
        tests,
    })
}

fn scan_part(
    profile: &Profile,
    p: &PartPlan,
    types: &[SampleType],
    dir: &Path,
    reference: Option<Placement>,
    (w, h): (u32, u32),
) -> Result<ScannedPart, BenchError> {
    let t = Instant::now();
    let rig = SimRig::new(profile, &p.id, p.seed, p.defect.iter().cloned().collect())?;
    let frames = CachedFrames::load(&rig)?;
    let scan_s = t.elapsed().as_secs_f64();
    let mut files = Vec::with_capacity(types.len());
    for &st in types {
        let path = dir.join(format!("{}.{}.abtf", p.id, st.name()));
        let bo = BuildOptions {
            sample_type: st,
            resample: profile.acquisition.resample,
            profile_name: profile.name.clone(),
            ..BuildOptions::default()
        };
        let t = Instant::now();
        let report = build_abtf(&frames, &bo, &path).map_err(|source| BenchError::Build {
            path: path.clone(),
            source: Box::new(source),
        })?;
        files.push(PartFile {
            sample_type: st,
            path,
            bytes: report.bytes,
            build_s: t.elapsed().as_secs_f64(),
        });
    }
    let truth = match (reference, rig.defects().is_empty()) {
        (Some(r), false) => SimRig::new(profile, "truth", rig.seed(), rig.defects().to_vec())?
            .with_placement(r)
            .truth_mask(),
        _ => GrayImage::new(w, h),
    };
    Ok(ScannedPart {
        plan: p.clone(),
        placement: rig.placement(),
        truth,
        files,
        scan_s,
    })
}

/// How `compare` judged one test part.
#[derive(Debug, Clone, PartialEq)]
pub struct Judgement {
    pub defective: bool,
    /// `None` when the part could not be registered (an inspection error:
    /// counted as rejected and, if defective, as missed).
    pub verdict: Option<Verdict>,
    pub found: bool,
    pub false_detections: usize,
    /// Largest anomaly score of the part.
    pub peak_score: f32,
    /// Wall time of `compare`.
    pub seconds: f64,
    /// `compare`'s own stage times.
    pub deviation_s: f64,
    /// Situations scored in full plus in tiles.
    pub situations_scored: usize,
    pub error: Option<String>,
}

/// Per-pixel scores of the judged parts for the pixel AUROC: positives are
/// truth pixels of defective parts, negatives every other pixel.
#[derive(Debug, Clone, Default)]
pub struct PixelScores {
    pub positives: Vec<f32>,
    pub negatives: Vec<f32>,
}

/// Compare `sample` (of `part`) against `golden_dir`; the results folder is
/// written under `work` and removed again.
pub fn judge(
    golden_dir: &Path,
    part: &ScannedPart,
    sample: &Path,
    profile: &Profile,
    opts: &CompareOptions,
    work: &Path,
    pixels: &mut PixelScores,
) -> Result<Judgement, BenchError> {
    let out = work.join(format!("cmp-{}-{}", part.plan.id, super::unique_suffix()));
    let t = Instant::now();
    let r = compare(golden_dir, sample, profile, &out, opts);
    let seconds = t.elapsed().as_secs_f64();
    let defective = part.is_defective();
    let j = match r {
        Err(CompareError::Registration { source, .. }) => Judgement {
            defective,
            verdict: None,
            found: false,
            false_detections: 0,
            peak_score: 0.0,
            seconds,
            deviation_s: 0.0,
            situations_scored: 0,
            error: Some(format!("registration failed: {source}")),
        },
        Err(e) => {
            super::remove_dir(&out)?;
            return Err(e.into());
        }
        Ok(r) => {
            let j = judgement_of(&r, part, seconds);
            collect_pixels(&r, part, pixels);
            j
        }
    };
    super::remove_dir(&out)?;
    Ok(j)
}

fn judgement_of(r: &CompareResult, part: &ScannedPart, seconds: f64) -> Judgement {
    let dets: Vec<&[u32]> = r.defects.iter().map(|d| d.pixels.as_slice()).collect();
    let m = match_detections(&part.truth, &dets);
    Judgement {
        defective: part.is_defective(),
        verdict: Some(r.verdict),
        found: m.found,
        false_detections: m.false_detections,
        peak_score: r.anomaly.data.iter().copied().fold(0.0, f32::max),
        seconds,
        deviation_s: r.timings.deviation_s,
        situations_scored: r.selection.full + r.selection.tiles,
        error: None,
    }
}

fn collect_pixels(r: &CompareResult, part: &ScannedPart, px: &mut PixelScores) {
    let truth = part.truth.as_raw();
    for (i, &a) in r.anomaly.data.iter().enumerate() {
        if truth.get(i).is_some_and(|&t| t != 0) {
            px.positives.push(a);
        } else {
            px.negatives.push(a);
        }
    }
}

/// Detection metrics over a set of judgements.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DetectionSummary {
    pub defective: usize,
    pub found: usize,
    pub good: usize,
    /// Good parts not passed (failed or not inspectable).
    pub false_rejects: usize,
    pub false_defects_good: usize,
    pub errors: usize,
    pub pixel_auroc: Option<f64>,
    pub compare_median_s: Option<f64>,
    pub deviation_median_s: Option<f64>,
    /// Mean over good parts of their largest anomaly score.
    pub good_peak_mean: Option<f64>,
    pub situations_scored: usize,
}

impl DetectionSummary {
    pub fn of(js: &[Judgement], px: &PixelScores) -> Self {
        let defective = js.iter().filter(|j| j.defective).count();
        let good: Vec<&Judgement> = js.iter().filter(|j| !j.defective).collect();
        let times: Vec<f64> = js.iter().map(|j| j.seconds).collect();
        let dev: Vec<f64> = js
            .iter()
            .filter(|j| j.error.is_none())
            .map(|j| j.deviation_s)
            .collect();
        let peaks: Vec<f64> = good
            .iter()
            .filter(|j| j.error.is_none())
            .map(|j| f64::from(j.peak_score))
            .collect();
        Self {
            defective,
            found: js.iter().filter(|j| j.defective && j.found).count(),
            good: good.len(),
            false_rejects: good
                .iter()
                .filter(|j| j.verdict != Some(Verdict::Pass))
                .count(),
            false_defects_good: good.iter().map(|j| j.false_detections).sum(),
            errors: js.iter().filter(|j| j.error.is_some()).count(),
            pixel_auroc: auroc(&px.positives, &px.negatives),
            compare_median_s: median(&times),
            deviation_median_s: median(&dev),
            good_peak_mean: (!peaks.is_empty())
                .then(|| peaks.iter().sum::<f64>() / peaks.len() as f64),
            situations_scored: js.iter().map(|j| j.situations_scored).max().unwrap_or(0),
        }
    }

    /// Found defects over defective parts.
    pub fn recall(&self) -> Option<f64> {
        (self.defective > 0).then(|| self.found as f64 / self.defective as f64)
    }

    pub fn false_reject_rate(&self) -> Option<f64> {
        (self.good > 0).then(|| self.false_rejects as f64 / self.good as f64)
    }

    pub fn false_defects_per_good_part(&self) -> Option<f64> {
        (self.good > 0).then(|| self.false_defects_good as f64 / self.good as f64)
    }

    /// (missed defective parts + rejected good parts) / all test parts: one
    /// lower-is-better number for the plots.
    pub fn detection_error(&self) -> Option<f64> {
        let n = self.defective + self.good;
        (n > 0).then(|| ((self.defective - self.found) + self.false_rejects) as f64 / n as f64)
    }
}

/// Build a golden model of `files` at `dir` (replacing one there) with the
/// options `compare` pairs with `profile`; returns the wall time.
pub fn build_golden_model(
    profile: &Profile,
    files: &[PathBuf],
    dir: &Path,
) -> Result<f64, BenchError> {
    let mut go = crate::golden::GoldenOptions::from_profile(profile);
    go.register = CompareOptions::from_profile(profile).register;
    go.replace = true;
    let t = Instant::now();
    crate::golden::build_golden(files, dir, &go)?;
    Ok(t.elapsed().as_secs_f64())
}

/// Judge every test part of `set` (as sample type `t`) against the golden
/// model at `golden`, with `opts`.
pub fn judge_all(
    set: &PartSet,
    golden: &Path,
    t: SampleType,
    opts: &CompareOptions,
    work: &Path,
) -> Result<(Vec<Judgement>, PixelScores), BenchError> {
    let mut px = PixelScores::default();
    let mut js = Vec::with_capacity(set.tests.len());
    for part in &set.tests {
        let Some(f) = part.file(t) else {
            return Err(BenchError::Config(format!(
                "{}: no {} build",
                part.plan.id,
                t.name()
            )));
        };
        js.push(judge(
            golden,
            part,
            &f.path,
            &set.profile,
            opts,
            work,
            &mut px,
        )?);
    }
    Ok((js, px))
}

/// The golden candidates' files of type `t`, the first `n`.
pub fn golden_files(set: &PartSet, t: SampleType, n: usize) -> Vec<PathBuf> {
    set.golden
        .iter()
        .take(n)
        .filter_map(|p| p.file(t).map(|f| f.path.clone()))
        .collect()
}
