//! Running the methods: one Ipopt solve per phase with progress and an honest status, and
//! the default pipeline relax -> round -> schedule -> improve.

use super::build::{Built, Formulation, build, initial_guess};
use super::rounding;
use super::switching;
use crate::ipopt::{self, OptValue, ReturnCode};
use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use serde::Serialize;
use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Set by the SIGINT handler; every Ipopt run stops at its next iteration.
pub static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Outcome of one solve, separate from Ipopt's code (which is kept too).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SolveStatus {
    /// Ipopt converged to the requested tolerance.
    Solved,
    /// Ipopt stopped at its "acceptable" tolerance: not converged.
    Acceptable,
    /// Ipopt reports the problem (locally) infeasible.
    Infeasible,
    /// Iteration limit.
    MaxIter,
    /// CPU-time limit.
    TimeLimit,
    /// Restoration phase failed.
    RestorationFailed,
    /// Stopped by Ctrl-C.
    Interrupted,
    /// Other failure to converge.
    NotConverged,
    /// Setup or evaluation error.
    Error,
}

impl SolveStatus {
    /// From Ipopt's code.
    pub fn from_code(c: ReturnCode) -> Self {
        use ReturnCode::*;
        match c {
            SolveSucceeded => SolveStatus::Solved,
            SolvedToAcceptableLevel => SolveStatus::Acceptable,
            InfeasibleProblemDetected => SolveStatus::Infeasible,
            MaximumIterationsExceeded => SolveStatus::MaxIter,
            MaximumCpuTimeExceeded => SolveStatus::TimeLimit,
            RestorationFailed => SolveStatus::RestorationFailed,
            UserRequestedStop if INTERRUPTED.load(Ordering::SeqCst) => SolveStatus::Interrupted,
            SearchDirectionBecomesTooSmall | DivergingIterates | UserRequestedStop | FeasiblePointFound => {
                SolveStatus::NotConverged
            }
            _ => SolveStatus::Error,
        }
    }
    /// Converged?
    pub fn is_solved(&self) -> bool {
        *self == SolveStatus::Solved
    }
    /// snake_case name.
    pub fn name(&self) -> String {
        serde_json::to_value(self)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default()
    }
}

/// Statistics of one phase.
#[derive(Debug, Clone, Serialize)]
pub struct Phase {
    /// Phase name (relax, round, schedule, improve-k, zstate, mpcc-eps, ...).
    pub name: String,
    /// Status.
    pub status: SolveStatus,
    /// Ipopt's return code name.
    pub ipopt_status: String,
    /// Ipopt iterations.
    pub iterations: usize,
    /// Iterations with an inertia correction (regularized KKT matrix).
    pub regularized_iterations: usize,
    /// Objective recomputed from the result (physical units).
    pub objective: f64,
    /// Wall seconds.
    pub wall_seconds: f64,
    /// Seconds inside our function/derivative callbacks.
    pub callback_seconds: f64,
    /// Variables / constraints of the NLP.
    pub variables: usize,
    /// Constraints.
    pub constraints: usize,
    /// Relaxation: the iteration after which its Hessian dropped the w v curvature (after
    /// Ipopt's first inertia correction), if it did.
    pub hessian_convexified_at: Option<usize>,
    /// Factorizations, solves and perturbed pivots of the `ldl` linear solver (null with MUMPS).
    pub ldl: Option<crate::ipopt::ma27::Counts>,
}

/// Options for every Ipopt run.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Ipopt options (after defaults).
    pub ipopt: Vec<(String, OptValue)>,
    /// Ipopt's full log.
    pub log: ipopt::LogTarget,
    /// No progress on stderr.
    pub quiet: bool,
    /// Pipeline: switching improvement after the fixed-schedule solve.
    pub improve: bool,
}

/// Up to this many plants MUMPS runs with the settings chosen for small fleets (QAMD ordering;
/// unscaled relaxation and fixed-schedule solves); larger fleets keep MUMPS' automatic choices.
pub const MUMPS_SMALL_FLEET: usize = 4;

/// Error that stops a run before a result exists.
#[derive(Debug)]
pub struct RunError(pub String);

