//! `plant-emulator`: the shield thrust plant behind the shield-protocol link.
//!
//! * [`engine`]: the pure core (plant stepping, sensor noise and quantisation, command
//!   validation and the missing-command timeout), no I/O.
//! * [`link`]: the iceoryx2 ports (measurement publisher, events, heartbeat, command board).
//! * [`runtime`]: the loop (lockstep or free-running, safe behaviour, board re-opening).
//! * [`config`]: the sections of the configuration file the emulator reads.
//! * [`cli`]: arguments, logging, signals, exit codes, the link-parameter check.
//!
//! It deliberately does not depend on the controller crate: it speaks only the protocol,
//! like the hardware adapter that replaces it on a real machine.

// Tests may unwrap (the workspace warns on it for production code paths).
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod cli;
pub mod config;
pub mod engine;
pub mod link;
pub mod runtime;
