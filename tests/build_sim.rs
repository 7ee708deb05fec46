//! The builder against the virtual rig's ideal planes: the camera sees the
//! part turned by the turntable, the builder back-rotates it, and the result
//! must match the part rendered directly in the ABTF frame (no resampling)
//! within the resampling error stated here.

use abtf_inspect::abtf::{AbtfReader, SampleType};
use abtf_inspect::build::{BuildOptions, build_abtf};
use abtf_inspect::profile::{Profile, Resample};
use abtf_inspect::rig::sim::SimRig;

/// Quick profile without noise or drift, so only resampling separates the
/// two paths.
fn clean(material: &str) -> Profile {
    let mut p = Profile::builtin("quick").expect("quick profile");
    p.sim.material = material.to_string();
    p.sim.noise = false;
    p.sim.led_drift = 0.0;
    p.sim.placement_shift_px = 0.0;
    p.sim.placement_rotation_deg = 0.0;
    p
}

/// (mean |error|, 99th percentile |error|) relative to the plane's mean
/// value, over the interior (2 px margin), over all planes.
fn errors(profile: &Profile, resample: Resample) -> (f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.abtf");
    let sim = SimRig::new(profile, "IDEAL", 5, vec![]).unwrap();
    let opts = BuildOptions {
        sample_type: SampleType::F32,
        resample,
        ..BuildOptions::default()
    };
    build_abtf(&sim, &opts, &out).unwrap();
    let r = AbtfReader::open(&out).unwrap();
    let (w, h) = (r.header().width as usize, r.header().height as usize);
    let (nl, nr) = (profile.led_count(), profile.rotary_count());
    let table = r.header().situations.situations().to_vec();
    let mut all = Vec::new();
    for led in 0..nl {
        for rot in 0..nr {
            let ideal = sim.render_ideal_plane((led, rot));
            // The plane of this (LED, rotary): same θ and φ = wrap(α − R).
            let theta = profile.rig.led_theta_deg[led];
            let phi = abtf_inspect::lighting::rig_phi_deg(
                profile.rig.arc_azimuth_deg,
                profile.rig.rotary_deg[rot],
            );
            let k = table
                .iter()
                .position(|s| (s.theta_deg - theta).abs() < 1e-9 && (s.phi_deg - phi).abs() < 1e-9)
                .unwrap_or_else(|| panic!("no plane for θ={theta}, φ={phi}"));
            let plane = r.plane_f32(k).unwrap();
            let mean =
                ideal.data.iter().map(|&v| f64::from(v)).sum::<f64>() / ideal.data.len() as f64;
            for y in 2..h - 2 {
                for x in 2..w - 2 {
                    let i = y * w + x;
                    all.push(
                        (f64::from(plane[i]) - f64::from(ideal.data[i])).abs() / mean.max(1e-9),
                    );
                }
            }
        }
    }
    all.sort_by(f64::total_cmp);
    let mean = all.iter().sum::<f64>() / all.len() as f64;
    (mean, all[all.len() * 99 / 100])
}

#[test]
fn build_matches_the_ideal_planes_within_the_resampling_error() {
    // Bounds measured here (quick profile, 128² ROI, 8 turntable angles, of
    // which 4 are quarter turns that need no resampling): see the numbers
    // printed with --nocapture; each bound is about 1.5× the measured value.
    for (material, resample, mean_bound, p99_bound) in [
        // measured: mean 0.0043, p99 0.051
        ("coated-plastic", Resample::Bilinear, 0.0065, 0.075),
        // measured: mean 0.0026, p99 0.031
        ("coated-plastic", Resample::Bicubic, 0.004, 0.047),
        // measured: mean 0.0026, p99 0.035
        ("brushed-steel", Resample::Bilinear, 0.004, 0.053),
        // measured: mean 0.0014, p99 0.020
        ("brushed-steel", Resample::Bicubic, 0.0022, 0.03),
    ] {
        let (mean, p99) = errors(&clean(material), resample);
        println!(
            "{material} {resample:?}: mean |err| {mean:.5}, p99 {p99:.5} (relative to the plane mean)"
        );
        assert!(
            mean <= mean_bound,
            "{material} {resample:?}: mean relative error {mean} > {mean_bound}"
        );
        assert!(
            p99 <= p99_bound,
            "{material} {resample:?}: 99th percentile {p99} > {p99_bound}"
        );
    }
}
