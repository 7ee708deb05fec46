//! The peer baseline: the per-pixel, per-situation golden comparison a
//! user would write in NumPy (`benches/numpy_compare.py`), timed on the same
//! data side by side with ours, and checked to find the same thing.
//!
//! Why export instead of letting the script read ABTF files: registration,
//! the warp into the golden frame and the per-situation gain are not what
//! the baseline is about (a user would reuse a registration tool), and
//! reimplementing them in NumPy would time that reimplementation. So the
//! bench registers the sample with `compare`, warps every plane into the
//! golden frame with `compare`'s own [`WarpMap`] (NaN where a pixel is
//! outside the sample or the edge margin, or unsampleable), estimates each
//! situation's gain with `compare`'s [`estimate_gain`], and exports the
//! warped planes, the inverse gains and the golden mean and spread as
//! `.npy`. Both sides then compute the same thing from the same arrays:
//!
//! - **NumPy**: the script, vectorized over chunks of situations, float32
//!   like ours; its compute time excludes loading the arrays.
//! - **Ours, the corresponding stage**: the scoring of `compare`'s first
//!   pass over the same in-memory arrays: for one channel the fused scorer
//!   `inspect::fused::score_mono` over bands of `fused::BAND_PX` pixels in
//!   parallel, every situation per band (what `fused::first_pass_mono` runs
//!   after its gain phase); on all threads and on one. Also the
//!   plane-at-a-time scorer `inspect::deviation::score_plane` (situations in
//!   parallel chunks, one accumulator per worker), which `compare` uses for
//!   several channels.
//! - **Ours, whole**: `compare` end to end from the ABTF files (open,
//!   register, decode, azimuth compensation, warp, gain, score, segment,
//!   angular responses, outputs), and its scoring pass alone
//!   (`Timings::deviation_s`: decode, warp, gain and score).
//!
//! Timing: the rounds interleave the two sides (ours, then one run of the
//! script with three repeats), so that the machine's load at the time
//! affects both alike; medians over the rounds.
//!
//! The check: the per-pixel largest |z| image (float tolerance), the
//! per-pixel count of situations over the low threshold (exactly), and per
//! situation the largest |z|, the |z| sum and the pixels scored, for both
//! of our scorers.

use super::npy;
use super::parts::{PartCounts, PartSet, build_golden_model, golden_files};
use super::table::{Cell, KnobTable, median};
use super::{BenchConfig, BenchError, Progress, io_err, write_file};
use crate::abtf::AbtfReader;
use crate::golden::GoldenModel;
use crate::inspect::compare::EDGE_MARGIN_PX;
use crate::inspect::deviation::{
    PixelAccum, ScoreLimits, SituationScore, SpreadModel, score_plane,
};
use crate::inspect::fused::{BAND_PX, MonoPlane, Rank2Accum, score_mono};
use crate::inspect::normalize::estimate_gain;
use crate::inspect::planes::PlaneView;
use crate::inspect::warp::WarpMap;
use crate::inspect::{CompareOptions, compare};
use crate::profile::Profile;
use crate::rig::sim::{DefectKind, Severity};
use rayon::prelude::*;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The script, embedded so that a run always executes (and records) the
/// version it was built with.
pub const SCRIPT: &str = include_str!("../../benches/numpy_compare.py");

/// Relative tolerance of the per-pixel largest |z| (the arithmetic is the
/// same IEEE float32 on both sides, so any difference is a bug).
pub const MAX_Z_REL_TOL: f64 = 1e-6;

/// What the baseline runs on: a golden model's parts and one sample, all
/// built with one profile.
#[derive(Debug, Clone)]
pub struct Inputs {
    pub profile: Profile,
    pub golden: Vec<PathBuf>,
    pub sample: PathBuf,
}

