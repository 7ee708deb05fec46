//! The golden model end to end on synthetic ABTFs: statistics, extension,
//! noise floor, registration, compatibility checks and atomic writes.
//!
//! Parts are made analytically: a band-limited texture f (a sum of
//! sinusoids, wavelengths 7-20 px) seen through a known placement, so that a
//! part "shifted by 3 px" is exact and not itself a resampling.

use abtf_inspect::abtf::{AbtfHeader, AbtfReader, Metadata, SampleType, write_abtf};
use abtf_inspect::golden::{
    GoldenError, GoldenModel, GoldenOptions, GoldenProgress, INFO_FILE, MEAN_FILE, NoiseModel,
    build_golden, build_golden_with_progress, extend_golden, extend_golden_with_progress,
};
use abtf_inspect::inspect::Rigid;
use abtf_inspect::lighting::SituationTable;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

const W: u32 = 48;
const H: u32 = 48;

fn table() -> SituationTable {
    // 3 θ × 4 φ = 12 situations.
    SituationTable::from_grid(&[10.0, 40.0, 70.0], &[0.0, 90.0, 180.0, 270.0])
}

fn header(
    w: u32,
    h: u32,
    channels: u32,
    table: SituationTable,
    profile: &str,
    id: &str,
) -> AbtfHeader {
    AbtfHeader {
        width: w,
        height: h,
        channels,
        sample_type: SampleType::F32,
        value_scale: 1.0,
        mm_per_px: 0.05,
        situations: table,
        metadata: Metadata {
            part_id: id.into(),
            profile: profile.into(),
            created_utc: "2025-01-01T00:00:00Z".into(),
            rig: "test".into(),
            extra: Default::default(),
        },
    }
}

/// The part texture at reference-frame point (x, y), about [-1, 1].
fn texture(x: f64, y: f64) -> f64 {
    const WAVES: [(f64, f64, f64); 8] = [
        (7.0, 0.3, 0.1),
        (9.0, 1.3, 1.7),
        (11.0, 2.1, 0.4),
        (13.0, 2.9, 2.2),
        (15.0, 0.8, 3.0),
        (17.0, 1.9, 0.9),
        (19.0, 2.5, 1.2),
        (20.0, 0.1, 2.6),
    ];
    WAVES
        .iter()
        .map(|&(wl, dir, phase)| {
            let k = std::f64::consts::TAU / wl;
            (k * (x * dir.cos() + y * dir.sin()) + phase).sin()
        })
        .sum::<f64>()
        / 4.0
}

/// Value of situation `i`, channel `c` at reference point g: a level near 50
/// (an ABTF value: reading 0.5 at 10 ms) modulated by the texture.
fn radiance(i: usize, c: usize, g: [f64; 2]) -> f64 {
    let gain = 1.0 + 0.1 * i as f64 + 0.05 * c as f64;
    gain * (50.0 + 10.0 * texture(g[0], g[1]))
}

/// The planes of a part lying at `golden_from_sample` with Gaussian noise.
fn part_planes(h: &AbtfHeader, golden_from_sample: Rigid, sigma: f64, seed: u64) -> Vec<Vec<f32>> {
    let c = Rigid::image_center(h.width, h.height);
    let ch = h.channels as usize;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let noise = Normal::new(0.0, sigma.max(1e-300)).unwrap();
    (0..h.situations.len())
        .map(|i| {
            let mut plane = Vec::with_capacity((h.width * h.height) as usize * ch);
            for y in 0..h.height {
                for x in 0..h.width {
                    let g = golden_from_sample.apply(c, [f64::from(x), f64::from(y)]);
                    for k in 0..ch {
                        let n = if sigma > 0.0 {
                            noise.sample(&mut rng)
                        } else {
                            0.0
                        };
                        plane.push((radiance(i, k, g) + n) as f32);
                    }
                }
            }
            plane
        })
        .collect()
}

struct Part {
    path: PathBuf,
}

fn make_part(dir: &Path, name: &str, h: &AbtfHeader, t: Rigid, sigma: f64, seed: u64) -> Part {
    let path = dir.join(name);
    let mut h = h.clone();
    h.metadata.part_id = name.into();
    write_abtf(&path, h.clone(), &part_planes(&h, t, sigma, seed)).unwrap();
    Part { path }
}

