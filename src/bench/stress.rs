//! The numerical stability suite (issue 8, item 3): the inputs where
//! floating point and integer arithmetic break, each run through the real
//! code paths, with the rule that nothing panics, nothing returns NaN, and
//! the error that remains is measured and reported.
//!
//! Every case is a function returning a [`StressOutcome`]: what the code
//! does in that case (documented in `docs/stability.md`), the worst error
//! measured, and any check that failed (with the input that made it fail).
//! `tests/stress.rs` runs them at [`Size::Quick`] (CI); `abtf-inspect bench
//! --stress` runs them at [`Size::Long`] (10,000 golden parts, finer angle
//! sweeps, more registration cases) and writes `stress.csv`.
//!
//! The cases:
//!
//! - [`angles`]: θ/φ ↔ direction, wrapping and grid weights exactly at the
//!   pole, the horizon, the nadir and the φ wrap, and within 1e-7° of them;
//! - [`scattered_near_duplicates`]: interpolation weights of scattered
//!   (dome) tables whose directions nearly coincide;
//! - [`golden_many_parts`] and [`running_stats`]: the golden model over
//!   1,000 / 10,000 parts (built, then extended) and the Welford primitive
//!   over 10⁵ / 10⁷ values, against a double-double reference;
//! - [`f16_extremes`]: f16 overflow and underflow, bright specular peaks;
//! - [`saturated_and_zero`]: saturated and all-zero pixels through compare;
//! - [`near_zero_spread`]: spreads at and near zero (no division by zero);
//! - [`registration_extremes`]: placement errors far out of range, empty
//!   and non-finite images;
//! - [`nonfinite_inputs`]: NaN and ±∞ in f32 inputs everywhere they enter;
//! - [`tiny_images`]: 1×1 images through every stage;
//! - [`large_offsets`]: file layouts whose offsets pass 4 GiB, by
//!   arithmetic.

use super::table::KnobTable;
use crate::abtf::{
    AbtfHeader, AbtfReader, F16_MAX, Layout, MAX_DIM, MAX_SITUATIONS, Metadata, SampleType,
    offsets, write_abtf,
};
use crate::golden::{
    GoldenModel, GoldenOptions, NoiseModel, RunningStats, build_golden, extend_golden,
};
use crate::image_buf::ImageF32;
use crate::inspect::deviation::{PixelAccum, ScoreLimits, SpreadModel, Unscored, pixel_z};
use crate::inspect::{CompareOptions, RegisterOptions, Rigid, compare, register};
use crate::lighting::{
    Situation, SituationTable, angles_from_dir, dir_from_angles, horizon_visibility, rig_phi_deg,
    wrap_deg,
};
use crate::profile::Profile;
use crate::resample::BackRotation;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// How long a case runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// The CI sizes (all cases together well under 20 s on 2 cores).
    Quick,
    /// `bench --stress`.
    Long,
}

impl Size {
    fn pick<T>(self, quick: T, long: T) -> T {
        match self {
            Size::Quick => quick,
            Size::Long => long,
        }
    }
}

/// The result of one case.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StressOutcome {
    pub name: String,
    /// No check failed (a gap alone does not fail a case).
    pub passed: bool,
    /// What the code does in this case.
    pub behaviour: String,
    /// Worst errors measured, by label.
    pub worst: Vec<(String, f64)>,
    /// Failed checks (the first few), each naming its input.
    pub failures: Vec<String>,
    /// Findings worth knowing that are not failures.
    pub notes: Vec<String>,
    /// What could not be tested, and why.
    pub gap: Option<String>,
    pub checks: usize,
    pub seconds: f64,
}

impl StressOutcome {
    /// The worst value of `label`, if measured.
    pub fn worst_of(&self, label: &str) -> Option<f64> {
        self.worst.iter().find(|w| w.0 == label).map(|w| w.1)
    }

    /// One line for a failed assertion in a test.
    pub fn report(&self) -> String {
        format!(
            "{}: {} of {} checks failed: {}{}",
            self.name,
            self.failures.len(),
            self.checks,
            self.failures.join("; "),
            self.gap
                .as_ref()
                .map(|g| format!(" (gap: {g})"))
                .unwrap_or_default()
        )
    }
}

/// Accumulates the checks of one case.
struct Check {
    out: StressOutcome,
    more: usize,
    t0: Instant,
}

const MAX_FAILURES: usize = 20;

impl Check {
    fn new(name: &str, behaviour: &str) -> Self {
        Self {
            out: StressOutcome {
                name: name.to_string(),
                behaviour: behaviour.to_string(),
                ..StressOutcome::default()
            },
            more: 0,
            t0: Instant::now(),
        }
    }

    fn ok(&mut self, cond: bool, what: impl FnOnce() -> String) {
        self.out.checks += 1;
        if !cond {
            if self.out.failures.len() < MAX_FAILURES {
                self.out.failures.push(what());
            } else {
                self.more += 1;
            }
        }
    }

    /// Record `v` under `label`, keeping the largest (NaN counts as a
    /// failure: a worst error must be a number).
    fn worst(&mut self, label: &str, v: f64) {
        if v.is_nan() {
            self.ok(false, || format!("{label} is NaN"));
            return;
        }
        match self.out.worst.iter_mut().find(|w| w.0 == label) {
            Some(w) => w.1 = w.1.max(v),
            None => self.out.worst.push((label.to_string(), v)),
        }
    }

    fn note(&mut self, n: impl Into<String>) {
        self.out.notes.push(n.into());
    }

    fn finish(mut self) -> StressOutcome {
        if self.more > 0 {
            self.out
                .failures
                .push(format!("… and {} more failed checks", self.more));
        }
        self.out.passed = self.out.failures.is_empty();
        self.out.seconds = self.t0.elapsed().as_secs_f64();
        self.out
    }
}

/// A scratch folder for the cases: in `/dev/shm` when there is one (the
/// golden case writes 10,000 small files, each synced), else `fallback`.
pub fn scratch_dir(fallback: &Path) -> PathBuf {
    let shm = Path::new("/dev/shm");
    if shm.is_dir() {
        let d = shm.join(format!("abtf-stress-{}", std::process::id()));
        if std::fs::create_dir_all(&d).is_ok() {
            return d;
        }
    }
    fallback.to_path_buf()
}

/// Run every case (each isolated: a panic fails that case only).
pub fn run_all(size: Size, dir: &Path, progress: &dyn Fn(&str)) -> Vec<StressOutcome> {
    let _ = std::fs::create_dir_all(dir);
    type Case<'a> = (&'static str, Box<dyn Fn() -> StressOutcome + 'a>);
    let cases: Vec<Case<'_>> = vec![
        ("angles", Box::new(move || angles(size))),
        (
            "scattered_near_duplicates",
            Box::new(move || scattered_near_duplicates(size)),
        ),
        ("running_stats", Box::new(move || running_stats(size))),
        (
            "golden_many_parts",
            Box::new(move || golden_many_parts(size, &dir.join("golden"))),
        ),
        ("f16_extremes", Box::new(|| f16_extremes(&dir.join("f16")))),
        (
            "saturated_and_zero",
            Box::new(|| saturated_and_zero(&dir.join("saturated"))),
        ),
        (
            "near_zero_spread",
            Box::new(|| near_zero_spread(&dir.join("spread"))),
        ),
        (
            "registration_extremes",
            Box::new(move || registration_extremes(size)),
        ),
        (
            "nonfinite_inputs",
            Box::new(|| nonfinite_inputs(&dir.join("nonfinite"))),
        ),
        ("tiny_images", Box::new(|| tiny_images(&dir.join("tiny")))),
        ("large_offsets", Box::new(large_offsets)),
    ];
    cases
        .into_iter()
        .map(|(name, f)| {
            let t = Instant::now();
            let out = match std::panic::catch_unwind(AssertUnwindSafe(f)) {
                Ok(o) => o,
                Err(p) => {
                    let msg = p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_else(|| "panic".into());
                    StressOutcome {
                        name: name.into(),
                        passed: false,
                        failures: vec![format!("PANIC: {msg}")],
                        seconds: t.elapsed().as_secs_f64(),
                        ..StressOutcome::default()
                    }
                }
            };
            progress(&format!(
                "stress: {name}: {} ({} checks, {:.1} s){}",
                if out.passed { "passed" } else { "FAILED" },
                out.checks,
                out.seconds,
                out.gap
                    .as_ref()
                    .map(|g| format!("; gap: {g}"))
                    .unwrap_or_default()
            ));
            out
        })
        .collect()
}

/// The outcomes as a table (`stress.csv`, a section of the page).
pub fn table(outcomes: &[StressOutcome]) -> KnobTable {
    let mut t = KnobTable::new(
        "stress",
        "Numerical stability suite (long sizes)",
        &[
            "case",
            "passed",
            "checks",
            "seconds",
            "worst_errors",
            "behaviour",
            "failures",
            "notes",
            "gap",
        ],
    );
    t.description = vec![
        "Each case: no panic, no NaN in any output, and the worst error measured (docs/stability.md documents every case).".into(),
    ];
    for o in outcomes {
        let worst: Vec<String> = o
            .worst
            .iter()
            .map(|(l, v)| format!("{l} {v:.3e}"))
            .collect();
        t.push(vec![
            o.name.clone().into(),
            if o.passed { "yes" } else { "NO" }.into(),
            o.checks.into(),
            o.seconds.into(),
            worst.join("; ").into(),
            o.behaviour.clone().into(),
            o.failures.join("; ").into(),
            o.notes.join("; ").into(),
            o.gap.clone().unwrap_or_default().into(),
        ]);
    }
    t
}

// ---------------------------------------------------------------------------
// Double-double reference arithmetic (Dekker, Knuth): ~106-bit sums and
// products, enough to hold the exact sum of 10⁷ f32 values.

#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Dd {
    pub hi: f64,
    pub lo: f64,
}

fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    let bb = s - a;
    (s, (a - (s - bb)) + (b - bb))
}

fn quick_two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    (s, b - (s - a))
}

impl std::ops::Add for Dd {
    type Output = Dd;

    fn add(self, o: Dd) -> Dd {
        let (s, e) = two_sum(self.hi, o.hi);
        let (t, f) = two_sum(self.lo, o.lo);
        let (s, e) = quick_two_sum(s, e + t);
        let (hi, lo) = quick_two_sum(s, e + f);
        Dd { hi, lo }
    }
}

impl std::ops::Neg for Dd {
    type Output = Dd;

    fn neg(self) -> Dd {
        Dd {
            hi: -self.hi,
            lo: -self.lo,
        }
    }
}

impl std::ops::Sub for Dd {
    type Output = Dd;

    fn sub(self, o: Dd) -> Dd {
        self + (-o)
    }
}

impl std::ops::Mul for Dd {
    type Output = Dd;

