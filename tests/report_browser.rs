//! The report in a real browser: headless Chromium (Debian package
//! `chromium`) opens `index.html` from disk with no network, the page's
//! self-test (`#selftest`) moves the viewer's light and reads the canvas back
//! with `gl.readPixels`, and computes interpolation weights that are compared
//! here with `lighting::Grid::weights`. WebGL2 runs on SwiftShader
//! (`--use-angle=swiftshader --enable-unsafe-swiftshader`: `--disable-gpu`
//! alone leaves no WebGL).
//!
//! Without Chromium the tests print a notice and pass, unless
//! `ABTF_REQUIRE_BROWSER=1` (CI), where they fail.
//!
//! Artifacts (kept for a person to look at): `target/tmp/report_browser/`
//! holds the report, `screenshot.png`, the dumped DOM and Chromium's log.

mod common;

use abtf_inspect::inspect::{CompareOptions, compare};
use abtf_inspect::lighting::Grid;
use abtf_inspect::profile::Profile;
use abtf_inspect::report::{ReportOptions, write_report};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// The Chromium binary, or `None` (after a notice) when there is none and
/// the environment does not require one.
fn chromium() -> Option<PathBuf> {
    let names = ["chromium", "chromium-browser", "google-chrome"];
    let found = std::env::var_os("ABTF_CHROMIUM")
        .map(PathBuf::from)
        .filter(|p| p.is_file())
        .or_else(|| {
            let path = std::env::var_os("PATH")?;
            std::env::split_paths(&path)
                .flat_map(|d| names.iter().map(move |n| d.join(n)))
                .find(|p| p.is_file())
        });
    if found.is_none() {
        if std::env::var("ABTF_REQUIRE_BROWSER").as_deref() == Ok("1") {
            panic!(
                "ABTF_REQUIRE_BROWSER=1 but no chromium on PATH (install the Debian package `chromium`)"
            );
        }
        eprintln!(
            "notice: no chromium on PATH; skipping the browser test (set ABTF_REQUIRE_BROWSER=1 to fail instead)"
        );
    }
    found
}

fn artifacts() -> PathBuf {
    Path::new(env!("CARGO_TARGET_TMPDIR")).join("report_browser")
}

struct Fixture {
    _dir: tempfile::TempDir,
    /// The report folder (under `artifacts()/reports/`).
    report: PathBuf,
    grid: Grid,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();

/// A golden model of three good parts, a damaged part compared against it,
/// and its report, written once per test binary.
fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let profile = Profile::builtin("quick").expect("quick");
        let golden = common::golden_of_good_parts(dir.path(), &profile, 3, 1000);
        let sample = common::scan_virtual(
            dir.path(),
            &profile,
            "DAMAGED-1",
            "DAMAGED-1",
            101,
            &[
                "scratch:x=40,y=40,length=40,angle=30,width=1.5",
                "dent:x=90,y=88,radius=6",
            ],
        );
        let cmp = dir.path().join("compare");
        compare(
            &golden,
            &sample,
            &profile,
            &cmp,
            &CompareOptions::from_profile(&profile),
        )
        .expect("compare");
        let reports = artifacts().join("reports");
        let _ = std::fs::remove_dir_all(&reports);
        let r = write_report(
            &cmp,
            Some(&reports.join("damaged")),
            &ReportOptions::default(),
        )
        .expect("report");
        assert!(r.warnings.is_empty(), "report warnings: {:?}", r.warnings);
        let reader = abtf_inspect::abtf::AbtfReader::open(&golden.join("mean.abtf")).expect("mean");
        let grid = reader.header().situations.grid().cloned().expect("grid");
        Fixture {
            _dir: dir,
            report: r.dir,
            grid,
        }
    })
}

/// Run headless Chromium on `url` with `extra` flags; returns (stdout,
/// stderr). Fails the test after 120 s.
fn run_chromium(bin: &Path, extra: &[String], url: &str) -> (String, String) {
    let profile = tempfile::tempdir().expect("profile dir");
    let mut args: Vec<String> = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--enable-logging=stderr",
        "--v=0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    args.push(format!("--user-data-dir={}", profile.path().display()));
    args.extend(extra.iter().cloned());
    args.push(url.to_string());
    let out_path = profile.path().join("stdout.txt");
    let err_path = profile.path().join("stderr.txt");
    let mut child = Command::new(bin)
        .args(&args)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).expect("stdout file"))
        .stderr(std::fs::File::create(&err_path).expect("stderr file"))
        .spawn()
        .expect("start chromium");
    let start = Instant::now();
    loop {
        match child.try_wait().expect("wait") {
            Some(_) => break,
            None if start.elapsed() > Duration::from_secs(120) => {
                let _ = child.kill();
                let _ = child.wait();
                panic!("chromium did not finish within 120 s: {args:?}");
            }
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    }
    (
        std::fs::read_to_string(&out_path).unwrap_or_default(),
        std::fs::read_to_string(&err_path).unwrap_or_default(),
    )
}

