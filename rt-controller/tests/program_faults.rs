//! Data and timing faults, deterministic: the shipped 1 kHz profile's
//! `ControllerProgram` driven through the loopback link with faults
//! injected on simulated time. Each test states the exact cycle in which
//! the safe state is entered and the exact number of cycles to recovery,
//! derived from the rules (`watchdog.*`, `safety.recovery_samples`), and
//! runs in milliseconds. The faults only processes have (kill -9, host
//! load, signals, HMI fuzz) stay in `tests/tests/faults*.rs`.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use rt_controller::config::Config;
use rt_controller::setup::{loopback_config, program_config};
use shield_control::Fault;
use shield_program::{ClosedLoop, ControllerProgram, Injected, Injection, LoopTick, LoopbackLink};
use shield_protocol::{OperatorAction, OperatorRequest, ResponseCode, SCHEMA_VERSION};

/// Where the faults start: 5 s in, the machine advancing steadily.
const AT: u64 = 5000;
/// `safety.recovery_samples` of the embedded profile.
const RECOVERY: u64 = 50;
/// `watchdog.stale_periods` of the embedded profile.
const STALE_PERIODS: u64 = 8;
/// `watchdog.plant_lost_s` of the embedded profile, in 1 ms ticks.
const LOST_TICKS: u64 = 50;

fn cfg() -> Config {
    let c = Config::embedded_default();
    assert_eq!(c.controller.interlock.recovery_samples as u64, RECOVERY);
    assert_eq!(u64::from(c.watchdog.stale_periods), STALE_PERIODS);
    assert_eq!((c.watchdog.plant_lost_s * 1e3).round() as u64, LOST_TICKS);
    c
}

fn closed_loop(c: &Config, injections: &[Injection]) -> ClosedLoop {
    let pc = program_config(c, c.cycle.period_s);
    let lc = loopback_config(c, c.cycle.period_s, c.cycle.delay_samples);
    ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, injections),
    )
}

/// A run of `n` ticks, each with its requests.
fn run_with(
    injections: &[Injection],
    n: u64,
    mut requests: impl FnMut(u64) -> Vec<OperatorRequest>,
) -> Vec<LoopTick> {
    let c = cfg();
    let mut cl = closed_loop(&c, injections);
    (0..n)
        .map(|k| {
            let r = requests(k);
            cl.tick(&r, false)
        })
        .collect()
}

fn run(injections: &[Injection], n: u64) -> Vec<LoopTick> {
    run_with(injections, n, |_| Vec::new())
}

fn fault_at(t: &LoopTick) -> Option<Fault> {
    t.step.and_then(|s| s.record.out).and_then(|o| o.fault)
}

fn law_active(t: &LoopTick) -> bool {
    t.step
        .and_then(|s| s.record.out)
        .is_some_and(|o| o.law_active)
}

/// (first tick in the safe state at or after `from`, its reason, first
/// tick after that with the law active again).
fn entry_and_recovery(ticks: &[LoopTick], from: u64) -> (u64, Fault, Option<u64>) {
    let entry = ticks[from as usize..]
        .iter()
        .find(|t| fault_at(t).is_some())
        .unwrap_or_else(|| panic!("no safe state after tick {from}"));
    let back = ticks[entry.index as usize..]
        .iter()
        .find(|t| law_active(t))
        .map(|t| t.index);
    (entry.index, fault_at(entry).unwrap(), back)
}

fn window(from_tick: u64, ticks: u64, what: Injected) -> Injection {
    Injection {
        from_tick,
        ticks,
        what,
    }
}

/// Every tick: the thrust sent is finite and inside [f_min, P_max].
fn assert_thrust_in_range(ticks: &[LoopTick]) {
    let c = cfg();
    let (lo, hi) = (
        c.controller.interlock.f_min_n,
        c.controller.interlock.p_max_n,
    );
    for t in ticks {
        if let Some(s) = t.step {
            let f = s.command.f_u_n;
            assert!(
                f.is_finite() && f >= lo && f <= hi,
                "tick {}: {f} N",
                t.index
            );
        }
    }
}

/// The largest thrust step between consecutive commands in [from, to) [N].
fn max_thrust_step(ticks: &[LoopTick], from: u64, to: u64) -> f64 {
    let f: Vec<f64> = ticks[from as usize..to as usize]
        .iter()
        .filter_map(|t| t.step.map(|s| s.command.f_u_n))
        .collect();
    f.windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max)
}

