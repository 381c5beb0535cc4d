//! The level-1 BLAS routines Ipopt calls; the four its vector operations spend their time in
//! vectorized.
//!
//! Ipopt 3.11 does its vector arithmetic through the BLAS (`IpBlas.cpp`): `idamax` for every
//! max-norm (convergence tests, the fraction-to-the-boundary rule), `dcopy` for every vector
//! copy, `dscal` and `daxpy` for scaled sums. Debian's reference BLAS runs them one element at a
//! time: 8-11% of a paper-satellite solve (`perf record`). When Ipopt is linked statically
//! (build.rs) the linker binds its calls to these definitions instead; the shared libraries
//! that call the same routines (MUMPS, LAPACK) find them here too, ahead of `libblas.so.3`.
//!
//! Each routine returns exactly what the reference BLAS returns, bit for bit, for every
//! argument (negative and zero increments, NaN, infinities; only which NaN a NaN times a NaN
//! gives may differ): `idamax` finds the largest |x_i|
//! in 256-bit registers and then its first index (the reference's answer, NaN entries skipped
//! as its `>` test skips them); `dscal` and `daxpy` do the same one multiply (and one add) per
//! element as the reference, only several elements at a time; `dcopy` copies. The reductions
//! whose result depends on the order of the additions are here too (with [`super::lazy`] no
//! `libblas.so.3` is linked): `ddot` and `dasum` add in the reference's order, one element
//! after the other, at its speed (Ipopt computes with their values). `dnrm2` sums a plain
//! vector in 16 lanes, which can change its last bits: Ipopt uses these norms only to compare
//! candidate barrier parameters in its quality function (the golden-section points come from
//! the comparisons, not the values), and on all 25 shipped scenarios and templates every CSV is
//! byte-identical to the reference BLAS' (paper satellites 4% faster). A unit test compares
//! every routine with the system's `libblas.so.3`: bit for bit, `dnrm2`'s 16-lane sums to
//! 4 ulp.
//!
//! Long contiguous vectors (from [`super::dense::SPLIT_MIN`] elements) are copied, scaled,
//! added and searched for their largest |x_i| in two halves, one per thread, as Ipopt's own
//! vector loops are (`super::dense`): the same operations per element, the larger of the two
//! halves' maxima, so the same bits (the tests run every size both ways).

use super::dense::{Shared, in_halves};
use crate::cpu::has_avx;
use std::os::raw::c_int;
use std::sync::atomic::{AtomicU64, Ordering};

/// Offset of element `i` of an `n`-vector with increment `inc` (Fortran's rule: a negative
/// increment walks the array from its end).
#[inline(always)]
fn at(i: usize, n: usize, inc: isize) -> isize {
    if inc >= 0 {
        i as isize * inc
    } else {
        (n - 1 - i) as isize * -inc
    }
}

/// `idamax`: 1-based index of the first entry of largest absolute value; 0 when `n < 1` or
/// `incx < 1`.
///
/// # Safety
/// Fortran BLAS contract: `x` holds `1 + (n - 1) * incx` readable values.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn idamax_(n: *const c_int, x: *const f64, incx: *const c_int) -> c_int {
    // SAFETY: scalar arguments by pointer (Fortran convention)
    let (n, incx) = unsafe { (*n, *incx) };
    if n < 1 || incx < 1 {
        return 0;
    }
    let n = n as usize;
    if incx == 1 {
        // SAFETY: n readable values (caller's contract)
        let x = unsafe { std::slice::from_raw_parts(x, n) };
        return (first_max_abs(x) + 1) as c_int;
    }
    let inc = incx as usize;
    // SAFETY: as above, with the stride
    let get = |i: usize| unsafe { x.add(i * inc).read() }.abs();
    let mut best = 0;
    let mut dmax = get(0);
    for i in 1..n {
        let v = get(i);
        if v > dmax {
            best = i;
            dmax = v;
        }
    }
    (best + 1) as c_int
}