    fn mul(self, o: Dd) -> Dd {
        let p = self.hi * o.hi;
        let e = self.hi.mul_add(o.hi, -p);
        let e = e + (self.hi * o.lo + self.lo * o.hi);
        let (hi, lo) = quick_two_sum(p, e);
        Dd { hi, lo }
    }
}

impl Dd {
    pub fn from(v: f64) -> Self {
        Self { hi: v, lo: 0.0 }
    }

    pub fn div_f64(self, d: f64) -> Dd {
        let q1 = self.hi / d;
        let r = self - Dd::from(q1) * Dd::from(d);
        let q2 = r.hi / d;
        let (hi, lo) = quick_two_sum(q1, q2);
        Dd { hi, lo }
    }

    pub fn to_f64(self) -> f64 {
        self.hi + self.lo
    }
}

/// Exact-as-possible mean and M2 of `xs` (double-double, two passes).
pub fn reference_mean_m2(xs: impl Iterator<Item = f64> + Clone) -> (Dd, Dd, usize) {
    let mut sum = Dd::default();
    let mut n = 0usize;
    for x in xs.clone() {
        sum = sum + Dd::from(x);
        n += 1;
    }
    if n == 0 {
        return (Dd::default(), Dd::default(), 0);
    }
    let mean = sum.div_f64(n as f64);
    let mut m2 = Dd::default();
    for x in xs {
        let d = Dd::from(x) - mean;
        m2 = m2 + d * d;
    }
    (mean, m2, n)
}

// ---------------------------------------------------------------------------
// Synthetic ABTFs.

fn header(w: u32, h: u32, ch: u32, st: SampleType, table: SituationTable, id: &str) -> AbtfHeader {
    AbtfHeader {
        width: w,
        height: h,
        channels: ch,
        sample_type: st,
        value_scale: match st {
            SampleType::U8 => 100.0 / 255.0,
            SampleType::U16 => 100.0 / 65535.0,
            SampleType::F16 | SampleType::F32 => 1.0,
        },
        mm_per_px: 0.1,
        situations: table,
        metadata: Metadata {
            part_id: id.to_string(),
            profile: "quick".into(),
            rig: "stress".into(),
            ..Metadata::default()
        },
    }
}

/// A textured level in ABTF units (about 20..60): sinusoids of several
/// directions plus fine value noise, so registration is well conditioned.
fn texture(x: f64, y: f64) -> f64 {
    const WAVES: [(f64, f64, f64); 5] = [
        (9.0, 0.3, 0.1),
        (13.0, 1.3, 1.7),
        (17.0, 2.1, 0.4),
        (7.0, 2.9, 2.2),
        (23.0, 0.8, 3.0),
    ];
    let t: f64 = WAVES
        .iter()
        .map(|&(wl, dir, phase)| {
            let k = std::f64::consts::TAU / wl;
            (k * (x * dir.cos() + y * dir.sin()) + phase).sin()
        })
        .sum::<f64>()
        / 2.5;
    let h = ((x * 12.9898 + y * 78.233).sin() * 43_758.545_3).fract();
    40.0 * (1.0 + 0.3 * t) + 3.0 * h
}

fn small_table() -> SituationTable {
    SituationTable::from_grid(&[20.0, 50.0], &[0.0, 90.0, 180.0, 270.0])
}

/// Write a part whose plane `k` at pixel (x, y) is `f(x, y, k)`.
fn write_part(
    path: &Path,
    w: u32,
    h: u32,
    table: &SituationTable,
    st: SampleType,
    f: impl Fn(u32, u32, usize) -> f32,
) -> Result<(), String> {
    let planes: Vec<Vec<f32>> = (0..table.len())
        .map(|k| {
            let mut p = Vec::with_capacity((w * h) as usize);
            for y in 0..h {
                for x in 0..w {
                    p.push(f(x, y, k));
                }
            }
            p
        })
        .collect();
    let id = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    write_abtf(path, header(w, h, 1, st, table.clone(), &id), &planes).map_err(|e| e.to_string())
}

/// Overwrite f32 samples (plane, index) of `path` with `value` and fix
/// the plane and header checksums: a file this crate would never write.
pub fn poke_f32(path: &Path, samples: &[(usize, usize)], value: f32) -> Result<(), String> {
    let r = AbtfReader::open(path).map_err(|e| e.to_string())?;
    if r.header().sample_type != SampleType::F32 {
        return Err(format!("{}: not an f32 file", path.display()));
    }
    let layout = *r.layout();
    drop(r);
    let mut b = std::fs::read(path).map_err(|e| e.to_string())?;
    let mut planes: Vec<usize> = samples.iter().map(|s| s.0).collect();
    planes.sort_unstable();
    planes.dedup();
    for &(plane, i) in samples {
        let at = layout
            .plane_offset(plane as u64)
            .ok_or("plane out of range")? as usize
            + 4 * i;
        b.get_mut(at..at + 4)
            .ok_or("sample out of range")?
            .copy_from_slice(&value.to_le_bytes());
    }
    for plane in planes {
        let start = layout.plane_offset(plane as u64).ok_or("plane")? as usize;
        let crc = crc32fast::hash(&b[start..start + layout.plane_bytes as usize]);
        let e =
            layout.entry_offset(plane as u64).ok_or("entry")? as usize + offsets::entry::PLANE_CRC;
        b[e..e + 4].copy_from_slice(&crc.to_le_bytes());
    }
    let h = layout.header_crc_offset as usize;
    let crc = crc32fast::hash(&b[..h]);
    b[h..h + 4].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(path, b).map_err(|e| e.to_string())
}

fn quick_profile() -> Profile {
    // The shipped quick profile always parses (tested in profile).
    Profile::builtin("quick").unwrap_or_else(|| {
        Profile::from_toml_str("", Path::new("quick.toml")).unwrap_or_else(|e| panic!("{e}"))
    })
}

fn golden_options() -> GoldenOptions {
    let p = quick_profile();
    let mut go = GoldenOptions::from_profile(&p);
    go.register = CompareOptions::from_profile(&p).register;
    go.replace = true;
    go
}

/// Keys of summary.json that are null by design: the profile's source file
/// (a shipped profile has none) and the coarse-to-fine summary (off).
const NULLABLE: [&str; 7] = [
    "summary.registration.angular",
    "summary.profile.source",
    "summary.situations.coarse",
    "summary.golden.noise_fit",
    "summary.golden.settings_source",
    "summary.thresholds.calibration",
    "summary.thresholds.calibration.tail",
];

/// Every number of a JSON value is finite (serde_json writes NaN and ±∞ as
/// null, so a null where a number belongs is also reported).
fn json_nulls(v: &serde_json::Value, at: &str, out: &mut Vec<String>) {
    match v {
        serde_json::Value::Null => out.push(at.to_string()),
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                json_nulls(x, &format!("{at}[{i}]"), out);
            }
        }
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                json_nulls(x, &format!("{at}.{k}"), out);
            }
        }
        _ => {}
    }
}

/// Run compare and check its outputs for NaN: the anomaly map, every
/// defect number, the summary (no nulls where numbers belong) and the CSVs.
fn compare_checked(
    c: &mut Check,
    label: &str,
    golden: &Path,
    sample: &Path,
    out: &Path,
) -> Option<crate::inspect::CompareResult> {
    compare_checked_as(c, label, golden, sample, out, true)
}

/// [`compare_checked`]; with `strict` false, infinite (not NaN) scores are
/// recorded as findings instead of failures.
fn compare_checked_as(
    c: &mut Check,
    label: &str,
    golden: &Path,
    sample: &Path,
    out: &Path,
    strict: bool,
) -> Option<crate::inspect::CompareResult> {
    let p = quick_profile();
    let opts = CompareOptions::from_profile(&p);
    match compare(golden, sample, &p, out, &opts) {
        Ok(r) => {
            if !strict {
                let nan = r.anomaly.data.iter().filter(|v| v.is_nan()).count();
                c.ok(nan == 0, || format!("{label}: {nan} NaN anomaly values"));
                let inf = r.anomaly.data.iter().filter(|v| v.is_infinite()).count();
                let worst = r
                    .situations
                    .iter()
                    .filter(|s| !s.score.max_score.is_finite())
                    .count();
                if inf > 0 || worst > 0 {
                    c.note(format!(
                        "finding: {label}: {inf} anomaly values and the largest score of {worst} situations are infinite (summary.json then holds null for anomaly.max_score)"
                    ));
                }
                return Some(r);
            }
            let bad = r.anomaly.data.iter().filter(|v| !v.is_finite()).count();
            c.ok(bad == 0, || {
                format!("{label}: {bad} non-finite anomaly values")
            });
            for d in &r.defects {
                let nums = [
                    f64::from(d.peak_score),
                    f64::from(d.mean_score),
                    d.centroid_x,
                    d.centroid_y,
                    d.area_mm2,
                    d.theta_deg,
                    d.phi_deg,
                ];
                c.ok(nums.iter().all(|v| v.is_finite()), || {
                    format!("{label}: defect {} has a non-finite number {nums:?}", d.id)
                });
            }
            for s in &r.situations {
                c.ok(
                    s.score.max_score.is_finite() && s.score.sum_score.is_finite(),
                    || format!("{label}: situation score not finite {:?}", s.score),
                );
            }
            if let Ok(text) = std::fs::read_to_string(out.join("summary.json")) {
                match serde_json::from_str::<serde_json::Value>(&text) {
                    Ok(v) => {
                        let mut nulls = Vec::new();
                        json_nulls(&v, "summary", &mut nulls);
                        // Fields that are null by design (no value), not
                        // numbers gone bad.
                        nulls.retain(|n| !NULLABLE.contains(&n.as_str()));
                        c.ok(nulls.is_empty(), || {
                            format!("{label}: summary.json has null numbers at {nulls:?}")
                        });
                    }
                    Err(e) => c.ok(false, || format!("{label}: summary.json: {e}")),
                }
            } else {
                c.ok(false, || format!("{label}: no summary.json"));
            }
            for f in ["defects.csv", "situations.csv"] {
                let text = std::fs::read_to_string(out.join(f)).unwrap_or_default();
                let lower = text.to_ascii_lowercase();
                c.ok(!lower.contains("nan") && !lower.contains("inf"), || {
                    format!("{label}: {f} holds NaN or inf")
                });
            }
            Some(r)
        }
        Err(e) => {
            c.note(format!("{label}: compare refused: {e}"));
            None
        }
    }
}

// ---------------------------------------------------------------------------
// Cases.

/// Angular distance of two directions, radians (robust near 0 and π).
fn angle_between(a: DVec3, b: DVec3) -> f64 {
    a.cross(b).length().atan2(a.dot(b))
}

