//! Background jobs of the station: every scan, compare, golden build,
//! render and report runs on its own thread and reports typed progress
//! ([`JobMsg`]) over one channel, which the UI drains on every tick; the UI
//! thread never waits on any of them.
//!
//! Cancelling (Esc) sets a shared flag. A scan checks it before every frame
//! (the wrapping [`ProgressSource`] fails the next `load`, so `build_abtf`
//! aborts and removes its temporary file); compare and golden builds check
//! it themselves and write nothing. A cancelled inspection also removes the
//! scan it had finished, so no half-done inspection is left behind.

use super::app::{
    Command, GoldenJob, GoldenSummary, InspectRequest, JobMsg, Level, Outcome, RenderRequest, Rig,
    StationPaths, Thumb, Views,
};
use crate::build::{BuildOptions, build_abtf};
use crate::golden::{
    GoldenModel, GoldenOptions, GoldenProgress, build_golden_with_progress,
    extend_golden_with_progress,
};
use crate::history::{History, HistoryFilter, HistoryRecord};
use crate::image_buf::ImageF32;
use crate::inspect::{CompareError, CompareOptions, Verdict, compare};
use crate::profile::Profile;
use crate::rig::folder::FolderRig;
use crate::rig::sim::{DefectSpec, SimRig, rotation_across_tolerance};
use crate::rig::{CaptureGeometry, FrameInfo, FrameSource, RigError};
use image::RgbaImage;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Edge of the live capture thumbnail, pixels.
const CAPTURE_THUMB_PX: u32 = 48;
/// At most this often a capture thumbnail is made.
const CAPTURE_THUMB_EVERY: Duration = Duration::from_millis(150);
/// The text of the error a cancelled scan's `load` returns.
const CANCELLED: &str = "cancelled by the operator";

/// Runs [`Command`]s on threads; collects their messages.
pub struct Jobs {
    paths: StationPaths,
    tx: Sender<JobMsg>,
    rx: Receiver<JobMsg>,
    cancel: Arc<AtomicBool>,
    workers: Vec<JoinHandle<()>>,
    render_tx: Option<Sender<RenderRequest>>,
    render: Option<JoinHandle<()>>,
}

impl Jobs {
    pub fn new(paths: StationPaths) -> Self {
        let (tx, rx) = channel();
        let (render_tx, render_rx) = channel::<RenderRequest>();
        let rtx = tx.clone();
        let render = std::thread::Builder::new()
            .name("tui-render".into())
            .spawn(move || render_worker(render_rx, rtx))
            .ok();
        Self {
            paths,
            tx,
            rx,
            cancel: Arc::new(AtomicBool::new(false)),
            workers: Vec::new(),
            render_tx: Some(render_tx),
            render,
        }
    }

    /// Messages that arrived since the last call (never blocks).
    pub fn drain(&mut self) -> Vec<JobMsg> {
        self.workers.retain(|w| !w.is_finished());
        self.rx.try_iter().collect()
    }

    /// Start `cmd` (returns at once).
    pub fn execute(&mut self, cmd: Command) {
        let tx = self.tx.clone();
        let paths = self.paths.clone();
        match cmd {
            Command::Quit => {}
            Command::Cancel => self.cancel.store(true, Ordering::SeqCst),
            Command::Render(r) => {
                if let Some(rtx) = &self.render_tx
                    && rtx.send(r.clone()).is_err()
                {
                    let _ = tx.send(JobMsg::ViewsFailed {
                        seq: r.seq,
                        message: "the render thread stopped".into(),
                    });
                }
            }
            Command::Inspect(req) => {
                let cancel = self.fresh_cancel();
                self.spawn("tui-inspect", JobMsg::InspectionFailed, move || {
                    let msg = inspect(&paths, &req, &cancel, &tx);
                    let _ = tx.send(msg);
                });
            }
            Command::ExportReport {
                compare_dir,
                history_id,
            } => self.spawn("tui-report", JobMsg::ReportFailed, move || {
                let _ = tx.send(export(&paths, &compare_dir, history_id));
            }),
            Command::BuildGolden {
                profile,
                golden_dir,
                parts,
                rig,
            } => {
                let cancel = self.fresh_cancel();
                self.spawn("tui-golden", JobMsg::GoldenFailed, move || {
                    let msg = match build_new_golden(
                        &paths,
                        &profile,
                        &golden_dir,
                        GoldenSource::new(rig, parts),
                        &cancel,
                        &tx,
                    ) {
                        Ok(m) => JobMsg::GoldenDone(m),
                        Err(e) => JobMsg::GoldenFailed(e),
                    };
                    let _ = tx.send(msg);
                });
            }
            Command::ExtendGolden {
                profile,
                golden_dir,
                scans,
                verdicts,
                reason,
            } => {
                let cancel = self.fresh_cancel();
                self.spawn("tui-golden", JobMsg::GoldenFailed, move || {
                    let note = crate::golden::AuditNote {
                        verdicts: scans.iter().cloned().zip(verdicts).collect(),
                        reason,
                        by: "station".into(),
                        removed: vec![],
                    };
                    let msg = match extend(&profile, &golden_dir, &scans, note, &cancel, &tx) {
                        Ok(m) => JobMsg::GoldenDone(m),
                        Err(e) => JobMsg::GoldenFailed(e),
                    };
                    let _ = tx.send(msg);
                });
            }
            Command::CaptureGoldenPart { profile } => {
                let cancel = self.fresh_cancel();
                self.spawn("tui-golden", JobMsg::GoldenFailed, move || {
                    let msg = match capture_golden_part(&paths, &profile, &cancel, &tx) {
                        Ok(m) => JobMsg::GoldenDone(m),
                        Err(e) => JobMsg::GoldenFailed(e),
                    };
                    let _ = tx.send(msg);
                });
            }
            Command::LoadGolden(dir) => self.spawn(
                "tui-golden-info",
                |m| JobMsg::GoldenInfo(Err(m)),
                move || {
                    let _ = tx.send(JobMsg::GoldenInfo(golden_summary(&dir)));
                },
            ),
            Command::LoadHistory => self.spawn(
                "tui-history",
                |m| JobMsg::HistoryRows(Err(m)),
                move || {
                    let r = History::open(&paths.db)
                        .and_then(|h| {
                            h.list(&HistoryFilter {
                                text: String::new(),
                                limit: 2000,
                            })
                        })
                        .map_err(|e| e.to_string());
                    if let Ok(rows) = &r {
                        let mut current = crate::history::CurrentVersions::default();
                        let versions = rows
                            .iter()
                            .filter_map(|row| {
                                let v = current.now(&row.golden)?.to_string();
                                Some((row.golden.clone(), v))
                            })
                            .collect();
                        let _ = tx.send(JobMsg::HistoryVersions(versions));
                    }
                    let _ = tx.send(JobMsg::HistoryRows(r));
                },
            ),
            Command::OpenResult {
                compare_dir,
                part_id,
                history_id,
            } => self.spawn("tui-open", JobMsg::InspectionFailed, move || {
                let msg = match outcome_from_dir(&compare_dir) {
                    Ok(mut o) => {
                        o.reopened = true;
                        o.history_id = Some(history_id);
                        if o.part_id.is_empty() {
                            o.part_id = part_id;
                        }
                        JobMsg::Reopened(Box::new(o))
                    }
                    Err(e) => JobMsg::Note(Level::Error, format!("cannot reopen {part_id}: {e}")),
                };
                let _ = tx.send(msg);
            }),
        }
    }

