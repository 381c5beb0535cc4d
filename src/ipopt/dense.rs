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

/// Tells csrc/dense_vector.cpp whether to run its AVX forms (once; it asks nothing of the CPU
/// itself: a `cpuid` costs about 6 us on these virtual machines).
pub fn init() {
    #[cfg(ipopt_dense)]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        // SAFETY: sets an atomic flag
        ONCE.call_once(|| unsafe { muxocp_dense_vector_use_avx(crate::cpu::has_avx() as _) });
    }
}

#[cfg(all(test, ipopt_dense))]
mod tests {
    use std::os::raw::{c_char, c_int};

    unsafe extern "C" {
        fn muxocp_dense_vector_selftest(cpu_avx: c_int, msg: *mut c_char, len: c_int) -> c_int;
    }

    #[test]
    fn the_vectorized_methods_give_ipopts_own_results_bit_for_bit() {
        let mut msg = [0 as c_char; 256];
        // SAFETY: msg holds 256 writable bytes; the test builds its own Ipopt vectors
        let avx = crate::cpu::has_avx() as c_int;
        let bad = unsafe { muxocp_dense_vector_selftest(avx, msg.as_mut_ptr(), msg.len() as c_int) };
        // SAFETY: snprintf wrote a NUL-terminated string when bad > 0
        let text = unsafe { std::ffi::CStr::from_ptr(msg.as_ptr()) }.to_string_lossy();
        assert_eq!(bad, 0, "{bad} results differ; first: {text}");
    }
}
