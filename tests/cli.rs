//! The real binary, driven as the line software would: exit codes, outputs
//! on disk and error messages naming the culprit.

mod common;
use abtf_inspect::abtf::AbtfReader;
use common::check_results;
use std::path::Path;
use std::process::{Command, Output};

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

fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "abtf-inspect {args:?} failed ({:?}):\n{}",
        o.status,
        text(&o)
    );
    text(&o)
}

/// Runs, expects exit status 2 and a message containing `needle`.
fn fails(args: &[&str], needle: &str) {
    let o = run(args);
    let t = text(&o);
    assert_eq!(
        o.status.code(),
        Some(2),
        "abtf-inspect {args:?} should exit 2:\n{t}"
    );
    assert!(
        t.contains(needle),
        "abtf-inspect {args:?}: message should name {needle:?}, got:\n{t}"
    );
    assert!(
        !t.contains("panicked"),
        "abtf-inspect {args:?} panicked:\n{t}"
    );
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn plane(r: &AbtfReader, i: usize) -> Vec<f32> {
    r.plane_f32(i).unwrap_or_else(|e| panic!("plane {i}: {e}"))
}

#[test]
fn quick_scan_info_and_folder_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let direct = dir.path().join("q1.abtf");
    let caps = dir.path().join("caps");
    let truth = dir.path().join("truth.png");
    let out = ok(&[
        "scan",
        "--profile",
        "quick",
        "--part",
        "Q-1",
        "--seed",
        "3",
        "--defect",
        "scratch:x=60,y=50,length=40,angle=30,width=1.5",
        "--keep-captures",
        s(&caps),
        "--truth",
        s(&truth),
        "--out",
        s(&direct),
    ]);
    assert!(out.contains("80 situations (10 θ × 8 φ grid)"), "{out}");
    let info = ok(&["info", s(&direct)]);
    assert!(info.contains("80: 10 θ × 8 φ grid"), "{info}");
    assert!(info.contains("80/80 planes OK"), "{info}");
    assert!(info.contains("Q-1"), "{info}");
    assert!(caps.join("capture.csv").is_file() && caps.join("capture.toml").is_file());
    let mask = image::open(&truth).unwrap().to_luma8();
    assert_eq!(mask.dimensions(), (128, 128));
    assert!(
        mask.pixels().any(|p| p.0[0] == 255),
        "truth mask has no defect pixel"
    );

    // The direct path and the capture-folder path build the same ABTF: the
    // folder holds the very frames the scan built from, quantized to 16 bits.
    let rebuilt = dir.path().join("q1b.abtf");
    ok(&[
        "build",
        s(&caps),
        "--profile",
        "quick",
        "--out",
        s(&rebuilt),
    ]);
    let a = AbtfReader::open(&direct).unwrap();
    let b = AbtfReader::open(&rebuilt).unwrap();
    assert_eq!(a.header().situations, b.header().situations);
    let exposure = 0.01f32; // quick.toml
    let bound = 0.5 / 65535.0 / exposure + 2e-3; // 16-bit PNG step, f16 storage
    let mut worst = (0.0f32, 0, 0);
    for i in 0..a.plane_count() {
        for (k, (x, y)) in plane(&a, i).iter().zip(plane(&b, i)).enumerate() {
            let d = (x - y).abs() / x.abs().max(1.0);
            if d > worst.0 {
                worst = (d, i, k);
            }
        }
    }
    assert!(
        worst.0 <= bound,
        "direct vs folder: plane {} sample {} differs by {} > {bound}",
        worst.1,
        worst.2,
        worst.0
    );
}

#[test]
fn default_scan_reports_480_situations_in_a_20_by_24_grid() {
    let dir = tempfile::tempdir().unwrap();
    let p1 = dir.path().join("p1.abtf");
    ok(&[
        "scan",
        "--profile",
        "profiles/default.toml",
        "--part",
        "P1",
        "--out",
        s(&p1),
    ]);
    let info = ok(&["info", s(&p1)]);
    assert!(info.contains("480: 20 θ × 24 φ grid"), "{info}");
    assert!(info.contains("480/480 planes OK"), "{info}");
}

#[test]
fn builds_the_real_cat_photographs() {
    let dir = tempfile::tempdir().unwrap();
    let cat = dir.path().join("cat.abtf");
    let out = ok(&["build", "samples/psm-cat", "--out", s(&cat)]);
    assert!(
        out.contains("12 situations (scattered), 512×340×3"),
        "{out}"
    );
    let info = ok(&["info", s(&cat)]);
    assert!(info.contains("12/12 planes OK"), "{info}");
}

