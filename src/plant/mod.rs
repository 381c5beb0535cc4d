//! Plant models: the group part g_{t+1} = g_t F(g_t, x_t), the Euclidean part
//! x_{t+1} = f(g_t, x_t, u_t), written once, generic over dual numbers so that exact first
//! and second derivatives come from forward-mode automatic differentiation (`num-dual`).
//!
//! NLP coordinates of a plant's state: the group element's first column(s) as matrix entries
//! (SO(2): (c, s) = (R11, R21); SE(2): (c, s, x1, x2)), then the Euclidean state. The full
//! rotation matrix R = [[c, -s], [s, c]] is what the CSV carries.

use num_dual::DualNum;

/// Scalars the models are evaluated with: f64 and num-dual's dual numbers.
pub trait Scalar: DualNum<Primitive = f64> + Copy {}
impl<T: DualNum<Primitive = f64> + Copy> Scalar for T {}

/// Which model a plant uses, with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub enum Model {
    /// Single-axis attitude on SO(2): state (c, s, pi), control tau. `inertia` J enters F(h pi / J).
    Satellite {
        /// Moment of inertia J (the paper's F uses J = 1).
        inertia: f64,
    },
    /// Planar underwater vehicle on SE(2) with Euclidean part (pi, v1, v2): state
    /// (c, s, x1, x2, pi, v1, v2), control (tau, f1, f2), mass matrix m*I.
    UwVehicle {
        /// Mass m (mass matrix m*I).
        mass: f64,
        /// Rotational inertia J in F(h pi / J).
        inertia: f64,
    },
}

/// Static description of a model, for `models`, the CSV and validation.
pub struct ModelInfo {
    /// Name used in scenarios.
    pub name: &'static str,
    /// Group name.
    pub group: &'static str,
    /// Euclidean state components (names as used in scenario keys and CSV columns).
    pub euclid: &'static [&'static str],
    /// Control components.
    pub controls: &'static [&'static str],
    /// Group components of the NLP state besides (c, s) (SE(2): x1, x2).
    pub group_extra: &'static [&'static str],
}

const SAT: ModelInfo = ModelInfo {
    name: "satellite",
    group: "SO(2)",
    euclid: &["pi"],
    controls: &["tau"],
    group_extra: &[],
};
const UW: ModelInfo = ModelInfo {
    name: "uw_vehicle",
    group: "SE(2)",
    euclid: &["pi", "v1", "v2"],
    controls: &["tau", "f1", "f2"],
    group_extra: &["x1", "x2"],
};

/// All models, for `mux-ocp models`.
pub fn all_models() -> [&'static ModelInfo; 2] {
    [&SAT, &UW]
}

/// (a, b) = (sqrt(1 - (h w)^2), h w): the entries of F(w).
#[inline]
fn f_entries<T: Scalar>(h: f64, w: T) -> (T, T) {
    let b = w * h;
    ((T::one() - b * b).sqrt(), b)
}

impl Model {
    /// Static information.
    pub fn info(&self) -> &'static ModelInfo {
        match self {
            Model::Satellite { .. } => &SAT,
            Model::UwVehicle { .. } => &UW,
        }
    }
    /// Number of NLP state coordinates.
    pub fn nx(&self) -> usize {
        2 + self.info().group_extra.len() + self.info().euclid.len()
    }
    /// Number of controls.
    pub fn nu(&self) -> usize {
        self.info().controls.len()
    }
    /// Dimension of the Lie group.
    pub fn group_dim(&self) -> usize {
        1 + self.info().group_extra.len()
    }
    /// Index of the first Euclidean component in the NLP state.
    pub fn euclid_offset(&self) -> usize {
        2 + self.info().group_extra.len()
    }
    /// Names of the NLP state coordinates.
    pub fn state_names(&self) -> Vec<&'static str> {
        let mut v = vec!["c", "s"];
        v.extend_from_slice(self.info().group_extra);
        v.extend_from_slice(self.info().euclid);
        v
    }
    /// Inertia J that divides pi inside F.
    pub fn inertia(&self) -> f64 {
        match self {
            Model::Satellite { inertia } | Model::UwVehicle { inertia, .. } => *inertia,
        }
    }
    /// Local state coordinates that enter the dynamics linearly (no Hessian needed).
    pub fn linear_state(&self, k: usize) -> bool {
        match self {
            Model::Satellite { .. } => false,
            Model::UwVehicle { .. } => k == 2 || k == 3,
        }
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
        }
    }

    /// log(g_f^{-1} g) in tangent coordinates, where g is the group part of `x` and g_f of `target`.
    pub fn group_error<T: Scalar>(&self, x: &[T], target: &[f64], out: &mut [T]) {
        let (c, s) = (x[0], x[1]);
        let (cf, sf) = (target[0], target[1]);
        // g_f^{-1} g rotation part: R_f^T R
        let cr = c * cf + s * sf;
        let sr = s * cf - c * sf;
        let w = sr.atan2(cr);
        out[0] = w;
        if let Model::UwVehicle { .. } = self {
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

    /// Group state coordinates from an angle (radians) and, for SE(2), a position.
    pub fn group_coords(&self, angle: f64, pos: [f64; 2]) -> Vec<f64> {
        match self {
            Model::Satellite { .. } => vec![angle.cos(), angle.sin()],
            Model::UwVehicle { .. } => vec![angle.cos(), angle.sin(), pos[0], pos[1]],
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
    use nalgebra::DVector;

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
        let g = Se2::exp(&DVector::from_vec(vec![th, 0.0, 0.0]));
        let mut g = g;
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
        // v' = F^T v + h f / m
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
    }
}
