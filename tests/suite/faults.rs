//! Solver faults end with their own status, exit 1 and the iterate written; Ctrl-C writes
//! `<stem>.interrupted.*`, leaves the earlier result untouched and exits 130.
use crate::util::*;

fn with_solver(t: &Tmp, name: &str, extra: &str) -> std::path::PathBuf {
    let p = t.path(&format!("{name}.toml"));
    std::fs::write(&p, std::fs::read_to_string(scenario("quick_uw.toml")).unwrap() + extra).unwrap();
    p
}

#[test]
fn max_iter_ends_with_its_status_and_writes_the_iterate() {
    let t = Tmp::new("maxiter");
    let p = with_solver(&t, "mi", "\n[solver]\nmax_iter = 2\n");
    let o = solve(&p, &t.0, &["--method", "zstate", "--json", "--quiet"]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let j = json(&o);
    assert_eq!(j["status"], "max_iter");
    assert_eq!(j["result"], "not_ok");
    assert!(t.path("mi.csv").exists() && t.path("mi.json").exists());
    let meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(t.path("mi.json")).unwrap()).unwrap();
    assert_eq!(meta["status"], "max_iter");
}

/// `--time-limit` reaches Ipopt's `max_cpu_time`, whose CPU clock mux-ocp reads at most once per
/// millisecond (src/ipopt/clock.rs): a limit far below the relaxation's CPU time stops it early
/// with the status `time_limit` and exit code 1; a generous one changes nothing.
#[test]
fn time_limit_ends_with_its_status() {
    let t = Tmp::new("time-limit");
    let s = scenario("two_uw_vehicles.toml");
    let relax = |o: &std::process::Output| json(o)["phases"][0].clone();
    let full = solve(
        &s,
        &t.path("a"),
        &["--json", "--quiet", "--no-verify", "--time-limit", "100"],
    );
    assert_eq!(code(&full), 0, "{}", stderr(&full));
    let all = relax(&full)["iterations"].as_u64().unwrap();
    let cut = solve(
        &s,
        &t.path("b"),
        &["--json", "--quiet", "--no-verify", "--time-limit", "0.005"],
    );
    assert_eq!(code(&cut), 1, "{}", stderr(&cut));
    assert_eq!(json(&cut)["status"], "time_limit");
    let r = relax(&cut);
    assert_eq!(r["ipopt_status"], "MaximumCpuTimeExceeded");
    assert!(r["iterations"].as_u64().unwrap() < all, "{r} vs {all} iterations");
}

#[test]
fn unreachable_final_state_is_reported_infeasible_with_the_violated_constraints() {
    let t = Tmp::new("infeasible");
    // 60 degrees in 10 s with |pi| <= 0.01 is out of reach (at most ~5.7 degrees)
    let text = std::fs::read_to_string(scenario("quick_satellites.toml"))
        .unwrap()
        .replace("angle_deg = 4.0", "angle_deg = 60.0")
        .replace("pi = 0.1 }", "pi = 0.01 }");
    let p = t.path("unreachable.toml");
    std::fs::write(&p, text).unwrap();
    let o = solve(&p, &t.0, &["--json"]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let j = json(&o);
    let st = j["status"].as_str().unwrap();
    assert!(
        ["infeasible", "restoration_failed", "not_converged", "max_iter"].contains(&st),
        "{st}"
    );
    assert_eq!(j["feasible"], false);
    let e = stderr(&o);
    assert!(e.contains("not feasible") && e.contains("final"), "{e}");
}

#[test]
fn sigint_writes_the_interrupted_iterate_and_keeps_the_earlier_result() {
    // SIGTERM (`timeout`, a CI runner cancelling a job) and SIGHUP are taken as Ctrl-C is
    for sig in ["-INT", "-TERM", "-HUP"] {
        let t = Tmp::new(&format!("sigint{sig}"));
        let scen = scenario("two_uw_vehicles.toml");
        // an earlier complete result of the same name
        std::fs::write(t.path("two_uw_vehicles.csv"), "earlier result\n").unwrap();
        let child = std::process::Command::new(bin())
            .args([
                "solve",
                scen.to_str().unwrap(),
                "--out-dir",
                t.0.to_str().unwrap(),
                "--quiet",
                "--method",
                "zstate",
            ])
            .spawn()
            .unwrap();
        std::thread::sleep(std::time::Duration::from_millis(1500));
        kill(sig, &child.id().to_string());
        let out = child.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(130), "{sig}");
        assert_eq!(
            std::fs::read_to_string(t.path("two_uw_vehicles.csv")).unwrap(),
            "earlier result\n"
        );
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(t.path("two_uw_vehicles.interrupted.json")).unwrap())
                .unwrap();
        assert_eq!(meta["status"], "interrupted", "{sig}");
        assert!(t.path("two_uw_vehicles.interrupted.csv").exists());
        // no temporary files left behind
        assert_eq!(temporaries(&t.0), 0, "{sig}");
    }
}

