//! The inspection results folder (DESIGN.md "Inspection results", contract).
//!
//! Files: `summary.json`, `defects.csv`, `situations.csv`, `anomaly.png`
//! (16-bit grey, stored value = round(score × `anomaly_scale`), clamped to
//! 65535), `mask.png` (8-bit, 255 = defect), and the extension
//! `defects/<id>.csv`, each defect's angular response. All images are in the
//! golden ABTF frame.
//!
//! The folder is written whole into a temporary sibling
//! (`.NAME.tmp-PID-N`) and swapped in with one rename (an atomic exchange
//! when an older results folder is there), so a reader, a crash, a full
//! disk or a kill never leaves files of two runs side by side: the folder
//! is the old one or the new one. An advisory lock (`.NAME.lock` beside it,
//! [`crate::fsutil::OutputLock`]) keeps two writers apart for the whole
//! comparison. Each run has a run id, in `summary.json` (`run_id`) and in
//! `run.json`, the folder's marker and manifest: size and CRC-32 of every
//! file of the run, which `report` checks ([`verify_run`]) before it
//! believes the folder. (The CSV headers are fixed by the contract, so the
//! run id of a CSV is its entry in the manifest.)
//!
//! The output path must be missing, an empty folder or a results folder of
//! ours (`run.json`, or an older folder holding only our files), else it is
//! refused, naming what is in it, unless `--force` ([`prepare_out`]).

use super::compare::{CompareError, CompareResult};
use super::defects::{self, DefectClass};
use crate::abtf::AbtfHeader;
use crate::golden::GoldenModel;
use crate::profile::{Profile, Resample};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The header of `defects.csv` (contract).
pub const DEFECTS_HEADER: [&str; 14] = [
    "id",
    "x",
    "y",
    "width",
    "height",
    "area_px",
    "area_mm2",
    "centroid_x",
    "centroid_y",
    "peak_score",
    "mean_score",
    "theta_deg",
    "phi_deg",
    "class",
];
/// The header of `situations.csv` (contract).
pub const SITUATIONS_HEADER: [&str; 5] = [
    "theta_deg",
    "phi_deg",
    "max_score",
    "mean_score",
    "defect_px",
];
/// The header of `defects/<id>.csv` (extension).
pub const RESPONSE_HEADER: [&str; 7] = [
    "theta_deg",
    "phi_deg",
    "mean_z",
    "mean_abs_z",
    "dipole_z",
    "scored_px",
    "over_low_px",
];
/// The marker and manifest of a results folder.
pub const RUN_FILE: &str = "run.json";
/// `format` of [`RUN_FILE`].
pub const RUN_FORMAT: &str = "abtf-inspect-results-run";
/// Every name a results folder of ours holds.
pub const RESULT_NAMES: [&str; 7] = [
    "summary.json",
    "defects.csv",
    "situations.csv",
    "anomaly.png",
    "mask.png",
    "defects",
    RUN_FILE,
];
/// `format` and `version` of `summary.json`.
pub const SUMMARY_FORMAT: &str = "abtf-inspect-results";
pub const SUMMARY_VERSION: u32 = 1;

/// What the summary says about the inputs.
pub struct SummaryContext<'a> {
    pub golden_dir: &'a Path,
    pub golden: &'a GoldenModel,
    pub sample_path: &'a Path,
    pub sample: &'a AbtfHeader,
    pub profile: &'a Profile,
    /// The settings the comparison used (the profile's, with calibrated
    /// thresholds where it sets none).
    pub inspection: &'a crate::profile::InspectionSettings,
    pub threshold_source: String,
    /// The scoring limits per situation.
    pub limits: &'a super::deviation::PlaneLimits,
    pub mm_per_px: f64,
    pub resample: Resample,
}

