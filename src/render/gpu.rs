//! Headless wgpu renderer: one device, many frames.
//!
//! Adapter order: Vulkan adapters, a hardware GPU (discrete, integrated,
//! virtual) before a software one (lavapipe); then, only when Vulkan has
//! nothing usable, GL the same way (hardware, then llvmpipe): probing EGL on
//! a headless machine is slow and noisy. [`super::Renderer`] falls back to
//! the CPU reference when none opens.
//!
//! Planes are uploaded once per texture into a `rgba16float` texture array
//! (filterable on every adapter, unlike `r32float`), and only the situations
//! a frame's lights can reach given the normals in view
//! ([`super::cpu::needed_for_frame`]); `remap[situation]` gives the layer.
//! This also keeps the layer count under `max_texture_array_layers` (often
//! 256, while a 480- or 720-situation ABTF would not fit whole). A later
//! frame that needs more adds layers while there is room, else the array is
//! rebuilt with that frame's set.
//!
//! The lighting table goes to the shader as one storage buffer of u32
//! words ([`table_words`]): a 4-word header (mode, then the offsets of the
//! grid axes or of the triangulation), then either the grid's θ and φ axes
//! (f32 bits) or the words of
//! [`crate::lighting::Triangulation::gpu_words`] (vertices, merged members,
//! triangles, hull, bucket grid), so scattered tables relight on the GPU
//! with the same lookup as the CPU.
//!
//! Outputs larger than the device's texture limit are rendered in tiles
//! (the clip-space matrix is re-targeted per tile, so pixel centres land
//! exactly where one big frame would put them). Readback rows are padded to
//! 256 bytes and stripped; every wait has a timeout and device errors are
//! captured and returned, never a panic.

use super::cpu::{needed_for_frame, offset_of};
use super::scene::{Light, Mesh, Vertex};
use super::texture::RelightTexture;
use super::{Backend, Frame, FrameSpec, FrameStats, LightSet, Output, Pixels, RenderError};
use crate::lighting::{Interpolation, SituationTable};
use glam::Mat4;
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use wgpu::util::DeviceExt;

const SHADER: &str = include_str!("../../shaders/relight.wgsl");
const MISSING: u32 = u32::MAX;
/// Bytes one texel of the plane array takes (rgba16float).
const TEXEL_BYTES: u64 = 8;
/// The plane array stays under this size when it is grown beyond one
/// frame's needs.
const ARRAY_BUDGET_BYTES: u64 = 256 << 20;
/// Largest tile side: bounds the readback buffer (2048² × 16 B = 64 MiB).
const MAX_TILE: u32 = 2048;
const WAIT: Duration = Duration::from_secs(120);

/// What to upload per frame (benchmarks compare the two).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UploadPolicy {
    /// Only the situations the frame can reach (default).
    #[default]
    NeededOnly,
    /// Every situation and the pole plane (fails when they exceed the layer limit).
    All,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct FrameUniform {
    clip_from_world: [[f32; 4]; 4],
    exposure: f32,
    n_lights: u32,
    n_theta: u32,
    n_phi: u32,
    az_cos: f32,
    az_sin: f32,
    pole_layer: u32,
    encode_srgb: u32,
}

#[repr(C)]
#[derive(Debug, Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GpuLight {
    pos: [f32; 4],
    params: [f32; 4],
}

struct Resident {
    texture: wgpu::Texture,
    view: wgpu::TextureView,
    capacity: u32,
    layer_of: HashMap<usize, u32>,
    pole_layer: Option<u32>,
    /// The lighting table ([`table_words`]).
    table: wgpu::Buffer,
}

/// Words of the header of the table buffer: mode (0 grid, 1 scattered),
/// offset of the θ axis, offset of the φ axis, offset of the triangulation.
const TABLE_HEADER_WORDS: u32 = 4;

