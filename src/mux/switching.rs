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
    /// The driven plant it replaces (the weakest one when m are driven), or None when fewer
    /// than m plants are driven at that step.
    pub replaces: Option<usize>,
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
    (0..ens.n)
        .map(|t| {
            let act = traj.active(t);
            // per plant: best Hamiltonian gain, its control, and the gain of the current control
            let values: Vec<(f64, Vec<f64>, f64)> = ens
                .plants
                .iter()
                .enumerate()
                .map(|(i, p)| {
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
                    (hgain(&g, &p.r, &v), v, hgain(&g, &p.r, &traj.u[i][t]))
                })
                .collect();
            // with m plants already driven, one of them (the weakest) is swapped out
            let replaces = if act.len() < ens.m {
                None
            } else {
                act.iter().copied().min_by(|a, b| {
                    values[*a]
                        .0
                        .partial_cmp(&values[*b].0)
                        .unwrap_or(std::cmp::Ordering::Equal)
                })
            };
            let base = replaces.map(|w| values[w].2).unwrap_or(0.0);
            let mut best = (f64::NEG_INFINITY, 0, vec![]);
            for (j, (gv, v, _)) in values.iter().enumerate() {
                if !act.contains(&j) && gv - base > best.0 {
                    best = (gv - base, j, v.clone());
                }
            }
            SwitchGain {
                t,
                gain: if best.0.is_finite() { best.0 } else { 0.0 },
                best: best.1,
                replaces,
                control: best.2,
            }
        })
        .collect()
}
