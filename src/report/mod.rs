//! HTML and CSV defect reports (issue 5; `docs/report.md`).
//!
//! A report is what an operator reviews and what the line keeps, so it must
//! stand on its own: one folder with `index.html` that opens from disk on an
//! offline line PC (no CDN, fonts or remote scripts; every image a file next
//! to the page, referenced relatively), the compare folder's CSV files beside
//! it for line software, and `report.json` saying what was written. Reports
//! are listed in a batch index (`index.csv`, `index.html`) in the folder that
//! holds them, rewritten under a lock through a temporary file and a rename,
//! so concurrent inspections never lose or tear a row.
//!
//! Why a whole-folder swap: the report is written into a hidden temporary
//! folder beside its target and renamed into place, so a reader (the line's
//! archiver, an operator's browser) never sees half a report, and a rerun
//! into the same folder leaves no stale thumbnails.
//!
//! Security: everything that comes from a file, a profile or an operator
//! (the part id above all) is HTML-escaped where it enters the markup
//! ([`html::esc`]) and is reduced to a safe single path component before it
//! names a folder ([`sanitize_component`]), so a part id like
//! `<script>alert(1)</script>` or `../../etc/x` neither injects markup nor
//! leaves the reports folder.

pub mod html;
pub mod index;
pub mod inputs;
pub mod relit;
pub mod svg;
pub mod viewer;
pub mod views;

pub use inputs::{CompareFolder, DefectRow, ResponseRow, SituationRow};
pub use viewer::{ViewerData, ViewerOptions};

use std::path::{Path, PathBuf};
use std::time::Instant;

/// Command-line arguments of `abtf-inspect report`.
#[derive(clap::Args, Debug, Clone)]
pub struct ReportArgs {
    /// Results folder written by `compare --out`.
    #[arg(long)]
    pub compare: PathBuf,
    /// Report folder (default: reports/<UTC time>_<part id>/).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace --out even when it is not a report folder.
    #[arg(long)]
    pub force: bool,
    /// List the report in the batch index (index.html, index.csv) of this
    /// folder. Default: reports/ for a default report folder; with --out,
    /// no index (nothing is written outside --out).
    #[arg(long, value_name = "DIR")]
    pub index: Option<PathBuf>,
}

/// What can stop a report from being written.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("cannot access {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: invalid json: {message}")]
    Json { path: PathBuf, message: String },
    #[error("{path}: missing or invalid key `{key}`")]
    Key { path: PathBuf, key: String },
    #[error("{path}: invalid csv: {message}")]
    Csv { path: PathBuf, message: String },
    #[error("{path}: invalid image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{path} exists and is not a report folder (no report.json); choose another --out")]
    NotAReport { path: PathBuf },
    #[error("{path}: {message}")]
    Data { path: PathBuf, message: String },
    #[error("cannot lock the report index {path}: {message}")]
    Lock { path: PathBuf, message: String },
    #[error("{0}")]
    Output(#[from] crate::fsutil::OutputError),
}

pub(crate) fn io_err(path: &Path, source: std::io::Error) -> ReportError {
    ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Options of [`write_report`].
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// Where default report folders go (`<reports_root>/<UTC>_<part>/`).
    pub reports_root: PathBuf,
    /// The folder holding the batch index; `None`: the parent of the
    /// report folder (the reports root for default folders).
    pub index_dir: Option<PathBuf>,
    /// The embedded relighting data.
    pub viewer: ViewerOptions,
    /// Number of overview lights (golden / sample / difference each).
    pub overview_lights: usize,
    /// Edge of a defect thumbnail, in pixels of the displayed image.
    pub thumbnail_px: u32,
    /// Replace an output folder that is not a report (`report --force`).
    pub force: bool,
    /// Write no batch index (`report --out D` without `--index`: nothing
    /// outside D).
    pub no_index: bool,
}

impl Default for ReportOptions {
    fn default() -> Self {
        Self {
            reports_root: PathBuf::from("reports"),
            index_dir: None,
            viewer: ViewerOptions::default(),
            overview_lights: 4,
            thumbnail_px: 96,
            force: false,
            no_index: false,
        }
    }
}

/// Seconds spent per stage of [`write_report`].
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct ReportTimings {
    /// Reading the compare folder.
    pub read_s: f64,
    /// Golden and sample planes into the viewer's embedded data.
    pub viewer_s: f64,
    /// Rendered views and thumbnails (PNG).
    pub views_s: f64,
    /// Page, plots and files.
    pub write_s: f64,
    /// The batch index.
    pub index_s: f64,
    pub total_s: f64,
}

