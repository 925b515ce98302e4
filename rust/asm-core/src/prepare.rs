//! Preparation of a sheared steady state from a seeded random start.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::broadphase::{BroadPhase, Dim, LeBox};
use crate::engine::{Interrupt, Simulation};
use crate::error::{AsmError, Result};
use crate::observe::Observe;
use crate::params::{Accuracy, Ensemble};

/// Particle size distribution, with number-mean diameter 1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Sizes {
    /// All diameters 1.
    Monodisperse,
    /// 50:50 mixture with diameter ratio `ratio` (large / small).
    Bidisperse {
        /// Large over small diameter (> 1).
        ratio: f64,
    },
    /// Diameters uniform between d_min and `ratio`·d_min.
    Polydisperse {
        /// Largest over smallest diameter (> 1).
        ratio: f64,
    },
}

/// What the preparation aims at.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// Constant pressure p* (the run stays at constant pressure).
    Pressure(f64),
    /// Packing fraction φ (compress until reached, then constant volume).
    PackingFraction(f64),
}

/// Compression cap at constant pressure once the target is reached: a transiently floppy
/// network (one that carries no pressure until its next collision) is compressed at most this
/// fast, so that p = p* holds except in such transients.
pub const RUN_COMPRESSION_CAP: f64 = 10.0;

/// Parameters of [`prepare`].
#[derive(Clone, Copy, Debug)]
pub struct PrepareParams {
    /// Number of particles.
    pub n: usize,
    /// Size distribution.
    pub sizes: Sizes,
    /// Pressure or packing fraction.
    pub target: Target,
    /// Seed of the random start.
    pub seed: u64,
    /// Largest compression rate −κ per unit strain while the state is dilute.
    pub max_compression_rate: f64,
    /// Strain sheared at the target before the state is returned.
    pub equilibration_strain: f64,
    /// How a pressure target is approached from the soft start.
    pub start: Start,
    /// Accuracy knobs.
    pub accuracy: Accuracy,
}

/// How [`prepare`] approaches a pressure target from its soft start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Start {
    /// Compressed under shear by the ASM itself at the capped rate, from φ = 0.80 (2D) or
    /// 0.58 (3D): the target is approached from below, one collision at a time.
    #[default]
    Compression,
    /// The soft packing first compressed towards jamming by FIRE and its near contacts closed
    /// (see [`Simulation::from_near_contacts`]), then compressed under shear as above if it
    /// cannot carry the target yet: 3D N = 2000 from random to p = 100 in 220 s instead of
    /// 27 min, to p = 1000 in 216 s instead of hours. The state is not the compression's
    /// (3D N = 2000 p = 100: denser and more connected), so the
    /// equilibration approaches the steady state from another side. Falls back on the
    /// compression when that start is denser than the target (the pressure constraint would
    /// dilate it, κ > 0).
    NearJamming,
}

impl Start {
    /// The scene's and the Python API's name.
    pub fn name(self) -> &'static str {
        match self {
            Start::Compression => "compression",
            Start::NearJamming => "near_jamming",
        }
    }

    /// The start of a name.
    pub fn from_name(name: &str) -> Option<Self> {
        [Start::Compression, Start::NearJamming].into_iter().find(|s| s.name() == name)
    }
}

impl Default for PrepareParams {
    fn default() -> Self {
        PrepareParams {
            n: 256,
            sizes: Sizes::Bidisperse { ratio: 1.4 },
            target: Target::Pressure(100.0),
            seed: 0,
            max_compression_rate: 0.1,
            equilibration_strain: 1.0,
            start: Start::Compression,
            accuracy: Accuracy::default(),
        }
    }
}

