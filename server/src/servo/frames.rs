//! The threads servo frames are computed on, and the admission of each
//! frame against its budget.
//!
//! A fixed pool of one thread per core, at normal priority (goal work runs
//! below it: `Config::goal_priority`), taking frames first come, first
//! served. Fewer threads than frames in flight on purpose: more threads
//! than cores share them and stretch every frame, where a queue in front
//! of one thread per core finishes each frame in its own cost once
//! started (docs/benchmarks.md compares the two).
//!
//! Each frame carries a budget (the sensor's period unless the frame says
//! otherwise). A frame whose answer would come later than that, by the
//! frames queued ahead and what frames have cost lately, is refused at
//! once ([`Overloaded`]); so is one that queued behind busy threads and
//! waited past its budget before a thread took it. The stream answers a refused frame SKIPPED: a control
//! loop gets an answer within its period either way, and the session's
//! state is as before the frame.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

/// Default budget of a frame (`--frame-budget-ms`): the period of a 40 Hz
/// sensor.
pub const FRAME_BUDGET: Duration = Duration::from_millis(25);

/// Why a frame was not computed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Overloaded {
    /// The frames queued ahead would take it past its budget.
    #[error("server over capacity: this frame would be answered in about {expected_ms:.1} ms, past its budget of {budget_ms:.1} ms ({queued} frames queued ahead)")]
    WouldMissBudget {
        /// Expected time to the answer, ms.
        expected_ms: f64,
        /// The frame's budget, ms.
        budget_ms: f64,
        /// Frames queued or running ahead of it.
        queued: usize,
    },
    /// Its image would take the pixels being decoded at once past the
    /// server's `--decode-pixel-budget`.
    #[error("server over capacity: the pixels being decoded at once are at the server's budget (--decode-pixel-budget)")]
    DecodeBudget,
    /// It waited past its budget before a thread was free.
    #[error("server over capacity: this frame waited {waited_ms:.1} ms for a thread, past its budget of {budget_ms:.1} ms")]
    WaitedPastBudget {
        /// Time it waited, ms.
        waited_ms: f64,
        /// The frame's budget, ms.
        budget_ms: f64,
    },
}

/// The frame pool; cheap to clone.
#[derive(Clone)]
pub struct FramePool {
    inner: Arc<Inner>,
}

struct Inner {
    pool: Option<rayon::ThreadPool>,
    threads: usize,
    /// Frames admitted and not yet finished.
    in_flight: AtomicUsize,
    /// Seconds a frame has cost on a thread, a moving average (f64 bits;
    /// 0 until the first frame).
    cost: AtomicU64,
}

impl FramePool {
    /// A pool of `threads` threads (at least one), named `phytac-frame-i`.
    /// When the OS refuses the threads, frames run on the caller's thread
    /// (the async runtime's), and admission still bounds them.
    pub fn new(threads: usize) -> Self {
        let threads = threads.max(1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("phytac-frame-{i}"))
            .build()
            .map_err(|e| tracing::warn!(error = %e, "no frame threads; frames run inline"))
            .ok();
        Self {
            inner: Arc::new(Inner {
                pool,
                threads,
                in_flight: AtomicUsize::new(0),
                cost: AtomicU64::new(0),
            }),
        }
    }

    /// Threads of the pool.
    pub fn threads(&self) -> usize {
        self.inner.threads
    }

    /// Seconds a frame has cost lately (0 before the first).
    pub fn frame_cost(&self) -> Duration {
        Duration::from_secs_f64(f64::from_bits(self.inner.cost.load(Ordering::Relaxed)))
    }

    /// Frames admitted and not finished.
    pub fn in_flight(&self) -> usize {
        self.inner.in_flight.load(Ordering::Relaxed)
    }

    /// The expected answer time of a frame admitted now: it starts once
    /// the frames ahead beyond the threads have run, then costs one frame.
    fn expected(&self, ahead: usize) -> Duration {
        let cost = self.frame_cost();
        let waves = (ahead + 1).div_ceil(self.inner.threads);
        cost.mul_f64(waves as f64)
    }

    /// Admits a frame of `budget`, or refuses it at once when the frames
    /// ahead would take it past the budget (only a frame that would queue
    /// is refused: one that finds a thread free starts at once). O(1).
    pub fn admit(&self, budget: Duration) -> Result<Admitted, Overloaded> {
        let inner = &self.inner;
        let ahead = inner.in_flight.fetch_add(1, Ordering::AcqRel);
        let admitted = Admitted {
            pool: self.clone(),
            budget,
            counted: true,
            queued: ahead >= inner.threads,
        };
        if ahead >= inner.threads {
            let expected = self.expected(ahead);
            if expected > budget {
                drop(admitted);
                return Err(Overloaded::WouldMissBudget {
                    expected_ms: expected.as_secs_f64() * 1e3,
                    budget_ms: budget.as_secs_f64() * 1e3,
                    queued: ahead,
                });
            }
        }
        Ok(admitted)
    }

    fn record(&self, took: Duration) {
        let inner = &self.inner;
        let sample = took.as_secs_f64();
        let old = f64::from_bits(inner.cost.load(Ordering::Relaxed));
        let new = if old == 0.0 {
            sample
        } else {
            0.9 * old + 0.1 * sample
        };
        inner.cost.store(new.to_bits(), Ordering::Relaxed);
    }
}

/// A frame admitted to the pool; counted in flight until it has run or is
/// dropped.
pub struct Admitted {
    pool: FramePool,
    budget: Duration,
    counted: bool,
    /// Whether it found every thread busy: only such a frame is skipped
    /// for waiting (one that found a thread free runs, however late the
    /// OS starts it).
    queued: bool,
}

