//! Polynomial Texture Maps (PTM_1.2, Malzbender, Gelb & Wolters, HP Labs
//! 2001): the per-pixel biquadratic fit, and the `.ptm` file that RTIViewer
//! and relight open (`abtf-inspect export-ptm`).
//!
//! Why here: RTI tools are how most people look at multi-light captures, and
//! the PTM is the simplest model they all read. The fit is also the classic
//! baseline for relighting from scattered lights (`relight_eval`).
//!
//! Model, per pixel and channel: L(lu, lv) = a0·lu² + a1·lv² + a2·lu·lv +
//! a3·lu + a4·lv + a5, (lu, lv) the projection of the unit light vector onto
//! the texture plane: the tangent-frame x (image right) and y (image up) of
//! the ABTF's situation directions. All pixels share the light directions,
//! so the least-squares fit is one 6 × n pseudo-inverse `(AᵀA)⁻¹Aᵀ` applied
//! to every pixel's n samples ([`PtmFitter`]).
//!
//! File (REFERENCES.md): ASCII lines `PTM_1.2`, the format, width, height,
//! six scales, six biases, then bytes, coefficient a_i = (byte − bias_i) ·
//! scale_i, rows bottom to top. RGB: three blocks (R, G, B), each 6 bytes
//! per texel. LRGB: a block of 6 luminance bytes per texel, then R, G, B
//! bytes per texel; a viewer shows L(lu, lv) · byte per channel.
//!
//! Values: viewers show the polynomial as 8-bit display values, so the
//! export fits display values, `255 · sRGB(exposure · radiance)` by default
//! (`--transfer linear` skips the sRGB curve), with the exposure chosen so
//! that no more than 0.1 % of the samples clip (1 when they already fit in
//! [0, 1], as for photographs). LRGB: luminance Y = mean of the channels'
//! display values is fitted, the colour is the least-squares ratio
//! ΣC·Y / ΣY² per channel, normalized so its largest channel is byte 255 (the
//! luminance polynomial carries the scale).
//!
//! Scales and biases: per coefficient over all texels (and channels),
//! `scale = range / 254` so that every coefficient rounds to a byte without
//! clamping (error ≤ scale / 2); the bias is the byte of a_i = 0 (0 when all
//! are ≥ 0, 255 when all are ≤ 0).

use crate::abtf::{AbtfError, AbtfReader};
use glam::DVec3;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Number of PTM coefficients per channel.
pub const TERMS: usize = 6;

/// The six basis functions at (lu, lv): lu², lv², lu·lv, lu, lv, 1.
pub fn basis(lu: f64, lv: f64) -> [f64; TERMS] {
    [lu * lu, lv * lv, lu * lv, lu, lv, 1.0]
}

/// Evaluates the biquadratic `a` at (lu, lv).
pub fn eval(a: &[f64; TERMS], lu: f64, lv: f64) -> f64 {
    basis(lu, lv).iter().zip(a).map(|(b, a)| b * a).sum()
}

/// Errors of fitting, writing and reading PTMs.
#[derive(Debug, thiserror::Error)]
pub enum PtmError {
    /// The reader's errors name the file already.
    #[error(transparent)]
    Abtf(AbtfError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error(
        "{n} light directions do not determine a biquadratic (need at least 6, not all on one conic through the projections)"
    )]
    Degenerate { n: usize },
    #[error("{what}: {message}")]
    Format { what: String, message: String },
}

/// The least-squares fit for one set of light directions: coefficients =
/// `pinv · samples` (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PtmFitter {
    n: usize,
    /// Row-major 6 × n.
    pinv: Vec<f64>,
}

impl PtmFitter {
    /// The fitter for light directions `lights` (any length, tangent frame;
    /// (lu, lv) = normalized x, y). Errors when fewer than 6 are given, a
    /// direction is zero or not finite, or the normal matrix is singular.
    pub fn new(lights: &[DVec3]) -> Result<Self, PtmError> {
        let n = lights.len();
        if n < TERMS {
            return Err(PtmError::Degenerate { n });
        }
        let mut rows = Vec::with_capacity(n);
        for d in lights {
            let len = d.length();
            if !len.is_finite() || len <= 0.0 {
                return Err(PtmError::Degenerate { n });
            }
            rows.push(basis(d.x / len, d.y / len));
        }
        // M = AᵀA, then M⁻¹ by Gauss-Jordan with partial pivoting.
        let mut m = [[0.0f64; TERMS]; TERMS];
        for r in &rows {
            for i in 0..TERMS {
                for j in 0..TERMS {
                    m[i][j] += r[i] * r[j];
                }
            }
        }
        let inv = invert6(m).ok_or(PtmError::Degenerate { n })?;
        let mut pinv = vec![0.0; TERMS * n];
        for i in 0..TERMS {
            for (k, r) in rows.iter().enumerate() {
                pinv[i * n + k] = (0..TERMS).map(|j| inv[i][j] * r[j]).sum();
            }
        }
        Ok(Self { n, pinv })
    }

