//! The NLP as Ipopt sees it, assembled from small per-step *elements* (a dynamics step of one
//! plant, one step of the z-state, a running cost, a terminal group condition, ...). Each
//! element reads a handful of variables; its values come from generic code evaluated with
//! f64, its Jacobian with forward-mode duals (one pass per local variable), its Hessian with
//! hyper-duals (one pass per pair of variables that enter nonlinearly). Variables are
//! ordered by time step, so the KKT matrix is banded.
//!
//! Scaling: every variable has a scale s (Ipopt sees x/s); elements receive physical values.
//! Rows are multiplied by a per-row factor (dynamics rows by 1/s of the state they define);
//! the objective by `obj_scale`.

use crate::ipopt;
use crate::plant::{Model, Scalar};
use num_dual::{Dual64, HyperDual64};
use std::borrow::Cow;
use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

/// A fast hasher for (row, col) keys while assembling sparsity (the default SipHash was 9% of
/// all instructions of a fixed-schedule solve, measured with callgrind).
#[derive(Default)]
struct PairHasher(u64);
impl Hasher for PairHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0.rotate_left(5) ^ *b as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_usize(&mut self, i: usize) {
        self.0 = (self.0.rotate_left(5) ^ i as u64).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}
type PairMap = HashMap<(usize, usize), usize, BuildHasherDefault<PairHasher>>;

/// Largest number of variables one element may read.
pub const MAXV: usize = 64;
/// Largest number of rows of one element.
pub const MAXR: usize = 16;

/// How a plant's control block maps to the control u the dynamics see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CtrlMap {
    /// The block is u.
    Direct,
    /// The block is (v, w) and u = w v (partial outer convexification).
    Relaxed,
}

/// What an element computes.
#[derive(Debug, Clone, PartialEq)]
pub enum Kind {
    /// Local vars [x_t, ctrl, x_{t+1}]: rows x_{t+1} - f(x_t, u).
    Dynamics {
        /// Plant index.
        plant: usize,
        /// Control map.
        ctrl: CtrlMap,
    },
    /// Local vars [Euclidean part of x_t]: objective term sum_k q_k x_k^2 / 2.
    StateCost {
        /// Weights q_k.
        q: Vec<f64>,
    },
    /// Local vars [x_N]: the terminal cost of a plant.
    TerminalCost {
        /// Plant index.
        plant: usize,
        /// The cost.
        terminal: crate::plant::cost::Terminal,
    },
    /// Local vars [some Euclidean components of x_t]: one row sum_k x_k^2 (<= max^2).
    NormBound,
    /// Local vars [ctrl]: objective term (w *) sum_k r_k u_k^2 / 2.
    Cost {
        /// Control weights r_k.
        weights: Vec<f64>,
        /// Control map.
        ctrl: CtrlMap,
    },
    /// Local vars [group coords of x_N]: rows log(g_f^{-1} g_N).
    TerminalGroup {
        /// Plant index.
        plant: usize,
        /// Target group coordinates.
        target: Vec<f64>,
    },
    /// Local vars [z_t (2), u_1, ..., u_M, z_{t+1} (2)]: rows z_{t+1} - z_t - z^m(U/u_max).
    ZState {
        /// Control sizes per plant.
        nus: Vec<usize>,
        /// Control scales (bounds) per plant, concatenated.
        umax: Vec<f64>,
        /// m of the m-of-M constraint.
        m: usize,
    },
    /// Local vars [w_1..w_M]: one row sum w.
    SumW,
    /// Local vars [u_i1, u_i2, ...] of an (m+1)-subset of plants: one row, the product of
    /// their squared scaled control norms prod_k |u_ik / u_max|^2 (MPCC, m-of-M).
    Subset {
        /// Control sizes of the plants in the subset.
        sizes: Vec<usize>,
        /// Bounds of their controls, concatenated.
        umax: Vec<f64>,
    },
}

/// One element: its kind, the global variables it reads, the rows it fills. Its lists live in
/// the NLP's shared arrays (`ElementNlp::vars`, `jvars`, `pairs`), so that a callback walks
/// memory in order: measured, with a struct of seven small vectors per element (272 bytes
/// plus seven heap blocks) the objective callback spent 44% of its time on the stride to the
/// next element.
#[derive(Debug, Clone)]
pub struct Element {
    /// What it computes: an index into [`ElementNlp::kinds`].
    pub kind: u32,
    /// First row (0 for objective elements).
    pub row0: usize,
    /// Number of rows (0 for objective elements).
    nrows: u8,
    /// Number of variables.
    nv: u8,
    /// Number of local variables that enter nonlinearly: only their Jacobian columns change
    /// with x (a variable with no second derivative has a constant first derivative).
    nj: u8,
    /// An objective term (no rows).
    objective: bool,
    /// Its global variable indices: `ElementNlp::vars[v0..v0 + nv]` (local order).
    v0: u32,
    /// Its nonlinear local variables: `ElementNlp::jvars[j0..j0 + nj]`.
    j0: u32,
    /// Its Jacobian value slots, row-major over (row r, local var k):
    /// `ElementNlp::jslot[js0 + r nv + k]`, [`NO_SLOT`] for an entry left out of the pattern.
    js0: u32,
    /// Its Hessian pairs: `ElementNlp::pairs[p0..p0 + np]`.
    p0: u32,
    np: u32,
}

/// Jacobian slot of an entry that is not in the pattern (a zero fixed by the formulation).
const NO_SLOT: u32 = u32::MAX;

/// A pair (a, b) of local variables of an element with a nonzero second derivative.
#[derive(Debug, Clone, Copy)]
struct Pair {
    a: u8,
    b: u8,
    /// the product w v of the relaxation (see [`Kind::is_wv_pair`])
    wv: bool,
    /// Hessian value slot
    slot: u32,
}

/// The z map of the paper (eq. constraintEq, m-of-M form of the remark) on scaled controls.
pub fn z_map<T: Scalar>(u: &[T], nus: &[usize], m: usize) -> [T; 2] {
    let mm = nus.len();
    let mut sq = [T::zero(); MAXV];
    let mut sm = [T::zero(); MAXV];
    let mut off = 0;
    for i in 0..mm {
        for k in 0..nus[i] {
            sq[i] += u[off + k] * u[off + k];
            sm[i] += u[off + k];
        }
        off += nus[i];
    }
    let mut z = [T::zero(), T::zero()];
    // sum over (m+1)-subsets
    let mut idx: Vec<usize> = (0..=m).collect();
    if m + 1 > mm {
        return z;
    }
    loop {
        let mut p = T::one();
        let mut q = T::one();
        for &i in &idx {
            p *= sq[i];
            q *= sm[i];
        }
        z[0] += p + q;
        z[1] += p - q;
        // next combination
        let mut k = m as isize;
        while k >= 0 && idx[k as usize] == mm - (m + 1) + k as usize {
            k -= 1;
        }
        if k < 0 {
            break;
        }
        idx[k as usize] += 1;
        for j in (k as usize + 1)..=m {
            idx[j] = idx[j - 1] + 1;
        }
    }
    z
}

/// Row r of d(B u)/dk for a relaxed control u = w v (B nx x nu, row-major; the element's local
/// values y hold x, v, w in that order): B_k w for a v column k, B v for the w column k.
#[inline(always)]
fn relaxed_input_derivative(bm: &[f64], (nx, nu): (usize, usize), y: &[f64], r: usize, k: usize) -> f64 {
    if k < nx + nu {
        bm[r * nu + (k - nx)] * y[nx + nu]
    } else {
        (0..nu).map(|j| bm[r * nu + j] * y[nx + j]).sum()
    }
}

/// Keep the entries of `cols` that pass `keep`, in order, at its front; returns how many.
fn retain(cols: &mut [usize], keep: impl Fn(usize) -> bool) -> usize {
    let mut kept = 0;
    for i in 0..cols.len() {
        if keep(cols[i]) {
            cols[kept] = cols[i];
            kept += 1;
        }
    }
    kept
}

