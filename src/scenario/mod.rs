//! Scenario files: the TOML schema (unknown keys are errors) and its validation into an
//! [`Ensemble`]: plants with models, bounds, boundary conditions and costs, ready for the NLP.

pub mod template;

use crate::plant::Model;
use crate::plant::cost::Terminal;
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
    /// Running state weights q per Euclidean component: cost sum q x^2 / 2.
    #[serde(default)]
    pub state: BTreeMap<String, f64>,
}

/// `[plant.terminal]`: a terminal cost (Theorem 1 form) on free final components.
#[derive(Debug, Clone, Deserialize, Serialize, Default)]
#[serde(deny_unknown_fields)]
pub struct TerminalSpec {
    /// Targets: Euclidean components, and the group keys (e.g. angle_deg) for the group target.
    #[serde(default)]
    pub target: BTreeMap<String, toml::Value>,
    /// Weights: Euclidean components, and `group` for |log(g_f^{-1} g_N)|^2 / 2.
    #[serde(default)]
    pub weight: BTreeMap<String, f64>,
}

/// `[[plant.norm_bound]]`: |x_S|_2 <= max for t = 1..N-1 (the paper's c(g, x) <= 0 with
/// c = (|x_S|^2 - max^2) / 2).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct NormBoundSpec {
    /// Euclidean components in the norm.
    pub components: Vec<String>,
    /// Largest norm.
    pub max: f64,
}

/// One `[[plant]]` table.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PlantSpec {
    /// Unique name (letters, digits, `_`, `-`), used in CSV columns.
    pub name: String,
    /// Model name: `satellite`, `uw_vehicle`, `rigid_body` or `linear`.
    pub model: String,
    /// Inertia: J in F(h pi / J) for satellite and uw_vehicle (default 1, as printed in the
    /// paper); for rigid_body a 3x3 matrix or the 3 diagonal entries.
    pub inertia: Option<toml::Value>,
    /// Mass m (uw_vehicle, default 1).
    pub mass: Option<f64>,
    /// A matrix (linear), rows.
    pub a: Option<Vec<Vec<f64>>>,
    /// B matrix (linear), rows.
    pub b: Option<Vec<Vec<f64>>>,
    /// Initial state: group keys (`angle_deg`, ...) and Euclidean components.
    pub initial: BTreeMap<String, toml::Value>,
    /// Final state: the same keys; components left out are free.
    #[serde(default)]
    pub r#final: BTreeMap<String, toml::Value>,
    /// Bounds on controls (required) and states (optional), by component name.
    #[serde(default)]
    pub bounds: BTreeMap<String, BoundSpec>,
    /// Norm bounds on groups of Euclidean components.
    #[serde(default)]
    pub norm_bound: Vec<NormBoundSpec>,
    /// Euclidean ball for the control: |u|_2 <= r (with or instead of box bounds).
    pub control_ball: Option<f64>,
    /// Cost weights.
    #[serde(default)]
    pub cost: CostSpec,
    /// Terminal cost.
    pub terminal: Option<TerminalSpec>,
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
    /// Hessian of the relaxation: `auto` (default) or `exact`.
    pub relax_hessian: Option<RelaxHessian>,
    /// Linear solver for Ipopt's KKT systems: `auto` (default), `ldl` or `mumps`.
    pub linear_solver: Option<LinearSolver>,
    /// Pipeline: run the switching-improvement phase after the fixed-schedule solve (default
    /// true); false gives the paper's relax -> round -> schedule.
    pub improve: Option<bool>,
    /// Raw Ipopt options (string, integer or float values).
    #[serde(default)]
    pub ipopt: BTreeMap<String, toml::Value>,
}

/// `[solver] linear_solver`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum LinearSolver {
    /// `ldl` up to [`LinearSolver::LDL_MAX_PLANTS`] plants, `mumps` beyond.
    #[default]
    Auto,
    /// Our sparse LDL^T with pivots fixed in advance (`crate::ldl`), through Ipopt's MA27 hook.
    Ldl,
    /// Debian's MUMPS, Ipopt's built-in solver.
    Mumps,
}

