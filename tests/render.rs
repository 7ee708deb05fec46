//! Relighting end to end on the virtual rig (quick profile: 80 situations,
//! 128² px): GPU (wgpu, lavapipe in CI) against the CPU reference, golden
//! images, stress cases (pole, horizon, below it, φ = 359.999°, degenerate
//! tangents, 1×1, odd widths, tiling, sizes over the limit), the comparison
//! views of a real compare folder, and the `render` CLI.
//!
//! GPU tests need an adapter: without one they print a notice and pass,
//! unless `ABTF_REQUIRE_GPU_ADAPTER=1` (CI), where they fail.
//!
//! Golden images live in `tests/golden-images/`; on a mismatch the test
//! writes `<name>-actual.png` and `<name>-difference.png` beside them.
//! Regenerate with `ABTF_REGENERATE_GOLDEN=1 cargo test --test render golden`.

use abtf_inspect::build::{BuildOptions, build_abtf};
use abtf_inspect::golden::{GoldenOptions, build_golden};
use abtf_inspect::inspect::{CompareOptions, compare};
use abtf_inspect::lighting::Grid;
use abtf_inspect::profile::Profile;
use abtf_inspect::render::gpu::GpuRenderer;
use abtf_inspect::render::views::{Comparison, SweepKind, ViewOptions, write_gif};
use abtf_inspect::render::{
    Backend, Camera, Frame, FrameSpec, Light, LightSet, Mesh, Output, RelightTexture, RenderError,
    Renderer, UploadPolicy,
};
use abtf_inspect::rig::sim::{DefectSpec, SimRig};
use glam::Vec3;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Mutex, OnceLock};

struct Fixture {
    _dir: tempfile::TempDir,
    part: PathBuf,
    compare_dir: PathBuf,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();
/// One adapter at a time: lavapipe uses every core per frame anyway.
static GPU_LOCK: Mutex<()> = Mutex::new(());

fn scan(dir: &Path, profile: &Profile, id: &str, seed: u64, defects: &[&str]) -> PathBuf {
    let specs: Vec<DefectSpec> = defects
        .iter()
        .map(|d| d.parse().unwrap_or_else(|e| panic!("{d}: {e}")))
        .collect();
    let rig = SimRig::new(profile, id, seed, specs).expect("sim rig");
    let out = dir.join(format!("{id}.abtf"));
    let bo = BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        ..BuildOptions::default()
    };
    build_abtf(&rig, &bo, &out).expect("build");
    out
}

fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        // Identical parts, as when the golden images were made.
        let mut profile = Profile::builtin("quick").expect("quick profile");
        profile.sim.part_variation = 0.0;
        let parts: Vec<PathBuf> = (0..2)
            .map(|k| scan(dir.path(), &profile, &format!("good-{k}"), 1000 + k, &[]))
            .collect();
        let golden = dir.path().join("golden");
        let mut go = GoldenOptions::from_profile(&profile);
        go.register = CompareOptions::from_profile(&profile).register;
        build_golden(&parts, &golden, &go).expect("golden");
        let damaged = scan(
            dir.path(),
            &profile,
            "damaged",
            7,
            &["scratch:x=50,y=40,length=40,angle=30,width=1.5,depth=1"],
        );
        let compare_dir = dir.path().join("compare");
        // Verdict fail is expected; the folder is what matters.
        compare(
            &golden,
            &damaged,
            &profile,
            &compare_dir,
            &CompareOptions::from_profile(&profile),
        )
        .expect("compare");
        Fixture {
            part: parts[0].clone(),
            compare_dir,
            _dir: dir,
        }
    })
}

/// The GPU renderer, or None (with a notice) when there is no adapter and
/// `ABTF_REQUIRE_GPU_ADAPTER` is not 1.
fn gpu() -> Option<Renderer> {
    match GpuRenderer::new(Backend::Auto) {
        Ok(_) => {
            let r = Renderer::new(Backend::Auto).expect("adapter found a moment ago");
            assert!(r.is_gpu(), "auto picked the CPU although an adapter exists");
            Some(r)
        }
        Err(e) => {
            if std::env::var("ABTF_REQUIRE_GPU_ADAPTER").as_deref() == Ok("1") {
                panic!("ABTF_REQUIRE_GPU_ADAPTER=1 but no adapter: {e}");
            }
            eprintln!("notice: no GPU or software adapter ({e}); GPU test skipped");
            None
        }
    }
}

fn linear(f: &Frame) -> &[f32] {
    f.linear().expect("linear frame")
}

/// 8-bit sRGB difference stats over pixels both cover: (mean, max, pixels
/// covered by only one).
fn srgb_diff(a: &Frame, b: &Frame) -> (f64, u8, usize, (u32, u32)) {
    let (ia, ib) = (a.to_rgba8(), b.to_rgba8());
    assert_eq!(ia.dimensions(), ib.dimensions());
    let mut sum = 0u64;
    let mut n = 0u64;
    let mut max = 0u8;
    let mut at = (0, 0);
    let mut only_one = 0;
    for (x, y, pa) in ia.enumerate_pixels() {
        let pb = ib.get_pixel(x, y);
        if (pa.0[3] > 0) != (pb.0[3] > 0) {
            only_one += 1;
            continue;
        }
        if pa.0[3] == 0 {
            continue;
        }
        for k in 0..3 {
            let d = pa.0[k].abs_diff(pb.0[k]);
            sum += u64::from(d);
            n += 1;
            if d > max {
                max = d;
                at = (x, y);
            }
        }
    }
    (sum as f64 / n.max(1) as f64, max, only_one, at)
}

