//! Damaged and hostile ABTF files, through the public API only.
//!
//! A reader on a production line sees files copied over networks and USB
//! sticks and written by other tools. Whatever the bytes, `AbtfReader` must
//! answer with an error that says what is wrong, never panic and never
//! allocate from an unchecked size. Offsets used to build the bad files come
//! from `abtf::offsets`, whose values a unit test pins to the spec.

use abtf_inspect::abtf::{
    AbtfError, AbtfHeader, AbtfReader, Layout, Metadata, SampleType, offsets, write_abtf,
};
use abtf_inspect::lighting::{Situation, SituationTable};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::path::{Path, PathBuf};

fn header(sample_type: SampleType, situations: SituationTable) -> AbtfHeader {
    let mut extra = serde_json::Map::new();
    extra.insert("seed".into(), 3.into());
    AbtfHeader {
        width: 5,
        height: 4,
        channels: 3,
        sample_type,
        value_scale: if sample_type.is_float() {
            1.0
        } else {
            1.0 / 1024.0
        },
        mm_per_px: 0.1,
        situations,
        metadata: Metadata {
            part_id: "P-7".into(),
            profile: "quick".into(),
            created_utc: "2025-01-01T00:00:00Z".into(),
            rig: "sim".into(),
            extra,
        },
    }
}

fn planes(h: &AbtfHeader) -> Vec<Vec<f32>> {
    let n = (h.width * h.height * h.channels) as usize;
    (0..h.situations.len())
        .map(|i| (0..n).map(|k| ((i * 31 + k) % 50) as f32 / 16.0).collect())
        .collect()
}

/// A valid 2 θ × 3 φ u16 file; returns its path, bytes and planes.
fn sample_file(dir: &Path) -> (PathBuf, Vec<u8>, Vec<Vec<f32>>) {
    let table = SituationTable::from_grid(&[20.0, 60.0], &[0.0, 120.0, 240.0]);
    let h = header(SampleType::U16, table);
    let data = planes(&h);
    let path = dir.join("good.abtf");
    write_abtf(&path, h, &data).expect("writing the sample file");
    let bytes = std::fs::read(&path).expect("reading the sample file back");
    (path, bytes, data)
}

fn get_u32(b: &[u8], off: usize) -> u32 {
    u32::from_le_bytes(b[off..off + 4].try_into().unwrap())
}

fn set_u32(b: &mut [u8], off: usize, v: u32) {
    b[off..off + 4].copy_from_slice(&v.to_le_bytes());
}

fn set_u64(b: &mut [u8], off: usize, v: u64) {
    b[off..off + 8].copy_from_slice(&v.to_le_bytes());
}

fn header_len(b: &[u8]) -> usize {
    get_u32(b, offsets::HEADER_LEN) as usize
}

/// Recompute the header CRC so that field checks, not the checksum, decide.
fn fix_crc(b: &mut [u8]) {
    let end = header_len(b) - 4;
    let crc = crc32fast::hash(&b[..end]);
    set_u32(b, end, crc);
}

fn open_bytes(b: &[u8]) -> Result<AbtfReader, AbtfError> {
    AbtfReader::from_bytes("mem.abtf", b)
}

/// Read everything an opened reader offers; must not panic.
fn exercise(r: &AbtfReader) {
    let _ = abtf_inspect::abtf::describe(r, true);
    let mut out = vec![0.0; r.samples_per_plane()];
    for i in 0..r.plane_count() {
        if r.read_plane_f32(i, &mut out).is_ok() {
            assert!(
                out.iter().all(|v| v.is_finite()),
                "plane {i} decoded a non-finite value"
            );
        }
    }
}

#[test]
fn sample_file_is_valid() {
    let dir = tempfile::tempdir().unwrap();
    let (path, bytes, data) = sample_file(dir.path());
    let r = AbtfReader::open(&path).unwrap();
    assert_eq!(r.file_len(), bytes.len() as u64);
    for (i, want) in data.iter().enumerate() {
        let got = r.plane_f32(i).unwrap();
        for (k, (w, g)) in want.iter().zip(&got).enumerate() {
            assert!(
                (w - g).abs() <= 0.5 / 1024.0,
                "plane {i} sample {k}: wrote {w}, read {g}"
            );
        }
    }
}

