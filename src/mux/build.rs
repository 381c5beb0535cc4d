//! Variable layout and NLP assembly for every formulation, starting points from the boundary
//! conditions, and extraction of the trajectory from Ipopt's solution.
//!
//! Layout per step t = 0..N: [x_{1,t}, ..., x_{M,t}, z_t (zstate only)], then for t < N the
//! control blocks [c_{1,t}, ..., c_{M,t}]: c = u (zstate, schedule, mpcc) or c = (v, w) (relax).

use crate::ocp::{Builder, CtrlMap, ElementNlp, Kind};
use crate::plant::Model;
use crate::scenario::Ensemble;
use crate::traj::Trajectory;

/// Which NLP to build.
#[derive(Debug, Clone, PartialEq)]
pub enum Formulation {
    /// The paper's NLP (ProbFormulation_new): z_{t+1} = z_t + z(U_t), z_0 = z_N = 0.
    ZState,
    /// Partial outer convexification with w in [0, 1], sum_i w_{i,t} <= m.
    Relax,
    /// Fixed schedule mask[t][i]: inactive controls fixed at 0.
    Schedule(Vec<Vec<bool>>),
    /// Pairwise complementarity |u_i|^2 |u_j|^2 <= eps (scaled controls).
    Mpcc(f64),
}

/// An assembled NLP with its layout.
pub struct Built {
    /// The NLP.
    pub nlp: ElementNlp,
    /// xi[i][t]: first variable of plant i's state at step t.
    pub xi: Vec<Vec<usize>>,
    /// ci[i][t]: first variable of plant i's control block at step t.
    pub ci: Vec<Vec<usize>>,
    /// zi[t]: first z variable at step t (zstate only).
    pub zi: Vec<usize>,
    /// Control map.
    pub ctrl: CtrlMap,
    /// First constraint row of plant i's dynamics at step t.
    pub dyn_row: Vec<Vec<usize>>,
}

const INF: f64 = f64::INFINITY;

/// Up to this many plants the `ldl` pattern also leaves out the Jacobian's fixed zeros (see
/// [`build`]).
pub const DROP_ZERO_ENTRIES_MAX_PLANTS: usize = 4;

/// All k-subsets of 0..n in lexicographic order.
pub fn subsets(n: usize, k: usize) -> Vec<Vec<usize>> {
    let mut out = vec![];
    if k == 0 || k > n {
        return out;
    }
    let mut idx: Vec<usize> = (0..k).collect();
    loop {
        out.push(idx.clone());
        let mut j = k;
        while j > 0 && idx[j - 1] == n - k + j - 1 {
            j -= 1;
        }
        if j == 0 {
            return out;
        }
        idx[j - 1] += 1;
        for l in j..k {
            idx[l] = idx[l - 1] + 1;
        }
    }
}

/// State scales of a plant: 1 for group coordinates, the bound (or 1) for Euclidean ones.
pub fn state_scale(p: &crate::scenario::Plant) -> Vec<f64> {
    let nx = p.model.nx();
    (0..nx)
        .map(|k| {
            let b = p.xlo[k].abs().max(p.xhi[k].abs());
            if k >= p.model.euclid_offset() && b.is_finite() && b > 0.0 {
                b
            } else {
                1.0
            }
        })
        .collect()
}

