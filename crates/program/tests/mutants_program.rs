//! Decisions of `ControllerProgram::step` checked value by value where the
//! property test (`properties.rs`) checks invariants: the controller time of
//! a cycle and of the sample the law runs on, and what every operator answer
//! carries. The program runs in closed loop with the loopback plant (the
//! paper's shield advancing at 1 mm/s when the program starts).

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use shield_control::{ControllerConfig, LawKind};
use shield_plant::{LoadProfile, PlantParams, PlantState};
use shield_program::{
    ClosedLoop, ControllerProgram, LinkLimits, LoopbackConfig, LoopbackLink,
    MAX_REQUESTS_PER_CYCLE, PlantStart, ProgramConfig, SensorConfig, Tick,
};
use shield_protocol::{
    OperatorAction, OperatorRequest, OperatorResponse, PlantMeasurement, ResponseCode,
    SCHEMA_VERSION, measurement_status,
};

const P: u64 = 1_000_000;
const T0: u64 = 1_000_000_000;
const V: f64 = 1e-3;
const V_MAX: f64 = 5e-3;
const LOAD: f64 = 7.77e6;

fn closed_loop() -> ClosedLoop {
    let params = PlantParams {
        earth_pressure_n: LOAD,
        ..PlantParams::PAPER
    };
    let f_u0_n = params.steady_thrust(V);
    let controller = ControllerConfig {
        f_u0_n,
        ..ControllerConfig::example(LawKind::Backstepping)
    };
    let pc = ProgramConfig {
        controller,
        limits: LinkLimits {
            stale_periods: 8,
            stale_ns: 8 * P,
            lost_ns: 50 * P,
            future_tolerance_ns: P,
            gap_storm_gaps: 20,
            gap_storm_window: 1000,
        },
        period_ns: P,
        velocity_max_mps: V_MAX,
        overrun_budget: 10,
        overrun_window: 100,
    };
    let lc = LoopbackConfig {
        params,
        load: LoadProfile::constant(LOAD),
        initial: PlantState {
            x1: 0.0,
            x2: V,
            z: params.g(V) / params.sigma0_n_per_m,
        },
        start: PlantStart::HandedOver { f_u_n: f_u0_n },
        p_max_n: 1.28e7,
        t0_ns: T0,
        period_ns: P,
        max_substep_s: 2.5e-4,
        command_delay_samples: 1,
        measurement_delay_samples: 0,
        command_timeout_ns: 50 * P,
        safe_thrust_n: 8.5e6,
        sensors: SensorConfig::default(),
        jitter: None,
    };
    ClosedLoop::new(ControllerProgram::new(pc, T0), LoopbackLink::new(lc, &[]))
}

/// The cycle's controller time is its deadline since t0, its dt the
/// elapsed time; the law runs on the sample's time of validity, so the
/// reference it is compared with advances 1 mm/s x 1 ms per cycle.
#[test]
fn controller_time_is_the_deadline_and_the_law_runs_at_the_samples_time() {
    let mut cl = closed_loop();
    let mut prev_x1d = None;
    let mut ran = 0;
    for _ in 0..300 {
        let lt = cl.tick(&[], false);
        let (tick, _) = lt.input.unwrap();
        let rec = lt.step.unwrap().record;
        let t = (tick.deadline_ns - T0) as f64 * 1e-9;
        assert!((rec.t - t).abs() <= 1e-12, "t {} vs {t}", rec.t);
        assert!((rec.dt - tick.elapsed_ns as f64 * 1e-9).abs() <= 1e-15);
        let Some(out) = rec.out else {
            assert_eq!(rec.t_law, rec.t, "before the take-over");
            assert!(!cl.program.ran_on_good_sample());
            continue;
        };
        assert_eq!(cl.program.ran_on_good_sample(), ran > 0 || rec.fresh);
        if rec.fresh {
            let t_valid = (rec.measurement.t_valid_ns - T0) as f64 * 1e-9;
            assert!(
                (rec.t_law - t_valid).abs() <= 1e-12,
                "t_law {} vs {t_valid}",
                rec.t_law
            );
            assert!(rec.t_law <= rec.t);
        }
        assert!(out.law_active && out.fault.is_none(), "{:?}", out.fault);
        if let Some(p) = prev_x1d {
            let dx: f64 = out.x1d - p;
            assert!(
                (dx - V * 1e-3).abs() < 1e-3 * V * 1e-3,
                "x1d advanced {dx} m"
            );
        }
        prev_x1d = Some(out.x1d);
        ran += 1;
    }
    assert!(ran > 290, "the law ran {ran} cycles");
}

