//! Tactile images of phytac: RGB8 images, PNG and JPEG coding, area
//! resizing, the viridis colour map, and SVG line plots ([`plot`]).
//!
//! Contact-depth images of the real Phy-Tac sample are viridis renderings of
//! the surface height under the pad, black where the pad sees no surface; the
//! same encoding is produced here so simulated, ranked and real depth images
//! are interchangeable inputs of the goal model.
//!
//! Every crate of the workspace that touches pixels uses this one: the
//! networks, the grasp geometry, the data set, the simulator and the service.

pub mod plot;

use std::io::Cursor;

/// Errors of image coding.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// Width or height is zero, or the pixel buffer has the wrong length.
    #[error("bad image shape: {0}")]
    Shape(String),
    /// The PNG decoder rejected the bytes.
    #[error("PNG decode failed: {0}")]
    Decode(String),
    /// The PNG encoder failed (only on I/O of the target buffer).
    #[error("PNG encode failed: {0}")]
    Encode(String),
    /// The image is larger than the caller allowed.
    #[error("image of {width}×{height} exceeds the limit of {limit} pixels")]
    TooLarge {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// The limit in pixels.
        limit: u64,
    },
}

/// An RGB8 image, row-major, top row first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width · height · 3` bytes.
    pub data: Vec<u8>,
}

impl RgbImage {
    /// Wraps a pixel buffer, checking its length. O(1).
    pub fn new(width: u32, height: u32, data: Vec<u8>) -> Result<Self, ImageError> {
        let want = width as usize * height as usize * 3;
        if width == 0 || height == 0 || data.len() != want {
            return Err(ImageError::Shape(format!(
                "{width}×{height} RGB needs {want} bytes, got {}",
                data.len()
            )));
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Encodes as an 8-bit RGB PNG. Costs one pass of deflate over the pixels
    /// (about 1 ms for 80×140 with the fast setting used here).
    pub fn to_png(&self) -> Result<Vec<u8>, ImageError> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::Fast);
            let mut writer = enc
                .write_header()
                .map_err(|e| ImageError::Encode(e.to_string()))?;
            writer
                .write_image_data(&self.data)
                .map_err(|e| ImageError::Encode(e.to_string()))?;
        }
        Ok(out)
    }

    /// Decodes a PNG of any colour type and bit depth into RGB8 (alpha is
    /// dropped, grey is replicated, 16-bit is reduced to its high byte).
    /// Refuses images over `max_pixels` before allocating their buffer.
    pub fn from_png(bytes: &[u8], max_pixels: u64) -> Result<Self, ImageError> {
        let mut dec = png::Decoder::new(Cursor::new(bytes));
        dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = dec
            .read_info()
            .map_err(|e| ImageError::Decode(e.to_string()))?;
        let (width, height) = {
            let info = reader.info();
            (info.width, info.height)
        };
        if u64::from(width) * u64::from(height) > max_pixels {
            return Err(ImageError::TooLarge {
                width,
                height,
                limit: max_pixels,
            });
        }
        let mut buf = vec![0; reader.output_buffer_size()];
        let frame = reader
            .next_frame(&mut buf)
            .map_err(|e| ImageError::Decode(e.to_string()))?;
        let channels = frame.color_type.samples();
        let pixels = frame.width as usize * frame.height as usize;
        let src = &buf[..frame.buffer_size()];
        let mut data = Vec::with_capacity(pixels * 3);
        match channels {
            1 | 2 => {
                for px in src.chunks_exact(channels) {
                    data.extend_from_slice(&[px[0], px[0], px[0]]);
                }
            }
            3 | 4 => {
                for px in src.chunks_exact(channels) {
                    data.extend_from_slice(&px[..3]);
                }
            }
            n => return Err(ImageError::Decode(format!("unsupported channel count {n}"))),
        }
        RgbImage::new(frame.width, frame.height, data)
    }
}

