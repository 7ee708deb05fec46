//! `abtf-inspect report` end to end on the virtual rig (quick profile:
//! 80 situations, 128² px): a golden model of three good parts, built once
//! per test binary, and damaged parts compared against it, among them parts
//! whose ids try to inject markup or climb out of the reports folder.
//! The browser half (headless Chromium) is `tests/report_browser.rs`.

mod common;

use abtf_inspect::abtf::AbtfReader;
use abtf_inspect::golden::GoldenModel;
use abtf_inspect::inspect::{CompareOptions, compare};
use abtf_inspect::profile::{Profile, Resample};
use abtf_inspect::report::{CompareFolder, ReportOptions, ViewerData, ViewerOptions, write_report};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

struct Fixture {
    dir: tempfile::TempDir,
    profile: Profile,
    golden: PathBuf,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();

fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        // Identical parts: a good part passes (how good parts differ is
        // `eval`'s measurement).
        let profile = common::quick_identical_parts();
        let golden = common::golden_of_good_parts(dir.path(), &profile, 3, 1000);
        Fixture {
            dir,
            profile,
            golden,
        }
    })
}

const DAMAGE: [&str; 2] = [
    "scratch:x=40,y=40,length=40,angle=30,width=1.5",
    "dent:x=90,y=88,radius=6",
];

/// Scan part `id` with the demo's damage and compare it; returns the
/// compare folder (named by `tag`, not by the id).
fn compared(tag: &str, id: &str, seed: u64, damaged: bool) -> PathBuf {
    let f = fixture();
    let defects: &[&str] = if damaged { &DAMAGE } else { &[] };
    let sample = common::scan_virtual(f.dir.path(), &f.profile, id, tag, seed, defects);
    let out = f.dir.path().join(format!("compare-{tag}"));
    compare(
        &f.golden,
        &sample,
        &f.profile,
        &out,
        &CompareOptions::from_profile(&f.profile),
    )
    .expect("compare");
    out
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
}

fn run_report(cwd: &Path, args: &[&str]) -> String {
    let out = bin()
        .current_dir(cwd)
        .arg("report")
        .args(args)
        .output()
        .expect("run");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "report {args:?} failed ({:?}): {text}",
        out.status
    );
    text
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

/// Every `src="..."` and `href="..."` value of a page.
fn references(page: &str) -> Vec<String> {
    let mut out = Vec::new();
    for attr in ["src=\"", "href=\""] {
        let mut rest = page;
        while let Some(i) = rest.find(attr) {
            rest = &rest[i + attr.len()..];
            if let Some(j) = rest.find('"') {
                out.push(rest[..j].to_string());
                rest = &rest[j..];
            }
        }
    }
    out
}

/// No reference leaves the disk, and each one names an existing file.
fn assert_local_references(page_path: &Path) {
    let page = std::fs::read_to_string(page_path).expect("page");
    let dir = page_path.parent().expect("parent");
    for r in references(&page) {
        assert!(
            !r.contains("://") && !r.starts_with("//"),
            "{}: network reference {r:?}",
            page_path.display()
        );
        if r.starts_with('#') {
            continue;
        }
        let file = r.split('#').next().unwrap_or("");
        let target = dir.join(file);
        assert!(
            target.is_file(),
            "{}: {r:?} does not exist",
            page_path.display()
        );
    }
}