fn noise() -> NoiseModel {
    NoiseModel {
        exposure_s: 0.01,
        full_well_e: 15000.0,
        read_noise_e: 5.0,
        bit_depth: 12,
        relative_floor: NoiseModel::DEFAULT_RELATIVE_FLOOR,
        storage_step: 0.0,
    }
}

fn opts() -> GoldenOptions {
    GoldenOptions::new(noise())
}

fn paths(parts: &[&Part]) -> Vec<PathBuf> {
    parts.iter().map(|p| p.path.clone()).collect()
}

/// Names in `dir`, sorted.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Every file of a model folder, name → bytes.
fn snapshot(dir: &Path) -> Vec<(String, Vec<u8>)> {
    entries(dir)
        .into_iter()
        .map(|n| {
            let b = std::fs::read(dir.join(&n)).unwrap();
            (n, b)
        })
        .collect()
}

fn base_header() -> AbtfHeader {
    header(W, H, 1, table(), "test-profile", "")
}

#[test]
fn single_part_spread_is_the_noise_floor() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.0, 1);
    let g = dir.path().join("G");
    let report = build_golden(&paths(&[&a]), &g, &opts()).unwrap();
    assert_eq!(report.part_count, 1);
    let model = GoldenModel::open(&g).unwrap();
    assert_eq!(model.count(), 1);
    assert!(model.valid_count().iter().all(|&c| c == 1));
    let reader = AbtfReader::open(&a.path).unwrap();
    let spp = model.samples_per_plane();
    let (mut mean, mut spread, mut var) = (vec![0f32; spp], vec![0f32; spp], vec![0f32; spp]);
    let nm = model.noise_model();
    for i in 0..model.situation_count() {
        let want = reader.plane_f32(i).unwrap();
        model.mean_plane(i, &mut mean).unwrap();
        model.spread_plane(i, &mut spread).unwrap();
        model.variance_plane(i, &mut var).unwrap();
        for k in 0..spp {
            assert_eq!(
                mean[k], want[k],
                "situation {i}, pixel {k}: mean is the part"
            );
            assert_eq!(
                var[k], 0.0,
                "situation {i}, pixel {k}: one part has no sample variance"
            );
            let floor = nm.sigma(f64::from(mean[k])) as f32;
            assert!(
                (spread[k] - floor).abs() <= 1e-6 * floor,
                "situation {i}, pixel {k}: spread {} vs noise floor {floor}",
                spread[k]
            );
            assert!(spread[k] > 0.0);
        }
    }
    // The floor is the documented formula: 2 % of ~50 dominates the sensor.
    let x = f64::from(mean[0]);
    let sensor =
        ((x * 0.01) / 15000.0 + (5.0f64 / 15000.0).powi(2) + (1.0 / 4095.0f64).powi(2) / 12.0)
            / 1e-4;
    let want = (sensor + (0.02 * x).powi(2)).sqrt() as f32;
    assert!(
        (spread[0] - want).abs() <= 1e-5 * want,
        "{} vs {want}",
        spread[0]
    );
}

