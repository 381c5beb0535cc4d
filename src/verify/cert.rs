//! Optimality certificates by multiplier reconstruction.
//!
//! Given the primal trajectory, every first-order condition is linear in the multipliers, so
//! reconstructing them is a sign-constrained least-squares problem (a convex QP), solved
//! here with Ipopt itself. The conditions are those of the discrete PMP written in the NLP's
//! coordinates: stationarity of the Lagrangian L = J + sum_t <xi_t, x_{t+1} - f> + (group
//! rows) + bound terms with respect to every free variable. Per variable kind that is:
//! - group coordinates of g_t, t = 1..N: the group adjoint recursion (MP-ii, theta/rho);
//! - Euclidean states x_t, t = 1..N-1: the xi recursion with the state-constraint covectors
//!   mu (MP-ii, MP-v, MP-vi: mu = 0 where the bound is inactive, sign-constrained where active);
//!   at t = N where the final state is free: transversality (MP-iii);
//! - controls: the gradient condition over the support cone (MP-iv): equality inside the set,
//!   sign-constrained at an active bound;
//! - (certificate A) z_t: chi constant in time (Remark rem:ChiEvo).
//!
//! Certificate A (Theorem 1, normal, nu = -1): every control free in U*, with the paper's
//! z term <chi, z(U_t)> (physical controls). Certificate C (schedule-conditioned DMP,
//! thm:DMP with the schedule fixed): the active plant's control at each step; inactive
//! plants' controls fixed at 0; at idle steps every plant's control (zero is the apex of
//! every axis of the star, so the gradient must vanish for each plant).
//! Certificate B (abnormal, nu = 0) is met by chi = (c, c) on every feasible multiplexed
//! trajectory; it is evaluated directly and proves nothing.

use crate::ipopt::{self, Nlp, OptValue, Pattern};
use crate::mux::build::{Built, Formulation, build};
use crate::ocp::Kind;
use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use crate::verify::primal::Where;
use serde::Serialize;
use std::borrow::Cow;

/// A variable within this distance of a bound (scaled units, relative to the bound) may carry
/// a sign-constrained multiplier for it (epsilon-active set): interior-point solutions stop
/// a little inside their active bounds.
pub const ACTIVE_TOL: f64 = 1e-5;

/// What a variable of the NLP is.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Tag {
    Group { plant: usize, t: usize, k: usize },
    Euclid { plant: usize, t: usize, k: usize },
    Control { plant: usize, t: usize, k: usize },
    Z { t: usize, k: usize },
}

/// Residual of one condition family.
#[derive(Debug, Clone, Serialize)]
pub struct CondResidual {
    /// Condition (paper's label).
    pub condition: String,
    /// Number of scalar equations/inequalities.
    pub rows: usize,
    /// Largest absolute residual (scaled NLP units).
    pub max_abs: f64,
    /// Largest residual relative to the size of its terms.
    pub max_rel: f64,
    /// Where the largest absolute residual is (rows are in the scaled NLP, so comparable).
    pub worst: Where,
    /// Where the largest relative residual is.
    pub worst_rel: Where,
}

/// One certificate.
#[derive(Debug, Clone, Serialize)]
pub struct Certificate {
    /// A, B or C.
    pub name: String,
    /// What it is.
    pub description: String,
    /// Whether every condition holds to `tol` (relative).
    pub holds: bool,
    /// Tolerance used.
    pub tol: f64,
    /// Largest relative residual over all conditions.
    pub max_rel: f64,
    /// Per condition.
    pub conditions: Vec<CondResidual>,
    /// Where the largest absolute residual over all conditions is.
    pub worst: Where,
    /// Status of the least-squares solve.
    pub lsq_status: String,
    /// chi (certificate A).
    pub chi: Option<[f64; 2]>,
    /// What the user should conclude.
    pub meaning: String,
}