/// Console messages in Chromium's log, less WebGL's performance notes
/// ("GPU stall due to ReadPixels": the self-test reads the canvas back on
/// purpose; not an error of the page).
fn console_messages(stderr: &str) -> Vec<String> {
    stderr
        .lines()
        .filter(|l| l.contains(":CONSOLE"))
        .filter(|l| !l.contains("GL Driver Message (OpenGL, Performance"))
        .map(str::to_string)
        .collect()
}

fn unescape(s: &str) -> String {
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&#39;", "'")
        .replace("&amp;", "&")
}

/// The text of `<pre id="ID" ...>TEXT</pre>` in a dumped DOM.
fn pre_text(dom: &str, id: &str) -> Option<String> {
    let start = dom.find(&format!("<pre id=\"{id}\""))?;
    let rest = &dom[start..];
    let open = rest.find('>')? + 1;
    let close = rest.find("</pre>")?;
    Some(unescape(&rest[open..close]))
}

fn file_url(p: &Path) -> String {
    let abs = std::fs::canonicalize(p).expect("canonical path");
    format!("file://{}", abs.display())
}

fn dense(grid: &Grid, idx: &[u32; 4], w: &[f64; 4], pole: f64) -> Vec<f64> {
    let gw = abtf_inspect::lighting::GridWeights {
        idx: *idx,
        w: *w,
        pole,
    };
    let mut d = vec![0.0; grid.len()];
    gw.accumulate(grid, &mut d);
    d
}

#[test]
fn report_loads_without_errors_and_the_viewer_relights_with_the_shared_weights() {
    let Some(bin) = chromium() else { return };
    let f = fixture();
    let url = format!("{}#selftest", file_url(&f.report.join("index.html")));
    let (dom, log) = run_chromium(
        &bin,
        &["--virtual-time-budget=15000".into(), "--dump-dom".into()],
        &url,
    );
    std::fs::write(artifacts().join("dom.html"), &dom).expect("write dom");
    std::fs::write(artifacts().join("chromium-selftest.log"), &log).expect("write log");
    let text = pre_text(&dom, "selftest").unwrap_or_else(|| {
        panic!(
            "no #selftest in the dumped DOM (log: {})",
            artifacts().display()
        )
    });
    let st: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("#selftest is not JSON ({e}): {text:.300}"));
    let errors = st["errors"].as_array().cloned().unwrap_or_default();
    assert!(errors.is_empty(), "errors recorded by the page: {errors:?}");
    let captured = pre_text(&dom, "report-errors").unwrap_or_default();
    assert_eq!(captured.trim(), "[]", "errors recorded by the page's trap");
    let console = console_messages(&log);
    assert!(console.is_empty(), "console messages: {console:#?}");
    assert_eq!(st["webgl2"], true, "no WebGL2: {st}");
    assert_eq!(st["gl_error"], 0, "gl.getError after drawing: {st}");

    // The canvas changes when the light moves: most pixels, and the golden
    // panel's mean brightness.
    let changed = st["changed_px"].as_u64().unwrap_or(0);
    let total = st["total_px"].as_u64().unwrap_or(1);
    assert!(
        changed * 4 > total,
        "only {changed} of {total} canvas pixels changed between lights {} and {}",
        st["light_a"],
        st["light_b"]
    );
    let (ma, mb) = (
        st["mean_a"][0].as_f64().unwrap_or(0.0),
        st["mean_b"][0].as_f64().unwrap_or(0.0),
    );
    assert!(
        ma > 5.0 && ma < 250.0,
        "golden panel mean {ma} at light A: black or saturated"
    );
    assert!(
        (ma - mb).abs() > 1.0,
        "golden panel mean {ma} vs {mb}: the light did not change it"
    );
    // The shader agrees with the page's CPU transcription to a level or two
    // of 8-bit sRGB (float precision of the GPU against f64).
    let cpu_diff = st["cpu_max_diff"].as_f64().unwrap_or(f64::INFINITY);
    assert!(
        cpu_diff <= 3.0,
        "golden panel differs from the CPU reference by {cpu_diff} levels over {} pixels",
        st["cpu_checked_px"]
    );

    // The page's weights are lighting::Grid::weights.
    let cases = st["weights"].as_array().cloned().unwrap_or_default();
    assert!(cases.len() > 300, "only {} weight cases", cases.len());
    let g = &f.grid;
    for c in &cases {
        let v: Vec<f64> = c
            .as_array()
            .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
            .unwrap_or_default();
        assert_eq!(v.len(), 11, "case {c}");
        let (theta, phi) = (v[0], v[1]);
        let idx = [v[2] as u32, v[3] as u32, v[4] as u32, v[5] as u32];
        let js = dense(g, &idx, &[v[6], v[7], v[8], v[9]], v[10]);
        let rust_w = g.weights(theta, phi);
        let rust = dense(g, &rust_w.idx, &rust_w.w, rust_w.pole);
        for (k, (a, b)) in js.iter().zip(&rust).enumerate() {
            assert!(
                (a - b).abs() <= 1e-12,
                "θ {theta} φ {phi}: situation {k} has weight {a} in the page, {b} in Rust ({rust_w:?})"
            );
        }
        assert!(
            (v[10] - rust_w.pole).abs() <= 1e-12,
            "θ {theta} φ {phi}: pole {} vs {}",
            v[10],
            rust_w.pole
        );
    }

    // A screenshot of the whole page as it opens (the viewer at the first
    // defect's light), kept for a person to look at.
    let shot = artifacts().join("screenshot.png");
    let _ = std::fs::remove_file(&shot);
    let (_, log) = run_chromium(
        &bin,
        &[
            "--virtual-time-budget=15000".into(),
            "--window-size=1280,5400".into(),
            format!("--screenshot={}", shot.display()),
        ],
        &file_url(&f.report.join("index.html")),
    );
    std::fs::write(artifacts().join("chromium-screenshot.log"), &log).expect("write log");
    let console = console_messages(&log);
    assert!(console.is_empty(), "console messages: {console:#?}");
    let img = image::open(&shot).unwrap_or_else(|e| panic!("{}: {e}", shot.display()));
    assert!(
        img.width() >= 1000 && img.height() >= 2000,
        "screenshot {}x{}",
        img.width(),
        img.height()
    );
    // The verdict banner (failed part: red) is at the top.
    let px = img.to_rgb8().get_pixel(5, 5).0;
    assert!(
        px[0] > 150 && px[1] < 80,
        "banner pixel {px:?} is not the fail red"
    );
    println!("screenshot: {}", shot.display());
}

