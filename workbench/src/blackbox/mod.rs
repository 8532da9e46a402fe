//! The black box, read: a recording (the format of
//! `rt_controller::blackbox`) replayed through the same `ControllerProgram`
//! and checked bit for bit, the what-if with another configuration, the
//! export to CSV; and a simulation written in the same format.

pub mod commands;
pub mod export;
pub mod replay;
pub mod sim;
pub mod whatif;
