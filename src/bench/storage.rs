//! Knob: the ABTF sample type (u8, u16, f16, f32) against relighting error,
//! detection metrics and file size.
//!
//! Every part is built once per type from the same frames
//! ([`super::parts`]), so the types differ only in how the samples are
//! stored. Per type:
//!
//! - **Size**: bytes of a part's ABTF.
//! - **Relighting error**: the part relit (CPU reference renderer, top
//!   camera, linear output) under lights between the situations, against the
//!   same part stored as f32: RMS of the difference over the mean radiance,
//!   and the largest |difference| over the mean radiance.
//! - **Detection**: a golden model of the type's builds of the golden parts,
//!   every test part compared against it (`compare` with the profile's
//!   options): pixel AUROC, recall, false defects and false rejects, as
//!   `eval` defines them.
//! - **Run time**: the median `compare` (decoding is part of it), the build,
//!   and the relit frame.

use super::parts::{
    DetectionSummary, PartSet, PixelScores, build_golden_model, golden_files, judge_all,
};
use super::table::{KnobTable, median};
use super::{BenchConfig, BenchError, Progress};
use crate::abtf::SampleType;
use crate::inspect::CompareOptions;
use crate::render::{Camera, FrameSpec, LightSet, Mesh, Output, RelightTexture, Renderer};
use std::path::Path;

/// Light directions (θ, φ) of the relighting error: between the situations
/// of the shipped grids, from near the zenith to near the horizon.
pub const RELIGHT_LIGHTS: [(f64, f64); 6] = [
    (3.0, 10.0),
    (12.0, 20.0),
    (33.0, 100.0),
    (57.0, 200.0),
    (78.0, 300.0),
    (86.0, 170.0),
];

const TYPES: [SampleType; 4] = [
    SampleType::U8,
    SampleType::U16,
    SampleType::F16,
    SampleType::F32,
];

/// Relighting error of `t` against f32 and the median frame time.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RelightError {
    pub rel_rms: f64,
    pub rel_max: f64,
    pub frame_s: f64,
}

/// Render every light of [`RELIGHT_LIGHTS`] of `path` (top camera, the
/// ABTF's own size, linear output); per light the RGBA values and the
/// frame time.
pub fn relight(renderer: &mut Renderer, path: &Path) -> Result<Vec<(Vec<f32>, f64)>, BenchError> {
    let mut tex = RelightTexture::open(path)?;
    let (wm, hm) = tex.size_mm();
    let mesh = Mesh::plane(wm, hm);
    let spec = FrameSpec {
        camera: Camera::Top,
        output: Output::Linear,
        ..FrameSpec::top(tex.width(), tex.height(), 1.0)
    };
    RELIGHT_LIGHTS
        .iter()
        .map(|&(t, p)| {
            let f = renderer.render(&mut tex, &mesh, &LightSet::directional(t, p), &spec)?;
            let px = f.linear().map(<[f32]>::to_vec).unwrap_or_default();
            Ok((px, f.stats.total_s))
        })
        .collect()
}

/// Compare two sets of relit frames (RGB of covered pixels).
pub fn relight_error(test: &[(Vec<f32>, f64)], reference: &[(Vec<f32>, f64)]) -> RelightError {
    let (mut sq, mut sum, mut n, mut max) = (0f64, 0f64, 0usize, 0f64);
    for ((a, _), (b, _)) in test.iter().zip(reference) {
        for (pa, pb) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
            if pb[3] <= 0.0 {
                continue;
            }
            for c in 0..3 {
                let d = f64::from(pa[c]) - f64::from(pb[c]);
                sq += d * d;
                sum += f64::from(pb[c]);
                max = max.max(d.abs());
                n += 1;
            }
        }
    }
    let times: Vec<f64> = test.iter().map(|t| t.1).collect();
    if n == 0 || sum <= 0.0 {
        return RelightError {
            rel_rms: f64::NAN,
            rel_max: f64::NAN,
            frame_s: median(&times).unwrap_or(f64::NAN),
        };
    }
    let mean = sum / n as f64;
    RelightError {
        rel_rms: (sq / n as f64).sqrt() / mean,
        rel_max: max / mean,
        frame_s: median(&times).unwrap_or(f64::NAN),
    }
}