#[test]
fn report_of_a_damaged_part_shows_every_section() {
    let cmp = compared("damaged", "DAMAGED-1", 101, true);
    let root = tempfile::tempdir().expect("temp dir");
    let out = root.path().join("reports/r1");
    let index_dir = root.path().join("reports");
    let text = run_report(
        root.path(),
        &[
            "--compare",
            s(&cmp),
            "--out",
            s(&out),
            "--index",
            s(&index_dir),
        ],
    );
    assert!(text.contains("index.html"), "{text}");

    let page = std::fs::read_to_string(out.join("index.html")).expect("index.html");
    for needle in [
        "class=\"banner fail\"",
        "id=\"inspection\"",
        "id=\"registration\"",
        "id=\"rules\"",
        "max_defect_count",
        "<tr class=\"failed\">",
        "id=\"defects\"",
        "id=\"overview\"",
        "id=\"viewer\"",
        "<canvas id=\"gl\"",
        "id=\"scores\"",
        "Anomaly score per pixel",
        "DAMAGED-1",
    ] {
        assert!(page.contains(needle), "index.html lacks {needle:?}");
    }
    let folder = CompareFolder::read(&cmp).expect("compare folder");
    assert!(!folder.defects.is_empty(), "the damaged part has defects");
    for d in &folder.defects {
        assert!(
            page.contains(&format!("id=\"defect-{}\"", d.id)),
            "no row for defect {}",
            d.id
        );
        assert!(
            page.contains(&format!("id=\"detail-{}\"", d.id)),
            "no detail for defect {}",
            d.id
        );
        for kind in ["golden", "sample", "heat"] {
            let p = out.join(format!("img/defect-{}-{kind}.png", d.id));
            assert!(p.is_file(), "missing {}", p.display());
        }
    }
    // One heat grid per defect plus the per-situation grid, and the histogram.
    assert!(page.matches("<svg").count() >= folder.defects.len() + 2);
    assert!(out.join("img/overview-1-golden.png").is_file());
    assert!(out.join("img/overview-1-difference.png").is_file());
    // The CSV files are the compare folder's, byte for byte.
    for name in ["defects.csv", "situations.csv", "summary.json"] {
        assert_eq!(
            std::fs::read(cmp.join(name)).expect("source"),
            std::fs::read(out.join(name)).expect("copy"),
            "{name} differs from the compare folder's"
        );
    }
    for d in &folder.defects {
        assert!(out.join(format!("defects/{}.csv", d.id)).is_file());
    }
    assert_local_references(&out.join("index.html"));
    // The batch index beside the report lists it.
    let index = std::fs::read_to_string(root.path().join("reports/index.csv")).expect("index.csv");
    assert!(
        index.starts_with(
            "part_id,time_utc,verdict,defect_count,report,golden_version,classes,thumbnail\n"
        ),
        "{index}"
    );
    assert!(
        index.contains("DAMAGED-1,") && index.contains(",fail,") && index.contains("r1/index.html"),
        "{index}"
    );
    assert_local_references(&root.path().join("reports/index.html"));
    let manifest: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("report.json")).expect("report.json"),
    )
    .expect("json");
    assert_eq!(manifest["verdict"], "fail");
    assert_eq!(
        manifest["warnings"].as_array().map(Vec::len),
        Some(0),
        "{manifest}"
    );
}

#[test]
fn hostile_part_ids_neither_inject_markup_nor_leave_the_reports_folder() {
    let root = tempfile::tempdir().expect("temp dir");
    for (tag, id) in [
        ("xss", "<script>alert(1)</script>"),
        ("climb", "../../etc/x"),
    ] {
        let cmp = compared(tag, id, 201, true);
        // Default folder: reports/<UTC>_<sanitized id>/ under the working directory.
        run_report(root.path(), &["--compare", s(&cmp)]);
    }
    let reports = root.path().join("reports");
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&reports)
        .expect("reports folder")
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert_eq!(
        dirs.len(),
        2,
        "one folder per report inside reports/: {dirs:?}"
    );
    // Nothing was written beside or above the reports folder.
    let mut top: Vec<String> = std::fs::read_dir(root.path())
        .expect("root")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    top.sort();
    assert_eq!(top, vec!["reports".to_string()], "files outside reports/");
    for d in &dirs {
        let name = d.file_name().expect("name").to_string_lossy().into_owned();
        assert!(
            !name.starts_with('.') && !name.contains('/') && !name.contains('<'),
            "folder name {name:?}"
        );
        assert!(d.starts_with(&reports) && d.parent() == Some(reports.as_path()));
        let page = std::fs::read_to_string(d.join("index.html")).expect("page");
        assert!(
            !page.contains("<script>alert(1)</script>"),
            "{name}: markup injected"
        );
        assert!(
            !page.contains("alert(1)</script>"),
            "{name}: markup injected"
        );
        // Exactly the page's own scripts: the error trap, the data, the viewer.
        assert_eq!(
            page.matches("<script").count(),
            3,
            "{name}: unexpected script tags"
        );
        assert_local_references(&d.join("index.html"));
    }
    let xss = dirs
        .iter()
        .find(|d| d.to_string_lossy().contains("script"))
        .expect("xss report");
    let page = std::fs::read_to_string(xss.join("index.html")).expect("page");
    assert!(
        page.contains("&lt;script&gt;alert(1)&lt;/script&gt;"),
        "the id is shown, escaped"
    );
    let index = std::fs::read_to_string(reports.join("index.html")).expect("batch index");
    assert!(!index.contains("<script"), "batch index has a script tag");
    assert!(index.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
    assert!(
        index.contains("../../etc/x"),
        "the climbing id is listed as text"
    );
    assert_local_references(&reports.join("index.html"));
    assert!(!root.path().join("etc").exists());
}