/// `kill SIG PID`, which must succeed.
fn kill(sig: &str, pid: &str) {
    let st = std::process::Command::new("kill").args([sig, pid]).status().unwrap();
    assert!(st.success(), "kill {sig} {pid}: {st}");
}

/// Temporary files left in `dir` (written files are staged as `.NAME.tmp-PID`).
fn temporaries(dir: &std::path::Path) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .count()
}

/// `n` copies of the paper's vehicles in `t`, `{stem}1.toml` on (a batch needs distinct stems;
/// with `--method zstate` each solve runs for seconds).
fn vehicle_copies(t: &Tmp, stem: &str, n: usize) -> Vec<std::path::PathBuf> {
    let text = std::fs::read_to_string(scenario("two_uw_vehicles.toml")).unwrap();
    (1..=n)
        .map(|k| {
            let p = t.path(&format!("{stem}{k}.toml"));
            std::fs::write(&p, &text).unwrap();
            p
        })
        .collect()
}

/// An interrupted batch stops: the solve running passes the interruption on (its iterate is
/// written as `.interrupted.*`), the ones not yet started are not started ("not run"), exit
/// 130. The signal goes to the batch process alone, as a CI runner or `kill` sends it (a
/// terminal's Ctrl-C reaches the whole group, and the batch's solves run in groups of their
/// own, so they get it once, from the batch).
#[test]
fn an_interrupted_batch_stops_the_solve_running_and_starts_no_other() {
    let t = Tmp::new("batch-int");
    let files = vehicle_copies(&t, "v", 3);
    let out = t.path("out");
    let mut args: Vec<&str> = vec!["solve"];
    args.extend(files.iter().map(|p| p.to_str().unwrap()));
    args.extend(["--out-dir", out.to_str().unwrap(), "--method", "zstate", "--jobs", "1"]);
    let child = std::process::Command::new(bin())
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let t0 = std::time::Instant::now();
    kill("-INT", &child.id().to_string());
    let o = child.wait_with_output().unwrap();
    let e = stderr(&o);
    assert_eq!(code(&o), 130, "{e}");
    assert!(
        t0.elapsed().as_secs_f64() < 20.0,
        "the batch went on for {:?}",
        t0.elapsed()
    );
    assert!(out.join("v1.interrupted.json").exists(), "{e}");
    for k in [2, 3] {
        assert!(!out.join(format!("v{k}.json")).exists() && !out.join(format!("v{k}.interrupted.json")).exists());
    }
    assert_eq!(e.matches("not run").count(), 2, "{e}");
    assert_eq!(temporaries(&out), 0);
}

#[test]
fn batch_with_one_failing_scenario_completes_the_other_and_exits_1() {
    let t = Tmp::new("batch");
    let bad = with_solver(&t, "bad", "\n[solver]\nmax_iter = 1\n");
    let good = scenario("quick_satellites.toml");
    let out = t.path("out");
    let o = run(&[
        "solve",
        good.to_str().unwrap(),
        bad.to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
        "--jobs",
        "2",
        "--json",
    ]);
    assert_eq!(code(&o), 1, "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    let e = stderr(&o);
    assert!(
        e.contains("quick_satellites") && e.contains("bad") && e.contains("max_iter"),
        "{e}"
    );
    assert!(out.join("quick_satellites.csv").exists() && out.join("quick_satellites.report.md").exists());
    let good_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("quick_satellites.json")).unwrap()).unwrap();
    assert_eq!(good_json["status"], "solved");
}

