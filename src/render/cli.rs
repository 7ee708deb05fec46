//! `abtf-inspect render`: relight one ABTF, or render a compare folder's
//! comparison views (DESIGN.md "Command line").
//!
//! ```text
//! abtf-inspect render FILE --light THETA,PHI --out view.png
//!     [--mesh plane|sphere|cylinder|X.obj] [--size WxH] [--camera top|orbit:AZ,EL[,DIST]]
//!     [--light THETA,PHI[,I] | point:X,Y,Z[,I]]... [--exposure auto|K] [--backend auto|vulkan|gl|cpu]
//! abtf-inspect render [SAMPLE.abtf] --compare DIR --view golden|sample|side|difference|overlay|sweep|defect:ID
//!     --out view.png|sweep.gif [--golden G] [--frames N] ...
//! ```
//!
//! FILE may be a golden model folder (its mean is rendered). With
//! `--compare`, FILE (optional) overrides the sample the summary names.
//! Without `--light` a single light from (45°, 0°) is used, or for a compare
//! view the light of the worst defect. A sweep keeps θ of the first light
//! and turns φ all round; it writes a GIF when `--out` ends in `.gif`, else
//! numbered PNGs beside `--out`.

use super::scene::{Camera, Light, LightSet, Mesh, MeshKind};
use super::texture::RelightTexture;
use super::views::{
    Comparison, SweepKind, ViewOptions, auto_exposure, describe_lights, probe_exposure, write_gif,
};
use super::{Backend, FrameSpec, Output, Renderer};
use anyhow::{Context, Result, anyhow, bail};
use std::path::{Path, PathBuf};

/// Arguments of `abtf-inspect render`.
#[derive(clap::Args, Debug, Clone)]
pub struct RenderArgs {
    /// ABTF file or golden model folder (with --compare: the sample ABTF, optional).
    pub file: Option<PathBuf>,
    /// Light: THETA,PHI[,INTENSITY] (directional, degrees) or point:X,Y,Z[,I] (mm); repeatable.
    #[arg(long = "light")]
    pub lights: Vec<String>,
    /// Output image (PNG; for --view sweep a .gif, or a PNG name to number).
    #[arg(long)]
    pub out: PathBuf,
    /// plane, sphere, cylinder or an OBJ file with texture coordinates.
    #[arg(long, default_value = "plane")]
    pub mesh: String,
    /// Output size WxH (default: the ABTF's size).
    #[arg(long)]
    pub size: Option<String>,
    /// top (the rig camera) or orbit:AZ,EL[,DIST_MM].
    #[arg(long, default_value = "top")]
    pub camera: String,
    /// auto, or a factor K on the automatic exposure (2 = one stop
    /// brighter, 0.5 one darker). Automatic: the golden (or the file's)
    /// view under the same lights, its 99th percentile at 0.8 and its
    /// median at sRGB grey 118-149 (docs/report.md).
    #[arg(long, default_value = "auto")]
    pub exposure: String,
    /// Replace --out even when it is not a regular file (a device node, a
    /// FIFO, a folder).
    #[arg(long)]
    pub force: bool,
    /// auto, vulkan, gl or cpu (auto also reads WGPU_BACKEND).
    #[arg(long, default_value = "auto")]
    pub backend: String,
    /// Comparison view: golden, sample, side, difference, overlay, sweep or defect:ID (needs --compare).
    #[arg(long)]
    pub view: Option<String>,
    /// A compare --out folder.
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// Golden model folder (default: the one summary.json names).
    #[arg(long)]
    pub golden: Option<PathBuf>,
    /// Frames of a sweep.
    #[arg(long, default_value_t = 36)]
    pub frames: usize,
    /// What a sweep shows: golden, sample, side or difference.
    #[arg(long, default_value = "side")]
    pub sweep_view: String,
    /// Print what the frame took (layers, bytes, times) on stderr.
    #[arg(long)]
    pub stats: bool,
}

fn parse_size(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| anyhow!("--size {s:?}: expected WxH, e.g. 512x512"))?;
    let p = |v: &str| -> Result<u32> {
        v.trim()
            .parse::<u32>()
            .ok()
            .filter(|&n| n > 0)
            .ok_or_else(|| anyhow!("--size {s:?}: {v:?} is not a positive integer"))
    };
    Ok((p(w)?, p(h)?))
}

