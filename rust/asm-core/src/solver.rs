//! Linear algebra of the contact matrix $N = S S^\top$ on faer: assembly, sparse Cholesky and
//! the solver policies.
//!
//! A pattern (the contacts of one network) is analysed symbolically (AMD ordering, elimination
//! tree) once, when it is first factorised, and the analysis is reused for every numeric
//! factorisation on that pattern. [`Factors`] keeps a few recent patterns and decides, by its
//! [`SolverPolicy`], when to factorise and when to iterate with an older factor.

use std::sync::Mutex;

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::{LltParams, LltRegularization};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymbolicCholeskyRaw, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side, Spec};

/// Pivots of $N$ (whose diagonal is 2) below this are treated as redundant constraints.
pub const PIVOT_EPSILON: f64 = 1e-14;
/// Value given to a redundant pivot: large, so that the redundant contact decouples and
/// carries (almost) no force, which is how a singular $N$ is solved (see `NMatrix::factorize`).
pub const PIVOT_DELTA: f64 = 1e14;

/// How the engine solves with $N$.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SolverPolicy {
    /// The baseline: a new symbolic analysis and numeric factorisation every time the matrix
    /// changes (new positions, new contact set).
    Refactor,
    /// Symbolic analysis reused per pattern; a numeric factorisation every time the matrix
    /// changes.
    Reuse,
    /// Conjugate gradients on the current matrix, preconditioned by the most recent factor
    /// (from earlier positions, possibly of another contact set); a new factor once a solve
    /// costs more than the mean solve since the last factorisation (that factorisation
    /// included), or when PCG does not converge in [`PCG_MAX_ITER`] iterations.
    #[default]
    Pcg,
}

impl SolverPolicy {
    /// The policy's name, as the Python API and scenes spell it.
    pub fn name(self) -> &'static str {
        match self {
            SolverPolicy::Refactor => "refactor",
            SolverPolicy::Reuse => "reuse",
            SolverPolicy::Pcg => "pcg",
        }
    }

    /// Every policy, baseline first.
    pub const ALL: [SolverPolicy; 3] = [SolverPolicy::Refactor, SolverPolicy::Reuse, SolverPolicy::Pcg];

    /// The policy of that name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.name() == name)
    }
}

/// PCG stops when the residual is below this times the right-hand side (2-norms). The force
/// solves check the true residual afterwards and iterate on it, so this bounds the work per
/// iteration, not the accuracy of the result.
pub const PCG_TOL: f64 = 1e-12;
/// PCG iterations after which a solve gives up and factorises.
pub const PCG_MAX_ITER: usize = 40;

/// Work counters of the linear algebra.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SolveCounts {
    /// Symbolic analyses.
    pub symbolic: u64,
    /// Numeric factorisations.
    pub numeric: u64,
    /// Pairs of triangular solves with a factor (direct solves and PCG preconditioning).
    pub solves: u64,
    /// PCG iterations.
    pub pcg_iterations: u64,
}

/// One entry of the lower triangle of $N$: `sign * n[a] . n[b]` (diagonal: `a == b`, value 2).
#[derive(Clone, Copy, Debug)]
struct Fill {
    a: u32,
    b: u32,
    sign: f64,
}

/// $N + \rho I$ on one contact pattern: its values at one geometry and mask, and a Cholesky
/// factor of the values it last factorised (which may be older than the values).
pub struct NMatrix {
    pairs: Vec<(u32, u32)>,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    fill: Vec<Fill>,
    values: Vec<f64>,
    shift: f64,
    active: Vec<bool>,
    symbolic: Option<SymbolicCholesky<usize>>,
    l_values: Vec<f64>,
    /// Scratch of the factorisation and solves (a lock only so that the matrix is `Sync`).
    buffer: Mutex<MemBuffer>,
    /// The mask the factor was computed with; `None` before the first factorisation.
    factor_mask: Option<Vec<bool>>,
    /// Whether the factor is of the current values.
    current: bool,
}