#[test]
fn registration_is_applied() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.0, 1);
    // B shows the part 3 px further right: sample pixel s is golden s − 3.
    let b = make_part(dir.path(), "B.abtf", &h, Rigid::new(-3.0, 0.0, 0.0), 0.0, 2);
    let g = dir.path().join("G");
    let report = build_golden(&paths(&[&a, &b]), &g, &opts()).unwrap();
    let t = report.added[1].golden_from_sample;
    assert!(
        (t.dx_px + 3.0).abs() < 0.02 && t.dy_px.abs() < 0.02 && t.rotation_deg.abs() < 0.02,
        "registration found {t:?}, expected dx -3"
    );
    let model = GoldenModel::open(&g).unwrap();
    let stored = model.parts()[1].golden_from_sample;
    assert!(
        (stored.dx_px - t.dx_px).abs() < 1e-12 && (stored.dy_px - t.dy_px).abs() < 1e-12,
        "transform stored: {stored:?} vs reported {t:?}"
    );
    // Golden pixel x takes B at x + 3, inside for x <= W - 4.
    for y in 0..H as usize {
        for x in 0..W as usize {
            let want = if x + 3 < W as usize { 2 } else { 1 };
            let got = model.valid_count()[y * W as usize + x];
            assert_eq!(got, want, "count at ({x}, {y})");
        }
    }
    let ra = AbtfReader::open(&a.path).unwrap();
    let rb = AbtfReader::open(&b.path).unwrap();
    let mut mean = vec![0f32; model.samples_per_plane()];
    let (mut err, mut naive_err, mut n) = (0f64, 0f64, 0usize);
    for i in 0..model.situation_count() {
        model.mean_plane(i, &mut mean).unwrap();
        let pa = ra.plane_f32(i).unwrap();
        let pb = rb.plane_f32(i).unwrap();
        for y in 4..H as usize - 4 {
            for x in 4..W as usize - 4 {
                let k = y * W as usize + x;
                let e = f64::from(mean[k] - pa[k]);
                assert!(
                    e.abs() < 0.25,
                    "situation {i}, pixel ({x}, {y}): mean {} vs part A {}",
                    mean[k],
                    pa[k]
                );
                err += e * e;
                naive_err += f64::from((pa[k] + pb[k]) / 2.0 - pa[k]).powi(2);
                n += 1;
            }
        }
    }
    let (rms, naive) = ((err / n as f64).sqrt(), (naive_err / n as f64).sqrt());
    assert!(
        rms < 0.05 && naive > 20.0 * rms,
        "registered RMS error {rms}, unregistered {naive}"
    );
}

/// A part of an anisotropic product turned by `t`: at sample pixel s in its
/// situation at azimuth φ_s it shows golden point g = t(s) lit from
/// golden-frame azimuth φ_s + ψ, the response `level(g) (1 + 0.4 cos(φ −
/// β(g)))` (a sheen with a slowly varying preferred direction β).
fn aniso_planes(h: &AbtfHeader, t: Rigid) -> Vec<Vec<f32>> {
    let c = Rigid::image_center(h.width, h.height);
    h.situations
        .situations()
        .iter()
        .map(|sit| {
            let mut plane = Vec::with_capacity((h.width * h.height) as usize);
            for y in 0..h.height {
                for x in 0..h.width {
                    let g = t.apply(c, [f64::from(x), f64::from(y)]);
                    let beta = 0.5 + 0.8 * (g[0] / 30.0).sin();
                    let phi = (sit.phi_deg + t.rotation_deg).to_radians();
                    let level = 50.0 + 10.0 * texture(g[0], g[1]);
                    plane.push((level * (1.0 + 0.4 * (phi - beta).cos())) as f32);
                }
            }
            plane
        })
        .collect()
}

