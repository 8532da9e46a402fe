//! The shield thrust soft-PLC controller service: the 1 kHz real-time cycle
//! (`run`) with its ports and its recorder, the preflight that approves a
//! configuration before it runs (`check-config`), and the configuration
//! tools (`config`). The closed loop the preflight runs (`sim`, `scenario`,
//! `campaign`), the configuration the law is built from and the black box's
//! record format are here once; the offline workbench (`shield-workbench`)
//! is built on them.

pub mod blackbox;
pub mod campaign;
pub mod cli;
pub mod command;
pub mod config;
pub mod config_tool;
pub mod json;
pub mod preflight;
pub mod run;
pub mod scenario;
pub mod setup;
pub mod sim;
pub mod telemetry;
