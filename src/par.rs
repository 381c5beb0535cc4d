//! Two-way fork-join on one helper thread, for the places where a solve's work splits into
//! two independent halves of a fraction of a millisecond each: the `ldl` factorization and
//! solves of a horizon cut in two, the constraint, Jacobian and Hessian callbacks, the initial
//! guess beside the NLP's build, the two trajectory CSVs, and Ipopt's long vector loops
//! (`crate::ipopt::dense`).
//!
//! A thread per call would cost more than such a half (spawning is tens of microseconds), so
//! one helper thread lives for the whole process: [`join`] posts the second half to it, runs
//! the first half itself, and then takes the second half back if the helper has not started it
//! (a helper that is asleep, or has no core because the machine is busy, never delays the
//! caller by more than the half it did not do). Between jobs the helper spins for
//! [`SPIN`] before it sleeps: Ipopt's own work between two jobs is mostly shorter, and a
//! sleeping helper costs the caller a wake-up system call (1.7% of the caller's samples in
//! `perf` with 200 us) and starts late. Measured (50 interleaved rounds, medians): 200 us
//! 92.4 / 22.4 ms at h = 0.1 / 0.5, 1 ms 89.8 / 22.3, 5 ms 90.1 / 24.1.
//!
//! The helper is started at the first [`join`] when the machine has two or more cores and
//! `MUXOCP_THREADS` is not `1` (batch runs set it for their child processes when they run
//! several at once). Only one caller at a time uses it; another thread that calls [`join`]
//! meanwhile runs both halves itself. Which thread runs a half never changes its result.
//!
//! While it waits for a job the helper also maps the heap's next fresh pages ahead of the
//! caller (`crate::heap::prefault_some`, 64 KiB at a time, so that a posted job waits at most
//! that long); [`start`] starts it at the beginning of a solve for that.
//!
//! [`spawn`] hands the helper a job to run while the caller goes on (the fixed-schedule NLP,
//! built while Ipopt sets up the relaxation); [`Pending::wait`] takes it back if the helper has
//! not started it. Joins while it runs do both halves on their caller.

use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::thread::Thread;
use std::time::{Duration, Instant};

/// How long the helper waits for the next job before it sleeps.
pub const SPIN: Duration = Duration::from_millis(1);

const IDLE: u32 = 0;
const POSTED: u32 = 1;
const RUNNING: u32 = 2;
const DONE: u32 = 3;

/// A type-erased pointer to a job on the caller's stack.
#[derive(Clone, Copy)]
struct JobRef {
    data: *const (),
    call: unsafe fn(*const ()),
    /// a [`spawn`]ed job: the helper itself frees the helper when it is done (no caller waits
    /// in [`join`] to do it)
    detached: bool,
}

struct Helper {
    state: AtomicU32,
    /// written by the caller before POSTED, read by the helper after it took POSTED
    job: UnsafeCell<Option<JobRef>>,
    /// a caller is using the helper
    busy: AtomicBool,
    thread: Thread,
}

// SAFETY: `job` is only written while `state` is IDLE by the one caller holding `busy`, and
// only read by the helper after it moved `state` from POSTED to RUNNING (acquire/release).
unsafe impl Sync for Helper {}
unsafe impl Send for Helper {}

fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let off = std::env::var_os("MUXOCP_THREADS").is_some_and(|v| v == "1");
        if cores < 2 || off {
            return None;
        }
        let slot: &'static OnceLock<&'static Helper> = Box::leak(Box::new(OnceLock::new()));
        let t = std::thread::Builder::new()
            .name("mux-ocp-helper".into())
            .spawn(move || {
                let h = loop {
                    match slot.get() {
                        Some(h) => break *h,
                        None => std::thread::park(),
                    }
                };
                work(h)
            })
            .ok()?;
        let h: &'static Helper = Box::leak(Box::new(Helper {
            state: AtomicU32::new(IDLE),
            job: UnsafeCell::new(None),
            busy: AtomicBool::new(false),
            thread: t.thread().clone(),
        }));
        let _ = slot.set(h);
        t.thread().unpark();
        Some(h)
    })
}

fn work(h: &'static Helper) -> ! {
    loop {
        let mut t0 = Instant::now();
        let mut spins = 0u32;
        while h.state.load(Ordering::Acquire) != POSTED {
            std::hint::spin_loop();
            spins += 1;
            if !spins.is_multiple_of(64) {
                continue;
            }
            if crate::heap::prefault_some() {
                // the time mapping the heap's next pages took does not count as waiting
                t0 = Instant::now();
            } else if t0.elapsed() > SPIN {
                // a post after this check unparks us (park returns at once on a pending token)
                if h.state.load(Ordering::Acquire) != POSTED {
                    std::thread::park();
                }
                break;
            }
        }
        if h.state
            .compare_exchange(POSTED, RUNNING, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            // SAFETY: the caller wrote the job before POSTED and waits for DONE before its stack
            // frame (which the job points into) goes away
            let detached = unsafe {
                match *h.job.get() {
                    Some(j) => {
                        (j.call)(j.data);
                        j.detached
                    }
                    None => false,
                }
            };
            if detached {
                // SAFETY: nobody else touches `job` while we hold the state RUNNING
                unsafe { *h.job.get() = None };
                h.state.store(IDLE, Ordering::Release);
                h.busy.store(false, Ordering::Release);
            } else {
                h.state.store(DONE, Ordering::Release);
            }
        }
    }
}

