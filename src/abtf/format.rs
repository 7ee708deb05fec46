//! Header types and the on-disk layout arithmetic (all offsets 64-bit).

use crate::lighting::SituationTable;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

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
}