/// B (nx x nu, row-major) of a model whose control enters as B u with B constant, from dual
/// numbers at the zero state (B does not depend on the state, so any finite one gives it);
/// None for a model without that property or if the evaluation is not finite.
fn input_matrix(md: &Model, h: f64) -> Option<Vec<f64>> {
    if !md.constant_input_matrix() {
        return None;
    }
    let (nx, nu) = (md.nx(), md.nu());
    let xd = vec![Dual64::from_re(0.0); nx];
    let mut b = vec![0.0; nx * nu];
    for k in 0..nu {
        let mut u = vec![Dual64::from_re(0.0); nu];
        u[k].eps = 1.0;
        let mut f = vec![Dual64::from_re(0.0); nx];
        md.step(h, &xd, &u, &mut f);
        for r in 0..nx {
            b[r * nu + k] = f[r].eps;
        }
    }
    b.iter().all(|v| v.is_finite()).then_some(b)
}

/// The weighted second derivative d2 (sum_r weights_r out_r) / dy_a dy_b in closed form, for the
/// pairs whose form is fixed by the formulation: the control cost sum r u^2 / 2 (and its relaxed
/// w sum r v^2 / 2), and the relaxed dynamics' (v_k, w) pairs, -sum_r weights_r B_rk (u = w v
/// enters as B u). None for every other pair (hyper-dual numbers then).
fn closed_pair(
    kind: &Kind,
    models: &[Model],
    b_in: Option<&[f64]>,
    y: &[f64],
    weights: &[f64],
    a: usize,
    b: usize,
) -> Option<f64> {
    let (a, b) = (a.min(b), a.max(b));
    match kind {
        Kind::Cost { weights: r, ctrl } => {
            let nu = r.len();
            let w0 = weights[0];
            Some(match ctrl {
                CtrlMap::Direct => {
                    if a == b {
                        w0 * r[a]
                    } else {
                        0.0
                    }
                }
                CtrlMap::Relaxed => {
                    if a == b && a < nu {
                        w0 * r[a] * y[nu]
                    } else if b == nu && a < nu {
                        w0 * r[a] * y[a]
                    } else {
                        0.0
                    }
                }
            })
        }
        Kind::Dynamics {
            plant,
            ctrl: CtrlMap::Relaxed,
        } => {
            let md = &models[*plant];
            let (nx, nu) = (md.nx(), md.nu());
            let bm = b_in?;
            if b == nx + nu && (nx..nx + nu).contains(&a) {
                let k = a - nx;
                Some(-(0..nx).map(|r| weights[r] * bm[r * nu + k]).sum::<f64>())
            } else {
                None
            }
        }
        _ => None,
    }
}

/// The gradient of the quadratic objective elements in closed form (physical units) into
/// `out[k]`, k over the element's variables: the control cost sum r u^2 / 2 (relaxed:
/// w sum r v^2 / 2) and the state cost sum q x^2 / 2. False for the other kinds (dual
/// numbers then).
fn closed_gradient(kind: &Kind, y: &[f64], out: &mut [f64]) -> bool {
    match kind {
        Kind::Cost { weights: r, ctrl } => {
            let nu = r.len();
            match ctrl {
                CtrlMap::Direct => (0..nu).for_each(|k| out[k] = r[k] * y[k]),
                CtrlMap::Relaxed => {
                    let w = y[nu];
                    (0..nu).for_each(|k| out[k] = r[k] * y[k] * w);
                    out[nu] = crate::plant::cost::control_cost(r, &y[..nu]);
                }
            }
            true
        }
        Kind::StateCost { q } => {
            (0..y.len()).for_each(|k| out[k] = q.get(k).copied().unwrap_or(0.0) * y[k]);
            true
        }
        _ => false,
    }
}

impl Kind {
    fn eval<T: Scalar>(&self, models: &[Model], h: f64, y: &[T], out: &mut [T]) {
        match self {
            Kind::Dynamics { plant, ctrl } => {
                let md = &models[*plant];
                let (nx, nu) = (md.nx(), md.nu());
                let mut u = [T::zero(); MAXR];
                match ctrl {
                    CtrlMap::Direct => u[..nu].copy_from_slice(&y[nx..nx + nu]),
                    CtrlMap::Relaxed => {
                        let w = y[nx + nu];
                        for k in 0..nu {
                            u[k] = w * y[nx + k];
                        }
                    }
                }
                let nc = nu + (*ctrl == CtrlMap::Relaxed) as usize;
                let mut f = [T::zero(); MAXR];
                md.step(h, &y[..nx], &u[..nu], &mut f[..nx]);
                for k in 0..nx {
                    out[k] = y[nx + nc + k] - f[k];
                }
            }
            Kind::StateCost { q } => out[0] = crate::plant::cost::state_cost(q, y),
            Kind::TerminalCost { plant, terminal } => out[0] = terminal.eval(&models[*plant], y),
            Kind::NormBound => {
                let mut s = T::zero();
                for v in y {
                    s += *v * *v;
                }
                out[0] = s;
            }
            Kind::Cost { weights, ctrl } => {
                let nu = weights.len();
                let l = crate::plant::cost::control_cost(weights, &y[..nu]);
                out[0] = match ctrl {
                    CtrlMap::Direct => l,
                    CtrlMap::Relaxed => l * y[nu],
                };
            }
            Kind::TerminalGroup { plant, target } => models[*plant].group_error(y, target, out),
            Kind::ZState { nus, umax, m } => {
                let nu: usize = nus.iter().sum();
                let mut us = [T::zero(); MAXV];
                for k in 0..nu {
                    us[k] = y[2 + k] / umax[k];
                }
                let z = z_map(&us[..nu], nus, *m);
                out[0] = y[2 + nu] - y[0] - z[0];
                out[1] = y[3 + nu] - y[1] - z[1];
            }
            Kind::SumW => {
                let mut s = T::zero();
                for v in y {
                    s += *v;
                }
                out[0] = s;
            }
            Kind::Subset { sizes, umax } => {
                let mut prod = T::one();
                let mut off = 0;
                for &n in sizes {
                    let mut a = T::zero();
                    for k in off..off + n {
                        let v = y[k] / umax[k];
                        a += v * v;
                    }
                    prod *= a;
                    off += n;
                }
                out[0] = prod;
            }
        }
    }

    /// Local indices that enter nonlinearly.
    fn nonlinear_vars(&self, models: &[Model], nvars: usize) -> Vec<usize> {
        match self {
            Kind::Dynamics { plant, ctrl } => {
                let md = &models[*plant];
                let nx = md.nx();
                let mut v: Vec<usize> = (0..nx).filter(|&k| !md.linear_state(k)).collect();
                if *ctrl == CtrlMap::Relaxed {
                    v.extend(nx..nx + md.nu() + 1);
                }
                v
            }
            Kind::SumW => vec![],
            Kind::ZState { nus, .. } => (2..2 + nus.iter().sum::<usize>()).collect(),
            _ => (0..nvars).collect(),
        }
    }
    fn is_objective(&self) -> bool {
        matches!(
            self,
            Kind::Cost { .. } | Kind::StateCost { .. } | Kind::TerminalCost { .. }
        )
    }
    /// What to do with a pair of local nonlinear variables in the Hessian.
    /// - `Absent`: no entry (two group coordinates of g_t in a dynamics step: every model is
    ///   linear in g_t);
    /// - `Zero`: the second derivative vanishes (the controls enter through a constant input
    ///   matrix, so no state-control and no control-control curvature except the product w v
    ///   of the relaxation), but the entry stays in the structure: measured, MUMPS orders the
    ///   KKT matrix better with it (N = 10,000: 24 instead of 54 us per iteration and step);
    /// - `Eval`: computed with hyper-duals.
    fn pair_kind(&self, models: &[Model], a: usize, b: usize) -> PairKind {
        match self {
            Kind::Dynamics { plant, ctrl } => {
                let md = &models[*plant];
                let (ng, nx, nu) = (md.euclid_offset(), md.nx(), md.nu());
                let (a, b) = (a.min(b), a.max(b));
                if a < ng && b < ng {
                    return PairKind::Absent;
                }
                if md.constant_input_matrix() && b >= nx {
                    let zero = a < nx
                        || match ctrl {
                            CtrlMap::Direct => true,
                            CtrlMap::Relaxed => !(b == nx + nu && a < nx + nu),
                        };
                    if zero {
                        return PairKind::Zero;
                    }
                }
                PairKind::Eval
            }
            _ => PairKind::Eval,
        }
    }