impl LinearSolver {
    /// `auto` picks `ldl` up to this many plants. Measured (pipeline runs, docs/speed.md, "The
    /// KKT solver" and "Round 9"): every shipped scenario and fleets of 2, 4 and 8 satellites
    /// make the same Ipopt iterations with `ldl`, 1.3-6x faster (degenerate templates can part
    /// ways with either solver: the 4-rigid-body one 126 with `ldl`, 89 with MUMPS); the fleet
    /// of 16 satellites makes 174 relaxation iterations with it against 17 with MUMPS (both
    /// agree to iteration 16, then the two factorizations see the inertia of a nearly singular
    /// matrix differently; MUMPS with `mumps_pivtol` 1e-2 takes 93).
    pub const LDL_MAX_PLANTS: usize = 8;

    /// The solver actually used for an ensemble of `plants` plants.
    pub fn resolve(self, plants: usize) -> LinearSolver {
        match self {
            LinearSolver::Auto if plants <= Self::LDL_MAX_PLANTS => LinearSolver::Ldl,
            LinearSolver::Auto => LinearSolver::Mumps,
            other => other,
        }
    }

    /// snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            LinearSolver::Auto => "auto",
            LinearSolver::Ldl => "ldl",
            LinearSolver::Mumps => "mumps",
        }
    }
}

impl SolverSpec {
    /// Whether Ipopt's KKT systems go to `ldl` for an ensemble of `plants` plants: `[solver]
    /// linear_solver` resolved, unless `[solver.ipopt] linear_solver` names Ipopt's own choice,
    /// which then wins.
    pub fn uses_ldl(&self, plants: usize) -> bool {
        !self.ipopt.contains_key("linear_solver")
            && self.linear_solver.unwrap_or_default().resolve(plants) == LinearSolver::Ldl
    }

    /// The name of the linear solver used: `ldl`, `mumps`, or what `[solver.ipopt]
    /// linear_solver` says.
    pub fn linear_solver_name(&self, plants: usize) -> String {
        match self.ipopt.get("linear_solver") {
            Some(toml::Value::String(v)) => v.clone(),
            _ => self
                .linear_solver
                .unwrap_or_default()
                .resolve(plants)
                .name()
                .to_string(),
        }
    }
}

/// `[solver] relax_hessian`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum RelaxHessian {
    /// Exact until Ipopt's first inertia correction, then without the w v curvature.
    #[default]
    Auto,
    /// Exact throughout.
    Exact,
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
    /// Running state weights q (Euclidean components).
    pub q: Vec<f64>,
    /// Terminal cost, if any.
    pub terminal: Option<Terminal>,
    /// Norm bounds: (Euclidean component indices, max).
    pub norm_bounds: Vec<(Vec<usize>, f64)>,
    /// Control ball radius (|u|_2 <= r), if any.
    pub control_ball: Option<f64>,
}

impl Plant {
    /// Whether the final group element is fixed.
    pub fn final_group_fixed(&self) -> bool {
        self.model.euclid_offset() > 0 && !self.xf[0].is_nan()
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
    /// The scenario text as read (copied into the run's JSON).
    pub text: String,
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
    let mut e = validate(spec, path)?;
    e.text = text.to_string();
    Ok(e)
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
        let model = model_of(path, &at, p)?;
        plants.push(plant(path, &at, p, model, h)?);
    }
    // Ipopt counts nonzeros in 32-bit integers: the relaxation's dynamics Jacobian alone has
    // nx (2 nx + nu + 1) entries per plant and step
    let per_step: usize = plants
        .iter()
        .map(|p| p.model.nx() * (2 * p.model.nx() + p.model.nu() + 1))
        .sum();
    if (per_step as u128) * (n as u128) > i32::MAX as u128 {
        return err(
            path,
            "horizon.steps",
            format!(
                "{n} steps of these {} plants make about {} Jacobian nonzeros, more than Ipopt's \
                 32-bit indices allow ({}): fewer steps or plants",
                plants.len(),
                per_step as u128 * n as u128,
                i32::MAX
            ),
        );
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
        text: String::new(),
    })
}

fn num(path: &Path, key: &str, v: &toml::Value) -> Result<f64, InputError> {
    let x = match v {
        toml::Value::Float(f) => *f,
        toml::Value::Integer(i) => *i as f64,
        _ => return err(path, key, format!("must be a number, got {v}")),
    };
    finite(path, key, x)
}

fn vec3(path: &Path, key: &str, v: &toml::Value) -> Result<[f64; 3], InputError> {
    match v {
        toml::Value::Array(a) if a.len() == 3 => {
            Ok([num(path, key, &a[0])?, num(path, key, &a[1])?, num(path, key, &a[2])?])
        }
        _ => err(path, key, format!("must be a list of 3 numbers, got {v}")),
    }
}

