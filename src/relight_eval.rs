//! Relighting accuracy: how well an ABTF predicts a photograph under a light
//! it was not built with (`abtf-inspect relight-eval`, `docs/relight-eval.md`).
//!
//! Why: relit views are what an operator judges defects by, so the
//! interpolation has to be right between the captured lights, not only at
//! them. Two data sets, each against the classic per-pixel PTM baseline
//! (Malzbender et al. 2001, [`crate::ptm`], fitted by least squares):
//!
//! - **Leave-one-out on a capture folder** (default `samples/psm-cat`, real
//!   photographs, 12 dome lights): for each image, the ABTF is built by the
//!   real build pipeline from the other images, relit by the renderer (CPU
//!   reference unless `--backend` says otherwise) at the held-out light with
//!   the ABTF interpolation (scattered: the triangulation of
//!   [`crate::lighting::scattered`]), and compared with the held-out photo
//!   inside the mask. The PTM is fitted to the same remaining images.
//! - **Virtual rig, grid interpolation** (default the quick profile, 10 × 8
//!   situations): the grid ABTF is scanned and built as usual; truth is the
//!   virtual rig's own noise-free image ([`SimRig::render_ideal_plane`]) at
//!   every in-between direction (θ halfway between LED rings, turntable
//!   halfway between steps: 9 × 8 = 72 directions), rendered by a rig with
//!   those LEDs and steps and the same part placement. The PTM is fitted to
//!   the 80 scanned planes.
//!
//! PSNR is over sRGB-encoded values in [0, 1] (`10·log10(1 / MSE)`, every
//! channel, mask pixels only), the space the photographs were stored in:
//! ABTF radiance times `display_scale` (1 for photographs, the exposure time
//! for the virtual rig, whose ABTF values are reading / exposure), clamped
//! to [0, 1] and encoded. The PTM is fitted twice: to the encoded values
//! (what RTI tools do with photographs) and to the linear values (then
//! encoded), reported as `ptm-srgb` and `ptm-linear`. Hemispherical
//! harmonics ([`crate::hsh`], RTIViewer's `.rti` basis) of order 2 (4 terms)
//! and 3 (9 terms) are fitted to the encoded values as well (`hsh2-srgb`,
//! `hsh3-srgb`); order 3 needs 9 remaining lights.
//!
//! Times are per image: `fit_s` is the build (ABTF) or the least-squares fit
//! (PTM), shared builds and fits divided by the number of images they
//! serve; `relight_s` is the render or the polynomial evaluation.