#[test]
fn demo_runs_end_to_end_on_the_quick_profile() {
    let dir = tempfile::tempdir().unwrap();
    // Identical parts, so that the new good part passes (how good parts
    // differ is `eval`'s measurement).
    let quick = common::quick_identical_parts_file(dir.path());
    let out = ok(&["demo", "--profile", s(&quick), "--out", s(dir.path())]);
    assert!(out.contains("DAMAGED-1: FAIL"), "{out}");
    assert!(out.contains("GOOD-NEW-1: PASS"), "{out}");
    check_results(&dir.path().join("compare-DAMAGED-1"), 1);
    check_results(&dir.path().join("compare-GOOD-NEW-1"), 0);
}

#[test]
fn scan_rotation_places_the_virtual_part_as_told() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.abtf");
    let base = ["scan", "--profile", "quick", "--part", "R", "--seed", "3"];
    let with = |extra: &[&str]| {
        let mut a: Vec<&str> = base.to_vec();
        a.extend_from_slice(extra);
        a.extend_from_slice(&["--out", s(&out)]);
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let placement = || {
        let r = abtf_inspect::abtf::AbtfReader::open(&out).unwrap();
        let sim = r.header().metadata.extra["sim"]["placement"].clone();
        (
            sim["dx_px"].as_f64().unwrap(),
            sim["rotation_deg"].as_f64().unwrap(),
        )
    };
    let args = with(&[]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let (dx, drawn) = placement();
    let args = with(&["--rotation", "-2.5"]);
    ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    // The rotation as given, the shift still the seed's.
    assert_eq!(placement(), (dx, -2.5));
    assert_ne!(drawn, -2.5);
    for bad in ["nan", "200"] {
        let args = with(&["--rotation", bad]);
        fails(
            &args.iter().map(String::as_str).collect::<Vec<_>>(),
            "--rotation",
        );
    }
    let args: Vec<String> = with(&["--rig", "folder:/nonexistent", "--rotation", "1"]);
    fails(
        &args.iter().map(String::as_str).collect::<Vec<_>>(),
        "only applies to the virtual rig",
    );
}

#[test]
fn bad_input_exits_2_naming_the_culprit() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.abtf");
    fails(
        &[
            "scan",
            "--profile",
            "no-such-profile",
            "--part",
            "X",
            "--out",
            s(&out),
        ],
        "no-such-profile",
    );
    fails(
        &[
            "scan",
            "--profile",
            "quick",
            "--part",
            "X",
            "--defect",
            "crack:x=1",
            "--out",
            s(&out),
        ],
        "crack",
    );
    fails(
        &[
            "scan",
            "--profile",
            "quick",
            "--part",
            "X",
            "--rig",
            "laser",
            "--out",
            s(&out),
        ],
        "laser",
    );
    fails(&["build", "no/such/dir", "--out", s(&out)], "no/such/dir");
    fails(&["info", "Cargo.toml"], "Cargo.toml");

    let bad = dir.path().join("bad.toml");
    let text = std::fs::read_to_string("profiles/quick.toml")
        .unwrap()
        .replace("mm_per_px = 0.1", "mm_per_px = -1");
    std::fs::write(&bad, text).unwrap();
    fails(
        &[
            "scan",
            "--profile",
            s(&bad),
            "--part",
            "X",
            "--out",
            s(&out),
        ],
        "rig.mm_per_px",
    );

    // A truncated ABTF is an error, never a panic.
    let good = dir.path().join("g.abtf");
    ok(&[
        "scan",
        "--profile",
        "quick",
        "--part",
        "G",
        "--out",
        s(&good),
    ]);
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.abtf");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    fails(&["info", s(&cut)], "truncated");
    assert!(
        !out.exists(),
        "a failed scan must not leave {}",
        out.display()
    );
}

