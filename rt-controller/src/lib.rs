//! The shield thrust soft-PLC controller process: the 1 kHz service, the
//! software-in-the-loop simulator, the paper reproduction and the preflight.

pub mod blackbox;
pub mod campaign;
pub mod cli;
pub mod config;
pub mod config_tool;
pub mod ode45;
pub mod output;
pub mod plot;
pub mod preflight;
pub mod progress;
pub mod reproduce;
pub mod run;
pub mod scenario;
pub mod setup;
pub mod sim;
pub mod telemetry;
