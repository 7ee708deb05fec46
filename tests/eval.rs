//! `abtf-inspect eval` end to end on a tiny plan (coated plastic, strong
//! scratches and stains, quick-profile parts): the real binary writes
//! metrics.csv, parts.csv and summary.md, which must parse, hold every row,
//! keep every metric in range and show the multi-light method finding what
//! a trivially wrong scorer would not; the baselines' one-image golden model
//! must be the golden model's own statistics for the top light.

use abtf_inspect::eval::baselines::{Baseline, BaselineGolden};
use abtf_inspect::eval::plan::part_seed;
use abtf_inspect::eval::table::{METRICS_HEADER, parts_header};
use abtf_inspect::golden::GoldenModel;
use abtf_inspect::profile::Profile;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

const MATERIAL: &str = "coated-plastic";
const SEED: u64 = 5;
const PER_CELL: usize = 3;
const GOOD: usize = 4;
const GOLDEN: usize = 3;

struct Fixture {
    _dir: tempfile::TempDir,
    out: PathBuf,
    output: Output,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
}

fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let out = dir.path().join("eval");
        // Identical parts: these tests check the benchmark's outputs, not
        // how good parts differ.
        let mut quick = Profile::builtin("quick").expect("quick profile");
        quick.sim.part_variation = 0.0;
        let profile = dir.path().join("quick-identical.toml");
        std::fs::write(&profile, quick.to_toml_string()).expect("write profile");
        let output = bin()
            .args(["eval", "--quick", "--seed", &SEED.to_string()])
            .arg("--profile")
            .arg(&profile)
            .args(["--materials", MATERIAL, "--classes", "scratch,stain"])
            .args(["--severities", "strong"])
            .args(["--per-cell", &PER_CELL.to_string()])
            .args(["--good", &GOOD.to_string()])
            .args(["--golden-parts", &GOLDEN.to_string()])
            .args(["--maps", "all", "--keep-scans", "--out"])
            .arg(&out)
            .output()
            .expect("run abtf-inspect eval");
        Fixture {
            _dir: dir,
            out,
            output,
        }
    })
}

fn ran() -> &'static Fixture {
    let f = fixture();
    assert!(
        f.output.status.success(),
        "eval failed ({:?}):\n{}\n{}",
        f.output.status,
        String::from_utf8_lossy(&f.output.stdout),
        String::from_utf8_lossy(&f.output.stderr)
    );
    f
}

/// Rows of a CSV file as header → value maps, checking the header.
fn read_csv(path: &Path, header: &[String]) -> Vec<HashMap<String, String>> {
    let mut r = csv::Reader::from_path(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let h: Vec<String> = r.headers().unwrap().iter().map(String::from).collect();
    assert_eq!(h, header, "{}: header", path.display());
    r.records()
        .map(|rec| {
            let rec = rec.unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            h.iter()
                .cloned()
                .zip(rec.iter().map(String::from))
                .collect()
        })
        .collect()
}

fn num(row: &HashMap<String, String>, key: &str) -> Option<f64> {
    let v = &row[key];
    (!v.is_empty()).then(|| {
        v.parse()
            .unwrap_or_else(|e| panic!("{key} = {v:?} is not a number: {e}"))
    })
}

fn metrics() -> Vec<HashMap<String, String>> {
    let header: Vec<String> = METRICS_HEADER.iter().map(|s| s.to_string()).collect();
    read_csv(&ran().out.join("metrics.csv"), &header)
}

fn metric_row<'a>(
    rows: &'a [HashMap<String, String>],
    method: &str,
    class: &str,
    severity: &str,
) -> &'a HashMap<String, String> {
    rows.iter()
        .find(|r| {
            r["method"] == method
                && r["material"] == "all"
                && r["class"] == class
                && r["severity"] == severity
        })
        .unwrap_or_else(|| panic!("no row {method} all {class} {severity}"))
}

