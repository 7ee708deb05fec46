//! Conversion between linear f32 samples and the stored sample types.
//!
//! Every consumer downstream (golden statistics, deviation scores, the GPU
//! renderer) assumes finite samples, so both directions map non-finite values
//! to finite ones instead of letting a NaN from one bad pixel poison a whole
//! golden model. The mapping is the same everywhere and is specified in
//! `docs/abtf-format.md`:
//!
//! - NaN → 0 for every type;
//! - u8/u16: `round(v / value_scale)` (half away from zero), clamped to
//!   `[0, 255]` / `[0, 65535]` (so −∞ → 0, +∞ → max);
//! - f16: clamped to ±65504 (the largest finite f16, so ±∞ → ±65504), then
//!   rounded to nearest even;
//! - f32: ±∞ → ±`f32::MAX`, finite values unchanged.

use super::format::{F16_MAX, SampleType};
use half::f16;
use half::slice::HalfFloatSliceExt;

/// Encode `src` (linear values) into `dst` (little-endian stored samples,
/// `src.len() * sample_type.size_bytes()` bytes). Returns how many
/// non-finite inputs were replaced.
///
/// Panics if `dst` has the wrong length (a programming error: callers size it
/// from the layout).
pub(crate) fn encode_samples(
    sample_type: SampleType,
    value_scale: f32,
    src: &[f32],
    dst: &mut [u8],
) -> u64 {
    assert_eq!(
        dst.len(),
        src.len() * sample_type.size_bytes(),
        "encode_samples: destination length"
    );
    let replaced = src.iter().filter(|v| !v.is_finite()).count() as u64;
    match sample_type {
        SampleType::U8 => {
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = quantize(v, value_scale, 255.0) as u8;
            }
        }
        SampleType::U16 => {
            for (d, &v) in dst.chunks_exact_mut(2).zip(src) {
                d.copy_from_slice(&(quantize(v, value_scale, 65535.0) as u16).to_le_bytes());
            }
        }
        SampleType::F16 => {
            for (d, &v) in dst.chunks_exact_mut(2).zip(src) {
                d.copy_from_slice(&to_f16(v).to_le_bytes());
            }
        }
        SampleType::F32 => {
            for (d, &v) in dst.chunks_exact_mut(4).zip(src) {
                d.copy_from_slice(&finite_f32(v).to_le_bytes());
            }
        }
    }
    replaced
}

/// Decode stored samples `src` into linear values `dst`. Non-finite stored
/// floats (possible only in files not written by this crate) are mapped as
/// on encoding, so the output is always finite.
///
/// Panics if `src` has the wrong length (callers size it from the layout).
pub(crate) fn decode_samples(
    sample_type: SampleType,
    value_scale: f32,
    src: &[u8],
    dst: &mut [f32],
) {
    assert_eq!(
        src.len(),
        dst.len() * sample_type.size_bytes(),
        "decode_samples: source length"
    );
    match sample_type {
        SampleType::U8 => {
            for (d, &s) in dst.iter_mut().zip(src) {
                *d = f32::from(s) * value_scale;
            }
        }
        SampleType::U16 => {
            for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *d = f32::from(u16::from_le_bytes([s[0], s[1]])) * value_scale;
            }
        }
        SampleType::F16 => {
            f16_bytes_to_f32(src, dst);
            for d in dst.iter_mut() {
                *d = if d.is_nan() {
                    0.0
                } else {
                    d.clamp(-F16_MAX, F16_MAX)
                };
            }
        }
        SampleType::F32 => {
            for (d, s) in dst.iter_mut().zip(src.chunks_exact(4)) {
                *d = finite_f32(f32::from_le_bytes([s[0], s[1], s[2], s[3]]));
            }
        }
    }
}

/// Little-endian f16 samples to f32, exactly (every f16 is an f32), eight
/// at a time with F16C where the CPU has it: `f16::to_f32` per sample costs
/// a feature check and a call each, and decoding dominates a comparison.
pub(crate) fn f16_bytes_to_f32(src: &[u8], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len() * 2, "f16_bytes_to_f32: source length");
    if cfg!(target_endian = "little")
        && let Ok(h) = bytemuck::try_cast_slice::<u8, f16>(src)
    {
        h.convert_to_f32_slice(dst);
        return;
    }
    // Unaligned (an owned copy) or big-endian: through a small buffer.
    let mut buf = [f16::ZERO; 256];
    for (d, s) in dst.chunks_mut(256).zip(src.chunks(512)) {
        let b = &mut buf[..d.len()];
        for (x, c) in b.iter_mut().zip(s.chunks_exact(2)) {
            *x = f16::from_le_bytes([c[0], c[1]]);
        }
        b.convert_to_f32_slice(d);
    }
}

