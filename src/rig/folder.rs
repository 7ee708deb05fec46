//! Capture folders (DESIGN.md contract): `capture.csv` (rig or dome form),
//! an RTI `.lp` file, optional `capture.toml`.
//!
//! A capture folder is how images from any rig (or any outside tool) reach the
//! builder, so the reader is strict: everything that can be wrong is found by
//! [`FolderRig::open`] (table syntax, numbers, duplicate situations, files that
//! are missing, leave the folder, or have the wrong size) and reported as one
//! error naming the file, before a long build starts. Open reads only image
//! headers; pixels are decoded one frame at a time by [`FolderRig::load`], so
//! a build streams the folder instead of holding it.
//!
//! Decoding yields linear radiance: 8-bit images are sRGB-encoded unless
//! `capture.toml` says `transfer = "linear"`, 16-bit and float images are
//! linear unless it says `"srgb"` (the exact sRGB EOTF, IEC 61966-2-1).
//!
//! The other direction, [`CaptureWriter`] and [`TeeSource`], writes what any
//! rig delivers as a capture folder (`scan --keep-captures DIR`), so that
//! building the folder later reproduces the ABTF of the scan.

use crate::image_buf::ImageF32;
use crate::profile::Profile;
use crate::rig::{CaptureGeometry, DeclaredSensor, FrameInfo, FrameLight, FrameSource, RigError};
use image::{DynamicImage, ImageDecoder, ImageFormat, ImageReader};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Component, Path, PathBuf};
use std::sync::{LazyLock, Mutex};

/// Name of the table of a capture folder.
pub const CAPTURE_CSV: &str = "capture.csv";
/// Name of the optional geometry file of a capture folder.
pub const CAPTURE_TOML: &str = "capture.toml";

/// Most lights an `.lp` file may list (as RTI tools do).
const LP_MAX_LIGHTS: i64 = 1000;
/// Two angles or two unit directions closer than this are one situation.
const SAME_SITUATION_TOL: f64 = 1e-6;

/// How the stored code values of the images map to linear radiance.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Transfer {
    /// The sRGB EOTF (IEC 61966-2-1).
    Srgb,
    /// Code value / full scale.
    Linear,
}

/// Which table form the folder uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureForm {
    /// `file,theta_deg,rotary_deg`: LED arc and turntable.
    Rig,
    /// `file,light_x,light_y,light_z` (or an `.lp` file): fixed camera, no turntable.
    Dome,
}

/// `capture.toml`: every key optional, unknown keys rejected (a typo must not
/// silently fall back to a default geometry).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureToml {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation_center_px: Option<[f64; 2]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arc_azimuth_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub roi_px: Option<[u32; 4]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mm_per_px: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part_id: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfer: Option<Transfer>,
    /// Sensor bits (1..=16): what the camera digitised, whatever the file's
    /// container depth.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bit_depth: Option<u32>,
    /// Code value of a dark pixel in the files (0..255 for 8-bit files,
    /// 0..65535 for 16-bit ones, value units for float files); subtracted
    /// before anything else: reading = (code − black) / (white − black).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub black_level: Option<f64>,
    /// Code value of full scale (default: the file's largest code, 1.0 for
    /// float files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub white_level: Option<f64>,
    /// Full-well capacity, electrons.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub full_well_e: Option<f64>,
    /// Read noise, electrons RMS.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub read_noise_e: Option<f64>,
}

impl CaptureToml {
    /// The sensor the folder declares, if it declares any key of it.
    pub fn declared_sensor(&self) -> Option<DeclaredSensor> {
        let any = self.bit_depth.is_some()
            || self.black_level.is_some()
            || self.white_level.is_some()
            || self.full_well_e.is_some()
            || self.read_noise_e.is_some();
        any.then_some(DeclaredSensor {
            bit_depth: self.bit_depth,
            black_level: self.black_level,
            white_level: self.white_level,
            full_well_e: self.full_well_e,
            read_noise_e: self.read_noise_e,
        })
    }
}

/// A capture folder opened and validated; frames are decoded on demand.
#[derive(Debug, Clone)]
pub struct FolderRig {
    /// The folder as given (for messages and `describe`).
    dir: PathBuf,
    form: CaptureForm,
    geometry: CaptureGeometry,
    frames: Vec<FrameInfo>,
    /// Resolved (canonical) image paths, one per frame.
    files: Vec<PathBuf>,
    /// The `transfer` of capture.toml; `None` = per bit depth.
    transfer: Option<Transfer>,
    /// The sensor keys of capture.toml.
    sensor: Option<DeclaredSensor>,
}

/// One row of capture.csv or one light of the .lp file, before the images
/// are looked at.
struct Row {
    /// Line in the table file (1-based), for messages.
    line: u64,
    file: String,
    light: FrameLight,
    intensity: Option<[f64; 3]>,
    exposure_s: Option<f64>,
}

