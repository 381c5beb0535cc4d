//! Ipopt's CPU clock, read at most once per millisecond.
//!
//! Ipopt 3.11 times every step of every iteration with `getrusage` (two calls per start and
//! per end of a timed task: about 5,900 system calls in one h = 0.5 satellite solve), for
//! timing statistics mux-ocp never prints, and it has no option to turn that off. When Ipopt is
//! linked statically, the linker sends its calls here (`-Wl,--wrap=getrusage`, see build.rs):
//! Ipopt's `RUSAGE_SELF` is answered with the calling thread's CPU time (`RUSAGE_THREAD`),
//! read from the kernel when at least a millisecond of wall-clock time (a vDSO read, no system
//! call) has passed since that thread's last read, and the last reading returned otherwise.
//! `max_cpu_time` (mux-ocp's `--time-limit`) is thus checked against the CPU time of the thread
//! that runs Ipopt, at most 1 ms old: the helper thread (`crate::par`), which spins between its
//! jobs, does not count, so a limit means the same with one thread or two. Any other `who`
//! goes to the kernel every time.

use std::cell::Cell;
use std::os::raw::c_int;
use std::time::{Duration, Instant};

unsafe extern "C" {
    fn __real_getrusage(who: c_int, usage: *mut libc::rusage) -> c_int;
}

const REFRESH: Duration = Duration::from_millis(1);

thread_local! {
    /// this thread's last reading
    static LAST: Cell<Option<(Instant, libc::rusage)>> = const { Cell::new(None) };
}

/// The wrapped `getrusage` (see the module text).
///
/// # Safety
/// `usage` must point to writable memory for one `rusage`, as for `getrusage(2)`.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn __wrap_getrusage(who: c_int, usage: *mut libc::rusage) -> c_int {
    if who != libc::RUSAGE_SELF || usage.is_null() {
        // SAFETY: the caller's arguments, passed on unchanged
        return unsafe { __real_getrusage(who, usage) };
    }
    let now = Instant::now();
    if let Some((t, ru)) = LAST.get()
        && now.duration_since(t) < REFRESH
    {
        // SAFETY: `usage` is valid for writes (caller's contract)
        unsafe { usage.write(ru) };
        return 0;
    }
    // SAFETY: as above
    let rc = unsafe { __real_getrusage(libc::RUSAGE_THREAD, usage) };
    if rc == 0 {
        // SAFETY: the kernel filled `*usage`
        LAST.set(Some((now, unsafe { usage.read() })));
    }
    rc
}

/// Keeps the wrapper in every link that includes the Ipopt binding (an unreferenced object of
/// an rlib would be left out, and Ipopt's calls to `__wrap_getrusage` would not resolve).
pub fn keep() -> usize {
    __wrap_getrusage as *const () as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    fn user_seconds() -> f64 {
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: `ru` is a valid rusage
        assert_eq!(unsafe { __wrap_getrusage(libc::RUSAGE_SELF, &mut ru) }, 0);
        ru.ru_utime.tv_sec as f64 + 1e-6 * ru.ru_utime.tv_usec as f64
    }

    #[test]
    fn the_cached_clock_follows_the_cpu_time_a_millisecond_later() {
        let t0 = user_seconds();
        // 30 ms of user-mode work, then past the refresh interval
        let start = Instant::now();
        let mut x = 1.0f64;
        while start.elapsed() < Duration::from_millis(30) {
            x = std::hint::black_box(x * 1.000_000_1 + 1e-9);
        }
        std::thread::sleep(2 * REFRESH);
        let t1 = user_seconds();
        assert!(t1 - t0 >= 0.01, "user time {t0} -> {t1} after 30 ms of work");
        // other `who` values go to the kernel
        let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
        // SAFETY: as above
        assert_eq!(unsafe { __wrap_getrusage(libc::RUSAGE_CHILDREN, &mut ru) }, 0);
        assert_eq!(unsafe { __wrap_getrusage(12345, &mut ru) }, -1);
    }

    /// The clock is the calling thread's: another thread's work (the helper's) does not count.
    #[test]
    fn another_threads_work_does_not_count() {
        let t0 = user_seconds();
        std::thread::spawn(|| {
            let start = Instant::now();
            let mut x = 1.0f64;
            while start.elapsed() < Duration::from_millis(60) {
                x = std::hint::black_box(x * 1.000_000_1 + 1e-9);
            }
        })
        .join()
        .unwrap();
        std::thread::sleep(2 * REFRESH);
        let t1 = user_seconds();
        assert!(
            t1 - t0 < 0.03,
            "user time {t0} -> {t1} while another thread worked 60 ms"
        );
    }
}