fn model_of(path: &Path, at: &str, p: &PlantSpec) -> Result<Model, InputError> {
    let scalar_inertia = |p: &PlantSpec| -> Result<f64, InputError> {
        let j = match &p.inertia {
            None => 1.0,
            Some(v) => num(path, &format!("{at}.inertia"), v)?,
        };
        if j <= 0.0 {
            return err(path, &format!("{at}.inertia"), format!("must be > 0, got {j}"));
        }
        Ok(j)
    };
    let forbid = |what: &str, present: bool| -> Result<(), InputError> {
        if present {
            err(
                path,
                &format!("{at}.{what}"),
                format!("the {} model has no parameter `{what}`", p.model),
            )
        } else {
            Ok(())
        }
    };
    match p.model.as_str() {
        "satellite" => {
            forbid("mass", p.mass.is_some())?;
            forbid("a", p.a.is_some())?;
            forbid("b", p.b.is_some())?;
            Ok(Model::Satellite {
                inertia: scalar_inertia(p)?,
            })
        }
        "uw_vehicle" => {
            forbid("a", p.a.is_some())?;
            forbid("b", p.b.is_some())?;
            let mass = finite(path, &format!("{at}.mass"), p.mass.unwrap_or(1.0))?;
            if mass <= 0.0 {
                return err(path, &format!("{at}.mass"), format!("must be > 0, got {mass}"));
            }
            Ok(Model::UwVehicle {
                mass,
                inertia: scalar_inertia(p)?,
            })
        }
        "rigid_body" => {
            forbid("mass", p.mass.is_some())?;
            forbid("a", p.a.is_some())?;
            forbid("b", p.b.is_some())?;
            let key = format!("{at}.inertia");
            let j = match &p.inertia {
                None => {
                    return err(
                        path,
                        &key,
                        "missing: a rigid body needs its inertia matrix ([[..],[..],[..]] or [Jx, Jy, Jz])",
                    );
                }
                Some(toml::Value::Array(rows)) if rows.len() == 3 && rows.iter().all(|r| r.is_array()) => {
                    let mut m = nalgebra::Matrix3::zeros();
                    for (i, r) in rows.iter().enumerate() {
                        let v = vec3(path, &format!("{key}[{i}]"), r)?;
                        for k in 0..3 {
                            m[(i, k)] = v[k];
                        }
                    }
                    m
                }
                Some(v) => {
                    let d = vec3(path, &key, v)?;
                    nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(d[0], d[1], d[2]))
                }
            };
            if (j - j.transpose()).amax() > 1e-12 * j.amax() {
                return err(path, &key, "must be symmetric");
            }
            let ev = j.symmetric_eigenvalues();
            if ev.min() <= 0.0 {
                return err(
                    path,
                    &key,
                    format!("must be positive definite (eigenvalues {:?})", ev.as_slice()),
                );
            }
            let ji = j
                .try_inverse()
                .ok_or_else(|| InputError(format!("{}: `{key}`: singular", path.display())))?;
            let rm = |m: &nalgebra::Matrix3<f64>| {
                let mut a = [0.0; 9];
                for i in 0..3 {
                    for k in 0..3 {
                        a[3 * i + k] = m[(i, k)];
                    }
                }
                a
            };
            Ok(Model::RigidBody {
                inertia: rm(&j),
                inertia_inv: rm(&ji),
            })
        }
        "linear" => {
            forbid("mass", p.mass.is_some())?;
            forbid("inertia", p.inertia.is_some())?;
            let a = p.a.as_ref().ok_or_else(|| {
                InputError(format!(
                    "{}: `{at}.a`: missing: the linear model needs A (n x n rows)",
                    path.display()
                ))
            })?;
            let b = p.b.as_ref().ok_or_else(|| {
                InputError(format!(
                    "{}: `{at}.b`: missing: the linear model needs B (n x m rows)",
                    path.display()
                ))
            })?;
            let n = a.len();
            if n == 0 || a.iter().any(|r| r.len() != n) {
                return err(
                    path,
                    &format!("{at}.a"),
                    format!(
                        "must be square (n x n) with n >= 1; got {} rows of lengths {:?}",
                        n,
                        a.iter().map(|r| r.len()).collect::<Vec<_>>()
                    ),
                );
            }
            if b.len() != n {
                return err(
                    path,
                    &format!("{at}.b"),
                    format!("must have n = {n} rows (as A), got {}", b.len()),
                );
            }
            let m = b.first().map(|r| r.len()).unwrap_or(0);
            if m == 0 || b.iter().any(|r| r.len() != m) {
                return err(path, &format!("{at}.b"), "rows must all have the same length m >= 1");
            }
            if n > 12 || m > 12 {
                return err(
                    path,
                    &format!("{at}.a"),
                    "at most 12 states and 12 controls per linear plant",
                );
            }
            for (k, v) in a.iter().flatten().chain(b.iter().flatten()).enumerate() {
                if !v.is_finite() {
                    return err(
                        path,
                        &format!("{at}.{}", if k < n * n { "a" } else { "b" }),
                        format!("entries must be finite, got {v}"),
                    );
                }
            }
            Ok(Model::Linear {
                n,
                m,
                a: a.iter().flatten().copied().collect(),
                b: b.iter().flatten().copied().collect(),
            })
        }
        other => err(
            path,
            &format!("{at}.model"),
            format!("unknown model {other:?}; valid: satellite, uw_vehicle, rigid_body, linear"),
        ),
    }
}

