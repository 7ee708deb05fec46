//! Accuracy benchmark of the inspection on the virtual rig (issue 3, item
//! 10): `abtf-inspect eval`.
//!
//! Why a benchmark on the virtual rig: it knows the truth. Every part's
//! defect mask and placement are known exactly, so detection can be scored
//! per pixel (AUROC, PRO) and per defect (recall), and good parts show what
//! the placement error, LED drift and sensor noise of the profile cost in
//! false defects and false rejects. And it answers the product's question:
//! what the hemisphere of lighting situations buys over one image. So the
//! same parts are judged three ways with the same registration, golden
//! parts, spread model and segmentation ([`baselines`]): the multi-light
//! `inspect::compare` and two single-image baselines (the top light, the
//! mean over all lights).
//!
//! The flow per material: scan the golden parts, build the golden model
//! (`golden::build_golden`, registered as `compare` registers), build the
//! baselines' one-image golden models from the same parts and transforms,
//! then scan every test part, compare it, score it with both baselines and
//! match the detections against the truth mapped into the golden frame
//! through the **true** transform (the placements of the sample and of the
//! golden reference part are known): a registration error then costs the
//! methods accuracy instead of moving the truth along with it. Metrics are
//! pooled over the parts of a material, class and severity ([`table`];
//! definitions in [`metrics`] and `docs/eval.md`).
//!
//! Reproducible from the seed: every part's seed is a hash of the benchmark
//! seed and what the part is ([`plan`]), the virtual rig is deterministic
//! per seed, and the results are gathered in plan order whatever ran in
//! parallel.

pub mod baselines;
pub mod maps;
pub mod metrics;
pub mod plan;
pub mod table;
pub mod unseen;
pub mod variants;

use crate::abtf::{AbtfError, AbtfReader};
use crate::build::{BuildError, BuildOptions, build_abtf};
use crate::golden::{GoldenError, GoldenModel, GoldenOptions, build_golden};
use crate::inspect::defects::segment;
use crate::inspect::{CompareError, CompareOptions, Rigid, Verdict, compare};
use crate::profile::{MATERIALS, Profile, ProfileError};
use crate::rig::RigError;
use crate::rig::sim::{DefectKind, Placement, Severity, SimRig};
use baselines::{Baseline, BaselineGolden, baseline_images};
use image::GrayImage;
use plan::{PartPlan, PlanCounts, plan_material, severity_from_name, severity_name};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;
pub use table::MetricsRow;

/// The materials of the full benchmark: a near-mirror anisotropic metal,
/// a glossy dielectric and a rough fabric.
pub const DEFAULT_MATERIALS: [&str; 3] = ["brushed-steel", "coated-plastic", "woven-textile"];

/// The methods every part is judged by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Method {
    /// `inspect::compare`: every lighting situation.
    MultiLight,
    /// Baseline (a): the image under the top light.
    TopLight,
    /// Baseline (b): the mean image over all situations.
    MeanImage,
}

impl Method {
    pub const ALL: [Method; 3] = [Method::MultiLight, Method::TopLight, Method::MeanImage];

    pub fn name(self) -> &'static str {
        match self {
            Method::MultiLight => "multi-light",
            Method::TopLight => Baseline::TopLight.name(),
            Method::MeanImage => Baseline::MeanImage.name(),
        }
    }

    /// Index into per-method arrays (the order of [`Method::ALL`]).
    pub fn index(self) -> usize {
        match self {
            Method::MultiLight => 0,
            Method::TopLight => 1,
            Method::MeanImage => 2,
        }
    }

    fn baseline(self) -> Option<Baseline> {
        match self {
            Method::MultiLight => None,
            Method::TopLight => Some(Baseline::TopLight),
            Method::MeanImage => Some(Baseline::MeanImage),
        }
    }
}

/// Which anomaly maps to write as PNGs (`maps/<part>.png`, see [`maps`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum MapPolicy {
    None,
    /// Parts where the multi-light method missed the defect, reported a
    /// false defect or rejected a good part.
    Misses,
    /// Every test part.
    All,
}

