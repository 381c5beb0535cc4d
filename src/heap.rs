//! The allocator's setup for a solve: freed memory kept for the next allocations, and small
//! blocks kept on free lists in front of malloc.

use std::alloc::{GlobalAlloc, Layout, System};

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

/// The process's allocator: blocks of at most [`SMALL`] bytes (and alignment at most 16) come
/// from the per-thread free lists of csrc/new_delete.cpp, which also serve Ipopt's C++ `new`,
/// everything else from malloc ([`System`]). The solve's Rust code makes about 22,000 small
/// allocations on the paper satellites at h = 0.5 (trajectories as vectors per plant and
/// step, the NLP's element lists), which glibc's own cache of 7 blocks per size mostly misses.
pub struct Cached;

/// The largest block [`Cached`] takes from the free lists.
pub const SMALL: usize = 1024;

unsafe extern "C" {
    fn muxocp_small_alloc(n: usize) -> *mut u8;
    fn muxocp_small_free(p: *mut u8);
}

fn small(l: Layout) -> bool {
    l.size() <= SMALL && l.align() <= 16
}

// SAFETY: small blocks come from malloc (16-byte aligned, at least the size asked for) through
// the free lists and go back to them; the others are System's; a block's layout, and so its
// side, is the same when it is freed
unsafe impl GlobalAlloc for Cached {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if small(l) {
            unsafe { muxocp_small_alloc(l.size()) }
        } else {
            unsafe { System.alloc(l) }
        }
    }

    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if small(l) {
            unsafe { muxocp_small_free(p) }
        } else {
            unsafe { System.dealloc(p, l) }
        }
    }

    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if small(l) {
            let p = unsafe { muxocp_small_alloc(l.size()) };
            if !p.is_null() {
                unsafe { std::ptr::write_bytes(p, 0, l.size()) };
            }
            p
        } else {
            unsafe { System.alloc_zeroed(l) }
        }
    }

    unsafe fn realloc(&self, p: *mut u8, l: Layout, new_size: usize) -> *mut u8 {
        // SAFETY: the caller guarantees a valid new size for this alignment
        let nl = unsafe { Layout::from_size_align_unchecked(new_size, l.align()) };
        if !small(l) && !small(nl) {
            return unsafe { System.realloc(p, l, new_size) };
        }
        let q = unsafe { self.alloc(nl) };
        if !q.is_null() {
            unsafe {
                std::ptr::copy_nonoverlapping(p, q, l.size().min(new_size));
                self.dealloc(p, l);
            }
        }
        q
    }
}

#[global_allocator]
static ALLOCATOR: Cached = Cached;

#[cfg(test)]
mod tests {
    use super::*;

    unsafe extern "C" {
        fn malloc_usable_size(p: *mut u8) -> usize;
    }

    #[test]
    fn every_block_from_the_free_lists_holds_its_request() {
        // sizes around every chunk boundary, freed and asked again in another order, so that
        // requests are served from blocks freed by others of the same list
        for round in 0..3 {
            let sizes: Vec<usize> = (1..=1100).map(|k| if round == 1 { 1101 - k } else { k }).collect();
            let blocks: Vec<(*mut u8, usize)> = sizes
                .iter()
                .map(|&n| {
                    let p = unsafe { muxocp_small_alloc(n) };
                    assert!(!p.is_null());
                    // SAFETY: a block from malloc
                    assert!(unsafe { malloc_usable_size(p) } >= n, "{n} bytes asked");
                    unsafe { std::ptr::write_bytes(p, 0xa5, n) };
                    (p, n)
                })
                .collect();
            for (p, n) in blocks {
                assert!(unsafe { *p.add(n - 1) } == 0xa5);
                unsafe { muxocp_small_free(p) };
            }
        }
        // and through the global allocator
        let v: Vec<Vec<u8>> = (1..2000).map(|n| vec![7u8; n]).collect();
        assert!(
            v.iter()
                .enumerate()
                .all(|(i, b)| b.len() == i + 1 && b.iter().all(|&x| x == 7))
        );
    }
}
