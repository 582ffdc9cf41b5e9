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
//! Even split in place, the ops of one U-Net step are too small to gain
//! much from a second thread (batch 8: 31.6 ms on two against 33.0 on
//! one), while two independent threads each run such a step at full
//! speed side by side. So batches are cut into shares, each run on a
//! *lane* ([`run_in_lanes`]): a one-worker pool per core, on which every
//! op runs unsplit.
//!
//! And one of memory: every op allocates its output, and glibc serves
//! blocks over 128 kB (a batch-16 activation) by `mmap`, returning them to
//! the OS on free, so each op's output is fresh pages the kernel faults in
//! and zeroes. [`init_process`] raises that threshold to glibc's maximum
//! (32 MB) and stops heap trimming, so freed activations are reused: a
//! U-Net training step at batch 16 went from 191 to 157 ms (median). The
//! cost is that the process keeps its peak heap.

use std::sync::OnceLock;

/// The thread count this crate's kernels split their work over: the
/// configured count ([`configured_threads`]), or 1 on a lane
/// ([`run_serial`], [`run_in_lanes`]). Cost: a thread-local read.
pub fn threads() -> usize {
    configured_threads().min(rayon::current_num_threads().max(1))
}

/// The thread count candle and the compute pool use: `RAYON_NUM_THREADS`
/// when set, else candle's default (the physical cores). Read once, then
/// free.
pub fn configured_threads() -> usize {
    static THREADS: OnceLock<usize> = OnceLock::new();
    *THREADS.get_or_init(|| candle_core::utils::get_num_threads().max(1))
}

/// Why [`init_process`] refused to run.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InitError {
    /// Other threads exist already: writing the environment now could race
    /// with one of them reading it.
    #[error(
        "init_process must run before any other thread starts; {0} threads are running (call it first thing in main)"
    )]
    ThreadsRunning(usize),
}

/// Process set-up for network work. The contract: call it first thing in
/// `main`, before any other thread exists (it writes the environment,
/// which another thread reading it at the same time would race with). On
/// Linux it enforces that by counting the process's threads, and changes
/// nothing, returning [`InitError::ThreadsRunning`], when there is more
/// than one; elsewhere the contract is the caller's. What it does:
///
/// - sets `RAYON_NUM_THREADS` to [`threads`] when it is unset or not a
///   positive number, so candle stops re-counting cores on every matmul;
/// - on glibc, keeps freed blocks of up to 32 MB in the heap instead of
///   unmapping them (`mallopt`: mmap threshold 32 MB, no trimming).
///
/// Costs a directory listing of `/proc/self/task` and one core count.
pub fn init_process() -> Result<(), InitError> {
    if let Some(n) = running_threads().filter(|&n| n > 1) {
        return Err(InitError::ThreadsRunning(n));
    }
    let set = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .is_some_and(|n| n > 0);
    if !set {
        std::env::set_var("RAYON_NUM_THREADS", configured_threads().to_string());
    }
    keep_freed_memory();
    Ok(())
}

/// Threads of this process, where the OS tells (Linux: `/proc/self/task`).
fn running_threads() -> Option<usize> {
    std::fs::read_dir("/proc/self/task").ok().map(|d| d.count())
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

/// The pool [`run`] uses: [`configured_threads`] workers, built on first
/// use. `None` when the OS refused the threads; work then runs on the
/// caller.
fn pool() -> Option<&'static rayon::ThreadPool> {
    static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();
    POOL.get_or_init(|| build_pool(configured_threads(), "phytac-compute"))
        .as_ref()
}

/// The lanes: [`configured_threads`] pools of one worker each, built on
/// first use (fewer when the OS refused threads).
fn lanes() -> &'static [rayon::ThreadPool] {
    static LANES: OnceLock<Vec<rayon::ThreadPool>> = OnceLock::new();
    LANES.get_or_init(|| {
        (0..configured_threads())
            .filter_map(|i| build_pool(1, &format!("phytac-lane-{i}")))
            .collect()
    })
}

/// How many lanes [`run_in_lanes`] spreads work over (0 only when the OS
/// refused every thread).
pub fn lane_count() -> usize {
    lanes().len()
}

