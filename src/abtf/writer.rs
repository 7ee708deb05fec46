//! Atomic writer: planes go to a temporary file beside the target (in any
//! order, from any thread); `finish` writes the header and renames.

use super::format::{AbtfError, AbtfHeader};
use std::path::Path;

pub struct AbtfWriter {
    header: AbtfHeader,
}

impl AbtfWriter {
    pub fn create(path: &Path, header: AbtfHeader) -> Result<Self, AbtfError> {
        let _ = (path, header);
        todo!("abtf writer")
    }

    pub fn header(&self) -> &AbtfHeader {
        &self.header
    }

    /// Write plane `index` from linear f32 samples; callable from many threads.
    pub fn write_plane(&self, index: usize, data: &[f32]) -> Result<(), AbtfError> {
        let _ = (index, data);
        todo!("abtf write plane")
    }

    /// Write the header and checksums, sync, and rename into place.
    pub fn finish(self) -> Result<(), AbtfError> {
        todo!("abtf finish")
    }
}
