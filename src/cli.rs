//! Command line: arguments -> a resolved run, the subcommands, JSON and exit codes
//! (0 success, 1 ran but the result is not what was asked, 2 bad input or usage, 130
//! interrupted: Ctrl-C, SIGTERM or SIGHUP).

use crate::ipopt::OptValue;
use crate::mux::build::initial_guess;
use crate::mux::pipeline::{self, INTERRUPTED, MethodResult, RoundOptions, RunOptions, SolveStatus};
use crate::mux::rounding::CiaLimits;
use crate::output::{self, csvio};
use crate::scenario::{self, Ensemble, InputError};
use crate::verify;
use clap::{Parser, Subcommand};
use serde_json::{Value, json};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// Optimal multiplexed control of plant ensembles on matrix Lie groups.
#[derive(Parser, Debug)]
#[command(
    name = "mux-ocp",
    version,
    about,
    long_about = None,
    after_help = "Exit codes: 0 success (converged, feasible, multiplexed / verdict pass); 1 ran, but the result is not that; 2 bad input or usage; 130 interrupted (Ctrl-C, SIGTERM, SIGHUP).\nThe README is the manual: scenario keys, output columns and fields, how to read the verify report."
)]
pub struct Cli {
    /// Subcommand.
    #[command(subcommand)]
    pub cmd: Cmd,
}

/// Subcommands.
#[derive(Subcommand, Debug)]
pub enum Cmd {
    /// Solve a scenario and write DIR/<stem>.csv and DIR/<stem>.json.
    ///
    /// Examples:
    #[command(verbatim_doc_comment)]
    ///   mux-ocp solve scenarios/two_satellites.toml --out-dir out
    ///   mux-ocp solve scenarios/two_satellites.toml --method zstate --json
    Solve(SolveArgs),
    /// Check a trajectory CSV: primal checks and optimality certificates.
    ///
    /// Example: mux-ocp verify out/two_satellites.csv --json
    Verify(VerifyArgs),
    /// Validate a scenario without solving (every message solve would give).
    ///
    /// Example: mux-ocp check scenarios/*.toml
    Check {
        /// Scenario files.
        #[arg(required = true)]
        scenarios: Vec<PathBuf>,
    },
    /// List the models, their parameters, components and CSV columns.
    ///
    /// Example: mux-ocp models
    Models,
    /// Draw SVG figures of a trajectory (controls with the schedule, states with bounds,
    /// group states, and adjoints/switching gains when --adjoints is given).
    ///
    /// Example: mux-ocp plot out/two_satellites.csv -o out/figures
    Plot(PlotArgs),
    /// Write a commented template scenario that solves as is.
    ///
    /// Example: mux-ocp init satellite --plants 3 -o my.toml
    Init(InitArgs),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    ///
    /// Example: mux-ocp completions bash > /etc/bash_completion.d/mux-ocp
    Completions {
        /// Shell.
        shell: clap_complete::Shell,
    },
}

/// `plot` arguments.
#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// Trajectory CSV.
    pub trajectory: PathBuf,
    /// Output folder (default: beside the CSV).
    #[arg(short = 'o', long)]
    pub out_dir: Option<PathBuf>,
    /// Scenario (default: the copy in <stem>.json beside the CSV).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Adjoints CSV from `verify --adjoints` (adds the adjoint and switching-gain figure).
    #[arg(long)]
    pub adjoints: Option<PathBuf>,
}

/// `init` arguments.
#[derive(clap::Args, Debug)]
pub struct InitArgs {
    /// Model: satellite, uw_vehicle, rigid_body or linear.
    pub model: String,
    /// Number of plants.
    #[arg(long, default_value_t = 2)]
    pub plants: usize,
    /// Write to this file (refuses to overwrite an existing one) instead of stdout.
    #[arg(short = 'o', long)]
    pub output: Option<PathBuf>,
}

/// `solve` arguments.
#[derive(clap::Args, Debug)]
pub struct SolveArgs {
    /// Scenario file(s); several make a batch run (one child process per scenario).
    #[arg(required = true)]
    pub scenarios: Vec<PathBuf>,
    /// Parallel jobs for a batch run.
    #[arg(long, short = 'j', default_value_t = 1)]
    pub jobs: usize,
    /// Skip the verification of the result (its JSON then has no `verify`).
    #[arg(long)]
    pub no_verify: bool,
    /// Also draw the SVG figures beside the outputs.
    #[arg(long)]
    pub plot: bool,
    /// Output file stem (default: the scenario file's stem).
    #[arg(long, hide = true)]
    pub stem: Option<String>,
    /// Output folder (created if missing).
    #[arg(long, default_value = "out")]
    pub out_dir: PathBuf,
    /// Method: pipeline (default), relax, schedule, zstate, mpcc. Overrides [solver].method.
    #[arg(long)]
    pub method: Option<String>,
    /// Pipeline without the switching-improvement phase (the paper's relax -> round ->
    /// schedule). Overrides [solver].improve.
    #[arg(long)]
    pub no_improve: bool,
    /// One JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Start from this trajectory CSV (its schedule and states).
    #[arg(long)]
    pub warm_start: Option<PathBuf>,
    /// Schedule for --method schedule: a trajectory CSV whose `active` column (or nonzero
    /// controls) gives the plant driven at each step.
    #[arg(long)]
    pub schedule: Option<PathBuf>,
    /// Maximum number of schedule switches (rounding by combinatorial integral approximation).
    #[arg(long)]
    pub max_switches: Option<usize>,
    /// Minimum dwell (steps) of every activation (rounding by CIA).
    #[arg(long)]
    pub min_dwell: Option<usize>,
    /// CPU-time limit per Ipopt run, seconds.
    #[arg(long)]
    pub time_limit: Option<f64>,
    /// Keep Ipopt's full output (every phase, each under a header line) in this file; replaced if it exists.
    #[arg(long)]
    pub ipopt_log: Option<PathBuf>,
    /// Detail of the --ipopt-log file: Ipopt's print level, 1-12 (7 adds, with MUMPS, one line per MUMPS
    /// analysis, factorization and solve).
    #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(i32).range(1..=12))]
    pub ipopt_log_level: i32,
    /// No progress on stderr.
    #[arg(long, short)]
    pub quiet: bool,
}