/// Assemble the NLP for `form`.
pub fn build(ens: &Ensemble, form: &Formulation) -> Built {
    let models: Vec<Model> = ens.plants.iter().map(|p| p.model.clone()).collect();
    let mut b = Builder::new(models, ens.h);
    let nn = ens.n;
    let mm = ens.plants.len();
    let ctrl = if *form == Formulation::Relax {
        CtrlMap::Relaxed
    } else {
        CtrlMap::Direct
    };
    let mut xi = vec![vec![0; nn + 1]; mm];
    let mut ci = vec![vec![0; nn]; mm];
    let mut zi = vec![];
    let sscale: Vec<Vec<f64>> = ens.plants.iter().map(state_scale).collect();
    // the final state's bounds: fixed Euclidean components, else the state bounds
    let final_bounds: Vec<(Vec<f64>, Vec<f64>)> = ens
        .plants
        .iter()
        .map(|p| {
            (0..p.model.nx())
                .map(|k| {
                    let group = k < p.model.euclid_offset();
                    if !group && !p.xf[k].is_nan() {
                        (p.xf[k], p.xf[k])
                    } else {
                        (p.xlo[k], p.xhi[k])
                    }
                })
                .unzip()
        })
        .collect();
    // work buffers reused from step to step (no allocation per step)
    let (mut lo, mut hi, mut sc, mut vars) = (vec![], vec![], vec![], vec![]);
    for t in 0..=nn {
        for (i, p) in ens.plants.iter().enumerate() {
            let (lo, hi): (&[f64], &[f64]) = if t == 0 {
                (&p.x0, &p.x0)
            } else if t == nn {
                (&final_bounds[i].0, &final_bounds[i].1)
            } else {
                (&p.xlo, &p.xhi)
            };
            xi[i][t] = b.vars(&sscale[i], lo, hi);
        }
        if *form == Formulation::ZState {
            let fixed = t == 0 || t == nn;
            let (lo, hi) = if fixed { (0.0, 0.0) } else { (-INF, INF) };
            zi.push(b.vars(&[1.0, 1.0], &[lo, lo], &[hi, hi]));
        }
        if t < nn {
            for (i, p) in ens.plants.iter().enumerate() {
                lo.clear();
                hi.clear();
                sc.clear();
                lo.extend_from_slice(&p.ulo);
                hi.extend_from_slice(&p.uhi);
                sc.extend(p.uscale());
                if ctrl == CtrlMap::Relaxed {
                    sc.push(1.0);
                    lo.push(0.0);
                    hi.push(1.0);
                }
                ci[i][t] = b.vars(&sc, &lo, &hi);
            }
        }
    }
    // constraints, in time order
    let mut dyn_row = vec![vec![0; nn]; mm];
    let dyn_scale: Vec<Vec<f64>> = sscale.iter().map(|ss| ss.iter().map(|s| 1.0 / s).collect()).collect();
    let zeros = vec![0.0; ens.plants.iter().map(|p| p.model.nx()).max().unwrap_or(0)];
    for t in 0..nn {
        for (i, p) in ens.plants.iter().enumerate() {
            let nx = p.model.nx();
            let nc = p.model.nu() + (ctrl == CtrlMap::Relaxed) as usize;
            vars.clear();
            vars.extend(xi[i][t]..xi[i][t] + nx);
            vars.extend(ci[i][t]..ci[i][t] + nc);
            vars.extend(xi[i][t + 1]..xi[i][t + 1] + nx);
            dyn_row[i][t] = b.constraint(
                Kind::Dynamics { plant: i, ctrl },
                &vars,
                &dyn_scale[i],
                &zeros[..nx],
                &zeros[..nx],
            );
            vars.clear();
            vars.extend(ci[i][t]..ci[i][t] + p.model.nu());
            if ctrl == CtrlMap::Relaxed {
                vars.push(ci[i][t] + p.model.nu());
            }
            b.objective(
                Kind::Cost {
                    weights: p.r.clone(),
                    ctrl,
                },
                &vars,
            );
            let eo = p.model.euclid_offset();
            if p.q.iter().any(|q| *q != 0.0) {
                vars.clear();
                vars.extend(xi[i][t] + eo..xi[i][t] + nx);
                b.objective(Kind::StateCost { q: p.q.clone() }, &vars);
            }
            if let Some(r) = p.control_ball {
                // |u|_2 <= r (relaxed: |v|_2 <= r, the compact set v lives in)
                vars.clear();
                vars.extend(ci[i][t]..ci[i][t] + p.model.nu());
                b.constraint(Kind::NormBound, &vars, &[1.0 / (r * r)], &[-INF], &[1.0]);
            }
            if t >= 1 {
                for (idx, mx) in &p.norm_bounds {
                    vars.clear();
                    vars.extend(idx.iter().map(|k| xi[i][t] + eo + k));
                    b.constraint(Kind::NormBound, &vars, &[1.0 / (mx * mx)], &[-INF], &[1.0]);
                }
            }
        }
        match form {
            Formulation::ZState => {
                let mut vars: Vec<usize> = vec![zi[t], zi[t] + 1];
                let mut nus = vec![];
                let mut umax = vec![];
                for (i, p) in ens.plants.iter().enumerate() {
                    vars.extend(ci[i][t]..ci[i][t] + p.model.nu());
                    nus.push(p.model.nu());
                    umax.extend(p.uscale());
                }
                vars.extend([zi[t + 1], zi[t + 1] + 1]);
                b.constraint(
                    Kind::ZState { nus, umax, m: ens.m },
                    &vars,
                    &[1.0, 1.0],
                    &[0.0, 0.0],
                    &[0.0, 0.0],
                );
            }
            Formulation::Relax => {
                vars.clear();
                vars.extend(ens.plants.iter().enumerate().map(|(i, p)| ci[i][t] + p.model.nu()));
                b.constraint(Kind::SumW, &vars, &[1.0], &[-INF], &[ens.m as f64]);
            }
            Formulation::Mpcc(eps) => {
                // every (m+1)-subset of plants: the product of their squared scaled norms
                for sub in subsets(mm, ens.m + 1) {
                    let mut vars = vec![];
                    let mut umax = vec![];
                    let mut sizes = vec![];
                    for &i in &sub {
                        let p = &ens.plants[i];
                        vars.extend(ci[i][t]..ci[i][t] + p.model.nu());
                        umax.extend(p.uscale());
                        sizes.push(p.model.nu());
                    }
                    // rows scaled by 1/eps: Ipopt's feasibility tolerance (1e-8) would
                    // otherwise accept any product below it
                    b.constraint(Kind::Subset { sizes, umax }, &vars, &[1.0 / *eps], &[-INF], &[1.0]);
                }
            }
            _ => {}
        }
    }
    for (i, p) in ens.plants.iter().enumerate() {
        if let Some(term) = &p.terminal {
            b.objective(
                Kind::TerminalCost {
                    plant: i,
                    terminal: term.clone(),
                },
                &(xi[i][nn]..xi[i][nn] + p.model.nx()).collect::<Vec<_>>(),
            );
        }
        if p.final_group_fixed() {
            let gd = p.model.group_dim();
            let ng = p.model.euclid_offset();
            let vars: Vec<usize> = (xi[i][nn]..xi[i][nn] + ng).collect();
            b.constraint(
                Kind::TerminalGroup {
                    plant: i,
                    target: p.xf[..ng].to_vec(),
                },
                &vars,
                &vec![1.0; gd],
                &vec![0.0; gd],
                &vec![0.0; gd],
            );
        }
    }
    let obj_scale = 1.0
        / ens
            .plants
            .iter()
            .map(|p| p.r.iter().zip(p.uscale()).map(|(r, u)| r * u * u).fold(0.0, f64::max))
            .fold(0.0, f64::max);
    // Our KKT solver profits from a sparser pattern, MUMPS' ordering did not (see
    // Builder::build). Measured, stored blocks of L (Ipopt's INFO(9)) for fleets of M = 2 ... 8
    // satellites: leaving out the zero Hessian pairs always helps (dense 66913 ... 445553,
    // without them 56938 ... 375972); leaving out the zero Jacobian entries as well helps up
    // to 4 plants (46888, 90009, 145005 for M = 2, 3, 4) and hurts from 5 on (AMD then orders
    // worse: 240577 against 216751 at M = 5, 529810 against 375972 at M = 8).
    let ldl = ens.solver.uses_ldl(ens.plants.len());
    b.drop_zero_pairs = ldl;
    b.drop_zero_entries = ldl && ens.plants.len() <= DROP_ZERO_ENTRIES_MAX_PLANTS;
    let nlp = b.build(obj_scale);
    let mut built = Built {
        nlp,
        xi,
        ci,
        zi,
        ctrl,
        dyn_row,
    };
    // a schedule fixes the controls of the plants it does not drive at 0: their bounds only
    if let Formulation::Schedule(mask) = form {
        built.set_schedule(ens, mask);
    }
    built
}

