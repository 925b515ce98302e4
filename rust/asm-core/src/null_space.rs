//! States of self-stress of a contact network (the null space of $N = S S^\top$) and the
//! minimum-norm rule that pins the forces along them.
//!
//! On a singular $N$ the velocities are unique but the forces are not: any state of
//! self-stress $z$ ($S^\top z = 0$) can be added. The engine reports, at every state, the
//! solution of least norm: $\min |f|^2$ over $f = f_0 + Z c \ge 0$, with $Z$ an orthonormal
//! basis of the self-stresses that leave the constraints of the ensemble unchanged (at
//! constant pressure, those with $\langle r|z\rangle = 0$: a self-stress that carries
//! pressure has its amplitude fixed by the target).
//!
//! $Z$ is found by inverse iteration with the factor of $N + \rho I$, which amplifies null
//! directions by $1/\rho$ over the rest of the spectrum, and each vector is accepted only if
//! $|S^\top z| \le$ [`NULL_TOL`]: a near-singular but regular $N$ has no null vector.

use nalgebra::{DMatrix, DVector};

/// A unit vector $z$ is a state of self-stress when $|S^\top z|$ is below this: round-off of
/// an exact null vector is ~1e-14, while the smallest nonzero eigenvalue of $N$ seen near
/// jamming (2e-8 at N = 64, p = 1e4) gives $|S^\top z| \ge 1e-4$.
pub const NULL_TOL: f64 = 1e-12;
/// A probe $x$ has a null component when $\rho |(N + \rho I)^{-1} x| / |x|$ is above this
/// (at most $\rho / \lambda_{min}$, ≤ 1e-4 near jamming, without one; about $1/\sqrt{m}$ with).
const PROBE_TOL: f64 = 1e-3;
/// Relative residual to which a probe is solved. The residual r of y bounds what a null
/// direction leaves of the probe's part x₀ along it: $\rho |y| \ge |x_0| - |r|$, so a probe with
/// $|x_0| > (\text{PROBE\_TOL} + \text{this})|x|$ is still seen (typically $|x_0| \approx |x|/\sqrt{m}$,
/// 0.013 at m = 5500), and without one the solve's error adds at most $\rho\,|r|/\lambda_{min}$.
pub(crate) const PROBE_SOLVE_TOL: f64 = 1e-6;
/// A combination of states of self-stress with $|\langle r|z\rangle|$ below this times $|r|$
/// carries no pressure (see [`orthogonal_to`]).
const PRESSURE_FREE: f64 = 1e-6;
/// Inverse iterations per vector before it is given up as not null.
const MAX_ITER: usize = 6;

