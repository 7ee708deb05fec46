//! Hemispherical harmonics (HSH, Gautron et al. 2004): the per-pixel fit
//! RTIViewer's `.rti` files hold, as a relighting baseline next to the PTM
//! (`relight_eval`).
//!
//! Why a second baseline: the PTM's biquadratic in (lu, lv) cannot bend
//! near the horizon, and HSH is what RTI tools use when they want more terms
//! than a PTM has. An HSH of order k has k² terms (1, 4, 9, 16); like the
//! PTM it is linear in its coefficients, so with all pixels sharing the
//! light directions the least-squares fit is one `terms × n` pseudo-inverse
//! `(AᵀA)⁻¹Aᵀ` applied to every pixel's n samples ([`HshFitter`]).
//!
//! Basis: exactly the functions RTIViewer evaluates (and `.rti` HSH files
//! are fitted with), in the light's polar angle θ (from the normal) and
//! azimuth φ of the tangent frame: with c = cos θ and s = √(c − c²),
//!
//! | i | function |
//! |---|---|
//! | 0 | 1/√(2π) |
//! | 1 | √(6/π) · cos φ · s |
//! | 2 | √(3/(2π)) · (2c − 1) |
//! | 3 | √(6/π) · sin φ · s |
//! | 4 | √(30/π) · cos 2φ · (c² − c) |
//! | 5 | √(30/π) · cos φ · (2c − 1) · s |
//! | 6 | √(5/(2π)) · (6c² − 6c + 1) |
//! | 7 | √(30/π) · sin φ · (2c − 1) · s |
//! | 8 | √(30/π) · sin 2φ · (c² − c) |
//!
//! (the hemisphere θ ∈ [0, 90°] mapped onto the sphere's polar angle 2θ).
//! Lights below the horizon are clamped to it (c = 0), as every renderer
//! here clamps them.
//!
//! `.rti` files (`abtf-inspect export-rti`, [`RtiFile`]): the HSH layout
//! RTIViewer reads. ASCII lines `#HSH1.2` (a comment), `3` (the type: HSH),
//! `W H 3` (size, bands), `T 2 1` (terms, basis type, bytes per element),
//! then little-endian f32 `scale[T]`, f32 `bias[T]`, then per texel (rows
//! bottom to top) per band T bytes; coefficient = byte / 255 · scale + bias,
//! as RTIViewer's loader decodes it (REFERENCES.md writes byte · scale +
//! bias; the viewers divide by 255 first, so this crate writes for them).
//! The fitted values are display values in [0, 1]: the sRGB curve of the
//! exposed radiance, the exposure chosen as for the PTM export
//! (`crate::ptm`: at most 0.1 % of the samples clip).

use crate::abtf::{AbtfError, AbtfReader};
use glam::DVec3;
use rayon::prelude::*;
use std::f64::consts::PI;
use std::path::{Path, PathBuf};

/// Largest supported order (9 terms).
pub const MAX_ORDER: usize = 3;

/// Errors of the fit and of `.rti` files.
#[derive(Debug, thiserror::Error)]
pub enum HshError {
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
    #[error("{what}: {message}")]
    Format { what: String, message: String },
    #[error("HSH order {order} is not supported (1 to {MAX_ORDER})")]
    Order { order: usize },
    #[error(
        "{n} light directions do not determine an order-{order} HSH (need at least {terms}, spread over the hemisphere)"
    )]
    Degenerate {
        n: usize,
        order: usize,
        terms: usize,
    },
}

/// Number of terms of an order-`order` HSH.
pub fn terms(order: usize) -> usize {
    order * order
}