impl NMatrix {
    /// The pattern of $N$ for the contacts `pairs` (particle indices `(i, k)`); no analysis yet.
    pub fn new(pairs: &[(u32, u32)], n_particles: usize) -> Self {
        let m = pairs.len();
        // incidence: for each particle, the contacts touching it with their sign in S
        let mut inc: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n_particles];
        for (c, &(i, k)) in pairs.iter().enumerate() {
            inc[i as usize].push((c as u32, -1.0));
            inc[k as usize].push((c as u32, 1.0));
        }
        // (col, row, fill) with row >= col; the diagonal comes first in its column
        let mut trip: Vec<(u32, u32, f64)> = Vec::with_capacity(m * 8);
        for c in 0..m as u32 {
            trip.push((c, c, 1.0));
        }
        for list in &inc {
            for (x, &(c1, s1)) in list.iter().enumerate() {
                for &(c2, s2) in &list[x + 1..] {
                    let (col, row) = if c1 < c2 { (c1, c2) } else { (c2, c1) };
                    trip.push((col, row, s1 * s2));
                }
            }
        }
        trip.sort_unstable_by_key(|t| (t.0, t.1));
        let mut col_ptr = vec![0usize; m + 1];
        let mut row_idx = Vec::with_capacity(trip.len());
        let mut fill = Vec::with_capacity(trip.len());
        for &(col, row, sign) in &trip {
            col_ptr[col as usize + 1] += 1;
            row_idx.push(row as usize);
            fill.push(Fill { a: col, b: row, sign });
        }
        for j in 0..m {
            col_ptr[j + 1] += col_ptr[j];
        }
        NMatrix {
            pairs: pairs.to_vec(),
            col_ptr,
            row_idx,
            values: vec![0.0; fill.len()],
            fill,
            shift: 0.0,
            active: vec![false; m],
            symbolic: None,
            l_values: Vec::new(),
            buffer: Mutex::new(MemBuffer::new(StackReq::empty())),
            factor_mask: None,
            current: false,
        }
    }

    fn pattern(&self) -> SymbolicSparseColMatRef<'_, usize> {
        let m = self.pairs.len();
        SymbolicSparseColMatRef::new_checked(m, m, &self.col_ptr, None, &self.row_idx)
    }

    /// The contacts this matrix was built for.
    pub fn pairs(&self) -> &[(u32, u32)] {
        &self.pairs
    }

    /// Number of contacts (rows of $N$).
    pub fn dim(&self) -> usize {
        self.pairs.len()
    }

    /// Number of stored entries of the lower triangle of $N$.
    pub fn nnz(&self) -> usize {
        self.row_idx.len()
    }

    /// Number of stored entries of the Cholesky factor (0 before the first factorisation).
    pub fn nnz_factor(&self) -> usize {
        self.l_values.len()
    }

    /// Floating-point operations of one numeric factorisation, estimated from the symbolic
    /// analysis ($\sum_j c_j^2$ over the column counts $c_j$ of the factor); 0 before it.
    pub fn factor_flops(&self) -> f64 {
        let Some(sym) = &self.symbolic else { return 0.0 };
        match sym.raw() {
            SymbolicCholeskyRaw::Simplicial(s) => s.col_ptr().windows(2).map(|w| ((w[1] - w[0]) as f64).powi(2)).sum(),
            SymbolicCholeskyRaw::Supernodal(s) => {
                let (begin, end, rows) = (s.supernode_begin(), s.supernode_end(), s.col_ptr_for_row_idx());
                (0..s.n_supernodes())
                    .map(|k| {
                        let w = (end[k] - begin[k]) as f64;
                        let below = (rows[k + 1] - rows[k]) as f64;
                        w * (below + 0.5 * w).powi(2)
                    })
                    .sum()
            }
        }
    }

    /// Floating-point operations of one PCG iteration: a solve pair with the factor and a
    /// product with $N$.
    fn iteration_flops(&self) -> f64 {
        4.0 * (self.l_values.len() + self.row_idx.len()) as f64
    }

    /// The cost of one numeric factorisation in the units of [`NMatrix::iteration_flops`]:
    /// its time is not proportional to its flops (the large supernodes of a 3D factor run
    /// at 4× the flop rate of a solve, the simplicial 2D factor at half of it). Measured here
    /// on the recorded states (2D N = 256, 1024; 3D N = 256, 2000, 2048), a factorisation
    /// takes $6\,(F/I)^{0.3}$ iterations (9.7 to 20.5 of them, within 20 %), F and I the
    /// flops of each: a deterministic model, so that when to refactorise does not depend on
    /// the machine's load.
    fn factor_cost(&self) -> f64 {
        let i = self.iteration_flops();
        if i == 0.0 {
            return 0.0;
        }
        i * 6.0 * (self.factor_flops() / i).powf(0.3)
    }

    /// Fills the values from the contact normals (`normals[c]` is $n_c$, flat, `d` components
    /// each). Contacts with `mask[c] == false` are decoupled (unit diagonal, no coupling), so
    /// that a network with contacts removed keeps the pattern of the full one; right-hand
    /// sides must be zero there. `shift` ($\rho$) is added to the diagonal of the active
    /// contacts: the matrix is $N + \rho I$, positive definite even where $N$ is singular.
    pub fn assemble(&mut self, normals: &[f64], d: usize, mask: &[bool], shift: f64) {
        self.current = false;
        self.shift = shift;
        self.active.clear();
        self.active.extend_from_slice(mask);
        for (v, f) in self.values.iter_mut().zip(&self.fill) {
            if !(mask[f.a as usize] && mask[f.b as usize]) {
                *v = if f.a == f.b { 1.0 } else { 0.0 };
                continue;
            }
            let (a, b) = (f.a as usize * d, f.b as usize * d);
            let dot: f64 = (0..d).map(|x| normals[a + x] * normals[b + x]).sum();
            *v = if f.a == f.b { 2.0 * dot + shift } else { f.sign * dot };
        }
    }

    /// Forgets the symbolic analysis (the next factorisation redoes it).
    pub fn forget_symbolic(&mut self) {
        self.symbolic = None;
        self.factor_mask = None;
        self.current = false;
    }

    /// Whether the factor is of the current values.
    pub fn is_factored(&self) -> bool {
        self.current
    }

    /// Factorises the current values; returns whether a symbolic analysis was needed.
    ///
    /// A singular $N$ (redundant contacts, states of self-stress) has pivots that vanish up to
    /// round-off (when the shift is tiny). These are replaced by [`PIVOT_DELTA`], which drops
    /// the redundant constraint from that solve.
    pub fn factorize(&mut self) -> bool {
        let m = self.pairs.len();
        let mut analysed = false;
        if self.symbolic.is_none() && m > 0 {
            let sym = factorize_symbolic_cholesky(
                self.pattern(),
                Side::Lower,
                SymmetricOrdering::Amd,
                CholeskySymbolicParams::default(),
            )
            .expect("symbolic Cholesky of the contact matrix");
            let req = sym
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Spec::<LltParams, f64>::default())
                .or(sym.solve_in_place_scratch::<f64>(1, Par::Seq));
            self.buffer = Mutex::new(MemBuffer::new(req));
            self.l_values = vec![0.0; sym.len_val()];
            self.symbolic = Some(sym);
            analysed = true;
        }
        if let Some(sym) = &self.symbolic {
            let a = SparseColMatRef::new(
                SymbolicSparseColMatRef::new_checked(m, m, &self.col_ptr, None, &self.row_idx),
                &self.values,
            );
            let reg = LltRegularization {
                dynamic_regularization_delta: PIVOT_DELTA,
                dynamic_regularization_epsilon: PIVOT_EPSILON,
            };
            sym.factorize_numeric_llt(
                &mut self.l_values,
                a,
                Side::Lower,
                reg,
                Par::Seq,
                MemStack::new(&mut self.buffer.lock().unwrap()),
                Spec::default(),
            )
            .expect("regularised LLT cannot fail");
        }
        self.factor_mask = Some(self.active.clone());
        self.current = true;
        analysed
    }

    /// Assembles and factorises.
    pub fn factor(&mut self, normals: &[f64], d: usize, mask: &[bool], shift: f64) {
        self.assemble(normals, d, mask, shift);
        self.factorize();
    }

    /// Solves in place with the factor (which may be of older values than the current ones).
    pub fn solve_in_place(&self, b: &mut [f64]) {
        assert!(self.factor_mask.is_some(), "solve before factor");
        let m = self.pairs.len();
        if m == 0 {
            return;
        }
        let sym = self.symbolic.as_ref().unwrap();
        LltRef::new(sym, &self.l_values).solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(b, m, 1),
            Par::Seq,
            MemStack::new(&mut self.buffer.lock().unwrap()),
        );
    }

    /// $y = N x$ with the current values, without the shift (masked contacts: $y_c = x_c$).
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        for (j, w) in self.col_ptr.windows(2).enumerate() {
            // the diagonal is the first entry of its column
            let diag = if self.active[j] { self.values[w[0]] - self.shift } else { self.values[w[0]] };
            y[j] += diag * x[j];
            for e in w[0] + 1..w[1] {
                let i = self.row_idx[e];
                let v = self.values[e];
                y[i] += v * x[j];
                y[j] += v * x[i];
            }
        }
    }

    /// Diagonal entry `c` of the current (shifted) values.
    fn diag(&self, c: usize) -> f64 {
        self.values[self.col_ptr[c]]
    }
}

