//! The event-driven ASM engine, written once for D = 2 and D = 3.
//!
//! Between events the contact network is fixed and the system moves on the constraint
//! manifold (every contact at exactly touching distance) with the velocities of the exact
//! solve: a third-order Runge–Kutta step under an embedded error estimate, then a
//! Gauss–Newton projection back onto the manifold. A step ends at the earliest collision of
//! an approaching pair, force zero-crossing of a contact, or the accuracy bound; events are located to a tolerance and resolved one at a time with the
//! LCP $f = \arg\min_{f \ge 0} \tfrac12 f^\top N f + f^\top (\gamma + \kappa r)$.

use nalgebra::SVector;

use crate::broadphase::{min_image, BroadPhase, Dim, LeBox};
use crate::error::{AsmError, Result};
use crate::null_space::{min_norm, null_basis, orthogonal_to, NullOps};
use crate::observe::{rattlers, Fields, Observe, PreState};
use crate::params::{Accuracy, Ensemble};
use crate::record::Configuration;
use crate::solver::{Factors, NMatrix, SolveCounts, SolverPolicy, Tol};

/// A D-vector.
pub type Vect<const D: usize> = SVector<f64, D>;

/// What happened at an event.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// An approaching pair reached contact.
    Collision,
    /// A contact opened between collisions (its force decayed to zero).
    Opening,
}

/// One event, with the linear-response observables of DESIGN §2 for collisions.
#[derive(Clone, Debug)]
pub struct Event {
    /// Number of the event in the simulation's log, from 0 (kept across checkpoints).
    pub id: u64,
    /// Collision or opening.
    pub kind: EventKind,
    /// Strain at the event.
    pub strain: f64,
    /// First particle of the pair.
    pub i: u32,
    /// Second particle of the pair.
    pub k: u32,
    /// Relative radial velocity just before contact (negative: approaching). NaN for openings.
    pub v_coll: f64,
    /// Force of the new contact in the linear response, $-\Omega_v v_{coll}$. NaN for openings
    /// and for collisions whose response was not asked for ([`Observe::response_every`]); so
    /// are the next three.
    pub f_coll: f64,
    /// $\Omega_v = \langle\alpha|N_a^{-1}|\alpha\rangle$. NaN for openings.
    pub omega_v: f64,
    /// $\Omega_c = |\Delta f|^2 / f_{coll}^2$. NaN for openings.
    pub omega_c: f64,
    /// Jump of the shear stress in the linear response, $-\langle\gamma|\Delta f\rangle/\Omega$.
    pub delta_sigma: f64,
    /// The collision closes a state of self-stress: $e_\alpha$ is not in the range of $N_a$,
    /// so the linear response does not exist (f_coll, Ω_v, Ω_c and Δσ are NaN). Detected as
    /// $\rho\,\Omega_v >$ [`SINGULAR_RESPONSE`] with the solves' shift ρ.
    pub singular: bool,
    /// Contacts opened by this collision: (i, k, force just before the collision).
    pub opened: Vec<(u32, u32, f64)>,
    /// The state just before the collision, if asked for.
    pub pre: Option<PreState>,
    /// The response fields, if asked for.
    pub fields: Option<Box<Fields>>,
}

/// Work counters, for tests (what was computed) and benchmarks.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Stats {
    /// Collisions resolved.
    pub collisions: u64,
    /// Contacts opened, at collisions or between them.
    pub openings: u64,
    /// Accepted integration steps.
    pub steps: u64,
    /// Trial steps rejected while locating events.
    pub rejected_steps: u64,
    /// Iterations of the active-set LCP solver.
    pub lcp_iterations: u64,
    /// Neighbour-list rebuilds.
    pub neighbour_rebuilds: u64,
    /// Symbolic factorisations of N.
    pub symbolic: u64,
    /// Numeric factorisations of N.
    pub numeric: u64,
    /// Pairs of triangular solves with a factor of N.
    pub solves: u64,
    /// Conjugate-gradient iterations (solver policy `Pcg`).
    pub pcg_iterations: u64,
    /// Proximal steps of the force solves (each one or two solves).
    pub prox_steps: u64,
    /// Force solutions whose part along free states of self-stress was projected out
    /// (the minimum-norm rule on a singular N).
    pub self_stress_pins: u64,
    /// Linear responses computed at collisions.
    pub responses: u64,
    /// Collisions logged whose response does not exist (they close a state of self-stress).
    pub singular_responses: u64,
    /// Pre-collision states computed.
    pub pre_states: u64,
    /// Response fields computed.
    pub fields: u64,
}

/// Geometry of a list of pairs at given positions.
#[derive(Clone, Debug, Default)]
struct Geometry {
    /// Unit normals, flat, D per pair.
    normals: Vec<f64>,
    /// Centre distances $r_c$.
    r: Vec<f64>,
    /// Affine strain rates $\gamma_c = r_c n_{cx} n_{cy}$.
    gamma: Vec<f64>,
    /// Gaps $h_c$.
    gap: Vec<f64>,
}

/// What one trial step gave.
enum Attempt<const D: usize> {
    /// The end of the step.
    Done(Trial<D>),
    /// A crossing at this time inside the step, seen at the predictor.
    Early(f64),
    /// The step's error estimate exceeds `trajectory_tol`: retry with this length.
    Inaccurate(f64),
    /// The network has no solution over the step.
    Unsolvable,
}

/// A candidate end of step.
struct Trial<const D: usize> {
    pos: Vec<Vect<D>>,
    bx: LeBox,
    geo: Geometry,
    forces: Vec<f64>,
    kappa: f64,
    vna: Vec<Vect<D>>,
    /// Non-affine displacement of each particle over the step.
    du: Vec<Vect<D>>,
    /// The step length that would bring the error estimate to 0.9 `trajectory_tol`.
    next_dt: f64,
}

struct NeighbourList<const D: usize> {
    pairs: Vec<(u32, u32)>,
    /// Non-affine displacement since the build.
    u: Vec<Vect<D>>,
    /// Accumulated affine strain magnitude since the build (shear + |dilation|).
    affine: f64,
    valid: bool,
}

/// The states of self-stress of the last network whose forces were pinned, at positions near
/// the current ones (see [`crate::null_space`]).
struct SelfStress {
    pairs: Vec<(u32, u32)>,
    mask: Vec<bool>,
    /// Orthonormal basis of the null space of $N$ on the active contacts.
    basis: Vec<Vec<f64>>,
    /// Dimension of the part the ensemble leaves free (0: forces are unique).
    free: usize,
}

/// Solves with one factor and $|S^\top x|^2$ for a contact pattern, for the null-space search.
struct PatternOps<'a, const D: usize> {
    lin: &'a mut Factors,
    j: usize,
    pairs: &'a [(u32, u32)],
    normals: &'a [f64],
    n: usize,
}

impl<const D: usize> NullOps for PatternOps<'_, D> {
    fn solve(&mut self, x: &mut [f64]) {
        self.lin.solve_exact(self.j, x);
    }
    fn probe_solve(&mut self, x: &mut [f64]) {
        self.lin.solve(self.j, x, Tol::REL);
    }
    fn st_norm2(&self, x: &[f64]) -> f64 {
        s_transpose::<D>(self.pairs, self.normals, x, self.n).iter().map(|v| v.norm_squared()).sum()
    }
}

/// $S^\top f$ in particle space for contacts `pairs` with unit normals `normals` (D each).
fn s_transpose<const D: usize>(pairs: &[(u32, u32)], normals: &[f64], f: &[f64], n: usize) -> Vec<Vect<D>> {
    let mut v = vec![Vect::<D>::zeros(); n];
    for (c, &(i, k)) in pairs.iter().enumerate() {
        let t = Vect::<D>::from_column_slice(&normals[c * D..c * D + D]) * f[c];
        v[k as usize] += t;
        v[i as usize] -= t;
    }
    v
}

