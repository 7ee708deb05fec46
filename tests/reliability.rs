//! Issue 15: no verdict without evidence, no half-written result, nothing
//! replaced that is not ours. The real binary on quick-sized virtual parts
//! (80 situations, 128² px): results folders swapped in whole with a run id,
//! a lock between two writers, the output-path rules, the evidence rule, and
//! golden.json values out of physical range.

mod common;

use abtf_inspect::abtf::{AbtfReader, SampleType, write_abtf};
use abtf_inspect::fsutil::OutputLock;
use abtf_inspect::profile::Profile;
use common::check_results;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

struct Fixture {
    /// Holds the parts and the model for the test binary's lifetime.
    _dir: tempfile::TempDir,
    profile: Profile,
    profile_file: PathBuf,
    golden: PathBuf,
    good: PathBuf,
    bad: PathBuf,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();

fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let profile = common::quick_identical_parts();
        let profile_file = common::quick_identical_parts_file(dir.path());
        let golden = common::golden_of_good_parts(dir.path(), &profile, 2, 500);
        let good = common::scan_virtual(dir.path(), &profile, "fine", "fine", 520, &[]);
        let bad = common::scan_virtual(
            dir.path(),
            &profile,
            "bad",
            "bad",
            521,
            &["dent:x=64,y=64,radius=8"],
        );
        Fixture {
            _dir: dir,
            profile,
            profile_file,
            golden,
            good,
            bad,
        }
    })
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().expect("run abtf-inspect")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Runs, expects exit status 2 and a message containing every needle.
fn fails(args: &[&str], needles: &[&str]) -> String {
    let o = run(args);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{args:?} should exit 2:\n{t}");
    for n in needles {
        assert!(t.contains(n), "{args:?}: message should name {n:?}:\n{t}");
    }
    assert!(!t.contains("panicked"), "{args:?} panicked:\n{t}");
    t
}

