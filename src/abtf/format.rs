//! Header types and the on-disk layout arithmetic (all offsets 64-bit).
//!
//! The byte layout is specified in `docs/abtf-format.md`; the constants and
//! [`Layout`] here are its single implementation, shared by the writer, the
//! reader and the tests. Layout arithmetic is pure and checked so that a file
//! of tens of GiB can be reasoned about without writing it, and so that a
//! header whose sizes do not fit in 64 bits is an error rather than a wrap.

use crate::lighting::{Situation, SituationTable, dir_from_angles};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The 8 bytes every ABTF file starts with. Like PNG's signature, the CR LF,
/// ^Z and LF catch text-mode transfers that rewrite line endings.
pub const MAGIC: [u8; 8] = *b"ABTF\r\n\x1a\n";
/// The format version this build writes and reads.
pub const VERSION: u32 = 1;
/// Bytes of the fixed part of the header (magic up to the metadata).
pub const FIXED_HEADER_LEN: u64 = 88;
/// Bytes of one situation-table entry.
pub const SITUATION_ENTRY_LEN: u64 = 48;
/// Alignment of the data offset and of the plane stride, in bytes.
pub const PLANE_ALIGN: u64 = 64;
/// Alignment of the situation table, in bytes.
pub const TABLE_ALIGN: u64 = 8;
/// Largest accepted width and height, in pixels.
pub const MAX_DIM: u32 = 1 << 20;
/// Largest accepted number of channels.
pub const MAX_CHANNELS: u32 = 4;
/// Largest accepted number of situations (planes).
pub const MAX_SITUATIONS: u32 = 1_000_000;
/// Largest accepted metadata JSON, in bytes.
pub const MAX_METADATA_LEN: u32 = 1 << 20;
/// Largest accepted header, in bytes (never reached when the other limits hold).
pub const MAX_HEADER_LEN: u64 = 64 << 20;
/// Smallest possible header: fixed part, one situation, header CRC.
pub const MIN_HEADER_LEN: u64 = FIXED_HEADER_LEN + SITUATION_ENTRY_LEN + 4;
/// Tolerance on |dir| − 1 and on |dir − dir(θ, φ)| for a stored situation.
pub const DIR_TOLERANCE: f64 = 1e-6;
/// Largest finite f16, the clamp applied when storing f16 samples.
pub const F16_MAX: f32 = 65504.0;

/// Byte offsets of the fixed header fields (see `docs/abtf-format.md`).
pub mod offsets {
    pub const MAGIC: usize = 0;
    pub const VERSION: usize = 8;
    pub const HEADER_LEN: usize = 12;
    pub const WIDTH: usize = 16;
    pub const HEIGHT: usize = 20;
    pub const CHANNELS: usize = 24;
    pub const SAMPLE_TYPE: usize = 28;
    pub const GRID_FLAG: usize = 29;
    pub const RESERVED_A: usize = 30;
    pub const VALUE_SCALE: usize = 32;
    pub const SITUATION_COUNT: usize = 36;
    pub const N_THETA: usize = 40;
    pub const N_PHI: usize = 44;
    pub const MM_PER_PX: usize = 48;
    pub const DATA_OFFSET: usize = 56;
    pub const PLANE_STRIDE: usize = 64;
    pub const PLANE_BYTES: usize = 72;
    pub const METADATA_LEN: usize = 80;
    pub const RESERVED_B: usize = 84;
    pub const METADATA: usize = 88;

    /// Offsets inside one situation-table entry.
    pub mod entry {
        pub const THETA: usize = 0;
        pub const PHI: usize = 8;
        pub const DIR_X: usize = 16;
        pub const DIR_Y: usize = 24;
        pub const DIR_Z: usize = 32;
        pub const PLANE_CRC: usize = 40;
        pub const RESERVED: usize = 44;
    }
}

/// Storage type of one sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SampleType {
    U8,
    U16,
    F16,
    F32,
}

impl SampleType {
    pub fn size_bytes(self) -> usize {
        match self {
            SampleType::U8 => 1,
            SampleType::U16 => 2,
            SampleType::F16 => 2,
            SampleType::F32 => 4,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            SampleType::U8 => "u8",
            SampleType::U16 => "u16",
            SampleType::F16 => "f16",
            SampleType::F32 => "f32",
        }
    }