/// The report's first screen at 1400 × 900 holds the defects table (issue
/// 16, item 4): verdict, the part overview and the table, details below.
#[test]
fn the_defects_table_starts_on_the_first_screen() {
    let Some(bin) = chromium() else { return };
    let f = fixture();
    let url = format!("{}#layout", file_url(&f.report.join("index.html")));
    let (dom, log) = run_chromium(
        &bin,
        &[
            "--virtual-time-budget=5000".into(),
            "--window-size=1400,900".into(),
            "--dump-dom".into(),
        ],
        &url,
    );
    let text = pre_text(&dom, "layout")
        .unwrap_or_else(|| panic!("no #layout in the dumped DOM; log:\n{log:.2000}"));
    let v: serde_json::Value = serde_json::from_str(&text).expect("layout JSON");
    assert_eq!(v["width"].as_f64(), Some(1400.0), "{v}");
    let top = v["defects_top"].as_f64().expect("a defects table");
    assert!(
        top < 900.0,
        "the defects table starts at {top} px: below the first screen"
    );
    // Rules are in words, with units.
    let page = std::fs::read_to_string(f.report.join("index.html")).expect("page");
    assert!(
        page.contains("found, none allowed") || page.contains("allowed"),
        "rules in words"
    );
    assert!(page.contains("position x, y (mm)") && page.contains("score × threshold"));
}

#[test]
fn batch_index_loads_without_errors() {
    let Some(bin) = chromium() else { return };
    let f = fixture();
    let index = f.report.parent().expect("reports").join("index.html");
    let (dom, log) = run_chromium(
        &bin,
        &["--virtual-time-budget=3000".into(), "--dump-dom".into()],
        &file_url(&index),
    );
    assert!(dom.contains("DAMAGED-1"), "the index lists the report");
    assert!(
        dom.contains("href=\"damaged/index.html\""),
        "relative link to the report"
    );
    let console = console_messages(&log);
    assert!(console.is_empty(), "console messages: {console:#?}");
}

