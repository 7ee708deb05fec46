//! Run time against error for every knob that trades one for the other
//! (issue 8): `abtf-inspect bench`.
//!
//! Why a benchmark of *knobs* rather than of functions: "fast and accurate"
//! is a claim about settings an operator can choose (how frames are
//! resampled, how samples are stored, which situations are scored, what is
//! uploaded for rendering, how many golden parts are learnt), and each
//! setting moves both the run time and the error. So every knob is run
//! over its settings on the same parts of the virtual rig, which knows the
//! truth, and each setting becomes one point of run time against error;
//! the points no other setting beats in both are the Pareto front
//! ([`table::pareto_front`]), marked in the CSV and the plots.
//!
//! The knobs ([`Knob`]):
//!
//! - [`resampling`]: back-rotation nearest / bilinear / Catmull-Rom against
//!   the sub-pixel position error of small features and the error against
//!   the noise-free plane the virtual rig renders directly in the ABTF frame;
//! - [`storage`]: the ABTF sample type against relighting error, detection
//!   metrics and file size;
//! - [`selection`]: situation subsets (`all`, `auto:N`, a list) and
//!   coarse-to-fine against detection metrics (the `eval` metrics);
//! - [`render_skip`]: needed-only upload (or loading, on the CPU renderer)
//!   against uploading everything;
//! - [`golden_count`]: the number of golden parts against false rejects.
//!
//! And, in the same run, the peer baseline ([`numpy`]): the per-pixel,
//! per-situation golden comparison a user would write in NumPy
//! (`benches/numpy_compare.py`), timed on the same exported data side by
//! side with the corresponding stage of `compare` and with the whole
//! `compare`, the results checked to agree.
//!
//! `--stress` runs the numerical stability suite ([`stress`]) at its long
//! sizes; the quick sizes run in `tests/stress.rs`. [`fuzz`] holds the
//! byte-slice entry points of the fuzz targets in `fuzz/`.

pub mod fuzz;
pub mod golden_count;
pub mod npy;
pub mod numpy;
pub mod page;
pub mod parts;
pub mod plot;
pub mod render_skip;
pub mod resampling;
pub mod selection;
pub mod storage;
pub mod stress;
pub mod table;

use crate::abtf::{AbtfError, SampleType};
use crate::build::BuildError;
use crate::golden::GoldenError;
use crate::inspect::CompareError;
use crate::profile::{Profile, ProfileError};
use crate::render::RenderError;
use crate::rig::RigError;
use crate::rig::sim::{DefectKind, Severity};
use parts::{PartCounts, PartSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;
pub use table::{Cell, KnobTable, PlotSpec};

/// The knobs (and the baseline) a run can measure.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum)]
pub enum Knob {
    Resample,
    SampleType,
    Situations,
    Render,
    GoldenParts,
    Numpy,
}

impl Knob {
    pub const ALL: [Knob; 6] = [
        Knob::Resample,
        Knob::SampleType,
        Knob::Situations,
        Knob::Render,
        Knob::GoldenParts,
        Knob::Numpy,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Knob::Resample => "resample",
            Knob::SampleType => "sample-type",
            Knob::Situations => "situations",
            Knob::Render => "render",
            Knob::GoldenParts => "golden-parts",
            Knob::Numpy => "numpy",
        }
    }

    /// Whether the knob needs the scanned detection parts.
    fn needs_parts(self) -> bool {
        matches!(
            self,
            Knob::SampleType | Knob::Situations | Knob::Render | Knob::GoldenParts
        )
    }
}

/// Why the benchmark could not run; names the file or value at fault.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("bench: {0}")]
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
    #[error("{0}")]
    Render(Box<RenderError>),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{what}: {message}")]
    Other { what: String, message: String },
}

macro_rules! boxed_from {
    ($($t:ty => $v:ident),*) => {$(
        impl From<$t> for BenchError {
            fn from(e: $t) -> Self {
                BenchError::$v(Box::new(e))
            }
        }
    )*};
}
boxed_from!(ProfileError => Profile, RigError => Rig, GoldenError => Golden,
    CompareError => Compare, AbtfError => Abtf, RenderError => Render);

