//! Relit golden and sample images for the report, through
//! `render::views::Comparison` (issue 4's renderer: wgpu when an adapter
//! exists, else its CPU reference renderer, same math).
//!
//! The report does no relighting of its own for images: thumbnails and
//! overviews are exactly what the renderer draws, so what the operator sees
//! in the report, in the TUI and from `abtf-inspect render` agrees.
//! Thumbnails use the top camera framing the defect's crop box
//! (`Camera::TopRegion`), rendered at the thumbnail's resolution.

use super::inputs::CompareFolder;
use super::views::RelitSource;
use crate::render::views::{Comparison, ViewOptions};
use crate::render::{Backend, Camera, LightSet, Renderer};
use std::path::Path;

/// The renderer's views of one comparison.
pub struct Relit {
    comparison: Comparison,
    renderer: Renderer,
}

impl Relit {
    /// Open the comparison of `folder` with its golden model and sample, and
    /// a renderer (`WGPU_BACKEND` picks the backend; no adapter: the CPU
    /// reference renderer).
    pub fn new(folder: &CompareFolder, golden_dir: &Path, sample: &Path) -> Result<Self, String> {
        let comparison = Comparison::open_with(&folder.dir, Some(golden_dir), Some(sample))
            .map_err(|e| e.to_string())?;
        let renderer = Renderer::new(Backend::Auto).map_err(|e| e.to_string())?;
        Ok(Self {
            comparison,
            renderer,
        })
    }

    /// The adapter (or "cpu reference renderer") the images come from.
    pub fn description(&self) -> String {
        self.renderer.description()
    }
}

impl RelitSource for Relit {
    fn crop_pair(
        &mut self,
        theta_deg: f64,
        phi_deg: f64,
        crop: [u32; 4],
        zoom: u32,
    ) -> Result<(image::DynamicImage, image::DynamicImage), String> {
        let (w, h) = self.comparison.size();
        let [x0, y0, cw, ch] = crop;
        let (wf, hf) = (w.max(1) as f32, h.max(1) as f32);
        let opts = ViewOptions {
            width: cw * zoom.max(1),
            height: ch * zoom.max(1),
            camera: Camera::TopRegion {
                u0: x0 as f32 / wf,
                v0: y0 as f32 / hf,
                u1: (x0 + cw) as f32 / wf,
                v1: (y0 + ch) as f32 / hf,
            },
            ..ViewOptions::default()
        };
        let lights = LightSet::directional(theta_deg, phi_deg);
        let g = self
            .comparison
            .golden(&mut self.renderer, &lights, &opts)
            .map_err(|e| e.to_string())?;
        let s = self
            .comparison
            .sample(&mut self.renderer, &lights, &opts)
            .map_err(|e| e.to_string())?;
        Ok((rgb(g), rgb(s)))
    }

    fn overview(
        &mut self,
        theta_deg: f64,
        phi_deg: f64,
    ) -> Result<[image::DynamicImage; 3], String> {
        let lights = LightSet::directional(theta_deg, phi_deg);
        let opts = ViewOptions::default();
        let r = &mut self.renderer;
        let c = &mut self.comparison;
        let g = c.golden(r, &lights, &opts).map_err(|e| e.to_string())?;
        let s = c.sample(r, &lights, &opts).map_err(|e| e.to_string())?;
        let d = c.difference(r, &lights, &opts).map_err(|e| e.to_string())?;
        Ok([g, s, d].map(rgb))
    }

    fn description(&self) -> String {
        Relit::description(self)
    }
}

/// The renderer's opaque RGBA as RGB (smaller PNGs; alpha is 255 after the
/// views' background fill).
fn rgb(img: image::RgbaImage) -> image::DynamicImage {
    image::DynamicImage::ImageRgb8(image::DynamicImage::ImageRgba8(img).to_rgb8())
}