fn parse_lights(args: &RenderArgs) -> Result<Option<LightSet>> {
    if args.lights.is_empty() {
        return Ok(None);
    }
    let lights = args
        .lights
        .iter()
        .map(|s| s.parse::<Light>().map_err(|m| anyhow!("--light: {m}")))
        .collect::<Result<Vec<_>>>()?;
    // A directional light below a flat part's horizon lights nothing (on a
    // sphere or cylinder it still reaches the sides).
    let flat = matches!(args.mesh.parse::<MeshKind>(), Ok(MeshKind::Plane));
    for (s, l) in args.lights.iter().zip(&lights).filter(|_| flat) {
        if let Light::Directional { theta_deg, .. } = l
            && !(0.0..=90.0).contains(theta_deg)
        {
            bail!(
                "--light {s}: θ {theta_deg}° is outside 0-90° (0 = along the normal, 90 = grazing); on the flat part a light below its horizon lights nothing"
            );
        }
    }
    Ok(Some(LightSet::new(lights)))
}

fn parse_exposure(s: &str) -> Result<Option<f32>> {
    if s.trim() == "auto" {
        return Ok(None);
    }
    let e: f32 = s
        .trim()
        .parse()
        .map_err(|_| anyhow!("--exposure {s:?}: expected auto or a number"))?;
    if !e.is_finite() || e < 0.0 {
        bail!("--exposure {s:?}: must be finite and ≥ 0");
    }
    Ok(Some(e))
}

