//! Matrix Lie groups used by the plants: SO(2), SE(2) and SO(3).
//!
//! Every group implements [`LieGroup`]: elements are their matrices (never angles), tangent
//! vectors are coordinate vectors in a fixed order documented per group. The maps the
//! verifier needs (`Ad`, `Ad*`, `ad`, `dexp`, `dexp^{-1}`) are derived here once from `ad`
//! by their power series, so a new group only supplies `exp`, `log`, `hat` and `ad`.

pub mod se2;
pub mod so2;
pub mod so3;

use nalgebra::{DMatrix, DVector};

pub use se2::Se2;
pub use so2::So2;
pub use so3::So3;

/// Below this norm, closed forms switch to their Taylor branches.
pub const EPS: f64 = 1e-8;

/// A matrix Lie group with a chosen basis of its Lie algebra.
pub trait LieGroup {
    /// Dimension of the Lie algebra (tangent space).
    const DIM: usize;
    /// Size of the square matrices.
    const MAT: usize;
    /// Exponential map: tangent coordinates -> group matrix.
    fn exp(xi: &DVector<f64>) -> DMatrix<f64>;
    /// Logarithm (principal branch): group matrix -> tangent coordinates.
    fn log(g: &DMatrix<f64>) -> DVector<f64>;
    /// Tangent coordinates -> Lie algebra matrix.
    fn hat(xi: &DVector<f64>) -> DMatrix<f64>;
    /// Lie algebra matrix -> tangent coordinates.
    fn vee(a: &DMatrix<f64>) -> DVector<f64>;
    /// Matrix of ad_xi (ad_xi eta = [xi, eta]) in tangent coordinates.
    fn ad(xi: &DVector<f64>) -> DMatrix<f64>;
    /// Inverse of a group element.
    fn inverse(g: &DMatrix<f64>) -> DMatrix<f64>;

    /// Matrix of Ad_g (Ad_g eta = g eta^ g^{-1}) in tangent coordinates.
    fn adjoint(g: &DMatrix<f64>) -> DMatrix<f64> {
        let gi = Self::inverse(g);
        let mut a = DMatrix::zeros(Self::DIM, Self::DIM);
        for k in 0..Self::DIM {
            let mut e = DVector::zeros(Self::DIM);
            e[k] = 1.0;
            let col = Self::vee(&(g * Self::hat(&e) * &gi));
            a.set_column(k, &col);
        }
        a
    }
    /// Matrix of the coadjoint action Ad*_g = (Ad_g)^T acting on dual coordinates.
    fn coadjoint(g: &DMatrix<f64>) -> DMatrix<f64> {
        Self::adjoint(g).transpose()
    }
    /// Left-trivialized tangent of exp: d/ds log(exp(xi)^{-1} exp(xi + s eta)) = dexp(xi) eta,
    /// with dexp(xi) = sum_k (-ad_xi)^k / (k+1)!.
    fn dexp(xi: &DVector<f64>) -> DMatrix<f64> {
        let a = -Self::ad(xi);
        let mut term = DMatrix::identity(Self::DIM, Self::DIM);
        let mut sum = term.clone();
        for k in 1..40 {
            term = &term * &a / (k as f64 + 1.0);
            sum += &term;
        }
        sum
    }
    /// Inverse of [`LieGroup::dexp`] (series in Bernoulli numbers; valid for |xi| < 2 pi).
    fn dexp_inv(xi: &DVector<f64>) -> DMatrix<f64> {
        Self::dexp(xi)
            .try_inverse()
            .unwrap_or_else(|| DMatrix::from_element(Self::DIM, Self::DIM, f64::NAN))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    //! The property suite every group runs.
    use super::*;

    fn close(a: &DMatrix<f64>, b: &DMatrix<f64>, tol: f64) -> bool {
        (a - b).amax() <= tol
    }

    pub fn suite<G: LieGroup>(samples: &[Vec<f64>]) {
        for s in samples {
            let xi = DVector::from_vec(s.clone());
            let g = G::exp(&xi);
            // exp(log g) = g and log(exp xi) = xi for |xi| < pi
            let back = G::log(&g);
            assert!((&back - &xi).amax() < 1e-10, "log(exp xi) != xi for {s:?}: {back}");
            assert!(close(&G::exp(&back), &g, 1e-12));
            // log(g^-1) = -log g
            assert!((G::log(&G::inverse(&g)) + &xi).amax() < 1e-10);
            // exp(xi) agrees with the matrix exponential of hat(xi)
            let m = G::hat(&xi);
            let mut term = DMatrix::identity(G::MAT, G::MAT);
            let mut e = term.clone();
            for k in 1..40 {
                term = &term * &m / k as f64;
                e += &term;
            }
            assert!(close(&e, &g, 1e-12), "exp != matrix exponential for {s:?}");
            // Ad of a product is the product of Ads
            for s2 in samples {
                let h = G::exp(&DVector::from_vec(s2.clone()));
                assert!(close(
                    &G::adjoint(&(&g * &h)),
                    &(G::adjoint(&g) * G::adjoint(&h)),
                    1e-10
                ));
            }
            // ad against the bracket
            for s2 in samples {
                let eta = DVector::from_vec(s2.clone());
                let br = G::vee(&(G::hat(&xi) * G::hat(&eta) - G::hat(&eta) * G::hat(&xi)));
                assert!((G::ad(&xi) * &eta - br).amax() < 1e-12);
            }
            // Ad_exp(xi) = exp(ad_xi)
            let a = G::ad(&xi);
            let mut term = DMatrix::identity(G::DIM, G::DIM);
            let mut ea = term.clone();
            for k in 1..40 {
                term = &term * &a / k as f64;
                ea += &term;
            }
            assert!(close(&ea, &G::adjoint(&g), 1e-10));
            // dexp against central differences of log(exp(xi)^-1 exp(xi + s eta))
            let d = G::dexp(&xi);
            let ginv = G::inverse(&g);
            for k in 0..G::DIM {
                let mut eta = DVector::zeros(G::DIM);
                eta[k] = 1.0;
                let hs = 1e-6;
                let p = G::log(&(&ginv * G::exp(&(&xi + &eta * hs))));
                let q = G::log(&(&ginv * G::exp(&(&xi - &eta * hs))));
                let fd = (p - q) / (2.0 * hs);
                assert!((fd - d.column(k)).amax() < 1e-7, "dexp column {k} for {s:?}");
            }
            assert!(close(
                &(G::dexp_inv(&xi) * d),
                &DMatrix::identity(G::DIM, G::DIM),
                1e-10
            ));
        }
    }
}