/// One NLP solve from a physical starting point.
pub fn solve_phase(
    ens: &Ensemble,
    name: &str,
    form: &Formulation,
    start: &Trajectory,
    opts: &RunOptions,
    warm: bool,
) -> Result<(Trajectory, Phase, Built, ipopt::Solution), RunError> {
    let t0 = Instant::now();
    solve_built(ens, name, form, build(ens, form), start, opts, warm, t0)
}

/// [`solve_phase`] from `start`, or from the initial guess, worked out while the NLP is built
/// (on the helper thread: both take about a millisecond at N = 1170). `then` runs once both
/// are done, before the solve starts; its result comes back with the solve's.
fn solve_from<P>(
    ens: &Ensemble,
    name: &str,
    form: &Formulation,
    start: Option<&Trajectory>,
    opts: &RunOptions,
    warm: bool,
    then: impl FnOnce() -> P,
) -> Result<((Trajectory, Phase, Built, ipopt::Solution), P), RunError> {
    let t0 = Instant::now();
    let (b, guess) = crate::par::join(
        || build(ens, form),
        || start.cloned().unwrap_or_else(|| initial_guess(ens, None)),
    );
    let p = then();
    Ok((solve_built(ens, name, form, b, &guess, opts, warm, t0)?, p))
}

/// [`solve_phase`] with the NLP built (`t0`: when the phase started).
#[allow(clippy::too_many_arguments)]
fn solve_built(
    ens: &Ensemble,
    name: &str,
    form: &Formulation,
    mut b: Built,
    start: &Trajectory,
    opts: &RunOptions,
    warm: bool,
    t0: Instant,
) -> Result<(Trajectory, Phase, Built, ipopt::Solution), RunError> {
    let x0 = b.nlp.to_scaled(&b.pack(ens, start));
    b.nlp.convexify_on_inertia = *form == Formulation::Relax
        && ens.solver.relax_hessian.unwrap_or_default() == crate::scenario::RelaxHessian::Auto;
    let quiet = opts.quiet;
    let pname = name.to_string();
    let mut last = Instant::now() - std::time::Duration::from_secs(1);
    b.nlp.on_iter = Some(Box::new(move |it: &ipopt::IterInfo| {
        if !quiet && last.elapsed().as_secs_f64() >= 0.2 {
            last = Instant::now();
            say!(
                "  [{pname}] iter {:>4}{} obj {:>11.4e}  inf_pr {:>8.1e}  inf_du {:>8.1e}  mu {:>7.1e}",
                it.iter,
                if it.alg_mod == 1 { "r" } else { " " },
                it.obj,
                it.inf_pr,
                it.inf_du,
                it.mu
            );
        }
        !INTERRUPTED.load(Ordering::SeqCst)
    }));
    let mut options = opts.ipopt.clone();
    // our per-formulation defaults; an option the user set in [solver.ipopt] wins
    let mut default = |k: &str, v: OptValue| {
        if !options.iter().any(|(kk, _)| kk == k) {
            options.push((k.into(), v));
        }
    };
    if *form == Formulation::Relax {
        // the relaxation is degenerate where w -> 0 (v undetermined) and Ipopt tends to stop at
        // its "acceptable" level; a bound needs a converged solve, so that exit is disabled
        default("acceptable_iter", OptValue::Int(0));
    }
    if matches!(form, Formulation::Relax | Formulation::Schedule(_)) {
        // the well-posed formulations need no forced iterative-refinement step (Ipopt still
        // refines when a residual is too large): callgrind, 12.6% fewer instructions on the
        // paper satellites, 7% on the vehicles, the same iterations and objectives on every
        // shipped scenario and benchmark case. Not for zstate/mpcc: their degenerate systems
        // need it (MPCC on 2 of 3 satellites, 20 s maneuver: 3617 iterations and 111 s without
        // it, 616 and 6 s with it)
        default("min_refinement_steps", OptValue::Int(0));
        // and refine only a solve whose residual is above 1e-6 of its scale, not 1e-10 (Ipopt's
        // default, made for solvers that pivot as they go): on the 25-run template sweep the
        // same iterations and objectives in 24 runs (the fourth rigid-body template 33 -> 36
        // relaxation iterations; at 1e-7 and 1e-8 it took 82 and 72), 13-25% fewer solves on
        // the paper satellites, callgrind 1129 -> 1056 M instructions at h = 0.1
        default("residual_ratio_max", OptValue::Num(1e-6));
        if ens.plants.len() <= MUMPS_SMALL_FLEET {
            // MUMPS unscaled (0) instead of its automatic choice (77): on degenerate
            // relaxations the automatic scaling leaves Ipopt correcting the inertia at nearly
            // every iteration. Measured (pipeline runs): template rigid_body with 4 plants
            // 917 -> 126 relaxation iterations (247 -> 18 s), bodies 1, 2, 4 of it 332 -> 39;
            // the shipped scenarios the same iterations and costs, as fast or faster (rigid
            // bodies 2.12 -> 1.68 s); satellite pair N = 100,000 relaxation 55-70 -> 48 s;
            // worse: the 3-satellite template (0.5 -> 1.0 s, 39 -> 33 iterations but more
            // corrections). Not from 5 plants on: fleet M = 16 then takes over 120 s, not 18 s
            default("mumps_scaling", OptValue::Int(0));
        }
    }
    if warm {
        default("mu_init", OptValue::Num(1e-6));
        default("warm_start_init_point", OptValue::Str("yes".into()));
        // fixed-schedule solves start 1e-6 inside their bounds, primal and dual: from 1e-9 the
        // first steps are cut to ~1e-5 by the fraction-to-boundary rule. Measured on the
        // shipped scenarios: vehicles 105 -> 49 schedule + improvement iterations (1.43 ->
        // 0.69 s, same schedule and cost to 6e-10), the others within +-2 iterations.
        // MPCC and zstate warm starts keep 1e-9 (MPCC with 1e-6: the vehicles' homotopy ends in
        // a restoration failure at eps 1e-7, where 1e-9 solves every stage)
        let push = if matches!(form, Formulation::Schedule(_)) {
            1e-6
        } else {
            1e-9
        };
        default("warm_start_bound_push", OptValue::Num(push));
        default("warm_start_mult_bound_push", OptValue::Num(push));
        default("bound_push", OptValue::Num(1e-9));
    }
    let log = ipopt::LogTarget {
        label: format!("phase {name}"),
        ..opts.log.clone()
    };
    let sol = ipopt::solve(&mut b.nlp, &x0, &options, &log).map_err(|e| RunError(e.to_string()))?;
    let xp = b.nlp.to_physical(&sol.x);
    let mut traj = b.unpack(ens, &xp);
    if let Formulation::Schedule(mask) = form {
        // inactive controls are exactly zero (their bounds are [0, 0]); keep them so
        for (t, row) in mask.iter().enumerate() {
            for (i, on) in row.iter().enumerate() {
                if !on {
                    traj.u[i][t].iter_mut().for_each(|v| *v = 0.0);
                }
            }
        }
    }
    let phase = Phase {
        name: name.into(),
        status: SolveStatus::from_code(sol.code),
        ipopt_status: sol.code.name(),
        iterations: sol.iterations,
        regularized_iterations: sol.regularized_iterations,
        objective: b.nlp.objective_physical(&xp),
        wall_seconds: t0.elapsed().as_secs_f64(),
        callback_seconds: sol.callback_seconds,
        variables: b.nlp.scale.len(),
        constraints: b.nlp.gl.len(),
        hessian_convexified_at: b.nlp.convexified_at,
        ldl: sol.ldl,
    };
    if !opts.quiet {
        say!(
            "  [{}] {} after {} iterations, objective {:.6e}, {:.3} s",
            phase.name,
            phase.status.name(),
            phase.iterations,
            phase.objective,
            phase.wall_seconds
        );
    }
    Ok((traj, phase, b, sol))
}

