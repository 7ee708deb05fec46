//! `abtf-inspect eval --unseen-rig`: the inspection on rigs it was not
//! tuned to, used only as a line would use it.
//!
//! Why through the command line: the question is whether a user with a rig
//! unlike the virtual one, and no profile written for it, gets a right
//! answer. So every part of every [`variants`](super::variants) rig is
//! written as a capture folder and inspected by the binary itself, as a
//! subprocess (argv, no shell): `build DIR --out P.abtf` (no `--profile`),
//! `golden --out G A.abtf …`, `compare --golden G --sample S.abtf --out R`
//! (exit 0 pass, 1 fail, 2 error, recorded with its stderr). The results
//! are read from `R/summary.json`, `R/anomaly.png`, `R/mask.png` and
//! `R/defects.csv`, and scored against the truth mapped into the golden
//! frame through the **true** placements, with the metrics of
//! [`eval`](super) ([`table::compute_rows`]).
//!
//! The golden parts are laid across the placement tolerance
//! ([`rotation_across_tolerance`]), the first (nearest 0°) is the golden
//! reference, whose ABTF frame is the golden frame. The single-image
//! baselines are computed by the library from the ABTFs the command line
//! built, registered by the transform `compare` found (`summary.json`):
//! they share its registration, as in `eval`.

use super::baselines::{Baseline, BaselineGolden, baseline_images};
use super::plan::{PartPlan, PlanCounts, part_seed, plan_material, severity_name};
use super::variants::{RigVariant, variant, variants, write_capture};
use super::{
    EvalArgs, EvalConfig, EvalError, MapPolicy, Method, MetricsRow, PartPixels, PartRecord,
    abtf_from_part, class_label, io_err, metrics, prepare_out_dir, record_method, remove_dir,
    severity_label, table, truth_in_golden,
};
use crate::abtf::AbtfReader;
use crate::golden::GoldenModel;
use crate::inspect::defects::segment;
use crate::inspect::{Rigid, Verdict};
use crate::profile::{MATERIALS, Profile};
use crate::rig::sim::{DefectKind, Placement, Severity, SimRig, rotation_across_tolerance};
use image::GrayImage;
use rayon::prelude::*;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

/// The environment variable naming the binary to run (tests); else the
/// running executable.
pub const BIN_ENV: &str = "ABTF_INSPECT_BIN";

/// Parts in flight at once, at most: each holds a virtual rig, a capture
/// folder and a child process (a few hundred MB at the largest variant).
pub const MAX_PARTS_IN_FLIGHT: usize = 4;

/// What to run.
#[derive(Debug, Clone)]
pub struct UnseenConfig {
    pub variants: Vec<RigVariant>,
    pub materials: Vec<String>,
    pub classes: Vec<DefectKind>,
    pub severities: Vec<Severity>,
    pub counts: PlanCounts,
    pub seed: u64,
    pub out_dir: PathBuf,
    /// The `abtf-inspect` binary.
    pub bin: PathBuf,
    /// Parts run at once (1 = one after another).
    pub parts_in_flight: usize,
    /// Keep the capture folders, ABTFs, golden models and compare folders
    /// (`work/`).
    pub keep_scans: bool,
}

impl UnseenConfig {
    /// The full benchmark: every variant, the three default materials,
    /// every class × severity once, 5 good and 4 golden parts.
    pub fn full(seed: u64, out_dir: PathBuf, bin: PathBuf) -> Self {
        Self {
            variants: variants(),
            materials: super::DEFAULT_MATERIALS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            classes: DefectKind::ALL.to_vec(),
            severities: super::plan::SEVERITIES.to_vec(),
            counts: PlanCounts {
                per_cell: 1,
                good: 5,
                golden: 4,
            },
            seed,
            out_dir,
            bin,
            parts_in_flight: default_in_flight(),
            keep_scans: false,
        }
    }

    /// Test size: strong defects only, 1 good and 2 golden parts.
    pub fn quick(seed: u64, out_dir: PathBuf, bin: PathBuf) -> Self {
        Self {
            severities: vec![Severity::Strong],
            counts: PlanCounts {
                per_cell: 1,
                good: 1,
                golden: 2,
            },
            ..Self::full(seed, out_dir, bin)
        }
    }

