//! Reading sample planes without hiding bad values.
//!
//! Why not [`AbtfReader::read_plane_f32`]: it maps a stored NaN to 0 and
//! ±∞ to ±`f32::MAX` so that downstream arithmetic never sees a non-finite
//! value. For inspection that mapping would be a silent lie: a NaN pixel
//! would become a black pixel and look like damage (or, worse, an infinite
//! one would swamp the registration image). Here a non-finite stored float
//! becomes NaN, is counted, and the scoring treats it as not scored.
//! Integer files cannot hold non-finite values.

use crate::abtf::{AbtfError, AbtfReader, SampleType};
use crate::image_buf::ImageF32;
use half::f16;
use rayon::prelude::*;

/// The checksum-verified stored bytes of one plane, read sample by sample.
#[derive(Clone, Copy)]
pub struct PlaneView<'a> {
    bytes: &'a [u8],
    sample_type: SampleType,
    value_scale: f32,
}

impl<'a> PlaneView<'a> {
    /// Plane `index` of `reader` (verifies its checksum).
    pub fn open(reader: &'a AbtfReader, index: usize) -> Result<Self, AbtfError> {
        let h = reader.header();
        Ok(Self {
            bytes: reader.plane_bytes(index)?,
            sample_type: h.sample_type,
            value_scale: h.value_scale,
        })
    }

    /// Sample `i` in linear units; NaN for a stored NaN or infinity.
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        let b = self.bytes;
        match self.sample_type {
            SampleType::U8 => f32::from(b[i]) * self.value_scale,
            SampleType::U16 => {
                f32::from(u16::from_le_bytes([b[2 * i], b[2 * i + 1]])) * self.value_scale
            }
            SampleType::F16 => finite_or_nan(f16::from_le_bytes([b[2 * i], b[2 * i + 1]]).to_f32()),
            SampleType::F32 => {
                let j = 4 * i;
                finite_or_nan(f32::from_le_bytes([b[j], b[j + 1], b[j + 2], b[j + 3]]))
            }
        }
    }

    /// Decode the whole plane into `out` (its length must be the plane's
    /// sample count); returns the number of non-finite stored values.
    pub fn decode_into(&self, out: &mut [f32]) -> u64 {
        let b = self.bytes;
        match self.sample_type {
            SampleType::U8 => {
                for (o, &s) in out.iter_mut().zip(b) {
                    *o = f32::from(s) * self.value_scale;
                }
                0
            }
            SampleType::U16 => {
                for (o, s) in out.iter_mut().zip(b.chunks_exact(2)) {
                    *o = f32::from(u16::from_le_bytes([s[0], s[1]])) * self.value_scale;
                }
                0
            }
            SampleType::F16 => {
                let mut bad = 0;
                for (o, s) in out.iter_mut().zip(b.chunks_exact(2)) {
                    let v = f16::from_le_bytes([s[0], s[1]]).to_f32();
                    bad += u64::from(!v.is_finite());
                    *o = finite_or_nan(v);
                }
                bad
            }
            SampleType::F32 => {
                let mut bad = 0;
                for (o, s) in out.iter_mut().zip(b.chunks_exact(4)) {
                    let v = f32::from_le_bytes([s[0], s[1], s[2], s[3]]);
                    bad += u64::from(!v.is_finite());
                    *o = finite_or_nan(v);
                }
                bad
            }
        }
    }
}

#[inline]
fn finite_or_nan(v: f32) -> f32 {
    if v.is_finite() { v } else { f32::NAN }
}

