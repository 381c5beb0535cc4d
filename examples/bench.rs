//! Benchmark (not a test): `cargo run --release --example bench [-- --quick] [-- --methods] [-- --floor] [-- --templates] [-- --linearity]`
//! (`--floor`: only the floor table; `--templates`: only the relaxation Hessian A/B on the
//! templates with degenerate weights; `--linearity`: only the interleaved N = 1,000 / 10,000 /
//! 100,000 relaxations, which the full run ends with)
//! (`--methods` adds the z-state NLP and the MPCC homotopy on the paper scenarios: minutes).
//!
//! Prints, per scenario and phase: Ipopt iterations, iterations with inertia corrections,
//! wall time, time per iteration, time per iteration per step, the share of our callbacks,
//! and the peak memory of the whole run (each scenario runs in its own `mux-ocp solve`
//! process; peak RSS from wait4). Then the floor: the same Ipopt on banded double-integrator
//! chains (3 variables per step per chain, exact derivatives) through our own binding.

use mux_ocp::ipopt::{self, Nlp, OptValue, Pattern};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn sat_pair(n: usize) -> String {
    let h = 117.0 / n as f64;
    std::fs::read_to_string("scenarios/two_satellites.toml")
        .unwrap()
        .replace("step = 0.1", &format!("step = {h}"))
        .replace("duration = 117.0", &format!("steps = {n}"))
        .replace("name = \"two_satellites\"", &format!("name = \"sat_pair_{n}\""))
}

fn fleet(m: usize) -> String {
    let mut s = format!("name = \"fleet_{m}\"\n[horizon]\nstep = 0.1\nsteps = 1000\n[multiplex]\nmax_active = 1\n");
    for i in 0..m {
        let tgt = 20.0 + 70.0 * i as f64 / (m.max(2) - 1) as f64;
        s += &format!(
            "[[plant]]\nname = \"sat{}\"\nmodel = \"satellite\"\ninitial = {{ angle_deg = 0.0, pi = 0.0 }}\nfinal = {{ angle_deg = {tgt:.3}, pi = 0.0 }}\nbounds = {{ tau = 0.05, pi = 0.1 }}\n",
            i + 1
        );
    }
    s
}

/// A JSON number in scientific notation with `digits` decimals, or "-".
fn sci(v: &serde_json::Value, digits: usize) -> String {
    v.as_f64()
        .map(|g| format!("{g:.digits$e}"))
        .unwrap_or_else(|| "-".into())
}

/// `mux-ocp solve SCEN --out-dir OUT`, to add options to.
fn solve_command(bin: &Path, scen: &Path, out: &Path) -> std::process::Command {
    let mut c = std::process::Command::new(bin);
    c.arg("solve").arg(scen).arg("--out-dir").arg(out);
    c
}

/// Run `mux-ocp solve` and return (exit code, JSON, peak RSS in MiB, wall seconds).
/// The child is reaped with wait4 (which also gives its peak RSS).
#[allow(clippy::zombie_processes)]
fn run(bin: &Path, scen: &Path, out: &Path, extra: &[&str]) -> (i32, serde_json::Value, f64, f64) {
    let t0 = Instant::now();
    let child = solve_command(bin, scen, out)
        .args(["--json", "--quiet"])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("spawn mux-ocp");
    let pid = child.id() as libc::pid_t;
    let mut status = 0;
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: wait4 on our own child; the stdout pipe is read afterwards (output fits the pipe)
    let mut stdout = child.stdout;
    let mut text = String::new();
    if let Some(s) = stdout.as_mut() {
        use std::io::Read;
        let _ = s.read_to_string(&mut text);
    }
    unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    let v = serde_json::from_str(text.lines().last().unwrap_or("")).unwrap_or(serde_json::Value::Null);
    (code, v, ru.ru_maxrss as f64 / 1024.0, t0.elapsed().as_secs_f64())
}

