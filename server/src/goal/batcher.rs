//! Goal prediction behind a dynamic batcher: concurrent PredictTactileGoal
//! calls with equal DDIM step counts are run as one batch on the blocking
//! pool, never on the async runtime.
//!
//! A batch closes when it holds `max_batch` rows (draws, one per request
//! unless a request asks for more), or when `max_wait`
//! has passed since its last request arrived (Triton's
//! `max_queue_delay_microseconds`) and no request is still being received
//! and decoded, or `max_gather` after its first request, whichever is
//! first. Requests being decoded are counted ([`GoalBatcher::arrival`]): a
//! burst of requests from several grippers arrives spread over the time
//! their images take to decode (a few ms each at the sensor's 400 × 700),
//! longer than `max_wait`, and was split into batches that then ran one
//! after the other. A lone request still waits only `max_wait`.
//!
//! One batch runs at a time: the networks already use every core, so a
//! second concurrent batch would only slow the first. Requests with
//! another step count wait for the next batch.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use phytac_models::phy_ldm::{GoalInput, GoalOutput, PhyLdm};
use tokio::sync::{mpsc, oneshot};

use crate::metrics::Metrics;

/// Batching limits.
#[derive(Debug, Clone, Copy)]
pub struct BatchConfig {
    /// Most U-Net rows in one batch: the draws of its requests, summed
    /// ([`GoalInput::samples`]; one per request unless it asks for
    /// more). A request with more draws than this runs alone.
    pub max_batch: usize,
    /// Longest a batch waits for more requests after its latest, when
    /// none is being decoded.
    pub max_wait: Duration,
    /// Longest a batch waits, from its first request, for requests still
    /// being received and decoded.
    pub max_gather: Duration,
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
    /// The work queued ahead would end the call's deadline before its
    /// goal: refused at once instead of failing at the deadline.
    #[error("goal queue: this goal would be ready in about {expected_ms:.0} ms, past the call's deadline in {deadline_ms:.0} ms; retry later or with a longer deadline")]
    WouldMissDeadline {
        /// Expected time to the answer, ms.
        expected_ms: f64,
        /// Time left to the call's deadline, ms.
        deadline_ms: f64,
    },
}

/// What the batcher has to do, in U-Net row-steps (draws × DDIM steps),
/// and what one row-step has cost: the expected wait of a new request.
#[derive(Debug, Default)]
struct Backlog {
    /// Row-steps of accepted requests not yet running.
    waiting: AtomicU64,
    /// Row-steps of the running batch.
    running: AtomicU64,
    /// Seconds per row-step, a moving average over batches (f64 bits; 0
    /// until the first batch).
    seconds_per_unit: AtomicU64,
}

impl Backlog {
    fn cost(&self) -> f64 {
        f64::from_bits(self.seconds_per_unit.load(Ordering::Relaxed))
    }

    /// Seconds until a request of `units` would be answered, as things
    /// stand. 0 before the first batch has been timed.
    fn expected_s(&self, units: u64) -> f64 {
        let ahead = self.waiting.load(Ordering::Relaxed) + self.running.load(Ordering::Relaxed);
        (ahead + units) as f64 * self.cost()
    }

    /// A batch of `units` took `elapsed`.
    fn record(&self, units: u64, elapsed: Duration) {
        if units == 0 {
            return;
        }
        let sample = elapsed.as_secs_f64() / units as f64;
        let old = self.cost();
        let new = if old == 0.0 {
            sample
        } else {
            0.7 * old + 0.3 * sample
        };
        self.seconds_per_unit
            .store(new.to_bits(), Ordering::Relaxed);
    }
}

struct Job {
    input: GoalInput,
    steps: usize,
    reply: oneshot::Sender<Result<GoalOutput, GoalError>>,
    /// Dropped when the batcher takes the job.
    arrival: Option<Arrival>,
}

impl Job {
    /// U-Net rows the job takes in a batch.
    fn rows(&self) -> usize {
        self.input.draws()
    }

    /// U-Net row-steps the job costs.
    fn units(&self) -> u64 {
        (self.rows() * self.steps.max(1)) as u64
    }
}

