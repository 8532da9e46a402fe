//! A simulation's black box: the same files `run --record-dir` writes, from
//! the loopback's ticks (`simulate --record-dir`), so a simulated incident
//! replays, exports and what-ifs like a recorded one.

use std::path::Path;

use shield_program::{ClosedLoop, LoopTick};
use shield_protocol::{OperatorRequest, RecordedTick};
use shield_recording::{RecordingError, WriterStats};
use shield_rt::LatencyHistogram;

use rt_controller::blackbox::SOFTWARE_VERSION;
use rt_controller::blackbox::frame::{CycleFrame, OperatorExchange, Snapshot};
use rt_controller::blackbox::writer::{BlackBoxWriter, EndInfo, RunInfo, run_id, writer_config};
use rt_controller::config::Config;
use rt_controller::sim::{
    RunEvents, SimResult, SimSpec, TickSink, placeholder_output, simulate_observed,
};
use rt_controller::telemetry::{TelemetryContext, telemetry_of, wake_counts};
use shield_program::codes::LawName;

/// Writes a simulation's cycles.
#[derive(Debug)]
pub struct SimRecorder {
    writer: BlackBoxWriter,
    every: u64,
    slot: Box<Snapshot>,
    ctx: TelemetryContext,
    wake: LatencyHistogram,
    exchanges: Vec<OperatorExchange>,
}

impl SimRecorder {
    /// Start a recording in `dir` of the loop `cl` before its first tick;
    /// `scenario_toml` is the scenario overlaid on `cfg`'s file ("" = none).
    pub fn create(
        cfg: &Config,
        dir: &Path,
        scenario_toml: &str,
        cl: &ClosedLoop,
    ) -> Result<SimRecorder, RecordingError> {
        let pc = cl.program.config();
        let info = RunInfo {
            kind: "simulate".into(),
            software_version: SOFTWARE_VERSION.into(),
            config_source: cfg.source.clone(),
            config_toml: cfg.text.clone(),
            scenario_toml: scenario_toml.to_string(),
            t0_ns: cl.program.t0_ns(),
            // Simulated time: log times are the loopback's clock.
            wall_offset_ns: 0,
            period_ns: pc.period_ns,
            law: pc.controller.law.name().into(),
            host: String::new(),
        };
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        let mut writer = BlackBoxWriter::create(
            writer_config(&cfg.recording, dir, "shield_sim"),
            info,
            &run_id(wall),
        )?;
        let slot = Snapshot::slot(&cl.program);
        writer.write_snapshot(&slot)?;
        let every = (cfg.recording.snapshot_every_s * 1e9 / pc.period_ns as f64)
            .round()
            .max(1.0) as u64;
        Ok(SimRecorder {
            writer,
            every,
            slot,
            ctx: TelemetryContext {
                law: pc.controller.law,
                kb2: pc.controller.gains.kb2,
                p_max_n: pc.controller.interlock.p_max_n,
                rt_flags: 0,
                safe_state_entries: 0,
                wake_latency_p99_ns: 0,
                wake_latency_max_ns: 0,
                wake: wake_counts(),
            },
            wake: LatencyHistogram::new(),
            exchanges: Vec::new(),
        })
    }

    /// Record one tick (nothing for a tick the controller did not execute).
    pub fn tick(
        &mut self,
        cl: &ClosedLoop,
        lt: &LoopTick,
        requests: &[OperatorRequest],
        stopping: bool,
    ) -> Result<(), RecordingError> {
        let (Some(step), Some((tick, received))) = (&lt.step, &lt.input) else {
            return Ok(());
        };
        let r = &step.record;
        let executed = r.timing.executed;
        self.wake.record(r.timing.wake_latency_ns);
        self.ctx.wake.record(r.timing.wake_latency_ns);
        self.exchanges.clear();
        for (request, response) in requests.iter().zip(step.responses.as_slice()) {
            self.exchanges.push(OperatorExchange {
                executed,
                request: *request,
                response: *response,
            });
        }
        let frame = CycleFrame {
            tick: RecordedTick {
                index: tick.index,
                deadline_ns: tick.deadline_ns,
                now_ns: tick.now_ns,
                elapsed_ns: tick.elapsed_ns,
                executed,
                dropped_before: 0,
                stopping: u32::from(stopping),
                overrun: 0,
                measurement: u32::from(received.is_some()),
                requests: self.exchanges.len() as u32,
            },
            received: *received,
            command: step.command,
            record: *r,
            wake: self.ctx.wake,
        };
        self.ctx.safe_state_entries = cl.program.controller().interlock().entries();
        self.ctx.wake_latency_p99_ns = self.wake.percentile(99.0);
        self.ctx.wake_latency_max_ns = self.wake.max();
        let out = r
            .out
            .unwrap_or_else(|| placeholder_output(r.f_u_sent_n, r.link_fault));
        let tel = telemetry_of(r, &out, &self.ctx);
        self.writer.write_cycle(&frame, &self.exchanges, &tel)?;
        if executed.is_multiple_of(self.every) {
            self.slot
                .fill(&cl.program, executed, tick.index, tick.deadline_ns);
            self.writer.write_snapshot(&self.slot)?;
        }
        Ok(())
    }

    /// Finish the recording.
    pub fn finish(self) -> Result<WriterStats, RecordingError> {
        let end = EndInfo {
            cycles: self.writer.cycles(),
            ..EndInfo::default()
        };
        self.writer.finish(&end)
    }
}

impl TickSink for SimRecorder {
    type Error = RecordingError;
    fn tick(
        &mut self,
        cl: &ClosedLoop,
        lt: &LoopTick,
        requests: &[OperatorRequest],
    ) -> Result<(), RecordingError> {
        SimRecorder::tick(self, cl, lt, requests, false)
    }
}

/// Where a simulation writes its black box.
#[derive(Debug, Clone, Copy)]
pub struct RecordTo<'a> {
    /// The directory.
    pub dir: &'a std::path::Path,
    /// The scenario overlaid on the configuration (TOML, "" = none).
    pub scenario_toml: &'a str,
}

/// [`rt_controller::sim::simulate_with`], writing every cycle to a black-box
/// recording (the format of `run --record-dir`) when `record` says where.
pub fn simulate_recorded(
    cfg: &Config,
    spec: &SimSpec,
    events: &RunEvents,
    progress: impl FnMut(f64),
    record: Option<RecordTo<'_>>,
) -> Result<SimResult, RecordingError> {
    let Some(to) = record else {
        return Ok(rt_controller::sim::simulate_with(
            cfg, spec, events, progress,
        ));
    };
    let (r, recorder) = simulate_observed(cfg, spec, events, progress, |cl| {
        SimRecorder::create(cfg, to.dir, to.scenario_toml, cl)
    })?;
    recorder.finish()?;
    Ok(r)
}
