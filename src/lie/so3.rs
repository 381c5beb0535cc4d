//! SO(3): rotations of space. Tangent dimension 3, matrices 3x3, tangent ORDER = rotation
//! vector (x, y, z) in body coordinates (hat(w) v = w x v). Not abelian: Ad_R = R,
//! ad_w = hat(w); dexp and its inverse come from the shared series in `super`.

use super::LieGroup;
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// The group SO(3).
pub struct So3;

fn hat3(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0)
}

/// exp of a rotation vector (Rodrigues, with series near 0).
pub fn exp3(w: &Vector3<f64>) -> Matrix3<f64> {
    let s = w.norm_squared();
    let (a, b) = if s < 1e-8 {
        (1.0 - s / 6.0 + s * s / 120.0, 0.5 - s / 24.0 + s * s / 720.0)
    } else {
        let th = s.sqrt();
        let hs = (0.5 * th).sin();
        (th.sin() / th, 2.0 * hs * hs / s)
    };
    let k = hat3(w);
    Matrix3::identity() + k * a + k * k * b
}

/// log of a rotation matrix (principal branch, angle in [0, pi]), accurate near 0 and near pi.
pub fn log3(r: &Matrix3<f64>) -> Vector3<f64> {
    let w = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]) * 0.5;
    let c = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let sn = w.norm();
    let th = sn.atan2(c);
    if th < 1e-4 {
        // theta / sin(theta) = 1 + theta^2/6 + 7 theta^4/360
        let t2 = sn * sn;
        return w * (1.0 + t2 / 6.0 + 7.0 * t2 * t2 / 360.0);
    }
    if th < std::f64::consts::PI - 1e-3 {
        return w * (th / sn);
    }
    // near pi: R = I + sin th K + (1 - cos th) K^2, so K^2 = (R + R^T)/2 - I over (1 - cos th);
    // the axis comes from the largest diagonal of (R + I)/2 = cos th I + (1 - cos th) n n^T ...
    let b = (r + r.transpose()) * 0.5 - Matrix3::identity() * c;
    let d = 1.0 - c;
    let mut k = 0;
    for j in 1..3 {
        if b[(j, j)] > b[(k, k)] {
            k = j;
        }
    }
    let mut n = Vector3::new(b[(0, k)], b[(1, k)], b[(2, k)]) / (b[(k, k)] * d).max(1e-300).sqrt() / d.sqrt();
    n /= n.norm();
    // sign from the skew part (sin th n = w)
    if n.dot(&w) < 0.0 {
        n = -n;
    }
    n * th
}

impl LieGroup for So3 {
    const DIM: usize = 3;
    const MAT: usize = 3;
    fn exp(xi: &DVector<f64>) -> DMatrix<f64> {
        let r = exp3(&Vector3::new(xi[0], xi[1], xi[2]));
        DMatrix::from_iterator(3, 3, r.iter().copied())
    }
    fn log(g: &DMatrix<f64>) -> DVector<f64> {
        let r = Matrix3::from_iterator(g.iter().copied());
        let w = log3(&r);
        DVector::from_vec(vec![w[0], w[1], w[2]])
    }
    fn hat(xi: &DVector<f64>) -> DMatrix<f64> {
        let k = hat3(&Vector3::new(xi[0], xi[1], xi[2]));
        DMatrix::from_iterator(3, 3, k.iter().copied())
    }
    fn vee(a: &DMatrix<f64>) -> DVector<f64> {
        DVector::from_vec(vec![
            0.5 * (a[(2, 1)] - a[(1, 2)]),
            0.5 * (a[(0, 2)] - a[(2, 0)]),
            0.5 * (a[(1, 0)] - a[(0, 1)]),
        ])
    }
    fn ad(xi: &DVector<f64>) -> DMatrix<f64> {
        Self::hat(xi)
    }
    fn inverse(g: &DMatrix<f64>) -> DMatrix<f64> {
        g.transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn so3_property_suite() {
        super::super::tests::suite::<So3>(&[
            vec![0.0, 0.0, 0.0],
            vec![1e-9, -2e-9, 5e-10],
            vec![0.3, -0.2, 0.1],
            vec![1.0, 2.0, -0.5],
            vec![0.0, 0.0, 3.0],
        ]);
    }
    #[test]
    fn so3_log_near_pi_and_adjoint() {
        for axis in [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(1.0, 2.0, -2.0).normalize(),
            Vector3::new(0.0, -1.0, 1.0).normalize(),
        ] {
            for th in [std::f64::consts::PI - 1e-7, std::f64::consts::PI - 1e-4, 3.0] {
                let w = axis * th;
                let back = log3(&exp3(&w));
                assert!((back - w).norm() < 1e-8, "axis {axis} th {th}: {back}");
            }
        }
        // Ad_R = R for SO(3) with these coordinates
        let g = So3::exp(&DVector::from_vec(vec![0.4, -0.7, 0.2]));
        assert!((So3::adjoint(&g) - &g).amax() < 1e-12);
    }
}
