//! The capture-folder path on a rig no profile was written for, driven
//! through the real binary as a user would: `build DIR` without
//! `--profile`, `golden`, `compare`. The rig differs from every shipped
//! profile in sensor (9 000 e⁻ full well, 6 e⁻ read noise, 12 bits in a
//! 16-bit container with a black level), exposure (per LED ring) and
//! geometry (6 rings × 6 turntable steps of 60°, 112² camera).

mod common;
use abtf_inspect::profile::Profile;
use abtf_inspect::rig::FrameSource;
use abtf_inspect::rig::sim::{DefectSpec, SimRig, rotation_across_tolerance};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const FULL_WELL_E: f64 = 9000.0;
const READ_NOISE_E: f64 = 6.0;
const BLACK_12: f64 = 200.0;
const PLACEMENT_DEG: f64 = 2.5;

/// The rig's scene (the virtual rig's renderer without its own sensor).
/// Parts of one design are identical here (`part_variation = 0`), so that
/// the noise fit can be checked against the sensor: with per-part
/// micro-texture the lower envelope of the part-to-part variance is the
/// texture's, several times the sensor's (conservative for the floor).
fn scene() -> Profile {
    let text = "[profile]\nname = \"unseen-test\"\n\n[rig]\nled_theta_deg = [8.0, 20.0, 32.0, 44.0, 56.0, 68.0]\nrotary_deg = { first = 0.0, step = 60.0, count = 6 }\narc_radius_mm = 150.0\ncamera_px = [112, 112]\nmm_per_px = 0.08\nroi_px = [16, 16, 80, 80]\n\n[sim]\nmaterial = \"coated-plastic\"\npart_variation = 0.0\nplacement_shift_px = 3.0\nplacement_rotation_deg = 2.5\nled_drift = 0.02\nnoise = false\nirradiance = 0.5\n";
    Profile::from_toml_str(text, Path::new("unseen-test.toml")).expect("scene profile")
}

/// How this rig's camera records: 12-bit codes above a black level, shifted
/// into 16-bit PNGs; exposure grows with θ (auto-exposure per ring).
struct Sensor {
    declare: bool,
    /// Black level in 12-bit codes.
    black: f64,
}

fn ring_gain(ring: usize) -> f64 {
    1.0 + 0.25 * ring as f64
}

/// Write part `id` as a capture folder at `dir`.
fn write_capture(
    dir: &Path,
    id: &str,
    seed: u64,
    defects: &[&str],
    rotation: f64,
    sensor: &Sensor,
) {
    write_capture_scaled(dir, id, seed, defects, rotation, sensor, 1.0)
}

/// [`write_capture`] with every exposure × `scale`.
fn write_capture_scaled(
    dir: &Path,
    id: &str,
    seed: u64,
    defects: &[&str],
    rotation: f64,
    sensor: &Sensor,
    scale: f64,
) {
    let profile = scene();
    let specs: Vec<DefectSpec> = defects.iter().map(|d| d.parse().expect("defect")).collect();
    let rig = SimRig::new(&profile, id, seed, specs)
        .expect("sim")
        .with_rotation(rotation);
    std::fs::create_dir_all(dir).unwrap();
    let g = rig.geometry().clone();
    let exposure0 = profile.acquisition.exposure_s;
    let thetas = &profile.rig.led_theta_deg;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x5eed);
    let n = Normal::new(0.0, 1.0).unwrap();
    let mut csv = String::from("file,theta_deg,rotary_deg,exposure_s\n");
    for (i, f) in rig.frames().iter().enumerate() {
        let abtf_inspect::rig::FrameLight::Rig {
            theta_deg,
            rotary_deg,
        } = f.light
        else {
            unreachable!("rig frames")
        };
        let ring = thetas
            .iter()
            .position(|&t| (t - theta_deg).abs() < 1e-9)
            .expect("ring");
        let k = ring_gain(ring) * scale;
        let img = rig.load(i).expect("frame");
        let white = 4095.0 - sensor.black;
        let codes: Vec<u16> = img
            .data
            .iter()
            .map(|&r| {
                let e = (f64::from(r) * k).clamp(0.0, 1.0) * FULL_WELL_E;
                let e = e + e.sqrt() * n.sample(&mut rng) + READ_NOISE_E * n.sample(&mut rng);
                let code = (sensor.black + e / FULL_WELL_E * white)
                    .round()
                    .clamp(0.0, 4095.0);
                (code as u16) * 16
            })
            .collect();
        let name = format!("f{i:03}.png");
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(img.width, img.height, codes)
            .expect("image")
            .save(dir.join(&name))
            .expect("png");
        csv += &format!("{name},{theta_deg},{rotary_deg},{}\n", exposure0 * k);
    }
    std::fs::write(dir.join("capture.csv"), csv).unwrap();
    let mut toml = format!(
        "rotation_center_px = [{:?}, {:?}]\nroi_px = [{}, {}, {}, {}]\nmm_per_px = {:?}\npart_id = \"{id}\"\ntransfer = \"linear\"\n",
        g.rotation_center_px[0],
        g.rotation_center_px[1],
        g.roi_px[0],
        g.roi_px[1],
        g.roi_px[2],
        g.roi_px[3],
        g.mm_per_px
    );
    if sensor.declare {
        toml += &format!(
            "bit_depth = 12\nblack_level = {:?}\nwhite_level = {:?}\nfull_well_e = {FULL_WELL_E:?}\nread_noise_e = {READ_NOISE_E:?}\n",
            sensor.black * 16.0,
            4095.0 * 16.0
        );
    }
    std::fs::write(dir.join("capture.toml"), toml).unwrap();
}