impl RgbImage {
    /// Resamples to `width × height`: an area average (box filter with
    /// fractional coverage) along an axis that shrinks, bilinear with
    /// half-pixel centres along one that grows. Separable, O(pixels ×
    /// footprint). Returns a clone for equal sizes.
    pub fn resize(&self, width: u32, height: u32) -> Result<RgbImage, ImageError> {
        if width == 0 || height == 0 {
            return Err(ImageError::Shape(format!(
                "cannot resize to {width}×{height}"
            )));
        }
        if width == self.width && height == self.height {
            return Ok(self.clone());
        }
        let (sw, sh) = (self.width as usize, self.height as usize);
        let (dw, dh) = (width as usize, height as usize);
        let wx = resample_weights(sw, dw);
        let wy = resample_weights(sh, dh);
        // Rows first (width), in f32.
        let mut tmp = vec![0f32; sh * dw * 3];
        for y in 0..sh {
            for (x, taps) in wx.iter().enumerate() {
                let mut acc = [0f32; 3];
                for &(i, wgt) in taps {
                    let p = (y * sw + i) * 3;
                    for (a, &v) in acc.iter_mut().zip(&self.data[p..p + 3]) {
                        *a += wgt * f32::from(v);
                    }
                }
                tmp[(y * dw + x) * 3..(y * dw + x) * 3 + 3].copy_from_slice(&acc);
            }
        }
        let mut out = vec![0u8; dh * dw * 3];
        for (y, taps) in wy.iter().enumerate() {
            for x in 0..dw {
                let mut acc = [0f32; 3];
                for &(i, wgt) in taps {
                    let p = (i * dw + x) * 3;
                    for (a, &v) in acc.iter_mut().zip(&tmp[p..p + 3]) {
                        *a += wgt * v;
                    }
                }
                let o = (y * dw + x) * 3;
                for (d, a) in out[o..o + 3].iter_mut().zip(acc) {
                    *d = a.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        RgbImage::new(width, height, out)
    }
}

impl RgbImage {
    /// Decodes a PNG or a JPEG (by its signature) into RGB8; grey JPEGs are
    /// replicated, CMYK ones refused. Refuses images over `max_pixels`
    /// before allocating their buffer.
    pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<Self, ImageError> {
        const PNG_SIGNATURE: &[u8] = &[0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];
        if bytes.starts_with(PNG_SIGNATURE) {
            return Self::from_png(bytes, max_pixels);
        }
        if !bytes.starts_with(&[0xff, 0xd8, 0xff]) {
            return Err(ImageError::Decode(
                "neither a PNG nor a JPEG (unknown file signature)".into(),
            ));
        }
        let mut dec = jpeg_decoder::Decoder::new(Cursor::new(bytes));
        dec.read_info()
            .map_err(|e| ImageError::Decode(format!("JPEG: {e}")))?;
        let info = dec
            .info()
            .ok_or_else(|| ImageError::Decode("JPEG: no header".into()))?;
        let (width, height) = (u32::from(info.width), u32::from(info.height));
        if u64::from(width) * u64::from(height) > max_pixels {
            return Err(ImageError::TooLarge {
                width,
                height,
                limit: max_pixels,
            });
        }
        let pixels = dec
            .decode()
            .map_err(|e| ImageError::Decode(format!("JPEG: {e}")))?;
        let data = match info.pixel_format {
            jpeg_decoder::PixelFormat::RGB24 => pixels,
            jpeg_decoder::PixelFormat::L8 => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
            jpeg_decoder::PixelFormat::L16 => pixels
                .chunks_exact(2)
                .flat_map(|v| [v[0], v[0], v[0]])
                .collect(),
            jpeg_decoder::PixelFormat::CMYK32 => {
                return Err(ImageError::Decode("JPEG: CMYK is not supported".into()))
            }
        };
        RgbImage::new(width, height, data)
    }
}

/// Per output index, the (input index, weight) taps of a 1-D resampling
/// from `src` to `dst` samples; weights sum to 1.
fn resample_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            if dst < src {
                let (lo, hi) = (o as f64 * scale, (o + 1) as f64 * scale);
                let mut taps = Vec::new();
                let mut i = lo.floor() as usize;
                while (i as f64) < hi && i < src {
                    let cover = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
                    if cover > 0.0 {
                        taps.push((i, (cover / scale) as f32));
                    }
                    i += 1;
                }
                taps
            } else {
                let c = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (src - 1) as f64);
                let i0 = c.floor() as usize;
                let i1 = (i0 + 1).min(src - 1);
                let f = (c - i0 as f64) as f32;
                if i1 == i0 {
                    vec![(i0, 1.0)]
                } else {
                    vec![(i0, 1.0 - f), (i1, f)]
                }
            }
        })
        .collect()
}