/// The lighting table as the shader reads it (see the module docs).
pub fn table_words(table: &SituationTable) -> Vec<u32> {
    match table.interpolation() {
        Some(Interpolation::Grid(g)) => {
            let nt = g.thetas_deg.len() as u32;
            let mut w = vec![0, TABLE_HEADER_WORDS, TABLE_HEADER_WORDS + nt, 0];
            w.extend(g.thetas_deg.iter().map(|&t| (t as f32).to_bits()));
            w.extend(g.phis_deg.iter().map(|&p| (p as f32).to_bits()));
            w
        }
        Some(Interpolation::Scattered(t)) => {
            let mut w = vec![1, 0, 0, TABLE_HEADER_WORDS];
            w.extend(t.gpu_words(TABLE_HEADER_WORDS));
            w
        }
        // A texture always has an interpolation; an empty grid is harmless.
        None => vec![0, TABLE_HEADER_WORDS, TABLE_HEADER_WORDS, 0],
    }
}

impl Resident {
    fn used(&self) -> u32 {
        self.layer_of.len() as u32 + u32::from(self.pole_layer.is_some())
    }
}

struct GpuMesh {
    vertices: wgpu::Buffer,
    indices: wgpu::Buffer,
    count: u32,
}

struct Targets {
    width: u32,
    height: u32,
    srgb: wgpu::Texture,
    linear: wgpu::Texture,
    depth: wgpu::Texture,
}

/// The wgpu renderer (see the module docs).
pub struct GpuRenderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    layout: wgpu::BindGroupLayout,
    pipeline_srgb: wgpu::RenderPipeline,
    pipeline_linear: wgpu::RenderPipeline,
    sampler: wgpu::Sampler,
    textures: HashMap<u64, Resident>,
    meshes: HashMap<u64, GpuMesh>,
    targets: Option<Targets>,
    errors: Arc<Mutex<Vec<String>>>,
    policy: UploadPolicy,
    /// Test hook: a smaller tile limit than the device's.
    tile_limit: Option<u32>,
    /// The last frame's needed set and what it was computed for (frames of
    /// an unchanged scene skip the CPU pass).
    last_needed: Option<(String, Vec<usize>, bool)>,
    /// Rgba32Float where renderable, else Rgba16Float (GLES on llvmpipe).
    linear_format: wgpu::TextureFormat,
}

fn rank(info: &wgpu::AdapterInfo) -> (u8, u8) {
    let kind = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    };
    let api = match info.backend {
        wgpu::Backend::Vulkan => 0,
        wgpu::Backend::Gl => 1,
        _ => 2,
    };
    (kind, api)
}

impl GpuRenderer {
    /// Open the best adapter for `backend` (`Auto`: Vulkan or GL; `Cpu` is
    /// not a wgpu backend and is refused here).
    pub fn new(backend: Backend) -> Result<Self, RenderError> {
        let backends = match backend {
            Backend::Vulkan => wgpu::Backends::VULKAN,
            Backend::Gl => wgpu::Backends::GL,
            Backend::Auto => wgpu::Backends::VULKAN | wgpu::Backends::GL,
            Backend::Cpu => {
                return Err(RenderError::NoAdapter {
                    backend: "cpu".into(),
                    message: "the CPU renderer is not a wgpu adapter".into(),
                });
            }
        };
        // Vulkan first, GL only when Vulkan has nothing usable: probing GL
        // (EGL) on a headless machine is slow and noisy.
        let passes: &[wgpu::Backends] = if backends == (wgpu::Backends::VULKAN | wgpu::Backends::GL)
        {
            &[wgpu::Backends::VULKAN, wgpu::Backends::GL]
        } else {
            std::slice::from_ref(&backends)
        };
        let mut why = Vec::new();
        for &pass in passes {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = pass;
            desc.flags = wgpu::InstanceFlags::default().with_env();
            let instance = wgpu::Instance::new(desc);
            let mut adapters = pollster::block_on(instance.enumerate_adapters(pass));
            adapters.sort_by_key(|a| rank(&a.get_info()));
            for adapter in adapters {
                let info = adapter.get_info();
                let down = adapter.get_downlevel_capabilities();
                if !down.flags.contains(wgpu::DownlevelFlags::FRAGMENT_STORAGE) {
                    why.push(format!(
                        "{} ({:?}): no storage buffers in fragment shaders",
                        info.name, info.backend
                    ));
                    continue;
                }
                match Self::with_adapter(&adapter) {
                    Ok(r) => return Ok(r),
                    Err(e) => why.push(format!("{} ({:?}): {e}", info.name, info.backend)),
                }
            }
        }
        Err(RenderError::NoAdapter {
            backend: backend.name().into(),
            message: if why.is_empty() {
                "none found".into()
            } else {
                why.join("; ")
            },
        })
    }

