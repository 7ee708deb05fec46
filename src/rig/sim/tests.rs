//! Tests of the virtual rig (quick sizes: 96² camera, 64² ROI).

use super::*;
use crate::profile::Roi;

/// The shipped quick profile shrunk to test size, made of `material`.
fn profile(material: &str) -> Profile {
    let mut p = Profile::builtin("quick").expect("the shipped quick profile loads");
    p.rig.camera_px = [96, 96];
    p.rig.rotation_center_px = [47.5, 47.5];
    p.rig.roi = Roi {
        x: 16,
        y: 16,
        width: 64,
        height: 64,
    };
    p.rig.led_theta_deg = vec![4.5, 30.0, 60.0, 80.0];
    p.rig.rotary_deg = vec![0.0, 37.0, 90.0, 180.0];
    p.sim.material = material.to_string();
    p
}

/// Noise, drift and placement off: frames are exact functions of the part.
fn clean(material: &str) -> Profile {
    let mut p = profile(material);
    p.sim.noise = false;
    p.sim.led_drift = 0.0;
    p.sim.placement_shift_px = 0.0;
    p.sim.placement_rotation_deg = 0.0;
    p
}

fn rig(p: &Profile, seed: u64, defects: &[&str]) -> SimRig {
    let d = defects.iter().map(|s| s.parse().unwrap()).collect();
    SimRig::new(p, "T-1", seed, d).unwrap()
}

fn frame(r: &SimRig, led: usize, rot: usize) -> ImageF32 {
    r.load(r.frame_index(led, rot).unwrap()).unwrap()
}

/// Intensity-weighted centroid of |a − b| (first channel).
fn diff_centroid(a: &ImageF32, b: &ImageF32) -> ([f64; 2], f64) {
    let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
    for y in 0..a.height {
        for x in 0..a.width {
            let w = f64::from((a.pixel(x, y)[0] - b.pixel(x, y)[0]).abs());
            sx += w * f64::from(x);
            sy += w * f64::from(y);
            sw += w;
        }
    }
    ([sx / sw, sy / sw], sw)
}

#[test]
fn geometry_and_frames_follow_the_profile() {
    let p = profile("brushed-steel");
    let r = rig(&p, 1, &[]);
    let g = r.geometry();
    assert_eq!(g.camera_px, [96, 96]);
    assert_eq!(g.roi_px, [16, 16, 64, 64]);
    assert_eq!(g.channels, 1);
    assert_eq!(g.part_id, "T-1");
    assert_eq!(r.frames().len(), 16);
    // Rotary-major, like lighting::RigLayout.
    let f = &r.frames()[r.frame_index(2, 1).unwrap()];
    assert_eq!(
        f.light,
        FrameLight::Rig {
            theta_deg: 60.0,
            rotary_deg: 37.0
        }
    );
    assert_eq!((f.intensity, f.exposure_s), (None, Some(0.01)));
    assert_eq!(r.describe(), "sim");
    let e = r.load(16).unwrap_err().to_string();
    assert!(e.contains("frame 16 out of range"), "{e}");
}

#[test]
fn bad_profiles_are_errors_naming_the_key() {
    let mut p = profile("chrome");
    let e = SimRig::new(&p, "x", 0, vec![]).unwrap_err().to_string();
    assert!(e.contains("sim.material") && e.contains("`chrome`"), "{e}");
    p.sim.material = "turned-metal".into();
    p.acquisition.channels = 2;
    let e = SimRig::new(&p, "x", 0, vec![]).unwrap_err().to_string();
    assert!(e.contains("acquisition.channels"), "{e}");
    let p = profile("turned-metal");
    let mut d = DefectSpec::at(DefectKind::Dent, 1.0, 2.0);
    d.width_px = f64::NAN;
    let e = SimRig::new(&p, "x", 0, vec![d]).unwrap_err().to_string();
    assert!(e.contains("defect 1"), "{e}");
}

