//! The controller program of the 1 kHz cycle, sans-IO, and the loopback
//! link it is simulated and tested through.
//!
//! - [`program`]: [`ControllerProgram`], everything one cycle decides
//!   (link supervision, take-over, time of validity, the hold on a late
//!   sample, the overrun budget, operator requests, command mode), stepped
//!   with the tick's `now`.
//! - [`link`]: the pure link supervision the program uses.
//! - [`codes`]: the one mapping of faults, laws and safe actions onto the
//!   protocol's wire codes.
//! - [`loopback`]: the plant (`shield-plant`) behind a delay line with
//!   injectable faults on simulated time, and [`ClosedLoop`], the driver
//!   that `simulate`, the preflight, `reproduce` and the fault tests use.
//!
//! This crate reads no clock, opens no port and spawns no thread; it uses
//! `shield-protocol` for the message types only. `step` does not allocate.

pub mod codes;
pub mod link;
pub mod loopback;
pub mod program;

pub use link::{LinkLimits, LinkMonitor, LinkView, Rejection, WindowCounter};
pub use loopback::{
    ClosedLoop, Injected, Injection, LoopTick, LoopbackConfig, LoopbackLink,
    PREVIOUS_CONTROLLER_SEQ, PlantStart, SensorConfig, TimingJitter,
};
pub use program::{
    ControllerProgram, CycleRecord, CycleTiming, MAX_REQUESTS_PER_CYCLE, ProgramConfig, Responses,
    StepOutput, Tick,
};