/// Runs the binary; panics with its stderr when it fails.
fn cli(args: &[&std::ffi::OsStr]) {
    let o = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
        .args(args)
        .output()
        .expect("run abtf-inspect");
    assert!(
        o.status.success(),
        "abtf-inspect {args:?}: {}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn the_viewer_relights_a_scattered_dome_capture_with_the_shared_weights() {
    // Real photographs under 12 scattered lights (samples/psm-cat): build,
    // a one-part golden model, compare, report, all through the command line.
    let Some(bin) = chromium() else { return };
    let dir = tempfile::tempdir().expect("temp dir");
    let d = dir.path();
    let cat = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/psm-cat");
    let os = |s: &str| std::ffi::OsString::from(s);
    let abtf = d.join("cat.abtf");
    cli(&[
        os("build").as_ref(),
        cat.as_os_str(),
        os("--out").as_ref(),
        abtf.as_os_str(),
    ]);
    let golden = d.join("golden");
    cli(&[
        os("golden").as_ref(),
        os("--profile").as_ref(),
        os("quick").as_ref(),
        os("--out").as_ref(),
        golden.as_os_str(),
        abtf.as_os_str(),
    ]);
    let cmp = d.join("compare");
    cli(&[
        os("compare").as_ref(),
        os("--profile").as_ref(),
        os("quick").as_ref(),
        os("--golden").as_ref(),
        golden.as_os_str(),
        os("--sample").as_ref(),
        abtf.as_os_str(),
        os("--out").as_ref(),
        cmp.as_os_str(),
    ]);
    let report = artifacts().join("reports").join("scattered");
    let _ = std::fs::remove_dir_all(&report);
    cli(&[
        os("report").as_ref(),
        os("--compare").as_ref(),
        cmp.as_os_str(),
        os("--out").as_ref(),
        report.as_os_str(),
    ]);
    assert!(
        report.join("viewer-data.js").is_file(),
        "no relighting viewer for the scattered table"
    );

    let url = format!("{}#selftest", file_url(&report.join("index.html")));
    let (dom, log) = run_chromium(
        &bin,
        &["--virtual-time-budget=15000".into(), "--dump-dom".into()],
        &url,
    );
    std::fs::write(artifacts().join("chromium-scattered.log"), &log).expect("write log");
    let text = pre_text(&dom, "selftest").expect("no #selftest in the dumped DOM");
    let st: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("#selftest is not JSON ({e}): {text:.300}"));
    assert_eq!(st["scattered"], true, "{st:.300}");
    assert_eq!(st["ok"], true, "self-test failed: {st:.600}");
    let console = console_messages(&log);
    assert!(console.is_empty(), "console messages: {console:#?}");
    let changed = st["changed_px"].as_u64().unwrap_or(0);
    let total = st["total_px"].as_u64().unwrap_or(1);
    assert!(
        changed * 10 > total,
        "only {changed} of {total} canvas pixels changed between lights {} and {}",
        st["light_a"],
        st["light_b"]
    );
    assert!(
        st["cpu_max_diff"].as_f64().unwrap_or(f64::INFINITY) <= 3.0,
        "golden panel against the CPU transcription: {st:.600}"
    );

    // The page's weights are lighting::SituationTable::weights.
    let table = abtf_inspect::abtf::AbtfReader::open(&golden.join("mean.abtf"))
        .expect("mean")
        .header()
        .situations
        .clone();
    assert!(table.grid().is_none(), "psm-cat should be scattered");
    let n = table.situations().len();
    let cases = st["weights_scattered"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    assert!(cases.len() > 250, "only {} weight cases", cases.len());
    let mut outside = 0;
    for c in &cases {
        let v: Vec<f64> = c
            .as_array()
            .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(f64::NAN)).collect())
            .unwrap_or_default();
        let (theta, phi) = (v[0], v[1]);
        let mut js = vec![0.0; n];
        for pair in v[2..].chunks(2) {
            js[pair[0] as usize] += pair[1];
        }
        let mut rust = vec![0.0; n];
        let dir = abtf_inspect::lighting::dir_from_angles(theta, phi);
        for (i, w) in table.weights(dir).expect("weights") {
            rust[i] += w;
        }
        if rust.iter().filter(|w| **w > 0.0).count() <= 2 {
            outside += 1;
        }
        for (k, (a, b)) in js.iter().zip(&rust).enumerate() {
            assert!(
                (a - b).abs() <= 1e-9,
                "θ {theta} φ {phi}: situation {k} has weight {a} in the page, {b} in Rust"
            );
        }
    }
    // The cases cover the hull's outside (nearest-edge rule) as well as inside.
    assert!(
        outside > 20 && outside < cases.len() - 20,
        "{outside} of {} cases outside",
        cases.len()
    );
}
