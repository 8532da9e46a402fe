//! The shield thrust controller as pure code: the paper's adaptive
//! finite-time backstepping law, the PI + friction feed-forward baseline,
//! the friction-state observer, the reference generator, the safety
//! interlock and the run metrics.
//!
//! Nothing here does I/O, reads a clock, spawns threads or allocates in a
//! `step`: time enters as explicit `t` and `dt`. Same inputs, same outputs,
//! bit for bit. This crate deliberately does not depend on the plant crate:
//! the controller holds its own *nominal* model of the friction, which may
//! differ from the machine it controls.

pub mod analysis;
pub mod backstepping;
pub mod controller;
pub mod interlock;
pub mod load_observer;
pub mod metrics;
pub mod model;
pub mod observer;
pub mod pi_ff;
pub mod rbf;
pub mod reference;
pub mod velocity;

pub use backstepping::{
    Backstepping, BacksteppingGains, BacksteppingSignals, EstimatePrior, FilterStep, InputFilter,
};
pub use controller::{Controller, ControllerConfig, FrictionSource, Input, LawKind, Output};
pub use interlock::{Fault, FaultSet, Interlock, InterlockConfig, SafeAction, ValidationLimits};
pub use load_observer::{LoadObserver, LoadObserverConfig};
pub use metrics::{Metrics, MetricsAccumulator};
pub use model::NominalModel;
pub use observer::FrictionObserver;
pub use pi_ff::{PiFf, PiFfGains};
pub use reference::{Reference, ReferenceConfig};
pub use velocity::{VelocityEstimator, VelocityEstimatorConfig, VelocitySource};