/// Euclidean adjoints xi[i][t] (physical cost units) from Ipopt's dynamics multipliers.
pub fn adjoints_from_solution(ens: &Ensemble, b: &Built, sol: &ipopt::Solution) -> Vec<Vec<Vec<f64>>> {
    let os = b.nlp.obj_scale;
    ens.plants
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let s = super::build::state_scale(p);
            (0..ens.n)
                .map(|t| {
                    (0..p.model.nx())
                        .map(|k| sol.mult_g[b.dyn_row[i][t] + k] / s[k] / os)
                        .collect()
                })
                .collect()
        })
        .collect()
}

/// Result of a method.
#[derive(Debug, Clone)]
pub struct MethodResult {
    /// Final trajectory.
    pub traj: Trajectory,
    /// Status of the final solve (worst relevant status).
    pub status: SolveStatus,
    /// Phases in order.
    pub phases: Vec<Phase>,
    /// Lower bound from the relaxation (a local bound), when computed.
    pub lower_bound: Option<f64>,
    /// Relaxed trajectory (with weights), when computed.
    pub relaxed: Option<Trajectory>,
    /// Adjoints xi from the last schedule solve, when available.
    pub adjoints: Option<Vec<Vec<Vec<f64>>>>,
    /// Steps changed by the improvement phase (accepted).
    pub improved_steps: usize,
}

