//! Scenario files: the TOML schema (unknown keys are errors) and its validation into an
//! [`Ensemble`]: plants with models, bounds, boundary conditions and costs, ready for the NLP.

use crate::plant::Model;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A bad input: the message names the file, the key and what would be valid.
#[derive(Debug)]
pub struct InputError(pub String);
impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for InputError {}

/// A bound in a scenario: `b` means [-b, b]; `[lo, hi]` is explicit.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(untagged)]
pub enum BoundSpec {
    /// Symmetric bound b > 0.
    Sym(f64),
    /// Explicit [lo, hi].
    Pair([f64; 2]),
}

/// `[horizon]`
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct HorizonSpec {
    /// Step length h in seconds.
    pub step: f64,
    /// Number of steps N.
    pub steps: Option<i64>,
    /// Duration T in seconds (N = T / h, must be a whole number).
    pub duration: Option<f64>,
}

/// `[multiplex]`
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MultiplexSpec {
    /// At most this many plants driven per step (m of M).
    #[serde(default = "one")]
    pub max_active: i64,
}
fn one() -> i64 {
    1
}
impl Default for MultiplexSpec {
    fn default() -> Self {
        MultiplexSpec { max_active: 1 }
    }
}

/// `[plant.cost]`
#[derive(Debug, Clone, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub struct CostSpec {
    /// Control weight r (scalar, or one per control component): cost sum r u^2 / 2.
    pub control: Option<toml::Value>,
}

/// One `[[plant]]` table.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Unique name (letters, digits, `_`, `-`), used in CSV columns.
    pub name: String,
    /// Model name: `satellite` or `uw_vehicle`.
    pub model: String,
    /// Inertia J in F(h pi / J) (default 1, as printed in the paper).
    pub inertia: Option<f64>,
    /// Mass m (uw_vehicle, default 1).
    pub mass: Option<f64>,
    /// Initial state: `angle_deg` (or `angle` in rad) and Euclidean components.
    pub initial: BTreeMap<String, f64>,
    /// Final state: the same keys; components left out are free.
    #[serde(default)]
    pub r#final: BTreeMap<String, f64>,
    /// Bounds on controls (required) and states (optional), by component name.
    #[serde(default)]
    pub bounds: BTreeMap<String, BoundSpec>,
    /// Cost weights.
    #[serde(default)]
    pub cost: CostSpec,
}

/// `[solver]`
#[derive(Debug, Clone, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub struct SolverSpec {
    /// Method: `pipeline` (default), `relax`, `schedule`, `zstate`, `mpcc`.
    pub method: Option<String>,
    /// Ipopt iteration limit per NLP solve (default 3000).
    pub max_iter: Option<i64>,
    /// Ipopt tolerance (default 1e-8).
    pub tol: Option<f64>,
    /// Wall/CPU time limit in seconds for each Ipopt run.
    pub time_limit: Option<f64>,
    /// Raw Ipopt options (string, integer or float values).
    #[serde(default)]
    pub ipopt: BTreeMap<String, toml::Value>,
}

/// The whole scenario file.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    /// Scenario name.
    pub name: Option<String>,
    /// Free text.
    pub description: Option<String>,
    /// Horizon.
    pub horizon: HorizonSpec,
    /// Multiplexing.
    #[serde(default)]
    pub multiplex: MultiplexSpec,
    /// Plants.
    #[serde(default)]
    pub plant: Vec<PlantSpec>,
    /// Solver settings.
    #[serde(default)]
    pub solver: SolverSpec,
}

/// A validated plant.
#[derive(Debug, Clone)]
pub struct Plant {
    /// Name.
    pub name: String,
    /// Model.
    pub model: Model,
    /// Initial NLP state.
    pub x0: Vec<f64>,
    /// Final NLP state; NaN where free. Group coords are all fixed or all NaN.
    pub xf: Vec<f64>,
    /// State bounds (NLP coordinates; +-inf where none; group coords unbounded) for t = 1..N-1.
    pub xlo: Vec<f64>,
    /// Upper state bounds.
    pub xhi: Vec<f64>,
    /// Control bounds.
    pub ulo: Vec<f64>,
    /// Upper control bounds.
    pub uhi: Vec<f64>,
    /// Control weights r.
    pub r: Vec<f64>,
}

