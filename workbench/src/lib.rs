//! The offline workbench of the shield thrust soft-PLC: software in the loop
//! on simulated time (`simulate`), the paper's cases (`reproduce`),
//! campaigns over an envelope (`campaign`, `sample-scenario`), and the black
//! box's recordings replayed, exported and what-iffed (`replay`, `export`),
//! with their figures and progress bars. It drives the controller program
//! through the service's own closed loop (`rt_controller::sim`): what the
//! preflight approves is what runs here. Nothing of this is linked by the
//! service.

pub mod blackbox;
pub mod campaign;
pub mod cli;
pub mod error;
pub mod ode45;
pub mod output;
pub mod plot;
pub mod progress;
pub mod reproduce;