#[test]
fn truncation_at_every_header_length_and_in_the_planes() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes, _) = sample_file(dir.path());
    let r = open_bytes(&bytes).unwrap();
    let l = *r.layout();
    let plane_mid = |i: u64| (l.plane_offset(i).unwrap() + l.plane_bytes / 2) as usize;
    let mut lengths: Vec<usize> = (0..=(l.data_offset as usize + 200)).collect();
    lengths.extend([
        plane_mid(0),
        plane_mid(3),
        l.plane_offset(5).unwrap() as usize,
        bytes.len() - 1,
    ]);
    let cut = dir.path().join("cut.abtf");
    for len in lengths {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        match AbtfReader::open(&cut) {
            Err(AbtfError::Truncated { path, why }) => {
                assert_eq!(path, cut);
                assert!(!why.is_empty());
            }
            other => panic!(
                "file cut to {len} of {} bytes: expected Truncated, got {other:?}",
                bytes.len()
            ),
        }
    }
}

#[test]
fn every_header_byte_flip_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes, _) = sample_file(dir.path());
    let r = open_bytes(&bytes).unwrap();
    let hl = r.layout().header_len as usize;
    let data_offset = r.layout().data_offset as usize;
    for i in 0..data_offset {
        for mask in [0xffu8, 0x01, 0x80] {
            let mut b = bytes.clone();
            b[i] ^= mask;
            let e = match open_bytes(&b) {
                Ok(_) => panic!("byte {i} ^ {mask:#04x} was accepted"),
                Err(e) => e,
            };
            let expected = match i {
                0..8 => matches!(e, AbtfError::BadMagic { .. }),
                8..12 => matches!(e, AbtfError::UnsupportedVersion { .. }),
                // The header length: checksum over the wrong extent, a
                // length past the end, or out of bounds.
                12..16 => matches!(
                    e,
                    AbtfError::HeaderChecksum { .. }
                        | AbtfError::Truncated { .. }
                        | AbtfError::InvalidField { .. }
                ),
                // Zero padding after the header is checked, not checksummed.
                _ if i >= hl => matches!(e, AbtfError::InvalidField { .. }),
                _ => matches!(e, AbtfError::HeaderChecksum { .. }),
            };
            assert!(expected, "byte {i} ^ {mask:#04x}: unexpected error {e:?}");
        }
    }
}

#[test]
fn header_claiming_1e12_pixels_is_rejected_without_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let table = SituationTable::from_grid(&[20.0, 60.0], &[0.0, 180.0]);
    let mut h = header(SampleType::U8, table);
    h.channels = 1;
    let path = dir.path().join("u8.abtf");
    write_abtf(&path, h.clone(), &planes(&h)).unwrap();
    let good = std::fs::read(&path).unwrap();

    // 10^6 × 10^6 pixels, consistent offsets, valid CRC: only the file
    // length can tell, and the reader must say it is truncated.
    let mut b = good.clone();
    let pixels = 1_000_000u64 * 1_000_000;
    set_u32(&mut b, offsets::WIDTH, 1_000_000);
    set_u32(&mut b, offsets::HEIGHT, 1_000_000);
    set_u64(&mut b, offsets::PLANE_BYTES, pixels);
    set_u64(&mut b, offsets::PLANE_STRIDE, pixels); // 10^12 is a multiple of 64
    fix_crc(&mut b);
    match open_bytes(&b) {
        Err(AbtfError::Truncated { why, .. }) => {
            let total = Layout::compute(1_000_000, 1_000_000, 1, SampleType::U8, 4, 0)
                .map(|l| l.total_len - l.data_offset)
                .unwrap();
            assert_eq!(total, 4 * pixels);
            assert!(why.contains(&pixels.to_string()), "{why}");
        }
        other => panic!("10^12-pixel header: expected Truncated, got {other:?}"),
    }

    // The same claim with a stride that does not match the layout.
    let mut c = b.clone();
    set_u64(&mut c, offsets::PLANE_STRIDE, 64);
    fix_crc(&mut c);
    assert!(
        matches!(
            open_bytes(&c),
            Err(AbtfError::InvalidField {
                field: "plane_stride",
                ..
            })
        ),
        "{:?}",
        open_bytes(&c)
    );

    // Dimensions beyond the limits are field errors before any arithmetic.
    for (off, v, field) in [
        (offsets::WIDTH, (1u32 << 20) + 1, "width"),
        (offsets::HEIGHT, u32::MAX, "height"),
        (offsets::WIDTH, 0, "width"),
        (offsets::CHANNELS, 5, "channels"),
        (offsets::CHANNELS, 0, "channels"),
        (offsets::SITUATION_COUNT, 1_000_001, "situation_count"),
        (offsets::SITUATION_COUNT, 0, "situation_count"),
        (offsets::METADATA_LEN, (1 << 20) + 1, "metadata_len"),
        (offsets::RESERVED_B, 1, "reserved (offset 84)"),
    ] {
        let mut d = good.clone();
        set_u32(&mut d, off, v);
        fix_crc(&mut d);
        match open_bytes(&d) {
            Err(AbtfError::InvalidField { field: f, .. }) => assert_eq!(f, field, "value {v}"),
            other => panic!("{field} = {v}: expected InvalidField, got {other:?}"),
        }
    }
    let mut d = good.clone();
    d[offsets::SAMPLE_TYPE] = 4;
    fix_crc(&mut d);
    assert!(matches!(
        open_bytes(&d),
        Err(AbtfError::InvalidField {
            field: "sample_type",
            ..
        })
    ));
}