/// Diameters of `n` particles drawn from `sizes` (number mean 1), largest first.
pub fn diameters(n: usize, sizes: Sizes, rng: &mut impl Rng) -> Result<Vec<f64>> {
    let mut d = match sizes {
        Sizes::Monodisperse => vec![1.0; n],
        Sizes::Bidisperse { ratio } => {
            check_ratio(ratio)?;
            let small = 2.0 / (1.0 + ratio);
            (0..n).map(|i| if i < n / 2 { small * ratio } else { small }).collect()
        }
        Sizes::Polydisperse { ratio } => {
            check_ratio(ratio)?;
            let small = 2.0 / (1.0 + ratio);
            (0..n).map(|_| small * (1.0 + (ratio - 1.0) * rng.random::<f64>())).collect()
        }
    };
    // exact number mean 1
    let mean = d.iter().sum::<f64>() / n as f64;
    d.iter_mut().for_each(|x| *x /= mean);
    d.sort_by(|a, b| b.total_cmp(a));
    Ok(d)
}

fn check_ratio(ratio: f64) -> Result<()> {
    if ratio.is_finite() && (1.0..=100.0).contains(&ratio) {
        Ok(())
    } else {
        Err(AsmError::invalid("size_ratio", ratio, "a number in [1, 100]"))
    }
}

fn ball_volume(d: usize, a: f64) -> f64 {
    if d == 2 {
        std::f64::consts::PI * a * a
    } else {
        4.0 / 3.0 * std::f64::consts::PI * a * a * a
    }
}

/// Random sequential placement of disks/spheres of the given radii at packing fraction `phi`,
/// with gaps of at least 1 % of a diameter. `None` if it fails.
fn random_start<const D: usize>(radii: &[f64], phi: f64, rng: &mut impl Rng) -> Option<(Vec<[f64; D]>, f64)> {
    let vol: f64 = radii.iter().map(|&a| ball_volume(D, a)).sum();
    let l = (vol / phi).powf(1.0 / D as f64);
    let amax = radii.iter().cloned().fold(0.0, f64::max);
    let cell = 2.0 * amax * 1.01;
    let nc = ((l / cell).floor() as usize).max(1);
    let cw = l / nc as f64;
    let mut grid: Vec<Vec<usize>> = vec![Vec::new(); nc.pow(D as u32)];
    let mut pos: Vec<[f64; D]> = Vec::with_capacity(radii.len());
    let cell_of = |p: &[f64; D]| -> [usize; D] {
        let mut c = [0usize; D];
        for x in 0..D {
            c[x] = ((p[x] / cw) as usize).min(nc - 1);
        }
        c
    };
    let flat = |c: &[usize; D]| c.iter().fold(0, |acc, &v| acc * nc + v);
    for (i, &a) in radii.iter().enumerate() {
        let mut placed = false;
        for _ in 0..20_000 {
            let mut p = [0.0; D];
            for x in p.iter_mut() {
                *x = rng.random::<f64>() * l;
            }
            let c = cell_of(&p);
            let mut ok = true;
            let span = if nc >= 3 { 1 } else { nc as isize };
            'scan: for off in 0..(3usize.pow(D as u32)) {
                let mut cc = [0usize; D];
                let mut o = off;
                for x in 0..D {
                    let dv = (o % 3) as isize - 1;
                    o /= 3;
                    if span < 1 && dv != 0 {
                        continue 'scan;
                    }
                    cc[x] = (c[x] as isize + dv).rem_euclid(nc as isize) as usize;
                }
                for &j in &grid[flat(&cc)] {
                    let mut r2 = 0.0;
                    for x in 0..D {
                        let mut dx = pos[j][x] - p[x];
                        dx -= l * (dx / l).round();
                        r2 += dx * dx;
                    }
                    let s = (a + radii[j]) * 1.01;
                    if r2 < s * s {
                        ok = false;
                        break 'scan;
                    }
                }
            }
            if ok {
                grid[flat(&c)].push(i);
                pos.push(p);
                placed = true;
                break;
            }
        }
        if !placed {
            return None;
        }
    }
    Some((pos, l))
}

