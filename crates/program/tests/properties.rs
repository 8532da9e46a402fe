//! Properties of the whole cycle program under any sequence of ticks,
//! measurements, faults and operator requests (issue 9 §2, at the program
//! level): where `crates/control/tests/fault_set.rs` drives the controller
//! with inputs already judged, this drives `ControllerProgram::step`, so
//! take-over, the hold on a late sample, time of validity, the link monitor
//! and the operator requests are decided by the code under test.
//!
//! The good samples come from the loopback plant answering the program's
//! own commands (near the operating point, so the law runs); the generator
//! lays lateness, skipped deadlines, lost, non-finite, jumped, biased,
//! frozen, duplicated, out-of-order, future-stamped, stale, foreign-schema
//! and safe-behaviour samples, overruns, the shutdown and operator requests
//! over them. After every step:
//!
//! - the thrust sent is finite and in [f_min, P_max];
//! - an engaged hold stays in the fault set, latched, with the law off and
//!   the command not normal, until a resume is answered ok;
//! - no latched fault disappears without its acknowledge (the hold without
//!   its resume, the shutdown never);
//! - a request takes effect in the step that receives it: its answer is what
//!   the fault set before it implies, a hold or the shutdown is in that
//!   step's fault set and command mode, what an acknowledge or a resume
//!   unlatched is unlatched in that step, an accepted speed is the setpoint
//!   of that step and stays it until the next accepted one;
//! - a cycle of the running law without a new sample repeats the thrust (the
//!   law runs on samples, not on deadlines).
//!
//! `the_generated_runs_exercise_the_law` checks on a fixed seed that the
//! generator keeps the law running for a good part of the steps and reaches
//! every fault, so the property does not hold vacuously.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use proptest::prelude::*;
use proptest::strategy::ValueTree;
use proptest::test_runner::{TestCaseError, TestRunner};
use shield_control::{
    BacksteppingGains, ControllerConfig, EstimatePrior, Fault, FaultSet, FilterStep,
    InterlockConfig, LawKind, LoadObserverConfig, ReferenceConfig, SafeAction,
};
use shield_plant::{LoadProfile, PlantParams, PlantState};
use shield_program::{
    ControllerProgram, LinkLimits, LoopbackConfig, LoopbackLink, MAX_REQUESTS_PER_CYCLE,
    PlantStart, ProgramConfig, SensorConfig, Tick,
};
use shield_protocol::{
    CommandMode, OperatorAction, OperatorRequest, PlantMeasurement, ResponseCode, SCHEMA_VERSION,
    measurement_status,
};

const P: u64 = 1_000_000;
const T0: u64 = 1_000_000_000;
const V_MAX: f64 = 5e-3;

/// The run's settings the generator varies.
#[derive(Debug, Clone)]
struct Setup {
    law: LawKind,
    action: SafeAction,
    latch: bool,
    recovery: u32,
    overrun_budget: u32,
    /// Earth pressure [N].
    load_n: f64,
    /// Speed of the machine when the program starts [m/s].
    v0: f64,
}

/// The shipped 1 kHz profile's law (`config/default.toml`) on the control
/// crate's example, with the interlock knobs of the setup.
fn program_config(s: &Setup, f_u0_n: f64) -> ProgramConfig {
    let c = ControllerConfig::example(s.law);
    let controller = ControllerConfig {
        gains: BacksteppingGains {
            c1: 15.0,
            c2: 4.1e9,
            c3: 100.0,
            anti_windup: true,
            filter_step: FilterStep::Exact,
            theta2_max: 1.0,
            estimate_prior: EstimatePrior::Nominal,
            ..c.gains
        },
        reference: ReferenceConfig {
            soft_start_tau_s: 1.0,
            ..c.reference
        },
        interlock: InterlockConfig {
            action: s.action,
            recovery_samples: s.recovery,
            latch_law_faults: s.latch,
            ..c.interlock
        },
        load: LoadObserverConfig {
            enabled: true,
            feed_law: true,
            capture_s: 0.02,
            ..LoadObserverConfig::OFF
        },
        f_u0_n,
        ..c
    };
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
        overrun_budget: s.overrun_budget,
        overrun_window: 100,
    }
}