/// MUMPS factorizations and solves per phase, from a second, untimed run whose Ipopt log is at
/// print level 7 (one line per MUMPS call; the log costs 6-10% of the run, so the timed run
/// goes without it): phase name -> (factorizations, solves).
fn count_mumps_calls(bin: &Path, scen: &Path, out: &Path) -> std::collections::HashMap<String, (usize, usize)> {
    let log = out.join("count.ipopt.log");
    let _ = solve_command(bin, scen, out)
        .args(["--quiet", "--no-verify"])
        .arg("--ipopt-log")
        .arg(&log)
        .args(["--ipopt-log-level", "7"])
        .output();
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let _ = std::fs::remove_file(&log);
    let mut counts = std::collections::HashMap::new();
    let mut phase = String::new();
    for line in text.lines() {
        if let Some(name) = ipopt::log_section(line).and_then(|l| l.strip_prefix("phase ")) {
            phase = name.to_string();
        } else if line.starts_with("Calling MUMPS-2") {
            counts.entry(phase.clone()).or_insert((0, 0)).0 += 1;
        } else if line.starts_with("Calling MUMPS-3") {
            counts.entry(phase.clone()).or_insert((0, 0)).1 += 1;
        }
    }
    counts
}

/// The floor: `b` independent double integrators x1' = x1 + h x2, x2' = x2 + h u, cost
/// sum u^2/2, fixed ends; variables ordered by step (3 b per step).
struct Floor {
    n: usize,
    b: usize,
    h: f64,
}
impl Floor {
    fn nv(&self) -> usize {
        3 * self.b
    }
    fn x(&self, t: usize, j: usize, k: usize) -> usize {
        t * self.nv() + 3 * j + k
    }
}
impl Nlp for Floor {
    fn n(&self) -> usize {
        (self.n + 1) * self.nv()
    }
    fn m(&self) -> usize {
        self.n * 2 * self.b
    }
    fn var_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        let mut lo = vec![-1e20; self.n()];
        let mut hi = vec![1e20; self.n()];
        for j in 0..self.b {
            for (t, v) in [(0, [0.0, 0.0]), (self.n, [1.0, 0.0])] {
                for k in 0..2 {
                    lo[self.x(t, j, k)] = v[k];
                    hi[self.x(t, j, k)] = v[k];
                }
            }
            for t in 0..=self.n {
                lo[self.x(t, j, 2)] = -10.0;
                hi[self.x(t, j, 2)] = 10.0;
            }
        }
        (lo, hi)
    }
    fn con_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![0.0; self.m()], vec![0.0; self.m()])
    }
    fn jac_structure(&self) -> Pattern<'_> {
        let (mut r, mut c) = (vec![], vec![]);
        for t in 0..self.n {
            for j in 0..self.b {
                let row = (t * self.b + j) * 2;
                for (rr, cc) in [
                    (row, self.x(t + 1, j, 0)),
                    (row, self.x(t, j, 0)),
                    (row, self.x(t, j, 1)),
                    (row + 1, self.x(t + 1, j, 1)),
                    (row + 1, self.x(t, j, 1)),
                    (row + 1, self.x(t, j, 2)),
                ] {
                    r.push(rr);
                    c.push(cc);
                }
            }
        }
        (r.into(), c.into())
    }
    fn hess_structure(&self) -> Pattern<'_> {
        let v: Vec<usize> = (0..self.n)
            .flat_map(|t| (0..self.b).map(move |j| (t, j)))
            .map(|(t, j)| self.x(t, j, 2))
            .collect();
        (v.clone().into(), v.into())
    }
    fn f(&mut self, x: &[f64]) -> f64 {
        (0..self.n)
            .flat_map(|t| (0..self.b).map(move |j| (t, j)))
            .map(|(t, j)| 0.5 * x[self.x(t, j, 2)].powi(2))
            .sum()
    }
    fn grad_f(&mut self, x: &[f64], g: &mut [f64]) {
        g.iter_mut().for_each(|v| *v = 0.0);
        for t in 0..self.n {
            for j in 0..self.b {
                g[self.x(t, j, 2)] = x[self.x(t, j, 2)];
            }
        }
    }
    fn g(&mut self, x: &[f64], g: &mut [f64]) {
        for t in 0..self.n {
            for j in 0..self.b {
                let row = (t * self.b + j) * 2;
                g[row] = x[self.x(t + 1, j, 0)] - x[self.x(t, j, 0)] - self.h * x[self.x(t, j, 1)];
                g[row + 1] = x[self.x(t + 1, j, 1)] - x[self.x(t, j, 1)] - self.h * x[self.x(t, j, 2)];
            }
        }
    }
    fn jac_values(&mut self, _x: &[f64], v: &mut [f64]) {
        for k in 0..self.n * self.b {
            v[6 * k..6 * k + 6].copy_from_slice(&[1.0, -1.0, -self.h, 1.0, -1.0, -self.h]);
        }
    }
    fn hess_values(&mut self, _x: &[f64], sigma: f64, _l: &[f64], v: &mut [f64]) {
        v.iter_mut().for_each(|a| *a = sigma);
    }
}

