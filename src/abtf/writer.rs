//! Atomic writer: planes go to a temporary file beside the target (in any
//! order, from any thread); `finish` writes the header and renames.
//!
//! Why a temporary file and a rename: a reader (or the line software polling
//! the output folder) must never see a half-written ABTF, and a failed or
//! interrupted build must not destroy the previous good file at that path.
//! The temporary lives in the target's directory so the final `rename` stays
//! on one filesystem and is atomic. Planes are written with positional writes
//! (`pwrite`), so parallel workers never share a file cursor; only the
//! bookkeeping of which planes are done, and their checksums, takes a lock.

use super::format::{AbtfError, AbtfHeader, Layout, encode_header};
use super::sample::encode_samples;
use rayon::prelude::*;
use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Samples converted and written per chunk, so a worker holds a bounded
/// buffer (1 MiB of f32) however large a plane is.
const CHUNK_SAMPLES: usize = 1 << 18;

/// Distinguishes temporary files of several writers in one process.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Temporary files of live writers, for [`cleanup_temp_files`].
static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    Empty,
    Writing,
    Done(u32),
}

/// Writes one ABTF file. Create it, call [`write_plane`](Self::write_plane)
/// once per situation (any order, any thread), then [`finish`](Self::finish).
/// Dropping it without `finish` deletes the temporary file and leaves the
/// target path as it was.
pub struct AbtfWriter {
    header: AbtfHeader,
    layout: Layout,
    metadata_json: Vec<u8>,
    samples_per_plane: usize,
    final_path: PathBuf,
    temp_path: PathBuf,
    file: File,
    slots: Mutex<Vec<Slot>>,
    replaced: AtomicU64,
    /// Set once the temporary has been renamed onto the final path.
    committed: bool,
}