/// The first `out.len()` (at most 9) basis functions at the light direction
/// `dir` (tangent frame, any length > 0). Returns false for a zero or
/// non-finite direction (then `out` is untouched).
pub fn basis_into(dir: DVec3, out: &mut [f64]) -> bool {
    let len = dir.length();
    if !len.is_finite() || len <= 0.0 {
        return false;
    }
    let d = dir / len;
    let c = d.z.clamp(0.0, 1.0);
    let phi = d.y.atan2(d.x);
    let (sp, cp) = phi.sin_cos();
    let (s2p, c2p) = (2.0 * phi).sin_cos();
    let s = (c - c * c).max(0.0).sqrt();
    let all = [
        1.0 / (2.0 * PI).sqrt(),
        (6.0 / PI).sqrt() * cp * s,
        (3.0 / (2.0 * PI)).sqrt() * (2.0 * c - 1.0),
        (6.0 / PI).sqrt() * sp * s,
        (30.0 / PI).sqrt() * c2p * (c * c - c),
        (30.0 / PI).sqrt() * cp * (2.0 * c - 1.0) * s,
        (5.0 / (2.0 * PI)).sqrt() * (6.0 * c * c - 6.0 * c + 1.0),
        (30.0 / PI).sqrt() * sp * (2.0 * c - 1.0) * s,
        (30.0 / PI).sqrt() * s2p * (c * c - c),
    ];
    for (o, a) in out.iter_mut().zip(all) {
        *o = a;
    }
    true
}

/// The least-squares HSH fit for one set of light directions.
#[derive(Debug, Clone, PartialEq)]
pub struct HshFitter {
    order: usize,
    n: usize,
    /// Row-major terms × n.
    pinv: Vec<f64>,
}

impl HshFitter {
    /// The fitter of order `order` (1 to 3) for `lights` (tangent frame).
    /// Errors when there are fewer lights than terms, a light is zero or not
    /// finite, or the lights do not determine the terms (singular normal
    /// matrix: e.g. all on one ring for order ≥ 2).
    pub fn new(order: usize, lights: &[DVec3]) -> Result<Self, HshError> {
        if !(1..=MAX_ORDER).contains(&order) {
            return Err(HshError::Order { order });
        }
        let t = terms(order);
        let n = lights.len();
        let degenerate = HshError::Degenerate { n, order, terms: t };
        if n < t {
            return Err(degenerate);
        }
        let mut rows = vec![0.0; n * t];
        for (row, d) in rows.chunks_exact_mut(t).zip(lights) {
            if !basis_into(*d, row) {
                return Err(degenerate);
            }
        }
        let mut m = vec![0.0; t * t];
        for r in rows.chunks_exact(t) {
            for i in 0..t {
                for j in 0..t {
                    m[i * t + j] += r[i] * r[j];
                }
            }
        }
        let inv = invert(m, t).ok_or(degenerate)?;
        let mut pinv = vec![0.0; t * n];
        for i in 0..t {
            for (k, r) in rows.chunks_exact(t).enumerate() {
                pinv[i * n + k] = (0..t).map(|j| inv[i * t + j] * r[j]).sum();
            }
        }
        Ok(Self { order, n, pinv })
    }

    pub fn order(&self) -> usize {
        self.order
    }

    /// Number of coefficients per sample.
    pub fn terms(&self) -> usize {
        terms(self.order)
    }

    /// Number of lights.
    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Fits every sample of `planes` (one per light, equal lengths):
    /// `out[s * terms + i]` is coefficient i of sample s, each sample first
    /// mapped through `f`.
    pub fn fit_planes(&self, planes: &[&[f32]], f: impl Fn(f32) -> f64 + Sync) -> Vec<f64> {
        let t = self.terms();
        let len = planes.first().map_or(0, |p| p.len());
        let mut out = vec![0.0; len * t];
        out.par_chunks_mut(t * 4096)
            .enumerate()
            .for_each(|(chunk, o)| {
                let s0 = chunk * 4096;
                for (k, p) in planes.iter().enumerate().take(self.n) {
                    let w: Vec<f64> = (0..t).map(|i| self.pinv[i * self.n + k]).collect();
                    for (j, a) in o.chunks_exact_mut(t).enumerate() {
                        let v = f(p.get(s0 + j).copied().unwrap_or(0.0));
                        for (ai, wi) in a.iter_mut().zip(&w) {
                            *ai += wi * v;
                        }
                    }
                }
            });
        out
    }