#[test]
fn azimuth_compensation_is_optional_and_recorded_per_part() {
    use abtf_inspect::inspect::planes::AzimuthCompensation;
    let dir = tempfile::tempdir().unwrap();
    let phis: Vec<f64> = (0..24).map(|k| 15.0 * k as f64).collect();
    let h = header(
        W,
        H,
        1,
        SituationTable::from_grid(&[30.0, 60.0], &phis),
        "p",
        "",
    );
    let write = |name: &str, t: Rigid| {
        let path = dir.path().join(name);
        let mut h = h.clone();
        h.metadata.part_id = name.into();
        write_abtf(&path, h.clone(), &aniso_planes(&h, t)).unwrap();
        path
    };
    let a = write("A.abtf", Rigid::IDENTITY);
    let b = write("B.abtf", Rigid::new(0.6, -0.4, 3.0));
    let ra = AbtfReader::open(&a).unwrap();
    // RMS of golden mean − part A (the reference) over the interior.
    let rms_vs_a = |model: &GoldenModel| {
        let mut mean = vec![0f32; model.samples_per_plane()];
        let (mut e, mut n) = (0f64, 0usize);
        for i in 0..model.situation_count() {
            model.mean_plane(i, &mut mean).unwrap();
            let pa = ra.plane_f32(i).unwrap();
            for y in 6..H as usize - 6 {
                for x in 6..W as usize - 6 {
                    let k = y * W as usize + x;
                    e += f64::from(mean[k] - pa[k]).powi(2);
                    n += 1;
                }
            }
        }
        (e / n as f64).sqrt()
    };
    let mut results = Vec::new();
    for mode in [AzimuthCompensation::Off, AzimuthCompensation::Registered] {
        let g = dir.path().join(mode.name());
        let mut o = opts();
        o.azimuth = mode;
        let report = build_golden(&[a.clone(), b.clone()], &g, &o).unwrap();
        let model = GoldenModel::open(&g).unwrap();
        let parts = model.parts();
        assert_eq!(
            parts[0].azimuth_compensation_deg, 0.0,
            "{mode:?}: reference"
        );
        let psi = parts[1].golden_from_sample.rotation_deg;
        assert!((psi - 3.0).abs() < 0.02, "{mode:?}: registered {psi}");
        let want = if mode == AzimuthCompensation::Off {
            0.0
        } else {
            psi
        };
        assert_eq!(parts[1].azimuth_compensation_deg, want, "{mode:?}: part B");
        assert_eq!(
            report.added[1].azimuth_compensation_deg, want,
            "{mode:?}: report"
        );
        results.push((g, rms_vs_a(&model)));
    }
    // Part B seen at φ + 3° differs from A by up to 0.4·60·sin 3° ≈ 1.3;
    // interpolated at φ − ψ over 15° steps by ≈ 0.1.
    let (off, on) = (results[0].1, results[1].1);
    eprintln!("golden mean vs reference: RMS {on:.3} compensated, {off:.3} not");
    assert!(
        on < 0.25 * off,
        "mean vs reference: RMS {on} compensated, {off} not"
    );

    // golden.json records it per part; a model written before the key
    // existed still opens and reads 0.
    let g = &results[1].0;
    let path = g.join(INFO_FILE);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let recorded = json["parts"][1]["azimuth_compensation_deg"]
        .as_f64()
        .unwrap();
    assert!((recorded - 3.0).abs() < 0.02, "golden.json: {recorded}");
    for part in json["parts"].as_array_mut().unwrap() {
        part.as_object_mut()
            .unwrap()
            .remove("azimuth_compensation_deg");
    }
    std::fs::write(&path, serde_json::to_vec_pretty(&json).unwrap()).unwrap();
    let old = GoldenModel::open(g).unwrap();
    assert!(
        old.parts()
            .iter()
            .all(|p| p.azimuth_compensation_deg == 0.0)
    );
}

fn compare_models(all: &GoldenModel, ext: &GoldenModel) {
    assert_eq!(all.count(), ext.count());
    assert_eq!(all.valid_count(), ext.valid_count(), "per-pixel counts");
    for (p, q) in all.parts().iter().zip(ext.parts()) {
        assert_eq!(p.part_id, q.part_id);
        let (s, t) = (p.golden_from_sample, q.golden_from_sample);
        assert!(
            (s.dx_px - t.dx_px).abs() < 1e-9
                && (s.dy_px - t.dy_px).abs() < 1e-9
                && (s.rotation_deg - t.rotation_deg).abs() < 1e-9,
            "{}: {s:?} vs {t:?}",
            p.part_id
        );
    }
    let spp = all.samples_per_plane();
    let mut buf = [
        vec![0f32; spp],
        vec![0f32; spp],
        vec![0f32; spp],
        vec![0f32; spp],
    ];
    let (mut worst_mean, mut worst_m2) = (0f64, 0f64);
    for i in 0..all.situation_count() {
        let [ma, mb, sa, sb] = &mut buf;
        all.mean_plane(i, ma).unwrap();
        ext.mean_plane(i, mb).unwrap();
        all.m2_plane(i, sa).unwrap();
        ext.m2_plane(i, sb).unwrap();
        for k in 0..spp {
            let rel_mean = f64::from((ma[k] - mb[k]).abs()) / f64::from(ma[k].abs());
            let rel_m2 = f64::from((sa[k] - sb[k]).abs()) / f64::from(sa[k].abs()).max(1e-30);
            worst_mean = worst_mean.max(rel_mean);
            worst_m2 = worst_m2.max(rel_m2);
            assert!(
                rel_mean <= 1e-6,
                "situation {i}, sample {k}: mean all-at-once {} vs extended {}",
                ma[k],
                mb[k]
            );
            assert!(
                rel_m2 <= 1e-6,
                "situation {i}, sample {k}: M2 all-at-once {} vs extended {}",
                sa[k],
                sb[k]
            );
        }
    }
    eprintln!("extend vs all at once: worst relative mean {worst_mean:e}, M2 {worst_m2:e}");
}