fn compare_into(sample: &Path, out: &Path, extra: &[&str]) -> Output {
    let f = fixture();
    let mut args = vec![
        "compare",
        "--golden",
        s(&f.golden),
        "--sample",
        s(sample),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Names in `dir` (sorted).
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn results_are_swapped_in_whole_and_report_refuses_a_mixed_folder() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let r = root.path().join("R");
    let o = compare_into(&f.bad, &r, &[]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    check_results(&r, 1);
    let first_defects = std::fs::read(r.join("defects.csv")).unwrap();
    let first_run = json(&r.join("summary.json"))["run_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(json(&r.join("run.json"))["run_id"], first_run.as_str());
    assert!(r.join("defects/1.csv").is_file());

    // The good part into the same folder: a new run, whole; no response
    // file of the old run, no temporary or lock left beside it.
    let o = compare_into(&f.good, &r, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    check_results(&r, 0);
    let second_run = json(&r.join("summary.json"))["run_id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_ne!(first_run, second_run);
    assert!(names(&r.join("defects")).is_empty());
    assert_eq!(names(root.path()), ["R"]);
    let ok = run(&[
        "report",
        "--compare",
        s(&r),
        "--out",
        s(&root.path().join("rep")),
    ]);
    assert!(ok.status.success(), "{}", text(&ok));

    // A file of the first run beside the second run's summary (what a kill
    // between two renames used to leave): the report refuses to publish it.
    std::fs::write(r.join("defects.csv"), &first_defects).unwrap();
    fails(
        &[
            "report",
            "--compare",
            s(&r),
            "--out",
            s(&root.path().join("rep2")),
        ],
        &["defects.csv", "mixes runs"],
    );
    assert!(!root.path().join("rep2").exists());
    // A summary from another run than the manifest.
    let mut summary = json(&r.join("summary.json"));
    summary["run_id"] = serde_json::json!(first_run);
    std::fs::write(r.join("summary.json"), summary.to_string()).unwrap();
    fails(
        &[
            "report",
            "--compare",
            s(&r),
            "--out",
            s(&root.path().join("rep2")),
        ],
        &["summary.json", "mixes runs"],
    );
}

#[test]
fn a_second_writer_is_refused_naming_the_lock() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let r = root.path().join("R");
    let lock = OutputLock::acquire(&r).unwrap();
    let o = compare_into(&f.good, &r, &[]);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains(".R.lock") && t.contains("another process"),
        "{t}"
    );
    assert!(!r.exists(), "nothing written while locked");
    drop(lock);
    let o = compare_into(&f.good, &r, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
}

#[test]
fn a_user_folder_is_not_replaced_without_force() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let p = root.path().join("P");
    std::fs::create_dir_all(p.join("defects")).unwrap();
    std::fs::write(p.join("defects/mine.txt"), b"keep").unwrap();
    std::fs::write(p.join("summary.json"), b"{\"mine\": true}").unwrap();
    std::fs::write(p.join("notes.txt"), b"keep").unwrap();
    let t = fails(
        &[
            "compare",
            "--golden",
            s(&f.golden),
            "--sample",
            s(&f.good),
            "--out",
            s(&p),
        ],
        &["notes.txt", "--force"],
    );
    assert!(t.contains(s(&p)), "{t}");
    assert_eq!(
        std::fs::read(p.join("summary.json")).unwrap(),
        b"{\"mine\": true}"
    );
    assert!(p.join("defects/mine.txt").is_file());
    // A regular file is no folder either.
    let file = root.path().join("file");
    std::fs::write(&file, b"x").unwrap();
    fails(
        &[
            "compare",
            "--golden",
            s(&f.golden),
            "--sample",
            s(&f.good),
            "--out",
            s(&file),
        ],
        &["not a folder"],
    );
    // --force replaces it, whole.
    let o = compare_into(&f.good, &p, &["--force"]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    check_results(&p, 0);
    assert!(!p.join("notes.txt").exists() && !p.join("defects/mine.txt").exists());
}

#[cfg(unix)]
#[test]
fn symlinked_outputs_are_resolved_and_said() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    // compare --out LINK writes the linked folder and keeps the link.
    let real = root.path().join("real");
    let link = root.path().join("link");
    std::os::unix::fs::symlink(&real, &link).unwrap();
    std::fs::create_dir(&real).unwrap();
    let o = compare_into(&f.good, &link, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    assert!(text(&o).contains("symbolic link"), "{}", text(&o));
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    check_results(&real, 0);

    // golden --extend --out LINK extends the linked model.
    let model = root.path().join("model");
    let o = run(&["golden", "--out", s(&model), s(&f.good)]);
    assert!(o.status.success(), "{}", text(&o));
    let glink = root.path().join("glink");
    std::os::unix::fs::symlink(&model, &glink).unwrap();
    let o = run(&[
        "golden",
        "--extend",
        "--out",
        s(&glink),
        s(&f.bad),
        "--force",
        "--reason",
        "a second part, whatever it is",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("symbolic link"), "{}", text(&o));
    assert!(
        std::fs::symlink_metadata(&glink)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert_eq!(json(&model.join("golden.json"))["part_count"], 2);

    // scan --out LINK writes the linked file; a dangling link is refused.
    let abtf = root.path().join("part.abtf");
    std::fs::write(&abtf, b"old").unwrap();
    let alink = root.path().join("alink.abtf");
    std::os::unix::fs::symlink(&abtf, &alink).unwrap();
    let prof = s(&f.profile_file);
    let o = run(&["scan", "--profile", prof, "--part", "L", "--out", s(&alink)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        std::fs::symlink_metadata(&alink)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    AbtfReader::open(&abtf).expect("the linked file is the new ABTF");
    let dangling = root.path().join("dangling.abtf");
    std::os::unix::fs::symlink(root.path().join("nowhere/x.abtf"), &dangling).unwrap();
    fails(
        &[
            "scan",
            "--profile",
            prof,
            "--part",
            "L",
            "--out",
            s(&dangling),
        ],
        &["does not exist", "dangling.abtf"],
    );
}

#[cfg(unix)]
#[test]
fn device_nodes_and_folders_are_not_scan_outputs() {
    let f = fixture();
    let prof = s(&f.profile_file);
    fails(
        &[
            "scan",
            "--profile",
            prof,
            "--part",
            "D",
            "--out",
            "/dev/null",
        ],
        &["/dev/null", "character device", "--force"],
    );
    use std::os::unix::fs::FileTypeExt;
    assert!(
        std::fs::metadata("/dev/null")
            .unwrap()
            .file_type()
            .is_char_device()
    );
    let root = tempfile::tempdir().unwrap();
    fails(
        &[
            "scan",
            "--profile",
            prof,
            "--part",
            "D",
            "--out",
            s(root.path()),
        ],
        &["is a folder"],
    );
    // The report refuses a folder of someone else's, and a file.
    let file = root.path().join("f");
    std::fs::write(&file, b"x").unwrap();
    let cmp = root.path().join("cmp");
    let o = compare_into(&f.good, &cmp, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    fails(
        &["report", "--compare", s(&cmp), "--out", s(&file)],
        &["not a folder"],
    );
    assert_eq!(std::fs::read(&file).unwrap(), b"x");
}

/// A copy of `src` with every stored value × `factor` (f32).
fn dimmed(src: &Path, dst: &Path, factor: f32) {
    let r = AbtfReader::open(src).unwrap();
    let mut h = r.header().clone();
    h.sample_type = SampleType::F32;
    let planes: Vec<Vec<f32>> = (0..r.plane_count())
        .map(|i| r.plane_f32(i).unwrap().iter().map(|v| v * factor).collect())
        .collect();
    write_abtf(dst, h, &planes).unwrap();
}

#[test]
fn too_little_evidence_is_no_verdict() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let p = |n: &str| root.path().join(n);
    // A model of dimmed parts and a dimmed damaged part: every pixel is
    // below the dark limit, nothing is scored.
    for (k, seed) in [(0, 530u64), (1, 531)] {
        let part = common::scan_virtual(root.path(), &f.profile, "g", &format!("g{k}"), seed, &[]);
        dimmed(&part, &p(&format!("dim{k}.abtf")), 1e-4);
    }
    dimmed(&f.bad, &p("dimbad.abtf"), 1e-4);
    let o = run(&[
        "golden",
        "--out",
        s(&p("gdim")),
        s(&p("dim0.abtf")),
        s(&p("dim1.abtf")),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let out = p("cmp");
    let t = fails(
        &[
            "compare",
            "--golden",
            s(&p("gdim")),
            "--sample",
            s(&p("dimbad.abtf")),
            "--out",
            s(&out),
        ],
        &["no verdict", "inspection.min_scored_fraction", "too dark"],
    );
    assert!(!t.contains("PASS"), "{t}");
    // The folder says so: contract verdict "fail" (never accepted), status
    // invalid, and the report shows it.
    let summary = json(&out.join("summary.json"));
    assert_eq!(summary["verdict"], "fail");
    assert_eq!(summary["verdict_status"], "invalid");
    assert_eq!(summary["evidence"]["valid"], false);
    assert!(summary["evidence"]["scored_fraction"].as_f64().unwrap() < 0.5);
    check_results(&out, 1);
    let rep = p("rep");
    let o = run(&["report", "--compare", s(&out), "--out", s(&rep)]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("INVALID"), "{}", text(&o));
    let page = std::fs::read_to_string(rep.join("index.html")).unwrap();
    assert!(page.contains(">INVALID<") && page.contains("min_scored_fraction"));

    // A valid comparison records its evidence too.
    let good_out = p("good");
    let o = compare_into(&f.good, &good_out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let e = &json(&good_out.join("summary.json"))["evidence"];
    assert_eq!(e["valid"], true);
    assert!(e["scored_fraction"].as_f64().unwrap() > 0.5, "{e}");
}

#[test]
fn golden_values_outside_physical_ranges_are_refused_naming_the_key() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let cases: [(&str, serde_json::Value, &str); 4] = [
        (
            "/noise_model/read_noise_e",
            serde_json::json!(1e308),
            "noise_model.read_noise_e",
        ),
        (
            "/noise_model/full_well_e",
            serde_json::json!(1e300),
            "noise_model.full_well_e",
        ),
        (
            "/parts/0/valid_fraction",
            serde_json::json!(-3.0),
            "parts[0].valid_fraction",
        ),
        (
            "/noise_model/relative_floor",
            serde_json::json!(50.0),
            "noise_model.relative_floor",
        ),
    ];
    for (k, (ptr, value, key)) in cases.into_iter().enumerate() {
        let g = root.path().join(format!("g{k}"));
        std::fs::create_dir(&g).unwrap();
        for e in std::fs::read_dir(&f.golden).unwrap().flatten() {
            std::fs::copy(e.path(), g.join(e.file_name())).unwrap();
        }
        let mut info = json(&g.join("golden.json"));
        *info.pointer_mut(ptr).unwrap() = value;
        std::fs::write(g.join("golden.json"), info.to_string()).unwrap();
        let out = root.path().join(format!("cmp{k}"));
        fails(
            &[
                "compare",
                "--golden",
                s(&g),
                "--sample",
                s(&f.good),
                "--out",
                s(&out),
            ],
            &[key, "golden.json"],
        );
        assert!(!out.exists());
    }
}

#[cfg(unix)]
#[test]
fn interrupts_remove_temporaries_and_stale_ones_are_swept() {
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("part.abtf");
    // Stale debris of a killed run (a PID no process has) and a file of
    // the user's that merely looks alike.
    let stale = root.path().join(".part.abtf.tmp-2147483632-0");
    std::fs::write(&stale, b"half an ABTF").unwrap();
    let lookalike = root.path().join(".part.abtf.tmp-notes");
    std::fs::write(&lookalike, b"mine").unwrap();
    // The default profile (480 situations): long enough to be interrupted.
    for (sig, name) in [
        (libc::SIGTERM, "SIGTERM"),
        (libc::SIGINT, "SIGINT"),
        (libc::SIGHUP, "SIGHUP"),
    ] {
        let mut child = bin()
            .args([
                "scan",
                "--profile",
                "default",
                "--part",
                "S",
                "--out",
                s(&out),
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Wait for the writer's temporary, then interrupt.
        let prefix = format!(".part.abtf.tmp-{}-", child.id());
        let t0 = std::time::Instant::now();
        let mut seen = false;
        while t0.elapsed() < std::time::Duration::from_secs(60) {
            if names(root.path()).iter().any(|n| n.starts_with(&prefix)) {
                seen = true;
                break;
            }
            if child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        assert!(seen, "the scan never wrote its temporary");
        // SAFETY: signalling our own child.
        unsafe { libc::kill(child.id() as libc::pid_t, sig) };
        let o = child.wait_with_output().unwrap();
        let t = text(&o);
        assert_eq!(o.status.code(), Some(128 + sig), "{name}: {t}");
        assert!(t.contains(name) && t.contains("removed"), "{t}");
        assert!(!out.exists(), "{name}: nothing under the final name");
        let left: Vec<String> = names(root.path())
            .into_iter()
            .filter(|n| n.starts_with(&prefix))
            .collect();
        assert!(left.is_empty(), "{name} left {left:?}");
    }
    assert!(!stale.exists(), "the stale temporary was swept at start");
    assert!(lookalike.exists(), "only our own naming is swept");

    // A golden model's stale temporary folder goes with the next update.
    let f = fixture();
    let model = root.path().join("model");
    let o = run(&["golden", "--out", s(&model), s(&f.good)]);
    assert!(o.status.success(), "{}", text(&o));
    let stale_dir = root.path().join(".model.tmp-2147483632-3");
    std::fs::create_dir(&stale_dir).unwrap();
    std::fs::write(stale_dir.join("mean.abtf"), b"x").unwrap();
    let o = run(&[
        "golden",
        "--extend",
        "--out",
        s(&model),
        s(&f.bad),
        "--force",
        "--reason",
        "a second part, whatever it is",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("interrupted run"), "{}", text(&o));
    assert!(!stale_dir.exists());
}

/// Golden model integrity (issue 16, item 1): an extension judges each
/// part first, a failing one needs --force and a reason, every change is
/// in audit.csv with the versions, and a part can be taken out again.
#[test]
fn a_failing_part_joins_the_golden_model_only_on_purpose_and_is_logged() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let model = root.path().join("model");
    let o = run(&["golden", "--out", s(&model), s(&f.good)]);
    assert!(o.status.success(), "{}", text(&o));
    let v0 = json(&model.join("golden.json"));
    let audit = || std::fs::read_to_string(model.join("audit.csv")).unwrap_or_default();
    let log0 = audit();
    assert_eq!(log0.lines().count(), 2, "header and one build row:\n{log0}");
    assert!(
        log0.lines().nth(1).unwrap().contains(",build,fine,"),
        "{log0}"
    );
    // The damaged part is refused, naming its verdict; nothing changes.
    fails(
        &["golden", "--extend", "--out", s(&model), s(&f.bad)],
        &["bad.abtf", "FAIL", "did not pass", "--force --reason"],
    );
    fails(
        &[
            "golden",
            "--extend",
            "--out",
            s(&model),
            s(&f.bad),
            "--force",
        ],
        &["--reason"],
    );
    assert_eq!(json(&model.join("golden.json")), v0, "model unchanged");
    assert_eq!(audit(), log0, "log unchanged");
    // On purpose, with a reason: added, and the log says so.
    let o = run(&[
        "golden",
        "--extend",
        "--out",
        s(&model),
        s(&f.bad),
        "--force",
        "--reason",
        "customer accepts this dent",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("version "), "{}", text(&o));
    let log1 = audit();
    assert!(log1.starts_with(&log0), "append-only:\n{log0}\n---\n{log1}");
    let row: Vec<&str> = log1.lines().nth(2).unwrap().split(',').collect();
    assert_eq!(&row[1..3], &["extend", "bad"], "{log1}");
    assert_eq!(row[4], "fail");
    assert_eq!(row[5], "customer accepts this dent");
    assert!(row[6].starts_with("cli"), "{log1}");
    assert_ne!(row[7], row[8], "versions before and after differ");
    // compare names the version it judged against.
    let cmp = root.path().join("cmp");
    let o = run(&[
        "compare",
        "--golden",
        s(&model),
        "--sample",
        s(&f.good),
        "--out",
        s(&cmp),
        "--no-history",
    ]);
    assert!(o.status.code().is_some_and(|c| c < 2), "{}", text(&o));
    assert_eq!(json(&cmp.join("summary.json"))["golden"]["version"], row[8]);
    // Taken out again: logged, and the model holds the first part only.
    fails(
        &["golden", "--remove", "nobody", "--out", s(&model)],
        &["holds no part", "nobody", "fine, bad"],
    );
    let o = run(&[
        "golden",
        "--remove",
        "bad",
        "--out",
        s(&model),
        "--reason",
        "dent after all",
    ]);
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(json(&model.join("golden.json"))["part_count"], 1);
    let log2 = audit();
    assert!(log2.starts_with(&log1));
    assert!(
        log2.lines().nth(3).unwrap().contains(",remove,bad,"),
        "{log2}"
    );
    // A damaged log is an error naming it, not an empty history.
    std::fs::write(model.join("audit.csv"), "time_utc,action\n").unwrap();
    fails(
        &[
            "compare",
            "--golden",
            s(&model),
            "--sample",
            s(&f.good),
            "--out",
            s(&cmp),
            "--no-history",
        ],
        &["audit.csv", "line 1"],
    );
}

#[test]
fn the_same_part_twice_is_refused_in_a_golden_build() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let copy = root.path().join("copy.abtf");
    std::fs::copy(&f.good, &copy).unwrap();
    let model = root.path().join("m");
    fails(
        &["golden", "--out", s(&model), s(&f.good), s(&f.good)],
        &["the same part as", "fine.abtf"],
    );
    fails(
        &["golden", "--out", s(&model), s(&f.good), s(&copy)],
        &["copy.abtf", "the same part as"],
    );
    assert!(!model.exists());
    let o = run(&["golden", "--out", s(&model), s(&f.good)]);
    assert!(o.status.success(), "{}", text(&o));
    fails(
        &["golden", "--extend", "--out", s(&model), s(&copy)],
        &["copy.abtf", "the same part as"],
    );
}

#[cfg(unix)]
#[test]
fn info_reads_special_files_bounded_and_fails_on_a_bad_checksum() {
    let f = fixture();
    // A device that never ends and a FIFO nobody writes: named errors, at once.
    let t0 = std::time::Instant::now();
    fails(&["info", "/dev/zero"], &["/dev/zero", "not a regular file"]);
    let root = tempfile::tempdir().unwrap();
    let fifo = root.path().join("fifo");
    let c = std::ffi::CString::new(s(&fifo)).unwrap();
    // SAFETY: a valid NUL-terminated path.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    fails(&["info", s(&fifo)], &["fifo", "FIFO"]);
    assert!(t0.elapsed() < std::time::Duration::from_secs(20));
    // A flipped byte in the last plane: described, then exit 2.
    let bad = root.path().join("bad.abtf");
    let mut bytes = std::fs::read(&f.good).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0x55;
    std::fs::write(&bad, &bytes).unwrap();
    let t = fails(&["info", s(&bad)], &["bad.abtf", "fail their checksum"]);
    assert!(t.contains("situations"), "the description comes first: {t}");
    let o = run(&["info", "--no-verify", s(&bad)]);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn part_ids_with_control_codes_are_escaped_in_info() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let out = root.path().join("p.abtf");
    let prof = s(&f.profile_file);
    let o = run(&[
        "scan",
        "--profile",
        prof,
        "--part",
        "X\u{1b}]0;owned\u{7}",
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = run(&["info", s(&out)]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(!t.contains('\u{1b}') && !t.contains('\u{7}'), "{t:?}");
    assert!(t.contains("X\\u{1b}]0;owned\\u{7}"), "{t}");
}

/// `bin()` with a file-size limit of `bytes` (what `ulimit -f` sets; also a
/// stand-in for a full disk: every write past it fails with EFBIG).
#[cfg(unix)]
fn limited(bytes: u64) -> Command {
    use std::os::unix::process::CommandExt;
    let mut c = bin();
    // SAFETY: setrlimit is async-signal-safe; nothing else runs in the child
    // between fork and exec.
    unsafe {
        c.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: bytes,
                rlim_max: bytes,
            };
            if libc::setrlimit(libc::RLIMIT_FSIZE, &lim) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c
}

#[cfg(unix)]
#[test]
fn a_write_that_cannot_finish_changes_nothing_under_final_names() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let r = root.path().join("R");
    let o = compare_into(&f.good, &r, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", text(&o));
    let before: Vec<(String, Vec<u8>)> = ["summary.json", "run.json", "defects.csv", "anomaly.png"]
        .iter()
        .map(|n| (n.to_string(), std::fs::read(r.join(n)).unwrap()))
        .collect();
    // The damaged part's results do not fit: exit 2, the old run intact,
    // no temporary left.
    let o = limited(2048)
        .args([
            "compare",
            "--golden",
            s(&f.golden),
            "--sample",
            s(&f.bad),
            "--out",
            s(&r),
        ])
        .output()
        .unwrap();
    let t = text(&o);
    assert_eq!(o.status.code(), Some(2), "{t}");
    assert!(
        t.contains("File too large") || t.contains("too large"),
        "{t}"
    );
    for (n, bytes) in &before {
        assert_eq!(&std::fs::read(r.join(n)).unwrap(), bytes, "{n} changed");
    }
    assert_eq!(names(root.path()), ["R"], "no temporary or lock left");
    // A scan that cannot write its ABTF: exit 2, not SIGXFSZ; no debris.
    let out = root.path().join("p.abtf");
    let o = limited(4096)
        .args([
            "scan",
            "--profile",
            s(&f.profile_file),
            "--part",
            "Z",
            "--out",
            s(&out),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("p.abtf"), "{}", text(&o));
    assert_eq!(names(root.path()), ["R"], "no temporary left");
}

#[test]
fn swapped_golden_files_are_refused() {
    let f = fixture();
    let root = tempfile::tempdir().unwrap();
    let g = root.path().join("g");
    std::fs::create_dir(&g).unwrap();
    for e in std::fs::read_dir(&f.golden).unwrap().flatten() {
        std::fs::copy(e.path(), g.join(e.file_name())).unwrap();
    }
    std::fs::rename(g.join("mean.abtf"), g.join("tmp")).unwrap();
    std::fs::rename(g.join("m2.abtf"), g.join("mean.abtf")).unwrap();
    std::fs::rename(g.join("tmp"), g.join("m2.abtf")).unwrap();
    fails(
        &[
            "compare",
            "--golden",
            s(&g),
            "--sample",
            s(&f.good),
            "--out",
            s(&root.path().join("c")),
        ],
        &["mean.abtf", "golden_role"],
    );
}