/// What to run.
#[derive(Debug, Clone)]
pub struct EvalConfig {
    /// Geometry, acquisition, nuisances and inspection settings; `sim.material`
    /// is replaced by each of `materials`.
    pub profile: Profile,
    pub materials: Vec<String>,
    pub classes: Vec<DefectKind>,
    pub severities: Vec<Severity>,
    /// Defective parts per material, class and severity.
    pub parts_per_cell: usize,
    /// Good test parts per material.
    pub good_parts: usize,
    /// Good parts per material the golden model is built from.
    pub golden_parts: usize,
    pub seed: u64,
    /// Where metrics.csv, parts.csv, summary.md (and maps/) are written.
    pub out_dir: PathBuf,
    /// Run the parts of a material in parallel (each part's scan and compare
    /// are parallel inside either way).
    pub parallel_parts: bool,
    pub maps: MapPolicy,
    /// Keep the scanned ABTFs, golden models and compare folders
    /// (`work/`); by default they are removed at the end.
    pub keep_scans: bool,
    /// Diagnostic: override the registration's acceptance threshold
    /// (`RegisterOptions::min_ncc`, 0.5) for golden models and comparisons,
    /// to see what the parts it rejects would give.
    pub min_ncc: Option<f64>,
}

impl EvalConfig {
    /// The full benchmark with `profile`'s geometry: the default materials,
    /// all four classes × three severities, 10 parts per cell, 20 good test
    /// parts and 5 golden parts per material.
    pub fn full(profile: Profile, seed: u64, out_dir: PathBuf) -> Self {
        Self {
            profile,
            materials: DEFAULT_MATERIALS.iter().map(|s| s.to_string()).collect(),
            classes: DefectKind::ALL.to_vec(),
            severities: plan::SEVERITIES.to_vec(),
            parts_per_cell: 10,
            good_parts: 20,
            golden_parts: 5,
            seed,
            out_dir,
            parallel_parts: true,
            maps: MapPolicy::Misses,
            keep_scans: false,
            min_ncc: None,
        }
    }

    /// A smaller plan: one part per cell, 4 good test parts and 3 golden
    /// parts per material.
    pub fn quick(profile: Profile, seed: u64, out_dir: PathBuf) -> Self {
        Self {
            parts_per_cell: 1,
            good_parts: 4,
            golden_parts: 3,
            ..Self::full(profile, seed, out_dir)
        }
    }

    fn validate(&self) -> Result<(), EvalError> {
        if self.materials.is_empty() {
            return Err(EvalError::Config("no materials".into()));
        }
        for m in &self.materials {
            if !MATERIALS.contains(&m.as_str()) {
                return Err(EvalError::Config(format!(
                    "unknown material `{m}` (expected one of {})",
                    MATERIALS.join(", ")
                )));
            }
        }
        if self.golden_parts == 0 {
            return Err(EvalError::Config(
                "golden parts: 0 (a golden model needs at least one good part)".into(),
            ));
        }
        if self.good_parts == 0 {
            return Err(EvalError::Config(
                "good parts: 0 (false rejects and AUROC need good test parts)".into(),
            ));
        }
        if let Some(v) = self.min_ncc
            && !(v.is_finite() && (-1.0..=1.0).contains(&v))
        {
            return Err(EvalError::Config(format!(
                "min_ncc: {v} (expected a correlation in [-1, 1])"
            )));
        }
        let defective = self.parts_per_cell * self.classes.len() * self.severities.len();
        if defective == 0 {
            return Err(EvalError::Config(
                "no defective parts (give classes, severities and parts per cell > 0)".into(),
            ));
        }
        Ok(())
    }
}

/// Why the benchmark could not run; names the file or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("eval: {0}")]
    Config(String),
    #[error("{0}")]
    Profile(Box<ProfileError>),
    #[error("{0}")]
    Rig(Box<RigError>),
    #[error("{path}: {source}")]
    Build {
        path: PathBuf,
        source: Box<BuildError>,
    },
    #[error("{0}")]
    Golden(Box<GoldenError>),
    #[error("{0}")]
    Compare(Box<CompareError>),
    #[error("{0}")]
    Abtf(Box<AbtfError>),
    #[error("{path}: warping into the golden frame failed: {message}")]
    Warp { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: cannot write: {message}")]
    Write { path: PathBuf, message: String },
}

// The library errors are boxed: some are large, and an `EvalError` travels
// through every part's result.
macro_rules! boxed_from {
    ($($t:ty => $v:ident),*) => {$(
        impl From<$t> for EvalError {
            fn from(e: $t) -> Self {
                EvalError::$v(Box::new(e))
            }
        }
    )*};
}
boxed_from!(ProfileError => Profile, RigError => Rig, GoldenError => Golden,
    CompareError => Compare, AbtfError => Abtf);

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> EvalError + '_ {
    move |source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// One method's judgement of one part.