fn io_err(path: &Path, source: std::io::Error) -> CompareError {
    CompareError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// A fresh run id: UTC time, process and 32 random bits.
pub fn new_run_id() -> String {
    format!(
        "{}-{}-{:08x}",
        chrono::Utc::now().format("%Y%m%dT%H%M%S%.6fZ"),
        std::process::id(),
        rand::random::<u32>()
    )
}

/// `Ok` when `dir` (not empty) is a results folder of ours: it has our
/// `run.json`, or (written before `run.json` existed) our `summary.json`
/// and nothing but our files. `Err` says what else is in it.
pub fn is_results_folder(dir: &Path) -> Result<(), String> {
    let run = dir.join(RUN_FILE);
    if let Ok(text) = read_small(&run)
        && serde_json::from_slice::<Value>(&text)
            .ok()
            .and_then(|v| v.get("format").and_then(Value::as_str).map(str::to_owned))
            .as_deref()
            == Some(RUN_FORMAT)
    {
        return Ok(());
    }
    let ours_summary = read_small(&dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_slice::<Value>(&t).ok())
        .is_some_and(|v| v.get("format").and_then(Value::as_str) == Some(SUMMARY_FORMAT));
    let entries = std::fs::read_dir(dir).map_err(|e| format!("cannot be read: {e}"))?;
    let mut foreign: Vec<String> = entries
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !RESULT_NAMES.contains(&n.as_str()))
        .collect();
    foreign.sort();
    if ours_summary && foreign.is_empty() {
        return Ok(());
    }
    let shown: Vec<String> = foreign.iter().take(3).map(|n| format!("{n:?}")).collect();
    Err(if foreign.is_empty() {
        format!(
            "is not a results folder of compare (no {RUN_FILE}, and its summary.json is not ours)"
        )
    } else {
        format!(
            "is not a results folder of compare (no {RUN_FILE}) and holds {}{}",
            shown.join(", "),
            if foreign.len() > 3 {
                format!(" and {} more", foreign.len() - 3)
            } else {
                String::new()
            }
        )
    })
}

/// At most 16 MiB of a regular file (the files of a results folder are
/// small; a device or a FIFO is refused, never read without bound).
fn read_small(path: &Path) -> std::io::Result<Vec<u8>> {
    crate::fsutil::read_bounded(path, 16 << 20)
}

/// The output folder of a comparison, checked and locked.
#[derive(Debug)]
pub struct PreparedOut {
    /// Where the results go (a symbolic link resolved).
    pub path: PathBuf,
    /// Said when the given path was a symbolic link.
    pub note: Option<String>,
    /// Stale temporaries of earlier, killed runs that were removed.
    pub swept: Vec<PathBuf>,
    _lock: crate::fsutil::OutputLock,
}

/// Check `out_dir` against the output rules (missing, empty, or a results
/// folder of ours; anything else only with `force`), take its lock and
/// sweep stale temporaries of killed runs.
pub fn prepare_out(out_dir: &Path, force: bool) -> Result<PreparedOut, CompareError> {
    use crate::fsutil::{OutputKind, OutputLock, check_output, parent_of, sweep_stale};
    let o = check_output(out_dir, OutputKind::Folder, force, &is_results_folder)?;
    let parent = parent_of(&o.path);
    std::fs::create_dir_all(parent).map_err(|e| io_err(parent, e))?;
    let lock = OutputLock::acquire(&o.path)?;
    // Checked again under the lock: another writer may have been between.
    let o2 = check_output(&o.path, OutputKind::Folder, force, &is_results_folder)?;
    let swept = sweep_stale(&o2.path);
    Ok(PreparedOut {
        path: o2.path,
        note: o.note,
        swept,
        _lock: lock,
    })
}

/// A file of the run: its name in the folder and its bytes.
struct RunFile {
    name: String,
    bytes: Vec<u8>,
}

fn csv_bytes(
    path: &Path,
    header: &[&str],
    rows: impl IntoIterator<Item = Vec<String>>,
) -> Result<Vec<u8>, CompareError> {
    let csv_err = |e: csv::Error| io_err(path, std::io::Error::other(e));
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(header).map_err(csv_err)?;
    for r in rows {
        w.write_record(&r).map_err(csv_err)?;
    }
    w.into_inner()
        .map_err(|e| io_err(path, std::io::Error::other(e.to_string())))
}

