//! Tactile images on the wire (raw RGB8, PNG, JPEG), shared by the goal and
//! servo RPCs: decoding with a pixel cap, resizing to model resolution.

use phytac_image::RgbImage;
use phytac_proto::v1 as pb;
use tonic::Status;

/// Largest image a caller may send, pixels (a 4K frame; the native sensor
/// is 400 × 700).
pub const MAX_IMAGE_PIXELS: u64 = 4096 * 4096;

/// Decodes a wire image (raw RGB8, PNG or JPEG) and resizes it to
/// `width × height`. Errors name `field`.
pub fn image_from_pb(
    img: Option<&pb::Image>,
    field: &str,
    width: u32,
    height: u32,
) -> Result<RgbImage, Status> {
    let bad = |msg: String| Status::invalid_argument(format!("{field}: {msg}"));
    let decoded = match img.and_then(|i| i.data.as_ref()) {
        None => return Err(bad("required".into())),
        Some(pb::image::Data::Raw(raw)) => {
            if raw.channels != 3 {
                return Err(bad(format!(
                    "raw.channels is {}; only 3 (RGB8) is accepted",
                    raw.channels
                )));
            }
            if raw.width == 0 || raw.height == 0 {
                return Err(bad(format!("raw image is {}×{}", raw.width, raw.height)));
            }
            let pixels = u64::from(raw.width) * u64::from(raw.height);
            if pixels > MAX_IMAGE_PIXELS {
                return Err(bad(format!(
                    "raw image of {}×{} exceeds {MAX_IMAGE_PIXELS} pixels",
                    raw.width, raw.height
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
        Some(pb::image::Data::Encoded(bytes)) => {
            if bytes.is_empty() {
                return Err(bad("encoded image is empty".into()));
            }
            RgbImage::decode(bytes, MAX_IMAGE_PIXELS).map_err(|e| bad(e.to_string()))?
        }
    };
    decoded
        .resize(width, height)
        .map_err(|e| bad(e.to_string()))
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