    fn validate(&self) -> Result<(), EvalError> {
        if self.variants.is_empty() {
            return Err(EvalError::Config("unseen rig: no variants".into()));
        }
        if self.materials.is_empty() {
            return Err(EvalError::Config("unseen rig: no materials".into()));
        }
        for m in &self.materials {
            if !MATERIALS.contains(&m.as_str()) {
                return Err(EvalError::Config(format!(
                    "unknown material `{m}` (expected one of {})",
                    MATERIALS.join(", ")
                )));
            }
        }
        if self.counts.golden == 0 || self.counts.good == 0 {
            return Err(EvalError::Config(
                "unseen rig: golden and good parts must be > 0".into(),
            ));
        }
        if self.counts.per_cell * self.classes.len() * self.severities.len() == 0 {
            return Err(EvalError::Config(
                "unseen rig: no defective parts (give classes, severities and parts per cell > 0)"
                    .into(),
            ));
        }
        if !self.bin.is_file() {
            return Err(EvalError::Config(format!(
                "{}: the abtf-inspect binary to run is not a file (set {BIN_ENV})",
                self.bin.display()
            )));
        }
        Ok(())
    }
}

fn default_in_flight() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, MAX_PARTS_IN_FLIGHT)
}

/// One variant × material: its golden step and its metrics.
#[derive(Debug, Clone)]
pub struct UnseenCell {
    pub variant: String,
    pub material: String,
    /// `build` or `golden` of the golden parts failed: its stderr.
    pub golden_error: Option<String>,
    /// Multi-light and baseline rows of this material (class and severity
    /// "all" and per severity, class "all").
    pub rows: Vec<MetricsRow>,
}

/// What a run produced (also written to `out_dir`).
#[derive(Debug, Clone)]
pub struct UnseenReport {
    pub out_dir: PathBuf,
    pub cells: Vec<UnseenCell>,
    /// Every test part, with its variant in `PartRecord::id` (`variant/part`).
    pub parts: Vec<(String, PartRecord)>,
    pub markdown: String,
    pub seconds: f64,
}

/// The outcome of one command-line call.
#[derive(Debug)]
struct CliRun {
    code: Option<i32>,
    stderr: String,
}

impl CliRun {
    /// The first lines of stderr, for a report cell.
    fn message(&self, what: &str) -> String {
        let text: String = self.stderr.lines().take(3).collect::<Vec<_>>().join(" / ");
        match self.code {
            Some(c) => format!("{what} exited {c}: {}", text.trim()),
            None => format!("{what} was killed: {}", text.trim()),
        }
    }
}

fn run_cli(cfg: &UnseenConfig, args: &[&std::ffi::OsStr]) -> Result<CliRun, EvalError> {
    let threads = (std::thread::available_parallelism().map_or(1, |n| n.get())
        / cfg.parts_in_flight.max(1))
    .max(1);
    let out = Command::new(&cfg.bin)
        .args(args)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .map_err(io_err(&cfg.bin))?;
    Ok(CliRun {
        code: out.status.code(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    })
}

/// `build DIR --out P.abtf`, no profile.
fn cli_build(
    cfg: &UnseenConfig,
    capture: &Path,
    out: &Path,
) -> Result<Result<(), String>, EvalError> {
    let r = run_cli(
        cfg,
        &[
            "build".as_ref(),
            capture.as_os_str(),
            "--out".as_ref(),
            out.as_os_str(),
        ],
    )?;
    Ok(if r.code == Some(0) {
        Ok(())
    } else {
        Err(r.message("build"))
    })
}

/// A scanned part: its ABTF (or why `build` failed) and its rig.
struct Scanned {
    abtf: Result<PathBuf, String>,
    rig: SimRig,
}

/// Render a part, write its capture folder, `build` it; the capture folder
/// is removed after the build unless scans are kept.
fn scan_part(
    cfg: &UnseenConfig,
    v: &RigVariant,
    profile: &Profile,
    p: &PartPlan,
    rotation: Option<f64>,
    work: &Path,
) -> Result<Scanned, EvalError> {
    let mut rig = SimRig::new(profile, &p.id, p.seed, p.defect.iter().cloned().collect())?;
    if let Some(r) = rotation {
        rig = rig.with_rotation(r);
    }
    let capture = work.join("captures").join(&p.id);
    remove_dir(&capture)?;
    write_capture(v, &rig, &capture)?;
    let abtf = work.join(format!("{}.abtf", p.id));
    let built = cli_build(cfg, &capture, &abtf)?.map(|()| abtf);
    if !cfg.keep_scans {
        remove_dir(&capture)?;
    }
    Ok(Scanned { abtf: built, rig })
}

/// The state the test parts of one variant × material share.
struct CellCtx<'a> {
    cfg: &'a UnseenConfig,
    variant: &'a RigVariant,
    profile: Profile,
    work: PathBuf,
    golden_dir: PathBuf,
    /// `None` when the golden model could not be built.
    golden_error: Option<String>,
    baselines: Vec<BaselineGolden>,
    reference: Placement,
    reference_map: Rigid,
}

