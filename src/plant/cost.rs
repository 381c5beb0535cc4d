//! Costs of one plant, generic over dual numbers so the objective elements and the verifier's
//! recomputation share one definition.
//! Running cost (t = 0..N-1): sum_k r_k u_k^2 / 2 + sum_k q_k x_k^2 / 2 (Euclidean x).
//! Terminal cost (Theorem 1 form): sum_k qf_k (x_N,k - target_k)^2 / 2
//! + qg |log(g_f^{-1} g_N)|^2 / 2.

use super::{Model, Scalar};

/// Running control cost sum r u^2 / 2.
pub fn control_cost<T: Scalar>(r: &[f64], u: &[T]) -> T {
    let mut l = T::zero();
    for k in 0..r.len() {
        l += u[k] * u[k] * (0.5 * r[k]);
    }
    l
}

/// Running state cost sum q x^2 / 2 over the Euclidean components.
pub fn state_cost<T: Scalar>(q: &[f64], xe: &[T]) -> T {
    let mut l = T::zero();
    for k in 0..q.len() {
        if q[k] != 0.0 {
            l += xe[k] * xe[k] * (0.5 * q[k]);
        }
    }
    l
}

/// A terminal cost of one plant.
#[derive(Debug, Clone, PartialEq)]
pub struct Terminal {
    /// Weights on the Euclidean components (0: none).
    pub weights: Vec<f64>,
    /// Targets of the Euclidean components.
    pub target: Vec<f64>,
    /// Weight of the group distance |log(g_f^{-1} g)|^2 / 2 (0: none).
    pub group_weight: f64,
    /// Group target (NLP coordinates), when group_weight > 0.
    pub group_target: Vec<f64>,
}

impl Terminal {
    /// Value at the final NLP state x.
    pub fn eval<T: Scalar>(&self, md: &Model, x: &[T]) -> T {
        let eo = md.euclid_offset();
        let mut l = T::zero();
        for k in 0..self.weights.len() {
            if self.weights[k] != 0.0 {
                let d = x[eo + k] - self.target[k];
                l += d * d * (0.5 * self.weights[k]);
            }
        }
        if self.group_weight != 0.0 {
            let mut e = [T::zero(); 3];
            md.group_error(x, &self.group_target, &mut e);
            for v in e.iter().take(md.group_dim()) {
                l += *v * *v * (0.5 * self.group_weight);
            }
        }
        l
    }
    /// Whether any weight is nonzero.
    pub fn is_active(&self) -> bool {
        self.group_weight != 0.0 || self.weights.iter().any(|w| *w != 0.0)
    }
}
