//! Resumable scans: a capture folder that is written as captures arrive and
//! that an interrupted scan continues from.
//!
//! Why: a real scan of hundreds of situations takes minutes to hours, and
//! Ctrl-C, a crash or a power cut must cost only the capture in flight.
//! So the folder is the scan's state, kept consistent on disk after every
//! capture:
//!
//! - each image is written under a hidden partial name, checked (it must
//!   decode completely, at the camera size), synced, then renamed to its
//!   final name `frame_NNNN.<ext>` and the directory synced: a final name
//!   always holds a complete image;
//! - `capture.csv` (the DESIGN.md rig form) is rewritten atomically after
//!   every capture and lists exactly the frames done so far, so the folder
//!   can be built or inspected at any time;
//! - `scan.toml` names what is being scanned (part id, profile name, the
//!   profile's `[rig]` and `[acquisition]` settings, the rig and its
//!   settings); it is written once, at the start.
//!
//! Resuming (`scan --resume`) refuses a folder whose `scan.toml` differs from
//! the scan asked for (another part, profile or rig), then trusts only the
//! images: every `frame_NNNN.*` is decoded in full and kept if it is whole
//! and of the right size; a damaged one is removed and captured again, a row
//! of `capture.csv` without its image is reported and captured again, and
//! an image whose row was lost (a crash between the rename and the table
//! update) is kept. Partial files are removed. Then only the missing
//! situations are captured, in the scan's order, and `capture.csv` is
//! rewritten to list them all. Nothing complete is captured twice.
//!
//! The same folder writer keeps the virtual rig's frames
//! (`scan --rig sim --keep-captures DIR`, see [`build_keeping_captures`]):
//! there the ABTF is built from the virtual rig directly (it is
//! deterministic), and a resumed scan writes only the frames still missing.
//!
//! The API the TUI drives: [`CommandScan`] (capture with a progress
//! callback and a cancel flag, then build), or [`capture_into`] with any
//! [`CaptureRig`].

use crate::build::{BuildError, BuildOptions, BuildReport, build_abtf};
use crate::fsutil::write_atomic;
use crate::image_buf::ImageF32;
use crate::profile::Profile;
use crate::rig::command::{CommandError, CommandRig};
use crate::rig::folder::{
    CAPTURE_CSV, CAPTURE_TOML, FolderRig, Transfer, capture_table, capture_toml_text,
    frame_file_name, verify_image, write_frame_file,
};
use crate::rig::{CaptureGeometry, FrameInfo, FrameLight, FrameSource, RigError};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// The scan's identity file in a capture folder.
pub const SCAN_TOML: &str = "scan.toml";
/// `format` of [`SCAN_TOML`].
const SCAN_FORMAT: &str = "abtf-inspect scan 1";
/// Image extensions a frame file may have.
const FRAME_EXTS: &[&str] = &["png", "tif", "tiff", "tga", "jpg", "jpeg"];
/// Prefix of the hidden files a capture is written to before it is checked.
const PARTIAL_PREFIX: &str = ".partial-";
/// Hidden temporary names of the atomic writers (`fsutil`, `folder`).
const TEMP_PREFIXES: &[&str] = &[
    PARTIAL_PREFIX,
    ".frame_",
    ".capture.csv.tmp",
    ".capture.toml.tmp",
    ".scan.toml.tmp",
];

// ---------------------------------------------------------------------------
// Errors

/// Why a scan stopped.
#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    #[error(transparent)]
    Command(#[from] CommandError),
    #[error(transparent)]
    Rig(#[from] RigError),
    #[error(transparent)]
    Build(#[from] BuildError),
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    /// The folder holds another scan, or is not a scan folder.
    #[error("{dir}: {why}")]
    Folder { dir: PathBuf, why: String },
    /// `--resume` of a folder scanned differently.
    #[error("cannot resume {dir}: {why}")]
    Mismatch { dir: PathBuf, why: String },
    #[error(
        "scan cancelled after {done} of {total} captures (kept in {dir}); run the same command with --resume to continue"
    )]
    Cancelled {
        dir: PathBuf,
        done: usize,
        total: usize,
    },
    #[error(
        "profile {profile} has no [rig.command] section: the command rig needs one (see docs/rigs.md)"
    )]
    NoCommandSection { profile: String },
    /// A capture failed: what is done stays in the folder.
    #[error(
        "scan stopped after {done} of {total} captures (kept in {dir}; fix the cause and run the same command with --resume): {cause}"
    )]
    Stopped {
        dir: PathBuf,
        done: usize,
        total: usize,
        cause: Box<ScanError>,
    },
}

fn io_err(path: &Path, err: std::io::Error) -> ScanError {
    ScanError::Io {
        path: path.to_path_buf(),
        err,
    }
}

// ---------------------------------------------------------------------------
// Plan and rigs

/// One situation of a scan: which LED and turntable step, and the frame
/// description that goes into `capture.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedFrame {
    /// Frame index (rotary-major: rotary × LEDs + led, as the virtual rig).
    pub index: usize,
    pub led: usize,
    pub rotary: usize,
    pub theta_deg: f64,
    pub rotary_deg: f64,
    pub info: FrameInfo,
}

/// The situations of a rig scan with `profile`, rotary-major so the table
/// turns once per step: every LED at rotary 0, then every LED at the next
/// step, and so on. Each frame carries `acquisition.exposure_s`.
pub fn plan_rig_scan(profile: &Profile) -> Vec<PlannedFrame> {
    let rig = &profile.rig;
    let n_led = rig.led_theta_deg.len();
    let mut plan = Vec::with_capacity(n_led * rig.rotary_deg.len());
    for (ir, &rotary_deg) in rig.rotary_deg.iter().enumerate() {
        for (il, &theta_deg) in rig.led_theta_deg.iter().enumerate() {
            let index = ir * n_led + il;
            plan.push(PlannedFrame {
                index,
                led: il,
                rotary: ir,
                theta_deg,
                rotary_deg,
                info: FrameInfo {
                    label: format!("frame_{index:04}"),
                    light: FrameLight::Rig {
                        theta_deg,
                        rotary_deg,
                    },
                    intensity: None,
                    exposure_s: Some(profile.acquisition.exposure_s),
                },
            });
        }
    }
    plan
}