fn scenes(tex: &RelightTexture) -> Vec<(&'static str, Mesh, Camera, LightSet)> {
    let (wm, hm) = tex.size_mm();
    let r = 0.5 * wm.max(hm);
    vec![
        (
            "plane θ60 φ30",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(60.0, 30.0),
        ),
        (
            "plane pole",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(0.0, 0.0),
        ),
        (
            "plane θ2 φ200 (pole blend)",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(2.0, 200.0),
        ),
        (
            "plane horizon",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(89.5, 10.0),
        ),
        (
            "plane below horizon",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(120.0, 45.0),
        ),
        (
            "plane φ 359.999",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(45.0, 359.999),
        ),
        (
            "plane point + directional",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::new(vec![
                Light::point([30.0, -20.0, 40.0], 1.0),
                Light::directional(70.0, 200.0),
            ]),
        ),
        (
            "sphere orbit",
            Mesh::sphere(r, 96, 48),
            Camera::Orbit {
                azimuth_deg: 20.0,
                elevation_deg: 35.0,
                distance_mm: 0.0,
            },
            LightSet::directional(40.0, 30.0),
        ),
        (
            "sphere top, point light",
            Mesh::sphere(r, 96, 48),
            Camera::Top,
            LightSet::new(vec![Light::point([0.0, 2.0 * r, 2.0 * r], 1.0)]),
        ),
        (
            "cylinder orbit",
            Mesh::cylinder(r, hm, 96),
            Camera::Orbit {
                azimuth_deg: -30.0,
                elevation_deg: 20.0,
                distance_mm: 0.0,
            },
            LightSet::directional(60.0, 120.0),
        ),
    ]
}

#[test]
fn gpu_matches_cpu_reference() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let mut c = Renderer::cpu();
    let mut tex = RelightTexture::open(&fixture().part).expect("part");
    let exposure = abtf_inspect::render::views::auto_exposure(&mut tex).expect("exposure");
    let mut worst_mean = 0.0f64;
    let mut worst_max = 0u8;
    for (name, mesh, camera, lights) in scenes(&tex) {
        for (w, h) in [(128, 128), (67, 45)] {
            let spec = FrameSpec {
                width: w,
                height: h,
                camera,
                exposure,
                output: Output::Srgb8,
            };
            let fg = g
                .render(&mut tex, &mesh, &lights, &spec)
                .expect("gpu frame");
            let fc = c
                .render(&mut tex, &mesh, &lights, &spec)
                .expect("cpu frame");
            let (mean, max, only_one, at) = srgb_diff(&fg, &fc);
            eprintln!(
                "{name} {w}x{h} on {}: mean {mean:.4}/255, max {max}/255 at {at:?}, {only_one} px covered by one only",
                g.description()
            );
            assert!(mean <= 1.0, "{name} {w}x{h}: mean error {mean}/255 > 1/255");
            assert!(
                max <= 4,
                "{name} {w}x{h}: max error {max}/255 > 4/255 at pixel {at:?}"
            );
            assert!(
                only_one as f64 <= 0.01 * f64::from(w * h),
                "{name} {w}x{h}: coverage differs at {only_one} px"
            );
            worst_mean = worst_mean.max(mean);
            worst_max = worst_max.max(max);
        }
    }
    eprintln!("GPU vs CPU, worst over all scenes: mean {worst_mean:.4}/255, max {worst_max}/255");
}

/// A grid whose planes are constants k + 1 (red), so a pixel's value is the
/// blend itself: the GPU's weights against the lighting module's.
#[test]
fn gpu_blend_weights_match_lighting_module() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let grid = Grid {
        thetas_deg: vec![5.0, 20.0, 47.0, 80.0],
        phis_deg: vec![0.0, 45.0, 170.0, 300.0],
    };
    let (w, h) = (4, 4);
    let planes = (0..grid.len())
        .map(|k| [(k + 1) as f32, 0.0, 0.0].repeat(w * h))
        .collect();
    let mut tex =
        RelightTexture::from_planes("weights", w as u32, h as u32, 1.0, grid.clone(), planes)
            .expect("planes");
    let mesh = Mesh::plane(4.0, 4.0);
    let table = abtf_inspect::lighting::SituationTable::from_grid(&grid.thetas_deg, &grid.phis_deg);
    for theta in [
        0.0, 1.0, 4.999, 5.0, 12.5, 33.0, 47.0, 79.9, 80.0, 85.0, 88.5, 89.99, 90.0, 100.0,
    ] {
        for phi in [0.0, 10.0, 45.0, 100.0, 170.0, 299.9, 300.0, 330.0, 359.999] {
            let lights = LightSet::directional(theta, phi);
            let spec = FrameSpec {
                output: Output::Linear,
                ..FrameSpec::top(1, 1, 1.0)
            };
            let f = g.render(&mut tex, &mesh, &lights, &spec).expect("frame");
            let got = f64::from(linear(&f)[0]);
            let dir = abtf_inspect::lighting::dir_from_angles(theta, phi);
            let vis = abtf_inspect::lighting::horizon_visibility(dir);
            let want: f64 = table
                .weights(dir)
                .expect("grid")
                .iter()
                .map(|&(k, wt)| wt * (k + 1) as f64)
                .sum::<f64>()
                * vis;
            // f16 texels hold integers ≤ 16 exactly; the tolerance is the f32 weights.
            assert!(
                (got - want).abs() <= 2e-3 * want.max(1.0),
                "θ={theta} φ={phi}: GPU blend {got}, lighting module {want}"
            );
        }
    }
}