impl Inputs {
    /// The first defective test part of `set` against its first
    /// `golden_parts` golden parts, at the profile's sample type.
    pub fn from_set(set: &PartSet, golden_parts: usize) -> Self {
        let t = set.profile.acquisition.sample_type;
        let sample = set
            .tests
            .iter()
            .find(|p| p.is_defective())
            .or(set.tests.first())
            .and_then(|p| p.file(t))
            .map(|f| f.path.clone())
            .unwrap_or_default();
        Self {
            profile: set.profile.clone(),
            golden: golden_files(set, t, golden_parts),
            sample,
        }
    }
}

/// How the exported data and ours agree with NumPy.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Agreement {
    /// Largest |ours − NumPy| of the per-pixel largest |z|, over max(1, |ours|).
    pub max_z_rel_diff: f64,
    /// Pixels whose largest |z| differs beyond [`MAX_Z_REL_TOL`].
    pub max_z_mismatched_px: usize,
    /// Pixels whose count of situations over the low threshold differs.
    pub over_low_mismatched_px: usize,
    pub over_low_total_ours: u64,
    pub over_low_total_numpy: u64,
    /// Situations whose largest |z| or scored pixel count differ.
    pub situations_mismatched: usize,
    /// Largest relative difference of a situation's |z| sum.
    pub situation_sum_rel_diff: f64,
    pub passed: bool,
}

/// What the baseline found (also the rows of its table).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NumpyOutcome {
    /// Why the NumPy side did not run (no interpreter, no numpy, a failed
    /// script); ours was still measured.
    pub skipped: Option<String>,
    pub profile: String,
    /// Situations, height, width, channels of the exported arrays.
    pub shape: [usize; 4],
    pub exported_mib: f64,
    pub numpy_version: Option<String>,
    pub python_version: Option<String>,
    /// The interpreter that ran the script.
    pub python: Option<String>,
    pub numpy_load_s: Option<f64>,
    pub numpy_compute_s: Option<f64>,
    /// Compare's first-pass scorer (fused for one channel), all threads.
    pub ours_stage_s: f64,
    pub ours_stage_1t_s: f64,
    /// Which scorer that is.
    pub ours_stage_name: String,
    /// The plane-at-a-time scorer (`score_plane`), all threads.
    pub ours_plane_s: f64,
    pub threads: usize,
    pub compare_s: f64,
    pub compare_scoring_s: f64,
    pub agreement: Option<Agreement>,
    pub repeats: usize,
    pub script: PathBuf,
}

impl NumpyOutcome {
    /// NumPy's compute time over our corresponding stage (all threads).
    pub fn ratio(&self) -> Option<f64> {
        self.numpy_compute_s.map(|n| n / self.ours_stage_s)
    }

    /// The same on one thread.
    pub fn ratio_1t(&self) -> Option<f64> {
        self.numpy_compute_s.map(|n| n / self.ours_stage_1t_s)
    }

