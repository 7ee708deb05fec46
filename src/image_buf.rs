//! A plain linear-radiance image: what every rig hands to the builder.
//!
//! Interleaved channels, rows top to bottom (pixel y down), `f32` linear
//! values. Keeping one owned type here avoids each stage inventing its own.

/// An interleaved `f32` image in linear units.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageF32 {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    /// `width * height * channels` samples, row-major, channels interleaved.
    pub data: Vec<f32>,
}

impl ImageF32 {
    /// A zero-filled image.
    pub fn new(width: u32, height: u32, channels: u32) -> Self {
        let len = width as usize * height as usize * channels as usize;
        Self {
            width,
            height,
            channels,
            data: vec![0.0; len],
        }
    }

    /// Index of the first channel of pixel (x, y).
    #[inline]
    pub fn index(&self, x: u32, y: u32) -> usize {
        (y as usize * self.width as usize + x as usize) * self.channels as usize
    }

    /// The samples of pixel (x, y).
    #[inline]
    pub fn pixel(&self, x: u32, y: u32) -> &[f32] {
        let i = self.index(x, y);
        &self.data[i..i + self.channels as usize]
    }

    /// Number of pixels.
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }
}