/// Reconstructed multipliers of certificate C, physical units.
#[derive(Debug, Clone)]
pub struct Adjoints {
    /// theta[i][t] in g_i*, t = 0..N-1.
    pub theta: Vec<Vec<Vec<f64>>>,
    /// xi[i][t], t = 0..N-1 (multiplier of x_{t+1} = f(x_t, u_t)).
    pub xi: Vec<Vec<Vec<f64>>>,
    /// mu[i][t] per Euclidean component (paper's sign: <= 0), t = 0..N (0 at t = 0).
    pub mu: Vec<Vec<Vec<f64>>>,
    /// Multipliers of every NLP state row (group coordinates too), for switching gains.
    pub lambda: Vec<Vec<Vec<f64>>>,
}

fn tags(ens: &Ensemble, b: &Built) -> Vec<Tag> {
    let mut v = vec![Tag::Z { t: 0, k: 0 }; b.nlp.scale.len()];
    for (i, p) in ens.plants.iter().enumerate() {
        let eo = p.model.euclid_offset();
        for t in 0..=ens.n {
            for k in 0..p.model.nx() {
                v[b.xi[i][t] + k] = if k < eo {
                    Tag::Group { plant: i, t, k }
                } else {
                    Tag::Euclid { plant: i, t, k }
                };
            }
            if t < ens.n {
                for k in 0..p.model.nu() {
                    v[b.ci[i][t] + k] = Tag::Control { plant: i, t, k };
                }
            }
        }
    }
    for (t, &z) in b.zi.iter().enumerate() {
        v[z] = Tag::Z { t, k: 0 };
        v[z + 1] = Tag::Z { t, k: 1 };
    }
    v
}

/// Rotate, xor and multiply per word (the scheme of rustc's FxHash) for the normal matrix's
/// (row, column) keys: std's SipHash, made to resist keys chosen against it, was 4-5% of a
/// verification at N = 10,000 (`perf record`); the map only finds an entry's index, so the
/// hash never changes a result. At N = 10,000 certificate A 209-220 -> 189-197 ms, C 95-107
/// -> 83-84 ms (three alternating runs).
#[derive(Default)]
struct PairHasher(u64);

impl std::hash::Hasher for PairHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.write_u64(b as u64);
        }
    }
    fn write_u64(&mut self, n: u64) {
        self.0 = (self.0.rotate_left(5) ^ n).wrapping_mul(0x517c_c1b7_2722_0a95);
    }
    fn write_usize(&mut self, n: usize) {
        self.write_u64(n as u64);
    }
    fn finish(&self) -> u64 {
        self.0
    }
}

/// The least-squares problem min 1/2 |E y - rhs|^2 + eps/2 |y|^2 over the multipliers y,
/// with bounds on y (signs of bound and inequality multipliers). E is stored by rows (one row
/// per free primal variable); the Hessian E^T E + eps I is constant and assembled once.
struct Lsq {
    ny: usize,
    rhs: Vec<f64>,
    ptr: Vec<usize>,
    ent: Vec<(usize, f64)>,
    ylo: Vec<f64>,
    yhi: Vec<f64>,
    eps: f64,
    hrow: Vec<usize>,
    hcol: Vec<usize>,
    hval: Vec<f64>,
}