/// A rig that captures one situation at a time into a file (hardware is
/// sequential): the command rig, or a test double.
pub trait CaptureRig {
    /// One word for messages and `scan.toml` ("command").
    fn describe(&self) -> String;
    /// Called once before the first capture of a run (fresh or resumed);
    /// `dir` is the capture folder.
    fn start(&mut self, dir: &Path, cancel: &AtomicBool) -> Result<(), ScanError>;
    /// Capture `frame` into the image file `out` (its extension gives the
    /// format). It must return only once `out` holds the whole image.
    fn capture(
        &mut self,
        frame: &PlannedFrame,
        out: &Path,
        cancel: &AtomicBool,
    ) -> Result<(), ScanError>;
    /// Called once after the run, also after a failure (lights off).
    fn finish(&mut self, cancel: &AtomicBool) -> Result<(), ScanError>;
    /// Messages gathered since the last call (retries), for progress events.
    fn take_notices(&mut self) -> Vec<String> {
        Vec::new()
    }
}

// ---------------------------------------------------------------------------
// Identity

/// What a scan is of; two scans continue each other only if these agree.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanIdentity {
    pub part_id: String,
    pub profile: String,
    /// "command" or "sim".
    pub rig: String,
    /// The rig's own settings (the virtual rig's seed and defects).
    pub rig_detail: toml::Table,
    /// The profile sections that decide the images (`rig` without
    /// `rig.kind` and `[rig.command]`, `acquisition`, and `sim` for the
    /// virtual rig), as `Profile::to_toml_string` writes them.
    pub profile_settings: toml::Table,
}

impl ScanIdentity {
    /// The identity of a scan of `part_id` with `profile` on `rig`; the
    /// profile sections in `sections` are compared on resume.
    pub fn new(
        profile: &Profile,
        part_id: &str,
        rig: &str,
        rig_detail: toml::Table,
        sections: &[&str],
    ) -> Self {
        // `to_toml_string` writes every key explicitly and reads back to an
        // equal profile, so it is a faithful fingerprint.
        let all: toml::Table = toml::from_str(&profile.to_toml_string()).unwrap_or_default();
        let mut profile_settings: toml::Table = all
            .into_iter()
            .filter(|(k, _)| sections.contains(&k.as_str()))
            .collect();
        // How the rig is driven may change between runs (a longer timeout,
        // another serial port: "fix the cause and resume"); what it
        // captures may not.
        if let Some(toml::Value::Table(rig)) = profile_settings.get_mut("rig") {
            rig.remove("command");
            rig.remove("kind");
        }
        Self {
            part_id: part_id.to_string(),
            profile: profile.name.clone(),
            rig: rig.to_string(),
            rig_detail,
            profile_settings,
        }
    }
}

/// `scan.toml` as stored.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScanFile {
    format: String,
    part_id: String,
    profile: String,
    rig: String,
    started_utc: String,
    frames: usize,
    #[serde(default)]
    rig_detail: toml::Table,
    #[serde(default)]
    profile_settings: toml::Table,
}

/// The first dotted key where `a` and `b` differ, with both values.
fn first_difference(
    prefix: &str,
    a: &toml::Table,
    b: &toml::Table,
) -> Option<(String, String, String)> {
    let keys: std::collections::BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    for k in keys {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (a.get(k), b.get(k)) {
            (Some(toml::Value::Table(x)), Some(toml::Value::Table(y))) => {
                if let Some(d) = first_difference(&key, x, y) {
                    return Some(d);
                }
            }
            (x, y) if x != y => {
                let show =
                    |v: Option<&toml::Value>| v.map_or("(not set)".to_string(), |v| v.to_string());
                return Some((key, show(x), show(y)));
            }
            _ => {}
        }
    }
    None
}

// ---------------------------------------------------------------------------
// The folder

/// How to open a capture folder for a scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpenMode {
    /// A new scan; the folder must not hold one already.
    Fresh,
    /// A new scan; an earlier scan's files in the folder (frames, tables,
    /// `scan.toml`) are removed first. Other files are left alone.
    Replace,
    /// Continue the scan in the folder (or start one if the folder does
    /// not exist or holds no scan files).
    Resume,
}

/// What opening a folder found (all empty for a fresh scan).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ResumeReport {
    /// Whether a scan was continued (false: started from scratch).
    pub resumed: bool,
    /// Frames already complete.
    pub kept: usize,
    /// Damaged images that were removed, with why.
    pub damaged: Vec<String>,
    /// `capture.csv` rows whose image was missing.
    pub rows_without_image: Vec<String>,
    /// Complete images `capture.csv` did not list yet (kept).
    pub images_without_row: Vec<String>,
    /// Partial files of an interrupted capture, removed.
    pub partial_removed: usize,
}

impl ResumeReport {
    /// One line per finding, for the operator.
    pub fn lines(&self) -> Vec<String> {
        let mut out = Vec::new();
        if self.resumed {
            out.push(format!("resuming: {} captures already complete", self.kept));
        }
        for d in &self.damaged {
            out.push(format!("damaged image removed, will capture again: {d}"));
        }
        for r in &self.rows_without_image {
            out.push(format!(
                "capture.csv lists {r} but the image is missing: will capture again"
            ));
        }
        for r in &self.images_without_row {
            out.push(format!(
                "complete image {r} was not yet in capture.csv: kept"
            ));
        }
        if self.partial_removed > 0 {
            out.push(format!(
                "{} partial file(s) of an interrupted capture removed",
                self.partial_removed
            ));
        }
        out
    }
}

