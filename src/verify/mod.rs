//! Verification of a trajectory against its scenario: primal checks, certificates A/B/C and
//! switching sensitivity, with a verdict on the chosen certificate (default C).

pub mod cert;
pub mod primal;

use crate::mux::switching;
use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use serde::Serialize;

/// Settings of a verification.
#[derive(Debug, Clone, Copy)]
pub struct VerifyOptions {
    /// Primal tolerance (absolute).
    pub tol: f64,
    /// Certificate tolerance (relative residual).
    pub cert_tol: f64,
    /// Certificate the verdict is judged on: 'A' or 'C'.
    pub certificate: char,
}

impl Default for VerifyOptions {
    fn default() -> Self {
        VerifyOptions {
            tol: 1e-7,
            cert_tol: 1e-4,
            certificate: 'C',
        }
    }
}

/// Switching summary.
#[derive(Debug, Clone, Serialize)]
pub struct Switching {
    /// Steps where driving another plant has a positive first-order gain.
    pub steps_that_gain: usize,
    /// Largest gain (cost units).
    pub max_gain: f64,
    /// Step of the largest gain.
    pub max_gain_step: usize,
    /// Plant that would be driven there.
    pub max_gain_plant: String,
    /// Sum of the positive gains relative to the cost (first-order estimate).
    pub total_gain_relative: f64,
}

/// The whole report.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// "pass" or "fail".
    pub verdict: String,
    /// Certificate the verdict is judged on.
    pub judged_on: String,
    /// Why it failed (empty on pass).
    pub reasons: Vec<String>,
    /// Part 1.
    pub primal: primal::Primal,
    /// Part 2.
    pub certificate_a: cert::Certificate,
    /// Part 3.
    pub certificate_b: cert::Certificate,
    /// Part 4.
    pub certificate_c: cert::Certificate,
    /// Part 5.
    pub switching: Switching,
    /// Seconds spent verifying.
    pub wall_seconds: f64,
    /// Per-step data for the adjoints CSV (not serialized).
    #[serde(skip)]
    pub adjoints: Option<cert::Adjoints>,
    /// Per-step switching gains (not serialized).
    #[serde(skip)]
    pub gains: Vec<switching::SwitchGain>,
}

/// Verify `traj`.
pub fn verify(ens: &Ensemble, traj: &Trajectory, opts: VerifyOptions, extra_drift: f64) -> Report {
    let t0 = std::time::Instant::now();
    let mut p = primal::check(ens, traj, opts.tol);
    p.group_drift = p.group_drift.max(extra_drift);
    p.feasible &= p.group_drift <= opts.tol.max(1e-9);
    let (a, _) = cert::certificate(ens, traj, cert::Which::A, opts.cert_tol);
    let b = cert::certificate_b(ens, traj);
    let (c, adj) = cert::certificate(ens, traj, cert::Which::C, opts.cert_tol);
    let gains = adj
        .as_ref()
        .map(|a| switching::gains(ens, traj, &a.lambda))
        .unwrap_or_default();
    let cost = p.cost.abs().max(1e-300);
    let pos: Vec<&switching::SwitchGain> = gains.iter().filter(|g| g.gain > 1e-9 * cost).collect();
    let best = gains
        .iter()
        .max_by(|a, b| a.gain.partial_cmp(&b.gain).unwrap_or(std::cmp::Ordering::Equal));
    let sw = Switching {
        steps_that_gain: pos.len(),
        max_gain: best.map(|g| g.gain.max(0.0)).unwrap_or(0.0),
        max_gain_step: best.map(|g| g.t).unwrap_or(0),
        max_gain_plant: best.map(|g| ens.plants[g.best].name.clone()).unwrap_or_default(),
        total_gain_relative: pos.iter().map(|g| g.gain).sum::<f64>() / cost,
    };
    let mut reasons = vec![];
    if !p.feasible {
        reasons.push(format!(
            "primal: not feasible (dynamics {:.1e} at {}, final {:.1e}, initial {:.1e}, control bounds {:.1e}, state bounds {:.1e} at {}, group drift {:.1e})",
            p.max_dynamics_residual,
            p.dynamics_worst,
            p.final_error,
            p.initial_error,
            p.control_bound_violation,
            p.state_bound_violation,
            p.state_worst,
            p.group_drift
        ));
    }
    if !p.multiplexed {
        reasons.push(format!(
            "primal: not multiplexed (violation {:.2e} at step {}, {} steps drive more than {} plant(s))",
            p.multiplex_violation, p.multiplex_worst_step, p.steps_over_m, ens.m
        ));
    }
    let judged = if opts.certificate == 'A' { &a } else { &c };
    if !judged.holds {
        let w = &judged.worst;
        reasons.push(format!(
            "certificate {}: relative residual {:.2e} > {:.0e}; largest residual at step {} plant {} {}",
            judged.name, judged.max_rel, judged.tol, w.step, w.plant, w.component
        ));
    }
    Report {
        verdict: if reasons.is_empty() {
            "pass".into()
        } else {
            "fail".into()
        },
        judged_on: judged.name.clone(),
        reasons,
        primal: p,
        certificate_a: a,
        certificate_b: b,
        certificate_c: c,
        switching: sw,
        wall_seconds: t0.elapsed().as_secs_f64(),
        adjoints: adj,
        gains,
    }
}