#[test]
fn unknown_version_with_valid_crc() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes, _) = sample_file(dir.path());
    for version in [0u32, 2, 7, u32::MAX] {
        let mut b = bytes.clone();
        set_u32(&mut b, offsets::VERSION, version);
        fix_crc(&mut b);
        let e = open_bytes(&b).expect_err("unknown version accepted");
        assert!(
            matches!(e, AbtfError::UnsupportedVersion { version: v, .. } if v == version),
            "version {version}: expected UnsupportedVersion, got {e:?}"
        );
        assert!(e.to_string().contains(&format!("version {version}")), "{e}");
    }
}

#[test]
fn inconsistent_fields_with_valid_crc() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bytes, _) = sample_file(dir.path());
    let r = open_bytes(&bytes).unwrap();
    let l = *r.layout();
    let entry = |i: u64| l.entry_offset(i).unwrap() as usize;
    let check = |what: &str, b: &[u8], field: &str| match open_bytes(b) {
        Err(AbtfError::InvalidField { field: f, .. }) => assert_eq!(f, field, "{what}"),
        other => panic!("{what}: expected InvalidField {field}, got {other:?}"),
    };

    // Grid flag off on a grid table, and on with the wrong shape.
    let mut b = bytes.clone();
    b[offsets::GRID_FLAG] = 0;
    set_u32(&mut b, offsets::N_THETA, 0);
    set_u32(&mut b, offsets::N_PHI, 0);
    fix_crc(&mut b);
    check("grid flag 0 on a grid", &b, "grid_flag");
    let mut b = bytes.clone();
    set_u32(&mut b, offsets::N_THETA, 3);
    set_u32(&mut b, offsets::N_PHI, 2);
    fix_crc(&mut b);
    check("grid 3 x 2 for a 2 x 3 table", &b, "grid_flag");
    let mut b = bytes.clone();
    set_u32(&mut b, offsets::N_THETA, 4);
    fix_crc(&mut b);
    check("grid 4 x 3 for 6 situations", &b, "n_theta x n_phi");
    let mut b = bytes.clone();
    b[offsets::GRID_FLAG] = 2;
    fix_crc(&mut b);
    check("grid flag 2", &b, "grid_flag");

    // A non-finite angle, a non-unit direction, a direction off its angles.
    let mut b = bytes.clone();
    set_u64(&mut b, entry(2), f64::NAN.to_bits());
    fix_crc(&mut b);
    check("NaN theta", &b, "situation");
    let mut b = bytes.clone();
    set_u64(&mut b, entry(1) + offsets::entry::DIR_Z, 2f64.to_bits());
    fix_crc(&mut b);
    check("long direction", &b, "situation");
    let mut b = bytes.clone();
    set_u64(&mut b, entry(1) + offsets::entry::PHI, 10f64.to_bits());
    fix_crc(&mut b);
    check("phi disagreeing with direction", &b, "situation");

    // Metadata that is not JSON, or not UTF-8.
    let mut b = bytes.clone();
    b[offsets::METADATA] = b'[';
    fix_crc(&mut b);
    check("metadata not an object", &b, "metadata");
    let mut b = bytes.clone();
    b[offsets::METADATA + 2] = 0xff;
    fix_crc(&mut b);
    check("metadata not UTF-8", &b, "metadata");

    // Value scale for an integer type must be finite and positive.
    for v in [0.0f32, -1.0, f32::NAN, f32::INFINITY] {
        let mut b = bytes.clone();
        set_u32(&mut b, offsets::VALUE_SCALE, v.to_bits());
        fix_crc(&mut b);
        check(&format!("value_scale {v}"), &b, "value_scale");
    }
    let mut b = bytes.clone();
    set_u64(&mut b, offsets::MM_PER_PX, (-0.1f64).to_bits());
    fix_crc(&mut b);
    check("negative mm_per_px", &b, "mm_per_px");

    // Offsets that disagree with the layout.
    let mut b = bytes.clone();
    set_u64(&mut b, offsets::DATA_OFFSET, l.data_offset + 64);
    fix_crc(&mut b);
    check("data offset", &b, "data_offset");
    let mut b = bytes.clone();
    set_u32(&mut b, offsets::HEADER_LEN, l.header_len as u32 + 8);
    // The CRC now lives 8 bytes later, inside the zero padding.
    fix_crc(&mut b);
    check("header length", &b, "header_len");

    // Trailing data after the last plane.
    let mut b = bytes.clone();
    b.extend_from_slice(&[0; 64]);
    check("trailing data", &b, "file length");
}

