//! The LuGre shield-machine thrust plant of the paper (eqs. 1-3) and its
//! stiff-safe integration.
//!
//! Pure: plain `f64` state and parameters, time enters as an explicit `t`
//! and `dt`, no I/O, no clock, no allocation. SI units throughout.

mod integrate;
mod load;
mod model;
pub mod sensor;

pub use integrate::{ExponentialStep, Integrator, Rk4};
pub use load::{
    LoadProfile, LoadProfileError, LoadRamp, LoadSampler, LoadStep, MAX_LOAD_EVENTS, WALK_KNOT_S,
};
pub use model::{PlantParams, PlantState};
pub use sensor::{Gaussian, SensorModel, XorShift64Star, quantize, round_half_away};
