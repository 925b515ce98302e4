//! Sparse Cholesky of the contact matrix $N = S S^\top$ on faer.
//!
//! The symbolic analysis (AMD ordering, elimination tree, supernodes) depends only on the
//! contact network, so it is done once per network and reused for every numeric
//! factorisation while only the contact normals change.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::{LltParams, LltRegularization};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side, Spec};

/// Pivots of $N$ (whose diagonal is 2) below this are treated as redundant constraints.
pub const PIVOT_EPSILON: f64 = 1e-14;
/// Value given to a redundant pivot: large, so that the redundant contact decouples and
/// carries (almost) no force, which is how a singular $N$ is solved (see `NMatrix::factor`).
pub const PIVOT_DELTA: f64 = 1e14;

/// One entry of the lower triangle of $N$: `sign * n[a] . n[b]` (diagonal: `a == b`, value 2).
#[derive(Clone, Copy, Debug)]
struct Fill {
    a: u32,
    b: u32,
    sign: f64,
}

/// The contact matrix $N$ of one contact network: its pattern, symbolic factor and, after
/// [`NMatrix::factor`], its numeric Cholesky factor.
pub struct NMatrix {
    pairs: Vec<(u32, u32)>,
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    fill: Vec<Fill>,
    values: Vec<f64>,
    symbolic: Option<SymbolicCholesky<usize>>,
    l_values: Vec<f64>,
    buffer: MemBuffer,
    factored: bool,
    shift: f64,
    active: Vec<bool>,
    /// Symbolic analyses done since creation (a counter for benchmarks and tests).
    pub n_symbolic: u64,
    /// Numeric factorisations done since creation.
    pub n_numeric: u64,
    /// Triangular solve pairs done since creation.
    pub n_solves: u64,
}

impl NMatrix {
    /// The pattern and symbolic factor of $N$ for the contacts `pairs` (particle indices `(i, k)`).
    pub fn new(pairs: &[(u32, u32)], n_particles: usize) -> Self {
        let m = pairs.len();
        // incidence: for each particle, the contacts touching it with their sign in S
        let mut inc: Vec<Vec<(u32, f64)>> = vec![Vec::new(); n_particles];
        for (c, &(i, k)) in pairs.iter().enumerate() {
            inc[i as usize].push((c as u32, -1.0));
            inc[k as usize].push((c as u32, 1.0));
        }
        // (col, row, fill) with row >= col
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
            fill.push(Fill {
                a: col,
                b: row,
                sign,
            });
        }
        for j in 0..m {
            col_ptr[j + 1] += col_ptr[j];
        }
        let mut this = NMatrix {
            pairs: pairs.to_vec(),
            col_ptr,
            row_idx,
            values: vec![0.0; fill.len()],
            fill,
            symbolic: None,
            l_values: Vec::new(),
            buffer: MemBuffer::new(StackReq::empty()),
            factored: false,
            shift: 0.0,
            active: Vec::new(),
            n_symbolic: 0,
            n_numeric: 0,
            n_solves: 0,
        };
        if m > 0 {
            let sym = factorize_symbolic_cholesky(
                this.pattern(),
                Side::Lower,
                SymmetricOrdering::Amd,
                CholeskySymbolicParams::default(),
            )
            .expect("symbolic Cholesky of the contact matrix");
            let req = sym
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Spec::<LltParams, f64>::default())
                .or(sym.solve_in_place_scratch::<f64>(1, Par::Seq));
            this.buffer = MemBuffer::new(req);
            this.l_values = vec![0.0; sym.len_val()];
            this.symbolic = Some(sym);
            this.n_symbolic += 1;
        }
        this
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

    /// Number of stored entries of the Cholesky factor.
    pub fn nnz_factor(&self) -> usize {
        self.l_values.len()
    }

    /// Fills $N$ from the contact normals (`normals[c]` is $n_c$, flat, `d` components each)
    /// and factorises it numerically. Contacts with `mask[c] == false` are decoupled (unit
    /// diagonal, no coupling), so that a network with contacts removed reuses the symbolic
    /// factor of the full pattern; right-hand sides must be zero there.
    ///
    /// A singular $N$ (redundant contacts, states of self-stress) has pivots that vanish up to
    /// round-off. These are replaced by [`PIVOT_DELTA`], which drops the redundant constraint:
    /// the solution is then one valid force set among many (forces on redundant contacts ≈ 0)
    /// and the velocities, which are unique, are exact.
    ///
    /// `shift` is added to the diagonal of the active contacts: the factor is of $N + \rho I$,
    /// which is positive definite even where $N$ is singular (see the proximal solves of the
    /// engine). [`NMatrix::mul`] multiplies by the unshifted $N$.
    pub fn factor(&mut self, normals: &[f64], d: usize, mask: &[bool], shift: f64) {
        self.factored = false;
        self.shift = shift;
        self.active.clear();
        self.active.extend_from_slice(mask);
        let m = self.pairs.len();
        if m == 0 {
            self.factored = true;
            return;
        }
        for (v, f) in self.values.iter_mut().zip(&self.fill) {
            if !(mask[f.a as usize] && mask[f.b as usize]) {
                *v = if f.a == f.b { 1.0 } else { 0.0 };
                continue;
            }
            let (a, b) = (f.a as usize * d, f.b as usize * d);
            let dot: f64 = (0..d).map(|x| normals[a + x] * normals[b + x]).sum();
            *v = if f.a == f.b { 2.0 * dot + shift } else { f.sign * dot };
        }
        let sym = self.symbolic.as_ref().expect("symbolic factor");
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
            MemStack::new(&mut self.buffer),
            Spec::default(),
        )
        .expect("regularised LLT cannot fail");
        self.factored = true;
        self.n_numeric += 1;
    }

    /// Solves $N x = b$ in place with the current factor.
    pub fn solve_in_place(&mut self, b: &mut [f64]) {
        assert!(self.factored, "solve before factor");
        let m = self.pairs.len();
        if m == 0 {
            return;
        }
        let sym = self.symbolic.as_ref().unwrap();
        LltRef::new(sym, &self.l_values).solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(b, m, 1),
            Par::Seq,
            MemStack::new(&mut self.buffer),
        );
        self.n_solves += 1;
    }

    /// $y = N x$ with the current values, without the shift (masked contacts: $y_c = x_c$).
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        for (j, w) in self.col_ptr.windows(2).enumerate() {
            for e in w[0]..w[1] {
                let i = self.row_idx[e];
                let v = if i == j && self.active[i] { self.values[e] - self.shift } else { self.values[e] };
                y[i] += v * x[j];
                if i != j {
                    y[j] += v * x[i];
                }
            }
        }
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