/// 0-based index of the first entry of largest |x_i| of a nonempty slice, as the reference
/// loop (`if |x_i| > max`) finds it: a NaN first entry wins, later NaN entries never do.
fn first_max_abs(x: &[f64]) -> usize {
    if x[0].is_nan() {
        return 0;
    }
    #[cfg(target_arch = "x86_64")]
    if x.len() >= 16 && has_avx() {
        // the halves' largest |x_i| (a maximum over numbers: the same whichever half runs
        // first), as f64 bits
        let ms = [AtomicU64::new(0), AtomicU64::new(0)];
        in_halves(x.len(), |lo, hi| {
            // SAFETY: the CPU has AVX
            let m = unsafe { max_abs_avx(&x[lo..hi]) };
            ms[usize::from(lo > 0)].store(m.to_bits(), Ordering::Relaxed);
        });
        let (m0, m1) = (
            f64::from_bits(ms[0].load(Ordering::Relaxed)),
            f64::from_bits(ms[1].load(Ordering::Relaxed)),
        );
        let m = if m1 > m0 { m1 } else { m0 };
        // the first entry equal to the largest: m >= |x[0]| (x[0] is not NaN) is one of the
        // |x_i|, or 0 = |x[0]|
        return x.iter().position(|v| v.abs() == m).unwrap_or(0);
    }
    let mut best = 0;
    let mut dmax = x[0].abs();
    for (i, v) in x.iter().enumerate().skip(1) {
        if v.abs() > dmax {
            best = i;
            dmax = v.abs();
        }
    }
    best
}

/// The norm from one sum of squares in 16 lanes, when no entry needs Blue's scaling: the
/// largest |x_i| is at most 2^486 (no square can overflow the sum) and at least 2^-300 (the
/// squares that underflow are then below 2^-422 of the result), or all are 0. None otherwise
/// (NaN and infinities included), for the reference algorithm.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn nrm2_fast_avx(x: &[f64]) -> Option<f64> {
    use std::arch::x86_64::*;
    let sign = _mm256_set1_pd(-0.0);
    let mut acc = [_mm256_setzero_pd(); 4];
    let mut mx = _mm256_setzero_pd();
    let chunks = x.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (k, a) in acc.iter_mut().enumerate() {
            // SAFETY: 16 values
            let v = _mm256_andnot_pd(sign, unsafe { _mm256_loadu_pd(c.as_ptr().add(4 * k)) });
            mx = _mm256_max_pd(mx, v);
            *a = _mm256_add_pd(*a, _mm256_mul_pd(v, v));
        }
    }
    let a = _mm256_add_pd(_mm256_add_pd(acc[0], acc[1]), _mm256_add_pd(acc[2], acc[3]));
    let (mut l, mut m) = ([0.0; 4], [0.0; 4]);
    // SAFETY: 4 writable values each
    unsafe {
        _mm256_storeu_pd(l.as_mut_ptr(), a);
        _mm256_storeu_pd(m.as_mut_ptr(), mx);
    }
    let mut s = (l[0] + l[1]) + (l[2] + l[3]);
    let mut big = m[0].max(m[1]).max(m[2]).max(m[3]);
    for v in rest {
        s += v * v;
        big = big.max(v.abs());
    }
    // a NaN or an infinity makes s NaN or infinite (max_pd may drop a NaN; the sum keeps it)
    (s.is_finite() && big <= 2f64.powi(486) && (big >= 2f64.powi(-300) || big == 0.0)).then(|| s.sqrt())
}

/// Largest |x_i| over the entries that are not NaN (0 when none is larger).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn max_abs_avx(x: &[f64]) -> f64 {
    use std::arch::x86_64::*;
    let sign = _mm256_set1_pd(-0.0);
    let mut acc = [_mm256_setzero_pd(); 4];
    let chunks = x.chunks_exact(16);
    let rest = chunks.remainder();
    for c in chunks {
        for (k, a) in acc.iter_mut().enumerate() {
            // SAFETY: c has 16 values, 4k + 3 < 16
            let v = _mm256_andnot_pd(sign, unsafe { _mm256_loadu_pd(c.as_ptr().add(4 * k)) });
            // max_pd returns its second operand when either is NaN: NaN entries are skipped
            *a = _mm256_max_pd(v, *a);
        }
    }
    let a = _mm256_max_pd(_mm256_max_pd(acc[0], acc[1]), _mm256_max_pd(acc[2], acc[3]));
    let mut lanes = [0.0; 4];
    // SAFETY: 4 writable values
    unsafe { _mm256_storeu_pd(lanes.as_mut_ptr(), a) };
    let mut m = lanes.iter().fold(0.0f64, |m, &v| if v > m { v } else { m });
    for v in rest {
        if v.abs() > m {
            m = v.abs();
        }
    }
    m
}

