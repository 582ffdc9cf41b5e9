//! Resizing an image that arrives a row at a time, as a decoder yields it:
//! the area average of [`RgbImage::resize`] (bilinear along an axis that
//! grows), without the full-size image.
//!
//! Shrinking vertically, each source row is added into the full-width
//! sums of the (at most two) output rows it covers, one vector pass over
//! the row, and an output row is resampled along its width once
//! complete: far fewer operations than `resize`'s rows-first passes,
//! which resample every source row along its width
//! (`examples/decode_cost.rs` measures both). The terms
//! are the same but summed in another order, so results agree with
//! `resize` to within one level, not to the bit; the data set and
//! training keep `resize`, the wire's frames take this.

use crate::{resample_weights, ImageError, RgbImage, RowTaps};

/// Folds rows, top to bottom, into a `width × height` RGB8 image; see the
/// module docs. Memory: two full-width rows of sums (shrinking) or the
/// output's sums (growing), never the source image.
pub struct RowResampler {
    width: u32,
    height: u32,
    /// Bytes a source pixel (3 RGB, 4 RGBA: alpha ignored).
    bpp: usize,
    wx: RowTaps,
    /// (source row, output row, weight), by source row, then output row.
    feeds: Vec<(usize, usize, f32)>,
    next_feed: usize,
    /// Source rows pushed.
    rows: usize,
    out: Vec<f32>,
    fold: Fold,
}

enum Fold {
    /// Shrinking vertically: an output row's sources end before those of
    /// the row two below begin, so two accumulators, `(output row,
    /// full-width sums)`, taken in turn, hold every row in progress.
    ColumnsFirst {
        slots: [(Option<usize>, Vec<f32>); 2],
    },
    /// Growing vertically: a source row feeds many output rows; each row
    /// is resampled along its width first, then added into each.
    RowsFirst { line: Vec<f32> },
}

impl RowResampler {
    /// From `src_width × src_height` pixels of `bpp` bytes (3 or 4) to
    /// `width × height`. O(source and output sizes) to set up.
    pub fn new(src_width: u32, src_height: u32, width: u32, height: u32, bpp: usize) -> Self {
        let (sw, sh) = (src_width as usize, src_height as usize);
        let (dw, dh) = (width as usize, height as usize);
        let mut feeds: Vec<(usize, usize, f32)> = resample_weights(sh, dh)
            .into_iter()
            .enumerate()
            .flat_map(|(o, taps)| taps.into_iter().map(move |(i, w)| (i, o, w)))
            .collect();
        feeds.sort_by_key(|&(i, _, _)| i);
        let fold = if dh <= sh {
            Fold::ColumnsFirst {
                slots: [(None, vec![0f32; sw * 3]), (None, vec![0f32; sw * 3])],
            }
        } else {
            Fold::RowsFirst {
                line: vec![0f32; dw * 3],
            }
        };
        Self {
            width,
            height,
            bpp: if bpp == 4 { 4 } else { 3 },
            wx: RowTaps::new(sw, dw),
            feeds,
            next_feed: 0,
            rows: 0,
            out: vec![0f32; dh * dw * 3],
            fold,
        }
    }

    /// Adds the next source row (`src_width · bpp` bytes). O(row).
    pub fn push_row(&mut self, row: &[u8]) {
        let y = self.rows;
        self.rows += 1;
        let first = self.next_feed;
        while self
            .feeds
            .get(self.next_feed)
            .is_some_and(|&(i, _, _)| i == y)
        {
            self.next_feed += 1;
        }
        let n = self.width as usize * 3;
        for &(_, o, w) in &self.feeds[first..self.next_feed] {
            match &mut self.fold {
                Fold::ColumnsFirst { slots } => {
                    let (held, sums) = &mut slots[o % 2];
                    if *held != Some(o) {
                        if let Some(done) = held.take() {
                            self.wx
                                .fold_floats(sums, &mut self.out[done * n..(done + 1) * n]);
                        }
                        sums.fill(0.0);
                        *held = Some(o);
                    }
                    if self.bpp == 3 {
                        for (a, &v) in sums.iter_mut().zip(row) {
                            *a += w * f32::from(v);
                        }
                    } else {
                        for (a, p) in sums.chunks_exact_mut(3).zip(row.chunks_exact(self.bpp)) {
                            for (a, &v) in a.iter_mut().zip(p) {
                                *a += w * f32::from(v);
                            }
                        }
                    }
                }
                Fold::RowsFirst { line } => {
                    self.wx.fold(row, self.bpp, line);
                    for (a, &v) in self.out[o * n..(o + 1) * n].iter_mut().zip(line.iter()) {
                        *a += w * v;
                    }
                }
            }
        }
    }

