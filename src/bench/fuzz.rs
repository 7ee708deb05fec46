//! Byte-slice entry points of the fuzz targets (`fuzz/`) and of the
//! regression tests of what they found (`tests/fuzz_regressions.rs`).
//!
//! Why wrappers: the parsers take paths (a capture folder, a golden model
//! folder) or validate in layers (an ABTF header behind its checksum), and
//! a fuzzer produces bytes. Each entry point puts the bytes where the real
//! entry point reads them (a scratch folder under `/dev/shm` when there is
//! one: thousands of executions a second must not hit a disk) and calls it,
//! then exercises what a successful parse gives (every plane read, the
//! frames loaded, an ABTF built, the profile written out and read back).
//! None of them may panic, whatever the bytes: a panic is a bug, and the
//! fuzzer reports it as a crash; so is [`Parsed::Bug`], a property that
//! failed (a profile that does not read back from its own TOML).
//!
//! Checksums would stop nearly every mutation at the first check, so the
//! ABTF targets also run each input a second time with its header and plane
//! checksums recomputed ([`fix_checksums`]): the mutation then reaches the
//! field validation behind them.

use crate::abtf::{AbtfReader, FIXED_HEADER_LEN, Layout, SampleType, offsets};
use crate::build::{BuildOptions, build_abtf};
use crate::golden::GoldenModel;
use crate::profile::Profile;
use crate::rig::FrameSource;
use crate::rig::folder::FolderRig;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Where the scratch folders live: `/dev/shm` when writable, else the
/// system temporary folder; one per process.
fn scratch_root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let base = Path::new("/dev/shm");
        let base = if base.is_dir()
            && std::fs::metadata(base).is_ok_and(|m| !m.permissions().readonly())
        {
            base.to_path_buf()
        } else {
            std::env::temp_dir()
        };
        let dir = base.join(format!("abtf-fuzz-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&dir);
        dir
    })
}

/// Remove this process's scratch folder (the regression tests call it; a
/// fuzzer process leaves it for `scripts/fuzz.sh` to remove).
pub fn remove_scratch() {
    let _ = std::fs::remove_dir_all(scratch_root());
}

/// A folder of `name` under the scratch root, created once, holding the
/// images the capture tables may name.
fn capture_folder(name: &str) -> PathBuf {
    let dir = scratch_root().join(name);
    if !dir.join("a.png").exists() {
        let _ = std::fs::create_dir_all(dir.join("sub"));
        for (file, shade, rgb) in [
            ("a.png", 40u8, false),
            ("b.png", 90, false),
            ("c.png", 160, false),
            ("img 1.png", 200, false),
            ("sub/d.png", 120, false),
            ("rgb.png", 80, true),
        ] {
            let p = dir.join(file);
            let _ = if rgb {
                image::RgbImage::from_fn(8, 8, |x, y| {
                    image::Rgb([shade, (x * 20) as u8, (y * 20) as u8])
                })
                .save(&p)
            } else {
                image::GrayImage::from_fn(8, 8, |x, y| {
                    image::Luma([shade.wrapping_add((x * 7 + y * 3) as u8)])
                })
                .save(&p)
            };
        }
        let _ = std::fs::write(dir.join("odd.png"), b"not a png");
        let _ = std::fs::write(dir.join("big.png"), []);
    }
    dir
}

/// What a parse gave, for the regression tests.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Parsed {
    /// Accepted (and everything downstream ran).
    Accepted,
    /// Refused with this error message.
    Refused(String),
    /// Accepted, but a property that must hold did not (the fuzz targets
    /// turn this into a crash).
    Bug(String),
}

fn outcome<T, E: std::fmt::Display>(r: Result<T, E>) -> Parsed {
    match r {
        Ok(_) => Parsed::Accepted,
        Err(e) => Parsed::Refused(e.to_string()),
    }
}