/// Run the benchmark of `cfg` and write its outputs.
pub fn run_unseen(cfg: &UnseenConfig) -> Result<UnseenReport, EvalError> {
    let t0 = Instant::now();
    cfg.validate()?;
    let out = &cfg.out_dir;
    prepare_out_dir(out)?;
    let work = out.join("work");
    std::fs::create_dir_all(&work).map_err(io_err(&work))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(cfg.parts_in_flight.max(1))
        .build()
        .map_err(|e| EvalError::Config(format!("unseen rig: thread pool: {e}")))?;
    let mut cells = Vec::new();
    let mut all_parts = Vec::new();
    let total: usize = cfg.variants.len()
        * cfg.materials.len()
        * (cfg.counts.per_cell * cfg.classes.len() * cfg.severities.len() + cfg.counts.good);
    let done = AtomicUsize::new(0);
    for v in &cfg.variants {
        let mut records = Vec::new();
        let mut pixels = Vec::new();
        let mut golden_errors = Vec::new();
        for material in &cfg.materials {
            let (recs, pxs, golden_error) =
                pool.install(|| run_cell(cfg, v, material, &work, &done, total))?;
            records.extend(recs);
            pixels.extend(pxs);
            golden_errors.push((material.clone(), golden_error));
        }
        let ecfg = EvalConfig {
            profile: v.sim_profile(&cfg.materials[0])?,
            materials: cfg.materials.clone(),
            classes: cfg.classes.clone(),
            severities: cfg.severities.clone(),
            parts_per_cell: cfg.counts.per_cell,
            good_parts: cfg.counts.good,
            golden_parts: cfg.counts.golden,
            seed: cfg.seed,
            out_dir: out.clone(),
            parallel_parts: true,
            maps: MapPolicy::None,
            keep_scans: cfg.keep_scans,
            min_ncc: None,
        };
        let rows = table::compute_rows(&ecfg, &records, &pixels);
        for (material, golden_error) in golden_errors {
            cells.push(UnseenCell {
                variant: v.name.to_string(),
                material: material.clone(),
                golden_error,
                rows: rows
                    .iter()
                    .filter(|r| r.material == material && r.class == "all")
                    .cloned()
                    .collect(),
            });
        }
        all_parts.extend(records.into_iter().map(|r| (v.name.to_string(), r)));
    }
    if !cfg.keep_scans {
        remove_dir(&work)?;
    }
    let mut report = UnseenReport {
        out_dir: out.clone(),
        cells,
        parts: all_parts,
        markdown: String::new(),
        seconds: t0.elapsed().as_secs_f64(),
    };
    report.markdown = markdown(cfg, &report);
    write_outputs(cfg, &report)?;
    Ok(report)
}

type CellResult = (Vec<PartRecord>, Vec<PartPixels>, Option<String>);

