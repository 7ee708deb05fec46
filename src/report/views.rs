//! The report's images: the anomaly map, per-defect heatmap crops, and the
//! relit golden / sample / difference views and thumbnails.
//!
//! The relit images come from `render::views` (the renderer of issue 4), so
//! the page shows exactly what the renderer computes; this module only
//! chooses the lights and the crops, colours the score map, and writes the
//! PNG files beside the page (`img/`), referenced relatively.
//!
//! Crops: a defect's thumbnails (golden, sample, heatmap) share one square
//! box in the golden frame, the bounding box grown by half its size plus 4 px
//! on every side and clamped into the image, so the three line up pixel for
//! pixel.

use super::inputs::{CompareFolder, DefectRow};
use super::svg::{Rgb, inferno};
use super::{ReportError, write_atomic};
use std::path::Path;

/// One overview light and its three images (paths relative to the page).
#[derive(Debug, Clone, PartialEq)]
pub struct OverviewLight {
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Why this light (e.g. "zenith ring", "largest score").
    pub why: String,
    pub golden: String,
    pub sample: String,
    pub difference: String,
}

/// The thumbnails of one defect (paths relative to the page).
#[derive(Debug, Clone, PartialEq)]
pub struct DefectThumbs {
    pub id: u32,
    /// The crop in golden pixels: x, y, width, height.
    pub crop: [u32; 4],
    pub golden: Option<String>,
    pub sample: Option<String>,
    pub heat: String,
}

/// Every image of the report.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Views {
    /// The coloured anomaly map with the defect outlines.
    pub anomaly: Option<String>,
    pub overview: Vec<OverviewLight>,
    pub thumbs: Vec<DefectThumbs>,
    /// What could not be rendered.
    pub warnings: Vec<String>,
    /// What rendered the relit images.
    pub renderer: Option<String>,
}

impl Views {
    pub fn thumbs_of(&self, id: u32) -> Option<&DefectThumbs> {
        self.thumbs.iter().find(|t| t.id == id)
    }
}

/// The score the anomaly colours saturate at: twice `threshold_high`.
pub fn anomaly_color_max(folder: &CompareFolder) -> f64 {
    (2.0 * folder.threshold_high).max(1e-6)
}

/// The square crop box of a defect in a `w` × `h` frame (see module docs).
pub fn crop_box(d: &DefectRow, w: u32, h: u32) -> [u32; 4] {
    let side = d.width.max(d.height).max(1);
    let grown = (side + side / 2 * 2 + 8).min(w.min(h)).max(1);
    let cx = f64::from(d.x) + f64::from(d.width) / 2.0;
    let cy = f64::from(d.y) + f64::from(d.height) / 2.0;
    let half = f64::from(grown) / 2.0;
    let x0 = (cx - half).round().clamp(0.0, f64::from(w - grown)) as u32;
    let y0 = (cy - half).round().clamp(0.0, f64::from(h - grown)) as u32;
    [x0, y0, grown, grown]
}

/// Nearest-neighbour magnification that makes `side` about `target` px.
pub fn zoom_for(side: u32, target: u32) -> u32 {
    (target / side.max(1)).clamp(1, 16)
}

/// PNG with fast compression: the report's images are small and written
/// once; the default level costs more time than the bytes it saves.
pub(crate) fn png_bytes(path: &Path, img: image::DynamicImage) -> Result<Vec<u8>, ReportError> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut buf = Vec::new();
    let enc = PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Adaptive);
    img.write_with_encoder(enc)
        .map_err(|e| ReportError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(buf)
}

pub(crate) fn save_png(
    dir: &Path,
    rel: &str,
    img: image::DynamicImage,
) -> Result<String, ReportError> {
    let path = dir.join(rel);
    write_atomic(&path, &png_bytes(&path, img)?)?;
    Ok(rel.to_string())
}

/// The anomaly map coloured with [`inferno`] over [0, `vmax`], defect pixels
/// that border a non-defect pixel drawn in cyan.
pub fn anomaly_image(folder: &CompareFolder, crop: Option<[u32; 4]>, zoom: u32) -> image::RgbImage {
    let a = &folder.anomaly;
    let (w, h) = (a.width, a.height);
    let [x0, y0, cw, chh] = crop.unwrap_or([0, 0, w, h]);
    let vmax = anomaly_color_max(folder);
    let zoom = zoom.max(1);
    let is_edge = |x: u32, y: u32| -> bool {
        let m = |x: i64, y: i64| -> bool {
            x >= 0
                && y >= 0
                && x < i64::from(w)
                && y < i64::from(h)
                && folder.mask[(y as usize) * w as usize + x as usize] > 0
        };
        let (xi, yi) = (i64::from(x), i64::from(y));
        m(xi, yi) && !(m(xi - 1, yi) && m(xi + 1, yi) && m(xi, yi - 1) && m(xi, yi + 1))
    };
    image::RgbImage::from_fn(cw * zoom, chh * zoom, |px, py| {
        let (x, y) = (x0 + px / zoom, y0 + py / zoom);
        if x >= w || y >= h {
            return image::Rgb([0, 0, 0]);
        }
        let c: Rgb = if is_edge(x, y) {
            [0, 229, 255]
        } else {
            inferno(f64::from(a.data[(y * w + x) as usize]) / vmax)
        };
        image::Rgb(c)
    })
}

