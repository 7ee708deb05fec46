//! Seeded lattice noise and hashing for the virtual rig.
//!
//! Why our own: the material textures must be bit-identical for a given seed
//! on every machine, thread count and evaluation order (good parts of one
//! product must look alike to the golden model), and only a few cheap
//! primitives are needed: an integer hash, value noise with a C² (quintic)
//! fade, band-limited fBm and cellular (Worley) distances.
//!
//! Band limit: the camera integrates over a pixel and its optics blur, so no
//! texture octave with a wavelength under [`MIN_WAVELENGTH_PX`] is rendered;
//! octaves fade in between that and twice it. This keeps the textures from
//! aliasing differently at every turntable angle, which a real camera does
//! not do either.

/// Shortest texture wavelength rendered, in camera pixels.
pub const MIN_WAVELENGTH_PX: f64 = 2.5;

/// SplitMix64 finaliser: a bijective, well-mixed 64-bit hash.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of a seed and two words (order matters).
#[inline]
pub fn hash3(seed: u64, a: u64, b: u64) -> u64 {
    mix64(mix64(seed ^ mix64(a)) ^ b.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

/// A hash mapped to [0, 1).
#[inline]
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// The lattice value at integer point (ix, iy), in [-1, 1).
#[inline]
fn lattice(seed: u64, ix: i64, iy: i64) -> f64 {
    unit(hash3(seed, ix as u64, iy as u64)) * 2.0 - 1.0
}

/// Quintic fade 6t⁵ − 15t⁴ + 10t³ (zero first and second derivative at 0, 1).
#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Hermite smoothstep of x between edges e0 < e1.
#[inline]
pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Value noise with unit lattice spacing, in [-1, 1] (RMS about 0.33).
pub fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let x0 = x.floor();
    let y0 = y.floor();
    let (ix, iy) = (x0 as i64, y0 as i64);
    let fx = fade(x - x0);
    let fy = fade(y - y0);
    let v00 = lattice(seed, ix, iy);
    let v10 = lattice(seed, ix + 1, iy);
    let v01 = lattice(seed, ix, iy + 1);
    let v11 = lattice(seed, ix + 1, iy + 1);
    let a = v00 + (v10 - v00) * fx;
    let b = v01 + (v11 - v01) * fx;
    a + (b - a) * fy
}

/// Band-limited fractional Brownian motion over pixel coordinates.
///
/// Octave k has wavelength `wavelength_px / 2^k` across and `stretch` times
/// that along the first coordinate (stretch > 1 makes streaks along it) and
/// weight `gain^k`; octaves under [`MIN_WAVELENGTH_PX`] are dropped and the
/// ones up to twice that fade in, so the result does not alias. Normalised by
/// the weights of all requested octaves, so dropping fine octaves at a coarse
/// pixel scale does not change the amplitude of the coarse ones.
#[derive(Debug, Clone, Copy)]
pub struct Fbm {
    pub wavelength_px: f64,
    pub octaves: u32,
    pub gain: f64,
    pub stretch: f64,
}

impl Fbm {
    /// Isotropic fBm with gain 0.5.
    pub fn iso(wavelength_px: f64, octaves: u32) -> Self {
        Self {
            wavelength_px,
            octaves,
            gain: 0.5,
            stretch: 1.0,
        }
    }

    /// fBm at (along, across), roughly in [-1, 1] (RMS about 0.3).
    pub fn eval(&self, seed: u64, along: f64, across: f64) -> f64 {
        let mut sum = 0.0;
        let mut norm = 0.0;
        let mut w = 1.0;
        let mut lambda = self.wavelength_px;
        for k in 0..self.octaves {
            norm += w;
            if lambda >= MIN_WAVELENGTH_PX {
                let fade_in = smoothstep(MIN_WAVELENGTH_PX, 2.0 * MIN_WAVELENGTH_PX, lambda);
                let s = mix64(seed.wrapping_add(u64::from(k)));
                // Offset each octave so lattice points do not line up.
                let off = 17.31 * f64::from(k);
                sum += w
                    * fade_in
                    * value_noise(
                        s,
                        along / (lambda * self.stretch) + off,
                        across / lambda - off,
                    );
            }
            w *= self.gain;
            lambda *= 0.5;
        }
        if norm > 0.0 { sum / norm } else { 0.0 }
    }
}

/// Cellular (Worley) noise in cell units: distances to the nearest and the
/// second-nearest jittered feature point (one point per unit cell).
pub fn worley(seed: u64, x: f64, y: f64) -> (f64, f64) {
    let cx = x.floor() as i64;
    let cy = y.floor() as i64;
    let mut f1 = f64::INFINITY;
    let mut f2 = f64::INFINITY;
    for j in -1..=1 {
        for i in -1..=1 {
            let gx = cx + i;
            let gy = cy + j;
            let h = hash3(seed, gx as u64, gy as u64);
            // Jitter 0.9 of the cell keeps points from coinciding.
            let px = gx as f64 + 0.05 + 0.9 * unit(h);
            let py = gy as f64 + 0.05 + 0.9 * unit(mix64(h));
            let d = ((px - x).powi(2) + (py - y).powi(2)).sqrt();
            if d < f1 {
                f2 = f1;
                f1 = d;
            } else if d < f2 {
                f2 = d;
            }
        }
    }
    (f1, f2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_continuous_and_bounded() {
        let mut prev = value_noise(7, 0.0, 0.3);
        for i in 1..2000 {
            let x = i as f64 * 0.01;
            let v = value_noise(7, x, 0.3);
            assert!((-1.0..=1.0).contains(&v), "value_noise at x={x}: {v}");
            assert!((v - prev).abs() < 0.05, "jump at x={x}: {prev} -> {v}");
            prev = v;
        }
    }

    #[test]
    fn fbm_drops_octaves_under_the_band_limit() {
        // At a wavelength below the limit nothing is rendered.
        let f = Fbm::iso(2.0, 3);
        assert_eq!(f.eval(1, 3.3, 4.4), 0.0);
        let g = Fbm::iso(40.0, 4);
        let v = g.eval(1, 3.3, 4.4);
        assert!(v != 0.0 && v.abs() <= 1.0, "fbm value {v}");
    }

    #[test]
    fn worley_orders_distances() {
        for i in 0..100 {
            let (f1, f2) = worley(3, i as f64 * 0.37, i as f64 * 0.11);
            assert!(f1 <= f2 && f1 >= 0.0 && f2 < 3.0, "f1={f1} f2={f2}");
        }
    }
}
