// Whether the CPU can run AVX code, as glibc found at the program's start (its cached CPUID
// results, <sys/platform/x86.h>, glibc 2.33 and later): no CPUID instruction of our own. On this
// VM each CPUID traps to the hypervisor (10-12 us); Rust's feature detection issues about ten
// of them on its first question. -1 where the header is not there: the caller asks Rust's
// detection instead (src/cpu.rs).

#if defined(__x86_64__) && defined(__has_include)
#if __has_include(<sys/platform/x86.h>)
#include <sys/platform/x86.h>
#define MUXOCP_GLIBC_CPU 1
#endif
#endif

extern "C" int muxocp_cpu_has_avx() {
#ifdef MUXOCP_GLIBC_CPU
  return CPU_FEATURE_ACTIVE(AVX) ? 1 : 0;
#else
  return -1;
#endif
}