impl Built {
    /// The control bounds of the fixed schedule `mask` (a plant not driven at step t has its
    /// controls fixed at 0, the others get their plant's bounds): all a schedule changes in its
    /// NLP, so the NLP of one schedule becomes that of another (the pattern, scales and
    /// elements are the same). [`build`] sets them this way too.
    pub fn set_schedule(&mut self, ens: &Ensemble, mask: &[Vec<bool>]) {
        debug_assert_eq!(self.ctrl, CtrlMap::Direct);
        for (i, p) in ens.plants.iter().enumerate() {
            for (t, row) in mask.iter().enumerate().take(ens.n) {
                let c = self.ci[i][t];
                for k in 0..p.model.nu() {
                    let (lo, hi) = if row[i] { (p.ulo[k], p.uhi[k]) } else { (0.0, 0.0) };
                    self.nlp.xl[c + k] = lo;
                    self.nlp.xu[c + k] = hi;
                }
            }
        }
    }

    /// Physical variable vector from a trajectory (z recomputed from controls; relaxed
    /// blocks from `traj.w` when present, else w = m/M and v = u / w clipped).
    pub fn pack(&self, ens: &Ensemble, traj: &Trajectory) -> Vec<f64> {
        let mut x = vec![0.0; self.nlp.scale.len()];
        let mm = ens.plants.len();
        let mut z = [0.0, 0.0];
        for t in 0..=ens.n {
            for i in 0..mm {
                x[self.xi[i][t]..self.xi[i][t] + traj.x[i][t].len()].copy_from_slice(&traj.x[i][t]);
            }
            if !self.zi.is_empty() {
                x[self.zi[t]] = z[0];
                x[self.zi[t] + 1] = z[1];
            }
            if t < ens.n {
                let mut us = vec![];
                let mut nus = vec![];
                for (i, p) in ens.plants.iter().enumerate() {
                    let nu = p.model.nu();
                    let u = &traj.u[i][t];
                    let c = self.ci[i][t];
                    match self.ctrl {
                        CtrlMap::Direct => x[c..c + nu].copy_from_slice(u),
                        CtrlMap::Relaxed => {
                            let w = traj
                                .w
                                .as_ref()
                                .map(|w| w[i][t])
                                .unwrap_or(ens.m as f64 / mm as f64)
                                .clamp(0.0, 1.0);
                            for k in 0..nu {
                                x[c + k] = if w > 1e-12 {
                                    (u[k] / w).clamp(p.ulo[k], p.uhi[k])
                                } else {
                                    0.0
                                };
                            }
                            x[c + nu] = w;
                        }
                    }
                    us.extend(u.iter().zip(p.uscale()).map(|(a, s)| a / s));
                    nus.push(nu);
                }
                let dz = crate::ocp::z_map(&us, &nus, ens.m);
                z[0] += dz[0];
                z[1] += dz[1];
            }
        }
        // keep the start inside the bounds
        for k in 0..x.len() {
            x[k] = x[k].clamp(self.nlp.xl[k], self.nlp.xu[k]);
        }
        x
    }

    /// Trajectory from a physical variable vector.
    pub fn unpack(&self, ens: &Ensemble, x: &[f64]) -> Trajectory {
        let mm = ens.plants.len();
        let mut tx = vec![vec![]; mm];
        let mut tu = vec![vec![]; mm];
        let mut tw = vec![vec![]; mm];
        for (i, p) in ens.plants.iter().enumerate() {
            let nx = p.model.nx();
            let nu = p.model.nu();
            for t in 0..=ens.n {
                tx[i].push(x[self.xi[i][t]..self.xi[i][t] + nx].to_vec());
                if t < ens.n {
                    let c = self.ci[i][t];
                    match self.ctrl {
                        CtrlMap::Direct => tu[i].push(x[c..c + nu].to_vec()),
                        CtrlMap::Relaxed => {
                            let w = x[c + nu];
                            tu[i].push(x[c..c + nu].iter().map(|v| v * w).collect());
                            tw[i].push(w);
                        }
                    }
                }
            }
        }
        Trajectory {
            h: ens.h,
            x: tx,
            u: tu,
            w: (self.ctrl == CtrlMap::Relaxed).then_some(tw),
        }
    }
}