impl Report {
    /// Human-readable summary.
    pub fn text(&self) -> String {
        let p = &self.primal;
        let mut s = String::new();
        s += &format!(
            "verdict: {} (judged on certificate {})\n",
            self.verdict.to_uppercase(),
            self.judged_on
        );
        for r in &self.reasons {
            s += &format!("  - {r}\n");
        }
        s += &format!(
            "1. primal: feasible {} | dynamics residual {:.2e} ({}) | group drift {:.1e} | initial {:.1e} | final {:.1e} | control bounds {:.1e} | state bounds {:.1e}\n   multiplexed {} | violation {:.2e} (step {}) | sum z = ({:.1e}, {:.1e}) | cost {:.9e} | {} switches, {} idle steps\n",
            p.feasible,
            p.max_dynamics_residual,
            p.dynamics_worst,
            p.group_drift,
            p.initial_error,
            p.final_error,
            p.control_bound_violation,
            p.state_bound_violation,
            p.multiplexed,
            p.multiplex_violation,
            p.multiplex_worst_step,
            p.z_sum[0],
            p.z_sum[1],
            p.cost,
            p.switches,
            p.idle_steps
        );
        for (k, c) in [
            ("2", &self.certificate_a),
            ("3", &self.certificate_b),
            ("4", &self.certificate_c),
        ] {
            s += &format!(
                "{k}. certificate {}: {} | max relative residual {:.2e} (tol {:.0e}) | {}\n",
                c.name,
                if c.holds { "holds" } else { "does not hold" },
                c.max_rel,
                c.tol,
                c.description
            );
            for d in &c.conditions {
                s += &format!(
                    "     {:<52} rows {:>6}  abs {:.2e} ({})  rel {:.2e} ({})\n",
                    d.condition, d.rows, d.max_abs, d.worst, d.max_rel, d.worst_rel
                );
            }
            if let Some(chi) = c.chi {
                s += &format!("     chi = ({:.4e}, {:.4e})\n", chi[0], chi[1]);
            }
            s += &format!("     => {}\n", c.meaning);
        }
        let w = &self.switching;
        s += &format!(
            "5. switching: {} steps would gain by driving another plant; largest gain {:.2e} at step {} ({}); positive gains sum to {:.2e} of the cost (first order)\n",
            w.steps_that_gain, w.max_gain, w.max_gain_step, w.max_gain_plant, w.total_gain_relative
        );
        s
    }

