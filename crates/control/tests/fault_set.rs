//! Properties of the fault set under any sequence of measurements, link
//! faults and operator requests (issue 9 §2): the thrust is finite and in
//! range, a hold takes effect in the step it was requested and only resume
//! ends it, no latched fault disappears without its acknowledge (or resume
//! for the hold), and the shutdown never clears.

#![allow(clippy::unwrap_used)] // a panic in a test is a failed test

use proptest::prelude::*;
use shield_control::interlock::{InterlockConfig, SafeAction};
use shield_control::{
    Controller, ControllerConfig, Fault, FaultSet, Input, LawKind, ReferenceConfig,
};

const F_MIN: f64 = 1e5;
const P_MAX: f64 = 1.28e7;
const PERIOD: f64 = 1e-3;
/// The operator hold's ramp to the standstill thrust [N/s].
const STOP_RATE: f64 = 2e6;

fn config(law: LawKind, rate: f64, latch: bool, recovery: u32) -> ControllerConfig {
    let c = ControllerConfig::example(law);
    ControllerConfig {
        reference: ReferenceConfig {
            soft_start_tau_s: 1.0,
            ..c.reference
        },
        interlock: InterlockConfig {
            action: SafeAction::Hold { rate_n_per_s: rate },
            stop_rate_n_per_s: STOP_RATE,
            recovery_samples: recovery,
            latch_law_faults: latch,
            ..c.interlock
        },
        ..c
    }
}

#[derive(Debug, Clone)]
enum Event {
    /// A plausible sample of a machine advancing at `v` [m/s] with noise.
    Track {
        v: f64,
        n1: f64,
        n2: f64,
    },
    /// The displacement sensor jumps by this much [m] (and stays there).
    Jump(f64),
    /// Any values at all, any dt.
    Raw {
        x1: f64,
        x2: f64,
        dt: f64,
    },
    /// A gap of this many periods (the runtime reports stale samples), then
    /// the next good sample comes with the whole gap as its dt.
    Gap(u32),
    Link(Fault),
    Hold,
    Resume,
    Acknowledge,
    SetVelocity(f64),
    Shutdown,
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

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        30 => (0.0f64..3e-3, -1e-6f64..1e-6, -1e-5f64..1e-5)
            .prop_map(|(v, n1, n2)| Event::Track { v, n1, n2 }),
        2 => prop_oneof![-1e-2f64..1e-2, Just(1.0)].prop_map(Event::Jump),
        3 => (any_value(), any_value(), prop_oneof![Just(PERIOD), any_value()])
            .prop_map(|(x1, x2, dt)| Event::Raw { x1, x2, dt }),
        1 => (1u32..60).prop_map(Event::Gap),
        2 => prop_oneof![
            Just(Fault::StaleMeasurement),
            Just(Fault::PlantLost),
            Just(Fault::SequenceGapStorm),
            Just(Fault::OverrunBudget),
            Just(Fault::OutOfOrderSample),
            Just(Fault::SchemaMismatch),
        ]
        .prop_map(Event::Link),
        2 => Just(Event::Hold),
        2 => Just(Event::Resume),
        2 => Just(Event::Acknowledge),
        1 => (0.0f64..5e-3).prop_map(Event::SetVelocity),
        1 => Just(Event::Shutdown),
    ]
}

fn law() -> impl Strategy<Value = LawKind> {
    prop_oneof![
        Just(LawKind::Backstepping),
        Just(LawKind::BacksteppingUnfiltered),
        Just(LawKind::PiFf)
    ]
}

/// What the test knows the operator asked for.
#[derive(Default)]
struct Requests {
    /// A hold was requested and no resume since.
    holding: bool,
    /// A shutdown was requested.
    stopping: bool,
}