/// `verify` arguments.
#[derive(clap::Args, Debug)]
pub struct VerifyArgs {
    /// Trajectory CSV.
    pub trajectory: PathBuf,
    /// Scenario (default: the copy recorded in <stem>.json beside the CSV).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// Primal feasibility tolerance (absolute).
    #[arg(long, default_value_t = 1e-7)]
    pub tol: f64,
    /// Certificate tolerance (relative residual).
    #[arg(long, default_value_t = 1e-4)]
    pub cert_tol: f64,
    /// Certificate the verdict is judged on: A (Theorem 1, normal) or C (schedule-conditioned).
    #[arg(long, default_value = "C")]
    pub certificate: String,
    /// Write the reconstructed multipliers and switching gains per step to this CSV.
    #[arg(long)]
    pub adjoints: Option<PathBuf>,
    /// Write a Markdown verification report to this file.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// Exit: bad input.
pub const EXIT_INPUT: u8 = 2;

/// Entry point of the binary.
pub fn main() -> ExitCode {
    crate::heap::prepare();
    // a panic is a bug: say so in one line instead of Rust's default report
    std::panic::set_hook(Box::new(|info| {
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_default();
        let at = info
            .location()
            .map(|l| format!(" at {}:{}", l.file(), l.line()))
            .unwrap_or_default();
        say!("mux-ocp: internal error (a bug; please report it with the input that caused it): {msg}{at}");
    }));
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { EXIT_INPUT } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    // SIGINT (Ctrl-C), SIGTERM (`timeout`, a CI runner cancelling a job) and SIGHUP alike: a
    // solve stops at its next iteration and writes the iterate there, a batch passes it on to
    // the solves it runs and starts no more; a second signal, or the first in a command that
    // has nothing to stop, is an exit at once, without the files not yet in place
    let _ = ctrlc::set_handler(|| {
        let again = INTERRUPTED.swap(true, Ordering::SeqCst);
        signal_children();
        if again || !STOPS_AT_ITERATION.load(Ordering::SeqCst) {
            output::remove_staged();
            std::process::exit(130);
        }
    });
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            say!("mux-ocp: {e}");
            ExitCode::from(EXIT_INPUT)
        }
    }
}

/// The command in progress stops at a solve's next iteration when interrupted (solve, batch);
/// the others exit at the signal.
static STOPS_AT_ITERATION: AtomicBool = AtomicBool::new(false);

/// The solves a batch runs (process ids; each in a process group of its own, so that a
/// terminal's Ctrl-C reaches them only through here, once).
static CHILDREN: std::sync::Mutex<Vec<u32>> = std::sync::Mutex::new(Vec::new());

/// Pass an interruption on to the batch's running solves (SIGINT: each stops at its next
/// iteration and writes its iterate; a second one exits at once).
fn signal_children() {
    for &pid in children().iter() {
        // SAFETY: kill(2) on a child of ours that has not been reaped yet (it leaves the list
        // before `run_child` reaps it), so the id is still its own
        unsafe { libc::kill(pid as libc::pid_t, libc::SIGINT) };
    }
}

/// [`CHILDREN`], locked (a worker that panicked holding it left a list still right).
fn children() -> std::sync::MutexGuard<'static, Vec<u32>> {
    CHILDREN.lock().unwrap_or_else(|e| e.into_inner())
}

/// All of `p` (a child's stdout or stderr), read on a thread of its own.
fn drain<R: std::io::Read + Send + 'static>(p: Option<R>) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut v = Vec::new();
        if let Some(mut p) = p {
            let _ = p.read_to_end(&mut v);
        }
        v
    })
}

/// Run one solve of a batch: its exit code, stdout and stderr; None when the batch was
/// interrupted before it started. The child is listed in [`CHILDREN`] from its start until it
/// has exited and before it is reaped.
fn run_child(mut cmd: std::process::Command) -> std::io::Result<Option<(std::process::ExitStatus, Vec<u8>, Vec<u8>)>> {
    use std::os::unix::process::CommandExt;
    use std::process::Stdio;
    cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).process_group(0);
    // the child is told when the batch is gone, however the batch ended (its own process
    // group no longer shares a `kill -9 -PGID` or an out-of-memory kill of the batch):
    // SIGUSR1, which a solve takes as an interruption however often it comes ([`batch_gone`];
    // the kernel sends the signal again each time the child passes to another of the batch's
    // threads as they die, and a second SIGTERM would be an exit at once)
    let batch = std::process::id() as libc::pid_t;
    // SAFETY: only async-signal-safe calls (prctl, getppid) between fork and exec
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGUSR1) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // the batch died before the request took effect
            if libc::getppid() != batch {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
    let mut child = {
        // checked and started under the lock: a signal that comes meanwhile is passed on to
        // this child once it is listed, one that came before starts nothing
        let mut list = children();
        if INTERRUPTED.load(Ordering::SeqCst) {
            return Ok(None);
        }
        let c = cmd.spawn()?;
        list.push(c.id());
        c
    };
    let pid = child.id();
    let (out, err) = (drain(child.stdout.take()), drain(child.stderr.take()));
    // wait for the exit without reaping (the id stays the child's), unlist it, then reap
    // SAFETY: waitid(2) with WNOWAIT on our own child; `info` is written by the kernel
    unsafe {
        let mut info: libc::siginfo_t = std::mem::zeroed();
        while libc::waitid(libc::P_PID, pid as libc::id_t, &mut info, libc::WEXITED | libc::WNOWAIT) != 0
            && std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted
        {}
    }
    children().retain(|&p| p != pid);
    let status = child.wait()?;
    let (out, err) = (out.join().unwrap_or_default(), err.join().unwrap_or_default());
    Ok(Some((status, out, err)))
}