#[test]
fn extend_equals_all_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let h = header(W, H, 3, table(), "test-profile", "");
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.7, 1);
    let b = make_part(dir.path(), "B.abtf", &h, Rigid::new(1.5, -2.0, 0.0), 0.7, 2);
    let c = make_part(dir.path(), "C.abtf", &h, Rigid::new(-0.6, 0.4, 1.0), 0.7, 3);
    let d = make_part(dir.path(), "D.abtf", &h, Rigid::new(2.2, 1.1, -0.5), 0.7, 4);
    let all = dir.path().join("ALL");
    let ext = dir.path().join("EXT");
    build_golden(&paths(&[&a, &b, &c, &d]), &all, &opts()).unwrap();
    build_golden(&paths(&[&a, &b]), &ext, &opts()).unwrap();
    let before = GoldenModel::open(&ext).unwrap();
    let created = before.created_utc().to_string();
    drop(before);
    let report = extend_golden(&ext, &paths(&[&c, &d]), &opts()).unwrap();
    assert_eq!(report.part_count, 4);
    assert_eq!(report.added.len(), 2);
    let (all, ext_m) = (
        GoldenModel::open(&all).unwrap(),
        GoldenModel::open(&ext).unwrap(),
    );
    assert_eq!(
        ext_m.created_utc(),
        created,
        "extension keeps the creation time"
    );
    compare_models(&all, &ext_m);
    // The stored sensitivity `auto:N` selects by is what the planes give,
    // bit for bit, after a build and after an extension.
    for model in [&all, &ext_m] {
        let every: Vec<usize> = (0..model.situation_count()).collect();
        let stored = model.stored_sensitivity().expect("golden.json sensitivity");
        let read = abtf_inspect::inspect::select::sensitivity_from_planes(model, &every).unwrap();
        assert_eq!(stored, read.as_slice());
        assert!(stored.iter().any(|&q| q > 0.0), "{stored:?}");
    }
    // Every output is finite and counts are at least 1 (the reference
    // covers every pixel); the spread never drops below the floor.
    let spp = all.samples_per_plane();
    let (mut m, mut s, mut v, mut m2) = (
        vec![0f32; spp],
        vec![0f32; spp],
        vec![0f32; spp],
        vec![0f32; spp],
    );
    for model in [&all, &ext_m] {
        assert!(model.valid_count().iter().all(|&c| (1..=4).contains(&c)));
        assert!(model.valid_count().contains(&4));
        assert!(
            model
                .registration_image()
                .data
                .iter()
                .all(|x| x.is_finite())
        );
        for i in 0..model.situation_count() {
            model.mean_and_spread_plane(i, &mut m, &mut s).unwrap();
            model.variance_plane(i, &mut v).unwrap();
            model.m2_plane(i, &mut m2).unwrap();
            for k in 0..spp {
                assert!(
                    m[k].is_finite() && s[k].is_finite() && v[k].is_finite() && m2[k] >= 0.0,
                    "situation {i}, sample {k}: mean {} spread {} variance {} m2 {}",
                    m[k],
                    s[k],
                    v[k],
                    m2[k]
                );
                let floor = model.noise_model().sigma(f64::from(m[k])) as f32;
                assert!(
                    s[k] >= floor * (1.0 - 1e-6),
                    "situation {i}, sample {k}: spread below floor"
                );
            }
        }
    }
}

#[test]
fn sample_variance_of_many_parts_matches_the_noise() {
    // Aligned parts (no registration error) with σ = 0.7 noise: the stored
    // variance estimates σ² (mean over pixels within 10 %).
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let parts: Vec<Part> = (0..6)
        .map(|k| {
            make_part(
                dir.path(),
                &format!("P{k}.abtf"),
                &h,
                Rigid::IDENTITY,
                0.7,
                10 + k,
            )
        })
        .collect();
    let g = dir.path().join("G");
    build_golden(
        &parts.iter().map(|p| p.path.clone()).collect::<Vec<_>>(),
        &g,
        &opts(),
    )
    .unwrap();
    let model = GoldenModel::open(&g).unwrap();
    let mut v = vec![0f32; model.samples_per_plane()];
    model.variance_plane(0, &mut v).unwrap();
    let mean_var = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
    assert!(
        (mean_var - 0.49).abs() < 0.049,
        "mean sample variance {mean_var}, want 0.49"
    );
}

