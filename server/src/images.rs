//! Tactile images on the wire (raw RGB8, PNG, JPEG), shared by the goal and
//! servo RPCs: decoding with a per-image pixel cap and a budget of pixels
//! being decoded at once, resizing to model resolution.

use std::sync::Arc;

use phytac_image::RgbImage;
use phytac_proto::v1 as pb;
use tokio::sync::Semaphore;
use tonic::Status;

/// Default of the largest image a caller may send, pixels
/// (`--max-image-pixels`): 2048 × 1024, above a 1080p camera's frame and
/// 7.5 times the native 400 × 700 sensor.
pub const MAX_IMAGE_PIXELS: u64 = 2048 * 1024;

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