/// A capture folder being scanned into (see the module docs). Frames may be
/// committed from several threads.
pub struct ScanFolder {
    dir: PathBuf,
    frames: Vec<FrameInfo>,
    camera_px: [u32; 2],
    /// File name of every frame done.
    names: Mutex<Vec<Option<String>>>,
    /// Rewrite `capture.csv` after every commit (the command rig), or only
    /// at [`ScanFolder::write_table`] (the virtual rig's keep, whose many
    /// parallel commits would queue on it; resume trusts the images anyway).
    table_per_commit: bool,
}

/// `frame_NNNN.ext` → (NNNN, ext).
fn parse_frame_name(name: &str) -> Option<(usize, &str)> {
    let rest = name.strip_prefix("frame_")?;
    let (num, ext) = rest.split_once('.')?;
    if num.is_empty() || !num.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let ext_ok = FRAME_EXTS.iter().any(|e| e.eq_ignore_ascii_case(ext));
    ext_ok.then(|| num.parse().ok().map(|n| (n, ext))).flatten()
}

/// Sync a directory so renames in it survive a power cut; file systems that
/// cannot sync directories are not an error.
fn sync_dir(dir: &Path) -> Result<(), ScanError> {
    match fs::File::open(dir).and_then(|f| f.sync_all()) {
        Ok(()) => Ok(()),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::InvalidInput
                    | std::io::ErrorKind::Unsupported
                    | std::io::ErrorKind::PermissionDenied
            ) =>
        {
            Ok(())
        }
        Err(e) => Err(io_err(dir, e)),
    }
}

/// Names in `dir` (empty if it does not exist).
fn list_names(dir: &Path) -> Result<Vec<String>, ScanError> {
    let rd = match fs::read_dir(dir) {
        Ok(rd) => rd,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io_err(dir, e)),
    };
    let mut names = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| io_err(dir, e))?;
        names.push(entry.file_name().to_string_lossy().into_owned());
    }
    names.sort();
    Ok(names)
}

fn is_temp(name: &str) -> bool {
    TEMP_PREFIXES.iter().any(|p| name.starts_with(p))
}

fn remove(path: &Path) -> Result<(), ScanError> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(io_err(path, e)),
    }
}

impl ScanFolder {
    /// Open `dir` for a scan of `frames` (their `label`s are ignored) with
    /// `geometry`; `transfer` goes into a new `capture.toml`.
    pub fn open(
        dir: &Path,
        identity: &ScanIdentity,
        frames: &[FrameInfo],
        geometry: &CaptureGeometry,
        transfer: Option<Transfer>,
        mode: OpenMode,
    ) -> Result<(ScanFolder, ResumeReport), ScanError> {
        let names = list_names(dir)?;
        let ours = |n: &String| {
            n == SCAN_TOML || n == CAPTURE_CSV || parse_frame_name(n).is_some() || is_temp(n)
        };
        let has_scan = names.iter().any(|n| n == SCAN_TOML);
        let folder = ScanFolder {
            dir: dir.to_path_buf(),
            frames: frames.to_vec(),
            camera_px: geometry.camera_px,
            names: Mutex::new(vec![None; frames.len()]),
            table_per_commit: true,
        };
        let start_fresh = |folder: ScanFolder| -> Result<(ScanFolder, ResumeReport), ScanError> {
            fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
            folder.write_identity(identity)?;
            let toml_path = dir.join(CAPTURE_TOML);
            let text = capture_toml_text(&toml_path, geometry, transfer)?;
            write_atomic(&toml_path, text.as_bytes()).map_err(|e| io_err(&toml_path, e))?;
            folder.write_table()?;
            Ok((folder, ResumeReport::default()))
        };
        match mode {
            OpenMode::Fresh => {
                if let Some(n) = names.iter().find(|n| ours(n) && !is_temp(n)) {
                    return Err(ScanError::Folder {
                        dir: dir.to_path_buf(),
                        why: format!(
                            "already holds a scan ({n}); pass --resume to continue it, or choose another folder"
                        ),
                    });
                }
                start_fresh(folder)
            }
            OpenMode::Replace => {
                for n in names.iter().filter(|n| ours(n)) {
                    remove(&dir.join(n))?;
                }
                remove(&dir.join(CAPTURE_TOML))?;
                start_fresh(folder)
            }
            OpenMode::Resume if !has_scan => {
                if let Some(n) = names.iter().find(|n| ours(n) && !is_temp(n)) {
                    return Err(ScanError::Mismatch {
                        dir: dir.to_path_buf(),
                        why: format!(
                            "it holds captures ({n}) but no {SCAN_TOML}: it was not written by a resumable scan"
                        ),
                    });
                }
                start_fresh(folder)
            }
            OpenMode::Resume => {
                let report = folder.resume(identity, &names, geometry, transfer)?;
                Ok((folder, report))
            }
        }
    }

    fn write_identity(&self, id: &ScanIdentity) -> Result<(), ScanError> {
        let file = ScanFile {
            format: SCAN_FORMAT.to_string(),
            part_id: id.part_id.clone(),
            profile: id.profile.clone(),
            rig: id.rig.clone(),
            started_utc: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
            frames: self.frames.len(),
            rig_detail: id.rig_detail.clone(),
            profile_settings: id.profile_settings.clone(),
        };
        let path = self.dir.join(SCAN_TOML);
        let text = toml::to_string(&file).map_err(|e| ScanError::Folder {
            dir: self.dir.clone(),
            why: format!("cannot write {SCAN_TOML}: {e}"),
        })?;
        write_atomic(&path, text.as_bytes()).map_err(|e| io_err(&path, e))
    }