impl Lsq {
    fn new(ny: usize, rows: Vec<Vec<(usize, f64)>>, rhs: Vec<f64>, ylo: Vec<f64>, yhi: Vec<f64>, eps: f64) -> Lsq {
        let mut ptr = vec![0];
        let mut ent = vec![];
        for r in rows {
            ent.extend(r);
            ptr.push(ent.len());
        }
        // E^T E + eps I, lower triangle
        let mut map: std::collections::HashMap<(usize, usize), usize, std::hash::BuildHasherDefault<PairHasher>> =
            Default::default();
        let (mut hrow, mut hcol, mut hval) = (vec![], vec![], vec![]);
        for j in 0..ny {
            map.insert((j, j), hrow.len());
            hrow.push(j);
            hcol.push(j);
            hval.push(eps);
        }
        for q in 0..ptr.len() - 1 {
            let row = &ent[ptr[q]..ptr[q + 1]];
            for &(a, va) in row {
                for &(b, vb) in row {
                    if a >= b {
                        let k = *map.entry((a, b)).or_insert_with(|| {
                            hrow.push(a);
                            hcol.push(b);
                            hval.push(0.0);
                            hrow.len() - 1
                        });
                        hval[k] += va * vb;
                    }
                }
            }
        }
        Lsq {
            ny,
            rhs,
            ptr,
            ent,
            ylo,
            yhi,
            eps,
            hrow,
            hcol,
            hval,
        }
    }
    fn nrows(&self) -> usize {
        self.ptr.len() - 1
    }
    fn row(&self, q: usize) -> &[(usize, f64)] {
        &self.ent[self.ptr[q]..self.ptr[q + 1]]
    }
    fn residual(&self, y: &[f64], q: usize) -> f64 {
        self.row(q).iter().map(|(j, a)| a * y[*j]).sum::<f64>() - self.rhs[q]
    }
}

impl Nlp for Lsq {
    fn n(&self) -> usize {
        self.ny
    }
    fn m(&self) -> usize {
        0
    }
    fn var_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (self.ylo.clone(), self.yhi.clone())
    }
    fn con_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![], vec![])
    }
    fn jac_structure(&self) -> Pattern<'_> {
        (Cow::Borrowed(&[]), Cow::Borrowed(&[]))
    }
    fn hess_structure(&self) -> Pattern<'_> {
        (Cow::Borrowed(&self.hrow), Cow::Borrowed(&self.hcol))
    }
    fn f(&mut self, y: &[f64]) -> f64 {
        let r: f64 = (0..self.nrows()).map(|q| self.residual(y, q).powi(2)).sum();
        0.5 * r + 0.5 * self.eps * y.iter().map(|v| v * v).sum::<f64>()
    }
    fn grad_f(&mut self, y: &[f64], g: &mut [f64]) {
        for (k, v) in g.iter_mut().enumerate() {
            *v = self.eps * y[k];
        }
        for q in 0..self.nrows() {
            let r = self.residual(y, q);
            for &(j, a) in self.row(q) {
                g[j] += a * r;
            }
        }
    }
    fn g(&mut self, _y: &[f64], _g: &mut [f64]) {}
    fn jac_values(&mut self, _y: &[f64], _v: &mut [f64]) {}
    fn hess_values(&mut self, _y: &[f64], sigma: f64, _l: &[f64], v: &mut [f64]) {
        for (k, x) in v.iter_mut().enumerate() {
            *x = sigma * self.hval[k];
        }
    }
}

/// Tikhonov weight of the multiplier least squares: none. A term eps |y|^2 biases the
/// multipliers, and the bias grows with the conditioning of the adjoint chain, i.e. with N
/// (satellite pair, N = 100,000: eps = 1e-12 left a relative residual of 1.2e-3 at a one-step
/// activation and failed a converged solution; 1e-15 left 1.2e-6; 0 leaves 4e-10). Ipopt
/// regularizes a singular E^T E inside its step computation, which does not bias the result.
const LSQ_TIKHONOV: f64 = 0.0;

/// Which certificate to reconstruct.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Which {
    /// Theorem 1, normal case.
    A,
    /// Schedule-conditioned DMP.
    C,
}

