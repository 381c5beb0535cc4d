//! What the CPU can do, checked at run time (the binary is built for any x86-64).

/// Whether the CPU has AVX (checked once, then a cached load): the AVX forms of `ldl`'s
/// factorization and solves and of the level-1 BLAS routines run only then. The answer is
/// glibc's, from the CPUID results it keeps since the program's start (csrc/cpu.cpp), where
/// it has them: Rust's own detection issues about ten CPUID instructions, which cost 10-12 us
/// each on this VM (0.1-0.15 ms of a 17 ms run).
pub fn has_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::atomic::{AtomicI8, Ordering};
        static AVX: AtomicI8 = AtomicI8::new(-1);
        unsafe extern "C" {
            fn muxocp_cpu_has_avx() -> std::os::raw::c_int;
        }
        match AVX.load(Ordering::Relaxed) {
            -1 => {
                // SAFETY: no arguments; reads glibc's table
                let avx = match unsafe { muxocp_cpu_has_avx() } {
                    c if c >= 0 => c > 0,
                    _ => std::arch::is_x86_feature_detected!("avx"),
                };
                AVX.store(avx as i8, Ordering::Relaxed);
                avx
            }
            v => v > 0,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
