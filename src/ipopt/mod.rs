//! Safe wrapper over Ipopt's C interface: an [`Nlp`] trait for the problem, a [`solve`]
//! function that owns the `IpoptProblem`, and [`ReturnCode`], one-to-one with Ipopt's
//! `ApplicationReturnStatus`. No panic ever unwinds across the FFI boundary: a panic or a
//! non-finite value inside a callback is reported to Ipopt as a failed evaluation.

pub mod blas;
#[cfg(ipopt_static)]
pub mod clock;
pub mod dense;
#[cfg(ipopt_lazy)]
pub mod lazy;
pub mod ma27;
pub mod sys;

use std::borrow::Cow;
use std::ffi::CString;
use std::os::raw::c_void;
use std::panic::{AssertUnwindSafe, catch_unwind};

/// A sparsity pattern, rows and columns per entry: borrowed from an NLP that keeps it (no
/// copy when Ipopt asks for it) or built on request.
pub type Pattern<'a> = (Cow<'a, [usize]>, Cow<'a, [usize]>);

/// A nonlinear program in Ipopt's form: min f(x) s.t. g_L <= g(x) <= g_U, x_L <= x <= x_U.
/// Sparse structures use 0-based (row, col) triplets; the Hessian lists its lower triangle.
pub trait Nlp {
    /// Number of variables.
    fn n(&self) -> usize;
    /// Number of constraints.
    fn m(&self) -> usize;
    /// Variable bounds (x_L, x_U); +-1e20 or beyond means none.
    fn var_bounds(&self) -> (Vec<f64>, Vec<f64>);
    /// Constraint bounds (g_L, g_U).
    fn con_bounds(&self) -> (Vec<f64>, Vec<f64>);
    /// Jacobian sparsity (rows, cols).
    fn jac_structure(&self) -> Pattern<'_>;
    /// Lower-triangle Hessian sparsity (rows, cols) with row >= col.
    fn hess_structure(&self) -> Pattern<'_>;
    /// Number of Jacobian entries (override to avoid building the structure for its length).
    fn jac_nnz(&self) -> usize {
        self.jac_structure().0.len()
    }
    /// Number of Hessian entries.
    fn hess_nnz(&self) -> usize {
        self.hess_structure().0.len()
    }
    /// Objective value.
    fn f(&mut self, x: &[f64]) -> f64;
    /// Objective gradient.
    fn grad_f(&mut self, x: &[f64], g: &mut [f64]);
    /// Constraint values.
    fn g(&mut self, x: &[f64], g: &mut [f64]);
    /// Jacobian values in the order of `jac_structure`.
    fn jac_values(&mut self, x: &[f64], v: &mut [f64]);
    /// Jacobian values into Ipopt's own array; returns whether all of them are finite. `kept`:
    /// `v` is the array the previous successful call of this solve filled, unchanged since
    /// (Ipopt keeps one such array per solve and only reads it), so values that do not depend
    /// on x may be left as they are.
    fn jac_values_kept(&mut self, x: &[f64], v: &mut [f64], kept: bool) -> bool {
        let _ = kept;
        self.jac_values(x, v);
        all_finite(v)
    }
    /// Hessian of sigma*f + sum lambda_k g_k, in the order of `hess_structure`.
    fn hess_values(&mut self, x: &[f64], sigma: f64, lambda: &[f64], v: &mut [f64]);
    /// [`Nlp::hess_values`], and whether all of them are finite.
    fn hess_values_checked(&mut self, x: &[f64], sigma: f64, lambda: &[f64], v: &mut [f64]) -> bool {
        self.hess_values(x, sigma, lambda, v);
        all_finite(v)
    }
    /// Ipopt's callbacks call this before each evaluation; `new_x` false: the point is that of
    /// Ipopt's previous evaluation, so work that depends on the point alone may be kept from
    /// it. A direct evaluation (not from Ipopt) comes without it and reuses nothing.
    fn ipopt_point(&mut self, new_x: bool) {
        let _ = new_x;
    }
    /// Called once per Ipopt iteration; return false to stop.
    fn intermediate(&mut self, _info: &IterInfo) -> bool {
        true
    }
}