/// The machine the samples come from.
struct Machine {
    t: f64,
    x1: f64,
    x2: f64,
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, ..ProptestConfig::default() })]

    #[test]
    fn the_fault_set_never_loses_a_fault(
        law in law(),
        rate in 1e3f64..1e8,
        latch in any::<bool>(),
        recovery in 1u32..20,
        events in proptest::collection::vec(event(), 1..400),
    ) {
        let mut c = Controller::new(config(law, rate, latch, recovery));
        let mut req = Requests::default();
        let mut m = Machine { t: 0.0, x1: 0.0, x2: 0.0 };
        let mut f_prev = 7.77e6;
        let acknowledgeable = FaultSet::ALL
            .difference(FaultSet::only(Fault::OperatorHold))
            .difference(FaultSet::only(Fault::Shutdown));

        for e in events {
            let latched_before = c.interlock().latched();
            // The inputs of the steps this event makes (a gap makes several).
            let mut inputs: Vec<Input> = Vec::new();
            match e {
                Event::Track { v, n1, n2 } => {
                    m.t += PERIOD;
                    m.x1 += 0.5 * (m.x2 + v) * PERIOD;
                    m.x2 = v;
                    inputs.push(Input { t: m.t, dt: PERIOD, x1: m.x1 + n1, x2: m.x2 + n2, z_truth: f64::NAN, link_fault: None });
                }
                Event::Jump(dx) => {
                    m.t += PERIOD;
                    m.x1 += dx;
                    inputs.push(Input { t: m.t, dt: PERIOD, x1: m.x1, x2: m.x2, z_truth: f64::NAN, link_fault: None });
                }
                Event::Raw { x1, x2, dt } => {
                    m.t += if dt.is_finite() { dt.abs().min(1.0) } else { PERIOD };
                    inputs.push(Input { t: m.t, dt, x1, x2, z_truth: f64::NAN, link_fault: None });
                }
                Event::Gap(n) => {
                    let t0 = m.t;
                    for _ in 0..n {
                        m.t += PERIOD;
                        inputs.push(Input { t: m.t, dt: PERIOD, x1: 0.0, x2: 0.0, z_truth: f64::NAN, link_fault: Some(Fault::StaleMeasurement) });
                    }
                    m.t += PERIOD;
                    m.x1 += m.x2 * (m.t - t0);
                    inputs.push(Input { t: m.t, dt: m.t - t0, x1: m.x1, x2: m.x2, z_truth: f64::NAN, link_fault: None });
                }
                Event::Link(f) => {
                    m.t += PERIOD;
                    inputs.push(Input { t: m.t, dt: PERIOD, x1: m.x1, x2: m.x2, z_truth: f64::NAN, link_fault: Some(f) });
                }
                Event::Hold => {
                    c.hold();
                    req.holding = true;
                }
                Event::Resume => {
                    let was = c.faults().contains(Fault::OperatorHold);
                    prop_assert_eq!(c.resume(), was);
                    req.holding = false;
                }
                Event::Acknowledge => {
                    let expect = !latched_before.intersection(acknowledgeable).is_empty();
                    prop_assert_eq!(c.acknowledge(), expect);
                }
                Event::SetVelocity(v) => c.set_velocity(m.t, v),
                Event::Shutdown => {
                    c.shutdown();
                    req.stopping = true;
                }
            }
            // A request takes effect before the next step, not some later one.
            if req.holding {
                prop_assert!(c.faults().contains(Fault::OperatorHold) && c.interlock().latched().contains(Fault::OperatorHold));
            }

            for inp in &inputs {
                let was_safe = c.interlock().is_safe();
                let latched_step = c.interlock().latched();
                let out = c.step(inp);
                let f = out.f_u_n;
                prop_assert!(f.is_finite() && (F_MIN..=P_MAX).contains(&f), "thrust {}", f);
                prop_assert_eq!(out.faults, c.faults());
                prop_assert_eq!(out.fault.is_some(), !out.faults.is_empty());
                prop_assert!(out.fault.is_none_or(|p| out.faults.contains(p)));
                prop_assert!(c.interlock().latched().is_subset(out.faults), "a latched fault is active");
                // A step never clears a latch: only an operator does.
                prop_assert!(latched_step.is_subset(c.interlock().latched()), "{:?} -> {:?}", latched_step, c.interlock().latched());
                if req.holding {
                    prop_assert!(out.faults.contains(Fault::OperatorHold) && !out.law_active, "{:?}", out);
                }
                if req.stopping {
                    prop_assert!(out.faults.contains(Fault::Shutdown) && !out.law_active);
                }
                if out.law_active {
                    // The law ran: the set was empty, and only what the law
                    // itself did this step can be in it now.
                    let law_faults: FaultSet = [Fault::BarrierEscape, Fault::NonFiniteLawOutput].into_iter().collect();
                    prop_assert!(!was_safe || latched_step.is_empty());
                    prop_assert!(out.faults.is_subset(law_faults), "{:?}", out.faults);
                }
                // In the safe state the thrust moves at the configured rate:
                // the stop rate during an operator hold, the safe action's
                // otherwise.
                if was_safe && out.fault.is_some() {
                    let r = if out.faults.contains(Fault::OperatorHold) { STOP_RATE } else { rate };
                    let step = r * inp.dt.max(0.0);
                    prop_assert!((f - f_prev).abs() <= step * (1.0 + 1e-12) + 1e-6, "{} -> {} with dt {}", f_prev, f, inp.dt);
                }
                if !(inp.x1.is_finite() && inp.x2.is_finite()) || inp.link_fault.is_some() {
                    prop_assert!(out.fault.is_some(), "a rejected sample puts the output in the safe state");
                }
                f_prev = f;
            }

            // No latched fault disappears without its own operator request.
            let mut must_keep = latched_before;
            match e {
                Event::Acknowledge => must_keep = must_keep.difference(acknowledgeable),
                Event::Resume => { must_keep.remove(Fault::OperatorHold); }
                _ => {}
            }
            prop_assert!(must_keep.is_subset(c.interlock().latched()), "{:?} lost from {:?} by {:?}", must_keep.difference(c.interlock().latched()), latched_before, e);
        }
    }
}
