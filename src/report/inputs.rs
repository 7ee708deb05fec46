//! Reading a compare results folder (DESIGN.md "Inspection results";
//! `inspect::output` writes it).
//!
//! The report trusts nothing it reads: numbers are parsed into typed rows,
//! strings are kept as data (escaped where they reach HTML), and a missing
//! optional part (an angular response, the golden model) becomes a warning
//! instead of a failed report. Only what makes a report meaningless is an
//! error: no `summary.json`, no verdict, unreadable `defects.csv`.

use super::{ReportError, io_err};
use crate::image_buf::ImageF32;
use crate::inspect::Rigid;
use serde::Deserialize;
use serde_json::Value;
use std::path::{Path, PathBuf};

/// One row of `defects.csv`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DefectRow {
    pub id: u32,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub area_px: u64,
    pub area_mm2: f64,
    pub centroid_x: f64,
    pub centroid_y: f64,
    pub peak_score: f64,
    pub mean_score: f64,
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub class: String,
}

/// One row of `situations.csv`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct SituationRow {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub max_score: f64,
    pub mean_score: f64,
    pub defect_px: u64,
}

/// One row of `defects/<id>.csv` (a defect's angular response).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct ResponseRow {
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub mean_z: f64,
    pub mean_abs_z: f64,
    pub dipole_z: f64,
    pub scored_px: u64,
    pub over_low_px: u64,
}

/// An opened compare folder.
#[derive(Debug, Clone)]
pub struct CompareFolder {
    pub dir: PathBuf,
    /// `summary.json` as read (for the tables that list every key).
    pub summary: Value,
    pub verdict: String,
    pub defect_count: usize,
    /// The sample's part id (may be anything: escape it).
    pub part_id: String,
    pub defects: Vec<DefectRow>,
    pub situations: Vec<SituationRow>,
    /// Angular response per defect id (absent when its file is missing).
    pub responses: Vec<(u32, Vec<ResponseRow>)>,
    /// The anomaly score map (golden frame), 1 channel.
    pub anomaly: ImageF32,
    /// 255 = defect pixel (golden frame), row-major.
    pub mask: Vec<u8>,
    /// `golden_from_sample` of the registration.
    pub golden_from_sample: Rigid,
    /// Per-situation photometric gains (1 where absent).
    pub gains: Vec<f64>,
    pub threshold_low: f64,
    pub threshold_high: f64,
    /// The golden model folder, when it could be found.
    pub golden_dir: Option<PathBuf>,
    /// The sample ABTF, when it could be found.
    pub sample_path: Option<PathBuf>,
    /// Problems that leave parts of the report out.
    pub warnings: Vec<String>,
}

fn read_csv<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<Vec<T>, ReportError> {
    let mut r = csv::Reader::from_path(path).map_err(|e| match e.kind() {
        csv::ErrorKind::Io(_) => io_err(path, std::io::Error::other(e.to_string())),
        _ => ReportError::Csv {
            path: path.to_path_buf(),
            message: e.to_string(),
        },
    })?;
    r.deserialize()
        .map(|row| {
            row.map_err(|e| ReportError::Csv {
                path: path.to_path_buf(),
                message: e.to_string(),
            })
        })
        .collect()
}

/// A path from `summary.json`: as written if it exists, else relative to the
/// compare folder's parent or to the folder itself (a results tree moved as a
/// whole still finds its inputs).
fn resolve(compare_dir: &Path, written: &str) -> Option<PathBuf> {
    if written.is_empty() {
        return None;
    }
    let p = PathBuf::from(written);
    if p.exists() {
        return Some(p);
    }
    if p.is_relative() {
        for base in [compare_dir.parent(), Some(compare_dir)]
            .into_iter()
            .flatten()
        {
            let q = base.join(&p);
            if q.exists() {
                return Some(q);
            }
        }
    }
    None
}

fn f64_at(v: &Value, ptr: &str) -> Option<f64> {
    v.pointer(ptr).and_then(Value::as_f64)
}

fn str_at<'a>(v: &'a Value, ptr: &str) -> Option<&'a str> {
    v.pointer(ptr).and_then(Value::as_str)
}

impl CompareFolder {
    /// Read the results folder `dir`, refusing one whose files come from
    /// different runs (`inspect::output::verify_run`, checked before and
    /// after reading, so a folder swapped in meanwhile is noticed too).
    pub fn read(dir: &Path) -> Result<Self, ReportError> {
        use crate::inspect::output::{RunCheck, verify_run};
        let mixed = |message: String| ReportError::Data {
            path: dir.to_path_buf(),
            message,
        };
        let before = verify_run(dir).map_err(mixed)?;
        let mut folder = Self::read_files(dir)?;
        let after = verify_run(dir).map_err(mixed)?;
        if before != after {
            return Err(mixed(format!(
                "replaced by another run while it was read ({before:?}, then {after:?}); run the report again"
            )));
        }
        if before == RunCheck::Unversioned {
            folder.warnings.push(
                "the results folder was written before run ids (no run.json): cannot check that its files belong to one run".into(),
            );
        }
        Ok(folder)
    }

