//! The step between events: a Bogacki–Shampine step on the fixed network under its
//! embedded error estimate, retried shorter or cut at the first crossing, then accepted and
//! the events at its end resolved; and the neighbour list it keeps.
use super::event_location::{crossing_level, hermite, predicted_contact};
use super::*;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// One Bogacki–Shampine step of size `dt` on the current network (third order, with an
    /// embedded second-order solution for the error estimate; the last stage is the next
    /// step's first), projected onto the manifold. [`Attempt::Early`] when the third stage
    /// (at 3/4 of the step) already shows a crossing well inside the step (see
    /// `first_crossing`; the rest is then skipped), [`Attempt::Inaccurate`] when the error
    /// estimate exceeds `trajectory_tol` (see `error_ratio`), and [`Attempt::Unsolvable`] when
    /// the network cannot be held over the step (no forces solve it, or the projection
    /// stalls): a contact has to open within it. Without `early` the step is always completed.
    pub(super) fn integrate(&mut self, dt: f64, early: bool, free0: &[(u32, u32, f64, f64)], ftol: f64, eh: f64, crossed: &mut [bool]) -> Attempt<D> {
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let n = self.pos.len();
        let (l0, o0) = (self.bx.length, self.bx.offset);
        // stage j: velocities (affine and non-affine), non-affine part, κ, box length
        let mut vel = vec![(0..n).map(|a| self.vf(&self.pos[a], self.kappa) + self.vna[a]).collect::<Vec<_>>()];
        let mut vna = vec![self.vna.clone()];
        let mut kap = vec![self.kappa];
        let mut len = vec![l0];
        // the stages' forces: each solve's centre is the last, and its start extrapolated
        let mut fs = vec![self.fnet.clone()];
        for (j, (c, row)) in BS3_STAGES.iter().enumerate() {
            let pos: Vec<Vect<D>> = (0..n).map(|a| self.pos[a] + weighted(row, &vel, a) * dt).collect();
            let l = l0 + dt * row.iter().zip(kap.iter().zip(&len)).map(|(w, (k, l))| w * k * l).sum::<f64>();
            // δx/L advances exactly by the strain, whatever the dilation
            let bx = LeBox { length: l, offset: (o0 / l0 + c * dt) * l };
            self.epoch += 1;
            let geo = self.geometry(&pos, bx, &net);
            let m = self.factor(&net, &mask, &geo, self.epoch);
            // linear through the stages at 0 and 1/2 to the one at 3/4
            let guess: Option<Vec<f64>> = (j == 1).then(|| fs[1].iter().zip(&fs[0]).map(|(b, a)| b + 0.5 * (b - a)).collect());
            let Some((f, k)) = self.forces_on(m, &geo, &mask, l.powi(D as i32), &fs[j], kap[j], self.stage_tol(), guess.as_deref()) else {
                return Attempt::Unsolvable;
            };
            let v = self.vna_of(&net, &geo.normals, &f);
            if early && j + 1 == BS3_STAGES.len() {
                let t = self.first_crossing(free0, &f, &pos, bx, &v, k, c * dt, ftol, eh, crossed);
                if t < 0.9 * c * dt {
                    return Attempt::Early(t);
                }
            }
            vel.push((0..n).map(|a| self.vf(&pos[a], k) + v[a]).collect());
            vna.push(v);
            kap.push(k);
            len.push(l);
            fs.push(f);
        }
        let mut pos1: Vec<Vect<D>> = (0..n).map(|a| self.pos[a] + weighted(&BS3_B, &vel, a) * dt).collect();
        let mut du: Vec<Vect<D>> = (0..n).map(|a| weighted(&BS3_B, &vna, a) * dt).collect();
        let l1 = l0 + dt * BS3_B.iter().zip(kap.iter().zip(&len)).map(|(w, (k, l))| w * k * l).sum::<f64>();
        let mut bx1 = LeBox { length: l1, offset: (o0 / l0 + dt) * l1 };
        if self.project(&mut pos1, &mut bx1, &net, &mask, &mut du).is_err() {
            return Attempt::Unsolvable;
        }
        self.epoch += 1;
        let geo1 = self.geometry(&pos1, bx1, &net);
        let m = self.factor(&net, &mask, &geo1, self.epoch);
        // the quadratic through the stages at 0, 1/2 and 3/4, at the end
        let guess: Vec<f64> = (0..fs[0].len()).map(|c| fs[0][c] / 3.0 - 2.0 * fs[1][c] + 8.0 / 3.0 * fs[2][c]).collect();
        let Some((f1, k1)) = self.forces_on(m, &geo1, &mask, bx1.length.powi(D as i32), &fs[fs.len() - 1], kap[kap.len() - 1], self.acc.solver_tol, Some(&guess)) else {
            return Attempt::Unsolvable;
        };
        vna.push(self.vna_of(&net, &geo1.normals, &f1));
        kap.push(k1);
        let ratio = self.error_ratio(dt, &vna, &kap, &du);
        // the estimate is of third order in dt, the displacement of first. It carries the
        // solves' round-off over trajectory_tol, so the proposal is rounded down to a ladder
        // of 2^(1/8) steps, and far below the tolerance (a short step, landing on an event),
        // where it is round-off alone, the proposal of the last step it limited is kept: the
        // step lengths, and so the trajectory, do not follow the round-off of the solves.
        let next_dt = if ratio >= 0.01 { ladder(0.9 * dt / ratio.sqrt()) } else { self.next_dt.max(9.0 * dt) };
        if early && ratio > 1.0 {
            return Attempt::Inaccurate(next_dt.max(0.2 * dt));
        }
        let vna1 = vna.pop().unwrap();
        Attempt::Done(Trial { pos: pos1, bx: bx1, geo: geo1, forces: f1, kappa: k1, vna: vna1, du, next_dt })
    }

    /// The residual to which the forces of a stage inside a step are solved, relative to the
    /// force scale: [`STAGE_RESIDUAL`] of `trajectory_tol` (never below `solver_tol`). Those
    /// forces only set the step's velocities, whose error the estimate holds to
    /// `trajectory_tol`; the forces at the step's end, which the state keeps, go to `solver_tol`.
    pub(super) fn stage_tol(&self) -> f64 {
        (STAGE_RESIDUAL * self.acc.trajectory_tol).max(self.acc.solver_tol)
    }

    /// The state at `t` inside the completed step `end` of length `dt` from the current state
    /// (a gap crossing located there): the positions and box of the step's cubic Hermite
    /// interpolant through both ends and their velocities (third order, as the step itself),
    /// projected onto the manifold, with exact forces. `None` when the network cannot be held
    /// there or something crosses before it: the step is then retried at `t`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn interpolated(&mut self, dt: f64, t: f64, end: &Trial<D>, free0: &[(u32, u32, f64, f64)], ftol: f64, eh: f64) -> Option<Trial<D>> {
        let s = t / dt;
        let [h00, h10, h01, h11] = hermite(s, dt);
        let n = self.pos.len();
        let mut pos: Vec<Vect<D>> = (0..n)
            .map(|a| {
                let v0 = self.vf(&self.pos[a], self.kappa) + self.vna[a];
                let v1 = self.vf(&end.pos[a], end.kappa) + end.vna[a];
                self.pos[a] * h00 + v0 * h10 + end.pos[a] * h01 + v1 * h11
            })
            .collect();
        let (l0, l1) = (self.bx.length, end.bx.length);
        let l = l0 * h00 + self.kappa * l0 * h10 + l1 * h01 + end.kappa * l1 * h11;
        // δx/L advances exactly by the strain, as in the step
        let mut bx = LeBox { length: l, offset: (self.bx.offset / l0 + t) * l };
        let mut du: Vec<Vect<D>> = end.du.iter().map(|d| d * s).collect();
        let (net, mask) = (self.net.clone(), self.mask.clone());
        self.project(&mut pos, &mut bx, &net, &mask, &mut du).ok()?;
        self.epoch += 1;
        let geo = self.geometry(&pos, bx, &net);
        let m = self.factor(&net, &mask, &geo, self.epoch);
        let guess: Vec<f64> = self.fnet.iter().zip(&end.forces).map(|(a, b)| a + s * (b - a)).collect();
        let (forces, kappa) = self.forces_on(m, &geo, &mask, bx.length.powi(D as i32), &end.forces, end.kappa, self.acc.solver_tol, Some(&guess))?;
        let vna = self.vna_of(&net, &geo.normals, &forces);
        let mut crossed = vec![false; net.len()];
        if self.first_crossing(free0, &forces, &pos, bx, &vna, kappa, t, ftol, eh, &mut crossed) < f64::INFINITY {
            return None;
        }
        Some(Trial { pos, bx, geo, forces, kappa, vna, du, next_dt: end.next_dt })
    }

    /// The embedded error estimate of a step of length `dt` (the difference between its
    /// third- and second-order solutions, an upper bound of the third-order one's error) over
    /// `trajectory_tol` times the step's displacement: the step is accurate when this is at
    /// most 1. Measured on the motion relative to the affine flow, where the integration error
    /// lies (the affine flow is linear, and integrated consistently with the box): for each
    /// particle, the difference of its non-affine displacements and of their shear advection;
    /// for the box, the difference of its dilation across a mean diameter. The displacement
    /// is the step's largest non-affine displacement `du` plus the affine motion (shear and
    /// dilation) across a mean diameter: it does not vanish where the forces do, at an
    /// opening. `vna`, `kap`: the four stages' non-affine velocities and κ.
    pub(super) fn error_ratio(&self, dt: f64, vna: &[Vec<Vect<D>>], kap: &[f64], du: &[Vect<D>]) -> f64 {
        let mut err = 0.0f64;
        for a in 0..du.len() {
            let e = weighted(&BS3_E, vna, a);
            let shear: f64 = BS3_E_SHEAR.iter().zip(vna).map(|(w, v)| w * v[a][1]).sum();
            err = err.max(dt * (e.norm() + dt * shear.abs()));
        }
        let sigma = self.mean_diameter;
        err += dt * sigma * BS3_E.iter().zip(kap).map(|(w, k)| w * k).sum::<f64>().abs();
        if err == 0.0 {
            return 0.0;
        }
        let kmax = kap.iter().fold(0.0f64, |m, k| m.max(k.abs()));
        let disp = du.iter().fold(0.0f64, |m, d| m.max(d.norm())) + dt * (1.0 + kmax) * sigma;
        err / (self.acc.trajectory_tol * disp)
    }

    /// One accepted step of at most `max_dt`, then the events at its end.
    pub(super) fn step(&mut self, max_dt: f64) -> Result<()> {
        if !self.nlist.valid || self.skin_budget() < 0.3 * self.acc.skin * self.mean_diameter {
            self.rebuild_neighbours();
        }
        let eh = self.acc.event_tol * self.mean_diameter;
        // pending collisions at the current state (pairs refused as grazing stay free)
        let mut free0 = self.free_pairs(&self.pos, self.bx, &self.vna, self.kappa);
        if self.has_collision(&free0) {
            self.resolve_events(&[])?;
            free0 = self.free_pairs(&self.pos, self.bx, &self.vna, self.kappa);
        }
        let vmax = self.vna.iter().map(|v| v.norm()).fold(0.0, f64::max);
        let r_cut = self.r_cut();
        let kmax = match self.ensemble {
            Ensemble::Pressure {
                max_compression_rate,
                ..
            } => max_compression_rate,
            Ensemble::Volume => 0.0,
        };
        let mut dt = max_dt.min(self.acc.max_step);
        if vmax > 0.0 {
            dt = dt.min(self.acc.max_displacement * self.mean_diameter / vmax);
        }
        dt = dt.min(0.5 * self.skin_budget() / (3.0 * vmax + (1.0 + self.kappa.abs() + kmax) * r_cut));
        let prev = self.approach.take();
        for &(i, k, h, hd) in &free0 {
            let before = prev.as_ref().and_then(|(t, list)| {
                let x = list.binary_search_by(|e| (e.0, e.1).cmp(&(i, k))).ok()?;
                Some((list[x].2, list[x].3, *t))
            });
            let t = predicted_contact(h, hd, before, crossing_level(h, eh));
            dt = dt.min(if before.is_some() { t } else { LINEAR_AIM * t });
        }
        dt = dt.min(self.next_dt);
        let dt_floor = 1e-15 * (1.0 + self.strain.abs());
        dt = dt.max(dt_floor);
        let ftol = self.acc.force_tol * self.force_scale();
        let mut tries = 0;
        let mut shortened_by = vec![false; self.net.len()];
        let trial = loop {
            let (t_est, trial) = match self.integrate(dt, dt > dt_floor, &free0, ftol, eh, &mut shortened_by) {
                Attempt::Unsolvable => {
                    if dt <= dt_floor {
                        let what = match self.ensemble {
                            Ensemble::Volume => format!(
                                "the system jammed at constant volume (phi {:.6}, last pressure {:.6e}, diverging): \
                                 no finite forces keep every contact closed under the imposed shear; run at \
                                 constant pressure (ensemble = \"pressure\") or at a lower phi",
                                self.packing_fraction(),
                                self.pressure()
                            ),
                            Ensemble::Pressure { .. } => "the contact network admits no solution even over the smallest step".into(),
                        };
                        return Err(AsmError::Numerical { strain: self.strain, what });
                    }
                    self.stats.rejected_steps += 1;
                    dt = (0.5 * dt).max(dt_floor);
                    continue;
                }
                Attempt::Inaccurate(t) => {
                    self.stats.rejected_steps += 1;
                    dt = t.max(dt_floor);
                    continue;
                }
                Attempt::Early(t) => (t, None),
                Attempt::Done(trial) => {
                    let t = self.first_crossing(&free0, &trial.forces, &trial.pos, trial.bx, &trial.vna, trial.kappa, dt, ftol, eh, &mut shortened_by);
                    if t == f64::INFINITY {
                        break trial;
                    }
                    // a pair reaching contact inside the step (no force through zero): its
                    // state there from the step's interpolant
                    let forces_cross = (0..self.net.len()).any(|c| self.mask[c] && trial.forces[c] < -ftol && self.held.binary_search(&self.net[c]).is_err());
                    if !forces_cross && t > dt_floor && t < dt {
                        if let Some(at) = self.interpolated(dt, t, &trial, &free0, ftol, eh) {
                            dt = t;
                            break at;
                        }
                    }
                    (t, Some(trial))
                }
            };
            if let (true, Some(trial)) = (dt <= dt_floor, trial) {
                // the violation is already there at the smallest step: a discontinuity of the
                // solve (e.g. a singular N), not a crossing to locate; the events at this
                // state resolve it (negative forces open, overlapping approaching pairs collide)
                break trial;
            }
            self.stats.rejected_steps += 1;
            tries += 1;
            if tries > 200 {
                return Err(AsmError::Numerical {
                    strain: self.strain,
                    what: "event location did not converge in 200 trial steps".into(),
                });
            }
            // safeguarded: shrink by at least 10 % per try, bisect every fourth try
            let t_new = t_est.min(0.9 * dt).max(dt_floor);
            dt = if tries % 4 == 0 { 0.5 * dt } else { t_new }.max(dt_floor);
        };
        // the neighbour search needs the box wider than twice the cut-off; a box compressing
        // past that has too few particles to jam at the target (the state is kept as it was)
        if trial.bx.length <= 2.0 * r_cut {
            return Err(AsmError::BoxTooSmall { strain: self.strain, length: trial.bx.length, min: 2.0 * r_cut });
        }
        // accept; contacts whose force came down to zero open
        let opening: Vec<usize> = (0..self.net.len())
            .filter(|&c| {
                self.mask[c] && (trial.forces[c] < 0.0 || (trial.forces[c] <= ftol && (shortened_by[c] || trial.forces[c] < self.fnet[c])))
            })
            .collect();
        self.pos = trial.pos;
        self.bx = trial.bx;
        self.ngeo = trial.geo;
        self.fnet = trial.forces;
        self.nlist.affine += dt * (1.0 + self.kappa.abs().max(trial.kappa.abs()));
        self.kappa = trial.kappa;
        self.next_dt = trial.next_dt;
        self.commit();
        for (u, d) in self.nlist.u.iter_mut().zip(&trial.du) {
            *u += d;
        }
        self.strain += dt;
        self.stats.steps += 1;
        self.floor_steps = if dt <= dt_floor { self.floor_steps + 1 } else { 0 };
        if self.floor_steps > MAX_FLOOR_STEPS {
            return Err(AsmError::Numerical {
                strain: self.strain,
                what: format!("{MAX_FLOOR_STEPS} steps in a row at the smallest step length: the state is stalled"),
            });
        }
        self.wrap_all();
        let free1 = self.free_pairs(&self.pos, self.bx, &self.vna, self.kappa);
        if opening.is_empty() && !self.has_collision(&free1) {
            self.approach = Some((dt, free0));
        } else {
            self.resolve_events(&opening)?;
        }
        Ok(())
    }

    pub(super) fn is_contact(&self, p: (u32, u32)) -> bool {
        self.contacts.binary_search(&p).is_ok()
    }

    pub(super) fn rebuild_neighbours(&mut self) {
        let flat: Vec<f64> = self
            .pos
            .iter()
            .flat_map(|p| p.iter().cloned().collect::<Vec<_>>())
            .collect();
        self.nlist.pairs = <Dim<D> as BroadPhase>::candidate_pairs_cells(
            &flat,
            &self.radii,
            self.acc.skin * self.mean_diameter,
            self.bx,
        );
        self.nlist
            .u
            .iter_mut()
            .for_each(|u| *u = Vect::<D>::zeros());
        self.nlist.affine = 0.0;
        self.nlist.valid = true;
        self.stats.neighbour_rebuilds += 1;
    }

    /// Part of the skin still unused: pairs outside the list cannot have closed more than this.
    pub(super) fn skin_budget(&self) -> f64 {
        let umax = self.nlist.u.iter().map(|u| u.norm()).fold(0.0, f64::max);
        self.skin_left(umax, self.nlist.affine)
    }

    /// The skin left once the particles have moved by up to `umax` non-affinely and the flow by
    /// `affine` strain since the list was built.
    pub(super) fn skin_left(&self, umax: f64, affine: f64) -> f64 {
        0.9 * self.acc.skin * self.mean_diameter - (2.0 * umax + affine * self.r_cut())
    }

    /// The neighbour list's cutoff: the largest contact distance plus the skin.
    pub(super) fn r_cut(&self) -> f64 {
        let amax = self.radii.iter().cloned().fold(0.0, f64::max);
        2.0 * amax + self.acc.skin * self.mean_diameter
    }
}

/// `x` rounded down to the ladder 2^(k/8), k an integer.
fn ladder(x: f64) -> f64 {
    ((8.0 * x.log2()).floor() / 8.0).exp2()
}

/// Σ_j w_j v_j[a]: particle `a`'s combination of the stages `v` with weights `w`.
fn weighted<const D: usize>(w: &[f64], v: &[Vec<Vect<D>>], a: usize) -> Vect<D> {
    w.iter().zip(v).fold(Vect::<D>::zeros(), |s, (w, v)| s + v[a] * *w)
}
