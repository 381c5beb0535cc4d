//! Plant models: the group part g_{t+1} = g_t F(x_t), the Euclidean part
//! x_{t+1} = f(g_t, x_t, u_t), written once, generic over dual numbers so that exact first
//! and second derivatives come from forward-mode automatic differentiation (`num-dual`).
//!
//! NLP coordinates of a plant's state: the group element as matrix entries, then the
//! Euclidean state.
//! - SO(2) (`satellite`): (c, s) = (R11, R21) of R = [[c, -s], [s, c]];
//! - SE(2) (`uw_vehicle`): (c, s, x1, x2), i.e. the rotation's first column and the position;
//! - SO(3) (`rigid_body`): the nine entries R11, R12, ..., R33 (row-major);
//! - trivial group (`linear`): none.
//!
//! Every model's dynamics are linear in the group coordinates of g_t (left multiplication by
//! F, and R v for the vehicle); the Hessian assembly relies on that (`Kind::Dynamics`).

pub mod cost;

use num_dual::DualNum;

/// Scalars the models are evaluated with: f64 and num-dual's dual numbers.
pub trait Scalar: DualNum<Primitive = f64> + Copy {}
impl<T: DualNum<Primitive = f64> + Copy> Scalar for T {}

/// The Lie group of a model's configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroupKind {
    /// No group part.
    Trivial,
    /// Planar rotations.
    So2,
    /// Planar rigid motions.
    Se2,
    /// Spatial rotations.
    So3,
}

impl GroupKind {
    /// Name as printed.
    pub fn name(&self) -> &'static str {
        match self {
            GroupKind::Trivial => "trivial",
            GroupKind::So2 => "SO(2)",
            GroupKind::Se2 => "SE(2)",
            GroupKind::So3 => "SO(3)",
        }
    }
}

/// Which model a plant uses, with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Model {
    /// Single-axis attitude on SO(2): state (c, s, pi), control tau; F(h pi / J).
    Satellite {
        /// Moment of inertia J (the paper's F uses J = 1).
        inertia: f64,
    },
    /// Planar underwater vehicle on SE(2) with Euclidean part (pi, v1, v2): control
    /// (tau, f1, f2), mass matrix m*I.
    UwVehicle {
        /// Mass m.
        mass: f64,
        /// Rotational inertia J in F(h pi / J).
        inertia: f64,
    },
    /// Rigid body on SO(3) by the Lie group variational integrator: h Pi^ = F J_d - J_d F^T
    /// (solved for F = exp(f^) by an inner chord-Newton iteration whose dual parts carry the
    /// implicit-function derivatives), R_{t+1} = R_t F_t, Pi_{t+1} = F_t^T Pi_t + h u_t.
    RigidBody {
        /// Inertia matrix J (symmetric positive definite), row-major.
        inertia: [f64; 9],
        /// Its inverse.
        inertia_inv: [f64; 9],
    },
    /// Linear plant x_{t+1} = A x_t + B u_t (trivial group).
    Linear {
        /// State size n.
        n: usize,
        /// Control size m.
        m: usize,
        /// A, n x n row-major.
        a: Vec<f64>,
        /// B, n x m row-major.
        b: Vec<f64>,
    },
}

/// Static description of a model kind, for `mux-ocp models`.
pub struct ModelDoc {
    /// Name used in scenarios.
    pub name: &'static str,
    /// Group.
    pub group: &'static str,
    /// Parameters.
    pub params: &'static str,
    /// Boundary-condition keys of the group part.
    pub group_keys: &'static str,
    /// Euclidean components.
    pub euclid: &'static str,
    /// Controls.
    pub controls: &'static str,
    /// CSV columns per plant.
    pub columns: &'static str,
}

