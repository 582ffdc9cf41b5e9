//! A PNG decoded straight to a smaller size: each row is inflated,
//! unfiltered and folded into the output's accumulators before the next
//! is read, so the full-size frame is never built.
//!
//! The servo reads a native 400 × 700 sensor frame at 32 × 56. Decoding it
//! whole (the `png` crate's frame, a copy to RGB, then [`RgbImage::resize`])
//! cost several times what inflating the same stream does;
//! `examples/decode_cost.rs` measures what this path saves
//! (docs/benchmarks.md has the figures). Rows are
//! folded by [`RowResampler`]: the same image, to within a level, as
//! decoding whole and resizing, and the same as [`RgbImage::resize_by_rows`]
//! of the decoded image, to the bit.
//!
//! Taken: 8-bit RGB and RGBA (alpha ignored), not interlaced, the kinds a
//! camera pipeline writes. Everything else (palette, 16-bit, Adam7) is
//! left to the whole decode ([`decode_shrunk`] answers `None`).

use crate::resampler::RowResampler;
use crate::{ImageError, RgbImage, PNG_SIGNATURE};

/// Back-references in a zlib stream reach at most this far.
const WINDOW: usize = 32 * 1024;

fn bad(msg: impl Into<String>) -> ImageError {
    ImageError::Png(msg.into())
}

/// The header and the compressed data of a PNG this path takes.
struct Parsed<'a> {
    width: u32,
    height: u32,
    /// Bytes per pixel: 3 (RGB) or 4 (RGBA).
    bpp: usize,
    /// The IDAT chunks' payloads, in order.
    idat: Vec<&'a [u8]>,
}

fn be32(bytes: &[u8]) -> u32 {
    u32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]])
}

/// Walks the chunks, checking each CRC. `Ok(None)`: a valid PNG of a kind
/// this path leaves to the whole decode.
fn parse(bytes: &[u8]) -> Result<Option<Parsed<'_>>, ImageError> {
    let mut rest = bytes
        .strip_prefix(PNG_SIGNATURE)
        .ok_or_else(|| bad("not a PNG signature"))?;
    let mut header = None;
    let mut idat = Vec::new();
    loop {
        if rest.len() < 12 {
            return Err(bad("the data ends inside a chunk (no IEND)"));
        }
        let len = be32(rest) as usize;
        let kind = &rest[4..8];
        if rest.len() - 12 < len {
            return Err(bad(format!(
                "chunk {:?} of {len} bytes runs past the data's end",
                String::from_utf8_lossy(kind)
            )));
        }
        let body = &rest[8..8 + len];
        let crc = be32(&rest[8 + len..]);
        let mut hasher = crc32fast::Hasher::new();
        hasher.update(kind);
        hasher.update(body);
        if hasher.finalize() != crc {
            return Err(bad(format!(
                "CRC error in chunk {:?}",
                String::from_utf8_lossy(kind)
            )));
        }
        rest = &rest[12 + len..];
        match kind {
            b"IHDR" => {
                if len != 13 {
                    return Err(bad(format!("IHDR of {len} bytes (13 expected)")));
                }
                header = Some((be32(body), be32(&body[4..]), body[8], body[9], body[12]));
            }
            b"IDAT" => idat.push(body),
            b"IEND" => break,
            _ => {}
        }
    }
    let (width, height, depth, colour, interlace) = header.ok_or_else(|| bad("no IHDR chunk"))?;
    if width == 0 || height == 0 {
        return Err(bad(format!("image is {width}×{height}")));
    }
    let bpp = match (depth, colour, interlace) {
        (8, 2, 0) => 3,
        (8, 6, 0) => 4,
        _ => return Ok(None),
    };
    if idat.is_empty() {
        return Err(bad("no IDAT chunk"));
    }
    Ok(Some(Parsed {
        width,
        height,
        bpp,
        idat,
    }))
}

/// Undoes a row's filter in place (`row` without its filter byte; `prev`
/// the previous row, unfiltered, zeros above the first).
fn unfilter(filter: u8, row: &mut [u8], prev: &[u8], bpp: usize) -> Result<(), ImageError> {
    match (filter, bpp) {
        (0, _) => {}
        (2, _) => {
            for (x, &b) in row.iter_mut().zip(prev) {
                *x = x.wrapping_add(b);
            }
        }
        (1, 3) => unfilter_left::<3, 1>(row, prev),
        (3, 3) => unfilter_left::<3, 3>(row, prev),
        (4, 3) => unfilter_left::<3, 4>(row, prev),
        (1, 4) => unfilter_left::<4, 1>(row, prev),
        (3, 4) => unfilter_left::<4, 3>(row, prev),
        (4, 4) => unfilter_left::<4, 4>(row, prev),
        (f, _) if f > 4 => return Err(bad(format!("unknown row filter {f}"))),
        (_, n) => return Err(bad(format!("{n} bytes a pixel"))),
    }
    Ok(())
}