fn invalid(path: &Path, message: impl Into<String>) -> RigError {
    RigError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn io_err(path: &Path, source: std::io::Error) -> RigError {
    RigError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl FolderRig {
    /// Open a capture folder. Geometry comes from `capture.toml`, then from
    /// `profile` (if given), then from defaults: rotation centre = image
    /// centre, ROI = the largest square centred on the rotation centre that
    /// stays inside the image at every rotary angle present (the whole image
    /// for the dome form), `mm_per_px` = 1, `part_id` = the folder name.
    pub fn open(dir: &Path, profile: Option<&Profile>) -> Result<FolderRig, RigError> {
        let root = fs::canonicalize(dir).map_err(|e| io_err(dir, e))?;
        if !root.is_dir() {
            return Err(invalid(dir, "not a directory"));
        }
        let csv_path = dir.join(CAPTURE_CSV);
        let (table_path, form, rows) = if csv_path.exists() {
            let (form, rows) = read_capture_csv(&csv_path)?;
            (csv_path, form, rows)
        } else {
            let lp = find_lp(dir)?;
            let rows = read_lp(&lp)?;
            (lp, CaptureForm::Dome, rows)
        };
        let toml_path = dir.join(CAPTURE_TOML);
        let toml = if toml_path.exists() {
            read_capture_toml(&toml_path)?
        } else {
            CaptureToml::default()
        };

        // Files: inside the folder, present, each listed once.
        let mut files = Vec::with_capacity(rows.len());
        let mut seen: HashMap<PathBuf, usize> = HashMap::new();
        for (i, row) in rows.iter().enumerate() {
            let path = resolve_file(&root, dir, &table_path, row)?;
            if let Some(&j) = seen.get(&path) {
                return Err(invalid(
                    &dir.join(&row.file),
                    format!(
                        "listed twice in {} (lines {} and {})",
                        table_path.display(),
                        rows[j].line,
                        row.line
                    ),
                ));
            }
            seen.insert(path.clone(), i);
            files.push(path);
        }
        check_duplicate_situations(dir, &table_path, &rows)?;

        // Headers only: size and colour of every image.
        let mut size: Option<(u32, u32, &str)> = None;
        let mut all_gray = true;
        for (row, path) in rows.iter().zip(&files) {
            let shown = dir.join(&row.file);
            let (w, h, gray) = probe_image(path, &shown)?;
            match size {
                None => size = Some((w, h, &row.file)),
                Some((w0, h0, first)) if (w, h) != (w0, h0) => {
                    return Err(invalid(
                        &shown,
                        format!("image is {w}x{h}, but {first} (the first image) is {w0}x{h0}"),
                    ));
                }
                Some(_) => {}
            }
            all_gray &= gray;
        }
        let Some((width, height, _)) = size else {
            return Err(invalid(&table_path, "lists no images"));
        };

        let rotaries: Vec<f64> = rows
            .iter()
            .map(|r| match r.light {
                FrameLight::Rig { rotary_deg, .. } => rotary_deg,
                FrameLight::Dome { .. } => 0.0,
            })
            .collect();
        let geometry = resolve_geometry(
            dir,
            &toml_path,
            &toml,
            profile,
            form,
            [width, height],
            if all_gray { 1 } else { 3 },
            &rotaries,
        )?;
        let frames = rows
            .into_iter()
            .map(|r| FrameInfo {
                label: r.file,
                light: r.light,
                intensity: r.intensity,
                exposure_s: r.exposure_s,
            })
            .collect();
        Ok(FolderRig {
            dir: dir.to_path_buf(),
            form,
            geometry,
            frames,
            files,
            transfer: toml.transfer,
            sensor: toml.declared_sensor(),
        })
    }

    /// The folder as given to `open`.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn form(&self) -> CaptureForm {
        self.form
    }

    /// The resolved image path of every frame.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The sensor keys of capture.toml (all `None` when it declares none).
    pub fn declared_sensor(&self) -> DeclaredSensor {
        self.sensor.unwrap_or_default()
    }

    /// The `transfer` key of capture.toml, if set.
    pub fn transfer(&self) -> Option<Transfer> {
        self.transfer
    }
}

impl FrameSource for FolderRig {
    fn geometry(&self) -> &CaptureGeometry {
        &self.geometry
    }

    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        let (Some(path), Some(frame)) = (self.files.get(index), self.frames.get(index)) else {
            return Err(RigError::Other(format!(
                "{}: frame index {index} out of range ({} frames)",
                self.dir.display(),
                self.frames.len()
            )));
        };
        let shown = self.dir.join(&frame.label);
        let (mut img, code_max) =
            decode_image_with_depth(path, &shown, self.transfer, self.geometry.channels)?;
        if let Some(s) = &self.sensor {
            apply_levels(&mut img, code_max, s.black_level, s.white_level, &shown)?;
        }
        let [w, h] = self.geometry.camera_px;
        if (img.width, img.height) != (w, h) {
            return Err(invalid(
                &shown,
                format!("image is {}x{}, expected {w}x{h}", img.width, img.height),
            ));
        }
        Ok(img)
    }

    fn describe(&self) -> String {
        format!("folder:{}", self.dir.display())
    }

    fn sensor(&self) -> Option<DeclaredSensor> {
        self.sensor
    }
}

/// Map decoded values through the declared black and white levels (code
/// values of a file whose largest code is `code_max`): reading =
/// (v − black) / (white − black), so a dark pixel reads 0 and full scale 1.
/// Readings below 0 (noise around the black level) are kept: clipping them
/// would bias dark means upward.
fn apply_levels(
    img: &mut ImageF32,
    code_max: f32,
    black: Option<f64>,
    white: Option<f64>,
    shown: &Path,
) -> Result<(), RigError> {
    if black.is_none() && white.is_none() {
        return Ok(());
    }
    let b = black.unwrap_or(0.0) / f64::from(code_max);
    let w = white.map_or(1.0, |w| w / f64::from(code_max));
    if !(w > b) {
        return Err(invalid(
            shown,
            format!(
                "white_level {} is not above black_level {} (code values of this file, largest code {code_max})",
                white.unwrap_or(f64::from(code_max)),
                black.unwrap_or(0.0)
            ),
        ));
    }
    let scale = (1.0 / (w - b)) as f32;
    let b = b as f32;
    for v in &mut img.data {
        *v = (*v - b) * scale;
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Tables

/// Columns capture.csv may have.
const CSV_COLUMNS: [&str; 11] = [
    "file",
    "theta_deg",
    "rotary_deg",
    "light_x",
    "light_y",
    "light_z",
    "intensity",
    "intensity_r",
    "intensity_g",
    "intensity_b",
    "exposure_s",
];

fn read_capture_csv(path: &Path) -> Result<(CaptureForm, Vec<Row>), RigError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .has_headers(true)
        .from_path(path)
        .map_err(|e| csv_error(path, e))?;
    let headers = rdr.headers().map_err(|e| csv_error(path, e))?.clone();
    let mut col: HashMap<&'static str, usize> = HashMap::new();
    for (i, name) in headers.iter().enumerate() {
        let name = name.to_ascii_lowercase();
        let Some(&known) = CSV_COLUMNS.iter().find(|c| **c == name) else {
            return Err(invalid(
                path,
                format!(
                    "unknown column `{name}` (known: {})",
                    CSV_COLUMNS.join(", ")
                ),
            ));
        };
        if col.insert(known, i).is_some() {
            return Err(invalid(path, format!("column `{name}` appears twice")));
        }
    }
    let has = |c: &str| col.contains_key(c);
    if !has("file") {
        return Err(invalid(path, "missing column `file`"));
    }
    let rig = has("theta_deg") || has("rotary_deg");
    let dome = has("light_x") || has("light_y") || has("light_z");
    let form = match (rig, dome) {
        (true, false) if has("theta_deg") && has("rotary_deg") => CaptureForm::Rig,
        (false, true) if has("light_x") && has("light_y") && has("light_z") => CaptureForm::Dome,
        (true, true) => {
            return Err(invalid(
                path,
                "has both rig columns (theta_deg, rotary_deg) and dome columns (light_x, light_y, light_z)",
            ));
        }
        _ => {
            return Err(invalid(
                path,
                "needs columns theta_deg,rotary_deg (rig form) or light_x,light_y,light_z (dome form)",
            ));
        }
    };
    let rgb = ["intensity_r", "intensity_g", "intensity_b"];
    let n_rgb = rgb.iter().filter(|c| has(c)).count();
    if n_rgb != 0 && n_rgb != 3 {
        return Err(invalid(
            path,
            "intensity_r, intensity_g and intensity_b must be given together",
        ));
    }
    if n_rgb == 3 && has("intensity") {
        return Err(invalid(
            path,
            "give either `intensity` or intensity_r,intensity_g,intensity_b, not both",
        ));
    }

    let mut rows = Vec::new();
    for record in rdr.records() {
        let record = record.map_err(|e| csv_error(path, e))?;
        let line = record.position().map_or(0, |p| p.line());
        let cell = |name: &str| col.get(name).and_then(|&i| record.get(i));
        let file = cell("file").unwrap_or_default().to_string();
        let at = |what: String| invalid(path, format!("line {line} ({file}): {what}"));
        let num = |name: &str| -> Result<f64, RigError> {
            let text = cell(name).unwrap_or_default();
            let v: f64 = text
                .parse()
                .map_err(|_| at(format!("{name} `{text}` is not a number")))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(at(format!("{name} `{text}` is not finite")))
            }
        };
        let positive = |name: &str| -> Result<f64, RigError> {
            let v = num(name)?;
            if v > 0.0 {
                Ok(v)
            } else {
                Err(at(format!("{name} = {v} must be > 0")))
            }
        };
        if file.is_empty() {
            return Err(at("empty file name".into()));
        }
        let light = match form {
            CaptureForm::Rig => {
                let theta_deg = num("theta_deg")?;
                if !(0.0..=90.0).contains(&theta_deg) {
                    return Err(at(format!("theta_deg = {theta_deg} is outside [0, 90]")));
                }
                FrameLight::Rig {
                    theta_deg,
                    rotary_deg: num("rotary_deg")?,
                }
            }
            CaptureForm::Dome => {
                let v = [num("light_x")?, num("light_y")?, num("light_z")?];
                FrameLight::Dome {
                    dir: unit_light(v).map_err(at)?,
                }
            }
        };
        let intensity = if n_rgb == 3 {
            Some([
                positive("intensity_r")?,
                positive("intensity_g")?,
                positive("intensity_b")?,
            ])
        } else if has("intensity") {
            let i = positive("intensity")?;
            Some([i; 3])
        } else {
            None
        };
        let exposure_s = if has("exposure_s") {
            Some(positive("exposure_s")?)
        } else {
            None
        };
        rows.push(Row {
            line,
            file,
            light,
            intensity,
            exposure_s,
        });
    }
    if rows.is_empty() {
        return Err(invalid(path, "lists no images"));
    }
    Ok((form, rows))
}