#[test]
fn corrupted_plane_is_found_and_others_still_read() {
    let dir = tempfile::tempdir().unwrap();
    let (path, mut bytes, data) = sample_file(dir.path());
    let l = *open_bytes(&bytes).unwrap().layout();
    let bad = 4usize;
    let off = l.plane_offset(bad as u64).unwrap() as usize + 17;
    bytes[off] ^= 0x20;
    std::fs::write(&path, &bytes).unwrap();
    // The header is intact, so the file opens; damage shows per plane.
    let r = AbtfReader::open(&path).unwrap();
    let mut out = vec![0.0; r.samples_per_plane()];
    for (i, want) in data.iter().enumerate() {
        let got = r.read_plane_f32(i, &mut out);
        if i == bad {
            match got {
                Err(AbtfError::PlaneChecksum {
                    index,
                    stored,
                    computed,
                    ..
                }) => {
                    assert_eq!(index, bad);
                    assert_ne!(stored, computed);
                }
                other => panic!("corrupted plane {i}: expected PlaneChecksum, got {other:?}"),
            }
            assert!(r.plane_bytes(i).is_err());
            assert!(r.plane_f32(i).is_err());
        } else {
            got.unwrap_or_else(|e| panic!("intact plane {i}: {e}"));
            for (k, (w, g)) in want.iter().zip(&out).enumerate() {
                assert!(
                    (w - g).abs() <= 0.5 / 1024.0,
                    "plane {i} sample {k}: {w} vs {g}"
                );
            }
        }
    }
    let verdicts = r.verify_all();
    let bad_ones: Vec<usize> = (0..verdicts.len())
        .filter(|&i| verdicts[i].is_err())
        .collect();
    assert_eq!(bad_ones, [bad]);
    let text = abtf_inspect::abtf::describe(&r, true);
    assert!(text.contains("5/6 planes OK"), "{text}");
}

