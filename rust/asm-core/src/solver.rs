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
mod border;

use border::{dense_cholesky_solve, Border, BORDER_MAX};
use faer::perm::PermRef;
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
/// Where PCG stops: once the residual (2-norm) is below `rel` times the right-hand side's or
/// below `abs`, whichever is larger. A solve whose result only has to be accurate to a known
/// absolute size (the projection's correction, a refinement step) says so in `abs`, and a
/// right-hand side already below it costs nothing.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tol {
    /// Relative to the right-hand side.
    pub rel: f64,
    /// Absolute.
    pub abs: f64,
}

impl Tol {
    /// [`PCG_TOL`], relative only.
    pub const REL: Tol = Tol { rel: PCG_TOL, abs: 0.0 };
    /// [`PCG_TOL`] relative, or `abs`.
    pub fn or_abs(abs: f64) -> Tol {
        Tol { rel: PCG_TOL, abs }
    }
}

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

/// METIS nested dissection (`METIS_NodeND`, fixed seed) of the graph of a symmetric pattern
/// given as its lower triangle in CSC: `order[new] = old`. In 3D it leaves the factor of
/// $N$ about half as full as AMD (docs/algorithm.md, Linear algebra). Calls are serialised: METIS keeps state of its
/// own between the calls of one thread, which concurrent threads must not share.
pub fn nested_dissection(m: usize, col_ptr: &[usize], row_idx: &[usize]) -> Vec<usize> {
    static METIS: std::sync::Mutex<()> = std::sync::Mutex::new(());
    if m < 3 {
        return (0..m).collect();
    }
    let mut deg = vec![0i32; m];
    for j in 0..m {
        for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
            if i != j {
                deg[i] += 1;
                deg[j] += 1;
            }
        }
    }
    let mut xadj = vec![0i32; m + 1];
    for j in 0..m {
        xadj[j + 1] = xadj[j] + deg[j];
    }
    let mut next: Vec<i32> = xadj[..m].to_vec();
    let mut adjncy = vec![0i32; xadj[m] as usize];
    for j in 0..m {
        for &i in &row_idx[col_ptr[j]..col_ptr[j + 1]] {
            if i != j {
                adjncy[next[i] as usize] = j as i32;
                next[i] += 1;
                adjncy[next[j] as usize] = i as i32;
                next[j] += 1;
            }
        }
    }
    let mut options = [0i32; metis_sys::METIS_NOPTIONS as usize];
    let mut nv = m as i32;
    let (mut perm, mut iperm) = (vec![0i32; m], vec![0i32; m]);
    let status = {
        let _one_at_a_time = METIS.lock().unwrap_or_else(|e| e.into_inner());
        // SAFETY: the arrays have the sizes METIS_NodeND documents (n + 1, 2|E|, n, n,
        // NOPTIONS) and outlive the calls; the graph is symmetric without self-loops.
        unsafe {
            metis_sys::METIS_SetDefaultOptions(options.as_mut_ptr());
            options[metis_sys::moptions_et_METIS_OPTION_NUMBERING as usize] = 0;
            options[metis_sys::moptions_et_METIS_OPTION_SEED as usize] = 1;
            metis_sys::METIS_NodeND(&mut nv, xadj.as_mut_ptr(), adjncy.as_mut_ptr(), std::ptr::null_mut(), options.as_mut_ptr(), perm.as_mut_ptr(), iperm.as_mut_ptr())
        }
    };
    let order: Vec<usize> = perm.into_iter().map(|v| v as usize).collect();
    let mut seen = vec![false; m];
    let valid = status == metis_sys::rstatus_et_METIS_OK && order.iter().all(|&o| o < m && !std::mem::replace(&mut seen[o], true));
    if valid {
        order
    } else {
        (0..m).collect()
    }
}

/// The floor of a collision's cost on one contact network, measured here: the cost of one
/// pair of triangular solves and of one numeric factorisation of $N + \rho I$, in the
/// nested-dissection order that `pcg` uses (medians of repeats).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Floor {
    /// Contacts (rows of N).
    pub contacts: usize,
    /// Stored entries of the Cholesky factor.
    pub nnz_factor: usize,
    /// The nested-dissection order [s].
    pub order_seconds: f64,
    /// The symbolic analysis in that order [s].
    pub symbolic_seconds: f64,
    /// One numeric factorisation [s].
    pub numeric_seconds: f64,
    /// One pair of triangular solves [s].
    pub solve_pair_seconds: f64,
}

/// [`Floor`] of the contacts `pairs` with unit normals `normals` (`d` per contact).
pub fn floor(pairs: &[(u32, u32)], normals: &[f64], d: usize, n_particles: usize) -> Floor {
    use std::time::Instant;
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let mut m = NMatrix::new(pairs, n_particles);
    m.assemble(normals, d, &vec![true; pairs.len()], 1e-12);
    let t = Instant::now();
    let order = m.nested_dissection();
    let order_seconds = t.elapsed().as_secs_f64();
    m.set_order(Some(order));
    let t = Instant::now();
    m.factorize();
    let first = t.elapsed().as_secs_f64();
    let numeric_seconds = median((0..5).map(|_| {
        let t = Instant::now();
        m.factorize();
        t.elapsed().as_secs_f64()
    }).collect());
    let mut b = vec![1.0; pairs.len()];
    let solve_pair_seconds = median((0..21).map(|_| {
        let t = Instant::now();
        m.solve_in_place(&mut b);
        t.elapsed().as_secs_f64()
    }).collect());
    Floor { contacts: pairs.len(), nnz_factor: m.nnz_factor(), order_seconds, symbolic_seconds: (first - numeric_seconds).max(0.0), numeric_seconds, solve_pair_seconds }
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
    /// The unit normals (`d` per contact) the values were assembled from.
    normals: Vec<f64>,
    d: usize,
    shift: f64,
    active: Vec<bool>,
    symbolic: Option<SymbolicCholesky<usize>>,
    /// Fill-reducing order of the contacts (`order[new] = old`); AMD's without one.
    order: Option<Vec<usize>>,
    l_values: Vec<f64>,
    /// Scratch of the factorisation and solves (a lock only so that the matrix is `Sync`).
    buffer: Mutex<MemBuffer>,
    /// The mask the factor was computed with; `None` before the first factorisation.
    factor_mask: Option<Vec<bool>>,
    /// Whether the factor is of the current values.
    current: bool,
    /// The border of the latest factor for this matrix when it is solved aside
    /// ([`Factors::solve_aside`]).
    aside_border: Option<Border>,
}