/// Reconstruct the multipliers for certificate A or C and report the residuals.
pub fn certificate(ens: &Ensemble, traj: &Trajectory, which: Which, tol: f64) -> (Certificate, Option<Adjoints>) {
    let mask = traj.schedule();
    let form = match which {
        Which::A => Formulation::ZState,
        Which::C => Formulation::Schedule(mask.clone()),
    };
    let mut b = build(ens, &form);
    if which == Which::A {
        // the paper's z on physical controls
        for k in b.nlp.kinds.iter_mut() {
            if let Kind::ZState { umax, .. } = k {
                umax.iter_mut().for_each(|v| *v = 1.0);
            }
        }
    }
    let mut start = traj.clone();
    start.w = None;
    let mut xp = b.pack(ens, &start);
    // pack clamps to bounds; keep the trajectory's own values for the checks
    for (i, p) in ens.plants.iter().enumerate() {
        for t in 0..=ens.n {
            xp[b.xi[i][t]..b.xi[i][t] + p.model.nx()].copy_from_slice(&traj.x[i][t]);
            if t < ens.n {
                xp[b.ci[i][t]..b.ci[i][t] + p.model.nu()].copy_from_slice(&traj.u[i][t]);
            }
        }
    }
    if which == Which::A {
        for (t, z) in crate::verify::primal::z_path(ens, traj).iter().enumerate() {
            xp[b.zi[t]] = z[0];
            xp[b.zi[t] + 1] = z[1];
        }
    }
    let x = b.nlp.to_scaled(&xp);
    let n = x.len();
    let m = b.nlp.m();
    let mut grad = vec![0.0; n];
    b.nlp.grad_f(&x, &mut grad);
    let mut jv = vec![0.0; b.nlp.jac_nnz()];
    b.nlp.jac_values(&x, &mut jv);
    let (jr, jc) = b.nlp.jac_triplets();
    let mut cols: Vec<Vec<(usize, f64)>> = vec![vec![]; n];
    for k in 0..jr.len() {
        cols[jc[k]].push((jr[k], jv[k]));
    }
    let tg = tags(ens, &b);
    let (xl, xu) = b.nlp.var_bounds();
    let idle: Vec<bool> = mask.iter().map(|r| r.iter().all(|a| !a)).collect();
    // choose the rows (free variables) and bound multipliers
    let mut rows = vec![];
    let mut rhs = vec![];
    let mut row_var = vec![];
    // constraint multipliers: free for equalities; for inequality rows (norm bounds) >= 0
    // where the row is at its upper bound (Ipopt's sign convention), fixed at 0 elsewhere
    let mut ylo = vec![-1e20; m];
    let mut yhi = vec![1e20; m];
    {
        let (gl, gu) = b.nlp.con_bounds();
        let mut gv = vec![0.0; m];
        b.nlp.g(&x, &mut gv);
        for r in 0..m {
            if gl[r] < gu[r] {
                let at_hi = gu[r] < 1e19 && (gv[r] - gu[r]).abs() <= ACTIVE_TOL * gu[r].abs().max(1.0);
                let at_lo = gl[r] > -1e19 && (gv[r] - gl[r]).abs() <= ACTIVE_TOL * gl[r].abs().max(1.0);
                ylo[r] = if at_lo { -1e20 } else { 0.0 };
                yhi[r] = if at_hi { 1e20 } else { 0.0 };
            }
        }
    }
    let mut bmult: Vec<(usize, f64)> = vec![]; // (var, sign)
    for k in 0..n {
        let included = match tg[k] {
            Tag::Control { plant, t, .. } => which == Which::A || mask[t][plant] || idle[t],
            Tag::Z { t, .. } => t > 0 && t < ens.n,
            _ => xl[k] < xu[k],
        };
        if !included {
            continue;
        }
        let mut row: Vec<(usize, f64)> = cols[k].clone();
        // bounds of the variable as the certificate sees them
        let (lo, hi) = match tg[k] {
            Tag::Control { plant, k: c, .. } => {
                let p = &ens.plants[plant];
                (p.ulo[c] / b.nlp.scale[k], p.uhi[c] / b.nlp.scale[k])
            }
            _ => (xl[k], xu[k]),
        };
        let act = |bd: f64| bd.abs() < 1e19 && (x[k] - bd).abs() <= ACTIVE_TOL * bd.abs().max(1.0);
        if act(lo) {
            row.push((m + bmult.len(), -1.0));
            bmult.push((k, -1.0));
            ylo.push(0.0);
            yhi.push(1e20);
        }
        if act(hi) {
            row.push((m + bmult.len(), 1.0));
            bmult.push((k, 1.0));
            ylo.push(0.0);
            yhi.push(1e20);
        }
        rows.push(row);
        rhs.push(-grad[k]);
        row_var.push(k);
    }
    let ny = m + bmult.len();
    let mut lsq = Lsq::new(ny, rows, rhs, ylo, yhi, LSQ_TIKHONOV);
    let y0 = vec![0.0; ny];
    let opts = vec![
        ("tol".to_string(), OptValue::Num(1e-14)),
        ("hessian_constant".into(), OptValue::Str("yes".into())),
        ("max_iter".into(), OptValue::Int(500)),
        ("mu_strategy".into(), OptValue::Str("adaptive".into())),
        // certificate A's fit: where no normal multipliers fit (the usual case at a multiplexed
        // solution, its residual staying O(1)) Ipopt's error sits below `acceptable_tol` from
        // the first iteration and 1e-14 is never reached; 15 acceptable iterations in a row
        // (Ipopt's default) changed nothing the report shows: 36-run sweep (shipped scenarios,
        // templates with 2-8 plants, fleets, N = 10,000), every residual of A the same to 5
        // significant digits and chi to 6 (one run: chi's 6th), certificate C (the verdict) left at
        // the default (not one bit of it moved); verification 6.35 -> 4.63 s summed over the
        // sweep, paper satellites 53 -> 30 ms, the pair at N = 10,000 0.58 -> 0.33 s
        (
            "acceptable_iter".into(),
            OptValue::Int(if which == Which::A { 3 } else { 15 }),
        ),
        // the scenario's linear solver: a PASS never depends on it (the residuals are
        // recomputed from the multipliers found, however they were found). Measured: the same
        // certificate C residuals with both (paper satellites 2.9e-10 / 3.5e-10, vehicles and
        // rigid bodies equal to 4 digits, satellite pair N = 100,000 7.807e-10 with both), the
        // fit 1.3-2x faster with ldl (N = 100,000: 31.1 -> 17.9 s)
        if ens.solver.uses_ldl(ens.plants.len()) {
            ("linear_solver".into(), OptValue::Str(ipopt::LDL.into()))
        } else {
            ("mumps_pivot_order".into(), OptValue::Int(7))
        },
    ];
    let sol = ipopt::solve(&mut lsq, &y0, &opts, &ipopt::LogTarget::default());
    let (status, y) = match sol {
        Ok(s) => (s.code.name(), s.x),
        Err(e) => (e.to_string(), vec![0.0; ny]),
    };
    // residuals per condition family
    let mut fam: Vec<(String, Vec<(f64, f64, usize)>)> = vec![];
    let label = |k: usize| -> String {
        match tg[k] {
            Tag::Group { .. } => "MP-ii group adjoint (theta, rho)".into(),
            Tag::Euclid { t, .. } if t == ens.n => "MP-iii transversality (free final state)".into(),
            Tag::Euclid { .. } => "MP-ii Euclidean adjoint (xi) with MP-v/vi (mu)".into(),
            Tag::Control { .. } => "MP-iv gradient over the support cone".into(),
            Tag::Z { .. } => "chi constant (rem:ChiEvo)".into(),
        }
    };
    let mut terms_max: f64 = 0.0;
    let mut per_row = vec![];
    for (q, &k) in row_var.iter().enumerate() {
        let r = lsq.residual(&y, q);
        let terms = grad[k].abs() + lsq.row(q).iter().map(|(j, a)| (a * y[*j]).abs()).sum::<f64>();
        terms_max = terms_max.max(terms);
        per_row.push((r, terms, k));
    }
    let floor = terms_max * 1e-6 + 1e-300;
    for (r, terms, k) in per_row {
        let l = label(k);
        match fam.iter_mut().find(|f| f.0 == l) {
            Some(f) => f.1.push((r, terms, k)),
            None => fam.push((l, vec![(r, terms, k)])),
        }
    }
    let mut conds = vec![];
    let mut max_rel: f64 = 0.0;
    let mut worst_abs = (0.0f64, row_var.first().copied().unwrap_or(0));
    for (l, v) in fam {
        let mut ma: f64 = 0.0;
        let mut mr: f64 = 0.0;
        let (mut wk, mut wr) = (v[0].2, v[0].2);
        for (r, terms, k) in &v {
            if r.abs() > ma || (r.is_nan() && !ma.is_nan()) {
                ma = r.abs();
                wk = *k;
            }
            let rel = r.abs() / terms.max(floor);
            if rel > mr || (rel.is_nan() && !mr.is_nan()) {
                mr = rel;
                wr = *k;
            }
        }
        max_rel = max_rel.max(mr);
        if ma > worst_abs.0 {
            worst_abs = (ma, wk);
        }
        conds.push(CondResidual {
            condition: l,
            rows: v.len(),
            max_abs: ma,
            max_rel: mr,
            worst: where_of(ens, tg[wk]),
            worst_rel: where_of(ens, tg[wr]),
        });
    }
    // the residuals are recomputed from the multipliers found, so any Ipopt exit that returned
    // an iterate is usable (a least-squares solve often ends "search direction too small")
    let solved = matches!(
        status.as_str(),
        "SolveSucceeded" | "SolvedToAcceptableLevel" | "SearchDirectionBecomesTooSmall" | "MaximumIterationsExceeded"
    );
    let holds = solved && max_rel <= tol;
    let os = b.nlp.obj_scale;
    let chi = (which == Which::A).then(|| {
        // z rows have row scale 1 and z scale 1: chi = lambda / obj_scale (row of step 0)
        let r0 = b
            .nlp
            .elements
            .iter()
            .find(|e| matches!(b.nlp.kind(e), Kind::ZState { .. }))
            .map(|e| e.row0)
            .unwrap_or(0);
        [y[r0] / os, y[r0 + 1] / os]
    });
    let (name, description, meaning) = match which {
        Which::A => (
            "A",
            "Theorem 1 / Corollary 1, normal case (nu = -1): all controls over U*, chi constant",
            if holds {
                "normal multipliers exist: the trajectory satisfies the paper's main result non-vacuously"
            } else {
                "no normal multipliers fit: Theorem 1 holds here only through the vacuous abnormal case (B); this is expected at good multiplexed solutions (a schedule cannot change under small perturbations) and is not a defect"
            },
        ),
        Which::C => (
            "C",
            "schedule-conditioned discrete PMP (thm:DMP with the schedule fixed; idle steps need a vanishing gradient for every plant)",
            if holds {
                "first-order optimal for its schedule: a local optimum of the multiplexed problem up to switching (see the switching gains)"
            } else {
                "NOT first-order optimal for its own schedule: some step can be improved by a small change of its controls (see `worst`)"
            },
        ),
    };
    let cert = Certificate {
        name: name.into(),
        description: description.into(),
        holds,
        tol,
        max_rel,
        conditions: conds,
        worst: if row_var.is_empty() {
            Where::default()
        } else {
            where_of(ens, tg[worst_abs.1])
        },
        lsq_status: status,
        chi,
        meaning: meaning.into(),
    };
    let adj = (which == Which::C).then(|| adjoints(ens, traj, &b, &y, &bmult));
    (cert, adj)
}

