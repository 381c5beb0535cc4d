//! The allocator's setup for a solve: freed memory kept for the next allocations, the heap's
//! first 64 MiB in transparent huge pages.

/// glibc's allocator keeps memory a solve frees for the allocations that follow, instead of
/// handing it back to the kernel and faulting it in again, zeroed: blocks up to 64 MiB come from
/// the heap (not one `mmap` each) and the heap is trimmed only beyond 256 MiB free. Ipopt
/// allocates and frees its temporary vectors at every iteration (10 MB each at N = 100,000):
/// measured on the satellite pair's relaxation at N = 100,000, system time 1.52-1.81 ->
/// 0.99-1.06 s and page faults 758,560 -> 352,033 for 40 MB more peak memory; no change on the
/// paper scenarios (README, "Speed at scale").
///
/// The heap's first 64 MiB are also laid out at once and marked for transparent huge pages
/// (`madvise(MADV_HUGEPAGE)`, what glibc's `glibc.malloc.hugetlb=1` tunable does; a no-op where
/// the kernel's THP mode is `never`): a solve then takes one fault per 2 MiB it touches instead
/// of one per 4 KiB page. Paper satellites at h = 0.1: 4,563 -> 1,416 page faults, h = 0.5
/// 1,175 -> 672 (the rest is the process start and the helper thread's memory); 30 / 50
/// interleaved rounds, medians 128.1 -> 121.3 ms and 29.75 -> 29.25 ms. Memory reserved beyond
/// that is not touched until used; the heap grows past 64 MiB in ordinary pages.
pub fn prepare() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt, sbrk(0), malloc/free and madvise(MADV_HUGEPAGE) on the heap's own range
    // change allocator parameters and page-size hints only; called before any thread starts
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        const HUGE: usize = 2 << 20;
        const PAD: i32 = 64 << 20;
        let before = libc::sbrk(0) as usize;
        // one allocation larger than what the heap has left makes glibc extend it by PAD more
        libc::mallopt(libc::M_TOP_PAD, PAD);
        let p = libc::malloc(4 << 20);
        libc::free(std::hint::black_box(p));
        // glibc's default again: later growth in small steps
        libc::mallopt(libc::M_TOP_PAD, 128 << 10);
        let after = libc::sbrk(0) as usize;
        let (a, b) = ((before + HUGE - 1) & !(HUGE - 1), after & !(HUGE - 1));
        if before != usize::MAX && after != usize::MAX && b > a {
            libc::madvise(a as *mut libc::c_void, b - a, libc::MADV_HUGEPAGE);
        }
    }
}
