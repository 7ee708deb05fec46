//! Capture folders to ABTF files, through the library API: the conventions of
//! DESIGN.md (turntable sign, ROI, transfer), real photographs, hostile
//! folders, the capture round trip of `scan --keep-captures`, and the
//! streaming promise of the builder.

use abtf_inspect::abtf::{AbtfReader, SampleType};
use abtf_inspect::build::{BuildOptions, BuildReport, build_abtf};
use abtf_inspect::image_buf::ImageF32;
use abtf_inspect::resample::{BackRotation, Resample, back_rotate};
use abtf_inspect::rig::folder::{FolderRig, TeeSource};
use abtf_inspect::rig::{CaptureGeometry, FrameInfo, FrameLight, FrameSource, RigError};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::RwLock;
use std::sync::atomic::{AtomicUsize, Ordering};

// ---------------------------------------------------------------------------
// A counting allocator, for the streaming test: live bytes and live
// allocations of one watched size (the frame size of that test, which no
// other test uses).

struct Counting;

static LIVE_BYTES: AtomicUsize = AtomicUsize::new(0);
static PEAK_BYTES: AtomicUsize = AtomicUsize::new(0);
static WATCH_SIZE: AtomicUsize = AtomicUsize::new(usize::MAX);
static WATCH_LIVE: AtomicUsize = AtomicUsize::new(0);
static WATCH_PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let live = LIVE_BYTES.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK_BYTES.fetch_max(live, Ordering::Relaxed);
            if layout.size() == WATCH_SIZE.load(Ordering::Relaxed) {
                let n = WATCH_LIVE.fetch_add(1, Ordering::Relaxed) + 1;
                WATCH_PEAK.fetch_max(n, Ordering::Relaxed);
            }
        }
        p
    }

    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        unsafe { System.dealloc(p, layout) };
        LIVE_BYTES.fetch_sub(layout.size(), Ordering::Relaxed);
        if layout.size() == WATCH_SIZE.load(Ordering::Relaxed) {
            WATCH_LIVE.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Tests take it shared; the streaming test takes it alone so that its
/// peak-bytes figure is its own.
static EXCLUSIVE: RwLock<()> = RwLock::new(());

fn shared() -> std::sync::RwLockReadGuard<'static, ()> {
    EXCLUSIVE.read().unwrap_or_else(|e| e.into_inner())
}

// ---------------------------------------------------------------------------
// Helpers

fn samples(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("samples")
        .join(name)
}

fn opts(sample_type: SampleType, resample: Resample) -> BuildOptions {
    BuildOptions {
        sample_type,
        resample,
        profile_name: "test".into(),
        extra_metadata: serde_json::Map::new(),
    }
}

fn build(src: &dyn FrameSource, o: &BuildOptions, out: &Path) -> (BuildReport, AbtfReader) {
    let report = build_abtf(src, o, out).unwrap_or_else(|e| panic!("build {}: {e}", out.display()));
    let reader = AbtfReader::open(out).unwrap_or_else(|e| panic!("open {}: {e}", out.display()));
    (report, reader)
}

fn open_err(dir: &Path) -> String {
    match FolderRig::open(dir, None) {
        Ok(_) => panic!("{}: opened, expected an error", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn gray_png(path: &Path, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
    image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]))
        .save(path)
        .unwrap();
}

fn mean_abs(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| f64::from((x - y).abs()))
        .sum::<f64>()
        / a.len() as f64
}

// ---------------------------------------------------------------------------
// (1) rig-conformance: the F is upright in every plane.

/// `expected_albedo.png` / 255, 64 × 64.
fn expected_albedo() -> Vec<f32> {
    let img = image::open(samples("rig-conformance").join("expected_albedo.png"))
        .unwrap()
        .to_luma8();
    assert_eq!(img.dimensions(), (64, 64));
    img.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect()
}

/// A source that reports every rotary angle with the opposite sign: what a
/// builder with the turntable convention backwards would do.
struct Flipped(FolderRig, Vec<FrameInfo>);

impl Flipped {
    fn new(rig: FolderRig) -> Self {
        let frames = rig
            .frames()
            .iter()
            .map(|f| {
                let mut f = f.clone();
                if let FrameLight::Rig {
                    theta_deg,
                    rotary_deg,
                } = f.light
                {
                    f.light = FrameLight::Rig {
                        theta_deg,
                        rotary_deg: -rotary_deg,
                    };
                }
                f
            })
            .collect();
        Self(rig, frames)
    }
}

impl FrameSource for Flipped {
    fn geometry(&self) -> &CaptureGeometry {
        self.0.geometry()
    }
    fn frames(&self) -> &[FrameInfo] {
        &self.1
    }
    fn load(&self, i: usize) -> Result<ImageF32, RigError> {
        self.0.load(i)
    }
    fn describe(&self) -> String {
        "flipped".into()
    }
}