    fn read_files(dir: &Path) -> Result<Self, ReportError> {
        let path = dir.join("summary.json");
        let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
        let summary: Value = serde_json::from_str(&text).map_err(|e| ReportError::Json {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let key = |k: &str| ReportError::Key {
            path: path.clone(),
            key: k.into(),
        };
        let verdict = str_at(&summary, "/verdict").ok_or_else(|| key("verdict"))?;
        if verdict != "pass" && verdict != "fail" {
            return Err(key("verdict"));
        }
        // An invalid run (too little scored for a verdict) is written as
        // "fail" for the contract and says so in `verdict_status`.
        let verdict = if str_at(&summary, "/verdict_status") == Some("invalid") {
            "invalid".to_string()
        } else {
            verdict.to_string()
        };
        let defect_count = summary
            .get("defect_count")
            .and_then(Value::as_u64)
            .ok_or_else(|| key("defect_count"))? as usize;
        let part_id = str_at(&summary, "/sample/part_id")
            .unwrap_or("")
            .to_string();
        let reg = |k: &str| f64_at(&summary, &format!("/registration/{k}")).unwrap_or(0.0);
        let golden_from_sample = Rigid::new(reg("dx_px"), reg("dy_px"), reg("rotation_deg"));
        let gains: Vec<f64> = summary
            .pointer("/gains/per_situation")
            .and_then(Value::as_array)
            .map(|a| a.iter().map(|g| g.as_f64().unwrap_or(1.0)).collect())
            .unwrap_or_default();
        let threshold_low = f64_at(&summary, "/thresholds/threshold_low").unwrap_or(3.0);
        let threshold_high = f64_at(&summary, "/thresholds/threshold_high").unwrap_or(6.0);
        let anomaly_scale = f64_at(&summary, "/anomaly_scale")
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| key("anomaly_scale"))?;

        let mut warnings = Vec::new();
        let defects: Vec<DefectRow> = read_csv(&dir.join("defects.csv"))?;
        if defects.len() != defect_count {
            warnings.push(format!(
                "summary.json says {defect_count} defects, defects.csv lists {}",
                defects.len()
            ));
        }
        let situations: Vec<SituationRow> = read_csv(&dir.join("situations.csv"))?;
        let mut responses = Vec::new();
        for d in &defects {
            let p = dir.join("defects").join(format!("{}.csv", d.id));
            match read_csv::<ResponseRow>(&p) {
                Ok(rows) => responses.push((d.id, rows)),
                Err(e) => warnings.push(format!("no angular response for defect {}: {e}", d.id)),
            }
        }

        let path = dir.join("anomaly.png");
        let img = image::open(&path).map_err(|e| ReportError::Image {
            path: path.clone(),
            message: e.to_string(),
        })?;
        let grey = img.to_luma16();
        let (w, h) = grey.dimensions();
        let anomaly = ImageF32 {
            width: w,
            height: h,
            channels: 1,
            data: grey
                .as_raw()
                .iter()
                .map(|&v| (f64::from(v) / anomaly_scale) as f32)
                .collect(),
        };
        let path = dir.join("mask.png");
        let mask = image::open(&path)
            .map_err(|e| ReportError::Image {
                path: path.clone(),
                message: e.to_string(),
            })?
            .to_luma8();
        if mask.dimensions() != (w, h) {
            return Err(ReportError::Image {
                path,
                message: format!(
                    "{}x{} does not match anomaly.png ({w}x{h})",
                    mask.width(),
                    mask.height()
                ),
            });
        }
        let mask = mask.into_raw();

        let golden_written = str_at(&summary, "/golden/path").unwrap_or("");
        let golden_dir = resolve(dir, golden_written);
        if golden_dir.is_none() {
            warnings.push(format!(
                "golden model {golden_written:?} not found: no rendered views or viewer"
            ));
        }
        let sample_written = str_at(&summary, "/sample/path").unwrap_or("");
        let sample_path = resolve(dir, sample_written);
        if sample_path.is_none() {
            warnings.push(format!(
                "sample {sample_written:?} not found: no rendered views or viewer"
            ));
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            summary,
            verdict,
            defect_count,
            part_id,
            defects,
            situations,
            responses,
            anomaly,
            mask,
            golden_from_sample,
            gains,
            threshold_low,
            threshold_high,
            golden_dir,
            sample_path,
            warnings,
        })
    }

    /// The angular response of defect `id`.
    pub fn response(&self, id: u32) -> Option<&[ResponseRow]> {
        self.responses
            .iter()
            .find(|(i, _)| *i == id)
            .map(|(_, r)| r.as_slice())
    }

    /// A string at a JSON pointer of the summary ("" when absent).
    pub fn summary_str(&self, ptr: &str) -> &str {
        str_at(&self.summary, ptr).unwrap_or("")
    }

    /// A number at a JSON pointer of the summary.
    pub fn summary_f64(&self, ptr: &str) -> Option<f64> {
        f64_at(&self.summary, ptr)
    }
}