    fn fresh_cancel(&mut self) -> Arc<AtomicBool> {
        self.cancel = Arc::new(AtomicBool::new(false));
        self.cancel.clone()
    }

    /// Run `f` on a thread named `name`. Should it panic, `on_panic` turns
    /// the panic message into the job's failure message, so the station
    /// leaves its busy state and says what happened.
    fn spawn(
        &mut self,
        name: &str,
        on_panic: impl FnOnce(String) -> JobMsg + Send + 'static,
        f: impl FnOnce() + Send + 'static,
    ) {
        let tx = self.tx.clone();
        let job = move || {
            if let Err(payload) = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
                let _ = tx.send(on_panic(format!(
                    "internal error: {}",
                    panic_text(&payload)
                )));
            }
        };
        match std::thread::Builder::new().name(name.into()).spawn(job) {
            Ok(h) => self.workers.push(h),
            Err(e) => {
                let _ = self.tx.send(JobMsg::Note(
                    Level::Error,
                    format!("cannot start a background job: {e}"),
                ));
            }
        }
    }

    /// Cancel everything and wait for the workers, so that no job is cut
    /// off mid-write when the process exits.
    pub fn shutdown(&mut self) {
        self.cancel.store(true, Ordering::SeqCst);
        self.render_tx = None;
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
        if let Some(r) = self.render.take() {
            let _ = r.join();
        }
    }
}

impl Drop for Jobs {
    fn drop(&mut self) {
        self.shutdown();
    }
}

/// A [`FrameSource`] that counts frames, reports progress, keeps the latest
/// frame as a thumbnail and fails the next frame once cancelled.
pub struct ProgressSource<'a> {
    inner: &'a dyn FrameSource,
    cancel: &'a AtomicBool,
    done: AtomicUsize,
    start: Instant,
    last_thumb: Mutex<Option<Instant>>,
    tx: Mutex<Sender<JobMsg>>,
}

impl<'a> ProgressSource<'a> {
    pub fn new(inner: &'a dyn FrameSource, cancel: &'a AtomicBool, tx: Sender<JobMsg>) -> Self {
        Self {
            inner,
            cancel,
            done: AtomicUsize::new(0),
            start: Instant::now(),
            last_thumb: Mutex::new(None),
            tx: Mutex::new(tx),
        }
    }

    fn send(&self, m: JobMsg) {
        if let Ok(tx) = self.tx.lock() {
            let _ = tx.send(m);
        }
    }
}

impl FrameSource for ProgressSource<'_> {
    fn geometry(&self) -> &CaptureGeometry {
        self.inner.geometry()
    }
    fn frames(&self) -> &[FrameInfo] {
        self.inner.frames()
    }
    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        if self.cancel.load(Ordering::SeqCst) {
            return Err(RigError::Other(CANCELLED.into()));
        }
        let img = self.inner.load(index)?;
        let done = self.done.fetch_add(1, Ordering::SeqCst) + 1;
        self.send(JobMsg::ScanProgress {
            done,
            total: self.inner.frames().len(),
            elapsed_s: self.start.elapsed().as_secs_f64(),
        });
        let due = match self.last_thumb.lock() {
            Ok(mut last) => {
                let due = last.is_none_or(|t| t.elapsed() >= CAPTURE_THUMB_EVERY);
                if due {
                    *last = Some(Instant::now());
                }
                due
            }
            Err(_) => false,
        };
        if due {
            self.send(JobMsg::Capture(thumb_of_frame(&img, CAPTURE_THUMB_PX)));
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

/// A grey thumbnail of a linear frame (box-averaged, scaled to its maximum,
/// sRGB-like gamma for the eye).
pub fn thumb_of_frame(img: &ImageF32, edge: u32) -> Thumb {
    let (w, h) = (img.width.max(1), img.height.max(1));
    let scale = edge as f64 / w.max(h) as f64;
    let tw = ((w as f64 * scale).round() as u32).clamp(1, edge);
    let th = ((h as f64 * scale).round() as u32).clamp(1, edge);
    let ch = img.channels.max(1) as usize;
    let mut vals = vec![0f32; (tw * th) as usize];
    for ty in 0..th {
        for tx in 0..tw {
            let (x0, x1) = (tx * w / tw, ((tx + 1) * w / tw).max(tx * w / tw + 1));
            let (y0, y1) = (ty * h / th, ((ty + 1) * h / th).max(ty * h / th + 1));
            let (mut sum, mut n) = (0f64, 0u32);
            for y in y0..y1.min(img.height) {
                for x in x0..x1.min(img.width) {
                    let i = img.index(x, y);
                    let px = img.data.get(i..i + ch).unwrap_or(&[]);
                    sum += px.iter().map(|&v| v as f64).sum::<f64>() / ch as f64;
                    n += 1;
                }
            }
            vals[(ty * tw + tx) as usize] = if n > 0 { (sum / n as f64) as f32 } else { 0.0 };
        }
    }
    let max = vals
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0f32, f32::max);
    let rgb = vals
        .iter()
        .map(|&v| {
            let t = if max > 0.0 && v.is_finite() {
                (v / max).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let g = (t.powf(1.0 / 2.2) * 255.0).round() as u8;
            [g, g, g]
        })
        .collect();
    Thumb {
        width: tw,
        height: th,
        rgb,
    }
}

/// An RGBA view as a [`Thumb`] (alpha dropped).
pub fn thumb_of_rgba(img: &RgbaImage) -> Thumb {
    Thumb {
        width: img.width(),
        height: img.height(),
        rgb: img.pixels().map(|p| [p[0], p[1], p[2]]).collect(),
    }
}

/// The message of a panic payload.
fn panic_text(payload: &Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        (*s).to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".to_string()
    }
}