pub(crate) fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BenchError + '_ {
    move |source| BenchError::Io {
        path: path.to_path_buf(),
        source,
    }
}

pub(crate) fn remove_dir(dir: &Path) -> Result<(), BenchError> {
    match std::fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io_err(dir)(e)),
    }
}

static UNIQUE: AtomicU64 = AtomicU64::new(0);

/// A process-unique number for scratch names.
pub(crate) fn unique_suffix() -> u64 {
    UNIQUE.fetch_add(1, Ordering::Relaxed)
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), BenchError> {
    std::fs::write(path, bytes).map_err(io_err(path))
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchConfig {
    /// Geometry, acquisition, nuisances and inspection of the detection
    /// parts (`sim.material` is replaced by each of `materials`).
    pub profile: Profile,
    pub materials: Vec<String>,
    pub seed: u64,
    pub out_dir: PathBuf,
    /// The quick plan (recorded in the page).
    pub quick: bool,
    pub counts: PartCounts,
    /// Golden parts of the models of the sample-type, situations and render
    /// knobs.
    pub golden_parts: usize,
    /// Model sizes of the golden-parts knob (each ≤ `counts.golden`).
    pub golden_counts: Vec<usize>,
    /// Timing repeats (medians are reported).
    pub repeats: usize,
    pub knobs: Vec<Knob>,
    /// Profile of the NumPy baseline's data.
    pub numpy_profile: Profile,
    /// The Python interpreter for the baseline; `None`: the first of
    /// [`numpy::PYTHON_CANDIDATES`] that imports numpy.
    pub python: Option<String>,
    /// Also run the numerical stability suite at its long sizes.
    pub stress: bool,
    /// Keep the scanned ABTFs and golden models (`work/`).
    pub keep_work: bool,
}

impl BenchConfig {
    /// The full plan: the eval materials, every class at every severity,
    /// 2 parts per cell, 8 good test parts, golden models of up to 8 parts,
    /// 5 timing repeats, the NumPy baseline on `default.toml` data.
    pub fn full(profile: Profile, seed: u64, out_dir: PathBuf) -> Result<Self, BenchError> {
        Ok(Self {
            profile,
            materials: crate::eval::DEFAULT_MATERIALS
                .iter()
                .map(|s| s.to_string())
                .collect(),
            seed,
            out_dir,
            quick: false,
            counts: PartCounts {
                classes: DefectKind::ALL.to_vec(),
                severities: crate::eval::plan::SEVERITIES.to_vec(),
                per_cell: 2,
                good: 8,
                golden: 8,
            },
            golden_parts: 3,
            golden_counts: vec![1, 2, 3, 5, 8],
            repeats: 5,
            knobs: Knob::ALL.to_vec(),
            numpy_profile: builtin("default")?,
            python: None,
            stress: false,
            keep_work: false,
        })
    }

    /// The quick plan (≤ 2 min in release on 2 cores): the profile's own
    /// material, one moderate defect per class, 3 good test parts, golden
    /// models of up to 5 parts, 3 timing repeats, the NumPy baseline on the
    /// profile's own data.
    pub fn quick(profile: Profile, seed: u64, out_dir: PathBuf) -> Result<Self, BenchError> {
        let material = profile.sim.material.clone();
        let numpy_profile = profile.clone();
        Ok(Self {
            materials: vec![material],
            quick: true,
            counts: PartCounts {
                classes: DefectKind::ALL.to_vec(),
                severities: vec![Severity::Moderate],
                per_cell: 1,
                good: 3,
                golden: 5,
            },
            golden_counts: vec![1, 2, 3, 5],
            repeats: 3,
            numpy_profile,
            ..Self::full(profile, seed, out_dir)?
        })
    }

    fn validate(&self) -> Result<(), BenchError> {
        if self.materials.is_empty() {
            return Err(BenchError::Config("no materials".into()));
        }
        for m in &self.materials {
            if !crate::profile::MATERIALS.contains(&m.as_str()) {
                return Err(BenchError::Config(format!(
                    "unknown material `{m}` (expected one of {})",
                    crate::profile::MATERIALS.join(", ")
                )));
            }
        }
        if self.golden_parts == 0 || self.golden_parts > self.counts.golden {
            return Err(BenchError::Config(format!(
                "golden parts {} must be 1..={} (the golden candidates scanned)",
                self.golden_parts, self.counts.golden
            )));
        }
        if let Some(&k) = self
            .golden_counts
            .iter()
            .find(|&&k| k == 0 || k > self.counts.golden)
        {
            return Err(BenchError::Config(format!(
                "golden count {k} must be 1..={}",
                self.counts.golden
            )));
        }
        if self.counts.good == 0 {
            return Err(BenchError::Config(
                "good parts: 0 (false rejects need good test parts)".into(),
            ));
        }
        if self.repeats == 0 {
            return Err(BenchError::Config("repeats: 0".into()));
        }
        if self.knobs.is_empty() && !self.stress {
            return Err(BenchError::Config("nothing to run (no knobs)".into()));
        }
        Ok(())
    }
}

fn builtin(name: &str) -> Result<Profile, BenchError> {
    Profile::builtin(name).ok_or_else(|| BenchError::Config(format!("no shipped profile `{name}`")))
}

/// What a run produced (also written to `out_dir`).
#[derive(Debug, Clone)]
pub struct BenchReport {
    pub out_dir: PathBuf,
    pub tables: Vec<KnobTable>,
    /// The peer baseline, when it ran (or why it did not).
    pub numpy: Option<numpy::NumpyOutcome>,
    pub stress: Vec<stress::StressOutcome>,
    pub total_s: f64,
    /// `index.html`.
    pub page: PathBuf,
    /// The Markdown summary (also printed).
    pub summary: String,
}

/// Progress lines for a front end (sent from the driving thread).
pub type Progress<'a> = &'a dyn Fn(&str);

/// Run the benchmark of `cfg` and write its outputs.
pub fn run_bench(cfg: &BenchConfig, progress: Progress<'_>) -> Result<BenchReport, BenchError> {
    let t0 = Instant::now();
    cfg.validate()?;
    prepare_out_dir(&cfg.out_dir)?;
    let work = cfg.out_dir.join("work");
    std::fs::create_dir_all(&work).map_err(io_err(&work))?;
    let mut tables = Vec::new();
    let wants = |k: Knob| cfg.knobs.contains(&k);

    if wants(Knob::Resample) {
        progress("resample: back-rotation methods against sub-pixel error");
        tables.push(resampling::run(cfg, &work.join("resample"), progress)?);
    }

    let types = [
        SampleType::U8,
        SampleType::U16,
        SampleType::F16,
        SampleType::F32,
    ];
    let mut numpy_data: Option<numpy::Inputs> = None;
    if cfg.knobs.iter().any(|k| k.needs_parts()) {
        let mut sets: Vec<PartSet> = Vec::new();
        for m in &cfg.materials {
            progress(&format!("scanning the {m} parts"));
            let dir = work.join(m);
            let set = parts::scan_material(
                &cfg.profile,
                m,
                cfg.seed,
                &cfg.counts,
                &types,
                &dir,
                progress,
            )?;
            sets.push(set);
        }
        if wants(Knob::SampleType) {
            progress("sample-type: u8 / u16 / f16 / f32");
            tables.push(storage::run(cfg, &sets, &work, progress)?);
        }
        if wants(Knob::Situations) {
            progress("situations: subsets and coarse-to-fine");
            tables.push(selection::run(cfg, &sets, &work, progress)?);
        }
        if wants(Knob::GoldenParts) {
            progress("golden-parts: model size against false rejects");
            tables.push(golden_count::run(cfg, &sets, &work, progress)?);
        }
        if wants(Knob::Render) {
            progress("render: needed-only against full upload");
            tables.extend(render_skip::run(cfg, &sets, &work, progress)?);
        }
        // The NumPy baseline reuses the first material's parts when they
        // were scanned with its profile.
        if wants(Knob::Numpy) && cfg.numpy_profile == cfg.profile {
            numpy_data = Some(numpy::Inputs::from_set(&sets[0], cfg.golden_parts));
        }
    }
    let numpy = if wants(Knob::Numpy) {
        progress("numpy: the peer baseline");
        Some(numpy::run(cfg, numpy_data, &work.join("numpy"), progress)?)
    } else {
        None
    };
    if let Some(n) = &numpy {
        tables.push(n.table());
    }

    let stress = if cfg.stress {
        progress("stress: the long numerical stability suite");
        let scratch = stress::scratch_dir(&work.join("stress"));
        let s = stress::run_all(stress::Size::Long, &scratch, progress);
        remove_dir(&scratch)?;
        tables.push(stress::table(&s));
        s
    } else {
        Vec::new()
    };

    if !cfg.keep_work {
        remove_dir(&work)?;
    }
    for t in &tables {
        let path = cfg.out_dir.join(format!("{}.csv", t.name));
        write_file(&path, t.to_csv().as_bytes())?;
    }
    let total_s = t0.elapsed().as_secs_f64();
    let summary = page::summary_markdown(cfg, &tables, numpy.as_ref(), total_s);
    write_file(&cfg.out_dir.join("summary.md"), summary.as_bytes())?;
    let html = page::page(cfg, &tables, numpy.as_ref(), total_s, chrono::Utc::now());
    let page_path = cfg.out_dir.join("index.html");
    write_file(&page_path, html.as_bytes())?;
    Ok(BenchReport {
        out_dir: cfg.out_dir.clone(),
        tables,
        numpy,
        stress,
        total_s,
        page: page_path,
        summary,
    })
}

/// Create the output folder, or reuse one holding an earlier bench run
/// (its work folder is replaced); refuse any other non-empty folder.
fn prepare_out_dir(out: &Path) -> Result<(), BenchError> {
    match std::fs::read_dir(out) {
        Ok(mut entries) => {
            let empty = entries.next().is_none();
            if !empty && !out.join("index.html").is_file() {
                return Err(BenchError::Config(format!(
                    "{}: exists and holds no earlier bench results (index.html); give an empty or new folder",
                    out.display()
                )));
            }
            remove_dir(&out.join("work"))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            std::fs::create_dir_all(out).map_err(io_err(out))
        }
        Err(e) => Err(io_err(out)(e)),
    }
}

/// Command-line arguments of `abtf-inspect bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// The quick plan (about 1-2 minutes in release on 2 cores).
    #[arg(long)]
    pub quick: bool,
    /// Also run the numerical stability suite at its long sizes (10,000
    /// golden parts, finer angle sweeps).
    #[arg(long)]
    pub stress: bool,
    /// Run only these knobs, comma-separated (resample, sample-type,
    /// situations, render, golden-parts, numpy); with --stress alone, none.
    #[arg(long, value_delimiter = ',', value_enum)]
    pub only: Option<Vec<Knob>>,
    /// Seed of the parts (every part's seed derives from it, as in eval).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output folder (default: reports/bench/<UTC time>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Profile of the detection parts (its material is the quick plan's).
    #[arg(long, default_value = "quick")]
    pub profile: String,
    /// Materials, comma-separated (default: quick: the profile's; full:
    /// brushed-steel,coated-plastic,woven-textile).
    #[arg(long, value_delimiter = ',')]
    pub materials: Option<Vec<String>>,
    /// Profile of the NumPy baseline's data (default: quick: --profile;
    /// full: default).
    #[arg(long)]
    pub numpy_profile: Option<String>,
    /// Python interpreter with NumPy for the baseline (default: the first of
    /// python3 on PATH and /usr/bin/python3 that imports numpy).
    #[arg(long)]
    pub python: Option<String>,
    /// Timing repeats (medians are reported).
    #[arg(long)]
    pub repeats: Option<usize>,
    /// Keep the scanned ABTFs and golden models in OUT/work.
    #[arg(long)]
    pub keep_work: bool,
}