fn expect_incompatible(result: Result<impl std::fmt::Debug, GoldenError>, file: &str, what: &str) {
    match result {
        Err(e @ GoldenError::Incompatible { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains(file), "message {msg:?} should name {file}");
            assert!(msg.contains(what), "message {msg:?} should say {what:?}");
        }
        other => panic!("expected an incompatibility naming {file}, got {other:?}"),
    }
}

#[test]
fn mismatched_parts_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.0, 1);
    let small = make_part(
        dir.path(),
        "small.abtf",
        &header(32, 48, 1, table(), "test-profile", ""),
        Rigid::IDENTITY,
        0.0,
        2,
    );
    let rgb = make_part(
        dir.path(),
        "rgb.abtf",
        &header(W, H, 3, table(), "test-profile", ""),
        Rigid::IDENTITY,
        0.0,
        3,
    );
    let turned = make_part(
        dir.path(),
        "turned.abtf",
        &header(
            W,
            H,
            1,
            SituationTable::from_grid(&[10.0, 40.0, 70.0], &[0.0, 90.0, 180.0, 271.0]),
            "test-profile",
            "",
        ),
        Rigid::IDENTITY,
        0.0,
        4,
    );
    let other = make_part(
        dir.path(),
        "other-profile.abtf",
        &header(W, H, 1, table(), "line-512", ""),
        Rigid::IDENTITY,
        0.0,
        5,
    );
    let g = dir.path().join("G");
    for (part, what) in [
        (&small, "size 32x48"),
        (&rgb, "3 channels"),
        (&turned, "situation 9"),
        (&other, "profile `line-512`"),
    ] {
        let name = part
            .path
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        expect_incompatible(build_golden(&paths(&[&a, part]), &g, &opts()), &name, what);
        assert!(!g.exists(), "{name}: a failed build must leave no model");
    }
    // The same checks guard an extension.
    build_golden(&paths(&[&a]), &g, &opts()).unwrap();
    expect_incompatible(
        extend_golden(&g, &paths(&[&rgb]), &opts()),
        "rgb.abtf",
        "channels",
    );
    assert!(matches!(
        build_golden(&[], &dir.path().join("H"), &opts()),
        Err(GoldenError::NoParts)
    ));
    let missing = dir.path().join("missing.abtf");
    let e = build_golden(&[a.path.clone(), missing], &dir.path().join("H"), &opts()).unwrap_err();
    assert!(e.to_string().contains("missing.abtf"), "{e}");
}

#[test]
fn a_part_that_does_not_register_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.0, 1);
    // An empty turntable: a constant image.
    let planes = vec![vec![3.0f32; (W * H) as usize]; h.situations.len()];
    let empty = dir.path().join("empty.abtf");
    write_abtf(&empty, h.clone(), &planes).unwrap();
    let g = dir.path().join("G");
    match build_golden(&[a.path.clone(), empty], &g, &opts()) {
        Err(e @ GoldenError::Register { .. }) => {
            assert!(e.to_string().contains("empty.abtf"), "{e}")
        }
        other => panic!("expected a registration error, got {other:?}"),
    }
    assert!(!g.exists());
    assert_eq!(
        entries(dir.path()),
        ["A.abtf", "empty.abtf"],
        "nothing left behind"
    );
}

/// A cancel flag that trips once `after` planes are done.
fn cancel_after(after: usize) -> (GoldenOptions, impl Fn(&GoldenProgress) + Sync) {
    let flag = Arc::new(AtomicBool::new(false));
    let mut o = opts();
    o.cancel = Some(flag.clone());
    let progress = move |p: &GoldenProgress| {
        if let GoldenProgress::Planes { done, .. } = p {
            if *done >= after {
                flag.store(true, Ordering::Relaxed);
            }
        }
    };
    (o, progress)
}