/// Relaxes `x` (flat, D per particle, in a periodic cube of side `l`) by FIRE (Bitzek et al.
/// 2006) on the harmonic overlap energy until no pair overlaps, within `budget` iterations.
/// Below jamming the energy vanishes in finitely many steps. Returns whether it did; polls
/// `stop` every 1000 iterations.
fn relax<const D: usize>(x: &mut [f64], l: f64, radii: &[f64], budget: usize, stop: &dyn Fn() -> bool) -> Result<bool>
where
    Dim<D>: BroadPhase,
{
    let n = radii.len();
    let dmean = 2.0 * radii.iter().sum::<f64>() / n as f64;
    let margin = 0.3 * dmean;
    let forces = |x: &[f64], pairs: &[(u32, u32)], f: &mut [f64]| -> bool {
        f.iter_mut().for_each(|v| *v = 0.0);
        let mut overlap = false;
        for &(i, k) in pairs {
            let (i, k) = (i as usize, k as usize);
            let mut d = [0.0; D];
            for a in 0..D {
                d[a] = x[k * D + a] - x[i * D + a];
                d[a] -= l * (d[a] / l).round();
            }
            let r = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            let s = radii[i] + radii[k];
            if r < s {
                overlap = true;
                let g = (s - r) / (s * r.max(1e-300));
                for a in 0..D {
                    f[k * D + a] += g * d[a];
                    f[i * D + a] -= g * d[a];
                }
            }
        }
        overlap
    };
    let mut f = vec![0.0; n * D];
    let mut v = vec![0.0; n * D];
    let bx = LeBox { length: l, offset: 0.0 };
    let mut pairs = Dim::<D>::candidate_pairs_cells(x, radii, margin, bx);
    let mut moved = vec![0.0f64; n];
    let (mut dt, dt_max, mut alpha, mut n_pos) = (0.05 * dmean, 0.5 * dmean, 0.1, 0usize);
    let mut overlap = forces(x, &pairs, &mut f);
    for it in 0..budget {
        if !overlap {
            return Ok(true);
        }
        if it % 1000 == 999 && stop() {
            return Err(AsmError::Interrupted { strain: 0.0 });
        }
        // semi-implicit Euler with a bounded displacement
        for a in 0..n * D {
            v[a] += f[a] * dt;
        }
        let mut rebuild = false;
        for i in 0..n {
            let step = (0..D).map(|a| (v[i * D + a] * dt).powi(2)).sum::<f64>().sqrt();
            let scale = if step > 0.05 * dmean { 0.05 * dmean / step } else { 1.0 };
            for a in 0..D {
                x[i * D + a] = (x[i * D + a] + v[i * D + a] * dt * scale).rem_euclid(l);
            }
            moved[i] += step * scale;
            rebuild |= moved[i] > 0.5 * margin;
        }
        if rebuild {
            pairs = Dim::<D>::candidate_pairs_cells(x, radii, margin, bx);
            moved.iter_mut().for_each(|m| *m = 0.0);
        }
        overlap = forces(x, &pairs, &mut f);
        let power: f64 = f.iter().zip(&v).map(|(a, b)| a * b).sum();
        if power > 0.0 {
            let (vn, fn_) = (v.iter().map(|a| a * a).sum::<f64>().sqrt(), f.iter().map(|a| a * a).sum::<f64>().sqrt());
            for a in 0..n * D {
                v[a] = (1.0 - alpha) * v[a] + alpha * vn * f[a] / fn_.max(1e-300);
            }
            n_pos += 1;
            if n_pos > 5 {
                dt = (dt * 1.1).min(dt_max);
                alpha *= 0.99;
            }
        } else {
            v.iter_mut().for_each(|a| *a = 0.0);
            dt *= 0.5;
            alpha = 0.1;
            n_pos = 0;
        }
    }
    Ok(!overlap)
}