/// How many rendered pixels per displayed pixel, each way.
const SUPERSAMPLE: u32 = 4;

/// `img` box-averaged down to `w` × `h` (each output pixel the mean of the
/// input pixels it covers; never upsamples).
pub fn box_down(img: &RgbaImage, w: u32, h: u32) -> RgbaImage {
    let (iw, ih) = img.dimensions();
    if iw == 0 || ih == 0 || (w >= iw && h >= ih) {
        return img.clone();
    }
    let (w, h) = (w.clamp(1, iw), h.clamp(1, ih));
    RgbaImage::from_fn(w, h, |x, y| {
        let (x0, x1) = (x * iw / w, ((x + 1) * iw / w).max(x * iw / w + 1));
        let (y0, y1) = (y * ih / h, ((y + 1) * ih / h).max(y * ih / h + 1));
        let mut sum = [0u32; 4];
        for yy in y0..y1.min(ih) {
            for xx in x0..x1.min(iw) {
                let p = img.get_pixel(xx, yy);
                for c in 0..4 {
                    sum[c] += p[c] as u32;
                }
            }
        }
        let n = ((x1.min(iw) - x0) * (y1.min(ih) - y0)).max(1);
        image::Rgba(sum.map(|v| ((v + n / 2) / n) as u8))
    })
}

/// A stable seed for the virtual rig from a part id (FNV-1a), so the same
/// part id scans the same placement.
pub fn seed_of(part_id: &str) -> u64 {
    part_id.bytes().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x100000001b3)
    })
}

fn stamp() -> String {
    chrono::Utc::now().format("%Y%m%dT%H%M%S%.3fZ").to_string()
}

fn build_options(profile: &Profile) -> BuildOptions {
    BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        extra_metadata: Default::default(),
    }
}

enum ScanEnd {
    Cancelled,
    Failed(String),
}

/// Scan `part_id` on the virtual rig into `out`, reporting progress; with
/// `rotation_deg` the part lies turned so instead of as the seed draws it.
#[allow(clippy::too_many_arguments, reason = "one scan's inputs")]
fn scan_virtual(
    profile: &Profile,
    part_id: &str,
    seed: u64,
    rotation_deg: Option<f64>,
    defects: Vec<DefectSpec>,
    out: &Path,
    cancel: &AtomicBool,
    tx: &Sender<JobMsg>,
) -> Result<(), ScanEnd> {
    let mut sim = SimRig::new(profile, part_id, seed, defects)
        .map_err(|e| ScanEnd::Failed(format!("virtual rig: {e}")))?;
    if let Some(r) = rotation_deg {
        sim = sim.with_rotation(r);
    }
    scan_from(&sim, profile, part_id, out, cancel, tx)
}

/// Build `out` from `rig` through a [`ProgressSource`].
fn scan_from(
    rig: &dyn FrameSource,
    profile: &Profile,
    part_id: &str,
    out: &Path,
    cancel: &AtomicBool,
    tx: &Sender<JobMsg>,
) -> Result<(), ScanEnd> {
    let src = ProgressSource::new(rig, cancel, tx.clone());
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir)
            .map_err(|e| ScanEnd::Failed(format!("cannot create {}: {e}", dir.display())))?;
    }
    match build_abtf(&src, &build_options(profile), out) {
        Ok(r) => {
            // Samples stored clamped (e.g. above full scale): the operator
            // should know, the inspection goes on.
            if let Some(w) = r.warning() {
                let _ = tx.send(JobMsg::Note(Level::Warn, format!("{part_id}: {w}")));
            }
            Ok(())
        }
        Err(_) if cancel.load(Ordering::SeqCst) => Err(ScanEnd::Cancelled),
        Err(e) => Err(ScanEnd::Failed(format!("scan of {part_id}: {e}"))),
    }
}

/// Capture `part_id` with the profile's `[rig.command]` into the capture
/// folder `dir` (kept: it is the raw record, and `scan --resume` can finish
/// an interrupted one), reporting each capture, then build `out` from it.
fn scan_command(
    profile: &Profile,
    part_id: &str,
    dir: &Path,
    out: &Path,
    cancel: &AtomicBool,
    tx: &Sender<JobMsg>,
) -> Result<(), ScanEnd> {
    use crate::rig::scan::{CommandScan, ScanError, ScanEvent};
    let t0 = Instant::now();
    let mut last_thumb: Option<Instant> = None;
    let scan = CommandScan {
        profile,
        part_id,
        capture_dir: dir,
        resume: false,
    };
    let mut progress = |e: &ScanEvent| match e {
        ScanEvent::Opened { done, total, .. } => {
            let _ = tx.send(JobMsg::ScanProgress {
                done: *done,
                total: *total,
                elapsed_s: t0.elapsed().as_secs_f64(),
            });
        }
        ScanEvent::Captured {
            path, done, total, ..
        } => {
            let _ = tx.send(JobMsg::ScanProgress {
                done: *done,
                total: *total,
                elapsed_s: t0.elapsed().as_secs_f64(),
            });
            if last_thumb.is_none_or(|t| t.elapsed() >= CAPTURE_THUMB_EVERY) {
                last_thumb = Some(Instant::now());
                if let Ok(img) = crate::rig::folder::load_image_linear(path, None) {
                    let _ = tx.send(JobMsg::Capture(thumb_of_frame(&img, CAPTURE_THUMB_PX)));
                }
            }
        }
        ScanEvent::Notice(_) => {}
    };
    match scan.capture(&mut progress, cancel) {
        Ok(_) => {}
        Err(ScanError::Cancelled { .. }) => return Err(ScanEnd::Cancelled),
        Err(e) => return Err(ScanEnd::Failed(format!("hardware rig: {e}"))),
    }
    match FolderRig::open(dir, Some(profile)) {
        Ok(rig) => scan_from(&rig, profile, part_id, out, cancel, tx),
        Err(e) => Err(ScanEnd::Failed(format!(
            "capture folder {}: {e}",
            dir.display()
        ))),
    }
}

