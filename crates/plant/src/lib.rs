//! The LuGre shield-machine thrust plant of the paper (eqs. 1-3) and its
//! stiff-safe integration.
//!
//! Pure: plain `f64` state and parameters, time enters as an explicit `t`
//! and `dt`, no I/O, no clock, no allocation. SI units throughout.

mod integrate;
mod model;

pub use integrate::{ExponentialStep, Integrator, Rk4};
pub use model::{PlantParams, PlantState};