/// Recompute the plane checksums in the situation table and the header
/// checksum of an ABTF image, from the header's own fields (where they
/// describe a layout that fits in `bytes`); anything else is left alone.
pub fn fix_checksums(bytes: &mut [u8]) {
    if bytes.len() < FIXED_HEADER_LEN as usize {
        return;
    }
    let u32_at = |b: &[u8], o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    let width = u32_at(bytes, offsets::WIDTH);
    let height = u32_at(bytes, offsets::HEIGHT);
    let channels = u32_at(bytes, offsets::CHANNELS);
    let count = u32_at(bytes, offsets::SITUATION_COUNT);
    let meta = u32_at(bytes, offsets::METADATA_LEN);
    if let Some(st) = SampleType::from_code(bytes[offsets::SAMPLE_TYPE])
        && let Ok(l) = Layout::compute(
            width,
            height,
            channels,
            st,
            u64::from(count),
            u64::from(meta),
        )
        && l.total_len <= bytes.len() as u64
        && l.header_crc_offset + 4 <= bytes.len() as u64
    {
        for i in 0..l.situations {
            let (Some(p), Some(e)) = (l.plane_offset(i), l.entry_offset(i)) else {
                break;
            };
            let (p, e) = (p as usize, e as usize + offsets::entry::PLANE_CRC);
            let crc = crc32fast::hash(&bytes[p..p + l.plane_bytes as usize]);
            bytes[e..e + 4].copy_from_slice(&crc.to_le_bytes());
        }
    }
    let header_len = u32_at(bytes, offsets::HEADER_LEN) as usize;
    if header_len >= 4 && header_len <= bytes.len() {
        let crc = crc32fast::hash(&bytes[..header_len - 4]);
        bytes[header_len - 4..header_len].copy_from_slice(&crc.to_le_bytes());
    }
}

/// Everything a caller does with an opened ABTF.
fn exercise(r: &AbtfReader) {
    let _ = crate::abtf::describe(r, true);
    let mut buf = vec![0f32; r.samples_per_plane()];
    for i in 0..r.plane_count().min(64) {
        let _ = r.read_plane_f32(i, &mut buf);
        let _ = r.plane_f32_view(i);
        let _ = r.plane_f16_view(i);
        if let Ok(v) = crate::inspect::planes::PlaneView::open(r, i) {
            v.decode_into(&mut buf);
        }
    }
    let _ = r.plane_f32(r.plane_count());
    if r.plane_count() <= 64 && r.samples_per_plane() <= 1 << 16 {
        let _ = crate::inspect::planes::registration_image_checked(r);
        let _ = crate::golden::registration_image(r);
    }
}

/// The ABTF reader on `data` as a file, then with its checksums fixed.
pub fn abtf_reader(data: &[u8]) -> Parsed {
    let first = match AbtfReader::from_bytes("fuzz.abtf", data) {
        Ok(r) => {
            exercise(&r);
            Parsed::Accepted
        }
        Err(e) => Parsed::Refused(e.to_string()),
    };
    if data.len() > 1 << 24 {
        return first;
    }
    let mut fixed = data.to_vec();
    fix_checksums(&mut fixed);
    if fixed != data
        && let Ok(r) = AbtfReader::from_bytes("fuzz-fixed.abtf", &fixed)
    {
        exercise(&r);
        return Parsed::Accepted;
    }
    first
}

/// A valid golden model (one 8×8 part, 4 situations) in the scratch root.
fn golden_template() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = scratch_root().join("golden-template");
        let model = root.join("model");
        if !model.join(crate::golden::INFO_FILE).exists() {
            let _ = std::fs::create_dir_all(&root);
            let table = crate::lighting::SituationTable::from_grid(&[20.0, 50.0], &[0.0, 180.0]);
            let header = crate::abtf::AbtfHeader {
                width: 8,
                height: 8,
                channels: 1,
                sample_type: SampleType::F32,
                value_scale: 1.0,
                mm_per_px: 0.1,
                situations: table,
                metadata: crate::abtf::Metadata {
                    part_id: "fuzz".into(),
                    profile: "quick".into(),
                    ..Default::default()
                },
            };
            let planes: Vec<Vec<f32>> = (0..4)
                .map(|k| {
                    (0..64)
                        .map(|i| 10.0 + (i * 7 % 13) as f32 + k as f32)
                        .collect()
                })
                .collect();
            let part = root.join("part.abtf");
            let _ = crate::abtf::write_abtf(&part, header, &planes);
            let quick = Profile::builtin("quick");
            if let Some(p) = quick {
                let _ = crate::golden::build_golden(
                    &[part],
                    &model,
                    &crate::golden::GoldenOptions::from_profile(&p),
                );
            }
        }
        model
    })
}

