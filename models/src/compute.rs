//! The threads every network runs on, and the process set-up for them.
//!
//! candle's matmul and this crate's kernels split their work with rayon. At
//! the sizes phytac runs (one U-Net step on a 14 × 8 latent is a few hundred
//! small ops), two fixed costs of doing so measured larger than the
//! arithmetic:
//!
//! - candle asks for its thread count on every matmul, and without
//!   `RAYON_NUM_THREADS` in the environment it counts physical cores by
//!   reading `/proc/cpuinfo` (about 90 reads per U-Net forward, 2.6 of its
//!   14 ms at batch 1). [`init_process`] puts the count in the
//!   environment once; [`threads`] caches it for this crate's kernels.
//! - a rayon call from a thread outside the pool (the main thread, a tokio
//!   blocking thread) queues a job and sleeps until a worker has run it, so
//!   every parallel op pays a cross-thread wake-up. [`run`] moves a whole
//!   piece of work (a prediction, a training run) onto a worker, where
//!   nested parallel ops split in place. U-Net forward at batch 1: 10.4 →
//!   6–8 ms.
//!
//! And one of memory: every op allocates its output, and glibc serves
//! blocks over 128 kB (a batch-16 activation) by `mmap`, returning them to
//! the OS on free, so each op's output is fresh pages the kernel faults in
//! and zeroes. [`init_process`] raises that threshold to glibc's maximum
//! (32 MB) and stops heap trimming, so freed activations are reused: a
//! U-Net training step at batch 16 went from 191 to 157 ms (median). The
//! cost is that the process keeps its peak heap.

use std::sync::OnceLock;

/// The thread count candle and this crate's kernels use: `RAYON_NUM_THREADS`
/// when set, else candle's default (the physical cores). Read once, then
/// free.
pub fn threads() -> usize {
    static THREADS: OnceLock<usize> = OnceLock::new();
    *THREADS.get_or_init(|| candle_core::utils::get_num_threads().max(1))
}

/// Process set-up for network work; binaries call it first thing in
/// `main`, before any other thread exists (it writes the environment,
/// which another thread reading it at the same time would race with):
///
/// - sets `RAYON_NUM_THREADS` to [`threads`] when it is unset or not a
///   positive number, so candle stops re-counting cores on every matmul;
/// - on glibc, keeps freed blocks of up to 32 MB in the heap instead of
///   unmapping them (`mallopt`: mmap threshold 32 MB, no trimming).
pub fn init_process() {
    let set = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .is_some_and(|n| n > 0);
    if !set {
        std::env::set_var("RAYON_NUM_THREADS", threads().to_string());
    }
    keep_freed_memory();
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn keep_freed_memory() {
    // glibc's largest mmap threshold on 64-bit targets; larger values are
    // refused.
    const MMAP_THRESHOLD: libc::c_int = 32 * 1024 * 1024;
    // SAFETY: mallopt only changes allocator parameters; it is called
    // before other threads allocate concurrently (see `init_process`).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX);
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn keep_freed_memory() {}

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