#[test]
fn outputs_exist_and_metrics_are_in_range() {
    let f = ran();
    let stdout = String::from_utf8_lossy(&f.output.stdout);
    assert!(stdout.contains("# Accuracy benchmark"), "{stdout}");
    assert!(stdout.contains("| scratch | multi-light |"), "{stdout}");
    let summary = std::fs::read_to_string(f.out.join("summary.md")).expect("summary.md");
    assert!(summary.contains("## Targets (multi-light)"), "{summary}");
    let rows = metrics();
    // 3 methods × (all + 1 material) × (all + 2 classes) × (all + 1 severity).
    assert_eq!(rows.len(), 3 * 2 * 3 * 2, "metrics rows");
    for r in &rows {
        for key in [
            "image_auroc",
            "pixel_auroc",
            "pro_30",
            "recall",
            "reject_rate",
            "false_reject_rate",
        ] {
            if let Some(v) = num(r, key) {
                assert!(
                    (0.0..=1.0).contains(&v),
                    "{key} = {v} out of [0, 1] in {r:?}"
                );
            }
        }
        for key in [
            "false_defects_per_defective_part",
            "false_defects_per_good_part",
        ] {
            if let Some(v) = num(r, key) {
                assert!(v >= 0.0 && v.is_finite(), "{key} = {v} in {r:?}");
            }
        }
        assert_eq!(num(r, "good_parts"), Some(GOOD as f64), "{r:?}");
        assert_eq!(num(r, "errors"), Some(0.0), "{r:?}");
        // Every row has defective parts, good parts and truth pixels, so
        // every AUROC and PRO is defined.
        for key in ["image_auroc", "pixel_auroc", "pro_30", "recall"] {
            assert!(num(r, key).is_some(), "{key} missing in {r:?}");
        }
    }
    let all = metric_row(&rows, "multi-light", "all", "all");
    assert_eq!(num(all, "defective_parts"), Some(2.0 * PER_CELL as f64));
    assert_eq!(
        num(all, "positive_px").unwrap() + num(all, "negative_px").unwrap(),
        ((2 * PER_CELL + GOOD) * 128 * 128) as f64,
        "every pixel of every part counts once"
    );

    // Strong scratches on coated plastic: a scorer that finds them ranks
    // them above good parts and their pixels above the rest (a constant or
    // random scorer gets 0.5 and PRO 0.15).
    let s = metric_row(&rows, "multi-light", "scratch", "strong");
    assert!(num(s, "image_auroc").unwrap() > 0.9, "{s:?}");
    assert!(num(s, "pixel_auroc").unwrap() > 0.95, "{s:?}");
    assert!(num(s, "pro_30").unwrap() > 0.5, "{s:?}");
    assert!(num(s, "recall").unwrap() >= 2.0 / 3.0, "{s:?}");
    let st = metric_row(&rows, "multi-light", "stain", "strong");
    assert!(num(st, "pixel_auroc").unwrap() > 0.95, "{st:?}");
    // No false rejects on coated plastic with seed 5 (measured: largest
    // good-part score below the high threshold).
    assert_eq!(num(all, "false_reject_rate"), Some(0.0), "{all:?}");
}

#[test]
fn parts_csv_has_every_part_with_its_seed_and_truth() {
    let f = ran();
    let parts = read_csv(&f.out.join("parts.csv"), &parts_header());
    assert_eq!(parts.len(), 2 * PER_CELL + GOOD, "test parts");
    for p in &parts {
        let id = &p["id"];
        assert_eq!(p["material"], MATERIAL);
        let (role, index) = id
            .strip_prefix(&format!("{MATERIAL}-"))
            .and_then(|r| r.rsplit_once('-'))
            .unwrap_or_else(|| panic!("id {id}"));
        let k: usize = index.parse().expect("index");
        let want = part_seed(SEED, MATERIAL, role, k);
        assert_eq!(p["seed"], want.to_string(), "{id}: seed");
        let truth = num(p, "truth_px").unwrap();
        if p["class"] == "good" {
            assert_eq!(truth, 0.0, "{id}");
            assert_eq!(p["severity"], "");
        } else {
            assert!(truth > 0.0, "{id}: no truth pixels");
            assert_eq!(p["severity"], "strong");
            assert!(!p["defect"].is_empty(), "{id}: defect spec");
        }
        // The registered transform agrees with the true one: the truth is
        // mapped into the golden frame correctly.
        let e = num(p, "registration_error_px").expect("registered");
        assert!(e < 0.5, "{id}: registration error {e} px");
        for m in ["multi_light", "top_light", "mean_image"] {
            let v = &p[&format!("{m}_verdict")];
            assert!(v == "pass" || v == "fail", "{id}: {m} verdict {v}");
            assert!(num(p, &format!("{m}_score")).unwrap() >= 0.0);
        }
        // --maps all: one map per part.
        assert!(
            f.out.join("maps").join(format!("{id}.png")).is_file(),
            "{id}: map"
        );
    }
}

