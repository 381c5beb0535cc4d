//! Rounding relaxed weights w[i][t] (sum_i w <= m) into a schedule mask[t][i].
//!
//! - [`sum_up`]: sum-up rounding (Sager). For m = 1 it is SUR-SOS1 over the M plants plus an
//!   "idle" choice with weight 1 - sum_i w: at each step the choice with the largest accumulated
//!   deficit is taken. Its accumulated deviation max_t |sum_{s<=t} (w_s - w^_s)| stays below
//!   H_{M+1} - 1 (H_k the harmonic number). For m > 1 the m plants with the largest deficits
//!   are driven, each only if its deficit is at least 1/2.
//! - [`cia`]: combinatorial integral approximation by dynamic programming over (step, active
//!   plant, switches used), m = 1: minimises the largest accumulated deviation subject to a
//!   maximum number of switches and a minimum dwell time (in steps) per activation.

/// Sum-up rounding.
pub fn sum_up(w: &[Vec<f64>], m: usize) -> Vec<Vec<bool>> {
    let mm = w.len();
    let n = w.first().map(|v| v.len()).unwrap_or(0);
    let mut dev = vec![0.0; mm + 1];
    let mut out = Vec::with_capacity(n);
    for t in 0..n {
        let mut row = vec![false; mm];
        let total: f64 = (0..mm).map(|i| w[i][t].clamp(0.0, 1.0)).sum();
        if m == 1 {
            let mut p: Vec<f64> = (0..mm).map(|i| dev[i] + w[i][t].clamp(0.0, 1.0)).collect();
            p.push(dev[mm] + (1.0 - total).max(0.0));
            let best = (0..=mm).fold(0, |b, k| if p[k] > p[b] { k } else { b });
            for k in 0..=mm {
                let chosen = (k == best) as u8 as f64;
                dev[k] = p[k] - chosen;
            }
            if best < mm {
                row[best] = true;
            }
        } else {
            let mut p: Vec<(f64, usize)> = (0..mm).map(|i| (dev[i] + w[i][t].clamp(0.0, 1.0), i)).collect();
            p.sort_by(|a, b| {
                b.0.partial_cmp(&a.0)
                    .unwrap_or(std::cmp::Ordering::Equal)
                    .then(a.1.cmp(&b.1))
            });
            for (k, &(v, i)) in p.iter().enumerate() {
                if k < m && v >= 0.5 {
                    row[i] = true;
                }
            }
            for i in 0..mm {
                dev[i] += w[i][t].clamp(0.0, 1.0) - row[i] as u8 as f64;
            }
        }
        out.push(row);
    }
    out
}

/// Largest accumulated deviation max_{i,t} |sum_{s<=t} (w[i][s] - mask[s][i])|.
pub fn max_deviation(w: &[Vec<f64>], mask: &[Vec<bool>]) -> f64 {
    let mut worst: f64 = 0.0;
    for (i, wi) in w.iter().enumerate() {
        let mut acc = 0.0;
        for (t, wt) in wi.iter().enumerate() {
            acc += wt - mask[t][i] as u8 as f64;
            worst = worst.max(acc.abs());
        }
    }
    worst
}

/// Switch and dwell limits for [`cia`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CiaLimits {
    /// Largest number of changes of the active choice (None: unlimited).
    pub max_switches: Option<usize>,
    /// Each activation of a plant lasts at least this many steps (1: no limit).
    pub min_dwell: usize,
}