fn png_bytes(path: &Path, image: image::DynamicImage) -> Result<Vec<u8>, CompareError> {
    let mut buf = std::io::Cursor::new(Vec::new());
    image
        .write_to(&mut buf, image::ImageFormat::Png)
        .map_err(|e| CompareError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(buf.into_inner())
}

/// A number with at most `decimals` decimals, without trailing zeros.
fn num(v: f64, decimals: usize) -> String {
    if !v.is_finite() {
        return "0".into();
    }
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" { "0".into() } else { s }
}

/// The 16-bit anomaly values: round(score × scale), clamped to [0, 65535].
/// Returns the values and how many pixels were clamped at the top.
pub fn anomaly_values(scores: &[f32], scale: f64) -> (Vec<u16>, usize) {
    let mut clamped = 0;
    let v = scores
        .iter()
        .map(|&s| {
            let x = (f64::from(s) * scale).round();
            if x >= 65535.0 {
                clamped += 1;
                65535
            } else if x > 0.0 {
                x as u16
            } else {
                0
            }
        })
        .collect();
    (v, clamped)
}

/// Write every result file of the run into a temporary sibling of the
/// prepared folder and swap it in; `write_start` is when writing began (for
/// the timings in the summary).
pub fn write_results(
    out: &PreparedOut,
    r: &CompareResult,
    ctx: &SummaryContext<'_>,
    write_start: Instant,
) -> Result<(), CompareError> {
    let out_dir = out.path.as_path();
    let run_id = new_run_id();
    let mut files: Vec<RunFile> = Vec::new();

    // Angular responses.
    for d in &r.defects {
        let name = format!("defects/{}.csv", d.id);
        let path = out_dir.join(&name);
        let rows = d.response.iter().map(|s| {
            vec![
                num(s.theta_deg, 6),
                num(s.phi_deg, 6),
                num(f64::from(s.mean_z), 4),
                num(f64::from(s.mean_abs_z), 4),
                num(f64::from(s.dipole_z), 4),
                s.scored_px.to_string(),
                s.over_low_px.to_string(),
            ]
        });
        let bytes = csv_bytes(&path, &RESPONSE_HEADER, rows)?;
        files.push(RunFile { name, bytes });
    }

    let path = out_dir.join("defects.csv");
    let rows = r.defects.iter().map(|d| {
        vec![
            d.id.to_string(),
            d.x.to_string(),
            d.y.to_string(),
            d.width.to_string(),
            d.height.to_string(),
            d.area_px.to_string(),
            num(d.area_mm2, 6),
            num(d.centroid_x, 3),
            num(d.centroid_y, 3),
            num(f64::from(d.peak_score), 3),
            num(f64::from(d.mean_score), 3),
            num(d.theta_deg, 6),
            num(d.phi_deg, 6),
            d.class.name().to_string(),
        ]
    });
    files.push(RunFile {
        name: "defects.csv".into(),
        bytes: csv_bytes(&path, &DEFECTS_HEADER, rows)?,
    });

    let path = out_dir.join("situations.csv");
    let rows = r.situations.iter().map(|s| {
        vec![
            num(s.theta_deg, 6),
            num(s.phi_deg, 6),
            num(f64::from(s.score.max_score), 3),
            num(s.score.mean_score(), 4),
            s.score.defect_px.to_string(),
        ]
    });
    files.push(RunFile {
        name: "situations.csv".into(),
        bytes: csv_bytes(&path, &SITUATIONS_HEADER, rows)?,
    });

    let (w, h) = (r.anomaly.width, r.anomaly.height);
    let (values, clamped) = anomaly_values(&r.anomaly.data, r.anomaly_scale);
    let path = out_dir.join("anomaly.png");
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values).ok_or_else(
        || CompareError::Image {
            path: path.clone(),
            message: format!("{w}x{h} does not match the score map"),
        },
    )?;
    files.push(RunFile {
        name: "anomaly.png".into(),
        bytes: png_bytes(&path, image::DynamicImage::ImageLuma16(img))?,
    });
    let path = out_dir.join("mask.png");
    files.push(RunFile {
        name: "mask.png".into(),
        bytes: png_bytes(&path, image::DynamicImage::ImageLuma8(r.mask.clone()))?,
    });

    let path = out_dir.join("summary.json");
    let mut timings = r.timings;
    timings.write_s = write_start.elapsed().as_secs_f64();
    timings.total_s += timings.write_s;
    let mut summary = summary_json(r, ctx, clamped, &timings);
    summary["run_id"] = json!(run_id);
    if let Some(cause) = &r.evidence.cause {
        summary["invalid_cause"] = json!(cause);
    }
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| io_err(&path, std::io::Error::other(e)))?;
    files.push(RunFile {
        name: "summary.json".into(),
        bytes: format!("{text}\n").into_bytes(),
    });

    // The manifest, last.
    let manifest = json!({
        "format": RUN_FORMAT,
        "version": 1,
        "run_id": run_id,
        "created_utc": chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        "files": files.iter().map(|f| json!({
            "name": f.name,
            "bytes": f.bytes.len(),
            "crc32": format!("{:08x}", crc32fast::hash(&f.bytes)),
        })).collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| io_err(&out_dir.join(RUN_FILE), std::io::Error::other(e)))?;
    files.push(RunFile {
        name: RUN_FILE.into(),
        bytes: format!("{text}\n").into_bytes(),
    });

    let mut tmp = crate::fsutil::TempDir::beside(out_dir).map_err(|e| io_err(out_dir, e))?;
    let defects_dir = tmp.path().join("defects");
    std::fs::create_dir(&defects_dir).map_err(|e| io_err(&defects_dir, e))?;
    for f in &files {
        let p = tmp.path().join(&f.name);
        crate::fsutil::write_synced(&p, &f.bytes).map_err(|e| io_err(&p, e))?;
    }
    crate::fsutil::sync_dir(&defects_dir).map_err(|e| io_err(&defects_dir, e))?;
    crate::fsutil::commit_dir(&mut tmp, out_dir).map_err(|e| io_err(out_dir, e))
}