    fn check_identity(&self, want: &ScanIdentity) -> Result<(), ScanError> {
        let path = self.dir.join(SCAN_TOML);
        let mismatch = |why: String| ScanError::Mismatch {
            dir: self.dir.clone(),
            why,
        };
        let text = fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
        let found: ScanFile = toml::from_str(&text)
            .map_err(|e| mismatch(format!("{SCAN_TOML} is not readable: {}", e.message())))?;
        if found.format != SCAN_FORMAT {
            return Err(mismatch(format!(
                "{SCAN_TOML} has format {:?}, this version writes {SCAN_FORMAT:?}",
                found.format
            )));
        }
        if found.part_id != want.part_id {
            return Err(mismatch(format!(
                "it holds a scan of part {:?}, not {:?}",
                found.part_id, want.part_id
            )));
        }
        if found.profile != want.profile {
            return Err(mismatch(format!(
                "it was scanned with profile {:?}, not {:?}",
                found.profile, want.profile
            )));
        }
        if found.rig != want.rig {
            return Err(mismatch(format!(
                "it was scanned with the {} rig, not the {} rig",
                found.rig, want.rig
            )));
        }
        if let Some((k, a, b)) = first_difference("", &found.rig_detail, &want.rig_detail) {
            return Err(mismatch(format!(
                "the {} rig's {k} was {a} for that scan, {b} now",
                want.rig
            )));
        }
        if let Some((k, a, b)) =
            first_difference("", &found.profile_settings, &want.profile_settings)
        {
            return Err(mismatch(format!(
                "profile {:?} has changed since that scan: {k} was {a}, is {b} now",
                want.profile
            )));
        }
        if found.frames != self.frames.len() {
            return Err(mismatch(format!(
                "that scan had {} situations, this one has {}",
                found.frames,
                self.frames.len()
            )));
        }
        Ok(())
    }

    fn resume(
        &self,
        identity: &ScanIdentity,
        names: &[String],
        geometry: &CaptureGeometry,
        transfer: Option<Transfer>,
    ) -> Result<ResumeReport, ScanError> {
        self.check_identity(identity)?;
        let mut report = ResumeReport {
            resumed: true,
            ..Default::default()
        };
        for n in names.iter().filter(|n| is_temp(n)) {
            remove(&self.dir.join(n))?;
            report.partial_removed += 1;
        }
        // Candidates per frame.
        let mut candidates: BTreeMap<usize, Vec<&str>> = BTreeMap::new();
        for n in names {
            if let Some((i, _)) = parse_frame_name(n) {
                candidates.entry(i).or_default().push(n);
            }
        }
        // Every image is decoded in full: the only trustworthy record.
        let checked: Vec<(usize, Result<String, String>)> = candidates
            .par_iter()
            .map(|(&i, files)| {
                if i >= self.frames.len() {
                    return (
                        i,
                        Err(format!("{}: no such situation in this scan", files[0])),
                    );
                }
                if files.len() > 1 {
                    return (
                        i,
                        Err(format!(
                            "{}: several images of one situation",
                            files.join(", ")
                        )),
                    );
                }
                let path = self.dir.join(files[0]);
                let r = match verify_image(&path) {
                    Ok((w, h, _)) if [w, h] == self.camera_px => Ok(files[0].to_string()),
                    Ok((w, h, _)) => Err(format!(
                        "{}: {w}x{h}, the camera is {}x{}",
                        files[0], self.camera_px[0], self.camera_px[1]
                    )),
                    Err(e) => Err(e.to_string()),
                };
                (i, r)
            })
            .collect();
        let listed = self.listed_files();
        let mut damaged_files: Vec<String> = Vec::new();
        {
            let mut done = lock(&self.names);
            for (i, r) in checked {
                match r {
                    Ok(name) => {
                        if !listed.contains(&name) {
                            report.images_without_row.push(name.clone());
                        }
                        done[i] = Some(name);
                        report.kept += 1;
                    }
                    Err(why) => {
                        for f in candidates.get(&i).into_iter().flatten() {
                            remove(&self.dir.join(f))?;
                            damaged_files.push(f.to_string());
                        }
                        report.damaged.push(why);
                    }
                }
            }
            for name in &listed {
                let ok = done.iter().flatten().any(|n| n == name);
                if !ok && !damaged_files.contains(name) {
                    report.rows_without_image.push(name.clone());
                }
            }
        }
        let toml_path = self.dir.join(CAPTURE_TOML);
        if !toml_path.exists() {
            let text = capture_toml_text(&toml_path, geometry, transfer)?;
            write_atomic(&toml_path, text.as_bytes()).map_err(|e| io_err(&toml_path, e))?;
        }
        self.write_table()?;
        Ok(report)
    }

    /// File names `capture.csv` lists now (empty when absent or unreadable:
    /// the images decide what is done).
    fn listed_files(&self) -> Vec<String> {
        let path = self.dir.join(CAPTURE_CSV);
        let Ok(mut rdr) = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .flexible(true)
            .from_path(&path)
        else {
            return Vec::new();
        };
        let col = rdr
            .headers()
            .ok()
            .and_then(|h| h.iter().position(|c| c.eq_ignore_ascii_case("file")));
        let Some(col) = col else { return Vec::new() };
        rdr.records()
            .filter_map(|r| r.ok().and_then(|r| r.get(col).map(str::to_string)))
            .filter(|s| !s.is_empty())
            .collect()
    }

    /// Rewrite `capture.csv` with the frames done, in frame order.
    /// Called with the names locked (or before any sharing).
    fn write_table_locked(&self, names: &[Option<String>]) -> Result<(), ScanError> {
        let path = self.dir.join(CAPTURE_CSV);
        let rows: Vec<(&str, &FrameInfo)> = names
            .iter()
            .zip(&self.frames)
            .filter_map(|(n, f)| n.as_deref().map(|n| (n, f)))
            .collect();
        let bytes = capture_table(&path, &rows)?;
        write_atomic(&path, &bytes).map_err(|e| io_err(&path, e))
    }