#[derive(Debug, Clone, PartialEq)]
pub struct MethodRecord {
    /// Largest anomaly score of the part.
    pub image_score: f32,
    /// Multi-light: `compare`'s verdict; baselines: fail on any detection
    /// (or an implausible gain).
    pub verdict: Verdict,
    pub detections: usize,
    /// The truth defect was found ([`metrics::match_detections`]).
    pub found: bool,
    pub best_overlap: f64,
    pub false_detections: usize,
}

/// One test part and what every method made of it.
#[derive(Debug, Clone, PartialEq)]
pub struct PartRecord {
    pub id: String,
    pub material: String,
    pub kind: Option<DefectKind>,
    pub severity: Option<Severity>,
    pub seed: u64,
    /// The defect as a `--defect` spec.
    pub defect: Option<String>,
    /// Truth pixels in the golden frame.
    pub truth_px: usize,
    /// The true placement of the sample relative to the golden reference
    /// (golden_from_sample).
    pub true_transform: Rigid,
    /// The transform `compare` registered (`None` without a registration).
    pub registered_transform: Option<Rigid>,
    /// Largest corner distance between the registered and the true
    /// transform, pixels (`None` without a registration).
    pub registration_error_px: Option<f64>,
    /// `compare` could not inspect the part (registration failed): no
    /// method judged it; it counts as rejected and, if defective, missed.
    pub error: Option<String>,
    /// Per method in [`Method::ALL`] order; empty on error.
    pub methods: Vec<MethodRecord>,
    /// Wall time of this part (scan, build, compare, baselines), seconds.
    pub seconds: f64,
}

/// Match one method's detections of a part against its truth and keep its
/// record and maps.
pub(crate) fn record_method(
    record: &mut PartRecord,
    px: &mut PartPixels,
    anomaly: Vec<f32>,
    dets: Vec<Vec<u32>>,
    verdict: Verdict,
) {
    let refs: Vec<&[u32]> = dets.iter().map(|d| d.as_slice()).collect();
    let mm = metrics::match_detections(&px.truth, &refs);
    record.methods.push(MethodRecord {
        image_score: anomaly.iter().copied().fold(0.0, f32::max),
        verdict,
        detections: dets.len(),
        found: mm.found,
        best_overlap: mm.best_overlap,
        false_detections: mm.false_detections,
    });
    px.anomaly.push(anomaly);
    px.detections.push(dets);
}

impl PartRecord {
    /// The record of planned part `p` before it is judged: `truth_px`
    /// truth pixels, the true golden-from-sample transform.
    pub fn planned(p: &PartPlan, truth_px: usize, true_transform: Rigid) -> Self {
        Self {
            id: p.id.clone(),
            material: p.material.clone(),
            kind: p.kind(),
            severity: p.severity(),
            seed: p.seed,
            defect: p.defect.as_ref().map(|d| d.to_string()),
            truth_px,
            true_transform,
            registered_transform: None,
            registration_error_px: None,
            error: None,
            methods: Vec::new(),
            seconds: 0.0,
        }
    }
}

/// Wall time of the stages, seconds (part stages summed over parts, which
/// may have run in parallel).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EvalTimings {
    pub total_s: f64,
    pub golden_s: f64,
    pub scan_s: f64,
    pub compare_s: f64,
    pub baselines_s: f64,
    pub metrics_s: f64,
}

/// What a benchmark run produced (also written to `out_dir`).
#[derive(Debug, Clone)]
pub struct EvalReport {
    pub out_dir: PathBuf,
    pub parts: Vec<PartRecord>,
    pub metrics: Vec<MetricsRow>,
    /// The contents of `summary.md`.
    pub summary: String,
    pub timings: EvalTimings,
    /// θ, φ of the top-light situation (baseline a).
    pub top_light_deg: [f64; 2],
    pub profile: String,
    pub situations: usize,
}

impl EvalReport {
    /// The metrics row of `method`, material, class and severity ("all"
    /// pools).
    pub fn row(
        &self,
        method: Method,
        material: &str,
        class: &str,
        severity: &str,
    ) -> Option<&MetricsRow> {
        self.metrics.iter().find(|r| {
            r.method == method
                && r.material == material
                && r.class == class
                && r.severity == severity
        })
    }
}

/// Progress of a run, for a front end. Sent from worker threads.
#[derive(Debug, Clone, PartialEq)]
pub enum EvalProgress {
    /// The golden model of a material is ready.
    Golden {
        material: String,
        parts: usize,
        seconds: f64,
    },
    /// A test part is done.
    Part {
        done: usize,
        total: usize,
        record: Box<PartRecord>,
    },
}

