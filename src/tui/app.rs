//! The station's state and its update rule: `update(&mut App, Event) ->
//! Vec<Command>`, a pure function (no I/O, no clock), so every key and every
//! job message can be unit-tested without a terminal or a rig. The event
//! loop ([`super::run_loop`]) feeds it key presses and job messages and
//! hands the commands it returns to the job runner ([`super::jobs`]).

use crate::history::{HistoryFilter, HistoryRecord};
use crate::rig::sim::DefectKind;
use crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use std::path::{Path, PathBuf};

/// Profiles the station offers (shipped profiles; F2 cycles).
pub const PROFILES: [&str; 3] = ["default", "quick", "line-512"];

/// How many good parts the golden screen scans to build a new model.
/// Six: the golden parts' placements must cover the profile's placement
/// tolerance, or a part turned beyond their range is judged on interpolated
/// azimuths (`inspect::planes`); on the default profile three left a good
/// part failing where six passed it.
pub const GOLDEN_BUILD_PARTS: usize = 6;

/// Longest part id accepted from the keyboard (barcodes included).
pub const MAX_PART_ID: usize = 48;

/// Where the station keeps its files.
#[derive(Debug, Clone, PartialEq)]
pub struct StationPaths {
    /// Reports go here (`<root>/<UTC>_<part>/`), and the history database.
    pub reports_root: PathBuf,
    /// Scans, compare folders and golden models: `<root>/station`.
    pub work_dir: PathBuf,
    /// `<root>/history.sqlite`.
    pub db: PathBuf,
    /// Capture folders from an outside rig, one per part id:
    /// `<root>/station/inbox/<part id>/` (DESIGN.md "Capture folder").
    pub inbox: PathBuf,
    /// Capture folders of good parts for a new golden model (golden screen
    /// **B** with capture folders): `<root>/station/golden-inbox/<part>/`.
    pub golden_inbox: PathBuf,
    /// The station's own profiles (`*.toml`), offered after the shipped
    /// ones: `<root>/station/profiles/`.
    pub profiles_dir: PathBuf,
}

impl StationPaths {
    pub fn new(reports_root: PathBuf) -> Self {
        Self {
            work_dir: reports_root.join("station"),
            db: reports_root.join(crate::history::DB_FILE),
            inbox: reports_root.join("station").join("inbox"),
            golden_inbox: reports_root.join("station").join("golden-inbox"),
            profiles_dir: reports_root.join("station").join("profiles"),
            reports_root,
        }
    }

    /// The capture folder of `part_id` in the inbox.
    pub fn capture_dir(&self, part_id: &str) -> PathBuf {
        self.inbox.join(crate::report::sanitize_component(part_id))
    }

    /// The golden model of `profile` at this station.
    pub fn golden_dir(&self, profile: &str) -> PathBuf {
        self.work_dir.join(format!(
            "golden-{}",
            crate::report::sanitize_component(profile)
        ))
    }
}

/// Where a part's images come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rig {
    /// The virtual rig (`rig::sim`), seeded from the part id.
    Virtual,
    /// A capture folder per part in [`StationPaths::inbox`], written by the
    /// line's own capture software.
    Folder,
    /// The hardware rig of the profile's `[rig.command]` (docs/rigs.md):
    /// each part is captured into `station/captures/<part>_<UTC>/`, then
    /// built and compared.
    Command,
}

impl Rig {
    pub fn name(self) -> &'static str {
        match self {
            Rig::Virtual => "virtual",
            Rig::Folder => "capture folder",
            Rig::Command => "hardware (commands)",
        }
    }
}

/// A tiny RGB image for the terminal (drawn with half blocks).
#[derive(Debug, Clone, PartialEq)]
pub struct Thumb {
    pub width: u32,
    pub height: u32,
    /// Row-major, `width * height` pixels.
    pub rgb: Vec<[u8; 3]>,
}

impl Thumb {
    /// The pixel at (x, y), black outside.
    pub fn at(&self, x: u32, y: u32) -> [u8; 3] {
        if x >= self.width || y >= self.height {
            return [0; 3];
        }
        self.rgb
            .get(y as usize * self.width as usize + x as usize)
            .copied()
            .unwrap_or([0; 3])
    }
}

/// One defect as the station shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectRow {
    pub id: u32,
    pub class: String,
    pub area_mm2: f64,
    pub peak_score: f32,
    /// The revealing light (where the defect stands out most).
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Mean |z| per (θ index, φ index) of [`Outcome::thetas`] × [`Outcome::phis`].
    pub response: Vec<Vec<f32>>,
    /// Bounding box (x, y, width, height), golden ABTF pixels.
    pub bbox: (u32, u32, u32, u32),
    /// Centroid, golden ABTF pixels.
    pub centroid: (f64, f64),
}

/// A finished inspection.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    pub part_id: String,
    pub pass: bool,
    pub defects: Vec<DefectRow>,
    pub compare_dir: PathBuf,
    pub scan_path: PathBuf,
    /// Row in the history; `None` when it could not be recorded.
    pub history_id: Option<i64>,
    /// The lighting grid's θ and φ values, ascending.
    pub thetas: Vec<f64>,
    pub phis: Vec<f64>,
    pub seconds: f64,
    /// Compare's notes (things that did not stop it, e.g. a sample turned
    /// beyond the golden parts' range).
    pub warnings: Vec<String>,
    /// The golden model's version the verdict was made against
    /// (`summary.json` → `golden.version`; empty when unknown).
    pub golden_version: String,
    /// Pixel pitch, for positions in mm (0 when unknown).
    pub mm_per_px: f64,
    /// The part's size in golden ABTF pixels (0 when unknown).
    pub size_px: (u32, u32),
    /// The score threshold a defect's peak is judged by (0 when unknown).
    pub threshold: f64,
    /// Reopened from the history (Enter on a row), not inspected now.
    pub reopened: bool,
}

/// What a running inspection is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Scanning,
    Comparing,
    Cancelling,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ScanState {
    pub part_id: String,
    pub stage: Stage,
    pub done: usize,
    pub total: usize,
    pub elapsed_s: f64,
    /// The latest captured frame.
    pub thumb: Option<Thumb>,
}

impl ScanState {
    /// Frames per second so far.
    pub fn rate(&self) -> Option<f64> {
        (self.elapsed_s > 0.0 && self.done > 0).then(|| self.done as f64 / self.elapsed_s)
    }

    /// Seconds left at the current rate.
    pub fn eta_s(&self) -> Option<f64> {
        self.rate()
            .map(|r| self.total.saturating_sub(self.done) as f64 / r)
    }
}

/// The golden / sample / difference views at one light.
#[derive(Debug, Clone, PartialEq)]
pub struct Views {
    pub seq: u64,
    pub golden: Thumb,
    pub sample: Thumb,
    pub difference: Thumb,
}

#[derive(Debug, Clone, PartialEq)]
pub enum ReportState {
    Writing,
    Done(PathBuf),
    Failed(String),
}

#[derive(Debug, Clone, PartialEq)]
pub struct ResultState {
    pub outcome: Outcome,
    /// Index into `outcome.defects`.
    pub selected: usize,
    /// The light the views show: indices into `outcome.thetas` / `phis`.
    pub light: (usize, usize),
    pub views: Option<Views>,
    /// Sequence number of the latest render request.
    pub view_seq: u64,
    pub view_error: Option<String>,
    pub report: Option<ReportState>,
    /// Part added to the golden model (F7) already.
    pub added_to_golden: bool,
    /// F7 on a part that did not pass against the current model: the
    /// typed confirmation (a reason) it needs first.
    pub confirm: Option<ConfirmAdd>,
    /// Views show the whole part instead of the selected defect (Tab).
    pub whole_part: bool,
}

/// The confirmation F7 asks for before a part that did not pass against the
/// current golden model (failed, invalid, or judged against an earlier
/// version) is added: the engineer types why, Enter adds, Esc cancels.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ConfirmAdd {
    /// What the part's verdict was, in words (shown, and logged).
    pub verdict: String,
    /// The reason typed so far.
    pub reason: String,
}

/// Shortest reason F7's confirmation accepts (characters, trimmed).
pub const MIN_REASON: usize = 4;

