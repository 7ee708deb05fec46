//! Render benchmarks (issue 4): ms per 1024 × 1024 frame on the wgpu adapter
//! (lavapipe on a machine without a GPU) against the CPU reference, side by
//! side, and the first frame with needed-only against all-situations upload,
//! for a plane and a sphere (512² frames). Textures are quick-profile scans
//! (80 situations, 128²).
//!
//! Run: `cargo bench --bench render`. Quote medians; the machine is shared.

use abtf_inspect::build::{BuildOptions, build_abtf};
use abtf_inspect::profile::Profile;
use abtf_inspect::render::gpu::GpuRenderer;
use abtf_inspect::render::{
    Backend, Camera, FrameSpec, LightSet, Mesh, RelightTexture, Renderer, UploadPolicy,
};
use abtf_inspect::rig::sim::SimRig;
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::path::{Path, PathBuf};
use std::time::Duration;

fn scan(dir: &Path, profile: &str) -> PathBuf {
    let profile = Profile::builtin(profile).expect("profile");
    let rig = SimRig::new(&profile, "bench", 1, Vec::new()).expect("rig");
    let out = dir.join(format!("{}.abtf", profile.name));
    let bo = BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        ..BuildOptions::default()
    };
    build_abtf(&rig, &bo, &out).expect("build");
    out
}

fn renderers() -> Vec<(&'static str, Renderer)> {
    let mut v = vec![("cpu", Renderer::cpu())];
    match GpuRenderer::new(Backend::Auto) {
        Ok(_) => {
            let r = Renderer::new(Backend::Auto).expect("adapter");
            eprintln!("gpu: {}", r.description());
            v.push(("gpu", r));
        }
        Err(e) => eprintln!("notice: no adapter ({e}); GPU benchmarks skipped"),
    }
    v
}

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

fn frame_1024(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp");
    let part = scan(dir.path(), "quick");
    let mut tex = RelightTexture::open(&part).expect("part");
    let lights = LightSet::directional(60.0, 30.0);
    let mut g = c.benchmark_group("frame_1024");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(8));
    for (name, mut r) in renderers() {
        for (scene, mesh, camera) in scenes(&tex) {
            let spec = FrameSpec {
                camera,
                ..FrameSpec::top(1024, 1024, 0.02)
            };
            // Warm: planes loaded and resident; the loop measures frames.
            r.render(&mut tex, &mesh, &lights, &spec).expect("frame");
            g.bench_function(BenchmarkId::new(name, scene), |b| {
                b.iter(|| r.render(&mut tex, &mesh, &lights, &spec).expect("frame"))
            });
        }
    }
    g.finish();
}

fn first_frame_upload(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp");
    let part = scan(dir.path(), "quick");
    let Ok(_) = GpuRenderer::new(Backend::Auto) else {
        eprintln!("notice: no adapter; upload benchmarks skipped");
        return;
    };
    let mut r = Renderer::new(Backend::Auto).expect("adapter");
    let lights = LightSet::directional(60.0, 30.0);
    let mut g = c.benchmark_group("first_frame_upload");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(8));
    let probe = RelightTexture::open(&part).expect("part");
    for (scene, mesh, camera) in scenes(&probe) {
        for policy in [UploadPolicy::NeededOnly, UploadPolicy::All] {
            r.set_upload_policy(policy);
            let spec = FrameSpec {
                camera,
                ..FrameSpec::top(512, 512, 0.02)
            };
            let mut reported = false;
            g.bench_function(BenchmarkId::new(format!("{policy:?}"), scene), |b| {
                b.iter(|| {
                    // A fresh texture: load, upload and render from nothing.
                    let mut tex = RelightTexture::open(&part).expect("part");
                    let f = r.render(&mut tex, &mesh, &lights, &spec).expect("frame");
                    if !reported {
                        eprintln!(
                            "{scene} {policy:?}: {} layers, {} bytes uploaded",
                            f.stats.uploaded_layers, f.stats.uploaded_bytes
                        );
                        reported = true;
                    }
                    r.evict(&tex);
                    f
                })
            });
        }
    }
    r.set_upload_policy(UploadPolicy::NeededOnly);
    g.finish();
}

criterion_group!(benches, frame_1024, first_frame_upload);
criterion_main!(benches);