/// Run the benchmark of `cfg` and write its outputs.
pub fn run_eval(cfg: &EvalConfig) -> Result<EvalReport, EvalError> {
    run_eval_with_progress(cfg, &|_| {})
}

/// What the metrics need of a part beyond its record.
pub(crate) struct PartPixels {
    /// Per method, the anomaly score per golden pixel (empty on error).
    pub anomaly: Vec<Vec<f32>>,
    /// Per method, the detections' pixels (golden frame).
    pub detections: Vec<Vec<Vec<u32>>>,
    /// Connected truth regions, golden-frame pixel indices.
    pub regions: Vec<Vec<u32>>,
    /// Truth mask in the golden frame.
    pub truth: GrayImage,
}

/// The state shared by the parts of one material.
struct MaterialCtx<'a> {
    profile: Profile,
    golden_dir: PathBuf,
    baselines: Vec<BaselineGolden>,
    /// Placement of the golden reference part, and its part → ABTF map
    /// (the golden frame is the reference's ABTF frame).
    reference: Placement,
    reference_map: Rigid,
    work: PathBuf,
    cfg: &'a EvalConfig,
    maps_dir: PathBuf,
}

/// Stage times of one part.
#[derive(Debug, Clone, Copy, Default)]
struct PartTimes {
    scan: f64,
    compare: f64,
    baselines: f64,
}

/// [`run_eval`] reporting progress to `progress`.
pub fn run_eval_with_progress(
    cfg: &EvalConfig,
    progress: &(dyn Fn(&EvalProgress) + Sync),
) -> Result<EvalReport, EvalError> {
    let t0 = Instant::now();
    cfg.validate()?;
    let out = &cfg.out_dir;
    prepare_out_dir(out)?;
    let work = out.join("work");
    std::fs::create_dir_all(&work).map_err(io_err(&work))?;
    let maps_dir = out.join("maps");
    let mut timings = EvalTimings::default();
    let mut records = Vec::new();
    let mut pixels = Vec::new();
    let plans: Vec<_> = cfg
        .materials
        .iter()
        .map(|m| {
            plan_material(
                &cfg.profile,
                m,
                cfg.seed,
                &cfg.classes,
                &cfg.severities,
                PlanCounts {
                    per_cell: cfg.parts_per_cell,
                    good: cfg.good_parts,
                    golden: cfg.golden_parts,
                },
            )
        })
        .collect();
    let total: usize = plans.iter().map(|p| p.tests.len()).sum();
    let done = AtomicUsize::new(0);
    let mut top_light = [0.0, 0.0];
    let mut situations = 0;
    for mp in &plans {
        let mut profile = cfg.profile.clone();
        profile.sim.material = mp.material.clone();
        let mwork = work.join(&mp.material);
        std::fs::create_dir_all(&mwork).map_err(io_err(&mwork))?;

        // Golden model and the baselines' one-image models.
        let t = Instant::now();
        let (w, h) = (profile.rig.roi.width, profile.rig.roi.height);
        let scanned: Vec<(PathBuf, Placement, Rigid)> =
            maybe_par(cfg.parallel_parts, &mp.golden, |p| {
                let (path, rig) = scan_part(&profile, p, &mwork)?;
                Ok((path, rig.placement(), abtf_from_part(&rig, w, h)))
            })?;
        let paths: Vec<PathBuf> = scanned.iter().map(|s| s.0.clone()).collect();
        let golden_dir = mwork.join("golden");
        let mut go = GoldenOptions::from_profile(&profile);
        go.register = compare_options(&profile, cfg).register;
        go.replace = true;
        build_golden(&paths, &golden_dir, &go)?;
        let model = GoldenModel::open(&golden_dir)?;
        let baselines = Baseline::ALL
            .iter()
            .map(|&b| {
                BaselineGolden::from_golden(
                    &model,
                    &paths,
                    b,
                    &profile.inspection,
                    profile.acquisition.exposure_s,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        let top = baselines[0].top_situation;
        if let Some(s) = model.header().situations.situations().get(top) {
            top_light = [s.theta_deg, s.phi_deg];
        }
        situations = model.situation_count();
        drop(model);
        let golden_s = t.elapsed().as_secs_f64();
        timings.golden_s += golden_s;
        progress(&EvalProgress::Golden {
            material: mp.material.clone(),
            parts: paths.len(),
            seconds: golden_s,
        });

        let ctx = MaterialCtx {
            profile,
            golden_dir,
            baselines,
            reference: scanned[0].1,
            reference_map: scanned[0].2,
            work: mwork.clone(),
            cfg,
            maps_dir: maps_dir.clone(),
        };
        let results = maybe_par(cfg.parallel_parts, &mp.tests, |p| {
            let r = run_part(&ctx, p)?;
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(&EvalProgress::Part {
                done: n,
                total,
                record: Box::new(r.0.clone()),
            });
            Ok(r)
        })?;
        for (rec, px, times) in results {
            timings.scan_s += times.scan;
            timings.compare_s += times.compare;
            timings.baselines_s += times.baselines;
            records.push(rec);
            pixels.push(px);
        }
        if !cfg.keep_scans {
            remove_dir(&mwork)?;
        }
    }
    if !cfg.keep_scans {
        remove_dir(&work)?;
    }

    let t = Instant::now();
    let metrics = table::compute_rows(cfg, &records, &pixels);
    drop(pixels);
    timings.metrics_s = t.elapsed().as_secs_f64();
    timings.total_s = t0.elapsed().as_secs_f64();
    let mut report = EvalReport {
        out_dir: out.clone(),
        parts: records,
        metrics,
        summary: String::new(),
        timings,
        top_light_deg: top_light,
        profile: cfg.profile.name.clone(),
        situations,
    };
    report.summary = table::summary_markdown(cfg, &report);
    table::write_outputs(&report)?;
    Ok(report)
}

/// Create the output folder, or reuse one that holds an earlier run's
/// results (its maps and work folders are replaced); refuse any other
/// non-empty folder rather than mix files into it.
fn prepare_out_dir(out: &Path) -> Result<(), EvalError> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            let empty = entries.next().is_none();
            let earlier = out.join("summary.md").is_file() || out.join("unseen.md").is_file();
            if !empty && !earlier {
                return Err(EvalError::Config(format!(
                    "{}: exists and holds no earlier eval results (summary.md, unseen.md); give an empty or new folder",
                    out.display()
                )));
            }
            remove_dir(&out.join("maps"))?;
            remove_dir(&out.join("work"))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out).map_err(io_err(out))
        }
        Err(e) => Err(io_err(out)(e)),
    }
}