/// Group keys a model accepts in initial/final/target tables.
fn group_keys(model: &Model) -> Vec<&'static str> {
    use crate::plant::GroupKind::*;
    match model.group() {
        Trivial => vec![],
        So2 => vec!["angle_deg", "angle"],
        Se2 => vec!["angle_deg", "angle", "x1", "x2"],
        So3 => vec!["angle_deg", "angle", "axis", "rotation_vector"],
    }
}

/// Parse the group part of a boundary-condition table: None when no group key is given.
fn group_of(
    path: &Path,
    key: &str,
    model: &Model,
    tbl: &BTreeMap<String, toml::Value>,
) -> Result<Option<Vec<f64>>, InputError> {
    use crate::plant::GroupKind::*;
    let has = |k: &str| tbl.contains_key(k);
    let gk = group_keys(model);
    if !gk.iter().any(|k| has(k)) {
        return Ok(None);
    }
    if has("angle") && has("angle_deg") {
        return err(path, key, "give `angle` (rad) or `angle_deg`, not both");
    }
    let angle = match (tbl.get("angle"), tbl.get("angle_deg")) {
        (Some(v), _) => Some(num(path, &format!("{key}.angle"), v)?),
        (_, Some(v)) => Some(num(path, &format!("{key}.angle_deg"), v)?.to_radians()),
        _ => None,
    };
    match model.group() {
        Trivial => Ok(None),
        So2 => Ok(Some(
            model.group_coords_from_vector(&[angle.unwrap_or(0.0)], [0.0, 0.0]),
        )),
        Se2 => {
            let (Some(a), Some(x1), Some(x2)) = (angle, tbl.get("x1"), tbl.get("x2")) else {
                return err(
                    path,
                    key,
                    "the group state (R, x) in SE(2) is fixed as a whole: give angle_deg (or angle), x1 and x2, or none of them",
                );
            };
            let pos = [
                num(path, &format!("{key}.x1"), x1)?,
                num(path, &format!("{key}.x2"), x2)?,
            ];
            Ok(Some(model.group_coords_from_vector(&[a], pos)))
        }
        So3 => {
            let w = if let Some(rv) = tbl.get("rotation_vector") {
                if angle.is_some() || has("axis") {
                    return err(path, key, "give `rotation_vector` or `angle_deg` with `axis`, not both");
                }
                vec3(path, &format!("{key}.rotation_vector"), rv)?
            } else {
                let Some(a) = angle else {
                    return err(path, key, "`axis` needs `angle_deg` (or `angle`)");
                };
                let ax = match tbl.get("axis") {
                    Some(v) => vec3(path, &format!("{key}.axis"), v)?,
                    None => [0.0, 0.0, 1.0],
                };
                let n = (ax[0] * ax[0] + ax[1] * ax[1] + ax[2] * ax[2]).sqrt();
                if n == 0.0 {
                    return err(path, &format!("{key}.axis"), "must be a nonzero vector");
                }
                [ax[0] / n * a, ax[1] / n * a, ax[2] / n * a]
            };
            Ok(Some(model.group_coords_from_vector(&w, [0.0, 0.0])))
        }
    }
}