fn circular_diff_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// θ/φ ↔ direction, wrapping, rig azimuths, horizon visibility and grid
/// weights at the pole, the horizon, the nadir and the φ wrap, exactly and
/// within 1e-7° of them.
pub fn angles(size: Size) -> StressOutcome {
    let mut c = Check::new(
        "angles",
        "wrap_deg maps every finite angle into [0, 360) (rem_euclid, with the 360.0 rounding case folded to 0); dir_from_angles is a unit vector; angles_from_dir returns θ in [0, 180], φ in [0, 360) with φ = 0 at the exact pole; Grid::weights clamps below the horizon and blends toward the pole plane, so weights are non-negative, sum to 1 and are continuous in the light direction everywhere above the horizon; at the nadir φ is undefined and the clamped horizon weights depend on it (harmless: horizon_visibility is 0 there).",
    );
    let eps = 1e-7;
    let deltas = [
        0.0,
        eps,
        -eps,
        0.5 * eps,
        -0.5 * eps,
        1e-12,
        -1e-12,
        1e-300,
        -1e-300,
    ];
    let mut thetas = Vec::new();
    for t in [0.0, 90.0, 180.0] {
        for d in deltas {
            thetas.push(t + d);
        }
    }
    thetas.push(-0.0);
    let mut phis = Vec::new();
    for p in [0.0, 90.0, 180.0, 360.0, -360.0, 720.0] {
        for d in deltas {
            phis.push(p + d);
        }
    }
    phis.extend([-0.0, 359.999_999_999_999_94, f64::EPSILON, -f64::EPSILON]);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xa11e5);
    let extra = size.pick(2_000, 200_000);
    let specials = [
        (0.0, 0.0),
        (90.0, 0.0),
        (90.0, 360.0),
        (0.0, 360.0),
        (45.0, 0.0),
    ];
    let mut points: Vec<(f64, f64)> = Vec::new();
    for &t in &thetas {
        for &p in &phis {
            points.push((t, p));
        }
    }
    for k in 0..extra {
        let (t0, p0) = specials[k % specials.len()];
        points.push((
            t0 + rng.random_range(-eps..=eps),
            p0 + rng.random_range(-eps..=eps),
        ));
    }
    let profiles: Vec<Profile> = ["quick", "default"]
        .iter()
        .filter_map(|n| Profile::builtin(n))
        .collect();
    let tables: Vec<SituationTable> = profiles.iter().map(|p| p.situation_table().0).collect();
    // Lipschitz bound of the dense weights in the light direction (per
    // degree of arc): the pole blend changes at 1/θ₀ per degree and the φ
    // blend next to the pole by at most twice the ring share, so 4 / θ₀
    // with the smallest first ring (2.25° in default.toml), plus slack.
    let lipschitz = 4.0 / 2.25 + 0.5;
    for &(t, p) in &points {
        let w = wrap_deg(p);
        c.ok(w.is_finite() && (0.0..360.0).contains(&w), || {
            format!("wrap_deg({p:e}) = {w:e} outside [0, 360)")
        });
        c.worst("wrap_deg error (deg)", circular_diff_deg(w, p));
        let d = dir_from_angles(t, p);
        c.worst("|dir| - 1", (d.length() - 1.0).abs());
        match angles_from_dir(d) {
            Some((t2, p2)) => {
                c.ok(
                    (0.0..=180.0).contains(&t2) && (0.0..360.0).contains(&p2),
                    || {
                        format!(
                            "angles_from_dir(dir({t:e}, {p:e})) = ({t2:e}, {p2:e}) out of range"
                        )
                    },
                );
                let d2 = dir_from_angles(t2, p2);
                c.worst("angle round trip (rad)", angle_between(d, d2));
            }
            None => c.ok(false, || {
                format!("angles_from_dir(dir({t:e}, {p:e})) is None")
            }),
        }
        let s = Situation::from_angles(t, p);
        c.ok((0.0..360.0).contains(&s.phi_deg), || {
            format!("Situation::from_angles({t:e}, {p:e}).phi = {}", s.phi_deg)
        });
        let r = rig_phi_deg(t, p);
        c.ok((0.0..360.0).contains(&r), || {
            format!("rig_phi_deg({t:e}, {p:e}) = {r}")
        });
        let vis = horizon_visibility(d);
        c.ok((0.0..=1.0).contains(&vis), || {
            format!("horizon_visibility(dir({t:e}, {p:e})) = {vis}")
        });
        let ct = t.rem_euclid(360.0);
        let below = ct > 90.0 && ct < 270.0;
        if below {
            c.ok(vis == 0.0 || d.z > 0.0, || {
                format!("light below the horizon (θ {t:e}) has visibility {vis}")
            });
        }
        for table in &tables {
            let Some(grid) = table.grid() else {
                continue;
            };
            let gw = grid.weights(t, p);
            let sum: f64 = gw.w.iter().sum::<f64>() + gw.pole;
            c.ok(
                gw.w.iter().all(|v| v.is_finite() && *v >= 0.0)
                    && gw.pole.is_finite()
                    && (0.0..=1.0).contains(&gw.pole)
                    && gw.idx.iter().all(|&i| (i as usize) < grid.len()),
                || format!("Grid::weights({t:e}, {p:e}) = {gw:?}"),
            );
            c.worst("weights sum - 1", (sum - 1.0).abs());
            match table.weights(d) {
                Some(ws) => {
                    let s: f64 = ws.iter().map(|x| x.1).sum();
                    c.worst("table weights sum - 1", (s - 1.0).abs());
                    c.ok(ws.windows(2).all(|x| x[0].0 < x[1].0), || {
                        format!("SituationTable::weights(dir({t:e}, {p:e})) indices not ascending")
                    });
                }
                None => c.ok(false, || "grid table without weights".into()),
            }
            // Continuity against the nearest special point, above the
            // horizon only.
            if !below {
                let (t0, p0) = nearest_special(t, p);
                let d0 = dir_from_angles(t0, p0);
                let dist = angle_between(d, d0).to_degrees();
                let mut a = vec![0.0; grid.len()];
                let mut b = vec![0.0; grid.len()];
                grid.weights(t, p).accumulate(grid, &mut a);
                grid.weights(t0, p0).accumulate(grid, &mut b);
                let l1: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
                if dist > 0.0 {
                    c.worst("weight change per degree", l1 / dist);
                }
                c.ok(l1 <= lipschitz * dist + 1e-12, || {
                    format!(
                        "weights jump by {l1:e} between ({t:e}, {p:e}) and ({t0}, {p0}), {dist:e}° apart"
                    )
                });
            }
        }
    }
    // Vectors at the pole, on the horizon, degenerate.
    for v in [
        DVec3::new(0.0, 0.0, 1.0),
        DVec3::new(0.0, 0.0, -1.0),
        DVec3::new(1e-300, 0.0, 1.0),
        DVec3::new(-1e-300, -0.0, 1.0),
        DVec3::new(1.0, 0.0, 0.0),
        DVec3::new(1.0, -1e-300, 0.0),
        DVec3::new(1.0, -1e-300, -0.0),
        DVec3::new(1e-300, 1e-300, 1e-300),
        DVec3::new(1e300, 1e300, 1e300),
    ] {
        match angles_from_dir(v) {
            Some((t, p)) => c.ok(
                t.is_finite() && p.is_finite() && (0.0..360.0).contains(&p),
                || format!("angles_from_dir({v:?}) = ({t}, {p})"),
            ),
            // Every finite non-zero vector is a direction, also one whose
            // length overflows or underflows (scaled first).
            None => c.ok(false, || {
                format!(
                    "angles_from_dir({v:?}) is None (its length is {})",
                    v.length()
                )
            }),
        }
        let vis = horizon_visibility(v);
        c.ok((0.0..=1.0).contains(&vis), || {
            format!("horizon_visibility({v:?}) = {vis}")
        });
        for table in &tables {
            if let Some(g) = table.grid() {
                let w = g.weights_dir(v);
                let s: f64 = w.w.iter().sum::<f64>() + w.pole;
                c.ok((s - 1.0).abs() < 1e-12, || {
                    format!("weights_dir({v:?}) sums to {s}")
                });
            }
        }
    }
    for v in [
        DVec3::ZERO,
        DVec3::new(f64::NAN, 0.0, 1.0),
        DVec3::new(f64::INFINITY, 0.0, 0.0),
    ] {
        c.ok(angles_from_dir(v).is_none(), || {
            format!("angles_from_dir({v:?}) should be None")
        });
        c.ok(horizon_visibility(v) == 0.0, || {
            format!("horizon_visibility({v:?}) should be 0")
        });
    }
    // Turntable angles next to the exact quarter turns.
    for r0 in [0.0, 90.0, 180.0, 270.0, 360.0, -90.0] {
        let exact = BackRotation {
            center_px: [0.0, 0.0],
            rotary_deg: r0,
            roi_px: [0, 0, 1, 1],
        }
        .cos_sin();
        for d in deltas {
            let rot = BackRotation {
                center_px: [0.0, 0.0],
                rotary_deg: r0 + d,
                roi_px: [0, 0, 1, 1],
            };
            let (co, si) = rot.cos_sin();
            c.worst("cos² + sin² - 1", (co * co + si * si - 1.0).abs());
            let step = d.abs().to_radians();
            let jump = (co - exact.0).abs().max((si - exact.1).abs());
            c.ok(jump <= step + 1e-15, || {
                format!(
                    "BackRotation::cos_sin({}) jumps by {jump:e} from the exact quarter turn",
                    r0 + d
                )
            });
        }
    }
    c.finish()
}

/// The special (θ, φ) nearest to (t, p) of the pole / horizon / wrap set.
fn nearest_special(t: f64, p: f64) -> (f64, f64) {
    let t0 = [0.0, 90.0, 180.0]
        .into_iter()
        .min_by(|a, b| (t - a).abs().total_cmp(&(t - b).abs()))
        .unwrap_or(0.0);
    let p0 = (p / 90.0).round() * 90.0;
    (t0, p0)
}

/// Fibonacci directions on the hemisphere up to `max_theta_deg`.
fn fibonacci_dirs(n: usize, max_theta_deg: f64) -> Vec<DVec3> {
    let zmin = max_theta_deg.to_radians().cos();
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - (1.0 - zmin) * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).max(0.0).sqrt();
            let a = golden * i as f64;
            DVec3::new(r * a.cos(), r * a.sin(), z)
        })
        .collect()
}

/// `v` turned by `angle` radians about an axis perpendicular to it.
fn nudge(v: DVec3, angle: f64) -> DVec3 {
    let axis = v.any_orthonormal_vector();
    let (s, c) = angle.sin_cos();
    (v * c + axis.cross(v) * s + axis * axis.dot(v) * (1.0 - c)).normalize()
}

