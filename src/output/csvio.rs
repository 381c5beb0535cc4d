//! The trajectory CSV: `step,time,active`, then per plant `<plant>.<component>` (rotation as
//! R11,R12,R21,R22; Euclidean states; controls, empty at t = N), optional `<plant>.w` for
//! relaxed results, then `z1,z2` (the paper's auxiliary state, cumulative z(U_t)).
//! Floats are written in their shortest exact (round-trip) form.

use crate::scenario::{Ensemble, InputError};
use crate::traj::Trajectory;
use std::path::Path;

/// CSV column names of one plant.
pub fn plant_columns(p: &crate::scenario::Plant, with_w: bool) -> Vec<String> {
    let md = &p.model;
    let mut c: Vec<String> = md.group_csv_names().iter().map(|s| format!("{}.{s}", p.name)).collect();
    for s in md.euclid_names().iter().chain(md.control_names().iter()) {
        c.push(format!("{}.{s}", p.name));
    }
    if with_w {
        c.push(format!("{}.w", p.name));
    }
    c
}

/// Render the CSV text. From [`ROWS_SPLIT`] rows on, the rows are written in two halves, the
/// second on the helper thread (`crate::par::join`), and joined: the same text.
pub fn to_csv(ens: &Ensemble, traj: &Trajectory) -> String {
    let with_w = traj.w.is_some();
    let mut head = vec!["step".to_string(), "time".into(), "active".into()];
    for p in &ens.plants {
        head.extend(plant_columns(p, with_w));
    }
    head.push("z1".into());
    head.push("z2".into());
    let nn = traj.n();
    let z = crate::verify::primal::z_path(ens, traj);
    // about 20 bytes a number: one allocation for each part of the text
    let cap = |rows: usize| rows * head.len() * 20;
    let mut out = String::with_capacity(cap(nn + 2));
    out.push_str(&head.join(","));
    out.push('\n');
    if nn + 1 >= ROWS_SPLIT {
        // half of the nn + 1 rows
        let k = nn.div_ceil(2);
        let (_, second) = crate::par::join(
            || rows(ens, traj, &z, 0..k, &mut out),
            || {
                let mut s = String::with_capacity(cap(nn + 1 - k));
                rows(ens, traj, &z, k..nn + 1, &mut s);
                s
            },
        );
        out.push_str(&second);
    } else {
        rows(ens, traj, &z, 0..nn + 1, &mut out);
    }
    out
}

/// From this many rows on [`to_csv`] writes its rows in two halves on two threads (the paper
/// satellites at h = 0.5 have 235: about 0.25 ms of formatting, at the end of a run).
pub const ROWS_SPLIT: usize = 128;

/// The CSV rows of the steps `ts` (`z`: the auxiliary state at every step) appended to `out`.
fn rows(ens: &Ensemble, traj: &Trajectory, z: &[[f64; 2]], ts: std::ops::Range<usize>, out: &mut String) {
    use std::fmt::Write;
    let nn = traj.n();
    let mut num = Num::default();
    for t in ts {
        let _ = write!(out, "{t},");
        num.push(out, t as f64 * ens.h);
        out.push(',');
        if t < nn {
            for (k, &i) in traj.active(t).iter().enumerate() {
                if k > 0 {
                    out.push('+');
                }
                out.push_str(&ens.plants[i].name);
            }
        }
        for (i, p) in ens.plants.iter().enumerate() {
            let x = &traj.x[i][t];
            let eo = p.model.euclid_offset();
            for v in p.model.group_to_csv(x).into_iter().chain(x[eo..].iter().copied()) {
                out.push(',');
                num.push(out, v);
            }
            for k in 0..p.model.nu() {
                out.push(',');
                if t < nn {
                    num.push(out, traj.u[i][t][k]);
                }
            }
            if let Some(w) = &traj.w {
                out.push(',');
                if t < nn {
                    num.push(out, w[i][t]);
                }
            }
        }
        for v in z[t] {
            out.push(',');
            num.push(out, v);
        }
        out.push('\n');
    }
}

/// Writes floats in their shortest exact (round-trip) form: `0` for zero, otherwise the `ryu`
/// crate's digits (`1.058e-5`, `45.0`; `NaN`, `inf`, `-inf` as Rust writes them). About 5x
/// fewer instructions than `format!("{v}")` with its allocation per number (callgrind, the
/// paper satellites' two CSV files: docs/speed.md, "`ldl` itself").
#[derive(Default)]
pub struct Num {
    buf: ryu::Buffer,
}

impl Num {
    /// Append `v` to `out`.
    pub fn push(&mut self, out: &mut String, v: f64) {
        if v == 0.0 {
            out.push('0');
        } else {
            out.push_str(self.buf.format(v));
        }
    }
}

/// What reading found besides the trajectory.
#[derive(Debug, Clone, Default)]
pub struct CsvExtras {
    /// max over rows and plants of the group-membership error of the matrices as written.
    pub matrix_drift: f64,
    /// Steps whose `active` column disagrees with the controls.
    pub active_mismatch: Vec<usize>,
}