/// What Ipopt reports once per iteration.
#[derive(Debug, Clone, Copy, Default)]
pub struct IterInfo {
    /// 0 regular, 1 restoration phase.
    pub alg_mod: i32,
    /// Iteration number.
    pub iter: i32,
    /// Objective (scaled problem as Ipopt sees it).
    pub obj: f64,
    /// Primal infeasibility.
    pub inf_pr: f64,
    /// Dual infeasibility.
    pub inf_du: f64,
    /// Barrier parameter.
    pub mu: f64,
    /// log10-free regularization size (0 when no inertia correction).
    pub regularization: f64,
}

/// Ipopt's `ApplicationReturnStatus`, one-to-one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[allow(missing_docs)]
pub enum ReturnCode {
    SolveSucceeded,
    SolvedToAcceptableLevel,
    InfeasibleProblemDetected,
    SearchDirectionBecomesTooSmall,
    DivergingIterates,
    UserRequestedStop,
    FeasiblePointFound,
    MaximumIterationsExceeded,
    RestorationFailed,
    ErrorInStepComputation,
    MaximumCpuTimeExceeded,
    NotEnoughDegreesOfFreedom,
    InvalidProblemDefinition,
    InvalidOption,
    InvalidNumberDetected,
    UnrecoverableException,
    NonIpoptExceptionThrown,
    InsufficientMemory,
    InternalError,
    /// A code this binding does not know.
    Unknown(i32),
}

impl ReturnCode {
    /// Map Ipopt's integer code.
    pub fn from_code(c: i32) -> Self {
        use ReturnCode::*;
        match c {
            0 => SolveSucceeded,
            1 => SolvedToAcceptableLevel,
            2 => InfeasibleProblemDetected,
            3 => SearchDirectionBecomesTooSmall,
            4 => DivergingIterates,
            5 => UserRequestedStop,
            6 => FeasiblePointFound,
            -1 => MaximumIterationsExceeded,
            -2 => RestorationFailed,
            -3 => ErrorInStepComputation,
            -4 => MaximumCpuTimeExceeded,
            -10 => NotEnoughDegreesOfFreedom,
            -11 => InvalidProblemDefinition,
            -12 => InvalidOption,
            -13 => InvalidNumberDetected,
            -100 => UnrecoverableException,
            -101 => NonIpoptExceptionThrown,
            -102 => InsufficientMemory,
            -199 => InternalError,
            other => Unknown(other),
        }
    }
    /// Ipopt's own name for the code.
    pub fn name(&self) -> String {
        format!("{self:?}")
    }
}

/// An option value passed to Ipopt.
#[derive(Debug, Clone, PartialEq)]
pub enum OptValue {
    /// String option.
    Str(String),
    /// Integer option.
    Int(i64),
    /// Floating-point option.
    Num(f64),
}

/// Result of one Ipopt run.
#[derive(Debug, Clone)]
pub struct Solution {
    /// Ipopt's return code.
    pub code: ReturnCode,
    /// Final iterate.
    pub x: Vec<f64>,
    /// Final objective.
    pub obj: f64,
    /// Constraint multipliers.
    pub mult_g: Vec<f64>,
    /// Lower-bound multipliers (>= 0).
    pub mult_x_l: Vec<f64>,
    /// Upper-bound multipliers (>= 0).
    pub mult_x_u: Vec<f64>,
    /// Iterations (from the intermediate callback).
    pub iterations: usize,
    /// Iterations in which Ipopt regularized the KKT matrix (inertia corrections).
    pub regularized_iterations: usize,
    /// Seconds spent in our callbacks.
    pub callback_seconds: f64,
    /// Number of failed evaluations reported to Ipopt (NaN/inf or panic).
    pub failed_evaluations: usize,
    /// Counts of our factorization, when `linear_solver` was [`LDL`] (MUMPS keeps its own).
    pub ldl: Option<ma27::Counts>,
}

/// Error before Ipopt ran.
#[derive(Debug)]
pub enum SetupError {
    /// Ipopt rejected an option (unknown name or wrong type).
    BadOption(String),
    /// Ipopt could not create the problem.
    Create,
    /// The log file could not be opened.
    LogFile(String),
    /// A size exceeds Ipopt's 32-bit indices.
    TooLarge(String),
    /// A shared library the solve needs (MUMPS) cannot be opened.
    Library(String),
}

impl std::fmt::Display for SetupError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SetupError::BadOption(s) => write!(f, "Ipopt rejected option {s}"),
            SetupError::Create => write!(f, "Ipopt could not create the problem"),
            SetupError::LogFile(s) => write!(f, "Ipopt could not open log file {s}"),
            SetupError::TooLarge(s) => write!(f, "the NLP is too large for Ipopt's 32-bit indices: {s}"),
            SetupError::Library(s) => write!(f, "{s}"),
        }
    }
}
impl std::error::Error for SetupError {}