fn where_of(ens: &Ensemble, t: Tag) -> Where {
    match t {
        Tag::Group { plant, t, k } | Tag::Euclid { plant, t, k } => Where {
            step: t,
            plant: ens.plants[plant].name.clone(),
            component: ens.plants[plant].model.state_names()[k].clone(),
        },
        Tag::Control { plant, t, k } => Where {
            step: t,
            plant: ens.plants[plant].name.clone(),
            component: ens.plants[plant].model.control_names()[k].clone(),
        },
        Tag::Z { t, k } => Where {
            step: t,
            plant: String::new(),
            component: format!("z{}", k + 1),
        },
    }
}

/// Physical multipliers: xi from the dynamics rows, theta = dexp(phi_t)^T mu_t with mu_t the
/// left-trivialized covector of the group rows (phi_t = log(g_t^{-1} g_{t+1})), mu from the
/// bound multipliers (paper's sign convention, c = (x^2 - x_max^2)/2).
fn adjoints(ens: &Ensemble, traj: &Trajectory, b: &Built, y: &[f64], bmult: &[(usize, f64)]) -> Adjoints {
    let os = b.nlp.obj_scale;
    let mut theta = vec![];
    let mut xi = vec![];
    let mut mu = vec![];
    let mut lambda = vec![];
    let mut bm = std::collections::HashMap::new();
    for (q, (k, sgn)) in bmult.iter().enumerate() {
        *bm.entry(*k).or_insert(0.0) += sgn * y[b.nlp.m() + q];
    }
    for (i, p) in ens.plants.iter().enumerate() {
        let s = crate::mux::build::state_scale(p);
        let eo = p.model.euclid_offset();
        let nx = p.model.nx();
        let mut th_i = vec![];
        let mut xi_i = vec![];
        let mut lam_i = vec![];
        for t in 0..ens.n {
            let lam: Vec<f64> = (0..nx).map(|k| y[b.dyn_row[i][t] + k] / s[k] / os).collect();
            xi_i.push(lam[eo..].to_vec());
            lam_i.push(lam.clone());
            let xn = &traj.x[i][t + 1];
            th_i.push(theta_of(&p.model, &traj.x[i][t], xn, &lam));
        }
        let mut mu_i = vec![];
        for t in 0..=ens.n {
            mu_i.push(
                (eo..nx)
                    .map(|k| {
                        let v = b.xi[i][t] + k;
                        let zz = bm.get(&v).copied().unwrap_or(0.0) / s[k] / os;
                        let xv = traj.x[i][t][k];
                        if zz != 0.0 && xv != 0.0 { -zz / xv } else { 0.0 }
                    })
                    .collect(),
            );
        }
        theta.push(th_i);
        xi.push(xi_i);
        mu.push(mu_i);
        lambda.push(lam_i);
    }
    Adjoints { theta, xi, mu, lambda }
}

