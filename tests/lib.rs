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
