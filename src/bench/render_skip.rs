//! Knob: what the renderer brings in for a frame, only the situations the
//! frame's lights can reach ("skip", the default) or all of them, against
//! the difference it makes to the picture.
//!
//! On a wgpu adapter this is [`UploadPolicy`]: needed-only against
//! uploading every plane into the texture array. Without an adapter the
//! CPU reference renderer is used (the page says so); its counterpart of
//! the upload is loading (decoding) the planes, so "all" loads every plane
//! before the frame. Either way the skip must not change a pixel: the error
//! column is the largest difference of the skip frame from the full frame,
//! over the mean value, and 0 means identical.
//!
//! Times are the first frame of a fresh texture (open, load, upload,
//! render, read back), median of `repeats`, and a warm frame (everything
//! resident).

use super::parts::PartSet;
use super::table::{KnobTable, median};
use super::{BenchConfig, BenchError, Progress};
use crate::render::{
    Backend, Camera, FrameSpec, LightSet, Mesh, Output, RelightTexture, Renderer, UploadPolicy,
};
use std::path::Path;
use std::time::Instant;

/// Side of the rendered frames, pixels.
pub const FRAME_PX: u32 = 512;

/// One scene of the knob.
fn scenes(tex: &RelightTexture) -> Vec<(&'static str, Mesh, Camera)> {
    let (wm, hm) = tex.size_mm();
    vec![
        ("plane", Mesh::plane(wm, hm), Camera::Top),
        (
            "sphere",
            Mesh::sphere(0.5 * wm.max(hm), 96, 48),
            Camera::Orbit {
                azimuth_deg: 20.0,
                elevation_deg: 35.0,
                distance_mm: 0.0,
            },
        ),
    ]
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Policy {
    Skip,
    Full,
}

/// Run the knob on the first test part of the first material: one table
/// per scene (the Pareto front only compares settings of one scene).
pub fn run(
    cfg: &BenchConfig,
    sets: &[PartSet],
    _work: &Path,
    progress: Progress<'_>,
) -> Result<Vec<KnobTable>, BenchError> {
    let t = cfg.profile.acquisition.sample_type;
    let part = sets
        .first()
        .and_then(|s| s.tests.first())
        .and_then(|p| p.file(t))
        .ok_or_else(|| BenchError::Config("render knob: no test part".into()))?;
    let path = part.path.clone();
    let mut renderer = Renderer::new(Backend::Auto)?;
    let gpu = renderer.is_gpu();
    let lights = LightSet::directional(60.0, 30.0);
    let probe = RelightTexture::open(&path)?;
    let mut tables = Vec::new();
    for (scene, mesh, camera) in scenes(&probe) {
        let mut table = KnobTable::new(
            &format!("render_{scene}"),
            &format!("Render skip (needed-only) against full upload: {scene}"),
            &[
                "setting",
                "renderer",
                "first_frame_s",
                "warm_frame_s",
                "layers",
                "uploaded_mib",
                "rel_diff_vs_full",
                "pixels_differing",
            ],
        );
        table.description = vec![
            format!(
                "Renderer: {}. First frame: a fresh texture of one {} test part (open, load, {}render, read back), median of {} runs; warm frame: everything resident. {FRAME_PX}×{FRAME_PX} linear frames of the {scene}, light at θ 60°, φ 30°.",
                renderer.description(),
                t.name(),
                if gpu { "upload, " } else { "" },
                cfg.repeats
            ),
            "rel_diff_vs_full: largest |skip − full| over the mean value of the full frame (0 = identical; the full rows are the reference); pixels_differing: pixels whose value differs from the full frame by more than 1e-6 of the mean.".into(),
        ];
        if !gpu {
            table.notes.push(format!(
                "No GPU or software adapter: the CPU reference renderer was used ({}). On the CPU, \"full\" loads (decodes) every plane before the frame instead of uploading it.",
                renderer.notice().unwrap_or("no adapter")
            ));
        }
        let spec = FrameSpec {
            camera,
            output: Output::Linear,
            ..FrameSpec::top(FRAME_PX, FRAME_PX, 0.02)
        };
        let mut frames: Vec<(Policy, Vec<f32>)> = Vec::new();
        let mut rows = Vec::new();
        for policy in [Policy::Skip, Policy::Full] {
            renderer.set_upload_policy(match policy {
                Policy::Skip => UploadPolicy::NeededOnly,
                Policy::Full => UploadPolicy::All,
            });
            let mut first = Vec::with_capacity(cfg.repeats);
            let mut last = None;
            let mut failed = None;
            for _ in 0..cfg.repeats {
                let t0 = Instant::now();
                let mut tex = RelightTexture::open(&path)?;
                if policy == Policy::Full && !gpu {
                    let all: Vec<usize> = (0..tex.situation_count()).collect();
                    tex.ensure(&all, true)?;
                }
                match renderer.render(&mut tex, &mesh, &lights, &spec) {
                    Ok(f) => {
                        first.push(t0.elapsed().as_secs_f64());
                        // Warm: the same texture again.
                        let t1 = Instant::now();
                        renderer.render(&mut tex, &mesh, &lights, &spec)?;
                        let warm_s = t1.elapsed().as_secs_f64();
                        let layers = if gpu {
                            f.stats.uploaded_layers.max(f.stats.needed_layers)
                        } else {
                            tex.loaded_count()
                        };
                        last = Some((f, warm_s, layers));
                    }
                    Err(e) => {
                        failed = Some(e.to_string());
                        break;
                    }
                }
                renderer.evict(&tex);
            }
            let label = format!(
                "{scene} {}",
                match policy {
                    Policy::Skip => "needed-only",
                    Policy::Full => "all",
                }
            );
            match (last, failed) {
                (Some((f, warm_s, layers)), None) => {
                    let px = f.linear().map(<[f32]>::to_vec).unwrap_or_default();
                    frames.push((policy, px));
                    rows.push((
                        policy,
                        vec![
                            label.into(),
                            if gpu { "gpu" } else { "cpu" }.into(),
                            median(&first).into(),
                            warm_s.into(),
                            layers.into(),
                            (f.stats.uploaded_bytes as f64 / (1024.0 * 1024.0)).into(),
                        ],
                    ));
                }
                (_, why) => {
                    let why = why.unwrap_or_else(|| "no frame".into());
                    table.notes.push(format!("{label}: not measured: {why}"));
                }
            }
        }
        renderer.set_upload_policy(UploadPolicy::NeededOnly);
        let full = frames
            .iter()
            .find(|(p, _)| *p == Policy::Full)
            .map(|(_, v)| v.clone());
        for (policy, mut row) in rows {
            let diff = match (policy, &full) {
                (Policy::Full, _) => Some((0.0, 0)),
                (Policy::Skip, Some(full)) => frames
                    .iter()
                    .find(|(p, _)| *p == Policy::Skip)
                    .map(|(_, skip)| rel_max_diff(skip, full)),
                (Policy::Skip, None) => None,
            };
            row.push(diff.map(|d| d.0).into());
            row.push(diff.map(|d| d.1 as f64).into());
            table.push(row);
        }
        table.plot(
            "first_frame_s",
            "rel_diff_vs_full",
            "first-frame time against difference from the full upload",
        );
        progress(&format!("render: {scene} done"));
        tables.push(table);
    }
    Ok(tables)
}

/// Largest |a − b| over the RGB of covered pixels, over the mean of `b`,
/// and the pixels differing by more than 1e-6 of that mean.
pub fn rel_max_diff(a: &[f32], b: &[f32]) -> (f64, usize) {
    let (mut sum, mut n) = (0f64, 0usize);
    for pb in b.chunks_exact(4).filter(|p| p[3] > 0.0) {
        for &v in &pb[..3] {
            sum += f64::from(v);
            n += 1;
        }
    }
    let mean = if n > 0 && sum > 0.0 {
        sum / n as f64
    } else {
        1.0
    };
    let (mut max, mut differing) = (0f64, 0usize);
    for (pa, pb) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        if pb[3] <= 0.0 && pa[3] <= 0.0 {
            continue;
        }
        let d = (0..4)
            .map(|c| (f64::from(pa[c]) - f64::from(pb[c])).abs())
            .fold(0.0, f64::max);
        max = max.max(d);
        differing += usize::from(d > 1e-6 * mean);
    }
    (max / mean, differing)
}