#[test]
fn frames_are_deterministic_whatever_the_order_and_threads() {
    let p = profile("woven-textile");
    let defects = ["scratch", "stain"];
    let a = rig(&p, 42, &defects);
    let in_order: Vec<ImageF32> = (0..a.frames().len()).map(|i| a.load(i).unwrap()).collect();
    let b = rig(&p, 42, &defects);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    let mut shuffled: Vec<(usize, ImageF32)> = pool.install(|| {
        (0..b.frames().len())
            .into_par_iter()
            .rev()
            .map(|i| (i, b.load(i).unwrap()))
            .collect()
    });
    shuffled.sort_by_key(|(i, _)| *i);
    for (i, img) in shuffled {
        assert!(img == in_order[i], "frame {i} differs between orders");
    }
    // Loading again (the map was dropped from the cache) gives the same.
    assert!(
        a.load(5).unwrap() == in_order[5],
        "frame 5 differs on reload"
    );
    assert_eq!(a.defects(), b.defects());
}

#[test]
fn seeds_vary_placement_and_noise_but_not_the_design() {
    let p = profile("embossed-leather");
    let a = rig(&p, 1, &[]);
    let b = rig(&p, 2, &[]);
    assert_ne!(a.placement(), b.placement());
    for r in [&a, &b] {
        let pl = r.placement();
        assert!(pl.dx_px.abs() <= 4.0 && pl.dy_px.abs() <= 4.0 && pl.rotation_deg.abs() <= 3.0);
    }
    assert_eq!(a.material_seed(), b.material_seed());
    // Same placement: noise and drift still differ.
    let fixed = Placement {
        dx_px: 1.0,
        dy_px: -0.5,
        rotation_deg: 1.0,
    };
    let a = a.with_placement(fixed);
    let b = b.with_placement(fixed);
    assert!(frame(&a, 1, 0) != frame(&b, 1, 0), "noise should differ");
    // Noise, drift and part variation off: the same part, exactly.
    let mut q = p.clone();
    q.sim.noise = false;
    q.sim.led_drift = 0.0;
    q.sim.part_variation = 0.0;
    let a = rig(&q, 1, &[]).with_placement(fixed);
    let b = rig(&q, 2, &[]).with_placement(fixed);
    assert!(
        frame(&a, 1, 2) == frame(&b, 1, 2),
        "noise-free frames differ"
    );
    assert!(a.render_ideal_plane((3, 1)) == b.render_ideal_plane((3, 1)));
    // Another material seed is another product.
    let c = rig(&q, 1, &[]).with_placement(fixed).with_material_seed(99);
    assert!(frame(&a, 1, 2) != frame(&c, 1, 2));
}

#[test]
fn readings_are_finite_and_within_full_scale_for_every_material() {
    for m in Material::NAMES {
        let mut p = profile(m);
        p.acquisition.channels = 3;
        let r = rig(&p, 3, &["scratch", "dent", "stain", "coating"]);
        let mut saturated = 0usize;
        for i in 0..r.frames().len() {
            let img = r.load(i).unwrap();
            assert_eq!(img.data.len(), 96 * 96 * 3);
            for (k, v) in img.data.iter().enumerate() {
                assert!(
                    v.is_finite() && (0.0..=1.0).contains(v),
                    "{m}, frame {i}, sample {k}: {v}"
                );
            }
            saturated += img.data.iter().filter(|v| **v >= 1.0).count();
            let ideal = r.render_ideal_plane(r.situation_of(i).unwrap());
            assert!(
                ideal
                    .data
                    .iter()
                    .all(|v| v.is_finite() && *v >= 0.0 && *v <= 1.0 / 0.01 + 1e-3),
                "{m}, ideal plane {i}"
            );
        }
        if m.contains("metal") || m.contains("steel") {
            assert!(
                saturated > 0,
                "{m}: metal highlights should saturate somewhere"
            );
        }
    }
}

