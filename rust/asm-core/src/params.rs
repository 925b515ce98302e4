//! Parameters: ensembles and accuracy knobs.

use crate::error::{AsmError, Result};
use crate::solver::SolverPolicy;

/// Thermodynamic ensemble of a run.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Ensemble {
    /// Constant volume: the box is fixed, the solvent flow is $V^f = y\hat x$.
    Volume,
    /// Constant pressure $p^*$: the box dilates at the rate $\kappa$ that keeps $p = p^*$,
    /// bounded below by $-$`max_compression_rate` while the state is too dilute to carry $p^*$.
    Pressure {
        /// Target pressure $p^*$ [$\eta_0 \dot\gamma$].
        target: f64,
        /// Largest compression rate $-\kappa$ per unit strain.
        max_compression_rate: f64,
    },
}

impl Ensemble {
    /// Checks the ensemble's parameters.
    pub fn validate(&self) -> Result<()> {
        match *self {
            Ensemble::Volume => Ok(()),
            Ensemble::Pressure {
                target,
                max_compression_rate,
            } => {
                if !(target.is_finite() && target > 0.0) {
                    return Err(AsmError::invalid("pressure", target, "a finite number > 0"));
                }
                positive("max_compression_rate", max_compression_rate)
            }
        }
    }
}

/// How the trajectory is integrated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Integrator {
    /// Exact events: every collision and opening located and resolved one at a time, the
    /// trajectory between them integrated on the fixed contact network.
    #[default]
    Events,
    /// Time-stepped hard contacts (contact dynamics in the style of Moreau, overdamped): a
    /// fixed strain step `step`, each one LCP over every pair in the neighbour list with its
    /// end-of-step gap linearised over the step. Many collisions fall inside one step; none
    /// is located, and the overlap left is of second order in the step.
    Steps,
}

impl Integrator {
    /// Names as in scenes and the Python API.
    pub const NAMES: &'static str = "\"events\" or \"steps\"";
    /// The integrator of a name.
    pub fn from_name(name: &str) -> Option<Integrator> {
        match name {
            "events" => Some(Integrator::Events),
            "steps" => Some(Integrator::Steps),
            _ => None,
        }
    }
    /// Its name.
    pub fn name(&self) -> &'static str {
        match self {
            Integrator::Events => "events",
            Integrator::Steps => "steps",
        }
    }
}

/// The contact law.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Model {
    /// Hard contacts: no overlap, forces from the constraints (the ASM).
    #[default]
    Hard,
    /// Soft contacts (the Durian bubble model): an overlapping pair repels with k·δ along its
    /// normal, δ the overlap, in the same affine solvent. The hard-sphere limit is p/k → 0.
    Soft {
        /// Stiffness k [η0 γ̇ per diameter].
        stiffness: f64,
    },
}

impl Model {
    /// Names as in scenes and the Python API.
    pub const NAMES: &'static str = "\"hard\" or \"soft\"";
    /// The model of a name, with its stiffness (only read for `"soft"`).
    pub fn from_name(name: &str, stiffness: f64) -> Result<Model> {
        match name {
            "hard" => Ok(Model::Hard),
            "soft" => {
                positive("stiffness", stiffness)?;
                Ok(Model::Soft { stiffness })
            }
            other => Err(AsmError::invalid("model", format!("{other:?}"), Self::NAMES)),
        }
    }
    /// Its name.
    pub fn name(&self) -> &'static str {
        match self {
            Model::Hard => "hard",
            Model::Soft { .. } => "soft",
        }
    }
    /// Checks the stiffness.
    pub fn validate(&self) -> Result<()> {
        match *self {
            Model::Hard => Ok(()),
            Model::Soft { stiffness } => positive("stiffness", stiffness),
        }
    }
}

