// The program's global operator new and delete (C++ lets a program replace them): small blocks
// are kept on a free list per size class and thread when they are deleted, and handed out again
// by the next new of their class, in front of malloc; everything else goes to malloc and free.
//
// Ipopt allocates and frees tens of thousands of small objects per solve (smart-pointer targets,
// cached results, dependency lists: 26,000 news on the paper satellites at h = 0.5), and
// glibc's per-thread cache holds only 7 blocks per size, so most frees and the mallocs after
// them take its slower paths (`_int_free`, `_int_malloc`). Here a class holds up to 256.
//
// The Rust code's small allocations take the same lists (src/heap.rs).
//
// The lists are kept by glibc's chunk size (the block plus its 8-byte header, rounded up to 16,
// at least 32): a request takes the list of the chunk malloc would give it and, where that list
// is empty, is malloc'ed as asked, so no block is larger than malloc alone would make it; a
// deleted block's chunk is found again from malloc_usable_size (a block that malloc made larger
// lands in a larger list, whose requests it also fits). Blocks freed on another thread go to
// that thread's lists. The lists are never returned to malloc: at most 256 blocks per list of
// chunks up to 1,040 bytes per thread.

#include <malloc.h>

#include <cstddef>
#include <cstdlib>
#include <new>

namespace {

// chunks of 32, 48, ..., 1040 bytes: lists 2..65
constexpr std::size_t kLists = 65;
constexpr std::size_t kMaxRequest = 1032;
constexpr unsigned kKeep = 256;

struct FreeLists {
  void* head[kLists + 1];
  unsigned count[kLists + 1];
};

thread_local FreeLists lists;

// the list of the chunk glibc makes for a request of n bytes (n <= kMaxRequest)
inline std::size_t list_of(std::size_t n) {
  std::size_t chunk = (n + 8 + 15) & ~std::size_t(15);
  return (chunk < 32 ? 32 : chunk) >> 4;
}

inline void* allocate(std::size_t n) {
  if (n <= kMaxRequest) {
    FreeLists& l = lists;
    std::size_t k = list_of(n);
    if (void* p = l.head[k]) {
      l.head[k] = *static_cast<void**>(p);
      --l.count[k];
      return p;
    }
  }
  return std::malloc(n ? n : 1);
}

inline void release(void* p) {
  if (!p) return;
  // a heap chunk's usable size is its size less the 8-byte header
  std::size_t k = (malloc_usable_size(p) + 8) >> 4;
  if (k >= 2 && k <= kLists) {
    FreeLists& l = lists;
    if (l.count[k] < kKeep) {
      *static_cast<void**>(p) = l.head[k];
      l.head[k] = p;
      ++l.count[k];
      return;
    }
  }
  std::free(p);
}

}  // namespace

// for the Rust side's global allocator (src/heap.rs): blocks of at most 1 KiB
extern "C" void* muxocp_small_alloc(std::size_t n) { return allocate(n); }
extern "C" void muxocp_small_free(void* p) { release(p); }

void* operator new(std::size_t n) {
  void* p = allocate(n);
  if (!p) throw std::bad_alloc();
  return p;
}

void* operator new[](std::size_t n) {
  void* p = allocate(n);
  if (!p) throw std::bad_alloc();
  return p;
}

void* operator new(std::size_t n, const std::nothrow_t&) noexcept { return allocate(n); }
void* operator new[](std::size_t n, const std::nothrow_t&) noexcept { return allocate(n); }

void operator delete(void* p) noexcept { release(p); }
void operator delete[](void* p) noexcept { release(p); }
void operator delete(void* p, std::size_t) noexcept { release(p); }
void operator delete[](void* p, std::size_t) noexcept { release(p); }
void operator delete(void* p, const std::nothrow_t&) noexcept { release(p); }
void operator delete[](void* p, const std::nothrow_t&) noexcept { release(p); }
