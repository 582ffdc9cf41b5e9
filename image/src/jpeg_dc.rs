//! A baseline JPEG at 1/8 of its size from its DC coefficients alone.
//!
//! At 1/8 scale the inverse DCT of an 8 × 8 block is its DC term: the
//! block's mean. The AC coefficients still have to be read, since their
//! Huffman codes have no fixed length, but they need not be dequantized,
//! reordered or stored: each one is a table lookup and a skip of its bits.
//! That is most of what a general decoder spends at this scale, so a frame
//! that the servo shrinks to 32 × 56 anyway costs a fraction of the
//! general path.
//!
//! What it handles: 8-bit baseline or extended sequential Huffman JPEG,
//! three components, in one interleaved scan or one scan each, YCbCr
//! (JFIF or no colour marker), any integer chroma subsampling, restart
//! intervals. The output is what `jpeg-decoder` gives at 1/8 scale: the
//! same DC rounding (`(dc · q + 1024) / 8`, clamped), libjpeg's triangle
//! ("fancy") chroma upsampling for 2× ratios and nearest for others, and
//! its portable fixed-point BT.601 colour conversion, byte for byte. Its
//! SIMD conversion (SSSE3, NEON; most of each row where the CPU has it)
//! works in 16 bits and rounds a few pixels one level differently; the
//! 20-bit conversion here is the nearer to the exact one. Anything else
//! (progressive, arithmetic coding, Adobe colour transforms, RGB
//! component ids, grey), and any stream it finds malformed, is
//! [`None`]: the caller decodes it with the general decoder, which then
//! gives its own answer or error. O(compressed bytes + output pixels).

use crate::RgbImage;

/// `bytes` decoded at 1/8 scale (each side `ceil(side / 8)`), or `None`
/// when the stream is not one this path decodes (see the module's doc).
pub(crate) fn decode_eighth(bytes: &[u8]) -> Option<RgbImage> {
    if !bytes.starts_with(&[0xff, 0xd8]) {
        return None;
    }
    let mut h = Headers {
        width: 0,
        height: 0,
        components: [Component::default(); 3],
        quant_dc: [None; 4],
        dc_tables: [None, None, None, None],
        ac_tables: [None, None, None, None],
        restart_interval: 0,
    };
    let mut planes: Option<[Vec<u8>; 3]> = None;
    let mut decoded = [false; 3];
    let mut pos = 2;
    loop {
        // Fill bytes (0xff) may precede a marker.
        while *bytes.get(pos)? == 0xff && *bytes.get(pos + 1)? == 0xff {
            pos += 1;
        }
        if *bytes.get(pos)? != 0xff {
            return None;
        }
        let marker = *bytes.get(pos + 1)?;
        if marker == 0xd9 {
            break;
        }
        let len = usize::from(u16::from_be_bytes([
            *bytes.get(pos + 2)?,
            *bytes.get(pos + 3)?,
        ]));
        if len < 2 {
            return None;
        }
        let body = bytes.get(pos + 4..pos + 2 + len)?;
        let next = pos + 2 + len;
        match marker {
            // Baseline and extended sequential, Huffman coded.
            0xc0 | 0xc1 if planes.is_none() => {
                h.read_frame(body)?;
                planes = Some(h.blank_planes());
            }
            0xc4 => h.read_huffman(body)?,
            0xdb => h.read_quant(body)?,
            0xdd => {
                h.restart_interval =
                    usize::from(u16::from_be_bytes([*body.first()?, *body.get(1)?]))
            }
            // Adobe's marker may name another colour transform.
            0xee if body.starts_with(b"Adobe") => return None,
            0xda => {
                let planes = planes.as_mut()?;
                let scan = h.read_scan(body)?;
                for &k in &scan {
                    if std::mem::replace(&mut decoded[k], true) {
                        return None;
                    }
                }
                pos = h.decode_scan(bytes, next, &scan, planes)?;
                continue;
            }
            // Other frame types (progressive, lossless, arithmetic), a
            // second frame, DNL, or a marker out of place.
            0xc0..=0xcf | 0xd0..=0xd8 | 0xdc => return None,
            _ => {}
        }
        pos = next;
    }
    if decoded != [true; 3] {
        return None;
    }
    h.to_rgb(&planes?)
}

