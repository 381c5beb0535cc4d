//! A trajectory of the ensemble: NLP state coordinates per plant and step (t = 0..N), controls
//! per plant and step (t = 0..N-1), and, for relaxed solutions, the weights w.

/// States, controls and (optionally) relaxation weights.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Step h.
    pub h: f64,
    /// x[i][t][k]: plant i, step t = 0..N, NLP coordinate k.
    pub x: Vec<Vec<Vec<f64>>>,
    /// u[i][t][k]: plant i, step t = 0..N-1, control k.
    pub u: Vec<Vec<Vec<f64>>>,
    /// w[i][t] for relaxed solutions.
    pub w: Option<Vec<Vec<f64>>>,
}

impl Trajectory {
    /// Number of steps N.
    pub fn n(&self) -> usize {
        self.u.first().map(|u| u.len()).unwrap_or(0)
    }
    /// Plants with a nonzero control at step t (exactly nonzero).
    pub fn active(&self, t: usize) -> Vec<usize> {
        (0..self.u.len())
            .filter(|&i| self.u[i][t].iter().any(|v| *v != 0.0))
            .collect()
    }
    /// Schedule read off the trajectory: mask[t][i] = plant i driven at t.
    pub fn schedule(&self) -> Vec<Vec<bool>> {
        (0..self.n())
            .map(|t| {
                (0..self.u.len())
                    .map(|i| self.u[i][t].iter().any(|v| *v != 0.0))
                    .collect()
            })
            .collect()
    }
}

/// Number of schedule changes: steps t >= 1 whose active set differs from step t-1's.
pub fn switches(schedule: &[Vec<bool>]) -> usize {
    schedule.windows(2).filter(|w| w[0] != w[1]).count()
}