struct Ctx<'a> {
    nlp: &'a mut dyn Nlp,
    iterations: usize,
    regularized: usize,
    cb_time: f64,
    failed: usize,
    /// Ipopt's Jacobian array (address, length) as the last successful Jacobian call left it
    jac_kept: Option<(usize, usize)>,
}

fn guard<F: FnOnce(&mut Ctx) -> bool>(ud: sys::UserDataPtr, f: F) -> sys::Bool {
    // SAFETY: user_data is the &mut Ctx passed to IpoptSolve, alive for the whole solve.
    let ctx = unsafe { &mut *(ud as *mut Ctx) };
    let t0 = std::time::Instant::now();
    let ok = catch_unwind(AssertUnwindSafe(|| f(&mut *ctx))).unwrap_or(false);
    ctx.cb_time += t0.elapsed().as_secs_f64();
    if !ok {
        ctx.failed += 1;
    }
    ok as sys::Bool
}

/// Pass Ipopt's `new_x` on to the NLP.
fn pass_new_x(c: &mut Ctx, new_x: sys::Bool) {
    c.nlp.ipopt_point(new_x != 0);
}

pub(crate) fn all_finite(v: &[f64]) -> bool {
    // 0 x is 0 for a finite x and NaN otherwise; the sum has no early exit, so it vectorizes
    // (`all(is_finite)` did not: a tenth of the Jacobian callback's instructions)
    v.iter().fold(0.0, |acc, x| acc + x * 0.0) == 0.0
}

extern "C" fn cb_f(n: sys::Index, x: *mut f64, new: sys::Bool, obj: *mut f64, ud: sys::UserDataPtr) -> sys::Bool {
    guard(ud, |c| {
        pass_new_x(c, new);
        // SAFETY: Ipopt passes arrays of the sizes it was given.
        let x = unsafe { std::slice::from_raw_parts(x, n as usize) };
        let v = c.nlp.f(x);
        unsafe { *obj = v };
        v.is_finite()
    })
}

extern "C" fn cb_grad_f(n: sys::Index, x: *mut f64, new: sys::Bool, g: *mut f64, ud: sys::UserDataPtr) -> sys::Bool {
    guard(ud, |c| {
        pass_new_x(c, new);
        let x = unsafe { std::slice::from_raw_parts(x, n as usize) };
        let g = unsafe { std::slice::from_raw_parts_mut(g, n as usize) };
        c.nlp.grad_f(x, g);
        all_finite(g)
    })
}

extern "C" fn cb_g(
    n: sys::Index,
    x: *mut f64,
    new: sys::Bool,
    m: sys::Index,
    g: *mut f64,
    ud: sys::UserDataPtr,
) -> sys::Bool {
    guard(ud, |c| {
        pass_new_x(c, new);
        let x = unsafe { std::slice::from_raw_parts(x, n as usize) };
        let g = unsafe { std::slice::from_raw_parts_mut(g, m as usize) };
        c.nlp.g(x, g);
        all_finite(g)
    })
}

/// Copy a sparsity pattern (row and column per entry) into Ipopt's index arrays.
fn write_structure(r: &[usize], cc: &[usize], irow: *mut sys::Index, jcol: *mut sys::Index, nele: sys::Index) {
    // SAFETY: Ipopt passes arrays of nele entries when it asks for the structure.
    let ir = unsafe { std::slice::from_raw_parts_mut(irow, nele as usize) };
    let jc = unsafe { std::slice::from_raw_parts_mut(jcol, nele as usize) };
    for k in 0..nele as usize {
        ir[k] = r[k] as sys::Index;
        jc[k] = cc[k] as sys::Index;
    }
}

