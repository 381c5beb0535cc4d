//! check / models / init / plot / completions from the installed binary.
use crate::util::*;

#[test]
fn check_models_init_completions() {
    let o = run(&[
        "check",
        scenario("two_satellites.toml").to_str().unwrap(),
        scenario("two_uw_vehicles.toml").to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0);
    assert!(stderr(&o).contains("N = 1170") && stderr(&o).contains("N = 540"));
    let o = run(&["models"]);
    assert_eq!(code(&o), 0);
    let s = String::from_utf8_lossy(&o.stdout);
    for m in [
        "satellite",
        "uw_vehicle",
        "rigid_body",
        "linear",
        "R11,R12,R21,R22,x1,x2,pi,v1,v2,tau,f1,f2",
    ] {
        assert!(s.contains(m), "models lacks {m}");
    }
    let t = Tmp::new("init");
    for m in ["satellite", "uw_vehicle", "linear"] {
        let p = t.path(&format!("{m}.toml"));
        let o = run(&["init", m, "--plants", "2", "-o", p.to_str().unwrap()]);
        assert_eq!(code(&o), 0);
        // refuses to overwrite
        let o = run(&["init", m, "-o", p.to_str().unwrap()]);
        assert_eq!(code(&o), 2);
        // the template solves as is
        let o = solve(&p, &t.path("out"), &["--quiet", "--json"]);
        assert_eq!(code(&o), 0, "{m}: {}", stderr(&o));
    }
    let o = run(&["init", "rocket"]);
    assert_eq!(code(&o), 2);
    let o = run(&["completions", "bash"]);
    assert_eq!(code(&o), 0);
    assert!(String::from_utf8_lossy(&o.stdout).contains("mux-ocp"));
    let o = run(&["--version"]);
    assert_eq!(code(&o), 0);
}

#[test]
fn plot_writes_parseable_svgs_with_one_series_per_plant() {
    let t = Tmp::new("plot");
    let o = solve(&scenario("quick_uw.toml"), &t.0, &["--quiet"]);
    assert_eq!(code(&o), 0);
    let csv = t.path("quick_uw.csv");
    let adj = t.path("adj.csv");
    let o = run(&[
        "verify",
        csv.to_str().unwrap(),
        "--adjoints",
        adj.to_str().unwrap(),
        "--report",
        t.path("r.md").to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0);
    let r = std::fs::read_to_string(t.path("r.md")).unwrap();
    assert!(r.contains("Certificate C: holds") && r.contains("Primal checks"));
    let o = run(&[
        "plot",
        csv.to_str().unwrap(),
        "-o",
        t.path("fig").to_str().unwrap(),
        "--adjoints",
        adj.to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    for f in ["controls", "states", "group", "adjoints"] {
        let svg = std::fs::read_to_string(t.path(&format!("fig/quick_uw.{f}.svg"))).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
            "{f} is not a complete SVG"
        );
        // balanced tags: every opened element is closed
        let opens = svg.matches('<').count();
        let closes = svg.matches("</").count() + svg.matches("/>").count();
        assert!(
            opens >= closes && closes * 2 >= opens,
            "{f}: {opens} < / {closes} closes"
        );
        if f == "controls" || f == "states" || f == "group" {
            for p in ["uw1", "uw2"] {
                assert!(svg.contains(p), "{f} has no series for {p}");
            }
        }
    }
    // one polyline per plant and control component in the controls figure (plus legend samples)
    let svg = std::fs::read_to_string(t.path("fig/quick_uw.controls.svg")).unwrap();
    assert!(svg.matches("<polyline").count() >= 6);
}

#[test]
fn ipopt_log_keeps_every_phase_and_replaces_an_old_file() {
    let t = Tmp::new("ipoptlog");
    let log = t.path("ipopt.log");
    std::fs::write(&log, "stale text from an earlier run\n").unwrap();
    let o = solve(
        &scenario("quick_satellites.toml"),
        &t.path("out"),
        &["--quiet", "--json", "--ipopt-log", log.to_str().unwrap()],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v = json(&o);
    let solved: Vec<String> = v["phases"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| !p["ipopt_status"].as_str().unwrap_or("").is_empty())
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    assert!(solved.len() >= 2, "{solved:?}");
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(!text.contains("stale text"));
    // one section per Ipopt solve, in the order of the phases, each with Ipopt's own summary
    let heads: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("===== mux-ocp: phase ")?.strip_suffix(" ====="))
        .collect();
    assert_eq!(heads, solved);
    assert_eq!(text.matches("Number of Iterations....").count(), solved.len());
    assert!(!t.path("ipopt.log.part").exists());
    // at level 7 every MUMPS factorization has its line: at least one per iteration (MUMPS
    // chosen explicitly: the default linear solver for two plants is ldl, which counts its
    // factorizations in the JSON instead)
    let text = std::fs::read_to_string(scenario("quick_satellites.toml")).unwrap();
    let mumps = t.path("quick_mumps.toml");
    std::fs::write(&mumps, format!("{text}\n[solver]\nlinear_solver = \"mumps\"\n")).unwrap();
    let o = solve(
        &mumps,
        &t.path("out"),
        &[
            "--quiet",
            "--json",
            "--ipopt-log",
            log.to_str().unwrap(),
            "--ipopt-log-level",
            "7",
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let v = json(&o);
    let iterations: u64 = v["phases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["iterations"].as_u64().unwrap())
        .sum();
    let text = std::fs::read_to_string(&log).unwrap();
    let factorizations = text.lines().filter(|l| l.starts_with("Calling MUMPS-2")).count() as u64;
    assert!(
        factorizations >= iterations && iterations > 0,
        "{factorizations} factorizations, {iterations} iterations"
    );
    let o = solve(
        &scenario("quick_satellites.toml"),
        &t.path("out"),
        &["--ipopt-log-level", "13"],
    );
    assert_eq!(code(&o), 2);
    // a log path that cannot be written is an input error naming the flag
    let o = solve(
        &scenario("quick_satellites.toml"),
        &t.path("out"),
        &["--quiet", "--ipopt-log", t.0.to_str().unwrap()],
    );
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("--ipopt-log"), "{}", stderr(&o));
}

#[test]
fn a_csv_written_in_two_halves_has_every_row_once_in_order_and_reads_back_exactly() {
    use mux_ocp::output::csvio;
    let text = std::fs::read_to_string(scenario("quick_satellites.toml"))
        .unwrap()
        .replace("steps = 100", "steps = 301");
    let t = Tmp::new("halves");
    let sp = t.path("s.toml");
    std::fs::write(&sp, text).unwrap();
    let ens = mux_ocp::scenario::load(&sp).unwrap();
    assert!(ens.n + 1 >= csvio::ROWS_SPLIT, "the test needs the two halves");
    // every column, a relaxed solution's w included (values that differ from row to row)
    let mut guess = mux_ocp::mux::build::initial_guess(&ens, None);
    let n = ens.n;
    guess.w = Some(
        (0..ens.plants.len())
            .map(|i| (0..n).map(|t| (t * (i + 2)) as f64 / (3 * n) as f64).collect())
            .collect(),
    );
    for threads in [true, false] {
        mux_ocp::par::enable(threads);
        let csv = csvio::to_csv(&ens, &guess);
        mux_ocp::par::enable(true);
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), ens.n + 2, "header and one row per step 0..=N");
        for (t, l) in lines[1..].iter().enumerate() {
            assert_eq!(l.split(',').next(), Some(t.to_string().as_str()), "row {t}");
        }
        let p = t.path("g.csv");
        std::fs::write(&p, &csv).unwrap();
        let (back, _) = csvio::read(&p, &ens).unwrap();
        assert_eq!(back.u, guess.u);
        assert_eq!(back.w, guess.w);
    }
}

/// A reader that goes away (`mux-ocp models | head -3`, a log collector that died) is no
/// crash: with standard output or error, or both, a closed pipe, every command ends with the
/// exit code it has otherwise and the solve's files are all written, the same bytes; a stdout
/// that cannot take the data for another reason (a full disk) is exit 1 with a message.
#[test]
fn a_closed_stdout_or_stderr_loses_neither_the_run_nor_its_exit_code() {
    use std::process::{Command, Stdio};
    let t = Tmp::new("pipes");
    let quick = scenario("quick_satellites.toml");
    let o = solve(&quick, &t.path("ref"), &["--no-improve"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let want = std::fs::read(t.path("ref/quick_satellites.csv")).unwrap();
    // a pipe whose reading end is already closed
    let closed = || {
        let (r, w) = std::io::pipe().unwrap();
        drop(r);
        Stdio::from(w)
    };
    for (k, (out, err)) in [(true, false), (false, true), (true, true)].into_iter().enumerate() {
        let dir = t.path(&format!("o{k}"));
        let d = dir.to_str().unwrap();
        let q = quick.to_str().unwrap();
        let csv = dir.join("quick_satellites.csv");
        for (args, want_code) in [
            (vec!["solve", q, "--no-improve", "--json", "--out-dir", d], 0),
            (vec!["verify", csv.to_str().unwrap(), "--json"], 0),
            (vec!["check", q], 0),
            (vec!["models"], 0),
            (vec!["init", "satellite", "--plants", "2"], 0),
            (vec!["completions", "bash"], 0),
            (vec!["check", "/no/such/scenario.toml"], 2),
        ] {
            let mut c = Command::new(bin());
            c.args(&args);
            c.stdout(if out { closed() } else { Stdio::null() });
            c.stderr(if err { closed() } else { Stdio::null() });
            let st = c.status().unwrap();
            assert_eq!(
                st.code(),
                Some(want_code),
                "{args:?} with stdout closed {out}, stderr closed {err}: {st}"
            );
        }
        assert_eq!(
            std::fs::read(&csv).unwrap(),
            want,
            "the CSV written with stdout closed {out}, stderr closed {err}"
        );
        assert!(dir.join("quick_satellites.json").exists());
    }
    if std::path::Path::new("/dev/full").exists() {
        for args in [vec!["models"], vec!["init", "linear"]] {
            let o = Command::new(bin())
                .args(&args)
                .stdout(std::fs::File::create("/dev/full").unwrap())
                .output()
                .unwrap();
            assert_eq!(code(&o), 1, "{args:?} into /dev/full");
            assert!(stderr(&o).contains("cannot write to standard output"), "{}", stderr(&o));
        }
    }
}