#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    Idle,
    Scanning(ScanState),
    Result(Box<ResultState>),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Screen {
    Station,
    Golden,
    History,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunSummary {
    pub count: usize,
    pub passed: usize,
    pub failed: usize,
}

/// What the golden screen knows about the model.
#[derive(Debug, Clone, PartialEq)]
pub struct GoldenSummary {
    pub parts: usize,
    pub updated_utc: String,
    pub created_utc: String,
    pub part_ids: Vec<String>,
    /// The model's version (content hash, `golden::audit`).
    pub version: String,
    /// Per part of `part_ids`, the verdict the audit log recorded when it
    /// was added (`pass`, `fail`, `unknown`, `-` for a build, empty when
    /// the log does not say).
    pub part_verdicts: Vec<String>,
    /// The audit log's last rows, newest last: (time, action, part, verdict, reason).
    pub audit_tail: Vec<[String; 5]>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct GoldenJob {
    pub label: String,
    pub done: usize,
    pub total: usize,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct GoldenState {
    /// `None` until loaded or when there is no model.
    pub summary: Option<GoldenSummary>,
    /// Why there is no summary (no model, unreadable model).
    pub missing: Option<String>,
    pub job: Option<GoldenJob>,
}

#[derive(Debug, Clone, PartialEq, Default)]
pub struct HistoryView {
    pub filter: String,
    pub rows: Vec<HistoryRecord>,
    /// Each golden model folder's version now (rows judged against another
    /// version are marked).
    pub current_versions: std::collections::HashMap<String, String>,
    pub selected: usize,
    pub error: Option<String>,
    pub loading: bool,
}

impl HistoryView {
    /// The rows passing the filter, newest first.
    pub fn visible(&self) -> Vec<&HistoryRecord> {
        let f = HistoryFilter {
            text: self.filter.clone(),
            limit: 0,
        };
        self.rows.iter().filter(|r| f.matches(r)).collect()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info,
    Warn,
    Error,
}

/// A profile the station offers.
#[derive(Debug, Clone, PartialEq)]
pub struct StationProfile {
    /// Shown in the settings line; names the golden model folder.
    pub name: String,
    /// A shipped profile's name, or the path of a profile file.
    pub spec: String,
}

impl StationProfile {
    /// The shipped profiles, in F2 order.
    pub fn builtin() -> Vec<Self> {
        PROFILES
            .iter()
            .map(|p| Self {
                name: p.to_string(),
                spec: p.to_string(),
            })
            .collect()
    }

    /// The shipped profiles, then every `*.toml` in `dir` by file name (a
    /// file named like a shipped profile is offered as `<name> (file)` so
    /// the two golden models stay apart). A missing folder adds nothing.
    pub fn discover(dir: &Path) -> Vec<Self> {
        let mut out = Self::builtin();
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map(|rd| {
                rd.filter_map(|e| e.ok())
                    .map(|e| e.path())
                    .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "toml"))
                    .collect()
            })
            .unwrap_or_default();
        files.sort();
        for f in files {
            let Some(stem) = f.file_stem().map(|s| s.to_string_lossy().into_owned()) else {
                continue;
            };
            let name = if PROFILES.contains(&stem.as_str()) {
                format!("{stem} (file)")
            } else {
                stem
            };
            out.push(Self {
                name,
                spec: f.display().to_string(),
            });
        }
        out
    }
}

/// The whole station.
#[derive(Debug, Clone, PartialEq)]
pub struct App {
    pub paths: StationPaths,
    pub screen: Screen,
    /// Index into [`App::profiles`].
    pub profile: usize,
    /// The profiles F2 cycles through: the shipped ones ([`PROFILES`]),
    /// then the quality engineer's `*.toml` files in
    /// [`StationPaths::profiles_dir`] (a hardware rig's `[rig.command]`
    /// lives in such a profile).
    pub profiles: Vec<StationProfile>,
    /// Defect the virtual rig puts on the next part (F3 cycles).
    pub defect: Option<DefectKind>,
    /// Where parts are scanned from (F8 toggles).
    pub rig: Rig,
    pub part_input: String,
    /// Part ids entered (Enter) while a part was being inspected, in order:
    /// each is inspected when the one before it ends (a barcode scanner
    /// types ids and Enter as fast as parts arrive).
    pub queue: std::collections::VecDeque<String>,
    pub phase: Phase,
    pub run: RunSummary,
    pub golden: GoldenState,
    pub history: HistoryView,
    pub status: Option<(Level, String)>,
    /// Parts that passed in this run (candidates to extend the golden
    /// model), each with the golden version it passed against: only those
    /// that passed against the current version are added without asking.
    pub passed_scans: Vec<(PathBuf, String)>,
    /// F2's list of profiles, open: the highlighted entry.
    pub profile_pick: Option<usize>,
    /// Terminal size, cols × rows.
    pub size: (u16, u16),
    /// Image pixels per view pixel of [`view_px`]: 1 for half blocks; a
    /// terminal with a graphics protocol shows a cell's width in font
    /// pixels, so the views are rendered that much finer.
    pub view_scale: u32,
    pub quit: bool,
}

/// Input to [`update`].
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    Key(KeyEvent),
    Resize(u16, u16),
    Job(JobMsg),
}

/// Messages from background jobs.
#[derive(Debug, Clone, PartialEq)]
pub enum JobMsg {
    ScanProgress {
        done: usize,
        total: usize,
        elapsed_s: f64,
    },
    Capture(Thumb),
    Comparing,
    InspectionDone(Box<Outcome>),
    InspectionFailed(String),
    InspectionCancelled,
    /// Something worth telling that did not stop the job (history not recorded).
    Note(Level, String),
    Views(Box<Views>),
    ViewsFailed {
        seq: u64,
        message: String,
    },
    ReportDone {
        path: PathBuf,
        note: Option<String>,
    },
    ReportFailed(String),
    GoldenProgress(GoldenJob),
    GoldenDone(String),
    GoldenFailed(String),
    GoldenInfo(Result<GoldenSummary, String>),
    HistoryRows(Result<Vec<HistoryRecord>, String>),
    /// Each golden folder's version now (for marking history rows).
    HistoryVersions(std::collections::HashMap<String, String>),
    /// A result reopened from the history (Enter on a row).
    Reopened(Box<Outcome>),
}

/// A scan + compare to start.
#[derive(Debug, Clone, PartialEq)]
pub struct InspectRequest {
    pub part_id: String,
    pub profile: String,
    pub golden_dir: PathBuf,
    pub rig: Rig,
    /// Virtual rig only.
    pub defect: Option<DefectKind>,
}

/// Views to render (the latest request wins).
#[derive(Debug, Clone, PartialEq)]
pub struct RenderRequest {
    pub seq: u64,
    pub compare_dir: PathBuf,
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub width_px: u32,
    pub height_px: u32,
    /// Zoom on this defect (its box with a margin) instead of the whole part.
    pub zoom_defect: Option<u32>,
}

/// What [`update`] asks the job runner to do.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    Inspect(InspectRequest),
    /// Cancel the running inspection or golden job.
    Cancel,
    Render(RenderRequest),
    ExportReport {
        compare_dir: PathBuf,
        history_id: Option<i64>,
    },
    BuildGolden {
        profile: String,
        golden_dir: PathBuf,
        /// Good parts to scan on the virtual rig.
        parts: usize,
        /// Where the good parts come from: scanned on the virtual rig, or
        /// the capture folders in [`StationPaths::golden_inbox`].
        rig: Rig,
    },
    ExtendGolden {
        profile: String,
        golden_dir: PathBuf,
        scans: Vec<PathBuf>,
        /// Per scan, its verdict against the model (for the audit log).
        verdicts: Vec<String>,
        /// Why (the typed confirmation's reason; empty for passed parts).
        reason: String,
    },
    /// Reopen a recorded result (its compare folder) on the station screen.
    OpenResult {
        compare_dir: PathBuf,
        part_id: String,
        history_id: i64,
    },
    /// Capture the good part now on the hardware rig into
    /// [`StationPaths::golden_inbox`] (the next free `GOOD-NNN`), so that a
    /// golden model can be built from parts swapped in one after another.
    CaptureGoldenPart {
        profile: String,
    },
    LoadGolden(PathBuf),
    LoadHistory,
    Quit,
}