/// SIGUSR1 in a solve: the batch that started it is gone; stop at the next iteration as on a
/// first Ctrl-C (a store to an atomic: async-signal-safe), however often it comes.
extern "C" fn batch_gone(_: libc::c_int) {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Install [`batch_gone`] for SIGUSR1.
fn on_batch_gone() {
    // SAFETY: installs a handler that only stores to an atomic
    unsafe {
        let mut sa: libc::sigaction = std::mem::zeroed();
        sa.sa_sigaction = batch_gone as extern "C" fn(libc::c_int) as libc::sighandler_t;
        sa.sa_flags = libc::SA_RESTART;
        libc::sigemptyset(&mut sa.sa_mask);
        libc::sigaction(libc::SIGUSR1, &sa, std::ptr::null_mut());
    }
}

/// Run a parsed command; Err is a bad input (exit 2).
pub fn run(cli: Cli) -> Result<u8, InputError> {
    match cli.cmd {
        Cmd::Solve(a) => {
            STOPS_AT_ITERATION.store(true, Ordering::SeqCst);
            on_batch_gone();
            if a.scenarios.len() == 1 && a.jobs <= 1 {
                solve(a)
            } else {
                batch(a)
            }
        }
        Cmd::Plot(a) => plot_cmd(a),
        Cmd::Init(a) => init_cmd(a),
        Cmd::Completions { shell } => {
            use clap::CommandFactory;
            let mut cmd = Cli::command();
            let mut script = Vec::new();
            clap_complete::generate(shell, &mut cmd, "mux-ocp", &mut script);
            Ok(emit_code(&String::from_utf8_lossy(&script), 0))
        }
        Cmd::Verify(a) => verify_cmd(a),
        Cmd::Check { scenarios } => {
            for s in &scenarios {
                let e = scenario::load(s)?;
                ipopt_options(&e, None)?;
                say!(
                    "{}: ok ({} plants, N = {}, h = {}, m = {}, linear solver {})",
                    s.display(),
                    e.plants.len(),
                    e.n,
                    e.h,
                    e.m,
                    e.solver.linear_solver_name(e.plants.len())
                );
            }
            Ok(0)
        }
        Cmd::Models => {
            let mut s = String::new();
            for m in crate::plant::MODEL_DOCS {
                s += &format!("{} (group {}):\n", m.name, m.group);
                s += &format!("  parameters:      {}\n", m.params);
                s += &format!("  group keys:      {}\n", m.group_keys);
                s += &format!("  Euclidean state: {}\n", m.euclid);
                s += &format!("  controls:        {} (bounds required)\n", m.controls);
                s += &format!("  CSV columns:     <plant>.{{{}}}\n", m.columns);
            }
            Ok(emit_code(&s, 0))
        }
    }
}

fn input(msg: String) -> InputError {
    InputError(msg)
}

/// `s` on standard output ([`crate::say::out`]: a reader that has gone away takes what it
/// took); whether it was written, a failure said on stderr.
fn emit(s: &str) -> bool {
    match crate::say::out(s) {
        Ok(()) => true,
        Err(e) => {
            say!("mux-ocp: cannot write to standard output: {e}");
            false
        }
    }
}

/// [`emit`], then the exit code: `code`, or at least 1 when the data could not be written.
fn emit_code(s: &str, code: u8) -> u8 {
    if emit(s) { code } else { code.max(1) }
}

/// One JSON object and a newline on standard output ([`emit`]).
fn emit_json<T: serde::Serialize>(v: &T) -> bool {
    emit(&(serde_json::to_string(v).unwrap_or_default() + "\n"))
}

/// Ipopt options from the scenario and the command line, after our defaults.
fn ipopt_options(ens: &Ensemble, time_limit: Option<f64>) -> Result<Vec<(String, OptValue)>, InputError> {
    let s = &ens.solver;
    let mut o: Vec<(String, OptValue)> = vec![
        ("tol".into(), OptValue::Num(s.tol.unwrap_or(1e-8))),
        ("max_iter".into(), OptValue::Int(s.max_iter.unwrap_or(3000))),
        ("mu_strategy".into(), OptValue::Str("adaptive".into())),
    ];
    if s.uses_ldl(ens.plants.len()) {
        o.push(("linear_solver".into(), OptValue::Str(crate::ipopt::LDL.into())));
    } else {
        // MUMPS ordering, chosen from measurements (docs/speed.md, "The MUMPS run"): QAMD keeps
        // the time per iteration linear in N for small fleets, where MUMPS' automatic choice
        // grows superlinearly; from 5 plants on, the automatic choice is several times faster
        let small = ens.plants.len() <= crate::mux::pipeline::MUMPS_SMALL_FLEET;
        o.push(("mumps_pivot_order".into(), OptValue::Int(if small { 6 } else { 7 })));
    }
    if let Some(t) = time_limit.or(s.time_limit) {
        if !(t > 0.0 && t.is_finite()) {
            return Err(input(format!("time limit must be > 0 seconds, got {t}")));
        }
        o.push(("max_cpu_time".into(), OptValue::Num(t)));
    }
    let mut user = vec![];
    for (k, v) in &s.ipopt {
        let ov = match v {
            toml::Value::String(x) => OptValue::Str(x.clone()),
            toml::Value::Integer(i) => OptValue::Int(*i),
            toml::Value::Float(f) => OptValue::Num(*f),
            _ => {
                return Err(input(format!(
                    "{}{}: `solver.ipopt.{k}`: must be a string, integer or float",
                    ens.path.display(),
                    key_line(&ens.text, k)
                )));
            }
        };
        user.push((k.clone(), ov));
    }
    // ask Ipopt now, so that `check` gives the message and a solve never starts with a bad one
    let chosen = o.iter().find(|(k, _)| k == "linear_solver").map(|(_, v)| v);
    if let Err(r) = crate::ipopt::probe_options(&mut user, chosen) {
        let path = ens.path.display();
        return Err(input(match r.index {
            Some(i) => {
                let (k, v) = &user[i];
                let shown = match v {
                    OptValue::Str(x) => format!("{x:?}"),
                    OptValue::Int(x) => x.to_string(),
                    OptValue::Num(x) => format!("{x:?}"),
                };
                format!(
                    "{path}{}: `solver.ipopt.{k}` = {shown}: Ipopt rejects it: {}",
                    key_line(&ens.text, k),
                    r.why
                )
            }
            None => format!(
                "{path}: `solver.ipopt`: Ipopt refuses these options when a solve starts: {}",
                r.why
            ),
        }));
    }
    for (k, v) in user {
        o.retain(|(kk, _)| *kk != k);
        o.push((k, v));
    }
    Ok(o)
}

/// ", line L" of `key = ...` inside the scenario's `[solver.ipopt]` table (or anywhere, if the
/// table is written inline), for messages; empty when not found.
fn key_line(text: &str, key: &str) -> String {
    let is_key = |l: &str| {
        l.strip_prefix(key)
            .or_else(|| l.strip_prefix(&format!("\"{key}\"")))
            .is_some_and(|r| r.trim_start().starts_with('='))
    };
    let mut section = String::new();
    let mut anywhere = None;
    for (i, raw) in text.lines().enumerate() {
        let l = raw.trim();
        if l.starts_with('[') {
            section = l.trim_matches(|c| c == '[' || c == ']').trim().to_string();
            continue;
        }
        if section == "solver.ipopt" && is_key(l) {
            return format!(", line {}", i + 1);
        }
        if anywhere.is_none() && l.contains(key) && l.contains('=') {
            anywhere = Some(i + 1);
        }
    }
    anywhere.map(|n| format!(", line {n}")).unwrap_or_default()
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scenario".into())
}

fn solve(a: SolveArgs) -> Result<u8, InputError> {
    let t0 = Instant::now();
    crate::par::start();
    let scen_path = a.scenarios[0].clone();
    let ens = scenario::load(&scen_path)?;
    let method = a
        .method
        .clone()
        .or(ens.solver.method.clone())
        .unwrap_or_else(|| "pipeline".into());
    let valid = ["pipeline", "relax", "schedule", "zstate", "mpcc"];
    if !valid.contains(&method.as_str()) {
        return Err(input(format!("unknown method {method:?}; valid: {}", valid.join(", "))));
    }
    let opts = RunOptions {
        ipopt: ipopt_options(&ens, a.time_limit)?,
        log: crate::ipopt::LogTarget {
            file: a.ipopt_log.clone(),
            level: a.ipopt_log_level,
            label: String::new(),
        },
        quiet: a.quiet,
        improve: !a.no_improve && ens.solver.improve.unwrap_or(true),
    };
    let warm = match &a.warm_start {
        Some(p) => Some(csvio::read(p, &ens)?.0),
        None => None,
    };
    let cia = if a.max_switches.is_some() || a.min_dwell.is_some() {
        if ens.m != 1 {
            return Err(input("--max-switches/--min-dwell need max_active = 1".into()));
        }
        Some(CiaLimits {
            max_switches: a.max_switches,
            min_dwell: a.min_dwell.unwrap_or(1),
        })
    } else {
        None
    };
    std::fs::create_dir_all(&a.out_dir)
        .map_err(|e| input(format!("{}: cannot create output folder: {e}", a.out_dir.display())))?;
    if let Some(l) = &a.ipopt_log {
        // every phase appends its log to this file; start it empty
        std::fs::File::create(l).map_err(|e| input(format!("--ipopt-log {}: cannot write: {e}", l.display())))?;
    }
    if !a.quiet {
        say!(
            "mux-ocp: solving {} ({} plants, N = {}, h = {}) with method {method}",
            scen_path.display(),
            ens.plants.len(),
            ens.n,
            ens.h
        );
    }
    let st = a.stem.clone().unwrap_or_else(|| stem(&scen_path));
    // the relaxed trajectory's file, staged on the helper as soon as the relaxation ends (its
    // formatting, writing and flush then overlap the schedule phase; committed with the others
    // at the end). Small runs only, where the end of the run is a visible part of it
    let mut early: Option<crate::par::Pending<std::io::Result<output::Staged>>> = None;
    let mut stage_relaxed = |r: &crate::traj::Trajectory| {
        if ens.n * ens.plants.len() <= pipeline::PREBUILD_MAX_STEPS {
            let (ens, r) = (ens.clone(), r.clone());
            let dest = a.out_dir.join(format!("{st}.relaxed.csv"));
            early = Some(crate::par::spawn(move || {
                output::Staged::new(&dest, csvio::to_csv(&ens, &r).as_bytes()).and_then(output::Staged::flush)
            }));
        }
    };
    let res: Result<MethodResult, pipeline::RunError> = match method.as_str() {
        "zstate" => pipeline::zstate(&ens, warm.as_ref(), &opts),
        "mpcc" => pipeline::mpcc(&ens, warm.as_ref(), &opts),
        "relax" => pipeline::relax(&ens, warm.as_ref(), &opts),
        "schedule" => {
            let src = a.schedule.as_ref().or(a.warm_start.as_ref()).ok_or_else(|| {
                input("--method schedule needs --schedule FILE (a trajectory CSV) or --warm-start FILE".into())
            })?;
            let (st, _) = csvio::read(src, &ens)?;
            let mask = st.schedule();
            let start = warm.clone().unwrap_or_else(|| initial_guess(&ens, Some(&mask)));
            let mut phases = vec![];
            pipeline::schedule(&ens, mask, &start, &opts, false, None, &mut phases, None).map(
                |(traj, status, adj, _)| MethodResult {
                    traj,
                    status,
                    phases,
                    lower_bound: None,
                    relaxed: None,
                    adjoints: adj,
                    improved_steps: 0,
                },
            )
        }
        _ => pipeline::pipeline(&ens, warm.as_ref(), &opts, RoundOptions { cia }, &mut stage_relaxed),
    };
    // waited for here, whatever the result: a run that stops now must not leave its file behind
    let early = early.map(|p| p.wait());
    let res = match res {
        Ok(r) => r,
        Err(e) => {
            if e.0.contains("Ipopt rejected option") || e.0.contains("too large for Ipopt") {
                return Err(input(format!("{}: {}", scen_path.display(), e.0)));
            }
            say!("mux-ocp: {}", e.0);
            return Ok(1);
        }
    };
    let interrupted = res.status == SolveStatus::Interrupted || INTERRUPTED.load(Ordering::SeqCst);
    // an interrupted run writes its iterate at once: no verification
    let report =
        (!a.no_verify && !interrupted).then(|| verify::verify(&ens, &res.traj, verify::VerifyOptions::default(), 0.0));
    let primal = match &report {
        Some(r) => r.primal.clone(),
        None => verify::primal::check(&ens, &res.traj, 1e-7),
    };
    let csv_path = a.out_dir.join(format!("{st}.csv"));
    let json_path = a.out_dir.join(format!("{st}.json"));
    let mut relaxed_path = None;
    let objective = primal.cost;
    let gap = res.lower_bound.map(|lb| {
        if objective.abs() > 0.0 {
            (objective - lb) / objective.abs()
        } else {
            0.0
        }
    });
    let iterations: usize = res.phases.iter().map(|p| p.iterations).sum();
    let status = if interrupted {
        SolveStatus::Interrupted
    } else {
        res.status
    };
    let ok = status.is_solved() && primal.feasible && primal.multiplexed;
    let wall = t0.elapsed().as_secs_f64();
    let mut summary = json!({
        "scenario": ens.name,
        "scenario_file": scen_path.display().to_string(),
        "method": method,
        "linear_solver": ens.solver.linear_solver_name(ens.plants.len()),
        "status": status.name(),
        "result": if interrupted { "interrupted" } else if ok { "ok" } else { "not_ok" },
        "objective": objective,
        "lower_bound": res.lower_bound,
        "gap": gap,
        "multiplex_violation": primal.multiplex_violation,
        "max_dynamics_residual": primal.max_dynamics_residual,
        "feasible": primal.feasible,
        "multiplexed": primal.multiplexed,
        "switches": primal.switches,
        "improved_steps": res.improved_steps,
        "iterations": iterations,
        "wall_seconds": wall,
        "trajectory": csv_path.display().to_string(),
        "phases": res.phases,
        "primal": primal,
        "verify": report,
        "version": env!("CARGO_PKG_VERSION"),
    });
    // An interrupted run writes its iterate under separate names, so a complete earlier
    // result of the same scenario is never replaced by a partial one.
    let part = if interrupted { ".interrupted" } else { "" };
    let (csv_path, json_path) = if interrupted {
        (
            a.out_dir.join(format!("{st}.interrupted.csv")),
            a.out_dir.join(format!("{st}.interrupted.json")),
        )
    } else {
        (csv_path, json_path)
    };
    summary["trajectory"] = json!(csv_path.display().to_string());
    let mut outputs: Vec<(PathBuf, String)> = vec![];
    // the two trajectories are formatted at once (each about a millisecond at N = 1170), the
    // relaxed one unless it is staged already; the final one alone in two halves (to_csv)
    let (relaxed_csv, traj_csv) = match res.relaxed.as_ref().filter(|_| method != "relax" && early.is_none()) {
        Some(r) => {
            let (r, t) = crate::par::join(|| csvio::to_csv(&ens, r), || csvio::to_csv(&ens, &res.traj));
            (Some(r), t)
        }
        None => (None, csvio::to_csv(&ens, &res.traj)),
    };
    let relaxed_dest = a.out_dir.join(format!("{st}{part}.relaxed.csv"));
    if early.is_some() || relaxed_csv.is_some() {
        relaxed_path = Some(relaxed_dest.display().to_string());
    }
    summary["relaxed_trajectory"] = json!(relaxed_path);
    outputs.push((csv_path.clone(), traj_csv));
    let mut meta = summary.clone();
    meta["scenario_toml"] = json!(ens.text);
    outputs.push((
        json_path.clone(),
        serde_json::to_string_pretty(&meta).unwrap_or_default(),
    ));
    let mut figures = vec![];
    if a.plot {
        match output::plot::plot_all(&ens, &res.traj, None, &a.out_dir, &st) {
            Ok(f) => figures = f,
            Err(e) => say!("mux-ocp: plot failed: {e}"),
        }
    }
    let report_path = a.out_dir.join(format!("{st}{part}.report.md"));
    if let Some(r) = &report {
        let names: Vec<String> = figures
            .iter()
            .filter_map(|f| f.file_name().map(|n| n.to_string_lossy().into_owned()))
            .collect();
        let traj_name = csv_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        outputs.push((
            report_path.clone(),
            r.markdown(&ens, &traj_name, Some(&summary), &names),
        ));
    }
    let cannot = |(p, e): (PathBuf, std::io::Error)| input(format!("{}: cannot write: {e}", p.display()));
    let mut staged = Vec::with_capacity(outputs.len() + 1);
    // the relaxed file: staged during the schedule phase, or now
    let relaxed = early.or_else(|| relaxed_csv.map(|text| output::Staged::new(&relaxed_dest, text.as_bytes())));
    if let Some(s) = relaxed {
        staged.push((
            s.map_err(|e| cannot((relaxed_dest.clone(), e)))?,
            relaxed_dest.as_path(),
        ));
    }
    for (p, text) in &outputs {
        staged.push((
            output::Staged::new(p, text.as_bytes()).map_err(|e| cannot((p.clone(), e)))?,
            p.as_path(),
        ));
    }
    output::commit(staged).map_err(cannot)?;
    if !a.quiet {
        if let Some(r) = &report {
            crate::say::text(&r.text());
        } else if !primal.feasible || !primal.multiplexed {
            say!(
                "mux-ocp: constraints violated: dynamics {:.1e} (step {} {} {}), final state {:.1e} ({} {}), control bounds {:.1e}, state bounds {:.1e} (step {} {} {}), multiplexing {:.1e} (step {})",
                primal.max_dynamics_residual,
                primal.dynamics_worst.step,
                primal.dynamics_worst.plant,
                primal.dynamics_worst.component,
                primal.final_error,
                primal.final_worst.plant,
                primal.final_worst.component,
                primal.control_bound_violation,
                primal.state_bound_violation,
                primal.state_worst.step,
                primal.state_worst.plant,
                primal.state_worst.component,
                primal.multiplex_violation,
                primal.multiplex_worst_step
            );
        }
        if interrupted {
            say!(
                "mux-ocp: interrupted: the current iterate is written under {st}.interrupted.* (earlier {st}.csv/json untouched)"
            );
        }
        say!(
            "mux-ocp: {} status {}, objective {:.9e}{}, multiplex_violation {:.1e}, max dynamics residual {:.1e}, {} switches, {:.2} s",
            ens.name,
            status.name(),
            objective,
            match (res.lower_bound, gap) {
                (Some(lb), Some(g)) => format!(" (lower bound {lb:.9e}, gap {g:.2e})"),
                _ => String::new(),
            },
            primal.multiplex_violation,
            primal.max_dynamics_residual,
            primal.switches,
            wall
        );
        say!(
            "mux-ocp: wrote {}, {}{}",
            csv_path.display(),
            json_path.display(),
            if report.is_some() {
                format!(", {}", report_path.display())
            } else {
                String::new()
            }
        );
    }
    let written = !a.json || emit_json(&summary);
    // the process ends with this command: what the solve built (trajectories of small vectors
    // per step, the JSON tree, the scenario) is left to the OS instead of being freed piece by
    // piece, 0.3-0.5 ms at h = 0.1 (in-process trace)
    std::mem::forget((res, ens, report, summary, meta, outputs));
    Ok(if interrupted {
        130
    } else if ok && written {
        0
    } else {
        1
    })
}

/// Scenario for a trajectory: --scenario, or the copy in <stem>.json beside the CSV.
fn scenario_for(traj: &Path, given: Option<&PathBuf>) -> Result<Ensemble, InputError> {
    if let Some(s) = given {
        return scenario::load(s);
    }
    let meta = traj.with_extension("json");
    let text = std::fs::read_to_string(&meta).map_err(|_| {
        input(format!(
            "{}: no --scenario given and no {} beside it (written by `mux-ocp solve`)",
            traj.display(),
            meta.display()
        ))
    })?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| input(format!("{}: not valid JSON: {e}", meta.display())))?;
    let toml_text = v["scenario_toml"]
        .as_str()
        .ok_or_else(|| input(format!("{}: no `scenario_toml` field", meta.display())))?;
    let name = v["scenario_file"].as_str().unwrap_or("scenario.toml");
    scenario::parse(toml_text, Path::new(&format!("{} (copy in {})", name, meta.display())))
}