/// Scan, compare, record: the whole inspection of one part.
fn inspect(
    paths: &StationPaths,
    req: &InspectRequest,
    cancel: &AtomicBool,
    tx: &Sender<JobMsg>,
) -> JobMsg {
    let t0 = Instant::now();
    let profile = match Profile::resolve(&req.profile) {
        Ok(p) => p,
        Err(e) => return JobMsg::InspectionFailed(format!("profile {}: {e}", req.profile)),
    };
    if let Err(e) = GoldenModel::open(&req.golden_dir) {
        return JobMsg::InspectionFailed(format!("golden model: {e} (F4 to build one)"));
    }
    let name = format!(
        "{}_{}",
        crate::report::sanitize_component(&req.part_id),
        stamp()
    );
    let scan_path = paths.work_dir.join("scans").join(format!("{name}.abtf"));
    let compare_dir = paths.work_dir.join("compare").join(&name);
    let scanned = match req.rig {
        Rig::Virtual => {
            let defects = req.defect.map(DefectSpec::new).into_iter().collect();
            scan_virtual(
                &profile,
                &req.part_id,
                seed_of(&req.part_id),
                None,
                defects,
                &scan_path,
                cancel,
                tx,
            )
        }
        Rig::Folder => {
            let dir = paths.capture_dir(&req.part_id);
            match FolderRig::open(&dir, Some(&profile)) {
                Ok(rig) => scan_from(&rig, &profile, &req.part_id, &scan_path, cancel, tx),
                Err(e) => Err(ScanEnd::Failed(format!(
                    "no capture of {} in {}: {e}",
                    req.part_id,
                    dir.display()
                ))),
            }
        }
        Rig::Command => {
            let dir = paths.work_dir.join("captures").join(&name);
            scan_command(&profile, &req.part_id, &dir, &scan_path, cancel, tx)
        }
    };
    match scanned {
        Ok(()) => {}
        Err(ScanEnd::Cancelled) => return JobMsg::InspectionCancelled,
        Err(ScanEnd::Failed(m)) => return JobMsg::InspectionFailed(m),
    }
    let _ = tx.send(JobMsg::Comparing);
    let mut opts = CompareOptions::from_profile(&profile);
    let flag = Arc::new(AtomicBool::new(false));
    opts.cancel = Some(flag.clone());
    // Forward the station's cancel to compare's own flag while it runs.
    let done = AtomicBool::new(false);
    let result = std::thread::scope(|s| {
        s.spawn(|| {
            while !done.load(Ordering::SeqCst) {
                if cancel.load(Ordering::SeqCst) {
                    flag.store(true, Ordering::SeqCst);
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        });
        let r = compare(&req.golden_dir, &scan_path, &profile, &compare_dir, &opts);
        done.store(true, Ordering::SeqCst);
        r
    });
    let result = match result {
        Ok(r) => r,
        Err(e) => {
            // No half-done inspection: the scan goes with it.
            let _ = std::fs::remove_file(&scan_path);
            if matches!(e, CompareError::Cancelled) {
                return JobMsg::InspectionCancelled;
            }
            return JobMsg::InspectionFailed(format!("compare of {}: {e}", req.part_id));
        }
    };
    let mut outcome = match outcome_from_dir(&compare_dir) {
        Ok(o) => o,
        Err(e) => return JobMsg::InspectionFailed(format!("results of {}: {e}", req.part_id)),
    };
    let record = HistoryRecord {
        id: 0,
        part_id: req.part_id.clone(),
        time_utc: chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        profile: profile.name.clone(),
        golden: req.golden_dir.display().to_string(),
        verdict: result.verdict.name().to_string(),
        defect_count: outcome.defects.len() as u32,
        report_path: String::new(),
        compare_dir: compare_dir.display().to_string(),
        golden_version: outcome.golden_version.clone(),
    };
    // Never lost silently: what the database does not take now goes to its
    // journal, replayed the next time it is opened.
    let history_id = match crate::history::record_durably(&paths.db, &record) {
        Ok(crate::history::Recorded::Stored(id)) => id,
        Ok(crate::history::Recorded::Journaled { error, journal }) => {
            let _ = tx.send(JobMsg::Note(
                Level::Warn,
                format!(
                    "history busy ({error}): recorded in {} for later",
                    journal.display()
                ),
            ));
            None
        }
        Err(e) => {
            let _ = tx.send(JobMsg::Note(
                Level::Error,
                format!("not recorded in the history: {e}"),
            ));
            None
        }
    };
    outcome.part_id = req.part_id.clone();
    outcome.pass = result.verdict == Verdict::Pass;
    outcome.scan_path = scan_path;
    outcome.history_id = history_id;
    outcome.seconds = t0.elapsed().as_secs_f64();
    outcome.warnings = result.warnings.clone();
    JobMsg::InspectionDone(Box::new(outcome))
}

/// A result as the station shows it, read from its compare folder (what
/// compare wrote: `summary.json`, `defects.csv`, `situations.csv`,
/// `defects/<id>.csv`), for a fresh inspection and for one reopened from
/// the history alike.
pub fn outcome_from_dir(dir: &Path) -> Result<Outcome, String> {
    let read = |name: &str| {
        let p = dir.join(name);
        std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display()))
    };
    let summary: serde_json::Value = serde_json::from_slice(&read("summary.json")?)
        .map_err(|e| format!("{}: {e}", dir.join("summary.json").display()))?;
    let text = |v: &serde_json::Value| v.as_str().unwrap_or_default().to_string();
    let csv_rows = |name: &str| -> Result<Vec<csv::StringRecord>, String> {
        let p = dir.join(name);
        let bytes = read(name)?;
        csv::Reader::from_reader(bytes.as_slice())
            .records()
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| format!("{}: {e}", p.display()))
    };
    let f = |r: &csv::StringRecord, k: usize| -> f64 {
        r.get(k).and_then(|v| v.parse().ok()).unwrap_or(0.0)
    };
    let situations = csv_rows("situations.csv")?;
    let mut thetas: Vec<f64> = situations.iter().map(|r| f(r, 0)).collect();
    let mut phis: Vec<f64> = situations.iter().map(|r| f(r, 1)).collect();
    for v in [&mut thetas, &mut phis] {
        v.sort_by(f64::total_cmp);
        v.dedup_by(|a, b| (*a - *b).abs() < 1e-6);
    }
    let mut defects = Vec::new();
    for r in csv_rows("defects.csv")? {
        let id = f(&r, 0) as u32;
        let mut grid = vec![vec![0f32; phis.len()]; thetas.len()];
        // A missing response leaves the grid dark (older folders).
        for s in csv_rows(&format!("defects/{id}.csv")).unwrap_or_default() {
            let (it, ip) = (
                super::app::nearest(&thetas, f(&s, 0)),
                super::app::nearest(&phis, f(&s, 1)),
            );
            if let Some(c) = grid.get_mut(it).and_then(|row| row.get_mut(ip)) {
                *c = f(&s, 3) as f32;
            }
        }
        defects.push(super::app::DefectRow {
            id,
            class: r.get(13).unwrap_or("unknown").to_string(),
            area_mm2: f(&r, 6),
            peak_score: f(&r, 9) as f32,
            theta_deg: f(&r, 11),
            phi_deg: f(&r, 12),
            response: grid,
            bbox: (
                f(&r, 1) as u32,
                f(&r, 2) as u32,
                f(&r, 3) as u32,
                f(&r, 4) as u32,
            ),
            centroid: (f(&r, 7), f(&r, 8)),
        });
    }
    let threshold = summary["thresholds"]["high"]
        .as_f64()
        .or_else(|| summary["thresholds"]["threshold_high"].as_f64())
        .unwrap_or(0.0);
    Ok(Outcome {
        part_id: text(&summary["sample"]["part_id"]),
        pass: summary["verdict"].as_str() == Some("pass")
            && summary["verdict_status"].as_str() != Some("invalid"),
        defects,
        compare_dir: dir.to_path_buf(),
        scan_path: PathBuf::from(text(&summary["sample"]["path"])),
        history_id: None,
        thetas,
        phis,
        seconds: 0.0,
        warnings: summary["warnings"]
            .as_array()
            .map(|a| a.iter().map(text).collect())
            .unwrap_or_default(),
        golden_version: text(&summary["golden"]["version"]),
        mm_per_px: summary["golden"]["mm_per_px"].as_f64().unwrap_or(0.0),
        size_px: (
            summary["golden"]["width"].as_u64().unwrap_or(0) as u32,
            summary["golden"]["height"].as_u64().unwrap_or(0) as u32,
        ),
        threshold,
        reopened: false,
    })
}

