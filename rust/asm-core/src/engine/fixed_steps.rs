//! The two cheaper methods, on the engine's geometry, neighbour list and solvers: fixed strain
//! steps with hard contacts (one LCP a step, contact dynamics in the style of Moreau for the
//! overdamped ASM), and soft contacts (harmonic repulsion, explicit Euler under the stiffness
//! bound). Neither locates an event. A fixed step leaves contacts a little apart, never
//! overlapping; soft contacts overlap by f/k (both shown by `overlaps` and the gaps).
use super::*;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// One step of length `dt` by the method of the model and integrator: an exact event
    /// step, a fixed hard step, or a soft step (shorter when the stiffness asks for it).
    pub(super) fn advance(&mut self, max_dt: f64) -> Result<()> {
        match (self.model, self.acc.integrator) {
            (Model::Soft { stiffness }, _) => self.soft_step(max_dt, stiffness),
            (Model::Hard, Integrator::Steps) => {
                // on the grid of multiples of the step, so that runs sampled at multiples of
                // it take the same steps whatever their chunks
                let step = self.acc.step;
                let k = (self.strain / step).floor();
                let mut next = (k + 1.0) * step;
                if next - self.strain < 1e-6 * step {
                    next += step;
                }
                self.hard_step((next - self.strain).min(max_dt))
            }
            (Model::Hard, Integrator::Events) => self.step(max_dt),
        }
    }

    /// Whether the trajectory is made of exact events (per-collision observables exist).
    pub fn exact_events(&self) -> bool {
        self.model == Model::Hard && self.acc.integrator == Integrator::Events
    }

    /// The neighbour list, rebuilt when its skin budget is below the larger of 30 % of the
    /// skin and what a step of `dt` at the current velocities uses.
    fn neighbours_for(&mut self, dt: f64) {
        let vmax = self.vna.iter().map(|v| v.norm()).fold(0.0, f64::max);
        let need = 2.0 * dt * (2.0 * vmax + (1.0 + self.kappa.abs()) * self.r_cut());
        if !self.nlist.valid || self.skin_budget() < need.max(0.3 * self.acc.skin * self.mean_diameter) {
            self.rebuild_neighbours();
        }
    }

    /// Moves every particle by `dt` along the affine flow (dilation κ) plus `vna`, with the
    /// box (its Lees–Edwards offset tracks the strain to O(κ dγ²) a step), and books the
    /// motion against the neighbour list's skin. Fails, leaving the state as it was, when the
    /// step would use more than the skin left (the list could miss a pair): it is too long.
    fn move_by(&mut self, dt: f64, vna: &[Vect<D>], kappa: f64) -> Result<()> {
        let umax = self.nlist.u.iter().zip(vna).map(|(u, v)| (u + v * dt).norm()).fold(0.0, f64::max);
        if self.skin_left(umax, self.nlist.affine + dt * (1.0 + kappa.abs())) < 0.0 {
            return Err(AsmError::invalid(
                "step",
                dt,
                &format!(
                    "a step over which no particle moves more than the neighbour skin ({} diameters): \
                     shorten accuracy.step or widen accuracy.skin",
                    self.acc.skin
                ),
            ));
        }
        let (l0, o0) = (self.bx.length, self.bx.offset);
        for (p, v) in self.pos.iter_mut().zip(vna) {
            let mut vf = *p * kappa;
            vf[0] += p[1];
            *p += (vf + v) * dt;
        }
        // the offset moves with the images' flow, (L + κ δx) dγ: the step is one linear map of
        // every separation, so the true gap is never below the linearised one (no overlap)
        let l1 = l0 * (1.0 + kappa * dt);
        self.bx = LeBox { length: l1, offset: o0 + dt * (l0 + kappa * o0) };
        for (u, v) in self.nlist.u.iter_mut().zip(vna) {
            *u += v * dt;
        }
        self.nlist.affine += dt * (1.0 + kappa.abs());
        self.strain += dt;
        self.stats.steps += 1;
        self.wrap_all();
        let r_cut = self.r_cut();
        if self.bx.length <= 2.0 * r_cut {
            return Err(AsmError::BoxTooSmall { strain: self.strain, length: self.bx.length, min: 2.0 * r_cut });
        }
        Ok(())
    }

    /// One fixed step of hard contacts. Over every pair of the neighbour list, the LCP
    /// $f \ge 0$, $h_c + \Delta\gamma\,(S V)_c \ge 0$, complementary, with
    /// $(S V)_c = \gamma_c + \kappa r_c + (N f)_c$ at the step's start: the instantaneous
    /// LCP with $\gamma_c$ replaced by $\gamma_c + h_c/\Delta\gamma$, solved by the engine's
    /// Lawson–Hanson from the last step's forces. At constant pressure κ makes $p = p^*$ with
    /// these forces. Then every particle moves by $\Delta\gamma\,V$ (explicit in the
    /// geometry, implicit in the contacts): the true gap at the step's end is never below the
    /// linearised one, so a pair the step holds ends it a little apart, by
    /// $O(\Delta\gamma^2 |\Delta V|^2 / r)$, and none overlaps. The LCP is always that of the full
    /// step `accuracy.step`; a shorter `dt` (to land on a run's end) moves by its part of it.
    /// (An LCP over a tiny step would let no contact with a gap at round-off carry force.)
    pub(super) fn hard_step(&mut self, dt: f64) -> Result<()> {
        let step = self.acc.step;
        self.neighbours_for(step);
        let mut pairs = self.nlist.pairs.clone();
        pairs.sort_unstable();
        self.epoch += 1;
        let all = self.geometry(&self.pos, self.bx, &pairs);
        // each candidate's end-of-step gap rate, γ_c + κ r_c + h_c/Δγ + (S V_na)_c
        let rate = |x: usize, vna: &[Vect<D>], kappa: f64| -> f64 {
            let (i, k) = pairs[x];
            let n = Vect::<D>::from_column_slice(&all.normals[x * D..x * D + D]);
            all.gamma[x] + kappa * all.r[x] + all.gap[x] / step + n.dot(&(vna[k as usize] - vna[i as usize]))
        };
        // warm start: the last step's forces where the pair still is a candidate
        let mut f_all: Vec<f64> = pairs.iter().map(|p| self.net.binary_search(p).map_or(0.0, |c| if self.mask[c] { self.fnet[c].max(0.0) } else { 0.0 })).collect();
        // The LCP over every candidate, solved on a working set: the pairs the last step held
        // and those that its velocities bring within three typical relative speeds (1 + ⟨|V_na|⟩)
        // of closing, then any other that the solution on the set would close, until none
        // would; the solution is then the whole LCP's (f = 0 and a closing rate ≥ 0 outside).
        // Its factors are of the set's pattern, near the contacts', not of the neighbour list's,
        // twice as many pairs (3D N = 2000 at p = 100: 5.7 of 10.8 thousand; a step 7.3× faster,
        // docs/accuracy.md).
        let vtol = self.velocity_tol();
        let n = self.vna.len().max(1) as f64;
        let margin = 3.0 * (1.0 + self.vna.iter().map(|v| v.norm()).sum::<f64>() / n);
        let mut member: Vec<bool> = (0..pairs.len()).map(|x| f_all[x] > 0.0 || rate(x, &self.vna, self.kappa) < margin).collect();
        let (cand, f, active, kappa, vna) = loop {
            let idx: Vec<usize> = (0..pairs.len()).filter(|&x| member[x]).collect();
            let cand: Vec<(u32, u32)> = idx.iter().map(|&x| pairs[x]).collect();
            let geo = subset(&all, &idx, D);
            let bias: Vec<f64> = geo.gap.iter().map(|h| h / step).collect();
            let mut lin = geo.clone();
            lin.gamma.iter_mut().zip(&bias).for_each(|(g, b)| *g += b);
            let mut f: Vec<f64> = idx.iter().map(|&x| f_all[x]).collect();
            let mut active: Vec<bool> = f.iter().map(|&x| x > 0.0).collect();
            let kappa = self.lawson_hanson(&cand, &lin, &mut f, &mut active, &bias)?;
            let vna = self.vna_of(&cand, &geo.normals, &f);
            let closing: Vec<usize> = (0..pairs.len()).filter(|&x| !member[x] && rate(x, &vna, kappa) < -vtol).collect();
            if closing.is_empty() {
                break (cand, f, active, kappa, vna);
            }
            idx.iter().zip(&f).for_each(|(&x, &v)| f_all[x] = v);
            closing.into_iter().for_each(|x| member[x] = true);
        };
        self.move_by(dt, &vna, kappa)?;
        // the state: the step's forces on the pairs it held, at the new positions
        let held: Vec<usize> = (0..cand.len()).filter(|&c| active[c]).collect();
        self.net = held.iter().map(|&c| cand[c]).collect();
        self.fnet = held.iter().map(|&c| f[c]).collect();
        self.mask = vec![true; self.net.len()];
        self.ngeo = self.geometry(&self.pos, self.bx, &self.net);
        self.kappa = kappa;
        self.commit();
        self.vna = vna;
        Ok(())
    }

    /// One explicit Euler step of soft contacts, of length `max_dt` or the stiffness bound
    /// $1/(2 k z_{max})$, whichever is shorter: $\lambda_{max}(S^\top S) \le 2 z_{max}$
    /// (Gershgorin), so every mode of the overlaps relaxes monotonically, as the overdamped
    /// dynamics does, instead of oscillating. At constant pressure κ makes the pressure at
    /// the step's end $p^*$ to first order in the step (capped at −`max_compression_rate`).
    pub(super) fn soft_step(&mut self, max_dt: f64, stiffness: f64) -> Result<()> {
        let z_max = {
            let mut z = vec![0u32; self.pos.len()];
            for &(i, k) in &self.net {
                z[i as usize] += 1;
                z[k as usize] += 1;
            }
            z.into_iter().max().unwrap_or(0).max(1)
        };
        // κ aims at p* after a full step, which a shorter one (to land on a run's end) takes
        // its part of
        let full = self.acc.step.min(1.0 / (2.0 * stiffness * z_max as f64));
        let dt = max_dt.min(full);
        // a rebuild keeps the forces: they are of the positions, not of the list
        self.neighbours_for(dt);
        let kappa = match self.ensemble {
            Ensemble::Volume => 0.0,
            Ensemble::Pressure { target, max_compression_rate } => {
                // p(end) ≈ [Σ r_c f_c − k dt Σ r_c ((S V_na)_c + γ_c + κ r_c)] / (D Ω)
                let (mut a, mut b) = (0.0, 0.0);
                for (c, &(i, k)) in self.net.iter().enumerate() {
                    let n = Vect::<D>::from_column_slice(&self.ngeo.normals[c * D..c * D + D]);
                    let rate = self.ngeo.gamma[c] + n.dot(&(self.vna[k as usize] - self.vna[i as usize]));
                    a += self.ngeo.r[c] * (self.fnet[c] - stiffness * full * rate);
                    b += stiffness * full * self.ngeo.r[c] * self.ngeo.r[c];
                }
                let goal = target * D as f64 * self.volume();
                if b > 0.0 { ((a - goal) / b).max(-max_compression_rate) } else { -max_compression_rate }
            }
        };
        let vna = self.vna.clone();
        self.move_by(dt, &vna, kappa)?;
        self.kappa = kappa;
        self.soft_forces(stiffness);
        Ok(())
    }

    /// The soft state at the current positions: every overlapping pair of the neighbour list
    /// is a contact with force k·δ.
    pub(super) fn soft_forces(&mut self, stiffness: f64) {
        if !self.nlist.valid {
            self.rebuild_neighbours();
        }
        let mut pairs = self.nlist.pairs.clone();
        pairs.sort_unstable();
        let geo = self.geometry(&self.pos, self.bx, &pairs);
        let held: Vec<usize> = (0..pairs.len()).filter(|&c| geo.gap[c] < 0.0).collect();
        self.net = held.iter().map(|&c| pairs[c]).collect();
        self.ngeo = subset(&geo, &held, D);
        self.fnet = self.ngeo.gap.iter().map(|h| -stiffness * h).collect();
        self.mask = vec![true; self.net.len()];
        self.commit();
    }

    /// The overlaps −h > 0 of the pairs of the neighbour list (every pair that can touch):
    /// the largest and the mean over the overlapping ones, (0, 0) when none overlaps. Round-off
    /// for exact events; what a fixed step's linearisation or a soft contact leaves otherwise.
    pub fn overlaps(&self) -> (f64, f64) {
        let (mut max, mut sum, mut n) = (0.0f64, 0.0, 0usize);
        // the list holds every pair that can touch; before its first build, the contacts
        let pairs = if self.nlist.pairs.is_empty() { &self.contacts } else { &self.nlist.pairs };
        for &(i, k) in pairs {
            let h = Self::separation(&self.pos, self.bx, i, k).norm() - self.radii[i as usize] - self.radii[k as usize];
            if h < 0.0 {
                max = max.max(-h);
                sum -= h;
                n += 1;
            }
        }
        (max, if n > 0 { sum / n as f64 } else { 0.0 })
    }

    /// Switches the contact law. To soft at constant pressure: the box and the positions are
    /// compressed affinely by the ε that puts p* into the springs of the current contacts,
    /// $\varepsilon = p^* D\Omega / (k \sum_c r_c^2)$ (a hard state's touching pairs then
    /// overlap by ε r_c), so that the run starts at its pressure instead of compressing to it
    /// at the capped rate; the forces are k·δ of the overlaps. (Putting each hard force f_c
    /// into its spring instead, by the least displacement $-S^\top N^{-1} f / k$, amplifies
    /// f's part along the soft modes of N by $1/\lambda$: overlaps of a diameter at p/k = 0.1.)
    /// To hard: the touching and overlapping pairs are projected onto touching and the exact
    /// LCP solved over them.
    pub fn set_model(&mut self, model: Model) -> Result<()> {
        model.validate()?;
        self.model = model;
        self.self_stress = None;
        self.approach = None;
        self.held.clear();
        self.next_dt = f64::INFINITY;
        match model {
            Model::Soft { stiffness } => {
                let r2: f64 = self.geo.r.iter().map(|r| r * r).sum();
                if let (Ensemble::Pressure { target, .. }, true) = (self.ensemble, r2 > 0.0) {
                    let eps = (target * D as f64 * self.volume() / (stiffness * r2)).min(0.1);
                    self.pos.iter_mut().for_each(|p| *p *= 1.0 - eps);
                    self.bx = LeBox { length: self.bx.length * (1.0 - eps), offset: self.bx.offset * (1.0 - eps) };
                    self.nlist.valid = false;
                }
                self.soft_forces(stiffness);
                Ok(())
            }
            Model::Hard => self.onto_touching(),
        }
    }

    /// The hand-over to exact events (hard contacts, integrator `"events"`, the response at
    /// every collision) with the solver policy `solver` (a fixed step's direct policy would
    /// make every collision refactorise): see `onto_touching`. An exact ASM state from then on.
    pub fn to_exact(&mut self, solver: SolverPolicy) -> Result<()> {
        self.model = Model::Hard;
        self.acc.integrator = Integrator::Events;
        let counts = self.lin.counts;
        self.lin = Factors::new(solver, false);
        self.lin.counts = counts;
        self.acc.solver = solver;
        self.observe = Observe::default();
        self.self_stress = None;
        self.onto_touching()
    }

    /// The current contacts (a fixed step's may end a little apart) and every touching or
    /// overlapping pair of the neighbour list are projected onto touching (pairs the
    /// projection pushes into overlap join them), and the exact LCP over them makes the state.
    fn onto_touching(&mut self) -> Result<()> {
        self.rebuild_neighbours();
        let pairs = self.nlist.pairs.clone();
        let geo = self.geometry(&self.pos, self.bx, &pairs);
        let close = 1e-9 * self.mean_diameter;
        let mut net: Vec<(u32, u32)> = pairs.iter().zip(&geo.gap).filter(|&(p, &h)| h <= close || self.is_contact(*p)).map(|(p, _)| *p).collect();
        net.sort_unstable();
        for _ in 0..8 {
            let mask = vec![true; net.len()];
            let (mut pos, mut bx) = (self.pos.clone(), self.bx);
            let mut du = vec![Vect::<D>::zeros(); pos.len()];
            self.project(&mut pos, &mut bx, &net, &mask, &mut du)?;
            let h = self.geometry(&pos, bx, &pairs).gap;
            let extra: Vec<(u32, u32)> = pairs.iter().zip(&h).filter(|&(p, &h)| h < -close && net.binary_search(p).is_err()).map(|(p, _)| *p).collect();
            if extra.is_empty() {
                self.pos = pos;
                self.bx = bx;
                self.wrap_all();
                self.epoch += 1;
                let f0 = vec![0.0; net.len()];
                let a0 = vec![true; net.len()];
                self.solve_lcp(net, f0, a0)?;
                self.nlist.valid = false;
                return self.settle();
            }
            net.extend(extra);
            net.sort_unstable();
        }
        Err(AsmError::Numerical { strain: self.strain, what: "the hand-over to exact contacts found no overlap-free projection in 8 rounds".into() })
    }
}