/// A starting point built from the boundary conditions: a desired Euclidean profile (linear
/// between the end values plus a sine bump sized to cover the group distance), tracked by
/// simulating the model forward with clipped controls; plants not in `mask` coast.
pub fn initial_guess(ens: &Ensemble, mask: Option<&[Vec<bool>]>) -> Trajectory {
    use crate::plant::GroupKind;
    let nn = ens.n;
    let h = ens.h;
    let mm = ens.plants.len();
    let mut tx = vec![vec![]; mm];
    let mut tu = vec![vec![]; mm];
    let bump = |t: usize| (std::f64::consts::PI * t as f64 / nn as f64).sin();
    let ssum: f64 = (0..nn).map(bump).sum::<f64>().max(1e-12);
    for (i, p) in ens.plants.iter().enumerate() {
        let md = &p.model;
        let eo = md.euclid_offset();
        let nx = md.nx();
        let ne = md.ne();
        // end values of the Euclidean part: fixed final, else terminal target, else initial
        let ef: Vec<f64> = (0..ne)
            .map(|k| {
                if !p.xf[eo + k].is_nan() {
                    p.xf[eo + k]
                } else if let Some(t) = p.terminal.as_ref().filter(|t| t.weights[k] > 0.0) {
                    t.target[k]
                } else {
                    p.x0[eo + k]
                }
            })
            .collect();
        let e0: Vec<f64> = p.x0[eo..].to_vec();
        let lerp = |k: usize, t: usize| e0[k] + (ef[k] - e0[k]) * t as f64 / nn as f64;
        // the group displacement to cover: rho = log(g_0^{-1} g_f)
        let gtarget: Option<Vec<f64>> = if p.final_group_fixed() {
            Some(p.xf[..eo].to_vec())
        } else {
            p.terminal
                .as_ref()
                .filter(|t| t.group_weight > 0.0)
                .map(|t| t.group_target.clone())
        };
        let mut rho = vec![0.0; md.group_dim()];
        if let Some(gt) = &gtarget {
            // log(g_0^{-1} g_f) = -log(g_f^{-1} g_0) for the rotation part
            md.group_error(&p.x0, gt, &mut rho);
            rho.iter_mut().for_each(|v| *v = -*v);
        }
        // bump amplitudes per Euclidean component (momentum covering the rotation)
        let mut amp = vec![0.0; ne];
        let sum_lerp = |k: usize| (0..nn).map(|t| lerp(k, t)).sum::<f64>();
        match md {
            Model::Satellite { inertia } | Model::UwVehicle { inertia, .. } => {
                amp[0] = (rho[0] * inertia / h - sum_lerp(0)) / ssum;
            }
            Model::RigidBody { inertia, .. } => {
                for k in 0..3 {
                    let jr: f64 = (0..3).map(|l| inertia[3 * k + l] * rho[l]).sum();
                    amp[k] = (jr / h - sum_lerp(k)) / ssum;
                }
            }
            Model::Linear { .. } => {}
        }
        // SE(2): a world-frame velocity profile that covers the position change
        let th0 = if eo >= 2 { p.x0[1].atan2(p.x0[0]) } else { 0.0 };
        let thf = th0 + rho.first().copied().unwrap_or(0.0);
        let world = |th: f64, v: &[f64]| [th.cos() * v[1] - th.sin() * v[2], th.sin() * v[1] + th.cos() * v[2]];
        let (vw0, vwf, a_v) = if md.group() == GroupKind::Se2 {
            let vw0 = world(th0, &e0);
            let vwf = world(thf, &ef);
            let dp = match &gtarget {
                Some(gt) => [gt[2] - p.x0[2], gt[3] - p.x0[3]],
                None => [0.0, 0.0],
            };
            let a_v = [0, 1].map(|d| {
                (dp[d] / h
                    - (0..nn)
                        .map(|t| vw0[d] + (vwf[d] - vw0[d]) * t as f64 / nn as f64)
                        .sum::<f64>())
                    / ssum
            });
            (vw0, vwf, a_v)
        } else {
            ([0.0; 2], [0.0; 2], [0.0; 2])
        };
        let mut x = p.x0.clone();
        for t in 0..=nn {
            tx[i].push(x.clone());
            if t == nn {
                break;
            }
            let tt = t + 1;
            let mut des: Vec<f64> = (0..ne).map(|k| lerp(k, tt) + amp[k] * bump(tt)).collect();
            if md.group() == GroupKind::Se2 {
                let fr = tt as f64 / nn as f64;
                let vw = [0, 1].map(|d| vw0[d] + (vwf[d] - vw0[d]) * fr + a_v[d] * bump(tt));
                let (c, s) = (x[0], x[1]);
                des[1] = c * vw[0] + s * vw[1];
                des[2] = -s * vw[0] + c * vw[1];
            }
            for k in 0..ne {
                let (lo, hi) = (p.xlo[eo + k], p.xhi[eo + k]);
                des[k] = des[k].clamp(
                    if lo.is_finite() { 0.98 * lo } else { lo },
                    if hi.is_finite() { 0.98 * hi } else { hi },
                );
            }
            let on = mask.map(|m| m[t][i]).unwrap_or(true);
            let nu = md.nu();
            let mut u = vec![0.0; nu];
            if on {
                // the controls enter affinely: least squares on the Euclidean rows, then clip
                let mut f0 = vec![0.0; nx];
                md.step(h, &x, &u, &mut f0);
                let mut bm = nalgebra::DMatrix::zeros(ne, nu);
                for k in 0..nu {
                    let mut e = vec![0.0; nu];
                    e[k] = 1.0;
                    let mut f1 = vec![0.0; nx];
                    md.step(h, &x, &e, &mut f1);
                    for r in 0..ne {
                        bm[(r, k)] = f1[eo + r] - f0[eo + r];
                    }
                }
                let rhs = nalgebra::DVector::from_iterator(ne, (0..ne).map(|r| des[r] - f0[eo + r]));
                if let Ok(sol) = bm.clone().svd(true, true).solve(&rhs, 1e-12) {
                    for k in 0..nu {
                        u[k] = sol[k].clamp(p.ulo[k], p.uhi[k]);
                    }
                }
            }
            let mut nxt = vec![0.0; nx];
            md.step(h, &x, &u, &mut nxt);
            tu[i].push(u);
            x = nxt;
        }
    }
    Trajectory {
        h,
        x: tx,
        u: tu,
        w: None,
    }
}

#[cfg(test)]
mod tests {
    //! Every derivative of every formulation against central finite differences, on both models.
    use super::*;
    use crate::ipopt::Nlp;
    use std::collections::HashMap;
    use std::path::Path;