/// `dcopy`: y <- x.
///
/// # Safety
/// Fortran BLAS contract: `x` and `y` hold `1 + (n - 1) * |inc|` values, y writable, and do
/// not overlap.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dcopy_(n: *const c_int, x: *const f64, incx: *const c_int, y: *mut f64, incy: *const c_int) {
    // SAFETY: scalar arguments by pointer
    let (n, incx, incy) = unsafe { (*n, *incx, *incy) };
    if n < 1 {
        return;
    }
    let n = n as usize;
    if incx == 1 && incy == 1 {
        let (xs, ys) = (Shared(x as *mut f64), Shared(y));
        // SAFETY: n values each, not overlapping (caller's contract); each half its own
        in_halves(n, |lo, hi| unsafe {
            std::ptr::copy_nonoverlapping(xs.at(lo), ys.at(lo), hi - lo)
        });
        return;
    }
    let (ix, iy) = (incx as isize, incy as isize);
    for i in 0..n {
        // SAFETY: offsets inside the caller's arrays
        unsafe { y.offset(at(i, n, iy)).write(x.offset(at(i, n, ix)).read()) };
    }
}

/// `dscal`: x <- a x (nothing when `n < 1` or `incx < 1`).
///
/// # Safety
/// Fortran BLAS contract: `x` holds `1 + (n - 1) * incx` writable values.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dscal_(n: *const c_int, a: *const f64, x: *mut f64, incx: *const c_int) {
    // SAFETY: scalar arguments by pointer
    let (n, a, incx) = unsafe { (*n, *a, *incx) };
    if n < 1 || incx < 1 {
        return;
    }
    let n = n as usize;
    if incx == 1 {
        let xs = Shared(x);
        in_halves(n, |lo, hi| {
            // SAFETY: n writable values; each half its own
            let x = unsafe { std::slice::from_raw_parts_mut(xs.at(lo), hi - lo) };
            #[cfg(target_arch = "x86_64")]
            if has_avx() {
                // SAFETY: the CPU has AVX
                unsafe { scal_avx(a, x) };
                return;
            }
            scal(a, x);
        });
        return;
    }
    for i in 0..n {
        // SAFETY: inside the caller's array
        unsafe {
            let p = x.add(i * incx as usize);
            p.write(a * p.read());
        }
    }
}

