use crate::util::*;
use std::path::Path;

fn solve_to(t: &Tmp, scen: &Path) -> std::path::PathBuf {
    let o = solve(scen, &t.0, &["--quiet"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    t.path(&format!("{}.csv", scen.file_stem().unwrap().to_str().unwrap()))
}

fn verify_json(csv: &Path, extra: &[&str]) -> (i32, serde_json::Value, String) {
    let mut args = vec!["verify", csv.to_str().unwrap(), "--json"];
    args.extend_from_slice(extra);
    let o = run(&args);
    (code(&o), json(&o), stderr(&o))
}

/// Re-simulate satellite `p` from its controls (rows t = 0..N), so the file stays consistent.
fn resimulate_sat(h: &[String], rows: &mut [Vec<String>], p: &str, step: f64) {
    let (i11, i12, i21, i22, ip, it) = (
        col(h, &format!("{p}.R11")),
        col(h, &format!("{p}.R12")),
        col(h, &format!("{p}.R21")),
        col(h, &format!("{p}.R22")),
        col(h, &format!("{p}.pi")),
        col(h, &format!("{p}.tau")),
    );
    let f = |r: &Vec<String>, k: usize| r[k].parse::<f64>().unwrap();
    for t in 0..rows.len() - 1 {
        let (c, s, pi, tau) = (f(&rows[t], i11), f(&rows[t], i21), f(&rows[t], ip), f(&rows[t], it));
        let a = (1.0 - (step * pi).powi(2)).sqrt();
        let b = step * pi;
        let (c1, s1) = (c * a - s * b, s * a + c * b);
        let r = &mut rows[t + 1];
        r[i11] = format!("{c1}");
        r[i12] = format!("{}", -s1);
        r[i21] = format!("{s1}");
        r[i22] = format!("{c1}");
        r[ip] = format!("{}", pi + step * tau);
    }
}

#[test]
fn a_closed_form_single_plant_all_certificates_and_adjoints() {
    let t = Tmp::new("verify-a");
    let csv = solve_to(&t, &data("single_lq.toml"));
    let adj = t.path("adj.csv");
    let (c, j, e) = verify_json(&csv, &["--adjoints", adj.to_str().unwrap()]);
    assert_eq!(c, 0, "{e}");
    assert_eq!(j["verdict"], "pass");
    assert_eq!(j["certificate_a"]["holds"], true, "{e}");
    assert_eq!(j["certificate_c"]["holds"], true, "{e}");
    let (h, rows) = read_csv(&csv);
    for r in rows.iter().take(50) {
        let tau: f64 = r[col(&h, "s.tau")].parse().unwrap();
        assert!((tau - 0.004).abs() < 1e-9, "tau {tau}");
    }
    let (ah, arows) = read_csv(&adj);
    assert_eq!(arows.len(), 50);
    for r in &arows {
        let xi: f64 = r[col(&ah, "s.xi_pi")].parse().unwrap();
        let th: f64 = r[col(&ah, "s.theta1")].parse().unwrap();
        assert!((xi - 0.04).abs() < 1e-6 * 0.04 + 1e-9, "xi {xi}");
        assert!(th.abs() < 1e-8, "theta {th}");
    }
}

#[test]
fn b_and_c_converged_schedule_passes_perturbed_fails_at_the_step() {
    let t = Tmp::new("verify-c");
    let csv = solve_to(&t, &data("single_lq.toml"));
    let (c, j, _) = verify_json(&csv, &[]);
    assert_eq!(c, 0);
    assert_eq!(j["certificate_c"]["holds"], true);
    // perturb tau at steps 20 and 21 in opposite directions: pi_N unchanged, angle free
    let (h, mut rows) = read_csv(&csv);
    let it = col(&h, "s.tau");
    rows[20][it] = format!("{}", 0.004 + 2e-4);
    rows[21][it] = format!("{}", 0.004 - 2e-4);
    resimulate_sat(&h, &mut rows, "s", 0.1);
    let bad = t.path("perturbed.csv");
    write_csv(&bad, &h, &rows);
    std::fs::copy(t.path("single_lq.json"), t.path("perturbed.json")).unwrap();
    let (c, j, e) = verify_json(&bad, &[]);
    assert_eq!(c, 1, "{e}");
    assert_eq!(j["primal"]["feasible"], true, "{e}");
    assert_eq!(j["certificate_c"]["holds"], false);
    let worst = j["certificate_c"]["worst"]["step"].as_u64().unwrap();
    assert!(worst == 20 || worst == 21, "worst step {worst}\n{e}");
    assert!(e.contains("NOT first-order optimal"));
}

#[test]
fn d_tampered_state_fails_primal_and_names_the_step() {
    let t = Tmp::new("verify-d");
    let csv = solve_to(&t, &scenario("quick_satellites.toml"));
    let (h, mut rows) = read_csv(&csv);
    let ip = col(&h, "sat1.pi");
    let v: f64 = rows[50][ip].parse().unwrap();
    rows[50][ip] = format!("{}", v + 1e-3);
    write_csv(&csv, &h, &rows);
    let (c, j, e) = verify_json(&csv, &[]);
    assert_eq!(c, 1);
    assert_eq!(j["primal"]["feasible"], false);
    let w = &j["primal"]["dynamics_worst"];
    assert_eq!(w["plant"], "sat1");
    let s = w["step"].as_u64().unwrap();
    assert!(s == 49 || s == 50, "{e}");
    assert!(e.contains("not feasible"));
}

#[test]
fn e_two_plants_driven_at_one_step_fails_multiplexing() {
    let t = Tmp::new("verify-e");
    let csv = solve_to(&t, &scenario("quick_satellites.toml"));
    let (h, mut rows) = read_csv(&csv);
    let ia = col(&h, "active");
    let k = (0..100).find(|&t| rows[t][ia] == "sat1").unwrap();
    rows[k][col(&h, "sat2.tau")] = "0.01".into();
    rows[k][ia] = "sat1+sat2".into();
    resimulate_sat(&h, &mut rows, "sat2", 0.1);
    write_csv(&csv, &h, &rows);
    let (c, j, e) = verify_json(&csv, &[]);
    assert_eq!(c, 1);
    assert_eq!(j["primal"]["multiplexed"], false);
    assert_eq!(j["primal"]["multiplex_worst_step"].as_u64().unwrap() as usize, k);
    assert!(e.contains("not multiplexed"), "{e}");
}

#[test]
fn paper_abnormal_certificate_is_flagged_vacuous() {
    let t = Tmp::new("verify-b");
    let csv = solve_to(&t, &scenario("quick_satellites.toml"));
    let (_, j, e) = verify_json(&csv, &[]);
    assert_eq!(j["certificate_b"]["holds"], true);
    assert!(e.contains("proves nothing"));
}

#[test]
fn transversality_known_answer_linear_quadratic_terminal_cost() {
    let t = Tmp::new("verify-lq");
    let csv = solve_to(&t, &data("lq_terminal.toml"));
    let adj = t.path("adj.csv");
    let (c, j, e) = verify_json(&csv, &["--adjoints", adj.to_str().unwrap()]);
    assert_eq!(c, 0, "{e}");
    assert_eq!(j["certificate_a"]["holds"], true, "{e}");
    assert_eq!(j["certificate_c"]["holds"], true, "{e}");
    let conds: Vec<String> = j["certificate_c"]["conditions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["condition"].as_str().unwrap().to_string())
        .collect();
    assert!(conds.iter().any(|c| c.contains("MP-iii")), "{conds:?}");
    let (h, rows) = read_csv(&csv);
    for r in rows.iter().take(20) {
        let u: f64 = r[col(&h, "p.u1")].parse().unwrap();
        assert!((u + 1.0 / 3.0).abs() < 1e-8, "u {u}");
    }
    let xn: f64 = rows[20][col(&h, "p.x1")].parse().unwrap();
    assert!((xn - 1.0 / 3.0).abs() < 1e-8);
    let (ah, arows) = read_csv(&adj);
    for r in &arows {
        let xi: f64 = r[col(&ah, "p.xi_x1")].parse().unwrap();
        assert!((xi + 10.0 / 3.0).abs() < 1e-6, "xi {xi}");
    }
}

#[test]
fn so3_and_linear_scenarios_solve_and_pass_certificate_c() {
    for s in [
        "two_linear_terminal.toml",
        "two_rigid_bodies.toml",
        "three_satellites.toml",
    ] {
        let t = Tmp::new("verify-models");
        let o = solve(&scenario(s), &t.0, &["--json", "--quiet"]);
        assert_eq!(code(&o), 0, "{s}: {}", stderr(&o));
        let j = json(&o);
        assert_eq!(j["verify"]["certificate_c"]["holds"], true, "{s}");
    }
}
