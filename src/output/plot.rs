//! SVG figures of a trajectory (pure Rust, `plotters` SVG backend, no system libraries):
//! controls with the schedule strip, Euclidean states with their bounds, group states
//! (angle; the paper's cylinder of angle and momentum; x-y paths; SO(3) attitude error) and,
//! with the verifier's adjoints CSV, adjoints and switching gains.

use crate::plant::GroupKind;
use crate::scenario::Ensemble;
use crate::traj::Trajectory;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

type PlotResult<T> = Result<T, String>;

fn unit_of(model: &crate::plant::Model, name: &str) -> &'static str {
    use crate::plant::Model::*;
    match (model, name) {
        (Satellite { .. } | UwVehicle { .. }, "pi") => "N m s",
        (Satellite { .. } | UwVehicle { .. }, "tau") => "N m",
        (UwVehicle { .. }, "v1" | "v2") => "m/s",
        (UwVehicle { .. }, "f1" | "f2") => "N",
        (RigidBody { .. }, "pi1" | "pi2" | "pi3") => "N m s",
        (RigidBody { .. }, "u1" | "u2" | "u3") => "N m",
        _ => "-",
    }
}

fn color(i: usize) -> RGBColor {
    let c = Palette99::pick(i).to_rgba();
    RGBColor(c.0, c.1, c.2)
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in vals.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (-1.0, 1.0);
    }
    let pad = ((hi - lo) * 0.05).max(1e-12 * (1.0 + hi.abs()));
    (lo - pad, hi + pad)
}

/// The data range, widened to include a bound that lies within half a span of it.
fn with_bounds((lo, hi): (f64, f64), bounds: impl Iterator<Item = f64>) -> (f64, f64) {
    let span = hi - lo;
    let (mut a, mut b) = (lo, hi);
    for v in bounds.filter(|v| v.is_finite()) {
        if v >= lo - 0.5 * span && v <= hi + 0.5 * span {
            a = a.min(v - 0.02 * span);
            b = b.max(v + 0.02 * span);
        }
    }
    (a, b)
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

type Chart2d<'a, 'b> = ChartContext<
    'a,
    SVGBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A labelled line with its legend entry.
fn line<'a, 'b: 'a>(
    ch: &mut Chart2d<'a, 'b>,
    pts: impl IntoIterator<Item = (f64, f64)>,
    c: RGBColor,
    width: u32,
    label: impl Into<String>,
) -> PlotResult<()> {
    ch.draw_series(LineSeries::new(pts, c.stroke_width(width)))
        .map_err(err)?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
    Ok(())
}

/// A time-series panel: caption, time axis [0, tmax] in seconds, y axis over lo..hi labelled
/// `ydesc`.
fn time_chart<'a, 'b: 'a>(
    area: &'a DrawingArea<SVGBackend<'b>, plotters::coord::Shift>,
    caption: impl AsRef<str>,
    ydesc: &str,
    tmax: f64,
    (lo, hi): (f64, f64),
) -> PlotResult<Chart2d<'a, 'b>> {
    let mut ch = ChartBuilder::on(area)
        .caption(caption.as_ref(), ("sans-serif", 16))
        .margin(8)
        .x_label_area_size(30)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..tmax, lo..hi)
        .map_err(err)?;
    ch.configure_mesh()
        .x_desc("time [s]")
        .y_desc(ydesc)
        .draw()
        .map_err(err)?;
    Ok(ch)
}

/// One line per plant `plants[j]`, series `ys[j]` over the times `tt`, in the plant's colour.
fn plant_lines<'a, 'b: 'a>(
    ch: &mut Chart2d<'a, 'b>,
    ens: &Ensemble,
    plants: &[usize],
    tt: &[f64],
    ys: &[Vec<f64>],
) -> PlotResult<()> {
    for (j, &i) in plants.iter().enumerate() {
        line(
            ch,
            tt.iter().copied().zip(ys[j].iter().copied()),
            color(i * 7),
            2,
            ens.plants[i].name.clone(),
        )?;
    }
    Ok(())
}

/// The legend box every figure uses.
fn legend<'a, 'b: 'a, CT: plotters::coord::CoordTranslate>(
    ch: &mut ChartContext<'a, SVGBackend<'b>, CT>,
) -> PlotResult<()> {
    ch.configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
        .map_err(err)
}