extern "C" fn cb_jac(
    n: sys::Index,
    x: *mut f64,
    new: sys::Bool,
    _m: sys::Index,
    nele: sys::Index,
    irow: *mut sys::Index,
    jcol: *mut sys::Index,
    values: *mut f64,
    ud: sys::UserDataPtr,
) -> sys::Bool {
    guard(ud, |c| {
        if values.is_null() {
            let (r, cc) = c.nlp.jac_structure();
            write_structure(&r, &cc, irow, jcol, nele);
            true
        } else {
            pass_new_x(c, new);
            let x = unsafe { std::slice::from_raw_parts(x, n as usize) };
            let v = unsafe { std::slice::from_raw_parts_mut(values, nele as usize) };
            // taken first: a call that fails or panics leaves the array half written
            let here = (values as usize, nele as usize);
            let kept = c.jac_kept.take() == Some(here);
            let ok = c.nlp.jac_values_kept(x, v, kept);
            if ok {
                c.jac_kept = Some(here);
            }
            ok
        }
    })
}

extern "C" fn cb_h(
    n: sys::Index,
    x: *mut f64,
    new: sys::Bool,
    sigma: f64,
    m: sys::Index,
    lambda: *mut f64,
    _new_l: sys::Bool,
    nele: sys::Index,
    irow: *mut sys::Index,
    jcol: *mut sys::Index,
    values: *mut f64,
    ud: sys::UserDataPtr,
) -> sys::Bool {
    guard(ud, |c| {
        if values.is_null() {
            let (r, cc) = c.nlp.hess_structure();
            write_structure(&r, &cc, irow, jcol, nele);
            true
        } else {
            pass_new_x(c, new);
            let x = unsafe { std::slice::from_raw_parts(x, n as usize) };
            let l = unsafe { std::slice::from_raw_parts(lambda, m as usize) };
            let v = unsafe { std::slice::from_raw_parts_mut(values, nele as usize) };
            c.nlp.hess_values_checked(x, sigma, l, v)
        }
    })
}

extern "C" fn cb_iter(
    alg_mod: sys::Index,
    iter: sys::Index,
    obj: f64,
    inf_pr: f64,
    inf_du: f64,
    mu: f64,
    _d_norm: f64,
    reg: f64,
    _alpha_du: f64,
    _alpha_pr: f64,
    _ls: sys::Index,
    ud: sys::UserDataPtr,
) -> sys::Bool {
    let ctx = unsafe { &mut *(ud as *mut Ctx) };
    ctx.iterations = iter.max(0) as usize;
    if reg > 0.0 {
        ctx.regularized += 1;
    }
    let info = IterInfo {
        alg_mod,
        iter,
        obj,
        inf_pr,
        inf_du,
        mu,
        regularization: reg,
    };
    catch_unwind(AssertUnwindSafe(|| ctx.nlp.intermediate(&info))).unwrap_or(false) as sys::Bool
}

/// Where Ipopt's own output goes.
#[derive(Debug, Clone, Default)]
pub struct LogTarget {
    /// A file that receives Ipopt's full output (at `level`). Each solve's log is appended
    /// (Ipopt itself would truncate the file at every solve), under a header naming `label`.
    pub file: Option<std::path::PathBuf>,
    /// Ipopt's print level for that file (5 if 0).
    pub level: i32,
    /// What this solve is (e.g. the pipeline phase); the header line of its log section.
    pub label: String,
}

/// A log section's header line is `{LOG_SECTION.0}{label}{LOG_SECTION.1}`.
const LOG_SECTION: (&str, &str) = ("===== mux-ocp: ", " =====");

/// The label of a log section's header line (e.g. `phase relax`), or None for any other line.
pub fn log_section(line: &str) -> Option<&str> {
    line.strip_prefix(LOG_SECTION.0)?.strip_suffix(LOG_SECTION.1)
}

impl LogTarget {
    /// Ipopt writes to a sibling file first; it is appended to `file` once the problem is freed.
    fn part(&self) -> Option<std::path::PathBuf> {
        self.file.as_ref().map(|f| {
            let mut s = f.clone().into_os_string();
            s.push(".part");
            std::path::PathBuf::from(s)
        })
    }

    /// Append the finished solve's log to the target and remove the part file.
    fn collect(&self) -> Result<(), SetupError> {
        let (Some(file), Some(part)) = (&self.file, self.part()) else {
            return Ok(());
        };
        use std::io::Write;
        let err = |e: std::io::Error| SetupError::LogFile(format!("{}: {e}", file.display()));
        let text = std::fs::read(&part).map_err(err)?;
        let _ = std::fs::remove_file(&part);
        let mut out = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(file)
            .map_err(err)?;
        if !self.label.is_empty() {
            writeln!(out, "{}{}{}", LOG_SECTION.0, self.label, LOG_SECTION.1).map_err(err)?;
        }
        out.write_all(&text).map_err(err)?;
        writeln!(out).map_err(err)
    }
}

