//! Comparison views of one inspection: what an operator (the HTML report,
//! the TUI) looks at to understand a verdict.
//!
//! Why these views: the score map says *where*; the operator needs to see
//! *what*. The golden part and the sample relit the same way, side by side,
//! show the defect as it would look under a lamp; their signed difference
//! shows its sign (brighter or darker than good parts); the overlay puts the
//! score and the mask over the part; the crop zooms on one defect under the
//! light where it stands out most; the sweep turns the light around the part
//! (θ fixed, φ all round) so highlights move and scratches flash.
//!
//! # API (stable; the report and the TUI code against it)
//!
//! ```text
//! Comparison::open(compare_dir: &Path) -> Result<Comparison, RenderError>
//! Comparison::open_with(compare_dir, golden_dir: Option<&Path>, sample: Option<&Path>) -> Result<Comparison, RenderError>
//! comparison.summary() -> &CompareSummary          // paths, registration, scale, gains
//! comparison.defects() -> &[DefectBox]             // defects.csv
//! comparison.exposure() -> f32                     // shared by golden and sample views
//! comparison.default_lights() -> LightSet          // the worst defect's (θ, φ), else the worst situation
//! comparison.golden(&mut Renderer, &LightSet, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.sample(&mut Renderer, &LightSet, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.side_by_side(&mut Renderer, &LightSet, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.difference(&mut Renderer, &LightSet, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.difference_view(&mut Renderer, &LightSet, &ViewOptions, scale: Option<f32>) -> Result<DifferenceView, RenderError>
//! comparison.overlay(&mut Renderer, &LightSet, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.defect_crop(&mut Renderer, id: u32, Option<&LightSet>, &ViewOptions) -> Result<RgbaImage, RenderError>
//! comparison.light_sweep(&mut Renderer, SweepKind, theta_deg: f64, n_frames: usize, &ViewOptions) -> Result<Vec<RgbaImage>, RenderError>
//! write_gif(path: &Path, frames: &[RgbaImage], frame_ms: u32) -> Result<(), RenderError>
//! hstack(images: &[RgbaImage], gap_px: u32) -> RgbaImage
//! diverging_color(t: f32) -> [u8; 3]               // t in [-1, 1], cool-warm
//! auto_exposure(&mut RelightTexture) -> Result<f32, RenderError>   // zenith light
//! comparison.exposure_at(&mut Renderer, &LightSet, &ViewOptions) -> Result<f32, RenderError>
//! exposure_for_linear(rgba: &[f32]) -> Option<f32>  // a frame rendered at exposure 1
//! ```
//!
//! All views are in the golden frame: the sample's planes are warped with
//! the registration (`golden_from_sample`), divided by the per-situation
//! photometric gains of `summary.json` (`gains.per_situation`) and looked up
//! at the azimuth compare used (`azimuth_compensation_deg`), so what differs
//! is what compare judged. One [`Renderer`] and one [`Comparison`] serve any
//! number of views: planes are loaded once per comparison and uploaded once
//! per device, so thumbnails (small [`ViewOptions::width`]) are cheap.
//! `golden`, `sample`, `difference` and the sweep take any mesh and camera;
//! `overlay` and `defect_crop` are flat top views of the ABTF frame (the
//! score map and the boxes live there).

use super::cpu::rasterize;
use super::scene::{Camera, Light, LightSet, Mesh, MeshKind};
use super::texture::RelightTexture;
use super::{FrameSpec, Output, RenderError, Renderer};
use crate::abtf::AbtfReader;
use crate::inspect::register::Rigid;
use image::{Rgba, RgbaImage};
use std::path::{Path, PathBuf};

/// What a view is rendered on.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewOptions {
    /// Output size; 0 takes the ABTF's size (for the crop: 192 per panel).
    pub width: u32,
    pub height: u32,
    pub mesh: MeshKind,
    pub camera: Camera,
    /// None: the comparison's exposure (from the golden pole plane).
    pub exposure: Option<f32>,
}

impl Default for ViewOptions {
    fn default() -> Self {
        Self {
            width: 0,
            height: 0,
            mesh: MeshKind::Plane,
            camera: Camera::Top,
            exposure: None,
        }
    }
}

impl ViewOptions {
    /// A flat top view of `width` × `height` (a thumbnail when small).
    pub fn top(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            ..Self::default()
        }
    }
}

/// What the sweep shows per frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepKind {
    Golden,
    Sample,
    /// Golden | sample.
    SideBySide,
    Difference,
}

/// The parts of `summary.json` the views use.
#[derive(Debug, Clone, PartialEq)]
pub struct CompareSummary {
    pub verdict: String,
    pub golden_dir: PathBuf,
    pub sample_path: PathBuf,
    pub golden_from_sample: Rigid,
    pub anomaly_scale: f64,
    /// Golden φ looked at the sample's φ − this (degrees).
    pub azimuth_compensation_deg: f64,
    /// Per situation, sample / golden (empty when absent).
    pub gains: Vec<f64>,
    pub threshold_high: f64,
    pub threshold_low: f64,
}

/// One row of `defects.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct DefectBox {
    pub id: u32,
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
    pub area_mm2: f64,
    pub peak_score: f64,
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub class: String,
}

/// A signed difference heatmap and what its colours mean.
#[derive(Debug, Clone, PartialEq)]
pub struct DifferenceView {
    /// Heatmap with the legend strip below it.
    pub image: RgbaImage,
    /// The difference (sample − golden) at full red; −scale at full blue,
    /// in [`DifferenceView::unit`]s.
    pub scale: f32,
    /// `"z"`: the difference divided by the golden parts' spread under the
    /// same light (the units compare judges in; the scale is
    /// `threshold_high`, the same for every view of a comparison);
    /// `"linear"`: exposed linear radiance (a golden model without
    /// `spread.abtf`, or a sweep's explicit scale).
    pub unit: &'static str,
    /// Rows of `image` taken by the legend (0 when too small for one).
    pub legend_rows: u32,
}