    /// Rewrite `capture.csv` with the frames done and sync the folder.
    pub fn write_table(&self) -> Result<(), ScanError> {
        let names = lock(&self.names);
        self.write_table_locked(&names)?;
        drop(names);
        sync_dir(&self.dir)
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn is_done(&self, index: usize) -> bool {
        lock(&self.names).get(index).is_some_and(Option::is_some)
    }

    pub fn done_count(&self) -> usize {
        lock(&self.names).iter().flatten().count()
    }

    /// The file name of frame `index`, once done.
    pub fn file_of(&self, index: usize) -> Option<String> {
        lock(&self.names).get(index).cloned().flatten()
    }

    /// Where a rig writes frame `index` before it is committed: a hidden
    /// name in the folder (same file system, so the rename is atomic) that
    /// keeps the extension, which tells most tools the format.
    pub fn partial_path(&self, index: usize, ext: &str) -> PathBuf {
        self.dir.join(format!(
            "{PARTIAL_PREFIX}frame_{index:04}-{}.{ext}",
            std::process::id()
        ))
    }

    fn check_index(&self, index: usize) -> Result<(), ScanError> {
        if index < self.frames.len() {
            Ok(())
        } else {
            Err(ScanError::Folder {
                dir: self.dir.clone(),
                why: format!("frame {index} out of range ({} frames)", self.frames.len()),
            })
        }
    }

    /// Commit the checked image at `partial` as frame `index`: sync, rename
    /// to `frame_NNNN.<ext>`, sync the folder, rewrite `capture.csv`.
    pub fn commit_file(&self, index: usize, partial: &Path) -> Result<String, ScanError> {
        self.check_index(index)?;
        let ext = partial
            .extension()
            .map(|e| e.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_else(|| "png".into());
        let name = format!("frame_{index:04}.{ext}");
        let path = self.dir.join(&name);
        fs::File::open(partial)
            .and_then(|f| f.sync_all())
            .map_err(|e| io_err(partial, e))?;
        fs::rename(partial, &path).map_err(|e| io_err(&path, e))?;
        // One directory sync (in `record`) makes this rename and the
        // table's durable; a power cut before it can lose the image's
        // rename but keep the table's, which resume detects (a row
        // without its image).
        self.record(index, name)
    }

    /// Write `image` (linear readings) as frame `index` (16-bit PNG, or
    /// float TIFF when a value lies outside [0, 1]) and record it.
    pub fn commit_image(&self, index: usize, image: &ImageF32) -> Result<String, ScanError> {
        self.check_index(index)?;
        let name = frame_file_name(index, image)?;
        write_frame_file(&self.dir.join(&name), image)?;
        self.record(index, name)
    }

    fn record(&self, index: usize, name: String) -> Result<String, ScanError> {
        let mut names = lock(&self.names);
        names[index] = Some(name.clone());
        if !self.table_per_commit {
            return Ok(name);
        }
        // Written under the lock: a table of fewer frames never overwrites
        // one of more.
        self.write_table_locked(&names)?;
        drop(names);
        sync_dir(&self.dir)?;
        Ok(name)
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // Plain bookkeeping, consistent after every statement.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

// ---------------------------------------------------------------------------
// The capture loop

/// Progress of a scan, for the CLI's lines and the TUI's gauge.
#[derive(Debug, Clone, PartialEq)]
pub enum ScanEvent {
    /// The folder is open: `done` of `total` situations already captured.
    Opened {
        dir: PathBuf,
        done: usize,
        total: usize,
        report: ResumeReport,
    },
    /// One situation captured and committed.
    Captured {
        frame: usize,
        /// The committed image.
        path: PathBuf,
        theta_deg: f64,
        rotary_deg: f64,
        done: usize,
        total: usize,
        elapsed_s: f64,
    },
    /// A retry or a teardown problem: worth showing, not fatal.
    Notice(String),
}

/// What [`capture_into`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct CaptureSummary {
    pub dir: PathBuf,
    pub total: usize,
    /// Captured in this run.
    pub captured: usize,
    /// Found complete in the folder.
    pub kept: usize,
    pub seconds: f64,
}

/// Capture every situation of `plan` that `folder` does not hold yet, in
/// plan order, with `rig`; `image_ext` is the extension of the files the rig
/// writes. Stops between captures (and kills a running command) when
/// `cancel` is set.
pub fn capture_into(
    rig: &mut dyn CaptureRig,
    folder: &ScanFolder,
    plan: &[PlannedFrame],
    image_ext: &str,
    progress: &mut dyn FnMut(&ScanEvent),
    cancel: &AtomicBool,
) -> Result<CaptureSummary, ScanError> {
    let t0 = Instant::now();
    let total = plan.len();
    let kept = folder.done_count();
    let pending: Vec<&PlannedFrame> = plan.iter().filter(|f| !folder.is_done(f.index)).collect();
    let mut summary = CaptureSummary {
        dir: folder.dir().to_path_buf(),
        total,
        captured: 0,
        kept,
        seconds: 0.0,
    };
    if pending.is_empty() {
        summary.seconds = t0.elapsed().as_secs_f64();
        return Ok(summary);
    }
    let cancelled = |folder: &ScanFolder| ScanError::Cancelled {
        dir: folder.dir().to_path_buf(),
        done: folder.done_count(),
        total,
    };
    let mut run = || -> Result<(), ScanError> {
        rig.start(folder.dir(), cancel)?;
        for n in rig.take_notices() {
            progress(&ScanEvent::Notice(n));
        }
        for f in &pending {
            if cancel.load(Ordering::SeqCst) {
                return Err(cancelled(folder));
            }
            let partial = folder.partial_path(f.index, image_ext);
            let r = rig.capture(f, &partial, cancel);
            for n in rig.take_notices() {
                progress(&ScanEvent::Notice(n));
            }
            if let Err(e) = r {
                let _ = fs::remove_file(&partial);
                return Err(match e {
                    ScanError::Command(c) if c.is_cancelled() => cancelled(folder),
                    e => e,
                });
            }
            let name = folder.commit_file(f.index, &partial)?;
            summary.captured += 1;
            progress(&ScanEvent::Captured {
                frame: f.index,
                path: folder.dir().join(name),
                theta_deg: f.theta_deg,
                rotary_deg: f.rotary_deg,
                done: folder.done_count(),
                total,
                elapsed_s: t0.elapsed().as_secs_f64(),
            });
        }
        Ok(())
    };
    let result = run();
    // Teardown after success and failure alike; its own failure is only
    // worth a notice once the captures are safe.
    if let Err(e) = rig.finish(cancel) {
        progress(&ScanEvent::Notice(format!("teardown: {e}")));
    }
    for n in rig.take_notices() {
        progress(&ScanEvent::Notice(n));
    }
    result.map_err(|e| match e {
        e @ ScanError::Cancelled { .. } => e,
        e => ScanError::Stopped {
            dir: folder.dir().to_path_buf(),
            done: folder.done_count(),
            total,
            cause: Box::new(e),
        },
    })?;
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// A scan with the command rig of a profile's `[rig.command]`: the
/// situations are captured into `capture_dir` (resumably), then the ABTF
/// is built from it. The TUI runs [`CommandScan::capture`] on a job thread
/// with its progress channel and cancel flag, then builds the folder.
#[derive(Debug, Clone)]
pub struct CommandScan<'a> {
    pub profile: &'a Profile,
    pub part_id: &'a str,
    pub capture_dir: &'a Path,
    /// Continue the scan in `capture_dir` (a folder without one starts fresh).
    pub resume: bool,
}

impl CommandScan<'_> {
    /// The identity written to and checked against `scan.toml`.
    pub fn identity(&self) -> ScanIdentity {
        ScanIdentity::new(
            self.profile,
            self.part_id,
            "command",
            toml::Table::new(),
            &["rig", "acquisition"],
        )
    }

    /// Capture every missing situation into the capture folder.
    pub fn capture(
        &self,
        progress: &mut dyn FnMut(&ScanEvent),
        cancel: &AtomicBool,
    ) -> Result<CaptureSummary, ScanError> {
        let settings =
            self.profile
                .rig
                .command
                .as_ref()
                .ok_or_else(|| ScanError::NoCommandSection {
                    profile: self.profile.name.clone(),
                })?;
        let plan = plan_rig_scan(self.profile);
        let frames: Vec<FrameInfo> = plan.iter().map(|f| f.info.clone()).collect();
        let geometry = self.profile.capture_geometry(self.part_id);
        let mode = if self.resume {
            OpenMode::Resume
        } else {
            OpenMode::Fresh
        };
        let (folder, report) = ScanFolder::open(
            self.capture_dir,
            &self.identity(),
            &frames,
            &geometry,
            settings.transfer,
            mode,
        )?;
        progress(&ScanEvent::Opened {
            dir: self.capture_dir.to_path_buf(),
            done: folder.done_count(),
            total: folder.len(),
            report,
        });
        let mut rig = CommandRig::new(
            settings,
            self.part_id,
            self.profile.acquisition.exposure_s,
            self.profile.rig.camera_px,
        );
        capture_into(
            &mut rig,
            &folder,
            &plan,
            &settings.image_format,
            progress,
            cancel,
        )
    }

    /// Capture, then build `out` from the capture folder with the existing
    /// build pipeline (the ABTF metadata names the rig "command").
    pub fn run(
        &self,
        opts: &BuildOptions,
        out: &Path,
        progress: &mut dyn FnMut(&ScanEvent),
        cancel: &AtomicBool,
    ) -> Result<(CaptureSummary, BuildReport), ScanError> {
        let summary = self.capture(progress, cancel)?;
        let report = build_capture_folder(self.capture_dir, self.profile, "command", opts, out)?;
        Ok((summary, report))
    }
}

/// Build `out` from a complete capture folder, naming `rig` in the metadata.
pub fn build_capture_folder(
    dir: &Path,
    profile: &Profile,
    rig: &str,
    opts: &BuildOptions,
    out: &Path,
) -> Result<BuildReport, ScanError> {
    let folder = FolderRig::open(dir, Some(profile))?;
    let src = Named {
        inner: &folder,
        name: rig.to_string(),
    };
    Ok(build_abtf(&src, opts, out)?)
}

/// A frame source under another name (for the ABTF metadata's `rig`).
struct Named<'a> {
    inner: &'a dyn FrameSource,
    name: String,
}

impl FrameSource for Named<'_> {
    fn geometry(&self) -> &CaptureGeometry {
        self.inner.geometry()
    }
    fn frames(&self) -> &[FrameInfo] {
        self.inner.frames()
    }
    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        self.inner.load(index)
    }
    fn describe(&self) -> String {
        self.name.clone()
    }
    fn sensor(&self) -> Option<crate::rig::DeclaredSensor> {
        self.inner.sensor()
    }
}

