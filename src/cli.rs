//! Command-line front end (DESIGN.md "Command line", contract).

use abtf_inspect::abtf::{self, AbtfReader, SampleType};
use abtf_inspect::build::{BuildOptions, BuildReport, build_abtf};
use abtf_inspect::golden::{GoldenOptions, build_golden};
use abtf_inspect::inspect::{CompareOptions, CompareResult, Verdict, compare};
use abtf_inspect::profile::{Profile, Resample, SituationSelection};
use abtf_inspect::rig::FrameSource;
use abtf_inspect::rig::folder::{FolderRig, TeeSource};
use abtf_inspect::rig::sim::{DefectSpec, SimRig, rotation_across_tolerance};
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser, Debug)]
#[command(
    name = "abtf-inspect",
    version,
    about = "Surface-damage inspection from approximate BTFs (multi-light turntable rig)",
    long_about = "Surface-damage inspection from approximate BTFs (multi-light turntable rig).\n\nWith no command, opens the operator station (a terminal UI: scan, PASS/FAIL, views, reports, history; docs/tui.md). Exit status: 0 success (compare: pass), 1 compare verdict fail, 2 error. Contracts: docs/DESIGN.md."
)]
struct Cli {
    /// No progress bars on stderr (they are hidden anyway when stderr is
    /// not a terminal).
    #[arg(long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Option<Command>,
}

/// Progress on stderr for the long commands: drawn only when stderr is a
/// terminal and `--quiet` is not given.
mod progress {
    use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
    use std::sync::atomic::{AtomicBool, Ordering};

    static QUIET: AtomicBool = AtomicBool::new(false);

    pub fn set_quiet(q: bool) {
        QUIET.store(q, Ordering::Relaxed);
    }

    fn target() -> ProgressDrawTarget {
        if QUIET.load(Ordering::Relaxed) {
            ProgressDrawTarget::hidden()
        } else {
            // indicatif hides it when stderr is not a terminal.
            ProgressDrawTarget::stderr()
        }
    }