/// Run the knob over the parts of `sets`.
pub fn run(
    cfg: &BenchConfig,
    sets: &[PartSet],
    work: &Path,
    progress: Progress<'_>,
) -> Result<KnobTable, BenchError> {
    let mut table = KnobTable::new(
        "sample_type",
        "ABTF sample type against relighting error, detection and size",
        &[
            "sample_type",
            "bytes_per_part",
            "build_s",
            "compare_median_s",
            "relight_frame_s",
            "relight_rel_rms",
            "relight_rel_max",
            "pixel_auroc",
            "one_minus_auroc",
            "recall",
            "false_defects_per_good_part",
            "false_reject_rate",
            "detection_error",
            "errors",
        ],
    );
    let relit_parts = 2;
    table.description = vec![
        format!(
            "Each part is built as u8, u16, f16 and f32 from the same frames. Detection: golden model of {} good parts of the type, {} test parts per material ({}) compared with the profile's options; eval's pixel AUROC, recall, false defects and false rejects. detection_error = (missed defects + rejected good parts) / test parts.",
            cfg.golden_parts,
            sets.first().map_or(0, |s| s.tests.len()),
            sets.iter()
                .map(|s| s.material.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        format!(
            "Relighting error: the first {relit_parts} test parts of each material relit by the CPU reference renderer (top camera, linear) under {} lights between the situations, against the f32 build: RMS difference over the mean radiance, largest difference over the mean radiance. relight_frame_s: median frame time, planes loaded (decoded) on demand.",
            RELIGHT_LIGHTS.len()
        ),
        "compare_median_s: median wall time of one compare (results written); build_s: mean build time of one part from frames in memory.".into(),
    ];
    let mut renderer = Renderer::cpu();
    // The f32 reference renderings, per material and part.
    let mut reference = Vec::new();
    for set in sets {
        let mut per = Vec::new();
        for part in set.tests.iter().take(relit_parts) {
            let Some(f) = part.file(SampleType::F32) else {
                continue;
            };
            per.push(relight(&mut renderer, &f.path)?);
        }
        reference.push(per);
    }
    for t in TYPES {
        let mut js = Vec::new();
        let mut px = PixelScores::default();
        let (mut bytes, mut build, mut files) = (0u64, 0f64, 0usize);
        let mut relit_test = Vec::new();
        let mut relit_ref = Vec::new();
        for (si, set) in sets.iter().enumerate() {
            let gdir = work.join(format!("golden-{}-{}", set.material, t.name()));
            build_golden_model(&set.profile, &golden_files(set, t, cfg.golden_parts), &gdir)?;
            let opts = CompareOptions::from_profile(&set.profile);
            let (j, p) = judge_all(set, &gdir, t, &opts, work)?;
            js.extend(j);
            px.positives.extend(p.positives);
            px.negatives.extend(p.negatives);
            for part in set.golden.iter().chain(&set.tests) {
                if let Some(f) = part.file(t) {
                    bytes += f.bytes;
                    build += f.build_s;
                    files += 1;
                }
            }
            for (k, part) in set.tests.iter().take(relit_parts).enumerate() {
                let Some(f) = part.file(t) else {
                    continue;
                };
                relit_test.extend(relight(&mut renderer, &f.path)?);
                if let Some(r) = reference[si].get(k) {
                    relit_ref.extend(r.iter().cloned());
                }
            }
            super::remove_dir(&gdir)?;
        }
        let s = DetectionSummary::of(&js, &px);
        let re = relight_error(&relit_test, &relit_ref);
        progress(&format!(
            "sample-type {}: compare {:.3} s, relight RMS {:.2e}, pixel AUROC {}",
            t.name(),
            s.compare_median_s.unwrap_or(f64::NAN),
            re.rel_rms,
            s.pixel_auroc.map_or("–".into(), |a| format!("{a:.4}"))
        ));
        let n = files.max(1) as f64;
        table.push(vec![
            t.name().into(),
            (bytes as f64 / n).into(),
            (build / n).into(),
            s.compare_median_s.into(),
            re.frame_s.into(),
            re.rel_rms.into(),
            re.rel_max.into(),
            s.pixel_auroc.into(),
            s.pixel_auroc.map(|a| 1.0 - a).into(),
            s.recall().into(),
            s.false_defects_per_good_part().into(),
            s.false_reject_rate().into(),
            s.detection_error().into(),
            s.errors.into(),
        ]);
    }
    table.plot(
        "compare_median_s",
        "relight_rel_rms",
        "compare time against relighting error",
    );
    table.plot(
        "bytes_per_part",
        "relight_rel_rms",
        "file size against relighting error",
    );
    table.plot(
        "compare_median_s",
        "one_minus_auroc",
        "compare time against 1 − pixel AUROC",
    );
    Ok(table)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relight_error_is_relative_to_the_reference() {
        let r = vec![(vec![1.0, 2.0, 3.0, 1.0, 5.0, 5.0, 5.0, 0.0], 0.1)];
        let t = vec![(vec![1.1, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0, 0.0], 0.2)];
        let e = relight_error(&t, &r);
        // One covered pixel, mean 2, one difference of 0.1 over 3 values.
        assert!(
            (e.rel_rms - (0.01f64 / 3.0).sqrt() / 2.0).abs() < 1e-6,
            "{e:?}"
        );
        assert!((e.rel_max - 0.05).abs() < 1e-6, "{e:?}");
        assert_eq!(e.frame_s, 0.2);
        assert_eq!(relight_error(&r, &r).rel_rms, 0.0);
    }
}