fn write_png(img: &image::RgbaImage, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    img.save_with_format(path, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", path.display()))
}

/// Run `abtf-inspect render`.
pub fn run(args: &RenderArgs) -> Result<()> {
    // The output rule of every command: a regular file (or none) is
    // replaced, anything else only with --force; a link writes its target.
    let o = crate::fsutil::check_output(
        &args.out,
        crate::fsutil::OutputKind::File,
        args.force,
        &|_| Ok(()),
    )?;
    if let Some(note) = &o.note {
        eprintln!("note: {note}");
    }
    let mut resolved = args.clone();
    resolved.out = o.path;
    run_checked(&resolved)
}

fn run_checked(args: &RenderArgs) -> Result<()> {
    let backend: Backend = args
        .backend
        .parse()
        .map_err(|m: String| anyhow!("--backend: {m}"))?;
    let mesh_kind: MeshKind = args
        .mesh
        .parse()
        .map_err(|m: String| anyhow!("--mesh: {m}"))?;
    let camera: Camera = args
        .camera
        .parse()
        .map_err(|m: String| anyhow!("--camera: {m}"))?;
    let size = args.size.as_deref().map(parse_size).transpose()?;
    let lights = parse_lights(args)?;
    let exposure = parse_exposure(&args.exposure)?;
    if args.view.is_some() != args.compare.is_some() {
        bail!("--view and --compare go together (a comparison view needs a compare folder)");
    }
    let mut renderer = Renderer::new(backend)?;
    if let (Some(view), Some(dir)) = (&args.view, &args.compare) {
        return run_view(
            args,
            view,
            dir,
            &mut renderer,
            mesh_kind,
            camera,
            size,
            lights,
            exposure,
        );
    }
    let file = args
        .file
        .as_ref()
        .ok_or_else(|| anyhow!("no FILE given: name an ABTF file or a golden model folder"))?;
    let mut tex = if file.is_dir() {
        RelightTexture::open_golden(file)?
    } else {
        RelightTexture::open(file)?
    };
    let (wm, hm) = tex.size_mm();
    let mesh = Mesh::for_kind(&mesh_kind, wm, hm)?;
    let (w, h) = size.unwrap_or((tex.width(), tex.height()));
    let lights = lights.unwrap_or_else(|| LightSet::directional(45.0, 0.0));
    // Automatic: the view itself under its lights, at most 128 px across,
    // exposed by its percentiles (`exposure_for_linear`); --exposure K
    // multiplies it.
    let exposure = exposure.unwrap_or(1.0)
        * match probe_exposure(&mut renderer, &mut tex, &mesh, &lights, camera, (w, h))? {
            Some(e) => e,
            None => auto_exposure(&mut tex)?,
        };
    let spec = FrameSpec {
        width: w,
        height: h,
        camera,
        exposure,
        output: Output::Srgb8,
    };
    let frame = renderer.render(&mut tex, &mesh, &lights, &spec)?;
    write_png(&frame.to_rgba8(), &args.out)?;
    if args.stats {
        let s = frame.stats;
        eprintln!(
            "rendered {w}x{h} {} on {} ({}): {} layers needed, {} uploaded ({} bytes), load {:.1} ms, upload {:.1} ms, total {:.1} ms, {} tile(s)",
            mesh.name(),
            renderer.description(),
            describe_lights(&lights),
            s.needed_layers,
            s.uploaded_layers,
            s.uploaded_bytes,
            s.load_s * 1e3,
            s.upload_s * 1e3,
            s.total_s * 1e3,
            s.tiles
        );
    }
    Ok(())
}

#[allow(
    clippy::too_many_arguments,
    reason = "the parsed arguments, passed once"
)]
fn run_view(
    args: &RenderArgs,
    view: &str,
    dir: &Path,
    renderer: &mut Renderer,
    mesh: MeshKind,
    camera: Camera,
    size: Option<(u32, u32)>,
    lights: Option<LightSet>,
    exposure: Option<f32>,
) -> Result<()> {
    let mut cmp = Comparison::open_with(dir, args.golden.as_deref(), args.file.as_deref())?;
    let (w, h) = size.unwrap_or((0, 0));
    let mut opts = ViewOptions {
        width: w,
        height: h,
        mesh,
        camera,
        exposure: None,
    };
    let lights = lights.unwrap_or_else(|| cmp.default_lights());
    // --exposure K: K times the automatic exposure at these lights.
    if let Some(k) = exposure {
        opts.exposure = Some(k * cmp.exposure_at(renderer, &lights, &opts)?);
    }
    let img = match view.trim() {
        "golden" => cmp.golden(renderer, &lights, &opts)?,
        "sample" => cmp.sample(renderer, &lights, &opts)?,
        "side" | "side-by-side" => cmp.side_by_side(renderer, &lights, &opts)?,
        "difference" | "diff" => cmp.difference(renderer, &lights, &opts)?,
        "overlay" => cmp.overlay(renderer, &lights, &opts)?,
        "sweep" => {
            let kind = match args.sweep_view.trim() {
                "golden" => SweepKind::Golden,
                "sample" => SweepKind::Sample,
                "side" => SweepKind::SideBySide,
                "difference" | "diff" => SweepKind::Difference,
                other => {
                    bail!("--sweep-view {other:?}: expected golden, sample, side or difference")
                }
            };
            let theta = match lights.lights.first() {
                Some(Light::Directional { theta_deg, .. }) => *theta_deg,
                _ => bail!("--view sweep: the first --light must be directional (its θ is kept)"),
            };
            let frames = cmp.light_sweep(renderer, kind, theta, args.frames, &opts)?;
            let is_gif = args
                .out
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("gif"));
            if is_gif {
                if let Some(d) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(d)
                        .with_context(|| format!("creating {}", d.display()))?;
                }
                write_gif(&args.out, &frames, 80)?;
            } else {
                let stem = args.out.with_extension("");
                for (k, f) in frames.iter().enumerate() {
                    let p = PathBuf::from(format!("{}-{k:03}.png", stem.display()));
                    write_png(f, &p)?;
                }
            }
            return Ok(());
        }
        v => {
            if let Some(id) = v.strip_prefix("defect:") {
                let id: u32 = id
                    .trim()
                    .parse()
                    .map_err(|_| anyhow!("--view {v:?}: defect id {id:?} is not a number"))?;
                let explicit = (!args.lights.is_empty()).then_some(&lights);
                cmp.defect_crop(renderer, id, explicit, &opts)?
            } else {
                bail!(
                    "--view {v:?}: expected golden, sample, side, difference, overlay, sweep or defect:ID"
                );
            }
        }
    };
    write_png(&img, &args.out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_and_exposure_parse_with_named_errors() {
        assert_eq!(parse_size("640x480").expect("size"), (640, 480));
        assert!(parse_size("640").unwrap_err().to_string().contains("WxH"));
        assert!(parse_size("0x4").unwrap_err().to_string().contains("\"0\""));
        assert_eq!(parse_exposure("auto").expect("auto"), None);
        assert_eq!(parse_exposure("0.02").expect("number"), Some(0.02));
        assert!(parse_exposure("-1").is_err());
    }
}
