//! Which lighting situations to score: skip what a part doesn't need.
//!
//! A `default.toml` part has 480 situations, and neighbouring ones (15° apart
//! in φ, 4.5° in θ) see much the same: a comparison can score a subset and
//! lose little. Which subset: per situation, the golden model says how
//! sensitive it is, the typical ratio of the golden mean to its spread (a
//! relative change δ of the surface shows as z ≈ δ · mean / σ, so a high
//! ratio means a small defect already stands out). But defects show under
//! different lights (scratches across their direction at grazing θ, stains
//! near the zenith, coating faults near the specular direction), so the
//! subset must cover every θ ring and all azimuths: each ring gets a share
//! of the subset proportional to its size (at least one), spread evenly over
//! φ, at the phase that collects the most sensitivity.

use crate::abtf::AbtfError;
use crate::golden::GoldenModel;
use crate::inspect::planes::PlaneView;

/// Pixels sampled per situation for its sensitivity.
const SENSITIVITY_SAMPLES: usize = 4096;

/// Situations of one θ within this (degrees) form a ring.
const RING_TOL_DEG: f64 = 1e-3;

/// The sensitivity of one plane: the median over (sampled) pixels of
/// golden mean / spread, 0 where nothing is measurable. `mean(k)` and
/// `spread(k)` read sample `k` of `samples`; without a spread (the raw M2
/// of a one-part model is 0) the mean alone (brighter situations are more
/// sensitive under a relative noise floor). `ratios` is scratch.
pub fn plane_sensitivity(
    mean: impl Fn(usize) -> f32,
    spread: Option<impl Fn(usize) -> f32>,
    samples: usize,
    ratios: &mut Vec<f32>,
) -> f64 {
    let stride = samples.div_ceil(SENSITIVITY_SAMPLES).max(1);
    ratios.clear();
    for k in (0..samples).step_by(stride) {
        let m = mean(k);
        let sd = spread.as_ref().map_or(1.0, |s| s(k));
        let r = m / sd;
        if m > 0.0 && sd > 0.0 && r.is_finite() {
            ratios.push(r);
        }
    }
    if ratios.is_empty() {
        return 0.0;
    }
    let mid = ratios.len() / 2;
    let (_, &mut med, _) = ratios.select_nth_unstable_by(mid, f32::total_cmp);
    f64::from(med)
}

/// Per situation of `candidates`, [`plane_sensitivity`]: from `golden.json`
/// where the model stores it (built since session 5), else read from the
/// mean and spread planes (which verifies every plane's checksum: 0.07 s
/// on one thread for a `default.toml` model, 0.03 s on two).
pub fn sensitivity(golden: &GoldenModel, candidates: &[usize]) -> Result<Vec<f64>, AbtfError> {
    if let Some(stored) = golden.stored_sensitivity() {
        return Ok(candidates
            .iter()
            .map(|&i| stored.get(i).copied().unwrap_or(0.0))
            .collect());
    }
    sensitivity_from_planes(golden, candidates)
}

/// [`sensitivity`] read from the mean and spread planes, whatever
/// `golden.json` stores (bit-identical to what the builder stores: the
/// same f32 values, the same samples).
pub fn sensitivity_from_planes(
    golden: &GoldenModel,
    candidates: &[usize],
) -> Result<Vec<f64>, AbtfError> {
    use rayon::prelude::*;
    let spp = golden.mean_reader().samples_per_plane();
    candidates
        .par_iter()
        .map_init(
            || Vec::with_capacity(SENSITIVITY_SAMPLES),
            |ratios, &i| {
                let mv = PlaneView::open(golden.mean_reader(), i)?;
                let sv = match golden.spread_reader() {
                    Some(r) => Some(PlaneView::open(r, i)?),
                    None => None,
                };
                Ok(plane_sensitivity(
                    |k| mv.get(k),
                    sv.as_ref().map(|v| move |k: usize| v.get(k)),
                    spp,
                    ratios,
                ))
            },
        )
        .collect()
}

/// `n` of the `candidates` (plane indices), chosen as the module docs say;
/// sorted. All of them when `n ≥ candidates.len()`.
pub fn auto_select(
    golden: &GoldenModel,
    n: usize,
    candidates: &[usize],
) -> Result<Vec<usize>, AbtfError> {
    let mut cands = candidates.to_vec();
    cands.sort_unstable();
    cands.dedup();
    if n >= cands.len() {
        return Ok(cands);
    }
    let table = golden.header().situations.situations();
    let q = sensitivity(golden, &cands)?;
    let angles: Vec<(f64, f64)> = cands
        .iter()
        .map(|&i| {
            table
                .get(i)
                .map_or((0.0, 0.0), |s| (s.theta_deg, s.phi_deg))
        })
        .collect();
    Ok(choose(&angles, &q, n)
        .into_iter()
        .map(|k| cands[k])
        .collect())
}