impl BenchArgs {
    /// The configuration these arguments ask for.
    pub fn config(&self) -> Result<BenchConfig, BenchError> {
        let profile = Profile::resolve(&self.profile)?;
        let out = self.out.clone().unwrap_or_else(|| {
            PathBuf::from("reports")
                .join("bench")
                .join(chrono::Utc::now().format("%Y%m%dT%H%M%SZ").to_string())
        });
        let mut cfg = if self.quick {
            BenchConfig::quick(profile, self.seed, out)?
        } else {
            BenchConfig::full(profile, self.seed, out)?
        };
        if let Some(m) = &self.materials {
            cfg.materials = m.iter().map(|s| s.trim().to_string()).collect();
        }
        if let Some(p) = &self.numpy_profile {
            cfg.numpy_profile = Profile::resolve(p)?;
        }
        if let Some(r) = self.repeats {
            cfg.repeats = r;
        }
        match &self.only {
            Some(k) => cfg.knobs = k.clone(),
            None if self.stress && !self.quick => {
                // `bench --stress` alone: the stability suite only.
                cfg.knobs = Vec::new();
            }
            None => {}
        }
        cfg.python = self.python.clone();
        cfg.stress = self.stress;
        cfg.keep_work = self.keep_work;
        Ok(cfg)
    }
}