/// Golden parts, golden model, baselines and test parts of one variant ×
/// material.
fn run_cell(
    cfg: &UnseenConfig,
    v: &RigVariant,
    material: &str,
    work: &Path,
    done: &AtomicUsize,
    total: usize,
) -> Result<CellResult, EvalError> {
    let profile = v.sim_profile(material)?;
    let cell_seed = part_seed(cfg.seed, v.name, "unseen-rig", 0);
    let plan = plan_material(
        &profile,
        material,
        cell_seed,
        &cfg.classes,
        &cfg.severities,
        cfg.counts,
    );
    let cwork = work.join(v.name).join(material);
    std::fs::create_dir_all(&cwork).map_err(io_err(&cwork))?;
    let n = plan.golden.len();
    let max_rot = profile.sim.placement_rotation_deg;
    let (w, h) = (profile.rig.roi.width, profile.rig.roi.height);
    let golden: Vec<Scanned> = plan
        .golden
        .par_iter()
        .enumerate()
        .map(|(k, p)| {
            let r = rotation_across_tolerance(max_rot, k + 1, n);
            scan_part(cfg, v, &profile, p, Some(r), &cwork)
        })
        .collect::<Result<_, _>>()?;
    let reference = golden[0].rig.placement();
    let reference_map = abtf_from_part(&golden[0].rig, w, h);
    let golden_dir = cwork.join("golden");
    let mut golden_error = golden.iter().find_map(|g| g.abtf.as_ref().err().cloned());
    let paths: Vec<PathBuf> = golden
        .iter()
        .filter_map(|g| g.abtf.as_ref().ok().cloned())
        .collect();
    drop(golden);
    if golden_error.is_none() {
        let mut args: Vec<&std::ffi::OsStr> =
            vec!["golden".as_ref(), "--out".as_ref(), golden_dir.as_os_str()];
        args.extend(paths.iter().map(|p| p.as_os_str()));
        let r = run_cli(cfg, &args)?;
        if r.code != Some(0) {
            golden_error = Some(r.message("golden"));
        }
    }
    let baselines = if golden_error.is_none() {
        let model = GoldenModel::open(&golden_dir)?;
        // The inspection defaults a profile-less build gets.
        let settings = Profile::builtin("default")
            .ok_or_else(|| EvalError::Config("the shipped profile `default` is missing".into()))?
            .inspection;
        Baseline::ALL
            .iter()
            .map(|&b| BaselineGolden::from_golden(&model, &paths, b, &settings, v.exposure_s(0)))
            .collect::<Result<Vec<_>, _>>()?
    } else {
        Vec::new()
    };
    let ctx = CellCtx {
        cfg,
        variant: v,
        profile,
        work: cwork.clone(),
        golden_dir,
        golden_error: golden_error.clone(),
        baselines,
        reference,
        reference_map,
    };
    let results: Vec<(PartRecord, PartPixels)> = plan
        .tests
        .par_iter()
        .map(|p| {
            let r = run_part(&ctx, p)?;
            let k = done.fetch_add(1, Ordering::Relaxed) + 1;
            eprintln!(
                "eval --unseen-rig: [{k:>4}/{total}] {}: {}",
                v.name,
                line(&r.0)
            );
            Ok(r)
        })
        .collect::<Result<_, EvalError>>()?;
    if !cfg.keep_scans {
        remove_dir(&cwork)?;
    }
    let (records, pixels) = results.into_iter().unzip();
    Ok((records, pixels, golden_error))
}

fn line(r: &PartRecord) -> String {
    if let Some(e) = &r.error {
        return format!("{}: error: {e}", r.id);
    }
    let m = &r.methods[Method::MultiLight.index()];
    let what = if r.kind.is_some() {
        if m.found { "found" } else { "MISSED" }
    } else if m.verdict == Verdict::Pass {
        "pass"
    } else {
        "REJECTED"
    };
    format!(
        "{} {what} (max {:.1}, {} det.)",
        r.id, m.image_score, m.detections
    )
}

/// What `compare` wrote, read back.
struct CompareOutput {
    verdict: Verdict,
    registration: Rigid,
    anomaly: Vec<f32>,
    detections: Vec<Vec<u32>>,
    threshold_high: f64,
    threshold_low: f64,
    closing_radius_px: u32,
    min_area_px: f64,
}

