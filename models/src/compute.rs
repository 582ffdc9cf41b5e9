//! The threads every network runs on.
//!
//! candle's matmul and this crate's kernels split their work with rayon. At
//! the sizes phytac runs (one U-Net step on a 14 × 8 latent is a few hundred
//! small ops), two fixed costs of doing so measured larger than the
//! arithmetic:
//!
//! - candle asks for its thread count on every matmul, and without
//!   `RAYON_NUM_THREADS` in the environment it counts physical cores by
//!   reading `/proc/cpuinfo` (about 90 reads per U-Net forward, 2.6 of its
//!   14 ms at batch 1). [`pin_thread_count`] puts the count in the
//!   environment once; [`threads`] caches it for this crate's kernels.
//! - a rayon call from a thread outside the pool (the main thread, a tokio
//!   blocking thread) queues a job and sleeps until a worker has run it, so
//!   every parallel op pays a cross-thread wake-up. [`run`] moves a whole
//!   piece of work (a prediction, a training run) onto a worker, where
//!   nested parallel ops split in place. U-Net forward at batch 1: 10.4 →
//!   6–8 ms.

use std::sync::OnceLock;

/// The thread count candle and this crate's kernels use: `RAYON_NUM_THREADS`
/// when set, else candle's default (the physical cores). Read once, then
/// free.
pub fn threads() -> usize {
    static THREADS: OnceLock<usize> = OnceLock::new();
    *THREADS.get_or_init(|| candle_core::utils::get_num_threads().max(1))
}

/// Sets `RAYON_NUM_THREADS` to [`threads`] when it is unset or not a
/// positive number, so candle stops re-counting cores on every matmul.
/// Binaries call it first thing in `main`, before any other thread exists:
/// changing the environment while another thread reads it is a data race.
pub fn pin_thread_count() {
    let set = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .is_some_and(|n| n > 0);
    if !set {
        std::env::set_var("RAYON_NUM_THREADS", threads().to_string());
    }
}

/// The pool [`run`] uses: [`threads`] workers, built on first use. `None`
/// when the OS refused the threads; work then runs on the caller.
fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads())
            .thread_name(|i| format!("phytac-compute-{i}"))
            .build()
            .ok()
    })
    .as_ref()
}

/// Runs `f` on a worker of the compute pool and returns its result; the
/// caller blocks meanwhile. Called from inside the pool, `f` runs in place.
/// Cost: one wake-up, instead of one per parallel op inside `f`. Callers
/// from several threads share the pool's workers.
pub fn run<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match pool() {
        Some(p) => p.install(f),
        None => f(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_executes_on_a_pool_worker_and_nests() {
        let outer = run(|| {
            let here = rayon::current_thread_index();
            let inner = run(rayon::current_thread_index);
            (here, inner)
        });
        assert!(outer.0.is_some(), "run did not move onto a worker");
        assert_eq!(outer.0, outer.1, "a nested run left its worker");
    }

    #[test]
    fn threads_is_positive_and_stable() {
        assert!(threads() >= 1);
        assert_eq!(threads(), threads());
    }
}