#[test]
fn diffuse_reading_matches_albedo_times_irradiance() {
    // Coated plastic at θ = 60°: the clear coat's lobe is far off, so the
    // reading is albedo · cos θ · irradiance · r²/d² (d ≈ r).
    let p = clean("coated-plastic");
    let r = rig(&p, 0, &[]);
    let img = r.render_ideal_plane((2, 0));
    let xf = r.xf();
    let (mut got, mut want) = (0.0, 0.0);
    for v in 0..64u32 {
        for u in 0..64u32 {
            let a = xf.part_from_rot0([16.0 + f64::from(u), 16.0 + f64::from(v)]);
            let t = r.grid.sample(a[0], a[1]);
            want += f64::from(t[texel::ALBEDO]) * 0.5 * 60f64.to_radians().cos();
            got += f64::from(img.pixel(u, v)[0]) * 0.01;
        }
    }
    let ratio = got / want;
    assert!(
        (ratio - 1.0).abs() < 0.1,
        "mean reading / (albedo·E·cosθ) = {ratio}"
    );
}

#[test]
fn the_light_falls_off_with_the_inverse_square_of_distance() {
    let p = clean("coated-plastic");
    let r = rig(&p, 0, &[]);
    let led = r.leds[0];
    let c = r.geometry.rotation_center_px;
    let (l, e) = r.light_at(&led, c, 1.0);
    let r2 = (200.0f32).powi(2);
    assert!((e * r2 - 1.0).abs() < 1e-5, "E at the centre {e}");
    let th = 4.5f32.to_radians();
    assert!(
        (l.z - th.cos()).abs() < 1e-6 && (l.x - th.sin()).abs() < 1e-6,
        "{l}"
    );
    // 40 px = 4 mm to the right: closer to an LED on the +x arc.
    let (l2, e2) = r.light_at(&led, [c[0] + 40.0, c[1]], 1.0);
    assert!(e2 > e && l2.x < l.x, "E {e} -> {e2}, l {l} -> {l2}");
}

#[test]
fn camera_frames_agree_with_the_ideal_plane_where_no_resampling_is_needed() {
    // At R = 0 and R = 90° about a half-integer centre, every ABTF pixel's
    // part point is seen exactly at a camera pixel centre:
    // B_R(q) = I_R(c + M(R)(q − c)) (DESIGN.md).
    let p = clean("brushed-steel");
    let r = rig(
        &p,
        0,
        &[
            "scratch:x=30,y=20,length=30,width=1,angle=20,depth=0.5",
            "dent",
        ],
    );
    for (rot, deg) in [(0usize, 0.0f64), (2, 90.0)] {
        for led in [0usize, 3] {
            let img = frame(&r, led, rot);
            let ideal = r.render_ideal_plane((led, rot));
            let (s, c) = deg.to_radians().sin_cos();
            let mut worst = 0.0f32;
            for v in 0..64u32 {
                for u in 0..64u32 {
                    let q = [16.0 + f64::from(u) - 47.5, 16.0 + f64::from(v) - 47.5];
                    let x = (47.5 + c * q[0] + s * q[1]).round() as u32;
                    let y = (47.5 - s * q[0] + c * q[1]).round() as u32;
                    let cam = img.pixel(x, y)[0];
                    let id = ideal.pixel(u, v)[0] * 0.01;
                    worst = worst.max((cam - id).abs());
                }
            }
            assert!(
                worst < 2e-4,
                "R={deg}, LED {led}: max |camera − ideal| = {worst}"
            );
        }
    }
}

