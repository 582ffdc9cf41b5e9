//! Helpers of the end-to-end tests: an in-process server on loopback and
//! connected clients.

use phytac_client::inproc::InProcessServer;
use phytac_proto::v1::phytac_client::PhytacClient;
use tonic::transport::Channel;

/// Starts a default server and connects a client to it.
pub async fn server_and_client() -> anyhow::Result<(InProcessServer, PhytacClient<Channel>)> {
    let server = InProcessServer::start_default().await?;
    let channel = Channel::from_shared(server.url())?.connect().await?;
    let client = PhytacClient::new(channel)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    Ok((server, client))
}

/// The pixels of a 100 × 175 difference image: the sensor's grey with a
/// disc of `radius` px at the pad's centre (a flat press: the deeper, the
/// wider and brighter), RGB8.
pub fn imprint_pixels(radius: f64) -> Vec<u8> {
    let (w, h) = (100usize, 175usize);
    let mut d = vec![110u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            if (x as f64 - 50.0).powi(2) + (y as f64 - 88.0).powi(2) < radius * radius {
                d[(y * w + x) * 3] = 170;
                d[(y * w + x) * 3 + 2] = 70;
            }
        }
    }
    d
}

/// [`imprint_pixels`] as a raw wire image.
pub fn imprint(radius: f64) -> Option<phytac_proto::v1::Image> {
    Some(phytac_proto::v1::Image {
        data: Some(phytac_proto::v1::image::Data::Raw(
            phytac_proto::v1::RawImage {
                width: 100,
                height: 175,
                channels: 3,
                data: imprint_pixels(radius),
            },
        )),
    })
}
