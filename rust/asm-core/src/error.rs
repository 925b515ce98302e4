//! Typed errors of the engine.

use std::fmt;

/// Everything that can go wrong in asm-core. Bad input names the field, the value and what
/// is allowed; numerical failures say where they happened instead of returning garbage.
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum AsmError {
    /// An input value is outside what is allowed.
    InvalidInput {
        /// Name of the offending field (as in the Python API).
        field: String,
        /// The value that was given.
        value: String,
        /// What would have been accepted.
        allowed: String,
    },
    /// Two particles of an initial configuration overlap.
    Overlap {
        /// First particle.
        i: usize,
        /// Second particle.
        k: usize,
        /// Their gap (negative) in units of the mean diameter.
        gap: f64,
    },
    /// A requested packing fraction lies beyond jamming for this preparation.
    PackingFractionUnreachable {
        /// Target packing fraction.
        target: f64,
        /// Packing fraction at which compression stalled.
        reached: f64,
    },
    /// At constant pressure the box compressed to the smallest side the neighbour search
    /// allows before the particles carried the target pressure: too few particles to jam there.
    BoxTooSmall {
        /// Strain at which it happened (the state is the last one before it).
        strain: f64,
        /// Box side reached.
        length: f64,
        /// Smallest side allowed.
        min: f64,
    },
    /// The caller's interrupt ([`crate::Interrupt`]) asked a long call to stop. The simulation
    /// is left at the last state it reached (between two steps: a valid state to save).
    Interrupted {
        /// Strain reached.
        strain: f64,
    },
    /// A numerical step could not be completed to the requested accuracy.
    Numerical {
        /// Strain at which it happened.
        strain: f64,
        /// What failed.
        what: String,
    },
}

impl AsmError {
    /// Shorthand for [`AsmError::InvalidInput`].
    pub fn invalid(field: &str, value: impl fmt::Display, allowed: &str) -> Self {
        AsmError::InvalidInput {
            field: field.to_string(),
            value: value.to_string(),
            allowed: allowed.to_string(),
        }
    }
}

impl fmt::Display for AsmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            AsmError::InvalidInput {
                field,
                value,
                allowed,
            } => {
                write!(f, "invalid {field} = {value}: allowed is {allowed}")
            }
            AsmError::Overlap { i, k, gap } => write!(
                f,
                "positions: particles {i} and {k} overlap (gap {gap:.3e} diameters); \
                 allowed is gap >= -1e-9 diameters"
            ),
            AsmError::PackingFractionUnreachable { target, reached } => write!(
                f,
                "phi = {target}: cannot be reached, compression jammed at phi = {reached:.6}; \
                 allowed is a packing fraction below jamming"
            ),
            AsmError::BoxTooSmall { strain, length, min } => write!(
                f,
                "box_length = {length:.6} at strain {strain:.6}: the box compressed to the smallest \
                 side the neighbour search allows before the particles carried the target pressure \
                 (too few particles to jam there); allowed is box_length > {min:.6} (twice the \
                 largest diameter plus the skin): use more particles or a smaller skin"
            ),
            AsmError::Interrupted { strain } => write!(f, "interrupted at strain {strain:.9}"),
            AsmError::Numerical { strain, what } => {
                write!(f, "numerical failure at strain {strain:.9}: {what}")
            }
        }
    }
}

impl std::error::Error for AsmError {}

/// Result alias of asm-core.
pub type Result<T> = std::result::Result<T, AsmError>;
