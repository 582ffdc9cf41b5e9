//! Tactile images of phytac: RGB8 images, PNG and JPEG coding, area
//! resizing, the viridis colour map, SSIM ([`ssim`]), and SVG line plots
//! ([`plot`]).
//!
//! Contact-depth images of the real Phy-Tac sample are viridis renderings of
//! the surface height under the pad, black where the pad sees no surface; the
//! same encoding is produced here so simulated, ranked and real depth images
//! are interchangeable inputs of the goal model.
//!
//! Every crate of the workspace that touches pixels uses this one: the
//! networks, the grasp geometry, the data set, the simulator and the service.

pub mod bars;
mod jpeg_dc;
pub mod plot;
mod png_rows;
pub mod resampler;
pub mod ssim;

/// The tests' pseudo-random source: one xorshift32 step on `state`,
/// returning the new state (Marsaglia 2003; deterministic, no seed file).
#[cfg(test)]
fn xorshift(state: &mut u32) -> u32 {
    *state ^= *state << 13;
    *state ^= *state >> 17;
    *state ^= *state << 5;
    *state
}

use std::io::Cursor;

/// Errors of image coding.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// Width or height is zero, or the pixel buffer has the wrong length.
    #[error("bad image shape: {0}")]
    Shape(String),
    /// The PNG decoder rejected the bytes.
    #[error("PNG decode failed: {0}")]
    Png(String),
    /// The JPEG decoder rejected the bytes.
    #[error("JPEG decode failed: {0}")]
    Jpeg(String),
    /// The bytes are neither a PNG nor a JPEG.
    #[error("neither a PNG nor a JPEG (unknown file signature)")]
    UnknownFormat,
    /// The image is valid but its pixels are not colour ([`RgbImage::decode`]).
    #[error("{format} of colour type {colour}: a tactile image must be colour (RGB; RGBA's alpha is ignored)")]
    NotColour {
        /// "PNG" or "JPEG".
        format: &'static str,
        /// The colour type found.
        colour: String,
    },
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