    /// Evaluates fitted coefficients (as [`HshFitter::fit_planes`] lays them
    /// out) at the light `dir`: one value per sample. A zero or non-finite
    /// direction evaluates at the zenith.
    pub fn eval(&self, coefs: &[f64], dir: DVec3) -> Vec<f64> {
        let t = self.terms();
        let mut b = vec![0.0; t];
        if !basis_into(dir, &mut b) {
            basis_into(DVec3::Z, &mut b);
        }
        coefs
            .par_chunks_exact(t)
            .map(|a| a.iter().zip(&b).map(|(a, b)| a * b).sum())
            .collect()
    }
}

/// Inverse of a symmetric positive semi-definite t × t matrix (row-major),
/// Gauss-Jordan with partial pivoting; `None` when a pivot is below 1e-12 of
/// the largest diagonal entry.
pub(crate) fn invert(mut m: Vec<f64>, t: usize) -> Option<Vec<f64>> {
    let scale = (0..t).map(|i| m[i * t + i].abs()).fold(0.0, f64::max);
    if !(scale.is_finite() && scale > 0.0) {
        return None;
    }
    let mut inv = vec![0.0; t * t];
    for i in 0..t {
        inv[i * t + i] = 1.0;
    }
    for c in 0..t {
        let p = (c..t).max_by(|&a, &b| m[a * t + c].abs().total_cmp(&m[b * t + c].abs()))?;
        if m[p * t + c].abs() <= 1e-12 * scale {
            return None;
        }
        if p != c {
            for j in 0..t {
                m.swap(c * t + j, p * t + j);
                inv.swap(c * t + j, p * t + j);
            }
        }
        let d = m[c * t + c];
        for j in 0..t {
            m[c * t + j] /= d;
            inv[c * t + j] /= d;
        }
        for r in 0..t {
            if r == c {
                continue;
            }
            let f = m[r * t + c];
            if f != 0.0 {
                for j in 0..t {
                    m[r * t + j] -= f * m[c * t + j];
                    inv[r * t + j] -= f * inv[c * t + j];
                }
            }
        }
    }
    Some(inv)
}

/// A parsed (or to be written) HSH `.rti` file (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct RtiFile {
    pub width: u32,
    pub height: u32,
    /// Colour bands (3).
    pub bands: u32,
    /// HSH order (terms = order²).
    pub order: usize,
    pub scale: Vec<f32>,
    pub bias: Vec<f32>,
    /// Per texel (rows bottom to top), per band, `terms` bytes.
    pub coeffs: Vec<u8>,
}

fn fmt_err(what: &str, message: impl Into<String>) -> HshError {
    HshError::Format {
        what: what.into(),
        message: message.into(),
    }
}

impl RtiFile {
    pub fn terms(&self) -> usize {
        terms(self.order)
    }

    /// Coefficient i of band b at texel (x, row), row counted from the bottom.
    pub fn coefficient(&self, x: u32, row: u32, band: usize, i: usize) -> f64 {
        let t = row as usize * self.width as usize + x as usize;
        let byte = self.coeffs[(t * self.bands as usize + band) * self.terms() + i];
        f64::from(byte) / 255.0 * f64::from(self.scale[i]) + f64::from(self.bias[i])
    }

    /// What a viewer shows (0..1, before its clamp) at ABTF pixel (x, y)
    /// (y down) under the light `dir`, per band.
    pub fn eval(&self, x: u32, y: u32, dir: DVec3) -> Vec<f64> {
        let row = self.height - 1 - y.min(self.height - 1);
        let mut b = vec![0.0; self.terms()];
        if !basis_into(dir, &mut b) {
            basis_into(DVec3::Z, &mut b);
        }
        (0..self.bands as usize)
            .map(|band| {
                (0..self.terms())
                    .map(|i| self.coefficient(x, row, band, i) * b[i])
                    .sum()
            })
            .collect()
    }