fn bin(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
        .args(args)
        .output()
        .expect("run abtf-inspect")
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

/// Capture and build part `id` without a profile; the ABTF's path.
fn part(
    root: &Path,
    id: &str,
    seed: u64,
    defects: &[&str],
    rotation: f64,
    sensor: &Sensor,
) -> PathBuf {
    let dir = root.join(format!("cap-{id}"));
    write_capture(&dir, id, seed, defects, rotation, sensor);
    build(root, &dir, id)
}

/// `build DIR` without a profile into `root/<id>.abtf`.
fn build(root: &Path, dir: &Path, id: &str) -> PathBuf {
    let out = root.join(format!("{id}.abtf"));
    let o = bin(&["build", s(dir), "--out", s(&out)]);
    assert!(o.status.success(), "build {id}: {}", text(&o));
    out
}

/// `compare` of `sample` against `golden` into `out`.
fn compare(golden: &Path, sample: &Path, out: &Path) -> Output {
    bin(&[
        "compare",
        "--golden",
        s(golden),
        "--sample",
        s(sample),
        "--out",
        s(out),
    ])
}

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn a_rig_without_a_profile_is_calibrated_from_its_golden_parts() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let sensor = Sensor {
        declare: true,
        black: BLACK_12,
    };
    let golden_parts: Vec<PathBuf> = (1..=4)
        .map(|k| {
            let r = rotation_across_tolerance(PLACEMENT_DEG, k, 4);
            part(root, &format!("G{k}"), 100 + k as u64, &[], r, &sensor)
        })
        .collect();
    let golden = root.join("golden");
    let mut args = vec!["golden", "--out", s(&golden)];
    args.extend(golden_parts.iter().map(|p| s(p)));
    let o = bin(&args);
    assert!(o.status.success(), "golden: {}", text(&o));
    if std::env::var_os("ABTF_SHOW").is_some() {
        eprintln!(
            "{}",
            std::fs::read_to_string(golden.join("golden.json")).unwrap_or_default()
        );
    }
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(golden.join("golden.json")).unwrap())
            .unwrap();
    // The settings are the capture defaults, recorded in the model.
    let source = info["settings"]["source"].as_str().unwrap_or("");
    assert!(source.starts_with("defaults"), "settings source {source:?}");
    // The noise fit finds this sensor's noise as the golden frame holds it
    // (after back-rotation and registration, whose interpolation smooths it
    // by up to 4×; part-to-part variation adds to it at bright readings).
    let fit = &info["noise_fit"];
    assert_eq!(fit["method"], "fit", "{fit}");
    let ch0 = &fit["channels"][0];
    let (a, b, c) = (
        ch0["a"].as_f64().unwrap(),
        ch0["b"].as_f64().unwrap(),
        ch0["c"].as_f64().unwrap(),
    );
    for r in [0.1, 0.2, 0.4] {
        let fitted = a * r + b + c * r * r;
        let sensor = r / FULL_WELL_E + (READ_NOISE_E / FULL_WELL_E).powi(2);
        let ratio = fitted / sensor;
        assert!(
            (0.25..4.0).contains(&ratio),
            "fitted variance at reading {r}: {fitted:.3e}, sensor {sensor:.3e} (× {ratio:.2}): {fit}"
        );
    }
    // The exposures per ring are given and agree with the noise.
    let warnings = info["warnings"].to_string();
    assert!(!warnings.contains("exposure"), "{warnings}");
    // Thresholds calibrated from the parts, leave-one-out.
    let cal = &info["thresholds"];
    assert_eq!(cal["method"], "leave-one-out", "{cal}");
    assert_eq!(cal["parts"], 4);
    let high = cal["threshold_high"].as_f64().unwrap();
    assert!((3.0..100.0).contains(&high), "threshold {high}");

    // A good part passes, a scratched one fails: with the calibrated
    // thresholds, and the same per-situation limits.
    let good = part(root, "good", 900, &[], 1.0, &sensor);
    let bad = part(
        root,
        "bad",
        901,
        &["scratch:x=40,y=36,length=30,angle=30,width=1.5"],
        -1.0,
        &sensor,
    );
    let r_good = root.join("r-good");
    let o = compare(&golden, &good, &r_good);
    assert_eq!(
        o.status.code(),
        Some(0),
        "good part: {}\nanomaly: {}",
        text(&o),
        std::fs::read_to_string(r_good.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .map(|v| v["anomaly"].to_string())
            .unwrap_or_default()
    );
    common::check_results(&r_good, 0);
    let sg = summary(&r_good);
    let t = &sg["thresholds"];
    assert!(
        t["source"].as_str().unwrap_or("").starts_with("calibrated"),
        "{t}"
    );
    assert_eq!(t["threshold_high"].as_f64().unwrap(), high);
    // Dark and saturation limits follow each ring's exposure.
    let sat = t["saturation_value_range"].as_array().unwrap();
    let (lo, hi) = (sat[0].as_f64().unwrap(), sat[1].as_f64().unwrap());
    assert!(hi > lo * 1.5, "saturation per situation {lo} … {hi}");
    let r_bad = root.join("r-bad");
    let o = compare(&golden, &bad, &r_bad);
    assert_eq!(o.status.code(), Some(1), "scratched part: {}", text(&o));
    common::check_results(&r_bad, 1);
    assert!(summary(&r_bad)["defect_count"].as_u64().unwrap() >= 1);
}

