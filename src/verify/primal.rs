//! Primal checks, recomputed from the scenario and never trusted from the file: dynamics
//! residuals, group-membership drift, boundary conditions, control and state bounds, the
//! multiplexing violation, sum of z(U_t), and the cost.

use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use serde::Serialize;

/// Where a worst value occurs.
#[derive(Debug, Clone, Serialize, Default, PartialEq)]
pub struct Where {
    /// Step t.
    pub step: usize,
    /// Plant name.
    pub plant: String,
    /// Component name.
    pub component: String,
}

impl std::fmt::Display for Where {
    /// `step T PLANT COMPONENT`, as the reports print a location.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "step {} {} {}", self.step, self.plant, self.component)
    }
}

/// The primal report.
#[derive(Debug, Clone, Serialize)]
pub struct Primal {
    /// max_t |x_{t+1} - f(x_t, u_t)| (inf-norm over plants and components), t = 0..N-1.
    pub max_dynamics_residual: f64,
    /// Where it occurs.
    pub dynamics_worst: Where,
    /// max_t |R^T R - I| (entries) over every plant's rotation.
    pub group_drift: f64,
    /// max |x_0 - initial| (NLP coordinates).
    pub initial_error: f64,
    /// max over fixed final components of the error; group part as |log(g_f^{-1} g_N)|.
    pub final_error: f64,
    /// Where the final error is largest.
    pub final_worst: Where,
    /// max violation of control bounds, t = 0..N-1.
    pub control_bound_violation: f64,
    /// max violation of state bounds, t = 1..N-1.
    pub state_bound_violation: f64,
    /// Where the largest state bound violation is.
    pub state_worst: Where,
    /// max_t of the (m+1)-th largest scaled control norm max_k |u_k| / u_max,k.
    pub multiplex_violation: f64,
    /// Step where it occurs.
    pub multiplex_worst_step: usize,
    /// Steps with more than m plants driven (scaled norm > 1e-6).
    pub steps_over_m: usize,
    /// sum_t z(U_t) with the paper's z on physical controls.
    pub z_sum: [f64; 2],
    /// Cost recomputed: running costs sum_t sum_i (r u^2 + q x^2) / 2 (relaxed trajectories:
    /// r u^2 / (2 w), the perspective cost), plus terminal costs.
    pub cost: f64,
    /// Number of schedule changes.
    pub switches: usize,
    /// Steps with no plant driven.
    pub idle_steps: usize,
    /// All of the above within tolerance.
    pub feasible: bool,
    /// multiplex_violation <= 1e-6.
    pub multiplexed: bool,
}

/// Multiplexing counts as met below this.
pub const MUX_TOL: f64 = 1e-6;

/// The paper's auxiliary state along a trajectory: z_t = sum_{s<t} z(U_s) with physical
/// controls, t = 0..N.
pub fn z_path(ens: &Ensemble, traj: &Trajectory) -> Vec<[f64; 2]> {
    let nus: Vec<usize> = ens.plants.iter().map(|p| p.model.nu()).collect();
    let mut z = [0.0, 0.0];
    let mut out = Vec::with_capacity(traj.n() + 1);
    out.push(z);
    for t in 0..traj.n() {
        let us: Vec<f64> = (0..ens.plants.len())
            .flat_map(|i| traj.u[i][t].iter().copied())
            .collect();
        let dz = crate::ocp::z_map(&us, &nus, ens.m);
        z[0] += dz[0];
        z[1] += dz[1];
        out.push(z);
    }
    out
}

/// Scaled control norms per plant at step t.
pub fn scaled_norms(ens: &Ensemble, traj: &Trajectory, t: usize) -> Vec<f64> {
    ens.plants
        .iter()
        .enumerate()
        .map(|(i, p)| {
            traj.u[i][t]
                .iter()
                .zip(p.uscale())
                .map(|(u, s)| (u / s).abs())
                .fold(0.0, f64::max)
        })
        .collect()
}

/// `a` is worse than the current worst `b` (NaN is worst of all).
fn worse(a: f64, b: f64) -> bool {
    a > b || (a.is_nan() && !b.is_nan())
}

/// The worst value seen so far and where it occurs.
#[derive(Default)]
struct Worst {
    value: f64,
    at: Where,
}

impl Worst {
    /// Keep `v` (at step, plant, component) if it is worse than the current worst.
    fn offer(&mut self, v: f64, step: usize, plant: &str, component: impl FnOnce() -> String) {
        if worse(v, self.value) {
            self.value = v;
            self.at = Where {
                step,
                plant: plant.into(),
                component: component(),
            };
        }
    }
}

/// A bound violation for the worst-value tracking: a non-finite value violates infinitely.
fn violation(v: f64, value: f64) -> f64 {
    if value.is_finite() { v } else { f64::INFINITY }
}