    /// The rows of the baseline as a table.
    pub fn table(&self) -> KnobTable {
        let mut t = KnobTable::new(
            "numpy",
            "Peer baseline: the golden comparison in NumPy against ours",
            &[
                "implementation",
                "median_s",
                "numpy_compute_over_this",
                "what",
            ],
        );
        let [s, h, w, c] = self.shape;
        t.description = vec![
            format!(
                "Data: one {} sample registered to a golden model, {s} situations × {h}×{w} px × {c} channel(s) ({:.1} MiB exported per array). Medians of {} runs.",
                self.profile, self.exported_mib, self.repeats
            ),
            format!(
                "Ours ran on {} thread(s) (rayon) and on 1; NumPy on one core (its element-wise operations are single-threaded).",
                self.threads
            ),
        ];
        let ratio = |ours: f64| -> Cell { self.numpy_compute_s.map(|n| n / ours).into() };
        if let (Some(load), Some(comp)) = (self.numpy_load_s, self.numpy_compute_s) {
            t.push(vec![
                "numpy: compute".into(),
                comp.into(),
                1.0.into(),
                "numpy_compare.py on arrays in memory".into(),
            ]);
            t.push(vec![
                "numpy: load".into(),
                load.into(),
                Cell::Empty,
                "np.load of the four exported arrays (once)".into(),
            ]);
        }
        t.push(vec![
            format!("ours: scoring stage ({} threads)", self.threads).into(),
            self.ours_stage_s.into(),
            ratio(self.ours_stage_s),
            format!(
                "{} over the same arrays, as compare's first pass runs it",
                self.ours_stage_name
            )
            .into(),
        ]);
        t.push(vec![
            "ours: scoring stage (1 thread)".into(),
            self.ours_stage_1t_s.into(),
            ratio(self.ours_stage_1t_s),
            "the same on a one-thread pool".into(),
        ]);
        if self.ours_stage_name != PLANE_SCORER {
            t.push(vec![
                format!("ours: plane-at-a-time scorer ({} threads)", self.threads).into(),
                self.ours_plane_s.into(),
                ratio(self.ours_plane_s),
                format!("{PLANE_SCORER}, situations in parallel chunks (compare's scorer for several channels)").into(),
            ]);
        }
        t.push(vec![
            "ours: compare's scoring pass".into(),
            self.compare_scoring_s.into(),
            ratio(self.compare_scoring_s),
            "Timings::deviation_s: decode, azimuth blend, warp, gain and score from the ABTF"
                .into(),
        ]);
        t.push(vec![
            "ours: whole compare".into(),
            self.compare_s.into(),
            ratio(self.compare_s),
            "open, register, score, segment, classify, write results".into(),
        ]);
        if let Some(why) = &self.skipped {
            t.notes.push(format!("NumPy baseline skipped: {why}"));
        }
        if let (Some(p), None) = (&self.python, &self.skipped) {
            t.notes.push(format!(
                "NumPy side: {p} (Python {}, NumPy {}).",
                self.python_version.as_deref().unwrap_or("?"),
                self.numpy_version.as_deref().unwrap_or("?")
            ));
        }
        if let Some(a) = &self.agreement {
            t.notes.push(format!(
                "Agreement: largest |z| per pixel differs by at most {:.2e} (relative; {} pixels beyond {MAX_Z_REL_TOL:e}); situations over the low threshold per pixel: {} mismatched pixels ({} vs {} in all); {} situations with a different largest |z| or scored count; |z| sums within {:.2e}. {}",
                a.max_z_rel_diff,
                a.max_z_mismatched_px,
                a.over_low_mismatched_px,
                a.over_low_total_ours,
                a.over_low_total_numpy,
                a.situations_mismatched,
                a.situation_sum_rel_diff,
                if a.passed { "Same detection results." } else { "THE RESULTS DIFFER." }
            ));
        }
        t
    }
}

/// One situation's warped sample, gain, golden mean and spread.
type ExportedPlane = (Vec<f32>, f64, Vec<f32>, Vec<f32>);

/// The exported comparison inputs, in memory.
struct Exported {
    shape: [usize; 4],
    sample: Vec<f32>,
    /// Per situation the gain (NaN: implausible, not scored) and 1 / gain
    /// as f32, as the scorers compute it.
    gain: Vec<f64>,
    inv_gain: Vec<f32>,
    mean: Vec<f32>,
    spread: Vec<f32>,
    lim: ScoreLimits,
    low: f32,
    rank: usize,
}

