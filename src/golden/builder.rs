//! Building and extending a golden model: registration, streaming warped
//! accumulation, atomic commit.
//!
//! Shape of the work, and why: a golden model of hundreds of parts with
//! hundreds of situations each is far larger than memory, but every output
//! plane depends only on the same plane of every part. So the build first
//! does what needs whole parts (one registration image per part, a streamed
//! pass; registration of every part to the first), then rayon workers take
//! one situation at a time, read that plane of each part from its memory
//! mapping, warp it into the golden frame and fold it into f64 Welford
//! accumulators, and hand the finished mean and M2 planes to the positional
//! ABTF writers. Peak memory is about threads × (a few planes); the parts
//! themselves are only mapped.
//!
//! Azimuth compensation (`GoldenOptions::azimuth`, off by default, see
//! `docs/golden-format.md` for the measurements): a part turned by ψ
//! relative to the reference then accumulates, for golden situation φ, its
//! planes of the same θ ring interpolated at φ − ψ (`inspect::planes`),
//! decoded per part and situation without a cache, so the memory stays a
//! few planes per worker.
//!
//! Validity is per pixel: a golden pixel whose source position in a part
//! falls outside that part's image is not accumulated for that part, so the
//! count is a per-pixel plane, not one number. The reference part covers
//! every golden pixel, so every count is at least 1, except where parts
//! hold non-finite stored values (an ABTF from another tool or a corrupted
//! one: this crate's writer never stores them). Those are read as NaN, never
//! as readings (the reader's `read_plane_f32` would make a NaN a 0 and +∞
//! `f32::MAX`), and a part's pixel that holds one in any situation is left
//! out for that part at every golden pixel its warp reaches, in every
//! situation, so the one count per pixel stays exact. A golden pixel that no
//! part covers has count 0 and mean 0, which `compare` leaves unscored
//! (dark).
//!
//! Atomicity: everything is written into `.NAME.tmp-PID-N` beside the target
//! and only a complete, synced folder is moved into place (a rename for a new
//! model, an atomic exchange for an extension; see `docs/golden-format.md`).
//! Any failure, or a cancel, removes the temporary folder, so the target is
//! either untouched or complete.

use super::calibration;
use super::model::{
    COHERENT_FILE, COUNT_FILE, FORMAT, FORMAT_VERSION, GoldenInfo, GoldenModel, GoldenPart,
    INFO_FILE, M2_FILE, MEAN_FILE, MEAN_LO_FILE, PartTransform, REFERENCE_FILE, SPREAD_FILE,
};
use super::noise::storage_step_of;
use super::noise_fit::{self, NoiseFit, NoiseSamples};
use super::welford;
use super::{GoldenError, GoldenOptions, GoldenProgress, GoldenReport, io_err};
use crate::abtf::{AbtfHeader, AbtfReader, AbtfWriter, Metadata, SampleType};
use crate::build::AcquisitionRecord;
use crate::image_buf::ImageF32;
use crate::inspect::coherent::{CoherentAccum, CoherentNull, CoherentStat};
use crate::inspect::deviation::{PixelAccum, ScoreLimits, SpreadModel, misregistration_variance};
use crate::inspect::planes::{
    AzimuthBlend, PlaneView, RegistrationImage, blend_decoded, registration_image_checked_with,
};
use crate::inspect::{RegistrationResult, Rigid, register_with_angular, warp_rigid_into};
use crate::lighting::{Situation, SituationTable};
use crate::profile::{InspectionSettings, Profile};
use rayon::prelude::*;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

/// Situations of two parts are the same when θ and φ agree within this
/// (degrees), the tolerance of the ABTF situation table.
const ANGLE_TOL_DEG: f64 = 1e-6;
/// Relative tolerance on the pixel pitch of two parts.
const MM_PER_PX_REL_TOL: f64 = 1e-6;

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Mean over situations of the channel mean: the image parts are registered
/// with. Averaging all lighting situations cancels most of the direction-
/// dependent shading and keeps the part's texture and shape, which stay put
/// with the part; computed in f64 over a streamed pass (one plane per worker
/// in memory).
pub fn registration_image(reader: &AbtfReader) -> Result<ImageF32, GoldenError> {
    let h = reader.header();
    let (width, height, ch) = (h.width, h.height, h.channels as usize);
    let pixels = width as usize * height as usize;
    let spp = reader.samples_per_plane();
    let n = reader.plane_count();
    let sum = (0..n)
        .into_par_iter()
        .try_fold(
            || (vec![0f64; pixels], vec![0f32; spp]),
            |(mut acc, mut buf), i| {
                reader.read_plane_f32(i, &mut buf)?;
                for (a, px) in acc.iter_mut().zip(buf.chunks_exact(ch)) {
                    *a += px.iter().map(|&v| f64::from(v)).sum::<f64>();
                }
                Ok::<_, GoldenError>((acc, buf))
            },
        )
        .map(|r| r.map(|(acc, _)| acc))
        .try_reduce(
            || vec![0f64; pixels],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                Ok(a)
            },
        )?;
    let scale = 1.0 / (n as f64 * ch as f64);
    Ok(ImageF32 {
        width,
        height,
        channels: 1,
        data: sum.iter().map(|&s| (s * scale) as f32).collect(),
    })
}

/// The registration image of `kind` of a part
/// ([`crate::inspect::planes::registration_image_checked_with`]: non-finite
/// values left out, deterministic): what a build registers parts on and
/// what `compare` computes for a sample of a model of that kind.
pub fn registration_image_of(
    reader: &AbtfReader,
    kind: RegistrationImage,
) -> Result<ImageF32, GoldenError> {
    Ok(crate::inspect::planes::registration_image_checked_with(reader, kind)?.0)
}

/// Smallest difference between two angles in degrees, wrapping at 360.
fn angle_diff_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// Check that a part (`header` of `path`) can join a model whose frame is
/// described by `reference` (of `reference_path`). Names what differs.
pub(crate) fn check_compatible(
    reference: &AbtfHeader,
    reference_path: &Path,
    header: &AbtfHeader,
    path: &Path,
) -> Result<(), GoldenError> {
    let differs = |what: String| {
        Err(GoldenError::Incompatible {
            path: path.to_path_buf(),
            reference: reference_path.to_path_buf(),
            what,
        })
    };
    if (header.width, header.height) != (reference.width, reference.height) {
        return differs(format!(
            "size {}x{} pixels, the reference has {}x{}",
            header.width, header.height, reference.width, reference.height
        ));
    }
    if header.channels != reference.channels {
        return differs(format!(
            "{} channels, the reference has {}",
            header.channels, reference.channels
        ));
    }
    let (a, b) = (
        header.situations.situations(),
        reference.situations.situations(),
    );
    if a.len() != b.len() {
        return differs(format!(
            "{} lighting situations, the reference has {}",
            a.len(),
            b.len()
        ));
    }
    for (i, (s, r)) in a.iter().zip(b).enumerate() {
        if (s.theta_deg - r.theta_deg).abs() > ANGLE_TOL_DEG
            || angle_diff_deg(s.phi_deg, r.phi_deg) > ANGLE_TOL_DEG
        {
            return differs(format!(
                "situation {i} is (theta {}, phi {}) deg, the reference has (theta {}, phi {}) deg",
                s.theta_deg, s.phi_deg, r.theta_deg, r.phi_deg
            ));
        }
    }
    if (header.mm_per_px - reference.mm_per_px).abs() > MM_PER_PX_REL_TOL * reference.mm_per_px {
        return differs(format!(
            "pixel pitch {} mm, the reference has {} mm",
            header.mm_per_px, reference.mm_per_px
        ));
    }
    if header.metadata.profile != reference.metadata.profile {
        return differs(format!(
            "profile `{}`, the reference has `{}`",
            header.metadata.profile, reference.metadata.profile
        ));
    }
    Ok(())
}

/// A temporary folder removed on drop unless `keep` is set.
struct TempDir {
    path: PathBuf,
    keep: bool,
}

impl TempDir {
    /// `.NAME.tmp-PID-N` beside `target`.
    fn beside(target: &Path) -> Result<Self, GoldenError> {
        let name = target.file_name().ok_or_else(|| {
            io_err(
                target,
                std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a folder name"),
            )
        })?;
        let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let mut tmp = std::ffi::OsString::from(".");
        tmp.push(name);
        tmp.push(format!(".tmp-{}-{n}", std::process::id()));
        let path = target.with_file_name(tmp);
        // An interrupt removes it (`fsutil::install_signal_cleanup`).
        crate::fsutil::create_registered(&path, |p| std::fs::create_dir(p))
            .map_err(|e| io_err(&path, e))?;
        Ok(Self { path, keep: false })
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if !self.keep {
            // Best effort: nothing else can be done about a failing cleanup.
            let _ = std::fs::remove_dir_all(&self.path);
        }
        crate::fsutil::unregister_temp(&self.path);
    }
}