/// The models.
pub const MODEL_DOCS: [ModelDoc; 4] = [
    ModelDoc {
        name: "satellite",
        group: "SO(2)",
        params: "inertia = J (default 1; F uses h*pi/J)",
        group_keys: "angle_deg | angle (rad)",
        euclid: "pi (angular momentum)",
        controls: "tau (torque)",
        columns: "R11,R12,R21,R22,pi,tau",
    },
    ModelDoc {
        name: "uw_vehicle",
        group: "SE(2)",
        params: "mass = m (default 1; mass matrix m*I), inertia = J (default 1)",
        group_keys: "angle_deg | angle, x1, x2 (position)",
        euclid: "pi, v1, v2 (angular momentum, body velocity)",
        controls: "tau, f1, f2 (torque, body force)",
        columns: "R11,R12,R21,R22,x1,x2,pi,v1,v2,tau,f1,f2",
    },
    ModelDoc {
        name: "rigid_body",
        group: "SO(3)",
        params: "inertia = [[Jxx,Jxy,Jxz],[..],[..]] or [Jx,Jy,Jz] (diagonal)",
        group_keys: "angle_deg | angle with axis = [x,y,z] (default [0,0,1]), or rotation_vector = [x,y,z] (rad)",
        euclid: "pi1, pi2, pi3 (body angular momentum)",
        controls: "u1, u2, u3 (body torque)",
        columns: "R11,R12,R13,R21,R22,R23,R31,R32,R33,pi1,pi2,pi3,u1,u2,u3",
    },
    ModelDoc {
        name: "linear",
        group: "trivial",
        params: "a = [[..],..] (n x n), b = [[..],..] (n x m)",
        group_keys: "(none)",
        euclid: "x1, ..., xn",
        controls: "u1, ..., um",
        columns: "x1,...,xn,u1,...,um",
    },
];

/// F entries (a, b) = (sqrt(1 - b^2), beta pi) and da/dpi, d2a/dpi2, with beta = h / J.
fn f_derivs(beta: f64, pi: f64) -> (f64, f64, f64, f64) {
    let b = beta * pi;
    let a = (1.0 - b * b).sqrt();
    (a, b, -b * beta / a, -beta * beta / (a * a * a))
}

/// (a, b) = (sqrt(1 - (h w)^2), h w): the entries of F(w).
#[inline]
fn f_entries<T: Scalar>(h: f64, w: T) -> (T, T) {
    let b = w * h;
    ((T::one() - b * b).sqrt(), b)
}

/// sin(sqrt s)/sqrt(s) and (1 - cos sqrt s)/s, smooth in s >= 0 (series near 0).
#[inline]
fn rodrigues_coeffs<T: Scalar>(s: T) -> (T, T) {
    if s.re() < 1e-2 {
        let s2 = s * s;
        let a = T::one() - s * (1.0 / 6.0) + s2 * (1.0 / 120.0) - s2 * s * (1.0 / 5040.0) + s2 * s2 * (1.0 / 362880.0);
        let b = T::from(0.5) - s * (1.0 / 24.0) + s2 * (1.0 / 720.0) - s2 * s * (1.0 / 40320.0)
            + s2 * s2 * (1.0 / 3628800.0);
        (a, b)
    } else {
        let th = s.sqrt();
        let hs = (th * 0.5).sin();
        (th.sin() / th, hs * hs * 2.0 / s)
    }
}

fn mat3_vec<T: Scalar>(m: &[f64; 9], v: &[T; 3]) -> [T; 3] {
    [
        v[0] * m[0] + v[1] * m[1] + v[2] * m[2],
        v[0] * m[3] + v[1] * m[4] + v[2] * m[5],
        v[0] * m[6] + v[1] * m[7] + v[2] * m[8],
    ]
}