/// What [`write_report`] produced.
#[derive(Debug, Clone)]
pub struct ReportOutcome {
    /// The report folder.
    pub dir: PathBuf,
    /// `dir/index.html`.
    pub index_html: PathBuf,
    /// The batch index page (`index.html` in the index folder); `None`
    /// with [`ReportOptions::no_index`].
    pub batch_index: Option<PathBuf>,
    pub part_id: String,
    pub verdict: String,
    pub defect_count: usize,
    /// Bytes of all files of the report.
    pub bytes: u64,
    pub timings: ReportTimings,
    /// What the report could not show (e.g. golden model not found: no
    /// viewer); also listed in the page.
    pub warnings: Vec<String>,
}

/// Reduce an operator- or file-provided string to one safe path component:
/// ASCII letters, digits, `-`, `_` and `.` are kept, every other run of
/// characters becomes one `_`, leading dots are dropped (no hidden folders,
/// never `.` or `..`), at most 64 bytes; empty becomes `part`.
pub fn sanitize_component(s: &str) -> String {
    let mut out = String::new();
    let mut last_sub = false;
    for c in s.chars() {
        if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
            out.push(c);
            last_sub = false;
        } else if !last_sub {
            out.push('_');
            last_sub = true;
        }
    }
    let trimmed = out.trim_start_matches('.');
    let mut s: String = trimmed.chars().take(64).collect();
    // A trailing dot is dropped by some file systems; keep the name stable.
    while s.ends_with('.') {
        s.pop();
    }
    if s.is_empty() || s.chars().all(|c| c == '_') && s.len() < 2 {
        "part".into()
    } else {
        s
    }
}

/// The default report folder for a part at a time:
/// `<root>/<YYYYmmddTHHMMSSZ>_<sanitized part id>` (a single component under
/// `root`, whatever the part id).
pub fn default_report_dir(
    root: &Path,
    part_id: &str,
    time: chrono::DateTime<chrono::Utc>,
) -> PathBuf {
    root.join(format!(
        "{}_{}",
        time.format("%Y%m%dT%H%M%SZ"),
        sanitize_component(part_id)
    ))
}

/// Write `bytes` to `path` through a temporary file and a rename.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ReportError> {
    crate::fsutil::write_atomic(path, bytes).map_err(|e| io_err(path, e))
}

/// Total bytes of the regular files under `dir`.
fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    let Ok(rd) = std::fs::read_dir(dir) else {
        return 0;
    };
    for e in rd.flatten() {
        match e.file_type() {
            Ok(t) if t.is_dir() => total += dir_bytes(&e.path()),
            Ok(t) if t.is_file() => total += e.metadata().map(|m| m.len()).unwrap_or(0),
            _ => {}
        }
    }
    total
}

/// Pick the report folder: `out` if given, else a fresh default folder
/// under the reports root (suffixed `-2`, `-3`, ... if taken).
fn choose_dir(
    out: Option<&Path>,
    opts: &ReportOptions,
    part_id: &str,
    now: chrono::DateTime<chrono::Utc>,
) -> PathBuf {
    if let Some(o) = out {
        return o.to_path_buf();
    }
    let base = default_report_dir(&opts.reports_root, part_id, now);
    if !base.exists() {
        return base;
    }
    let name = base
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    (2..)
        .map(|k| base.with_file_name(format!("{name}-{k}")))
        .find(|p| !p.exists())
        .unwrap_or(base)
}