/// Sub (1), Average (3) and Paeth (4), which read the pixel to the left:
/// it is carried in registers, pixel to pixel, rather than read back from
/// the row just written (a store-to-load round trip per byte).
fn unfilter_left<const N: usize, const FILTER: u8>(row: &mut [u8], prev: &[u8]) {
    let mut left = [0u8; N];
    let mut up_left = [0u8; N];
    for (px, up) in row.chunks_exact_mut(N).zip(prev.chunks_exact(N)) {
        for k in 0..N {
            let (a, b, c) = (left[k], up[k], up_left[k]);
            let predictor = match FILTER {
                1 => a,
                3 => ((u16::from(a) + u16::from(b)) / 2) as u8,
                _ => {
                    // The spec's predictor (the one of a, b, c nearest
                    // a + b − c, ties to a then b) in stb_image's
                    // equivalent form: a threshold and two selects, no
                    // branch on pixel data, a short chain from `a`.
                    let threshold = i16::from(c) * 3 - (i16::from(a) + i16::from(b));
                    let (lo, hi) = (a.min(b), a.max(b));
                    let below = if i16::from(hi) <= threshold { lo } else { c };
                    if threshold <= i16::from(lo) {
                        hi
                    } else {
                        below
                    }
                }
            };
            let v = px[k].wrapping_add(predictor);
            px[k] = v;
            left[k] = v;
            up_left[k] = b;
        }
    }
}