/// `.NAME.tmp-PID-N` beside `path`: hidden, and obviously temporary.
fn temp_path_for(path: &Path) -> Result<PathBuf, AbtfError> {
    let name = path.file_name().ok_or_else(|| AbtfError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file path"),
    })?;
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let mut tmp = std::ffi::OsString::from(".");
    tmp.push(name);
    tmp.push(format!(".tmp-{}-{n}", std::process::id()));
    Ok(path.with_file_name(tmp))
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // The lock guards plain bookkeeping that is consistent after every
    // statement, so a panic elsewhere while it was held does not corrupt it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl AbtfWriter {
    /// Validate the header and create the temporary file, sized to the final
    /// length (sparse where the filesystem allows).
    pub fn create(path: &Path, header: AbtfHeader) -> Result<Self, AbtfError> {
        let metadata_json = header.validated_metadata_json()?;
        let layout = header.layout(metadata_json.len() as u64)?;
        let samples_per_plane = usize::try_from(layout.samples_per_plane).map_err(|_| {
            AbtfError::InvalidHeader(format!(
                "{} samples per plane do not fit in memory",
                layout.samples_per_plane
            ))
        })?;
        let temp_path = temp_path_for(path)?;
        // Created and registered under one lock: an interrupt's cleanup
        // either finds it or comes first and keeps the lock until exit.
        let mut pending = lock(&PENDING);
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&temp_path)
            .map_err(|source| AbtfError::Io {
                path: temp_path.clone(),
                source,
            })?;
        pending.push(temp_path.clone());
        drop(pending);
        let n = header.situations.len();
        // From here on Drop removes the temporary on any error.
        let writer = Self {
            header,
            layout,
            metadata_json,
            samples_per_plane,
            final_path: path.to_path_buf(),
            temp_path,
            file,
            slots: Mutex::new(vec![Slot::Empty; n]),
            replaced: AtomicU64::new(0),
            committed: false,
        };
        writer
            .file
            .set_len(layout.total_len)
            .map_err(|source| writer.io_err(source))?;
        Ok(writer)
    }

    pub fn header(&self) -> &AbtfHeader {
        &self.header
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The path the file will have after `finish`.
    pub fn path(&self) -> &Path {
        &self.final_path
    }

    /// The temporary file being written.
    pub fn temp_path(&self) -> &Path {
        &self.temp_path
    }

    /// Non-finite input samples replaced so far (see `docs/abtf-format.md`).
    pub fn nonfinite_replaced(&self) -> u64 {
        self.replaced.load(Ordering::Relaxed)
    }

    fn io_err(&self, source: std::io::Error) -> AbtfError {
        AbtfError::Io {
            path: self.temp_path.clone(),
            source,
        }
    }

    /// Write plane `index` from linear f32 samples (`width*height*channels`,
    /// rows top to bottom, channels interleaved); callable from many threads.
    /// Writing a plane again replaces it; writing the same plane from two
    /// threads at once is refused with [`AbtfError::PlaneBusy`].
    pub fn write_plane(&self, index: usize, data: &[f32]) -> Result<(), AbtfError> {
        let count = self.header.situations.len();
        if index >= count {
            return Err(AbtfError::PlaneIndex { index, count });
        }
        if data.len() != self.samples_per_plane {
            return Err(AbtfError::PlaneLength {
                index,
                expected: self.samples_per_plane,
                got: data.len(),
            });
        }
        {
            let mut slots = lock(&self.slots);
            if slots[index] == Slot::Writing {
                return Err(AbtfError::PlaneBusy {
                    path: self.final_path.clone(),
                    index,
                });
            }
            slots[index] = Slot::Writing;
        }
        let result = self.write_plane_bytes(index, data);
        let mut slots = lock(&self.slots);
        match result {
            Ok(crc) => {
                slots[index] = Slot::Done(crc);
                Ok(())
            }
            Err(e) => {
                slots[index] = Slot::Empty;
                Err(e)
            }
        }
    }

    /// Convert and write in bounded chunks; returns the plane CRC.
    fn write_plane_bytes(&self, index: usize, data: &[f32]) -> Result<u32, AbtfError> {
        let t = self.header.sample_type;
        let size = t.size_bytes();
        let mut offset = self
            .layout
            .plane_offset(index as u64)
            .ok_or(AbtfError::PlaneIndex {
                index,
                count: self.header.situations.len(),
            })?;
        let mut crc = crc32fast::Hasher::new();
        let mut buf = vec![0u8; CHUNK_SAMPLES.min(data.len()) * size];
        let mut replaced = 0;
        for chunk in data.chunks(CHUNK_SAMPLES) {
            let bytes = &mut buf[..chunk.len() * size];
            replaced += encode_samples(t, self.header.value_scale, chunk, bytes);
            crc.update(bytes);
            self.file
                .write_all_at(bytes, offset)
                .map_err(|e| self.io_err(e))?;
            offset += bytes.len() as u64;
        }
        self.replaced.fetch_add(replaced, Ordering::Relaxed);
        Ok(crc.finalize())
    }

    /// Write the header and checksums, sync, and rename into place (then sync
    /// the directory so the rename itself is durable). Fails with
    /// [`AbtfError::MissingPlane`] naming the first plane never written; the
    /// target path is then untouched and the temporary removed. An error
    /// syncing the directory is reported even though the file is in place.
    pub fn finish(mut self) -> Result<(), AbtfError> {
        let crcs = {
            let slots = lock(&self.slots);
            let mut crcs = Vec::with_capacity(slots.len());
            for (index, slot) in slots.iter().enumerate() {
                match slot {
                    Slot::Done(crc) => crcs.push(*crc),
                    Slot::Empty | Slot::Writing => {
                        return Err(AbtfError::MissingPlane {
                            path: self.final_path.clone(),
                            index,
                        });
                    }
                }
            }
            crcs
        };
        let header = encode_header(&self.header, &self.layout, &self.metadata_json, &crcs)?;
        self.file
            .write_all_at(&header, 0)
            .map_err(|e| self.io_err(e))?;
        self.file.sync_all().map_err(|e| self.io_err(e))?;
        std::fs::rename(&self.temp_path, &self.final_path).map_err(|source| AbtfError::Io {
            path: self.final_path.clone(),
            source,
        })?;
        self.committed = true;
        unregister(&self.temp_path);
        let dir = match self.final_path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(|source| AbtfError::Io {
                path: dir.to_path_buf(),
                source,
            })
    }
}

impl Drop for AbtfWriter {
    fn drop(&mut self) {
        if !self.committed {
            // Best effort: the file may already be gone (cleanup_temp_files).
            let _ = std::fs::remove_file(&self.temp_path);
            unregister(&self.temp_path);
        }
    }
}

fn unregister(path: &Path) {
    lock(&PENDING).retain(|p| p != path);
}