fn build_pool(threads: usize, name: &str) -> Option<rayon::ThreadPool> {
    let name = name.to_string();
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(move |i| format!("{name}-{i}"))
        .build()
        .ok()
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

/// Runs `f` on a worker of its own, where every parallel op inside runs
/// in place, unsplit, and returns its result; the caller blocks
/// meanwhile. For small work (what a lane does): the U-Net step
/// at batch 1 took 4.6 ms on one thread against 5.7–6.0 ms split over
/// two (extra-blocks-2 U-Net, 2-core machine), its ops being too small to
/// pay for the hand-offs, and the other core stays free for other
/// requests. Callers from several threads take turns on the one worker.
pub fn run_serial<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match lanes().first() {
        Some(p) => p.install(f),
        None => f(),
    }
}

/// `rows` cut into `parts` contiguous shares as `(start, len)`, their
/// lengths differing by at most one. O(parts).
pub fn shares(rows: usize, parts: usize) -> Vec<(usize, usize)> {
    let parts = parts.max(1);
    (0..parts)
        .map(|i| (i * rows / parts, (i + 1) * rows / parts - i * rows / parts))
        .collect()
}

/// Runs `f` on every item at once, item i on lane i mod [`lane_count`]
/// (each lane one thread, where the ops inside run unsplit, as in
/// [`run_serial`]), and returns the results in order; the caller blocks
/// until all are done. This is how a batch uses both cores: the same
/// U-Net step at batch 8 took 32 ms on each of two independent threads at
/// once, as on one alone, where splitting each op of one batch over two
/// threads took 31.6 ms against 33.0 on one (the ops are too small to pay
/// for their hand-offs). Cost: a job queued on each lane; no thread is
/// started (the lanes' workers are the only threads that run it).
pub fn run_in_lanes<T: Send, R: Send>(items: Vec<T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    let lanes = lanes();
    if lanes.is_empty() {
        return items.into_iter().map(f).collect();
    }
    let mut slots: Vec<Option<R>> = items.iter().map(|_| None).collect();
    let mut per_lane: Vec<Vec<(T, &mut Option<R>)>> = lanes.iter().map(|_| Vec::new()).collect();
    for (i, (item, slot)) in items.into_iter().zip(slots.iter_mut()).enumerate() {
        per_lane[i % lanes.len()].push((item, slot));
    }
    spread(lanes, per_lane, &f);
    slots
        .into_iter()
        .map(|slot| slot.expect("a lane's scope ends only when all its jobs have run"))
        .collect()
}

/// Runs each lane's jobs on that lane, all lanes at once: the last lane's
/// jobs are spawned into its scope, the rest recursively inside it, lane
/// 0's on the caller's `install`; every scope waits for its jobs.
fn spread<T: Send, R: Send>(
    lanes: &[rayon::ThreadPool],
    mut per_lane: Vec<Vec<(T, &mut Option<R>)>>,
    f: &(impl Fn(T) -> R + Sync),
) {
    let (Some((last, rest)), Some(jobs)) = (lanes.split_last(), per_lane.pop()) else {
        return;
    };
    if rest.is_empty() {
        last.install(|| {
            for (item, slot) in jobs {
                *slot = Some(f(item));
            }
        });
        return;
    }
    last.in_place_scope(|scope| {
        for (item, slot) in jobs {
            scope.spawn(move |_| *slot = Some(f(item)));
        }
        spread(rest, per_lane, f);
    });
}

/// Runs `a` on the first lane and `b` on the second at once, and returns
/// both results; the caller blocks until both are done. For two different
/// pieces of work that do not wait for each other (a goal's sampling and
/// the decoding of its first contact). With one lane both run on it, one
/// after the other; with none, on the caller. Cost: a job queued on the
/// second lane; no thread is started.
pub fn join_in_lanes<RA: Send, RB: Send>(
    a: impl FnOnce() -> RA + Send,
    b: impl FnOnce() -> RB + Send,
) -> (RA, RB) {
    match lanes() {
        [] => (a(), b()),
        [only] => (only.install(a), only.install(b)),
        [first, second, ..] => {
            let mut rb = None;
            let ra = second.in_place_scope(|scope| {
                scope.spawn(|_| rb = Some(b()));
                first.install(a)
            });
            (
                ra,
                rb.expect("the second lane's scope ends only when its job has run"),
            )
        }
    }
}

