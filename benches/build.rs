//! Build-stage benchmarks (issue 2): back-rotation throughput against a
//! plain copy of the same pixels, measured side by side, and scan + build of
//! `profiles/default.toml` on the virtual rig.
//!
//! Run: `cargo bench --bench build`. Quote medians; the machine is shared.

use abtf_inspect::build::{BuildOptions, build_abtf};
use abtf_inspect::image_buf::ImageF32;
use abtf_inspect::profile::{Profile, Resample};
use abtf_inspect::resample::{BackRotation, back_rotate, crop_copy};
use abtf_inspect::rig::sim::SimRig;
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use std::time::Duration;

/// A 384² camera frame with texture, as in `default.toml`.
fn frame(w: u32, h: u32, channels: u32) -> ImageF32 {
    let mut img = ImageF32::new(w, h, channels);
    for (i, v) in img.data.iter_mut().enumerate() {
        let x = (i as u32 / channels) % w;
        let y = (i as u32 / channels) / w;
        *v = 0.5 + 0.25 * ((x as f32 * 0.37).sin() * (y as f32 * 0.23).cos());
    }
    img
}

/// Copy against back-rotation of one `roi`² plane from a `frame`² camera
/// frame (rotation about the frame centre, R = 37°), mono and RGB.
fn back_rotation_group(c: &mut Criterion, frame_px: u32, roi_px: u32) {
    let mut g = c.benchmark_group(format!("back_rotation_{roi_px}"));
    g.measurement_time(Duration::from_secs(3));
    let o = (frame_px - roi_px) / 2;
    let roi = [o, o, roi_px, roi_px];
    let center = f64::from(frame_px - 1) / 2.0;
    let pixels = u64::from(roi_px) * u64::from(roi_px);
    for channels in [1u32, 3] {
        let src = frame(frame_px, frame_px, channels);
        let mut out = vec![0.0f32; pixels as usize * channels as usize];
        g.throughput(Throughput::Elements(pixels));
        g.bench_function(BenchmarkId::new("copy", channels), |b| {
            b.iter(|| crop_copy(black_box(&src), roi, &mut out).unwrap())
        });
        let rot = BackRotation {
            center_px: [center, center],
            rotary_deg: 37.0,
            roi_px: roi,
        };
        for method in [Resample::Nearest, Resample::Bilinear, Resample::Bicubic] {
            g.bench_function(
                BenchmarkId::new(format!("{method:?}").to_lowercase(), channels),
                |b| b.iter(|| back_rotate(black_box(&src), &rot, method, &mut out).unwrap()),
            );
        }
    }
    g.finish();
}

/// As in `default.toml`: 384² frame, 256² ROI.
fn back_rotation(c: &mut Criterion) {
    back_rotation_group(c, 384, 256);
}

/// A larger size (1024² frame, 704² ROI), where the plane no longer fits in
/// L2 and memory traffic shows.
fn back_rotation_large(c: &mut Criterion) {
    back_rotation_group(c, 1024, 704);
}

fn scan_build(c: &mut Criterion) {
    let mut g = c.benchmark_group("scan_build");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(30));
    let dir = tempfile::tempdir().unwrap();
    for name in ["quick", "default"] {
        let profile = Profile::builtin(name).unwrap();
        let opts = BuildOptions {
            sample_type: profile.acquisition.sample_type,
            resample: profile.acquisition.resample,
            profile_name: profile.name.clone(),
            ..BuildOptions::default()
        };
        let out = dir.path().join(format!("{name}.abtf"));
        g.bench_function(name, |b| {
            b.iter(|| {
                let sim = SimRig::new(&profile, "BENCH", 7, vec![]).unwrap();
                build_abtf(&sim, &opts, &out).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, back_rotation, back_rotation_large, scan_build);
criterion_main!(benches);