/// The registration image of a sample as `golden::registration_image`
/// defines it (mean over situations of the channel mean, f64 sums), except
/// that non-finite values are left out of a pixel's mean instead of
/// polluting it as a 0 or `f32::MAX` (a pixel with no finite value is NaN,
/// which registration treats as missing). Leaving a value out biases that
/// pixel's mean slightly; registration fits gain and offset and weighs
/// outliers down, so a few such pixels, or a whole missing plane (the same
/// bias everywhere), do not move the estimate. Also returns the number of
/// non-finite stored values per plane.
pub fn registration_image_checked(reader: &AbtfReader) -> Result<(ImageF32, Vec<u64>), AbtfError> {
    let h = reader.header();
    let (width, height, ch) = (h.width, h.height, h.channels as usize);
    let pixels = width as usize * height as usize;
    let spp = reader.samples_per_plane();
    let n = reader.plane_count();
    let mut bad_per_plane = vec![0u64; n];
    // Per pixel: sum of the finite values and how many there were.
    let (sum, finite) = bad_per_plane
        .par_iter_mut()
        .enumerate()
        .try_fold(
            || (vec![0f64; pixels], vec![0u32; pixels], vec![0f32; spp]),
            |(mut acc, mut cnt, mut buf), (i, bad)| {
                *bad = PlaneView::open(reader, i)?.decode_into(&mut buf);
                for ((a, c), px) in acc.iter_mut().zip(cnt.iter_mut()).zip(buf.chunks_exact(ch)) {
                    for &v in px {
                        if v.is_finite() {
                            *a += f64::from(v);
                            *c += 1;
                        }
                    }
                }
                Ok::<_, AbtfError>((acc, cnt, buf))
            },
        )
        .map(|r| r.map(|(acc, cnt, _)| (acc, cnt)))
        .try_reduce(
            || (vec![0f64; pixels], vec![0u32; pixels]),
            |(mut a, mut ac), (b, bc)| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                ac.iter_mut().zip(&bc).for_each(|(x, y)| *x += y);
                Ok((a, ac))
            },
        )?;
    let full = (n * ch) as u32;
    let scale = 1.0 / (n as f64 * ch as f64);
    let data = sum
        .iter()
        .zip(&finite)
        .map(|(&s, &c)| match c {
            0 => f32::NAN,
            // The same arithmetic as the golden's for complete pixels.
            c if c == full => (s * scale) as f32,
            c => (s / f64::from(c)) as f32,
        })
        .collect();
    let image = ImageF32 {
        width,
        height,
        channels: 1,
        data,
    };
    Ok((image, bad_per_plane))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::abtf::{AbtfHeader, Metadata, write_abtf};
    use crate::lighting::SituationTable;

    fn header(sample_type: SampleType) -> AbtfHeader {
        AbtfHeader {
            width: 4,
            height: 2,
            channels: 1,
            sample_type,
            value_scale: if sample_type.is_float() { 1.0 } else { 0.5 },
            mm_per_px: 0.1,
            situations: SituationTable::from_grid(&[10.0, 20.0], &[0.0]),
            metadata: Metadata::default(),
        }
    }

    #[test]
    fn decodes_every_type_like_the_reader() {
        let dir = tempfile::tempdir().unwrap();
        let planes = vec![
            vec![0.0, 1.0, 2.5, 3.0, 10.0, 20.0, 30.0, 40.0],
            vec![5.0; 8],
        ];
        for st in [
            SampleType::U8,
            SampleType::U16,
            SampleType::F16,
            SampleType::F32,
        ] {
            let path = dir.path().join(format!("{}.abtf", st.name()));
            write_abtf(&path, header(st), &planes).unwrap();
            let r = AbtfReader::open(&path).unwrap();
            for i in 0..2 {
                let want = r.plane_f32(i).unwrap();
                let view = PlaneView::open(&r, i).unwrap();
                let mut got = vec![0f32; 8];
                assert_eq!(view.decode_into(&mut got), 0);
                assert_eq!(got, want, "{} plane {i}", st.name());
                for (k, &w) in want.iter().enumerate() {
                    assert_eq!(view.get(k), w, "{} plane {i} sample {k}", st.name());
                }
            }
            let (img, bad) = registration_image_checked(&r).unwrap();
            assert_eq!(bad, vec![0, 0]);
            let reference = crate::golden::registration_image(&r).unwrap();
            assert_eq!(img, reference, "{}", st.name());
        }
    }
}