#[test]
fn batch_outputs_never_collide() {
    let t = Tmp::new("collide");
    let a = t.path("a");
    let b = t.path("b");
    std::fs::create_dir_all(&a).unwrap();
    std::fs::create_dir_all(&b).unwrap();
    std::fs::copy(scenario("quick_satellites.toml"), a.join("s.toml")).unwrap();
    std::fs::copy(data("single_lq.toml"), b.join("s.toml")).unwrap();
    let out = t.path("out");
    let o = run(&[
        "solve",
        a.join("s.toml").to_str().unwrap(),
        b.join("s.toml").to_str().unwrap(),
        "--out-dir",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert!(out.join("a-s.csv").exists() && out.join("b-s.csv").exists());
}

/// The process id of the first solve a batch (process `batch`) starts, once it has.
fn first_solve_of(batch: u32) -> String {
    let t0 = std::time::Instant::now();
    loop {
        let kids: Vec<String> = std::fs::read_dir(format!("/proc/{batch}/task"))
            .unwrap()
            .filter_map(|e| std::fs::read_to_string(e.ok()?.path().join("children")).ok())
            .flat_map(|s| s.split_whitespace().map(str::to_string).collect::<Vec<_>>())
            .collect();
        if let Some(k) = kids.first() {
            return k.clone();
        }
        assert!(t0.elapsed().as_secs() < 20, "no solve started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// A batch killed outright (SIGKILL: `kill -9`, the out-of-memory killer) leaves no solve
/// running on its own: the one it ran is told by the kernel (a parent-death signal), stops at
/// its next iteration and writes its iterate; no other starts.
#[test]
fn a_solve_whose_batch_is_killed_writes_its_iterate_and_ends() {
    let t = Tmp::new("batch-gone");
    let files = vehicle_copies(&t, "w", 2);
    let out = t.path("out");
    let mut child = std::process::Command::new(bin())
        .args(["solve", files[0].to_str().unwrap(), files[1].to_str().unwrap()])
        .args(["--out-dir", out.to_str().unwrap(), "--method", "zstate", "--jobs", "1"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let solve = first_solve_of(child.id());
    std::thread::sleep(std::time::Duration::from_millis(500));
    kill("-KILL", &child.id().to_string());
    let _ = child.wait();
    // the solve, now an orphan, ends by itself
    let t0 = std::time::Instant::now();
    let alive = || {
        std::fs::read_to_string(format!("/proc/{solve}/stat"))
            .map(|s| !s.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'))
            .unwrap_or(false)
    };
    while alive() {
        assert!(t0.elapsed().as_secs() < 30, "the solve went on without its batch");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    assert!(out.join("w1.interrupted.json").exists(), "no iterate written");
    assert!(!out.join("w2.json").exists() && !out.join("w2.interrupted.json").exists());
    assert_eq!(temporaries(&out), 0);
}

/// A solve of a batch killed from outside (SIGKILL, as the kernel's out-of-memory killer
/// sends it) is an error that names the signal, exit 1, not an interruption (130); the batch
/// goes on with the others.
#[test]
fn a_batch_solve_killed_from_outside_is_an_error_naming_the_signal() {
    let t = Tmp::new("batch-kill");
    let long = vehicle_copies(&t, "long", 1).remove(0);
    let quick = scenario("quick_satellites.toml");
    let out = t.path("out");
    let child = std::process::Command::new(bin())
        .args([
            "solve",
            long.to_str().unwrap(),
            quick.to_str().unwrap(),
            "--out-dir",
            out.to_str().unwrap(),
        ])
        .args(["--method", "zstate", "--jobs", "1", "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let solve = first_solve_of(child.id());
    std::thread::sleep(std::time::Duration::from_millis(500));
    kill("-KILL", &solve);
    let o = child.wait_with_output().unwrap();
    let e = stderr(&o);
    assert_eq!(code(&o), 1, "{e}");
    assert!(e.contains("killed by signal 9"), "{e}");
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    assert_eq!(lines[0]["status"], "error");
    assert!(lines[0]["error"].as_str().unwrap().contains("SIGKILL"));
    assert!(out.join("quick_satellites.json").exists());
}