/// The machine: the paper's shield against a constant load, already
/// advancing at `v0` (in its steady state) or at rest.
fn plant(s: &Setup) -> LoopbackConfig {
    let params = PlantParams {
        earth_pressure_n: s.load_n,
        ..PlantParams::PAPER
    };
    let f_u0_n = if s.v0 > 0.0 {
        params.steady_thrust(s.v0)
    } else {
        s.load_n
    };
    LoopbackConfig {
        params,
        load: LoadProfile::constant(s.load_n),
        initial: PlantState {
            x1: 0.0,
            x2: s.v0,
            // The bristles at their equilibrium g(v)/sigma0 for the speed.
            z: if s.v0 > 0.0 {
                params.g(s.v0) / params.sigma0_n_per_m
            } else {
                0.0
            },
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
    }
}

/// What the link delivers in one cycle (the plant's own sample of the
/// tick, changed or replaced).
#[derive(Debug, Clone, Copy)]
enum Sample {
    /// Nothing arrives (the next delivery overwrites this tick's sample).
    Absent,
    /// The plant's sample as it is.
    Good,
    /// Plausible but off the operating point: x1 off by `dx` [m], x2 this.
    Off { dx: f64, x2: f64 },
    /// Any values at all.
    Raw { x1: f64, x2: f64 },
    /// x1 off by this much in this sample only [m].
    Jump(f64),
    /// A sensor offset appears and stays: x1 reads this much more from now on.
    Bias(f64),
    /// x1 as in the last delivered sample (x2 live).
    FrozenX1,
    /// Both readings as in the last delivered sample.
    FrozenBoth,
    /// The last delivered sample again (same seq).
    Duplicate,
    /// The sample delivered before the last one again.
    Older,
    /// Stamped this far after the wake-up [ns].
    Future(u64),
    /// Stamped this long before the deadline [ns] (late or stale clock).
    Stamped(u64),
    /// Another schema version.
    Schema(u32),
    /// The plant says it applies its own safe behaviour.
    SafeBehaviour,
    /// cmd_seq_applied replaced: not an answer to anything sent (0 or ahead).
    NotAnAnswer(u64),
    /// The thrust the plant reports as applied [N].
    Applied(f64),
}

/// One cycle of the run.
#[derive(Debug, Clone)]
struct Step {
    /// Deadlines skipped before this one (a very late wake).
    skip: u64,
    /// Wake-up after the deadline [ns].
    late_ns: u64,
    sample: Sample,
    requests: Vec<OperatorRequest>,
    /// The service starts stopping in this cycle (and stays stopping).
    stop: bool,
    /// The runtime notes an overrun of this cycle.
    overrun: bool,
}

#[derive(Debug, Clone)]
struct Case {
    setup: Setup,
    steps: Vec<Step>,
}

fn any_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -2e-3f64..2e-3,
        1 => -2.0f64..2.0,
        1 => proptest::num::f64::ANY,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
    ]
}

fn sample() -> impl Strategy<Value = Sample> {
    prop_oneof![
        120 => Just(Sample::Good),
        8 => Just(Sample::Absent),
        3 => (-2e-3f64..2e-3, -1e-2f64..1e-2).prop_map(|(dx, x2)| Sample::Off { dx, x2 }),
        3 => (any_value(), any_value()).prop_map(|(x1, x2)| Sample::Raw { x1, x2 }),
        1 => prop_oneof![-1e-2f64..1e-2, Just(1.0)].prop_map(Sample::Jump),
        1 => (-3e-3f64..3e-3).prop_map(Sample::Bias),
        2 => Just(Sample::FrozenX1),
        1 => Just(Sample::FrozenBoth),
        1 => Just(Sample::Duplicate),
        1 => Just(Sample::Older),
        1 => (0..5 * P).prop_map(Sample::Future),
        2 => prop_oneof![0..2 * P, 0..30 * P].prop_map(Sample::Stamped),
        1 => prop_oneof![Just(0u32), Just(SCHEMA_VERSION + 1), any::<u32>()].prop_map(Sample::Schema),
        1 => Just(Sample::SafeBehaviour),
        1 => prop_oneof![Just(0u64), 1u64..1000, Just(u64::MAX)].prop_map(Sample::NotAnAnswer),
        1 => prop_oneof![any_value(), 0.0f64..2e7].prop_map(Sample::Applied),
    ]
}

