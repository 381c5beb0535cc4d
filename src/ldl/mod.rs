//! Sparse LDL^T factorization of Ipopt's KKT matrices, with 1x1 and 2x2 pivots fixed before the
//! factorization starts.
//!
//! Ipopt's augmented system is `[W + S + dw I, J^T; J, -dc I]` with the primal rows first and one
//! row per constraint multiplier after them. A multiplier row has a zero (or tiny) diagonal, so
//! an elimination order that reaches it before its neighbours divides by zero; general solvers
//! (MUMPS, MA27) avoid that with threshold pivoting during the factorization, paying for
//! delayed pivots and a multifrontal machinery that, on these small-front banded matrices, costs
//! far more than the arithmetic. Here the pivots are decided up front instead:
//!
//! 1. every multiplier row is paired with a primal column of its Jacobian row, and the pair
//!    becomes one 2x2 block; a 2x2 pivot `[a b; b c]` with `b = J_ij != 0` is nonsingular
//!    whatever `a` and `c` are, but it divides by `b`, so the pairing is a maximum matching whose
//!    weakest coupling |J_ij| (relative to the largest in its row and in its column) is within a
//!    factor of ten of the largest possible ([`Matching::bottleneck`]); pairing rows greedily one
//!    after the other instead left some rows only a coupling of 1e-11, which grew L to
//!    1e25-1e40 on the satellite pair at N = 10,000 and cost every iteration a refinement;
//! 2. the blocks (pairs and remaining singletons) are ordered by approximate minimum degree on the
//!    compressed graph (the `amd` crate), and from `SPLIT_MIN_BLOCKS` on the order is cut in
//!    two parts with no entry of L between them plus the separator after both (a level-set
//!    dissection, else `order_for_two` on the minimum degree order): the two parts' rows are
//!    factored, and their columns solved, on two threads (`crate::par`), with the same sums
//!    whichever thread runs which part;
//! 3. an up-looking block LDL^T (block sizes 1 and 2, elimination tree and row patterns as in
//!    Davis' LDL) factors the matrix; a pivot block whose eigenvalue falls below a relative
//!    tolerance is moved to that tolerance with the sign its rows call for (a primal row
//!    positive, a multiplier row negative), counted, and left to Ipopt's iterative refinement.
//!
//! The inertia (number of negative eigenvalues of D) is exact by Sylvester's law whenever no
//! pivot was perturbed, which is what Ipopt's inertia correction needs.

use crate::cpu::has_avx;

/// Blocks are at most 2x2 and stored row-major with stride 2; unused entries stay zero, so every
/// product below runs on full 2x2 arrays without looking at block sizes.
type B = [f64; 4];
const NONE: u32 = u32::MAX;