/// Combinatorial integral approximation (m = 1, idle allowed as choice M), by dynamic
/// programming. The state is (choice, steps in the current run capped at min_dwell, switches
/// used); the cost minimised is the largest accumulated deviation, approximated by carrying
/// each state's deviation vector from its best predecessor (a greedy DP: exact when limits
/// do not bind, feasible always). Returns None when the limits cannot be met.
pub fn cia(w: &[Vec<f64>], limits: CiaLimits) -> Option<Vec<Vec<bool>>> {
    let mm = w.len();
    let n = w.first().map(|v| v.len()).unwrap_or(0);
    let k = mm + 1; // choices incl. idle
    let dwell = limits.min_dwell.max(1);
    let counted = limits.max_switches.is_some();
    let smax = limits.max_switches.unwrap_or(0).min(n);
    #[derive(Clone)]
    struct St {
        cost: f64,
        dev: Vec<f64>,
        prev: usize,
    }
    let idx = |c: usize, d: usize, s: usize| (c * dwell + (d - 1)) * (smax + 1) + s;
    let ns = k * dwell * (smax + 1);
    let wt = |c: usize, t: usize| -> f64 {
        if c < mm {
            w[c][t].clamp(0.0, 1.0)
        } else {
            (1.0 - (0..mm).map(|i| w[i][t].clamp(0.0, 1.0)).sum::<f64>()).max(0.0)
        }
    };
    let mut layers: Vec<Vec<Option<St>>> = Vec::with_capacity(n);
    let step = |prev: Option<&St>, c: usize, t: usize, pidx: usize| -> St {
        let mut dev = prev.map(|p| p.dev.clone()).unwrap_or(vec![0.0; k]);
        for (j, d) in dev.iter_mut().enumerate() {
            *d += wt(j, t) - (j == c) as u8 as f64;
        }
        let m = dev.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        St {
            cost: prev.map(|p| p.cost).unwrap_or(0.0).max(m),
            dev,
            prev: pidx,
        }
    };
    let mut first = vec![None; ns];
    for c in 0..k {
        first[idx(c, 1.min(dwell), 0)] = Some(step(None, c, 0, usize::MAX));
    }
    layers.push(first);
    for t in 1..n {
        let mut cur: Vec<Option<St>> = vec![None; ns];
        for c in 0..k {
            for d in 1..=dwell {
                for s in 0..=smax {
                    let Some(p) = &layers[t - 1][idx(c, d, s)] else {
                        continue;
                    };
                    // stay
                    let nd = (d + 1).min(dwell);
                    let cand = step(Some(p), c, t, idx(c, d, s));
                    let slot = &mut cur[idx(c, nd, s)];
                    if slot.as_ref().is_none_or(|o| cand.cost < o.cost) {
                        *slot = Some(cand);
                    }
                    // switch (dwell applies to plant runs; idle runs may end any time)
                    if (!counted || s < smax) && (d >= dwell || c == mm) {
                        let s2 = if counted { s + 1 } else { s };
                        for c2 in 0..k {
                            if c2 == c {
                                continue;
                            }
                            let cand = step(Some(p), c2, t, idx(c, d, s));
                            let slot = &mut cur[idx(c2, 1, s2)];
                            if slot.as_ref().is_none_or(|o| cand.cost < o.cost) {
                                *slot = Some(cand);
                            }
                        }
                    }
                }
            }
        }
        layers.push(cur);
    }
    // the last run of a plant must also have lasted min_dwell, unless the horizon ends it
    let last = layers.last()?;
    let (mut bi, _) = last
        .iter()
        .enumerate()
        .filter_map(|(j, s)| s.as_ref().map(|s| (j, s.cost)))
        .fold((usize::MAX, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
    if bi == usize::MAX {
        return None;
    }
    let mut mask = vec![vec![false; mm]; n];
    for t in (0..n).rev() {
        let c = bi / (dwell * (smax + 1));
        if c < mm {
            mask[t][c] = true;
        }
        bi = layers[t][bi].as_ref()?.prev;
    }
    Some(mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sur_hand_case() {
        // two plants at 0.5/0.5: SUR alternates, starting with plant 0 (ties to the lower index)
        let w = vec![vec![0.5; 4], vec![0.5; 4]];
        let s = sum_up(&w, 1);
        assert_eq!(
            s,
            vec![
                vec![true, false],
                vec![false, true],
                vec![true, false],
                vec![false, true]
            ]
        );
        // idle wins when weights are small; at t = 1 plant 1's deficit 0.4 ties idle's and the
        // lower index (the plant) is taken
        let w = vec![vec![0.1, 0.1], vec![0.2, 0.2]];
        let s = sum_up(&w, 1);
        assert_eq!(s, vec![vec![false, false], vec![false, true]]);
    }

    #[test]
    fn sur_deviation_bound() {
        // pseudo-random weights, M = 3: deviation stays below H_4 - 1 = 1.0833
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let n = 2000;
        let mut w = vec![vec![0.0; n]; 3];
        for t in 0..n {
            let a: Vec<f64> = (0..4).map(|_| rnd()).collect();
            let s: f64 = a.iter().sum();
            for i in 0..3 {
                w[i][t] = a[i] / s;
            }
        }
        let s = sum_up(&w, 1);
        assert!(s.iter().all(|r| r.iter().filter(|b| **b).count() <= 1));
        let d = max_deviation(&w, &s);
        assert!(d <= 1.0 + 0.5 + 1.0 / 3.0 - 0.5 + 1e-12, "deviation {d}");
        assert!(d <= 13.0 / 12.0 + 1e-12, "deviation {d}");
    }

    #[test]
    fn sur_m_of_m() {
        let w = vec![vec![1.0; 5], vec![0.5; 5], vec![0.5; 5]];
        let s = sum_up(&w, 2);
        assert!(s.iter().all(|r| r.iter().filter(|b| **b).count() <= 2 && r[0]));
        assert!(max_deviation(&w, &s) <= 1.0);
    }

    #[test]
    fn cia_respects_switch_and_dwell_limits() {
        let n = 40;
        let w = vec![vec![0.5; n], vec![0.5; n]];
        let lim = CiaLimits {
            max_switches: Some(3),
            min_dwell: 5,
        };
        let s = cia(&w, lim).unwrap();
        assert!(crate::traj::switches(&s) <= 3, "switches {}", crate::traj::switches(&s));
        // every run of a plant lasts >= 5 steps (except one cut by the horizon end)
        for i in 0..2 {
            let mut run = 0;
            for t in 0..n {
                if s[t][i] {
                    run += 1;
                } else {
                    if run > 0 {
                        assert!(run >= 5, "plant {i} run {run}");
                    }
                    run = 0;
                }
            }
        }
        // without limits CIA is at least as good as SUR
        let free = cia(
            &w,
            CiaLimits {
                max_switches: None,
                min_dwell: 1,
            },
        )
        .unwrap();
        assert!(max_deviation(&w, &free) <= max_deviation(&w, &sum_up(&w, 1)) + 1e-12);
        // and tighter limits never give a smaller deviation
        assert!(max_deviation(&w, &s) >= max_deviation(&w, &free) - 1e-12);
    }
}