fn cross<T: Scalar>(a: &[T; 3], b: &[T; 3]) -> [T; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// F = exp(f^) (Rodrigues), row-major.
fn exp_so3<T: Scalar>(f: &[T; 3]) -> [T; 9] {
    let s = f[0] * f[0] + f[1] * f[1] + f[2] * f[2];
    let (a, b) = rodrigues_coeffs(s);
    let k = [T::zero(), -f[2], f[1], f[2], T::zero(), -f[0], -f[1], f[0], T::zero()];
    let mut r = [T::zero(); 9];
    for i in 0..3 {
        for j in 0..3 {
            let mut kk = T::zero();
            for l in 0..3 {
                kk += k[3 * i + l] * k[3 * l + j];
            }
            r[3 * i + j] = k[3 * i + j] * a + kk * b + if i == j { T::one() } else { T::zero() };
        }
    }
    r
}

/// Solve the LGVI's h Pi = A(|f|^2) J f + B(|f|^2) f x J f for f by the chord iteration
/// f <- f - J^{-1} r(f) (the Jacobian of r is J + O(|f|)); dual parts converge with it.
pub fn lgvi_f<T: Scalar>(j: &[f64; 9], jinv: &[f64; 9], h: f64, pi: &[T; 3]) -> [T; 3] {
    let hp = [pi[0] * h, pi[1] * h, pi[2] * h];
    let mut f = mat3_vec(jinv, &hp);
    let scale = hp.iter().fold(0.0f64, |a, v| a.max(v.re().abs())) + 1e-300;
    // one chord sweep; returns the residual's largest value part
    let sweep = |f: &mut [T; 3]| -> f64 {
        let s = f[0] * f[0] + f[1] * f[1] + f[2] * f[2];
        let (a, b) = rodrigues_coeffs(s);
        let jf = mat3_vec(j, f);
        let c = cross(f, &jf);
        let r = [
            jf[0] * a + c[0] * b - hp[0],
            jf[1] * a + c[1] * b - hp[1],
            jf[2] * a + c[2] * b - hp[2],
        ];
        let d = mat3_vec(jinv, &r);
        for k in 0..3 {
            f[k] -= d[k];
        }
        r.iter().fold(0.0f64, |acc, v| acc.max(v.re().abs()))
    };
    for _ in 0..60 {
        // converged in value; two more sweeps let the derivative parts catch up
        if sweep(&mut f) <= 1e-17 * scale {
            sweep(&mut f);
            sweep(&mut f);
            break;
        }
    }
    f
}

/// log of a rotation (row-major entries), generic; series near the identity (no sqrt at 0).
fn log_so3<T: Scalar>(r: &[T; 9]) -> [T; 3] {
    let w = [(r[7] - r[5]) * 0.5, (r[2] - r[6]) * 0.5, (r[3] - r[1]) * 0.5];
    let s = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let c = (r[0] + r[4] + r[8] - 1.0) * 0.5;
    let k = if s.re() < 1e-6 && c.re() > 0.0 {
        // theta / sin theta with sin^2 theta = s: 1 + s/6 + 3 s^2/40
        T::one() + s * (1.0 / 6.0) + s * s * (3.0 / 40.0)
    } else {
        let sn = s.sqrt();
        sn.atan2(c) / sn
    };
    [w[0] * k, w[1] * k, w[2] * k]
}

impl Model {
    /// Name used in scenarios.
    pub fn name(&self) -> &'static str {
        match self {
            Model::Satellite { .. } => "satellite",
            Model::UwVehicle { .. } => "uw_vehicle",
            Model::RigidBody { .. } => "rigid_body",
            Model::Linear { .. } => "linear",
        }
    }
    /// The Lie group.
    pub fn group(&self) -> GroupKind {
        match self {
            Model::Satellite { .. } => GroupKind::So2,
            Model::UwVehicle { .. } => GroupKind::Se2,
            Model::RigidBody { .. } => GroupKind::So3,
            Model::Linear { .. } => GroupKind::Trivial,
        }
    }
    /// Number of NLP group coordinates (= index of the first Euclidean component).
    pub fn euclid_offset(&self) -> usize {
        match self.group() {
            GroupKind::Trivial => 0,
            GroupKind::So2 => 2,
            GroupKind::Se2 => 4,
            GroupKind::So3 => 9,
        }
    }
    /// Dimension of the Lie group.
    pub fn group_dim(&self) -> usize {
        match self.group() {
            GroupKind::Trivial => 0,
            GroupKind::So2 => 1,
            GroupKind::Se2 | GroupKind::So3 => 3,
        }
    }
    /// Number of Euclidean components.
    pub fn ne(&self) -> usize {
        match self {
            Model::Satellite { .. } => 1,
            Model::UwVehicle { .. } | Model::RigidBody { .. } => 3,
            Model::Linear { n, .. } => *n,
        }
    }
    /// Number of NLP state coordinates.
    pub fn nx(&self) -> usize {
        self.euclid_offset() + self.ne()
    }
    /// Number of controls.
    pub fn nu(&self) -> usize {
        match self {
            Model::Satellite { .. } => 1,
            Model::UwVehicle { .. } | Model::RigidBody { .. } => 3,
            Model::Linear { m, .. } => *m,
        }
    }
    /// Names of the Euclidean components (scenario keys and CSV columns).
    pub fn euclid_names(&self) -> Vec<String> {
        match self {
            Model::Satellite { .. } => vec!["pi".into()],
            Model::UwVehicle { .. } => vec!["pi".into(), "v1".into(), "v2".into()],
            Model::RigidBody { .. } => vec!["pi1".into(), "pi2".into(), "pi3".into()],
            Model::Linear { n, .. } => (1..=*n).map(|k| format!("x{k}")).collect(),
        }
    }
    /// Names of the controls.
    pub fn control_names(&self) -> Vec<String> {
        match self {
            Model::Satellite { .. } => vec!["tau".into()],
            Model::UwVehicle { .. } => vec!["tau".into(), "f1".into(), "f2".into()],
            Model::RigidBody { .. } => vec!["u1".into(), "u2".into(), "u3".into()],
            Model::Linear { m, .. } => (1..=*m).map(|k| format!("u{k}")).collect(),
        }
    }
    /// Names of the NLP group coordinates.
    pub fn group_coord_names(&self) -> Vec<String> {
        match self.group() {
            GroupKind::Trivial => vec![],
            GroupKind::So2 => vec!["c".into(), "s".into()],
            GroupKind::Se2 => vec!["c".into(), "s".into(), "x1".into(), "x2".into()],
            GroupKind::So3 => (1..=3).flat_map(|i| (1..=3).map(move |j| format!("R{i}{j}"))).collect(),
        }
    }
    /// Names of all NLP state coordinates.
    pub fn state_names(&self) -> Vec<String> {
        let mut v = self.group_coord_names();
        v.extend(self.euclid_names());
        v
    }
    /// CSV column names of the group part.
    pub fn group_csv_names(&self) -> Vec<String> {
        match self.group() {
            GroupKind::Trivial => vec![],
            GroupKind::So2 => ["R11", "R12", "R21", "R22"].map(String::from).to_vec(),
            GroupKind::Se2 => ["R11", "R12", "R21", "R22", "x1", "x2"].map(String::from).to_vec(),
            GroupKind::So3 => self.group_coord_names(),
        }
    }
    /// CSV values of the group part from NLP coordinates.
    pub fn group_to_csv(&self, x: &[f64]) -> Vec<f64> {
        match self.group() {
            GroupKind::Trivial => vec![],
            GroupKind::So2 => vec![x[0], -x[1], x[1], x[0]],
            GroupKind::Se2 => vec![x[0], -x[1], x[1], x[0], x[2], x[3]],
            GroupKind::So3 => x[..9].to_vec(),
        }
    }
    /// NLP group coordinates from CSV values, and the membership error of the matrix
    /// (max entry of |R^T R - I|, and for SO(2)/SE(2) of the structure R12 = -R21, R22 = R11).
    pub fn group_from_csv(&self, v: &[f64]) -> (Vec<f64>, f64) {
        match self.group() {
            GroupKind::Trivial => (vec![], 0.0),
            GroupKind::So2 | GroupKind::Se2 => {
                let (r11, r12, r21, r22) = (v[0], v[1], v[2], v[3]);
                let e = [
                    r11 * r11 + r21 * r21 - 1.0,
                    r12 * r12 + r22 * r22 - 1.0,
                    r11 * r12 + r21 * r22,
                    r12 + r21,
                    r22 - r11,
                ];
                let d = e.iter().fold(0.0f64, |a, b| a.max(b.abs()));
                let mut x = vec![r11, r21];
                x.extend_from_slice(&v[4..]);
                (x, d)
            }
            GroupKind::So3 => (v[..9].to_vec(), self.group_drift(v)),
        }
    }
    /// Membership drift of NLP group coordinates: max entry of |R^T R - I| (and |det R - 1|).
    pub fn group_drift(&self, x: &[f64]) -> f64 {
        match self.group() {
            GroupKind::Trivial => 0.0,
            GroupKind::So2 | GroupKind::Se2 => (x[0] * x[0] + x[1] * x[1] - 1.0).abs(),
            GroupKind::So3 => {
                let r = nalgebra::Matrix3::from_row_slice(&x[..9]);
                let e = r.transpose() * r - nalgebra::Matrix3::identity();
                e.amax().max((r.determinant() - 1.0).abs())
            }
        }
    }
    /// Local state coordinates that enter the dynamics linearly (no Hessian needed).
    pub fn linear_state(&self, k: usize) -> bool {
        match self {
            Model::UwVehicle { .. } => k == 2 || k == 3,
            Model::Linear { .. } => true,
            _ => false,
        }
    }
    /// Whether the dynamics are affine in the control (true for every model here).
    pub fn control_affine(&self) -> bool {
        true
    }
    /// Whether the control enters as B u with B constant (no product of u with the state):
    /// true for every model here (pi + h tau, F^T v + h f / m, F^T Pi + h u, A x + B u).
    pub fn constant_input_matrix(&self) -> bool {
        true
    }

    /// One step of the dynamics: `out` = next NLP state from state `x` and control `u`.
    pub fn step<T: Scalar>(&self, h: f64, x: &[T], u: &[T], out: &mut [T]) {
        match self {
            Model::Satellite { inertia } => {
                let (c, s, pi) = (x[0], x[1], x[2]);
                let (a, b) = f_entries(h, pi / *inertia);
                // R_{t+1} = R_t F(pi): first column of [[c,-s],[s,c]] [[a,-b],[b,a]]
                out[0] = c * a - s * b;
                out[1] = s * a + c * b;
                out[2] = pi + u[0] * h;
            }
            Model::UwVehicle { mass, inertia } => {
                let (c, s, p1, p2, pi, v1, v2) = (x[0], x[1], x[2], x[3], x[4], x[5], x[6]);
                let (a, b) = f_entries(h, pi / *inertia);
                out[0] = c * a - s * b;
                out[1] = s * a + c * b;
                // x_{t+1} = x_t + h R_t v_t
                out[2] = p1 + (c * v1 - s * v2) * h;
                out[3] = p2 + (s * v1 + c * v2) * h;
                out[4] = pi + u[0] * h;
                // m v_{t+1} = F^T m v_t + h f
                out[5] = a * v1 + b * v2 + u[1] * (h / mass);
                out[6] = -b * v1 + a * v2 + u[2] * (h / mass);
            }
            Model::RigidBody { inertia, inertia_inv } => {
                let pi = [x[9], x[10], x[11]];
                let f = lgvi_f(inertia, inertia_inv, h, &pi);
                let fm = exp_so3(&f);
                for i in 0..3 {
                    for j in 0..3 {
                        let mut v = T::zero();
                        for l in 0..3 {
                            v += x[3 * i + l] * fm[3 * l + j];
                        }
                        out[3 * i + j] = v;
                    }
                }
                // Pi_{t+1} = F^T Pi_t + h u
                for i in 0..3 {
                    let mut v = u[i] * h;
                    for l in 0..3 {
                        v += fm[3 * l + i] * pi[l];
                    }
                    out[9 + i] = v;
                }
            }
            Model::Linear { n, m, a, b } => {
                for i in 0..*n {
                    let mut v = T::zero();
                    for j in 0..*n {
                        v += x[j] * a[i * n + j];
                    }
                    for j in 0..*m {
                        v += u[j] * b[i * m + j];
                    }
                    out[i] = v;
                }
            }
        }
    }

    /// Hand-written state Jacobian of [`Model::step`]: `jac[r * nx + k]` = d f_r / d x_k
    /// (row-major, nx x nx), for the models whose step is a short closed form (satellite,
    /// underwater vehicle). The control enters through a constant input matrix, so these are
    /// all the derivatives of f that change with the point. Returns false for the other models
    /// (their derivatives come from dual numbers). Checked against the dual-number derivatives.
    pub fn state_jacobian(&self, h: f64, x: &[f64], jac: &mut [f64]) -> bool {
        let Some((beta, ip)) = self.closed_form(h) else {
            return false;
        };
        let (nx, c, s, pi) = (self.nx(), x[0], x[1], x[ip]);
        jac[..nx * nx].iter_mut().for_each(|v| *v = 0.0);
        let (a, b, a1, _) = f_derivs(beta, pi);
        let mut set = |r: usize, k: usize, v: f64| jac[r * nx + k] = v;
        set(0, 0, a);
        set(0, 1, -b);
        set(0, ip, c * a1 - s * beta);
        set(1, 0, b);
        set(1, 1, a);
        set(1, ip, s * a1 + c * beta);
        set(ip, ip, 1.0);
        if let Model::UwVehicle { .. } = self {
            let (v1, v2) = (x[5], x[6]);
            set(2, 0, h * v1);
            set(2, 1, -h * v2);
            set(2, 2, 1.0);
            set(2, 5, h * c);
            set(2, 6, -h * s);
            set(3, 0, h * v2);
            set(3, 1, h * v1);
            set(3, 3, 1.0);
            set(3, 5, h * s);
            set(3, 6, h * c);
            set(5, 4, a1 * v1 + beta * v2);
            set(5, 5, a);
            set(5, 6, b);
            set(6, 4, -beta * v1 + a1 * v2);
            set(6, 5, -b);
            set(6, 6, a);
        }
        true
    }

    /// Hand-written weighted state Hessian of [`Model::step`]: `hess[a * nx + b]` =
    /// sum_r w_r d2 f_r / dx_a dx_b (symmetric, nx x nx), for the same models as
    /// [`Model::state_jacobian`]; false for the others.
    pub fn state_hessian(&self, h: f64, x: &[f64], w: &[f64], hess: &mut [f64]) -> bool {
        let Some((beta, ip)) = self.closed_form(h) else {
            return false;
        };
        let (nx, c, s, pi) = (self.nx(), x[0], x[1], x[ip]);
        hess[..nx * nx].iter_mut().for_each(|v| *v = 0.0);
        let (_, _, a1, a2) = f_derivs(beta, pi);
        let mut set = |i: usize, j: usize, v: f64| {
            hess[i * nx + j] = v;
            hess[j * nx + i] = v;
        };
        set(0, ip, w[0] * a1 + w[1] * beta);
        set(1, ip, -w[0] * beta + w[1] * a1);
        let mut pp = w[0] * c + w[1] * s;
        if let Model::UwVehicle { .. } = self {
            let (v1, v2) = (x[5], x[6]);
            pp += w[5] * v1 + w[6] * v2;
            set(0, 5, w[2] * h);
            set(0, 6, w[3] * h);
            set(1, 5, w[3] * h);
            set(1, 6, -w[2] * h);
            set(4, 5, w[5] * a1 - w[6] * beta);
            set(4, 6, w[5] * beta + w[6] * a1);
        }
        set(ip, ip, a2 * pp);
        true
    }

    /// Which entries of [`Model::state_jacobian`] and of [`Model::state_hessian`] (row-major,
    /// nx x nx each) can be nonzero: the union of their nonzeros at two generic points (and
    /// weights), which for these closed forms is exactly the set of entries they write. None
    /// for the models without closed forms.
    pub fn state_patterns(&self, h: f64) -> Option<(Vec<bool>, Vec<bool>)> {
        // the closed forms are those of planar rotations: (c, s) come first
        self.closed_form(h)?;
        let nx = self.nx();
        let (mut jp, mut hp) = (vec![false; nx * nx], vec![false; nx * nx]);
        let (mut jac, mut hess) = (vec![0.0; nx * nx], vec![0.0; nx * nx]);
        for (angle, size) in [(0.7f64, 1e-3), (1.9, 2e-3)] {
            // (c, s) of the rotation, then small values that keep h pi / J far below 1
            let mut x: Vec<f64> = (0..nx).map(|k| size * (1.0 + 0.37 * k as f64)).collect();
            (x[0], x[1]) = (angle.cos(), angle.sin());
            let w: Vec<f64> = (0..nx).map(|r| 0.5 + 300.0 * size * r as f64).collect();
            if !self.state_jacobian(h, &x, &mut jac) || !self.state_hessian(h, &x, &w, &mut hess) {
                return None;
            }
            if !jac.iter().chain(&hess).all(|v| v.is_finite()) {
                return None;
            }
            for (p, v) in jp.iter_mut().zip(&jac).chain(hp.iter_mut().zip(&hess)) {
                *p |= *v != 0.0;
            }
        }
        Some((jp, hp))
    }

    /// (h / J, index of pi) for the models with closed-form derivatives.
    fn closed_form(&self, h: f64) -> Option<(f64, usize)> {
        match self {
            Model::Satellite { inertia } => Some((h / inertia, 2)),
            Model::UwVehicle { inertia, .. } => Some((h / inertia, 4)),
            _ => None,
        }
    }

    /// log(g_f^{-1} g) in tangent coordinates, where g is the group part of `x` and g_f of
    /// `target` (NLP group coordinates).
    pub fn group_error<T: Scalar>(&self, x: &[T], target: &[f64], out: &mut [T]) {
        match self.group() {
            GroupKind::Trivial => {}
            GroupKind::So2 | GroupKind::Se2 => {
                let (c, s) = (x[0], x[1]);
                let (cf, sf) = (target[0], target[1]);
                // rotation part R_f^T R
                let cr = c * cf + s * sf;
                let sr = s * cf - c * sf;
                let w = sr.atan2(cr);
                out[0] = w;
                if self.group() == GroupKind::Se2 {
                    // translation part R_f^T (p - p_f), then V(w)^{-1}
                    let d1 = x[2] - target[2];
                    let d2 = x[3] - target[3];
                    let q1 = d1 * cf + d2 * sf;
                    let q2 = -d1 * sf + d2 * cf;
                    let (a, b) = v_entries(w);
                    let det = a * a + b * b;
                    out[1] = (a * q1 + b * q2) / det;
                    out[2] = (-b * q1 + a * q2) / det;
                }
            }
            GroupKind::So3 => {
                // R_f^T R
                let mut rel = [T::zero(); 9];
                for i in 0..3 {
                    for j in 0..3 {
                        let mut v = T::zero();
                        for l in 0..3 {
                            v += x[3 * l + j] * target[3 * l + i];
                        }
                        rel[3 * i + j] = v;
                    }
                }
                let w = log_so3(&rel);
                out[..3].copy_from_slice(&w);
            }
        }
    }

    /// Group coordinates of the element exp(w) composed with a position (SE(2)).
    pub fn group_coords_from_vector(&self, w: &[f64], pos: [f64; 2]) -> Vec<f64> {
        match self.group() {
            GroupKind::Trivial => vec![],
            GroupKind::So2 => vec![w[0].cos(), w[0].sin()],
            GroupKind::Se2 => vec![w[0].cos(), w[0].sin(), pos[0], pos[1]],
            GroupKind::So3 => {
                let r = crate::lie::so3::exp3(&nalgebra::Vector3::new(w[0], w[1], w[2]));
                (0..3).flat_map(|i| (0..3).map(move |j| r[(i, j)])).collect()
            }
        }
    }
}