/// Ipopt's problem object for `nlp`'s sizes, bounds and sparsity counts, with our callbacks;
/// null when Ipopt refuses it; an error when a size does not fit Ipopt's index type.
fn create_problem(nlp: &dyn Nlp) -> Result<sys::IpoptProblem, SetupError> {
    let (nj, nh) = (nlp.jac_nnz(), nlp.hess_nnz());
    let sizes = [
        ("variables", nlp.n()),
        ("constraints", nlp.m()),
        ("Jacobian nonzeros", nj),
        ("Hessian nonzeros", nh),
    ];
    if let Some((what, k)) = sizes.iter().find(|(_, k)| *k > sys::Index::MAX as usize) {
        return Err(SetupError::TooLarge(format!("{k} {what}, at most {}", sys::Index::MAX)));
    }
    let (mut xl, mut xu) = nlp.var_bounds();
    let (mut gl, mut gu) = nlp.con_bounds();
    // SAFETY: arrays are of the stated sizes; Ipopt copies them.
    Ok(unsafe {
        sys::CreateIpoptProblem(
            nlp.n() as sys::Index,
            xl.as_mut_ptr(),
            xu.as_mut_ptr(),
            nlp.m() as sys::Index,
            gl.as_mut_ptr(),
            gu.as_mut_ptr(),
            nj as sys::Index,
            nh as sys::Index,
            0,
            cb_f,
            cb_g,
            cb_grad_f,
            cb_jac,
            cb_h,
        )
    })
}

/// Set one option on `prob`; false when Ipopt rejects it (unknown name, wrong type, bad value).
fn add_option(prob: sys::IpoptProblem, k: &str, v: &OptValue) -> bool {
    let key = CString::new(k).unwrap_or_default();
    // SAFETY: `prob` is a live problem; Ipopt copies the strings.
    unsafe {
        match v {
            OptValue::Str(s) => {
                let val = CString::new(s.as_str()).unwrap_or_default();
                sys::AddIpoptStrOption(prob, key.as_ptr() as *mut _, val.as_ptr() as *mut _) != 0
            }
            OptValue::Int(i) => match sys::Int::try_from(*i) {
                Ok(i) => sys::AddIpoptIntOption(prob, key.as_ptr() as *mut _, i) != 0,
                Err(_) => false,
            },
            OptValue::Num(x) => sys::AddIpoptNumOption(prob, key.as_ptr() as *mut _, *x) != 0,
        }
    }
}

/// Run `f` with the process's stdout (fd 1) sent to an unlinked temporary file and return what
/// was written there. Ipopt explains a rejected option on its console journal, stdout, where it
/// would land ahead of `--json` output. If the redirection cannot be set up, `f` runs as is.
fn capture_stdout<T>(f: impl FnOnce() -> T) -> (T, String) {
    use std::io::{Read, Seek, Write};
    use std::os::fd::AsRawFd;
    let path = std::env::temp_dir().join(format!(
        "mux-ocp-ipopt-{}-{}.txt",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0)
    ));
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create_new(true)
        .open(&path);
    let _ = std::fs::remove_file(&path);
    let Ok(mut file) = file else {
        return (f(), String::new());
    };
    let _ = std::io::stdout().flush();
    // SAFETY: plain descriptor calls; fd 1 is restored before returning and C's buffered
    // stdout is flushed on both sides of the switch, so nothing crosses over.
    let saved = unsafe {
        libc::fflush(std::ptr::null_mut());
        libc::dup(1)
    };
    if saved < 0 || unsafe { libc::dup2(file.as_raw_fd(), 1) } < 0 {
        if saved >= 0 {
            unsafe { libc::close(saved) };
        }
        return (f(), String::new());
    }
    let out = f();
    // SAFETY: as above.
    unsafe {
        libc::fflush(std::ptr::null_mut());
        libc::dup2(saved, 1);
        libc::close(saved);
    }
    let mut text = String::new();
    if file.rewind().is_ok() {
        let _ = file.read_to_string(&mut text);
    }
    (out, text)
}