/// Write the report of the compare folder `compare_dir` into `out_dir`
/// (`None`: `reports_root/<UTC time>_<part id>/`) and update the batch index.
///
/// The golden model and the sample ABTF are found through the paths in
/// `summary.json` (as written, else relative to the compare folder's parent);
/// when either is missing the report is still written, without the rendered
/// views and the viewer, and says why ([`ReportOutcome::warnings`]).
pub fn write_report(
    compare_dir: &Path,
    out_dir: Option<&Path>,
    opts: &ReportOptions,
) -> Result<ReportOutcome, ReportError> {
    let t0 = Instant::now();
    let now = chrono::Utc::now();
    let folder = CompareFolder::read(compare_dir)?;
    let mut timings = ReportTimings {
        read_s: t0.elapsed().as_secs_f64(),
        ..Default::default()
    };
    let given = choose_dir(out_dir, opts, &folder.part_id, now);
    // The output rules: missing, empty or a report folder (report.json);
    // a symbolic link is resolved (the linked report is the one replaced).
    let is_report = |d: &Path| {
        if d.join("report.json").is_file() {
            Ok(())
        } else {
            Err("is not a report folder (no report.json)".to_string())
        }
    };
    let o = crate::fsutil::check_output(
        &given,
        crate::fsutil::OutputKind::Folder,
        opts.force,
        &is_report,
    )?;
    let dir = o.path;
    let mut notes: Vec<String> = o.note.into_iter().collect();
    if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
    }
    let _lock = crate::fsutil::OutputLock::acquire(&dir)?;
    for p in crate::fsutil::sweep_stale(&dir) {
        notes.push(format!(
            "removed {}, left by an interrupted run",
            p.display()
        ));
    }
    let index_dir = match &opts.index_dir {
        Some(d) => d.clone(),
        None => dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from(".")),
    };
    // The page links the batch index when it sits in the parent folder
    // (always so for default folders), the one place a relative link from
    // the report is known to stay valid when the tree is moved.
    let index_is_parent = index::relative_link(&index_dir, &dir.join("index.html"))
        .split('/')
        .count()
        == 2;
    let batch_link = (index_is_parent && !opts.no_index).then_some("../index.html");
    let mut tmp = crate::fsutil::TempDir::beside(&dir).map_err(|e| io_err(&dir, e))?;
    let mut warnings =
        html::build_report(&folder, tmp.path(), batch_link, opts, now, &mut timings)?;
    warnings.splice(0..0, notes);
    // Swap the finished folder in with one rename (an old report or an
    // empty folder goes).
    crate::fsutil::commit_dir(&mut tmp, &dir).map_err(|e| io_err(&dir, e))?;
    drop(tmp);

    let t_index = Instant::now();
    let entry = index::IndexEntry {
        part_id: folder.part_id.clone(),
        time_utc: now.to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        verdict: folder.verdict.clone(),
        defect_count: folder.defect_count,
        report: index::relative_link(&index_dir, &dir.join("index.html")),
        golden_version: folder.summary_str("/golden/version").to_string(),
        classes: {
            let mut c: Vec<&str> = folder.defects.iter().map(|d| d.class.as_str()).collect();
            c.sort_unstable();
            c.dedup();
            c.join(" ")
        },
        thumbnail: if dir.join("img/anomaly.png").is_file() {
            index::relative_link(&index_dir, &dir.join("img/anomaly.png"))
        } else {
            String::new()
        },
    };
    let batch_index = if opts.no_index {
        None
    } else {
        match index::update_index(&index_dir, &entry) {
            Ok(p) => Some(p),
            Err(e) => {
                warnings.push(format!("batch index not updated: {e}"));
                Some(index_dir.join("index.html"))
            }
        }
    };
    timings.index_s = t_index.elapsed().as_secs_f64();
    timings.total_s = t0.elapsed().as_secs_f64();
    Ok(ReportOutcome {
        index_html: dir.join("index.html"),
        bytes: dir_bytes(&dir),
        dir,
        batch_index,
        part_id: folder.part_id,
        verdict: folder.verdict,
        defect_count: folder.defect_count,
        timings,
        warnings,
    })
}

/// `abtf-inspect report`: write the report and print where it is.
pub fn run_cli(args: &ReportArgs) -> Result<ReportOutcome, ReportError> {
    let r = write_report(
        &args.compare,
        args.out.as_deref(),
        &ReportOptions {
            force: args.force,
            index_dir: args.index.clone(),
            no_index: args.out.is_some() && args.index.is_none(),
            ..ReportOptions::default()
        },
    )?;
    println!(
        "report {}: {} ({} defects), {:.1} MiB in {:.2} s",
        r.index_html.display(),
        r.verdict.to_uppercase(),
        r.defect_count,
        r.bytes as f64 / (1024.0 * 1024.0),
        r.timings.total_s
    );
    for w in &r.warnings {
        println!("  note: {w}");
    }
    if let Some(i) = &r.batch_index {
        println!("  index: {}", i.display());
    }
    Ok(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sanitize_keeps_names_inside_one_component() {
        for (input, want) in [
            ("A-1042", "A-1042"),
            ("../../etc/x", "_.._etc_x"),
            ("<script>alert(1)</script>", "_script_alert_1_script_"),
            ("..", "part"),
            ("", "part"),
            ("/", "part"),
            ("a b\tc", "a_b_c"),
            ("part.", "part"),
            ("ÄÖÜ-7", "_-7"),
        ] {
            let got = sanitize_component(input);
            assert_eq!(got, want, "sanitize({input:?})");
            assert!(!got.contains('/') && !got.contains('\\') && got != "." && got != "..");
        }
        let long = "x".repeat(300);
        assert_eq!(sanitize_component(&long).len(), 64);
    }

    #[test]
    fn default_dir_is_one_component_under_root() {
        let t = chrono::DateTime::parse_from_rfc3339("2026-12-13T10:20:30Z")
            .expect("time")
            .with_timezone(&chrono::Utc);
        let d = default_report_dir(Path::new("reports"), "../../etc/x", t);
        assert_eq!(d, Path::new("reports/20261213T102030Z__.._etc_x"));
        assert_eq!(d.parent(), Some(Path::new("reports")));
        assert_eq!(d.components().count(), 2);
    }
}