/// Preconditioned conjugate gradients on the current values of `a` (shifted, active rows),
/// with the factor of `p` as preconditioner: $P^{-1}$ on the contacts that `p` factorised
/// active (`map[c]` is contact c's index in `p`, or `usize::MAX`), the diagonal elsewhere.
/// Starts from `x0` (zero without it). Replaces `b` by the solution and returns the
/// iterations, or leaves it and returns `None` when the residual does not fall below
/// `tol |b|` in [`PCG_MAX_ITER`] iterations.
fn pcg(a: &NMatrix, p: &NMatrix, map: &[usize], b: &mut [f64], x0: Option<&[f64]>, tol: f64, counts: &mut SolveCounts) -> Option<usize> {
    let m = a.dim();
    let pmask = p.factor_mask.as_ref()?;
    let act: Vec<usize> = (0..m).filter(|&c| a.active[c]).collect();
    let dot = |u: &[f64], v: &[f64]| -> f64 { act.iter().map(|&c| u[c] * v[c]).sum() };
    let bn = dot(b, b).sqrt();
    if bn == 0.0 {
        return Some(0);
    }
    let mut work = vec![0.0; p.dim()];
    let mut precond = |r: &[f64], z: &mut [f64], counts: &mut SolveCounts| {
        work.iter_mut().for_each(|w| *w = 0.0);
        for &c in &act {
            let t = map[c];
            if t != usize::MAX && pmask[t] {
                work[t] = r[c];
            }
        }
        p.solve_in_place(&mut work);
        counts.solves += 1;
        for &c in &act {
            let t = map[c];
            z[c] = if t != usize::MAX && pmask[t] { work[t] } else { r[c] / a.diag(c) };
        }
    };
    let mut x = vec![0.0; m];
    let mut r = b.to_vec();
    let mut z = vec![0.0; m];
    let mut q = vec![0.0; m];
    if let Some(x0) = x0 {
        for &c in &act {
            x[c] = x0[c];
        }
        a.mul(&x, &mut q);
        for &c in &act {
            r[c] -= q[c] + a.shift * x[c];
        }
        if dot(&r, &r).sqrt() <= tol * bn {
            b.copy_from_slice(&x);
            return Some(0);
        }
    }
    precond(&r, &mut z, counts);
    let mut d = z.clone();
    let mut rz = dot(&r, &z);
    for it in 1..=PCG_MAX_ITER {
        counts.pcg_iterations += 1;
        a.mul(&d, &mut q);
        for &c in &act {
            q[c] += a.shift * d[c];
        }
        let dq = dot(&d, &q);
        if !(dq > 0.0 && rz > 0.0) {
            return None;
        }
        let alpha = rz / dq;
        for &c in &act {
            x[c] += alpha * d[c];
            r[c] -= alpha * q[c];
        }
        if dot(&r, &r).sqrt() <= tol * bn {
            b.copy_from_slice(&x);
            return Some(it);
        }
        precond(&r, &mut z, counts);
        let rz_new = dot(&r, &z);
        let beta = rz_new / rz;
        rz = rz_new;
        for &c in &act {
            d[c] = z[c] + beta * d[c];
        }
    }
    None
}

