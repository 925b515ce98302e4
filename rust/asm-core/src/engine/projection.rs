//! Projection onto the contact manifold: Gauss–Newton back to exact touching, with the
//! box's dilation at constant pressure.
use super::*;

/// Relative residual of the projection's $N^{-1} r$ (see `project`).
const PROJECTION_W_TOL: f64 = 1e-6;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// Gauss–Newton projection of `pos` onto $h_c = 0$ for the active contacts of `net`:
    /// $N\lambda = -h$, $R \mathrel{+}= S^\top\lambda$. Adds the moves to `du`. At constant pressure
    /// the box dilation ε is a degree of freedom too (it changes each gap by $\varepsilon r_c$):
    /// the minimum-norm step of both solves $(N + r r^\top / |r|^2)\lambda = -h$, so that a
    /// rigid loop through the box, whose gaps particle moves alone cannot close, is closed by
    /// the box. Returns whether anything moved (false: every gap was within tolerance).
    pub(super) fn project(&mut self, pos: &mut [Vect<D>], bx: &mut LeBox, net: &[(u32, u32)], mask: &[bool], du: &mut [Vect<D>]) -> Result<bool> {
        if !mask.iter().any(|&a| a) {
            return Ok(false);
        }
        let dilates = matches!(self.ensemble, Ensemble::Pressure { .. });
        let tol = self.acc.projection_tol * self.mean_diameter;
        let mut hmax = 0.0;
        for it in 0..12 {
            let geo = self.geometry(pos, *bx, net);
            hmax = (0..net.len()).filter(|&c| mask[c]).fold(0.0f64, |a, c| a.max(geo.gap[c].abs()));
            if hmax <= tol {
                return Ok(it > 0);
            }
            let masked = |v: &[f64], sign: f64| -> Vec<f64> { (0..net.len()).map(|c| if mask[c] { sign * v[c] } else { 0.0 }).collect() };
            let mut lam = masked(&geo.gap, -1.0);
            // the first iteration reuses the last factor of this network (a nearby Jacobian)
            // if there is one; later ones solve with N at the current positions
            let found = if it == 0 { self.lin.find(net, mask) } else { None };
            let stale = found.is_some();
            let j = match found {
                Some(j) => j,
                None => {
                    self.epoch += 1;
                    self.factor(net, mask, &geo, self.epoch)
                }
            };
            let mut w = dilates.then(|| masked(&geo.r, 1.0));
            match (stale, w.as_deref_mut()) {
                // λ and w in one pass over the factor
                (true, Some(w)) => self.lin.solve_stale(j, &mut [&mut lam, w]),
                (true, None) => self.lin.solve_stale(j, &mut [&mut lam]),
                (false, _) => self.lin.solve(j, &mut lam, Tol::or_abs(0.1 * tol)),
            }
            if let Some(mut w) = w {
                // Sherman–Morrison for the rank-one term r rᵀ/c; w = N⁻¹r enters the step as
                // λ's part along it, so a relative error ε of w errs the step by ε|λ| (the gaps
                // decide when the iteration stops)
                if !stale {
                    self.lin.solve(j, &mut w, Tol { rel: PROJECTION_W_TOL, abs: 0.0 });
                }
                let rm = masked(&geo.r, 1.0);
                let dot = |a: &[f64]| -> f64 { (0..net.len()).filter(|&c| mask[c]).map(|c| geo.r[c] * a[c]).sum() };
                let c = dot(&rm);
                let coef = dot(&lam) / (c + dot(&w));
                lam.iter_mut().zip(&w).for_each(|(l, w)| *l -= coef * w);
                let eps = dot(&lam) / c;
                for p in pos.iter_mut() {
                    *p *= 1.0 + eps;
                }
                bx.length *= 1.0 + eps;
                bx.offset *= 1.0 + eps;
            }
            for (c, &(i, k)) in net.iter().enumerate().filter(|&(c, _)| mask[c]) {
                let n = Vect::<D>::from_column_slice(&geo.normals[c * D..c * D + D]) * lam[c];
                pos[k as usize] += n;
                pos[i as usize] -= n;
                du[k as usize] += n;
                du[i as usize] -= n;
            }
        }
        if hmax <= tol.max(1e-12 * self.mean_diameter) {
            return Ok(true);
        }
        Err(AsmError::Numerical {
            strain: self.strain,
            what: format!("projection onto the contact manifold stalled at |h| = {hmax:.3e}"),
        })
    }
}