/// Run the baseline: scan (unless `data` is given), export, time both
/// sides, check.
pub fn run(
    cfg: &BenchConfig,
    data: Option<Inputs>,
    dir: &Path,
    progress: Progress<'_>,
) -> Result<NumpyOutcome, BenchError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let inputs = match data {
        Some(d) => d,
        None => {
            progress(&format!(
                "numpy: scanning {} golden parts and a sample with profile {}",
                cfg.golden_parts, cfg.numpy_profile.name
            ));
            let counts = PartCounts {
                classes: vec![DefectKind::Scratch],
                severities: vec![Severity::Moderate],
                per_cell: 1,
                good: 0,
                golden: cfg.golden_parts,
            };
            let t = cfg.numpy_profile.acquisition.sample_type;
            let set = super::parts::scan_material(
                &cfg.numpy_profile,
                &cfg.numpy_profile.sim.material,
                cfg.seed,
                &counts,
                &[t],
                &dir.join("parts"),
                progress,
            )?;
            Inputs::from_set(&set, cfg.golden_parts)
        }
    };
    let golden = dir.join("golden");
    build_golden_model(&inputs.profile, &inputs.golden, &golden)?;
    let opts = CompareOptions::from_profile(&inputs.profile);

    // Ours, whole.
    let mut times = Vec::new();
    let mut scoring = Vec::new();
    let mut gfs = None;
    for k in 0..cfg.repeats {
        let out = dir.join(format!("compare-{k}"));
        let t = Instant::now();
        let r = compare(&golden, &inputs.sample, &inputs.profile, &out, &opts)?;
        times.push(t.elapsed().as_secs_f64());
        scoring.push(r.timings.deviation_s);
        gfs = Some(r.registration.golden_from_sample);
        super::remove_dir(&out)?;
    }
    let gfs = gfs.ok_or_else(|| BenchError::Config("repeats: 0".into()))?;

    // Export.
    let data = export(&golden, &inputs.sample, &inputs.profile, &gfs)?;
    let [s, h, w, c] = data.shape;
    let shape = [s, h, w, c];
    let export_dir = dir.join("data");
    std::fs::create_dir_all(&export_dir).map_err(io_err(&export_dir))?;
    npy::write_f32(&export_dir.join("sample.npy"), &shape, &data.sample)?;
    npy::write_f32(&export_dir.join("inv_gain.npy"), &[s], &data.inv_gain)?;
    npy::write_f32(&export_dir.join("mean.npy"), &shape, &data.mean)?;
    npy::write_f32(&export_dir.join("spread.npy"), &shape, &data.spread)?;
    let meta = serde_json::json!({
        "profile": inputs.profile.name,
        "saturated": data.lim.saturated,
        "dark": data.lim.dark,
        "threshold_low": data.low,
        "score_rank": data.rank,
        "golden_from_sample": {"dx_px": gfs.dx_px, "dy_px": gfs.dy_px, "rotation_deg": gfs.rotation_deg},
    });
    write_file(
        &export_dir.join("meta.json"),
        serde_json::to_string_pretty(&meta)
            .unwrap_or_default()
            .as_bytes(),
    )?;
    let script = dir.join("numpy_compare.py");
    write_file(&script, SCRIPT.as_bytes())?;

    // Both sides, interleaved.
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| BenchError::Other {
            what: "thread pool".into(),
            message: e.to_string(),
        })?;
    let fused_ok = data.shape[3] == 1 && data.rank == 2;
    let stage = |d: &Exported| {
        if fused_ok {
            score_stage_fused(d)
        } else {
            score_stage(d)
        }
    };
    let (python, mut skipped) = match find_numpy_python(cfg.python.as_deref()) {
        Ok((python, _)) => (python, None),
        Err(why) => (String::new(), Some(why)),
    };
    let (mut t_stage, mut t_1t, mut t_plane) = (Vec::new(), Vec::new(), Vec::new());
    let mut t_numpy = Vec::new();
    let mut numpy_load = Vec::new();
    let mut ours = None;
    let mut plane_result = None;
    let mut script_result = None;
    for _ in 0..cfg.repeats {
        let t = Instant::now();
        ours = Some(stage(&data));
        t_stage.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        let _ = one.install(|| stage(&data));
        t_1t.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        plane_result = Some(score_stage(&data));
        t_plane.push(t.elapsed().as_secs_f64());
        if skipped.is_none() {
            match run_script(&python, &script, &export_dir) {
                Ok(r) => {
                    if let Some(m) = median(&r.compute_s) {
                        t_numpy.push(m);
                    }
                    numpy_load.push(r.load_s);
                    script_result = Some(r);
                }
                Err(why) => {
                    progress(&format!("numpy: {why}"));
                    skipped = Some(why);
                }
            }
        }
    }
    let (sit, acc) = ours.ok_or_else(|| BenchError::Config("repeats: 0".into()))?;
    let mut outcome = NumpyOutcome {
        skipped,
        profile: inputs.profile.name.clone(),
        shape,
        exported_mib: (data.sample.len() * 4) as f64 / (1024.0 * 1024.0),
        ours_stage_s: median(&t_stage).unwrap_or(f64::NAN),
        ours_stage_1t_s: median(&t_1t).unwrap_or(f64::NAN),
        ours_stage_name: if fused_ok { FUSED_SCORER } else { PLANE_SCORER }.to_string(),
        ours_plane_s: median(&t_plane).unwrap_or(f64::NAN),
        threads: rayon::current_num_threads(),
        compare_s: median(&times).unwrap_or(f64::NAN),
        compare_scoring_s: median(&scoring).unwrap_or(f64::NAN),
        repeats: cfg.repeats,
        script: script.clone(),
        ..NumpyOutcome::default()
    };
    if let (Some(res), None) = (&script_result, &outcome.skipped) {
        outcome.numpy_version = res.numpy_version.clone();
        outcome.python_version = res.python_version.clone();
        outcome.python = Some(python.clone());
        outcome.numpy_load_s = median(&numpy_load);
        outcome.numpy_compute_s = median(&t_numpy);
        let mut a = agree(&export_dir, res, &sit, &acc, h * w)?;
        if let Some((ps, pa)) = &plane_result {
            // The plane-at-a-time scorer must agree too.
            let b = agree(&export_dir, res, ps, pa, h * w)?;
            a.passed &= b.passed;
            a.max_z_rel_diff = a.max_z_rel_diff.max(b.max_z_rel_diff);
            a.max_z_mismatched_px = a.max_z_mismatched_px.max(b.max_z_mismatched_px);
            a.over_low_mismatched_px = a.over_low_mismatched_px.max(b.over_low_mismatched_px);
            a.situations_mismatched = a.situations_mismatched.max(b.situations_mismatched);
            a.situation_sum_rel_diff = a.situation_sum_rel_diff.max(b.situation_sum_rel_diff);
        }
        outcome.agreement = Some(a);
    }
    if let Some(r) = outcome.ratio() {
        progress(&format!(
            "numpy: NumPy {:.4} s, ours {:.4} s ({:.1}×; {:.1}× on one thread), whole compare {:.3} s",
            outcome.numpy_compute_s.unwrap_or(f64::NAN),
            outcome.ours_stage_s,
            r,
            outcome.ratio_1t().unwrap_or(f64::NAN),
            outcome.compare_s
        ));
    }
    if !cfg.keep_work {
        // The exported arrays are large; the script stays for reruns.
        super::remove_dir(&export_dir)?;
        super::remove_dir(&golden)?;
        super::remove_dir(&dir.join("parts"))?;
    }
    Ok(outcome)
}