    /// Number of lights.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The weight of light `k`'s sample in coefficient `i`.
    pub fn weight(&self, i: usize, k: usize) -> f64 {
        self.pinv.get(i * self.n + k).copied().unwrap_or(0.0)
    }

    /// Coefficients of one pixel's samples (one per light, in order).
    pub fn fit(&self, samples: &[f64]) -> [f64; TERMS] {
        let mut a = [0.0; TERMS];
        for (i, ai) in a.iter_mut().enumerate() {
            *ai = samples
                .iter()
                .take(self.n)
                .enumerate()
                .map(|(k, s)| self.pinv[i * self.n + k] * s)
                .sum();
        }
        a
    }

    /// Fits every sample of `planes` (one per light, equal lengths, any
    /// interleaving): `out[s * 6 + i]` is coefficient i of sample s, each
    /// sample first mapped through `f`.
    pub fn fit_planes(&self, planes: &[&[f32]], f: impl Fn(f32) -> f64 + Sync) -> Vec<f64> {
        let len = planes.first().map_or(0, |p| p.len());
        let mut out = vec![0.0; len * TERMS];
        out.par_chunks_mut(TERMS * 4096)
            .enumerate()
            .for_each(|(chunk, o)| {
                let s0 = chunk * 4096;
                for (k, p) in planes.iter().enumerate().take(self.n) {
                    let w: [f64; TERMS] = std::array::from_fn(|i| self.pinv[i * self.n + k]);
                    for (j, a) in o.chunks_exact_mut(TERMS).enumerate() {
                        let v = f(p.get(s0 + j).copied().unwrap_or(0.0));
                        for i in 0..TERMS {
                            a[i] += w[i] * v;
                        }
                    }
                }
            });
        out
    }
}

/// Inverse of a symmetric positive semi-definite 6 × 6 matrix; `None` when
/// a pivot is below 1e-12 of the largest diagonal entry (singular). The
/// Gauss-Jordan elimination is [`crate::hsh::invert`]'s.
fn invert6(m: [[f64; TERMS]; TERMS]) -> Option<[[f64; TERMS]; TERMS]> {
    let flat: Vec<f64> = m.iter().flatten().copied().collect();
    let inv = crate::hsh::invert(flat, TERMS)?;
    Some(std::array::from_fn(|i| {
        std::array::from_fn(|j| inv[i * TERMS + j])
    }))
}

/// Which PTM layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum PtmFormat {
    /// PTM_FORMAT_RGB: a biquadratic per channel.
    Rgb,
    /// PTM_FORMAT_LRGB: one luminance biquadratic and a colour per texel.
    #[default]
    Lrgb,
}

impl PtmFormat {
    pub fn header_name(self) -> &'static str {
        match self {
            PtmFormat::Rgb => "PTM_FORMAT_RGB",
            PtmFormat::Lrgb => "PTM_FORMAT_LRGB",
        }
    }
}

/// The value curve the export fits (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Transfer {
    /// Display values: the sRGB curve of the exposed radiance.
    #[default]
    Srgb,
    /// The exposed radiance itself.
    Linear,
}

/// A parsed (or to be written) `.ptm` file.
#[derive(Debug, Clone, PartialEq)]
pub struct PtmFile {
    pub format: PtmFormat,
    pub width: u32,
    pub height: u32,
    pub scale: [f32; TERMS],
    pub bias: [u8; TERMS],
    /// Coefficient bytes in file order: RGB, 3 blocks of `width · height · 6`
    /// (rows bottom to top); LRGB, one block.
    pub coeffs: Vec<u8>,
    /// LRGB colour bytes, `width · height · 3` (rows bottom to top); empty for RGB.
    pub rgb: Vec<u8>,
}

fn fmt_err(what: &str, message: impl Into<String>) -> PtmError {
    PtmError::Format {
        what: what.into(),
        message: message.into(),
    }
}

