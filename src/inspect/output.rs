//! The inspection results folder (DESIGN.md "Inspection results", contract).
//!
//! Files: `summary.json`, `defects.csv`, `situations.csv`, `anomaly.png`
//! (16-bit grey, stored value = round(score × `anomaly_scale`), clamped to
//! 65535), `mask.png` (8-bit, 255 = defect), and the extension
//! `defects/<id>.csv`, each defect's angular response. All images are in the
//! golden ABTF frame.
//!
//! Every file is written to a temporary name beside its target and renamed
//! into place, so a reader never sees a half-written file; the response
//! folder is replaced as a whole (a rerun with fewer defects leaves no stale
//! `defects/<id>.csv`). `summary.json` is written last: when it is there
//! and says `defect_count = n`, the other files of the same run are too.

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

fn temp_name(target: &Path) -> PathBuf {
    crate::fsutil::temp_sibling(target)
}

/// Write `bytes` to `path` through a temporary file and a rename.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CompareError> {
    crate::fsutil::write_atomic(path, bytes).map_err(|e| io_err(path, e))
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

/// Write every result file into `out_dir` (created if missing);
/// `write_start` is when writing began (for the timings in the summary).
pub fn write_results(
    out_dir: &Path,
    r: &CompareResult,
    ctx: &SummaryContext<'_>,
    write_start: Instant,
) -> Result<(), CompareError> {
    std::fs::create_dir_all(out_dir).map_err(|e| io_err(out_dir, e))?;

    // Angular responses: a fresh folder swapped in as a whole.
    let resp_dir = out_dir.join("defects");
    let tmp_dir = temp_name(&resp_dir);
    std::fs::create_dir(&tmp_dir).map_err(|e| io_err(&tmp_dir, e))?;
    let written = (|| {
        for d in &r.defects {
            let path = tmp_dir.join(format!("{}.csv", d.id));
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
            std::fs::write(&path, bytes).map_err(|e| io_err(&path, e))?;
        }
        if resp_dir.is_dir() {
            std::fs::remove_dir_all(&resp_dir).map_err(|e| io_err(&resp_dir, e))?;
        }
        std::fs::rename(&tmp_dir, &resp_dir).map_err(|e| io_err(&resp_dir, e))
    })();
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp_dir);
    }
    written?;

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
    write_atomic(&path, &csv_bytes(&path, &DEFECTS_HEADER, rows)?)?;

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
    write_atomic(&path, &csv_bytes(&path, &SITUATIONS_HEADER, rows)?)?;

    let (w, h) = (r.anomaly.width, r.anomaly.height);
    let (values, clamped) = anomaly_values(&r.anomaly.data, r.anomaly_scale);
    let path = out_dir.join("anomaly.png");
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, values).ok_or_else(
        || CompareError::Image {
            path: path.clone(),
            message: format!("{w}x{h} does not match the score map"),
        },
    )?;
    write_atomic(
        &path,
        &png_bytes(&path, image::DynamicImage::ImageLuma16(img))?,
    )?;
    let path = out_dir.join("mask.png");
    write_atomic(
        &path,
        &png_bytes(&path, image::DynamicImage::ImageLuma8(r.mask.clone()))?,
    )?;

    let path = out_dir.join("summary.json");
    let mut timings = r.timings;
    timings.write_s = write_start.elapsed().as_secs_f64();
    timings.total_s += timings.write_s;
    let summary = summary_json(r, ctx, clamped, &timings);
    let text = serde_json::to_string_pretty(&summary)
        .map_err(|e| io_err(&path, std::io::Error::other(e)))?;
    write_atomic(&path, format!("{text}\n").as_bytes())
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
        "verdict": r.verdict.name(),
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
            "score": "per pixel, the score_rank-th largest |z| over the lighting situations; z = (sample / gain - golden mean) / golden spread",
            "score_rank": i.score_rank,
            "max_score": max_score,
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
