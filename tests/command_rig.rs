//! The command rig and resumable scans, end to end through the real binary:
//! a fake hardware rig (`tests/tools/fake-rig.sh`, driven by a profile's
//! `[rig.command]`) that "captures" by copying images the virtual rig wrote,
//! killed mid-scan and resumed; its errors (failing, hanging, bad images);
//! the `[rig.command]` profile checks; and the virtual rig's resumable
//! `--keep-captures`.

use abtf_inspect::abtf::AbtfReader;
use abtf_inspect::profile::{Profile, ProfileError};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const LEDS: usize = 10; // quick.toml
const SITUATIONS: usize = 80;

fn manifest() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"));
    c.current_dir(manifest());
    c
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 temp path")
}

/// The virtual rig's frames of one quick part, made once per test process:
/// what the fake rig "captures".
fn source() -> &'static Path {
    static SRC: OnceLock<PathBuf> = OnceLock::new();
    SRC.get_or_init(|| {
        let tmp = Path::new(env!("CARGO_TARGET_TMPDIR"));
        // Sources of earlier runs whose process is gone.
        for e in std::fs::read_dir(tmp).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name
                .strip_prefix("command-rig-source-")
                .and_then(|p| p.parse::<i32>().ok())
            {
                if unsafe { libc::kill(pid, 0) } != 0 {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let root = tmp.join(format!("command-rig-source-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let caps = root.join("caps");
        let o = bin()
            .args([
                "scan",
                "--profile",
                "quick",
                "--part",
                "SRC-1",
                "--seed",
                "4",
            ])
            .arg("--keep-captures")
            .arg(&caps)
            .arg("--out")
            .arg(root.join("src.abtf"))
            .output()
            .unwrap();
        assert!(o.status.success(), "virtual-rig scan: {}", text(&o));
        caps
    })
}

/// The quick profile with a `[rig.command]` section driving the fake rig.
fn rig_profile(dir: &Path, name: &str, settings: &str) -> PathBuf {
    let script = manifest().join("tests/tools/fake-rig.sh");
    let sc = format!("{:?}", s(&script));
    let quick = std::fs::read_to_string(manifest().join("profiles/quick.toml")).unwrap();
    let text = format!(
        "{quick}\n[rig.command]\n{settings}\n\
         setup = [\"sh\", {sc}, \"setup\"]\n\
         select_led = [\"sh\", {sc}, \"led\", \"{{led}}\"]\n\
         rotate = [\"sh\", {sc}, \"rotate\", \"{{rotary}}\", \"{{rotary_deg}}\"]\n\
         capture = [\"sh\", {sc}, \"capture\", \"{{out}}\"]\n\
         teardown = [\"sh\", {sc}, \"teardown\"]\n"
    );
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

const SETTINGS: &str = "timeout_s = 30.0\nretries = 1\nretry_delay_s = 0.0";

/// `scan --rig command` with the fake rig's state in `state`.
fn scan_cmd(profile: &Path, part: &str, caps: &Path, out: &Path, state: &Path) -> Command {
    std::fs::create_dir_all(state).unwrap();
    let mut c = bin();
    c.args([
        "scan",
        "--rig",
        "command",
        "--profile",
        s(profile),
        "--part",
        part,
    ])
    .args(["--keep-captures", s(caps), "--out", s(out)])
    .env("FAKE_RIG_DIR", state)
    .env("FAKE_RIG_SOURCE", source())
    .env("FAKE_RIG_LEDS", LEDS.to_string());
    c
}

fn log_of(state: &Path) -> Vec<String> {
    std::fs::read_to_string(state.join("log"))
        .unwrap_or_default()
        .lines()
        .map(str::to_string)
        .collect()
}

/// How often each (led, rotary) was captured, from the fake rig's log.
fn captures(log: &[String]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for l in log.iter().filter(|l| l.starts_with("capture ")) {
        *m.entry(l.clone()).or_insert(0) += 1;
    }
    m
}

fn frame_files(dir: &Path) -> usize {
    std::fs::read_dir(dir)
        .map(|rd| {
            rd.flatten()
                .filter(|e| {
                    let n = e.file_name();
                    let n = n.to_string_lossy();
                    n.starts_with("frame_") && n.ends_with(".png")
                })
                .count()
        })
        .unwrap_or(0)
}

fn wait_for(what: &str, child: &mut Child, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        if let Ok(Some(status)) = child.try_wait() {
            panic!("the scan ended ({status}) before {what}");
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Planes and situations identical (the metadata holds times and part ids).
fn assert_same_planes(a: &Path, b: &Path) {
    let ra = AbtfReader::open(a).unwrap();
    let rb = AbtfReader::open(b).unwrap();
    assert_eq!(
        ra.header().situations,
        rb.header().situations,
        "{} vs {}",
        a.display(),
        b.display()
    );
    assert_eq!(ra.plane_count(), rb.plane_count());
    for i in 0..ra.plane_count() {
        assert!(
            ra.plane_bytes(i).unwrap() == rb.plane_bytes(i).unwrap(),
            "plane {i} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
}

#[test]
fn killed_scan_resumes_to_the_same_abtf_capturing_nothing_twice() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let profile = rig_profile(t, "fake", SETTINGS);

    // Uninterrupted, with one transient camera error (retried).
    let (caps_a, abtf_a, state_a) = (t.join("a.captures"), t.join("a.abtf"), t.join("state-a"));
    let o = scan_cmd(&profile, "CMD-1", &caps_a, &abtf_a, &state_a)
        .env("FAKE_RIG_FAIL_CAPTURE", "5")
        .output()
        .unwrap();
    let out = text(&o);
    assert!(o.status.success(), "uninterrupted scan: {out}");
    assert!(out.contains("80 situations (10 θ × 8 φ grid)"), "{out}");
    assert!(
        out.contains("retrying") && out.contains("USB transfer error"),
        "{out}"
    );
    let log_a = log_of(&state_a);
    let caps = captures(&log_a);
    assert_eq!(caps.len(), SITUATIONS, "{log_a:?}");
    assert!(caps.values().all(|&n| n == 1), "{caps:?}");
    let turns = log_a.iter().filter(|l| l.starts_with("rotate")).count();
    assert_eq!(turns, 8, "the table turns once per step: {log_a:?}");
    assert_eq!(log_a.last().map(String::as_str), Some("teardown"));
    // The command rig's ABTF is the virtual rig's (same frames, same geometry).
    let rebuilt = t.join("src-rebuilt.abtf");
    let o = bin()
        .args([
            "build",
            s(source()),
            "--profile",
            "quick",
            "--out",
            s(&rebuilt),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_same_planes(&abtf_a, &rebuilt);
    let meta = AbtfReader::open(&abtf_a).unwrap().header().metadata.clone();
    assert_eq!(
        (meta.rig.as_str(), meta.part_id.as_str()),
        ("command", "CMD-1")
    );

    // Killed (SIGKILL, as a crash) while the 31st capture hangs.
    let (caps_b, abtf_b, state_b) = (t.join("b.captures"), t.join("b.abtf"), t.join("state-b"));
    let mut child = scan_cmd(&profile, "CMD-1", &caps_b, &abtf_b, &state_b)
        .env("FAKE_RIG_HANG_CAPTURE", "31")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let pid_file = state_b.join("hang.pid");
    wait_for("the 31st capture", &mut child, || pid_file.is_file());
    child.kill().unwrap();
    child.wait().unwrap();
    // The hanging capture is the fake rig's own process group: end it too.
    let pid: i32 = std::fs::read_to_string(&pid_file)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    assert_eq!(
        frame_files(&caps_b),
        30,
        "30 captures committed before the kill"
    );
    assert!(!abtf_b.exists(), "no ABTF from a killed scan");
    let listed = std::fs::read_to_string(caps_b.join("capture.csv")).unwrap();
    assert_eq!(
        listed.lines().count(),
        31,
        "capture.csv lists the 30 done:\n{listed}"
    );

    // A plain scan refuses the folder; a resume with another part too.
    let o = scan_cmd(&profile, "CMD-1", &caps_b, &abtf_b, &state_b)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).contains("already holds a scan"), "{}", text(&o));
    let o = scan_cmd(&profile, "CMD-2", &caps_b, &abtf_b, &state_b)
        .arg("--resume")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("holds a scan of part \"CMD-1\", not \"CMD-2\""),
        "{}",
        text(&o)
    );

    // How the rig is driven may change for the resume (here a longer timeout).
    let profile_b = rig_profile(
        t,
        "fake",
        "timeout_s = 45.0\nretries = 1\nretry_delay_s = 0.0",
    );
    let o = scan_cmd(&profile_b, "CMD-1", &caps_b, &abtf_b, &state_b)
        .arg("--resume")
        .output()
        .unwrap();
    let out = text(&o);
    assert!(o.status.success(), "resumed scan: {out}");
    assert!(
        out.contains("resuming: 30 captures already complete"),
        "{out}"
    );
    let log_b = log_of(&state_b);
    let caps = captures(&log_b);
    assert_eq!(caps.len(), SITUATIONS, "{log_b:?}");
    assert!(
        caps.values().all(|&n| n == 1),
        "a situation was captured twice: {:?}",
        caps.iter().filter(|(_, n)| **n > 1).collect::<Vec<_>>()
    );
    assert_same_planes(&abtf_a, &abtf_b);

    // Killed at an arbitrary moment (whatever command or commit is under
    // way): still the same ABTF, and at most the capture in flight repeated.
    let (caps_c, abtf_c, state_c) = (t.join("c.captures"), t.join("c.abtf"), t.join("state-c"));
    let mut child = scan_cmd(&profile, "CMD-1", &caps_c, &abtf_c, &state_c)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    wait_for("50 captures", &mut child, || frame_files(&caps_c) >= 50);
    child.kill().unwrap();
    child.wait().unwrap();
    // Let a command the kill orphaned finish (the fake rig's commands are short).
    std::thread::sleep(Duration::from_millis(300));
    let o = scan_cmd(&profile, "CMD-1", &caps_c, &abtf_c, &state_c)
        .arg("--resume")
        .output()
        .unwrap();
    assert!(o.status.success(), "resumed scan: {}", text(&o));
    let caps = captures(&log_of(&state_c));
    assert_eq!(caps.len(), SITUATIONS);
    let repeated: usize = caps.values().map(|n| n - 1).sum();
    assert!(repeated <= 1, "{repeated} captures repeated: {caps:?}");
    assert_same_planes(&abtf_a, &abtf_c);

    // Resuming a complete folder captures nothing and builds again.
    let before = log_of(&state_c).len();
    let o = scan_cmd(&profile, "CMD-1", &caps_c, &abtf_c, &state_c)
        .arg("--resume")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(log_of(&state_c).len(), before, "no rig command ran");
}

#[test]
fn rig_failures_name_the_command_and_its_stderr() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let run = |profile: &Path, name: &str, env: &[(&str, &str)]| {
        let mut c = scan_cmd(
            profile,
            "ERR-1",
            &t.join(format!("{name}.captures")),
            &t.join(format!("{name}.abtf")),
            &t.join(format!("state-{name}")),
        );
        for (k, v) in env {
            c.env(k, v);
        }
        let t0 = Instant::now();
        let o = c.output().unwrap();
        (o, t0.elapsed().as_secs_f64())
    };
    let fails = |o: &Output, needles: &[&str]| {
        let out = text(o);
        assert_eq!(o.status.code(), Some(2), "{out}");
        assert!(!out.contains("panicked"), "{out}");
        for n in needles {
            assert!(out.contains(n), "message should contain {n:?}:\n{out}");
        }
    };

    // A failing LED driver, retried once: the command line and its stderr.
    let p = rig_profile(t, "retry1", SETTINGS);
    let (o, _) = run(&p, "led", &[("FAKE_RIG_FAIL_LED", "1")]);
    fails(
        &o,
        &[
            "select_led command `sh ",
            "fake-rig.sh led 0`",
            "exit status 4",
            "after 2 attempts",
            "no response on /dev/ttyUSB0",
            "--resume",
        ],
    );
    // A hanging camera is killed at the timeout (with its process group).
    let p = rig_profile(t, "hang", "timeout_s = 0.5\nretries = 0");
    let (o, secs) = run(&p, "hang", &[("FAKE_RIG_HANG_CAPTURE", "1")]);
    fails(
        &o,
        &[
            "capture command `sh ",
            "timed out after 0.5 s and was killed",
            "waiting for trigger",
        ],
    );
    assert!(secs < 20.0, "the hang took {secs} s to end");
    let pid: i32 = std::fs::read_to_string(t.join("state-hang/hang.pid"))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let alive = unsafe { libc::kill(pid, 0) } == 0;
    assert!(
        !alive,
        "the hanging capture (pid {pid}) survived its timeout"
    );
    // A capture that exits 0 without writing an image.
    let p = rig_profile(t, "bad", "retries = 0");
    let (o, _) = run(&p, "bad", &[("FAKE_RIG_BAD_IMAGE", "1")]);
    fails(
        &o,
        &[
            "capture command `sh ",
            "exited 0 but its image does not decode",
        ],
    );
    // No [rig.command] section.
    let (o, _) = run(Path::new("quick"), "none", &[]);
    fails(&o, &["has no [rig.command] section"]);
}

fn parse(text: &str) -> Result<Profile, ProfileError> {
    Profile::from_toml_str(text, Path::new("rig.toml"))
}

#[test]
fn rig_command_section_is_validated_with_dotted_keys() {
    let quick = std::fs::read_to_string(manifest().join("profiles/quick.toml")).unwrap();
    let with = |section: &str| format!("{quick}\n[rig.command]\n{section}\n");
    let ok = parse(&with(
        "capture = [\"cam\", \"--out={out}\", \"--led={led1}\", \"{rotary_deg}\"]\nretries = 0",
    ))
    .unwrap();
    let c = ok.rig.command.as_ref().unwrap();
    assert_eq!(
        (c.retries, c.timeout_s, c.image_format.as_str()),
        (0, 60.0, "png")
    );
    // Written and read back unchanged.
    assert_eq!(parse(&ok.to_toml_string()).unwrap(), ok);
    let key_of = |section: &str| match parse(&with(section)) {
        Err(e @ ProfileError::Invalid { .. }) => {
            (e.key().unwrap_or_default().to_string(), e.to_string())
        }
        other => panic!("{section}: expected an invalid key, got {other:?}"),
    };
    let (k, m) = key_of("capture = [\"cam\", \"{out}\", \"{led}\", \"{rotary}\", \"{lamp}\"]");
    assert_eq!(k, "rig.command.capture[4]", "{m}");
    assert!(m.contains("unknown placeholder {lamp}"), "{m}");
    let (k, m) = key_of("capture = [\"cam\", \"{out}\", \"{rotary}\"]");
    assert_eq!(k, "rig.command.capture", "{m}");
    assert!(m.contains("10 LEDs"), "{m}");
    let (k, _) = key_of(
        "capture = [\"cam\", \"{out}\"]\nselect_led = [\"led\", \"{led}\"]\nrotate = [\"t\", \"{out}\"]",
    );
    assert_eq!(k, "rig.command.rotate[1]");
    let (k, _) =
        key_of("capture = [\"cam\", \"{out}\", \"{led}\", \"{rotary}\"]\ntimeout_s = -1.0");
    assert_eq!(k, "rig.command.timeout_s");
    // Unknown keys are caught by the parser, with their place.
    match parse(&with(
        "capture = [\"cam\", \"{out}\", \"{led}\", \"{rotary}\"]\ntimout_s = 1.0",
    )) {
        Err(ProfileError::Parse { message, .. }) => {
            assert!(message.contains("timout_s"), "{message}")
        }
        other => panic!("expected a parse error, got {other:?}"),
    }
    // rig.kind = "command" needs the section.
    let cmd_kind = quick.replace("kind = \"sim\"", "kind = \"command\"");
    match parse(&cmd_kind) {
        Err(e @ ProfileError::Invalid { .. }) => assert_eq!(e.key(), Some("rig.command")),
        other => panic!("expected invalid rig.command, got {other:?}"),
    }
}

#[test]
fn virtual_rig_keep_captures_resumes_writing_only_what_is_missing() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let caps = t.join("caps");
    let scan = |out: &Path, seed: &str, resume: bool| {
        let mut c = bin();
        c.args([
            "scan",
            "--profile",
            "quick",
            "--part",
            "SIM-1",
            "--seed",
            seed,
        ])
        .args(["--keep-captures", s(&caps), "--out", s(out)]);
        if resume {
            c.arg("--resume");
        }
        c.output().unwrap()
    };
    let first = t.join("first.abtf");
    let o = scan(&first, "2", false);
    assert!(o.status.success(), "{}", text(&o));
    assert!(caps.join("scan.toml").is_file());
    // An interrupted keep: frames lost, one truncated, the table stale.
    for i in [7usize, 40, 79] {
        std::fs::remove_file(caps.join(format!("frame_{i:04}.png"))).unwrap();
    }
    let f12 = caps.join("frame_0012.png");
    let bytes = std::fs::read(&f12).unwrap();
    std::fs::write(&f12, &bytes[..bytes.len() / 3]).unwrap();
    let kept_before = std::fs::metadata(caps.join("frame_0000.png"))
        .unwrap()
        .modified()
        .unwrap();

    let o = scan(&t.join("other.abtf"), "3", true);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        text(&o).contains("seed was \"2\" for that scan, \"3\" now"),
        "{}",
        text(&o)
    );

    let second = t.join("second.abtf");
    let o = scan(&second, "2", true);
    let out = text(&o);
    assert!(o.status.success(), "{out}");
    assert!(
        out.contains("resuming: 76 captures already complete"),
        "{out}"
    );
    assert!(
        out.contains("frame_0012.png"),
        "the damaged frame is named: {out}"
    );
    assert_same_planes(&first, &second);
    assert_eq!(frame_files(&caps), SITUATIONS);
    let kept_after = std::fs::metadata(caps.join("frame_0000.png"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(
        kept_before, kept_after,
        "a complete frame was written again"
    );
    // The kept folder builds like the direct scan (16-bit quantization aside).
    let rebuilt = t.join("rebuilt.abtf");
    let o = bin()
        .args([
            "build",
            s(&caps),
            "--profile",
            "quick",
            "--out",
            s(&rebuilt),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    // A scan without --resume replaces the virtual rig's folder.
    let o = scan(&t.join("third.abtf"), "2", false);
    assert!(o.status.success(), "{}", text(&o));
}
