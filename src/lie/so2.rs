//! SO(2): planar rotations. Tangent dimension 1, matrices 2x2, tangent coordinate = angle rate.
//! Abelian: Ad, Ad*, dexp and dexp^{-1} are identities.

use super::LieGroup;
use nalgebra::{DMatrix, DVector};

/// The group SO(2).
pub struct So2;

/// Rotation matrix from cos and sin.
pub fn rot(c: f64, s: f64) -> DMatrix<f64> {
    DMatrix::from_row_slice(2, 2, &[c, -s, s, c])
}

impl LieGroup for So2 {
    const DIM: usize = 1;
    const MAT: usize = 2;
    fn exp(xi: &DVector<f64>) -> DMatrix<f64> {
        rot(xi[0].cos(), xi[0].sin())
    }
    fn log(g: &DMatrix<f64>) -> DVector<f64> {
        DVector::from_element(1, g[(1, 0)].atan2(g[(0, 0)]))
    }
    fn hat(xi: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::from_row_slice(2, 2, &[0.0, -xi[0], xi[0], 0.0])
    }
    fn vee(a: &DMatrix<f64>) -> DVector<f64> {
        DVector::from_element(1, 0.5 * (a[(1, 0)] - a[(0, 1)]))
    }
    fn ad(_xi: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::zeros(1, 1)
    }
    fn inverse(g: &DMatrix<f64>) -> DMatrix<f64> {
        g.transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn so2_property_suite() {
        super::super::tests::suite::<So2>(&[vec![0.0], vec![1e-9], vec![0.3], vec![-2.0], vec![3.1]]);
    }
    #[test]
    fn so2_log_of_quarter_turn() {
        let g = rot(0.0, 1.0);
        assert!((So2::log(&g)[0] - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    }
}