/// The name of the fused one-channel scorer in the tables.
pub const FUSED_SCORER: &str = "fused::score_mono (bands of fused::BAND_PX pixels)";
/// The name of the plane-at-a-time scorer.
pub const PLANE_SCORER: &str = "deviation::score_plane";

/// One run of the script (three repeats inside), its results read back.
fn run_script(python: &str, script: &Path, dir: &Path) -> Result<ScriptResult, String> {
    let o = Command::new(python)
        .arg(script)
        .arg(dir)
        .args(["--repeat", "3"])
        .output()
        .map_err(|e| format!("cannot run {python}: {e}"))?;
    if !o.status.success() {
        return Err(format!(
            "{python} {} failed ({}): {}",
            script.display(),
            o.status,
            String::from_utf8_lossy(&o.stderr).trim()
        ));
    }
    read_result(dir).map_err(|e| e.to_string())
}

/// Interpreters tried in turn when `bench --python` is not given: the
/// `python3` on PATH first, then the system's (a pyenv or venv `python3`
/// ahead on PATH often lacks the Debian package `python3-numpy`).
pub const PYTHON_CANDIDATES: [&str; 2] = ["python3", "/usr/bin/python3"];

/// The interpreter that imports numpy and numpy's version: `requested`
/// only when given, else the first of [`PYTHON_CANDIDATES`] that does; the
/// error says why each was refused.
pub fn find_numpy_python(requested: Option<&str>) -> Result<(String, String), String> {
    let candidates: Vec<&str> = match requested {
        Some(p) => vec![p],
        None => PYTHON_CANDIDATES.to_vec(),
    };
    let mut why = Vec::new();
    for p in candidates {
        match numpy_available(p) {
            Ok(v) => return Ok((p.to_string(), v)),
            Err(e) => why.push(e),
        }
    }
    Err(why.join("; "))
}