/// theta_t = dexp(phi_t)^T mu_t: mu_t is the left-trivialized covector of the group rows
/// (<lambda, d g_{t+1}> for d g_{t+1} = g_{t+1} eta^), phi_t = log(g_t^{-1} g_{t+1}).
fn theta_of(md: &crate::plant::Model, x: &[f64], xn: &[f64], lam: &[f64]) -> Vec<f64> {
    use crate::lie::{LieGroup, Se2, So3};
    use crate::plant::GroupKind;
    use nalgebra::{DMatrix, DVector, Matrix3};
    match md.group() {
        GroupKind::Trivial => vec![],
        GroupKind::So2 => vec![lam[0] * -xn[1] + lam[1] * xn[0]],
        GroupKind::Se2 => {
            let (c, sn) = (xn[0], xn[1]);
            let mu = DVector::from_vec(vec![
                lam[0] * -sn + lam[1] * c,
                c * lam[2] + sn * lam[3],
                -sn * lam[2] + c * lam[3],
            ]);
            let g = |x: &[f64]| DMatrix::from_row_slice(3, 3, &[x[0], -x[1], x[2], x[1], x[0], x[3], 0.0, 0.0, 1.0]);
            let phi = Se2::log(&(Se2::inverse(&g(x)) * g(xn)));
            (Se2::dexp(&phi).transpose() * mu).as_slice().to_vec()
        }
        GroupKind::So3 => {
            let r1 = Matrix3::from_row_slice(&xn[..9]);
            let l = Matrix3::from_row_slice(&lam[..9]);
            let mut mu = DVector::zeros(3);
            for k in 0..3 {
                let mut e = nalgebra::Vector3::zeros();
                e[k] = 1.0;
                let eh = Matrix3::new(0.0, -e[2], e[1], e[2], 0.0, -e[0], -e[1], e[0], 0.0);
                mu[k] = (l.component_mul(&(r1 * eh))).sum();
            }
            let r0 = Matrix3::from_row_slice(&x[..9]);
            let rel = r0.transpose() * r1;
            let phi = So3::log(&DMatrix::from_iterator(3, 3, rel.iter().copied()));
            (So3::dexp(&phi).transpose() * mu).as_slice().to_vec()
        }
    }
}