fn request(id: u64, action: u32, value_mps: f64) -> OperatorRequest {
    OperatorRequest {
        request_id: id,
        action,
        value_mps,
        ..OperatorRequest::default()
    }
}

fn answer(cl: &mut ClosedLoop, r: OperatorRequest) -> (OperatorResponse, f64) {
    let step = cl.tick(&[r], false).step.unwrap();
    assert_eq!(step.responses.as_slice().len(), 1);
    (step.responses.as_slice()[0], step.record.v_set_mps)
}

/// Every answer echoes its request, says accepted exactly when its code is
/// ok, and carries a value in effect only when it set one (NaN otherwise,
/// never 0 m/s, which would read as a stop).
#[test]
fn every_answer_carries_its_id_code_and_only_a_value_it_set() {
    let mut cl = closed_loop();
    for _ in 0..20 {
        cl.tick(&[], false);
    }
    let set = OperatorAction::SetVelocity.as_u32();
    let cases = [
        (request(11, set, 2e-3), ResponseCode::Ok, Some(2e-3)),
        (request(12, set, V_MAX), ResponseCode::Ok, Some(V_MAX)),
        (
            request(13, set, V_MAX * (1.0 + 1e-12)),
            ResponseCode::OutOfRange,
            None,
        ),
        (request(14, set, -1e-6), ResponseCode::OutOfRange, None),
        (request(15, set, f64::NAN), ResponseCode::NotFinite, None),
        (
            request(16, set, f64::INFINITY),
            ResponseCode::NotFinite,
            None,
        ),
        (request(17, 99, 1e-3), ResponseCode::UnknownAction, None),
        (
            OperatorRequest {
                schema_version: SCHEMA_VERSION + 1,
                ..request(18, set, 1e-3)
            },
            ResponseCode::SchemaMismatch,
            None,
        ),
        (
            request(19, OperatorAction::Resume.as_u32(), 0.0),
            ResponseCode::CauseStillPresent,
            None,
        ),
        (
            request(20, OperatorAction::Acknowledge.as_u32(), 0.0),
            ResponseCode::Ok,
            None,
        ),
        (
            request(21, OperatorAction::Hold.as_u32(), 0.0),
            ResponseCode::Ok,
            None,
        ),
        (
            request(22, OperatorAction::Resume.as_u32(), 0.0),
            ResponseCode::Ok,
            None,
        ),
    ];
    let mut setpoint = V;
    for (r, code, value) in cases {
        let (resp, v_set) = answer(&mut cl, r);
        assert_eq!(resp.request_id, r.request_id);
        assert_eq!(resp.code, code.as_u32(), "request {}", r.request_id);
        assert_eq!(
            resp.accepted,
            u32::from(code == ResponseCode::Ok),
            "request {}",
            r.request_id
        );
        match value {
            Some(v) => {
                assert_eq!(resp.applied_value_mps, v);
                setpoint = v;
            }
            None => assert!(
                resp.applied_value_mps.is_nan(),
                "request {}: {}",
                r.request_id,
                resp.applied_value_mps
            ),
        }
        assert_eq!(
            v_set, setpoint,
            "request {}: the setpoint in effect",
            r.request_id
        );
    }
    // At most MAX_REQUESTS_PER_CYCLE answers a cycle.
    let many: Vec<_> = (0..MAX_REQUESTS_PER_CYCLE as u64 + 3)
        .map(|i| request(100 + i, set, 1e-3))
        .collect();
    let step = cl.tick(&many, false).step.unwrap();
    let ids: Vec<u64> = step
        .responses
        .as_slice()
        .iter()
        .map(|r| r.request_id)
        .collect();
    let want: Vec<u64> = (0..MAX_REQUESTS_PER_CYCLE as u64)
        .map(|i| 100 + i)
        .collect();
    assert_eq!(ids, want);
}

/// The program alone, driven by hand with made-up samples.
fn program() -> ControllerProgram {
    let controller = ControllerConfig::example(LawKind::Backstepping);
    ControllerProgram::new(
        ProgramConfig {
            controller,
            limits: LinkLimits {
                stale_periods: 8,
                stale_ns: 8 * P,
                lost_ns: 50 * P,
                future_tolerance_ns: P,
                gap_storm_gaps: 20,
                gap_storm_window: 1000,
            },
            period_ns: P,
            velocity_max_mps: V_MAX,
            overrun_budget: 10,
            overrun_window: 100,
        },
        T0,
    )
}