#[test]
fn reruns_replace_the_report_and_keep_one_index_row() {
    let cmp = compared("rerun", "RERUN-1", 301, false);
    let root = tempfile::tempdir().expect("temp dir");
    let out = root.path().join("batch/r");
    let opts = ReportOptions::default();
    let a = write_report(&cmp, Some(&out), &opts).expect("first");
    std::fs::write(out.join("img/stale.png"), b"x").expect("stale file");
    let b = write_report(&cmp, Some(&out), &opts).expect("second");
    assert_eq!(a.dir, b.dir);
    assert!(
        !out.join("img/stale.png").exists(),
        "the folder was not replaced as a whole"
    );
    assert_eq!(b.verdict, "pass");
    let rows = std::fs::read_to_string(root.path().join("batch/index.csv")).expect("index");
    assert_eq!(rows.lines().count(), 2, "header and one row: {rows}");
    // A second part gets its own row; no temporary files stay behind.
    write_report(&cmp, Some(&root.path().join("batch/r2")), &opts).expect("third");
    let rows = std::fs::read_to_string(root.path().join("batch/index.csv")).expect("index");
    assert_eq!(rows.lines().count(), 3, "{rows}");
    let leftovers: Vec<_> = std::fs::read_dir(root.path().join("batch"))
        .expect("batch")
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

#[test]
fn refuses_a_folder_that_is_not_a_report() {
    let cmp = compared("refuse", "REFUSE-1", 302, false);
    let root = tempfile::tempdir().expect("temp dir");
    std::fs::write(root.path().join("precious.txt"), b"keep").expect("file");
    let out = bin()
        .arg("report")
        .args(["--compare", s(&cmp), "--out", s(root.path())])
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a report folder"), "{err}");
    assert!(root.path().join("precious.txt").is_file());
}

#[test]
fn missing_golden_model_still_writes_a_report_that_says_why() {
    let cmp = compared("moved", "MOVED-1", 303, true);
    let root = tempfile::tempdir().expect("temp dir");
    // A copy of the compare folder whose golden path points nowhere.
    let copy = root.path().join("compare");
    std::fs::create_dir_all(copy.join("defects")).expect("dir");
    for e in std::fs::read_dir(&cmp).expect("cmp").flatten() {
        if e.path().is_file() {
            std::fs::copy(e.path(), copy.join(e.file_name())).expect("copy");
        }
    }
    for e in std::fs::read_dir(cmp.join("defects"))
        .expect("defects")
        .flatten()
    {
        std::fs::copy(e.path(), copy.join("defects").join(e.file_name())).expect("copy");
    }
    let mut summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(copy.join("summary.json")).expect("summary"))
            .expect("json");
    summary["golden"]["path"] = serde_json::json!("/nonexistent/golden");
    // An edited summary is no longer the run's: drop the run id and the
    // manifest (a folder as written before run ids, which the report
    // accepts with a warning).
    summary.as_object_mut().expect("object").remove("run_id");
    std::fs::remove_file(copy.join("run.json")).expect("manifest");
    std::fs::write(copy.join("summary.json"), summary.to_string()).expect("write");
    let r = write_report(
        &copy,
        Some(&root.path().join("r")),
        &ReportOptions::default(),
    )
    .expect("report");
    assert!(
        r.warnings.iter().any(|w| w.contains("/nonexistent/golden")),
        "{:?}",
        r.warnings
    );
    assert!(
        r.warnings.iter().any(|w| w.contains("before run ids")),
        "{:?}",
        r.warnings
    );
    let page = std::fs::read_to_string(&r.index_html).expect("page");
    assert!(page.contains("not found"), "the page says what is missing");
    assert!(!r.dir.join("viewer-data.js").exists());
    assert_local_references(&r.index_html);
}