/// One component of the frame.
#[derive(Debug, Clone, Copy, Default)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    quant: usize,
    dc_table: usize,
    ac_table: usize,
}

/// What the headers say.
struct Headers {
    width: usize,
    height: usize,
    components: [Component; 3],
    /// The DC entry of each quantization table.
    quant_dc: [Option<u16>; 4],
    dc_tables: [Option<Huffman>; 4],
    ac_tables: [Option<Huffman>; 4],
    restart_interval: usize,
}

impl Headers {
    fn read_frame(&mut self, body: &[u8]) -> Option<()> {
        let (&precision, rest) = body.split_first()?;
        let height = usize::from(u16::from_be_bytes([*rest.first()?, *rest.get(1)?]));
        let width = usize::from(u16::from_be_bytes([*rest.get(2)?, *rest.get(3)?]));
        let count = *rest.get(4)?;
        if precision != 8 || count != 3 || width == 0 || height == 0 {
            return None;
        }
        for (i, c) in self.components.iter_mut().enumerate() {
            let spec = rest.get(5 + 3 * i..8 + 3 * i)?;
            let (h, v) = (usize::from(spec[1] >> 4), usize::from(spec[1] & 15));
            if !(1..=4).contains(&h) || !(1..=4).contains(&v) || spec[2] > 3 {
                return None;
            }
            *c = Component {
                id: spec[0],
                h,
                v,
                quant: usize::from(spec[2]),
                ..Component::default()
            };
        }
        if self.components.map(|c| c.id) == *b"RGB" {
            return None;
        }
        let (h_max, v_max) = self.max_sampling();
        if self
            .components
            .iter()
            .any(|c| h_max % c.h != 0 || v_max % c.v != 0)
        {
            return None;
        }
        (self.width, self.height) = (width, height);
        Some(())
    }

    fn read_huffman(&mut self, mut body: &[u8]) -> Option<()> {
        while !body.is_empty() {
            let class_id = body[0];
            let counts = body.get(1..17)?;
            let total: usize = counts.iter().map(|&c| usize::from(c)).sum();
            let symbols = body.get(17..17 + total)?;
            let table = Huffman::new(counts, symbols)?;
            let id = usize::from(class_id & 15);
            match class_id >> 4 {
                0 => *self.dc_tables.get_mut(id)? = Some(table),
                1 => *self.ac_tables.get_mut(id)? = Some(table),
                _ => return None,
            }
            body = &body[17 + total..];
        }
        Some(())
    }

    fn read_quant(&mut self, mut body: &[u8]) -> Option<()> {
        while !body.is_empty() {
            let precision_id = body[0];
            let id = usize::from(precision_id & 15);
            // Entry 0 in zigzag order is the DC term.
            let (dc, size) = match precision_id >> 4 {
                0 => (u16::from(*body.get(1)?), 65),
                1 => (u16::from_be_bytes([*body.get(1)?, *body.get(2)?]), 129),
                _ => return None,
            };
            *self.quant_dc.get_mut(id)? = Some(dc);
            body = body.get(size..)?;
        }
        Some(())
    }

    /// A scan's header: the components it codes, in its order (all three
    /// interleaved, or one alone), with their tables set.
    fn read_scan(&mut self, body: &[u8]) -> Option<Vec<usize>> {
        let count = usize::from(*body.first()?);
        if count != 1 && count != 3 {
            return None;
        }
        let mut scan = Vec::with_capacity(count);
        for i in 0..count {
            let spec = body.get(1 + 2 * i..3 + 2 * i)?;
            let k = self.components.iter().position(|c| c.id == spec[0])?;
            if scan.contains(&k) {
                return None;
            }
            let c = &mut self.components[k];
            c.dc_table = usize::from(spec[1] >> 4);
            c.ac_table = usize::from(spec[1] & 15);
            scan.push(k);
        }
        let tail = body.get(1 + 2 * count..4 + 2 * count)?;
        // Full spectral selection, no successive approximation: a
        // sequential scan.
        (tail == [0, 63, 0]).then_some(scan)
    }