impl NMatrix {
    /// The pattern of $N$ for the contacts `pairs` (particle indices `(i, k)`); no analysis yet.
    pub fn new(pairs: &[(u32, u32)], n_particles: usize) -> Self {
        let m = pairs.len();
        // incidence: for each particle, the contacts touching it (in contact order) with
        // their sign in S, in one array (`start[p]..start[p + 1]`)
        let mut start = vec![0usize; n_particles + 1];
        for &(i, k) in pairs {
            start[i as usize + 1] += 1;
            start[k as usize + 1] += 1;
        }
        for p in 0..n_particles {
            start[p + 1] += start[p];
        }
        let mut next = start.clone();
        let mut inc = vec![(0u32, 0.0f64); 2 * m];
        for (c, &(i, k)) in pairs.iter().enumerate() {
            for (p, sign) in [(i, -1.0), (k, 1.0)] {
                inc[next[p as usize]] = (c as u32, sign);
                next[p as usize] += 1;
            }
        }
        // column c: the diagonal, then the contacts after c that share i or k, in order (the
        // two lists share only c itself)
        let mut col_ptr = Vec::with_capacity(m + 1);
        let mut row_idx = Vec::with_capacity(m * 8);
        let mut fill = Vec::with_capacity(m * 8);
        col_ptr.push(0);
        for (c, &(i, k)) in pairs.iter().enumerate() {
            let c32 = c as u32;
            row_idx.push(c);
            fill.push(Fill { a: c32, b: c32, sign: 1.0 });
            let after = |p: u32| {
                let list = &inc[start[p as usize]..start[p as usize + 1]];
                &list[list.partition_point(|e| e.0 <= c32)..]
            };
            let (mut a, mut b) = (after(i), after(k));
            // c's own sign is −1 at i and +1 at k
            while !a.is_empty() || !b.is_empty() {
                let take_a = b.is_empty() || (!a.is_empty() && a[0].0 < b[0].0);
                let (row, sign) = if take_a {
                    let e = a[0];
                    a = &a[1..];
                    (e.0, -e.1)
                } else {
                    let e = b[0];
                    b = &b[1..];
                    (e.0, e.1)
                };
                row_idx.push(row as usize);
                fill.push(Fill { a: c32, b: row, sign });
            }
            col_ptr.push(row_idx.len());
        }
        NMatrix {
            pairs: pairs.to_vec(),
            col_ptr,
            row_idx,
            values: vec![0.0; fill.len()],
            fill,
            normals: Vec::new(),
            d: 0,
            shift: 0.0,
            active: vec![false; m],
            symbolic: None,
            order: None,
            l_values: Vec::new(),
            buffer: Mutex::new(MemBuffer::new(StackReq::empty())),
            factor_mask: None,
            current: false,
            aside_border: None,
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
        self.normals.clear();
        self.normals.extend_from_slice(normals);
        self.d = d;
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

    /// Sets the fill-reducing order of the contacts (`order[new] = old`, a permutation of
    /// `0..dim()`), or AMD's with `None`; the next factorisation analyses the pattern anew.
    pub fn set_order(&mut self, order: Option<Vec<usize>>) {
        self.order = order;
        self.forget_symbolic();
    }

    /// METIS's nested-dissection order of this pattern's contacts (see [`nested_dissection`]).
    pub fn nested_dissection(&self) -> Vec<usize> {
        nested_dissection(self.dim(), &self.col_ptr, &self.row_idx)
    }

    /// Whether the pattern has been analysed.
    pub fn is_analysed(&self) -> bool {
        self.symbolic.is_some()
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
            let inverse = self.order.as_ref().map(|o| {
                let mut inv = vec![0usize; m];
                o.iter().enumerate().for_each(|(new, &old)| inv[old] = new);
                inv
            });
            let ordering = match (&self.order, &inverse) {
                (Some(o), Some(inv)) => SymmetricOrdering::Custom(PermRef::new_checked(o, inv, m)),
                _ => SymmetricOrdering::Amd,
            };
            let sym = factorize_symbolic_cholesky(self.pattern(), Side::Lower, ordering, CholeskySymbolicParams::default())
                .expect("symbolic Cholesky of the contact matrix");
            let req = sym
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Spec::<LltParams, f64>::default())
                .or(sym.solve_in_place_scratch::<f64>(2, Par::Seq));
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
        self.solve_columns_in_place(b, 1)
    }

    /// [`NMatrix::solve_in_place`] for `k` ≤ 2 right-hand sides, column-major in `b`, in one
    /// pass over the factor (each column's arithmetic as if it were alone).
    pub fn solve_columns_in_place(&self, b: &mut [f64], k: usize) {
        assert!(self.factor_mask.is_some(), "solve before factor");
        assert!(k <= 2, "the solve's scratch is sized for two right-hand sides");
        let m = self.pairs.len();
        if m == 0 || k == 0 {
            return;
        }
        let sym = self.symbolic.as_ref().unwrap();
        LltRef::new(sym, &self.l_values).solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(b, m, k),
            Par::Seq,
            MemStack::new(&mut self.buffer.lock().unwrap()),
        );
    }

    /// [`NMatrix::solve_in_place`] of every vector of `cols`, two to a pass over the factor
    /// (each column's arithmetic as alone).
    pub fn solve_each(&self, cols: &mut [&mut [f64]]) {
        let m = self.pairs.len();
        for two in cols.chunks_mut(2) {
            if let [one] = two {
                self.solve_in_place(one);
                continue;
            }
            let mut b: Vec<f64> = two.iter().flat_map(|c| c.iter().cloned()).collect();
            self.solve_columns_in_place(&mut b, two.len());
            for (x, col) in two.iter_mut().zip(b.chunks_exact(m)) {
                x.copy_from_slice(col);
            }
        }
    }

    /// $y = N x$ with the current values, without the shift (masked contacts: $y_c = x_c$).
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        for (j, w) in self.col_ptr.windows(2).enumerate() {
            // the diagonal is the first entry of its column; y_j is complete after its column
            // (the rows below it come later), so it is summed in a register
            let diag = if self.active[j] { self.values[w[0]] - self.shift } else { self.values[w[0]] };
            let xj = x[j];
            let mut yj = y[j] + diag * xj;
            for (&i, &v) in self.row_idx[w[0] + 1..w[1]].iter().zip(&self.values[w[0] + 1..w[1]]) {
                y[i] += v * xj;
                yj += v * x[i];
            }
            y[j] = yj;
        }
    }

    /// Diagonal entry `c` of the current (shifted) values.
    fn diag(&self, c: usize) -> f64 {
        self.values[self.col_ptr[c]]
    }
}

/// Preconditioned conjugate gradients on the current values of `a` (shifted, active rows),
/// with the factor of `p` (stamp `stamp`) as preconditioner, bordered for the contacts that
/// differ (see [`Border`], kept in `border` while the factor and the active contacts stay);
/// `map[c]` is contact c's index in `p`, or `usize::MAX`. For each right-hand side `bs[i]`
/// (at most two), a recurrence of its own from `x0s[i]` (zero without it): the same
/// arithmetic as alone, but the preconditioner is applied to the columns still iterating in
/// one pass over the factor. Replaces each `bs[i]` by its solution and gives its iterations,
/// or leaves it and gives `None` when the residual does not fall below `tol |b|` in
/// [`PCG_MAX_ITER`] iterations.
#[allow(clippy::too_many_arguments)]
fn pcg(a: &NMatrix, p: &NMatrix, stamp: u64, map: &[usize], border: &mut Option<Border>, bs: &mut [&mut [f64]], x0s: &[Option<&[f64]>], tol: Tol, counts: &mut SolveCounts) -> Vec<Option<usize>> {
    pcg_on(a, p, stamp, map, border, bs, x0s, tol, None, counts)
}

/// A linear constraint $r^\top x = s$ on the solution of [`pcg_on`], and on return the
/// multiplier θ that it carries: $(N + \rho I) x = b - \theta r$.
struct Constraint<'a> {
    r: &'a [f64],
    s: f64,
    theta: f64,
    /// $P^{-1} r'$ for the constraint vector r' of an earlier solve with the same
    /// preconditioner (empty: none); on return, the one this solve used.
    pr: Vec<f64>,
}

