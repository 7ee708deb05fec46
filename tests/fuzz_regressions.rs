//! Every input the fuzzers found a crash with, kept as a regression test,
//! plus the seed corpora: each file of `tests/fuzz-regressions/<target>/`
//! and `fuzz/seeds/<target>/` is fed to its target
//! (`abtf_inspect::bench::fuzz`), which must neither panic nor report a
//! broken property. `scripts/fuzz.sh` runs the fuzzers themselves;
//! `docs/stability.md` lists what they found.
//!
//! The seed corpora are made by this file too:
//! `cargo test --test fuzz_regressions write_seed_corpus -- --ignored`.

use abtf_inspect::abtf::{AbtfHeader, Metadata, SampleType, write_abtf};
use abtf_inspect::bench::fuzz::{Parsed, TARGETS, remove_scratch};
use abtf_inspect::lighting::{Situation, SituationTable};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The files of `dir/<target>/`, sorted (none when the folder is missing).
fn inputs(dir: &Path, target: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir.join(target))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

fn run_folder(dir: &Path) -> usize {
    let mut n = 0;
    for (name, f) in TARGETS {
        for path in inputs(dir, name) {
            let data = std::fs::read(&path).expect("read input");
            let r = std::panic::catch_unwind(|| f(&data));
            match r {
                Ok(Parsed::Bug(why)) => panic!("{}: {why}", path.display()),
                Ok(Parsed::Accepted) => eprintln!("{}: accepted", path.display()),
                Ok(Parsed::Refused(why)) => eprintln!("{}: refused: {why}", path.display()),
                Err(_) => panic!("{}: the {name} target panicked", path.display()),
            }
            n += 1;
        }
    }
    n
}

/// Both corpora in one test: the targets share a scratch folder per
/// process, removed at the end.
#[test]
fn fuzz_regressions_and_seed_corpora_run_clean() {
    let found = run_folder(&root().join("tests").join("fuzz-regressions"));
    let seeds = run_folder(&root().join("fuzz").join("seeds"));
    remove_scratch();
    eprintln!("{found} regression inputs, {seeds} seeds");
    assert!(
        seeds > 0,
        "no seed corpus under fuzz/seeds (write it with write_seed_corpus)"
    );
}

fn header(w: u32, h: u32, ch: u32, st: SampleType, table: SituationTable) -> AbtfHeader {
    AbtfHeader {
        width: w,
        height: h,
        channels: ch,
        sample_type: st,
        value_scale: match st {
            SampleType::U8 => 1.0 / 255.0,
            SampleType::U16 => 1.0 / 65535.0,
            _ => 1.0,
        },
        mm_per_px: 0.1,
        situations: table,
        metadata: Metadata {
            part_id: "seed".into(),
            profile: "quick".into(),
            ..Metadata::default()
        },
    }
}

fn abtf_bytes(dir: &Path, name: &str, h: AbtfHeader) -> Vec<u8> {
    let spp = (h.width * h.height * h.channels) as usize;
    let planes: Vec<Vec<f32>> = (0..h.situations.len())
        .map(|k| {
            (0..spp)
                .map(|i| ((i * 13 + k * 7) % 17) as f32 / 17.0)
                .collect()
        })
        .collect();
    let p = dir.join(name);
    write_abtf(&p, h, &planes).expect("seed abtf");
    std::fs::read(&p).expect("read seed")
}