impl PtmFile {
    fn texels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Coefficient i of texel (x, row), row counted from the bottom, block b
    /// (the channel for RGB, 0 for LRGB).
    pub fn coefficient(&self, block: usize, x: u32, row: u32, i: usize) -> f64 {
        let t = row as usize * self.width as usize + x as usize;
        let byte = self.coeffs[(block * self.texels() + t) * TERMS + i];
        (f64::from(byte) - f64::from(self.bias[i])) * f64::from(self.scale[i])
    }

    /// The value a viewer shows at ABTF pixel (x, y) (y down, as in the
    /// ABTF) under the light (lu, lv): per channel, the polynomial (RGB) or
    /// the luminance polynomial times the colour byte (LRGB).
    pub fn eval(&self, x: u32, y: u32, lu: f64, lv: f64) -> [f64; 3] {
        let row = self.height - 1 - y.min(self.height - 1);
        let b = basis(lu, lv);
        let poly = |block: usize| -> f64 {
            (0..TERMS)
                .map(|i| self.coefficient(block, x, row, i) * b[i])
                .sum()
        };
        match self.format {
            PtmFormat::Rgb => [poly(0), poly(1), poly(2)],
            PtmFormat::Lrgb => {
                let l = poly(0);
                let t = row as usize * self.width as usize + x as usize;
                std::array::from_fn(|c| l * f64::from(self.rgb[t * 3 + c]))
            }
        }
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.coeffs.len() + self.rgb.len() + 256);
        let scales: Vec<String> = self.scale.iter().map(|s| format!("{s:e}")).collect();
        let biases: Vec<String> = self.bias.iter().map(|b| b.to_string()).collect();
        out.extend_from_slice(
            format!(
                "PTM_1.2\n{}\n{}\n{}\n{}\n{}\n",
                self.format.header_name(),
                self.width,
                self.height,
                scales.join(" "),
                biases.join(" ")
            )
            .as_bytes(),
        );
        out.extend_from_slice(&self.coeffs);
        out.extend_from_slice(&self.rgb);
        out
    }

    /// Writes the file (via a temporary beside it, renamed into place).
    pub fn write(&self, path: &Path) -> Result<(), PtmError> {
        crate::fsutil::write_atomic(path, &self.to_bytes()).map_err(|source| PtmError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads and parses a `.ptm` file.
    pub fn read(path: &Path) -> Result<Self, PtmError> {
        let bytes = std::fs::read(path).map_err(|source| PtmError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&bytes).map_err(|e| match e {
            PtmError::Format { what, message } => PtmError::Input {
                path: path.to_path_buf(),
                message: format!("{what}: {message}"),
            },
            e => e,
        })
    }

    /// Parses PTM_1.2 RGB or LRGB strictly by the published layout: the
    /// version line, the format line, then whitespace-separated width,
    /// height, six scales and six biases (0-255); the binary data starts
    /// after the line end that follows the last bias and must have exactly
    /// the size the format gives.
    pub fn parse(bytes: &[u8]) -> Result<Self, PtmError> {
        let mut pos = 0usize;
        let mut line = |what: &str| -> Result<String, PtmError> {
            let rest = &bytes[pos.min(bytes.len())..];
            let end = rest
                .iter()
                .position(|&b| b == b'\n')
                .ok_or_else(|| fmt_err(what, "missing (file ends in the header)"))?;
            pos += end + 1;
            let s = std::str::from_utf8(&rest[..end])
                .map_err(|_| fmt_err(what, "not ASCII"))?
                .trim_end_matches('\r')
                .trim()
                .to_string();
            Ok(s)
        };
        let version = line("version line")?;
        if version != "PTM_1.2" {
            return Err(fmt_err(
                "version line",
                format!("{version:?}, expected PTM_1.2"),
            ));
        }
        let fmt = line("format line")?;
        let format = match fmt.as_str() {
            "PTM_FORMAT_RGB" => PtmFormat::Rgb,
            "PTM_FORMAT_LRGB" => PtmFormat::Lrgb,
            other => {
                return Err(fmt_err(
                    "format line",
                    format!("{other:?} (only PTM_FORMAT_RGB and PTM_FORMAT_LRGB are read)"),
                ));
            }
        };
        // 14 tokens: width, height, 6 scales, 6 biases; lines may hold several.
        let mut tokens: Vec<String> = Vec::new();
        while tokens.len() < 14 {
            let l = line("header values")?;
            tokens.extend(l.split_whitespace().map(str::to_string));
        }
        if tokens.len() != 14 {
            return Err(fmt_err(
                "header values",
                format!(
                    "{} values before the data, expected 14 (width, height, 6 scales, 6 biases)",
                    tokens.len()
                ),
            ));
        }
        let dim = |k: usize, what: &str| -> Result<u32, PtmError> {
            let v: u32 = tokens[k]
                .parse()
                .map_err(|_| fmt_err(what, format!("{:?} is not a positive integer", tokens[k])))?;
            if v == 0 || v > 1 << 16 {
                return Err(fmt_err(what, format!("{v} outside 1..=65536")));
            }
            Ok(v)
        };
        let width = dim(0, "width")?;
        let height = dim(1, "height")?;
        let mut scale = [0.0f32; TERMS];
        for (i, s) in scale.iter_mut().enumerate() {
            let t = &tokens[2 + i];
            *s = t
                .parse::<f32>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| fmt_err(&format!("scale {i}"), format!("{t:?} is not a number")))?;
        }
        let mut bias = [0u8; TERMS];
        for (i, b) in bias.iter_mut().enumerate() {
            let t = &tokens[8 + i];
            *b = t
                .parse::<u8>()
                .map_err(|_| fmt_err(&format!("bias {i}"), format!("{t:?} is not in 0..=255")))?;
        }
        let texels = width as usize * height as usize;
        let (nc, nrgb) = match format {
            PtmFormat::Rgb => (3 * texels * TERMS, 0),
            PtmFormat::Lrgb => (texels * TERMS, 3 * texels),
        };
        let data = &bytes[pos.min(bytes.len())..];
        if data.len() != nc + nrgb {
            return Err(fmt_err(
                "data",
                format!(
                    "{} bytes after the header, {} expected for {} {width}x{height}",
                    data.len(),
                    nc + nrgb,
                    format.header_name()
                ),
            ));
        }
        Ok(PtmFile {
            format,
            width,
            height,
            scale,
            bias,
            coeffs: data[..nc].to_vec(),
            rgb: data[nc..].to_vec(),
        })
    }
}