    /// The file's bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.coeffs.len() + 128);
        out.extend_from_slice(
            format!(
                "#HSH1.2\n3\n{} {} {}\n{} 2 1\n",
                self.width,
                self.height,
                self.bands,
                self.terms()
            )
            .as_bytes(),
        );
        for v in self.scale.iter().chain(&self.bias) {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.coeffs);
        out
    }

    /// Writes the file (via a temporary beside it, renamed into place).
    pub fn write(&self, path: &Path) -> Result<(), HshError> {
        crate::fsutil::write_atomic(path, &self.to_bytes()).map_err(|source| HshError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Parses an HSH `.rti` strictly: comment lines (`#`) first, then the
    /// type line `3`, `W H B`, `T 2 1` with T a square (1, 4, 9), then
    /// exactly 8·T bytes of scales and biases and W·H·B·T coefficient bytes.
    pub fn parse(bytes: &[u8]) -> Result<Self, HshError> {
        let mut pos = 0usize;
        let mut next_line = |what: &str| -> Result<String, HshError> {
            loop {
                let rest = &bytes[pos.min(bytes.len())..];
                let end = rest
                    .iter()
                    .position(|&b| b == b'\n')
                    .ok_or_else(|| fmt_err(what, "missing (file ends in the header)"))?;
                let line = String::from_utf8_lossy(&rest[..end]).trim().to_string();
                pos += end + 1;
                if !line.starts_with('#') {
                    return Ok(line);
                }
            }
        };
        let ints = |line: &str, what: &str, n: usize| -> Result<Vec<u64>, HshError> {
            let v: Vec<u64> = line
                .split_whitespace()
                .map(|t| t.parse::<u64>())
                .collect::<Result<_, _>>()
                .map_err(|_| fmt_err(what, format!("{line:?} is not {n} integers")))?;
            if v.len() != n {
                return Err(fmt_err(what, format!("{line:?} is not {n} integers")));
            }
            Ok(v)
        };
        let kind = next_line("type line")?;
        if kind != "3" {
            return Err(fmt_err(
                "type line",
                format!("{kind:?}: only HSH (3) is read"),
            ));
        }
        let l = next_line("size line")?;
        let size = ints(&l, "size line", 3)?;
        let l = next_line("terms line")?;
        let t = ints(&l, "terms line", 3)?;
        let (width, height, bands) = (size[0], size[1], size[2]);
        if width == 0 || height == 0 || width > 1 << 16 || height > 1 << 16 {
            return Err(fmt_err(
                "size line",
                format!("{width}x{height} is not a valid size"),
            ));
        }
        if !(1..=4).contains(&bands) {
            return Err(fmt_err("size line", format!("{bands} bands")));
        }
        let order = (1..=MAX_ORDER)
            .find(|&o| terms(o) as u64 == t[0])
            .ok_or_else(|| fmt_err("terms line", format!("{} terms (1, 4 or 9 read)", t[0])))?;
        if t[2] != 1 {
            return Err(fmt_err(
                "terms line",
                format!("{} bytes per element (1 read)", t[2]),
            ));
        }
        let nt = terms(order);
        let floats = 8 * nt;
        let n = (width * height * bands) as usize * nt;
        let data = &bytes[pos.min(bytes.len())..];
        if data.len() != floats + n {
            return Err(fmt_err(
                "data",
                format!(
                    "{} bytes after the header, {} expected",
                    data.len(),
                    floats + n
                ),
            ));
        }
        let f32_at = |k: usize| {
            let b = &data[4 * k..4 * k + 4];
            f32::from_le_bytes([b[0], b[1], b[2], b[3]])
        };
        let scale: Vec<f32> = (0..nt).map(f32_at).collect();
        let bias: Vec<f32> = (nt..2 * nt).map(f32_at).collect();
        if scale.iter().chain(&bias).any(|v| !v.is_finite()) {
            return Err(fmt_err("scales", "not finite"));
        }
        Ok(Self {
            width: width as u32,
            height: height as u32,
            bands: bands as u32,
            order,
            scale,
            bias,
            coeffs: data[floats..].to_vec(),
        })
    }
}

/// What [`fit_abtf`] made: the file and, for checks, the fit before
/// quantization.
#[derive(Debug, Clone)]
pub struct RtiExport {
    pub file: RtiFile,
    pub exposure: f64,
    /// Per pixel (top to bottom), per band, the fitted coefficients.
    pub fitted: Vec<f64>,
    /// Coefficients outside their term's stored range (clamped to it).
    pub clamped: usize,
}

/// Fits an order-`order` HSH to the ABTF at `path` (display values, see the
/// module docs) and lays it out as an `.rti`. A one-channel ABTF is written
/// as three equal bands. Errors name the file.
pub fn fit_abtf(path: &Path, order: usize, exposure: Option<f64>) -> Result<RtiExport, HshError> {
    let reader = AbtfReader::open(path).map_err(HshError::Abtf)?;
    let h = reader.header();
    let input = |message: String| HshError::Input {
        path: path.to_path_buf(),
        message,
    };
    let ch = h.channels as usize;
    if ch != 1 && ch != 3 {
        return Err(input(format!("{ch} channels: an .rti holds 1 or 3")));
    }
    let dirs: Vec<DVec3> = h.situations.situations().iter().map(|s| s.dir).collect();
    let fitter = HshFitter::new(order, &dirs).map_err(|e| input(e.to_string()))?;
    let planes: Vec<Vec<f32>> = (0..reader.plane_count())
        .map(|k| reader.plane_f32(k))
        .collect::<Result<_, _>>()
        .map_err(HshError::Abtf)?;
    let exposure = match exposure {
        Some(e) if e.is_finite() && e > 0.0 => e,
        Some(e) => return Err(input(format!("exposure {e}: must be finite and > 0"))),
        None => crate::ptm::auto_exposure(&planes),
    };
    let display = move |v: f32| -> f64 {
        let x = if v.is_finite() {
            (f64::from(v) * exposure).clamp(0.0, 1.0)
        } else {
            0.0
        };
        f64::from(crate::render::shade::encode_srgb(x as f32))
    };
    let refs: Vec<&[f32]> = planes.iter().map(|p| p.as_slice()).collect();
    // Samples are pixel-major, channel-minor: sample = pixel * ch + c.
    let fitted = fitter.fit_planes(&refs, display);
    drop(planes);
    let nt = terms(order);
    let (w, hh) = (h.width as usize, h.height as usize);
    // Per term the range of the 0.05 % to 99.95 % of the coefficients: one
    // pixel whose fit runs wild (few lights, dark background) must not
    // take the byte's 256 levels from all others; the few beyond are
    // clamped and counted.
    let (mut lo, mut hi) = (vec![0.0; nt], vec![0.0; nt]);
    for i in 0..nt {
        let mut v: Vec<f64> = fitted
            .iter()
            .skip(i)
            .step_by(nt)
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            continue;
        }
        let n = v.len();
        let (a, b) = (n / 2000, (n - 1) - n / 2000);
        v.select_nth_unstable_by(a, f64::total_cmp);
        lo[i] = v[a];
        v.select_nth_unstable_by(b, f64::total_cmp);
        hi[i] = v[b];
    }
    let (mut scale, mut bias) = (vec![0f32; nt], vec![0f32; nt]);
    for i in 0..nt {
        let (l, r) = if lo[i] <= hi[i] {
            (lo[i], hi[i] - lo[i])
        } else {
            (0.0, 0.0)
        };
        // Rounded to f32 first, so that quantization uses what a reader sees.
        bias[i] = l as f32;
        scale[i] = if r > 0.0 { r as f32 } else { 1.0 };
    }
    let mut clamped = 0usize;
    let mut coeffs = vec![0u8; w * hh * 3 * nt];
    for y in 0..hh {
        let row = hh - 1 - y;
        for x in 0..w {
            let t = row * w + x;
            for band in 0..3 {
                let c = if ch == 1 { 0 } else { band };
                let a = &fitted[((y * w + x) * ch + c) * nt..][..nt];
                for i in 0..nt {
                    let q = ((a[i] - f64::from(bias[i])) / f64::from(scale[i]) * 255.0).round();
                    if !(0.0..=255.0).contains(&q) {
                        clamped += 1;
                    }
                    coeffs[(t * 3 + band) * nt + i] = q.clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    Ok(RtiExport {
        file: RtiFile {
            width: h.width,
            height: h.height,
            bands: 3,
            order,
            scale,
            bias,
            coeffs,
        },
        exposure,
        fitted,
        clamped,
    })
}

/// `abtf-inspect export-rti`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExportRtiArgs {
    /// The ABTF to export (1 or 3 channels; grid or scattered).
    pub abtf: PathBuf,
    /// The `.rti` file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// HSH order: 1 (1 term), 2 (4 terms) or 3 (9 terms); default 3 with
    /// at least 18 situations (two per term), else 2.
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=3))]
    pub order: Option<u8>,
    /// Radiance multiplier before the sRGB curve (default: automatic).
    #[arg(long)]
    pub exposure: Option<f64>,
}