/// How the compute pool's and the lanes' workers are scheduled against
/// the process's other threads ([`set_worker_priority`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorkerPriority {
    /// A nice value (Linux: 0 normal, 19 lowest): the workers get a share
    /// of a contended core by weight (nice 10: 110 against a normal
    /// thread's 1024).
    Nice(i32),
    /// Linux's `SCHED_IDLE`: the workers run only on CPU time no normal
    /// thread wants, and a normal thread that wakes takes the core from
    /// them at once (a nice value only lowers their share: the scheduler
    /// may let one finish its slice first).
    Idle,
}

/// Lowers the scheduling priority of every worker of the compute pool and
/// of the lanes (the threads goal prediction and training run on): a
/// service gives its control loop, which runs on other threads at normal
/// priority, the CPU first. Raising priority back needs privilege, so a
/// higher priority than the workers have fails. Cost: one job on every
/// worker.
pub fn set_worker_priority(priority: WorkerPriority) -> std::io::Result<()> {
    let results: Vec<std::io::Result<()>> = pool()
        .into_iter()
        .chain(lanes())
        .flat_map(|p| p.broadcast(|_| set_current_thread_priority(priority)))
        .collect();
    results.into_iter().collect()
}

/// Whether the calling thread runs under `SCHED_IDLE` (Linux), `None`
/// elsewhere.
pub fn current_thread_is_idle_class() -> Option<bool> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: a plain system call on this thread.
        let policy = unsafe { libc::sched_getscheduler(0) };
        (policy >= 0).then_some(policy == libc::SCHED_IDLE)
    }
    #[cfg(not(target_os = "linux"))]
    None
}

/// Hands the heap's free memory back to the OS (glibc: `malloc_trim`),
/// which [`init_process`] otherwise keeps for speed: a server calls it
/// once the load has gone, so that its resident memory falls back to what
/// it holds. Cost: a walk over the heap's free blocks (about a
/// millisecond for a few hundred MB); a no-op elsewhere.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages; it takes the
    // allocator's locks itself.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// The niceness of the calling thread (Linux), `None` elsewhere.
pub fn current_thread_niceness() -> Option<i32> {
    #[cfg(target_os = "linux")]
    {
        // getpriority returns -1 both for nice -1 and for an error: errno
        // tells them apart.
        // SAFETY: plain system calls on this thread's id; errno is
        // thread-local.
        unsafe {
            *libc::__errno_location() = 0;
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            let nice = libc::getpriority(libc::PRIO_PROCESS, tid);
            (*libc::__errno_location() == 0).then_some(nice)
        }
    }
    #[cfg(not(target_os = "linux"))]
    None
}