#[inline(always)]
fn scal(a: f64, x: &mut [f64]) {
    for v in x {
        *v *= a;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn scal_avx(a: f64, x: &mut [f64]) {
    scal(a, x)
}

/// `daxpy`: y <- y + a x (nothing when `n < 1` or `a = 0`, as the reference).
///
/// # Safety
/// Fortran BLAS contract: `x` and `y` hold `1 + (n - 1) * |inc|` values, y writable, and do
/// not overlap.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn daxpy_(
    n: *const c_int,
    a: *const f64,
    x: *const f64,
    incx: *const c_int,
    y: *mut f64,
    incy: *const c_int,
) {
    // SAFETY: scalar arguments by pointer
    let (n, a, incx, incy) = unsafe { (*n, *a, *incx, *incy) };
    if n < 1 || a == 0.0 {
        return;
    }
    let n = n as usize;
    if incx == 1 && incy == 1 {
        let (xs, ys) = (Shared(x as *mut f64), Shared(y));
        in_halves(n, |lo, hi| {
            // SAFETY: n values each, not overlapping (caller's contract); each half its own
            let (x, y) = unsafe {
                (
                    std::slice::from_raw_parts(xs.at(lo), hi - lo),
                    std::slice::from_raw_parts_mut(ys.at(lo), hi - lo),
                )
            };
            #[cfg(target_arch = "x86_64")]
            if has_avx() {
                // SAFETY: the CPU has AVX
                unsafe { axpy_avx(a, x, y) };
                return;
            }
            axpy(a, x, y);
        });
        return;
    }
    let (ix, iy) = (incx as isize, incy as isize);
    for i in 0..n {
        // SAFETY: offsets inside the caller's arrays
        unsafe {
            let p = y.offset(at(i, n, iy));
            p.write(p.read() + a * x.offset(at(i, n, ix)).read());
        }
    }
}

#[inline(always)]
fn axpy(a: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn axpy_avx(a: f64, x: &[f64], y: &mut [f64]) {
    axpy(a, x, y)
}

/// `ddot`: x . y, summed in the reference's order (one element after the other), so the
/// result has its bits.
///
/// # Safety
/// Fortran BLAS contract: `x` and `y` hold `1 + (n - 1) * |inc|` values.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ddot_(
    n: *const c_int,
    x: *const f64,
    incx: *const c_int,
    y: *const f64,
    incy: *const c_int,
) -> f64 {
    // SAFETY: scalar arguments by pointer
    let (n, incx, incy) = unsafe { (*n, *incx, *incy) };
    if n < 1 {
        return 0.0;
    }
    let n = n as usize;
    let mut s = 0.0;
    if incx == 1 && incy == 1 {
        // SAFETY: n values each
        let (x, y) = unsafe { (std::slice::from_raw_parts(x, n), std::slice::from_raw_parts(y, n)) };
        for (a, b) in x.iter().zip(y) {
            s += a * b;
        }
        return s;
    }
    let (ix, iy) = (incx as isize, incy as isize);
    for i in 0..n {
        // SAFETY: offsets inside the caller's arrays
        s += unsafe { x.offset(at(i, n, ix)).read() * y.offset(at(i, n, iy)).read() };
    }
    s
}

/// `dasum`: the sum of |x_i| in the reference's order; 0 when `n < 1` or `incx < 1`.
///
/// # Safety
/// Fortran BLAS contract: `x` holds `1 + (n - 1) * incx` values.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dasum_(n: *const c_int, x: *const f64, incx: *const c_int) -> f64 {
    // SAFETY: scalar arguments by pointer
    let (n, incx) = unsafe { (*n, *incx) };
    if n < 1 || incx < 1 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n as usize {
        // SAFETY: inside the caller's array
        s += unsafe { x.add(i * incx as usize).read() }.abs();
    }
    s
}

/// `dnrm2`: the Euclidean norm. A contiguous vector of 16 or more entries none of which needs
/// scaling is summed in 16 lanes (`nrm2_fast_avx`): the result can differ from the
/// reference's in the last bits. Otherwise Blue's algorithm with the reference's three
/// accumulators (sums of squares of the small entries scaled up, of the big ones scaled down,
/// of the rest as they are; Anderson 2017, the reference BLAS since LAPACK 3.10), in its
/// order: its bits.
///
/// # Safety
/// Fortran BLAS contract: `x` holds `1 + (n - 1) * |incx|` values.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn dnrm2_(n: *const c_int, x: *const f64, incx: *const c_int) -> f64 {
    // SAFETY: scalar arguments by pointer
    let (n, incx) = unsafe { (*n, *incx) };
    if n < 1 {
        return 0.0;
    }
    let n = n as usize;
    #[cfg(target_arch = "x86_64")]
    if incx == 1 && n >= 16 && has_avx() {
        // SAFETY: n readable values; the CPU has AVX
        let v = unsafe { nrm2_fast_avx(std::slice::from_raw_parts(x, n)) };
        if let Some(v) = v {
            return v;
        }
    }
    // Blue's constants for IEEE doubles: thresholds 2^-511 and 2^486, scalings 2^537 and
    // 2^-538 (radix 2, exponents -1021..1024, 53 digits)
    let tsml = 2f64.powi(-511);
    let tbig = 2f64.powi(486);
    let ssml = 2f64.powi(537);
    let sbig = 2f64.powi(-538);
    let (mut asml, mut amed, mut abig) = (0.0f64, 0.0f64, 0.0f64);
    let mut notbig = true;
    let inc = incx as isize;
    for i in 0..n {
        // SAFETY: inside the caller's array
        let ax = unsafe { x.offset(at(i, n, inc)).read() }.abs();
        if ax > tbig {
            let y = ax * sbig;
            abig += y * y;
            notbig = false;
        } else if ax < tsml {
            if notbig {
                let y = ax * ssml;
                asml += y * y;
            }
        } else {
            amed += ax * ax;
        }
    }
    let used = |a: f64| a > 0.0 || a > f64::MAX || a.is_nan();
    let (scl, sumsq) = if abig > 0.0 {
        if used(amed) {
            abig += (amed * sbig) * sbig;
        }
        (1.0 / sbig, abig)
    } else if asml > 0.0 {
        if used(amed) {
            let amed = amed.sqrt();
            let asml = asml.sqrt() / ssml;
            let (ymin, ymax) = if asml > amed { (amed, asml) } else { (asml, amed) };
            let r = ymin / ymax;
            (1.0, ymax * ymax * (1.0 + r * r))
        } else {
            (1.0 / ssml, asml)
        }
    } else {
        (1.0, amed)
    };
    scl * sumsq.sqrt()
}