/// [`pcg`], or with a constraint `con` (one right-hand side) the projected PCG of Gould,
/// Hribar and Nocedal (2001) for $\min \tfrac12 x^\top (N + \rho I) x - b^\top x$ on
/// $r^\top x = s$, with the constraint preconditioner: the start $x_0 + P^{-1} r\,(s - r^\top
/// x_0)/(r^\top P^{-1} r)$ is feasible, every preconditioned residual is projected to
/// $z = P^{-1}g - P^{-1}r\,(r^\top P^{-1} g)/(r^\top P^{-1} r)$ so that the iterates stay on the
/// constraint, and the stopping residual is $|g - \theta r|$ at the least-squares θ. It costs
/// one preconditioner pass more than PCG alone (for $P^{-1} r$), and no solve of
/// $(N + \rho I)^{-1} r$. Given $q = P^{-1} r'$ of a nearby r' (an earlier solve with the same
/// preconditioner, `con.pr`), it skips that pass: the preconditioner is then
/// $\Pi P^{-1} \Pi^\top$ with $\Pi = I - q\,r^\top/(r^\top q)$, symmetric, positive on the
/// constraint's null space and equal to the one above when r' = r, so that CG stays CG and
/// its iterates feasible; only its quality follows r' − r.
#[allow(clippy::too_many_arguments)]
fn pcg_on(a: &NMatrix, p: &NMatrix, stamp: u64, map: &[usize], border: &mut Option<Border>, bs: &mut [&mut [f64]], x0s: &[Option<&[f64]>], tol: Tol, mut con: Option<&mut Constraint>, counts: &mut SolveCounts) -> Vec<Option<usize>> {
    let m = a.dim();
    let k = bs.len();
    let Some(pmask) = p.factor_mask.as_ref() else {
        return vec![None; k];
    };
    let act: Vec<usize> = (0..m).filter(|&c| a.active[c]).collect();
    let rows = Rows { act: &act, all: act.len() == m };
    let dot = |u: &[f64], v: &[f64]| -> f64 { rows.dot(u, v) };
    let mut out: Vec<Option<Option<usize>>> = vec![None; k];
    let mut stop = vec![0.0; k];
    let mut x = vec![vec![0.0; m]; k];
    let mut r: Vec<Vec<f64>> = bs.iter().map(|b| b.to_vec()).collect();
    let mut z = vec![vec![0.0; m]; k];
    let mut q = vec![0.0; m];
    // the constraint's vector and |r|² (empty without one)
    let (rc, rr) = match con.as_deref() {
        Some(cn) if k == 1 => (cn.r, dot(cn.r, cn.r)),
        Some(_) => return vec![None; k],
        None => (&[][..], 0.0),
    };
    if con.is_some() && !(rr > 0.0 && rr.is_finite()) {
        return vec![None];
    }
    let norm = |g: &[f64]| dot(g, g).sqrt();
    if con.is_some() {
        stop[0] = (tol.rel * dot(&bs[0], &bs[0]).sqrt()).max(tol.abs);
    }
    for i in (0..k).filter(|_| con.is_none()) {
        let bn = dot(&bs[i], &bs[i]).sqrt();
        if bn == 0.0 {
            out[i] = Some(Some(0));
            continue;
        }
        if x0s[i].is_none() && bn <= tol.abs {
            act.iter().for_each(|&c| bs[i][c] = 0.0);
            out[i] = Some(Some(0));
            continue;
        }
        stop[i] = (tol.rel * bn).max(tol.abs);
        if let Some(x0) = x0s[i] {
            for &c in &act {
                x[i][c] = x0[c];
            }
            a.mul(&x[i], &mut q);
            for &c in &act {
                r[i][c] -= q[c] + a.shift * x[i][c];
            }
            if dot(&r[i], &r[i]).sqrt() <= stop[i] {
                bs[i].copy_from_slice(&x[i]);
                out[i] = Some(Some(0));
            }
        }
    }
    let mut cols: Vec<usize> = (0..k).filter(|&i| out[i].is_none()).collect();
    if cols.is_empty() {
        return out.into_iter().map(Option::unwrap).collect();
    }
    if !border.as_ref().is_some_and(|x| x.matches(a, stamp)) {
        *border = Some(Border::new(a, p, map, stamp, border.take(), counts));
    }
    let bd = border.as_ref().unwrap();
    let pd = p.dim();
    let mut work = vec![0.0; pd * k];
    let mut xw = vec![0.0; bd.new.len()];
    // z = P⁻¹ r for the columns `cols` of `rs` into the same columns of `zs`
    let mut precond = |cols: &[usize], rs: &[Vec<f64>], zs: &mut [Vec<f64>], counts: &mut SolveCounts| {
        let work = &mut work[..pd * cols.len()];
        work.iter_mut().for_each(|w| *w = 0.0);
        for (j, &i) in cols.iter().enumerate() {
            let (w, r) = (&mut work[j * pd..(j + 1) * pd], &rs[i]);
            for &c in &act {
                let t = map[c];
                if t != usize::MAX && pmask[t] {
                    w[t] = r[c];
                }
            }
        }
        p.solve_columns_in_place(work, cols.len());
        counts.solves += cols.len() as u64;
        for (j, &i) in cols.iter().enumerate() {
            let (w, r, z) = (&mut work[j * pd..(j + 1) * pd], &rs[i], &mut zs[i]);
            if bd.ok {
                bd.eliminate(w);
                let nw = bd.new.len();
                for (v, &c) in bd.new.iter().enumerate() {
                    xw[v] = r[c] - bd.rows[v].iter().map(|&(t, x)| x * w[t]).sum::<f64>();
                }
                dense_cholesky_solve(&bd.s, nw, &mut xw);
                for (y, xv) in bd.y.iter().zip(&xw) {
                    w.iter_mut().zip(y).for_each(|(x, y)| *x -= xv * y);
                }
            }
            for &c in &act {
                let t = map[c];
                z[c] = if t != usize::MAX && pmask[t] { w[t] } else { r[c] / a.diag(c) };
            }
            if bd.ok {
                for (v, &c) in bd.new.iter().enumerate() {
                    z[c] = xw[v];
                }
            }
        }
    };
    // the residual g moved to g − t r (its least-squares part along r, t = rᵀg/|r|², added to
    // θ): the residual tends to θ r, not to zero, and without this the projection of P⁻¹g
    // below would cancel its large part along P⁻¹r and lose the iteration to round-off
    let mut theta = 0.0;
    let shift = |g: &mut [f64], theta: &mut f64| {
        if rc.is_empty() {
            return;
        }
        let t = dot(rc, g) / rr;
        rows.axpy(-t, rc, g);
        *theta += t;
    };
    // the constraint: P⁻¹r (or an earlier one's), and a feasible start (the guess moved along
    // it onto rᵀx = s)
    let mut pr = vec![0.0; m];
    let mut rpr = 0.0;
    let mut stale = false;
    if let Some(cn) = con.as_deref_mut() {
        if cn.pr.len() == m {
            pr = std::mem::take(&mut cn.pr);
            (0..m).filter(|&c| !a.active[c]).for_each(|c| pr[c] = 0.0);
            rpr = dot(cn.r, &pr);
            stale = rpr > 0.0 && rpr.is_finite();
        }
        if !stale {
            let rv = cn.r.to_vec();
            precond(&[0], std::slice::from_ref(&rv), std::slice::from_mut(&mut pr), counts);
            rpr = dot(cn.r, &pr);
        }
        if !(rpr > 0.0 && rpr.is_finite()) {
            return vec![None];
        }
        if let Some(x0) = x0s[0] {
            act.iter().for_each(|&c| x[0][c] = x0[c]);
        }
        let t = (cn.s - dot(cn.r, &x[0])) / rpr;
        act.iter().for_each(|&c| x[0][c] += t * pr[c]);
        a.mul(&x[0], &mut q);
        for &c in &act {
            r[0][c] -= q[c] + a.shift * x[0][c];
        }
        shift(&mut r[0], &mut theta);
        if norm(&r[0]) <= stop[0] {
            cols.clear();
            out[0] = Some(Some(0));
        }
    }
    // z ← z − P⁻¹r (rᵀz)/(rᵀP⁻¹r): the preconditioned residual along the constraint; with
    // an earlier q = P⁻¹r', the residual is first moved to g − r (qᵀg)/(rᵀq) (Πᵀ above)
    let mut gl = if stale { vec![0.0; m] } else { Vec::new() };
    let mut precond_projected = |cols: &[usize], g: &[Vec<f64>], z: &mut [Vec<f64>], counts: &mut SolveCounts| {
        if stale {
            gl.copy_from_slice(&g[0]);
            rows.axpy(-dot(&pr, &gl) / rpr, rc, &mut gl);
            precond(cols, std::slice::from_ref(&gl), z, counts);
        } else {
            precond(cols, g, z, counts);
        }
        if rc.is_empty() {
            return;
        }
        for &i in cols {
            let t = dot(rc, &z[i]) / rpr;
            rows.axpy(-t, &pr, &mut z[i]);
        }
    };
    if !cols.is_empty() {
        precond_projected(&cols, &r, &mut z, counts);
    }
    let mut d = z.clone();
    let mut rz: Vec<f64> = (0..k).map(|i| dot(&r[i], &z[i])).collect();
    for it in 1..=PCG_MAX_ITER {
        for &i in &cols {
            let (x, r, d) = (&mut x[i], &mut r[i], &d[i]);
            counts.pcg_iterations += 1;
            a.mul(d, &mut q);
            rows.axpy(a.shift, d, &mut q);
            let dq = dot(d, &q);
            if !(dq > 0.0 && rz[i] > 0.0) {
                out[i] = Some(None);
                continue;
            }
            let alpha = rz[i] / dq;
            rows.axpy(alpha, d, x);
            rows.axpy(-alpha, &q, r);
            shift(r, &mut theta);
            if norm(r) <= stop[i] {
                bs[i].copy_from_slice(x);
                out[i] = Some(Some(it));
            }
        }
        cols.retain(|&i| out[i].is_none());
        if cols.is_empty() {
            break;
        }
        precond_projected(&cols, &r, &mut z, counts);
        for &i in &cols {
            let (d, z) = (&mut d[i], &z[i]);
            let rz_new = dot(&r[i], z);
            let beta = rz_new / rz[i];
            rz[i] = rz_new;
            rows.xpby(z, beta, d);
        }
    }
    if let Some(cn) = con {
        if let Some(Some(it)) = out[0] {
            // b − (N + ρI)x = θ r at the least-squares θ
            cn.theta = theta + dot(cn.r, &r[0]) / rr;
            if it == 0 {
                bs[0].copy_from_slice(&x[0]);
            }
        }
        cn.pr = pr;
    }
    out.into_iter().map(|o| o.flatten()).collect()
}