    /// Is (a, b) a pair (v_k, w) of a relaxed control block? Its second derivative is the
    /// bilinear curvature of u = w v (in the dynamics, weighted by the multipliers) and of the
    /// cost w l(v): nonzero off the solution, it makes the Hessian indefinite wherever w is
    /// not at a bound, and it vanishes at a KKT point with 0 < w (there l'(v) + B^T lambda = 0).
    fn is_wv_pair(&self, models: &[Model], a: usize, b: usize) -> bool {
        let (v0, wl) = match self {
            Kind::Dynamics {
                plant,
                ctrl: CtrlMap::Relaxed,
            } => (models[*plant].nx(), models[*plant].nx() + models[*plant].nu()),
            Kind::Cost {
                weights,
                ctrl: CtrlMap::Relaxed,
            } => (0, weights.len()),
            _ => return false,
        };
        let other = if a == wl {
            b
        } else if b == wl {
            a
        } else {
            return false;
        };
        (v0..wl).contains(&other)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PairKind {
    Absent,
    Zero,
    Eval,
}

/// An NLP assembled from elements.
pub struct ElementNlp {
    /// Plant models (indexed by `Kind::*::plant`).
    pub models: Vec<Model>,
    /// Step length h.
    pub h: f64,
    /// Variable scales.
    pub scale: Vec<f64>,
    /// Physical lower bounds.
    pub xl: Vec<f64>,
    /// Physical upper bounds.
    pub xu: Vec<f64>,
    /// Constraint bounds (in scaled rows).
    pub gl: Vec<f64>,
    /// Constraint upper bounds.
    pub gu: Vec<f64>,
    /// Elements, in the order they were added.
    pub elements: Vec<Element>,
    /// The objective elements, copied out of `elements` in their order: the objective and
    /// gradient callbacks walk these only.
    objective: Vec<Element>,
    /// The distinct kinds the elements name (change them only before the first evaluation:
    /// the constant Jacobian columns are cached then).
    pub kinds: Vec<Kind>,
    /// Global variable indices of all elements (see [`Element`]).
    vars: Vec<u32>,
    /// Nonlinear local variables of all elements.
    jvars: Vec<u8>,
    /// Jacobian value slots of all elements (see [`Element`]).
    jslot: Vec<u32>,
    /// Hessian pairs of all elements.
    pairs: Vec<Pair>,
    /// Factor applied to each constraint row.
    row_scale: Vec<f64>,
    /// Objective factor.
    pub obj_scale: f64,
    jac_rows: Vec<usize>,
    jac_cols: Vec<usize>,
    hess_rows: Vec<usize>,
    hess_cols: Vec<usize>,
    /// Jacobian values of the constant columns, for an NLP prepared ahead of its solve
    /// ([`ElementNlp::prepare`]); without them an array that does not hold the constants gets
    /// them evaluated into it.
    jac_const: Option<Vec<f64>>,
    /// The constant columns have been evaluated and found finite (checked once).
    jac_const_finite: bool,
    /// The physical point x_i scale_i of the callback being evaluated (see
    /// [`ElementNlp::physical`]), kept between callbacks for its allocation and for the next
    /// callback at the same point.
    xs: Vec<f64>,
    /// `xs` is the whole point of the last callback, which came from Ipopt and ran through
    xs_reusable: bool,
    /// Ipopt's `new_x` for the next evaluation (see [`ipopt::Nlp::ipopt_point`]); None for a
    /// direct one
    ipopt_new_x: Option<bool>,
    /// Use the models' closed-form state derivatives where they have them (default); false
    /// takes dual numbers everywhere (the tests compare the two).
    pub closed_form: bool,
    /// Called once per iteration with Ipopt's info; return false to stop.
    pub on_iter: Option<Box<dyn FnMut(&ipopt::IterInfo) -> bool + Send + Sync>>,
    /// Drop the w v curvature from the Hessian once Ipopt has had to correct the inertia of
    /// its KKT matrix (see [`Kind::is_wv_pair`]). The gradients stay exact, so the solution is
    /// still a KKT point to Ipopt's tolerance; only the Newton steps change.
    pub convexify_on_inertia: bool,
    /// Iteration after which the w v curvature was dropped, if it was.
    pub convexified_at: Option<usize>,
    /// Input matrix B (nx x nu, row-major) of each plant: every model's control enters as B u
    /// with B constant ([`Model::constant_input_matrix`]).
    input_b: Vec<Option<Vec<f64>>>,
    /// How the Jacobian and Hessian callbacks split the elements over two threads (worked out
    /// at the first evaluation).
    halves: Option<Halves>,
    /// [`ElementNlp::ensure_halves`] has looked (it runs once per NLP, found halves or not)
    halves_tried: bool,
    /// Let the callbacks split the elements (the default; tests compare with one part).
    pub split_callbacks: bool,
    /// Leave the constant Jacobian columns in Ipopt's array once written there (the default;
    /// see [`ipopt::Nlp::jac_values_kept`]; tests compare with writing them at every call).
    pub reuse_kept_jacobian: bool,
}

/// Below this many elements the callbacks run on one thread (a half would cost less than
/// handing it over).
const HALVES_MIN_ELEMENTS: usize = 1000;

/// The elements cut in two at `m` for the callbacks: the halves write disjoint Jacobian
/// slots and constraint rows (every row belongs to one element; checked when the halves are
/// worked out, else the callbacks keep one part); Hessian slots of both halves (`shared`) get the
/// second half's terms after the first half's, in its order, so the sums are those of one
/// thread, bit for bit.
struct Halves {
    m: usize,
    shared: Vec<bool>,
    /// the first Jacobian slot of the second half, when the first half's slots all come
    /// before it (the builder numbers them element by element): each half then also copies
    /// its own constant columns
    jcut: Option<usize>,
}

/// Where a callback's terms go: straight into the output (`v[slot] += d`, or
/// [`Sink::assign`]ed), or, for the second half's terms on shared slots, into `later`, applied
/// after both halves. `bad`: a term that is not finite went in (the Jacobian callback records
/// it; not per term here, where it would be a load and a store per term).
struct Sink<'a> {
    v: *mut f64,
    len: usize,
    shared: Option<(&'a [bool], &'a mut Vec<(u32, f64)>)>,
    bad: bool,
}

// SAFETY: the two sinks of one call write disjoint slots (the Halves invariant above); the
// output outlives the call
unsafe impl Send for Sink<'_> {}

impl Sink<'_> {
    /// An output of `len` values at `v`, terms added.
    fn to(v: *mut f64, len: usize) -> Self {
        Sink {
            v,
            len,
            shared: None,
            bad: false,
        }
    }
    #[inline(always)]
    fn add(&mut self, slot: usize, d: f64) {
        if let Some((sh, later)) = &mut self.shared
            && sh[slot]
        {
            later.push((slot as u32, d));
            return;
        }
        assert!(slot < self.len);
        // SAFETY: slot < len; no other thread writes this slot during the call
        unsafe { *self.v.add(slot) += d };
    }
    /// `v[slot] = 0 + d`, the one term of a slot that gets one (a nonlinear Jacobian entry,
    /// never shared): the bits of adding it to a zero, without clearing the slot first.
    #[inline(always)]
    fn assign(&mut self, slot: usize, d: f64) {
        assert!(slot < self.len);
        // SAFETY: as in `add`
        unsafe { *self.v.add(slot) = 0.0 + d };
    }
    /// `v[slot] = d` (a slot only this half writes).
    #[inline(always)]
    fn set(&mut self, slot: usize, d: f64) {
        assert!(slot < self.len);
        // SAFETY: as in `add`
        unsafe { *self.v.add(slot) = d };
    }
}