    /// The on-disk code (header offset 28).
    pub fn code(self) -> u8 {
        match self {
            SampleType::U8 => 0,
            SampleType::U16 => 1,
            SampleType::F16 => 2,
            SampleType::F32 => 3,
        }
    }

    /// The sample type of an on-disk code; `None` for an unknown code.
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0 => Some(SampleType::U8),
            1 => Some(SampleType::U16),
            2 => Some(SampleType::F16),
            3 => Some(SampleType::F32),
            _ => None,
        }
    }

    /// f16 and f32 store linear values directly (value scale 1).
    pub fn is_float(self) -> bool {
        matches!(self, SampleType::F16 | SampleType::F32)
    }
}

/// Free-form provenance stored with the file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Metadata {
    pub part_id: String,
    pub profile: String,
    /// RFC 3339 UTC time of the scan or build.
    pub created_utc: String,
    /// Which rig produced it: "sim", "folder:<dir>", "command".
    pub rig: String,
    /// Anything else worth keeping (sim seed, placement, build options...).
    #[serde(default)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// Everything in the header except the per-plane checksums.
#[derive(Debug, Clone, PartialEq)]
pub struct AbtfHeader {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub sample_type: SampleType,
    /// Linear value of a stored integer sample is `stored * value_scale`
    /// (u8, u16); 1.0 for float types.
    pub value_scale: f32,
    pub mm_per_px: f64,
    pub situations: SituationTable,
    pub metadata: Metadata,
}

impl AbtfHeader {
    /// Check everything a reader will check, so that the writer never
    /// produces a file the reader rejects.
    pub fn validate(&self) -> Result<(), AbtfError> {
        self.validated_metadata_json().map(|_| ())
    }

    /// Samples per plane (`width * height * channels`), if it fits in u64.
    pub fn samples_per_plane(&self) -> Option<u64> {
        u64::from(self.width)
            .checked_mul(u64::from(self.height))?
            .checked_mul(u64::from(self.channels))
    }

    /// The metadata as written to the file (compact UTF-8 JSON).
    pub fn metadata_json(&self) -> Result<Vec<u8>, AbtfError> {
        serde_json::to_vec(&self.metadata)
            .map_err(|e| AbtfError::InvalidHeader(format!("metadata cannot be serialized: {e}")))
    }

    /// The layout of the file this header describes.
    pub fn layout(&self, metadata_len: u64) -> Result<Layout, AbtfError> {
        Layout::compute(
            self.width,
            self.height,
            self.channels,
            self.sample_type,
            self.situations.len() as u64,
            metadata_len,
        )
        .map_err(|e| AbtfError::InvalidHeader(e.to_string()))
    }

    pub(crate) fn validated_metadata_json(&self) -> Result<Vec<u8>, AbtfError> {
        let bad = |msg: String| Err(AbtfError::InvalidHeader(msg));
        for (name, v) in [
            ("width", self.width),
            ("height", self.height),
            ("channels", self.channels),
        ] {
            if v == 0 {
                return bad(format!("{name} is 0"));
            }
        }
        if self.width > MAX_DIM || self.height > MAX_DIM {
            return bad(format!(
                "image {} x {} exceeds the {MAX_DIM}-pixel limit per side",
                self.width, self.height
            ));
        }
        if self.channels > MAX_CHANNELS {
            return bad(format!(
                "channels = {} (must be 1..={MAX_CHANNELS})",
                self.channels
            ));
        }
        if let Err(why) = check_value_scale(self.sample_type, self.value_scale) {
            return bad(format!("value_scale = {}: {why}", self.value_scale));
        }
        if !(self.mm_per_px.is_finite() && self.mm_per_px > 0.0) {
            return bad(format!(
                "mm_per_px = {} (must be finite and > 0)",
                self.mm_per_px
            ));
        }
        let n = self.situations.len();
        if n == 0 || n > MAX_SITUATIONS as usize {
            return bad(format!(
                "situation count = {n} (must be 1..={MAX_SITUATIONS})"
            ));
        }
        for (i, s) in self.situations.situations().iter().enumerate() {
            if let Err(why) = check_situation(s) {
                return bad(format!(
                    "situation {i} (theta {}, phi {}): {why}",
                    s.theta_deg, s.phi_deg
                ));
            }
        }
        if let Some(g) = self.situations.grid() {
            // The reader recomputes the grid with `SituationTable::new`; the
            // table's own detection is the same function, so this only guards
            // against a table assembled some other way.
            if g.thetas_deg.len().checked_mul(g.phis_deg.len()) != Some(n) {
                return bad(format!(
                    "grid {} x {} does not match {n} situations",
                    g.thetas_deg.len(),
                    g.phis_deg.len()
                ));
            }
        }
        let json = self.metadata_json()?;
        if json.len() > MAX_METADATA_LEN as usize {
            return bad(format!(
                "metadata JSON is {} bytes (limit {MAX_METADATA_LEN})",
                json.len()
            ));
        }
        let layout = self.layout(json.len() as u64)?;
        if layout.header_len > MAX_HEADER_LEN {
            return bad(format!(
                "header would be {} bytes (limit {MAX_HEADER_LEN})",
                layout.header_len
            ));
        }
        Ok(json)
    }
}

