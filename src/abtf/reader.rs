//! Memory-mapped, lazy, validating reader.
//!
//! Why validate everything before touching the data: ABTF files come from
//! other machines and other tools, and a header that lies about its sizes
//! must produce one clear error, not an allocation of 10^12 samples or a
//! slice past the end of the mapping. Every field is checked against the
//! limits and the layout arithmetic of `format.rs` (the same the writer uses),
//! and the header checksum is checked as soon as the header's extent is known,
//! so that a flipped bit is reported as a checksum mismatch rather than as
//! whatever field it happened to land in. Planes are only checksummed when
//! read: opening a 24 GiB file costs a header parse, not a pass over the data.

use super::format::{
    AbtfError, AbtfHeader, FIXED_HEADER_LEN, Layout, MAGIC, MAX_CHANNELS, MAX_DIM, MAX_HEADER_LEN,
    MAX_METADATA_LEN, MAX_SITUATIONS, MIN_HEADER_LEN, Metadata, SITUATION_ENTRY_LEN, SampleType,
    VERSION, check_situation, check_value_scale, offsets,
};
use super::sample::decode_samples;
use crate::lighting::{Situation, SituationTable};
use glam::DVec3;
use memmap2::Mmap;
use rayon::prelude::*;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

/// The bytes behind a reader.
enum Backing {
    Map(Mmap),
    /// Owned bytes in u64 words so that plane offsets (multiples of 64) are
    /// as aligned as in a mapping; `len` bytes are valid.
    Owned {
        words: Vec<u64>,
        len: usize,
    },
}

impl Backing {
    fn bytes(&self) -> &[u8] {
        match self {
            Backing::Map(m) => m,
            Backing::Owned { words, len } => &bytemuck::cast_slice(words)[..*len],
        }
    }

    fn owned(bytes: &[u8]) -> Self {
        let mut words = vec![0u64; bytes.len().div_ceil(8)];
        bytemuck::cast_slice_mut::<u64, u8>(&mut words)[..bytes.len()].copy_from_slice(bytes);
        Backing::Owned {
            words,
            len: bytes.len(),
        }
    }
}

/// An opened ABTF file. Planes are read on demand from the mapping.
pub struct AbtfReader {
    path: PathBuf,
    header: AbtfHeader,
    layout: Layout,
    version: u32,
    header_crc: u32,
    plane_crcs: Vec<u32>,
    /// Planes whose checksum matched once: the bytes cannot change while
    /// the reader lives (read-only mapping of a file published by atomic
    /// rename, or an owned copy), so later reads skip the CRC. A comparison
    /// reads each sample plane three times (registration image, scoring,
    /// angular responses).
    verified: Vec<AtomicBool>,
    /// The mapped file as opened (for `check_unchanged`); `None` for bytes
    /// held in memory.
    opened: Option<Opened>,
    /// Watches the mapping for SIGBUS (declared before `backing`: dropped,
    /// and so unwatched, before the mapping goes).
    guard: Option<super::mapguard::Guard>,
    backing: Backing,
}

/// The file behind a mapping and what it was when opened.
struct Opened {
    file: File,
    len: u64,
    modified: Option<std::time::SystemTime>,
}

impl std::fmt::Debug for AbtfReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AbtfReader")
            .field("path", &self.path)
            .field("header", &self.header)
            .field("layout", &self.layout)
            .finish_non_exhaustive()
    }
}

/// Everything parsed from the header.
struct Parsed {
    header: AbtfHeader,
    layout: Layout,
    version: u32,
    header_crc: u32,
    plane_crcs: Vec<u32>,
}