/// The local structure of an element of `kind` with `size` = (variables, rows), given the
/// models' input matrices and closed-form derivative patterns (see [`Builder::build`]): its
/// nonlinear variables, which Jacobian entries (row-major) are in the pattern, and its Hessian
/// pairs (a, b, evaluated, w v pair) in pattern order. `drop` = (zero Jacobian entries, zero
/// Hessian pairs).
fn element_shape(
    models: &[Model],
    drop: (bool, bool),
    kind: &Kind,
    size: (usize, usize),
    input_b: &[Option<Vec<f64>>],
    patterns: &[Option<(Vec<bool>, Vec<bool>)>],
) -> (Vec<usize>, Vec<bool>, Vec<(usize, usize, bool, bool)>) {
    let (drop_zero_entries, drop_zero_pairs) = drop;
    let (nv, nrows) = size;
    let hvars = kind.nonlinear_vars(models, nv);
    // every row belongs to one element, so Jacobian entries are never shared. With
    // MUMPS each element keeps its dense block, structural zeros included: measured
    // (callgrind, UW vehicles), dropping them shrinks MUMPS' arrowhead work but its
    // ordering then produces larger factors, 13% more instructions over the solves.
    // With `drop_zero_entries` (for ldl) a dynamics step leaves out what the
    // formulation fixes at zero: the off-diagonal of I in x_{t+1}, the rows where B is
    // zero, and the state derivatives a closed-form model never has.
    let fixed_zero = |r: usize, k: usize| -> bool {
        let Kind::Dynamics { plant, ctrl } = kind else {
            return false;
        };
        if !drop_zero_entries {
            return false;
        }
        let md = &models[*plant];
        let (nx, nu) = (md.nx(), md.nu());
        if k < nx {
            return patterns[*plant].as_ref().is_some_and(|(jp, _)| !jp[r * nx + k]);
        }
        let Some(bm) = input_b[*plant].as_deref() else {
            return false;
        };
        let next = nx + nu + usize::from(*ctrl == CtrlMap::Relaxed);
        if k >= next {
            r != k - next
        } else if k >= nx + nu {
            // the relaxed w column: -B v
            (0..nu).all(|j| bm[r * nu + j] == 0.0)
        } else {
            bm[r * nu + (k - nx)] == 0.0
        }
    };
    let jmask: Vec<bool> = (0..nrows)
        .flat_map(|r| (0..nv).map(move |k| (r, k)))
        .map(|(r, k)| !fixed_zero(r, k))
        .collect();
    let mut pairs = vec![];
    for (ia, &a) in hvars.iter().enumerate() {
        for &b in &hvars[ia..] {
            let pk = kind.pair_kind(models, a, b);
            if pk == PairKind::Absent || (drop_zero_pairs && pk == PairKind::Zero) {
                continue;
            }
            // with drop_zero_pairs also the state pairs a closed-form step never has
            if let Kind::Dynamics { plant, .. } = kind
                && let Some((_, hp)) = &patterns[*plant]
                && drop_zero_pairs
            {
                let nx = models[*plant].nx();
                if a < nx && b < nx && !hp[a * nx + b] {
                    continue;
                }
            }
            let eval = pk == PairKind::Eval;
            pairs.push((a, b, eval, eval && kind.is_wv_pair(models, a, b)));
        }
    }
    (hvars, jmask, pairs)
}

/// Builder for [`ElementNlp`].
pub struct Builder {
    models: Vec<Model>,
    h: f64,
    scale: Vec<f64>,
    xl: Vec<f64>,
    xu: Vec<f64>,
    gl: Vec<f64>,
    gu: Vec<f64>,
    /// Row scales, one per constraint row.
    rs: Vec<f64>,
    /// Elements: kind, first of its variables in `evars`, their number, first row, rows.
    elements: Vec<(Kind, usize, usize, usize, usize)>,
    /// The elements' variables, one after the other.
    evars: Vec<usize>,
    /// Leave the Hessian pairs the formulation fixes at zero out of the pattern (see
    /// [`Builder::build`]).
    pub drop_zero_pairs: bool,
    /// Leave the Jacobian entries the formulation fixes at zero out of the pattern.
    pub drop_zero_entries: bool,
}

impl Builder {
    /// Start an empty NLP.
    pub fn new(models: Vec<Model>, h: f64) -> Self {
        Builder {
            models,
            h,
            scale: vec![],
            xl: vec![],
            xu: vec![],
            gl: vec![],
            gu: vec![],
            rs: vec![],
            elements: vec![],
            evars: vec![],
            drop_zero_pairs: false,
            drop_zero_entries: false,
        }
    }
    /// Add `k` variables with scales and (physical) bounds; returns the first index.
    pub fn vars(&mut self, scale: &[f64], lo: &[f64], hi: &[f64]) -> usize {
        let i0 = self.scale.len();
        self.scale.extend_from_slice(scale);
        self.xl.extend_from_slice(lo);
        self.xu.extend_from_slice(hi);
        i0
    }
    /// Number of variables so far.
    pub fn n(&self) -> usize {
        self.scale.len()
    }
    /// Change the bounds of variable `i`.
    pub fn set_bounds(&mut self, i: usize, lo: f64, hi: f64) {
        self.xl[i] = lo;
        self.xu[i] = hi;
    }
    /// Add a constraint element with rows bounded by [lo, hi] (after row scaling).
    pub fn constraint(&mut self, kind: Kind, vars: &[usize], row_scale: &[f64], lo: &[f64], hi: &[f64]) -> usize {
        let r0 = self.gl.len();
        let nr = row_scale.len();
        self.gl.extend_from_slice(lo);
        self.gu.extend_from_slice(hi);
        self.rs.extend_from_slice(row_scale);
        self.elements.push((kind, self.evars.len(), vars.len(), r0, nr));
        self.evars.extend_from_slice(vars);
        r0
    }
    /// Add an objective element.
    pub fn objective(&mut self, kind: Kind, vars: &[usize]) {
        self.elements.push((kind, self.evars.len(), vars.len(), 0, 0));
        self.evars.extend_from_slice(vars);
    }
    /// Finish: compute sparsity structures.
    pub fn build(self, obj_scale: f64) -> ElementNlp {
        let mut hmap = PairMap::default();
        let (mut jr, mut jc, mut hr, mut hc) = (vec![], vec![], vec![], vec![]);
        let mut elements = Vec::with_capacity(self.elements.len());
        let mut kinds: Vec<Kind> = vec![];
        let (mut evars, mut ejv, mut pairs, mut jslot) = (vec![], vec![], vec![], vec![]);
        let row_scale = self.rs;
        assert_eq!(row_scale.len(), self.gl.len(), "one scale per row");
        let all_vars = self.evars;
        let input_b: Vec<Option<Vec<f64>>> = self.models.iter().map(|md| input_matrix(md, self.h)).collect();
        // which state derivatives of a step can be nonzero (closed-form models)
        let dropping = self.drop_zero_pairs || self.drop_zero_entries;
        let patterns: Vec<Option<(Vec<bool>, Vec<bool>)>> = self
            .models
            .iter()
            .map(|md| if dropping { md.state_patterns(self.h) } else { None })
            .collect();
        // The local structure of an element (which of its Jacobian entries are in the pattern,
        // its nonlinear variables, its Hessian pairs) depends on its kind and size only: worked
        // out once per distinct (kind, variables, rows) and reused by every step.
        struct Shape {
            key: (usize, usize, usize),
            hvars: Vec<usize>,
            jmask: Vec<bool>,
            // (a, b, evaluated, w v pair), in pattern order
            pairs: Vec<(usize, usize, bool, bool)>,
        }
        let mut shapes: Vec<Shape> = vec![];
        for (kind, v0, nv, row0, nrows) in self.elements {
            let vars = &all_vars[v0..v0 + nv];
            assert!(vars.len() <= MAXV && nrows <= MAXR, "element too large");
            // one entry per distinct kind (a few per plant): the elements of a kind share it
            let found = kinds.iter().enumerate().rev().take(64).find(|(_, k)| **k == kind);
            let ki = match found.map(|(i, _)| i) {
                Some(i) => i,
                None => {
                    kinds.push(kind);
                    kinds.len() - 1
                }
            };
            let kind = &kinds[ki];
            let key = (ki, nv, nrows);
            let si = match shapes.iter().rposition(|sh| sh.key == key) {
                Some(si) => si,
                None => {
                    let (hvars, jmask, pairs) = element_shape(
                        &self.models,
                        (self.drop_zero_entries, self.drop_zero_pairs),
                        kind,
                        (nv, nrows),
                        &input_b,
                        &patterns,
                    );
                    shapes.push(Shape {
                        key,
                        hvars,
                        jmask,
                        pairs,
                    });
                    shapes.len() - 1
                }
            };
            let sh = &shapes[si];
            let js0 = jslot.len();
            for r in 0..nrows {
                for (k, &v) in vars.iter().enumerate() {
                    if sh.jmask[r * nv + k] {
                        jslot.push(jr.len() as u32);
                        jr.push(row0 + r);
                        jc.push(v);
                    } else {
                        jslot.push(NO_SLOT);
                    }
                }
            }
            let p0 = pairs.len();
            for &(a, b, eval, wv) in &sh.pairs {
                let (ga, gb) = (vars[a], vars[b]);
                let key = (ga.max(gb), ga.min(gb));
                let next = hr.len();
                let slot = *hmap.entry(key).or_insert_with(|| {
                    hr.push(key.0);
                    hc.push(key.1);
                    next
                });
                if eval {
                    pairs.push(Pair {
                        a: a as u8,
                        b: b as u8,
                        wv,
                        slot: slot as u32,
                    });
                }
            }
            elements.push(Element {
                kind: ki as u32,
                row0,
                nrows: nrows as u8,
                nv: vars.len() as u8,
                nj: sh.hvars.len() as u8,
                objective: kind.is_objective(),
                v0: evars.len() as u32,
                j0: ejv.len() as u32,
                js0: js0 as u32,
                p0: p0 as u32,
                np: (pairs.len() - p0) as u32,
            });
            evars.extend(vars.iter().map(|&v| v as u32));
            ejv.extend(sh.hvars.iter().map(|&k| k as u8));
        }
        assert!(
            jslot.len() < u32::MAX as usize && hr.len() < u32::MAX as usize,
            "NLP too large for 32-bit element indices"
        );
        let objective = elements.iter().filter(|e| e.objective).cloned().collect();
        ElementNlp {
            models: self.models,
            h: self.h,
            scale: self.scale,
            xl: self.xl,
            xu: self.xu,
            gl: self.gl,
            gu: self.gu,
            elements,
            objective,
            kinds,
            vars: evars,
            jvars: ejv,
            jslot,
            pairs,
            row_scale,
            obj_scale,
            jac_rows: jr,
            jac_cols: jc,
            hess_rows: hr,
            hess_cols: hc,
            jac_const: None,
            jac_const_finite: false,
            xs: Vec::new(),
            xs_reusable: false,
            ipopt_new_x: None,
            closed_form: true,
            on_iter: None,
            convexify_on_inertia: false,
            convexified_at: None,
            input_b,
            halves: None,
            halves_tried: false,
            split_callbacks: true,
            reuse_kept_jacobian: true,
        }
    }
}