/// Index of each of `pairs` in the sorted `other`, or `usize::MAX`.
fn index_map(pairs: &[(u32, u32)], other: &[(u32, u32)]) -> Vec<usize> {
    let mut out = vec![usize::MAX; pairs.len()];
    let mut t = 0;
    for (c, p) in pairs.iter().enumerate() {
        while t < other.len() && other[t] < *p {
            t += 1;
        }
        if t < other.len() && other[t] == *p {
            out[c] = t;
        }
    }
    out
}

struct Entry {
    m: NMatrix,
    /// Epoch of the positions and mask the values were assembled at.
    epoch: u64,
    mask: Vec<bool>,
    /// Order of the last factorisation (the most recent factor preconditions PCG).
    stamp: u64,
    /// The last $(N + \rho I)^{-1} r$ computed on this pattern (empty: none yet), and whether
    /// it is of the current values.
    w: Vec<f64>,
    w_current: bool,
}

/// Number of contact patterns kept.
const CACHE: usize = 4;

/// The recent contact patterns with their matrices and factors, and the policy that decides
/// how to solve with them.
pub struct Factors {
    policy: SolverPolicy,
    entries: Vec<Entry>,
    stamp: u64,
    /// Work since the last factorisation, in flops of PCG iterations: the factorisation
    /// (`NMatrix::factor_cost`), then every PCG iteration; and the number of PCG solves it
    /// served.
    since_flops: f64,
    since_solves: u64,
    /// Work done so far.
    pub counts: SolveCounts,
}