    fn max_sampling(&self) -> (usize, usize) {
        let h = self.components.iter().map(|c| c.h).max().unwrap_or(1);
        let v = self.components.iter().map(|c| c.v).max().unwrap_or(1);
        (h, v)
    }

    /// MCUs across and down.
    fn mcus(&self) -> (usize, usize) {
        let (h_max, v_max) = self.max_sampling();
        (
            self.width.div_ceil(8 * h_max),
            self.height.div_ceil(8 * v_max),
        )
    }

    /// Each component's block means, one byte a block, over its padded
    /// block grid (MCUs across × h blocks a row), all 0.
    fn blank_planes(&self) -> [Vec<u8>; 3] {
        let (mx, my) = self.mcus();
        let c = &self.components;
        [
            vec![0; mx * c[0].h * my * c[0].v],
            vec![0; mx * c[1].h * my * c[1].v],
            vec![0; mx * c[2].h * my * c[2].v],
        ]
    }

    /// Decodes one scan's entropy-coded data from `start` into `planes`;
    /// returns where the data ends (the next marker). An interleaved scan
    /// goes MCU by MCU, each holding h × v blocks of every component; a
    /// scan of one component goes block by block over that component's
    /// own extent.
    fn decode_scan(
        &self,
        bytes: &[u8],
        start: usize,
        scan: &[usize],
        planes: &mut [Vec<u8>; 3],
    ) -> Option<usize> {
        let (mx, my) = self.mcus();
        let (h_max, v_max) = self.max_sampling();
        let mut tables = Vec::with_capacity(scan.len());
        for &k in scan {
            let c = &self.components[k];
            let quant = i32::from(self.quant_dc.get(c.quant).copied().flatten()?);
            let dc = self.dc_tables.get(c.dc_table)?.as_ref()?;
            let ac = self.ac_tables.get(c.ac_table)?.as_ref()?;
            tables.push((k, dc, ac, quant));
        }
        // Units (MCUs, or blocks of a lone component) across and down.
        let (ux, uy) = match scan {
            &[k] => {
                let c = &self.components[k];
                (
                    (self.width * c.h).div_ceil(h_max).div_ceil(8),
                    (self.height * c.v).div_ceil(v_max).div_ceil(8),
                )
            }
            _ => (mx, my),
        };
        let interleaved = scan.len() > 1;
        let mut bits = Bits::new(bytes, start);
        let mut predictors = [0i16; 3];
        let mut restart = 0u8;
        for unit in 0..ux * uy {
            if self.restart_interval > 0 && unit > 0 && unit % self.restart_interval == 0 {
                bits.restart(restart)?;
                restart = (restart + 1) % 8;
                predictors = [0; 3];
            }
            let (x, y) = (unit % ux, unit / ux);
            for &(k, dc, ac, quant) in &tables {
                let c = &self.components[k];
                let (bh, bv) = if interleaved { (c.h, c.v) } else { (1, 1) };
                let stride = mx * c.h;
                for by in 0..bv {
                    for bx in 0..bh {
                        let diff = bits.dc_diff(dc)?;
                        predictors[k] = predictors[k].wrapping_add(diff);
                        bits.skip_ac(ac)?;
                        let mean = (i32::from(predictors[k]) * quant + 1024) / 8;
                        let at = (y * bv + by) * stride + x * bh + bx;
                        *planes[k].get_mut(at)? = mean.clamp(0, 255) as u8;
                    }
                }
            }
        }
        Some(bits.data_end())
    }