impl ElementNlp {
    /// Work the first Jacobian evaluation would do once, done now: the constant columns (the
    /// variables that enter linearly; their values do not depend on the point, so they are
    /// evaluated at 0) and the split of the callbacks in halves. For an NLP built ahead of its
    /// solve on the helper thread (the fixed schedule's).
    pub fn prepare(&mut self) {
        self.ensure_halves();
        if self.jac_const.is_none() {
            let x = vec![0.0; self.scale.len()];
            let mut c = vec![0.0; crate::ipopt::Nlp::jac_nnz(self)];
            self.constant_columns(&x, &mut c);
        }
    }

    /// The constant Jacobian columns at the physical point `x` into `c` (zeros elsewhere), kept
    /// for the next evaluations when finite (a NaN start is evaluated again).
    fn constant_columns(&mut self, x: &[f64], c: &mut [f64]) {
        c.fill(0.0);
        self.jac_columns::<false>(x, c);
        if c.iter().all(|a| a.is_finite()) {
            self.jac_const = Some(c.to_vec());
            self.jac_const_finite = true;
        }
    }

    /// Scaled vector from physical values.
    pub fn to_scaled(&self, x: &[f64]) -> Vec<f64> {
        x.iter().zip(&self.scale).map(|(a, s)| a / s).collect()
    }
    /// Physical vector from scaled values.
    pub fn to_physical(&self, x: &[f64]) -> Vec<f64> {
        x.iter().zip(&self.scale).map(|(a, s)| a * s).collect()
    }
    /// What element `e` computes.
    pub fn kind(&self, e: &Element) -> &Kind {
        &self.kinds[e.kind as usize]
    }
    /// Global variable indices of element `e` (local order).
    fn evars(&self, e: &Element) -> &[u32] {
        &self.vars[e.v0 as usize..e.v0 as usize + e.nv as usize]
    }
    /// Physical local values of element `e` at the physical point `xs` into `y`; returns how
    /// many.
    fn local(&self, e: &Element, xs: &[f64], y: &mut [f64]) -> usize {
        for (k, &v) in self.evars(e).iter().enumerate() {
            y[k] = xs[v as usize];
        }
        e.nv as usize
    }
    /// The physical point x_i scale_i of Ipopt's scaled x, taken out of `self.xs` (put it back
    /// with [`ElementNlp::keep`] after the callback), and whether the callback came from Ipopt:
    /// each variable scaled once per callback, not once per element that reads it (the same
    /// product, so the same bits), and not at all when Ipopt said the point is the previous
    /// one ([`ipopt::Nlp::ipopt_point`]; counted, 76 of the paper satellites' 97 callbacks,
    /// 296 of the vehicles' 375, each a pass over three arrays of n values).
    fn physical(&mut self, x: &[f64]) -> (Vec<f64>, bool) {
        // Ipopt's word is used up here, whatever happens next
        let new_x = self.ipopt_new_x.take();
        let reusable = std::mem::take(&mut self.xs_reusable);
        let reuse = new_x == Some(false) && reusable;
        let mut xs = std::mem::take(&mut self.xs);
        if !reuse || xs.len() != x.len() {
            xs.clear();
            xs.extend(x.iter().zip(&self.scale).map(|(a, s)| a * s));
        }
        (xs, new_x.is_some())
    }
    /// Put back the point [`ElementNlp::physical`] took out, after a callback that ran through
    /// (reusable by the next one if this one came from Ipopt).
    fn keep(&mut self, xs: Vec<f64>, from_ipopt: bool) {
        self.xs = xs;
        self.xs_reusable = from_ipopt;
    }
    /// A callback `f` at the physical point of Ipopt's x: [`ElementNlp::physical`], then
    /// [`ElementNlp::keep`] (not reached when `f` panics, so nothing is reused after one).
    fn at_point<R>(&mut self, x: &[f64], f: impl FnOnce(&mut Self, &[f64]) -> R) -> R {
        let (xs, ipopt) = self.physical(x);
        let r = f(self, &xs);
        self.keep(xs, ipopt);
        r
    }
    /// Physical objective (unscaled) at physical point x.
    pub fn objective_physical(&self, xp: &[f64]) -> f64 {
        let mut s = 0.0;
        let mut out = [0.0; MAXR];
        for e in &self.objective {
            let y: Vec<f64> = self.evars(e).iter().map(|&v| xp[v as usize]).collect();
            self.kind(e).eval(&self.models, self.h, &y, &mut out);
            s += out[0];
        }
        s
    }
    /// The model of a dynamics element whose state derivatives are taken in closed form.
    fn closed_form_model(&self, e: &Element) -> Option<&Model> {
        match self.kind(e) {
            Kind::Dynamics { plant, .. } if self.closed_form => Some(&self.models[*plant]),
            _ => None,
        }
    }
    /// The Jacobian columns of the nonlinear local variables at the physical point x into `v`
    /// (`NONLINEAR`: each of their entries assigned, see [`Sink::assign`]; returns whether one
    /// is not finite), or those of the others (the constant columns) added to `v`.
    fn jac_columns<const NONLINEAR: bool>(&self, x: &[f64], v: &mut [f64]) -> bool {
        let (vp, len) = (v.as_mut_ptr(), v.len());
        match &self.halves {
            Some(h) => {
                let (a, b) = self.elements.split_at(h.m);
                let (mut s0, mut s1) = (Sink::to(vp, len), Sink::to(vp, len));
                crate::par::join(
                    || self.jac_columns_in::<NONLINEAR>(a, x, &mut s0),
                    || self.jac_columns_in::<NONLINEAR>(b, x, &mut s1),
                );
                s0.bad || s1.bad
            }
            None => {
                let mut s = Sink::to(vp, len);
                self.jac_columns_in::<NONLINEAR>(&self.elements, x, &mut s);
                s.bad
            }
        }
    }
    /// [`ElementNlp::jac_columns`] of the elements `els`.
    fn jac_columns_in<const NONLINEAR: bool>(&self, els: &[Element], x: &[f64], v: &mut Sink) {
        let mut y = [0.0; MAXV];
        let mut cols = [0usize; MAXV];
        let mut jx = [0.0; MAXR * MAXR];
        let mut yd = [Dual64::from_re(0.0); MAXV];
        let mut out = [Dual64::from_re(0.0); MAXR];
        let mut bad = false;
        for e in els.iter().filter(|e| !e.objective) {
            let nv = e.nv as usize;
            let jvars = &self.jvars[e.j0 as usize..e.j0 as usize + e.nj as usize];
            if NONLINEAR && let Some(b) = self.closed_dynamics_columns(e, jvars, x, &mut y, &mut jx, v) {
                bad |= b;
                continue;
            }
            let nc = if NONLINEAR {
                for (c, &k) in cols.iter_mut().zip(jvars) {
                    *c = k as usize;
                }
                jvars.len()
            } else {
                let mut n = 0;
                for k in (0..nv).filter(|&k| !jvars.contains(&(k as u8))) {
                    cols[n] = k;
                    n += 1;
                }
                n
            };
            if nc == 0 {
                continue;
            }
            self.local(e, x, &mut y);
            let ev = self.evars(e);
            let rs = &self.row_scale[e.row0..e.row0 + e.nrows as usize];
            let js = &self.jslot[e.js0 as usize..e.js0 as usize + e.nrows as usize * nv];
            // adds d to entry (r, k), which is in the pattern unless the formulation fixes it at 0
            let mut add = |r: usize, k: usize, d: f64| {
                let s = js[r * nv + k];
                if s != NO_SLOT {
                    if NONLINEAR {
                        bad |= !d.is_finite();
                        v.assign(s as usize, d);
                    } else {
                        v.add(s as usize, d);
                    }
                }
            };
            let mut nc = nc;
            if let Some(md) = self.closed_form_model(e) {
                // state columns in closed form: d(x_{t+1} - f)/dx = -df/dx (the nonlinear ones
                // at every call, the linear ones once, in the constant pass)
                let nx = md.nx();
                if md.state_jacobian(self.h, &y[..nx], &mut jx) {
                    for &k in cols[..nc].iter().filter(|&&k| k < nx) {
                        let sk = self.scale[ev[k] as usize];
                        for r in 0..nx {
                            add(r, k, -(jx[r * nx + k] * sk * rs[r]));
                        }
                    }
                    nc = retain(&mut cols[..nc], |k| k >= nx);
                }
            }
            if let (
                true,
                true,
                Kind::Dynamics {
                    plant,
                    ctrl: CtrlMap::Relaxed,
                },
            ) = (NONLINEAR, self.closed_form, self.kind(e))
                && let Some(bm) = self.input_b[*plant].as_deref()
            {
                // relaxed control columns in closed form: u = w v enters as B u, so
                // d(x_{t+1} - f)/dv_k = -B_k w and d/dw = -B v
                let md = &self.models[*plant];
                let (nx, nu) = (md.nx(), md.nu());
                for &k in cols[..nc].iter().filter(|&&k| (nx..=nx + nu).contains(&k)) {
                    let sk = self.scale[ev[k] as usize];
                    for r in 0..nx {
                        let d = relaxed_input_derivative(bm, (nx, nu), &y[..nv], r, k);
                        add(r, k, -(d * sk * rs[r]));
                    }
                }
                nc = retain(&mut cols[..nc], |k| !(nx..=nx + nu).contains(&k));
            }
            if let (false, true, Kind::Dynamics { plant, ctrl }) = (NONLINEAR, self.closed_form, self.kind(e))
                && let Some(bm) = self.input_b[*plant].as_deref()
            {
                // the constant columns of a step: d(x_{t+1} - f)/dx_{t+1} = I and, for a direct
                // control, d/du_k = -B_k
                let md = &self.models[*plant];
                let (nx, nu) = (md.nx(), md.nu());
                let next = nx + nu + usize::from(*ctrl == CtrlMap::Relaxed);
                for &k in &cols[..nc] {
                    let sk = self.scale[ev[k] as usize];
                    if k >= next {
                        let r = k - next;
                        add(r, k, sk * rs[r]);
                    } else if *ctrl == CtrlMap::Direct && k >= nx {
                        for r in 0..nx {
                            add(r, k, -(bm[r * nu + (k - nx)] * sk * rs[r]));
                        }
                    }
                }
                let direct = *ctrl == CtrlMap::Direct;
                nc = retain(&mut cols[..nc], |k| k < nx || (!direct && k < next));
            }
            if nc == 0 {
                continue;
            }
            for j in 0..nv {
                yd[j] = Dual64::from_re(y[j]);
            }
            let kind = self.kind(e);
            for &k in &cols[..nc] {
                yd[k].eps = self.scale[ev[k] as usize];
                kind.eval(&self.models, self.h, &yd[..nv], &mut out);
                yd[k].eps = 0.0;
                for r in 0..e.nrows as usize {
                    add(r, k, out[r].eps * rs[r]);
                }
            }
        }
        v.bad |= bad;
    }
    /// The nonlinear Jacobian columns of a dynamics element when the closed forms cover all of
    /// them (the states through [`Model::state_jacobian`], a relaxed control's v and w through
    /// B), in one pass over them: the same values as the general path of
    /// [`ElementNlp::jac_columns_in`], without its column lists; whether one of them is not
    /// finite. None (nothing added) when they do not.
    fn closed_dynamics_columns(
        &self,
        e: &Element,
        jvars: &[u8],
        x: &[f64],
        y: &mut [f64; MAXV],
        jx: &mut [f64; MAXR * MAXR],
        v: &mut Sink,
    ) -> Option<bool> {
        let (true, Kind::Dynamics { plant, ctrl }) = (self.closed_form, self.kind(e)) else {
            return None;
        };
        let md = &self.models[*plant];
        let (nx, nu) = (md.nx(), md.nu());
        let b = match ctrl {
            CtrlMap::Relaxed => self.input_b[*plant].as_deref(),
            _ => None,
        };
        let covered = |k: usize| k < nx || (b.is_some() && k <= nx + nu);
        if !jvars.iter().all(|&k| covered(k as usize)) {
            return None;
        }
        self.local(e, x, y);
        if !md.state_jacobian(self.h, &y[..nx], jx) {
            return None;
        }
        let mut bad = false;
        let nv = e.nv as usize;
        let ev = self.evars(e);
        let rs = &self.row_scale[e.row0..e.row0 + nx];
        let js = &self.jslot[e.js0 as usize..e.js0 as usize + nx * nv];
        for &k in jvars {
            let k = k as usize;
            let sk = self.scale[ev[k] as usize];
            for r in 0..nx {
                let s = js[r * nv + k];
                if s == NO_SLOT {
                    continue;
                }
                let d = match b {
                    _ if k < nx => jx[r * nx + k],
                    Some(bm) => relaxed_input_derivative(bm, (nx, nu), &y[..nv], r, k),
                    None => unreachable!("covered: a control column only with B"),
                };
                let d = -(d * sk * rs[r]);
                bad |= !d.is_finite();
                v.assign(s as usize, d);
            }
        }
        Some(bad)
    }
    /// The Jacobian's pattern (rows, cols), borrowed: [`ipopt::Nlp::jac_structure`] without the
    /// `Cow`, for a caller that evaluates the values first.
    pub fn jac_triplets(&self) -> (&[usize], &[usize]) {
        (&self.jac_rows, &self.jac_cols)
    }
}