/// `abtf-inspect bench`: run, print progress to stderr and the summary to
/// stdout. Exit status 0 when the benchmark ran (whatever its numbers);
/// a failed stress case is an error.
pub fn run(args: &BenchArgs) -> Result<BenchReport, BenchError> {
    let cfg = args.config()?;
    eprintln!(
        "bench: {} plan, profile {} with materials {}, knobs {}{}; output in {}",
        if cfg.quick { "quick" } else { "full" },
        cfg.profile.name,
        cfg.materials.join(", "),
        if cfg.knobs.is_empty() {
            "none".to_string()
        } else {
            cfg.knobs
                .iter()
                .map(|k| k.name())
                .collect::<Vec<_>>()
                .join(", ")
        },
        if cfg.stress { ", stress suite" } else { "" },
        cfg.out_dir.display()
    );
    let t0 = Instant::now();
    let report = run_bench(&cfg, &|line| {
        eprintln!("bench: [{:>6.1} s] {line}", t0.elapsed().as_secs_f64());
    })?;
    println!("{}", report.summary);
    println!("wrote {}", report.page.display());
    let failed: Vec<&str> = report
        .stress
        .iter()
        .filter(|s| !s.passed)
        .map(|s| s.name.as_str())
        .collect();
    if !failed.is_empty() {
        return Err(BenchError::Other {
            what: "stress".into(),
            message: format!(
                "{} case(s) failed: {} (see {})",
                failed.len(),
                failed.join(", "),
                report.page.display()
            ),
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn args_give_the_config() {
        use clap::Parser;
        #[derive(clap::Parser)]
        struct Cli {
            #[command(flatten)]
            bench: BenchArgs,
        }
        let cli = Cli::parse_from(["x", "--quick", "--only", "resample,numpy", "--out", "o"]);
        let cfg = cli.bench.config().unwrap();
        assert!(cfg.quick);
        assert_eq!(cfg.knobs, [Knob::Resample, Knob::Numpy]);
        assert_eq!(cfg.materials, ["coated-plastic"]);
        assert_eq!(cfg.numpy_profile.name, "quick");
        assert_eq!(cfg.out_dir, PathBuf::from("o"));
        let full = Cli::parse_from(["x"]).bench.config().unwrap();
        assert_eq!(full.materials.len(), 3);
        assert_eq!(full.numpy_profile.name, "default");
        assert_eq!(full.knobs.len(), Knob::ALL.len());
        let stress = Cli::parse_from(["x", "--stress"]).bench.config().unwrap();
        assert!(stress.knobs.is_empty() && stress.stress);
        let mut bad = cfg.clone();
        bad.materials = vec!["marble".into()];
        assert!(matches!(bad.validate(), Err(BenchError::Config(m)) if m.contains("marble")));
        bad = cfg;
        bad.golden_counts = vec![9];
        assert!(matches!(bad.validate(), Err(BenchError::Config(m)) if m.contains('9')));
    }
}