/// The rows a PCG iterates on, `act`: with `all`, every row of its vectors (contiguous loops);
/// otherwise the vectors are zero off them.
struct Rows<'a> {
    act: &'a [usize],
    all: bool,
}

impl Rows<'_> {
    fn dot(&self, u: &[f64], v: &[f64]) -> f64 {
        if self.all {
            u.iter().zip(v).map(|(a, b)| a * b).sum()
        } else {
            self.act.iter().map(|&c| u[c] * v[c]).sum()
        }
    }

    /// y += a x
    fn axpy(&self, a: f64, x: &[f64], y: &mut [f64]) {
        if self.all {
            y.iter_mut().zip(x).for_each(|(y, x)| *y += a * x);
        } else {
            self.act.iter().for_each(|&c| y[c] += a * x[c]);
        }
    }

    /// y = x + b y
    fn xpby(&self, x: &[f64], b: f64, y: &mut [f64]) {
        if self.all {
            y.iter_mut().zip(x).for_each(|(y, x)| *y = x + b * *y);
        } else {
            self.act.iter().for_each(|&c| y[c] = x[c] + b * y[c]);
        }
    }
}

/// The order of the contacts `pairs` that follows `order` of the pattern `other` (both
/// sorted): shared contacts keep their relative order, new ones come last.
fn inherit_order(order: &[usize], other: &[(u32, u32)], pairs: &[(u32, u32)]) -> Vec<usize> {
    let to_new = index_map(other, pairs);
    let mut out: Vec<usize> = order.iter().map(|&t| to_new[t]).filter(|&c| c != usize::MAX).collect();
    let mut seen = vec![false; pairs.len()];
    out.iter().for_each(|&c| seen[c] = true);
    out.extend((0..pairs.len()).filter(|&c| !seen[c]));
    out
}