fn export(paths: &StationPaths, compare_dir: &Path, history_id: Option<i64>) -> JobMsg {
    use crate::history::{Recorded, set_report_path_durably};
    let opts = crate::report::ReportOptions {
        reports_root: paths.reports_root.clone(),
        ..Default::default()
    };
    match crate::report::write_report(compare_dir, None, &opts) {
        Ok(r) => {
            let note = match set_report_path_durably(
                &paths.db,
                history_id,
                &compare_dir.display().to_string(),
                &r.index_html.display().to_string(),
            ) {
                Ok(Recorded::Stored(_)) => None,
                Ok(Recorded::Journaled { journal, .. }) => Some(format!(
                    "report written; the history notes it from {} when it can",
                    journal.display()
                )),
                Err(e) => Some(format!("report written, but not noted in the history: {e}")),
            };
            JobMsg::ReportDone {
                path: r.index_html,
                note,
            }
        }
        Err(e) => JobMsg::ReportFailed(e.to_string()),
    }
}

fn golden_progress<'a>(
    tx: &'a Sender<JobMsg>,
    label: &'a str,
) -> impl Fn(&GoldenProgress) + Sync + 'a {
    let tx = Mutex::new(tx.clone());
    move |p: &GoldenProgress| {
        let (what, done, total) = match p {
            GoldenProgress::RegistrationImages { done, total } => ("registering", *done, *total),
            GoldenProgress::Registered { .. } => return,
            GoldenProgress::Planes { done, total } => ("accumulating situations", *done, *total),
            GoldenProgress::Committing => ("writing the model", 1, 1),
        };
        if let Ok(tx) = tx.lock() {
            let _ = tx.send(JobMsg::GoldenProgress(GoldenJob {
                label: format!("{label}: {what}"),
                done,
                total,
            }));
        }
    }
}

/// Where a new golden model's good parts come from.
enum GoldenSource {
    /// This many parts scanned on the virtual rig.
    Virtual(usize),
    /// Every capture folder in [`StationPaths::golden_inbox`].
    Folders,
}

impl GoldenSource {
    fn new(rig: Rig, parts: usize) -> Self {
        match rig {
            Rig::Virtual => Self::Virtual(parts),
            Rig::Folder | Rig::Command => Self::Folders,
        }
    }
}