#[test]
fn no_nan_and_odd_sizes_and_degenerate_tangents() {
    let _lock = GPU_LOCK.lock();
    let mut renderers = vec![Renderer::cpu()];
    renderers.extend(gpu());
    let mut tex = RelightTexture::open(&fixture().part).expect("part");
    let (wm, hm) = tex.size_mm();
    // Zero-area UVs on one triangle, a zero normal on another.
    let pos = [
        Vec3::new(-5.0, -5.0, 0.0),
        Vec3::new(5.0, -5.0, 0.0),
        Vec3::new(5.0, 5.0, 0.0),
        Vec3::new(-5.0, 5.0, 1.0),
    ];
    let uv = [[0.3, 0.3], [0.3, 0.3], [0.3, 0.3], [0.0, 0.0]];
    let degenerate = Mesh::from_triangles(
        &pos,
        &uv,
        Some(&[Vec3::ZERO; 4]),
        vec![0, 1, 2, 0, 2, 3],
        "degenerate",
    );
    let meshes = [
        Mesh::plane(wm, hm),
        Mesh::sphere(wm * 0.5, 16, 8),
        degenerate,
    ];
    let lights = [
        LightSet::directional(0.0, 0.0),
        LightSet::directional(90.0, 0.0),
        LightSet::directional(91.0, 0.0),
        LightSet::directional(180.0, 0.0),
        LightSet::directional(45.0, 359.999),
        LightSet::directional(-30.0, 720.0),
        LightSet::new(vec![Light::point([0.0, 0.0, 1e-3], 1.0)]),
        LightSet::new(vec![]),
    ];
    let mut results: Vec<Vec<Vec<u8>>> = Vec::new();
    for r in &mut renderers {
        let mut per = Vec::new();
        for mesh in &meshes {
            for l in &lights {
                for (w, h) in [(1, 1), (67, 3), (300, 7), (64, 65)] {
                    let spec = FrameSpec {
                        output: Output::Linear,
                        ..FrameSpec::top(w, h, 0.02)
                    };
                    let f = r.render(&mut tex, mesh, l, &spec).unwrap_or_else(|e| {
                        panic!("{} {} {l:?} {w}x{h}: {e}", r.description(), mesh.name())
                    });
                    let v = linear(&f);
                    assert_eq!(v.len(), (w * h * 4) as usize);
                    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                        panic!(
                            "{} {} {l:?} {w}x{h}: non-finite value at pixel {}",
                            r.description(),
                            mesh.name(),
                            i / 4
                        );
                    }
                    per.push(f.to_rgba8().into_raw());
                }
            }
        }
        results.push(per);
    }
    if results.len() == 2 {
        for (k, (a, b)) in results[0].iter().zip(&results[1]).enumerate() {
            let max = a
                .iter()
                .zip(b)
                .map(|(x, y)| x.abs_diff(*y))
                .max()
                .unwrap_or(0);
            // The plane cases (the first); curved and degenerate meshes may
            // differ in coverage at their silhouettes (alpha), checked above
            // for NaN only.
            if k < lights.len() * 4 {
                assert!(max <= 4, "plane case {k}: GPU and CPU differ by {max}/255");
            }
        }
    }
}

#[test]
fn tiles_reproduce_the_untiled_frame_and_oversize_is_an_error() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let mut tex = RelightTexture::open(&fixture().part).expect("part");
    let (wm, hm) = tex.size_mm();
    let mesh = Mesh::sphere(0.5 * wm.max(hm), 48, 24);
    let lights = LightSet::directional(50.0, 80.0);
    let spec = FrameSpec::top(130, 97, 0.02);
    let whole = g.render(&mut tex, &mesh, &lights, &spec).expect("whole");
    assert_eq!(whole.stats.tiles, 1);
    g.gpu_mut().expect("gpu").set_tile_limit(Some(50));
    let tiled = g.render(&mut tex, &mesh, &lights, &spec).expect("tiled");
    assert_eq!(tiled.stats.tiles, 6, "130x97 in tiles of ≤ 50");
    let (mean, max, only_one, at) = srgb_diff(&whole, &tiled);
    assert!(
        max <= 1 && mean < 0.05 && only_one <= 2,
        "tiled vs whole: mean {mean} max {max} at {at:?}, {only_one} coverage"
    );
    g.gpu_mut().expect("gpu").set_tile_limit(None);
    for r in [&mut g, &mut Renderer::cpu()] {
        let e = r
            .render(
                &mut tex,
                &mesh,
                &lights,
                &FrameSpec::top(40_000, 40_000, 1.0),
            )
            .unwrap_err();
        assert!(matches!(e, RenderError::TooLarge { .. }), "{e}");
        assert!(e.to_string().contains("40000x40000"), "{e}");
        let e = r
            .render(&mut tex, &mesh, &lights, &FrameSpec::top(0, 5, 1.0))
            .unwrap_err();
        assert!(e.to_string().contains("0x5"), "{e}");
    }
}