fn read_compare(dir: &Path, verdict: Verdict, w: u32, h: u32) -> Result<CompareOutput, EvalError> {
    let bad = |what: &str| EvalError::Config(format!("{}: {what}", dir.display()));
    let sp = dir.join("summary.json");
    let text = std::fs::read_to_string(&sp).map_err(io_err(&sp))?;
    let s: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| bad(&format!("summary.json: {e}")))?;
    let num = |path: &[&str]| -> Result<f64, EvalError> {
        let mut x = &s;
        for k in path {
            x = x
                .get(k)
                .ok_or_else(|| bad(&format!("summary.json has no {}", path.join("."))))?;
        }
        x.as_f64()
            .ok_or_else(|| bad(&format!("summary.json: {} is not a number", path.join("."))))
    };
    let registration = Rigid::new(
        num(&["registration", "dx_px"])?,
        num(&["registration", "dy_px"])?,
        num(&["registration", "rotation_deg"])?,
    );
    let scale = num(&["anomaly_scale"])?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(bad(&format!("summary.json: anomaly_scale {scale}")));
    }
    let ap = dir.join("anomaly.png");
    let a = image::open(&ap)
        .map_err(|e| bad(&format!("anomaly.png: {e}")))?
        .into_luma16();
    if a.dimensions() != (w, h) {
        return Err(bad(&format!(
            "anomaly.png is {}x{}, the golden frame {w}x{h}",
            a.width(),
            a.height()
        )));
    }
    let inv = 1.0 / scale;
    let anomaly = a
        .as_raw()
        .iter()
        .map(|&q| (f64::from(q) * inv) as f32)
        .collect();
    let mp = dir.join("mask.png");
    let m = image::open(&mp)
        .map_err(|e| bad(&format!("mask.png: {e}")))?
        .into_luma8();
    if m.dimensions() != (w, h) {
        return Err(bad("mask.png is not the golden frame's size"));
    }
    let mask = GrayImage::from_fn(w, h, |x, y| {
        image::Luma([if m.get_pixel(x, y)[0] >= 128 { 255 } else { 0 }])
    });
    // Detections: the connected regions of the mask (8-connectivity), as
    // `compare` segments them; defects.csv must list as many.
    let detections = metrics::truth_regions(&mask);
    let dp = dir.join("defects.csv");
    let listed = csv::Reader::from_path(&dp)
        .map_err(|e| bad(&format!("defects.csv: {e}")))?
        .records()
        .count();
    if listed != detections.len() {
        // Regions that touch after closing are one region in the mask:
        // the mask is what is scored; say so only in the count.
        eprintln!(
            "eval --unseen-rig: {}: defects.csv lists {listed} defects, mask.png has {} regions",
            dir.display(),
            detections.len()
        );
    }
    Ok(CompareOutput {
        verdict,
        registration,
        anomaly,
        detections,
        threshold_high: num(&["thresholds", "threshold_high"])?,
        threshold_low: num(&["thresholds", "threshold_low"])?,
        closing_radius_px: num(&["thresholds", "closing_radius_px"])? as u32,
        min_area_px: num(&["thresholds", "min_defect_area_px"])?,
    })
}

/// Scan, build, compare (all by the command line) and score one test part.
fn run_part(ctx: &CellCtx<'_>, p: &PartPlan) -> Result<(PartRecord, PartPixels), EvalError> {
    let t0 = Instant::now();
    let profile = &ctx.profile;
    let (w, h) = (profile.rig.roi.width, profile.rig.roi.height);
    // Without a golden model there is nothing to compare against: the part
    // is not scanned (its truth and placement are still the rig's).
    let scanned = if ctx.golden_error.is_some() {
        Scanned {
            abtf: Err(String::new()),
            rig: SimRig::new(profile, &p.id, p.seed, p.defect.iter().cloned().collect())?,
        }
    } else {
        scan_part(ctx.cfg, ctx.variant, profile, p, None, &ctx.work)?
    };
    let truth = truth_in_golden(profile, &scanned.rig, ctx.reference)?;
    let regions = metrics::truth_regions(&truth);
    let true_gfs = ctx
        .reference_map
        .compose(&abtf_from_part(&scanned.rig, w, h).inverse());
    drop(scanned.rig);
    let mut record = PartRecord::planned(p, regions.iter().map(Vec::len).sum(), true_gfs);
    let mut px = PartPixels {
        anomaly: Vec::new(),
        detections: Vec::new(),
        regions,
        truth,
    };
    let abtf = match (&ctx.golden_error, scanned.abtf) {
        (Some(e), _) => {
            record.error = Some(e.clone());
            None
        }
        (None, Err(e)) => {
            record.error = Some(e);
            None
        }
        (None, Ok(path)) => Some(path),
    };
    if let Some(path) = abtf {
        let cmp_dir = ctx.work.join(format!("{}-compare", p.id));
        let r = run_cli(
            ctx.cfg,
            &[
                "compare".as_ref(),
                "--golden".as_ref(),
                ctx.golden_dir.as_os_str(),
                "--sample".as_ref(),
                path.as_os_str(),
                "--out".as_ref(),
                cmp_dir.as_os_str(),
                "--no-history".as_ref(),
            ],
        )?;
        match r.code {
            Some(c @ (0 | 1)) => {
                let verdict = if c == 0 { Verdict::Pass } else { Verdict::Fail };
                // Outputs that break the results contract are the part's
                // error, not the benchmark's.
                match read_compare(&cmp_dir, verdict, w, h) {
                    Ok(out) => score(ctx, &path, &out, &mut record, &mut px)?,
                    Err(e) => record.error = Some(format!("compare output: {e}")),
                }
            }
            _ => record.error = Some(r.message("compare")),
        }
        if !ctx.cfg.keep_scans {
            remove_dir(&cmp_dir)?;
            std::fs::remove_file(&path).map_err(io_err(&path))?;
        }
    }
    px.detections = Vec::new();
    record.seconds = t0.elapsed().as_secs_f64();
    Ok((record, px))
}