impl Plant {
    /// Whether the final group element is fixed.
    pub fn final_group_fixed(&self) -> bool {
        !self.xf[0].is_nan()
    }
    /// Control scale per component: max(|lo|, |hi|).
    pub fn uscale(&self) -> Vec<f64> {
        self.ulo
            .iter()
            .zip(&self.uhi)
            .map(|(a, b)| a.abs().max(b.abs()))
            .collect()
    }
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Ensemble {
    /// Name.
    pub name: String,
    /// Step h.
    pub h: f64,
    /// Steps N.
    pub n: usize,
    /// m of m-of-M.
    pub m: usize,
    /// Plants.
    pub plants: Vec<Plant>,
    /// Solver settings as written.
    pub solver: SolverSpec,
    /// The spec it came from.
    pub spec: ScenarioSpec,
    /// File it came from.
    pub path: PathBuf,
}

/// Read and validate a scenario file.
pub fn load(path: &Path) -> Result<Ensemble, InputError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| InputError(format!("{}: cannot read scenario: {e}", path.display())))?;
    parse(&text, path)
}

/// Parse and validate scenario text (`path` only names it in messages).
pub fn parse(text: &str, path: &Path) -> Result<Ensemble, InputError> {
    let spec: ScenarioSpec =
        toml::from_str(text).map_err(|e| InputError(format!("{}: {}", path.display(), e.to_string().trim_end())))?;
    validate(spec, path)
}

fn err<T>(path: &Path, key: &str, msg: impl std::fmt::Display) -> Result<T, InputError> {
    Err(InputError(format!("{}: `{key}`: {msg}", path.display())))
}

fn finite(path: &Path, key: &str, v: f64) -> Result<f64, InputError> {
    if v.is_finite() {
        Ok(v)
    } else {
        err(path, key, format!("must be a finite number, got {v}"))
    }
}

/// Validate a parsed spec.
pub fn validate(spec: ScenarioSpec, path: &Path) -> Result<Ensemble, InputError> {
    let h = finite(path, "horizon.step", spec.horizon.step)?;
    if h <= 0.0 {
        return err(path, "horizon.step", format!("must be > 0 (seconds), got {h}"));
    }
    let n = match (spec.horizon.steps, spec.horizon.duration) {
        (Some(_), Some(_)) => return err(path, "horizon", "give `steps` or `duration`, not both"),
        (None, None) => return err(path, "horizon", "missing `steps` (N) or `duration` (T seconds)"),
        (Some(s), None) => {
            if s < 1 {
                return err(path, "horizon.steps", format!("must be >= 1, got {s}"));
            }
            if s > 10_000_000 {
                return err(path, "horizon.steps", format!("must be <= 10000000, got {s}"));
            }
            s as usize
        }
        (None, Some(t)) => {
            let t = finite(path, "horizon.duration", t)?;
            let k = (t / h).round();
            if t <= 0.0 || (k * h - t).abs() > 1e-9 * t.max(1.0) || k < 1.0 {
                return err(
                    path,
                    "horizon.duration",
                    format!("must be a positive whole multiple of step {h}, got {t}"),
                );
            }
            if k > 1e7 {
                return err(path, "horizon.duration", "gives more than 10000000 steps");
            }
            k as usize
        }
    };
    if spec.plant.is_empty() {
        return err(path, "plant", "no [[plant]] table: a scenario needs at least one plant");
    }
    let mm = spec.plant.len();
    let m = spec.multiplex.max_active;
    if m < 1 || m as usize > mm {
        return err(
            path,
            "multiplex.max_active",
            format!("must be between 1 and the number of plants ({mm}), got {m}"),
        );
    }
    let mut plants = Vec::new();
    let mut names = std::collections::HashSet::new();
    for (ip, p) in spec.plant.iter().enumerate() {
        let at = format!("plant[{ip}]");
        if p.name.is_empty()
            || !p
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return err(
                path,
                &format!("{at}.name"),
                format!("{:?}: use letters, digits, `_` or `-` (it names CSV columns)", p.name),
            );
        }
        if !names.insert(p.name.clone()) {
            return err(
                path,
                &format!("{at}.name"),
                format!("duplicate plant name {:?}", p.name),
            );
        }
        let at = format!("plant {:?}", p.name);
        let inertia = finite(path, &format!("{at}.inertia"), p.inertia.unwrap_or(1.0))?;
        if inertia <= 0.0 {
            return err(path, &format!("{at}.inertia"), format!("must be > 0, got {inertia}"));
        }
        let model = match p.model.as_str() {
            "satellite" => {
                if p.mass.is_some() {
                    return err(
                        path,
                        &format!("{at}.mass"),
                        "the satellite model has no mass (only `inertia`)",
                    );
                }
                Model::Satellite { inertia }
            }
            "uw_vehicle" => {
                let mass = finite(path, &format!("{at}.mass"), p.mass.unwrap_or(1.0))?;
                if mass <= 0.0 {
                    return err(path, &format!("{at}.mass"), format!("must be > 0, got {mass}"));
                }
                Model::UwVehicle { mass, inertia }
            }
            other => {
                return err(
                    path,
                    &format!("{at}.model"),
                    format!("unknown model {other:?}; valid: satellite, uw_vehicle"),
                );
            }
        };
        plants.push(plant(path, &at, p, model, h)?);
    }
    Ok(Ensemble {
        name: spec.name.clone().unwrap_or_else(|| {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        }),
        h,
        n,
        m: m as usize,
        plants,
        solver: spec.solver.clone(),
        spec,
        path: path.to_path_buf(),
    })
}