    /// The image, once every source row has been pushed. O(output).
    pub fn finish(mut self) -> Result<RgbImage, ImageError> {
        let n = self.width as usize * 3;
        if let Fold::ColumnsFirst { slots } = &mut self.fold {
            for (held, sums) in slots {
                if let Some(done) = held.take() {
                    self.wx
                        .fold_floats(sums, &mut self.out[done * n..(done + 1) * n]);
                }
            }
        }
        let data = self
            .out
            .into_iter()
            .map(|a| a.round().clamp(0.0, 255.0) as u8)
            .collect();
        RgbImage::new(self.width, self.height, data)
    }
}

impl RgbImage {
    /// [`Self::resize`] by [`RowResampler`]: within one level of it, and
    /// several times faster when shrinking (the wire's frames to the
    /// networks' input). Returns a clone for equal sizes.
    pub fn resize_by_rows(&self, width: u32, height: u32) -> Result<RgbImage, ImageError> {
        if width == 0 || height == 0 {
            return Err(ImageError::Shape(format!(
                "cannot resize to {width}×{height}"
            )));
        }
        if width == self.width && height == self.height {
            return Ok(self.clone());
        }
        let mut resampler = RowResampler::new(self.width, self.height, width, height, 3);
        for row in self.data.chunks_exact(self.width as usize * 3) {
            resampler.push_row(row);
        }
        resampler.finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise(width: u32, height: u32) -> RgbImage {
        let mut state = 0x9e37_79b9_u32;
        let data = (0..width * height * 3)
            .map(|_| (crate::xorshift(&mut state) >> 24) as u8)
            .collect();
        RgbImage::new(width, height, data).expect("shape")
    }

    /// Against `resize`: within one level everywhere, and equal on almost
    /// every pixel, shrinking, growing and mixed.
    #[test]
    fn rows_agree_with_resize_within_a_level() {
        let img = noise(83, 140);
        for (w, h) in [(32, 56), (7, 5), (100, 30), (30, 300), (1, 1), (83, 139)] {
            let a = img.resize_by_rows(w, h).expect("rows");
            let b = img.resize(w, h).expect("resize");
            let diff: Vec<i32> = a
                .data
                .iter()
                .zip(&b.data)
                .map(|(&x, &y)| (i32::from(x) - i32::from(y)).abs())
                .collect();
            assert!(
                diff.iter().all(|&d| d <= 1),
                "{w}×{h}: off by more than a level"
            );
            let off = diff.iter().filter(|&&d| d > 0).count();
            assert!(
                off * 50 <= diff.len().max(50),
                "{w}×{h}: {off} of {} differ",
                diff.len()
            );
        }
    }

    /// A flat image stays flat, and a box filter of an image whose 4 × 4
    /// blocks are flat is exact at a quarter size.
    #[test]
    fn analytic_cases() {
        let flat = RgbImage::new(40, 30, vec![77; 40 * 30 * 3]).expect("shape");
        assert!(flat
            .resize_by_rows(9, 7)
            .expect("rows")
            .data
            .iter()
            .all(|&v| v == 77));
        let blocks: Vec<u8> = (0..40 * 32)
            .flat_map(|i| {
                let (x, y) = (i % 40, i / 40);
                let v = ((x / 4) * 20 + (y / 4) * 3) as u8;
                [v, v / 2, 255 - v]
            })
            .collect();
        let img = RgbImage::new(40, 32, blocks).expect("shape");
        let small = img.resize_by_rows(10, 8).expect("rows");
        for (i, px) in small.data.chunks_exact(3).enumerate() {
            let v = ((i % 10) * 20 + (i / 10) * 3) as u8;
            assert_eq!(px, [v, v / 2, 255 - v], "block {i}");
        }
    }
}