fn csv_error(path: &Path, e: csv::Error) -> RigError {
    match e.position() {
        Some(p) => invalid(path, format!("line {}: {e}", p.line())),
        None => invalid(path, e.to_string()),
    }
}

/// Normalize a dome light vector; it must be non-zero and not below the
/// sample plane (θ ≤ 90°).
fn unit_light(v: [f64; 3]) -> Result<[f64; 3], String> {
    let len = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if !len.is_finite() {
        return Err(format!("light vector {v:?} is not finite"));
    }
    if len < 1e-12 {
        return Err(format!("light vector {v:?} is zero"));
    }
    if v[2] < 0.0 {
        return Err(format!(
            "light vector {v:?} points below the sample plane (z < 0)"
        ));
    }
    Ok(v.map(|c| c / len))
}

/// The single `.lp` file of a folder without capture.csv.
fn find_lp(dir: &Path) -> Result<PathBuf, RigError> {
    let mut found = Vec::new();
    for entry in fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
        let entry = entry.map_err(|e| io_err(dir, e))?;
        let path = entry.path();
        let is_lp = path
            .extension()
            .is_some_and(|x| x.eq_ignore_ascii_case("lp"));
        if is_lp && path.is_file() {
            found.push(path);
        }
    }
    found.sort();
    match found.len() {
        1 => Ok(found.remove(0)),
        0 => Err(invalid(
            dir,
            format!("no {CAPTURE_CSV} and no .lp file: not a capture folder"),
        )),
        _ => Err(invalid(
            dir,
            format!(
                "no {CAPTURE_CSV} and several .lp files ({}): cannot tell which to use",
                found
                    .iter()
                    .filter_map(|p| p.file_name())
                    .map(|n| n.to_string_lossy())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// Parse an RTI light-position file: `N`, then N lines `file x y z` (the file
/// name may contain spaces: the last three tokens are the vector).
fn read_lp(path: &Path) -> Result<Vec<Row>, RigError> {
    let text = fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    // A UTF-8 byte-order mark (Windows editors write one), as capture.csv
    // accepts it.
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i as u64 + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    let Some((first_line, first)) = lines.next() else {
        return Err(invalid(path, "empty light file"));
    };
    let n: i64 = first.parse().map_err(|_| {
        invalid(
            path,
            format!("line {first_line}: light count `{first}` is not an integer"),
        )
    })?;
    if n <= 0 || n > LP_MAX_LIGHTS {
        return Err(invalid(
            path,
            format!("line {first_line}: light count {n} is outside 1..={LP_MAX_LIGHTS}"),
        ));
    }
    let mut rows = Vec::with_capacity(n as usize);
    for (line, text) in lines {
        let at = |what: String| invalid(path, format!("line {line}: {what}"));
        let mut rest = text;
        let mut v = [0.0f64; 3];
        for k in (0..3).rev() {
            let cut = rest
                .rfind(char::is_whitespace)
                .ok_or_else(|| at(format!("expected `file x y z`, got `{text}`")))?;
            let token = &rest[cut..].trim();
            v[k] = token
                .parse()
                .map_err(|_| at(format!("`{token}` is not a number")))?;
            rest = rest[..cut].trim_end();
        }
        let file = rest.to_string();
        if file.is_empty() {
            return Err(at(format!("expected `file x y z`, got `{text}`")));
        }
        let dir = unit_light(v).map_err(|m| at(format!("{file}: {m}")))?;
        rows.push(Row {
            line,
            file,
            light: FrameLight::Dome { dir },
            intensity: None,
            exposure_s: None,
        });
    }
    if rows.len() as i64 != n {
        return Err(invalid(
            path,
            format!(
                "line {first_line} announces {n} lights but the file lists {}",
                rows.len()
            ),
        ));
    }
    Ok(rows)
}

fn read_capture_toml(path: &Path) -> Result<CaptureToml, RigError> {
    let text = fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let t: CaptureToml = toml::from_str(&text).map_err(|e| {
        invalid(
            path,
            e.message().to_string() + &toml_location(&text, e.span()),
        )
    })?;
    if let Some(c) = t.rotation_center_px {
        if !c.iter().all(|v| v.is_finite()) {
            return Err(invalid(
                path,
                format!("rotation_center_px = {c:?} is not finite"),
            ));
        }
    }
    if let Some(a) = t.arc_azimuth_deg {
        if !a.is_finite() {
            return Err(invalid(
                path,
                format!("arc_azimuth_deg = {a} is not finite"),
            ));
        }
    }
    if let Some(m) = t.mm_per_px {
        if !(m.is_finite() && m > 0.0) {
            return Err(invalid(path, format!("mm_per_px = {m} must be > 0")));
        }
    }
    if let Some(r) = t.roi_px {
        if r[2] == 0 || r[3] == 0 {
            return Err(invalid(path, format!("roi_px = {r:?} has zero size")));
        }
    }
    if let Some(b) = t.bit_depth {
        if !(1..=16).contains(&b) {
            return Err(invalid(path, format!("bit_depth = {b} must be 1..=16")));
        }
    }
    for (key, v) in [
        ("black_level", t.black_level),
        ("read_noise_e", t.read_noise_e),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    path,
                    format!("{key} = {v} must be finite and >= 0"),
                ));
            }
        }
    }
    for (key, v) in [
        ("white_level", t.white_level),
        ("full_well_e", t.full_well_e),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(path, format!("{key} = {v} must be finite and > 0")));
            }
        }
    }
    if let (Some(b), Some(w)) = (t.black_level, t.white_level) {
        if w <= b {
            return Err(invalid(
                path,
                format!("white_level = {w} must be above black_level = {b}"),
            ));
        }
    }
    if t.black_level.is_some_and(|b| b > 0.0) && t.transfer == Some(Transfer::Srgb) {
        return Err(invalid(
            path,
            "black_level applies to linear images; it cannot be combined with transfer = \"srgb\"",
        ));
    }
    Ok(t)
}

/// " (line N)" for a TOML error span.
fn toml_location(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    span.map(|s| {
        let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
        format!(" (line {line})")
    })
    .unwrap_or_default()
}