/// FIRE iterations of one relaxation of [`soft_start`] before its density counts as jammed.
const RELAX_BUDGET: usize = 200_000;
/// Gaps (in mean diameters) of the jammed start that are closed by projection before the
/// hard-sphere compression (see [`Simulation::from_near_contacts`]).
const NEAR_CONTACT: f64 = 0.01;
/// FIRE iterations of one compression step of [`jammed_start`]: near jamming FIRE slows
/// down, and with 2e4 the 3D N = 2000 start stopped at φ 0.619, too loose to carry p = 1000
/// within the compression cap; with 1e5 it reaches 0.628 and carries it (216 s in all).
const JAM_BUDGET: usize = 100_000;

/// A dense start without overlaps: uniformly random centres at packing fraction `phi`,
/// relaxed (see [`relax`]); if that fails within the budget, the configuration is expanded
/// by 1 % and relaxed again. Returns the positions (flat), the box side and the packing
/// fraction reached.
fn soft_start<const D: usize>(radii: &[f64], phi: f64, rng: &mut impl Rng, stop: &dyn Fn() -> bool) -> Result<(Vec<f64>, f64, f64)>
where
    Dim<D>: BroadPhase,
{
    let vol: f64 = radii.iter().map(|&a| ball_volume(D, a)).sum();
    let mut l = (vol / phi).powf(1.0 / D as f64);
    let mut x: Vec<f64> = (0..radii.len() * D).map(|_| rng.random::<f64>() * l).collect();
    while !relax::<D>(&mut x, l, radii, RELAX_BUDGET, stop)? {
        x.iter_mut().for_each(|a| *a *= 1.01);
        l *= 1.01;
    }
    Ok((x, l, vol / l.powi(D as i32)))
}

/// Flat coordinates, D per particle, as points.
fn points<const D: usize>(x: &[f64]) -> Vec<[f64; D]> {
    x.chunks(D).map(|c| std::array::from_fn(|a| c[a])).collect()
}

/// A soft start `x` (flat, box side `l`) compressed towards jamming: the packing fraction is
/// raised by a step (positions scaled with the box) and the overlaps relaxed away again,
/// while that succeeds within [`JAM_BUDGET`] iterations; a failed step is halved, down to
/// 1e-3. The box stays at least `lmin`. Ends just below the soft jamming density of this
/// protocol, so that the hard-sphere compression under shear that follows only closes the
/// last gaps. Returns the positions, the box side and the packing fraction.
fn jammed_start<const D: usize>(mut x: Vec<f64>, mut l: f64, radii: &[f64], lmin: f64, stop: &dyn Fn() -> bool) -> Result<(Vec<f64>, f64, f64)>
where
    Dim<D>: BroadPhase,
{
    let vol: f64 = radii.iter().map(|&a| ball_volume(D, a)).sum();
    let mut step: f64 = 0.02;
    while step >= 1e-3 {
        let s = (1.0 + step).powf(-1.0 / D as f64);
        let mut y: Vec<f64> = x.iter().map(|a| a * s).collect();
        if l * s > lmin && relax::<D>(&mut y, l * s, radii, JAM_BUDGET, stop)? {
            (x, l) = (y, l * s);
        } else {
            step *= 0.5;
        }
    }
    Ok((x, l, vol / l.powi(D as i32)))
}

/// The hard-sphere state at pressure `target` from the soft start `x` (flat, box side `l`)
/// compressed towards jamming (see [`jammed_start`]), its pairs within [`NEAR_CONTACT`] of
/// touching closed (see [`Simulation::from_near_contacts`]): `None` when it is denser than
/// the target (the pressure constraint dilates it, κ > 0: the target lies below this
/// protocol's jamming, and the compression from the soft start approaches it from below
/// instead) or cannot be solved. Returns it and its packing fraction.
fn near_jamming_start<const D: usize>(x: &[f64], l: f64, radii: &[f64], lmin: f64, ens: Ensemble, acc: Accuracy, stop: &dyn Fn() -> bool) -> Result<Option<(Simulation<D>, f64)>>
where
    Dim<D>: BroadPhase,
{
    let (y, l, phi) = jammed_start::<D>(x.to_vec(), l, radii, lmin, stop)?;
    let Ok(sim) = Simulation::<D>::from_near_contacts(points(&y), radii.to_vec(), l, ens, acc, NEAR_CONTACT) else {
        return Ok(None);
    };
    Ok((sim.dilation_rate() <= 0.0).then_some((sim, phi)))
}