    /// The small scenarios the derivative tests run on (every model kind), at N = 6.
    const SMALL: [&str; 4] = [
        "quick_satellites.toml",
        "quick_uw.toml",
        "two_rigid_bodies.toml",
        "two_linear_terminal.toml",
    ];
    fn small(name: &str) -> Ensemble {
        let mut ens = scen(name);
        ens.n = 6;
        ens
    }

    #[test]
    fn a_schedule_set_on_the_all_driven_nlp_is_the_nlp_built_for_it() {
        for name in SMALL {
            let ens = small(name);
            let mm = ens.plants.len();
            // plants driven in turn, one step with none, one with all
            let mut mask: Vec<Vec<bool>> = (0..ens.n).map(|t| (0..mm).map(|i| t % mm == i).collect()).collect();
            mask[1] = vec![false; mm];
            mask[2] = vec![true; mm];
            let direct = build(&ens, &Formulation::Schedule(mask.clone()));
            let mut b = build(&ens, &Formulation::Schedule(vec![vec![true; mm]; ens.n]));
            assert_ne!(b.nlp.var_bounds(), direct.nlp.var_bounds(), "{name}: the masks differ");
            b.set_schedule(&ens, &mask);
            assert_eq!(b.nlp.var_bounds(), direct.nlp.var_bounds(), "{name}");
            assert_eq!(b.nlp.con_bounds(), direct.nlp.con_bounds(), "{name}");
            assert_eq!(b.nlp.jac_structure(), direct.nlp.jac_structure(), "{name}");
            assert_eq!(b.nlp.hess_structure(), direct.nlp.hess_structure(), "{name}");
            assert_eq!(b.nlp.scale, direct.nlp.scale, "{name}");
            assert_eq!(
                (&b.xi, &b.ci, &b.dyn_row),
                (&direct.xi, &direct.ci, &direct.dyn_row),
                "{name}"
            );
        }
    }

    /// [`small`] with a running state cost on the first plant (for its closed-form gradient),
    /// and a schedule that alternates between the first two plants.
    fn small_with_state_cost(name: &str) -> (Ensemble, Vec<Vec<bool>>) {
        let mut ens = small(name);
        ens.plants[0]
            .q
            .iter_mut()
            .enumerate()
            .for_each(|(k, q)| *q = 0.3 + k as f64);
        let mask = (0..ens.n).map(|t| vec![t % 2 == 0, t % 2 == 1]).collect();
        (ens, mask)
    }

    fn scen(name: &str) -> Ensemble {
        crate::scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios").join(name)).unwrap()
    }

    fn check(nlp: &mut ElementNlp, x: &[f64]) {
        let n = nlp.n();
        let m = nlp.m();
        let hstep = 1e-6;
        // gradient
        let mut g = vec![0.0; n];
        nlp.grad_f(x, &mut g);
        // Jacobian as dense columns by FD of g(x)
        let (jr, jc) = nlp.jac_structure();
        let (jr, jc) = (jr.into_owned(), jc.into_owned());
        let mut jv = vec![0.0; jr.len()];
        nlp.jac_values(x, &mut jv);
        let mut jd = std::collections::HashMap::new();
        for k in 0..jr.len() {
            jd.insert((jr[k], jc[k]), jv[k]);
        }
        // random multipliers for the Hessian
        let lam: Vec<f64> = (0..m).map(|r| ((r * 7919 % 13) as f64 - 6.0) / 6.0).collect();
        let sigma = 0.7;
        let (hr, hc) = nlp.hess_structure();
        let (hr, hc) = (hr.into_owned(), hc.into_owned());
        let mut hv = vec![0.0; hr.len()];
        nlp.hess_values(x, sigma, &lam, &mut hv);
        let mut hd = std::collections::HashMap::new();
        for k in 0..hr.len() {
            hd.insert((hr[k], hc[k]), hv[k]);
        }
        // Lagrangian gradient for FD of the Hessian
        let lag_grad = |nlp: &mut ElementNlp, x: &[f64]| -> Vec<f64> {
            let mut gf = vec![0.0; n];
            nlp.grad_f(x, &mut gf);
            let mut v = vec![0.0; jr.len()];
            nlp.jac_values(x, &mut v);
            let mut out: Vec<f64> = gf.iter().map(|a| sigma * a).collect();
            for k in 0..jr.len() {
                out[jc[k]] += lam[jr[k]] * v[k];
            }
            out
        };
        // check a subset of columns (every variable of the first steps and a stride after)
        let cols: Vec<usize> = (0..n).filter(|k| *k < 60 || k % 37 == 0).collect();
        for &k in &cols {
            let mut xp = x.to_vec();
            let mut xm = x.to_vec();
            xp[k] += hstep;
            xm[k] -= hstep;
            let fd = (nlp.f(&xp) - nlp.f(&xm)) / (2.0 * hstep);
            assert!(
                (fd - g[k]).abs() <= 1e-6 * (1.0 + g[k].abs()),
                "grad {k}: {fd} vs {}",
                g[k]
            );
            let mut gp = vec![0.0; m];
            let mut gm = vec![0.0; m];
            nlp.g(&xp, &mut gp);
            nlp.g(&xm, &mut gm);
            for r in 0..m {
                let fd = (gp[r] - gm[r]) / (2.0 * hstep);
                let an = jd.get(&(r, k)).copied().unwrap_or(0.0);
                assert!(
                    (fd - an).abs() <= 1e-6 * (1.0 + an.abs()),
                    "jac ({r},{k}): fd {fd} vs {an}"
                );
            }
            let lp = lag_grad(nlp, &xp);
            let lm = lag_grad(nlp, &xm);
            for j in 0..n {
                let fd = (lp[j] - lm[j]) / (2.0 * hstep);
                let an = hd.get(&(j.max(k), j.min(k))).copied().unwrap_or(0.0);
                assert!(
                    (fd - an).abs() <= 1e-5 * (1.0 + an.abs()),
                    "hess ({j},{k}): fd {fd} vs {an}"
                );
            }
        }
    }

