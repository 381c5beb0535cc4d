//! Each case: exit code 2 and a message that names what is wrong.
use crate::util::*;

fn scen_case(name: &str, text: &str, expect: &[&str]) {
    let t = Tmp::new(&format!("bad-{name}"));
    let p = t.path(&format!("{name}.toml"));
    std::fs::write(&p, text).unwrap();
    let o = run(&["check", p.to_str().unwrap()]);
    assert_eq!(code(&o), 2, "{name}: {}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains(&format!("{name}.toml")),
        "{name}: message does not name the file: {e}"
    );
    for x in expect {
        assert!(e.contains(x), "{name}: message lacks {x:?}: {e}");
    }
    assert!(!e.contains("panicked"), "{name}: panic: {e}");
    // nothing on stdout, where --json output goes (Ipopt explains a bad option there)
    assert!(
        o.stdout.is_empty(),
        "{name}: stdout: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    // solve gives the same message and exit code
    let o2 = solve(&p, &t.path("out"), &["--quiet", "--json"]);
    assert_eq!(code(&o2), 2, "{name} (solve): {}", stderr(&o2));
    assert!(
        o2.stdout.is_empty(),
        "{name} (solve): stdout: {}",
        String::from_utf8_lossy(&o2.stdout)
    );
}

fn base() -> String {
    std::fs::read_to_string(scenario("quick_satellites.toml")).unwrap()
}

#[test]
fn scenario_corpus() {
    let b = base();
    let cases: Vec<(&str, String, Vec<&str>)> = vec![
        ("syntax", b.replace("step = 0.1", "step = = 0.1"), vec!["line"]),
        (
            "unknown_key",
            b.replace("steps = 100", "steps = 100\nstepz = 4"),
            vec!["stepz", "line"],
        ),
        (
            "wrong_type",
            b.replace("steps = 100", "steps = \"many\""),
            vec!["steps"],
        ),
        (
            "relax_hessian",
            format!("{b}\n[solver]\nrelax_hessian = \"newton\"\n"),
            vec!["relax_hessian", "line", "`auto` or `exact`"],
        ),
        (
            // 10,000,000 steps of the two satellites: 240 million Jacobian entries fit, but
            // of 12 copies of them not (checked before anything is built)
            "too_large_for_ipopt",
            {
                let plants: String = b[b.find("[[plant]]").unwrap()..].to_string();
                let extra: String = (0..5)
                    .map(|k| plants.replace("name = \"", &format!("name = \"x{k}")))
                    .collect();
                format!("{}\n{extra}", b.replace("steps = 100", "steps = 10000000"))
            },
            vec!["horizon.steps", "Jacobian nonzeros", "2147483647"],
        ),
        (
            "linear_solver",
            format!("{b}\n[solver]\nlinear_solver = \"pardiso\"\n"),
            vec!["linear_solver", "line", "`auto`, `ldl`, `mumps`"],
        ),
        (
            "ipopt_unknown_option",
            format!("{b}\n[solver.ipopt]\nno_such_option = 3\n"),
            vec!["`solver.ipopt.no_such_option` = 3", "line 26", "not a valid option"],
        ),
        (
            "ipopt_out_of_range",
            format!("{b}\n[solver.ipopt]\nmu_strategy = \"adaptive\"\nmumps_pivtol = 2\n"),
            vec!["`solver.ipopt.mumps_pivtol` = 2", "line 27", "0 <= (1e-06) <= 1"],
        ),
        (
            "ipopt_wrong_type",
            format!("{b}\n[solver]\nipopt = {{ mu_strategy = 3 }}\n"),
            vec!["`solver.ipopt.mu_strategy` = 3", "line 26", "of type  String"],
        ),
        (
            "ipopt_missing_linear_solver",
            format!("{b}\n[solver.ipopt]\nlinear_solver = \"ma27\"\n"),
            vec!["`solver.ipopt`", "MA27 not available", "libhsl.so"],
        ),
        (
            "zero_step",
            b.replace("step = 0.1", "step = 0.0"),
            vec!["horizon.step", "> 0"],
        ),
        (
            "negative_step",
            b.replace("step = 0.1", "step = -0.1"),
            vec!["horizon.step"],
        ),
        (
            "nan_step",
            b.replace("step = 0.1", "step = nan"),
            vec!["horizon.step", "finite"],
        ),
        (
            "inf_bound",
            b.replacen("tau = 0.05", "tau = inf", 1),
            vec!["bounds.tau", "finite"],
        ),
        (
            "zero_steps",
            b.replace("steps = 100", "steps = 0"),
            vec!["horizon.steps", ">= 1"],
        ),
        (
            "no_plants",
            b.split("[[plant]]").next().unwrap().to_string(),
            vec!["plant", "at least one"],
        ),
        (
            "duplicate_names",
            b.replace("name = \"sat2\"", "name = \"sat1\""),
            vec!["duplicate", "sat1"],
        ),
        (
            "unknown_model",
            b.replacen("model = \"satellite\"", "model = \"rocket\"", 1),
            vec!["rocket", "satellite, uw_vehicle"],
        ),
        (
            "unknown_component",
            b.replacen("bounds = { tau = 0.05", "bounds = { torque = 0.05", 1),
            vec!["torque", "valid"],
        ),
        (
            "missing_control_bound",
            b.replacen("bounds = { tau = 0.05, pi = 0.1 }", "bounds = { pi = 0.1 }", 1),
            vec!["bounds.tau", "missing"],
        ),
        (
            "missing_pi_bound",
            b.replacen("bounds = { tau = 0.05, pi = 0.1 }", "bounds = { tau = 0.05 }", 1),
            vec!["bounds.pi", "h*|pi|/J < 1"],
        ),
        (
            "h_pi_max",
            b.replacen("pi = 0.1 }", "pi = 12.0 }", 1),
            vec!["bounds.pi", "must be < 1"],
        ),
        (
            "negative_bound",
            b.replacen("tau = 0.05", "tau = -0.05", 1),
            vec!["bounds.tau", "> 0"],
        ),
        (
            "bad_pair",
            b.replacen("tau = 0.05", "tau = [0.05, -0.05]", 1),
            vec!["bounds.tau", "lo < hi"],
        ),
        (
            "control_set_without_zero",
            b.replacen("tau = 0.05", "tau = [0.01, 0.05]", 1),
            vec!["bounds.tau", "contain 0"],
        ),
        (
            "initial_outside",
            b.replacen(
                "initial = { angle_deg = 0.0, pi = 0.0 }",
                "initial = { angle_deg = 0.0, pi = 0.5 }",
                1,
            ),
            vec!["initial.pi", "outside"],
        ),
        (
            "final_outside",
            b.replacen(
                "final = { angle_deg = 2.0, pi = 0.0 }",
                "final = { angle_deg = 2.0, pi = -0.2 }",
                1,
            ),
            vec!["final.pi", "outside"],
        ),
        (
            "incomplete_initial",
            b.replacen(
                "initial = { angle_deg = 0.0, pi = 0.0 }",
                "initial = { angle_deg = 0.0 }",
                1,
            ),
            vec!["initial", "missing: pi"],
        ),
        (
            "max_active_too_big",
            b.replace("max_active = 1", "max_active = 3"),
            vec!["multiplex.max_active", "between 1 and"],
        ),
        (
            "both_steps_and_duration",
            b.replace("steps = 100", "steps = 100\nduration = 10.0"),
            vec!["horizon", "not both"],
        ),
        (
            "duration_not_multiple",
            b.replace("steps = 100", "duration = 10.05"),
            vec!["horizon.duration", "multiple"],
        ),
        (
            "bad_plant_name",
            b.replace("name = \"sat2\"", "name = \"sat,2\""),
            vec!["name", "letters"],
        ),
        (
            "cost_dimension",
            b.replacen(
                "bounds = { tau = 0.05, pi = 0.1 }",
                "bounds = { tau = 0.05, pi = 0.1 }\ncost = { control = [1.0, 2.0] }",
                1,
            ),
            vec!["cost.control", "needs 1"],
        ),
        (
            "uw_partial_group",
            std::fs::read_to_string(scenario("quick_uw.toml"))
                .unwrap()
                .replacen("x1 = 0.03, ", "", 1),
            vec!["is fixed as a whole"],
        ),
        (
            "mass_on_satellite",
            b.replacen("model = \"satellite\"", "model = \"satellite\"\nmass = 2.0", 1),
            vec!["mass"],
        ),
    ];
    for (n, t, e) in &cases {
        scen_case(n, t, e);
    }
}

#[test]
fn missing_file_and_bad_method_and_bad_option() {
    let o = run(&["check", "/nonexistent/x.toml"]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("/nonexistent/x.toml"));
    let t = Tmp::new("bad-method");
    let o = solve(&scenario("quick_satellites.toml"), &t.0, &["--method", "magic"]);
    assert_eq!(code(&o), 2);
    assert!(stderr(&o).contains("magic") && stderr(&o).contains("pipeline"));
    let p = t.path("opt.toml");
    std::fs::write(&p, base() + "\n[solver.ipopt]\nno_such_option = 3\n").unwrap();
    let o = solve(&p, &t.0, &["--quiet"]);
    assert_eq!(code(&o), 2, "{}", stderr(&o));
    assert!(stderr(&o).contains("no_such_option"), "{}", stderr(&o));
    let o = run(&["solve"]);
    assert_eq!(code(&o), 2);
}

#[test]
fn ipopt_options_written_with_the_other_number_type_are_taken() {
    // `max_iter = 2.0` (a float for an integer option) must reach Ipopt as 2, and
    // `tol = 1` (an integer for a real option) as 1.0; each is seen in the result
    let t = Tmp::new("opt-types");
    let run_with = |extra: &str| {
        let p = t.path("o.toml");
        std::fs::write(&p, format!("{}\n[solver.ipopt]\n{extra}\n", base())).unwrap();
        let o = solve(
            &p,
            &t.path("out"),
            &["--quiet", "--json", "--method", "relax", "--no-verify"],
        );
        (code(&o), json(&o))
    };
    let (c, j) = run_with("max_iter = 2.0");
    assert_eq!(c, 1, "{j}");
    assert_eq!(j["status"], "max_iter", "{j}");
    assert_eq!(j["phases"][0]["iterations"], 2, "{j}");
    // a relaxed result is not multiplexed: exit 1 with status solved
    let (c0, j0) = run_with("mu_strategy = \"adaptive\"");
    let (c1, j1) = run_with("tol = 1");
    assert_eq!((c0, c1), (1, 1), "{j0} {j1}");
    assert_eq!(
        (&j0["status"], &j1["status"]),
        (&"solved".into(), &"solved".into()),
        "{j0} {j1}"
    );
    let its = |j: &serde_json::Value| j["phases"][0]["iterations"].as_u64().unwrap();
    assert!(
        its(&j1) < its(&j0),
        "tol = 1 did not loosen the tolerance: {} vs {}",
        its(&j1),
        its(&j0)
    );
}

fn csv_case(name: &str, edit: impl Fn(&mut Vec<String>, &mut Vec<Vec<String>>), expect: &[&str]) {
    let t = Tmp::new(&format!("badcsv-{name}"));
    let o = solve(&scenario("quick_satellites.toml"), &t.0, &["--quiet"]);
    assert_eq!(code(&o), 0);
    let csv = t.path("quick_satellites.csv");
    let (mut h, mut rows) = read_csv(&csv);
    edit(&mut h, &mut rows);
    write_csv(&csv, &h, &rows);
    let o = run(&["verify", csv.to_str().unwrap()]);
    let e = stderr(&o);
    assert_eq!(code(&o), 2, "{name}: {e}");
    assert!(e.contains("quick_satellites.csv"), "{name}: {e}");
    for x in expect {
        assert!(e.contains(x), "{name}: lacks {x:?}: {e}");
    }
    assert!(!e.contains("panicked"));
}

#[test]
fn csv_corpus() {
    csv_case(
        "missing_column",
        |h, rows| {
            let k = h.iter().position(|c| c == "sat1.pi").unwrap();
            h.remove(k);
            rows.iter_mut().for_each(|r| {
                r.remove(k);
            });
        },
        &["missing column", "sat1.pi"],
    );
    csv_case(
        "semicolon_separated",
        |h, rows| {
            *h = vec![h.join(";")];
            rows.iter_mut().for_each(|r| *r = vec![r.join(";")]);
        },
        &["one column holding ';'", "comma-separated", "missing column"],
    );
    csv_case(
        "extra_column",
        |h, rows| {
            h.push("bogus".into());
            rows.iter_mut().for_each(|r| r.push("1".into()));
        },
        &["unexpected column", "bogus"],
    );
    csv_case(
        "short_row",
        |_, rows| {
            rows[10].pop();
        },
        &["line 12", "fields"],
    );
    csv_case(
        "wrong_step_count",
        |_, rows| {
            rows.pop();
        },
        &["100 data rows", "N = 100"],
    );
    csv_case(
        "text_in_number",
        |h, rows| {
            let k = h.iter().position(|c| c == "sat2.pi").unwrap();
            rows[5][k] = "abc".into();
        },
        &["line 7", "sat2.pi", "not a number"],
    );
    csv_case(
        "nan",
        |h, rows| {
            let k = h.iter().position(|c| c == "sat2.tau").unwrap();
            rows[3][k] = "NaN".into();
        },
        &["line 5", "sat2.tau", "not finite"],
    );
    csv_case(
        "step_out_of_order",
        |_, rows| {
            rows[4][0] = "7".into();
        },
        &["line 6", "step"],
    );
    csv_case(
        "empty_number",
        |h, rows| {
            let k = h.iter().position(|c| c == "sat1.R11").unwrap();
            rows[2][k] = "".into();
        },
        &["line 4", "sat1.R11", "empty"],
    );
}