#[test]
fn top_light_baseline_golden_is_the_golden_models_plane() {
    let f = ran();
    let work = f.out.join("work").join(MATERIAL);
    let golden = GoldenModel::open(&work.join("golden")).expect("kept golden model");
    let paths: Vec<PathBuf> = (0..GOLDEN)
        .map(|k| work.join(format!("{MATERIAL}-golden-{k}.abtf")))
        .collect();
    let mut p = Profile::builtin("quick").unwrap();
    p.sim.material = MATERIAL.into();
    let b = BaselineGolden::from_golden(
        &golden,
        &paths,
        Baseline::TopLight,
        &p.inspection,
        p.acquisition.exposure_s,
    )
    .expect("baseline golden");
    let mut mean = vec![0f32; golden.samples_per_plane()];
    golden.mean_plane(b.top_situation, &mut mean).unwrap();
    let counts = golden.valid_count();
    let mut compared = 0;
    for (i, (&m, &bm)) in mean.iter().zip(&b.mean).enumerate() {
        assert_eq!(counts[i], b.count[i], "pixel {i}: count");
        if counts[i] == 0 {
            continue;
        }
        assert!(
            (m - bm).abs() <= 1e-4 * m.abs().max(1.0),
            "pixel {i}: golden mean {m}, baseline mean {bm}"
        );
        compared += 1;
    }
    assert!(compared > 128 * 128 / 2, "{compared} pixels compared");
    // The mean image's floor is the averaged sensor's.
    let bm = BaselineGolden::from_golden(
        &golden,
        &paths,
        Baseline::MeanImage,
        &p.inspection,
        p.acquisition.exposure_s,
    )
    .unwrap();
    assert!(
        bm.limits.dark < b.limits.dark,
        "{:?} vs {:?}",
        bm.limits,
        b.limits
    );
}

#[test]
fn an_unknown_material_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = bin()
        .args(["eval", "--quick", "--materials", "marble", "--out"])
        .arg(dir.path().join("e"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("marble"), "{err}");
}

#[test]
fn a_folder_that_holds_other_files_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.txt"), "keep me").unwrap();
    let out = bin()
        .args(["eval", "--quick", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no earlier eval results"), "{err}");
    assert!(dir.path().join("notes.txt").is_file(), "nothing removed");
}

/// `eval --unseen-rig --quick` on one variant × one material, through the
/// real binary (which runs itself for build, golden and compare): it writes
/// unseen.md, unseen.csv and unseen.json with a row per method for the
/// cell, and every test part was either judged or carries the error the
/// command line gave.
fn unseen_quick() -> (tempfile::TempDir, PathBuf, Output) {
    let dir = tempfile::tempdir().expect("temp dir");
    let out = dir.path().join("unseen");
    let output = bin()
        .args(["eval", "--unseen-rig", "--quick", "--seed", "3"])
        .args(["--variants", "nearfield-srgb8", "--materials", MATERIAL])
        .args(["--classes", "scratch,stain", "--out"])
        .arg(&out)
        .env("ABTF_INSPECT_BIN", env!("CARGO_BIN_EXE_abtf-inspect"))
        .output()
        .expect("run abtf-inspect eval --unseen-rig");
    (dir, out, output)
}

fn unseen_parts(out: &Path) -> Vec<serde_json::Value> {
    let text = std::fs::read_to_string(out.join("unseen.json")).expect("unseen.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("unseen.json parses");
    assert_eq!(json["variants"].as_array().map(Vec::len), Some(1));
    assert_eq!(json["cells"].as_array().map(Vec::len), Some(1));
    json["parts"].as_array().expect("parts").clone()
}

#[test]
fn unseen_rig_quick_runs_the_command_line_and_records_every_part() {
    let (_dir, out, output) = unseen_quick();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "eval --unseen-rig failed: {stderr}"
    );
    let md = std::fs::read_to_string(out.join("unseen.md")).expect("unseen.md");
    assert!(
        md.contains("nearfield-srgb8") && md.contains(MATERIAL),
        "{md}"
    );
    let csv = std::fs::read_to_string(out.join("unseen.csv")).expect("unseen.csv");
    let header = csv.lines().next().unwrap_or("");
    assert!(header.starts_with("variant,method,material"), "{header}");
    for m in ["multi-light", "top-light", "mean-image"] {
        assert!(
            csv.lines()
                .any(|l| l.starts_with(&format!("nearfield-srgb8,{m},{MATERIAL},all,all,"))),
            "no {m} row in unseen.csv:\n{csv}"
        );
    }
    // Quick: strong scratch and stain, 1 good part.
    let parts = unseen_parts(&out);
    assert_eq!(parts.len(), 3, "{parts:?}");
    for p in &parts {
        let judged = p["verdict"].is_string();
        let error = p["error"].as_str().unwrap_or("");
        assert!(
            judged == error.is_empty(),
            "part {}: verdict {} and error {error:?}",
            p["id"],
            p["verdict"]
        );
        if !judged {
            // The command line's own message, not ours.
            assert!(error.contains("exited 2"), "part {}: {error}", p["id"]);
        }
    }
    assert!(
        !out.join("work").exists(),
        "work/ is removed without --keep-scans"
    );
}

// Every part of every variant must be judged through capture folders
// without a profile: no part may end in an error.
#[test]
fn unseen_rig_quick_judges_every_part_without_a_profile() {
    let (_dir, out, output) = unseen_quick();
    assert!(
        output.status.success(),
        "eval --unseen-rig failed: {}",
        String::from_utf8_lossy(&output.stderr)
    );
    for p in unseen_parts(&out) {
        assert!(p["error"].is_null(), "part {}: {}", p["id"], p["error"]);
        assert!(p["verdict"].is_string(), "part {}", p["id"]);
    }
}
