//! Memory-mapped, lazy, validating reader.

use super::format::{AbtfError, AbtfHeader};
use std::path::{Path, PathBuf};

/// An opened ABTF file. Planes are read on demand from the mapping.
pub struct AbtfReader {
    path: PathBuf,
    header: AbtfHeader,
}

impl AbtfReader {
    pub fn open(path: &Path) -> Result<Self, AbtfError> {
        let _ = path;
        todo!("abtf reader")
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn header(&self) -> &AbtfHeader {
        &self.header
    }

    /// Decode plane `index` into linear f32 samples (`width*height*channels`),
    /// verifying its checksum.
    pub fn read_plane_f32(&self, index: usize, out: &mut [f32]) -> Result<(), AbtfError> {
        let _ = (index, out);
        todo!("abtf plane")
    }
}
