//! The allocator's setup for a solve: freed memory kept for the next allocations, fresh heap
//! pages mapped ahead by the helper thread, and small blocks kept on free lists in front of
//! malloc.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

/// glibc's allocator keeps memory a solve frees for the allocations that follow, instead of
/// handing it back to the kernel and faulting it in again, zeroed: blocks up to 64 MiB come from
/// the heap (not one `mmap` each) and the heap is trimmed only beyond 256 MiB free. Ipopt
/// allocates and frees its temporary vectors at every iteration (10 MB each at N = 100,000):
/// measured on the satellite pair's relaxation at N = 100,000, system time 1.52-1.81 ->
/// 0.99-1.06 s and page faults 758,560 -> 352,033 for 40 MB more peak memory; no change on the
/// paper scenarios (docs/speed.md, "Round 1").
///
/// The heap also grows [`PAD`] beyond each request, for the helper thread to map ahead of the
/// solve ([`prefault_some`]).
///
/// Not done: marking the heap for transparent huge pages (`MADV_HUGEPAGE` on its first 64 MiB,
/// what glibc's `glibc.malloc.hugetlb=1` does). It cut the page faults (4,563 -> 1,416 at
/// h = 0.1) and the median time, but on this VM some runs then spent tens of milliseconds in
/// the kernel zeroing fresh huge pages: 50 interleaved rounds at h = 0.1, mean 104.7 against
/// 91.5 ms, 90th percentile 174.3 against 103.8 ms (docs/speed.md, "Round 3"; measured again
/// in round 12: faster only when runs follow each other at once).
pub fn prepare() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters and sbrk(0) reads the heap's end;
    // called before any thread starts
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TOP_PAD, PAD as i32);
        FRONTIER.store(page_up(libc::sbrk(0) as usize), Ordering::Relaxed);
    }
}

/// How far beyond a request glibc grows the heap (M_TOP_PAD; its default is 128 KiB): the
/// stretch the helper thread can map before the solve gets there.
const PAD: usize = 2 << 20;

/// Pages mapped per call of [`prefault_some`] (16 pages, 30-50 us here): the helper looks for
/// a posted job between two calls.
const CHUNK: usize = 64 << 10;

/// The heap's pages are mapped up to here (by [`prefault_some`]); 0: not at all.
static FRONTIER: AtomicUsize = AtomicUsize::new(0);

fn page_up(a: usize) -> usize {
    (a + 4095) & !4095
}

/// Map the heap's next [`CHUNK`] of fresh pages (glibc's free top, up to the heap's end, which
/// lies [`PAD`] beyond the last request), when there are any, before the program writes them;
/// true if it did. The helper thread of `crate::par` calls it while it waits for a job, so that
/// the main thread's first writes to fresh heap memory find their pages mapped instead of
/// taking a page fault each: 3-5 us per 4 KiB page on this VM (a small run at h = 0.5 writes
/// about 800 fresh heap pages on the main thread), about 2 us each when `MADV_POPULATE_WRITE`
/// maps them in bulk, and that on the other core. The advice maps pages without changing what
/// they hold; a kernel that does not know it (before Linux 5.14) is not asked again.
pub fn prefault_some() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let f = FRONTIER.load(Ordering::Relaxed);
        if f == 0 {
            return false;
        }
        // SAFETY: sbrk(0) only reads the heap's current end (glibc keeps it in a variable)
        let end = unsafe { libc::sbrk(0) } as usize;
        if end < f {
            // the heap was trimmed: map what grows back from its new end
            FRONTIER.store(page_up(end), Ordering::Relaxed);
            return false;
        }
        match map_ahead(f, end) {
            Some(g) if g > f => {
                FRONTIER.store(g, Ordering::Relaxed);
                true
            }
            Some(_) => false,
            None => {
                FRONTIER.store(0, Ordering::Relaxed);
                false
            }
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

/// Map the pages of `[from, end)` up to [`CHUNK`] of them (`from` page-aligned); where the
/// mapping now ends, or None where the kernel does not know `MADV_POPULATE_WRITE`.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn map_ahead(from: usize, end: usize) -> Option<usize> {
    let n = end.saturating_sub(from).min(CHUNK) & !4095;
    if n == 0 {
        return Some(from);
    }
    // SAFETY: advice on the caller's own mapped pages: they are mapped, their contents unchanged
    let r = unsafe { libc::madvise(from as *mut libc::c_void, n, libc::MADV_POPULATE_WRITE) };
    if r != 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINVAL) {
        return None;
    }
    Some(from + n)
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

    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn fresh_pages_are_mapped_ahead_with_what_they_hold_unchanged() {
        // 1 MiB of fresh memory (as the heap's free top is), its first page written
        const LEN: usize = 1 << 20;
        // SAFETY: a private anonymous mapping of our own, unmapped at the end
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                LEN,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        assert_ne!(p, libc::MAP_FAILED, "mmap");
        let (lo, hi) = (p as usize, p as usize + LEN);
        // SAFETY: the mapping's first page
        unsafe { std::ptr::write_bytes(lo as *mut u8, 0x5a, 4096) };
        let resident = || {
            let mut v = vec![0u8; LEN / 4096];
            // SAFETY: [lo, hi) is our mapping; one byte per page out
            let r = unsafe { libc::mincore(lo as *mut libc::c_void, LEN, v.as_mut_ptr()) };
            assert_eq!(r, 0, "mincore");
            v.iter().filter(|&&b| b & 1 == 1).count()
        };
        assert_eq!(resident(), 1, "only the written page is mapped at first");
        let mut at = lo;
        let mut calls = 0;
        while at < hi {
            match map_ahead(at, hi) {
                Some(next) => {
                    assert!(next > at && next - at <= CHUNK, "one call maps 1..=CHUNK bytes");
                    at = next;
                }
                None => {
                    say!("MADV_POPULATE_WRITE not supported here: nothing mapped ahead");
                    return;
                }
            }
            calls += 1;
        }
        assert_eq!(calls, LEN / CHUNK);
        assert_eq!(map_ahead(hi, hi), Some(hi), "nothing left to map");
        assert_eq!(resident(), LEN / 4096, "a page below the end left unmapped");
        // SAFETY: the mapping, all of it readable
        let bytes = unsafe { std::slice::from_raw_parts(lo as *const u8, LEN) };
        assert!(
            bytes[..4096].iter().all(|&b| b == 0x5a),
            "mapping ahead changed a written page"
        );
        assert!(
            bytes[4096..].iter().all(|&b| b == 0),
            "a fresh page mapped ahead is not zero"
        );
        // SAFETY: our mapping, no longer used
        unsafe { libc::munmap(p, LEN) };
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