/// Interpolation weights of scattered (dome) tables whose directions nearly
/// coincide (1e-7 and 1e-9 rad apart, and exact duplicates).
pub fn scattered_near_duplicates(size: Size) -> StressOutcome {
    let mut c = Check::new(
        "scattered_near_duplicates",
        "SituationTable::weights of a scattered table: weights finite, non-negative, summing to 1, continuous as the query moves through a pair of nearly coincident situations.",
    );
    let mut dirs = fibonacci_dirs(40, 80.0);
    let base = dirs.clone();
    for (k, &d) in base.iter().enumerate().take(6) {
        dirs.push(nudge(d, if k % 2 == 0 { 1e-7 } else { 1e-9 }));
    }
    dirs.push(base[10]);
    let situations: Vec<Situation> = dirs
        .iter()
        .filter_map(|&d| Situation::from_dir(d))
        .collect();
    let table = SituationTable::new(situations);
    c.ok(table.grid().is_none(), || {
        "the scattered table was taken for a grid".into()
    });
    if table.weights(DVec3::Z).is_none() {
        c.out.gap = Some(
            "SituationTable::weights returns None for scattered tables: scattered interpolation (issue 7) is not in this tree, so near-duplicate directions cannot be exercised yet; the case runs as soon as it returns Some".into(),
        );
        return c.finish();
    }
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xd0e);
    let n = size.pick(300, 30_000);
    let mut queries: Vec<DVec3> = dirs.clone();
    for &d in base.iter().take(6) {
        queries.push(nudge(d, 5e-8));
        queries.push(nudge(d, 1e-12));
    }
    for _ in 0..n {
        let t: f64 = rng.random_range(0.0..89.0);
        let p: f64 = rng.random_range(0.0..360.0);
        queries.push(dir_from_angles(t, p));
    }
    for q in queries {
        let Some(w) = table.weights(q) else {
            c.ok(false, || format!("weights({q:?}) is None"));
            continue;
        };
        let s: f64 = w.iter().map(|x| x.1).sum();
        c.ok(
            w.iter()
                .all(|&(i, v)| i < table.len() && v.is_finite() && v >= 0.0),
            || format!("weights({q:?}) = {w:?}"),
        );
        c.worst("weights sum - 1", (s - 1.0).abs());
        c.ok((s - 1.0).abs() < 1e-9, || {
            format!("weights({q:?}) sum to {s}")
        });
        // Continuity: a step of 1e-7 rad changes the weights by a bounded
        // amount (dense L1).
        let q2 = nudge(q, 1e-7);
        if let Some(w2) = table.weights(q2) {
            let mut a = vec![0.0; table.len()];
            for (i, v) in w {
                a[i] += v;
            }
            for (i, v) in w2 {
                a[i] -= v;
            }
            let l1: f64 = a.iter().map(|x| x.abs()).sum();
            c.worst("weight change over 1e-7 rad", l1);
            c.ok(l1 < 1e-3, || format!("weights jump by {l1:e} near {q:?}"));
        }
    }
    c.finish()
}

/// The Welford primitive over 10⁵ (quick) / 10⁷ (long) values far from zero
/// (offset 10⁴, spread 10⁻⁴: the naive Σx² loses everything), in order and
/// merged from chunks, against the double-double reference.
pub fn running_stats(size: Size) -> StressOutcome {
    let mut c = Check::new(
        "running_stats",
        "golden::RunningStats (the Welford update and the Chan merge the golden builder and extensions use) in f64: M2 never goes negative; in random order its relative error stays at rounding level; on sorted input the running mean's rounding errors add up and the error grows like n·u·|mean|/σ (u = 2⁻⁵³), which for golden data (|mean|/σ ≲ 10³, n ≤ 10⁴ parts) stays below 10⁻⁹.",
    );
    let n = size.pick(100_000, 10_000_000);
    let u = f64::EPSILON / 2.0;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x5eed);
    // (label, offset, spread): golden-like data (a 2 % spread around 40
    // ABTF units) and the classic case that defeats Σx² (offset 10⁴,
    // spread 10⁻⁴).
    for (label, offset, spread) in [
        ("golden-like", 40.0, 0.8),
        ("offset 1e4, spread 1e-4", 1e4, 1e-4),
    ] {
        let xs: Vec<f64> = (0..n)
            .map(|_| offset + spread * (rng.random::<f64>() - 0.5))
            .collect();
        let (mean, m2, _) = reference_mean_m2(xs.iter().copied());
        let sigma = (m2.to_f64() / (n as f64 - 1.0)).sqrt();
        for sorted in [false, true] {
            let mut v = xs.clone();
            if sorted {
                v.sort_by(f64::total_cmp);
            }
            let order = if sorted { "sorted" } else { "random order" };
            let mut s = RunningStats::default();
            v.iter().for_each(|&x| s.push(x));
            let rel_m = (s.mean - mean.to_f64()).abs() / mean.to_f64();
            let rel_m2 = (s.m2 - m2.to_f64()).abs() / m2.to_f64();
            c.worst(&format!("mean relative error ({label}, {order})"), rel_m);
            c.worst(&format!("M2 relative error ({label}, {order})"), rel_m2);
            let bound = if sorted {
                // The running mean drifts by up to n·u·|mean| in all.
                (n as f64 * u * offset / sigma).max(1e-9)
            } else {
                1e-6
            };
            c.ok(s.m2 >= 0.0 && rel_m2 <= bound, || {
                format!(
                    "{label}, {order}: M2 {} vs reference {} (relative {rel_m2:e}, bound {bound:e})",
                    s.m2,
                    m2.to_f64()
                )
            });
            let mut merged = RunningStats::default();
            for chunk in v.chunks(n / 10 + 1) {
                let mut part = RunningStats::default();
                chunk.iter().for_each(|&x| part.push(x));
                merged.merge(&part);
            }
            let rel = (merged.m2 - m2.to_f64()).abs() / m2.to_f64();
            c.worst(&format!("merged M2 relative error ({label}, {order})"), rel);
            c.ok(merged.count as usize == n && rel <= bound, || {
                format!("{label}, {order}: merged M2 relative error {rel:e} (bound {bound:e})")
            });
        }
        let naive = {
            let (s, q) = xs.iter().fold((0.0, 0.0), |(a, b), &x| (a + x, b + x * x));
            q - s * s / n as f64
        };
        c.note(format!(
            "{label}: the naive Σx² − (Σx)²/n gives M2 {naive:e} against {:e} (relative error {:.1e})",
            m2.to_f64(),
            (naive - m2.to_f64()).abs() / m2.to_f64()
        ));
    }
    c.finish()
}

/// The golden model over 1,000 (quick) / 10,000 (long) parts, built from
/// the first half and extended with the rest, against the double-double
/// reference of the same stored values.
pub fn golden_many_parts(size: Size, dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "golden_many_parts",
        "build_golden then extend_golden (Welford in f64, Chan merge per extension; mean stored as f32 mean + f32 residual, M2 as f32): the stored mean carries about 48 bits, M2 and the variance are f32-rounded; counts are exact.",
    );
    let n = size.pick(1_000, 10_000);
    let batches = size.pick(2, 10);
    let _ = std::fs::remove_dir_all(dir);
    if let Err(e) = std::fs::create_dir_all(dir) {
        c.ok(false, || format!("{}: {e}", dir.display()));
        return c.finish();
    }
    // Values T ± d with T on a 2^-8 lattice in [0.5, 1) and |d| < 2^-14 on
    // a 2^-24 lattice: exactly representable in f32, and the two planes'
    // mean is T exactly, so every part has the same registration image and
    // registers to the identity; the statistics then see exactly the
    // stored values. Offset / spread ≈ 2·10⁴.
    let (w, h) = (32u32, 32u32);
    let px = (w * h) as usize;
    let table = SituationTable::from_grid(&[30.0], &[0.0, 180.0]);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0x901d);
    let base: Vec<f32> = (0..px)
        .map(|_| (129 + rng.random_range(0..126u32)) as f32 / 256.0)
        .collect();
    let t = Instant::now();
    let mut paths = Vec::with_capacity(n);
    let mut devs: Vec<Vec<i32>> = Vec::with_capacity(n);
    for k in 0..n {
        let d: Vec<i32> = (0..px).map(|_| rng.random_range(-1023..=1023)).collect();
        let path = dir.join(format!("p{k:05}.abtf"));
        let planes: Vec<Vec<f32>> = [1.0f32, -1.0]
            .iter()
            .map(|&s| {
                base.iter()
                    .zip(&d)
                    .map(|(&b, &m)| b + s * m as f32 * (1.0 / 16_777_216.0))
                    .collect()
            })
            .collect();
        if let Err(e) = write_abtf(
            &path,
            header(w, h, 1, SampleType::F32, table.clone(), &format!("p{k}")),
            &planes,
        ) {
            c.ok(false, || format!("{}: {e}", path.display()));
            return c.finish();
        }
        paths.push(path);
        devs.push(d);
    }
    c.note(format!(
        "{n} parts written in {:.1} s",
        t.elapsed().as_secs_f64()
    ));
    let gdir = dir.join("golden");
    let mut go = golden_options();
    // The parts lie exactly alike: a tight search keeps the 10⁴
    // registrations cheap without changing what is accumulated.
    go.register.max_shift_px = 2.0;
    go.register.max_rotation_deg = 1.0;
    let per = n.div_ceil(batches);
    let t = Instant::now();
    for (b, chunk) in paths.chunks(per).enumerate() {
        let r = if b == 0 {
            build_golden(chunk, &gdir, &go)
        } else {
            extend_golden(&gdir, chunk, &go)
        };
        if let Err(e) = r {
            c.ok(false, || format!("batch {b}: {e}"));
            return c.finish();
        }
    }
    c.note(format!(
        "golden model of {n} parts in {batches} batches in {:.1} s",
        t.elapsed().as_secs_f64()
    ));
    let model = match GoldenModel::open(&gdir) {
        Ok(m) => m,
        Err(e) => {
            c.ok(false, || format!("open: {e}"));
            return c.finish();
        }
    };
    c.ok(model.count() == n, || {
        format!("part count {} ≠ {n}", model.count())
    });
    let worst_shift = model
        .parts()
        .iter()
        .map(|p| {
            p.golden_from_sample
                .dx_px
                .abs()
                .max(p.golden_from_sample.dy_px.abs())
        })
        .fold(0.0, f64::max);
    c.worst("registered shift (px)", worst_shift);
    c.ok(model.valid_count().iter().all(|&k| k as usize == n), || {
        "a pixel is not covered by every part".into()
    });
    let mut mean = vec![0f32; px];
    let mut lo = vec![0f32; px];
    let mut var = vec![0f32; px];
    let mut m2 = vec![0f32; px];
    for (s, sign) in [(0usize, 1.0f64), (1, -1.0)] {
        let ok = model.mean_plane(s, &mut mean).is_ok()
            && model.mean_lo_reader().read_plane_f32(s, &mut lo).is_ok()
            && model.variance_plane(s, &mut var).is_ok()
            && model.m2_plane(s, &mut m2).is_ok();
        if !ok {
            c.ok(false, || format!("cannot read situation {s}"));
            continue;
        }
        for p in 0..px {
            let xs = devs
                .iter()
                .map(|d| f64::from(base[p]) + sign * f64::from(d[p]) * (1.0 / 16_777_216.0));
            let (rm, rm2, _) = reference_mean_m2(xs);
            let got = f64::from(mean[p]) + f64::from(lo[p]);
            let em = (got - rm.to_f64()).abs() / rm.to_f64().abs();
            c.worst("mean relative error (mean + mean_lo)", em);
            c.ok(em < 1e-12, || {
                format!("situation {s} pixel {p}: mean {got} vs {} ", rm.to_f64())
            });
            let e2 = (f64::from(m2[p]) - rm2.to_f64()).abs() / rm2.to_f64();
            c.worst("M2 relative error (f32 stored)", e2);
            c.ok(e2 < 1e-6, || {
                format!("situation {s} pixel {p}: M2 {} vs {}", m2[p], rm2.to_f64())
            });
            let rv = rm2.to_f64() / (n as f64 - 1.0);
            let ev = (f64::from(var[p]) - rv).abs() / rv;
            c.worst("variance relative error", ev);
            c.ok(var[p].is_finite() && ev < 1e-6, || {
                format!("situation {s} pixel {p}: variance {} vs {rv}", var[p])
            });
        }
    }
    drop(model);
    let _ = std::fs::remove_dir_all(dir);
    c.finish()
}

