//! SE(2): planar rigid motions g = (R, p), matrices 3x3 [[R, p], [0, 1]].
//! Tangent dimension 3, ORDER [omega; v1; v2] (rotation first, as in sophus-rs).

use super::{EPS, LieGroup};
use nalgebra::{DMatrix, DVector, Matrix2, Vector2};

/// The group SE(2).
pub struct Se2;

/// V(omega) with p = V v in exp; V = [[sin w, -(1 - cos w)], [1 - cos w, sin w]] / w.
fn v_mat(w: f64) -> Matrix2<f64> {
    // (1 - cos w) / w = 2 sin^2(w/2) / w has no cancellation; sin(w)/w needs a series at 0
    let (a, b) = if w.abs() < EPS {
        (1.0 - w * w / 6.0, w / 2.0)
    } else {
        let hs = (0.5 * w).sin();
        (w.sin() / w, 2.0 * hs * hs / w)
    };
    Matrix2::new(a, -b, b, a)
}

impl LieGroup for Se2 {
    const DIM: usize = 3;
    const MAT: usize = 3;
    fn exp(xi: &DVector<f64>) -> DMatrix<f64> {
        let w = xi[0];
        let p = v_mat(w) * Vector2::new(xi[1], xi[2]);
        let (c, s) = (w.cos(), w.sin());
        DMatrix::from_row_slice(3, 3, &[c, -s, p[0], s, c, p[1], 0.0, 0.0, 1.0])
    }
    fn log(g: &DMatrix<f64>) -> DVector<f64> {
        let w = g[(1, 0)].atan2(g[(0, 0)]);
        let v = v_mat(w).try_inverse().unwrap_or(Matrix2::identity()) * Vector2::new(g[(0, 2)], g[(1, 2)]);
        DVector::from_vec(vec![w, v[0], v[1]])
    }
    fn hat(xi: &DVector<f64>) -> DMatrix<f64> {
        DMatrix::from_row_slice(3, 3, &[0.0, -xi[0], xi[1], xi[0], 0.0, xi[2], 0.0, 0.0, 0.0])
    }
    fn vee(a: &DMatrix<f64>) -> DVector<f64> {
        DVector::from_vec(vec![0.5 * (a[(1, 0)] - a[(0, 1)]), a[(0, 2)], a[(1, 2)]])
    }
    fn ad(xi: &DVector<f64>) -> DMatrix<f64> {
        // [xi, eta] for xi = (w, v): (0, w J v_eta - w_eta J v) with J = [[0,-1],[1,0]]
        let (w, v1, v2) = (xi[0], xi[1], xi[2]);
        DMatrix::from_row_slice(3, 3, &[0.0, 0.0, 0.0, v2, 0.0, -w, -v1, w, 0.0])
    }
    fn inverse(g: &DMatrix<f64>) -> DMatrix<f64> {
        let r = g.view((0, 0), (2, 2)).transpose();
        let p = -&r * g.view((0, 2), (2, 1));
        let mut out = DMatrix::identity(3, 3);
        out.view_mut((0, 0), (2, 2)).copy_from(&r);
        out.view_mut((0, 2), (2, 1)).copy_from(&p);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn se2_property_suite() {
        super::super::tests::suite::<Se2>(&[
            vec![0.0, 0.0, 0.0],
            vec![1e-9, 0.2, -0.1],
            vec![0.4, 1.0, 2.0],
            vec![-2.5, -0.3, 0.7],
        ]);
    }
    #[test]
    fn se2_adjoint_closed_form() {
        // Ad_(R,p) (w, v) = (w, R v + w (p2, -p1))
        let g = Se2::exp(&DVector::from_vec(vec![0.7, 0.3, -1.1]));
        let a = Se2::adjoint(&g);
        let (c, s, p1, p2) = (g[(0, 0)], g[(1, 0)], g[(0, 2)], g[(1, 2)]);
        let expect = DMatrix::from_row_slice(3, 3, &[1.0, 0.0, 0.0, p2, c, -s, -p1, s, c]);
        assert!((a - expect).amax() < 1e-12);
    }
}