/// Which texture of a comparison a frame shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Which {
    Golden,
    Sample,
    Spread,
}

/// An opened compare folder ready to render.
pub struct Comparison {
    dir: PathBuf,
    summary: CompareSummary,
    defects: Vec<DefectBox>,
    golden: RelightTexture,
    sample: RelightTexture,
    /// Score per golden ABTF pixel.
    anomaly: Vec<f32>,
    mask: Vec<bool>,
    exposure: f32,
    /// The golden spread (`spread.abtf`), for differences in z.
    spread: Option<RelightTexture>,
    /// Automatic exposures already found, by light, mesh, camera and size.
    exposures: Vec<(String, f32)>,
    meshes: Vec<(MeshKind, Mesh)>,
    situations: Vec<(f64, f64, f64)>,
}

impl std::fmt::Debug for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Comparison")
            .field("dir", &self.dir)
            .field("summary", &self.summary)
            .field("defects", &self.defects.len())
            .finish()
    }
}

/// Background of uncovered pixels.
const BACKGROUND: Rgba<u8> = Rgba([24, 24, 28, 255]);

fn cmp_err(dir: &Path, message: impl Into<String>) -> RenderError {
    RenderError::Compare {
        path: dir.to_path_buf(),
        message: message.into(),
    }
}

/// A path stored in summary.json: as written if it exists (absolute, or
/// relative to the working directory), else relative to the compare folder.
fn resolve(dir: &Path, stored: &str) -> PathBuf {
    let p = PathBuf::from(stored);
    if p.exists() || p.is_absolute() {
        return p;
    }
    let alt = dir.join(&p);
    if alt.exists() { alt } else { p }
}

impl Comparison {
    /// Open a `compare --out DIR` folder: summary.json, defects.csv,
    /// situations.csv, anomaly.png, mask.png, and the golden model and
    /// sample ABTF it names.
    pub fn open(dir: &Path) -> Result<Comparison, RenderError> {
        Self::open_with(dir, None, None)
    }

    /// [`Comparison::open`] with the golden folder and/or sample ABTF given
    /// explicitly (when the compare folder was moved away from them).
    pub fn open_with(
        dir: &Path,
        golden_dir: Option<&Path>,
        sample: Option<&Path>,
    ) -> Result<Comparison, RenderError> {
        let summary_path = dir.join("summary.json");
        let text = std::fs::read_to_string(&summary_path).map_err(|source| RenderError::Io {
            path: summary_path.clone(),
            source,
        })?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| RenderError::Input {
            path: summary_path.clone(),
            message: e.to_string(),
        })?;
        let num = |ptr: &str| -> Result<f64, RenderError> {
            v.pointer(ptr)
                .and_then(serde_json::Value::as_f64)
                .filter(|x| x.is_finite())
                .ok_or_else(|| cmp_err(&summary_path, format!("missing or non-numeric key {ptr}")))
        };
        let string = |ptr: &str| -> Result<String, RenderError> {
            v.pointer(ptr)
                .and_then(serde_json::Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| cmp_err(&summary_path, format!("missing key {ptr}")))
        };
        let golden_from_sample = Rigid::new(
            num("/registration/dx_px")?,
            num("/registration/dy_px")?,
            num("/registration/rotation_deg")?,
        );
        let gains: Vec<f64> = v
            .pointer("/gains/per_situation")
            .and_then(serde_json::Value::as_array)
            .map(|a| a.iter().map(|x| x.as_f64().unwrap_or(1.0)).collect())
            .unwrap_or_default();
        let summary = CompareSummary {
            verdict: string("/verdict").unwrap_or_default(),
            golden_dir: match golden_dir {
                Some(g) => g.to_path_buf(),
                None => resolve(dir, &string("/golden/path")?),
            },
            sample_path: match sample {
                Some(s) => s.to_path_buf(),
                None => resolve(dir, &string("/sample/path")?),
            },
            golden_from_sample,
            anomaly_scale: num("/anomaly_scale")?,
            azimuth_compensation_deg: num("/azimuth_compensation_deg").unwrap_or(0.0),
            gains,
            threshold_high: num("/thresholds/threshold_high").unwrap_or(0.0),
            threshold_low: num("/thresholds/threshold_low").unwrap_or(0.0),
        };
        let mut golden = RelightTexture::open_golden(&summary.golden_dir)?;
        let reader =
            AbtfReader::open(&summary.sample_path).map_err(|source| RenderError::Abtf {
                path: summary.sample_path.clone(),
                source,
            })?;
        {
            let h = reader.header();
            if (h.width, h.height) != (golden.width(), golden.height())
                || h.situations.len() != golden.situation_count()
            {
                return Err(cmp_err(
                    &summary.sample_path,
                    format!(
                        "sample is {}x{} with {} situations, golden {}x{} with {}",
                        h.width,
                        h.height,
                        h.situations.len(),
                        golden.width(),
                        golden.height(),
                        golden.situation_count()
                    ),
                ));
            }
        }
        let gains = (!summary.gains.is_empty()).then(|| summary.gains.clone());
        let mut sample = RelightTexture::warped(reader, golden_from_sample, gains)?;
        sample.set_azimuth_offset_deg(-summary.azimuth_compensation_deg);

