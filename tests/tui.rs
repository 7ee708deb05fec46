//! The operator station: every screen snapshot-tested at 80×24 with
//! ratatui's `TestBackend` (insta; `INSTA_UPDATE=always cargo test --test
//! tui` rewrites the snapshots, review them before committing), resizing
//! down to a tiny terminal without panicking, and an end-to-end run of the
//! real binary in tmux: build a golden model, inspect a damaged part, see
//! FAIL, export the report, find it in the history.

use abtf_inspect::history::HistoryRecord;
use abtf_inspect::rig::sim::DefectKind;
use abtf_inspect::tui::app::{
    App, DefectRow, Event, GoldenJob, GoldenSummary, JobMsg, Level, Outcome, Phase, ReportState,
    ResultState, ScanState, Screen, Stage, StationPaths, Thumb, Views, update,
};
use abtf_inspect::tui::ui::draw;
use ratatui::Terminal;
use ratatui::backend::TestBackend;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn gradient(w: u32, h: u32, k: u8) -> Thumb {
    Thumb {
        width: w,
        height: h,
        rgb: (0..w * h)
            .map(|i| {
                let (x, y) = (i % w, i / w);
                [(x * 255 / w) as u8, (y * 255 / h) as u8, k]
            })
            .collect(),
    }
}

