//! The numerical stability suite at its quick sizes (CI): every case of
//! `abtf_inspect::bench::stress` must pass, i.e. no panic, no NaN in any
//! output, every measured error within its bound. The long sizes run with
//! `abtf-inspect bench --stress`; `docs/stability.md` documents each case
//! and its measured worst error.

use abtf_inspect::bench::stress::{self, Size, StressOutcome};
use std::path::PathBuf;

/// A scratch folder, in memory where possible (the golden case writes a
/// thousand small files, each synced).
fn scratch(name: &str) -> (tempfile::TempDir, PathBuf) {
    let shm = std::path::Path::new("/dev/shm");
    let dir = if shm.is_dir() {
        tempfile::Builder::new()
            .prefix("abtf-stress-")
            .tempdir_in(shm)
            .or_else(|_| tempfile::tempdir())
    } else {
        tempfile::tempdir()
    }
    .expect("temp dir");
    let p = dir.path().join(name);
    (dir, p)
}

fn assert_passed(o: &StressOutcome) {
    for n in o.notes.iter().filter(|n| n.starts_with("finding")) {
        eprintln!("{}: {n}", o.name);
    }
    assert!(o.passed, "{}", o.report());
    assert!(o.checks > 0, "{}: no checks ran", o.name);
    for (label, v) in &o.worst {
        assert!(!v.is_nan(), "{}: worst {label} is NaN", o.name);
    }
}

#[test]
fn angles_at_the_pole_the_horizon_and_the_wrap() {
    let o = stress::angles(Size::Quick);
    assert_passed(&o);
    // Round trips and weight sums stay at rounding level.
    assert!(o.worst_of("|dir| - 1").unwrap() < 1e-15, "{:?}", o.worst);
    assert!(
        o.worst_of("angle round trip (rad)").unwrap() < 1e-12,
        "{:?}",
        o.worst
    );
    assert!(
        o.worst_of("weights sum - 1").unwrap() < 1e-14,
        "{:?}",
        o.worst
    );
}

#[test]
fn scattered_near_duplicate_directions() {
    let o = stress::scattered_near_duplicates(Size::Quick);
    assert_passed(&o);
    if let Some(gap) = &o.gap {
        eprintln!("gap: {gap}");
    }
}

#[test]
fn running_stats_against_double_double() {
    let o = stress::running_stats(Size::Quick);
    assert_passed(&o);
}

#[test]
fn golden_model_over_a_thousand_parts() {
    let (_keep, dir) = scratch("golden");
    let o = stress::golden_many_parts(Size::Quick, &dir);
    assert_passed(&o);
    assert!(
        o.worst_of("mean relative error (mean + mean_lo)").unwrap() < 1e-12,
        "{:?}",
        o.worst
    );
}

#[test]
fn f16_overflow_and_underflow() {
    let (_keep, dir) = scratch("f16");
    assert_passed(&stress::f16_extremes(&dir));
}

#[test]
fn saturated_and_all_zero_pixels() {
    let (_keep, dir) = scratch("saturated");
    assert_passed(&stress::saturated_and_zero(&dir));
}

#[test]
fn near_zero_spreads() {
    let (_keep, dir) = scratch("spread");
    assert_passed(&stress::near_zero_spread(&dir));
}

/// Known issue (reported, not fixed here: `inspect::deviation`): a stored
/// spread below the model's own noise floor (a spread.abtf not written by
/// this crate, e.g. a subnormal 1e-45) makes z infinite, the anomaly map
/// holds +inf and summary.json writes null for anomaly.max_score. Run with
/// `cargo test --test stress -- --ignored` once the scores are clamped (or
/// the stored spread floored) to check the fix.
#[test]
fn a_tiny_stored_spread_gives_finite_scores() {
    let (_keep, dir) = scratch("tiny-spread");
    let o = stress::near_zero_spread(&dir);
    let findings: Vec<&String> = o
        .notes
        .iter()
        .filter(|n| n.starts_with("finding"))
        .collect();
    assert!(findings.is_empty(), "{findings:?}");
}

#[test]
fn extreme_placement_errors() {
    assert_passed(&stress::registration_extremes(Size::Quick));
}

#[test]
fn nan_and_inf_in_f32_inputs() {
    let (_keep, dir) = scratch("nonfinite");
    assert_passed(&stress::nonfinite_inputs(&dir));
}

#[test]
fn one_by_one_images() {
    let (_keep, dir) = scratch("tiny");
    assert_passed(&stress::tiny_images(&dir));
}

#[test]
fn offsets_past_four_gib() {
    assert_passed(&stress::large_offsets());
}

/// Fixed (`golden::builder`): a golden part with a stored NaN at one pixel
/// was folded in as a reading of 0 (the pixel's spread grew 24×), and one
/// with a stored +∞ could not be registered ("wrong part or empty
/// turntable?"). The builder now reads stored NaN/∞ as NaN, registers on
/// the masked registration image and leaves such a pixel of that part out
/// (count 2 of 3 there, the mean as without the bad value).
#[test]
fn golden_parts_with_stored_nonfinite_values_are_masked() {
    let (_keep, dir) = scratch("golden-nonfinite");
    let o = stress::nonfinite_inputs(&dir);
    let findings: Vec<&String> = o
        .notes
        .iter()
        .filter(|n| n.starts_with("finding"))
        .collect();
    assert!(findings.is_empty(), "{findings:?}");
}