fn request() -> impl Strategy<Value = OperatorRequest> {
    let req = |action: OperatorAction, value_mps: f64| OperatorRequest {
        action: action.as_u32(),
        value_mps,
        ..OperatorRequest::default()
    };
    prop_oneof![
        4 => Just(req(OperatorAction::Hold, 0.0)),
        5 => Just(req(OperatorAction::Resume, 0.0)),
        5 => Just(req(OperatorAction::Acknowledge, 0.0)),
        3 => prop_oneof![0.0..=V_MAX, Just(0.0), Just(V_MAX)]
            .prop_map(move |v| req(OperatorAction::SetVelocity, v)),
        1 => prop_oneof![
            -1.0f64..0.0,
            V_MAX + 1e-9..1.0,
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
        ]
        .prop_map(move |v| req(OperatorAction::SetVelocity, v)),
        1 => prop_oneof![Just(0u32), 5u32..1000, Just(u32::MAX)].prop_map(|action| OperatorRequest {
            action,
            ..OperatorRequest::default()
        }),
        1 => (1u32..=4, prop_oneof![Just(0u32), Just(SCHEMA_VERSION + 1)]).prop_map(
            |(action, schema_version)| OperatorRequest {
                action,
                schema_version,
                ..OperatorRequest::default()
            }
        ),
    ]
}

fn requests() -> impl Strategy<Value = Vec<OperatorRequest>> {
    prop_oneof![
        200 => Just(Vec::new()),
        12 => proptest::collection::vec(request(), 1..=1),
        3 => proptest::collection::vec(request(), 2..=4),
        // More than one cycle answers: the rest is not applied.
        1 => proptest::collection::vec(request(), MAX_REQUESTS_PER_CYCLE + 1..MAX_REQUESTS_PER_CYCLE + 4),
    ]
}

/// Any cycle: the whole mix of timing, samples and requests.
fn storm_step() -> impl Strategy<Value = Step> {
    let skip = prop_oneof![100 => Just(0u64), 3 => 1u64..5, 1 => 5u64..80];
    let late = prop_oneof![
        8 => Just(0u64),
        6 => 0..P / 5,
        2 => 0..P,
        1 => 0..4 * P,
    ];
    (
        skip,
        late,
        sample(),
        requests(),
        proptest::bool::weighted(0.001),
        proptest::bool::weighted(0.05),
    )
        .prop_map(|(skip, late_ns, sample, requests, stop, overrun)| Step {
            skip,
            late_ns,
            sample,
            requests,
            stop,
            overrun,
        })
}

/// A cycle of normal operation: on time or a little late, the plant's
/// samples (now and then one missing or late), and an operator who
/// acknowledges, resumes, holds and changes the speed now and then.
fn calm_step() -> impl Strategy<Value = Step> {
    let late = prop_oneof![4 => Just(0u64), 1 => 0..P / 5];
    let sample = prop_oneof![
        200 => Just(Sample::Good),
        3 => Just(Sample::Absent),
        2 => (0..P / 2).prop_map(Sample::Stamped),
    ];
    let req = |action: OperatorAction, value_mps: f64| OperatorRequest {
        action: action.as_u32(),
        value_mps,
        ..OperatorRequest::default()
    };
    let requests = prop_oneof![
        300 => Just(Vec::new()),
        3 => Just(vec![req(OperatorAction::Acknowledge, 0.0)]),
        3 => Just(vec![req(OperatorAction::Resume, 0.0)]),
        1 => Just(vec![req(OperatorAction::Hold, 0.0)]),
        1 => (0.0..=V_MAX).prop_map(move |v| vec![req(OperatorAction::SetVelocity, v)]),
    ];
    (late, sample, requests).prop_map(|(late_ns, sample, requests)| Step {
        skip: 0,
        late_ns,
        sample,
        requests,
        stop: false,
        overrun: false,
    })
}