/// A goal request counted from the moment its handler starts until the
/// batcher takes it (or the handler gives up: a bad input, a dropped
/// call), so a batch being gathered waits for it. Dropping it uncounts
/// it.
pub struct Arrival(Arc<AtomicUsize>);

impl Drop for Arrival {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// How often a batch waiting for requests being decoded looks again.
const GATHER_POLL: Duration = Duration::from_millis(1);

/// The loaded model and its batcher. Cheap to clone.
#[derive(Clone)]
pub struct GoalBatcher {
    model: Arc<PhyLdm>,
    tx: mpsc::Sender<Job>,
    queue: usize,
    arrivals: Arc<AtomicUsize>,
    metrics: Arc<Metrics>,
    backlog: Arc<Backlog>,
}

impl GoalBatcher {
    /// Starts the batcher task on the current tokio runtime; it records
    /// its queue depth and batches into `metrics`.
    pub fn start(model: PhyLdm, cfg: BatchConfig, metrics: Arc<Metrics>) -> Self {
        let model = Arc::new(model);
        let (tx, rx) = mpsc::channel(cfg.queue.max(1));
        let arrivals = Arc::new(AtomicUsize::new(0));
        let backlog = Arc::new(Backlog::default());
        tokio::spawn(run_batcher(
            model.clone(),
            rx,
            cfg,
            arrivals.clone(),
            metrics.clone(),
            backlog.clone(),
        ));
        Self {
            model,
            tx,
            queue: cfg.queue,
            arrivals,
            metrics,
            backlog,
        }
    }

    /// Counts a request from the start of its handler, before its images
    /// are decoded; pass it to [`Self::predict`]. O(1).
    pub fn arrival(&self) -> Arrival {
        self.arrivals.fetch_add(1, Ordering::AcqRel);
        Arrival(self.arrivals.clone())
    }

    /// The model (config, files).
    pub fn model(&self) -> &PhyLdm {
        &self.model
    }