/// Write the seed corpora into `fuzz/seeds/<target>/`.
#[test]
#[ignore = "writes fuzz/seeds; run by hand when the formats change"]
fn write_seed_corpus() {
    let seeds = root().join("fuzz").join("seeds");
    let tmp = tempfile::tempdir().unwrap();
    let put = |target: &str, name: &str, bytes: &[u8]| {
        let d = seeds.join(target);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(name), bytes).unwrap();
    };
    // ABTF files of every sample type, grid and scattered.
    let grid = SituationTable::from_grid(&[20.0, 50.0], &[0.0, 90.0, 180.0]);
    let dome = SituationTable::new(
        [(10.0, 30.0), (40.0, 200.0), (70.0, 95.0)]
            .iter()
            .map(|&(t, p)| Situation::from_angles(t, p))
            .collect(),
    );
    let files = [
        (
            "f16-grid.abtf",
            header(4, 4, 1, SampleType::F16, grid.clone()),
        ),
        (
            "u8-grid.abtf",
            header(3, 2, 1, SampleType::U8, grid.clone()),
        ),
        (
            "u16-rgb.abtf",
            header(2, 2, 3, SampleType::U16, grid.clone()),
        ),
        ("f32-dome.abtf", header(1, 1, 4, SampleType::F32, dome)),
    ];
    for (name, h) in files {
        let b = abtf_bytes(tmp.path(), name, h);
        put("abtf_reader", name, &b);
        put(
            "abtf_reader",
            &format!("truncated-{name}"),
            &b[..b.len() / 2],
        );
    }
    // Golden reader: golden.json replaced, members patched (with and
    // without fixed checksums), replaced, spread removed.
    put("golden_reader", "json-empty-object", b"\x00{}");
    put(
        "golden_reader",
        "json-minimal",
        b"\x00{\"format\":\"abtf-golden\",\"version\":1,\"profile\":\"quick\",\"created_utc\":\"\",\"updated_utc\":\"\",\"part_count\":1,\"resample\":\"bilinear\",\"noise_model\":{\"exposure_s\":0.01,\"full_well_e\":15000,\"read_noise_e\":5,\"bit_depth\":12,\"relative_floor\":0.02},\"parts\":[{\"path\":\"p\",\"part_id\":\"p\",\"added_utc\":\"\",\"golden_from_sample\":{\"dx_px\":0,\"dy_px\":0,\"rotation_deg\":0},\"residual\":0,\"ncc\":1,\"valid_fraction\":1}]}",
    );
    for sel in 1u8..=6 {
        put(
            "golden_reader",
            &format!("patch-{sel}"),
            &[sel, 20, 0, 1, 40, 0, 0x80],
        );
        put(
            "golden_reader",
            &format!("patch-fixed-{sel}"),
            &[sel | 8, 120, 0, 0x10, 200, 0, 3],
        );
        put(
            "golden_reader",
            &format!("replace-{sel}"),
            &[sel | 16, b'A', b'B'],
        );
    }
    put("golden_reader", "no-spread", &[7]);
    // capture.csv.
    let csvs: [(&str, &str); 8] = [
        (
            "rig",
            "file,theta_deg,rotary_deg\na.png,10,0\nb.png,40,0\nc.png,10,90\nimg 1.png,40,90\n",
        ),
        (
            "dome",
            "file,light_x,light_y,light_z\na.png,0,0,1\nb.png,0.5,0,0.8\nc.png,-0.3,0.4,0.9\n",
        ),
        (
            "intensity",
            "file,theta_deg,rotary_deg,intensity,exposure_s\na.png,10,0,1.1,0.01\nb.png,40,0,0.9,0.02\n",
        ),
        (
            "rgb-intensity",
            "file,theta_deg,rotary_deg,intensity_r,intensity_g,intensity_b\nrgb.png,10,0,1,1.1,0.9\nb.png,20,0,1,1,1\n",
        ),
        (
            "quoted",
            "file,theta_deg,rotary_deg\n\"img 1.png\",10,0\n\"sub/d.png\",20,45\n",
        ),
        (
            "escape",
            "file,theta_deg,rotary_deg\n../a.png,10,0\n/etc/passwd,20,0\n",
        ),
        (
            "duplicates",
            "file,theta_deg,rotary_deg\na.png,10,0\na.png,10,360\nb.png,10,0\n",
        ),
        (
            "bad-images",
            "file,theta_deg,rotary_deg\nodd.png,10,0\nbig.png,20,0\nmissing.png,30,0\n",
        ),
    ];
    for (name, text) in csvs {
        put("capture_csv", name, text.as_bytes());
    }
    // .lp files.
    for (name, text) in [
        (
            "three",
            "3\na.png 0 0 1\nb.png 0.5 0 0.8\nimg 1.png -0.3 0.2 0.9\n",
        ),
        ("count-mismatch", "4\na.png 0 0 1\n"),
        ("below", "1\na.png 0 0 -1\n"),
    ] {
        put("lp_file", name, text.as_bytes());
    }
    // capture.toml.
    for (name, text) in [
        (
            "full",
            "rotation_center_px = [3.5, 3.5]\narc_azimuth_deg = 0.0\nroi_px = [1, 1, 6, 6]\nmm_per_px = 0.1\npart_id = \"A-1\"\ntransfer = \"linear\"\n",
        ),
        ("srgb", "transfer = \"srgb\"\n"),
        ("roi-outside", "roi_px = [4, 4, 8, 8]\n"),
        ("unknown-key", "rotation_centre_px = [1, 1]\n"),
    ] {
        put("capture_toml", name, text.as_bytes());
    }
    // Profiles: the shipped ones.
    for p in ["default", "quick", "line-512"] {
        let text = std::fs::read(root().join("profiles").join(format!("{p}.toml"))).unwrap();
        put("profile_toml", p, &text);
    }
    put("profile_toml", "empty", b"");
}