    fn point(ens: &Ensemble, b: &Built) -> Vec<f64> {
        // a generic interior point: the boundary-condition guess with every control nonzero
        let mut g = initial_guess(ens, None);
        for (i, p) in ens.plants.iter().enumerate() {
            for t in 0..ens.n {
                for k in 0..p.model.nu() {
                    g.u[i][t][k] = p.uhi[k] * (0.3 + 0.2 * ((t * 3 + i + k) % 5) as f64 / 5.0);
                }
            }
        }
        g.w = Some(
            ens.plants
                .iter()
                .map(|_| (0..ens.n).map(|t| 0.2 + 0.1 * (t % 4) as f64).collect())
                .collect(),
        );
        let mut x = b.pack(ens, &g);
        // move the group coordinates of x_N off the target so log is evaluated away from 0
        for (i, _) in ens.plants.iter().enumerate() {
            x[b.xi[i][ens.n]] *= 0.999;
        }
        b.nlp.to_scaled(&x)
    }

    #[test]
    fn derivatives_match_finite_differences_all_formulations() {
        for s in SMALL {
            let (ens, mask) = small_with_state_cost(s);
            for form in [
                Formulation::ZState,
                Formulation::Relax,
                Formulation::Schedule(mask.clone()),
                Formulation::Mpcc(1e-3),
            ] {
                let mut b = build(&ens, &form);
                let x = point(&ens, &b);
                check(&mut b.nlp, &x);
            }
        }
    }

    #[test]
    fn patterns_for_ldl_leave_out_exactly_the_entries_that_stay_zero() {
        use crate::scenario::LinearSolver;
        for s in SMALL {
            let mut ens = small(s);
            if s == "quick_uw.toml" {
                // six plants: beyond DROP_ZERO_ENTRIES_MAX_PLANTS only the Hessian pairs go
                let more = ens.plants.clone();
                for k in 0..2 {
                    ens.plants.extend(more.iter().cloned().map(|mut p| {
                        p.name = format!("{}x{k}", p.name);
                        p
                    }));
                }
            }
            let mm = ens.plants.len();
            let mask: Vec<Vec<bool>> = (0..ens.n).map(|t| (0..mm).map(|i| t % mm == i).collect()).collect();
            for form in [Formulation::Relax, Formulation::Schedule(mask), Formulation::ZState] {
                let mut nlp = [LinearSolver::Mumps, LinearSolver::Ldl].map(|ls| {
                    ens.solver.linear_solver = Some(ls);
                    build(&ens, &form).nlp
                });
                let x = point(&ens, &build(&ens, &form));
                let lam: Vec<f64> = (0..nlp[0].m()).map(|r| (r as f64 * 1.3).sin()).collect();
                let mut maps = vec![];
                for b in nlp.iter_mut() {
                    let (jr, jc) = b.jac_structure();
                    let (jr, jc) = (jr.into_owned(), jc.into_owned());
                    let (hr, hc) = b.hess_structure();
                    let (hr, hc) = (hr.into_owned(), hc.into_owned());
                    let (mut jv, mut hv) = (vec![0.0; jr.len()], vec![0.0; hr.len()]);
                    b.jac_values(&x, &mut jv);
                    b.hess_values(&x, 0.7, &lam, &mut hv);
                    let j: HashMap<(usize, usize), f64> = jr.iter().copied().zip(jc.iter().copied()).zip(jv).collect();
                    let h: HashMap<(usize, usize), f64> = hr.iter().copied().zip(hc.iter().copied()).zip(hv).collect();
                    maps.push((j, h));
                }
                let ((jd, hd), (js, hs)) = (&maps[0], &maps[1]);
                // the ldl pattern is a subset; what it leaves out is zero, what it keeps agrees
                for (full, sparse, what) in [(jd, js, "Jacobian"), (hd, hs, "Hessian")] {
                    for (k, v) in full {
                        match sparse.get(k) {
                            Some(w) => assert_eq!(v, w, "{s}: {what} {k:?}"),
                            None => assert_eq!(*v, 0.0, "{s}: {what} {k:?} left out but {v}"),
                        }
                    }
                    assert!(sparse.keys().all(|k| full.contains_key(k)), "{s}: {what}");
                }
                if matches!(form, Formulation::Relax) {
                    if mm <= DROP_ZERO_ENTRIES_MAX_PLANTS {
                        assert!(js.len() < jd.len(), "{s}: no Jacobian entry left out");
                    } else {
                        assert_eq!(js.len(), jd.len(), "{s}: Jacobian entries left out");
                    }
                    if s.starts_with("quick_") {
                        assert!(hs.len() < hd.len(), "{s}: no Hessian entry left out");
                    }
                }
            }
        }
    }

    /// [`point`] with every variable moved off the boundary-condition guess (pi, v nonzero),
    /// and generic multipliers.
    fn moved_point(ens: &Ensemble, b: &Built) -> (Vec<f64>, Vec<f64>) {
        use crate::ipopt::Nlp;
        let x = point(ens, b)
            .iter()
            .enumerate()
            .map(|(k, v)| v + 0.05 * (k as f64 * 0.7).cos())
            .collect();
        (x, (0..b.nlp.m()).map(|r| (r as f64 * 1.3).sin()).collect())
    }