/// The BLAS library MUMPS runs on: the one `ldd` shows the binary linking, or, where build.rs
/// left MUMPS, LAPACK and BLAS to be opened at their first use (src/ipopt/lazy.rs), the
/// `libblas.so.3` the dynamic linker would open (`ldconfig -p`); symbolic links resolved (the
/// speed of MUMPS' dense kernels depends on it).
fn blas_in_use(bin: &Path) -> String {
    let lines = |cmd: &str, args: &[&str]| {
        std::process::Command::new(cmd)
            .args(args)
            .output()
            .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
            .unwrap_or_default()
    };
    let resolve = |p: &str| {
        std::fs::canonicalize(p)
            .map(|c| c.display().to_string())
            .unwrap_or_else(|_| p.to_string())
    };
    let path_of = |text: &str| -> Option<String> {
        text.lines()
            .find(|l| l.trim_start().starts_with("libblas.so.3"))
            .and_then(|l| l.split("=>").nth(1))
            .and_then(|r| r.split_whitespace().next())
            .map(resolve)
    };
    let linked = lines("ldd", &[&bin.display().to_string()]);
    path_of(&linked)
        .or_else(|| path_of(&lines("/sbin/ldconfig", &["-p"])).map(|p| format!("{p} (opened at first use)")))
        .unwrap_or_else(|| "unknown (neither ldd nor ldconfig shows libblas.so.3)".into())
}