/// [`inherit_order`], but each new contact comes right after the last shared contact that
/// touches one of its particles (its neighbours in the graph of N), not at the end: it is
/// eliminated after them, as a separator would be, and fills only their ancestors' columns.
fn inherit_order_near(order: &[usize], other: &[(u32, u32)], pairs: &[(u32, u32)]) -> Vec<usize> {
    let to_new = index_map(other, pairs);
    let kept: Vec<usize> = order.iter().map(|&t| to_new[t]).filter(|&c| c != usize::MAX).collect();
    let np = pairs.iter().map(|&(i, k)| i.max(k) as usize + 1).max().unwrap_or(0);
    // after[i]: one past the position of the last kept contact of particle i
    let mut after = vec![0usize; np];
    let mut seen = vec![false; pairs.len()];
    for (pos, &c) in kept.iter().enumerate() {
        seen[c] = true;
        let (i, k) = pairs[c];
        after[i as usize] = pos + 1;
        after[k as usize] = pos + 1;
    }
    let mut slots: Vec<Vec<usize>> = vec![Vec::new(); kept.len() + 1];
    for c in (0..pairs.len()).filter(|&c| !seen[c]) {
        let (i, k) = pairs[c];
        slots[after[i as usize].max(after[k as usize])].push(c);
    }
    let mut out = Vec::with_capacity(pairs.len());
    for (s, &c) in kept.iter().enumerate() {
        out.extend_from_slice(&slots[s]);
        out.push(c);
    }
    out.extend_from_slice(&slots[kept.len()]);
    out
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

/// Contacts active in `a` and not in the factor that `p` holds, and active in that factor
/// and not in `a`: what a border of that factor for `a` takes (see [`Border`]).
fn changed(a: &NMatrix, p: &NMatrix) -> usize {
    let pmask = p.factor_mask.as_deref().unwrap_or(&[]);
    let map = if a.pairs() == p.pairs() { (0..a.dim()).collect() } else { index_map(a.pairs(), p.pairs()) };
    let active = (0..a.dim()).filter(|&c| a.active[c]);
    let covered = active.clone().filter(|&c| map[c] != usize::MAX && pmask[map[c]]).count();
    (active.count() - covered) + (pmask.iter().filter(|&&x| x).count() - covered)
}

struct Entry {
    m: NMatrix,
    /// Epoch of the positions and mask the values were assembled at.
    epoch: u64,
    mask: Vec<bool>,
    /// Order of the last factorisation (the most recent factor preconditions PCG), and the
    /// epoch of the positions it was computed at.
    stamp: u64,
    factor_epoch: u64,
    /// The last $(N + \rho I)^{-1} r$ computed on this pattern (empty: none yet), and whether
    /// it is of the current values.
    w: Vec<f64>,
    w_current: bool,
    /// $P^{-1} r$ of the last constrained PCG on this pattern and mask, and the stamp of the
    /// factor P it was solved with (see [`pcg_on`]).
    pr: Vec<f64>,
    pr_stamp: u64,
    /// Contacts put at the end of an inherited order since the last fresh order.
    appended: usize,
}

/// Contacts beyond a factor's pattern (new since its symbolic analysis) up to which `Pcg`
/// refactorises that pattern at the current positions and borders them (see [`Border`]),
/// instead of analysing the current pattern: a symbolic analysis costs about as much as
/// this many solves.
const REANALYSE_AFTER: usize = 8;
/// An inherited order (new contacts at its end) is replaced by a fresh nested dissection
/// once the contacts appended reach this fraction of the pattern.
const REORDER_FRACTION: f64 = 1.0 / 32.0;

/// Number of contact patterns kept.
const CACHE: usize = 4;

/// The recent contact patterns with their matrices and factors, and the policy that decides
/// how to solve with them.
pub struct Factors {
    policy: SolverPolicy,
    /// Whether a pattern is ordered by METIS's nested dissection when first analysed, not by
    /// AMD: with `pcg`, which keeps each factor long, and under fixed steps, which factorise
    /// each step's pattern several times (3D N = 2000: a step 1.4–1.7× faster by `reuse`).
    dissect: bool,
    /// Fixed steps: `Pcg` iterates only with a factor of the same positions that its border
    /// makes exact (see [`Factors::iterates`]).
    steps: bool,
    entries: Vec<Entry>,
    stamp: u64,
    /// Work since the last factorisation, in flops of PCG iterations: the factorisation
    /// (`NMatrix::factor_cost`), then every PCG iteration; and the number of PCG solves it
    /// served.
    since_flops: f64,
    since_solves: u64,
    /// The latest factor's corrections for the last matrix it preconditioned.
    border: Option<Border>,
    /// Work done so far.
    pub counts: SolveCounts,
}

impl Factors {
    /// No patterns yet, for exact events or (`steps`) fixed steps.
    pub fn new(policy: SolverPolicy, steps: bool) -> Self {
        let dissect = policy == SolverPolicy::Pcg || (steps && policy == SolverPolicy::Reuse);
        Factors { policy, dissect, steps, entries: Vec::new(), stamp: 0, since_flops: 0.0, since_solves: 0, border: None, counts: SolveCounts::default() }
    }

    /// The policy.
    pub fn policy(&self) -> SolverPolicy {
        self.policy
    }

    /// Drops every pattern and factor (the counters stay).
    pub fn clear(&mut self) {
        self.entries.clear();
        self.border = None;
    }

    /// The matrix $N + \rho I$ of the pattern `pairs` with contacts `mask` active, at the
    /// geometry with unit normals `normals` of the positions of `epoch` (assembled unless it
    /// already is). Returns its handle for [`Factors::solve`] and [`Factors::mul`].
    pub fn matrix(&mut self, pairs: &[(u32, u32)], mask: &[bool], normals: &[f64], d: usize, epoch: u64, shift: f64, n_particles: usize) -> usize {
        let j = match self.entries.iter().position(|e| e.m.pairs() == pairs) {
            Some(j) => j,
            None => self.insert(NMatrix::new(pairs, n_particles), u64::MAX, Vec::new()),
        };
        let e = &mut self.entries[j];
        if e.epoch != epoch || e.mask != mask {
            if e.mask != mask {
                if self.policy == SolverPolicy::Refactor {
                    e.m.forget_symbolic();
                }
                e.pr.clear();
            }
            e.m.assemble(normals, d, mask, shift);
            e.epoch = epoch;
            e.mask.clear();
            e.mask.extend_from_slice(mask);
            e.w_current = false;
        }
        j
    }

    /// A new entry for the matrix `m` (assembled at `epoch` with `mask`, or not yet), in
    /// place of the oldest pattern when the cache is full.
    fn insert(&mut self, m: NMatrix, epoch: u64, mask: Vec<bool>) -> usize {
        if self.policy == SolverPolicy::Refactor {
            self.entries.clear();
        }
        if self.entries.len() == CACHE {
            // the oldest pattern, unless it holds the latest factor
            let keep = self.latest();
            let drop = (0..CACHE).find(|&k| Some(k) != keep).unwrap_or(0);
            self.entries.remove(drop);
            // the border stays: its solves are of the latest factor, which stays, and the next
            // border on that factor starts from them
        }
        self.entries.push(Entry { m, epoch, mask, stamp: 0, factor_epoch: u64::MAX, w: Vec::new(), w_current: false, pr: Vec::new(), pr_stamp: 0, appended: 0 });
        self.entries.len() - 1
    }

    /// Keeps the matrix `a` of a [`Factors::solve_aside`], assembled at the positions of
    /// `epoch` with every contact active, as this pattern's matrix if there is none yet and
    /// `a` holds no factor: the cache then holds what [`Factors::matrix`] would build for it
    /// (the same values), and the solves that follow on that network build no pattern again.
    pub fn adopt(&mut self, mut a: NMatrix, epoch: u64) {
        if a.factor_mask.is_some() || self.entries.iter().any(|e| e.m.pairs() == a.pairs()) {
            return;
        }
        a.aside_border = None;
        let mask = a.active.clone();
        self.insert(a, epoch, mask);
    }

    fn factorize(&mut self, j: usize) {
        self.stamp += 1;
        // a pattern factorised many times: a nested dissection pays. Under fixed steps each
        // step's pattern is new but close to the last one's: its order is inherited (each new
        // pair after its neighbours, `inherit_order_near`) until the pairs placed so reach
        // [`REORDER_FRACTION`] of the pattern
        if self.dissect && !self.entries[j].m.is_analysed() && self.entries[j].m.order.is_none() {
            let inherited = self.latest().filter(|&k| self.steps && k != j).and_then(|k| {
                let (a, p) = (&self.entries[j].m, &self.entries[k].m);
                let order = p.order.as_deref()?;
                let beyond = index_map(a.pairs(), p.pairs()).iter().filter(|&&t| t == usize::MAX).count();
                let appended = self.entries[k].appended + beyond;
                ((appended as f64) < REORDER_FRACTION * a.dim() as f64).then(|| (inherit_order_near(order, p.pairs(), a.pairs()), appended))
            });
            let e = &mut self.entries[j];
            let (o, appended) = inherited.unwrap_or_else(|| (e.m.nested_dissection(), 0));
            e.m.set_order(Some(o));
            e.appended = appended;
        }
        let e = &mut self.entries[j];
        self.counts.symbolic += e.m.factorize() as u64;
        self.counts.numeric += 1;
        e.stamp = self.stamp;
        e.factor_epoch = e.epoch;
        self.since_flops = e.m.factor_cost();
        self.since_solves = 0;
    }

    /// The entry whose factor is the most recent.
    fn latest(&self) -> Option<usize> {
        (0..self.entries.len()).filter(|&k| self.entries[k].m.factor_mask.is_some()).max_by_key(|&k| self.entries[k].stamp)
    }

    /// Whether `Pcg` iterates on matrix `j` (not factorised) with the latest factor. Under fixed
    /// steps only when that factor is of the same positions and at most [`BORDER_MAX`]
    /// contacts differ: the bordered factor is then exact and CG ends in an iteration or two
    /// (the rounds of one step's LCP), where a factor of the last step's positions took tens
    /// of iterations a solve.
    fn iterates(&self, j: usize) -> bool {
        let Some(k) = self.latest().filter(|_| self.policy == SolverPolicy::Pcg && !self.entries[j].m.is_factored()) else {
            return false;
        };
        if !self.steps {
            return true;
        }
        if self.entries[k].factor_epoch != self.entries[j].epoch {
            return false;
        }
        changed(&self.entries[j].m, &self.entries[k].m) <= BORDER_MAX
    }

    /// Solves $(N + \rho I) x = b$ in place for matrix `j` (b zero on masked contacts), to
    /// the relative residual `tol` when the policy iterates.
    pub fn solve(&mut self, j: usize, b: &mut [f64], tol: Tol) {
        self.solve_from(j, b, None, tol)
    }

    /// [`Factors::solve`], iterating from the guess `x0` when the policy iterates.
    pub fn solve_from(&mut self, j: usize, b: &mut [f64], x0: Option<&[f64]>, tol: Tol) {
        if self.iterates(j) {
            let before = self.counts;
            if let Some(it) = self.pcg_latest(j, b, x0, tol) {
                self.restart_rule(j, before, &[it], 0);
                return;
            }
            // not converged: a fresh factor, then PCG once more if it is not of `j` itself
            if self.refresh(j) && self.pcg_latest(j, b, x0, tol).is_some() {
                return;
            }
        }
        self.solve_exact(j, b);
    }

    /// PCG on matrix `j` with the latest factor (bordered): the iterations, or `None` (and
    /// `b` unchanged) when there is no factor or PCG does not converge.
    fn pcg_latest(&mut self, j: usize, b: &mut [f64], x0: Option<&[f64]>, tol: Tol) -> Option<usize> {
        self.pcg_latest_columns(j, &mut [b], &[x0], tol)[0]
    }

    /// [`Factors::pcg_latest`] for several right-hand sides at once (see [`pcg`]).
    fn pcg_latest_columns(&mut self, j: usize, bs: &mut [&mut [f64]], x0s: &[Option<&[f64]>], tol: Tol) -> Vec<Option<usize>> {
        let Some(k) = self.latest() else {
            return vec![None; bs.len()];
        };
        let (a, p) = (&self.entries[j].m, &self.entries[k].m);
        let map = if j == k { (0..a.dim()).collect() } else { index_map(a.pairs(), p.pairs()) };
        pcg(a, p, self.entries[k].stamp, &map, &mut self.border, bs, x0s, tol, &mut self.counts)
    }

    /// A factor of the current values of matrix `j` for `Pcg`. If `j`'s pattern has not been
    /// analysed and it has at most [`REANALYSE_AFTER`] active contacts beyond the pattern of
    /// the latest factor, that pattern is refactorised at `j`'s values (its contacts that `j`
    /// lacks masked) and the rest is bordered: no symbolic analysis, and the return is true.
    /// Otherwise `j` is factorised, analysed if it must be with the latest factor's order
    /// inherited (new contacts at its end: no ordering, only the elimination tree) or a fresh
    /// nested dissection. Fixed steps factorise each pattern itself (analysed once a step).
    fn refresh(&mut self, j: usize) -> bool {
        let base = self.latest().filter(|&k| !self.steps && k != j && !self.entries[j].m.is_analysed() && self.entries[k].m.is_analysed());
        if let Some(k) = base {
            let (a, p) = (&self.entries[j].m, &self.entries[k].m);
            let map = index_map(p.pairs(), a.pairs());
            let covered = map.iter().filter(|&&c| c != usize::MAX && a.active[c]).count();
            let beyond = a.active.iter().filter(|&&x| x).count() - covered;
            if beyond <= REANALYSE_AFTER {
                let d = a.d;
                let mut normals = vec![0.0; p.dim() * d];
                let mask: Vec<bool> = map.iter().map(|&c| c != usize::MAX && a.active[c]).collect();
                for (t, &c) in map.iter().enumerate().filter(|&(t, _)| mask[t]) {
                    normals[t * d..t * d + d].copy_from_slice(&a.normals[c * d..c * d + d]);
                }
                let shift = a.shift;
                let e = &mut self.entries[k];
                e.m.assemble(&normals, d, &mask, shift);
                e.epoch = u64::MAX;
                e.mask = mask;
                e.w_current = false;
                self.factorize(k);
                return true;
            }
            let order = p.order.as_deref().map(|o| inherit_order(o, p.pairs(), a.pairs()));
            let appended = self.entries[k].appended + beyond;
            let e = &mut self.entries[j];
            match order {
                Some(o) if (appended as f64) < REORDER_FRACTION * e.m.dim() as f64 => {
                    e.m.set_order(Some(o));
                    e.appended = appended;
                }
                _ => {
                    e.m.set_order(None);
                    e.appended = 0;
                }
            }
        }
        self.factorize(j);
        false
    }

    /// Solves in place with a factor of the current values of matrix `j` (factorised first if
    /// it is not), whatever the policy.
    pub fn solve_exact(&mut self, j: usize, b: &mut [f64]) {
        if !self.entries[j].m.is_factored() {
            self.factorize(j);
        }
        self.entries[j].m.solve_in_place(b);
        self.counts.solves += 1;
    }

    /// After PCG solves on matrix `j` since the counts `before`, of `passes` passes over the
    /// factor each (`own` passes among them outside the CG iterations): refactorises once a
    /// solve cost more than the average solve since the last factorisation, that
    /// factorisation and the border's set-up solves included (a restart rule that minimises
    /// the mean cost while the iterations grow with the staleness).
    fn restart_rule(&mut self, j: usize, before: SolveCounts, passes: &[usize], own: usize) {
        let iteration = self.entries[self.latest().unwrap()].m.iteration_flops();
        self.since_flops += self.setup_flops(before, iteration) - own as f64 * iteration;
        let mut refresh = false;
        for &n in passes {
            let cost = n as f64 * iteration;
            self.since_flops += cost;
            self.since_solves += 1;
            refresh |= cost * self.since_solves as f64 > self.since_flops;
        }
        if refresh {
            self.refresh(j);
        }
    }

    /// Flops of the border's set-up solves since the counts `before` (the solves that were
    /// not PCG iterations), in units of `iteration` flops each.
    fn setup_flops(&self, before: SolveCounts, iteration: f64) -> f64 {
        let setup = (self.counts.solves - before.solves) - (self.counts.pcg_iterations - before.pcg_iterations);
        setup as f64 * iteration
    }

    /// Solves in place with a matrix `a` kept outside the cache (assembled by the caller), by
    /// the policy, without changing which factors are kept or when they are refreshed: the
    /// trajectory does not depend on whether this solve was made.
    pub fn solve_aside(&mut self, a: &mut NMatrix, b: &mut [f64], tol: Tol) {
        if self.policy == SolverPolicy::Pcg && !a.is_factored() {
            // a factor that differs from `a` by more contacts than a border takes would need
            // about as many CG iterations as a factorisation costs (after a collision that
            // opened many contacts, refactorised without them)
            if let Some(k) = self.latest().filter(|&k| changed(a, &self.entries[k].m) <= BORDER_MAX) {
                let p = &self.entries[k].m;
                let map = index_map(a.pairs(), p.pairs());
                // its own border, so that the next solves set theirs up as they would without;
                // a first one starts from a copy of the latest border's solves with this
                // factor (the contacts new since it, at these positions), which it only reads
                let mut border = a.aside_border.take().or_else(|| self.border.clone());
                let ok = pcg(a, p, self.entries[k].stamp, &map, &mut border, &mut [b], &[None], tol, &mut self.counts)[0].is_some();
                a.aside_border = border;
                if ok {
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

    /// Solves each of `cols` with the factor that matrix `j` holds, whatever positions it was
    /// computed at (an approximate inverse, for Newton iterations), two to a pass over it.
    pub fn solve_stale(&mut self, j: usize, cols: &mut [&mut [f64]]) {
        self.entries[j].m.solve_each(cols);
        self.counts.solves += cols.len() as u64;
    }

    /// The contacts of matrix `j`.
    pub fn pairs(&self, j: usize) -> &[(u32, u32)] {
        self.entries[j].m.pairs()
    }

    /// $y = N x$ for matrix `j` (unshifted).
    pub fn mul(&self, j: usize, x: &[f64], y: &mut [f64]) {
        self.entries[j].m.mul(x, y);
    }

    /// [`Factors::solve`] of `b` and of `r` together, the latter ($(N + \rho I)^{-1} r$) kept
    /// once per assembly and started from the last one of this pattern: when both need a
    /// solve, they share every pass over the factor (the direct solve, or each application
    /// of PCG's preconditioner), each column's arithmetic as if it were alone.
    pub fn solve_with_r(&mut self, j: usize, b: &mut [f64], r: &[f64], tol: Tol) -> Vec<f64> {
        if self.entries[j].w_current {
            self.solve(j, b, tol);
            return self.entries[j].w.clone();
        }
        let mut w = r.to_vec();
        let last = std::mem::take(&mut self.entries[j].w);
        let x0 = (last.len() == r.len()).then_some(&last[..]);
        if self.iterates(j) {
            let before = self.counts;
            let its = self.pcg_latest_columns(j, &mut [&mut *b, &mut w], &[None, x0], tol);
            if let [Some(ib), Some(iw)] = its[..] {
                self.restart_rule(j, before, &[ib, iw], 0);
            } else {
                // either did not converge: each on its own, as `solve_from` does
                if its[0].is_none() {
                    self.solve_from(j, b, None, tol);
                }
                if its[1].is_none() {
                    self.solve_from(j, &mut w, x0, tol);
                }
            }
        } else {
            if !self.entries[j].m.is_factored() {
                self.factorize(j);
            }
            self.entries[j].m.solve_each(&mut [b, &mut w]);
            self.counts.solves += 2;
        }
        self.entries[j].w = w.clone();
        self.entries[j].w_current = true;
        w
    }

    /// The solution of $(N + \rho I) x = b - \theta r$ with $r^\top x = s$ for matrix `j` (`b`
    /// and `r` zero on masked contacts): replaces `b` by x and gives θ. `Pcg` iterates on the
    /// constraint itself (see [`pcg_on`]) from the guess `x0`, with the restart rule of
    /// [`Factors::solve`] and without a solve for $(N + \rho I)^{-1} r$; a direct factor solves for both columns,
    /// $x = u - \theta w$ with $\theta = (r^\top u - s)/(r^\top w)$.
    pub fn solve_constrained(&mut self, j: usize, b: &mut [f64], r: &[f64], s: f64, x0: Option<&[f64]>, tol: Tol) -> f64 {
        if self.iterates(j) {
            let before = self.counts;
            if let Some((it, own, theta)) = self.pcg_latest_constrained(j, b, r, s, x0, tol) {
                // the pass for P⁻¹r, if made, is this solve's, not the border's set-up
                self.restart_rule(j, before, &[it + own], own);
                return theta;
            }
            if self.refresh(j) {
                if let Some((_, _, theta)) = self.pcg_latest_constrained(j, b, r, s, x0, tol) {
                    return theta;
                }
            }
        }
        let w = self.solve_with_r(j, b, r, tol);
        let dot = |u: &[f64]| -> f64 { u.iter().zip(r).map(|(u, r)| u * r).sum() };
        let theta = (dot(b) - s) / dot(&w);
        b.iter_mut().zip(&w).for_each(|(x, w)| *x -= theta * w);
        theta
    }

    /// [`pcg_on`] with the constraint on matrix `j` and the latest factor, from the
    /// $P^{-1} r$ of its last call when it was of the same factor, pattern and mask: the
    /// iterations, the passes for $P^{-1} r$ (0 or 1) and θ, or `None` (and `b`
    /// unchanged).
    fn pcg_latest_constrained(&mut self, j: usize, b: &mut [f64], r: &[f64], s: f64, x0: Option<&[f64]>, tol: Tol) -> Option<(usize, usize, f64)> {
        let k = self.latest()?;
        let stamp = self.entries[k].stamp;
        let pr = std::mem::take(&mut self.entries[j].pr);
        let pr = if self.entries[j].pr_stamp == stamp { pr } else { Vec::new() };
        let (a, p) = (&self.entries[j].m, &self.entries[k].m);
        let map = if j == k { (0..a.dim()).collect() } else { index_map(a.pairs(), p.pairs()) };
        let reused = pr.len() == a.dim();
        let mut con = Constraint { r, s, theta: 0.0, pr };
        let it = pcg_on(a, p, stamp, &map, &mut self.border, &mut [b], &[x0], tol, Some(&mut con), &mut self.counts)[0];
        self.entries[j].pr = con.pr;
        self.entries[j].pr_stamp = stamp;
        Some((it?, !reused as usize, con.theta))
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
    fn border_makes_a_factor_exact_for_changed_contacts() {
        // a factor of one network preconditions another with one contact opened and one new:
        // at the same positions the bordered factor is the other's exact inverse, so PCG
        // converges in one iteration, to the dense solution
        let pairs = vec![(0, 1), (0, 3), (0, 5), (1, 2), (1, 4), (1, 5), (2, 3), (2, 5), (3, 4), (4, 5)];
        let normal = |c: usize| {
            let t = 1.3 * c as f64 + 0.2;
            [t.cos(), t.sin()]
        };
        let normals: Vec<f64> = (0..pairs.len()).flat_map(normal).collect();
        let mut p = NMatrix::new(&pairs, 6);
        p.factor(&normals, 2, &vec![true; pairs.len()], 1e-12);
        let mut other = pairs.clone();
        other.push((2, 4));
        other.sort();
        let normals_a: Vec<f64> = other
            .iter()
            .flat_map(|q| pairs.iter().position(|x| x == q).map_or([0.6, 0.8], normal))
            .collect();
        let mask: Vec<bool> = other.iter().map(|&q| q != (1, 4)).collect();
        let mut a = NMatrix::new(&other, 6);
        a.assemble(&normals_a, 2, &mask, 1e-12);
        let map = index_map(a.pairs(), p.pairs());
        let b0: Vec<f64> = (0..other.len()).map(|c| if mask[c] { 1.0 + c as f64 } else { 0.0 }).collect();
        let mut b = b0.clone();
        let (mut border, mut counts) = (None, SolveCounts::default());
        let it = pcg(&a, &p, 1, &map, &mut border, &mut [&mut b], &[None], Tol::REL, &mut counts)[0].unwrap();
        assert_eq!(it, 1, "bordered factor not exact");
        let bd = border.as_ref().unwrap();
        assert!(bd.ok && bd.removed.len() == 1 && bd.new.len() == 1, "ok {} removed {:?} new {:?}", bd.ok, bd.removed, bd.new);
        // against the dense matrix of the active contacts (shifted)
        let act: Vec<usize> = (0..other.len()).filter(|&c| mask[c]).collect();
        let sub: Vec<(u32, u32)> = act.iter().map(|&c| other[c]).collect();
        let subn: Vec<f64> = act.iter().flat_map(|&c| normals_a[2 * c..2 * c + 2].to_vec()).collect();
        let dense = dense_n(&sub, &subn, 2, 6);
        for (r, &c) in act.iter().enumerate() {
            let y: f64 = act.iter().enumerate().map(|(k, &c2)| (dense[r][k] + if r == k { 1e-12 } else { 0.0 }) * b[c2]).sum();
            assert!((y - b0[c]).abs() < 1e-10 * b0[c].abs(), "row {c}: {y} vs {}", b0[c]);
        }
    }

    #[test]
    fn steps_iterate_only_on_a_factor_of_the_same_positions() {
        // the ring of `stale_ring`: within one step's positions, a mask with two contacts
        // opened iterates on the bordered factor (exact: no new factorisation, the direct
        // solution); at the next step's positions fixed steps factorise, exact events iterate
        // first (their restart rule may then refactorise)
        let pairs: Vec<(u32, u32)> = (0..31u32).flat_map(|i| [(i, (i + 1) % 31), (i, (i + 5) % 31)]).filter(|&(i, k)| k == (i + 1) % 31 || i % 2 == 0).map(|(a, b)| (a.min(b), a.max(b))).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        let m = pairs.len();
        let normals_at = |phase: f64| -> Vec<f64> { (0..m).flat_map(|c| { let t = 0.7 * c as f64 + phase * (c as f64).sin(); [t.cos(), t.sin()] }).collect() };
        let all = vec![true; m];
        let mut opened = all.clone();
        opened[3] = false;
        opened[10] = false;
        let rhs = |mask: &[bool]| -> Vec<f64> { (0..m).map(|c| if mask[c] { 1.0 + (c as f64).cos() } else { 0.0 }).collect() };
        let direct = |normals: &[f64], mask: &[bool]| -> Vec<f64> {
            let mut n = NMatrix::new(&pairs, 31);
            n.factor(normals, 2, mask, 1e-12);
            let mut x = rhs(mask);
            n.solve_in_place(&mut x);
            x
        };
        for steps in [true, false] {
            let mut lin = Factors::new(SolverPolicy::Pcg, steps);
            let (n0, n1) = (normals_at(0.0), normals_at(0.05));
            let j = lin.matrix(&pairs, &all, &n0, 2, 1, 1e-12, 31);
            lin.solve(j, &mut rhs(&all), Tol::REL);
            assert_eq!(lin.counts.numeric, 1);
            let j = lin.matrix(&pairs, &opened, &n0, 2, 1, 1e-12, 31);
            let mut x = rhs(&opened);
            lin.solve(j, &mut x, Tol::REL);
            assert_eq!(lin.counts.numeric, 1, "steps {steps}: a factor of the same positions, two contacts opened");
            assert!(lin.counts.pcg_iterations >= 1 && lin.counts.pcg_iterations <= 2, "{:?}", lin.counts);
            let want = direct(&n0, &opened);
            assert!(x.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-10 * b.abs().max(1.0)));
            let j = lin.matrix(&pairs, &all, &n1, 2, 2, 1e-12, 31);
            let mut x = rhs(&all);
            let before = lin.counts;
            lin.solve(j, &mut x, Tol::REL);
            let iterated = lin.counts.pcg_iterations > before.pcg_iterations;
            assert_eq!(iterated, !steps, "steps {steps}: CG on the last positions' factor");
            if steps {
                assert_eq!(lin.counts.numeric, 2);
            }
            let want = direct(&n1, &all);
            assert!(x.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-9 * b.abs().max(1.0)));
        }
    }

    #[test]
    fn an_aside_solve_iterates_only_on_a_factor_a_border_makes_exact() {
        // the ring of `stale_ring`, its latest factor with contacts opened: an aside solve of
        // the whole network iterates on it when a border covers the difference (two opened),
        // and factorises at once when it does not (26 opened: more than BORDER_MAX); both give
        // the direct solution and leave the cache as it was
        let pairs: Vec<(u32, u32)> = (0..31u32).flat_map(|i| [(i, (i + 1) % 31), (i, (i + 5) % 31)]).filter(|&(i, k)| k == (i + 1) % 31 || i % 2 == 0).map(|(a, b)| (a.min(b), a.max(b))).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        let m = pairs.len();
        let normals: Vec<f64> = (0..m).flat_map(|c| { let t = 0.7 * c as f64; [t.cos(), t.sin()] }).collect();
        let all = vec![true; m];
        let b: Vec<f64> = (0..m).map(|c| 1.0 + (c as f64).cos()).collect();
        let mut direct = NMatrix::new(&pairs, 31);
        direct.factor(&normals, 2, &all, 1e-12);
        let mut want = b.clone();
        direct.solve_in_place(&mut want);
        for opened in [2, BORDER_MAX + 2] {
            assert!(opened < m);
            let mask: Vec<bool> = (0..m).map(|c| c % (m / opened) != 0 || c / (m / opened) >= opened).collect();
            assert_eq!(mask.iter().filter(|&&a| !a).count(), opened);
            let mut lin = Factors::new(SolverPolicy::Pcg, false);
            let j = lin.matrix(&pairs, &mask, &normals, 2, 1, 1e-12, 31);
            lin.solve_exact(j, &mut vec![0.0; m]);
            let before = lin.counts;
            let mut a = NMatrix::new(&pairs, 31);
            a.assemble(&normals, 2, &all, 1e-12);
            let mut x = b.clone();
            lin.solve_aside(&mut a, &mut x, Tol::REL);
            let (numeric, iterations) = (lin.counts.numeric - before.numeric, lin.counts.pcg_iterations - before.pcg_iterations);
            if opened <= BORDER_MAX {
                assert!(numeric == 0 && iterations >= 1, "{opened} opened: {:?}", lin.counts);
            } else {
                assert!(numeric == 1 && iterations == 0, "{opened} opened: {:?}", lin.counts);
            }
            assert!(x.iter().zip(&want).all(|(x, w)| (x - w).abs() < 1e-9 * w.abs().max(1.0)), "{opened} opened");
            assert_eq!(lin.latest(), Some(j));
            assert_eq!(lin.entries[j].m.factor_mask.as_deref(), Some(&mask[..]));
        }
    }

    /// A ring of 31 disks with chords (fewer contacts than degrees of freedom: N regular), and
    /// two factors of it at other normals: the stale preconditioner, and the matrix (factored
    /// too, for a direct solve to compare with).
    fn stale_ring() -> (NMatrix, NMatrix) {
        let pairs: Vec<(u32, u32)> = (0..31u32).flat_map(|i| [(i, (i + 1) % 31), (i, (i + 5) % 31)]).filter(|&(i, k)| k == (i + 1) % 31 || i % 2 == 0).map(|(a, b)| (a.min(b), a.max(b))).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        let m = pairs.len();
        let normals_at = |phase: f64| -> Vec<f64> { (0..m).flat_map(|c| { let t = 0.7 * c as f64 + phase * (c as f64).sin(); [t.cos(), t.sin()] }).collect() };
        let all = vec![true; m];
        let mut p = NMatrix::new(&pairs, 31);
        p.factor(&normals_at(0.0), 2, &all, 1e-12);
        let mut a = NMatrix::new(&pairs, 31);
        a.factor(&normals_at(0.05), 2, &all, 1e-12);
        (p, a)
    }

    #[test]
    fn two_columns_at_once_are_each_solved_as_alone() {
        // fewer contacts than degrees of freedom (N regular); a stale preconditioner (other
        // normals), so that PCG iterates; and a guess for one
        // column only, so that the two converge at different iterations
        let (p, a) = stale_ring();
        let (m, map): (usize, Vec<usize>) = (a.dim(), (0..a.dim()).collect());
        let b1: Vec<f64> = (0..m).map(|c| (c as f64).sin() + 2.0).collect();
        let b2: Vec<f64> = (0..m).map(|c| (c as f64 * 0.3).cos()).collect();
        let alone = |b: &[f64], x0: Option<&[f64]>| {
            let (mut border, mut counts) = (None, SolveCounts::default());
            let mut x = b.to_vec();
            let it = pcg(&a, &p, 1, &map, &mut border, &mut [&mut x], &[x0], Tol::REL, &mut counts)[0].unwrap();
            (x, it)
        };
        let guess: Vec<f64> = alone(&b2, None).0.iter().enumerate().map(|(c, v)| v * (1.0 + 1e-6 * (c as f64).sin())).collect();
        let ((x1, i1), (x2, i2)) = (alone(&b1, None), alone(&b2, Some(&guess)));
        assert!(i1 > 2 && i1 != i2, "iterations {i1} {i2}");
        let (mut y1, mut y2) = (b1.clone(), b2.clone());
        let (mut border, mut counts) = (None, SolveCounts::default());
        let its = pcg(&a, &p, 1, &map, &mut border, &mut [&mut y1, &mut y2], &[None, Some(&guess)], Tol::REL, &mut counts);
        assert_eq!(its, vec![Some(i1), Some(i2)]);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&y1), bits(&x1));
        assert_eq!(bits(&y2), bits(&x2));
        // and each is the solution
        for (x, b) in [(&y1, &b1), (&y2, &b2)] {
            let mut ax = vec![0.0; m];
            a.mul(x, &mut ax);
            let res = ax.iter().zip(x).zip(b).map(|((ax, x), b)| (ax + 1e-12 * x - b).abs()).fold(0.0, f64::max);
            assert!(res < 1e-10, "residual {res}");
        }
    }

    #[test]
    fn projected_pcg_solves_the_constrained_system() {
        // a stale factor (other normals) preconditions the constrained solve; its solution
        // against the direct one of the same system: x = u − θ w, θ = (rᵀu − s)/(rᵀw)
        let (p, a) = stale_ring();
        let (m, map): (usize, Vec<usize>) = (a.dim(), (0..a.dim()).collect());
        let b: Vec<f64> = (0..m).map(|c| (c as f64).sin() + 0.5).collect();
        let r: Vec<f64> = (0..m).map(|c| 1.0 + 0.1 * (c as f64 * 0.3).cos()).collect();
        let s = 3.0;
        let (mut u, mut w) = (b.clone(), r.clone());
        a.solve_in_place(&mut u);
        a.solve_in_place(&mut w);
        let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(x, y)| x * y).sum::<f64>();
        let theta = (dot(&r, &u) - s) / dot(&r, &w);
        let direct: Vec<f64> = u.iter().zip(&w).map(|(u, w)| u - theta * w).collect();
        let (mut border, mut counts) = (None, SolveCounts::default());
        let mut x = b.clone();
        let mut con = Constraint { r: &r, s, theta: f64::NAN, pr: Vec::new() };
        let it = pcg_on(&a, &p, 1, &map, &mut border, &mut [&mut x], &[None], Tol::REL, Some(&mut con), &mut counts)[0].unwrap();
        assert!(it > 1, "iterations {it}");
        assert!((dot(&r, &x) - s).abs() < 1e-12 * s, "constraint {} vs {s}", dot(&r, &x));
        assert!((con.theta - theta).abs() < 1e-10 * theta.abs(), "θ {} vs {theta}", con.theta);
        let err = x.iter().zip(&direct).map(|(x, d)| (x - d).abs()).fold(0.0, f64::max);
        let scale = direct.iter().fold(0.0f64, |m, d| m.max(d.abs()));
        assert!(err < 1e-10 * scale, "error {err} of {scale}");
        // the same system for a constraint vector moved by 1e-3, from the P⁻¹r of the solve
        // above: no pass for P⁻¹r, and the direct solution of the new system
        let r2: Vec<f64> = r.iter().enumerate().map(|(c, v)| v + 1e-3 * (c as f64).cos()).collect();
        let mut w2 = r2.clone();
        a.solve_in_place(&mut w2);
        let theta2 = (dot(&r2, &u) - s) / dot(&r2, &w2);
        let direct2: Vec<f64> = u.iter().zip(&w2).map(|(u, w)| u - theta2 * w).collect();
        let mut x2 = b.clone();
        let mut con2 = Constraint { r: &r2, s, theta: f64::NAN, pr: std::mem::take(&mut con.pr) };
        let passes = counts.solves;
        let it2 = pcg_on(&a, &p, 1, &map, &mut border, &mut [&mut x2], &[None], Tol::REL, Some(&mut con2), &mut counts)[0].unwrap();
        assert_eq!(counts.solves - passes, it2 as u64, "a pass per iteration, none for P⁻¹r");
        assert!((dot(&r2, &x2) - s).abs() < 1e-12 * s, "constraint {} vs {s}", dot(&r2, &x2));
        assert!((con2.theta - theta2).abs() < 1e-10 * theta2.abs(), "θ {} vs {theta2}", con2.theta);
        let err = x2.iter().zip(&direct2).map(|(x, d)| (x - d).abs()).fold(0.0, f64::max);
        assert!(err < 1e-10 * scale, "error {err} of {scale} from an earlier P⁻¹r");
    }

    #[test]
    fn nested_dissection_is_a_permutation_and_repeatable() {
        let pairs: Vec<(u32, u32)> = (0..40u32).flat_map(|i| [(i, i + 1), (i, (i + 7) % 41)]).map(|(a, b)| (a.min(b), a.max(b))).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        let m = NMatrix::new(&pairs, 41);
        let o = m.nested_dissection();
        assert_eq!(o, m.nested_dissection());
        let mut sorted = o.clone();
        sorted.sort();
        assert_eq!(sorted, (0..pairs.len()).collect::<Vec<_>>());
    }

    #[test]
    fn an_inherited_order_puts_new_contacts_after_their_neighbours() {
        // a chain's nested dissection, then the pattern of the next step: two contacts gone,
        // two new (one touching particle 20, one touching no kept contact's particles)
        let old: Vec<(u32, u32)> = (0..40u32).flat_map(|i| [(i, i + 1), (i, (i + 7) % 41)]).map(|(a, b)| (a.min(b), a.max(b))).collect::<std::collections::BTreeSet<_>>().into_iter().collect();
        let order = NMatrix::new(&old, 41).nested_dissection();
        let mut new: Vec<(u32, u32)> = old.iter().copied().filter(|&p| p != (3, 4) && p != (10, 17)).chain([(20, 22), (41, 42)]).collect();
        new.sort();
        let o = inherit_order_near(&order, &old, &new);
        let mut sorted = o.clone();
        sorted.sort();
        assert_eq!(sorted, (0..new.len()).collect::<Vec<_>>(), "a permutation");
        let at = |p: (u32, u32)| o.iter().position(|&c| new[c] == p).unwrap();
        // the kept contacts in their old relative order
        let kept: Vec<(u32, u32)> = order.iter().map(|&t| old[t]).filter(|p| new.contains(p)).collect();
        assert_eq!(kept, o.iter().map(|&c| new[c]).filter(|p| old.contains(p)).collect::<Vec<_>>());
        // (20, 22) right after the last kept contact of particle 20 or 22
        let last = kept.iter().rposition(|&(i, k)| [i, k].iter().any(|x| *x == 20 || *x == 22)).unwrap();
        assert_eq!(at((20, 22)), at(kept[last]) + 1);
        assert_eq!(at((41, 42)), 0, "no neighbour: first");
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