fn set_current_thread_priority(priority: WorkerPriority) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        // On Linux a nice value and a policy belong to a thread (its task
        // id; 0 is the caller), not to the whole process as POSIX says.
        // SAFETY: plain system calls on this thread.
        let rc = unsafe {
            match priority {
                WorkerPriority::Nice(nice) => {
                    let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
                    libc::setpriority(libc::PRIO_PROCESS, tid, nice)
                }
                WorkerPriority::Idle => {
                    let param = libc::sched_param { sched_priority: 0 };
                    libc::sched_setscheduler(0, libc::SCHED_IDLE, &param)
                }
            }
        };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = priority;
        Err(std::io::Error::new(
            std::io::ErrorKind::Unsupported,
            "per-thread priorities are set on Linux only",
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn init_process_refuses_once_other_threads_run() {
        // The test harness runs this test beside its main thread, so the
        // process has several threads: the contract is broken and nothing
        // may be written. A spawned, parked thread makes that certain.
        let (tx, rx) = std::sync::mpsc::channel::<()>();
        let t = std::thread::spawn(move || rx.recv().ok());
        match running_threads() {
            Some(n) => {
                assert!(n >= 2, "{n} threads with one spawned");
                assert!(matches!(init_process(), Err(InitError::ThreadsRunning(m)) if m >= 2));
            }
            None => eprintln!("SKIPPED: this OS does not list a process's threads"),
        }
        drop(tx);
        let _ = t.join();
    }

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

    #[test]
    fn shares_cover_the_rows_once_and_evenly() {
        assert_eq!(shares(5, 2), vec![(0, 2), (2, 3)]);
        assert_eq!(shares(16, 2), vec![(0, 8), (8, 8)]);
        assert_eq!(shares(3, 1), vec![(0, 3)]);
    }

    #[test]
    fn lanes_run_every_item_serially_and_keep_the_order() {
        let items: Vec<usize> = (0..5).collect();
        let out = run_in_lanes(items, |i| (i * i, threads(), rayon::current_thread_index()));
        let squares: Vec<usize> = out.iter().map(|r| r.0).collect();
        assert_eq!(squares, vec![0, 1, 4, 9, 16]);
        for (_, count, index) in out {
            assert_eq!(
                count, 1,
                "an item in a lane would split over {count} threads"
            );
            assert_eq!(index, Some(0), "an item ran outside its lane's worker");
        }
    }

    /// One item per lane: each waits for all the others, so this returns
    /// only if they run at the same time, each on a lane's worker.
    #[test]
    fn lane_items_run_at_once_on_the_lanes_workers() {
        let n = lane_count();
        let met = std::sync::Barrier::new(n);
        let names = run_in_lanes((0..n).collect(), |_| {
            met.wait();
            std::thread::current().name().map(str::to_owned)
        });
        for name in names {
            assert!(
                name.as_deref()
                    .is_some_and(|n| n.starts_with("phytac-lane-")),
                "an item ran on {name:?}"
            );
        }
    }

    /// The workers take the niceness; the caller keeps its own.
    #[test]
    fn worker_niceness_is_set_on_the_workers_only() {
        let Some(mine) = current_thread_niceness() else {
            eprintln!("SKIPPED: per-thread priorities are Linux-only");
            return;
        };
        let target = (mine + 4).min(19);
        set_worker_priority(WorkerPriority::Nice(target))
            .expect("raising niceness needs no privilege");
        assert_eq!(run_serial(current_thread_niceness), Some(target));
        assert_eq!(run(current_thread_niceness), Some(target));
        let on_lanes = run_in_lanes(vec![(); lane_count()], |()| current_thread_niceness());
        assert!(on_lanes.iter().all(|&n| n == Some(target)), "{on_lanes:?}");
        assert_eq!(
            current_thread_niceness(),
            Some(mine),
            "the caller was reniced"
        );
    }

    /// A thread put under SCHED_IDLE reports it; others stay as they were.
    #[test]
    fn a_thread_can_move_to_the_idle_class() {
        let Some(before) = current_thread_is_idle_class() else {
            eprintln!("SKIPPED: per-thread priorities are Linux-only");
            return;
        };
        let moved = std::thread::spawn(|| {
            set_current_thread_priority(WorkerPriority::Idle)
                .expect("moving to SCHED_IDLE needs no privilege");
            current_thread_is_idle_class()
        })
        .join()
        .expect("thread");
        assert_eq!(moved, Some(true));
        assert_eq!(current_thread_is_idle_class(), Some(before));
    }

    #[test]
    fn joined_work_runs_at_once_on_two_lanes() {
        let (a, b) = join_in_lanes(|| (threads(), 2), || (threads(), 3));
        assert_eq!((a.1, b.1), (2, 3), "results came back swapped");
        assert_eq!((a.0, b.0), (1, 1), "joined work would split its ops");
        if lane_count() >= 2 {
            // Each side waits for the other: this returns only if both
            // run at the same time.
            let met = std::sync::Barrier::new(2);
            let (x, y) = join_in_lanes(|| met.wait().is_leader(), || met.wait().is_leader());
            assert!(x != y, "one leader per barrier");
        }
    }

    #[test]
    fn serial_work_sees_one_thread_and_runs_on_its_own_worker() {
        let (count, index) = run_serial(|| (threads(), rayon::current_thread_index()));
        assert_eq!(
            count, 1,
            "kernels would split serial work over {count} threads"
        );
        assert_eq!(index, Some(0), "run_serial did not move onto its worker");
        assert_eq!(run(threads), configured_threads());
    }
}
