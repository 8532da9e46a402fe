//! The emulator's run: the validated config turned into the plant end's settings
//! (`shield-plant-link`) and the core's, SCHED_FIFO for the loop, and the plant-link driver
//! (lockstep or periodic) around the [`Emulator`].

use std::sync::atomic::AtomicBool;

use iceoryx2::config::Config as IoxConfig;
use shield_config::EmulatorMode;
use shield_plant_link::{
    GateSettings, OpenError, Pacing, PlantEnd, PlantEndSettings, RunError as LinkRunError,
    RunOptions as LinkRunOptions, SettingsError, Summary,
};
use shield_protocol::Role;
use shield_rt::{Clock, MonotonicClock, Outcome, RtRequest, apply_current_thread};
use tracing::{info, warn};

use crate::config::Config;
use crate::engine::{Emulator, EmulatorSettings};

/// How this run is paced and how long it lasts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunOptions {
    /// Pacing mode.
    pub mode: EmulatorMode,
    /// Stop after this much run time [s]; `None` = until signalled.
    pub duration_s: Option<f64>,
}

/// A run ended with a failure (exit code 1).
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The ports could not be opened (a second plant source, iceoryx2).
    #[error(transparent)]
    Open(#[from] OpenError),
    /// The loop failed (a schema mismatch, an event wait).
    #[error(transparent)]
    Link(#[from] LinkRunError<core::convert::Infallible>),
}

/// The core's settings from a validated config.
#[must_use]
pub fn settings_from(cfg: &Config) -> EmulatorSettings {
    EmulatorSettings {
        params: cfg.plant.params,
        load: cfg.plant.load,
        initial: cfg.plant.initial,
        max_substep_s: cfg.plant_max_substep_s,
        noise_x1_m: cfg.emulator.noise_x1_m,
        noise_x2_mps: cfg.emulator.noise_x2_mps,
        quantization_x1_m: cfg.emulator.quantization_x1_m,
        noise_seed: cfg.emulator.noise_seed,
    }
}

/// The plant end's settings from a validated config; `Err` names what the contract
/// does not allow (e.g. a safe thrust outside (0, P_max]).
pub fn plant_end_settings(
    cfg: &Config,
    mode: EmulatorMode,
) -> Result<PlantEndSettings, SettingsError> {
    Ok(PlantEndSettings {
        node_name: "plant-emulator".to_owned(),
        role: Role::Emulator,
        gate: GateSettings::new(
            cfg.link.p_max_n,
            cfg.emulator.command_timeout_s,
            cfg.emulator.safe_thrust_n,
        )?,
        pacing: match mode {
            EmulatorMode::Lockstep => Pacing::Lockstep,
            EmulatorMode::FreeRunning => Pacing::Periodic,
        },
        emulated: true,
        // The connect check, in the plant end every adapter uses.
        link: Some(cfg.link_params()),
    })
}

/// The cycle period of a config [ns] (the one rule, `shield_config::period_ns`).
#[must_use]
pub fn period_ns(cfg: &Config) -> u64 {
    cfg.link.period_ns()
}

/// Name of a mode as on the command line.
#[must_use]
pub fn mode_name(mode: EmulatorMode) -> &'static str {
    mode.name()
}

/// Ask for SCHED_FIFO below the controller (rt.fifo_priority - 10, at least 1), no pinning.
fn request_realtime(cfg: &Config) {
    let Some(prio) = cfg.rt.fifo_priority.map(|p| (p - 10).max(1)) else {
        info!("SCHED_FIFO not requested (rt.fifo_priority = 0): normal scheduling");
        return;
    };
    let request = RtRequest {
        fifo_priority: Some(prio),
        timer_slack_ns: cfg.rt.timer_slack_ns,
        ..RtRequest::default()
    };
    let report = apply_current_thread(&request);
    match &report.fifo {
        Outcome::Failed(reason) => {
            warn!(
                "SCHED_FIFO priority {prio} refused ({reason}); continuing with normal scheduling"
            );
        }
        outcome => info!(
            "SCHED_FIFO priority {prio}: {outcome}; timer slack: {}",
            report.timer_slack
        ),
    }
}

/// Run the emulator until `stop` is set or the duration has passed.
pub fn run(
    cfg: &Config,
    end_settings: PlantEndSettings,
    iox: &IoxConfig,
    opts: &RunOptions,
    stop: &AtomicBool,
) -> Result<Summary, RunError> {
    // The ports first: a second plant source is refused before anything else happens.
    let mut end = PlantEnd::open(iox, end_settings, MonotonicClock.now_ns())?;
    // Both modes: in lockstep the answer must be back before the controller's next
    // deadline, so the emulator must not wait behind ordinary tasks either.
    request_realtime(cfg);
    let mut emu = Emulator::new(settings_from(cfg), end.thrust_n());
    let link_opts = LinkRunOptions {
        period_ns: period_ns(cfg),
        duration_ns: opts.duration_s.map(|d| (d * 1e9) as u64),
    };
    Ok(shield_plant_link::run(
        &mut end, &mut emu, &link_opts, stop,
    )?)
}