/// Run the primal checks with feasibility tolerance `tol`.
pub fn check(ens: &Ensemble, traj: &Trajectory, tol: f64) -> Primal {
    let nn = ens.n;
    let mut dynamics = Worst::default();
    let mut drift: f64 = 0.0;
    let mut ie: f64 = 0.0;
    let mut fin = Worst::default();
    let mut cbv: f64 = 0.0;
    let mut states = Worst::default();
    let mut cost = 0.0;
    for (i, p) in ens.plants.iter().enumerate() {
        let md = &p.model;
        let nx = md.nx();
        let names = md.state_names();
        let mut nxt = vec![0.0; nx];
        for t in 0..=nn {
            let x = &traj.x[i][t];
            drift = drift.max(md.group_drift(x));
            if t < nn {
                md.step(ens.h, x, &traj.u[i][t], &mut nxt);
                for k in 0..nx {
                    let r = (traj.x[i][t + 1][k] - nxt[k]).abs();
                    dynamics.offer(r, t, &p.name, || names[k].clone());
                }
                // a relaxed trajectory (u = w v) is charged the perspective cost w l(v) =
                // l(u) / w that its NLP minimizes (0 where w = 0, which forces u = 0)
                let lu = crate::plant::cost::control_cost(&p.r, &traj.u[i][t]);
                let lu = match &traj.w {
                    Some(w) if w[i][t] > 0.0 => lu / w[i][t],
                    Some(_) => 0.0,
                    None => lu,
                };
                cost += lu + crate::plant::cost::state_cost(&p.q, &x[md.euclid_offset()..]);
                if let Some(r) = p.control_ball {
                    let n = traj.u[i][t].iter().map(|u| u * u).sum::<f64>().sqrt();
                    cbv = cbv.max(n - r);
                }
                for (k, u) in traj.u[i][t].iter().enumerate() {
                    cbv = cbv.max(p.ulo[k] - u).max(u - p.uhi[k]);
                    if !u.is_finite() {
                        cbv = f64::INFINITY;
                    }
                }
            }
            if t >= 1 && t < nn {
                let eo = md.euclid_offset();
                for (idx, mx) in &p.norm_bounds {
                    let n = idx.iter().map(|k| x[eo + k].powi(2)).sum::<f64>().sqrt();
                    states.offer(violation(n - mx, n), t, &p.name, || {
                        format!(
                            "|{}|",
                            idx.iter().map(|k| names[eo + k].as_str()).collect::<Vec<_>>().join(",")
                        )
                    });
                }
                for k in md.euclid_offset()..nx {
                    let v = (p.xlo[k] - x[k]).max(x[k] - p.xhi[k]).max(0.0);
                    states.offer(violation(v, x[k]), t, &p.name, || names[k].clone());
                }
            }
        }
        for k in 0..nx {
            ie = ie.max((traj.x[i][0][k] - p.x0[k]).abs());
        }
        let xn = &traj.x[i][nn];
        let eo = md.euclid_offset();
        if let Some(term) = &p.terminal {
            cost += term.eval(md, xn);
        }
        if p.final_group_fixed() {
            let mut err = vec![0.0; md.group_dim()];
            md.group_error(xn, &p.xf[..eo], &mut err);
            let e = err.iter().fold(0.0f64, |a, b| a.max(b.abs()));
            fin.offer(e, nn, &p.name, || "group (log)".into());
        }
        for k in eo..nx {
            if !p.xf[k].is_nan() {
                let e = (xn[k] - p.xf[k]).abs();
                fin.offer(e, nn, &p.name, || names[k].clone());
            }
        }
    }
    // multiplexing
    let mut mv = 0.0;
    let mut mvs = 0;
    let mut over = 0;
    let mut idle = 0;
    let z = z_path(ens, traj)[nn];
    for t in 0..nn {
        let mut s = scaled_norms(ens, traj, t);
        if s.iter().all(|v| *v == 0.0) {
            idle += 1;
        }
        s.sort_by(|a, b| b.partial_cmp(a).unwrap_or(std::cmp::Ordering::Equal));
        let v = s.get(ens.m).copied().unwrap_or(0.0);
        if v > MUX_TOL {
            over += 1;
        }
        if worse(v, mv) {
            mv = v;
            mvs = t;
        }
    }
    let feasible = dynamics.value <= tol
        && drift <= tol.max(1e-9)
        && ie <= tol
        && fin.value <= tol
        && cbv <= tol
        && states.value <= tol;
    Primal {
        max_dynamics_residual: dynamics.value,
        dynamics_worst: dynamics.at,
        group_drift: drift,
        initial_error: ie,
        final_error: fin.value,
        final_worst: fin.at,
        control_bound_violation: cbv.max(0.0),
        state_bound_violation: states.value,
        state_worst: states.at,
        multiplex_violation: mv,
        multiplex_worst_step: mvs,
        steps_over_m: over,
        z_sum: z,
        cost,
        switches: crate::traj::switches(&traj.schedule()),
        idle_steps: idle,
        feasible,
        multiplexed: mv <= MUX_TOL,
    }
}