/// Scale and bias for coefficients in [lo, hi] (see the module docs).
fn scale_bias(lo: f64, hi: f64) -> (f32, u8) {
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let range = hi - lo;
    if !(range.is_finite() && range > 0.0) {
        return (1.0 / 255.0, 0);
    }
    let scale = (range / 254.0) as f32;
    let bias = (-lo / f64::from(scale)).round().clamp(0.0, 255.0) as u8;
    (scale, bias)
}

fn quantize(a: f64, scale: f32, bias: u8) -> u8 {
    (a / f64::from(scale) + f64::from(bias))
        .round()
        .clamp(0.0, 255.0) as u8
}

/// How to export.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ExportOptions {
    pub format: PtmFormat,
    pub transfer: Transfer,
    /// Multiplies the radiance before the transfer; `None`: automatic.
    pub exposure: Option<f64>,
}

/// What an export wrote, and the fit before quantization (for checks).
#[derive(Debug, Clone)]
pub struct Export {
    pub file: PtmFile,
    pub exposure: f64,
    /// (lu, lv) of every situation, in plane order.
    pub lights: Vec<[f64; 2]>,
    /// Display value (0-255) of every pixel of every plane as fitted:
    /// `values[plane][pixel * 3 + c]`, pixels top to bottom.
    pub values: Vec<Vec<f32>>,
    /// RGB: per channel the fitted coefficients (`[c][pixel * 6 + i]`);
    /// LRGB: block 0 the luminance coefficients scaled as stored, with
    /// `colour` the colour bytes' values before rounding.
    pub fitted: Vec<Vec<f64>>,
    pub colour: Vec<[f64; 3]>,
}