/// Decodes `bytes`, a PNG, to exactly `width × height` RGB8 by the area
/// average (bilinear along an axis that grows) of [`RgbImage::resize`],
/// row by row. Refuses images over `max_pixels` before inflating.
/// `Ok(None)`: a PNG of a kind this path does not take (see the module
/// docs). Memory: the compressed data's chunk list, a 128 kB window and
/// the output's accumulators; never the full-size frame. CPU: one pass
/// of inflate and unfilter, and the resize's taps per row.
pub fn decode_shrunk(
    bytes: &[u8],
    max_pixels: u64,
    width: u32,
    height: u32,
) -> Result<Option<RgbImage>, ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Shape(format!(
            "cannot resize to {width}×{height}"
        )));
    }
    let Some(png) = parse(bytes)? else {
        return Ok(None);
    };
    if u64::from(png.width) * u64::from(png.height) > max_pixels {
        return Err(ImageError::TooLarge {
            width: png.width,
            height: png.height,
            limit: max_pixels,
        });
    }
    let (sw, sh) = (png.width as usize, png.height as usize);
    let stride = sw * png.bpp;
    let mut resampler = RowResampler::new(png.width, png.height, width, height, png.bpp);
    let mut prev = vec![0u8; stride];
    let mut row = vec![0u8; stride];

    let mut inflater = fdeflate::Decompressor::new();
    // The window kept behind the write position, unread rows, and room
    // for the inflater to write ahead.
    let mut buf = vec![0u8; 4 * WINDOW + 2 * (stride + 1)];
    let (mut written, mut read) = (0usize, 0usize);
    let (mut chunk, mut in_pos) = (0usize, 0usize);
    for _ in 0..sh {
        while written - read < stride + 1 {
            if inflater.is_done() {
                return Err(bad("image data ends before the last row"));
            }
            if buf.len() - written < WINDOW + stride + 1 {
                // Slide: keep the window behind `written` and every unread
                // byte.
                let keep_from = read.min(written.saturating_sub(WINDOW));
                buf.copy_within(keep_from..written, 0);
                written -= keep_from;
                read -= keep_from;
            }
            let last = chunk + 1 >= png.idat.len();
            let input = png.idat.get(chunk).map_or(&[][..], |c| &c[in_pos..]);
            let (consumed, produced) = inflater
                .read(input, &mut buf, written, last)
                .map_err(|e| bad(format!("inflate: {e:?}")))?;
            in_pos += consumed;
            written += produced;
            if consumed == input.len() && !last {
                chunk += 1;
                in_pos = 0;
            } else if consumed == 0 && produced == 0 {
                return Err(bad("image data ends before the last row"));
            }
        }
        // Unfiltered in a copy: the inflater's back-references read the
        // filtered bytes in `buf`.
        let filter = buf[read];
        row.copy_from_slice(&buf[read + 1..read + 1 + stride]);
        unfilter(filter, &mut row, &prev, png.bpp)?;
        std::mem::swap(&mut row, &mut prev);
        read += stride + 1;
        resampler.push_row(&prev);
    }
    resampler.finish().map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    /// A test pattern with structure at every scale: gradients, a disc,
    /// and pseudo-random noise (every filter sees non-trivial deltas).
    fn pattern(width: u32, height: u32, channels: usize) -> Vec<u8> {
        let mut state = 0x2545_f491_u32;
        let mut data = Vec::with_capacity((width * height) as usize * channels);
        for y in 0..height {
            for x in 0..width {
                crate::xorshift(&mut state);
                let r = (f64::from(x) - f64::from(width) / 3.0)
                    .hypot(f64::from(y) - f64::from(height) / 2.0);
                let disc = if r < f64::from(width.min(height)) / 3.0 {
                    90
                } else {
                    0
                };
                for c in 0..channels {
                    let v = (x * 7 + y * 3 * (c as u32 + 1)) % 160 + disc + (state >> (8 * c)) % 6;
                    data.push(v.min(255) as u8);
                }
            }
        }
        data
    }

    fn encode(
        width: u32,
        height: u32,
        colour: png::ColorType,
        depth: png::BitDepth,
        filter: png::FilterType,
        chunk: usize,
        data: &[u8],
    ) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, width, height);
            enc.set_color(colour);
            enc.set_depth(depth);
            enc.set_filter(filter);
            let mut writer = enc.write_header().expect("header");
            let mut stream = writer.stream_writer_with_size(chunk).expect("stream");
            stream.write_all(data).expect("data");
            stream.finish().expect("finish");
        }
        out
    }

    /// The `png` crate's whole decode, resized by the same row resampler.
    fn whole_then_resized(bytes: &[u8], width: u32, height: u32) -> RgbImage {
        RgbImage::from_png(bytes, u64::MAX)
            .and_then(|i| i.resize_by_rows(width, height))
            .expect("reference decode")
    }

    /// Every filter, RGB and RGBA, IDAT split into small chunks or not,
    /// shrinking, growing and mixed targets: the same bytes as decoding
    /// whole with the `png` crate and resizing by rows (so every row was
    /// inflated and unfiltered right).
    #[test]
    fn rows_equal_the_whole_decode_resized() {
        use png::FilterType as F;
        for (colour, channels) in [(png::ColorType::Rgb, 3), (png::ColorType::Rgba, 4)] {
            for filter in [F::NoFilter, F::Sub, F::Up, F::Avg, F::Paeth] {
                for chunk in [97, 1 << 20] {
                    let (w, h) = (83, 140);
                    let bytes = encode(
                        w,
                        h,
                        colour,
                        png::BitDepth::Eight,
                        filter,
                        chunk,
                        &pattern(w, h, channels),
                    );
                    for (tw, th) in [(32, 56), (7, 5), (83, 140), (100, 30), (1, 1)] {
                        let rows = decode_shrunk(&bytes, u64::MAX, tw, th)
                            .expect("valid")
                            .expect("taken");
                        assert_eq!(
                            rows,
                            whole_then_resized(&bytes, tw, th),
                            "{colour:?} {filter:?} chunk {chunk} to {tw}×{th}"
                        );
                    }
                }
            }
        }
    }

    /// The native sensor frame through `decode_for`, the path the servo
    /// takes: identical to the whole decode resized.
    #[test]
    fn a_sensor_sized_frame_through_decode_for() {
        let (w, h) = (400, 700);
        let img = RgbImage::new(w, h, pattern(w, h, 3)).expect("shape");
        let bytes = img.to_png().expect("png");
        let small = RgbImage::decode_for(&bytes, 1 << 20, 32, 56).expect("decode");
        assert_eq!(small, img.resize_by_rows(32, 56).expect("resize"));
    }

    /// Kinds this path leaves alone (16-bit here) come back `None`, and
    /// `decode_for` still decodes them, whole, for the caller to resize.
    #[test]
    fn other_kinds_fall_back_to_the_whole_decode() {
        let (w, h) = (20, 12);
        let data: Vec<u8> = pattern(w, h, 6);
        let bytes = encode(
            w,
            h,
            png::ColorType::Rgb,
            png::BitDepth::Sixteen,
            png::FilterType::Sub,
            1 << 20,
            &data,
        );
        assert!(decode_shrunk(&bytes, u64::MAX, 5, 3)
            .expect("valid")
            .is_none());
        let img = RgbImage::decode_for(&bytes, u64::MAX, 5, 3).expect("decode");
        assert_eq!((img.width, img.height), (w, h));
        assert_eq!(
            img.resize_by_rows(5, 3).expect("resize"),
            whole_then_resized(&bytes, 5, 3)
        );
    }

    /// Over the cap: refused from the header. Cut short anywhere, or with
    /// a flipped bit: an error, never a panic or a wrong image.
    #[test]
    fn bad_data_is_an_error() {
        let (w, h) = (40, 30);
        let bytes = encode(
            w,
            h,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            png::FilterType::Paeth,
            64,
            &pattern(w, h, 3),
        );
        assert!(matches!(
            decode_shrunk(&bytes, 1199, 8, 6),
            Err(ImageError::TooLarge {
                width: 40,
                height: 30,
                limit: 1199
            })
        ));
        for cut in (0..bytes.len()).step_by(7) {
            assert!(
                decode_shrunk(&bytes[..cut], u64::MAX, 8, 6).is_err(),
                "cut at {cut}"
            );
        }
        for at in (8..bytes.len()).step_by(11) {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0x10;
            match decode_shrunk(&flipped, u64::MAX, 8, 6) {
                Err(_) => {}
                // A flip in a chunk's length field can still leave a
                // valid-looking file only if every CRC matches: never
                // the case for one flipped bit.
                Ok(got) => panic!("flip at {at} accepted: {got:?}"),
            }
        }
    }
}