/// A bumpless hand-back moves the thrust by less than this per cycle [N]
/// (the law's own per-cycle motion while advancing is far below it).
const BUMPLESS_N: f64 = 1e5;

#[test]
fn no_fault_no_safe_state_and_the_law_takes_over_at_the_first_answer() {
    let ticks = run(&[], 8000);
    // Tick 0: nothing commanded yet. Tick 1's sample answers command 1,
    // which (one sample of delay) acts from tick 1: the program takes over
    // at 2, holds the thrust while the load observer captures the load
    // (`law.observer.capture_s`), and the law runs from then on.
    let c = cfg();
    let capture = (c.controller.load.capture_s / c.cycle.period_s).round() as usize;
    let started = |t: &LoopTick| t.step.is_some_and(|s| s.record.out.is_some());
    assert!(!started(&ticks[0]) && !started(&ticks[1]));
    assert!(started(&ticks[2]));
    let first_law = ticks.iter().position(law_active).unwrap();
    assert!(
        (2..=2 + capture + 1).contains(&first_law),
        "law from tick {first_law}, capture {capture} ticks"
    );
    assert!(ticks[2..].iter().all(|t| fault_at(t).is_none()));
    assert_thrust_in_range(&ticks);
}

fn data_fault(what: Injected, len: u64) -> (u64, Fault, u64) {
    let ticks = run(&[window(AT, len, what)], AT + len + 2000);
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    let back = back.expect("the law came back");
    assert_thrust_in_range(&ticks);
    let step = max_thrust_step(&ticks, back - 1, back + 1000);
    assert!(step < BUMPLESS_N, "hand-back step {step} N");
    (entry, reason, back)
}

#[test]
fn a_nan_in_x1_enters_at_once_and_recovers_after_the_recovery_count() {
    let (entry, reason, back) = data_fault(Injected::NanX1, 10);
    assert_eq!((entry, reason), (AT, Fault::NonFiniteMeasurement));
    // 10 bad samples, then the 50th good one hands back.
    assert_eq!(back, AT + 10 + RECOVERY - 1);
}

#[test]
fn an_infinite_x2_enters_at_once_and_recovers_after_the_recovery_count() {
    let (entry, reason, back) = data_fault(Injected::InfX2, 3);
    assert_eq!((entry, reason), (AT, Fault::NonFiniteMeasurement));
    assert_eq!(back, AT + 3 + RECOVERY - 1);
}

#[test]
fn a_1m_jump_in_x1_enters_at_once_and_recovers() {
    let (entry, reason, back) = data_fault(Injected::JumpX1 { offset_m: 1.0 }, 1);
    assert_eq!((entry, reason), (AT, Fault::MeasurementJump));
    // The jump back is judged against the last accepted sample, which is
    // before the jump: the first sample after the window is good.
    assert_eq!(back, AT + 1 + RECOVERY - 1);
}

