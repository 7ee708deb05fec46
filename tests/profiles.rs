//! Every profile shipped in `profiles/` loads, names itself after its file,
//! round-trips through `to_toml_string`, and matches the embedded builtin;
//! bad profiles fail with one line naming the file and the key.

use abtf_inspect::profile::{BUILTIN_NAMES, Profile, ProfileError};
use std::path::Path;

fn profiles_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles")
}

#[test]
fn every_shipped_profile_loads_and_round_trips() {
    let mut seen = Vec::new();
    let entries = std::fs::read_dir(profiles_dir()).expect("profiles/ exists");
    for entry in entries {
        let path = entry.expect("readable entry").path();
        if path.extension().and_then(|e| e.to_str()) != Some("toml") {
            continue;
        }
        let p = Profile::load(&path).unwrap_or_else(|e| panic!("{e}"));
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .expect("utf-8 name");
        assert_eq!(
            p.name,
            stem,
            "{}: profile.name differs from the file name",
            path.display()
        );
        let text = p.to_toml_string();
        let q = Profile::from_toml_str(&text, &path).unwrap_or_else(|e| panic!("{e}\n{text}"));
        assert_eq!(
            q,
            Profile {
                source: None,
                ..p.clone()
            },
            "{}: round trip",
            path.display()
        );
        if let Some(b) = Profile::builtin(stem) {
            assert_eq!(
                b,
                Profile { source: None, ..p },
                "{}: builtin is stale",
                path.display()
            );
        }
        seen.push(stem.to_string());
    }
    for name in BUILTIN_NAMES {
        assert!(
            seen.iter().any(|s| s == name),
            "profiles/{name}.toml missing"
        );
    }
}

#[test]
fn errors_are_one_line_naming_file_and_key() {
    let base = std::fs::read_to_string(profiles_dir().join("default.toml")).expect("default.toml");
    let cases = [
        ("channels = 1 ", "channels = 2 ", "acquisition.channels"),
        (
            "roi_px = [64, 64, 256, 256]",
            "roi_px = [0, 0, 384, 384]",
            "rig.roi_px",
        ),
        (
            "material = \"brushed-steel\"",
            "material = \"oak\"",
            "sim.material",
        ),
        ("count = 20 }", "count = 21 }", "rig.led_theta_deg[20]"),
    ];
    for (from, to, key) in cases {
        assert!(
            base.contains(from),
            "default.toml no longer contains {from:?}"
        );
        let text = base.replacen(from, to, 1);
        let err = Profile::from_toml_str(&text, Path::new("bad.toml")).expect_err(key);
        let msg = err.to_string();
        assert!(matches!(err, ProfileError::Invalid { .. }), "{msg}");
        assert!(
            msg.starts_with("bad.toml: ") && msg.contains(&format!("`{key}`")),
            "{msg}"
        );
        assert!(!msg.contains('\n'), "not one line: {msg}");
        println!("{msg}");
    }
    let text = base.replacen("mm_per_px = 0.05", "mm_per_px = 0.05\nmm_per_pix = 1", 1);
    let msg = Profile::from_toml_str(&text, Path::new("bad.toml"))
        .expect_err("unknown")
        .to_string();
    assert!(
        msg.contains("mm_per_pix") && msg.contains("line ") && !msg.contains('\n'),
        "{msg}"
    );
    println!("{msg}");
}