/// The capture folders (a `capture.csv` or an `.lp` inside) directly in
/// `inbox`, by name; an empty or missing inbox is an error that says where
/// to put them.
pub fn golden_capture_folders(inbox: &Path) -> Result<Vec<(String, PathBuf)>, String> {
    let rd = std::fs::read_dir(inbox).map_err(|e| {
        format!(
            "no capture folders of good parts in {} ({e}): put one folder per good part there",
            inbox.display()
        )
    })?;
    let mut found: Vec<(String, PathBuf)> = rd
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        // `.partial-*`: a good part still being captured, or one whose
        // capture failed (kept for a look, never built from).
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| !n.to_string_lossy().starts_with('.'))
        })
        .filter(|p| {
            p.join("capture.csv").is_file()
                || std::fs::read_dir(p).is_ok_and(|rd| {
                    rd.filter_map(|e| e.ok())
                        .any(|e| e.path().extension().is_some_and(|x| x == "lp"))
                })
        })
        .filter_map(|p| Some((p.file_name()?.to_string_lossy().into_owned(), p)))
        .collect();
    found.sort();
    if found.is_empty() {
        return Err(format!(
            "no capture folders of good parts in {}: put one folder per good part there",
            inbox.display()
        ));
    }
    Ok(found)
}

/// Capture the good part now on the hardware rig into the golden inbox as
/// the next free `GOOD-NNN`: into `.partial-GOOD-NNN` first, renamed when
/// complete, so that **B** never builds from a half-captured part. Cancel
/// removes the partial folder; a rig failure keeps it (hidden from **B**)
/// and names it.
fn capture_golden_part(
    paths: &StationPaths,
    profile: &str,
    cancel: &Arc<AtomicBool>,
    tx: &Sender<JobMsg>,
) -> Result<String, String> {
    use crate::rig::scan::{CommandScan, ScanError, ScanEvent};
    let profile = Profile::resolve(profile).map_err(|e| format!("profile {profile}: {e}"))?;
    let inbox = &paths.golden_inbox;
    std::fs::create_dir_all(inbox)
        .map_err(|e| format!("cannot create {}: {e}", inbox.display()))?;
    let Some(name) = (1..100_000)
        .map(|k| format!("GOOD-{k:03}"))
        .find(|n| !inbox.join(n).exists() && !inbox.join(format!(".partial-{n}")).exists())
    else {
        return Err(format!("no free part name left in {}", inbox.display()));
    };
    let partial = inbox.join(format!(".partial-{name}"));
    let label = format!("capturing good part {name} on the hardware rig");
    let scan = CommandScan {
        profile: &profile,
        part_id: &name,
        capture_dir: &partial,
        resume: false,
    };
    let mut progress = |e: &ScanEvent| {
        let (done, total) = match e {
            ScanEvent::Opened { done, total, .. } | ScanEvent::Captured { done, total, .. } => {
                (*done, *total)
            }
            ScanEvent::Notice(_) => return,
        };
        let _ = tx.send(JobMsg::GoldenProgress(GoldenJob {
            label: label.clone(),
            done,
            total,
        }));
    };
    match scan.capture(&mut progress, cancel) {
        Ok(_) => {}
        Err(ScanError::Cancelled { .. }) => {
            let _ = std::fs::remove_dir_all(&partial);
            return Err(format!(
                "capture of good part {name} cancelled; nothing was added to the inbox"
            ));
        }
        Err(e) => {
            return Err(format!(
                "good part {name} not captured: {e} (what was captured is in {})",
                partial.display()
            ));
        }
    }
    let dest = inbox.join(&name);
    std::fs::rename(&partial, &dest).map_err(|e| {
        format!(
            "good part {name} captured in {} but not moved to {}: {e}",
            partial.display(),
            dest.display()
        )
    })?;
    let n = golden_capture_folders(inbox).map_or(0, |f| f.len());
    Ok(format!(
        "good part {name} captured ({n} in {}): swap in the next good part and press C, or B to build the model from them",
        inbox.display()
    ))
}

/// Scan good parts (on the virtual rig, or from the golden inbox's capture
/// folders) and build a new golden model from them (replacing the
/// station's model for the profile only once the new one is complete).
fn build_new_golden(
    paths: &StationPaths,
    profile: &str,
    golden_dir: &Path,
    source: GoldenSource,
    cancel: &Arc<AtomicBool>,
    tx: &Sender<JobMsg>,
) -> Result<String, String> {
    let profile = Profile::resolve(profile).map_err(|e| format!("profile {profile}: {e}"))?;
    let dir = paths.work_dir.join("golden-scans").join(stamp());
    let mut parts = Vec::new();
    let cleanup = |parts: &[PathBuf]| {
        for p in parts {
            let _ = std::fs::remove_file(p);
        }
        let _ = std::fs::remove_dir(&dir);
    };
    let folders = match source {
        GoldenSource::Virtual(_) => Vec::new(),
        GoldenSource::Folders => golden_capture_folders(&paths.golden_inbox)?,
    };
    let count = match source {
        GoldenSource::Virtual(n) => n,
        GoldenSource::Folders => folders.len(),
    };
    for k in 1..=count {
        let part = match folders.get(k - 1) {
            Some((name, _)) => crate::report::sanitize_component(name),
            None => format!("GOOD-REF-{k}"),
        };
        let _ = tx.send(JobMsg::GoldenProgress(GoldenJob {
            label: format!("scanning good part {k} of {count}"),
            done: 0,
            total: profile.situation_count(),
        }));
        let path = dir.join(format!("{part}.abtf"));
        let scanned = match folders.get(k - 1) {
            // Laid across the placement tolerance, as a golden model
            // should be built (docs/golden-format.md).
            None => {
                let rotation =
                    rotation_across_tolerance(profile.sim.placement_rotation_deg, k, count);
                scan_virtual(
                    &profile,
                    &part,
                    k as u64,
                    Some(rotation),
                    vec![],
                    &path,
                    cancel,
                    tx,
                )
            }
            Some((name, folder)) => match FolderRig::open(folder, Some(&profile)) {
                Ok(rig) => scan_from(&rig, &profile, name, &path, cancel, tx),
                Err(e) => Err(ScanEnd::Failed(format!(
                    "good part {name} in {}: {e}",
                    folder.display()
                ))),
            },
        };
        match scanned {
            Ok(()) => parts.push(path),
            Err(ScanEnd::Cancelled) => {
                cleanup(&parts);
                return Err("golden build cancelled; the model is unchanged".into());
            }
            Err(ScanEnd::Failed(m)) => {
                cleanup(&parts);
                return Err(m);
            }
        }
    }
    let mut opts = GoldenOptions::from_profile(&profile);
    opts.replace = true;
    opts.audit = crate::golden::AuditNote {
        reason: format!("built at the station from {} good parts", parts.len()),
        by: "station".into(),
        ..Default::default()
    };
    opts.cancel = Some(cancel.clone());
    let progress = golden_progress(tx, "building");
    let r = build_golden_with_progress(&parts, golden_dir, &opts, &progress);
    match r {
        Ok(r) => Ok(format!(
            "golden model built: {} parts in {:.1} s ({})",
            r.part_count,
            r.seconds,
            golden_dir.display()
        )),
        Err(e) => {
            cleanup(&parts);
            Err(format!("golden model not built: {e}"))
        }
    }
}