fn tick(k: u64, elapsed: u64) -> Tick {
    Tick {
        index: k,
        deadline_ns: T0 + k * P,
        now_ns: T0 + k * P,
        elapsed_ns: elapsed,
    }
}

/// Before the take-over the program commands what the actuator reports it
/// applies when that is a thrust (finite, > 0; clamped to the range), and
/// otherwise the start thrust: a report of 0 N or a negative one is not a
/// thrust to hold (clamped, it would drop the machine to f_min).
#[test]
fn before_the_take_over_the_command_is_the_applied_thrust_or_the_start_thrust() {
    let f_u0 = ControllerConfig::example(LawKind::Backstepping).f_u0_n;
    for (applied, want) in [
        (9e6, 9e6),
        (2e7, 1.28e7),
        (0.0, f_u0),
        (-5.0, f_u0),
        (f64::NAN, f_u0),
        (f64::INFINITY, f_u0),
    ] {
        let mut p = program();
        for k in 1..4u64 {
            let m = PlantMeasurement {
                seq: k,
                t_valid_ns: T0 + k * P,
                // Not an answer to a command: no take-over.
                cmd_seq_applied: 0,
                f_u_applied_n: applied,
                status: measurement_status::SENSOR_OK,
                ..PlantMeasurement::default()
            };
            let out = p.step(&tick(k, P), Some(m), &[], false);
            assert!(!p.started() && !p.ran_on_good_sample());
            assert_eq!(out.command.f_u_n, want, "applied {applied}");
        }
    }
}

/// The link is supervised in executed cycles: a plant that stops
/// publishing is stale after `stale_periods` (8) cycles without a new
/// sample, long before it is lost (50 ms); and deadlines the controller
/// itself skipped do not make the plant's sequence jumps a gap storm.
#[test]
fn staleness_counts_executed_cycles_and_own_skips_are_not_gaps() {
    let mut p = program();
    let mut seq = 0;
    let mut sample = |k: u64| {
        seq += 1;
        PlantMeasurement {
            seq,
            t_valid_ns: T0 + k * P,
            cmd_seq_applied: seq,
            x1_m: V * (k as f64) * 1e-3,
            x2_mps: V,
            f_u_applied_n: 7.77e6,
            status: measurement_status::SENSOR_OK,
            ..PlantMeasurement::default()
        }
    };
    for k in 1..20u64 {
        let r = p.step(&tick(k, P), Some(sample(k)), &[], false).record;
        assert!(r.link_fault.is_none(), "cycle {k}: {:?}", r.link_fault);
    }
    let mut first_stale = None;
    for k in 20..40u64 {
        let r = p.step(&tick(k, P), None, &[], false).record;
        if r.link_fault.is_some() && first_stale.is_none() {
            first_stale = Some((k, r.link_fault));
        }
    }
    assert_eq!(
        first_stale,
        Some((20 + 8, Some(shield_control::Fault::StaleMeasurement)))
    );
}

/// Sequence jumps: when the controller itself ran late (two deadlines per
/// cycle) the plant's samples in between are not lost ones; when it ran on
/// time, a jump is samples the link lost, and 20 of them in the window are a
/// gap storm.
#[test]
fn sequence_jumps_are_a_storm_only_when_the_controller_was_on_time() {
    for (own_skip, storm_at) in [(true, None), (false, Some(20))] {
        let mut p = program();
        let mut first = None;
        for i in 1..=40u64 {
            // The plant publishes at every deadline; one in two reaches us.
            let k = 2 * i;
            let m = PlantMeasurement {
                seq: k,
                // Sampled half a period before the deadline it arrives at.
                t_valid_ns: T0 + k * P - P / 2,
                // The answer to the previous cycle's command.
                cmd_seq_applied: i - 1,
                x1_m: V * (k as f64) * 1e-3,
                x2_mps: V,
                f_u_applied_n: 7.77e6,
                status: measurement_status::SENSOR_OK,
                ..PlantMeasurement::default()
            };
            let (index, elapsed) = if own_skip { (k, 2 * P) } else { (i, P) };
            let t = Tick {
                index,
                deadline_ns: T0 + k * P,
                now_ns: T0 + k * P,
                elapsed_ns: elapsed,
            };
            let r = p.step(&t, Some(m), &[], false).record;
            if r.link_fault == Some(shield_control::Fault::SequenceGapStorm) && first.is_none() {
                first = Some(i);
            }
            if i > 1 {
                assert_eq!(r.sequence_gaps, i - 1, "one sample missed per cycle");
            }
            // The law runs at the sample's time of validity, except on a
            // cycle with a link fault, which runs at the deadline.
            if r.out.is_some() {
                let t_valid = (m.t_valid_ns - T0) as f64 * 1e-9;
                let want = if r.link_fault.is_some() { r.t } else { t_valid };
                assert!(
                    (r.t_law - want).abs() < 1e-12,
                    "cycle {i}: t_law {} t {}",
                    r.t_law,
                    r.t
                );
            }
        }
        assert_eq!(first, storm_at.map(|n: u64| n + 1), "own skips: {own_skip}");
        assert!(p.started());
    }
}