#[test]
fn golden_then_compare_exit_codes_follow_the_verdict() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n);
    // Identical parts, so that a new good part passes (how good parts
    // differ is `eval`'s measurement).
    let quick_file = common::quick_identical_parts_file(dir.path());
    let quick = s(&quick_file);
    for seed in ["1", "2", "3"] {
        let out = p(&format!("good{seed}.abtf"));
        ok(&[
            "scan",
            "--profile",
            quick,
            "--part",
            &format!("G{seed}"),
            "--seed",
            seed,
            "--out",
            s(&out),
        ]);
    }
    let golden = p("golden");
    let g = ok(&[
        "golden",
        "--out",
        s(&golden),
        s(&p("good1.abtf")),
        s(&p("good2.abtf")),
    ]);
    assert!(g.contains("2 parts"), "{g}");
    let g = ok(&[
        "golden",
        "--out",
        s(&golden),
        "--extend",
        s(&p("good3.abtf")),
    ]);
    assert!(g.contains("3 parts (1 added)"), "{g}");
    fails(
        &["golden", "--out", s(&golden), s(&p("good1.abtf"))],
        "already exists",
    );

    // A damaged part fails with exit 1, a new good part passes with exit 0.
    let bad = p("bad.abtf");
    ok(&[
        "scan",
        "--profile",
        quick,
        "--part",
        "B1",
        "--seed",
        "11",
        "--defect",
        "dent:x=64,y=64,radius=8",
        "--out",
        s(&bad),
    ]);
    let o = run(&[
        "compare",
        "--golden",
        s(&golden),
        "--sample",
        s(&bad),
        "--out",
        s(&p("cmp-bad")),
        "--history",
        s(&p("h.sqlite")),
    ]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "damaged part should fail:\n{}",
        text(&o)
    );
    assert!(text(&o).contains("FAIL"), "{}", text(&o));
    check_results(&p("cmp-bad"), 1);

    let fine = p("fine.abtf");
    ok(&[
        "scan",
        "--profile",
        quick,
        "--part",
        "F1",
        "--seed",
        "12",
        "--out",
        s(&fine),
    ]);
    let o = run(&[
        "compare",
        "--golden",
        s(&golden),
        "--sample",
        s(&fine),
        "--out",
        s(&p("cmp-fine")),
        "--history",
        s(&p("h.sqlite")),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "good part should pass:\n{}",
        text(&o)
    );
    check_results(&p("cmp-fine"), 0);

    // Both inspections are in the history, with the golden version.
    let o = run(&["history", "--db", s(&p("h.sqlite")), "--csv"]);
    assert!(o.status.success(), "{}", text(&o));
    let csv = String::from_utf8_lossy(&o.stdout).to_string();
    let version = serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(p("cmp-fine").join("summary.json")).unwrap(),
    )
    .unwrap()["golden"]["version"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(version.len(), 16, "{version}");
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(
        csv.lines()
            .next()
            .unwrap()
            .ends_with("golden_version,golden_is_current")
    );
    for verdict in ["fail", "pass"] {
        assert!(
            csv.lines()
                .any(|l| l.contains(&format!(",{verdict},"))
                    && l.contains(&format!("{version},yes"))),
            "{verdict}: {csv}"
        );
    }
    // No database yet: an empty history, exit 0.
    let o = run(&["history", "--db", s(&p("none.sqlite"))]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("0 inspections"), "{}", text(&o));
    assert!(!p("none.sqlite").exists(), "listing creates nothing");

    // Arguments out of range are named errors, and an OS error is said once.
    fails(
        &[
            "compare",
            "--golden",
            s(&golden),
            "--sample",
            s(&fine),
            "--out",
            s(&p("cmp-x")),
            "--situations",
            "auto:100000",
            "--no-history",
        ],
        "auto:100000",
    );
    fails(
        &[
            "render",
            s(&fine),
            "--light",
            "95,30",
            "--out",
            s(&p("x.png")),
        ],
        "95",
    );
    // One output rule for every command: render does not replace a folder.
    std::fs::create_dir_all(p("a-folder")).unwrap();
    fails(
        &[
            "render",
            s(&fine),
            "--light",
            "45,0",
            "--backend",
            "cpu",
            "--out",
            s(&p("a-folder")),
        ],
        "not a regular file",
    );
    assert!(p("a-folder").is_dir());
    let o = run(&["info", s(&p("no-such.abtf"))]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(text(&o).matches("os error 2").count(), 1, "{}", text(&o));

    // A part of another product does not register: exit 2, no verdict.
    let other = p("other.toml");
    let t = std::fs::read_to_string("profiles/quick.toml")
        .unwrap()
        .replace("coated-plastic", "woven-textile");
    std::fs::write(&other, t).unwrap();
    let wrong = p("wrong.abtf");
    ok(&[
        "scan",
        "--profile",
        s(&other),
        "--part",
        "W1",
        "--out",
        s(&wrong),
    ]);
    fails(
        &[
            "compare",
            "--golden",
            s(&golden),
            "--sample",
            s(&wrong),
            "--profile",
            quick,
            "--out",
            s(&p("cmp-wrong")),
        ],
        "register",
    );
}