/// Strain of one chunk of a [`Preparation`]: each ends canonicalised, so that a preparation
/// checkpointed between chunks and restored continues bit for bit.
pub const CHUNK: f64 = 0.01;

/// What a [`Preparation`] is doing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// Compressed under shear at the capped rate towards the target.
    Compression,
    /// Sheared at the target for the equilibration strain.
    Equilibration,
    /// Finished: the state is the steady state asked for (strain 0, empty log).
    Done,
}

impl Stage {
    /// The name shown in progress and status files.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Compression => "compression",
            Stage::Equilibration => "equilibration",
            Stage::Done => "done",
        }
    }
}

/// The part of a preparation after its start ([`start`]): the compression under shear to the
/// target, then the equilibration strain, advanced a [`CHUNK`] at a time by
/// [`Preparation::advance`] so that a caller can report progress, checkpoint (save the
/// simulation and this) and stop between chunks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Preparation {
    /// The target.
    pub target: Target,
    /// Largest compression rate while compressing.
    pub max_compression_rate: f64,
    /// Strain past which the compression fails as not reaching the target.
    pub give_up: f64,
    /// Strain of shear at the target.
    pub equilibration_strain: f64,
    /// Strain at which the compression ended (`None` while compressing).
    pub compressed_at: Option<f64>,
    /// Whether it has finished.
    pub done: bool,
}

impl Preparation {
    /// The stage it is in.
    pub fn stage(&self) -> Stage {
        match (self.done, self.compressed_at) {
            (true, _) => Stage::Done,
            (false, None) => Stage::Compression,
            (false, Some(_)) => Stage::Equilibration,
        }
    }

    /// Advances `sim` by one chunk of the current stage (or ends a stage) and returns the
    /// stage it is in afterwards. Every chunk ends canonicalised.
    pub fn advance<const D: usize>(&mut self, sim: &mut Simulation<D>) -> Result<Stage>
    where
        Dim<D>: BroadPhase,
    {
        match self.stage() {
            Stage::Done => {}
            Stage::Compression => {
                let compressed = match self.target {
                    Target::Pressure(target) => {
                        if sim.dilation_rate() > -self.max_compression_rate {
                            // dense from here on: the cap only guards against transient floppy states
                            sim.set_ensemble(Ensemble::Pressure { target, max_compression_rate: RUN_COMPRESSION_CAP.max(self.max_compression_rate) })?;
                            true
                        } else if sim.strain() > self.give_up {
                            return Err(AsmError::Numerical {
                                strain: sim.strain(),
                                what: format!("preparation did not reach pressure {target} within strain {:.1}", self.give_up),
                            });
                        } else {
                            sim.run(CHUNK)?;
                            false
                        }
                    }
                    Target::PackingFraction(phi) => {
                        let reached = phi <= sim.packing_fraction() || sim.compress_to(phi, sim.strain() + CHUNK, self.give_up)?;
                        if reached {
                            sim.set_ensemble(Ensemble::Volume)?;
                        }
                        reached
                    }
                };
                if compressed {
                    self.compressed_at = Some(sim.strain());
                }
                sim.canonicalize()?;
            }
            Stage::Equilibration => {
                let left = self.compressed_at.unwrap_or(0.0) + self.equilibration_strain - sim.strain();
                if left > 0.0 {
                    sim.run(left.min(CHUNK))?;
                    sim.canonicalize()?;
                } else {
                    sim.reset_log();
                    self.done = true;
                }
            }
        }
        Ok(self.stage())
    }