/// Size in pixels of each of the three views for a terminal of `size`
/// (the layout of [`super::ui`]: three side by side across the width under
/// the verdict, the defect list below; half blocks make a cell two pixels
/// tall, so square pixels need width = 2 × rows). The help bar takes a
/// second row below 116 columns.
pub fn view_px(size: (u16, u16)) -> (u32, u32) {
    let (cols, rows) = size;
    let chrome = super::ui::CHROME_ROWS + u16::from(cols < 116);
    let side = u32::from(super::ui::view_side(cols, rows.saturating_sub(chrome)));
    (side, side)
}

impl App {
    pub fn new(paths: StationPaths) -> Self {
        Self {
            paths,
            screen: Screen::Station,
            profile: 0,
            profiles: StationProfile::builtin(),
            defect: None,
            rig: Rig::Virtual,
            part_input: String::new(),
            queue: std::collections::VecDeque::new(),
            phase: Phase::Idle,
            run: RunSummary::default(),
            golden: GoldenState::default(),
            history: HistoryView::default(),
            status: None,
            passed_scans: Vec::new(),
            profile_pick: None,
            size: (80, 24),
            view_scale: 1,
            quit: false,
        }
    }

    /// The selected profile's name (shown, and naming its golden model).
    pub fn profile_name(&self) -> &str {
        match self.profiles.get(self.profile) {
            Some(p) => &p.name,
            None => PROFILES[0],
        }
    }

    /// What [`crate::profile::Profile::resolve`] takes for the selected
    /// profile: a shipped name or the file's path.
    pub fn profile_spec(&self) -> String {
        match self.profiles.get(self.profile) {
            Some(p) => p.spec.clone(),
            None => PROFILES[0].to_string(),
        }
    }

    pub fn golden_dir(&self) -> PathBuf {
        self.paths.golden_dir(self.profile_name())
    }

    /// A scan, compare or golden job is running.
    pub fn busy(&self) -> bool {
        matches!(self.phase, Phase::Scanning(_)) || self.golden.job.is_some()
    }

    /// Commands to issue at start-up.
    pub fn start(&self) -> Vec<Command> {
        vec![Command::LoadGolden(self.golden_dir())]
    }

    fn set_status(&mut self, level: Level, msg: impl Into<String>) {
        self.status = Some((level, msg.into()));
    }

    fn render_request(&mut self) -> Option<Command> {
        let (w, h) = view_px(self.size);
        let k = self.view_scale.clamp(1, 16);
        let (w, h) = (w * k, h * k);
        let Phase::Result(r) = &mut self.phase else {
            return None;
        };
        let theta = *r.outcome.thetas.get(r.light.0)?;
        let phi = *r.outcome.phis.get(r.light.1)?;
        r.view_seq += 1;
        let zoom_defect = if r.whole_part {
            None
        } else {
            r.outcome.defects.get(r.selected).map(|d| d.id)
        };
        Some(Command::Render(RenderRequest {
            seq: r.view_seq,
            compare_dir: r.outcome.compare_dir.clone(),
            theta_deg: theta,
            phi_deg: phi,
            width_px: w,
            height_px: h,
            zoom_defect,
        }))
    }
}

/// Index of the value in `grid` nearest to `v` (0 for an empty grid).
pub fn nearest(grid: &[f64], v: f64) -> usize {
    grid.iter()
        .enumerate()
        .min_by(|a, b| (a.1 - v).abs().total_cmp(&(b.1 - v).abs()))
        .map(|(i, _)| i)
        .unwrap_or(0)
}

/// The light that shows defect `index` best (its revealing situation), or
/// the zenith-most, first-azimuth light when there is no defect.
fn light_for(outcome: &Outcome, index: usize) -> (usize, usize) {
    match outcome.defects.get(index) {
        Some(d) => (
            nearest(&outcome.thetas, d.theta_deg),
            nearest(&outcome.phis, d.phi_deg),
        ),
        None => (outcome.thetas.len() / 2, 0),
    }
}

/// Apply `event` to `app`; returns what to do about it.
pub fn update(app: &mut App, event: Event) -> Vec<Command> {
    match event {
        Event::Key(k) => on_key(app, k),
        Event::Resize(w, h) => {
            let before = view_px(app.size);
            app.size = (w, h);
            if view_px(app.size) != before {
                app.render_request().into_iter().collect()
            } else {
                vec![]
            }
        }
        Event::Job(m) => on_job(app, m),
    }
}

fn on_key(app: &mut App, k: KeyEvent) -> Vec<Command> {
    if k.kind == KeyEventKind::Release {
        return vec![];
    }
    let ctrl = k.modifiers.contains(KeyModifiers::CONTROL);
    if ctrl && matches!(k.code, KeyCode::Char('c') | KeyCode::Char('q')) {
        app.quit = true;
        return vec![Command::Quit];
    }
    // A dialog takes every key until it is closed.
    if let Some(cmds) = confirm_key(app, k) {
        return cmds;
    }
    if app.profile_pick.is_some() {
        return pick_key(app, k);
    }
    match k.code {
        KeyCode::F(4) => {
            app.screen = if app.screen == Screen::Golden {
                Screen::Station
            } else {
                Screen::Golden
            };
            return vec![Command::LoadGolden(app.golden_dir())];
        }
        KeyCode::F(5) => {
            if app.screen == Screen::History {
                app.screen = Screen::Station;
                return vec![];
            }
            app.screen = Screen::History;
            app.history.loading = true;
            return vec![Command::LoadHistory];
        }
        _ => {}
    }
    match app.screen {
        Screen::Station => station_key(app, k, ctrl),
        Screen::Golden => golden_key(app, k),
        Screen::History => history_key(app, k),
    }
}

/// The next queued part id, started (the status keeps what the last part
/// said, with the id now running).
fn next_queued(app: &mut App) -> Vec<Command> {
    let Some(part) = app.queue.pop_front() else {
        return vec![];
    };
    let said = app.status.clone();
    let cmds = start_inspection(app, part.clone());
    if !cmds.is_empty() {
        let before = said.map(|(_, m)| format!("{m}; ")).unwrap_or_default();
        app.set_status(
            Level::Info,
            format!(
                "{before}now inspecting queued {part:?} ({} more waiting)",
                app.queue.len()
            ),
        );
    }
    cmds
}

/// Start inspecting `part` (a typed or a queued id).
fn start_inspection(app: &mut App, part: String) -> Vec<Command> {
    if app.golden.summary.is_none() {
        app.set_status(
            Level::Error,
            format!(
                "no golden model for profile {}: press F4, then B to build one",
                app.profile_name()
            ),
        );
        return vec![];
    }
    app.status = None;
    app.phase = Phase::Scanning(ScanState {
        part_id: part.clone(),
        stage: Stage::Scanning,
        done: 0,
        total: 0,
        elapsed_s: 0.0,
        thumb: None,
    });
    vec![Command::Inspect(InspectRequest {
        part_id: part,
        profile: app.profile_spec(),
        golden_dir: app.golden_dir(),
        rig: app.rig,
        defect: match app.rig {
            Rig::Virtual => app.defect,
            Rig::Folder | Rig::Command => None,
        },
    })]
}