/// The selection itself, on (θ, φ) and sensitivity per candidate: indices
/// into the candidates, sorted.
pub fn choose(angles: &[(f64, f64)], q: &[f64], n: usize) -> Vec<usize> {
    let m = angles.len();
    if n >= m {
        return (0..m).collect();
    }
    // Rings by θ, each sorted by φ.
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| {
        angles[a]
            .0
            .total_cmp(&angles[b].0)
            .then(angles[a].1.total_cmp(&angles[b].1))
    });
    let mut rings: Vec<Vec<usize>> = Vec::new();
    for k in order {
        match rings.last_mut() {
            Some(r) if (angles[r[0]].0 - angles[k].0).abs() <= RING_TOL_DEG => r.push(k),
            _ => rings.push(vec![k]),
        }
    }
    // Quotas proportional to ring size, at least one each (when n allows);
    // the remainder to the rings with the largest fractional share.
    let mut quota = vec![0usize; rings.len()];
    if n < rings.len() {
        // Fewer picks than rings: the rings with the most sensitive member.
        let mut best: Vec<(f64, usize)> = rings
            .iter()
            .enumerate()
            .map(|(r, ks)| (ks.iter().map(|&k| q[k]).fold(0.0, f64::max), r))
            .collect();
        best.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for &(_, r) in best.iter().take(n) {
            quota[r] = 1;
        }
    } else {
        let extra = n - rings.len();
        let rest = m - rings.len();
        let shares: Vec<f64> = rings
            .iter()
            .map(|ks| extra as f64 * (ks.len() - 1) as f64 / rest.max(1) as f64)
            .collect();
        for (r, s) in shares.iter().enumerate() {
            quota[r] = 1 + s.floor() as usize;
        }
        let mut left = n - quota.iter().sum::<usize>();
        let mut frac: Vec<(f64, usize)> = shares
            .iter()
            .enumerate()
            .map(|(r, s)| (s - s.floor(), r))
            .collect();
        frac.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        for &(_, r) in &frac {
            if left == 0 {
                break;
            }
            if quota[r] < rings[r].len() {
                quota[r] += 1;
                left -= 1;
            }
        }
    }
    let mut picked = Vec::with_capacity(n);
    for (ring, &k) in rings.iter().zip(&quota) {
        if k == 0 {
            continue;
        }
        let size = ring.len();
        let step = size as f64 / k as f64;
        // Evenly spaced over φ; the phase that collects the most sensitivity.
        let phases = step.ceil().max(1.0) as usize;
        let pick = |phase: usize| -> Vec<usize> {
            (0..k)
                .map(|j| ((phase as f64 + j as f64 * step).floor() as usize).min(size - 1))
                .collect()
        };
        let best = (0..phases.min(size))
            .map(|ph| {
                let idx = pick(ph);
                (idx.iter().map(|&i| q[ring[i]]).sum::<f64>(), ph)
            })
            .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
            .map_or(0, |(_, ph)| ph);
        let mut idx = pick(best);
        idx.dedup();
        picked.extend(idx.into_iter().map(|i| ring[i]));
    }
    picked.sort_unstable();
    picked.dedup();
    picked
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(thetas: &[f64], phis: usize) -> Vec<(f64, f64)> {
        thetas
            .iter()
            .flat_map(|&t| (0..phis).map(move |j| (t, j as f64 * 360.0 / phis as f64)))
            .collect()
    }

    #[test]
    fn covers_every_ring_and_spreads_over_phi() {
        let angles = grid(&[5.0, 30.0, 60.0, 85.0], 24);
        let q = vec![1.0; angles.len()];
        let picked = choose(&angles, &q, 24);
        assert_eq!(picked.len(), 24, "{picked:?}");
        for ring in 0..4 {
            let in_ring: Vec<f64> = picked
                .iter()
                .filter(|&&k| k / 24 == ring)
                .map(|&k| angles[k].1)
                .collect();
            assert_eq!(in_ring.len(), 6, "ring {ring}: {in_ring:?}");
            for w in in_ring.windows(2) {
                assert!(
                    (w[1] - w[0] - 60.0).abs() < 1e-9,
                    "ring {ring}: φ {in_ring:?}"
                );
            }
        }
    }

    #[test]
    fn prefers_sensitive_phases_and_rings() {
        let angles = grid(&[10.0, 50.0], 8);
        // Odd φ indices of ring 0 are ten times as sensitive.
        let q: Vec<f64> = (0..16)
            .map(|k| if k < 8 && k % 2 == 1 { 10.0 } else { 1.0 })
            .collect();
        let picked = choose(&angles, &q, 8);
        let ring0: Vec<usize> = picked.iter().copied().filter(|&k| k < 8).collect();
        assert_eq!(ring0, [1, 3, 5, 7], "{picked:?}");
        // Fewer picks than rings: the ring with the most sensitive member.
        assert_eq!(choose(&angles, &q, 1), [1]);
    }

    #[test]
    fn edge_cases() {
        let angles = grid(&[10.0, 50.0], 3);
        let q = vec![1.0; 6];
        assert_eq!(choose(&angles, &q, 6), [0, 1, 2, 3, 4, 5]);
        assert_eq!(choose(&angles, &q, 100), [0, 1, 2, 3, 4, 5]);
        assert!(choose(&angles, &q, 0).is_empty());
        assert!(choose(&[], &[], 3).is_empty());
        // Uneven rings: quotas follow sizes.
        let mut angles = grid(&[10.0], 2);
        angles.extend(grid(&[60.0], 10));
        let q = vec![1.0; 12];
        let picked = choose(&angles, &q, 6);
        assert_eq!(picked.len(), 6, "{picked:?}");
        assert_eq!(picked.iter().filter(|&&k| k < 2).count(), 1, "{picked:?}");
    }
}
