//! Tactile images on the wire (raw RGB8, PNG, JPEG), shared by the goal and
//! servo RPCs: decoding with a per-image pixel cap and a budget of pixels
//! being decoded at once, resizing to model resolution.

use std::sync::Arc;

use phytac_image::RgbImage;
use phytac_proto::v1 as pb;
use tokio::sync::Semaphore;
use tonic::Status;

/// Default of the largest image a caller may send, pixels
/// (`--max-image-pixels`): 1024 × 1024, sized to the sensor: 3.7 times
/// the native 400 × 700 frame and above a 720p camera's. It bounds what
/// a stream can make the server hold (each stream holds its frame's
/// message twice while it is decoded; docs/benchmarks.md measures 64
/// streams at this cap and at twice it). Raise it for larger sensors.
pub const MAX_IMAGE_PIXELS: u64 = 1024 * 1024;

/// Default budget of pixels being decoded at once across all calls
/// (`--decode-pixel-budget`): 32 Mpx, 115 native 400 × 700 frames; the
/// decoders hold several bytes a pixel at their peak, so this bounds
/// decoding memory to a few hundred MB, well inside a 2 GiB pod.
pub const DECODE_PIXEL_BUDGET: u64 = 32 * 1024 * 1024;

/// What images may cost: a cap per image and a budget of pixels being
/// decoded at once. Cheap to clone (one `Arc`).
#[derive(Debug, Clone)]
pub struct ImageLimits {
    max_pixels: u64,
    budget: u64,
    in_flight: Arc<Semaphore>,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self::new(MAX_IMAGE_PIXELS, DECODE_PIXEL_BUDGET)
    }
}

impl ImageLimits {
    /// At most `max_pixels` an image and `budget` pixels being decoded at
    /// once (the budget is raised to one image's cap if below it).
    pub fn new(max_pixels: u64, budget: u64) -> Self {
        let max_pixels = max_pixels.max(1);
        let budget = budget.max(max_pixels).min(Semaphore::MAX_PERMITS as u64);
        Self {
            max_pixels,
            budget,
            in_flight: Arc::new(Semaphore::new(budget as usize)),
        }
    }

    /// The cap of one image, pixels.
    pub fn max_pixels(&self) -> u64 {
        self.max_pixels
    }

    /// Decodes a wire image (raw RGB8, PNG or JPEG) and resizes it to
    /// `width × height`. Errors name `field`: INVALID_ARGUMENT for a bad
    /// or over-size image, RESOURCE_EXHAUSTED when decoding it now would
    /// take the pixels being decoded past the budget (retry). CPU: the
    /// decode and resize; call it off the async runtime.
    pub fn decode(
        &self,
        img: Option<&pb::Image>,
        field: &str,
        width: u32,
        height: u32,
    ) -> Result<RgbImage, Status> {
        let bad = |msg: String| Status::invalid_argument(format!("{field}: {msg}"));
        let data = img
            .and_then(|i| i.data.as_ref())
            .ok_or_else(|| bad("required".into()))?;
        let (w, h) = match data {
            pb::image::Data::Raw(raw) => (raw.width, raw.height),
            pb::image::Data::Encoded(bytes) if bytes.is_empty() => {
                return Err(bad("encoded image is empty".into()))
            }
            pb::image::Data::Encoded(bytes) => {
                RgbImage::encoded_size(bytes).map_err(|e| bad(e.to_string()))?
            }
        };
        let pixels = u64::from(w) * u64::from(h);
        if w == 0 || h == 0 {
            return Err(bad(format!("image is {w}×{h}")));
        }
        if pixels > self.max_pixels {
            return Err(bad(format!(
                "image of {w}×{h} = {pixels} pixels exceeds the server's cap of {} (--max-image-pixels)",
                self.max_pixels
            )));
        }
        // `pixels` ≤ max_pixels ≤ budget ≤ MAX_PERMITS: fits in u32 permits
        // only up to 4 Gpx, which the cap is far below.
        let permits = u32::try_from(pixels).map_err(|_| bad(format!("{pixels} pixels")))?;
        let _slot = self.in_flight.try_acquire_many(permits).map_err(|_| {
            Status::resource_exhausted(format!(
                "{field}: the server is decoding {} pixels at once already (--decode-pixel-budget); retry",
                self.budget
            ))
        })?;
        let decoded = match data {
            pb::image::Data::Raw(raw) => {
                if raw.channels != 3 {
                    return Err(bad(format!(
                        "raw.channels is {}; only 3 (RGB8) is accepted",
                        raw.channels
                    )));
                }
                if raw.data.len() as u64 != pixels * 3 {
                    return Err(bad(format!(
                        "raw.data has {} bytes; {}×{} RGB8 needs {}",
                        raw.data.len(),
                        raw.width,
                        raw.height,
                        pixels * 3
                    )));
                }
                RgbImage::new(raw.width, raw.height, raw.data.clone())
                    .map_err(|e| bad(e.to_string()))?
            }
            pb::image::Data::Encoded(bytes) => {
                RgbImage::decode_for(bytes, self.max_pixels, width, height)
                    .map_err(|e| bad(e.to_string()))?
            }
        };
        decoded
            .resize(width, height)
            .map_err(|e| bad(e.to_string()))
    }
}

