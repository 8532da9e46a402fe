#![allow(clippy::unwrap_used)] // a panic in a test is a failed test
//! The black box's queues on the real cycle code (`run_loop`), with a plant
//! end of the test's own: a recorder that falls behind loses frames, never
//! a count of them. Every executed cycle is either in the queue or counted
//! as dropped, each frame says how many were dropped before it, the
//! snapshots without a free slot are counted, and the operator exchanges
//! beyond their queue are counted too; every frame carries the wake-latency
//! counts of all cycles before it. (A short run at the real period:
//! what it asserts holds for any scheduling of the host.)

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use rt_controller::config::Config;
use rt_controller::run::cycle::{Link, NoProbe, Shared, run_loop};
use rt_controller::setup::program_config;
use shield_program::ControllerProgram;
use shield_protocol::{OperatorAction, OperatorRequest, PlantMeasurement, ThrustCommand};
use shield_rt::{Clock, MonotonicClock, Schedule};

/// Answers every command with a sample of a machine standing still.
struct StillPlant {
    seq: u64,
    last_cmd: u64,
}

impl Link for StillPlant {
    fn receive(&mut self) -> Option<PlantMeasurement> {
        self.seq += 1;
        Some(PlantMeasurement {
            seq: self.seq,
            t_valid_ns: MonotonicClock.now_ns(),
            cmd_seq_applied: self.last_cmd,
            f_u_applied_n: 8.5e6,
            ..PlantMeasurement::default()
        })
    }
    fn send(&mut self, cmd: &ThrustCommand) {
        self.last_cmd = cmd.seq;
    }
}

#[test]
fn a_recorder_that_falls_behind_loses_frames_but_never_their_count() {
    let cfg = Config::embedded_default();
    let period_ns = cfg.cycle.period_ns();
    let shared = Shared::new(16); // 16 frames, nobody drains them
    let start = (MonotonicClock.now_ns() / period_ns + 2) * period_ns;
    let mut program = ControllerProgram::new(program_config(&cfg, cfg.cycle.period_s), start);
    shared.enable_snapshots(&program, 10);
    // Operator requests as fast as the cycle takes them (16 a cycle): far
    // more exchanges than their log holds (256).
    let feeder = {
        let shared = Arc::clone(&shared);
        std::thread::spawn(move || {
            let mut pushed = 0u64;
            let end = std::time::Instant::now() + Duration::from_millis(150);
            while std::time::Instant::now() < end {
                let r = OperatorRequest {
                    request_id: pushed + 1,
                    action: OperatorAction::Hold.as_u32(),
                    ..OperatorRequest::default()
                };
                if shared.requests.push(r).is_ok() {
                    pushed += 1;
                } else {
                    std::thread::sleep(Duration::from_micros(200));
                }
            }
            shared.stop.store(true, Ordering::Release);
            pushed
        })
    };
    let mut plant = StillPlant {
        seq: 0,
        last_cmd: 0,
    };
    let schedule = Schedule::new(start, period_ns).unwrap();
    run_loop(
        &mut program,
        &mut plant,
        &MonotonicClock,
        schedule,
        &shared,
        &mut NoProbe,
        20,
    );
    let pushed = feeder.join().unwrap();
    // The plant end saw every executed cycle once.
    let executed = plant.seq;
    let mut frames = Vec::new();
    while let Some(f) = shared.records.pop() {
        frames.push(f);
    }
    let dropped = shared.records_dropped.load(Ordering::Acquire);
    let missed = shared.snapshots_missed.load(Ordering::Acquire);
    let kept = shared.operator_log.len() as u64;
    let lost = shared.operator_log_dropped.load(Ordering::Acquire);
    let answered = pushed - shared.requests.len() as u64;
    eprintln!(
        "{executed} cycles: {} frames queued, {dropped} dropped; {missed} snapshots missed; {answered} requests answered, {kept} exchanges kept, {lost} dropped",
        frames.len()
    );
    assert!(executed > 40, "only {executed} cycles ran");
    assert_eq!(frames.len(), 16, "the queue holds 16");
    assert_eq!(
        frames.len() as u64 + dropped,
        executed,
        "a frame lost without a count"
    );
    // The queue kept the first 16 cycles.
    for (i, f) in frames.iter().enumerate() {
        assert_eq!(f.tick.executed, i as u64 + 1);
        assert_eq!(f.tick.dropped_before, 0);
    }
    // Each frame carries the wake-latency buckets of every cycle up to it,
    // counted by the cycle: the next frame that gets through has the counts
    // of those the queue dropped (the telemetry's histogram).
    let mut prev = rt_controller::telemetry::wake_counts();
    for f in &frames {
        assert_eq!(f.wake.count(), f.tick.executed);
        let lat = f.record.timing.wake_latency_ns;
        for (j, b) in f.wake.bounds().iter().enumerate() {
            assert_eq!(
                f.wake.le()[j],
                prev.le()[j] + u64::from(lat <= *b),
                "bucket {j}"
            );
        }
        assert_eq!(f.wake.sum(), prev.sum() + lat);
        prev = f.wake;
    }
    // One snapshot wanted every 10 executed cycles; the slots are 4 (the
    // initial snapshot takes one), nobody returns them.
    let queued = shared.snapshots.len() as u64 - 1;
    assert_eq!(
        queued + missed,
        executed / 10,
        "a snapshot lost without a count"
    );
    assert_eq!(kept, 256, "the exchange log holds 256");
    assert!(answered > 256, "only {answered} requests were answered");
    assert_eq!(kept + lost, answered, "an exchange lost without a count");
}