    /// The planes upsampled to the luma grid and converted to RGB.
    fn to_rgb(&self, planes: &[Vec<u8>; 3]) -> Option<RgbImage> {
        let (mx, _) = self.mcus();
        let (h_max, v_max) = self.max_sampling();
        let (out_w, out_h) = (self.width.div_ceil(8), self.height.div_ceil(8));
        // Each component's size at 1/8 scale, and its row stride.
        let sized: Vec<Plane<'_>> = self
            .components
            .iter()
            .zip(planes)
            .map(|(c, data)| Plane {
                data,
                width: (self.width * c.h).div_ceil(h_max * 8),
                height: (self.height * c.v).div_ceil(v_max * 8),
                stride: mx * c.h,
                h_ratio: h_max / c.h,
                v_ratio: v_max / c.v,
            })
            .collect();
        let mut rows = vec![vec![0u8; out_w.max(1) * h_max + 8]; 3];
        let mut out = Vec::with_capacity(out_w * out_h * 3);
        for row in 0..out_h {
            for (p, line) in sized.iter().zip(rows.iter_mut()) {
                p.upsample_row(row, out_w, out_h, line);
            }
            let [y, cb, cr] = &rows[..] else {
                return None;
            };
            for ((&y, &cb), &cr) in y[..out_w].iter().zip(cb).zip(cr) {
                out.extend_from_slice(&ycbcr_to_rgb(y, cb, cr));
            }
        }
        RgbImage::new(out_w as u32, out_h as u32, out).ok()
    }
}

/// One component's block means at 1/8 scale.
struct Plane<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
    h_ratio: usize,
    v_ratio: usize,
}

impl Plane<'_> {
    /// Output row `row` of this component on the luma grid, into `out`
    /// (at least `out_w` values). libjpeg's triangle filter for a ratio of
    /// 2 (3:1 weights of the nearer and farther sample, each axis), nearest
    /// otherwise; a side of one output pixel is not upsampled along.
    fn upsample_row(&self, row: usize, out_w: usize, out_h: usize, out: &mut [u8]) {
        let h2 = self.h_ratio == 2 && out_w != 1;
        let v2 = self.v_ratio == 2 && out_h != 1;
        let h1 = self.h_ratio == 1 || out_w == 1;
        let v1 = self.v_ratio == 1 || out_h == 1;
        let line = |r: usize| &self.data[r * self.stride..];
        if h1 && v1 {
            out[..out_w].copy_from_slice(&line(row)[..out_w]);
        } else if h2 && v1 {
            triangle_row(&line(row)[..self.width], out);
        } else if (h1 || h2) && v2 {
            let near = row / 2;
            let far = if row.is_multiple_of(2) {
                near.saturating_sub(1)
            } else {
                (near + 1).min(self.height - 1)
            };
            let (n, f) = (line(near), line(far));
            if h1 {
                for (o, (&a, &b)) in out[..out_w].iter_mut().zip(n.iter().zip(f)) {
                    *o = ((3 * u32::from(a) + u32::from(b) + 2) >> 2) as u8;
                }
            } else {
                triangle_rows(&n[..self.width], &f[..self.width], out);
            }
        } else {
            let src = line(row / self.v_ratio);
            for (x, o) in out[..self.width * self.h_ratio].iter_mut().enumerate() {
                *o = src[x / self.h_ratio];
            }
        }
    }
}

/// 2× horizontal triangle upsampling of one row.
fn triangle_row(input: &[u8], out: &mut [u8]) {
    let n = input.len();
    if n == 1 {
        out[0] = input[0];
        out[1] = input[0];
        return;
    }
    let at = |i: usize| u32::from(input[i]);
    out[0] = input[0];
    out[1] = ((at(0) * 3 + at(1) + 2) >> 2) as u8;
    for i in 1..n - 1 {
        let centre = 3 * at(i) + 2;
        out[2 * i] = ((centre + at(i - 1)) >> 2) as u8;
        out[2 * i + 1] = ((centre + at(i + 1)) >> 2) as u8;
    }
    out[2 * (n - 1)] = ((at(n - 1) * 3 + at(n - 2) + 2) >> 2) as u8;
    out[2 * (n - 1) + 1] = input[n - 1];
}

