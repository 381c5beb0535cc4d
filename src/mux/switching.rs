//! Switching sensitivity: from Euclidean adjoints xi (the multipliers of the dynamics rows,
//! H = -l + <xi, f> as in the paper's normal case), the first-order gain at step t of driving
//! plant j instead of the current one: max over U_j of H_j(v) - H_j(0), minus the current
//! plant's H_i(u_i) - H_i(0). The controls enter the models affinely and the costs are
//! quadratic with diagonal weights, so the maximiser is a clipped closed form.

use crate::plant::Model;
use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use num_dual::Dual64;

/// Per step: best gain of switching, the plant that achieves it, and its control.
#[derive(Debug, Clone)]
pub struct SwitchGain {
    /// Step t.
    pub t: usize,
    /// Gain of the best alternative minus the current plant's (cost units; > 0 pays).
    pub gain: f64,
    /// Plant to drive instead.
    pub best: usize,
    /// Control that maximises the Hamiltonian for `best`.
    pub control: Vec<f64>,
}

/// g = B^T xi with B = df/du at (x, 0).
pub fn control_gradient(md: &Model, h: f64, x: &[f64], xi: &[f64]) -> Vec<f64> {
    let nx = md.nx();
    let nu = md.nu();
    (0..nu)
        .map(|k| {
            let xd: Vec<Dual64> = x.iter().map(|v| Dual64::from_re(*v)).collect();
            let mut ud = vec![Dual64::from_re(0.0); nu];
            ud[k].eps = 1.0;
            let mut out = vec![Dual64::from_re(0.0); nx];
            md.step(h, &xd, &ud, &mut out);
            (0..nx).map(|r| out[r].eps * xi[r]).sum()
        })
        .collect()
}

/// Hamiltonian gain of control u with gradient g and weights r: sum g u - r u^2 / 2.
fn hgain(g: &[f64], r: &[f64], u: &[f64]) -> f64 {
    (0..g.len()).map(|k| g[k] * u[k] - 0.5 * r[k] * u[k] * u[k]).sum()
}

/// Switching gains for every step, from adjoints xi[i][t] (t = 0..N-1: multiplier of the row
/// x_{t+1} = f(x_t, u_t)).
pub fn gains(ens: &Ensemble, traj: &Trajectory, xi: &[Vec<Vec<f64>>]) -> Vec<SwitchGain> {
    let mm = ens.plants.len();
    (0..ens.n)
        .map(|t| {
            let mut best = (f64::NEG_INFINITY, 0, vec![]);
            let mut current = 0.0;
            let act = traj.active(t);
            let mut values = vec![];
            for i in 0..mm {
                let p = &ens.plants[i];
                let g = control_gradient(&p.model, ens.h, &traj.x[i][t], &xi[i][t]);
                let mut v: Vec<f64> = (0..g.len())
                    .map(|k| (g[k] / p.r[k]).clamp(p.ulo[k], p.uhi[k]))
                    .collect();
                if let Some(r) = p.control_ball {
                    let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
                    if n > r {
                        v.iter_mut().for_each(|a| *a *= r / n);
                    }
                }
                let gv = hgain(&g, &p.r, &v);
                if act.contains(&i) {
                    current += hgain(&g, &p.r, &traj.u[i][t]);
                }
                values.push((gv, v));
            }
            // m = 1 (and m > 1 through the weakest active plant): swap one active plant out
            let weakest = act.iter().copied().min_by(|a, b| {
                let ga = values[*a].0;
                let gb = values[*b].0;
                ga.partial_cmp(&gb).unwrap_or(std::cmp::Ordering::Equal)
            });
            for (j, (gv, v)) in values.iter().enumerate() {
                if act.contains(&j) {
                    continue;
                }
                let base = if act.len() < ens.m {
                    0.0
                } else {
                    weakest.map(|w| hgain_current(ens, traj, xi, w, t)).unwrap_or(current)
                };
                let val = gv - base;
                if val > best.0 {
                    best = (val, j, v.clone());
                }
            }
            let _ = current;
            SwitchGain {
                t,
                gain: if best.0.is_finite() { best.0 } else { 0.0 },
                best: best.1,
                control: best.2,
            }
        })
        .collect()
}

fn hgain_current(ens: &Ensemble, traj: &Trajectory, xi: &[Vec<Vec<f64>>], i: usize, t: usize) -> f64 {
    let p = &ens.plants[i];
    let g = control_gradient(&p.model, ens.h, &traj.x[i][t], &xi[i][t]);
    hgain(&g, &p.r, &traj.u[i][t])
}