/// Stretches of normal operation between stretches of anything at all, so
/// the law runs, is interrupted while it runs, and hands back.
fn steps() -> impl Strategy<Value = Vec<Step>> {
    let stretch = prop_oneof![
        1 => proptest::collection::vec(calm_step(), 20..200),
        1 => proptest::collection::vec(storm_step(), 1..60),
    ];
    proptest::collection::vec(stretch, 1..8).prop_map(|s| s.concat())
}

fn setup() -> impl Strategy<Value = Setup> {
    (
        prop_oneof![
            2 => Just(LawKind::Backstepping),
            1 => Just(LawKind::BacksteppingUnfiltered),
            1 => Just(LawKind::PiFf),
        ],
        prop_oneof![
            (1e5f64..1e8).prop_map(|rate_n_per_s| SafeAction::Hold { rate_n_per_s }),
            (1e5f64..1.28e7, 1e5f64..1e8).prop_map(|(target_n, rate_n_per_s)| {
                SafeAction::Ramp {
                    target_n,
                    rate_n_per_s,
                }
            }),
        ],
        any::<bool>(),
        1u32..20,
        3u32..10,
        5e6f64..7.77e6,
        prop_oneof![Just(0.0), Just(5e-4), Just(1e-3)],
    )
        .prop_map(
            |(law, action, latch, recovery, overrun_budget, load_n, v0)| Setup {
                law,
                action,
                latch,
                recovery,
                overrun_budget,
                load_n,
                v0,
            },
        )
}

fn case() -> impl Strategy<Value = Case> {
    (setup(), steps()).prop_map(|(setup, steps)| Case { setup, steps })
}

/// What the runs did, so the properties are seen not to hold vacuously.
#[derive(Debug, Default)]
struct Stats {
    steps: u64,
    started: u64,
    law_active: u64,
    /// Cycles of a running law without a new sample (the hold on a late one).
    late_cycles: u64,
    /// The law came back after a safe state.
    hand_backs: u64,
    /// A hold answered ok while the law was running.
    holds_on_the_law: u64,
    /// Resumes answered ok.
    resumes: u64,
    /// Acknowledges that unlatched a fault.
    acknowledged: u64,
    /// Accepted speed setpoints.
    setpoints: u64,
    stopping_runs: u64,
    /// Every fault some step had in its set.
    seen: FaultSet,
    /// Every fault some step had latched.
    latched: FaultSet,
}

/// The faults an acknowledge unlatches.
fn acknowledgeable() -> FaultSet {
    FaultSet::ALL
        .iter()
        .filter(|f| f.is_acknowledgeable())
        .collect()
}