/// Shift $\rho$ of the proximal solves: factors are of $N + \rho I$ (N's diagonal is 2).
const PROX_SHIFT: f64 = 1e-12;
/// A response with $\rho\,\Omega_v$ above this is singular: the shift ρ, not N_a, sets at
/// least this fraction of it. A regular N_a has $\rho\,\Omega_v \le \rho/\lambda_{min}$, below
/// 1e-6 whenever λ_min > 1e-6; a nearly singular one (λ_min down to 2e-8 was seen at N = 64,
/// p = 1e4) can be flagged too, and its response is then not fixed by N_a to 1e-6 either.
pub const SINGULAR_RESPONSE: f64 = 1e-6;
/// A step whose collisions are predicted linearly (no step before it to extrapolate along:
/// the first after an event) is aimed at this fraction of the earliest predicted time.
/// Approaching pairs mostly accelerate, so the full time overshoots and the trial is
/// rejected; a step that ends short is accepted and lets the next one be aimed along the
/// cubic through both its ends (2D N = 1024 p = 100: 3.04 → 2.38 trial steps per collision,
/// 0.92 → 0.19 rejected; 3D N = 2000 p = 100: 2.26 → 1.98).
const LINEAR_AIM: f64 = 0.9;
/// Accepted steps in a row at the smallest step length before a run fails as stalled.
/// Bogacki–Shampine stages after the first: (c_j, a_j·), the stage at c_j dt from the start.
const BS3_STAGES: [(f64, &[f64]); 2] = [(0.5, &[0.5]), (0.75, &[0.0, 0.75])];
/// Its third-order weights (the fourth stage, at the end, is the next step's first).
const BS3_B: [f64; 3] = [2.0 / 9.0, 1.0 / 3.0, 4.0 / 9.0];
/// Third- minus second-order weights (7/24, 1/4, 1/3, 1/8): the error estimate.
const BS3_E: [f64; 4] = [2.0 / 9.0 - 7.0 / 24.0, 1.0 / 3.0 - 0.25, 4.0 / 9.0 - 1.0 / 3.0, -0.125];
/// Σ_j E_j a_jl: the error of the shear advection of the non-affine transverse motion
/// (in units of dt², against stage l's velocity).
const BS3_E_SHEAR: [f64; 3] = [1.0 / 72.0, 1.0 / 24.0, -1.0 / 18.0];
const MAX_FLOOR_STEPS: u64 = 100_000;
/// Proximal steps allowed per solve before the forces are declared divergent.
const MAX_PROX: usize = 200;

/// One ASM system: particles, box, ensemble, current contact network and its exact solution.
pub struct Simulation<const D: usize> {
    pos: Vec<Vect<D>>,
    radii: Vec<f64>,
    bx: LeBox,
    strain: f64,
    ensemble: Ensemble,
    acc: Accuracy,
    mean_diameter: f64,
    /// Pattern of N: the contacts at the last collision; pairs that opened since are masked.
    net: Vec<(u32, u32)>,
    mask: Vec<bool>,
    /// Geometry and forces over `net` (forces 0 where masked).
    ngeo: Geometry,
    fnet: Vec<f64>,
    /// The active contacts, their geometry and forces (derived from the above).
    contacts: Vec<(u32, u32)>,
    geo: Geometry,
    forces: Vec<f64>,
    kappa: f64,
    vna: Vec<Vect<D>>,
    /// Matrices and factors of N.
    lin: Factors,
    epoch: u64,
    nlist: NeighbourList<D>,
    /// The free pairs (gap, radial velocity) at the start of the last accepted step and its
    /// length, when no event ended it (the velocities are then smooth across it): the
    /// collision times of the next step are extrapolated from both ends.
    approach: Option<(f64, Vec<(u32, u32, f64, f64)>)>,
    /// Accepted steps in a row at the floor length: a stalled state fails instead of hanging.
    floor_steps: u64,
    /// Step length proposed by the error control of the last accepted step.
    next_dt: f64,
    /// Contacts (sorted) whose opening the LCP refused since the last collision: on a singular
    /// N their force sits at the round-off of the solves along its null space, and a step is
    /// not shortened again for it to cross zero (it still opens at a step's end if the LCP
    /// lets it).
    held: Vec<(u32, u32)>,
    /// States of self-stress of the current network, refined as it moves.
    self_stress: Option<SelfStress>,
    events: Vec<Event>,
    /// Events and collisions logged since construction or [`Simulation::reset_log`].
    n_events: u64,
    n_collisions: u64,
    observe: Observe,
    stats: Stats,
}

/// Everything that determines the rest of a trajectory, for checkpoints: a simulation rebuilt
/// from it with [`Simulation::restore`] continues bit for bit like the one it was saved from
/// after [`Simulation::canonicalize`].
#[derive(Clone, Debug, PartialEq)]
pub struct SavedState {
    /// Positions, flat (D per particle).
    pub positions: Vec<f64>,
    /// Radii.
    pub radii: Vec<f64>,
    /// Box side.
    pub box_length: f64,
    /// Lees–Edwards offset.
    pub offset: f64,
    /// Accumulated strain.
    pub strain: f64,
    /// Ensemble.
    pub ensemble: Ensemble,
    /// Accuracy knobs.
    pub accuracy: Accuracy,
    /// Observables.
    pub observe: Observe,
    /// Pattern of N (pairs), with its active mask and forces.
    pub net: Vec<(u32, u32)>,
    /// Active flags over `net`.
    pub mask: Vec<bool>,
    /// Forces over `net`.
    pub forces: Vec<f64>,
    /// Dilation rate.
    pub kappa: f64,
    /// Events logged so far.
    pub n_events: u64,
    /// Collisions logged so far.
    pub n_collisions: u64,
    /// Work counters so far.
    pub stats: Stats,
}

