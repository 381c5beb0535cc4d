//! The allocator's setup for a solve: freed memory kept for the next allocations.

/// glibc's allocator keeps memory a solve frees for the allocations that follow, instead of
/// handing it back to the kernel and faulting it in again, zeroed: blocks up to 64 MiB come from
/// the heap (not one `mmap` each) and the heap is trimmed only beyond 256 MiB free. Ipopt
/// allocates and frees its temporary vectors at every iteration (10 MB each at N = 100,000):
/// measured on the satellite pair's relaxation at N = 100,000, system time 1.52-1.81 ->
/// 0.99-1.06 s and page faults 758,560 -> 352,033 for 40 MB more peak memory; no change on the
/// paper scenarios (docs/speed.md, "Round 1").
///
/// Not done: marking the heap for transparent huge pages (`MADV_HUGEPAGE` on its first 64 MiB,
/// what glibc's `glibc.malloc.hugetlb=1` does). It cut the page faults (4,563 -> 1,416 at
/// h = 0.1) and the median time, but on this VM some runs then spent tens of milliseconds in
/// the kernel zeroing fresh huge pages: 50 interleaved rounds at h = 0.1, mean 104.7 against
/// 91.5 ms, 90th percentile 174.3 against 103.8 ms (docs/speed.md, "Round 3").
pub fn prepare() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any thread starts
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}