/// Value scale rules: integer types need a finite positive scale, float
/// types store linear values directly and must say 1.
pub(crate) fn check_value_scale(t: SampleType, scale: f32) -> Result<(), &'static str> {
    if t.is_float() {
        if scale != 1.0 {
            return Err("must be 1 for float sample types");
        }
    } else if !(scale.is_finite() && scale > 0.0) {
        return Err("must be finite and > 0");
    }
    Ok(())
}

/// What a reader accepts as a situation-table entry.
pub(crate) fn check_situation(s: &Situation) -> Result<(), &'static str> {
    if !(s.theta_deg.is_finite() && s.phi_deg.is_finite()) {
        return Err("angle is not finite");
    }
    if !(0.0..=180.0).contains(&s.theta_deg) {
        return Err("theta outside [0, 180] degrees");
    }
    if !(0.0..360.0).contains(&s.phi_deg) {
        return Err("phi outside [0, 360) degrees");
    }
    if !s.dir.is_finite() {
        return Err("direction is not finite");
    }
    if (s.dir.length() - 1.0).abs() > DIR_TOLERANCE {
        return Err("direction is not a unit vector");
    }
    if (s.dir - dir_from_angles(s.theta_deg, s.phi_deg)).length() > DIR_TOLERANCE {
        return Err("direction disagrees with theta and phi");
    }
    Ok(())
}

/// Sizes overflowed 64 bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("ABTF layout overflows 64-bit offsets while computing {what}")]
pub struct LayoutOverflow {
    pub what: &'static str,
}

/// Where everything lies in a file, all in bytes from the start of the file.
///
/// Header: fixed fields `[0, 88)`, metadata `[88, 88 + m)`, zero padding to
/// `table_offset` (8-aligned), `n` 48-byte situation entries, the header CRC
/// (4 bytes) at `header_crc_offset`; `header_len` ends there. Zero padding up
/// to `data_offset` (64-aligned), then plane `i` at
/// `data_offset + i * plane_stride`, `plane_bytes` long, zero padded to the
/// stride. `total_len = data_offset + n * plane_stride`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub situations: u64,
    pub samples_per_plane: u64,
    pub plane_bytes: u64,
    pub plane_stride: u64,
    pub metadata_offset: u64,
    pub metadata_len: u64,
    pub table_offset: u64,
    pub header_crc_offset: u64,
    pub header_len: u64,
    pub data_offset: u64,
    pub total_len: u64,
}

/// `x` rounded up to a multiple of `align` (a power of two), checked.
fn align_up(x: u64, align: u64, what: &'static str) -> Result<u64, LayoutOverflow> {
    debug_assert!(align.is_power_of_two());
    x.checked_add(align - 1)
        .map(|v| v & !(align - 1))
        .ok_or(LayoutOverflow { what })
}