    /// Advances until done.
    pub fn finish<const D: usize>(&mut self, sim: &mut Simulation<D>) -> Result<()>
    where
        Dim<D>: BroadPhase,
    {
        while self.advance(sim)? != Stage::Done {}
        Ok(())
    }
}

/// Starts turning `sim` (typically the end of a run at a nearby pressure) into a steady state
/// at another pressure: the target set to `pressure`, then (see [`Preparation::advance`])
/// compressed under shear at most at `max_compression_rate` until it is reached (or dilated),
/// and `equilibration_strain` of shear. Far cheaper than [`prepare`] near jamming, where the
/// compression from a random start is long. Observations are off until it is done.
pub fn start_from<const D: usize>(sim: &mut Simulation<D>, pressure: f64, max_compression_rate: f64, equilibration_strain: f64) -> Result<Preparation>
where
    Dim<D>: BroadPhase,
{
    if !(pressure.is_finite() && pressure > 0.0) {
        return Err(AsmError::invalid("pressure", pressure, "a finite number > 0"));
    }
    if !(max_compression_rate.is_finite() && max_compression_rate > 0.0) {
        return Err(AsmError::invalid("max_compression_rate", max_compression_rate, "a finite number > 0"));
    }
    if !(equilibration_strain.is_finite() && equilibration_strain >= 0.0) {
        return Err(AsmError::invalid("equilibration_strain", equilibration_strain, "a finite number >= 0"));
    }
    sim.set_ensemble(Ensemble::Pressure { target: pressure, max_compression_rate })?;
    sim.reset_log();
    Ok(Preparation {
        target: Target::Pressure(pressure),
        max_compression_rate,
        give_up: 20.0 + 10.0 / max_compression_rate,
        equilibration_strain,
        compressed_at: None,
        done: false,
    })
}

/// [`start_from`] run to the end. Ends with strain 0 and an empty log; the observations are
/// kept; on an error `sim` is the last state reached.
pub fn prepare_from<const D: usize>(sim: &mut Simulation<D>, pressure: f64, max_compression_rate: f64, equilibration_strain: f64) -> Result<()>
where
    Dim<D>: BroadPhase,
{
    let observe = sim.observe();
    let mut prep = start_from(sim, pressure, max_compression_rate, equilibration_strain)?;
    sim.set_observe(Observe::NONE)?;
    prep.finish(sim)?;
    sim.set_observe(observe)?;
    Ok(())
}

/// A steady state of N particles prepared from a seeded random start: a dense packing
/// without overlaps below jamming (FIRE on soft overlaps; random sequential addition when
/// the target packing fraction is dilute; for a pressure target with
/// [`Start::NearJamming`], compressed towards jamming and its near contacts closed, see
/// [`jammed_start`] and [`Simulation::from_near_contacts`]), compressed under shear at a bounded rate up to the
/// target pressure (then constant pressure) or the target packing fraction (then constant
/// volume), then `equilibration_strain` of shear. The returned state has strain 0
/// and an empty event log. Same seed and build: same state.
pub fn prepare<const D: usize>(p: &PrepareParams) -> Result<Simulation<D>>
where
    Dim<D>: BroadPhase,
{
    let (mut sim, mut prep) = start::<D>(p, None)?;
    prep.finish(&mut sim)?;
    if sim.exact_events() {
        sim.set_observe(Observe::default())?;
    }
    Ok(sim)
}