fn plant(path: &Path, at: &str, p: &PlantSpec, model: Model, h: f64) -> Result<Plant, InputError> {
    let info = model.info();
    let nx = model.nx();
    let eoff = model.euclid_offset();
    let state_names = model.state_names();
    let mut allowed_state: Vec<String> = vec!["angle_deg".into(), "angle".into()];
    allowed_state.extend(state_names[2..].iter().map(|s| s.to_string()));
    // boundary conditions
    let read_bc = |tbl: &BTreeMap<String, f64>, which: &str, all: bool| -> Result<Vec<f64>, InputError> {
        for (k, v) in tbl {
            if !allowed_state.contains(k) {
                return err(
                    path,
                    &format!("{at}.{which}.{k}"),
                    format!(
                        "unknown state component; valid for {}: {}",
                        info.name,
                        allowed_state.join(", ")
                    ),
                );
            }
            finite(path, &format!("{at}.{which}.{k}"), *v)?;
        }
        if tbl.contains_key("angle") && tbl.contains_key("angle_deg") {
            return err(
                path,
                &format!("{at}.{which}"),
                "give `angle` (rad) or `angle_deg`, not both",
            );
        }
        let angle = tbl
            .get("angle")
            .copied()
            .or(tbl.get("angle_deg").map(|d| d.to_radians()));
        let mut x = vec![f64::NAN; nx];
        let group_keys: Vec<&str> = info.group_extra.to_vec();
        let have_group = angle.is_some() as usize + group_keys.iter().filter(|k| tbl.contains_key(**k)).count();
        if have_group > 0 && have_group < 1 + group_keys.len() {
            return err(
                path,
                &format!("{at}.{which}"),
                format!(
                    "the group state is fixed as a whole: give angle_deg (or angle){} or none of them",
                    group_keys.iter().map(|k| format!(", {k}")).collect::<String>()
                ),
            );
        }
        if let Some(a) = angle {
            let pos = [
                tbl.get("x1").copied().unwrap_or(0.0),
                tbl.get("x2").copied().unwrap_or(0.0),
            ];
            let g = model.group_coords(a, pos);
            x[..g.len()].copy_from_slice(&g);
        }
        for (k, name) in state_names.iter().enumerate().skip(eoff) {
            if let Some(v) = tbl.get(*name) {
                x[k] = *v;
            }
        }
        if all {
            let missing: Vec<&str> = allowed_state
                .iter()
                .map(|s| s.as_str())
                .filter(|k| *k != "angle" && *k != "angle_deg")
                .filter(|k| !tbl.contains_key(*k))
                .collect();
            if angle.is_none() || !missing.is_empty() {
                let mut miss: Vec<&str> = vec![];
                if angle.is_none() {
                    miss.push("angle_deg");
                }
                miss.extend(missing);
                return err(
                    path,
                    &format!("{at}.{which}"),
                    format!("the initial state must be complete; missing: {}", miss.join(", ")),
                );
            }
        }
        Ok(x)
    };
    let x0 = read_bc(&p.initial, "initial", true)?;
    let xf = read_bc(&p.r#final, "final", false)?;
    // bounds
    let mut ulo = vec![f64::NAN; model.nu()];
    let mut uhi = vec![f64::NAN; model.nu()];
    let mut xlo = vec![f64::NEG_INFINITY; nx];
    let mut xhi = vec![f64::INFINITY; nx];
    let mut valid: Vec<&str> = info.controls.to_vec();
    valid.extend(state_names[2..].iter());
    for (k, b) in &p.bounds {
        let key = format!("{at}.bounds.{k}");
        let (lo, hi) = match b {
            BoundSpec::Sym(v) => {
                let v = finite(path, &key, *v)?;
                if v <= 0.0 {
                    return err(
                        path,
                        &key,
                        format!("a symmetric bound b means [-b, b] and must be > 0, got {v}"),
                    );
                }
                (-v, v)
            }
            BoundSpec::Pair([a, c]) => {
                let (a, c) = (finite(path, &key, *a)?, finite(path, &key, *c)?);
                if a >= c {
                    return err(path, &key, format!("[lo, hi] needs lo < hi, got [{a}, {c}]"));
                }
                (a, c)
            }
        };
        if let Some(i) = info.controls.iter().position(|c| c == k) {
            if lo > 0.0 || hi < 0.0 {
                return err(
                    path,
                    &key,
                    format!("the control set must contain 0 (the coasting control), got [{lo}, {hi}]"),
                );
            }
            ulo[i] = lo;
            uhi[i] = hi;
        } else if let Some(i) = state_names.iter().position(|c| c == k).filter(|&i| i >= 2) {
            xlo[i] = lo;
            xhi[i] = hi;
        } else {
            return err(
                path,
                &key,
                format!("unknown component; valid for {}: {}", info.name, valid.join(", ")),
            );
        }
    }
    for (i, c) in info.controls.iter().enumerate() {
        if ulo[i].is_nan() {
            return err(
                path,
                &format!("{at}.bounds.{c}"),
                "missing: every control needs a bound (the control set must be compact)",
            );
        }
    }
    // F(pi) needs h |pi| / J < 1 everywhere: demand it from the bounds (paper: square root in F)
    let ip = eoff; // pi is the first Euclidean component in both models
    let j = model.inertia();
    let pimax = xlo[ip].abs().max(xhi[ip].abs());
    if !pimax.is_finite() {
        return err(
            path,
            &format!("{at}.bounds.pi"),
            format!(
                "missing: F(pi) needs h*|pi|/J < 1, so pi needs a bound below J/h = {}",
                j / h
            ),
        );
    }
    if h * pimax / j >= 1.0 {
        return err(
            path,
            &format!("{at}.bounds.pi"),
            format!(
                "h*pi_max/J = {} must be < 1 (square root in F); lower the bound below {} or the step",
                h * pimax / j,
                j / h
            ),
        );
    }
    for (which, x) in [("initial", &x0), ("final", &xf)] {
        for k in eoff..nx {
            if !x[k].is_nan() && (x[k] < xlo[k] - 1e-12 || x[k] > xhi[k] + 1e-12) {
                return err(
                    path,
                    &format!("{at}.{which}.{}", state_names[k]),
                    format!("{} lies outside its bound [{}, {}]", x[k], xlo[k], xhi[k]),
                );
            }
            if which == "initial" && (h * x[ip] / j).abs() >= 1.0 {
                return err(path, &format!("{at}.initial.pi"), "h*|pi|/J must be < 1");
            }
        }
    }
    let r = match &p.cost.control {
        None => vec![1.0; model.nu()],
        Some(v) => {
            let key = format!("{at}.cost.control");
            let vals: Vec<f64> = match v {
                toml::Value::Float(f) => vec![*f; model.nu()],
                toml::Value::Integer(i) => vec![*i as f64; model.nu()],
                toml::Value::Array(a) => a
                    .iter()
                    .map(|e| e.as_float().or(e.as_integer().map(|i| i as f64)))
                    .collect::<Option<Vec<f64>>>()
                    .ok_or_else(|| InputError(format!("{}: `{key}`: must be numbers", path.display())))?,
                _ => return err(path, &key, "must be a number or a list of numbers"),
            };
            if vals.len() != model.nu() {
                return err(
                    path,
                    &key,
                    format!(
                        "needs {} weights ({}), got {}",
                        model.nu(),
                        info.controls.join(", "),
                        vals.len()
                    ),
                );
            }
            for w in &vals {
                if !w.is_finite() || *w <= 0.0 {
                    return err(path, &key, format!("weights must be finite and > 0, got {w}"));
                }
            }
            vals
        }
    };
    Ok(Plant {
        name: p.name.clone(),
        model,
        x0,
        xf,
        xlo,
        xhi,
        ulo,
        uhi,
        r,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    const OK: &str = r#"
name = "t"
[horizon]
step = 0.1
steps = 10
[[plant]]
name = "a"
model = "satellite"
initial = { angle_deg = 0.0, pi = 0.0 }
final = { angle_deg = 1.0, pi = 0.0 }
bounds = { tau = 0.05, pi = 0.1 }
"#;
    #[test]
    fn parses_minimal() {
        let e = parse(OK, Path::new("t.toml")).unwrap();
        assert_eq!(e.n, 10);
        assert_eq!(e.plants[0].uhi, vec![0.05]);
        assert!((e.plants[0].xf[1] - 1f64.to_radians().sin()).abs() < 1e-15);
    }
    #[test]
    fn rejects_h_pi_max_ge_one() {
        let t = OK.replace("pi = 0.1 }", "pi = 20.0 }");
        let e = parse(&t, Path::new("t.toml")).unwrap_err().0;
        assert!(e.contains("bounds.pi") && e.contains("must be < 1"), "{e}");
    }
    #[test]
    fn rejects_unknown_key_with_line() {
        let t = OK.replace("steps = 10", "steps = 10\nstepz = 3");
        let e = parse(&t, Path::new("t.toml")).unwrap_err().0;
        assert!(e.contains("stepz") && e.contains("line"), "{e}");
    }
}