/// Entries (a, b) of V(w) = [[a, -b], [b, a]] (SE(2) exp: p = V v), with series near 0.
fn v_entries<T: Scalar>(w: T) -> (T, T) {
    if w.re().abs() < 1e-2 {
        let w2 = w * w;
        let a = T::one() - w2 * (1.0 / 6.0) + w2 * w2 * (1.0 / 120.0);
        let b = w * 0.5 - w * w2 * (1.0 / 24.0) + w * w2 * w2 * (1.0 / 720.0);
        (a, b)
    } else {
        (w.sin() / w, (T::one() - w.cos()) / w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lie::{LieGroup, Se2, So2};
    use nalgebra::{DVector, Matrix3, Vector3};

    #[test]
    fn satellite_step_matches_hand_computation() {
        let m = Model::Satellite { inertia: 1.0 };
        let h = 0.1;
        let th: f64 = 0.3;
        let x = [th.cos(), th.sin(), 0.05];
        let mut out = [0.0; 3];
        m.step(h, &x, &[0.02], &mut out);
        // R F(pi) is the rotation by th + asin(h pi)
        let th1 = th + (h * 0.05f64).asin();
        assert!((out[0] - th1.cos()).abs() < 1e-15 && (out[1] - th1.sin()).abs() < 1e-15);
        assert!((out[2] - (0.05 + h * 0.02)).abs() < 1e-15);
    }

    #[test]
    fn uw_step_is_se2_product() {
        let m = Model::UwVehicle {
            mass: 2.0,
            inertia: 1.0,
        };
        let h = 0.05;
        let th: f64 = -0.7;
        let x = [th.cos(), th.sin(), 0.3, -0.2, 0.08, 0.01, -0.03];
        let u = [0.01, 0.02, -0.04];
        let mut out = [0.0; 7];
        m.step(h, &x, &u, &mut out);
        // (R, p)(F, h v) as 3x3 matrices
        let mut g = Se2::exp(&DVector::from_vec(vec![th, 0.0, 0.0]));
        g[(0, 2)] = 0.3;
        g[(1, 2)] = -0.2;
        let phi = (h * 0.08f64).asin();
        let mut jump = So2::exp(&DVector::from_element(1, phi)).resize(3, 3, 0.0);
        jump[(2, 2)] = 1.0;
        jump[(0, 2)] = h * 0.01;
        jump[(1, 2)] = h * -0.03;
        let next = &g * &jump;
        assert!((out[0] - next[(0, 0)]).abs() < 1e-15);
        assert!((out[1] - next[(1, 0)]).abs() < 1e-15);
        assert!((out[2] - next[(0, 2)]).abs() < 1e-15);
        assert!((out[3] - next[(1, 2)]).abs() < 1e-15);
        let (a, b) = ((1.0 - (h * 0.08f64).powi(2)).sqrt(), h * 0.08);
        assert!((out[5] - (a * 0.01 + b * -0.03 + h * 0.02 / 2.0)).abs() < 1e-15);
        assert!((out[6] - (-b * 0.01 + a * -0.03 + h * -0.04 / 2.0)).abs() < 1e-15);
    }

    #[test]
    fn group_error_is_log_of_relative_element() {
        let m = Model::UwVehicle {
            mass: 1.0,
            inertia: 1.0,
        };
        for (th, thf) in [(0.4, 0.1), (0.1, 0.1 + 1e-3), (2.0, -2.0)] {
            let x = [f64::cos(th), f64::sin(th), 0.3, 0.5, 0.0, 0.0, 0.0];
            let tgt = [f64::cos(thf), f64::sin(thf), -0.1, 0.2];
            let mut out = [0.0; 3];
            m.group_error(&x, &tgt, &mut out);
            let mk = |t: f64, p1: f64, p2: f64| {
                let mut g = Se2::exp(&DVector::from_vec(vec![t, 0.0, 0.0]));
                g[(0, 2)] = p1;
                g[(1, 2)] = p2;
                g
            };
            let rel = Se2::inverse(&mk(thf, -0.1, 0.2)) * mk(th, 0.3, 0.5);
            let l = Se2::log(&rel);
            for k in 0..3 {
                assert!((out[k] - l[k]).abs() < 1e-12, "{th} {thf} {k}: {} vs {}", out[k], l[k]);
            }
        }
        // SO(3): against the matrix log, near 0 and far from it
        let rb = rigid(&[1.0, 2.0, 3.0]);
        for w in [[1e-5, -2e-5, 3e-6], [0.3, -0.5, 0.2], [1.5, 1.0, -1.2]] {
            let rf = crate::lie::so3::exp3(&Vector3::new(0.2, 0.1, -0.3));
            let r = rf * crate::lie::so3::exp3(&Vector3::new(w[0], w[1], w[2]));
            let x: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| r[(i, j)])).collect();
            let t: Vec<f64> = (0..3).flat_map(|i| (0..3).map(move |j| rf[(i, j)])).collect();
            let mut out = [0.0; 3];
            rb.group_error(&x, &t, &mut out);
            for k in 0..3 {
                assert!((out[k] - w[k]).abs() < 1e-12, "{w:?}: {out:?}");
            }
        }
    }

    pub(crate) fn rigid(d: &[f64; 3]) -> Model {
        let j = Matrix3::from_diagonal(&Vector3::new(d[0], d[1], d[2]));
        let ji = j.try_inverse().unwrap();
        Model::RigidBody {
            inertia: row_major(&j),
            inertia_inv: row_major(&ji),
        }
    }

    fn row_major(m: &Matrix3<f64>) -> [f64; 9] {
        let mut a = [0.0; 9];
        for i in 0..3 {
            for j in 0..3 {
                a[3 * i + j] = m[(i, j)];
            }
        }
        a
    }

    #[test]
    fn lgvi_satisfies_its_implicit_equation_and_conserves_torque_free() {
        // full inertia (not diagonal)
        let jm = Matrix3::new(2.0, 0.1, -0.2, 0.1, 3.0, 0.3, -0.2, 0.3, 4.0);
        let md = Model::RigidBody {
            inertia: row_major(&jm),
            inertia_inv: row_major(&jm.try_inverse().unwrap()),
        };
        let h = 0.1;
        let mut x = vec![0.0; 12];
        x[0] = 1.0;
        x[4] = 1.0;
        x[8] = 1.0;
        x[9] = 0.5;
        x[10] = -1.2;
        x[11] = 0.8;
        let pi0 = Vector3::new(x[9], x[10], x[11]);
        let e0 = 0.5 * pi0.dot(&(jm.try_inverse().unwrap() * pi0));
        let mut out = vec![0.0; 12];
        let jd = Matrix3::identity() * (0.5 * jm.trace()) - jm;
        let mut max_e: f64 = 0.0;
        for _ in 0..2000 {
            // the implicit equation h Pi^ = F J_d - J_d F^T
            let f = lgvi_f(
                &row_major(&jm),
                &row_major(&jm.try_inverse().unwrap()),
                h,
                &[x[9], x[10], x[11]],
            );
            let fm = crate::lie::so3::exp3(&Vector3::new(f[0], f[1], f[2]));
            let lhs = fm * jd - jd * fm.transpose();
            let p = Vector3::new(x[9], x[10], x[11]) * h;
            let rhs = Matrix3::new(0.0, -p[2], p[1], p[2], 0.0, -p[0], -p[1], p[0], 0.0);
            assert!((lhs - rhs).amax() < 1e-13, "implicit equation");
            md.step(h, &x, &[0.0, 0.0, 0.0], &mut out);
            x.copy_from_slice(&out);
            let r = Matrix3::from_row_slice(&x[..9]);
            assert!(
                (r.transpose() * r - Matrix3::identity()).amax() < 1e-12,
                "R leaves SO(3)"
            );
            let pi = Vector3::new(x[9], x[10], x[11]);
            // spatial angular momentum R Pi is conserved exactly, |Pi| too
            assert!(
                ((r * pi) - pi0).norm() < 1e-11,
                "spatial momentum drift {}",
                ((r * pi) - pi0).norm()
            );
            let e = 0.5 * pi.dot(&(jm.try_inverse().unwrap() * pi));
            max_e = max_e.max((e - e0).abs() / e0);
        }
        // energy is not conserved exactly by a variational integrator, but stays bounded
        assert!(max_e < 1e-2, "energy error {max_e}");
    }
}
