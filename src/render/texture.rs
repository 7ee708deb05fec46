//! A relightable texture: the planes of one ABTF, loaded on demand.
//!
//! Why on demand: a frame's lights reach only a few situations (a flat part
//! under one directional light: four, or the pole plane), and an ABTF of the
//! default profile holds 480 planes; decoding (and for a sample, warping into
//! the golden frame) only what a frame needs keeps the first frame fast and
//! memory bounded by what is actually seen.
//!
//! Planes are held as RGB f32 (grey ABTFs are expanded), non-finite samples
//! replaced by 0 so that no NaN can reach a pixel. The pole plane (the mean
//! of the first θ ring, see [`crate::lighting`]) is built from the loaded
//! ring-0 planes on first use; it exists for grid tables only, scattered
//! (dome) tables interpolate over their triangulation and need none.

use super::RenderError;
use crate::abtf::AbtfReader;
use crate::image_buf::ImageF32;
use crate::inspect::register::{Rigid, warp_rigid_into};
use crate::lighting::{Grid, Interpolation, SituationTable};
use crate::profile::Resample;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// One plane: `width * height * 3` linear RGB samples, rows top to bottom.
pub type Plane = Arc<[f32]>;

enum Source {
    Abtf(AbtfReader),
    /// A sample seen in another (the golden) frame: each plane warped by
    /// `golden_from_sample` and divided by its gain.
    Warped {
        reader: AbtfReader,
        golden_from_sample: Rigid,
        resample: Resample,
        gains: Vec<f64>,
    },
    Memory(Vec<Plane>),
}

/// An ABTF prepared for relighting. See the module docs.
pub struct RelightTexture {
    id: u64,
    label: PathBuf,
    width: u32,
    height: u32,
    mm_per_px: f64,
    table: SituationTable,
    source: Source,
    planes: HashMap<usize, Plane>,
    pole: Option<Plane>,
    /// The blend at the zenith, for scattered tables (grids use the pole plane).
    zenith: Option<Plane>,
    /// Pixels whose value is real in every loaded plane (false where a warp
    /// left no source or a sample was not finite).
    valid: Option<Vec<bool>>,
    azimuth_offset_deg: f64,
    load_s: f64,
}

impl std::fmt::Debug for RelightTexture {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RelightTexture")
            .field("label", &self.label)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("situations", &self.table.len())
            .field("loaded", &self.planes.len())
            .finish()
    }
}

fn table_of(reader: &AbtfReader) -> SituationTable {
    reader.header().situations.clone()
}

impl RelightTexture {
    fn with_source(
        label: PathBuf,
        width: u32,
        height: u32,
        mm_per_px: f64,
        table: SituationTable,
        source: Source,
    ) -> Result<Self, RenderError> {
        if width == 0 || height == 0 || table.interpolation().is_none() {
            return Err(RenderError::Input {
                path: label,
                message: format!(
                    "{width}x{height} with {} situations: nothing to render",
                    table.len()
                ),
            });
        }
        let mm_per_px = if mm_per_px.is_finite() && mm_per_px > 0.0 {
            mm_per_px
        } else {
            1.0
        };
        Ok(Self {
            id: super::scene::next_id(),
            label,
            width,
            height,
            mm_per_px,
            table,
            source,
            planes: HashMap::new(),
            pole: None,
            zenith: None,
            valid: None,
            azimuth_offset_deg: 0.0,
            load_s: 0.0,
        })
    }