/// Runs `export-rti`, printing one summary line.
pub fn run_cli(args: &ExportRtiArgs) -> Result<(), HshError> {
    let t = std::time::Instant::now();
    let order = match args.order {
        Some(o) => usize::from(o),
        None => {
            let r = AbtfReader::open(&args.abtf).map_err(HshError::Abtf)?;
            if r.plane_count() >= 2 * terms(3) {
                3
            } else {
                2
            }
        }
    };
    let e = fit_abtf(&args.abtf, order, args.exposure)?;
    e.file.write(&args.out)?;
    println!(
        "wrote {}: HSH order {} ({} terms), {}x{}, exposure {:.4}, {} coefficient(s) clamped to the stored range, in {:.2} s",
        args.out.display(),
        e.file.order,
        e.file.terms(),
        e.file.width,
        e.file.height,
        e.exposure,
        e.clamped,
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lighting::dir_from_angles;

    fn dome(n_rings: usize, per_ring: usize) -> Vec<DVec3> {
        let mut v = vec![DVec3::Z];
        for r in 1..=n_rings {
            let theta = 80.0 * r as f64 / n_rings as f64;
            for k in 0..per_ring {
                let phi = 360.0 * k as f64 / per_ring as f64 + 7.0 * r as f64;
                v.push(dir_from_angles(theta, phi));
            }
        }
        v
    }

    #[test]
    #[allow(clippy::needless_range_loop)] // the Gram matrix by its indices
    fn the_basis_is_orthonormal_on_the_hemisphere() {
        // ∫ H_i H_j dω over the hemisphere = δ_ij (midpoint rule in θ, φ).
        let (nt, np) = (400, 400);
        let mut g = [[0.0f64; 9]; 9];
        let mut b = [0.0; 9];
        for it in 0..nt {
            let theta = (it as f64 + 0.5) / nt as f64 * PI / 2.0;
            for ip in 0..np {
                let phi = (ip as f64 + 0.5) / np as f64 * 2.0 * PI;
                let d = DVec3::new(
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                );
                assert!(basis_into(d, &mut b));
                let dw = theta.sin() * (PI / 2.0 / nt as f64) * (2.0 * PI / np as f64);
                for i in 0..9 {
                    for j in 0..9 {
                        g[i][j] += b[i] * b[j] * dw;
                    }
                }
            }
        }
        for i in 0..9 {
            for j in 0..9 {
                let want = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (g[i][j] - want).abs() < 2e-3,
                    "<H{i}, H{j}> = {} (want {want})",
                    g[i][j]
                );
            }
        }
    }

    #[test]
    fn a_function_in_the_span_is_fitted_exactly() {
        let lights = dome(3, 6);
        let f = HshFitter::new(3, &lights).expect("fitter");
        let truth: Vec<f64> = (0..9).map(|i| 0.3 - 0.07 * i as f64).collect();
        let planes: Vec<Vec<f32>> = lights
            .iter()
            .map(|d| {
                let mut b = [0.0; 9];
                basis_into(*d, &mut b);
                vec![b.iter().zip(&truth).map(|(b, a)| b * a).sum::<f64>() as f32]
            })
            .collect();
        let refs: Vec<&[f32]> = planes.iter().map(|p| p.as_slice()).collect();
        let c = f.fit_planes(&refs, f64::from);
        for (i, (got, want)) in c.iter().zip(&truth).enumerate() {
            assert!(
                (got - want).abs() < 1e-5,
                "coefficient {i}: {got} vs {want}"
            );
        }
        let probe = dir_from_angles(33.0, 123.0);
        let mut b = [0.0; 9];
        basis_into(probe, &mut b);
        let want: f64 = b.iter().zip(&truth).map(|(b, a)| b * a).sum();
        let got = f.eval(&c, probe)[0];
        assert!((got - want).abs() < 1e-5, "at the probe: {got} vs {want}");
    }

    #[test]
    fn too_few_or_degenerate_lights_are_errors() {
        let lights = dome(1, 3); // 4 lights
        assert!(HshFitter::new(2, &lights).is_ok());
        assert!(matches!(
            HshFitter::new(3, &lights),
            Err(HshError::Degenerate {
                n: 4,
                order: 3,
                terms: 9
            })
        ));
        // Ten lights on one ring cannot separate the θ terms.
        let ring: Vec<DVec3> = (0..10)
            .map(|k| dir_from_angles(40.0, 36.0 * k as f64))
            .collect();
        assert!(HshFitter::new(3, &ring).is_err());
        assert!(HshFitter::new(4, &dome(3, 6)).is_err());
        let mut bad = dome(3, 6);
        bad[2] = DVec3::new(f64::NAN, 0.0, 1.0);
        assert!(HshFitter::new(2, &bad).is_err());
        // Below the horizon clamps to it: the same basis as θ = 90°.
        let (mut a, mut b) = ([0.0; 9], [0.0; 9]);
        basis_into(dir_from_angles(120.0, 40.0), &mut a);
        basis_into(dir_from_angles(90.0, 40.0), &mut b);
        for i in 0..9 {
            assert!((a[i] - b[i]).abs() < 1e-7, "term {i}: {} vs {}", a[i], b[i]);
        }
    }
}