impl ElementNlp {
    // The callbacks at the physical point xs (x_i scale_i of Ipopt's x, see
    // [`ElementNlp::physical`]).

    fn f_at(&mut self, x: &[f64]) -> f64 {
        let mut s = 0.0;
        let mut y = [0.0; MAXV];
        let mut out = [0.0; MAXR];
        for e in &self.objective {
            let nv = self.local(e, x, &mut y);
            self.kind(e).eval(&self.models, self.h, &y[..nv], &mut out);
            s += out[0];
        }
        s * self.obj_scale
    }
    fn grad_f_at(&mut self, x: &[f64], g: &mut [f64]) {
        g.iter_mut().for_each(|v| *v = 0.0);
        let mut y = [0.0; MAXV];
        let mut yd = [Dual64::from_re(0.0); MAXV];
        let mut out = [Dual64::from_re(0.0); MAXR];
        let mut dy = [0.0; MAXV];
        for e in &self.objective {
            let nv = self.local(e, x, &mut y);
            let (kind, ev) = (self.kind(e), self.evars(e));
            if self.closed_form && closed_gradient(kind, &y[..nv], &mut dy) {
                // dy[k] is the derivative in physical units
                for (k, &gv) in ev.iter().enumerate() {
                    g[gv as usize] += dy[k] * self.scale[gv as usize] * self.obj_scale;
                }
                continue;
            }
            for j in 0..nv {
                yd[j] = Dual64::from_re(y[j]);
            }
            for (k, &gv) in ev.iter().enumerate() {
                yd[k].eps = self.scale[gv as usize];
                kind.eval(&self.models, self.h, &yd[..nv], &mut out);
                yd[k].eps = 0.0;
                g[gv as usize] += out[0].eps * self.obj_scale;
            }
        }
    }
    fn g_at(&mut self, x: &[f64], g: &mut [f64]) {
        self.ensure_halves();
        let (gp, len) = (g.as_mut_ptr(), g.len());
        let this = &*self;
        match &this.halves {
            Some(h) => {
                let (a, b) = this.elements.split_at(h.m);
                let (mut s0, mut s1) = (Sink::to(gp, len), Sink::to(gp, len));
                crate::par::join(|| this.g_in(a, x, &mut s0), || this.g_in(b, x, &mut s1));
            }
            None => this.g_in(&this.elements, x, &mut Sink::to(gp, len)),
        }
    }
    /// The Jacobian at the physical point x into `v`; whether its values are all finite.
    /// `kept`: `v` holds the values of the previous call, and the constant columns are left as
    /// they are (see [`ipopt::Nlp::jac_values_kept`]).
    fn jac_values_at(&mut self, x: &[f64], v: &mut [f64], kept: bool) -> bool {
        // Columns of variables that enter linearly are constant (a dynamics row
        // x_{t+1,r} - f_r in x_{t+1}, controls through a constant input matrix, sums):
        // written once into an array that does not hold them yet (into Ipopt's own, once per
        // solve: measured at N = 1,170, leaving out the copy and a check of the whole array
        // took this callback from 118-124 to 102 us a call, passes bound by memory traffic);
        // only the nonlinear columns are evaluated at each call. The constants are copied from
        // the NLP's own array where one was made ahead ([`ElementNlp::prepare`], the fixed
        // schedule's), else evaluated into Ipopt's: keeping a copy at the first call cost the
        // relaxation's first call 200-320 us at N = 1,170 (the copy's 59 fresh pages on this
        // VM). They are checked finite once, then only the nonlinear values are.
        self.ensure_halves();
        let fresh = !kept;
        let copy = self.jac_const.as_deref().filter(|_| fresh);
        let check = fresh && copy.is_none() && !self.jac_const_finite;
        // one part's constants (copied or evaluated, into its slots `r`) if `v` lacks them,
        // then its nonlinear columns; whether a value is not finite
        let part = |els: &[Element], r: std::ops::Range<usize>, mut sink: Sink| {
            assert!(r.end <= sink.len && copy.is_none_or(|c| c.len() == sink.len));
            // SAFETY (all three blocks): in bounds; where two parts run at once their ranges
            // are disjoint and each writes only its own slots (the Halves invariant)
            if fresh {
                match copy {
                    Some(c) => unsafe {
                        std::ptr::copy_nonoverlapping(c.as_ptr().add(r.start), sink.v.add(r.start), r.len())
                    },
                    None => {
                        unsafe { std::ptr::write_bytes(sink.v.add(r.start), 0, r.len()) };
                        self.jac_columns_in::<false>(els, x, &mut sink);
                    }
                }
            }
            let bad_const =
                check && !ipopt::all_finite(unsafe { std::slice::from_raw_parts(sink.v.add(r.start), r.len()) });
            self.jac_columns_in::<true>(els, x, &mut sink);
            sink.bad || bad_const
        };
        let (vp, len) = (v.as_mut_ptr(), v.len());
        let bad = match &self.halves {
            Some(Halves { m, jcut: Some(cut), .. }) => {
                let (a, b) = self.elements.split_at(*m);
                let (s0, s1) = (Sink::to(vp, len), Sink::to(vp, len));
                let (bad0, bad1) = crate::par::join(|| part(a, 0..*cut, s0), || part(b, *cut..len, s1));
                bad0 || bad1
            }
            // one part (halves whose slots interleave, which the builder's numbering never
            // gives, take this way too)
            _ => part(&self.elements, 0..len, Sink::to(vp, len)),
        };
        if check && !bad {
            self.jac_const_finite = true;
        }
        !bad
    }
    fn hess_values_at(&mut self, x: &[f64], sigma: f64, lambda: &[f64], v: &mut [f64]) {
        v.iter_mut().for_each(|a| *a = 0.0);
        self.ensure_halves();
        let (vp, len) = (v.as_mut_ptr(), v.len());
        let sink = |shared| Sink {
            shared,
            ..Sink::to(vp, len)
        };
        let this = &*self;
        match &this.halves {
            Some(h) => {
                let (a, b) = this.elements.split_at(h.m);
                let mut later = Vec::new();
                let (mut s0, mut s1) = (sink(None), sink(Some((&h.shared[..], &mut later))));
                crate::par::join(
                    || this.hess_in(a, x, sigma, lambda, &mut s0),
                    || this.hess_in(b, x, sigma, lambda, &mut s1),
                );
                // the second half's terms on shared slots, in its order, after the first's
                for (slot, d) in later {
                    v[slot as usize] += d;
                }
            }
            None => this.hess_in(&this.elements, x, sigma, lambda, &mut sink(None)),
        }
    }
}