/// 2× triangle upsampling on both axes: the nearer row weighted 3 to the
/// farther's 1, then across.
fn triangle_rows(near: &[u8], far: &[u8], out: &mut [u8]) {
    let n = near.len();
    let col = |i: usize| 3 * u32::from(near[i]) + u32::from(far[i]);
    if n == 1 {
        let v = ((col(0) + 2) >> 2) as u8;
        out[0] = v;
        out[1] = v;
        return;
    }
    let mut t1 = col(0);
    out[0] = ((t1 + 2) >> 2) as u8;
    for i in 1..n {
        let t0 = t1;
        t1 = col(i);
        out[2 * i - 1] = ((3 * t0 + t1 + 8) >> 4) as u8;
        out[2 * i] = ((3 * t1 + t0 + 8) >> 4) as u8;
    }
    out[2 * n - 1] = ((t1 + 2) >> 2) as u8;
}

/// BT.601 YCbCr to RGB in 20-bit fixed point (libjpeg-turbo's constants).
fn ycbcr_to_rgb(y: u8, cb: u8, cr: u8) -> [u8; 3] {
    const SHIFT: i32 = 20;
    let fixed = |x: f32| (x * (1 << SHIFT) as f32 + 0.5) as i32;
    let y = i32::from(y) * (1 << SHIFT) + (1 << (SHIFT - 1));
    let (cb, cr) = (i32::from(cb) - 128, i32::from(cr) - 128);
    let clamp = |v: i32| (v >> SHIFT).clamp(0, 255) as u8;
    [
        clamp(y + fixed(1.402) * cr),
        clamp(y - fixed(0.34414) * cb - fixed(0.71414) * cr),
        clamp(y + fixed(1.772) * cb),
    ]
}

/// Bits of a code this long or shorter are looked up in one step.
const LOOKUP_BITS: u32 = 11;

/// A Huffman table: codes up to [`LOOKUP_BITS`] long by lookup, longer
/// ones by the canonical code's per-length bounds.
struct Huffman {
    /// By the next LOOKUP_BITS bits: code length << 8 | symbol; 0 when
    /// the code is longer.
    lookup: Box<[u16; 1 << LOOKUP_BITS]>,
    /// Per length 1..=16: the largest code of that length (−1: none), and
    /// the offset from a code to its symbol's index.
    max_code: [i32; 17],
    offset: [i32; 17],
    symbols: Vec<u8>,
}

impl Huffman {
    /// The canonical code of `counts` (codes per length 1..=16) and
    /// `symbols` (JPEG Annex C); `None` when the counts overflow the code
    /// space.
    fn new(counts: &[u8], symbols: &[u8]) -> Option<Self> {
        let mut lookup = Box::new([0u16; 1 << LOOKUP_BITS]);
        let mut max_code = [-1i32; 17];
        let mut offset = [0i32; 17];
        let mut code = 0u32;
        let mut index = 0usize;
        for len in 1..=16u32 {
            let n = usize::from(counts[len as usize - 1]);
            offset[len as usize] = index as i32 - code as i32;
            for _ in 0..n {
                if code >= 1 << len {
                    return None;
                }
                if len <= LOOKUP_BITS {
                    let shift = LOOKUP_BITS - len;
                    let first = (code << shift) as usize;
                    let entry = (len as u16) << 8 | u16::from(symbols[index]);
                    lookup[first..first + (1 << shift)].fill(entry);
                }
                code += 1;
                index += 1;
            }
            if n > 0 {
                max_code[len as usize] = code as i32 - 1;
            }
            code <<= 1;
        }
        Some(Huffman {
            lookup,
            max_code,
            offset,
            symbols: symbols.to_vec(),
        })
    }
}

/// The entropy-coded data, MSB first, with byte stuffing undone; a marker
/// stops the data (zeros are read past it, as decoders do).
struct Bits<'a> {
    data: &'a [u8],
    pos: usize,
    buf: u64,
    count: u32,
}