    /// Queues one request, counted since `arrival`, and waits for its
    /// goal. With `deadline` (the time the call has left), a request whose
    /// expected answer comes later, by the work queued ahead of it and
    /// what the last batches cost, is refused at once
    /// ([`GoalError::WouldMissDeadline`]).
    pub async fn predict(
        &self,
        arrival: Arrival,
        input: GoalInput,
        steps: usize,
        deadline: Option<Duration>,
    ) -> Result<GoalOutput, GoalError> {
        let (reply, rx) = oneshot::channel();
        let job = Job {
            input,
            steps,
            reply,
            arrival: Some(arrival),
        };
        let units = job.units();
        if let Some(deadline) = deadline {
            let expected = self.backlog.expected_s(units);
            if expected > deadline.as_secs_f64() {
                return Err(GoalError::WouldMissDeadline {
                    expected_ms: expected * 1e3,
                    deadline_ms: deadline.as_secs_f64() * 1e3,
                });
            }
        }
        self.tx.try_send(job).map_err(|e| match e {
            mpsc::error::TrySendError::Full(_) => GoalError::QueueFull(self.queue),
            mpsc::error::TrySendError::Closed(_) => GoalError::Stopped,
        })?;
        self.backlog.waiting.fetch_add(units, Ordering::Relaxed);
        self.metrics.goal_queue_add(1);
        rx.await.map_err(|_| GoalError::Stopped)?
    }
}

/// The batch that starts with `first`: waiting requests of its step count
/// first, then new ones until the batch is full, `max_wait` has passed
/// since the latest with none being decoded, or `max_gather` since the
/// start. Requests of another step count go to `pending`, in order.
async fn gather(
    mut first: Job,
    rx: &mut mpsc::Receiver<Job>,
    pending: &mut VecDeque<Job>,
    cfg: &BatchConfig,
    arrivals: &AtomicUsize,
) -> Vec<Job> {
    first.arrival = None;
    let steps = first.steps;
    let mut rows = first.rows();
    let mut batch = vec![first];
    let mut rest = VecDeque::new();
    while let Some(j) = pending.pop_front() {
        if j.steps == steps && rows + j.rows() <= cfg.max_batch {
            rows += j.rows();
            batch.push(j);
        } else {
            rest.push_back(j);
        }
    }
    *pending = rest;
    let start = tokio::time::Instant::now();
    let gather_deadline = start + cfg.max_gather;
    let mut quiet_deadline = start + cfg.max_wait;
    while rows < cfg.max_batch {
        let now = tokio::time::Instant::now();
        let decoding = arrivals.load(Ordering::Acquire) > 0;
        if now >= gather_deadline || (!decoding && now >= quiet_deadline) {
            break;
        }
        let until = if decoding {
            (now + GATHER_POLL).min(gather_deadline)
        } else {
            quiet_deadline.min(gather_deadline)
        };
        match tokio::time::timeout_at(until, rx.recv()).await {
            Ok(Some(mut j)) => {
                j.arrival = None;
                quiet_deadline = tokio::time::Instant::now() + cfg.max_wait;
                if j.steps == steps && rows + j.rows() <= cfg.max_batch {
                    rows += j.rows();
                    batch.push(j);
                } else {
                    // Another step count, or too many draws to fit: it
                    // leads a later batch, in arrival order.
                    pending.push_back(j);
                }
            }
            Ok(None) => break,
            Err(_) => {}
        }
    }
    batch
}

async fn run_batcher(
    model: Arc<PhyLdm>,
    mut rx: mpsc::Receiver<Job>,
    cfg: BatchConfig,
    arrivals: Arc<AtomicUsize>,
    metrics: Arc<Metrics>,
    backlog: Arc<Backlog>,
) {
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
        let mut batch = gather(first, &mut rx, &mut pending, &cfg, &arrivals).await;
        metrics.goal_queue_add(-(batch.len() as i64));
        let units: u64 = batch.iter().map(Job::units).sum();
        backlog.waiting.fetch_sub(units, Ordering::Relaxed);
        // Callers that gave up (deadline, disconnect) cost nothing.
        batch.retain(|j| !j.reply.is_closed());
        if batch.is_empty() {
            continue;
        }
        let inputs: Vec<GoalInput> = batch.iter().map(|j| j.input.clone()).collect();
        let m = model.clone();
        let size = inputs.len();
        let t0 = std::time::Instant::now();
        let rows: usize = batch.iter().map(Job::rows).sum();
        let running: u64 = batch.iter().map(Job::units).sum();
        backlog.running.store(running, Ordering::Relaxed);
        let result = tokio::task::spawn_blocking(move || m.predict(&inputs, steps)).await;
        backlog.running.store(0, Ordering::Relaxed);
        if matches!(result, Ok(Ok(_))) {
            backlog.record(running, t0.elapsed());
        }
        metrics.record_goal_batch(rows, t0.elapsed());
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
            Ok(Err(e)) if batch.len() > 1 => {
                // Inputs are checked before they are queued, so this is a
                // fault no check foresaw: find the request it belongs to
                // by running each alone, so that one caller's request
                // never fails another's.
                tracing::warn!(error = %e, size, "goal batch failed: running its requests one by one");
                for job in batch {
                    run_alone(&model, job, steps, &metrics).await;
                }
            }
            Ok(Err(e)) => {
                let msg = e.to_string();
                tracing::error!(error = %msg, "goal request failed");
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

/// Runs one job as a batch of its own and answers it.
async fn run_alone(model: &Arc<PhyLdm>, job: Job, steps: usize, metrics: &Metrics) {
    if job.reply.is_closed() {
        return;
    }
    let m = model.clone();
    let input = job.input.clone();
    let rows = job.rows();
    let t0 = std::time::Instant::now();
    let result = tokio::task::spawn_blocking(move || m.predict(&[input], steps)).await;
    metrics.record_goal_batch(rows, t0.elapsed());
    let answer = match result {
        Ok(Ok(mut outputs)) if outputs.len() == 1 => outputs.pop().ok_or(GoalError::Stopped),
        Ok(Ok(outputs)) => Err(GoalError::Failed(format!(
            "the model answered {} goals for one request",
            outputs.len()
        ))),
        Ok(Err(e)) => {
            tracing::error!(error = %e, "goal request failed");
            Err(GoalError::Failed(e.to_string()))
        }
        Err(join) => Err(GoalError::Failed(format!("goal task: {join}"))),
    };
    let _ = job.reply.send(answer);
}

#[cfg(test)]
mod tests {
    use super::*;
    use phytac_image::RgbImage;

    const CFG: BatchConfig = BatchConfig {
        max_batch: 8,
        max_wait: Duration::from_millis(4),
        max_gather: Duration::from_millis(50),
        queue: 16,
    };

    fn job(
        steps: usize,
        arrival: Option<Arrival>,
    ) -> (Job, oneshot::Receiver<Result<GoalOutput, GoalError>>) {
        job_of_draws(steps, 1, arrival)
    }

    fn job_of_draws(
        steps: usize,
        samples: usize,
        arrival: Option<Arrival>,
    ) -> (Job, oneshot::Receiver<Result<GoalOutput, GoalError>>) {
        let grey = RgbImage {
            width: 1,
            height: 1,
            data: vec![128; 3],
        };
        let (reply, rx) = oneshot::channel();
        let input = GoalInput {
            first_contact: grey.clone(),
            contact_depth: grey,
            mass_g: 50.0,
            texture: String::new(),
            command_mm: None,
            lever_arm_mm: None,
            seed: 0,
            samples,
        };
        (
            Job {
                input,
                steps,
                reply,
                arrival,
            },
            rx,
        )
    }

    fn arrival(count: &Arc<AtomicUsize>) -> Arrival {
        count.fetch_add(1, Ordering::AcqRel);
        Arrival(count.clone())
    }

    /// Gathers the batch of a first job while `send` delivers the rest.
    async fn gather_with(
        count: Arc<AtomicUsize>,
        send: impl std::future::Future<Output = ()> + Send + 'static,
        tx: mpsc::Sender<Job>,
        mut rx: mpsc::Receiver<Job>,
        first: Job,
    ) -> (Vec<Job>, VecDeque<Job>, tokio::time::Duration) {
        let t0 = tokio::time::Instant::now();
        let sender = tokio::spawn(send);
        let mut pending = VecDeque::new();
        let batch = gather(first, &mut rx, &mut pending, &CFG, &count).await;
        let took = t0.elapsed();
        drop(tx);
        let _ = sender.await;
        (batch, pending, took)
    }

    /// A request still being decoded holds the batch past `max_wait`; one
    /// nobody announced does not; nothing holds it past `max_gather`.
    #[tokio::test(start_paused = true)]
    async fn a_batch_waits_for_requests_being_decoded_and_no_longer() {
        // Announced at once, queued 20 ms later (> max_wait): joins.
        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job(20, None);
        let late = arrival(&count);
        let tx2 = tx.clone();
        let send = async move {
            tokio::time::sleep(Duration::from_millis(20)).await;
            let (j, _r) = job(20, Some(late));
            let _ = tx2.send(j).await;
        };
        let (batch, _, took) = gather_with(count.clone(), send, tx, rx, first).await;
        assert_eq!(batch.len(), 2);
        assert_eq!(
            count.load(Ordering::Acquire),
            0,
            "the batcher uncounts what it takes"
        );
        assert!(
            took >= Duration::from_millis(20) && took < Duration::from_millis(30),
            "{took:?}"
        );

        // Not announced: the batch closes after max_wait, alone.
        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job(20, None);
        let tx2 = tx.clone();
        let send = async move {
            tokio::time::sleep(Duration::from_millis(20)).await;
            let (j, _r) = job(20, None);
            let _ = tx2.send(j).await;
        };
        let (batch, _, took) = gather_with(count, send, tx, rx, first).await;
        assert_eq!(batch.len(), 1);
        assert!(
            took >= CFG.max_wait && took < Duration::from_millis(5),
            "{took:?}"
        );

        // Announced but never queued (a request that failed to decode and
        // whose handler is still running): max_gather bounds the wait.
        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job(20, None);
        let stuck = arrival(&count);
        let (batch, _, took) = gather_with(count, async {}, tx, rx, first).await;
        assert_eq!(batch.len(), 1);
        assert!(
            took >= CFG.max_gather && took < CFG.max_gather + Duration::from_millis(2),
            "{took:?}"
        );
        drop(stuck);
    }

    /// Other step counts wait for a later batch, in arrival order, and a
    /// full batch closes at once.
    #[tokio::test(start_paused = true)]
    async fn other_step_counts_are_kept_and_a_full_batch_closes_at_once() {
        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job(20, None);
        let mut replies = Vec::new();
        for steps in [10, 20, 10, 20, 20, 20, 20, 20, 20, 20] {
            let (j, r) = job(steps, None);
            replies.push(r);
            tx.send(j).await.expect("send");
        }
        let (batch, pending, took) = gather_with(count, async {}, tx, rx, first).await;
        assert_eq!(batch.len(), CFG.max_batch);
        assert!(batch.iter().all(|j| j.steps == 20));
        assert_eq!(
            pending.iter().map(|j| j.steps).collect::<Vec<_>>(),
            vec![10, 10]
        );
        assert_eq!(took, Duration::ZERO);
    }

    /// A batch counts draws, not requests: requests that would overfill it
    /// wait for the next one, in order, and a request with more draws than
    /// `max_batch` still runs (alone).
    #[tokio::test(start_paused = true)]
    async fn a_batch_is_bounded_by_its_draws() {
        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job_of_draws(20, 4, None);
        let mut replies = Vec::new();
        for draws in [3, 2, 1, 4] {
            let (j, r) = job_of_draws(20, draws, None);
            replies.push(r);
            tx.send(j).await.expect("send");
        }
        let (batch, pending, took) = gather_with(count, async {}, tx, rx, first).await;
        // 4 + 3 + 1 fills the 8 rows; the 2 would not fit and waits, and
        // the full batch closes before it reads the 4 off the queue.
        assert_eq!(
            batch.iter().map(|j| j.input.samples).collect::<Vec<_>>(),
            vec![4, 3, 1]
        );
        assert_eq!(
            pending.iter().map(|j| j.input.samples).collect::<Vec<_>>(),
            vec![2]
        );
        assert_eq!(took, Duration::ZERO);

        let count = Arc::new(AtomicUsize::new(0));
        let (tx, rx) = mpsc::channel(16);
        let (first, _r0) = job_of_draws(20, 12, None);
        let (j, _r1) = job_of_draws(20, 1, None);
        tx.send(j).await.expect("send");
        let (batch, pending, _) = gather_with(count, async {}, tx, rx, first).await;
        assert_eq!(batch.len(), 1, "12 draws > max_batch run alone");
        assert!(pending.is_empty(), "the next request stays queued");
    }

    /// A row that breaks inside the model fails its own request only: the
    /// batch it rode in is rerun request by request. The bad row here
    /// skips the server's checks (mass 0 reaches the model), as a fault
    /// no check foresaw would.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_row_that_fails_in_the_model_fails_only_its_own_request() {
        let dir = std::path::Path::new(crate::config::DEFAULT_WEIGHTS_DIR);
        let model = PhyLdm::load(dir, &candle_core::Device::Cpu).expect("shipped weights");
        let batcher = GoalBatcher::start(
            model,
            BatchConfig {
                max_wait: Duration::from_millis(200),
                ..CFG
            },
            Arc::new(Metrics::new()),
        );
        let (w, h) = (
            batcher.model().config.image_width as u32,
            batcher.model().config.image_height as u32,
        );
        let grey = RgbImage::new(w, h, vec![128; (w * h * 3) as usize]).expect("shape");
        let input = |mass_g: f32, seed: u64| {
            let (job, _) = job_of_draws(1, 1, None);
            GoalInput {
                first_contact: grey.clone(),
                contact_depth: grey.clone(),
                mass_g,
                seed,
                ..job.input
            }
        };
        let arrivals: Vec<Arrival> = (0..3).map(|_| batcher.arrival()).collect();
        let mut arrivals = arrivals.into_iter();
        let mut next = || arrivals.next().expect("three arrivals");
        let (good_a, bad, good_b) = tokio::join!(
            batcher.predict(next(), input(50.0, 1), 1, None),
            batcher.predict(next(), input(0.0, 2), 1, None),
            batcher.predict(next(), input(80.0, 3), 1, None),
        );
        assert!(good_a.is_ok(), "{:?}", good_a.err());
        assert!(good_b.is_ok(), "{:?}", good_b.err());
        match bad {
            Err(GoalError::Failed(m)) => assert!(m.contains("mass_g"), "{m}"),
            other => panic!(
                "expected the bad row to fail alone, got {:?}",
                other.map(|_| ())
            ),
        }
    }
}
