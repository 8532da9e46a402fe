//! `plant-emulator`: the shield thrust plant behind the shield-protocol link.
//!
//! * [`engine`]: the pure core (plant stepping, sensor noise and quantisation): the
//!   emulator's `PlantIo`, no I/O.
//! * [`runtime`]: config -> plant-end settings, SCHED_FIFO, the `shield-plant-link` driver.
//! * [`config`]: the sections of the configuration file the emulator reads.
//! * [`cli`]: arguments, logging, signals, exit codes, the link-parameter check.
//!
//! The plant end of the link (ports, command gate, missing-command timeout, safe
//! behaviour, stamping, heartbeat, pacing) is `shield-plant-link`'s, exactly as for the
//! hardware adapter that replaces the emulator on a real machine. It deliberately does not
//! depend on the controller crate: it speaks only the protocol.

// Tests may unwrap (the workspace warns on it for production code paths).
#![cfg_attr(test, allow(clippy::unwrap_used))]

pub mod cli;
pub mod config;
pub mod engine;
pub mod runtime;