#[test]
fn features_turn_counter_clockwise_with_the_turntable() {
    let p = clean("coated-plastic");
    let place = Placement {
        dx_px: 1.5,
        dy_px: -2.0,
        rotation_deg: 2.0,
    };
    let part = [44.0, 18.0];
    let spec = format!("stain:x={},y={},radius=5,strength=0.5", part[0], part[1]);
    let with = rig(&p, 5, &[&spec]).with_placement(place);
    let without = rig(&p, 5, &[]).with_placement(place);
    // Where DESIGN.md puts the part point at rotary 0: roi + a turned by ψ
    // about c, then shifted.
    let (s, c) = 2f64.to_radians().sin_cos();
    let v = [16.0 + part[0] - 47.5, 16.0 + part[1] - 47.5];
    let p0 = [
        47.5 + c * v[0] + s * v[1] + 1.5,
        47.5 - s * v[0] + c * v[1] - 2.0,
    ];
    let (c0, _) = diff_centroid(&frame(&with, 1, 0), &frame(&without, 1, 0));
    // The outline is irregular, so its centroid is near, not at, the centre.
    assert!(
        (c0[0] - p0[0]).hypot(c0[1] - p0[1]) < 1.5,
        "rotary 0: centroid {c0:?}, stain centre {p0:?}"
    );
    for (rot, deg) in [(1usize, 37.0f64), (2, 90.0), (3, 180.0)] {
        let (s, c) = deg.to_radians().sin_cos();
        let d = [c0[0] - 47.5, c0[1] - 47.5];
        let want = [47.5 + c * d[0] + s * d[1], 47.5 - s * d[0] + c * d[1]];
        let (got, _) = diff_centroid(&frame(&with, 1, rot), &frame(&without, 1, rot));
        let err = (got[0] - want[0]).hypot(got[1] - want[1]);
        assert!(
            err < 0.5,
            "R={deg}: centroid {got:?}, expected {want:?} (error {err:.2} px)"
        );
        let api = with.camera_from_part(part, rot).unwrap();
        let d0 = [p0[0] - 47.5, p0[1] - 47.5];
        let exact = [47.5 + c * d0[0] + s * d0[1], 47.5 - s * d0[0] + c * d0[1]];
        assert!((api[0] - exact[0]).abs() < 1e-9 && (api[1] - exact[1]).abs() < 1e-9);
    }
}

#[test]
fn truth_mask_covers_the_defect_where_the_builder_puts_it() {
    let p = profile("turned-metal");
    let r = rig(&p, 9, &["stain:x=30,y=34,radius=10,strength=0.4"]);
    let m = r.truth_mask();
    assert_eq!(m.dimensions(), (64, 64));
    let at = r.abtf_from_part([30.0, 34.0]);
    let pl = r.placement();
    assert!(pl.dx_px != 0.0, "placement should be drawn");
    let (u, v) = (at[0].round() as u32, at[1].round() as u32);
    assert_eq!(
        m.get_pixel(u, v)[0],
        255,
        "centre pixel ({u}, {v}) not in the mask"
    );
    let area = m.pixels().filter(|p| p[0] == 255).count() as f64;
    let disc = std::f64::consts::PI * 100.0;
    assert!(
        (0.6 * disc..1.5 * disc).contains(&area),
        "stain area {area} vs disc {disc:.0}"
    );
    // A scratch's truth is its groove, about length × (width + 1).
    let r = rig(&p, 9, &["scratch:x=32,y=30,length=40,width=1.5,angle=30"]);
    let area = r.truth_mask().pixels().filter(|p| p[0] == 255).count() as f64;
    assert!((70.0..130.0).contains(&area), "scratch area {area}");
    // A defect-free part has an empty mask.
    let r = rig(&p, 9, &[]);
    assert!(r.truth_mask().pixels().all(|p| p[0] == 0));
}

#[test]
fn bare_defects_are_placed_inside_the_roi_from_the_seed() {
    let p = profile("coated-plastic");
    let a = rig(&p, 11, &["scratch", "dent"]);
    let b = rig(&p, 12, &["scratch", "dent"]);
    assert_ne!(a.defects()[0].center(), b.defects()[0].center());
    for d in a.defects() {
        let [x, y] = d.center().unwrap();
        assert!((0.0..64.0).contains(&x) && (0.0..64.0).contains(&y), "{d}");
        assert!(d.angle_deg.is_some());
    }
}

/// The reading change a defect causes, summed over the image.
fn defect_signal(p: &Profile, spec: &str, led: usize, rot: usize) -> (f64, f64) {
    let with = rig(p, 4, &[spec]);
    let without = rig(p, 4, &[]);
    let a = frame(&with, led, rot);
    let b = frame(&without, led, rot);
    // Mean reading over the truth region for scale.
    let (_, sum) = diff_centroid(&a, &b);
    let base: f64 = b.data.iter().map(|v| f64::from(*v)).sum::<f64>() / b.data.len() as f64;
    (sum, base)
}