fn extend(
    profile: &str,
    golden_dir: &Path,
    scans: &[PathBuf],
    note: crate::golden::AuditNote,
    cancel: &Arc<AtomicBool>,
    tx: &Sender<JobMsg>,
) -> Result<String, String> {
    let profile = Profile::resolve(profile).map_err(|e| format!("profile {profile}: {e}"))?;
    let mut opts = GoldenOptions::from_profile(&profile);
    opts.cancel = Some(cancel.clone());
    opts.audit = note;
    let progress = golden_progress(tx, "extending");
    extend_golden_with_progress(golden_dir, scans, &opts, &progress)
        .map(|r| {
            let v = crate::golden::audit::version_of(&r.path).unwrap_or_default();
            format!(
                "golden model extended: {} parts now ({} added), version {}; logged in {}",
                r.part_count,
                r.added.len(),
                crate::golden::audit::short_version(&v),
                r.path.join(crate::golden::AUDIT_FILE).display()
            )
        })
        .map_err(|e| format!("golden model not extended: {e}"))
}

/// What the golden screen shows about the model at `dir`.
pub fn golden_summary(dir: &Path) -> Result<GoldenSummary, String> {
    if !dir.exists() {
        return Err(format!("no golden model yet at {}", dir.display()));
    }
    let m = GoldenModel::open(dir).map_err(|e| e.to_string())?;
    let audit = m.audit().map_err(|e| e.to_string())?;
    // The verdict each part had when it was added: its last build or
    // extend row (a part id can come back after a removal).
    let part_verdicts = m
        .parts()
        .iter()
        .map(|p| {
            audit
                .iter()
                .rev()
                .find(|a| {
                    a.part_id == p.part_id
                        && matches!(
                            a.action,
                            crate::golden::AuditAction::Build | crate::golden::AuditAction::Extend
                        )
                })
                .map(|a| a.verdict.clone())
                .unwrap_or_default()
        })
        .collect();
    let audit_tail = audit
        .iter()
        .rev()
        .take(5)
        .rev()
        .map(|a| {
            [
                a.time_utc.clone(),
                a.action.name().to_string(),
                a.part_id.clone(),
                a.verdict.clone(),
                a.reason.clone(),
            ]
        })
        .collect();
    Ok(GoldenSummary {
        parts: m.count(),
        updated_utc: m.updated_utc().to_string(),
        created_utc: m.created_utc().to_string(),
        part_ids: m.parts().iter().map(|p| p.part_id.clone()).collect(),
        version: m.version().to_string(),
        part_verdicts,
        audit_tail,
    })
}

/// The top camera on defect box (x, y, w, h) of a `fw` × `fh` frame: the
/// box with a margin of half its size (at least 8 px each side), square,
/// kept inside the frame (the framing of `Comparison::defect_crop`).
pub fn zoom_region(x: u32, y: u32, w: u32, h: u32, fw: u32, fh: u32) -> crate::render::Camera {
    let big = w.max(h) as f32;
    let side = (2.0 * big).max(big + 16.0).min(fw.min(fh).max(1) as f32);
    let (cx, cy) = (x as f32 + w as f32 * 0.5, y as f32 + h as f32 * 0.5);
    let x0 = (cx - side * 0.5).clamp(0.0, (fw as f32 - side).max(0.0));
    let y0 = (cy - side * 0.5).clamp(0.0, (fh as f32 - side).max(0.0));
    let (fw, fh) = (fw.max(1) as f32, fh.max(1) as f32);
    crate::render::Camera::TopRegion {
        u0: x0 / fw,
        v0: y0 / fh,
        u1: ((x0 + side) / fw).min(1.0),
        v1: ((y0 + side) / fh).min(1.0),
    }
}

