//! Human-readable summary of an ABTF for the `info` command.
//!
//! An operator uses this to answer "is this the file I think it is, and is it
//! intact?", so it leads with identity (dimensions, metadata), shows the
//! lighting situations in the shape they were captured (a θ × φ grid as a
//! table, anything else as a list), and ends with the checksum verdict.

use super::format::AbtfError;
use super::reader::AbtfReader;
use std::fmt::Write;

/// Grids wider than this many θ columns are summarized as value lists.
const MAX_GRID_COLUMNS: usize = 32;
/// Scattered tables longer than this are cut, with a count of the rest.
const MAX_LIST_ROWS: usize = 10_000;
/// Bad planes listed by name before the rest are only counted.
const MAX_BAD_LISTED: usize = 20;

/// An angle with up to 3 decimals and no trailing zeros ("7.5", "90", "12.125").
fn angle(a: f64) -> String {
    let s = format!("{a:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// Several lines of a describe report; `verify` checksums every plane (reads
/// the whole file) and reports the result, otherwise planes are not read.
pub fn describe(reader: &AbtfReader, verify: bool) -> String {
    let h = reader.header();
    let l = reader.layout();
    let mut s = String::new();
    // Writing to a String cannot fail.
    let mut line = |key: &str, value: String| {
        let _ = writeln!(s, "{key:<14}{value}");
    };
    line("file", reader.path().display().to_string());
    line("format", format!("ABTF version {}", reader.version()));
    line(
        "dimensions",
        format!(
            "{} × {} × {} (width × height × channels)",
            h.width, h.height, h.channels
        ),
    );
    let inverse = 1.0 / f64::from(h.value_scale);
    let scale = if h.value_scale != 1.0 && (inverse - inverse.round()).abs() < 1e-6 * inverse {
        format!("{} = 1/{}", h.value_scale, inverse.round())
    } else {
        h.value_scale.to_string()
    };
    line(
        "sample type",
        format!(
            "{} (value scale {scale}; linear = stored × scale)",
            h.sample_type.name()
        ),
    );
    line(
        "pixel size",
        format!(
            "{} mm/px, field of view {:.2} × {:.2} mm",
            h.mm_per_px,
            f64::from(h.width) * h.mm_per_px,
            f64::from(h.height) * h.mm_per_px
        ),
    );
    let m = &h.metadata;
    // Control characters of a part id (`ESC]0;…` retitles a terminal) are
    // shown escaped.
    let or_dash = |v: &str| {
        if v.is_empty() {
            "-".to_string()
        } else {
            crate::textsafe::escape_control(v)
        }
    };
    line("part id", or_dash(&m.part_id));
    line("profile", or_dash(&m.profile));
    line("created (UTC)", or_dash(&m.created_utc));
    line("rig", or_dash(&m.rig));
    for (i, (k, v)) in m.extra.iter().enumerate() {
        line(
            if i == 0 { "extra" } else { "" },
            format!("{} = {v}", crate::textsafe::escape_control(k)),
        );
    }
    let n = h.situations.len();
    let verdicts = verify.then(|| reader.verify_all());
    let is_bad = |i: usize| {
        verdicts
            .as_ref()
            .is_some_and(|v| v.get(i).is_some_and(|r| r.is_err()))
    };
    match h.situations.grid() {
        Some(g) => {
            let (nt, np) = (g.thetas_deg.len(), g.phis_deg.len());
            line(
                "situations",
                format!("{n}: {nt} θ × {np} φ grid (plane = iφ × {nt} + iθ)"),
            );
            if nt <= MAX_GRID_COLUMNS {
                // Rows are φ, columns θ, cells the plane index ('!' = bad).
                let thetas: Vec<String> = g.thetas_deg.iter().map(|&t| angle(t)).collect();
                let widest = thetas.iter().map(|t| t.len()).max().unwrap_or(0);
                let cell = ((n - 1).to_string().len() + 1).max(widest) + 2;
                let phis: Vec<String> = g.phis_deg.iter().map(|&p| angle(p)).collect();
                let label = phis.iter().map(|p| p.len()).max().unwrap_or(0).max(9);
                let _ = write!(s, "  {:>label$}", "φ \\ θ deg");
                for t in &thetas {
                    let _ = write!(s, "{t:>cell$}");
                }
                s.push('\n');
                for (ip, p) in phis.iter().enumerate() {
                    let _ = write!(s, "  {p:>label$}");
                    for it in 0..nt {
                        let i = ip * nt + it;
                        let mark = if is_bad(i) { "!" } else { "" };
                        let _ = write!(s, "{:>cell$}", format!("{i}{mark}"));
                    }
                    s.push('\n');
                }
            } else {
                let join = |v: &[f64]| v.iter().map(|&a| angle(a)).collect::<Vec<_>>().join(" ");
                let _ = writeln!(s, "  θ (deg): {}", join(&g.thetas_deg));
                let _ = writeln!(s, "  φ (deg): {}", join(&g.phis_deg));
            }
        }
        None => {
            line("situations", format!("{n}, scattered (not a θ × φ grid)"));
            let _ = writeln!(
                s,
                "  {:>7} {:>9} {:>9}  direction (x, y, z)",
                "plane", "θ deg", "φ deg"
            );
            for (i, sit) in h
                .situations
                .situations()
                .iter()
                .enumerate()
                .take(MAX_LIST_ROWS)
            {
                let mark = if is_bad(i) { " !" } else { "" };
                let _ = writeln!(
                    s,
                    "  {i:>7} {:>9} {:>9}  ({:.4}, {:.4}, {:.4}){mark}",
                    angle(sit.theta_deg),
                    angle(sit.phi_deg),
                    sit.dir.x,
                    sit.dir.y,
                    sit.dir.z
                );
            }
            if n > MAX_LIST_ROWS {
                let _ = writeln!(s, "  ... {} more", n - MAX_LIST_ROWS);
            }
        }
    }
    let mut line = |key: &str, value: String| {
        let _ = writeln!(s, "{key:<14}{value}");
    };
    line(
        "file size",
        format!(
            "{} bytes ({:.2} MiB); header {} bytes, planes of {} bytes from byte {} every {}",
            reader.file_len(),
            reader.file_len() as f64 / (1024.0 * 1024.0),
            l.header_len,
            l.plane_bytes,
            l.data_offset,
            l.plane_stride
        ),
    );
    line("header crc", format!("{:08x} OK", reader.header_crc()));
    let planes = match &verdicts {
        None => format!("{n} planes, checksums not verified"),
        Some(v) => {
            let bad: Vec<(usize, &AbtfError)> = v
                .iter()
                .enumerate()
                .filter_map(|(i, r)| r.as_ref().err().map(|e| (i, e)))
                .collect();
            let mut t = format!("{}/{n} planes OK", n - bad.len());
            if !bad.is_empty() {
                t.push_str("; bad:");
                for (i, e) in bad.iter().take(MAX_BAD_LISTED) {
                    let why = match e {
                        AbtfError::PlaneChecksum {
                            stored, computed, ..
                        } => format!("stored {stored:08x}, computed {computed:08x}"),
                        other => other.to_string(),
                    };
                    let _ = write!(t, "\n{:14}plane {i} ({why})", "");
                }
                if bad.len() > MAX_BAD_LISTED {
                    let _ = write!(t, "\n{:14}... and {} more", "", bad.len() - MAX_BAD_LISTED);
                }
            }
            t
        }
    };
    line("planes", planes);
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abtf::{AbtfHeader, Metadata, SampleType, write_abtf};
    use crate::lighting::{Situation, SituationTable};

    fn write(dir: &std::path::Path, table: SituationTable) -> std::path::PathBuf {
        let path = dir.join("d.abtf");
        let mut extra = serde_json::Map::new();
        extra.insert("seed".into(), 7.into());
        let h = AbtfHeader {
            width: 6,
            height: 4,
            channels: 3,
            sample_type: SampleType::U16,
            value_scale: 1.0 / 4096.0,
            mm_per_px: 0.5,
            situations: table,
            metadata: Metadata {
                part_id: "A-1042".into(),
                profile: "quick".into(),
                created_utc: "2025-01-02T03:04:05Z".into(),
                rig: "sim".into(),
                extra,
            },
        };
        let planes: Vec<Vec<f32>> = (0..h.situations.len())
            .map(|i| vec![i as f32 * 0.01; 72])
            .collect();
        write_abtf(&path, h, &planes).unwrap();
        path
    }

    #[test]
    fn grid_report_has_shape_metadata_and_checksums() {
        let dir = tempfile::tempdir().unwrap();
        let table = SituationTable::from_grid(&[10.0, 32.5, 55.0, 77.5], &[0.0, 120.0, 240.0]);
        let path = write(dir.path(), table);
        let r = AbtfReader::open(&path).unwrap();
        let text = describe(&r, true);
        for want in [
            "ABTF version 1",
            "6 × 4 × 3",
            "u16 (value scale 0.00024414063 = 1/4096",
            "  φ \\ θ deg    10  32.5    55  77.5\n",
            "        120     4     5     6     7\n",
            "0.5 mm/px, field of view 3.00 × 2.00 mm",
            "A-1042",
            "quick",
            "2025-01-02T03:04:05Z",
            "seed = 7",
            "12: 4 θ × 3 φ grid",
            "32.5",
            "240",
            "12/12 planes OK",
            "header crc",
        ] {
            assert!(text.contains(want), "missing {want:?} in:\n{text}");
        }
        let unverified = describe(&r, false);
        assert!(unverified.contains("not verified"), "{unverified}");
    }

    #[test]
    fn scattered_report_lists_situations_and_bad_planes() {
        let dir = tempfile::tempdir().unwrap();
        let table = SituationTable::new(vec![
            Situation::from_angles(0.0, 0.0),
            Situation::from_angles(45.0, 90.0),
            Situation::from_angles(30.0, 10.0),
        ]);
        let path = write(dir.path(), table);
        let mut bytes = std::fs::read(&path).unwrap();
        let r = AbtfReader::open(&path).unwrap();
        let off = r.layout().plane_offset(1).unwrap() as usize;
        bytes[off] ^= 1;
        let r = AbtfReader::from_bytes(&path, &bytes).unwrap();
        let text = describe(&r, true);
        assert!(text.contains("3, scattered"), "{text}");
        assert!(text.contains("(0.0000, 0.7071, 0.7071)"), "{text}");
        assert!(text.contains("2/3 planes OK"), "{text}");
        assert!(text.contains("plane 1 (stored"), "{text}");
    }

    #[test]
    fn angles_are_compact() {
        assert_eq!(angle(90.0), "90");
        assert_eq!(angle(7.5), "7.5");
        assert_eq!(angle(12.125), "12.125");
        assert_eq!(angle(-0.0001), "0");
    }
}