/// Drive the program through the case and check the properties after
/// every step.
fn run(case: &Case, stats: &mut Stats) -> Result<(), TestCaseError> {
    let lc = plant(&case.setup);
    let PlantStart::HandedOver { f_u_n: f_u0_n } = lc.start else {
        unreachable!("the cases hand the machine over running")
    };
    let pc = program_config(&case.setup, f_u0_n);
    let (f_min, p_max) = (
        pc.controller.interlock.f_min_n,
        pc.controller.interlock.p_max_n,
    );
    let mut program = ControllerProgram::new(pc, T0);
    let mut link = LoopbackLink::new(lc, &[]);
    let law_faults: FaultSet = [Fault::BarrierEscape, Fault::NonFiniteLawOutput]
        .into_iter()
        .collect();

    let mut next_index = 0u64;
    let mut last_executed: Option<u64> = None;
    let mut last_now = 0u64;
    // The last two delivered samples, newest first.
    let mut delivered: [Option<PlantMeasurement>; 2] = [None; 2];
    let mut bias = 0.0;
    let mut request_id = 0u64;
    // What the operator asked for, as far as the answers said.
    let mut holding = false;
    let mut setpoint = pc.controller.reference.velocity_mps;
    let mut stopping = false;
    let mut law_was_active = false;
    let mut f_prev = f64::NAN;

    for (i, s) in case.steps.iter().enumerate() {
        let k = next_index + s.skip;
        // Commands sent so far.
        let sent = i as u64;
        link.advance_to(k);
        let deadline_ns = link.deadline_ns(k);
        let now_ns = (deadline_ns + s.late_ns).max(last_now);
        last_now = now_ns;
        let tick = Tick {
            index: k,
            deadline_ns,
            now_ns,
            elapsed_ns: last_executed.map_or(P, |p| (k - p) * P),
        };

        let fresh = match s.sample {
            Sample::Absent => None,
            _ => link.receive(k),
        };
        if let Some(m) = fresh {
            // Every command the program sent passed the plant's gate.
            prop_assert_eq!(
                m.status & measurement_status::COMMAND_REJECTED,
                0,
                "step {}",
                i
            );
        }
        if let Sample::Bias(d) = s.sample {
            bias = (bias + d).clamp(-1e-2, 1e-2);
        }
        let received = match s.sample {
            Sample::Absent => None,
            Sample::Duplicate => delivered[0],
            Sample::Older => delivered[1].or(delivered[0]),
            kind => fresh.map(|mut m| {
                m.x1_m += bias;
                let last = delivered[0].unwrap_or(m);
                match kind {
                    Sample::Off { dx, x2 } => {
                        m.x1_m += dx;
                        m.x2_mps = x2;
                    }
                    Sample::Raw { x1, x2 } => {
                        m.x1_m = x1;
                        m.x2_mps = x2;
                    }
                    Sample::Jump(dx) => m.x1_m += dx,
                    Sample::FrozenX1 => m.x1_m = last.x1_m,
                    Sample::FrozenBoth => {
                        m.x1_m = last.x1_m;
                        m.x2_mps = last.x2_mps;
                    }
                    Sample::Future(ahead) => m.t_valid_ns = now_ns + ahead,
                    Sample::Stamped(age) => m.t_valid_ns = deadline_ns.saturating_sub(age),
                    Sample::Schema(v) => m.schema_version = v,
                    Sample::SafeBehaviour => m.status |= measurement_status::SAFE_BEHAVIOUR,
                    Sample::NotAnAnswer(ahead) => {
                        m.cmd_seq_applied = if ahead == 0 {
                            0
                        } else {
                            sent.saturating_add(ahead)
                        }
                    }
                    Sample::Applied(f) => m.f_u_applied_n = f,
                    Sample::Good
                    | Sample::Bias(_)
                    | Sample::Absent
                    | Sample::Duplicate
                    | Sample::Older => {}
                }
                m
            }),
        };
        if let Some(m) = received
            && delivered[0].is_none_or(|d| d.seq != m.seq)
        {
            delivered = [Some(m), delivered[0]];
        }

        let requests: Vec<OperatorRequest> = s
            .requests
            .iter()
            .map(|r| {
                request_id += 1;
                OperatorRequest { request_id, ..*r }
            })
            .collect();
        stopping |= s.stop;

        let faults_before = program.controller().faults();
        let latched_before = program.controller().interlock().latched();
        let out = program.step(&tick, received, &requests, stopping);
        link.send(k, &out.command);
        if s.overrun {
            program.note_overrun(k);
        }
        last_executed = Some(k);
        next_index = k + 1;

        let faults = program.controller().faults();
        let latched = program.controller().interlock().latched();
        let rec = &out.record;
        let ctx = || format!("step {i} (tick {k}, {:?}): {rec:?}", s);

        // The answers are what the fault set before each request implies,
        // in request order; requests beyond one cycle's share are not
        // answered and not applied.
        let answers = out.responses.as_slice();
        prop_assert_eq!(answers.len(), requests.len().min(MAX_REQUESTS_PER_CYCLE));
        let mut hold_active = faults_before.contains(Fault::OperatorHold);
        let mut must_keep = latched_before;
        // What the requests of this step unlatched.
        let mut unlatched = FaultSet::EMPTY;
        for (r, a) in requests.iter().zip(answers) {
            prop_assert_eq!(a.request_id, r.request_id);
            let expect = if r.schema_version != SCHEMA_VERSION {
                ResponseCode::SchemaMismatch
            } else {
                match OperatorAction::try_from(r.action) {
                    Err(_) => ResponseCode::UnknownAction,
                    Ok(OperatorAction::Hold) => {
                        if law_was_active {
                            stats.holds_on_the_law += 1;
                        }
                        hold_active = true;
                        must_keep.insert(Fault::OperatorHold);
                        unlatched.remove(Fault::OperatorHold);
                        holding = true;
                        ResponseCode::Ok
                    }
                    Ok(OperatorAction::Resume) => {
                        if must_keep.remove(Fault::OperatorHold) {
                            unlatched.insert(Fault::OperatorHold);
                        }
                        if hold_active {
                            holding = false;
                            stats.resumes += 1;
                            ResponseCode::Ok
                        } else {
                            ResponseCode::CauseStillPresent
                        }
                    }
                    Ok(OperatorAction::Acknowledge) => {
                        let ack = must_keep.intersection(acknowledgeable());
                        if !ack.is_empty() {
                            must_keep = must_keep.difference(ack);
                            unlatched = unlatched.union(ack);
                            stats.acknowledged += 1;
                            ResponseCode::Ok
                        } else if must_keep.is_empty() {
                            ResponseCode::Ok
                        } else {
                            ResponseCode::CauseStillPresent
                        }
                    }
                    Ok(OperatorAction::SetVelocity) => {
                        let v = r.value_mps;
                        if !v.is_finite() {
                            ResponseCode::NotFinite
                        } else if !(0.0..=V_MAX).contains(&v) {
                            ResponseCode::OutOfRange
                        } else {
                            prop_assert_eq!(a.applied_value_mps, v);
                            setpoint = v;
                            stats.setpoints += 1;
                            ResponseCode::Ok
                        }
                    }
                }
            };
            prop_assert_eq!(
                (a.code, a.accepted),
                (expect.as_u32(), u32::from(expect == ResponseCode::Ok)),
                "request {:?} answered {:?}; {}",
                r,
                a,
                ctx()
            );
        }

        // The thrust sent is finite and inside [f_min, P_max].
        let f = out.command.f_u_n;
        prop_assert!(
            f.is_finite() && (f_min..=p_max).contains(&f),
            "thrust {} N; {}",
            f,
            ctx()
        );
        prop_assert_eq!(rec.f_u_sent_n.to_bits(), f.to_bits());
        prop_assert_eq!(out.command.seq, sent + 1);
        prop_assert_eq!(out.command.t_valid_ns, deadline_ns);
        prop_assert_eq!(out.command.mode, rec.mode.as_u32());

        // No latched fault disappears without its operator request.
        prop_assert!(
            must_keep.is_subset(latched),
            "{:?} unlatched without its request (latched before {:?}); {}",
            must_keep.difference(latched),
            latched_before,
            ctx()
        );
        prop_assert!(
            latched.is_subset(faults),
            "{:?} latched, {:?} active",
            latched,
            faults
        );
        // ... and what an acknowledge or a resume unlatched is unlatched in
        // this step, unless this step engaged it anew (a sensor still
        // inconsistent, the overrun budget exceeded again).
        let relatchable: FaultSet = [Fault::InconsistentMeasurement, Fault::OverrunBudget]
            .into_iter()
            .collect();
        prop_assert!(
            latched.intersection(unlatched).is_subset(relatchable),
            "{:?} still latched after its request; {}",
            latched.intersection(unlatched),
            ctx()
        );

        let started = program.started();
        prop_assert_eq!(rec.out.is_some(), started);
        let law_active = rec.out.is_some_and(|o| o.law_active);
        if let Some(o) = rec.out {
            prop_assert_eq!(o.faults, faults);
            prop_assert_eq!(o.fault.is_some(), !faults.is_empty());
        }
        if law_active {
            // The law ran: nothing was latched, and only the law itself can
            // have added a fault in this step.
            prop_assert!(must_keep.is_empty(), "{:?}; {}", must_keep, ctx());
            prop_assert!(faults.is_subset(law_faults), "{:?}; {}", faults, ctx());
        }
        prop_assert_eq!(
            rec.mode == CommandMode::Normal,
            started && faults.is_empty() && !stopping,
            "{}",
            ctx()
        );

        // An engaged hold: in the set, latched, the law off, the command not
        // normal, from the step that received it until a resume is answered.
        if holding {
            prop_assert!(
                faults.contains(Fault::OperatorHold) && latched.contains(Fault::OperatorHold),
                "hold lost: {:?}; {}",
                faults,
                ctx()
            );
            prop_assert!(!law_active && rec.mode != CommandMode::Normal, "{}", ctx());
        }
        // The shutdown: from the step it is asked for, for good.
        prop_assert_eq!(rec.mode == CommandMode::Stopping, stopping, "{}", ctx());
        if stopping {
            prop_assert!(
                latched.contains(Fault::Shutdown) && !law_active,
                "{}",
                ctx()
            );
        }
        // The hold on a late sample: a cycle of the running law without a
        // new sample does not step the law, it repeats the thrust.
        if law_active && law_was_active && !rec.fresh {
            prop_assert_eq!(f.to_bits(), f_prev.to_bits(), "{}", ctx());
        }
        // An accepted speed is the setpoint of its own step and of every
        // step until the next accepted one.
        prop_assert_eq!(rec.v_set_mps, setpoint, "{}", ctx());

        stats.steps += 1;
        stats.started += u64::from(started);
        stats.law_active += u64::from(law_active);
        stats.late_cycles += u64::from(law_active && !rec.fresh);
        stats.hand_backs += u64::from(law_active && !law_was_active);
        stats.seen = stats.seen.union(faults);
        stats.latched = stats.latched.union(latched);
        law_was_active = law_active;
        f_prev = f;
    }
    stats.stopping_runs += u64::from(stopping);
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1024, ..ProptestConfig::default() })]

    #[test]
    fn the_program_keeps_thrust_holds_latches_and_requests(case in case()) {
        run(&case, &mut Stats::default())?;
    }
}