/// Ipopt's own wrappers `IpBlasDcopy` and `IpBlasDaxpy` (in `IpBlas.o`) do not call the BLAS
/// for an increment of x that is not positive: they loop themselves, one element at a time,
/// over y += alpha x_0 (or y = x_0). That is how a vector holding one value for all its
/// elements is expanded or added (`DenseVector::set_values_from_scalar`, `AddTwoVectors` with
/// a homogeneous vector): 1.4% of the instructions of a paper-satellite solve at h = 0.1.
/// When Ipopt is linked statically the linker sends its calls here (`-Wl,--wrap=...`, build.rs);
/// x increment 0 with y contiguous is done here in 256-bit registers with the same one
/// multiply and one add per element (alpha x_0 is the same product every time), everything
/// else goes to Ipopt's own routine.
#[cfg(ipopt_static)]
mod ipopt_wrappers {
    use super::*;

    unsafe extern "C" {
        fn __real__ZN5Ipopt11IpBlasDcopyEiPKdiPdi(n: c_int, x: *const f64, incx: c_int, y: *mut f64, incy: c_int);
        fn __real__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi(
            n: c_int,
            alpha: f64,
            x: *const f64,
            incx: c_int,
            y: *mut f64,
            incy: c_int,
        );
    }

    /// `Ipopt::IpBlasDcopy(size, x, incX, y, incY)`.
    ///
    /// # Safety
    /// Ipopt's contract: x holds one value (increment 0) or `1 + (n - 1) incX`, y `n` writable
    /// values at increment incY.
    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn __wrap__ZN5Ipopt11IpBlasDcopyEiPKdiPdi(
        n: c_int,
        x: *const f64,
        incx: c_int,
        y: *mut f64,
        incy: c_int,
    ) {
        if incx == 0 && incy == 1 && n > 0 {
            // SAFETY: x holds one value
            let (v, ys) = (unsafe { x.read() }, Shared(y));
            // SAFETY: y holds n writable values; each half its own
            in_halves(n as usize, |lo, hi| unsafe {
                std::slice::from_raw_parts_mut(ys.at(lo), hi - lo).fill(v)
            });
            return;
        }
        // SAFETY: the caller's arguments, passed on unchanged
        unsafe { __real__ZN5Ipopt11IpBlasDcopyEiPKdiPdi(n, x, incx, y, incy) }
    }

    /// `Ipopt::IpBlasDaxpy(size, alpha, x, incX, y, incY)`.
    ///
    /// # Safety
    /// As [`__wrap__ZN5Ipopt11IpBlasDcopyEiPKdiPdi`], y readable too.
    #[unsafe(no_mangle)]
    pub unsafe extern "C" fn __wrap__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi(
        n: c_int,
        alpha: f64,
        x: *const f64,
        incx: c_int,
        y: *mut f64,
        incy: c_int,
    ) {
        if incx == 0 && incy == 1 && n > 0 {
            // SAFETY: x holds one value
            let (p, ys) = (unsafe { x.read() } * alpha, Shared(y));
            in_halves(n as usize, |lo, hi| {
                // SAFETY: y holds n values; each half its own
                let y = unsafe { std::slice::from_raw_parts_mut(ys.at(lo), hi - lo) };
                #[cfg(target_arch = "x86_64")]
                if has_avx() {
                    // SAFETY: the CPU has AVX
                    unsafe { add_all_avx(p, y) };
                    return;
                }
                y.iter_mut().for_each(|v| *v += p);
            });
            return;
        }
        // SAFETY: the caller's arguments, passed on unchanged
        unsafe { __real__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi(n, alpha, x, incx, y, incy) }
    }