impl<'a> Bits<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Bits {
            data,
            pos,
            buf: 0,
            count: 0,
        }
    }

    /// Tops the buffer up to at least 57 bits.
    #[inline]
    fn refill(&mut self) {
        while self.count <= 56 {
            let byte = match self.data.get(self.pos) {
                Some(&0xff) if self.data.get(self.pos + 1) == Some(&0) => {
                    self.pos += 2;
                    0xff
                }
                // A marker (or the end): zeros from here on.
                Some(&0xff) => 0,
                Some(&b) => {
                    self.pos += 1;
                    b
                }
                None => 0,
            };
            self.buf |= u64::from(byte) << (56 - self.count);
            self.count += 8;
        }
    }

    #[inline]
    fn peek(&self, n: u32) -> u32 {
        (self.buf >> (64 - n)) as u32
    }

    #[inline]
    fn consume(&mut self, n: u32) {
        self.buf <<= n;
        self.count -= n;
    }

    /// The next Huffman symbol of `table`; `None` on a code not in it.
    #[inline]
    fn symbol(&mut self, table: &Huffman) -> Option<u8> {
        if self.count < 32 {
            self.refill();
        }
        let entry = table.lookup[self.peek(LOOKUP_BITS) as usize & ((1 << LOOKUP_BITS) - 1)];
        if entry != 0 {
            self.consume(u32::from(entry >> 8));
            return Some(entry as u8);
        }
        let word = self.peek(16) as i32;
        for len in LOOKUP_BITS + 1..=16 {
            let code = word >> (16 - len);
            if code <= table.max_code[len as usize] {
                self.consume(len);
                let index = code + table.offset[len as usize];
                return table.symbols.get(usize::try_from(index).ok()?).copied();
            }
        }
        None
    }

    /// A DC difference: its magnitude category, then that many bits,
    /// sign-extended (JPEG F.2.2.1).
    #[inline]
    fn dc_diff(&mut self, table: &Huffman) -> Option<i16> {
        let size = u32::from(self.symbol(table)?);
        if size == 0 {
            return Some(0);
        }
        if size > 11 {
            return None;
        }
        let v = self.peek(size) as i32;
        self.consume(size);
        let v = if v < 1 << (size - 1) {
            v - (1 << size) + 1
        } else {
            v
        };
        Some(v as i16)
    }

    /// Reads past one block's AC coefficients without keeping them.
    #[inline]
    fn skip_ac(&mut self, table: &Huffman) -> Option<()> {
        let mut k = 1u32;
        while k < 64 {
            let rs = self.symbol(table)?;
            let (run, size) = (u32::from(rs >> 4), u32::from(rs & 15));
            if size == 0 {
                if run != 15 {
                    return Some(());
                }
                k += 16;
            } else {
                // symbol() topped the buffer up to 32 bits and took at most
                // 16: a size of up to 15 is there.
                self.consume(size);
                k += run + 1;
            }
        }
        (k == 64).then_some(())
    }

    /// Where the data ends: the marker the reader stopped at.
    fn data_end(&self) -> usize {
        let mut pos = self.pos;
        while pos < self.data.len() {
            if self.data[pos] == 0xff && self.data.get(pos + 1) != Some(&0) {
                return pos;
            }
            pos += if self.data[pos] == 0xff { 2 } else { 1 };
        }
        pos
    }

    /// At a restart interval's end: drops the partial byte and reads the
    /// expected RSTn marker.
    fn restart(&mut self, n: u8) -> Option<()> {
        // Bytes read ahead of the marker are its interval's padding.
        self.buf = 0;
        self.count = 0;
        while self.data.get(self.pos) == Some(&0xff) && self.data.get(self.pos + 1) == Some(&0xff) {
            self.pos += 1;
        }
        if self.data.get(self.pos..self.pos + 2)? != [0xff, 0xd0 + n] {
            return None;
        }
        self.pos += 2;
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use jpeg_encoder::{ColorType, Encoder, SamplingFactor};

    /// A frame with what a tactile difference image has: a grey level, a
    /// bright blob with coloured rims, fine texture and noise.
    fn frame(w: usize, h: usize, seed: u32) -> Vec<u8> {
        let mut state = seed;
        let mut data = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - 0.4 * w as f64, y as f64 - 0.6 * h as f64);
                let r2 = (dx * dx + dy * dy) / (0.05 * (w * w + h * h) as f64);
                let blob = 120.0 * (-r2).exp();
                let texture = 20.0 * ((x as f64 * 0.9).sin() * (y as f64 * 0.7).cos());
                for c in 0..3 {
                    let rim = 40.0 * (dx * (c as f64 - 1.0)).signum() * (-r2).exp() * r2;
                    let noise = f64::from(crate::xorshift(&mut state) % 9) - 4.0;
                    data.push((100.0 + blob + texture + rim + noise).clamp(0.0, 255.0) as u8);
                }
            }
        }
        data
    }

    fn encode(
        data: &[u8],
        (w, h): (u16, u16),
        quality: u8,
        sampling: SamplingFactor,
        restart: u16,
        optimized: bool,
        progressive: bool,
    ) -> Vec<u8> {
        let mut out = Vec::new();
        let mut enc = Encoder::new(&mut out, quality);
        enc.set_sampling_factor(sampling);
        enc.set_restart_interval(restart);
        enc.set_optimized_huffman_tables(optimized);
        enc.set_progressive(progressive);
        enc.encode(data, w, h, ColorType::Rgb).expect("encode");
        out
    }

    /// The general decoder's answer at 1/8 scale.
    fn reference(jpeg: &[u8]) -> Result<RgbImage, jpeg_decoder::Error> {
        let mut dec = jpeg_decoder::Decoder::new(std::io::Cursor::new(jpeg));
        dec.read_info().expect("header");
        let info = dec.info().expect("info");
        let (w, h) = (info.width.div_ceil(8), info.height.div_ceil(8));
        let (sw, sh) = dec.scale(w, h).expect("scale");
        assert_eq!((sw, sh), (w, h));
        let pixels = dec.decode()?;
        Ok(RgbImage::new(u32::from(sw), u32::from(sh), pixels).expect("image"))
    }

    /// `got` against the general decoder's `want`: the same size, every
    /// byte within one level (its SIMD colour conversion rounds in 16
    /// bits), and at most one byte in a hundred off at all.
    fn assert_alike(got: &RgbImage, want: &RgbImage, what: &str) {
        assert_eq!((got.width, got.height), (want.width, want.height), "{what}");
        let pairs = || got.data.iter().zip(&want.data);
        let worst = pairs().map(|(&a, &b)| a.abs_diff(b)).max().unwrap_or(0);
        let off = pairs().filter(|(a, b)| a != b).count();
        assert!(
            worst <= 1 && off * 100 <= want.data.len(),
            "{what}: {off} of {} bytes differ, by up to {worst}",
            want.data.len()
        );
    }

    #[test]
    fn the_dc_path_gives_the_general_decoders_eighth() {
        let sizes = [
            (400u16, 700u16),
            (203, 357),
            (8, 8),
            (17, 9),
            (1, 1),
            (64, 16),
        ];
        let samplings = [
            SamplingFactor::F_1_1,
            SamplingFactor::F_2_1,
            SamplingFactor::F_1_2,
            SamplingFactor::F_2_2,
            SamplingFactor::F_4_1,
            SamplingFactor::F_4_2,
        ];
        let mut checked = 0;
        for (i, &(w, h)) in sizes.iter().enumerate() {
            let data = frame(usize::from(w), usize::from(h), 7 + i as u32);
            for (j, &sampling) in samplings.iter().enumerate() {
                // (jpeg-encoder's optimized tables with restart intervals
                // make streams neither decoder reads.)
                for (quality, restart, optimized) in [
                    (90, 0, false),
                    (50, 0, true),
                    (100, 3, false),
                    (75, 1, false),
                ] {
                    let jpeg = encode(&data, (w, h), quality, sampling, restart, optimized, false);
                    let want = reference(&jpeg).unwrap_or_else(|e| {
                        panic!("{w}×{h} sampling {j} q{quality} restart {restart}: reference {e}")
                    });
                    let got = decode_eighth(&jpeg).unwrap_or_else(|| {
                        panic!("{w}×{h} sampling {j} q{quality} restart {restart}: not decoded")
                    });
                    assert_alike(
                        &got,
                        &want,
                        &format!("{w}×{h} sampling {j} q{quality} restart {restart}"),
                    );
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, sizes.len() * samplings.len() * 4);
    }

    /// The real sensor's frames (the sample through `PHYTAC_SAMPLE_DIR`),
    /// as a camera's MJPEG would send them: what the general decoder
    /// gives. Skipped, and says so, when the sample is absent.
    #[test]
    fn real_frames_decode_as_the_general_decoder_does() {
        let sample = std::env::var("PHYTAC_SAMPLE_DIR").unwrap_or_else(|_| {
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../shared/data/phy-tac-sample"
            )
            .into()
        });
        let dir = std::path::Path::new(&sample).join("Tool/Screw1/1/L/difference");
        let Ok(entries) = std::fs::read_dir(&dir) else {
            eprintln!(
                "SKIPPED: no real sample at {} (set PHYTAC_SAMPLE_DIR)",
                dir.display()
            );
            return;
        };
        let mut files: Vec<_> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "png"))
            .collect();
        files.sort();
        assert!(!files.is_empty(), "{}: no frames", dir.display());
        let mut checked = 0;
        for path in files.iter().step_by(13) {
            let bytes = std::fs::read(path).expect("read a sample frame");
            let img = RgbImage::from_png(&bytes, 1 << 24).expect("a sample frame");
            let (w, h) = (img.width as u16, img.height as u16);
            for (sampling, quality) in [(SamplingFactor::F_2_2, 90), (SamplingFactor::F_2_1, 75)] {
                let jpeg = encode(&img.data, (w, h), quality, sampling, 0, false, false);
                let want = reference(&jpeg).expect("reference");
                let got = decode_eighth(&jpeg).expect("a baseline colour JPEG");
                assert_alike(&got, &want, &format!("{} q{quality}", path.display()));
                checked += 1;
            }
        }
        assert!(checked >= 2);
    }

    #[test]
    fn streams_it_does_not_decode_are_left_to_the_general_decoder() {
        let data = frame(64, 48, 3);
        let progressive = encode(&data, (64, 48), 90, SamplingFactor::F_2_2, 0, false, true);
        assert!(decode_eighth(&progressive).is_none(), "progressive");
        let mut grey = Vec::new();
        Encoder::new(&mut grey, 90)
            .encode(&[128; 64 * 48], 64, 48, ColorType::Luma)
            .expect("grey");
        assert!(decode_eighth(&grey).is_none(), "one component");
        let baseline = encode(&data, (64, 48), 90, SamplingFactor::F_2_2, 2, false, false);
        assert!(decode_eighth(&baseline).is_some());
        // Truncated anywhere, or with a byte flipped, it is either still a
        // picture of the right size or left to the general decoder; never
        // a panic.
        for cut in (0..baseline.len()).step_by(7) {
            if let Some(img) = decode_eighth(&baseline[..cut]) {
                assert_eq!((img.width, img.height), (8, 6));
            }
        }
        let mut state = 11;
        for _ in 0..300 {
            let mut bad = baseline.clone();
            let at = crate::xorshift(&mut state) as usize % bad.len();
            bad[at] ^= 1 << (crate::xorshift(&mut state) % 8);
            if let Some(img) = decode_eighth(&bad) {
                assert_eq!(img.data.len(), img.width as usize * img.height as usize * 3);
            }
        }
    }
}
