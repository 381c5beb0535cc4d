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
//! 1. every multiplier row is paired with a primal column of its Jacobian row (a maximum
//!    matching that prefers the largest |J_ij|), and the pair becomes one 2x2 block; a 2x2 pivot
//!    `[a b; b c]` with `b = J_ij != 0` is nonsingular whatever `a` and `c` are;
//! 2. the blocks (pairs and remaining singletons) are ordered by approximate minimum degree on the
//!    compressed graph (the `amd` crate);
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
    /// workspaces kept between calls (Ipopt factors and solves the same pattern many times)
    work: Work,
}

#[derive(Default)]
struct Work {
    lnz: Vec<usize>,
    z: Vec<B>,
    scale: Vec<f64>,
    x: Vec<[f64; 2]>,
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
        if !vals.iter().all(|v| v.is_finite()) {
            return Err(Failure::NotFinite);
        }
        if self.sym.is_none() {
            self.sym = Some(self.analyse(vals));
            // the assembly lists hold all the numeric phase needs from the pattern
            self.rows = Vec::new();
            self.cols = Vec::new();
        }
        self.numeric(vals)
    }

    /// Pair multiplier rows with primal columns (maximum matching, largest |value| first).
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
        for ((&r, &c), &v) in self.rows.iter().zip(&self.cols).zip(vals) {
            let (hi, lo) = (r.max(c) as usize, r.min(c) as usize);
            if hi >= np && lo < np {
                cand[fill[hi - np]] = (lo as u32, v.abs());
                fill[hi - np] += 1;
            }
        }
        for d in 0..n - np {
            cand[cnt[d]..cnt[d + 1]].sort_unstable_by(|a, b| b.1.total_cmp(&a.1));
        }
        // mate[primal] = multiplier row (absolute index) or NONE
        let mut mate = vec![NONE; np];
        let mut mate_d = vec![NONE; n - np];
        for d in 0..n - np {
            if let Some(&(c, _)) = cand[cnt[d]..cnt[d + 1]]
                .iter()
                .find(|&&(c, v)| v > 0.0 && mate[c as usize] == NONE)
            {
                mate[c as usize] = (np + d) as u32;
                mate_d[d] = c;
            }
        }
        // augmenting paths for the rows greedy left unmatched (iterative depth-first search)
        let mut seen = vec![usize::MAX; np];
        for d0 in 0..n - np {
            if mate_d[d0] != NONE {
                continue;
            }
            // stack of (multiplier row, next candidate index)
            let mut stack: Vec<(usize, usize)> = vec![(d0, cnt[d0])];
            let mut via: Vec<u32> = Vec::new();
            let mut found = false;
            while let Some(&mut (d, ref mut k)) = stack.last_mut() {
                if *k == cnt[d + 1] {
                    stack.pop();
                    via.pop();
                    continue;
                }
                let (c, v) = cand[*k];
                *k += 1;
                if v == 0.0 || seen[c as usize] == d0 {
                    continue;
                }
                seen[c as usize] = d0;
                via.push(c);
                let owner = mate[c as usize];
                if owner == NONE {
                    found = true;
                    break;
                }
                let od = owner as usize - np;
                stack.push((od, cnt[od]));
            }
            if found {
                // flip the path: stack[i].0 takes via[i]
                for (&(d, _), &c) in stack.iter().zip(&via) {
                    mate[c as usize] = (np + d) as u32;
                    mate_d[d] = c;
                }
            }
        }
        mate
    }

    #[inline(never)]
    fn analyse(&self, vals: &[f64]) -> Symbolic {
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
        let (perm, pinv) = match amd::order(nb, &ap, &ai, &amd::Control::default()) {
            Ok((p, pi, _)) => (p, pi),
            Err(_) => ((0..nb).collect(), (0..nb).collect()),
        };
        // elimination tree and column counts (Liu's algorithm over the block pattern)
        let mut parent = vec![NONE; nb];
        let mut flag = vec![NONE; nb];
        let mut lnz = vec![0usize; nb];
        for k in 0..nb {
            flag[k] = k as u32;
            let old = perm[k];
            for &nbr in &ai[ap[old]..ap[old + 1]] {
                let mut i = pinv[nbr];
                if i >= k {
                    continue;
                }
                while flag[i] != k as u32 {
                    if parent[i] == NONE {
                        parent[i] = k as u32;
                    }
                    lnz[i] += 1;
                    flag[i] = k as u32;
                    i = parent[i] as usize;
                }
            }
        }
        let mut lp = vec![0usize; nb + 1];
        for k in 0..nb {
            lp[k + 1] = lp[k] + lnz[k];
        }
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
        Symbolic {
            nb,
            scal,
            lp,
            li,
            rp,
            rj,
            asm_p,
            asm,
        }
    }

    #[inline(never)]
    fn numeric(&mut self, vals: &[f64]) -> Result<Stats, Failure> {
        #[cfg(target_arch = "x86_64")]
        if has_avx() {
            // SAFETY: the CPU has AVX
            return unsafe { self.numeric_avx(vals) };
        }
        self.numeric_body(vals, false)
    }

    /// [`Kkt::numeric`] compiled for AVX (the block products of `column_update` in 256-bit
    /// registers).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn numeric_avx(&mut self, vals: &[f64]) -> Result<Stats, Failure> {
        self.numeric_body(vals, true)
    }

    #[inline(always)]
    fn numeric_body(&mut self, vals: &[f64], avx: bool) -> Result<Stats, Failure> {
        let s = self.sym.as_ref().expect("analysed");
        let nb = s.nb;
        let w = &mut self.work;
        // scale of each block row: largest |value| among its entries
        w.scale.clear();
        w.scale.resize(nb, 0.0);
        let scale = &mut w.scale;
        // (values are finite here: plain comparisons, not f64::max and its NaN rules)
        for e in 0..nb {
            let mut se = scale[e];
            for a in &s.asm[s.asm_p[e]..s.asm_p[e + 1]] {
                let v = vals[a.t as usize].abs();
                if v > se {
                    se = v;
                }
                let sj = &mut scale[a.j as usize];
                if v > *sj {
                    *sj = v;
                }
            }
            scale[e] = scale[e].max(se);
        }
        let nl = s.lp[nb];
        self.lx.resize(nl, [0.0; 4]);
        self.dinv.resize(nb, [0.0; 4]);
        w.lnz.clear();
        w.lnz.resize(nb, 0);
        w.z.resize(nb, [0.0; 4]);
        let (lnz, z) = (&mut w.lnz, &mut w.z);
        let mut stats = Stats {
            l_blocks: nl,
            ..Stats::default()
        };
        for k in 0..nb {
            let row = &s.rj[s.rp[k]..s.rp[k + 1]];
            for &j in row {
                z[j as usize] = [0.0; 4];
            }
            let mut dk: B = [0.0; 4];
            for a in &s.asm[s.asm_p[k]..s.asm_p[k + 1]] {
                let v = vals[a.t as usize];
                let j = a.j as usize;
                if j == k {
                    dk[a.pos as usize] += v;
                    if a.sym {
                        let p = a.pos as usize;
                        dk[(p % 2) * 2 + p / 2] += v;
                    }
                } else {
                    z[j][a.pos as usize] += v;
                }
            }
            for &j in row {
                let j = j as usize;
                let w = z[j];
                let (p0, p1) = (s.lp[j], s.lp[j] + lnz[j]);
                column_update(avx, z, &s.li[p0..p1], &self.lx[p0..p1], &w);
                let lkj = transpose(&mul(&self.dinv[j], &w));
                let u = mul(&lkj, &w);
                for q in 0..4 {
                    dk[q] -= u[q];
                }
                self.lx[p1] = lkj;
                lnz[j] += 1;
            }
            let tol = 1e-12 * if scale[k] > 0.0 { scale[k] } else { 1.0 };
            let (dinv, neg, pert) = if s.scal[k][1] == NONE {
                let mut d = dk[0];
                let pert = d.abs() < tol;
                if pert {
                    // the sign its row calls for: + for a primal row, - for a multiplier row
                    d = if (s.scal[k][0] as usize) < self.n_primal {
                        tol
                    } else {
                        -tol
                    };
                }
                ([1.0 / d, 0.0, 0.0, 0.0], usize::from(d < 0.0), pert)
            } else {
                invert2(&dk, tol)
            };
            if !dinv.iter().all(|x| x.is_finite()) {
                return Err(Failure::NotFinite);
            }
            self.dinv[k] = dinv;
            stats.negative += neg;
            stats.perturbed += usize::from(pert);
        }
        Ok(stats)
    }

    /// Solve `A x = b` in place with the last factorization.
    pub fn solve(&mut self, b: &mut [f64]) {
        #[cfg(target_arch = "x86_64")]
        if has_avx() {
            // SAFETY: the CPU has AVX
            return unsafe { self.solve_avx(b) };
        }
        self.solve_body(b)
    }

    /// [`Kkt::solve`] in 256-bit registers: each 2x2 block times a 2-vector is one product of
    /// four lanes and one horizontal (forward, D) or vertical (backward) sum of two, the same
    /// products summed in the same order as [`Kkt::solve_body`] (no fused multiply-add), so
    /// both give the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn solve_avx(&mut self, b: &mut [f64]) {
        use std::arch::x86_64::*;
        let Some(s) = self.sym.as_ref() else { return };
        let nb = s.nb;
        let x = &mut self.work.x;
        gather(&s.scal, b, x);
        // every row index of L is a block index below nb: the analysis builds `li` from them
        debug_assert!(s.li.iter().all(|&i| (i as usize) < nb));
        let xp = x.as_mut_ptr() as *mut f64;
        for j in 0..nb {
            // SAFETY: j < nb = x.len(); the entries' rows i < nb (the analysis' invariant above)
            unsafe {
                let xj = _mm256_broadcast_pd(&*(xp.add(2 * j) as *const __m128d));
                for k in s.lp[j]..s.lp[j + 1] {
                    let i = *s.li.get_unchecked(k) as usize;
                    let xi = xp.add(2 * i);
                    _mm_storeu_pd(
                        xi,
                        _mm_sub_pd(_mm_loadu_pd(xi), block_times(self.lx.get_unchecked(k), xj)),
                    );
                }
            }
        }
        for j in 0..nb {
            // SAFETY: j < nb
            unsafe {
                let xj = _mm256_broadcast_pd(&*(xp.add(2 * j) as *const __m128d));
                _mm_storeu_pd(xp.add(2 * j), block_times(&self.dinv[j], xj));
            }
        }
        for j in (0..nb).rev() {
            // SAFETY: as in the forward pass
            unsafe {
                let mut xj = _mm_loadu_pd(xp.add(2 * j));
                for k in s.lp[j]..s.lp[j + 1] {
                    let i = *s.li.get_unchecked(k) as usize;
                    let xi = xp.add(2 * i);
                    // [l0 xi0 + l2 xi1, l1 xi0 + l3 xi1]: lanes [xi0 xi0 | xi1 xi1], halves added
                    let a =
                        _mm256_insertf128_pd::<1>(_mm256_castpd128_pd256(_mm_set1_pd(*xi)), _mm_set1_pd(*xi.add(1)));
                    let p = _mm256_mul_pd(_mm256_loadu_pd(self.lx.get_unchecked(k).as_ptr()), a);
                    xj = _mm_sub_pd(xj, _mm_add_pd(_mm256_castpd256_pd128(p), _mm256_extractf128_pd::<1>(p)));
                }
                _mm_storeu_pd(xp.add(2 * j), xj);
            }
        }
        scatter(&s.scal, x, b);
    }

    #[inline(always)]
    fn solve_body(&mut self, b: &mut [f64]) {
        let Some(s) = self.sym.as_ref() else { return };
        let nb = s.nb;
        let x = &mut self.work.x;
        gather(&s.scal, b, x);
        let col = |j: usize| s.li[s.lp[j]..s.lp[j + 1]].iter().zip(&self.lx[s.lp[j]..s.lp[j + 1]]);
        for j in 0..nb {
            let xj = x[j];
            for (&i, l) in col(j) {
                let xi = &mut x[i as usize];
                xi[0] -= l[0] * xj[0] + l[1] * xj[1];
                xi[1] -= l[2] * xj[0] + l[3] * xj[1];
            }
        }
        for j in 0..nb {
            let (di, xj) = (&self.dinv[j], x[j]);
            x[j] = [di[0] * xj[0] + di[1] * xj[1], di[2] * xj[0] + di[3] * xj[1]];
        }
        for j in (0..nb).rev() {
            let mut xj = x[j];
            for (&i, l) in col(j) {
                let xi = x[i as usize];
                xj[0] -= l[0] * xi[0] + l[2] * xi[1];
                xj[1] -= l[1] * xi[0] + l[3] * xi[1];
            }
            x[j] = xj;
        }
        scatter(&s.scal, x, b);
    }
}