/// The folder holding `path` ("." for a bare name).
fn parent_of(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

fn sync_dir(dir: &Path) -> Result<(), GoldenError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| io_err(dir, e))
}

/// Write `bytes` to `path` and sync it.
fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), GoldenError> {
    use std::io::Write;
    let mut f = File::create(path).map_err(|e| io_err(path, e))?;
    f.write_all(bytes).map_err(|e| io_err(path, e))?;
    f.sync_all().map_err(|e| io_err(path, e))
}

/// Atomically exchange two paths (Linux `renameat2(RENAME_EXCHANGE)`).
/// `Ok(false)` when the platform or filesystem cannot do it.
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<bool> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let to_c = |p: &Path| {
        CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (ca, cb) = (to_c(a)?, to_c(b)?);
    // SAFETY: both pointers are valid NUL-terminated strings that outlive the
    // call; renameat2 only reads them.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        return Ok(true);
    }
    let e = std::io::Error::last_os_error();
    match e.raw_os_error() {
        Some(libc::EINVAL) | Some(libc::ENOSYS) | Some(libc::EOPNOTSUPP) => Ok(false),
        _ => Err(e),
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(_a: &Path, _b: &Path) -> std::io::Result<bool> {
    Ok(false)
}

/// Put the complete model in `tmp` at `target`, replacing the model there.
/// Preferred: one atomic exchange, after which `tmp` holds the old model
/// (removed when the guard drops). Fallback: `target` → `.NAME.old-PID-N`,
/// `tmp` → `target`, remove the old folder; between the two renames
/// `target` is missing and [`GoldenModel::open`] names the old folder.
fn commit_replace(tmp: &mut TempDir, target: &Path) -> Result<(), GoldenError> {
    commit_replace_with(tmp, target, true)
}

/// [`commit_replace`], the exchange only tried when `try_exchange`.
fn commit_replace_with(
    tmp: &mut TempDir,
    target: &Path,
    try_exchange: bool,
) -> Result<(), GoldenError> {
    let parent = parent_of(target);
    if try_exchange && exchange(&tmp.path, target).map_err(|e| io_err(target, e))? {
        sync_dir(parent)?;
        return Ok(());
    }
    let mut old = std::ffi::OsString::from(".");
    old.push(target.file_name().unwrap_or_default());
    old.push(format!(
        ".old-{}-{}",
        std::process::id(),
        TEMP_COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let old = target.with_file_name(old);
    std::fs::rename(target, &old).map_err(|e| io_err(target, e))?;
    if let Err(e) = std::fs::rename(&tmp.path, target) {
        // Put the old model back; if that fails too, `open` names it.
        let _ = std::fs::rename(&old, target);
        return Err(io_err(target, e));
    }
    tmp.keep = true;
    sync_dir(parent)?;
    std::fs::remove_dir_all(&old).map_err(|e| io_err(&old, e))
}

/// Move the complete model in `tmp` to `target`, which must not exist.
fn commit_new(tmp: &mut TempDir, target: &Path) -> Result<(), GoldenError> {
    if target.exists() {
        return Err(GoldenError::Exists {
            path: target.to_path_buf(),
        });
    }
    std::fs::rename(&tmp.path, target).map_err(|e| io_err(target, e))?;
    tmp.keep = true;
    sync_dir(parent_of(target))
}

/// The part as the builder uses it.
struct PartInput {
    path: PathBuf,
    reader: AbtfReader,
}

/// A 1-plane, 1-channel f32 ABTF header for the count and reference images.
fn single_plane_header(frame: &AbtfHeader, metadata: Metadata) -> AbtfHeader {
    AbtfHeader {
        width: frame.width,
        height: frame.height,
        channels: 1,
        sample_type: SampleType::F32,
        value_scale: 1.0,
        mm_per_px: frame.mm_per_px,
        situations: SituationTable::new(vec![Situation::from_angles(0.0, 0.0)]),
        metadata,
    }
}

fn metadata_for(role: &str, frame: &AbtfHeader, part_count: usize, now: &str) -> Metadata {
    let mut extra = serde_json::Map::new();
    extra.insert("golden_role".into(), role.into());
    extra.insert("golden_part_count".into(), part_count.into());
    Metadata {
        part_id: format!("golden-{role}"),
        profile: frame.metadata.profile.clone(),
        created_utc: now.to_string(),
        rig: "golden".into(),
        extra,
    }
}

fn write_single(path: &Path, header: AbtfHeader, data: Vec<f32>) -> Result<(), GoldenError> {
    let w = AbtfWriter::create(path, header)?;
    w.write_plane(0, &data)?;
    Ok(w.finish()?)
}

/// The absolute form of `p` when it can be resolved, else `p` as given.
fn display_path(p: &Path) -> String {
    std::fs::canonicalize(p)
        .unwrap_or_else(|_| p.to_path_buf())
        .to_string_lossy()
        .into_owned()
}

/// Per-worker buffers of the accumulation, one situation at a time.
struct Work {
    bufs: PlaneBufs,
    mean: Vec<f64>,
    m2: Vec<f64>,
    n: Vec<u32>,
    out_mean: Vec<f32>,
    out_lo: Vec<f32>,
    out_m2: Vec<f32>,
    out_spread: Vec<f32>,
    /// The misregistration variance of the plane.
    extra: Vec<f32>,
    /// The spread model's summed-area table.
    table: Vec<f64>,
    /// Scratch of the plane's sensitivity.
    ratios: Vec<f32>,
    /// Leave-one-out statistics, spread and scores of one part.
    loo_mean: Vec<f32>,
    loo_m2: Vec<f32>,
    loo_spread: Vec<f32>,
    loo_z: Vec<(u32, f32)>,
}

impl Work {
    fn new(frame: &AbtfHeader) -> Self {
        let pixels = frame.width as usize * frame.height as usize;
        let spp = pixels * frame.channels as usize;
        Self {
            bufs: PlaneBufs::new(frame),
            mean: vec![0.0; spp],
            m2: vec![0.0; spp],
            n: vec![0; pixels],
            out_mean: vec![0.0; spp],
            out_lo: vec![0.0; spp],
            out_spread: vec![0.0; spp],
            extra: Vec::new(),
            table: Vec::new(),
            ratios: Vec::new(),
            out_m2: vec![0.0; spp],
            loo_mean: Vec::new(),
            loo_m2: Vec::new(),
            loo_spread: Vec::new(),
            loo_z: Vec::new(),
        }
    }
}

/// One Welford step per channel for every golden pixel of `plane` (golden
/// frame, `ch` channels) that `valid` admits (all when `None`).
fn fold_plane(
    plane: &[f32],
    valid: Option<&[bool]>,
    ch: usize,
    mean: &mut [f64],
    m2: &mut [f64],
    n: &mut [u32],
) {
    for (p, src) in plane.chunks_exact(ch).enumerate() {
        if valid.is_some_and(|v| !v[p]) {
            continue;
        }
        n[p] += 1;
        let count = n[p];
        for (c, &x) in src.iter().enumerate() {
            let k = p * ch + c;
            welford::push(&mut mean[k], &mut m2[k], count, f64::from(x));
        }
    }
}

/// The pixels of a part (its own frame) that hold a non-finite stored
/// value in some situation or channel, from the non-finite counts per plane
/// of its registration image: `None` (no scan) when there are none; else
/// only the planes that hold some are decoded again.
fn nonfinite_pixels(
    reader: &AbtfReader,
    bad_per_plane: &[u64],
) -> Result<Option<Vec<bool>>, GoldenError> {
    if bad_per_plane.iter().all(|&b| b == 0) {
        return Ok(None);
    }
    let ch = reader.header().channels as usize;
    let mut bad = vec![false; reader.header().width as usize * reader.header().height as usize];
    let mut buf = vec![0f32; reader.samples_per_plane()];
    for (i, _) in bad_per_plane.iter().enumerate().filter(|(_, b)| **b > 0) {
        PlaneView::open(reader, i)?.decode_into(&mut buf);
        for (b, px) in bad.iter_mut().zip(buf.chunks_exact(ch)) {
            *b |= px.iter().any(|v| !v.is_finite());
        }
    }
    Ok(Some(bad))
}

/// How a part reaches the golden frame: `None` for the reference part of a
/// new model (identity, no resampling), else the registration result and,
/// when the azimuth is compensated (`GoldenOptions::azimuth`, off by
/// default), the blend of its planes over φ that gives each golden situation
/// (see `inspect::planes`).
struct Placement {
    rigid: Option<Rigid>,
    result: Option<RegistrationResult>,
    blend: Option<AzimuthBlend>,
    /// The part's pixels (its own frame) holding a non-finite stored value
    /// in some situation or channel; `None` when it holds none (every part
    /// this crate wrote).
    nonfinite: Option<Vec<bool>>,
}

impl Placement {
    fn transform(&self) -> PartTransform {
        self.rigid.map(PartTransform::from).unwrap_or_default()
    }
}

/// Values at or below zero in more than this fraction of the parts' values
/// are reported as clipped blacks.
const CLIPPED_BLACK_WARN: f64 = 0.005;
/// A part whose median per-situation gain against the reference lies
/// beyond this factor (or its inverse) is named in a warning.
const BRIGHTNESS_WARN: f64 = 1.15;
/// The inspection defaults of a model built without settings.
fn default_inspection() -> InspectionSettings {
    Profile::from_toml_str(
        "[rig]\narc_radius_mm = 200.0\ncamera_px = [8, 8]\nmm_per_px = 1.0\nled_theta_deg = [45.0]\nrotary_deg = [0.0]\n",
        Path::new("defaults.toml"),
    )
    .map(|p| p.inspection)
    .unwrap_or_else(|e| unreachable!("the built-in defaults parse: {e}"))
}

fn clipped_black_warning(frac: f64) -> String {
    format!(
        "clipped blacks: {:.1} % of the golden parts' values are at or below zero (the black level clips dark pixels, or it is set too high); their noise cannot be measured, so dark situations are judged against the fitted floor only; declare black_level in capture.toml or raise the camera's offset",
        100.0 * frac
    )
}

/// Per plane its θ ring index (grid tables), and the number of rings;
/// scattered tables are one ring.
fn ring_index(table: &SituationTable) -> (Vec<usize>, usize) {
    match table.grid() {
        Some(g) => {
            let rings = g.thetas_deg.len();
            let ring = table
                .situations()
                .iter()
                .map(|s| {
                    g.thetas_deg
                        .iter()
                        .enumerate()
                        .min_by(|a, b| {
                            (a.1 - s.theta_deg)
                                .abs()
                                .total_cmp(&(b.1 - s.theta_deg).abs())
                        })
                        .map_or(0, |(k, _)| k)
                })
                .collect();
            (ring, rings)
        }
        None => (vec![0; table.len()], 1),
    }
}

/// Warnings about a fit: clipped blacks, values above full scale, θ rings
/// whose noise says their exposure differs from what the capture declared.
fn check_noise_fit(fit: &mut NoiseFit, record: Option<&AcquisitionRecord>) {
    if fit.black_clipped_fraction > CLIPPED_BLACK_WARN {
        fit.warnings
            .push(clipped_black_warning(fit.black_clipped_fraction));
    }
    if fit.max_reading > 1.05 {
        fit.warnings.push(format!(
            "readings up to {:.2} × full scale: the exposure_s or intensity columns do not map the images' full scale to 1 (or the images are float); saturation is judged at full scale",
            fit.max_reading
        ));
    }
    // The per-ring ratios (`ring_ratio`) and the fit's residual are kept
    // in golden.json for diagnosis, not warned about: on textured and
    // specular parts the lower envelope of the variance differs between
    // rings by the texture, not by the exposure (a × 3 spread on the
    // default virtual rig with one exposure), so a warning would cry wolf.
    let _ = record;
}

/// Count the values at or below zero and the largest reading of one part
/// plane (golden frame) into `samples`.
fn count_values(
    values: &[f32],
    valid: Option<&[bool]>,
    ch: usize,
    gain: impl Fn(usize) -> f64,
    samples: &mut NoiseSamples,
) {
    let inv: Vec<f64> = (0..ch).map(|c| 1.0 / gain(c)).collect();
    for (p, px) in values.chunks_exact(ch).enumerate() {
        if valid.is_some_and(|v| !v[p]) {
            continue;
        }
        for (c, &x) in px.iter().enumerate() {
            if !x.is_finite() {
                continue;
            }
            samples.values += 1;
            if x <= 0.0 {
                samples.nonpositive += 1;
            }
            samples.max_reading = samples.max_reading.max(f64::from(x) * inv[c]);
        }
    }
}

/// Buffers of one part plane on its way into the golden frame.
struct PlaneBufs {
    /// The plane in the part's frame (blended over φ for a part with
    /// azimuth compensation).
    img: ImageF32,
    /// Decoded planes while blending.
    scratch: Vec<Vec<f32>>,
    /// The same plane warped into the golden frame, and where it is valid.
    warped: ImageF32,
    valid: Vec<bool>,
    /// Every pixel valid (a reference part without non-finite values).
    all_true: Vec<bool>,
    /// What part planes are gain-normalized to: the reference part's plane
    /// (a new model) or the model's mean (an extension).
    reference: Vec<f32>,
    gain_scratch: Vec<f32>,
    /// The gain the last part plane was normalized by (1: not normalized).
    last_gain: f64,
}

impl PlaneBufs {
    fn new(frame: &AbtfHeader) -> Self {
        let pixels = frame.width as usize * frame.height as usize;
        let spp = pixels * frame.channels as usize;
        Self {
            img: ImageF32::new(frame.width, frame.height, frame.channels),
            scratch: Vec::new(),
            warped: ImageF32::new(frame.width, frame.height, frame.channels),
            valid: vec![false; pixels],
            all_true: vec![true; pixels],
            reference: vec![0.0; spp],
            gain_scratch: Vec::new(),
            last_gain: 1.0,
        }
    }
}

/// The parts of a build and how each reaches the golden frame.
struct PartSource<'a> {
    inputs: &'a [PartInput],
    placements: &'a [Placement],
    masks: &'a [Option<Vec<bool>>],
    resample: crate::profile::Resample,
    prior: Option<&'a GoldenModel>,
    /// Normalize part planes to the reference (`GoldenOptions::normalize_gain`).
    normalize_gain: bool,
    /// Per plane and channel, stored value per unit reading (the model's
    /// `plane_gain`); `None`: 1 / `exposure_s` everywhere.
    plane_gain: Option<Vec<Vec<f32>>>,
    exposure_s: f64,
    width: usize,
    channels: usize,
}

impl PartSource<'_> {
    /// Stored value per unit reading of plane `i`, channel `k`.
    fn gain(&self, i: usize, k: usize) -> f64 {
        self.plane_gain
            .as_ref()
            .and_then(|g| g.get(i))
            .and_then(|g| g.get(k.min(g.len().saturating_sub(1))))
            .map_or(1.0 / self.exposure_s, |&x| f64::from(x))
    }

    /// Decode part `k`'s plane `i` (blended over φ where compensated).
    fn decode(&self, k: usize, i: usize, b: &mut PlaneBufs) -> Result<(), GoldenError> {
        let part = &self.inputs[k];
        // Decoded with stored NaN/∞ as NaN (not as the reader's 0 or
        // ±f32::MAX), so that they can never pass for readings.
        let decode = |j: usize, buf: &mut [f32]| {
            PlaneView::open(&part.reader, j).map(|view| {
                view.decode_into(buf);
            })
        };
        match &self.placements[k].blend {
            None => decode(i, &mut b.img.data)?,
            Some(bl) => blend_decoded(bl.recipe(i), &mut b.img.data, &mut b.scratch, decode)?,
        }
        Ok(())
    }

    /// Fill `b.reference` with what plane `i` of every part is
    /// gain-normalized to.
    fn reference_plane(&self, i: usize, b: &mut PlaneBufs) -> Result<(), GoldenError> {
        match self.prior {
            Some(g) => g.mean_reader().read_plane_f32(i, &mut b.reference)?,
            None => {
                self.decode(0, i, b)?;
                b.reference.copy_from_slice(&b.img.data);
            }
        }
        Ok(())
    }

    /// Part `k`'s plane `i` in the golden frame, gain-normalized to
    /// `reference_plane` (the median ratio over well-exposed pixels, as
    /// `compare` normalizes a sample: LED drift between scans is not part
    /// variation), and where it is valid (`None`: everywhere).
    fn part_plane<'b>(
        &'b self,
        k: usize,
        i: usize,
        b: &'b mut PlaneBufs,
        measure: bool,
    ) -> Result<(&'b [f32], Option<&'b [bool]>), GoldenError> {
        self.decode(k, i, b)?;
        let placement = &self.placements[k];
        let mask = self.masks[k].as_deref();
        let is_reference = placement.rigid.is_none();
        b.last_gain = 1.0;
        let (values, valid): (&mut [f32], Option<&[bool]>) = match &placement.rigid {
            None => (&mut b.img.data, mask),
            Some(rigid) => {
                warp_rigid_into(&b.img, rigid, self.resample, &mut b.warped, &mut b.valid)
                    .map_err(|source| GoldenError::Warp {
                        path: self.inputs[k].path.clone(),
                        source,
                    })?;
                if let Some(m) = mask {
                    // The part's mask over all situations, not this
                    // plane's own (which may admit more pixels).
                    b.valid.copy_from_slice(m);
                }
                (&mut b.warped.data, Some(&b.valid))
            }
        };
        if (self.normalize_gain || measure) && !(is_reference && self.prior.is_none()) {
            let ch = self.channels;
            let sat = (0..ch)
                .map(|c| 0.95 * self.gain(i, c))
                .fold(f64::INFINITY, f64::min) as f32;
            let g = crate::inspect::normalize::estimate_gain_frame(
                values,
                &b.reference,
                valid.unwrap_or(&b.all_true),
                self.width,
                ch,
                0.0,
                sat,
                &mut b.gain_scratch,
            );
            let ok = g.samples >= crate::inspect::normalize::MIN_GAIN_SAMPLES
                && (0.5..=2.0).contains(&g.gain);
            if ok {
                b.last_gain = g.gain;
            }
            if ok && g.gain != 1.0 && self.normalize_gain {
                let inv = (1.0 / g.gain) as f32;
                for v in values.iter_mut() {
                    *v *= inv;
                }
            }
        }
        Ok((values, valid))
    }
}