/// Certificate B: max over steps of |D_u <chi, z(U_t)>| for chi = (1, 1)/sqrt 2, nu = 0 and
/// every other multiplier zero. It vanishes on every multiplexed trajectory.
pub fn certificate_b(ens: &Ensemble, traj: &Trajectory) -> Certificate {
    use num_dual::Dual64;
    let nus: Vec<usize> = ens.plants.iter().map(|p| p.model.nu()).collect();
    let mut worst: f64 = 0.0;
    let mut ws = 0;
    for t in 0..ens.n {
        let us: Vec<f64> = (0..ens.plants.len())
            .flat_map(|i| traj.u[i][t].iter().copied())
            .collect();
        for k in 0..us.len() {
            let mut ud: Vec<Dual64> = us.iter().map(|v| Dual64::from_re(*v)).collect();
            ud[k].eps = 1.0;
            let z = crate::ocp::z_map(&ud, &nus, ens.m);
            let g = (z[0].eps + z[1].eps) / std::f64::consts::SQRT_2;
            if g.abs() > worst {
                worst = g.abs();
                ws = t;
            }
        }
    }
    Certificate {
        name: "B".into(),
        description: "Theorem 1, abnormal case (nu = 0) with chi = (1, 1)/sqrt(2), all other multipliers zero".into(),
        holds: worst <= 1e-9,
        tol: 1e-9,
        max_rel: worst,
        conditions: vec![CondResidual {
            condition: "MP-iv: |D_u <chi, z(U_t)>|".into(),
            rows: ens.n,
            max_abs: worst,
            max_rel: worst,
            worst: Where {
                step: ws,
                plant: String::new(),
                component: String::new(),
            },
            worst_rel: Where {
                step: ws,
                plant: String::new(),
                component: String::new(),
            },
        }],
        worst: Where {
            step: ws,
            plant: String::new(),
            component: String::new(),
        },
        lsq_status: "closed form".into(),
        chi: Some([std::f64::consts::FRAC_1_SQRT_2; 2]),
        meaning:
            "met by EVERY feasible multiplexed trajectory (paper-notes item 1): it proves nothing about optimality"
                .into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A consistent least-squares system shaped like an adjoint chain (y_q - y_{q+1} = 1, y_0 = 0,
    /// so y_q = -q): the reconstruction must fit it exactly however long the chain is. A
    /// Tikhonov term in the objective fails this (residuals grow with the chain's length).
    #[test]
    fn least_squares_fits_a_long_chain_without_bias() {
        let n = 20_000;
        let mut rows = vec![vec![(0, 1.0)]];
        let mut rhs = vec![0.0];
        for q in 0..n - 1 {
            rows.push(vec![(q, 1.0), (q + 1, -1.0)]);
            rhs.push(1.0);
        }
        let mut lsq = Lsq::new(n, rows, rhs, vec![-1e20; n], vec![1e20; n], LSQ_TIKHONOV);
        let opts = vec![
            ("tol".to_string(), OptValue::Num(1e-14)),
            ("hessian_constant".into(), OptValue::Str("yes".into())),
        ];
        let sol = ipopt::solve(&mut lsq, &vec![0.0; n], &opts, &ipopt::LogTarget::default()).unwrap();
        let worst = (0..lsq.nrows())
            .map(|q| lsq.residual(&sol.x, q).abs())
            .fold(0.0, f64::max);
        assert!(worst <= 1e-9, "largest residual {worst}");
        assert!((sol.x[n - 1] + (n - 1) as f64).abs() <= 1e-6 * n as f64);
    }
}
