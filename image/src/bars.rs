//! Grouped bar charts as PNG images (a person opens them anywhere): the
//! grasp experiment's rates per method and category. Text is drawn with
//! the public-domain 8 × 8 bitmap font of `font8x8`, scaled 2×.
//! O(width · height).

use font8x8::UnicodeFonts;

use crate::{ImageError, RgbImage};

/// One group of bars (e.g. a category), one bar per series.
#[derive(Debug, Clone)]
pub struct BarGroup {
    /// Label under the group.
    pub label: String,
    /// One value per series, in the chart's units.
    pub values: Vec<f64>,
}

/// A grouped bar chart.
#[derive(Debug, Clone, Default)]
pub struct BarChart {
    /// Title above the chart.
    pub title: String,
    /// Y axis label.
    pub y_label: String,
    /// Largest value on the axis (the bars are clipped to it).
    pub y_max: f64,
    /// Legend labels, one per bar of a group.
    pub series: Vec<String>,
    /// The groups.
    pub groups: Vec<BarGroup>,
}

/// Matplotlib's ten "tab10" colours, in an order that sets the first
/// methods apart; a chart of more series repeats them.
const COLOURS: [[u8; 3]; 10] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
    [127, 127, 127],
    [188, 189, 34],
];

/// Glyph scale: 8 × 8 font cells drawn at 16 × 16 px.
const SCALE: usize = 2;
const CELL: usize = 8 * SCALE;

struct Canvas {
    w: usize,
    h: usize,
    data: Vec<u8>,
}

impl Canvas {
    fn rect(&mut self, x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
        for y in y0.min(self.h)..y1.min(self.h) {
            for x in x0.min(self.w)..x1.min(self.w) {
                self.data[(y * self.w + x) * 3..][..3].copy_from_slice(&c);
            }
        }
    }

    /// `text` with its top-left at (x, y), 16 px a character; characters
    /// the font lacks are drawn as '?'.
    fn text(&mut self, x: usize, y: usize, text: &str, c: [u8; 3]) {
        self.text_at_scale(x, y, text, c, SCALE);
    }

    fn text_at_scale(&mut self, x: usize, y: usize, text: &str, c: [u8; 3], scale: usize) {
        for (i, ch) in text.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::LATIN_FONTS.get(ch))
                .or_else(|| font8x8::GREEK_FONTS.get(ch))
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        let px = x + (i * 8 + col) * scale;
                        let py = y + row * scale;
                        self.rect(px, py, px + scale, py + scale, c);
                    }
                }
            }
        }
    }

    fn text_width(text: &str) -> usize {
        text.chars().count() * CELL
    }
}

impl BarChart {
    /// The chart as an RGB image: bars grouped left to right, a legend
    /// above, value labels on the bars, grid lines at fifths of `y_max`.
    pub fn to_image(&self) -> Result<RgbImage, ImageError> {
        let n_series = self.series.len().max(1);
        let bar_w = 22usize;
        let group_w = n_series * bar_w + 40;
        let (left, right, top, bottom) = (90usize, 30usize, 60 + 24 * n_series, 60usize);
        let plot_h = 360usize;
        let w = (left + right + group_w * self.groups.len().max(1))
            .max(left + Canvas::text_width(&self.title) + right);
        let h = top + plot_h + bottom;
        let mut cv = Canvas {
            w,
            h,
            data: vec![255; w * h * 3],
        };
        let black = [0, 0, 0];
        let grey = [210, 210, 210];
        cv.text(left, 12, &self.title, black);
        for (k, label) in self.series.iter().enumerate() {
            let y = 40 + 24 * k;
            cv.rect(left, y, left + CELL, y + CELL, COLOURS[k % COLOURS.len()]);
            cv.text(left + CELL + 8, y, label, black);
        }
        let y_max = if self.y_max > 0.0 { self.y_max } else { 1.0 };
        let y_of = |v: f64| -> usize {
            let f = (v / y_max).clamp(0.0, 1.0);
            top + plot_h - (f * plot_h as f64).round() as usize
        };
        for t in 0..=5 {
            let v = y_max * f64::from(t) / 5.0;
            let y = y_of(v);
            cv.rect(left, y, w - right, y + 1, grey);
            let label = format!("{v:.0}");
            let lx = left.saturating_sub(Canvas::text_width(&label) + 8);
            cv.text(lx, y.saturating_sub(CELL / 2), &label, black);
        }
        cv.text(4, top.saturating_sub(CELL + 4), &self.y_label, black);
        for (g, group) in self.groups.iter().enumerate() {
            let x0 = left + 20 + g * group_w;
            for (k, &v) in group.values.iter().enumerate() {
                let x = x0 + k * bar_w;
                let y = y_of(v);
                if v.is_finite() {
                    cv.rect(
                        x + 2,
                        y,
                        x + bar_w - 2,
                        top + plot_h,
                        COLOURS[k % COLOURS.len()],
                    );
                    // The value above its bar, in the font's own 8 px.
                    let label = format!("{v:.0}");
                    let lw = label.chars().count() * 8;
                    cv.text_at_scale(
                        (x + bar_w / 2).saturating_sub(lw / 2),
                        y.saturating_sub(10),
                        &label,
                        black,
                        1,
                    );
                }
            }
            let lw = Canvas::text_width(&group.label);
            let cx = x0 + (n_series * bar_w) / 2;
            cv.text(
                cx.saturating_sub(lw / 2),
                top + plot_h + 12,
                &group.label,
                black,
            );
        }
        cv.rect(left, top + plot_h, w - right, top + plot_h + 2, black);
        cv.rect(left, top, left + 2, top + plot_h + 2, black);
        RgbImage::new(w as u32, h as u32, cv.data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bars_rise_in_proportion_to_their_values() {
        let chart = BarChart {
            title: "T".into(),
            y_label: "%".into(),
            y_max: 100.0,
            series: vec!["a".into(), "b".into()],
            groups: vec![BarGroup {
                label: "g".into(),
                values: vec![100.0, 50.0],
            }],
        };
        let img = chart.to_image().expect("image");
        let w = img.width as usize;
        // The bars' columns: count coloured pixels down each bar's middle.
        let (left, bar_w) = (90usize, 22usize);
        let column = |k: usize, colour: [u8; 3]| {
            let x = left + 20 + k * bar_w + bar_w / 2;
            (0..img.height as usize)
                .filter(|&y| img.data[(y * w + x) * 3..][..3] == colour)
                .count()
        };
        let (a, b) = (column(0, COLOURS[0]), column(1, COLOURS[1]));
        assert_eq!(a, 360, "a full bar spans the plot");
        assert_eq!(b, 180, "half the value, half the height");
    }
}