use crate::build::{BuildOptions, BuildPlan, build_abtf};
use crate::hsh::HshFitter;
use crate::image_buf::ImageF32;
use crate::lighting::{Situation, SituationTable, rig_phi_deg};
use crate::profile::Profile;
use crate::ptm::{PtmFitter, TERMS, basis};
use crate::render::shade::encode_srgb;
use crate::render::{Backend, Camera, FrameSpec, LightSet, Mesh, Output, RelightTexture, Renderer};
use crate::rig::folder::FolderRig;
use crate::rig::sim::SimRig;
use crate::rig::{CaptureGeometry, FrameInfo, FrameSource, RigError};
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Errors of the benchmark; each names the input at fault.
#[derive(Debug, thiserror::Error)]
pub enum RelightEvalError {
    #[error("{0}")]
    Rig(#[from] RigError),
    #[error("{0}")]
    Build(#[from] crate::build::BuildError),
    #[error("{0}")]
    Render(#[from] crate::render::RenderError),
    #[error("{0}")]
    Ptm(#[from] crate::ptm::PtmError),
    #[error("{0}")]
    Hsh(#[from] crate::hsh::HshError),
    #[error("{0}")]
    Profile(#[from] crate::profile::ProfileError),
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn input(path: &Path, message: impl Into<String>) -> RelightEvalError {
    RelightEvalError::Input {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// A frame source that decodes every frame of another once and serves the
/// copies (leave-one-out builds the same frames many times).
pub struct CachedSource {
    geometry: CaptureGeometry,
    frames: Vec<FrameInfo>,
    images: Vec<ImageF32>,
    describe: String,
}

impl CachedSource {
    pub fn new(inner: &dyn FrameSource) -> Result<Self, RigError> {
        let images = (0..inner.frames().len())
            .into_par_iter()
            .map(|i| inner.load(i))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            geometry: inner.geometry().clone(),
            frames: inner.frames().to_vec(),
            images,
            describe: inner.describe(),
        })
    }
}

impl FrameSource for CachedSource {
    fn geometry(&self) -> &CaptureGeometry {
        &self.geometry
    }

    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        self.images
            .get(index)
            .cloned()
            .ok_or_else(|| RigError::Other(format!("frame {index} out of range")))
    }

    fn describe(&self) -> String {
        self.describe.clone()
    }
}

/// Another source without one frame.
pub struct Without<'a> {
    inner: &'a dyn FrameSource,
    skip: usize,
    frames: Vec<FrameInfo>,
}

impl<'a> Without<'a> {
    pub fn new(inner: &'a dyn FrameSource, skip: usize) -> Self {
        let frames = inner
            .frames()
            .iter()
            .enumerate()
            .filter(|(i, _)| *i != skip)
            .map(|(_, f)| f.clone())
            .collect();
        Self {
            inner,
            skip,
            frames,
        }
    }
}

impl FrameSource for Without<'_> {
    fn geometry(&self) -> &CaptureGeometry {
        self.inner.geometry()
    }

    fn frames(&self) -> &[FrameInfo] {
        &self.frames
    }

    fn load(&self, index: usize) -> Result<ImageF32, RigError> {
        self.inner
            .load(if index >= self.skip { index + 1 } else { index })
    }

    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// One prediction of one held-out image.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub dataset: String,
    pub image: String,
    pub theta_deg: f64,
    pub phi_deg: f64,
    /// Whether the held-out light lies inside the hull of the others
    /// (scattered tables; grids: always true).
    pub inside_hull: bool,
    pub method: String,
    pub psnr_db: f64,
    pub fit_s: f64,
    pub relight_s: f64,
}

/// Mean, median PSNR and median time of one (dataset, method).
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    pub dataset: String,
    pub method: String,
    pub images: usize,
    pub mean_psnr_db: f64,
    pub median_psnr_db: f64,
    /// Median over images of fit_s + relight_s.
    pub median_s: f64,
    pub median_relight_s: f64,
}

/// What the benchmark measured.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub rows: Vec<Row>,
    pub summary: Vec<Summary>,
    pub renderer: String,
}

/// `abtf-inspect relight-eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct RelightEvalArgs {
    /// Capture folder for the leave-one-out benchmark.
    #[arg(long, default_value = "samples/psm-cat")]
    pub capture: PathBuf,
    /// Mask (white = evaluated) in the camera frame at rotary 0; default
    /// CAPTURE/mask.png when present, else every pixel.
    #[arg(long)]
    pub mask: Option<PathBuf>,
    /// Profile of the virtual-rig grid benchmark.
    #[arg(long, default_value = "quick")]
    pub profile: String,
    /// Seed of the virtual part.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Skip the capture-folder benchmark.
    #[arg(long)]
    pub no_capture: bool,
    /// Skip the virtual-rig benchmark.
    #[arg(long)]
    pub no_virtual: bool,
    /// Renderer for the ABTF relighting: cpu (default), auto, vulkan, gl.
    #[arg(long, default_value = "cpu")]
    pub backend: String,
    /// Output folder (relight-eval.csv, summary.csv).
    #[arg(long, default_value = "reports/relight-eval")]
    pub out: PathBuf,
}

/// sRGB value of a radiance after scaling (see the module docs).
fn display(v: f32, scale: f64) -> f64 {
    let x = if v.is_finite() {
        (f64::from(v) * scale).clamp(0.0, 1.0)
    } else {
        0.0
    };
    f64::from(encode_srgb(x as f32))
}

/// PSNR (dB) of `pred` against `truth` (display values, `ch` interleaved
/// channels per pixel) over the pixels where `mask` is true (all when
/// `None`); infinite for a perfect prediction.
pub fn psnr(pred: &[f64], truth: &[f64], ch: usize, mask: Option<&[bool]>) -> f64 {
    let mut se = 0.0;
    let mut n = 0usize;
    for (px, (p, t)) in pred
        .chunks_exact(ch)
        .zip(truth.chunks_exact(ch))
        .enumerate()
    {
        if mask.is_some_and(|m| !m.get(px).copied().unwrap_or(false)) {
            continue;
        }
        for (a, b) in p.iter().zip(t) {
            se += (a - b) * (a - b);
            n += 1;
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    let mse = se / n as f64;
    if mse <= 0.0 {
        f64::INFINITY
    } else {
        10.0 * (1.0 / mse).log10()
    }
}

/// A one-light relighting of `tex` at (θ, φ), top view, in display values
/// (`ch` channels per pixel).
fn relight(
    renderer: &mut Renderer,
    tex: &mut RelightTexture,
    s: &Situation,
    ch: usize,
    scale: f64,
) -> Result<Vec<f64>, RelightEvalError> {
    let (wm, hm) = tex.size_mm();
    let spec = FrameSpec {
        camera: Camera::Top,
        output: Output::Linear,
        ..FrameSpec::top(tex.width(), tex.height(), 1.0)
    };
    let f = renderer.render(
        tex,
        &Mesh::plane(wm, hm),
        &LightSet::directional(s.theta_deg, s.phi_deg),
        &spec,
    )?;
    let lin = f
        .linear()
        .ok_or_else(|| input(tex.label(), "renderer returned no linear frame"))?;
    Ok(lin
        .chunks_exact(4)
        .flat_map(|px| {
            px[..ch]
                .iter()
                .map(|&v| display(v, scale))
                .collect::<Vec<_>>()
        })
        .collect())
}

/// PTM predictions at `light` from `planes` (ABTF radiance, `dirs` their
/// lights): fitted in display space and in linear space. Returns the two
/// predictions and the fit and evaluation seconds of each.
fn ptm_predict(
    planes: &[&[f32]],
    dirs: &[glam::DVec3],
    light: glam::DVec3,
    scale: f64,
) -> Result<[(Vec<f64>, f64, f64); 2], RelightEvalError> {
    let fitter = PtmFitter::new(dirs)?;
    let l = light.normalize_or_zero();
    let b = basis(l.x, l.y);
    let eval = |coef: &[f64], f: &(dyn Fn(f64) -> f64 + Sync)| -> Vec<f64> {
        coef.par_chunks_exact(TERMS)
            .map(|a| f((0..TERMS).map(|i| a[i] * b[i]).sum()))
            .collect()
    };
    let t = Instant::now();
    let c_srgb = fitter.fit_planes(planes, |v| display(v, scale));
    let fit_srgb = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let p_srgb = eval(&c_srgb, &|x: f64| x.clamp(0.0, 1.0));
    let ev_srgb = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let c_lin = fitter.fit_planes(planes, |v| f64::from(v) * scale);
    let fit_lin = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let p_lin = eval(&c_lin, &|x: f64| {
        f64::from(encode_srgb(x.clamp(0.0, 1.0) as f32))
    });
    let ev_lin = t.elapsed().as_secs_f64();
    Ok([(p_srgb, fit_srgb, ev_srgb), (p_lin, fit_lin, ev_lin)])
}

/// A fitted model's prediction: (method, values, fit seconds, evaluation seconds).
type Prediction = (&'static str, Vec<f64>, f64, f64);

/// HSH predictions at `light` of orders 2 and 3 fitted to display values
/// (order 3 only when there are at least 9 lights): (method, prediction,
/// fit seconds, evaluation seconds).
fn hsh_predict(
    planes: &[&[f32]],
    dirs: &[glam::DVec3],
    light: glam::DVec3,
    scale: f64,
) -> Result<Vec<Prediction>, RelightEvalError> {
    let mut out = Vec::new();
    for (order, name) in [(2, "hsh2-srgb"), (3, "hsh3-srgb")] {
        if dirs.len() < crate::hsh::terms(order) {
            continue;
        }
        let t = Instant::now();
        let fitter = HshFitter::new(order, dirs)?;
        let c = fitter.fit_planes(planes, |v| display(v, scale));
        let fit_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let p: Vec<f64> = fitter
            .eval(&c, light)
            .into_iter()
            .map(|x| x.clamp(0.0, 1.0))
            .collect();
        out.push((name, p, fit_s, t.elapsed().as_secs_f64()));
    }
    Ok(out)
}

fn read_mask(path: &Path, roi: [u32; 4]) -> Result<Vec<bool>, RelightEvalError> {
    let img = image::open(path)
        .map_err(|e| input(path, format!("cannot read mask: {e}")))?
        .to_luma8();
    let [x0, y0, w, h] = roi;
    if img.width() < x0 + w || img.height() < y0 + h {
        return Err(input(
            path,
            format!(
                "mask is {}x{}, smaller than the region of interest {roi:?}",
                img.width(),
                img.height()
            ),
        ));
    }
    let mut m = Vec::with_capacity((w * h) as usize);
    for y in 0..h {
        for x in 0..w {
            m.push(img.get_pixel(x0 + x, y0 + y).0[0] >= 128);
        }
    }
    if !m.iter().any(|&b| b) {
        return Err(input(path, "mask selects no pixel"));
    }
    Ok(m)
}

/// Leave-one-out over the frames of a capture folder (see the module docs).
pub fn leave_one_out(
    capture: &Path,
    mask: Option<&Path>,
    renderer: &mut Renderer,
    work: &Path,
) -> Result<Vec<Row>, RelightEvalError> {
    let rig = FolderRig::open(capture, None)?;
    let source = CachedSource::new(&rig)?;
    let n = source.frames().len();
    if n < TERMS + 1 {
        return Err(input(
            capture,
            format!(
                "{n} images: leave-one-out needs at least {} (the PTM needs 6)",
                TERMS + 1
            ),
        ));
    }
    let plan = BuildPlan::new(&source)?;
    let geom = source.geometry().clone();
    let ch = (geom.channels as usize).min(3);
    let [_, _, w, h] = geom.roi_px;
    let plane_len = w as usize * h as usize * geom.channels as usize;
    // Truth planes, in plane order, as the build makes them.
    let opts = BuildOptions::default();
    let truth: Vec<Vec<f32>> = (0..plan.len())
        .into_par_iter()
        .map(|p| {
            let mut buf = vec![0.0f32; plane_len];
            plan.render_plane(&source, p, opts.resample, &mut buf)
                .map(|_| buf)
        })
        .collect::<Result<_, _>>()?;
    let mask_path = mask
        .map(Path::to_path_buf)
        .or_else(|| Some(capture.join("mask.png")).filter(|p| p.exists()));
    let mask = match &mask_path {
        Some(p) => Some(read_mask(p, geom.roi_px)?),
        None => None,
    };
    let name = capture.file_name().map_or_else(
        || capture.display().to_string(),
        |s| s.to_string_lossy().to_string(),
    );
    let situations = plan.table.situations().to_vec();
    let mut rows = Vec::new();
    for f in 0..n {
        let Some(plane) = plan.frame_of_plane.iter().position(|&x| x == f) else {
            continue;
        };
        let s = situations[plane];
        let label = source.frames()[f].label.clone();
        let to_display = |p: &[f32]| -> Vec<f64> {
            p.chunks_exact(geom.channels as usize)
                .flat_map(|px| {
                    px[..ch]
                        .iter()
                        .map(|&v| display(v, 1.0))
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        let want = to_display(&truth[plane]);
        let others: Vec<Situation> = situations
            .iter()
            .enumerate()
            .filter(|(k, _)| *k != plane)
            .map(|(_, s)| *s)
            .collect();
        let rest = SituationTable::new(others.clone());
        let inside = match rest.triangulation() {
            Some(t) => crate::lighting::scattered::project(s.dir).is_some_and(|p| t.contains(p)),
            None => true,
        };
        let row = |method: &str, pred: &[f64], fit_s: f64, relight_s: f64| Row {
            dataset: name.clone(),
            image: label.clone(),
            theta_deg: s.theta_deg,
            phi_deg: s.phi_deg,
            inside_hull: inside,
            method: method.into(),
            psnr_db: psnr(pred, &want, ch, mask.as_deref()),
            fit_s,
            relight_s,
        };
        // ABTF: the build pipeline on the other frames, then the renderer.
        let out = work.join(format!("loo-{f}.abtf"));
        let t = Instant::now();
        let without = Without::new(&source, f);
        build_abtf(&without, &opts, &out)?;
        let build_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut tex = RelightTexture::open(&out)?;
        let pred = relight(renderer, &mut tex, &s, ch, 1.0)?;
        let relight_s = t.elapsed().as_secs_f64();
        renderer.evict(&tex);
        drop(tex);
        let _ = std::fs::remove_file(&out);
        rows.push(row("abtf", &pred, build_s, relight_s));
        // PTM on the same remaining frames.
        let planes: Vec<&[f32]> = (0..plan.len())
            .filter(|&k| k != plane)
            .map(|k| truth[k].as_slice())
            .collect();
        let dirs: Vec<glam::DVec3> = others.iter().map(|s| s.dir).collect();
        let [(ps, fs, es), (pl, fl, el)] = ptm_predict(&planes, &dirs, s.dir, 1.0)?;
        rows.push(row(
            "ptm-srgb",
            &pick(&ps, geom.channels as usize, ch),
            fs,
            es,
        ));
        rows.push(row(
            "ptm-linear",
            &pick(&pl, geom.channels as usize, ch),
            fl,
            el,
        ));
        for (method, p, fs, es) in hsh_predict(&planes, &dirs, s.dir, 1.0)? {
            rows.push(row(method, &pick(&p, geom.channels as usize, ch), fs, es));
        }
    }
    Ok(rows)
}

/// The first `ch` of every `stride` values.
fn pick(v: &[f64], stride: usize, ch: usize) -> Vec<f64> {
    if stride == ch {
        return v.to_vec();
    }
    v.chunks_exact(stride)
        .flat_map(|px| px[..ch].to_vec())
        .collect()
}

/// The virtual-rig grid benchmark (see the module docs).
pub fn virtual_grid(
    profile: &Profile,
    seed: u64,
    renderer: &mut Renderer,
    work: &Path,
) -> Result<Vec<Row>, RelightEvalError> {
    let part = "relight-eval";
    let rig = SimRig::new(profile, part, seed, Vec::new())?;
    let out = work.join("grid.abtf");
    let bo = BuildOptions {
        sample_type: profile.acquisition.sample_type,
        resample: profile.acquisition.resample,
        profile_name: profile.name.clone(),
        ..BuildOptions::default()
    };
    let t = Instant::now();
    build_abtf(&rig, &bo, &out)?;
    let build_s = t.elapsed().as_secs_f64();
    let mut tex = RelightTexture::open(&out)?;
    if tex.grid().is_none() {
        return Err(input(&out, "the profile's scan is not a θ × φ grid"));
    }
    // In-between directions: θ between rings, rotary between steps.
    let th = &profile.rig.led_theta_deg;
    let rot = &profile.rig.rotary_deg;
    if th.len() < 2 || rot.len() < 2 {
        return Err(input(
            Path::new(&profile.name),
            "rig.led_theta_deg and rig.rotary_deg need at least 2 values each",
        ));
    }
    let mid_th: Vec<f64> = th.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
    let mut mid_rot: Vec<f64> = rot.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
    mid_rot.push(0.5 * (rot[rot.len() - 1] + rot[0] + 360.0) % 360.0);
    mid_rot.sort_by(f64::total_cmp);
    let mut mid = profile.clone();
    mid.rig.led_theta_deg = mid_th.clone();
    mid.rig.rotary_deg = mid_rot.clone();
    let truth_rig = SimRig::new(&mid, part, seed, Vec::new())?.with_placement(rig.placement());

    let reader =
        crate::abtf::AbtfReader::open(&out).map_err(|source| crate::render::RenderError::Abtf {
            path: out.clone(),
            source,
        })?;
    let ch_all = reader.header().channels as usize;
    let ch = ch_all.min(3);
    let planes: Vec<Vec<f32>> = (0..reader.plane_count())
        .map(|k| reader.plane_f32(k))
        .collect::<Result<_, _>>()
        .map_err(|source| crate::render::RenderError::Abtf {
            path: out.clone(),
            source,
        })?;
    let dirs: Vec<glam::DVec3> = reader
        .header()
        .situations
        .situations()
        .iter()
        .map(|s| s.dir)
        .collect();
    let refs: Vec<&[f32]> = planes.iter().map(|p| p.as_slice()).collect();
    let scale = profile.acquisition.exposure_s;
    let n_rows = mid_th.len() * mid_rot.len();
    let fitter = PtmFitter::new(&dirs)?;
    let t = Instant::now();
    let c_srgb = fitter.fit_planes(&refs, |v| display(v, scale));
    let fit_srgb = t.elapsed().as_secs_f64() / n_rows as f64;
    let t = Instant::now();
    let c_lin = fitter.fit_planes(&refs, |v| f64::from(v) * scale);
    let fit_lin = t.elapsed().as_secs_f64() / n_rows as f64;
    // HSH of orders 2 and 3, fitted once to the scanned planes.
    let mut hsh = Vec::new();
    for (order, method) in [(2, "hsh2-srgb"), (3, "hsh3-srgb")] {
        let t = Instant::now();
        let fitter = HshFitter::new(order, &dirs)?;
        let c = fitter.fit_planes(&refs, |v| display(v, scale));
        hsh.push((method, fitter, c, t.elapsed().as_secs_f64() / n_rows as f64));
    }
    let name = format!("virtual {} (grid)", profile.name);
    let mut rows = Vec::new();
    for (il, &theta) in mid_th.iter().enumerate() {
        for (ir, &r) in mid_rot.iter().enumerate() {
            let s = Situation::from_angles(theta, rig_phi_deg(profile.rig.arc_azimuth_deg, r));
            let ideal = truth_rig.render_ideal_plane((il, ir));
            let want: Vec<f64> = ideal
                .data
                .chunks_exact(ideal.channels as usize)
                .flat_map(|px| {
                    px[..ch]
                        .iter()
                        .map(|&v| display(v, scale))
                        .collect::<Vec<_>>()
                })
                .collect();
            let image = format!("θ={theta:.2} R={r:.2}");
            let row = |method: &str, pred: &[f64], fit_s: f64, relight_s: f64| Row {
                dataset: name.clone(),
                image: image.clone(),
                theta_deg: s.theta_deg,
                phi_deg: s.phi_deg,
                inside_hull: true,
                method: method.into(),
                psnr_db: psnr(pred, &want, ch, None),
                fit_s,
                relight_s,
            };
            let t = Instant::now();
            let pred = relight(renderer, &mut tex, &s, ch, scale)?;
            let relight_s = t.elapsed().as_secs_f64();
            rows.push(row("abtf", &pred, build_s / n_rows as f64, relight_s));
            let l = s.dir;
            let b = basis(l.x, l.y);
            let t = Instant::now();
            let ps: Vec<f64> = c_srgb
                .par_chunks_exact(TERMS)
                .map(|a| (0..TERMS).map(|i| a[i] * b[i]).sum::<f64>().clamp(0.0, 1.0))
                .collect();
            let es = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let pl: Vec<f64> = c_lin
                .par_chunks_exact(TERMS)
                .map(|a| {
                    let x: f64 = (0..TERMS).map(|i| a[i] * b[i]).sum();
                    f64::from(encode_srgb(x.clamp(0.0, 1.0) as f32))
                })
                .collect();
            let el = t.elapsed().as_secs_f64();
            rows.push(row("ptm-srgb", &pick(&ps, ch_all, ch), fit_srgb, es));
            rows.push(row("ptm-linear", &pick(&pl, ch_all, ch), fit_lin, el));
            for (method, fitter, c, fit_s) in &hsh {
                let t = Instant::now();
                let p: Vec<f64> = fitter
                    .eval(c, l)
                    .into_iter()
                    .map(|x| x.clamp(0.0, 1.0))
                    .collect();
                let es = t.elapsed().as_secs_f64();
                rows.push(row(method, &pick(&p, ch_all, ch), *fit_s, es));
            }
        }
    }
    Ok(rows)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.retain(|x| !x.is_nan());
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

/// Per (dataset, method) summaries, in first-seen order.
pub fn summarize(rows: &[Row]) -> Vec<Summary> {
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in rows {
        let k = (r.dataset.clone(), r.method.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys.into_iter()
        .map(|(dataset, method)| {
            let sel: Vec<&Row> = rows
                .iter()
                .filter(|r| r.dataset == dataset && r.method == method)
                .collect();
            let finite: Vec<f64> = sel
                .iter()
                .map(|r| r.psnr_db)
                .filter(|p| p.is_finite())
                .collect();
            Summary {
                images: sel.len(),
                mean_psnr_db: finite.iter().sum::<f64>() / finite.len().max(1) as f64,
                median_psnr_db: median(sel.iter().map(|r| r.psnr_db).collect()),
                median_s: median(sel.iter().map(|r| r.fit_s + r.relight_s).collect()),
                median_relight_s: median(sel.iter().map(|r| r.relight_s).collect()),
                dataset,
                method,
            }
        })
        .collect()
}

/// The summary as a Markdown table.
pub fn table(summary: &[Summary]) -> String {
    let mut s = String::from(
        "| data | method | images | mean PSNR (dB) | median PSNR (dB) | median time / image (s) | of which relight (ms) |\n|---|---|---|---|---|---|---|\n",
    );
    for r in summary {
        s.push_str(&format!(
            "| {} | {} | {} | {:.2} | {:.2} | {:.3} | {:.1} |\n",
            r.dataset,
            r.method,
            r.images,
            r.mean_psnr_db,
            r.median_psnr_db,
            r.median_s,
            r.median_relight_s * 1e3
        ));
    }
    s
}

fn write_csv(path: &Path, rows: &[Row], summary: &[Summary]) -> Result<(), RelightEvalError> {
    let io = |source| RelightEvalError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::create(path).map_err(io)?;
    writeln!(
        f,
        "dataset,image,theta_deg,phi_deg,inside_hull,method,psnr_db,fit_s,relight_s"
    )
    .map_err(io)?;
    for r in rows {
        writeln!(
            f,
            "\"{}\",\"{}\",{:.4},{:.4},{},{},{:.4},{:.6},{:.6}",
            r.dataset.replace('"', "\"\""),
            r.image.replace('"', "\"\""),
            r.theta_deg,
            r.phi_deg,
            r.inside_hull,
            r.method,
            r.psnr_db,
            r.fit_s,
            r.relight_s
        )
        .map_err(io)?;
    }
    let spath = path.with_file_name("summary.csv");
    let sio = |source| RelightEvalError::Io {
        path: spath.clone(),
        source,
    };
    let mut f = std::fs::File::create(&spath).map_err(sio)?;
    writeln!(
        f,
        "dataset,method,images,mean_psnr_db,median_psnr_db,median_s,median_relight_s"
    )
    .map_err(sio)?;
    for s in summary {
        writeln!(
            f,
            "\"{}\",{},{},{:.4},{:.4},{:.6},{:.6}",
            s.dataset,
            s.method,
            s.images,
            s.mean_psnr_db,
            s.median_psnr_db,
            s.median_s,
            s.median_relight_s
        )
        .map_err(sio)?;
    }
    Ok(())
}

/// Runs the benchmark, writes `OUT/relight-eval.csv` and `OUT/summary.csv`
/// and prints the summary table.
pub fn run(args: &RelightEvalArgs) -> Result<Report, RelightEvalError> {
    let backend: Backend = args
        .backend
        .parse()
        .map_err(|m: String| input(Path::new("--backend"), m))?;
    let mut renderer = Renderer::new(backend)?;
    std::fs::create_dir_all(&args.out).map_err(|source| RelightEvalError::Io {
        path: args.out.clone(),
        source,
    })?;
    let work = tempfile_dir(&args.out)?;
    let mut rows = Vec::new();
    if !args.no_capture {
        if !args.capture.is_dir() {
            return Err(input(&args.capture, "capture folder not found"));
        }
        rows.extend(leave_one_out(
            &args.capture,
            args.mask.as_deref(),
            &mut renderer,
            &work,
        )?);
    }
    if !args.no_virtual {
        let profile = Profile::resolve(&args.profile)?;
        rows.extend(virtual_grid(&profile, args.seed, &mut renderer, &work)?);
    }
    let _ = std::fs::remove_dir_all(&work);
    let summary = summarize(&rows);
    write_csv(&args.out.join("relight-eval.csv"), &rows, &summary)?;
    println!(
        "relighting at held-out lights, renderer: {}",
        renderer.description()
    );
    print!("{}", table(&summary));
    println!("wrote {}", args.out.join("relight-eval.csv").display());
    Ok(Report {
        rows,
        summary,
        renderer: renderer.description(),
    })
}

/// A fresh scratch folder under `out` for the leave-one-out ABTFs.
fn tempfile_dir(out: &Path) -> Result<PathBuf, RelightEvalError> {
    let dir = out.join(format!(".work-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|source| RelightEvalError::Io {
        path: dir.clone(),
        source,
    })?;
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small dome capture folder of a Lambertian plate with a bump: 10
    /// lights, 24 × 16 RGB 16-bit linear PNGs, a mask of the left 3/4.
    fn lambert_folder(dir: &Path) {
        let lights: Vec<[f64; 3]> = (0..10)
            .map(|k| {
                let theta = (10.0 + 6.0 * (k % 4) as f64).to_radians();
                let phi = (36.0 * k as f64).to_radians();
                [
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                ]
            })
            .collect();
        let (w, h) = (24u32, 16u32);
        let mut csv = String::from("file,light_x,light_y,light_z\n");
        for (k, l) in lights.iter().enumerate() {
            let mut img = image::ImageBuffer::<image::Rgb<u16>, Vec<u16>>::new(w, h);
            for (x, y, p) in img.enumerate_pixels_mut() {
                let nx = 0.3 * ((x as f64) / 5.0).sin();
                let ny = 0.2 * ((y as f64) / 4.0).cos();
                let n = glam::DVec3::new(nx, ny, 1.0).normalize();
                let d = n.dot(glam::DVec3::from_array(*l)).max(0.0);
                for c in 0..3 {
                    let albedo = 0.4 + 0.1 * c as f64;
                    p.0[c] = (albedo * d * 65535.0).round() as u16;
                }
            }
            let name = format!("img_{k}.png");
            img.save(dir.join(&name)).expect("write png");
            csv.push_str(&format!("{name},{},{},{}\n", l[0], l[1], l[2]));
        }
        std::fs::write(dir.join("capture.csv"), csv).expect("csv");
        let mut mask = image::GrayImage::new(w, h);
        for (x, _, p) in mask.enumerate_pixels_mut() {
            p.0[0] = if x < 18 { 255 } else { 0 };
        }
        mask.save(dir.join("mask.png")).expect("mask");
    }

    #[test]
    fn psnr_known_values() {
        let t = [0.5, 0.5, 0.5, 0.5];
        assert_eq!(psnr(&t, &t, 2, None), f64::INFINITY);
        let p = [0.6, 0.4, 0.5, 0.5];
        // MSE = (0.01 + 0.01) / 4 = 0.005 → 23.01 dB.
        assert!((psnr(&p, &t, 2, None) - 23.0103).abs() < 1e-3);
        // Only the second pixel: perfect.
        assert_eq!(psnr(&p, &t, 2, Some(&[false, true])), f64::INFINITY);
        assert!(psnr(&p, &t, 2, Some(&[false, false])).is_nan());
    }

    #[test]
    fn leave_one_out_on_a_small_dome() {
        let dir = tempfile::tempdir().expect("temp");
        let cap = dir.path().join("cap");
        std::fs::create_dir_all(&cap).expect("mkdir");
        lambert_folder(&cap);
        let work = dir.path().join("work");
        std::fs::create_dir_all(&work).expect("mkdir");
        let mut r = Renderer::cpu();
        let rows = leave_one_out(&cap, None, &mut r, &work).expect("leave one out");
        assert_eq!(rows.len(), 50, "10 images × 5 methods");
        for row in &rows {
            assert!(row.psnr_db.is_finite() && row.psnr_db > 20.0, "{row:?}");
            assert!(row.fit_s >= 0.0 && row.relight_s >= 0.0);
        }
        // A Lambertian plate is nearly a biquadratic in (lu, lv): the PTM
        // fitted to linear values beats interpolation between 9 lights
        // where the light is inside their hull.
        let s = summarize(&rows);
        let get = |m: &str| s.iter().find(|x| x.method == m).expect("method");
        assert!(
            get("ptm-linear").mean_psnr_db > get("abtf").mean_psnr_db,
            "{s:?}"
        );
        assert!(rows.iter().any(|r| r.inside_hull) && rows.iter().any(|r| !r.inside_hull));
        let t = table(&s);
        assert!(t.contains("| cap | abtf | 10 |"), "{t}");
        // The leave-one-out ABTFs were removed.
        assert_eq!(std::fs::read_dir(&work).expect("work").count(), 0);
        // Too few images is an error naming the folder.
        let e = leave_one_out(&work, None, &mut r, &work)
            .unwrap_err()
            .to_string();
        assert!(e.contains("work"), "{e}");
    }

    #[test]
    fn virtual_grid_in_between_directions() {
        let mut profile = Profile::builtin("quick").expect("quick");
        // Fewer situations and pixels keep the test quick.
        profile.rig.led_theta_deg = vec![10.0, 30.0, 50.0, 70.0];
        profile.rig.rotary_deg = vec![0.0, 60.0, 150.0, 250.0];
        let dir = tempfile::tempdir().expect("temp");
        let mut r = Renderer::cpu();
        let rows = virtual_grid(&profile, 3, &mut r, dir.path()).expect("virtual grid");
        assert_eq!(
            rows.len(),
            3 * 4 * 5,
            "3 θ × 4 rotary in-between × 5 methods"
        );
        for row in &rows {
            assert!(row.psnr_db.is_finite(), "{row:?}");
        }
        let s = summarize(&rows);
        eprintln!("{}", table(&s));
        let abtf = s.iter().find(|x| x.method == "abtf").expect("abtf");
        assert!(abtf.images == 12 && abtf.mean_psnr_db > 20.0, "{s:?}");
    }
}
