//! The conformance suite of the plant end: every implementation (the emulator, a test
//! plant, a hardware adapter) is run against the same cases, each playing the controller's
//! end over iceoryx2 in a domain of its own (in the spirit of iceoryx2's conformance tests:
//! the cases are generic, an implementation instantiates them).
//!
//! An implementation provides a [`PlantUnderTest`]: its [`Contract`] (the figures the
//! cases hold it to) and a way to start it under an iceoryx2 prefix tag. Ready-made:
//! * [`ProcessPlant`]: any binary that takes its prefix tag from `SHIELD_IPC_PREFIX`
//!   (the emulator, a hardware adapter);
//! * [`ThreadPlant`]: a [`PlantIo`](crate::PlantIo) served by this crate in a thread.
//!
//! Then one `#[test]` per case with [`plant_conformance_tests!`](crate::plant_conformance_tests):
//!
//! ```no_run
//! use shield_plant_link::conformance::ThreadPlant;
//! use shield_plant_link::{GateSettings, Pacing, PlantEndSettings, PlantIo, RunOptions, Sample};
//!
//! /// The adapter's I/O against a simulated fieldbus.
//! #[derive(Default)]
//! struct Rig(f64);
//! impl PlantIo for Rig {
//!     type Error = std::convert::Infallible;
//!     fn write_thrust(&mut self, f_u_n: f64) -> Result<(), Self::Error> {
//!         self.0 = f_u_n;
//!         Ok(())
//!     }
//!     fn read_sensors(&mut self) -> Result<Sample, Self::Error> {
//!         Ok(Sample::new(0.0, 0.0, self.0))
//!     }
//! }
//!
//! fn rig() -> ThreadPlant<fn() -> Rig> {
//!     let settings = PlantEndSettings {
//!         node_name: "rig".into(),
//!         role: shield_protocol::Role::Adapter,
//!         gate: GateSettings::new(1.28e7, 0.1, 8.5e6).expect("valid"),
//!         pacing: Pacing::Periodic,
//!         emulated: false,
//!         link: None,
//!     };
//!     let options = RunOptions { period_ns: 1_000_000, duration_ns: None };
//!     ThreadPlant::new("rig", settings, options, Rig::default as fn() -> Rig)
//! }
//!
//! static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
//! shield_plant_link::plant_conformance_tests!(
//!     rig_conformance,
//!     rig(),
//!     ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner())
//! );
//! # fn main() {}
//! ```
//!
//! or all cases in one test with [`run_all`]. Cases start real processes or threads and
//! measure time: run them one at a time (the macro takes a guard expression for that).
//! The contract itself is written out in `docs/ADAPTER.md`.

mod cases;
mod controller;
mod process;
mod thread;

use std::time::{Duration, Instant};

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::prelude::*;
use shield_protocol::{PrefixError, node_config_with_prefix};

pub use controller::{ControllerEnd, ControllerEndError, Observer, mono_ns};
pub use process::{PlantProcess, ProcessPlant};
pub use shield_plant_contract::rules::{Contract, Received, Violation};
pub use thread::{PlantThread, ThreadPlant};

use crate::end::PlantEndSettings;
use crate::ports::remove_stale_nodes;

/// The contract of a plant end built on this crate with `settings` at `period_ns`.
#[must_use]
pub fn contract_of(settings: &PlantEndSettings, period_ns: u64) -> Contract {
    Contract::of_gate(
        &settings.gate,
        settings.pacing,
        settings.role,
        settings.emulated,
        period_ns,
    )
}

/// How a plant under test ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Exit {
    /// In order (exit code 0, or the loop returned `Ok`).
    Success,
    /// With a failure (non-zero exit code, a signal, or the loop's error), described.
    Failure(String),
}

/// A started plant under test.
pub trait RunningPlant {
    /// Whether it has ended by itself, without waiting.
    fn exit(&mut self) -> Option<Exit>;
    /// End it as abruptly as the implementation allows (a process: SIGKILL, so its
    /// iceoryx2 resources stay behind as after a crash) and wait for it.
    fn kill(&mut self);
    /// Stop it in order (a process: SIGTERM) and report how it ended.
    fn stop(&mut self) -> Exit;
    /// Its log so far, for failure messages (may be empty).
    fn log(&self) -> String {
        String::new()
    }
}