#[cfg(test)]
mod rti_tests {
    use super::*;
    use crate::abtf::{AbtfHeader, Metadata, SampleType, write_abtf};
    use crate::lighting::{Situation, SituationTable};

    /// A 6×4 RGB ABTF of 19 dome lights whose values are an order-3 HSH in
    /// display space (plus a pixel that is not), and a mono copy.
    fn write_part(dir: &Path, name: &str, channels: u32) -> (PathBuf, Vec<Situation>) {
        let mut sits = vec![Situation::from_angles(0.0, 0.0)];
        for r in 1..=3 {
            for k in 0..6 {
                sits.push(Situation::from_angles(
                    25.0 * f64::from(r),
                    60.0 * f64::from(k) + 11.0 * f64::from(r),
                ));
            }
        }
        let (w, h) = (6u32, 4u32);
        let planes: Vec<Vec<f32>> = sits
            .iter()
            .map(|s| {
                let mut b = [0.0; 9];
                basis_into(s.dir, &mut b);
                let mut p = Vec::new();
                for y in 0..h {
                    for x in 0..w {
                        for c in 0..channels {
                            // A display value in [0.1, 0.9]: linear radiance
                            // through the inverse sRGB curve.
                            let a = 0.5 + 0.05 * f64::from(x) - 0.03 * f64::from(y)
                                + 0.1 * f64::from(c) * b[1]
                                + 0.08 * b[2]
                                - 0.04 * b[6];
                            let d = a.clamp(0.1, 0.9);
                            p.push(crate::rig::folder::srgb_to_linear(d) as f32);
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
            situations: SituationTable::new(sits.clone()),
            metadata: Metadata::default(),
        };
        let path = dir.join(name);
        write_abtf(&path, header, &planes).expect("write test abtf");
        (path, sits)
    }

    #[test]
    fn an_rti_round_trips_and_reproduces_the_fit_within_quantization() {
        let dir = tempfile::tempdir().expect("temp");
        for channels in [3u32, 1] {
            let (abtf, sits) = write_part(dir.path(), &format!("p{channels}.abtf"), channels);
            let e = fit_abtf(&abtf, 3, Some(1.0)).expect("fit");
            let out = dir.path().join(format!("p{channels}.rti"));
            e.file.write(&out).expect("write");
            let bytes = std::fs::read(&out).expect("read");
            assert!(bytes.starts_with(b"#HSH1.2\n3\n6 4 3\n9 2 1\n"), "header");
            let back = RtiFile::parse(&bytes).expect("parse");
            assert_eq!(
                back, e.file,
                "{channels} channel(s): parsed back differently"
            );
            // Every coefficient within half a byte step of the fit.
            let ch = channels as usize;
            for y in 0..4u32 {
                for x in 0..6u32 {
                    for band in 0..3 {
                        let c = if ch == 1 { 0 } else { band };
                        for i in 0..9 {
                            let want = e.fitted[((y as usize * 6 + x as usize) * ch + c) * 9 + i];
                            let got = back.coefficient(x, 3 - y, band, i);
                            let step = f64::from(back.scale[i]) / 255.0;
                            assert!(
                                (got - want).abs() <= 0.5 * step + 1e-6,
                                "pixel ({x}, {y}) band {band} term {i}: {got} vs {want}"
                            );
                        }
                    }
                }
            }
            // The fitted function is in the span: the file reproduces the
            // display values at the lights within quantization.
            for s in &sits {
                let v = back.eval(2, 1, s.dir);
                let mut b = [0.0; 9];
                basis_into(s.dir, &mut b);
                let bound: f64 = (0..9)
                    .map(|i| 0.5 * f64::from(back.scale[i]) / 255.0 * b[i].abs())
                    .sum();
                let want = (0.5 + 0.1 - 0.03 + 0.08 * b[2] - 0.04 * b[6]).clamp(0.1, 0.9);
                assert!(
                    (v[0] - want).abs() <= bound + 2e-3,
                    "{channels} ch, light θ {:.1} φ {:.1}: {} vs {want} (bound {bound})",
                    s.theta_deg,
                    s.phi_deg,
                    v[0]
                );
            }
        }
    }

    #[test]
    fn malformed_rti_files_are_errors_naming_the_part() {
        let good = RtiFile {
            width: 2,
            height: 1,
            bands: 3,
            order: 2,
            scale: vec![1.0; 4],
            bias: vec![0.0; 4],
            coeffs: vec![7; 2 * 3 * 4],
        };
        let bytes = good.to_bytes();
        assert_eq!(RtiFile::parse(&bytes).expect("good"), good);
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (bytes[..bytes.len() - 1].to_vec(), "data"),
            (b"#HSH1.2\n2\n2 1 3\n4 2 1\n".to_vec(), "type line"),
            (b"#HSH1.2\n3\n2 x 3\n4 2 1\n".to_vec(), "size line"),
            (b"#HSH1.2\n3\n0 1 3\n4 2 1\n".to_vec(), "size line"),
            (b"#HSH1.2\n3\n2 1 3\n5 2 1\n".to_vec(), "terms line"),
            (b"#HSH1.2\n3\n2 1 3\n4 2 2\n".to_vec(), "terms line"),
            (b"#HSH1.2\n3\n2 1".to_vec(), "size line"),
        ];
        for (b, what) in cases {
            let e = RtiFile::parse(&b).expect_err(what).to_string();
            assert!(e.starts_with(what), "{what}: {e}");
        }
    }
}