fn remove_dir(dir: &Path) -> Result<(), EvalError> {
    match std::fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io_err(dir)(e)),
    }
}

/// `f` over `items` in order, in parallel when `parallel`.
fn maybe_par<T: Sync, R: Send>(
    parallel: bool,
    items: &[T],
    f: impl Fn(&T) -> Result<R, EvalError> + Sync + Send,
) -> Result<Vec<R>, EvalError> {
    if parallel {
        items.par_iter().map(f).collect()
    } else {
        items.iter().map(f).collect()
    }
}

/// `compare`'s options for parts of `profile`, as the CLI uses them, with
/// the diagnostic override of the registration's acceptance threshold.
fn compare_options(profile: &Profile, cfg: &EvalConfig) -> CompareOptions {
    let mut o = CompareOptions::from_profile(profile);
    if let Some(v) = cfg.min_ncc {
        o.register.min_ncc = v;
    }
    o
}

/// Scan one part on the virtual rig and build its ABTF into `dir`.
fn scan_part(profile: &Profile, p: &PartPlan, dir: &Path) -> Result<(PathBuf, SimRig), EvalError> {
    let rig = SimRig::new(profile, &p.id, p.seed, p.defect.iter().cloned().collect())?;
    let path = dir.join(format!("{}.abtf", p.id));
    let bo = BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        ..BuildOptions::default()
    };
    build_abtf(&rig, &bo, &path).map_err(|source| EvalError::Build {
        path: path.clone(),
        source: Box::new(source),
    })?;
    Ok((path, rig))
}

/// The map of part pixels into a part's ABTF as a [`Rigid`] about the ABTF
/// image centre: the sim places part pixel a at c_rot + M(ψ)(roi + a −
/// c_rot) + d − roi, a rotation by ψ, so t = f(c) − c.
pub fn abtf_from_part(rig: &SimRig, width: u32, height: u32) -> Rigid {
    let c = Rigid::image_center(width, height);
    let f = rig.abtf_from_part(c);
    Rigid::new(f[0] - c[0], f[1] - c[1], rig.placement().rotation_deg)
}

/// The truth of `rig`'s defects in the golden frame: the same defects (same
/// seed, so the same outlines) on a part placed like the golden reference.
fn truth_in_golden(
    profile: &Profile,
    rig: &SimRig,
    reference: Placement,
) -> Result<GrayImage, EvalError> {
    if rig.defects().is_empty() {
        let roi = &profile.rig.roi;
        return Ok(GrayImage::new(roi.width, roi.height));
    }
    let twin = SimRig::new(profile, "truth", rig.seed(), rig.defects().to_vec())?
        .with_placement(reference);
    Ok(twin.truth_mask())
}