/// The take-over: on the first sample that answers a command this program
/// sent (the newest one included), from a plant that follows commands; not
/// on an answer to a command never sent, nor from a plant in its own safe
/// behaviour. The record carries the wake-up latency of the cycle.
#[test]
fn the_take_over_needs_an_answer_to_a_sent_command_from_a_following_plant() {
    let sample = |k: u64, answers: u64, status: u32| PlantMeasurement {
        seq: k,
        t_valid_ns: T0 + k * P,
        cmd_seq_applied: answers,
        x1_m: 0.0,
        x2_mps: 0.0,
        f_u_applied_n: 7.77e6,
        status,
        ..PlantMeasurement::default()
    };
    let ok = measurement_status::SENSOR_OK;
    let safe = ok | measurement_status::SAFE_BEHAVIOUR;
    for (answers, status, takes_over) in [
        (1, ok, true),    // the newest command sent (cycle 1 sent command 1)
        (2, ok, false),   // never sent
        (0, ok, false),   // none
        (1, safe, false), // the plant applies its own safe thrust
    ] {
        let mut p = program();
        let late = 123_000;
        let first = p.step(
            &Tick {
                now_ns: T0 + P + late,
                ..tick(1, P)
            },
            None,
            &[],
            false,
        );
        assert_eq!(first.command.seq, 1);
        assert_eq!(first.record.timing.wake_latency_ns, late);
        p.step(&tick(2, P), Some(sample(2, answers, status)), &[], false);
        assert_eq!(
            p.started(),
            takes_over,
            "answers {answers}, status {status:#x}"
        );
    }
    // The law starts bumplessly from the thrust the plant reports, or from
    // the start thrust when the report is not a thrust.
    let f_u0 = ControllerConfig::example(LawKind::Backstepping).f_u0_n;
    for (applied, want) in [(9e6, 9e6), (0.0, f_u0), (-1.0, f_u0), (f64::NAN, f_u0)] {
        let mut p = program();
        p.step(&tick(1, P), None, &[], false);
        let out = p.step(
            &tick(2, P),
            Some(PlantMeasurement {
                f_u_applied_n: applied,
                // Sampled half a period before the deadline.
                t_valid_ns: T0 + 2 * P - P / 2,
                x1_m: 0.25,
                ..sample(2, 1, ok)
            }),
            &[],
            false,
        );
        assert!(p.started());
        assert_eq!(out.command.f_u_n, want, "applied {applied}");
        // The reference starts where the machine was at that time.
        let o = out.record.out.unwrap();
        assert!(o.signals.eta1.abs() < 1e-12, "eta1 {}", o.signals.eta1);
        assert_eq!(out.record.t_law, (2 * P - P / 2) as f64 * 1e-9);
    }
}