/// The first bytes of every PNG file.
const PNG_SIGNATURE: &[u8] = &[0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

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
            .map_err(|e| ImageError::Png(e.to_string()))?;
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
            .map_err(|e| ImageError::Png(e.to_string()))?;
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
            n => return Err(ImageError::Png(format!("unsupported channel count {n}"))),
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
        let wx = RowTaps::new(sw, dw);
        let wy = resample_weights(sh, dh);
        // Rows first (width), in f32.
        let mut tmp = vec![0f32; sh * dw * 3];
        for (y, line) in tmp.chunks_exact_mut(dw * 3).enumerate() {
            wx.fold(&self.data[y * sw * 3..(y + 1) * sw * 3], 3, line);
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
    /// Width and height of a PNG or JPEG from its header, without decoding
    /// its pixels (a few hundred bytes read). Errors as [`Self::decode`].
    pub fn encoded_size(bytes: &[u8]) -> Result<(u32, u32), ImageError> {
        Ok(match Header::read(bytes)? {
            Header::Png { width, height, .. } => (width, height),
            Header::Jpeg { info, .. } => (u32::from(info.width), u32::from(info.height)),
        })
    }

    /// Decodes a PNG or a JPEG (by its signature) holding a colour image
    /// into RGB8, as the wire takes tactile images: PNG of colour type RGB,
    /// RGBA (alpha ignored: the data set's contact-depth maps carry one)
    /// or palette, 8 or 16 bits; colour JPEG. Grey images, whose channels
    /// the networks cannot read a tactile image from, and CMYK JPEGs are
    /// refused ([`ImageError::NotColour`]), as are images over
    /// `max_pixels`, before their buffer is allocated. Errors name the
    /// format. Files read from a data set go through the lenient
    /// [`Self::from_png`] instead.
    pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<Self, ImageError> {
        Self::decode_at_least(bytes, max_pixels, None)
    }

    /// [`Self::decode`] for an image that will be shrunk to `width ×
    /// height`: a JPEG is decoded by the scaled inverse DCT at the smallest
    /// of 1/8, 1/4, 1/2 and 1 that still covers that size on both axes
    /// (each 8 × 8 block reduced to 1, 2 or 4 pixels square, its
    /// coefficients' low frequencies: an area average), which skips most
    /// of the decoding work; the result is then at least `width × height`
    /// unless the image is smaller. At 1/8 a baseline colour JPEG is read
    /// from its DC coefficients alone (the AC codes skipped, not decoded):
    /// what the general decoder gives at 1/8, for less work. An
    /// 8-bit RGB or RGBA PNG, not interlaced, is decoded row by row
    /// straight to exactly `width × height`, each row folded into the area
    /// average as it is inflated ([`resampler::RowResampler`]: within a
    /// level of decoding whole and [`Self::resize`], without building the
    /// full frame); other PNGs are decoded whole.
    pub fn decode_for(
        bytes: &[u8],
        max_pixels: u64,
        width: u32,
        height: u32,
    ) -> Result<Self, ImageError> {
        Self::decode_at_least(bytes, max_pixels, Some((width, height)))
    }

    fn decode_at_least(
        bytes: &[u8],
        max_pixels: u64,
        target: Option<(u32, u32)>,
    ) -> Result<Self, ImageError> {
        let (mut dec, info) = match Header::read(bytes)? {
            Header::Png { colour, .. } => {
                if matches!(
                    colour,
                    png::ColorType::Grayscale | png::ColorType::GrayscaleAlpha
                ) {
                    return Err(ImageError::NotColour {
                        format: "PNG",
                        colour: format!("{colour:?}"),
                    });
                }
                if let Some((w, h)) = target {
                    if let Some(img) = png_rows::decode_shrunk(bytes, max_pixels, w, h)? {
                        return Ok(img);
                    }
                }
                return Self::from_png(bytes, max_pixels);
            }
            Header::Jpeg { decoder, info } => (decoder, info),
        };
        if info.pixel_format != jpeg_decoder::PixelFormat::RGB24 {
            return Err(ImageError::NotColour {
                format: "JPEG",
                colour: format!("{:?}", info.pixel_format),
            });
        }
        let (width, height) = (u32::from(info.width), u32::from(info.height));
        if u64::from(width) * u64::from(height) > max_pixels {
            return Err(ImageError::TooLarge {
                width,
                height,
                limit: max_pixels,
            });
        }
        let (mut out_w, mut out_h) = (width, height);
        if let Some((tw, th)) = target {
            // The decoder picks the smallest scale at which *either* axis
            // reaches the request; asking for exactly the scaled size of
            // the smallest scale that covers both keeps both covered.
            let scaled = |len: u32, num: u32| (len * num).div_ceil(8);
            if let Some(num) = [1u32, 2, 4]
                .into_iter()
                .find(|&n| scaled(width, n) >= tw && scaled(height, n) >= th)
            {
                let (w, h) = (scaled(width, num), scaled(height, num));
                if num == 1 {
                    if let Some(img) = jpeg_dc::decode_eighth(bytes)
                        .filter(|img| (img.width, img.height) == (w, h))
                    {
                        return Ok(img);
                    }
                }
                let (sw, sh) = dec
                    .scale(w as u16, h as u16)
                    .map_err(|e| ImageError::Jpeg(e.to_string()))?;
                (out_w, out_h) = (u32::from(sw), u32::from(sh));
            }
        }
        let pixels = dec.decode().map_err(|e| ImageError::Jpeg(e.to_string()))?;
        RgbImage::new(out_w, out_h, pixels)
    }
}

/// What a PNG's or JPEG's header says, read without decoding pixels.
enum Header<'a> {
    Png {
        width: u32,
        height: u32,
        colour: png::ColorType,
    },
    Jpeg {
        // Boxed: the decoder's state is a few kB, the PNG variant a few
        // bytes.
        decoder: Box<jpeg_decoder::Decoder<Cursor<&'a [u8]>>>,
        info: jpeg_decoder::ImageInfo,
    },
}

impl<'a> Header<'a> {
    /// The format by its signature, then its header.
    fn read(bytes: &'a [u8]) -> Result<Self, ImageError> {
        if bytes.starts_with(PNG_SIGNATURE) {
            let reader = png::Decoder::new(Cursor::new(bytes))
                .read_info()
                .map_err(|e| ImageError::Png(e.to_string()))?;
            let info = reader.info();
            return Ok(Header::Png {
                width: info.width,
                height: info.height,
                colour: info.color_type,
            });
        }
        if !bytes.starts_with(&[0xff, 0xd8, 0xff]) {
            return Err(ImageError::UnknownFormat);
        }
        let mut decoder = jpeg_decoder::Decoder::new(Cursor::new(bytes));
        decoder
            .read_info()
            .map_err(|e| ImageError::Jpeg(e.to_string()))?;
        let info = decoder
            .info()
            .ok_or_else(|| ImageError::Jpeg("no header".into()))?;
        Ok(Header::Jpeg {
            decoder: Box::new(decoder),
            info,
        })
    }
}