/// Every method's judgement of a part `compare` inspected.
fn score(
    ctx: &CellCtx<'_>,
    path: &Path,
    out: &CompareOutput,
    record: &mut PartRecord,
    px: &mut PartPixels,
) -> Result<(), EvalError> {
    let (w, h) = (ctx.profile.rig.roi.width, ctx.profile.rig.roi.height);
    let gfs = out.registration;
    record.registered_transform = Some(gfs);
    record.registration_error_px = Some(gfs.max_corner_distance(&record.true_transform, w, h));
    let reader = AbtfReader::open(path)?;
    let images = baseline_images(&reader, ctx.baselines[0].top_situation)?;
    drop(reader);
    for m in Method::ALL {
        let (anomaly, dets, verdict) = match m {
            Method::MultiLight => (out.anomaly.clone(), out.detections.clone(), out.verdict),
            Method::TopLight | Method::MeanImage => {
                let bg = &ctx.baselines[m.index() - 1];
                let b = if m == Method::TopLight {
                    Baseline::TopLight
                } else {
                    Baseline::MeanImage
                };
                let sc = bg.score(images.get(b), &gfs, path)?;
                let seg = segment(
                    &sc.anomaly,
                    w,
                    h,
                    out.threshold_high as f32,
                    out.threshold_low as f32,
                    out.closing_radius_px,
                    out.min_area_px,
                );
                let dets: Vec<Vec<u32>> = seg.regions.into_iter().map(|r| r.pixels).collect();
                let verdict = if sc.rejected || !dets.is_empty() {
                    Verdict::Fail
                } else {
                    Verdict::Pass
                };
                (sc.anomaly, dets, verdict)
            }
        };
        record_method(record, px, anomaly, dets, verdict);
    }
    Ok(())
}

fn f3(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| format!("{v:.3}"))
}

fn recall_cell(rows: &[MetricsRow], method: Method, severity: &str) -> String {
    rows.iter()
        .find(|r| r.method == method && r.severity == severity)
        .map_or("–".into(), |r| {
            format!(
                "{} ({}/{})",
                r.recall.map_or("–".into(), |v| format!("{v:.2}")),
                r.found,
                r.defective_parts
            )
        })
}