fn station_key(app: &mut App, k: KeyEvent, ctrl: bool) -> Vec<Command> {
    match k.code {
        KeyCode::Esc => {
            if let Phase::Scanning(s) = &mut app.phase {
                if s.stage != Stage::Cancelling {
                    s.stage = Stage::Cancelling;
                    return vec![Command::Cancel];
                }
                return vec![];
            }
            app.part_input.clear();
            vec![]
        }
        KeyCode::Enter => {
            let part = app.part_input.trim().to_string();
            if matches!(app.phase, Phase::Scanning(_)) && !part.is_empty() {
                // Queued: inspected when the running part is done.
                app.part_input.clear();
                app.queue.push_back(part.clone());
                app.set_status(
                    Level::Info,
                    format!(
                        "queued {part:?} ({} waiting): inspected when the running part is done",
                        app.queue.len()
                    ),
                );
                return vec![];
            }
            if app.busy() {
                app.set_status(Level::Warn, "busy: wait for the running job or press Esc");
                return vec![];
            }
            if part.is_empty() {
                app.set_status(Level::Warn, "type a part id first, then press Enter");
                return vec![];
            }
            let cmds = start_inspection(app, part);
            if !cmds.is_empty() {
                app.part_input.clear();
            }
            cmds
        }
        KeyCode::Backspace => {
            app.part_input.pop();
            vec![]
        }
        KeyCode::F(2) => {
            if app.busy() {
                app.set_status(Level::Warn, "cannot change the profile while a job runs");
                return vec![];
            }
            app.profile_pick = Some(app.profile);
            vec![]
        }
        KeyCode::F(8) => {
            if app.busy() {
                app.set_status(Level::Warn, "cannot change the rig while a job runs");
                return vec![];
            }
            app.rig = match app.rig {
                Rig::Virtual => Rig::Folder,
                Rig::Folder => Rig::Command,
                Rig::Command => Rig::Virtual,
            };
            match app.rig {
                Rig::Folder => app.set_status(
                    Level::Info,
                    format!(
                        "parts are read from capture folders {}/<part id>/",
                        app.paths.inbox.display()
                    ),
                ),
                Rig::Command => app.set_status(
                    Level::Info,
                    format!(
                        "parts are captured by the [rig.command] of profile {} (docs/rigs.md)",
                        app.profile_name()
                    ),
                ),
                Rig::Virtual => app.status = None,
            }
            vec![]
        }
        KeyCode::F(3) => {
            app.defect = match app.defect {
                None => Some(DefectKind::ALL[0]),
                Some(d) => DefectKind::ALL
                    .iter()
                    .position(|&x| x == d)
                    .and_then(|i| DefectKind::ALL.get(i + 1).copied()),
            };
            vec![]
        }
        KeyCode::F(6) => {
            let Phase::Result(r) = &mut app.phase else {
                app.set_status(Level::Warn, "no result to export yet");
                return vec![];
            };
            match &r.report {
                Some(ReportState::Writing) => return vec![],
                Some(ReportState::Done(path)) => {
                    let msg = format!("report written: {}", path.display());
                    app.set_status(Level::Info, msg);
                    return vec![];
                }
                _ => {}
            }
            r.report = Some(ReportState::Writing);
            vec![Command::ExportReport {
                compare_dir: r.outcome.compare_dir.clone(),
                history_id: r.outcome.history_id,
            }]
        }
        KeyCode::F(7) => {
            if app.golden.job.is_some() {
                return vec![];
            }
            let current = app.golden.summary.as_ref().map(|g| g.version.clone());
            let Phase::Result(r) = &mut app.phase else {
                app.set_status(Level::Warn, "F7 adds an inspected part: inspect one first");
                return vec![];
            };
            if r.added_to_golden {
                app.set_status(Level::Warn, "this part is in the golden model already");
                return vec![];
            }
            let judged = r.outcome.golden_version.clone();
            let same = current
                .as_deref()
                .is_some_and(|v| !v.is_empty() && v == judged);
            if r.outcome.pass && same {
                return add_result_to_golden(app, "pass".into(), String::new());
            }
            // Anything else would teach the model what it has not passed.
            let short = crate::golden::audit::short_version;
            let (verdict, why) = if !r.outcome.pass {
                (
                    "fail".to_string(),
                    format!(
                        "{} FAILED ({} defects): adding it teaches the golden model its defects, and such parts pass from then on",
                        r.outcome.part_id,
                        r.outcome.defects.len()
                    ),
                )
            } else {
                (
                    format!("pass against {}", short(&judged)),
                    format!(
                        "{} passed against golden version {}, the model is now {}",
                        r.outcome.part_id,
                        if judged.is_empty() {
                            "unknown"
                        } else {
                            short(&judged)
                        },
                        current.as_deref().map(short).unwrap_or("unknown")
                    ),
                )
            };
            r.confirm = Some(ConfirmAdd {
                verdict,
                reason: String::new(),
            });
            app.set_status(Level::Warn, why);
            vec![]
        }
        KeyCode::Up | KeyCode::Down => {
            let Phase::Result(r) = &mut app.phase else {
                return vec![];
            };
            let n = r.outcome.defects.len();
            if n == 0 {
                return vec![];
            }
            r.selected = if k.code == KeyCode::Up {
                (r.selected + n - 1) % n
            } else {
                (r.selected + 1) % n
            };
            r.light = light_for(&r.outcome, r.selected);
            app.render_request().into_iter().collect()
        }
        KeyCode::Tab => {
            let Phase::Result(r) = &mut app.phase else {
                return vec![];
            };
            if r.outcome.defects.is_empty() {
                return vec![];
            }
            r.whole_part = !r.whole_part;
            app.render_request().into_iter().collect()
        }
        KeyCode::Left | KeyCode::Right | KeyCode::PageUp | KeyCode::PageDown => {
            let Phase::Result(r) = &mut app.phase else {
                return vec![];
            };
            let (nt, np) = (r.outcome.thetas.len(), r.outcome.phis.len());
            if nt == 0 || np == 0 {
                return vec![];
            }
            let (t, p) = r.light;
            r.light = match k.code {
                KeyCode::Left => (t, (p + np - 1) % np),
                KeyCode::Right => (t, (p + 1) % np),
                KeyCode::PageUp => (t.saturating_sub(1), p),
                _ => ((t + 1).min(nt - 1), p),
            };
            app.render_request().into_iter().collect()
        }
        KeyCode::Char(c) if !ctrl => {
            if !c.is_control() && app.part_input.chars().count() < MAX_PART_ID {
                app.part_input.push(c);
            }
            vec![]
        }
        _ => vec![],
    }
}

fn golden_key(app: &mut App, k: KeyEvent) -> Vec<Command> {
    match k.code {
        KeyCode::Esc => {
            if app.golden.job.is_some() {
                return vec![Command::Cancel];
            }
            app.screen = Screen::Station;
            vec![]
        }
        KeyCode::Char('b') | KeyCode::Char('B') => {
            if app.busy() {
                app.set_status(Level::Warn, "busy: wait for the running job or press Esc");
                return vec![];
            }
            let label = match app.rig {
                Rig::Virtual => format!("scanning {GOLDEN_BUILD_PARTS} good parts"),
                Rig::Folder | Rig::Command => "reading the good parts' capture folders".to_string(),
            };
            app.golden.job = Some(GoldenJob {
                label,
                done: 0,
                total: 0,
            });
            vec![Command::BuildGolden {
                profile: app.profile_spec(),
                golden_dir: app.golden_dir(),
                parts: GOLDEN_BUILD_PARTS,
                rig: app.rig,
            }]
        }
        KeyCode::Char('c') | KeyCode::Char('C') => {
            if app.busy() {
                app.set_status(Level::Warn, "busy: wait for the running job or press Esc");
                return vec![];
            }
            if app.rig != Rig::Command {
                app.set_status(
                    Level::Warn,
                    "C captures good parts on the hardware rig: press F8 until the rig is \"hardware\"",
                );
                return vec![];
            }
            app.golden.job = Some(GoldenJob {
                label: "capturing a good part on the hardware rig".into(),
                done: 0,
                total: 0,
            });
            vec![Command::CaptureGoldenPart {
                profile: app.profile_spec(),
            }]
        }
        KeyCode::Char('e') | KeyCode::Char('E') => {
            if app.busy() {
                app.set_status(Level::Warn, "busy: wait for the running job or press Esc");
                return vec![];
            }
            if app.golden.summary.is_none() {
                app.set_status(
                    Level::Error,
                    "no golden model to extend: press B to build one",
                );
                return vec![];
            }
            let current = app
                .golden
                .summary
                .as_ref()
                .map(|g| g.version.clone())
                .unwrap_or_default();
            let (scans, stale): (Vec<_>, Vec<_>) = app
                .passed_scans
                .iter()
                .cloned()
                .partition(|(_, v)| !v.is_empty() && *v == current);
            if scans.is_empty() {
                let msg = if stale.is_empty() {
                    "no passed parts in this run to add (inspect good parts first)".to_string()
                } else {
                    format!(
                        "the {} parts that passed were judged against an earlier version of the model: inspect them again to add them",
                        stale.len()
                    )
                };
                app.set_status(Level::Warn, msg);
                return vec![];
            }
            app.passed_scans = stale;
            let scans: Vec<PathBuf> = scans.into_iter().map(|(p, _)| p).collect();
            app.golden.job = Some(GoldenJob {
                label: format!("adding {} passed parts", scans.len()),
                done: 0,
                total: 0,
            });
            vec![Command::ExtendGolden {
                profile: app.profile_spec(),
                golden_dir: app.golden_dir(),
                verdicts: vec!["pass".to_string(); scans.len()],
                scans,
                reason: String::new(),
            }]
        }
        _ => vec![],
    }
}