/// f16 overflow and underflow: the encoder's clamps and rounding through a
/// real file, and a build whose specular peaks exceed the f16 range.
pub fn f16_extremes(dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "f16_extremes",
        "f16 storage clamps to ±65504 (±∞ too), rounds to nearest even (relative error ≤ 2⁻¹¹ in the normal range), keeps subnormals down to 2⁻²⁴ ≈ 6e-8 (absolute error ≤ 2⁻²⁵) and stores NaN as 0; reading back is always finite. The builder refuses f16 when a full-scale reading of some plane (1 / (intensity × exposure)) exceeds 65504, and counts and warns about samples of float frames above full scale that f16 clips (BuildReport::clipped_samples, warning).",
    );
    let _ = std::fs::create_dir_all(dir);
    let values: Vec<f32> = vec![
        0.0,
        -0.0,
        1.0,
        F16_MAX,
        65_519.0,
        65_520.0,
        70_000.0,
        1e6,
        1e30,
        f32::MAX,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        -70_000.0,
        6.103_515_6e-5,
        6.0e-5,
        5.960_464_5e-8,
        3.0e-8,
        2.9e-8,
        1e-10,
        -1e-10,
        f32::MIN_POSITIVE,
        1.0 / 3.0,
        1000.123,
    ];
    let path = dir.join("f16.abtf");
    let n = values.len() as u32;
    let table = SituationTable::from_grid(&[30.0], &[0.0]);
    let planes = vec![values.clone()];
    match write_abtf(
        &path,
        header(n, 1, 1, SampleType::F16, table, "f16"),
        &planes,
    )
    .map_err(|e| e.to_string())
    .and_then(|_| AbtfReader::open(&path).map_err(|e| e.to_string()))
    .and_then(|r| r.plane_f32(0).map_err(|e| e.to_string()))
    {
        Ok(back) => {
            for (&v, &b) in values.iter().zip(&back) {
                c.ok(b.is_finite(), || format!("f16 of {v:e} read back as {b}"));
                let want = if v.is_nan() {
                    0.0
                } else {
                    v.clamp(-F16_MAX, F16_MAX)
                };
                let err = (f64::from(b) - f64::from(want)).abs();
                let a = f64::from(want.abs());
                if a >= 6.103_515_6e-5 {
                    c.worst("relative error (normal range)", err / a);
                    c.ok(err / a <= 1.0 / 2048.0 + 1e-12, || {
                        format!("f16 of {v:e} read back as {b:e}")
                    });
                } else {
                    c.worst("absolute error (subnormal range)", err);
                    c.ok(err <= 2.98e-8, || {
                        format!("f16 of {v:e} read back as {b:e}")
                    });
                }
            }
        }
        Err(e) => c.ok(false, || format!("f16 file: {e}")),
    }
    // A bright specular peak through the builder: a 16×16 frame whose
    // centre reads full scale at an exposure of 10 µs, i.e. 10⁵ in ABTF
    // units, beyond f16: refused as f16 before any frame is read (a clipped
    // highlight would be scored as a real value), built as u16 and f32.
    let src = PeakSource::new(16, 1e-5, 1.0);
    let build = |src: &PeakSource, st: SampleType, name: &str| {
        let out = dir.join(format!("{name}-{}.abtf", st.name()));
        let bo = crate::build::BuildOptions {
            sample_type: st,
            ..crate::build::BuildOptions::default()
        };
        crate::build::build_abtf(src, &bo, &out).and_then(|report| {
            let plane = AbtfReader::open(&out)?.plane_f32(0)?;
            Ok((report, plane))
        })
    };
    match build(&src, SampleType::F16, "peak") {
        Err(crate::build::BuildError::SampleRange { max_value, .. }) => {
            c.note(format!(
                "a peak reading full scale at 10 µs ({max_value:.0} in ABTF units) is refused as f16 before any frame is read (u16 and f32 hold it)"
            ));
        }
        Err(e) => c.ok(false, || format!("peak build as f16: unexpected error {e}")),
        Ok((r, _)) => c.note(format!(
            "finding: a specular peak reading full scale at 10 µs (1e5 in ABTF units) was built as f16 ({} samples clipped to {F16_MAX}) instead of refused",
            r.clipped_samples
        )),
    }
    for st in [SampleType::U16, SampleType::F32] {
        match build(&src, st, "peak") {
            Ok((r, p)) => {
                let peak = p.iter().copied().fold(0f32, f32::max);
                c.ok(r.clipped_samples == 0 && peak > 9e4, || {
                    format!(
                        "peak as {}: {} samples clipped, peak {peak} (expected about 1e5)",
                        st.name(),
                        r.clipped_samples
                    )
                });
            }
            Err(e) => c.ok(false, || format!("peak build as {}: {e}", st.name())),
        }
    }
    // A float frame above full scale (an HDR input, 9× at 100 µs: a peak
    // of 9·10⁴ with a gain of 10⁴ that f16 accepts): the clipped samples
    // are counted and reported, never silent.
    let hdr = PeakSource::new(16, 1e-4, 9.0);
    let mut stored = Vec::new();
    for st in [SampleType::F16, SampleType::F32] {
        match build(&hdr, st, "hdr") {
            Ok((r, p)) => {
                let expected = p.iter().filter(|v| v.abs() > F16_MAX).count() as u64;
                if st == SampleType::F16 {
                    c.ok(r.clipped_samples > 0 && r.warning().is_some(), || {
                        format!(
                            "hdr peak as f16: {} clipped samples reported, no warning",
                            r.clipped_samples
                        )
                    });
                    c.note(format!(
                        "an HDR frame peaking at 9× full scale (9e4 in ABTF units) as f16: {} of {} samples clipped to {F16_MAX}, counted in BuildReport::clipped_samples ({} planes) and warned about",
                        r.clipped_samples,
                        p.len(),
                        r.clipped_planes
                    ));
                } else {
                    c.ok(r.clipped_samples == 0 && expected > 0, || {
                        format!(
                            "hdr peak as f32: {} clipped samples reported",
                            r.clipped_samples
                        )
                    });
                }
                stored.push((r, p));
            }
            Err(e) => {
                c.ok(false, || format!("hdr peak build as {}: {e}", st.name()));
                return c.finish();
            }
        }
    }
    let (f16p, f32p) = (&stored[0].1, &stored[1].1);
    let above = f32p.iter().filter(|v| v.abs() > F16_MAX).count() as u64;
    c.ok(stored[0].0.clipped_samples == above, || {
        format!(
            "f16 build reports {} clipped samples, the f32 build holds {above} above {F16_MAX}",
            stored[0].0.clipped_samples
        )
    });
    c.ok(f16p.iter().chain(f32p).all(|v| v.is_finite()), || {
        "a peak build holds a non-finite value".into()
    });
    let peak = f32p.iter().copied().fold(0f32, f32::max);
    c.worst(
        "peak clipped by (relative)",
        f64::from((peak - F16_MAX) / peak).max(0.0),
    );
    let below: Vec<f64> = f16p
        .iter()
        .zip(f32p)
        .filter(|(_, b)| b.abs() < F16_MAX && b.abs() >= 6.1e-5)
        .map(|(a, b)| (f64::from(*a) - f64::from(*b)).abs() / f64::from(b.abs()))
        .collect();
    let worst = below.iter().copied().fold(0.0, f64::max);
    c.worst("relative error below the clip", worst);
    c.ok(worst <= 1.0 / 2048.0 + 1e-9, || {
        format!("f16 relative error {worst:e} below the clip")
    });
    c.finish()
}

/// A one-plane rig source: a Gaussian specular peak reading `peak` × full
/// scale at the centre (above 1: an HDR float frame), at `exposure_s`.
struct PeakSource {
    geometry: crate::rig::CaptureGeometry,
    frames: Vec<crate::rig::FrameInfo>,
    peak: f64,
}

impl PeakSource {
    fn new(side: u32, exposure_s: f64, peak: f64) -> Self {
        Self {
            peak,
            geometry: crate::rig::CaptureGeometry {
                camera_px: [side, side],
                channels: 1,
                rotation_center_px: [(side as f64 - 1.0) / 2.0; 2],
                arc_azimuth_deg: 0.0,
                roi_px: [0, 0, side, side],
                mm_per_px: 0.1,
                part_id: "peak".into(),
            },
            frames: vec![crate::rig::FrameInfo {
                label: "peak".into(),
                light: crate::rig::FrameLight::Rig {
                    theta_deg: 30.0,
                    rotary_deg: 0.0,
                },
                intensity: None,
                exposure_s: Some(exposure_s),
            }],
        }
    }
}

impl crate::rig::FrameSource for PeakSource {
    fn geometry(&self) -> &crate::rig::CaptureGeometry {
        &self.geometry
    }
    fn frames(&self) -> &[crate::rig::FrameInfo] {
        &self.frames
    }
    fn load(&self, _index: usize) -> Result<ImageF32, crate::rig::RigError> {
        let s = self.geometry.camera_px[0];
        let c = (f64::from(s) - 1.0) / 2.0;
        let mut img = ImageF32::new(s, s, 1);
        for y in 0..s {
            for x in 0..s {
                let r2 = (f64::from(x) - c).powi(2) + (f64::from(y) - c).powi(2);
                img.data[(y * s + x) as usize] =
                    ((0.02 + (-r2 / 4.0).exp()).min(1.0) * self.peak) as f32;
            }
        }
        Ok(img)
    }
    fn describe(&self) -> String {
        "stress".into()
    }
}