/// Start the helper thread now, where there is to be one, so that it maps the heap's next
/// pages from the start of a solve.
pub fn start() {
    let _ = helper();
}

/// The helper, taken for one caller (its `busy` flag set), when there is one, it is enabled and
/// no other caller has it.
fn claim() -> Option<&'static Helper> {
    helper().filter(|_| ENABLED.load(Ordering::Relaxed)).filter(|h| {
        h.busy
            .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
            .is_ok()
    })
}

/// Run `a` and `b`, `b` on the helper thread when it is free and starts in time; returns both
/// results. A panic in either is resumed here after both have finished.
pub fn join<RA, RB>(a: impl FnOnce() -> RA + Send, b: impl FnOnce() -> RB + Send) -> (RA, RB)
where
    RA: Send,
    RB: Send,
{
    let Some(h) = claim() else {
        return (a(), b());
    };
    struct Job<F, R> {
        f: Option<F>,
        r: Option<std::thread::Result<R>>,
    }
    unsafe fn call<F: FnOnce() -> R, R>(p: *const ()) {
        // SAFETY: `p` is the `Job<F, R>` of the `join` frame that posted it, alive until DONE,
        // and only this call touches it meanwhile
        let job = unsafe { &mut *(p as *mut Job<F, R>) };
        if let Some(f) = job.f.take() {
            job.r = Some(catch_unwind(AssertUnwindSafe(f)));
        }
    }
    fn job_ref<F: FnOnce() -> R, R>(job: &mut Job<F, R>) -> JobRef {
        JobRef {
            data: job as *mut Job<F, R> as *const (),
            call: call::<F, R>,
            detached: false,
        }
    }
    let mut job = Job { f: Some(b), r: None };
    let jr = job_ref(&mut job);
    // SAFETY: state is IDLE and we hold `busy`: the helper does not read `job` now
    unsafe { *h.job.get() = Some(jr) };
    h.state.store(POSTED, Ordering::Release);
    h.thread.unpark();
    let ra = catch_unwind(AssertUnwindSafe(a));
    if h.state
        .compare_exchange(POSTED, IDLE, Ordering::AcqRel, Ordering::Acquire)
        .is_ok()
    {
        // the helper had not started: do it here
        // SAFETY: the helper can no longer take the job
        unsafe { (jr.call)(jr.data) };
    } else {
        wait_until(|| h.state.load(Ordering::Acquire) == DONE);
        h.state.store(IDLE, Ordering::Release);
    }
    // SAFETY: the job is finished; nobody else refers to it
    unsafe { *h.job.get() = None };
    h.busy.store(false, Ordering::Release);
    let rb = job.r.take().expect("the second half ran");
    match (ra, rb) {
        (Ok(a), Ok(b)) => (a, b),
        (Err(e), _) | (_, Err(e)) => resume_unwind(e),
    }
}

/// Spin until `done` (the helper finishing a job it started), yielding the core after the
/// first few thousand tries.
fn wait_until(done: impl Fn() -> bool) {
    let mut spins = 0u32;
    while !done() {
        std::hint::spin_loop();
        spins += 1;
        if spins > 1 << 12 {
            std::thread::yield_now();
        }
    }
}

/// A job [`spawn`] handed to the helper thread, or its result when it ran at once.
pub struct Pending<T: Send + 'static>(PendingState<T>);

enum PendingState<T: Send + 'static> {
    Ready(std::thread::Result<T>),
    Posted(std::sync::Arc<Background<T>>),
}

/// A spawned job and its result, shared by the helper and the [`Pending`] handle.
struct Background<T> {
    f: UnsafeCell<Option<Box<dyn FnOnce() -> T + Send>>>,
    r: UnsafeCell<Option<std::thread::Result<T>>>,
    /// whoever sets it first (the helper when it starts the job, or [`Pending::wait`]) runs `f`
    taken: AtomicBool,
    /// the helper has stored `r`
    done: AtomicBool,
}

// SAFETY: `f` is touched only by the one thread that set `taken`; `r` only by the helper before
// it sets `done` (release) and by the handle after it saw `done` (acquire).
unsafe impl<T: Send> Sync for Background<T> {}

