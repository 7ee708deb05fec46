//! Offscreen relighting of ABTFs: wgpu on a GPU or a software adapter, with a
//! CPU reference renderer that runs the same math.
//!
//! Why relight at all: an operator understands a defect from a picture of the
//! part lit the way that shows it, next to a good part lit the same way, far
//! better than from a score map. An ABTF holds one image per lighting
//! situation; a light direction that is not a situation is rendered by
//! blending the situations around it with the weights of
//! [`crate::lighting::Grid::weights`] (the one definition of grid
//! interpolation: φ wrap, pole plane, clamps, horizon fade), each looked up
//! bilinearly in (u, v).
//!
//! The pieces:
//!
//! - [`scene`]: meshes (plane, sphere, cylinder, OBJ; UVs and tangents),
//!   cameras (the rig's orthographic top camera, a perspective orbit camera),
//!   lights (directional and point);
//! - [`texture`]: a relightable texture ([`RelightTexture`]): an ABTF's planes
//!   loaded on demand (plain, or warped into another frame and divided by a
//!   gain, for a sample seen in the golden frame), with the pole plane;
//! - [`gpu`]: headless wgpu (one device serves many frames, planes uploaded
//!   once into a texture array, only the ones the scene can reach);
//! - [`cpu`]: the reference renderer (a rasterizer plus the same shading),
//!   used by the tests and as the fallback when there is no adapter;
//! - [`views`]: the comparison views of a compare folder (golden, sample,
//!   signed difference, overlay, defect crop, light sweep);
//! - [`cli`]: the `render` subcommand.
//!
//! [`Renderer`] is the entry point: construct it once (it picks the adapter,
//! or falls back to the CPU with a one-line notice) and render many frames.
//!
//! Units: the world is in millimetres, x to image right, y to image up, z
//! toward the camera (DESIGN.md camera frame); the plane mesh lies in z = 0
//! and covers the ABTF exactly, so the top camera at the ABTF's size maps
//! output pixel (i, j) to ABTF pixel (i, j).

pub mod cli;
pub mod cpu;
pub mod gpu;
pub mod scene;
pub mod shade;
pub mod texture;
pub mod views;

pub use gpu::UploadPolicy;
pub use scene::{Camera, Light, LightSet, Mesh, MeshKind};
pub use texture::RelightTexture;

use std::path::PathBuf;
use std::str::FromStr;

/// Errors of the render module.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{path}: {source}")]
    Abtf {
        path: PathBuf,
        #[source]
        source: crate::abtf::AbtfError,
    },
    #[error("{path}: {message}")]
    Input { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("invalid {what}: {message}")]
    Invalid { what: String, message: String },
    #[error("no GPU adapter for backend {backend}: {message}")]
    NoAdapter { backend: String, message: String },
    #[error("gpu: {0}")]
    Gpu(String),
    #[error("{what} {got} exceeds the limit {limit}")]
    TooLarge { what: String, got: u64, limit: u64 },
    #[error("mesh {path}: {message}")]
    Mesh { path: PathBuf, message: String },
    #[error("compare folder {path}: {message}")]
    Compare { path: PathBuf, message: String },
    #[error("no defect {id} in {path}")]
    NoDefect { id: u32, path: PathBuf },
    #[error("{path}: {message}")]
    Image { path: PathBuf, message: String },
}

impl RenderError {
    pub(crate) fn invalid(what: impl Into<String>, message: impl Into<String>) -> Self {
        RenderError::Invalid {
            what: what.into(),
            message: message.into(),
        }
    }
}

/// Which renderer to use (`--backend`, or the `WGPU_BACKEND` environment
/// variable when the flag is `auto`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// A hardware GPU, then a software adapter (lavapipe, llvmpipe), then the
    /// CPU reference with a notice.
    #[default]
    Auto,
    /// Vulkan only (hardware or lavapipe); an error if there is none.
    Vulkan,
    /// OpenGL / GLES only (hardware or llvmpipe); an error if there is none.
    Gl,
    /// The CPU reference renderer.
    Cpu,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Auto => "auto",
            Backend::Vulkan => "vulkan",
            Backend::Gl => "gl",
            Backend::Cpu => "cpu",
        }
    }

    /// `WGPU_BACKEND` as a [`Backend`] (`vulkan`/`vk`, `gl`/`gles`/`opengl`,
    /// `cpu`); `None` when unset or empty, an error naming the value when
    /// it is something else.
    pub fn from_env() -> Result<Option<Backend>, RenderError> {
        match std::env::var("WGPU_BACKEND") {
            Ok(v) if !v.trim().is_empty() => v
                .parse()
                .map(Some)
                .map_err(|m: String| RenderError::invalid("WGPU_BACKEND", m)),
            _ => Ok(None),
        }
    }

    /// The backend to use: `self` unless it is `Auto`, then `WGPU_BACKEND`.
    pub fn resolve(self) -> Result<Backend, RenderError> {
        match self {
            Backend::Auto => Ok(Backend::from_env()?.unwrap_or(Backend::Auto)),
            b => Ok(b),
        }
    }
}

