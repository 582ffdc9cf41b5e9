//! Goal prediction behind a dynamic batcher: concurrent PredictTactileGoal
//! calls with equal DDIM step counts are run as one batch on the blocking
//! pool, never on the async runtime.
//!
//! A batch closes when it holds `max_batch` requests or `max_wait` after its
//! first request arrived, whichever is first (Triton's
//! `max_queue_delay_microseconds`). One batch runs at a time: the networks
//! already use every core, so a second concurrent batch would only slow the
//! first. Requests with another step count wait for the next batch.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use phytac_models::phy_ldm::{GoalInput, GoalOutput, PhyLdm};
use tokio::sync::{mpsc, oneshot};

/// Batching limits.
#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    /// Most requests in one batch.
    pub max_batch: usize,
    /// Longest a batch waits for more requests after its first.
    pub max_wait: Duration,
    /// Requests waiting beyond the running batch; more are refused.
    pub queue: usize,
}

/// Why a goal could not be predicted.
#[derive(Debug, thiserror::Error)]
pub enum GoalError {
    /// The queue is full.
    #[error("goal queue full ({0} requests waiting); retry later")]
    QueueFull(usize),
    /// The batcher has stopped (server shutting down).
    #[error("goal batcher stopped")]
    Stopped,
    /// The batch failed inside the model (a bug or resource failure, not
    /// the caller's input: inputs are checked before they are queued).
    #[error("goal prediction failed: {0}")]
    Failed(String),
}

struct Job {
    input: GoalInput,
    steps: usize,
    reply: oneshot::Sender<Result<GoalOutput, GoalError>>,
}

/// The loaded model and its batcher. Cheap to clone.
#[derive(Clone)]
pub struct GoalModel {
    model: Arc<PhyLdm>,
    tx: mpsc::Sender<Job>,
    queue: usize,
}

impl GoalModel {
    /// Starts the batcher task on the current tokio runtime.
    pub fn start(model: PhyLdm, cfg: BatchConfig) -> Self {
        let model = Arc::new(model);
        let (tx, rx) = mpsc::channel(cfg.queue.max(1));
        tokio::spawn(run_batcher(model.clone(), rx, cfg));
        Self {
            model,
            tx,
            queue: cfg.queue,
        }
    }

    /// The model (config, files).
    pub fn model(&self) -> &PhyLdm {
        &self.model
    }

    /// Queues one request and waits for its goal.
    pub async fn predict(&self, input: GoalInput, steps: usize) -> Result<GoalOutput, GoalError> {
        let (reply, rx) = oneshot::channel();
        self.tx
            .try_send(Job {
                input,
                steps,
                reply,
            })
            .map_err(|e| match e {
                mpsc::error::TrySendError::Full(_) => GoalError::QueueFull(self.queue),
                mpsc::error::TrySendError::Closed(_) => GoalError::Stopped,
            })?;
        rx.await.map_err(|_| GoalError::Stopped)?
    }
}

async fn run_batcher(model: Arc<PhyLdm>, mut rx: mpsc::Receiver<Job>, cfg: BatchConfig) {
    let mut pending: VecDeque<Job> = VecDeque::new();
    loop {
        let first = match pending.pop_front() {
            Some(j) => j,
            None => match rx.recv().await {
                Some(j) => j,
                None => return,
            },
        };
        let steps = first.steps;
        let mut batch = vec![first];
        // Waiting requests of the same step count join first.
        let mut rest = VecDeque::new();
        while let Some(j) = pending.pop_front() {
            if j.steps == steps && batch.len() < cfg.max_batch {
                batch.push(j);
            } else {
                rest.push_back(j);
            }
        }
        pending = rest;
        let deadline = tokio::time::Instant::now() + cfg.max_wait;
        while batch.len() < cfg.max_batch {
            match tokio::time::timeout_at(deadline, rx.recv()).await {
                Ok(Some(j)) if j.steps == steps => batch.push(j),
                Ok(Some(j)) => pending.push_back(j),
                Ok(None) | Err(_) => break,
            }
        }
        // Callers that gave up (deadline, disconnect) cost nothing.
        batch.retain(|j| !j.reply.is_closed());
        if batch.is_empty() {
            continue;
        }
        let inputs: Vec<GoalInput> = batch.iter().map(|j| j.input.clone()).collect();
        let m = model.clone();
        let size = inputs.len();
        let t0 = std::time::Instant::now();
        let result = tokio::task::spawn_blocking(move || m.predict(&inputs, steps)).await;
        tracing::debug!(
            size,
            steps,
            ms = t0.elapsed().as_secs_f64() * 1e3,
            "goal batch"
        );
        match result {
            Ok(Ok(outputs)) => {
                for (job, out) in batch.into_iter().zip(outputs) {
                    let _ = job.reply.send(Ok(out));
                }
            }
            Ok(Err(e)) => {
                let msg = e.to_string();
                tracing::error!(error = %msg, "goal batch failed");
                for job in batch {
                    let _ = job.reply.send(Err(GoalError::Failed(msg.clone())));
                }
            }
            Err(join) => {
                tracing::error!(error = %join, "goal batch panicked");
                for job in batch {
                    let _ = job
                        .reply
                        .send(Err(GoalError::Failed(format!("batch task: {join}"))));
                }
            }
        }
    }
}
