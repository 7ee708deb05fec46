//! `abtf-inspect calibrate` through the real binary: the rotation centre of
//! a virtual-rig scan whose turntable axis is off the image centre, written
//! into its capture.toml; the chrome-sphere lights written for psm-cat.

use abtf_inspect::rig::folder::read_capture_toml_of;
use std::path::Path;
use std::process::{Command, Output};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_abtf-inspect"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

fn ok(c: &mut Command) -> String {
    let o: Output = c.output().unwrap();
    let t = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{c:?} failed:\n{t}");
    t
}

#[test]
fn rotation_center_is_found_and_written_into_capture_toml() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let truth = [98.3, 92.6];
    let quick =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/quick.toml"))
            .unwrap();
    let text = quick
        .replace("name = \"quick\"", "name = \"off-centre\"")
        .replace(
            "rotation_center_px = [95.5, 95.5]",
            &format!("rotation_center_px = [{}, {}]", truth[0], truth[1]),
        )
        .replace("roi_px = [32, 32, 128, 128]", "roi_px = [40, 30, 112, 112]");
    let profile = t.join("off-centre.toml");
    std::fs::write(&profile, text).unwrap();
    let caps = t.join("caps");
    ok(bin()
        .args(["scan", "--profile"])
        .arg(&profile)
        .args(["--part", "OC-1", "--seed", "6", "--keep-captures"])
        .arg(&caps)
        .arg("--out")
        .arg(t.join("oc.abtf")));
    // Forget the geometry: the folder now assumes the image centre.
    std::fs::write(
        caps.join("capture.toml"),
        "part_id = \"OC-1\"\ntransfer = \"linear\"\n",
    )
    .unwrap();
    let out = ok(bin()
        .args(["calibrate", "center"])
        .arg(&caps)
        .arg("--write"));
    assert!(out.contains("was [95.500, 95.500]"), "{out}");
    let c = read_capture_toml_of(&caps)
        .unwrap()
        .rotation_center_px
        .expect("rotation_center_px written");
    let err = (c[0] - truth[0]).hypot(c[1] - truth[1]);
    assert!(
        err < 0.15,
        "estimated {c:?}, true {truth:?}: {err:.3} px off\n{out}"
    );
    // The other keys are kept, and the folder builds about the new centre.
    let toml = read_capture_toml_of(&caps).unwrap();
    assert_eq!(toml.part_id.as_deref(), Some("OC-1"));
    ok(bin()
        .arg("build")
        .arg(&caps)
        .arg("--out")
        .arg(t.join("rebuilt.abtf")));
}

#[test]
fn chrome_lights_are_written_for_the_cat_in_both_forms() {
    let tmp = tempfile::tempdir().unwrap();
    let lp = tmp.path().join("cat.lp");
    let out = ok(bin()
        .args([
            "calibrate",
            "lights",
            "samples/psm-chrome",
            "--names-from",
            "samples/psm-cat",
            "--compare",
            "samples/psm-cat/cat.lp",
            "--out",
        ])
        .arg(&lp));
    assert!(out.contains("angular error: mean"), "{out}");
    let text = std::fs::read_to_string(&lp).unwrap();
    assert!(text.starts_with("12\ncat_00.png "), "{text}");
    let csv = tmp.path().join("capture.csv");
    ok(bin()
        .args(["calibrate", "lights", "samples/psm-chrome", "--out"])
        .arg(&csv));
    let text = std::fs::read_to_string(&csv).unwrap();
    assert!(
        text.starts_with("file,light_x,light_y,light_z\nchrome_00.png,"),
        "{text}"
    );
    assert_eq!(text.lines().count(), 13);
}