// ---------------------------------------------------------------------------
// Keeping the virtual rig's frames

/// A [`FrameSource`] that passes a deterministic rig through and commits
/// every frame the folder does not hold yet.
pub struct ResumableTee<'a> {
    inner: &'a dyn FrameSource,
    folder: &'a ScanFolder,
}

impl<'a> ResumableTee<'a> {
    pub fn new(inner: &'a dyn FrameSource, folder: &'a ScanFolder) -> Self {
        Self { inner, folder }
    }
}

impl FrameSource for ResumableTee<'_> {
    fn geometry(&self) -> &CaptureGeometry {
        self.inner.geometry()
    }
    fn frames(&self) -> &[FrameInfo] {
        self.inner.frames()
    }
    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        let img = self.inner.load(index)?;
        if !self.folder.is_done(index) {
            self.folder.commit_image(index, &img).map_err(|e| match e {
                ScanError::Rig(r) => r,
                other => RigError::Other(other.to_string()),
            })?;
        }
        Ok(img)
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn sensor(&self) -> Option<crate::rig::DeclaredSensor> {
        self.inner.sensor()
    }
}

/// The identity of a virtual-rig scan: the seed and defects decide its
/// images, with the profile's `rig`, `acquisition` and `sim` sections.
pub fn sim_identity(
    profile: &Profile,
    part_id: &str,
    seed: u64,
    defects: &[String],
    rotation_deg: Option<f64>,
) -> ScanIdentity {
    let mut detail = toml::Table::new();
    // A string: TOML integers stop at i64::MAX.
    detail.insert("seed".into(), toml::Value::String(seed.to_string()));
    if let Some(r) = rotation_deg {
        // Only when given, so that folders kept before the option resume.
        detail.insert("rotation_deg".into(), toml::Value::Float(r));
    }
    detail.insert(
        "defects".into(),
        toml::Value::Array(defects.iter().cloned().map(toml::Value::String).collect()),
    );
    ScanIdentity::new(
        profile,
        part_id,
        "sim",
        detail,
        &["rig", "acquisition", "sim"],
    )
}