    /// y_i <- p + y_i, four at a time.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn add_all_avx(p: f64, y: &mut [f64]) {
        use std::arch::x86_64::*;
        let pv = _mm256_set1_pd(p);
        let mut c = y.chunks_exact_mut(4);
        for q in &mut c {
            // SAFETY: four values at q
            unsafe { _mm256_storeu_pd(q.as_mut_ptr(), _mm256_add_pd(pv, _mm256_loadu_pd(q.as_ptr()))) };
        }
        for v in c.into_remainder() {
            *v += p;
        }
    }

    #[cfg(test)]
    #[test]
    fn the_wrappers_give_ipopts_own_results_bit_for_bit() {
        let x: Vec<f64> = (0..80)
            .map(|k| ((k * 37 % 11) as f64 - 5.0) * 0.3712 + 1e-9 * k as f64)
            .collect();
        let y0: Vec<f64> = (0..130).map(|k| (k as f64 * 0.77).sin() * 1e3).collect();
        let same = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(p, q)| p.to_bits() == q.to_bits());
        // each loop whole, then in two halves from 16 elements on
        for from in [usize::MAX, 16] {
            super::super::dense::with_split_from(from, || {
                for n in [0, 1, 3, 4, 5, 17, 33] {
                    for incx in [0, 1, 2, -1] {
                        for incy in [1, 2, 3] {
                            for alpha in [0.0, 1.0, -0.3, 7.5e-9, f64::INFINITY] {
                                let (mut p, mut q) = (y0.clone(), y0.clone());
                                // SAFETY: x holds 80 values (1 + 32 * 2 = 65 at most; x_0 alone for
                                // incx <= 0), y 130 (1 + 32 * 3 = 97 at most)
                                let xp = x.as_ptr();
                                unsafe {
                                    __wrap__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi(n, alpha, xp, incx, p.as_mut_ptr(), incy);
                                    __real__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi(n, alpha, xp, incx, q.as_mut_ptr(), incy);
                                }
                                assert!(same(&p, &q), "daxpy n {n} incx {incx} incy {incy} alpha {alpha}");
                            }
                            let (mut p, mut q) = (y0.clone(), y0.clone());
                            // SAFETY: as above
                            unsafe {
                                __wrap__ZN5Ipopt11IpBlasDcopyEiPKdiPdi(n, x.as_ptr(), incx, p.as_mut_ptr(), incy);
                                __real__ZN5Ipopt11IpBlasDcopyEiPKdiPdi(n, x.as_ptr(), incx, q.as_mut_ptr(), incy);
                            }
                            assert!(same(&p, &q), "dcopy n {n} incx {incx} incy {incy} split from {from}");
                        }
                    }
                }
            });
        }
    }

    /// Both wrappers, for [`super::keep`].
    pub fn keep() -> usize {
        __wrap__ZN5Ipopt11IpBlasDcopyEiPKdiPdi as *const () as usize
            ^ __wrap__ZN5Ipopt11IpBlasDaxpyEidPKdiPdi as *const () as usize
    }
}