impl Layout {
    /// The layout of a file with these dimensions. Pure arithmetic: limits
    /// such as [`MAX_DIM`] are the reader's and writer's business; this only
    /// refuses what does not fit in 64 bits.
    pub fn compute(
        width: u32,
        height: u32,
        channels: u32,
        sample_type: SampleType,
        situations: u64,
        metadata_len: u64,
    ) -> Result<Self, LayoutOverflow> {
        let ov = |what| LayoutOverflow { what };
        let samples_per_plane = u64::from(width)
            .checked_mul(u64::from(height))
            .and_then(|v| v.checked_mul(u64::from(channels)))
            .ok_or(ov("samples per plane"))?;
        let plane_bytes = samples_per_plane
            .checked_mul(sample_type.size_bytes() as u64)
            .ok_or(ov("plane bytes"))?;
        let plane_stride = align_up(plane_bytes, PLANE_ALIGN, "plane stride")?;
        let metadata_offset = FIXED_HEADER_LEN;
        let table_offset = align_up(
            metadata_offset
                .checked_add(metadata_len)
                .ok_or(ov("metadata end"))?,
            TABLE_ALIGN,
            "table offset",
        )?;
        let header_crc_offset = situations
            .checked_mul(SITUATION_ENTRY_LEN)
            .and_then(|t| t.checked_add(table_offset))
            .ok_or(ov("situation table"))?;
        let header_len = header_crc_offset
            .checked_add(4)
            .ok_or(ov("header length"))?;
        let data_offset = align_up(header_len, PLANE_ALIGN, "data offset")?;
        let total_len = situations
            .checked_mul(plane_stride)
            .and_then(|d| d.checked_add(data_offset))
            .ok_or(ov("file length"))?;
        Ok(Self {
            situations,
            samples_per_plane,
            plane_bytes,
            plane_stride,
            metadata_offset,
            metadata_len,
            table_offset,
            header_crc_offset,
            header_len,
            data_offset,
            total_len,
        })
    }

    /// Start of plane `index`, `None` if out of range. Never overflows for a
    /// layout `compute` accepted, since `total_len` fitted.
    pub fn plane_offset(&self, index: u64) -> Option<u64> {
        if index >= self.situations {
            return None;
        }
        self.data_offset
            .checked_add(index.checked_mul(self.plane_stride)?)
    }

    /// Offset of situation entry `index`.
    pub fn entry_offset(&self, index: u64) -> Option<u64> {
        if index >= self.situations {
            return None;
        }
        self.table_offset
            .checked_add(index.checked_mul(SITUATION_ENTRY_LEN)?)
    }
}

/// Serialize the header (bytes `[0, header_len)`, CRC included) for a
/// validated header. `plane_crcs` in table order.
pub(crate) fn encode_header(
    header: &AbtfHeader,
    layout: &Layout,
    metadata_json: &[u8],
    plane_crcs: &[u32],
) -> Result<Vec<u8>, AbtfError> {
    let too_big = || AbtfError::InvalidHeader("header does not fit in memory".into());
    let header_len = usize::try_from(layout.header_len).map_err(|_| too_big())?;
    let n = header.situations.len();
    if plane_crcs.len() != n || metadata_json.len() as u64 != layout.metadata_len {
        return Err(AbtfError::InvalidHeader(
            "internal: checksums or metadata disagree with the layout".into(),
        ));
    }
    let to_u32 = |v: u64, what: &str| {
        u32::try_from(v).map_err(|_| AbtfError::InvalidHeader(format!("{what} = {v} exceeds u32")))
    };
    let mut b = vec![0u8; header_len];
    let mut put = |off: usize, bytes: &[u8]| b[off..off + bytes.len()].copy_from_slice(bytes);
    put(offsets::MAGIC, &MAGIC);
    put(offsets::VERSION, &VERSION.to_le_bytes());
    put(
        offsets::HEADER_LEN,
        &to_u32(layout.header_len, "header length")?.to_le_bytes(),
    );
    put(offsets::WIDTH, &header.width.to_le_bytes());
    put(offsets::HEIGHT, &header.height.to_le_bytes());
    put(offsets::CHANNELS, &header.channels.to_le_bytes());
    put(offsets::SAMPLE_TYPE, &[header.sample_type.code()]);
    let (flag, nt, np) = match header.situations.grid() {
        Some(g) => (
            1u8,
            to_u32(g.thetas_deg.len() as u64, "n_theta")?,
            to_u32(g.phis_deg.len() as u64, "n_phi")?,
        ),
        None => (0u8, 0, 0),
    };
    put(offsets::GRID_FLAG, &[flag]);
    put(offsets::VALUE_SCALE, &header.value_scale.to_le_bytes());
    put(
        offsets::SITUATION_COUNT,
        &to_u32(n as u64, "situation count")?.to_le_bytes(),
    );
    put(offsets::N_THETA, &nt.to_le_bytes());
    put(offsets::N_PHI, &np.to_le_bytes());
    put(offsets::MM_PER_PX, &header.mm_per_px.to_le_bytes());
    put(offsets::DATA_OFFSET, &layout.data_offset.to_le_bytes());
    put(offsets::PLANE_STRIDE, &layout.plane_stride.to_le_bytes());
    put(offsets::PLANE_BYTES, &layout.plane_bytes.to_le_bytes());
    put(
        offsets::METADATA_LEN,
        &to_u32(layout.metadata_len, "metadata length")?.to_le_bytes(),
    );
    put(offsets::METADATA, metadata_json);
    let table = usize::try_from(layout.table_offset).map_err(|_| too_big())?;
    for (i, (s, crc)) in header
        .situations
        .situations()
        .iter()
        .zip(plane_crcs)
        .enumerate()
    {
        let e = table + i * SITUATION_ENTRY_LEN as usize;
        use offsets::entry;
        put(e + entry::THETA, &s.theta_deg.to_le_bytes());
        put(e + entry::PHI, &s.phi_deg.to_le_bytes());
        put(e + entry::DIR_X, &s.dir.x.to_le_bytes());
        put(e + entry::DIR_Y, &s.dir.y.to_le_bytes());
        put(e + entry::DIR_Z, &s.dir.z.to_le_bytes());
        put(e + entry::PLANE_CRC, &crc.to_le_bytes());
    }
    let crc_at = header_len - 4;
    let crc = crc32fast::hash(&b[..crc_at]);
    b[crc_at..].copy_from_slice(&crc.to_le_bytes());
    Ok(b)
}