    /// The adjoints CSV: step, per plant theta*, xi*, mu*, then switch_gain and switch_to.
    pub fn adjoints_csv(&self, ens: &Ensemble) -> String {
        use std::fmt::Write;
        let mut head = vec!["step".to_string()];
        for p in &ens.plants {
            let gd = p.model.group_dim();
            for k in 0..gd {
                head.push(format!("{}.theta{}", p.name, k + 1));
            }
            for e in p.model.euclid_names() {
                head.push(format!("{}.xi_{e}", p.name));
            }
            for e in p.model.euclid_names() {
                head.push(format!("{}.mu_{e}", p.name));
            }
        }
        head.push("switch_gain".into());
        head.push("switch_to".into());
        let mut out = head.join(",") + "\n";
        let Some(a) = &self.adjoints else { return out };
        let mut num = crate::output::csvio::Num::default();
        for t in 0..ens.n {
            let _ = write!(out, "{t}");
            for i in 0..ens.plants.len() {
                for v in a.theta[i][t].iter().chain(&a.xi[i][t]).chain(&a.mu[i][t]) {
                    out.push(',');
                    num.push(&mut out, *v);
                }
            }
            out.push(',');
            let g = self.gains.get(t);
            if let Some(g) = g {
                num.push(&mut out, g.gain);
            }
            out.push(',');
            if let Some(g) = g {
                out.push_str(&ens.plants[g.best].name);
            }
            out.push('\n');
        }
        out
    }
}