/// Rounding settings.
#[derive(Debug, Clone, Copy, Default)]
pub struct RoundOptions {
    /// CIA limits; None: sum-up rounding.
    pub cia: Option<rounding::CiaLimits>,
}

/// The paper's z-state NLP from `start` (or the boundary-condition guess).
pub fn zstate(ens: &Ensemble, start: Option<&Trajectory>, opts: &RunOptions) -> Result<MethodResult, RunError> {
    let ((traj, ph, _, _), ()) = solve_from(ens, "zstate", &Formulation::ZState, start, opts, start.is_some(), || ())?;
    Ok(MethodResult {
        traj,
        status: ph.status,
        phases: vec![ph],
        lower_bound: None,
        relaxed: None,
        adjoints: None,
        improved_steps: 0,
    })
}

/// Scholtes homotopy on the pairwise complementarity form.
pub fn mpcc(ens: &Ensemble, start: Option<&Trajectory>, opts: &RunOptions) -> Result<MethodResult, RunError> {
    let mut cur = start.cloned().unwrap_or_else(|| initial_guess(ens, None));
    let mut phases = vec![];
    let mut status = SolveStatus::Solved;
    let mut warm = start.is_some();
    // eps_k = 1e-4, 1e-5, ..., 1e-14 on products of squared scaled control norms
    for k in 0..11 {
        let eps = 10f64.powi(-4 - k);
        let (traj, ph, _, _) = solve_phase(
            ens,
            &format!("mpcc-eps{eps:.0e}"),
            &Formulation::Mpcc(eps),
            &cur,
            opts,
            warm,
        )?;
        status = ph.status;
        phases.push(ph);
        if !status.is_solved() {
            if INTERRUPTED.load(Ordering::SeqCst) {
                cur = traj;
                break;
            }
            cur = traj;
            break;
        }
        cur = traj;
        warm = true;
    }
    Ok(MethodResult {
        traj: cur,
        status,
        phases,
        lower_bound: None,
        relaxed: None,
        adjoints: None,
        improved_steps: 0,
    })
}

/// The relaxation alone.
pub fn relax(ens: &Ensemble, start: Option<&Trajectory>, opts: &RunOptions) -> Result<MethodResult, RunError> {
    let ((traj, ph, _, _), ()) = solve_from(ens, "relax", &Formulation::Relax, start, opts, false, || ())?;
    let lb = ph.status.is_solved().then_some(ph.objective);
    Ok(MethodResult {
        traj: traj.clone(),
        status: ph.status,
        phases: vec![ph],
        lower_bound: lb,
        relaxed: Some(traj),
        adjoints: None,
        improved_steps: 0,
    })
}