#[test]
fn viewer_planes_are_area_means_of_the_golden_and_warped_sample() {
    let cmp = compared("viewer", "VIEWER-1", 304, true);
    let f = fixture();
    let folder = CompareFolder::read(&cmp).expect("folder");
    let golden = GoldenModel::open(&f.golden).expect("golden");
    let sample = AbtfReader::open(folder.sample_path.as_deref().expect("sample")).expect("sample");
    // A budget that halves the quick profile's 128² planes.
    let opts = ViewerOptions {
        max_side: 64,
        budget_bytes: 16 << 20,
    };
    let v = ViewerData::build(
        &golden,
        &sample,
        &folder.golden_from_sample,
        &folder.gains,
        Resample::Bilinear,
        &opts,
    )
    .expect("viewer data");
    assert_eq!((v.width, v.height, v.channels), (64, 64, 1));
    assert_eq!(v.situations, 80);
    let n = golden.situation_count();
    let mut mean = vec![0f32; golden.samples_per_plane()];
    for s in [0usize, 17, n - 1] {
        golden.mean_plane(s, &mut mean).expect("plane");
        for (x, y) in [(0usize, 0usize), (31, 20), (63, 63)] {
            let want: f32 = [(0, 0), (1, 0), (0, 1), (1, 1)]
                .iter()
                .map(|(dx, dy)| mean[(2 * y + dy) * 128 + 2 * x + dx])
                .sum::<f32>()
                / 4.0;
            let got = v.value(true, s, 0, x, y);
            // One 8-bit step of sqrt(v / scale), at most 2 sqrt(v/scale)/255 · scale.
            let scale = v.scale_golden[s];
            let tol = 2.0 * (want / scale).max(0.0).sqrt() / 255.0 * scale + scale / 65025.0;
            assert!(
                (got - want).abs() <= tol,
                "golden plane {s} pixel ({x}, {y}): viewer {got}, area mean {want} (± {tol})"
            );
        }
    }
    // The pole plane is the mean of ring 0.
    let grid = v.grid();
    let (x, y) = (32, 32);
    let ring: f32 = (0..grid.n_phi())
        .map(|ip| v.value(true, grid.index(0, ip), 0, x, y))
        .sum::<f32>()
        / grid.n_phi() as f32;
    let pole = v.value(true, n, 0, x, y);
    assert!(
        (pole - ring).abs() <= 0.02 * ring.abs().max(v.scale_golden[n] / 255.0),
        "pole plane {pole} vs ring-0 mean {ring}"
    );
    // The warped sample covers the middle and not the rotated-away corner pixels only.
    assert_eq!(v.mask[32 * 64 + 32], 255, "centre of the sample is valid");
    let sv = v.value(false, 17, 0, 32, 32);
    let gv = v.value(true, 17, 0, 32, 32);
    assert!(
        (sv - gv).abs() < 0.25 * gv.abs().max(1e-3),
        "a good pixel of the sample ({sv}) is close to golden ({gv})"
    );
}

/// Report size and generation time on `default.toml` (480 situations, 256²):
/// `cargo test --release --test report measure_default -- --ignored --nocapture`.
#[test]
#[ignore = "measurement: scans, a golden model and a comparison on default.toml"]
fn measure_default() {
    let dir = tempfile::tempdir().expect("temp dir");
    let profile = Profile::builtin("default").expect("default");
    let golden = common::golden_of_good_parts(dir.path(), &profile, 3, 10);
    let sample = common::scan_virtual(
        dir.path(),
        &profile,
        "DAMAGED-1",
        "damaged",
        101,
        &[
            "scratch:x=90,y=90,length=77,angle=30,width=1.5",
            "dent:x=179,y=174,radius=10",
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
    let mut totals = Vec::new();
    for k in 0..3 {
        let r = write_report(
            &cmp,
            Some(&dir.path().join(format!("reports/r{k}"))),
            &ReportOptions::default(),
        )
        .expect("report");
        println!(
            "report {k}: {:.2} MiB ({} bytes), total {:.3} s: read {:.3}, viewer {:.3}, views {:.3}, write {:.3}, index {:.3}; warnings {:?}",
            r.bytes as f64 / (1024.0 * 1024.0),
            r.bytes,
            r.timings.total_s,
            r.timings.read_s,
            r.timings.viewer_s,
            r.timings.views_s,
            r.timings.write_s,
            r.timings.index_s,
            r.warnings
        );
        totals.push(r.timings.total_s);
    }
    totals.sort_by(f64::total_cmp);
    println!("median total {:.3} s", totals[1]);
}

/// `report --out D` writes nothing outside D; `--index DIR` adds the row to
/// that folder's batch index (issue 16, item 5).
#[test]
fn report_out_writes_only_inside_its_folder() {
    let cmp = compared("inside", "INSIDE-1", 311, false);
    let root = tempfile::tempdir().expect("temp dir");
    let parent = root.path().join("line");
    std::fs::create_dir_all(&parent).expect("parent");
    std::fs::write(parent.join("index.html"), b"the line's own page").expect("own page");
    let out = parent.join("rep-good");
    let o = bin()
        .args(["report", "--compare"])
        .arg(&cmp)
        .arg("--out")
        .arg(&out)
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut names: Vec<String> = std::fs::read_dir(&parent)
        .expect("parent")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["index.html", "rep-good"],
        "only the report folder was added"
    );
    assert_eq!(
        std::fs::read(parent.join("index.html")).expect("own page"),
        b"the line's own page"
    );
    assert!(out.join("index.html").is_file());
    // With --index the batch index goes where it is told.
    let batch = root.path().join("batch");
    let o = bin()
        .args(["report", "--compare"])
        .arg(&cmp)
        .arg("--out")
        .arg(&out)
        .arg("--index")
        .arg(&batch)
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows = std::fs::read_to_string(batch.join("index.csv")).expect("index");
    assert!(rows.contains("INSIDE-1"), "{rows}");
}