    /// A bar of `total` steps labelled `what`.
    pub fn bar(total: u64, what: &str) -> ProgressBar {
        let b = ProgressBar::with_draw_target(Some(total), target());
        b.set_style(
            ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} ETA {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        b.set_message(what.to_string());
        b
    }

    /// A spinner with the elapsed time, for steps without a count.
    pub fn spinner(what: &str) -> ProgressBar {
        let b = ProgressBar::with_draw_target(None, target());
        b.set_style(
            ProgressStyle::with_template("{spinner} {msg} {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_spinner()),
        );
        b.set_message(what.to_string());
        b.enable_steady_tick(std::time::Duration::from_millis(120));
        b
    }
}

/// A [`FrameSource`] that advances a progress bar per frame loaded.
struct BarSource<'a> {
    inner: &'a dyn abtf_inspect::rig::FrameSource,
    bar: indicatif::ProgressBar,
}

impl abtf_inspect::rig::FrameSource for BarSource<'_> {
    fn geometry(&self) -> &abtf_inspect::rig::CaptureGeometry {
        self.inner.geometry()
    }
    fn frames(&self) -> &[abtf_inspect::rig::FrameInfo] {
        self.inner.frames()
    }
    fn load(
        &self,
        index: usize,
    ) -> Result<abtf_inspect::image_buf::ImageF32, abtf_inspect::rig::RigError> {
        let r = self.inner.load(index);
        self.bar.inc(1);
        r
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn sensor(&self) -> Option<abtf_inspect::rig::DeclaredSensor> {
        self.inner.sensor()
    }
}

#[derive(Subcommand, Debug)]
enum Command {
    /// End to end on the virtual rig.
    Demo {
        /// Output folder (default: reports/demo-<UTC time>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Profile to scan with.
        #[arg(long, default_value = "default")]
        profile: String,
    },
    /// Scan a part with a rig and build its ABTF.
    Scan {
        /// Profile file or shipped profile name (default, quick, line-512).
        #[arg(long)]
        profile: String,
        /// Part id (stored in the ABTF metadata).
        #[arg(long)]
        part: String,
        /// Rig: sim (virtual rig), folder:DIR (a capture folder) or command.
        #[arg(long, default_value = "sim")]
        rig: String,
        /// Seed of the virtual rig (placement, drift, noise).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Defect to inject on the virtual rig, KIND[:key=val,...]; repeatable.
        #[arg(long = "defect")]
        defects: Vec<String>,
        /// Virtual rig: place the part turned by this many degrees instead of
        /// the seed's draw (the shift is still the seed's), e.g. to build a
        /// golden model from parts that span the placement tolerance.
        #[arg(long, allow_hyphen_values = true)]
        rotation: Option<f64>,
        /// Also write the raw images as a capture folder (for --rig command:
        /// the capture folder, default OUT with the extension .captures).
        #[arg(long)]
        keep_captures: Option<PathBuf>,
        /// Write the virtual rig's ground-truth defect mask (ABTF frame) here.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// Continue an interrupted scan in its capture folder (--rig command,
        /// or --rig sim with --keep-captures); see docs/rigs.md.
        #[arg(long)]
        resume: bool,
        /// The ABTF file to write (replaced whole when the scan is done).
        #[arg(long)]
        out: PathBuf,
        /// Replace --out even when it is not a regular file (a device node,
        /// a FIFO, a folder).
        #[arg(long)]
        force: bool,
    },
    /// Build an ABTF from a capture folder.
    Build {
        /// The capture folder (images + capture.csv or an .lp file;
        /// docs/DESIGN.md, "Capture folder").
        capture_dir: PathBuf,
        /// The ABTF file to write.
        #[arg(long)]
        out: PathBuf,
        /// Profile for acquisition settings and geometry defaults.
        #[arg(long)]
        profile: Option<String>,
        /// Override the profile's resampling.
        #[arg(long, value_enum)]
        resample: Option<ResampleArg>,
        /// Override the profile's sample type.
        #[arg(long, value_enum)]
        sample_type: Option<SampleTypeArg>,
        /// Replace --out even when it is not a regular file.
        #[arg(long)]
        force: bool,
    },
    /// Learn (or extend) a golden model from good parts; every change is
    /// logged in the model's audit.csv (docs/golden-format.md).
    Golden {
        /// The golden model folder.
        #[arg(long)]
        out: PathBuf,
        /// Good parts' ABTF files; all are registered to the first.
        #[arg(required_unless_present = "remove")]
        parts: Vec<PathBuf>,
        /// Add the parts to the existing model at --out instead of creating
        /// one. Each part is compared with the model first; one that does
        /// not pass is refused unless --force (with --reason).
        #[arg(long, conflicts_with = "remove")]
        extend: bool,
        /// Replace an existing model at --out (its audit log is kept).
        #[arg(long, conflicts_with_all = ["extend", "remove"])]
        replace: bool,
        /// --extend: add parts that fail (or cannot be judged) against the
        /// current model anyway; needs --reason.
        #[arg(long, requires = "extend")]
        force: bool,
        /// Why (recorded in the audit log): required with --force for a part
        /// that did not pass, optional otherwise.
        #[arg(long, value_name = "TEXT")]
        reason: Option<String>,
        /// Take the part with this part id (or ABTF path) out of the model
        /// (rebuilt from the other parts' files); repeatable.
        #[arg(long, value_name = "ID")]
        remove: Vec<String>,
        /// Profile for the noise model (default: the profile named in the first part).
        #[arg(long)]
        profile: Option<String>,
    },
    /// Inspect a part against a golden model (exit 0 pass, 1 fail, 2 error).
    Compare {
        /// The golden model folder.
        #[arg(long)]
        golden: PathBuf,
        /// The part's ABTF.
        #[arg(long)]
        sample: PathBuf,
        /// Results folder (summary.json, defects.csv, situations.csv, anomaly.png, mask.png).
        #[arg(long)]
        out: PathBuf,
        /// Inspection profile (default: the profile named in the sample).
        #[arg(long)]
        profile: Option<String>,
        /// Situations to score: all, auto:N (N chosen from the golden
        /// spread) or plane indices i,j,k (default: the profile's
        /// inspection.situations).
        #[arg(long)]
        situations: Option<String>,
        /// Coarse-to-fine: score a quarter of the situations everywhere,
        /// the rest only in suspicious tiles (default: the profile's
        /// inspection.coarse_to_fine).
        #[arg(long)]
        coarse_to_fine: bool,
        /// Replace --out even when it is not a results folder of compare.
        #[arg(long)]
        force: bool,
        /// History database to record the inspection in (default: the
        /// workspace's reports/history.sqlite, the station's).
        #[arg(long, value_name = "PATH", conflicts_with = "no_history")]
        history: Option<PathBuf>,
        /// Do not record the inspection in a history database.
        #[arg(long)]
        no_history: bool,
    },
    /// Accuracy benchmark on the virtual rig: multi-light against two single-image baselines.
    Eval(abtf_inspect::eval::EvalArgs),
    /// Run time against error for every knob, the NumPy baseline and the stability suite.
    Bench(abtf_inspect::bench::BenchArgs),
    /// Write the HTML + CSV report of a compare results folder.
    Report(abtf_inspect::report::ReportArgs),
    /// Header, situations, size and checksums of an ABTF file.
    Info {
        /// The ABTF file (a regular file; a folder or device is refused).
        file: PathBuf,
        /// Skip verifying the plane checksums.
        #[arg(long)]
        no_verify: bool,
    },
    /// Relight an ABTF (or a compare folder's views) offscreen.
    Render(abtf_inspect::render::cli::RenderArgs),
    /// List the station's inspection history (reports/history.sqlite).
    History(abtf_inspect::history::HistoryArgs),
    /// Calibrate the rig: turntable rotation centre, chrome-sphere light directions.
    Calibrate(abtf_inspect::calibrate::CalibrateArgs),
    /// Relighting accuracy at held-out lights (leave-one-out, virtual grid) against a PTM fit.
    RelightEval(abtf_inspect::relight_eval::RelightEvalArgs),
    /// Export an ABTF as a PTM_1.2 file (RGB or LRGB) for RTI viewers.
    ExportPtm(abtf_inspect::ptm::ExportPtmArgs),
    /// Export an ABTF as an HSH .rti file (hemispherical harmonics) for RTIViewer.
    ExportRti(abtf_inspect::hsh::ExportRtiArgs),
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum ResampleArg {
    Nearest,
    Bilinear,
    Bicubic,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
enum SampleTypeArg {
    U8,
    U16,
    F16,
    F32,
}

impl From<ResampleArg> for Resample {
    fn from(r: ResampleArg) -> Self {
        match r {
            ResampleArg::Nearest => Resample::Nearest,
            ResampleArg::Bilinear => Resample::Bilinear,
            ResampleArg::Bicubic => Resample::Bicubic,
        }
    }
}

impl From<SampleTypeArg> for SampleType {
    fn from(s: SampleTypeArg) -> Self {
        match s {
            SampleTypeArg::U8 => SampleType::U8,
            SampleTypeArg::U16 => SampleType::U16,
            SampleTypeArg::F16 => SampleType::F16,
            SampleTypeArg::F32 => SampleType::F32,
        }
    }
}

/// Outcome of a command, mapped to the exit status.
enum Outcome {
    Ok,
    /// `compare`: the part failed inspection.
    Fail,
}

pub fn main_with_args(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let cli = match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    match run(cli) {
        Ok(Outcome::Ok) => ExitCode::SUCCESS,
        Ok(Outcome::Fail) => ExitCode::from(1),
        Err(e) => {
            eprintln!("abtf-inspect: error: {}", error_text(&e));
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<Outcome> {
    progress::set_quiet(cli.quiet);
    let Some(command) = cli.command else {
        abtf_inspect::tui::run(&abtf_inspect::tui::TuiOptions::default())?;
        return Ok(Outcome::Ok);
    };
    // Interrupts remove the temporaries of the outputs being written.
    abtf_inspect::fsutil::install_signal_cleanup().context("cannot install the signal handlers")?;
    match command {
        Command::Demo { out, profile } => demo(out, &profile),
        Command::Scan {
            profile,
            part,
            rig,
            seed,
            defects,
            rotation,
            keep_captures,
            truth,
            resume,
            out,
            force,
        } => {
            let out = file_output(&out, force)?;
            let profile = load_profile(&profile)?;
            let report = scan(
                &profile,
                &part,
                &rig,
                SimPart {
                    seed,
                    defects: &defects,
                    rotation_deg: rotation,
                },
                keep_captures.as_deref(),
                truth.as_deref(),
                &out,
                resume,
            )?;
            print_build(&report);
            Ok(Outcome::Ok)
        }
        Command::Build {
            capture_dir,
            out,
            profile,
            resample,
            sample_type,
            force,
        } => {
            let out = file_output(&out, force)?;
            let profile = profile.as_deref().map(load_profile).transpose()?;
            let rig = FolderRig::open(&capture_dir, profile.as_ref())
                .with_context(|| format!("cannot read capture folder {}", capture_dir.display()))?;
            let mut opts = build_options(profile.as_ref());
            if let Some(r) = resample {
                opts.resample = r.into();
            }
            if let Some(s) = sample_type {
                opts.sample_type = s.into();
            }
            let report = build_from(&rig, &opts, None, &out)
                .with_context(|| format!("cannot build {}", out.display()))?;
            print_build(&report);
            Ok(Outcome::Ok)
        }
        Command::Golden {
            out,
            parts,
            extend,
            replace,
            force,
            reason,
            remove,
            profile,
        } => {
            let out = golden_output(&out)?;
            if !remove.is_empty() {
                return remove_golden_parts(&out, &remove, reason.as_deref());
            }
            refuse_duplicate_parts(&parts, extend.then_some(out.as_path()))?;
            let (profile, source) = match profile {
                Some(p) => (load_profile(&p)?, format!("--profile {p}")),
                None => profile_of_part(&parts[0])?,
            };
            let mut opts = GoldenOptions::from_profile(&profile);
            opts.settings = Some(abtf_inspect::golden::GoldenSettings {
                profile_toml: profile.to_toml_string(),
                source,
            });
            opts.replace = replace;
            opts.audit.reason = reason.clone().unwrap_or_default();
            if extend {
                opts.audit.verdicts =
                    judge_before_extending(&out, &parts, force, reason.as_deref())?;
            }
            let bar = progress::bar(0, "golden");
            let on_progress = |p: &abtf_inspect::golden::GoldenProgress| {
                use abtf_inspect::golden::GoldenProgress as G;
                match p {
                    G::RegistrationImages { done, total } => {
                        bar.set_message("registering");
                        bar.set_length(*total as u64);
                        bar.set_position(*done as u64);
                    }
                    G::Planes { done, total } => {
                        bar.set_message("situations");
                        bar.set_length(*total as u64);
                        bar.set_position(*done as u64);
                    }
                    _ => {}
                }
            };
            let r = if extend {
                abtf_inspect::golden::extend_golden_with_progress(&out, &parts, &opts, &on_progress)
            } else {
                abtf_inspect::golden::build_golden_with_progress(&parts, &out, &opts, &on_progress)
            };
            bar.finish_and_clear();
            let r = r?;
            let version = abtf_inspect::golden::audit::version_of(&r.path).unwrap_or_default();
            println!(
                "golden model {}: {} parts ({} added), {} situations, {}×{}×{}, in {:.2} s; version {}",
                r.path.display(),
                r.part_count,
                r.added.len(),
                r.situations,
                r.width,
                r.height,
                r.channels,
                r.seconds,
                abtf_inspect::golden::audit::short_version(&version)
            );
            Ok(Outcome::Ok)
        }
        Command::Compare {
            golden,
            sample,
            out,
            profile,
            situations,
            coarse_to_fine,
            force,
            history,
            no_history,
        } => {
            let mut profile = match profile {
                Some(p) => load_profile(&p)?,
                None => profile_of_golden(&golden, &sample)?,
            };
            if let Some(spec) = situations {
                profile.inspection.situations = SituationSelection::parse(&spec)
                    .map_err(|e| anyhow::anyhow!("--situations {e}"))?;
            }
            if coarse_to_fine {
                profile.inspection.coarse_to_fine = true;
            }
            let result = compare_part(&golden, &sample, &profile, &out, force)?;
            if !no_history {
                let db = history.unwrap_or_else(abtf_inspect::history::default_db_path);
                record_history(&db, &golden, &profile, &result);
            }
            match result.verdict {
                Verdict::Pass => Ok(Outcome::Ok),
                Verdict::Fail => Ok(Outcome::Fail),
                Verdict::Invalid => bail!(
                    "{}: no verdict: {} (results in {})",
                    sample.display(),
                    result
                        .evidence
                        .cause
                        .as_deref()
                        .unwrap_or("too little was scored"),
                    result.out_dir.display()
                ),
            }
        }
        Command::Eval(args) => {
            if args.unseen_rig {
                abtf_inspect::eval::unseen::run(&args)?;
            } else {
                abtf_inspect::eval::run(&args)?;
            }
            Ok(Outcome::Ok)
        }
        Command::Bench(args) => {
            abtf_inspect::bench::run(&args)?;
            Ok(Outcome::Ok)
        }
        Command::Report(args) => {
            let spin = progress::spinner("writing the report");
            let r = abtf_inspect::report::run_cli(&args);
            spin.finish_and_clear();
            r?;
            Ok(Outcome::Ok)
        }
        Command::Info { file, no_verify } => {
            let reader = AbtfReader::open(&file)?;
            print!("{}", abtf::describe(&reader, !no_verify));
            if !no_verify {
                // Planes verified by describe are not checksummed again.
                let bad: Vec<usize> = reader
                    .verify_all()
                    .iter()
                    .enumerate()
                    .filter(|(_, r)| r.is_err())
                    .map(|(i, _)| i)
                    .collect();
                if let Some(first) = bad.first() {
                    bail!(
                        "{}: {} of {} planes fail their checksum (first: plane {first}); the file is damaged",
                        file.display(),
                        bad.len(),
                        reader.plane_count()
                    );
                }
            }
            Ok(Outcome::Ok)
        }
        Command::Render(args) => {
            let spin = progress::spinner("rendering");
            let r = abtf_inspect::render::cli::run(&args);
            spin.finish_and_clear();
            r?;
            Ok(Outcome::Ok)
        }
        Command::History(args) => {
            abtf_inspect::history::run_cli(&args)?;
            Ok(Outcome::Ok)
        }
        Command::Calibrate(args) => {
            abtf_inspect::calibrate::run_cli(&args)?;
            Ok(Outcome::Ok)
        }
        Command::RelightEval(args) => {
            abtf_inspect::relight_eval::run(&args)?;
            Ok(Outcome::Ok)
        }
        Command::ExportPtm(args) => {
            abtf_inspect::ptm::run_cli(&args)?;
            Ok(Outcome::Ok)
        }
        Command::ExportRti(args) => {
            abtf_inspect::hsh::run_cli(&args)?;
            Ok(Outcome::Ok)
        }
    }
}

/// The profile a golden model is built with when no `--profile` is given,
/// and where it came from: the profile recorded in the part's ABTF; for an
/// ABTF built without one, the capture defaults (geometry and declared
/// sensor from the ABTF); for an ABTF from before profiles were recorded,
/// the shipped profile of its name.
fn profile_of_part(abtf: &Path) -> Result<(Profile, String)> {
    let reader = AbtfReader::open(abtf)?;
    let h = reader.header();
    if let Some(text) = h
        .metadata
        .extra
        .get(abtf_inspect::build::PROFILE_TOML_KEY)
        .and_then(|v| v.as_str())
    {
        let profile = Profile::from_toml_str(text, abtf)
            .with_context(|| format!("the profile recorded in {}", abtf.display()))?;
        return Ok((profile, format!("recorded in {}", abtf.display())));
    }
    let name = &h.metadata.profile;
    if !name.is_empty() {
        if let Some(p) = Profile::builtin(name) {
            return Ok((
                p,
                format!(
                    "shipped profile {name:?} named by {} (it records no profile text)",
                    abtf.display()
                ),
            ));
        }
        bail!(
            "{} was made with profile {name:?} but does not record it, and no shipped profile has that name; pass --profile",
            abtf.display()
        );
    }
    let sensor = abtf_inspect::build::AcquisitionRecord::of(h).and_then(|r| r.sensor);
    let profile = Profile::for_capture(h.width, h.height, h.channels, h.mm_per_px, sensor.as_ref())
        .with_context(|| format!("capture defaults for {}", abtf.display()))?;
    Ok((
        profile,
        format!(
            "defaults: {} was built without a profile (geometry, situations and sensor from the capture)",
            abtf.display()
        ),
    ))
}

/// The profile `compare` inspects with when no `--profile` is given: the
/// one the golden model records; for a model from before it recorded one,
/// the sample's, as `golden` would choose it.
fn profile_of_golden(golden: &Path, sample: &Path) -> Result<Profile> {
    let model = abtf_inspect::golden::GoldenModel::open(golden)?;
    if let Some(s) = &model.info().settings {
        let path = golden.join(abtf_inspect::golden::INFO_FILE);
        return Profile::from_toml_str(&s.profile_toml, &path)
            .with_context(|| format!("the settings recorded in {}", path.display()));
    }
    Ok(profile_of_part(sample)?.0)
}

/// The output rules for a file (`scan --out`, `build --out`): missing or
/// a regular file, else refused unless `--force`; a symbolic link is
/// resolved (and said), and stale temporaries of killed runs are swept.
fn file_output(out: &Path, force: bool) -> Result<PathBuf> {
    use abtf_inspect::fsutil::{OutputKind, check_output, sweep_stale};
    let o = check_output(out, OutputKind::File, force, &|_| Ok(()))?;
    if let Some(note) = &o.note {
        eprintln!("note: {note}");
    }
    for p in sweep_stale(&o.path) {
        eprintln!("note: removed {}, left by an interrupted run", p.display());
    }
    Ok(o.path)
}

/// The output rules for a golden model folder: a symbolic link is resolved
/// (so `--extend` updates the linked model, never replaces the link);
/// whether the folder may be created, replaced or extended is the golden
/// builder's to say. Stale temporaries of killed runs are swept.
fn golden_output(out: &Path) -> Result<PathBuf> {
    use abtf_inspect::fsutil::{OutputKind, check_output, sweep_stale};
    let o = check_output(out, OutputKind::Folder, true, &|_| Ok(()))?;
    if let Some(note) = &o.note {
        eprintln!("note: {note}");
    }
    for p in sweep_stale(&o.path) {
        eprintln!("note: removed {}, left by an interrupted run", p.display());
    }
    Ok(o.path)
}

/// The same part twice in a golden model would count its noise as the
/// parts' spread: refuse a part given twice (the same file, or a copy: the
/// same header checksum, which covers the metadata and every plane's
/// checksum), and for `--extend` one the model already holds.
fn refuse_duplicate_parts(parts: &[PathBuf], extend: Option<&Path>) -> Result<()> {
    let mut seen: Vec<(PathBuf, PathBuf, u32)> = Vec::new();
    if let Some(dir) = extend
        && let Ok(model) = abtf_inspect::golden::GoldenModel::open(dir)
    {
        for p in model.parts() {
            let path = PathBuf::from(&p.path);
            if let Ok(real) = std::fs::canonicalize(&path) {
                let crc = AbtfReader::open(&real).map_or(0, |r| r.header_crc());
                seen.push((path, real, crc));
            }
        }
    }
    for part in parts {
        let reader = AbtfReader::open(part)?;
        let real = std::fs::canonicalize(part)
            .with_context(|| format!("cannot resolve {}", part.display()))?;
        let crc = reader.header_crc();
        if let Some((first, _, _)) = seen
            .iter()
            .find(|(_, r, c)| *r == real || (*c == crc && crc != 0))
        {
            bail!(
                "{}: the same part as {} (the same file or an identical copy); a golden model takes each part once",
                part.display(),
                first.display()
            );
        }
        seen.push((part.clone(), real, crc));
    }
    Ok(())
}

/// `compare`'s row in the history database (what the station records
/// too). A history that cannot be written is a warning, never a changed
/// verdict or exit status; the journal beside the database keeps the row
/// when the database is busy (`history::record_durably`).
fn record_history(db: &Path, golden: &Path, profile: &Profile, r: &CompareResult) {
    use abtf_inspect::history::{HistoryRecord, Recorded, record_durably};
    let summary = r.out_dir.join("summary.json");
    let s: serde_json::Value = std::fs::read(&summary)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    let text = |v: &serde_json::Value| v.as_str().unwrap_or_default().to_string();
    let golden_abs = std::fs::canonicalize(golden).unwrap_or_else(|_| golden.to_path_buf());
    let out_abs = std::fs::canonicalize(&r.out_dir).unwrap_or_else(|_| r.out_dir.clone());
    let record = HistoryRecord {
        id: 0,
        part_id: text(&s["sample"]["part_id"]),
        time_utc: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        profile: profile.name.clone(),
        golden: golden_abs.display().to_string(),
        verdict: r.verdict.name().to_string(),
        defect_count: r.defects.len() as u32,
        report_path: String::new(),
        compare_dir: out_abs.display().to_string(),
        golden_version: text(&s["golden"]["version"]),
    };
    match record_durably(db, &record) {
        Ok(Recorded::Stored(_)) => {}
        Ok(Recorded::Journaled { error, journal }) => eprintln!(
            "warning: history: {error}; the row waits in {} for the next open",
            journal.display()
        ),
        Err(e) => eprintln!("warning: history not recorded: {e}"),
    }
}

/// `golden --extend`: each part's verdict against the model as it is now
/// (compared into a temporary folder that is removed after). A part that
/// does not pass is refused unless `force` with a reason: the model would
/// learn its defect and pass it from then on.
fn judge_before_extending(
    golden: &Path,
    parts: &[PathBuf],
    force: bool,
    reason: Option<&str>,
) -> Result<Vec<(PathBuf, String)>> {
    let model = abtf_inspect::golden::GoldenModel::open(golden)?;
    let version = abtf_inspect::golden::audit::short_version(model.version()).to_string();
    drop(model);
    let mut verdicts = Vec::new();
    let mut refused = Vec::new();
    for (i, part) in parts.iter().enumerate() {
        let tmp = std::env::temp_dir().join(format!(
            "abtf-inspect-golden-check-{}-{i}",
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        let profile = profile_of_golden(golden, part)?;
        let opts = CompareOptions::from_profile(&profile);
        let outcome = compare(golden, part, &profile, &tmp, &opts);
        let _ = std::fs::remove_dir_all(&tmp);
        let (verdict, why) = match outcome {
            Ok(r) => {
                let why = match r.verdict {
                    Verdict::Pass => String::new(),
                    Verdict::Fail => {
                        let list: Vec<String> = r
                            .defects
                            .iter()
                            .take(3)
                            .map(|d| format!("{} {:.2} mm²", d.class.name(), d.area_mm2))
                            .collect();
                        format!("FAIL ({} defects: {})", r.defects.len(), list.join(", "))
                    }
                    Verdict::Invalid => format!(
                        "no verdict ({})",
                        r.evidence
                            .cause
                            .as_deref()
                            .unwrap_or("too little was scored")
                    ),
                };
                (r.verdict.name().to_string(), why)
            }
            Err(e) => (
                "unknown".to_string(),
                format!("could not be compared ({e:#})"),
            ),
        };
        if verdict != "pass" {
            eprintln!("{}: {why} against golden version {version}", part.display());
            refused.push(format!("{}: {why}", part.display()));
        }
        verdicts.push((part.clone(), verdict));
    }
    if !refused.is_empty() {
        if !force {
            bail!(
                "{} of {} parts did not pass against {} (version {version}): {}; adding them would teach the model their defects. To add them anyway: --force --reason TEXT (recorded in {})",
                refused.len(),
                parts.len(),
                golden.display(),
                refused.join("; "),
                golden.join(abtf_inspect::golden::AUDIT_FILE).display()
            );
        }
        if reason.is_none_or(|r| r.trim().len() < 3) {
            bail!(
                "--force adds parts that did not pass: say why with --reason TEXT (recorded in {})",
                golden.join(abtf_inspect::golden::AUDIT_FILE).display()
            );
        }
    }
    Ok(verdicts)
}

/// `golden --remove ID`: the model rebuilt from its other parts' ABTF
/// files (the exact model of those parts, as if the removed one had never
/// been added), the removal logged.
fn remove_golden_parts(golden: &Path, remove: &[String], reason: Option<&str>) -> Result<Outcome> {
    use abtf_inspect::golden::GoldenModel;
    let model = GoldenModel::open(golden)?;
    let before = model.version().to_string();
    let mut removed = Vec::new();
    let mut keep = Vec::new();
    for p in model.parts() {
        let hit = remove
            .iter()
            .any(|r| *r == p.part_id || Path::new(r) == Path::new(&p.path));
        if hit {
            removed.push((p.part_id.clone(), p.path.clone()));
        } else {
            keep.push(PathBuf::from(&p.path));
        }
    }
    for r in remove {
        if !removed.iter().any(|(id, path)| id == r || path == r) {
            let ids: Vec<&str> = model.parts().iter().map(|p| p.part_id.as_str()).collect();
            bail!(
                "{}: holds no part {r:?} (it holds {})",
                golden.display(),
                ids.join(", ")
            );
        }
    }
    if keep.is_empty() {
        bail!(
            "{}: removing {} would leave no part; build a new model instead",
            golden.display(),
            remove.join(", ")
        );
    }
    let missing: Vec<String> = keep
        .iter()
        .filter(|p| !p.is_file())
        .map(|p| p.display().to_string())
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: the model is rebuilt from its other parts' files, and these are gone: {}",
            golden.display(),
            missing.join(", ")
        );
    }
    let settings = model.info().settings.clone();
    let profile = match &settings {
        Some(s) => Profile::from_toml_str(&s.profile_toml, &golden.join("golden.json"))
            .with_context(|| format!("the settings recorded in {}", golden.display()))?,
        None => profile_of_part(&keep[0])?.0,
    };
    drop(model);
    let mut opts = GoldenOptions::from_profile(&profile);
    if settings.is_some() {
        opts.settings = settings;
    }
    opts.replace = true;
    opts.audit.removed = removed.clone();
    opts.audit.reason = reason.unwrap_or_default().to_string();
    let r = build_golden(&keep, golden, &opts)?;
    let after = abtf_inspect::golden::audit::version_of(&r.path).unwrap_or_default();
    println!(
        "golden model {}: removed {}; {} parts now, version {} (was {})",
        r.path.display(),
        removed
            .iter()
            .map(|(id, _)| id.as_str())
            .collect::<Vec<_>>()
            .join(", "),
        r.part_count,
        abtf_inspect::golden::audit::short_version(&after),
        abtf_inspect::golden::audit::short_version(&before)
    );
    Ok(Outcome::Ok)
}

/// The error and its causes joined by ": ", each said once: a library
/// error that already writes its cause into its message (`{path}:
/// {source}`) does not get it again from the chain.
fn error_text(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        if text.contains(&c) {
            continue;
        }
        if !text.is_empty() {
            text.push_str(": ");
        }
        text.push_str(&c);
    }
    text
}

fn load_profile(arg: &str) -> Result<Profile> {
    Ok(Profile::resolve(arg)?)
}

fn build_options(profile: Option<&Profile>) -> BuildOptions {
    match profile {
        Some(p) => BuildOptions::from_profile(p),
        None => BuildOptions {
            sample_type: SampleType::F16,
            resample: Resample::Bilinear,
            profile_name: String::new(),
            extra_metadata: Default::default(),
        },
    }
}

/// What the virtual rig draws or is told about a part (`scan --seed`,
/// `--defect`, `--rotation`).
struct SimPart<'a> {
    seed: u64,
    defects: &'a [String],
    /// Placement rotation instead of the seed's draw.
    rotation_deg: Option<f64>,
}

#[allow(clippy::too_many_arguments, reason = "one argument per scan flag")]
fn scan(
    profile: &Profile,
    part: &str,
    rig: &str,
    sim_part: SimPart<'_>,
    keep_captures: Option<&Path>,
    truth: Option<&Path>,
    out: &Path,
    resume: bool,
) -> Result<BuildReport> {
    let opts = build_options(Some(profile));
    let SimPart {
        seed,
        defects,
        rotation_deg,
    } = sim_part;
    if rig != "sim" && rotation_deg.is_some() {
        bail!("--rotation only applies to the virtual rig (--rig sim)");
    }
    if rig == "sim" {
        let defect_args = defects;
        let defects = defects
            .iter()
            .map(|d| {
                d.parse::<DefectSpec>()
                    .with_context(|| format!("invalid --defect {d:?}"))
            })
            .collect::<Result<Vec<_>>>()?;
        let specs = defects;
        let mut sim = SimRig::new(profile, part, seed, specs)?;
        if let Some(r) = rotation_deg {
            if !r.is_finite() || r.abs() > 180.0 {
                bail!("--rotation {r}: must be finite, within [-180, 180] degrees");
            }
            sim = sim.with_rotation(r);
        }
        let placement = sim.placement();
        let mut opts = opts;
        opts.extra_metadata.insert(
            "sim".into(),
            serde_json::json!({
                "seed": seed,
                "material": profile.sim.material,
                "material_seed": sim.material_seed(),
                "part_variation": sim.part_variation(),
                "placement": {
                    "dx_px": placement.dx_px,
                    "dy_px": placement.dy_px,
                    "rotation_deg": placement.rotation_deg,
                },
                "defects": defect_args,
            }),
        );
        if let Some(path) = truth {
            sim.truth_mask()
                .save(path)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        if let Some(dir) = keep_captures {
            use abtf_inspect::rig::scan;
            let id = scan::sim_identity(profile, part, seed, defect_args, rotation_deg);
            let (report, found) = scan::build_keeping_captures(&sim, &id, dir, resume, &opts, out)?;
            for line in found.lines() {
                eprintln!("scan: {line}");
            }
            return Ok(report);
        }
        if resume {
            bail!("--resume needs --keep-captures DIR with the virtual rig");
        }
        build_from(&sim, &opts, None, out)
    } else if let Some(dir) = rig.strip_prefix("folder:") {
        if !defects.is_empty() {
            bail!("--defect only applies to the virtual rig (--rig sim)");
        }
        if resume {
            bail!("--resume applies to --rig command and to --rig sim with --keep-captures");
        }
        let folder = FolderRig::open(Path::new(dir), Some(profile))
            .with_context(|| format!("cannot read capture folder {dir}"))?;
        build_from(&folder, &opts, keep_captures, out)
    } else if rig == "command" {
        if !defects.is_empty() {
            bail!("--defect only applies to the virtual rig (--rig sim)");
        }
        Ok(abtf_inspect::rig::scan::run_command_scan_cli(
            profile,
            part,
            keep_captures,
            resume,
            &opts,
            out,
        )?)
    } else {
        bail!("unknown --rig {rig:?}: expected sim, folder:DIR or command");
    }
}

fn build_from(
    src: &dyn FrameSource,
    opts: &BuildOptions,
    keep: Option<&Path>,
    out: &Path,
) -> Result<BuildReport> {
    let bar = progress::bar(src.frames().len() as u64, "situations");
    let counted = BarSource {
        inner: src,
        bar: bar.clone(),
    };
    let src: &dyn FrameSource = &counted;
    let report = match keep {
        Some(dir) => {
            let tee = TeeSource::new(src, dir)?;
            let r = build_abtf(&tee, opts, out)?;
            tee.finish()?;
            r
        }
        None => build_abtf(src, opts, out)?,
    };
    Ok(report)
}

fn print_build(r: &BuildReport) {
    let grid = match r.grid {
        Some((t, p)) => format!("{t} θ × {p} φ grid"),
        None => "scattered".to_string(),
    };
    println!(
        "wrote {}: {} situations ({grid}), {}×{}×{}, {:.1} MiB in {:.2} s",
        r.path.display(),
        r.situations,
        r.width,
        r.height,
        r.channels,
        r.bytes as f64 / (1024.0 * 1024.0),
        r.seconds
    );
    if let Some(w) = r.warning() {
        eprintln!("warning: {w}");
    }
}

/// Compare one part and print the verdict and its defects.
fn compare_part(
    golden: &Path,
    sample: &Path,
    profile: &Profile,
    out: &Path,
    force: bool,
) -> Result<CompareResult> {
    let mut opts = CompareOptions::from_profile(profile);
    opts.force = force;
    let r = compare(golden, sample, profile, out, &opts)?;
    let reg = &r.registration.golden_from_sample;
    println!(
        "{}: {} ({} defects) — registered dx {:+.2} px, dy {:+.2} px, rotation {:+.3}°, residual {:.3}",
        sample.display(),
        r.verdict.name().to_uppercase(),
        r.defects.len(),
        reg.dx_px,
        reg.dy_px,
        reg.rotation_deg,
        r.registration.residual
    );
    for d in &r.defects {
        println!(
            "  #{} {:<8} at ({:.0}, {:.0}) px, {:.3} mm², peak score {:.1}, most visible at θ {:.2}° φ {:.1}°",
            d.id,
            d.class.name(),
            d.centroid_x,
            d.centroid_y,
            d.area_mm2,
            d.peak_score,
            d.theta_deg,
            d.phi_deg
        );
    }
    for w in &r.warnings {
        println!("  note: {w}");
    }
    println!("  results: {}", r.out_dir.display());
    Ok(r)
}

/// End to end on the virtual rig: a golden model from good parts, then a
/// damaged and a good part scanned and compared.
fn demo(out: Option<PathBuf>, profile: &str) -> Result<Outcome> {
    let profile = load_profile(profile)?;
    let dir = match out {
        Some(d) => d,
        None => PathBuf::from("reports").join(format!(
            "demo-{}",
            chrono::Utc::now().format("%Y%m%dT%H%M%SZ")
        )),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    println!(
        "demo: profile {} ({} situations, material {}), output in {}",
        profile.name,
        profile.situation_count(),
        profile.sim.material,
        dir.display()
    );

    // The good parts are laid on the turntable turned across the placement
    // tolerance, centre outwards (-max/3, +max/3, -max, +max: the first, the
    // reference, nearest 0°), as a golden model should be built
    // (docs/golden-format.md): a sample turned within their range needs no
    // azimuth compensation. Their shifts, drift and noise are the seeds'.
    let good_count = 4usize;
    let mut good = Vec::new();
    for k in 1..=good_count {
        let part = format!("GOOD-{k}");
        let path = dir.join(format!("{part}.abtf"));
        let sim_part = SimPart {
            seed: k as u64,
            defects: &[],
            rotation_deg: Some(rotation_across_tolerance(
                profile.sim.placement_rotation_deg,
                k,
                good_count,
            )),
        };
        let r = scan(&profile, &part, "sim", sim_part, None, None, &path, false)?;
        print_build(&r);
        good.push(path);
    }
    let golden = dir.join("golden");
    let mut gopts = GoldenOptions::from_profile(&profile);
    gopts.replace = true;
    let g = build_golden(&good, &golden, &gopts)?;
    println!(
        "golden model {}: {} parts in {:.2} s",
        golden.display(),
        g.part_count,
        g.seconds
    );

    let (w, h) = (profile.rig.roi.width as f64, profile.rig.roi.height as f64);
    let defects = vec![
        format!(
            "scratch:x={:.0},y={:.0},length={:.0},angle=30,width=1.5",
            0.35 * w,
            0.35 * h,
            0.3 * w
        ),
        format!(
            "dent:x={:.0},y={:.0},radius={:.0}",
            0.7 * w,
            0.68 * h,
            (0.04 * w).max(4.0)
        ),
    ];
    let mut verdicts = Vec::new();
    for (part, seed, defects) in [("DAMAGED-1", 101u64, defects), ("GOOD-NEW-1", 102, vec![])] {
        let path = dir.join(format!("{part}.abtf"));
        let truth = (!defects.is_empty()).then(|| dir.join(format!("{part}.truth.png")));
        let r = scan(
            &profile,
            part,
            "sim",
            SimPart {
                seed,
                defects: &defects,
                rotation_deg: None,
            },
            None,
            truth.as_deref(),
            &path,
            false,
        )?;
        print_build(&r);
        let compare_dir = dir.join(format!("compare-{part}"));
        let result = compare_part(&golden, &path, &profile, &compare_dir, false)?;
        // The operator's report of it (and the batch index beside it).
        let report = abtf_inspect::report::write_report(
            &compare_dir,
            Some(&dir.join("reports").join(part)),
            &abtf_inspect::report::ReportOptions::default(),
        )?;
        for w in &report.warnings {
            eprintln!("warning: report of {part}: {w}");
        }
        println!(
            "  report: {} ({:.1} MB, {:.2} s)",
            report.index_html.display(),
            report.bytes as f64 / 1e6,
            report.timings.total_s
        );
        verdicts.push((part, result.verdict, report.index_html));
    }
    println!();
    for (part, v, html) in &verdicts {
        println!(
            "{part}: {}  report {}",
            v.name().to_uppercase(),
            html.display()
        );
    }
    println!("results in {}", dir.display());
    println!(
        "all reports: {}",
        dir.join("reports").join("index.html").display()
    );
    Ok(Outcome::Ok)
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    /// Every command and argument says what it is for (`--help`).
    #[test]
    fn every_argument_has_help_text() {
        let mut missing = Vec::new();
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            for a in cmd.get_arguments() {
                let id = a.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                if a.get_help().is_none() && a.get_long_help().is_none() {
                    missing.push(format!("{path} {id}"));
                }
            }
            for sub in cmd.get_subcommands() {
                if sub.get_about().is_none() && sub.get_long_about().is_none() {
                    missing.push(format!("{path} {} (no about)", sub.get_name()));
                }
                walk(sub, &format!("{path} {}", sub.get_name()), missing);
            }
        }
        let cmd = Cli::command();
        walk(&cmd, "abtf-inspect", &mut missing);
        assert!(missing.is_empty(), "arguments without help: {missing:#?}");
        let about = cmd
            .get_long_about()
            .map(|s| s.to_string())
            .unwrap_or_default();
        assert!(about.contains("operator station"), "{about}");
    }
}