/// The leave-one-out scoring of the batch parts: per part the model of the
/// others (count, spread pools) and its anomaly aggregates.
struct LooSet {
    parts: Vec<usize>,
    models: Vec<SpreadModel>,
    accums: Vec<std::sync::Mutex<PixelAccum>>,
    /// Per part its coherent sums (`inspect::coherent`).
    coherent: Vec<std::sync::Mutex<CoherentAccum>>,
    /// Per part its smoothed-score aggregates (`inspect::coherent::smoothed_z`
    /// over the plane's scale), and per plane that scale.
    /// (part-major, one per radius of `radii`)
    smooth: Vec<std::sync::Mutex<PixelAccum>>,
    smooth_scale: Vec<std::sync::atomic::AtomicU64>,
    radii: Vec<usize>,
    count: Vec<u32>,
    rank: usize,
}

impl LooSet {
    fn new(
        parts: &[usize],
        source: &PartSource<'_>,
        total_count: &[u32],
        frame: &AbtfHeader,
        info: &GoldenInfo,
        rank: u32,
    ) -> Result<Self, GoldenError> {
        let pixels = total_count.len();
        let mut models = Vec::with_capacity(parts.len());
        let mut ones = ImageF32 {
            width: frame.width,
            height: frame.height,
            channels: 1,
            data: vec![1.0; pixels],
        };
        let mut warped = ImageF32::new(0, 0, 0);
        let mut valid = Vec::new();
        for &k in parts {
            // The part's coverage, as in the count plane.
            let cover: Vec<bool> = match (&source.placements[k].rigid, &source.masks[k]) {
                (_, Some(m)) => m.clone(),
                (None, None) => vec![true; pixels],
                (Some(rigid), None) => {
                    ones.data.fill(1.0);
                    warp_rigid_into(&ones, rigid, source.resample, &mut warped, &mut valid)
                        .map_err(|e| GoldenError::Warp {
                            path: source.inputs[k].path.clone(),
                            source: e,
                        })?;
                    valid.clone()
                }
            };
            let count: Vec<u32> = total_count
                .iter()
                .zip(&cover)
                .map(|(&n, &c)| n - u32::from(c && n > 0))
                .collect();
            models.push(SpreadModel::new(
                &count,
                frame.width,
                frame.height,
                frame.channels as usize,
                info.noise_model,
            ));
        }
        let rank = rank.max(1) as usize;
        let radii = crate::inspect::coherent::SMOOTH_RADII_PX.to_vec();
        Ok(Self {
            radii: radii.clone(),
            parts: parts.to_vec(),
            models,
            accums: parts
                .iter()
                .map(|_| std::sync::Mutex::new(PixelAccum::new(pixels, rank)))
                .collect(),
            coherent: parts
                .iter()
                .map(|_| std::sync::Mutex::new(CoherentAccum::new(pixels)))
                .collect(),
            smooth: (0..parts.len() * radii.len())
                .map(|_| std::sync::Mutex::new(PixelAccum::new(pixels, rank)))
                .collect(),
            smooth_scale: (0..frame.situations.len() * radii.len())
                .map(|_| std::sync::atomic::AtomicU64::new(f64::NAN.to_bits()))
                .collect(),
            count: total_count.to_vec(),
            rank,
        })
    }