/// An implementation of the plant end to be checked.
pub trait PlantUnderTest {
    /// A started instance.
    type Running: RunningPlant;
    /// Short name for messages (and prefix tags).
    fn name(&self) -> String;
    /// What it promises.
    fn contract(&self) -> Contract;
    /// Start an instance in the iceoryx2 domain of prefix tag `tag` (as `SHIELD_IPC_PREFIX`
    /// would give it). It may still be opening its ports when this returns.
    fn start(&self, tag: &str) -> std::io::Result<Self::Running>;
    /// The prefix tag of one case's domain; must be unique on this machine while the case
    /// runs. Default: `cf-<case>-<pid>-<counter>-<ns>`.
    fn prefix_tag(&self, case: Case) -> String {
        default_prefix_tag(case)
    }
}

/// `cf-<case>-<pid>-<counter>-<ns>`: unique per process, call and time.
#[must_use]
pub fn default_prefix_tag(case: Case) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!(
        "cf{}-{}-{}-{nanos}",
        case as u32,
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    )
}

macro_rules! cases {
    ($( $(#[$doc:meta])* $variant:ident => $fn:ident ),+ $(,)?) => {
        /// One case of the contract.
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum Case {
            $( $(#[$doc])* $variant ),+
        }

        impl Case {
            /// Every case, in the order [`run_all`] runs them.
            pub const ALL: &'static [Case] = &[$(Case::$variant),+];

            /// The case's name (also the test name the macro generates).
            #[must_use]
            pub const fn name(self) -> &'static str {
                match self {
                    $( Case::$variant => stringify!($fn) ),+
                }
            }
        }
    };
}

cases! {
    /// Heartbeats on the role's service (schema, pid, state) and measurements of our
    /// schema with consistent status bits.
    HeartbeatAndSchema => heartbeat_and_schema,
    /// seq strictly increasing (by one per answer in lockstep), time of validity strictly
    /// increasing and never ahead of the receive time by more than one period, the
    /// commanded thrust applied.
    SeqAndTimeOfValidity => seq_and_time_of_validity,
    /// Every mode and the ends of (0, P_max] are accepted and applied.
    ValidCommandsAreApplied => valid_commands_are_applied,
    /// NaN, infinities, 0, negative, above P_max, unknown modes, a seq that does not
    /// increase and a time of validity in the future are rejected: not applied, flagged
    /// `COMMAND_REJECTED`, and the next good command is taken.
    InvalidCommandsAreRejected => invalid_commands_are_rejected,
    /// Without a controller the plant applies its safe thrust (a periodic plant enters its
    /// safe behaviour within the timeout; a lockstep plant stays frozen).
    SafeThrustWithoutController => safe_thrust_without_controller,
    /// Commands stop: the safe behaviour within the timeout, said in the status bits,
    /// measurements continue; the silent controller's last command is not taken again on
    /// re-open; the same controller speaking again is taken back.
    TimeoutGivesSafeBehaviour => timeout_gives_safe_behaviour,
    /// A controller that ends and a new one that creates a new board (seq from 1): the
    /// plant goes safe, releases the old board and takes the new controller.
    RestartedControllerIsTakenBack => restarted_controller_is_taken_back,
    /// The plant ends abruptly and is started again: its seq starts anew, the controller's
    /// unchanged ports receive it and it takes their commands.
    RestartedPlantStartsAnew => restarted_plant_starts_anew,
    /// A command of another schema is not applied and the plant refuses the link (it
    /// ends with a failure).
    SchemaMismatchIsRefused => schema_mismatch_is_refused,
    /// A second plant source under the same prefix is refused; the first keeps working.
    SecondSourceIsRefused => second_source_is_refused,
}

/// One case failed: what was violated, with the plant's log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{plant}: conformance case {case} failed: {violation}\n--- plant log ---\n{log}")]
pub struct CaseFailure {
    /// The implementation's name.
    pub plant: String,
    /// The case's name.
    pub case: &'static str,
    /// What was violated.
    pub violation: String,
    /// The plant's log (may be empty).
    pub log: String,
}

impl From<ControllerEndError> for Violation {
    fn from(e: ControllerEndError) -> Self {
        Violation(format!("the controller's end failed: {e}"))
    }
}

/// The iceoryx2 domain of one case: removes what dead nodes left and the domain's
/// persistent node counter when dropped (create it before, drop it after, every node).
#[derive(Debug)]
pub struct CaseDomain {
    tag: String,
    config: IoxConfig,
}

impl CaseDomain {
    /// The domain of prefix tag `tag`.
    pub fn new(tag: &str) -> Result<Self, PrefixError> {
        Ok(Self {
            tag: tag.to_owned(),
            config: node_config_with_prefix(tag)?,
        })
    }

    /// The prefix tag.
    #[must_use]
    pub fn tag(&self) -> &str {
        &self.tag
    }

    /// The iceoryx2 config of the domain.
    #[must_use]
    pub fn config(&self) -> &IoxConfig {
        &self.config
    }
}

impl Drop for CaseDomain {
    fn drop(&mut self) {
        let _ = remove_stale_nodes(&self.config);
        // SAFETY: the tag is unique to this case while it runs and all its nodes are gone
        // (dropped before the domain); removal uses iceoryx2's doc-hidden testing API, the
        // only public way in 0.10.0 (see shield_protocol::IsolatedDomain).
        let _ =
            unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) };
    }
}

/// Run one case against `plant`; returns how long it took.
pub fn run<P: PlantUnderTest>(plant: &P, case: Case) -> Result<Duration, CaseFailure> {
    let started = Instant::now();
    let contract = plant.contract();
    let mut log = String::new();
    let result = cases::run_case(plant, &contract, case, &mut log);
    match result {
        Ok(()) => Ok(started.elapsed()),
        Err(v) => Err(CaseFailure {
            plant: plant.name(),
            case: case.name(),
            violation: v.0,
            log,
        }),
    }
}

/// Run one case and panic with the failure (for `#[test]`s); prints the time taken.
pub fn check<P: PlantUnderTest>(plant: &P, case: Case) {
    match run(plant, case) {
        Ok(d) => eprintln!(
            "conformance {} / {}: ok in {:.0} ms",
            plant.name(),
            case.name(),
            d.as_secs_f64() * 1e3
        ),
        Err(f) => panic!("{f}"),
    }
}

/// Every case in order; the times of those that passed and the failures.
pub fn run_all<P: PlantUnderTest>(plant: &P) -> Vec<(Case, Result<Duration, CaseFailure>)> {
    Case::ALL.iter().map(|&c| (c, run(plant, c))).collect()
}

/// One `#[test]` per [`Case`] for an implementation, in a module of its own:
/// `plant_conformance_tests!(module, plant)` or, with a guard held while each case runs
/// (cases measure time: one at a time), `plant_conformance_tests!(module, plant, guard)`.
/// See the [module doc](crate::conformance) for an example.
///
/// `$plant` (a [`PlantUnderTest`]) and `$guard` are evaluated inside the generated module,
/// which imports `super::*`.
#[macro_export]
macro_rules! plant_conformance_tests {
    ($module:ident, $plant:expr) => {
        $crate::plant_conformance_tests!($module, $plant, ::core::option::Option::<()>::None);
    };
    ($module:ident, $plant:expr, $guard:expr) => {
        mod $module {
            #[allow(unused_imports)]
            use super::*;
            $crate::plant_conformance_tests!(@case $plant, $guard,
                heartbeat_and_schema => HeartbeatAndSchema,
                seq_and_time_of_validity => SeqAndTimeOfValidity,
                valid_commands_are_applied => ValidCommandsAreApplied,
                invalid_commands_are_rejected => InvalidCommandsAreRejected,
                safe_thrust_without_controller => SafeThrustWithoutController,
                timeout_gives_safe_behaviour => TimeoutGivesSafeBehaviour,
                restarted_controller_is_taken_back => RestartedControllerIsTakenBack,
                restarted_plant_starts_anew => RestartedPlantStartsAnew,
                schema_mismatch_is_refused => SchemaMismatchIsRefused,
                second_source_is_refused => SecondSourceIsRefused,
            );
        }
    };
    (@case $plant:expr, $guard:expr, $($name:ident => $case:ident),+ $(,)?) => {
        $(
            #[test]
            fn $name() {
                let _guard = $guard;
                let plant = $plant;
                $crate::conformance::check(&plant, $crate::conformance::Case::$case);
            }
        )+
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_macro_names_every_case() {
        // The macro lists the cases by hand; this keeps the list complete.
        let names: Vec<&str> = Case::ALL.iter().map(|c| c.name()).collect();
        assert_eq!(names.len(), 10);
        let src = include_str!("mod.rs");
        for n in names {
            assert!(
                src.contains(&format!("{n} => ")),
                "{n} missing in the macro"
            );
        }
    }

    #[test]
    fn default_tags_are_valid_and_unique() {
        let a = default_prefix_tag(Case::RestartedPlantStartsAnew);
        let b = default_prefix_tag(Case::RestartedPlantStartsAnew);
        assert_ne!(a, b);
        assert!(CaseDomain::new(&a).is_ok(), "{a}");
    }
}