#[test]
fn narrow_scratch_shows_in_grazing_light_across_it() {
    let p = clean("coated-plastic");
    // Along part v (angle 90°): at R = 0 the arc (α = 0) lights it from +u,
    // across; at R = 90° the light comes from φ = −90°, along it.
    let spec = "scratch:x=32,y=32,length=40,width=1,angle=90,depth=0.3";
    let (across, _) = defect_signal(&p, spec, 3, 0);
    let (along, _) = defect_signal(&p, spec, 3, 2);
    assert!(
        across > 3.0 * along,
        "grazing across {across:.3} vs along {along:.3}"
    );
    // Not aliased away: the light the groove adds is the same wherever it
    // falls inside a pixel (signed: a groove split over two pixels shows
    // its bright and dark wall apart, which |·| would count twice).
    let without = frame(&rig(&p, 4, &[]), 3, 0);
    let mut sums = Vec::new();
    for x in ["31.5", "31.75", "32", "32.25"] {
        let spec = format!("scratch:x={x},y=32,length=40,width=1,angle=90,depth=0.3");
        let with = frame(&rig(&p, 4, &[&spec]), 3, 0);
        let signed: f64 = with
            .data
            .iter()
            .zip(&without.data)
            .map(|(a, b)| f64::from(a - b))
            .sum();
        sums.push(signed);
    }
    let (lo, hi) = sums
        .iter()
        .fold((f64::MAX, 0.0f64), |(l, h), s| (l.min(*s), h.max(*s)));
    assert!(
        hi < 1.25 * lo,
        "sub-pixel position changes the scratch signal: {sums:?}"
    );
    // And it is a sizeable change: about 40 px of groove.
    assert!(
        across / 40.0 > 0.02,
        "scratch signal per px of length {}",
        across / 40.0
    );
}

#[test]
fn coating_fault_shows_in_specular_light_not_diffuse() {
    let p = clean("coated-plastic");
    let spec = "coating:x=32,y=32,radius=10,strength=1";
    // θ = 4.5°: the camera at the zenith sees the clear coat's highlight
    // (the specular situation); θ = 60°: diffuse only.
    let (spec_sum, spec_base) = defect_signal(&p, spec, 0, 0);
    let (diff_sum, diff_base) = defect_signal(&p, spec, 2, 0);
    let spec_rel = spec_sum / spec_base;
    let diff_rel = diff_sum / diff_base;
    assert!(
        spec_rel > 10.0 * diff_rel,
        "relative change: specular {spec_rel:.2} vs diffuse {diff_rel:.2}"
    );
}

#[test]
fn stain_shows_in_diffuse_light() {
    let p = clean("coated-plastic");
    let (sum, base) = defect_signal(&p, "stain:x=32,y=32,radius=8,strength=0.3", 2, 0);
    // About 200 px lose ~30 % of the reading.
    let rel = sum / base / 200.0;
    assert!(
        (0.1..0.5).contains(&rel),
        "stain relative change per px {rel:.3}"
    );
}