/// What the search needs of the engine: solves with the factor, and $|S^\top x|^2$.
pub(crate) trait NullOps {
    /// $x \leftarrow (N + \rho I)^{-1} x$, to round-off (inverse iteration amplifies null
    /// directions by 1/ρ only if the other directions are solved exactly).
    fn solve(&mut self, x: &mut [f64]);
    /// $x \leftarrow (N + \rho I)^{-1} x$ to [`PROBE_SOLVE_TOL`]: enough to tell whether a probe
    /// has a null component.
    fn probe_solve(&mut self, x: &mut [f64]) {
        self.solve(x)
    }
    /// $|S^\top x|^2$ (particle space).
    fn st_norm2(&self, x: &[f64]) -> f64;
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn normalise(v: &mut [f64]) -> f64 {
    let n = dot(v, v).sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
    n
}

/// Removes the components along the orthonormal `basis` (twice: a solve re-injects them at
/// the round-off amplified by 1/ρ).
fn orthogonalise(v: &mut [f64], basis: &[Vec<f64>]) {
    for _ in 0..2 {
        for z in basis {
            let a = dot(v, z);
            v.iter_mut().zip(z).for_each(|(x, z)| *x -= a * z);
        }
    }
}

/// A deterministic pseudo-random probe over the active contacts: a hash of each pair, so that
/// it depends on the network alone, not on the run's history.
fn probe(pairs: &[(u32, u32)], mask: &[bool], salt: u64) -> Vec<f64> {
    pairs
        .iter()
        .zip(mask)
        .map(|(&(i, k), &a)| {
            if !a {
                return 0.0;
            }
            // splitmix64
            let mut h = ((i as u64) << 32 | k as u64) ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
            h = (h ^ (h >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            h = (h ^ (h >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            h ^= h >> 31;
            (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}

/// Inverse iteration of `v` (orthogonal to `basis`) until it is a null vector; returns
/// whether it became one (`v` is then unit and orthogonal to `basis`).
fn purify(ops: &mut impl NullOps, v: &mut [f64], basis: &[Vec<f64>]) -> bool {
    for _ in 0..MAX_ITER {
        ops.solve(v);
        orthogonalise(v, basis);
        if normalise(v) == 0.0 || !v.iter().all(|x| x.is_finite()) {
            return false;
        }
        if ops.st_norm2(v) <= NULL_TOL * NULL_TOL {
            return true;
        }
    }
    false
}

/// An orthonormal basis of the states of self-stress of the active contacts (`mask`) of
/// `pairs`. `previous` is the basis of the same network at nearby positions, if known: its
/// vectors are refined (the number of self-stresses of a network does not change as it
/// moves); otherwise, or if refining fails, probes find them one by one.
pub(crate) fn null_basis(ops: &mut impl NullOps, pairs: &[(u32, u32)], mask: &[bool], rho: f64, previous: Option<&[Vec<f64>]>) -> Vec<Vec<f64>> {
    let mut basis: Vec<Vec<f64>> = Vec::new();
    if let Some(prev) = previous {
        for z in prev {
            let mut v = z.clone();
            orthogonalise(&mut v, &basis);
            if normalise(&mut v) > 0.0 && purify(ops, &mut v, &basis) {
                basis.push(v);
            } else {
                basis.clear();
                break;
            }
        }
        if basis.len() == prev.len() {
            return basis;
        }
    }
    let n_active = mask.iter().filter(|&&a| a).count();
    for salt in 0u64.. {
        if basis.len() >= n_active {
            break;
        }
        let mut x = probe(pairs, mask, salt);
        orthogonalise(&mut x, &basis);
        let xn = normalise(&mut x);
        if xn == 0.0 {
            break;
        }
        let mut y = x;
        ops.probe_solve(&mut y);
        orthogonalise(&mut y, &basis);
        if rho * dot(&y, &y).sqrt() <= PROBE_TOL {
            break;
        }
        normalise(&mut y);
        if !purify(ops, &mut y, &basis) {
            break;
        }
        basis.push(y);
    }
    basis
}

/// The part of the orthonormal `basis` orthogonal to `r` (a self-stress with
/// $\langle r|z\rangle \ne 0$ carries pressure), orthonormal again.
pub(crate) fn orthogonal_to(basis: Vec<Vec<f64>>, r: &[f64]) -> Vec<Vec<f64>> {
    let t: Vec<f64> = basis.iter().map(|z| dot(z, r)).collect();
    let tn = dot(&t, &t).sqrt();
    // a self-stress that does not wrap the box has ⟨r|z⟩ = 0 exactly, one that does has it of
    // the order of |r|/√m; the computed z carries an error of about NULL_TOL over the next
    // singular value of S (1e-12 / 1e-3 seen near jamming), so the line between them is drawn
    // far from both (1e-12 here misread a local self-stress, ⟨r|z⟩ = 2e-13 |r| exactly and
    // 1e-12 in the engine's z, as carrying pressure, and left its part of the forces free)
    if tn <= PRESSURE_FREE * dot(r, r).sqrt() {
        return basis;
    }
    // u = Σ t_i z_i / |t| is the direction to drop; the rest of the span stays
    let m = r.len();
    let mut u = vec![0.0; m];
    for (z, ti) in basis.iter().zip(&t) {
        u.iter_mut().zip(z).for_each(|(x, z)| *x += ti / tn * z);
    }
    let mut out: Vec<Vec<f64>> = Vec::new();
    for mut z in basis {
        orthogonalise(&mut z, std::slice::from_ref(&u));
        orthogonalise(&mut z, &out);
        if normalise(&mut z) > 1e-6 {
            out.push(z);
        }
    }
    out
}

/// Replaces the forces `f` (≥ 0 on the active contacts, 0 elsewhere) by the least-norm ones of
/// $f + Z c \ge 0$, for the orthonormal `basis` Z (zero on inactive contacts). A primal
/// active-set method on c, whose objective is $|c - c^*|^2$ with $c^* = -Z^\top f$.
pub(crate) fn min_norm(f: &mut [f64], basis: &[Vec<f64>], mask: &[bool]) {
    let k = basis.len();
    if k == 0 {
        return;
    }
    let f0 = f.to_vec();
    let row = |j: usize| DVector::from_iterator(k, basis.iter().map(|z| z[j]));
    let g = |c: &DVector<f64>, j: usize| f0[j] + row(j).dot(c);
    let target = DVector::from_iterator(k, basis.iter().map(|z| -dot(z, &f0)));
    let mut c = DVector::zeros(k);
    let mut work: Vec<usize> = Vec::new();
    let scale = f0.iter().fold(0.0f64, |a, x| a.max(x.abs())).max(1e-300);
    for _ in 0..(10 * k + 20) {
        // step toward the target inside the subspace that keeps the working constraints
        let a = DMatrix::from_fn(k, work.len(), |i, w| basis[i][work[w]]);
        let q = if work.is_empty() { DMatrix::zeros(k, 0) } else { a.clone().qr().q().columns(0, work.len()).into_owned() };
        let d = &target - &c;
        let p = &d - &q * (q.transpose() * &d);
        if p.norm() <= 1e-14 * (1.0 + target.norm()) {
            // multipliers of the working constraints: c − c* = A λ
            if work.is_empty() {
                break;
            }
            let lam = a.clone().svd(true, true).solve(&(&c - &target), 1e-14).unwrap_or_else(|_| DVector::zeros(work.len()));
            // drop the constraint with the most negative multiplier; none: optimal
            let (w, _) = lam.iter().enumerate().fold((usize::MAX, 0.0), |acc, (w, &l)| if l < acc.1 { (w, l) } else { acc });
            if w == usize::MAX {
                break;
            }
            work.remove(w);
            continue;
        }
        let mut alpha = 1.0;
        let mut block = usize::MAX;
        for j in (0..f0.len()).filter(|&j| mask[j] && !work.contains(&j)) {
            let s = row(j).dot(&p);
            if s < -1e-15 {
                let t = (-g(&c, j) / s).max(0.0);
                if t < alpha {
                    alpha = t;
                    block = j;
                }
            }
        }
        c += alpha * &p;
        if block == usize::MAX {
            break;
        }
        work.push(block);
    }
    for (j, fj) in f.iter_mut().enumerate() {
        if mask[j] {
            *fj = g(&c, j).max(0.0);
            if *fj <= 1e-15 * scale {
                *fj = 0.0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn min_norm_projects_out_the_null_part_and_respects_the_bounds() {
        // one null direction z = (1, 1, -1)/√3 over three contacts
        let s3 = 3f64.sqrt();
        let z = vec![vec![1.0 / s3, 1.0 / s3, -1.0 / s3]];
        let mask = [true; 3];
        // interior: f − z zᵀf
        let mut f = vec![2.0, 3.0, 1.0];
        min_norm(&mut f, &z, &mask);
        let a: f64 = (2.0 + 3.0 - 1.0) / 3.0;
        for (x, e) in f.iter().zip([2.0 - a, 3.0 - a, 1.0 + a]) {
            assert!((x - e).abs() < 1e-14, "{f:?}");
        }
        // bounded: the unconstrained minimiser (c* = −4.9/√3) would make f0 negative; the
        // least norm on f ≥ 0 stops where f0 reaches 0, at c = −0.1√3
        let mut f = vec![0.1, 5.0, 0.2];
        min_norm(&mut f, &z, &mask);
        for (x, e) in f.iter().zip([0.0, 4.9, 0.3]) {
            assert!((x - e).abs() < 1e-13, "{f:?}");
        }
    }
}