impl FromStr for Backend {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Backend::Auto),
            "vulkan" | "vk" => Ok(Backend::Vulkan),
            "gl" | "gles" | "opengl" => Ok(Backend::Gl),
            "cpu" => Ok(Backend::Cpu),
            other => Err(format!(
                "unknown backend {other:?} (expected auto, vulkan, gl or cpu)"
            )),
        }
    }
}

/// What a frame holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Output {
    /// 8-bit sRGB, alpha 255 where the mesh covers the pixel (the shader
    /// encodes sRGB itself, so GPU and CPU quantize the same value).
    #[default]
    Srgb8,
    /// Exposed linear radiance as f32 RGBA (alpha = coverage), for
    /// differences between renderings.
    Linear,
}

/// How to render one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSpec {
    pub width: u32,
    pub height: u32,
    pub camera: Camera,
    /// Multiplies the blended radiance before encoding (1 / radiance that
    /// maps to display white).
    pub exposure: f32,
    pub output: Output,
}

impl FrameSpec {
    /// Top camera, sRGB output.
    pub fn top(width: u32, height: u32, exposure: f32) -> Self {
        Self {
            width,
            height,
            camera: Camera::Top,
            exposure,
            output: Output::Srgb8,
        }
    }
}

/// Pixels of a rendered frame (row-major, rows top to bottom).
#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    Srgb8(image::RgbaImage),
    /// RGBA f32 per pixel, `width * height * 4` values.
    Linear(Vec<f32>),
}

/// What it took to render a frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameStats {
    /// Situations (plus the pole plane) the frame's lights can reach.
    pub needed_layers: usize,
    /// Layers resident on the device after this frame (0 on the CPU).
    pub resident_layers: usize,
    /// Layers and bytes uploaded for this frame.
    pub uploaded_layers: usize,
    pub uploaded_bytes: u64,
    /// Seconds spent loading planes from disk (decode, warp).
    pub load_s: f64,
    /// Seconds spent uploading planes to the device.
    pub upload_s: f64,
    /// Seconds from the call to the pixels in memory.
    pub total_s: f64,
    /// Number of tiles the frame was rendered in (1 unless over the device limit).
    pub tiles: usize,
}

/// A rendered frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub pixels: Pixels,
    pub stats: FrameStats,
}

impl Frame {
    /// The frame as 8-bit sRGB (encoding a linear frame on the CPU, with the
    /// shader's encoder).
    pub fn to_rgba8(&self) -> image::RgbaImage {
        match &self.pixels {
            Pixels::Srgb8(img) => img.clone(),
            Pixels::Linear(v) => {
                let mut img = image::RgbaImage::new(self.width, self.height);
                for (px, c) in img.pixels_mut().zip(v.chunks_exact(4)) {
                    *px = image::Rgba([
                        shade::encode_srgb8(c[0]),
                        shade::encode_srgb8(c[1]),
                        shade::encode_srgb8(c[2]),
                        shade::encode_unorm8(c[3]),
                    ]);
                }
                img
            }
        }
    }

    /// The linear values (RGBA f32), if the frame was rendered linear.
    pub fn linear(&self) -> Option<&[f32]> {
        match &self.pixels {
            Pixels::Linear(v) => Some(v),
            Pixels::Srgb8(_) => None,
        }
    }
}

/// The largest output the CPU renderer accepts (pixels), and the GPU
/// renderer after tiling: keeps a typo in `--size` from allocating gigabytes.
pub const MAX_OUTPUT_PIXELS: u64 = 1 << 28;

/// Renders frames with one device (or the CPU). Construct once, render many.
pub struct Renderer {
    inner: RendererInner,
    notice: Option<String>,
}

enum RendererInner {
    Gpu(Box<gpu::GpuRenderer>),
    Cpu(cpu::CpuRenderer),
}