/// The viridis colour map at `t ∈ [0, 1]` (clamped), as 8-bit RGB, from a
/// 1024-entry table built once (O(1), a few ns).
pub fn viridis(t: f64) -> [u8; 3] {
    static TABLE: std::sync::OnceLock<Vec<[u8; 3]>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        (0..1024)
            .map(|i| viridis_exact(f64::from(i) / 1023.0))
            .collect()
    });
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    table[(t * 1023.0 + 0.5) as usize]
}

/// The viridis colour map evaluated directly: a degree-6 polynomial fit of
/// matplotlib's viridis (within 4 levels of 8 bits; 3 at the dark end).
pub fn viridis_exact(t: f64) -> [u8; 3] {
    const C: [[f64; 3]; 7] = [
        [
            0.277_727_327_223_417_7,
            0.005_407_344_544_966_578,
            0.334_099_805_335_306_1,
        ],
        [
            0.105_093_043_108_577_4,
            1.404_613_529_898_575,
            1.384_590_162_594_685,
        ],
        [
            -0.330_861_828_725_556_3,
            0.214_847_559_468_213,
            0.095_095_163_028_236_59,
        ],
        [
            -4.634_230_498_983_486,
            -5.799_100_973_351_585,
            -19.332_440_956_279_87,
        ],
        [
            6.228_269_936_347_081,
            14.179_933_366_805_09,
            56.690_552_600_681_05,
        ],
        [
            4.776_384_997_670_288,
            -13.745_145_377_746_01,
            -65.353_032_633_372_34,
        ],
        [
            -5.435_455_855_934_631,
            4.645_852_612_178_535,
            26.312_435_249_583_2,
        ],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let mut rgb = [0u8; 3];
    for (ch, out) in rgb.iter_mut().enumerate() {
        let mut v = C[6][ch];
        for k in (0..6).rev() {
            v = C[k][ch] + t * v;
        }
        *out = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    }
    rgb
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn viridis_matches_matplotlib_end_points_and_middle() {
        // matplotlib's viridis(0), viridis(0.5), viridis(1) in 8-bit:
        // (68, 1, 84), (33, 145, 140), (253, 231, 37); the fit is within 4.
        let near = |a: [u8; 3], b: [u8; 3]| {
            a.iter()
                .zip(b.iter())
                .all(|(x, y)| (i32::from(*x) - i32::from(*y)).abs() <= 4)
        };
        assert!(near(viridis(0.0), [68, 1, 84]), "{:?}", viridis(0.0));
        assert!(near(viridis(0.5), [33, 145, 140]), "{:?}", viridis(0.5));
        assert!(near(viridis(1.0), [253, 231, 37]), "{:?}", viridis(1.0));
    }

    #[test]
    fn png_round_trip_keeps_pixels() {
        let data: Vec<u8> = (0..7 * 5 * 3).map(|i| (i * 7 % 256) as u8).collect();
        let img = RgbImage::new(7, 5, data).expect("shape");
        let png = img.to_png().expect("encode");
        let back = RgbImage::from_png(&png, 1 << 20).expect("decode");
        assert_eq!(back, img);
    }

    #[test]
    fn corrupt_and_oversize_png_are_errors() {
        assert!(matches!(
            RgbImage::from_png(b"not a png", 1 << 20),
            Err(ImageError::Decode(_))
        ));
        let img = RgbImage::new(10, 10, vec![0; 300]).expect("shape");
        let png = img.to_png().expect("encode");
        assert!(matches!(
            RgbImage::from_png(&png, 99),
            Err(ImageError::TooLarge { .. })
        ));
    }
}
