//! Conversions between RGB8 images and network tensors: pixels enter the
//! networks in [-1, 1], channels first.

use candle_core::{Device, Result as CandleResult, Tensor};
use phytac_image::RgbImage;

/// Interleaved RGB8 images of `width × height` → `[B, 3, H, W]` in [-1, 1].
pub fn rgb_batch_to_tensor(
    images: &[&[u8]],
    width: usize,
    height: usize,
    device: &Device,
) -> CandleResult<Tensor> {
    let plane = width * height;
    let mut data = vec![0f32; images.len() * 3 * plane];
    for (b, img) in images.iter().enumerate() {
        if img.len() != 3 * plane {
            candle_core::bail!(
                "image {b} has {} bytes, {width}×{height} RGB needs {}",
                img.len(),
                3 * plane
            );
        }
        let out = &mut data[b * 3 * plane..(b + 1) * 3 * plane];
        for (i, px) in img.chunks_exact(3).enumerate() {
            for c in 0..3 {
                out[c * plane + i] = f32::from(px[c]) / 127.5 - 1.0;
            }
        }
    }
    Tensor::from_vec(data, (images.len(), 3, height, width), device)
}

/// `[B, 3, H, W]` in [-1, 1] → interleaved RGB8 images (clamped, rounded).
pub fn tensor_to_rgb_batch(t: &Tensor) -> CandleResult<Vec<RgbImage>> {
    let (b, c, h, w) = t.dims4()?;
    if c != 3 {
        candle_core::bail!("expected 3 channels, got {c}");
    }
    let data = t
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let plane = h * w;
    (0..b)
        .map(|bi| {
            let src = &data[bi * 3 * plane..(bi + 1) * 3 * plane];
            let mut out = vec![0u8; 3 * plane];
            for i in 0..plane {
                for ch in 0..3 {
                    let v = (src[ch * plane + i] + 1.0) * 127.5;
                    out[i * 3 + ch] = v.round().clamp(0.0, 255.0) as u8;
                }
            }
            RgbImage::new(w as u32, h as u32, out)
                .map_err(|e| candle_core::Error::Msg(e.to_string()))
        })
        .collect()
}
