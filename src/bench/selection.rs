//! Knob: which situations `compare` scores (`inspection.situations` = all,
//! auto:N, a list) and coarse-to-fine, against detection metrics.
//!
//! The parts, golden model and metrics are those of the sample-type knob at
//! the profile's own sample type; only [`CompareOptions::situations`] and
//! [`CompareOptions::coarse_to_fine`] change. This is the skip table of
//! `tests/compare.rs` made part of the benchmark, with `eval`'s truth and
//! metrics.

use super::parts::{
    DetectionSummary, PartSet, PixelScores, build_golden_model, golden_files, judge_all,
};
use super::table::KnobTable;
use super::{BenchConfig, BenchError, Progress};
use crate::inspect::CompareOptions;
use crate::profile::SituationSelection;
use std::path::Path;

/// The settings of the knob for a table of `n` situations whose θ rings
/// hold `ring_len` situations each: full, auto at halves down to an eighth,
/// the list of every other θ ring, coarse-to-fine alone and on top of
/// auto:n/2. Labels are the `--situations` spec (plus "+ coarse-to-fine").
pub fn settings(n: usize, n_theta: usize) -> Vec<(String, SituationSelection, bool)> {
    let mut v = vec![("all".to_string(), SituationSelection::All, false)];
    for d in [2, 4, 8] {
        let k = (n / d).max(1);
        v.push((format!("auto:{k}"), SituationSelection::Auto(k), false));
    }
    if n_theta >= 2 {
        // φ-major grid: plane i has θ ring i % n_theta.
        let list: Vec<usize> = (0..n).filter(|i| (i % n_theta).is_multiple_of(2)).collect();
        v.push((
            format!("list: even θ rings ({} planes)", list.len()),
            SituationSelection::List(list),
            false,
        ));
    }
    v.push(("all + coarse-to-fine".into(), SituationSelection::All, true));
    let k = (n / 2).max(1);
    v.push((
        format!("auto:{k} + coarse-to-fine"),
        SituationSelection::Auto(k),
        true,
    ));
    v
}

/// Run the knob over the parts of `sets`.
pub fn run(
    cfg: &BenchConfig,
    sets: &[PartSet],
    work: &Path,
    progress: Progress<'_>,
) -> Result<KnobTable, BenchError> {
    let t = cfg.profile.acquisition.sample_type;
    let mut table = KnobTable::new(
        "situations",
        "Situation subsets and coarse-to-fine against detection",
        &[
            "situations",
            "situations_scored",
            "compare_median_s",
            "deviation_median_s",
            "pixel_auroc",
            "one_minus_auroc",
            "recall",
            "false_defects_per_good_part",
            "false_reject_rate",
            "detection_error",
            "errors",
        ],
    );
    let n = cfg.profile.situation_count();
    let n_theta = cfg.profile.led_count();
    table.description = vec![format!(
        "Golden model of {} good parts ({} builds), every test part compared with each setting of inspection.situations and coarse_to_fine; situations_scored = planes scored in full plus in tiles (of {n}); deviation_median_s = compare's scoring stage. Metrics as eval defines them; detection_error = (missed defects + rejected good parts) / test parts.",
        cfg.golden_parts,
        t.name()
    )];
    let goldens: Vec<std::path::PathBuf> = sets
        .iter()
        .map(|set| {
            let gdir = work.join(format!("golden-{}-situations", set.material));
            build_golden_model(&set.profile, &golden_files(set, t, cfg.golden_parts), &gdir)?;
            Ok(gdir)
        })
        .collect::<Result<_, BenchError>>()?;
    for (label, sel, c2f) in settings(n, n_theta) {
        let mut js = Vec::new();
        let mut px = PixelScores::default();
        for (set, gdir) in sets.iter().zip(&goldens) {
            let mut opts = CompareOptions::from_profile(&set.profile);
            opts.situations = Some(sel.clone());
            opts.coarse_to_fine = Some(c2f);
            let (j, p) = judge_all(set, gdir, t, &opts, work)?;
            js.extend(j);
            px.positives.extend(p.positives);
            px.negatives.extend(p.negatives);
        }
        let s = DetectionSummary::of(&js, &px);
        progress(&format!(
            "situations {label}: compare {:.3} s, recall {}, AUROC {}",
            s.compare_median_s.unwrap_or(f64::NAN),
            s.recall().map_or("–".into(), |r| format!("{r:.2}")),
            s.pixel_auroc.map_or("–".into(), |a| format!("{a:.4}"))
        ));
        table.push(vec![
            label.into(),
            s.situations_scored.into(),
            s.compare_median_s.into(),
            s.deviation_median_s.into(),
            s.pixel_auroc.into(),
            s.pixel_auroc.map(|a| 1.0 - a).into(),
            s.recall().into(),
            s.false_defects_per_good_part().into(),
            s.false_reject_rate().into(),
            s.detection_error().into(),
            s.errors.into(),
        ]);
    }
    for g in &goldens {
        super::remove_dir(g)?;
    }
    table.plot(
        "compare_median_s",
        "one_minus_auroc",
        "compare time against 1 − pixel AUROC",
    );
    table.plot(
        "compare_median_s",
        "detection_error",
        "compare time against detection error",
    );
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_cover_every_mode() {
        let s = settings(80, 10);
        let labels: Vec<&str> = s.iter().map(|x| x.0.as_str()).collect();
        assert_eq!(labels[..4], ["all", "auto:40", "auto:20", "auto:10"]);
        assert!(labels.iter().any(|l| l.starts_with("list")));
        let SituationSelection::List(l) = &s[4].1 else {
            panic!("{:?}", s[4]);
        };
        assert_eq!(l.len(), 40);
        assert!(l.iter().all(|i| (i % 10).is_multiple_of(2)));
        assert_eq!(s.iter().filter(|x| x.2).count(), 2);
    }
}