fn history_key(app: &mut App, k: KeyEvent) -> Vec<Command> {
    let h = &mut app.history;
    match k.code {
        KeyCode::Esc => {
            if h.filter.is_empty() {
                app.screen = Screen::Station;
            } else {
                h.filter.clear();
                h.selected = 0;
            }
        }
        KeyCode::Backspace => {
            h.filter.pop();
            h.selected = 0;
        }
        KeyCode::Up => h.selected = h.selected.saturating_sub(1),
        KeyCode::Down => {
            let n = h.visible().len();
            if h.selected + 1 < n {
                h.selected += 1;
            }
        }
        KeyCode::PageUp => h.selected = h.selected.saturating_sub(10),
        KeyCode::PageDown => {
            let n = h.visible().len();
            h.selected = (h.selected + 10).min(n.saturating_sub(1));
        }
        KeyCode::Enter => {
            let Some(r) = h.visible().get(h.selected).map(|r| (*r).clone()) else {
                return vec![];
            };
            if matches!(app.phase, Phase::Scanning(_)) {
                app.set_status(
                    Level::Warn,
                    "a part is being inspected: reopen a result when it is done",
                );
                return vec![];
            }
            if r.compare_dir.is_empty() {
                app.set_status(Level::Warn, "this row records no results folder");
                return vec![];
            }
            app.set_status(Level::Info, format!("reopening {} …", r.part_id));
            return vec![Command::OpenResult {
                compare_dir: PathBuf::from(&r.compare_dir),
                part_id: r.part_id.clone(),
                history_id: r.id,
            }];
        }
        KeyCode::Char(c) if !c.is_control() => {
            h.filter.push(c);
            h.selected = 0;
        }
        _ => {}
    }
    vec![]
}

/// Keys while F7's confirmation is open (`None`: it is not).
fn confirm_key(app: &mut App, k: KeyEvent) -> Option<Vec<Command>> {
    if app.screen != Screen::Station {
        return None;
    }
    let Phase::Result(r) = &mut app.phase else {
        return None;
    };
    let c = r.confirm.as_mut()?;
    match k.code {
        KeyCode::Esc => {
            r.confirm = None;
            app.set_status(Level::Info, "not added: the golden model is unchanged");
        }
        KeyCode::Backspace => {
            c.reason.pop();
        }
        KeyCode::Enter => {
            let reason = c.reason.trim().to_string();
            if reason.chars().count() < MIN_REASON {
                app.set_status(
                    Level::Warn,
                    format!(
                        "type why this part should join the golden model (at least {MIN_REASON} characters), then Enter; Esc cancels"
                    ),
                );
                return Some(vec![]);
            }
            let verdict = c.verdict.clone();
            r.confirm = None;
            return Some(add_result_to_golden(app, verdict, reason));
        }
        KeyCode::Char(ch) if !ch.is_control() && c.reason.chars().count() < 200 => {
            c.reason.push(ch);
        }
        _ => {}
    }
    Some(vec![])
}

/// Add the result's part to the golden model, logging `verdict` and `reason`.
fn add_result_to_golden(app: &mut App, verdict: String, reason: String) -> Vec<Command> {
    let profile = app.profile_spec();
    let golden_dir = app.golden_dir();
    let Phase::Result(r) = &mut app.phase else {
        return vec![];
    };
    r.added_to_golden = true;
    let scan = r.outcome.scan_path.clone();
    let label = format!("adding {} to the golden model", r.outcome.part_id);
    app.passed_scans.retain(|(p, _)| *p != scan);
    app.golden.job = Some(GoldenJob {
        label,
        done: 0,
        total: 0,
    });
    vec![Command::ExtendGolden {
        profile,
        golden_dir,
        scans: vec![scan],
        verdicts: vec![verdict],
        reason,
    }]
}

/// Keys while F2's list of profiles is open.
fn pick_key(app: &mut App, k: KeyEvent) -> Vec<Command> {
    let n = app.profiles.len().max(1);
    let Some(sel) = app.profile_pick else {
        return vec![];
    };
    match k.code {
        KeyCode::Esc | KeyCode::F(2) => app.profile_pick = None,
        KeyCode::Up => app.profile_pick = Some((sel + n - 1) % n),
        KeyCode::Down => app.profile_pick = Some((sel + 1) % n),
        KeyCode::Enter => {
            app.profile_pick = None;
            if sel != app.profile {
                app.profile = sel.min(n - 1);
                app.golden = GoldenState::default();
                app.passed_scans.clear();
                app.set_status(
                    Level::Info,
                    format!(
                        "profile {}: golden model {}",
                        app.profile_name(),
                        app.golden_dir().display()
                    ),
                );
                return vec![Command::LoadGolden(app.golden_dir())];
            }
        }
        _ => {}
    }
    vec![]
}