/// Accuracy knobs of the event-driven integration, in units of strain and of the mean
/// diameter. What each costs in time is measured by the accuracy benchmark.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accuracy {
    /// Largest strain step between events.
    pub max_step: f64,
    /// Local error allowed per step, relative to the step's displacement (non-affine, plus the
    /// affine motion across a mean diameter): the embedded estimate of the Bogacki–Shampine
    /// pair (the error of its second-order solution, an upper bound of the third-order one
    /// that is kept) is held below it.
    pub trajectory_tol: f64,
    /// Largest non-affine displacement of any particle in one step (in diameters).
    pub max_displacement: f64,
    /// A collision is located when the gap of the approaching pair is within this (in diameters).
    pub event_tol: f64,
    /// A contact opening is located when its force is within this times the mean force.
    pub force_tol: f64,
    /// Contacts are projected back to touching until every |gap| is below this (in diameters).
    pub projection_tol: f64,
    /// Neighbour-list skin (in diameters).
    pub skin: f64,
    /// The force solves stop when the contact velocities vanish to this, relative to the
    /// terms of their sum (the affine rates and the forces).
    pub solver_tol: f64,
    /// How the solves with $N$ are done (every policy gives the same trajectory to round-off
    /// amplified by the dynamics; they differ in time).
    pub solver: SolverPolicy,
    /// Exact events or fixed steps.
    pub integrator: Integrator,
    /// The strain step of [`Integrator::Steps`], and the largest step of a soft model (whose
    /// step is also bounded by its stiffness).
    pub step: f64,
}

impl Default for Accuracy {
    fn default() -> Self {
        Accuracy {
            max_step: 0.05,
            trajectory_tol: 1e-5,
            max_displacement: 0.02,
            event_tol: 1e-10,
            force_tol: 1e-9,
            projection_tol: 1e-13,
            skin: 0.3,
            solver_tol: 1e-14,
            solver: SolverPolicy::default(),
            integrator: Integrator::Events,
            step: 1e-4,
        }
    }
}

fn positive(field: &str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(AsmError::invalid(field, v, "a finite number > 0"))
    }
}

impl Accuracy {
    /// Names of the presets, from the most accurate to the fastest.
    pub const PRESETS: [&'static str; 3] = ["exact", "balanced", "fast"];

    /// A named preset, chosen from the measured front of accuracy against time (docs/accuracy.md,
    /// "What accuracy costs"): `"balanced"` is the default; `"exact"` tightens every
    /// tolerance to near round-off; `"fast"` loosens the event and force tolerances.
    pub fn preset(name: &str) -> Option<Accuracy> {
        let d = Accuracy::default();
        match name {
            "exact" => Some(Accuracy {
                max_step: 0.02,
                trajectory_tol: 1e-6,
                max_displacement: 0.01,
                event_tol: 1e-12,
                force_tol: 1e-11,
                projection_tol: 1e-14,
                solver_tol: 1e-15,
                ..d
            }),
            "balanced" => Some(d),
            "fast" => Some(Accuracy {
                event_tol: 1e-7,
                force_tol: 1e-6,
                projection_tol: 1e-10,
                solver_tol: 1e-12,
                max_displacement: 0.05,
                trajectory_tol: 1e-4,
                ..d
            }),
            _ => None,
        }
    }

    /// Checks every knob.
    pub fn validate(&self) -> Result<()> {
        positive("max_step", self.max_step)?;
        positive("max_displacement", self.max_displacement)?;
        if !(self.trajectory_tol > 0.0 && self.trajectory_tol <= 0.1) {
            return Err(AsmError::invalid("trajectory_tol", self.trajectory_tol, "a number in (0, 0.1]"));
        }
        positive("event_tol", self.event_tol)?;
        positive("force_tol", self.force_tol)?;
        positive("projection_tol", self.projection_tol)?;
        positive("skin", self.skin)?;
        positive("step", self.step)?;
        if !(self.solver_tol >= 1e-16 && self.solver_tol <= 1e-6) {
            return Err(AsmError::invalid("solver_tol", self.solver_tol, "a number in [1e-16, 1e-6]"));
        }
        if self.event_tol > 1e-3 {
            return Err(AsmError::invalid(
                "event_tol",
                self.event_tol,
                "a number in (0, 1e-3]",
            ));
        }
        if self.projection_tol > self.event_tol {
            return Err(AsmError::invalid(
                "projection_tol",
                self.projection_tol,
                "a number in (0, event_tol]",
            ));
        }
        Ok(())
    }
}