/// `fn $name(avx, args..)` with the body given once, compiled twice: for AVX (`$avx_name`,
/// called when `avx`: the caller checked that the CPU has it) and portable. The body is an
/// `#[inline(always)]` function `$body(args.., avx)`, so each form gets its own copy of the
/// inner loops, and `avx` (named by the caller) picks the matching block products in it.
macro_rules! avx_forms {
    (
        $(#[$m:meta])*
        fn $name:ident / $avx_name:ident / $body:ident($avx:ident; $($arg:ident: $ty:ty),* $(,)?)
        $(-> $ret:ty)? $block:block
    ) => {
        $(#[$m])*
        #[inline(never)]
        fn $name($avx: bool, $($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            if $avx {
                // SAFETY: the caller checked that the CPU has AVX
                return unsafe { $avx_name($($arg),*) };
            }
            $body($($arg,)* false)
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx")]
        unsafe fn $avx_name($($arg: $ty),*) $(-> $ret)? {
            $body($($arg,)* true)
        }

        #[inline(always)]
        fn $body($($arg: $ty,)* $avx: bool) $(-> $ret)? $block
    };
}

fn mul(a: &B, b: &B) -> B {
    [
        a[0] * b[0] + a[1] * b[2],
        a[0] * b[1] + a[1] * b[3],
        a[2] * b[0] + a[3] * b[2],
        a[2] * b[1] + a[3] * b[3],
    ]
}

fn transpose(a: &B) -> B {
    [a[0], a[2], a[1], a[3]]
}

/// One assembly entry: the triplet `t` adds to block (J, K) of the permuted matrix (J <= K) at
/// `pos`; `sym` marks an off-diagonal entry inside a 2x2 diagonal block, which lands twice.
#[derive(Clone, Copy)]
struct Entry {
    j: u32,
    pos: u8,
    sym: bool,
    t: u32,
}

/// What depends only on the pattern and the first values seen (pairing, order, fill).
struct Symbolic {
    nb: usize,
    /// per block, in elimination order: its scalar rows (second is NONE for a 1x1 block)
    scal: Vec<[u32; 2]>,
    /// column pointers of L (block entries of column j: `lp[j]..lp[j + 1]`, rows ascending)
    lp: Vec<usize>,
    /// block row of each entry of L
    li: Vec<u32>,
    /// row patterns of L: row k has the blocks `rj[rp[k]..rp[k + 1]]`, each after its
    /// descendants in the elimination tree (the order the up-looking updates need)
    rp: Vec<usize>,
    rj: Vec<u32>,
    asm_p: Vec<usize>,
    asm: Vec<Entry>,
    /// blocks `[0, cut[0])` and `[cut[0], cut[1])` have no entry of L between them (two
    /// threads factor their rows and solve their columns); the rest come after both
    cut: [usize; 2],
    /// for each column j below `cut[1]`: where its entries in rows from `cut[1]` on begin
    lt: Vec<usize>,
    /// the cut came from the level-set dissection (else from `order_for_two`, or none; read
    /// by the tests)
    #[allow(dead_code)]
    by_level_sets: bool,
    /// for each block k, the assembly entries of the later rows in block column k (`asm`
    /// indices, CSR): with row k's own entries, all that sets k's scale. Built the first time a
    /// pivot is small enough to need its exact scale
    col_asm: std::sync::OnceLock<(Vec<usize>, Vec<u32>)>,
}

/// Counts of one factorization.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stats {
    /// negative eigenvalues of D
    pub negative: usize,
    /// pivot blocks moved to the tolerance
    pub perturbed: usize,
    /// stored block entries of L
    pub l_blocks: usize,
}

/// A KKT matrix pattern (triplets, either triangle) and, once factored, its factor.
pub struct Kkt {
    n: usize,
    n_primal: usize,
    /// number of triplets
    nnz: usize,
    /// the pattern, kept until the first factorization has analysed it
    rows: Vec<u32>,
    cols: Vec<u32>,
    sym: Option<Symbolic>,
    lx: Vec<B>,
    dinv: Vec<B>,
    /// whether the analysis may cut the order in two (always, except in tests that compare)
    split: bool,
    /// the level-set dissection: tried and taken on its merits (None, always outside tests),
    /// never (`Some(false)`), or taken whenever it exists (`Some(true)`)
    level_sets: Option<bool>,
    /// workspaces kept between calls (Ipopt factors and solves the same pattern many times)
    work: Work,
}

#[derive(Default)]
struct Work {
    lnz: Vec<usize>,
    z: Vec<B>,
    x: Vec<[f64; 2]>,
    /// the split groups' forward products with the later rows
    acc: [Vec<[f64; 2]>; 2],
}

/// Why a factorization failed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Failure {
    /// a value (or a pivot computed from the values) is NaN or infinite
    NotFinite,
    /// a triplet index is outside the matrix
    OutOfRange,
}

impl Kkt {
    /// The pattern of an `n x n` symmetric matrix whose first `n_primal` rows are primal; triplets
    /// are 0-based and may name either triangle (an entry and its mirror are the same element;
    /// duplicates add up).
    pub fn new(n: usize, n_primal: usize, rows: Vec<u32>, cols: Vec<u32>) -> Result<Self, Failure> {
        if rows.len() != cols.len() || rows.iter().chain(&cols).any(|&i| i as usize >= n) {
            return Err(Failure::OutOfRange);
        }
        Ok(Kkt {
            n,
            n_primal: n_primal.min(n),
            nnz: rows.len(),
            rows,
            cols,
            sym: None,
            split: true,
            level_sets: None,
            lx: Vec::new(),
            dinv: Vec::new(),
            work: Work::default(),
        })
    }

    /// Dimension of the matrix.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Factor the matrix with values `vals` (one per triplet). The first call also pairs, orders
    /// and lays out the factor, using these values to choose the pairs.
    pub fn factor(&mut self, vals: &[f64]) -> Result<Stats, Failure> {
        if vals.len() != self.nnz {
            return Err(Failure::OutOfRange);
        }
        let Some(vmax) = max_abs_finite(vals) else {
            return Err(Failure::NotFinite);
        };
        if self.sym.is_none() {
            let (sym, (lx, dinv)) = self.analyse(vals);
            (self.sym, self.lx, self.dinv) = (Some(sym), lx, dinv);
            // the assembly lists hold all the numeric phase needs from the pattern
            self.rows = Vec::new();
            self.cols = Vec::new();
        }
        self.numeric(vals, vmax, has_avx())
    }

    /// Pair multiplier rows with primal columns: a maximum matching whose smallest relative
    /// coupling is within a factor of ten of the largest possible ([`Matching::bottleneck`]).
    #[inline(never)]
    fn pairs(&self, vals: &[f64]) -> Vec<u32> {
        let (n, np) = (self.n, self.n_primal);
        // candidates of each multiplier row: (primal column, |value|)
        let mut cnt = vec![0usize; n - np + 1];
        for (&r, &c) in self.rows.iter().zip(&self.cols) {
            let (hi, lo) = (r.max(c) as usize, r.min(c) as usize);
            if hi >= np && lo < np {
                cnt[hi - np + 1] += 1;
            }
        }
        for i in 1..cnt.len() {
            cnt[i] += cnt[i - 1];
        }
        let mut cand = vec![(0u32, 0.0f64); cnt[n - np]];
        let mut fill = cnt.clone();
        let mut row_max = vec![0.0f64; n - np];
        let mut col_max = vec![0.0f64; np];
        for ((&r, &c), &v) in self.rows.iter().zip(&self.cols).zip(vals) {
            let (hi, lo) = (r.max(c) as usize, r.min(c) as usize);
            if hi >= np && lo < np {
                let a = v.abs();
                cand[fill[hi - np]] = (lo as u32, a);
                fill[hi - np] += 1;
                row_max[hi - np] = row_max[hi - np].max(a);
                col_max[lo] = col_max[lo].max(a);
            }
        }
        // each candidate's weight: its |value| relative to the largest in its multiplier row
        // and in its primal column (the coupling a 2x2 pivot divides by, in the scale of the
        // entries it eliminates), largest first
        for d in 0..n - np {
            let (rm, list) = (row_max[d], &mut cand[cnt[d]..cnt[d + 1]]);
            for e in list.iter_mut() {
                let cm = col_max[e.0 as usize];
                e.1 = if e.1 > 0.0 { (e.1 / rm).min(e.1 / cm) } else { 0.0 };
            }
            list.sort_unstable_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        }
        Matching::bottleneck(np, &cnt, &cand)
    }

    #[inline(never)]
    fn analyse(&self, vals: &[f64]) -> (Symbolic, (Vec<B>, Vec<B>)) {
        let (n, np) = (self.n, self.n_primal);
        let mate = self.pairs(vals);
        // blocks in their original numbering: primal c (with its mate), then unmatched rows
        let mut bid = vec![NONE; n];
        let mut local = vec![0u8; n];
        let mut scal0: Vec<[u32; 2]> = Vec::with_capacity(n);
        for c in 0..np {
            let b = scal0.len() as u32;
            bid[c] = b;
            if mate[c] != NONE {
                bid[mate[c] as usize] = b;
                local[mate[c] as usize] = 1;
            }
            scal0.push([c as u32, mate[c]]);
        }
        for r in np..n {
            if bid[r] == NONE {
                bid[r] = scal0.len() as u32;
                scal0.push([r as u32, NONE]);
            }
        }
        let nb = scal0.len();
        // compressed graph, both triangles, no diagonal, sorted and without duplicates
        let mut deg = vec![0usize; nb + 1];
        for (&r, &c) in self.rows.iter().zip(&self.cols) {
            let (a, b) = (bid[r as usize], bid[c as usize]);
            if a != b {
                deg[a as usize + 1] += 1;
                deg[b as usize + 1] += 1;
            }
        }
        for i in 1..=nb {
            deg[i] += deg[i - 1];
        }
        let mut adj = vec![0u32; deg[nb]];
        let mut fill = deg.clone();
        for (&r, &c) in self.rows.iter().zip(&self.cols) {
            let (a, b) = (bid[r as usize], bid[c as usize]);
            if a != b {
                adj[fill[a as usize]] = b;
                fill[a as usize] += 1;
                adj[fill[b as usize]] = a;
                fill[b as usize] += 1;
            }
        }
        let mut ap = vec![0usize; nb + 1];
        let mut ai: Vec<usize> = Vec::with_capacity(adj.len());
        for b in 0..nb {
            let s = &mut adj[deg[b]..deg[b + 1]];
            s.sort_unstable();
            let mut last = NONE;
            for &x in s.iter() {
                if x != last {
                    ai.push(x as usize);
                    last = x;
                }
            }
            ap[b + 1] = ai.len();
        }
        // the minimum degree order of the whole graph and, at the same time on the helper, a
        // nested dissection by level sets; the latter is taken when it keeps the fill (within
        // 10%) and its longer part plus separator cost at most 0.6 of the whole order's
        // factorization, else the whole order is cut by `order_for_two`. On the relaxations
        // (chains in time) the level sets win and the cut's second minimum degree order is saved:
        // relaxation analysis at h = 0.1 6.7-9.2 -> 6.1-7.3 ms (six alternating runs)
        //
        // A graph of decoupled pieces (a fixed schedule: one chain per plant) is ordered piece by
        // piece instead, the pieces in two groups of about equal size, one group per thread:
        // minimum degree never couples two pieces, so the fill is that of the whole graph's
        // order (on the shipped scenarios the factors, and so the results, are the same bits).
        // Schedule analysis at h = 0.1 (20 interleaved runs, medians) 2.56 -> 2.30 ms, fleet of
        // four 4.70 -> 4.53 ms
        // the components, for both orders below (a graph of pieces, or one chain's level sets)
        let comps = (nb >= SPLIT_MIN_BLOCKS).then(|| components(&ap, &ai));
        let groups = comps.as_ref().and_then(Components::groups);
        let try_nd = groups.is_none() && self.split && self.level_sets != Some(false) && nb >= SPLIT_MIN_BLOCKS;
        let whole = || match amd::order(nb, &ap, &ai, &amd::Control::default()) {
            Ok((p, pi, _)) => (p, pi),
            Err(_) => ((0..nb).collect(), (0..nb).collect()),
        };
        let by_pieces = groups.as_ref().and_then(|(ga, gb)| {
            let (oa, ob) = crate::par::join(
                || amd_with_clique(&ap, &ai, ga, &[]),
                || amd_with_clique(&ap, &ai, gb, &[]),
            );
            let mut o = oa?;
            o.extend(ob?);
            let pi = inverse(&o);
            Some((o, pi))
        });
        let ((mut perm, mut pinv, mut parent, mut lnz, cost), nd) = match by_pieces {
            Some((perm, pinv)) => {
                let (parent, lnz, cost) = etree(&ap, &ai, &perm, &pinv);
                ((perm, pinv, parent, lnz, cost), None)
            }
            None => crate::par::join(
                || {
                    let (perm, pinv) = whole();
                    let (parent, lnz, cost) = etree(&ap, &ai, &perm, &pinv);
                    (perm, pinv, parent, lnz, cost)
                },
                || {
                    let (order, cut) = match (&comps, try_nd) {
                        (Some(c), true) => level_set_order(&ap, &ai, c)?,
                        _ => return None,
                    };
                    let pinv = inverse(&order);
                    let (parent, lnz, cost) = etree(&ap, &ai, &order, &pinv);
                    Some((order, pinv, parent, lnz, cost, cut))
                },
            ),
        };
        let mut cut = [0, 0];
        let seq: f64 = cost.iter().sum();
        let fill: usize = lnz.iter().sum();
        let nd = nd.filter(|(_, _, _, l, c, k)| {
            let part = |r: std::ops::Range<usize>| c[r].iter().sum::<f64>();
            let par = part(0..k[0]).max(part(k[0]..k[1])) + part(k[1]..nb);
            self.level_sets == Some(true) || (l.iter().sum::<usize>() * 10 <= fill * 11 && par <= 0.6 * seq)
        });
        let by_level_sets = nd.is_some();
        if let Some((o, pi, par, l, _, k)) = nd {
            (perm, pinv, parent, lnz, cut) = (o, pi, par, l, k);
        } else if self.split
            && nb >= SPLIT_MIN_BLOCKS
            && let Some(sp) = order_for_two(&ap, &ai, &perm, &pinv, &parent, &lnz, &cost)
        {
            (perm, pinv, parent, lnz, cut) = sp;
        }
        let mut flag = vec![NONE; nb];
        let mut lp = vec![0usize; nb + 1];
        for k in 0..nb {
            lp[k + 1] = lp[k] + lnz[k];
        }
        // the rest of the analysis, while the helper allocates the factor's arrays and touches
        // their pages (their first use would otherwise fault them in on this thread: the first
        // relaxation factorization at h = 0.1 took 1.9-4.4 ms, later ones 0.55 ms)
        let nl = lp[nb];
        let (sym, arrays) = crate::par::join(
            || {
                // assembly lists grouped by the later block of each entry
                let newb = |s: u32| pinv[bid[s as usize] as usize];
                let mut asm_p = vec![0usize; nb + 1];
                for (&r, &c) in self.rows.iter().zip(&self.cols) {
                    asm_p[newb(r).max(newb(c)) + 1] += 1;
                }
                for k in 0..nb {
                    asm_p[k + 1] += asm_p[k];
                }
                let mut at = asm_p.clone();
                let mut asm = vec![
                    Entry {
                        j: 0,
                        pos: 0,
                        sym: false,
                        t: 0
                    };
                    self.rows.len()
                ];
                for (t, (&r, &c)) in self.rows.iter().zip(&self.cols).enumerate() {
                    let (br, bc) = (newb(r), newb(c));
                    let (lr, lc) = (local[r as usize], local[c as usize]);
                    // (row of the earlier block J) x (column of the later block K)
                    let (k, j, pos, sym) = if br == bc {
                        (br, br, lr * 2 + lc, lr != lc)
                    } else if br < bc {
                        (bc, br, lr * 2 + lc, false)
                    } else {
                        (br, bc, lc * 2 + lr, false)
                    };
                    asm[at[k]] = Entry {
                        j: j as u32,
                        pos,
                        sym,
                        t: t as u32,
                    };
                    at[k] += 1;
                }
                // row patterns: the reach of row k's entries in the elimination tree (Davis' LDL
                // computes it during every numeric factorization; the pattern is fixed, so once here)
                let nl = lp[nb];
                let mut rp = vec![0usize; nb + 1];
                let mut rj: Vec<u32> = Vec::with_capacity(nl);
                let mut li = vec![0u32; nl];
                let mut cnt = vec![0usize; nb];
                let mut path: Vec<u32> = Vec::new();
                let mut row: Vec<u32> = Vec::new();
                flag.iter_mut().for_each(|f| *f = NONE);
                for k in 0..nb {
                    let ku = k as u32;
                    flag[k] = ku;
                    row.clear();
                    for a in &asm[asm_p[k]..asm_p[k + 1]] {
                        let mut i = a.j as usize;
                        path.clear();
                        while flag[i] != ku {
                            path.push(i as u32);
                            flag[i] = ku;
                            i = parent[i] as usize;
                        }
                        // a later path goes before the earlier ones, each path leaf first
                        row.extend(path.iter().rev());
                    }
                    for &j in row.iter().rev() {
                        li[lp[j as usize] + cnt[j as usize]] = ku;
                        cnt[j as usize] += 1;
                        rj.push(j);
                    }
                    rp[k + 1] = rj.len();
                }
                debug_assert!(rj.len() == nl && (0..nb).all(|j| cnt[j] == lp[j + 1] - lp[j]));
                let scal: Vec<[u32; 2]> = perm.iter().map(|&b| scal0[b]).collect();
                let lt: Vec<usize> = (0..cut[1])
                    .map(|j| {
                        lp[j]
                            + li[lp[j]..lp[j + 1]]
                                .iter()
                                .take_while(|&&i| (i as usize) < cut[1])
                                .count()
                    })
                    .collect();
                // what the solves' unchecked indexing stands on: every row of L is a block, and a
                // split column's rows before lt[j] lie in its own part, those after in the later rows
                // (no entry links the two parts)
                assert!(
                    li.iter().all(|&i| (i as usize) < nb),
                    "ldl: a row of L outside the matrix"
                );
                for j in 0..cut[1] {
                    let own = if j < cut[0] { 0..cut[0] } else { cut[0]..cut[1] };
                    assert!(
                        li[lp[j]..lt[j]].iter().all(|&i| own.contains(&(i as usize))),
                        "ldl: the two parts of the order are linked"
                    );
                }
                Symbolic {
                    nb,
                    scal,
                    lp,
                    li,
                    rp,
                    rj,
                    asm_p,
                    asm,
                    cut,
                    by_level_sets,
                    lt,
                    col_asm: std::sync::OnceLock::new(),
                }
            },
            || (touched(nl), touched(nb)),
        );
        (sym, arrays)
    }

    /// The numeric factorization, with the AVX forms of the inner loops when `avx` (the CPU
    /// has it) and the portable ones otherwise: both give the same bits.
    fn numeric(&mut self, vals: &[f64], vmax: f64, avx: bool) -> Result<Stats, Failure> {
        let s = self.sym.as_ref().expect("analysed");
        let nb = s.nb;
        let w = &mut self.work;
        // no block's tolerance exceeds this one (its scale is one of the entries, or 1)
        let tol_max = PIVOT_TOL * vmax.max(1.0);
        let nl = s.lp[nb];
        self.lx.resize(nl, [0.0; 4]);
        self.dinv.resize(nb, [0.0; 4]);
        w.lnz.resize(nb, 0);
        w.z.resize(nb, [0.0; 4]);
        let np = self.n_primal;
        let mut stats = Stats {
            l_blocks: nl,
            ..Stats::default()
        };
        let [c0, c1] = s.cut;
        if c1 > 0 {
            // the two independent groups of rows, each in its own slices of the arrays
            let (lx0, lxr) = self.lx.split_at_mut(s.lp[c0]);
            let (lx1, _) = lxr.split_at_mut(s.lp[c1] - s.lp[c0]);
            let (d0, dr) = self.dinv.split_at_mut(c0);
            let (n0, nr) = w.lnz.split_at_mut(c0);
            let (z0, zr) = w.z.split_at_mut(c0);
            let part = |lx, dinv, lnz, z, off, lx_off| Part {
                lx,
                lx_off,
                dinv,
                lnz,
                z,
                off,
            };
            let p0 = part(lx0, d0, n0, z0, 0, 0);
            let p1 = part(
                lx1,
                &mut dr[..c1 - c0],
                &mut nr[..c1 - c0],
                &mut zr[..c1 - c0],
                c0,
                s.lp[c0],
            );
            let (a, b) = crate::par::join(
                || rows(avx, s, vals, np, tol_max, 0..c0, p0),
                || rows(avx, s, vals, np, tol_max, c0..c1, p1),
            );
            for st in [a?, b?] {
                stats.negative += st.negative;
                stats.perturbed += st.perturbed;
            }
        }
        let all = Part {
            lx: &mut self.lx,
            lx_off: 0,
            dinv: &mut self.dinv,
            lnz: &mut w.lnz,
            z: &mut w.z,
            off: 0,
        };
        let st = rows(avx, s, vals, np, tol_max, c1..nb, all)?;
        stats.negative += st.negative;
        stats.perturbed += st.perturbed;
        Ok(stats)
    }

    /// Solve `A x = b` in place with the last factorization.
    pub fn solve(&mut self, b: &mut [f64]) {
        self.solve_with(b, has_avx())
    }

    /// [`Kkt::solve`] with the AVX forms of the inner loops (`avx`, when the CPU has it) or
    /// the portable ones: both give the same bits.
    fn solve_with(&mut self, b: &mut [f64], avx: bool) {
        let Some(s) = self.sym.as_ref() else { return };
        let (nb, [c0, c1]) = (s.nb, s.cut);
        let w = &mut self.work;
        w.x.resize(nb, [0.0; 2]);
        let (lx, dinv) = (&self.lx[..], &self.dinv[..]);
        let x = &mut w.x[..];
        let (x0, xr) = x.split_at_mut(c0);
        let (x1, xt) = xr.split_at_mut(c1 - c0);
        if c1 > 0 {
            // forward: each group's columns update its own rows and add their products with
            // the later rows into an accumulator of its own; the later rows subtract both.
            // A group's rows are final after its own columns: their D solve goes with them
            let nt = nb - c1;
            for a in &mut w.acc {
                a.clear();
                a.resize(nt, [0.0; 2]);
            }
            let [a0, a1] = &mut w.acc;
            let b = &*b;
            let part = |x: &mut [[f64; 2]], off: usize, acc: &mut [[f64; 2]]| {
                let cols = off..off + x.len();
                gather(&s.scal[cols.clone()], b, x);
                forward(avx, s, lx, cols.clone(), x, off, acc);
                for (xj, d) in x.iter_mut().zip(&dinv[cols]) {
                    *xj = times(avx, d, *xj);
                }
            };
            crate::par::join(|| part(&mut *x0, 0, &mut *a0), || part(&mut *x1, c0, &mut *a1));
            gather(&s.scal[c1..], b, xt);
            for ((xi, p), q) in xt.iter_mut().zip(a0.iter()).zip(a1.iter()) {
                *xi = [(xi[0] - p[0]) - q[0], (xi[1] - p[1]) - q[1]];
            }
        } else {
            gather(&s.scal, b, xt);
        }
        forward(avx, s, lx, c1..nb, xt, c1, &mut []);
        for (xj, d) in xt.iter_mut().zip(&dinv[c1..]) {
            *xj = times(avx, d, *xj);
        }
        backward(avx, s, lx, c1..nb, xt, c1, &[]);
        scatter(&s.scal[c1..], xt, b);
        if c1 > 0 {
            // backward over each group's columns, then its rows back into b (each block's
            // own rows: the two parts write disjoint entries)
            let xt = &*xt;
            let out = Rows(b.as_mut_ptr(), b.len());
            let part = |x: &mut [[f64; 2]], off: usize| {
                let cols = off..off + x.len();
                backward(avx, s, lx, cols.clone(), x, off, xt);
                out.scatter(&s.scal[cols], x);
            };
            crate::par::join(|| part(x0, 0), || part(x1, c0));
        }
    }
}

/// The relative coupling the greedy start of a pairing takes (see [`Matching::bottleneck`]).
const PAIR_TOP: f64 = 0.5;

/// Threshold rounds of a pairing before the rest of its rows take any nonzero coupling.
const PAIR_ROUNDS: usize = 16;

/// A matching of multiplier rows with primal columns, grown by lowering a threshold.
struct Matching<'a> {
    np: usize,
    /// candidates of multiplier row d: `cand[cnt[d]..cnt[d + 1]]`, (primal column, relative
    /// weight), largest weight first
    cnt: &'a [usize],
    cand: &'a [(u32, f64)],
    /// per primal column: its multiplier row (absolute index) or NONE
    mate: Vec<u32>,
    /// per multiplier row: its primal column or NONE
    mate_d: Vec<u32>,
    /// the search that last visited each column
    seen: Vec<u32>,
    search: u32,
    /// the largest nonzero weight below the threshold that the searches of this round met
    below: f64,
}

impl<'a> Matching<'a> {
    /// A maximum matching whose smallest weight is within a factor of ten of the largest
    /// possible (a bottleneck matching): the rows are matched greedily through candidates of
    /// weight [`PAIR_TOP`] or more, then, round by round, the rows still unmatched look for
    /// augmenting paths through candidates at or above a threshold. A round's failed searches
    /// meet candidates below it; a path for any of their rows must use one of those, so no
    /// maximum matching's smallest weight exceeds the largest of them, and the next threshold
    /// is the power of ten at or below it. After [`PAIR_ROUNDS`] rounds the rows left take any
    /// nonzero weight; a row that then finds no path has no partner in any maximum matching of
    /// this pattern (it becomes a 1x1 block). Returns `mate` (per primal column).
    fn bottleneck(np: usize, cnt: &'a [usize], cand: &'a [(u32, f64)]) -> Vec<u32> {
        let nd = cnt.len() - 1;
        let mut m = Matching {
            np,
            cnt,
            cand,
            mate: vec![NONE; np],
            mate_d: vec![NONE; nd],
            seen: vec![u32::MAX; np],
            search: 0,
            below: 0.0,
        };
        for d in 0..nd {
            if let Some(&(c, _)) = cand[cnt[d]..cnt[d + 1]]
                .iter()
                .take_while(|e| e.1 >= PAIR_TOP)
                .find(|e| m.mate[e.0 as usize] == NONE)
            {
                m.mate[c as usize] = (np + d) as u32;
                m.mate_d[d] = c;
            }
        }
        let mut open: Vec<usize> = (0..nd)
            .filter(|&d| m.mate_d[d] == NONE && cand[cnt[d]..cnt[d + 1]].iter().any(|e| e.1 > 0.0))
            .collect();
        let mut t = PAIR_TOP;
        for round in 0..=PAIR_ROUNDS {
            if open.is_empty() {
                break;
            }
            if round == PAIR_ROUNDS {
                t = 0.0;
            }
            // the columns a failed search visited lead to no free column while the matching
            // stays as it is: their marks stand until a path is flipped (`search` moves on)
            m.search += 1;
            m.below = 0.0;
            open.retain(|&d0| !m.augment(d0, t));
            if m.below == 0.0 {
                // no candidate below the threshold was met: the rows left have no path at all
                break;
            }
            // the next threshold: the power of ten at or below the largest weight met (a
            // threshold per weight met could take a round for each of many close weights)
            t = 10f64.powi(m.below.log10().floor() as i32);
        }
        m.mate
    }

    /// Look for an augmenting path from the unmatched row `d0` through candidates of weight at
    /// least `t` and above zero (iterative depth-first search) and flip it: whether one was
    /// found. Columns marked with the current `search` are not visited again.
    fn augment(&mut self, d0: usize, t: f64) -> bool {
        let (np, cnt, cand) = (self.np, self.cnt, self.cand);
        let search = self.search;
        // stack of (multiplier row, next candidate index)
        let mut stack: Vec<(usize, usize)> = vec![(d0, cnt[d0])];
        let mut via: Vec<u32> = Vec::new();
        while let Some(&mut (d, ref mut k)) = stack.last_mut() {
            // (the candidates below t, and those of weight zero, come last)
            if *k == cnt[d + 1] || cand[*k].1 < t || cand[*k].1 == 0.0 {
                if *k < cnt[d + 1] && cand[*k].1 > self.below {
                    self.below = cand[*k].1;
                }
                stack.pop();
                via.pop();
                continue;
            }
            let (c, _) = cand[*k];
            *k += 1;
            if self.seen[c as usize] == search {
                continue;
            }
            self.seen[c as usize] = search;
            via.push(c);
            let owner = self.mate[c as usize];
            if owner == NONE {
                // flip the path: stack[i].0 takes via[i]
                for (&(d, _), &c) in stack.iter().zip(&via) {
                    self.mate[c as usize] = (np + d) as u32;
                    self.mate_d[d] = c;
                }
                self.search += 1;
                return true;
            }
            let od = owner as usize - np;
            stack.push((od, cnt[od]));
        }
        false
    }
}

/// The right-hand side of a solve, written back by the two parts at once: block j's rows
/// `scal[j]` belong to that block alone.
#[derive(Clone, Copy)]
struct Rows(*mut f64, usize);

// SAFETY: the parts write the rows of their own blocks only (disjoint), and the slice
// outlives the solve
unsafe impl Send for Rows {}
unsafe impl Sync for Rows {}

impl Rows {
    fn scatter(self, scal: &[[u32; 2]], x: &[[f64; 2]]) {
        for (sc, xv) in scal.iter().zip(x) {
            for (r, v) in [(sc[0], xv[0]), (sc[1], xv[1])] {
                if r != NONE {
                    assert!((r as usize) < self.1);
                    // SAFETY: in bounds; no other thread writes row r during the call
                    unsafe { *self.0.add(r as usize) = v };
                }
            }
        }
    }
}

/// One thread's share of a factorization: the rows it factors write only these slices (column
/// j's entries of L at `lx[p - lx_off]`, its pivot and count at `[j - off]`).
struct Part<'a> {
    lx: &'a mut [B],
    lx_off: usize,
    dinv: &'a mut [B],
    lnz: &'a mut [usize],
    z: &'a mut [B],
    off: usize,
}