/// What [`verify_run`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum RunCheck {
    /// Every file of the manifest is there as written; the run id.
    Whole(String),
    /// A folder written before run ids (no `run.json`, no `run_id`):
    /// nothing to check it by.
    Unversioned,
}

/// Check that the files of the results folder `dir` belong to one run:
/// `summary.json`'s `run_id` is the manifest's, and every file the
/// manifest lists has its size and CRC-32. `Err` names the first file that
/// does not belong.
pub fn verify_run(dir: &Path) -> Result<RunCheck, String> {
    let summary_path = dir.join("summary.json");
    let summary =
        read_small(&summary_path).map_err(|e| format!("{}: {e}", summary_path.display()))?;
    let summary: Value = serde_json::from_slice(&summary)
        .map_err(|e| format!("{}: invalid json: {e}", summary_path.display()))?;
    let summary_run = summary.get("run_id").and_then(Value::as_str);
    let run_path = dir.join(RUN_FILE);
    let manifest = match read_small(&run_path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return match summary_run {
                None => Ok(RunCheck::Unversioned),
                Some(id) => Err(format!(
                    "{}: missing, but summary.json belongs to run {id}: the folder mixes runs",
                    run_path.display()
                )),
            };
        }
        Err(e) => return Err(format!("{}: {e}", run_path.display())),
    };
    let manifest: Value = serde_json::from_slice(&manifest)
        .map_err(|e| format!("{}: invalid json: {e}", run_path.display()))?;
    if manifest.get("format").and_then(Value::as_str) != Some(RUN_FORMAT) {
        return Err(format!(
            "{}: not a results manifest (format is not {RUN_FORMAT:?})",
            run_path.display()
        ));
    }
    let run = manifest
        .get("run_id")
        .and_then(Value::as_str)
        .ok_or_else(|| format!("{}: no run_id", run_path.display()))?;
    if summary_run != Some(run) {
        return Err(format!(
            "{}: from run {}, but {} lists run {run}: the folder mixes runs",
            summary_path.display(),
            summary_run.unwrap_or("(none)"),
            run_path.display()
        ));
    }
    let listed = manifest
        .get("files")
        .and_then(Value::as_array)
        .ok_or_else(|| format!("{}: no file list", run_path.display()))?;
    for f in listed {
        let name = f.get("name").and_then(Value::as_str).unwrap_or("");
        // Names stay inside the folder.
        if name.is_empty()
            || Path::new(name).is_absolute()
            || Path::new(name)
                .components()
                .any(|c| !matches!(c, std::path::Component::Normal(_)))
        {
            return Err(format!("{}: bad file name {name:?}", run_path.display()));
        }
        let path = dir.join(name);
        let bytes = read_small(&path).map_err(|e| {
            format!(
                "{}: {e}, but run {run} ({}) wrote it: the folder mixes runs",
                path.display(),
                RUN_FILE
            )
        })?;
        let want_len = f.get("bytes").and_then(Value::as_u64);
        let want_crc = f.get("crc32").and_then(Value::as_str);
        let crc = format!("{:08x}", crc32fast::hash(&bytes));
        if want_len != Some(bytes.len() as u64) || want_crc != Some(crc.as_str()) {
            return Err(format!(
                "{}: not the file run {run} wrote ({} lists {} bytes, CRC-32 {}; it has {} bytes, CRC-32 {crc}): the folder mixes runs",
                path.display(),
                RUN_FILE,
                want_len.map_or("?".into(), |n| n.to_string()),
                want_crc.unwrap_or("?"),
                bytes.len()
            ));
        }
    }
    Ok(RunCheck::Whole(run.to_string()))
}