/// Build `out` from a deterministic rig (the virtual rig) while keeping its
/// frames in `dir` as a resumable capture folder. With `resume`, frames
/// the folder already holds are not written again; the ABTF is built from
/// `src` either way, so it does not depend on the interruption.
pub fn build_keeping_captures(
    src: &dyn FrameSource,
    identity: &ScanIdentity,
    dir: &Path,
    resume: bool,
    opts: &BuildOptions,
    out: &Path,
) -> Result<(BuildReport, ResumeReport), ScanError> {
    let mode = if resume {
        OpenMode::Resume
    } else {
        // The virtual rig's scan is cheap to repeat: a new scan replaces it.
        OpenMode::Replace
    };
    let (mut folder, report) = ScanFolder::open(
        dir,
        identity,
        src.frames(),
        src.geometry(),
        Some(Transfer::Linear),
        mode,
    )?;
    folder.table_per_commit = false;
    let tee = ResumableTee::new(src, &folder);
    let built = build_abtf(&tee, opts, out);
    // The table of what was written, also when the build failed midway.
    let table = folder.write_table();
    let built = built?;
    table?;
    Ok((built, report))
}

// ---------------------------------------------------------------------------
// Ctrl-C

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
extern "C" fn on_sigint(_: libc::c_int) {
    // A second Ctrl-C while the first is being handled: leave at once.
    if INTERRUPTED.swap(true, Ordering::SeqCst) {
        // SAFETY: _exit is async-signal-safe.
        unsafe { libc::_exit(130) }
    }
}

/// While alive, Ctrl-C sets [`InterruptGuard::flag`] instead of killing the
/// process, so a scan stops between captures (killing the running command)
/// and says how to resume; a second Ctrl-C exits at once. Dropping it
/// restores the default.
pub struct InterruptGuard {
    #[cfg(unix)]
    previous: libc::sighandler_t,
}

impl InterruptGuard {
    pub fn install() -> Self {
        INTERRUPTED.store(false, Ordering::SeqCst);
        #[cfg(unix)]
        {
            let handler = on_sigint as extern "C" fn(libc::c_int);
            // SAFETY: installs a handler that only touches an atomic and
            // calls _exit, both async-signal-safe.
            let previous = unsafe { libc::signal(libc::SIGINT, handler as libc::sighandler_t) };
            Self { previous }
        }
        #[cfg(not(unix))]
        {
            Self {}
        }
    }

    pub fn flag(&self) -> &'static AtomicBool {
        &INTERRUPTED
    }
}