/// A fixed-schedule solve, then switching improvements while the cost drops. `built`: the
/// schedule's NLP when it is already built (for `mask`).
#[allow(clippy::too_many_arguments)]
pub fn schedule(
    ens: &Ensemble,
    mask: Vec<Vec<bool>>,
    start: &Trajectory,
    opts: &RunOptions,
    improve: bool,
    lower_bound: Option<f64>,
    phases: &mut Vec<Phase>,
    built: Option<Built>,
) -> Result<(Trajectory, SolveStatus, Option<Vec<Vec<Vec<f64>>>>, usize), RunError> {
    let form = Formulation::Schedule(mask.clone());
    let (mut traj, ph, mut b, sol) = match built {
        Some(b) => solve_built(ens, "schedule", &form, b, start, opts, true, Instant::now())?,
        None => solve_phase(ens, "schedule", &form, start, opts, true)?,
    };
    let mut status = ph.status;
    let mut best_obj = ph.objective;
    phases.push(ph);
    let mut adj = status.is_solved().then(|| adjoints_from_solution(ens, &b, &sol));
    let mut mask = mask;
    let mut changed = 0;
    if improve && status.is_solved() {
        let mut round = 0;
        // batch size: start small (first-order gains overestimate large batches), double on
        // success, halve on failure
        let mut k_take = (ens.n / 100).max(1);
        let gap_ok = |obj: f64| lower_bound.is_some_and(|lb| (obj - lb) <= 1e-5 * obj.abs());
        // schedules already solved: none of them beats the current one, so a proposal that
        // leads back to one (the first-order gains can undo an accepted swap) is not re-solved
        let mut seen: HashSet<Vec<Vec<bool>>> = HashSet::from([mask.clone()]);
        while round < 6 && !INTERRUPTED.load(Ordering::SeqCst) {
            let Some(xi) = adj.as_ref() else { break };
            let gains = switching::gains(ens, &traj, xi);
            // with the gap already closed only steps with fewer than m plants driven are
            // worth filling (an idle step with a positive gain fails certificate C)
            let closed = gap_ok(best_obj);
            let mut cand: Vec<&switching::SwitchGain> = gains
                .iter()
                .filter(|g| g.gain > 1e-9 * best_obj.abs().max(1e-300))
                .filter(|g| !closed || traj.active(g.t).len() < ens.m)
                .collect();
            cand.sort_by(|a, b| b.gain.partial_cmp(&a.gain).unwrap_or(std::cmp::Ordering::Equal));
            if cand.is_empty() {
                break;
            }
            let take = cand.len().min(k_take);
            let mut m2 = mask.clone();
            let mut start2 = traj.clone();
            for g in &cand[..take] {
                // the driven plant the gain was computed against (the weakest; m = 1: the only one)
                if let Some(w) = g.replaces {
                    m2[g.t][w] = false;
                    start2.u[w][g.t].iter_mut().for_each(|v| *v = 0.0);
                }
                m2[g.t][g.best] = true;
                start2.u[g.best][g.t] = g.control.clone();
            }
            if !seen.insert(m2.clone()) {
                if take <= 1 {
                    break;
                }
                k_take = take / 2;
                continue;
            }
            round += 1;
            // the same NLP with the new schedule's control bounds (Built::set_schedule) instead
            // of a new build
            b.set_schedule(ens, &m2);
            let (t2, ph2, b2, sol2) = solve_built(
                ens,
                &format!("improve-{round}"),
                &Formulation::Schedule(m2.clone()),
                b,
                &start2,
                opts,
                true,
                Instant::now(),
            )?;
            b = b2;
            let ok = ph2.status.is_solved() && ph2.objective < best_obj;
            let obj2 = ph2.objective;
            phases.push(ph2);
            if ok {
                best_obj = obj2;
                traj = t2;
                mask = m2;
                changed += take;
                adj = Some(adjoints_from_solution(ens, &b, &sol2));
                status = SolveStatus::Solved;
                k_take = take * 2;
            } else {
                if take <= 1 {
                    break;
                }
                k_take = take / 2;
            }
        }
    }
    Ok((traj, status, adj, changed))
}

/// Up to this many plant-steps (N times M) the pipeline builds the fixed-schedule NLP while
/// the relaxation runs (about 10 MB of NLP at the limit).
pub const PREBUILD_MAX_STEPS: usize = 20_000;