/// Write the anomaly map and the heatmap crops, and (when the golden model
/// and the sample are there) the relit views, into `dir/img/`.
pub fn write_views(
    folder: &CompareFolder,
    dir: &Path,
    thumbnail_px: u32,
    mut relit: Option<&mut dyn RelitSource>,
    overview_lights: &[(f64, f64, String)],
) -> Result<Views, ReportError> {
    let img_dir = dir.join("img");
    std::fs::create_dir_all(&img_dir).map_err(|e| super::io_err(&img_dir, e))?;
    let mut views = Views {
        renderer: relit.as_deref().map(|r| r.description()),
        ..Views::default()
    };
    let (w, h) = (folder.anomaly.width, folder.anomaly.height);
    let zoom = zoom_for(w.max(h), 384);
    // The whole part: outlines, and each defect's number beside its box.
    let mut overview = image::DynamicImage::ImageRgb8(anomaly_image(folder, None, zoom)).to_rgba8();
    for d in &folder.defects {
        let label = d.id.to_string();
        let scale = 3;
        let tw = crate::render::views::text_width(&label, scale);
        let (x, y) = (i64::from(d.x * zoom), i64::from(d.y * zoom) - 19);
        let y = if y < 0 {
            i64::from((d.y + d.height) * zoom) + 2
        } else {
            y
        };
        for yy in y.max(0)..(y + 18).min(i64::from(overview.height())) {
            for xx in x.max(0)..(x + tw + 4).min(i64::from(overview.width())) {
                overview.put_pixel(xx as u32, yy as u32, image::Rgba([0, 0, 0, 255]));
            }
        }
        crate::render::views::draw_text(
            &mut overview,
            &label,
            x + 2,
            y + 2,
            scale,
            image::Rgba([0, 229, 255, 255]),
        );
    }
    views.anomaly = Some(save_png(
        dir,
        "img/anomaly.png",
        image::DynamicImage::ImageRgb8(image::DynamicImage::ImageRgba8(overview).to_rgb8()),
    )?);
    for d in &folder.defects {
        let crop = crop_box(d, w, h);
        let z = zoom_for(crop[2], thumbnail_px);
        let heat = save_png(
            dir,
            &format!("img/defect-{}-heat.png", d.id),
            image::DynamicImage::ImageRgb8(anomaly_image(folder, Some(crop), z)),
        )?;
        let (mut golden, mut sample) = (None, None);
        if let Some(r) = relit.as_deref_mut() {
            match r.crop_pair(d.theta_deg, d.phi_deg, crop, z) {
                Ok((g, s)) => {
                    golden = Some(save_png(
                        dir,
                        &format!("img/defect-{}-golden.png", d.id),
                        g,
                    )?);
                    sample = Some(save_png(
                        dir,
                        &format!("img/defect-{}-sample.png", d.id),
                        s,
                    )?);
                }
                Err(e) => views
                    .warnings
                    .push(format!("no thumbnails for defect {}: {e}", d.id)),
            }
        }
        views.thumbs.push(DefectThumbs {
            id: d.id,
            crop,
            golden,
            sample,
            heat,
        });
    }
    if let Some(r) = relit {
        for (k, (theta, phi, why)) in overview_lights.iter().enumerate() {
            match r.overview(*theta, *phi) {
                Ok([g, s, diff]) => {
                    let name = |what: &str| format!("img/overview-{}-{what}.png", k + 1);
                    views.overview.push(OverviewLight {
                        theta_deg: *theta,
                        phi_deg: *phi,
                        why: why.clone(),
                        golden: save_png(dir, &name("golden"), g)?,
                        sample: save_png(dir, &name("sample"), s)?,
                        difference: save_png(dir, &name("difference"), diff)?,
                    });
                }
                Err(e) => views
                    .warnings
                    .push(format!("no overview at θ {theta:.2}° φ {phi:.1}°: {e}")),
            }
        }
    }
    Ok(views)
}

