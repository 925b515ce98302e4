//! The latest factor of $N$ made into an exact preconditioner of another contact set (docs/algorithm.md,
//! Linear algebra; Woodbury updates): contacts opened since are eliminated through their columns of the
//! factor's inverse, contacts new since border it with their rows of N and a Schur
//! complement.

use super::{NMatrix, SolveCounts};

/// Contacts beyond which a factor is not bordered (see [`Border`]): each costs one solve to
/// set up and a dot product per application.
pub(super) const BORDER_MAX: usize = 24;
/// Largest $\langle t|F^{-1}|t\rangle$ of a removed contact, and largest ratio of a new
/// contact's diagonal to its Schur pivot, for which the factor is bordered: beyond, the
/// correction is near a state of self-stress and would carry its 1/ρ round-off.
const SCHUR_LIMIT: f64 = 1e6;

/// The factor of one contact network made into an exact preconditioner of another, up to the
/// positions it was computed at (docs/algorithm.md, Linear algebra: Woodbury updates). Contacts that the factor has
/// and the matrix lacks (opened since) are eliminated through their columns of the inverse
/// (a Schur complement of the factor's inverse); contacts the matrix has beyond the factor
/// (new since) border it with their rows of the matrix at set-up and the Schur complement
/// $C - B^\top F^{-1} B$. A collision or an opening then costs CG no more iterations than a
/// step of the positions, and the factor lasts until the positions have moved on.
#[derive(Clone)]
pub(super) struct Border {
    /// The factor (its stamp), and the pattern and active contacts of the matrix it was
    /// built for (indices below are into that pattern).
    stamp: u64,
    pairs: Vec<(u32, u32)>,
    active: Vec<bool>,
    /// Whether the set-up succeeded (otherwise new contacts get their diagonal and opened
    /// ones a zero right-hand side).
    pub(super) ok: bool,
    /// Contacts of the factor that the matrix lacks (indices in the factor), $F^{-1} e_t$
    /// for each, and the Cholesky factor of $G = E_R^\top F^{-1} E_R$ (row-major).
    pub(super) removed: Vec<usize>,
    zr: Vec<Vec<f64>>,
    g: Vec<f64>,
    /// Contacts of the matrix beyond the factor (indices in the matrix), their couplings
    /// to the covered contacts (index in the factor, value), $Y = F_{II}^{-1} B$ in the
    /// factor's space, and the Cholesky factor of $S = C - B^\top Y$ (row-major).
    pub(super) new: Vec<usize>,
    pub(super) rows: Vec<Vec<(usize, f64)>>,
    pub(super) y: Vec<Vec<f64>>,
    pub(super) s: Vec<f64>,
    /// The solves with the factor so far, kept for the next set-up on the same factor.
    columns: Columns,
}

/// Solves with one factor for [`Border`]: $F^{-1} e_t$ of removed contacts t, and
/// $F^{-1} B_w$ of new contacts w with the rows $B_w$ they were computed for.
#[derive(Clone, Default)]
struct Columns {
    removed: Vec<(usize, Vec<f64>)>,
    new: Vec<((u32, u32), Vec<(usize, f64)>, Vec<f64>)>,
}

/// In-place Cholesky factor (lower, row-major) of the n × n SPD matrix `a`; false if a
/// pivot is not positive.
fn dense_cholesky(a: &mut [f64], n: usize) -> bool {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut v = a[i * n + j];
            for k in 0..j {
                v -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = v / d;
        }
    }
    true
}

/// Solves $L L^\top x = b$ in place with the factor of [`dense_cholesky`].
pub(super) fn dense_cholesky_solve(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let mut v = b[i];
        for k in 0..i {
            v -= l[i * n + k] * b[k];
        }
        b[i] = v / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut v = b[i];
        for k in i + 1..n {
            v -= l[k * n + i] * b[k];
        }
        b[i] = v / l[i * n + i];
    }
}

/// Solves every vector of `cols` in place with the factor of `p` (see [`NMatrix::solve_each`]).
fn solve_all(p: &NMatrix, cols: &mut [Vec<f64>], counts: &mut SolveCounts) {
    p.solve_each(&mut cols.iter_mut().map(|c| c.as_mut_slice()).collect::<Vec<_>>());
    counts.solves += cols.len() as u64;
}

impl Border {
    pub(super) fn matches(&self, a: &NMatrix, stamp: u64) -> bool {
        self.stamp == stamp && self.active == a.active && self.pairs == a.pairs
    }