    /// The scaled point is reused only when Ipopt says the point is its previous one: not for a
    /// direct evaluation, nor for Ipopt's after a direct one.
    #[test]
    fn the_point_is_reused_only_at_ipopts_word() {
        use crate::ipopt::Nlp;
        let ens = scen("quick_satellites.toml");
        let mut b = build(&ens, &Formulation::Relax);
        let x1 = point(&ens, &b);
        let (x2, _) = moved_point(&ens, &b);
        let g_at = |nlp: &mut ElementNlp, x: &[f64], ipopt: Option<bool>| {
            if let Some(new_x) = ipopt {
                nlp.ipopt_point(new_x);
            }
            let mut g = vec![0.0; nlp.m()];
            nlp.g(x, &mut g);
            g
        };
        let (g1, g2) = (g_at(&mut b.nlp, &x1, None), g_at(&mut b.nlp, &x2, None));
        assert_ne!(g1, g2);
        // Ipopt's word taken: an evaluation "at the same point" gives the previous point's values
        assert_eq!(g_at(&mut b.nlp, &x1, Some(true)), g1);
        assert_eq!(g_at(&mut b.nlp, &x2, Some(false)), g1, "the point was not reused");
        // a direct evaluation in between: computed afresh, and Ipopt's next one too
        assert_eq!(g_at(&mut b.nlp, &x2, None), g2);
        assert_eq!(g_at(&mut b.nlp, &x1, Some(false)), g1);
        // without Ipopt's word, never reused
        assert_eq!(g_at(&mut b.nlp, &x2, None), g2);
        assert_eq!(g_at(&mut b.nlp, &x1, None), g1);
    }

    /// The callbacks of a long horizon run in two halves (on two threads when there are two):
    /// the same constraints, Jacobian and Hessian, bit for bit, as one part on one thread.
    #[test]
    fn callbacks_in_two_halves_give_the_bits_of_one() {
        use crate::ipopt::Nlp;
        let (ens, mask) = {
            let (mut e, _) = small_with_state_cost("quick_satellites.toml");
            e.n = 700;
            let mask = (0..e.n)
                .map(|t| (0..e.plants.len()).map(|i| i == t % 2).collect())
                .collect();
            (e, mask)
        };
        for form in [Formulation::Relax, Formulation::Schedule(mask)] {
            let mut one = build(&ens, &form);
            one.nlp.split_callbacks = false;
            let (x, lam) = moved_point(&ens, &one);
            let (nj, nh) = (one.nlp.jac_nnz(), one.nlp.hess_nnz());
            let eval = |nlp: &mut ElementNlp| {
                let (mut j, mut h, mut g) = (vec![0.0; nj], vec![0.0; nh], vec![0.0; nlp.m()]);
                for _ in 0..2 {
                    nlp.g(&x, &mut g);
                    nlp.jac_values(&x, &mut j);
                    nlp.hess_values(&x, 0.7, &lam, &mut h);
                }
                j.iter().chain(&h).chain(&g).map(|v| v.to_bits()).collect::<Vec<u64>>()
            };
            let reference = eval(&mut one.nlp);
            // the Hessian written whole whatever the array held (it is cleared first): into NaNs,
            // with multipliers that leave elements out (zero) and after the w v curvature is
            // dropped, the values of a cleared array
            for convex in [false, true] {
                let mut lam0 = lam.clone();
                lam0.iter_mut().step_by(3).for_each(|l| *l = 0.0);
                let mut h = vec![f64::NAN; nh];
                let mut b2 = build(&ens, &form);
                b2.nlp.convexified_at = convex.then_some(0);
                assert!(b2.nlp.hess_values_checked(&x, 0.7, &lam0, &mut h));
                let mut h0 = vec![0.0; nh];
                b2.nlp.hess_values(&x, 0.7, &lam0, &mut h0);
                assert!(
                    h.iter().zip(&h0).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{form:?} convex {convex}"
                );
                // a non-finite term is reported
                let mut xn = x.clone();
                xn.iter_mut().for_each(|v| *v = f64::NAN);
                assert!(!b2.nlp.hess_values_checked(&xn, 0.7, &lam0, &mut h));
            }
            for threads in [true, false] {
                crate::par::enable(threads);
                let mut two = build(&ens, &form);
                let bits = eval(&mut two.nlp);
                crate::par::enable(true);
                assert!(two.nlp.halves_at().is_some(), "{form:?}: the callbacks were not split");
                assert!(one.nlp.halves_at().is_none());
                assert!(
                    bits == reference,
                    "{form:?}: halves (threads {threads}) differ from one part"
                );
            }
        }
    }

    #[test]
    fn closed_form_derivatives_equal_dual_numbers() {
        use crate::ipopt::Nlp;
        // satellites and vehicles: closed-form state derivatives; all four: the closed-form
        // control cost and relaxed w v entries
        for s in SMALL {
            let (ens, mask) = small_with_state_cost(s);
            for form in [
                Formulation::Relax,
                Formulation::Schedule(mask.clone()),
                Formulation::ZState,
            ] {
                let mut hand = build(&ens, &form);
                let mut dual = build(&ens, &form);
                dual.nlp.closed_form = false;
                let (x, lam) = moved_point(&ens, &hand);
                let nj = hand.nlp.jac_nnz();
                let nh = hand.nlp.hess_nnz();
                let (mut j1, mut j2, mut h1, mut h2) = (vec![0.0; nj], vec![0.0; nj], vec![0.0; nh], vec![0.0; nh]);
                // twice: the second call takes the constant columns from the cache
                for _ in 0..2 {
                    hand.nlp.jac_values(&x, &mut j1);
                    hand.nlp.hess_values(&x, 0.7, &lam, &mut h1);
                }
                dual.nlp.jac_values(&x, &mut j2);
                dual.nlp.hess_values(&x, 0.7, &lam, &mut h2);
                let (mut g1, mut g2) = (vec![0.0; x.len()], vec![0.0; x.len()]);
                hand.nlp.grad_f(&x, &mut g1);
                dual.nlp.grad_f(&x, &mut g2);
                for (a, b) in j1.iter().zip(&j2).chain(h1.iter().zip(&h2)).chain(g1.iter().zip(&g2)) {
                    assert!((a - b).abs() <= 1e-12 * (1.0 + b.abs()), "{s}: {a} vs {b}");
                }
                assert!(
                    j2.iter().filter(|v| **v != 0.0).count() > nj / 4,
                    "{s}: the point is too special"
                );
            }
        }
    }