/// The relaxation Hessian, exact against auto, on the templates whose weights are degenerate
/// (`mux-ocp init MODEL --plants M`, `relax_hessian` set in `[solver]`), whole pipeline runs.
/// Time per relaxation iteration and step of the satellite pair at N = 1,000 / 10,000 / 100,000,
/// the three sizes run in turn `rounds` times (`--method relax --no-verify`), so that each
/// round's ratios compare runs made under the same machine load; then the median ratios.
fn linearity(bin: &Path, dir: &Path, rounds: usize) {
    let ns = [1000usize, 10000, 100000];
    println!("\nLinearity: satellite pair, relaxation, us per iteration per step, sizes in turn\n");
    println!("| round | N=1000 | N=10000 | N=100000 | 10000 / 1000 | 100000 / 10000 |");
    println!("|---|---|---|---|---|---|");
    let files: Vec<PathBuf> = ns
        .iter()
        .map(|&n| {
            let p = dir.join(format!("lin_{n}.toml"));
            std::fs::write(&p, sat_pair(n)).unwrap();
            p
        })
        .collect();
    let mut ratios: Vec<(f64, f64)> = vec![];
    for r in 1..=rounds {
        let mut per = [f64::NAN; 3];
        for (k, (&n, p)) in ns.iter().zip(&files).enumerate() {
            let (_, v, _, _) = run(bin, p, &dir.join("out"), &["--method", "relax", "--no-verify"]);
            let ph = &v["phases"][0];
            let (w, it) = (ph["wall_seconds"].as_f64(), ph["iterations"].as_f64());
            if let (Some(w), Some(it)) = (w, it)
                && it > 0.0
            {
                per[k] = w / it / n as f64 * 1e6;
            }
        }
        let rt = (per[1] / per[0], per[2] / per[1]);
        ratios.push(rt);
        println!(
            "| {r} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            per[0], per[1], per[2], rt.0, rt.1
        );
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    println!(
        "| median | | | | {:.2} | {:.2} |",
        median(ratios.iter().map(|r| r.0).collect()),
        median(ratios.iter().map(|r| r.1).collect())
    );
}

fn templates(bin: &Path, dir: &Path) {
    println!(
        "| template | relax_hessian | relaxation iterations | inertia corr. | convexified at | relaxation [s] | run wall [s] | objective | gap | verify |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for (model, m) in [
        ("satellite", 3),
        ("satellite", 4),
        ("uw_vehicle", 4),
        ("rigid_body", 3),
        ("rigid_body", 4),
        ("linear", 4),
    ] {
        let base = dir.join(format!("{model}_{m}.toml"));
        let _ = std::fs::remove_file(&base);
        let o = std::process::Command::new(bin)
            .args(["init", model, "--plants", &m.to_string(), "-o"])
            .arg(&base)
            .output()
            .expect("run mux-ocp init");
        assert!(
            o.status.success(),
            "init {model}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let text = std::fs::read_to_string(&base).unwrap();
        assert!(text.contains("[solver]"), "template {model} has no [solver] table");
        for mode in ["exact", "auto"] {
            let p = dir.join(format!("{model}_{m}_{mode}.toml"));
            std::fs::write(
                &p,
                text.replacen("[solver]", &format!("[solver]\nrelax_hessian = \"{mode}\""), 1),
            )
            .unwrap();
            let (_, v, _, wall) = run(bin, &p, &dir.join("out"), &[]);
            let relax = v["phases"]
                .as_array()
                .and_then(|a| a.iter().find(|ph| ph["name"] == "relax"))
                .cloned()
                .unwrap_or_default();
            println!(
                "| {model}, {m} plants | {mode} | {} | {} | {} | {:.2} | {wall:.2} | {} | {} | {} |",
                relax["iterations"],
                relax["regularized_iterations"],
                relax["hessian_convexified_at"],
                relax["wall_seconds"].as_f64().unwrap_or(f64::NAN),
                sci(&v["objective"], 6),
                sci(&v["gap"], 1),
                v["verify"]["verdict"].as_str().unwrap_or("-"),
            );
        }
    }
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let methods = std::env::args().any(|a| a == "--methods");
    let floor_only = std::env::args().any(|a| a == "--floor");
    let templates_only = std::env::args().any(|a| a == "--templates");
    let linearity_only = std::env::args().any(|a| a == "--linearity");
    let bin = PathBuf::from(std::env::var("MUX_OCP_BIN").unwrap_or_else(|_| "target/release/mux-ocp".into()));
    assert!(
        bin.exists(),
        "build first: cargo build --release ({} missing)",
        bin.display()
    );
    let dir = std::env::temp_dir().join(format!("mux-ocp-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let paper = [
        ("two_satellites (paper, N=1170)", "scenarios/two_satellites.toml"),
        ("two_uw_vehicles (paper, N=540)", "scenarios/two_uw_vehicles.toml"),
    ];
    let mut cases: Vec<(String, PathBuf, Vec<&str>)> = paper
        .iter()
        .map(|(n, p)| (n.to_string(), PathBuf::from(p), vec![]))
        .collect();
    if methods {
        // the paper's z-state NLP and the MPCC homotopy on the paper scenarios (slow: minutes)
        for m in ["zstate", "mpcc"] {
            for (n, p) in paper {
                cases.push((format!("{n} --method {m}"), PathBuf::from(p), vec!["--method", m]));
            }
        }
    }
    let ns: &[usize] = if quick { &[1000, 10000] } else { &[1000, 10000, 100000] };
    for &n in ns {
        let p = dir.join(format!("sat_pair_{n}.toml"));
        std::fs::write(&p, sat_pair(n)).unwrap();
        cases.push((format!("satellite pair N={n}"), p, vec![]));
    }
    for m in [2, 4, 8, 16] {
        let p = dir.join(format!("fleet_{m}.toml"));
        std::fs::write(&p, fleet(m)).unwrap();
        cases.push((format!("fleet M={m} N=1000"), p, vec![]));
    }
    println!("BLAS behind MUMPS: {}\n", blas_in_use(&bin));
    if templates_only {
        templates(&bin, &dir);
        let _ = std::fs::remove_dir_all(&dir);
        return;
    }
    if linearity_only {
        linearity(&bin, &dir, 5);
        let _ = std::fs::remove_dir_all(&dir);
        return;
    }
    if floor_only {
        cases.clear();
    }
    println!(
        "| scenario | phase | KKT solver | iterations | inertia corr. | factorizations | solves | wall [s] | ms/iter | us/iter/step | callbacks | run wall [s] | peak RSS [MiB] | status | gap |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for (name, p, extra) in &cases {
        let (code, v, rss, wall) = run(&bin, p, &dir.join("out"), extra);
        // the --methods runs take minutes; they are not repeated for the counts
        let ldl = v["linear_solver"] == "ldl";
        // ldl counts its own calls in the JSON; MUMPS' are read from a second run's log
        let counts = if extra.is_empty() && !ldl {
            count_mumps_calls(&bin, p, &dir.join("out"))
        } else {
            Default::default()
        };
        let steps: f64 = mux_ocp::scenario::load(p).map(|e| e.n as f64).unwrap_or(f64::NAN);
        for ph in v["phases"].as_array().into_iter().flatten() {
            let it = ph["iterations"].as_f64().unwrap_or(0.0);
            let w = ph["wall_seconds"].as_f64().unwrap_or(0.0);
            let cb = ph["callback_seconds"].as_f64().unwrap_or(0.0);
            let per = if it > 0.0 { w / it } else { f64::NAN };
            let pname = ph["name"].as_str().unwrap_or("");
            let (fac, sol) = match counts.get(pname) {
                _ if ph["ldl"].is_object() => {
                    (ph["ldl"]["factorizations"].to_string(), ph["ldl"]["solves"].to_string())
                }
                Some((f, s)) => (f.to_string(), s.to_string()),
                None if it > 0.0 => ("-".to_string(), "-".to_string()),
                None => ("0".to_string(), "0".to_string()),
            };
            println!(
                "| {name} | {pname} | {} | {} | {} | {fac} | {sol} | {:.3} | {} | {} | {} | {:.2} | {:.0} | {} (exit {code}) | {} |",
                v["linear_solver"].as_str().unwrap_or("?"),
                it,
                ph["regularized_iterations"],
                w,
                if it > 0.0 {
                    format!("{:.1}", per * 1e3)
                } else {
                    "-".into()
                },
                if it > 0.0 {
                    format!("{:.1}", per / steps * 1e6)
                } else {
                    "-".into()
                },
                if w > 0.0 && it > 0.0 {
                    format!("{:.0}%", 100.0 * cb / w)
                } else {
                    "-".into()
                },
                wall,
                rss,
                ph["status"].as_str().unwrap_or("?"),
                sci(&v["gap"], 1)
            );
        }
        println!(
            "| {name} | verify | | | | | | {:.3} | | | | | | {} (objective {}, multiplex_violation {}) | |",
            v["verify"]["wall_seconds"].as_f64().unwrap_or(f64::NAN),
            v["verify"]["verdict"].as_str().unwrap_or("-"),
            sci(&v["objective"], 6),
            sci(&v["multiplex_violation"], 1),
        );
    }
    println!("\nFloor: Ipopt 3.11 through this binding, banded double integrators (exact derivatives)\n");
    println!("| variables/step | N | iterations | wall [s] | us/iter/step | linear solver |");
    println!("|---|---|---|---|---|---|");
    for b in [1usize, 3] {
        for &n in ns {
            // 6 = MUMPS with QAMD, 4 = MUMPS with PORD, 0 = ldl
            for order in [6i64, 4, 0] {
                if order == 4 && n < 100000 {
                    continue;
                }
                let mut f = Floor {
                    n,
                    b,
                    h: 1.0 / n as f64,
                };
                let x0 = vec![0.0; f.n()];
                let t0 = Instant::now();
                let mut opts = vec![("tol".to_string(), OptValue::Num(1e-8))];
                opts.push(if order == 0 {
                    ("linear_solver".into(), OptValue::Str(ipopt::LDL.into()))
                } else {
                    ("mumps_pivot_order".into(), OptValue::Int(order))
                });
                let s = ipopt::solve(&mut f, &x0, &opts, &ipopt::LogTarget::default()).unwrap();
                let w = t0.elapsed().as_secs_f64();
                println!(
                    "| {} | {n} | {} | {w:.3} | {:.1} | {} |",
                    3 * b,
                    s.iterations.max(1),
                    w / s.iterations.max(1) as f64 / n as f64 * 1e6,
                    match order {
                        6 => "MUMPS, QAMD",
                        4 => "MUMPS, PORD",
                        _ => "ldl",
                    }
                );
            }
        }
    }
    if !quick && !floor_only {
        linearity(&bin, &dir, 5);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