/// Whether `python` runs and imports numpy (its version).
pub fn numpy_available(python: &str) -> Result<String, String> {
    match Command::new(python)
        .args(["-c", "import numpy; print(numpy.__version__)"])
        .output()
    {
        Ok(o) if o.status.success() => Ok(String::from_utf8_lossy(&o.stdout).trim().to_string()),
        Ok(o) => Err(format!(
            "{python} cannot import numpy ({}); install python3-numpy",
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
                .trim()
        )),
        Err(e) => Err(format!("cannot run {python}: {e}")),
    }
}

/// The registered sample planes, inverse gains and golden planes, as
/// `compare` sees them (without its azimuth compensation: each golden
/// situation takes the sample's plane of the same index).
fn export(
    golden_dir: &Path,
    sample: &Path,
    profile: &Profile,
    gfs: &crate::inspect::Rigid,
) -> Result<Exported, BenchError> {
    let golden = GoldenModel::open(golden_dir)?;
    let reader = AbtfReader::open(sample)?;
    let gh = golden.header();
    let (w, h, ch) = (gh.width, gh.height, gh.channels as usize);
    let n = golden.situation_count();
    let spp = golden.samples_per_plane();
    let method = golden.info().resample;
    let wmap = WarpMap::with_margin(gfs, w, h, method, EDGE_MARGIN_PX);
    let inside = wmap.inside();
    let noise = *golden.noise_model();
    let s = &profile.inspection;
    let lim = ScoreLimits {
        saturated: (s.saturation_level / profile.acquisition.exposure_s) as f32,
        dark: (s.dark_sigma * noise.sensor_variance(0.0).sqrt()) as f32,
    };
    let spread_model = SpreadModel::new(golden.valid_count(), w, h, ch, noise);
    let planes: Vec<ExportedPlane> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut decoded = vec![0f32; spp];
            PlaneView::open(&reader, i)?.decode_into(&mut decoded);
            let mut warped = vec![0f32; spp];
            wmap.warp_slice(&decoded, ch, &mut warped);
            let mut valid = Vec::new();
            wmap.validity(&warped, ch, &mut valid);
            let mut mean = vec![0f32; spp];
            let mut spread = vec![0f32; spp];
            golden.mean_plane(i, &mut mean)?;
            if !golden.stored_spread_plane(i, &mut spread)? {
                let mut m2 = vec![0f32; spp];
                golden.m2_plane(i, &mut m2)?;
                spread_model.spread_plane(&mean, &m2, &mut spread, &mut Vec::new());
            }
            let g = estimate_gain(
                &warped,
                &mean,
                &valid,
                ch,
                lim.dark,
                lim.saturated,
                &mut Vec::new(),
            );
            let max = crate::inspect::compare::MAX_GAIN_FACTOR;
            let gain = if g.gain >= 1.0 / max && g.gain <= max {
                g.gain
            } else {
                f64::NAN
            };
            for (p, px) in warped.chunks_exact_mut(ch).enumerate() {
                if !(valid[p] && inside[p]) {
                    px.fill(f32::NAN);
                }
            }
            Ok((warped, gain, mean, spread))
        })
        .collect::<Result<_, BenchError>>()?;
    let mut out = Exported {
        shape: [n, h as usize, w as usize, ch],
        sample: Vec::with_capacity(n * spp),
        gain: Vec::with_capacity(n),
        inv_gain: Vec::with_capacity(n),
        mean: Vec::with_capacity(n * spp),
        spread: Vec::with_capacity(n * spp),
        lim,
        low: s.threshold_low as f32,
        rank: s.score_rank as usize,
    };
    for (sv, g, m, sd) in planes {
        out.sample.extend_from_slice(&sv);
        out.gain.push(g);
        // NaN stays NaN: the script skips the situation.
        out.inv_gain.push((1.0 / g) as f32);
        out.mean.extend_from_slice(&m);
        out.spread.extend_from_slice(&sd);
    }
    Ok(out)
}