#[test]
fn failed_build_leaves_no_model_and_failed_extend_keeps_the_old() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.5, 1);
    let b = make_part(dir.path(), "B.abtf", &h, Rigid::new(1.0, 0.5, 0.3), 0.5, 2);
    let c = make_part(dir.path(), "C.abtf", &h, Rigid::new(-1.0, 0.5, 0.0), 0.5, 3);
    let g = dir.path().join("G");
    let before = entries(dir.path());

    // Cancelled in the middle of writing planes.
    let (o, progress) = cancel_after(3);
    let r = build_golden_with_progress(&paths(&[&a, &b]), &g, &o, &progress);
    assert!(matches!(r, Err(GoldenError::Cancelled)), "{r:?}");
    assert!(!g.exists(), "cancelled build left a model");
    assert_eq!(
        entries(dir.path()),
        before,
        "cancelled build left files behind"
    );

    // A damaged plane in a part.
    let damaged = dir.path().join("damaged.abtf");
    std::fs::copy(&b.path, &damaged).unwrap();
    let mut bytes = std::fs::read(&damaged).unwrap();
    let last = bytes.len() - 10;
    bytes[last] ^= 0x40;
    std::fs::write(&damaged, &bytes).unwrap();
    let e = build_golden(&[a.path.clone(), damaged.clone()], &g, &opts()).unwrap_err();
    assert!(e.to_string().contains("damaged.abtf"), "{e}");
    assert!(e.to_string().contains("checksum"), "{e}");
    assert!(!g.exists());

    // A good model, then failed extensions: it stays byte for byte.
    build_golden(&paths(&[&a, &b]), &g, &opts()).unwrap();
    let old = snapshot(&g);
    let around = entries(dir.path());
    let (o, progress) = cancel_after(5);
    let r = extend_golden_with_progress(&g, &paths(&[&c]), &o, &progress);
    assert!(matches!(r, Err(GoldenError::Cancelled)), "{r:?}");
    assert!(snapshot(&g) == old, "cancelled extension changed the model");
    assert_eq!(
        entries(dir.path()),
        around,
        "cancelled extension left files behind"
    );
    let e = extend_golden(&g, &[damaged], &opts()).unwrap_err();
    assert!(e.to_string().contains("damaged.abtf"), "{e}");
    assert!(snapshot(&g) == old, "failed extension changed the model");
    assert_eq!(entries(dir.path()), around);

    // A successful extension replaces it and leaves nothing else.
    extend_golden(&g, &paths(&[&c]), &opts()).unwrap();
    assert_eq!(GoldenModel::open(&g).unwrap().count(), 3);
    assert_eq!(
        entries(dir.path()),
        around,
        "old model or temporary left behind"
    );
}

#[test]
fn existing_output_is_refused_unless_replacing_a_golden_model() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.5, 1);
    let b = make_part(dir.path(), "B.abtf", &h, Rigid::IDENTITY, 0.5, 2);
    let g = dir.path().join("G");
    build_golden(&paths(&[&a]), &g, &opts()).unwrap();
    let e = build_golden(&paths(&[&a, &b]), &g, &opts()).unwrap_err();
    assert!(matches!(e, GoldenError::Exists { .. }), "{e:?}");
    let mut o = opts();
    o.replace = true;
    build_golden(&paths(&[&a, &b]), &g, &o).unwrap();
    assert_eq!(GoldenModel::open(&g).unwrap().count(), 2);
    // Never replaces a folder that is not a golden model.
    let other = dir.path().join("photos");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("keep.txt"), b"mine").unwrap();
    let e = build_golden(&paths(&[&a]), &other, &o).unwrap_err();
    assert!(matches!(e, GoldenError::NotReplaceable { .. }), "{e:?}");
    assert_eq!(std::fs::read(other.join("keep.txt")).unwrap(), b"mine");
}

#[test]
fn model_is_shareable_across_threads() {
    fn shareable<T: Send + Sync>() {}
    shareable::<GoldenModel>();
}