/// `round(v / scale)` clamped to `[0, max]`, NaN → 0. The result is an
/// integer-valued f32 in range, so the caller's `as` cast is exact.
#[inline]
fn quantize(v: f32, scale: f32, max: f32) -> f32 {
    if v.is_nan() {
        return 0.0;
    }
    (v / scale).round().clamp(0.0, max)
}

#[inline]
fn to_f16(v: f32) -> f16 {
    if v.is_nan() {
        return f16::from_f32(0.0);
    }
    f16::from_f32(v.clamp(-F16_MAX, F16_MAX))
}

#[inline]
fn finite_f32(v: f32) -> f32 {
    if v.is_nan() {
        0.0
    } else {
        v.clamp(-f32::MAX, f32::MAX)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_decoding_is_exact_aligned_or_not() {
        // Every f16 bit pattern, decoded from aligned and unaligned bytes,
        // against the scalar conversion.
        let all: Vec<u8> = (0..=u16::MAX).flat_map(|b| b.to_le_bytes()).collect();
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&all);
        for src in [&all[..], &shifted[1..]] {
            let mut out = vec![0f32; 65536];
            f16_bytes_to_f32(src, &mut out);
            for (b, &got) in out.iter().enumerate() {
                let want = f16::from_bits(b as u16).to_f32();
                assert!(
                    got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                    "f16 bits {b:#06x}: got {got}, want {want}"
                );
            }
        }
    }

    fn round_trip(t: SampleType, scale: f32, src: &[f32]) -> (Vec<f32>, u64) {
        let mut bytes = vec![0u8; src.len() * t.size_bytes()];
        let replaced = encode_samples(t, scale, src, &mut bytes);
        let mut out = vec![0f32; src.len()];
        decode_samples(t, scale, &bytes, &mut out);
        (out, replaced)
    }

    const SPECIAL: [f32; 6] = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        -1.0,
        1e30,
        -1e30,
    ];

    #[test]
    fn non_finite_inputs_become_documented_finite_values() {
        let scale = 0.01;
        let (u8s, r) = round_trip(SampleType::U8, scale, &SPECIAL);
        assert_eq!(r, 3);
        let top = 255.0 * scale;
        assert_eq!(u8s, [0.0, top, 0.0, 0.0, top, 0.0]);
        let (u16s, _) = round_trip(SampleType::U16, 1.0, &SPECIAL);
        assert_eq!(u16s, [0.0, 65535.0, 0.0, 0.0, 65535.0, 0.0]);
        let (f16s, _) = round_trip(SampleType::F16, 1.0, &SPECIAL);
        assert_eq!(f16s, [0.0, 65504.0, -65504.0, -1.0, 65504.0, -65504.0]);
        let (f32s, r) = round_trip(SampleType::F32, 1.0, &SPECIAL);
        assert_eq!(r, 3);
        assert_eq!(f32s, [0.0, f32::MAX, -f32::MAX, -1.0, 1e30, -1e30]);
    }

    #[test]
    fn quantization_rounds_to_nearest() {
        let (out, _) = round_trip(SampleType::U8, 0.5, &[0.24, 0.26, 0.74, 127.4, 127.6]);
        assert_eq!(out, [0.0, 0.5, 0.5, 127.5, 127.5]);
        let (out, _) = round_trip(SampleType::U16, 2.0, &[3.0, 1000.9, 131070.0]);
        assert_eq!(
            out,
            [4.0, 1000.0, 131070.0],
            "3/2 = 1.5 rounds away from zero"
        );
    }

    #[test]
    fn stored_non_finite_floats_decode_finite() {
        let mut out = [1.0f32; 3];
        let raw: Vec<u8> = [f16::NAN, f16::INFINITY, f16::NEG_INFINITY]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        decode_samples(SampleType::F16, 1.0, &raw, &mut out);
        assert_eq!(out, [0.0, 65504.0, -65504.0]);
        let raw: Vec<u8> = [f32::NAN, f32::INFINITY, 2.5]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        decode_samples(SampleType::F32, 1.0, &raw, &mut out);
        assert_eq!(out, [0.0, f32::MAX, 2.5]);
    }

    #[test]
    fn encoding_is_little_endian() {
        let mut b = [0u8; 4];
        encode_samples(SampleType::U16, 1.0, &[258.0, 1.0], &mut b);
        assert_eq!(b, [2, 1, 1, 0]);
        encode_samples(SampleType::F32, 1.0, &[1.0], &mut b);
        assert_eq!(b, [0, 0, 0x80, 0x3f]);
    }
}