#[test]
fn upload_only_what_the_scene_needs() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let part = &fixture().part;
    let (wm, hm) = RelightTexture::open(part).expect("part").size_mm();
    let lights = LightSet::directional(60.0, 30.0);
    let plane = Mesh::plane(wm, hm);
    let sphere = Mesh::sphere(0.5 * wm.max(hm), 96, 48);
    let orbit = Camera::Orbit {
        azimuth_deg: 0.0,
        elevation_deg: 60.0,
        distance_mm: 0.0,
    };
    for (name, mesh, camera) in [("plane", &plane, Camera::Top), ("sphere", &sphere, orbit)] {
        for policy in [UploadPolicy::NeededOnly, UploadPolicy::All] {
            let mut tex = RelightTexture::open(part).expect("part");
            g.set_upload_policy(policy);
            let spec = FrameSpec {
                camera,
                ..FrameSpec::top(256, 256, 0.02)
            };
            let f = g.render(&mut tex, mesh, &lights, &spec).expect("frame");
            let s = f.stats;
            eprintln!(
                "{name} {policy:?}: {} layers, {} bytes uploaded, upload {:.1} ms, first frame {:.1} ms",
                s.uploaded_layers,
                s.uploaded_bytes,
                s.upload_s * 1e3,
                s.total_s * 1e3
            );
            match (name, policy) {
                ("plane", UploadPolicy::NeededOnly) => assert!(s.uploaded_layers <= 4, "{s:?}"),
                (_, UploadPolicy::All) => assert_eq!(s.uploaded_layers, 81, "{s:?}"),
                _ => assert!(s.uploaded_layers > 4 && s.uploaded_layers < 81, "{s:?}"),
            }
            // A second frame under the same light uploads nothing.
            let f2 = g.render(&mut tex, mesh, &lights, &spec).expect("frame");
            assert_eq!(
                f2.stats.uploaded_layers, 0,
                "{name} {policy:?}: re-uploaded"
            );
            g.evict(&tex);
        }
    }
    g.set_upload_policy(UploadPolicy::NeededOnly);
}

/// Compare an image with its golden copy within `tol` (max per channel).
fn check_golden(name: &str, img: &image::RgbaImage, tol: u8) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden-images");
    let path = dir.join(format!("{name}.png"));
    if std::env::var("ABTF_REGENERATE_GOLDEN").as_deref() == Ok("1") {
        std::fs::create_dir_all(&dir).expect("golden dir");
        img.save(&path).expect("write golden");
        return;
    }
    let want = image::open(&path)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (regenerate with ABTF_REGENERATE_GOLDEN=1)",
                path.display()
            )
        })
        .to_rgba8();
    assert_eq!(want.dimensions(), img.dimensions(), "{name}: size");
    let mut diff = image::RgbaImage::new(img.width(), img.height());
    let mut worst = (0u8, 0, 0);
    for (x, y, p) in img.enumerate_pixels() {
        let q = want.get_pixel(x, y);
        let d = (0..4).map(|k| p.0[k].abs_diff(q.0[k])).max().unwrap_or(0);
        if d > worst.0 {
            worst = (d, x, y);
        }
        let v = d.saturating_mul(32);
        diff.put_pixel(x, y, image::Rgba([v, v, v, 255]));
    }
    if worst.0 > tol {
        img.save(dir.join(format!("{name}-actual.png")))
            .expect("write actual");
        diff.save(dir.join(format!("{name}-difference.png")))
            .expect("write difference");
        panic!(
            "{name}: pixel ({}, {}) differs by {}/255 > {tol}/255 from {} (wrote {name}-actual.png, {name}-difference.png)",
            worst.1,
            worst.2,
            worst.0,
            path.display()
        );
    }
}