    fn with_adapter(adapter: &wgpu::Adapter) -> Result<Self, RenderError> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("abtf-inspect relight"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| RenderError::Gpu(e.to_string()))?;
        let errors: Arc<Mutex<Vec<String>>> = Arc::default();
        {
            let errors = errors.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                if let Ok(mut v) = errors.lock() {
                    v.push(e.to_string());
                }
            }));
        }
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("relight.wgsl"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let storage = |binding| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::FRAGMENT,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only: true },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("relight"),
            entries: &[
                wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                    count: None,
                },
                storage(1),
                storage(2),
                storage(4),
                wgpu::BindGroupLayoutEntry {
                    binding: 5,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: true },
                        view_dimension: wgpu::TextureViewDimension::D2Array,
                        multisampled: false,
                    },
                    count: None,
                },
                wgpu::BindGroupLayoutEntry {
                    binding: 6,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Sampler(wgpu::SamplerBindingType::Filtering),
                    count: None,
                },
            ],
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("relight"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x4, 3 => Float32x2];
        let make = |format: wgpu::TextureFormat| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("relight"),
                layout: Some(&pl),
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[Some(wgpu::VertexBufferLayout {
                        array_stride: std::mem::size_of::<Vertex>() as u64,
                        step_mode: wgpu::VertexStepMode::Vertex,
                        attributes: &attrs,
                    })],
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    cull_mode: None,
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: wgpu::TextureFormat::Depth32Float,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &module,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let pipeline_srgb = make(wgpu::TextureFormat::Rgba8Unorm);
        let linear_format = if adapter
            .get_texture_format_features(wgpu::TextureFormat::Rgba32Float)
            .allowed_usages
            .contains(wgpu::TextureUsages::RENDER_ATTACHMENT)
        {
            wgpu::TextureFormat::Rgba32Float
        } else {
            wgpu::TextureFormat::Rgba16Float
        };
        let pipeline_linear = make(linear_format);
        let sampler = device.create_sampler(&wgpu::SamplerDescriptor {
            label: Some("planes"),
            address_mode_u: wgpu::AddressMode::ClampToEdge,
            address_mode_v: wgpu::AddressMode::ClampToEdge,
            address_mode_w: wgpu::AddressMode::ClampToEdge,
            mag_filter: wgpu::FilterMode::Linear,
            min_filter: wgpu::FilterMode::Linear,
            mipmap_filter: wgpu::MipmapFilterMode::Nearest,
            ..Default::default()
        });
        let r = GpuRenderer {
            device,
            queue,
            info,
            limits,
            layout,
            pipeline_srgb,
            pipeline_linear,
            sampler,
            textures: HashMap::new(),
            meshes: HashMap::new(),
            targets: None,
            errors,
            policy: UploadPolicy::NeededOnly,
            tile_limit: None,
            last_needed: None,
            linear_format,
        };
        r.check_errors()?;
        Ok(r)
    }

    /// Adapter name, backend and type.
    pub fn description(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.backend, self.info.device_type
        )
    }

    /// The adapter's info.
    pub fn adapter_info(&self) -> &wgpu::AdapterInfo {
        &self.info
    }

    /// The device limits in force.
    pub fn limits(&self) -> &wgpu::Limits {
        &self.limits
    }

    pub fn set_upload_policy(&mut self, policy: UploadPolicy) {
        self.policy = policy;
    }

    /// Render tiles of at most `side` pixels (tests of the tiling path).
    pub fn set_tile_limit(&mut self, side: Option<u32>) {
        self.tile_limit = side.map(|s| s.max(1));
    }

    /// Forget a texture's planes on the device.
    pub fn evict(&mut self, texture_id: u64) {
        self.textures.remove(&texture_id);
    }

    fn check_errors(&self) -> Result<(), RenderError> {
        let mut v = self
            .errors
            .lock()
            .map_err(|_| RenderError::Gpu("error log poisoned".into()))?;
        if v.is_empty() {
            Ok(())
        } else {
            let msg = v.join("; ");
            v.clear();
            Err(RenderError::Gpu(msg))
        }
    }

    /// Make the frame's situations resident; returns (uploaded layers, bytes, seconds).
    fn make_resident(
        &mut self,
        texture: &mut RelightTexture,
        needed: &[usize],
        pole: bool,
    ) -> Result<(usize, u64, f64), RenderError> {
        let (w, h) = (texture.width(), texture.height());
        let max_dim = self.limits.max_texture_dimension_2d;
        if w > max_dim || h > max_dim {
            return Err(RenderError::TooLarge {
                what: format!("ABTF {w}x{h} ({}) side", texture.label().display()),
                got: u64::from(w.max(h)),
                limit: u64::from(max_dim),
            });
        }
        let count = needed.len() + usize::from(pole);
        let max_layers = self.limits.max_texture_array_layers;
        if count as u64 > u64::from(max_layers) {
            return Err(RenderError::TooLarge {
                what: format!(
                    "situations this frame needs from {} (layers)",
                    texture.label().display()
                ),
                got: count as u64,
                limit: u64::from(max_layers),
            });
        }
        let id = texture.id();
        let missing = |r: &Resident| -> (Vec<usize>, bool) {
            (
                needed
                    .iter()
                    .copied()
                    .filter(|k| !r.layer_of.contains_key(k))
                    .collect(),
                pole && r.pole_layer.is_none(),
            )
        };
        let rebuild = match self.textures.get(&id) {
            None => true,
            Some(r) => {
                let (m, p) = missing(r);
                r.used() as usize + m.len() + usize::from(p) > r.capacity as usize
            }
        };
        let layer_bytes = u64::from(w) * u64::from(h) * TEXEL_BYTES;
        if rebuild {
            self.textures.remove(&id);
            let total = texture.situation_count() as u64 + 1;
            let budget = (ARRAY_BUDGET_BYTES / layer_bytes.max(1)).max(count as u64);
            // At least 2 layers: a 1-layer array would be a plain 2D view on some backends.
            let capacity = total
                .min(budget)
                .min(u64::from(max_layers))
                .max(count as u64)
                .max(2) as u32;
            let capacity = capacity.min(max_layers.max(1));
            let tex = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("abtf planes"),
                size: wgpu::Extent3d {
                    width: w,
                    height: h,
                    depth_or_array_layers: capacity,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba16Float,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let view = tex.create_view(&wgpu::TextureViewDescriptor {
                dimension: Some(wgpu::TextureViewDimension::D2Array),
                ..Default::default()
            });
            let table = self
                .device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("lighting table"),
                    contents: bytemuck::cast_slice(&table_words(texture.table())),
                    usage: wgpu::BufferUsages::STORAGE,
                });
            self.textures.insert(
                id,
                Resident {
                    texture: tex,
                    view,
                    capacity,
                    layer_of: HashMap::new(),
                    pole_layer: None,
                    table,
                },
            );
        }
        let Some(res) = self.textures.get_mut(&id) else {
            return Err(RenderError::Gpu("resident texture vanished".into()));
        };
        let (todo, todo_pole) = missing(res);
        let t = Instant::now();
        let mut layers = 0usize;
        let upload = |queue: &wgpu::Queue, tex: &wgpu::Texture, layer: u32, plane: &[f32]| {
            let texels: Vec<[half::f16; 4]> = plane
                .par_chunks_exact(3)
                .map(|c| {
                    [
                        half::f16::from_f32(c[0]),
                        half::f16::from_f32(c[1]),
                        half::f16::from_f32(c[2]),
                        half::f16::ONE,
                    ]
                })
                .collect();
            queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: tex,
                    mip_level: 0,
                    origin: wgpu::Origin3d {
                        x: 0,
                        y: 0,
                        z: layer,
                    },
                    aspect: wgpu::TextureAspect::All,
                },
                bytemuck::cast_slice(&texels),
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(w * TEXEL_BYTES as u32),
                    rows_per_image: Some(h),
                },
                wgpu::Extent3d {
                    width: w,
                    height: h,
                    depth_or_array_layers: 1,
                },
            );
        };
        for k in todo {
            let plane = texture.plane(k)?;
            let layer = res.used();
            upload(&self.queue, &res.texture, layer, &plane);
            res.layer_of.insert(k, layer);
            layers += 1;
        }
        if todo_pole {
            let plane = texture.pole_plane()?;
            let layer = res.used();
            upload(&self.queue, &res.texture, layer, &plane);
            res.pole_layer = Some(layer);
            layers += 1;
        }
        Ok((
            layers,
            layers as u64 * layer_bytes,
            t.elapsed().as_secs_f64(),
        ))
    }

    fn gpu_mesh(&mut self, mesh: &Mesh) -> Result<&GpuMesh, RenderError> {
        if mesh.vertices.is_empty() || mesh.indices.is_empty() {
            return Err(RenderError::Mesh {
                path: mesh.name().into(),
                message: "no triangles".into(),
            });
        }
        if let Some(&bad) = mesh
            .indices
            .iter()
            .find(|&&i| i as usize >= mesh.vertices.len())
        {
            return Err(RenderError::Mesh {
                path: mesh.name().into(),
                message: format!(
                    "index {bad} out of range ({} vertices)",
                    mesh.vertices.len()
                ),
            });
        }
        let device = &self.device;
        Ok(self.meshes.entry(mesh.id()).or_insert_with(|| GpuMesh {
            vertices: device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("vertices"),
                contents: bytemuck::cast_slice(&mesh.vertices),
                usage: wgpu::BufferUsages::VERTEX,
            }),
            indices: device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("indices"),
                contents: bytemuck::cast_slice(&mesh.indices),
                usage: wgpu::BufferUsages::INDEX,
            }),
            count: (mesh.indices.len() / 3 * 3) as u32,
        }))
    }

    fn targets(&mut self, width: u32, height: u32) -> &Targets {
        let stale = self
            .targets
            .as_ref()
            .is_none_or(|t| t.width != width || t.height != height);
        if stale {
            let make = |format, usage| {
                self.device.create_texture(&wgpu::TextureDescriptor {
                    label: Some("target"),
                    size: wgpu::Extent3d {
                        width,
                        height,
                        depth_or_array_layers: 1,
                    },
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage,
                    view_formats: &[],
                })
            };
            let color = wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC;
            self.targets = Some(Targets {
                width,
                height,
                srgb: make(wgpu::TextureFormat::Rgba8Unorm, color),
                linear: make(self.linear_format, color),
                depth: make(
                    wgpu::TextureFormat::Depth32Float,
                    wgpu::TextureUsages::RENDER_ATTACHMENT,
                ),
            });
        }
        self.targets.as_ref().expect("targets were just created")
    }

    pub fn render(
        &mut self,
        texture: &mut RelightTexture,
        mesh: &Mesh,
        lights: &LightSet,
        spec: &FrameSpec,
    ) -> Result<Frame, RenderError> {
        let t0 = Instant::now();
        let (w, h) = (spec.width, spec.height);
        let clip = spec
            .camera
            .clip_from_world(mesh.bounds(), w as f32 / h as f32);
        let offset = offset_of(texture);
        // The clone shares the triangulation; the texture is borrowed
        // mutably below to load planes.
        let table = texture.table().clone();
        let interp = table.interpolation().ok_or_else(|| RenderError::Input {
            path: texture.label().to_path_buf(),
            message: "no situations to interpolate".into(),
        })?;
        let (n_theta, n_phi, has_pole) = match interp {
            Interpolation::Grid(g) => (g.n_theta() as u32, g.n_phi() as u32, true),
            Interpolation::Scattered(_) => (0, 0, false),
        };
        let (needed, pole) = match self.policy {
            UploadPolicy::NeededOnly => {
                let key = format!(
                    "{} {} {w}x{h} {:?} {:?} {offset:?}",
                    mesh.id(),
                    texture.id(),
                    spec.camera,
                    lights.lights
                );
                match &self.last_needed {
                    Some((k, n, p)) if *k == key => (n.clone(), *p),
                    _ => {
                        let (n, p) =
                            needed_for_frame(mesh, clip, w, h, interp, &lights.lights, offset);
                        self.last_needed = Some((key, n.clone(), p));
                        (n, p)
                    }
                }
            }
            UploadPolicy::All => ((0..table.len()).collect(), has_pole),
        };
        let load_before = texture.load_seconds();
        let (uploaded_layers, uploaded_bytes, upload_s) =
            self.make_resident(texture, &needed, pole)?;
        let load_s = texture.load_seconds() - load_before;
        self.gpu_mesh(mesh)?;

        let res = self
            .textures
            .get(&texture.id())
            .ok_or_else(|| RenderError::Gpu("resident texture vanished".into()))?;
        let mut remap = vec![MISSING; table.len().max(1)];
        for (&k, &l) in &res.layer_of {
            if let Some(slot) = remap.get_mut(k) {
                *slot = l;
            }
        }
        let mut gl: Vec<GpuLight> = lights
            .lights
            .iter()
            .map(|l| match *l {
                Light::Directional {
                    theta_deg,
                    phi_deg,
                    intensity,
                } => {
                    let d = crate::lighting::dir_from_angles(theta_deg, phi_deg).as_vec3();
                    GpuLight {
                        pos: [d.x, d.y, d.z, 0.0],
                        params: [intensity, 0.0, 0.0, 0.0],
                    }
                }
                Light::Point {
                    position_mm,
                    intensity,
                    reference_mm,
                } => GpuLight {
                    pos: [position_mm[0], position_mm[1], position_mm[2], 1.0],
                    params: [intensity, reference_mm * reference_mm, 0.0, 0.0],
                },
            })
            .collect();
        let n_lights = gl.len() as u32;
        if gl.is_empty() {
            gl.push(GpuLight {
                pos: [0.0; 4],
                params: [0.0; 4],
            });
        }
        let light_buf = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("lights"),
                contents: bytemuck::cast_slice(&gl),
                usage: wgpu::BufferUsages::STORAGE,
            });
        let remap_buf = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("remap"),
                contents: bytemuck::cast_slice(&remap),
                usage: wgpu::BufferUsages::STORAGE,
            });
        let base = FrameUniform {
            clip_from_world: Mat4::IDENTITY.to_cols_array_2d(),
            exposure: spec.exposure,
            n_lights,
            n_theta,
            n_phi,
            az_cos: offset.0,
            az_sin: offset.1,
            pole_layer: res.pole_layer.unwrap_or(MISSING),
            encode_srgb: u32::from(spec.output == Output::Srgb8),
        };

        // Tiles.
        let limit = self
            .tile_limit
            .unwrap_or(u32::MAX)
            .min(self.limits.max_texture_dimension_2d.clamp(1, MAX_TILE))
            .max(1);
        let (nx, ny) = (w.div_ceil(limit), h.div_ceil(limit));
        let (tw, th) = (w.div_ceil(nx), h.div_ceil(ny));
        let linear_bpp: u32 = if self.linear_format == wgpu::TextureFormat::Rgba32Float {
            16
        } else {
            8
        };
        let bpp: u32 = if spec.output == Output::Srgb8 {
            4
        } else {
            linear_bpp
        };
        let mut out_bytes = vec![0u8; w as usize * h as usize * bpp as usize];
        for ty in 0..ny {
            for tx in 0..nx {
                let (x0, y0) = (tx * tw, ty * th);
                let (cw, ch) = ((w - x0).min(tw), (h - y0).min(th));
                let tile = tile_matrix(w, h, x0, y0, cw, ch) * clip;
                let uniform = FrameUniform {
                    clip_from_world: tile.to_cols_array_2d(),
                    ..base
                };
                let bytes = self.draw_tile(
                    texture.id(),
                    mesh.id(),
                    &uniform,
                    &light_buf,
                    &remap_buf,
                    cw,
                    ch,
                    spec.output,
                )?;
                let row = (cw * bpp) as usize;
                for r in 0..ch as usize {
                    let dst = ((y0 as usize + r) * w as usize + x0 as usize) * bpp as usize;
                    out_bytes[dst..dst + row].copy_from_slice(&bytes[r * row..(r + 1) * row]);
                }
            }
        }
        let pixels = match spec.output {
            Output::Srgb8 => Pixels::Srgb8(
                image::RgbaImage::from_raw(w, h, out_bytes)
                    .ok_or_else(|| RenderError::Gpu("readback size mismatch".into()))?,
            ),
            Output::Linear => {
                let mut v: Vec<f32> = if linear_bpp == 16 {
                    bytemuck::pod_collect_to_vec(&out_bytes)
                } else {
                    let h16: Vec<half::f16> = bytemuck::pod_collect_to_vec(&out_bytes);
                    h16.iter().map(|x| x.to_f32()).collect()
                };
                for x in &mut v {
                    if !x.is_finite() {
                        *x = 0.0;
                    }
                }
                Pixels::Linear(v)
            }
        };
        let resident = self
            .textures
            .get(&texture.id())
            .map_or(0, |r| r.used() as usize);
        Ok(Frame {
            width: w,
            height: h,
            pixels,
            stats: FrameStats {
                needed_layers: needed.len() + usize::from(pole),
                resident_layers: resident,
                uploaded_layers,
                uploaded_bytes,
                load_s,
                upload_s,
                total_s: t0.elapsed().as_secs_f64(),
                tiles: (nx * ny) as usize,
            },
        })
    }

    /// Draw one tile and read it back, rows unpadded.
    #[allow(clippy::too_many_arguments, reason = "one draw's inputs")]
    fn draw_tile(
        &mut self,
        texture_id: u64,
        mesh_id: u64,
        uniform: &FrameUniform,
        lights: &wgpu::Buffer,
        remap: &wgpu::Buffer,
        w: u32,
        h: u32,
        output: Output,
    ) -> Result<Vec<u8>, RenderError> {
        self.targets(w, h);
        let (Some(targets), Some(res), Some(gm)) = (
            self.targets.as_ref(),
            self.textures.get(&texture_id),
            self.meshes.get(&mesh_id),
        ) else {
            return Err(RenderError::Gpu("render resources missing".into()));
        };
        let ubuf = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("frame"),
                contents: bytemuck::bytes_of(uniform),
                usage: wgpu::BufferUsages::UNIFORM,
            });
        let bind = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("relight"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: ubuf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: lights.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: res.table.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: remap.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 5,
                    resource: wgpu::BindingResource::TextureView(&res.view),
                },
                wgpu::BindGroupEntry {
                    binding: 6,
                    resource: wgpu::BindingResource::Sampler(&self.sampler),
                },
            ],
        });
        let (color, pipeline, bpp) = match output {
            Output::Srgb8 => (&targets.srgb, &self.pipeline_srgb, 4u32),
            Output::Linear => (
                &targets.linear,
                &self.pipeline_linear,
                if self.linear_format == wgpu::TextureFormat::Rgba32Float {
                    16u32
                } else {
                    8
                },
            ),
        };
        let color_view = color.create_view(&Default::default());
        let depth_view = targets.depth.create_view(&Default::default());
        let unpadded = w * bpp;
        let padded = unpadded.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: u64::from(padded) * u64::from(h),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("relight"),
            });
        {
            let mut pass = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("relight"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: &color_view,
                    depth_slice: None,
                    resolve_target: None,
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                        store: wgpu::StoreOp::Store,
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations {
                        load: wgpu::LoadOp::Clear(1.0),
                        store: wgpu::StoreOp::Discard,
                    }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.set_vertex_buffer(0, gm.vertices.slice(..));
            pass.set_index_buffer(gm.indices.slice(..), wgpu::IndexFormat::Uint32);
            pass.draw_indexed(0..gm.count, 0, 0..1);
        }
        enc.copy_texture_to_buffer(
            wgpu::TexelCopyTextureInfo {
                texture: color,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            wgpu::TexelCopyBufferInfo {
                buffer: &readback,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(padded),
                    rows_per_image: Some(h),
                },
            },
            wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
        );
        let index = self.queue.submit([enc.finish()]);
        let (tx, rx) = std::sync::mpsc::channel();
        readback.map_async(wgpu::MapMode::Read, .., move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: Some(index),
                timeout: Some(WAIT),
            })
            .map_err(|e| RenderError::Gpu(format!("waiting for the frame: {e}")))?;
        self.check_errors()?;
        match rx.recv_timeout(WAIT) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(RenderError::Gpu(format!("mapping the readback: {e}"))),
            Err(_) => return Err(RenderError::Gpu("readback map timed out".into())),
        }
        let mut out = vec![0u8; unpadded as usize * h as usize];
        {
            let view = readback
                .get_mapped_range(..)
                .map_err(|e| RenderError::Gpu(format!("readback: {e}")))?;
            for r in 0..h as usize {
                let src = r * padded as usize;
                out[r * unpadded as usize..(r + 1) * unpadded as usize]
                    .copy_from_slice(&view[src..src + unpadded as usize]);
            }
        }
        readback.unmap();
        Ok(out)
    }
}

/// clip_tile_from_clip for the tile (x0, y0, tw, th) of a w × h frame: maps
/// the tile's part of NDC onto the whole of NDC, so tile pixel centres are
/// the frame's pixel centres.
pub fn tile_matrix(w: u32, h: u32, x0: u32, y0: u32, tw: u32, th: u32) -> Mat4 {
    if (x0, y0, tw, th) == (0, 0, w, h) {
        return Mat4::IDENTITY;
    }
    let (w, h) = (w as f32, h as f32);
    let (x0, y0, tw, th) = (x0 as f32, y0 as f32, tw as f32, th as f32);
    let sx = w / tw;
    let sy = h / th;
    // Tile centre in NDC (y up: pixel row y0 is NDC 1 − 2·y0/h).
    let cx = (2.0 * x0 + tw) / w - 1.0;
    let cy = 1.0 - (2.0 * y0 + th) / h;
    Mat4::from_cols(
        glam::Vec4::new(sx, 0.0, 0.0, 0.0),
        glam::Vec4::new(0.0, sy, 0.0, 0.0),
        glam::Vec4::new(0.0, 0.0, 1.0, 0.0),
        glam::Vec4::new(-sx * cx, -sy * cy, 0.0, 1.0),
    )
}