/// Run `f` on the helper thread while the caller goes on; [`Pending::wait`] returns its result.
/// For work the caller needs later and that fits in a stretch where the helper has nothing to
/// do. While it runs the helper is taken: [`join`]s meanwhile run both halves on their caller.
/// Without a free helper (one core, `MUXOCP_THREADS=1`, in use) `f` runs here, now.
pub fn spawn<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Pending<T> {
    let Some(h) = claim() else {
        return Pending(PendingState::Ready(catch_unwind(AssertUnwindSafe(f))));
    };
    let job = std::sync::Arc::new(Background {
        f: UnsafeCell::new(Some(Box::new(f) as Box<dyn FnOnce() -> T + Send>)),
        r: UnsafeCell::new(None),
        taken: AtomicBool::new(false),
        done: AtomicBool::new(false),
    });
    unsafe fn call<T>(p: *const ()) {
        // SAFETY: `p` came from `Arc::into_raw` in `spawn`: the helper's reference, given back
        let job = unsafe { std::sync::Arc::from_raw(p as *const Background<T>) };
        if !job.taken.swap(true, Ordering::AcqRel) {
            // SAFETY: we set `taken`: `f` is ours, and `r` until `done`
            if let Some(f) = unsafe { (*job.f.get()).take() } {
                let r = catch_unwind(AssertUnwindSafe(f));
                unsafe { *job.r.get() = Some(r) };
            }
            job.done.store(true, Ordering::Release);
        }
    }
    let jr = JobRef {
        data: std::sync::Arc::into_raw(job.clone()) as *const (),
        call: call::<T>,
        detached: true,
    };
    // SAFETY: state is IDLE and we hold `busy`: the helper does not read `job` now. From here the
    // helper owns the post: it runs (or, if `wait` took the job first, just retires) it, and then
    // frees itself
    unsafe { *h.job.get() = Some(jr) };
    h.state.store(POSTED, Ordering::Release);
    h.thread.unpark();
    Pending(PendingState::Posted(job))
}

impl<T: Send + 'static> Pending<T> {
    /// The job's result: run here if the helper has not started it, else waited for. A panic in
    /// the job is resumed here.
    pub fn wait(self) -> T {
        let r = match self.0 {
            PendingState::Ready(r) => r,
            PendingState::Posted(job) => {
                if !job.taken.swap(true, Ordering::AcqRel) {
                    // the helper has not started it: here, now (the helper retires the post)
                    // SAFETY: we set `taken`: `f` is ours
                    let f = unsafe { (*job.f.get()).take() }.expect("a spawned job runs once");
                    catch_unwind(AssertUnwindSafe(f))
                } else {
                    wait_until(|| job.done.load(Ordering::Acquire));
                    // SAFETY: done: nobody else touches `r` any more
                    unsafe { (*job.r.get()).take() }.expect("a spawned job stores its result")
                }
            }
        };
        r.unwrap_or_else(|e| resume_unwind(e))
    }
}

static ENABLED: AtomicBool = AtomicBool::new(true);

/// Let [`join`] use the helper (the default) or not: tests compare both in one process.
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_halves_run_and_return_their_results() {
        for i in 0..2000u64 {
            let mut v = vec![0u64; 64];
            let (l, r) = v.split_at_mut(32);
            let (a, b) = join(
                || {
                    l.iter_mut().for_each(|x| *x = i);
                    1
                },
                || {
                    r.iter_mut().for_each(|x| *x = i + 1);
                    2
                },
            );
            assert_eq!((a, b), (1, 2));
            assert!(v[..32].iter().all(|&x| x == i) && v[32..].iter().all(|&x| x == i + 1));
        }
    }

    #[test]
    fn spawned_jobs_return_their_results_whoever_runs_them() {
        for i in 0..500u64 {
            let p = spawn(move || (0..1000u64).map(|k| k * i).sum::<u64>());
            // sometimes the caller takes the job back, sometimes it waits for the helper
            if i % 3 == 0 {
                std::thread::yield_now();
            }
            // joins while it runs: both halves here, results unchanged
            assert_eq!(join(|| i, || i + 1), (i, i + 1));
            assert_eq!(p.wait(), 499_500 * i);
        }
        // the helper is free again afterwards
        assert_eq!(join(|| 5, || 6), (5, 6));
        let r = catch_unwind(|| spawn(|| -> u32 { panic!("spawned") }).wait());
        assert!(r.is_err());
        assert_eq!(spawn(|| 7).wait(), 7);
    }

    #[test]
    fn a_panic_in_the_second_half_reaches_the_caller() {
        let r = catch_unwind(|| join(|| 1, || -> i32 { panic!("second") }));
        assert!(r.is_err());
        // the helper is usable again
        assert_eq!(join(|| 3, || 4), (3, 4));
    }
}
