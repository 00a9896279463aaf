//! Float images and their writers: 8-bit PNG exactly as docs/formats.md#output-images fixes it (linear RGB, rounded,
//! no gamma curve, row 0 at the top) and, for `--float`, PFM and NumPy `.npy`. Every writer is
//! atomic (`io::write_atomic`): a file is complete or absent.
//!
//! Pixels are linear, premultiplied RGBA in f32 (the renderers' output: rgb = emitted light +
//! transmitted background, a = 1 − T + T·background alpha).

use crate::io::write_atomic;
use std::path::Path;

/// A linear RGBA float image, row-major, row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width·height` pixels, row-major from the top-left.
    pub rgba: Vec<[f32; 4]>,
}

/// Errors of image writing, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// Writing (or encoding) failed.
    #[error("cannot write image {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// 8-bit value of a linear channel: clamp to [0, 1], ×255, round half away from zero.
/// NaN maps to 0.
#[inline]
pub fn to_u8(v: f32) -> u8 {
    let c = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    (c * 255.0).round() as u8
}

impl FloatImage {
    /// A `width × height` image filled with `value`.
    pub fn new(width: u32, height: u32, value: [f32; 4]) -> Self {
        Self {
            width,
            height,
            rgba: vec![value; width as usize * height as usize],
        }
    }

    /// The pixel at column `u`, row `v` (row 0 at the top).
    pub fn get(&self, u: u32, v: u32) -> [f32; 4] {
        self.rgba[v as usize * self.width as usize + u as usize]
    }

    /// Linear RGB8 bytes, row 0 first (docs/formats.md#output-images).
    pub fn to_rgb8(&self) -> Vec<u8> {
        self.rgba
            .iter()
            .flat_map(|p| [to_u8(p[0]), to_u8(p[1]), to_u8(p[2])])
            .collect()
    }

    /// Linear RGBA8 bytes, row 0 first.
    pub fn to_rgba8(&self) -> Vec<u8> {
        self.rgba.iter().flat_map(|p| p.map(to_u8)).collect()
    }

    /// PNG bytes: 8-bit RGB (or RGBA with `alpha`), linear values, no gamma chunk
    /// conversion applied to the data.
    ///
    /// # Errors
    /// Encoding errors (not expected for valid sizes).
    pub fn png_bytes(&self, alpha: bool) -> Result<Vec<u8>, String> {
        use image::ImageEncoder;
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        let (data, ty) = if alpha {
            (self.to_rgba8(), image::ExtendedColorType::Rgba8)
        } else {
            (self.to_rgb8(), image::ExtendedColorType::Rgb8)
        };
        enc.write_image(&data, self.width, self.height, ty)
            .map_err(|e| e.to_string())?;
        Ok(out)
    }

    /// Writes an 8-bit PNG (docs/formats.md#output-images): RGB unless `alpha`.
    ///
    /// # Errors
    /// [`ImageError::Write`] naming the file.
    pub fn write_png(&self, path: &Path, alpha: bool) -> Result<(), ImageError> {
        let err = |message: String| ImageError::Write {
            path: path.display().to_string(),
            message,
        };
        let bytes = self.png_bytes(alpha).map_err(err)?;
        write_atomic(path, &bytes).map_err(|e| err(e.to_string()))
    }

    /// PFM bytes: `PF` (RGB, alpha dropped), little-endian (scale −1), rows stored bottom
    /// to top as the format requires.
    pub fn pfm_bytes(&self) -> Vec<u8> {
        let mut out = format!("PF\n{} {}\n-1.0\n", self.width, self.height).into_bytes();
        let w = self.width as usize;
        for row in self.rgba.chunks(w.max(1)).rev() {
            for p in row {
                for c in &p[..3] {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        out
    }

    /// Writes a PFM file (float RGB, see [`FloatImage::pfm_bytes`]).
    ///
    /// # Errors
    /// [`ImageError::Write`] naming the file.
    pub fn write_pfm(&self, path: &Path) -> Result<(), ImageError> {
        write_atomic(path, &self.pfm_bytes()).map_err(|e| ImageError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }

    /// NumPy `.npy` (format 1.0) bytes: a C-order little-endian float32 array of shape
    /// (height, width, 4), row 0 at the top (so `np.load(f)[0, 0]` is the top-left pixel).
    pub fn npy_bytes(&self) -> Vec<u8> {
        crate::io::npy_f32_bytes(
            &[self.height as usize, self.width as usize, 4],
            self.rgba
                .iter()
                .flat_map(|p| p.iter().copied())
                .collect::<Vec<_>>()
                .into_iter(),
        )
    }

    /// Writes a `.npy` file (see [`FloatImage::npy_bytes`]).
    ///
    /// # Errors
    /// [`ImageError::Write`] naming the file.
    pub fn write_npy(&self, path: &Path) -> Result<(), ImageError> {
        write_atomic(path, &self.npy_bytes()).map_err(|e| ImageError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        })
    }
}