/// Delete the temporary files of every writer still alive in this process
/// and return how many were removed. For an interrupt handler (Ctrl-C) that
/// is about to exit without unwinding: writers still running afterwards fail
/// on `finish` and never touch their target paths, and the registry stays
/// locked until the process exits, so no writer creates a new temporary
/// after the cleanup (`AbtfWriter::create` creates under that lock).
pub fn cleanup_temp_files() -> usize {
    let mut pending = lock(&PENDING);
    let removed = pending
        .drain(..)
        .filter(|p| std::fs::remove_file(p).is_ok())
        .count();
    std::mem::forget(pending);
    removed
}

/// Remove (and forget) the pending temporaries `which` selects.
#[cfg(test)]
fn remove_pending(which: impl Fn(&Path) -> bool) -> usize {
    let mut removed = Vec::new();
    lock(&PENDING).retain(|p| {
        let take = which(p);
        if take {
            removed.push(p.clone());
        }
        !take
    });
    removed
        .iter()
        .filter(|p| std::fs::remove_file(p).is_ok())
        .count()
}

/// Write a whole ABTF from one f32 plane per situation, in table order
/// (planes are converted and written in parallel).
pub fn write_abtf(path: &Path, header: AbtfHeader, planes: &[Vec<f32>]) -> Result<(), AbtfError> {
    let count = header.situations.len();
    if planes.len() > count {
        return Err(AbtfError::PlaneIndex {
            index: count,
            count,
        });
    }
    let writer = AbtfWriter::create(path, header)?;
    planes
        .par_iter()
        .enumerate()
        .try_for_each(|(i, p)| writer.write_plane(i, p))?;
    writer.finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abtf::{AbtfReader, Metadata, SampleType};
    use crate::lighting::SituationTable;

    fn header(n_phi: usize) -> AbtfHeader {
        let phis: Vec<f64> = (0..n_phi)
            .map(|i| i as f64 * 360.0 / n_phi as f64)
            .collect();
        AbtfHeader {
            width: 8,
            height: 5,
            channels: 3,
            sample_type: SampleType::F32,
            value_scale: 1.0,
            mm_per_px: 0.05,
            situations: SituationTable::from_grid(&[15.0, 45.0, 75.0], &phis),
            metadata: Metadata {
                part_id: "W-1".into(),
                ..Metadata::default()
            },
        }
    }

    fn plane(h: &AbtfHeader, i: usize) -> Vec<f32> {
        let n = (h.width * h.height * h.channels) as usize;
        (0..n).map(|k| (i * 1000 + k) as f32 * 0.25).collect()
    }

    fn dir_entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn temp_name_is_hidden_and_beside_the_target() {
        let p = temp_path_for(Path::new("/data/out/part.abtf")).unwrap();
        let name = p.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(p.parent(), Some(Path::new("/data/out")));
        let prefix = format!(".part.abtf.tmp-{}-", std::process::id());
        assert!(name.starts_with(&prefix), "{name}");
        assert!(temp_path_for(Path::new("/")).is_err());
    }

    #[test]
    fn out_of_order_parallel_writes_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(8);
        let n = h.situations.len();
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        assert!(w.temp_path().exists());
        // Reverse order, spread over rayon threads.
        (0..n)
            .into_par_iter()
            .rev()
            .for_each(|i| w.write_plane(i, &plane(&h, i)).unwrap());
        assert!(!path.exists(), "final file must not appear before finish");
        w.finish().unwrap();
        assert_eq!(dir_entries(dir.path()), ["p.abtf"], "temp file left behind");
        let r = AbtfReader::open(&path).unwrap();
        for i in 0..n {
            assert_eq!(r.plane_f32(i).unwrap(), plane(&h, i), "plane {i}");
        }
    }

    #[test]
    fn rewriting_a_plane_replaces_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(1);
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        for i in 0..3 {
            w.write_plane(i, &plane(&h, 7)).unwrap();
        }
        w.write_plane(1, &plane(&h, 1)).unwrap();
        w.finish().unwrap();
        let r = AbtfReader::open(&path).unwrap();
        assert_eq!(r.plane_f32(1).unwrap(), plane(&h, 1));
        assert_eq!(r.plane_f32(2).unwrap(), plane(&h, 7));
    }

    #[test]
    fn dropped_writer_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(2);
        {
            let w = AbtfWriter::create(&path, h.clone()).unwrap();
            w.write_plane(0, &plane(&h, 0)).unwrap();
            assert_eq!(dir_entries(dir.path()).len(), 1, "temp file exists");
        }
        assert!(
            dir_entries(dir.path()).is_empty(),
            "{:?}",
            dir_entries(dir.path())
        );
    }

    #[test]
    fn panic_while_writing_removes_temp() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(2);
        let r = std::panic::catch_unwind(|| {
            let w = AbtfWriter::create(&path, h.clone()).unwrap();
            w.write_plane(0, &plane(&h, 0)).unwrap();
            panic!("worker failed");
        });
        assert!(r.is_err());
        assert!(
            dir_entries(dir.path()).is_empty(),
            "{:?}",
            dir_entries(dir.path())
        );
    }

    #[test]
    fn missing_plane_fails_and_keeps_existing_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        std::fs::write(&path, b"previous good file").unwrap();
        let h = header(2);
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        for i in [0, 1, 2, 4, 5] {
            w.write_plane(i, &plane(&h, i)).unwrap();
        }
        match w.finish() {
            Err(AbtfError::MissingPlane { index, .. }) => assert_eq!(index, 3),
            other => panic!("expected MissingPlane for plane 3, got {other:?}"),
        }
        assert_eq!(dir_entries(dir.path()), ["p.abtf"]);
        assert_eq!(std::fs::read(&path).unwrap(), b"previous good file");
    }

    #[test]
    fn missing_plane_leaves_no_final_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let w = AbtfWriter::create(&path, header(1)).unwrap();
        assert!(matches!(
            w.finish(),
            Err(AbtfError::MissingPlane { index: 0, .. })
        ));
        assert!(dir_entries(dir.path()).is_empty());
    }

    #[test]
    fn bad_plane_arguments_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(1);
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        assert!(matches!(
            w.write_plane(3, &plane(&h, 0)),
            Err(AbtfError::PlaneIndex { index: 3, count: 3 })
        ));
        assert!(matches!(
            w.write_plane(0, &[1.0; 7]),
            Err(AbtfError::PlaneLength {
                index: 0,
                expected: 120,
                got: 7
            })
        ));
        // A failed argument check does not count as written.
        assert!(matches!(w.finish(), Err(AbtfError::MissingPlane { .. })));
    }

    #[test]
    fn invalid_header_creates_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let mut h = header(1);
        h.width = 0;
        let r = AbtfWriter::create(&dir.path().join("p.abtf"), h);
        assert!(matches!(r, Err(AbtfError::InvalidHeader(_))));
        assert!(dir_entries(dir.path()).is_empty());
    }

    #[test]
    fn non_finite_samples_are_counted_and_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(1);
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        let mut p = plane(&h, 0);
        p[5] = f32::NAN;
        p[6] = f32::INFINITY;
        w.write_plane(0, &p).unwrap();
        w.write_plane(1, &plane(&h, 1)).unwrap();
        w.write_plane(2, &plane(&h, 2)).unwrap();
        assert_eq!(w.nonfinite_replaced(), 2);
        w.finish().unwrap();
        let got = AbtfReader::open(&path).unwrap().plane_f32(0).unwrap();
        assert_eq!((got[5], got[6]), (0.0, f32::MAX));
        assert!(got.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn write_abtf_rejects_extra_planes_and_missing_ones() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(1);
        let planes: Vec<Vec<f32>> = (0..4).map(|i| plane(&h, i)).collect();
        assert!(matches!(
            write_abtf(&path, h.clone(), &planes),
            Err(AbtfError::PlaneIndex { .. })
        ));
        assert!(matches!(
            write_abtf(&path, h.clone(), &planes[..2]),
            Err(AbtfError::MissingPlane { index: 2, .. })
        ));
        assert!(dir_entries(dir.path()).is_empty());
        write_abtf(&path, h, &planes[..3]).unwrap();
        assert_eq!(dir_entries(dir.path()), ["p.abtf"]);
    }

    #[test]
    fn cleanup_removes_live_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.abtf");
        let h = header(1);
        let w = AbtfWriter::create(&path, h.clone()).unwrap();
        let tmp = w.temp_path().to_path_buf();
        // Other tests run concurrently and own pending files too, so remove
        // only ours, through the same path `cleanup_temp_files` takes.
        assert_eq!(remove_pending(|p| p == tmp), 1);
        assert!(!tmp.exists());
        for i in 0..3 {
            w.write_plane(i, &plane(&h, i)).unwrap();
        }
        assert!(w.finish().is_err(), "finish after cleanup must fail");
        assert!(!path.exists());
    }
}