/// min (x - c)^2 on [lo, hi], one variable and no constraints: the problem [`probe_options`]
/// tries options on. `nan_above` makes f NaN and `panic_above` the gradient panic beyond those
/// points (the tests' faulty callbacks).
struct OneVar {
    lo: f64,
    hi: f64,
    c: f64,
    nan_above: f64,
    panic_above: f64,
}
impl OneVar {
    fn plain(lo: f64, hi: f64, c: f64) -> Self {
        OneVar {
            lo,
            hi,
            c,
            nan_above: f64::INFINITY,
            panic_above: f64::INFINITY,
        }
    }
}
impl Nlp for OneVar {
    fn n(&self) -> usize {
        1
    }
    fn m(&self) -> usize {
        0
    }
    fn var_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![self.lo], vec![self.hi])
    }
    fn con_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![], vec![])
    }
    fn jac_structure(&self) -> Pattern<'_> {
        (Cow::Borrowed(&[]), Cow::Borrowed(&[]))
    }
    fn hess_structure(&self) -> Pattern<'_> {
        (Cow::Borrowed(&[0]), Cow::Borrowed(&[0]))
    }
    fn f(&mut self, x: &[f64]) -> f64 {
        if x[0] > self.nan_above {
            f64::NAN
        } else {
            (x[0] - self.c).powi(2)
        }
    }
    fn grad_f(&mut self, x: &[f64], g: &mut [f64]) {
        assert!(x[0] <= self.panic_above, "deliberate panic inside a callback");
        g[0] = 2.0 * (x[0] - self.c);
    }
    fn g(&mut self, _x: &[f64], _g: &mut [f64]) {}
    fn jac_values(&mut self, _x: &[f64], _v: &mut [f64]) {}
    fn hess_values(&mut self, _x: &[f64], sigma: f64, _l: &[f64], v: &mut [f64]) {
        v[0] = 2.0 * sigma;
    }
}

/// Why [`probe_options`] refused the options.
#[derive(Debug)]
pub struct OptionRejected {
    /// Index of the option Ipopt rejected when it was set; None when Ipopt accepted each one
    /// but refused the set when a solve started (a `linear_solver` whose library is missing).
    pub index: Option<usize>,
    /// Ipopt's explanation, its lines joined by " | ".
    pub why: String,
}

/// Check options against Ipopt before anything is solved, on a one-variable problem: each
/// option is set (a TOML integer given for a real-valued option, `mumps_pivtol = 0`, becomes
/// that real number; an integral float for an integer option, `max_iter = 100.0`, that
/// integer), then a solve of zero iterations starts with all of them, which is where Ipopt
/// loads the linear solver. `linear_solver` is the one the solves will use when the options
/// do not name one (with [`LDL`] the trial never opens MUMPS). Ipopt's console output is
/// captured for the explanation.
pub fn probe_options(
    options: &mut [(String, OptValue)],
    linear_solver: Option<&OptValue>,
) -> Result<(), OptionRejected> {
    if options.is_empty() {
        return Ok(());
    }
    let one_line = |text: &str| -> String {
        let lines: Vec<&str> = text.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
        lines.join(" | ")
    };
    // never solved, so the callbacks never run
    let Ok(prob) = create_problem(&OneVar::plain(0.0, 1.0, 0.5)) else {
        return Ok(()); // one variable always fits
    };
    if prob.is_null() {
        return Ok(()); // the real solve reports it
    }
    let mut res = Ok(());
    for (i, (k, v)) in options.iter_mut().enumerate() {
        let (ok, why) = capture_stdout(|| add_option(prob, k, v));
        if ok {
            continue;
        }
        let other = match *v {
            OptValue::Int(x) => Some(OptValue::Num(x as f64)),
            OptValue::Num(x) if x.fract() == 0.0 && x.abs() < 2e9 => Some(OptValue::Int(x as i64)),
            _ => None,
        };
        let wrong_type = |t: &str| t.contains("but it is of type");
        let why = match other {
            Some(o) => match capture_stdout(|| add_option(prob, k, &o)) {
                (true, _) => {
                    *v = o;
                    continue;
                }
                // the value had the wrong type and the other one is out of range: say that
                (false, why2) if wrong_type(&why) && !wrong_type(&why2) => why2,
                _ => why,
            },
            None => why,
        };
        let why = one_line(&why);
        res = Err(OptionRejected {
            index: Some(i),
            why: if why.is_empty() {
                "not a valid value (integers must fit in 32 bits)".into()
            } else {
                why
            },
        });
        break;
    }
    // SAFETY: created above, freed once.
    unsafe { sys::FreeIpoptProblem(prob) };
    res?;
    // options that write files or only change what is printed stay out of the trial solve
    let quiet = |k: &str| k == "output_file" || k.starts_with("print_") || k.ends_with("print_level");
    let mut trial: Vec<(String, OptValue)> = options.iter().filter(|(k, _)| !quiet(k)).cloned().collect();
    if let Some(ls) = linear_solver
        && !trial.iter().any(|(k, _)| k == "linear_solver")
    {
        trial.push(("linear_solver".into(), ls.clone()));
    }
    trial.push(("max_iter".into(), OptValue::Int(0)));
    trial.push(("print_level".into(), OptValue::Int(5)));
    let (sol, text) =
        capture_stdout(|| solve(&mut OneVar::plain(0.0, 1.0, 0.5), &[0.5], &trial, &LogTarget::default()));
    match sol {
        Ok(s) if s.code == ReturnCode::InvalidOption => {
            // Ipopt's "Exception message:" and what follows, up to its EXIT line
            let from = text
                .find("Exception message:")
                .map_or(0, |f| f + "Exception message:".len());
            let to = text[from..].find("EXIT:").map_or(text.len(), |e| from + e);
            Err(OptionRejected {
                index: None,
                why: one_line(&text[from..to]),
            })
        }
        _ => Ok(()),
    }
}