/// Where relit images come from (the renderer, through `render::views`).
pub trait RelitSource {
    /// Golden and sample (golden frame) lit from (θ, φ), cropped to `crop`
    /// (golden pixels) and magnified `zoom` times.
    fn crop_pair(
        &mut self,
        theta_deg: f64,
        phi_deg: f64,
        crop: [u32; 4],
        zoom: u32,
    ) -> Result<(image::DynamicImage, image::DynamicImage), String>;
    /// Golden, sample and difference over the whole golden frame.
    fn overview(
        &mut self,
        theta_deg: f64,
        phi_deg: f64,
    ) -> Result<[image::DynamicImage; 3], String>;
    /// What renders (adapter name, or the CPU reference renderer).
    fn description(&self) -> String;
}

/// A few representative lights for the overview: the zenith ring, the
/// situation where the largest score occurred, a mid-height light across it,
/// and the grazing ring from the opposite side (distinct situations only).
pub fn overview_lights(folder: &CompareFolder, count: usize) -> Vec<(f64, f64, String)> {
    let s = &folder.situations;
    if s.is_empty() || count == 0 {
        return Vec::new();
    }
    let theta_min = s.iter().map(|r| r.theta_deg).fold(f64::INFINITY, f64::min);
    let theta_max = s
        .iter()
        .map(|r| r.theta_deg)
        .fold(f64::NEG_INFINITY, f64::max);
    let nearest = |theta: f64, phi: f64| {
        s.iter()
            .min_by(|a, b| {
                let da = (a.theta_deg - theta).abs() + angle_dist(a.phi_deg, phi) / 4.0;
                let db = (b.theta_deg - theta).abs() + angle_dist(b.phi_deg, phi) / 4.0;
                da.total_cmp(&db)
            })
            .map(|r| (r.theta_deg, r.phi_deg))
    };
    let worst = s
        .iter()
        .max_by(|a, b| a.max_score.total_cmp(&b.max_score))
        .map(|r| (r.theta_deg, r.phi_deg));
    let phi_w = worst.map(|w| w.1).unwrap_or(0.0);
    let mut out: Vec<(f64, f64, String)> = Vec::new();
    let candidates = [
        (nearest(theta_min, 0.0), "zenith ring"),
        (worst, "largest score"),
        (nearest(45.0, phi_w + 90.0), "mid height, across"),
        (nearest(theta_max, phi_w + 180.0), "grazing, opposite"),
        (nearest(theta_max, phi_w), "grazing, same side"),
        (nearest(45.0, phi_w), "mid height, same side"),
    ];
    for (c, why) in candidates {
        if out.len() >= count {
            break;
        }
        if let Some((t, p)) = c
            && !out
                .iter()
                .any(|o| (o.0 - t).abs() < 1e-6 && angle_dist(o.1, p) < 1e-6)
        {
            out.push((t, p, why.to_string()));
        }
    }
    out
}

/// Unsigned difference of two angles in degrees, in [0, 180].
fn angle_dist(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn defect(x: u32, y: u32, w: u32, h: u32) -> DefectRow {
        DefectRow {
            id: 1,
            x,
            y,
            width: w,
            height: h,
            area_px: 1,
            area_mm2: 0.01,
            centroid_x: 0.0,
            centroid_y: 0.0,
            peak_score: 1.0,
            mean_score: 1.0,
            theta_deg: 10.0,
            phi_deg: 0.0,
            class: "dent".into(),
        }
    }

    #[test]
    fn crops_are_square_inside_and_hold_the_box() {
        for (d, w, h) in [
            (defect(10, 20, 5, 3), 128, 128),
            (defect(0, 0, 4, 4), 64, 64),
            (defect(120, 120, 8, 8), 128, 128),
            (defect(0, 0, 200, 10), 128, 100),
        ] {
            let [x, y, cw, ch] = crop_box(&d, w, h);
            assert_eq!(cw, ch, "{d:?}");
            assert!(
                x + cw <= w && y + ch <= h,
                "crop {x},{y} {cw} outside {w}x{h}"
            );
            if d.width < w && d.height < h {
                assert!(
                    x <= d.x && y <= d.y,
                    "crop misses the box start: {x},{y} vs {d:?}"
                );
                assert!(
                    x + cw >= d.x + d.width && y + ch >= d.y + d.height,
                    "crop misses the box end"
                );
            }
        }
    }

    #[test]
    fn angle_distance_wraps() {
        assert_eq!(angle_dist(350.0, 10.0), 20.0);
        assert_eq!(angle_dist(0.0, 180.0), 180.0);
        assert_eq!(angle_dist(90.0, 450.0), 0.0);
    }
}
