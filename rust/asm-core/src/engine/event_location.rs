//! Event location: the free pairs' gaps and rates, what counts as a collision, and the
//! earliest crossing inside a trial step (a force through zero, a gap through the event
//! tolerance) with the root finders that place it.
use super::*;

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// The earliest crossing inside a step of length `dt` that ends at `pos`, `bx` with forces
    /// `f` and non-affine velocities `vna`: a contact force below −`ftol` (its zero, linearly
    /// from the start) or a free pair of `free0` (gap and rate at the start) overlapping
    /// beyond `eh` (the cubic through both ends). ∞ when there is none. Marks the contacts
    /// whose force crossed in `crossed`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn first_crossing(&self, free0: &[(u32, u32, f64, f64)], f: &[f64], pos: &[Vect<D>], bx: LeBox, vna: &[Vect<D>], kappa: f64, dt: f64, ftol: f64, eh: f64, crossed: &mut [bool]) -> f64 {
        let mut t_est = f64::INFINITY;
        for (c, &f1) in f.iter().enumerate() {
            if self.mask[c] && f1 < -ftol && self.held.binary_search(&self.net[c]).is_err() {
                crossed[c] = true;
                let f0 = self.fnet[c];
                t_est = t_est.min(if f0 > f1 { dt * f0 / (f0 - f1) } else { 0.5 * dt });
            }
        }
        for &(i, k, h0, hd0) in free0 {
            let d = Self::separation(pos, bx, i, k);
            let h1 = d.norm() - self.radii[i as usize] - self.radii[k as usize];
            let level = crossing_level(h0, eh);
            if h1 < -eh && h1 < level {
                let hd1 = self.radial_velocity(&d, vna, kappa, i, k);
                t_est = t_est.min(hermite_first_root(h0, hd0, h1, hd1, dt, level));
            }
        }
        t_est
    }

    /// Non-contact neighbour pairs: (pair, gap, radial velocity).
    pub(super) fn free_pairs(
        &self,
        pos: &[Vect<D>],
        bx: LeBox,
        vna: &[Vect<D>],
        kappa: f64,
    ) -> Vec<(u32, u32, f64, f64)> {
        let mut out = Vec::with_capacity(self.nlist.pairs.len());
        for &(i, k) in &self.nlist.pairs {
            if self.is_contact((i, k)) {
                continue;
            }
            let d = Self::separation(pos, bx, i, k);
            let r = d.norm();
            let h = r - self.radii[i as usize] - self.radii[k as usize];
            let hd = self.radial_velocity(&d, vna, kappa, i, k);
            out.push((i, k, h, hd));
        }
        out
    }

    pub(super) fn force_scale(&self) -> f64 {
        let m = self.forces.len().max(1) as f64;
        (self.forces.iter().map(|f| f.abs()).sum::<f64>() / m).max(1e-300)
    }

    /// Relative radial velocity below which a touching pair is neither approaching nor
    /// separating: round-off of the velocities, and 10 times the accuracy to which the force
    /// solves hold the contact velocities (see `prox_converged`).
    pub(super) fn velocity_tol(&self) -> f64 {
        let fmax = self.forces.iter().fold(0.0f64, |a, f| a.max(f.abs()));
        1e-12 * (1.0 + self.vna.iter().map(|v| v.norm()).fold(0.0, f64::max)) + 10.0 * self.acc.solver_tol * 4.0 * fmax
    }

    /// A free pair at (or within the tolerance of) contact and approaching faster than
    /// round-off. (A pair that has just opened sits at a round-off gap with a round-off
    /// rate of either sign; it is not a collision. If it does approach, its rate grows past
    /// `vtol` or its gap past the event tolerance, and it collides then.) A pair overlapping by
    /// more than the event tolerance collides however slowly it approaches.
    pub(super) fn is_colliding(&self, h: f64, hd: f64, vtol: f64) -> bool {
        let eh = self.acc.event_tol * self.mean_diameter;
        h < eh && (hd < -vtol || (h < -eh && hd < 0.0))
    }

    pub(super) fn has_collision(&self, free: &[(u32, u32, f64, f64)]) -> bool {
        let vtol = self.velocity_tol();
        free.iter().any(|&(_, _, h, hd)| self.is_colliding(h, hd, vtol))
    }
}

