//! Accuracy metrics of anomaly detection, as used for MVTec AD
//! (`shared/REFERENCES.md`), computed exactly.
//!
//! Why exact and not a histogram: the benchmark compares methods whose
//! pixel AUROCs lie within a few thousandths of each other near 1, and a
//! score histogram of a few thousand bins shifts an AUROC by about a bin's
//! share of the tied mass. Sorting a few million `f32` is cheap, so every
//! number here is the exact statistic of the given scores:
//!
//! - **AUROC** is the Mann-Whitney U statistic divided by P·N: the
//!   probability that a random positive scores above a random negative,
//!   ties counted one half (equivalently, midranks). A constant scorer gets
//!   exactly 0.5.
//! - **PRO** (per-region overlap) up to an FPR limit: for every distinct
//!   score t (taken as a threshold, "score ≥ t" is positive) the point
//!   (FPR(t), PRO(t)), FPR over all negative pixels and PRO the mean over
//!   truth regions of the fraction of the region's pixels at or above t;
//!   the curve starts at (0, 0), consecutive points are joined by straight
//!   lines (so a tie spreads over a diagonal, as in the ROC), the area from
//!   FPR 0 to the limit is integrated by the trapezoid rule (the last
//!   segment cut by linear interpolation) and divided by the limit, so 1 is
//!   perfect and a constant scorer gets `limit / 2`.
//!
//! Scores are ordered with `f32::total_cmp` after adding 0.0 (which turns
//! −0.0 into +0.0, so the two zeros tie): NaN ranks above +∞. The benchmark
//! never passes NaN (unscored pixels score 0).

use image::{GrayImage, Luma};
use imageproc::distance_transform::Norm;
use imageproc::region_labelling::{Connectivity, connected_components};

/// Ascending order of scores; −0.0 ties with +0.0.
fn key(x: f32) -> f32 {
    x + 0.0
}

/// `scores` sorted ascending in the order of [`key`].
pub fn sorted(scores: &[f32]) -> Vec<f32> {
    let mut v: Vec<f32> = scores.iter().map(|&x| key(x)).collect();
    v.sort_unstable_by(f32::total_cmp);
    v
}

/// Exact AUROC of `positives` against `negatives` (ties count one half);
/// `None` when either is empty.
pub fn auroc(positives: &[f32], negatives: &[f32]) -> Option<f64> {
    let p = sorted(positives);
    let n = sorted(negatives);
    auroc_sorted(&p, &[&n])
}

/// [`auroc`] of positives sorted ascending (by [`sorted`]) against the union
/// of several negative runs, each sorted ascending: lets a benchmark sort
/// the negatives shared by many rows once.
pub fn auroc_sorted(positives: &[f32], negative_runs: &[&[f32]]) -> Option<f64> {
    let n_neg: usize = negative_runs.iter().map(|r| r.len()).sum();
    if positives.is_empty() || n_neg == 0 {
        return None;
    }
    // Per run: negatives strictly below the current value, and at or below.
    let mut below = vec![0usize; negative_runs.len()];
    let mut upto = vec![0usize; negative_runs.len()];
    let mut u = 0f64;
    let mut i = 0;
    while i < positives.len() {
        let v = positives[i];
        let mut j = i;
        while j < positives.len() && positives[j].total_cmp(&v).is_eq() {
            j += 1;
        }
        let (mut lt, mut eq) = (0usize, 0usize);
        for (k, run) in negative_runs.iter().enumerate() {
            while below[k] < run.len() && run[below[k]].total_cmp(&v).is_lt() {
                below[k] += 1;
            }
            upto[k] = upto[k].max(below[k]);
            while upto[k] < run.len() && run[upto[k]].total_cmp(&v).is_le() {
                upto[k] += 1;
            }
            lt += below[k];
            eq += upto[k] - below[k];
        }
        u += (j - i) as f64 * (lt as f64 + 0.5 * eq as f64);
        i = j;
    }
    Some(u / (positives.len() as f64 * n_neg as f64))
}

/// PRO integrated from FPR 0 to `max_fpr` and divided by it (module docs).
/// `regions`: the scores of each connected truth region's pixels;
/// `negatives`: the scores of all defect-free pixels. `None` when there is
/// no region with pixels, no negative, or `max_fpr` is not in (0, 1].
pub fn pro_up_to_fpr(regions: &[&[f32]], negatives: &[f32], max_fpr: f64) -> Option<f64> {
    let n = sorted(negatives);
    pro_sorted(regions, &[&n], max_fpr)
}