fn golden() -> GoldenSummary {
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

fn app() -> App {
    let mut app = App::new(StationPaths::new(PathBuf::from("reports")));
    app.profile = 1; // quick
    app
}

fn ready() -> App {
    let mut a = app();
    update(&mut a, Event::Job(JobMsg::GoldenInfo(Ok(golden()))));
    a
}

fn outcome(pass: bool) -> Outcome {
    let thetas: Vec<f64> = (0..10).map(|i| 4.5 + 9.0 * i as f64).collect();
    let phis: Vec<f64> = (0..8).map(|i| 45.0 * i as f64).collect();
    let response = |k: usize| -> Vec<Vec<f32>> {
        (0..10)
            .map(|t| (0..8).map(|p| ((t * 3 + p * 5 + k) % 11) as f32).collect())
            .collect()
    };
    Outcome {
        part_id: if pass {
            "B-2002".into()
        } else {
            "A-1001".into()
        },
        pass,
        defects: if pass {
            vec![]
        } else {
            vec![
                DefectRow {
                    id: 1,
                    class: "scratch".into(),
                    area_mm2: 1.46,
                    peak_score: 37.0,
                    theta_deg: 85.5,
                    phi_deg: 315.0,
                    response: response(0),
                    bbox: (20, 30, 40, 8),
                    centroid: (40.0, 34.0),
                },
                DefectRow {
                    id: 2,
                    class: "dent".into(),
                    area_mm2: 0.52,
                    peak_score: 9.5,
                    theta_deg: 4.5,
                    phi_deg: 135.0,
                    response: response(4),
                    bbox: (90, 80, 10, 10),
                    centroid: (95.0, 85.0),
                },
            ]
        },
        compare_dir: PathBuf::from("reports/station/compare/A-1001"),
        scan_path: PathBuf::from("reports/station/scans/A-1001.abtf"),
        history_id: Some(1),
        thetas,
        phis,
        seconds: 0.3,
        warnings: vec![],
        golden_version: "0123456789abcdef".into(),
        mm_per_px: 0.1,
        size_px: (128, 128),
        threshold: 6.0,
        reopened: false,
    }
}

fn with_result(pass: bool) -> App {
    let mut a = ready();
    update(
        &mut a,
        Event::Job(JobMsg::InspectionDone(Box::new(outcome(pass)))),
    );
    let Phase::Result(r) = &a.phase else {
        panic!("expected a result, got {:?}", a.phase)
    };
    let seq = r.view_seq;
    update(
        &mut a,
        Event::Job(JobMsg::Views(Box::new(Views {
            seq,
            golden: gradient(12, 12, 0),
            sample: gradient(12, 12, 100),
            difference: gradient(12, 12, 200),
        }))),
    );
    a
}

fn screen(app: &App, w: u16, h: u16) -> Terminal<TestBackend> {
    let mut t = Terminal::new(TestBackend::new(w, h)).unwrap();
    t.draw(|f| draw(f, app)).unwrap();
    t
}

#[test]
fn station_without_golden_model() {
    let mut a = app();
    update(
        &mut a,
        Event::Job(JobMsg::GoldenInfo(Err("no golden model yet".into()))),
    );
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn station_typing_a_part_id() {
    let mut a = ready();
    a.defect = Some(DefectKind::Scratch);
    a.part_input = "A-1042".into();
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn station_scanning() {
    let mut a = ready();
    a.phase = Phase::Scanning(ScanState {
        part_id: "A-1042".into(),
        stage: Stage::Scanning,
        done: 20,
        total: 80,
        elapsed_s: 0.1,
        thumb: Some(gradient(48, 48, 50)),
    });
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn result_fail_with_views_and_response() {
    let a = with_result(false);
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

/// A big terminal: the three views grow (at least 44 × 44 pixels at
/// 140 × 45), the list and the response grid with its axes sit below.
#[test]
fn result_fail_at_140x45() {
    let mut a = with_result(false);
    a.size = (140, 45);
    let (w, _) = abtf_inspect::tui::app::view_px(a.size);
    assert!(w >= 44, "views {w} px at 140×45");
    insta::assert_snapshot!(screen(&a, 140, 45).backend());
}

#[test]
fn result_pass_with_report() {
    let mut a = with_result(true);
    if let Phase::Result(r) = &mut a.phase {
        r.report = Some(ReportState::Done(PathBuf::from(
            "reports/20261213T144331Z_B-2002/index.html",
        )));
    }
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn history_error_keeps_the_result_and_wraps() {
    let mut a = with_result(false);
    update(
        &mut a,
        Event::Job(JobMsg::Note(
            Level::Warn,
            "not recorded in the history: reports/history.sqlite: not a valid history database \
             (file is not a database); move it aside to start a new one"
                .into(),
        )),
    );
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn golden_screen_while_building() {
    let mut a = ready();
    a.screen = Screen::Golden;
    a.golden.job = Some(GoldenJob {
        label: "building: accumulating situations".into(),
        done: 40,
        total: 80,
    });
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

#[test]
fn history_screen_filtered() {
    let mut a = ready();
    a.screen = Screen::History;
    let row = |id: i64, part: &str, verdict: &str, report: &str| HistoryRecord {
        id,
        part_id: part.into(),
        time_utc: format!("2026-12-13T14:4{id}:00Z"),
        profile: "quick".into(),
        golden: "reports/station/golden-quick".into(),
        verdict: verdict.into(),
        defect_count: u32::from(verdict == "fail"),
        report_path: report.into(),
        compare_dir: String::new(),
        golden_version: String::new(),
    };
    update(
        &mut a,
        Event::Job(JobMsg::HistoryRows(Ok(vec![
            row(3, "C-3003", "fail", ""),
            row(2, "B-2002", "pass", ""),
            row(
                1,
                "A-1001",
                "fail",
                "reports/20261213T144331Z_A-1001/index.html",
            ),
        ]))),
    );
    a.history.filter = "fail".into();
    a.history.selected = 1;
    insta::assert_snapshot!(screen(&a, 80, 24).backend());
}

/// Every screen at sizes down to 1×1 and up to 200×60 draws without panic.
#[test]
fn every_screen_survives_any_size() {
    let mut states = vec![app(), ready(), with_result(false), with_result(true)];
    let mut g = ready();
    g.screen = Screen::Golden;
    states.push(g);
    let mut h = ready();
    h.screen = Screen::History;
    states.push(h);
    let mut s = ready();
    s.phase = Phase::Scanning(ScanState {
        part_id: "X".into(),
        stage: Stage::Comparing,
        done: 80,
        total: 80,
        elapsed_s: 0.2,
        thumb: Some(gradient(48, 48, 0)),
    });
    states.push(s);
    for mut a in states {
        for (w, h) in [(1, 1), (10, 5), (40, 12), (80, 24), (81, 25), (200, 60)] {
            update(&mut a, Event::Resize(w, h));
            let _ = screen(&a, w, h);
        }
    }
}

#[test]
fn resize_asks_for_views_of_the_new_size() {
    let mut a = with_result(false);
    let cmds = update(&mut a, Event::Resize(160, 48));
    assert!(
        matches!(&cmds[..], [abtf_inspect::tui::app::Command::Render(r)] if r.width_px > 12),
        "a bigger terminal re-renders bigger views: {cmds:?}"
    );
    let Phase::Result(r) = &a.phase else { panic!() };
    let r: &ResultState = r;
    assert_eq!(r.view_seq, 2);
}

// ---- end to end, in tmux -------------------------------------------------

struct Tmux {
    socket: String,
    session: &'static str,
}

impl Tmux {
    fn cmd(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .args(["-L", &self.socket])
            .args(args)
            .output()
            .expect("run tmux")
    }

    fn send(&self, keys: &[&str]) {
        let mut args = vec!["send-keys", "-t", self.session];
        args.extend_from_slice(keys);
        self.cmd(&args);
    }

    fn pane(&self) -> String {
        String::from_utf8_lossy(&self.cmd(&["capture-pane", "-p", "-t", self.session]).stdout)
            .into_owned()
    }

    /// Wait until the screen shows `text`; on timeout fail with the screen.
    fn wait_for(&self, text: &str, timeout: Duration) -> String {
        let t0 = Instant::now();
        loop {
            let p = self.pane();
            if p.contains(text) {
                return p;
            }
            if t0.elapsed() > timeout {
                panic!("waited {timeout:?} for {text:?}; the screen shows:\n{p}");
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd(&["kill-server"]);
    }
}

fn have_tmux() -> bool {
    Command::new("tmux")
        .arg("-V")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn report_files(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.path().join("index.html"))
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn end_to_end_in_tmux() {
    if !have_tmux() {
        assert!(
            std::env::var_os("ABTF_REQUIRE_TMUX").is_none(),
            "ABTF_REQUIRE_TMUX is set but tmux is not installed"
        );
        eprintln!("tmux not found: skipping the end-to-end TUI test");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_abtf-inspect");
    let tmux = Tmux {
        socket: format!("abtf-tui-test-{}", std::process::id()),
        session: "station",
    };
    let cmd = format!("cd '{}' && '{bin}' 2>stderr.log", dir.path().display());
    let out = tmux.cmd(&[
        "new-session",
        "-d",
        "-s",
        tmux.session,
        "-x",
        "80",
        "-y",
        "24",
        &cmd,
    ]);
    assert!(out.status.success(), "tmux new-session: {out:?}");
    let long = Duration::from_secs(120);
    tmux.wait_for("Profile default", long);
    // Quick profile, then a golden model from good parts.
    // F2 opens the list of profiles; ↓ and Enter take the next one.
    tmux.send(&["F2"]);
    tmux.wait_for("Profile (● = current)", long);
    tmux.send(&["Down"]);
    tmux.send(&["Enter"]);
    tmux.wait_for("Profile quick", long);
    tmux.send(&["F4"]);
    tmux.wait_for("B  build a new model", long);
    tmux.send(&["b"]);
    tmux.wait_for("golden model built: 6 parts", long);
    tmux.send(&["Escape"]);
    // Back on the station before the next key: an Escape and an F-key
    // sent back to back can reach the station as one read, which crossterm
    // may split as Esc, Esc-O, R.
    tmux.wait_for("abtf-inspect · station", long);
    // A scratched part fails.
    tmux.send(&["F3"]);
    tmux.wait_for("Defect on virtual part scratch", long);
    tmux.send(&["-l", "E2E-1"]);
    tmux.send(&["Enter"]);
    let screen = tmux.wait_for("✘ FAIL", long);
    assert!(screen.contains("part E2E-1"), "{screen}");
    assert!(
        screen.contains("scratch"),
        "the defect list names the class:\n{screen}"
    );
    tmux.send(&["F6"]);
    let screen = tmux.wait_for("report written", long);
    assert!(screen.contains("index.html"), "{screen}");
    // F7 on the FAIL asks why before anything joins the golden model;
    // Esc leaves the model as it is.
    tmux.send(&["F7"]);
    let screen = tmux.wait_for("Confirm: add a part that did not pass", long);
    assert!(screen.contains("Type why"), "{screen}");
    tmux.send(&["Escape"]);
    tmux.wait_for("not added: the golden model is unchanged", long);
    // A good part passes.
    for _ in 0..4 {
        tmux.send(&["F3"]);
    }
    tmux.wait_for("Defect on virtual part none", long);
    tmux.send(&["-l", "E2E-2"]);
    tmux.send(&["Enter"]);
    let screen = tmux.wait_for("✔ PASS", long);
    assert!(
        screen.contains("run: 2 parts · 1 pass · 1 fail"),
        "{screen}"
    );
    // The history shows both.
    tmux.send(&["F5"]);
    let screen = tmux.wait_for("2 of 2 inspections", long);
    assert!(
        screen.contains("E2E-1") && screen.contains("E2E-2"),
        "{screen}"
    );
    tmux.send(&["C-c"]);
    let t0 = Instant::now();
    while tmux
        .cmd(&["has-session", "-t", tmux.session])
        .status
        .success()
    {
        assert!(t0.elapsed() < long, "the station did not quit on Ctrl-C");
        std::thread::sleep(Duration::from_millis(100));
    }

    let reports = dir.path().join("reports");
    let files = report_files(&reports);
    assert_eq!(
        files.len(),
        2,
        "a report per inspection in {}: {files:?}",
        reports.display()
    );
    let out = Command::new(bin)
        .current_dir(dir.path())
        .args(["history", "--csv"])
        .output()
        .unwrap();
    assert!(out.status.success(), "history --csv: {out:?}");
    let csv = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "header + 2 rows:\n{csv}");
    let fail = lines.iter().find(|l| l.contains("E2E-1")).unwrap();
    assert!(
        fail.contains(",fail,1,") && fail.contains("index.html"),
        "{fail}"
    );
    let pass = lines.iter().find(|l| l.contains("E2E-2")).unwrap();
    assert!(
        pass.contains(",pass,0,") && pass.contains("index.html"),
        "{pass}"
    );
    // Nothing half-written: no temporary files left in the station's folders.
    for sub in ["station/scans", "station/compare"] {
        for e in std::fs::read_dir(reports.join(sub)).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(
                !name.starts_with('.') && !name.contains("tmp"),
                "left over: {sub}/{name}"
            );
        }
    }
}

/// A panic on the UI thread gives the terminal back: main screen, the
/// terminal modes as before (raw mode off), and the panic message readable.
#[test]
fn panic_restores_the_terminal_in_tmux() {
    if !have_tmux() {
        assert!(
            std::env::var_os("ABTF_REQUIRE_TMUX").is_none(),
            "ABTF_REQUIRE_TMUX is set but tmux is not installed"
        );
        eprintln!("tmux not found: skipping the panic test");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_abtf-inspect");
    let tmux = Tmux {
        socket: format!("abtf-tui-panic-{}", std::process::id()),
        session: "station",
    };
    // `stty -g` before and after: raw mode left on would differ. The shell
    // stays so the pane can be read after the station is gone.
    let cmd = format!(
        "cd '{}' && stty -g > before && RUST_BACKTRACE=0 {}=1500 '{bin}'; echo \"EXIT=$?\"; stty -g > after; \
         cmp -s before after && echo TTY-RESTORED; sleep 60",
        dir.path().display(),
        abtf_inspect::tui::PANIC_TEST_ENV
    );
    let out = tmux.cmd(&[
        "new-session",
        "-d",
        "-s",
        tmux.session,
        "-x",
        "80",
        "-y",
        "24",
        &cmd,
    ]);
    assert!(out.status.success(), "tmux new-session: {out:?}");
    let long = Duration::from_secs(60);
    let screen = tmux.wait_for("TTY-RESTORED", long);
    assert!(screen.contains("EXIT=101"), "a panic exits 101:\n{screen}");
    assert!(
        screen.contains("asked the station to panic"),
        "the panic message is readable on the main screen:\n{screen}"
    );
    let alt = tmux.cmd(&[
        "display-message",
        "-p",
        "-t",
        tmux.session,
        "#{alternate_on}",
    ]);
    assert_eq!(
        String::from_utf8_lossy(&alt.stdout).trim(),
        "0",
        "the alternate screen is left"
    );
    let cursor = tmux.cmd(&[
        "display-message",
        "-p",
        "-t",
        tmux.session,
        "#{cursor_flag}",
    ]);
    assert_eq!(
        String::from_utf8_lossy(&cursor.stdout).trim(),
        "1",
        "the cursor is shown again"
    );
}

// ---- the job runner, driven through the app's update rule -----------------

use abtf_inspect::tui::app::Command as AppCommand;
use abtf_inspect::tui::jobs::{Jobs, ProgressSource};

/// Execute `cmds`, then feed job messages back through `update` (executing
/// what it returns) until `done(app)` or the timeout.
fn pump(
    app: &mut App,
    jobs: &mut Jobs,
    cmds: Vec<AppCommand>,
    done: impl Fn(&App) -> bool,
    what: &str,
) {
    for c in cmds {
        jobs.execute(c);
    }
    let t0 = Instant::now();
    while !done(app) {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}; status {:?}, phase {:?}",
            app.status,
            std::mem::discriminant(&app.phase)
        );
        for m in jobs.drain() {
            for c in update(app, Event::Job(m)) {
                jobs.execute(c);
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn key(code: crossterm::event::KeyCode) -> Event {
    Event::Key(crossterm::event::KeyEvent::new(
        code,
        crossterm::event::KeyModifiers::NONE,
    ))
}

fn type_and_enter(app: &mut App, s: &str) -> Vec<AppCommand> {
    for c in s.chars() {
        update(app, key(crossterm::event::KeyCode::Char(c)));
    }
    update(app, key(crossterm::event::KeyCode::Enter))
}

#[test]
fn jobs_build_golden_then_inspect_virtual_and_folder_parts() {
    use crossterm::event::KeyCode;
    let dir = tempfile::tempdir().unwrap();
    let paths = StationPaths::new(dir.path().join("reports"));
    let mut jobs = Jobs::new(paths.clone());
    let mut app = App::new(paths.clone());
    app.profile = 1; // quick
    let start = app.start();
    pump(
        &mut app,
        &mut jobs,
        start,
        |a| a.golden.missing.is_some(),
        "no model",
    );

    update(&mut app, key(KeyCode::F(4)));
    let cmds = update(&mut app, key(KeyCode::Char('b')));
    pump(
        &mut app,
        &mut jobs,
        cmds,
        |a| a.golden.job.is_none() && a.golden.summary.is_some(),
        "the golden build",
    );
    assert_eq!(app.golden.summary.as_ref().unwrap().parts, 6);
    update(&mut app, key(KeyCode::Esc));

    // Virtual part with a dent: FAIL, views rendered, report exported.
    update(&mut app, key(KeyCode::F(3)));
    update(&mut app, key(KeyCode::F(3)));
    assert_eq!(app.defect, Some(DefectKind::Dent));
    let cmds = type_and_enter(&mut app, "J-1");
    let is_result = |a: &App| matches!(a.phase, Phase::Result(_));
    pump(&mut app, &mut jobs, cmds, is_result, "the first verdict");
    let has_views = |a: &App| matches!(&a.phase, Phase::Result(r) if r.views.is_some() || r.view_error.is_some());
    pump(&mut app, &mut jobs, vec![], has_views, "the views");
    {
        let Phase::Result(r) = &app.phase else {
            unreachable!()
        };
        assert!(
            !r.outcome.pass,
            "a dented part fails: {:?}",
            r.outcome.defects
        );
        assert_eq!(r.view_error, None);
        let v = r.views.as_ref().unwrap();
        assert!(
            v.golden.width > 0
                && v.difference.rgb.len() == (v.difference.width * v.difference.height) as usize
        );
        assert!(
            !r.outcome.defects[0].response.is_empty(),
            "angular response"
        );
    }
    let cmds = update(&mut app, key(KeyCode::F(6)));
    let reported = |a: &App| matches!(&a.phase, Phase::Result(r) if matches!(r.report, Some(ReportState::Done(_)) | Some(ReportState::Failed(_))));
    pump(&mut app, &mut jobs, cmds, reported, "the report");
    let Phase::Result(r) = &app.phase else {
        unreachable!()
    };
    let Some(ReportState::Done(index)) = &r.report else {
        panic!("report failed: {:?}", r.report)
    };
    assert!(index.is_file(), "{} exists", index.display());

    // A good part from a capture folder (written by the CLI's virtual rig).
    let capture = paths.capture_dir("F-1");
    let out = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
        .args(["scan", "--profile", "quick", "--part", "F-1", "--seed", "7"])
        .arg("--keep-captures")
        .arg(&capture)
        .arg("--out")
        .arg(dir.path().join("cli.abtf"))
        .output()
        .unwrap();
    assert!(out.status.success(), "scan --keep-captures: {out:?}");
    update(&mut app, key(KeyCode::F(8)));
    let cmds = type_and_enter(&mut app, "F-1");
    let second = |a: &App| a.run.count == 2 || matches!(a.phase, Phase::Idle);
    pump(&mut app, &mut jobs, cmds, second, "the second verdict");
    let Phase::Result(r) = &app.phase else {
        panic!("capture-folder inspection failed: {:?}", app.status)
    };
    assert!(
        r.outcome.pass,
        "a good part passes: {:?}",
        r.outcome.defects
    );
    assert_eq!((app.run.count, app.run.passed, app.run.failed), (2, 1, 1));

    // A missing capture folder is a clear message, and the station goes on.
    let cmds = type_and_enter(&mut app, "NOPE-1");
    pump(
        &mut app,
        &mut jobs,
        cmds,
        |a| matches!(a.phase, Phase::Idle),
        "the error",
    );
    let (_, msg) = app.status.clone().unwrap();
    assert!(msg.contains("NOPE-1") && msg.contains("inbox"), "{msg}");

    jobs.shutdown();
    let h = abtf_inspect::history::History::open(&paths.db).unwrap();
    let rows = h.list(&Default::default()).unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows[1].part_id, "J-1");
    assert_eq!(rows[1].verdict, "fail");
    assert!(rows[1].report_path.ends_with("index.html"), "{:?}", rows[1]);
    assert_eq!(
        (rows[0].part_id.as_str(), rows[0].verdict.as_str()),
        ("F-1", "pass")
    );
}

#[test]
fn jobs_build_golden_from_capture_folders() {
    use crossterm::event::KeyCode;
    let dir = tempfile::tempdir().unwrap();
    let paths = StationPaths::new(dir.path().join("reports"));
    let mut jobs = Jobs::new(paths.clone());
    let mut app = App::new(paths.clone());
    app.profile = 1; // quick
    update(&mut app, key(KeyCode::F(8)));
    update(&mut app, key(KeyCode::F(4)));
    // An empty inbox: a message naming it, nothing built.
    let cmds = update(&mut app, key(KeyCode::Char('b')));
    pump(
        &mut app,
        &mut jobs,
        cmds,
        |a| a.golden.job.is_none() && a.status.is_some(),
        "the empty-inbox error",
    );
    let (_, msg) = app.status.clone().unwrap();
    assert!(msg.contains("golden-inbox"), "{msg}");
    assert!(!paths.golden_dir("quick").exists());
    // Three good parts written by the CLI's virtual rig as capture folders.
    for (k, part) in ["G-A", "G-B", "G-C"].iter().enumerate() {
        let out = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
            .args(["scan", "--profile", "quick", "--part", part])
            .args(["--seed", &(11 + k).to_string()])
            .arg("--keep-captures")
            .arg(paths.golden_inbox.join(part))
            .arg("--out")
            .arg(dir.path().join(format!("{part}.abtf")))
            .output()
            .unwrap();
        assert!(out.status.success(), "scan --keep-captures: {out:?}");
    }
    let cmds = update(&mut app, key(KeyCode::Char('b')));
    pump(
        &mut app,
        &mut jobs,
        cmds,
        |a| a.golden.job.is_none() && a.golden.summary.is_some(),
        "the golden build from folders",
    );
    let g = app.golden.summary.clone().unwrap();
    assert_eq!(g.parts, 3, "{g:?}");
    for part in ["G-A", "G-B", "G-C"] {
        assert!(
            g.part_ids.iter().any(|p| p == part),
            "{part} in {:?}",
            g.part_ids
        );
    }
    jobs.shutdown();
}

/// A station profile `rig-a`: quick with a `[rig.command]` driving the fake
/// rig (`tests/tools/fake-rig.sh`), whose captures are the frames of the
/// capture folder `source`.
/// Scans a good quick-profile virtual part (ABTF into `dir`), keeping its
/// captures as the capture folder `caps`.
fn scan_keeping_captures(dir: &Path, part: &str, seed: u64, caps: &Path) {
    let out = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
        .args(["scan", "--profile", "quick", "--part", part])
        .args(["--seed", &seed.to_string()])
        .arg("--keep-captures")
        .arg(caps)
        .arg("--out")
        .arg(dir.join(format!("{part}.abtf")))
        .output()
        .unwrap();
    assert!(out.status.success(), "scan --keep-captures: {out:?}");
}

/// Presses B on the golden screen and runs the build to its end (a model,
/// or a "not built" message).
fn build_golden_with_b(app: &mut App, jobs: &mut Jobs) {
    use crossterm::event::KeyCode;
    let cmds = update(app, key(KeyCode::Char('b')));
    pump(
        app,
        jobs,
        cmds,
        |a| {
            a.golden.job.is_none()
                && (a.golden.summary.is_some()
                    || a.status
                        .as_ref()
                        .is_some_and(|(_, m)| m.contains("not built")))
        },
        "the golden build",
    );
}

fn write_fake_rig_profile(paths: &StationPaths, dir: &Path, source: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/tools/fake-rig.sh");
    let state = dir.join("rig-state");
    std::fs::create_dir_all(&state).unwrap();
    let pre = format!(
        "\"env\", \"FAKE_RIG_DIR={}\", \"FAKE_RIG_SOURCE={}\", \"FAKE_RIG_LEDS=10\", \"sh\", {:?}",
        state.display(),
        source.display(),
        script.display().to_string()
    );
    let quick =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/quick.toml"))
            .unwrap();
    std::fs::create_dir_all(&paths.profiles_dir).unwrap();
    std::fs::write(
        paths.profiles_dir.join("rig-a.toml"),
        format!(
            "{quick}\n[rig.command]\ntimeout_s = 30.0\nretries = 0\n\
             setup = [{pre}, \"setup\"]\n\
             select_led = [{pre}, \"led\", \"{{led}}\"]\n\
             rotate = [{pre}, \"rotate\", \"{{rotary}}\", \"{{rotary_deg}}\"]\n\
             capture = [{pre}, \"capture\", \"{{out}}\"]\n"
        ),
    )
    .unwrap();
}

#[test]
fn jobs_inspect_a_part_on_the_command_rig() {
    use crossterm::event::KeyCode;
    let dir = tempfile::tempdir().unwrap();
    let paths = StationPaths::new(dir.path().join("reports"));
    let scan =
        |part: &str, seed: u64, caps: &Path| scan_keeping_captures(dir.path(), part, seed, caps);
    // What the fake hardware rig "captures": a good virtual part's frames.
    let source = dir.path().join("source");
    scan("SRC-1", 4, &source);
    for (k, part) in ["G-A", "G-B"].iter().enumerate() {
        scan(part, 20 + k as u64, &paths.golden_inbox.join(part));
    }
    write_fake_rig_profile(&paths, dir.path(), &source);
    let mut jobs = Jobs::new(paths.clone());
    let mut app = App::new(paths.clone());
    app.profiles = abtf_inspect::tui::app::StationProfile::discover(&paths.profiles_dir);
    app.profile = app.profiles.iter().position(|p| p.name == "rig-a").unwrap();
    update(&mut app, key(KeyCode::F(8)));
    update(&mut app, key(KeyCode::F(8)));
    assert_eq!(app.rig, abtf_inspect::tui::app::Rig::Command);
    update(&mut app, key(KeyCode::F(4)));
    app.status = None;
    build_golden_with_b(&mut app, &mut jobs);
    assert_eq!(
        app.golden.summary.as_ref().map(|g| g.parts),
        Some(2),
        "{:?}",
        app.status
    );
    update(&mut app, key(KeyCode::Esc));
    app.status = None;
    let cmds = type_and_enter(&mut app, "H-1");
    pump(
        &mut app,
        &mut jobs,
        cmds,
        |a| {
            matches!(a.phase, Phase::Result(_) | Phase::Idle)
                && a.run.count + usize::from(a.status.is_some()) > 0
        },
        "the hardware-rig verdict",
    );
    assert!(
        matches!(app.phase, Phase::Result(_)),
        "inspection failed: {:?}",
        app.status
    );
    let captures: Vec<_> = std::fs::read_dir(paths.work_dir.join("captures"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(captures.len(), 1, "{captures:?}");
    let frames = std::fs::read_dir(&captures[0])
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.file_name().to_string_lossy().starts_with("frame_"))
        })
        .count();
    assert_eq!(frames, 80, "every situation captured once");
    jobs.shutdown();
}

#[test]
fn cancelled_scan_leaves_no_file() {
    use abtf_inspect::build::{BuildOptions, build_abtf};
    use std::sync::atomic::{AtomicBool, Ordering};
    let profile = abtf_inspect::profile::Profile::resolve("quick").unwrap();
    let sim = abtf_inspect::rig::sim::SimRig::new(&profile, "C-1", 1, vec![]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.abtf");
    let cancel = AtomicBool::new(false);
    let (tx, rx) = std::sync::mpsc::channel();
    let r = std::thread::scope(|s| {
        let h = s.spawn(|| {
            let src = ProgressSource::new(&sim, &cancel, tx);
            build_abtf(&src, &BuildOptions::default(), &out)
        });
        // Cancel as soon as the first frame is in.
        if let Ok(JobMsg::ScanProgress { .. }) = rx.recv() {
            cancel.store(true, Ordering::SeqCst);
        }
        h.join().unwrap()
    });
    let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
    match r {
        Err(e) => {
            assert!(e.to_string().contains("cancelled"), "{e}");
            assert!(left.is_empty(), "nothing half-written: {left:?}");
        }
        // All 80 frames may already have been in flight on a fast machine.
        Ok(_) => assert!(out.is_file()),
    }
}

#[test]
fn jobs_capture_good_parts_on_the_command_rig_then_build_from_them() {
    // The hardware-rig golden flow: place a good part, C, swap, C, then B.
    use crossterm::event::KeyCode;
    let dir = tempfile::tempdir().unwrap();
    let paths = StationPaths::new(dir.path().join("reports"));
    let source = dir.path().join("source");
    scan_keeping_captures(dir.path(), "SRC-1", 4, &source);
    write_fake_rig_profile(&paths, dir.path(), &source);
    let mut jobs = Jobs::new(paths.clone());
    let mut app = App::new(paths.clone());
    app.profiles = abtf_inspect::tui::app::StationProfile::discover(&paths.profiles_dir);
    app.profile = app.profiles.iter().position(|p| p.name == "rig-a").unwrap();
    update(&mut app, key(KeyCode::F(4)));
    // C needs the hardware rig.
    app.status = None;
    assert!(update(&mut app, key(KeyCode::Char('c'))).is_empty());
    assert!(
        app.status
            .as_ref()
            .is_some_and(|(_, m)| m.contains("hardware rig")),
        "{:?}",
        app.status
    );
    update(&mut app, key(KeyCode::Esc));
    update(&mut app, key(KeyCode::F(8)));
    update(&mut app, key(KeyCode::F(8)));
    assert_eq!(app.rig, abtf_inspect::tui::app::Rig::Command);
    update(&mut app, key(KeyCode::F(4)));
    for k in 1..=2 {
        app.status = None;
        let cmds = update(&mut app, key(KeyCode::Char('c')));
        assert_eq!(cmds.len(), 1, "C starts a capture");
        pump(
            &mut app,
            &mut jobs,
            cmds,
            |a| a.golden.job.is_none() && a.status.is_some(),
            "a good part's capture",
        );
        let (_, msg) = app.status.clone().unwrap();
        assert!(
            msg.contains(&format!("GOOD-00{k} captured ({k} in")),
            "capture {k}: {msg}"
        );
        assert!(
            paths
                .golden_inbox
                .join(format!("GOOD-00{k}/capture.csv"))
                .is_file()
        );
    }
    // No partial folder is left, and B builds from the two captured parts.
    let leftovers: Vec<_> = std::fs::read_dir(&paths.golden_inbox)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with('.'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    app.status = None;
    build_golden_with_b(&mut app, &mut jobs);
    let g = app.golden.summary.as_ref().expect("golden model");
    assert_eq!(g.parts, 2, "{:?}", app.status);
    assert_eq!(g.part_ids, ["GOOD-001", "GOOD-002"], "{:?}", app.status);
}
