//! The `phytac.v1.Phytac` gRPC service: thin handlers that translate wire
//! types, run the work on the blocking pool and map errors to status codes.

use crate::servo::frames::FramePool;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use phytac_models::control::{ControlModel, LATENT_NAMES};
use phytac_models::phy_ldm::PhyLdm;

use phytac_proto::v1::{self as pb, phytac_server::Phytac};
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::{
    calls::CallSession,
    goal::{self, GoalBatcher, GoalError, GoalLimits},
    images::{self, ImageLimits},
    metrics::{Metrics, Work},
    rank,
    servo::resume::ResumeKey,
    servo::sessions::{Goal, SessionError, SessionStore},
    servo::stream::{self, ServoContext},
};

/// Shared state of the service (cheap to clone: everything is behind `Arc`s
/// or is plain configuration).
#[derive(Clone)]
pub struct PhytacService {
    goal: Option<GoalBatcher>,
    control: Option<Arc<ControlModel>>,
    sessions: Arc<SessionStore>,
    limits: GoalLimits,
    training_record: Arc<str>,
    metrics: Arc<Metrics>,
    resume_key: Option<ResumeKey>,
    images: ImageLimits,
    frames: FramePool,
    frame_budget: Duration,
    /// GetModelInfo's `frame_costs`, measured once.
    frame_costs: Arc<[pb::FrameCost]>,
    /// The control weights' identity that resume tokens bind, hashed once.
    control_weights_id: Arc<str>,
}

/// One frame thread per core the process may use.
pub fn default_frame_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Default for PhytacService {
    fn default() -> Self {
        Self::new(
            None,
            None,
            Arc::new(SessionStore::new(1024, Duration::from_secs(300))),
            GoalLimits::default(),
        )
    }
}

impl PhytacService {
    /// A service around a goal model and a control encoder (or none:
    /// RankGrasps only), a session table and what goal requests may ask
    /// for (steps clamped to 1..=1000, at least one draw).
    pub fn new(
        goal: Option<GoalBatcher>,
        control: Option<Arc<ControlModel>>,
        sessions: Arc<SessionStore>,
        limits: GoalLimits,
    ) -> Self {
        let control_weights_id = Arc::from(
            control
                .as_deref()
                .map(|c| crate::servo::resume::weights_id(&c.files))
                .unwrap_or_default(),
        );
        let max_samples = limits.max_samples.max(1);
        let max_steps = limits.max_steps.clamp(1, 1000);
        Self {
            goal,
            control,
            sessions,
            limits: GoalLimits {
                max_steps,
                default_steps: limits.default_steps.clamp(1, max_steps),
                default_samples: limits.default_samples.clamp(1, max_samples),
                max_samples,
            },
            training_record: Arc::from(""),
            metrics: Arc::new(Metrics::new()),
            resume_key: None,
            images: ImageLimits::default(),
            frames: FramePool::new(default_frame_threads()),
            frame_budget: crate::servo::frames::FRAME_BUDGET,
            frame_costs: Arc::from(Vec::new()),
            control_weights_id,
        }
    }

    /// Measures what each kind of servo frame costs this server to decode
    /// ([`crate::images::measure_frame_costs`], once), for GetModelInfo.
    /// Nothing without the control encoder.
    pub fn with_measured_frame_costs(mut self) -> Self {
        if let Some(control) = &self.control {
            let (w, h) = (
                control.config.image_width as u32,
                control.config.image_height as u32,
            );
            self.frame_costs = Arc::from(crate::images::measure_frame_costs(&self.images, w, h));
        }
        self
    }

    /// The pool servo frames are computed on, and the budget of a frame
    /// that carries none.
    pub fn with_frame_pool(mut self, frames: FramePool, budget: Duration) -> Self {
        self.frames = frames;
        self.frame_budget = budget;
        self
    }

    /// Image caps and the decode budget (shared by goal and servo calls).
    pub fn with_image_limits(mut self, images: ImageLimits) -> Self {
        self.images = images;
        self
    }

    /// Signs every servo answer's resume token with `key`, and accepts
    /// tokens signed with it (the replicas of one deployment share it).
    pub fn with_resume_key(mut self, key: Option<ResumeKey>) -> Self {
        self.resume_key = key;
        self
    }

    /// Records into `metrics` (the goal batcher's, when it has one, so
    /// that one registry holds everything).
    pub fn with_metrics(mut self, metrics: Arc<Metrics>) -> Self {
        self.metrics = metrics;
        self
    }

    /// The service's metrics.
    pub fn metrics(&self) -> &Arc<Metrics> {
        &self.metrics
    }

    /// The goal model's training record, served verbatim (never parsed) as
    /// `ModelInfo.training_metadata_json`.
    pub fn with_training_record(mut self, record: String) -> Self {
        self.training_record = Arc::from(record);
        self
    }

    /// The session table.
    pub fn sessions(&self) -> &Arc<SessionStore> {
        &self.sessions
    }
}

impl From<SessionError> for Status {
    fn from(e: SessionError) -> Self {
        match e {
            SessionError::Full(_) => Status::resource_exhausted(e.to_string()),
            SessionError::NotFound(_) => Status::not_found(e.to_string()),
            SessionError::Busy(_) => Status::failed_precondition(e.to_string()),
            SessionError::BadId(_) => Status::invalid_argument(e.to_string()),
        }
    }
}

impl From<GoalError> for Status {
    fn from(e: GoalError) -> Self {
        match e {
            GoalError::QueueFull(_) | GoalError::WouldMissDeadline { .. } => {
                Status::resource_exhausted(e.to_string())
            }
            GoalError::Stopped => Status::unavailable(e.to_string()),
            GoalError::Failed(_) => Status::internal(e.to_string()),
        }
    }
}