/// Relative pivot tolerance: a pivot block's eigenvalue below this times its scale (the
/// largest |entry| in its rows, or 1 for rows without entries) is moved to that tolerance.
const PIVOT_TOL: f64 = 1e-12;

/// The largest |value|, or None when a value is not finite (one pass, four lanes).
fn max_abs_finite(vals: &[f64]) -> Option<f64> {
    let mut m = [0.0f64; 4];
    // 0 x is 0 for a finite x and NaN for an infinite or NaN one
    let mut nan = [0.0f64; 4];
    let mut chunks = vals.chunks_exact(4);
    for c in &mut chunks {
        for q in 0..4 {
            let a = c[q].abs();
            m[q] = if a > m[q] { a } else { m[q] };
            nan[q] += c[q] * 0.0;
        }
    }
    for &v in chunks.remainder() {
        let a = v.abs();
        m[0] = if a > m[0] { a } else { m[0] };
        nan[0] += v * 0.0;
    }
    if nan.iter().any(|x| *x != 0.0) {
        return None;
    }
    Some(m.iter().fold(0.0, |a, &b| if b > a { b } else { a }))
}

/// Scale of block k: the largest |value| among the entries in its rows (row k's assembly
/// entries and the later rows' entries in column k), the same whatever the order of the rows.
fn block_scale(s: &Symbolic, vals: &[f64], k: usize) -> f64 {
    let (cp, ci) = s.col_asm.get_or_init(|| {
        let nb = s.nb;
        let mut cp = vec![0usize; nb + 1];
        for e in 0..nb {
            for a in &s.asm[s.asm_p[e]..s.asm_p[e + 1]] {
                if a.j as usize != e {
                    cp[a.j as usize + 1] += 1;
                }
            }
        }
        for j in 0..nb {
            cp[j + 1] += cp[j];
        }
        let mut at = cp.clone();
        let mut ci = vec![0u32; cp[nb]];
        for e in 0..nb {
            for (q, a) in s.asm[s.asm_p[e]..s.asm_p[e + 1]].iter().enumerate() {
                if a.j as usize != e {
                    ci[at[a.j as usize]] = (s.asm_p[e] + q) as u32;
                    at[a.j as usize] += 1;
                }
            }
        }
        (cp, ci)
    });
    let own = s.asm[s.asm_p[k]..s.asm_p[k + 1]].iter();
    let later = ci[cp[k]..cp[k + 1]].iter().map(|&q| &s.asm[q as usize]);
    own.chain(later).fold(0.0, |m, a| {
        let v = vals[a.t as usize].abs();
        if v > m { v } else { m }
    })
}