impl Factors {
    /// No patterns yet.
    pub fn new(policy: SolverPolicy) -> Self {
        Factors { policy, entries: Vec::new(), stamp: 0, since_flops: 0.0, since_solves: 0, counts: SolveCounts::default() }
    }

    /// The policy.
    pub fn policy(&self) -> SolverPolicy {
        self.policy
    }

    /// Drops every pattern and factor (the counters stay).
    pub fn clear(&mut self) {
        self.entries.clear();
    }

    /// The matrix $N + \rho I$ of the pattern `pairs` with contacts `mask` active, at the
    /// geometry with unit normals `normals` of the positions of `epoch` (assembled unless it
    /// already is). Returns its handle for [`Factors::solve`] and [`Factors::mul`].
    pub fn matrix(&mut self, pairs: &[(u32, u32)], mask: &[bool], normals: &[f64], d: usize, epoch: u64, shift: f64, n_particles: usize) -> usize {
        let j = match self.entries.iter().position(|e| e.m.pairs() == pairs) {
            Some(j) => j,
            None => {
                if self.policy == SolverPolicy::Refactor {
                    self.entries.clear();
                }
                if self.entries.len() == CACHE {
                    self.entries.remove(0);
                }
                let m = NMatrix::new(pairs, n_particles);
                self.entries.push(Entry { m, epoch: u64::MAX, mask: Vec::new(), stamp: 0, w: Vec::new(), w_current: false });
                self.entries.len() - 1
            }
        };
        let e = &mut self.entries[j];
        if e.epoch != epoch || e.mask != mask {
            if self.policy == SolverPolicy::Refactor && e.mask != mask {
                e.m.forget_symbolic();
            }
            e.m.assemble(normals, d, mask, shift);
            e.epoch = epoch;
            e.mask.clear();
            e.mask.extend_from_slice(mask);
            e.w_current = false;
        }
        j
    }

