//! Forces: the exact solve on a fixed network (proximal steps, the minimum-norm rule along
//! states of self-stress) and the LCP over contact candidates (block principal pivoting, then
//! Lawson–Hanson, on proximal subproblems).
use super::*;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// Handle of the matrix $N + \rho I$ of the pattern `pairs` with contacts `mask` active, at
    /// the geometry `geo` of the positions of `epoch`.
    pub(super) fn factor(&mut self, pairs: &[(u32, u32)], mask: &[bool], geo: &Geometry, epoch: u64) -> usize {
        self.lin.matrix(pairs, mask, &geo.normals, D, epoch, PROX_SHIFT, self.pos.len())
    }

    /// One proximal step on the active contacts of a pattern, with factor `j` of $N + \rho I$:
    /// the minimiser $z$ of $\tfrac12 z^\top (N + \rho I) z + z^\top(\gamma + \kappa r - \rho c)$ on the
    /// active set (zero where masked), for the centre `c` (forces) and `kc` (its κ). At constant
    /// pressure κ is the one that makes $p = p^*$ on this set (docs/observables.md §1), capped at
    /// −`max_compression_rate`. Computed in residual form, $z = c + \delta$, so that round-off
    /// scales with the residual at the centre and not with $1/\rho$ (a singular $N$).
    /// `tol` is the residual the step aims at, relative to the force scale: the solves stop
    /// below half of it, and at `solver_tol` also at [`Tol::REL`] of their right-hand side.
    /// An iterative policy starts from `guess` (predicted forces) when there is one.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn prox_step(&mut self, j: usize, geo: &Geometry, mask: &[bool], volume: f64, c: &[f64], kc: f64, tol: f64, guess: Option<&[f64]>) -> (Vec<f64>, f64) {
        let m = geo.r.len();
        let pressure = match self.ensemble {
            Ensemble::Volume => None,
            Ensemble::Pressure { target, max_compression_rate } => Some((target, max_compression_rate)),
        };
        if !mask.iter().any(|&a| a) {
            return (vec![0.0; m], pressure.map_or(0.0, |(_, kmax)| -kmax));
        }
        let kc = if pressure.is_some() { kc } else { 0.0 };
        let cm: Vec<f64> = (0..m).map(|x| if mask[x] { c[x] } else { 0.0 }).collect();
        let mut nc = vec![0.0; m];
        self.lin.mul(j, &cm, &mut nc);
        let mut u: Vec<f64> = (0..m)
            .map(|x| if mask[x] { -geo.gamma[x] - kc * geo.r[x] - nc[x] } else { 0.0 })
            .collect();
        // the solves need the residual at half `tol` of the force scale and no lower: a centre
        // already close (a settled state, a later stage) costs few iterations
        let scale = (0..m).filter(|&x| mask[x]).map(|x| geo.gamma[x].abs() + (kc * geo.r[x]).abs()).fold(0.0, f64::max);
        let tol = Tol { rel: if tol > self.acc.solver_tol { 0.0 } else { crate::solver::PCG_TOL }, abs: 0.5 * tol * scale };
        let x0: Option<Vec<f64>> = guess.map(|g| (0..m).map(|x| if mask[x] { g[x] - cm[x] } else { 0.0 }).collect());
        let Some((target, kmax)) = pressure else {
            self.lin.solve_from(j, &mut u, x0.as_deref(), tol);
            let z = (0..m).map(|x| if mask[x] { cm[x] + u[x] } else { 0.0 }).collect();
            return (z, 0.0);
        };
        // δ = z − c solves (N + ρI)δ = u − Δκ r with rᵀ(c + δ) = p* D Ω, Δκ = κ − κ_c; while κ is
        // capped, first at the cap (the pressure there below p* keeps it capped: rᵀz falls as
        // κ grows)
        let rm: Vec<f64> = (0..m).map(|x| if mask[x] { geo.r[x] } else { 0.0 }).collect();
        let dot = |a: &[f64]| -> f64 { (0..m).filter(|&x| mask[x]).map(|x| geo.r[x] * a[x]).sum() };
        let goal = target * D as f64 * volume - dot(&cm);
        let at_cap = |lin: &mut crate::solver::Factors, u: &[f64], dk: f64| -> Vec<f64> {
            let mut v: Vec<f64> = (0..m).map(|x| u[x] - dk * rm[x]).collect();
            lin.solve(j, &mut v, tol);
            v
        };
        if kc <= -kmax {
            let v = at_cap(&mut self.lin, &u, -kmax - kc);
            if dot(&v) <= goal {
                return ((0..m).map(|x| if mask[x] { cm[x] + v[x] } else { 0.0 }).collect(), -kmax);
            }
        }
        let mut v = u.clone();
        let dk = self.lin.solve_constrained(j, &mut v, &rm, goal, x0.as_deref(), tol);
        let mut kappa = kc + dk;
        if !kappa.is_finite() || kappa < -kmax {
            kappa = -kmax;
            v = at_cap(&mut self.lin, &u, kappa - kc);
        }
        let z = (0..m).map(|x| if mask[x] { cm[x] + v[x] } else { 0.0 }).collect();
        (z, kappa)
    }

    /// Whether forces `z` (κ `kappa`) on the active set of matrix `j` solve its equations: the
    /// true contact-velocity residual $|N z + \gamma + \kappa r|$ is at round-off relative to
    /// the terms of that sum. (For an exact proximal step from `c` it is $\rho |c - z|$; the true
    /// residual also counts the error of an iterative solve.)
    pub(super) fn prox_converged(&self, j: usize, geo: &Geometry, mask: &[bool], z: &[f64], kappa: f64, tol: f64) -> bool {
        let mut nz = vec![0.0; z.len()];
        self.lin.mul(j, z, &mut nz);
        let (mut res, mut scale) = (0.0f64, 0.0f64);
        for x in (0..z.len()).filter(|&x| mask[x]) {
            res = res.max((nz[x] + geo.gamma[x] + kappa * geo.r[x]).abs());
            // at least the round-off of γ itself: a contact at its opening has γ = 0, z = 0
            scale = scale.max(geo.gamma[x].abs() + (kappa * geo.r[x]).abs() + 4.0 * z[x].abs()).max(f64::EPSILON * geo.r[x]);
        }
        res <= tol * scale
    }

    /// Exact forces and κ on a fixed active set, $N f = -(\gamma + \kappa r)$: proximal steps from
    /// the forces `start` (κ `k0`) until the contact velocities vanish to `solver_tol`, then
    /// the minimum-norm rule along the free states of self-stress; a rigid loop that carries
    /// pressure gets κ and its force from the pressure. `None` when the steps do
    /// not converge: the set has no solution (the strain rate loads a state of self-stress),
    /// so a contact must open.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn forces_on(&mut self, j: usize, geo: &Geometry, mask: &[bool], volume: f64, start: &[f64], k0: f64, tol: f64, guess: Option<&[f64]>) -> Option<(Vec<f64>, f64)> {
        let (mut c, mut kc) = (start.to_vec(), k0);
        for n in 0..MAX_PROX {
            let (z, k) = self.prox_step(j, geo, mask, volume, &c, kc, tol, guess.filter(|_| n == 0));
            self.stats.prox_steps += 1;
            if self.prox_converged(j, geo, mask, &z, k, tol) {
                let mut z = z;
                self.pin_self_stress(j, geo, mask, &mut z);
                return Some((z, k));
            }
            (c, kc) = (z, k);
        }
        None
    }

    /// Makes the forces `f` on the active contacts `mask` of matrix `j` the least-norm
    /// solution (see [`crate::null_space`]): their part along the states of self-stress that
    /// the ensemble leaves free is projected out, keeping f ≥ 0. Costs one probe solve per new
    /// network without self-stress, and one solve per state of self-stress and call otherwise.
    pub(super) fn pin_self_stress(&mut self, j: usize, geo: &Geometry, mask: &[bool], f: &mut [f64]) {
        let known = self.self_stress.as_ref().filter(|s| s.pairs.as_slice() == self.lin.pairs(j) && s.mask.as_slice() == mask);
        if known.is_some_and(|s| s.free == 0) {
            return;
        }
        let previous = known.map(|s| s.basis.clone());
        let pairs = self.lin.pairs(j).to_vec();
        let mut ops = PatternOps::<D> { lin: &mut self.lin, j, pairs: &pairs, normals: &geo.normals, n: self.pos.len() };
        let basis = null_basis(&mut ops, &pairs, mask, PROX_SHIFT, previous.as_deref());
        let free_basis = match self.ensemble {
            Ensemble::Pressure { .. } => {
                let r: Vec<f64> = (0..mask.len()).map(|c| if mask[c] { geo.r[c] } else { 0.0 }).collect();
                orthogonal_to(basis.clone(), &r)
            }
            Ensemble::Volume => basis.clone(),
        };
        min_norm(f, &free_basis, mask);
        self.stats.self_stress_pins += !free_basis.is_empty() as u64;
        self.self_stress = Some(SelfStress { pairs, mask: mask.to_vec(), basis, free: free_basis.len() });
    }

    pub(super) fn unsolvable(&self) -> AsmError {
        AsmError::Numerical {
            strain: self.strain,
            what: "the contact network admits no forces after projection (singular N with an \
                   inconsistent strain rate)"
                .into(),
        }
    }

    pub(super) fn not_converged(&self) -> AsmError {
        AsmError::Numerical {
            strain: self.strain,
            what: format!(
                "contact forces did not converge in {MAX_PROX} proximal steps (a network jammed \
                 against the imposed flow: no finite forces keep every contact closed)"
            ),
        }
    }

    /// Solution of the LCP over the candidates `cand` by proximal point iterations, each a
    /// strictly convex QP ($N + \rho I$) solved by Lawson–Hanson, so that a singular $N$ (rigid
    /// loops, states of self-stress) needs no special case. Warm-started from the feasible
    /// forces `f` (≥ 0) on the candidates marked `active`; on return they hold the solution.
    /// Returns κ. `bias` is empty for the instantaneous LCP of touching pairs; a fixed step
    /// passes each candidate's $h_c/\Delta\gamma$ (already in `geo.gamma`), and every candidate
    /// may then join, whatever its gap.
    pub(super) fn lawson_hanson(&mut self, cand: &[(u32, u32)], geo: &Geometry, f: &mut [f64], active: &mut [bool], bias: &[f64]) -> Result<f64> {
        let mut centre = f.to_vec();
        let mut kc = self.kappa;
        for _ in 0..MAX_PROX {
            let kappa = self.lawson_hanson_prox(cand, geo, f, active, &centre, kc, bias)?;
            let j = self.factor(cand, active, geo, self.epoch);
            if self.prox_converged(j, geo, active, f, kappa, self.acc.solver_tol) {
                self.pin_self_stress(j, geo, active, f);
                return Ok(kappa);
            }
            centre.copy_from_slice(f);
            kc = kappa;
        }
        Err(self.not_converged())
    }

    /// Lawson–Hanson on one proximal subproblem (centre `c`, κ `kc`); every iteration reuses
    /// the symbolic factor of `cand`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn lawson_hanson_prox(&mut self, cand: &[(u32, u32)], geo: &Geometry, f: &mut [f64], active: &mut [bool], c: &[f64], kc: f64, bias: &[f64]) -> Result<f64> {
        let volume = self.volume();
        let epoch = self.epoch;
        let m = cand.len();
        let max_iter = 10 * m + 100;
        let mut iter = 0;
        let wtol = self.velocity_tol();
        let eh = if bias.is_empty() { self.acc.event_tol * self.mean_diameter } else { f64::INFINITY };
        // a candidate whose addition gives it no force (a gradient at round-off level) is not
        // tried again in this subproblem
        let mut refused = vec![false; m];
        let mut added = usize::MAX;
        // block principal pivoting (Kim and Park, 2011) while it makes progress: every active
        // candidate with z ≤ 0 and every inactive one with a negative gradient flip at once,
        // as long as the number of them falls. Contacts open in bulk at a collision, where
        // Lawson–Hanson drops one per solve. It stops after a solve: the solution, or its
        // positive part, from which Lawson–Hanson below goes on (feasible, and it ends at the
        // same unique solution)
        let mut infeasible = usize::MAX;
        let mut outer = 0;
        for bulk in 0.. {
            iter += 1;
            let j = self.factor(cand, active, geo, epoch);
            let (z, kappa) = self.prox_step(j, geo, active, volume, c, kc, self.acc.solver_tol, None);
            self.stats.prox_steps += 1;
            let vna = self.vna_of(cand, &geo.normals, &z);
            let flip: Vec<usize> = (0..m)
                .filter(|&x| {
                    if active[x] {
                        return z[x] <= 0.0;
                    }
                    geo.gap[x] < eh && self.joining_rate(cand, &vna, kappa, c, bias, x) < -wtol
                })
                .collect();
            if flip.is_empty() {
                f.copy_from_slice(&z);
                self.stats.lcp_iterations += 1;
                return Ok(kappa);
            }
            if bulk == 0 && flip.len() <= LAWSON_HANSON_BELOW && flip.iter().all(|&x| active[x]) {
                // a few openings: Lawson–Hanson's ratio test from the start, as below
                ratio_step(f, &z, active);
                break;
            }
            if flip.len() >= infeasible || bulk + 1 == BULK_PIVOTS {
                for x in 0..m {
                    active[x] &= z[x] > 0.0;
                    f[x] = if active[x] { z[x] } else { 0.0 };
                }
                break;
            }
            infeasible = flip.len();
            for x in flip {
                active[x] = !active[x];
            }
        }
        loop {
            // inner loop: the unconstrained solve on the active set, ratio test toward it
            let (z, kappa) = loop {
                iter += 1;
                if iter > max_iter {
                    return Err(AsmError::Numerical {
                        strain: self.strain,
                        what: format!("active-set LCP did not converge in {max_iter} iterations"),
                    });
                }
                let j = self.factor(cand, active, geo, epoch);
                let (z, kappa) = self.prox_step(j, geo, active, volume, c, kc, self.acc.solver_tol, None);
                self.stats.prox_steps += 1;
                if (0..m).all(|x| !active[x] || z[x] > 0.0) {
                    break (z, kappa);
                }
                if added != usize::MAX && z[added] <= 0.0 {
                    refused[added] = true;
                }
                added = usize::MAX;
                ratio_step(f, &z, active);
            };
            f.copy_from_slice(&z);
            self.stats.lcp_iterations += 1;
            // outer loop: add the inactive candidate whose subproblem gradient is most negative;
            // a candidate of the pattern that has moved apart is no contact and never joins
            let vna = self.vna_of(cand, &geo.normals, f);
            let mut worst = (-wtol, usize::MAX);
            let mut joining = Vec::new();
            for x in (0..m).filter(|&x| !active[x] && !refused[x] && geo.gap[x] < eh) {
                let w = self.joining_rate(cand, &vna, kappa, c, bias, x);
                if !bias.is_empty() && w < -wtol {
                    joining.push(x);
                }
                if w < worst.0 {
                    worst = (w, x);
                }
            }
            if worst.1 == usize::MAX {
                return Ok(kappa);
            }
            outer += 1;
            if !bias.is_empty() && outer <= BULK_JOINS {
                // a fixed step closes many pairs at once: all that would close join together
                // (the ratio test drops those that should not), then one at a time, as
                // Lawson–Hanson, which terminates
                joining.iter().for_each(|&x| active[x] = true);
                added = usize::MAX;
                continue;
            }
            active[worst.1] = true;
            added = worst.1;
        }
    }

    /// The gradient of a proximal subproblem (centre `c`) at the inactive candidate `x`: its
    /// radial velocity at the non-affine velocities `vna` and κ `kappa`, less ρ c_x. It joins
    /// the active set when this is negative (it would close). A fixed step adds `bias`.
    fn joining_rate(&self, cand: &[(u32, u32)], vna: &[Vect<D>], kappa: f64, c: &[f64], bias: &[f64], x: usize) -> f64 {
        let (i, k) = cand[x];
        let d = Self::separation(&self.pos, self.bx, i, k);
        self.radial_velocity(&d, vna, kappa, i, k) - PROX_SHIFT * c[x] + bias.get(x).copied().unwrap_or(0.0)
    }

    /// Solves the LCP over the candidate pairs `cand` (sorted; they become the pattern of N),
    /// warm-started from the feasible forces `f0` (≥ 0) on the candidates marked in `active0`,
    /// and makes the result the current state. Returns the candidates that did not end active.
    pub(super) fn solve_lcp(&mut self, cand: Vec<(u32, u32)>, f0: Vec<f64>, active0: Vec<bool>) -> Result<Vec<usize>> {
        let geo = self.geometry(&self.pos, self.bx, &cand);
        let m = cand.len();
        let mut f = f0;
        let mut active = active0;
        let was_active = active.clone();
        let kappa = self.lawson_hanson(&cand, &geo, &mut f, &mut active, &[])?;
        self.net = cand;
        self.mask = active;
        self.ngeo = geo;
        self.fnet = f;
        self.kappa = kappa;
        self.commit();
        Ok((0..m).filter(|&c| was_active[c] && !self.mask[c]).collect())
    }
}

/// Lawson–Hanson's ratio test: the feasible forces `f` move toward the solve `z` on the active
/// set until the first active contact reaches zero, which leaves the set.
fn ratio_step(f: &mut [f64], z: &[f64], active: &mut [bool]) {
    let m = f.len();
    let mut alpha = f64::INFINITY;
    let mut arg = usize::MAX;
    for x in (0..m).filter(|&x| active[x] && z[x] <= 0.0) {
        // a contact already at f = 0 (z = 0 too for an unloaded one: 0/0) leaves at once
        let a = if f[x] > 0.0 { f[x] / (f[x] - z[x]) } else { 0.0 };
        if a < alpha {
            alpha = a;
            arg = x;
        }
    }
    // a contact still at f = 0 whose solve is positive stays: from a cold start (every f = 0,
    // α = 0) only the blocking ones leave, not the whole set
    for x in 0..m {
        if !active[x] {
            continue;
        }
        f[x] += alpha * (z[x] - f[x]);
        if x == arg || (f[x] <= 0.0 && z[x] <= 0.0) {
            f[x] = 0.0;
            active[x] = false;
        }
    }
}
