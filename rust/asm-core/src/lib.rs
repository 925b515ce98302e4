//! asm-core: the affine solvent model of dense suspensions near jamming — frictionless hard
//! disks (D = 2) or spheres (D = 3) in a viscous solvent under simple shear, overdamped, with
//! exact hard contacts. No Python here: the bindings live in the `asm-py` crate.
#![warn(missing_docs)]

pub mod broadphase;
pub mod engine;
pub mod error;
pub mod null_space;
pub mod observe;
pub mod params;
pub mod prepare;
pub mod record;
pub mod solver;

pub use broadphase::{BroadPhase, Dim, LeBox};
pub use engine::{Interrupt, Event, EventKind, SavedState, Simulation, Stats, SINGULAR_RESPONSE};
pub use observe::{rattlers, Fields, Observe, PreState};
pub use error::{AsmError, Result};
pub use params::{Accuracy, Ensemble, Integrator, Model};
pub use prepare::{prepare, prepare_from, start, start_from, Preparation, PrepareParams, Sizes, Stage, Start, Target};
pub use record::Configuration;
pub use solver::SolverPolicy;