impl Report {
    /// A verification report a person reads (Markdown): the scenario in a few lines, the
    /// primal checks, each certificate with its residuals and meaning, switching gains, solver
    /// statistics (when `solve` is given) and links to figures that exist beside it.
    pub fn markdown(
        &self,
        ens: &Ensemble,
        traj_name: &str,
        solve: Option<&serde_json::Value>,
        figures: &[String],
    ) -> String {
        let p = &self.primal;
        let mut s = format!("# Verification report: {}\n\n", ens.name);
        s += &format!("Trajectory `{traj_name}`, scenario `{}`.\n\n", ens.path.display());
        s += &format!(
            "**Verdict: {}** (judged on certificate {}; exit code {}).\n\n",
            self.verdict.to_uppercase(),
            self.judged_on,
            if self.verdict == "pass" { 0 } else { 1 }
        );
        for r in &self.reasons {
            s += &format!("- {r}\n");
        }
        s += "\n## Scenario\n\n";
        s += &format!(
            "- horizon: N = {} steps of h = {} s (T = {} s); at most m = {} of M = {} plants driven per step\n",
            ens.n,
            ens.h,
            ens.n as f64 * ens.h,
            ens.m,
            ens.plants.len()
        );
        for pl in &ens.plants {
            s += &format!(
                "- `{}`: {} on {}, controls {} in [{}] .. [{}]{}\n",
                pl.name,
                pl.model.name(),
                pl.model.group().name(),
                pl.model.control_names().join(", "),
                pl.ulo.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(", "),
                pl.uhi.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(", "),
                if pl.terminal.is_some() { ", terminal cost" } else { "" }
            );
        }
        s += "\n## 1. Primal checks (recomputed from the scenario)\n\n| check | value | where |\n|---|---|---|\n";
        s += &format!(
            "| max dynamics residual | {:.3e} | {} |\n",
            p.max_dynamics_residual, p.dynamics_worst
        );
        s += &format!("| group-membership drift | {:.3e} | |\n", p.group_drift);
        s += &format!("| initial-state error | {:.3e} | |\n", p.initial_error);
        s += &format!(
            "| final-state error | {:.3e} | {} {} |\n",
            p.final_error, p.final_worst.plant, p.final_worst.component
        );
        s += &format!("| control-bound violation | {:.3e} | |\n", p.control_bound_violation);
        s += &format!(
            "| state-bound violation (t = 1..N-1) | {:.3e} | {} |\n",
            p.state_bound_violation, p.state_worst
        );
        s += &format!(
            "| multiplexing violation ((m+1)-th largest scaled norm) | {:.3e} | step {} |\n",
            p.multiplex_violation, p.multiplex_worst_step
        );
        s += &format!("| steps driving more than m plants | {} | |\n", p.steps_over_m);
        s += &format!("| sum of z(U_t) | ({:.3e}, {:.3e}) | |\n", p.z_sum[0], p.z_sum[1]);
        s += &format!("| cost (recomputed) | {:.10e} | |\n", p.cost);
        s += &format!("| switches / idle steps | {} / {} | |\n\n", p.switches, p.idle_steps);
        s += &format!("Feasible: **{}**; multiplexed: **{}**.\n", p.feasible, p.multiplexed);
        for (k, c) in [
            ("2", &self.certificate_a),
            ("3", &self.certificate_b),
            ("4", &self.certificate_c),
        ] {
            s += &format!(
                "\n## {k}. Certificate {}: {}\n\n{}\n\n",
                c.name,
                if c.holds { "holds" } else { "does not hold" },
                c.description
            );
            s += &format!(
                "Largest relative residual {:.3e} (tolerance {:.0e}); least-squares solve: {}.\n\n",
                c.max_rel, c.tol, c.lsq_status
            );
            s += "| condition | rows | max abs | where | max rel | where |\n|---|---|---|---|---|---|\n";
            for d in &c.conditions {
                s += &format!(
                    "| {} | {} | {:.2e} | {} | {:.2e} | {} |\n",
                    d.condition, d.rows, d.max_abs, d.worst, d.max_rel, d.worst_rel
                );
            }
            if let Some(chi) = c.chi {
                s += &format!("\nchi = ({:.6e}, {:.6e})\n", chi[0], chi[1]);
            }
            s += &format!("\nWhat it means: {}.\n", c.meaning);
        }
        let w = &self.switching;
        s += &format!(
            "\n## 5. Switching sensitivity\n\n{} steps would gain (first order) by driving another plant; the largest gain is {:.3e} at step {} (drive `{}`); the positive gains add up to {:.3e} of the cost. These are estimates for single-step changes of the schedule, which no small perturbation can make.\n",
            w.steps_that_gain, w.max_gain, w.max_gain_step, w.max_gain_plant, w.total_gain_relative
        );
        if let Some(j) = solve {
            s += "\n## Solver statistics\n\n";
            s += &format!(
                "Method `{}`, status `{}`, objective {}, lower bound {}, gap {}, {} Ipopt iterations, {:.3} s wall.\n\n",
                j["method"].as_str().unwrap_or(""),
                j["status"].as_str().unwrap_or(""),
                j["objective"],
                j["lower_bound"],
                j["gap"],
                j["iterations"],
                j["wall_seconds"].as_f64().unwrap_or(f64::NAN)
            );
            s += "| phase | status | Ipopt status | iterations | inertia corrections | objective | wall [s] | callbacks [s] |\n|---|---|---|---|---|---|---|---|\n";
            for ph in j["phases"].as_array().into_iter().flatten() {
                s += &format!(
                    "| {} | {} | {} | {} | {} | {:.6e} | {:.3} | {:.3} |\n",
                    ph["name"].as_str().unwrap_or(""),
                    ph["status"].as_str().unwrap_or(""),
                    ph["ipopt_status"].as_str().unwrap_or(""),
                    ph["iterations"],
                    ph["regularized_iterations"],
                    ph["objective"].as_f64().unwrap_or(f64::NAN),
                    ph["wall_seconds"].as_f64().unwrap_or(f64::NAN),
                    ph["callback_seconds"].as_f64().unwrap_or(f64::NAN)
                );
            }
        }
        if !figures.is_empty() {
            s += "\n## Figures\n\n";
            for f in figures {
                s += &format!("- [{f}]({f})\n");
            }
        } else {
            s += &format!("\nFigures: run `mux-ocp plot {traj_name}` to draw them beside the trajectory.\n");
        }
        s
    }
}