fn verify_cmd(a: VerifyArgs) -> Result<u8, InputError> {
    let which = match a.certificate.to_ascii_uppercase().as_str() {
        "A" => 'A',
        "C" => 'C',
        other => {
            return Err(input(format!(
                "--certificate {other:?}: valid are A and C (B proves nothing)"
            )));
        }
    };
    for (k, v) in [("--tol", a.tol), ("--cert-tol", a.cert_tol)] {
        if !(v > 0.0 && v.is_finite()) {
            return Err(input(format!("{k} must be a positive number, got {v}")));
        }
    }
    let ens = scenario_for(&a.trajectory, a.scenario.as_ref())?;
    let (traj, extras) = csvio::read(&a.trajectory, &ens)?;
    let opts = verify::VerifyOptions {
        tol: a.tol,
        cert_tol: a.cert_tol,
        certificate: which,
    };
    let rep = verify::verify(&ens, &traj, opts, extras.matrix_drift);
    crate::say::text(&format!("{}: {}", a.trajectory.display(), rep.text()));
    if !extras.active_mismatch.is_empty() {
        say!(
            "note: the `active` column disagrees with the controls at {} step(s), first at step {}",
            extras.active_mismatch.len(),
            extras.active_mismatch[0]
        );
    }
    if let Some(p) = &a.report {
        let name = a
            .trajectory
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let dir = a.trajectory.parent().map(Path::to_path_buf).unwrap_or_default();
        let st = stem(&a.trajectory);
        let figs: Vec<String> = ["controls", "states", "group", "adjoints"]
            .iter()
            .map(|k| format!("{st}.{k}.svg"))
            .filter(|f| dir.join(f).exists())
            .collect();
        output::write_atomic(p, rep.markdown(&ens, &name, None, &figs).as_bytes())
            .map_err(|e| input(format!("{}: cannot write: {e}", p.display())))?;
    }
    if let Some(p) = &a.adjoints {
        output::write_atomic(p, rep.adjoints_csv(&ens).as_bytes())
            .map_err(|e| input(format!("{}: cannot write: {e}", p.display())))?;
    }
    if a.json {
        let mut v = serde_json::to_value(&rep).unwrap_or(Value::Null);
        v["trajectory"] = json!(a.trajectory.display().to_string());
        v["scenario"] = json!(ens.name);
        v["active_column_mismatch_steps"] = json!(extras.active_mismatch);
        if !emit_json(&v) {
            return Ok(1);
        }
    }
    Ok(if rep.verdict == "pass" { 0 } else { 1 })
}