/// The taps of a 1-D resampling along rows, flat: for output `x`, input
/// pixels `start[x]..start[x] + weights of x` with `weights[offset[x]..
/// offset[x + 1]]`, the terms in the order [`resample_weights`] gives them
/// (so every path that folds rows with it sums alike, to the bit).
pub(crate) struct RowTaps {
    start: Vec<usize>,
    offset: Vec<usize>,
    weights: Vec<f32>,
}

impl RowTaps {
    /// The taps from `src` to `dst` pixels a row. O(src + dst).
    pub(crate) fn new(src: usize, dst: usize) -> Self {
        let mut taps = Self {
            start: Vec::with_capacity(dst),
            offset: vec![0],
            weights: Vec::new(),
        };
        for t in resample_weights(src, dst) {
            // Taps are consecutive input pixels (an area's cover, or a
            // bilinear pair).
            taps.start.push(t.first().map_or(0, |&(i, _)| i));
            debug_assert!(t.windows(2).all(|p| p[1].0 == p[0].0 + 1));
            taps.weights.extend(t.iter().map(|&(_, w)| w));
            taps.offset.push(taps.weights.len());
        }
        taps
    }

    /// Resamples one row of `bpp`-byte pixels (the first three bytes of
    /// each are R, G, B) into `out`, 3 floats a pixel. O(taps).
    pub(crate) fn fold(&self, row: &[u8], bpp: usize, out: &mut [f32]) {
        match bpp {
            4 => self.fold_pixels::<4>(row, out),
            _ => self.fold_pixels::<3>(row, out),
        }
    }

    /// [`Self::fold`] of a row of RGB floats (3 a pixel).
    pub(crate) fn fold_floats(&self, row: &[f32], out: &mut [f32]) {
        for (x, px) in out.chunks_exact_mut(3).enumerate() {
            let weights = &self.weights[self.offset[x]..self.offset[x + 1]];
            let first = self.start[x] * 3;
            let src = &row[first..first + weights.len() * 3];
            let mut acc = [0f32; 3];
            for (&w, p) in weights.iter().zip(src.chunks_exact(3)) {
                acc[0] += w * p[0];
                acc[1] += w * p[1];
                acc[2] += w * p[2];
            }
            px.copy_from_slice(&acc);
        }
    }