/// Scan, compare and score one test part.
fn run_part(
    ctx: &MaterialCtx<'_>,
    p: &PartPlan,
) -> Result<(PartRecord, PartPixels, PartTimes), EvalError> {
    let t0 = Instant::now();
    let profile = &ctx.profile;
    let (path, rig) = scan_part(profile, p, &ctx.work)?;
    let scan_s = t0.elapsed().as_secs_f64();
    let (w, h) = (profile.rig.roi.width, profile.rig.roi.height);
    let truth = truth_in_golden(profile, &rig, ctx.reference)?;
    let regions = metrics::truth_regions(&truth);
    let true_gfs = ctx
        .reference_map
        .compose(&abtf_from_part(&rig, w, h).inverse());
    drop(rig);

    let t = Instant::now();
    let cmp_dir = ctx.work.join(format!("{}-compare", p.id));
    let opts = compare_options(profile, ctx.cfg);
    let result = compare(&ctx.golden_dir, &path, profile, &cmp_dir, &opts);
    let compare_s = t.elapsed().as_secs_f64();
    let mut record = PartRecord::planned(p, regions.iter().map(Vec::len).sum(), true_gfs);
    let mut px = PartPixels {
        anomaly: Vec::new(),
        detections: Vec::new(),
        regions,
        truth,
    };
    let mut baselines_s = 0.0;
    match result {
        Err(CompareError::Registration { source, .. }) => {
            record.error = Some(format!("registration failed: {source}"));
        }
        Err(e) => return Err(e.into()),
        Ok(r) => {
            let gfs = r.registration.golden_from_sample;
            record.registered_transform = Some(gfs);
            record.registration_error_px = Some(gfs.max_corner_distance(&true_gfs, w, h));
            let t = Instant::now();
            let reader = AbtfReader::open(&path)?;
            let images = baseline_images(&reader, ctx.baselines[0].top_situation)?;
            drop(reader);
            let s = &profile.inspection;
            let min_area_px = min_area_px(s.min_defect_area_mm2, profile.rig.mm_per_px);
            for m in Method::ALL {
                let (anomaly, dets, verdict): (Vec<f32>, Vec<Vec<u32>>, Verdict) =
                    match m.baseline() {
                        None => (
                            r.anomaly.data.clone(),
                            r.defects.iter().map(|d| d.pixels.clone()).collect(),
                            r.verdict,
                        ),
                        Some(b) => {
                            let bg = &ctx.baselines[m.index() - 1];
                            debug_assert_eq!(bg.baseline, b);
                            let sc = bg.score(images.get(b), &gfs, &path)?;
                            let seg = segment(
                                &sc.anomaly,
                                w,
                                h,
                                s.threshold_high as f32,
                                s.threshold_low as f32,
                                s.closing_radius_px,
                                min_area_px,
                            );
                            let dets: Vec<Vec<u32>> =
                                seg.regions.into_iter().map(|r| r.pixels).collect();
                            let verdict = if sc.rejected || !dets.is_empty() {
                                Verdict::Fail
                            } else {
                                Verdict::Pass
                            };
                            (sc.anomaly, dets, verdict)
                        }
                    };
                record_method(&mut record, &mut px, anomaly, dets, verdict);
            }
            baselines_s = t.elapsed().as_secs_f64();
        }
    }
    if !ctx.cfg.keep_scans {
        remove_dir(&cmp_dir)?;
        std::fs::remove_file(&path).map_err(io_err(&path))?;
    }
    if maps::wanted(ctx.cfg.maps, &record) {
        maps::write_part_map(&ctx.maps_dir, &record, &px, w, h)?;
    }
    // The metrics need only the anomaly maps and the truth.
    px.detections = Vec::new();
    record.seconds = t0.elapsed().as_secs_f64();
    Ok((
        record,
        px,
        PartTimes {
            scan: scan_s,
            compare: compare_s,
            baselines: baselines_s,
        },
    ))
}

/// The minimum defect area in pixels, as `compare` derives it.
pub fn min_area_px(min_defect_area_mm2: f64, mm_per_px: f64) -> f64 {
    let a = mm_per_px * mm_per_px;
    if a > 0.0 {
        min_defect_area_mm2 / a
    } else {
        0.0
    }
}