// ---------------------------------------------------------------------------
// Files and situations

/// The canonical path of a row's image, which must lie inside the folder.
fn resolve_file(root: &Path, dir: &Path, table: &Path, row: &Row) -> Result<PathBuf, RigError> {
    let rel = Path::new(&row.file);
    let shown = dir.join(rel);
    let at = |what: &str| {
        invalid(
            rel,
            format!("{what} ({}, line {})", table.display(), row.line),
        )
    };
    if rel.is_absolute() || rel.has_root() {
        return Err(at(
            "absolute path: image files must be given relative to the capture folder",
        ));
    }
    if rel
        .components()
        .any(|c| matches!(c, Component::ParentDir | Component::Prefix(_)))
    {
        return Err(at("path leaves the capture folder (`..`)"));
    }
    let canon = match fs::canonicalize(root.join(rel)) {
        Ok(p) => p,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(invalid(
                &shown,
                format!("image not found ({}, line {})", table.display(), row.line),
            ));
        }
        Err(e) => return Err(io_err(&shown, e)),
    };
    if !canon.starts_with(root) {
        return Err(invalid(
            &shown,
            format!(
                "resolves to {}, outside the capture folder (symbolic link?)",
                canon.display()
            ),
        ));
    }
    if !canon.is_file() {
        return Err(invalid(&shown, "not a regular file"));
    }
    Ok(canon)
}

/// Angular distance of two angles in degrees, in [0, 180].
fn angle_between_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