fn summary_json(
    r: &CompareResult,
    ctx: &SummaryContext<'_>,
    clamped: usize,
    timings: &super::compare::Timings,
) -> Value {
    let i = ctx.inspection;
    let golden = ctx.golden;
    let info = golden.info();
    let noise = golden.noise_model();
    let reg = &r.registration;
    let gains: Vec<f64> = r.situations.iter().map(|s| s.score.gain).collect();
    let mut sorted = gains.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(1.0);
    let class_counts: serde_json::Map<String, Value> = DefectClass::ALL
        .iter()
        .map(|c| (c.name().to_string(), json!(r.count(*c))))
        .collect();
    let limits: serde_json::Map<String, Value> = DefectClass::ALL
        .iter()
        .filter_map(|c| {
            i.max_count_per_class
                .get(c.name())
                .map(|l| (c.name().to_string(), json!(l)))
        })
        .collect();
    let px_area = ctx.mm_per_px * ctx.mm_per_px;
    let max_score = r.anomaly.data.iter().copied().fold(0f32, f32::max);
    let exposure = ctx.profile.acquisition.exposure_s;
    let range = |f: fn(&super::deviation::ScoreLimits) -> f32| {
        let v = ctx.limits.0.iter().map(|l| f64::from(f(l)));
        [
            v.clone().fold(f64::INFINITY, f64::min),
            v.fold(0.0, f64::max),
        ]
    };
    let sat_range = range(|l| l.saturated);
    let dark_range = range(|l| l.dark);
    json!({
        "format": SUMMARY_FORMAT,
        "version": SUMMARY_VERSION,
        "created_utc": chrono::Utc::now().to_rfc3339_opts(chrono::SecondsFormat::Secs, true),
        "verdict": r.verdict.contract_name(),
        "verdict_status": if r.verdict == super::verdict::Verdict::Invalid { "invalid" } else { "valid" },
        "evidence": r.evidence,
        "defect_count": r.defects.len(),
        "failed_rules": r.rules.iter().filter(|x| !x.passed).map(|x| x.rule.clone()).collect::<Vec<_>>(),
        "rules": r.rules,
        "class_counts": class_counts,
        "registration": {
            "dx_px": reg.golden_from_sample.dx_px,
            "dy_px": reg.golden_from_sample.dy_px,
            "rotation_deg": reg.golden_from_sample.rotation_deg,
            "residual": reg.residual,
            "ncc": reg.ncc,
            "trimmed_ncc": if reg.trimmed_ncc.is_finite() { Some(reg.trimmed_ncc) } else { None },
            "overlap_fraction": reg.overlap_fraction,
            "conditioning": reg.conditioning,
            "rotation_conditioning": reg.rotation_conditioning,
            "rotation_source": reg.rotation_source.name(),
            "angular": reg.angular,
            "iterations": reg.iterations,
            "transform": "golden_from_sample: g = c + M(R)(s - c) + (dx, dy), c = image centre",
        },
        "anomaly_scale": r.anomaly_scale,
        "azimuth_compensation_deg": r.azimuth.shift_deg,
        "azimuth_compensation": r.azimuth,
        "situations": r.selection,
        "situation_pass": r.situations.iter().map(|s| s.score.pass).collect::<Vec<_>>(),
        "anomaly": {
            "score": if r.coherent.used {
                "per pixel, the larger of the score_rank-th largest |z| over the lighting situations (z = (sample / gain - golden mean) / golden spread) and the coherent score (the pixel's whole angular response against how the golden parts differ; see coherent)"
            } else {
                "per pixel, the score_rank-th largest |z| over the lighting situations; z = (sample / gain - golden mean) / golden spread"
            },
            "score_rank": i.score_rank,
            "max_score": max_score,
            "coherent": r.coherent,
            "stored": "anomaly.png value = round(score x anomaly_scale), clamped to 65535",
            "clamped_px": clamped,
        },
        "thresholds": {
            "threshold_high": i.threshold_high,
            "threshold_low": i.threshold_low,
            "min_defect_area_mm2": i.min_defect_area_mm2,
            "min_defect_area_px": if px_area > 0.0 { i.min_defect_area_mm2 / px_area } else { 0.0 },
            "closing_radius_px": i.closing_radius_px,
            "score_rank": i.score_rank,
            "source": ctx.threshold_source,
            "calibration": info.thresholds,
            "false_reject_rate": i.false_reject_rate,
            "saturation_level": i.saturation_level,
            "saturation_value": sat_range[0],
            "saturation_value_range": sat_range,
            "dark_sigma": i.dark_sigma,
            "dark_value": dark_range[1],
            "dark_value_range": dark_range,
            "limits_from": if info.plane_gain.is_some() { "the acquisition record's gain per situation and the noise fit (golden.json)" } else { "the profile's exposure_s and the golden model's noise_model" },
            "max_gain_factor": super::compare::MAX_GAIN_FACTOR,
            "max_defect_count": i.max_defect_count,
            "max_defect_area_mm2": i.max_defect_area_mm2,
            "max_count_per_class": limits,
            "max_invalid_fraction": i.max_invalid_fraction,
            "min_scored_fraction": i.min_scored_fraction,
        },
        "classification": {
            "scratch_min_elongation": defects::SCRATCH_MIN_ELONGATION,
            "scratch_min_cross": defects::SCRATCH_MIN_CROSS,
            "dent_min_dipole": defects::DENT_MIN_DIPOLE,
            "specular_max_theta_deg": defects::SPECULAR_MAX_THETA_DEG,
            "grazing_min_theta_deg": defects::GRAZING_MIN_THETA_DEG,
            "coating_min_specular": defects::COATING_MIN_SPECULAR,
            "stain_min_active": defects::STAIN_MIN_ACTIVE,
            "stain_min_zenith": defects::STAIN_MIN_ZENITH,
            "order": "scratch, dent, coating, stain, else unknown",
        },
        "profile": {
            "name": ctx.profile.name,
            "source": ctx.profile.source.as_ref().map(|p| p.display().to_string()),
            "exposure_s": exposure,
            "mm_per_px": ctx.profile.rig.mm_per_px,
        },
        "golden": {
            "path": ctx.golden_dir.display().to_string(),
            "version": golden.version(),
            "audit_entries": golden.audit().map(|a| a.len()).unwrap_or(0),
            "profile": info.profile,
            "part_count": info.part_count,
            "part_ids": info.parts.iter().map(|p| p.part_id.clone()).collect::<Vec<_>>(),
            "created_utc": info.created_utc,
            "updated_utc": info.updated_utc,
            "resample": info.resample.name(),
            "noise_model": noise,
            "noise_fit": info.noise_fit,
            "settings_source": info.settings.as_ref().map(|s| s.source.clone()),
            "warnings": info.warnings,
            "width": golden.header().width,
            "height": golden.header().height,
            "channels": golden.header().channels,
            "situations": golden.situation_count(),
            "mm_per_px": ctx.mm_per_px,
        },
        "sample": {
            "path": ctx.sample_path.display().to_string(),
            "part_id": ctx.sample.metadata.part_id,
            "profile": ctx.sample.metadata.profile,
            "created_utc": ctx.sample.metadata.created_utc,
            "rig": ctx.sample.metadata.rig,
            "sample_type": ctx.sample.sample_type.name(),
        },
        "resample": ctx.resample.name(),
        "timings_s": timings,
        "unreliable": r.unreliable,
        "gains": {
            "method": "per situation, median of warped sample / golden mean over reliable pixels",
            "min": sorted.first().copied().unwrap_or(1.0),
            "median": median,
            "max": sorted.last().copied().unwrap_or(1.0),
            "per_situation": gains,
        },
        "defects": r.defects.iter().map(|d| json!({
            "id": d.id,
            "class": d.class.name(),
            "area_mm2": d.area_mm2,
            "peak_score": d.peak_score,
            "situation": d.situation,
            "features": d.features,
            "response": format!("defects/{}.csv", d.id),
        })).collect::<Vec<_>>(),
        "warnings": r.warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn anomaly_values_round_and_clamp() {
        let (v, clamped) = anomaly_values(&[0.0, 1.234, -2.0, 700.0, 655.35], 100.0);
        assert_eq!(v, vec![0, 123, 0, 65535, 65535]);
        assert_eq!(clamped, 2);
    }

    #[test]
    fn numbers_are_short() {
        assert_eq!(num(4.5, 6), "4.5");
        assert_eq!(num(0.37000000000000005, 6), "0.37");
        assert_eq!(num(-0.0000001, 3), "0");
        assert_eq!(num(315.0, 6), "315");
        assert_eq!(num(f64::NAN, 3), "0");
    }

    #[test]
    fn csv_has_the_exact_header() {
        let b = csv_bytes(Path::new("x.csv"), &DEFECTS_HEADER, Vec::new()).unwrap();
        assert_eq!(
            String::from_utf8(b).unwrap(),
            "id,x,y,width,height,area_px,area_mm2,centroid_x,centroid_y,peak_score,mean_score,theta_deg,phi_deg,class\n"
        );
    }
}