/// `unseen.md`: the configuration, the variants and one table row per
/// variant × material × method.
fn markdown(cfg: &UnseenConfig, rep: &UnseenReport) -> String {
    let mut s = String::new();
    let c = &cfg.counts;
    let _ = writeln!(s, "# Unseen rigs (`eval --unseen-rig`)\n");
    let _ = writeln!(
        s,
        "Seed {}; per variant and material {} golden parts (across the placement tolerance), \
         {} good parts, {} defective part(s) per class ({}) and severity ({}); \
         inspected by `{}` through capture folders, no `--profile`. Run time {:.0} s.\n",
        cfg.seed,
        c.golden,
        c.good,
        c.per_cell,
        cfg.classes
            .iter()
            .map(|k| k.name())
            .collect::<Vec<_>>()
            .join(", "),
        cfg.severities
            .iter()
            .map(|&x| severity_name(x))
            .collect::<Vec<_>>()
            .join(", "),
        cfg.bin.display(),
        rep.seconds
    );
    let _ = writeln!(s, "| variant | rig |\n|---|---|");
    for v in &cfg.variants {
        let _ = writeln!(s, "| {} | {} |", v.name, v.summary);
    }
    let _ = writeln!(
        s,
        "\n| variant | material | method | pixel AUROC | PRO@30% | recall mild | recall moderate | recall strong | recall all | false rejects | errors (registration) |\n|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for cell in &rep.cells {
        for m in [Method::MultiLight, Method::MeanImage] {
            let Some(all) = cell
                .rows
                .iter()
                .find(|r| r.method == m && r.severity == "all")
            else {
                continue;
            };
            let parts: Vec<&PartRecord> = rep
                .parts
                .iter()
                .filter(|(v, r)| *v == cell.variant && r.material == cell.material)
                .map(|(_, r)| r)
                .collect();
            let registration = parts
                .iter()
                .filter(|r| r.error.as_deref().is_some_and(|e| e.contains("regist")))
                .count();
            let good = parts.iter().filter(|r| r.kind.is_none()).count();
            let rejected = all
                .false_reject_rate
                .map_or(0, |x| (x * good as f64).round() as usize);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {rejected}/{good} | {} ({registration}) |",
                cell.variant,
                cell.material,
                m.name(),
                f3(all.pixel_auroc),
                f3(all.pro),
                recall_cell(&cell.rows, m, "mild"),
                recall_cell(&cell.rows, m, "moderate"),
                recall_cell(&cell.rows, m, "strong"),
                recall_cell(&cell.rows, m, "all"),
                all.errors,
            );
        }
    }
    let _ = writeln!(
        s,
        "\nmean-image: the library's baseline (`eval::baselines`) from the ABTFs `build` wrote, \
         registered by the transform `compare` found (summary.json), segmented with compare's \
         thresholds; a part `compare` could not inspect has no baseline either."
    );
    let errors: Vec<String> = rep
        .cells
        .iter()
        .filter_map(|c| {
            c.golden_error
                .as_ref()
                .map(|e| format!("- {} / {}: {e}", c.variant, c.material))
        })
        .collect();
    if !errors.is_empty() {
        let _ = writeln!(s, "\n## Golden models that could not be built\n");
        for e in errors {
            let _ = writeln!(s, "{e}");
        }
    }
    let part_errors: Vec<String> = rep
        .parts
        .iter()
        .filter(|(_, r)| r.error.is_some())
        .filter(|(v, r)| {
            !rep.cells
                .iter()
                .any(|c| c.variant == *v && c.material == r.material && c.golden_error.is_some())
        })
        .map(|(v, r)| format!("- {v} / {}: {}", r.id, r.error.as_deref().unwrap_or("")))
        .collect();
    if !part_errors.is_empty() {
        let _ = writeln!(s, "\n## Parts that could not be inspected\n");
        for e in part_errors {
            let _ = writeln!(s, "{e}");
        }
    }
    s
}

fn write_outputs(cfg: &UnseenConfig, rep: &UnseenReport) -> Result<(), EvalError> {
    let out = &rep.out_dir;
    let write = |name: &str, bytes: &[u8]| {
        let p = out.join(name);
        std::fs::write(&p, bytes).map_err(io_err(&p))
    };
    write("unseen.md", rep.markdown.as_bytes())?;
    // unseen.csv: metrics.csv's columns with the variant first.
    let mut csv = String::new();
    let _ = writeln!(csv, "variant,{}", table::METRICS_HEADER.join(","));
    for cell in &rep.cells {
        for r in &cell.rows {
            let _ = writeln!(
                csv,
                "{},{}",
                cell.variant,
                table::metrics_record(r).join(",")
            );
        }
    }
    write("unseen.csv", csv.as_bytes())?;
    let parts: Vec<serde_json::Value> = rep
        .parts
        .iter()
        .map(|(v, r)| {
            let m = r.methods.get(Method::MultiLight.index());
            serde_json::json!({
                "variant": v,
                "id": r.id,
                "material": r.material,
                "class": class_label(r.kind),
                "severity": severity_label(r.severity),
                "seed": r.seed,
                "defect": r.defect,
                "error": r.error,
                "verdict": m.map(|m| m.verdict.name()),
                "found": m.map(|m| m.found),
                "detections": m.map(|m| m.detections),
                "false_detections": m.map(|m| m.false_detections),
                "image_score": m.map(|m| m.image_score),
                "registration_error_px": r.registration_error_px,
                "seconds": r.seconds,
            })
        })
        .collect();
    let variants: Vec<serde_json::Value> = cfg
        .variants
        .iter()
        .map(|v| {
            let roi = v.roi();
            serde_json::json!({
                "name": v.name,
                "summary": v.summary,
                "channels": v.channels,
                "bit_depth": v.sensor.bit_depth,
                "storage": format!("{:?}", v.sensor.storage),
                "full_well_e": v.sensor.full_well_e,
                "read_noise_e": v.sensor.read_noise_e,
                "black_level": v.sensor.black_level,
                "channel_gain": v.sensor.channel_gain,
                "declared": v.sensor.declared,
                "led_theta_deg": v.led_theta_deg,
                "rotary_deg": v.rotary_deg,
                "arc_radius_mm": v.arc_radius_mm,
                "camera_px": v.camera_px,
                "rotation_center_px": v.rotation_center_px,
                "roi_px": roi.to_array(),
                "mm_per_px": v.mm_per_px,
                "exposure_s": (0..v.led_theta_deg.len()).map(|i| v.exposure_s(i)).collect::<Vec<_>>(),
                "placement_shift_px": v.placement_shift_px,
                "placement_rotation_deg": v.placement_rotation_deg,
                "led_drift": v.led_drift,
            })
        })
        .collect();
    let cells: Vec<serde_json::Value> = rep
        .cells
        .iter()
        .map(|c| {
            serde_json::json!({
                "variant": c.variant,
                "material": c.material,
                "golden_error": c.golden_error,
                "rows": c.rows.iter().map(|r| {
                    let rec = table::metrics_record(r);
                    table::METRICS_HEADER
                        .iter()
                        .zip(rec)
                        .map(|(k, v)| (k.to_string(), serde_json::Value::String(v)))
                        .collect::<serde_json::Map<_, _>>()
                }).collect::<Vec<_>>(),
            })
        })
        .collect();
    let json = serde_json::json!({
        "seed": cfg.seed,
        "golden_parts": cfg.counts.golden,
        "good_parts": cfg.counts.good,
        "parts_per_cell": cfg.counts.per_cell,
        "materials": cfg.materials,
        "variants": variants,
        "cells": cells,
        "parts": parts,
        "seconds": rep.seconds,
    });
    let text = serde_json::to_string_pretty(&json).map_err(|e| EvalError::Write {
        path: out.join("unseen.json"),
        message: e.to_string(),
    })?;
    write("unseen.json", text.as_bytes())
}