/// Errors reading or writing ABTF files.
#[derive(Debug, thiserror::Error)]
pub enum AbtfError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: not an ABTF file (bad magic)")]
    BadMagic { path: PathBuf },
    #[error("{path}: unsupported ABTF version {version} (this build reads version 1)")]
    UnsupportedVersion { path: PathBuf, version: u32 },
    #[error("{path}: invalid header field {field} = {value}: {why}")]
    InvalidField {
        path: PathBuf,
        field: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("{path}: file is truncated: {why}")]
    Truncated { path: PathBuf, why: String },
    #[error("{path}: header checksum mismatch (stored {stored:08x}, computed {computed:08x})")]
    HeaderChecksum {
        path: PathBuf,
        stored: u32,
        computed: u32,
    },
    #[error(
        "{path}: checksum mismatch in plane {index} (stored {stored:08x}, computed {computed:08x})"
    )]
    PlaneChecksum {
        path: PathBuf,
        index: usize,
        stored: u32,
        computed: u32,
    },
    #[error("plane index {index} out of range (file has {count} planes)")]
    PlaneIndex { index: usize, count: usize },
    #[error("plane {index}: expected {expected} samples, got {got}")]
    PlaneLength {
        index: usize,
        expected: usize,
        got: usize,
    },
    #[error("{path}: plane {index} was never written")]
    MissingPlane { path: PathBuf, index: usize },
    #[error("invalid ABTF header to write: {0}")]
    InvalidHeader(String),
    #[error("{path}: plane {index} is already being written by another thread")]
    PlaneBusy { path: PathBuf, index: usize },
    #[error("{path}: plane {index} cannot be viewed in place: {why}")]
    PlaneView {
        path: PathBuf,
        index: usize,
        why: String,
    },
    #[error("{path}: {why}; nothing is concluded from two versions of a file")]
    Changed { path: PathBuf, why: String },
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::SituationTable;

    #[test]
    fn offsets_match_the_spec() {
        // Pinned to the table in docs/abtf-format.md.
        use offsets::*;
        let got = [
            MAGIC,
            VERSION,
            HEADER_LEN,
            WIDTH,
            HEIGHT,
            CHANNELS,
            SAMPLE_TYPE,
            GRID_FLAG,
            RESERVED_A,
            VALUE_SCALE,
            SITUATION_COUNT,
            N_THETA,
            N_PHI,
            MM_PER_PX,
            DATA_OFFSET,
            PLANE_STRIDE,
            PLANE_BYTES,
            METADATA_LEN,
            RESERVED_B,
            METADATA,
        ];
        let want = [
            0, 8, 12, 16, 20, 24, 28, 29, 30, 32, 36, 40, 44, 48, 56, 64, 72, 80, 84, 88,
        ];
        assert_eq!(got, want);
        assert_eq!(METADATA as u64, FIXED_HEADER_LEN);
        assert_eq!(entry::RESERVED as u64 + 4, SITUATION_ENTRY_LEN);
    }

    #[test]
    fn crc_is_the_ieee_crc32_of_the_spec() {
        // The check value quoted in docs/abtf-format.md.
        assert_eq!(crc32fast::hash(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn sample_codes_round_trip() {
        for t in [
            SampleType::U8,
            SampleType::U16,
            SampleType::F16,
            SampleType::F32,
        ] {
            assert_eq!(SampleType::from_code(t.code()), Some(t), "{}", t.name());
        }
        assert_eq!(SampleType::from_code(4), None);
        assert_eq!(SampleType::from_code(255), None);
    }

    #[test]
    fn small_layout_by_hand() {
        // 3 x 2 x 1 u8, 2 situations, 5 bytes of metadata.
        let l = Layout::compute(3, 2, 1, SampleType::U8, 2, 5).unwrap();
        assert_eq!(l.samples_per_plane, 6);
        assert_eq!(l.plane_bytes, 6);
        assert_eq!(l.plane_stride, 64);
        assert_eq!(l.metadata_offset, 88);
        assert_eq!(l.table_offset, 96, "88 + 5 = 93 rounded up to 8");
        assert_eq!(l.header_crc_offset, 96 + 96);
        assert_eq!(l.header_len, 196);
        assert_eq!(l.data_offset, 256);
        assert_eq!(l.total_len, 256 + 128);
        assert_eq!(l.plane_offset(1), Some(320));
        assert_eq!(l.plane_offset(2), None);
        assert_eq!(l.entry_offset(1), Some(144));
    }

    #[test]
    fn stride_is_aligned_and_exact_when_already_aligned() {
        for (w, h, c, t) in [
            (16u32, 1u32, 1u32, SampleType::U8),
            (7, 3, 3, SampleType::F16),
            (128, 128, 3, SampleType::F32),
            (1, 1, 1, SampleType::U16),
        ] {
            let l = Layout::compute(w, h, c, t, 4, 100).unwrap();
            assert_eq!(l.plane_stride % PLANE_ALIGN, 0, "{w}x{h}x{c} {t:?}");
            assert_eq!(l.data_offset % PLANE_ALIGN, 0);
            assert!(l.plane_stride >= l.plane_bytes);
            assert!(l.plane_stride - l.plane_bytes < PLANE_ALIGN);
        }
        let l = Layout::compute(16, 4, 1, SampleType::U8, 1, 0).unwrap();
        assert_eq!(l.plane_stride, 64, "64 bytes need no padding");
    }

    #[test]
    fn layout_beyond_4_gib() {
        // 480 situations of 2048² RGB f32: 24.2 GB (22.5 GiB), never written.
        let l = Layout::compute(2048, 2048, 3, SampleType::F32, 480, 300).unwrap();
        let plane = 2048u64 * 2048 * 3 * 4;
        assert_eq!(l.plane_bytes, plane);
        assert_eq!(l.plane_stride, plane, "already 64-aligned");
        // 88 + 300 = 388 -> 392; + 480 * 48 + 4 = 23436 -> 23488.
        assert_eq!(l.header_len, 23436);
        assert_eq!(l.data_offset, 23488);
        assert_eq!(l.total_len, 23488 + 24_159_191_040);
        assert!(l.total_len > 5 * (1u64 << 32), "got {}", l.total_len);
        assert_eq!(l.plane_offset(479), Some(l.data_offset + 479 * plane));
        assert!(l.plane_offset(479).unwrap() > u32::MAX as u64);
        // An odd size whose planes need padding, still > 4 GiB.
        let l = Layout::compute(2047, 2047, 3, SampleType::F16, 500, 0).unwrap();
        assert_eq!(l.plane_stride % 64, 0);
        assert_eq!(l.total_len, l.data_offset + 500 * l.plane_stride);
        assert!(l.total_len > 1u64 << 32);
    }

    #[test]
    fn layout_overflow_is_an_error() {
        let e = Layout::compute(u32::MAX, u32::MAX, u32::MAX, SampleType::F32, 1, 0);
        assert!(e.is_err(), "w*h*c overflowed silently: {e:?}");
        let e = Layout::compute(u32::MAX, u32::MAX, 1, SampleType::F32, 1, 0);
        assert_eq!(
            e,
            Err(LayoutOverflow {
                what: "plane bytes"
            })
        );
        let e = Layout::compute(1 << 20, 1 << 20, 4, SampleType::F32, u64::MAX / 1000, 0);
        assert!(e.is_err(), "total length overflowed silently: {e:?}");
        let e = Layout::compute(1, 1, 1, SampleType::U8, u64::MAX / 8, 0);
        assert!(e.is_err(), "table length overflowed silently: {e:?}");
        let e = Layout::compute(1, 1, 1, SampleType::U8, 1, u64::MAX - 10);
        assert!(e.is_err(), "metadata length overflowed silently: {e:?}");
        // Largest dimensions the reader accepts still fit.
        let l = Layout::compute(
            MAX_DIM,
            MAX_DIM,
            MAX_CHANNELS,
            SampleType::F32,
            MAX_SITUATIONS as u64,
            MAX_METADATA_LEN as u64,
        );
        assert!(l.is_ok(), "{l:?}");
    }

    fn header() -> AbtfHeader {
        AbtfHeader {
            width: 4,
            height: 3,
            channels: 1,
            sample_type: SampleType::U16,
            value_scale: 1.0 / 1000.0,
            mm_per_px: 0.1,
            situations: SituationTable::from_grid(&[10.0, 50.0], &[0.0, 180.0]),
            metadata: Metadata::default(),
        }
    }

    #[test]
    fn validate_accepts_a_sane_header_and_names_bad_fields() {
        header().validate().unwrap();
        type Modify = fn(&mut AbtfHeader);
        let cases: Vec<(&str, Modify)> = vec![
            ("width", |h| h.width = 0),
            ("height", |h| h.height = 0),
            ("channels", |h| h.channels = 0),
            ("channels", |h| h.channels = 5),
            ("limit", |h| h.width = MAX_DIM + 1),
            ("mm_per_px", |h| h.mm_per_px = 0.0),
            ("mm_per_px", |h| h.mm_per_px = f64::NAN),
            ("value_scale", |h| h.value_scale = 0.0),
            ("value_scale", |h| h.value_scale = f32::INFINITY),
            (
                "value_scale",
                (|h| {
                    h.sample_type = SampleType::F32;
                    h.value_scale = 2.0;
                }),
            ),
            ("situation count", |h| {
                h.situations = SituationTable::new(vec![])
            }),
            (
                "situation 0",
                (|h| {
                    let mut s = Situation::from_angles(10.0, 0.0);
                    s.dir *= 2.0;
                    h.situations = SituationTable::new(vec![s]);
                }),
            ),
            (
                "situation 0",
                (|h| {
                    let s = Situation::from_angles(f64::NAN, 0.0);
                    h.situations = SituationTable::new(vec![s]);
                }),
            ),
        ];
        for (key, modify) in cases {
            let mut h = header();
            modify(&mut h);
            match h.validate() {
                Err(AbtfError::InvalidHeader(msg)) => {
                    assert!(msg.contains(key), "message {msg:?} should name {key:?}")
                }
                other => panic!("{key}: expected InvalidHeader, got {other:?}"),
            }
        }
    }

    #[test]
    fn encoded_header_has_valid_crc_and_fields() {
        let h = header();
        let json = h.metadata_json().unwrap();
        let l = h.layout(json.len() as u64).unwrap();
        let b = encode_header(&h, &l, &json, &[1, 2, 3, 4]).unwrap();
        assert_eq!(b.len() as u64, l.header_len);
        let crc = u32::from_le_bytes(b[b.len() - 4..].try_into().unwrap());
        assert_eq!(crc, crc32fast::hash(&b[..b.len() - 4]));
        assert_eq!(&b[..8], b"ABTF\r\n\x1a\n");
        assert_eq!(b[offsets::SAMPLE_TYPE], 1);
        assert_eq!(b[offsets::GRID_FLAG], 1);
        let e = l.entry_offset(3).unwrap() as usize + offsets::entry::PLANE_CRC;
        assert_eq!(u32::from_le_bytes(b[e..e + 4].try_into().unwrap()), 4);
    }
}