/// The generator on a fixed seed: the law runs for a good part of the
/// steps, holds land on a running law, and every fault the program can
/// reach from its inputs is reached.
#[test]
fn the_generated_runs_exercise_the_law() {
    let mut runner = TestRunner::deterministic();
    let strategy = case();
    let mut stats = Stats::default();
    for _ in 0..64 {
        let c = strategy.new_tree(&mut runner).unwrap().current();
        run(&c, &mut stats).unwrap_or_else(|e| panic!("{e}"));
    }
    println!("{stats:?}");
    let frac = |n: u64| n as f64 / stats.steps as f64;
    assert!(frac(stats.started) > 0.9, "{stats:?}");
    assert!(frac(stats.law_active) > 0.3, "{stats:?}");
    assert!(
        stats.late_cycles >= 100 && stats.hand_backs >= 50,
        "{stats:?}"
    );
    assert!(stats.holds_on_the_law >= 10, "{stats:?}");
    assert!(
        stats.resumes >= 10 && stats.acknowledged >= 10 && stats.setpoints >= 10,
        "{stats:?}"
    );
    assert!(stats.stopping_runs >= 1, "{stats:?}");
    let unreached: Vec<Fault> = FaultSet::ALL
        .difference(stats.seen)
        .iter()
        .filter(|f| *f != Fault::NonFiniteLawOutput)
        .collect();
    assert!(
        unreached.is_empty(),
        "never reached: {unreached:?}; {stats:?}"
    );
}