    /// An ABTF file (a grid or a scattered table).
    pub fn open(path: &Path) -> Result<Self, RenderError> {
        let reader = AbtfReader::open(path).map_err(|source| RenderError::Abtf {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_reader(reader)
    }

    /// The mean of a golden model folder (`mean.abtf`, in the golden frame).
    pub fn open_golden(dir: &Path) -> Result<Self, RenderError> {
        Self::open(&dir.join(crate::golden::MEAN_FILE))
    }

    /// An already opened ABTF.
    pub fn from_reader(reader: AbtfReader) -> Result<Self, RenderError> {
        let grid = table_of(&reader);
        let h = reader.header();
        let (w, hh, mm) = (h.width, h.height, h.mm_per_px);
        Self::with_source(
            reader.path().to_path_buf(),
            w,
            hh,
            mm,
            grid,
            Source::Abtf(reader),
        )
    }

    /// A sample ABTF shown in the golden frame: plane k is warped by
    /// `golden_from_sample` and divided by `gains[k]` (when given, one per
    /// situation; non-finite or non-positive gains count as 1).
    pub fn warped(
        reader: AbtfReader,
        golden_from_sample: Rigid,
        gains: Option<Vec<f64>>,
    ) -> Result<Self, RenderError> {
        let grid = table_of(&reader);
        let h = reader.header();
        let (w, hh, mm) = (h.width, h.height, h.mm_per_px);
        let n = reader.plane_count();
        let gains = gains
            .filter(|g| g.len() == n)
            .unwrap_or_else(|| vec![1.0; n]);
        Self::with_source(
            reader.path().to_path_buf(),
            w,
            hh,
            mm,
            grid,
            Source::Warped {
                reader,
                golden_from_sample,
                resample: Resample::Bilinear,
                gains,
            },
        )
    }

    /// In-memory planes (RGB, `width * height * 3` each, φ-major grid order),
    /// for tests and synthetic scenes.
    pub fn from_planes(
        label: impl Into<PathBuf>,
        width: u32,
        height: u32,
        mm_per_px: f64,
        grid: Grid,
        planes: Vec<Vec<f32>>,
    ) -> Result<Self, RenderError> {
        let table = SituationTable::from_grid(&grid.thetas_deg, &grid.phis_deg);
        Self::from_planes_table(label, width, height, mm_per_px, table, planes)
    }

    /// In-memory planes in the order of `table` (a grid or scattered).
    pub fn from_planes_table(
        label: impl Into<PathBuf>,
        width: u32,
        height: u32,
        mm_per_px: f64,
        table: SituationTable,
        planes: Vec<Vec<f32>>,
    ) -> Result<Self, RenderError> {
        let label = label.into();
        let n = width as usize * height as usize * 3;
        if planes.len() != table.len() {
            return Err(RenderError::Input {
                path: label,
                message: format!("{} planes for {} situations", planes.len(), table.len()),
            });
        }
        if let Some((k, p)) = planes.iter().enumerate().find(|(_, p)| p.len() != n) {
            return Err(RenderError::Input {
                path: label,
                message: format!("plane {k} has {} samples, expected {n}", p.len()),
            });
        }
        let planes = planes
            .into_iter()
            .map(|mut p| {
                sanitize(&mut p);
                Plane::from(p)
            })
            .collect();
        Self::with_source(
            label,
            width,
            height,
            mm_per_px,
            table,
            Source::Memory(planes),
        )
    }

    /// Rotate every light about the normal by this much (degrees,
    /// counter-clockwise) before the situation lookup. A sample placed
    /// turned by ψ and warped into the golden frame sees golden azimuth φ at
    /// its own azimuth φ − ψ: use −ψ (what compare calls the azimuth
    /// compensation).
    pub fn set_azimuth_offset_deg(&mut self, offset: f64) {
        self.azimuth_offset_deg = if offset.is_finite() { offset } else { 0.0 };
    }

    pub fn azimuth_offset_deg(&self) -> f64 {
        self.azimuth_offset_deg
    }

    /// A cache key unique to this texture (device caches use it).
    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn label(&self) -> &Path {
        &self.label
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    pub fn mm_per_px(&self) -> f64 {
        self.mm_per_px
    }

    /// Width and height in mm (the plane mesh's size).
    pub fn size_mm(&self) -> (f32, f32) {
        (
            (f64::from(self.width) * self.mm_per_px) as f32,
            (f64::from(self.height) * self.mm_per_px) as f32,
        )
    }

    /// The grid, for grid tables.
    pub fn grid(&self) -> Option<&Grid> {
        self.table.grid()
    }

    /// The situations.
    pub fn table(&self) -> &SituationTable {
        &self.table
    }

    /// How the situations interpolate (a constructed texture always has one).
    pub fn interpolation(&self) -> Result<Interpolation<'_>, RenderError> {
        self.table
            .interpolation()
            .ok_or_else(|| RenderError::Input {
                path: self.label.clone(),
                message: "no situations to interpolate".into(),
            })
    }

    /// Number of situations.
    pub fn situation_count(&self) -> usize {
        self.table.len()
    }

    /// Seconds spent loading planes so far.
    pub fn load_seconds(&self) -> f64 {
        self.load_s
    }

    /// Number of planes held in memory.
    pub fn loaded_count(&self) -> usize {
        self.planes.len()
    }

    /// The validity mask of the loaded planes (None: every pixel valid).
    pub fn valid_mask(&self) -> Option<&[bool]> {
        self.valid.as_deref()
    }

    /// Plane `k`, loading it if needed.
    pub fn plane(&mut self, k: usize) -> Result<Plane, RenderError> {
        if let Some(p) = self.planes.get(&k) {
            return Ok(p.clone());
        }
        if k >= self.table.len() {
            return Err(RenderError::Input {
                path: self.label.clone(),
                message: format!(
                    "situation {k} out of range ({} situations)",
                    self.table.len()
                ),
            });
        }
        let t = Instant::now();
        let p = self.load(k)?;
        self.load_s += t.elapsed().as_secs_f64();
        self.planes.insert(k, p.clone());
        Ok(p)
    }

    /// A loaded plane, without loading.
    pub fn loaded(&self, k: usize) -> Option<&Plane> {
        self.planes.get(&k)
    }

    /// The pole plane (mean of the first θ ring), building it if needed;
    /// an error for scattered tables, which have none.
    pub fn pole_plane(&mut self) -> Result<Plane, RenderError> {
        if let Some(p) = &self.pole {
            return Ok(p.clone());
        }
        let Some(grid) = self.table.grid().cloned() else {
            return Err(RenderError::Input {
                path: self.label.clone(),
                message: "scattered situations have no pole plane".into(),
            });
        };
        let n_phi = grid.n_phi();
        let n = self.width as usize * self.height as usize * 3;
        let mut acc = vec![0.0f64; n];
        for iphi in 0..n_phi {
            let k = grid.index(0, iphi);
            let p = self.plane(k)?;
            for (a, &v) in acc.iter_mut().zip(p.iter()) {
                *a += f64::from(v);
            }
        }
        let inv = 1.0 / n_phi.max(1) as f64;
        let p: Plane = acc
            .iter()
            .map(|&a| (a * inv) as f32)
            .collect::<Vec<_>>()
            .into();
        self.pole = Some(p.clone());
        Ok(p)
    }

    /// The texture lit from the zenith: the pole plane of a grid, the
    /// triangulation's blend at θ = 0 for a scattered table (built on first
    /// use). What automatic exposure looks at.
    pub fn zenith_plane(&mut self) -> Result<Plane, RenderError> {
        if self.table.grid().is_some() {
            return self.pole_plane();
        }
        if let Some(p) = &self.zenith {
            return Ok(p.clone());
        }
        let weights = self
            .table
            .weights(glam::DVec3::Z)
            .ok_or_else(|| RenderError::Input {
                path: self.label.clone(),
                message: "no situations to interpolate".into(),
            })?;
        let n = self.width as usize * self.height as usize * 3;
        let mut acc = vec![0.0f64; n];
        for (k, w) in weights {
            let p = self.plane(k)?;
            for (a, &v) in acc.iter_mut().zip(p.iter()) {
                *a += w * f64::from(v);
            }
        }
        let p: Plane = acc.iter().map(|&a| a as f32).collect::<Vec<_>>().into();
        self.zenith = Some(p.clone());
        Ok(p)
    }

    /// The pole plane if already built.
    pub fn loaded_pole(&self) -> Option<&Plane> {
        self.pole.as_ref()
    }

    /// Load every plane in `needed` (and the pole plane when `pole`).
    /// Returns the seconds it took.
    pub fn ensure(&mut self, needed: &[usize], pole: bool) -> Result<f64, RenderError> {
        let t = Instant::now();
        for &k in needed {
            self.plane(k)?;
        }
        if pole {
            self.pole_plane()?;
        }
        Ok(t.elapsed().as_secs_f64())
    }

    /// Drop the planes held in memory (the device keeps its own copy).
    pub fn release(&mut self) {
        self.planes.clear();
        self.pole = None;
        self.zenith = None;
    }

    fn load(&mut self, k: usize) -> Result<Plane, RenderError> {
        let (w, h) = (self.width, self.height);
        let npx = w as usize * h as usize;
        let abtf_err = |reader: &AbtfReader, source| RenderError::Abtf {
            path: reader.path().to_path_buf(),
            source,
        };
        let (raw, ch, valid) = match &self.source {
            Source::Memory(planes) => return Ok(planes[k].clone()),
            Source::Abtf(reader) => {
                let ch = reader.header().channels as usize;
                let mut buf = vec![0.0f32; reader.samples_per_plane()];
                reader
                    .read_plane_f32(k, &mut buf)
                    .map_err(|e| abtf_err(reader, e))?;
                (buf, ch, None)
            }
            Source::Warped {
                reader,
                golden_from_sample,
                resample,
                gains,
            } => {
                let ch = reader.header().channels;
                let mut img = ImageF32::new(w, h, ch);
                reader
                    .read_plane_f32(k, &mut img.data)
                    .map_err(|e| abtf_err(reader, e))?;
                let mut out = ImageF32::new(0, 0, 0);
                let mut valid = Vec::new();
                warp_rigid_into(&img, golden_from_sample, *resample, &mut out, &mut valid)
                    .map_err(|e| RenderError::Input {
                        path: reader.path().to_path_buf(),
                        message: format!("warping plane {k}: {e}"),
                    })?;
                let g = gains
                    .get(k)
                    .copied()
                    .filter(|g| g.is_finite() && *g > 0.0)
                    .unwrap_or(1.0);
                let inv = (1.0 / g) as f32;
                for v in &mut out.data {
                    *v *= inv;
                }
                (out.data, ch as usize, Some(valid))
            }
        };
        if raw.len() != npx * ch || !(ch == 1 || ch == 3) {
            return Err(RenderError::Input {
                path: self.label.clone(),
                message: format!(
                    "plane {k}: {} samples with {ch} channels for {w}x{h}",
                    raw.len()
                ),
            });
        }
        let mut rgb = if ch == 3 {
            raw
        } else {
            raw.iter().flat_map(|&v| [v, v, v]).collect()
        };
        // Validity: warp coverage and finite samples.
        let mut ok = valid.unwrap_or_else(|| vec![true; npx]);
        for (o, px) in ok.iter_mut().zip(rgb.chunks_exact(3)) {
            if !px.iter().all(|v| v.is_finite()) {
                *o = false;
            }
        }
        sanitize(&mut rgb);
        match &mut self.valid {
            Some(v) => v.iter_mut().zip(&ok).for_each(|(a, b)| *a &= *b),
            None => {
                if ok.iter().any(|b| !b) {
                    self.valid = Some(ok);
                }
            }
        }
        Ok(Plane::from(rgb))
    }
}

/// Non-finite samples become 0: a missing or broken sample must never turn
/// a whole blend into NaN.
fn sanitize(v: &mut [f32]) {
    for x in v {
        if !x.is_finite() {
            *x = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_grid() -> Grid {
        Grid {
            thetas_deg: vec![10.0, 50.0],
            phis_deg: vec![0.0, 180.0],
        }
    }

    #[test]
    fn pole_plane_is_ring0_mean_and_nan_is_zero() {
        let g = tiny_grid();
        let mk = |v: f32| vec![v; 2 * 2 * 3];
        let mut p0 = mk(1.0);
        p0[0] = f32::NAN;
        let mut t = RelightTexture::from_planes(
            "mem",
            2,
            2,
            0.1,
            g.clone(),
            vec![p0, mk(5.0), mk(3.0), mk(7.0)],
        )
        .expect("valid planes");
        // Ring 0 = planes index(0, 0) = 0 and index(0, 1) = 2.
        let pole = t.pole_plane().expect("pole");
        assert_eq!(pole[0], 1.5, "NaN sample treated as 0: (0 + 3) / 2");
        assert_eq!(pole[1], 2.0, "(1 + 3) / 2");
        assert!(t.plane(9).is_err());
        assert!(RelightTexture::from_planes("mem", 2, 2, 0.1, g, vec![mk(1.0)]).is_err());
    }

    #[test]
    fn scattered_tables_load_and_have_no_pole_plane() {
        use crate::lighting::Situation;
        let table = SituationTable::new(vec![
            Situation::from_angles(20.0, 10.0),
            Situation::from_angles(40.0, 130.0),
            Situation::from_angles(30.0, 250.0),
        ]);
        assert!(table.grid().is_none());
        let mk = |v: f32| vec![v; 2 * 2 * 3];
        let mut t = RelightTexture::from_planes_table(
            "dome",
            2,
            2,
            0.1,
            table.clone(),
            vec![mk(1.0), mk(2.0), mk(3.0)],
        )
        .expect("scattered planes");
        assert!(t.grid().is_none());
        assert!(matches!(t.interpolation(), Ok(Interpolation::Scattered(_))));
        assert_eq!(t.plane(2).expect("plane")[0], 3.0);
        let e = t.pole_plane().unwrap_err().to_string();
        assert!(e.contains("dome") && e.contains("pole"), "{e}");
        let empty = SituationTable::new(Vec::new());
        assert!(RelightTexture::from_planes_table("e", 2, 2, 0.1, empty, vec![]).is_err());
    }
}