/// The render thread: owns the renderer and the open comparison; always
/// renders the newest request, dropping any that piled up behind it.
fn render_worker(rx: Receiver<RenderRequest>, tx: Sender<JobMsg>) {
    use crate::render::scene::LightSet;
    use crate::render::views::{Comparison, ViewOptions};
    // The CPU reference renderer: thumbnails are tiny, and a GPU adapter's
    // start-up (and its stderr notices) would only get in the way here.
    let mut renderer = crate::render::Renderer::cpu();
    let mut open: Option<(PathBuf, Comparison)> = None;
    while let Ok(mut req) = rx.recv() {
        while let Ok(newer) = rx.try_recv() {
            req = newer;
        }
        let render = || -> Result<Views, String> {
            if open
                .as_ref()
                .map(|(d, _)| d != &req.compare_dir)
                .unwrap_or(true)
            {
                let c = Comparison::open(&req.compare_dir).map_err(|e| e.to_string())?;
                open = Some((req.compare_dir.clone(), c));
            }
            let Some((_, cmp)) = open.as_mut() else {
                return Err("no comparison open".into());
            };
            let lights = LightSet::directional(req.theta_deg, req.phi_deg);
            // Rendered at SUPERSAMPLE × the cell size and box-averaged down:
            // a 1-2 px scratch then still darkens or brightens its cells
            // instead of falling between the samples.
            let (tw, th) = (req.width_px.max(1), req.height_px.max(1));
            let ss = SUPERSAMPLE.min(512 / tw.max(th)).max(1);
            // Exposure: automatic at this light (`Comparison::exposure_at`),
            // shared by golden and sample.
            let mut vo = ViewOptions::top(tw * ss, th * ss);
            if let Some(id) = req.zoom_defect {
                let (w, h) = cmp.size();
                if let Some(d) = cmp.defects().iter().find(|d| d.id == id) {
                    vo.camera = zoom_region(d.x, d.y, d.width, d.height, w, h);
                }
            }
            let g = cmp
                .golden(&mut renderer, &lights, &vo)
                .map_err(|e| e.to_string())?;
            let s = cmp
                .sample(&mut renderer, &lights, &vo)
                .map_err(|e| e.to_string())?;
            // The legend strip below the heatmap is unreadable at this size.
            let dv = cmp
                .difference_view(&mut renderer, &lights, &vo, None)
                .map_err(|e| e.to_string())?;
            let keep = dv.image.height().saturating_sub(dv.legend_rows).max(1);
            let mut d =
                image::imageops::crop_imm(&dv.image, 0, 0, dv.image.width(), keep).to_image();
            // The whole part: every defect's box on the difference view
            // (two view pixels wide, so it survives the box filter).
            if req.zoom_defect.is_none() {
                let (gw, gh) = cmp.size();
                let (sx, sy) = (
                    d.width() as f32 / gw.max(1) as f32,
                    d.height() as f32 / gh.max(1) as f32,
                );
                let line = (2 * ss).max(1);
                for b in cmp.defects() {
                    let x0 = ((b.x as f32 - 1.0) * sx).max(0.0) as u32;
                    let y0 = ((b.y as f32 - 1.0) * sy).max(0.0) as u32;
                    let x1 = (((b.x + b.width) as f32 + 1.0) * sx) as u32;
                    let y1 = (((b.y + b.height) as f32 + 1.0) * sy) as u32;
                    let (x1, y1) = (x1.min(d.width() - 1), y1.min(d.height() - 1));
                    for y in y0..=y1 {
                        for x in x0..=x1 {
                            let edge =
                                x < x0 + line || x + line > x1 || y < y0 + line || y + line > y1;
                            if edge {
                                d.put_pixel(x, y, image::Rgba([0, 229, 255, 255]));
                            }
                        }
                    }
                    // Its number above the box (below it at the top edge).
                    let th_px = 6 * i64::from(ss);
                    let ty = if i64::from(y0) >= th_px {
                        i64::from(y0) - th_px
                    } else {
                        i64::from(y1) + i64::from(ss)
                    };
                    crate::render::views::draw_text(
                        &mut d,
                        &b.id.to_string(),
                        i64::from(x0),
                        ty,
                        ss,
                        image::Rgba([0, 229, 255, 255]),
                    );
                }
            }
            Ok(Views {
                seq: req.seq,
                golden: thumb_of_rgba(&box_down(&g, tw, th)),
                sample: thumb_of_rgba(&box_down(&s, tw, th)),
                difference: thumb_of_rgba(&box_down(&d, tw, th)),
            })
        };
        let result =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(render)).unwrap_or_else(|p| {
                // The comparison may be half updated: reopen it next time.
                Err(format!("internal error: {}", panic_text(&p)))
            });
        if result.is_err() {
            open = None;
        }
        let msg = match result {
            Ok(v) => JobMsg::Views(Box::new(v)),
            Err(message) => JobMsg::ViewsFailed {
                seq: req.seq,
                message,
            },
        };
        if tx.send(msg).is_err() {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_thumbnail_keeps_aspect_and_brightest_is_white() {
        let mut img = ImageF32::new(40, 20, 1);
        let i = img.index(39, 19);
        img.data[i] = 2.0;
        let t = thumb_of_frame(&img, 16);
        assert_eq!((t.width, t.height), (16, 8));
        assert_eq!(t.at(15, 7), [255; 3], "brightest block");
        assert_eq!(t.at(0, 0), [0; 3]);
    }

    #[test]
    fn zoom_region_is_square_and_inside_the_frame() {
        let crate::render::Camera::TopRegion { u0, v0, u1, v1 } =
            zoom_region(120, 2, 10, 4, 128, 128)
        else {
            panic!("expected a region");
        };
        assert!(
            u0 >= 0.0 && v0 >= 0.0 && u1 <= 1.0 && v1 <= 1.0,
            "{u0} {v0} {u1} {v1}"
        );
        assert!(((u1 - u0) - (v1 - v0)).abs() < 1e-6, "square");
        assert!((u1 - u0) * 128.0 >= 26.0 - 1e-3, "box + 16 px margin");
        assert!(
            u0 * 128.0 <= 120.0 && u1 * 128.0 >= 128.0 - 1e-3,
            "covers the box"
        );
    }

    #[test]
    fn box_down_averages_blocks() {
        let img = RgbaImage::from_fn(4, 2, |x, _| {
            if x % 2 == 0 {
                image::Rgba([0, 0, 0, 255])
            } else {
                image::Rgba([200, 100, 50, 255])
            }
        });
        let d = box_down(&img, 2, 1);
        assert_eq!(d.dimensions(), (2, 1));
        assert_eq!(
            d.get_pixel(0, 0).0,
            [100, 50, 25, 255],
            "mean of a 2×2 block"
        );
        assert_eq!(box_down(&img, 8, 8).dimensions(), (4, 2), "never upsamples");
    }

    #[test]
    fn seeds_are_stable_and_differ() {
        assert_eq!(seed_of("A-1"), seed_of("A-1"));
        assert_ne!(seed_of("A-1"), seed_of("A-2"));
    }
}