/// Golden images of the quick part (seed 1000), rendered by the CPU
/// reference; the GPU is held to the same images with the agreement
/// tolerance. Tolerance 2/255 for the CPU (measured 0 on the machine that
/// made them; the margin covers libm differences in powf), 4/255 for GPUs.
#[test]
fn golden_images() {
    let mut tex = RelightTexture::open(&fixture().part).expect("part");
    let (wm, hm) = tex.size_mm();
    let cases = [
        (
            "plane-60-30",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::directional(60.0, 30.0),
        ),
        (
            "sphere-orbit-40-30",
            Mesh::sphere(0.5 * wm.max(hm), 96, 48),
            Camera::Orbit {
                azimuth_deg: 20.0,
                elevation_deg: 35.0,
                distance_mm: 0.0,
            },
            LightSet::directional(40.0, 30.0),
        ),
    ];
    let mut gpu = gpu();
    let _lock = GPU_LOCK.lock();
    for (name, mesh, camera, lights) in cases {
        let spec = FrameSpec {
            camera,
            ..FrameSpec::top(128, 128, 0.016)
        };
        let f = Renderer::cpu()
            .render(&mut tex, &mesh, &lights, &spec)
            .expect("cpu");
        check_golden(name, &f.to_rgba8(), 2);
        let regenerating = std::env::var("ABTF_REGENERATE_GOLDEN").as_deref() == Ok("1");
        if let (Some(g), false) = (gpu.as_mut(), regenerating) {
            let f = g.render(&mut tex, &mesh, &lights, &spec).expect("gpu");
            check_golden(name, &f.to_rgba8(), 4);
        }
    }
}

#[test]
fn comparison_views_of_a_compare_folder() {
    let fx = fixture();
    let mut renderers = vec![Renderer::cpu()];
    let _lock = GPU_LOCK.lock();
    renderers.extend(gpu());
    for r in &mut renderers {
        let mut cmp = Comparison::open(&fx.compare_dir).expect("compare folder");
        assert!(!cmp.defects().is_empty(), "the scratch was found");
        let lights = cmp.default_lights();
        let opts = ViewOptions::top(96, 96);
        let g = cmp.golden(r, &lights, &opts).expect("golden");
        assert_eq!(g.dimensions(), (96, 96));
        let s = cmp.side_by_side(r, &lights, &opts).expect("side");
        assert_eq!(s.dimensions(), (196, 96));
        let d = cmp
            .difference_view(r, &lights, &opts, None)
            .expect("difference");
        assert!(d.scale > 0.0 && d.legend_rows > 0 && d.image.height() == 96 + d.legend_rows);
        // In z against the golden spread, at ±threshold_high: one scale for
        // every view of the comparison, whatever the light.
        assert_eq!(d.unit, "z");
        let other = cmp
            .difference_view(
                r,
                &abtf_inspect::render::LightSet::directional(30.0, 200.0),
                &opts,
                None,
            )
            .expect("difference");
        assert_eq!(other.scale, d.scale, "one scale per comparison");
        // Golden views are exposed at their light: neither near black nor
        // white (mean sRGB grey within 60-190) at steep and grazing lights.
        for (t, p) in [(10.0, 0.0), (60.0, 30.0), (80.0, 135.0)] {
            let l = abtf_inspect::render::LightSet::directional(t, p);
            let g = cmp.golden(r, &l, &opts).expect("golden");
            let m = mean_grey(&g);
            assert!(
                (60.0..190.0).contains(&m),
                "golden at θ {t} φ {p}: mean grey {m:.1}"
            );
        }
        let o = cmp
            .overlay(r, &lights, &ViewOptions::default())
            .expect("overlay");
        assert_eq!(o.dimensions(), cmp.size());
        let id = cmp.defects()[0].id;
        let c = cmp
            .defect_crop(r, id, None, &ViewOptions::top(64, 64))
            .expect("crop");
        assert_eq!(c.width(), 3 * 64 + 8);
        assert!(cmp.defect_crop(r, 9999, None, &opts).is_err());
        let frames = cmp
            .light_sweep(r, SweepKind::Difference, 60.0, 4, &ViewOptions::top(48, 48))
            .expect("sweep");
        assert_eq!(frames.len(), 4);
        let orbit = ViewOptions {
            mesh: abtf_inspect::render::MeshKind::Sphere,
            camera: Camera::Orbit {
                azimuth_deg: 10.0,
                elevation_deg: 40.0,
                distance_mm: 0.0,
            },
            ..ViewOptions::top(64, 64)
        };
        cmp.difference(r, &lights, &orbit)
            .expect("difference on a sphere");
        let gif = fx.compare_dir.join(format!("sweep-{}.gif", r.is_gpu()));
        write_gif(&gif, &frames, 80).expect("gif");
        let bytes = std::fs::read(&gif).expect("gif written");
        assert_eq!(&bytes[..3], b"GIF");
    }
}

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_abtf-inspect"))
}