/// The scoring of `compare`'s one-channel first pass over the exported
/// arrays: bands of [`BAND_PX`] pixels in parallel, every situation over a
/// band with [`score_mono`], the bands' aggregates and statistics joined
/// as `fused::first_pass_mono` joins them.
fn score_stage_fused(d: &Exported) -> (Vec<SituationScore>, PixelAccum) {
    let [n, h, w, _] = d.shape;
    let pixels = h * w;
    let inside = vec![true; pixels];
    let band_rows = (BAND_PX / w.max(1)).max(1);
    let bands: Vec<Range<usize>> = (0..h)
        .step_by(band_rows)
        .map(|y| y * w..(y + band_rows).min(h) * w)
        .collect();
    let parts: Vec<(Rank2Accum, Vec<SituationScore>)> = bands
        .par_iter()
        .map(|band| {
            let mut acc = Rank2Accum::new(band.len());
            let mut stats = vec![SituationScore::default(); n];
            for (i, st) in stats.iter_mut().enumerate() {
                let g = d.gain[i];
                if !g.is_finite() {
                    st.rejected = true;
                    continue;
                }
                let r = i * pixels + band.start..i * pixels + band.end;
                let plane = MonoPlane {
                    a: &d.sample[r.clone()],
                    b: None,
                    plain: None,
                    inside: &inside[band.clone()],
                    mean: &d.mean[r.clone()],
                    spread: &d.spread[r],
                };
                score_mono(&plane, i as u32, g, &d.lim, d.low, &mut acc, st);
            }
            (acc, stats)
        })
        .collect();
    let mut acc = Rank2Accum::new(pixels);
    let mut stats = vec![SituationScore::default(); n];
    for (band, (a, st)) in bands.iter().zip(parts) {
        let r = band.clone();
        acc.top0[r.clone()].copy_from_slice(&a.top0);
        acc.top1[r.clone()].copy_from_slice(&a.top1);
        acc.signed_max[r.clone()].copy_from_slice(&a.signed_max);
        acc.arg_max[r.clone()].copy_from_slice(&a.arg_max);
        acc.sum_abs[r.clone()].copy_from_slice(&a.sum_abs);
        acc.scored[r.clone()].copy_from_slice(&a.scored);
        acc.over_low[r].copy_from_slice(&a.over_low);
        for (s, b) in stats.iter_mut().zip(st) {
            s.rejected |= b.rejected;
            s.outside_px += b.outside_px;
            s.non_finite_px += b.non_finite_px;
            s.saturated_px += b.saturated_px;
            s.dark_px += b.dark_px;
            s.scored_px += b.scored_px;
            s.sum_score += b.sum_score;
            s.max_score = s.max_score.max(b.max_score);
        }
    }
    (stats, acc.into_pixel_accum())
}