#[test]
fn random_bytes_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let (_, good, _) = sample_file(dir.path());
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(0xab7f);
    let mut accepted = 0;
    for round in 0..3000 {
        let len = rng.random_range(0..1200);
        let mut b: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        // Two thirds of the time start like an ABTF, so the fuzz reaches
        // past the magic and version checks.
        if round % 3 != 0 && b.len() >= 12 {
            b[..8].copy_from_slice(&good[..8]);
            set_u32(&mut b, offsets::VERSION, 1);
        }
        if round % 3 == 2 && b.len() >= 88 {
            let hl = rng.random_range(0..b.len() as u32 + 8);
            set_u32(&mut b, offsets::HEADER_LEN, hl);
            if (hl as usize) <= b.len() && hl >= 4 {
                fix_crc(&mut b);
            }
        }
        match open_bytes(&b) {
            Ok(r) => {
                accepted += 1;
                exercise(&r);
            }
            Err(e) => assert!(!e.to_string().is_empty()),
        }
    }
    assert_eq!(accepted, 0, "random bytes should not form a valid file");
}

#[test]
fn random_fields_with_valid_crc_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let (_, good, _) = sample_file(dir.path());
    let fields = [
        offsets::HEADER_LEN,
        offsets::WIDTH,
        offsets::HEIGHT,
        offsets::CHANNELS,
        offsets::SAMPLE_TYPE,
        offsets::VALUE_SCALE,
        offsets::SITUATION_COUNT,
        offsets::N_THETA,
        offsets::N_PHI,
        offsets::MM_PER_PX,
        offsets::DATA_OFFSET,
        offsets::PLANE_STRIDE,
        offsets::PLANE_BYTES,
        offsets::METADATA_LEN,
    ];
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
    for _ in 0..3000 {
        let mut b = good.clone();
        for _ in 0..rng.random_range(1..4) {
            let off = fields[rng.random_range(0..fields.len())];
            let v: u32 = match rng.random_range(0..4) {
                0 => 0,
                1 => rng.random_range(0..16),
                2 => u32::MAX - rng.random_range(0..4),
                _ => rng.random(),
            };
            set_u32(&mut b, off, v);
        }
        let hl = header_len(&b);
        if (4..=b.len()).contains(&hl) {
            fix_crc(&mut b);
        }
        if let Ok(r) = open_bytes(&b) {
            exercise(&r);
        }
    }
}

#[test]
fn sparse_file_beyond_4_gib_reads_its_last_plane() {
    // 480 situations × 2048² × 3 × f32 ≈ 24 GB, as a sparse file: only the
    // header and the last plane are written, so offsets past 4 GiB are
    // exercised on disk without 24 GB of I/O.
    let dir = tempfile::tempdir().unwrap();
    let thetas: Vec<f64> = (0..20).map(|i| 2.0 + i as f64 * 4.4).collect();
    let phis: Vec<f64> = (0..24).map(|i| i as f64 * 15.0).collect();
    let mut h = header(SampleType::F32, SituationTable::from_grid(&thetas, &phis));
    // A 1-pixel file with the same table and metadata gives the header bytes.
    (h.width, h.height, h.channels) = (1, 1, 1);
    let small = dir.path().join("small.abtf");
    write_abtf(&small, h.clone(), &vec![vec![0.0]; 480]).unwrap();
    let mut head = std::fs::read(&small).unwrap();
    let small_layout = *AbtfReader::open(&small).unwrap().layout();
    head.truncate(small_layout.data_offset as usize);

    let l = Layout::compute(
        2048,
        2048,
        3,
        SampleType::F32,
        480,
        small_layout.metadata_len,
    )
    .unwrap();
    assert!(l.total_len > 5 * (1u64 << 32), "{}", l.total_len);
    assert_eq!(l.data_offset, small_layout.data_offset);
    set_u32(&mut head, offsets::WIDTH, 2048);
    set_u32(&mut head, offsets::HEIGHT, 2048);
    set_u32(&mut head, offsets::CHANNELS, 3);
    set_u64(&mut head, offsets::PLANE_BYTES, l.plane_bytes);
    set_u64(&mut head, offsets::PLANE_STRIDE, l.plane_stride);
    let zero_crc = {
        let mut hasher = crc32fast::Hasher::new();
        let zeros = vec![0u8; 1 << 20];
        for _ in 0..l.plane_bytes / (1 << 20) {
            hasher.update(&zeros);
        }
        hasher.finalize()
    };
    let last: Vec<u8> = (0..l.samples_per_plane)
        .flat_map(|k| ((k % 4093) as f32).to_le_bytes())
        .collect();
    for i in 0..480u64 {
        let crc = if i == 479 {
            crc32fast::hash(&last)
        } else {
            zero_crc
        };
        set_u32(
            &mut head,
            l.entry_offset(i).unwrap() as usize + offsets::entry::PLANE_CRC,
            crc,
        );
    }
    fix_crc(&mut head);

    use std::os::unix::fs::{FileExt, MetadataExt};
    let big = dir.path().join("big.abtf");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(l.total_len).unwrap();
    if f.metadata().unwrap().blocks() * 512 > 1 << 30 {
        eprintln!("skipping: this filesystem does not create sparse files");
        return;
    }
    f.write_all_at(&head, 0).unwrap();
    let last_off = l.plane_offset(479).unwrap();
    assert!(last_off > u32::MAX as u64);
    f.write_all_at(&last, last_off).unwrap();
    drop(f);

    let r = AbtfReader::open(&big).unwrap();
    assert_eq!(r.file_len(), l.total_len);
    assert_eq!(
        r.header().situations.grid().map(|g| g.thetas_deg.len()),
        Some(20)
    );
    let got = r.plane_f32_view(479).unwrap();
    for k in [0usize, 1, 4092, 4093, got.len() - 1] {
        assert_eq!(got[k], (k % 4093) as f32, "plane 479 sample {k}");
    }
    let mut out = vec![1.0; r.samples_per_plane()];
    r.read_plane_f32(0, &mut out).unwrap();
    assert!(out.iter().all(|&v| v == 0.0));
    // A plane in the middle was never written: it reads as the zeros its
    // CRC describes.
    assert!(r.verify_plane(240).is_ok());
}