    fn is_empty(&self) -> bool {
        self.parts.is_empty()
    }

    /// Score plane `i` of every part against the model without it; the
    /// full model's mean (hi, lo) and M2 are in `w.out_*`.
    fn score_plane(
        &self,
        i: usize,
        source: &PartSource<'_>,
        w: &mut Work,
        floors: &[[f64; 3]],
        lim: &ScoreLimits,
    ) -> Result<(), GoldenError> {
        let ch = source.channels;
        let width = source.width;
        let mut smoothed: Vec<(usize, Vec<f32>)> = Vec::with_capacity(self.parts.len());
        for (slot, &k) in self.parts.iter().enumerate() {
            let (x, valid) = source.part_plane(k, i, &mut w.bufs, false)?;
            let x = x.to_vec();
            let valid: Vec<bool> = match valid {
                Some(v) => v.to_vec(),
                None => vec![true; self.count.len()],
            };
            // The inverse Welford step: the statistics without part k.
            w.loo_mean.resize(x.len(), 0.0);
            w.loo_m2.resize(x.len(), 0.0);
            for (p, &n) in self.count.iter().enumerate() {
                for c in 0..ch {
                    let s = p * ch + c;
                    let mean = f64::from(w.out_mean[s]) + f64::from(w.out_lo[s]);
                    let m2 = f64::from(w.out_m2[s]);
                    if !valid[p] || n < 2 || !x[s].is_finite() {
                        w.loo_mean[s] = f32::NAN;
                        w.loo_m2[s] = 0.0;
                        continue;
                    }
                    let xv = f64::from(x[s]);
                    let nf = f64::from(n);
                    let m_less = (nf * mean - xv) / (nf - 1.0);
                    let m2_less = (m2 - (xv - mean) * (xv - m_less)).max(0.0);
                    w.loo_mean[s] = m_less as f32;
                    w.loo_m2[s] = m2_less as f32;
                }
            }
            misregistration_variance(&w.loo_mean, width, ch, &mut w.extra);
            w.loo_spread.resize(x.len(), 0.0);
            // NaN means in the pools count as zero M2 (they hold none).
            self.models[slot].spread_plane_with(
                &w.loo_mean,
                &w.loo_m2,
                &mut w.loo_spread,
                &mut w.table,
                floors,
                &w.extra,
            );
            let mean_for_gain: Vec<f32> = w
                .loo_mean
                .iter()
                .map(|&m| if m.is_finite() { m } else { 0.0 })
                .collect();
            let g = crate::inspect::normalize::estimate_gain_frame(
                &x,
                &mean_for_gain,
                &valid,
                width,
                ch,
                lim.dark,
                lim.saturated,
                &mut w.bufs.gain_scratch,
            );
            if !(g.gain >= 0.5 && g.gain <= 2.0) {
                continue;
            }
            let inv_gain = (1.0 / g.gain) as f32;
            w.loo_z.clear();
            for p in 0..self.count.len() {
                let r = p * ch..(p + 1) * ch;
                let m = &w.loo_mean[r.clone()];
                if !valid[p] || m.iter().any(|v| !v.is_finite()) {
                    continue;
                }
                if let Ok(z) = crate::inspect::deviation::pixel_z(
                    &x[r.clone()],
                    m,
                    &w.loo_spread[r],
                    inv_gain,
                    lim,
                ) {
                    w.loo_z.push((p as u32, z));
                }
            }
            if let Ok(mut acc) = self.accums[slot].lock() {
                for &(p, z) in &w.loo_z {
                    acc.push(p as usize, z, i as u32, f32::INFINITY);
                }
            }
            if let Ok(mut acc) = self.coherent[slot].lock() {
                crate::inspect::coherent::push_plane(
                    &mut acc,
                    &x,
                    &valid,
                    None,
                    &w.loo_mean,
                    &w.loo_spread,
                    ch,
                    inv_gain,
                    lim,
                );
            }
            let mut z = Vec::new();
            crate::inspect::coherent::z_plane(
                &x,
                &valid,
                None,
                &w.loo_mean,
                &w.loo_spread,
                ch,
                inv_gain,
                lim,
                &mut z,
            );
            crate::inspect::coherent::detrend_affine(
                &mut z,
                width,
                self.count.len() / width.max(1),
            );
            smoothed.push((slot, z));
        }
        // Per radius the plane's scale: the RMS smoothed z of all its parts.
        let n_sit = self.smooth_scale.len() / self.radii.len().max(1);
        let height = self.count.len() / width.max(1);
        let mut sz = Vec::new();
        for (r_idx, &r) in self.radii.iter().enumerate() {
            let all: Vec<(usize, Vec<f32>)> = smoothed
                .iter()
                .map(|(slot, z)| {
                    crate::inspect::coherent::smoothed_z(z, width, height, r, &mut sz);
                    (*slot, sz.clone())
                })
                .collect();
            // Per part its sum of squares and count.
            let per: Vec<(f64, u64)> = all
                .iter()
                .map(|(_, sz)| {
                    sz.iter()
                        .filter(|v| v.is_finite())
                        .fold((0f64, 0u64), |(s, n), &v| {
                            (s + f64::from(v) * f64::from(v), n + 1)
                        })
                })
                .collect();
            let (sum, n) = per
                .iter()
                .fold((0f64, 0u64), |(s, n), &(a, b)| (s + a, n + b));
            if n == 0 || sum <= 0.0 {
                continue;
            }
            let scale = (sum / n as f64).sqrt();
            self.smooth_scale[r_idx * n_sit + i].store(scale.to_bits(), Ordering::Relaxed);
            for ((slot, sz), &(s_k, n_k)) in all.iter().zip(&per) {
                // Each part is divided by the scale of the others, as a new
                // part is divided by the scale of the golden parts: a scale
                // that a part sets itself would hide how much it varies
                // from part to part.
                let (rest, n_rest) = (sum - s_k, n - n_k);
                let own = if n_rest > 0 && rest > 0.0 {
                    (rest / n_rest as f64).sqrt()
                } else {
                    scale
                };
                let inv = (1.0 / own) as f32;
                if let Ok(mut acc) = self.smooth[slot * self.radii.len() + r_idx].lock() {
                    for (p, &v) in sz.iter().enumerate() {
                        if v.is_finite() {
                            acc.push(p, v * inv, i as u32, f32::INFINITY);
                        }
                    }
                }
            }
        }
        Ok(())
    }