impl ipopt::Nlp for ElementNlp {
    fn n(&self) -> usize {
        self.scale.len()
    }
    fn m(&self) -> usize {
        self.gl.len()
    }
    fn var_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        let f = |b: &[f64]| {
            b.iter()
                .zip(&self.scale)
                .map(|(v, s)| if v.is_finite() { v / s } else { v.signum() * 1e20 })
                .collect()
        };
        (f(&self.xl), f(&self.xu))
    }
    fn con_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        let f = |b: &[f64]| {
            b.iter()
                .map(|v| if v.is_finite() { *v } else { v.signum() * 1e20 })
                .collect()
        };
        (f(&self.gl), f(&self.gu))
    }
    fn jac_structure(&self) -> ipopt::Pattern<'_> {
        (Cow::Borrowed(&self.jac_rows), Cow::Borrowed(&self.jac_cols))
    }
    fn hess_structure(&self) -> ipopt::Pattern<'_> {
        (Cow::Borrowed(&self.hess_rows), Cow::Borrowed(&self.hess_cols))
    }
    fn jac_nnz(&self) -> usize {
        self.jac_rows.len()
    }
    fn hess_nnz(&self) -> usize {
        self.hess_rows.len()
    }
    fn f(&mut self, x: &[f64]) -> f64 {
        self.at_point(x, |nlp, xs| nlp.f_at(xs))
    }
    fn grad_f(&mut self, x: &[f64], g: &mut [f64]) {
        self.at_point(x, |nlp, xs| nlp.grad_f_at(xs, g))
    }
    fn g(&mut self, x: &[f64], g: &mut [f64]) {
        self.at_point(x, |nlp, xs| nlp.g_at(xs, g))
    }
    fn jac_values(&mut self, x: &[f64], v: &mut [f64]) {
        self.jac_values_kept(x, v, false);
    }
    fn jac_values_kept(&mut self, x: &[f64], v: &mut [f64], kept: bool) -> bool {
        let kept = kept && self.reuse_kept_jacobian;
        self.at_point(x, |nlp, xs| nlp.jac_values_at(xs, v, kept))
    }
    fn hess_values(&mut self, x: &[f64], sigma: f64, lambda: &[f64], v: &mut [f64]) {
        self.at_point(x, |nlp, xs| nlp.hess_values_at(xs, sigma, lambda, v))
    }
    fn ipopt_point(&mut self, new_x: bool) {
        self.ipopt_new_x = Some(new_x);
    }
    fn intermediate(&mut self, info: &ipopt::IterInfo) -> bool {
        if self.convexify_on_inertia && self.convexified_at.is_none() && info.regularization > 0.0 {
            self.convexified_at = Some(info.iter.max(0) as usize);
        }
        match self.on_iter.as_mut() {
            Some(f) => f(info),
            None => true,
        }
    }
}