/// A sensor-like test frame: the grey of a gel at rest, a smooth imprint,
/// and a level of noise, as a difference image from a camera compresses.
fn test_frame(width: u32, height: u32) -> Result<RgbImage, phytac_image::ImageError> {
    let mut state = 0x2545_f491_u32;
    let mut data = Vec::with_capacity((width * height * 3) as usize);
    let (cx, cy, r) = (
        f64::from(width) * 0.45,
        f64::from(height) * 0.5,
        f64::from(width.min(height)) * 0.3,
    );
    for y in 0..height {
        for x in 0..width {
            let d = (f64::from(x) - cx).hypot(f64::from(y) - cy) / r;
            let imprint = 60.0 * (-d * d).exp();
            for c in 0..3 {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                let noise = f64::from(state % 5) - 2.0;
                let v = 110.0 + imprint * [1.0, 0.6, -0.4][c] + noise;
                data.push(v.clamp(0.0, 255.0) as u8);
            }
        }
    }
    RgbImage::new(width, height, data)
}

/// What a servo frame costs to decode and resize to `width × height` (the
/// control encoder's input), per encoding and size, cheapest first: the
/// input size itself, the data set's 100 × 175, the native 400 × 700, and
/// for JPEG eight times the input (decoded at 1/8 straight to it). Times
/// are medians of 7 decodes of [`test_frame`] on the calling thread (a few
/// hundred frame decodes' worth of time, once at start-up). An encoding
/// the encoders refuse is left out.
pub fn measure_frame_costs(limits: &ImageLimits, width: u32, height: u32) -> Vec<pb::FrameCost> {
    let mut sizes = vec![(width, height), (100, 175), (400, 700)];
    sizes.dedup();
    let mut kinds: Vec<(&str, u32, u32)> = Vec::new();
    for &(w, h) in &sizes {
        kinds.push(("raw", w, h));
        kinds.push(("png", w, h));
    }
    kinds.push(("jpeg", width * 8, height * 8));
    kinds.push(("jpeg", 400, 700));
    let mut costs: Vec<pb::FrameCost> = kinds
        .into_iter()
        .filter_map(|(encoding, w, h)| {
            let frame = test_frame(w, h).ok()?;
            let data = match encoding {
                "raw" => pb::image::Data::Raw(raw_image_to_pb(&frame)),
                "png" => pb::image::Data::Encoded(frame.to_png().ok()?),
                _ => {
                    let mut out = Vec::new();
                    jpeg_encoder::Encoder::new(&mut out, 90)
                        .encode(
                            &frame.data,
                            u16::try_from(w).ok()?,
                            u16::try_from(h).ok()?,
                            jpeg_encoder::ColorType::Rgb,
                        )
                        .ok()?;
                    pb::image::Data::Encoded(out)
                }
            };
            let bytes = match &data {
                pb::image::Data::Raw(r) => r.data.len(),
                pb::image::Data::Encoded(b) => b.len(),
            } as u64;
            let image = pb::Image { data: Some(data) };
            let mut times: Vec<f64> = (0..7)
                .map(|_| {
                    let t0 = std::time::Instant::now();
                    let ok = limits
                        .decode(Some(&image), "frame.image", width, height)
                        .is_ok();
                    (ok, t0.elapsed().as_secs_f64() * 1e6)
                })
                .filter_map(|(ok, t)| ok.then_some(t))
                .collect();
            if times.len() < 7 {
                return None;
            }
            times.sort_by(f64::total_cmp);
            Some(pb::FrameCost {
                encoding: encoding.to_string(),
                width: w,
                height: h,
                micros: times[3],
                bytes,
            })
        })
        .collect();
    costs.sort_by(|a, b| a.micros.total_cmp(&b.micros));
    costs
}

/// RGB8 image on the wire.
pub fn raw_image_to_pb(img: &RgbImage) -> pb::RawImage {
    pb::RawImage {
        width: img.width,
        height: img.height,
        channels: 3,
        data: img.data.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn raw(width: u32, height: u32) -> pb::Image {
        pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                width,
                height,
                channels: 3,
                data: vec![0; (width * height * 3) as usize],
            })),
        }
    }

    /// An image over the cap is refused by its size (an encoded one from
    /// its header, before any pixel is decoded); one that fits the cap but
    /// not what is left of the budget is RESOURCE_EXHAUSTED until the
    /// budget frees.
    #[test]
    fn the_cap_and_the_budget_bound_what_is_decoded() {
        let limits = ImageLimits::new(1000, 1500);
        let err = limits
            .decode(Some(&raw(40, 26)), "frame.image", 4, 4)
            .expect_err("over");
        assert_eq!(err.code(), tonic::Code::InvalidArgument);
        assert!(
            err.message()
                .starts_with("frame.image: image of 40×26 = 1040 pixels exceeds"),
            "{}",
            err.message()
        );
        let png = RgbImage::new(40, 26, vec![9; 40 * 26 * 3])
            .expect("shape")
            .to_png()
            .expect("png");
        let encoded = pb::Image {
            data: Some(pb::image::Data::Encoded(png)),
        };
        let err = limits
            .decode(Some(&encoded), "goal", 4, 4)
            .expect_err("over");
        assert!(
            err.message().contains("exceeds the server's cap of 1000"),
            "{}",
            err.message()
        );

        let held = limits.in_flight.try_acquire_many(1000).expect("budget");
        let err = limits
            .decode(Some(&raw(25, 25)), "frame.image", 4, 4)
            .expect_err("budget");
        assert_eq!(
            err.code(),
            tonic::Code::ResourceExhausted,
            "{}",
            err.message()
        );
        assert!(
            limits
                .decode(Some(&raw(20, 25)), "frame.image", 4, 4)
                .is_ok(),
            "500 fit beside 1000"
        );
        drop(held);
        assert!(limits
            .decode(Some(&raw(25, 25)), "frame.image", 4, 4)
            .is_ok());
        assert_eq!(
            limits.in_flight.available_permits(),
            1500,
            "every decode gives its pixels back"
        );
    }
}