impl Admitted {
    /// Runs `job` on a frame thread and returns its result. `job` is told
    /// whether it started within the budget (`Ok`) or waited past it
    /// (`Err`: it should answer without computing). `None` only when the
    /// pool is gone or `job` panicked (logged; the fault fails this frame
    /// only). Cost: a queue push and a wake-up.
    pub async fn run<R: Send + 'static>(
        mut self,
        job: impl FnOnce(Result<(), Overloaded>) -> R + Send + 'static,
    ) -> Option<R> {
        let queued_at = Instant::now();
        let budget = self.budget;
        let queued = self.queued;
        let pool = self.pool.clone();
        let Some(threads) = &pool.inner.pool else {
            let out = job(Ok(()));
            self.finish(Some(queued_at.elapsed()));
            return Some(out);
        };
        let (tx, rx) = oneshot::channel();
        threads.spawn(move || {
            // A fault in a frame's computation fails that frame's stream,
            // not the process (rayon aborts on a panic that escapes a
            // spawned job).
            let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(move || {
                self.compute(queued, budget, queued_at, job)
            }));
            match ran {
                // The stream may have gone meanwhile: nothing to answer.
                Ok(out) => {
                    let _ = tx.send(out);
                }
                Err(panic) => {
                    let what = panic
                        .downcast_ref::<&str>()
                        .map(|s| s.to_string())
                        .or_else(|| panic.downcast_ref::<String>().cloned())
                        .unwrap_or_default();
                    tracing::error!(panic = %what, "a servo frame's computation panicked");
                }
            }
        });
        rx.await.ok()
    }

    /// Runs `job` on this thread, told whether it started within the
    /// budget, and leaves the pool's count.
    fn compute<R>(
        mut self,
        queued: bool,
        budget: Duration,
        queued_at: Instant,
        job: impl FnOnce(Result<(), Overloaded>) -> R,
    ) -> R {
        let waited = queued_at.elapsed();
        if queued && waited > budget {
            let out = job(Err(Overloaded::WaitedPastBudget {
                waited_ms: waited.as_secs_f64() * 1e3,
                budget_ms: budget.as_secs_f64() * 1e3,
            }));
            self.finish(None);
            out
        } else {
            let t0 = Instant::now();
            let out = job(Ok(()));
            self.finish(Some(t0.elapsed()));
            out
        }
    }

    /// Leaves the pool's count, recording the frame's cost if it ran.
    fn finish(&mut self, took: Option<Duration>) {
        if let Some(took) = took {
            self.pool.record(took);
        }
        if std::mem::take(&mut self.counted) {
            self.pool.inner.in_flight.fetch_sub(1, Ordering::AcqRel);
        }
    }
}

impl Drop for Admitted {
    fn drop(&mut self) {
        self.finish(None);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// With one thread held by a slow frame and the cost known, a frame
    /// that would queue past its budget is refused at once, one with a
    /// budget that fits is admitted, and a frame that waited past its
    /// budget is told so before it computes; the count returns to zero.
    /// Budgets are set from the cost the pool measured, so a busy machine
    /// (a slower warm-up frame) changes nothing.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn frames_past_their_budget_are_refused() {
        let pool = FramePool::new(1);
        // Teach the pool a frame costs about 20 ms.
        let warm = pool.admit(FRAME_BUDGET).expect("idle pool admits");
        warm.run(|_| std::thread::sleep(Duration::from_millis(20)))
            .await
            .expect("ran");
        let cost = pool.frame_cost();
        assert!(cost >= Duration::from_millis(20), "{cost:?}");
        assert_eq!(pool.in_flight(), 0);

        let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
        let slow = pool.admit(FRAME_BUDGET).expect("a free thread admits");
        let held = tokio::spawn(slow.run(move |_| release_rx.recv().ok()));
        tokio::time::sleep(Duration::from_millis(5)).await;
        // One ahead: the next frame would end after two frame costs.
        match pool.admit(cost.mul_f64(1.5)) {
            Err(Overloaded::WouldMissBudget {
                queued: 1,
                expected_ms,
                ..
            }) => {
                let two = 2.0 * cost.as_secs_f64() * 1e3;
                assert!((expected_ms - two).abs() < 1e-6, "{expected_ms} vs {two}")
            }
            other => panic!("expected a refusal, got {:?}", other.map(|_| ())),
        }
        let patient = pool.admit(cost * 100).expect("fits 100 costs");
        let waited = tokio::spawn(patient.run(|started| started));
        tokio::time::sleep(Duration::from_millis(5)).await;
        // Two ahead, three frame costs expected: admitted at 3.5, then the
        // thread is held past that.
        let tight = pool.admit(cost.mul_f64(3.5)).expect("fits 3.5 costs");
        let stale = tokio::spawn(tight.run(|started| started));
        tokio::time::sleep(cost * 5).await;
        release_tx.send(()).expect("release");
        held.await.expect("join").expect("ran");
        assert_eq!(waited.await.expect("join").expect("ran"), Ok(()));
        assert!(matches!(
            stale.await.expect("join").expect("ran"),
            Err(Overloaded::WaitedPastBudget { .. })
        ));
        assert_eq!(pool.in_flight(), 0, "every frame left the count");
    }

    /// A job that panics fails its frame only: `None`, the count back to
    /// zero, and the pool's thread still serves.
    #[tokio::test]
    async fn a_panicking_frame_fails_alone() {
        let pool = FramePool::new(1);
        let failed = pool
            .admit(FRAME_BUDGET)
            .expect("idle")
            .run(|_| -> u32 { panic!("a fault in one frame") })
            .await;
        assert_eq!(failed, None);
        assert_eq!(pool.in_flight(), 0);
        let next = pool.admit(FRAME_BUDGET).expect("idle").run(|_| 7).await;
        assert_eq!(next, Some(7), "the thread survived");
    }
}