impl ElementNlp {
    /// Where the callbacks cut the elements in two, once worked out (None: one part).
    pub fn halves_at(&self) -> Option<usize> {
        self.halves.as_ref().map(|h| h.m)
    }
    /// Work out [`Halves`] once (the pattern is fixed from the first evaluation on).
    fn ensure_halves(&mut self) {
        if self.halves_tried || !self.split_callbacks || self.elements.len() < HALVES_MIN_ELEMENTS {
            return;
        }
        self.halves_tried = true;
        let m = self.elements.len() / 2;
        let mut first = vec![false; self.hess_rows.len()];
        for e in &self.elements[..m] {
            for p in &self.pairs[e.p0 as usize..(e.p0 + e.np) as usize] {
                first[p.slot as usize] = true;
            }
        }
        let mut shared = vec![false; self.hess_rows.len()];
        for e in &self.elements[m..] {
            for p in &self.pairs[e.p0 as usize..(e.p0 + e.np) as usize] {
                shared[p.slot as usize] = first[p.slot as usize];
            }
        }
        // Jacobian slots and constraint rows are never shared (each row is one element's):
        // checked, since the halves write them unsynchronized. The builder numbers both element
        // by element, so the first half's all come before the second's: their ranges settle
        // it; only where they overlap is every row and slot checked
        let nr = self.gl.len();
        let span = |els: &[Element]| {
            let (mut rows, mut slots) = ((usize::MAX, 0), (usize::MAX, 0));
            for e in els.iter().filter(|e| !e.objective) {
                if e.nrows > 0 {
                    rows = (rows.0.min(e.row0), rows.1.max(e.row0 + e.nrows as usize));
                }
                let js = &self.jslot[e.js0 as usize..e.js0 as usize + e.nrows as usize * e.nv as usize];
                for &s in js.iter().filter(|&&s| s != NO_SLOT) {
                    slots = (slots.0.min(s as usize), slots.1.max(s as usize + 1));
                }
            }
            (rows, slots)
        };
        let ((r0, s0), (r1, s1)) = (span(&self.elements[..m]), span(&self.elements[m..]));
        let jcut = (s0.1 <= s1.0 && s1.0 <= self.jac_rows.len()).then_some(s1.0);
        if !(r0.1 <= r1.0 && jcut.is_some()) {
            // owner of each constraint row (first) and Jacobian slot (after them)
            let mut owner = vec![u8::MAX; nr + self.jac_rows.len()];
            for (half, els) in [&self.elements[..m], &self.elements[m..]].into_iter().enumerate() {
                for e in els.iter().filter(|e| !e.objective) {
                    let js = &self.jslot[e.js0 as usize..e.js0 as usize + e.nrows as usize * e.nv as usize];
                    let rows = e.row0..e.row0 + e.nrows as usize;
                    for i in rows.chain(js.iter().filter(|&&s| s != NO_SLOT).map(|&s| nr + s as usize)) {
                        if owner[i] != u8::MAX && owner[i] != half as u8 {
                            return;
                        }
                        owner[i] = half as u8;
                    }
                }
            }
        }
        self.halves = Some(Halves { m, shared, jcut });
    }
    /// The constraint rows of the elements `els` (each row is one element's).
    fn g_in(&self, els: &[Element], x: &[f64], g: &mut Sink) {
        let mut y = [0.0; MAXV];
        let mut out = [0.0; MAXR];
        for e in els.iter().filter(|e| !e.objective) {
            let nv = self.local(e, x, &mut y);
            self.kind(e).eval(&self.models, self.h, &y[..nv], &mut out);
            let nr = e.nrows as usize;
            for r in 0..nr {
                g.set(e.row0 + r, out[r] * self.row_scale[e.row0 + r]);
            }
        }
    }
    /// The Hessian terms of the elements `els`.
    fn hess_in(&self, els: &[Element], x: &[f64], sigma: f64, lambda: &[f64], v: &mut Sink) {
        let mut y = [0.0; MAXV];
        // after the switch the w v pairs are left out (see `convexify_on_inertia`)
        let convex = self.convexified_at.is_some();
        // work arrays set up once per call, not per element (their clearing was a third of
        // this callback's instructions)
        let mut wbuf = [0.0; MAXR];
        let mut hx = [0.0; MAXR * MAXR];
        let mut yd = [HyperDual64::from_re(0.0); MAXV];
        let mut out = [HyperDual64::from_re(0.0); MAXR];
        for e in els {
            if e.np == 0 {
                continue;
            }
            let weights = if e.objective {
                wbuf[0] = sigma * self.obj_scale;
                &wbuf[..1]
            } else {
                let nr = e.nrows as usize;
                for r in 0..nr {
                    wbuf[r] = lambda[e.row0 + r] * self.row_scale[e.row0 + r];
                }
                &wbuf[..nr]
            };
            if weights.iter().all(|w| *w == 0.0) {
                continue;
            }
            let nv = self.local(e, x, &mut y);
            let (kind, ev) = (self.kind(e), self.evars(e));
            let sc = |k: usize| self.scale[ev[k] as usize];
            let nxc = match self.closed_form_model(e) {
                Some(md) if md.state_hessian(self.h, &y[..md.nx()], weights, &mut hx) => md.nx(),
                _ => 0,
            };
            let b_in = match kind {
                Kind::Dynamics {
                    plant,
                    ctrl: CtrlMap::Relaxed,
                } if self.closed_form => self.input_b[*plant].as_deref(),
                _ => None,
            };
            // hyper-duals set up at the first pair no closed form covers
            let mut yd_ready = false;
            for p in &self.pairs[e.p0 as usize..(e.p0 + e.np) as usize] {
                if convex && p.wv {
                    continue;
                }
                let (a, b, slot) = (p.a as usize, p.b as usize, p.slot as usize);
                let sab = sc(a) * sc(b);
                if a < nxc && b < nxc {
                    // closed form: d2 (x_{t+1} - f) = -d2 f (x - a and x + -a are the same sum)
                    v.add(slot, -(hx[a * nxc + b] * sab));
                    continue;
                }
                if self.closed_form
                    && let Some(d2) = closed_pair(kind, &self.models, b_in, &y[..nv], weights, a, b)
                {
                    v.add(slot, d2 * sab);
                    continue;
                }
                if !yd_ready {
                    for j in 0..nv {
                        yd[j] = HyperDual64::from_re(y[j]);
                    }
                    yd_ready = true;
                }
                yd[a].eps1 = sc(a);
                yd[b].eps2 = sc(b);
                kind.eval(&self.models, self.h, &yd[..nv], &mut out);
                yd[a].eps1 = 0.0;
                yd[b].eps2 = 0.0;
                let mut s = 0.0;
                for (r, w) in weights.iter().enumerate() {
                    s += w * out[r].eps1eps2;
                }
                v.add(slot, s);
            }
        }
    }
}