/// The start of [`prepare`]: the random (or near-jamming) state, with observations off and
/// `interrupt` installed, and the [`Preparation`] that finishes it. `interrupt` is polled
/// in the FIRE relaxations too.
pub fn start<const D: usize>(p: &PrepareParams, interrupt: Option<Interrupt>) -> Result<(Simulation<D>, Preparation)>
where
    Dim<D>: BroadPhase,
{
    if p.n < 2 {
        return Err(AsmError::invalid("n", p.n, "an integer >= 2"));
    }
    if !(p.equilibration_strain.is_finite() && p.equilibration_strain >= 0.0) {
        return Err(AsmError::invalid("equilibration_strain", p.equilibration_strain, "a finite number >= 0"));
    }
    if !(p.max_compression_rate.is_finite() && p.max_compression_rate > 0.0) {
        return Err(AsmError::invalid("max_compression_rate", p.max_compression_rate, "a finite number > 0"));
    }
    match p.target {
        Target::Pressure(x) if !(x.is_finite() && x > 0.0) => {
            return Err(AsmError::invalid("pressure", x, "a finite number > 0"))
        }
        Target::PackingFraction(x) if !(x.is_finite() && x > 0.0 && x < 1.0) => {
            return Err(AsmError::invalid("phi", x, "a number in (0, 1)"))
        }
        _ => {}
    }
    let stop = || interrupt.as_ref().is_some_and(|f| f());
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let radii: Vec<f64> = diameters(p.n, p.sizes, &mut rng)?.iter().map(|d| d / 2.0).collect();
    // the start: dense but below jamming, so that the compression under shear is short
    let (rsa_max, dense) = if D == 2 { (0.3, 0.80) } else { (0.2, 0.58) };
    let mut phi0 = match p.target {
        Target::Pressure(_) => dense,
        // a little below the target, so that `compress_to` lands on it exactly
        Target::PackingFraction(x) => 0.97 * x.min(dense),
    };
    // a box big enough for the neighbour search
    let amax = radii.iter().cloned().fold(0.0, f64::max);
    let lmin = 2.0 * (2.0 * amax + p.accuracy.skin) * 1.05;
    let vol: f64 = radii.iter().map(|&a| ball_volume(D, a)).sum();
    phi0 = phi0.min(vol / lmin.powi(D as i32));
    let (pos, l) = if phi0 > rsa_max {
        let (x, l, phi) = soft_start::<D>(&radii, phi0, &mut rng, &stop)?;
        phi0 = phi;
        (x, l)
    } else {
        loop {
            if let Some((pos, l)) = random_start::<D>(&radii, phi0, &mut rng) {
                break (pos.iter().flatten().cloned().collect(), l);
            }
            phi0 *= 0.8;
        }
    };
    let (mut sim, give_up) = match p.target {
        Target::Pressure(target) => {
            let ens = Ensemble::Pressure { target, max_compression_rate: p.max_compression_rate };
            let near = if p.start == Start::NearJamming && phi0 > rsa_max { near_jamming_start::<D>(&pos, l, &radii, lmin, ens, p.accuracy, &stop)? } else { None };
            let sim = match near {
                Some((sim, phi)) => {
                    phi0 = phi;
                    sim
                }
                None => Simulation::<D>::from_state(points(&pos), radii, l, 0.0, ens, p.accuracy)?,
            };
            (sim, 20.0 + 10.0 * (1.0 / phi0).ln() / p.max_compression_rate)
        }
        Target::PackingFraction(phi) => {
            // compression at the capped rate; a constant-pressure ensemble at a pressure no
            // flowing state reaches lets rigid loops through the box dilate instead of jamming
            let ens = Ensemble::Pressure { target: 1e7, max_compression_rate: p.max_compression_rate };
            let sim = Simulation::<D>::from_state(points(&pos), radii, l, 0.0, ens, p.accuracy)?;
            (sim, 20.0 + 10.0 * (phi / phi0).ln() / p.max_compression_rate)
        }
    };
    sim.set_observe(Observe::NONE)?;
    sim.set_interrupt(interrupt);
    let prep = Preparation { target: p.target, max_compression_rate: p.max_compression_rate, give_up, equilibration_strain: p.equilibration_strain, compressed_at: None, done: false };
    Ok((sim, prep))
}