/// The configuration `eval --unseen-rig` arguments ask for.
pub fn config(args: &EvalArgs) -> Result<UnseenConfig, EvalError> {
    let out = args.out.clone().unwrap_or_else(|| {
        PathBuf::from("reports")
            .join("eval-unseen")
            .join(chrono::Utc::now().format("%Y%m%dT%H%M%SZ").to_string())
    });
    let bin = match std::env::var_os(BIN_ENV) {
        Some(b) => PathBuf::from(b),
        None => std::env::current_exe().map_err(io_err(Path::new("abtf-inspect")))?,
    };
    // The classes, severities and counts `eval` would use.
    let base = args.config()?;
    let mut cfg = if args.quick {
        UnseenConfig::quick(args.seed, out, bin)
    } else {
        UnseenConfig::full(args.seed, out, bin)
    };
    if let Some(v) = &args.variants {
        cfg.variants = v
            .iter()
            .map(|name| {
                variant(name.trim()).ok_or_else(|| {
                    EvalError::Config(format!(
                        "--variants: unknown variant `{name}` (expected one of {})",
                        variants()
                            .iter()
                            .map(|v| v.name)
                            .collect::<Vec<_>>()
                            .join(", ")
                    ))
                })
            })
            .collect::<Result<_, _>>()?;
    }
    if args.materials.is_some() {
        cfg.materials = base.materials;
    }
    if args.classes.is_some() {
        cfg.classes = base.classes;
    }
    if args.severities.is_some() {
        cfg.severities = base.severities;
    }
    if let Some(n) = args.per_cell {
        cfg.counts.per_cell = n;
    }
    if let Some(n) = args.good {
        cfg.counts.good = n;
    }
    if let Some(n) = args.golden_parts {
        cfg.counts.golden = n;
    }
    cfg.keep_scans = args.keep_scans;
    if args.serial {
        cfg.parts_in_flight = 1;
    }
    Ok(cfg)
}

/// `abtf-inspect eval --unseen-rig`: run, print progress to stderr and the
/// table to stdout.
pub fn run(args: &EvalArgs) -> Result<UnseenReport, EvalError> {
    let cfg = config(args)?;
    eprintln!(
        "eval --unseen-rig: variants {}, materials {}, seed {}, running {}; output in {}",
        cfg.variants
            .iter()
            .map(|v| v.name)
            .collect::<Vec<_>>()
            .join(", "),
        cfg.materials.join(", "),
        cfg.seed,
        cfg.bin.display(),
        cfg.out_dir.display()
    );
    let report = run_unseen(&cfg)?;
    println!("{}", report.markdown);
    println!("wrote {}", report.out_dir.display());
    Ok(report)
}