/// User + system CPU seconds of this process (Linux; 0 elsewhere), so the
/// timing below means something on a machine shared with other jobs.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name; utime and stime are the
    // 12th and 13th of those, in clock ticks (100 per second on Linux).
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// Timing of a full default scan's frames (480 × 384²); run with
/// `cargo test --release --lib rig::sim::tests::time_default -- --ignored --nocapture`.
#[test]
#[ignore = "timing, not a test; run in release"]
fn time_default_scan() {
    let p = Profile::builtin("default").expect("default profile");
    let t0 = std::time::Instant::now();
    let r = SimRig::new(&p, "bench", 1, vec!["scratch".parse().unwrap()]).unwrap();
    let t_new = t0.elapsed();
    let cpu0 = cpu_seconds();
    let t1 = std::time::Instant::now();
    let n = r.frames().len();
    let total: f64 = (0..n)
        .into_par_iter()
        .map(|i| {
            r.load(i)
                .unwrap()
                .data
                .iter()
                .map(|v| f64::from(*v))
                .sum::<f64>()
        })
        .sum();
    let t_load = t1.elapsed();
    let cpu_load = cpu_seconds() - cpu0;
    let t2 = std::time::Instant::now();
    let m = r.build_rotary_map(0);
    let t_map = t2.elapsed();
    let reps = 20;
    let t4 = std::time::Instant::now();
    let mut img = r.shade_frame(&m, 5, 5);
    for _ in 1..reps {
        img = r.shade_frame(&m, 5, 5);
    }
    let t_shade = t4.elapsed().as_secs_f64() / reps as f64;
    let t5 = std::time::Instant::now();
    for _ in 0..reps {
        let mut copy = img.clone();
        r.record(&mut copy, 5);
    }
    let t_record = t5.elapsed().as_secs_f64() / reps as f64;
    let px = img.pixel_count() as f64;
    println!(
        "one thread per frame: shading {:.2} ms ({:.1} ns/px), sensor {:.2} ms ({:.1} ns/px)",
        t_shade * 1e3,
        t_shade * 1e9 / px,
        t_record * 1e3,
        t_record * 1e9 / px
    );
    let t3 = std::time::Instant::now();
    let _ = r.render_ideal_plane((5, 3));
    let t_ideal = t3.elapsed();
    println!(
        "default: new {:.3} s, {n} frames {:.3} s wall, {cpu_load:.2} s CPU ({:.2} ms/frame, {} threads), one rotary map {:.1} ms ({} supersampled px), one ideal plane {:.1} ms, checksum {total:.1}",
        t_new.as_secs_f64(),
        t_load.as_secs_f64(),
        t_load.as_secs_f64() * 1e3 / n as f64,
        rayon::current_num_threads(),
        t_map.as_secs_f64() * 1e3,
        m.complex.len(),
        t_ideal.as_secs_f64() * 1e3,
    );
}

#[test]
fn dent_wall_facing_the_led_is_bright_at_every_turn() {
    // The LED arc is fixed to the rig (α = 0: light from camera +x); the
    // normals turn with the part. A bowl's wall on the −x side faces +x, so
    // in the camera the left wall is brighter and the right one darker at
    // every turntable angle.
    let p = clean("coated-plastic");
    let spec = "dent:x=32,y=32,radius=8,depth=1";
    let with = rig(&p, 2, &[spec]);
    let without = rig(&p, 2, &[]);
    for rot in 0..4 {
        let a = frame(&with, 2, rot);
        let b = frame(&without, 2, rot);
        let c = with.camera_from_part([32.0, 32.0], rot).unwrap();
        let at = |dx: f64| {
            let (x, y) = ((c[0] + dx).round() as u32, c[1].round() as u32);
            a.pixel(x, y)[0] - b.pixel(x, y)[0]
        };
        let (left, right) = (at(-4.0), at(4.0));
        assert!(
            left > 0.01 && right < -0.01,
            "rotary {rot}: change left of the dent {left}, right {right}"
        );
    }
}

#[test]
fn golden_parts_lie_evenly_across_the_placement_tolerance() {
    let r: Vec<f64> = (1..=4)
        .map(|k| rotation_across_tolerance(3.0, k, 4))
        .collect();
    // From the centre outwards: the first (the reference) nearest 0°.
    let want = [-1.0, 1.0, -3.0, 3.0];
    for (a, b) in r.iter().zip(want) {
        assert!((a - b).abs() < 1e-12, "{r:?}");
    }
    let five: Vec<f64> = (1..=5)
        .map(|k| rotation_across_tolerance(3.0, k, 5))
        .collect();
    assert_eq!(five, [0.0, -1.5, 1.5, -3.0, 3.0]);
    assert_eq!(rotation_across_tolerance(3.0, 1, 1), 0.0);
    assert_eq!(rotation_across_tolerance(3.0, 9, 3), 3.0);
    // A part laid so keeps the seed's shift.
    let p = profile("coated-plastic");
    let drawn = SimRig::new(&p, "A", 5, vec![]).unwrap().placement();
    let laid = SimRig::new(&p, "A", 5, vec![])
        .unwrap()
        .with_rotation(-3.0)
        .placement();
    assert_eq!(
        (laid.dx_px, laid.dy_px, laid.rotation_deg),
        (drawn.dx_px, drawn.dy_px, -3.0)
    );
}

/// Mean |a − b| / mean |a| over the first channel.
fn relative_difference(a: &ImageF32, b: &ImageF32) -> f64 {
    let d: f64 = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| f64::from((x - y).abs()))
        .sum();
    let m: f64 = a.data.iter().map(|x| f64::from(x.abs())).sum();
    d / m.max(1e-12)
}