    #[test]
    fn convexified_relaxation_hessian_drops_exactly_the_w_v_curvature() {
        use crate::ipopt::{IterInfo, Nlp};
        for s in ["quick_satellites.toml", "quick_uw.toml", "two_rigid_bodies.toml"] {
            let mut ens = scen(s);
            ens.n = 6;
            let mut b = build(&ens, &Formulation::Relax);
            let x = point(&ens, &b);
            let lam: Vec<f64> = (0..b.nlp.m()).map(|r| (r as f64 * 1.3).sin()).collect();
            let (hr, hc) = b.nlp.hess_structure();
            let (hr, hc) = (hr.into_owned(), hc.into_owned());
            let mut exact = vec![0.0; hr.len()];
            b.nlp.hess_values(&x, 0.7, &lam, &mut exact);
            // the switch: armed, it fires at the first iteration with an inertia correction
            b.nlp.convexify_on_inertia = true;
            let mut info = IterInfo {
                alg_mod: 0,
                iter: 3,
                obj: 0.0,
                inf_pr: 0.0,
                inf_du: 0.0,
                mu: 0.1,
                regularization: 0.0,
            };
            b.nlp.intermediate(&info);
            assert_eq!(b.nlp.convexified_at, None, "{s}");
            info.regularization = 1e-4;
            info.iter = 4;
            b.nlp.intermediate(&info);
            assert_eq!(b.nlp.convexified_at, Some(4), "{s}");
            let mut conv = vec![0.0; hr.len()];
            b.nlp.hess_values(&x, 0.7, &lam, &mut conv);
            // the (v_k, w) entries of every plant and step are zero, every other entry unchanged
            let mut wv = std::collections::HashSet::new();
            for (i, p) in ens.plants.iter().enumerate() {
                for t in 0..ens.n {
                    let w = b.ci[i][t] + p.model.nu();
                    for k in 0..p.model.nu() {
                        wv.insert((w, b.ci[i][t] + k));
                    }
                }
            }
            let mut dropped = 0;
            for k in 0..hr.len() {
                if wv.contains(&(hr[k], hc[k])) {
                    assert_eq!(conv[k], 0.0, "{s}: ({}, {})", hr[k], hc[k]);
                    dropped += (exact[k] != 0.0) as usize;
                } else {
                    assert_eq!(conv[k], exact[k], "{s}: ({}, {})", hr[k], hc[k]);
                }
            }
            assert!(
                dropped >= wv.len() / 2,
                "{s}: only {dropped} of {} w v entries were nonzero",
                wv.len()
            );
        }
    }

    /// The constant Jacobian columns written once into Ipopt's own array (not at every call)
    /// give the solve of writing them at every call, bit for bit, with the callbacks in halves
    /// and in one part.
    #[test]
    fn constant_jacobian_columns_left_in_ipopts_array_give_the_same_solve() {
        use crate::ipopt::{LDL, OptValue, solve};
        let mut ens = scen("quick_satellites.toml");
        ens.n = 400;
        let opts = vec![
            ("linear_solver".to_string(), OptValue::Str(LDL.into())),
            ("tol".to_string(), OptValue::Num(1e-8)),
            ("mu_strategy".to_string(), OptValue::Str("adaptive".into())),
        ];
        for split in [true, false] {
            let run = |reuse: bool| {
                let mut b = build(&ens, &Formulation::Relax);
                b.nlp.split_callbacks = split;
                b.nlp.reuse_kept_jacobian = reuse;
                let x0 = b.pack(&ens, &initial_guess(&ens, None));
                let s = solve(&mut b.nlp, &x0, &opts, &Default::default()).unwrap();
                assert_eq!(b.nlp.halves_at().is_some(), split);
                (
                    s.code,
                    s.iterations,
                    s.x.iter().map(|v| v.to_bits()).collect::<Vec<u64>>(),
                )
            };
            let (kept, fresh) = (run(true), run(false));
            assert_eq!(kept.0, crate::ipopt::ReturnCode::SolveSucceeded, "split {split}");
            assert!(kept.1 > 5, "split {split}: {} iterations", kept.1);
            assert!(kept == fresh, "split {split}: the solves differ");
        }
    }

    #[test]
    fn ipopt_derivative_checker_passes() {
        let mut ens = scen("quick_uw.toml");
        ens.n = 8;
        for form in [Formulation::Relax, Formulation::ZState] {
            let mut b = build(&ens, &form);
            let x = point(&ens, &b);
            let log = std::env::temp_dir().join(format!(
                "mux-ocp-dercheck-{}-{:?}.txt",
                std::process::id(),
                std::mem::discriminant(&form)
            ));
            let opts = vec![
                (
                    "derivative_test".to_string(),
                    crate::ipopt::OptValue::Str("second-order".into()),
                ),
                (
                    "derivative_test_perturbation".to_string(),
                    crate::ipopt::OptValue::Num(1e-7),
                ),
                ("max_iter".to_string(), crate::ipopt::OptValue::Int(0)),
            ];
            let _ = crate::ipopt::solve(
                &mut b.nlp,
                &x,
                &opts,
                &crate::ipopt::LogTarget {
                    file: Some(log.clone()),
                    ..Default::default()
                },
            )
            .unwrap();
            let text = std::fs::read_to_string(&log).unwrap();
            let _ = std::fs::remove_file(&log);
            assert!(
                text.contains("No errors detected by derivative checker"),
                "derivative checker output:\n{}",
                &text[..text.len().min(4000)]
            );
        }
    }
}