    /// The corrections of factor `p` (stamp `stamp`) for matrix `a` (`map[c]`: contact c's
    /// index in `p`, or `usize::MAX`), reusing the solves of `prev` where it is of the same
    /// factor.
    pub(super) fn new(a: &NMatrix, p: &NMatrix, map: &[usize], stamp: u64, prev: Option<Border>, counts: &mut SolveCounts) -> Border {
        let pmask = p.factor_mask.as_deref().unwrap_or(&[]);
        let covered = |c: usize| map[c] != usize::MAX && pmask[map[c]];
        let mut hit = vec![false; p.dim()];
        let mut new = Vec::new();
        for c in (0..a.dim()).filter(|&c| a.active[c]) {
            if covered(c) {
                hit[map[c]] = true;
            } else {
                new.push(c);
            }
        }
        let removed: Vec<usize> = (0..p.dim()).filter(|&t| pmask[t] && !hit[t]).collect();
        let columns = prev.filter(|b| b.stamp == stamp).map_or_else(Columns::default, |b| b.columns);
        let mut b = Border { stamp, pairs: a.pairs.clone(), active: a.active.clone(), ok: false, removed, zr: Vec::new(), g: Vec::new(), new, rows: Vec::new(), y: Vec::new(), s: Vec::new(), columns };
        let (nr, nw) = (b.removed.len(), b.new.len());
        if nr + nw == 0 {
            b.ok = true;
            return b;
        }
        if nr + nw > BORDER_MAX {
            return b;
        }
        let missing: Vec<usize> = b.removed.iter().cloned().filter(|&t| !b.columns.removed.iter().any(|x| x.0 == t)).collect();
        let mut zs: Vec<Vec<f64>> = missing
            .iter()
            .map(|&t| {
                let mut z = vec![0.0; p.dim()];
                z[t] = 1.0;
                z
            })
            .collect();
        solve_all(p, &mut zs, counts);
        b.columns.removed.extend(missing.into_iter().zip(zs));
        for &t in &b.removed {
            b.zr.push(b.columns.removed.iter().find(|x| x.0 == t).unwrap().1.clone());
        }
        b.g = (0..nr * nr).map(|x| b.zr[x / nr][b.removed[x % nr]]).collect();
        // near a state of self-stress through a removed contact (G ~ 1/ρ) the elimination
        // cancels catastrophically: the factor is then used without it
        if (0..nr).any(|t| !(b.g[t * nr + t] < SCHUR_LIMIT)) || !dense_cholesky(&mut b.g, nr) {
            return b;
        }
        // the border's rows, at the values of their first set-up on this factor: couplings to
        // covered contacts, and among the new ones at the current values
        let mut slot = vec![usize::MAX; a.dim()];
        for (w, &c) in b.new.iter().enumerate() {
            slot[c] = w;
        }
        let mut cmat = vec![0.0; nw * nw];
        let mut rows = vec![Vec::new(); nw];
        for (w, &c) in b.new.iter().enumerate() {
            cmat[w * nw + w] = a.diag(c);
        }
        for (j, col) in a.col_ptr.windows(2).enumerate() {
            for e in col[0] + 1..col[1] {
                let i = a.row_idx[e];
                if !(a.active[i] && a.active[j]) || (slot[i] == usize::MAX && slot[j] == usize::MAX) {
                    continue;
                }
                let v = a.values[e];
                match (slot[i], slot[j]) {
                    (wi, wj) if wi != usize::MAX && wj != usize::MAX => {
                        cmat[wi * nw + wj] = v;
                        cmat[wj * nw + wi] = v;
                    }
                    (wi, _) if wi != usize::MAX => rows[wi].push((map[j], v)),
                    (_, wj) => rows[wj].push((map[i], v)),
                }
            }
        }
        let missing: Vec<usize> = (0..nw).filter(|&w| !b.columns.new.iter().any(|x| x.0 == a.pairs[b.new[w]])).collect();
        let mut ys: Vec<Vec<f64>> = missing
            .iter()
            .map(|&w| {
                let mut y = vec![0.0; p.dim()];
                for &(t, v) in &rows[w] {
                    y[t] = v;
                }
                y
            })
            .collect();
        solve_all(p, &mut ys, counts);
        for (w, y) in missing.into_iter().zip(ys) {
            b.columns.new.push((a.pairs[b.new[w]], rows[w].clone(), y));
        }
        for w in 0..nw {
            let pair = a.pairs[b.new[w]];
            let (full, mut y) = b.columns.new.iter().find(|x| x.0 == pair).map(|x| (x.1.clone(), x.2.clone())).unwrap();
            // F^{-1} [B; 0] on the covered contacts: the couplings to removed ones taken out
            for (t, z) in b.removed.iter().zip(&b.zr) {
                if let Some(&(_, v)) = full.iter().find(|e| e.0 == *t) {
                    y.iter_mut().zip(z).for_each(|(y, z)| *y -= v * z);
                }
            }
            let row: Vec<(usize, f64)> = full.into_iter().filter(|&(t, _)| hit[t]).collect();
            b.eliminate(&mut y);
            b.rows.push(row);
            b.y.push(y);
        }
        b.s = cmat;
        for w in 0..nw {
            for w2 in 0..nw {
                b.s[w * nw + w2] -= b.rows[w].iter().map(|&(t, v)| v * b.y[w2][t]).sum::<f64>();
            }
        }
        // a new contact that closes a state of self-stress (S ~ ρ) is not bordered either
        let diag: Vec<f64> = (0..nw).map(|w| b.s[w * nw + w]).collect();
        b.ok = dense_cholesky(&mut b.s, nw) && (0..nw).all(|w| b.s[w * nw + w].powi(2) > diag[w] / SCHUR_LIMIT);
        b
    }

    /// $x \leftarrow x - Z_R G^{-1} x_R$: from $F^{-1}[r; 0]$ to the inverse of the factor's
    /// matrix without the removed contacts.
    pub(super) fn eliminate(&self, x: &mut [f64]) {
        let nr = self.removed.len();
        if nr == 0 {
            return;
        }
        let mut g: Vec<f64> = self.removed.iter().map(|&t| x[t]).collect();
        dense_cholesky_solve(&self.g, nr, &mut g);
        for (z, gv) in self.zr.iter().zip(&g) {
            x.iter_mut().zip(z).for_each(|(x, z)| *x -= gv * z);
        }
        for &t in &self.removed {
            x[t] = 0.0;
        }
    }
}