avx_forms! {
    /// Factor the rows `r` of L and D (up-looking: row k from the rows of its pattern, which
    /// come before it and, for a split group, lie in the same group).
    fn rows / rows_avx / rows_body(
        avx;
        s: &Symbolic,
        vals: &[f64],
        n_primal: usize,
        tol_max: f64,
        r: std::ops::Range<usize>,
        p: Part,
    ) -> Result<Stats, Failure> {
        let Part {
            lx,
            lx_off,
            dinv,
            lnz,
            z,
            off,
        } = p;
        // the counts of these columns start here
        lnz[r.start - off..r.end - off].fill(0);
        let mut stats = Stats::default();
        for k in r {
            let row = &s.rj[s.rp[k]..s.rp[k + 1]];
            for &j in row {
                z[j as usize - off] = [0.0; 4];
            }
            // the pivot block's own entries in four scalars (registers), not in an array that
            // the block products below would load whole right after these single stores (a
            // store-forwarding stall: 9% of this function's samples)
            let (mut d0, mut d1, mut d2, mut d3) = (0.0, 0.0, 0.0, 0.0);
            let mut diag = |p: u8, v: f64| match p {
                0 => d0 += v,
                1 => d1 += v,
                2 => d2 += v,
                _ => d3 += v,
            };
            for a in &s.asm[s.asm_p[k]..s.asm_p[k + 1]] {
                let v = vals[a.t as usize];
                let j = a.j as usize;
                if j == k {
                    diag(a.pos, v);
                    if a.sym {
                        let p = a.pos;
                        diag((p % 2) * 2 + p / 2, v);
                    }
                } else {
                    z[j - off][a.pos as usize] += v;
                }
            }
            let mut dk: B = [d0, d1, d2, d3];
            for &j in row {
                let j = j as usize;
                let w = z[j - off];
                let (p0, p1) = (s.lp[j], s.lp[j] + lnz[j - off]);
                column_update(avx, z, off, &s.li[p0..p1], &lx[p0 - lx_off..p1 - lx_off], &w);
                let lkj = transpose(&mul(&dinv[j - off], &w));
                let u = mul(&lkj, &w);
                for q in 0..4 {
                    dk[q] -= u[q];
                }
                lx[p1 - lx_off] = lkj;
                lnz[j - off] += 1;
            }
            // the block's tolerance, from its scale: looked up only for a pivot that could
            // fall below it (none of them do in most factorizations)
            let tol = || {
                let sk = block_scale(s, vals, k);
                PIVOT_TOL * if sk > 0.0 { sk } else { 1.0 }
            };
            let (di, neg, pert) = if s.scal[k][1] == NONE {
                let mut d = dk[0];
                // the tolerance this pivot falls below, if any
                let below = (d.abs() < tol_max).then(tol).filter(|&t| d.abs() < t);
                let pert = below.is_some();
                if let Some(tol) = below {
                    // the sign its row calls for: + for a primal row, - for a multiplier row
                    d = if (s.scal[k][0] as usize) < n_primal { tol } else { -tol };
                }
                ([1.0 / d, 0.0, 0.0, 0.0], usize::from(d < 0.0), pert)
            } else {
                invert2(&dk, tol)
            };
            if !di.iter().all(|x| x.is_finite()) {
                return Err(Failure::NotFinite);
            }
            dinv[k - off] = di;
            stats.negative += neg;
            stats.perturbed += usize::from(pert);
        }
        Ok(stats)
    }
}

/// `D^-1 x` for one block.
#[inline(always)]
fn times(avx: bool, d: &B, x: [f64; 2]) -> [f64; 2] {
    let _ = avx;
    [d[0] * x[0] + d[1] * x[1], d[2] * x[0] + d[3] * x[1]]
}

avx_forms! {
    /// Forward substitution over the columns `cols` of L: `x` holds the rows from `off` on; a
    /// column's entries in rows from `cut[1]` on go into `acc` (rows from `cut[1]`) instead
    /// when the columns are one of the two split groups.
    fn forward / forward_avx / forward_body(
        avx;
        s: &Symbolic,
        lx: &[B],
        cols: std::ops::Range<usize>,
        x: &mut [[f64; 2]],
        off: usize,
        acc: &mut [[f64; 2]],
    ) {
        let c1 = s.cut[1];
        let (xp, ap) = (x.as_mut_ptr(), acc.as_mut_ptr());
        for j in cols {
            let xj = x[j - off];
            let (p0, p2) = (s.lp[j], s.lp[j + 1]);
            let p1 = if j < c1 { s.lt[j] } else { p2 };
            for k in p0..p1 {
                // SAFETY: the analysis checked that column j's rows before lt[j] lie in j's part
                // (x holds it from `off`) and those after in the later rows (acc holds them from
                // c1); k < lp[nb] = lx.len()
                unsafe {
                    let xi = &mut *xp.add(*s.li.get_unchecked(k) as usize - off);
                    let u = block_vec(avx, lx.get_unchecked(k), xj);
                    *xi = [xi[0] - u[0], xi[1] - u[1]];
                }
            }
            for k in p1..p2 {
                // SAFETY: as above
                unsafe {
                    let ai = &mut *ap.add(*s.li.get_unchecked(k) as usize - c1);
                    let u = block_vec(avx, lx.get_unchecked(k), xj);
                    *ai = [ai[0] + u[0], ai[1] + u[1]];
                }
            }
        }
    }
}

avx_forms! {
    /// Backward substitution over the columns `cols` of L^T (last first): `x` holds the rows
    /// from `off` on, `xt` the rows from `cut[1]` on (already solved) for a split group's
    /// columns.
    fn backward / backward_avx / backward_body(
        avx;
        s: &Symbolic,
        lx: &[B],
        cols: std::ops::Range<usize>,
        x: &mut [[f64; 2]],
        off: usize,
        xt: &[[f64; 2]],
    ) {
        let c1 = s.cut[1];
        for j in cols.rev() {
            let mut xj = x[j - off];
            let (p0, p2) = (s.lp[j], s.lp[j + 1]);
            let p1 = if j < c1 { s.lt[j] } else { p2 };
            // SAFETY (both): as in `forward_body`, the analysis' check of the rows' parts
            xj = unsafe { minus_lt_times(avx, xj, s, lx, p0..p1, x, off) };
            xj = unsafe { minus_lt_times(avx, xj, s, lx, p1..p2, xt, c1) };
            x[j - off] = xj;
        }
    }
}

