//! `abtf-inspect bench` end to end on a small plan: the page, the CSV of
//! each knob with its Pareto columns, the NumPy baseline's agreement (or the
//! notice that NumPy is missing). Timings are not asserted (STYLE.md:
//! benchmarks are benchmarks).

use std::path::Path;
use std::process::Command;

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_abtf-inspect")
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn bench_writes_the_page_and_one_csv_per_knob() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench");
    let o = Command::new(bin())
        .args([
            "bench",
            "--quick",
            "--only",
            "resample,numpy",
            "--repeats",
            "1",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("run bench");
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "bench failed: {stderr}");
    let html = read(&out.join("index.html"));
    assert!(html.starts_with("<!DOCTYPE html>"));
    assert!(html.contains("<svg"), "plots");
    assert!(html.contains("Content-Security-Policy"));
    let csv = read(&out.join("resample.csv"));
    let header = csv.lines().next().unwrap();
    assert!(
        header.starts_with("method,back_rotation_s,")
            && header.contains("pareto_back_rotation_s_vs_spot_error_mean_px"),
        "{header}"
    );
    for m in ["nearest", "bilinear", "catmull-rom"] {
        assert!(csv.lines().any(|l| l.starts_with(m)), "{m} missing: {csv}");
    }
    // Some method is on every front.
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    let n = rows[0].len();
    for col in [n - 2, n - 1] {
        assert!(
            rows.iter().any(|r| r[col] == "1"),
            "no Pareto point in column {col}: {csv}"
        );
    }
    let numpy = read(&out.join("numpy.csv"));
    assert!(numpy.contains("ours: scoring stage"), "{numpy}");
    let summary = read(&out.join("summary.md"));
    if summary.contains("Peer baseline skipped") {
        // scripts/test.sh sets this where an interpreter imports numpy.
        assert!(
            std::env::var_os("ABTF_REQUIRE_NUMPY").is_none(),
            "ABTF_REQUIRE_NUMPY is set but the NumPy baseline was skipped: {summary}"
        );
        eprintln!("notice: NumPy is not installed; the baseline was skipped");
        assert!(html.contains("Peer baseline skipped"));
    } else {
        assert!(
            summary.contains("results agree"),
            "NumPy and ours disagree: {summary}"
        );
    }
    // A folder that holds something else is refused.
    let foreign = dir.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("x.txt"), "x").unwrap();
    let o = Command::new(bin())
        .args(["bench", "--quick", "--only", "resample", "--out"])
        .arg(&foreign)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("foreign") && err.contains("index.html"),
        "{err}"
    );
}