/// Write every figure for `traj` into `dir`; returns the files written.
pub fn plot_all(
    ens: &Ensemble,
    traj: &Trajectory,
    adjoints: Option<&Path>,
    dir: &Path,
    stem: &str,
) -> PlotResult<Vec<PathBuf>> {
    let mut out = vec![];
    let mut put = |name: &str, svg: String| -> PlotResult<()> {
        let p = dir.join(format!("{stem}.{name}.svg"));
        super::write_atomic(&p, svg.as_bytes()).map_err(|e| format!("{}: cannot write: {e}", p.display()))?;
        out.push(p);
        Ok(())
    };
    put("controls", controls(ens, traj)?)?;
    put("states", states(ens, traj)?)?;
    if ens.plants.iter().any(|p| p.model.group() != GroupKind::Trivial) {
        put("group", group(ens, traj)?)?;
    }
    if let Some(a) = adjoints {
        put("adjoints", adjoint_plot(ens, a)?)?;
    }
    Ok(out)
}

fn times(ens: &Ensemble, n: usize) -> Vec<f64> {
    (0..n).map(|t| t as f64 * ens.h).collect()
}

/// Controls per plant against time, with the schedule strip (which plant is driven).
pub fn controls(ens: &Ensemble, traj: &Trajectory) -> PlotResult<String> {
    let mm = ens.plants.len();
    let n = traj.n();
    let tt = times(ens, n + 1);
    let tmax = tt[n].max(1e-12);
    let mut s = String::new();
    {
        let h = 220 * mm as u32 + 160;
        let root = SVGBackend::with_string(&mut s, (1000, h)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (strip, rest) = root.split_vertically(130);
        // schedule strip
        let mut ch = ChartBuilder::on(&strip)
            .caption(
                format!("{}: schedule (plant driven at each step)", ens.name),
                ("sans-serif", 18),
            )
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(90)
            .build_cartesian_2d(0.0..tmax, 0.0..mm as f64)
            .map_err(err)?;
        ch.configure_mesh()
            .x_desc("time [s]")
            .y_labels(0)
            .disable_y_mesh()
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(err)?;
        for (i, p) in ens.plants.iter().enumerate() {
            let c = color(i);
            ch.draw_series(
                (0..n)
                    .filter(|&t| traj.u[i][t].iter().any(|v| *v != 0.0))
                    .map(|t| Rectangle::new([(tt[t], i as f64 + 0.1), (tt[t] + ens.h, i as f64 + 0.9)], c.filled())),
            )
            .map_err(err)?
            .label(&p.name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
            let style = TextStyle::from(("sans-serif", 13).into_font()).pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Right,
                plotters::style::text_anchor::VPos::Center,
            ));
            ch.draw_series([Text::new(p.name.clone(), (-0.01 * tmax, i as f64 + 0.5), style)])
                .map_err(err)?;
        }
        let panels = rest.split_evenly((mm, 1));
        for (i, p) in ens.plants.iter().enumerate() {
            let names = p.model.control_names();
            let (lo, hi) = with_bounds(
                range((0..n).flat_map(|t| traj.u[i][t].clone())),
                p.ulo.iter().chain(p.uhi.iter()).copied(),
            );
            let mut ch = time_chart(
                &panels[i],
                format!(
                    "{} controls (bounds: {}; dashed when in view)",
                    p.name,
                    names
                        .iter()
                        .enumerate()
                        .map(|(k, nm)| format!("{nm} in [{}, {}]", p.ulo[k], p.uhi[k]))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
                "control (units in legend)",
                tmax,
                (lo, hi),
            )?;
            for (k, nm) in names.iter().enumerate() {
                let c = color(i * 7 + k);
                // a step function: u_t holds on [t h, (t+1) h)
                let pts: Vec<(f64, f64)> = (0..n)
                    .flat_map(|t| [(tt[t], traj.u[i][t][k]), (tt[t + 1], traj.u[i][t][k])])
                    .collect();
                line(
                    &mut ch,
                    pts,
                    c,
                    1,
                    format!("{}.{nm} [{}]", p.name, unit_of(&p.model, nm)),
                )?;
            }
            for b in [p.ulo.clone(), p.uhi.clone()]
                .iter()
                .flatten()
                .copied()
                .filter(|b| *b >= lo && *b <= hi)
                .collect::<Vec<_>>()
            {
                ch.draw_series(DashedLineSeries::new(
                    vec![(0.0, b), (tmax, b)],
                    4,
                    4,
                    BLACK.mix(0.4).stroke_width(1),
                ))
                .map_err(err)?;
            }
            legend(&mut ch)?;
        }
        root.present().map_err(err)?;
    }
    Ok(s)
}

/// Euclidean states against time with their bounds (dashed).
pub fn states(ens: &Ensemble, traj: &Trajectory) -> PlotResult<String> {
    let mm = ens.plants.len();
    let n = traj.n();
    let tt = times(ens, n + 1);
    let tmax = tt[n].max(1e-12);
    let mut s = String::new();
    {
        let root = SVGBackend::with_string(&mut s, (1000, 240 * mm as u32 + 20)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let panels = root.split_evenly((mm, 1));
        for (i, p) in ens.plants.iter().enumerate() {
            let eo = p.model.euclid_offset();
            let names = p.model.euclid_names();
            let vals = (0..=n).flat_map(|t| traj.x[i][t][eo..].to_vec());
            let bounds = p.xlo[eo..]
                .iter()
                .chain(p.xhi[eo..].iter())
                .copied()
                .filter(|v| v.is_finite());
            let (lo, hi) = with_bounds(range(vals), bounds);
            let mut ch = time_chart(
                &panels[i],
                format!("{} states (bounds dashed when in view)", p.name),
                "state (units in legend)",
                tmax,
                (lo, hi),
            )?;
            for (k, nm) in names.iter().enumerate() {
                let c = color(i * 7 + k);
                line(
                    &mut ch,
                    (0..=n).map(|t| (tt[t], traj.x[i][t][eo + k])),
                    c,
                    2,
                    format!("{}.{nm} [{}]", p.name, unit_of(&p.model, nm)),
                )?;
                for b in [p.xlo[eo + k], p.xhi[eo + k]] {
                    if b.is_finite() && b >= lo && b <= hi {
                        ch.draw_series(DashedLineSeries::new(
                            vec![(0.0, b), (tmax, b)],
                            4,
                            4,
                            c.mix(0.6).stroke_width(1),
                        ))
                        .map_err(err)?;
                    }
                }
            }
            legend(&mut ch)?;
        }
        root.present().map_err(err)?;
    }
    Ok(s)
}

/// Unwrapped angle of SO(2)/SE(2) coordinates along the trajectory.
fn unwrapped_angle(xs: &[Vec<f64>]) -> Vec<f64> {
    let mut out = Vec::with_capacity(xs.len());
    let mut prev = 0.0;
    for (t, x) in xs.iter().enumerate() {
        let a = x[1].atan2(x[0]);
        let v = if t == 0 {
            a
        } else {
            prev + (a - prev + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
        };
        out.push(v);
        prev = v;
    }
    out
}

/// Group states: angle (SO(2), SE(2)), the cylinder of angle and momentum (SO(2)), x-y path
/// (SE(2)), attitude error |log(R_f^T R_t)| (SO(3)).
pub fn group(ens: &Ensemble, traj: &Trajectory) -> PlotResult<String> {
    let n = traj.n();
    let tt = times(ens, n + 1);
    let tmax = tt[n].max(1e-12);
    let planar: Vec<usize> = (0..ens.plants.len())
        .filter(|&i| matches!(ens.plants[i].model.group(), GroupKind::So2 | GroupKind::Se2))
        .collect();
    let se2: Vec<usize> = (0..ens.plants.len())
        .filter(|&i| ens.plants[i].model.group() == GroupKind::Se2)
        .collect();
    let so2: Vec<usize> = (0..ens.plants.len())
        .filter(|&i| ens.plants[i].model.group() == GroupKind::So2)
        .collect();
    let so3: Vec<usize> = (0..ens.plants.len())
        .filter(|&i| ens.plants[i].model.group() == GroupKind::So3)
        .collect();
    let npanel = (!planar.is_empty()) as usize
        + (!so2.is_empty()) as usize
        + (!se2.is_empty()) as usize
        + (!so3.is_empty()) as usize;
    let mut s = String::new();
    {
        let root = SVGBackend::with_string(&mut s, (1000, 420 * npanel.max(1) as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let panels = root.split_evenly((npanel.max(1), 1));
        let mut k = 0;
        if !planar.is_empty() {
            let angles: Vec<Vec<f64>> = planar
                .iter()
                .map(|&i| unwrapped_angle(&traj.x[i]).iter().map(|a| a.to_degrees()).collect())
                .collect();
            let (lo, hi) = range(angles.iter().flatten().copied());
            let mut ch = time_chart(&panels[k], "attitude angle", "angle [deg]", tmax, (lo, hi))?;
            plant_lines(&mut ch, ens, &planar, &tt, &angles)?;
            legend(&mut ch)?;
            k += 1;
        }
        if !so2.is_empty() {
            // the cylinder: (cos angle, sin angle, momentum)
            let (plo, phi) = range(so2.iter().flat_map(|&i| (0..=n).map(move |t| traj.x[i][t][2])));
            let mut ch = ChartBuilder::on(&panels[k])
                .caption(
                    "cylinder view: (cos angle, sin angle) and momentum pi",
                    ("sans-serif", 16),
                )
                .margin(8)
                .build_cartesian_3d(-1.1..1.1, plo..phi, -1.1..1.1)
                .map_err(err)?;
            ch.with_projection(|mut pb| {
                pb.pitch = 0.35;
                pb.yaw = 0.6;
                pb.scale = 0.85;
                pb.into_matrix()
            });
            ch.configure_axes().draw().map_err(err)?;
            for &i in &so2 {
                let c = color(i * 7);
                ch.draw_series(LineSeries::new(
                    (0..=n).map(|t| (traj.x[i][t][0], traj.x[i][t][2], traj.x[i][t][1])),
                    c.stroke_width(2),
                ))
                .map_err(err)?
                .label(format!("{} (y axis: pi [N m s])", ens.plants[i].name))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
            }
            legend(&mut ch)?;
            k += 1;
        }
        if !se2.is_empty() {
            let (xlo, xhi) = range(se2.iter().flat_map(|&i| (0..=n).map(move |t| traj.x[i][t][2])));
            let (ylo, yhi) = range(se2.iter().flat_map(|&i| (0..=n).map(move |t| traj.x[i][t][3])));
            let mut ch = ChartBuilder::on(&panels[k])
                .caption("vehicle paths", ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(30)
                .y_label_area_size(70)
                .build_cartesian_2d(xlo..xhi, ylo..yhi)
                .map_err(err)?;
            ch.configure_mesh()
                .x_desc("x1 [m]")
                .y_desc("x2 [m]")
                .draw()
                .map_err(err)?;
            for &i in &se2 {
                let c = color(i * 7);
                line(
                    &mut ch,
                    (0..=n).map(|t| (traj.x[i][t][2], traj.x[i][t][3])),
                    c,
                    2,
                    ens.plants[i].name.clone(),
                )?;
                ch.draw_series([Circle::new((traj.x[i][n][2], traj.x[i][n][3]), 4, c.filled())])
                    .map_err(err)?;
            }
            legend(&mut ch)?;
            k += 1;
        }
        if !so3.is_empty() {
            let errs: Vec<Vec<f64>> = so3
                .iter()
                .map(|&i| {
                    let p = &ens.plants[i];
                    let target = if p.final_group_fixed() {
                        p.xf[..9].to_vec()
                    } else {
                        traj.x[i][n][..9].to_vec()
                    };
                    (0..=n)
                        .map(|t| {
                            let mut e = [0.0; 3];
                            p.model.group_error(&traj.x[i][t], &target, &mut e);
                            (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt().to_degrees()
                        })
                        .collect()
                })
                .collect();
            let (lo, hi) = range(errs.iter().flatten().copied().chain([0.0]));
            let mut ch = time_chart(
                &panels[k],
                "attitude error |log(R_f^T R_t)|",
                "error [deg]",
                tmax,
                (lo, hi),
            )?;
            plant_lines(&mut ch, ens, &so3, &tt, &errs)?;
            legend(&mut ch)?;
        }
        root.present().map_err(err)?;
    }
    Ok(s)
}

/// Adjoints xi per plant and the switching gains, from the verifier's adjoints CSV.
pub fn adjoint_plot(ens: &Ensemble, path: &Path) -> PlotResult<String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines
        .next()
        .ok_or_else(|| format!("{}: empty", path.display()))?
        .split(',')
        .collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    let num = |r: &Vec<&str>, k: usize| r.get(k).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN);
    let t: Vec<f64> = rows.iter().map(|r| num(r, 0) * ens.h).collect();
    let tmax = t.last().copied().unwrap_or(1.0).max(1e-12);
    let xi_cols: Vec<usize> = (0..head.len()).filter(|&k| head[k].contains(".xi_")).collect();
    let g = head.iter().position(|h| *h == "switch_gain").ok_or_else(|| {
        format!(
            "{}: no switch_gain column (not an adjoints CSV from `verify --adjoints`)",
            path.display()
        )
    })?;
    let mut s = String::new();
    {
        let root = SVGBackend::with_string(&mut s, (1000, 700)).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (a, b) = root.split_vertically(400);
        let (lo, hi) = range(xi_cols.iter().flat_map(|&k| rows.iter().map(move |r| num(r, k))));
        let mut ch = time_chart(
            &a,
            "Euclidean adjoints xi (certificate C)",
            "xi [cost / state unit]",
            tmax,
            (lo, hi),
        )?;
        for (j, &k) in xi_cols.iter().enumerate() {
            let c = color(j * 5);
            line(
                &mut ch,
                rows.iter().enumerate().map(|(i, r)| (t[i], num(r, k))),
                c,
                2,
                head[k].to_string(),
            )?;
        }
        legend(&mut ch)?;
        let (lo, hi) = range(rows.iter().map(|r| num(r, g)).chain([0.0]));
        let mut ch = time_chart(
            &b,
            "switching gain (> 0: driving another plant pays, first order)",
            "gain [cost]",
            tmax,
            (lo, hi),
        )?;
        line(
            &mut ch,
            rows.iter().enumerate().map(|(i, r)| (t[i], num(r, g))),
            RED,
            1,
            "switch_gain",
        )?;
        legend(&mut ch)?;
        root.present().map_err(err)?;
    }
    Ok(s)
}