/// Block means of `side` × `side` pixels (first channel).
fn blocks(a: &ImageF32, side: u32) -> ImageF32 {
    let (w, h) = (a.width / side, a.height / side);
    let mut out = ImageF32::new(w, h, 1);
    for by in 0..h {
        for bx in 0..w {
            let mut sum = 0.0f32;
            for y in 0..side {
                for x in 0..side {
                    sum += a.pixel(bx * side + x, by * side + y)[0];
                }
            }
            out.data[(by * w + bx) as usize] = sum / (side * side) as f32;
        }
    }
    out
}

/// Pearson correlation of two images (all channels).
fn correlation(a: &ImageF32, b: &ImageF32) -> f64 {
    let n = a.data.len() as f64;
    let ma = a.data.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let mb = b.data.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (&x, &y) in a.data.iter().zip(&b.data) {
        let (x, y) = (f64::from(x) - ma, f64::from(y) - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    sab / (saa * sbb).sqrt().max(1e-300)
}

/// Per-part micro-texture: a part seed gives the same part every time, two
/// part seeds give two parts of one design that differ (a little) in every
/// material, and `part_variation = 0` gives identical parts.
#[test]
fn parts_of_one_design_differ_by_their_micro_texture() {
    for m in Material::NAMES {
        let p = clean(m);
        assert_eq!(p.sim.part_variation, 1.0, "the shipped default is on");
        // Oblique and near-zenith situations.
        for situation in [(1, 1), (2, 0)] {
            let a = rig(&p, 1, &[]).render_ideal_plane(situation);
            let a_again = rig(&p, 1, &[]).render_ideal_plane(situation);
            assert!(a == a_again, "{m}: part 1 is not deterministic");
            let b = rig(&p, 2, &[]).render_ideal_plane(situation);
            let other = rig(&p, 1, &[])
                .with_material_seed(12345)
                .render_ideal_plane(situation);
            let d_part = relative_difference(&a, &b);
            let c_part = correlation(&a, &b);
            assert!(
                d_part > 1e-3,
                "{m} {situation:?}: two parts are (nearly) identical: {d_part}"
            );
            assert!(
                c_part > 0.5,
                "{m} {situation:?}: parts correlate {c_part:.3}"
            );
            // One design: what survives averaging over the micro-texture's
            // scale (8 × 8 px blocks) is more alike between two parts than
            // between two products. (Pixel by pixel it need not be: the
            // weave's geometry is every design's, and meandering threads
            // move its edges.)
            let (ba, bb, bo) = (blocks(&a, 8), blocks(&b, 8), blocks(&other, 8));
            let d_part = relative_difference(&ba, &bb);
            let d_design = relative_difference(&ba, &bo);
            assert!(
                d_part < d_design,
                "{m} {situation:?}: parts differ like designs in 8 px blocks: \
                 part diff {d_part:.4}, design diff {d_design:.4}"
            );
        }
        let mut q = p.clone();
        q.sim.part_variation = 0.0;
        let a = rig(&q, 1, &[]).render_ideal_plane((1, 1));
        let b = rig(&q, 2, &[]).render_ideal_plane((1, 1));
        assert!(a == b, "{m}: part_variation 0 should give identical parts");
    }
}

/// More variation, more difference; a camera frame is as deterministic with
/// it as without.
#[test]
fn part_variation_scales_the_difference() {
    let mut p = clean("coated-plastic");
    let diff = |p: &Profile| {
        relative_difference(
            &rig(p, 1, &[]).render_ideal_plane((1, 1)),
            &rig(p, 2, &[]).render_ideal_plane((1, 1)),
        )
    };
    p.sim.part_variation = 0.5;
    let half = diff(&p);
    p.sim.part_variation = 2.0;
    let double = diff(&p);
    assert!(double > 1.5 * half, "variation 0.5: {half}, 2: {double}");
    let noisy = profile("woven-textile");
    assert!(frame(&rig(&noisy, 5, &[]), 2, 1) == frame(&rig(&noisy, 5, &[]), 2, 1));
}