fn plant(path: &Path, at: &str, p: &PlantSpec, model: Model, h: f64) -> Result<Plant, InputError> {
    let nx = model.nx();
    let eoff = model.euclid_offset();
    let euclid = model.euclid_names();
    let controls = model.control_names();
    let gk = group_keys(&model);
    let mut allowed_state: Vec<String> = gk.iter().map(|s| s.to_string()).collect();
    allowed_state.extend(euclid.iter().cloned());
    let read_bc = |tbl: &BTreeMap<String, toml::Value>, which: &str| -> Result<Vec<f64>, InputError> {
        for k in tbl.keys() {
            if !allowed_state.contains(k) {
                return err(
                    path,
                    &format!("{at}.{which}.{k}"),
                    format!(
                        "unknown state component; valid for {}: {}",
                        model.name(),
                        allowed_state.join(", ")
                    ),
                );
            }
        }
        let mut x = vec![f64::NAN; nx];
        if let Some(g) = group_of(path, &format!("{at}.{which}"), &model, tbl)? {
            x[..eoff].copy_from_slice(&g);
        }
        for (k, name) in euclid.iter().enumerate() {
            if let Some(v) = tbl.get(name) {
                x[eoff + k] = num(path, &format!("{at}.{which}.{name}"), v)?;
            }
        }
        Ok(x)
    };
    let x0 = read_bc(&p.initial, "initial")?;
    let missing: Vec<String> = model
        .state_names()
        .iter()
        .zip(&x0)
        .filter(|(_, v)| v.is_nan())
        .map(|(n, _)| n.clone())
        .collect();
    if !missing.is_empty() {
        let mut miss: Vec<String> = vec![];
        if eoff > 0 && x0[0].is_nan() {
            miss.push(gk[0].into());
            if model.group() == crate::plant::GroupKind::Se2 {
                miss.extend(["x1".to_string(), "x2".into()]);
            }
        }
        miss.extend(missing.into_iter().filter(|n| euclid.contains(n)));
        return err(
            path,
            &format!("{at}.initial"),
            format!("the initial state must be complete; missing: {}", miss.join(", ")),
        );
    }
    let xf = read_bc(&p.r#final, "final")?;
    // bounds
    let mut ulo = vec![f64::NAN; model.nu()];
    let mut uhi = vec![f64::NAN; model.nu()];
    let mut xlo = vec![f64::NEG_INFINITY; nx];
    let mut xhi = vec![f64::INFINITY; nx];
    let mut valid: Vec<String> = controls.clone();
    valid.extend(euclid.iter().cloned());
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
        if let Some(i) = controls.iter().position(|c| c == k) {
            if lo > 0.0 || hi < 0.0 {
                return err(
                    path,
                    &key,
                    format!("the control set must contain 0 (the coasting control), got [{lo}, {hi}]"),
                );
            }
            ulo[i] = lo;
            uhi[i] = hi;
        } else if let Some(i) = euclid.iter().position(|c| c == k) {
            xlo[eoff + i] = lo;
            xhi[eoff + i] = hi;
        } else {
            return err(
                path,
                &key,
                format!("unknown component; valid for {}: {}", model.name(), valid.join(", ")),
            );
        }
    }
    let control_ball = match p.control_ball {
        None => None,
        Some(r) => {
            let r = finite(path, &format!("{at}.control_ball"), r)?;
            if r <= 0.0 {
                return err(
                    path,
                    &format!("{at}.control_ball"),
                    format!("the radius must be > 0, got {r}"),
                );
            }
            Some(r)
        }
    };
    for (i, c) in controls.iter().enumerate() {
        if ulo[i].is_nan() {
            match control_ball {
                Some(r) => {
                    ulo[i] = -r;
                    uhi[i] = r;
                }
                None => {
                    return err(
                        path,
                        &format!("{at}.bounds.{c}"),
                        "missing: every control needs a bound or a control_ball (the control set must be compact)",
                    );
                }
            }
        }
    }
    // norm bounds
    let mut norm_bounds = vec![];
    for (j, nb) in p.norm_bound.iter().enumerate() {
        let key = format!("{at}.norm_bound[{j}]");
        let mx = finite(path, &format!("{key}.max"), nb.max)?;
        if mx <= 0.0 {
            return err(path, &format!("{key}.max"), format!("must be > 0, got {mx}"));
        }
        let mut idx = vec![];
        for c in &nb.components {
            match euclid.iter().position(|e| e == c) {
                Some(i) if !idx.contains(&i) => idx.push(i),
                Some(_) => return err(path, &format!("{key}.components"), format!("{c:?} appears twice")),
                None => {
                    return err(
                        path,
                        &format!("{key}.components"),
                        format!("unknown component {c:?}; valid: {}", euclid.join(", ")),
                    );
                }
            }
        }
        if idx.is_empty() {
            return err(path, &format!("{key}.components"), "needs at least one component");
        }
        norm_bounds.push((idx, mx));
    }
    // F needs h |pi| / J < 1 (satellite, vehicle: square root in F); the LGVI's implicit
    // equation needs h |Pi| small against the inertia (rigid body)
    match &model {
        Model::Satellite { inertia } | Model::UwVehicle { inertia, .. } => {
            let ip = eoff;
            let pimax = xlo[ip].abs().max(xhi[ip].abs());
            if !pimax.is_finite() {
                return err(
                    path,
                    &format!("{at}.bounds.pi"),
                    format!(
                        "missing: F(pi) needs h*|pi|/J < 1, so pi needs a bound below J/h = {}",
                        inertia / h
                    ),
                );
            }
            if h * pimax / inertia >= 1.0 {
                return err(
                    path,
                    &format!("{at}.bounds.pi"),
                    format!(
                        "h*pi_max/J = {} must be < 1 (square root in F); lower the bound below {} or the step",
                        h * pimax / inertia,
                        inertia / h
                    ),
                );
            }
            if (h * x0[ip] / inertia).abs() >= 1.0 {
                return err(path, &format!("{at}.initial.pi"), "h*|pi|/J must be < 1");
            }
        }
        Model::RigidBody { inertia, .. } => {
            let box_norm: f64 = (0..3)
                .map(|k| xlo[eoff + k].abs().max(xhi[eoff + k].abs()).powi(2))
                .sum::<f64>()
                .sqrt();
            let nb = norm_bounds
                .iter()
                .filter(|(i, _)| i.len() == 3)
                .map(|(_, m)| *m)
                .fold(f64::INFINITY, f64::min);
            let pmax = box_norm.min(nb);
            let jm = nalgebra::Matrix3::from_row_slice(inertia);
            let lmin = jm.symmetric_eigenvalues().min();
            if !pmax.is_finite() {
                return err(
                    path,
                    &format!("{at}.bounds"),
                    "the rigid body needs bounds on pi1, pi2, pi3 (or a norm_bound on all three): the LGVI step needs h*|Pi| small against the inertia",
                );
            }
            if h * pmax / lmin >= 0.5 {
                return err(
                    path,
                    &format!("{at}.bounds"),
                    format!(
                        "h*|Pi|_max/lambda_min(J) = {} must be < 0.5 for the LGVI step to be well defined; lower the momentum bounds or the step",
                        h * pmax / lmin
                    ),
                );
            }
        }
        Model::Linear { .. } => {}
    }
    let state_names = model.state_names();
    for (which, x) in [("initial", &x0), ("final", &xf)] {
        for k in eoff..nx {
            if !x[k].is_nan() && (x[k] < xlo[k] - 1e-12 || x[k] > xhi[k] + 1e-12) {
                return err(
                    path,
                    &format!("{at}.{which}.{}", state_names[k]),
                    format!("{} lies outside its bound [{}, {}]", x[k], xlo[k], xhi[k]),
                );
            }
        }
        if which == "final" || x.iter().all(|v| !v.is_nan()) {
            for (idx, mx) in &norm_bounds {
                if idx.iter().all(|i| !x[eoff + i].is_nan()) {
                    let n: f64 = idx.iter().map(|i| x[eoff + i].powi(2)).sum::<f64>().sqrt();
                    if n > mx + 1e-12 {
                        return err(
                            path,
                            &format!("{at}.{which}"),
                            format!(
                                "norm {n} of {:?} exceeds its norm_bound {mx}",
                                idx.iter().map(|i| euclid[*i].as_str()).collect::<Vec<_>>()
                            ),
                        );
                    }
                }
            }
        }
    }
    let key = format!("{at}.cost.control");
    let r = match &p.cost.control {
        None => vec![1.0; model.nu()],
        Some(v) => {
            let vals: Vec<f64> = match v {
                toml::Value::Float(_) | toml::Value::Integer(_) => vec![num(path, &key, v)?; model.nu()],
                toml::Value::Array(a) => a.iter().map(|e| num(path, &key, e)).collect::<Result<Vec<f64>, _>>()?,
                _ => return err(path, &key, "must be a number or a list of numbers"),
            };
            if vals.len() != model.nu() {
                return err(
                    path,
                    &key,
                    format!(
                        "needs {} weights ({}), got {}",
                        model.nu(),
                        controls.join(", "),
                        vals.len()
                    ),
                );
            }
            for w in &vals {
                if *w <= 0.0 {
                    return err(path, &key, format!("weights must be > 0, got {w}"));
                }
            }
            vals
        }
    };
    let mut q = vec![0.0; model.ne()];
    for (k, w) in &p.cost.state {
        let key = format!("{at}.cost.state.{k}");
        let Some(i) = euclid.iter().position(|e| e == k) else {
            return err(
                path,
                &key,
                format!("unknown Euclidean component; valid: {}", euclid.join(", ")),
            );
        };
        let w = finite(path, &key, *w)?;
        if w < 0.0 {
            return err(path, &key, format!("weights must be >= 0, got {w}"));
        }
        q[i] = w;
    }
    let terminal = match &p.terminal {
        None => None,
        Some(ts) => {
            let tk = format!("{at}.terminal");
            let mut weights = vec![0.0; model.ne()];
            let mut target = vec![0.0; model.ne()];
            let mut group_weight = 0.0;
            for (k, w) in &ts.weight {
                let w = finite(path, &format!("{tk}.weight.{k}"), *w)?;
                if w < 0.0 {
                    return err(
                        path,
                        &format!("{tk}.weight.{k}"),
                        format!("weights must be >= 0, got {w}"),
                    );
                }
                if k == "group" && eoff > 0 {
                    group_weight = w;
                } else if let Some(i) = euclid.iter().position(|e| e == k) {
                    if !xf[eoff + i].is_nan() {
                        return err(
                            path,
                            &format!("{tk}.weight.{k}"),
                            "this component is fixed in [plant.final]; a terminal cost applies to free components only",
                        );
                    }
                    weights[i] = w;
                } else {
                    return err(
                        path,
                        &format!("{tk}.weight.{k}"),
                        format!(
                            "unknown; valid: {}{}",
                            euclid.join(", "),
                            if eoff > 0 { ", group" } else { "" }
                        ),
                    );
                }
            }
            for k in ts.target.keys() {
                if !allowed_state.contains(k) {
                    return err(
                        path,
                        &format!("{tk}.target.{k}"),
                        format!("unknown state component; valid: {}", allowed_state.join(", ")),
                    );
                }
            }
            for (i, e) in euclid.iter().enumerate() {
                if let Some(v) = ts.target.get(e) {
                    target[i] = num(path, &format!("{tk}.target.{e}"), v)?;
                }
            }
            let group_target = match group_of(path, &format!("{tk}.target"), &model, &ts.target)? {
                Some(g) => g,
                None if group_weight > 0.0 => {
                    return err(
                        path,
                        &format!("{tk}.target"),
                        format!("a group weight needs a group target ({})", gk.join(", ")),
                    );
                }
                None => vec![],
            };
            if group_weight > 0.0 && !xf[0].is_nan() {
                return err(
                    path,
                    &format!("{tk}.weight.group"),
                    "the final group state is fixed in [plant.final]; drop one of them",
                );
            }
            let t = Terminal {
                weights,
                target,
                group_weight,
                group_target,
            };
            t.is_active().then_some(t)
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
        q,
        terminal,
        norm_bounds,
        control_ball,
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

#[cfg(test)]
mod linear_solver_tests {
    use super::LinearSolver;

    #[test]
    fn auto_is_ldl_for_small_fleets_and_mumps_beyond() {
        let m = LinearSolver::LDL_MAX_PLANTS;
        assert_eq!(LinearSolver::Auto.resolve(1), LinearSolver::Ldl);
        assert_eq!(LinearSolver::Auto.resolve(m), LinearSolver::Ldl);
        assert_eq!(LinearSolver::Auto.resolve(m + 1), LinearSolver::Mumps);
        assert_eq!(LinearSolver::Ldl.resolve(16), LinearSolver::Ldl);
        assert_eq!(LinearSolver::Mumps.resolve(1), LinearSolver::Mumps);
    }
}