fn check_duplicate_situations(dir: &Path, table: &Path, rows: &[Row]) -> Result<(), RigError> {
    for (j, b) in rows.iter().enumerate() {
        for a in &rows[..j] {
            let same = match (a.light, b.light) {
                (
                    FrameLight::Rig {
                        theta_deg: ta,
                        rotary_deg: ra,
                    },
                    FrameLight::Rig {
                        theta_deg: tb,
                        rotary_deg: rb,
                    },
                ) => {
                    (ta - tb).abs() <= SAME_SITUATION_TOL
                        && angle_between_deg(ra, rb) <= SAME_SITUATION_TOL
                }
                (FrameLight::Dome { dir: da }, FrameLight::Dome { dir: db }) => da
                    .iter()
                    .zip(&db)
                    .all(|(x, y)| (x - y).abs() <= SAME_SITUATION_TOL),
                _ => false,
            };
            if same {
                return Err(invalid(
                    &dir.join(&b.file),
                    format!(
                        "same lighting situation as {} ({}, lines {} and {})",
                        a.file,
                        table.display(),
                        a.line,
                        b.line
                    ),
                ));
            }
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------
// Geometry

#[allow(
    clippy::too_many_arguments,
    reason = "one call site, all inputs distinct"
)]
fn resolve_geometry(
    dir: &Path,
    toml_path: &Path,
    toml: &CaptureToml,
    profile: Option<&Profile>,
    form: CaptureForm,
    camera_px: [u32; 2],
    channels: u32,
    rotaries: &[f64],
) -> Result<CaptureGeometry, RigError> {
    let [w, h] = camera_px;
    let rig = profile.map(|p| &p.rig);
    // A profile's pixel geometry only means something for its camera size.
    let profile_px = |what: &str| -> Result<Option<&crate::profile::RigProfile>, RigError> {
        match (rig, profile) {
            (Some(r), Some(p)) if r.camera_px != camera_px => Err(invalid(
                p.source.as_deref().unwrap_or(Path::new(&p.name)),
                format!(
                    "profile camera is {}x{} but the images of {} are {w}x{h}; cannot take its {what}",
                    r.camera_px[0],
                    r.camera_px[1],
                    dir.display()
                ),
            )),
            _ => Ok(rig),
        }
    };
    let rotation_center_px = match toml.rotation_center_px {
        Some(c) => c,
        None => match profile_px("rotation centre")? {
            Some(r) => r.rotation_center_px,
            None => [(w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0],
        },
    };
    let arc_azimuth_deg = toml
        .arc_azimuth_deg
        .or(rig.map(|r| r.arc_azimuth_deg))
        .unwrap_or(0.0);
    let mm_per_px = toml.mm_per_px.or(rig.map(|r| r.mm_per_px)).unwrap_or(1.0);
    let (roi_px, roi_from) = match toml.roi_px {
        Some(r) => (r, toml_path.to_path_buf()),
        None => match profile_px("roi")? {
            Some(r) => (
                [r.roi.x, r.roi.y, r.roi.width, r.roi.height],
                profile
                    .and_then(|p| p.source.clone())
                    .unwrap_or_else(|| PathBuf::from("profile")),
            ),
            None => match form {
                CaptureForm::Dome => ([0, 0, w, h], dir.to_path_buf()),
                CaptureForm::Rig => (
                    crate::profile::default_roi(camera_px, rotation_center_px, rotaries).map(|r| r.to_array()).ok_or_else(|| {
                        invalid(
                            dir,
                            format!(
                                "rotation centre {rotation_center_px:?} leaves no region that stays inside the {w}x{h} images at every rotary angle; set roi_px in {CAPTURE_TOML}"
                            ),
                        )
                    })?,
                    dir.to_path_buf(),
                ),
            },
        },
    };
    if !crate::resample::roi_inside(roi_px, w, h) {
        return Err(invalid(
            &roi_from,
            format!("roi_px = {roi_px:?} does not lie inside the {w}x{h} images"),
        ));
    }
    let part_id = match &toml.part_id {
        Some(p) => p.clone(),
        None => fs::canonicalize(dir)
            .ok()
            .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "part".to_string()),
    };
    Ok(CaptureGeometry {
        camera_px,
        channels,
        rotation_center_px,
        arc_azimuth_deg,
        roi_px,
        mm_per_px,
        part_id,
    })
}

// ---------------------------------------------------------------------------
// Images

/// Exact sRGB EOTF (IEC 61966-2-1): code value in [0, 1] to linear.
pub fn srgb_to_linear(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

static SRGB8: LazyLock<[f32; 256]> =
    LazyLock::new(|| std::array::from_fn(|i| srgb_to_linear(i as f64 / 255.0) as f32));
static LINEAR8: LazyLock<[f32; 256]> = LazyLock::new(|| std::array::from_fn(|i| i as f32 / 255.0));

/// Width, height and whether the image is grey, from its header.
fn probe_image(path: &Path, shown: &Path) -> Result<(u32, u32, bool), RigError> {
    let reader = open_reader(path, shown)?;
    let format = reader.format();
    match reader.into_decoder() {
        Ok(dec) => {
            let (w, h) = dec.dimensions();
            Ok((w, h, !dec.color_type().has_color()))
        }
        Err(e) => {
            if format == Some(ImageFormat::Tiff) {
                if let Ok((w, h, gray, _)) = tiff_float_header(path) {
                    return Ok((w, h, gray));
                }
            }
            Err(image_err(shown, &e))
        }
    }
}

fn open_reader(
    path: &Path,
    shown: &Path,
) -> Result<ImageReader<std::io::BufReader<fs::File>>, RigError> {
    ImageReader::open(path)
        .map_err(|e| io_err(shown, e))?
        .with_guessed_format()
        .map_err(|e| io_err(shown, e))
}

fn image_err(shown: &Path, e: &image::ImageError) -> RigError {
    RigError::Image {
        path: shown.to_path_buf(),
        message: e.to_string(),
    }
}

/// Decode one image to linear f32 with `channels` channels (1, or 3 with
/// grey replicated); alpha is dropped.
fn decode_image(
    path: &Path,
    shown: &Path,
    transfer: Option<Transfer>,
    channels: u32,
) -> Result<ImageF32, RigError> {
    decode_image_with_depth(path, shown, transfer, channels).map(|(img, _)| img)
}

/// [`decode_image`] and the file's largest code (255 for 8-bit samples,
/// 65535 for 16-bit ones, 1 for float samples): what `black_level` and
/// `white_level` are measured in.
fn decode_image_with_depth(
    path: &Path,
    shown: &Path,
    transfer: Option<Transfer>,
    channels: u32,
) -> Result<(ImageF32, f32), RigError> {
    let reader = open_reader(path, shown)?;
    let format = reader.format();
    let img = match reader.decode() {
        Ok(img) => img,
        Err(e) => {
            if format == Some(ImageFormat::Tiff) {
                if let Ok(img) = decode_tiff_float(path, transfer, channels) {
                    return Ok((img, 1.0));
                }
            }
            return Err(image_err(shown, &e));
        }
    };
    let (w, h) = (img.width(), img.height());
    let color = img.color().has_color();
    if color && channels == 1 {
        return Err(invalid(
            shown,
            "colour image in a capture whose images were all grey when opened",
        ));
    }
    let out_ch = channels as usize;
    let mut data = Vec::with_capacity(w as usize * h as usize * out_ch);
    let lut8 = match transfer.unwrap_or(Transfer::Srgb) {
        Transfer::Srgb => &*SRGB8,
        Transfer::Linear => &*LINEAR8,
    };
    // 16-bit and float: linear unless told otherwise.
    let wide = |v: f32| match transfer {
        Some(Transfer::Srgb) => srgb_to_linear(f64::from(v)) as f32,
        _ => v,
    };
    let w16 = |v: u16| wide(f32::from(v) / 65535.0);
    let code_max = match &img {
        DynamicImage::ImageLuma8(_)
        | DynamicImage::ImageLumaA8(_)
        | DynamicImage::ImageRgb8(_)
        | DynamicImage::ImageRgba8(_) => 255.0,
        DynamicImage::ImageLuma16(_)
        | DynamicImage::ImageLumaA16(_)
        | DynamicImage::ImageRgb16(_)
        | DynamicImage::ImageRgba16(_) => 65535.0,
        _ => 1.0,
    };
    match &img {
        DynamicImage::ImageLuma8(b) => {
            fill(b.as_raw(), 1, 1, out_ch, |v| lut8[v as usize], &mut data)
        }
        DynamicImage::ImageLumaA8(b) => {
            fill(b.as_raw(), 2, 1, out_ch, |v| lut8[v as usize], &mut data)
        }
        DynamicImage::ImageRgb8(b) => {
            fill(b.as_raw(), 3, 3, out_ch, |v| lut8[v as usize], &mut data)
        }
        DynamicImage::ImageRgba8(b) => {
            fill(b.as_raw(), 4, 3, out_ch, |v| lut8[v as usize], &mut data)
        }
        DynamicImage::ImageLuma16(b) => fill(b.as_raw(), 1, 1, out_ch, w16, &mut data),
        DynamicImage::ImageLumaA16(b) => fill(b.as_raw(), 2, 1, out_ch, w16, &mut data),
        DynamicImage::ImageRgb16(b) => fill(b.as_raw(), 3, 3, out_ch, w16, &mut data),
        DynamicImage::ImageRgba16(b) => fill(b.as_raw(), 4, 3, out_ch, w16, &mut data),
        DynamicImage::ImageRgb32F(b) => fill(b.as_raw(), 3, 3, out_ch, wide, &mut data),
        DynamicImage::ImageRgba32F(b) => fill(b.as_raw(), 4, 3, out_ch, wide, &mut data),
        other => {
            // A layout this code does not know: go through float RGB.
            let b = other.to_rgb32f();
            fill(b.as_raw(), 3, 3, out_ch, wide, &mut data)
        }
    }
    Ok((
        ImageF32 {
            width: w,
            height: h,
            channels,
            data,
        },
        code_max,
    ))
}

/// Append the colour samples of interleaved `src` (`stride` samples per
/// pixel, the first `color` of them colour: 1 grey or 3 RGB) as `out_ch`
/// linear channels.
#[inline]
fn fill<T: Copy>(
    src: &[T],
    stride: usize,
    color: usize,
    out_ch: usize,
    f: impl Fn(T) -> f32,
    out: &mut Vec<f32>,
) {
    match (color, out_ch) {
        (1, 1) => out.extend(src.chunks_exact(stride).map(|p| f(p[0]))),
        (1, _) => {
            for p in src.chunks_exact(stride) {
                let v = f(p[0]);
                out.extend(std::iter::repeat_n(v, out_ch));
            }
        }
        _ => {
            for p in src.chunks_exact(stride) {
                out.extend(p[..3].iter().map(|&v| f(v)));
            }
        }
    }
}

/// Header of a float TIFF the `image` crate does not decode (grey f32).
fn tiff_float_header(path: &Path) -> Result<(u32, u32, bool, tiff::ColorType), String> {
    let file = fs::File::open(path).map_err(|e| e.to_string())?;
    let mut dec =
        tiff::decoder::Decoder::new(std::io::BufReader::new(file)).map_err(|e| e.to_string())?;
    let (w, h) = dec.dimensions().map_err(|e| e.to_string())?;
    let ct = dec.colortype().map_err(|e| e.to_string())?;
    match ct {
        tiff::ColorType::Gray(32) | tiff::ColorType::GrayA(32) => Ok((w, h, true, ct)),
        tiff::ColorType::RGB(32) | tiff::ColorType::RGBA(32) => Ok((w, h, false, ct)),
        _ => Err(format!("unsupported TIFF colour type {ct:?}")),
    }
}

/// Decode a 32-bit float TIFF with the `tiff` crate (linear unless `srgb`).
fn decode_tiff_float(
    path: &Path,
    transfer: Option<Transfer>,
    channels: u32,
) -> Result<ImageF32, String> {
    let (w, h, gray, ct) = tiff_float_header(path)?;
    if !gray && channels == 1 {
        return Err("colour image in a grey capture".into());
    }
    let file = fs::File::open(path).map_err(|e| e.to_string())?;
    let mut dec =
        tiff::decoder::Decoder::new(std::io::BufReader::new(file)).map_err(|e| e.to_string())?;
    let tiff::decoder::DecodingResult::F32(samples) =
        dec.read_image().map_err(|e| e.to_string())?
    else {
        return Err("TIFF samples are not 32-bit floats".into());
    };
    let stride = match ct {
        tiff::ColorType::Gray(_) => 1,
        tiff::ColorType::GrayA(_) => 2,
        tiff::ColorType::RGB(_) => 3,
        _ => 4,
    };
    if samples.len() != w as usize * h as usize * stride {
        return Err("TIFF sample count does not match its size".into());
    }
    let f = |v: f32| match transfer {
        Some(Transfer::Srgb) => srgb_to_linear(f64::from(v)) as f32,
        _ => v,
    };
    let mut data = Vec::with_capacity(w as usize * h as usize * channels as usize);
    fill(
        &samples,
        stride,
        if gray { 1 } else { 3 },
        channels as usize,
        f,
        &mut data,
    );
    Ok(ImageF32 {
        width: w,
        height: h,
        channels,
        data,
    })
}

// ---------------------------------------------------------------------------
// Writing capture folders

/// Writes frames as a capture folder: each frame as it arrives (16-bit
/// linear PNG, or 32-bit float TIFF when a value lies outside [0, 1]), then
/// `capture.csv` and `capture.toml` at [`CaptureWriter::finish`]. Every file
/// is written to a temporary name and renamed, so a reader never sees half a
/// file. `write_frame` may be called from several threads.
pub struct CaptureWriter {
    dir: PathBuf,
    /// File name written for each frame, once written.
    names: Mutex<Vec<Option<String>>>,
}

impl CaptureWriter {
    /// Create (if needed) `dir` for `frame_count` frames.
    pub fn create(dir: &Path, frame_count: usize) -> Result<Self, RigError> {
        fs::create_dir_all(dir).map_err(|e| io_err(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            names: Mutex::new(vec![None; frame_count]),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Write frame `index` (linear readings; stored as value × 65535 rounded
    /// in a 16-bit PNG when all values lie in [0, 1]). Returns the file name.
    pub fn write_frame(&self, index: usize, image: &ImageF32) -> Result<String, RigError> {
        let count = lock(&self.names).len();
        if index >= count {
            return Err(RigError::Other(format!(
                "{}: frame index {index} out of range ({count} frames)",
                self.dir.display()
            )));
        }
        let name = frame_file_name(index, image)?;
        write_frame_file(&self.dir.join(&name), image)?;
        lock(&self.names)[index] = Some(name.clone());
        Ok(name)
    }

    /// Write `capture.csv` (rig or dome form, with `intensity` and
    /// `exposure_s` columns when any frame has them) and `capture.toml`
    /// (geometry, `transfer = "linear"`). Every frame must have been written.
    pub fn finish(self, geometry: &CaptureGeometry, frames: &[FrameInfo]) -> Result<(), RigError> {
        // The names are consistent after every statement, so a panic in
        // another writer thread does not make them wrong.
        let names = self.names.into_inner().unwrap_or_else(|e| e.into_inner());
        let csv_path = self.dir.join(CAPTURE_CSV);
        if names.len() != frames.len() {
            return Err(invalid(
                &csv_path,
                format!(
                    "{} frames described, {} expected",
                    frames.len(),
                    names.len()
                ),
            ));
        }
        let rows: Vec<(&str, &FrameInfo)> = names
            .iter()
            .zip(frames)
            .enumerate()
            .map(|(i, (n, f))| {
                n.as_deref()
                    .map(|n| (n, f))
                    .ok_or_else(|| invalid(&csv_path, format!("frame {i} was never written")))
            })
            .collect::<Result<_, _>>()?;
        let bytes = capture_table(&csv_path, &rows)?;
        write_atomic(&csv_path, |file| file.write_all(&bytes))?;
        let toml_path = self.dir.join(CAPTURE_TOML);
        let text = capture_toml_text(&toml_path, geometry, Some(Transfer::Linear))?;
        write_atomic(&toml_path, |file| file.write_all(text.as_bytes()))
    }
}

/// The file name [`CaptureWriter`] gives frame `index`: `frame_NNNN.png`
/// (16-bit) when every value lies in [0, 1], else `frame_NNNN.tif` (float).
pub(crate) fn frame_file_name(index: usize, image: &ImageF32) -> Result<String, RigError> {
    let ch = image.channels;
    if ch != 1 && ch != 3 {
        return Err(RigError::Other(format!(
            "cannot store {ch}-channel frames (1 or 3)"
        )));
    }
    let in_range = image.data.iter().all(|v| (0.0..=1.0).contains(v));
    Ok(format!(
        "frame_{index:04}.{}",
        if in_range { "png" } else { "tif" }
    ))
}

/// Write a linear frame atomically: a 16-bit PNG (value × 65535, rounded)
/// for a `.png` path, a 32-bit float TIFF otherwise.
pub(crate) fn write_frame_file(path: &Path, image: &ImageF32) -> Result<(), RigError> {
    let ch = image.channels;
    if ch != 1 && ch != 3 {
        return Err(invalid(
            path,
            format!("cannot store {ch}-channel frames (1 or 3)"),
        ));
    }
    let png = path.extension().is_some_and(|e| e == "png");
    if png && !image.data.iter().all(|v| (0.0..=1.0).contains(v)) {
        return Err(invalid(path, "values outside [0, 1] need a float TIFF"));
    }
    let (w, h) = (image.width, image.height);
    write_atomic(path, |file| {
        if png {
            let q: Vec<u16> = image
                .data
                .iter()
                .map(|&v| (f64::from(v) * 65535.0).round() as u16)
                .collect();
            let enc = image::codecs::png::PngEncoder::new(file);
            let res = if ch == 1 {
                image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w, h, q)
                    .map(|b| b.write_with_encoder(enc))
            } else {
                image::ImageBuffer::<image::Rgb<u16>, _>::from_raw(w, h, q)
                    .map(|b| b.write_with_encoder(enc))
            };
            match res {
                Some(r) => r.map_err(std::io::Error::other),
                None => Err(std::io::Error::other("image buffer size mismatch")),
            }
        } else {
            let mut enc = tiff::encoder::TiffEncoder::new(file).map_err(std::io::Error::other)?;
            if ch == 1 {
                enc.write_image::<tiff::encoder::colortype::Gray32Float>(w, h, &image.data)
            } else {
                enc.write_image::<tiff::encoder::colortype::RGB32Float>(w, h, &image.data)
            }
            .map_err(std::io::Error::other)
        }
    })
}

/// `capture.csv` of `rows` (file name, frame) in the order given: rig or
/// dome form, with `intensity` and `exposure_s` columns when any frame has
/// them. `csv_path` is for messages.
pub(crate) fn capture_table(
    csv_path: &Path,
    rows: &[(&str, &FrameInfo)],
) -> Result<Vec<u8>, RigError> {
    let frames = || rows.iter().map(|(_, f)| *f);
    let rig = frames().all(|f| matches!(f.light, FrameLight::Rig { .. }));
    let dome = frames().all(|f| matches!(f.light, FrameLight::Dome { .. }));
    if !rig && !dome {
        return Err(invalid(csv_path, "frames mix rig and dome lights"));
    }
    let any_intensity = frames().any(|f| f.intensity.is_some());
    let grey_intensity = frames().all(|f| f.intensity.is_none_or(|i| i[0] == i[1] && i[1] == i[2]));
    let any_exposure = frames().any(|f| f.exposure_s.is_some());

    let mut header: Vec<&str> = vec!["file"];
    header.extend(if rig {
        &["theta_deg", "rotary_deg"][..]
    } else {
        &["light_x", "light_y", "light_z"][..]
    });
    if any_intensity {
        header.extend(if grey_intensity {
            &["intensity"][..]
        } else {
            &["intensity_r", "intensity_g", "intensity_b"][..]
        });
    }
    if any_exposure {
        header.push("exposure_s");
    }
    let mut table = csv::Writer::from_writer(Vec::new());
    let csv_err = |e: csv::Error| invalid(csv_path, e.to_string());
    table.write_record(&header).map_err(csv_err)?;
    for (name, f) in rows {
        // `{}` prints the shortest text that parses back to the same f64.
        let mut rec: Vec<String> = vec![name.to_string()];
        match f.light {
            FrameLight::Rig {
                theta_deg,
                rotary_deg,
            } => rec.extend([theta_deg.to_string(), rotary_deg.to_string()]),
            FrameLight::Dome { dir } => rec.extend(dir.map(|v| v.to_string())),
        }
        if any_intensity {
            let i = f.intensity.unwrap_or([1.0; 3]);
            let n = if grey_intensity { 1 } else { 3 };
            rec.extend(i[..n].iter().map(|v| v.to_string()));
        }
        if any_exposure {
            rec.push(f.exposure_s.unwrap_or(1.0).to_string());
        }
        table.write_record(&rec).map_err(csv_err)?;
    }
    table
        .into_inner()
        .map_err(|e| invalid(csv_path, e.to_string()))
}

/// `capture.toml` holding every key of `geometry` and `transfer`.
pub(crate) fn capture_toml_text(
    toml_path: &Path,
    geometry: &CaptureGeometry,
    transfer: Option<Transfer>,
) -> Result<String, RigError> {
    let t = CaptureToml {
        rotation_center_px: Some(geometry.rotation_center_px),
        arc_azimuth_deg: Some(geometry.arc_azimuth_deg),
        roi_px: Some(geometry.roi_px),
        mm_per_px: Some(geometry.mm_per_px),
        part_id: Some(geometry.part_id.clone()),
        transfer,
        ..CaptureToml::default()
    };
    toml::to_string(&t).map_err(|e| invalid(toml_path, e.to_string()))
}

/// Decode an image completely (not just its header), as a resumed scan
/// checks every frame it keeps: width, height and whether it is grey. A
/// truncated or corrupt file is an error.
pub fn verify_image(path: &Path) -> Result<(u32, u32, bool), RigError> {
    let img = load_image_linear(path, None)?;
    Ok((img.width, img.height, img.channels == 1))
}

/// Decode one image file to linear radiance as a capture folder does (per
/// `transfer`; `None`: 8-bit sRGB, 16-bit and float linear), grey images as
/// one channel, colour as three.
pub fn load_image_linear(path: &Path, transfer: Option<Transfer>) -> Result<ImageF32, RigError> {
    let (_, _, gray) = probe_image(path, path)?;
    decode_image(path, path, transfer, if gray { 1 } else { 3 })
}

/// Read `capture.toml` of a folder with the checks [`FolderRig::open`]
/// applies; a missing file is the empty table.
pub fn read_capture_toml_of(dir: &Path) -> Result<CaptureToml, RigError> {
    let path = dir.join(CAPTURE_TOML);
    if path.exists() {
        read_capture_toml(&path)
    } else {
        Ok(CaptureToml::default())
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // Plain bookkeeping, consistent after every statement: a panic elsewhere
    // while it was held does not corrupt it.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// Write `path` through a temporary file beside it, synced, then renamed.
fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut BufWriter<fs::File>) -> std::io::Result<()>,
) -> Result<(), RigError> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut file = BufWriter::new(fs::File::create(&tmp)?);
        write(&mut file)?;
        let file = file.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = fs::remove_file(&tmp);
        return Err(io_err(path, e));
    }
    Ok(())
}

/// A [`FrameSource`] that passes another one through and writes every frame
/// it loads into a capture folder (`scan --keep-captures DIR`). Call
/// [`TeeSource::finish`] after the build to write the tables.
pub struct TeeSource<'a> {
    inner: &'a dyn FrameSource,
    writer: CaptureWriter,
}

impl<'a> TeeSource<'a> {
    pub fn new(inner: &'a dyn FrameSource, dir: &Path) -> Result<Self, RigError> {
        let writer = CaptureWriter::create(dir, inner.frames().len())?;
        Ok(Self { inner, writer })
    }

    /// Write capture.csv and capture.toml; every frame must have been loaded.
    pub fn finish(self) -> Result<(), RigError> {
        self.writer
            .finish(self.inner.geometry(), self.inner.frames())
    }
}

impl FrameSource for TeeSource<'_> {
    fn geometry(&self) -> &CaptureGeometry {
        self.inner.geometry()
    }

    fn frames(&self) -> &[FrameInfo] {
        self.inner.frames()
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        let img = self.inner.load(index)?;
        self.writer.write_frame(index, &img)?;
        Ok(img)
    }

    fn describe(&self) -> String {
        self.inner.describe()
    }
    fn sensor(&self) -> Option<crate::rig::DeclaredSensor> {
        self.inner.sensor()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, name: &str, text: &str) {
        fs::write(dir.join(name), text).unwrap();
    }

    fn gray8(dir: &Path, name: &str, w: u32, h: u32, f: impl Fn(u32, u32) -> u8) {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([f(x, y)]))
            .save(dir.join(name))
            .unwrap();
    }

    #[test]
    fn srgb_lut_is_the_exact_eotf() {
        for i in 0..256 {
            let v = i as f64 / 255.0;
            let want = if v <= 0.04045 {
                v / 12.92
            } else {
                ((v + 0.055) / 1.055).powf(2.4)
            };
            assert_eq!(SRGB8[i], want as f32, "code {i}");
        }
        assert_eq!(SRGB8[0], 0.0);
        assert_eq!(SRGB8[255], 1.0);
    }

    #[test]
    fn lp_names_may_contain_spaces() {
        let tmp = tempfile::tempdir().unwrap();
        let lp = tmp.path().join("a.lp");
        fs::write(&lp, "2\nmy  image 1.png 0 0 2\r\nb.png\t0.6 0 0.8\n\n").unwrap();
        let rows = read_lp(&lp).unwrap();
        assert_eq!(rows[0].file, "my  image 1.png");
        assert_eq!(
            rows[0].light,
            FrameLight::Dome {
                dir: [0.0, 0.0, 1.0]
            }
        );
        assert_eq!(rows[1].file, "b.png");
        assert_eq!(rows[1].line, 3);
    }

    #[test]
    fn lp_accepts_a_utf8_bom() {
        let tmp = tempfile::tempdir().unwrap();
        let lp = tmp.path().join("a.lp");
        fs::write(&lp, "\u{feff}1\r\na.png 0 0 1\r\n").unwrap();
        let rows = read_lp(&lp).unwrap();
        assert_eq!(rows.len(), 1);
        assert_eq!(rows[0].file, "a.png");
    }

    #[test]
    fn lp_rejects_bad_counts_and_vectors() {
        let tmp = tempfile::tempdir().unwrap();
        let lp = tmp.path().join("a.lp");
        for (text, needle) in [
            ("0\n", "outside 1..=1000"),
            ("1001\n", "outside 1..=1000"),
            ("x\n", "not an integer"),
            ("2\na.png 0 0 1\n", "announces 2"),
            ("1\na.png 0 0 0\n", "zero"),
            ("1\na.png 0 nan 1\n", "not finite"),
            ("1\na.png 0 1\n", "expected `file x y z`"),
            ("1\na.png 0 x 1\n", "not a number"),
        ] {
            fs::write(&lp, text).unwrap();
            let err = read_lp(&lp)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(
                err.contains(needle) && err.contains("a.lp"),
                "{text:?}: {err}"
            );
        }
    }

    #[test]
    fn rig_folder_defaults_and_gray_channels() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        gray8(d, "a.png", 20, 10, |x, _| x as u8 * 10);
        gray8(d, "b.png", 20, 10, |_, y| y as u8 * 10);
        write(
            d,
            CAPTURE_CSV,
            " file , theta_deg , rotary_deg , exposure_s\n a.png , 30 , 0 , 0.5\nb.png,30,90,0.25\n",
        );
        let rig = FolderRig::open(d, None).unwrap();
        let g = rig.geometry();
        assert_eq!(g.camera_px, [20, 10]);
        assert_eq!(g.channels, 1);
        assert_eq!(g.rotation_center_px, [9.5, 4.5]);
        assert_eq!(g.roi_px, [5, 0, 10, 10]);
        assert_eq!(g.mm_per_px, 1.0);
        assert_eq!(rig.frames()[1].exposure_s, Some(0.25));
        let img = rig.load(0).unwrap();
        assert_eq!(img.pixel(3, 0)[0], SRGB8[30], "8-bit is sRGB by default");
    }

    #[test]
    fn toml_overrides_profile_defaults_and_sets_transfer() {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        image::RgbImage::from_pixel(8, 8, image::Rgb([51, 102, 204]))
            .save(d.join("c.png"))
            .unwrap();
        write(
            d,
            CAPTURE_CSV,
            "file,light_x,light_y,light_z,intensity_r,intensity_g,intensity_b\nc.png,0,0,2,1,2,4\n",
        );
        write(
            d,
            CAPTURE_TOML,
            "roi_px = [1, 2, 3, 4]\nmm_per_px = 0.5\npart_id = \"P-1\"\ntransfer = \"linear\"\n",
        );
        let rig = FolderRig::open(d, None).unwrap();
        let g = rig.geometry();
        assert_eq!(
            (g.roi_px, g.mm_per_px, g.part_id.as_str()),
            ([1, 2, 3, 4], 0.5, "P-1")
        );
        assert_eq!(g.channels, 3);
        assert_eq!(rig.frames()[0].intensity, Some([1.0, 2.0, 4.0]));
        assert_eq!(
            rig.frames()[0].light,
            FrameLight::Dome {
                dir: [0.0, 0.0, 1.0]
            }
        );
        assert_eq!(rig.load(0).unwrap().pixel(0, 0), &[0.2, 0.4, 0.8]);
    }

    #[test]
    fn geometry_comes_from_toml_then_profile_then_defaults() {
        let profile = Profile::builtin("quick").expect("quick profile");
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        let [w, h] = profile.rig.camera_px;
        gray8(d, "a.png", w, h, |_, _| 9);
        write(d, CAPTURE_CSV, "file,theta_deg,rotary_deg\na.png,10,45\n");
        // No capture.toml: the profile's geometry.
        let g = FolderRig::open(d, Some(&profile))
            .unwrap()
            .geometry()
            .clone();
        assert_eq!(g.rotation_center_px, profile.rig.rotation_center_px);
        assert_eq!(g.roi_px, profile.rig.roi.to_array());
        assert_eq!(g.mm_per_px, profile.rig.mm_per_px);
        assert_eq!(g.arc_azimuth_deg, profile.rig.arc_azimuth_deg);
        // capture.toml wins key by key.
        write(
            d,
            CAPTURE_TOML,
            "mm_per_px = 0.25\narc_azimuth_deg = 90.0\n",
        );
        let g = FolderRig::open(d, Some(&profile))
            .unwrap()
            .geometry()
            .clone();
        assert_eq!((g.mm_per_px, g.arc_azimuth_deg), (0.25, 90.0));
        assert_eq!(g.roi_px, profile.rig.roi.to_array());
        // Images of another size: the profile's pixel geometry does not apply.
        gray8(d, "a.png", w + 2, h, |_, _| 9);
        let err = FolderRig::open(d, Some(&profile)).unwrap_err().to_string();
        assert!(err.contains("profile camera"), "{err}");
        write(
            d,
            CAPTURE_TOML,
            "rotation_center_px = [96.5, 95.5]\nroi_px = [40, 40, 100, 100]\n",
        );
        let g = FolderRig::open(d, Some(&profile))
            .unwrap()
            .geometry()
            .clone();
        assert_eq!(g.roi_px, [40, 40, 100, 100]);
    }

    #[test]
    fn capture_writer_round_trips_frames() {
        struct Two(CaptureGeometry, Vec<FrameInfo>);
        impl FrameSource for Two {
            fn geometry(&self) -> &CaptureGeometry {
                &self.0
            }
            fn frames(&self) -> &[FrameInfo] {
                &self.1
            }
            fn load(&self, i: usize) -> Result<ImageF32, RigError> {
                let mut img = ImageF32::new(5, 4, self.0.channels);
                for (k, v) in img.data.iter_mut().enumerate() {
                    // Frame 1 goes above full scale: stored as float TIFF.
                    *v = (k as f32 * 0.013 + i as f32 * 0.9) % 1.7;
                }
                Ok(img)
            }
            fn describe(&self) -> String {
                "two".into()
            }
        }
        for channels in [1, 3] {
            let geom = CaptureGeometry {
                camera_px: [5, 4],
                channels,
                rotation_center_px: [2.25, 1.5],
                arc_azimuth_deg: 12.5,
                roi_px: [1, 1, 3, 2],
                mm_per_px: 0.05,
                part_id: "rt \"x\"".into(),
            };
            let frames = (0..2)
                .map(|i| FrameInfo {
                    label: format!("s{i}"),
                    light: FrameLight::Rig {
                        theta_deg: 10.0 + i as f64 / 3.0,
                        rotary_deg: 0.1 * i as f64,
                    },
                    intensity: (i == 1).then_some([1.0, 0.9, 1.1]),
                    exposure_s: Some(0.001 * (i + 1) as f64),
                })
                .collect();
            let src = Two(geom, frames);
            let tmp = tempfile::tempdir().unwrap();
            let tee = TeeSource::new(&src, tmp.path()).unwrap();
            let loaded: Vec<_> = (0..2).map(|i| tee.load(i).unwrap()).collect();
            tee.finish().unwrap();
            let rig = FolderRig::open(tmp.path(), None).unwrap();
            let mut g = rig.geometry().clone();
            assert_eq!(g.channels, channels);
            g.channels = src.0.channels;
            assert_eq!(&g, &src.0);
            for (i, want) in loaded.iter().enumerate() {
                let (a, b) = (&src.1[i], &rig.frames()[i]);
                // A frame without intensity is written as intensity 1: the same division.
                let eff = |f: &FrameInfo| (f.light, f.intensity.unwrap_or([1.0; 3]), f.exposure_s);
                assert_eq!(eff(a), eff(b), "frame {i}");
                let got = rig.load(i).unwrap();
                let tol = if i == 0 { 0.5 / 65535.0 + 1e-7 } else { 0.0 };
                for (k, (x, y)) in want.data.iter().zip(&got.data).enumerate() {
                    assert!(
                        (x - y).abs() <= tol,
                        "frame {i} sample {k}: wrote {x}, read {y}"
                    );
                }
            }
            assert!(rig.files()[1].extension().is_some_and(|e| e == "tif"));
        }
    }
}