/// The right-hand side in block order: `x[j]` = the entries of `b` at block j's one or two rows.
#[inline(always)]
fn gather(scal: &[[u32; 2]], b: &[f64], x: &mut Vec<[f64; 2]>) {
    x.clear();
    x.extend(
        scal.iter()
            .map(|sc| [b[sc[0] as usize], if sc[1] == NONE { 0.0 } else { b[sc[1] as usize] }]),
    );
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
fn column_update(avx: bool, z: &mut [B], li: &[u32], lx: &[B], w: &B) {
    #[cfg(target_arch = "x86_64")]
    if avx {
        // SAFETY: the caller checked that the CPU has AVX
        unsafe { column_update_avx(z, li, lx, w) };
        return;
    }
    let _ = avx;
    for (&i, l) in li.iter().zip(lx) {
        let u = mul(l, w);
        let zi = &mut z[i as usize];
        for q in 0..4 {
            zi[q] -= u[q];
        }
    }
}

/// `[l0 a0 + l1 a1, l2 a0 + l3 a1]` for the block `l` and the pair `a` (in both halves of
/// `a4`): the forward solve's and the D solve's block product, summed as `solve_body` sums it.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn block_times(l: &B, a4: std::arch::x86_64::__m256d) -> std::arch::x86_64::__m128d {
    use std::arch::x86_64::*;
    // SAFETY: l is 4 readable values
    let p = _mm256_mul_pd(unsafe { _mm256_loadu_pd(l.as_ptr()) }, a4);
    _mm_hadd_pd(_mm256_castpd256_pd128(p), _mm256_extractf128_pd::<1>(p))
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn column_update_avx(z: &mut [B], li: &[u32], lx: &[B], w: &B) {
    use std::arch::x86_64::*;
    // mul(l, w) = [l0 w0 + l1 w2, l0 w1 + l1 w3, l2 w0 + l3 w2, l2 w1 + l3 w3]
    //           = [l0 l0 l2 l2] * [w0 w1 w0 w1] + [l1 l1 l3 l3] * [w2 w3 w2 w3]
    let wa = _mm256_setr_pd(w[0], w[1], w[0], w[1]);
    let wb = _mm256_setr_pd(w[2], w[3], w[2], w[3]);
    for (&i, l) in li.iter().zip(lx) {
        let zi = &mut z[i as usize];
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
fn invert2(d: &B, tol: f64) -> (B, usize, bool) {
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
        let (mut ri, mut ci, mut v) = (vec![], vec![], vec![]);
        for j in 0..n {
            for i in j..n {
                // every diagonal entry is in Ipopt's pattern, zero or not
                if a[(i, j)] != 0.0 || i == j {
                    ri.push(i as u32);
                    ci.push(j as u32);
                    v.push(a[(i, j)]);
                }
            }
        }
        (ri, ci, v, np, a)
    }

    #[test]
    fn solves_and_counts_inertia_like_a_dense_eigendecomposition() {
        for seed in 1..=20u64 {
            let (ri, ci, v, np, a) = kkt(6 + seed as usize, seed * 7919);
            let n = a.nrows();
            let mut k = Kkt::new(n, np, ri, ci).unwrap();
            let st = k.factor(&v).unwrap();
            assert_eq!(st.perturbed, 0, "seed {seed}");
            let eig = a.clone().symmetric_eigen();
            let neg = eig.eigenvalues.iter().filter(|&&e| e < 0.0).count();
            assert_eq!(st.negative, neg, "seed {seed}");
            let mut rng = Rng(seed);
            let rhs = DVector::from_fn(n, |_, _| rng.next() - 0.5);
            let mut x = rhs.as_slice().to_vec();
            k.solve(&mut x);
            let x = DVector::from_vec(x);
            let res = (&a * &x - &rhs).amax() / (a.amax() * x.amax() + rhs.amax());
            assert!(res < 1e-14, "seed {seed}: relative residual {res}");
        }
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
            p.sym = Some(p.analyse(&v));
            q.sym = Some(q.analyse(&v));
            let sp = p.numeric_body(&v, false).unwrap();
            // SAFETY: has_avx() above
            let sq = unsafe { q.numeric_avx(&v) }.unwrap();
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
            p.solve_body(&mut xp);
            // SAFETY: as above
            unsafe { q.solve_avx(&mut xq) };
            assert!(
                xp.iter().zip(&xq).all(|(x, y)| x.to_bits() == y.to_bits()),
                "seed {seed}: solves differ"
            );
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
        assert!(Kkt::new(2, 1, vec![2], vec![0]).is_err());
    }
}
