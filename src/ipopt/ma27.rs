//! Ipopt's MA27 entry points served by [`crate::ldl`].
//!
//! Ipopt 3.11's linear-solver loader exports `LSL_setMA27`, which installs the four MA27
//! routines Ipopt calls when `linear_solver = ma27`: `ma27id` (defaults), `ma27ad` (analysis of
//! the pattern), `ma27bd` (factorization, reporting the number of negative eigenvalues in
//! INFO(15)) and `ma27cd` (one solve). They keep MA27's Fortran calling convention (every
//! argument by pointer, 1-based indices). Our factor lives in a per-thread table; its slot number
//! travels in IKEEP(1) (analysis -> factorization) and IW(1) (factorization -> solve), arrays
//! Ipopt keeps for us between the calls, so several solves on several threads never mix.
//! [`release`] empties the calling thread's table once its Ipopt solve returns.

use super::sys;
use crate::ldl::{Failure, Kkt};
use std::cell::{Cell, RefCell};
use std::os::raw::c_int;
use std::panic::{AssertUnwindSafe, catch_unwind};

const MAGIC: c_int = 0x4d55_584c;

thread_local! {
    static SLOTS: RefCell<Vec<Kkt>> = const { RefCell::new(Vec::new()) };
    /// constraints of the NLP being solved on this thread: Ipopt's KKT matrix has one
    /// multiplier row per constraint, after all primal rows
    static CONSTRAINTS: Cell<usize> = const { Cell::new(0) };
    static COUNTS: Cell<Counts> = const { Cell::new(Counts { factorizations: 0, solves: 0, perturbed_pivots: 0 }) };
}

/// What the factorization did during one Ipopt solve.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Counts {
    /// factorizations of the KKT matrix (one per Ipopt iteration, more with inertia corrections)
    pub factorizations: usize,
    /// solves with a factor (Ipopt's iterative refinement makes several per factorization)
    pub solves: usize,
    /// pivot blocks moved to the tolerance, summed over the factorizations (0 on a healthy run:
    /// the reported inertia is then exact)
    pub perturbed_pivots: usize,
}

fn count(f: impl FnOnce(&mut Counts)) {
    COUNTS.with(|c| {
        let mut v = c.get();
        f(&mut v);
        c.set(v);
    });
}

/// Install our routines as Ipopt's MA27 (once per process).
pub fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    // SAFETY: the four functions match the MA27 prototypes of Ipopt's HSLLoader.h.
    ONCE.call_once(|| unsafe { sys::LSL_setMA27(ma27ad, ma27bd, ma27cd, ma27id) });
    std::hint::black_box(super::blas::keep());
    #[cfg(ipopt_lazy)]
    std::hint::black_box(super::lazy::keep());
    #[cfg(ipopt_static)]
    std::hint::black_box(super::clock::keep());
}

/// Tell the factorization how many constraint rows the next solve's KKT matrices have, and
/// start its counts from zero.
pub fn prepare(constraints: usize) {
    CONSTRAINTS.with(|c| c.set(constraints));
    COUNTS.with(|c| c.set(Counts::default()));
}

/// Drop the factors made on this thread (called after each Ipopt solve) and return the counts.
pub fn release() -> Counts {
    SLOTS.with(|s| s.borrow_mut().clear());
    COUNTS.with(|c| c.get())
}

fn slot_of(arr: *const c_int) -> Option<usize> {
    // SAFETY: Ipopt's IKEEP has 3N entries and IW at least 2 (it allocates what INFO(6) asks).
    let (s, m) = unsafe { (*arr, *arr.add(1)) };
    (m == MAGIC && s >= 0).then_some(s as usize)
}

fn info_slice<'a>(info: *mut c_int) -> &'a mut [c_int] {
    // SAFETY: Ipopt passes INFO(20).
    let i = unsafe { std::slice::from_raw_parts_mut(info, 20) };
    i.fill(0);
    i
}

extern "C" fn ma27id(icntl: *mut c_int, cntl: *mut f64) {
    // SAFETY: ICNTL(30), CNTL(5).
    unsafe {
        std::slice::from_raw_parts_mut(icntl, 30).fill(0);
        std::slice::from_raw_parts_mut(cntl, 5).fill(0.0);
        *cntl = 0.1;
    }
}