/// Command-line arguments of `abtf-inspect eval`.
#[derive(clap::Args, Debug, Clone)]
pub struct EvalArgs {
    /// A smaller plan (1 part per class and severity, 4 good and 3 golden
    /// parts per material).
    #[arg(long)]
    pub quick: bool,
    /// Seed of the whole benchmark (every part's seed derives from it).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (default: reports/eval/<UTC time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Materials, comma-separated (default: brushed-steel,coated-plastic,woven-textile).
    #[arg(long, value_delimiter = ',')]
    pub materials: Option<Vec<String>>,
    /// Profile for geometry, nuisances and inspection (its material is replaced).
    #[arg(long, default_value = "quick")]
    pub profile: String,
    /// Defect classes, comma-separated (default: scratch,dent,stain,coating).
    #[arg(long, value_delimiter = ',')]
    pub classes: Option<Vec<String>>,
    /// Severities, comma-separated (default: mild,moderate,strong).
    #[arg(long, value_delimiter = ',')]
    pub severities: Option<Vec<String>>,
    /// Defective parts per material, class and severity.
    #[arg(long)]
    pub per_cell: Option<usize>,
    /// Good test parts per material.
    #[arg(long)]
    pub good: Option<usize>,
    /// Good parts per material for the golden model.
    #[arg(long)]
    pub golden_parts: Option<usize>,
    /// Which anomaly maps to write as PNGs into OUT/maps.
    #[arg(long, value_enum, default_value = "misses")]
    pub maps: MapPolicy,
    /// Keep the scanned ABTFs, golden models and compare folders in OUT/work.
    #[arg(long)]
    pub keep_scans: bool,
    /// Run the parts one after another (each still parallel inside).
    #[arg(long)]
    pub serial: bool,
    /// Diagnostic: accept registrations down to this normalized correlation
    /// (the inspection's default is 0.5).
    #[arg(long)]
    pub min_ncc: Option<f64>,
    /// Benchmark on rig variants unlike every shipped profile, through
    /// capture folders and the command line only, with no profile
    /// (`docs/eval.md`, "Unseen rigs"); writes OUT/unseen.md, .csv, .json.
    #[arg(long)]
    pub unseen_rig: bool,
    /// With --unseen-rig: the variants, comma-separated (default: all).
    #[arg(long, value_delimiter = ',', requires = "unseen_rig")]
    pub variants: Option<Vec<String>>,
}

impl EvalArgs {
    /// The configuration these arguments ask for.
    pub fn config(&self) -> Result<EvalConfig, EvalError> {
        let profile = Profile::resolve(&self.profile)?;
        let out = self.out.clone().unwrap_or_else(|| {
            PathBuf::from("reports")
                .join("eval")
                .join(chrono::Utc::now().format("%Y%m%dT%H%M%SZ").to_string())
        });
        let mut cfg = if self.quick {
            EvalConfig::quick(profile, self.seed, out)
        } else {
            EvalConfig::full(profile, self.seed, out)
        };
        if let Some(m) = &self.materials {
            cfg.materials = m.iter().map(|s| s.trim().to_string()).collect();
        }
        if let Some(c) = &self.classes {
            cfg.classes = c
                .iter()
                .map(|s| {
                    DefectKind::from_name(s.trim()).ok_or_else(|| {
                        EvalError::Config(format!(
                            "--classes: unknown class `{s}` (expected scratch, dent, stain or coating)"
                        ))
                    })
                })
                .collect::<Result<_, _>>()?;
        }
        if let Some(v) = &self.severities {
            cfg.severities = v
                .iter()
                .map(|s| {
                    severity_from_name(s.trim()).ok_or_else(|| {
                        EvalError::Config(format!(
                            "--severities: unknown severity `{s}` (expected mild, moderate or strong)"
                        ))
                    })
                })
                .collect::<Result<_, _>>()?;
        }
        if let Some(n) = self.per_cell {
            cfg.parts_per_cell = n;
        }
        if let Some(n) = self.good {
            cfg.good_parts = n;
        }
        if let Some(n) = self.golden_parts {
            cfg.golden_parts = n;
        }
        cfg.maps = self.maps;
        cfg.keep_scans = self.keep_scans;
        cfg.parallel_parts = !self.serial;
        cfg.min_ncc = self.min_ncc;
        Ok(cfg)
    }
}

