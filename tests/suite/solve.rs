use crate::util::*;

#[test]
fn pipeline_solves_quick_satellites_multiplexed_and_verified() {
    let t = Tmp::new("solve-sat");
    let o = solve(&scenario("quick_satellites.toml"), &t.0, &["--json", "--quiet"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j = json(&o);
    assert_eq!(j["status"], "solved");
    assert_eq!(j["method"], "pipeline");
    assert_eq!(j["multiplex_violation"].as_f64().unwrap(), 0.0);
    assert!(j["max_dynamics_residual"].as_f64().unwrap() <= 1e-9);
    let obj = j["objective"].as_f64().unwrap();
    let lb = j["lower_bound"].as_f64().unwrap();
    assert!(
        lb <= obj * (1.0 + 1e-9),
        "relaxed bound {lb} above multiplexed cost {obj}"
    );
    assert!(j["gap"].as_f64().unwrap() < 0.01);
    for k in [
        "scenario",
        "iterations",
        "wall_seconds",
        "trajectory",
        "phases",
        "verify",
    ] {
        assert!(!j[k].is_null(), "missing {k}");
    }
    assert_eq!(j["verify"]["verdict"], "pass");
    assert!(t.path("quick_satellites.csv").exists() && t.path("quick_satellites.json").exists());
    // the CSV re-simulates: states follow from controls through the model
    let (h, rows) = read_csv(&t.path("quick_satellites.csv"));
    assert_eq!(rows.len(), 101);
    let hstep = 0.1;
    for p in ["sat1", "sat2"] {
        let (ic, is, ip, it) = (
            col(&h, &format!("{p}.R11")),
            col(&h, &format!("{p}.R21")),
            col(&h, &format!("{p}.pi")),
            col(&h, &format!("{p}.tau")),
        );
        let f = |r: &Vec<String>, k: usize| r[k].parse::<f64>().unwrap();
        for t in 0..100 {
            let (c, s, pi, tau) = (f(&rows[t], ic), f(&rows[t], is), f(&rows[t], ip), f(&rows[t], it));
            let a = (1.0 - (hstep * pi).powi(2)).sqrt();
            let b = hstep * pi;
            assert!((f(&rows[t + 1], ic) - (c * a - s * b)).abs() <= 1e-9);
            assert!((f(&rows[t + 1], is) - (s * a + c * b)).abs() <= 1e-9);
            assert!((f(&rows[t + 1], ip) - (pi + hstep * tau)).abs() <= 1e-9);
            // exactly one plant driven, inactive control exactly zero
            let act = &rows[t][col(&h, "active")];
            assert!(act == "sat1" || act == "sat2" || act.is_empty());
            if act != p {
                assert_eq!(tau, 0.0);
            }
        }
        assert!(rows[100][it].is_empty(), "controls empty at t = N");
    }
}

#[test]
fn pipeline_solves_quick_uw_on_se2() {
    let t = Tmp::new("solve-uw");
    let o = solve(&scenario("quick_uw.toml"), &t.0, &["--json", "--quiet"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j = json(&o);
    assert_eq!(j["status"], "solved");
    assert_eq!(j["multiplexed"], true);
    assert!(j["primal"]["final_error"].as_f64().unwrap() <= 1e-7);
    assert_eq!(j["verify"]["certificate_c"]["holds"], true);
}

#[test]
fn zstate_runs_and_reports_honestly() {
    let t = Tmp::new("zstate");
    let o = solve(
        &scenario("quick_satellites.toml"),
        &t.0,
        &["--method", "zstate", "--json", "--quiet"],
    );
    let j = json(&o);
    assert_eq!(j["method"], "zstate");
    // whatever Ipopt says, the exit code follows the measured multiplexing, never z_N
    let mux = j["multiplex_violation"].as_f64().unwrap();
    let ok = j["status"] == "solved" && mux <= 1e-6 && j["feasible"] == true;
    assert_eq!(code(&o), if ok { 0 } else { 1 }, "{j}");
    assert!(t.path("quick_satellites.csv").exists());
}

#[test]
fn same_scenario_gives_byte_identical_csv() {
    let t = Tmp::new("determinism");
    let a = t.path("a");
    let b = t.path("b");
    for d in [&a, &b] {
        let o = solve(&scenario("quick_uw.toml"), d, &["--quiet"]);
        assert_eq!(code(&o), 0);
    }
    let x = std::fs::read(a.join("quick_uw.csv")).unwrap();
    let y = std::fs::read(b.join("quick_uw.csv")).unwrap();
    assert!(x == y, "CSV differs between two identical runs");
}

#[test]
fn schedule_method_keeps_inactive_controls_exactly_zero() {
    let t = Tmp::new("schedule");
    let o = solve(&scenario("quick_satellites.toml"), &t.0, &["--quiet"]);
    assert_eq!(code(&o), 0);
    // hand-made schedule: alternate every 10 steps
    let (h, mut rows) = read_csv(&t.path("quick_satellites.csv"));
    let ia = col(&h, "active");
    for (t, r) in rows.iter_mut().enumerate().take(100) {
        r[ia] = if (t / 10) % 2 == 0 {
            "sat1".into()
        } else {
            "sat2".into()
        };
        for p in ["sat1", "sat2"] {
            r[col(&h, &format!("{p}.tau"))] = if r[ia] == p { "0.001".into() } else { "0".into() };
        }
    }
    let sched = t.path("sched.csv");
    write_csv(&sched, &h, &rows);
    let o = solve(
        &scenario("quick_satellites.toml"),
        &t.path("s"),
        &[
            "--method",
            "schedule",
            "--schedule",
            sched.to_str().unwrap(),
            "--json",
            "--quiet",
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let (h2, rows2) = read_csv(&t.path("s/quick_satellites.csv"));
    for (t, r) in rows2.iter().enumerate().take(100) {
        let on = if (t / 10) % 2 == 0 { "sat1" } else { "sat2" };
        let off = if on == "sat1" { "sat2" } else { "sat1" };
        assert_eq!(r[col(&h2, &format!("{off}.tau"))], "0", "step {t}");
    }
}

#[test]
fn relaxed_bound_never_exceeds_the_multiplexed_cost_on_shipped_scenarios() {
    for s in [
        "quick_satellites.toml",
        "quick_uw.toml",
        "two_satellites.toml",
        "two_uw_vehicles.toml",
        "three_satellites.toml",
        "two_linear_terminal.toml",
    ] {
        let t = Tmp::new("bound");
        let o = solve(&scenario(s), &t.0, &["--json", "--quiet", "--no-verify"]);
        assert_eq!(code(&o), 0, "{s}: {}", stderr(&o));
        let j = json(&o);
        let (lb, obj) = (j["lower_bound"].as_f64().unwrap(), j["objective"].as_f64().unwrap());
        // a converged relaxed optimum, up to the solver's relative tolerance
        assert!(lb <= obj * (1.0 + 1e-5), "{s}: bound {lb} > cost {obj}");
        assert!(j["gap"].as_f64().unwrap() <= 0.01, "{s}: gap above 1%");
        assert_eq!(j["multiplex_violation"].as_f64().unwrap(), 0.0, "{s}");
    }
}

#[test]
fn control_ball_and_mpcc_m_of_m() {
    let t = Tmp::new("ball");
    let o = solve(&data("rigid_ball.toml"), &t.0, &["--json", "--quiet"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j = json(&o);
    assert_eq!(j["verify"]["certificate_c"]["holds"], true);
    let (h, rows) = read_csv(&t.path("rigid_ball.csv"));
    for r in rows.iter().take(60) {
        for p in ["a", "b"] {
            let n: f64 = (1..=3)
                .map(|k| r[col(&h, &format!("{p}.u{k}"))].parse::<f64>().unwrap().powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(n <= 0.15 + 1e-9, "|u| = {n}");
        }
    }
    // MPCC with m = 2 of 3 plants runs (products over 3-subsets)
    let p = t.path("m2.toml");
    std::fs::write(
        &p,
        std::fs::read_to_string(scenario("three_satellites.toml"))
            .unwrap()
            .replace("max_active = 1", "max_active = 2")
            .replace("duration = 90.0", "duration = 20.0"),
    )
    .unwrap();
    let o = solve(
        &p,
        &t.path("m"),
        &["--method", "mpcc", "--json", "--quiet", "--no-verify"],
    );
    let j = json(&o);
    assert_eq!(j["method"], "mpcc");
    assert!(!j["phases"].as_array().unwrap().is_empty());
}

#[test]
fn relax_method_reports_the_perspective_cost_it_minimized() {
    // the relaxed file's cost is w l(v) = l(u)/w, so its objective is the bound itself and
    // verify recomputes the same figure from the CSV (with the w columns)
    let t = Tmp::new("relaxcost");
    let o = solve(
        &scenario("quick_uw.toml"),
        &t.0,
        &["--method", "relax", "--json", "--quiet", "--no-verify"],
    );
    let j = json(&o);
    let (lb, obj) = (j["lower_bound"].as_f64().unwrap(), j["objective"].as_f64().unwrap());
    assert!((obj - lb).abs() <= 1e-9 * lb, "objective {obj} vs bound {lb}");
    let v = run(&["verify", t.path("quick_uw.csv").to_str().unwrap(), "--json"]);
    let cost = json(&v)["primal"]["cost"].as_f64().unwrap();
    assert!((cost - lb).abs() <= 1e-9 * lb, "verify cost {cost} vs bound {lb}");
}

/// The text of `mux-ocp init MODEL --plants M`.
fn template(t: &Tmp, model: &str, plants: usize) -> String {
    let p = t.path(&format!("{model}_{plants}.toml"));
    let o = run(&[
        "init",
        model,
        "--plants",
        &plants.to_string(),
        "-o",
        p.to_str().unwrap(),
    ]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    std::fs::read_to_string(&p).unwrap()
}

/// Solve `text` with the relaxation alone; its phase, which must have converged.
/// The paper's satellite maneuver (117 s) in `steps` steps of `step` seconds.
fn satellite_pair(step: &str, steps: usize) -> String {
    std::fs::read_to_string(scenario("two_satellites.toml"))
        .unwrap()
        .replace("step = 0.1", &format!("step = {step}"))
        .replace("duration = 117.0", &format!("steps = {steps}"))
}

fn relax_phase(t: &Tmp, name: &str, text: &str) -> serde_json::Value {
    let p = t.path(&format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    let o = solve(
        &p,
        &t.path(name),
        &["--json", "--quiet", "--no-verify", "--method", "relax"],
    );
    // exit 1: a relaxed solution is not multiplexed
    assert_eq!(code(&o), 1, "{name}: {}", stderr(&o));
    let ph = json(&o)["phases"][0].clone();
    assert_eq!(ph["status"], "solved", "{name}: {ph}");
    ph
}

#[test]
fn relaxation_drops_the_w_v_curvature_after_an_inertia_correction() {
    // the 3-satellite template: its relaxation is degenerate where all torques pass through
    // zero; with the exact Hessian Ipopt corrects the inertia at most iterations and crawls
    // (100 iterations measured), without the w v curvature it converges in a third of them
    let t = Tmp::new("convexify");
    let text = template(&t, "satellite", 3);
    let [exact, auto] = ["exact", "auto"].map(|mode| {
        relax_phase(
            &t,
            &format!("three_{mode}"),
            &text.replace("[solver]", &format!("[solver]\nrelax_hessian = \"{mode}\"")),
        )
    });
    assert!(exact["hessian_convexified_at"].is_null());
    assert!(auto["hessian_convexified_at"].as_u64().is_some(), "{auto}");
    let (ie, ia) = (
        exact["iterations"].as_u64().unwrap(),
        auto["iterations"].as_u64().unwrap(),
    );
    assert!(ia * 3 <= ie * 2, "auto {ia} iterations vs exact {ie}");
    // the same relaxed optimum, to the solver's tolerance
    let (oe, oa) = (
        exact["objective"].as_f64().unwrap(),
        auto["objective"].as_f64().unwrap(),
    );
    assert!((oe - oa).abs() <= 1e-6 * oe, "objectives {oe} vs {oa}");
}

#[test]
fn degenerate_three_body_relaxation_converges_without_mumps_scaling() {
    // bodies 1, 2 and 4 of the 4-rigid-body template: with MUMPS' automatic scaling Ipopt
    // corrected the inertia at 326 of 332 relaxation iterations (63 s); unscaled, 39
    let t = Tmp::new("unscaled");
    let text = template(&t, "rigid_body", 4);
    let blocks: Vec<&str> = text.split("[[plant]]").collect();
    assert_eq!(blocks.len(), 5, "template layout changed");
    let three = [blocks[0], blocks[1], blocks[2], blocks[4]].join("[[plant]]");
    let ph = relax_phase(&t, "three", &three);
    let it = ph["iterations"].as_u64().unwrap();
    assert!(it <= 100, "{it} relaxation iterations");
}

/// The default linear solver for a small fleet is ours (ldl); MUMPS, chosen in the scenario,
/// walks the same iterates: same iterations per phase, same costs, same schedule.
#[test]
fn ldl_and_mumps_take_the_same_path_on_the_shipped_scenarios() {
    let t = Tmp::new("ldl-mumps");
    for name in ["quick_satellites.toml", "two_linear_terminal.toml"] {
        let text = std::fs::read_to_string(scenario(name)).unwrap();
        let mumps = t.path(&format!("mumps_{name}"));
        std::fs::write(&mumps, format!("{text}\n[solver]\nlinear_solver = \"mumps\"\n")).unwrap();
        let a = solve(&scenario(name), &t.path("ldl"), &["--json", "--quiet"]);
        let b = solve(&mumps, &t.path("mumps"), &["--json", "--quiet"]);
        assert_eq!((code(&a), code(&b)), (0, 0), "{}{}", stderr(&a), stderr(&b));
        let (a, b) = (json(&a), json(&b));
        assert_eq!(
            (a["linear_solver"].as_str(), b["linear_solver"].as_str()),
            (Some("ldl"), Some("mumps"))
        );
        let (pa, pb) = (a["phases"].as_array().unwrap(), b["phases"].as_array().unwrap());
        assert_eq!(pa.len(), pb.len(), "{name}");
        for (x, y) in pa.iter().zip(pb) {
            assert_eq!(x["iterations"], y["iterations"], "{name} {}", x["name"]);
            let (ox, oy) = (x["objective"].as_f64().unwrap(), y["objective"].as_f64().unwrap());
            assert!(
                (ox - oy).abs() <= 1e-7 * oy.abs().max(1e-12),
                "{name} {}: {ox} vs {oy}",
                x["name"]
            );
            assert!(y["ldl"].is_null());
            if x["ipopt_status"].as_str().unwrap_or("").is_empty() {
                continue;
            }
            // one factorization per iteration at least, each solved with at least once, and no
            // pivot moved: the inertia Ipopt was told is exact
            let c = &x["ldl"];
            let it = x["iterations"].as_u64().unwrap();
            assert!(c["factorizations"].as_u64().unwrap() >= it, "{name}: {c}");
            assert!(
                c["solves"].as_u64().unwrap() >= c["factorizations"].as_u64().unwrap(),
                "{name}: {c}"
            );
            assert_eq!(c["perturbed_pivots"], 0, "{name}: {c}");
        }
        assert_eq!(a["switches"], b["switches"], "{name}");
        assert_eq!(a["verify"]["verdict"], "pass");
    }
}

/// `ldl`'s solves are accurate enough that Ipopt refines none of the relaxation's steps on the
/// satellite pair at N = 3,000: one solve for the initial multipliers and two per iteration
/// (the adaptive barrier rule's probe and the step). With the multiplier rows paired one after
/// the other, some pairs divided by couplings of 1e-11 and Ipopt refined the last 10 steps
/// (45 solves for 17 iterations).
#[test]
fn ldl_relaxation_steps_need_no_refinement_on_a_long_horizon() {
    let t = Tmp::new("refine");
    let ph = relax_phase(&t, "pair_3000", &satellite_pair("0.039", 3000));
    let it = ph["iterations"].as_u64().unwrap();
    let c = &ph["ldl"];
    assert_eq!(c["perturbed_pivots"], 0, "{c}");
    assert_eq!(c["solves"].as_u64().unwrap(), 2 * it + 1, "{it} iterations: {c}");
}

/// One thread or two give the same bytes. At N = 2,000 the relaxation's vectors reach the
/// 16,384 elements from which Ipopt's vector loops run in two halves (src/ipopt/dense.rs), on
/// top of the halves `ldl` and the callbacks always cut; `MUXOCP_THREADS=1` runs every half
/// on the one thread.
#[test]
fn one_thread_or_two_give_the_same_bytes_on_a_long_horizon() {
    let t = Tmp::new("threads");
    let p = t.path("pair_2000.toml");
    std::fs::write(&p, satellite_pair("0.0585", 2000)).unwrap();
    let run_with = |dir: &str, threads: Option<&str>| {
        let mut c = std::process::Command::new(bin());
        c.args(["solve", p.to_str().unwrap(), "--out-dir", t.path(dir).to_str().unwrap()])
            .args(["--quiet", "--no-verify", "--no-improve"]);
        if let Some(n) = threads {
            c.env("MUXOCP_THREADS", n);
        } else {
            c.env_remove("MUXOCP_THREADS");
        }
        let o = c.output().unwrap();
        assert_eq!(code(&o), 0, "{dir}: {}", stderr(&o));
    };
    run_with("two", None);
    run_with("one", Some("1"));
    for f in ["pair_2000.csv", "pair_2000.relaxed.csv"] {
        let (a, b) = (t.path(&format!("two/{f}")), t.path(&format!("one/{f}")));
        let (a, b) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        assert!(!a.is_empty() && a == b, "{f} differs between one thread and two");
    }
}

/// `--no-improve` and `[solver] improve = false` give the paper's three phases: relax, round,
/// schedule; the default adds the improvement rounds.
#[test]
fn no_improve_runs_relax_round_schedule_only() {
    let t = Tmp::new("no-improve");
    let names = |o: &std::process::Output| -> Vec<String> {
        assert_eq!(code(o), 0, "{}", stderr(o));
        json(o)["phases"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["name"].as_str().unwrap().to_string())
            .collect()
    };
    let s = scenario("quick_satellites.toml");
    let default = names(&solve(&s, &t.path("a"), &["--json", "--quiet", "--no-verify"]));
    assert!(default.iter().any(|n| n.starts_with("improve-")), "{default:?}");
    let flag = names(&solve(
        &s,
        &t.path("b"),
        &["--json", "--quiet", "--no-verify", "--no-improve"],
    ));
    assert_eq!(flag, ["relax", "round-sur", "schedule"]);
    let text = std::fs::read_to_string(&s).unwrap();
    let keyed = t.path("keyed.toml");
    std::fs::write(&keyed, format!("{text}\n[solver]\nimprove = false\n")).unwrap();
    let key = names(&solve(&keyed, &t.path("c"), &["--json", "--quiet", "--no-verify"]));
    assert_eq!(key, flag);
}

/// `[solver.ipopt] linear_solver` is Ipopt's own option: it wins over `[solver] linear_solver`,
/// and the JSON says what was used.
#[test]
fn ipopt_linear_solver_option_wins_and_is_reported() {
    let t = Tmp::new("ipopt-ls");
    let text = std::fs::read_to_string(scenario("quick_satellites.toml")).unwrap();
    let s = t.path("s.toml");
    std::fs::write(
        &s,
        format!("{text}\n[solver]\nlinear_solver = \"ldl\"\n[solver.ipopt]\nlinear_solver = \"mumps\"\n"),
    )
    .unwrap();
    let o = solve(&s, &t.path("out"), &["--json", "--quiet"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let j = json(&o);
    assert_eq!(j["linear_solver"], "mumps");
    assert!(j["phases"].as_array().unwrap().iter().all(|p| p["ldl"].is_null()));
    assert_eq!(j["verify"]["verdict"], "pass");
}