/// `xj - sum_k L_k^T src[li[k] - base]` over the entries `ks` of one column of L, in order.
///
/// # Safety
/// Every entry's row `li[k]` lies in `[base, base + src.len())`, and `ks` in `lx`.
#[inline(always)]
unsafe fn minus_lt_times(
    avx: bool,
    mut xj: [f64; 2],
    s: &Symbolic,
    lx: &[B],
    ks: std::ops::Range<usize>,
    src: &[[f64; 2]],
    base: usize,
) -> [f64; 2] {
    for k in ks {
        // SAFETY: the caller's contract
        let u = unsafe {
            block_t_vec(
                avx,
                lx.get_unchecked(k),
                *src.get_unchecked(*s.li.get_unchecked(k) as usize - base),
            )
        };
        xj = [xj[0] - u[0], xj[1] - u[1]];
    }
    xj
}

/// `[l0 a0 + l1 a1, l2 a0 + l3 a1]`: the forward solve's block product (with AVX one product
/// of four lanes and a horizontal sum of two, the same sums in the same order).
#[inline(always)]
fn block_vec(avx: bool, l: &B, a: [f64; 2]) -> [f64; 2] {
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: the caller checked that the CPU has AVX
        return unsafe { block_vec_avx(l, a) };
    }
    let _ = avx;
    [l[0] * a[0] + l[1] * a[1], l[2] * a[0] + l[3] * a[1]]
}

/// `[l0 a0 + l2 a1, l1 a0 + l3 a1]` (the block transposed): the backward solve's product (with
/// AVX one product of four lanes and a vertical sum of two halves, in the same order).
#[inline(always)]
fn block_t_vec(avx: bool, l: &B, a: [f64; 2]) -> [f64; 2] {
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: the caller checked that the CPU has AVX
        return unsafe { block_t_vec_avx(l, a) };
    }
    let _ = avx;
    [l[0] * a[0] + l[2] * a[1], l[1] * a[0] + l[3] * a[1]]
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn block_vec_avx(l: &B, a: [f64; 2]) -> [f64; 2] {
    use std::arch::x86_64::*;
    let mut r = [0.0; 2];
    // SAFETY: l is 4 readable values, a and r 2
    unsafe {
        let a4 = _mm256_broadcast_pd(&_mm_loadu_pd(a.as_ptr()));
        let p = _mm256_mul_pd(_mm256_loadu_pd(l.as_ptr()), a4);
        _mm_storeu_pd(
            r.as_mut_ptr(),
            _mm_hadd_pd(_mm256_castpd256_pd128(p), _mm256_extractf128_pd::<1>(p)),
        );
    }
    r
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn block_t_vec_avx(l: &B, a: [f64; 2]) -> [f64; 2] {
    use std::arch::x86_64::*;
    let mut r = [0.0; 2];
    // SAFETY: l is 4 readable values, r 2
    unsafe {
        // lanes [a0 a0 | a1 a1]: products [l0 a0, l1 a0 | l2 a1, l3 a1], halves added
        let a4 = _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(_mm_set1_pd(a[0])), _mm_set1_pd(a[1]));
        let p = _mm256_mul_pd(_mm256_loadu_pd(l.as_ptr()), a4);
        _mm_storeu_pd(
            r.as_mut_ptr(),
            _mm_add_pd(_mm256_castpd256_pd128(p), _mm256_extractf128_pd::<1>(p)),
        );
    }
    r
}

/// Below this many pivot blocks a factorization is not split over two threads.
const SPLIT_MIN_BLOCKS: usize = 1000;

/// `n` zero blocks, every page of them written (so that the kernel maps them now, on this
/// thread, not at their first use).
fn touched(n: usize) -> Vec<B> {
    let mut v = vec![[0.0; 4]; n];
    // a fresh allocation may be pages the kernel has not mapped yet: one write per page
    for k in (0..n).step_by(4096 / std::mem::size_of::<B>()) {
        // SAFETY: k < n; a volatile write so that it is not dropped as a store of what calloc
        // already returned
        unsafe { std::ptr::write_volatile(v.as_mut_ptr().add(k), [0.0; 4]) };
    }
    v
}

fn inverse(p: &[usize]) -> Vec<usize> {
    let mut q = vec![0; p.len()];
    for (k, &i) in p.iter().enumerate() {
        q[i] = k;
    }
    q
}

/// Elimination tree (`parent[k] > k`, NONE at a root), column counts of L and the
/// estimated cost of factoring each row, for the symmetric pattern `ap`/`ai` (both
/// triangles, no diagonal) in the order `perm` (Liu's algorithm with path marking: the nodes
/// it visits from row k are row k's pattern).
///
/// A row's cost, in units of one block product: a fixed part (assembly, pivot), one per block
/// of its pattern and the column update it makes (as long as that column so far). Measured
/// on the KKT matrices of the shipped scenarios, the fixed parts matter as much as the
/// products (these fronts are small): with the products alone, the two halves of the paper
/// satellites' relaxation came out 2.3 : 1 in time.
fn etree(ap: &[usize], ai: &[usize], perm: &[usize], pinv: &[usize]) -> (Vec<u32>, Vec<usize>, Vec<f64>) {
    let nb = perm.len();
    let mut parent = vec![NONE; nb];
    let mut flag = vec![NONE; nb];
    let mut lnz = vec![0usize; nb];
    let mut cost = vec![0.0; nb];
    for k in 0..nb {
        flag[k] = k as u32;
        let old = perm[k];
        let mut c = 3.0;
        for &nbr in &ai[ap[old]..ap[old + 1]] {
            let mut i = pinv[nbr];
            if i >= k {
                continue;
            }
            while flag[i] != k as u32 {
                if parent[i] == NONE {
                    parent[i] = k as u32;
                }
                c += 1.0 + lnz[i] as f64;
                lnz[i] += 1;
                flag[i] = k as u32;
                i = parent[i] as usize;
            }
        }
        cost[k] = c;
    }
    (parent, lnz, cost)
}

/// What [`order_for_two`] returns: the order, its inverse, elimination tree, column counts
/// and the cut.
type Split = (Vec<usize>, Vec<usize>, Vec<u32>, Vec<usize>, [usize; 2]);

/// An order of the same blocks in three parts, `[0, cut[0])`, `[cut[0], cut[1])` and the rest,
/// with no edge between the first two: their rows can then be factored (and their columns
/// solved) on two threads, the rest after both. Built from the elimination tree of `perm`:
///
/// - two groups of whole subtrees when the tree has them (the same tree, so the same fill);
/// - else, on a tree with one long spine (the minimum degree order eliminates a banded matrix
///   from one end, as it does the relaxed problems), a cut at a spine node `s`: its subtree
///   first (in its order), then the blocks after it by minimum degree on their own graph plus
///   the separator as a clique, then the separator: the neighbours of the subtree outside it
///   (`s`'s column of L). The clique makes the order leave the separator's neighbours for
///   last; eliminated early they tie the separator to the whole front after them, and its
///   rows, factored after both parts on one thread, cost as much as a part (measured: 18% of
///   the pattern). The cut is tried where the subtree holds half the work, then, if the parts
///   differ by more than 10%, where they should cost the same at the densities measured.
///
/// Taken only when the longer of the two parts plus the rest costs at most 0.8 of the
/// factorization in `perm` (row costs of [`etree`]) and the fill grows by less than half. The order
/// does not depend on the number of threads, so neither do the results.
fn order_for_two(
    ap: &[usize],
    ai: &[usize],
    perm: &[usize],
    pinv: &[usize],
    parent: &[u32],
    lnz: &[usize],
    own: &[f64],
) -> Option<Split> {
    let nb = perm.len();
    let mut w = own.to_vec();
    for k in 0..nb {
        if parent[k] != NONE {
            w[parent[k] as usize] += w[k];
        }
    }
    let total: f64 = own.iter().sum();
    let fill: usize = lnz.iter().sum();
    // children of each node: kid[kp[j]..kp[j + 1]]
    let mut kp = vec![0usize; nb + 1];
    for &p in parent.iter().filter(|&&p| p != NONE) {
        kp[p as usize + 1] += 1;
    }
    for j in 0..nb {
        kp[j + 1] += kp[j];
    }
    let mut kid = vec![0usize; kp[nb]];
    let mut at = kp.clone();
    for k in 0..nb {
        if parent[k] != NONE {
            kid[at[parent[k] as usize]] = k;
            at[parent[k] as usize] += 1;
        }
    }
    let kids = |j: usize| &kid[kp[j]..kp[j + 1]];
    // the order's tree, counts and the work of its three parts
    let evaluate = |order: Vec<usize>, cut: [usize; 2]| {
        let pinv = inverse(&order);
        let (par, cnt, rc) = etree(ap, ai, &order, &pinv);
        let work = |r: std::ops::Range<usize>| rc[r].iter().sum::<f64>();
        let parts = [work(0..cut[0]), work(cut[0]..cut[1]), work(cut[1]..nb)];
        let ok = cnt.iter().sum::<usize>() * 2 < fill * 3 && parts[0].max(parts[1]) + parts[2] <= 0.8 * total;
        ((order, pinv, par, cnt, cut), parts, ok)
    };
    // two groups of whole subtrees: open the heaviest subtree while the two bins (filled
    // heaviest first) stay unbalanced and little work moves to the top
    let mut cand: Vec<usize> = (0..nb).filter(|&k| parent[k] == NONE).collect();
    let mut top = 0.0;
    for _ in 0..64 {
        cand.sort_unstable_by(|&a, &b| w[b].total_cmp(&w[a]));
        let mut bins = [0.0f64; 2];
        let mut bin = Vec::with_capacity(cand.len());
        for &c in &cand {
            let i = usize::from(bins[1] < bins[0]);
            bins[i] += w[c];
            bin.push(i as u8);
        }
        if bins[0].max(bins[1]) + top <= 0.6 * total {
            let mut group = vec![2u8; nb];
            for (&r, &b) in cand.iter().zip(&bin) {
                group[r] = b;
            }
            // a node below a chosen root takes its group (parents come after their children)
            for k in (0..nb).rev() {
                if group[k] == 2 && parent[k] != NONE && group[parent[k] as usize] != 2 {
                    group[k] = group[parent[k] as usize];
                }
            }
            let mut order: Vec<usize> = Vec::with_capacity(nb);
            let mut cut = [0; 2];
            for g in 0..3u8 {
                order.extend((0..nb).filter(|&k| group[k] == g).map(|k| perm[k]));
                if g < 2 {
                    cut[g as usize] = order.len();
                }
            }
            let (sp, _, ok) = evaluate(order, cut);
            return ok.then_some(sp);
        }
        if cand.is_empty() || top > 0.1 * total {
            break;
        }
        let h = cand.remove(0);
        top += own[h];
        cand.extend_from_slice(kids(h));
    }
    let root = (0..nb)
        .filter(|&k| parent[k] == NONE)
        .max_by(|&a, &b| w[a].total_cmp(&w[b]))?;
    // the order cut at the spine node whose subtree holds at most `x` of the work
    let cut_at = |x: f64| -> Option<(Vec<usize>, [usize; 2], f64)> {
        let mut s = root;
        while w[s] > x {
            s = *kids(s).iter().max_by(|&&a, &&b| w[a].total_cmp(&w[b]))?;
        }
        // the subtree of s (descendants come before s; walk down from s)
        let mut inside = vec![false; nb];
        inside[s] = true;
        for k in (0..s).rev() {
            inside[k] = parent[k] != NONE && (parent[k] as usize) <= s && inside[parent[k] as usize];
        }
        let mut sep = vec![false; nb];
        for k in (0..=s).filter(|&k| inside[k]) {
            for &nbr in &ai[ap[perm[k]]..ap[perm[k] + 1]] {
                if !inside[pinv[nbr]] {
                    sep[pinv[nbr]] = true;
                }
            }
        }
        let mut order: Vec<usize> = (0..nb).filter(|&k| inside[k]).map(|k| perm[k]).collect();
        let c0 = order.len();
        // the rest by minimum degree on its own graph plus the separator as a clique
        let rest: Vec<usize> = (0..nb).filter(|&k| !inside[k] && !sep[k]).map(|k| perm[k]).collect();
        let seps: Vec<usize> = (0..nb).filter(|&k| sep[k]).map(|k| perm[k]).collect();
        order.extend(amd_with_clique(ap, ai, &rest, &seps)?);
        let c1 = order.len();
        order.extend((0..nb).filter(|&k| sep[k]).map(|k| perm[k]));
        (c0 > 0 && c1 > c0).then_some((order, [c0, c1], w[s]))
    };
    let (order, cut, ws) = cut_at(0.5 * total)?;
    let (first, parts, ok) = evaluate(order, cut);
    // the second part's work per unit of the original order's work there
    let rho = parts[1] / (total - ws).max(1.0);
    let x = total * rho / (1.0 + rho);
    let second = if (parts[0] - parts[1]).abs() > 0.1 * parts[0].max(parts[1]) {
        cut_at(x).map(|(o, c, _)| evaluate(o, c))
    } else {
        None
    };
    let score = |p: &[f64; 3]| p[0].max(p[1]) + p[2];
    match second {
        Some((sp, p2, true)) if !ok || score(&p2) < score(&parts) => Some(sp),
        _ => ok.then_some(first),
    }
}

