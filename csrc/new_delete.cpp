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
// A block of class c (16 c bytes, c = 1..64) is malloc'ed as 16 c bytes; its class is found
// again from malloc_usable_size, which for such a block is at least 16 c (a block that malloc
// made larger lands in a larger class, which it also fits). Blocks freed on another thread go
// to that thread's lists. The lists are never returned to malloc: at most 64 x 256 blocks of up
// to 1 KiB per thread.

#include <malloc.h>

#include <cstddef>
#include <cstdlib>
#include <new>

namespace {

constexpr std::size_t kClasses = 64;
constexpr unsigned kKeep = 256;

struct FreeLists {
  void* head[kClasses + 1];
  unsigned count[kClasses + 1];
};

thread_local FreeLists lists;

inline void* allocate(std::size_t n) {
  std::size_t c = (n + 15) >> 4;
  if (c == 0) c = 1;
  if (c <= kClasses) {
    FreeLists& l = lists;
    if (void* p = l.head[c]) {
      l.head[c] = *static_cast<void**>(p);
      --l.count[c];
      return p;
    }
    return std::malloc(c << 4);
  }
  return std::malloc(n);
}

inline void release(void* p) {
  if (!p) return;
  std::size_t c = malloc_usable_size(p) >> 4;
  if (c >= 1 && c <= kClasses) {
    FreeLists& l = lists;
    if (l.count[c] < kKeep) {
      *static_cast<void**>(p) = l.head[c];
      l.head[c] = p;
      ++l.count[c];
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