    fn factorize(&mut self, j: usize) {
        self.stamp += 1;
        let e = &mut self.entries[j];
        self.counts.symbolic += e.m.factorize() as u64;
        self.counts.numeric += 1;
        e.stamp = self.stamp;
        self.since_flops = e.m.factor_cost();
        self.since_solves = 0;
    }

    /// The entry whose factor is the most recent.
    fn latest(&self) -> Option<usize> {
        (0..self.entries.len()).filter(|&k| self.entries[k].m.factor_mask.is_some()).max_by_key(|&k| self.entries[k].stamp)
    }

    /// Solves $(N + \rho I) x = b$ in place for matrix `j` (b zero on masked contacts), to
    /// the relative residual `tol` when the policy iterates.
    pub fn solve(&mut self, j: usize, b: &mut [f64], tol: f64) {
        self.solve_from(j, b, None, tol)
    }

    /// [`Factors::solve`], iterating from the guess `x0` when the policy iterates.
    fn solve_from(&mut self, j: usize, b: &mut [f64], x0: Option<&[f64]>, tol: f64) {
        if self.policy == SolverPolicy::Pcg && !self.entries[j].m.is_factored() {
            if let Some(k) = self.latest() {
                let (a, p) = (&self.entries[j].m, &self.entries[k].m);
                let map = if j == k { (0..a.dim()).collect() } else { index_map(a.pairs(), p.pairs()) };
                if let Some(it) = pcg(a, p, &map, b, x0, tol, &mut self.counts) {
                    // refactorise once this solve cost more than the average solve since the
                    // last factorisation, that factorisation included (a restart rule that
                    // minimises the mean cost while the iterations grow with the staleness)
                    let cost = it as f64 * p.iteration_flops();
                    self.since_flops += cost;
                    self.since_solves += 1;
                    if cost * self.since_solves as f64 > self.since_flops {
                        self.factorize(j);
                    }
                    return;
                }
            }
        }
        if !self.entries[j].m.is_factored() {
            self.factorize(j);
        }
        self.entries[j].m.solve_in_place(b);
        self.counts.solves += 1;
    }

    /// Solves in place with a matrix `a` kept outside the cache (assembled by the caller), by
    /// the policy, without changing which factors are kept or when they are refreshed: the
    /// trajectory does not depend on whether this solve was made.
    pub fn solve_aside(&mut self, a: &mut NMatrix, b: &mut [f64], tol: f64) {
        if self.policy == SolverPolicy::Pcg && !a.is_factored() {
            if let Some(k) = self.latest() {
                let p = &self.entries[k].m;
                let map = index_map(a.pairs(), p.pairs());
                if pcg(a, p, &map, b, None, tol, &mut self.counts).is_some() {
                    return;
                }
            }
        }
        if !a.is_factored() {
            self.counts.symbolic += a.factorize() as u64;
            self.counts.numeric += 1;
        }
        a.solve_in_place(b);
        self.counts.solves += 1;
    }

    /// The matrix of pattern `pairs` whose factor was computed with contacts `mask` active,
    /// if there is one (its factor may be of older positions).
    pub fn find(&self, pairs: &[(u32, u32)], mask: &[bool]) -> Option<usize> {
        self.entries.iter().position(|e| e.m.pairs() == pairs && e.m.factor_mask.as_deref() == Some(mask))
    }

    /// Solves with the factor that matrix `j` holds, whatever positions it was computed at
    /// (an approximate inverse, for Newton iterations).
    pub fn solve_stale(&mut self, j: usize, b: &mut [f64]) {
        self.entries[j].m.solve_in_place(b);
        self.counts.solves += 1;
    }

    /// The contacts of matrix `j`.
    pub fn pairs(&self, j: usize) -> &[(u32, u32)] {
        self.entries[j].m.pairs()
    }