/// The bytes of `sample_file`, made once for the property tests.
fn good_bytes() -> &'static [u8] {
    static GOOD: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    GOOD.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        sample_file(dir.path()).1
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn arbitrary_bytes_are_an_error_not_a_panic(
        body in proptest::collection::vec(any::<u8>(), 0..600),
        prefix in 0usize..13,
    ) {
        let mut b = b"ABTF\r\n\x1a\n\x01\x00\x00\x00".to_vec();
        b.truncate(prefix);
        b.extend_from_slice(&body);
        prop_assert!(open_bytes(&b).is_err());
    }

    #[test]
    fn any_single_byte_change_in_the_header_is_an_error(
        pos in 0usize..512,
        value in any::<u8>(),
    ) {
        let good = good_bytes();
        let end = get_u32(good, offsets::HEADER_LEN) as usize;
        let pos = pos % end;
        prop_assume!(good[pos] != value);
        let mut b = good.to_vec();
        b[pos] = value;
        prop_assert!(open_bytes(&b).is_err(), "byte {} set to {} was accepted", pos, value);
    }
}

#[test]
fn scattered_table_survives_and_is_checked() {
    let dir = tempfile::tempdir().unwrap();
    let table = SituationTable::new(vec![
        Situation::from_angles(10.0, 30.0),
        Situation::from_angles(10.0, 20.0),
        Situation::from_angles(70.0, 300.0),
    ]);
    assert!(table.grid().is_none());
    let h = header(SampleType::F16, table);
    let path = dir.path().join("s.abtf");
    write_abtf(&path, h.clone(), &planes(&h)).unwrap();
    let mut b = std::fs::read(&path).unwrap();
    let r = open_bytes(&b).unwrap();
    assert_eq!(r.header().situations, h.situations);
    // Claiming a 3 x 1 grid for a scattered table is caught.
    b[offsets::GRID_FLAG] = 1;
    set_u32(&mut b, offsets::N_THETA, 3);
    set_u32(&mut b, offsets::N_PHI, 1);
    fix_crc(&mut b);
    assert!(matches!(
        open_bytes(&b),
        Err(AbtfError::InvalidField {
            field: "grid_flag",
            ..
        })
    ));
}