/// The value of `linear_solver` that selects [`crate::ldl`] (Ipopt itself is told `ma27`, whose
/// routines [`ma27::install`] replaces).
pub const LDL: &str = "mux-ldl";

/// Solve `nlp` from `x0` with the given options. Ipopt's console output is off (print_level 0,
/// no banner) unless the options say otherwise; `log.file` receives the full log.
pub fn solve(
    nlp: &mut dyn Nlp,
    x0: &[f64],
    options: &[(String, OptValue)],
    log: &LogTarget,
) -> Result<Solution, SetupError> {
    let n = nlp.n();
    let m = nlp.m();
    dense::init();
    let prob = create_problem(nlp)?;
    if prob.is_null() {
        return Err(SetupError::Create);
    }
    struct Owner(sys::IpoptProblem);
    impl Drop for Owner {
        fn drop(&mut self) {
            // SAFETY: created above, freed once.
            unsafe { sys::FreeIpoptProblem(self.0) }
        }
    }
    let owner = Owner(prob);
    let set = |k: &str, v: &OptValue| add_option(owner.0, k, v);
    let mut ldl = false;
    set("print_level", &OptValue::Int(0));
    set("sb", &OptValue::Str("yes".into()));
    for (k, v) in options {
        if k == "linear_solver" && matches!(v, OptValue::Str(x) if x == LDL) {
            // ours, served through Ipopt's MA27 entry points
            ma27::install();
            set(k, &OptValue::Str("ma27".into()));
            // Ipopt allocates ma27_la_init_factor (default 5) times the real workspace asked
            // for; ours asks for the matrix values only and keeps its factor itself, so 1 is
            // exact (the surplus was never touched: peak RSS is the same either way)
            set("ma27_la_init_factor", &OptValue::Num(1.0));
            ldl = true;
            continue;
        }
        if !set(k, v) {
            return Err(SetupError::BadOption(format!("`{k}` = {v:?}")));
        }
    }
    // MUMPS is Ipopt's default and opened at its first use (lazy.rs): a missing library is this
    // solve's error, before Ipopt starts
    #[cfg(ipopt_lazy)]
    if !ldl
        && options
            .iter()
            .all(|(k, v)| k != "linear_solver" || matches!(v, OptValue::Str(x) if x == "mumps"))
    {
        lazy::ensure_mumps().map_err(SetupError::Library)?;
    }
    ma27::prepare(m);
    if let Some(f) = &log.part() {
        let p = CString::new(f.to_string_lossy().as_bytes()).unwrap_or_default();
        // SAFETY: path copied by Ipopt.
        if unsafe { sys::OpenIpoptOutputFile(owner.0, p.as_ptr() as *mut _, if log.level > 0 { log.level } else { 5 }) }
            == 0
        {
            return Err(SetupError::LogFile(f.display().to_string()));
        }
    }
    unsafe { sys::SetIntermediateCallback(owner.0, cb_iter) };
    let mut x = x0.to_vec();
    let mut obj = f64::NAN;
    let mut mult_g = vec![0.0; m];
    let mut mxl = vec![0.0; n];
    let mut mxu = vec![0.0; n];
    let mut ctx = Ctx {
        nlp,
        iterations: 0,
        regularized: 0,
        cb_time: 0.0,
        failed: 0,
        jac_kept: None,
    };
    // SAFETY: all arrays sized n or m; ctx outlives the call.
    let code = unsafe {
        sys::IpoptSolve(
            owner.0,
            x.as_mut_ptr(),
            std::ptr::null_mut(),
            &mut obj,
            mult_g.as_mut_ptr(),
            mxl.as_mut_ptr(),
            mxu.as_mut_ptr(),
            &mut ctx as *mut Ctx as *mut c_void,
        )
    };
    let counts = ma27::release();
    // freeing the problem closes Ipopt's log file; a log that cannot be kept must not cost the
    // solution
    drop(owner);
    if let Err(e) = log.collect() {
        say!("mux-ocp: warning: {e}");
    }
    Ok(Solution {
        code: ReturnCode::from_code(code),
        x,
        obj,
        mult_g,
        mult_x_l: mxl,
        mult_x_u: mxu,
        iterations: ctx.iterations,
        regularized_iterations: ctx.regularized,
        callback_seconds: ctx.cb_time,
        failed_evaluations: ctx.failed,
        ldl: ldl.then_some(counts),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_beyond_ipopts_index_type_are_an_error_not_a_wrapped_size() {
        // claims 2^31 variables; nothing of that size is ever allocated (the check comes first)
        struct Huge;
        impl Nlp for Huge {
            fn n(&self) -> usize {
                1 << 31
            }
            fn m(&self) -> usize {
                0
            }
            fn var_bounds(&self) -> (Vec<f64>, Vec<f64>) {
                unreachable!("bounds asked for before the size check")
            }
            fn con_bounds(&self) -> (Vec<f64>, Vec<f64>) {
                unreachable!("bounds asked for before the size check")
            }
            fn jac_structure(&self) -> Pattern<'_> {
                (Cow::Borrowed(&[]), Cow::Borrowed(&[]))
            }
            fn hess_structure(&self) -> Pattern<'_> {
                (Cow::Borrowed(&[]), Cow::Borrowed(&[]))
            }
            fn f(&mut self, _: &[f64]) -> f64 {
                0.0
            }
            fn grad_f(&mut self, _: &[f64], _: &mut [f64]) {}
            fn g(&mut self, _: &[f64], _: &mut [f64]) {}
            fn jac_values(&mut self, _: &[f64], _: &mut [f64]) {}
            fn hess_values(&mut self, _: &[f64], _: f64, _: &[f64], _: &mut [f64]) {}
        }
        match solve(&mut Huge, &[], &[], &LogTarget::default()) {
            Err(SetupError::TooLarge(s)) => assert!(s.contains("2147483648 variables"), "{s}"),
            Err(e) => panic!("wrong error: {e}"),
            Ok(_) => panic!("solved a problem with 2^31 variables"),
        }
    }

    #[test]
    fn all_finite_refuses_nan_and_both_infinities() {
        assert!(all_finite(&[]) && all_finite(&[-0.0, 3.0, -1e308, 5e-324]));
        for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
            assert!(!all_finite(&[1.0, bad, 2.0]), "{bad}");
        }
    }

    /// min (x - 2)^2 on [-10, 10]; f is NaN for x > 1.5 and the gradient panics for x > 1.9.
    fn nasty() -> OneVar {
        OneVar {
            lo: -10.0,
            hi: 10.0,
            c: 2.0,
            nan_above: 1.5,
            panic_above: 1.9,
        }
    }

    #[test]
    fn nan_and_panics_in_callbacks_are_failed_evaluations_not_crashes() {
        let s = solve(
            &mut nasty(),
            &[0.0],
            &[("max_iter".into(), OptValue::Int(50))],
            &LogTarget::default(),
        )
        .unwrap();
        assert!(
            s.failed_evaluations > 0,
            "NaN objective was not reported as a failed evaluation"
        );
        assert!(s.x[0] <= 1.5 + 1e-12, "the iterate entered the NaN region: {}", s.x[0]);
        assert!(s.obj.is_finite());
    }

    #[test]
    fn unknown_option_is_a_setup_error() {
        let e = solve(
            &mut nasty(),
            &[0.0],
            &[("no_such_option".into(), OptValue::Int(1))],
            &LogTarget::default(),
        )
        .unwrap_err();
        assert!(e.to_string().contains("no_such_option"));
    }
}