    /// $y = N x$ for matrix `j` (unshifted).
    pub fn mul(&self, j: usize, x: &[f64], y: &mut [f64]) {
        self.entries[j].m.mul(x, y);
    }

    /// $(N + \rho I)^{-1} r$ for matrix `j`, computed once per assembly.
    /// An iterative policy starts from the last one of this pattern (at nearby positions).
    pub fn solve_r(&mut self, j: usize, r: &[f64], tol: f64) -> Vec<f64> {
        if !self.entries[j].w_current {
            let mut w = r.to_vec();
            let last = std::mem::take(&mut self.entries[j].w);
            self.solve_from(j, &mut w, (last.len() == r.len()).then_some(&last[..]), tol);
            self.entries[j].w = w;
            self.entries[j].w_current = true;
        }
        self.entries[j].w.clone()
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    fn dense_n(pairs: &[(u32, u32)], normals: &[f64], d: usize, np: usize) -> Vec<Vec<f64>> {
        let m = pairs.len();
        let mut s = vec![vec![0.0; np * d]; m];
        for (c, &(i, k)) in pairs.iter().enumerate() {
            for x in 0..d {
                s[c][k as usize * d + x] += normals[c * d + x];
                s[c][i as usize * d + x] -= normals[c * d + x];
            }
        }
        (0..m)
            .map(|a| {
                (0..m)
                    .map(|b| (0..np * d).map(|j| s[a][j] * s[b][j]).sum())
                    .collect()
            })
            .collect()
    }

    #[test]
    fn factor_solves_chain_against_dense() {
        // a ring of 5 particles in 2D with random-ish normals
        let pairs = vec![(0, 1), (1, 2), (2, 3), (3, 4), (0, 4), (1, 3)];
        let mut normals = Vec::new();
        for c in 0..pairs.len() {
            let t = 0.7 * c as f64 + 0.3;
            normals.extend([t.cos(), t.sin()]);
        }
        let mut n = NMatrix::new(&pairs, 5);
        n.factor(&normals, 2, &vec![true; pairs.len()], 0.0);
        let dense = dense_n(&pairs, &normals, 2, 5);
        let b: Vec<f64> = (0..pairs.len()).map(|c| 1.0 + c as f64).collect();
        let mut x = b.clone();
        n.solve_in_place(&mut x);
        for a in 0..pairs.len() {
            let r: f64 = (0..pairs.len()).map(|c| dense[a][c] * x[c]).sum();
            assert!(
                (r - b[a]).abs() < 1e-12 * b[a].abs().max(1.0),
                "row {a}: {r} vs {}",
                b[a]
            );
        }
        let mut y = vec![0.0; pairs.len()];
        n.mul(&x, &mut y);
        for a in 0..pairs.len() {
            assert!((y[a] - b[a]).abs() < 1e-12);
        }
    }

    #[test]
    fn singular_matrix_gives_consistent_solution() {
        // three collinear-ish contacts forming a closed triangle of 3 particles in 1 direction:
        // particles 0,1,2 on a line: contacts (0,1), (1,2), (0,2) with the same normal -> rank 2.
        let pairs = vec![(0, 1), (1, 2), (0, 2)];
        let normals = vec![1.0, 0.0, 1.0, 0.0, 1.0, 0.0];
        let mut n = NMatrix::new(&pairs, 3);
        n.factor(&normals, 2, &vec![true; pairs.len()], 0.0);
        // right-hand side in the range of N: b = N x0
        let x0 = [1.0, 2.0, 0.5];
        let mut b = vec![0.0; 3];
        n.mul(&x0, &mut b);
        let mut x = b.clone();
        n.solve_in_place(&mut x);
        assert!(x.iter().all(|v| v.is_finite()));
        let mut r = vec![0.0; 3];
        n.mul(&x, &mut r);
        for a in 0..3 {
            assert!((r[a] - b[a]).abs() < 1e-8, "{r:?} vs {b:?}");
        }
    }
}