/// Mean of the RGB channels over all pixels, in sRGB codes.
fn mean_grey(img: &image::RgbaImage) -> f64 {
    let n = img.pixels().len().max(1) as f64;
    img.pixels()
        .map(|p| (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0)
        .sum::<f64>()
        / n
}

#[test]
fn cli_renders_and_names_bad_arguments() {
    let fx = fixture();
    let out_dir = tempfile::tempdir().expect("temp");
    let out = out_dir.path().join("v.png");
    let o = bin()
        .args(["render"])
        .arg(&fx.part)
        .args(["--light", "60,30", "--backend", "cpu", "--out"])
        .arg(&out)
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v = image::open(&out).expect("png").to_rgba8();
    assert_eq!(v.dimensions(), (128, 128));
    // The README's first render is exposed at its light: mid-grey, not
    // near black (22-35 of 255 before) nor white.
    let m = mean_grey(&v);
    assert!(
        (60.0..190.0).contains(&m),
        "render --light 60,30: mean grey {m:.1}"
    );

    let o = bin()
        .env("WGPU_BACKEND", "cpu")
        .args(["render"])
        .arg(&fx.part)
        .args([
            "--light",
            "45,10",
            "--light",
            "point:0,0,50",
            "--mesh",
            "sphere",
            "--camera",
            "orbit:30,40",
            "--size",
            "80x60",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(
        image::open(&out).expect("png").to_rgba8().dimensions(),
        (80, 60)
    );

    for (args, needle) in [
        (vec!["--light", "60"], "\"60\"".to_string()),
        (vec!["--light", "60,30", "--size", "12"], "WxH".into()),
        (vec!["--light", "60,30", "--mesh", "cube"], "cube".into()),
        (
            vec!["--light", "60,30", "--backend", "metal"],
            "metal".into(),
        ),
        (vec!["--light", "60,30", "--camera", "side"], "side".into()),
        (vec!["--view", "difference"], "--compare".into()),
    ] {
        let o = bin()
            .args(["render"])
            .arg(&fx.part)
            .args(&args)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(
            err.contains(&needle),
            "{args:?}: error does not name {needle}: {err}"
        );
    }
    let o = bin()
        .args([
            "render",
            "/nonexistent/x.abtf",
            "--light",
            "60,30",
            "--backend",
            "cpu",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("run");
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/x.abtf"));

    for view in ["difference", "overlay", "defect:1", "side"] {
        let o = bin()
            .args(["render", "--backend", "cpu", "--view", view, "--compare"])
            .arg(&fx.compare_dir)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run");
        assert!(
            o.status.success(),
            "--view {view}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    let gif = out_dir.path().join("s.gif");
    let o = bin()
        .args([
            "render",
            "--backend",
            "cpu",
            "--view",
            "sweep",
            "--frames",
            "3",
            "--size",
            "32x32",
            "--light",
            "60,0",
            "--compare",
        ])
        .arg(&fx.compare_dir)
        .arg("--out")
        .arg(&gif)
        .output()
        .expect("run");
    assert!(
        o.status.success(),
        "sweep: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(gif.exists());
}

/// Scattered (non-grid) ABTFs: the real photographs of samples/psm-cat (a
/// one-sided dome, 12 lights within 40° of the axis: most directions are
/// outside its hull) and the quick part with one situation left out (a grid
/// minus one plane: a scattered table covering the hemisphere).
struct ScatteredFixture {
    _dir: tempfile::TempDir,
    cat: PathBuf,
    holed: PathBuf,
}

static SCATTERED: OnceLock<ScatteredFixture> = OnceLock::new();

fn scattered_fixture() -> &'static ScatteredFixture {
    SCATTERED.get_or_init(|| {
        use abtf_inspect::abtf::{AbtfReader, write_abtf};
        use abtf_inspect::lighting::SituationTable;
        let dir = tempfile::tempdir().expect("temp dir");
        let samples = Path::new(env!("CARGO_MANIFEST_DIR")).join("samples/psm-cat");
        let rig = abtf_inspect::rig::folder::FolderRig::open(&samples, None).expect("psm-cat");
        let cat = dir.path().join("cat.abtf");
        let bo = BuildOptions {
            sample_type: abtf_inspect::abtf::SampleType::F16,
            ..BuildOptions::default()
        };
        build_abtf(&rig, &bo, &cat).expect("build cat");

        let part = AbtfReader::open(&fixture().part).expect("part");
        let mut header = part.header().clone();
        let keep: Vec<usize> = (0..part.plane_count()).filter(|&k| k != 21).collect();
        let situations = keep
            .iter()
            .map(|&k| header.situations.situations()[k])
            .collect();
        header.situations = SituationTable::new(situations);
        assert!(
            header.situations.grid().is_none(),
            "holed table is scattered"
        );
        let planes: Vec<Vec<f32>> = keep
            .iter()
            .map(|&k| part.plane_f32(k).expect("plane"))
            .collect();
        let holed = dir.path().join("holed.abtf");
        write_abtf(&holed, header, &planes).expect("write holed");
        ScatteredFixture {
            _dir: dir,
            cat,
            holed,
        }
    })
}

fn scattered_scenes(tex: &RelightTexture) -> Vec<(&'static str, Mesh, Camera, LightSet)> {
    let (wm, hm) = tex.size_mm();
    let r = 0.5 * wm.max(hm);
    let plane = |t: f64, p: f64| LightSet::directional(t, p);
    vec![
        (
            "plane θ20 φ70 (inside the cat hull)",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(20.0, 70.0),
        ),
        (
            "plane θ60 φ30",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(60.0, 30.0),
        ),
        (
            "plane zenith",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(0.0, 0.0),
        ),
        (
            "plane θ50 φ250 (outside the cat hull)",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(50.0, 250.0),
        ),
        (
            "plane horizon",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(89.5, 10.0),
        ),
        (
            "plane below horizon",
            Mesh::plane(wm, hm),
            Camera::Top,
            plane(120.0, 45.0),
        ),
        (
            "plane point + directional",
            Mesh::plane(wm, hm),
            Camera::Top,
            LightSet::new(vec![
                Light::point([0.3 * wm, 0.2 * hm, 0.6 * wm], 1.0),
                Light::directional(30.0, 100.0),
            ]),
        ),
        (
            "sphere orbit",
            Mesh::sphere(r, 96, 48),
            Camera::Orbit {
                azimuth_deg: 20.0,
                elevation_deg: 35.0,
                distance_mm: 0.0,
            },
            plane(25.0, 80.0),
        ),
    ]
}

#[test]
fn gpu_matches_cpu_reference_on_scattered_tables() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let fx = scattered_fixture();
    let mut c = Renderer::cpu();
    let mut worst = (0.0f64, 0u8);
    for path in [&fx.cat, &fx.holed] {
        let mut tex = RelightTexture::open(path).expect("scattered ABTF");
        assert!(
            tex.grid().is_none(),
            "{}: expected a scattered table",
            path.display()
        );
        let exposure = abtf_inspect::render::views::auto_exposure(&mut tex).expect("exposure");
        for (name, mesh, camera, lights) in scattered_scenes(&tex) {
            for (w, h) in [(128, 96), (67, 45)] {
                let spec = FrameSpec {
                    width: w,
                    height: h,
                    camera,
                    exposure,
                    output: Output::Srgb8,
                };
                let fg = g
                    .render(&mut tex, &mesh, &lights, &spec)
                    .expect("gpu frame");
                let fc = c
                    .render(&mut tex, &mesh, &lights, &spec)
                    .expect("cpu frame");
                let (mean, max, only_one, at) = srgb_diff(&fg, &fc);
                eprintln!(
                    "scattered {} {name} {w}x{h} on {}: mean {mean:.4}/255, max {max}/255 at {at:?}, {only_one} px covered by one only",
                    path.file_name().and_then(|n| n.to_str()).unwrap_or("?"),
                    g.description()
                );
                assert!(mean <= 1.0, "{name} {w}x{h}: mean error {mean}/255 > 1/255");
                assert!(
                    max <= 4,
                    "{name} {w}x{h}: max error {max}/255 > 4/255 at pixel {at:?}"
                );
                assert!(
                    only_one as f64 <= 0.01 * f64::from(w * h),
                    "{name} {w}x{h}: coverage differs at {only_one} px"
                );
                worst = (worst.0.max(mean), worst.1.max(max));
            }
        }
    }
    eprintln!(
        "GPU vs CPU on scattered tables, worst over all scenes: mean {:.4}/255, max {}/255",
        worst.0, worst.1
    );
}

/// Constant planes k + 1 over scattered tables (a dome with merged
/// near-duplicates, the psm-cat lights, a collinear set): the GPU's blend
/// against `SituationTable::weights`, inside and outside the hull, at the
/// zenith and below the horizon.
#[test]
fn gpu_scattered_weights_match_lighting_module() {
    use abtf_inspect::lighting::{Situation, SituationTable, dir_from_angles, horizon_visibility};
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let mut dome = Vec::new();
    for (k, &theta) in [12.0, 33.0, 57.0, 80.0].iter().enumerate() {
        let n = 5 + 3 * k;
        for j in 0..n {
            dome.push(Situation::from_angles(
                theta,
                360.0 * (j as f64 + 0.3 * k as f64) / n as f64,
            ));
        }
    }
    // Near-duplicates: merged (1e-6°) and kept (0.05°).
    dome.push(Situation::from_angles(33.0 + 1e-6, 0.0));
    dome.push(Situation::from_angles(45.0, 200.0));
    dome.push(Situation::from_angles(45.05, 200.0));
    let cat: Vec<Situation> = [
        [0.403259, 0.480808, 0.778592],
        [0.098227, 0.163712, 0.981606],
        [-0.065483, 0.180077, 0.981470],
        [-0.127999, 0.431998, 0.892745],
        [-0.328606, 0.485085, 0.810377],
        [0.098532, 0.049266, 0.993914],
    ]
    .iter()
    .filter_map(|d| Situation::from_dir(glam::DVec3::from_array(*d)))
    .collect();
    // Collinear through the zenith (φ 120 and 300): no triangle.
    let line: Vec<Situation> = [(35.0, 120.0), (70.0, 120.0), (10.0, 300.0)]
        .iter()
        .map(|&(t, p)| Situation::from_angles(t, p))
        .collect();
    let mesh = Mesh::plane(4.0, 4.0);
    let mut worst = 0.0f64;
    for (name, s) in [("dome", dome), ("cat", cat), ("line", line)] {
        let table = SituationTable::new(s);
        assert!(table.grid().is_none());
        let planes = (0..table.len())
            .map(|k| [(k + 1) as f32, 0.0, 0.0].repeat(16))
            .collect();
        let mut tex = RelightTexture::from_planes_table(name, 4, 4, 1.0, table.clone(), planes)
            .expect("planes");
        for theta in [
            0.0, 3.0, 12.0, 20.0, 33.0, 45.02, 57.0, 70.0, 85.0, 89.5, 90.0, 110.0,
        ] {
            for phi in [0.0, 17.0, 90.0, 120.0, 200.0, 271.0, 359.999] {
                let lights = LightSet::directional(theta, phi);
                let spec = FrameSpec {
                    output: Output::Linear,
                    ..FrameSpec::top(1, 1, 1.0)
                };
                let f = g.render(&mut tex, &mesh, &lights, &spec).expect("frame");
                let got = f64::from(linear(&f)[0]);
                let dir = dir_from_angles(theta, phi);
                let vis = horizon_visibility(dir);
                let want: f64 = table
                    .weights(dir)
                    .expect("scattered weights")
                    .iter()
                    .map(|&(k, wt)| wt * (k + 1) as f64)
                    .sum::<f64>()
                    * vis;
                let err = (got - want).abs() / want.max(1.0);
                worst = worst.max(err);
                assert!(
                    err <= 2e-3,
                    "{name}: θ={theta} φ={phi}: GPU blend {got}, lighting module {want}"
                );
            }
        }
    }
    eprintln!("scattered weights, GPU vs lighting module: worst relative error {worst:.2e}");
}

#[test]
fn scattered_upload_only_what_the_scene_needs() {
    let Some(mut g) = gpu() else { return };
    let _lock = GPU_LOCK.lock();
    let fx = scattered_fixture();
    let n = RelightTexture::open(&fx.holed)
        .expect("holed")
        .situation_count();
    assert_eq!(n, 79);
    let lights = LightSet::directional(60.0, 30.0);
    for policy in [UploadPolicy::NeededOnly, UploadPolicy::All] {
        let mut tex = RelightTexture::open(&fx.holed).expect("holed");
        let (wm, hm) = tex.size_mm();
        g.set_upload_policy(policy);
        let spec = FrameSpec::top(128, 128, 0.02);
        let f = g
            .render(&mut tex, &Mesh::plane(wm, hm), &lights, &spec)
            .expect("frame");
        let s = f.stats;
        eprintln!(
            "scattered plane {policy:?}: {} layers uploaded",
            s.uploaded_layers
        );
        match policy {
            UploadPolicy::NeededOnly => assert!(
                (1..=6).contains(&s.uploaded_layers),
                "one light on a plane needs its triangle's planes: {s:?}"
            ),
            UploadPolicy::All => assert_eq!(s.uploaded_layers, n, "no pole plane: {s:?}"),
        }
        // The needed-only frame equals the everything-uploaded frame.
        let f2 = g
            .render(&mut tex, &Mesh::plane(wm, hm), &lights, &spec)
            .expect("frame");
        assert_eq!(f2.stats.uploaded_layers, 0, "{policy:?}: re-uploaded");
        let cpu = Renderer::cpu()
            .render(&mut tex, &Mesh::plane(wm, hm), &lights, &spec)
            .expect("cpu");
        let (mean, max, _, at) = srgb_diff(&f2, &cpu);
        assert!(
            mean <= 1.0 && max <= 4,
            "{policy:?}: mean {mean} max {max} at {at:?}"
        );
        g.evict(&tex);
    }
    g.set_upload_policy(UploadPolicy::NeededOnly);
}

#[test]
fn cpu_relights_scattered_abtfs_and_the_cli_accepts_them() {
    let fx = scattered_fixture();
    let mut tex = RelightTexture::open(&fx.cat).expect("cat");
    assert_eq!(tex.situation_count(), 12);
    let (wm, hm) = tex.size_mm();
    let spec = FrameSpec {
        output: Output::Linear,
        ..FrameSpec::top(tex.width(), tex.height(), 1.0)
    };
    // At a capture light the relit plane is that photograph.
    let reader = abtf_inspect::abtf::AbtfReader::open(&fx.cat).expect("reader");
    let s = reader.header().situations.situations()[4];
    let f = Renderer::cpu()
        .render(
            &mut tex,
            &Mesh::plane(wm, hm),
            &LightSet::directional(s.theta_deg, s.phi_deg),
            &spec,
        )
        .expect("cpu");
    let plane = reader.plane_f32(4).expect("plane");
    let lin = linear(&f);
    let ch = reader.header().channels as usize;
    let mut worst = (0.0f32, 0usize);
    for (i, px) in lin.chunks_exact(4).enumerate() {
        let want = plane[i * ch];
        let d = (px[0] - want).abs();
        if d > worst.0 {
            worst = (d, i);
        }
    }
    // f16 planes; the weight at a vertex is 1 to rounding of the angles.
    assert!(worst.0 < 2e-3, "pixel {} differs by {}", worst.1, worst.0);

    let out_dir = tempfile::tempdir().expect("temp");
    let out = out_dir.path().join("cat.png");
    let o = bin()
        .args(["render"])
        .arg(&fx.cat)
        .args(["--light", "30,120", "--backend", "cpu", "--out"])
        .arg(&out)
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.exists());
}