/// GetModelInfo's answer for loaded models.
pub fn model_info(
    model: &PhyLdm,
    control: Option<&ControlModel>,
    training_record: &str,
) -> pb::ModelInfo {
    let c = &model.config;
    pb::ModelInfo {
        loaded: true,
        image_width: c.image_width as u32,
        image_height: c.image_height as u32,
        latent_shape: c.latent_shape().iter().map(|&d| d as u32).collect(),
        weights: model
            .files
            .iter()
            .chain(control.iter().flat_map(|c| c.files.iter()))
            .map(|f| pb::WeightFile {
                name: f.name.clone(),
                sha256: f.sha256.clone(),
                bytes: f.bytes,
            })
            .collect(),
        training_metadata_json: training_record.to_string(),
        server_version: env!("CARGO_PKG_VERSION").to_string(),
        control_latent: control
            .map(|_| LATENT_NAMES.iter().map(|n| n.to_string()).collect())
            .unwrap_or_default(),
        takes_lever_arm: c.unet.lever_arm_scale_mm.is_some(),
        ..Default::default()
    }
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
        let t0 = std::time::Instant::now();
        let result = tokio::task::spawn_blocking(move || rank::rank_grasps(&req))
            .await
            .map_err(|e| Status::internal(format!("ranking task failed: {e}")))?;
        self.metrics.record_busy(Work::Rank, t0.elapsed());
        result.map(Response::new)
    }

    #[tracing::instrument(skip_all)]
    async fn predict_tactile_goal(
        &self,
        request: Request<pb::PredictTactileGoalRequest>,
    ) -> Result<Response<pb::PredictTactileGoalResponse>, Status> {
        let Some(goal) = self.goal.clone() else {
            return Err(Status::failed_precondition(
                "this server runs without goal-model weights (--no-model)",
            ));
        };
        let arrival = goal.arrival();
        let started = std::time::Instant::now();
        // The caller's deadline, for the batcher's admission (the server's
        // own timeout is the deadline layer's).
        let deadline = request
            .metadata()
            .get("grpc-timeout")
            .and_then(|v| v.to_str().ok())
            .and_then(crate::deadline::parse_grpc_timeout_str);
        let call = CallSession::of(&request).cloned();
        let req = request.into_inner();
        let (w, h) = {
            let c = &goal.model().config;
            (c.image_width as u32, c.image_height as u32)
        };
        let limits = self.limits;
        let images = self.images.clone();
        let checked =
            // On the compute pool, at the goal work's priority: a servo
            // frame does not wait behind a goal's image decoding either.
            tokio::task::spawn_blocking(move || {
                phytac_models::compute::run(|| goal::goal_request(&req, w, h, limits, &images))
            })
                .await
                .map_err(|e| Status::internal(format!("decoding task failed: {e}")))??;
        let out = goal
            .predict(
                arrival,
                checked.input,
                checked.steps,
                deadline.map(|d| d.saturating_sub(started.elapsed())),
            )
            .await?;
        let shape = goal.model().config.latent_shape();
        let session_id = match checked.session {
            Some(options) => self.sessions.open(
                Goal {
                    image: out.image.clone(),
                },
                options,
            )?,
            None => String::new(),
        };
        if let Some(call) = call.filter(|_| !session_id.is_empty()) {
            call.set(&session_id);
        }
        Ok(Response::new(pb::PredictTactileGoalResponse {
            goal: Some(images::raw_image_to_pb(&out.image)),
            goal_latent: Some(pb::Latent {
                shape: shape.iter().map(|&d| d as u32).collect(),
                values: out.latent,
            }),
            session_id,
        }))
    }

    type ServoStepStream = ServoStream;

    #[tracing::instrument(skip_all)]
    async fn servo_step(
        &self,
        request: Request<Streaming<pb::ServoRequest>>,
    ) -> Result<Response<Self::ServoStepStream>, Status> {
        let Some(control) = self.control.clone() else {
            return Err(Status::failed_precondition(
                "this server runs without the control encoder's weights (--no-model)",
            ));
        };
        let ctx = ServoContext {
            weights_id: self.control_weights_id.clone(),
            control,
            sessions: self.sessions.clone(),
            metrics: self.metrics.clone(),
            resume_key: self.resume_key.clone(),
            images: self.images.clone(),
            frames: self.frames.clone(),
            frame_budget: self.frame_budget,
        };
        let call = CallSession::of(&request).cloned().unwrap_or_default();
        let stream = stream::start(ctx, request.into_inner(), call).await?;
        Ok(Response::new(Box::pin(stream) as ServoStream))
    }

    async fn get_model_info(
        &self,
        _request: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        let mut info = match &self.goal {
            Some(g) => model_info(g.model(), self.control.as_deref(), &self.training_record),
            None => pb::ModelInfo {
                loaded: false,
                server_version: env!("CARGO_PKG_VERSION").to_string(),
                ..Default::default()
            },
        };
        info.live_sessions = self.sessions.len() as u32;
        info.streaming_sessions = self.sessions.streaming() as u32;
        if let Some(control) = &self.control {
            info.control_image_width = control.config.image_width as u32;
            info.control_image_height = control.config.image_height as u32;
            info.frame_costs = self.frame_costs.to_vec();
        }
        Ok(Response::new(info))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let call = CallSession::of(&request).cloned();
        let id = request.into_inner().session_id;
        if id.is_empty() {
            return Err(Status::invalid_argument("session_id: required"));
        }
        let frames = self.sessions.close(&id)?;
        if let Some(call) = call {
            call.set(&id);
        }
        Ok(Response::new(pb::CloseSessionResponse { frames }))
    }
}