/// Per plane: (θ, φ, mean |plane / (cos θ · 2/π) − albedo| over the luminance
/// of pixels at least 2 px inside the ROI, the largest such error where the
/// albedo is flat within 2 px).
fn albedo_errors(reader: &AbtfReader) -> Vec<(f64, f64, f64, f64)> {
    let albedo = expected_albedo();
    let h = reader.header();
    let ch = h.channels as usize;
    let (w, hh) = (h.width as usize, h.height as usize);
    h.situations
        .situations()
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let plane = reader.plane_f32(i).unwrap();
            let k = s.theta_deg.to_radians().cos() * 2.0 / std::f64::consts::PI;
            let mut sum = 0.0;
            let mut n = 0usize;
            let mut flat_max = 0.0f64;
            for v in 2..hh - 2 {
                for u in 2..w - 2 {
                    let px = &plane[(v * w + u) * ch..][..ch];
                    let got = px.iter().map(|&x| f64::from(x)).sum::<f64>() / ch as f64 / k;
                    let want = albedo[v * w + u];
                    let e = (got - f64::from(want)).abs();
                    sum += e;
                    n += 1;
                    let flat =
                        (v - 2..=v + 2).all(|y| (u - 2..=u + 2).all(|x| albedo[y * w + x] == want));
                    if flat {
                        flat_max = flat_max.max(e);
                    }
                }
            }
            (s.theta_deg, s.phi_deg, sum / n as f64, flat_max)
        })
        .collect()
}

#[test]
fn rig_conformance_f_is_upright_in_every_plane() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let rig = FolderRig::open(&samples("rig-conformance"), None).unwrap();
    assert_eq!(rig.geometry().roi_px, [16, 16, 64, 64]);
    for method in [Resample::Bilinear, Resample::Bicubic, Resample::Nearest] {
        let out = tmp.path().join(format!("{method:?}.abtf"));
        let (report, reader) = build(&rig, &opts(SampleType::F32, method), &out);
        assert_eq!((report.width, report.height, report.channels), (64, 64, 3));
        assert_eq!(report.situations, 15);
        assert_eq!(
            report.grid,
            Some((3, 5)),
            "θ {{10, 40, 70}} × 5 rotary angles"
        );
        let errors = albedo_errors(&reader);
        for &(t, p, e, f) in &errors {
            println!(
                "{method:?} theta {t:4} phi {p:5}: mean |albedo error| {e:.5}, flat max {f:.5}"
            );
        }
        // Measured: the quarter turns differ from the 8-bit expected albedo
        // by a mean of at most 0.0038 (anti-aliased edges of the synthetic
        // frames), the 45° planes by 0.0087 (bilinear), 0.0089 (bicubic),
        // 0.0072 (nearest); where the albedo is flat within 2 px every method
        // is within 0.00098 (the 8-bit quantization of the expected image;
        // bicubic at 45°: 0.0014).
        for &(t, p, mean, flat) in &errors {
            let tol = if p % 90.0 == 0.0 { 0.006 } else { 0.015 };
            assert!(
                mean <= tol,
                "{method:?} θ {t} φ {p}: mean albedo error {mean} > {tol}"
            );
            assert!(
                flat <= 0.002,
                "{method:?} θ {t} φ {p}: flat-region albedo error {flat} > 0.002"
            );
        }
        // Per θ, the five rotary planes agree with the R = 0 (φ = 0) plane.
        // Measured: mean difference ≤ 0.0013 at quarter turns, ≤ 0.0035 at 45°.
        let s = reader.header().situations.situations().to_vec();
        for (i, a) in s.iter().enumerate() {
            let j = s
                .iter()
                .position(|b| b.theta_deg == a.theta_deg && b.phi_deg == 0.0)
                .unwrap();
            let d = mean_abs(&reader.plane_f32(i).unwrap(), &reader.plane_f32(j).unwrap());
            let tol = if a.phi_deg % 90.0 == 0.0 {
                0.003
            } else {
                0.006
            };
            assert!(
                d <= tol,
                "{method:?} θ {} φ {}: differs from φ 0 by {d} > {tol}",
                a.theta_deg,
                a.phi_deg
            );
        }
    }

    // The test can fail: with the rotation sign flipped, the 90° and 270°
    // frames turn the wrong way and the F is upside down or mirrored there.
    let flipped = Flipped::new(rig);
    let out = tmp.path().join("flipped.abtf");
    let (_, reader) = build(&flipped, &opts(SampleType::F32, Resample::Bilinear), &out);
    let errors = albedo_errors(&reader);
    let worst = errors.iter().map(|e| e.2).fold(0.0, f64::max);
    let worst_flat = errors.iter().map(|e| e.3).fold(0.0, f64::max);
    println!("flipped sign: worst mean albedo error {worst:.4}, flat {worst_flat:.4}");
    // Measured: 0.087 mean, against the 0.006 allowed above.
    assert!(
        worst > 0.05,
        "flipped convention still matches: worst error {worst}"
    );
    assert!(
        worst_flat > 0.1,
        "flipped convention still matches: flat error {worst_flat}"
    );
}