/// [`pro_up_to_fpr`] with the negatives given as runs sorted ascending
/// (by [`sorted`]).
pub fn pro_sorted(regions: &[&[f32]], negative_runs: &[&[f32]], max_fpr: f64) -> Option<f64> {
    let n_neg: usize = negative_runs.iter().map(|r| r.len()).sum();
    let regions: Vec<&[f32]> = regions.iter().copied().filter(|r| !r.is_empty()).collect();
    if regions.is_empty() || n_neg == 0 || !(max_fpr > 0.0 && max_fpr <= 1.0) {
        return None;
    }
    // Every positive pixel carries 1 / (regions · region size) of PRO.
    let r = regions.len() as f64;
    let mut pos: Vec<(f32, f64)> = regions
        .iter()
        .flat_map(|reg| {
            let w = 1.0 / (r * reg.len() as f64);
            reg.iter().map(move |&s| (key(s), w))
        })
        .collect();
    // Descending by score.
    pos.sort_unstable_by(|a, b| b.0.total_cmp(&a.0));
    // Per run: index one past the largest negative not yet counted.
    let mut top: Vec<usize> = negative_runs.iter().map(|r| r.len()).collect();
    let (mut fp, mut pro, mut area) = (0usize, 0f64, 0f64);
    let (mut x0, mut y0) = (0f64, 0f64);
    let mut i = 0;
    loop {
        // The next threshold: the largest score not yet counted.
        let mut v: Option<f32> = pos.get(i).map(|p| p.0);
        for (k, run) in negative_runs.iter().enumerate() {
            if top[k] > 0 {
                let s = run[top[k] - 1];
                if v.is_none_or(|x| s.total_cmp(&x).is_gt()) {
                    v = Some(s);
                }
            }
        }
        let Some(v) = v else { break };
        while i < pos.len() && pos[i].0.total_cmp(&v).is_eq() {
            pro += pos[i].1;
            i += 1;
        }
        for (k, run) in negative_runs.iter().enumerate() {
            while top[k] > 0 && run[top[k] - 1].total_cmp(&v).is_eq() {
                top[k] -= 1;
                fp += 1;
            }
        }
        let x1 = fp as f64 / n_neg as f64;
        let y1 = pro.min(1.0);
        if x1 >= max_fpr {
            // Cut the segment at max_fpr (x1 > x0 here, since x0 < max_fpr).
            let t = (max_fpr - x0) / (x1 - x0);
            let y = y0 + t * (y1 - y0);
            area += 0.5 * (y0 + y) * (max_fpr - x0);
            return Some(area / max_fpr);
        }
        area += 0.5 * (y0 + y1) * (x1 - x0);
        (x0, y0) = (x1, y1);
    }
    // Unreachable for n_neg > 0: the last point has FPR 1 ≥ max_fpr.
    Some(area / max_fpr)
}

/// How a part's detections relate to its ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DetectionMatch {
    /// Some detection has at least [`FOUND_MIN_OVERLAP`] of its pixels
    /// within [`FOUND_SLACK_PX`] of the truth.
    pub found: bool,
    /// The largest such fraction over the detections (0 without any).
    pub best_overlap: f64,
    /// Detections with less than [`FALSE_MAX_OVERLAP`] of their pixels
    /// within [`FALSE_SLACK_PX`] of the truth (every detection of a good part).
    pub false_detections: usize,
}

/// A detection finds the truth when at least this fraction of its pixels
/// lie within [`FOUND_SLACK_PX`] of it (the criterion of the classifier's
/// confusion matrix in `tests/compare.rs`).
pub const FOUND_MIN_OVERLAP: f64 = 0.3;
/// Slack of the "found" test, pixels (Chebyshev distance).
pub const FOUND_SLACK_PX: u8 = 1;
/// A detection is false when less than this fraction of its pixels lie
/// within [`FALSE_SLACK_PX`] of the truth.
pub const FALSE_MAX_OVERLAP: f64 = 0.05;
/// Slack of the "false" test, pixels (Chebyshev distance).
pub const FALSE_SLACK_PX: u8 = 2;

/// The truth mask (255 = defect) grown by `slack` pixels (square element).
pub fn dilate(truth: &GrayImage, slack: u8) -> GrayImage {
    if slack == 0 {
        return truth.clone();
    }
    imageproc::morphology::dilate(truth, Norm::LInf, slack)
}

