//! Helpers shared by the integration tests (each test crate uses some).
#![allow(dead_code)]

use abtf_inspect::build::{BuildOptions, build_abtf};
use abtf_inspect::golden::{GoldenOptions, build_golden};
use abtf_inspect::inspect::CompareOptions;
use abtf_inspect::profile::Profile;
use abtf_inspect::rig::sim::{DefectSpec, SimRig};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Scan part `id` on the virtual rig with `defects` (`--defect` specs) into
/// `dir/<file>.abtf`, with the profile's sample type and resampling.
pub fn scan_virtual(
    dir: &Path,
    profile: &Profile,
    id: &str,
    file: &str,
    seed: u64,
    defects: &[&str],
) -> PathBuf {
    let specs: Vec<DefectSpec> = defects
        .iter()
        .map(|d| d.parse().unwrap_or_else(|e| panic!("{d}: {e}")))
        .collect();
    let rig = SimRig::new(profile, id, seed, specs).expect("sim rig");
    let out = dir.join(format!("{file}.abtf"));
    let bo = BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        ..BuildOptions::default()
    };
    build_abtf(&rig, &bo, &out).expect("build");
    out
}

/// The shipped quick profile with identical parts (`sim.part_variation` 0),
/// for tests of what the tool does with a part, not of how good parts
/// differ (that is `eval`'s measurement): good parts then pass.
pub fn quick_identical_parts() -> Profile {
    let mut p = Profile::builtin("quick").expect("quick profile");
    p.sim.part_variation = 0.0;
    p
}

/// [`quick_identical_parts`] written to `dir/quick-identical.toml`, for
/// `--profile` (its name stays `quick`).
pub fn quick_identical_parts_file(dir: &Path) -> PathBuf {
    let path = dir.join("quick-identical.toml");
    std::fs::write(&path, quick_identical_parts().to_toml_string()).expect("write profile");
    path
}

/// A golden model at `dir/golden` of `n` good parts `good-<k>` (seeds
/// `seed0 + k`), registered as the profile's compare registers.
pub fn golden_of_good_parts(dir: &Path, profile: &Profile, n: u64, seed0: u64) -> PathBuf {
    let parts: Vec<PathBuf> = (0..n)
        .map(|k| {
            let id = format!("good-{k}");
            scan_virtual(dir, profile, &id, &id, seed0 + k, &[])
        })
        .collect();
    let golden = dir.join("golden");
    let mut go = GoldenOptions::from_profile(profile);
    go.register = CompareOptions::from_profile(profile).register;
    build_golden(&parts, &golden, &go).expect("golden");
    golden
}

/// Runs the contract checker on a `compare` results folder and asserts it
/// conforms, with the exit status `exit_code`. Uses the shared checker beside
/// the checkout when present, else the copy kept in `tests/tools/` (same
/// file) so a lone clone tests too.
pub fn check_results(dir: &Path, exit_code: i32) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shared = root.join("../shared/tools/check-results");
    let tool = if shared.is_file() {
        shared
    } else {
        root.join("tests/tools/check-results")
    };
    let out = Command::new("python3")
        .arg(&tool)
        .arg(dir)
        .arg("--exit-code")
        .arg(exit_code.to_string())
        .output()
        .expect("python3 runs check-results");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "check-results {}: {text}{}",
        dir.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("conforms"), "{text}");
}