impl AbtfReader {
    /// Open and validate `path` (header, table, metadata; not the planes).
    pub fn open(path: &Path) -> Result<Self, AbtfError> {
        let io = |source| AbtfError::Io {
            path: path.to_path_buf(),
            source,
        };
        // A regular file only: a FIFO would block the open, a device like
        // /dev/zero would be read without bound.
        let file = crate::fsutil::open_regular(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let backing = if len < MIN_HEADER_LEN {
            // Too short to be valid: read the few bytes so the error says
            // whether it is truncated or not an ABTF at all.
            let mut bytes = Vec::with_capacity(len as usize);
            (&file)
                .take(MIN_HEADER_LEN)
                .read_to_end(&mut bytes)
                .map_err(io)?;
            Backing::owned(&bytes)
        } else {
            // SAFETY: the mapping is read-only and lives as long as the
            // reader. ABTF files are published by atomic rename and never
            // modified in place, so no one writes the file while it is
            // mapped; if someone truncated it anyway, access would fault
            // (SIGBUS) rather than read out of bounds.
            let map = unsafe { Mmap::map(&file) }.map_err(io)?;
            Backing::Map(map)
        };
        let modified = file.metadata().ok().and_then(|m| m.modified().ok());
        let mut reader = Self::from_backing(path.to_path_buf(), backing)?;
        // Watched only while the reader (and so the mapping) lives.
        if let Backing::Map(m) = &reader.backing {
            reader.guard = Some(super::mapguard::Guard::register(m.as_ptr(), m.len()));
        }
        reader.opened = Some(Opened {
            file,
            len,
            modified,
        });
        Ok(reader)
    }

    /// Whether the file is still what was opened: not truncated under the
    /// mapping (a SIGBUS caught, `mapguard`), same size and modification
    /// time. Call it before concluding anything from what was read.
    pub fn check_unchanged(&self) -> Result<(), AbtfError> {
        let changed = |why: String| AbtfError::Changed {
            path: self.path.clone(),
            why,
        };
        if self.guard.as_ref().is_some_and(|g| g.faulted()) {
            return Err(changed(
                "was truncated while it was read (pages past its new end read as zeros)".into(),
            ));
        }
        if let Some(o) = &self.opened {
            let m = o.file.metadata().map_err(|source| AbtfError::Io {
                path: self.path.clone(),
                source,
            })?;
            if m.len() != o.len {
                return Err(changed(format!(
                    "changed size while it was read ({} bytes, then {})",
                    o.len,
                    m.len()
                )));
            }
            if m.modified().ok() != o.modified {
                return Err(changed("was modified while it was read".into()));
            }
        }
        Ok(())
    }

    /// Validate an ABTF held in memory; `label` names it in errors.
    pub fn from_bytes(label: impl Into<PathBuf>, bytes: &[u8]) -> Result<Self, AbtfError> {
        Self::from_backing(label.into(), Backing::owned(bytes))
    }

    fn from_backing(path: PathBuf, backing: Backing) -> Result<Self, AbtfError> {
        let parsed = parse(&path, backing.bytes())?;
        Ok(Self {
            path,
            header: parsed.header,
            layout: parsed.layout,
            version: parsed.version,
            header_crc: parsed.header_crc,
            verified: parsed
                .plane_crcs
                .iter()
                .map(|_| AtomicBool::new(false))
                .collect(),
            plane_crcs: parsed.plane_crcs,
            opened: None,
            guard: None,
            backing,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn header(&self) -> &AbtfHeader {
        &self.header
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// Format version of the file (always [`VERSION`] once opened).
    pub fn version(&self) -> u32 {
        self.version
    }

    /// Size of the file in bytes.
    pub fn file_len(&self) -> u64 {
        self.backing.bytes().len() as u64
    }

    /// The stored header checksum (already verified by `open`).
    pub fn header_crc(&self) -> u32 {
        self.header_crc
    }

    /// The stored checksum of plane `index`.
    pub fn plane_crc(&self, index: usize) -> Option<u32> {
        self.plane_crcs.get(index).copied()
    }

    pub fn plane_count(&self) -> usize {
        self.plane_crcs.len()
    }

    /// `width * height * channels`.
    pub fn samples_per_plane(&self) -> usize {
        // Fits: the whole plane lies inside the mapping.
        self.layout.samples_per_plane as usize
    }

    /// Raw stored bytes of plane `index` (little-endian samples, no padding),
    /// after verifying its checksum.
    pub fn plane_bytes(&self, index: usize) -> Result<&[u8], AbtfError> {
        let raw = self.plane_raw(index)?;
        if self.verified[index].load(Ordering::Relaxed) {
            return Ok(raw);
        }
        let stored = self.plane_crcs[index];
        let computed = crc32fast::hash(raw);
        if stored != computed {
            return Err(AbtfError::PlaneChecksum {
                path: self.path.clone(),
                index,
                stored,
                computed,
            });
        }
        self.verified[index].store(true, Ordering::Relaxed);
        Ok(raw)
    }

    /// The bytes of plane `index`, unverified.
    fn plane_raw(&self, index: usize) -> Result<&[u8], AbtfError> {
        let count = self.plane_count();
        let out_of_range = AbtfError::PlaneIndex { index, count };
        let start = self.layout.plane_offset(index as u64).ok_or(out_of_range)?;
        // `open` checked total_len == file length, so the plane is inside.
        let end = start + self.layout.plane_bytes;
        self.backing
            .bytes()
            .get(start as usize..end as usize)
            .ok_or_else(|| AbtfError::Truncated {
                path: self.path.clone(),
                why: format!("plane {index} ends at byte {end}, past the end of the file"),
            })
    }

    /// Verify the checksum of plane `index`.
    pub fn verify_plane(&self, index: usize) -> Result<(), AbtfError> {
        self.plane_bytes(index).map(|_| ())
    }

    /// Verify every plane (in parallel); one result per plane, in order.
    pub fn verify_all(&self) -> Vec<Result<(), AbtfError>> {
        (0..self.plane_count())
            .into_par_iter()
            .map(|i| self.verify_plane(i))
            .collect()
    }

    /// Decode plane `index` into linear f32 samples (`width*height*channels`),
    /// verifying its checksum.
    pub fn read_plane_f32(&self, index: usize, out: &mut [f32]) -> Result<(), AbtfError> {
        let expected = self.samples_per_plane();
        if out.len() != expected {
            return Err(AbtfError::PlaneLength {
                index,
                expected,
                got: out.len(),
            });
        }
        let raw = self.plane_bytes(index)?;
        decode_samples(self.header.sample_type, self.header.value_scale, raw, out);
        Ok(())
    }

    /// Plane `index` decoded into a new vector.
    pub fn plane_f32(&self, index: usize) -> Result<Vec<f32>, AbtfError> {
        if index >= self.plane_count() {
            return Err(AbtfError::PlaneIndex {
                index,
                count: self.plane_count(),
            });
        }
        let mut out = vec![0.0; self.samples_per_plane()];
        self.read_plane_f32(index, &mut out)?;
        Ok(out)
    }

    /// Checksum-verified f32 plane viewed in place in the mapping (f32 files
    /// only). Values are as stored: finite for files this crate wrote.
    #[cfg(target_endian = "little")]
    pub fn plane_f32_view(&self, index: usize) -> Result<&[f32], AbtfError> {
        self.view(index, SampleType::F32)
    }

    /// Checksum-verified f16 plane viewed in place in the mapping (f16 files
    /// only), e.g. for a GPU upload without conversion.
    #[cfg(target_endian = "little")]
    pub fn plane_f16_view(&self, index: usize) -> Result<&[half::f16], AbtfError> {
        self.view(index, SampleType::F16)
    }

    #[cfg(target_endian = "little")]
    fn view<T: bytemuck::Pod>(&self, index: usize, want: SampleType) -> Result<&[T], AbtfError> {
        let view_err = |why: String| AbtfError::PlaneView {
            path: self.path.clone(),
            index,
            why,
        };
        if self.header.sample_type != want {
            return Err(view_err(format!(
                "samples are {}, not {}",
                self.header.sample_type.name(),
                want.name()
            )));
        }
        let raw = self.plane_bytes(index)?;
        // Planes start at multiples of 64 from a page-aligned (or u64-aligned)
        // base, so this cannot fail for a validated file.
        bytemuck::try_cast_slice(raw).map_err(|e| view_err(format!("{e:?}")))
    }
}

/// Little-endian field reads from the fixed header, which `parse` has
/// checked is present (`FIXED_HEADER_LEN` bytes).
struct Fixed<'a>(&'a [u8]);

impl Fixed<'_> {
    fn arr<const N: usize>(&self, off: usize) -> [u8; N] {
        let mut a = [0u8; N];
        if let Some(s) = self.0.get(off..off + N) {
            a.copy_from_slice(s);
        }
        a
    }
    fn u8(&self, off: usize) -> u8 {
        self.arr::<1>(off)[0]
    }
    fn u16(&self, off: usize) -> u16 {
        u16::from_le_bytes(self.arr(off))
    }
    fn u32(&self, off: usize) -> u32 {
        u32::from_le_bytes(self.arr(off))
    }
    fn u64(&self, off: usize) -> u64 {
        u64::from_le_bytes(self.arr(off))
    }
    fn f32(&self, off: usize) -> f32 {
        f32::from_le_bytes(self.arr(off))
    }
    fn f64(&self, off: usize) -> f64 {
        f64::from_le_bytes(self.arr(off))
    }
}

/// Validate and parse the header in the order of `docs/abtf-format.md`
/// ("Reader validation"). Nothing sized from a field is allocated before the
/// field has been bounded and the file shown to contain that much data.
fn parse(path: &Path, bytes: &[u8]) -> Result<Parsed, AbtfError> {
    let file_len = bytes.len() as u64;
    let truncated = |why: String| AbtfError::Truncated {
        path: path.to_path_buf(),
        why,
    };
    let invalid = |field: &'static str, value: String, why: &'static str| AbtfError::InvalidField {
        path: path.to_path_buf(),
        field,
        value,
        why,
    };

    // 1. Magic and version: what kind of file this is at all.
    let head = &bytes[..bytes.len().min(MAGIC.len())];
    if head != &MAGIC[..head.len()] {
        return Err(AbtfError::BadMagic {
            path: path.to_path_buf(),
        });
    }
    if bytes.len() < offsets::VERSION + 4 {
        return Err(truncated(format!(
            "{file_len} bytes, too short for the magic and version"
        )));
    }
    let f = Fixed(bytes);
    let version = f.u32(offsets::VERSION);
    if version != VERSION {
        return Err(AbtfError::UnsupportedVersion {
            path: path.to_path_buf(),
            version,
        });
    }
    if file_len < FIXED_HEADER_LEN {
        return Err(truncated(format!(
            "{file_len} bytes, shorter than the {FIXED_HEADER_LEN}-byte fixed header"
        )));
    }

    // 2. Header extent, then its checksum.
    let header_len = u64::from(f.u32(offsets::HEADER_LEN));
    if header_len < MIN_HEADER_LEN {
        return Err(invalid(
            "header_len",
            header_len.to_string(),
            "smaller than the smallest possible header (140 bytes)",
        ));
    }
    if header_len > MAX_HEADER_LEN {
        return Err(invalid(
            "header_len",
            header_len.to_string(),
            "larger than the 64 MiB limit",
        ));
    }
    if header_len > file_len {
        return Err(truncated(format!(
            "header is {header_len} bytes but the file has only {file_len}"
        )));
    }
    // header_len <= file_len, which is a usize.
    let crc_at = header_len as usize - 4;
    let header_crc = f.u32(crc_at);
    let computed = crc32fast::hash(&bytes[..crc_at]);
    if header_crc != computed {
        return Err(AbtfError::HeaderChecksum {
            path: path.to_path_buf(),
            stored: header_crc,
            computed,
        });
    }

    // 3. Fixed fields, each against its limits.
    let width = f.u32(offsets::WIDTH);
    let height = f.u32(offsets::HEIGHT);
    for (field, v) in [("width", width), ("height", height)] {
        if v == 0 || v > MAX_DIM {
            return Err(invalid(field, v.to_string(), "must be 1..=1048576"));
        }
    }
    let channels = f.u32(offsets::CHANNELS);
    if channels == 0 || channels > MAX_CHANNELS {
        return Err(invalid("channels", channels.to_string(), "must be 1..=4"));
    }
    let code = f.u8(offsets::SAMPLE_TYPE);
    let sample_type = SampleType::from_code(code).ok_or_else(|| {
        invalid(
            "sample_type",
            code.to_string(),
            "unknown code (0 u8, 1 u16, 2 f16, 3 f32)",
        )
    })?;
    let grid_flag = f.u8(offsets::GRID_FLAG);
    if grid_flag > 1 {
        return Err(invalid(
            "grid_flag",
            grid_flag.to_string(),
            "must be 0 or 1",
        ));
    }
    for (field, v) in [
        (
            "reserved (offset 30)",
            u32::from(f.u16(offsets::RESERVED_A)),
        ),
        ("reserved (offset 84)", f.u32(offsets::RESERVED_B)),
    ] {
        if v != 0 {
            return Err(invalid(field, v.to_string(), "must be 0"));
        }
    }
    let value_scale = f.f32(offsets::VALUE_SCALE);
    check_value_scale(sample_type, value_scale)
        .map_err(|why| invalid("value_scale", value_scale.to_string(), why))?;
    let count = f.u32(offsets::SITUATION_COUNT);
    if count == 0 || count > MAX_SITUATIONS {
        return Err(invalid(
            "situation_count",
            count.to_string(),
            "must be 1..=1000000",
        ));
    }
    let n_theta = f.u32(offsets::N_THETA);
    let n_phi = f.u32(offsets::N_PHI);
    let grid_dims = format!("{n_theta} x {n_phi}");
    if grid_flag == 0 && (n_theta != 0 || n_phi != 0) {
        return Err(invalid(
            "n_theta x n_phi",
            grid_dims,
            "must be 0 x 0 when the grid flag is 0",
        ));
    }
    if grid_flag == 1 && u64::from(n_theta) * u64::from(n_phi) != u64::from(count) {
        return Err(invalid(
            "n_theta x n_phi",
            grid_dims,
            "product must equal the situation count",
        ));
    }
    let mm_per_px = f.f64(offsets::MM_PER_PX);
    if !(mm_per_px.is_finite() && mm_per_px > 0.0) {
        return Err(invalid(
            "mm_per_px",
            mm_per_px.to_string(),
            "must be finite and > 0",
        ));
    }
    let metadata_len = f.u32(offsets::METADATA_LEN);
    if metadata_len > MAX_METADATA_LEN {
        return Err(invalid(
            "metadata_len",
            metadata_len.to_string(),
            "larger than the 1 MiB limit",
        ));
    }

    // 4. Layout: every offset must be the one the arithmetic gives, and the
    // file exactly as long as the layout says.
    let layout = Layout::compute(
        width,
        height,
        channels,
        sample_type,
        u64::from(count),
        u64::from(metadata_len),
    )
    .map_err(|e| invalid("layout", e.what.to_string(), "overflows 64-bit offsets"))?;
    if header_len != layout.header_len {
        return Err(invalid(
            "header_len",
            header_len.to_string(),
            "does not match the metadata length and situation count",
        ));
    }
    for (field, stored, want, why) in [
        (
            "plane_bytes",
            f.u64(offsets::PLANE_BYTES),
            layout.plane_bytes,
            "must be width*height*channels*sample size",
        ),
        (
            "plane_stride",
            f.u64(offsets::PLANE_STRIDE),
            layout.plane_stride,
            "must be plane_bytes rounded up to 64",
        ),
        (
            "data_offset",
            f.u64(offsets::DATA_OFFSET),
            layout.data_offset,
            "must be header_len rounded up to 64",
        ),
    ] {
        if stored != want {
            return Err(invalid(field, stored.to_string(), why));
        }
    }
    if file_len < layout.total_len {
        return Err(truncated(format!(
            "the header describes {} bytes ({count} planes of {} bytes) but the file has {file_len}",
            layout.total_len, layout.plane_bytes
        )));
    }
    if file_len > layout.total_len {
        return Err(invalid(
            "file length",
            file_len.to_string(),
            "longer than the header describes (trailing data)",
        ));
    }
    // From here on every offset below total_len is inside `bytes`.
    let meta_start = layout.metadata_offset as usize;
    let meta_end = meta_start + metadata_len as usize;
    let table_start = layout.table_offset as usize;
    let data_offset = layout.data_offset as usize;
    if bytes[meta_end..table_start].iter().any(|&b| b != 0) {
        return Err(invalid(
            "metadata padding",
            format!("bytes {meta_end}..{table_start}"),
            "must be zero",
        ));
    }
    if bytes[header_len as usize..data_offset]
        .iter()
        .any(|&b| b != 0)
    {
        return Err(invalid(
            "header padding",
            format!("bytes {header_len}..{data_offset}"),
            "must be zero",
        ));
    }

    // 5. Metadata.
    let metadata: Metadata = std::str::from_utf8(&bytes[meta_start..meta_end])
        .map_err(|e| invalid("metadata", e.to_string(), "not UTF-8"))
        .and_then(|s| {
            serde_json::from_str(s)
                .map_err(|e| invalid("metadata", e.to_string(), "not the metadata JSON object"))
        })?;

    // 6. Situation table. `count` entries lie inside the checked header.
    let n = count as usize;
    let mut situations = Vec::with_capacity(n);
    let mut plane_crcs = Vec::with_capacity(n);
    let table = &bytes[table_start..crc_at];
    for (i, entry) in table.chunks_exact(SITUATION_ENTRY_LEN as usize).enumerate() {
        use offsets::entry as e;
        let g = Fixed(entry);
        let s = Situation {
            theta_deg: g.f64(e::THETA),
            phi_deg: g.f64(e::PHI),
            dir: DVec3::new(g.f64(e::DIR_X), g.f64(e::DIR_Y), g.f64(e::DIR_Z)),
        };
        let label = || {
            format!(
                "#{i} (theta {}, phi {}, dir {})",
                s.theta_deg, s.phi_deg, s.dir
            )
        };
        check_situation(&s).map_err(|why| invalid("situation", label(), why))?;
        if g.u32(e::RESERVED) != 0 {
            return Err(invalid("situation", label(), "reserved word must be 0"));
        }
        situations.push(s);
        plane_crcs.push(g.u32(e::PLANE_CRC));
    }
    if situations.len() != n {
        return Err(invalid(
            "situation_count",
            count.to_string(),
            "does not match the table",
        ));
    }
    let table = SituationTable::new(situations);
    let grid_ok = match table.grid() {
        None => grid_flag == 0,
        Some(g) => {
            grid_flag == 1
                && g.thetas_deg.len() == n_theta as usize
                && g.phis_deg.len() == n_phi as usize
        }
    };
    if !grid_ok {
        let detected = match table.grid() {
            Some(g) => format!(
                "the table forms a {} x {} grid",
                g.thetas_deg.len(),
                g.phis_deg.len()
            ),
            None => "the table is not a grid".to_string(),
        };
        return Err(invalid(
            "grid_flag",
            format!("{grid_flag} ({grid_dims}; {detected})"),
            "disagrees with the situation table",
        ));
    }

    Ok(Parsed {
        header: AbtfHeader {
            width,
            height,
            channels,
            sample_type,
            value_scale,
            mm_per_px,
            situations: table,
            metadata,
        },
        layout,
        version,
        header_crc,
        plane_crcs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abtf::write_abtf;
    use rand::{Rng, SeedableRng};
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn grid_table() -> SituationTable {
        SituationTable::from_grid(&[5.0, 35.0, 65.0], &[0.0, 90.0, 180.0, 270.0])
    }

    fn scattered_table() -> SituationTable {
        let t = SituationTable::new(vec![
            Situation::from_angles(0.0, 0.0),
            Situation::from_dir(DVec3::new(0.3, -0.2, 0.9)).unwrap(),
            Situation::from_angles(80.0, 359.5),
            Situation::from_angles(20.0, 12.0),
            Situation::from_angles(20.0, 11.0),
        ]);
        assert!(t.grid().is_none(), "test table must be scattered");
        t
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_file_truncated_under_the_mapping_is_a_named_error_not_sigbus() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.abtf");
        let mut h = header(SampleType::F32, 1, grid_table());
        // Planes of several pages each, so that truncation leaves whole
        // pages of the mapping past the end of the file.
        h.width = 256;
        h.height = 64;
        let n = h.situations.len();
        let planes: Vec<Vec<f32>> = (0..n).map(|i| vec![i as f32 + 0.5; 256 * 64]).collect();
        write_abtf(&path, h, &planes).unwrap();
        let r = AbtfReader::open(&path).unwrap();
        assert_eq!(r.plane_f32(0).unwrap()[0], 0.5);
        r.check_unchanged().unwrap();
        let len = std::fs::metadata(&path).unwrap().len();
        std::fs::OpenOptions::new()
            .write(true)
            .open(&path)
            .unwrap()
            .set_len(len / 3)
            .unwrap();
        // Reading past the new end: no SIGBUS; zeros fail the checksum.
        let last = r.plane_f32(n - 1);
        assert!(last.is_err(), "a truncated plane must not decode");
        let e = r.check_unchanged().unwrap_err().to_string();
        assert!(e.contains("t.abtf") && e.contains("truncated"), "{e}");
        // Another reader of another file is unaffected.
        let other = dir.path().join("u.abtf");
        let mut h = header(SampleType::F32, 1, grid_table());
        h.width = 256;
        h.height = 64;
        write_abtf(&other, h, &planes).unwrap();
        let r2 = AbtfReader::open(&other).unwrap();
        assert_eq!(r2.plane_f32(n - 1).unwrap()[0], (n - 1) as f32 + 0.5);
        r2.check_unchanged().unwrap();
    }

    fn header(t: SampleType, channels: u32, situations: SituationTable) -> AbtfHeader {
        let value_scale = match t {
            SampleType::U8 => 1.0 / 255.0,
            SampleType::U16 => 2.0 / 65535.0,
            SampleType::F16 | SampleType::F32 => 1.0,
        };
        let mut extra = serde_json::Map::new();
        extra.insert("seed".into(), 42.into());
        extra.insert("note".into(), "ü λ \"quoted\"".into());
        AbtfHeader {
            width: 9,
            height: 7,
            channels,
            sample_type: t,
            value_scale,
            mm_per_px: 0.0625,
            situations,
            metadata: Metadata {
                part_id: "A-1042".into(),
                profile: "quick".into(),
                created_utc: "2025-03-04T05:06:07Z".into(),
                rig: "sim".into(),
                extra,
            },
        }
    }

    /// Values covering the type's range (linear units), seeded per plane.
    fn planes(h: &AbtfHeader) -> Vec<Vec<f32>> {
        let n = (h.width * h.height * h.channels) as usize;
        let top = match h.sample_type {
            SampleType::U8 => 255.0 * h.value_scale,
            SampleType::U16 => 65535.0 * h.value_scale,
            SampleType::F16 => 60000.0,
            SampleType::F32 => 1e6,
        };
        (0..h.situations.len())
            .map(|i| {
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(i as u64);
                (0..n)
                    .map(|k| match k % 5 {
                        0 => 0.0,
                        // Small values exercise f16 subnormals and u8 rounding.
                        1 => rng.random_range(0.0..1e-3),
                        _ => rng.random_range(0.0..top),
                    })
                    .collect()
            })
            .collect()
    }

    /// The stated tolerance: half a quantization step for integers, 2^-11
    /// relative for f16 (its 11-bit significand, round to nearest) with the
    /// subnormal spacing 2^-24 as the floor, exact for f32.
    fn tolerance(h: &AbtfHeader, v: f32) -> f32 {
        match h.sample_type {
            SampleType::U8 | SampleType::U16 => h.value_scale * 0.5 * (1.0 + 1e-5),
            SampleType::F16 => (v.abs() * 2f32.powi(-11)).max(2f32.powi(-25)),
            SampleType::F32 => 0.0,
        }
    }

    fn round_trip(t: SampleType, channels: u32, table: SituationTable) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rt.abtf");
        let h = header(t, channels, table);
        let data = planes(&h);
        write_abtf(&path, h.clone(), &data).unwrap();
        let r = AbtfReader::open(&path).unwrap();
        assert_eq!(r.header(), &h, "header changed in the round trip");
        assert_eq!(r.version(), 1);
        assert_eq!(r.file_len(), r.layout().total_len);
        assert_eq!(
            std::fs::metadata(&path).unwrap().len(),
            r.layout().total_len
        );
        let what = format!(
            "{} c={channels} grid={}",
            t.name(),
            h.situations.grid().is_some()
        );
        assert!(
            r.verify_all().iter().all(|v| v.is_ok()),
            "{what}: verify_all"
        );
        let mut out = vec![f32::NAN; r.samples_per_plane()];
        for (i, want) in data.iter().enumerate() {
            r.read_plane_f32(i, &mut out).unwrap();
            for (k, (&w, &g)) in want.iter().zip(&out).enumerate() {
                let (px, c) = (k / channels as usize, k % channels as usize);
                let (u, v) = (px % h.width as usize, px / h.width as usize);
                let tol = tolerance(&h, w);
                assert!(
                    (w - g).abs() <= tol,
                    "{what}: situation {i}, pixel ({u}, {v}) channel {c}: \
                     wrote {w}, read {g}, tolerance {tol}"
                );
            }
        }
    }

    #[test]
    fn round_trip_every_type_channels_and_table_kind() {
        for t in [
            SampleType::U8,
            SampleType::U16,
            SampleType::F16,
            SampleType::F32,
        ] {
            for channels in [1, 3] {
                round_trip(t, channels, grid_table());
                round_trip(t, channels, scattered_table());
            }
        }
    }

    #[test]
    fn grid_flag_and_dims_are_stored() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g.abtf");
        let h = header(SampleType::U8, 1, grid_table());
        write_abtf(&path, h.clone(), &planes(&h)).unwrap();
        let b = std::fs::read(&path).unwrap();
        assert_eq!(b[offsets::GRID_FLAG], 1);
        assert_eq!(Fixed(&b).u32(offsets::N_THETA), 3);
        assert_eq!(Fixed(&b).u32(offsets::N_PHI), 4);
        let g = AbtfReader::open(&path).unwrap();
        let grid = g.header().situations.grid().unwrap();
        assert_eq!(grid.thetas_deg, [5.0, 35.0, 65.0]);
        assert_eq!(grid.phis_deg, [0.0, 90.0, 180.0, 270.0]);
    }

    #[test]
    fn in_place_views_match_decoding() {
        let dir = tempfile::tempdir().unwrap();
        for t in [SampleType::F32, SampleType::F16] {
            let path = dir.path().join(format!("{}.abtf", t.name()));
            let h = header(t, 3, grid_table());
            write_abtf(&path, h.clone(), &planes(&h)).unwrap();
            let r = AbtfReader::open(&path).unwrap();
            for i in 0..r.plane_count() {
                let decoded = r.plane_f32(i).unwrap();
                let viewed: Vec<f32> = match t {
                    SampleType::F32 => r.plane_f32_view(i).unwrap().to_vec(),
                    _ => r
                        .plane_f16_view(i)
                        .unwrap()
                        .iter()
                        .map(|v| v.to_f32())
                        .collect(),
                };
                assert_eq!(viewed, decoded, "{} plane {i}", t.name());
                let off = r.layout().plane_offset(i as u64).unwrap();
                assert_eq!(off % 64, 0, "plane {i} offset {off} not 64-aligned");
            }
            let wrong = match t {
                SampleType::F32 => r.plane_f16_view(0).map(|_| ()),
                _ => r.plane_f32_view(0).map(|_| ()),
            };
            assert!(
                matches!(wrong, Err(AbtfError::PlaneView { .. })),
                "{wrong:?}"
            );
        }
    }

    #[test]
    fn plane_arguments_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.abtf");
        let h = header(SampleType::U16, 1, scattered_table());
        write_abtf(&path, h.clone(), &planes(&h)).unwrap();
        let r = AbtfReader::open(&path).unwrap();
        assert!(matches!(
            r.plane_f32(5),
            Err(AbtfError::PlaneIndex { index: 5, count: 5 })
        ));
        assert!(matches!(
            r.plane_bytes(usize::MAX),
            Err(AbtfError::PlaneIndex { .. })
        ));
        let mut short = vec![0.0; 10];
        assert!(matches!(
            r.read_plane_f32(0, &mut short),
            Err(AbtfError::PlaneLength {
                expected: 63,
                got: 10,
                ..
            })
        ));
        assert_eq!(r.plane_bytes(2).unwrap().len(), 63 * 2);
    }

    #[test]
    fn short_files_are_truncated_or_bad_magic() {
        for (bytes, truncated) in [
            (&b""[..], true),
            (&b"ABT"[..], true),
            (&b"ABTF\r\n\x1a\n\x01\x00"[..], true),
            (&b"ABTF\n\x1a\n"[..], false),
            (&b"GIF89a"[..], false),
        ] {
            let r = AbtfReader::from_bytes("mem", bytes);
            if truncated {
                assert!(
                    matches!(r, Err(AbtfError::Truncated { .. })),
                    "{bytes:?}: {r:?}"
                );
            } else {
                assert!(
                    matches!(r, Err(AbtfError::BadMagic { .. })),
                    "{bytes:?}: {r:?}"
                );
            }
        }
    }

    #[test]
    fn reader_and_writer_can_be_shared_across_threads() {
        fn shareable<T: Send + Sync>() {}
        shareable::<AbtfReader>();
        shareable::<crate::abtf::AbtfWriter>();
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("not-here.abtf");
        let e = AbtfReader::open(&path).unwrap_err();
        assert!(e.to_string().contains("not-here.abtf"), "{e}");
        std::fs::write(&path, b"hello world, not an abtf at all").unwrap();
        let e = AbtfReader::open(&path).unwrap_err();
        assert!(matches!(e, AbtfError::BadMagic { .. }), "{e:?}");
        assert!(e.to_string().contains("not-here.abtf"), "{e}");
    }
}