/// Read a trajectory CSV and check it against the scenario.
pub fn read(path: &Path, ens: &Ensemble) -> Result<(Trajectory, CsvExtras), InputError> {
    let e = |m: String| InputError(format!("{}: {m}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|x| e(format!("cannot read trajectory: {x}")))?;
    let mut rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(true)
        .from_reader(text.as_bytes());
    let headers: Vec<String> = rdr
        .headers()
        .map_err(|x| e(format!("bad CSV header: {x}")))?
        .iter()
        .map(|s| s.trim().to_string())
        .collect();
    let find = |name: &str| headers.iter().position(|h| h == name);
    let with_w = ens.plants.iter().any(|p| find(&format!("{}.w", p.name)).is_some());
    let mut expected = vec!["step".to_string(), "time".into(), "active".into()];
    for p in &ens.plants {
        expected.extend(plant_columns(p, with_w));
    }
    expected.push("z1".into());
    expected.push("z2".into());
    let missing: Vec<&String> = expected.iter().filter(|c| find(c).is_none()).collect();
    if !missing.is_empty() {
        // a whole header in one cell: another separator than the comma
        let sep = match headers.as_slice() {
            [one] => [';', '\t', '|', ' '].into_iter().find(|c| one.contains(*c)),
            _ => None,
        };
        let hint = sep.map_or(String::new(), |c| {
            format!("the header is one column holding {c:?}: the file must be comma-separated; ")
        });
        return Err(e(format!(
            "{hint}missing column(s) {}; the scenario {} expects: {}",
            missing.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", "),
            ens.path.display(),
            expected.join(",")
        )));
    }
    let extra: Vec<&String> = headers.iter().filter(|h| !expected.contains(h)).collect();
    if !extra.is_empty() {
        return Err(e(format!(
            "unexpected column(s) {} (not in scenario {}); valid columns: {}",
            extra.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", "),
            ens.path.display(),
            expected.join(",")
        )));
    }
    let mut dups = headers.clone();
    dups.sort();
    if let Some(w) = dups.windows(2).find(|w| w[0] == w[1]) {
        return Err(e(format!("column `{}` appears twice", w[0])));
    }
    let nn = ens.n;
    let mm = ens.plants.len();
    let mut tx = vec![vec![]; mm];
    let mut tu = vec![vec![]; mm];
    let mut tw = vec![vec![]; mm];
    let mut ex = CsvExtras::default();
    let mut rows = 0usize;
    for (r, rec) in rdr.records().enumerate() {
        let line = r + 2;
        let rec = rec.map_err(|x| e(format!("line {line}: {x}")))?;
        if rec.len() != headers.len() {
            return Err(e(format!(
                "line {line}: {} fields, the header has {}",
                rec.len(),
                headers.len()
            )));
        }
        if r > nn {
            return Err(e(format!(
                "line {line}: more rows than steps: the scenario has N = {nn}, so {} rows (t = 0..N)",
                nn + 1
            )));
        }
        let t = r;
        let get = |col: &str, opt: bool| -> Result<Option<f64>, InputError> {
            let j = find(col).expect("checked above");
            let s = rec[j].trim();
            if s.is_empty() {
                if opt {
                    return Ok(None);
                }
                return Err(e(format!("line {line}, column `{col}`: empty; a number is needed")));
            }
            let v: f64 = s
                .parse()
                .map_err(|_| e(format!("line {line}, column `{col}`: {s:?} is not a number")))?;
            if !v.is_finite() {
                return Err(e(format!("line {line}, column `{col}`: {s} is not finite")));
            }
            Ok(Some(v))
        };
        let step = get("step", false)?.unwrap_or(-1.0);
        if step != t as f64 {
            return Err(e(format!(
                "line {line}, column `step`: {step} where {t} was expected (rows are t = 0..N in order)"
            )));
        }
        let act_txt = rec[find("active").expect("checked")].trim().to_string();
        for (i, p) in ens.plants.iter().enumerate() {
            let c = |s: &str| format!("{}.{s}", p.name);
            let md = &p.model;
            let mut gv = vec![];
            for s in md.group_csv_names() {
                gv.push(get(&c(&s), false)?.unwrap_or(0.0));
            }
            let (mut x, drift) = md.group_from_csv(&gv);
            ex.matrix_drift = ex.matrix_drift.max(drift);
            for s in md.euclid_names() {
                x.push(get(&c(&s), false)?.unwrap_or(0.0));
            }
            tx[i].push(x);
            if t < nn {
                let mut u = vec![];
                for s in md.control_names() {
                    u.push(get(&c(&s), false)?.unwrap_or(0.0));
                }
                tu[i].push(u);
                if with_w {
                    tw[i].push(get(&c("w"), false)?.unwrap_or(0.0));
                }
            }
        }
        if t < nn {
            let mut names: Vec<String> = act_txt.split('+').filter(|s| !s.is_empty()).map(String::from).collect();
            names.sort();
            let mut actual: Vec<String> = (0..mm)
                .filter(|&i| tu[i][t].iter().any(|v| *v != 0.0))
                .map(|i| ens.plants[i].name.clone())
                .collect();
            actual.sort();
            if names != actual {
                ex.active_mismatch.push(t);
            }
        }
        rows += 1;
    }
    if rows != nn + 1 {
        return Err(e(format!(
            "{rows} data rows; the scenario has N = {nn} steps, so {} rows (t = 0..N) are needed",
            nn + 1
        )));
    }
    Ok((
        Trajectory {
            h: ens.h,
            x: tx,
            u: tu,
            w: with_w.then_some(tw),
        },
        ex,
    ))
}