/// Fit and build a PTM of the ABTF at `path` (see the module docs). Errors
/// name the file: unreadable, fewer than 6 situations, not 3 channels, or
/// degenerate light directions.
pub fn fit_abtf(path: &Path, opts: &ExportOptions) -> Result<Export, PtmError> {
    let reader = AbtfReader::open(path).map_err(PtmError::Abtf)?;
    let h = reader.header();
    let input = |message: String| PtmError::Input {
        path: path.to_path_buf(),
        message,
    };
    if h.channels != 3 {
        return Err(input(format!(
            "{} channel(s): {} needs RGB (3-channel) ABTFs",
            h.channels,
            opts.format.header_name()
        )));
    }
    let n = reader.plane_count();
    if n < TERMS {
        return Err(input(format!(
            "{n} situation(s): a biquadratic PTM needs at least {TERMS}"
        )));
    }
    let dirs: Vec<DVec3> = h.situations.situations().iter().map(|s| s.dir).collect();
    let fitter = PtmFitter::new(&dirs).map_err(|e| input(e.to_string()))?;
    let (w, hh) = (h.width, h.height);
    let npx = w as usize * hh as usize;
    let mut planes = Vec::with_capacity(n);
    for k in 0..n {
        let p = reader.plane_f32(k).map_err(PtmError::Abtf)?;
        planes.push(p);
    }
    // Exposure: at most 0.1 % of the samples clip.
    let exposure = match opts.exposure {
        Some(e) if e.is_finite() && e > 0.0 => e,
        Some(e) => return Err(input(format!("exposure {e}: must be finite and > 0"))),
        None => auto_exposure(&planes),
    };
    let transfer = opts.transfer;
    let display = move |v: f32| -> f32 {
        let x = if v.is_finite() {
            (f64::from(v) * exposure).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let y = match transfer {
            Transfer::Srgb => f64::from(crate::render::shade::encode_srgb(x as f32)),
            Transfer::Linear => x,
        };
        (255.0 * y) as f32
    };
    let values: Vec<Vec<f32>> = planes
        .par_iter()
        .map(|p| p.iter().map(|&v| display(v)).collect())
        .collect();
    drop(planes);
    let lights: Vec<[f64; 2]> = dirs
        .iter()
        .map(|d| {
            let u = d.normalize_or_zero();
            [u.x, u.y]
        })
        .collect();

    let texel_of = |row: usize, x: usize| (hh as usize - 1 - row) * w as usize + x;
    let (file, fitted, colour) = match opts.format {
        PtmFormat::Rgb => {
            let refs: Vec<&[f32]> = values.iter().map(|v| v.as_slice()).collect();
            // Interleaved RGB samples: sample s = pixel * 3 + c.
            let all = fitter.fit_planes(&refs, f64::from);
            let mut fitted = vec![vec![0.0; npx * TERMS]; 3];
            for px in 0..npx {
                for (c, f) in fitted.iter_mut().enumerate() {
                    let s = (px * 3 + c) * TERMS;
                    f[px * TERMS..(px + 1) * TERMS].copy_from_slice(&all[s..s + TERMS]);
                }
            }
            let (scale, bias) = scales_of(fitted.iter().map(|v| v.as_slice()));
            let mut coeffs = vec![0u8; 3 * npx * TERMS];
            for (c, f) in fitted.iter().enumerate() {
                for row in 0..hh as usize {
                    for x in 0..w as usize {
                        let px = row * w as usize + x;
                        let t = texel_of(row, x);
                        for i in 0..TERMS {
                            coeffs[(c * npx + t) * TERMS + i] =
                                quantize(f[px * TERMS + i], scale[i], bias[i]);
                        }
                    }
                }
            }
            let file = PtmFile {
                format: PtmFormat::Rgb,
                width: w,
                height: hh,
                scale,
                bias,
                coeffs,
                rgb: Vec::new(),
            };
            (file, fitted, Vec::new())
        }
        PtmFormat::Lrgb => {
            // Luminance = mean of the channels' display values.
            let lum: Vec<Vec<f32>> = values
                .par_iter()
                .map(|v| {
                    v.chunks_exact(3)
                        .map(|c| (c[0] + c[1] + c[2]) / 3.0)
                        .collect()
                })
                .collect();
            let refs: Vec<&[f32]> = lum.iter().map(|v| v.as_slice()).collect();
            let mut fit_l = fitter.fit_planes(&refs, f64::from);
            // Colour: least-squares ratio of each channel to the luminance,
            // normalized so the largest channel is 255; L carries the scale.
            let colour: Vec<[f64; 3]> = (0..npx)
                .into_par_iter()
                .map(|px| {
                    let (mut cy, mut yy) = ([0.0f64; 3], 0.0f64);
                    for (v, l) in values.iter().zip(&lum) {
                        let y = f64::from(l[px]);
                        yy += y * y;
                        for c in 0..3 {
                            cy[c] += f64::from(v[px * 3 + c]) * y;
                        }
                    }
                    if yy > 0.0 {
                        cy.map(|x| x / yy)
                    } else {
                        [0.0; 3]
                    }
                })
                .collect();
            let mut bytes = vec![0u8; npx * 3];
            let mut stored = vec![[0.0f64; 3]; npx];
            for px in 0..npx {
                let c = colour[px];
                let m = c[0].max(c[1]).max(c[2]);
                let (c255, lscale) = if m > 0.0 {
                    (c.map(|x| 255.0 * x / m), m / 255.0)
                } else {
                    ([0.0; 3], 0.0)
                };
                stored[px] = c255;
                for a in &mut fit_l[px * TERMS..(px + 1) * TERMS] {
                    *a *= lscale;
                }
                let (row, x) = (px / w as usize, px % w as usize);
                let t = texel_of(row, x);
                for ch in 0..3 {
                    bytes[t * 3 + ch] = c255[ch].round().clamp(0.0, 255.0) as u8;
                }
            }
            let (scale, bias) = scales_of(std::iter::once(fit_l.as_slice()));
            let mut coeffs = vec![0u8; npx * TERMS];
            for px in 0..npx {
                let (row, x) = (px / w as usize, px % w as usize);
                let t = texel_of(row, x);
                for i in 0..TERMS {
                    coeffs[t * TERMS + i] = quantize(fit_l[px * TERMS + i], scale[i], bias[i]);
                }
            }
            let file = PtmFile {
                format: PtmFormat::Lrgb,
                width: w,
                height: hh,
                scale,
                bias,
                coeffs,
                rgb: bytes,
            };
            (file, vec![fit_l], stored)
        }
    };
    Ok(Export {
        file,
        exposure,
        lights,
        values,
        fitted,
        colour,
    })
}

/// The exposure at which at most 0.1 % of the samples (every 7th sampled)
/// clip above 1; 1 when they already fit (photographs).
pub(crate) fn auto_exposure(planes: &[Vec<f32>]) -> f64 {
    let mut s: Vec<f32> = planes
        .iter()
        .flat_map(|p| p.iter().step_by(7).copied())
        .filter(|v| v.is_finite())
        .collect();
    if s.is_empty() {
        return 1.0;
    }
    let k = (s.len() * 999 / 1000).min(s.len() - 1);
    s.select_nth_unstable_by(k, f32::total_cmp);
    let p = f64::from(s[k]);
    if p > 1.0 { 1.0 / p } else { 1.0 }
}

fn scales_of<'a>(blocks: impl Iterator<Item = &'a [f64]>) -> ([f32; TERMS], [u8; TERMS]) {
    let mut lo = [f64::INFINITY; TERMS];
    let mut hi = [f64::NEG_INFINITY; TERMS];
    for b in blocks {
        for a in b.chunks_exact(TERMS) {
            for i in 0..TERMS {
                if a[i].is_finite() {
                    lo[i] = lo[i].min(a[i]);
                    hi[i] = hi[i].max(a[i]);
                }
            }
        }
    }
    let mut scale = [0.0f32; TERMS];
    let mut bias = [0u8; TERMS];
    for i in 0..TERMS {
        let (l, h) = if lo[i] <= hi[i] {
            (lo[i], hi[i])
        } else {
            (0.0, 0.0)
        };
        (scale[i], bias[i]) = scale_bias(l, h);
    }
    (scale, bias)
}

