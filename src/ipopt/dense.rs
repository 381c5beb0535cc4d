//! Ipopt's dense-vector loops, vectorized.
//!
//! Ipopt 3.11 does most of its per-iteration vector arithmetic in five `DenseVector` methods
//! whose loops Debian's build runs one element at a time: y <- a v1 + b v2 + c y
//! (`AddTwoVectorsImpl`, the quality function's trial steps), the fraction-to-the-boundary
//! step (`FracToBoundImpl`, a division and an unpredictable branch per element), the smallest
//! element, and elementwise products and quotients. On the paper satellites (h = 0.5) they were
//! 17% of the instructions (callgrind) and 11% of the samples (`perf record`) of a solve.
//!
//! `csrc/dense_vector.cpp` defines them again against Ipopt's installed headers (so the class
//! layout is the installed library's), with the same operations per element in the same order,
//! four elements at a time (AVX, or the baseline's two-wide registers on a CPU without it:
//! [`init`] passes on [`crate::cpu::has_avx`] before the first solve), compiled without contracting a multiply and an add into one
//! rounding. The reductions keep Ipopt's running minimum in each lane; where the order of the
//! comparisons could matter (a zero minimum: which of +0 and -0; a NaN candidate) they are done
//! again in Ipopt's order. So every result is Ipopt's, bit for bit; the unit test below checks
//! that against Ipopt's own code for every size, coefficient and homogeneity it tries.
//!
//! Long loops run in two halves, the second on the helper thread ([`crate::par::join`]): from
//! [`SPLIT_MIN`] elements on (128 KiB of doubles), these five loops and the level-1 routines
//! of `super::blas` that copy, scale, add or find the largest |x_i|. At N = 1,000 no vector
//! of the satellite pair is that long; at N = 10,000 most are, and they no longer fit a core's
//! 2 MiB L2: each core then streams its own half from L3, and the loops (a quarter of the
//! samples there) take about half the time. Each element gets the same operations,
//! and the minimum (maximum) of two halves' minima (maxima) is the whole loop's, the zero and
//! NaN cases done again in Ipopt's order as above: the same bits whether a loop is cut or not,
//! and whichever thread runs a half (the unit tests run every size both ways).
//!
//! How they replace Ipopt's (build.rs): in a copy of `libipopt.a` the archive member
//! `IpDenseVector.o` gets the five symbols weakened (each also kept under a
//! `muxocp_ipopt_` name for the test), and the compiled file is linked ahead of it; the
//! linker takes the strong definitions, so the virtual table Ipopt's vectors use points to
//! them. Where a step of that is not possible (no `objcopy`, another archive layout,
//! `MUXOCP_NO_DENSE=1`) Ipopt's own loops are linked, with a build warning.

#[cfg(ipopt_dense)]
unsafe extern "C" {
    fn muxocp_dense_vector_use_avx(on: std::os::raw::c_int);
}

/// From this many elements on, the vector loops run in two halves, one per thread (module
/// text). Chosen on the satellite pair's relaxation with the five C++ loops alone (us per
/// iteration and step, medians of alternating runs): N = 10,000 3.84 -> 3.30 from 2^14
/// elements, 3.40 from 12,288, 3.38 from 24,576; in another run 4.04 -> 3.36 from 2^14, 3.68
/// from 2^13, 3.60 from 2^15, 4.13 from 2^16 (most of Ipopt's vectors there are shorter);
/// N = 1,000 3.24-3.30 from 2^12, 2^13, 12,288 or 2^14 against 3.25-3.26 unsplit.
pub const SPLIT_MIN: usize = 1 << 14;

/// [`SPLIT_MIN`], or no split before [`init`] (for the loops here and in `super::blas` alike).
static SPLIT_FROM: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(usize::MAX);