/// A batch run: one child process per scenario, `jobs` at a time; a summary table on stderr,
/// one JSON line per run on stdout with --json; exit code the worst of the runs.
fn batch(a: SolveArgs) -> Result<u8, InputError> {
    if a.warm_start.is_some() || a.schedule.is_some() {
        return Err(input(
            "--warm-start and --schedule apply to a single scenario, not to a batch".into(),
        ));
    }
    if a.jobs == 0 {
        return Err(input("--jobs must be >= 1".into()));
    }
    // validate every scenario first: a bad file stops nothing else, but is reported as exit 2
    let base: Vec<String> = a.scenarios.iter().map(|p| stem(p)).collect();
    let mut stems = base.clone();
    for i in 0..stems.len() {
        if base.iter().filter(|s| **s == base[i]).count() > 1 {
            // two scenarios with one stem: prefix the folder name so outputs never collide
            let parent = a.scenarios[i]
                .parent()
                .and_then(|p| p.file_name())
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            stems[i] = format!("{parent}-{}", stem(&a.scenarios[i]));
        }
    }
    for i in 0..stems.len() {
        if stems.iter().filter(|s| **s == stems[i]).count() > 1 {
            return Err(input(format!(
                "{} and another scenario would write the same outputs ({}.*); rename one",
                a.scenarios[i].display(),
                stems[i]
            )));
        }
    }
    std::fs::create_dir_all(&a.out_dir)
        .map_err(|e| input(format!("{}: cannot create output folder: {e}", a.out_dir.display())))?;
    let exe = std::env::current_exe().map_err(|e| input(format!("cannot find the mux-ocp executable: {e}")))?;
    let n = a.scenarios.len();
    let queue = std::sync::Mutex::new((0..n).collect::<std::collections::VecDeque<usize>>());
    let results: std::sync::Mutex<Vec<Option<(i32, Value, f64)>>> = std::sync::Mutex::new(vec![None; n]);
    // a JSON line standard output did not take (other than a reader gone away): exit 1 at least
    let unwritten = AtomicBool::new(false);
    let t0 = Instant::now();
    std::thread::scope(|sc| {
        for _ in 0..a.jobs.min(n) {
            sc.spawn(|| {
                while let Some(i) = queue
                    .lock()
                    .ok()
                    .filter(|_| !INTERRUPTED.load(Ordering::SeqCst))
                    .and_then(|mut q| q.pop_front())
                {
                let mut cmd = std::process::Command::new(&exe);
                cmd.arg("solve").arg(&a.scenarios[i]).arg("--out-dir").arg(&a.out_dir).arg("--json").arg("--quiet").arg("--stem").arg(&stems[i]);
                if let Some(m) = &a.method {
                    cmd.arg("--method").arg(m);
                }
                if let Some(v) = a.max_switches {
                    cmd.arg("--max-switches").arg(v.to_string());
                }
                if let Some(v) = a.min_dwell {
                    cmd.arg("--min-dwell").arg(v.to_string());
                }
                if let Some(v) = a.time_limit {
                    cmd.arg("--time-limit").arg(v.to_string());
                }
                if let Some(l) = &a.ipopt_log {
                    cmd.arg("--ipopt-log").arg(format!("{}.{}", l.display(), stems[i]));
                    cmd.arg("--ipopt-log-level").arg(a.ipopt_log_level.to_string());
                }
                if a.no_verify {
                    cmd.arg("--no-verify");
                }
                // several solves at once already use the cores: no helper thread in each
                if a.jobs > 1 && std::env::var_os("MUXOCP_THREADS").is_none() {
                    cmd.env("MUXOCP_THREADS", "1");
                }
                if a.no_improve {
                    cmd.arg("--no-improve");
                }
                if a.plot {
                    cmd.arg("--plot");
                }
                let ts = Instant::now();
                let (code, v) = match run_child(cmd) {
                    // interrupted before it started: left "not run"
                    Ok(None) => break,
                    Ok(Some((status, stdout, stderr))) => match status.code() {
                        Some(code) => {
                            let line = String::from_utf8_lossy(&stdout).lines().last().unwrap_or("").to_string();
                            let v = serde_json::from_str::<Value>(&line).unwrap_or_else(|_| {
                                let err = String::from_utf8_lossy(&stderr).trim().to_string();
                                json!({"scenario_file": a.scenarios[i].display().to_string(), "status": "error", "error": err})
                            });
                            (code, v)
                        }
                        // killed from outside (the solves handle SIGINT, SIGTERM and SIGHUP
                        // themselves): an error naming the signal, not an interruption
                        None => {
                            use std::os::unix::process::ExitStatusExt;
                            let sig = status.signal().unwrap_or(0);
                            let why = match sig {
                                libc::SIGKILL => " (SIGKILL: sent from outside, or by the kernel when memory ran out)",
                                libc::SIGSEGV | libc::SIGBUS | libc::SIGILL | libc::SIGABRT => " (a crash: please report it with the scenario)",
                                _ => "",
                            };
                            let err = format!("the solve was killed by signal {sig}{why}");
                            (1, json!({"scenario_file": a.scenarios[i].display().to_string(), "status": "error", "error": err}))
                        }
                    },
                    Err(e) => (2, json!({"scenario_file": a.scenarios[i].display().to_string(), "status": "error", "error": e.to_string()})),
                };
                let wall = ts.elapsed().as_secs_f64();
                if a.json && !emit_json(&v) {
                    unwritten.store(true, Ordering::Relaxed);
                }
                if !a.quiet {
                    say!("mux-ocp: [{}] {} -> {} (exit {code}, {wall:.2} s)", stems[i], a.scenarios[i].display(), v["status"].as_str().unwrap_or("?"));
                }
                if let Ok(mut r) = results.lock() {
                    r[i] = Some((code, v, wall));
                }
                }
            });
        }
    });
    let results = results.into_inner().unwrap_or_default();
    let mut worst = 0;
    say!(
        "\n{:<28} {:<14} {:>14} {:>10} {:>10} {:>8} {:>9} {:>5}",
        "scenario",
        "status",
        "objective",
        "gap",
        "mux_viol",
        "verdict",
        "wall[s]",
        "exit"
    );
    for (i, r) in results.iter().enumerate() {
        // not run: the batch was interrupted first (130), else its worker ended early (2)
        let not_run = if INTERRUPTED.load(Ordering::SeqCst) { 130 } else { 2 };
        let (code, v, wall) = r.clone().unwrap_or((not_run, json!({"status": "not run"}), 0.0));
        let code = if code == 130 { 130 } else { code };
        worst = if worst == 130 || code == 130 {
            130
        } else {
            worst.max(code)
        };
        let f = |k: &str| v[k].as_f64().map(|x| format!("{x:.4e}")).unwrap_or_else(|| "-".into());
        say!(
            "{:<28} {:<14} {:>14} {:>10} {:>10} {:>8} {:>9.2} {:>5}",
            stems[i],
            v["status"].as_str().unwrap_or("?"),
            f("objective"),
            f("gap"),
            f("multiplex_violation"),
            v["verify"]["verdict"].as_str().unwrap_or("-"),
            wall,
            code
        );
        if let Some(e) = v["error"].as_str() {
            say!("    {}", e.lines().last().unwrap_or(""));
        }
    }
    if unwritten.load(Ordering::Relaxed) && worst != 130 {
        worst = worst.max(1);
    }
    say!(
        "mux-ocp: {n} scenarios in {:.2} s, worst exit code {worst}",
        t0.elapsed().as_secs_f64()
    );
    Ok(worst as u8)
}