/// An order of the blocks `part` by minimum degree on their graph plus the separator `sep` as
/// a clique (so that it leaves the separator's neighbours for last: eliminated early they would
/// tie the separator to the whole front after them); the separator is left out of the order.
fn amd_with_clique(ap: &[usize], ai: &[usize], part: &[usize], sep: &[usize]) -> Option<Vec<usize>> {
    let nb = ap.len() - 1;
    let (nr, n) = (part.len(), part.len() + sep.len());
    let mut local = vec![NONE; nb];
    for (i, &b) in part.iter().chain(sep).enumerate() {
        local[b] = i as u32;
    }
    let mut sp = vec![0usize; n + 1];
    let mut si: Vec<usize> = Vec::new();
    for (i, &b) in part.iter().chain(sep).enumerate() {
        let from = si.len();
        si.extend(
            ai[ap[b]..ap[b + 1]]
                .iter()
                .filter(|&&x| local[x] != NONE)
                .map(|&x| local[x] as usize),
        );
        if i >= nr {
            si.extend((nr..n).filter(|&j| j != i));
            si[from..].sort_unstable();
            let mut keep = from;
            for q in from..si.len() {
                if q == from || si[q] != si[q - 1] {
                    si[keep] = si[q];
                    keep += 1;
                }
            }
            si.truncate(keep);
        }
        sp[i + 1] = si.len();
    }
    let sub = amd::order(n, &sp, &si, &amd::Control::default()).ok()?.0;
    Some(sub.into_iter().filter(|&i| i < nr).map(|i| part[i]).collect())
}

/// The connected components of a graph: each block's component (numbered in the order of
/// their lowest blocks) and each component's size.
struct Components {
    comp: Vec<u32>,
    sizes: Vec<usize>,
}

fn components(ap: &[usize], ai: &[usize]) -> Components {
    let nb = ap.len() - 1;
    let mut comp = vec![NONE; nb];
    let mut sizes: Vec<usize> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    for v in 0..nb {
        if comp[v] != NONE {
            continue;
        }
        let c = sizes.len() as u32;
        comp[v] = c;
        stack.push(v);
        let mut size = 0;
        while let Some(u) = stack.pop() {
            size += 1;
            for &x in &ai[ap[u]..ap[u + 1]] {
                if comp[x] == NONE {
                    comp[x] = c;
                    stack.push(x);
                }
            }
        }
        sizes.push(size);
    }
    Components { comp, sizes }
}

impl Components {
    /// The largest component (the first of equal ones): its lowest block and its size.
    fn largest(&self) -> (usize, usize) {
        let mut best = 0;
        for (c, &n) in self.sizes.iter().enumerate() {
            if n > self.sizes[best] {
                best = c;
            }
        }
        let first = self.comp.iter().position(|&c| c as usize == best).unwrap_or(0);
        (first, self.sizes.get(best).copied().unwrap_or(0))
    }

    /// The blocks in two groups of whole components of about equal size (the largest components
    /// first, each to the smaller group; each group in increasing block order), when the largest
    /// component holds less than 90% of them; None for a graph that is one piece (or nearly).
    fn groups(&self) -> Option<(Vec<usize>, Vec<usize>)> {
        let (nb, sizes) = (self.comp.len(), &self.sizes);
        let largest = sizes.iter().copied().max().unwrap_or(0);
        if sizes.len() < 2 || largest * 10 >= nb * 9 {
            return None;
        }
        let mut by_size: Vec<usize> = (0..sizes.len()).collect();
        by_size.sort_by_key(|&c| std::cmp::Reverse(sizes[c]));
        let mut in_b = vec![false; sizes.len()];
        let (mut na, mut nbb) = (0, 0);
        for c in by_size {
            if na <= nbb {
                na += sizes[c];
            } else {
                nbb += sizes[c];
                in_b[c] = true;
            }
        }
        let (gb, ga): (Vec<usize>, Vec<usize>) = (0..nb).partition(|&v| in_b[self.comp[v] as usize]);
        (!ga.is_empty() && !gb.is_empty()).then_some((ga, gb))
    }
}

/// Nested dissection by level sets: breadth-first levels from a pseudo-peripheral block of the
/// largest connected component (on these graphs, time runs along the levels), the middle level
/// as the separator, each side by [`amd_with_clique`]; the blocks outside that component (blocks
/// with no off-diagonal entry, say) join the smaller side. None when the largest component has
/// less than 90% of the blocks (decoupled plants: `order_for_two` packs their subtrees) or the
/// levels are too few.
fn level_set_order(ap: &[usize], ai: &[usize], comps: &Components) -> Option<(Vec<usize>, [usize; 2])> {
    let nb = ap.len() - 1;
    let mut level = vec![NONE; nb];
    let mut queue: Vec<usize> = Vec::with_capacity(nb);
    // levels from `start` over its component; returns the component's blocks (in `queue`)
    let bfs = |start: usize, level: &mut Vec<u32>, queue: &mut Vec<usize>| {
        queue.clear();
        queue.push(start);
        level[start] = 0;
        let mut head = 0;
        while head < queue.len() {
            let v = queue[head];
            head += 1;
            for &x in &ai[ap[v]..ap[v + 1]] {
                if level[x] == NONE {
                    level[x] = level[v] + 1;
                    queue.push(x);
                }
            }
        }
    };
    let (best, best_len) = comps.largest();
    if best_len * 10 < nb * 9 {
        return None;
    }
    // the largest component's farthest block from `best`, then levels from there
    bfs(best, &mut level, &mut queue);
    let far = *queue.last()?;
    level.iter_mut().for_each(|l| *l = NONE);
    bfs(far, &mut level, &mut queue);
    let depth = level[*queue.last()?] as usize;
    if depth < 8 {
        return None;
    }
    let mut count = vec![0usize; depth + 1];
    for &v in queue.iter() {
        count[level[v] as usize] += 1;
    }
    // the level at half the component
    let mut acc = 0;
    let mid = (0..=depth).find(|&l| {
        acc += count[l];
        2 * acc >= best_len
    })?;
    let side = |keep: &dyn Fn(u32) -> bool| {
        (0..nb)
            .filter(|&b| level[b] != NONE && keep(level[b]))
            .collect::<Vec<usize>>()
    };
    let (mut a, sep, mut b) = (
        side(&|l| (l as usize) < mid),
        side(&|l| l as usize == mid),
        side(&|l| l as usize > mid),
    );
    let others = (0..nb).filter(|&v| level[v] == NONE);
    if a.len() <= b.len() {
        a.extend(others);
    } else {
        b.extend(others);
    }
    if a.is_empty() || b.is_empty() {
        return None;
    }
    let (oa, ob) = crate::par::join(
        || amd_with_clique(ap, ai, &a, &sep),
        || amd_with_clique(ap, ai, &b, &sep),
    );
    let mut order = oa?;
    let c0 = order.len();
    order.extend(ob?);
    let c1 = order.len();
    order.extend(sep);
    Some((order, [c0, c1]))
}

/// The right-hand side in block order: `x[j]` = the entries of `b` at block j's one or two rows.
#[inline(always)]
fn gather(scal: &[[u32; 2]], b: &[f64], x: &mut [[f64; 2]]) {
    for (xj, sc) in x.iter_mut().zip(scal) {
        *xj = [b[sc[0] as usize], if sc[1] == NONE { 0.0 } else { b[sc[1] as usize] }];
    }
}

/// The solution back in the original order (the inverse of [`gather`]).
#[inline(always)]
fn scatter(scal: &[[u32; 2]], x: &[[f64; 2]], b: &mut [f64]) {
    for (sc, xv) in scal.iter().zip(x) {
        b[sc[0] as usize] = xv[0];
        if sc[1] != NONE {
            b[sc[1] as usize] = xv[1];
        }
    }
}