impl Renderer {
    /// A renderer for `backend` (resolved against `WGPU_BACKEND`). `Auto`
    /// falls back to the CPU reference when no adapter exists, printing one
    /// line on stderr (also kept in [`Renderer::notice`]).
    pub fn new(backend: Backend) -> Result<Renderer, RenderError> {
        let backend = backend.resolve()?;
        match backend {
            Backend::Cpu => Ok(Renderer::cpu()),
            Backend::Vulkan | Backend::Gl => Ok(Renderer {
                inner: RendererInner::Gpu(Box::new(gpu::GpuRenderer::new(backend)?)),
                notice: None,
            }),
            Backend::Auto => match gpu::GpuRenderer::new(Backend::Auto) {
                Ok(g) => Ok(Renderer {
                    inner: RendererInner::Gpu(Box::new(g)),
                    notice: None,
                }),
                Err(e) => {
                    let notice = format!(
                        "notice: no GPU or software adapter ({e}); rendering with the CPU reference renderer"
                    );
                    eprintln!("{notice}");
                    Ok(Renderer {
                        inner: RendererInner::Cpu(cpu::CpuRenderer::new()),
                        notice: Some(notice),
                    })
                }
            },
        }
    }

    /// The CPU reference renderer.
    pub fn cpu() -> Renderer {
        Renderer {
            inner: RendererInner::Cpu(cpu::CpuRenderer::new()),
            notice: None,
        }
    }

    /// The fallback notice, when `Auto` fell back to the CPU.
    pub fn notice(&self) -> Option<&str> {
        self.notice.as_deref()
    }

    /// Whether frames are rendered on a wgpu adapter.
    pub fn is_gpu(&self) -> bool {
        matches!(self.inner, RendererInner::Gpu(_))
    }

    /// A short description: the adapter name and backend, or "cpu reference".
    pub fn description(&self) -> String {
        match &self.inner {
            RendererInner::Gpu(g) => g.description(),
            RendererInner::Cpu(_) => "cpu reference renderer".into(),
        }
    }

    /// Render one frame of `mesh` textured with `texture`, lit by `lights`.
    pub fn render(
        &mut self,
        texture: &mut RelightTexture,
        mesh: &Mesh,
        lights: &LightSet,
        spec: &FrameSpec,
    ) -> Result<Frame, RenderError> {
        validate_spec(spec)?;
        lights.validate()?;
        match &mut self.inner {
            RendererInner::Gpu(g) => g.render(texture, mesh, lights, spec),
            RendererInner::Cpu(c) => c.render(texture, mesh, lights, spec),
        }
    }

    /// Upload only what frames need (default) or everything (for comparison
    /// in the benchmarks); a no-op on the CPU.
    pub fn set_upload_policy(&mut self, policy: UploadPolicy) {
        if let RendererInner::Gpu(g) = &mut self.inner {
            g.set_upload_policy(policy);
        }
    }

    /// The wgpu renderer, when frames are rendered on an adapter.
    pub fn gpu_mut(&mut self) -> Option<&mut gpu::GpuRenderer> {
        match &mut self.inner {
            RendererInner::Gpu(g) => Some(g),
            RendererInner::Cpu(_) => None,
        }
    }

    /// Drop the planes of `texture` held on the device (a no-op on the CPU).
    pub fn evict(&mut self, texture: &RelightTexture) {
        if let RendererInner::Gpu(g) = &mut self.inner {
            g.evict(texture.id());
        }
    }
}

fn validate_spec(spec: &FrameSpec) -> Result<(), RenderError> {
    if spec.width == 0 || spec.height == 0 {
        return Err(RenderError::invalid(
            "size",
            format!(
                "{}x{}: width and height must be at least 1",
                spec.width, spec.height
            ),
        ));
    }
    let px = u64::from(spec.width) * u64::from(spec.height);
    if px > MAX_OUTPUT_PIXELS {
        return Err(RenderError::TooLarge {
            what: format!("output {}x{} pixels", spec.width, spec.height),
            got: px,
            limit: MAX_OUTPUT_PIXELS,
        });
    }
    if !spec.exposure.is_finite() || spec.exposure < 0.0 {
        return Err(RenderError::invalid(
            "exposure",
            format!("{}: must be finite and ≥ 0", spec.exposure),
        ));
    }
    spec.camera.validate()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backend_parses() {
        assert_eq!("Vulkan".parse::<Backend>(), Ok(Backend::Vulkan));
        assert_eq!("gles".parse::<Backend>(), Ok(Backend::Gl));
        assert_eq!("cpu".parse::<Backend>(), Ok(Backend::Cpu));
        assert!("metal2".parse::<Backend>().is_err());
    }

    #[test]
    fn spec_validation_names_the_value() {
        let mut s = FrameSpec::top(0, 4, 1.0);
        let e = validate_spec(&s).unwrap_err().to_string();
        assert!(e.contains("0x4"), "{e}");
        s.width = 100_000;
        s.height = 100_000;
        assert!(matches!(
            validate_spec(&s),
            Err(RenderError::TooLarge { .. })
        ));
        let s = FrameSpec::top(4, 4, f32::NAN);
        assert!(validate_spec(&s).is_err());
    }
}