fn plot_cmd(a: PlotArgs) -> Result<u8, InputError> {
    let ens = scenario_for(&a.trajectory, a.scenario.as_ref())?;
    let (traj, _) = csvio::read(&a.trajectory, &ens)?;
    let dir = a.out_dir.clone().unwrap_or_else(|| {
        a.trajectory
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."))
    });
    std::fs::create_dir_all(&dir).map_err(|e| input(format!("{}: cannot create: {e}", dir.display())))?;
    let files =
        output::plot::plot_all(&ens, &traj, a.adjoints.as_deref(), &dir, &stem(&a.trajectory)).map_err(input)?;
    for f in files {
        say!("mux-ocp: wrote {}", f.display());
    }
    Ok(0)
}

fn init_cmd(a: InitArgs) -> Result<u8, InputError> {
    let text = crate::scenario::template::template(&a.model, a.plants).map_err(input)?;
    match &a.output {
        None => return Ok(emit_code(&text, 0)),
        Some(p) => {
            if p.exists() {
                return Err(input(format!(
                    "{}: exists; not overwritten (remove it or choose another name)",
                    p.display()
                )));
            }
            output::write_atomic(p, text.as_bytes())
                .map_err(|e| input(format!("{}: cannot write: {e}", p.display())))?;
            say!("mux-ocp: wrote {}", p.display());
        }
    }
    Ok(0)
}