#[allow(clippy::too_many_arguments)]
extern "C" fn ma27ad(
    n: *mut c_int,
    nz: *mut c_int,
    irn: *const c_int,
    icn: *const c_int,
    _iw: *mut c_int,
    _liw: *mut c_int,
    ikeep: *mut c_int,
    _iw1: *mut c_int,
    nsteps: *mut c_int,
    _iflag: *mut c_int,
    _icntl: *mut c_int,
    _cntl: *mut f64,
    info: *mut c_int,
    ops: *mut f64,
) {
    let info = info_slice(info);
    let r = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: scalars and the NZ-long index arrays come from Ipopt.
        let (n, nz) = unsafe { (*n as usize, *nz as usize) };
        let (irn, icn) = unsafe { (std::slice::from_raw_parts(irn, nz), std::slice::from_raw_parts(icn, nz)) };
        // 1-based to 0-based; an index below 1 wraps to a huge value, which Kkt::new refuses
        // like any other index outside the matrix
        let to0 = |v: &[c_int]| v.iter().map(|&i| i.wrapping_sub(1) as u32).collect::<Vec<u32>>();
        let m = CONSTRAINTS.with(|c| c.get()).min(n);
        let kkt = Kkt::new(n, n - m, to0(irn), to0(icn))?;
        let slot = SLOTS.with(|s| {
            let mut s = s.borrow_mut();
            s.push(kkt);
            s.len() - 1
        });
        // SAFETY: IKEEP(3N), NSTEPS, OPS are Ipopt's.
        unsafe {
            *ikeep = slot as c_int;
            *ikeep.add(1) = MAGIC;
            *nsteps = 1;
            *ops = 0.0;
        }
        Ok::<usize, Failure>(nz)
    }));
    match r {
        Ok(Ok(nz)) => {
            info[4] = nz.max(1) as c_int; // real workspace: only the values
            info[5] = 2; // integer workspace: the slot number and a check word
        }
        Ok(Err(_)) => info[0] = 1,
        Err(_) => info[0] = -1,
    }
}

#[allow(clippy::too_many_arguments)]
extern "C" fn ma27bd(
    _n: *mut c_int,
    nz: *mut c_int,
    _irn: *const c_int,
    _icn: *const c_int,
    a: *mut f64,
    _la: *mut c_int,
    iw: *mut c_int,
    _liw: *mut c_int,
    ikeep: *mut c_int,
    _nsteps: *mut c_int,
    maxfrt: *mut c_int,
    _iw1: *mut c_int,
    _icntl: *mut c_int,
    _cntl: *mut f64,
    info: *mut c_int,
) {
    let info = info_slice(info);
    let r = catch_unwind(AssertUnwindSafe(|| {
        let slot = slot_of(ikeep).ok_or(Failure::OutOfRange)?;
        // SAFETY: A holds the NZ values Ipopt just wrote; IW has the 2 entries asked for.
        let vals = unsafe { std::slice::from_raw_parts(a, *nz as usize) };
        let st = SLOTS.with(|s| match s.borrow_mut().get_mut(slot) {
            Some(k) => k.factor(vals),
            _ => Err(Failure::OutOfRange),
        })?;
        unsafe {
            *iw = slot as c_int;
            *iw.add(1) = MAGIC;
            *maxfrt = 1;
        }
        Ok(st)
    }));
    match r {
        Ok(Ok(st)) => {
            count(|c| {
                c.factorizations += 1;
                c.perturbed_pivots += st.perturbed;
            });
            info[8] = st.l_blocks.min(c_int::MAX as usize) as c_int;
            info[14] = st.negative as c_int;
        }
        // Ipopt treats -5 as a singular matrix and perturbs it; anything else ends the solve
        Ok(Err(Failure::NotFinite)) => info[0] = -5,
        Ok(Err(Failure::OutOfRange)) | Err(_) => info[0] = -1,
    }
}

/// One solve. The last argument is left alone: Ipopt 3.11 passes its CNTL(5) array there, not
/// an INFO(20), so writing to it would overwrite Ipopt's own memory. A solve that cannot be
/// made (which no factorization of ours leaves behind) returns NaN, which Ipopt rejects.
#[allow(clippy::too_many_arguments)]
extern "C" fn ma27cd(
    n: *mut c_int,
    _a: *mut f64,
    _la: *mut c_int,
    iw: *mut c_int,
    _liw: *mut c_int,
    _w: *mut f64,
    _maxfrt: *mut c_int,
    rhs: *mut f64,
    _iw1: *mut c_int,
    _nsteps: *mut c_int,
    _icntl: *mut c_int,
    _info: *mut c_int,
) {
    // SAFETY: RHS has N entries.
    let b = unsafe { std::slice::from_raw_parts_mut(rhs, (*n).max(0) as usize) };
    let r = catch_unwind(AssertUnwindSafe(|| {
        let slot = slot_of(iw)?;
        SLOTS.with(|s| match s.borrow_mut().get_mut(slot) {
            Some(k) if k.dim() == b.len() => {
                k.solve(b);
                count(|c| c.solves += 1);
                Some(())
            }
            _ => None,
        })
    }));
    if !matches!(r, Ok(Some(()))) {
        b.fill(f64::NAN);
    }
}
