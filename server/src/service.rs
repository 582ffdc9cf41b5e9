//! The `phytac.v1.Phytac` gRPC service: thin handlers that translate wire
//! types, run the work on the blocking pool and map errors to status codes.

use std::pin::Pin;

use phytac_proto::v1::{self as pb, phytac_server::Phytac};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::{
    ranking::{self, sampler, RankError},
    wire,
};

/// Shared state of the service (cheap to clone: everything is behind `Arc`s
/// or is plain configuration).
#[derive(Clone, Default)]
pub struct PhytacService {}

impl PhytacService {
    /// A service with no goal model loaded.
    pub fn new() -> Self {
        Self {}
    }
}

impl From<RankError> for Status {
    fn from(e: RankError) -> Self {
        Status::invalid_argument(e.to_string())
    }
}

/// RankGrasps in plain Rust: validation, sampling when asked, ranking and
/// response building. CPU-bound; call it off the async runtime.
pub fn rank_grasps(req: &pb::RankGraspsRequest) -> Result<pb::RankGraspsResponse, Status> {
    let mut input = wire::rank_input(req)?;
    let mut normals_estimated = false;
    let mut sampled = Vec::new();
    let candidates = if input.candidates.is_empty() {
        normals_estimated = input.cloud.ensure_normals(input.params.patch.k_neighbors);
        let normals = input.cloud.normals().unwrap_or_default();
        sampled = sampler::sample_antipodal(input.cloud.points(), normals, &input.sampler);
        if sampled.is_empty() {
            return Err(Status::failed_precondition(
                "object: no force-closed antipodal grasp fits the gripper \
                 (try a larger sampler.max_width_mm or sampler.friction)",
            ));
        }
        &sampled
    } else {
        normals_estimated = normals_estimated || input.cloud.normals().is_none();
        &input.candidates
    };
    let mut params = input.params;
    if params.top_n.is_some_and(|n| n > candidates.len()) {
        // The sampler found fewer than asked for: rank what exists.
        params.top_n = Some(candidates.len());
    }
    let ranked = ranking::rank(&input.cloud, candidates, &params)?;
    Ok(pb::RankGraspsResponse {
        ranked: ranked.iter().map(wire::ranked_to_pb).collect(),
        sampled: sampled.iter().map(wire::grasp_to_pb).collect(),
        normals_estimated,
        num_points: input.cloud.len() as u32,
    })
}

type ServoStream = Pin<Box<dyn Stream<Item = Result<pb::ServoCommand, Status>> + Send>>;

#[tonic::async_trait]
impl Phytac for PhytacService {
    #[tracing::instrument(skip_all, fields(candidates = request.get_ref().candidates.len()))]
    async fn rank_grasps(
        &self,
        request: Request<pb::RankGraspsRequest>,
    ) -> Result<Response<pb::RankGraspsResponse>, Status> {
        let req = request.into_inner();
        let result = tokio::task::spawn_blocking(move || rank_grasps(&req))
            .await
            .map_err(|e| Status::internal(format!("ranking task failed: {e}")))?;
        match &result {
            Ok(r) => tracing::debug!(ranked = r.ranked.len(), "ranked"),
            Err(s) => tracing::info!(code = ?s.code(), message = s.message(), "rejected"),
        }
        result.map(Response::new)
    }

    async fn predict_tactile_goal(
        &self,
        _request: Request<pb::PredictTactileGoalRequest>,
    ) -> Result<Response<pb::PredictTactileGoalResponse>, Status> {
        Err(Status::unimplemented(
            "PredictTactileGoal is not served by this build: the Phy-LDM goal model is not \
             implemented yet",
        ))
    }

    type ServoStepStream = ServoStream;

    async fn servo_step(
        &self,
        _request: Request<Streaming<pb::ServoRequest>>,
    ) -> Result<Response<Self::ServoStepStream>, Status> {
        Err(Status::unimplemented(
            "ServoStep is not served by this build: the latent-space LQR servo is not implemented yet",
        ))
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        Ok(Response::new(pb::ModelInfo {
            loaded: false,
            server_version: env!("CARGO_PKG_VERSION").to_string(),
            ..Default::default()
        }))
    }

    async fn close_session(
        &self,
        _request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        Err(Status::unimplemented(
            "CloseSession is not served by this build: servo sessions are not implemented yet",
        ))
    }
}