/// Default pipeline: relax -> round -> schedule -> improve (the last unless `opts.improve` is
/// false).
///
/// `relaxed_ready` gets the relaxed trajectory as soon as the relaxation has ended (unless it
/// was interrupted), while the later phases are still to run (`solve` starts writing its file).
pub fn pipeline(
    ens: &Ensemble,
    start: Option<&Trajectory>,
    opts: &RunOptions,
    round: RoundOptions,
    relaxed_ready: &mut dyn FnMut(&Trajectory),
) -> Result<MethodResult, RunError> {
    let mut phases = vec![];
    // the schedule's NLP does not depend on the schedule but for its control bounds: built on
    // the helper while Ipopt sets up the relaxation (it has nothing to do then), with every
    // plant driven, and given the rounded schedule's bounds later (Built::set_schedule).
    // Paper satellites at h = 0.1: from the relaxation's end to the schedule's solve 2.0-2.4
    // -> 0.8-1.0 ms, the relaxation's setup unchanged (3.5-4.0 ms to its first factorization).
    // Not for large horizons, where the NLP held through the relaxation would add to its peak
    // memory (about 250 MiB at N = 100,000) and its build is a small part of the run
    let ahead = ens.n * ens.plants.len() <= PREBUILD_MAX_STEPS;
    let ((relaxed, ph, _, _), template) = solve_from(ens, "relax", &Formulation::Relax, start, opts, false, || {
        ahead.then(|| {
            let ens = ens.clone();
            let all = vec![vec![true; ens.plants.len()]; ens.n];
            crate::par::spawn(move || {
                let mut b = build(&ens, &Formulation::Schedule(all));
                b.nlp.prepare();
                b
            })
        })
    })?;
    let relax_ok = ph.status.is_solved();
    let lb = relax_ok.then_some(ph.objective);
    let relax_status = ph.status;
    phases.push(ph);
    if relax_status == SolveStatus::Interrupted {
        return Ok(MethodResult {
            traj: relaxed.clone(),
            status: relax_status,
            phases,
            lower_bound: None,
            relaxed: Some(relaxed),
            adjoints: None,
            improved_steps: 0,
        });
    }
    relaxed_ready(&relaxed);
    let t0 = Instant::now();
    let w = relaxed.w.clone().unwrap_or_default();
    let mask = match round.cia {
        Some(l) => rounding::cia(&w, l)
            .ok_or_else(|| RunError("the switch/dwell limits cannot be met on this horizon".into()))?,
        None => rounding::sum_up(&w, ens.m),
    };
    let dev = rounding::max_deviation(&w, &mask);
    phases.push(Phase {
        name: if round.cia.is_some() {
            "round-cia".into()
        } else {
            "round-sur".into()
        },
        status: SolveStatus::Solved,
        ipopt_status: String::new(),
        iterations: 0,
        regularized_iterations: 0,
        objective: dev,
        wall_seconds: t0.elapsed().as_secs_f64(),
        callback_seconds: 0.0,
        variables: 0,
        constraints: 0,
        hessian_convexified_at: None,
        ldl: None,
    });
    // start the schedule solve from the relaxed trajectory with inactive controls zeroed
    let mut start2 = relaxed.clone();
    start2.w = None;
    for (t, row) in mask.iter().enumerate() {
        for (i, on) in row.iter().enumerate() {
            if !on {
                start2.u[i][t].iter_mut().for_each(|v| *v = 0.0);
            } else if let Some(wv) = relaxed.w.as_ref() {
                // on an active step the plant gets the relaxed effect w v: start from v
                let wi = wv[i][t].max(1e-3);
                let p = &ens.plants[i];
                for (k, v) in start2.u[i][t].iter_mut().enumerate() {
                    *v = (*v / wi).clamp(p.ulo[k], p.uhi[k]);
                }
            }
        }
    }
    let built = template.map(|p| {
        let mut b = p.wait();
        b.set_schedule(ens, &mask);
        b
    });
    let (traj, status, adj, changed) = schedule(ens, mask, &start2, opts, opts.improve, lb, &mut phases, built)?;
    Ok(MethodResult {
        traj,
        status,
        phases,
        lower_bound: lb,
        relaxed: Some(relaxed),
        adjoints: adj,
        improved_steps: changed,
    })
}