impl<const D: usize> Simulation<D>
where
    Dim<D>: BroadPhase,
{
    /// A simulation of an explicit configuration. Touching pairs (|gap| below 1e-9 mean
    /// diameters) form the initial contact candidates; overlaps beyond that are an error.
    pub fn from_state(
        positions: Vec<[f64; D]>,
        radii: Vec<f64>,
        box_length: f64,
        lees_edwards_offset: f64,
        ensemble: Ensemble,
        accuracy: Accuracy,
    ) -> Result<Self> {
        let mut sim = Self::from_state_unsolved(positions, radii, box_length, lees_edwards_offset, ensemble, accuracy)?;
        sim.rebuild_neighbours();
        // initial contacts: every touching pair is a candidate of the LCP
        let tol = 1e-9 * sim.mean_diameter;
        let pairs = sim.nlist.pairs.clone();
        let geo = sim.geometry(&sim.pos, sim.bx, &pairs);
        let mut cand = Vec::new();
        for (j, &h) in geo.gap.iter().enumerate() {
            if h < -tol {
                let (i, k) = pairs[j];
                return Err(AsmError::Overlap {
                    i: i as usize,
                    k: k as usize,
                    gap: h / sim.mean_diameter,
                });
            }
            if h <= tol {
                cand.push(pairs[j]);
            }
        }
        let (f0, a0) = (vec![0.0; cand.len()], vec![true; cand.len()]);
        sim.solve_lcp(cand, f0, a0)?;
        sim.settle()?;
        Ok(sim)
    }

    /// [`Simulation::from_state`] for a preparation: the pairs within `close` mean diameters
    /// of touching are first brought to touching by the Gauss–Newton projection of the
    /// trajectory (dilating the box at constant pressure), so that they start as contact
    /// candidates instead of closing one collision at a time. Pairs the projection pushes into
    /// overlap join them; when the projection cannot hold the set (an over-constrained one),
    /// `close` is halved. The offset is 0.
    pub fn from_near_contacts(positions: Vec<[f64; D]>, radii: Vec<f64>, box_length: f64, ensemble: Ensemble, accuracy: Accuracy, close: f64) -> Result<Self> {
        let mut close = close;
        while close > 1e-6 {
            let mut sim = Self::from_state_unsolved(positions.clone(), radii.clone(), box_length, 0.0, ensemble, accuracy)?;
            sim.rebuild_neighbours();
            let pairs = sim.nlist.pairs.clone();
            let gap = |sim: &Self, pos: &[Vect<D>], bx: LeBox| sim.geometry(pos, bx, &pairs).gap;
            let h0 = gap(&sim, &sim.pos, sim.bx);
            let mut net: Vec<(u32, u32)> = pairs.iter().zip(&h0).filter(|&(_, &h)| h <= close * sim.mean_diameter).map(|(p, _)| *p).collect();
            let (mut pos, mut bx) = (sim.pos.clone(), sim.bx);
            for _ in 0..4 {
                let mask = vec![true; net.len()];
                let mut du = vec![Vect::<D>::zeros(); pos.len()];
                if sim.project(&mut pos, &mut bx, &net, &mask, &mut du).is_err() {
                    break;
                }
                let h = gap(&sim, &pos, bx);
                let tol = -1e-9 * sim.mean_diameter;
                let extra: Vec<(u32, u32)> = pairs.iter().zip(&h).filter(|&(p, &h)| h < tol && net.binary_search(p).is_err()).map(|(p, _)| *p).collect();
                if extra.is_empty() {
                    pos.iter_mut().for_each(|p| Self::wrap(bx, p));
                    let pos = pos.iter().map(|p| std::array::from_fn(|a| p[a])).collect();
                    return Self::from_state(pos, radii, bx.length, bx.offset, ensemble, accuracy);
                }
                net.extend(extra);
                net.sort_unstable();
            }
            close *= 0.5;
        }
        Self::from_state(positions, radii, box_length, 0.0, ensemble, accuracy)
    }

    /// The validated configuration with no contacts and nothing solved.
    fn from_state_unsolved(
        positions: Vec<[f64; D]>,
        radii: Vec<f64>,
        box_length: f64,
        lees_edwards_offset: f64,
        ensemble: Ensemble,
        accuracy: Accuracy,
    ) -> Result<Self> {
        let n = positions.len();
        if n == 0 {
            return Err(AsmError::invalid(
                "positions",
                "an empty array",
                "at least one particle",
            ));
        }
        if radii.len() != n {
            return Err(AsmError::invalid(
                "radii",
                format!("length {}", radii.len()),
                &format!("length {n}, one radius per particle"),
            ));
        }
        for (i, &a) in radii.iter().enumerate() {
            if !(a.is_finite() && a > 0.0) {
                return Err(AsmError::invalid(
                    &format!("radii[{i}]"),
                    a,
                    "a finite number > 0",
                ));
            }
        }
        if !(box_length.is_finite() && box_length > 0.0) {
            return Err(AsmError::invalid(
                "box_length",
                box_length,
                "a finite number > 0",
            ));
        }
        if !lees_edwards_offset.is_finite() {
            return Err(AsmError::invalid(
                "lees_edwards_offset",
                lees_edwards_offset,
                "a finite number",
            ));
        }
        for (i, p) in positions.iter().enumerate() {
            for (x, v) in p.iter().enumerate() {
                if !v.is_finite() {
                    return Err(AsmError::invalid(
                        &format!("positions[{i}, {x}]"),
                        v,
                        "a finite number",
                    ));
                }
            }
        }
        ensemble.validate()?;
        accuracy.validate()?;
        let mean_diameter = 2.0 * radii.iter().sum::<f64>() / n as f64;
        let amax = radii.iter().cloned().fold(0.0, f64::max);
        let r_cut = 2.0 * amax + accuracy.skin * mean_diameter;
        // positions hold gaps to ε·L: the event tolerance must stay above that
        let l_max = accuracy.event_tol * mean_diameter / (4.0 * f64::EPSILON);
        if box_length > l_max {
            return Err(AsmError::invalid(
                "box_length",
                box_length,
                &format!("<= {l_max:.6e} (event_tol × mean diameter / 4ε: positions must resolve gaps to the event tolerance)"),
            ));
        }
        if box_length <= 2.0 * r_cut {
            return Err(AsmError::invalid(
                "box_length",
                box_length,
                &format!(
                    "> {:.6} (twice the largest diameter plus skin)",
                    2.0 * r_cut
                ),
            ));
        }
        let mut sim = Simulation {
            pos: positions.into_iter().map(Vect::<D>::from).collect(),
            radii,
            bx: LeBox {
                length: box_length,
                offset: lees_edwards_offset,
            },
            strain: 0.0,
            ensemble,
            acc: accuracy,
            mean_diameter,
            net: Vec::new(),
            mask: Vec::new(),
            ngeo: Geometry::default(),
            fnet: Vec::new(),
            contacts: Vec::new(),
            geo: Geometry::default(),
            forces: Vec::new(),
            kappa: 0.0,
            vna: vec![Vect::<D>::zeros(); n],
            lin: Factors::new(accuracy.solver),
            epoch: 0,
            approach: None,
            floor_steps: 0,
            next_dt: f64::INFINITY,
            held: Vec::new(),
            self_stress: None,
            nlist: NeighbourList {
                pairs: Vec::new(),
                u: vec![Vect::<D>::zeros(); n],
                affine: 0.0,
                valid: false,
            },
            events: Vec::new(),
            n_events: 0,
            n_collisions: 0,
            observe: Observe::default(),
            stats: Stats::default(),
        };
        sim.wrap_all();
        Ok(sim)
    }

    // ------------------------------------------------------------------ state access

    /// Number of particles.
    pub fn n(&self) -> usize {
        self.pos.len()
    }
    /// Accumulated strain.
    pub fn strain(&self) -> f64 {
        self.strain
    }
    /// Positions, wrapped into the box.
    pub fn positions(&self) -> Vec<[f64; D]> {
        self.pos.iter().map(|p| (*p).into()).collect()
    }
    /// Radii.
    pub fn radii(&self) -> &[f64] {
        &self.radii
    }
    /// Box side L.
    pub fn box_length(&self) -> f64 {
        self.bx.length
    }
    /// Lees–Edwards offset δx in [0, L).
    pub fn lees_edwards_offset(&self) -> f64 {
        self.bx.offset
    }
    /// Ensemble.
    pub fn ensemble(&self) -> Ensemble {
        self.ensemble
    }
    /// Accuracy settings.
    pub fn accuracy(&self) -> Accuracy {
        self.acc
    }
    /// Contacts (i, k), sorted; the normal points from i to the minimum image of k.
    pub fn contacts(&self) -> &[(u32, u32)] {
        &self.contacts
    }
    /// Contact forces, in the order of [`Simulation::contacts`]; on a singular N the
    /// minimum-norm ones (see [`crate::null_space`]).
    pub fn forces(&self) -> &[f64] {
        &self.forces
    }
    /// Contact normals, flat, D per contact.
    pub fn normals(&self) -> &[f64] {
        &self.geo.normals
    }
    /// Dilation rate κ (0 at constant volume).
    pub fn dilation_rate(&self) -> f64 {
        self.kappa
    }
    /// Non-affine velocities $V - V^f = S^\top f$.
    pub fn nonaffine_velocities(&self) -> Vec<[f64; D]> {
        self.vna.iter().map(|v| (*v).into()).collect()
    }
    /// Velocities $V = V^f + S^\top f$.
    pub fn velocities(&self) -> Vec<[f64; D]> {
        self.pos
            .iter()
            .zip(&self.vna)
            .map(|(p, v)| (self.vf(p, self.kappa) + v).into())
            .collect()
    }
    /// Volume Ω = L^D.
    pub fn volume(&self) -> f64 {
        self.bx.length.powi(D as i32)
    }
    /// Pressure $p = \langle r|f\rangle / (D\Omega)$.
    pub fn pressure(&self) -> f64 {
        let s: f64 = self
            .geo
            .r
            .iter()
            .zip(&self.forces)
            .map(|(r, f)| r * f)
            .sum();
        s / (D as f64 * self.volume())
    }
    /// Shear stress $\sigma = -\langle\gamma|f\rangle / \Omega$.
    pub fn shear_stress(&self) -> f64 {
        let s: f64 = self
            .geo
            .gamma
            .iter()
            .zip(&self.forces)
            .map(|(g, f)| g * f)
            .sum();
        -s / self.volume()
    }
    /// Packing fraction.
    pub fn packing_fraction(&self) -> f64 {
        let unit = if D == 2 {
            std::f64::consts::PI
        } else {
            4.0 / 3.0 * std::f64::consts::PI
        };
        self.radii
            .iter()
            .map(|a| unit * a.powi(D as i32))
            .sum::<f64>()
            / self.volume()
    }
    /// Events logged and not yet taken.
    pub fn events(&self) -> &[Event] {
        &self.events
    }
    /// Takes the events logged so far out of the simulation (their ids go on counting).
    pub fn take_events(&mut self) -> Vec<Event> {
        std::mem::take(&mut self.events)
    }
    /// Number of events logged since construction, taken or not.
    pub fn n_events(&self) -> u64 {
        self.n_events
    }
    /// What is measured at collisions.
    pub fn observe(&self) -> Observe {
        self.observe
    }
    /// Sets what is measured at collisions from now on.
    pub fn set_observe(&mut self, observe: Observe) {
        self.observe = observe;
    }
    /// Rattler flags of the particles for the current contacts (DESIGN §6).
    pub fn rattlers(&self) -> Vec<bool> {
        rattlers(self.pos.len(), &self.contacts, D)
    }
    /// The state just before the next event, as logged with collisions.
    pub fn pre_state(&self) -> PreState {
        let rat = self.rattlers();
        let n_r = rat.iter().filter(|&&r| r).count();
        let mut nc_rf = 0usize;
        let mut f_min = f64::NAN;
        for (c, &(i, k)) in self.contacts.iter().enumerate() {
            if !rat[i as usize] && !rat[k as usize] {
                nc_rf += 1;
                f_min = if f_min.is_nan() { self.forces[c] } else { f_min.min(self.forces[c]) };
            }
        }
        let n = self.pos.len();
        let n_rf = n - n_r;
        PreState {
            pressure: self.pressure(),
            shear_stress: self.shear_stress(),
            n_contacts: self.contacts.len() as u64,
            z: 2.0 * self.contacts.len() as f64 / n as f64,
            z_rattler_free: if n_rf > 0 { 2.0 * nc_rf as f64 / n_rf as f64 } else { 0.0 },
            n_rattlers: n_r as u64,
            f_min,
            rms_vna: (self.vna.iter().map(|v| v.norm_squared()).sum::<f64>() / n as f64).sqrt(),
        }
    }
    /// The state a checkpoint needs (see [`SavedState`]).
    pub fn save(&self) -> SavedState {
        SavedState {
            positions: self.pos.iter().flat_map(|p| p.iter().cloned().collect::<Vec<_>>()).collect(),
            radii: self.radii.clone(),
            box_length: self.bx.length,
            offset: self.bx.offset,
            strain: self.strain,
            ensemble: self.ensemble,
            accuracy: self.acc,
            observe: self.observe,
            net: self.net.clone(),
            mask: self.mask.clone(),
            forces: self.fnet.clone(),
            kappa: self.kappa,
            n_events: self.n_events,
            n_collisions: self.n_collisions,
            stats: self.stats(),
        }
    }
    /// Rebuilds a simulation from a [`SavedState`] without solving anything: it is in the state
    /// of the saved one right after its [`Simulation::canonicalize`].
    pub fn restore(s: SavedState) -> Result<Self> {
        let n = s.radii.len();
        if s.positions.len() != n * D {
            return Err(AsmError::invalid("positions", format!("length {}", s.positions.len()), &format!("length {} (N × D)", n * D)));
        }
        let m = s.net.len();
        if s.mask.len() != m || s.forces.len() != m {
            return Err(AsmError::invalid("mask/forces", format!("lengths {}/{}", s.mask.len(), s.forces.len()), &format!("length {m}, one per pair of net")));
        }
        if s.net.iter().any(|&(i, k)| i >= k || k as usize >= n) || s.net.windows(2).any(|w| w[0] >= w[1]) {
            return Err(AsmError::invalid("net", "unsorted pairs or indices out of range", "sorted pairs (i, k), i < k < N"));
        }
        let pos: Vec<[f64; D]> = s.positions.chunks_exact(D).map(|c| c.try_into().unwrap()).collect();
        // a contact-free construction, then the saved network and forces put back as they were
        let mut sim = Self::from_state_unsolved(pos, s.radii, s.box_length, s.offset, s.ensemble, s.accuracy)?;
        sim.strain = s.strain;
        sim.observe = s.observe;
        sim.ngeo = sim.geometry(&sim.pos, sim.bx, &s.net);
        sim.net = s.net;
        sim.mask = s.mask;
        sim.fnet = s.forces;
        sim.kappa = s.kappa;
        sim.n_events = s.n_events;
        sim.n_collisions = s.n_collisions;
        sim.stats = s.stats;
        sim.lin.counts = SolveCounts {
            symbolic: s.stats.symbolic,
            numeric: s.stats.numeric,
            solves: s.stats.solves,
            pcg_iterations: s.stats.pcg_iterations,
        };
        sim.commit();
        Ok(sim)
    }
    /// Puts the simulation into a state that depends on its physical state alone: forces
    /// re-solved on the current network from the current positions, factor caches emptied,
    /// neighbour list due for a rebuild. A run that canonicalises at the same strains as a
    /// run restored from its checkpoints follows the same trajectory bit for bit.
    pub fn canonicalize(&mut self) -> Result<()> {
        self.epoch += 1;
        self.self_stress = None;
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let geo = self.geometry(&self.pos, self.bx, &net);
        let j = self.factor(&net, &mask, &geo, self.epoch);
        let (f, kappa) = self.forces_on(j, &geo, &mask, self.volume(), &self.fnet.clone(), self.kappa).ok_or_else(|| self.unsolvable())?;
        self.lin.clear();
        self.self_stress = None;
        self.ngeo = geo;
        self.fnet = f;
        self.kappa = kappa;
        self.commit();
        self.nlist.valid = false;
        self.approach = None;
        self.held.clear();
        self.floor_steps = 0;
        self.next_dt = f64::INFINITY;
        Ok(())
    }
    /// The configuration (positions, radii, box, strain).
    pub fn configuration(&self) -> Configuration<D> {
        Configuration { positions: self.positions(), radii: self.radii.clone(), box_length: self.bx.length, offset: self.bx.offset, strain: self.strain }
    }

    /// Work counters.
    pub fn stats(&self) -> Stats {
        let c = self.lin.counts;
        Stats { symbolic: c.symbolic, numeric: c.numeric, solves: c.solves, pcg_iterations: c.pcg_iterations, ..self.stats }
    }
    /// Gaps of the current contacts (≈ 0 up to the projection tolerance).
    pub fn contact_gaps(&self) -> &[f64] {
        &self.geo.gap
    }
    /// Constraint matrix S as triplets (row = contact, column = particle*D + axis, value).
    pub fn constraint_triplets(&self) -> Vec<(usize, usize, f64)> {
        let mut t = Vec::with_capacity(self.contacts.len() * 2 * D);
        for (c, &(i, k)) in self.contacts.iter().enumerate() {
            let n = &self.geo.normals[c * D..c * D + D];
            for x in 0..D {
                t.push((c, i as usize * D + x, -n[x]));
            }
            for x in 0..D {
                t.push((c, k as usize * D + x, n[x]));
            }
        }
        t
    }
    /// The floor of a collision's cost on the current contacts (see [`crate::solver::Floor`]).
    pub fn floor(&self) -> crate::solver::Floor {
        crate::solver::floor(&self.contacts, &self.geo.normals, D, self.pos.len())
    }
    /// Restarts the strain count and the event log (after a preparation).
    pub fn reset_log(&mut self) {
        self.strain = 0.0;
        self.events.clear();
        self.n_events = 0;
        self.n_collisions = 0;
    }

    /// Switches the ensemble (e.g. from compression to constant volume) and re-solves.
    pub fn set_ensemble(&mut self, ensemble: Ensemble) -> Result<()> {
        ensemble.validate()?;
        self.ensemble = ensemble;
        self.self_stress = None;
        let cand = self.net.clone();
        let f0 = self.fnet.iter().map(|f| f.max(0.0)).collect();
        self.solve_lcp(cand, f0, self.mask.clone())?;
        self.settle()
    }

    // ------------------------------------------------------------------ geometry

    fn vf(&self, p: &Vect<D>, kappa: f64) -> Vect<D> {
        let mut v = p * kappa;
        v[0] += p[1];
        v
    }

    fn separation(pos: &[Vect<D>], bx: LeBox, i: u32, k: u32) -> Vect<D> {
        let mut d: [f64; D] = (pos[k as usize] - pos[i as usize]).into();
        min_image(&mut d, bx);
        Vect::<D>::from(d)
    }

    fn geometry(&self, pos: &[Vect<D>], bx: LeBox, pairs: &[(u32, u32)]) -> Geometry {
        let m = pairs.len();
        let mut g = Geometry {
            normals: Vec::with_capacity(m * D),
            r: Vec::with_capacity(m),
            gamma: Vec::with_capacity(m),
            gap: Vec::with_capacity(m),
        };
        for &(i, k) in pairs {
            let d = Self::separation(pos, bx, i, k);
            let r = d.norm();
            g.normals.extend((d / r).iter());
            g.r.push(r);
            g.gamma.push(d[0] * d[1] / r);
            g.gap
                .push(r - self.radii[i as usize] - self.radii[k as usize]);
        }
        g
    }

    /// Relative radial velocity of pair (i, k) with separation `d` (positive: separating).
    fn radial_velocity(&self, d: &Vect<D>, vna: &[Vect<D>], kappa: f64, i: u32, k: u32) -> f64 {
        let r = d.norm();
        let rel = self.vf(d, kappa) + vna[k as usize] - vna[i as usize];
        rel.dot(d) / r
    }

    fn vna_of(&self, pairs: &[(u32, u32)], normals: &[f64], f: &[f64]) -> Vec<Vect<D>> {
        s_transpose::<D>(pairs, normals, f, self.pos.len())
    }

    fn wrap(bx: LeBox, p: &mut Vect<D>) {
        let l = bx.length;
        let ny = (p[1] / l).floor();
        if ny != 0.0 {
            p[1] -= ny * l;
            p[0] -= ny * bx.offset;
        }
        for x in 0..D {
            if x != 1 {
                p[x] = p[x].rem_euclid(l);
            }
            if p[x] >= l {
                p[x] = 0.0;
            }
        }
    }

    fn wrap_all(&mut self) {
        self.bx.offset = self.bx.offset.rem_euclid(self.bx.length);
        let bx = self.bx;
        for p in &mut self.pos {
            Self::wrap(bx, p);
        }
    }

    // ------------------------------------------------------------------ linear algebra

    /// Handle of the matrix $N + \rho I$ of the pattern `pairs` with contacts `mask` active, at
    /// the geometry `geo` of the positions of `epoch`.
    fn factor(&mut self, pairs: &[(u32, u32)], mask: &[bool], geo: &Geometry, epoch: u64) -> usize {
        self.lin.matrix(pairs, mask, &geo.normals, D, epoch, PROX_SHIFT, self.pos.len())
    }

    /// One proximal step on the active contacts of a pattern, with factor `j` of $N + \rho I$:
    /// the minimiser $z$ of $\tfrac12 z^\top (N + \rho I) z + z^\top(\gamma + \kappa r - \rho c)$ on the
    /// active set (zero where masked), for the centre `c` (forces) and `kc` (its κ). At constant
    /// pressure κ is the one that makes $p = p^*$ on this set (DESIGN §1), capped at
    /// −`max_compression_rate`. Computed in residual form, $z = c + \delta$, so that round-off
    /// scales with the residual at the centre and not with $1/\rho$ (a singular $N$).
    fn prox_step(&mut self, j: usize, geo: &Geometry, mask: &[bool], volume: f64, c: &[f64], kc: f64) -> (Vec<f64>, f64) {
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
        self.lin.solve(j, &mut u, Tol::REL);
        let Some((target, kmax)) = pressure else {
            let z = (0..m).map(|x| if mask[x] { cm[x] + u[x] } else { 0.0 }).collect();
            return (z, 0.0);
        };
        let rm: Vec<f64> = (0..m).map(|x| if mask[x] { geo.r[x] } else { 0.0 }).collect();
        let w = self.lin.solve_r(j, &rm, Tol::REL);
        let dot = |a: &[f64]| -> f64 { (0..m).filter(|&x| mask[x]).map(|x| geo.r[x] * a[x]).sum() };
        let mut dk = (dot(&cm) + dot(&u) - target * D as f64 * volume) / dot(&w);
        let mut kappa = kc + dk;
        if !kappa.is_finite() || kappa < -kmax {
            kappa = -kmax;
            dk = kappa - kc;
        }
        let z = (0..m).map(|x| if mask[x] { cm[x] + u[x] - dk * w[x] } else { 0.0 }).collect();
        (z, kappa)
    }

    /// Whether forces `z` (κ `kappa`) on the active set of matrix `j` solve its equations: the
    /// true contact-velocity residual $|N z + \gamma + \kappa r|$ is at round-off relative to
    /// the terms of that sum. (For an exact proximal step from `c` it is $\rho |c - z|$; the true
    /// residual also counts the error of an iterative solve.)
    fn prox_converged(&self, j: usize, geo: &Geometry, mask: &[bool], z: &[f64], kappa: f64) -> bool {
        let mut nz = vec![0.0; z.len()];
        self.lin.mul(j, z, &mut nz);
        let (mut res, mut scale) = (0.0f64, 0.0f64);
        for x in (0..z.len()).filter(|&x| mask[x]) {
            res = res.max((nz[x] + geo.gamma[x] + kappa * geo.r[x]).abs());
            // at least the round-off of γ itself: a contact at its opening has γ = 0, z = 0
            scale = scale.max(geo.gamma[x].abs() + (kappa * geo.r[x]).abs() + 4.0 * z[x].abs()).max(f64::EPSILON * geo.r[x]);
        }
        res <= self.acc.solver_tol * scale
    }

    /// Exact forces and κ on a fixed active set, $N f = -(\gamma + \kappa r)$: proximal steps from
    /// the forces `start` (κ `k0`) until the contact velocities vanish to `solver_tol`, then
    /// the minimum-norm rule along the free states of self-stress; a rigid loop that carries
    /// pressure gets κ and its force from the pressure. `None` when the steps do
    /// not converge: the set has no solution (the strain rate loads a state of self-stress),
    /// so a contact must open.
    fn forces_on(&mut self, j: usize, geo: &Geometry, mask: &[bool], volume: f64, start: &[f64], k0: f64) -> Option<(Vec<f64>, f64)> {
        let (mut c, mut kc) = (start.to_vec(), k0);
        for _ in 0..MAX_PROX {
            let (z, k) = self.prox_step(j, geo, mask, volume, &c, kc);
            self.stats.prox_steps += 1;
            if self.prox_converged(j, geo, mask, &z, k) {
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
    fn pin_self_stress(&mut self, j: usize, geo: &Geometry, mask: &[bool], f: &mut [f64]) {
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

    fn unsolvable(&self) -> AsmError {
        AsmError::Numerical {
            strain: self.strain,
            what: "the contact network admits no forces after projection (singular N with an \
                   inconsistent strain rate)"
                .into(),
        }
    }

    fn not_converged(&self) -> AsmError {
        AsmError::Numerical {
            strain: self.strain,
            what: format!(
                "contact forces did not converge in {MAX_PROX} proximal steps (a network jammed \
                 against the imposed flow: no finite forces keep every contact closed)"
            ),
        }
    }

    /// $N^{-1} b$ for all the contacts `pairs` at the geometry `geo` (on a matrix of its own,
    /// so that the trajectory does not depend on whether it is computed), by iterative
    /// refinement on $N + \rho I$ until the residual stops decreasing. Along a null direction
    /// of $N$ (the new contact closes a state of self-stress) the response is large, of order
    /// $1/\rho$, not infinite.
    fn solve_refined(&mut self, pairs: &[(u32, u32)], geo: &Geometry, b: &[f64]) -> Vec<f64> {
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
        x
    }

    /// Solution of the LCP over the candidates `cand` by proximal point iterations, each a
    /// strictly convex QP ($N + \rho I$) solved by Lawson–Hanson, so that a singular $N$ (rigid
    /// loops, states of self-stress) needs no special case. Warm-started from the feasible
    /// forces `f` (≥ 0) on the candidates marked `active`; on return they hold the solution.
    /// Returns κ.
    fn lawson_hanson(&mut self, cand: &[(u32, u32)], geo: &Geometry, f: &mut [f64], active: &mut [bool]) -> Result<f64> {
        let mut centre = f.to_vec();
        let mut kc = self.kappa;
        for _ in 0..MAX_PROX {
            let kappa = self.lawson_hanson_prox(cand, geo, f, active, &centre, kc)?;
            let j = self.factor(cand, active, geo, self.epoch);
            if self.prox_converged(j, geo, active, f, kappa) {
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
    fn lawson_hanson_prox(&mut self, cand: &[(u32, u32)], geo: &Geometry, f: &mut [f64], active: &mut [bool], c: &[f64], kc: f64) -> Result<f64> {
        let volume = self.volume();
        let epoch = self.epoch;
        let m = cand.len();
        let max_iter = 10 * m + 100;
        let mut iter = 0;
        let wtol = self.velocity_tol();
        let eh = self.acc.event_tol * self.mean_diameter;
        // a candidate whose addition gives it no force (a gradient at round-off level) is not
        // tried again in this subproblem
        let mut refused = vec![false; m];
        let mut added = usize::MAX;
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
                let (z, kappa) = self.prox_step(j, geo, active, volume, c, kc);
                self.stats.prox_steps += 1;
                if (0..m).all(|x| !active[x] || z[x] > 0.0) {
                    break (z, kappa);
                }
                if added != usize::MAX && z[added] <= 0.0 {
                    refused[added] = true;
                }
                added = usize::MAX;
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
                for x in 0..m {
                    if !active[x] {
                        continue;
                    }
                    f[x] += alpha * (z[x] - f[x]);
                    if x == arg || f[x] <= 0.0 {
                        f[x] = 0.0;
                        active[x] = false;
                    }
                }
            };
            f.copy_from_slice(&z);
            self.stats.lcp_iterations += 1;
            // outer loop: add the inactive candidate whose subproblem gradient is most negative;
            // a candidate of the pattern that has moved apart is no contact and never joins
            let vna = self.vna_of(cand, &geo.normals, f);
            let mut worst = (-wtol, usize::MAX);
            for x in (0..m).filter(|&x| !active[x] && !refused[x] && geo.gap[x] < eh) {
                let (i, k) = cand[x];
                let d = Self::separation(&self.pos, self.bx, i, k);
                let w = self.radial_velocity(&d, &vna, kappa, i, k) - PROX_SHIFT * c[x];
                if w < worst.0 {
                    worst = (w, x);
                }
            }
            if worst.1 == usize::MAX {
                return Ok(kappa);
            }
            active[worst.1] = true;
            added = worst.1;
        }
    }

    /// Solves the LCP over the candidate pairs `cand` (sorted; they become the pattern of N),
    /// warm-started from the feasible forces `f0` (≥ 0) on the candidates marked in `active0`,
    /// and makes the result the current state. Returns the candidates that did not end active.
    fn solve_lcp(&mut self, cand: Vec<(u32, u32)>, f0: Vec<f64>, active0: Vec<bool>) -> Result<Vec<usize>> {
        let geo = self.geometry(&self.pos, self.bx, &cand);
        let m = cand.len();
        let mut f = f0;
        let mut active = active0;
        let was_active = active.clone();
        let kappa = self.lawson_hanson(&cand, &geo, &mut f, &mut active)?;
        self.net = cand;
        self.mask = active;
        self.ngeo = geo;
        self.fnet = f;
        self.kappa = kappa;
        self.commit();
        Ok((0..m).filter(|&c| was_active[c] && !self.mask[c]).collect())
    }

    /// Derives the active contacts, their geometry, forces and $V_{na} = S^\top f$.
    fn commit(&mut self) {
        let idx: Vec<usize> = (0..self.net.len()).filter(|&c| self.mask[c]).collect();
        self.contacts = idx.iter().map(|&c| self.net[c]).collect();
        self.geo = subset(&self.ngeo, &idx, D);
        self.forces = idx.iter().map(|&c| self.fnet[c]).collect();
        self.vna = self.vna_of(&self.net, &self.ngeo.normals, &self.fnet);
    }

    /// Projects the current contacts onto touching distance and re-solves on the same network.
    fn settle(&mut self) -> Result<()> {
        let mut pos = std::mem::take(&mut self.pos);
        let mut du = vec![Vect::<D>::zeros(); pos.len()];
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let mut bx = self.bx;
        self.project(&mut pos, &mut bx, &net, &mask, &mut du)?;
        self.pos = pos;
        self.bx = bx;
        self.epoch += 1;
        let geo = self.geometry(&self.pos, self.bx, &net);
        let j = self.factor(&net, &mask, &geo, self.epoch);
        let (f, kappa) = self.forces_on(j, &geo, &mask, self.volume(), &self.fnet.clone(), self.kappa).ok_or_else(|| self.unsolvable())?;
        self.ngeo = geo;
        self.fnet = f;
        self.kappa = kappa;
        self.commit();
        Ok(())
    }

    /// Gauss–Newton projection of `pos` onto $h_c = 0$ for the active contacts of `net`:
    /// $N\lambda = -h$, $R \mathrel{+}= S^\top\lambda$. Adds the moves to `du`. At constant pressure
    /// the box dilation ε is a degree of freedom too (it changes each gap by $\varepsilon r_c$):
    /// the minimum-norm step of both solves $(N + r r^\top / |r|^2)\lambda = -h$, so that a
    /// rigid loop through the box, whose gaps particle moves alone cannot close, is closed by
    /// the box.
    fn project(&mut self, pos: &mut [Vect<D>], bx: &mut LeBox, net: &[(u32, u32)], mask: &[bool], du: &mut [Vect<D>]) -> Result<()> {
        if !mask.iter().any(|&a| a) {
            return Ok(());
        }
        let dilates = matches!(self.ensemble, Ensemble::Pressure { .. });
        let tol = self.acc.projection_tol * self.mean_diameter;
        let mut hmax = 0.0;
        for it in 0..12 {
            let geo = self.geometry(pos, *bx, net);
            hmax = (0..net.len()).filter(|&c| mask[c]).fold(0.0f64, |a, c| a.max(geo.gap[c].abs()));
            if hmax <= tol {
                return Ok(());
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
            if stale {
                self.lin.solve_stale(j, &mut lam);
            } else {
                self.lin.solve(j, &mut lam, Tol::or_abs(0.1 * tol));
            }
            if dilates {
                // Sherman–Morrison for the rank-one term r rᵀ/c
                let rm = masked(&geo.r, 1.0);
                let w = if stale {
                    let mut w = rm.clone();
                    self.lin.solve_stale(j, &mut w);
                    w
                } else {
                    self.lin.solve_r(j, &rm, Tol::REL)
                };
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
            return Ok(());
        }
        Err(AsmError::Numerical {
            strain: self.strain,
            what: format!("projection onto the contact manifold stalled at |h| = {hmax:.3e}"),
        })
    }

    // ------------------------------------------------------------------ integration

    /// The earliest crossing inside a step of length `dt` that ends at `pos`, `bx` with forces
    /// `f` and non-affine velocities `vna`: a contact force below −`ftol` (its zero, linearly
    /// from the start) or a free pair of `free0` (gap and rate at the start) overlapping
    /// beyond `eh` (the cubic through both ends). ∞ when there is none. Marks the contacts
    /// whose force crossed in `crossed`.
    #[allow(clippy::too_many_arguments)]
    fn first_crossing(&self, free0: &[(u32, u32, f64, f64)], f: &[f64], pos: &[Vect<D>], bx: LeBox, vna: &[Vect<D>], kappa: f64, dt: f64, ftol: f64, eh: f64, crossed: &mut [bool]) -> f64 {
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

    /// One Bogacki–Shampine step of size `dt` on the current network (third order, with an
    /// embedded second-order solution for the error estimate; the last stage is the next
    /// step's first), projected onto the manifold. [`Attempt::Early`] when the third stage
    /// (at 3/4 of the step) already shows a crossing well inside the step (see
    /// `first_crossing`; the rest is then skipped), [`Attempt::Inaccurate`] when the error
    /// estimate exceeds `trajectory_tol` (see `error_ratio`), and [`Attempt::Unsolvable`] when
    /// the network cannot be held over the step (no forces solve it, or the projection
    /// stalls): a contact has to open within it. Without `early` the step is always completed.
    fn integrate(&mut self, dt: f64, early: bool, free0: &[(u32, u32, f64, f64)], ftol: f64, eh: f64, crossed: &mut [bool]) -> Attempt<D> {
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let n = self.pos.len();
        let (l0, o0) = (self.bx.length, self.bx.offset);
        // stage j: velocities (affine and non-affine), non-affine part, κ, box length
        let mut vel = vec![(0..n).map(|a| self.vf(&self.pos[a], self.kappa) + self.vna[a]).collect::<Vec<_>>()];
        let mut vna = vec![self.vna.clone()];
        let mut kap = vec![self.kappa];
        let mut len = vec![l0];
        let mut f_prev = self.fnet.clone();
        for (j, (c, row)) in BS3_STAGES.iter().enumerate() {
            let pos: Vec<Vect<D>> = (0..n).map(|a| self.pos[a] + row.iter().zip(&vel).fold(Vect::<D>::zeros(), |s, (w, v)| s + v[a] * *w) * dt).collect();
            let l = l0 + dt * row.iter().zip(kap.iter().zip(&len)).map(|(w, (k, l))| w * k * l).sum::<f64>();
            // δx/L advances exactly by the strain, whatever the dilation
            let bx = LeBox { length: l, offset: (o0 / l0 + c * dt) * l };
            self.epoch += 1;
            let geo = self.geometry(&pos, bx, &net);
            let m = self.factor(&net, &mask, &geo, self.epoch);
            let Some((f, k)) = self.forces_on(m, &geo, &mask, l.powi(D as i32), &f_prev, kap[j]) else {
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
            f_prev = f;
        }
        let mut pos1: Vec<Vect<D>> = (0..n).map(|a| self.pos[a] + BS3_B.iter().zip(&vel).fold(Vect::<D>::zeros(), |s, (w, v)| s + v[a] * *w) * dt).collect();
        let mut du: Vec<Vect<D>> = (0..n).map(|a| BS3_B.iter().zip(&vna).fold(Vect::<D>::zeros(), |s, (w, v)| s + v[a] * *w) * dt).collect();
        let l1 = l0 + dt * BS3_B.iter().zip(kap.iter().zip(&len)).map(|(w, (k, l))| w * k * l).sum::<f64>();
        let mut bx1 = LeBox { length: l1, offset: (o0 / l0 + dt) * l1 };
        if self.project(&mut pos1, &mut bx1, &net, &mask, &mut du).is_err() {
            return Attempt::Unsolvable;
        }
        self.epoch += 1;
        let geo1 = self.geometry(&pos1, bx1, &net);
        let m = self.factor(&net, &mask, &geo1, self.epoch);
        let Some((f1, k1)) = self.forces_on(m, &geo1, &mask, bx1.length.powi(D as i32), &f_prev, kap[kap.len() - 1]) else {
            return Attempt::Unsolvable;
        };
        let vna1 = self.vna_of(&net, &geo1.normals, &f1);
        vna.push(vna1.clone());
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
        Attempt::Done(Trial { pos: pos1, bx: bx1, geo: geo1, forces: f1, kappa: k1, vna: vna1, du, next_dt })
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
    fn error_ratio(&self, dt: f64, vna: &[Vec<Vect<D>>], kap: &[f64], du: &[Vect<D>]) -> f64 {
        let mut err = 0.0f64;
        for a in 0..du.len() {
            let e = BS3_E.iter().zip(vna).fold(Vect::<D>::zeros(), |s, (w, v)| s + v[a] * *w);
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

    fn is_contact(&self, p: (u32, u32)) -> bool {
        self.contacts.binary_search(&p).is_ok()
    }

    fn rebuild_neighbours(&mut self) {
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
    fn skin_budget(&self) -> f64 {
        let umax = self.nlist.u.iter().map(|u| u.norm()).fold(0.0, f64::max);
        let amax = self.radii.iter().cloned().fold(0.0, f64::max);
        let r_cut = 2.0 * amax + self.acc.skin * self.mean_diameter;
        0.9 * self.acc.skin * self.mean_diameter - (2.0 * umax + self.nlist.affine * r_cut)
    }

    /// Advances until one more collision has been resolved, or by at most `max_strain`.
    /// Returns whether a collision happened.
    pub fn next_collision(&mut self, max_strain: f64) -> Result<bool> {
        let (c0, end) = (self.stats.collisions, self.strain + max_strain);
        while self.stats.collisions == c0 && self.strain < end {
            self.step(end - self.strain)?;
        }
        Ok(self.stats.collisions > c0)
    }

    /// Advances by `strain` (≥ 0), resolving every event on the way.
    pub fn run(&mut self, strain: f64) -> Result<()> {
        if !(strain.is_finite() && strain >= 0.0) {
            return Err(AsmError::invalid("strain", strain, "a finite number >= 0"));
        }
        self.run_to(self.strain + strain)
    }

    /// Advances until the accumulated strain reaches `target` (nothing if it already has).
    pub fn run_to(&mut self, target: f64) -> Result<()> {
        if !target.is_finite() {
            return Err(AsmError::invalid("strain", target, "a finite number"));
        }
        while self.strain < target {
            let remaining = target - self.strain;
            self.step(remaining)?;
        }
        Ok(())
    }

    /// Advances until the packing fraction reaches `phi` under the current (compressing) ensemble.
    pub fn compress_to(&mut self, phi: f64, max_strain: f64) -> Result<()> {
        let unit = self.packing_fraction() * self.volume();
        let l_target = (unit / phi).powf(1.0 / D as f64);
        let start = self.strain;
        while self.bx.length > l_target * (1.0 + 1e-15) {
            let stalled = self.pressure() >= 0.5e7;
            if self.strain - start > max_strain || stalled {
                return Err(AsmError::PackingFractionUnreachable {
                    target: phi,
                    reached: self.packing_fraction(),
                });
            }
            // dt at which a step's L(dt) = L0 (1 + x + x²/2 + x³/6), x = κ dt, reaches the
            // target (Newton from the linear root; the cubic is monotone in x)
            let k = self.kappa;
            let ratio = l_target / self.bx.length;
            let mut x = ratio - 1.0;
            for _ in 0..8 {
                x -= (1.0 + x + x * x / 2.0 + x * x * x / 6.0 - ratio) / (1.0 + x + x * x / 2.0);
            }
            let dt_hit = if k != 0.0 && x.is_finite() { x / k } else { f64::INFINITY };
            let dt_hit = if dt_hit > 0.0 { dt_hit } else { f64::INFINITY };
            let before = self.strain;
            self.step(dt_hit.min(self.acc.max_step))?;
            if self.strain == before {
                continue;
            }
            if (self.bx.length - l_target).abs() <= 1e-12 * l_target {
                break;
            }
        }
        // the projection's dilations leave L within round-off of the target: land on it
        let scale = l_target / self.bx.length;
        for p in &mut self.pos {
            *p *= scale;
        }
        self.bx.length = l_target;
        self.bx.offset *= scale;
        Ok(())
    }

    /// Non-contact neighbour pairs: (pair, gap, radial velocity).
    fn free_pairs(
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

    /// One accepted step of at most `max_dt`, then the events at its end.
    fn step(&mut self, max_dt: f64) -> Result<()> {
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
        let amax = self.radii.iter().cloned().fold(0.0, f64::max);
        let r_cut = 2.0 * amax + self.acc.skin * self.mean_diameter;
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
                        return Err(AsmError::Numerical {
                            strain: self.strain,
                            what: "the contact network admits no solution even over the smallest step".into(),
                        });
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

    fn force_scale(&self) -> f64 {
        let m = self.forces.len().max(1) as f64;
        (self.forces.iter().map(|f| f.abs()).sum::<f64>() / m).max(1e-300)
    }

    /// Relative radial velocity below which a touching pair is neither approaching nor
    /// separating: round-off of the velocities, and 10 times the accuracy to which the force
    /// solves hold the contact velocities (see `prox_converged`).
    fn velocity_tol(&self) -> f64 {
        let fmax = self.forces.iter().fold(0.0f64, |a, f| a.max(f.abs()));
        1e-12 * (1.0 + self.vna.iter().map(|v| v.norm()).fold(0.0, f64::max)) + 10.0 * self.acc.solver_tol * 4.0 * fmax
    }

    /// A free pair at (or within the tolerance of) contact and approaching faster than
    /// round-off. (A pair that has just opened sits at a round-off gap with a round-off
    /// rate of either sign; it is not a collision. If it does approach, its rate grows past
    /// `vtol` or its gap past the event tolerance, and it collides then.) A pair overlapping by
    /// more than the event tolerance collides however slowly it approaches.
    fn is_colliding(&self, h: f64, hd: f64, vtol: f64) -> bool {
        let eh = self.acc.event_tol * self.mean_diameter;
        h < eh && (hd < -vtol || (h < -eh && hd < 0.0))
    }

    fn has_collision(&self, free: &[(u32, u32, f64, f64)]) -> bool {
        let vtol = self.velocity_tol();
        free.iter().any(|&(_, _, h, hd)| self.is_colliding(h, hd, vtol))
    }

    /// Resolves, one at a time, the openings (contacts listed in `opening`, whose force came
    /// down to zero) and then the collisions pending at the current state.
    fn resolve_events(&mut self, opening: &[usize]) -> Result<()> {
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

    /// Resolves the collision of the pair (i, k) arriving at relative radial velocity `v_coll`.
    /// Returns false (and logs nothing) if the pair ends without a contact force.
    fn collide(&mut self, i: u32, k: u32, v_coll: f64) -> Result<bool> {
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
        let (mut f_coll, mut omega_v, mut omega_c, mut delta_sigma) = (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
        let mut fields = None;
        let mut singular = false;
        if Observe::due(self.observe.response_every, index) || want_fields {
            // linear response on the network with every old contact kept (DESIGN §2)
            let geo = self.geometry(&self.pos, self.bx, &cand);
            let mut e = vec![0.0; cand.len()];
            e[at] = 1.0;
            let x = self.solve_refined(&cand, &geo, &e);
            self.stats.responses += 1;
            omega_v = x[at];
            singular = PROX_SHIFT * omega_v > SINGULAR_RESPONSE;
            let df: Vec<f64> = x.iter().map(|v| -v * v_coll).collect();
            f_coll = df[at];
            omega_c = df.iter().map(|v| v * v).sum::<f64>() / (f_coll * f_coll);
            delta_sigma = -geo.gamma.iter().zip(&df).map(|(g, d)| g * d).sum::<f64>() / self.volume();
            if singular {
                (f_coll, omega_v, omega_c, delta_sigma) = (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
            }
            if want_fields {
                self.stats.fields += 1;
                let dv = self.vna_of(&cand, &geo.normals, &df);
                fields = Some(Box::new(Fields {
                    contacts: cand.clone(),
                    forces: f0.clone(),
                    delta_f: df,
                    delta_v: dv.iter().flat_map(|v| v.iter().cloned().collect::<Vec<_>>()).collect(),
                    positions: self.pos.iter().flat_map(|p| p.iter().cloned().collect::<Vec<_>>()).collect(),
                    box_length: self.bx.length,
                    offset: self.bx.offset,
                }));
            }
        }
        // the real post-collision state
        self.solve_lcp(cand, f0, all)?;
        if !self.is_contact((i, k)) {
            self.settle()?;
            return Ok(false);
        }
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

fn subset(geo: &Geometry, idx: &[usize], d: usize) -> Geometry {
    let mut g = Geometry::default();
    for &c in idx {
        g.normals.extend_from_slice(&geo.normals[c * d..c * d + d]);
        g.r.push(geo.r[c]);
        g.gamma.push(geo.gamma[c]);
        g.gap.push(geo.gap[c]);
    }
    g
}

/// The gap at which a free pair now at gap `h` counts as crossing into contact: inside the
/// tolerance band, below any round-off overlap already there; a pair already deeper than half
/// the band (it approaches slower than the solves resolve, or its collision was refused at
/// zero force) one band further down, so that it does not pin the step at its floor.
fn crossing_level(h: f64, eh: f64) -> f64 {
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
fn predicted_contact(h: f64, d: f64, before: Option<(f64, f64, f64)>, level: f64) -> f64 {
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
fn hermite_first_root(h0: f64, d0: f64, h1: f64, d1: f64, dt: f64, level: f64) -> f64 {
    let p = |s: f64| {
        let s2 = s * s;
        let s3 = s2 * s;
        -level + (2.0 * s3 - 3.0 * s2 + 1.0) * h0
            + (s3 - 2.0 * s2 + s) * dt * d0
            + (-2.0 * s3 + 3.0 * s2) * h1
            + (s3 - s2) * dt * d1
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

/// `x` rounded down to the ladder 2^(k/8), k an integer.
fn ladder(x: f64) -> f64 {
    ((8.0 * x.log2()).floor() / 8.0).exp2()
}