    fn fold_pixels<const BPP: usize>(&self, row: &[u8], out: &mut [f32]) {
        for (x, px) in out.chunks_exact_mut(3).enumerate() {
            let weights = &self.weights[self.offset[x]..self.offset[x + 1]];
            let first = self.start[x] * BPP;
            let src = &row[first..first + weights.len() * BPP];
            let mut acc = [0f32; 3];
            for (&w, p) in weights.iter().zip(src.chunks_exact(BPP)) {
                acc[0] += w * f32::from(p[0]);
                acc[1] += w * f32::from(p[1]);
                acc[2] += w * f32::from(p[2]);
            }
            px.copy_from_slice(&acc);
        }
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
            Err(ImageError::Png(_))
        ));
        let img = RgbImage::new(10, 10, vec![0; 300]).expect("shape");
        let png = img.to_png().expect("encode");
        assert!(matches!(
            RgbImage::from_png(&png, 99),
            Err(ImageError::TooLarge { .. })
        ));
    }

    fn png_of(colour: png::ColorType, width: u32, height: u32, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(colour);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("header");
        w.write_image_data(data).expect("data");
        drop(w);
        out
    }

    fn jpeg_of(colour: jpeg_encoder::ColorType, width: u16, height: u16, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        jpeg_encoder::Encoder::new(&mut out, 100)
            .encode(data, width, height, colour)
            .expect("jpeg");
        out
    }

    /// The wire takes colour: RGB and RGBA PNGs (alpha dropped) and colour
    /// JPEGs decode to their pixels; grey PNGs and JPEGs are refused as
    /// not colour, whatever their size; corrupt JPEGs are named JPEG.
    #[test]
    fn the_wire_decoder_takes_colour_images_and_names_what_it_refuses() {
        let rgb: Vec<u8> = (0..4 * 3 * 3).map(|i| (i * 11 % 256) as u8).collect();
        let rgba: Vec<u8> = rgb
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], p[2], 7])
            .collect();
        let expect = RgbImage::new(4, 3, rgb.clone()).expect("shape");
        let from_rgb = RgbImage::decode(&png_of(png::ColorType::Rgb, 4, 3, &rgb), 1 << 20);
        assert_eq!(from_rgb.expect("RGB PNG"), expect);
        let from_rgba = RgbImage::decode(&png_of(png::ColorType::Rgba, 4, 3, &rgba), 1 << 20);
        assert_eq!(from_rgba.expect("RGBA PNG"), expect);

        let grey = png_of(png::ColorType::Grayscale, 4, 3, &[90; 12]);
        let err = RgbImage::decode(&grey, 1 << 20).expect_err("grey PNG refused");
        assert!(
            matches!(err, ImageError::NotColour { format: "PNG", .. }),
            "{err}"
        );
        assert!(
            RgbImage::from_png(&grey, 1 << 20).is_ok(),
            "files may be grey"
        );

        // A flat colour survives JPEG within its rounding.
        let flat: Vec<u8> = [200u8, 60, 30].repeat(16 * 16);
        let jpeg = jpeg_of(jpeg_encoder::ColorType::Rgb, 16, 16, &flat);
        let back = RgbImage::decode(&jpeg, 1 << 20).expect("colour JPEG");
        assert_eq!((back.width, back.height), (16, 16));
        for (a, b) in back.data.iter().zip(&flat) {
            assert!((i16::from(*a) - i16::from(*b)).abs() <= 3, "{a} vs {b}");
        }
        let grey_jpeg = jpeg_of(jpeg_encoder::ColorType::Luma, 16, 16, &[90; 256]);
        let err = RgbImage::decode(&grey_jpeg, 1 << 20).expect_err("grey JPEG refused");
        assert!(
            matches!(err, ImageError::NotColour { format: "JPEG", .. }),
            "{err}"
        );
        let err = RgbImage::decode(&jpeg, 255).expect_err("over the pixel cap");
        assert!(
            matches!(
                err,
                ImageError::TooLarge {
                    width: 16,
                    height: 16,
                    ..
                }
            ),
            "{err}"
        );

        let mut corrupt = jpeg[..40].to_vec();
        corrupt.extend_from_slice(&[0x55; 40]);
        let err = RgbImage::decode(&corrupt, 1 << 20).expect_err("corrupt JPEG");
        assert!(err.to_string().starts_with("JPEG decode failed"), "{err}");
        let err = RgbImage::decode(b"GIF89a....", 1 << 20).expect_err("unknown");
        assert!(matches!(err, ImageError::UnknownFormat), "{err}");
    }

    /// A JPEG decoded for a small target by the scaled IDCT covers the
    /// target on both axes and, shrunk to it, matches the whole decode
    /// shrunk the same way within a few levels.
    #[test]
    fn a_jpeg_decoded_for_a_small_target_matches_the_whole_decode() {
        let (w, h) = (400u32, 700u32);
        let data: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let r = ((x - 200.0).powi(2) + (y - 350.0).powi(2)).sqrt();
                let v = 110.0 + 60.0 * (-r * r / 9000.0).exp();
                [v as u8, (220.0 - v) as u8, (v * 0.5) as u8]
            })
            .collect();
        let jpeg = jpeg_of(jpeg_encoder::ColorType::Rgb, w as u16, h as u16, &data);
        for (tw, th) in [(32, 56), (100, 175), (60, 60), (400, 700)] {
            let small = RgbImage::decode_for(&jpeg, 1 << 20, tw, th).expect("scaled");
            assert!(
                small.width >= tw && small.height >= th,
                "{}x{} for {tw}x{th}",
                small.width,
                small.height
            );
            let whole = RgbImage::decode(&jpeg, 1 << 20).expect("whole");
            let (a, b) = (
                small.resize(tw, th).expect("resize"),
                whole.resize(tw, th).expect("resize"),
            );
            let diffs: Vec<i32> = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(x, y)| (i32::from(*x) - i32::from(*y)).abs())
                .collect();
            let mean = diffs.iter().sum::<i32>() as f64 / diffs.len() as f64;
            assert!(
                mean < 1.0 && diffs.iter().all(|&d| d <= 6),
                "{tw}x{th}: mean {mean}, max {:?}",
                diffs.iter().max()
            );
        }
        let scaled = RgbImage::decode_for(&jpeg, 1 << 20, 32, 56).expect("scaled");
        assert_eq!((scaled.width, scaled.height), (50, 88), "1/8 of 400 × 700");
    }
}