#[test]
fn open_checks_the_description() {
    let dir = tempfile::tempdir().unwrap();
    let h = base_header();
    let a = make_part(dir.path(), "A.abtf", &h, Rigid::IDENTITY, 0.5, 1);
    let g = dir.path().join("G");
    build_golden(&paths(&[&a]), &g, &opts()).unwrap();
    let model = GoldenModel::open(&g).unwrap();
    assert_eq!(model.header().width, W);
    assert_eq!(model.header().sample_type, SampleType::F32);
    assert_eq!(model.profile_name(), "test-profile");
    assert!(model.parts()[0].path.ends_with("A.abtf"));
    assert_eq!(model.parts()[0].part_id, "A.abtf");
    assert!(!model.updated_utc().is_empty());
    drop(model);

    let info = g.join(INFO_FILE);
    let text = std::fs::read_to_string(&info).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(json["format"], "abtf-golden");
    assert_eq!(json["version"], 1);
    assert_eq!(json["part_count"], 1);
    std::fs::write(
        &info,
        text.replace("\"part_count\": 1", "\"part_count\": 2"),
    )
    .unwrap();
    let e = GoldenModel::open(&g).unwrap_err();
    assert!(e.to_string().contains("golden.json"), "{e}");
    assert!(e.to_string().contains("part_count"), "{e}");
    std::fs::write(&info, text.replace("\"version\": 1", "\"version\": 9")).unwrap();
    let e = GoldenModel::open(&g).unwrap_err();
    assert!(
        matches!(e, GoldenError::UnsupportedVersion { version: 9, .. }),
        "{e:?}"
    );
    std::fs::write(&info, &text).unwrap();
    std::fs::remove_file(g.join(MEAN_FILE)).unwrap();
    let e = GoldenModel::open(&g).unwrap_err();
    assert!(e.to_string().contains("mean.abtf"), "{e}");
    let e = GoldenModel::open(&dir.path().join("nowhere")).unwrap_err();
    assert!(matches!(e, GoldenError::NotFound { .. }), "{e:?}");
}

/// The measurement of the issue: a golden model from 5 parts of the default
/// profile (480 situations, 256² mono f16), made with the virtual rig. Run
/// with `cargo test --release --test golden -- --ignored --nocapture`.
#[test]
#[ignore = "measurement: builds 5 default-profile parts (release build recommended)"]
fn measure_default_profile_five_parts() {
    use abtf_inspect::build::{BuildOptions, build_abtf};
    use abtf_inspect::profile::Profile;
    use abtf_inspect::rig::sim::SimRig;
    let profile = Profile::builtin("default").unwrap();
    let dir = tempfile::tempdir().unwrap();
    // GOLDEN_MEASURE_PARTS=DIR keeps the scanned parts there for reruns.
    let parts_dir = std::env::var_os("GOLDEN_MEASURE_PARTS")
        .map(PathBuf::from)
        .unwrap_or_else(|| dir.path().to_path_buf());
    std::fs::create_dir_all(&parts_dir).unwrap();
    let t0 = std::time::Instant::now();
    let mut parts = Vec::new();
    for k in 0..5u64 {
        let out = parts_dir.join(format!("good-{k}.abtf"));
        if AbtfReader::open(&out).is_ok() {
            parts.push(out);
            continue;
        }
        let rig = SimRig::new(&profile, &format!("good-{k}"), 100 + k, vec![]).unwrap();
        let bo = BuildOptions {
            sample_type: profile.acquisition.sample_type,
            resample: profile.acquisition.resample,
            profile_name: profile.name.clone(),
            ..BuildOptions::default()
        };
        build_abtf(&rig, &bo, &out).unwrap();
        parts.push(out);
    }
    eprintln!("scanned 5 parts in {:.2} s", t0.elapsed().as_secs_f64());
    let g = dir.path().join("G");
    let report = build_golden(&parts, &g, &GoldenOptions::from_profile(&profile)).unwrap();
    eprintln!(
        "golden of 5 parts ({} situations, {}x{}x{}): {:.2} s total, {:.2} s registration, {:.2} s accumulation; threads {}",
        report.situations,
        report.width,
        report.height,
        report.channels,
        report.seconds,
        report.register_seconds,
        report.accumulate_seconds,
        rayon::current_num_threads()
    );
    for p in &report.added {
        eprintln!(
            "  {}: dx {:.3} dy {:.3} rot {:.3} residual {:.3} ncc {:.3} valid {:.3}",
            p.part_id,
            p.golden_from_sample.dx_px,
            p.golden_from_sample.dy_px,
            p.golden_from_sample.rotation_deg,
            p.residual,
            p.ncc,
            p.valid_fraction
        );
    }
    let t1 = std::time::Instant::now();
    let report = extend_golden(&g, &parts[..1], &GoldenOptions::from_profile(&profile)).unwrap();
    eprintln!(
        "extend by 1 part: {:.2} s ({:.2} s measured outside)",
        report.seconds,
        t1.elapsed().as_secs_f64()
    );
}
