//! The event-driven ASM engine, written once for D = 2 and D = 3.
//!
//! Between events the contact network is fixed and the system moves on the constraint
//! manifold (every contact at exactly touching distance) with the velocities of the exact
//! solve: a third-order Runge–Kutta step under an embedded error estimate
//! (`engine/stepper.rs`), then a Gauss–Newton projection back onto the manifold
//! (`engine/projection.rs`). A step ends at the earliest collision of an approaching pair,
//! force zero-crossing of a contact, or the accuracy bound (`engine/event_location.rs`);
//! events are resolved one at a time (`engine/collision.rs`) with the LCP
//! $f = \arg\min_{f \ge 0} \tfrac12 f^\top N f + f^\top (\gamma + \kappa r)$
//! (`engine/lcp.rs`). The two cheaper methods, fixed steps of hard contacts and soft
//! contacts, use the same geometry, neighbour list and LCP (`engine/fixed_steps.rs`). This
//! file holds the state, its construction, checkpoints and observables.

use nalgebra::SVector;

use crate::broadphase::{min_image, BroadPhase, Dim, LeBox};
use crate::error::{AsmError, Result};
use crate::null_space::{min_norm, null_basis, orthogonal_to, NullOps};
use crate::observe::{rattlers, Fields, Observe, PreState};
use crate::params::{Accuracy, Ensemble, Integrator, Model};
use crate::record::Configuration;
use crate::solver::{Factors, NMatrix, SolveCounts, SolverPolicy, Tol};

mod collision;
mod event_location;
mod fixed_steps;
mod lcp;
mod projection;
mod stepper;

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

/// One event, with the linear-response observables of docs/observables.md §2 for collisions.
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
        self.lin.solve(self.j, x, Tol { rel: crate::null_space::PROBE_SOLVE_TOL, abs: 0.0 });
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
/// The residual of a stage's forces inside a step, relative to the force scale, as a fraction
/// of `trajectory_tol`: the stage velocities err by about this fraction of the tolerance
/// (amplified by at most $1/\sqrt{\lambda_{min}(N)}$), which the error estimate sees as noise.
const STAGE_RESIDUAL: f64 = 1e-4;
/// Solves of block principal pivoting at most, before Lawson–Hanson goes on (see
/// `lawson_hanson_prox`).
const BULK_PIVOTS: usize = 6;
/// Outer iterations of a fixed step's LCP in which every candidate that would close joins at
/// once, before Lawson–Hanson's one at a time (`lawson_hanson_prox`).
const BULK_JOINS: usize = 20;
/// Active contacts with z ≤ 0 at the first solve up to which the LCP goes by Lawson–Hanson's
/// ratio test from the start (one leaves per solve; block pivoting drops them all and may
/// bring some back, a solve more when they are few).
const LAWSON_HANSON_BELOW: usize = 2;
/// A step whose collisions are predicted linearly (no step before it to extrapolate along:
/// the first after an event) is aimed at this fraction of the earliest predicted time.
/// Approaching pairs mostly accelerate, so the step overshoots, and the pair lands inside it
/// on the step's interpolant (`interpolated`); one that ends short lets the next step be
/// aimed along the cubic through both its ends. 2D N = 1024 p = 100, trial steps and solves
/// per collision: 0.9, 2.24 and 68.9; 1.0, 1.45 and 64.2; 1.1, 1.23 and 65.7.
const LINEAR_AIM: f64 = 1.0;
/// Bogacki–Shampine stages after the first: (c_j, a_j·), the stage at c_j dt from the start.
const BS3_STAGES: [(f64, &[f64]); 2] = [(0.5, &[0.5]), (0.75, &[0.0, 0.75])];
/// Its third-order weights (the fourth stage, at the end, is the next step's first).
const BS3_B: [f64; 3] = [2.0 / 9.0, 1.0 / 3.0, 4.0 / 9.0];
/// Third- minus second-order weights (7/24, 1/4, 1/3, 1/8): the error estimate.
const BS3_E: [f64; 4] = [2.0 / 9.0 - 7.0 / 24.0, 1.0 / 3.0 - 0.25, 4.0 / 9.0 - 1.0 / 3.0, -0.125];
/// Σ_j E_j a_jl: the error of the shear advection of the non-affine transverse motion
/// (in units of dt², against stage l's velocity).
const BS3_E_SHEAR: [f64; 3] = [1.0 / 72.0, 1.0 / 24.0, -1.0 / 18.0];
/// Accepted steps in a row at the smallest step length before a run fails as stalled.
const MAX_FLOOR_STEPS: u64 = 100_000;
/// Proximal steps allowed per solve before the forces are declared divergent.
const MAX_PROX: usize = 200;

/// Asks a long call to stop: polled between steps (and between FIRE sweeps of a
/// preparation's start); when it returns true the call ends with [`AsmError::Interrupted`],
/// leaving the last state reached. It should be cheap: a binding throttles its own checks.
pub type Interrupt = std::sync::Arc<dyn Fn() -> bool + Send + Sync>;

