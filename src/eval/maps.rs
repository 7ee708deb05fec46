//! Anomaly maps of benchmark parts as PNGs, to see *why* a method missed a
//! defect or flagged a good part.
//!
//! One image per part (`maps/<part id>.png`): the golden-frame anomaly
//! maps of the three methods side by side (multi-light, top-light,
//! mean-image; 2× enlarged), grey = score / [`FULL_SCALE`] (so the default
//! high threshold 6 is mid-grey), the truth outline in red and the outline
//! of every detection in green.

use super::{EvalError, MapPolicy, PartPixels, PartRecord};
use crate::inspect::Verdict;
use image::{Rgb, RgbImage};
use std::path::Path;

/// The score shown white.
pub const FULL_SCALE: f32 = 12.0;
/// Enlargement of each panel.
pub const ZOOM: u32 = 2;
/// Gap between panels, pixels of the output.
pub const GAP: u32 = 4;

/// Whether `policy` asks for this part's map.
pub fn wanted(policy: MapPolicy, r: &PartRecord) -> bool {
    match policy {
        MapPolicy::None => false,
        MapPolicy::All => !r.methods.is_empty(),
        MapPolicy::Misses => r.methods.first().is_some_and(|m| {
            if r.kind.is_some() {
                !m.found || m.false_detections > 0
            } else {
                m.verdict == Verdict::Fail
            }
        }),
    }
}

/// Whether pixel (x, y) of `mask` (true = inside) lies on its outline.
fn outline(mask: &[bool], w: u32, h: u32, x: u32, y: u32) -> bool {
    let at = |x: i64, y: i64| {
        x >= 0
            && y >= 0
            && x < i64::from(w)
            && y < i64::from(h)
            && mask[(y as usize) * w as usize + x as usize]
    };
    let (xi, yi) = (i64::from(x), i64::from(y));
    at(xi, yi) && !(at(xi - 1, yi) && at(xi + 1, yi) && at(xi, yi - 1) && at(xi, yi + 1))
}

/// One method's panel at column `x0` of `out`.
fn panel(
    out: &mut RgbImage,
    x0: u32,
    anomaly: &[f32],
    truth: &[bool],
    detections: &[Vec<u32>],
    w: u32,
    h: u32,
) {
    let mut over = vec![false; anomaly.len()];
    for &p in detections.iter().flatten() {
        if let Some(v) = over.get_mut(p as usize) {
            *v = true;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            let g = ((anomaly[i] / FULL_SCALE).clamp(0.0, 1.0) * 255.0).round() as u8;
            let px = if outline(truth, w, h, x, y) {
                Rgb([255, 0, 0])
            } else if outline(&over, w, h, x, y) {
                Rgb([0, 220, 0])
            } else {
                Rgb([g, g, g])
            };
            for dy in 0..ZOOM {
                for dx in 0..ZOOM {
                    out.put_pixel(x0 + x * ZOOM + dx, y * ZOOM + dy, px);
                }
            }
        }
    }
}

/// Write `dir/<id>.png` for a part (module docs).
pub(crate) fn write_part_map(
    dir: &Path,
    r: &PartRecord,
    px: &PartPixels,
    w: u32,
    h: u32,
) -> Result<(), EvalError> {
    if px.anomaly.is_empty() {
        return Ok(());
    }
    std::fs::create_dir_all(dir).map_err(|source| EvalError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let n = px.anomaly.len() as u32;
    let pw = w * ZOOM;
    let mut img = RgbImage::from_pixel(n * pw + (n - 1) * GAP, h * ZOOM, Rgb([255, 255, 255]));
    let truth: Vec<bool> = px.truth.as_raw().iter().map(|&v| v != 0).collect();
    for (k, a) in px.anomaly.iter().enumerate() {
        if a.len() != (w * h) as usize || truth.len() != a.len() {
            continue;
        }
        let dets = px.detections.get(k).map_or(&[][..], |d| d.as_slice());
        panel(&mut img, k as u32 * (pw + GAP), a, &truth, dets, w, h);
    }
    let path = dir.join(format!("{}.png", r.id));
    img.save(&path).map_err(|e| EvalError::Write {
        path,
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outline_is_the_mask_border() {
        // 5×5 with a 3×3 block in the middle: 8 border pixels, centre inside.
        let mask: Vec<bool> = (0..25)
            .map(|i| (1..4).contains(&(i % 5)) && (1..4).contains(&(i / 5)))
            .collect();
        let n = (0..5)
            .flat_map(|y| (0..5).map(move |x| (x, y)))
            .filter(|&(x, y)| outline(&mask, 5, 5, x, y))
            .count();
        assert_eq!(n, 8);
        assert!(!outline(&mask, 5, 5, 2, 2), "centre");
        assert!(!outline(&mask, 5, 5, 0, 0), "outside");
    }
}