/// With the `truth` friction source the law uses the emulator's bristle
/// state when the sample marks it valid, and the observer's otherwise.
#[test]
fn the_truth_friction_state_is_used_only_when_marked_valid() {
    use shield_control::FrictionSource;
    for valid in [1, 0] {
        let mut p = ControllerProgram::new(
            ProgramConfig {
                controller: ControllerConfig {
                    friction: FrictionSource::Truth,
                    ..ControllerConfig::example(LawKind::Backstepping)
                },
                ..*program().config()
            },
            T0,
        );
        p.step(&tick(1, P), None, &[], false);
        let out = p.step(
            &tick(2, P),
            Some(PlantMeasurement {
                seq: 2,
                t_valid_ns: T0 + 2 * P,
                cmd_seq_applied: 1,
                x1_m: 0.0,
                x2_mps: 0.0,
                f_u_applied_n: 7.77e6,
                truth_valid: valid,
                truth_z_m: 1.23e-3,
                status: measurement_status::SENSOR_OK,
                ..PlantMeasurement::default()
            }),
            &[],
            false,
        );
        let z = out.record.out.unwrap().z_used;
        if valid == 1 {
            assert_eq!(z, 1.23e-3);
        } else {
            assert_eq!(z, 0.0, "the observer's z_hat at rest from z0 = 0");
        }
    }
}

#[test]
fn a_window_counter_trips_on_n_events_inside_w_cycles_not_on_w_apart() {
    use shield_program::WindowCounter;
    // 3 events within 10 cycles: cycles k .. k + 9. Three events with the
    // first and the last 10 cycles apart span 11 cycles: no storm.
    let mut c = WindowCounter::new(3, 10);
    assert!(!c.record(100));
    assert!(!c.record(105));
    assert!(
        !c.record(110),
        "3 events over 11 cycles tripped a 10-cycle window"
    );
    // The last three now are 105, 110, 114: 9 apart, inside 10 cycles.
    assert!(c.record(114));
    assert_eq!(c.total(), 4);
    // A snapshot continues exactly where the original is (the black box
    // restores the program from it), whatever the copy held before.
    let mut copy = WindowCounter::new(3, 10);
    for k in 0..7 {
        copy.record(k);
    }
    c.snapshot_into(&mut copy);
    assert_eq!(copy.total(), 4);
    for (k, idx) in [(0, 200), (1, 230), (2, 235), (3, 239)] {
        assert_eq!(copy.record(idx), c.record(idx), "event {k} at cycle {idx}");
    }
    assert_eq!(copy.total(), c.total());
    // A snapshot into a counter of another size takes the size too.
    let mut other = WindowCounter::new(5, 1000);
    c.snapshot_into(&mut other);
    assert_eq!(other.record(240), c.record(240));
    assert_eq!(other.record(400), c.record(400));
}

/// A snapshot is the whole state: a slot made at start and filled by
/// `snapshot_into` in the middle of an advance (a set-point change and
/// overruns noted) runs on exactly as the program it copies, and its
/// accessors say the same. The recorder's black-box snapshots rely on it.
#[test]
fn a_snapshot_runs_on_exactly_as_the_program_it_copies() {
    let mut cl = closed_loop();
    let mut slot = cl.program.clone();
    for k in 0..400u64 {
        let req = (k == 150).then(|| request(7, OperatorAction::SetVelocity as u32, 1.5e-3));
        cl.tick(req.as_slice(), false);
        if k % 50 == 0 {
            cl.program.note_overrun(k);
        }
    }
    assert!(cl.program.started() && cl.program.ran_on_good_sample());
    assert_eq!(cl.program.overruns_noted(), 8);
    cl.program.snapshot_into(&mut slot);
    assert_eq!(slot.started(), cl.program.started());
    assert_eq!(slot.ran_on_good_sample(), cl.program.ran_on_good_sample());
    assert_eq!(slot.t0_ns(), cl.program.t0_ns());
    assert_eq!(slot.overruns_noted(), 8);
    let mut copy = cl.clone();
    copy.program = slot;
    for k in 400..700u64 {
        // Two more overruns reach the budget of 10 in 100 cycles in both.
        if k == 410 || k == 420 {
            cl.program.note_overrun(k);
            copy.program.note_overrun(k);
        }
        let a = cl.tick(&[], false);
        let b = copy.tick(&[], false);
        assert_eq!(format!("{a:?}"), format!("{b:?}"), "tick {k}");
    }
    assert!(
        cl.program.controller().interlock().is_latched(),
        "the budget tripped"
    );
}

/// The schedule's start and the overrun count as given.
#[test]
fn the_start_of_the_schedule_and_the_overruns_noted_are_as_given() {
    let mut p = program();
    assert_eq!(p.t0_ns(), T0);
    assert_eq!(p.overruns_noted(), 0);
    for (n, k) in [3u64, 9, 40].into_iter().enumerate() {
        p.note_overrun(k);
        assert_eq!(p.overruns_noted(), n as u64 + 1);
    }
}