/// The gap at which a free pair now at gap `h` counts as crossing into contact: inside the
/// tolerance band, below any round-off overlap already there; a pair already deeper than half
/// the band (it approaches slower than the solves resolve, or its collision was refused at
/// zero force) one band further down, so that it does not pin the step at its floor.
pub(super) fn crossing_level(h: f64, eh: f64) -> f64 {
    if h > -0.5 * eh {
        0.5 * (h.min(0.0) - eh)
    } else {
        h - eh
    }
}

/// When a free pair at gap `h`, closing at rate `-d`, is predicted to reach the gap `level`:
/// linearly, or, given its gap and rate `before` = (h, d, T) one step of length T earlier, along
/// the cubic through both ends (the quadratic root refined by Newton). A closing pair is not
/// trusted beyond twice its linear time; a pair predicted not to reach contact gives ∞.
pub(super) fn predicted_contact(h: f64, d: f64, before: Option<(f64, f64, f64)>, level: f64) -> f64 {
    let t_lin = if d < 0.0 { (h - level) / -d } else { f64::INFINITY };
    let Some((hp, dp, tp)) = before else { return t_lin };
    let b = (2.0 * (hp - h + d * tp) / tp - (d - dp)) / (tp * tp);
    let a = (d - dp + 3.0 * b * tp * tp) / (2.0 * tp);
    let c = h - level;
    // smallest positive root of c + d t + a t²
    let disc = d * d - 4.0 * a * c;
    let t0 = if a.abs() * c.abs() <= 1e-12 * d * d {
        t_lin
    } else if disc < 0.0 {
        f64::INFINITY
    } else {
        let q = -0.5 * (d + d.signum() * disc.sqrt());
        [q / a, c / q].into_iter().filter(|t| *t > 0.0).fold(f64::INFINITY, f64::min)
    };
    if !t0.is_finite() {
        return if d < 0.0 { 2.0 * t_lin } else { f64::INFINITY };
    }
    let mut t = t0;
    for _ in 0..3 {
        let g = c + t * (d + t * (a + t * b));
        let gd = d + t * (2.0 * a + 3.0 * b * t);
        if gd >= 0.0 {
            t = t0;
            break;
        }
        t -= g / gd;
    }
    if !(t > 0.0 && t.is_finite()) {
        t = t0;
    }
    t.min(2.0 * t_lin)
}

/// First time in (0, dt] at which the cubic Hermite interpolant of a gap (values `h0`, `h1`,
/// slopes `d0`, `d1` at the ends) falls below `level` (h0 > level > h1 assumed; falls back to
/// the secant).
pub(super) fn hermite_first_root(h0: f64, d0: f64, h1: f64, d1: f64, dt: f64, level: f64) -> f64 {
    let p = |s: f64| {
        let [a0, b0, a1, b1] = hermite(s, dt);
        -level + a0 * h0 + b0 * d0 + a1 * h1 + b1 * d1
    };
    if h0 <= level {
        return 0.0;
    }
    let n = 16;
    let mut lo = 0.0;
    let mut hi = 1.0;
    for q in 1..=n {
        let s = q as f64 / n as f64;
        if p(s) < 0.0 {
            hi = s;
            lo = (q - 1) as f64 / n as f64;
            break;
        }
    }
    if p(hi) >= 0.0 {
        return dt * (h0 - level) / (h0 - h1);
    }
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if p(mid) >= 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    dt * hi
}

/// The cubic Hermite basis at the fraction `s` of an interval of length `dt`: the weights of
/// the values at its ends and of their derivatives (those times `dt`), `[v0, d0, v1, d1]`.
pub(super) fn hermite(s: f64, dt: f64) -> [f64; 4] {
    let (s2, s3) = (s * s, s * s * s);
    [2.0 * s3 - 3.0 * s2 + 1.0, (s3 - 2.0 * s2 + s) * dt, 3.0 * s2 - 2.0 * s3, (s3 - s2) * dt]
}
