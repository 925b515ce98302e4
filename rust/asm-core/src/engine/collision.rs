//! Events: openings and collisions resolved one at a time, the collision's linear response
//! solved aside, and the state settled on its new network.
use super::*;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// $N^{-1} b$ for all the contacts `pairs` at the geometry `geo` (on a matrix of its own,
    /// so that the trajectory does not depend on whether it is computed), by iterative
    /// refinement on $N + \rho I$ until the residual stops decreasing. Along a null direction
    /// of $N$ (the new contact closes a state of self-stress) the response is large, of order
    /// $1/\rho$, not infinite.
    pub(super) fn solve_refined(&mut self, pairs: &[(u32, u32)], geo: &Geometry, b: &[f64]) -> Vec<f64> {
        let m = b.len();
        let all = vec![true; m];
        // a direct policy's factor depends on the matrix alone, so the LCP that follows may
        // share it; an iterative policy's state depends on its history, so it solves aside
        let (mut aside, j) = if self.lin.policy() == SolverPolicy::Pcg {
            let mut a = NMatrix::new(pairs, self.pos.len());
            a.assemble(&geo.normals, D, &all, PROX_SHIFT);
            (Some(a), usize::MAX)
        } else {
            (None, self.factor(pairs, &all, geo, self.epoch))
        };
        // each correction is needed to the residual the loop below stops at
        let tol = Tol::or_abs(1e-16);
        let solve = |lin: &mut Factors, aside: &mut Option<NMatrix>, x: &mut [f64]| match aside {
            Some(a) => lin.solve_aside(a, x, tol),
            None => lin.solve(j, x, tol),
        };
        let mut x = b.to_vec();
        solve(&mut self.lin, &mut aside, &mut x);
        let mut r = vec![0.0; m];
        let mut last = f64::INFINITY;
        for _ in 0..MAX_PROX {
            match &aside {
                Some(a) => a.mul(&x, &mut r),
                None => self.lin.mul(j, &x, &mut r),
            }
            r.iter_mut().zip(b).for_each(|(r, b)| *r = b - *r);
            let res = r.iter().fold(0.0f64, |a, v| a.max(v.abs()));
            if res <= 1e-15 || res > 0.5 * last {
                break;
            }
            last = res;
            solve(&mut self.lin, &mut aside, &mut r);
            x.iter_mut().zip(&r).for_each(|(x, d)| *x += d);
        }
        if let Some(a) = aside {
            self.lin.adopt(a, self.epoch);
        }
        x
    }

    /// Projects the current contacts onto touching distance and, if that moved them, re-solves
    /// on the same network.
    pub(super) fn settle(&mut self) -> Result<()> {
        let mut pos = std::mem::take(&mut self.pos);
        let mut du = vec![Vect::<D>::zeros(); pos.len()];
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let mut bx = self.bx;
        let moved = self.project(&mut pos, &mut bx, &net, &mask, &mut du)?;
        self.pos = pos;
        self.bx = bx;
        if !moved {
            // the LCP's forces are of these very positions
            return Ok(());
        }
        self.epoch += 1;
        let geo = self.geometry(&self.pos, self.bx, &net);
        let j = self.factor(&net, &mask, &geo, self.epoch);
        let (f, kappa) = self.forces_on(j, &geo, &mask, self.volume(), &self.fnet.clone(), self.kappa, self.acc.solver_tol, None).ok_or_else(|| self.unsolvable())?;
        self.ngeo = geo;
        self.fnet = f;
        self.kappa = kappa;
        self.commit();
        Ok(())
    }

    /// Resolves, one at a time, the openings (contacts listed in `opening`, whose force came
    /// down to zero) and then the collisions pending at the current state.
    pub(super) fn resolve_events(&mut self, opening: &[usize]) -> Result<()> {
        if !opening.is_empty() {
            // same pattern, the opening contacts start inactive: no new symbolic analysis
            let before = self.net.clone();
            let mut f0: Vec<f64> = self.fnet.iter().map(|f| f.max(0.0)).collect();
            let mut a0 = self.mask.clone();
            for &c in opening {
                f0[c] = 0.0;
                a0[c] = false;
            }
            let mut dropped = self.solve_lcp(before.clone(), f0, a0)?;
            for &c in opening.iter().filter(|&&c| self.mask[c]) {
                if let Err(at) = self.held.binary_search(&before[c]) {
                    self.held.insert(at, before[c]);
                }
            }
            dropped.extend(opening.iter().filter(|&&c| !self.mask[c]));
            dropped.sort_unstable();
            dropped.dedup();
            for c in dropped {
                let (i, k) = before[c];
                self.stats.openings += 1;
                self.n_events += 1;
                self.events.push(Event {
                    id: self.n_events - 1,
                    kind: EventKind::Opening,
                    strain: self.strain,
                    i,
                    k,
                    v_coll: f64::NAN,
                    f_coll: f64::NAN,
                    omega_v: f64::NAN,
                    omega_c: f64::NAN,
                    delta_sigma: f64::NAN,
                    singular: false,
                    opened: Vec::new(),
                    pre: None,
                    fields: None,
                });
            }
            self.settle()?;
        }
        // pairs that reached contact but carry no force (grazing within round-off) are not
        // collisions; they are not tried again at this state
        let mut grazing: Vec<(u32, u32)> = Vec::new();
        for _ in 0..(10 * self.pos.len() + 100) {
            let free = self.free_pairs(&self.pos, self.bx, &self.vna, self.kappa);
            let vtol = self.velocity_tol();
            // the most overlapping approaching pair first; ties by index (deterministic)
            let next = free
                .iter()
                .filter(|&&(i, k, h, hd)| self.is_colliding(h, hd, vtol) && !grazing.contains(&(i, k)))
                .min_by(|a, b| a.2.total_cmp(&b.2).then((a.0, a.1).cmp(&(b.0, b.1))));
            let Some(&(i, k, _h, v_coll)) = next else {
                return Ok(());
            };
            if !self.collide(i, k, v_coll)? {
                grazing.push((i, k));
            }
        }
        Err(AsmError::Numerical {
            strain: self.strain,
            what: "too many simultaneous events".into(),
        })
    }

    /// The linear response of the collision of contact `at` of the candidates `cand` (every
    /// old contact kept, forces `f0` before it; docs/observables.md §2), at the current
    /// positions, and its fields when `want_fields`. Solved aside: it changes nothing that the
    /// trajectory depends on.
    fn response(&mut self, cand: &[(u32, u32)], at: usize, v_coll: f64, f0: &[f64], want_fields: bool) -> Response {
        let geo = self.geometry(&self.pos, self.bx, cand);
        let mut e = vec![0.0; cand.len()];
        e[at] = 1.0;
        let x = self.solve_refined(cand, &geo, &e);
        self.stats.responses += 1;
        let omega_v = x[at];
        let singular = PROX_SHIFT * omega_v > SINGULAR_RESPONSE;
        let df: Vec<f64> = x.iter().map(|v| -v * v_coll).collect();
        let f_coll = df[at];
        let omega_c = df.iter().map(|v| v * v).sum::<f64>() / (f_coll * f_coll);
        let delta_sigma = -geo.gamma.iter().zip(&df).map(|(g, d)| g * d).sum::<f64>() / self.volume();
        let fields = want_fields.then(|| {
            self.stats.fields += 1;
            let dv = self.vna_of(cand, &geo.normals, &df);
            Box::new(Fields {
                contacts: cand.to_vec(),
                forces: f0.to_vec(),
                delta_f: df,
                delta_v: dv.iter().flat_map(|v| v.iter().cloned().collect::<Vec<_>>()).collect(),
                positions: self.pos.iter().flat_map(|p| p.iter().cloned().collect::<Vec<_>>()).collect(),
                box_length: self.bx.length,
                offset: self.bx.offset,
            })
        });
        let finite = |v: f64| if singular { f64::NAN } else { v };
        Response { f_coll: finite(f_coll), omega_v: finite(omega_v), omega_c: finite(omega_c), delta_sigma: finite(delta_sigma), singular, fields }
    }

    /// Resolves the collision of the pair (i, k) arriving at relative radial velocity `v_coll`.
    /// Returns false (and logs nothing) if the pair ends without a contact force.
    pub(super) fn collide(&mut self, i: u32, k: u32, v_coll: f64) -> Result<bool> {
        let index = self.n_collisions;
        let pre = Observe::due(self.observe.pre_state_every, index).then(|| self.pre_state());
        self.stats.pre_states += pre.is_some() as u64;
        self.held.clear();
        let mut cand = self.contacts.clone();
        let at = cand.binary_search(&(i, k)).unwrap_err();
        cand.insert(at, (i, k));
        let mut f0 = self.forces.clone();
        f0.insert(at, 0.0);
        let before: Vec<((u32, u32), f64)> = self
            .contacts
            .iter()
            .cloned()
            .zip(self.forces.iter().cloned())
            .collect();
        let all = vec![true; cand.len()];
        let want_fields = Observe::due(self.observe.fields_every, index);
        let measure = Observe::due(self.observe.response_every, index) || want_fields;
        // `pcg` solves the response after the LCP, at the same positions, on the factor the
        // LCP leaves: often fresh (the LCP refactorises at most collisions) and bordered for
        // this very pattern, so that the response's CG ends in a few iterations where before
        // the LCP it iterated on the older factor. A direct policy's LCP starts on the
        // response's factor (that of the same matrix), so there it comes first.
        let after = self.lin.policy() == SolverPolicy::Pcg;
        let mut response = None;
        if measure && !after {
            response = Some(self.response(&cand, at, v_coll, &f0, want_fields));
        }
        // the real post-collision state
        self.solve_lcp(cand.clone(), f0.clone(), all)?;
        if !self.is_contact((i, k)) {
            self.settle()?;
            return Ok(false);
        }
        if measure && after {
            response = Some(self.response(&cand, at, v_coll, &f0, want_fields));
        }
        let unmeasured = Response { f_coll: f64::NAN, omega_v: f64::NAN, omega_c: f64::NAN, delta_sigma: f64::NAN, singular: false, fields: None };
        let Response { f_coll, omega_v, omega_c, delta_sigma, singular, fields } = response.unwrap_or(unmeasured);
        let opened: Vec<(u32, u32, f64)> = before
            .iter()
            .filter(|(p, _)| !self.is_contact(*p))
            .map(|&((a, b), f)| (a, b, f))
            .collect();
        self.settle()?;
        self.stats.collisions += 1;
        self.stats.singular_responses += singular as u64;
        self.stats.openings += opened.len() as u64;
        self.n_events += 1;
        self.n_collisions += 1;
        self.events.push(Event {
            id: self.n_events - 1,
            kind: EventKind::Collision,
            strain: self.strain,
            i,
            k,
            v_coll,
            f_coll,
            omega_v,
            omega_c,
            delta_sigma,
            singular,
            opened,
            pre,
            fields,
        });
        Ok(true)
    }
}

/// A collision's linear response (NaN where it is singular) and its fields.
struct Response {
    f_coll: f64,
    omega_v: f64,
    omega_c: f64,
    delta_sigma: f64,
    singular: bool,
    fields: Option<Box<Fields>>,
}