thread_local! {
    /// this thread's own setting instead of [`SPLIT_FROM`] when positive (tests)
    static SPLIT_HERE: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Whether a loop of `n` elements runs in two halves: from [`SPLIT_MIN`] (this thread's
/// setting instead, in tests), and never below 16 elements, so that each half has some (the
/// reductions keep one result per half).
fn split(n: usize) -> bool {
    let here = SPLIT_HERE.get();
    let from = if here > 0 {
        here
    } else {
        SPLIT_FROM.load(std::sync::atomic::Ordering::Relaxed)
    };
    n >= from.max(16)
}

/// `f(0, k)` and `f(k, n)` with `k` near `n / 2`, a multiple of 8 elements (64 bytes), the
/// second on the helper thread when it is free.
fn halves(n: usize, f: impl Fn(usize, usize) + Sync) {
    let k = (n / 2) & !7;
    crate::par::join(|| f(0, k), || f(k, n));
}

/// [`halves`] when the loop is long enough ([`split`]), else `f(0, n)`.
pub fn in_halves(n: usize, f: impl Fn(usize, usize) + Sync) {
    if split(n) {
        halves(n, f);
    } else {
        f(0, n);
    }
}

/// For csrc/dense_vector.cpp: [`split`], so that both languages cut at the same length.
#[unsafe(no_mangle)]
pub extern "C" fn muxocp_split_wanted(n: std::os::raw::c_int) -> bool {
    split(n.max(0) as usize)
}

/// `f()` with this thread's loops cut in halves from `from` elements on (at least 16).
#[cfg(test)]
pub fn with_split_from<R>(from: usize, f: impl FnOnce() -> R) -> R {
    let was = SPLIT_HERE.replace(from);
    let r = f();
    SPLIT_HERE.set(was);
    r
}

/// A raw pointer that the two halves of a loop share (each touches its own elements).
pub struct Shared<T>(pub *mut T);
// by hand: derived, both would need `T: Copy`
impl<T> Clone for Shared<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Shared<T> {}
// SAFETY: used only by the halves of one loop, which touch disjoint elements
unsafe impl<T> Send for Shared<T> {}
unsafe impl<T> Sync for Shared<T> {}

impl<T> Shared<T> {
    /// The pointer to element `i` (a method, so that a closure captures the whole `Shared`).
    ///
    /// # Safety
    /// `i` must lie inside the allocation, as for `pointer::add`.
    pub unsafe fn at(self, i: usize) -> *mut T {
        // SAFETY: the caller's contract
        unsafe { self.0.add(i) }
    }
}

/// For csrc/dense_vector.cpp: [`halves`] of a loop the caller found long enough.
///
/// # Safety
/// `job` must be safe to call with `ctx` from either thread, the two calls at the same time
/// (they touch disjoint elements).
#[unsafe(no_mangle)]
pub unsafe extern "C" fn muxocp_split_halves(
    n: std::os::raw::c_int,
    job: unsafe extern "C" fn(*mut std::ffi::c_void, std::os::raw::c_int, std::os::raw::c_int),
    ctx: *mut std::ffi::c_void,
) {
    let c = Shared(ctx);
    // SAFETY: the caller's contract; k and n fit the caller's int
    halves(n.max(0) as usize, |lo, hi| unsafe { job(c.at(0), lo as _, hi as _) });
}

/// Tells csrc/dense_vector.cpp whether to run its AVX forms (once; it asks nothing of the CPU
/// itself: a `cpuid` costs about 6 us on these virtual machines), and turns on the halves from
/// [`SPLIT_MIN`] elements on.
pub fn init() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        SPLIT_FROM.store(SPLIT_MIN, std::sync::atomic::Ordering::Relaxed);
        #[cfg(ipopt_dense)]
        // SAFETY: sets an atomic flag
        unsafe {
            muxocp_dense_vector_use_avx(crate::cpu::has_avx() as _)
        };
    });
}

#[cfg(all(test, ipopt_dense))]
mod tests {
    use std::os::raw::{c_char, c_int};

    unsafe extern "C" {
        fn muxocp_dense_vector_selftest(cpu_avx: c_int, msg: *mut c_char, len: c_int) -> c_int;
    }

    #[test]
    fn the_vectorized_methods_give_ipopts_own_results_bit_for_bit() {
        // each loop whole, then in two halves on the two threads from 16 elements on
        for from in [usize::MAX, 16] {
            let mut msg = [0 as c_char; 256];
            let avx = crate::cpu::has_avx() as c_int;
            // SAFETY: msg holds 256 writable bytes; the test builds its own Ipopt vectors
            let bad = super::with_split_from(from, || unsafe {
                muxocp_dense_vector_selftest(avx, msg.as_mut_ptr(), msg.len() as c_int)
            });
            // SAFETY: snprintf wrote a NUL-terminated string when bad > 0
            let text = unsafe { std::ffi::CStr::from_ptr(msg.as_ptr()) }.to_string_lossy();
            assert_eq!(bad, 0, "{bad} results differ (halves from {from}); first: {text}");
        }
    }
}
