//! What the modules share: a servo stream driven one request at a time,
//! and the health check a refusal must leave answering.

use phytac_proto::v1::{self as pb, phytac_client::PhytacClient};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{transport::Channel, Streaming};

/// An open ServoStep stream: its sender and its answers.
pub struct Stream {
    tx: mpsc::Sender<pb::ServoRequest>,
    rx: Streaming<pb::ServoCommand>,
}

/// Opens a stream whose first message is `first`; the server's refusal of
/// the stream itself (an unknown session, a second stream) is the error.
pub async fn open(
    client: &mut PhytacClient<Channel>,
    first: pb::ServoRequest,
) -> Result<Stream, tonic::Status> {
    let (tx, rx) = mpsc::channel(8);
    tx.send(first)
        .await
        .map_err(|_| tonic::Status::internal("the test's stream closed"))?;
    let rx = client
        .servo_step(ReceiverStream::new(rx))
        .await?
        .into_inner();
    Ok(Stream { tx, rx })
}

impl Stream {
    /// Sends `msg` and waits for its answer; a status the server ended the
    /// stream with is the error.
    pub async fn send(&mut self, msg: pb::ServoRequest) -> Result<pb::ServoCommand, tonic::Status> {
        self.tx
            .send(msg)
            .await
            .map_err(|_| tonic::Status::internal("the test's stream closed"))?;
        self.rx
            .message()
            .await?
            .ok_or_else(|| tonic::Status::internal("the stream ended with OK and no answer"))
    }

    /// The stream's next answer without sending anything: `None` when the
    /// server ended it with OK, the status when it ended it with one.
    pub async fn next(&mut self) -> Result<Option<pb::ServoCommand>, tonic::Status> {
        self.rx.message().await
    }
}

/// Asserts that the standard health service reports SERVING on `channel`.
pub async fn assert_serving(channel: Channel) -> anyhow::Result<()> {
    let health = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await?;
    assert_eq!(
        health.get_ref().status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    Ok(())
}