impl Drop for InterruptGuard {
    fn drop(&mut self) {
        #[cfg(unix)]
        {
            let restore = if self.previous == libc::SIG_ERR {
                libc::SIG_DFL
            } else {
                self.previous
            };
            // SAFETY: restores the handler found at install time.
            unsafe {
                libc::signal(libc::SIGINT, restore);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// CLI

/// `scan --rig command`: capture (printing one line per capture to stderr,
/// Ctrl-C stops cleanly), then build. The capture folder is `keep` or
/// `OUT` with the extension `.captures`.
pub fn run_command_scan_cli(
    profile: &Profile,
    part_id: &str,
    keep: Option<&Path>,
    resume: bool,
    opts: &BuildOptions,
    out: &Path,
) -> Result<BuildReport, ScanError> {
    let default_dir;
    let dir = match keep {
        Some(d) => d,
        None => {
            default_dir = out.with_extension("captures");
            &default_dir
        }
    };
    let scan = CommandScan {
        profile,
        part_id,
        capture_dir: dir,
        resume,
    };
    let guard = InterruptGuard::install();
    let summary = scan.capture(&mut print_event, guard.flag())?;
    drop(guard);
    eprintln!(
        "scan: {} captured, {} kept, in {:.1} s; building {}",
        summary.captured,
        summary.kept,
        summary.seconds,
        out.display()
    );
    build_capture_folder(dir, profile, "command", opts, out)
}

/// One stderr line per event.
pub fn print_event(e: &ScanEvent) {
    match e {
        ScanEvent::Opened {
            dir,
            done,
            total,
            report,
        } => {
            eprintln!(
                "scan: capture folder {} ({done} of {total} situations done)",
                dir.display()
            );
            for l in report.lines() {
                eprintln!("scan: {l}");
            }
        }
        ScanEvent::Captured {
            path,
            theta_deg,
            rotary_deg,
            done,
            total,
            ..
        } => {
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy())
                .unwrap_or_default();
            eprintln!("scan: {done}/{total} {name} (θ {theta_deg}°, rotary {rotary_deg}°)");
        }
        ScanEvent::Notice(n) => eprintln!("scan: note: {n}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geometry() -> CaptureGeometry {
        CaptureGeometry {
            camera_px: [8, 6],
            channels: 1,
            rotation_center_px: [3.5, 2.5],
            arc_azimuth_deg: 0.0,
            roi_px: [2, 1, 4, 4],
            mm_per_px: 0.1,
            part_id: "P".into(),
        }
    }

    fn frames(n: usize) -> Vec<FrameInfo> {
        (0..n)
            .map(|i| FrameInfo {
                label: format!("f{i}"),
                light: FrameLight::Rig {
                    theta_deg: 10.0 + i as f64,
                    rotary_deg: 0.0,
                },
                intensity: None,
                exposure_s: Some(0.01),
            })
            .collect()
    }

    fn identity(part: &str) -> ScanIdentity {
        let profile = Profile::builtin("quick").expect("quick");
        ScanIdentity::new(
            &profile,
            part,
            "command",
            toml::Table::new(),
            &["rig", "acquisition"],
        )
    }

    fn image(v: f32) -> ImageF32 {
        let mut img = ImageF32::new(8, 6, 1);
        img.data
            .iter_mut()
            .enumerate()
            .for_each(|(k, x)| *x = v + k as f32 * 1e-3);
        img
    }

    fn listed(dir: &Path) -> Vec<String> {
        let text = fs::read_to_string(dir.join(CAPTURE_CSV)).unwrap();
        text.lines()
            .skip(1)
            .map(|l| l.split(',').next().unwrap().to_string())
            .collect()
    }

    #[test]
    fn resume_keeps_whole_images_and_recaptures_the_rest() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("caps");
        let fr = frames(5);
        let g = geometry();
        let (f, rep) =
            ScanFolder::open(&dir, &identity("P"), &fr, &g, None, OpenMode::Fresh).unwrap();
        assert!(!rep.resumed);
        for i in 0..4 {
            f.commit_image(i, &image(0.1 * i as f32)).unwrap();
        }
        assert_eq!(listed(&dir).len(), 4);
        drop(f);
        // The crash states: frame 1 truncated, frame 2's row written but its
        // image lost, frame 3's image renamed but its row not written, a
        // partial file of frame 4.
        let f1 = dir.join("frame_0001.png");
        let bytes = fs::read(&f1).unwrap();
        fs::write(&f1, &bytes[..bytes.len() / 2]).unwrap();
        fs::remove_file(dir.join("frame_0002.png")).unwrap();
        let csv = fs::read_to_string(dir.join(CAPTURE_CSV)).unwrap();
        let csv: String = csv
            .lines()
            .filter(|l| !l.starts_with("frame_0003"))
            .map(|l| format!("{l}\n"))
            .collect();
        fs::write(dir.join(CAPTURE_CSV), csv).unwrap();
        fs::write(dir.join(".partial-frame_0004-1.png"), b"half").unwrap();

        // A fresh scan refuses the folder; resume with another part refuses it.
        let fresh = ScanFolder::open(&dir, &identity("P"), &fr, &g, None, OpenMode::Fresh);
        assert!(
            fresh
                .err()
                .is_some_and(|e| e.to_string().contains("--resume"))
        );
        let other = ScanFolder::open(&dir, &identity("Q"), &fr, &g, None, OpenMode::Resume);
        let msg = other.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(msg.contains("part \"P\", not \"Q\""), "{msg}");

        let (f, rep) =
            ScanFolder::open(&dir, &identity("P"), &fr, &g, None, OpenMode::Resume).unwrap();
        assert!(rep.resumed);
        assert_eq!(rep.kept, 2, "{rep:?}");
        assert_eq!(rep.damaged.len(), 1, "{rep:?}");
        assert!(rep.damaged[0].contains("frame_0001"), "{rep:?}");
        assert_eq!(rep.rows_without_image, vec!["frame_0002.png".to_string()]);
        assert_eq!(rep.images_without_row, vec!["frame_0003.png".to_string()]);
        assert_eq!(rep.partial_removed, 1);
        assert!(!dir.join("frame_0001.png").exists());
        assert_eq!(listed(&dir), vec!["frame_0000.png", "frame_0003.png"]);
        let pending: Vec<usize> = (0..5).filter(|&i| !f.is_done(i)).collect();
        assert_eq!(pending, vec![1, 2, 4]);
        for i in pending {
            f.commit_image(i, &image(0.5)).unwrap();
        }
        let rig = FolderRig::open(&dir, None).unwrap();
        assert_eq!(rig.frames().len(), 5);
    }

    #[test]
    fn resume_refuses_a_changed_profile() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("caps");
        let fr = frames(2);
        let g = geometry();
        ScanFolder::open(&dir, &identity("P"), &fr, &g, None, OpenMode::Fresh).unwrap();
        let mut profile = Profile::builtin("quick").unwrap();
        profile.acquisition.exposure_s = 0.02;
        let id = ScanIdentity::new(
            &profile,
            "P",
            "command",
            toml::Table::new(),
            &["rig", "acquisition"],
        );
        let msg = ScanFolder::open(&dir, &id, &fr, &g, None, OpenMode::Resume)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            msg.contains("acquisition.exposure_s was 0.01, is 0.02"),
            "{msg}"
        );
        let mut id = identity("P");
        id.rig = "sim".into();
        let msg = ScanFolder::open(&dir, &id, &fr, &g, None, OpenMode::Resume)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(msg.contains("command rig, not the sim rig"), "{msg}");
        // A folder of captures that no resumable scan wrote.
        let plain = tmp.path().join("plain");
        fs::create_dir_all(&plain).unwrap();
        fs::write(plain.join(CAPTURE_CSV), "file,theta_deg,rotary_deg\n").unwrap();
        let msg = ScanFolder::open(&plain, &identity("P"), &fr, &g, None, OpenMode::Resume)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(msg.contains("no scan.toml"), "{msg}");
    }

    #[test]
    fn frame_names_parse() {
        assert_eq!(parse_frame_name("frame_0012.png"), Some((12, "png")));
        assert_eq!(parse_frame_name("frame_12345.TIF"), Some((12345, "TIF")));
        assert_eq!(parse_frame_name("frame_.png"), None);
        assert_eq!(parse_frame_name("frame_01.txt"), None);
        assert_eq!(parse_frame_name("xframe_01.png"), None);
    }
}