    /// Per part its anomaly map (the `rank`-th largest |z|; NaN where no
    /// situation was scored) and its coherent statistics.
    fn into_maps(self) -> LooMaps {
        let _ = self.rank;
        let smooth_scale: Vec<f64> = self
            .smooth_scale
            .iter()
            .map(|b| f64::from_bits(b.load(Ordering::Relaxed)))
            .map(|v| if v.is_finite() && v > 0.0 { v } else { 0.0 })
            .collect();
        // Per part the largest over the radii.
        let nr = self.radii.len().max(1);
        let per: Vec<Vec<f32>> = self
            .smooth
            .into_iter()
            .map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()).scores())
            .collect();
        let smooth: Vec<Vec<f32>> = per
            .chunks(nr)
            .map(|c| {
                let mut out = c[0].clone();
                for other in &c[1..] {
                    for (o, &v) in out.iter_mut().zip(other) {
                        *o = o.max(v);
                    }
                }
                out
            })
            .collect();
        let coherent = self
            .coherent
            .into_iter()
            .map(|m| m.into_inner().unwrap_or_else(|e| e.into_inner()).stats())
            .collect();
        let maps = self
            .accums
            .into_iter()
            .map(|m| {
                let acc = m.into_inner().unwrap_or_else(|e| e.into_inner());
                let counts = acc.scored_counts().to_vec();
                acc.scores()
                    .into_iter()
                    .zip(counts)
                    .map(|(s, n)| if n == 0 { f32::NAN } else { s })
                    .collect()
            })
            .collect();
        LooMaps {
            maps,
            coherent,
            smooth,
            smooth_scale,
        }
    }
}

/// What the leave-one-out scoring gives per batch part.
struct LooMaps {
    /// The per-situation anomaly map (NaN where nothing was scored).
    maps: Vec<Vec<f32>>,
    coherent: Vec<Vec<CoherentStat>>,
    /// The smoothed-score map.
    smooth: Vec<Vec<f32>>,
    /// Per plane the smoothed z's scale (NaN: none).
    smooth_scale: Vec<f64>,
}