/// `z[i] -= L_ij w` for the entries `(i, L_ij)` of one column of L so far: the inner loop of
/// the factorization (most of its time). With `avx` (the caller checked the CPU) each 2x2
/// product runs in one 256-bit register; the lanes compute exactly `mul`'s sums of products in
/// its order (no fused multiply-add), so both forms give the same bits.
#[inline(always)]
fn column_update(avx: bool, z: &mut [B], off: usize, li: &[u32], lx: &[B], w: &B) {
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: the caller checked that the CPU has AVX
        unsafe { column_update_avx(z, off, li, lx, w) };
        return;
    }
    let _ = avx;
    for (&i, l) in li.iter().zip(lx) {
        let u = mul(l, w);
        let zi = &mut z[i as usize - off];
        for q in 0..4 {
            zi[q] -= u[q];
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn column_update_avx(z: &mut [B], off: usize, li: &[u32], lx: &[B], w: &B) {
    use std::arch::x86_64::*;
    // mul(l, w) = [l0 w0 + l1 w2, l0 w1 + l1 w3, l2 w0 + l3 w2, l2 w1 + l3 w3]
    //           = [l0 l0 l2 l2] * [w0 w1 w0 w1] + [l1 l1 l3 l3] * [w2 w3 w2 w3]
    let wa = _mm256_setr_pd(w[0], w[1], w[0], w[1]);
    let wb = _mm256_setr_pd(w[2], w[3], w[2], w[3]);
    for (&i, l) in li.iter().zip(lx) {
        let zi = &mut z[i as usize - off];
        // SAFETY: `l` and `zi` are [f64; 4]: 32 readable (and, for zi, writable) bytes
        unsafe {
            let lv = _mm256_loadu_pd(l.as_ptr());
            let u = _mm256_add_pd(
                _mm256_mul_pd(_mm256_permute_pd::<0b0000>(lv), wa),
                _mm256_mul_pd(_mm256_permute_pd::<0b1111>(lv), wb),
            );
            let zv = _mm256_loadu_pd(zi.as_ptr());
            _mm256_storeu_pd(zi.as_mut_ptr(), _mm256_sub_pd(zv, u));
        }
    }
}

/// Invert a symmetric 2x2 pivot block (primal row first, multiplier row second). The block is
/// taken as it is unless its determinant vanishes against its entries (|ac - b^2| below 1e-14
/// max(|ac|, b^2)); then an eigenvalue below `tol` in magnitude is moved to `tol` (the larger to
/// +tol, the smaller to -tol), the inertia (1, 1) a primal/multiplier pair has when nonsingular.
/// Returns the inverse, the number of negative eigenvalues and whether it was perturbed.
#[inline(always)]
fn invert2(d: &B, tol: impl FnOnce() -> f64) -> (B, usize, bool) {
    // inlined: returned through memory, the result cost a store-forwarding stall (12% of the
    // factorization's samples); the rare singular case stays out of line
    let (a, b, c) = (d[0], 0.5 * (d[1] + d[2]), d[3]);
    let det = a * c - b * b;
    if det.abs() > 1e-14 * (a * c).abs().max(b * b) {
        let inv = [c / det, -b / det, -b / det, a / det];
        let neg = if det < 0.0 {
            1
        } else if a + c < 0.0 {
            2
        } else {
            0
        };
        return (inv, neg, false);
    }
    invert2_singular(a, b, c, tol())
}

/// [`invert2`] for a block singular against its entries: its eigenvalues below `tol` moved.
#[cold]
#[inline(never)]
fn invert2_singular(a: f64, b: f64, c: f64, tol: f64) -> (B, usize, bool) {
    let mean = 0.5 * (a + c);
    let rad = (0.5 * (a - c)).hypot(b);
    let (mut l1, mut l2) = (mean + rad, mean - rad);
    if l1.abs() < tol {
        l1 = tol;
    }
    if l2.abs() < tol {
        l2 = -tol;
    }
    // eigenvector of l1: angle th with tan(2 th) = 2b / (a - c)
    let th = 0.5 * (2.0 * b).atan2(a - c);
    let (sn, cs) = th.sin_cos();
    let (i1, i2) = (1.0 / l1, 1.0 / l2);
    let inv = [
        cs * cs * i1 + sn * sn * i2,
        cs * sn * (i1 - i2),
        cs * sn * (i1 - i2),
        sn * sn * i1 + cs * cs * i2,
    ];
    (inv, usize::from(l1 < 0.0) + usize::from(l2 < 0.0), true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// xorshift; deterministic test data
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A banded KKT matrix of `steps` stages like Ipopt's: per stage 3 primal variables (one with
    /// a zero diagonal, one with a huge barrier term, one indefinite) and 2 constraints linking
    /// the stage to the next. Returns lower-triangle triplets, n_primal and the dense matrix.
    fn kkt(steps: usize, seed: u64) -> (Vec<u32>, Vec<u32>, Vec<f64>, usize, DMatrix<f64>) {
        let mut r = Rng(seed);
        let (np, m) = (3 * steps, 2 * (steps - 1));
        let n = np + m;
        let mut a = DMatrix::zeros(n, n);
        for k in 0..steps {
            let b = 3 * k;
            a[(b, b)] = 0.0;
            a[(b + 1, b + 1)] = 1e10 * (1.0 + r.next());
            a[(b + 2, b + 2)] = r.next() - 0.7;
            let h = r.next() - 0.5;
            a[(b + 2, b)] = h;
            a[(b, b + 2)] = h;
        }
        for k in 0..steps - 1 {
            for c in 0..2 {
                let row = np + 2 * k + c;
                // x_{k+1,c} - A x_k = 0: unit entry on the next stage, random on this one
                let cols = [
                    (3 * (k + 1) + c, 1.0),
                    (3 * k, r.next() - 0.5),
                    (3 * k + 2, r.next() - 0.5),
                ];
                for (col, v) in cols {
                    a[(row, col)] += v;
                    a[(col, row)] += v;
                }
            }
        }
        let (ri, ci, v) = lower_triplets(&a);
        (ri, ci, v, np, a)
    }

    /// The lower triangle of `a` as triplets: its nonzeros and every diagonal entry (each is in
    /// Ipopt's pattern, zero or not).
    fn lower_triplets(a: &DMatrix<f64>) -> (Vec<u32>, Vec<u32>, Vec<f64>) {
        let n = a.nrows();
        let (mut ri, mut ci, mut v) = (vec![], vec![], vec![]);
        for j in 0..n {
            for i in j..n {
                if a[(i, j)] != 0.0 || i == j {
                    ri.push(i as u32);
                    ci.push(j as u32);
                    v.push(a[(i, j)]);
                }
            }
        }
        (ri, ci, v)
    }

    /// Factor `k` with the values `v` of the dense `a` and check it against `a`: no pivot
    /// perturbed, the inertia of a dense eigendecomposition, and a solve of `rhs` whose
    /// relative residual is below `tol`.
    fn assert_solves_like_dense(k: &mut Kkt, v: &[f64], a: &DMatrix<f64>, rhs: &DVector<f64>, tol: f64, case: &str) {
        let st = k.factor(v).unwrap();
        assert_eq!(st.perturbed, 0, "{case}");
        let eig = a.clone().symmetric_eigen();
        let neg = eig.eigenvalues.iter().filter(|&&e| e < 0.0).count();
        assert_eq!(st.negative, neg, "{case}");
        let mut x = rhs.as_slice().to_vec();
        k.solve(&mut x);
        let x = DVector::from_vec(x);
        let res = (a * &x - rhs).amax() / (a.amax() * x.amax() + rhs.amax());
        assert!(res < tol, "{case}: relative residual {res}");
    }

    #[test]
    fn solves_and_counts_inertia_like_a_dense_eigendecomposition() {
        for seed in 1..=20u64 {
            let (ri, ci, v, np, a) = kkt(6 + seed as usize, seed * 7919);
            let n = a.nrows();
            let mut k = Kkt::new(n, np, ri, ci).unwrap();
            let mut rng = Rng(seed);
            let rhs = DVector::from_fn(n, |_, _| rng.next() - 0.5);
            assert_solves_like_dense(&mut k, &v, &a, &rhs, 1e-14, &format!("seed {seed}"));
        }
    }

    /// Row by row, the first multiplier row would take column a (its first coupling of the
    /// largest size) and leave the second only column c, through a coupling of 1e-11: the 2x2
    /// pivot [1 1e-11; 1e-11 0] then grows L by 1e11 and a solve's relative residual is 0.36.
    /// The bottleneck matching pairs the first row with b and the second with a instead, and
    /// the solve is exact to rounding.
    #[test]
    fn pairs_avoid_a_tiny_coupling_when_a_maximum_matching_can() {
        // primal a, b, c (0, 1, 2), multiplier rows r0 = 3: a + b, r1 = 4: a + 1e-11 c
        let (n, np) = (5, 3);
        let mut a = DMatrix::zeros(n, n);
        for (i, j, v) in [
            (0, 0, 1.0),
            (1, 1, 2.0),
            (2, 2, 3.0),
            (3, 0, 1.0),
            (3, 1, 1.0),
            (4, 0, 1.0),
            (4, 2, 1e-11),
        ] {
            a[(i, j)] = v;
            a[(j, i)] = v;
        }
        let (ri, ci, v) = lower_triplets(&a);
        let mut k = Kkt::new(n, np, ri, ci).unwrap();
        assert_eq!(k.pairs(&v), vec![4, 3, NONE]);
        let rhs = DVector::from_vec(vec![1.0, -2.0, 0.5, 3.0, -1.0]);
        assert_solves_like_dense(&mut k, &v, &a, &rhs, 1e-15, "tiny coupling");
    }

    /// Two multiplier rows that share their only column: a maximum matching pairs one of them
    /// and leaves the other alone at every level (it becomes a 1x1 block), and the rows
    /// with a partner of their own still get it.
    #[test]
    fn a_row_without_a_partner_stays_unmatched_and_the_others_are_paired() {
        // primal a, b (0, 1); multiplier rows 2: a, 3: a, 4: b (tiny, but its only partner)
        let (ri, ci) = (vec![0, 1, 2, 3, 4, 2, 3, 4], vec![0, 1, 2, 3, 4, 0, 0, 1]);
        let v = vec![1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1e-9];
        let k = Kkt::new(5, 2, ri, ci).unwrap();
        let mate = k.pairs(&v);
        assert!(mate[0] == 2 || mate[0] == 3, "{mate:?}");
        assert_eq!(mate[1], 4);
    }

    /// The AVX and the portable forms of the factorization and the solve give the same bits
    /// (the pipeline's outputs must not depend on the CPU it runs on).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn avx_and_portable_forms_agree_bit_for_bit() {
        if !has_avx() {
            return;
        }
        for seed in [1, 5, 11] {
            let (ri, ci, v, np, a) = kkt(12, seed);
            let mut p = Kkt::new(a.nrows(), np, ri.clone(), ci.clone()).unwrap();
            let mut q = Kkt::new(a.nrows(), np, ri, ci).unwrap();
            p.sym = Some(p.analyse(&v).0);
            q.sym = Some(q.analyse(&v).0);
            let vmax = max_abs_finite(&v).unwrap();
            let sp = p.numeric(&v, vmax, false).unwrap();
            let sq = q.numeric(&v, vmax, true).unwrap();
            assert_eq!(sp, sq);
            let bits = |k: &Kkt| {
                k.lx.iter()
                    .chain(&k.dinv)
                    .flatten()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&p), bits(&q), "seed {seed}: factors differ");
            let mut xp: Vec<f64> = (0..a.nrows()).map(|i| (i as f64 * 0.37).sin()).collect();
            let mut xq = xp.clone();
            p.solve_with(&mut xp, false);
            q.solve_with(&mut xq, true);
            assert!(
                xp.iter().zip(&xq).all(|(x, y)| x.to_bits() == y.to_bits()),
                "seed {seed}: solves differ"
            );
        }
    }

    /// `a x` for lower-triangle triplets (each off-diagonal entry applies twice).
    fn sym_mul(ri: &[u32], ci: &[u32], v: &[f64], x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; x.len()];
        for ((&i, &j), &a) in ri.iter().zip(ci).zip(v) {
            let (i, j) = (i as usize, j as usize);
            y[i] += a * x[j];
            if i != j {
                y[j] += a * x[i];
            }
        }
        y
    }

    /// Two such chains side by side (block-diagonal): the tree has two subtrees.
    fn two_chains(steps: usize, seed: u64) -> (Vec<u32>, Vec<u32>, Vec<f64>, usize, usize) {
        let (r1, c1, v1, np1, a1) = kkt(steps, seed);
        let (r2, c2, v2, np2, a2) = kkt(steps, seed + 1);
        let (n1, m1, n2) = (a1.nrows(), a1.nrows() - np1, a2.nrows());
        // primal rows of both first, then the multiplier rows of both
        let map1 = |i: u32| if (i as usize) < np1 { i } else { i + np2 as u32 };
        let map2 = |i: u32| {
            if (i as usize) < np2 {
                i + np1 as u32
            } else {
                i + (np1 + m1) as u32
            }
        };
        let (mut ri, mut ci, mut v) = (vec![], vec![], vec![]);
        for ((&i, &j), &x) in r1.iter().zip(&c1).zip(&v1) {
            ri.push(map1(i));
            ci.push(map1(j));
            v.push(x);
        }
        for ((&i, &j), &x) in r2.iter().zip(&c2).zip(&v2) {
            ri.push(map2(i));
            ci.push(map2(j));
            v.push(x);
        }
        (ri, ci, v, np1 + np2, n1 + n2)
    }

    /// Long horizons are cut in two (a spine cut for one chain, two subtrees for two): the same
    /// inertia as the order in one part, a small residual, and the same bits whichever thread
    /// runs which half, with and without AVX.
    #[test]
    fn decoupled_pieces_go_whole_into_two_groups_of_about_equal_size() {
        // paths of 5, 4, 3 and 2 blocks, and one block alone; as a symmetric graph
        let pieces: [&[usize]; 5] = [&[0, 1, 2, 3, 4], &[5, 6, 7, 8], &[9, 10, 11], &[12, 13], &[14]];
        let mut adj = vec![vec![]; 15];
        for p in pieces {
            for w in p.windows(2) {
                adj[w[0]].push(w[1]);
                adj[w[1]].push(w[0]);
            }
        }
        let mut ap = vec![0];
        let mut ai = vec![];
        for a in &mut adj {
            a.sort_unstable();
            ai.extend(a.iter().copied());
            ap.push(ai.len());
        }
        let (ga, gb) = components(&ap, &ai).groups().expect("five pieces");
        // largest first, each to the smaller group: 5 | 4, 3 -> 5 + 2 + 1 = 8 against 4 + 3 = 7
        assert_eq!(ga, vec![0, 1, 2, 3, 4, 12, 13, 14]);
        assert_eq!(gb, vec![5, 6, 7, 8, 9, 10, 11]);
        // one piece (or 90% in one): no groups
        let (ap1, ai1): (Vec<usize>, Vec<usize>) = (vec![0, 1, 3, 5, 7, 8], vec![1, 0, 2, 1, 3, 2, 4, 3]);
        assert!(components(&ap1, &ai1).groups().is_none());
    }

    #[test]
    fn a_horizon_cut_in_two_factors_and_solves_like_one_part() {
        let chain = || {
            let (ri, ci, v, np, a) = kkt(700, 17);
            (ri, ci, v, np, a.nrows())
        };
        // (the chain by level sets, the chain by the spine cut, two chains by their subtrees; on
        // this chain the level sets lose to the spine, 4195 against 3496 blocks, so they are
        // forced)
        let cases = [
            (chain(), Some(true)),
            (chain(), Some(false)),
            (two_chains(400, 29), None),
        ];
        for (case, ((ri, ci, v, np, n), level_sets)) in cases.into_iter().enumerate() {
            let mut one = Kkt::new(n, np, ri.clone(), ci.clone()).unwrap();
            one.split = false;
            let s1 = one.factor(&v).unwrap();
            let mut two = Kkt::new(n, np, ri.clone(), ci.clone()).unwrap();
            two.level_sets = level_sets;
            let s2 = two.factor(&v).unwrap();
            let cut = two.sym.as_ref().unwrap().cut;
            assert!(cut[0] > 0 && cut[1] > cut[0], "case {case}: no cut ({cut:?})");
            assert_eq!(
                two.sym.as_ref().unwrap().by_level_sets,
                case == 0,
                "case {case}: which cut"
            );
            assert_eq!(s1.negative, s2.negative, "case {case}");
            // each block's scale (its largest entry, which sets its pivot tolerance) is the
            // same in both orders: the largest |value| among the triplets in its rows
            let scales = |k: &Kkt| {
                let s = k.sym.as_ref().unwrap();
                let mut m: Vec<(u32, u64)> = (0..s.nb)
                    .map(|b| (s.scal[b][0], block_scale(s, &v, b).to_bits()))
                    .collect();
                m.sort_unstable();
                m
            };
            let brute: Vec<(u32, u64)> = {
                let s = two.sym.as_ref().unwrap();
                let mut m: Vec<(u32, u64)> = (0..s.nb)
                    .map(|b| {
                        let rows = s.scal[b];
                        let mine = |r: u32| rows.contains(&r);
                        let big = ri
                            .iter()
                            .zip(&ci)
                            .zip(&v)
                            .filter(|((r, c), _)| mine(**r) || mine(**c))
                            .fold(0.0f64, |a, (_, x)| a.max(x.abs()));
                        (rows[0], big.to_bits())
                    })
                    .collect();
                m.sort_unstable();
                m
            };
            assert!(scales(&one) == brute, "case {case}: block scales (one part) wrong");
            assert!(scales(&two) == brute, "case {case}: block scales (split) wrong");
            assert_eq!((s1.perturbed, s2.perturbed), (0, 0), "case {case}");
            let rhs: Vec<f64> = (0..n).map(|i| (i as f64 * 0.61).cos()).collect();
            let mut x = rhs.clone();
            two.solve(&mut x);
            let ax = sym_mul(&ri, &ci, &v, &x);
            let scale = v.iter().fold(0.0f64, |m, a| m.max(a.abs())) * x.iter().fold(0.0f64, |m, a| m.max(a.abs()));
            let res = ax.iter().zip(&rhs).fold(0.0f64, |m, (a, b)| m.max((a - b).abs())) / scale;
            assert!(res < 1e-14, "case {case}: relative residual {res}");
            let bits = |k: &Kkt, x: &[f64]| {
                k.lx.iter()
                    .chain(&k.dinv)
                    .flatten()
                    .chain(x)
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            };
            let reference = bits(&two, &x);
            for (threads, avx) in [(false, false), (false, true), (true, false)] {
                if avx && !has_avx() {
                    continue;
                }
                crate::par::enable(threads);
                let mut k = Kkt::new(n, np, ri.clone(), ci.clone()).unwrap();
                k.level_sets = level_sets;
                k.sym = Some(k.analyse(&v).0);
                k.numeric(&v, max_abs_finite(&v).unwrap(), avx).unwrap();
                let mut y = rhs.clone();
                k.solve_with(&mut y, avx);
                crate::par::enable(true);
                assert!(
                    bits(&k, &y) == reference,
                    "case {case}: threads {threads} avx {avx} differ"
                );
            }
        }
    }

    #[test]
    fn refactoring_with_new_values_reuses_the_layout() {
        let (ri, ci, v, np, a) = kkt(9, 3);
        let mut k = Kkt::new(a.nrows(), np, ri, ci).unwrap();
        k.factor(&v).unwrap();
        // shift the primal block: more positive curvature, fewer negative eigenvalues
        let (ri2, ci2, v2, ..) = kkt(9, 3);
        let shifted: Vec<f64> = v2
            .iter()
            .zip(ri2.iter().zip(&ci2))
            .map(|(x, (i, j))| if i == j && (*i as usize) < np { x + 10.0 } else { *x })
            .collect();
        let st = k.factor(&shifted).unwrap();
        let mut b = a.clone();
        for i in 0..np {
            b[(i, i)] += 10.0;
        }
        let neg = b
            .clone()
            .symmetric_eigen()
            .eigenvalues
            .iter()
            .filter(|&&e| e < 0.0)
            .count();
        assert_eq!(st.negative, neg);
        let mut x = vec![1.0; b.nrows()];
        k.solve(&mut x);
        let x = DVector::from_vec(x);
        let res = (&b * &x - DVector::from_element(b.nrows(), 1.0)).amax() / (b.amax() * x.amax() + 1.0);
        assert!(res < 1e-14, "relative residual {res}");
    }

    #[test]
    fn a_zero_pivot_is_perturbed_and_counted_and_bad_input_is_refused() {
        // [0 0; 0 0] with one multiplier: singular, both pivots perturbed to the expected signs
        let mut k = Kkt::new(2, 1, vec![0, 1], vec![0, 1]).unwrap();
        let st = k.factor(&[0.0, 0.0]).unwrap();
        assert_eq!((st.perturbed, st.negative), (2, 1));
        assert_eq!(k.factor(&[f64::NAN, 0.0]), Err(Failure::NotFinite));
        assert_eq!(k.factor(&[0.0, f64::INFINITY]), Err(Failure::NotFinite));
        assert!(Kkt::new(2, 1, vec![2], vec![0]).is_err());
        // a pivot's tolerance comes from its own rows' entries, not from the largest entry of
        // the matrix: 1e-22 alone in its rows stands (1e-22 < 1e-12 * 1e3, the bound looked at
        // first)
        let mut k = Kkt::new(2, 2, vec![0, 1], vec![0, 1]).unwrap();
        let st = k.factor(&[1e-22, 1e3]).unwrap();
        assert_eq!((st.perturbed, st.negative), (0, 0));
        let mut x = vec![1e-22, 1e3];
        k.solve(&mut x);
        assert_eq!(x, vec![1.0, 1.0]);
    }
}