/// `abtf-inspect eval`: run the benchmark, print progress to stderr and the
/// summary to stdout.
pub fn run(args: &EvalArgs) -> Result<EvalReport, EvalError> {
    let cfg = args.config()?;
    eprintln!(
        "eval: profile {} with materials {}, {} parts per class and severity, {} good and {} golden parts per material, seed {}; output in {}",
        cfg.profile.name,
        cfg.materials.join(", "),
        cfg.parts_per_cell,
        cfg.good_parts,
        cfg.golden_parts,
        cfg.seed,
        cfg.out_dir.display()
    );
    let report = run_eval_with_progress(&cfg, &|p| match p {
        EvalProgress::Golden {
            material,
            parts,
            seconds,
        } => eprintln!("eval: {material}: golden model of {parts} parts in {seconds:.1} s"),
        EvalProgress::Part {
            done,
            total,
            record,
        } => eprintln!("eval: [{done:>4}/{total}] {}", part_line(record)),
    })?;
    println!("{}", report.summary);
    println!("wrote {}", report.out_dir.display());
    Ok(report)
}

/// One line about a part for the progress output.
fn part_line(r: &PartRecord) -> String {
    if let Some(e) = &r.error {
        return format!("{}: error: {e}", r.id);
    }
    let what: Vec<String> = Method::ALL
        .iter()
        .zip(&r.methods)
        .map(|(m, x)| {
            let hit = if r.kind.is_some() {
                if x.found { "found" } else { "MISSED" }
            } else if x.verdict == Verdict::Pass {
                "pass"
            } else {
                "REJECTED"
            };
            format!(
                "{} {hit} (max {:.1}, {} det.)",
                m.name(),
                x.image_score,
                x.detections
            )
        })
        .collect();
    format!("{} ({:.1} s): {}", r.id, r.seconds, what.join(", "))
}

/// The severity name for reports ("" for good parts).
pub fn severity_label(s: Option<Severity>) -> &'static str {
    s.map_or("", severity_name)
}

/// The class name for reports ("good" for good parts).
pub fn class_label(k: Option<DefectKind>) -> &'static str {
    k.map_or("good", DefectKind::name)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_transform_maps_sample_pixels_to_golden_pixels() {
        let mut p = Profile::builtin("quick").expect("quick");
        p.sim.material = "coated-plastic".into();
        let a = SimRig::new(&p, "a", 11, Vec::new()).unwrap();
        let b = SimRig::new(&p, "b", 12, Vec::new()).unwrap();
        let (w, h) = (p.rig.roi.width, p.rig.roi.height);
        let c = Rigid::image_center(w, h);
        let ta = abtf_from_part(&a, w, h);
        let tb = abtf_from_part(&b, w, h);
        // b's frame to a's frame.
        let a_from_b = ta.compose(&tb.inverse());
        for part in [[0.0, 0.0], [127.0, 3.0], [40.5, 99.25], [c[0], c[1]]] {
            let (pa, pb) = (a.abtf_from_part(part), b.abtf_from_part(part));
            let q = a_from_b.apply(c, pb);
            assert!(
                (q[0] - pa[0]).abs() < 1e-9 && (q[1] - pa[1]).abs() < 1e-9,
                "part {part:?}: expected {pa:?}, got {q:?}"
            );
        }
        // A part placed as a has a's map.
        let moved = SimRig::new(&p, "b", 12, Vec::new())
            .unwrap()
            .with_placement(a.placement());
        let tm = abtf_from_part(&moved, w, h);
        assert!(tm.max_corner_distance(&ta, w, h) < 1e-9, "{tm:?} vs {ta:?}");
    }

    #[test]
    fn args_give_the_config() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            eval: EvalArgs,
        }
        let cli = Cli::parse_from([
            "x",
            "--quick",
            "--seed",
            "7",
            "--materials",
            "woven-textile,coated-plastic",
            "--classes",
            "dent",
            "--severities",
            "strong,mild",
            "--out",
            "somewhere",
        ]);
        let cfg = cli.eval.config().unwrap();
        assert_eq!(cfg.seed, 7);
        assert_eq!(cfg.materials, ["woven-textile", "coated-plastic"]);
        assert_eq!(cfg.classes, [DefectKind::Dent]);
        assert_eq!(cfg.severities, [Severity::Strong, Severity::Mild]);
        assert_eq!(
            (cfg.parts_per_cell, cfg.good_parts, cfg.golden_parts),
            (1, 4, 3)
        );
        assert_eq!(cfg.out_dir, PathBuf::from("somewhere"));
        let bad = Cli::parse_from(["x", "--classes", "crack"]);
        assert!(matches!(bad.eval.config(), Err(EvalError::Config(m)) if m.contains("crack")));
        let mut cfg = cfg;
        cfg.materials = vec!["marble".into()];
        assert!(matches!(cfg.validate(), Err(EvalError::Config(m)) if m.contains("marble")));
    }
}