/// Build a new model or extend `prior` with `parts`; the result goes to
/// `target` (`replace`: an existing model there is swapped out atomically).
pub(crate) fn run(
    target: &Path,
    prior: Option<&GoldenModel>,
    parts: &[PathBuf],
    opts: &GoldenOptions,
    replace: bool,
    progress: &(dyn Fn(&GoldenProgress) + Sync),
) -> Result<GoldenReport, GoldenError> {
    let start = Instant::now();
    let cancelled = || {
        opts.cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
    };
    if parts.is_empty() {
        return Err(GoldenError::NoParts);
    }
    if prior.is_none() && target.exists() {
        if !replace {
            return Err(GoldenError::Exists {
                path: target.to_path_buf(),
            });
        }
        // Replacing deletes what is there: only ever a golden model.
        super::model::read_info(target).map_err(|e| GoldenError::NotReplaceable {
            path: target.to_path_buf(),
            why: e.to_string(),
        })?;
    }
    opts.noise
        .validate()
        .map_err(|why| GoldenError::Options(format!("noise model: {why}")))?;

    // Open and check every part before any work.
    let inputs: Vec<PartInput> = parts
        .iter()
        .map(|p| {
            Ok(PartInput {
                path: p.clone(),
                reader: AbtfReader::open(p)?,
            })
        })
        .collect::<Result<_, GoldenError>>()?;
    let (frame, frame_path): (AbtfHeader, PathBuf) = match prior {
        Some(g) => (g.header().clone(), g.dir().to_path_buf()),
        None => (inputs[0].reader.header().clone(), inputs[0].path.clone()),
    };
    for part in &inputs {
        check_compatible(&frame, &frame_path, part.reader.header(), &part.path)?;
    }
    if prior.is_none() && inputs.len() > u32::MAX as usize {
        return Err(GoldenError::Options(format!(
            "{} parts exceed the 2^32 - 1 a model can count",
            inputs.len()
        )));
    }

    // An extension warps with the model's own method, so that all parts
    // are treated alike.
    let resample = prior.map_or(opts.resample, |g| g.info().resample);

    // Registration: each part's registration image (a streamed pass) is
    // registered to the reference image and dropped, so only about one image
    // per worker is alive at a time.
    let total = inputs.len();
    let done = AtomicUsize::new(0);
    progress(&GoldenProgress::RegistrationImages { done: 0, total });
    let note_image = || {
        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
        progress(&GoldenProgress::RegistrationImages { done: d, total });
    };
    // An extension registers on the model's own kind of image.
    let kind = prior.map_or(opts.registration_image, |g| g.info().registration_image);
    // The reference part's non-finite stored values per plane (a new model
    // computes its registration image here, not again below).
    let mut reference_bad: Option<Vec<u64>> = None;
    let reference: ImageF32 = match prior {
        Some(g) => g.registration_image().clone(),
        None => {
            let (img, bad) = registration_image_checked_with(&inputs[0].reader, kind)?;
            reference_bad = Some(bad);
            note_image();
            img
        }
    };
    let angular = match prior {
        Some(g) => crate::inspect::angular::Reference::of_golden(g),
        None => crate::inspect::angular::Reference::of_abtf(&inputs[0].reader),
    };
    let placements: Vec<Placement> = inputs
        .par_iter()
        .enumerate()
        .map(|(k, part)| {
            if cancelled() {
                return Err(GoldenError::Cancelled);
            }
            let placement = if let (0, Some(bad)) = (k, &reference_bad) {
                Placement {
                    rigid: None,
                    result: None,
                    blend: None,
                    nonfinite: nonfinite_pixels(&part.reader, bad)?,
                }
            } else {
                let (img, bad) = registration_image_checked_with(&part.reader, kind)?;
                let nonfinite = nonfinite_pixels(&part.reader, &bad)?;
                note_image();
                // The rotation from the angular response where the image
                // cannot pin it (`inspect::angular`).
                let r = register_with_angular(&reference, &img, &opts.register, |hint| {
                    angular
                        .estimate(&part.reader, opts.register.max_rotation_deg, hint)
                        .ok()
                })
                .map_err(|source| GoldenError::Register {
                    path: part.path.clone(),
                    reference: frame_path.clone(),
                    source,
                })?;
                // The part lit from its own azimuth φ − ψ is what the
                // reference shows at φ.
                let blend = opts
                    .azimuth
                    .shift_for(r.golden_from_sample.rotation_deg, [0.0, 0.0])
                    .and_then(|shift| AzimuthBlend::new(&part.reader.header().situations, shift))
                    .filter(|b| !b.is_identity());
                Placement {
                    rigid: Some(r.golden_from_sample),
                    result: Some(r),
                    blend,
                    nonfinite,
                }
            };
            progress(&GoldenProgress::Registered {
                index: k,
                path: part.path.clone(),
                golden_from_sample: placement.transform(),
                residual: placement.result.as_ref().map_or(0.0, |r| r.residual),
            });
            Ok(placement)
        })
        .collect::<Result<_, GoldenError>>()?;
    let register_seconds = start.elapsed().as_secs_f64();

    // Which golden pixels each part covers: the validity of its warp (the
    // same warp as the planes', of a constant image, so the masks agree).
    // A part's pixel with a non-finite stored value is NaN in that image,
    // so every golden pixel whose warp taps touch it is left out for that
    // part, in every situation (`masks`): the warp's taps are the same in
    // every plane, so a plane's non-finite values never reach a golden
    // pixel the mask admits, and one count per pixel stays exact for all
    // situations (the format's count plane).
    let (width, height) = (frame.width, frame.height);
    let pixels = width as usize * height as usize;
    let mut batch_count = vec![0u32; pixels];
    let mut valid_fraction = Vec::with_capacity(placements.len());
    let mut masks: Vec<Option<Vec<bool>>> = Vec::with_capacity(placements.len());
    {
        let mut ones = ImageF32 {
            width,
            height,
            channels: 1,
            data: vec![1.0; pixels],
        };
        let mut warped = ImageF32::new(0, 0, 0);
        let mut valid = Vec::new();
        for (part, placement) in inputs.iter().zip(&placements) {
            if let Some(bad) = &placement.nonfinite {
                for (o, &b) in ones.data.iter_mut().zip(bad) {
                    *o = if b { f32::NAN } else { 1.0 };
                }
            }
            let covered = match &placement.rigid {
                None => {
                    valid.clear();
                    match &placement.nonfinite {
                        None => valid.resize(pixels, true),
                        Some(bad) => valid.extend(bad.iter().map(|&b| !b)),
                    }
                    valid.iter().filter(|&&ok| ok).count()
                }
                Some(rigid) => warp_rigid_into(&ones, rigid, resample, &mut warped, &mut valid)
                    .map_err(|source| GoldenError::Warp {
                        path: part.path.clone(),
                        source,
                    })?,
            };
            if placement.nonfinite.is_some() {
                ones.data.fill(1.0);
                masks.push(Some(valid.clone()));
            } else {
                masks.push(None);
            }
            for (c, &ok) in batch_count.iter_mut().zip(&valid) {
                *c += u32::from(ok);
            }
            valid_fraction.push(covered as f64 / pixels as f64);
        }
    }
    let prior_count: Option<&[u32]> = prior.map(|g| g.valid_count());
    let total_count: Vec<u32> = match prior_count {
        Some(pc) => pc
            .iter()
            .zip(&batch_count)
            .map(|(&a, &b)| a.saturating_add(b))
            .collect(),
        None => batch_count.clone(),
    };

    // The description of the new model.
    let now = chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true);
    let new_parts: Vec<GoldenPart> = inputs
        .iter()
        .zip(&placements)
        .zip(&valid_fraction)
        .map(|((part, pl), &vf)| GoldenPart {
            path: display_path(&part.path),
            part_id: part.reader.header().metadata.part_id.clone(),
            added_utc: now.clone(),
            golden_from_sample: pl.transform(),
            residual: pl.result.as_ref().map_or(0.0, |r| r.residual),
            ncc: pl.result.as_ref().map_or(1.0, |r| r.ncc),
            valid_fraction: vf,
            azimuth_compensation_deg: pl.blend.as_ref().map_or(0.0, |b| b.shift_deg()),
        })
        .collect();
    let storage_step = inputs
        .iter()
        .map(|p| storage_step_of(p.reader.header()))
        .fold(0.0, f64::max);
    let mut warnings: Vec<String> = Vec::new();
    let record = AcquisitionRecord::of(inputs[0].reader.header());
    let mut info = match prior {
        Some(g) => {
            let mut info = g.info().clone();
            info.parts.extend(new_parts.iter().cloned());
            info.part_count = info.parts.len();
            info.updated_utc = now.clone();
            info.noise_model.storage_step = info.noise_model.storage_step.max(storage_step);
            info
        }
        None => GoldenInfo {
            format: FORMAT.into(),
            version: FORMAT_VERSION,
            profile: frame.metadata.profile.clone(),
            created_utc: now.clone(),
            updated_utc: now.clone(),
            part_count: new_parts.len(),
            resample: opts.resample,
            noise_model: super::NoiseModel {
                storage_step: opts.noise.storage_step.max(storage_step),
                ..opts.noise
            },
            parts: new_parts.clone(),
            registration_image: kind,
            sensitivity: None,
            plane_gain: record.as_ref().map(|r| r.plane_gain.clone()),
            noise_fit: None,
            settings: opts.settings.clone(),
            thresholds: None,
            warnings: Vec::new(),
            smooth_scale: None,
            score_factors: None,
        },
    };
    if u32::try_from(info.part_count).is_err() {
        return Err(GoldenError::Options(format!(
            "{} parts exceed the 2^32 - 1 a model can count",
            info.part_count
        )));
    }
    if record.is_none() && prior.is_none() {
        warnings.push(format!(
            "{}: no acquisition record (built before it existed, or by another tool): saturation and dark limits assume the profile's exposure_s {} s",
            inputs[0].path.display(),
            info.noise_model.exposure_s
        ));
    }
    // The inspection settings the model is calibrated for: an extension's
    // own (from its settings), else the options', else the defaults.
    let inspection: InspectionSettings = match prior.and_then(|g| g.info().settings.as_ref()) {
        Some(s) => Profile::from_toml_str(&s.profile_toml, Path::new("golden.json settings"))
            .map(|p| p.inspection)
            .map_err(|e| GoldenError::InvalidModel {
                path: target.to_path_buf(),
                message: format!("settings.profile_toml: {e}"),
            })?,
        None => opts.inspection.clone().unwrap_or_else(default_inspection),
    };

    // Write everything into a temporary folder beside the target.
    let mut tmp = TempDir::beside(target)?;
    let part_count = info.part_count;
    write_single(
        &tmp.path.join(REFERENCE_FILE),
        single_plane_header(&frame, metadata_for("reference", &frame, part_count, &now)),
        reference.data.clone(),
    )?;
    write_single(
        &tmp.path.join(COUNT_FILE),
        single_plane_header(&frame, metadata_for("count", &frame, part_count, &now)),
        total_count.iter().map(|&c| c as f32).collect(),
    )?;
    let plane_header = |role: &str| AbtfHeader {
        sample_type: SampleType::F32,
        value_scale: 1.0,
        metadata: metadata_for(role, &frame, part_count, &now),
        ..frame.clone()
    };
    let mean_w = AbtfWriter::create(&tmp.path.join(MEAN_FILE), plane_header("mean"))?;
    let lo_w = AbtfWriter::create(&tmp.path.join(MEAN_LO_FILE), plane_header("mean_lo"))?;
    let m2_w = AbtfWriter::create(&tmp.path.join(M2_FILE), plane_header("m2"))?;
    let spread_w = AbtfWriter::create(&tmp.path.join(SPREAD_FILE), plane_header("spread"))?;

    let situations = frame.situations.len();
    let ch = frame.channels as usize;
    let n_full = total_count.iter().copied().max().unwrap_or(0);
    // The θ ring of each plane (for the exposure check).
    let (ring_of, rings) = ring_index(&frame.situations);
    // Noise samples: at most MAX_SAMPLES over all planes, evenly strided.
    let full_px = total_count.iter().filter(|&&c| c == n_full).count();
    let stride = (full_px * ch * situations)
        .div_ceil(noise_fit::MAX_SAMPLES)
        .max(1);
    let noise_parts: Vec<std::sync::Mutex<Option<NoiseSamples>>> = (0..situations)
        .map(|_| std::sync::Mutex::new(None))
        .collect();
    let source = PartSource {
        inputs: &inputs,
        placements: &placements,
        masks: &masks,
        resample,
        prior,
        normalize_gain: opts.normalize_gain,
        plane_gain: info.plane_gain.clone(),
        exposure_s: info.noise_model.exposure_s,
        width: width as usize,
        channels: ch,
    };

    // Per part and situation, its gain against the reference.
    let part_gains: Vec<std::sync::Mutex<Vec<f64>>> = inputs
        .iter()
        .map(|_| std::sync::Mutex::new(vec![1.0; situations]))
        .collect();

    // Pass 1: mean and M2 of every plane, and the noise samples.
    let planes_done = AtomicUsize::new(0);
    progress(&GoldenProgress::Planes {
        done: 0,
        total: situations,
    });
    let accumulate_start = Instant::now();
    (0..situations).into_par_iter().try_for_each_init(
        || Work::new(&frame),
        |w, i| {
            if cancelled() {
                return Err(GoldenError::Cancelled);
            }
            w.mean.fill(0.0);
            w.m2.fill(0.0);
            w.n.fill(0);
            let mut samples = NoiseSamples::new(ch);
            source.reference_plane(i, &mut w.bufs)?;
            for k in 0..inputs.len() {
                let (values, valid) = source.part_plane(k, i, &mut w.bufs, true)?;
                fold_plane(values, valid, ch, &mut w.mean, &mut w.m2, &mut w.n);
                count_values(values, valid, ch, |k2| source.gain(i, k2), &mut samples);
                if let Ok(mut g) = part_gains[k].lock() {
                    g[i] = w.bufs.last_gain;
                }
            }
            debug_assert_eq!(w.n, batch_count, "validity differs between passes");
            if let (Some(g), Some(pc)) = (prior, prior_count) {
                // Chan merge of the stored statistics (a) and the batch (b);
                // the stored mean is hi + lo, carrying the f64 mean.
                g.mean_reader().read_plane_f32(i, &mut w.out_mean)?;
                g.mean_lo_reader().read_plane_f32(i, &mut w.out_lo)?;
                g.m2_reader().read_plane_f32(i, &mut w.out_m2)?;
                for k in 0..w.mean.len() {
                    let p = k / ch;
                    let (mean, m2) = welford::merge(
                        pc[p],
                        f64::from(w.out_mean[k]) + f64::from(w.out_lo[k]),
                        f64::from(w.out_m2[k]),
                        w.n[p],
                        w.mean[k],
                        w.m2[k],
                    );
                    w.mean[k] = mean;
                    w.m2[k] = m2;
                }
            }
            for k in 0..w.mean.len() {
                let hi = w.mean[k] as f32;
                w.out_mean[k] = hi;
                w.out_lo[k] = (w.mean[k] - f64::from(hi)) as f32;
                w.out_m2[k] = w.m2[k] as f32;
            }
            // (mean, variance) of the pixels every part covers, in reading
            // units, strided over planes and pixels.
            if n_full >= 2 {
                let inv = 1.0 / f64::from(n_full - 1);
                for (p, &n) in total_count.iter().enumerate() {
                    if n != n_full {
                        continue;
                    }
                    for c in 0..ch {
                        let s = p * ch + c;
                        if (s + i * 7919) % stride != 0 {
                            continue;
                        }
                        // As the golden frame holds them: after the
                        // build's back-rotation and the warp, whose
                        // interpolation smooths the noise of both golden
                        // parts and samples alike.
                        let g = source.gain(i, c);
                        samples.push(c, ring_of[i], w.mean[s] / g, w.m2[s] * inv / (g * g));
                    }
                }
            }
            if let Ok(mut slot) = noise_parts[i].lock() {
                *slot = Some(samples);
            }
            mean_w.write_plane(i, &w.out_mean)?;
            lo_w.write_plane(i, &w.out_lo)?;
            m2_w.write_plane(i, &w.out_m2)?;
            let d = planes_done.fetch_add(1, Ordering::Relaxed) + 1;
            progress(&GoldenProgress::Planes {
                done: d,
                total: situations,
            });
            Ok(())
        },
    )?;
    mean_w.finish()?;
    lo_w.finish()?;
    m2_w.finish()?;

    // A part much brighter or darker than the reference throughout: its
    // exposure or light changed between scans.
    for (k, g) in part_gains.iter().enumerate() {
        let mut logs: Vec<f64> = g
            .lock()
            .map(|g| g.iter().map(|x| x.ln()).collect())
            .unwrap_or_default();
        if logs.is_empty() {
            continue;
        }
        logs.sort_by(f64::total_cmp);
        let median = logs[logs.len() / 2];
        if median.abs() > BRIGHTNESS_WARN.ln() {
            let given =
                AcquisitionRecord::of(inputs[k].reader.header()).is_some_and(|r| r.exposure_given);
            warnings.push(format!(
                "{}: × {:.2} the brightness of the reference in the median situation (normalized per situation); {}",
                inputs[k].path.display(),
                median.exp(),
                if given {
                    "its light or exposure differs from what its capture.csv says"
                } else {
                    "mixed exposures without exposure_s? give exposure_s per image in capture.csv when exposures change between scans"
                }
            ));
        }
    }

    // The noise model from the parts.
    let mut all = NoiseSamples::new(ch);
    for slot in noise_parts {
        if let Some(s) = slot.into_inner().ok().flatten() {
            all.merge(s);
        }
    }
    info.noise_fit = if n_full >= 2 {
        all.fit(n_full - 1, rings)
    } else {
        None
    };
    match &mut info.noise_fit {
        Some(fit) => {
            check_noise_fit(fit, record.as_ref());
            warnings.extend(fit.warnings.iter().cloned());
        }
        None if n_full < 2 => warnings.push(format!(
            "one part: the golden set is too small to fit the sensor noise or calibrate thresholds; the floor is the {} noise model (full well {} e-, read noise {} e-, {} bits) and the thresholds are the profile's; add good parts (golden --extend)",
            if record.as_ref().and_then(|r| r.sensor).is_some() { "declared" } else { "profile's" },
            info.noise_model.full_well_e,
            info.noise_model.read_noise_e,
            info.noise_model.bit_depth
        )),
        None => warnings.push(
            "the sensor noise could not be fitted (too few pixels that every part covers at distinct brightness); the floor is the declared or profile noise model".to_string(),
        ),
    }
    if let Some(fit) = &mut info.noise_fit {
        // Never below the quantization of the sensor's bits: a fit whose
        // bins all lie where shot noise or texture dominates cannot see the
        // zero-signal variance, and a dark limit of 0 would score black.
        let q = info.noise_model.dn();
        for c in &mut fit.channels {
            c.b = c.b.max(q * q / 12.0);
        }
    }
    if info.noise_fit.is_none() && info.plane_gain.is_some() {
        // The declared sensor, in reading units, so that the plane gains
        // still scale it.
        info.noise_fit = Some(NoiseFit::declared(&info.noise_model, ch));
    }
    if all.values > 0 {
        let frac = all.nonpositive as f64 / all.values as f64;
        let fitted = info.noise_fit.as_ref().is_some_and(|f| f.method == "fit");
        if frac > CLIPPED_BLACK_WARN && !fitted {
            warnings.push(clipped_black_warning(frac));
        }
    }

    // Pass 2: the spread from the final statistics and the fitted floor;
    // every batch part scored against the model without it.
    let mean_r = AbtfReader::open(&tmp.path.join(MEAN_FILE))?;
    let lo_r = AbtfReader::open(&tmp.path.join(MEAN_LO_FILE))?;
    let m2_r = AbtfReader::open(&tmp.path.join(M2_FILE))?;
    let spread_model = SpreadModel::new(
        &total_count,
        frame.width,
        frame.height,
        ch,
        info.noise_model,
    );
    // Scored leave-one-out also without calibration: the coherent null
    // needs them.
    let loo_parts: Vec<usize> = if n_full >= 2 {
        (0..inputs.len().min(calibration::MAX_LOO_PARTS)).collect()
    } else {
        Vec::new()
    };
    let loo = LooSet::new(
        &loo_parts,
        &source,
        &total_count,
        &frame,
        &info,
        inspection.score_rank,
    )?;
    let limits: Vec<ScoreLimits> = (0..situations)
        .map(|i| {
            info.score_limits(
                i,
                ch,
                inspection.saturation_level,
                inspection.dark_sigma,
                info.noise_model.exposure_s,
            )
        })
        .collect();
    let sensitivity: Vec<std::sync::atomic::AtomicU64> = (0..situations)
        .map(|_| std::sync::atomic::AtomicU64::new(0))
        .collect();
    (0..situations).into_par_iter().try_for_each_init(
        || Work::new(&frame),
        |w, i| {
            if cancelled() {
                return Err(GoldenError::Cancelled);
            }
            mean_r.read_plane_f32(i, &mut w.out_mean)?;
            lo_r.read_plane_f32(i, &mut w.out_lo)?;
            m2_r.read_plane_f32(i, &mut w.out_m2)?;
            let floors: Vec<[f64; 3]> = (0..ch).map(|k| info.floor_coefficients(i, k)).collect();
            misregistration_variance(&w.out_mean, width as usize, ch, &mut w.extra);
            spread_model.spread_plane_with(
                &w.out_mean,
                &w.out_m2,
                &mut w.out_spread,
                &mut w.table,
                &floors,
                &w.extra,
            );
            spread_w.write_plane(i, &w.out_spread)?;
            let q = crate::inspect::select::plane_sensitivity(
                |k| w.out_mean[k],
                Some(|k: usize| w.out_spread[k]),
                w.out_mean.len(),
                &mut w.ratios,
            );
            sensitivity[i].store(q.to_bits(), Ordering::Relaxed);
            if !loo.is_empty() {
                if opts.normalize_gain {
                    source.reference_plane(i, &mut w.bufs)?;
                }
                loo.score_plane(i, &source, w, &floors, &limits[i])?;
            }
            Ok(())
        },
    )?;
    spread_w.finish()?;
    drop((mean_r, lo_r, m2_r));
    let accumulate_seconds = accumulate_start.elapsed().as_secs_f64();
    info.sensitivity = Some(
        sensitivity
            .iter()
            .map(|q| f64::from_bits(q.load(Ordering::Relaxed)))
            .collect(),
    );
    // The coherent null (`inspect::coherent`): the prior's parts and each
    // batch part's leave-one-out statistics; the batch parts' calibration
    // maps take their coherent scores against the null without them.
    let mut coherent_null = None;
    let mut loo_maps = None;
    if !loo.is_empty() {
        let LooMaps {
            mut maps,
            coherent: stats,
            smooth,
            smooth_scale,
        } = loo.into_maps();
        let mut null = prior
            .and_then(|g| g.coherent_null().cloned())
            .unwrap_or_else(|| CoherentNull::empty(width as usize, height as usize));
        for st in &stats {
            null.add(st);
        }
        info.smooth_scale = None;
        info.score_factors = None;
        // Always measured (a comparison may switch the scores on); they join
        // the calibration maps only where `compare` would use them.
        let join = inspection.coherent && !inspection.explicit_thresholds;
        {
            // Each part's coherent score against the null without it; NaN
            // where its plain map has none.
            let coh: Vec<Vec<f32>> = maps
                .iter()
                .zip(&stats)
                .map(|(map, st)| {
                    null.without(st)
                        .scores(st)
                        .into_iter()
                        .zip(map)
                        .map(|(c, m)| if m.is_finite() { c } else { f32::NAN })
                        .collect()
                })
                .collect();
            let has_smooth = smooth_scale.iter().any(|&v| v > 0.0);
            let sm: Vec<Vec<f32>> = maps
                .iter()
                .zip(&smooth)
                .map(|(map, s)| {
                    s.iter()
                        .zip(map)
                        .map(|(&c, m)| if m.is_finite() { c } else { f32::NAN })
                        .collect()
                })
                .collect();
            // Each extra score on the plain score's scale: multiplied by the
            // ratio of the thresholds each would be calibrated to alone (at
            // most 1), so that a threshold written in the profile keeps its
            // meaning and each score alone fires on good parts no more often
            // than the plain one.
            let alone = |m: &[Vec<f32>]| {
                calibration::calibrate(
                    &calibration::NullScores {
                        maps: m,
                        width: width as usize,
                        height: height as usize,
                    },
                    inspection.false_reject_rate,
                    0.5,
                )
                .threshold_high
            };
            let t_plain = alone(&maps);
            let factor = |t: f64| {
                if t > 0.0 && t_plain > 0.0 {
                    (t_plain / t).min(1.0)
                } else {
                    1.0
                }
            };
            let f_coh = factor(alone(&coh));
            let f_sm = if has_smooth { factor(alone(&sm)) } else { 1.0 };
            for (map, (c, s)) in maps.iter_mut().zip(coh.iter().zip(&sm)).filter(|_| join) {
                for (m, (&c, &s)) in map.iter_mut().zip(c.iter().zip(s)) {
                    if !m.is_finite() {
                        continue;
                    }
                    let c = c * f_coh as f32;
                    let s = if has_smooth { s * f_sm as f32 } else { 0.0 };
                    *m = m.max(c).max(s);
                }
            }
            if has_smooth {
                info.smooth_scale = Some(smooth_scale);
            }
            info.score_factors = Some(crate::golden::model::ScoreFactors {
                coherent: f_coh,
                smoothed: f_sm,
                plain_threshold: t_plain,
            });
        }
        coherent_null = Some(null);
        loo_maps = Some(maps);
    }
    if let Some(null) = &coherent_null {
        write_single(
            &tmp.path.join(COHERENT_FILE),
            AbtfHeader {
                channels: crate::inspect::coherent::NULL_CHANNELS as u32,
                ..single_plane_header(&frame, metadata_for("coherent", &frame, part_count, &now))
            },
            null.sums.clone(),
        )?;
    }
    // Thresholds from the leave-one-out scores.
    if let Some(maps) = loo_maps.filter(|_| opts.calibrate) {
        let ratio = if inspection.threshold_high > 0.0 {
            inspection.threshold_low / inspection.threshold_high
        } else {
            0.5
        };
        let cal = calibration::calibrate(
            &calibration::NullScores {
                maps: &maps,
                width: width as usize,
                height: height as usize,
            },
            inspection.false_reject_rate,
            ratio,
        );
        if cal.threshold_high >= calibration::MAX_THRESHOLD {
            warnings.push(format!(
                "the golden parts differ from each other far more than their noise (leave-one-out scores up to {:.1}): thresholds clamped to {}; check the golden parts (a damaged or wrong part among them?)",
                cal.max_scores.iter().copied().fold(0.0, f64::max),
                calibration::MAX_THRESHOLD
            ));
        }
        if n_full == 2 {
            warnings.push(
                "two parts: thresholds calibrated from one part against the other; four or more good parts make them trustworthy".to_string(),
            );
        }
        info.thresholds = Some(cal);
    } else if prior.is_none() && n_full >= 2 && !opts.calibrate {
        info.thresholds = None;
    }
    // Warnings describe this build of the model: an extension's replace
    // the old ones.
    info.warnings.clear();
    for w in warnings {
        if !info.warnings.contains(&w) {
            info.warnings.push(w);
        }
    }
    let json = serde_json::to_vec_pretty(&info)
        .map_err(|e| GoldenError::Options(format!("golden.json cannot be serialized: {e}")))?;
    write_synced(&tmp.path.join(INFO_FILE), &json)?;
    // The audit log: the old one carried over, this call's rows appended.
    super::audit::write_log(
        target,
        &tmp.path,
        &opts.audit,
        prior.is_some(),
        &new_parts,
        &now,
    )?;
    sync_dir(&tmp.path)?;
    if cancelled() {
        return Err(GoldenError::Cancelled);
    }

    progress(&GoldenProgress::Committing);
    if prior.is_some() || (replace && target.exists()) {
        commit_replace(&mut tmp, target)?;
    } else {
        commit_new(&mut tmp, target)?;
    }
    drop(tmp);

    Ok(GoldenReport {
        path: target.to_path_buf(),
        part_count: info.part_count,
        added: new_parts,
        width,
        height,
        channels: frame.channels,
        situations,
        seconds: start.elapsed().as_secs_f64(),
        register_seconds,
        accumulate_seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn angle_difference_wraps() {
        assert!((angle_diff_deg(359.9999999, 0.0) - 1e-7).abs() < 1e-9);
        assert_eq!(angle_diff_deg(90.0, 90.0), 0.0);
        assert_eq!(angle_diff_deg(10.0, 350.0), 20.0);
    }

    #[test]
    fn temp_dir_is_hidden_beside_the_target_and_removed() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("G");
        let path = {
            let t = TempDir::beside(&target).unwrap();
            std::fs::write(t.path.join("x"), b"1").unwrap();
            let name = t.path.file_name().unwrap().to_string_lossy().into_owned();
            assert!(name.starts_with(".G.tmp-"), "{name}");
            assert_eq!(t.path.parent(), Some(dir.path()));
            t.path.clone()
        };
        assert!(!path.exists(), "temporary folder left behind");
    }

    #[test]
    fn exchange_and_fallback_replace_a_folder() {
        for try_exchange in [true, false] {
            let dir = tempfile::tempdir().unwrap();
            let target = dir.path().join("G");
            std::fs::create_dir(&target).unwrap();
            std::fs::write(target.join("v"), b"old").unwrap();
            let mut tmp = TempDir::beside(&target).unwrap();
            std::fs::write(tmp.path.join("v"), b"new").unwrap();
            commit_replace_with(&mut tmp, &target, try_exchange).unwrap();
            drop(tmp);
            assert_eq!(
                std::fs::read(target.join("v")).unwrap(),
                b"new",
                "exchange {try_exchange}"
            );
            let names: Vec<_> = std::fs::read_dir(dir.path())
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .collect();
            assert_eq!(
                names,
                ["G"],
                "exchange {try_exchange}: old model or temporary left behind"
            );
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn exchange_swaps_two_folders() {
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        std::fs::create_dir(&a).unwrap();
        std::fs::create_dir(&b).unwrap();
        std::fs::write(a.join("x"), b"a").unwrap();
        std::fs::write(b.join("x"), b"b").unwrap();
        // tmpfs and ext4 support the exchange; report rather than fail elsewhere.
        if !exchange(&a, &b).unwrap() {
            eprintln!("RENAME_EXCHANGE unsupported here; the fallback is tested above");
            return;
        }
        assert_eq!(std::fs::read(a.join("x")).unwrap(), b"b");
        assert_eq!(std::fs::read(b.join("x")).unwrap(), b"a");
    }
}