#[test]
fn one_lost_sample_is_tolerated_and_counted_as_one_gap() {
    let ticks = run(&[window(AT, 1, Injected::Lost)], AT + 200);
    assert!(ticks[2..].iter().all(|t| fault_at(t).is_none()));
    let last = ticks.last().unwrap().step.unwrap().record;
    assert_eq!(last.sequence_gaps, 1);
    // The cycle without a sample holds the thrust, it does not step the law.
    let held = ticks[AT as usize].step.unwrap();
    let before = ticks[AT as usize - 1].step.unwrap();
    assert!(!held.record.fresh);
    assert_eq!(held.command.f_u_n, before.command.f_u_n);
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_gap_storm_enters_at_the_20th_gap_and_recovers_50_good_samples_after_the_last() {
    // Every 10th sample lost for 0.5 s: 50 gaps; 20 within 1000 periods trip.
    let inj: Vec<Injection> = (0..50)
        .map(|i| window(AT + 10 * i, 1, Injected::Lost))
        .collect();
    let ticks = run(&inj, AT + 2000);
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    // The 20th gap is the sample lost at AT + 190, seen at AT + 191.
    assert_eq!((entry, reason), (AT + 191, Fault::SequenceGapStorm));
    // Every later gap re-trips; the last is seen at AT + 491, then 50 good.
    assert_eq!(back, Some(AT + 491 + RECOVERY));
    assert_thrust_in_range(&ticks);
}

fn rejected_for(what: Injected, expect: Fault) {
    let len = 5;
    let (entry, reason, back) = data_fault(what, len);
    assert_eq!((entry, reason), (AT, expect));
    // The first new sample after the window is good.
    assert_eq!(back, AT + len + RECOVERY - 1);
}

#[test]
fn out_of_order_samples_are_rejected_then_recovered() {
    rejected_for(Injected::Reordered, Fault::OutOfOrderSample);
}

#[test]
fn duplicated_samples_are_rejected_then_recovered() {
    rejected_for(Injected::Duplicated, Fault::OutOfOrderSample);
}

#[test]
fn samples_from_the_future_are_rejected_then_recovered() {
    rejected_for(
        Injected::FutureStamped {
            ahead_ns: 10_000_000,
        },
        Fault::OutOfOrderSample,
    );
}

#[test]
fn a_schema_99_peer_is_refused_then_recovered() {
    rejected_for(Injected::Schema { version: 99 }, Fault::SchemaMismatch);
    let ticks = run(&[window(AT, 5, Injected::Schema { version: 99 })], AT + 10);
    let r = ticks[AT as usize].step.unwrap().record;
    assert_eq!(r.rejection, Some(shield_program::Rejection::Schema(99)));
}

#[test]
fn a_silent_plant_is_stale_after_8_deadlines_lost_after_50_ms_and_recovers() {
    let len = 100;
    let ticks = run(&[window(AT, len, Injected::Lost)], AT + len + 500);
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    // Last sample at AT - 1; more than 8 deadlines without one at AT + 8.
    assert_eq!(
        (entry, reason),
        (AT + STALE_PERIODS, Fault::StaleMeasurement)
    );
    // No sample for more than 50 ms (the last arrived at AT - 1) at AT + 50.
    let lost_at = ticks[AT as usize..]
        .iter()
        .find(|t| t.step.unwrap().record.link_fault == Some(Fault::PlantLost))
        .unwrap()
        .index;
    assert_eq!(lost_at, AT + LOST_TICKS);
    assert_eq!(back, Some(AT + len + RECOVERY - 1));
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_frozen_timestamp_upstream_is_stale_and_recovers() {
    let len = 40;
    let ticks = run(&[window(AT, len, Injected::Stale)], AT + len + 500);
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    // Samples keep t_valid = D_AT: stale once the previous cycle's time is
    // more than 8 periods past it, at AT + 10.
    assert_eq!(
        (entry, reason),
        (AT + STALE_PERIODS + 2, Fault::StaleMeasurement)
    );
    assert_eq!(back, Some(AT + len + RECOVERY - 1));
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_restarted_plant_is_lost_then_taken_back_bumplessly() {
    let len = 100;
    let ticks = run(&[window(AT, len, Injected::PlantRestart)], AT + len + 2000);
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    assert_eq!(
        (entry, reason),
        (AT + STALE_PERIODS, Fault::StaleMeasurement)
    );
    // It comes back at AT + len as a fresh plant end (docs/ADAPTER.md §8:
    // its safe thrust, not in its safe behaviour, its timeout running from
    // its return), so its first sample is already a good one for the program.
    assert_eq!(back, Some(AT + len + RECOVERY - 1));
    let s = ticks[(AT + len) as usize].step.unwrap().record;
    assert_eq!(
        s.measurement.seq, 1,
        "a restarted plant starts its sequence anew"
    );
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_short_controller_stall_is_not_a_stale_plant() {
    // 30 ms without a cycle: the plant holds the thrust (its command timeout
    // is 50 ms), the next cycle gets the newest sample and carries on.
    let ticks = run(&[window(AT, 30, Injected::ControllerStall)], AT + 1000);
    assert!(
        ticks[AT as usize..(AT + 30) as usize]
            .iter()
            .all(|t| t.step.is_none())
    );
    assert!(ticks[2..].iter().all(|t| fault_at(t).is_none()));
    let r = ticks[(AT + 30) as usize].step.unwrap().record;
    assert!(r.fresh);
    assert!((r.dt - 0.031).abs() < 1e-12, "dt spans the stall: {}", r.dt);
    assert_eq!(r.timing.skipped, 30);
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_long_controller_stall_lets_the_plant_time_out_and_the_program_takes_it_back() {
    // 80 ms without a cycle: the plant applies its own safe thrust after
    // its 50 ms command timeout; the program sees a lost plant and takes it
    // back once its commands are applied again.
    let len = 80;
    let ticks = run(
        &[window(AT, len, Injected::ControllerStall)],
        AT + len + 1000,
    );
    let (entry, reason, back) = entry_and_recovery(&ticks, AT);
    assert_eq!((entry, reason), (AT + len, Fault::PlantLost));
    // Our command of AT + len acts from AT + len + 1; the sample made there
    // still shows the safe behaviour, the next is good.
    assert_eq!(back, Some(AT + len + 2 + RECOVERY - 1));
    assert_thrust_in_range(&ticks);
}

fn request(action: OperatorAction, id: u64) -> OperatorRequest {
    OperatorRequest {
        request_id: id,
        action: action.as_u32(),
        schema_version: SCHEMA_VERSION,
        ..OperatorRequest::default()
    }
}

#[test]
fn a_hold_takes_effect_in_the_next_cycle_even_without_a_new_sample() {
    // The plant is silent from AT on; HOLD arrives at AT + 1, before the
    // link is stale: the very cycle that receives it is in the safe state.
    let ticks = run_with(&[window(AT, 20, Injected::Lost)], AT + 30, |k| {
        if k == AT + 1 {
            vec![request(OperatorAction::Hold, 7)]
        } else {
            Vec::new()
        }
    });
    let s = ticks[(AT + 1) as usize].step.unwrap();
    assert!(!s.record.fresh);
    assert_eq!(s.responses.as_slice()[0].code, ResponseCode::Ok.as_u32());
    assert_eq!(s.record.out.unwrap().fault, Some(Fault::OperatorHold));
    assert_eq!(
        s.record.mode,
        shield_protocol::CommandMode::SafeHold,
        "the command sent in that cycle says so"
    );
}

#[test]
fn a_stop_takes_effect_in_the_next_cycle_even_without_a_new_sample() {
    let c = cfg();
    let mut cl = closed_loop(&c, &[window(AT, 20, Injected::Lost)]);
    for _ in 0..=AT {
        cl.tick(&[], false);
    }
    let t = cl.tick(&[], true);
    let s = t.step.unwrap();
    assert!(!s.record.fresh);
    assert_eq!(s.record.out.unwrap().fault, Some(Fault::Shutdown));
    assert_eq!(s.record.mode, shield_protocol::CommandMode::Stopping);
}

#[test]
fn the_overrun_budget_is_not_lost_when_a_link_fault_happens_in_the_same_cycle() {
    let c = cfg();
    let budget = u64::from(c.watchdog.overrun_budget);
    let mut cl = closed_loop(&c, &[window(AT, 100, Injected::Lost)]);
    for _ in 0..AT + STALE_PERIODS {
        cl.tick(&[], false);
    }
    // The budget is exceeded right before the cycle that finds the link stale.
    for i in 0..budget {
        cl.program.note_overrun(AT + i % STALE_PERIODS);
    }
    let t = cl.tick(&[], false);
    let r = t.step.unwrap().record;
    assert_eq!(r.link_fault, Some(Fault::StaleMeasurement));
    let il = cl.program.controller().interlock();
    assert!(il.is_latched(), "the overrun budget latches");
    assert_eq!(il.reason(), Some(Fault::OverrunBudget));
    // It stays after the link recovers: only an acknowledge clears it.
    for _ in 0..300 {
        cl.tick(&[], false);
    }
    assert!(cl.program.controller().interlock().is_latched());
}

fn faults_at(t: &LoopTick) -> shield_control::FaultSet {
    t.step
        .and_then(|s| s.record.out)
        .map(|o| o.faults)
        .unwrap_or_default()
}

#[test]
fn a_sensor_frozen_bit_for_bit_latches_until_acknowledged() {
    // Both readings repeat bit for bit while x2 says the machine moves: the
    // fifth repeat (`interlock::FROZEN_REPEATS`) is a frozen sensor, which
    // latches; it is acknowledged at AT + 100, after the sensor is back.
    let ack = AT + 100;
    let ticks = run_with(&[window(AT, 50, Injected::FrozenBoth)], AT + 400, |k| {
        if k == ack {
            vec![request(OperatorAction::Acknowledge, 3)]
        } else {
            Vec::new()
        }
    });
    let (entry, reason, back) = entry_and_recovery(&ticks, AT - 10);
    let repeats = u64::from(shield_control::interlock::FROZEN_REPEATS);
    assert_eq!(
        (entry, reason),
        (AT + repeats, Fault::InconsistentMeasurement)
    );
    assert!(
        ticks[(AT + 50) as usize..ack as usize]
            .iter()
            .all(|t| faults_at(t).contains(Fault::InconsistentMeasurement)),
        "latched: good data alone does not clear it"
    );
    // The acknowledge is the first of the recovery count's good samples.
    assert_eq!(back, Some(ack + RECOVERY - 1));
    assert_thrust_in_range(&ticks);
}

#[test]
fn a_frozen_displacement_with_a_live_velocity_is_caught_by_the_kinematic_residual() {
    // x1 stops changing while x2 still reads the advance (a stuck stroke
    // sensor): no bit-identical repeat, so only the residual between the
    // change of x1 and the integral of x2 can see it. At 1 mm/s it grows by
    // 1 um per ms against `safety.consistency_limit_m` = 0.5 mm with a 2 s
    // forgetting time: 2000 ln(1 / (1 - 0.25)) = 575.4 ms.
    let c = cfg();
    assert_eq!(c.controller.limits.consistency_limit_m, 5e-4);
    assert_eq!(c.controller.limits.consistency_tau_s, 2.0);
    let ticks = run(&[window(AT, 2000, Injected::FrozenX1)], AT + 2000);
    let caught = ticks[AT as usize..]
        .iter()
        .find(|t| faults_at(t).contains(Fault::InconsistentMeasurement))
        .map(|t| t.index - AT)
        .expect("the frozen displacement is caught");
    // The law sees the machine fall behind and pushes: the true speed rises
    // above 1 mm/s and the residual grows faster than at constant speed, so
    // 576 ms is the latest the residual may take.
    let mean_x2 = ticks[AT as usize..(AT + caught) as usize]
        .iter()
        .map(|t| t.plant.x2)
        .sum::<f64>()
        / caught as f64;
    let at_constant_speed = 2000.0 * (1.0f64 / (1.0 - 5e-4 / (2.0 * mean_x2))).ln();
    eprintln!(
        "caught after {caught} ms, mean true x2 {mean_x2:.4e} m/s, constant-speed prediction {at_constant_speed:.1} ms"
    );
    assert!(mean_x2 > 1e-3, "the law pushed the machine: {mean_x2}");
    assert!(
        caught <= 576 && (caught as f64 - at_constant_speed).abs() < 20.0,
        "caught {caught} ms after the freeze, predicted {at_constant_speed:.1} ms at the mean speed"
    );
    // Whatever else the frozen reading made the law do, the output stayed
    // in range and the sensor fault latched.
    assert!(faults_at(ticks.last().unwrap()).contains(Fault::InconsistentMeasurement));
    assert_thrust_in_range(&ticks);
}

/// A plant that answers only every `every`-th cycle for `len` ticks from AT
/// (the rest of its samples lost): each gap stays under the stale limit,
/// so no link fault is reported, and the law must ride it out on sparse
/// samples at their own times of validity.
fn sparse(every: u64, len: u64) -> Vec<Injection> {
    (AT..AT + len)
        .filter(|k| !(k - AT).is_multiple_of(every))
        .map(|k| window(k, 1, Injected::Lost))
        .collect()
}

#[test]
fn a_trickle_of_samples_under_the_stale_limit_is_ridden_out_without_a_trip() {
    // Seen on the stack under load: an emulator answering every 6-7 cycles
    // for 0.4 s. The gap storm counter (20 gaps in 1000 cycles) trips
    // first; whatever trips, the law itself must not leave its barrier.
    for every in [2, 4, 6, 7, 8] {
        let ticks = run(&sparse(every, 400), AT + 3000);
        assert_thrust_in_range(&ticks);
        let law_faults = ticks
            .iter()
            .filter(|t| {
                let f = faults_at(t);
                f.contains(Fault::BarrierEscape) || f.contains(Fault::NonFiniteLawOutput)
            })
            .count();
        assert_eq!(law_faults, 0, "every {every}: the law left its barrier");
        let last = ticks.last().unwrap();
        assert!(law_active(last), "every {every}: the law is back");
        let max_e1 = ticks[(AT + 1500) as usize..]
            .iter()
            .filter_map(|t| {
                t.step
                    .and_then(|s| s.record.out)
                    .map(|o| (t.plant.x1 - o.x1d).abs())
            })
            .fold(0.0, f64::max);
        assert!(
            max_e1 < 1e-6,
            "every {every}: |e1| {max_e1:.3e} m after recovery"
        );
    }
}

#[test]
fn a_controller_stall_against_a_lockstep_plant_is_not_a_stale_plant() {
    // A lockstep plant answers commands: while the controller's own thread
    // stalls for 13 deadlines nothing is sent, so nothing new arrives, and
    // the first cycle after the stall finds no new sample either. Counted
    // in deadline indices that was "stale" (more than 8 deadlines since the
    // last sample), a safe state caused by the controller itself.
    let c = cfg();
    let mut cl = closed_loop(&c, &[]);
    for _ in 0..AT {
        cl.tick(&[], false);
    }
    let period = cl.link.config().period_ns;
    let stall = 13;
    let step_at = |cl: &mut ClosedLoop, k: u64, elapsed: u64, fresh: bool| {
        cl.link.advance_to(k);
        let m = cl.link.receive(k);
        let d = cl.link.deadline_ns(k);
        let tick = shield_program::Tick {
            index: k,
            deadline_ns: d,
            now_ns: d,
            elapsed_ns: elapsed * period,
        };
        let out = cl.program.step(&tick, m.filter(|_| fresh), &[], false);
        cl.link.send(k, &out.command);
        out
    };
    // The first cycle after the stall: no answer yet.
    let after = step_at(&mut cl, AT + stall, stall + 1, false);
    assert_eq!(after.record.link_fault, None, "{:?}", after.record);
    assert_eq!(after.record.out.unwrap().fault, None);
    // The next one gets the plant's answer and carries on.
    let next = step_at(&mut cl, AT + stall + 1, 1, true);
    assert!(next.record.fresh);
    assert_eq!(next.record.out.unwrap().fault, None);
    assert!(next.record.out.unwrap().law_active);
}

/// A jitter of constant wake-ups `latency_ns` late (a stall every cycle of
/// exactly that length) and nothing else.
fn constant_wake(latency_ns: f64) -> shield_program::TimingJitter {
    shield_program::TimingJitter {
        wake_median_ns: 0.0,
        wake_p99_ns: latency_ns,
        stall_probability: 1.0,
        stall_max_ns: latency_ns,
        late_probability: 0.0,
        late_max_ticks: 1,
        seed: 1,
    }
}

fn jittered_loop(c: &Config, delay: u32, jitter: shield_program::TimingJitter) -> ClosedLoop {
    let pc = program_config(c, c.cycle.period_s);
    let mut lc = loopback_config(c, c.cycle.period_s, delay);
    lc.jitter = Some(jitter);
    ClosedLoop::new(
        ControllerProgram::new(pc, lc.t0_ns),
        LoopbackLink::new(lc, &[]),
    )
}

/// Wake-ups past a period skip deadlines exactly as the run loop's
/// `Schedule` does: the newest deadline passed runs, at its wake time, with
/// dt over the skipped ones; the latency is against the deadline slept for.
#[test]
fn late_wake_ups_skip_deadlines_as_the_run_loop_does() {
    let c = cfg();
    // 2.5 periods late every time: every third deadline runs.
    let mut cl = jittered_loop(&c, 1, constant_wake(2.5e6));
    let period = cl.link.config().period_ns;
    let mut schedule = shield_rt::Schedule::new(cl.link.config().t0_ns, period).unwrap();
    let mut executed = 0;
    for _ in 0..3000 {
        let lt = cl.tick(&[], false);
        let Some(step) = lt.step else { continue };
        let r = step.record;
        let due = schedule.next_deadline();
        let woke = due + r.timing.wake_latency_ns;
        let t = schedule.on_wake(woke);
        assert_eq!(t.index, lt.index, "the deadline the run loop would run");
        assert_eq!(t.elapsed_ns as f64 * 1e-9, r.dt);
        assert!(schedule.on_done(woke).next_deadline_ns > woke);
        assert!((2_499_000..=2_500_000).contains(&r.timing.wake_latency_ns));
        executed += 1;
    }
    assert_eq!(executed, 1000);
    assert_eq!(cl.skipped(), 2000);
    assert_eq!(schedule.skipped(), 2000);
    // Held by the law all along: a 3 ms sampling period, no fault.
    assert_eq!(cl.program.controller().interlock().entries(), 0);
}

/// A command is never applied before it is sent: without a command delay,
/// a cycle that wakes 0.4 periods late leaves the thrust before it acting
/// for those 0.4 periods (the plant differs from an on-time run), and with
/// one sample of delay the latency inside a period changes nothing.
#[test]
fn a_command_acts_no_earlier_than_its_late_wake_up() {
    let c = cfg();
    let run = |delay: u32, jitter: Option<shield_program::TimingJitter>| {
        let pc = program_config(&c, c.cycle.period_s);
        let mut lc = loopback_config(&c, c.cycle.period_s, delay);
        lc.jitter = jitter;
        let mut cl = ClosedLoop::new(
            ControllerProgram::new(pc, lc.t0_ns),
            LoopbackLink::new(lc, &[]),
        );
        let mut x1 = Vec::new();
        for _ in 0..2000 {
            x1.push(cl.tick(&[], false).plant.x1.to_bits());
        }
        (x1, cl.skipped())
    };
    let late = Some(constant_wake(4e5));
    let (on_time0, _) = run(0, None);
    let (late0, skipped0) = run(0, late);
    assert_eq!(skipped0, 0);
    assert_ne!(on_time0, late0, "the held thrust acted for 0.4 ms");
    let (on_time1, _) = run(1, None);
    let (late1, skipped1) = run(1, late);
    assert_eq!(skipped1, 0);
    assert_eq!(on_time1, late1, "due a period later: sent in time");
}

/// Late samples of the jitter hold the samples behind them (the link is
/// FIFO): no sample is ever rejected as out of order, and the law holds
/// the output over them.
#[test]
fn late_samples_of_the_jitter_arrive_in_order_and_are_held_over() {
    let c = cfg();
    let jitter = shield_program::TimingJitter {
        wake_median_ns: 0.0,
        wake_p99_ns: 0.0,
        stall_probability: 0.0,
        stall_max_ns: 0.0,
        late_probability: 0.01,
        late_max_ticks: 3,
        seed: 4,
    };
    let mut cl = jittered_loop(&c, 1, jitter);
    let mut not_fresh = 0;
    for _ in 0..(2 * AT) {
        let lt = cl.tick(&[], false);
        let r = lt.step.unwrap().record;
        if lt.index > 100 && !r.fresh {
            not_fresh += 1;
        }
    }
    assert!(not_fresh > 100, "{not_fresh}");
    assert_eq!(cl.program.link().rejected(), 0);
    assert_eq!(cl.program.controller().interlock().entries(), 0);
}

#[test]
fn the_safe_ramp_moves_at_its_rate_per_command_across_a_gap_in_the_samples() {
    // The ramp limits the thrust the actuator is sent, command by command:
    // 1e6 N/s is 1e3 N per 1 ms cycle whatever the samples do. A plant
    // silent for 15 ms during the stopping ramp makes the first sample after
    // it 16 ms younger than the last one used; the ramp once took that
    // sample interval as its time step and moved 16e3 N in one cycle.
    let mut c = cfg();
    c.controller.interlock.action = shield_control::SafeAction::Ramp {
        target_n: 1e6,
        rate_n_per_s: 1e6,
    };
    let gap = window(AT + 200, 15, Injected::Lost);
    let mut cl = closed_loop(&c, &[gap]);
    let ticks: Vec<LoopTick> = (0..AT + 600).map(|k| cl.tick(&[], k >= AT)).collect();
    assert_thrust_in_range(&ticks);
    let step = max_thrust_step(&ticks, AT + 1, AT + 600);
    let f = |k: u64| ticks[k as usize].step.unwrap().command.f_u_n;
    assert!(
        f(AT + 599) < f(AT) - 5e5,
        "the ramp runs: {} -> {}",
        f(AT),
        f(AT + 599)
    );
    assert!(
        step <= 1e3 * (1.0 + 1e-9),
        "thrust step {step} N in one 1 ms cycle of the safe ramp"
    );
}

/// An operator HOLD through the whole program on the embedded profile, with either
/// configured fault action: the machine stops (the thrust ramps at
/// `safety.stop_rate_n_per_s` to the standstill thrust, not to the fault action's
/// target), stands still, the commands say "safe hold" throughout, and RESUME brings
/// the law back bumplessly and the advance back to its setpoint.
fn hold_stops_and_resume_restarts(c: &Config, what: &str) {
    const HOLD_FOR: u64 = 20_000;
    let resume_at = AT + HOLD_FOR;
    let n = resume_at + 15_000;
    let mut cl = closed_loop(c, &[]);
    let ticks: Vec<LoopTick> = (0..n)
        .map(|k| {
            let r = if k == AT {
                vec![request(OperatorAction::Hold, 1)]
            } else if k == resume_at {
                vec![request(OperatorAction::Resume, 2)]
            } else {
                Vec::new()
            };
            cl.tick(&r, false)
        })
        .collect();
    assert_thrust_in_range(&ticks);
    let v = |k: u64| ticks[k as usize].plant.x2;
    let x = |k: u64| ticks[k as usize].plant.x1;
    let step = |k: u64| ticks[k as usize].step.unwrap();
    let v_set = c.controller.reference.velocity_mps;
    assert!(
        (v(AT) - v_set).abs() < 0.05 * v_set,
        "{what}: advancing before HOLD: {} m/s",
        v(AT)
    );
    for k in AT..resume_at {
        let s = step(k);
        assert_eq!(
            s.record.out.unwrap().fault,
            Some(Fault::OperatorHold),
            "{what}: tick {k}"
        );
        assert_eq!(
            s.record.mode,
            shield_protocol::CommandMode::SafeHold,
            "{what}: tick {k}: an operator HOLD is a hold whatever safety.action is"
        );
    }
    // The stop ramps at the stop rate, never faster.
    let rate = c.controller.interlock.stop_rate_n_per_s * c.cycle.period_s;
    let worst = max_thrust_step(&ticks, AT, resume_at);
    assert!(worst <= rate * (1.0 + 1e-9), "{what}: {worst} N per cycle");
    // Stopped within 10 s of HOLD, and standing for the rest of it.
    let stand = AT + 10_000;
    let creep = x(resume_at) - x(stand);
    assert!(
        (stand..resume_at).all(|k| v(k).abs() < 1e-5),
        "{what}: still moving 10 s after HOLD: max |v| {} m/s",
        (stand..resume_at).map(|k| v(k).abs()).fold(0.0, f64::max)
    );
    assert!(creep.abs() < 1e-4, "{what}: crept {creep} m while held");
    let travel = x(resume_at) - x(AT);
    assert!(
        travel > 0.0 && travel < 5e-3,
        "{what}: travelled {travel} m after HOLD"
    );
    // RESUME: the law back after the recovery count, the hand-over bumpless, the
    // advance back at its setpoint.
    let back = (resume_at..n).find(|&k| law_active(&ticks[k as usize]));
    let back = back.unwrap_or_else(|| panic!("{what}: no law after RESUME"));
    assert!(
        back <= resume_at + RECOVERY + 1,
        "{what}: law back at {back}"
    );
    let hand_over = max_thrust_step(&ticks, back - 1, back + 1);
    assert!(
        hand_over < BUMPLESS_N,
        "{what}: hand-over step {hand_over} N"
    );
    let tail = (n - 2000..n).map(v).sum::<f64>() / 2000.0;
    assert!(
        (tail - v_set).abs() < 0.05 * v_set,
        "{what}: speed {tail} m/s 15 s after RESUME, setpoint {v_set}"
    );
}

#[test]
fn an_operator_hold_stops_the_machine_and_resume_restarts_it() {
    let c = cfg();
    assert!(matches!(
        c.controller.interlock.action,
        shield_control::SafeAction::Hold { .. }
    ));
    hold_stops_and_resume_restarts(&c, "safety.action = hold");
    let mut c = cfg();
    c.controller.interlock.action = shield_control::SafeAction::Ramp {
        target_n: 1e6,
        rate_n_per_s: 1e6,
    };
    hold_stops_and_resume_restarts(&c, "safety.action = ramp to 1 MN");
}