/// The files of a golden model folder, in the order of the selector byte
/// of [`golden_reader`].
pub const GOLDEN_FILES: [&str; 7] = [
    crate::golden::INFO_FILE,
    crate::golden::MEAN_FILE,
    crate::golden::MEAN_LO_FILE,
    crate::golden::M2_FILE,
    crate::golden::SPREAD_FILE,
    crate::golden::COUNT_FILE,
    crate::golden::REFERENCE_FILE,
];

/// The golden model reader on a valid model with one file changed.
///
/// `data[0]`: bits 0-2 pick the file of [`GOLDEN_FILES`] (7: remove
/// spread.abtf), bit 3 recomputes the ABTF checksums after patching, bit 4
/// replaces the file by `data[1..]` instead of patching it. Otherwise
/// `data[1..]` is a patch: 3-byte records (offset u16 little-endian,
/// modulo the file length; a byte XORed in). `golden.json` is always
/// replaced by `data[1..]`.
pub fn golden_reader(data: &[u8]) -> Parsed {
    let Some((&sel, rest)) = data.split_first() else {
        return Parsed::Refused("empty input".into());
    };
    let template = golden_template();
    let dir = scratch_root().join("golden-case");
    let _ = std::fs::remove_dir_all(&dir);
    if std::fs::create_dir_all(&dir).is_err() {
        return Parsed::Refused("no scratch folder".into());
    }
    for f in GOLDEN_FILES {
        let _ = std::fs::copy(template.join(f), dir.join(f));
    }
    let which = usize::from(sel & 7);
    if which == 7 {
        let _ = std::fs::remove_file(dir.join(crate::golden::SPREAD_FILE));
    } else {
        let path = dir.join(GOLDEN_FILES[which]);
        let bytes = if which == 0 || sel & 16 != 0 {
            rest.to_vec()
        } else {
            let mut b = std::fs::read(&path).unwrap_or_default();
            if !b.is_empty() {
                for rec in rest.chunks_exact(3) {
                    let off = usize::from(u16::from_le_bytes([rec[0], rec[1]])) % b.len();
                    b[off] ^= rec[2];
                }
            }
            if sel & 8 != 0 {
                fix_checksums(&mut b);
            }
            b
        };
        let _ = std::fs::write(&path, bytes);
    }
    let r = GoldenModel::open(&dir).map(|m| {
        let spp = m.samples_per_plane();
        let (mut a, mut b) = (vec![0f32; spp], vec![0f32; spp]);
        for i in 0..m.situation_count().min(16) {
            let _ = m.mean_and_spread_plane(i, &mut a, &mut b);
            let _ = m.stored_spread_plane(i, &mut b);
            let _ = m.variance_plane(i, &mut b);
        }
        let _ = crate::inspect::select::sensitivity(&m, &[0, 1, 2, 3]);
    });
    outcome(r)
}

/// Open the capture folder `dir` and, if it opens, load every frame and
/// build its ABTF (in the folder).
fn open_and_build(dir: &Path) -> Parsed {
    let rig = match FolderRig::open(dir, None) {
        Ok(r) => r,
        Err(e) => return Parsed::Refused(e.to_string()),
    };
    for i in 0..rig.frames().len().min(8) {
        let _ = rig.load(i);
    }
    let out = dir.join("out.abtf");
    let r = build_abtf(
        &rig,
        &BuildOptions {
            sample_type: SampleType::F16,
            ..BuildOptions::default()
        },
        &out,
    );
    let _ = std::fs::remove_file(&out);
    outcome(r)
}

/// `capture.csv` = `data` in a folder of small images.
pub fn capture_csv(data: &[u8]) -> Parsed {
    let dir = capture_folder("csv");
    if std::fs::write(dir.join(crate::rig::folder::CAPTURE_CSV), data).is_err() {
        return Parsed::Refused("cannot write capture.csv".into());
    }
    open_and_build(&dir)
}