// ---------------------------------------------------------------------------
// (2) Back-rotation puts a feature seen at p = c + M(R)(q − c) back at q.

/// A Gaussian dot of σ = 1.5 px centred at (x0, y0), peak 1.
fn dot_image(w: u32, h: u32, x0: f64, y0: f64) -> ImageF32 {
    let mut img = ImageF32::new(w, h, 1);
    for y in 0..h {
        for x in 0..w {
            let r2 = (x as f64 - x0).powi(2) + (y as f64 - y0).powi(2);
            img.data[(y * w + x) as usize] = (-r2 / (2.0 * 1.5 * 1.5)).exp() as f32;
        }
    }
    img
}

#[test]
fn back_rotation_returns_a_dot_to_its_place() {
    let _g = shared();
    let (w, h) = (72u32, 64u32);
    let c = [35.3, 30.8];
    let roi = [10u32, 6, 52, 50];
    for q in [[44.25, 21.5], [20.0, 40.75]] {
        for r_deg in [0.0, 17.0, 45.0, 90.0, 133.7, 200.0, 271.5] {
            let (s, co) = f64::to_radians(r_deg).sin_cos();
            let (dx, dy) = (q[0] - c[0], q[1] - c[1]);
            let p = [c[0] + co * dx + s * dy, c[1] - s * dx + co * dy];
            let frame = dot_image(w, h, p[0], p[1]);
            let rot = BackRotation {
                center_px: c,
                rotary_deg: r_deg,
                roi_px: roi,
            };
            // Where the dot must appear in the plane, and the ideal plane.
            let (u0, v0) = (q[0] - roi[0] as f64, q[1] - roi[1] as f64);
            let ideal = dot_image(roi[2], roi[3], u0, v0);
            for method in [Resample::Nearest, Resample::Bilinear, Resample::Bicubic] {
                let mut plane = vec![0.0; rot.plane_len(1)];
                back_rotate(&frame, &rot, method, &mut plane).unwrap();
                let (mut m, mut mu, mut mv) = (0.0, 0.0, 0.0);
                for v in 0..roi[3] as usize {
                    for u in 0..roi[2] as usize {
                        let a = f64::from(plane[v * roi[2] as usize + u]);
                        m += a;
                        mu += a * u as f64;
                        mv += a * v as f64;
                    }
                }
                let (cu, cv) = (mu / m, mv / m);
                let off = ((cu - u0).powi(2) + (cv - v0).powi(2)).sqrt();
                let max_err = plane
                    .iter()
                    .zip(&ideal.data)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                println!(
                    "{method:?} R {r_deg:6.1} q {q:?}: centroid off by {off:.4} px, max |error| {max_err:.4} of peak 1"
                );
                // Measured over these R and q: centroid within 0.0025 px
                // (bilinear) and 0.0002 px (bicubic); largest pixel error
                // 0.081 (bilinear), 0.019 (bicubic), 0.22 (nearest) of the
                // peak. Nearest may move the whole dot by up to half a pixel
                // per axis (at quarter turns every sample rounds the same
                // way; measured 0.51 px).
                let (tol_off, tol_err) = match method {
                    Resample::Nearest => (0.5 * 2f64.sqrt() + 1e-9, 0.3),
                    Resample::Bilinear => (0.01, 0.1),
                    Resample::Bicubic => (0.002, 0.03),
                };
                assert!(
                    off <= tol_off,
                    "{method:?} R {r_deg}: dot at ({cu:.3}, {cv:.3}), expected ({u0}, {v0})"
                );
                assert!(
                    max_err <= tol_err,
                    "{method:?} R {r_deg}: max error {max_err}"
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------
// (3) psm-cat: real photographs, scattered dome lights, capture.csv or .lp.

/// The directions of cat.lp, normalized, read independently of the library.
fn cat_lp_dirs() -> Vec<(String, [f64; 3])> {
    let text = std::fs::read_to_string(samples("psm-cat").join("cat.lp")).unwrap();
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let n: usize = lines.next().unwrap().trim().parse().unwrap();
    let rows: Vec<_> = lines
        .map(|l| {
            let t: Vec<&str> = l.split_whitespace().collect();
            let v: Vec<f64> = t[t.len() - 3..]
                .iter()
                .map(|x| x.parse().unwrap())
                .collect();
            let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            (t[0].to_string(), [v[0] / len, v[1] / len, v[2] / len])
        })
        .collect();
    assert_eq!(rows.len(), n);
    rows
}

fn check_cat(reader: &AbtfReader, report: &BuildReport) {
    assert_eq!(
        (report.width, report.height, report.channels),
        (512, 340, 3)
    );
    assert_eq!(report.situations, 12);
    assert_eq!(report.grid, None, "scattered lights are not a grid");
    let h = reader.header();
    assert!(h.situations.grid().is_none());
    for (i, (s, (file, d))) in h
        .situations
        .situations()
        .iter()
        .zip(cat_lp_dirs())
        .enumerate()
    {
        let got = s.dir.to_array();
        for k in 0..3 {
            assert!(
                (got[k] - d[k]).abs() < 1e-9,
                "plane {i} ({file}): direction {got:?}, cat.lp says {d:?}"
            );
        }
    }
}

#[test]
fn psm_cat_builds_from_csv_and_from_lp() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let o = opts(SampleType::U16, Resample::Bilinear);
    let rig = FolderRig::open(&samples("psm-cat"), None).unwrap();
    assert_eq!(
        rig.geometry().roi_px,
        [0, 0, 512, 340],
        "dome form: whole image"
    );
    assert_eq!(rig.geometry().part_id, "psm-cat");
    let (report, from_csv) = build(&rig, &o, &tmp.path().join("csv.abtf"));
    check_cat(&from_csv, &report);
    assert_eq!(from_csv.header().metadata.part_id, "psm-cat");
    assert!(from_csv.header().metadata.rig.starts_with("folder:"));
    assert_eq!(from_csv.header().metadata.profile, "test");

    // The .lp file alone, in a folder without capture.csv.
    let lp_dir = tmp.path().join("cat lp");
    std::fs::create_dir(&lp_dir).unwrap();
    for e in std::fs::read_dir(samples("psm-cat")).unwrap() {
        let p = e.unwrap().path();
        if p.file_name().is_some_and(|n| n != "capture.csv") {
            std::fs::copy(&p, lp_dir.join(p.file_name().unwrap())).unwrap();
        }
    }
    let rig = FolderRig::open(&lp_dir, None).unwrap();
    let (report, from_lp) = build(&rig, &o, &tmp.path().join("lp.abtf"));
    check_cat(&from_lp, &report);
    for i in 0..12 {
        assert_eq!(
            from_csv.plane_f32(i).unwrap(),
            from_lp.plane_f32(i).unwrap(),
            "plane {i}: csv and lp builds differ"
        );
    }
}

// ---------------------------------------------------------------------------
// (4) Bad folders: each an error that names the file at fault.

/// A valid rig-form folder `cap/` in a temporary directory: a.png, b.png
/// (4 × 4 grey) and capture.csv.
fn small_folder() -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("cap");
    std::fs::create_dir(&dir).unwrap();
    gray_png(&dir.join("a.png"), 4, 4, |x, y| (x * 40 + y) as u8);
    gray_png(&dir.join("b.png"), 4, 4, |x, y| (y * 40 + x) as u8);
    write_csv(&dir, "file,theta_deg,rotary_deg\na.png,30,0\nb.png,30,90\n");
    (tmp, dir)
}

fn write_csv(dir: &Path, text: &str) {
    std::fs::write(dir.join("capture.csv"), text).unwrap();
}

/// Turns a valid folder into a bad one.
type Spoil<'a> = Box<dyn Fn(&Path) + 'a>;

#[test]
fn bad_folders_are_errors_naming_the_file() {
    let _g = shared();
    assert!(FolderRig::open(&small_folder().1, None).is_ok());
    let header = "file,theta_deg,rotary_deg\n";
    let cases: Vec<(&str, Spoil, Vec<&str>)> = vec![
        (
            "missing image",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\nc.png,30,90\n"))),
            vec!["c.png", "not found"],
        ),
        (
            "corrupt image",
            Box::new(|d| {
                std::fs::write(d.join("b.png"), b"\x89PNG garbage, not an image").unwrap()
            }),
            vec!["b.png"],
        ),
        (
            "wrong size",
            Box::new(|d| gray_png(&d.join("b.png"), 5, 4, |_, _| 0)),
            vec!["b.png", "5x4", "a.png"],
        ),
        (
            "duplicate situation",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\nb.png,30,360\n"))),
            vec!["a.png", "b.png", "same lighting situation"],
        ),
        (
            "same file twice",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\na.png,40,0\n"))),
            vec!["a.png", "twice"],
        ),
        (
            "parent path",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\n../x.png,30,90\n"))),
            vec!["../x.png"],
        ),
        (
            "absolute path",
            Box::new(|d| {
                let abs = d.join("b.png");
                write_csv(d, &format!("{header}a.png,30,0\n{},30,90\n", abs.display()));
            }),
            vec!["b.png", "absolute"],
        ),
        (
            "symlink outside",
            Box::new(|d| {
                let outside = d.parent().unwrap().join("outside.png");
                gray_png(&outside, 4, 4, |_, _| 0);
                std::fs::remove_file(d.join("b.png")).unwrap();
                std::os::unix::fs::symlink(&outside, d.join("b.png")).unwrap();
            }),
            vec!["b.png", "outside the capture folder"],
        ),
        (
            "non-numeric theta",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\nb.png,thirty,90\n"))),
            vec!["capture.csv", "line 3", "b.png", "thirty"],
        ),
        (
            "theta out of range",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\nb.png,91,90\n"))),
            vec!["capture.csv", "b.png", "91"],
        ),
        (
            "non-finite rotary",
            Box::new(|d| write_csv(d, &format!("{header}a.png,30,0\nb.png,30,inf\n"))),
            vec!["capture.csv", "b.png", "rotary_deg"],
        ),
        (
            "bad exposure",
            Box::new(|d| {
                write_csv(
                    d,
                    "file,theta_deg,rotary_deg,exposure_s\na.png,30,0,0.1\nb.png,30,90,0\n",
                )
            }),
            vec!["capture.csv", "b.png", "exposure_s"],
        ),
        (
            "bad intensity",
            Box::new(|d| {
                write_csv(
                    d,
                    "file,theta_deg,rotary_deg,intensity\na.png,30,0,-1\nb.png,30,90,1\n",
                )
            }),
            vec!["capture.csv", "a.png", "intensity"],
        ),
        (
            "zero dome light",
            Box::new(|d| {
                write_csv(
                    d,
                    "file,light_x,light_y,light_z\na.png,0,0,1\nb.png,0,0,0\n",
                )
            }),
            vec!["capture.csv", "b.png", "zero"],
        ),
        (
            "unknown column",
            Box::new(|d| write_csv(d, "file,theta_deg,rotary_deg,exposure\na.png,30,0,1\n")),
            vec!["capture.csv", "exposure"],
        ),
        (
            "lp with zero vector",
            Box::new(|d| {
                std::fs::remove_file(d.join("capture.csv")).unwrap();
                std::fs::write(d.join("lights.lp"), "2\na.png 0 0 1\nb.png 0 0 0\n").unwrap();
            }),
            vec!["lights.lp", "b.png", "zero"],
        ),
        (
            "lp count mismatch",
            Box::new(|d| {
                std::fs::remove_file(d.join("capture.csv")).unwrap();
                std::fs::write(d.join("lights.lp"), "3\na.png 0 0 1\nb.png 0.6 0 0.8\n").unwrap();
            }),
            vec!["lights.lp", "3"],
        ),
        (
            "lp count zero",
            Box::new(|d| {
                std::fs::remove_file(d.join("capture.csv")).unwrap();
                std::fs::write(d.join("lights.lp"), "0\n").unwrap();
            }),
            vec!["lights.lp"],
        ),
        (
            "unknown capture.toml key",
            Box::new(|d| {
                std::fs::write(d.join("capture.toml"), "rotation_centre_px = [1.5, 1.5]\n").unwrap()
            }),
            vec!["capture.toml", "rotation_centre_px"],
        ),
        (
            "bad capture.toml value",
            Box::new(|d| std::fs::write(d.join("capture.toml"), "transfer = \"gamma\"\n").unwrap()),
            vec!["capture.toml", "gamma"],
        ),
        (
            "roi outside the image",
            Box::new(|d| {
                std::fs::write(d.join("capture.toml"), "roi_px = [2, 2, 4, 4]\n").unwrap()
            }),
            vec!["capture.toml", "roi_px"],
        ),
        (
            "no table",
            Box::new(|d| std::fs::remove_file(d.join("capture.csv")).unwrap()),
            vec!["capture.csv", ".lp"],
        ),
    ];
    for (what, spoil, needles) in cases {
        let (_tmp, dir) = small_folder();
        spoil(&dir);
        let err = open_err(&dir);
        println!("{what}: {err}");
        for n in needles {
            assert!(
                err.contains(n),
                "{what}: error does not mention `{n}`: {err}"
            );
        }
    }
}

#[test]
fn a_frame_that_fails_to_decode_aborts_the_build_without_output() {
    let _g = shared();
    let (_tmp, dir) = small_folder();
    let rig = FolderRig::open(&dir, None).unwrap();
    // Spoil the file after open validated its header.
    std::fs::write(dir.join("b.png"), b"not a png any more").unwrap();
    let out = dir.join("out.abtf");
    let err = build_abtf(&rig, &opts(SampleType::F32, Resample::Bilinear), &out)
        .expect_err("build of a spoiled frame")
        .to_string();
    println!("{err}");
    assert!(err.contains("b.png"), "{err}");
    assert!(!out.exists(), "a failed build left {}", out.display());
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("abtf"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
}

// ---------------------------------------------------------------------------
// (5) Decoding: exact sRGB for 8-bit, linear otherwise; intensity and
// exposure divide the image.

fn srgb_eotf(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// One 16 × 16 grey PNG holding every 8-bit code, in a dome-form folder.
fn all_codes_folder(toml: Option<&str>) -> (tempfile::TempDir, PathBuf) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("codes");
    std::fs::create_dir(&dir).unwrap();
    gray_png(&dir.join("codes.png"), 16, 16, |x, y| (y * 16 + x) as u8);
    write_csv(&dir, "file,light_x,light_y,light_z\ncodes.png,0,0,1\n");
    if let Some(t) = toml {
        std::fs::write(dir.join("capture.toml"), t).unwrap();
    }
    (tmp, dir)
}

#[test]
fn eight_bit_images_decode_with_the_exact_srgb_eotf() {
    let _g = shared();
    let (_tmp, dir) = all_codes_folder(None);
    let rig = FolderRig::open(&dir, None).unwrap();
    let img = rig.load(0).unwrap();
    assert_eq!(img.channels, 1);
    for code in 0..256usize {
        let want = srgb_eotf(code as f64 / 255.0) as f32;
        assert_eq!(img.data[code], want, "code {code}");
    }
    // Through a whole f32 build too: the plane is the decoded image.
    let (_, reader) = build(
        &rig,
        &opts(SampleType::F32, Resample::Bicubic),
        &dir.join("c.abtf"),
    );
    assert_eq!(reader.plane_f32(0).unwrap(), img.data);

    let (_tmp, dir) = all_codes_folder(Some("transfer = \"linear\"\n"));
    let img = FolderRig::open(&dir, None).unwrap().load(0).unwrap();
    for code in 0..256usize {
        assert_eq!(img.data[code], code as f32 / 255.0, "linear code {code}");
    }
}

#[test]
fn sixteen_bit_is_linear_unless_told_srgb() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let codes: Vec<u16> = vec![0, 1, 1000, 32768, 50000, 65535];
    image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(6, 1, |x, _| {
        let c = codes[x as usize];
        image::Rgb([c, c / 2, 65535 - c])
    })
    .save(tmp.path().join("w.png"))
    .unwrap();
    write_csv(tmp.path(), "file,theta_deg,rotary_deg\nw.png,0,0\n");
    let img = FolderRig::open(tmp.path(), None).unwrap().load(0).unwrap();
    assert_eq!(img.channels, 3);
    for (x, &c) in codes.iter().enumerate() {
        let want = [c, c / 2, 65535 - c].map(|v| f32::from(v) / 65535.0);
        assert_eq!(img.pixel(x as u32, 0), &want, "pixel {x}");
    }
    std::fs::write(tmp.path().join("capture.toml"), "transfer = \"srgb\"\n").unwrap();
    let img = FolderRig::open(tmp.path(), None).unwrap().load(0).unwrap();
    for (x, &c) in codes.iter().enumerate() {
        let want = srgb_eotf(f64::from(c) / 65535.0) as f32;
        assert_eq!(img.pixel(x as u32, 0)[0], want, "pixel {x}");
    }
}

#[test]
fn intensity_and_exposure_divide_the_image() {
    let _g = shared();
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // Mixed grey and RGB images: the ABTF has 3 channels, grey replicated.
    gray_png(&dir.join("g.png"), 6, 5, |x, y| (x * 30 + y * 7) as u8);
    image::RgbImage::from_fn(6, 5, |x, y| {
        image::Rgb([(x * 40) as u8, (y * 50) as u8, 200])
    })
    .save(dir.join("c.png"))
    .unwrap();
    write_csv(
        dir,
        "file,light_x,light_y,light_z,intensity_r,intensity_g,intensity_b,exposure_s\n\
         g.png,0,0,1,2,4,0.5,0.25\n\
         c.png,0.6,0,0.8,1,1,1,2\n",
    );
    let rig = FolderRig::open(dir, None).unwrap();
    assert_eq!(rig.geometry().channels, 3);
    let raw: Vec<ImageF32> = (0..2).map(|i| rig.load(i).unwrap()).collect();
    assert_eq!(
        raw[0].pixel(2, 1),
        &[raw[0].pixel(2, 1)[0]; 3],
        "grey replicated"
    );
    let divisors = [[2.0 * 0.25, 4.0 * 0.25, 0.5 * 0.25], [2.0; 3]];
    for st in [SampleType::F32, SampleType::U16] {
        let out = dir.join(format!("{}.abtf", st.name()));
        let (_, reader) = build(&rig, &opts(st, Resample::Bilinear), &out);
        // u16: full scale / smallest (intensity × exposure) = 1 / 0.125 maps to 65535.
        let q = if st == SampleType::U16 {
            8.0 / 65535.0 * 0.5 + 1e-7
        } else {
            1e-7
        };
        if st == SampleType::U16 {
            let vs = reader.header().value_scale;
            assert!((vs - 8.0 / 65535.0).abs() < 1e-9, "value_scale {vs}");
        }
        for (i, (img, d)) in raw.iter().zip(&divisors).enumerate() {
            let plane = reader.plane_f32(i).unwrap();
            for (k, (&got, &v)) in plane.iter().zip(&img.data).enumerate() {
                let want = v / d[k % 3] as f32;
                assert!(
                    (got - want).abs() <= q,
                    "{} plane {i} sample {k}: expected {want}, got {got}",
                    st.name()
                );
            }
        }
    }
}

// ---------------------------------------------------------------------------
// (6) scan --keep-captures: the written folder rebuilds the same ABTF.

/// A synthetic turntable rig: a smooth pattern turning with the rotary
/// angle, readings quantized to 12 bits like a sensor, LEDs of different
/// strength and two exposure times.
struct Synth {
    geom: CaptureGeometry,
    frames: Vec<FrameInfo>,
}

impl Synth {
    fn new(camera_px: [u32; 2], channels: u32, thetas: &[f64], rotaries: &[f64]) -> Self {
        let [w, h] = camera_px;
        let mut frames = Vec::new();
        for (ir, &r) in rotaries.iter().enumerate() {
            for (it, &t) in thetas.iter().enumerate() {
                frames.push(FrameInfo {
                    label: format!("theta={t},R={r}"),
                    light: FrameLight::Rig {
                        theta_deg: t,
                        rotary_deg: r,
                    },
                    intensity: Some([1.0 + 0.1 * it as f64, 0.9, 1.05]),
                    exposure_s: Some(if ir % 2 == 0 { 0.004 } else { 0.008 }),
                });
            }
        }
        Self {
            geom: CaptureGeometry {
                camera_px,
                channels,
                rotation_center_px: [(w as f64 - 1.0) / 2.0 + 0.3, (h as f64 - 1.0) / 2.0 - 0.2],
                arc_azimuth_deg: 20.0,
                roi_px: [w / 4, h / 4, w / 2, h / 2],
                mm_per_px: 0.07,
                part_id: "synthetic".into(),
            },
            frames,
        }
    }
}

impl FrameSource for Synth {
    fn geometry(&self) -> &CaptureGeometry {
        &self.geom
    }
    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }
    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        let f = self
            .frames
            .get(index)
            .ok_or_else(|| RigError::Other(format!("no frame {index}")))?;
        let FrameLight::Rig {
            theta_deg,
            rotary_deg,
        } = f.light
        else {
            return Err(RigError::Other("rig frames only".into()));
        };
        let [w, h] = self.geom.camera_px;
        let [cx, cy] = self.geom.rotation_center_px;
        let (s, c) = rotary_deg.to_radians().sin_cos();
        let shade = theta_deg.to_radians().cos();
        let mut img = ImageF32::new(w, h, self.geom.channels);
        let ch = self.geom.channels as usize;
        for y in 0..h {
            for x in 0..w {
                // Part coordinates of this pixel: invert p = c + M(R)(q − c).
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let (qx, qy) = (c * dx - s * dy, s * dx + c * dy);
                let i = img.index(x, y);
                for k in 0..ch {
                    let v = 0.5 + 0.4 * ((qx * 0.21 + k as f64).sin() * (qy * 0.17).cos());
                    img.data[i + k] = ((v * shade * 4095.0).round() / 4095.0) as f32;
                }
            }
        }
        Ok(img)
    }
    fn describe(&self) -> String {
        "synthetic".into()
    }
}

/// Build `src` through a [`TeeSource`] into a capture folder, build the
/// folder, and compare the two ABTFs. Returns the worst plane difference as
/// a fraction of its 16-bit quantization bound.
fn round_trip(src: &dyn FrameSource, what: &str) -> f32 {
    let tmp = tempfile::tempdir().unwrap();
    let caps = tmp.path().join("captures");
    let o = opts(SampleType::F32, Resample::Bilinear);
    let tee = TeeSource::new(src, &caps).unwrap();
    let (direct_report, direct) = build(&tee, &o, &tmp.path().join("direct.abtf"));
    tee.finish().unwrap();

    let folder = FolderRig::open(&caps, None).unwrap();
    assert_eq!(
        folder.geometry(),
        src.geometry(),
        "{what}: geometry through capture.toml"
    );
    let (folder_report, rebuilt) = build(&folder, &o, &tmp.path().join("folder.abtf"));
    assert_eq!(folder_report.grid, direct_report.grid, "{what}");
    let (a, b) = (direct.header(), rebuilt.header());
    assert_eq!(
        (a.width, a.height, a.channels),
        (b.width, b.height, b.channels),
        "{what}"
    );
    assert_eq!(
        (a.mm_per_px, a.value_scale),
        (b.mm_per_px, b.value_scale),
        "{what}"
    );
    assert_eq!(a.metadata.part_id, b.metadata.part_id, "{what}");
    assert_eq!(a.situations, b.situations, "{what}");
    // 16-bit PNGs: each reading moves by at most half a step, and bilinear
    // weights are positive and sum to one, so a plane sample moves by at
    // most gain × 0.5 / 65535, gain = 1 / (intensity × exposure).
    let alpha = src.geometry().arc_azimuth_deg;
    let mut worst = 0.0f32;
    for (i, s) in a.situations.situations().iter().enumerate() {
        let frame = src
            .frames()
            .iter()
            .find(|f| match f.light {
                FrameLight::Rig {
                    theta_deg,
                    rotary_deg,
                } => {
                    theta_deg == s.theta_deg
                        && abtf_inspect::lighting::rig_phi_deg(alpha, rotary_deg) == s.phi_deg
                }
                FrameLight::Dome { .. } => false,
            })
            .unwrap_or_else(|| panic!("{what}: no frame for plane {i}"));
        let smallest = frame
            .intensity
            .unwrap_or([1.0; 3])
            .iter()
            .copied()
            .fold(f64::MAX, f64::min);
        let gain = 1.0 / (smallest * frame.exposure_s.unwrap_or(1.0));
        // Plus f32 rounding of the readings and of the division (≤ 1e-7).
        let tol = (gain * (0.5 / 65535.0 + 1e-7)) as f32;
        let (pa, pb) = (direct.plane_f32(i).unwrap(), rebuilt.plane_f32(i).unwrap());
        for (k, (x, y)) in pa.iter().zip(&pb).enumerate() {
            assert!(
                (x - y).abs() <= tol,
                "{what}, plane {i} sample {k}: direct {x}, from folder {y} (tolerance {tol})"
            );
            worst = worst.max((x - y).abs() / tol);
        }
    }
    println!("{what}: worst difference {worst:.3} of the 16-bit bound");
    worst
}

#[test]
fn kept_captures_rebuild_the_same_abtf() {
    let _g = shared();
    for channels in [1, 3] {
        let src = Synth::new(
            [61, 53],
            channels,
            &[15.0, 45.0, 75.0],
            &[0.0, 30.0, 90.0, 200.0],
        );
        round_trip(&src, &format!("synthetic, {channels} channels"));
    }
}

#[test]
fn kept_sim_captures_rebuild_the_same_abtf() {
    let _g = shared();
    let profile = abtf_inspect::profile::Profile::builtin("quick").expect("the quick profile");
    let sim = abtf_inspect::rig::sim::SimRig::new(&profile, "P-round-trip", 7, Vec::new()).unwrap();
    round_trip(&sim, "sim, quick profile");
}

// ---------------------------------------------------------------------------
// (7) Streaming: the builder never holds all frames.

#[test]
fn build_streams_frames() {
    let _g = EXCLUSIVE.write().unwrap_or_else(|e| e.into_inner());
    let threads = 2;
    // An odd frame size no other allocation in this binary has.
    let (w, h) = (509u32, 487u32);
    let frame_bytes = (w * h) as usize * 4;
    let src = Synth::new(
        [w, h],
        1,
        &[10.0, 30.0, 50.0, 70.0, 85.0],
        &[0.0, 45.0, 90.0, 135.0, 180.0, 225.0, 270.0, 315.0],
    );
    let plane_bytes = (w / 2 * (h / 2)) as usize * 4;
    let all_frames = frame_bytes * src.frames.len();
    let tmp = tempfile::tempdir().unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    WATCH_SIZE.store(frame_bytes, Ordering::SeqCst);
    WATCH_PEAK.store(WATCH_LIVE.load(Ordering::SeqCst), Ordering::SeqCst);
    let base = LIVE_BYTES.load(Ordering::SeqCst);
    PEAK_BYTES.store(base, Ordering::SeqCst);
    let report = pool
        .install(|| {
            build_abtf(
                &src,
                &opts(SampleType::U16, Resample::Bicubic),
                &tmp.path().join("s.abtf"),
            )
        })
        .unwrap();
    let peak = PEAK_BYTES.load(Ordering::SeqCst) - base;
    let frames_alive = WATCH_PEAK.load(Ordering::SeqCst);
    WATCH_SIZE.store(usize::MAX, Ordering::SeqCst);
    println!(
        "{} frames of {frame_bytes} B ({all_frames} B in all), {threads} threads: at most {frames_alive} frames alive, peak {peak} B above baseline, {:.2} s",
        report.situations, report.seconds
    );
    assert_eq!(report.situations, 40);
    assert!(
        frames_alive <= threads,
        "{frames_alive} frames alive at once with {threads} threads"
    );
    // Per thread one frame, one plane and the writer's bounded conversion
    // buffer; allow for the sample-type conversion and rayon's own state.
    let bound = threads * (frame_bytes + 2 * plane_bytes) + (8 << 20);
    assert!(
        peak <= bound,
        "peak {peak} B above baseline, bound {bound} B"
    );
    assert!(
        peak < all_frames / 3,
        "peak {peak} B is not far below all frames ({all_frames} B)"
    );
}