/// Keeps these definitions in every link that includes the Ipopt binding (an unreferenced
/// object of an rlib would be left out, and Ipopt would bind the system BLAS).
pub fn keep() -> usize {
    idamax_ as *const () as usize
        ^ ddot_ as *const () as usize
        ^ dnrm2_ as *const () as usize
        ^ dasum_ as *const () as usize
        ^ dcopy_ as *const () as usize
        ^ dscal_ as *const () as usize
        ^ daxpy_ as *const () as usize
        ^ {
            #[cfg(ipopt_static)]
            let w = ipopt_wrappers::keep();
            #[cfg(not(ipopt_static))]
            let w = 0;
            w
        }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::CString;

    type Idamax = unsafe extern "C" fn(*const c_int, *const f64, *const c_int) -> c_int;
    type Dcopy = unsafe extern "C" fn(*const c_int, *const f64, *const c_int, *mut f64, *const c_int);
    type Dscal = unsafe extern "C" fn(*const c_int, *const f64, *mut f64, *const c_int);
    type Daxpy = unsafe extern "C" fn(*const c_int, *const f64, *const f64, *const c_int, *mut f64, *const c_int);
    type Ddot = unsafe extern "C" fn(*const c_int, *const f64, *const c_int, *const f64, *const c_int) -> f64;
    type Dnrm = unsafe extern "C" fn(*const c_int, *const f64, *const c_int) -> f64;

    struct System {
        idamax: Idamax,
        dcopy: Dcopy,
        dscal: Dscal,
        daxpy: Daxpy,
        ddot: Ddot,
        dnrm2: Dnrm,
        dasum: Dnrm,
    }

    /// The system BLAS' own routines (the reference BLAS where Debian installed it), opened
    /// beside ours.
    fn system_blas() -> System {
        let h = ["/usr/lib/x86_64-linux-gnu/blas/libblas.so.3", "libblas.so.3"]
            .iter()
            .map(|p| {
                let c = CString::new(*p).unwrap();
                // SAFETY: a valid C string; RTLD_LOCAL keeps its symbols out of the process'
                unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) }
            })
            .find(|h| !h.is_null())
            .expect("no libblas.so.3 to compare with");
        let sym = |name: &str| {
            let c = CString::new(name).unwrap();
            // SAFETY: a valid handle and C string
            let p = unsafe { libc::dlsym(h, c.as_ptr()) };
            assert!(!p.is_null(), "{name} missing from libblas.so.3");
            p
        };
        // SAFETY: the BLAS prototypes of these routines
        unsafe {
            System {
                idamax: std::mem::transmute::<*mut libc::c_void, Idamax>(sym("idamax_")),
                dcopy: std::mem::transmute::<*mut libc::c_void, Dcopy>(sym("dcopy_")),
                dscal: std::mem::transmute::<*mut libc::c_void, Dscal>(sym("dscal_")),
                daxpy: std::mem::transmute::<*mut libc::c_void, Daxpy>(sym("daxpy_")),
                ddot: std::mem::transmute::<*mut libc::c_void, Ddot>(sym("ddot_")),
                dnrm2: std::mem::transmute::<*mut libc::c_void, Dnrm>(sym("dnrm2_")),
                dasum: std::mem::transmute::<*mut libc::c_void, Dnrm>(sym("dasum_")),
            }
        }
    }

    /// Vectors with ties, zeros, signed zeros, infinities and NaN in various places.
    fn vectors(len: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut s = seed;
        let mut rnd = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        let base: Vec<f64> = (0..len).map(|_| 4.0 * rnd() - 2.0).collect();
        let mut out = vec![base.clone(), vec![0.0; len], vec![-0.0; len]];
        // around Blue's thresholds (2^-511 ~ 1.5e-154, 2^486 ~ 2.5e146) and subnormal
        for special in [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            2.0,
            -2.0,
            1e-310,
            1e-160,
            3e-154,
            1e145,
            1e150,
            1e300,
        ] {
            for pos in [0, len / 2, len.saturating_sub(1)] {
                let mut v = base.clone();
                if len > 0 {
                    v[pos] = special;
                    // a tie with a later entry
                    if pos + 3 < len {
                        v[pos + 3] = -special;
                    }
                }
                out.push(v);
            }
        }
        out
    }

    /// Bit for bit, except that any NaN equals any NaN (which of two NaN operands a product
    /// passes on depends on the compiler's operand order, not on the arithmetic).
    fn same(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
    }

    #[test]
    fn every_routine_returns_the_system_blas_bits() {
        let sys = system_blas();
        let (r_idamax, r_dcopy, r_dscal, r_daxpy) = (sys.idamax, sys.dcopy, sys.dscal, sys.daxpy);
        let bits = |a: f64, b: f64| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan());
        let mut cases = 0;
        // each loop whole, then in two halves from 16 elements on
        for from in [usize::MAX, 16] {
            crate::ipopt::dense::with_split_from(from, || {
                for len in [0usize, 1, 2, 3, 5, 15, 16, 17, 33, 64, 1000] {
                    for (k, x) in vectors(len.max(1) * 3, 7 + len as u64).iter().enumerate() {
                        let y0: Vec<f64> = vectors(len.max(1) * 3, 99 + len as u64)[k % 3].clone();
                        for inc in [1, 2, 3, -1, -2, 0] {
                            let n = len as c_int;
                            // enough entries for n values at |inc|
                            let need = if n > 0 {
                                1 + (len - 1) * (inc as isize).unsigned_abs()
                            } else {
                                0
                            };
                            if need > x.len() {
                                continue;
                            }
                            cases += 1;
                            // SAFETY: x holds `need` values
                            let (a, b) = unsafe { (idamax_(&n, x.as_ptr(), &inc), r_idamax(&n, x.as_ptr(), &inc)) };
                            assert_eq!(a, b, "idamax n {n} inc {inc} case {k}");
                            // SAFETY: as above
                            let (a, b) = unsafe { (dnrm2_(&n, x.as_ptr(), &inc), (sys.dnrm2)(&n, x.as_ptr(), &inc)) };
                            // the 16-lane sum applies to plain contiguous vectors without extreme entries
                            let big = x[..len].iter().fold(0.0f64, |m, v| m.max(v.abs()));
                            let plain = inc == 1
                                && len >= 16
                                && x[..len].iter().all(|v| v.is_finite())
                                && big <= 2f64.powi(486)
                                && (big >= 2f64.powi(-300) || big == 0.0);
                            if plain && has_avx() {
                                assert!(
                                    (a - b).abs() <= 4.0 * f64::EPSILON * b,
                                    "dnrm2 n {n} case {k}: {a:e} vs {b:e}"
                                );
                            } else {
                                assert!(bits(a, b), "dnrm2 n {n} inc {inc} case {k}: {a:e} vs {b:e}");
                            }
                            // SAFETY: as above
                            let (a, b) = unsafe { (dasum_(&n, x.as_ptr(), &inc), (sys.dasum)(&n, x.as_ptr(), &inc)) };
                            assert!(bits(a, b), "dasum n {n} inc {inc} case {k}: {a:e} vs {b:e}");
                            for alpha in [0.0, 1.0, -0.5, 3.0e-7, f64::NAN] {
                                let (mut p, mut q) = (x.clone(), x.clone());
                                // SAFETY: as above, writable
                                unsafe {
                                    dscal_(&n, &alpha, p.as_mut_ptr(), &inc);
                                    r_dscal(&n, &alpha, q.as_mut_ptr(), &inc);
                                }
                                assert!(same(&p, &q), "dscal n {n} inc {inc} a {alpha} case {k}");
                                for incy in [1, -1, 2] {
                                    let needy = if n > 0 {
                                        1 + (len - 1) * (incy as isize).unsigned_abs()
                                    } else {
                                        0
                                    };
                                    if needy > y0.len() {
                                        continue;
                                    }
                                    let (mut p, mut q) = (y0.clone(), y0.clone());
                                    // SAFETY: x holds `need`, y `needy` values; separate arrays
                                    unsafe {
                                        daxpy_(&n, &alpha, x.as_ptr(), &inc, p.as_mut_ptr(), &incy);
                                        r_daxpy(&n, &alpha, x.as_ptr(), &inc, q.as_mut_ptr(), &incy);
                                    }
                                    assert!(same(&p, &q), "daxpy n {n} incx {inc} incy {incy} a {alpha} case {k}");
                                    let (mut p, mut q) = (y0.clone(), y0.clone());
                                    // SAFETY: as above
                                    unsafe {
                                        dcopy_(&n, x.as_ptr(), &inc, p.as_mut_ptr(), &incy);
                                        r_dcopy(&n, x.as_ptr(), &inc, q.as_mut_ptr(), &incy);
                                    }
                                    assert!(same(&p, &q), "dcopy n {n} incx {inc} incy {incy} case {k}");
                                    // SAFETY: x holds `need`, y0 `needy` values
                                    let (a, b) = unsafe {
                                        (
                                            ddot_(&n, x.as_ptr(), &inc, y0.as_ptr(), &incy),
                                            (sys.ddot)(&n, x.as_ptr(), &inc, y0.as_ptr(), &incy),
                                        )
                                    };
                                    assert!(bits(a, b), "ddot n {n} incx {inc} incy {incy} case {k}: {a:e} vs {b:e}");
                                }
                            }
                        }
                    }
                }
            });
        }
        assert!(cases > 1000, "{cases} cases");
    }

    #[test]
    fn ipopt_binds_these_routines() {
        // the process' own `idamax_` (what Ipopt and MUMPS call) is this module's
        let c = CString::new("idamax_").unwrap();
        // SAFETY: RTLD_DEFAULT lookup of a C string
        let p = unsafe { libc::dlsym(libc::RTLD_DEFAULT, c.as_ptr()) };
        assert_eq!(p as usize, idamax_ as *const () as usize);
    }
}