/// An RTI `.lp` file = `data` in a folder of small images without
/// capture.csv.
pub fn lp_file(data: &[u8]) -> Parsed {
    let dir = capture_folder("lp");
    if std::fs::write(dir.join("lights.lp"), data).is_err() {
        return Parsed::Refused("cannot write lights.lp".into());
    }
    open_and_build(&dir)
}

/// `capture.toml` = `data` beside a valid rig-form capture.csv.
pub fn capture_toml(data: &[u8]) -> Parsed {
    let dir = capture_folder("toml");
    let csv = "file,theta_deg,rotary_deg\na.png,10,0\nb.png,40,0\nc.png,10,90\nimg 1.png,40,90\n";
    if std::fs::write(dir.join(crate::rig::folder::CAPTURE_CSV), csv).is_err()
        || std::fs::write(dir.join(crate::rig::folder::CAPTURE_TOML), data).is_err()
    {
        return Parsed::Refused("cannot write the capture folder".into());
    }
    open_and_build(&dir)
}

/// A profile = `data` (UTF-8, lossily), parsed; an accepted profile must
/// write out and read back to an equal profile, and give its situation
/// table and capture geometry.
pub fn profile_toml(data: &[u8]) -> Parsed {
    let text = String::from_utf8_lossy(data);
    let path = Path::new("fuzz.toml");
    match Profile::from_toml_str(&text, path) {
        Ok(p) => {
            let _ = p.situation_table();
            let _ = p.capture_geometry("fuzz");
            let again = p.to_toml_string();
            match Profile::from_toml_str(&again, path) {
                Ok(mut q) => {
                    // A profile read back from its own TOML is the same
                    // profile (Profile::to_toml_string's contract).
                    q.source = p.source.clone();
                    if q != p {
                        return Parsed::Bug(format!(
                            "profile does not round-trip:\n{text}\n--- written as ---\n{again}"
                        ));
                    }
                }
                Err(e) => {
                    return Parsed::Bug(format!(
                        "a profile's own TOML does not parse: {e}\n{text}\n--- written as ---\n{again}"
                    ));
                }
            }
            Parsed::Accepted
        }
        Err(e) => Parsed::Refused(e.to_string()),
    }
}

/// A fuzz target's entry point.
pub type Target = fn(&[u8]) -> Parsed;

/// The targets by name (for the regression tests).
pub const TARGETS: [(&str, Target); 6] = [
    ("abtf_reader", abtf_reader),
    ("golden_reader", golden_reader),
    ("capture_csv", capture_csv),
    ("lp_file", lp_file),
    ("capture_toml", capture_toml),
    ("profile_toml", profile_toml),
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum_fix_makes_a_patched_file_readable_again() {
        let table = crate::lighting::SituationTable::from_grid(&[20.0], &[0.0, 90.0]);
        let header = crate::abtf::AbtfHeader {
            width: 4,
            height: 3,
            channels: 1,
            sample_type: SampleType::F32,
            value_scale: 1.0,
            mm_per_px: 0.1,
            situations: table,
            metadata: Default::default(),
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.abtf");
        crate::abtf::write_abtf(&p, header, &[vec![1.0; 12], vec![2.0; 12]]).unwrap();
        let mut b = std::fs::read(&p).unwrap();
        assert_eq!(abtf_reader(&b), Parsed::Accepted);
        let r = AbtfReader::from_bytes("x", &b).unwrap();
        let at = r.layout().plane_offset(1).unwrap() as usize;
        b[at] ^= 0x40;
        assert!(matches!(
            AbtfReader::from_bytes("x", &b),
            Ok(r) if r.verify_plane(1).is_err()
        ));
        fix_checksums(&mut b);
        let r = AbtfReader::from_bytes("x", &b).unwrap();
        assert!(r.verify_plane(1).is_ok());
    }

    #[test]
    fn every_target_takes_empty_and_garbage_input() {
        for (name, f) in TARGETS {
            for input in [&b""[..], b"\0", b"\xff\xfe garbage \x00\x01", b"file\n"] {
                let _ = f(input);
            }
            let _ = name;
        }
        remove_scratch();
    }
}