/// Saturated and all-zero pixels through golden and compare.
pub fn saturated_and_zero(dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "saturated_and_zero",
        "compare leaves saturated golden pixels and dark (all-zero) pixels unscored and counts them (Unreliable.saturated / dark); a sample pixel that saturates where the golden does not is scored as a bright lower bound; an all-zero or all-saturated sample cannot be registered and is an error, never NaN.",
    );
    let _ = std::fs::remove_dir_all(dir);
    let _ = std::fs::create_dir_all(dir);
    let (w, h) = (64u32, 64u32);
    let table = small_table();
    let sat = 100.0f32; // reading 1.0 / exposure 0.01: above saturation_level
    let region = |x: u32, y: u32| -> u8 {
        if x < 16 && y < 16 {
            1 // saturated everywhere
        } else if x >= 48 && y >= 48 {
            2 // zero everywhere
        } else {
            0
        }
    };
    let golden_parts: Vec<PathBuf> = (0..3)
        .map(|k| {
            let p = dir.join(format!("g{k}.abtf"));
            let _ = write_part(&p, w, h, &table, SampleType::F32, |x, y, s| {
                match region(x, y) {
                    1 => sat,
                    2 => 0.0,
                    _ => {
                        (texture(f64::from(x), f64::from(y)) * (1.0 + 0.05 * s as f64)
                            + 0.2 * f64::from(k)) as f32
                    }
                }
            });
            p
        })
        .collect();
    let gdir = dir.join("golden");
    if let Err(e) = build_golden(&golden_parts, &gdir, &golden_options()) {
        c.ok(false, || format!("golden of saturated/zero parts: {e}"));
        return c.finish();
    }
    type Edit = Box<dyn Fn(u32, u32, usize, f32) -> f32>;
    let samples: Vec<(&str, Edit)> = vec![
        ("as golden", Box::new(|_, _, _, v| v)),
        (
            "bright blob saturates",
            Box::new(move |x, y, _, v| {
                if (24..32).contains(&x) && (24..32).contains(&y) {
                    sat
                } else {
                    v
                }
            }),
        ),
        (
            "dark blob reads zero",
            Box::new(|x, y, _, v| {
                if (36..44).contains(&x) && (20..28).contains(&y) {
                    0.0
                } else {
                    v
                }
            }),
        ),
        ("all zero", Box::new(|_, _, _, _| 0.0)),
        ("all saturated", Box::new(move |_, _, _, _| sat)),
    ];
    for (k, (label, edit)) in samples.into_iter().enumerate() {
        let p = dir.join(format!("s{k}.abtf"));
        let _ = write_part(&p, w, h, &table, SampleType::F32, |x, y, s| {
            let v = match region(x, y) {
                1 => sat,
                2 => 0.0,
                _ => (texture(f64::from(x), f64::from(y)) * (1.0 + 0.05 * s as f64)) as f32,
            };
            edit(x, y, s, v)
        });
        let out = dir.join(format!("out{k}"));
        match compare_checked(&mut c, label, &gdir, &p, &out) {
            Some(r) => {
                c.ok(r.unreliable.saturated > 0 && r.unreliable.dark > 0, || {
                    format!(
                        "{label}: saturated {} and dark {} pairs should both be counted",
                        r.unreliable.saturated, r.unreliable.dark
                    )
                });
                if label == "bright blob saturates" {
                    c.ok(!r.defects.is_empty(), || {
                        "a saturated bright blob should be found".into()
                    });
                }
            }
            None => c.ok(label.starts_with("all"), || {
                format!("{label}: compare failed where it should succeed")
            }),
        }
    }
    let _ = std::fs::remove_dir_all(dir);
    c.finish()
}

/// Spreads at and near zero: the z-score's guards, the spread model's
/// floor, a golden model of identical parts and a stored spread patched to
/// 0, subnormal and NaN.
pub fn near_zero_spread(dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "near_zero_spread",
        "pixel_z never divides by a spread ≤ 0 or NaN (the channel is left unscored as dark); the spread model's floor (read noise, quantization, shot noise, 2 % relative) keeps σ > 0 for every valid noise model, so a golden model of identical parts (M2 = 0) gives finite z; a stored spread of 0 or NaN leaves the pixel unscored; a subnormal stored spread gives a finite (huge) or infinite z that is clamped when stored (anomaly.png saturates at 655.35).",
    );
    let lim = ScoreLimits {
        saturated: 98.0,
        dark: 0.1,
    };
    for sd in [0.0f32, -0.0, -1.0, f32::NAN, f32::NEG_INFINITY] {
        for (s, m) in [(50.0f32, 40.0f32), (40.0, 40.0), (0.0, 40.0)] {
            let r = pixel_z(&[s], &[m], &[sd], 1.0, &lim);
            c.ok(matches!(r, Err(Unscored::Dark)), || {
                format!("pixel_z(s {s}, m {m}, sd {sd}) = {r:?}, expected unscored")
            });
        }
    }
    for sd in [1e-45f32, f32::MIN_POSITIVE, 1e-20, f32::INFINITY] {
        let r = pixel_z(&[50.0], &[40.0], &[sd], 1.0, &lim);
        match r {
            Ok(z) => {
                c.ok(!z.is_nan(), || format!("pixel_z with sd {sd:e} is NaN"));
                if z.is_infinite() {
                    c.note(format!(
                        "a stored spread of {sd:e} gives z = {z} (finite inputs, infinite z)"
                    ));
                }
            }
            Err(e) => c.ok(false, || format!("pixel_z with sd {sd:e}: {e:?}")),
        }
    }
    // The floor of the most extreme valid noise models.
    for (label, noise) in [
        (
            "32-bit, no read noise, 1000 s",
            NoiseModel {
                exposure_s: 1000.0,
                full_well_e: 1e12,
                read_noise_e: 0.0,
                bit_depth: 32,
                relative_floor: 0.0,
                storage_step: 0.0,
            },
        ),
        ("profile", NoiseModel::from_profile(&quick_profile())),
    ] {
        let count = [0u32, 1, 2, 1000];
        let model = SpreadModel::new(&count, 2, 2, 1, noise);
        let mean = [0.0f32, 0.0, 1e-30, 50.0];
        let m2 = [0.0f32, -1e-30, 0.0, 0.0];
        let mut out = [0f32; 4];
        model.spread_plane(&mean, &m2, &mut out, &mut Vec::new());
        for (i, &v) in out.iter().enumerate() {
            c.ok(v.is_finite() && v > 0.0, || {
                format!(
                    "{label}: spread of pixel {i} (count {}, mean {}, M2 {}) = {v}",
                    count[i], mean[i], m2[i]
                )
            });
            c.worst(
                &format!("-log10 of the smallest spread ({label})"),
                -f64::from(v).log10(),
            );
        }
        c.ok(noise.sigma(0.0) > 0.0, || {
            format!("{label}: noise floor at 0 is {}", noise.sigma(0.0))
        });
    }
    // A golden model of identical parts: M2 = 0 everywhere.
    let _ = std::fs::remove_dir_all(dir);
    let _ = std::fs::create_dir_all(dir);
    let table = small_table();
    let (w, h) = (48u32, 48u32);
    let parts: Vec<PathBuf> = (0..3)
        .map(|k| {
            let p = dir.join(format!("same{k}.abtf"));
            let _ = write_part(&p, w, h, &table, SampleType::F32, |x, y, _| {
                texture(f64::from(x), f64::from(y)) as f32
            });
            p
        })
        .collect();
    let gdir = dir.join("golden");
    if let Err(e) = build_golden(&parts, &gdir, &golden_options()) {
        c.ok(false, || format!("golden of identical parts: {e}"));
        return c.finish();
    }
    let sample = dir.join("sample.abtf");
    let _ = write_part(&sample, w, h, &table, SampleType::F32, |x, y, _| {
        (texture(f64::from(x), f64::from(y)) * 1.001) as f32
    });
    compare_checked(
        &mut c,
        "identical golden parts",
        &gdir,
        &sample,
        &dir.join("o1"),
    );
    // The stored spread patched to 0, a subnormal and NaN.
    let spread = gdir.join(crate::golden::SPREAD_FILE);
    if spread.exists() {
        for (k, v) in [0.0f32, 1e-45, f32::NAN].into_iter().enumerate() {
            let samples: Vec<(usize, usize)> =
                (0..table.len()).map(|s| (s, 24 * 48 + 24 + k)).collect();
            if let Err(e) = poke_f32(&spread, &samples, v) {
                c.ok(false, || format!("patching spread.abtf: {e}"));
            }
        }
        if let Some(r) = compare_checked_as(
            &mut c,
            "patched stored spread",
            &gdir,
            &sample,
            &dir.join("o2"),
            false,
        ) {
            let peak = r
                .anomaly
                .data
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(0f32, f32::max);
            c.worst(
                "largest finite anomaly with a patched spread",
                f64::from(peak),
            );
        }
    }
    let _ = std::fs::remove_dir_all(dir);
    c.finish()
}