/// Match detections (row-major pixel indices of `truth`'s frame) against
/// the truth mask (255 = defect), with the criteria above.
pub fn match_detections(truth: &GrayImage, detections: &[&[u32]]) -> DetectionMatch {
    let near = dilate(truth, FOUND_SLACK_PX);
    let wide = dilate(truth, FALSE_SLACK_PX);
    let fraction = |mask: &GrayImage, px: &[u32]| {
        let raw = mask.as_raw();
        let hits = px
            .iter()
            .filter(|&&p| raw.get(p as usize).is_some_and(|&v| v != 0))
            .count();
        hits as f64 / px.len().max(1) as f64
    };
    let mut m = DetectionMatch::default();
    for px in detections {
        let f = fraction(&near, px);
        m.best_overlap = m.best_overlap.max(f);
        if f >= FOUND_MIN_OVERLAP {
            m.found = true;
        }
        if fraction(&wide, px) < FALSE_MAX_OVERLAP {
            m.false_detections += 1;
        }
    }
    m
}

/// Connected regions (8-connectivity, as the MVTec AD evaluation labels
/// them) of a truth mask: row-major pixel indices per region.
pub fn truth_regions(truth: &GrayImage) -> Vec<Vec<u32>> {
    let labels = connected_components(truth, Connectivity::Eight, Luma([0u8]));
    let n = labels.pixels().map(|p| p[0]).max().unwrap_or(0) as usize;
    let mut regions = vec![Vec::new(); n];
    for (i, l) in labels.pixels().enumerate() {
        if l[0] > 0 {
            regions[l[0] as usize - 1].push(i as u32);
        }
    }
    regions.retain(|r| !r.is_empty());
    regions
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn brute_auroc(p: &[f32], n: &[f32]) -> f64 {
        let mut u = 0.0;
        for &a in p {
            for &b in n {
                u += if a > b {
                    1.0
                } else if a == b {
                    0.5
                } else {
                    0.0
                };
            }
        }
        u / (p.len() * n.len()) as f64
    }

    fn close(got: Option<f64>, want: f64, what: &str) {
        let g = got.unwrap_or_else(|| panic!("{what}: None, expected {want}"));
        assert!((g - want).abs() < 1e-12, "{what}: expected {want}, got {g}");
    }

    #[test]
    fn auroc_perfect_inverted_and_ties() {
        close(auroc(&[2.0, 3.0], &[0.0, 1.0]), 1.0, "perfect");
        close(auroc(&[0.0, 1.0], &[2.0, 3.0]), 0.0, "inverted");
        close(auroc(&[1.0, 1.0], &[1.0, 1.0, 1.0]), 0.5, "all tied");
        // Pairs: 1>0 1, 1<2 0; 2>0 1, 2=2 ½; 2>0 1, 2=2 ½ → 4 of 6.
        close(
            auroc(&[1.0, 2.0, 2.0], &[0.0, 2.0]),
            4.0 / 6.0,
            "partial ties",
        );
        close(auroc(&[0.0], &[-0.0]), 0.5, "the two zeros tie");
        assert_eq!(auroc(&[], &[1.0]), None);
        assert_eq!(auroc(&[1.0], &[]), None);
    }

    #[test]
    fn auroc_matches_brute_force_and_random_is_half() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        for trial in 0..20 {
            // Coarse values: many ties.
            let p: Vec<f32> = (0..37)
                .map(|_| (rng.random::<f32>() * 6.0).floor() + 0.5)
                .collect();
            let n: Vec<f32> = (0..53)
                .map(|_| (rng.random::<f32>() * 5.0).floor())
                .collect();
            let want = brute_auroc(&p, &n);
            close(auroc(&p, &n), want, &format!("trial {trial}"));
            // Split negatives into runs: the same value.
            let (a, b) = n.split_at(20);
            let (sa, sb, sp) = (sorted(a), sorted(b), sorted(&p));
            close(
                auroc_sorted(&sp, &[&sa, &sb]),
                want,
                &format!("trial {trial} runs"),
            );
        }
        let p: Vec<f32> = (0..20_000).map(|_| rng.random()).collect();
        let n: Vec<f32> = (0..20_000).map(|_| rng.random()).collect();
        let a = auroc(&p, &n).unwrap();
        assert!((a - 0.5).abs() < 0.01, "random scores: AUROC {a}");
    }

    #[test]
    fn pro_on_a_known_case() {
        // Region A [5, 5], region B [1, 3]; 10 negatives: one at 4, one at
        // 2, eight at 0. Points (FPR, PRO): (0, ½) at 5, (0.1, ½) at 4,
        // (0.1, ¾) at 3, (0.2, ¾) at 2, (0.2, 1) at 1, (1, 1) at 0.
        // Area to 0.3: 0.05 + 0.075 + 0.1 = 0.225, / 0.3 = 0.75.
        let a = [5.0f32, 5.0];
        let b = [1.0f32, 3.0];
        let mut neg = vec![0.0f32; 8];
        neg.extend([4.0, 2.0]);
        close(pro_up_to_fpr(&[&a, &b], &neg, 0.3), 0.75, "known case");
        // Cut in the middle of a segment: to 0.15 the area is
        // 0.05 + ¾·0.05 = 0.0875, / 0.15.
        close(
            pro_up_to_fpr(&[&a, &b], &neg, 0.15),
            0.0875 / 0.15,
            "cut inside a segment",
        );
    }

    #[test]
    fn pro_perfect_constant_and_small_regions_weigh_alike() {
        let neg = vec![0.0f32; 100];
        close(pro_up_to_fpr(&[&[1.0, 2.0]], &neg, 0.3), 1.0, "perfect");
        // Everything tied: one diagonal from (0,0) to (1,1): area 0.045.
        close(
            pro_up_to_fpr(&[&[0.0, 0.0]], &neg, 0.3),
            0.15,
            "constant scorer",
        );
        // A one-pixel region found and a 99-pixel region missed: PRO ½
        // whatever their sizes (pixel AUROC would be near 0).
        let big = vec![-1.0f32; 99];
        let neg: Vec<f32> = vec![0.0; 1000];
        let p = pro_up_to_fpr(&[&[9.0], &big], &neg, 0.3).unwrap();
        assert!((p - 0.5).abs() < 1e-12, "PRO {p}");
        assert_eq!(pro_up_to_fpr(&[], &neg, 0.3), None);
        assert_eq!(pro_up_to_fpr(&[&[1.0]], &[], 0.3), None);
        assert_eq!(pro_up_to_fpr(&[&[1.0]], &neg, 0.0), None);
    }

    #[test]
    fn pro_runs_equal_one_run() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        let regions: Vec<Vec<f32>> = (0..5)
            .map(|k| {
                (0..(3 + 7 * k))
                    .map(|_| (rng.random::<f32>() * 8.0).floor())
                    .collect()
            })
            .collect();
        let neg: Vec<f32> = (0..500)
            .map(|_| (rng.random::<f32>() * 4.0).floor())
            .collect();
        let refs: Vec<&[f32]> = regions.iter().map(|r| r.as_slice()).collect();
        let one = pro_up_to_fpr(&refs, &neg, 0.3).unwrap();
        let (a, b) = neg.split_at(123);
        let (sa, sb) = (sorted(a), sorted(b));
        let two = pro_sorted(&refs, &[&sa, &sb], 0.3).unwrap();
        assert!((one - two).abs() < 1e-12, "one run {one}, two runs {two}");
        assert!((0.0..=1.0).contains(&one), "PRO {one}");
    }

    #[test]
    fn detections_found_and_false() {
        // Truth: a 3×3 block at (5..8, 5..8) of a 20×20 frame.
        let truth = GrayImage::from_fn(20, 20, |x, y| {
            Luma([if (5..8).contains(&x) && (5..8).contains(&y) {
                255
            } else {
                0
            }])
        });
        let idx = |x: u32, y: u32| y * 20 + x;
        let on: Vec<u32> = (5..8).map(|x| idx(x, 6)).collect();
        // Just beside the truth (1 px away): still found.
        let beside: Vec<u32> = (5..8).map(|y| idx(8, y)).collect();
        let far: Vec<u32> = (15..19).map(|x| idx(x, 15)).collect();
        let m = match_detections(&truth, &[&on, &far]);
        assert!(m.found, "{m:?}");
        assert_eq!(m.false_detections, 1, "{m:?}");
        assert!((m.best_overlap - 1.0).abs() < 1e-12);
        let m = match_detections(&truth, &[&beside]);
        assert!(m.found && m.false_detections == 0, "{m:?}");
        let m = match_detections(&truth, &[&far]);
        assert!(!m.found && m.false_detections == 1, "{m:?}");
        let empty = GrayImage::new(20, 20);
        let m = match_detections(&empty, &[&on, &far]);
        assert!(!m.found && m.false_detections == 2, "{m:?}");
        let regions = truth_regions(&truth);
        assert_eq!(regions.len(), 1);
        assert_eq!(regions[0].len(), 9);
    }
}