/// The plane-at-a-time scoring of every situation over the exported
/// arrays: situations in parallel chunks, one accumulator per worker,
/// merged (as `compare` scores parts of several channels).
fn score_stage(d: &Exported) -> (Vec<SituationScore>, PixelAccum) {
    let [n, h, w, ch] = d.shape;
    let pixels = h * w;
    let spp = pixels * ch;
    let inside = vec![true; pixels];
    let order: Vec<usize> = (0..n).collect();
    let threads = rayon::current_num_threads().max(1);
    let chunk = n.div_ceil(threads * 6).max(8);
    let parts: Vec<(PixelAccum, Vec<(usize, SituationScore)>)> = order
        .par_chunks(chunk)
        .map(|sits| {
            let mut acc = PixelAccum::new(pixels, d.rank);
            let mut stats = Vec::with_capacity(sits.len());
            let mut valid = vec![false; pixels];
            for &i in sits {
                let mut st = SituationScore::default();
                let g = d.inv_gain[i];
                if d.gain[i].is_finite() {
                    let r = i * spp..(i + 1) * spp;
                    let plane = &d.sample[r.clone()];
                    for (v, px) in valid.iter_mut().zip(plane.chunks_exact(ch)) {
                        *v = px.iter().all(|x| x.is_finite());
                    }
                    score_plane(
                        i as u32,
                        plane,
                        &valid,
                        &inside,
                        &d.mean[r.clone()],
                        &d.spread[r],
                        ch,
                        g,
                        &d.lim,
                        d.low,
                        &mut acc,
                        &mut st,
                    );
                } else {
                    st.rejected = true;
                }
                stats.push((i, st));
            }
            (acc, stats)
        })
        .collect();
    let mut stats = vec![SituationScore::default(); n];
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
    (
        stats,
        acc.unwrap_or_else(|| PixelAccum::new(pixels, d.rank)),
    )
}

/// What the script wrote.
#[derive(Debug, Clone, serde::Deserialize)]
struct ScriptResult {
    numpy_version: Option<String>,
    python_version: Option<String>,
    load_s: f64,
    compute_s: Vec<f64>,
    situation_max: Vec<f64>,
    situation_sum: Vec<f64>,
    situation_scored: Vec<u64>,
}

fn read_result(dir: &Path) -> Result<ScriptResult, BenchError> {
    let path = dir.join("numpy_result.json");
    let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
    serde_json::from_str(&text).map_err(|e| BenchError::Other {
        what: path.display().to_string(),
        message: e.to_string(),
    })
}

fn agree(
    dir: &Path,
    res: &ScriptResult,
    sit: &[SituationScore],
    acc: &PixelAccum,
    pixels: usize,
) -> Result<Agreement, BenchError> {
    let np_max = npy::read_raw_f32(&dir.join("maxabs.f32"))?;
    let np_low = npy::read_raw_u32(&dir.join("over_low.u32"))?;
    let ours_max = acc.max_abs();
    let ours_low = acc.over_low();
    let mut a = Agreement::default();
    if np_max.len() != pixels || np_low.len() != pixels {
        return Ok(Agreement {
            max_z_mismatched_px: pixels,
            over_low_mismatched_px: pixels,
            ..a
        });
    }
    for (&o, &n) in ours_max.iter().zip(&np_max) {
        let d = (f64::from(o) - f64::from(n)).abs() / f64::from(o.abs()).max(1.0);
        a.max_z_rel_diff = a.max_z_rel_diff.max(d);
        a.max_z_mismatched_px += usize::from(d > MAX_Z_REL_TOL);
    }
    for (&o, &n) in ours_low.iter().zip(&np_low) {
        a.over_low_total_ours += u64::from(o);
        a.over_low_total_numpy += u64::from(n);
        a.over_low_mismatched_px += usize::from(o != n);
    }
    for (i, s) in sit.iter().enumerate() {
        let (Some(&m), Some(&sum), Some(&scored)) = (
            res.situation_max.get(i),
            res.situation_sum.get(i),
            res.situation_scored.get(i),
        ) else {
            a.situations_mismatched += 1;
            continue;
        };
        let dm = (f64::from(s.max_score) - m).abs() / m.abs().max(1.0);
        if dm > MAX_Z_REL_TOL || s.scored_px != scored {
            a.situations_mismatched += 1;
        }
        let ds = (s.sum_score - sum).abs() / sum.abs().max(1.0);
        a.situation_sum_rel_diff = a.situation_sum_rel_diff.max(ds);
    }
    a.passed = a.max_z_mismatched_px == 0
        && a.over_low_mismatched_px == 0
        && a.situations_mismatched == 0
        && a.situation_sum_rel_diff < 1e-6
        && res.situation_max.len() == sit.len();
    Ok(a)
}