/// One ASM system: particles, box, ensemble, current contact network and its exact solution.
pub struct Simulation<const D: usize> {
    /// Polled between steps (not saved).
    interrupt: Option<Interrupt>,
    pos: Vec<Vect<D>>,
    radii: Vec<f64>,
    bx: LeBox,
    strain: f64,
    ensemble: Ensemble,
    acc: Accuracy,
    model: Model,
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
    /// The contact law.
    pub model: Model,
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
    /// `close` is halved. The offset is 0. Pairs of the set that the exact LCP leaves without
    /// force stay touching: most separate at once, but one whose normal velocity is zero too
    /// (inside a rigid cluster) stays touching without being a contact, a degenerate state
    /// that a trajectory reaches with probability zero.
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
            model: Model::Hard,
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
            lin: Factors::new(accuracy.solver, accuracy.integrator == Integrator::Steps),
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
            observe: if accuracy.integrator == Integrator::Events { Observe::default() } else { Observe::NONE },
            stats: Stats::default(),
            interrupt: None,
        };
        sim.wrap_all();
        Ok(sim)
    }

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
    /// Collisions logged since the log started (taken or not).
    pub fn n_collisions(&self) -> u64 {
        self.n_collisions
    }
    /// What is measured at collisions.
    pub fn observe(&self) -> Observe {
        self.observe
    }
    /// Sets what is measured at collisions from now on. Only exact events have collisions to
    /// measure: fixed steps and soft contacts take [`Observe::NONE`] alone.
    pub fn set_observe(&mut self, observe: Observe) -> Result<()> {
        if !self.exact_events() && observe != Observe::NONE {
            return Err(AsmError::invalid(
                "observe",
                format!("{observe:?}"),
                &format!(
                    "nothing per collision with integrator {:?} and model {:?}: only exact events \
                     (integrator \"events\", model \"hard\") locate collisions and have their response",
                    self.acc.integrator.name(),
                    self.model.name()
                ),
            ));
        }
        self.observe = observe;
        Ok(())
    }
    /// The contact law.
    pub fn model(&self) -> Model {
        self.model
    }
    /// Rattler flags of the particles for the current contacts (docs/observables.md §1).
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
            model: self.model,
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
        s.model.validate()?;
        sim.model = s.model;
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
        if !self.exact_events() {
            // the saved state is the method's whole state: forces (and, soft, the positions'
            // overlaps) as they are, caches emptied
            self.lin.clear();
            self.self_stress = None;
            self.nlist.valid = false;
            if let Model::Soft { stiffness } = self.model {
                self.soft_forces(stiffness);
            }
            return Ok(());
        }
        self.epoch += 1;
        self.self_stress = None;
        let (net, mask) = (self.net.clone(), self.mask.clone());
        let geo = self.geometry(&self.pos, self.bx, &net);
        let j = self.factor(&net, &mask, &geo, self.epoch);
        let (f, kappa) = self.forces_on(j, &geo, &mask, self.volume(), &self.fnet.clone(), self.kappa, self.acc.solver_tol, None).ok_or_else(|| self.unsolvable())?;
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
        if !self.exact_events() {
            // the next step solves under it
            return Ok(());
        }
        let cand = self.net.clone();
        let f0 = self.fnet.iter().map(|f| f.max(0.0)).collect();
        self.solve_lcp(cand, f0, self.mask.clone())?;
        self.settle()
    }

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

    /// Derives the active contacts, their geometry, forces and $V_{na} = S^\top f$.
    fn commit(&mut self) {
        let idx: Vec<usize> = (0..self.net.len()).filter(|&c| self.mask[c]).collect();
        self.contacts = idx.iter().map(|&c| self.net[c]).collect();
        self.geo = subset(&self.ngeo, &idx, D);
        self.forces = idx.iter().map(|&c| self.fnet[c]).collect();
        self.vna = self.vna_of(&self.net, &self.ngeo.normals, &self.fnet);
    }

    /// Advances until one more collision has been resolved, or by at most `max_strain`.
    /// Returns whether a collision happened.
    pub fn next_collision(&mut self, max_strain: f64) -> Result<bool> {
        if !self.exact_events() {
            return Err(AsmError::invalid("integrator", self.acc.integrator.name(), "\"events\" with model \"hard\": only exact events locate collisions"));
        }
        let (c0, end) = (self.stats.collisions, self.strain + max_strain);
        while self.stats.collisions == c0 && self.strain < end {
            self.step(end - self.strain)?;
            self.poll()?;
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
            self.advance(remaining)?;
            self.poll()?;
        }
        Ok(())
    }

    /// Installs (or removes) the interrupt polled between steps.
    pub fn set_interrupt(&mut self, interrupt: Option<Interrupt>) {
        self.interrupt = interrupt;
    }

    /// `Err(Interrupted)` if the interrupt asks to stop.
    pub(crate) fn poll(&self) -> Result<()> {
        match &self.interrupt {
            Some(stop) if stop() => Err(AsmError::Interrupted { strain: self.strain }),
            _ => Ok(()),
        }
    }

    /// Advances until the packing fraction reaches `phi` under the current (compressing)
    /// ensemble, or the strain reaches `until`; returns whether `phi` was reached. Fails when
    /// the strain passes `give_up` first or the compression stalls (jammed below `phi`).
    pub fn compress_to(&mut self, phi: f64, until: f64, give_up: f64) -> Result<bool> {
        let unit = self.packing_fraction() * self.volume();
        let l_target = (unit / phi).powf(1.0 / D as f64);
        while self.bx.length > l_target * (1.0 + 1e-15) {
            if self.strain >= until {
                return Ok(false);
            }
            let stalled = self.pressure() >= 0.5e7;
            if self.strain > give_up || stalled {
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
            self.advance(dt_hit.min(self.acc.max_step))?;
            self.poll()?;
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
