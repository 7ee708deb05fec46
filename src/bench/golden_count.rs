//! Knob: how many good parts the golden model learns from, against false
//! rejects.
//!
//! More parts cost scan and build time but estimate the spread better: with
//! few parts the per-pixel variance has few degrees of freedom and the
//! pooled spread and noise floor carry the model (`inspect::deviation`),
//! and good parts come closer to the thresholds. Besides the false-reject
//! rate (coarse with a handful of good test parts) the table gives the mean
//! over good test parts of their largest anomaly score, a continuous measure
//! of the margin left to `threshold_high`.

use super::parts::{
    DetectionSummary, PartSet, PixelScores, build_golden_model, golden_files, judge_all,
};
use super::table::KnobTable;
use super::{BenchConfig, BenchError, Progress};
use crate::inspect::CompareOptions;
use std::path::Path;

/// Run the knob over the parts of `sets`.
pub fn run(
    cfg: &BenchConfig,
    sets: &[PartSet],
    work: &Path,
    progress: Progress<'_>,
) -> Result<KnobTable, BenchError> {
    let t = cfg.profile.acquisition.sample_type;
    let high = cfg.profile.inspection.threshold_high;
    let mut table = KnobTable::new(
        "golden_parts",
        "Number of golden parts against false rejects",
        &[
            "golden_parts",
            "golden_build_s",
            "compare_median_s",
            "false_reject_rate",
            "false_defects_per_good_part",
            "good_peak_over_threshold",
            "recall",
            "pixel_auroc",
            "detection_error",
            "errors",
        ],
    );
    table.description = vec![format!(
        "Golden models of the first k good parts ({} builds; the first is the reference), every test part compared. golden_build_s: wall time of build_golden (scanning the parts not included); good_peak_over_threshold: mean over good test parts of their largest anomaly score / threshold_high ({high}); a good part is rejected at 1.",
        t.name()
    )];
    for &k in &cfg.golden_counts {
        let mut js = Vec::new();
        let mut px = PixelScores::default();
        let mut build_s = 0.0;
        for set in sets {
            let gdir = work.join(format!("golden-{}-k{k}", set.material));
            build_s += build_golden_model(&set.profile, &golden_files(set, t, k), &gdir)?;
            let opts = CompareOptions::from_profile(&set.profile);
            let (j, p) = judge_all(set, &gdir, t, &opts, work)?;
            js.extend(j);
            px.positives.extend(p.positives);
            px.negatives.extend(p.negatives);
            super::remove_dir(&gdir)?;
        }
        let s = DetectionSummary::of(&js, &px);
        progress(&format!(
            "golden-parts {k}: build {build_s:.2} s, false rejects {}/{}, good peak {:.2}",
            s.false_rejects,
            s.good,
            s.good_peak_mean.unwrap_or(f64::NAN)
        ));
        table.push(vec![
            k.into(),
            (build_s / sets.len().max(1) as f64).into(),
            s.compare_median_s.into(),
            s.false_reject_rate().into(),
            s.false_defects_per_good_part().into(),
            s.good_peak_mean.map(|p| p / high).into(),
            s.recall().into(),
            s.pixel_auroc.into(),
            s.detection_error().into(),
            s.errors.into(),
        ]);
    }
    table.plot(
        "golden_build_s",
        "false_reject_rate",
        "golden build time against false-reject rate",
    );
    table.plot(
        "golden_build_s",
        "good_peak_over_threshold",
        "golden build time against good parts' peak score / threshold",
    );
    Ok(table)
}