/// Export the ABTF at `abtf` as a `.ptm` at `out`.
pub fn export_ptm(abtf: &Path, out: &Path, opts: &ExportOptions) -> Result<Export, PtmError> {
    let e = fit_abtf(abtf, opts)?;
    e.file.write(out)?;
    Ok(e)
}

/// `abtf-inspect export-ptm`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportPtmArgs {
    /// The ABTF to export (3 channels, at least 6 situations; grid or scattered).
    pub abtf: PathBuf,
    /// The `.ptm` file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// PTM layout.
    #[arg(long, value_enum, default_value_t = PtmFormat::Lrgb)]
    pub format: PtmFormat,
    /// Value curve of the fitted display values.
    #[arg(long, value_enum, default_value_t = Transfer::Srgb)]
    pub transfer: Transfer,
    /// Radiance multiplier before the curve (default: automatic).
    #[arg(long)]
    pub exposure: Option<f64>,
}

/// Runs `export-ptm`, printing one summary line.
pub fn run_cli(args: &ExportPtmArgs) -> Result<(), PtmError> {
    let opts = ExportOptions {
        format: args.format,
        transfer: args.transfer,
        exposure: args.exposure,
    };
    let t = std::time::Instant::now();
    let e = export_ptm(&args.abtf, &args.out, &opts)?;
    println!(
        "wrote {} ({} {}x{}, {} lights, exposure {:.4}) in {:.2} s",
        args.out.display(),
        e.file.format.header_name(),
        e.file.width,
        e.file.height,
        e.lights.len(),
        e.exposure,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abtf::{AbtfHeader, Metadata, SampleType, write_abtf};
    use crate::lighting::{Situation, SituationTable};

    fn dome() -> Vec<Situation> {
        let mut s = Vec::new();
        for (k, &t) in [15.0, 40.0, 65.0].iter().enumerate() {
            for j in 0..(4 + 2 * k) {
                s.push(Situation::from_angles(
                    t,
                    360.0 * j as f64 / (4 + 2 * k) as f64 + 7.0 * k as f64,
                ));
            }
        }
        s
    }

    /// A w × h RGB ABTF whose pixel (x, y) under light (lu, lv) is a known
    /// biquadratic plus (optionally) a non-polynomial term.
    fn write_test_abtf(
        dir: &Path,
        name: &str,
        table: SituationTable,
        channels: u32,
        bump: f64,
    ) -> PathBuf {
        let (w, h) = (7u32, 5u32);
        let planes: Vec<Vec<f32>> = table
            .situations()
            .iter()
            .map(|s| {
                let (lu, lv) = (s.dir.x, s.dir.y);
                let mut p = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        for c in 0..channels {
                            let a = [
                                -0.1 * f64::from(c),
                                0.05,
                                0.02 * f64::from(x),
                                0.1 + 0.01 * f64::from(y),
                                -0.05,
                                0.3 + 0.05 * f64::from(c) + 0.02 * f64::from(x),
                            ];
                            let v = eval(&a, lu, lv) + bump * (5.0 * lu).sin();
                            p.push(v as f32);
                        }
                    }
                }
                p
            })
            .collect();
        let header = AbtfHeader {
            width: w,
            height: h,
            channels,
            sample_type: SampleType::F32,
            value_scale: 1.0,
            mm_per_px: 0.1,
            situations: table,
            metadata: Metadata::default(),
        };
        let path = dir.join(name);
        write_abtf(&path, header, &planes).expect("write test abtf");
        path
    }

    #[test]
    fn fitter_reproduces_a_biquadratic_exactly() {
        let dirs: Vec<DVec3> = dome().iter().map(|s| s.dir).collect();
        let f = PtmFitter::new(&dirs).expect("fitter");
        let a = [0.3, -0.2, 0.1, 0.5, -0.4, 0.7];
        let samples: Vec<f64> = dirs.iter().map(|d| eval(&a, d.x, d.y)).collect();
        let got = f.fit(&samples);
        for i in 0..TERMS {
            assert!(
                (got[i] - a[i]).abs() < 1e-9,
                "coefficient {i}: {} vs {}",
                got[i],
                a[i]
            );
        }
        // Five lights, or six on one ring (a conic): degenerate.
        assert!(matches!(
            PtmFitter::new(&dirs[..5]),
            Err(PtmError::Degenerate { n: 5 })
        ));
        let ring: Vec<DVec3> = (0..8)
            .map(|j| crate::lighting::dir_from_angles(30.0, 45.0 * j as f64))
            .collect();
        assert!(
            PtmFitter::new(&ring).is_err(),
            "one ring cannot separate lu² from lv² + 1"
        );
    }

    /// The written file parses by the published layout, its header fields
    /// are right, and evaluating the parsed coefficients at the capture
    /// lights reproduces the fit within what the 8-bit quantization allows.
    #[test]
    #[allow(clippy::needless_range_loop)] // channels by index, as the file stores them
    fn written_ptm_parses_and_reproduces_the_fit() {
        let dir = tempfile::tempdir().expect("temp");
        let grid = SituationTable::from_grid(
            &[20.0, 45.0, 70.0],
            &[0.0, 60.0, 120.0, 180.0, 240.0, 300.0],
        );
        assert!(grid.grid().is_some());
        let scattered = SituationTable::new(dome());
        assert!(scattered.grid().is_none());
        for (name, table) in [("grid", grid), ("dome", scattered)] {
            let abtf = write_test_abtf(dir.path(), &format!("{name}.abtf"), table, 3, 0.02);
            for format in [PtmFormat::Rgb, PtmFormat::Lrgb] {
                let out = dir.path().join(format!("{name}-{format:?}.ptm"));
                let opts = ExportOptions {
                    format,
                    ..ExportOptions::default()
                };
                let e = export_ptm(&abtf, &out, &opts).expect("export");
                let bytes = std::fs::read(&out).expect("read back");
                // Header, line by line.
                let text = String::from_utf8_lossy(&bytes[..64.min(bytes.len())]).to_string();
                let lines: Vec<&str> = text.split('\n').collect();
                assert_eq!(lines[0], "PTM_1.2");
                assert_eq!(lines[1], format.header_name());
                assert_eq!(lines[2], "7");
                assert_eq!(lines[3], "5");
                let p = PtmFile::read(&out).expect("parses");
                assert_eq!((p.width, p.height, p.format), (7, 5, format));
                assert_eq!(
                    p, e.file,
                    "{name} {format:?}: parsed file differs from the written one"
                );
                let per_block = 7 * 5 * TERMS;
                match format {
                    PtmFormat::Rgb => assert_eq!((p.coeffs.len(), p.rgb.len()), (3 * per_block, 0)),
                    PtmFormat::Lrgb => {
                        assert_eq!((p.coeffs.len(), p.rgb.len()), (per_block, 7 * 5 * 3))
                    }
                }
                // Evaluate at every capture light and pixel against the fit.
                for (k, &[lu, lv]) in e.lights.iter().enumerate() {
                    let b = basis(lu, lv);
                    let coef_err: f64 = (0..TERMS)
                        .map(|i| 0.5 * f64::from(p.scale[i]) * b[i].abs())
                        .sum();
                    for y in 0..5u32 {
                        for x in 0..7u32 {
                            let px = (y * 7 + x) as usize;
                            let got = p.eval(x, y, lu, lv);
                            for c in 0..3 {
                                let (want, tol) = match format {
                                    PtmFormat::Rgb => {
                                        let a: [f64; TERMS] =
                                            std::array::from_fn(|i| e.fitted[c][px * TERMS + i]);
                                        (eval(&a, lu, lv), coef_err + 1e-6)
                                    }
                                    PtmFormat::Lrgb => {
                                        let a: [f64; TERMS] =
                                            std::array::from_fn(|i| e.fitted[0][px * TERMS + i]);
                                        let l = eval(&a, lu, lv);
                                        // Coefficient rounding times the colour, plus colour rounding times L.
                                        (
                                            l * e.colour[px][c],
                                            coef_err * 255.0 + 0.5 * l.abs() + 1e-6,
                                        )
                                    }
                                };
                                assert!(
                                    (got[c] - want).abs() <= tol,
                                    "{name} {format:?}: light {k}, pixel ({x}, {y}), channel {c}: file gives {}, fit {want} (tolerance {tol})",
                                    got[c]
                                );
                            }
                            // And the fit itself is close to the data (the bump is small).
                            let data = e.values[k][px * 3];
                            assert!(
                                (got[0] - f64::from(data)).abs() < 20.0,
                                "{name} {format:?}: light {k} pixel ({x}, {y}): {} vs data {data}",
                                got[0]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn bad_input_is_named() {
        let dir = tempfile::tempdir().expect("temp");
        let out = dir.path().join("x.ptm");
        let e = export_ptm(
            Path::new("/nonexistent/p.abtf"),
            &out,
            &ExportOptions::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("/nonexistent/p.abtf"), "{e}");
        let grey = write_test_abtf(dir.path(), "grey.abtf", SituationTable::new(dome()), 1, 0.0);
        let e = export_ptm(&grey, &out, &ExportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("grey.abtf") && e.contains("1 channel"), "{e}");
        let few = write_test_abtf(
            dir.path(),
            "few.abtf",
            SituationTable::new(dome()[..4].to_vec()),
            3,
            0.0,
        );
        let e = export_ptm(&few, &out, &ExportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("few.abtf") && e.contains("4 situation"), "{e}");
        assert!(!out.exists(), "nothing written on error");
        // Strict parsing.
        assert!(PtmFile::parse(b"PTM_1.2\nPTM_FORMAT_LUM\n1 1\n").is_err());
        let ok = PtmFile {
            format: PtmFormat::Lrgb,
            width: 1,
            height: 1,
            scale: [1.0; TERMS],
            bias: [0; TERMS],
            coeffs: vec![1; TERMS],
            rgb: vec![2; 3],
        };
        let mut b = ok.to_bytes();
        assert_eq!(PtmFile::parse(&b).expect("round trip"), ok);
        b.push(0);
        let e = PtmFile::parse(&b).unwrap_err().to_string();
        assert!(e.contains("10 bytes") && e.contains("9 expected"), "{e}");
        let e = PtmFile::parse(b"PTM_1.1\n").unwrap_err().to_string();
        assert!(e.contains("PTM_1.1"), "{e}");
    }
}
