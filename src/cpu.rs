//! What the CPU can do, checked at run time (the binary is built for any x86-64).

/// Whether the CPU has AVX (checked once, then a cached load): the AVX forms of `ldl`'s
/// factorization and solves and of the level-1 BLAS routines run only then.
pub fn has_avx() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}