/// Registration of placements far outside the search range, of empty,
/// constant, non-finite and huge-valued images, and of tiny ones.
pub fn registration_extremes(size: Size) -> StressOutcome {
    let mut c = Check::new(
        "registration_extremes",
        "register either returns a transform inside its bounds (|dx|, |dy| ≤ max_shift_px, |rotation| ≤ max_rotation_deg) with finite residual and correlation, or an error naming why (too small, too little finite data, poorly conditioned, low correlation, out of bounds); it never panics or returns NaN.",
    );
    let side = 64u32;
    let img = |f: &dyn Fn(f64, f64) -> f64| -> ImageF32 {
        let mut i = ImageF32::new(side, side, 1);
        for y in 0..side {
            for x in 0..side {
                i.data[(y * side + x) as usize] = f(f64::from(x), f64::from(y)) as f32;
            }
        }
        i
    };
    let golden = img(&|x, y| texture(x, y));
    let opts = RegisterOptions::default();
    let cc = Rigid::image_center(side, side);
    let moved = |t: Rigid| -> ImageF32 {
        // Sample pixel p shows golden point t(p).
        img(&|x, y| {
            let g = t.apply(cc, [x, y]);
            texture(g[0], g[1])
        })
    };
    let mut cases: Vec<(String, ImageF32)> = Vec::new();
    let shifts: Vec<f64> = size.pick(
        vec![0.3, 15.9, 16.1, 40.0, 1e3, 1e9],
        vec![
            0.3, 2.0, 8.0, 15.9, 16.0, 16.1, 20.0, 31.0, 40.0, 63.0, 1e3, 1e9, 1e300,
        ],
    );
    for &s in &shifts {
        cases.push((format!("shift {s} px"), moved(Rigid::new(s, -0.5 * s, 0.0))));
    }
    let rots: Vec<f64> = size.pick(
        vec![4.9, 5.1, 90.0, 180.0],
        vec![
            1.0, 4.9, 5.0, 5.1, 10.0, 45.0, 90.0, 135.0, 180.0, -179.9, 1e6,
        ],
    );
    for &r in &rots {
        cases.push((format!("rotation {r}°"), moved(Rigid::new(0.0, 0.0, r))));
    }
    cases.push(("constant".into(), img(&|_, _| 40.0)));
    cases.push(("zero".into(), img(&|_, _| 0.0)));
    cases.push(("all NaN".into(), img(&|_, _| f64::NAN)));
    cases.push((
        "half NaN".into(),
        img(&|x, y| if x < 32.0 { f64::NAN } else { texture(x, y) }),
    ));
    cases.push((
        "+inf and -inf pixels".into(),
        img(&|x, y| {
            if ((x + y) as u32).is_multiple_of(7) {
                f64::INFINITY
            } else if ((x + y) as u32).is_multiple_of(11) {
                f64::NEG_INFINITY
            } else {
                texture(x, y)
            }
        }),
    ));
    cases.push(("values 1e30".into(), img(&|x, y| 1e30 * texture(x, y))));
    cases.push(("values 1e-30".into(), img(&|x, y| 1e-30 * texture(x, y))));
    cases.push(("f32::MAX".into(), img(&|_, _| f64::from(f32::MAX))));
    cases.push(("stripes".into(), img(&|x, _| (x * 0.7).sin() * 10.0 + 40.0)));
    for (label, sample) in &cases {
        match register(&golden, sample, &opts) {
            Ok(r) => {
                let t = r.golden_from_sample;
                let finite = [t.dx_px, t.dy_px, t.rotation_deg, r.residual, r.ncc]
                    .iter()
                    .all(|v| v.is_finite());
                c.ok(finite, || format!("{label}: non-finite result {r:?}"));
                c.ok(
                    t.dx_px.abs() <= opts.max_shift_px + 1e-9
                        && t.dy_px.abs() <= opts.max_shift_px + 1e-9
                        && t.rotation_deg.abs() <= opts.max_rotation_deg + 1e-9,
                    || format!("{label}: accepted out of bounds: {t:?}"),
                );
            }
            Err(e) => {
                let msg = e.to_string();
                c.ok(!msg.is_empty() && !msg.contains("NaN"), || {
                    format!("{label}: error message {msg:?}")
                });
            }
        }
    }
    // Tiny and mismatched images.
    for (w, h) in [(1u32, 1u32), (2, 2), (3, 1), (1, 64), (23, 23)] {
        let g = ImageF32 {
            width: w,
            height: h,
            channels: 1,
            data: (0..w * h).map(|i| i as f32).collect(),
        };
        let r = register(&g, &g, &opts);
        c.ok(
            r.as_ref()
                .map_or(true, |r| r.golden_from_sample.dx_px.is_finite()),
            || format!("{w}x{h}: {r:?}"),
        );
    }
    let bad = ImageF32 {
        width: 64,
        height: 64,
        channels: 1,
        data: vec![0.0; 10],
    };
    c.ok(register(&golden, &bad, &opts).is_err(), || {
        "short buffer accepted".into()
    });
    let other = ImageF32::new(32, 64, 1);
    c.ok(register(&golden, &other, &opts).is_err(), || {
        "size mismatch accepted".into()
    });
    c.finish()
}

/// NaN and ±∞ in f32 inputs: the writer, the reader of stored non-finite
/// values, the builder, golden parts, compare and the renderer.
pub fn nonfinite_inputs(dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "nonfinite_inputs",
        "The ABTF writer stores NaN as 0 and ±∞ as ±f32::MAX and counts them (AbtfWriter::nonfinite_replaced); decoding maps stored NaN/∞ the same way, while compare reads the stored bytes, counts non-finite values and leaves them unscored (summary: non_finite_values, the max_invalid_fraction rule); registration masks them; the golden builder reads them as NaN, registers on the masked image and leaves that pixel of that part out (count one lower there); the renderer sanitizes in-memory planes.",
    );
    let _ = std::fs::remove_dir_all(dir);
    let _ = std::fs::create_dir_all(dir);
    let table = small_table();
    let (w, h) = (48u32, 48u32);
    // Writer and reader.
    let p = dir.join("w.abtf");
    let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN];
    let r = write_part(&p, w, h, &table, SampleType::F32, |x, _, _| {
        if x < 4 { bad[x as usize] } else { 1.0 }
    })
    .and_then(|_| AbtfReader::open(&p).map_err(|e| e.to_string()));
    match r {
        Ok(reader) => {
            for k in 0..reader.plane_count() {
                let v = reader.plane_f32(k).unwrap_or_default();
                c.ok(v.iter().all(|x| x.is_finite()), || {
                    format!("plane {k} of a file written from NaN/∞ reads non-finite")
                });
            }
        }
        Err(e) => c.ok(false, || format!("writing NaN/∞: {e}")),
    }
    // Golden parts and samples with stored NaN/∞ (patched bytes).
    let parts: Vec<PathBuf> = (0..3)
        .map(|k| {
            let p = dir.join(format!("g{k}.abtf"));
            let _ = write_part(&p, w, h, &table, SampleType::F32, |x, y, s| {
                (texture(f64::from(x), f64::from(y)) * (1.0 + 0.04 * s as f64) + 0.3 * k as f64)
                    as f32
            });
            p
        })
        .collect();
    let at = |x: u32, y: u32| (y * w + x) as usize;
    let n = table.len();
    let gdir = dir.join("golden");
    if let Err(e) = build_golden(&parts, &gdir, &golden_options()) {
        c.ok(false, || format!("golden of clean parts: {e}"));
        return c.finish();
    }
    // A sample with stored NaN (a whole row of plane 0, one pixel of plane
    // 1), +∞ and −∞.
    let sample = dir.join("s.abtf");
    let _ = write_part(&sample, w, h, &table, SampleType::F32, |x, y, s| {
        (texture(f64::from(x), f64::from(y)) * (1.0 + 0.04 * s as f64)) as f32
    });
    let mut pokes: Vec<(usize, usize)> = (0..w as usize).map(|i| (0, i)).collect();
    pokes.push((1, at(30, 30)));
    let _ = poke_f32(&sample, &pokes, f32::NAN);
    let _ = poke_f32(&sample, &[(2, at(31, 30)), (3, at(32, 30))], f32::INFINITY);
    let _ = poke_f32(&sample, &[(4, at(33, 30))], f32::NEG_INFINITY);
    if let Some(r) = compare_checked(
        &mut c,
        "sample with stored NaN/∞",
        &gdir,
        &sample,
        &dir.join("o"),
    ) {
        c.ok(
            r.unreliable.non_finite_values == pokes.len() as u64 + 3,
            || {
                format!(
                    "{} non-finite values counted, {} stored",
                    r.unreliable.non_finite_values,
                    pokes.len() + 3
                )
            },
        );
    }
    // One golden part holding a stored NaN, or a stored +∞, at pixel
    // (20, 20) of every situation.
    for (label, v) in [("NaN", f32::NAN), ("+∞", f32::INFINITY)] {
        let bad = dir.join(format!(
            "bad-{}.abtf",
            if v.is_nan() { "nan" } else { "inf" }
        ));
        if std::fs::copy(&parts[1], &bad).is_err() {
            continue;
        }
        let _ = poke_f32(
            &bad,
            &(0..n).map(|s| (s, at(20, 20))).collect::<Vec<_>>(),
            v,
        );
        let g = dir.join(format!("golden-{}", if v.is_nan() { "nan" } else { "inf" }));
        let list = [parts[0].clone(), bad, parts[2].clone()];
        match build_golden(&list, &g, &golden_options()).map_err(|e| e.to_string()).and_then(|_| GoldenModel::open(&g).map_err(|e| e.to_string())) {
            Ok(m) => {
                // The values are T + 0.3 k for parts k = 0, 1, 2, so the
                // mean of parts 0 and 2 is the three parts' mean: masking
                // part 1 at the pixel leaves the mean as the clean model's
                // (and M2 too: 2 · 0.3² either way), with count 2 there.
                let p = at(20, 20);
                let count = m.valid_count().get(p).copied().unwrap_or(0);
                c.ok(count == 2, || {
                    format!("golden with a stored {label}: count {count} at the pixel, expected 2 (the part masked)")
                });
                let clean = GoldenModel::open(&gdir);
                let (mut mean, mut sd) = (vec![0f32; (w * h) as usize], vec![0f32; (w * h) as usize]);
                let (mut ref_mean, mut ref_sd) = (mean.clone(), sd.clone());
                let mut worst_mean = 0f64;
                for s in 0..n {
                    if m.mean_and_spread_plane(s, &mut mean, &mut sd).is_ok()
                        && let Ok(cm) = &clean
                        && cm.mean_and_spread_plane(s, &mut ref_mean, &mut ref_sd).is_ok()
                    {
                        c.ok(mean.iter().chain(&sd).all(|x| x.is_finite()), || {
                            format!("golden with a stored {label}: non-finite mean or spread in situation {s}")
                        });
                        let rel = f64::from((mean[p] - ref_mean[p]).abs() / ref_mean[p].abs().max(1e-30));
                        worst_mean = worst_mean.max(rel);
                        // Two parts instead of three: a wider predictive
                        // spread, never the 24x of a reading folded in.
                        let ratio = sd[p] / ref_sd[p];
                        if rel > 1e-4 || !(0.5..=2.0).contains(&ratio) {
                            c.note(format!(
                                "finding: a golden part with a stored {label} at one pixel: the golden mean there is {:.4e} ± {:.4e} in situation {s} against {:.4} ± {:.4} without it (count {count}): the stored value reached the statistics",
                                mean[p], sd[p], ref_mean[p], ref_sd[p]
                            ));
                            break;
                        }
                    }
                }
                c.worst(&format!("golden mean at a stored {label}, relative to the clean model"), worst_mean);
            }
            Err(e) => c.note(format!(
                "finding: a golden part with a stored {label} at one pixel cannot join a golden model: {e} (the builder's registration image decodes it as a reading; compare's masks it)"
            )),
        }
    }
    // The renderer's in-memory planes.
    let grid = crate::lighting::Grid {
        thetas_deg: vec![20.0, 50.0],
        phis_deg: vec![0.0, 90.0, 180.0, 270.0],
    };
    let planes: Vec<Vec<f32>> = (0..8)
        .map(|k| {
            (0..4 * 4 * 3)
                .map(|i| match (i + k) % 5 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => f32::NEG_INFINITY,
                    _ => 0.5,
                })
                .collect()
        })
        .collect();
    match crate::render::RelightTexture::from_planes("nan", 4, 4, 0.1, grid, planes) {
        Ok(mut tex) => {
            let mut r = crate::render::Renderer::cpu();
            let (wm, hm) = tex.size_mm();
            let spec = crate::render::FrameSpec {
                output: crate::render::Output::Linear,
                ..crate::render::FrameSpec::top(8, 8, 1.0)
            };
            match r.render(
                &mut tex,
                &crate::render::Mesh::plane(wm, hm),
                &crate::render::LightSet::directional(35.0, 45.0),
                &spec,
            ) {
                Ok(f) => c.ok(
                    f.linear().is_some_and(|v| v.iter().all(|x| x.is_finite())),
                    || "a frame of NaN/∞ planes holds non-finite values".into(),
                ),
                Err(e) => c.ok(false, || format!("render of NaN/∞ planes: {e}")),
            }
        }
        Err(e) => c.ok(false, || format!("texture of NaN/∞ planes: {e}")),
    }
    let _ = std::fs::remove_dir_all(dir);
    c.finish()
}

