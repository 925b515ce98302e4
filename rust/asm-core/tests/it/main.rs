//! Integration tests of asm-core (one binary).
mod analytic;
mod checkpoint;
mod policies;
mod prepare;