        let (w, h) = (golden.width(), golden.height());
        let anomaly = read_anomaly(&dir.join("anomaly.png"), w, h, summary.anomaly_scale)?;
        let mask = read_mask(&dir.join("mask.png"), w, h)?;
        let defects = read_defects(&dir.join("defects.csv"))?;
        let situations = read_situations(&dir.join("situations.csv")).unwrap_or_default();
        let exposure = auto_exposure(&mut golden)?;
        // The spread, where the model has one of the same layout (older
        // models, and a spread that does not fit, give linear differences).
        let spread_path = summary.golden_dir.join(crate::golden::SPREAD_FILE);
        let spread = if spread_path.is_file() {
            RelightTexture::open(&spread_path).ok().filter(|t| {
                (t.width(), t.height(), t.situation_count())
                    == (golden.width(), golden.height(), golden.situation_count())
            })
        } else {
            None
        };
        Ok(Comparison {
            dir: dir.to_path_buf(),
            summary,
            defects,
            golden,
            sample,
            anomaly,
            mask,
            exposure,
            spread,
            exposures: Vec::new(),
            meshes: Vec::new(),
            situations,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn summary(&self) -> &CompareSummary {
        &self.summary
    }

    pub fn defects(&self) -> &[DefectBox] {
        &self.defects
    }

    /// The golden part's exposure under the zenith light ([`auto_exposure`]);
    /// views without [`ViewOptions::exposure`] use
    /// [`Comparison::exposure_at`] instead.
    pub fn exposure(&self) -> f32 {
        self.exposure
    }

    /// The automatic exposure of a view: the golden part rendered under
    /// `lights` as the view shows it (at most 128 px across), exposed by
    /// [`exposure_for_linear`]; golden and sample views share it, so
    /// brightness differences stay visible. Cached per light and view.
    pub fn exposure_at(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<f32, RenderError> {
        let key = format!("{lights:?}|{:?}|{:?}", opts.mesh, opts.camera);
        if let Some((_, e)) = self.exposures.iter().find(|(k, _)| *k == key) {
            return Ok(*e);
        }
        let mesh = self.mesh(&opts.mesh)?;
        let (w, h) = self.size();
        let size = (
            if opts.width == 0 { w } else { opts.width },
            if opts.height == 0 { h } else { opts.height },
        );
        let e = probe_exposure(r, &mut self.golden, &mesh, lights, opts.camera, size)?
            .unwrap_or(self.exposure);
        self.exposures.push((key, e));
        Ok(e)
    }

    /// Width and height of the golden frame (ABTF pixels).
    pub fn size(&self) -> (u32, u32) {
        (self.golden.width(), self.golden.height())
    }

    /// The golden and sample textures (for custom scenes).
    pub fn textures_mut(&mut self) -> (&mut RelightTexture, &mut RelightTexture) {
        (&mut self.golden, &mut self.sample)
    }

    /// The light of the worst defect (its (θ, φ) in defects.csv), else of
    /// the situation with the highest max score, else (45°, 0°).
    pub fn default_lights(&self) -> LightSet {
        if let Some(d) = self
            .defects
            .iter()
            .max_by(|a, b| a.peak_score.total_cmp(&b.peak_score))
        {
            return LightSet::directional(d.theta_deg, d.phi_deg);
        }
        if let Some(s) = self.situations.iter().max_by(|a, b| a.2.total_cmp(&b.2)) {
            return LightSet::directional(s.0, s.1);
        }
        LightSet::directional(45.0, 0.0)
    }

    fn mesh(&mut self, kind: &MeshKind) -> Result<Mesh, RenderError> {
        if let Some((_, m)) = self.meshes.iter().find(|(k, _)| k == kind) {
            return Ok(m.clone());
        }
        let (wm, hm) = self.golden.size_mm();
        let m = Mesh::for_kind(kind, wm, hm)?;
        self.meshes.push((kind.clone(), m.clone()));
        Ok(m)
    }

    fn spec(&self, opts: &ViewOptions, output: Output, exposure: f32) -> FrameSpec {
        let (w, h) = self.size();
        FrameSpec {
            width: if opts.width == 0 { w } else { opts.width },
            height: if opts.height == 0 { h } else { opts.height },
            camera: opts.camera,
            exposure,
            output,
        }
    }

    fn render_one(
        &mut self,
        r: &mut Renderer,
        which: Which,
        lights: &LightSet,
        opts: &ViewOptions,
        output: Output,
    ) -> Result<super::Frame, RenderError> {
        let exposure = match opts.exposure {
            Some(e) => e,
            None => self.exposure_at(r, lights, opts)?,
        };
        let mesh = self.mesh(&opts.mesh)?;
        let spec = self.spec(opts, output, exposure);
        let tex = match which {
            Which::Golden => &mut self.golden,
            Which::Sample => &mut self.sample,
            Which::Spread => match self.spread.as_mut() {
                Some(t) => t,
                None => return Err(RenderError::Gpu("no spread texture".into())),
            },
        };
        r.render(tex, &mesh, lights, &spec)
    }

    /// The golden mean relit by `lights`.
    pub fn golden(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        let f = self.render_one(r, Which::Golden, lights, opts, Output::Srgb8)?;
        Ok(on_background(f.to_rgba8()))
    }

    /// The sample (in the golden frame, gain-corrected) relit by `lights`.
    pub fn sample(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        let f = self.render_one(r, Which::Sample, lights, opts, Output::Srgb8)?;
        let mut img = on_background(f.to_rgba8());
        // Where the warp had no sample data, show the background, not black.
        let invalid = self.invalid_pixels(opts, f.width, f.height)?;
        for (p, bad) in img.pixels_mut().zip(invalid) {
            if bad {
                *p = BACKGROUND;
            }
        }
        Ok(img)
    }

    /// Golden | sample, 4 px apart, under the same light.
    pub fn side_by_side(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        let g = self.golden(r, lights, opts)?;
        let s = self.sample(r, lights, opts)?;
        Ok(hstack(&[g, s], 4))
    }

    /// The signed difference heatmap with its legend: sample − golden over
    /// the golden spread under the same light, in z, at ±`threshold_high`
    /// (the same scale for every view of the comparison); without a spread,
    /// the exposed linear RGB mean at the 99th percentile of |difference|.
    pub fn difference(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        Ok(self.difference_view(r, lights, opts, None)?.image)
    }

    /// [`Comparison::difference`] with a fixed `scale` (exposed linear units
    /// at full colour, so a sweep can pass one scale for all frames; None:
    /// z at ±`threshold_high` where the model has a spread, else the 99th
    /// percentile of |difference|). Pixels where the warped sample has no
    /// data are drawn grey.
    pub fn difference_view(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
        scale: Option<f32>,
    ) -> Result<DifferenceView, RenderError> {
        let g = self.render_one(r, Which::Golden, lights, opts, Output::Linear)?;
        let s = self.render_one(r, Which::Sample, lights, opts, Output::Linear)?;
        let fixed = scale.filter(|s| s.is_finite() && *s > 0.0);
        // In z where the model has a spread and no linear scale was asked.
        let sd = match (&self.spread, fixed) {
            (Some(_), None) => {
                Some(self.render_one(r, Which::Spread, lights, opts, Output::Linear)?)
            }
            _ => None,
        };
        let (w, h) = (g.width, g.height);
        let (gl, sl) = match (g.linear(), s.linear()) {
            (Some(a), Some(b)) => (a, b),
            _ => return Err(RenderError::Gpu("linear frame expected".into())),
        };
        let dl = sd.as_ref().and_then(|f| f.linear());
        // Which output pixels see a texel the warped sample has no data for.
        let invalid = self.invalid_pixels(opts, w, h)?;
        let npx = w as usize * h as usize;
        let mut diff = vec![f32::NAN; npx];
        for i in 0..npx {
            let (a, b) = (&gl[4 * i..4 * i + 4], &sl[4 * i..4 * i + 4]);
            if a[3] > 0.0 && !invalid.get(i).copied().unwrap_or(false) {
                diff[i] = match dl {
                    // Mean z over the channels that have a spread.
                    Some(d) => {
                        let (mut sum, mut n) = (0f32, 0u32);
                        for c in 0..3 {
                            let sig = d[4 * i + c];
                            if sig.is_finite() && sig > 0.0 {
                                sum += (b[c] - a[c]) / sig;
                                n += 1;
                            }
                        }
                        if n > 0 { sum / n as f32 } else { f32::NAN }
                    }
                    None => ((b[0] - a[0]) + (b[1] - a[1]) + (b[2] - a[2])) / 3.0,
                };
            }
        }
        let unit = if dl.is_some() { "z" } else { "linear" };
        let z_scale = (self.summary.threshold_high > 0.0)
            .then_some(self.summary.threshold_high as f32)
            .unwrap_or(6.0);
        let scale = match (fixed, dl) {
            (Some(s), _) => s,
            (None, Some(_)) => z_scale,
            (None, None) => {
                let mut mags: Vec<f32> = diff
                    .iter()
                    .filter(|d| d.is_finite())
                    .map(|d| d.abs())
                    .collect();
                if mags.is_empty() {
                    1e-3
                } else {
                    let k = (mags.len() * 99 / 100).min(mags.len() - 1);
                    mags.select_nth_unstable_by(k, f32::total_cmp);
                    mags[k].max(1e-3)
                }
            }
        };
        let mut img = RgbaImage::from_pixel(w, h, BACKGROUND);
        for (i, d) in diff.iter().enumerate() {
            let (x, y) = ((i % w as usize) as u32, (i / w as usize) as u32);
            if d.is_finite() {
                let c = diverging_color(d / scale);
                img.put_pixel(x, y, Rgba([c[0], c[1], c[2], 255]));
            } else if gl[4 * i + 3] > 0.0 {
                img.put_pixel(x, y, Rgba([96, 96, 96, 255]));
            }
        }
        let legend = legend_strip(w, scale, unit);
        let legend_rows = legend.height();
        Ok(DifferenceView {
            image: vstack(&img, &legend),
            scale,
            unit,
            legend_rows,
        })
    }

    fn invalid_pixels(
        &mut self,
        opts: &ViewOptions,
        w: u32,
        h: u32,
    ) -> Result<Vec<bool>, RenderError> {
        let Some(valid) = self.sample.valid_mask().map(<[bool]>::to_vec) else {
            return Ok(Vec::new());
        };
        let (tw, th) = (self.sample.width(), self.sample.height());
        let mesh = self.mesh(&opts.mesh)?;
        let vp = opts
            .camera
            .clip_from_world(mesh.bounds(), w as f32 / h as f32);
        let gb = rasterize(&mesh, vp, w, h);
        Ok(gb
            .frags
            .iter()
            .map(|f| match f {
                Some(f) => {
                    let x = ((f.uv[0] * tw as f32).floor().max(0.0) as u32).min(tw - 1);
                    let y = ((f.uv[1] * th as f32).floor().max(0.0) as u32).min(th - 1);
                    !valid[(y * tw + x) as usize]
                }
                None => false,
            })
            .collect())
    }

    /// The golden part (grey) with the anomaly score as a heat overlay
    /// (transparent below `threshold_low`, yellow to red up to twice
    /// `threshold_high`), the defect mask outlined in magenta and each
    /// defect's box in white. A flat top view, scaled to the options' size.
    pub fn overlay(
        &mut self,
        r: &mut Renderer,
        lights: &LightSet,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        let (w, h) = self.size();
        let flat = ViewOptions {
            width: w,
            height: h,
            mesh: MeshKind::Plane,
            camera: Camera::Top,
            exposure: opts.exposure,
        };
        let base = self.golden(r, lights, &flat)?;
        let lo = self.summary.threshold_low.max(0.0) as f32;
        let hi = (2.0 * self.summary.threshold_high).max(f64::from(lo) + 1e-3) as f32;
        let mut img = RgbaImage::new(w, h);
        for (x, y, px) in img.enumerate_pixels_mut() {
            let i = (y * w + x) as usize;
            let b = base.get_pixel(x, y).0;
            let grey =
                (0.2126 * f32::from(b[0]) + 0.7152 * f32::from(b[1]) + 0.0722 * f32::from(b[2]))
                    * 0.8;
            let mut c = [grey; 3];
            let s = self.anomaly[i];
            if s > lo {
                let t = ((s - lo) / (hi - lo)).clamp(0.0, 1.0);
                let heat = [255.0, 255.0 * (1.0 - t), 0.0];
                let a = 0.35 + 0.5 * t;
                for k in 0..3 {
                    c[k] = c[k] * (1.0 - a) + heat[k] * a;
                }
            }
            if self.mask[i] && is_edge(&self.mask, w, h, x, y) {
                c = [255.0, 0.0, 255.0];
            }
            *px = Rgba([c[0] as u8, c[1] as u8, c[2] as u8, 255]);
        }
        for d in &self.defects {
            draw_rect(
                &mut img,
                d.x,
                d.y,
                d.width,
                d.height,
                Rgba([255, 255, 255, 255]),
            );
            draw_text(
                &mut img,
                &d.id.to_string(),
                d.x as i64,
                d.y as i64 - 7,
                1,
                Rgba([255, 255, 255, 255]),
            );
        }
        Ok(resize_to(img, opts.width, opts.height))
    }

    /// Golden | sample | difference around defect `id` (its box plus a
    /// margin of half its size, at least 8 px, made square), lit by `lights`
    /// or, when None, from the defect's own (θ, φ). Each panel is
    /// `opts.width` × `opts.height` (0: 192 × 192).
    pub fn defect_crop(
        &mut self,
        r: &mut Renderer,
        id: u32,
        lights: Option<&LightSet>,
        opts: &ViewOptions,
    ) -> Result<RgbaImage, RenderError> {
        let d = self
            .defects
            .iter()
            .find(|d| d.id == id)
            .cloned()
            .ok_or_else(|| RenderError::NoDefect {
                id,
                path: self.dir.join("defects.csv"),
            })?;
        let lights = lights
            .cloned()
            .unwrap_or_else(|| LightSet::directional(d.theta_deg, d.phi_deg));
        let (w, h) = self.size();
        let side = (d.width.max(d.height) as f32 * 2.0).max(d.width.max(d.height) as f32 + 16.0);
        let side = side.min(w.min(h) as f32);
        let cx = d.x as f32 + d.width as f32 * 0.5;
        let cy = d.y as f32 + d.height as f32 * 0.5;
        let x0 = (cx - side * 0.5).clamp(0.0, (w as f32 - side).max(0.0));
        let y0 = (cy - side * 0.5).clamp(0.0, (h as f32 - side).max(0.0));
        let camera = Camera::TopRegion {
            u0: x0 / w as f32,
            v0: y0 / h as f32,
            u1: (x0 + side) / w as f32,
            v1: (y0 + side) / h as f32,
        };
        let panel = ViewOptions {
            width: if opts.width == 0 { 192 } else { opts.width },
            height: if opts.height == 0 { 192 } else { opts.height },
            mesh: MeshKind::Plane,
            camera,
            exposure: opts.exposure,
        };
        let g = self.golden(r, &lights, &panel)?;
        let s = self.sample(r, &lights, &panel)?;
        let mut dv = self.difference_view(r, &lights, &panel, None)?.image;
        // The defect's box on the difference panel.
        let sx = panel.width as f32 / side;
        let sy = panel.height as f32 / side;
        draw_rect(
            &mut dv,
            ((d.x as f32 - x0) * sx) as u32,
            ((d.y as f32 - y0) * sy) as u32,
            ((d.width as f32 * sx) as u32).max(1),
            ((d.height as f32 * sy) as u32).max(1),
            Rgba([255, 255, 255, 255]),
        );
        Ok(hstack(&[g, s, dv], 4))
    }

    /// `n_frames` frames with the light at θ = `theta_deg`, φ = 360·k/n.
    /// Difference frames share one colour scale (the largest of the frames'
    /// own) so the sweep does not flicker.
    pub fn light_sweep(
        &mut self,
        r: &mut Renderer,
        kind: SweepKind,
        theta_deg: f64,
        n_frames: usize,
        opts: &ViewOptions,
    ) -> Result<Vec<RgbaImage>, RenderError> {
        if n_frames == 0 || n_frames > 3600 {
            return Err(RenderError::invalid(
                "sweep frames",
                format!("{n_frames}: expected 1 to 3600"),
            ));
        }
        let lights: Vec<LightSet> = (0..n_frames)
            .map(|k| LightSet::directional(theta_deg, 360.0 * k as f64 / n_frames as f64))
            .collect();
        match kind {
            SweepKind::Golden => lights.iter().map(|l| self.golden(r, l, opts)).collect(),
            SweepKind::Sample => lights.iter().map(|l| self.sample(r, l, opts)).collect(),
            SweepKind::SideBySide => lights
                .iter()
                .map(|l| self.side_by_side(r, l, opts))
                .collect(),
            SweepKind::Difference => {
                let mut scale = 0.0f32;
                for l in &lights {
                    scale = scale.max(self.difference_view(r, l, opts, None)?.scale);
                }
                lights
                    .iter()
                    .map(|l| Ok(self.difference_view(r, l, opts, Some(scale))?.image))
                    .collect()
            }
        }
    }
}

/// Exposure that maps the 99th percentile of the pole plane's brightest
/// channel (for scattered tables: the blend at the zenith) to 0.8 of
/// display white: the part as seen from near the zenith fills the display
/// range, highlights under grazing light may clip.
/// The exposure of a linear RGBA frame rendered at exposure 1, from the
/// covered pixels' brightest channel: the 99th percentile maps to 0.8, with
/// the median kept between 0.18 and 0.30 (sRGB grey 118-149, a photograph's
/// mid-tones: a flat matte part is not washed out, highlights do not leave
/// the part dark), but never so bright that more than a tenth of the part
/// clips (the 90th percentile stays ≤ 0.95). `None` for a frame with
/// nothing lit.
pub fn exposure_for_linear(rgba: &[f32]) -> Option<f32> {
    let mut m: Vec<f32> = rgba
        .chunks_exact(4)
        .filter(|c| c[3] > 0.0)
        .map(|c| c[0].max(c[1]).max(c[2]))
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if m.is_empty() {
        return None;
    }
    let n = m.len();
    let mut q = |f: usize| {
        let k = (n * f / 100).min(n - 1);
        *m.select_nth_unstable_by(k, f32::total_cmp).1
    };
    let (p50, p90, p99) = (q(50), q(90), q(99));
    let e = (0.8 / p99).clamp(0.18 / p50, 0.30 / p50).min(0.95 / p90);
    (e.is_finite() && e > 0.0).then_some(e)
}

/// The automatic exposure of a view of `size` pixels: `texture` rendered
/// under `lights` at exposure 1 and at most 128 px across, exposed by
/// [`exposure_for_linear`] (`None`: nothing lit).
pub fn probe_exposure(
    r: &mut Renderer,
    texture: &mut RelightTexture,
    mesh: &Mesh,
    lights: &LightSet,
    camera: Camera,
    size: (u32, u32),
) -> Result<Option<f32>, RenderError> {
    let (w, h) = size;
    let k = (w.max(h) as f32 / 128.0).max(1.0);
    let spec = FrameSpec {
        width: ((w as f32 / k).round() as u32).max(1),
        height: ((h as f32 / k).round() as u32).max(1),
        camera,
        exposure: 1.0,
        output: Output::Linear,
    };
    let f = r.render(texture, mesh, lights, &spec)?;
    Ok(f.linear().and_then(exposure_for_linear))
}

pub fn auto_exposure(texture: &mut RelightTexture) -> Result<f32, RenderError> {
    let pole = texture.zenith_plane()?;
    let mut m: Vec<f32> = pole
        .chunks_exact(3)
        .map(|c| c[0].max(c[1]).max(c[2]))
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if m.is_empty() {
        return Ok(1.0);
    }
    let k = (m.len() * 99 / 100).min(m.len() - 1);
    m.select_nth_unstable_by(k, f32::total_cmp);
    Ok(0.8 / m[k])
}

fn read_anomaly(path: &Path, w: u32, h: u32, scale: f64) -> Result<Vec<f32>, RenderError> {
    let img = image::open(path).map_err(|e| RenderError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let g = img.to_luma16();
    if g.dimensions() != (w, h) {
        return Err(RenderError::Image {
            path: path.to_path_buf(),
            message: format!("{}x{}, golden frame is {w}x{h}", g.width(), g.height()),
        });
    }
    let inv = if scale > 0.0 { 1.0 / scale } else { 0.0 };
    Ok(g.pixels()
        .map(|p| (f64::from(p.0[0]) * inv) as f32)
        .collect())
}

fn read_mask(path: &Path, w: u32, h: u32) -> Result<Vec<bool>, RenderError> {
    let img = image::open(path).map_err(|e| RenderError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let g = img.to_luma8();
    if g.dimensions() != (w, h) {
        return Err(RenderError::Image {
            path: path.to_path_buf(),
            message: format!("{}x{}, golden frame is {w}x{h}", g.width(), g.height()),
        });
    }
    Ok(g.pixels().map(|p| p.0[0] >= 128).collect())
}

fn csv_records(path: &Path) -> Result<(csv::StringRecord, Vec<csv::StringRecord>), RenderError> {
    let mut rd = csv::Reader::from_path(path).map_err(|e| RenderError::Input {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let header = rd
        .headers()
        .map_err(|e| RenderError::Input {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?
        .clone();
    let rows = rd
        .records()
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| RenderError::Input {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok((header, rows))
}

fn field<T: std::str::FromStr>(
    path: &Path,
    header: &csv::StringRecord,
    row: &csv::StringRecord,
    line: usize,
    key: &str,
) -> Result<T, RenderError> {
    let col = header
        .iter()
        .position(|h| h == key)
        .ok_or_else(|| RenderError::Input {
            path: path.to_path_buf(),
            message: format!("no column {key}"),
        })?;
    row.get(col)
        .and_then(|s| s.trim().parse().ok())
        .ok_or_else(|| RenderError::Input {
            path: path.to_path_buf(),
            message: format!("row {line}: bad {key} {:?}", row.get(col).unwrap_or("")),
        })
}

fn read_defects(path: &Path) -> Result<Vec<DefectBox>, RenderError> {
    let (hd, rows) = csv_records(path)?;
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            let line = i + 2;
            Ok(DefectBox {
                id: field(path, &hd, r, line, "id")?,
                x: field(path, &hd, r, line, "x")?,
                y: field(path, &hd, r, line, "y")?,
                width: field(path, &hd, r, line, "width")?,
                height: field(path, &hd, r, line, "height")?,
                area_mm2: field(path, &hd, r, line, "area_mm2")?,
                peak_score: field(path, &hd, r, line, "peak_score")?,
                theta_deg: field(path, &hd, r, line, "theta_deg")?,
                phi_deg: field(path, &hd, r, line, "phi_deg")?,
                class: field(path, &hd, r, line, "class")?,
            })
        })
        .collect()
}

fn read_situations(path: &Path) -> Result<Vec<(f64, f64, f64)>, RenderError> {
    let (hd, rows) = csv_records(path)?;
    rows.iter()
        .enumerate()
        .map(|(i, r)| {
            Ok((
                field(path, &hd, r, i + 2, "theta_deg")?,
                field(path, &hd, r, i + 2, "phi_deg")?,
                field(path, &hd, r, i + 2, "max_score")?,
            ))
        })
        .collect()
}

/// Uncovered (alpha 0) pixels take the background colour.
fn on_background(mut img: RgbaImage) -> RgbaImage {
    for p in img.pixels_mut() {
        if p.0[3] == 0 {
            *p = BACKGROUND;
        } else {
            p.0[3] = 255;
        }
    }
    img
}

fn resize_to(img: RgbaImage, w: u32, h: u32) -> RgbaImage {
    let (w, h) = (
        if w == 0 { img.width() } else { w },
        if h == 0 { img.height() } else { h },
    );
    if (w, h) == img.dimensions() {
        img
    } else {
        image::imageops::resize(&img, w, h, image::imageops::FilterType::Triangle)
    }
}

fn is_edge(mask: &[bool], w: u32, h: u32, x: u32, y: u32) -> bool {
    let at = |x: i64, y: i64| {
        x < 0
            || y < 0
            || x >= i64::from(w)
            || y >= i64::from(h)
            || !mask[(y as u32 * w + x as u32) as usize]
    };
    let (x, y) = (i64::from(x), i64::from(y));
    at(x - 1, y) || at(x + 1, y) || at(x, y - 1) || at(x, y + 1)
}

fn draw_rect(img: &mut RgbaImage, x: u32, y: u32, w: u32, h: u32, c: Rgba<u8>) {
    let (iw, ih) = img.dimensions();
    if iw == 0 || ih == 0 {
        return;
    }
    let x1 = (x + w.max(1) - 1).min(iw - 1);
    let y1 = (y + h.max(1) - 1).min(ih - 1);
    if x >= iw || y >= ih {
        return;
    }
    for xx in x..=x1 {
        img.put_pixel(xx, y, c);
        img.put_pixel(xx, y1, c);
    }
    for yy in y..=y1 {
        img.put_pixel(x, yy, c);
        img.put_pixel(x1, yy, c);
    }
}

/// Images side by side on the background colour, `gap_px` apart, top-aligned.
pub fn hstack(images: &[RgbaImage], gap_px: u32) -> RgbaImage {
    let w: u32 = images.iter().map(|i| i.width()).sum::<u32>()
        + gap_px * images.len().saturating_sub(1) as u32;
    let h = images.iter().map(|i| i.height()).max().unwrap_or(0);
    let mut out = RgbaImage::from_pixel(w.max(1), h.max(1), BACKGROUND);
    let mut x = 0i64;
    for img in images {
        image::imageops::overlay(&mut out, img, x, 0);
        x += i64::from(img.width() + gap_px);
    }
    out
}

fn vstack(top: &RgbaImage, bottom: &RgbaImage) -> RgbaImage {
    let w = top.width().max(bottom.width());
    let mut out = RgbaImage::from_pixel(w, top.height() + bottom.height(), BACKGROUND);
    image::imageops::overlay(&mut out, top, 0, 0);
    image::imageops::overlay(&mut out, bottom, 0, i64::from(top.height()));
    out
}

/// Moreland's smooth cool-warm diverging map (33 entries, sRGB), perceptually
/// even in lightness on both sides of the neutral centre; what ParaView and
/// matplotlib ("coolwarm") use for signed data.
const COOL_WARM: [[u8; 3]; 33] = [
    [59, 76, 192],
    [68, 90, 204],
    [77, 104, 215],
    [87, 117, 225],
    [98, 130, 234],
    [108, 142, 241],
    [119, 154, 247],
    [130, 165, 251],
    [141, 176, 254],
    [152, 185, 255],
    [163, 194, 255],
    [174, 201, 253],
    [184, 208, 249],
    [194, 213, 244],
    [204, 217, 238],
    [213, 219, 230],
    [221, 221, 221],
    [229, 216, 209],
    [236, 211, 197],
    [241, 204, 185],
    [245, 196, 173],
    [247, 187, 160],
    [247, 177, 148],
    [247, 166, 135],
    [244, 154, 123],
    [241, 141, 111],
    [236, 127, 99],
    [229, 112, 88],
    [222, 96, 77],
    [213, 80, 66],
    [203, 62, 56],
    [192, 40, 47],
    [180, 4, 38],
];

/// The diverging colour of `t` in [−1, 1] (clamped; NaN is the centre):
/// blue for negative (sample darker), neutral grey at 0, red for positive.
pub fn diverging_color(t: f32) -> [u8; 3] {
    let t = if t.is_nan() { 0.0 } else { t.clamp(-1.0, 1.0) };
    let x = (t + 1.0) * 0.5 * (COOL_WARM.len() - 1) as f32;
    let i = (x.floor() as usize).min(COOL_WARM.len() - 2);
    let f = x - i as f32;
    let (a, b) = (COOL_WARM[i], COOL_WARM[i + 1]);
    [0, 1, 2].map(|k| (f32::from(a[k]) + (f32::from(b[k]) - f32::from(a[k])) * f).round() as u8)
}

/// The legend below a difference heatmap: the colour bar from −scale to
/// +scale with its end and centre values (in exposed linear units, where 1 is
/// display white). Empty when narrower than 24 px.
fn legend_strip(width: u32, scale: f32, unit: &str) -> RgbaImage {
    if width < 24 {
        return RgbaImage::new(width.max(1), 0);
    }
    let text_scale = if width >= 256 { 2 } else { 1 };
    let bar_h = 6 * text_scale;
    let h = bar_h + 5 * text_scale + 6;
    let mut img = RgbaImage::from_pixel(width, h, BACKGROUND);
    let (x0, x1) = (2u32, width - 3);
    for x in x0..=x1 {
        let t = (x - x0) as f32 / (x1 - x0).max(1) as f32 * 2.0 - 1.0;
        let c = diverging_color(t);
        for y in 2..2 + bar_h {
            img.put_pixel(x, y, Rgba([c[0], c[1], c[2], 255]));
        }
    }
    let white = Rgba([230, 230, 230, 255]);
    let ty = i64::from(bar_h + 4);
    let lo = format!("-{}", short_number(scale));
    let hi = if unit == "z" {
        format!("+{} z", short_number(scale))
    } else {
        format!("+{}", short_number(scale))
    };
    draw_text(&mut img, &lo, i64::from(x0), ty, text_scale, white);
    let cw = text_width("0", text_scale);
    draw_text(
        &mut img,
        "0",
        i64::from(width / 2) - cw / 2,
        ty,
        text_scale,
        white,
    );
    let hw = text_width(&hi, text_scale);
    draw_text(&mut img, &hi, i64::from(x1) - hw + 1, ty, text_scale, white);
    img
}

/// A number in at most ~5 characters (3 significant digits).
fn short_number(v: f32) -> String {
    if !v.is_finite() {
        return "0".into();
    }
    if v >= 100.0 {
        format!("{v:.0}")
    } else if v >= 1.0 {
        format!("{v:.2}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else if v >= 0.001 {
        format!("{v:.3}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// 3 × 5 pixel glyphs (rows top to bottom, bit 2 = left column).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        'e' => [0, 7, 7, 4, 7],
        'z' => [0, 7, 1, 2, 7],
        _ => [0; 5],
    }
}

pub(crate) fn text_width(s: &str, scale: u32) -> i64 {
    (s.chars().count() as i64 * 4 - 1).max(0) * i64::from(scale)
}

/// Digits, `.`, `-`, `+`, `e`, `z` in a 3×5 pixel font, `scale`× enlarged.
pub(crate) fn draw_text(img: &mut RgbaImage, s: &str, x: i64, y: i64, scale: u32, c: Rgba<u8>) {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let sc = i64::from(scale.max(1));
    for (k, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits & (4 >> col) == 0 {
                    continue;
                }
                for dy in 0..sc {
                    for dx in 0..sc {
                        let px = x + (k as i64 * 4 + col) * sc + dx;
                        let py = y + row as i64 * sc + dy;
                        if px >= 0 && py >= 0 && px < w && py < h {
                            img.put_pixel(px as u32, py as u32, c);
                        }
                    }
                }
            }
        }
    }
}

/// Write frames as an endlessly looping GIF (`frame_ms` per frame; GIF
/// quantizes each frame to 256 colours).
pub fn write_gif(path: &Path, frames: &[RgbaImage], frame_ms: u32) -> Result<(), RenderError> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let err = |m: String| RenderError::Image {
        path: path.to_path_buf(),
        message: m,
    };
    if frames.is_empty() {
        return Err(err("no frames to write".into()));
    }
    let file = std::fs::File::create(path).map_err(|source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)
        .map_err(|e| err(e.to_string()))?;
    let delay = image::Delay::from_numer_denom_ms(frame_ms.max(10), 1);
    for f in frames {
        enc.encode_frame(image::Frame::from_parts(f.clone(), 0, 0, delay))
            .map_err(|e| err(e.to_string()))?;
    }
    Ok(())
}

/// Light direction strings for file names and captions: "θ60 φ30".
pub fn describe_lights(lights: &LightSet) -> String {
    lights
        .lights
        .iter()
        .map(|l| match l {
            Light::Directional {
                theta_deg, phi_deg, ..
            } => format!("θ{theta_deg:.0} φ{phi_deg:.0}"),
            Light::Point { position_mm, .. } => format!(
                "point ({:.0}, {:.0}, {:.0}) mm",
                position_mm[0], position_mm[1], position_mm[2]
            ),
        })
        .collect::<Vec<_>>()
        .join(" + ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diverging_map_is_symmetric_around_grey() {
        assert_eq!(diverging_color(0.0), [221, 221, 221]);
        assert_eq!(diverging_color(-1.0), [59, 76, 192]);
        assert_eq!(diverging_color(1.0), [180, 4, 38]);
        assert_eq!(diverging_color(f32::NAN), [221, 221, 221]);
        assert_eq!(diverging_color(5.0), [180, 4, 38]);
    }

    #[test]
    fn legend_and_stacks_have_expected_sizes() {
        let l = legend_strip(300, 0.125, "linear");
        assert_eq!(l.width(), 300);
        assert!(l.height() > 10);
        assert_eq!(legend_strip(10, 1.0, "linear").height(), 0);
        let a = RgbaImage::new(3, 2);
        let b = RgbaImage::new(5, 4);
        let s = hstack(&[a, b], 2);
        assert_eq!(s.dimensions(), (10, 4));
        assert_eq!(short_number(0.125), "0.125");
        assert_eq!(short_number(12.5), "12.5");
    }
}