/// 1×1 images through the format, the builder, the golden model, the
/// spread model, segmentation, the warp and the renderer.
pub fn tiny_images(dir: &Path) -> StressOutcome {
    let mut c = Check::new(
        "tiny_images",
        "A 1×1 ABTF writes, reads and describes; the builder back-rotates a 1×1 frame at any angle (edge clamp); a golden model of 1×1 parts is refused by registration (too small) with an error; the spread model, segmentation, the warp and the renderer handle one pixel.",
    );
    let _ = std::fs::remove_dir_all(dir);
    let _ = std::fs::create_dir_all(dir);
    let table = small_table();
    let p = dir.join("one.abtf");
    match write_part(&p, 1, 1, &table, SampleType::F16, |_, _, s| s as f32)
        .and_then(|_| AbtfReader::open(&p).map_err(|e| e.to_string()))
    {
        Ok(r) => {
            let text = crate::abtf::describe(&r, true);
            c.ok(!text.is_empty(), || {
                "describe of a 1×1 file is empty".into()
            });
            for k in 0..r.plane_count() {
                c.ok(r.plane_f32(k).is_ok_and(|v| v == [k as f32]), || {
                    format!("1×1 plane {k} reads back wrong")
                });
            }
        }
        Err(e) => c.ok(false, || format!("1×1 file: {e}")),
    }
    for r in [0.0, 37.0, 90.0, 180.0, 359.999_999_9] {
        let src = ImageF32 {
            width: 1,
            height: 1,
            channels: 1,
            data: vec![3.0],
        };
        let rot = BackRotation {
            center_px: [0.0, 0.0],
            rotary_deg: r,
            roi_px: [0, 0, 1, 1],
        };
        for m in [
            crate::profile::Resample::Nearest,
            crate::profile::Resample::Bilinear,
            crate::profile::Resample::Bicubic,
        ] {
            let mut out = [0f32];
            let res = crate::resample::back_rotate(&src, &rot, m, &mut out);
            c.ok(res.is_ok() && out[0] == 3.0, || {
                format!("back-rotation of a 1×1 frame by {r}° with {m:?}: {res:?} {out:?}")
            });
        }
    }
    let parts: Vec<PathBuf> = (0..2)
        .map(|k| {
            let q = dir.join(format!("one{k}.abtf"));
            let _ = write_part(&q, 1, 1, &table, SampleType::F32, |_, _, s| 10.0 + s as f32);
            q
        })
        .collect();
    match build_golden(&parts, &dir.join("golden"), &golden_options()) {
        Ok(_) => c.note("a golden model of 1×1 parts was built"),
        Err(e) => c.note(format!("golden of 1×1 parts: {e}")),
    }
    let single = dir.join("golden1");
    match build_golden(&parts[..1], &single, &golden_options()) {
        Ok(_) => {
            c.note("a golden model of one 1×1 part builds (no registration needed)");
            compare_checked(&mut c, "1×1 compare", &single, &parts[1], &dir.join("o"));
        }
        Err(e) => c.note(format!("golden of one 1×1 part: {e}")),
    }
    let model = SpreadModel::new(&[3], 1, 1, 1, NoiseModel::from_profile(&quick_profile()));
    let mut out = [0f32];
    model.spread_plane(&[40.0], &[2.0], &mut out, &mut Vec::new());
    c.ok(out[0].is_finite() && out[0] > 0.0, || {
        format!("1×1 spread {}", out[0])
    });
    let seg = crate::inspect::defects::segment(&[10.0], 1, 1, 6.0, 3.0, 1, 0.0);
    c.ok(seg.regions.len() <= 1, || {
        format!("1×1 segmentation: {} regions", seg.regions.len())
    });
    let wm = crate::inspect::warp::WarpMap::new(
        &Rigid::new(0.3, -0.2, 5.0),
        1,
        1,
        crate::profile::Resample::Bicubic,
    );
    let mut wout = vec![0f32];
    wm.warp_slice(&[5.0], 1, &mut wout);
    c.ok(!wout[0].is_nan() || wm.inside_count() == 0, || {
        format!("1×1 warp {wout:?}")
    });
    let mut acc = PixelAccum::new(1, 2);
    acc.push(0, f32::MAX, 0, 3.0);
    acc.push(0, -f32::MAX, 1, 3.0);
    c.ok(acc.scores()[0].is_finite(), || "1-pixel accumulator".into());
    let grid = crate::lighting::Grid {
        thetas_deg: vec![20.0, 50.0],
        phis_deg: vec![0.0, 90.0, 180.0, 270.0],
    };
    match crate::render::RelightTexture::from_planes("one", 1, 1, 0.1, grid, vec![vec![0.5; 3]; 8])
    {
        Ok(mut tex) => {
            let mut r = crate::render::Renderer::cpu();
            let (w, h) = tex.size_mm();
            for side in [1u32, 3] {
                let spec = crate::render::FrameSpec {
                    output: crate::render::Output::Linear,
                    ..crate::render::FrameSpec::top(side, side, 1.0)
                };
                let f = r.render(
                    &mut tex,
                    &crate::render::Mesh::plane(w, h),
                    &crate::render::LightSet::directional(30.0, 10.0),
                    &spec,
                );
                c.ok(
                    f.as_ref()
                        .is_ok_and(|f| f.linear().is_some_and(|v| v.iter().all(|x| x.is_finite()))),
                    || format!("{side}×{side} frame of a 1×1 texture: {:?}", f.err()),
                );
            }
        }
        Err(e) => c.ok(false, || format!("1×1 texture: {e}")),
    }
    let _ = std::fs::remove_dir_all(dir);
    c.finish()
}

/// File layouts whose offsets pass 4 GiB (and approach 2⁶⁴), checked
/// against 128-bit arithmetic, and a reader given such a header without the
/// data: all by arithmetic, nothing of that size is allocated.
pub fn large_offsets() -> StressOutcome {
    let mut c = Check::new(
        "large_offsets",
        "Layout::compute is checked 64-bit arithmetic: every plane offset, entry offset and the total length equal the 128-bit values, and a layout past 2⁶⁴ is an error; the reader bounds every field and compares the layout with the file length before it allocates, so a header describing 64 GiB planes in a short file is a truncation error. Pixel indices inside inspect are u32: images of more than 2³² pixels (the format allows up to 2⁴⁰) would wrap there; not reachable in memory today.",
    );
    let cases: [(u32, u32, u32, SampleType, u64, u64); 7] = [
        (65_536, 65_536, 1, SampleType::U8, 2, 100),
        (65_536, 65_536, 4, SampleType::F32, 3, 1000),
        (65_535, 65_537, 3, SampleType::F16, 480, 12_345),
        (100_000, 50_000, 4, SampleType::F32, 720, 1 << 20),
        (MAX_DIM, MAX_DIM, 4, SampleType::F32, 1_000, 1 << 20),
        (
            MAX_DIM,
            MAX_DIM,
            4,
            SampleType::F32,
            MAX_SITUATIONS as u64,
            1 << 20,
        ),
        (
            MAX_DIM,
            MAX_DIM,
            4,
            SampleType::U16,
            MAX_SITUATIONS as u64,
            1 << 20,
        ),
    ];
    let up = |x: u128, a: u128| x.div_ceil(a) * a;
    for (w, h, ch, st, n, meta) in cases {
        let spp = u128::from(w) * u128::from(h) * u128::from(ch);
        let pb = spp * st.size_bytes() as u128;
        let stride = up(pb, 64);
        let table = up(88 + u128::from(meta), 8);
        let header_len = table + u128::from(n) * 48 + 4;
        let data = up(header_len, 64);
        let total = data + u128::from(n) * stride;
        let label = format!("{w}x{h}x{ch} {} × {n}", st.name());
        match Layout::compute(w, h, ch, st, n, meta) {
            Ok(l) => {
                c.ok(total <= u128::from(u64::MAX), || {
                    format!("{label}: accepted past 2^64")
                });
                c.ok(
                    u128::from(l.plane_bytes) == pb
                        && u128::from(l.plane_stride) == stride
                        && u128::from(l.header_len) == header_len
                        && u128::from(l.data_offset) == data
                        && u128::from(l.total_len) == total,
                    || format!("{label}: layout {l:?} disagrees with 128-bit arithmetic"),
                );
                for i in [0, 1, n / 2, n - 1] {
                    let want = data + u128::from(i) * stride;
                    c.ok(l.plane_offset(i).map(u128::from) == Some(want), || {
                        format!(
                            "{label}: plane {i} offset {:?} vs {want}",
                            l.plane_offset(i)
                        )
                    });
                    let e = table + u128::from(i) * 48;
                    c.ok(l.entry_offset(i).map(u128::from) == Some(e), || {
                        format!("{label}: entry {i} offset")
                    });
                }
                c.ok(l.plane_offset(n).is_none(), || {
                    format!("{label}: plane {n} exists")
                });
                c.worst(
                    "largest offset checked (GiB)",
                    l.total_len as f64 / f64::from(1u32 << 30),
                );
            }
            Err(e) => c.ok(total > u128::from(u64::MAX), || {
                format!("{label}: refused ({e}) though it fits 64 bits")
            }),
        }
    }
    // A valid header describing two 16 GiB f32 planes, in a 4 KiB buffer.
    let h = AbtfHeader {
        width: 65_536,
        height: 65_536,
        channels: 1,
        sample_type: SampleType::F32,
        value_scale: 1.0,
        mm_per_px: 0.1,
        situations: SituationTable::from_grid(&[30.0], &[0.0, 180.0]),
        metadata: Metadata::default(),
    };
    c.ok(h.validate().is_ok(), || {
        format!("validate of a 32 GiB header: {:?}", h.validate())
    });
    let encoded = h.metadata_json().and_then(|json| {
        let layout = h.layout(json.len() as u64)?;
        crate::abtf::encode_header(&h, &layout, &json, &vec![0; h.situations.len()])
    });
    match encoded {
        Ok(mut bytes) => {
            bytes.resize(4096, 0);
            let t = Instant::now();
            let r = AbtfReader::from_bytes("huge.abtf", &bytes);
            let dt = t.elapsed().as_secs_f64();
            c.ok(
                matches!(r, Err(crate::abtf::AbtfError::Truncated { .. })),
                || format!("a 4 KiB file with a 32 GiB header: {r:?}"),
            );
            c.ok(dt < 1.0, || {
                format!("rejecting the 32 GiB header took {dt} s")
            });
        }
        Err(e) => c.ok(false, || format!("encoding the 32 GiB header: {e}")),
    }
    let pixels = u64::from(MAX_DIM) * u64::from(MAX_DIM);
    c.note(format!(
        "inspect indexes pixels with u32 (warp taps, defect pixels): the format allows {pixels} pixels per plane, u32 holds {}",
        u32::MAX
    ));
    c.finish()
}