#[test]
fn undeclared_mixed_exposures_and_a_lone_part_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let sensor = Sensor {
        declare: false,
        black: BLACK_12,
    };
    // The exposures differ per ring and between parts, but capture.csv
    // hides them.
    let parts: Vec<PathBuf> = (1..=3)
        .map(|k| {
            let id = format!("M{k}");
            let dir = root.join(format!("cap-{id}"));
            let scale = if k == 2 { 1.4 } else { 1.0 };
            write_capture_scaled(&dir, &id, 300 + k, &[], 0.0, &sensor, scale);
            let csv = std::fs::read_to_string(dir.join("capture.csv")).unwrap();
            let stripped: String = csv
                .lines()
                .map(|l| l.rsplit_once(',').map_or(l, |(a, _)| a).to_string() + "\n")
                .collect();
            std::fs::write(dir.join("capture.csv"), stripped).unwrap();
            build(root, &dir, &id)
        })
        .collect();
    let golden = root.join("golden");
    let mut args = vec!["golden", "--out", s(&golden)];
    args.extend(parts.iter().map(|p| s(p)));
    let o = bin(&args);
    assert!(o.status.success(), "golden: {}", text(&o));
    let info = std::fs::read_to_string(golden.join("golden.json")).unwrap();
    assert!(
        info.contains("mixed exposures without exposure_s"),
        "no warning about the hidden exposures: {info}"
    );
    // One part: no fit, no calibration, and said so.
    let lone = root.join("lone");
    let o = bin(&["golden", "--out", s(&lone), s(&parts[0])]);
    assert!(o.status.success(), "golden of one part: {}", text(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lone.join("golden.json")).unwrap()).unwrap();
    assert_eq!(info["noise_fit"]["method"], "declared");
    assert!(info["thresholds"].is_null());
    assert!(
        info["warnings"].to_string().contains("too small to fit"),
        "{}",
        info["warnings"]
    );
}

#[test]
fn clipped_blacks_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    // No offset and a short exposure: the dark readings clip at code 0.
    let sensor = Sensor {
        declare: true,
        black: 0.0,
    };
    let dir = root.join("cap-C1");
    write_capture_scaled(&dir, "C1", 501, &[], 0.0, &sensor, 0.002);
    let part = build(root, &dir, "C1");
    let golden = root.join("golden");
    let o = bin(&["golden", "--out", s(&golden), s(&part)]);
    assert!(o.status.success(), "golden: {}", text(&o));
    let info = std::fs::read_to_string(golden.join("golden.json")).unwrap();
    assert!(
        info.contains("clipped blacks"),
        "no clipped-black warning: {info}"
    );
    // compare repeats it. So dark a part may leave too little scored for
    // a verdict (inspection.min_scored_fraction): exit 2, and the results
    // folder says why.
    let r = root.join("r");
    let o = compare(&golden, &part, &r);
    let sj = std::fs::read_to_string(r.join("summary.json")).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&sj).unwrap();
    let invalid = summary["verdict_status"] == "invalid";
    assert!(
        o.status.code().is_some_and(|c| c < 2) || (o.status.code() == Some(2) && invalid),
        "compare: {}",
        text(&o)
    );
    if invalid {
        assert!(text(&o).contains("too dark"), "{}", text(&o));
    }
    assert!(sj.contains("golden model: clipped blacks"), "{sj}");
}