fn on_job(app: &mut App, m: JobMsg) -> Vec<Command> {
    match m {
        JobMsg::ScanProgress {
            done,
            total,
            elapsed_s,
        } => {
            if let Phase::Scanning(s) = &mut app.phase {
                s.done = done;
                s.total = total;
                s.elapsed_s = elapsed_s;
            } else if let Some(j) = &mut app.golden.job {
                j.done = done;
                j.total = total;
            }
            vec![]
        }
        JobMsg::Capture(t) => {
            if let Phase::Scanning(s) = &mut app.phase {
                s.thumb = Some(t);
            }
            vec![]
        }
        JobMsg::Comparing => {
            if let Phase::Scanning(s) = &mut app.phase
                && s.stage == Stage::Scanning
            {
                s.stage = Stage::Comparing;
            }
            vec![]
        }
        JobMsg::InspectionDone(outcome) => {
            app.run.count += 1;
            if outcome.pass {
                app.run.passed += 1;
                app.passed_scans
                    .push((outcome.scan_path.clone(), outcome.golden_version.clone()));
            } else {
                app.run.failed += 1;
            }
            let light = light_for(&outcome, 0);
            // A note from this inspection's jobs (history) comes first.
            if app.status.is_none()
                && let Some(w) = outcome.warnings.first()
            {
                app.set_status(Level::Warn, format!("note: {w}"));
            }
            // Every inspection gets its report right away, as in the demo
            // (issue 5); F6 then shows where it went.
            let export = Command::ExportReport {
                compare_dir: outcome.compare_dir.clone(),
                history_id: outcome.history_id,
            };
            app.phase = Phase::Result(Box::new(ResultState {
                outcome: *outcome,
                selected: 0,
                light,
                views: None,
                view_seq: 0,
                view_error: None,
                report: Some(ReportState::Writing),
                added_to_golden: false,
                confirm: None,
                whole_part: false,
            }));
            let mut cmds: Vec<Command> = app.render_request().into_iter().collect();
            cmds.push(export);
            cmds.extend(next_queued(app));
            cmds
        }
        JobMsg::InspectionFailed(msg) => {
            app.phase = Phase::Idle;
            app.set_status(Level::Error, msg);
            next_queued(app)
        }
        JobMsg::InspectionCancelled => {
            app.phase = Phase::Idle;
            let dropped = app.queue.len();
            app.queue.clear();
            if dropped > 0 {
                app.set_status(
                    Level::Info,
                    format!(
                        "scan cancelled; nothing was written; {dropped} queued part id(s) dropped"
                    ),
                );
            } else {
                app.set_status(Level::Info, "scan cancelled; nothing was written");
            }
            vec![]
        }
        JobMsg::Note(level, msg) => {
            app.set_status(level, msg);
            vec![]
        }
        JobMsg::Views(v) => {
            if let Phase::Result(r) = &mut app.phase
                && v.seq == r.view_seq
            {
                r.views = Some(*v);
                r.view_error = None;
            }
            vec![]
        }
        JobMsg::ViewsFailed { seq, message } => {
            if let Phase::Result(r) = &mut app.phase
                && seq == r.view_seq
            {
                r.view_error = Some(message);
            }
            vec![]
        }
        JobMsg::ReportDone { path, note } => {
            if let Phase::Result(r) = &mut app.phase {
                r.report = Some(ReportState::Done(path.clone()));
            }
            match note {
                Some(n) => app.set_status(Level::Warn, n),
                None => app.set_status(Level::Info, format!("report written: {}", path.display())),
            }
            vec![]
        }
        JobMsg::ReportFailed(msg) => {
            if let Phase::Result(r) = &mut app.phase {
                r.report = Some(ReportState::Failed(msg.clone()));
            }
            app.set_status(Level::Error, format!("report not written: {msg}"));
            vec![]
        }
        JobMsg::GoldenProgress(j) => {
            app.golden.job = Some(j);
            vec![]
        }
        JobMsg::GoldenDone(msg) => {
            app.golden.job = None;
            app.set_status(Level::Info, msg);
            vec![Command::LoadGolden(app.golden_dir())]
        }
        JobMsg::GoldenFailed(msg) => {
            app.golden.job = None;
            app.set_status(Level::Error, msg);
            vec![Command::LoadGolden(app.golden_dir())]
        }
        JobMsg::GoldenInfo(r) => {
            match r {
                Ok(s) => {
                    app.golden.summary = Some(s);
                    app.golden.missing = None;
                }
                Err(e) => {
                    app.golden.summary = None;
                    app.golden.missing = Some(e);
                }
            }
            vec![]
        }
        JobMsg::HistoryVersions(v) => {
            app.history.current_versions = v;
            vec![]
        }
        JobMsg::Reopened(outcome) => {
            if matches!(app.phase, Phase::Scanning(_)) {
                return vec![];
            }
            let light = light_for(&outcome, 0);
            app.set_status(
                Level::Info,
                format!(
                    "reopened {} from the history (F6 writes its report again)",
                    outcome.part_id
                ),
            );
            app.screen = Screen::Station;
            app.phase = Phase::Result(Box::new(ResultState {
                outcome: *outcome,
                selected: 0,
                light,
                views: None,
                view_seq: 0,
                view_error: None,
                report: None,
                added_to_golden: false,
                confirm: None,
                whole_part: false,
            }));
            app.render_request().into_iter().collect()
        }
        JobMsg::HistoryRows(r) => {
            app.history.loading = false;
            match r {
                Ok(rows) => {
                    app.history.rows = rows;
                    app.history.error = None;
                }
                Err(e) => app.history.error = Some(e),
            }
            let n = app.history.visible().len();
            app.history.selected = app.history.selected.min(n.saturating_sub(1));
            vec![]
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn key(code: KeyCode) -> Event {
        Event::Key(KeyEvent::new(code, KeyModifiers::NONE))
    }

    pub fn typed(app: &mut App, s: &str) {
        for c in s.chars() {
            update(app, key(KeyCode::Char(c)));
        }
    }

    pub fn golden_summary() -> GoldenSummary {
        GoldenSummary {
            parts: 3,
            updated_utc: "2026-12-13T14:00:00Z".into(),
            created_utc: "2026-12-13T13:00:00Z".into(),
            part_ids: vec![
                "GOOD-REF-1".into(),
                "GOOD-REF-2".into(),
                "GOOD-REF-3".into(),
            ],
            version: "0123456789abcdef".into(),
            part_verdicts: vec!["-".into(), "-".into(), "-".into()],
            audit_tail: vec![],
        }
    }

    pub fn outcome(pass: bool) -> Outcome {
        let thetas = vec![10.0, 30.0, 50.0, 70.0];
        let phis = vec![0.0, 90.0, 180.0, 270.0];
        let resp = |k: usize| {
            (0..4)
                .map(|t| (0..4).map(|p| ((t * 4 + p + k) % 7) as f32).collect())
                .collect()
        };
        let defects = if pass {
            vec![]
        } else {
            vec![
                DefectRow {
                    id: 1,
                    class: "scratch".into(),
                    area_mm2: 1.25,
                    peak_score: 14.5,
                    theta_deg: 70.0,
                    phi_deg: 90.0,
                    response: resp(0),
                    bbox: (20, 30, 40, 8),
                    centroid: (40.0, 34.0),
                },
                DefectRow {
                    id: 2,
                    class: "dent".into(),
                    area_mm2: 0.5,
                    peak_score: 8.0,
                    theta_deg: 30.0,
                    phi_deg: 180.0,
                    response: resp(3),
                    bbox: (90, 80, 10, 10),
                    centroid: (95.0, 85.0),
                },
            ]
        };
        Outcome {
            part_id: if pass { "P-2" } else { "P-1" }.into(),
            pass,
            defects,
            compare_dir: PathBuf::from("reports/station/compare/P-1"),
            scan_path: PathBuf::from("reports/station/scans/P-1.abtf"),
            history_id: Some(1),
            thetas,
            phis,
            seconds: 0.8,
            warnings: vec![],
            golden_version: "0123456789abcdef".into(),
            mm_per_px: 0.1,
            size_px: (128, 128),
            threshold: 6.0,
            reopened: false,
        }
    }

    pub fn ready_app() -> App {
        let mut app = App::new(StationPaths::new(PathBuf::from("reports")));
        update(
            &mut app,
            Event::Job(JobMsg::GoldenInfo(Ok(golden_summary()))),
        );
        app
    }

    #[test]
    fn typing_and_enter_start_an_inspection() {
        let mut app = ready_app();
        typed(&mut app, "A-1042");
        assert_eq!(app.part_input, "A-1042");
        update(&mut app, key(KeyCode::Backspace));
        typed(&mut app, "3");
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert_eq!(
            cmds,
            vec![Command::Inspect(InspectRequest {
                part_id: "A-1043".into(),
                profile: "default".into(),
                golden_dir: PathBuf::from("reports/station/golden-default"),
                rig: Rig::Virtual,
                defect: None,
            })]
        );
        assert!(app.part_input.is_empty(), "input cleared for the next part");
        assert!(matches!(app.phase, Phase::Scanning(_)));
        // Enter while a part runs starts nothing now: the id is queued.
        typed(&mut app, "B");
        assert!(update(&mut app, key(KeyCode::Enter)).is_empty());
        assert!(app.part_input.is_empty());
        assert_eq!(app.queue, ["B"]);
    }

    #[test]
    fn ids_entered_while_a_part_runs_are_queued_and_inspected_in_order() {
        let mut app = ready_app();
        typed(&mut app, "A-1");
        update(&mut app, key(KeyCode::Enter));
        // A barcode scanner: ids and Enter while A-1 runs.
        for id in ["A-2", "A-3"] {
            typed(&mut app, id);
            assert!(update(&mut app, key(KeyCode::Enter)).is_empty());
        }
        assert_eq!(app.queue, ["A-2", "A-3"]);
        assert!(app.status.as_ref().unwrap().1.contains("2 waiting"));
        let inspected = |cmds: &[Command]| -> Vec<String> {
            cmds.iter()
                .filter_map(|c| match c {
                    Command::Inspect(r) => Some(r.part_id.clone()),
                    _ => None,
                })
                .collect()
        };
        // A-1 done: A-2 starts (and never "A-1A-2"); A-2 fails: A-3 starts.
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(true)))),
        );
        assert_eq!(inspected(&cmds), ["A-2"]);
        assert!(matches!(&app.phase, Phase::Scanning(s) if s.part_id == "A-2"));
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionFailed("compare of A-2: boom".into())),
        );
        assert_eq!(inspected(&cmds), ["A-3"]);
        let msg = &app.status.as_ref().unwrap().1;
        assert!(msg.contains("boom") && msg.contains("\"A-3\""), "{msg}");
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(false)))),
        );
        assert!(inspected(&cmds).is_empty());
        assert!(app.queue.is_empty());
        assert_eq!(app.run.count, 2);
        // Cancel drops what is queued, and says so.
        typed(&mut app, "B-1");
        update(&mut app, key(KeyCode::Enter));
        typed(&mut app, "B-2");
        update(&mut app, key(KeyCode::Enter));
        update(&mut app, key(KeyCode::Esc));
        let cmds = update(&mut app, Event::Job(JobMsg::InspectionCancelled));
        assert!(inspected(&cmds).is_empty());
        assert!(app.queue.is_empty());
        assert!(app.status.as_ref().unwrap().1.contains("1 queued"));
    }

    #[test]
    fn f8_switches_to_capture_folders_without_defects() {
        let mut app = ready_app();
        update(&mut app, key(KeyCode::F(3)));
        update(&mut app, key(KeyCode::F(8)));
        assert_eq!(app.rig, Rig::Folder);
        assert!(
            app.status
                .as_ref()
                .unwrap()
                .1
                .contains("reports/station/inbox")
        );
        typed(&mut app, "F-1");
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert!(
            matches!(&cmds[..], [Command::Inspect(r)] if r.rig == Rig::Folder && r.defect.is_none()),
            "{cmds:?}"
        );
        assert_eq!(
            app.paths.capture_dir("../x"),
            PathBuf::from("reports/station/inbox").join(crate::report::sanitize_component("../x"))
        );
    }

    #[test]
    fn enter_without_golden_or_part_id_explains() {
        let mut app = App::new(StationPaths::new(PathBuf::from("r")));
        assert!(update(&mut app, key(KeyCode::Enter)).is_empty());
        assert!(app.status.as_ref().unwrap().1.contains("part id"));
        typed(&mut app, "X");
        assert!(update(&mut app, key(KeyCode::Enter)).is_empty());
        let (level, msg) = app.status.clone().unwrap();
        assert_eq!(level, Level::Error);
        assert!(msg.contains("F4"), "{msg}");
        assert_eq!(app.phase, Phase::Idle);
    }

    #[test]
    fn progress_rate_eta_and_cancel() {
        let mut app = ready_app();
        typed(&mut app, "A");
        update(&mut app, key(KeyCode::Enter));
        update(
            &mut app,
            Event::Job(JobMsg::ScanProgress {
                done: 20,
                total: 80,
                elapsed_s: 0.5,
            }),
        );
        let Phase::Scanning(s) = &app.phase else {
            panic!("expected scanning, got {:?}", app.phase)
        };
        assert_eq!(s.rate(), Some(40.0));
        assert_eq!(s.eta_s(), Some(1.5));
        assert_eq!(update(&mut app, key(KeyCode::Esc)), vec![Command::Cancel]);
        assert!(
            update(&mut app, key(KeyCode::Esc)).is_empty(),
            "cancel once"
        );
        update(&mut app, Event::Job(JobMsg::InspectionCancelled));
        assert_eq!(app.phase, Phase::Idle);
        assert_eq!(
            app.run,
            RunSummary::default(),
            "a cancelled scan is not counted"
        );
    }

    #[test]
    fn station_profiles_are_the_shipped_ones_then_the_stations_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("line-a.toml"), "").unwrap();
        std::fs::write(dir.path().join("quick.toml"), "").unwrap();
        std::fs::write(dir.path().join("notes.txt"), "").unwrap();
        let ps = StationProfile::discover(dir.path());
        let names: Vec<&str> = ps.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(
            names,
            ["default", "quick", "line-512", "line-a", "quick (file)"]
        );
        assert!(ps[3].spec.ends_with("line-a.toml"), "{:?}", ps[3]);
        assert_eq!(ps[1].spec, "quick");
        assert_eq!(
            StationProfile::discover(&dir.path().join("missing")).len(),
            3
        );
        // F2 cycles through all of them; commands carry the file's path,
        // the golden model is named by the profile's name.
        let mut app = App::new(StationPaths::new(PathBuf::from("r")));
        app.profiles = ps;
        // F2 opens the list; ↓ moves, Enter takes it.
        update(&mut app, key(KeyCode::F(2)));
        for _ in 0..3 {
            update(&mut app, key(KeyCode::Down));
        }
        assert_eq!(app.profile_pick, Some(3));
        update(&mut app, key(KeyCode::Enter));
        assert_eq!(app.profile_pick, None);
        assert_eq!(app.profile_name(), "line-a");
        assert!(app.profile_spec().ends_with("line-a.toml"));
        assert_eq!(app.golden_dir(), PathBuf::from("r/station/golden-line-a"));
        update(&mut app, key(KeyCode::F(2)));
        update(&mut app, key(KeyCode::Down));
        update(&mut app, key(KeyCode::Down));
        update(&mut app, key(KeyCode::Enter));
        assert_eq!(app.profile_name(), "default", "wraps");
    }

    #[test]
    fn graphics_terminals_get_finer_views() {
        let mut app = ready_app();
        app.view_scale = 10;
        typed(&mut app, "P-1");
        update(&mut app, key(KeyCode::Enter));
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(false)))),
        );
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("expected a render request, got {cmds:?}")
        };
        let (w, h) = view_px(app.size);
        assert_eq!((r.width_px, r.height_px), (10 * w, 10 * h));
    }

    #[test]
    fn result_counts_selects_defects_and_moves_the_light() {
        let mut app = ready_app();
        typed(&mut app, "P-1");
        update(&mut app, key(KeyCode::Enter));
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(false)))),
        );
        assert_eq!(
            app.run,
            RunSummary {
                count: 1,
                passed: 0,
                failed: 1
            }
        );
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("expected a render request, got {cmds:?}")
        };
        assert_eq!(
            (r.theta_deg, r.phi_deg, r.seq),
            (70.0, 90.0, 1),
            "defect 1's light"
        );
        assert_eq!(r.zoom_defect, Some(1), "zoomed on the selected defect");
        let cmds = update(&mut app, key(KeyCode::Tab));
        assert!(
            matches!(&cmds[..], [Command::Render(r)] if r.zoom_defect.is_none()),
            "Tab shows the whole part: {cmds:?}"
        );
        update(&mut app, key(KeyCode::Tab));
        let cmds = update(&mut app, key(KeyCode::Down));
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("expected a render request, got {cmds:?}")
        };
        assert_eq!((r.theta_deg, r.phi_deg), (30.0, 180.0), "defect 2's light");
        let cmds = update(&mut app, key(KeyCode::Right));
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("{cmds:?}")
        };
        assert_eq!(r.phi_deg, 270.0);
        let cmds = update(&mut app, key(KeyCode::Right));
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("{cmds:?}")
        };
        assert_eq!(r.phi_deg, 0.0, "φ wraps");
        let cmds = update(&mut app, key(KeyCode::PageUp));
        let Some(Command::Render(r)) = cmds.first() else {
            panic!("{cmds:?}")
        };
        assert_eq!((r.theta_deg, r.seq), (10.0, 7));
        // Stale views are ignored, the current ones kept.
        let t = Thumb {
            width: 1,
            height: 1,
            rgb: vec![[1, 2, 3]],
        };
        let v = |seq| Views {
            seq,
            golden: t.clone(),
            sample: t.clone(),
            difference: t.clone(),
        };
        update(&mut app, Event::Job(JobMsg::Views(Box::new(v(6)))));
        let Phase::Result(res) = &app.phase else {
            panic!()
        };
        assert!(res.views.is_none(), "seq 6 is stale");
        update(&mut app, Event::Job(JobMsg::Views(Box::new(v(7)))));
        let Phase::Result(res) = &app.phase else {
            panic!()
        };
        assert_eq!(res.views.as_ref().map(|v| v.seq), Some(7));
    }

    #[test]
    fn export_and_next_part() {
        let mut app = ready_app();
        let cmds = update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(true)))),
        );
        assert!(
            cmds.contains(&Command::ExportReport {
                compare_dir: PathBuf::from("reports/station/compare/P-1"),
                history_id: Some(1)
            }),
            "the report is written right away: {cmds:?}"
        );
        assert_eq!(app.passed_scans.len(), 1);
        // The report is written as soon as the result is in.
        let cmds = update(&mut app, key(KeyCode::F(6)));
        assert!(cmds.is_empty(), "one export at a time: {cmds:?}");
        update(
            &mut app,
            Event::Job(JobMsg::ReportDone {
                path: PathBuf::from("reports/x/index.html"),
                note: None,
            }),
        );
        let Phase::Result(r) = &app.phase else {
            panic!()
        };
        assert_eq!(
            r.report,
            Some(ReportState::Done(PathBuf::from("reports/x/index.html")))
        );
        typed(&mut app, "NEXT");
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert!(
            matches!(&cmds[..], [Command::Inspect(r)] if r.part_id == "NEXT"),
            "{cmds:?}"
        );
        assert_eq!(app.run.count, 1, "the summary stays");
    }

    #[test]
    fn f_keys_cycle_profile_and_defect_and_switch_screens() {
        let mut app = ready_app();
        assert!(
            update(&mut app, key(KeyCode::F(2))).is_empty(),
            "F2 opens the list"
        );
        assert_eq!(app.profile_pick, Some(0));
        update(&mut app, key(KeyCode::Down));
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert_eq!(app.profile_name(), "quick");
        assert_eq!(
            cmds,
            vec![Command::LoadGolden(PathBuf::from(
                "reports/station/golden-quick"
            ))]
        );
        assert!(
            app.golden.summary.is_none(),
            "the other profile's model is not known yet"
        );
        let mut seen = vec![app.defect];
        for _ in 0..5 {
            update(&mut app, key(KeyCode::F(3)));
            seen.push(app.defect);
        }
        assert_eq!(
            seen,
            vec![
                None,
                Some(DefectKind::Scratch),
                Some(DefectKind::Dent),
                Some(DefectKind::Stain),
                Some(DefectKind::Coating),
                None
            ]
        );
        assert_eq!(
            update(&mut app, key(KeyCode::F(5))),
            vec![Command::LoadHistory]
        );
        assert_eq!(app.screen, Screen::History);
        update(&mut app, key(KeyCode::Esc));
        assert_eq!(app.screen, Screen::Station);
        update(&mut app, key(KeyCode::F(4)));
        assert_eq!(app.screen, Screen::Golden);
        let ctrl_c = Event::Key(KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL));
        assert_eq!(update(&mut app, ctrl_c), vec![Command::Quit]);
        assert!(app.quit);
    }

    #[test]
    fn golden_screen_build_and_extend() {
        let mut app = App::new(StationPaths::new(PathBuf::from("r")));
        update(&mut app, key(KeyCode::F(4)));
        update(&mut app, key(KeyCode::Char('e')));
        assert!(app.status.as_ref().unwrap().1.contains("no golden model"));
        let cmds = update(&mut app, key(KeyCode::Char('b')));
        assert_eq!(
            cmds,
            vec![Command::BuildGolden {
                profile: "default".into(),
                golden_dir: PathBuf::from("r/station/golden-default"),
                parts: GOLDEN_BUILD_PARTS,
                rig: Rig::Virtual,
            }]
        );
        assert!(update(&mut app, key(KeyCode::Char('b'))).is_empty(), "busy");
        assert_eq!(update(&mut app, key(KeyCode::Esc)), vec![Command::Cancel]);
        let cmds = update(&mut app, Event::Job(JobMsg::GoldenDone("built".into())));
        assert_eq!(
            cmds,
            vec![Command::LoadGolden(PathBuf::from(
                "r/station/golden-default"
            ))]
        );
        update(
            &mut app,
            Event::Job(JobMsg::GoldenInfo(Ok(golden_summary()))),
        );
        // Only parts that passed against the current version are added.
        app.passed_scans
            .push((PathBuf::from("a.abtf"), "0123456789abcdef".into()));
        app.passed_scans
            .push((PathBuf::from("old.abtf"), "ffffffffffffffff".into()));
        let cmds = update(&mut app, key(KeyCode::Char('e')));
        assert!(
            matches!(&cmds[..], [Command::ExtendGolden { scans, verdicts, .. }]
                if scans == &[PathBuf::from("a.abtf")] && verdicts == &["pass"]),
            "{cmds:?}"
        );
        assert_eq!(app.passed_scans.len(), 1, "the stale one stays out");
    }

    #[test]
    fn f7_on_a_fail_needs_a_typed_reason() {
        let mut app = ready_app();
        update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(false)))),
        );
        let cmds = update(&mut app, key(KeyCode::F(7)));
        assert!(
            cmds.is_empty(),
            "nothing added without confirmation: {cmds:?}"
        );
        let Phase::Result(r) = &app.phase else {
            panic!("result screen")
        };
        assert!(r.confirm.is_some(), "the confirmation is open");
        assert!(app.status.as_ref().unwrap().1.contains("FAILED"));
        // Enter without a reason adds nothing; F-keys are the dialog's too.
        assert!(update(&mut app, key(KeyCode::Enter)).is_empty());
        assert!(update(&mut app, key(KeyCode::F(4))).is_empty());
        assert_eq!(app.screen, Screen::Station);
        // Esc cancels.
        update(&mut app, key(KeyCode::Esc));
        let Phase::Result(r) = &app.phase else {
            panic!("result screen")
        };
        assert!(r.confirm.is_none() && !r.added_to_golden);
        // A typed reason and Enter add it, with the verdict and reason.
        update(&mut app, key(KeyCode::F(7)));
        typed(&mut app, "supplier accepts this dent");
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert!(
            matches!(&cmds[..], [Command::ExtendGolden { verdicts, reason, .. }]
                if verdicts == &["fail"] && reason == "supplier accepts this dent"),
            "{cmds:?}"
        );
    }

    #[test]
    fn f7_on_a_pass_against_the_current_version_adds_at_once() {
        let mut app = ready_app();
        update(
            &mut app,
            Event::Job(JobMsg::InspectionDone(Box::new(outcome(true)))),
        );
        let cmds = update(&mut app, key(KeyCode::F(7)));
        assert!(
            matches!(&cmds[..], [Command::ExtendGolden { verdicts, .. }] if verdicts == &["pass"]),
            "{cmds:?}"
        );
        // A pass against an earlier version asks first.
        let mut app = ready_app();
        let mut o = outcome(true);
        o.golden_version = "ffffffffffffffff".into();
        update(&mut app, Event::Job(JobMsg::InspectionDone(Box::new(o))));
        assert!(update(&mut app, key(KeyCode::F(7))).is_empty());
        assert!(
            app.status.as_ref().unwrap().1.contains("ffffffff"),
            "{:?}",
            app.status
        );
    }

    #[test]
    fn history_filter_and_selection() {
        let mut app = ready_app();
        update(&mut app, key(KeyCode::F(5)));
        let row = |id: i64, part: &str, verdict: &str| HistoryRecord {
            id,
            part_id: part.into(),
            time_utc: format!("2026-12-13T10:0{id}:00Z"),
            profile: "quick".into(),
            golden: "g".into(),
            verdict: verdict.into(),
            defect_count: 0,
            report_path: String::new(),
            compare_dir: format!("c/{id}"),
            golden_version: String::new(),
        };
        update(
            &mut app,
            Event::Job(JobMsg::HistoryRows(Ok(vec![
                row(3, "C", "pass"),
                row(2, "B", "fail"),
                row(1, "A", "pass"),
            ]))),
        );
        assert_eq!(app.history.visible().len(), 3);
        update(&mut app, key(KeyCode::Down));
        update(&mut app, key(KeyCode::Down));
        update(&mut app, key(KeyCode::Down));
        assert_eq!(app.history.selected, 2, "stops at the last row");
        typed(&mut app, "fail");
        assert_eq!(app.history.visible().len(), 1);
        assert_eq!(app.history.selected, 0);
        // Enter reopens the selected row's result.
        let cmds = update(&mut app, key(KeyCode::Enter));
        assert_eq!(
            cmds,
            vec![Command::OpenResult {
                compare_dir: PathBuf::from("c/2"),
                part_id: "B".into(),
                history_id: 2,
            }]
        );
        update(&mut app, key(KeyCode::Esc));
        assert!(app.history.filter.is_empty(), "first Esc clears the filter");
        assert_eq!(app.screen, Screen::History);
        let mut o = outcome(false);
        o.reopened = true;
        update(&mut app, Event::Job(JobMsg::Reopened(Box::new(o))));
        assert_eq!(app.screen, Screen::Station);
        assert!(matches!(app.phase, Phase::Result(_)));
        assert_eq!(
            app.run.count, 0,
            "a reopened result is not a new inspection"
        );
    }

    #[test]
    fn view_size_fits_80x24_and_grows() {
        let (w, h) = view_px((80, 24));
        assert!(w >= 24 && w == h, "80×24 views {w}×{h}");
        assert!(3 * w + 2 <= 80, "views fit in 80 cols");
        let (w1, _) = view_px((140, 45));
        assert!(w1 >= 44, "140×45 views {w1}");
        let (w2, _) = view_px((200, 60));
        assert!(w2 > w, "bigger terminal, bigger views: {w2} vs {w}");
        let (w3, _) = view_px((10, 5));
        assert!(w3 >= 2, "tiny terminal still gets a size");
    }

    #[test]
    fn nearest_picks_closest() {
        assert_eq!(nearest(&[0.0, 45.0, 90.0], 50.0), 1);
        assert_eq!(nearest(&[], 50.0), 0);
    }
}
